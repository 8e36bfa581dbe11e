"""The erase task: wipe ink marks off a curved surface (paper Sec. "Curved-surface mark
erasing").

The paper's robot wipes a handwritten mark off a vase: it must find the mark, touch
the curved surface, hold a normal force while sliding, and lift off when the ink is
gone. This file builds the same problem behind 01_collect's Task interface, so every
later stage (02_preprocess ... 05_explain) runs on it unchanged (`--task erase`).

The world:
- Surface: a static cylinder lying on its side (a vase on its side), an exact implicit
  cylinder (URDF_USE_IMPLICIT_CYLINDER: no hull margin, a closed-form normal). Radius
  0.25-0.40 m, its axis horizontal with a yaw of +-15 deg, its top line at 8-12 cm
  above the floor, placed +-2 cm in x and y.
- Tool: an eraser, a fixed link of the hand (as the peg is, so the wrist F/T reads the
  contact force): a 20 x 30 mm pad, 10 mm thick, on a handle the fingers close on. The
  TCP is the centre of the pad's face; the pad's 30 mm side lies along TCP y, which the
  expert keeps along the cylinder's axis.
- Marks: N_MARKS = 40 ink discs (r = 4 mm, visual only) in an elliptical blob
  (semi-axes 12-20 mm along the arc, 15-30 mm along the axis), its centre at random
  within +-10 mm (arc) and +-15 mm (axis) of the top line's centre. The marks are
  merged into at most 6 bodies (fixed groups of 16, each group one body of its ink and
  one of its erased marks, rebuilt when one of its marks changes state): the physics
  cost grows with the number of bodies, even visual-only ones, and the rendering cost
  with the number of discs, whatever the grouping. Near the end the pad hides part of
  the remaining ink from the wrist camera, as in the paper.
- The erase rule (EraseTask.after_step, each 0.1 s control step, privileged state):
  a mark is erased once the pad covers it (its centre inside the 20 x 30 mm face),
  within ERASE_GAP_M = 1 mm of the face along the tool axis, while the pad-surface
  contact force exceeds ERASE_FORCE_N = 2 N. It is then recoloured to a pale smudge,
  so the wrist camera sees the progress; the ink left is drawn above the smudges, so a
  smudge never hides it (INK_PROUD_M).
- Phases (EraseTask.phases): approach (no contact yet), erase (from the first
  pad-surface contact until the last mark is erased), retreat (all erased, the pad
  still within RETREAT_HEIGHT_M = 2 cm of the surface), done. Success = all marks
  erased AND the pad lifted 2 cm off the surface: the paper's criterion is "all marks
  removed", and the lift-off is its third phase, so the demonstrations contain it.

The safety rule (5 N class): the Env's own rule, unchanged: the episode trips when the
filtered |f| at the wrist exceeds 5 N. Sliding adds friction to the normal force N, so
|f| = N sqrt(1 + mu^2). The pad-surface friction is mu = PAD_FRICTION x
SURFACE_FRICTION = 0.5 (Bullet multiplies the two), and the expert regulates N to
EraseExpert.press_force_n = 3 N: |f| is then 3.35 N, and N stays 1 N above the 2 N
erase threshold. Two more terms count against the limit: the tared F/T is not
compensated for the tool's weight, so tilting the hand to follow the surface reads up
to 1.4 N (MARK_BLOB_SEMI_S_M), and a step of the reference velocity is a step of the
damping force (the expert slows at the raster's corners). Measured over 200 seeds, the
worst filtered |f| of an expert episode is about 4.4 N. So the same 5 N limit that
guards the peg guards the wipe, with no task-specific exception, and 04_rollout's
z-lead clamp is raised for it (EraseTask.max_z_lead_m) so that a policy can press 3 N.

Frames and signs (01_collect's, plus the surface's):
- Surface coordinates (Cylinder): s = arc length from the top line (m, along the
  tangent t0 = (cos yaw, sin yaw, 0) at the top), u = position along the axis
  a = (-sin yaw, cos yaw, 0), h = height above the surface along the outward normal
  n(s) = sin(s / R) t0 + cos(s / R) z.
- The tool frame on the surface (Cylinder.tool_quat): TCP z = -n (into the surface),
  TCP x = the arc tangent, TCP y = -a. At the top, with yaw 0, that is
  01_collect.down_quat(0).
- Normal force from the F/T (normal_force_n): the wrench is the force the tool exerts
  ON the environment, in the TCP frame. Rotated to the world and projected on the
  outward normal it reads MINUS the pushing force (the pad pushes along -n), so
  N = -(R_tcp f) . n. Taking the projection itself as the force flips the sign of the
  force loop: it then presses harder the harder it presses, and runs to its clip.

Controller: 01_collect.impedance_law damps the tracking error against the reference
velocity, F = K e + Lambda D (v_ref - v). With the textbook law, which damps the
absolute velocity (F = K e - Lambda D v), sliding at constant speed leaves a steady
damping force Lambda D v_ref, whose off-diagonal Lambda terms push on the normal
direction too: the normal force then depends on the direction of motion.
tests/test_erase.py measures both laws on the same slide.

Run:
    python 01_collect.py --task erase --episodes 200 --out data/erase --workers 1
writes 200 demonstrations (about 137 steps, 13.6 s each) in a few minutes on one core.
    python tools/bench.py collect --task erase --episodes 200 --workers 1 --out runs/erase_bench
measures the expert over seeds 0-199 and the open-loop ablation on seeds 0-49 (about
8 min on one shared core). Expected (docs/benchmarks.md and docs/notebook/erase.md,
"the erase world and its expert", hold the full table): the expert 200/200, every mark erased, normal force
2.84 N mean with 0.25 N of spread while pressed, 99% of pressed steps in 2-4 N, worst
filtered |f| 4.39 N; open loop 18/50, 47% of the marks (21 force trips; 11 timeouts pressing too
light to erase). tests/test_erase.py measures the sliding law: 0.12 N of spread with
the v_ref damping against 2.6 N with absolute-velocity damping (0.2 N one way, 5.8 N
the other).
"""
import math

