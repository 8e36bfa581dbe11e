"""Stage 1: the simulated world and the scripted demonstrations (paper Sec. VII-A, VII-B).

A PyBullet Franka Panda holds a round peg above a square hole of 0.1 mm total clearance
(the paper's is "below 0.2 mm"; the task and its expert: tasks/peg.py, the worked example
beside tasks/connector.py and tasks/erase.py). The arm is torque-driven by an operational-space
Cartesian impedance law at PHYSICS_HZ = 240 Hz; targets arrive at CONTROL_HZ = 10 Hz
(f_infer, Table I) and are interpolated in between. A wrist F/T sensor (the hand joint),
the gripper, the TCP pose and a wrist RGB camera are logged at 10 Hz. A scripted leader
servos on the hole it sees until it is within 3 mm, more than the passive capture
range, so it has to find the rest by touch: it presses on the rim and walks toward the
opening along the centre of pressure that the F/T torque reveals. The safety rule is
the paper's 5 N, and the timeout its 100 s.

Frames and signs (every later stage relies on these):
- World = PyBullet world, z up, robot base at the origin. Quaternions (x, y, z, w).
- TCP frame = the peg tip, with the axes of `panda_hand`: z points along the tool, out of
  the gripper (down in the world while inserting).
- `wrench` = [fx, fy, fz, tx, ty, tz]: the force and moment that the TOOL EXERTS ON THE
  ENVIRONMENT, in the TCP frame, about the TCP point. It is tared at episode start (the
  tool's 1.1 kg weight reads zero) and low-pass filtered as a real sensor is read
  (first order, FT_TAU_S = 30 ms, updated at 240 Hz). Pressing the peg down reads fz > 0.
- Safety force = |(fx, fy, fz)| of that filtered wrench (torques excluded), checked at
  every physics step against FORCE_LIMIT_N = 5 N. Env.status becomes "force" and the
  step stops. Inertia counts too: a 5 cm jump in one 0.1 s step trips it.
- `Env.workspace` = (lo, hi): every commanded TCP target is clamped into this world box.

Design (the reasons and the measurements behind each: docs/choices.md; the figures:
docs/benchmarks.md, from `tools/bench.py collect`):
- Controller: F = K e + Lambda D (v_ref - v), tau = J^T F + N^T tau_0 + h (impedance_law),
  K = 1500 N/m in x and y, 500 N/m along world z (the insertion axis), 60 N m/rad.
- Tool: a fixed link of a generated Panda URDF (the F/T then equals the contact force);
  the default is the peg, round (r = 10 mm: yaw is not observable).
- The peg task (tasks/peg.py): the TCP starts 20-40 mm from the hole, 5-7 cm above the
  block, beyond touch's reach (the expert without its visual approach succeeds on 7% of
  200 seeds), with the hole in the wrist camera's view, so the policy has to look.
  Passive capture reaches about 1.2 mm; the expert's approach stops 2.5-3 mm off, so
  almost every demonstration contains an F/T-guided walk along the centre of pressure.

Run:
    python 01_collect.py --task peg --episodes 200 --out data/peg --seed 0 --workers 2 \
        --image-size 80
writes data/peg/episode_00000.npz ... (one per successful episode, atomic), summary.json
and contact_sheet.png: 3 min on the shared 2-core machine (about 1 min when idle),
5.5 MB at 80 px. Rerunning skips episodes already on disk. Episode i uses seed
(seed + i), and its retry j uses seed + i + 100000 j. The episode file (its arrays,
writer and reader) is lib/episode_files.py; the run over many episodes (worker
processes, retries, resuming, the summary) lib/collection.py; the flags lib/collect_cli.py.
Evaluation seeds (04_rollout) start at 1000, so they never repeat a training scene of
runs below 1000 episodes.
The expert's success rate, forces, speeds and capture range over many seeds are a
benchmark beside this file: `python tools/bench.py collect --episodes 200 --workers 2`.
"""
import abc
import hashlib
import json
import math
import os
import sys
import tempfile

import numpy as np

from lib.files import atomic_write
from lib.rotations import (quat_from_axis_angle, quat_multiply, quat_to_matrix,
                           rotvec_from_matrix, slerp)
# The plumbing has its home in lib/ and keeps its names here too (01_collect.load_episode):
# the episode file (its arrays, writer and reader), the collection run (workers, progress,
# retries, resume, summary) and the command line.
from lib.collect_cli import check_args, parse_args
from lib.collection import RETRY_SEED_STRIDE, collect, resume_mismatch  # noqa: F401
from lib.episode_files import (EPISODE_FORMAT, EPISODE_KEYS, META_KEYS,  # noqa: F401
                               OPTIONAL_FORMAT, SCHEMA_VERSION, EpisodeError, episode_path,
                               existing_episode_meta, load_episode, save_episode)
from lib.recovery import RECOVERY_KICK_P, recovery_kick  # noqa: F401  (not in the paper)

# ----------------------------------------------------------------------------- config
PHASES = ("approach", "search", "insertion", "done")
CONTROL_HZ = 10                 # f_infer: targets and logging (paper Table I)
PHYSICS_HZ = 240                # the OSC impedance law is stable here (a plain J^T PD needs 1 kHz, 4x slower)
SUBSTEPS = PHYSICS_HZ // CONTROL_HZ
# step_envs (04_rollout's batched evaluation) steps its worlds in groups of at most this
# many: within a group the impedance law's numpy calls are shared (per robot about half
# the cost of a robot alone), and from one physics step to the next a group's worlds are
# still in the CPU cache. 2-core EPYC, 32 episodes a worker: 6.5% more env steps a
# second than one group of 32 (six paired runs, 3-15%; docs/benchmarks.md)
LOCKSTEP_GROUP = 8
FORCE_LIMIT_N = 5.0             # paper's safety threshold, on the filtered |f|
TIMEOUT_S = 100.0               # paper's timeout
PERTURBATIONS = ("light", "distractor", "occlusion")
FT_TAU_S = 0.030                # F/T low-pass time constant (first-order filter)
# Default wrist-camera size: the quick preset's input (the paper's is 224 px). Later
# stages read the size from the episodes, the dataset and the checkpoint.
IMAGE_SIZE_PX = 80

