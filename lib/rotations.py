"""Rotations: quaternions (x, y, z, w, PyBullet's order), 3x3 matrices, the 6D rotation of
Zhou et al. (2019), rotation vectors and slerp.

Written element by element (no BLAS, no reductions) with a fixed order of operations,
so that a value is bit-identical whether it is computed alone (one live observation in
04_rollout, one physics step in 01_collect) or inside a whole episode (02_preprocess):
the live features then equal the dataset features exactly (tests/test_preprocess.py).
Every function takes any leading shape (..., 4) / (..., 3, 3) unless it says otherwise.
"""
import math

import numpy as np


def matmul3(A, B):
    """(..., 3, 3) @ (..., 3, 3), elementwise sums in a fixed order."""
    return (A[..., :, 0, None] * B[..., None, 0, :] + A[..., :, 1, None] * B[..., None, 1, :]
            + A[..., :, 2, None] * B[..., None, 2, :])


def transpose3(A):
    return np.swapaxes(A, -1, -2)


def vector_norm(v):
    """Euclidean norm over the last axis (length 3 or 4), fixed summation order."""
    s = v[..., 0] * v[..., 0]
    for i in range(1, v.shape[-1]):
        s = s + v[..., i] * v[..., i]
    return np.sqrt(s)


def quat_normalize(q):
    """(..., 4) -> unit quaternions (x, y, z, w)."""
    q = np.asarray(q, dtype=np.float64)
    return q / vector_norm(q)[..., None]


def quat_to_matrix(q, normalize=True):
    """(..., 4) quaternion (x, y, z, w) -> (..., 3, 3) rotation matrix. normalize=False
    trusts a unit input (the simulator's quaternions): no rounding is added to the physics."""
    q = np.asarray(q, dtype=np.float64)
    if normalize:
        q = quat_normalize(q)
    # one quaternion: python floats (twice as fast); many: one array per component
    x, y, z, w = q.tolist() if q.ndim == 1 else np.moveaxis(q, -1, 0)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    if q.ndim == 1:      # already (3, 3); the control loop calls this 50 times a step
        return R
    return np.ascontiguousarray(np.moveaxis(R, (0, 1), (-2, -1)))


def matrix_to_quat(R):
    """(..., 3, 3) rotation -> (..., 4) unit quaternion (x, y, z, w), w >= 0 (Shepperd's
    method: take the largest of w, x, y, z first, so no division by a small number)."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    k = np.argmax(np.stack([tr, m00, m11, m22], axis=-1), axis=-1)
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2                  # case w largest
    qw = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
                   (R[..., 1, 0] - R[..., 0, 1]) / s, 0.25 * s], -1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2
    qx = np.stack([0.25 * s, (R[..., 0, 1] + R[..., 1, 0]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                   (R[..., 2, 1] - R[..., 1, 2]) / s], -1)
    s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300)) * 2
    qy = np.stack([(R[..., 0, 1] + R[..., 1, 0]) / s, 0.25 * s, (R[..., 1, 2] + R[..., 2, 1]) / s,
                   (R[..., 0, 2] - R[..., 2, 0]) / s], -1)
    s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300)) * 2
    qz = np.stack([(R[..., 0, 2] + R[..., 2, 0]) / s, (R[..., 1, 2] + R[..., 2, 1]) / s,
                   0.25 * s, (R[..., 1, 0] - R[..., 0, 1]) / s], -1)
    k = k[..., None]
    q = np.where(k == 0, qw, np.where(k == 1, qx, np.where(k == 2, qy, qz)))
    q = q * np.where(q[..., 3:4] < 0, -1.0, 1.0)
    return quat_normalize(q)


def quat_multiply(a, b):
    """Hamilton product a * b of (x, y, z, w) quaternions (rotation b first, then a)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], -1)


def quat_conjugate(q):
    """The inverse of a unit quaternion (x, y, z, w)."""
    q = np.asarray(q, np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], -1)


def quat_angle(q_a, q_b):
    """Rotation angle (rad) between two quaternions (one pair, any norm)."""
    d = abs(float(np.dot(q_a, q_b)) / (np.linalg.norm(q_a) * np.linalg.norm(q_b)))
    return 2.0 * math.acos(min(1.0, d))


def quat_from_axis_angle(axis, angle):
    """One quaternion: rotation by `angle` (rad) about `axis` (any length)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[axis * math.sin(angle / 2), math.cos(angle / 2)]


def rotvec_from_matrix(R):
    """Log map SO(3) -> rotation vector (rad) of one (3, 3) matrix, robust near 0 and pi."""
    c = min(max((R[0, 0] + R[1, 1] + R[2, 2] - 1) / 2, -1.0), 1.0)
    angle = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * v
    if angle > math.pi - 1e-4:           # near pi: axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0))
        axis *= np.sign(v + (v == 0))
        return axis / (np.linalg.norm(axis) + 1e-12) * angle
    return v * angle / (2 * math.sin(angle))


def slerp(q0, q1, s):
    """Spherical interpolation between two unit quaternions, s in [0, 1] (the short way)."""
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / math.sqrt(q.dot(q))
    th = math.acos(d)
    return (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)


def rot6d_from_matrix(R):
    """(..., 3, 3) -> (..., 6): the first two columns [R[:,0], R[:,1]] (Zhou et al.)."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(d6):
    """(..., 6) -> (..., 3, 3) in SO(3) by Gram-Schmidt: b1 = a1/|a1|,
    b2 = (a2 - (b1.a2) b1)/|.|, b3 = b1 x b2. Any (noisy) input gives det = +1; a
    degenerate input (a1 = 0, or a2 parallel to a1) falls back to the nearest defined axis
    instead of NaN."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    n1 = vector_norm(a1)[..., None]
    ex = np.broadcast_to(np.array([1.0, 0.0, 0.0]), a1.shape)
    b1 = np.where(n1 > 1e-12, a1 / np.maximum(n1, 1e-300), ex)
    dot = (b1[..., 0] * a2[..., 0] + b1[..., 1] * a2[..., 1] + b1[..., 2] * a2[..., 2])[..., None]
    u2 = a2 - dot * b1
    n2 = vector_norm(u2)[..., None]
    # fallback: any unit vector orthogonal to b1
    alt = np.cross(b1, np.where(np.abs(b1[..., 0:1]) < 0.9, ex, np.array([0.0, 1.0, 0.0])))
    alt = alt / vector_norm(alt)[..., None]
    b2 = np.where(n2 > 1e-12, u2 / np.maximum(n2, 1e-300), alt)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


ID6 = rot6d_from_matrix(np.eye(3))  # 6D of the identity: (1, 0, 0, 0, 1, 0)
