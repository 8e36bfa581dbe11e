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

Default n_action = 4 (DEFAULT_N_ACTION says why; try `--n-action 8` on the same seeds), or
the task's own (Task.n_action: the connector's is 2).
The simulation is synchronous: physics waits while the policy thinks, so the rates do not
depend on this CPU's speed, and a worker can step K episodes in lockstep with ONE policy
call per decision round (--envs-per-worker K, default DEFAULT_ENVS_PER_WORKER = 32;
rollout_batch). Each decision keeps its own seeded noise, so an episode does what it
does alone, up to float32 rounding (docs/benchmarks.md, "Batched evaluation"). K = 1 is
the reference path (rollout_episode; videos, --cutoff and 05_explain use it).
`--latency`: would the batch-1 decision fit the 100 ms deadline of a real 10 Hz loop
(Table III; docs/benchmarks.md has the table)?

Commands (2-core AMD EPYC, quick preset, 80 px):
    # evaluation: results.jsonl, summary.json, eval.png (success bar + time KDE),
    # cutoff.json + cutoff.png. The peg's 200 seeds on 2 workers: about 4 min (about
    # 130-145 env steps/s, 32 episodes per worker); each 100 s timeout adds about 7 s
    python 04_rollout.py --ckpt runs/peg_sota/ckpt.pt --episodes 200 --seed 1000 \\
        --workers 2 --out runs/peg_sota/eval
    # one episode at a time per worker, the reference path: 2-3x slower
    python 04_rollout.py --ckpt ... --envs-per-worker 1 --out runs/peg_sota/eval_k1
    # visual perturbations; modality zero-masking at evaluation time
    python 04_rollout.py --ckpt ... --perturb light,distractor,occlusion --out ...
    python 04_rollout.py --ckpt ... --mask force --out runs/peg_sota/eval_mask_force
    # a video of the first episode (wrist view beside a third-person view; VP9 WebM)
    python 04_rollout.py --ckpt ... --episodes 1 --video --out runs/peg_sota/video
    # Table III: latency vs N_infer, with and without the frame cache (about 1 min; the
    # paper preset, untrained, timings only, with --latency-preset paper: about 6 min)
    python 04_rollout.py --ckpt ... --latency --data data/peg/dataset.npz --out ...
    # cutoff-and-reset live (auto: the cutoff selected from single-attempt results)
    python 04_rollout.py --ckpt ... --cutoff auto --cutoff-from runs/peg_sota/eval \\
        --out runs/peg_sota/eval_cutoff
    # overlay several evaluations; or redo summary and figures from results.jsonl
    python 04_rollout.py --compare runs/peg_sota/eval runs/peg_ca/eval --out runs/compare
    python 04_rollout.py --analyze --out runs/peg_sota/eval

Outputs in --out: results.jsonl (one line per finished episode; a rerun skips the seeds
there), eval_config.json (the settings and the digest of the weights: a rerun with others
is refused; envs_per_worker is recorded, not matched), summary.json, eval.png,
cutoff.json, cutoff.png, videos/seed_01000.webm and so on (VP9; .mp4 where opencv lacks
VP9), latency.json, latency.md, compare.png (drawn by lib/report.py and lib/video.py).