import numpy as np

from lib import import_stage
from lib.files import atomic_write
from lib.rotations import matrix_to_quat, quat_angle, quat_to_matrix, slerp

C = import_stage("01_collect")

# ----------------------------------------------------------------------------- config
PAD_HALF_M = (0.010, 0.015, 0.005)     # half sizes along TCP x (arc), y (axis), z (thickness)
PAD_MASS_KG = 0.1
HANDLE_RADIUS_M = 0.008
ERASER_TIP_IN_HAND_M = 0.140            # hand origin -> pad face along hand z
PAD_FRICTION = 1.0                      # Bullet multiplies the two: mu = 1.0 x 0.5
SURFACE_FRICTION = 0.5
SURFACE_RADIUS_M = (0.25, 0.40)
SURFACE_YAW_RAD = math.radians(15)      # axis yaw, +-
SURFACE_TOP_Z_M = (0.08, 0.12)
SURFACE_XY_NOMINAL = np.array([0.55, 0.0])
SURFACE_XY_RANGE_M = 0.02
SURFACE_LENGTH_M = 0.40
N_MARKS = 40
MARKS_PER_BODY = 16                     # PyBullet's most shapes in one visual shape array
MARK_RADIUS_M = 0.004
# Each mark is drawn as a disc 0.2 mm thick, its centre this far above the surface: the ink
# 1.4 mm above the smudges, so that where discs overlap the ink always shows, as on paper,
# where a wiped spot cannot cover the ink beside it. With both at one height the renderer
# kept whichever disc it drew first, and as the marks were erased one by one the smudges
# hid half of the last mark in the wrist frame (8 seeds: 88 of 142 px shown). Its depth
# test is coarse: at 0.3 mm apart 129 of 141 px showed, at 0.9 mm 143 of 146, at 1.4 mm
# all (tests/test_erase.py). The erase rule uses the marks' true places on the surface.
MARK_THICKNESS_M = 0.0002
INK_PROUD_M, SMUDGE_PROUD_M = 0.0015, 0.0001
# The blob: small along the arc, where the pad must tilt to follow the surface, longer
# along the axis, where it need not. The tared F/T is not compensated for the tool's
# weight (10.9 N), so tilting the hand by theta reads 2 m g sin(theta / 2) of force
# that counts against the 5 N limit (1.9 N at 10 deg). Marks within 33 mm of the top
# line keep the tilt below 7.6 deg (1.4 N) at the tightest radius.
MARK_BLOB_SEMI_S_M = (0.012, 0.020)     # blob semi-axis along the arc
MARK_BLOB_SEMI_U_M = (0.015, 0.030)     # along the axis
MARK_CENTRE_RANGE_M = (0.010, 0.015)    # blob centre +- in s and u
ERASE_GAP_M = 0.001                     # mark within 1 mm of the pad face ...
ERASE_FORCE_N = 2.0                     # ... while the contact force exceeds 2 N
RETREAT_HEIGHT_M = 0.02                 # success: all erased and the pad 2 cm off
START_HEIGHT_M = (0.03, 0.04)           # TCP start above the surface top
START_RANGE_M = 0.015                   # TCP start +-15 mm (x, y) around the blob centre
START_YAW_RAD = math.radians(10)
FORCE_BAND_N = (2.0, 4.0)               # "in band": erase threshold .. setpoint + 1 N
CONTACT_N = 0.5                         # "in contact": pad-surface normal force above this

