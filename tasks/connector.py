"""The BCM wiring-connector task (paper Sec. VIII "BCM wiring-connector insertion").

The paper's second insertion task is visually harder than the peg and mechanically more
forgiving: the part that matters is a small region of the wrist image, the background is
cluttered, the colours are close, and the clearance is looser. Success needs the
connector "fully seated under 5 N downward force". This file builds that world in the
01_collect Task interface, so 02-05 run on it unchanged (`--task connector`).

The world (all sizes in mm unless named otherwise):
- Plug: a 12 x 6 x 10 box, the fixed link `plug` of the hand (as the peg is: the wrist
  F/T then reads the contact force and nothing slips). Above it a 16 x 10 x 43 housing,
  part of the same link, sits between the closed fingers. The TCP is the centre of the
  plug's bottom face, PLUG_TIP_PAST_FINGERS_M = 22 mm past the fingertips: with less
  (15 mm, in an earlier probe) the closed fingertips hit the socket's top before the plug
  reached its floor.
- Socket: four 2 mm walls, 8 deep, around a (12 + c) x (6 + c) opening, c = clearance_m
  = 0.8 mm total (0.4 per side); its floor is the board's top. Board and walls are one
  static body (the "fixture"), so "plug on the socket" is one pair of bodies to check.
- Clutter: 10 static boxes with collision (one compound body: physics step cost grows
  with the number of bodies), 35-110 from the socket, never under the plug's path.
- Decoys: 2 sockets with the real one's look and no collision (one visual-only body),
  50-85 from it. The colours of board, socket and decoys differ by a few grey levels.
- Randomised per seed: socket centre +-15 on x and y, yaw +-20 deg; plug start +-12 on
  x and y around it (more than touch can recover: the centre-of-pressure walk works
  only while the plug centre is over the 12.8 x 6.8 opening), 15-30 above the walls.

Yaw. At 0.8 mm total clearance a 12 x 6 plug tolerates a few degrees of yaw error
(its half-width grows by 6 mm x sin(error) on the short axis: 3.8 deg uses all 0.4 mm).
An 80 px image that shows the socket as a few grey-on-grey pixels does not give the
yaw to that accuracy, so the plug starts at the socket's yaw plus U(+-1 deg) and the
expert never rotates (as the peg's never does): the policy only has to hold its
orientation. The error still narrows the short-axis window from 0.4 to about 0.3 mm
a side, which the touch search has to hit.

Frames and signs are 01_collect's: world z up; TCP frame = the hand's axes at the plug's
bottom face centre, z out of the gripper (down); the wrench is the tool's on the
environment in the TCP frame, fz > 0 pressing. The socket frame has its origin at the
centre of the socket floor, x along the opening's long side.

Success (ConnectorTask.success): all of, for SEAT_HOLD_S = 0.3 s in a row:
  - seated: the plug's bottom within 0.5 of the socket floor, its centre inside the opening;
  - pressed: the filtered fz in [4.5, 5.0] N (the safety abort is filtered |f| > 5 N);
  - by link: the robot touches the fixture with the plug only, and touches no clutter,
    so a press borne by a finger on a clutter box, or a plug on a box, never counts.

The expert (ConnectorExpert) has PegExpert's shape: hold the start; servo xy on the socket
as the image shows it down to a 2.0 mm dead band while descending at a constant 5 mm/s;
on the wall top, press with 1.5 N and walk away from the centre of pressure (read with
the side load released, kept within 3 mm of the socket as seen); once the
plug drops, follow it down at 2 mm/s to the floor; then regulate the press into the
4.5-5 N band and hold.

Run:
    python 01_collect.py --task connector --episodes 200 --out data/connector --workers 1
writes 200 demonstrations at 80 px in about 6-9 minutes on one core of the shared 2-core
machine (35 a minute per core at 80 px when it is quiet, 50 a minute without rendering).
    python tools/bench.py collect --task connector --episodes 200 --workers 1 \
        --out runs/connector_bench
measures the expert (about 10 minutes). On seeds 0-199 (docs/notebook/connector.md, "the connector
world and its expert", has the full table): 198/200 seated (the 2 misses are search timeouts),
every one after a touch search; with the walk switched off 0/50, blind (touch only)
5/50; median 13.5 s (136 steps), at most 25.7 s; largest filtered |f| 4.64 N (the
seat), touch-down 1.6 N filtered. At
80 px the socket is 0.76% of the start image (0.61-1.03%, 20 seeds) and its mean grey
level differs from the board around it by 4.3 levels of 255 (0.1-9.5).
"""
import math

