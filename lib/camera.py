"""The wrist camera's projection in numpy: where a world point appears to the policy.

01_collect renders the wrist image from the fixed hand -> camera joint (Env.wrist_view,
CAMERA_IN_HAND, CAMERA_FOV_DEG); this is the same camera model without a renderer, checked
against Env.wrist_view to 3e-8 m (tests/test_connector.py). Used by the benchmarks (the
peg hole's visibility at the start, tools/bench.py), the encoder pretraining's scene
labels (lib/vision_probe.py) and the diagnostics (diagnostics/parallax.py,
diagnostics/ot_focus.py). Importing it imports 01_collect.
"""
import numpy as np

from lib import import_stage
from lib.rotations import quat_from_axis_angle, quat_to_matrix

C = import_stage("01_collect")


def camera_pose(tcp_pos, tcp_quat, tool_tip_in_hand_m):
    """TCP pose (world) -> wrist camera (eye (3,), rotation (3, 3); columns: image up,
    image right, optical axis), from the fixed hand -> camera joint of 01_collect."""
    R = C.quat_to_mat(tcp_quat)
    hand = np.asarray(tcp_pos) - R[:, 2] * tool_tip_in_hand_m
    pitch = quat_to_matrix(quat_from_axis_angle([0.0, 1.0, 0.0], C.CAMERA_IN_HAND["pitch_rad"]))
    return hand + R @ np.array(C.CAMERA_IN_HAND["xyz"]), R @ pitch


def to_camera(points, eye, Rc):
    """World points (n, 3) -> camera-frame coordinates (n, 3): (up, right, depth)."""
    return (np.asarray(points, float) - eye) @ Rc


def in_view(d):
    """Camera-frame points (n, 3) -> mask of those in front of the camera and inside its
    CAMERA_FOV_DEG field of view on both image axes."""
    lim = np.tan(np.radians(C.CAMERA_FOV_DEG / 2))
    return (d[:, 2] > 0) & (np.abs(d[:, 0]) <= lim * d[:, 2]) & (np.abs(d[:, 1]) <= lim * d[:, 2])


# The peg hole as the camera sees it: the opening (10.05 mm half width) and the 5 mm dark
# rim band around it (tasks/peg.py, PegTask._hole_visual), in the hole frame.
HOLE_FOOTPRINT_HALF_M = 0.015


def hole_lattice(task, half_m, n, dz_m=0.0):
    """An n x n lattice of world points over +-half_m of the peg hole's frame (centre
    hole_xy, rotated by hole_yaw), dz_m above the block top. -> (n * n, 3)"""
    g = np.linspace(-half_m, half_m, n)
    a, b = np.meshgrid(g, g)
    c, s = np.cos(task.hole_yaw), np.sin(task.hole_yaw)
    return np.stack([task.hole_xy[0] + c * a - s * b, task.hole_xy[1] + s * a + c * b,
                     np.full_like(a, task.top_z + dz_m)], -1).reshape(-1, 3)


def target_xyz(env):
    """The target's centre (world, m): Task.target_xyz, or an error for a task without one."""
    s = env.task.target_xyz()
    if s is None:
        raise SystemExit(f"error: task {env.task_name!r} has no single target to project "
                         f"(its Task.target_xyz is None)")
    return np.asarray(s, float)