SURFACE_RGBA = (0.82, 0.84, 0.88, 1.0)  # pale glaze
INK_RGBA = (0.08, 0.10, 0.40, 1.0)      # dark blue ink
ERASED_RGBA = (0.70, 0.72, 0.74, 1.0)   # a pale smudge: visible progress, no ink
PAD_RGBA = (0.90, 0.40, 0.45, 1.0)


# ----------------------------------------------------------------------------- geometry
class Cylinder:
    """A horizontal cylinder given by its top line: the point `top` (world, m) on it,
    the axis yaw (rad) and the radius R (m). Surface coordinates (s, u, h): module
    docstring. Used for the true surface (the task) and the expert's estimate."""

    def __init__(self, top, yaw, radius):
        self.top = np.asarray(top, float)
        self.yaw, self.R = float(yaw), float(radius)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        self.t0 = np.array([c, s, 0.0])             # arc tangent at the top line
        self.a = np.array([-s, c, 0.0])             # axis direction
        self.z = np.array([0.0, 0.0, 1.0])
        self.centre = self.top - self.R * self.z    # a point on the axis

    def normal(self, s):
        th = s / self.R
        return math.sin(th) * self.t0 + math.cos(th) * self.z

    def point(self, s, u, h=0.0):
        """World point at arc s, axis u, height h above the surface (m)."""
        return self.centre + u * self.a + (self.R + h) * self.normal(s)

    def coords(self, x):
        """World point(s) (..., 3) -> (s, u, h) arrays."""
        d = np.asarray(x, float) - self.centre
        u = d @ self.a
        th = np.arctan2(d @ self.t0, d @ self.z)
        rho = np.hypot(d @ self.t0, d @ self.z)
        return self.R * th, u, rho - self.R

    def tool_matrix(self, s):
        """Tool axes on the surface at arc s: columns TCP x = tangent, y = -axis, z = -n."""
        n = self.normal(s)
        t = np.cross(self.a, n)            # d point / d s (unit): cos t0 - sin z
        return np.stack([t, np.cross(-n, t), -n], axis=1)

    def tool_quat(self, s):
        return matrix_to_quat(self.tool_matrix(s))

    def normal_stiffness(self, s):
        """Impedance stiffness along the normal (N/m): n^T K n with 01_collect's
        K = diag(K_xy, K_xy, K_z) in world axes."""
        n = self.normal(s)
        return C.K_TRANS_N_PER_M * (n[0] ** 2 + n[1] ** 2) + C.K_Z_N_PER_M * n[2] ** 2


def normal_force_n(wrench, tcp_quat, normal):
    """The pad's pushing force along the surface normal, from the F/T (N, > 0 pressing).
    `wrench` is tool-on-environment in the TCP frame; rotated to the world and projected
    on the outward normal it is minus the push: N = -(R f) . n."""
    R = quat_to_matrix(tcp_quat)
    return -float((R @ np.asarray(wrench[:3], float)) @ np.asarray(normal, float))


def erase_mask(marks_tcp, contact_force_n, pad_half_m=PAD_HALF_M, gap_m=ERASE_GAP_M,
               force_n=ERASE_FORCE_N):
    """The erase rule on marks in the TCP frame (M, 3) m: covered by the face (centre
    inside the face rectangle), within gap_m of the face plane along the tool axis, and
    the pad pressed with more than force_n. -> (M,) bool."""
    m = np.asarray(marks_tcp, float).reshape(-1, 3)
    covered = (np.abs(m[:, 0]) <= pad_half_m[0]) & (np.abs(m[:, 1]) <= pad_half_m[1])
    close = np.abs(m[:, 2]) <= gap_m
    return covered & close & (float(contact_force_n) > force_n)


