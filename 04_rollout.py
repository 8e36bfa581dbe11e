"""Stage 04: closed-loop deployment, the evaluation protocol, the latency table and the
cutoff-and-reset wrapper (paper Sec. VII; Fig. pipeline, Table III, Sec. VII-C).

The trained policy takes the expert's seat in the 01_collect world. At f_infer = 10 Hz:

    obs_k ──► ObsWindow (02_preprocess: the same features as training)
          ──► normalise with the checkpoint's statistics
          ──► Policy: encode the newest frame (frame cache), fuse, N_infer DDIM steps
          ──► a chunk of T_h = 16 pose increments (normalised) ──► unnormalise
          ──► integrate_actions, chained from the target in force (env.commanded())
          ──► clamp (workspace box, max translation / rotation per step)
          ──► env.step: the same impedance loop the expert used

Receding horizon (the Diffusion Policy picture, T_w = 8 observed, T_h = 16 predicted):

    step:      k-7 ... k | k+1 ... k+15
    observed:  o o o o o o o o
    predicted:               a a a a a a a a a a a a a a a a
    executed:                a a a a              (n_action = 4, then replan)

Default n_action = 4 (DEFAULT_N_ACTION says why); measure another with `--n-action 8` on
the same seeds.

The simulation is synchronous: physics waits while the policy thinks, so the success
rates do not depend on this CPU's speed. That also lets an evaluation worker step K
episodes in lockstep (--envs-per-worker K, default 16; rollout_batch) and make ONE policy
call per decision round for all of them: at batch 1 a decision is mostly per-call
overhead (93 ms at the quick preset), at batch 16 it costs 15 ms an episode, and the new
frames of all K are encoded in one batch (2.2 ms a frame instead of 4). Each decision
keeps its own seeded noise, so an episode does what it does alone, up to float32
rounding: the batched UNet's epsilon differs by about 1e-6, which DDIM's first step from
pure noise multiplies by 1/sqrt(alpha_bar_99) = 2,000 before the clip to [-1, 1]; measured
up to 9e-4 in the normalised actions of a (30-step) 80 px quick checkpoint at batch 16,
7e-7 with the untrained test policy, whose x0 clips (tests/test_rollout.py). On 40 seeds
of 12 s with that checkpoint, K = 16 and K = 1 gave the same reason and steps on every
seed and final TCP positions within 4 um. K = 1 is the reference
path, one episode and one decision at a time (rollout_episode; videos, --cutoff and
05_explain use it).

`--latency` measures whether the batch-1 decision would fit the 100 ms deadline of a
real 10 Hz loop (Table III); docs/benchmarks.md has the measured table at both presets.

Commands (expected times on the shared 2-core CPU, quick preset, 80 px):
    # evaluation: results.jsonl, summary.json, eval.png (success bar + time KDE),
    # cutoff.json + cutoff.png. About 0.2 s of wall time per simulated second and worker
    # (N_infer = 10, n_action = 4, 16 episodes per worker in lockstep): 200 episodes of
    # 12 s on 2 workers took 241 s (100 env steps/s); each episode that times out
    # (100 s) adds about 10 s. The env steps are now 2/3 of the time (10-13 ms each: the
    # impedance loop's 24 physics steps 7 ms, the wrist render 3 ms), the policy 6 ms.
    python 04_rollout.py --ckpt runs/peg_sota/ckpt.pt --episodes 200 --seed 1000 \\
        --workers 2 --out runs/peg_sota/eval
    # the same one episode at a time per worker (the reference path): 2.5x slower,
    # 0.5 s per simulated second and worker (40 env steps/s on 2 workers)
    python 04_rollout.py --ckpt ... --envs-per-worker 1 --out runs/peg_sota/eval_k1
    # visual perturbations, modality zero-masking at evaluation time
    python 04_rollout.py --ckpt ... --perturb light,distractor,occlusion --out ...
    python 04_rollout.py --ckpt ... --mask force --out runs/peg_sota/eval_mask_force
    # a video of the first episode (wrist view beside a third-person view; VP9 WebM)
    python 04_rollout.py --ckpt ... --episodes 1 --video --out runs/peg_sota/video
    # Table III: latency vs N_infer with and without the frame cache (about 1 min at
    # the quick preset; the paper preset, untrained, timings only: about 6 min)
    python 04_rollout.py --ckpt ... --latency --data data/peg/dataset.npz --out ...
    python 04_rollout.py --latency --latency-preset paper --data data/peg/dataset.npz \\
        --latency-windows 5 --out runs/latency_paper
    # cutoff-and-reset run live (auto: the cutoff selected from single-attempt results)
    python 04_rollout.py --ckpt ... --cutoff auto --cutoff-from runs/peg_sota/eval \\
        --out runs/peg_sota/eval_cutoff
    # overlay several evaluations; or recompute summary and figures from results.jsonl
    python 04_rollout.py --compare runs/peg_sota/eval runs/peg_ca/eval --out runs/compare
    python 04_rollout.py --analyze --out runs/peg_sota/eval

Outputs in --out: results.jsonl (one line per finished episode; a rerun skips the seeds
already there), eval_config.json (the settings; a rerun with other settings, or with
another checkpoint under the same path, is refused: it records the digest of the weights
evaluated; envs_per_worker is recorded, not matched), summary.json, eval.png, cutoff.json,
cutoff.png, videos/seed_XXXXX.webm (VP9; .mp4 where opencv lacks VP9), latency.json,
latency.md, compare.png. The figures, tables and videos
are drawn by lib/report.py and lib/video.py.
"""
import argparse
import collections
import hashlib
import json
import math
import multiprocessing as mp
import os
import pickle
import queue
import time

import numpy as np
import torch

import sota
from lib import brief, import_stage, run_command
from lib.checkpoint import CheckpointError, load_policy, weights_digest
from lib.files import atomic_write, atomic_write_json, json_default, out_dir_problem
from lib.rotations import quat_conjugate, quat_multiply

C = import_stage("01_collect")        # the world: make_env, TASKS, limits, CONTROL_HZ
pre = import_stage("02_preprocess")   # ObsWindow, features, integrate_actions, Normalizer
# ---------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------
# Actions executed per chunk before replanning: in a probe with a small diffusion policy
# on an easier peg task, executing 4 of 16 gave 80/80 where 8 of 16 gave 70/80.
DEFAULT_N_ACTION = 4
DEFAULT_EPISODES = 200          # paper protocol: about 200 rollouts per condition
DEFAULT_SEED = 1000             # first held-out seed (01_collect demonstrations use 0..)
# Episodes per worker stepped in lockstep, one batched policy call per decision round
# (rollout_batch); 1 = one episode at a time (rollout_episode, the reference path).
DEFAULT_ENVS_PER_WORKER = 16
# Clamp on each commanded target, relative to the previous commanded target. The expert
# moves at most 3 cm/s and never rotates after the start (01_collect PegExpert). Measured
# with a wild policy (random chunks, all clamped) in free air: 1 cm + 5 deg per step made
# the tool's inertia alone read 5-8 N on the filtered F/T (a spurious safety abort);
# 5 mm + 1 deg per step kept it at 1.7-2.4 N (8 seeds).
MAX_STEP_TRANSLATION_M = 0.005  # per control step (0.1 s), i.e. 5 cm/s
MAX_STEP_ROTATION_RAD = math.radians(1.0)  # per control step, i.e. 10 deg/s
# How far the commanded target may lead the measured TCP downward (world z, the
# insertion axis). Under the impedance law the static contact force is K_z times this
# lead, so 5 mm bounds a press at 2.5 N (K_z = 500 N/m), half the 5 N safety limit,
# while the expert never leads by more than 3 mm (its 1.5 N press; measured over 200
# demonstrations). Our choice, not the paper's: it is the "clamped" of the paper's
# pipeline made force-aware, as force-limited impedance controllers on real arms do.
# Off with --max-z-lead 0.
MAX_Z_LEAD_M = 0.005
# The same idea sideways, for tasks that set Task.max_xy_lead_m (default off): while the
# wrist feels contact (|f| > CONTACT_FORCE_N), the target is kept within max_xy_lead_m
# of the measured TCP in x and y. A blocked TCP turns a lateral lead into a side force
# (K_xy = 1,500 N/m: 0.6 mm is 0.9 N), and a policy that never saw a side load in the
# demonstrations has nothing that pulls an accumulated lead back. Our choice, not the
# paper's. Off with --max-xy-lead 0.
CONTACT_FORCE_N = 1.0
# With the lead_z action column (02_preprocess --extra lead_z), how much deeper the
# commanded lead may get in one control step. Over erase's 200 demonstrations the
# expert's lead deepens by at most 0.51 mm a step in contact (its press ramp), while the
# first lead_z policy jumped 2.2 mm between two chunks, a 1.1 N step of the normal force
# that rang past the 5 N limit (18 of 50 tuning seeds aborted). Rising is not limited:
# lifting off never pushes. Our choice, not the paper's.
MAX_LEAD_DEEPEN_M = 0.0006
# The workspace box is the task's (01_collect: env.workspace, world frame, m).
GRIPPER_RANGE_M = (0.0, 0.08)   # Panda finger opening command (two fingers of 0-0.04 m)

