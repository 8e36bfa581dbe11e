"""The peg-in-hole task (paper Sec. VII-A, VII-B): the worked example of a task.

A round peg (r = 10 mm, a fixed link of the hand: 01_collect's default tool) above a
square hole of 0.1 mm total clearance in a block on the table; the hole's centre and yaw
are randomised per seed, and the peg starts 20-40 mm from it, beyond the reach of touch,
so the policy has to look. PegTask is the world (scene, randomisation, privileged phase
and success rules, visual perturbations); PegExpert is the scripted leader that servos on
the hole it sees and finds the rest by touch. Both implement 01_collect's Task interface,
which is where the robot, its impedance controller, the F/T sensor and the camera live;
tasks/connector.py and tasks/erase.py follow the same shape (docs/adding_a_task.md).

Frames and signs are 01_collect's: world z up; TCP frame = the peg tip with the hand's
axes, z out of the gripper (down); the wrench is the tool's on the environment in the
TCP frame, fz > 0 pressing. The hole frame has its origin at the centre of the opening
on the block's top face, x and y along the walls.

Run (through 01_collect, which registers this task as "peg"):
    python 01_collect.py --task peg --episodes 200 --out data/peg --seed 0 --workers 2
"""
import math

import numpy as np

from lib import import_stage
from lib.rotations import quat_from_axis_angle

C = import_stage("01_collect")


HOLE_COLOR = (0.85, 0.55, 0.20, 1.0)
HOLE_FLOOR_COLOR = (0.08, 0.08, 0.08, 1.0)
HOLE_RIM_COLOR = (0.25, 0.15, 0.08, 1.0)


