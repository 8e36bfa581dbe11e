"""Stage 02: from raw episodes to training windows, with the same feature code online.

Paper: Sec. IV "Pipeline" and Sec. VII-A ("Implementation and protocol"). The stage

  * splits the F/T wrench into magnitude and direction (d_force = 9),
  * turns the TCP pose into frame-to-frame increments with the 6D rotation of
    Zhou et al. (d_pose = 10), and the commanded targets into increments in the same
    10-D encoding (d_action = 10),
  * windows the streams (T_w = 8 observations, T_h = 16 actions; eq. (windowchunk)),
  * min-max normalises the low-dimensional channels to [-1, 1] (training split only),
  * centre-crops and resizes the RGB frames (uint8 on disk; the model normalises pixels).

This file is the one home of these features: 04_rollout computes its live inputs with
`ObsWindow`, `force_features`, `pose_features` and turns predictions back into targets
with `integrate_actions`, so training and deployment cannot drift apart.

Run (from the repository root):

    .venv/bin/python 02_preprocess.py --raw data/peg --out data/peg/dataset.npz --image-size 80
    .venv/bin/python 02_preprocess.py --size-report          # disk size, 96 and 224 px

It prints episodes, steps, pairs and the size on disk, e.g. for 3 real 01_collect
episodes: "episodes 3 (skipped 0), steps 196, pairs 145 (train 97, val 48), image 64 px".
Reading the compressed episode files dominates: 200 episodes at 80 px take about 10 s
on a 2-core CPU. Rerunning with the same episodes and settings skips the work.

Size on disk: frames are N x S x S x 3 bytes, features about 380 B a step and indices
about 110 B a pair; `--size-report` predicts the total from the layout tables
(STEP_ARRAYS, PAIR_ARRAYS in lib/dataset_files.py, the home of the dataset's files and
their checks; docs/benchmarks.md lists it at 80, 96 and 224 px). Frames are stored once
per step, not once per window: copying T_w = 8 frames into every pair would take about
7x more.

Output (all loadable with plain numpy, no need for this script):

    dataset.npz          per-step features, window index arrays, split, normaliser, meta
                         (an uncompressed npz; `meta` is a JSON string)
    dataset.frames.npy   (N, S, S, 3) uint8 frames of all N steps, a raw .npy file so
                         that `np.load(path, mmap_mode="r")` memory-maps it (np.load
                         cannot memory-map a member of an .npz)
    stats.json           the normaliser (a copy; the one inside the dataset is used)

The two files cannot be paired wrongly: the npz's meta records the frames file's
fingerprint (`frames_fingerprint`: its size, a blake2b digest of all frame bytes taken
while they stream out, and one of sampled blocks: evenly spaced ones and every episode's
middle frame). `load_dataset` checks the size and the sampled blocks (about 1 MB read for
200 episodes); the up-to-date check rehashes every byte. So a rebuild killed after the
new frames replaced the old ones, but before the new npz did, is refused on load and
rebuilt by the next run, even when the frame counts match.

Frames of the features (why):
  * wrench: the TCP frame, as 01_collect logs it (a wrist sensor measures in its own
    frame, and contact directions relative to the tool are what matter for search);
  * pose and action translation increments: the WORLD frame, p_k - p_{k-1}. The hole
    axis is world z, and the paper's first-step z error (Table III) is a world-frame
    quantity, so a world-z increment maps one-to-one onto it;
  * rotation increments: the world-frame (left) increment dR_k = R_k R_{k-1}^T, so that
    R_k = dR_k R_{k-1}, encoded as its first two columns (6D, Zhou et al. 2019) and
    mapped back with Gram-Schmidt.

Choices the paper leaves open (each documented where it is made):
  * windows: L - 17 pairs per episode (`episode_windows`, with a diagram);
  * F/T direction: v / max(|v|, floor), a unit vector in contact and ~0 in free air,
    where the direction of a few-mN sensor reading is noise (`force_features`);
  * min-max: a dimension with range < 1e-4 is only centred, not scaled (Diffusion
    Policy), and unnormalising returns its training constant (`Normalizer`);
  * only successful episodes are used unless --keep-failed; episodes shorter than
    T_h + 2 steps have no pair and are skipped.

Options that go beyond the paper (off by default, recorded in the dataset's layout):
  * --pad-after K: also the last K windows of each episode (`episode_windows`);
  * --extra NAME ...: more input columns (`EXTRAS`): `cop`, two F/T columns, the centre
    of pressure on the tool face (d_force 11); `height`, one pose column, the TCP's
    height (d_pose 11). 03_train, 04_rollout and 05_explain follow the layout.
"""
import argparse
import json
import os
import sys

import numpy as np

from lib import layout as _layout
# The feature layout has its one home in lib/layout.py (so that sota.py needs no
# simulator); its names are this chapter's too.
from lib.layout import (ACTION_NAMES, COP_FZ_FLOOR_N, EXTRA_NAMES, FEATURE_LAYOUT,  # noqa: F401
                        FORCE_FLOOR_N, FORCE_NAMES, LEAD_Z, POSE_NAMES, T_H, T_W,
                        TORQUE_FLOOR_NM, extra_of, extras_of)
