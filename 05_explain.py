"""05_explain.py: what does the trained policy attend to, phase by phase? (paper Sec. V-D)

Two interpretability signals of Sec. V-D, computed for every frame of one episode:

- the leave-one-out modal influence ratio, eq. (modal_ratio): for each token
  m in {force, pose, sota} of the frame-wise fusion, zero that token before the frame-wise
  Transformer, rerun the fusion, and measure how far Z_frame_t moves,
      w^m_t = ||Z_frame_t - Z_frame^m_t||_2 / sum_m' ||Z_frame_t - Z_frame^m'_t||_2 ;
  the share of the `sota` token is the *visual* share (the only route of the image into
  the policy);
- the OT-derived heatmap, eq. (heatmap): the effective patch weights
  zeta_{n,p} = sum_l gamma_{n,l} Pi_{n,l,p} (eq. sota_merge), normalised over the
  patches and scaled by the visual share, reshaped into the h x w patch grid,
      zeta_heatmap_{n,p} = w^sota_n * zeta_{n,p} / sum_p' zeta_{n,p'} .

What the heatmap can show: the Sinkhorn of sota.py ends with the column update, so
every column of Pi sums to beta_p = 1/N_patch exactly, and zeta_p / beta_p =
sum_l gamma_l (Pi_{l,p} / beta_p) is a weighted average of the supplies gamma_l. Its
contrast across patches is therefore bounded by the spread of gamma: with N_sub = 2 and
gamma near (0.5, 0.5) the map is flat to a few percent whatever the plan does (measured:
zeta / beta in [0.49, 0.51] after a short training run). phases.json reports this
contrast per phase (`zeta_contrast`, (max - min) / mean over the patches), and the
overlays use the episode's own colour range so that such small differences stay visible.

Replay (the paper's protocol, Fig. peg_explain): a recorded demonstration (ideally a
validation episode, never trained on) is fed through the policy exactly as in training:
per-step features from 02_preprocess, the T_w observation window ending at each step,
normalised with the checkpoint's Normalizer and zero-masked with its mask. Only the
encoder and the fusion run (no diffusion sampling: neither signal depends on it). The
explained frame of step k is the newest frame of its window (t = T_w - 1), the one the
policy has just observed. Phase labels (0 approach, 1 search, 2 insertion, 3 done) come
from 01_collect's privileged state. `--live` instead runs one closed-loop rollout with
04_rollout and explains the observations the policy saw.

Fusion variants:
- sota: zeta from the OT plan, as above;
- ca (cross-attention baseline): zeta = its softmax attention weights over the patches;
  the third token is the attention output, so the ratios mean the same thing;
- concat: there are no patch weights, hence no heatmap (a message says so and no heatmap
  panels are drawn). Z_fused = [z_vis; z_force; o_pose] has no frame-wise Transformer
  either, so the leave-one-out of eq. (modal_ratio) applied to the concatenated frame
  feature reduces to the norm share of each block, ||z_m|| / sum_m' ||z_m'||. It is
  written as the ratios but it is NOT an influence measure: it ignores what the
  downstream UNet does with each block and it grows with the block's width.

Outputs in --out:
  ratios.csv        one row per frame: step, t_s, phase, w_force, w_pose, w_vision, heatmap peak
  phases.json       per phase: frames, mean / std / median / p10 / p90 of each ratio, and
                    the paper's peg numbers
  phases.md         the same as a table, ours next to the paper's
  explain.png       like Fig. peg_explain: one column per phase present (the middle frame
                    of the phase's longest segment); rows RGB, heatmap overlay, ratio bars
  ratios_time.png   the three ratios over the episode, phases shaded
  overlay.webm      RGB | heatmap overlay | ratio bars, frame by frame (VP9; overlay.mp4
                    with mp4v where opencv lacks VP9)

Run (after 03_train):
  .venv/bin/python 05_explain.py --ckpt runs/peg_sota/ckpt.pt \
      --episode data/peg/episode_00007.npz --out runs/peg_sota/explain
  .venv/bin/python 05_explain.py --ckpt runs/peg_sota/ckpt.pt --live --seed 1000 \
      --out runs/peg_sota/explain_live
Expected: about 7 s of wall time for a 60-step episode with the quick preset on a 2-core
CPU (imports and the figures dominate; the policy part is one encoder pass per frame and
a few fusion passes per window, under 1 s), plus the rollout itself with --live.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import os
import sys

import numpy as np
import torch

import sota
from lib import import_stage, run_command
from lib.checkpoint import CheckpointError, load_policy
from lib.files import atomic_savez, atomic_write, out_dir_problem, save_figure

C = import_stage("01_collect")        # PHASES, CONTROL_HZ, the world for --live
pre = import_stage("02_preprocess")   # the features, windows and images of training

# ---- config ------------------------------------------------------------------------
# Order of the three tokens of the frame-wise fusion, as in eq. (modal_ratio). The third
# token is z_sota (or z_ca for the cross-attention baseline): we call its share "vision".
MODALITIES = ("force", "pose", "vision")
EXPLAINED_PHASES = (0, 1, 2)          # the three columns of Fig. peg_explain

# The paper's peg numbers (Sec. VII-B, Fig. peg_explain), in percent. The text gives
# vision for all three phases; the pose and force of "after contact" (45.2 / 36.1) sum to
# 100 with the insertion vision share (18.7), so we read them as the insertion phase. The
# search phase's pose / force are not given.
PAPER_PEG_PCT = {
    "approach": {"force": 28.2, "pose": 33.0, "vision": 38.8},
    "search": {"force": None, "pose": None, "vision": 24.5},
    "insertion": {"force": 36.1, "pose": 45.2, "vision": 18.7},
}
# The paper's erase numbers (Sec. "Curved-surface mark erasing", Fig. erase_explain): the
# text gives only the retreat's vision (about 17%) and pose (about 46%) shares; the other
# phases are described in words (vision highest before contact, force near zero).
PAPER_ERASE_PCT = {
    "approach": {"force": None, "pose": None, "vision": None},
    "erase": {"force": None, "pose": None, "vision": None},
    "retreat": {"force": None, "pose": 46.0, "vision": 17.0},
}
PAPER_PCT = {"peg": PAPER_PEG_PCT, "erase": PAPER_ERASE_PCT}


def paper_pct(task=None):
    """The paper's per-phase shares (percent) for `task` (default the peg); {} if none."""
    return PAPER_PCT.get(task or "peg", {})