class PegTask(C.Task):
    """Round peg (r = 10 mm, implicit cylinder) into a square hole built from 4 boxes.

    Why round: a round peg removes the yaw alignment that a square peg needs at
    sub-millimetre clearance (about 0.6 deg at 0.2 mm for a 20 mm peg, by geometry), which the policy,
    seeing only pose increments and an 80 px image, could not estimate; the contact
    problem (finding and entering the opening) stays. The clearance is the total (hole
    width minus peg diameter), so the peg centre must come within clearance/2 of the
    hole centre on each axis before it can drop in.
    """
    name = "peg"
    clearance_m = 0.0001
    hole_depth_m = 0.035
    block_half_m = 0.045
    insert_depth_m = 0.015              # success: peg tip this far below the block top
    hole_nominal_xy = np.array([0.55, 0.0])
    hole_range_m = 0.012                # hole centre +-12 mm on x and y
    hole_yaw_range_rad = math.radians(10)
    # TCP start: 20-40 mm from the hole (radius uniform, direction uniform). Touch alone
    # finds the opening only while the peg still overlaps it (the centre of pressure then
    # points to it): 19/20 at 8 mm, 4/20 at 22 mm, 0/20 at 26 mm (the expert without its
    # visual approach, 40 s). So at 20-40 mm the image is what says where to go.
    start_offset_m = (0.020, 0.040)
    # TCP start height above the block top: high enough that the peg never hides most of
    # the hole from the off-axis wrist camera (at 3-5 cm, 8 of 200 starts showed under
    # half of the opening and its rim; at 5-7 cm every start shows at least 53%:
    # tools/bench.py collect, hole_visibility)
    start_height_m = (0.05, 0.07)
    start_yaw_range_rad = math.radians(10)
    # The expert's eye sees the hole (as the wrist image does) and servos on it until the
    # measured error is below vision_deadband_m: "close enough to feel for it". The rest
    # is left to touch, so the approach ends 2.5-3 mm off (more than the 1.2 mm passive
    # capture range) in all but the episodes that start inside the dead band. Its action
    # is a function of what the image shows, with no noise and no private estimate, so
    # the image is the best predictor of it (see PegExpert).
    vision_deadband_m = 0.003
    est_yaw_noise_rad = math.radians(1.0)   # the expert's hole yaw (walk axes): +-1 deg
    workspace_lo = np.array([0.45, -0.10, 0.0])
    workspace_hi = np.array([0.65, 0.10, 0.20])
    # 04_rollout's lateral-lead clamp in contact: the target stays within 0.6 mm of the TCP
    # sideways (0.9 N at K_xy; the walk's own 0.4 mm steps pass). In the hole a policy's
    # xy target drifted 1-2.6 mm and pushed the peg into a wall past 5 N; the expert
    # follows the peg sideways there. Measured on tuning seeds 5000-5099, one checkpoint:
    # 93/100 without (7 force aborts), 100/100 with (RESULTS.md).
    max_xy_lead_m = 0.0006

    def build(self, rng):
        p, cid = self.p, self.cid
        self.hole_xy = self.hole_nominal_xy + rng.uniform(-self.hole_range_m, self.hole_range_m, 2)
        self.hole_yaw = rng.uniform(-self.hole_yaw_range_rad, self.hole_yaw_range_rad)
        self.hole_quat = quat_from_axis_angle([0, 0, 1], self.hole_yaw)
        self.top_z = self.hole_depth_m
        w = 2 * C.PEG_RADIUS_M + self.clearance_m          # opening width
        self.half_w = w / 2
        B, D = self.block_half_m, self.hole_depth_m
        a = (B - w / 2) / 2                              # half thickness of a wall
        halves = [[B, a, D / 2], [B, a, D / 2], [a, w / 2, D / 2], [a, w / 2, D / 2]]
        centres = [[0, w / 2 + a, D / 2], [0, -w / 2 - a, D / 2],
                   [w / 2 + a, 0, D / 2], [-w / 2 - a, 0, D / 2]]
        col = p.createCollisionShapeArray([p.GEOM_BOX] * 4, halfExtents=halves,
                                          collisionFramePositions=centres, physicsClientId=cid)
        self._hole_geometry = (halves, centres, w, D)
        vis = self._hole_visual(*self._hole_geometry)
        self.hole_id = p.createMultiBody(0, col, vis, [*self.hole_xy, 0.0], self.hole_quat,
                                         physicsClientId=cid)
        p.changeDynamics(self.hole_id, -1, lateralFriction=0.5, restitution=0.0,
                         physicsClientId=cid)
        r, ang = rng.uniform(*self.start_offset_m), rng.uniform(0.0, 2 * math.pi)
        start_xy = self.hole_xy + r * np.array([math.cos(ang), math.sin(ang)])
        start_z = self.top_z + rng.uniform(*self.start_height_m)
        start_yaw = rng.uniform(-self.start_yaw_range_rad, self.start_yaw_range_rad)
        self._phase = 0
        return np.r_[start_xy, start_z], C.down_quat(start_yaw), 2 * C.PEG_RADIUS_M

    def _hole_visual(self, halves, centres, w, D):
        """The block's look: 4 walls, a dark hole floor and a dark 5 mm rim band around
        the opening on the top, so the hole still shows around the peg near contact."""
        r_m, hz = 0.005, 0.0002
        o = w / 2 + r_m / 2
        rim_halves = [[w / 2 + r_m, r_m / 2, hz], [w / 2 + r_m, r_m / 2, hz],
                      [r_m / 2, w / 2, hz], [r_m / 2, w / 2, hz]]
        rim_centres = [[0, o, D + hz], [0, -o, D + hz], [o, 0, D + hz], [-o, 0, D + hz]]
        return self.p.createVisualShapeArray(
            [self.p.GEOM_BOX] * 9, halfExtents=halves + [[w / 2, w / 2, 0.0005]] + rim_halves,
            visualFramePositions=centres + [[0, 0, 0.001]] + rim_centres,
            rgbaColors=[HOLE_COLOR] * 4 + [HOLE_FLOOR_COLOR] + [HOLE_RIM_COLOR] * 4,
            physicsClientId=self.cid)

    def tip_in_hole_frame(self):
        x, _, _, _ = self.env.robot.tcp_pose()
        d = x[:2] - self.hole_xy
        c, s = math.cos(self.hole_yaw), math.sin(self.hole_yaw)
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], x[2] - self.top_z])

    def target_offset_m(self):
        return self.tip_in_hole_frame()[:2]

    def target_xyz(self):
        return np.r_[self.hole_xy, self.top_z]

    def view_target(self):
        return np.r_[self.hole_xy, 0.05]

    def success(self):
        h = self.tip_in_hole_frame()
        return bool(h[2] <= -self.insert_depth_m and abs(h[0]) < self.half_w
                    and abs(h[1]) < self.half_w)

    def phase_now(self):
        h = self.tip_in_hole_frame()
        inside = abs(h[0]) < self.half_w + 1e-4 and abs(h[1]) < self.half_w + 1e-4
        if self.success():
            ph = 3
        elif inside and h[2] < -0.001:
            ph = 2
        elif self.p.getContactPoints(self.env.robot.id, self.hole_id, physicsClientId=self.cid):
            ph = 1
        else:
            ph = 0
        return ph

    def expert(self, rng):
        return PegExpert(self, rng)

    def privileged(self):
        return dict(hole_xy=self.hole_xy.copy(), hole_yaw=float(self.hole_yaw), top_z=float(self.top_z),
                    half_width_m=float(self.half_w), tip_in_hole=self.tip_in_hole_frame())

    def add_perturbations(self, kinds, rng):
        p, cid = self.p, self.cid
        self.decoy_xy = []      # world xy (m) of the look-alike blocks, for diagnostics only
        if "distractor" in kinds:
            # Look-alikes: two loose blue pegs (7-11 cm from the hole) and a decoy block
            # identical to the real one (11-13 cm), all visual-only, in the wrist camera's
            # view at the start.
            for i in range(3):
                ang = rng.uniform(0, 2 * math.pi)
                rad = rng.uniform(0.07, 0.11) if i < 2 else rng.uniform(0.11, 0.13)
                xy = self.hole_xy + rad * np.array([math.cos(ang), math.sin(ang)])
                if i < 2:
                    vs = p.createVisualShape(p.GEOM_CYLINDER, radius=C.PEG_RADIUS_M,
                                             length=C.PEG_LENGTH_M, rgbaColor=(0.15, 0.35, 0.85, 1),
                                             physicsClientId=cid)
                    q = p.getQuaternionFromEuler([math.pi / 2, 0, rng.uniform(0, math.pi)])
                    p.createMultiBody(0, -1, vs, [*xy, C.PEG_RADIUS_M], q, physicsClientId=cid)
                else:                                # the real block's look, no collision
                    self.decoy_xy.append(xy.copy())
                    q = quat_from_axis_angle([0, 0, 1], rng.uniform(-0.5, 0.5))
                    p.createMultiBody(0, -1, self._hole_visual(*self._hole_geometry), [*xy, 0.0], q,
                                      physicsClientId=cid)
        if "occlusion" in kinds:
            # A grey visual-only plate 2.5 cm above the block, hiding part of the opening.
            ang = rng.uniform(0, 2 * math.pi)
            xy = self.hole_xy + 0.022 * np.array([math.cos(ang), math.sin(ang)])
            self.visual_box([0.02, 0.02, 0.001], [*xy, self.top_z + 0.025],
                            quat_from_axis_angle([0, 0, 1], ang), (0.5, 0.5, 0.5, 1))