# The files (the episodes read, the dataset written, their fingerprints and checks) have
# their home in lib/dataset_files.py and keep their names here too
# (02_preprocess.load_dataset).
from lib.dataset_files import (FINGERPRINT_FIELDS, PAIR_ARRAYS, SCHEMA,  # noqa: F401
                               SCHEMA_VERSION, STEP_ARRAYS, Dataset, PreprocessError,
                               build_params, check_episode, dataset_fingerprint, dataset_meta,
                               dataset_size_bytes, dataset_up_to_date, episode_files,
                               fmt_bytes, frames_file_of, frames_mismatch, frames_path_for,
                               frames_sample_digest, json_digest, load_dataset, read_episode,
                               size_report, source_episode, write_npy_header)
from lib.episode_files import EPISODE_FORMAT
from lib.files import atomic_open, atomic_savez, atomic_write_json, new_digest, out_dir_problem
from lib.rotations import (ID6, matmul3, matrix_from_rot6d, matrix_to_quat, quat_normalize,
                           quat_to_matrix, rot6d_from_matrix, transpose3, vector_norm)

# ---------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------
RANGE_EPS = 1e-4           # min-max: dims whose range is below this are not scaled
# Direction floors (lib/layout: FORCE_FLOOR_N, TORQUE_FLOOR_NM): direction = v / max(|v|,
# floor). Above the floor it is the unit vector; below it shrinks smoothly to 0, so a
# sub-noise vector (free air) gives ~0 instead of a random unit vector, and a zero vector
# gives zeros (never NaN). Measured on 01_collect peg episodes: free-air |f| median 1-2 mN
# (max 0.17 N while moving), contact 0.6-2 N; free-air |tau| ~1e-4 N m, contact 5-17 mN m.

# Optional input features beyond the paper's (`--extra`, default none). Each is a name
# -> the modality it joins and the columns it appends after that modality's own (both
# lib/layout's EXTRA_FEATURES), and the function of the recorded streams that computes them.
#   cop: the centre of pressure on the tool face, r = (-tau_y, tau_x) / f_z (m, TCP frame).
#        The wrench's moments are about the TCP, the tool's face centre, so a support force
#        F at r = (r_x, r_y) on the face reads f_z = F, tau_x = F r_y, tau_y = -F r_x. A
#        touch search that walks away from the wall it rests on (the connector's expert)
#        reads exactly this ratio, which a network would otherwise have to form from the
#        magnitude and direction of f and tau, each min-max scaled. Not in the paper.
#        Divided by max(f_z, COP_FZ_FLOOR_N): in free air (f_z of a few mN) the ratio of
#        two noise readings is meaningless, and the floor keeps it near 0 instead
#        (COP_FZ_FLOOR_N, lib/layout).
#   height: the TCP's height, z of the world frame (m; the board and table sit at fixed
#        heights, so it is the height above them). The paper's pose features are
#        increments only, so no window tells how high the hand is. The connector's wrist
#        camera sits 8 cm off the tool axis: a socket offset along that axis and a change
#        of height move the socket alike in the image (parallax), and from the exact
#        projection of the socket's centre a regression recovers its x offset with R^2
#        0.27 from the image coordinates alone, 0.96 with the height (RESULTS.md). A
#        robot knows this height from its kinematics. Not in the paper.
#   lead_z: an ACTION column, how far the commanded target lies below (-) or above (+)
#        the TCP measured at the same step, world z (m). Under the impedance law a tool
#        resting on a surface pushes with K_z times this lead (3 N is 6 mm at K_z = 500
#        N/m), but the paper's increments carry the lead only as a running sum, which the
#        observation does not show: a policy that predicts each increment slightly short
#        presses less and less (erase: 0.30 N where the expert holds 2.84 N). Predicted
#        directly, the lead is an absolute quantity that sets the force at every step
#        (DexForce's force-informed targets, Adaptive Compliance Policy's virtual target).
#        04_rollout then commands z as the measured TCP z plus the predicted lead; x, y
#        and the rotation still chain the increments. Not in the paper.


def _cop(w):
    """(..., 6) wrench -> (..., 2) centre of pressure (m, TCP frame)."""
    return np.stack([-w[..., 4], w[..., 3]], axis=-1) / np.maximum(w[..., 2], COP_FZ_FLOOR_N)[..., None]


def _height(tcp_pos):
    """(..., 3) world TCP position -> (..., 1) its height (m)."""
    return np.asarray(tcp_pos, np.float64)[..., 2:3]


def _lead_z(streams):
    """(action_pos (T, 3), tcp_pos (T, 3)) -> (T, 1): target z minus the measured TCP z (m)."""
    action_pos, tcp_pos = (np.asarray(x, np.float64) for x in streams)
    return action_pos[..., 2:3] - tcp_pos[..., 2:3]


# name -> (modality, column names, function: force extras of the wrench, pose extras of
# the TCP position, action extras of (commanded target position, measured TCP position))
_EXTRA_FUNCTIONS = {"cop": _cop, "height": _height, LEAD_Z: _lead_z}
EXTRAS = {name: (modality, cols, _EXTRA_FUNCTIONS[name])
          for name, (modality, cols) in _layout.EXTRA_FEATURES.items()}


def extra_columns(extra, modality, stream):
    """The columns that the features of `extra` joining `modality` compute from that
    modality's recorded stream (the wrench for "force", the TCP position for "pose")."""
    unknown = [e for e in extra if e not in EXTRAS]
    if unknown:
        raise ValueError(f"{modality} features: unknown extra feature {unknown[0]!r}")
    return [EXTRAS[e][2](stream) for e in extras_of(extra, modality)]


def feature_layout(extra=()):
    """lib.layout.feature_layout, with an unknown feature as this stage's PreprocessError."""
    try:
        return _layout.feature_layout(extra)
    except _layout.LayoutError as e:
        raise PreprocessError(str(e)) from None