# Cartesian impedance at the TCP, errors in world axes (impedance_law)
K_TRANS_N_PER_M = 1500.0        # x, y: contact force = K x offset (3 N needs 2 mm)
# z (world, the insertion axis) is three times softer: 5 N needs a 10 mm offset, so a
# learned press that overshoots its target by 1-2 mm (one chunk at the touch-down speed)
# adds 0.5-1 N instead of 1.5-3 N (measured: at 1500 N/m such overshoots tripped 5 N in
# 191 of 200 rollouts). Compliance along the insertion axis is what real insertion
# controllers use (remote-centre compliance; learned-compliance policies use 200-5,000 N/m).
K_Z_N_PER_M = 500.0
K_ROT_NM_PER_RAD = 60.0
ZETA = 1.0                      # critical damping on the task-space error
K_NULL = 10.0                   # joint-space posture spring in the null space (N m/rad)
ARM_TORQUE_LIMIT_NM = np.array([87, 87, 87, 87, 12, 12, 12], float)
Q_REST = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])   # elbow-up seed, inside limits
FINGER_FORCE_N = 20.0           # URDF finger effort limit
_K_TASK = np.array([K_TRANS_N_PER_M] * 2 + [K_Z_N_PER_M] + [K_ROT_NM_PER_RAD] * 3)
_ZERO3, _ZERO9 = [0.0] * 3, [0.0] * 9

# Tool: a round peg held as a fixed link of the hand (measured: the wrist F/T then equals the
# summed contact force to 0.01 N and nothing slips; a constraint tilts 1-2 deg, a grasp slips)
PEG_RADIUS_M = 0.010
PEG_LENGTH_M = 0.070
PEG_MASS_KG = 0.1
PEG_TIP_IN_HAND_M = 0.145       # hand origin -> peg tip along hand z
CAMERA_IN_HAND = dict(xyz=(0.08, 0.0, 0.06), pitch_rad=-0.5236)  # 8 cm off axis, 30 deg in
CAMERA_FOV_DEG = 60.0
CAMERA_NEAR_M, CAMERA_FAR_M = 0.01, 3.0   # the renders' clipping planes
# render_wrist leaves out an arm link only if its box, grown by this much, lies wholly
# outside the wrist camera's view (PyBullet's boxes bound the collision shapes, and the
# base's and link 7's visual meshes are the stock ones, close to them but not inside)
CULL_MARGIN_M = 0.02
_BOX_CORNERS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], bool)


# ----------------------------------------------------------------------------- rotations
def quat_to_mat(q):
    """lib.rotations.quat_to_matrix without renormalising: the simulator's quaternions
    (PyBullet's, slerp's) are unit already, and rounding them again would change the
    physics in the last bits."""
    return quat_to_matrix(q, normalize=False)


def down_quat(yaw_rad):
    """Tool pointing straight down (hand z = -world z), rotated by yaw about world z."""
    q_down = np.array([1.0, 0.0, 0.0, 0.0])            # 180 deg about x
    return quat_multiply(quat_from_axis_angle([0, 0, 1], yaw_rad), q_down)


# ----------------------------------------------------------------------------- robot
def peg_tool_xml():
    """The peg's <link>: a 70 mm cylinder whose link origin is its tip (the TCP)."""
    return f"""  <link name="peg">
    <inertial><origin xyz="0 0 {-PEG_LENGTH_M / 2}"/><mass value="{PEG_MASS_KG}"/>
      <inertia ixx="4.3e-5" ixy="0" ixz="0" iyy="4.3e-5" iyz="0" izz="5e-6"/></inertial>
    <visual><origin xyz="0 0 {-PEG_LENGTH_M / 2}"/>
      <geometry><cylinder radius="{PEG_RADIUS_M}" length="{PEG_LENGTH_M}"/></geometry>
      <material name="peg_blue"><color rgba="0.15 0.35 0.85 1"/></material></visual>
    <collision><origin xyz="0 0 {-PEG_LENGTH_M / 2}"/>
      <geometry><cylinder radius="{PEG_RADIUS_M}" length="{PEG_LENGTH_M}"/></geometry></collision>
  </link>"""


def panda_urdf_path(tool_link="peg", tool_xml=None, tip_in_hand_m=PEG_TIP_IN_HAND_M):
    """Write (once, to a cache dir) a Panda URDF with absolute mesh paths, the task's
    tool (`tool_xml`, a <link> named `tool_link` whose origin is the tool tip) as a
    fixed link of the hand `tip_in_hand_m` along hand z, a TCP link at that tip and a
    camera link. Visuals are the low-poly collision meshes: the wrist camera never sees
    the arm, and TinyRenderer's cost is dominated by the stock visual meshes (about
    20 ms a frame, measured). The default is the peg."""
    import pybullet_data
    src = os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")
    mesh_dir = os.path.join(pybullet_data.getDataPath(), "franka_panda", "meshes")
    text = open(src).read()
    for name in ("link1", "link2", "link3", "link4", "link5", "link6", "hand", "finger"):
        text = text.replace(f"package://meshes/visual/{name}.obj",
                            f"package://meshes/collision/{name}.obj")
    text = text.replace("package://meshes/", mesh_dir + "/")
    cx, cy, cz = CAMERA_IN_HAND["xyz"]
    tool_xml = peg_tool_xml() if tool_xml is None else tool_xml
    extra = f"""
{tool_xml}
  <joint name="{tool_link}_joint" type="fixed"><parent link="panda_hand"/><child link="{tool_link}"/>
    <origin xyz="0 0 {tip_in_hand_m}"/></joint>
  <link name="tcp"><inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <joint name="tcp_joint" type="fixed"><parent link="{tool_link}"/><child link="tcp"/><origin xyz="0 0 0"/></joint>
  <link name="wrist_camera"><inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <joint name="wrist_camera_joint" type="fixed"><parent link="panda_hand"/><child link="wrist_camera"/>
    <origin xyz="{cx} {cy} {cz}" rpy="0 {CAMERA_IN_HAND['pitch_rad']} 0"/></joint>
</robot>"""
    text = text.replace("</robot>", extra)
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"sota_panda_{digest}.urdf")
    if not os.path.exists(path):
        atomic_write(path, text)            # workers may race to write it: each renames
    return path