class ExplainError(Exception):
    """Bad input for this stage; main() prints it as one line and exits non-zero."""


def phase_name(p, task=None):
    """Name of phase index p of `task` (01_collect.task_phases; default the peg's)."""
    names = C.task_phases(task) if task else C.PHASES
    return names[int(p)] if 0 <= int(p) < len(names) else f"phase{int(p)}"


# ---- the explanation of one episode ------------------------------------------------
@dataclasses.dataclass
class Explanation:
    """Per-frame signals of one episode (T frames)."""
    frames: np.ndarray           # (T, S, S, 3) uint8: the images the policy saw
    t_s: np.ndarray              # (T,) seconds since reset
    phase: np.ndarray            # (T,) int phase label
    ratios: np.ndarray           # (T, 3) eq. (modal_ratio), columns in MODALITIES order
    zeta: np.ndarray | None      # (T, N_patch) effective patch weights, None for concat
    heat: np.ndarray | None      # (T, h, w) eq. (heatmap), None for concat
    fusion: str = "sota"
    note: str = ""               # what the ratios mean for this fusion (concat caveat)
    gate: np.ndarray | None = None  # (T, 3) the softmax gate w_gate (sota / ca), for contrast
    task: str = "peg"            # whose phase names the labels are

    def __post_init__(self):
        T = len(self.frames)
        for name in ("t_s", "phase", "ratios"):
            if len(getattr(self, name)) != T:
                raise ExplainError(f"Explanation.{name} has {len(getattr(self, name))} rows, frames {T}")
        if self.ratios.shape[1:] != (len(MODALITIES),):
            raise ExplainError(f"Explanation.ratios must be (T, 3), got {self.ratios.shape}")


def heatmap_grid(zeta, w_vision, grid_hw):
    """eq. (heatmap) reshaped onto the patch grid.

    zeta (N, N_patch) >= 0, w_vision (N,), grid_hw = (h, w) with h * w = N_patch.
    Patch p sits at row p // w, column p % w: the row-major flattening of the encoder's
    (h, w) feature map into N_patch tokens. Returns (N, h, w); each map sums to w_vision.
    """
    zeta = np.asarray(zeta, dtype=np.float64)
    h, w = grid_hw
    if zeta.shape[-1] != h * w:
        raise ExplainError(f"zeta has {zeta.shape[-1]} patches, grid {h}x{w} needs {h * w}")
    total = zeta.sum(-1, keepdims=True)
    zeta_n = zeta / np.maximum(total, 1e-12)
    heat = np.asarray(w_vision, dtype=np.float64)[..., None] * zeta_n
    return heat.reshape(zeta.shape[:-1] + (h, w))