WILSON_Z = 1.959963984540054    # two-sided 95% normal quantile
# Cutoff-and-reset (Sec. VII-C): a 1 s reset overhead, the 100 s budget, minimise the
# 99th percentile of success-only total time subject to >= 99.5% success.
RESET_OVERHEAD_S = 1.0
CUTOFF_BUDGET_S = 100.0
CUTOFF_MIN_SUCCESS = 0.995
CUTOFF_PERCENTILE = 99.0
CUTOFF_N_SIM = 10000            # simulated wrapped episodes per candidate cutoff
CUTOFF_GRID_S = 1.0             # candidate cutoffs: every second plus every success time

LATENCY_N_INFER = tuple(range(1, 11))  # Table III columns
LATENCY_WINDOWS = 20            # validation windows timed per N_infer
LATENCY_REPEATS = 2             # timings per window and N_infer
REASONS = ("success", "force", "timeout")


class RolloutError(Exception):
    """Bad input (checkpoint, flags, folders): main() prints it as one line and exits 2."""


# ---------------------------------------------------------------------------------------
# Checkpoint loading and compatibility with the world
# ---------------------------------------------------------------------------------------
def parse_list(text, allowed, flag):
    if text is None or text == "" or text == "none":
        return ()
    items = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in items if s not in allowed]
    if bad:
        raise RolloutError(f"{flag}: unknown value(s) {bad}; choose from {sorted(allowed)}")
    return items


def load_checkpoint(path, task=None, extra_mask=()):
    """lib.checkpoint.load_policy plus the checks this stage needs: the checkpoint's task is
    a world 01_collect knows (and the one asked for); load_policy has already
    checked the schema and that its feature layout is the one 02_preprocess computes now.
    extra_mask extends the checkpoint's zero-mask."""
    if not os.path.exists(path):
        raise RolloutError(f"--ckpt {path}: file not found")
    try:
        policy, normalizer, ckpt = load_policy(path, device="cpu", use_ema=True)
    except CheckpointError as e:  # missing, corrupt, schema, layout: already one line
        raise RolloutError(str(e))
    except Exception as e:
        raise RolloutError(f"--ckpt {path}: cannot load checkpoint ({brief(e, 160)})")
    check_compatible(ckpt, path, task)
    mask = tuple(sorted(set(ckpt.get("mask") or ()) | set(extra_mask)))
    set_mask(policy, mask)
    policy.eval()
    return policy, normalizer, ckpt, mask


def check_compatible(ckpt, path, task=None):
    ck_task = ckpt.get("task")
    if ck_task not in C.TASKS:
        raise RolloutError(f"{path}: checkpoint task '{ck_task}' is not a task of the world "
                           f"(01_collect.TASKS: {sorted(C.TASKS)})")
    if task is not None and task != ck_task:
        raise RolloutError(f"{path}: checkpoint was trained on task '{ck_task}', not '{task}'")


def _jsonable(x):
    return json.loads(json.dumps(x, default=json_default)) if x is not None else None


def set_mask(policy, mask):
    """Zero-mask these modalities at evaluation time (the Policy applies the mask to its
    normalised inputs, as in training)."""
    if hasattr(policy, "set_mask"):
        policy.set_mask(mask)
    else:
        policy.mask = tuple(mask)


# ---------------------------------------------------------------------------------------
# The policy side of the loop: observation window, frame cache, one decision
# ---------------------------------------------------------------------------------------
class FrameCache:
    """Patch tokens of each distinct frame, encoded once. Keyed by the frame's bytes, so
    it needs no knowledge of how ObsWindow pads the window: the T_w-1 older frames of a
    window were all seen at earlier steps, and padding repeats a frame already cached."""

    def __init__(self, policy, capacity):
        self.policy = policy
        self.capacity = capacity
        self.tokens = collections.OrderedDict()
        self.n_encoded = 0

    @staticmethod
    def key(frame):
        return hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=16).digest()

    def lacking(self, frames):
        """[(key, frame)] of the distinct frames not cached yet, in first-seen order."""
        out = {}
        for f in frames:
            k = self.key(f)
            if k not in self.tokens and k not in out:
                out[k] = f
        return list(out.items())

    def put(self, key, tokens):
        """Store one frame's tokens (N_patch, d_model), encoded by the caller."""
        self.tokens[key] = tokens
        self.n_encoded += 1

    def get(self, frames):
        """(T_w,H,W,3) uint8 -> (T_w, N_patch, d_model), encoding only unseen frames."""
        keys = [self.key(f) for f in frames]
        missing = [i for i, k in enumerate(keys) if k not in self.tokens]
        uniq = list(dict.fromkeys(keys[i] for i in missing))
        if uniq:
            first = {k: i for i, k in reversed(list(enumerate(keys)))}
            batch = np.stack([frames[first[k]] for k in uniq])
            with torch.no_grad():
                z = self.policy.encode_frames(sota.frames_to_tensor(batch))
            self.n_encoded += len(uniq)
            for k, zk in zip(uniq, z):
                self.tokens[k] = zk
        for k in keys:
            self.tokens.move_to_end(k)
        while len(self.tokens) > self.capacity:
            self.tokens.popitem(last=False)
        return torch.stack([self.tokens[k] for k in keys])


class PolicyRunner:
    """obs dicts in, unnormalised action chunks (T_h, 10) out.

    encode_on_push (with the cache): encode each newest frame as it is pushed (batch 1,
    the one-at-a-time path: the cost is spread over the control steps). False: leave it
    to the decision, where encode_new_frames encodes the new frames of several runners in
    one batch (rollout_batch)."""

    def __init__(self, policy, normalizer, n_infer, use_cache=True, encode_on_push=True):
        self.policy = policy
        self.normalizer = normalizer
        self.n_infer = int(n_infer)
        self.cfg = policy.cfg
        self.T_w = int(self.cfg.T_w)
        self.image_size = int(self.cfg.image_size)
        # ObsWindow centre-crops / resizes to the model's input size (02_preprocess)
        self.window = pre.ObsWindow(self.T_w, image_size=self.image_size,
                                    extra=tuple(self.cfg.extra))
        self.use_cache = use_cache
        self.encode_on_push = bool(encode_on_push)
        self.cache = FrameCache(policy, capacity=2 * self.T_w + 2)

    def push(self, obs):
        self.window.push(obs)
        if self.use_cache and self.encode_on_push:  # the newest frame now, once
            self.cache.get(self.window.frames()[-1:])

    def image_tokens(self):
        """Z_img (1, T_w, N_patch, d_model)."""
        frames = self.window.frames()
        if self.use_cache:
            return self.cache.get(frames)[None]
        with torch.no_grad():
            return self.policy.encode_frames(sota.frames_to_tensor(frames))[None]

    def decide(self, noise):
        """One control decision: (T_h, d_action) unnormalised actions, plus the fuse aux."""
        acts, aux = decide_batch([self], [noise])
        return acts[0], aux

    def _norm(self, name, x):
        x = self.normalizer.normalize(name, np.asarray(x, np.float64))
        return torch.as_tensor(np.asarray(x), dtype=torch.float32)[None]


# Frames per encoder call in encode_new_frames (16 envs x n_action = 4 new frames are 64
# per decision round): measured on the 2-core EPYC at 80 px, one thread, the ResNet
# costs 4.0 ms a frame at batch 1, 2.2 ms at 8-32 and 2.4 ms at 64.
ENCODE_BATCH_MAX = 32


def encode_new_frames(runners):
    """Encode the frames that the runners' windows hold and their caches lack, all runners
    together, in batches of at most ENCODE_BATCH_MAX; each frame's tokens go to its own
    runner's cache. With encode_on_push these are none (push encoded them)."""
    todo = [(r, k, f) for r in runners if r.use_cache for k, f in r.cache.lacking(r.window.frames())]
    if not todo:
        return
    policy = runners[0].policy
    with torch.no_grad():
        for i in range(0, len(todo), ENCODE_BATCH_MAX):
            part = todo[i:i + ENCODE_BATCH_MAX]
            z = policy.encode_frames(sota.frames_to_tensor(np.stack([f for _, _, f in part])))
            for (r, k, _), zk in zip(part, z):
                r.cache.put(k, zk)


def decide_batch(runners, noises):
    """One policy call for B episodes (B = len(runners)): the frames their caches lack are
    encoded in one batch, their windows stacked on the batch axis, fused, and each
    sampled by N_infer DDIM steps from its own initial noise (1, T_h, d_action), so an
    episode's actions do not depend on its batch mates (up to float32 rounding: a
    batched matmul or convolution may sum in another order than at batch 1).
    -> ([(T_h, 10) unnormalised actions per runner], aux of the batch)."""
    lead = runners[0]
    with torch.no_grad():
        encode_new_frames([r for r in runners if not r.encode_on_push])
        Z_img = torch.cat([r.image_tokens() for r in runners])      # (B, T_w, N_patch, d)
        o_force = torch.cat([r._norm("force", r.window.force()) for r in runners])
        o_pose = torch.cat([r._norm("pose", r.window.pose()) for r in runners])
        Z_fused, aux = lead.policy.fuse(Z_img, o_force, o_pose)
        a = lead.policy.sample(Z_fused, lead.n_infer, noise=torch.cat(list(noises)))
    a = a.cpu().numpy().astype(np.float64)
    acts = [np.asarray(r.normalizer.unnormalize("action", a[i]), np.float64)
            for i, r in enumerate(runners)]
    return acts, aux