class Robot:
    """The Panda with the task's tool (the peg by default), its impedance controller,
    F/T sensor and wrist camera. `task` supplies the tool: Task.tool_link, tool_xml()
    and tool_tip_in_hand_m."""

    def __init__(self, p, cid, task=None):
        self.p, self.cid = p, cid
        tool = ("peg", None, PEG_TIP_IN_HAND_M) if task is None else \
            (task.tool_link, task.tool_xml(), task.tool_tip_in_hand_m)
        self.id = p.loadURDF(panda_urdf_path(*tool), [0, 0, 0], useFixedBase=True,
                             flags=p.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=cid)
        names = {p.getJointInfo(self.id, j, physicsClientId=cid)[1].decode(): j
                 for j in range(p.getNumJoints(self.id, physicsClientId=cid))}
        self.arm = [names[f"panda_joint{i}"] for i in range(1, 8)]
        self.fingers = [names["panda_finger_joint1"], names["panda_finger_joint2"]]
        self.movable = self.arm + self.fingers           # the 9 DOFs J, M and ID take
        self.hand_joint = names["panda_hand_joint"]      # F/T sensor here
        self.tool_link = names[f"{tool[0]}_joint"]       # link index = its joint index
        self.tcp_link = names["tcp_joint"]
        self.cam_link = names["wrist_camera_joint"]
        self.hand_link = names["panda_hand_joint"]
        for j in self.movable:   # default velocity motors off, or they fight the torques
            p.setJointMotorControl2(self.id, j, p.VELOCITY_CONTROL, force=0, physicsClientId=cid)
        p.enableJointForceTorqueSensor(self.id, self.hand_joint, True, physicsClientId=cid)
        # The grasp is rigid (the peg is a fixed link: a friction grasp slipped 2-11 mm
        # up the fingers when pressed); the finger motors hold the peg's diameter. Self-collision stays off.
        self.q_rest = Q_REST.copy()
        self._finger_cmd = None
        # The base and the 7 arm links, which the wrist camera rarely sees (the erase
        # pad's tilt can bring link 7 in), each with its visual shapes' colours
        # (hide_links_outside_view)
        self.cull_rgba = {}
        for v in p.getVisualShapeData(self.id, physicsClientId=cid):
            if v[1] == -1 or v[1] in self.arm:
                self.cull_rgba.setdefault(v[1], []).append(list(v[7]))
        com_in_hand = np.array(p.getDynamicsInfo(self.id, self.hand_link, physicsClientId=cid)[3])
        self.com_minus_tcp = com_in_hand - np.array([0.0, 0.0, tool[2]])   # hand axes

    # --- the wrist camera's view of the arm
    def hide_links_outside_view(self, eye, target, up):
        """Make invisible the arm links whose boxes lie wholly outside the wrist camera's
        view (eye, target, up: Env.wrist_view) -> the links hidden, for show_links.
        TinyRenderer transforms every triangle of every visible shape, in view or not,
        and the arm's links 1-6 (their collision meshes stand in as visuals) cost about a
        fifth of a peg frame; a link outside the view adds no pixel, so the frame is the
        same (tests/test_collect.py)."""
        p, cid = self.p, self.cid
        eye = np.asarray(eye, float)
        fwd = np.asarray(target, float) - eye
        fwd /= math.sqrt(fwd.dot(fwd))
        up = np.asarray(up, float)
        axes = np.stack([fwd, up, np.cross(fwd, up)], 1)          # columns: depth, up, right
        links = list(self.cull_rgba)
        if not links:
            return []
        box = np.array([p.getAABB(self.id, link, physicsClientId=cid) for link in links])
        lo, hi = box[:, 0, None] - CULL_MARGIN_M, box[:, 1, None] + CULL_MARGIN_M
        d = (np.where(_BOX_CORNERS, hi, lo) - eye) @ axes           # (links, 8 corners, 3)
        depth, off = d[..., 0], d[..., 1:]                          # off: (up, right)
        lim = math.tan(math.radians(CAMERA_FOV_DEG / 2)) * depth[..., None]
        # wholly outside: all 8 corners behind the near plane, beyond the far one, or
        # past the same side plane
        out = (np.all(depth < CAMERA_NEAR_M, axis=1) | np.all(depth > CAMERA_FAR_M, axis=1)
               | np.any(np.all(off > lim, axis=1), axis=1) | np.any(np.all(-off > lim, axis=1), axis=1))
        hidden = [link for link, o in zip(links, out) if o]
        for link in hidden:
            p.changeVisualShape(self.id, link, rgbaColor=[1.0, 1.0, 1.0, 0.0], physicsClientId=cid)
        return hidden

    def show_links(self, links):
        """Undo hide_links_outside_view: each visual shape gets its colour back."""
        for link in links:
            for i, rgba in enumerate(self.cull_rgba[link]):
                self.p.changeVisualShape(self.id, link, shapeIndex=i, rgbaColor=rgba,
                                         physicsClientId=self.cid)

    # --- state
    def tcp_pose(self):
        ls = self.p.getLinkState(self.id, self.tcp_link, computeLinkVelocity=1,
                                 computeForwardKinematics=1, physicsClientId=self.cid)
        return np.array(ls[4]), np.array(ls[5]), np.array(ls[6]), np.array(ls[7])

    def set_joints(self, q_arm, finger_pos):
        for j, v in zip(self.arm, q_arm):
            self.p.resetJointState(self.id, j, v, 0.0, physicsClientId=self.cid)
        for j in self.fingers:
            self.p.resetJointState(self.id, j, finger_pos, 0.0, physicsClientId=self.cid)

    def ik(self, pos, quat, iters=200):
        """Damped least-squares IK on the TCP (exact to ~1e-7 from Q_REST, measured;
        pybullet's own IK gives poses outside the limits)."""
        p, cid = self.p, self.cid
        q = self.q_rest.copy()
        fing = [0.0, 0.0]
        R_d = quat_to_mat(quat)
        for _ in range(iters):
            self.set_joints(q, 0.0)
            x, qu, _, _ = self.tcp_pose()
            e = np.r_[pos - x, rotvec_from_matrix(R_d @ quat_to_mat(qu).T)]
            if np.linalg.norm(e) < 1e-7:        # the link-state precision floor is ~1e-8
                break
            lin, ang = p.calculateJacobian(self.id, self.tcp_link, [0, 0, 0],
                                           list(q) + fing, [0.0] * 9, [0.0] * 9, physicsClientId=cid)
            J = np.r_[np.array(lin), np.array(ang)][:, :7]
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
            q = q + dq
        return q

    # --- control: operational-space impedance, stable at 240 Hz for K 400-10,000 N/m
    def torques(self, x_d, R_d, v_ref):
        """The impedance law's joint torques (7,) for one target (impedance_law):
        x_d (3,) world m, R_d (3, 3), v_ref (6,) [m/s, rad/s] world axes."""
        return impedance_law([np.array(a) for a in self.control_state()], self.q_rest,
                             np.asarray(x_d, float), np.asarray(R_d, float),
                             np.asarray(v_ref, float))

    def control_state(self):
        """What the impedance law reads, from PyBullet: q, qdot (the 7 arm joints' lists),
        the TCP Jacobian (6 rows of the 9 movable DOFs), the mass matrix (9 x 9), h (7,)
        = gravity + Coriolis torques, the TCP position, its rotation matrix and its
        velocity [v, omega] (world)."""
        p, cid = self.p, self.cid
        js = p.getJointStates(self.id, self.movable, physicsClientId=cid)
        q = [s[0] for s in js]
        qd = [s[1] for s in js]
        ls = p.getLinkState(self.id, self.tcp_link, computeLinkVelocity=1,
                            computeForwardKinematics=1, physicsClientId=cid)
        lin, ang = p.calculateJacobian(self.id, self.tcp_link, _ZERO3, q, qd, _ZERO9,
                                       physicsClientId=cid)
        M = p.calculateMassMatrix(self.id, q, physicsClientId=cid)
        h = p.calculateInverseDynamics(self.id, q, qd, _ZERO9, physicsClientId=cid)[:7]
        return q[:7], qd[:7], lin + ang, M, h, ls[4], quat_to_mat(ls[5]), ls[6] + ls[7]

    def apply(self, tau, finger_width_m):
        p, cid = self.p, self.cid
        p.setJointMotorControlArray(self.id, self.arm, p.TORQUE_CONTROL, forces=list(tau),
                                    physicsClientId=cid)
        half = float(min(max(finger_width_m / 2, 0.0), 0.04))
        if half != self._finger_cmd:          # a position motor keeps its target
            p.setJointMotorControlArray(self.id, self.fingers, p.POSITION_CONTROL,
                                        targetPositions=[half, half], forces=[FINGER_FORCE_N] * 2,
                                        physicsClientId=cid)
            self._finger_cmd = half

    def raw_wrench_tcp(self):
        """Unfiltered, untared wrench [f, tau] in the TCP frame, about the TCP point.
        PyBullet's hand-joint reading is the force and moment that the parent (arm) puts
        on the subtree (hand, fingers, peg), in hand axes, with the moment about the
        hand's centre of mass (checked with applyExternalForce). In statics that equals
        the force the tool exerts on the environment (plus the tool's weight, tared
        away), so no sign flip is needed; the moment is carried to the TCP point."""
        f_t = np.array(self.p.getJointState(self.id, self.hand_joint,
                                            physicsClientId=self.cid)[2])
        f, tau = f_t[:3], f_t[3:]
        r = self.com_minus_tcp
        f_t[3:] = tau + (r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0])
        return f_t

    def gripper(self):
        """-> (opening width m, finger motor force N). The peg grasp is rigid (a fixed
        link), so the force reads ~0 for the peg; it is logged for tasks that grip."""
        js = self.p.getJointStates(self.id, self.fingers, physicsClientId=self.cid)
        width = js[0][0] + js[1][0]
        force = 0.5 * (abs(js[0][3]) + abs(js[1][3]))
        return width, force