def eraser_tool_xml():
    """The eraser's <link>: origin = the pad face centre (the TCP), z into the surface.
    Only the pad collides; the handle (where the fingers close) is visual."""
    hx, hy, hz = PAD_HALF_M
    handle_len = ERASER_TIP_IN_HAND_M - 2 * hz - 0.075      # from hand z 0.075 to the pad
    handle_z = -2 * hz - handle_len / 2
    return f"""  <link name="eraser">
    <inertial><origin xyz="0 0 {-hz}"/><mass value="{PAD_MASS_KG}"/>
      <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>
    <visual><origin xyz="0 0 {-hz}"/><geometry><box size="{2 * hx} {2 * hy} {2 * hz}"/></geometry>
      <material name="pad_pink"><color rgba="{' '.join(map(str, PAD_RGBA))}"/></material></visual>
    <visual><origin xyz="0 0 {handle_z}"/>
      <geometry><cylinder radius="{HANDLE_RADIUS_M}" length="{handle_len}"/></geometry>
      <material name="handle_grey"><color rgba="0.4 0.4 0.4 1"/></material></visual>
    <collision><origin xyz="0 0 {-hz}"/><geometry><box size="{2 * hx} {2 * hy} {2 * hz}"/></geometry></collision>
  </link>"""


def surface_urdf_path(radius_m):
    """A URDF of the static cylinder of `radius_m` (cached in the temp dir by content)."""
    import hashlib
    import os
    import tempfile
    rgba = " ".join(map(str, SURFACE_RGBA))
    geo = f'<geometry><cylinder radius="{radius_m:.6f}" length="{SURFACE_LENGTH_M}"/></geometry>'
    text = f"""<?xml version="1.0"?>
<robot name="erase_surface"><link name="base">
  <inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
  <visual>{geo}<material name="glaze"><color rgba="{rgba}"/></material></visual>
  <collision>{geo}</collision>
</link></robot>
"""
    path = os.path.join(tempfile.gettempdir(),
                        f"sota_erase_surface_{hashlib.sha1(text.encode()).hexdigest()[:12]}.urdf")
    if not os.path.exists(path):
        atomic_write(path, text)
    return path