def decision_noise(cfg, seed, decision, attempt=0):
    """Initial DDIM noise (1, T_h, d_action), seeded by (episode seed, attempt, decision
    index): the same seed gives the same rollout whatever ran before in the process."""
    s = np.random.SeedSequence([int(seed), int(attempt), int(decision)]).generate_state(2)
    g = torch.Generator().manual_seed(int(s[0]) << 32 | int(s[1]))
    return torch.randn((1, int(cfg.T_h), int(cfg.d_action)), generator=g)


def _task_lead_m(task, name, default):
    lead = getattr(C.task_class(task), name, None)
    return default if lead is None else float(lead)


def task_max_xy_lead_m(task):
    """The lateral-lead clamp in contact for `task`: its Task.max_xy_lead_m, else 0 (off)."""
    return _task_lead_m(task, "max_xy_lead_m", 0.0)


def task_max_z_lead_m(task):
    """The z-lead clamp for `task`: its Task.max_z_lead_m where it sets one (a task that
    must press harder than the peg, e.g. erase), else MAX_Z_LEAD_M."""
    return _task_lead_m(task, "max_z_lead_m", MAX_Z_LEAD_M)


# ---------------------------------------------------------------------------------------
# Clamp: workspace box, max translation and rotation per step
# ---------------------------------------------------------------------------------------
class Clamp:
    """Limits on each commanded target, relative to the previous commanded target:
    |dp| <= max_step_m, rotation angle <= max_step_rad, p inside the workspace box,
    gripper inside its range. Positions in the world frame (m), quaternions (x,y,z,w)."""

    def __init__(self, box_lo, box_hi, max_step_m=MAX_STEP_TRANSLATION_M,
                 max_step_rad=MAX_STEP_ROTATION_RAD, gripper_lo=0.0, gripper_hi=0.08,
                 max_z_lead_m=MAX_Z_LEAD_M, max_xy_lead_m=0.0):
        self.max_z_lead_m = float(max_z_lead_m)
        self.max_xy_lead_m = float(max_xy_lead_m)
        self.box_lo = np.asarray(box_lo, float)
        self.box_hi = np.asarray(box_hi, float)
        self.max_step_m = float(max_step_m)
        self.max_step_rad = float(max_step_rad)
        self.gripper_lo, self.gripper_hi = float(gripper_lo), float(gripper_hi)
        self.n_clamped = 0  # how many targets were changed (logged per episode)

    @classmethod
    def from_env(cls, env, max_z_lead_m=None, max_xy_lead_m=None):
        """The task's workspace box (01_collect Env.workspace) and the default step limits;
        max_z_lead_m / max_xy_lead_m None: the task's (task_max_z_lead_m, task_max_xy_lead_m)."""
        lo, hi = env.workspace
        if max_z_lead_m is None:
            max_z_lead_m = task_max_z_lead_m(env.task_name)
        if max_xy_lead_m is None:
            max_xy_lead_m = task_max_xy_lead_m(env.task_name)
        return cls(lo, hi, gripper_lo=GRIPPER_RANGE_M[0], gripper_hi=GRIPPER_RANGE_M[1],
                   max_z_lead_m=max_z_lead_m, max_xy_lead_m=max_xy_lead_m)

    def __call__(self, pos, quat, gripper, prev_pos, prev_quat, prev_gripper=None,
                 tcp_pos=None, wrench=None):
        """-> (pos (3,), quat (4,), gripper float) within the limits. A non-finite part
        of the request holds the previous target's. tcp_pos (the measured TCP, world):
        with it, the target's z is kept at most max_z_lead_m below it (MAX_Z_LEAD_M), and
        with the measured wrench too, in contact, its xy within max_xy_lead_m of it."""
        pos = np.asarray(pos, float)
        prev_pos = np.asarray(prev_pos, float)
        if not np.all(np.isfinite(pos)):
            pos = prev_pos.copy()
        d = pos - prev_pos
        n = float(np.linalg.norm(d))
        if n > self.max_step_m:
            d *= self.max_step_m / n
        # The box projection cannot lengthen the step when prev_pos is inside the box
        # (projection onto a convex set is non-expansive).
        new_pos = np.clip(prev_pos + d, self.box_lo, self.box_hi)
        if tcp_pos is not None and self.max_z_lead_m > 0:
            new_pos[2] = max(new_pos[2], float(tcp_pos[2]) - self.max_z_lead_m)
        if (tcp_pos is not None and wrench is not None and self.max_xy_lead_m > 0
                and np.linalg.norm(np.asarray(wrench, float)[:3]) > CONTACT_FORCE_N):
            lead = new_pos[:2] - np.asarray(tcp_pos, float)[:2]
            n_lead = float(np.linalg.norm(lead))
            if n_lead > self.max_xy_lead_m:
                new_pos[:2] = np.asarray(tcp_pos, float)[:2] + lead * (self.max_xy_lead_m / n_lead)

        quat = np.asarray(quat, float)
        prev_quat = np.asarray(prev_quat, float) / np.linalg.norm(prev_quat)
        if not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-9:
            quat = prev_quat.copy()
        quat = quat / np.linalg.norm(quat)
        q_rel = quat_multiply(quat, quat_conjugate(prev_quat))  # world-frame (left) increment
        if q_rel[3] < 0:
            q_rel = -q_rel
        angle = 2.0 * math.atan2(float(np.linalg.norm(q_rel[:3])), float(q_rel[3]))
        if angle > self.max_step_rad:
            axis = q_rel[:3] / np.linalg.norm(q_rel[:3])
            h = 0.5 * self.max_step_rad
            q_rel = np.concatenate([axis * math.sin(h), [math.cos(h)]])
            quat = quat_multiply(q_rel, prev_quat)  # same axis, angle cut to the limit
        new_quat = quat / np.linalg.norm(quat)

        g = float(gripper)
        if not np.isfinite(g):
            g = self.gripper_lo if prev_gripper is None else float(prev_gripper)
        new_g = min(max(g, self.gripper_lo), self.gripper_hi)
        if (not np.allclose(new_pos, pos)) or angle > self.max_step_rad or new_g != g:
            self.n_clamped += 1
        return new_pos, new_quat, new_g


# ---------------------------------------------------------------------------------------
# One episode
# ---------------------------------------------------------------------------------------
class Episode:
    """One closed-loop episode in the 01_collect world: its env, observation window and
    frame cache (PolicyRunner), clamp and counters. The per-step logic lives here once,
    for both drivers: rollout_episode (one episode, one decision at a time) and
    rollout_batch (K episodes in lockstep, one batched policy call per decision round).
    The arguments are rollout_episode's; encode_on_push as in PolicyRunner."""

    def __init__(self, policy, normalizer, ckpt, seed, n_infer, n_action, timeout_s,
                 perturb=(), record=False, *, task=None, use_cache=True,
                 force_limit_n=None, attempt=0, clamp=None, env=None,
                 video_size=(320, 240), max_z_lead_m=None, max_xy_lead_m=None,
                 encode_on_push=True):
        task = task or ckpt["task"]
        self.n_action = int(n_action)
        T_h = int(policy.cfg.T_h)
        if not 1 <= self.n_action <= T_h:
            raise RolloutError(f"--n-action {self.n_action}: must be in 1..T_h={T_h}")
        kw = {"timeout_s": float(timeout_s)}
        if force_limit_n is not None:
            kw["force_limit_n"] = float(force_limit_n)
        self.own_env = env is None
        if self.own_env:
            env = C.make_env(task=task, seed=int(seed), image_size=int(ckpt.get("image_size") or
                             policy.cfg.image_size), perturb=tuple(perturb), **kw)
        self.env = env
        self.clamp = clamp or Clamp.from_env(env, max_z_lead_m, max_xy_lead_m)
        self.runner = PolicyRunner(policy, normalizer, n_infer, use_cache, encode_on_push)
        self.cfg, self.seed, self.attempt = policy.cfg, int(seed), int(attempt)
        self.record, self.video_size, self.frames = record, video_size, []
        self.steps = self.decisions = 0
        self.think_s = 0.0      # s spent deciding (rollout_batch: this episode's share)
        self.max_lead_deepen_m = MAX_LEAD_DEEPEN_M
        self.lead_m = None      # the last commanded target z minus the TCP z (lead_z policies)
        self.obs = self.start_offset = None

    @property
    def running(self):
        return self.env.status == "running"

    def start(self):
        """Reset the scene of the seed and take the first observation."""
        obs = self.env.reset()
        self.start_offset = self.env.task.target_offset_m()
        self._observe(obs)
        if not self.runner.window.ready:
            # Step 0 has no pose increment yet and no training pair ends there
            # (02_preprocess.episode_windows): hold the initial target for one step.
            self._step(*self.env.commanded())

    def noise(self):
        """The initial DDIM noise of the next decision (decision_noise)."""
        return decision_noise(self.cfg, self.seed, self.decisions, self.attempt)

    def act(self, act, think_s):
        """Execute the first n_action targets of a decided chunk act (T_h, d_action), fewer
        if the episode ends; think_s: the time the decision took (s). With the 'lead_z'
        action column (02_preprocess --extra lead_z) a target's z is the measured TCP z
        plus its predicted lead, not the chained increment."""
        self.think_s += think_s
        self.decisions += 1
        env = self.env
        n_inc = len(pre.ACTION_NAMES)             # the increments; the action extras follow
        lead_col = (n_inc + pre.extras_of(self.cfg.extra, "action").index(pre.LEAD_Z)
                    if pre.LEAD_Z in self.cfg.extra else None)
        for j in range(self.n_action):
            tcp_z = float(self.obs["tcp_pos"][2])
            # Chain from the target actually in force, so a clamped step is not
            # compounded by the next increment.
            prev_pos, prev_quat, prev_grip = env.commanded()
            pos, quat, grip = pre.integrate_actions(act[j:j + 1, :n_inc], np.asarray(prev_pos),
                                                       np.asarray(prev_quat))
            if lead_col is not None:   # z against the TCP measured now: the lead sets the force
                lead = float(act[j, lead_col])
                if self.lead_m is not None and self.max_lead_deepen_m > 0:
                    lead = max(lead, self.lead_m - self.max_lead_deepen_m)
                pos[0, 2] = tcp_z + lead
            pos, quat, grip = self.clamp(pos[0], quat[0], float(np.ravel(grip)[0]),
                                         prev_pos, prev_quat, prev_grip, self.obs["tcp_pos"],
                                         self.obs["wrench"])
            self.lead_m = float(pos[2]) - tcp_z     # the lead commanded, after the clamp
            self._step(pos, quat, grip)
            if not self.running:
                break

    def _step(self, pos, quat, grip):
        self.steps += 1
        self._observe(self.env.step(pos, quat, grip))

    def _observe(self, obs):
        self.obs = obs
        self.runner.push(obs)
        if self.record:
            self.frames.append((obs["rgb"].copy(), self.env.render_third_person(*self.video_size)))

    def result(self):
        """The episode's record (rollout_episode's fields, without frames)."""
        env, obs = self.env, self.obs
        out = {
            "seed": self.seed, "success": env.status == "success", "reason": env.status,
            "time_s": round(float(env.t), 4), "max_force_n": round(float(env.max_force_n), 4),
            "steps": self.steps, "decisions": self.decisions,
            "decision_ms": round(1000.0 * self.think_s / max(self.decisions, 1), 2),
            "clamped": self.clamp.n_clamped, "attempt": self.attempt,
            "final_tcp_pos": [round(float(v), 6) for v in obs["tcp_pos"]],
        }
        final_offset = env.task.target_offset_m()
        if final_offset is not None:          # analysis only: the policy never sees it
            out["start_offset_mm"] = round(1000 * float(np.linalg.norm(self.start_offset)), 3)
            out["final_offset_mm"] = round(1000 * float(np.linalg.norm(final_offset)), 3)
        # task-specific figures (erase: the fraction of marks erased); none for the peg
        out.update({k: round(v, 4) if isinstance(v, float) else v
                    for k, v in env.task.episode_metrics().items()})
        return out

    def close(self):
        if self.own_env:
            self.env.close()