# ---- phases ------------------------------------------------------------------------
def phase_segments(phase):
    """[(phase, start, end_exclusive), ...] runs of equal labels, in time order."""
    phase = np.asarray(phase)
    segs, start = [], 0
    for k in range(1, len(phase) + 1):
        if k == len(phase) or phase[k] != phase[start]:
            segs.append((int(phase[start]), start, k))
            start = k
    return segs


def representative_frames(phase, phases=EXPLAINED_PHASES):
    """{phase: frame index}: the middle frame of each phase's longest segment. A phase
    that never occurs is left out (e.g. an episode whose peg slid in without a search).
    If none of `phases` occurs, the middle frame of the episode stands in."""
    best = {}
    for p, s, e in phase_segments(phase):
        if p in phases and (p not in best or e - s > best[p][1] - best[p][0]):
            best[p] = (s, e)
    reps = {p: (s + e - 1) // 2 for p, (s, e) in sorted(best.items())}
    if not reps and len(phase):
        mid = (len(phase) - 1) // 2
        reps = {int(phase[mid]): mid}
    return reps


def zeta_contrast(zeta):
    """(max - min) / mean of each frame's patch weights: 0 for a uniform zeta. (T,)"""
    zeta = np.asarray(zeta, np.float64)
    return (zeta.max(-1) - zeta.min(-1)) / np.maximum(zeta.mean(-1), 1e-12)


def phase_stats(ratios, phase, zeta=None, task=None):
    """Per phase present: frame count and mean / std / median / p10 / p90 of each ratio
    (fractions in [0, 1]); with zeta, also the mean zeta_contrast. Keys are phase names."""
    ratios, phase = np.asarray(ratios, np.float64), np.asarray(phase)
    contrast = zeta_contrast(zeta) if zeta is not None else None
    out = {}
    for p in sorted(set(phase.tolist())):
        r = ratios[phase == p]
        out[phase_name(p, task)] = {
            "phase": int(p), "frames": int(len(r)),
            **{m: {"mean": float(r[:, i].mean()), "std": float(r[:, i].std()),
                   "median": float(np.median(r[:, i])),
                   "p10": float(np.percentile(r[:, i], 10)),
                   "p90": float(np.percentile(r[:, i], 90))}
               for i, m in enumerate(MODALITIES)}}
        if contrast is not None:
            out[phase_name(p, task)]["zeta_contrast"] = float(contrast[phase == p].mean())
    return out


# ---- outputs: ratios.csv, phases.json (figures, tables, video: tools/) ----------------
def write_ratios_csv(path, expl: Explanation):
    """One row per frame. w_* are the eq. (modal_ratio) fractions (sum 1); heat_* describe
    the heatmap's peak cell; gate_* the frame-wise softmax gate, which the paper notes does
    not isolate raw-modality contributions (written for contrast). Empty for concat."""
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["step", "t_s", "phase", "phase_name", "w_force", "w_pose", "w_vision",
                 "heat_max", "heat_peak_row", "heat_peak_col", "gate_force", "gate_pose",
                 "gate_vision"])
    for k in range(len(expl.frames)):
        row = [k, f"{expl.t_s[k]:.3f}", int(expl.phase[k]), phase_name(expl.phase[k], expl.task)]
        row += [f"{v:.6f}" for v in expl.ratios[k]]
        if expl.heat is not None:
            hk = expl.heat[k]
            i, j = np.unravel_index(int(np.argmax(hk)), hk.shape)
            row += [f"{hk.max():.6f}", int(i), int(j)]
        else:
            row += ["", "", ""]
        row += ([f"{v:.6f}" for v in expl.gate[k]] if expl.gate is not None else ["", "", ""])
        wr.writerow(row)
    atomic_write(path, buf.getvalue())


def write_phases(out_dir, stats, info, task="peg"):
    """phases.json (the per-phase statistics with the paper's numbers) and phases.md."""
    from lib.report import phases_markdown
    doc = {"info": info, "modalities": list(MODALITIES), "phases": stats,
           f"paper_{task}_pct": paper_pct(task)}
    atomic_write(os.path.join(out_dir, "phases.json"), json.dumps(doc, indent=2) + "\n")
    atomic_write(os.path.join(out_dir, "phases.md"), phases_markdown(stats, info))