def layout_for(stored):
    """lib.layout.layout_for, with an unknown feature as this stage's PreprocessError."""
    try:
        return _layout.layout_for(stored)
    except _layout.LayoutError as e:
        raise PreprocessError(str(e)) from None


# The dtypes 01_collect stores the live streams with (lib/episode_files.EPISODE_FORMAT).
# ObsWindow rounds live observations the same way, so live features equal dataset
# features bit for bit.
STORED_DTYPES = {k: EPISODE_FORMAT[k][0]
                 for k in ("wrench", "gripper_force", "gripper_pos", "tcp_pos", "tcp_quat")}

# ---------------------------------------------------------------------------------------
# Features (Sec. IV "Pipeline", Sec. VII-A)
# ---------------------------------------------------------------------------------------
def force_features(wrench, gripper_force, extra=()):
    """(..., 6) wrench [fx, fy, fz, tx, ty, tz] (N, N m; TCP frame) and (...) gripper force
    (N) -> (..., 9) float64: |f|, f/|f|, |tau|, tau/|tau|, gripper force; then the columns
    of each `extra` feature (EXTRA_NAMES; "cop" adds the centre of pressure).
    The magnitude/direction split keeps the scale out of the direction (Sec. VII-A,
    "scale-stabilised"). The direction is v / max(|v|, floor) (FORCE_FLOOR_N,
    TORQUE_FLOOR_NM): the unit vector for any real contact, fading to 0 for vectors in
    the sensor noise, whose direction means nothing; a zero vector gives zeros."""
    w = np.asarray(wrench, dtype=np.float64)
    g = np.asarray(gripper_force, dtype=np.float64)
    if w.shape[-1] != 6 or w.shape[:-1] != g.shape:
        raise ValueError(f"force_features: wrench {w.shape} and gripper_force {g.shape} do not match")
    out = []
    for v, floor in ((w[..., 0:3], FORCE_FLOOR_N), (w[..., 3:6], TORQUE_FLOOR_NM)):
        n = vector_norm(v)
        out += [n[..., None], v / np.maximum(n, floor)[..., None]]
    out.append(g[..., None])
    return np.concatenate(out + extra_columns(extra, "force", w), axis=-1)


def _increments(pos, quat, grip):
    """Shared by pose and action features: row k = (p_k - p_{k-1} (world),
    6D(R_k R_{k-1}^T), grip_k); row 0 = (0, 6D(I), grip_0)."""
    pos = np.asarray(pos, dtype=np.float64)
    R = quat_to_matrix(quat)
    grip = np.asarray(grip, dtype=np.float64)
    T = pos.shape[0]
    out = np.empty((T, len(POSE_NAMES)))        # the layout of POSE_NAMES / ACTION_NAMES
    out[:, 9] = grip
    out[0, 0:3] = 0.0
    out[0, 3:9] = ID6
    if T > 1:
        out[1:, 0:3] = pos[1:] - pos[:-1]
        out[1:, 3:9] = rot6d_from_matrix(matmul3(R[1:], transpose3(R[:-1])))
    return out


def pose_features(tcp_pos, tcp_quat, gripper_pos, extra=()):
    """(T,3) world TCP positions (m), (T,4) quaternions (x,y,z,w), (T,) gripper position
    -> (T, 10) float64. Row k is the increment from step k-1 to k: translation (world
    frame, m), 6D of dR_k = R_k R_{k-1}^T, then the gripper position (absolute); then the
    columns of each pose feature in `extra` (EXTRAS; "height" adds the TCP's z, absolute).
    Row 0 has no predecessor: it is the zero increment (0, 6D(I), gripper_pos_0); no
    window uses it (see `episode_windows`), ObsWindow uses it only before step 1."""
    return np.concatenate([_increments(tcp_pos, tcp_quat, gripper_pos)]
                          + extra_columns(extra, "pose", tcp_pos), axis=-1)


def action_features(action_pos, action_quat, action_gripper, start_pos=None, start_quat=None,
                    exec_pos=None, tcp_pos=None, extra=()):
    """(T,3), (T,4), (T,) commanded targets -> (T, 10 + extras) float64. Row k is target_k relative
    to target_{k-1} (world translation, 6D of the world rotation increment), then the
    gripper command (absolute). Row 0 is relative to (start_pos, start_quat), the target in
    force before step 0, when given; otherwise the zero increment (no window uses it).
    exec_pos (T,3), from a collection with recovery noise: the targets actually executed.
    The translation of row k is then target_k - exec_pos_{k-1}, the expert's move from the
    target in force (a kick the expert did not choose is never in a label).
    Then the columns of each action feature in `extra` (EXTRAS; "lead_z" adds target_k's z
    minus tcp_pos_k's, which needs the measured (T,3) tcp_pos)."""
    f = _increments(action_pos, action_quat, action_gripper)
    if exec_pos is not None:
        e = np.asarray(exec_pos, np.float64)
        f[1:, 0:3] = np.asarray(action_pos, np.float64)[1:] - e[:-1]
    if start_pos is not None and start_quat is not None:
        first = _increments(np.stack([np.asarray(start_pos, np.float64),
                                      np.asarray(action_pos, np.float64)[0]]),
                            np.stack([np.asarray(start_quat, np.float64),
                                      np.asarray(action_quat, np.float64)[0]]),
                            np.zeros(2))
        f[0, :9] = first[1, :9]
    if not extras_of(extra, "action"):
        return f
    if tcp_pos is None:
        raise ValueError("action features: the 'lead_z' extra needs the measured tcp_pos")
    return np.concatenate([f] + extra_columns(extra, "action", (action_pos, tcp_pos)), axis=-1)