def rollout_episode(policy, normalizer, ckpt, seed, n_infer, n_action, timeout_s,
                    perturb=(), record=False, *, task=None, use_cache=True,
                    force_limit_n=None, attempt=0, clamp=None, env=None,
                    video_size=(320, 240), max_z_lead_m=None, max_xy_lead_m=None):
    """Run the policy in closed loop from the initial scene of `seed` until success, the
    force abort or the timeout. Returns dict(seed, success, reason, time_s, max_force_n,
    steps, decisions, decision_ms, clamped, final_tcp_pos[, frames]). With record=True,
    frames is a list of (wrist rgb, third-person rgb) per control step.
    env: an already made 01_collect Env (e.g. 05_explain's recording wrapper); its own
    timeout and force limit then apply, and the caller closes it.
    The reference path (batch 1): rollout_batch runs several episodes at once."""
    ep = Episode(policy, normalizer, ckpt, seed, n_infer, n_action, timeout_s, perturb,
                 record, task=task, use_cache=use_cache, force_limit_n=force_limit_n,
                 attempt=attempt, clamp=clamp, env=env, video_size=video_size,
                 max_z_lead_m=max_z_lead_m, max_xy_lead_m=max_xy_lead_m)
    try:
        ep.start()
        while ep.running:
            t0 = time.perf_counter()
            act, _ = ep.runner.decide(ep.noise())
            ep.act(act, time.perf_counter() - t0)
        out = ep.result()
    finally:
        ep.close()
    if record:
        out["frames"] = ep.frames
    return out


def rollout_batch(policy, normalizer, ckpt, seeds, n_infer, n_action, timeout_s,
                  perturb=(), *, envs=None, task=None, use_cache=True, force_limit_n=None,
                  max_z_lead_m=None, max_xy_lead_m=None):
    """rollout_episode for many seeds, `envs` (K) episodes at a time, in lockstep: a
    generator of the records (rollout_episode's fields) in the order the episodes end.

    Each decision round makes ONE policy call for every running episode (decide_batch:
    the frames new since the last round encoded in one batch, then fuse and N_infer DDIM
    steps at batch B <= K), then each episode executes its n_action targets. At batch 1 a
    decision is mostly per-call overhead; at 16 it costs about a fifth as much per
    episode (2-core EPYC, quick preset: 93 ms at B = 1, 15 ms an episode at B = 16).
    The K slots are filled in seed order; a slot whose episode ends takes the next seed at
    once, and its first decision joins the next round, so the batch stays full until the
    seeds run out. Rounds, not simulated time, are in lockstep: episodes that started at
    different steps decide together, which changes nothing for either (the worlds do not
    interact). Each decision keeps its own decision_noise(seed, decision), so an episode
    does what rollout_episode does with the same seed, up to float32 rounding of the
    batched calls (tests/test_rollout.py measures how close). decision_ms is the round's
    time (encoding, fusion, DDIM) divided among its B episodes."""
    k = DEFAULT_ENVS_PER_WORKER if envs is None else int(envs)
    if k < 1:
        raise RolloutError(f"--envs-per-worker {k}: must be >= 1")
    pending = collections.deque(int(s) for s in seeds)
    slots = [None] * k
    kw = dict(task=task, use_cache=use_cache, force_limit_n=force_limit_n,
              max_z_lead_m=max_z_lead_m, max_xy_lead_m=max_xy_lead_m, encode_on_push=False)

    def finish(i):
        ep, slots[i] = slots[i], None
        try:
            return ep.result()
        finally:
            ep.close()

    try:
        while True:
            for i in range(k):
                while slots[i] is None and pending:
                    slots[i] = Episode(policy, normalizer, ckpt, pending.popleft(), n_infer,
                                       n_action, timeout_s, perturb, **kw)
                    slots[i].start()
                    if not slots[i].running:   # ended in its first (held) step
                        yield finish(i)
            live = [ep for ep in slots if ep is not None]
            if not live:
                return
            t0 = time.perf_counter()
            acts, _ = decide_batch([ep.runner for ep in live], [ep.noise() for ep in live])
            share = (time.perf_counter() - t0) / len(live)
            for ep, act in zip(live, acts):
                ep.act(act, share)
            for i in range(k):
                if slots[i] is not None and not slots[i].running:
                    yield finish(i)
    finally:
        for ep in slots:
            if ep is not None:
                ep.close()


def rollout_with_cutoff(policy, normalizer, ckpt, seed, n_infer, n_action, cutoff_s,
                        budget_s=CUTOFF_BUDGET_S, reset_s=RESET_OVERHEAD_S, perturb=(),
                        **kw):
    """The cutoff-and-reset wrapper live (Sec. VII-C): restart the episode (same scene,
    new policy noise) whenever it has not succeeded by cutoff_s, paying reset_s per
    restart, until success or the total budget is spent."""
    elapsed, attempts, steps, max_f = 0.0, 0, 0, 0.0
    reasons = []
    while True:
        limit = min(float(cutoff_s), budget_s - elapsed)
        r = rollout_episode(policy, normalizer, ckpt, seed, n_infer, n_action, limit,
                            perturb, attempt=attempts, **kw)
        attempts += 1
        steps += r["steps"]
        max_f = max(max_f, r["max_force_n"])
        reasons.append(r["reason"])
        if r["success"]:
            elapsed += r["time_s"]
            reason = "success"
            break
        elapsed += r["time_s"] + reset_s
        if elapsed >= budget_s - 1e-9:
            reason = "timeout"
            break
    return {"seed": int(seed), "success": reason == "success", "reason": reason,
            "time_s": round(min(elapsed, budget_s), 4), "max_force_n": round(max_f, 4),
            "steps": steps, "attempts": attempts, "attempt_reasons": reasons}


# ---------------------------------------------------------------------------------------
# Evaluation over seeds, with workers and resume
# ---------------------------------------------------------------------------------------
_W = {}  # per-worker state: the loaded policy and the settings


def _exit_with_parent(parent_pid, poll_s=1.0):
    """A worker's watchdog thread: end the process once its parent is gone. A killed
    evaluation (SIGTERM, SIGKILL) runs no clean-up, and its spawned workers would go on
    simulating for nobody, on the cores the next job needs."""
    while os.getppid() == parent_pid:
        time.sleep(poll_s)
    os._exit(1)