import numpy as np

from lib import import_stage
from lib.rotations import quat_from_axis_angle, quat_to_matrix

C = import_stage("01_collect")

# ----------------------------------------------------------------------------- config
PLUG_SIZE_M = (0.012, 0.006, 0.010)       # x (long, hand x), y (short, hand y, gripped), z
HOUSING_SIZE_M = (0.016, 0.010, 0.043)    # between the fingers, above the plug
PLUG_MASS_KG = 0.02
HOUSING_MASS_KG = 0.05
# Hand origin -> lowest point of the closed fingertips along hand z, measured from the
# finger links' bounding boxes (116.2 mm); the plug's bottom (the TCP) is 22 mm further.
FINGERTIP_IN_HAND_M = 0.1162
PLUG_TIP_PAST_FINGERS_M = 0.022
WALL_THICKNESS_M = 0.002
SOCKET_DEPTH_M = 0.008
BOARD_HALF_M = (0.15, 0.15, 0.01)         # a 30 x 30 x 2 cm board on the floor
BOARD_CENTRE_XY = np.array([0.55, 0.0])
SEAT_TOLERANCE_M = 0.0005                 # success: plug bottom within this of the floor
SEAT_FORCE_BAND_N = (4.5, 5.0)            # success: filtered fz in this band ...
SEAT_HOLD_S = 0.3                         # ... for this long
N_CLUTTER = 10
N_DECOYS = 2
SOCKET_FRICTION = 0.3
# Colours: grey on grey. The socket walls are a few levels darker than the board; the
# decoys are the socket's copy. Measured share and contrast: docs/notebook/connector.md.
BOARD_COLOR = (0.46, 0.47, 0.45, 1.0)
SOCKET_COLOR = (0.53, 0.54, 0.52, 1.0)
PLUG_COLOR = (0.12, 0.12, 0.13, 1.0)
HOUSING_COLOR = (0.20, 0.20, 0.22, 1.0)


def _rot2(yaw, v):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