def write_outputs(expl: Explanation, out_dir, info=None, video=True, fps=None,
                  mode="nearest"):
    """Writes every output of this stage into out_dir; returns {name: path}. fps of the
    video: default CONTROL_HZ (one frame per control step)."""
    from lib import report
    from lib.video import VideoError, write_overlay_video
    os.makedirs(out_dir, exist_ok=True)
    info = dict(info or {})
    info.setdefault("fusion", expl.fusion)
    info.setdefault("frames", int(len(expl.frames)))
    if expl.note:
        info.setdefault("note", expl.note)
    reps = representative_frames(expl.phase)
    info["representative_frames"] = {phase_name(p, expl.task): int(k) for p, k in reps.items()}
    stats = phase_stats(expl.ratios, expl.phase, expl.zeta, expl.task)
    paths = {n: os.path.join(out_dir, n) for n in
             ("ratios.csv", "phases.json", "phases.md", "explain.png", "ratios_time.png")}
    write_ratios_csv(paths["ratios.csv"], expl)
    write_phases(out_dir, stats, info, expl.task)
    save_figure(report.make_explain_figure(expl, reps, stats, mode), paths["explain.png"],
                bbox_inches="tight")
    save_figure(report.make_timeseries_figure(expl, reps), paths["ratios_time.png"],
                bbox_inches="tight")
    if video:
        try:
            path = write_overlay_video(os.path.join(out_dir, "overlay.webm"), expl, fps,
                                       mode=mode)
        except VideoError as e:
            raise ExplainError(str(e))
        paths[os.path.basename(path)] = path
    return paths


# ---- replay: the policy's signals for every step of an episode ---------------------
def episode_inputs(arrays, image_size, T_w, extra=()):
    """Per-step inputs exactly as training builds them (02_preprocess is their one home):
    frames (T, S, S, 3) uint8 (centre crop + resize), raw force (T, 9) and pose (T, 10)
    features as float32 (the dataset's dtype; wider with extras), and obs_idx (T, T_w): the steps observed
    by the window ending at each step (02_preprocess.window_steps: steps before 1 repeat
    step 1; at step 0 no increment exists yet and the window repeats step 0, a window no
    training pair contains; its row is explained all the same)."""
    for k in ("rgb", "wrench", "gripper_force", "tcp_pos", "tcp_quat", "gripper_pos"):
        if k not in arrays:
            raise ExplainError(f"episode lacks array '{k}'")
    T = len(arrays["rgb"])
    if T < 1:
        raise ExplainError("episode has no steps")
    frames = np.stack([pre.preprocess_image(np.asarray(f), int(image_size)) for f in arrays["rgb"]])
    force = pre.force_features(arrays["wrench"], arrays["gripper_force"],
                               tuple(extra)).astype(np.float32)
    pose = pre.pose_features(arrays["tcp_pos"], arrays["tcp_quat"], arrays["gripper_pos"],
                             tuple(extra)).astype(np.float32)
    obs_idx = np.stack([pre.window_steps(k, int(T_w)) for k in range(T)]).astype(np.int64)
    return frames, force, pose, obs_idx


def _concat_block_dims(policy):
    """Widths of [z_vis; z_force; o_pose] in the concat Z_fused (Sec. VI-A)."""
    cfg = policy.cfg
    d_vis = int(cfg.d_vis)
    d_pose = int(cfg.d_pose)
    d_force = int(policy.d_fused) - d_vis - d_pose
    return d_vis, d_force, d_pose


CONCAT_NOTE = ("concat has no tokens and no patch weights: no heatmap. Its ratios apply "
               "eq. (modal_ratio) to the concatenated frame feature [z_vis; z_force; o_pose]: "
               "zeroing a block moves it by that block's norm, so w_m = ||z_m|| / sum ||z_m'||, "
               "a norm share that ignores how the UNet uses each block and grows with the "
               "block's width (it is not an influence measure).")