def impedance_law(state, q_rest, x_d, R_d, v_ref):
    """tau = J^T F + N^T tau_0 + h, with
        F = K e + D (v_ref - v),  e = [x_d - x, log(R_d R^T)],  D = Lambda 2 zeta sqrt(K / diag Lambda),
        Lambda = (J M^-1 J^T)^-1 the task inertia, h = ID(q, qdot, 0) gravity + Coriolis,
        N the dynamically consistent null-space projector, tau_0 a joint PD to q_rest.
    Damping the tracking error against v_ref (not the absolute velocity) removes the
    Lambda-coupled force bias while sliding in contact (measured: 2.7 N of spread with
    absolute-velocity damping against 0.4 N).
    state: Robot.control_state as arrays; x_d (3,) world m, R_d (3, 3), v_ref (6,) ->
    tau (7,) N m. Every array may carry a leading axis K for K robots at once
    (impedance_torques): a stacked matmul or inverse runs the same kernel on each slice,
    so each robot's torques are bit-identical to its own call (tests/test_collect.py)."""
    q, qd, J, M, h, x, R, v = state
    J, M = J[..., :7], M[..., :7, :7]                                # (6, 7), (7, 7)
    JT = J.swapaxes(-1, -2)
    Minv = np.linalg.inv(M)
    Lam = np.linalg.inv(J @ Minv @ JT)                               # (6, 6)
    e = np.empty(x_d.shape[:-1] + (6,))
    e[..., :3] = x_d - x
    R_err = R_d @ R.swapaxes(-1, -2)
    if R_err.ndim == 2:
        e[3:] = rotvec_from_matrix(R_err)
    else:
        for k in range(len(R_err)):               # the log map branches near 0 and pi
            e[k, 3:] = rotvec_from_matrix(R_err[k])
    d_gain = 2 * ZETA * np.sqrt(_K_TASK / np.diagonal(Lam, axis1=-2, axis2=-1))
    F = _K_TASK * e + _matvec(Lam, d_gain * (v_ref - v))
    tau0 = K_NULL * (q_rest - q) - 2 * math.sqrt(K_NULL) * qd
    # N^T tau_0 with N^T = I - J^T Lambda J M^-1 (dynamically consistent), as vectors
    tau = _matvec(JT, F - _matvec(Lam, _matvec(J, _matvec(Minv, tau0)))) + tau0 + h
    return np.minimum(np.maximum(tau, -ARM_TORQUE_LIMIT_NM), ARM_TORQUE_LIMIT_NM)