# ----------------------------------------------------------------------------- task
class EraseTask(C.Task):
    """Wipe N_MARKS ink discs off a randomised cylinder (module docstring)."""
    name = "erase"
    phases = ("approach", "erase", "retreat", "done")
    tool_link = "eraser"
    tool_tip_in_hand_m = ERASER_TIP_IN_HAND_M
    workspace_lo = np.array([0.40, -0.15, 0.03])
    workspace_hi = np.array([0.70, 0.15, 0.25])
    # The expert's estimate of the surface (EraseExpert): +-2 mm in x and y, +-1 deg of
    # axis yaw, +-1 mm of radius, and +-4 mm in height, the coordinate a wrist camera
    # resolves worst (depth along its axis). Touch corrects the depth; nothing else does.
    est_xy_noise_m = 0.002
    est_yaw_noise_rad = math.radians(1.0)
    est_radius_noise_m = 0.001
    est_height_noise_m = 0.004
    # 04_rollout's z-lead clamp for this task: the expert's target leads the TCP by up to
    # 6.1 mm downward (3 N through K_z = 500 N/m, plus the tilt); 8 mm bounds the static
    # press at 4 N, whose |f| with the friction (mu = 0.5) is 4.5 N, below the 5 N limit.
    max_z_lead_m = 0.008
    # 04_rollout's z ceiling: no target higher than 5 mm below the TCP's start height
    # (3-4 cm over the surface top; 5 mm still clear of the 2 cm retreat), so that a policy
    # that lifts with ink left comes back down (docs/choices.md, --max-rise).
    max_rise_m = -0.005

    def tool_xml(self):
        return eraser_tool_xml()

    def build(self, rng):
        p, cid = self.p, self.cid
        top_xy = SURFACE_XY_NOMINAL + rng.uniform(-SURFACE_XY_RANGE_M, SURFACE_XY_RANGE_M, 2)
        top = np.r_[top_xy, rng.uniform(*SURFACE_TOP_Z_M)]
        self.surface = Cylinder(top, rng.uniform(-SURFACE_YAW_RAD, SURFACE_YAW_RAD),
                                rng.uniform(*SURFACE_RADIUS_M))
        S = self.surface
        # a URDF cylinder's axis is its z: turn z onto the axis a
        R_body = np.stack([S.t0, np.cross(S.a, S.t0), S.a], axis=1)
        self.surface_id = p.loadURDF(surface_urdf_path(S.R), list(S.centre),
                                     list(matrix_to_quat(R_body)), useFixedBase=True,
                                     flags=p.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=cid)
        p.changeDynamics(self.surface_id, -1, lateralFriction=SURFACE_FRICTION, restitution=0.0,
                         physicsClientId=cid)
        p.changeDynamics(self.env.robot.id, self.env.robot.tool_link, lateralFriction=PAD_FRICTION,
                         physicsClientId=cid)
        # the blob: N_MARKS discs uniform in an ellipse (area-uniform: sqrt of the radius)
        centre = rng.uniform(-1.0, 1.0, 2) * np.array(MARK_CENTRE_RANGE_M)
        semi = np.array([rng.uniform(*MARK_BLOB_SEMI_S_M), rng.uniform(*MARK_BLOB_SEMI_U_M)])
        ang = rng.uniform(0, 2 * math.pi, N_MARKS)
        rad = np.sqrt(rng.uniform(0, 1, N_MARKS))
        self.blob_centre_su = centre     # (s, u) m, within +-MARK_CENTRE_RANGE_M (reports)
        self.marks_su = centre + semi * np.c_[rad * np.cos(ang), rad * np.sin(ang)]   # (M, 2)
        self.marks_world = np.array([S.point(s, u) for s, u in self.marks_su])        # (M, 3)
        self.erased = np.zeros(N_MARKS, bool)
        self._draw_marks()
        self._phase = 0
        self._contact_log = []       # (phase, contact normal force N) per control step
        blob_c = S.point(*centre)
        start_xy = blob_c[:2] + rng.uniform(-START_RANGE_M, START_RANGE_M, 2)
        start_z = S.top[2] + rng.uniform(*START_HEIGHT_M)
        start_yaw = rng.uniform(-START_YAW_RAD, START_YAW_RAD)
        return np.r_[start_xy, start_z], C.down_quat(start_yaw), 2 * HANDLE_RADIUS_M

    # --- marks
    def _draw_marks(self, groups=None):
        """(Re)build the mark bodies of the given groups (default: all). Marks are in
        fixed groups of MARKS_PER_BODY (PyBullet takes at most 16 shapes in one visual
        shape array); each group is at most two bodies, its ink and its erased marks,
        so at most 6 bodies in all. Each disc is a thin visual cylinder, its axis along the
        normal, the ink INK_PROUD_M and the smudges SMUDGE_PROUD_M above the surface."""
        p, cid = self.p, self.cid
        n_groups = math.ceil(N_MARKS / MARKS_PER_BODY)
        if groups is None:
            self._mark_bodies = [[] for _ in range(n_groups)]
            groups = range(n_groups)
        for g in groups:
            for b in self._mark_bodies[g]:
                p.removeBody(b, physicsClientId=cid)
            self._mark_bodies[g] = []
            ids = np.arange(g * MARKS_PER_BODY, min((g + 1) * MARKS_PER_BODY, N_MARKS))
            for idx, rgba, proud in ((ids[~self.erased[ids]], INK_RGBA, INK_PROUD_M),
                                     (ids[self.erased[ids]], ERASED_RGBA, SMUDGE_PROUD_M)):
                if len(idx) == 0:
                    continue
                pos, quat = [], []
                for i in idx:
                    s, u = self.marks_su[i]
                    pos.append(list(self.surface.point(s, u, proud)))
                    quat.append(list(matrix_to_quat(self.surface.tool_matrix(s) @ np.diag([1.0, -1.0, -1.0]))))
                n = len(idx)
                vs = p.createVisualShapeArray([p.GEOM_CYLINDER] * n, radii=[MARK_RADIUS_M] * n,
                                              lengths=[MARK_THICKNESS_M] * n, rgbaColors=[list(rgba)] * n,
                                              visualFramePositions=pos, visualFrameOrientations=quat,
                                              physicsClientId=cid)
                self._mark_bodies[g].append(p.createMultiBody(0, -1, vs, [0, 0, 0], physicsClientId=cid))

    def contact_force_n(self):
        """Summed normal force of the pad-surface contact points (N), privileged."""
        pts = self.p.getContactPoints(self.env.robot.id, self.surface_id, self.env.robot.tool_link,
                                      -1, physicsClientId=self.cid)
        return float(sum(c[9] for c in pts))

    def marks_in_tcp(self):
        x, q, _, _ = self.env.robot.tcp_pose()
        return (self.marks_world - x) @ quat_to_matrix(q)          # R^T (m - x), (M, 3)

    def after_step(self):
        """The erase rule, once per control step (module docstring)."""
        f = self.contact_force_n()
        new = erase_mask(self.marks_in_tcp(), f) & ~self.erased
        if new.any():
            self.erased |= new
            self._draw_marks(sorted(set(np.flatnonzero(new) // MARKS_PER_BODY)))
        self._contact_log.append((self.phase(), f))

    def remaining_marks(self):
        """World positions of the ink still visible (what the wrist image shows)."""
        return self.marks_world[~self.erased]

    # --- rules
    def pad_height_m(self):
        x, _, _, _ = self.env.robot.tcp_pose()
        return float(self.surface.coords(x)[2])

    def success(self):
        return bool(self.erased.all() and self.pad_height_m() >= RETREAT_HEIGHT_M)

    def phase_now(self):
        if self.erased.all():
            ph = 3 if self.pad_height_m() >= RETREAT_HEIGHT_M else 2
        elif self._phase >= 1 or self.p.getContactPoints(self.env.robot.id, self.surface_id,
                                                         physicsClientId=self.cid):
            ph = 1
        else:
            ph = 0
        return ph

    def expert(self, rng):
        return EraseExpert(self, rng)

    def view_target(self):
        return self.surface.top.copy()

    def privileged(self):
        S = self.surface
        return dict(surface_top=S.top.copy(), surface_yaw=S.yaw, surface_radius_m=S.R,
                    marks_world=self.marks_world.copy(), erased=self.erased.copy(),
                    pad_height_m=self.pad_height_m())

    def episode_metrics(self):
        """Fraction of marks erased, and the pad-surface normal force (N) over the erase
        phase from the first control step pressed above ERASE_FORCE_N on (the touch-down
        ramp left out), two ways: erase_force_* over every such step (a step with the pad
        off the surface counts as 0 N, so a policy that hovers between passes scores low),
        and erase_contact_* over the steps in contact only (above CONTACT_N): how hard
        it presses when it presses, the figure to hold beside the expert's."""
        f = np.array([f for ph, f in self._contact_log if ph == 1])
        pressed = np.flatnonzero(f > ERASE_FORCE_N)
        f = f[pressed[0]:] if len(pressed) else f[:0]
        c = f[f > CONTACT_N]
        lo, hi = FORCE_BAND_N

        def band(x):
            return float(np.mean((x >= lo) & (x <= hi))) if len(x) else 0.0
        return dict(n_marks=int(len(self.erased)), marks_erased=float(self.erased.mean()),
                    erase_pressed_steps=int(len(f)),
                    erase_force_mean_n=float(f.mean()) if len(f) else 0.0,
                    erase_force_std_n=float(f.std()) if len(f) else 0.0,
                    erase_force_max_n=float(f.max()) if len(f) else 0.0,
                    erase_in_band=band(f),
                    erase_contact_steps=int(len(c)),
                    erase_contact_force_mean_n=float(c.mean()) if len(c) else 0.0,
                    erase_contact_in_band=band(c))


# ----------------------------------------------------------------------------- expert
class EraseExpert:
    """Scripted leader for erasing. What it knows: the marks as the wrist image shows
    them (which are still ink: EraseTask.remaining_marks), the wrench, its own motion,
    and a noisy estimate of the surface (EraseTask.est_*: +-2 mm, +-1 deg, +-1 mm of
    radius, +-4 mm of height). Stages:
      hold    the first action holds the start pose, as the policy's must (PegExpert);
      approach servo in xy and orientation onto the first raster point (15% of the
              error a step, at most 3 mm) while descending at a constant 5 mm/s until
              the F/T normal force exceeds 1 N: the touch-down height comes from touch,
              not from the height estimate;
      erase   raster the blob's bounding box along the arc (boustrophedon lines along
              s, spaced so each mark passes within 13 mm of a line's centre, the pad's
              15 mm half-width less 2 mm for the estimate's yaw and tilt) at a
              constant 3 cm/s, the pad normal to the estimated surface, while an
              integral loop on the F/T normal force moves the target along the normal
              to hold PRESS_FORCE_N; after the raster, marks still inked (as seen) get a
              new raster over their own bounding box;
      retreat when no ink is left (as seen), lift along the normal at 3 cm/s to 3 cm.
    open_loop=True is the ablation without touch: it descends to the estimated surface
    minus the preload depth PRESS_FORCE_N / K_n and rasters at that fixed depth.

    The estimate's error is private and fixed per episode, which a policy cannot see
    and the pose history would reveal (the lesson of PegExpert), so it is kept out of
    the actions where it can be. Height (the largest part): the descent is at a constant
    speed until touch, and the depth is then set by the force loop. Position: the
    raster is planned on the marks as seen, mapped into the estimate's (s, u) and back
    through the same estimate, so the xy offset cancels (to about 0.5 mm, where the
    estimate's height error moves a point along the tilted normal). What remains is
    orientation: the raster's axes carry the +-1 deg of yaw and the pad's tilt the
    estimate's normal (+-0.5 deg for +-2 mm at R = 0.25 m); the 2 mm coverage margin
    of the lines absorbs them."""

    press_force_n = 3.0
    contact_force_n = 1.0
    touch_speed_mps = 0.005
    sweep_speed_mps = 0.03
    corner_speed_mps = 0.01      # at the start of the raster and at each turn ...
    corner_ramp_per_s = 2.0      # ... back to 3 cm/s 10 mm past it
    retreat_speed_mps = 0.03
    retreat_to_m = 0.03
    xy_gain = 0.15
    max_step_m = 0.003
    # at most 0.9 deg a step, inside 04_rollout's clamp (1 deg a step), so that a policy
    # imitating the turn is not clamped (the start yaw and the surface differ by <= 25 deg)
    max_turn_rad = math.radians(0.9)
    # Fraction of the force error closed per 0.1 s step, through the static stiffness
    # K_n. While the target moves into a blocked contact, the damping on the tracking
    # error adds Lambda D dh/dt, so one step's force response is about 2.5 times K_n dh
    # (measured): a gain of 0.4 alternated 2 N / 4 N from step to step; 0.15 does not.
    force_gain = 0.15
    press_gain = 0.3             # standing still, the loop may be faster
    press_tol_n = 0.4            # preload reached: start sliding
    max_depth_step_m = 0.0005    # the loop moves the target at most 0.5 mm a step
    # 13 mm: two lines cover a blob up to 52 mm wide along the axis. With 11 mm (a 4 mm
    # margin) blobs over 44 mm took three lines, and the policy wiped 68% of those
    # held-out scenes clean against 90% of the two-line ones; with 13 mm the seeds that
    # lost their third line went from 50 to 59 of 74 held out, 165/200 in all against
    # 162-163 (docs/notebook/erase.md, 2026-12-23 late).
    line_half_cover_m = PAD_HALF_M[1] - 0.002
    line_overrun_m = 0.003

    def __init__(self, task, rng, open_loop=False):
        self.task, self.env = task, task.env
        S = task.surface
        top = S.top + np.r_[rng.uniform(-task.est_xy_noise_m, task.est_xy_noise_m, 2),
                            rng.uniform(-task.est_height_noise_m, task.est_height_noise_m)]
        self.est = Cylinder(top, S.yaw + rng.uniform(-task.est_yaw_noise_rad, task.est_yaw_noise_rad),
                            S.R + rng.uniform(-task.est_radius_noise_m, task.est_radius_noise_m))
        self.open_loop = bool(open_loop)
        pos, quat, grip = self.env.commanded()
        self.pos, self.quat, self.grip = pos.copy(), quat.copy(), grip
        self.held_first = False
        self.stage = "approach"
        self.path = self._plan(self.est.coords(pos)[:2])
        self.ell = 0.0                       # arc length travelled along the path (m)
        self.h_cmd = None                    # commanded height above the estimated surface
        self.passes = 1
        self.normal_log = []                 # F/T normal force per erase step (N)

    # --- the raster
    def _plan(self, from_su):
        """Boustrophedon over the remaining marks' bounding box in estimated surface
        coordinates, starting at the corner nearest from_su. -> (K, 2) waypoints."""
        s, u, _ = self.est.coords(self.task.remaining_marks())
        n_lines = max(1, math.ceil((u.max() - u.min()) / (2 * self.line_half_cover_m)))
        lines_u = u.min() + (np.arange(n_lines) + 0.5) * (u.max() - u.min()) / n_lines
        s_ends = (s.min() - self.line_overrun_m, s.max() + self.line_overrun_m)
        if abs(from_su[0] - s_ends[0]) > abs(from_su[0] - s_ends[1]):
            s_ends = s_ends[::-1]
        if abs(from_su[1] - lines_u[0]) > abs(from_su[1] - lines_u[-1]):
            lines_u = lines_u[::-1]
        pts = []
        for k, uk in enumerate(lines_u):
            a, b = s_ends if k % 2 == 0 else s_ends[::-1]
            pts += [(a, uk), (b, uk)]
        return np.array(pts)

    def _path_point(self, ell):
        """(s, u) at arc length ell along the waypoints, the distance (m) to the nearest
        waypoint (a corner or an end), and whether the path is done."""
        seg = np.diff(self.path, axis=0)
        lens = np.linalg.norm(seg, axis=1)
        for k, L in enumerate(lens):
            if ell <= L:
                return self.path[k] + seg[k] * (ell / max(L, 1e-12)), min(ell, L - ell), False
            ell -= L
        return self.path[-1], 0.0, True

    def _speed(self, corner_m):
        """Sweep speed (m/s): sweep_speed_mps on the lines, down to corner_speed_mps at a
        corner. A step change of the reference velocity is a step of the damping force
        Lambda D dv (about 4 N at 3 cm/s), which a 90 deg turn at full speed adds to |f|."""
        return min(self.sweep_speed_mps, self.corner_speed_mps + self.corner_ramp_per_s * corner_m)

    # --- the policy's view of the force
    def normal_force(self, obs):
        s = self.est.coords(obs["tcp_pos"])[0]
        return normal_force_n(obs["wrench"], obs["tcp_quat"], self.est.normal(s))

    def _force_loop(self, f_n, gain=None):
        """Integral loop on the F/T normal force: more force than the setpoint raises
        the target along the normal (the sign of normal_force_n)."""
        k_n = self.est.normal_stiffness(self.est.coords(self.pos)[0])
        dh = (gain or self.force_gain) * (f_n - self.press_force_n) / k_n
        self.h_cmd += float(np.clip(dh, -self.max_depth_step_m, self.max_depth_step_m))

    def act(self, obs):
        dt = 1.0 / C.CONTROL_HZ
        if not self.held_first:
            self.held_first = True
            return self.pos.copy(), self.quat.copy(), self.grip, 0
        f_n = self.normal_force(obs)
        if self.stage == "approach":
            s0, u0 = self.path[0]
            goal = self.est.point(s0, u0)
            d_xy = goal[:2] - self.pos[:2]
            step = self.xy_gain * d_xy
            n = np.linalg.norm(step)
            if n > self.max_step_m:
                step *= self.max_step_m / n
            self.pos[:2] += step
            q_goal = self.est.tool_quat(s0)
            angle = quat_angle(self.quat, q_goal)
            frac = self.xy_gain if angle * self.xy_gain <= self.max_turn_rad else self.max_turn_rad / angle
            self.quat = slerp(self.quat, q_goal, frac)
            if self.open_loop:
                h_goal = -self.press_force_n / self.est.normal_stiffness(s0)
                h = self.est.coords(self.pos)[2]
                if h <= h_goal + 1e-9 and np.linalg.norm(d_xy) < 5e-4:
                    self.stage, self.h_cmd = "erase", h_goal
                else:
                    self.pos[2] -= min(self.touch_speed_mps * dt, h - h_goal)
            elif f_n > self.contact_force_n:
                self.stage = "press"
                self.h_cmd = self.est.coords(self.pos)[2]
                self.press_steps = 0
            else:
                self.pos[2] -= self.touch_speed_mps * dt
            if self.stage == "approach":
                return self.pos.copy(), self.quat.copy(), self.grip, 0
        if self.stage == "press":
            # build up the preload where it touched before sliding, so the first
            # stroke is not spent below the erase threshold
            self.press_steps += 1
            self._force_loop(f_n, self.press_gain)
            if abs(f_n - self.press_force_n) < self.press_tol_n or self.press_steps >= 15:
                self.stage = "erase"
            s0, u0 = self.path[0]
            self.pos = self.est.point(s0, u0, self.h_cmd)
            return self.pos.copy(), self.quat.copy(), self.grip, 1
        if self.stage == "erase":
            clean = not len(self.task.remaining_marks())
            if clean:
                self.stage = "retreat"
            else:
                self.normal_log.append(f_n)
                if not self.open_loop:
                    self._force_loop(f_n)
                self.ell += self._speed(self._path_point(self.ell)[1]) * dt
                (s, u), _, done = self._path_point(self.ell)
                if done:                               # ink left after the raster: again
                    self.path = np.vstack([[s, u], self._plan((s, u))])
                    self.ell = 0.0
                    self.passes += 1
                self.pos = self.est.point(s, u, self.h_cmd)
                self.quat = self.est.tool_quat(s)
                return self.pos.copy(), self.quat.copy(), self.grip, 1
        if self.stage == "retreat":
            s, u, h = self.est.coords(self.pos)
            if h < self.retreat_to_m:
                h = min(h + self.retreat_speed_mps * dt, self.retreat_to_m)
                self.pos = self.est.point(s, u, h)
                return self.pos.copy(), self.quat.copy(), self.grip, 2
            self.stage = "done"
        return self.pos.copy(), self.quat.copy(), self.grip, 3