def explain_steps(policy, normalizer, frames, force, pose, obs_idx, batch_size=64, progress=False):
    """The signals of every step, from the window ending there, at its newest frame.

    frames (N, S, S, 3) uint8, force (N, 9), pose (N, 10) raw per-step features, obs_idx
    (T, T_w) rows of them. Each distinct frame is encoded once, then gathered into
    (B, T_w, N_patch, d_model) windows, as in training. The checkpoint's mask is applied
    inside the policy. Returns dict(ratios (T, 3) in MODALITIES order, zeta (T, N_patch),
    heat (T, h, w), gate (T, 3)); zeta / heat / gate are None for concat."""
    obs_idx = np.asarray(obs_idx, np.int64)
    T = len(obs_idx)
    f32 = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    o_force_all = f32(normalizer.normalize("force", np.asarray(force, np.float32)))
    o_pose_all = f32(normalizer.normalize("pose", np.asarray(pose, np.float32)))
    fusion = policy.fusion
    out = {"ratios": np.zeros((T, 3)), "zeta": None, "heat": None, "gate": None}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(frames) + T, desc="explain", dynamic_ncols=True, mininterval=1.0)
    was_training = policy.training
    policy.eval()
    with torch.no_grad():
        Z_all = []
        for a in range(0, len(frames), batch_size):
            Z_all.append(policy.encode_frames(sota.frames_to_tensor(frames[a:a + batch_size])))
            if bar is not None:
                bar.update(min(batch_size, len(frames) - a))
        Z_all = torch.cat(Z_all)                                        # (N, N_patch, d)
        zetas, heats, gates = [], [], []
        for a in range(0, T, batch_size):
            idx = torch.from_numpy(obs_idx[a:a + batch_size])           # (B, T_w)
            Z_img = Z_all[idx]                                          # (B, T_w, N_patch, d)
            o_force, o_pose = o_force_all[idx], o_pose_all[idx]         # (B, T_w, 9 / 10)
            if fusion == "concat":
                Z_fused, _ = policy.fuse(Z_img, o_force, o_pose)        # (B, T_w, d_cat)
                d_vis, d_force, _ = _concat_block_dims(policy)
                z = Z_fused[:, -1].double()
                norms = torch.stack([z[:, d_vis:d_vis + d_force].norm(dim=-1),   # force
                                     z[:, d_vis + d_force:].norm(dim=-1),        # pose
                                     z[:, :d_vis].norm(dim=-1)], -1)             # vision
                r = norms / norms.sum(-1, keepdim=True).clamp_min(1e-12)
            else:
                ratios_w = policy.modal_ratios(Z_img, o_force, o_pose)  # (B, T_w, 3) eq. (modal_ratio)
                _, aux = policy.fuse(Z_img, o_force, o_pose)
                heat_w = policy.heatmap(Z_img, o_force, o_pose, ratios=ratios_w)  # eq. (heatmap)
                r = ratios_w[:, -1]
                zetas.append(aux["zeta"][:, -1].double().numpy())
                gates.append(aux["gate"][:, -1].double().numpy())
                heats.append(heat_w[:, -1].double().numpy())
            out["ratios"][a:a + len(idx)] = r.double().numpy()
            if bar is not None:
                bar.update(len(idx))
    policy.train(was_training)
    if bar is not None:
        bar.close()
    if fusion != "concat":
        out["zeta"], out["heat"], out["gate"] = (np.concatenate(zetas), np.concatenate(heats),
                                                 np.concatenate(gates))
    return out


def explain_episode(policy, normalizer, arrays, image_size=None, batch_size=64, progress=False,
                    task=None):
    """Replays one episode (01_collect format) of `task` (default the peg) through the
    policy -> Explanation."""
    image_size = int(image_size or policy.cfg.image_size)
    frames, force, pose, obs_idx = episode_inputs(arrays, image_size, policy.cfg.T_w,
                                                  policy.cfg.extra)
    sig = explain_steps(policy, normalizer, frames, force, pose, obs_idx, batch_size, progress)
    T = len(frames)
    phase = np.asarray(arrays["phase"], np.int64) if "phase" in arrays else np.zeros(T, np.int64)
    if "t" in arrays:
        t_s = np.asarray(arrays["t"], np.float64)
    else:
        t_s = np.arange(T) / C.CONTROL_HZ
    expl = Explanation(frames=frames, t_s=t_s, phase=phase, ratios=sig["ratios"],
                       zeta=sig["zeta"], heat=sig["heat"], fusion=policy.fusion,
                       note=CONCAT_NOTE if policy.fusion == "concat" else "",
                       gate=sig["gate"], task=task or "peg")
    return expl