def integrate_actions(act, start_pos, start_quat):
    """The inverse of `action_features`: (..., T_h, 10) unnormalised increments chained
    from the target in force (env.commanded()) -> pos (..., T_h, 3) world, quat
    (..., T_h, 4) (x,y,z,w), gripper (..., T_h). The 6D part goes through Gram-Schmidt, so
    noisy predictions still give rotations. Float64 inside. Quaternion signs follow the
    start quaternion's hemisphere (continuous, so interpolation takes the short way)."""
    act = np.asarray(act, dtype=np.float64)
    if act.shape[-1] != 10:
        raise ValueError(f"integrate_actions: expected (..., T_h, 10), got {act.shape}")
    p = np.asarray(start_pos, dtype=np.float64)
    q0 = quat_normalize(start_quat)
    R = quat_to_matrix(q0)
    dR = matrix_from_rot6d(act[..., 3:9])
    pos, quat = [], []
    q_prev = q0
    for k in range(act.shape[-2]):
        p = p + act[..., k, 0:3]
        R = matmul3(dR[..., k, :, :], R)
        q = matrix_to_quat(R)
        flip = np.sum(q * q_prev, axis=-1, keepdims=True) < 0
        q = np.where(flip, -q, q)
        pos.append(p)
        quat.append(q)
        q_prev = q
    return np.stack(pos, -2), np.stack(quat, -2), act[..., :, 9].copy()


# ---------------------------------------------------------------------------------------
# Windows (eq. (windowchunk)): which steps are observed, predicted, executed
# ---------------------------------------------------------------------------------------
def episode_windows(L, T_w=T_W, T_h=T_H, pad_after=0):
    """Window and chunk indices of one episode of L steps -> obs_idx (P, T_w),
    act_idx (P, T_h) int32, local step indices; P = max(0, L - T_h - 1 + pad_after)
    (L - 17 for the paper's T_h = 16 and no padding, matching its counts: 198 episodes /
    32,974 steps -> 29,608 pairs).

    Logging convention (01_collect): step k = observation k, then action k (the target for
    [t_k, t_k+1)). The last step L-1 is the terminal observation; its action is recorded
    but never executed. Pose increments need a predecessor, so step 0 is never observed
    by a window (its pose row is a placeholder). Pair i, for i = 1 .. L-T_h-1:

        step k     0   1   2  ...  i-7 ...  i  i+1 ... i+15 ... L-2  L-1
        obs_k      .   o   o        o  ...  o                          (terminal)
                       |<-- observed: T_w = 8 -->|     (steps < 1 repeat step 1)
        action_k   .                        a   a  ...  a              (never run)
                                            |<- predicted: T_h = 16 ->|
                                            |<-exec->|  rollout runs the first
                                                        n_action of them, then replans

      * observed  = steps i-T_w+1 .. i, clipped to >= 1: the start is padded by
        repeating step 1 (never zeros), as Diffusion Policy's sampler does;
      * predicted = actions i .. i+T_h-1, which must stop at L-2 (the last executed one),
        so i <= L-1-T_h.
    Count: L - 1 - T_h pairs (= L-17, which fits both of the paper's totals: 198 episodes
    of 32,974 steps give 29,608 pairs, 199 of 35,374 give 31,991). The same count as
    (L-1) + (T_w-1) - (T_w+T_h) + 1 = L - T_h - 1.

    pad_after (0 .. T_h-1) adds the last pad_after windows, whose chunks run past the
    episode's end, padded by repeating the terminal step's recorded action (the expert's
    next target increment, never executed), as Diffusion Policy's sampler pads the end
    with copies of the last element. Without it, no window observes the last T_h steps:
    a task whose final decision falls there (erase: the retreat starts about 10 steps
    before the end, when the image shows no ink) never shows the policy that moment.
    """
    if not 0 <= int(pad_after) < T_h:
        raise PreprocessError(f"--pad-after {pad_after}: must be in 0..T_h-1 = {T_h - 1}")
    P = max(0, L - T_h - 1 + int(pad_after))
    i = np.arange(1, P + 1)
    obs_idx = np.maximum(i[:, None] + np.arange(-T_w + 1, 1)[None, :], 1)
    act_idx = np.minimum(i[:, None] + np.arange(T_h)[None, :], L - 1)
    return obs_idx.astype(np.int32).reshape(P, T_w), act_idx.astype(np.int32).reshape(P, T_h)


def window_steps(i, T_w=T_W):
    """Steps observed by the window ending at step i (the same rule as episode_windows;
    i = 0, before any increment exists, repeats step 0)."""
    lo = 1 if i >= 1 else 0
    return np.maximum(np.arange(i - T_w + 1, i + 1), lo)