This file keeps the method: the closed loop, the clamp, the protocol and its statistics.
Its plumbing is in lib/ (each name also reachable here): eval_files.py (the checkpoint,
results.jsonl, eval_config.json, a folder's summary), eval_workers.py (evaluate: the
seeds over the worker processes, resumable), eval_cli.py (the flags), latency.py
(--latency), frame_cache.py.
"""
import collections
import math
import time

import numpy as np
import torch

import sota
from lib import import_stage, run_command
# plumbing of this stage, in lib/ (each name is also reachable here, as 04_rollout.<name>)
from lib.eval_cli import (build_parser, check_eval_flags, eval_settings,  # noqa: F401
                          parse_list, resolve_cutoff)
from lib.eval_files import (RolloutError, analyze, append_result,  # noqa: F401
                            check_compatible, claim_folder, compare, folder_results,
                            load_checkpoint, print_compare, print_summary, read_results,
                            set_mask)
from lib.eval_workers import evaluate   # the seeds over W workers, resumable
from lib.files import out_dir_problem
from lib.frame_cache import ENCODE_BATCH_MAX, FrameCache, encode_new_frames  # noqa: F401
from lib.latency import (LATENCY_N_INFER, LATENCY_REPEATS, LATENCY_WINDOWS,  # noqa: F401
                         measure_latency, run_latency, window_frames)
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
# 32 against 16: 1.04x on the peg (the same records, bit for bit), 1.16x on erase's
# longer episodes (docs/benchmarks.md, "Evaluation").
DEFAULT_ENVS_PER_WORKER = 32
# Clamp on each commanded target, relative to the previous commanded target. The expert
# moves at most 3 cm/s and never rotates after the start (tasks/peg.py, PegExpert). Measured
# with a wild policy (random chunks, all clamped) in free air: 1 cm + 5 deg per step made
# the tool's inertia alone read 5-8 N on the filtered F/T (a spurious safety abort);
# 5 mm + 1 deg per step kept it at 1.7-2.4 N (8 seeds).
MAX_STEP_TRANSLATION_M = 0.005  # per control step (0.1 s), i.e. 5 cm/s
MAX_STEP_ROTATION_RAD = math.radians(1.0)  # per control step, i.e. 10 deg/s
# The clamp's force-aware limits, our choice, not the paper's (docs/choices.md holds the
# measurements behind each). MAX_Z_LEAD_M: how far the target may lead the measured TCP
# downward (world z); under the impedance law the static press is K_z times the lead, so
# 5 mm bounds it at 2.5 N, half the 5 N limit (the peg expert leads by at most 3 mm).
# Off with --max-z-lead 0.
MAX_Z_LEAD_M = 0.005
# For tasks that set Task.max_xy_lead_m: while the wrist feels contact (|f| above this),
# the target stays within max_xy_lead_m of the TCP in x and y (a blocked TCP turns a
# lateral lead into a side force, K_xy times the lead). Off with --max-xy-lead 0.
CONTACT_FORCE_N = 1.0
# With the lead_z action column (02_preprocess --extra lead_z): how much deeper the lead
# may get in one control step (the erase expert's largest is 0.51 mm); a jump between
# chunks is a step of the normal force. Rising is not limited: lifting never pushes.
MAX_LEAD_DEEPEN_M = 0.0006
# For tasks that set Task.max_press_step_m (the connector): while the wrist feels contact,
# the target may go down at most this far in one control step. The TCP is then (nearly)
# blocked, so each step down deepens the lead and the press grows by up to K_z times it:
# a step of 0.77 mm is 0.39 N at once, the overshoot past 5 N of a seated plug pressed
# toward its 4.5-5 N band (the connector's 0.3 mm: 0.15 N a step). Off with
# --max-press-step 0.
# For tasks that set Task.max_rise_m (erase): no target above the start height plus
# max_rise_m, so a policy that lifts early stays where the demonstrations began.
# Off with --max-rise inf. The workspace box is the task's (env.workspace, world, m).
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

REASONS = ("success", "force", "timeout")


# ---------------------------------------------------------------------------------------
# The policy side of the loop: observation window, frame cache (lib/), one decision
# ---------------------------------------------------------------------------------------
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


# The clamp limits a task may set as Task attributes (None there keeps these defaults)
CLAMP_DEFAULTS = {"max_z_lead_m": MAX_Z_LEAD_M, "max_xy_lead_m": 0.0, "max_rise_m": math.inf,
                  "max_press_step_m": 0.0}


def task_n_action(task):
    """Actions of each chunk executed before replanning for `task`: its Task.n_action where
    it sets one (the connector: 2), else DEFAULT_N_ACTION."""
    v = getattr(C.task_class(task), "n_action", None)
    return DEFAULT_N_ACTION if v is None else int(v)


def task_limit_m(task, name):
    """The clamp limit `name` (a key of CLAMP_DEFAULTS, m) for `task`: its Task attribute
    where it sets one (erase presses harder and has a ceiling; the connector bounds its
    lateral lead), else the default (0 and inf: off)."""
    v = getattr(C.task_class(task), name, None)
    return CLAMP_DEFAULTS[name] if v is None else float(v)


# ---------------------------------------------------------------------------------------
# Clamp: workspace box, max translation and rotation per step
# ---------------------------------------------------------------------------------------
class Clamp:
    """Limits on each commanded target, relative to the previous commanded target:
    |dp| <= max_step_m, rotation angle <= max_step_rad, p inside the workspace box,
    gripper inside its range, z at most max_rise_m above the start (start_episode), and
    in contact at most max_press_step_m lower than the previous target.
    Positions in the world frame (m), quaternions (x,y,z,w)."""

    def __init__(self, box_lo, box_hi, max_step_m=MAX_STEP_TRANSLATION_M,
                 max_step_rad=MAX_STEP_ROTATION_RAD, gripper_lo=0.0, gripper_hi=0.08,
                 max_z_lead_m=MAX_Z_LEAD_M, max_xy_lead_m=0.0, max_rise_m=math.inf,
                 max_press_step_m=0.0):
        self.max_z_lead_m = float(max_z_lead_m)
        self.max_press_step_m = float(max_press_step_m)
        self.max_xy_lead_m = float(max_xy_lead_m)
        self.max_rise_m = float(max_rise_m)
        self.z_ceiling = math.inf     # set by start_episode
        self.box_lo = np.asarray(box_lo, float)
        self.box_hi = np.asarray(box_hi, float)
        self.max_step_m = float(max_step_m)
        self.max_step_rad = float(max_step_rad)
        self.gripper_lo, self.gripper_hi = float(gripper_lo), float(gripper_hi)
        self.n_clamped = 0  # how many targets were changed (logged per episode)

    @classmethod
    def from_env(cls, env, limits=None):
        """The task's workspace box (01_collect Env.workspace) and the default step limits.
        limits: {name: m} for names in CLAMP_DEFAULTS; a name absent or None is the task's
        (task_limit_m)."""
        limits = limits or {}
        bad = sorted(set(limits) - set(CLAMP_DEFAULTS))
        if bad:
            raise RolloutError(f"unknown clamp limit {bad[0]!r}; valid: {', '.join(CLAMP_DEFAULTS)}")
        lim = {k: task_limit_m(env.task_name, k) if limits.get(k) is None else limits[k]
               for k in CLAMP_DEFAULTS}
        return cls(*env.workspace, gripper_lo=GRIPPER_RANGE_M[0],
                   gripper_hi=GRIPPER_RANGE_M[1], **lim)

    def start_episode(self, tcp_pos):
        """An episode (or a cutoff-and-reset attempt) starts with the TCP at tcp_pos: the
        z ceiling is max_rise_m above it."""
        self.z_ceiling = float(tcp_pos[2]) + self.max_rise_m

    def __call__(self, pos, quat, gripper, prev_pos, prev_quat, prev_gripper=None,
                 tcp_pos=None, wrench=None):
        """-> (pos (3,), quat (4,), gripper float) within the limits. A non-finite part
        of the request holds the previous target's. tcp_pos (the measured TCP, world):
        with it, the target's z is kept at most max_z_lead_m below it (MAX_Z_LEAD_M), and
        with the measured wrench too, in contact, its xy within max_xy_lead_m of it; and in
        contact, with the wrench alone, its z at most max_press_step_m below prev_pos's."""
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
        new_pos[2] = min(new_pos[2], self.z_ceiling)
        if tcp_pos is not None and self.max_z_lead_m > 0:
            new_pos[2] = max(new_pos[2], float(tcp_pos[2]) - self.max_z_lead_m)
        touching = wrench is not None and np.linalg.norm(np.asarray(wrench, float)[:3]) > CONTACT_FORCE_N
        if touching and self.max_press_step_m > 0:
            new_pos[2] = max(new_pos[2], float(prev_pos[2]) - self.max_press_step_m)
        if tcp_pos is not None and touching and self.max_xy_lead_m > 0:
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
    The arguments are rollout_episode's; encode_on_push as in PolicyRunner; observe, if
    given, is called as observe(episode, obs) after each observation is taken (the
    diagnostics' per-step traces)."""

    def __init__(self, policy, normalizer, ckpt, seed, n_infer, n_action, timeout_s,
                 perturb=(), record=False, *, task=None, use_cache=True,
                 force_limit_n=None, attempt=0, clamp=None, env=None,
                 video_size=(320, 240), limits=None, encode_on_push=True, observe=None):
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
        self.clamp = clamp or Clamp.from_env(env, limits)
        self.runner = PolicyRunner(policy, normalizer, n_infer, use_cache, encode_on_push)
        self.cfg, self.seed, self.attempt = policy.cfg, int(seed), int(attempt)
        self.record, self.video_size, self.frames = record, video_size, []
        self.steps = self.decisions = 0
        self.think_s = 0.0      # s spent deciding (rollout_batch: this episode's share)
        self.max_lead_deepen_m = MAX_LEAD_DEEPEN_M
        self.lead_m = None      # the last commanded target z minus the TCP z (lead_z policies)
        self.obs = self.start_offset = None
        self.observe = observe
        # the lead_z action column's index (after the increments), or None without it
        self._lead_col = (len(pre.ACTION_NAMES)
                          + pre.extras_of(self.cfg.extra, "action").index(pre.LEAD_Z)
                          if pre.LEAD_Z in self.cfg.extra else None)
        self._chunk, self._j = None, self.n_action     # the chunk in force, its next row

    @property
    def running(self):
        return self.env.status == "running"

    def start(self):
        """Reset the scene of the seed and take the first observation."""
        obs = self.env.reset()
        self.start_offset = self.env.task.target_offset_m()
        self.clamp.start_episode(obs["tcp_pos"])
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
        if the episode ends; think_s: the time the decision took (s)."""
        self.start_chunk(act, think_s)
        while not self.chunk_done:
            self._step(*self.next_target())

    def start_chunk(self, act, think_s):
        """Take a decided chunk act (T_h, d_action), whose first n_action targets
        next_target gives one by one (act does it alone, rollout_batch in lockstep)."""
        self.think_s += think_s
        self.decisions += 1
        self._chunk, self._j = act, 0

    @property
    def chunk_done(self):
        return self._j >= self.n_action or not self.running

    def next_increment(self):
        """The chunk's next row of pose increments (1, 10), unnormalised."""
        return self._chunk[self._j:self._j + 1, :len(pre.ACTION_NAMES)]

    def next_target(self, integrated=None):
        """The chunk's next target -> (pos (3,), quat (4,), gripper), within the clamp's
        limits. With the 'lead_z' action column (02_preprocess --extra lead_z) a target's
        z is the measured TCP z plus its predicted lead, not the chained increment.
        integrated: next_increment already integrated from env.commanded() (rollout_batch
        integrates every episode's row in one integrate_actions call, the same bits)."""
        act, j, env = self._chunk, self._j, self.env
        tcp_z = float(self.obs["tcp_pos"][2])
        # Chain from the target actually in force, so a clamped step is not
        # compounded by the next increment.
        prev_pos, prev_quat, prev_grip = env.commanded()
        if integrated is None:
            integrated = pre.integrate_actions(self.next_increment(), prev_pos, prev_quat)
        pos, quat, grip = integrated
        self._j += 1
        if self._lead_col is not None:   # z against the TCP measured now: the lead sets the force
            lead = float(act[j, self._lead_col])
            if self.lead_m is not None and self.max_lead_deepen_m > 0:
                lead = max(lead, self.lead_m - self.max_lead_deepen_m)
            pos[0, 2] = tcp_z + lead
        pos, quat, grip = self.clamp(pos[0], quat[0], float(np.ravel(grip)[0]),
                                     prev_pos, prev_quat, prev_grip, self.obs["tcp_pos"],
                                     self.obs["wrench"])
        self.lead_m = float(pos[2]) - tcp_z     # the lead commanded, after the clamp
        return pos, quat, grip

    def run(self):
        """Start, then decide and act at batch 1 until success, the force abort or the
        timeout -> result(). The caller closes the episode (its env is still open)."""
        self.start()
        while self.running:
            t0 = time.perf_counter()
            act, _ = self.runner.decide(self.noise())
            self.act(act, time.perf_counter() - t0)
        return self.result()

    def _step(self, pos, quat, grip):
        self._stepped(self.env.step(pos, quat, grip))

    def _stepped(self, obs):
        """Count a control step and take its observation (_step, or rollout_batch after
        step_envs)."""
        self.steps += 1
        self._observe(obs)

    def _observe(self, obs):
        self.obs = obs
        self.runner.push(obs)
        if self.observe is not None:
            self.observe(self, obs)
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
                    video_size=(320, 240), limits=None):
    """Run the policy in closed loop from the initial scene of `seed` until success, the
    force abort or the timeout. Returns dict(seed, success, reason, time_s, max_force_n,
    steps, decisions, decision_ms, clamped, final_tcp_pos[, frames]). With record=True,
    frames is a list of (wrist rgb, third-person rgb) per control step.
    env: an already made 01_collect Env (e.g. 05_explain's recording wrapper); its own
    timeout and force limit then apply, and the caller closes it.
    limits: the clamp's {name: m} (Clamp.from_env: names of CLAMP_DEFAULTS; absent or None
    is the task's), e.g. {"max_press_step_m": 0.0} to turn the press-step bound off.
    The reference path (batch 1): rollout_batch runs several episodes at once."""
    ep = Episode(policy, normalizer, ckpt, seed, n_infer, n_action, timeout_s, perturb,
                 record, task=task, use_cache=use_cache, force_limit_n=force_limit_n,
                 attempt=attempt, clamp=clamp, env=env, video_size=video_size,
                 limits=limits)
    try:
        out = ep.run()
    finally:
        ep.close()
    if record:
        out["frames"] = ep.frames
    return out