# ---- live: one closed-loop rollout, explained ----------------------------------------
class RecordingEnv:
    """Wraps a 01_collect Env and keeps every observation that reset() and step() return,
    so that 04_rollout.rollout_episode can run unchanged and we explain what it saw."""

    OBS_KEYS = ("rgb", "wrench", "gripper_force", "tcp_pos", "tcp_quat", "gripper_pos", "t", "phase")

    def __init__(self, env):
        self._env = env
        self.observations = []

    def _keep(self, obs):
        self.observations.append({k: np.array(obs[k], copy=True) for k in self.OBS_KEYS if k in obs})
        return obs

    def reset(self, *a, **kw):
        self.observations = []
        return self._keep(self._env.reset(*a, **kw))

    def step(self, *a, **kw):
        return self._keep(self._env.step(*a, **kw))

    def __getattr__(self, name):
        return getattr(self._env, name)

    def arrays(self):
        """The recorded observations as per-step arrays (the obs part of an episode file)."""
        if not self.observations:
            raise ExplainError("the rollout recorded no observations")
        return {k: np.stack([o[k] for o in self.observations])
                for k in self.OBS_KEYS if k in self.observations[0]}


def run_live(policy, normalizer, ckpt, seed, n_infer, n_action, timeout_s, perturb=()):
    """One rollout with 04_rollout.rollout_episode; returns (arrays, result dict)."""
    ro = import_stage("04_rollout")
    task = ckpt.get("task") or "peg"
    env = C.make_env(task=task, seed=int(seed),
                     image_size=int(ckpt.get("image_size") or policy.cfg.image_size),
                     perturb=tuple(perturb), timeout_s=float(timeout_s))
    rec = RecordingEnv(env)
    try:
        result = ro.rollout_episode(policy, normalizer, ckpt, int(seed), int(n_infer),
                                    int(n_action), float(timeout_s), perturb=tuple(perturb),
                                    env=rec)
    finally:
        env.close()
    return rec.arrays(), result


# ---- CLI ---------------------------------------------------------------------------
def build_parser():
    ap = argparse.ArgumentParser(
        description="OT heatmaps (eq. heatmap) and leave-one-out modal influence ratios "
                    "(eq. modal_ratio) of a trained policy, frame by frame and by phase.")
    ap.add_argument("--ckpt", required=True, help="03_train checkpoint (RUN/ckpt.pt or RUN)")
    ap.add_argument("--episode", help="episode file (01_collect format) to replay; ideally a "
                                      "validation episode (02_preprocess meta 'val_episodes')")
    ap.add_argument("--live", action="store_true",
                    help="instead of --episode, run one closed-loop rollout (04_rollout) and "
                         "explain the observations the policy saw")
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--seed", type=int, default=1000,
                    help="--live: scene seed (held-out seeds start at 1000)")
    ap.add_argument("--n-infer", type=int, default=None,
                    help="--live: DDIM steps N_infer per decision (default: the config's)")
    ap.add_argument("--n-action", type=int, default=None,
                    help="--live: actions executed per chunk (default: 04_rollout's)")
    ap.add_argument("--timeout-s", type=float, default=None,
                    help="--live: episode timeout in s (default: 01_collect.TIMEOUT_S)")
    ap.add_argument("--perturb", default="",
                    help="--live: comma list of visual perturbations (light,distractor,occlusion)")
    ap.add_argument("--raw-weights", action="store_true",
                    help="use the raw training weights instead of the EMA weights")
    ap.add_argument("--upsample", choices=("nearest", "bilinear"), default="nearest",
                    help="heatmap upsampling for the overlays: nearest shows the patch cells")
    ap.add_argument("--batch-size", type=int, default=64, help="windows per fusion pass")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all)")
    ap.add_argument("--no-video", action="store_true", help="skip the overlay video")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def episode_split(episode_path, ckpt):
    """'train' or 'val' when the checkpoint's dataset (ckpt info 'data') lists the episode,
    else 'unknown'. The paper replays a held-out demonstration: a training episode shows
    what the policy memorised."""
    data = (ckpt.get("info") or {}).get("data")
    if not data or not os.path.isfile(data):
        return "unknown"
    try:
        meta = pre.dataset_meta(data)
    except pre.PreprocessError:
        return "unknown"
    name = os.path.basename(os.path.abspath(episode_path))
    for split in ("train", "val"):
        if name in {os.path.basename(str(x)) for x in meta.get(f"{split}_episodes", [])}:
            return split
    return "unknown"