# ---------------------------------------------------------------------------------------
# Normaliser (min-max to [-1, 1], Diffusion Policy's convention)
# ---------------------------------------------------------------------------------------
class Normalizer:
    """Per-dimension min-max to [-1, 1]: x_n = (x - center) * scale, center = (min+max)/2,
    scale = 2/(max-min). Centring first, then scaling, keeps float32 exact to ~1e-7; the
    algebraically equal x * scale + offset loses digits to cancellation (a 20 N gripper
    force with a 0.2 N range loses 1e-5).

    A "flat" dimension, whose range is below RANGE_EPS, is not scaled (scale 1), only
    shifted to its centre, as Diffusion Policy does, so its noise is not blown up.
    With hold_flat (default), `unnormalize` also returns the training constant (the centre)
    for a flat dimension, ignoring the network's output there: a flat dimension carries
    no information, and unscaled, a denoiser's residual error of ~1e-2 would become raw
    units, e.g. a 0.01 rad rotation increment per step where the expert never rotated.
    Works on numpy arrays and torch tensors (any leading shape, last axis = dims)."""

    def __init__(self, stats=None, range_eps=RANGE_EPS, hold_flat=True):
        self.range_eps = float(range_eps)
        self.hold_flat = bool(hold_flat)
        self.stats = {}  # name -> dict(min, max, center, scale, offset) of float64 arrays
        for name, s in (stats or {}).items():
            self.stats[name] = {k: np.asarray(v, dtype=np.float64) for k, v in s.items()}

    def fit(self, data):
        """data: dict name -> (N, D) array (e.g. "force", "pose", "action"). Returns self."""
        for name, x in data.items():
            x = np.asarray(x, dtype=np.float64)
            if x.ndim != 2 or x.shape[0] == 0:
                raise ValueError(f"Normalizer.fit: '{name}' needs a non-empty (N, D) array, got {x.shape}")
            if not np.all(np.isfinite(x)):
                raise ValueError(f"Normalizer.fit: '{name}' contains NaN or inf")
            lo, hi = x.min(0), x.max(0)
            rng = hi - lo
            flat = rng < self.range_eps
            scale = np.where(flat, 1.0, 2.0 / np.where(flat, 1.0, rng))
            center = (lo + hi) / 2
            self.stats[name] = {"min": lo, "max": hi, "center": center, "scale": scale,
                                "offset": -center * scale}  # offset: for x * scale + offset users
        return self

    def _get(self, name, x):
        if name not in self.stats:
            raise KeyError(f"Normalizer has no statistics for '{name}' (has {sorted(self.stats)})")
        s = self.stats[name]
        flat = (s["max"] - s["min"]) < self.range_eps
        inv = np.where(flat & self.hold_flat, 0.0, 1.0 / s["scale"])  # unnormalize gain
        if type(x).__module__.startswith("torch"):
            import torch
            return tuple(torch.as_tensor(v, dtype=x.dtype, device=x.device)
                         for v in (s["center"], s["scale"], inv)) + (x,)
        x = np.asarray(x)
        dt = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64
        return s["center"].astype(dt), s["scale"].astype(dt), inv.astype(dt), x.astype(dt, copy=False)

    def flat(self, name):
        """(D,) bool: the dimensions of `name` that are not scaled."""
        s = self.stats[name]
        return (s["max"] - s["min"]) < self.range_eps

    def normalize(self, name, x):
        center, scale, _, x = self._get(name, x)
        return (x - center) * scale

    def unnormalize(self, name, x):
        center, _, inv, x = self._get(name, x)
        return x * inv + center

    def to_dict(self):
        """JSON-serialisable: {"range_eps": e, "hold_flat": b, "stats": {name: {min, max,
        center, scale, offset}}} (lists of floats, one per dimension)."""
        return {"range_eps": self.range_eps, "hold_flat": self.hold_flat,
                "stats": {n: {k: v.tolist() for k, v in s.items()} for n, s in self.stats.items()}}

    @classmethod
    def from_dict(cls, d):
        if not isinstance(d, dict) or "stats" not in d:
            raise ValueError("Normalizer.from_dict: expected a dict with 'stats'")
        for name, s in d["stats"].items():
            missing = {"min", "max", "center", "scale"} - set(s)
            if missing:
                raise ValueError(f"Normalizer.from_dict: '{name}' lacks {sorted(missing)}")
        return cls(d["stats"], d.get("range_eps", RANGE_EPS), d.get("hold_flat", True))