def _matvec(A, x):
    """A (..., m, n) times x (..., n) -> (..., m)."""
    return (A @ x[..., None])[..., 0]


def impedance_torques(robots, x_d, R_d, v_ref):
    """impedance_law for K robots at once (the episodes that step_envs steps together):
    x_d (K, 3), R_d (K, 3, 3), v_ref (K, 6) -> tau (K, 7). At 24 physics steps per control
    step numpy's per-call cost on these 7 x 7 matrices is most of the law's time, and
    04_rollout's rollout_batch pays it once for its K episodes instead of K times."""
    if len(robots) == 1:      # one robot: unstacked arrays, fewer numpy calls, the same bits
        return robots[0].torques(x_d[0], R_d[0], v_ref[0])[None]
    state = [np.array(a) for a in zip(*(r.control_state() for r in robots))]
    return impedance_law(state, np.array([r.q_rest for r in robots]), x_d, R_d, v_ref)


# ----------------------------------------------------------------------------- tasks
# A task is one self-contained block: the tool in the hand, scene + randomisation
# (build), privileged phase and success rules, the scripted expert, and the visual
# perturbations. Each task lives in tasks/ (one file each; the peg, tasks/peg.py, is the
# worked example) and is registered in TASKS by module name (docs/adding_a_task.md).
class Task(abc.ABC):
    name = "base"
    clearance_m = 0.0
    phases = PHASES                                 # names of the privileged phase indices
    workspace_lo = np.array([0.35, -0.20, 0.0])    # TCP target box, world frame (m)
    workspace_hi = np.array([0.75, 0.20, 0.35])
    # The tool: a fixed link of the hand (so the F/T reads the contact force, with no
    # grasp slip), named tool_link, its origin the TCP, tool_tip_in_hand_m along hand z.
    tool_link = "peg"
    tool_tip_in_hand_m = PEG_TIP_IN_HAND_M
    # How far 04_rollout's clamp lets a target lead the TCP downward (m); None: its
    # default (5 mm, a 2.5 N static press at K_z), which a task that presses harder raises.
    max_z_lead_m = None
    # How far above its start height 04_rollout lets a target rise (m); None: no ceiling.
    max_rise_m = None
    # How far down 04_rollout lets a target step while the wrist feels contact (m); None:
    # no limit, which a task with a narrow press band sets so the press rises gently.
    max_press_step_m = None
    # Actions of each chunk 04_rollout executes before it decides again; None: its
    # DEFAULT_N_ACTION (4), which a task whose policy must react faster to the image lowers.
    n_action = None
    # Analysis only (never observed): world xy (m) of the scene's look-alikes of the
    # target, which a task that places them sets in build or add_perturbations
    # (diagnostics/perturb_ends.py measures where rollouts end against them).
    decoy_xy = ()

    def tool_xml(self):
        """The tool's URDF <link name=tool_link> (origin = TCP, z out of the gripper)."""
        return peg_tool_xml()

    def view_target(self):
        """World point the third-person camera looks at (videos)."""
        return np.array([0.55, 0.0, 0.05])

    def __init__(self, env):
        self.env, self.p, self.cid = env, env.p, env.cid

    @abc.abstractmethod
    def build(self, rng):
        """Create the scene bodies; return the start (tcp_pos, tcp_quat, gripper_cmd)."""

    @abc.abstractmethod
    def success(self):
        """True once the task's success rule holds (privileged state)."""

    def phase(self):
        """The current phase index (into `phases`), never decreasing within an episode:
        the largest phase_now() since build() (which sets self._phase = 0)."""
        self._phase = max(self._phase, self.phase_now())
        return self._phase

    @abc.abstractmethod
    def phase_now(self):
        """The phase index that the privileged state shows at this instant."""

    @abc.abstractmethod
    def expert(self, rng):
        """A scripted leader with .act(obs) -> (pos, quat, gripper, phase)."""

    def add_perturbations(self, kinds, rng):
        pass

    def privileged(self):
        return {}

    def after_step(self):
        """Called by Env.step once per control step, after the physics and before the
        success check: for task state that evolves with the contact (the erase task's
        marks). The peg has none."""

    def episode_metrics(self):
        """Task-specific figures of the episode so far (a dict of JSON numbers), which
        run_episode adds to the episode meta and 04_rollout to each rollout record
        (erase: the fraction of marks erased, the normal-force statistics). The peg has
        none."""
        return {}

    def target_offset_m(self):
        """Analysis only (never observed): the tool's lateral offset from where it must
        go, in the target's frame (m, 2-vector), or None where a task has no such point.
        04_rollout reports its median at the start and end of each rollout: the quickest
        sign of whether a policy looks at the image."""
        return None

    def target_xyz(self):
        """Analysis only (never observed): the world point (m) where the tool must go,
        the centre of the target's opening at the top of its fixture, or None where a
        task has no single target (erase wipes a region). The camera-geometry and vision
        probes (diagnostics/parallax.py, lib/vision_probe.py) regress on it."""
        return None

    # methods shared by every task
    def visual_box(self, half_extents, pos, quat, rgba):
        p, cid = self.p, self.cid
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba,
                                 physicsClientId=cid)
        return p.createMultiBody(0, -1, vs, pos, quat, physicsClientId=cid)


# name -> the Task subclass, or "module:Class" of a task in tasks/, imported on first use
# (task_class) so that a task's file is read only by those who run it.
TASKS = {"peg": "tasks.peg:PegTask",
         "erase": "tasks.erase:EraseTask",
         "connector": "tasks.connector:ConnectorTask"}