def rollout_batch(policy, normalizer, ckpt, seeds, n_infer, n_action, timeout_s,
                  perturb=(), *, envs=None, task=None, use_cache=True, force_limit_n=None,
                  limits=None):
    """rollout_episode for many seeds, `envs` (K) episodes at a time, in lockstep: a
    generator of the records (rollout_episode's fields) in the order the episodes end.

    Each decision round makes ONE policy call for every running episode (decide_batch:
    the frames new since the last round encoded in one batch, then fuse and N_infer DDIM
    steps at batch B <= K), then the episodes execute their n_action targets together,
    step by step (01_collect.step_envs: one impedance-law call per physics step for each
    group of up to LOCKSTEP_GROUP of them, the same bits as stepping each alone). At
    batch 1 a decision is mostly per-call overhead; at 16 it costs about a fifth as much
    per episode (2-core EPYC, quick preset: 93 ms at B = 1, 15 ms an episode at B = 16).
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
              limits=limits, encode_on_push=False)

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
                ep.start_chunk(act, share)
            # the chunks' steps in lockstep: a batched impedance law per physics step
            while True:
                moving = [ep for ep in live if not ep.chunk_done]
                if not moving:
                    break
                cmd = [ep.env.commanded() for ep in moving]
                pos, quat, grip = pre.integrate_actions(
                    np.stack([ep.next_increment() for ep in moving]),
                    np.stack([c[0] for c in cmd]), np.stack([c[1] for c in cmd]))
                targets = [ep.next_target((pos[b], quat[b], grip[b]))
                           for b, ep in enumerate(moving)]
                for ep, obs in zip(moving, C.step_envs([ep.env for ep in moving], targets)):
                    ep._stepped(obs)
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
# CLI
# ---------------------------------------------------------------------------------------
def run(args):
    """The command: --compare / --analyze redo the figures of finished folders, --latency
    times decisions (lib/latency.py); otherwise an evaluation of --ckpt: the checkpoint
    loaded and checked once, its seeds run (evaluate), the folder analysed (summary,
    eval.png, the cutoff selected from single attempts)."""
    if not args.out:
        raise RolloutError("--out is required")
    problem = out_dir_problem(args.out)   # before any episode runs
    if problem:
        raise RolloutError(f"--out {args.out}: {problem}")
    if args.compare:
        print_compare(compare(args.compare, args.out), args.out)
        return
    if args.analyze:
        print_summary(analyze(args.out, n_sim=args.n_sim), args.out)
        return
    perturb = parse_list(args.perturb, set(C.PERTURBATIONS), "--perturb")
    extra_mask = parse_list(args.mask, set(sota.MASKABLE), "--mask")
    if args.latency:
        run_latency(args, extra_mask)
        return
    check_eval_flags(args)
    # Load once here: bad checkpoints fail fast with one line, before any worker starts.
    policy, normalizer, ckpt, mask = load_checkpoint(args.ckpt, args.task, extra_mask)
    settings, seeds = eval_settings(args, ckpt, policy.cfg, perturb, mask, extra_mask)
    del policy  # the workers load their own copy
    records = evaluate(settings, seeds, args.workers, progress=not args.quiet,
                       envs_per_worker=args.envs_per_worker)
    s = analyze(args.out, records, title=f"{ckpt.get('fusion')} {settings['task']} "
                f"mask={','.join(mask) or '-'} perturb={','.join(perturb) or '-'}",
                n_sim=args.n_sim)
    print_summary(s, args.out)


def main(argv=None):
    if run_command(build_parser, run, RolloutError, argv):
        raise SystemExit(2)


if __name__ == "__main__":
    main()