# ----------------------------------------------------------------------------- task
class ConnectorTask(C.Task):
    """A 12 x 6 mm plug into a four-wall socket on a cluttered board (module docstring)."""
    name = "connector"
    clearance_m = 0.0008                 # total (opening minus plug), 0.4 mm a side
    tool_link = "plug"
    tool_tip_in_hand_m = FINGERTIP_IN_HAND_M + PLUG_TIP_PAST_FINGERS_M
    socket_range_m = 0.015               # socket centre +-15 mm on x and y
    socket_yaw_range_rad = math.radians(20)
    start_range_m = 0.012                # plug start +-12 mm (x and y) around the socket
    start_height_m = (0.015, 0.030)      # plug bottom above the wall top
    start_yaw_error_rad = math.radians(1.0)
    # The expert's eye servos on the socket until it is within this: five times the
    # 0.3-0.4 mm passive capture (touch must finish the job), well inside the 3.4 mm
    # half-opening on the short axis (the centre-of-pressure walk needs the plug's
    # centre over the opening to point the right way). Measured: 2.5 mm left 4 of 200
    # seeds walking in slow cycles on a wall top past the 100 s timeout.
    vision_deadband_m = 0.0020
    workspace_lo = np.array([0.45, -0.10, 0.0])
    workspace_hi = np.array([0.65, 0.10, 0.20])
    # 04_rollout's force-aware clamp: the seat needs a 4.5-5 N press, 9-10 mm of lead at
    # K_z = 500 N/m. 9.2 mm (4.6 N static) is about the expert's largest lead (9.18 mm
    # over 200 demonstrations: it succeeds at about 4.6 N) and leaves 0.4 N under the
    # 5 N abort for a deepening step's transient and the side load: on tuning seeds
    # 5000-5049 (n_action 2) 9.9 mm seated 39/50 (8 aborts on the socket at 5.00-5.02 N),
    # 9.5 mm 40/50, 9.2 mm 43/50 (docs/notebook/connector.md, 2026-12-23 night).
    max_z_lead_m = 0.0092
    # 04_rollout's lateral-lead clamp in contact: the target stays within 0.6 mm of the
    # plug sideways (0.9 N at K_xy = 1500 N/m, the expert walk's own bound), so a policy
    # pressing the seated plug cannot push it into a wall past the 5 N limit with an xy
    # target that has drifted (docs/notebook/connector.md: 0/20 seated without, 7/20 with, same policy).
    max_xy_lead_m = 0.0006
    # 04_rollout's press-step clamp in contact: a target at most 0.3 mm below the one
    # before (0.15 N a step at K_z), so the press on the seated plug rises to its band
    # without a transient past 5 N. Off, 11 of 26 held-out failures were that press; on
    # tuning seeds 5000-5049 off / 0.6 / 0.3 / 0.15 mm seated 43 / 40 / 46 / 45 of 50,
    # held out 174/200 off and 184/200 at 0.3 mm (docs/notebook/connector.md, 2026-12-23 late).
    max_press_step_m = 0.0003
    # 04_rollout decides again after 2 of each chunk's 16 actions, not 4: with 4 the
    # approach stalls 4-9 mm off in x while the frozen encoder still reads the offset
    # (diagnostics/estimate_trace.py), and 10 of 50 tuning rollouts end beside the
    # socket; with 2 (or 1), 3 of 50 (33/50 -> 39/50 seated, the z lead at 9.9 mm).
    n_action = 2

    def tool_xml(self):
        """The plug link: origin = the plug's bottom face centre (the TCP), axes the
        hand's (z out of the gripper), so plug and housing lie at negative z."""
        px, py, pz = PLUG_SIZE_M
        hx, hy, hz = HOUSING_SIZE_M
        plug_c, house_c = -pz / 2, -pz - hz / 2
        m = PLUG_MASS_KG + HOUSING_MASS_KG
        return f"""  <link name="plug">
    <inertial><origin xyz="0 0 {-0.03}"/><mass value="{m}"/>
      <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="2e-6"/></inertial>
    <visual><origin xyz="0 0 {plug_c}"/><geometry><box size="{px} {py} {pz}"/></geometry>
      <material name="plug_black"><color rgba="{' '.join(map(str, PLUG_COLOR))}"/></material></visual>
    <visual><origin xyz="0 0 {house_c}"/><geometry><box size="{hx} {hy} {hz}"/></geometry>
      <material name="housing_grey"><color rgba="{' '.join(map(str, HOUSING_COLOR))}"/></material></visual>
    <collision><origin xyz="0 0 {plug_c}"/><geometry><box size="{px} {py} {pz}"/></geometry></collision>
    <collision><origin xyz="0 0 {house_c}"/><geometry><box size="{hx} {hy} {hz}"/></geometry></collision>
  </link>"""

    # --- scene
    def build(self, rng):
        p, cid = self.p, self.cid
        self.floor_z = 2 * BOARD_HALF_M[2]
        self.top_z = self.floor_z + SOCKET_DEPTH_M
        self.socket_xy = BOARD_CENTRE_XY + rng.uniform(-self.socket_range_m, self.socket_range_m, 2)
        self.socket_yaw = float(rng.uniform(-self.socket_yaw_range_rad, self.socket_yaw_range_rad))
        self.socket_quat = quat_from_axis_angle([0, 0, 1], self.socket_yaw)
        c = self.clearance_m
        self.half_open = np.array([(PLUG_SIZE_M[0] + c) / 2, (PLUG_SIZE_M[1] + c) / 2])
        # the fixture: board and walls, one static body in the socket frame
        halves, centres = self._socket_walls()
        bx, by, bz = BOARD_HALF_M
        board_c = _rot2(-self.socket_yaw, BOARD_CENTRE_XY - self.socket_xy)
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * 5, halfExtents=[[bx, by, bz]] + halves,
            collisionFramePositions=[[*board_c, bz - self.floor_z]] + centres,
            collisionFrameOrientations=[list(quat_from_axis_angle([0, 0, 1], -self.socket_yaw))]
            + [[0, 0, 0, 1]] * 4, physicsClientId=cid)
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX] * 5, halfExtents=[[bx, by, bz]] + halves,
            visualFramePositions=[[*board_c, bz - self.floor_z]] + centres,
            visualFrameOrientations=[list(quat_from_axis_angle([0, 0, 1], -self.socket_yaw))]
            + [[0, 0, 0, 1]] * 4,
            rgbaColors=[BOARD_COLOR] + [SOCKET_COLOR] * 4, physicsClientId=cid)
        self.fixture_id = p.createMultiBody(0, col, vis, [*self.socket_xy, self.floor_z],
                                            self.socket_quat, physicsClientId=cid)
        p.changeDynamics(self.fixture_id, -1, lateralFriction=SOCKET_FRICTION, restitution=0.0,
                         physicsClientId=cid)
        self.decoy_xy = self._place_decoys(rng)
        self.clutter = self._place_clutter(rng)
        self.clutter_ids = [self._clutter_body(self.clutter)]
        start_xy = self.socket_xy + rng.uniform(-self.start_range_m, self.start_range_m, 2)
        start_z = self.top_z + rng.uniform(*self.start_height_m)
        start_yaw = self.socket_yaw + rng.uniform(-self.start_yaw_error_rad, self.start_yaw_error_rad)
        self._phase = 0
        self._seat_since_t = None
        self._checked_at = -1
        self._success = False
        return np.r_[start_xy, start_z], C.down_quat(start_yaw), HOUSING_SIZE_M[1]

    def _socket_walls(self):
        """Half extents and centres (socket frame, z from the floor) of the four walls."""
        ox, oy = self.half_open
        t, d = WALL_THICKNESS_M, SOCKET_DEPTH_M
        halves = [[ox + t, t / 2, d / 2]] * 2 + [[t / 2, oy, d / 2]] * 2
        centres = [[0, oy + t / 2, d / 2], [0, -oy - t / 2, d / 2],
                   [ox + t / 2, 0, d / 2], [-ox - t / 2, 0, d / 2]]
        return halves, centres

    def _socket_visual_array(self, xys, yaws):
        """The walls of sockets at world xys / yaws as one visual shape array (for a body
        at the world origin, at floor height)."""
        halves, centres = self._socket_walls()
        H, P, Q = [], [], []
        for xy, yaw in zip(xys, yaws):
            q = list(quat_from_axis_angle([0, 0, 1], yaw))
            for h, c in zip(halves, centres):
                H.append(h)
                P.append([*(np.asarray(xy) + _rot2(yaw, c[:2])), c[2]])
                Q.append(q)
        return self.p.createVisualShapeArray(
            [self.p.GEOM_BOX] * len(H), halfExtents=H, visualFramePositions=P,
            visualFrameOrientations=Q, rgbaColors=[SOCKET_COLOR] * len(H), physicsClientId=self.cid)

    def _place_decoys(self, rng):
        """N_DECOYS visual-only sockets 50-85 mm from the real one, 40 mm apart."""
        xys = []
        while len(xys) < N_DECOYS:
            ang, rad = rng.uniform(0, 2 * math.pi), rng.uniform(0.050, 0.085)
            xy = self.socket_xy + rad * np.array([math.cos(ang), math.sin(ang)])
            if all(np.linalg.norm(xy - o) > 0.040 for o in xys):
                xys.append(xy)
        yaws = list(rng.uniform(-math.pi, math.pi, N_DECOYS))
        vis = self._socket_visual_array(xys, yaws)
        self.decoy_id = self.p.createMultiBody(0, -1, vis, [0, 0, self.floor_z],
                                               physicsClientId=self.cid)
        return np.array(xys)

    def _place_clutter(self, rng):
        """N_CLUTTER boxes: (centre xy, yaw, half extents, rgba), 35-110 mm from the
        socket and 20 mm clear of the decoys. At most 12 mm tall: the wrist camera looks
        past them, and the fingertips, 22 mm above the plug's bottom, clear them."""
        boxes = []
        while len(boxes) < N_CLUTTER:
            ang, rad = rng.uniform(0, 2 * math.pi), rng.uniform(0.035, 0.110)
            xy = self.socket_xy + rad * np.array([math.cos(ang), math.sin(ang)])
            half = np.r_[rng.uniform(0.003, 0.010, 2), rng.uniform(0.002, 0.006)]
            grey = rng.uniform(0.25, 0.65)
            rgba = (*np.clip(grey + rng.uniform(-0.05, 0.05, 3), 0, 1), 1.0)
            if all(np.linalg.norm(xy - d) > 0.020 for d in self.decoy_xy):
                boxes.append((xy, float(rng.uniform(-math.pi, math.pi)), half, rgba))
        return boxes

    def _clutter_body(self, boxes):
        p, cid = self.p, self.cid
        H = [list(b[2]) for b in boxes]
        P = [[*b[0], b[2][2]] for b in boxes]
        Q = [list(quat_from_axis_angle([0, 0, 1], b[1])) for b in boxes]
        col = p.createCollisionShapeArray([p.GEOM_BOX] * len(boxes), halfExtents=H,
                                          collisionFramePositions=P,
                                          collisionFrameOrientations=Q, physicsClientId=cid)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * len(boxes), halfExtents=H,
                                       visualFramePositions=P, visualFrameOrientations=Q,
                                       rgbaColors=[b[3] for b in boxes], physicsClientId=cid)
        return p.createMultiBody(0, col, vis, [0, 0, self.floor_z], physicsClientId=cid)

    # --- privileged state
    def plug_in_socket_frame(self):
        """The TCP (plug bottom centre) in the socket frame: x, y and height above the floor."""
        x, _, _, _ = self.env.robot.tcp_pose()
        d = _rot2(-self.socket_yaw, x[:2] - self.socket_xy)
        return np.array([d[0], d[1], x[2] - self.floor_z])

    def target_offset_m(self):
        return self.plug_in_socket_frame()[:2]

    def target_xyz(self):
        return np.r_[self.socket_xy, self.top_z]

    def view_target(self):
        return np.r_[self.socket_xy, 0.05]

    def robot_contacts(self):
        """Contacts of the robot, by link: dict(plug_fixture, other_fixture, clutter) as
        counts. 'other_fixture' is any robot link but the plug touching board or socket."""
        p, cid, r = self.p, self.cid, self.env.robot
        fix = p.getContactPoints(r.id, self.fixture_id, physicsClientId=cid)
        plug = sum(c[3] == r.tool_link for c in fix)
        clutter = sum(len(p.getContactPoints(r.id, b, physicsClientId=cid)) for b in self.clutter_ids)
        return dict(plug_fixture=plug, other_fixture=len(fix) - plug, clutter=clutter)

    def seat_state(self):
        """-> dict(seated, pressed, by_link): the three parts of the success rule now."""
        h = self.plug_in_socket_frame()
        seated = bool(h[2] <= SEAT_TOLERANCE_M and np.all(np.abs(h[:2]) < self.half_open))
        fz = float(self.env._ft[2])
        pressed = SEAT_FORCE_BAND_N[0] <= fz <= SEAT_FORCE_BAND_N[1]
        c = self.robot_contacts()
        by_link = c["plug_fixture"] > 0 and c["other_fixture"] == 0 and c["clutter"] == 0
        return dict(seated=seated, pressed=pressed, by_link=by_link)

    def success(self):
        """Seated, pressed and by link (seat_state) for SEAT_HOLD_S in a row. Evaluated
        once per control step (env.t); later calls in the same step return the same."""
        n = self.env._n_phys
        if n != self._checked_at:
            self._checked_at = n
            s = self.seat_state()
            if s["seated"] and s["pressed"] and s["by_link"]:
                if self._seat_since_t is None:
                    self._seat_since_t = self.env.t
                self._success = self.env.t - self._seat_since_t >= SEAT_HOLD_S - 1e-9
            else:
                self._seat_since_t, self._success = None, False
        return self._success

    def phase_now(self):
        """approach (0) until the plug touches the fixture, search (1), insertion (2) once
        its centre is over the opening and its bottom 1 mm below the wall top, done (3)
        on success (Task.phase keeps it from decreasing)."""
        h = self.plug_in_socket_frame()
        inside = bool(np.all(np.abs(h[:2]) < self.half_open + 1e-4))
        if self.success():
            ph = 3
        elif inside and h[2] < SOCKET_DEPTH_M - 0.001:
            ph = 2
        elif self.p.getContactPoints(self.env.robot.id, self.fixture_id, physicsClientId=self.cid):
            ph = 1
        else:
            ph = 0
        return ph

    def expert(self, rng):
        return ConnectorExpert(self, rng)

    def privileged(self):
        return dict(socket_xy=self.socket_xy.copy(), socket_yaw=float(self.socket_yaw),
                    floor_z=float(self.floor_z), top_z=float(self.top_z),
                    half_opening_m=self.half_open.copy(), decoy_xy=self.decoy_xy.copy(),
                    plug_in_socket=self.plug_in_socket_frame())

    def add_perturbations(self, kinds, rng):
        p, cid = self.p, self.cid
        if "distractor" in kinds:
            # Look-alikes, all visual-only: two loose plugs lying on the board 60-90 mm
            # from the socket and a third decoy socket 90-110 mm from it.
            for i in range(2):
                ang, rad = rng.uniform(0, 2 * math.pi), rng.uniform(0.06, 0.09)
                xy = self.socket_xy + rad * np.array([math.cos(ang), math.sin(ang)])
                self.visual_box([s / 2 for s in PLUG_SIZE_M], [*xy, self.floor_z + PLUG_SIZE_M[2] / 2],
                                quat_from_axis_angle([0, 0, 1], rng.uniform(0, math.pi)), PLUG_COLOR)
            ang, rad = rng.uniform(0, 2 * math.pi), rng.uniform(0.09, 0.11)
            xy = self.socket_xy + rad * np.array([math.cos(ang), math.sin(ang)])
            p.createMultiBody(0, -1, self._socket_visual_array([xy], [rng.uniform(-math.pi, math.pi)]),
                              [0, 0, self.floor_z], physicsClientId=cid)
        if "occlusion" in kinds:
            # A grey visual-only plate 2.5 cm above the socket, hiding part of it.
            ang = rng.uniform(0, 2 * math.pi)
            xy = self.socket_xy + 0.015 * np.array([math.cos(ang), math.sin(ang)])
            self.visual_box([0.012, 0.012, 0.001], [*xy, self.top_z + 0.025],
                            quat_from_axis_angle([0, 0, 1], ang), (0.5, 0.5, 0.5, 1))