def task_class(name):
    """The Task subclass registered as `name`; ValueError naming the valid tasks."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    cls = TASKS[name]
    if isinstance(cls, str):
        import importlib
        module, attr = cls.split(":")
        cls = getattr(importlib.import_module(module), attr)
    return cls


def task_phases(name):
    """The phase names of task `name` (index = the logged phase)."""
    return tuple(task_class(name).phases)


# ----------------------------------------------------------------------------- env
class Env:
    """One simulated episode at a time. See the module docstring for frames and signs.

    obs (from reset and step) = dict(
        rgb (H, W, 3) uint8 wrist image,   wrench (6,) tared + filtered, TCP frame,
        gripper_force float N,             tcp_pos (3,) world m,  tcp_quat (4,) xyzw,
        gripper_pos float (opening, m),    t float (s since reset),
        phase int (PHASES index, from privileged state, never decreasing)).
    `status` in {"running", "success", "force", "timeout"}; `max_force_n` the largest
    filtered |f| so far; `workspace` = (lo, hi), the world box (m) into which `step`
    clamps every commanded TCP target (the rollout may clamp with it too)."""

    def __init__(self, task="peg", seed=0, image_size=IMAGE_SIZE_PX, perturb=(), gui=False,
                 timeout_s=TIMEOUT_S, force_limit_n=FORCE_LIMIT_N, clearance_m=None):
        import pybullet as p
        task_cls = task_class(task)
        if isinstance(perturb, str):
            perturb = tuple(x for x in perturb.split(",") if x)
        bad = [k for k in perturb if k not in PERTURBATIONS]
        if bad:
            raise ValueError(f"unknown perturbation {bad[0]!r}; valid: {', '.join(PERTURBATIONS)}")
        if int(image_size) < 8:
            raise ValueError(f"image_size must be >= 8, got {image_size}")
        self.p = p
        self.task_name, self.seed, self.image_size = task, int(seed), int(image_size)
        self.perturb = tuple(perturb)
        self.timeout_s, self.force_limit_n = float(timeout_s), float(force_limit_n)
        self.cid = p.connect(p.GUI if gui else p.DIRECT)
        self.task = task_cls(self)
        if clearance_m is not None:          # experiments only; the task's default otherwise
            self.task.clearance_m = float(clearance_m)
        self.render_enabled = True           # False: rgb is all zeros (physics benchmarks)
        self.workspace = (self.task.workspace_lo.copy(), self.task.workspace_hi.copy())
        self.clearance_m = self.task.clearance_m
        self.status, self.t, self.max_force_n = "running", 0.0, 0.0
        self._alpha = 1.0 - math.exp(-1.0 / (PHYSICS_HZ * FT_TAU_S))

    # --- episode
    def reset(self, seed=None):
        """Rebuild the world from scratch (bit-identical for a given seed)."""
        p, cid = self.p, self.cid
        if seed is not None:
            self.seed = int(seed)
        rng_scene = np.random.default_rng([self.seed, 0])
        self._rng_expert = np.random.default_rng([self.seed, 1])
        rng_vis = np.random.default_rng([self.seed, 2])
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=cid)
        p.setPhysicsEngineParameter(numSolverIterations=50, physicsClientId=cid)
        import pybullet_data
        self.plane = p.loadURDF(os.path.join(pybullet_data.getDataPath(), "plane.urdf"),
                                physicsClientId=cid)
        self.robot = Robot(p, cid, self.task)
        start_pos, start_quat, grip = self.task.build(rng_scene)
        q = self.robot.ik(start_pos, start_quat)
        self.robot.set_joints(q, grip / 2)
        self.robot.q_rest = q.copy()        # null-space posture = the start posture
        self._light = self._light_params(rng_vis if "light" in self.perturb else None)
        self.task.add_perturbations(self.perturb, rng_vis)
        self._cmd = (np.array(start_pos, float), np.array(start_quat, float), float(grip))
        # settle under the controller, then tare (the tool's weight reads zero)
        R = quat_to_mat(start_quat)
        raws = []
        for i in range(int(0.25 * PHYSICS_HZ)):
            self.robot.apply(self.robot.torques(start_pos, R, np.zeros(6)), grip)
            p.stepSimulation(physicsClientId=cid)
            raws.append(self.robot.raw_wrench_tcp())
        self._tare = np.mean(raws[-12:], axis=0)
        self._ft = np.zeros(6)
        self.status, self.t, self.max_force_n = "running", 0.0, 0.0
        self._n_phys = 0
        # (max filtered |f|, max raw |f|) over each control step's physics steps, N
        self.force_log = []
        return self._obs()

    def commanded(self):
        pos, quat, g = self._cmd
        return pos.copy(), quat.copy(), g

    def step(self, target_pos, target_quat, gripper_cmd):
        """Command a new target and advance 1/CONTROL_HZ s -> obs. The target is reached by
        linear (position) and slerp (orientation) interpolation from the previous one,
        with the interpolation's velocity as the damping reference. Stops early if the
        filtered |f| exceeds force_limit_n (status "force"). step_envs does the same for
        several episodes at once, with the same bits; this loop stays its own because one
        world through step_envs' batched path steps about 9% slower, which collection
        would pay."""
        v_ref = self._begin_step(target_pos, target_quat, gripper_cmd)
        for i in range(1, SUBSTEPS + 1):
            x_d, R_d, grip = self._substep_target(i / SUBSTEPS)
            self.robot.apply(self.robot.torques(x_d, R_d, v_ref), grip)
            self.p.stepSimulation(physicsClientId=self.cid)
            if not self._after_physics_step():
                break
        return self._end_step()

    # The parts of a control step, shared by Env.step and step_envs: _begin_step (check
    # the target, plan the interpolation), then per physics step _substep_target, the
    # torques and _after_physics_step, then _end_step.
    def _begin_step(self, target_pos, target_quat, gripper_cmd):
        if self.status != "running":
            raise RuntimeError(f"step() after the episode ended (status {self.status!r})")
        lo, hi = self.workspace
        pos1 = np.asarray(target_pos, float).reshape(3)
        q1 = np.asarray(target_quat, float).reshape(4)
        if not (np.all(np.isfinite(pos1)) and np.all(np.isfinite(q1)) and np.linalg.norm(q1) > 1e-6
                and math.isfinite(float(gripper_cmd))):
            raise ValueError(f"step(): non-finite or zero target {pos1}, {q1}, {gripper_cmd}")
        pos1 = np.clip(pos1, lo, hi)
        q1 = q1 / np.linalg.norm(q1)
        g1 = float(gripper_cmd)
        pos0, q0, g0 = self._cmd
        if np.dot(q0, q1) < 0:
            q1 = -q1
        R0, R1 = quat_to_mat(q0), quat_to_mat(q1)
        v_ref = np.r_[(pos1 - pos0) * CONTROL_HZ, rotvec_from_matrix(R1 @ R0.T) * CONTROL_HZ]
        self._plan = (pos0, pos1, q0, q1, g0, g1, v_ref)
        self._step_max = self._step_raw = 0.0       # (max filtered |f|, max raw |f|), N
        return v_ref

    def _substep_target(self, s):
        """The interpolated target at fraction s of the control step: x_d (3,), R_d (3, 3),
        the gripper command (m)."""
        pos0, pos1, q0, q1, g0, g1, _ = self._plan
        return pos0 + s * (pos1 - pos0), quat_to_mat(slerp(q0, q1, s)), g0 + s * (g1 - g0)

    def _after_physics_step(self):
        """Read and filter the F/T after one physics step; False once the filtered |f|
        exceeds force_limit_n (status "force": the control step stops there)."""
        self._n_phys += 1
        raw = self.robot.raw_wrench_tcp() - self._tare
        self._ft += self._alpha * (raw - self._ft)
        # |f| as sqrt(f.f): what np.linalg.norm computes, without its per-call overhead
        f = self._ft[:3]
        fmag = math.sqrt(f.dot(f))
        self._step_max = max(self._step_max, fmag)
        self._step_raw = max(self._step_raw, math.sqrt(raw[:3].dot(raw[:3])))
        self.max_force_n = max(self.max_force_n, fmag)
        if fmag > self.force_limit_n:
            self.status = "force"
            return False
        return True

    def _end_step(self):
        _, pos1, _, q1, _, g1, _ = self._plan
        self._cmd = (pos1, q1, g1)          # the target now in force
        self.task.after_step()
        self.force_log.append((self._step_max, self._step_raw))
        self.t = self._n_phys / PHYSICS_HZ
        if self.status == "running":
            if self.task.success():
                self.status = "success"
            elif self.t >= self.timeout_s - 1e-9:
                self.status = "timeout"
        return self._obs()

    def expert(self):
        return self.task.expert(self._rng_expert)

    def privileged(self):
        """Ground truth the policy never sees (for analysis, e.g. 05_explain): for the peg,
        hole_xy (world m), hole_yaw (rad), top_z, half_width_m, tip_in_hole (hole frame)."""
        return self.task.privileged()

    # --- sensors
    def _obs(self):
        x, q, _, _ = self.robot.tcp_pose()
        width, gforce = self.robot.gripper()
        return dict(rgb=self.render_wrist(), wrench=self._ft.copy(), gripper_force=float(gforce),
                    tcp_pos=x, tcp_quat=q, gripper_pos=float(width), t=float(self.t),
                    phase=int(self.task.phase()))

    @staticmethod
    def _light_params(rng):
        if rng is None:
            return dict(lightDirection=[0.4, -0.3, 1.0], lightColor=[1.0, 1.0, 1.0],
                        lightAmbientCoeff=0.6, lightDiffuseCoeff=0.5, lightSpecularCoeff=0.1)
        th, ph = rng.uniform(0, 2 * math.pi), rng.uniform(0.1, 1.2)
        return dict(lightDirection=[math.sin(ph) * math.cos(th), math.sin(ph) * math.sin(th), math.cos(ph)],
                    lightColor=list(rng.uniform(0.55, 1.0, 3)),
                    lightAmbientCoeff=float(rng.uniform(0.25, 0.8)),
                    lightDiffuseCoeff=float(rng.uniform(0.2, 0.8)),
                    lightSpecularCoeff=float(rng.uniform(0.0, 0.5)))

    def _render(self, eye, target, up, fov_deg, width, height):
        p = self.p
        view = p.computeViewMatrix(list(eye), list(target), list(up), physicsClientId=self.cid)
        proj = p.computeProjectionMatrixFOV(fov_deg, width / height, CAMERA_NEAR_M, CAMERA_FAR_M,
                                            physicsClientId=self.cid)
        img = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0,
                               physicsClientId=self.cid, **self._light)
        return np.asarray(img[2], np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    def render_wrist(self, size=None):
        """Wrist camera on the hand, 8 cm off the tool axis, 8.5 cm above the peg tip,
        tilted 30 deg toward the axis, 60 deg FOV, no shadows. The hole is in view at
        every start pose; once the peg is right above it, the peg hides the opening (as
        on a real wrist camera), and the dark rim band around it stays in view. The arm
        links wholly outside the view are left out of the render
        (Robot.hide_links_outside_view): the same frame, sooner."""
        size = size or self.image_size
        if not self.render_enabled:
            return np.zeros((size, size, 3), np.uint8)
        eye, target, up = self.wrist_view()
        hidden = self.robot.hide_links_outside_view(eye, target, up)
        try:
            return self._render(eye, target, up, CAMERA_FOV_DEG, size, size)
        finally:
            self.robot.show_links(hidden)

    def wrist_view(self):
        """The wrist camera's (eye, target, up) in the world frame (m): its optical axis
        is the camera link's z, its image up the link's x."""
        ls = self.p.getLinkState(self.robot.id, self.robot.cam_link, computeForwardKinematics=1,
                                 physicsClientId=self.cid)
        eye, R = np.array(ls[4]), quat_to_mat(ls[5])
        return eye, eye + 0.1 * R[:, 2], R[:, 0]

    def render_third_person(self, width=320, height=240):
        target = self.task.view_target()
        eye = target + np.array([0.35, -0.45, 0.30])
        return self._render(eye, target, [0, 0, 1], 45.0, int(width), int(height))

    def close(self):
        if getattr(self, "cid", None) is not None:
            try:
                self.p.disconnect(physicsClientId=self.cid)
            except Exception:
                pass
            self.cid = None

    def __del__(self):
        self.close()


def step_envs(envs, targets):
    """Env.step for several episodes at once, their physics steps in lockstep: envs (K
    Env), targets K (pos, quat, gripper) -> K obs. Every target is checked before any
    world moves, so an error leaves all of them as they were. Then the worlds go in
    groups of at most LOCKSTEP_GROUP (_step_group): within a group each physics step
    computes the torques in one impedance_torques call, then steps each world (they never
    interact). Each episode's outcome is bit-identical to stepping it alone with Env.step,
    whatever the grouping (tests/test_collect.py); only the numpy calls are shared."""
    v_ref = np.array([env._begin_step(*t) for env, t in zip(envs, targets)])
    obs = []
    for g in range(0, len(envs), LOCKSTEP_GROUP):
        obs += _step_group(envs[g:g + LOCKSTEP_GROUP], v_ref[g:g + LOCKSTEP_GROUP])
    return obs


def _step_group(envs, v_ref):
    """One control step of a few worlds whose targets _begin_step has planned, physics
    step by physics step -> their obs (each rendered while its world is still in cache)."""
    live = list(range(len(envs)))
    for i in range(1, SUBSTEPS + 1):
        s = i / SUBSTEPS
        x_d, R_d, grip = zip(*(envs[k]._substep_target(s) for k in live))
        tau = impedance_torques([envs[k].robot for k in live], np.array(x_d), np.array(R_d),
                                v_ref[live])
        still = []
        for k, t, g in zip(live, tau, grip):
            env = envs[k]
            env.robot.apply(t, g)
            env.p.stepSimulation(physicsClientId=env.cid)
            if env._after_physics_step():
                still.append(k)
        live = still
        if not live:
            break
    return [env._end_step() for env in envs]


def make_env(task="peg", seed=0, image_size=IMAGE_SIZE_PX, perturb=(), gui=False,
             timeout_s=TIMEOUT_S, force_limit_n=FORCE_LIMIT_N, clearance_m=None):
    """The world for `task`; seed s gives the same initial scene for every caller."""
    return Env(task, seed, image_size, perturb, gui, timeout_s, force_limit_n, clearance_m)


# ----------------------------------------------------------------------------- episodes
# One expert rollout, recorded step by step; the file it is saved to, its writer and its
# reader are lib/episode_files.py, a collection of many is lib/collection.py.
def run_episode(task="peg", seed=0, image_size=IMAGE_SIZE_PX, perturb=(), timeout_s=TIMEOUT_S,
                force_limit_n=FORCE_LIMIT_N, env=None, clearance_m=None, recovery_noise_m=0.0,
                search_noise_m=0.0):
    """Roll the expert out once. -> (arrays, meta). Step k holds obs_k and action_k;
    the last step is the terminal observation, its action recorded, never executed.
    recovery_noise_m / search_noise_m > 0 kick the executed targets of the approach / the
    touch search (lib/recovery.py) and add arrays["exec_pos"]; the kicks have their
    own random stream, seeded by `seed`."""
    own = env is None
    env = env or make_env(task, seed, image_size, perturb, timeout_s=timeout_s,
                          force_limit_n=force_limit_n, clearance_m=clearance_m)
    obs = env.reset(seed)
    expert = env.expert()
    rec = {k: [] for k in EPISODE_KEYS}
    kick_rng = np.random.default_rng([int(seed), 0xDA27])
    exec_log, n_kicks = [], 0
    n_search = 0
    first_contact = None
    while True:
        pos, quat, grip, ph_expert = expert.act(obs)
        n_search += ph_expert == 1
        exec_pos = pos
        agreed = int(ph_expert) if int(ph_expert) == int(obs["phase"]) else -1
        kick = recovery_kick(kick_rng, (recovery_noise_m, search_noise_m), len(rec["t"]), agreed)
        if kick is not None:
            exec_pos = pos.copy()
            exec_pos[:2] += kick
            expert.pos[:2] += kick          # the expert goes on from the executed target
            n_kicks += 1
        exec_log.append(exec_pos)
        if first_contact is None and obs["phase"] >= 1:
            first_contact = len(rec["t"])
        for k in ("rgb", "wrench", "gripper_force", "tcp_pos", "tcp_quat", "gripper_pos", "t", "phase"):
            rec[k].append(obs[k])
        rec["action_pos"].append(pos)
        rec["action_quat"].append(quat)
        rec["action_gripper"].append(grip)
        if env.status != "running":
            break
        obs = env.step(exec_pos, quat, grip)
    arrays = {k: np.array(rec[k], dtype) for k, (dtype, _) in EPISODE_FORMAT.items()}
    noisy = recovery_noise_m > 0 or search_noise_m > 0
    if noisy:
        arrays["exec_pos"] = np.array(exec_log, np.float64)
    # first-contact spike: the largest force in the 0.5 s around the first contact step
    k0 = first_contact if first_contact is not None else len(env.force_log)
    window = env.force_log[max(k0 - 2, 0):k0 + 5]
    spike = np.max(window, axis=0) if window else np.zeros(2)
    meta = dict(task=env.task_name, seed=int(env.seed), success=env.status == "success",
                status=env.status, clearance_m=env.clearance_m, image_size=env.image_size,
                schema_version=SCHEMA_VERSION, control_hz=CONTROL_HZ, physics_hz=PHYSICS_HZ,
                perturb=list(env.perturb), max_force_n=float(env.max_force_n),
                search_steps=int(n_search), walk_steps=int(getattr(expert, "walk_steps", 0)),
                contact_spike_n=float(spike[0]),
                contact_spike_raw_n=float(spike[1]), steps=len(arrays["t"]), duration_s=float(env.t),
                force_limit_n=env.force_limit_n, timeout_s=env.timeout_s)
    if noisy:
        meta.update(recovery_noise_m=float(recovery_noise_m), search_noise_m=float(search_noise_m),
                    recovery_kicks=n_kicks)
    meta.update(env.task.episode_metrics())
    if own:
        env.close()
    return arrays, meta


def main(argv=None):
    """`01_collect.py`: the flags and their checks (lib/collect_cli.py), then one episode in
    the GUI or a collection."""
    args = parse_args(argv)
    perturb, clearance_m = check_args(args)
    if args.gui:
        env = make_env(args.task, args.seed, args.image_size, perturb, gui=True,
                       timeout_s=args.timeout, clearance_m=clearance_m)
        _, meta = run_episode(seed=args.seed, env=env)
        print(json.dumps(meta))
        env.close()
        return 0
    s = collect(args.task, args.episodes, args.out, args.seed, args.workers, args.image_size, perturb,
                args.keep_failures, args.max_attempts, args.timeout, progress=not args.no_progress,
                clearance_m=clearance_m, recovery_noise_m=args.recovery_noise_mm * 1e-3,
                search_noise_m=args.search_noise_mm * 1e-3)
    print(json.dumps(s, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