def _worker_init(settings):
    import threading
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    torch.set_num_threads(1)
    policy, normalizer, ckpt, _ = load_checkpoint(settings["ckpt"], settings["task"],
                                                  settings["extra_mask"])
    # A worker loads the checkpoint again: a run still training into the same path may
    # have replaced it since run() recorded its weights. Reported by the first episode
    # (_check_weights), not here: a Pool restarts a failing initializer forever.
    changed = (settings.get("ckpt_weights") and
               weights_digest(ckpt) != settings["ckpt_weights"])
    _W.update(settings=settings, policy=policy, normalizer=normalizer, ckpt=ckpt,
              weights_changed=bool(changed))


def _check_weights():
    if _W.get("weights_changed"):
        raise RolloutError(f"--ckpt {_W['settings']['ckpt']}: replaced while the evaluation "
                           f"started (a worker read other weights); rerun once nothing writes it")


def _episode_kw(s):
    """The settings every episode of an evaluation takes (rollout_episode / rollout_batch)."""
    return dict(task=s["task"], use_cache=s["use_cache"], force_limit_n=s["force_limit_n"],
                max_z_lead_m=s["max_z_lead_m"], max_xy_lead_m=s["max_xy_lead_m"])


def _worker_run(seed):
    _check_weights()
    s = _W["settings"]
    record = seed in s["video_seeds"]
    kw = _episode_kw(s)
    if s["cutoff_s"] is not None:
        # the episode's timeout is the wrapper's total budget (100 s in the paper)
        r = rollout_with_cutoff(_W["policy"], _W["normalizer"], _W["ckpt"], seed,
                                s["n_infer"], s["n_action"], s["cutoff_s"],
                                budget_s=s["timeout_s"], perturb=s["perturb"], **kw)
    else:
        r = rollout_episode(_W["policy"], _W["normalizer"], _W["ckpt"], seed, s["n_infer"],
                            s["n_action"], s["timeout_s"], s["perturb"], record=record, **kw)
        if record:
            os.makedirs(os.path.join(s["out"], "videos"), exist_ok=True)
            from lib.video import VideoError, write_rollout_video
            try:
                write_rollout_video(r.pop("frames"),
                                    os.path.join(s["out"], "videos", f"seed_{seed:05d}.webm"))
            except VideoError as e:
                raise RolloutError(str(e))
    return r


def _same_setting(key, a, b):
    """Does a result folder's stored setting equal this run's? The checkpoint is compared
    as a file, so that the same one reached through another checkout or a linked runs/
    folder resumes the evaluation."""
    if key == "ckpt" and isinstance(a, str) and isinstance(b, str):
        return os.path.realpath(a) == os.path.realpath(b)
    return _jsonable(a) == _jsonable(b)


def evaluate(settings, seeds, workers=1, progress=True, envs_per_worker=1):
    """Run the seeds not yet in OUT/results.jsonl, appending each as it finishes.
    Returns all records (old and new) in seed order.
    envs_per_worker K = 1: one episode at a time per worker (rollout_episode), the seeds
    handed out as workers free up. K > 1 (single attempts; the cutoff wrapper always runs
    one at a time): worker w of W takes the seeds w, w + W, w + 2W, ... of the list to
    run, K at a time (rollout_batch), so the same command forms the same batches."""
    out = settings["out"]
    os.makedirs(out, exist_ok=True)
    res_path = os.path.join(out, "results.jsonl")
    cfg_path = os.path.join(out, "eval_config.json")
    fixed = {k: settings[k] for k in ("ckpt", "task", "n_infer", "n_action", "timeout_s",
                                      "force_limit_n", "perturb", "mask", "use_cache",
                                      "cutoff_s", "ckpt_step", "fusion", "max_z_lead_m")}
    if settings.get("max_xy_lead_m"):     # only when on: older result folders stay resumable
        fixed["max_xy_lead_m"] = settings["max_xy_lead_m"]
    if settings.get("ckpt_weights"):      # the weights: another checkpoint under one path
        fixed["ckpt_weights"] = settings["ckpt_weights"]
    if os.path.exists(cfg_path):
        old = json.load(open(cfg_path))
        # a folder written before the weights were recorded is resumed (and records them)
        diff = sorted(k for k in fixed if not (k == "ckpt_weights" and k not in old)
                      and not _same_setting(k, old.get(k), fixed[k]))
        if diff == ["ckpt_weights"]:
            raise RolloutError(f"{out}: holds results of other weights saved under --ckpt "
                               f"{settings['ckpt']} (ckpt_weights differ: the checkpoint was "
                               f"replaced); use another --out or delete it")
        if diff:
            raise RolloutError(f"{out}: holds results for other settings (differs in {diff}); "
                               f"use another --out or delete it")
    envs = int(envs_per_worker) if settings["cutoff_s"] is None else 1
    # envs_per_worker is recorded, not matched on resume: it changes the batches, and
    # with them only the float32 rounding of the decisions (rollout_batch).
    atomic_write_json(cfg_path, {**fixed, "envs_per_worker": envs}, sort_keys=True)
    done = {r["seed"] for r in read_results(res_path)}
    todo = [s for s in seeds if s not in done]
    bar = _tqdm(len(todo), progress)
    if todo and envs > 1:
        for r in _evaluate_batched(settings, todo, workers, envs):
            append_result(res_path, r)
            bar.update(1)
            bar.set_postfix_str(f"seed {r['seed']} {r['reason']} {r['time_s']:.1f}s")
    elif todo:
        if workers <= 1:
            _worker_init(settings)
            it = map(_worker_run, todo)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(min(workers, len(todo)), _worker_init,
                                                (settings,))
            it = pool.imap_unordered(_worker_run, todo)
        try:
            for r in it:
                append_result(res_path, r)
                bar.update(1)
                bar.set_postfix_str(f"seed {r['seed']} {r['reason']} {r['time_s']:.1f}s")
        finally:
            if pool is not None:
                pool.terminate()
                pool.join()
    bar.close()
    wanted = set(seeds)
    return sorted((r for r in read_results(res_path) if r["seed"] in wanted),
                  key=lambda r: r["seed"])


def _evaluate_batched(settings, todo, workers, envs):
    """The records of the seeds `todo`, as they finish: in this process (workers 1) or in
    W spawned workers, worker w running todo[w::W] K = envs at a time (_batch_worker)."""
    n = min(workers, len(todo))
    if n <= 1:
        _worker_init(settings)
        yield from _worker_run_batch(todo, envs)
        return
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_batch_worker, args=(settings, todo[w::n], envs, q),
                         daemon=True) for w in range(n)]
    for p in procs:
        p.start()
    try:
        running = n
        while running:
            try:
                kind, payload = q.get(timeout=2.0)
            except queue.Empty:
                dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise RolloutError(f"an evaluation worker died (exit code {dead[0]}) "
                                       f"without a message; rerun to resume")
                continue
            if kind == "record":
                yield payload
            elif kind == "done":
                running -= 1
            else:
                raise payload
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()


def _batch_worker(settings, seeds, envs, q):
    """A spawned worker of _evaluate_batched: ("record", r) per finished episode, then
    ("done", None); or ("error", exception), re-raised in the main process."""
    try:
        _worker_init(settings)
        for r in _worker_run_batch(seeds, envs):
            q.put(("record", r))
        q.put(("done", None))
    except BaseException as e:      # also KeyboardInterrupt: the main process decides
        try:
            pickle.dumps(e)
        except Exception:
            e = RolloutError(f"evaluation worker: {type(e).__name__}: {e}")
        q.put(("error", e))


def _worker_run_batch(seeds, envs):
    """One worker's seeds: those with a video one at a time (_worker_run: the recording
    path), the others K = envs at a time (rollout_batch)."""
    _check_weights()
    s = _W["settings"]
    video = [x for x in seeds if x in s["video_seeds"]]
    for seed in video:
        yield _worker_run(seed)
    yield from rollout_batch(_W["policy"], _W["normalizer"], _W["ckpt"],
                             [x for x in seeds if x not in video], s["n_infer"],
                             s["n_action"], s["timeout_s"], s["perturb"], envs=envs,
                             **_episode_kw(s))


def _tqdm(total, enabled):
    from tqdm import tqdm
    return tqdm(total=total, disable=not enabled, desc="episodes", unit="ep")