# ----------------------------------------------------------------------------- expert
class ConnectorExpert:
    """Scripted leader for the connector, in PegExpert's mould: every action is a
    function of what the policy observes (the socket as the image shows it, the wrench,
    the motion), with no private noisy estimate, and the first action holds the start.
    It knows the wall top's height (the board stands on the table, as the peg's block
    does) and never rotates (the plug starts within 1 deg of the socket's yaw).

    Stages (the 4th value of act is the phase it is in):
    - approach (0): xy servo on the socket, 15% of the error a step (at most 3 mm) until
      it is inside the 2.0 mm dead band; z a constant 5 mm/s descent, which is also the
      touch-down speed. Contact (fz > 1 N) on the wall top starts the search; a plug that
      slides straight in (its bottom 0.8 mm below the wall top) goes on to insert.
    - search (1): press with a regulated 1.5 N and step walk_step_m away from the centre
      of pressure on each socket axis that bears on a wall. With the 01_collect wrench
      (tool on environment, TCP frame, moments about the plug's bottom centre), a
      support force F at r = (rx, ry) reads fz = F, tx = F ry, ty = -F rx, so
      r = (-ty / fz, tx / fz). That points at the wall the plug rests on only while the
      plug's centre is over the opening, which the dead band and a 3 mm box around the
      socket as seen keep true. The CoP is read only with the side force released
      (relaxed_side_force_n), and the walk's side lead is bounded (0.9 N).
    - insert (2): the plug dropped 0.8 mm: follow its xy (no side load on the walls)
      and descend at 2 mm/s, the slow final approach, until the floor pushes back.
    - seat (2): regulate the press to 4.75 N, the middle of the success band, closing
      30% of the force error a step through the z target (K_z: 1 mm = 0.5 N)."""

    contact_force_n = 1.0
    press_force_n = 1.5             # search press on the wall top
    seat_force_n = 4.75             # middle of SEAT_FORCE_BAND_N
    force_gain = 0.3                # fraction of the force error closed per step
    drop_m = 0.0008                 # plug bottom below contact height: it entered
    xy_gain = 0.15
    max_step_m = 0.003              # at most 30 mm/s
    approach_speed_mps = 0.005
    seat_speed_mps = 0.002          # final approach to the floor
    walk_step_m = 0.0003            # per socket axis per step; < the ~0.6 mm window
    # The CoP is read only while the side force is small. A side force F_lat (friction
    # of the walk) is balanced by the arm at the hand, about 0.14 m above the plug's
    # face, and the wrist's moment balance then moves the contact load by about
    # 0.14 m x F_lat / fz, toward the corner the walk drags: with fz = 1.5 N and
    # friction 0.15 that is 2 cm, past the plug's edge (measured: the CoP jumped
    # between opposite corners each step and the walk cycled in place). Above this
    # force the expert first sets its xy target on the plug, which releases the load.
    relaxed_side_force_n = 0.15
    max_walk_lead_m = 0.0006        # 0.9 N of side push at most (K_xy = 1500 N/m)
    # Past the opening's edge (3.4 mm on the short axis) the CoP points away from it, and
    # a walk that got there ran off the wall and dropped the plug on the board outside
    # (measured: 6 of 200 seeds without this bound).
    search_box_m = 0.003
    # |CoP| per socket axis below which no wall bears on that side: a plug on one long
    # wall has |ry| about 2.7 mm, on one short wall |rx| about 5.5 mm
    cop_min_m = np.array([0.0015, 0.0010])

    def __init__(self, task, rng):
        self.task, self.env = task, task.env
        self.aim_xy = task.socket_xy.copy()     # what the eye sees (the true socket)
        self.yaw = task.socket_yaw              # the socket's axes, as the image shows them
        self.deadband_m = task.vision_deadband_m
        pos, quat, grip = self.env.commanded()
        self.pos, self.quat, self.grip = pos.copy(), quat.copy(), grip
        self.stage = "approach"
        self.z_contact = None
        self.walk_steps = 0
        self.held_first = False             # the first action holds the start (PegExpert)

    def _ret(self, ph):
        return self.pos.copy(), self.quat.copy(), self.grip, ph

    def act(self, obs):
        dt = 1.0 / C.CONTROL_HZ
        top = self.task.top_z
        x, f = obs["tcp_pos"], obs["wrench"]
        fz = f[2]
        if not self.held_first:
            self.held_first = True
            return self._ret(0)
        if self.stage == "approach":
            if x[2] < top - self.drop_m:          # slid in with no wall contact
                self.stage = "insert"
            elif fz > self.contact_force_n:
                self.stage, self.z_contact = "search", x[2]
            else:
                d_xy = self.aim_xy - self.pos[:2]
                if np.linalg.norm(d_xy) > self.deadband_m:
                    step = self.xy_gain * d_xy
                    n = np.linalg.norm(step)
                    self.pos[:2] += step * min(1.0, self.max_step_m / n)
                self.pos[2] -= self.approach_speed_mps * dt
                return self._ret(0)
        if self.stage == "search":
            if x[2] < self.z_contact - self.drop_m:
                self.stage = "insert"
            else:
                self.pos[2] -= self.force_gain * (self.press_force_n - fz) / C.K_Z_N_PER_M
                relaxed = np.linalg.norm(f[:2]) < self.relaxed_side_force_n
                if not relaxed:
                    self.pos[:2] = x[:2]          # release the side load, read next step
                elif fz > 0.5:
                    R = quat_to_matrix(obs["tcp_quat"], normalize=False)
                    r_world = (R @ np.array([-f[4] / fz, f[3] / fz, 0.0]))[:2]
                    r_sock = _rot2(-self.yaw, r_world)
                    dirs = np.where(np.abs(r_sock) > self.cop_min_m, -np.sign(r_sock), 0.0)
                    self.pos[:2] += _rot2(self.yaw, dirs * self.walk_step_m)
                    self.walk_steps += bool(np.any(dirs != 0))
                # the walk stays where the CoP is meaningful: the plug's centre over the
                # opening, as the socket is seen (the image), never more than
                # search_box_m from its centre on either socket axis
                d = _rot2(-self.yaw, self.pos[:2] - self.aim_xy)
                self.pos[:2] = self.aim_xy + _rot2(self.yaw, np.clip(d, -self.search_box_m,
                                                                     self.search_box_m))
                # a bounded lateral lead: a plug caught on a wall edge is pushed with at
                # most K_xy x max_walk_lead_m, far below the 5 N abort
                lead = self.pos[:2] - x[:2]
                n = np.linalg.norm(lead)
                if n > self.max_walk_lead_m:
                    self.pos[:2] = x[:2] + lead * (self.max_walk_lead_m / n)
                return self._ret(1)
        if self.stage == "insert":
            self.pos[:2] = x[:2]
            if fz > self.contact_force_n:
                self.stage = "seat"
            else:
                # a bounded lead: at most the search press below the plug
                self.pos[2] = max(self.pos[2] - self.seat_speed_mps * dt,
                                  x[2] - self.press_force_n / C.K_Z_N_PER_M)
                return self._ret(2)
        # seat: hold xy where the plug is, regulate the press
        self.pos[:2] = x[:2]
        self.pos[2] -= self.force_gain * (self.seat_force_n - fz) / C.K_Z_N_PER_M
        return self._ret(2)