class PegExpert:
    """Scripted leader for the peg. Its eye sees the hole's xy (as the wrist image shows
    it); it knows the yaw to +-1 deg and the block's height exactly (it stands on the
    table). Stages: hold the start pose for the first step (as the policy must);
    approach: servo xy on the hole (15% of the error per step) until it is within the
    3 mm dead band (PegTask.vision_deadband_m), while descending at a constant 5 mm/s
    (also the touch-down speed); press with a regulated 1.5 N and walk toward the
    opening along the centre of pressure read from the F/T torque (0.4 mm a step per
    hole axis); once the tip drops 0.8 mm, push in at 8 mm/s with a bounded force.

    Why this expert (measured with the quick-preset SO-TA policy, docs/notebook/peg.md): a
    policy imitates whatever predicts the expert's action best, and what it cannot predict it
    reproduces as noise. Every action here is a function of what the policy observes:
    the hole as seen (approach), the wrench (press and walk), the motion (insertion).
    Two earlier experts were not learnable in the CPU budget. One steered toward a
    private estimate (hole + U(+-4 mm), fixed per episode) with a proportional step:
    each increment was 0.85 times the last, so the pose history predicted the action
    and revealed the private error, and the policy copied its history and ignored the
    image. One servoed on a fresh noisy measurement each step (5 mm std): nothing for
    the history to reveal, but the labels were mostly noise, and the policy learned an
    uncorrected random walk in xy (offset 4.8 -> 9.2 mm). The descent is constant
    because a height-proportional descent needs the height from 80 px, which a
    CPU-budget policy did not learn (it hit the block at 30 mm/s).

    Centre of pressure: when the peg rests on one rim of the opening, the support acts
    at the peg's edge on that side. With the wrench convention of this file (tool on
    environment, TCP frame), a support force F at r = (rx, ry) from the tip centre reads
    fz = F, tx = F ry, ty = -F rx, so r = (-ty / fz, tx / fz): move away from it."""

    press_force_n = 1.5
    contact_force_n = 1.0
    drop_m = 0.0008                  # tip below contact height: it entered the opening
    xy_gain = 0.15                   # fraction of the xy error closed per 0.1 s step
    max_step_m = 0.003               # at most 30 mm/s
    approach_speed_mps = 0.005       # constant descent speed = speed at first touch
    insert_speed_mps = 0.008
    walk_step_m = 0.0004             # per hole axis per 0.1 s: a third of the capture range
    cop_min_m = 0.002                # |CoP| below this: no rim on that axis

    def __init__(self, task, rng):
        self.task, self.env = task, task.env
        self.aim_xy = task.hole_xy.copy()       # what the eye sees (the true hole)
        self.deadband_m = task.vision_deadband_m
        self.est_yaw = task.hole_yaw + rng.uniform(-task.est_yaw_noise_rad, task.est_yaw_noise_rad)
        pos, quat, grip = self.env.commanded()
        self.pos, self.quat, self.grip = pos.copy(), quat.copy(), grip
        self.stage = "approach"
        self.z_contact = None
        self.walk_steps = 0               # steps with a lateral, F/T-guided move
        # The first action holds the start pose, as the policy's must: the policy's first
        # window has no motion yet (02_preprocess pads with step 1, whose increment is the
        # step-0 action). If the expert moved at once, its first increment would reveal
        # the direction to the hole in every training window, and a policy that copies it
        # (causal confusion) would find nothing to copy in closed loop.
        self.held_first = False

    def _hole_to_world(self, v):
        c, s = math.cos(self.est_yaw), math.sin(self.est_yaw)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])

    def _world_to_hole(self, v):
        c, s = math.cos(self.est_yaw), math.sin(self.est_yaw)
        return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]])

    def act(self, obs):
        dt = 1.0 / C.CONTROL_HZ
        top = self.task.top_z
        x = obs["tcp_pos"]
        f = obs["wrench"]
        fz = f[2]
        if not self.held_first:
            self.held_first = True
            return self.pos.copy(), self.quat.copy(), self.grip, 0
        if self.stage == "approach":
            # xy: visual servoing on the hole as seen: each step closes a fixed fraction
            # of the error, until it is inside the dead band (PegTask.vision_deadband_m).
            d_xy = self.aim_xy - self.pos[:2]
            step_xy = np.zeros(2)
            if np.linalg.norm(d_xy) > self.deadband_m:
                step_xy = self.xy_gain * d_xy
                n = np.linalg.norm(step_xy)
                if n > self.max_step_m:
                    step_xy *= self.max_step_m / n
            # z: a constant, slow descent until the F/T reads contact. A proportional
            # descent would need the height, which only vision gives; a CPU-budget policy
            # (quick preset) does not learn that from 80 px in minutes, and a fast touch
            # trips the 5 N limit (20 mm/s: 6.5 N filtered; 3 mm/s: 1.2 N).
            dz = self.approach_speed_mps * dt
            if x[2] < top - self.drop_m:          # slid in with no rim contact (captured)
                self.stage = "insert"
            elif fz > self.contact_force_n:
                self.stage = "press"
                self.z_contact = x[2]
            else:
                self.pos[:2] += step_xy
                self.pos[2] -= dz
                return self.pos.copy(), self.quat.copy(), self.grip, 0
        if self.stage == "press":
            if x[2] < self.z_contact - self.drop_m:
                self.stage = "insert"
            else:
                # force regulation: close 30% of the force error per step via the offset
                self.pos[2] -= 0.3 * (self.press_force_n - fz) / C.K_Z_N_PER_M
                if fz > 0.5:
                    R = C.quat_to_mat(obs["tcp_quat"])
                    r_tcp = np.array([-f[4] / fz, f[3] / fz, 0.0])
                    r_hole = self._world_to_hole((R @ r_tcp)[:2])
                    # a constant step away from the rim on each hole axis that bears
                    # on one: a function of the current wrench alone
                    dirs = np.where(np.abs(r_hole) > self.cop_min_m, -np.sign(r_hole), 0.0)
                    self.pos[:2] += self._hole_to_world(dirs * self.walk_step_m)
                    self.walk_steps += bool(np.any(dirs != 0))
                return self.pos.copy(), self.quat.copy(), self.grip, 1
        if self.stage == "insert":
            # follow the peg sideways (no side load on the walls), push down with a
            # bounded lead so the force stays near press_force_n
            self.pos[:2] = x[:2]
            self.pos[2] = max(self.pos[2] - self.insert_speed_mps * dt,
                              x[2] - self.press_force_n / C.K_Z_N_PER_M,
                              top - self.task.insert_depth_m - 0.005)
            return self.pos.copy(), self.quat.copy(), self.grip, 2
        return self.pos.copy(), self.quat.copy(), self.grip, 3