# ---------------------------------------------------------------------------------------
# results.jsonl: append as episodes finish, resume after a crash
# ---------------------------------------------------------------------------------------
def read_results(path):
    """Records in results.jsonl. A line cut short by a crash (the last one) is dropped
    and the file is rewritten without it, so appending can continue."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        text = f.read()
    records, good = [], []
    lines = text.split("\n")
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i >= len(lines) - 2:  # the last line: a torn write
                break
            raise RolloutError(f"{path}: line {i + 1} is not JSON")
        for key in ("seed", "success", "reason", "time_s", "max_force_n", "steps"):
            if key not in rec:
                raise RolloutError(f"{path}: line {i + 1} lacks field '{key}'")
        records.append(rec)
        good.append(line)
    clean = "".join(g + "\n" for g in good)
    if clean != text:
        atomic_write(path, clean)
    return records


def append_result(path, rec):
    """One line per finished episode, flushed to disk at once."""
    with open(path, "a") as f:
        f.write(json.dumps(rec, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


# ---------------------------------------------------------------------------------------
# Statistics: Wilson interval, summary
# ---------------------------------------------------------------------------------------
def wilson_interval(k, n, z=WILSON_Z):
    """Wilson score interval for k successes in n trials: the p with
    |k/n - p| <= z sqrt(p (1 - p) / n), in closed form. Returns (low, high)."""
    if n <= 0:
        return 0.0, 1.0
    p_hat = k / n
    denom = 1.0 + z * z / n
    centre = (p_hat + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p_hat * (1 - p_hat) / n + z * z / (4 * n * n))
    # At k = 0 (k = n) the bound is exactly 0 (1); floating point leaves ~1e-18 there.
    lo = 0.0 if k <= 0 else max(0.0, centre - half)
    hi = 1.0 if k >= n else min(1.0, centre + half)
    return lo, hi


def _median_of(records, key):
    vals = [r[key] for r in records if r.get(key) is not None]
    return float(np.median(vals)) if vals else None


def summarize(records, extra=None):
    """summary.json content from per-episode records (single attempts or wrapped)."""
    n = len(records)
    k = sum(1 for r in records if r["success"])
    lo, hi = wilson_interval(k, n)
    times = [r["time_s"] for r in records if r["success"]]
    reasons = {name: 0 for name in REASONS}
    for r in records:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    forces = [r["max_force_n"] for r in records]
    s = {
        "n": n, "successes": k, "success_rate": k / n if n else 0.0,
        "ci_low": lo, "ci_high": hi, "ci": "Wilson 95%",
        "success_time_mean_s": float(np.mean(times)) if times else None,
        "success_time_median_s": float(np.median(times)) if times else None,
        "success_time_p99_s": float(np.percentile(times, 99)) if times else None,
        "reasons": reasons,
        "failures": {name: c for name, c in reasons.items() if name != "success"},
        "max_force_n_median": float(np.median(forces)) if forces else None,
        "start_offset_mm_median": _median_of(records, "start_offset_mm"),
        "final_offset_mm_median": _median_of(records, "final_offset_mm"),
        "seeds": sorted(r["seed"] for r in records),
    }
    if any("marks_erased" in r for r in records):      # the erase task
        s["marks_erased_mean"] = float(np.mean([r.get("marks_erased", 0.0) for r in records]))
    if extra:
        s.update(extra)
    return s


# ---------------------------------------------------------------------------------------
# Cutoff-and-reset (Sec. VII-C)
# ---------------------------------------------------------------------------------------
def simulate_cutoff(success, time_s, cutoff_s, n_sim=CUTOFF_N_SIM, budget_s=CUTOFF_BUDGET_S,
                    reset_s=RESET_OVERHEAD_S, seed=0):
    """Bootstrap the wrapper: each simulated episode draws single-attempt outcomes with
    replacement. An attempt counts as a success if it succeeded within cutoff_s;
    otherwise it costs min(its time, cutoff_s) (a force abort ends it early) plus the
    reset, and the next attempt starts. An episode fails once the budget is spent.
    Returns the total time-to-success per simulated episode (s), NaN for failures."""
    success = np.asarray(success, bool)
    time_s = np.asarray(time_s, float)
    rng = np.random.default_rng(seed)
    elapsed = np.zeros(n_sim)
    total = np.full(n_sim, np.nan)
    active = np.ones(n_sim, bool)
    while active.any():
        idx = np.flatnonzero(active)
        draw = rng.integers(0, success.size, idx.size)
        ok = success[draw] & (time_s[draw] <= cutoff_s)
        cost = np.where(ok, time_s[draw], np.minimum(time_s[draw], cutoff_s))
        finish = elapsed[idx] + cost
        win = ok & (finish <= budget_s)
        total[idx[win]] = finish[win]
        elapsed[idx] = finish + reset_s
        # done: succeeded, or out of budget (a success after the budget is a failure)
        done = win | (finish >= budget_s) | (elapsed[idx] >= budget_s)
        active[idx[done]] = False
    return total


def select_cutoff(success, time_s, candidates=None, n_sim=CUTOFF_N_SIM,
                  budget_s=CUTOFF_BUDGET_S, reset_s=RESET_OVERHEAD_S,
                  min_success=CUTOFF_MIN_SUCCESS, q=CUTOFF_PERCENTILE, seed=0):
    """Pick the cutoff t minimising the q-th percentile of success-only total time,
    subject to a success rate >= min_success (ties: the smaller t). Every candidate uses
    the same random draws (common random numbers), so the curve is smooth."""
    success = np.asarray(success, bool)
    time_s = np.asarray(time_s, float)
    if success.size == 0:
        raise RolloutError("cutoff: no single-attempt outcomes to bootstrap")
    if candidates is None:
        grid = np.arange(CUTOFF_GRID_S, budget_s + 1e-9, CUTOFF_GRID_S)
        candidates = np.union1d(grid, np.round(time_s[success], 3))
    rows = []
    for t in np.asarray(candidates, float):
        tot = simulate_cutoff(success, time_s, t, n_sim, budget_s, reset_s, seed)
        ok = ~np.isnan(tot)
        rate = float(ok.mean())
        # p_s None: no simulated episode succeeded (JSON has no infinity)
        pq = float(np.percentile(tot[ok], q)) if ok.any() else None
        rows.append({"cutoff_s": float(t), "success_rate": rate, "p_s": pq,
                     "median_s": float(np.median(tot[ok])) if ok.any() else None})
    feasible = [r for r in rows if r["success_rate"] >= min_success]
    if feasible:
        best = min(feasible, key=lambda r: (r["p_s"], r["cutoff_s"]))
    else:  # report the most reliable cutoff, flagged
        best = max(rows, key=lambda r: (r["success_rate"], -(r["p_s"] or math.inf)))
    base_t = time_s[success]
    return {
        "cutoff_s": best["cutoff_s"], "feasible": bool(feasible), "percentile": q,
        "p_s": best["p_s"], "success_rate": best["success_rate"],
        "no_cutoff": {"success_rate": float(success.mean()),
                      "p_s": float(np.percentile(base_t, q)) if base_t.size else None},
        "reset_overhead_s": reset_s, "budget_s": budget_s, "min_success": min_success,
        "n_sim": n_sim, "n_attempts": int(success.size), "seed": seed, "table": rows,
    }


# ---------------------------------------------------------------------------------------
# An evaluation folder: summary, cutoff selection, comparison (figures: lib/report.py)
# ---------------------------------------------------------------------------------------
def _fmt(v, spec=".1f"):
    return "-" if v is None else format(v, spec)


def folder_results(out_dir, flag):
    """The records of an evaluation folder; RolloutError (naming `flag`) when its
    results.jsonl is missing or holds no episode."""
    path = os.path.join(out_dir, "results.jsonl")
    if not os.path.exists(path):
        raise RolloutError(f"{flag}: {path} not found")
    records = read_results(path)
    if not records:
        raise RolloutError(f"{flag}: {path} has no episodes")
    return records


def analyze(out_dir, records=None, title="", n_sim=CUTOFF_N_SIM):
    """summary.json, eval.png, and (for single-attempt runs) cutoff.json + cutoff.png."""
    if not records:
        records = folder_results(out_dir, "--analyze")
    cfg_path = os.path.join(out_dir, "eval_config.json")
    cfg = json.load(open(cfg_path)) if os.path.exists(cfg_path) else {}
    top = {k: cfg[k] for k in ("task", "fusion", "mask", "perturb", "n_infer", "n_action",
                               "timeout_s", "force_limit_n", "cutoff_s") if k in cfg}
    summary = summarize(records, {"config": cfg, **top})
    atomic_write_json(os.path.join(out_dir, "summary.json"), summary, sort_keys=True)
    from lib.report import plot_cutoff, plot_eval
    plot_eval([(title or os.path.basename(os.path.normpath(out_dir)), records)],
              os.path.join(out_dir, "eval.png"), title)
    if cfg.get("cutoff_s") is None and any(r["success"] for r in records):
        # single attempts are the input of the wrapper (with no success there is no
        # cutoff to select)
        success = [r["success"] for r in records]
        times = [r["time_s"] for r in records]
        # the single attempts' timeout is the budget of the wrapped episode
        sel = select_cutoff(success, times, n_sim=n_sim,
                            budget_s=float(cfg.get("timeout_s") or CUTOFF_BUDGET_S))
        atomic_write_json(os.path.join(out_dir, "cutoff.json"), sel, sort_keys=True)
        plot_cutoff(sel, success, times, os.path.join(out_dir, "cutoff.png"))
        summary["cutoff"] = {k: sel[k] for k in ("cutoff_s", "p_s", "success_rate", "feasible",
                                                 "no_cutoff")}
        atomic_write_json(os.path.join(out_dir, "summary.json"), summary, sort_keys=True)
    return summary


def compare(dirs, out_dir):
    """compare.png (lib/report.plot_eval of every folder) and compare.json (their
    summaries), in out_dir."""
    runs = [(_label(d), folder_results(d, "--compare")) for d in dirs]
    os.makedirs(out_dir, exist_ok=True)
    from lib.report import plot_eval
    plot_eval(runs, os.path.join(out_dir, "compare.png"))
    table = {label: summarize(rec) for label, rec in runs}
    atomic_write_json(os.path.join(out_dir, "compare.json"), table, sort_keys=True)
    return table


def _label(d):
    """runs/peg_sota/eval_mask_force -> peg_sota/eval_mask_force"""
    parts = os.path.normpath(d).split(os.sep)
    return "/".join(parts[-2:])


# ---------------------------------------------------------------------------------------
# Latency (Table III)
# ---------------------------------------------------------------------------------------
def window_frames(ds, pair, image_size):
    """The T_w frames of a dataset pair at the model's input size, (T_w, S, S, 3) uint8."""
    frames = np.asarray(ds.frames[np.asarray(ds.obs_idx[pair])])
    if frames.shape[1] != image_size:
        frames = np.stack([pre.preprocess_image(f, image_size) for f in frames])
    return frames