def run(args):
    if args.live == bool(args.episode):
        raise ExplainError("give exactly one of --episode PATH or --live")
    if args.batch_size < 1:
        raise ExplainError(f"--batch-size {args.batch_size}: must be >= 1")
    problem = out_dir_problem(args.out)   # before the explanation runs, not after it
    if problem:
        raise ExplainError(f"--out {args.out}: {problem}")
    if args.threads:
        torch.set_num_threads(int(args.threads))
    try:
        policy, normalizer, ckpt = load_policy(args.ckpt, device="cpu", use_ema=not args.raw_weights)
    except CheckpointError as e:
        raise ExplainError(f"--ckpt: {e}")
    info = {"ckpt": args.ckpt, "fusion": policy.fusion, "mask": list(policy.mask),
            "task": ckpt.get("task"), "train_step": int(ckpt.get("step", -1)),
            "weights": "raw" if args.raw_weights else "ema"}
    if args.live:
        ro = import_stage("04_rollout")
        perturb = tuple(x for x in args.perturb.split(",") if x)
        bad = [x for x in perturb if x not in C.PERTURBATIONS]
        if bad:
            raise ExplainError(f"--perturb {bad[0]!r}: not one of {', '.join(C.PERTURBATIONS)}")
        n_infer = args.n_infer or policy.cfg.N_infer
        n_action = args.n_action or ro.task_n_action(ckpt["task"])
        timeout_s = args.timeout_s if args.timeout_s is not None else C.TIMEOUT_S
        try:
            arrays, result = run_live(policy, normalizer, ckpt, args.seed, n_infer, n_action,
                                      timeout_s, perturb)
        except ro.RolloutError as e:
            raise ExplainError(f"--live: {e}")
        info.update(episode=f"live rollout, seed {args.seed}", perturb=list(perturb),
                    rollout={k: v for k, v in result.items() if k != "frames"})
        print(f"rollout: {result['reason']} after {result['time_s']:.1f} s, "
              f"{result['steps']} steps, max force {result['max_force_n']:.2f} N")
    else:
        if not os.path.exists(args.episode):
            raise ExplainError(f"--episode {args.episode}: no such file")
        try:
            arrays, meta = pre.read_episode(args.episode)
        except pre.PreprocessError as e:
            raise ExplainError(f"--episode: {e}")
        info.update(episode=args.episode, episode_meta={k: meta.get(k) for k in
                    ("task", "seed", "success", "clearance_m", "image_size") if k in meta})
        info["episode_split"] = episode_split(args.episode, ckpt)
        if info["episode_split"] == "train":
            print(f"note: {os.path.basename(args.episode)} is in the checkpoint's training "
                  f"split; the paper explains a held-out demonstration", file=sys.stderr)
        if ckpt.get("task") and meta.get("task") and meta["task"] != ckpt["task"]:
            print(f"warning: --episode is a '{meta['task']}' episode, the checkpoint was "
                  f"trained on '{ckpt['task']}'", file=sys.stderr)
    expl = explain_episode(policy, normalizer, arrays, ckpt.get("image_size"),
                           args.batch_size, progress=not args.no_progress,
                           task=ckpt.get("task") or "peg")
    if policy.fusion == "concat":
        print(f"note: {CONCAT_NOTE}", file=sys.stderr)
    os.makedirs(args.out, exist_ok=True)
    if args.live:
        atomic_savez(os.path.join(args.out, "live_observations.npz"), **arrays)
    paths = write_outputs(expl, args.out, info, video=not args.no_video, mode=args.upsample)
    stats = phase_stats(expl.ratios, expl.phase, task=expl.task)
    print(f"{len(expl.frames)} frames explained ({policy.fusion}); mean share by phase (%):")
    print(f"  {'phase':10s} {'frames':>6s} " + " ".join(f"{m:>7s}" for m in MODALITIES))
    for name, s in stats.items():
        print(f"  {name:10s} {s['frames']:6d} " +
              " ".join(f"{100 * s[m]['mean']:7.1f}" for m in MODALITIES))
    print("wrote " + ", ".join(sorted(paths)) + f" in {args.out}")
    return paths


def main(argv=None):
    return run_command(build_parser, run, ExplainError, argv)


if __name__ == "__main__":
    sys.exit(main())