# ---------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------
def preprocess_image(rgb, size):
    """(H, W, 3) uint8 -> (size, size, 3) uint8: centre crop to a square, then resize with
    cv2.INTER_AREA (area averaging, the right filter when shrinking). A square image of
    the right size is returned as is (01_collect already renders at the preset size)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"preprocess_image: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    H, W = rgb.shape[:2]
    if H == W == size:
        return rgb
    s = min(H, W)
    y0, x0 = (H - s) // 2, (W - s) // 2
    crop = rgb[y0:y0 + s, x0:x0 + s]
    if s == size:
        return np.ascontiguousarray(crop)
    import cv2
    return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_AREA)


# ---------------------------------------------------------------------------------------
# Live history for 04_rollout (must equal the dataset path)
# ---------------------------------------------------------------------------------------
class ObsWindow:
    """The last T_w observations of a live episode, as the policy sees them in training.

        w = ObsWindow(T_w, image_size=80)
        obs = env.reset(); w.push(obs)          # step 0
        ...                                     # after each env.step: w.push(obs)
        w.force() (T_w, 9), w.pose() (T_w, 10) float32 raw features, w.frames() (T_w,S,S,3)

    Same rule as `episode_windows`: the window ending at step i holds steps i-T_w+1..i,
    clipped to >= 1 (the first step with a pose increment). At step 0 there is no increment
    yet and no training pair ends there: the window then repeats step 0 (zero increment);
    `ready` is False until step 1, so a rollout can hold the initial target for step 0.
    Live values are first rounded to the dtypes 01_collect stores (STORED_DTYPES, e.g. the
    wrench as float32), features are computed by the same functions and cast to float32
    like the dataset's, so they are bit-identical to `load_dataset(...)` windows of the
    same episode."""

    def __init__(self, T_w=T_W, image_size=None, extra=()):
        self.T_w = int(T_w)
        self.image_size = image_size
        self.extra = tuple(extra)
        self.reset()

    def reset(self):
        self._hist = []  # last T_w + 1 raw observations (one extra for the increment)
        self.step = -1

    def push(self, obs):
        for k in ("rgb", "wrench", "gripper_force", "tcp_pos", "tcp_quat", "gripper_pos"):
            if k not in obs:
                raise KeyError(f"ObsWindow.push: obs lacks '{k}'")
        rgb = np.array(obs["rgb"], copy=True)  # the env may reuse its buffer
        if self.image_size is not None:
            rgb = preprocess_image(rgb, self.image_size)
        self.step += 1
        # round as the recorder does (STORED_DTYPES), then compute in float64 like the dataset
        c = {k: np.asarray(obs[k]).astype(d).astype(np.float64) for k, d in STORED_DTYPES.items()}
        self._hist.append({"rgb": rgb, "wrench": c["wrench"].reshape(6),
                           "gripper_force": float(c["gripper_force"]),
                           "tcp_pos": c["tcp_pos"].reshape(3), "tcp_quat": c["tcp_quat"].reshape(4),
                           "gripper_pos": float(c["gripper_pos"])})
        # keep step 1 while it can still be padding, and one predecessor for increments
        self._hist = self._hist[-(self.T_w + 1):]

    @property
    def ready(self):
        """True from step 1 on: the window is one that training has seen."""
        return self.step >= 1

    def _rows(self):
        if self.step < 0:
            raise RuntimeError("ObsWindow: push an observation first")
        steps = window_steps(self.step, self.T_w)
        first = self.step - len(self._hist) + 1  # step index of self._hist[0]
        return [self._hist[s - first] for s in steps], steps, first

    def force(self):
        rows, _, _ = self._rows()
        w = np.stack([r["wrench"] for r in rows])
        g = np.array([r["gripper_force"] for r in rows])
        return force_features(w, g, self.extra).astype(np.float32)

    def pose(self):
        rows, steps, first = self._rows()
        h = self._hist
        P = pose_features(np.stack([r["tcp_pos"] for r in h]), np.stack([r["tcp_quat"] for r in h]),
                          np.array([r["gripper_pos"] for r in h]), self.extra)
        return P[steps - first].astype(np.float32)

    def frames(self):
        rows, _, _ = self._rows()
        return np.stack([r["rgb"] for r in rows])


# ---------------------------------------------------------------------------------------
# Dataset: build (its files, fingerprints, size and loading: lib/dataset_files.py)
# ---------------------------------------------------------------------------------------
def _read_all(files, frames_path, image_size, T_w, T_h, keep_failed, progress, pad_after=0,
              extra=()):
    """One pass over the episodes: check them, compute per-step features and window
    indices, and stream the frames into a .npy file (never all frames in memory),
    hashing their bytes on the way (the frames fingerprint, returned last)."""
    try:
        from tqdm import tqdm
        it = tqdm(files, desc="episodes", disable=not progress, file=sys.stderr)
    except ImportError:
        it = files
    cols = {k: [] for k in STEP_ARRAYS}
    pairs = {k: [] for k in PAIR_ARRAYS}
    kept, skipped = [], []
    task = src_size = S_out = None
    n = 0
    digest = new_digest()                     # of the frame bytes, in order
    middles = []                              # row of each kept episode's middle frame
    with atomic_open(frames_path) as ff:      # renamed into place when all frames are in
        for path in it:
            arrays, meta = read_episode(path)
            name = os.path.basename(path)
            L, H, W = arrays["rgb"].shape[:3]
            if task is None:
                task, src_size, first = meta["task"], (H, W), name
                S_out = int(image_size) if image_size is not None else min(H, W)
                write_npy_header(ff, (0, S_out, S_out, 3), np.uint8)
                data_pos = ff.tell()
            if meta["task"] != task:
                raise PreprocessError(f"{name}: task '{meta['task']}' differs from '{task}' "
                                      f"of {first} (mixed tasks)")
            if (H, W) != src_size:
                raise PreprocessError(f"{name}: image size {H}x{W} differs from {src_size[0]}x"
                                      f"{src_size[1]} of {first} (mixed image sizes)")
            if not keep_failed and not meta.get("success", True):
                skipped.append((name, "failed"))
                continue
            if L < T_h + 2:
                skipped.append((name, f"{L} steps < T_h + 2 = {T_h + 2}"))
                continue
            e = len(kept)
            cols["force"].append(force_features(arrays["wrench"], arrays["gripper_force"],
                                                extra))
            cols["pose"].append(pose_features(arrays["tcp_pos"], arrays["tcp_quat"], arrays["gripper_pos"],
                                              extra))
            cols["action"].append(action_features(arrays["action_pos"], arrays["action_quat"],
                                                  arrays["action_gripper"],
                                                  exec_pos=arrays.get("exec_pos"),
                                                  tcp_pos=arrays["tcp_pos"], extra=extra))
            cols["episode"].append(np.full(L, e))
            cols["step"].append(np.arange(L))
            for k in ("phase", "t", "tcp_pos", "tcp_quat", "action_pos", "action_quat",
                      "action_gripper", "wrench"):
                cols[k].append(arrays[k])
            o, a = episode_windows(L, T_w, T_h, pad_after)
            skip = meta.get("unlabelled_steps") or []
            if skip:       # [a, b): drop the windows whose 4 executed actions all fall there
                first = a[:, 0]
                keep = ~((first >= skip[0]) & (first + 4 <= skip[1]))
                o, a = o[keep], a[keep]
            pairs["obs_idx"].append(o + n)  # global row indices into the per-step arrays
            pairs["act_idx"].append(a + n)
            pairs["pair_episode"].append(np.full(len(o), e))
            pairs["pair_step"].append(a[:, 0])  # i: last observed step = first action step
            for k in range(L):
                frame = np.ascontiguousarray(preprocess_image(arrays["rgb"][k], S_out)).tobytes()
                digest.update(frame)
                ff.write(frame)
            middles.append(n + L // 2)
            n += L
            kept.append(path)
        if not kept:
            raise PreprocessError(f"no usable episode among {len(files)} ({len(skipped)} skipped, "
                                  f"e.g. {skipped[0][0]}: {skipped[0][1]}; see --keep-failed)")
        # fix the frame count in the header; numpy's header has room for any count
        end = ff.tell()
        ff.seek(0)
        write_npy_header(ff, (n, S_out, S_out, 3), np.uint8)
        if ff.tell() != data_pos:
            raise PreprocessError("internal: .npy header length changed")
        ff.seek(end)
        ff.flush()                            # the sampled blocks are read back from disk
        fingerprint = {"bytes": int(end), "header_bytes": int(data_pos),
                       "blake2b": digest.hexdigest(),
                       "sampled_blake2b": frames_sample_digest(ff.name, data_pos,
                                                               S_out * S_out * 3, middles)}
    return cols, pairs, kept, skipped, task, src_size, S_out, n, fingerprint


def build_dataset(raw_dir, out_path, image_size=None, val_frac=0.1, seed=0, T_w=T_W, T_h=T_H,
                  keep_failed=False, progress=True, pad_after=0, extra=()):
    """Episodes of raw_dir (episode_*.npz) -> out_path (.npz) + frames .npy + stats.json.
    image_size None keeps the episodes' size. Failed episodes (meta success false) are
    skipped unless keep_failed, and so are episodes too short for one pair (L < T_h + 2).
    The split is by episode (seeded); the normaliser is fitted on the rows the training
    pairs read. Returns a summary dict (counts and bytes on disk)."""
    if not 0.0 <= val_frac < 1.0:
        raise PreprocessError(f"--val-frac {val_frac}: must be in [0, 1)")
    if image_size is not None and int(image_size) < 1:
        raise PreprocessError(f"--image-size {image_size}: must be positive")
    if os.path.isdir(out_path):
        raise PreprocessError(f"--out {out_path}: is a folder; give the dataset file, e.g. "
                              f"{os.path.join(out_path, 'dataset.npz')}")
    problem = out_dir_problem(os.path.dirname(os.path.abspath(out_path)))
    if problem:
        raise PreprocessError(f"--out {out_path}: {problem}")
    layout = feature_layout(extra)          # checks the names first
    extra = extra_of(layout)
    files = episode_files(raw_dir)
    params = build_params(files, image_size, val_frac, seed, T_w, T_h, keep_failed, pad_after,
                          extra)
    fr_path = frames_path_for(out_path)
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    cols, pairs, kept, skipped, task, src_size, S_out, n, frames_fp = _read_all(
        files, fr_path, image_size, T_w, T_h, keep_failed, progress, pad_after, extra)
    step = {k: np.concatenate(v).astype(STEP_ARRAYS[k][1]) for k, v in cols.items()}
    pairs = {k: np.concatenate(v).astype(PAIR_ARRAYS[k][1]) for k, v in pairs.items()}
    # split by episode, seeded
    E = len(kept)
    n_val = int(round(val_frac * E))
    if val_frac > 0 and E >= 2:
        n_val = min(max(n_val, 1), E - 1)
    else:
        n_val = 0
    perm = np.random.default_rng(seed).permutation(E)
    val_eps = np.sort(perm[:n_val])
    is_val = np.isin(pairs["pair_episode"], val_eps)
    train_pairs = np.flatnonzero(~is_val).astype(np.int32)
    val_pairs = np.flatnonzero(is_val).astype(np.int32)
    # normaliser: the rows the training pairs read
    obs_rows = np.unique(pairs["obs_idx"][train_pairs])
    act_rows = np.unique(pairs["act_idx"][train_pairs])
    norm = Normalizer().fit({"force": step["force"][obs_rows], "pose": step["pose"][obs_rows],
                             "action": step["action"][act_rows]})
    names = [os.path.basename(p) for p in kept]
    meta = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION,
        "source": raw_dir, "task": task, "T_w": int(T_w), "T_h": int(T_h),
        "image_size": int(S_out), "source_image_size": list(src_size),
        "feature_layout": dict(layout, T_w=int(T_w), T_h=int(T_h)),
        "episode_files": names,
        "train_episodes": [os.path.join(raw_dir, names[e]) for e in range(E) if e not in set(val_eps.tolist())],
        "val_episodes": [os.path.join(raw_dir, names[e]) for e in val_eps],
        "skipped": [list(s) for s in skipped],
        "val_frac": float(val_frac), "seed": int(seed),
        "frames_file": os.path.basename(fr_path),
        "frames_fingerprint": frames_fp,
        "n_steps": int(n), "n_pairs": int(len(pairs["obs_idx"])),
        "window_rule": ("pair i = 1..L-T_h-1: obs steps max(1, i-T_w+1..i), actions i..i+T_h-1"
                        if not pad_after else
                        f"pair i = 1..L-T_h-1+{int(pad_after)}: obs steps max(1, i-T_w+1..i), "
                        "actions min(i..i+T_h-1, L-1)"),
        "build_params": params,
    }
    stats = norm.to_dict()
    atomic_savez(out_path, compressed=False, meta=np.array(json.dumps(meta)),
                 stats=np.array(json.dumps(stats)), train_pairs=train_pairs,
                 val_pairs=val_pairs, **step, **pairs)
    atomic_write_json(os.path.join(os.path.dirname(os.path.abspath(out_path)), "stats.json"),
                      stats, indent=1)
    disk = os.path.getsize(out_path) + os.path.getsize(fr_path)
    return {"episodes": E, "skipped": len(skipped), "steps": int(n), "pairs": meta["n_pairs"],
            "train_pairs": int(len(train_pairs)), "val_pairs": int(len(val_pairs)),
            "image_size": int(S_out), "frames_bytes": os.path.getsize(fr_path),
            "npz_bytes": os.path.getsize(out_path), "disk_bytes": disk,
            "predicted": dataset_size_bytes(n, meta["n_pairs"], S_out, T_w, T_h)}


# ---------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description="Build the training dataset (windows, features, "
                                 "normaliser) from 01_collect episodes.")
    ap.add_argument("--raw", help="folder with episode_*.npz files (01_collect --out)")
    ap.add_argument("--out", help="dataset file to write, e.g. data/peg/dataset.npz "
                    "(frames go to DATASET.frames.npy, the normaliser also to stats.json)")
    ap.add_argument("--image-size", type=int, default=None,
                    help="square frame size in px (default: the episodes' size)")
    ap.add_argument("--val-frac", type=float, default=0.1,
                    help="fraction of episodes held out for validation (default 0.1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the train/val split")
    ap.add_argument("--T-w", dest="T_w", type=int, default=T_W,
                    help=f"observation window length T_w (default {T_W}, Table I)")
    ap.add_argument("--T-h", dest="T_h", type=int, default=T_H,
                    help=f"action chunk length T_h (default {T_H}, Table I)")
    ap.add_argument("--pad-after", type=int, default=0, metavar="K",
                    help="also use the last K windows of each episode, their action chunks "
                    "padded with the terminal action (0 = the paper's L - T_h - 1 windows; "
                    "at most T_h - 1; erase needs it to see its retreat)")
    ap.add_argument("--extra", nargs="*", default=[], metavar="NAME",
                    choices=sorted(EXTRA_NAMES),
                    help="extra input features, not in the paper (default: none): 'cop' = "
                    "two F/T columns, the centre of pressure on the tool face "
                    "(-tau_y, tau_x) / f_z in m; 'height' = one pose column, the TCP's "
                    "height (world z, m), which the increments alone do not give; "
                    "'lead_z' = one action column, the target's z minus the measured "
                    "TCP's (m), which sets the contact force (04_rollout commands it "
                    "against the measured TCP)")
    ap.add_argument("--keep-failed", action="store_true",
                    help="also use episodes whose meta says success=false")
    ap.add_argument("--size-report", action="store_true",
                    help="only print the predicted size on disk of a 200-episode dataset "
                    "(150 steps each) at 80, 96 and 224 px, and exit")
    ap.add_argument("--force", action="store_true",
                    help="rebuild even if the dataset is up to date (same episodes and settings)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.size_report:
        print("\n".join(size_report()))
        return 0
    if not args.raw or not args.out:
        ap.error("--raw and --out are required (or use --size-report)")
    if args.T_w < 1 or args.T_h < 1:
        raise SystemExit(f"error: --T-w {args.T_w} / --T-h {args.T_h}: must be positive")
    if not args.force and dataset_up_to_date(args.out, args.raw, args.image_size, args.val_frac,
                                             args.seed, args.T_w, args.T_h, args.keep_failed,
                                             args.pad_after, args.extra):
        ds = load_dataset(args.out)
        print(f"{args.out} is up to date ({len(ds.meta['episode_files'])} episodes, "
              f"{len(ds.force)} steps, {len(ds)} pairs); --force rebuilds it")
        return 0
    try:
        s = build_dataset(args.raw, args.out, args.image_size, args.val_frac, args.seed,
                          args.T_w, args.T_h, keep_failed=args.keep_failed,
                          progress=not args.quiet, pad_after=args.pad_after,
                          extra=args.extra)
    except PreprocessError as e:
        raise SystemExit(f"error: {e}")
    print(f"episodes {s['episodes']} (skipped {s['skipped']}), steps {s['steps']}, pairs "
          f"{s['pairs']} (train {s['train_pairs']}, val {s['val_pairs']}), image {s['image_size']} px")
    print(f"on disk: frames {fmt_bytes(s['frames_bytes'])} + npz {fmt_bytes(s['npz_bytes'])} = "
          f"{fmt_bytes(s['disk_bytes'])}; memory when loaded: {fmt_bytes(s['npz_bytes'])} "
          f"(frames memory-mapped), {fmt_bytes(s['disk_bytes'])} with frames in RAM")
    print(f"wrote {args.out}, {frames_path_for(args.out)}, "
          f"{os.path.join(os.path.dirname(os.path.abspath(args.out)), 'stats.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