def measure_latency(policy, normalizer, ds, n_infer_list=LATENCY_N_INFER,
                    n_windows=LATENCY_WINDOWS, repeats=LATENCY_REPEATS, seed=0, progress=True):
    """Time one control decision (batch 1) on held-out validation windows, with the
    frame cache (only the newest frame encoded; the other T_w-1 already cached) and
    without (all T_w frames encoded), and the first-step z MAE (m) against the
    demonstrated action. Same windows and same noise for every N_infer.
    Returns (rows, pairs): one row per N_infer, and the validation pair indices used."""
    cfg = policy.cfg
    val = np.asarray(ds.val_pairs)
    if val.size == 0:
        raise RolloutError("--data: the dataset has no validation pairs")
    rng = np.random.default_rng(seed)
    pick = rng.choice(val, size=min(n_windows, val.size), replace=False)
    z_idx = pre.ACTION_NAMES.index("dtarget_z_m")    # world z: Table III's first-step z MAE
    windows = []
    for p in pick:
        oi = np.asarray(ds.obs_idx[p])
        ai = np.asarray(ds.act_idx[p])
        frames = window_frames(ds, p, int(cfg.image_size))
        o_force = torch.as_tensor(normalizer.normalize("force", np.asarray(ds.force[oi], np.float64)),
                                  dtype=torch.float32)[None]
        o_pose = torch.as_tensor(normalizer.normalize("pose", np.asarray(ds.pose[oi], np.float64)),
                                 dtype=torch.float32)[None]
        with torch.no_grad():
            old_tokens = policy.encode_frames(sota.frames_to_tensor(frames[:-1]))
        windows.append({"frames": frames, "force": o_force, "pose": o_pose, "old": old_tokens,
                        "z_true": float(ds.action[ai[0], z_idx]),
                        "noise": decision_noise(cfg, seed, int(p))})

    def decide(w, n, cached):
        if cached:  # the newest frame only; the other T_w-1 come from the cache
            z_new = policy.encode_frames(sota.frames_to_tensor(w["frames"][-1:]))
            Z_img = torch.cat([w["old"], z_new])[None]
        else:
            Z_img = policy.encode_frames(sota.frames_to_tensor(w["frames"]))[None]
        Z_fused, _ = policy.fuse(Z_img, w["force"], w["pose"])
        return policy.sample(Z_fused, n, noise=w["noise"])

    rows = []
    with torch.no_grad():
        for _ in range(3):  # warm-up: allocator, oneDNN kernel selection
            decide(windows[0], max(n_infer_list), True)
            decide(windows[0], 1, False)
        for n in _progress(n_infer_list, progress):
            row = {"n_infer": int(n)}
            ms = {True: [], False: []}
            err = []
            for w in windows:
                # Cached and uncached alternate, so load from other processes on a shared
                # machine hits both alike; the min is the closest to an idle machine.
                for r in range(repeats):
                    for cached in (True, False):
                        t0 = time.perf_counter()
                        a = decide(w, n, cached)
                        ms[cached].append(1000.0 * (time.perf_counter() - t0))
                        if cached and r == 0:
                            act = normalizer.unnormalize("action", a[0].numpy().astype(np.float64))
                            err.append(abs(float(act[0, z_idx]) - w["z_true"]))
            for cached in (True, False):
                key = "cached" if cached else "uncached"
                row[f"{key}_ms"] = float(np.mean(ms[cached]))
                row[f"{key}_ms_median"] = float(np.median(ms[cached]))
                row[f"{key}_ms_min"] = float(np.min(ms[cached]))
                row[f"{key}_hz"] = 1000.0 / float(np.mean(ms[cached]))  # Table III's row
            row["z_mae_m"] = float(np.mean(err))
            row["cache_speedup"] = row["uncached_ms_median"] / row["cached_ms_median"]
            rows.append(row)
    return rows, [int(p) for p in pick]


def _progress(it, enabled):
    from tqdm import tqdm
    return tqdm(list(it), disable=not enabled, desc="N_infer", unit="N")


# ---------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------
def build_parser():
    ap = argparse.ArgumentParser(
        allow_abbrev=False,  # "--episode 3" is a typo, not --episodes
        description="Closed-loop evaluation of a trained policy in the 01_collect world, "
                    "latency table, cutoff-and-reset (paper Sec. VII).")
    ap.add_argument("--ckpt", help="checkpoint written by 03_train (RUN/ckpt.pt)")
    ap.add_argument("--out", help="output folder (results.jsonl, summary.json, figures)")
    ap.add_argument("--episodes", type=int, default=DEFAULT_EPISODES,
                    help="number of rollouts; seeds SEED .. SEED+EPISODES-1")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED,
                    help="first rollout seed (seed s gives the same scene for every checkpoint)")
    ap.add_argument("--workers", type=int, default=2,
                    help="worker processes (each uses one torch thread)")
    ap.add_argument("--envs-per-worker", type=int, default=DEFAULT_ENVS_PER_WORKER,
                    metavar="K",
                    help="episodes each worker steps in lockstep, with one batched policy "
                         "call per decision for all of them (same per-seed noise; outcomes "
                         "as one at a time up to float32 rounding; decision_ms is the batch's "
                         "time divided among its episodes). 1 = one episode at a time, the "
                         "reference path; --video episodes and --cutoff always run one at a "
                         f"time (default {DEFAULT_ENVS_PER_WORKER})")
    ap.add_argument("--task", default=None,
                    help="world to evaluate in (default: the checkpoint's task; a different one is an error)")
    ap.add_argument("--perturb", default="",
                    help="comma list of visual perturbations: light,distractor,occlusion")
    ap.add_argument("--mask", default="",
                    help="comma list of modalities to zero-mask at evaluation, added to the "
                         "checkpoint's own mask: image,force,pose")
    ap.add_argument("--n-infer", type=int, default=None,
                    help="DDIM steps per decision, N_infer (default: the checkpoint config's)")
    ap.add_argument("--n-action", type=int, default=DEFAULT_N_ACTION,
                    help=f"actions of each T_h chunk executed before replanning (default {DEFAULT_N_ACTION})")
    ap.add_argument("--timeout", type=float, default=None,
                    help="episode timeout in seconds (default 01_collect.TIMEOUT_S = 100)")
    ap.add_argument("--force-limit", type=float, default=None,
                    help="safety abort threshold in N on the filtered wrist force (default 01_collect.FORCE_LIMIT_N = 5)")
    ap.add_argument("--max-z-lead", type=float, default=None,
                    help="m: keep each target at most this far below the measured TCP in "
                         "z (bounds the static press at K_z x this; 0 = off; default the "
                         f"task's, {MAX_Z_LEAD_M} for the peg)")
    ap.add_argument("--max-xy-lead", type=float, default=None,
                    help="m: in contact (|f| > 1 N), keep each target within this of the "
                         "measured TCP in x and y (bounds the side push at K_xy x this; "
                         "0 = off; default the task's Task.max_xy_lead_m: 0.6 mm for "
                         "peg and connector, off for erase)")
    ap.add_argument("--no-cache", action="store_true",
                    help="re-encode all T_w frames at every decision (for checks; same actions)")
    ap.add_argument("--video", type=int, nargs="?", const=1, default=0,
                    help="write a VP9 WebM video (wrist view beside third person) of the first N episodes (bare flag: 1)")
    ap.add_argument("--latency", action="store_true",
                    help="Table III: time one decision for N_infer=1..10 with and without the frame cache; needs --data")
    ap.add_argument("--data", help="dataset written by 02_preprocess (for --latency: validation windows)")
    ap.add_argument("--latency-windows", type=int, default=LATENCY_WINDOWS,
                    help="validation windows timed per N_infer")
    ap.add_argument("--latency-repeats", type=int, default=LATENCY_REPEATS,
                    help="timings per window and N_infer")
    ap.add_argument("--latency-preset", default=None,
                    help="--latency with an untrained policy of this sota.PRESETS size (quick, "
                         "paper) instead of --ckpt: timings only")
    ap.add_argument("--fusion", default="sota", choices=("sota", "ca", "concat"),
                    help="fusion of the untrained --latency-preset policy")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads for --latency (evaluation workers always use 1). "
                         "Default 1: on a machine shared with other jobs, 2 threads measured "
                         "2-5x slower than 1; use 2 on an idle 2-core machine")
    ap.add_argument("--cutoff", default=None,
                    help="run the cutoff-and-reset wrapper live: SECONDS, or 'auto' to use the "
                         "cutoff selected from --cutoff-from's single-attempt results")
    ap.add_argument("--cutoff-from", default=None,
                    help="an evaluation folder of single-attempt results (for --cutoff auto)")
    ap.add_argument("--n-sim", type=int, default=CUTOFF_N_SIM,
                    help="bootstrap episodes per candidate cutoff")
    ap.add_argument("--compare", nargs="+", metavar="DIR",
                    help="overlay the results of several evaluation folders into OUT/compare.png")
    ap.add_argument("--analyze", action="store_true",
                    help="recompute summary.json, figures and cutoff.json from OUT/results.jsonl")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap


def resolve_cutoff(args):
    if args.cutoff is None:
        return None
    if args.cutoff == "auto":
        if not args.cutoff_from:
            raise RolloutError("--cutoff auto needs --cutoff-from DIR (single-attempt results)")
        cfg_path = os.path.join(args.cutoff_from, "eval_config.json")
        if os.path.exists(cfg_path) and json.load(open(cfg_path)).get("cutoff_s") is not None:
            raise RolloutError(f"--cutoff-from {args.cutoff_from}: holds wrapped (cutoff) "
                               f"results; select from a single-attempt evaluation")
        path = os.path.join(args.cutoff_from, "cutoff.json")
        if not os.path.exists(path):
            analyze(args.cutoff_from, n_sim=args.n_sim)
        if not os.path.exists(path):
            raise RolloutError(f"--cutoff-from {args.cutoff_from}: no single-attempt success "
                               f"there, so no cutoff to select")
        sel = json.load(open(path))
        return float(sel["cutoff_s"])
    try:
        t = float(args.cutoff)
    except ValueError:
        raise RolloutError(f"--cutoff {args.cutoff!r}: expected seconds or 'auto'")
    if not t > 0:
        raise RolloutError(f"--cutoff {t}: must be > 0 s")
    return t


def run(args):
    if not args.out:
        raise RolloutError("--out is required")
    problem = out_dir_problem(args.out)   # before any episode runs
    if problem:
        raise RolloutError(f"--out {args.out}: {problem}")
    if args.compare:
        table = compare(args.compare, args.out)
        for label, s in table.items():
            print(f"{label:32s} {s['successes']}/{s['n']} ({100 * s['success_rate']:.1f}%, "
                  f"Wilson {100 * s['ci_low']:.1f}-{100 * s['ci_high']:.1f}%)")
        print(f"wrote {os.path.join(args.out, 'compare.png')}")
        return
    if args.analyze:
        s = analyze(args.out, n_sim=args.n_sim)
        _print_summary(s, args.out)
        return
    perturb = parse_list(args.perturb, set(C.PERTURBATIONS), "--perturb")
    extra_mask = parse_list(args.mask, {"image", "force", "pose"}, "--mask")
    if args.latency:
        run_latency(args, extra_mask)
        return
    if not args.ckpt:
        raise RolloutError("--ckpt is required (or use --compare / --analyze)")
    if args.episodes < 1:
        raise RolloutError(f"--episodes {args.episodes}: must be >= 1")
    if args.workers < 1:
        raise RolloutError(f"--workers {args.workers}: must be >= 1")
    if args.envs_per_worker < 1:
        raise RolloutError(f"--envs-per-worker {args.envs_per_worker}: must be >= 1")
    # Load once here: bad checkpoints fail fast with one line, before any worker starts.
    policy, normalizer, ckpt, mask = load_checkpoint(args.ckpt, args.task, extra_mask)
    n_infer = int(policy.cfg.N_infer) if args.n_infer is None else args.n_infer
    if not 1 <= n_infer <= int(policy.cfg.N_diff):
        raise RolloutError(f"--n-infer {n_infer}: must be in 1..N_diff={policy.cfg.N_diff}")
    if args.timeout is not None and not args.timeout > 0:
        raise RolloutError(f"--timeout {args.timeout}: must be > 0 s")
    if args.max_z_lead is None:
        args.max_z_lead = task_max_z_lead_m(args.task or ckpt["task"])
    if not args.max_z_lead >= 0:
        raise RolloutError(f"--max-z-lead {args.max_z_lead}: must be >= 0 m")
    if args.max_xy_lead is None:
        args.max_xy_lead = task_max_xy_lead_m(args.task or ckpt["task"])
    if not args.max_xy_lead >= 0:
        raise RolloutError(f"--max-xy-lead {args.max_xy_lead}: must be >= 0 m")
    if args.force_limit is not None and not args.force_limit > 0:
        raise RolloutError(f"--force-limit {args.force_limit}: must be > 0 N")
    if not 1 <= args.n_action <= int(policy.cfg.T_h):
        raise RolloutError(f"--n-action {args.n_action}: must be in 1..T_h={policy.cfg.T_h}")
    cutoff_s = resolve_cutoff(args)
    seeds = list(range(args.seed, args.seed + args.episodes))
    settings = {
        "ckpt": os.path.abspath(args.ckpt), "ckpt_step": ckpt.get("step"),
        "task": args.task or ckpt["task"], "n_infer": n_infer, "n_action": args.n_action,
        "timeout_s": float(args.timeout if args.timeout is not None else C.TIMEOUT_S),
        "force_limit_n": float(args.force_limit if args.force_limit is not None
                               else C.FORCE_LIMIT_N),
        "perturb": list(perturb), "mask": list(mask), "extra_mask": list(extra_mask),
        "use_cache": not args.no_cache, "cutoff_s": cutoff_s, "out": args.out,
        "video_seeds": seeds[:args.video] if cutoff_s is None else [],
        "fusion": ckpt.get("fusion"), "max_z_lead_m": float(args.max_z_lead),
        "max_xy_lead_m": float(args.max_xy_lead), "ckpt_weights": weights_digest(ckpt),
    }
    del policy  # the workers load their own copy
    records = evaluate(settings, seeds, args.workers, progress=not args.quiet,
                       envs_per_worker=args.envs_per_worker)
    s = analyze(args.out, records, title=f"{ckpt.get('fusion')} {settings['task']} "
                f"mask={','.join(mask) or '-'} perturb={','.join(perturb) or '-'}",
                n_sim=args.n_sim)
    _print_summary(s, args.out)


def run_latency(args, extra_mask):
    """--latency: with --ckpt, the trained policy; with --latency-preset, an untrained
    policy of that sota.PRESETS size (timings only: the z MAE is then meaningless)."""
    if not args.data:
        raise RolloutError("--latency needs --data DATASET (02_preprocess output)")
    if not os.path.exists(args.data):
        raise RolloutError(f"--data {args.data}: file not found")
    if bool(args.ckpt) == bool(args.latency_preset):
        raise RolloutError("--latency needs exactly one of --ckpt or --latency-preset")
    torch.set_num_threads(args.threads)
    try:
        ds = pre.load_dataset(args.data)
    except pre.PreprocessError as e:
        raise RolloutError(str(e))
    if args.ckpt:
        policy, normalizer, ckpt, mask = load_checkpoint(args.ckpt, args.task, extra_mask)
        fusion, trained = ckpt.get("fusion"), True
    else:
        if args.latency_preset not in sota.PRESETS:
            raise RolloutError(f"--latency-preset {args.latency_preset!r}: one of "
                               f"{sorted(sota.PRESETS)}")
        torch.manual_seed(0)
        fusion, mask, trained = args.fusion, tuple(extra_mask), False
        policy = sota.Policy(sota.PRESETS[args.latency_preset], fusion=fusion, mask=mask).eval()
        normalizer = ds.normalizer
    rows, pairs = measure_latency(policy, normalizer, ds, n_windows=args.latency_windows,
                                  repeats=args.latency_repeats, progress=not args.quiet)
    from lib.timing import time_components
    from lib.report import machine_description, write_latency
    components = time_components(policy, ds)
    n_params = sum(p.numel() for p in policy.parameters())
    info = {"machine": machine_description(torch.get_num_threads()), "fusion": fusion,
            "image_size": int(policy.cfg.image_size), "ckpt": args.ckpt,
            "preset": args.latency_preset, "trained": trained, "n_params": n_params,
            "data": args.data, "n_windows": len(pairs), "control_hz": C.CONTROL_HZ,
            "mask": list(mask), "pairs": pairs, "repeats": args.latency_repeats,
            "components": components}
    print(write_latency(rows, info, args.out))


def _print_summary(s, out):
    fmt = _fmt
    print(f"{out}: success {s['successes']}/{s['n']} = {100 * s['success_rate']:.1f}% "
          f"(Wilson 95% {100 * s['ci_low']:.1f}-{100 * s['ci_high']:.1f}%), success-only time "
          f"mean {fmt(s['success_time_mean_s'])} s, median {fmt(s['success_time_median_s'])} s, "
          f"failures {s.get('failures', s['reasons'])}")
    if s.get("final_offset_mm_median") is not None:
        print(f"lateral offset from the target (analysis only), median: start "
              f"{s['start_offset_mm_median']:.2f} mm -> end {s['final_offset_mm_median']:.2f} mm")
    if "cutoff" in s:
        cs = s["cutoff"]
        print(f"cutoff-and-reset: t = {cs['cutoff_s']:g} s -> p99 {_fmt(cs['p_s'])} s at "
              f"{100 * cs['success_rate']:.1f}% (single attempt: p99 {_fmt(cs['no_cutoff']['p_s'])} s "
              f"at {100 * cs['no_cutoff']['success_rate']:.1f}%){'' if cs['feasible'] else ' [constraint not met]'}")


def main(argv=None):
    if run_command(build_parser, run, RolloutError, argv):
        raise SystemExit(2)


if __name__ == "__main__":
    main()
