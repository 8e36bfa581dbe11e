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
  overlay.mp4       RGB | heatmap overlay | ratio bars, frame by frame (mp4v)

Run (after 03_train):
  .venv/bin/python 05_explain.py --ckpt runs/peg_sota/ckpt.pt \
      --episode data/peg/episode_00007.npz --out runs/peg_sota/explain
  .venv/bin/python 05_explain.py --ckpt runs/peg_sota/ckpt.pt --live --seed 1000 \
      --out runs/peg_sota/explain_live
Expected: a few seconds for a 150-step episode with the quick preset on a 2-core CPU
(one encoder pass per frame, four fusion passes per window), plus the rollout with --live.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import io
import json
import os
import sys

import numpy as np

# ---- config ------------------------------------------------------------------------
# Order of the three tokens of the frame-wise fusion, as in eq. (modal_ratio). The third
# token is z_sota (or z_ca for the cross-attention baseline): we call its share "vision".
MODALITIES = ("force", "pose", "vision")
PHASE_NAMES_FALLBACK = ("approach", "search", "insertion", "done")
EXPLAINED_PHASES = (0, 1, 2)          # the three columns of Fig. peg_explain
CONTROL_HZ_FALLBACK = 10

# The paper's peg numbers (Sec. VII-B, Fig. peg_explain), in percent. The text gives
# vision for all three phases; the pose and force of "after contact" (45.2 / 36.1) sum to
# 100 with the insertion vision share (18.7), so we read them as the insertion phase. The
# search phase's pose / force are not given.
PAPER_PEG_PCT = {
    "approach": {"force": 28.2, "pose": 33.0, "vision": 38.8},
    "search": {"force": None, "pose": None, "vision": 24.5},
    "insertion": {"force": 36.1, "pose": 45.2, "vision": 18.7},
}

HEATMAP_CMAP = "jet"                  # matplotlib colour map of the overlay
OVERLAY_ALPHA = 0.45                  # weight of the colour map over the RGB
VIDEO_PANEL_PX = 240                  # each panel of the mp4 is upscaled to this size
MODALITY_COLOURS = {"force": "#d62728", "pose": "#1f77b4", "vision": "#2ca02c"}
PHASE_COLOURS = ("#dddddd", "#ffe08a", "#a6d8f0", "#c8e6a0")


class ExplainError(Exception):
    """Bad input for this stage; main() prints it as one line and exits non-zero."""


def _stage(name):
    """Import a sibling stage (file names start with a digit)."""
    try:
        return importlib.import_module(name)
    except ImportError as e:  # pragma: no cover - only when a stage is missing
        raise ExplainError(f"cannot import {name}.py ({e})") from e


def phase_names():
    try:
        return tuple(_stage("01_collect").PHASES)
    except ExplainError:
        return PHASE_NAMES_FALLBACK


def phase_name(p):
    names = phase_names()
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


def upsample_heatmap(heat, size_px, mode="nearest"):
    """(h, w) -> (size_px, size_px). 'nearest' keeps the patch cells as squares: cell
    (i, j) covers rows [i*S/h, (i+1)*S/h) and columns [j*S/w, (j+1)*S/w) of the image,
    the cell's share of the encoder's input. 'bilinear' is smoother, for display."""
    import cv2
    interp = {"nearest": cv2.INTER_NEAREST, "bilinear": cv2.INTER_LINEAR}[mode]
    return cv2.resize(np.asarray(heat, np.float32), (size_px, size_px), interpolation=interp)


def overlay_heatmap(rgb, heat, vmax, alpha=OVERLAY_ALPHA, cmap=HEATMAP_CMAP, mode="nearest"):
    """RGB (S, S, 3) uint8 blended with the colour-mapped heatmap (h, w); the colour scale
    is [0, vmax], shared across an episode so that the w_vision scaling stays visible."""
    import matplotlib
    up = upsample_heatmap(heat, rgb.shape[0], mode) / max(float(vmax), 1e-12)
    colour = matplotlib.colormaps[cmap](np.clip(up, 0.0, 1.0))[..., :3] * 255.0
    out = (1.0 - alpha) * rgb.astype(np.float64) + alpha * colour
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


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


def phase_stats(ratios, phase):
    """Per phase present: frame count and mean / std / median / p10 / p90 of each ratio
    (fractions in [0, 1]). Keys are phase names."""
    ratios, phase = np.asarray(ratios, np.float64), np.asarray(phase)
    out = {}
    for p in sorted(set(phase.tolist())):
        r = ratios[phase == p]
        out[phase_name(p)] = {
            "phase": int(p), "frames": int(len(r)),
            **{m: {"mean": float(r[:, i].mean()), "std": float(r[:, i].std()),
                   "median": float(np.median(r[:, i])),
                   "p10": float(np.percentile(r[:, i], 10)),
                   "p90": float(np.percentile(r[:, i], 90))}
               for i, m in enumerate(MODALITIES)}}
    return out


# ---- atomic writers ----------------------------------------------------------------
def _atomic_bytes(path, data: bytes):
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _atomic_text(path, text: str):
    _atomic_bytes(path, text.encode("utf-8"))


def write_ratios_csv(path, expl: Explanation):
    """One row per frame. w_* are fractions summing to 1; heat_* describe the heatmap's
    peak cell (empty for concat)."""
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["step", "t_s", "phase", "phase_name", "w_force", "w_pose", "w_vision",
                 "heat_max", "heat_peak_row", "heat_peak_col"])
    for k in range(len(expl.frames)):
        row = [k, f"{expl.t_s[k]:.3f}", int(expl.phase[k]), phase_name(expl.phase[k])]
        row += [f"{v:.6f}" for v in expl.ratios[k]]
        if expl.heat is not None:
            hk = expl.heat[k]
            i, j = np.unravel_index(int(np.argmax(hk)), hk.shape)
            row += [f"{hk.max():.6f}", int(i), int(j)]
        else:
            row += ["", "", ""]
        wr.writerow(row)
    _atomic_text(path, buf.getvalue())


def _fmt_pct(x):
    return "-" if x is None else f"{x:.1f}"


def phases_markdown(stats, info):
    """phases.md: our per-phase mean (std) in percent next to the paper's peg numbers."""
    lines = [f"# Modal influence ratios by phase ({info.get('fusion', '?')})", ""]
    for key in ("ckpt", "episode", "task", "frames", "mask"):
        if key in info:
            lines.append(f"- {key}: {info[key]}")
    if info.get("note"):
        lines += ["", f"Note: {info['note']}"]
    lines += ["", "Shares in percent of eq. (modal_ratio): ours = mean (std) over the phase's "
              "frames; paper = Sec. VII-B, Fig. peg_explain (peg-in-hole, real robot).", "",
              "| phase | frames | force ours | force paper | pose ours | pose paper "
              "| vision ours | vision paper |",
              "|---|---|---|---|---|---|---|---|"]
    for name, s in stats.items():
        paper = PAPER_PEG_PCT.get(name, {})
        cells = [name, str(s["frames"])]
        for m in MODALITIES:
            cells.append(f"{100 * s[m]['mean']:.1f} ({100 * s[m]['std']:.1f})")
            cells.append(_fmt_pct(paper.get(m)) if name in PAPER_PEG_PCT else "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    missing = [p for p in PAPER_PEG_PCT if p not in stats]
    if missing:
        lines += ["", f"Phases absent from this episode: {', '.join(missing)}."]
    lines += ["", "The paper reports vision for search but not its pose / force split; its "
              "'after contact' pose 45.2% and force 36.1% are read as the insertion phase "
              "(they sum to 100 with the insertion vision share 18.7%).", ""]
    return "\n".join(lines)


def write_phases(out_dir, stats, info):
    doc = {"info": info, "modalities": list(MODALITIES), "phases": stats,
           "paper_peg_pct": PAPER_PEG_PCT}
    _atomic_text(os.path.join(out_dir, "phases.json"), json.dumps(doc, indent=2) + "\n")
    _atomic_text(os.path.join(out_dir, "phases.md"), phases_markdown(stats, info))


# ---- figures -----------------------------------------------------------------------
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _savefig(fig, path):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    _atomic_bytes(path, buf.getvalue())


def panel_axes(fig):
    """The figure's panels (colour bars excluded)."""
    return [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]


def _draw_bars(ax, ratios_k, stats_p=None):
    x = np.arange(len(MODALITIES))
    ax.bar(x, 100 * np.asarray(ratios_k), color=[MODALITY_COLOURS[m] for m in MODALITIES])
    for xi, v in zip(x, ratios_k):
        ax.text(xi, 100 * v + 2, f"{100 * v:.1f}", ha="center", fontsize=7)
    if stats_p is not None:  # the phase's mean and std as a black tick with error bar
        ax.errorbar(x, [100 * stats_p[m]["mean"] for m in MODALITIES],
                    yerr=[100 * stats_p[m]["std"] for m in MODALITIES],
                    fmt="_", color="k", ms=14, capsize=3, label="phase mean (std)")
    ax.set_xticks(x, MODALITIES, fontsize=7)
    ax.set_ylim(0, 100)
    ax.tick_params(labelsize=7)


def make_explain_figure(expl: Explanation, reps=None, stats=None, mode="nearest"):
    """Like Fig. peg_explain: one column per representative frame; rows RGB, heatmap
    overlay (not for concat) and the frame's ratios as bars (with the phase's mean and
    std). Returns the matplotlib figure: 3 (concat: 2) panels per column."""
    plt = _plt()
    reps = representative_frames(expl.phase) if reps is None else reps
    stats = phase_stats(expl.ratios, expl.phase) if stats is None else stats
    cols = list(reps.items())
    rows = 3 if expl.heat is not None else 2
    fig, axes = plt.subplots(rows, len(cols), figsize=(2.4 * len(cols) + 0.6, 2.3 * rows),
                             squeeze=False)
    vmax = float(expl.heat.max()) if expl.heat is not None else 1.0
    for c, (p, k) in enumerate(cols):
        ax = axes[0, c]
        ax.imshow(expl.frames[k])
        ax.set_title(f"{phase_name(p)}\nstep {k}, t={expl.t_s[k]:.1f} s", fontsize=8)
        ax.axis("off")
        if expl.heat is not None:
            ax = axes[1, c]
            ax.imshow(overlay_heatmap(expl.frames[k], expl.heat[k], vmax, mode=mode))
            ax.set_title(f"eq. (heatmap), peak {expl.heat[k].max():.3f}", fontsize=7)
            ax.axis("off")
        _draw_bars(axes[rows - 1, c], expl.ratios[k], stats.get(phase_name(p)))
        if c == 0:
            axes[rows - 1, c].set_ylabel("share (%)", fontsize=7)
    if expl.heat is not None:
        import matplotlib
        sm = matplotlib.cm.ScalarMappable(cmap=HEATMAP_CMAP,
                                          norm=matplotlib.colors.Normalize(0.0, vmax))
        fig.colorbar(sm, ax=list(axes[1]), fraction=0.04, pad=0.02)
    fig.suptitle(f"{expl.fusion}: OT heatmap and modal influence ratios by phase", fontsize=9)
    return fig


def make_timeseries_figure(expl: Explanation, reps=None):
    """The three ratios over the episode (percent), phases shaded, the representative
    frames marked."""
    plt = _plt()
    reps = representative_frames(expl.phase) if reps is None else reps
    fig, ax = plt.subplots(figsize=(8, 3))
    t = expl.t_s
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0 / CONTROL_HZ_FALLBACK
    shaded = set()
    for p, s, e in phase_segments(expl.phase):
        lab = phase_name(p) if p not in shaded else None
        shaded.add(p)
        ax.axvspan(t[s] - dt / 2, t[e - 1] + dt / 2,
                   color=PHASE_COLOURS[p % len(PHASE_COLOURS)], alpha=0.6, lw=0, label=lab)
    for i, m in enumerate(MODALITIES):
        ax.plot(t, 100 * expl.ratios[:, i], color=MODALITY_COLOURS[m], lw=1.2, label=m)
    for k in reps.values():
        ax.axvline(t[k], color="k", lw=0.6, ls=":")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("eq. (modal_ratio) share (%)")
    ax.set_ylim(0, 100)
    ax.set_xlim(t[0] - dt / 2, t[-1] + dt / 2)
    ax.legend(fontsize=7, ncol=7, loc="upper center", bbox_to_anchor=(0.5, 1.18), frameon=False)
    ax.set_title(f"{expl.fusion}" + (" (norm shares, see phases.md)" if expl.fusion == "concat" else ""),
                 fontsize=8, loc="left")
    return fig


# ---- video -------------------------------------------------------------------------
def _bar_panel(ratios_k, size_px):
    """A size_px x size_px BGR panel with the three ratios as horizontal bars."""
    import cv2
    panel = np.full((size_px, size_px, 3), 255, np.uint8)
    h = size_px // (len(MODALITIES) + 1)
    for i, (m, v) in enumerate(zip(MODALITIES, ratios_k)):
        y = h // 2 + i * h + h // 3
        rgb = tuple(int(MODALITY_COLOURS[m][j:j + 2], 16) for j in (1, 3, 5))
        x1 = 70 + int((size_px - 80) * float(v))
        cv2.rectangle(panel, (70, y), (x1, y + h // 2), rgb[::-1], -1)
        cv2.putText(panel, m, (4, y + h // 2 - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.putText(panel, f"{100 * v:.1f}%", (74, y - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    return panel


def video_frames(expl: Explanation, size_px=VIDEO_PANEL_PX, mode="nearest"):
    """Yields BGR frames: RGB | heatmap overlay (not for concat) | ratio bars, with the
    time and phase written on the first panel."""
    import cv2
    vmax = float(expl.heat.max()) if expl.heat is not None else 1.0
    for k in range(len(expl.frames)):
        rgb = expl.frames[k]
        panels = [rgb]
        if expl.heat is not None:
            panels.append(overlay_heatmap(rgb, expl.heat[k], vmax, mode=mode))
        panels = [cv2.resize(pn, (size_px, size_px), interpolation=cv2.INTER_NEAREST)[..., ::-1]
                  for pn in panels]
        panels.append(_bar_panel(expl.ratios[k], size_px))
        frame = np.ascontiguousarray(np.concatenate(panels, axis=1))
        cv2.putText(frame, f"t={expl.t_s[k]:.1f}s {phase_name(expl.phase[k])}", (4, 16),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        yield frame


def write_video(path, expl: Explanation, fps, size_px=VIDEO_PANEL_PX, mode="nearest"):
    """mp4 (mp4v codec) of video_frames, written to a temporary name then renamed
    (the container is chosen by the extension, hence NAME.tmp.mp4)."""
    import cv2
    tmp = path[:-4] + ".tmp.mp4" if path.endswith(".mp4") else path + ".tmp.mp4"
    writer = None
    try:
        for frame in video_frames(expl, size_px, mode):
            if writer is None:
                writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps),
                                         (frame.shape[1], frame.shape[0]))
                if not writer.isOpened():
                    raise ExplainError(f"cv2.VideoWriter cannot open {tmp} (mp4v)")
            writer.write(frame)
    finally:
        if writer is not None:
            writer.release()
    os.replace(tmp, path)


# ---- all outputs -------------------------------------------------------------------
def write_outputs(expl: Explanation, out_dir, info=None, video=True, fps=CONTROL_HZ_FALLBACK,
                  mode="nearest"):
    """Writes every output of this stage into out_dir; returns {name: path}."""
    plt = _plt()
    os.makedirs(out_dir, exist_ok=True)
    info = dict(info or {})
    info.setdefault("fusion", expl.fusion)
    info.setdefault("frames", int(len(expl.frames)))
    if expl.note:
        info.setdefault("note", expl.note)
    reps = representative_frames(expl.phase)
    info["representative_frames"] = {phase_name(p): int(k) for p, k in reps.items()}
    stats = phase_stats(expl.ratios, expl.phase)
    paths = {n: os.path.join(out_dir, n) for n in
             ("ratios.csv", "phases.json", "phases.md", "explain.png", "ratios_time.png")}
    write_ratios_csv(paths["ratios.csv"], expl)
    write_phases(out_dir, stats, info)
    fig = make_explain_figure(expl, reps, stats, mode)
    _savefig(fig, paths["explain.png"])
    plt.close(fig)
    fig = make_timeseries_figure(expl, reps)
    _savefig(fig, paths["ratios_time.png"])
    plt.close(fig)
    if video:
        paths["overlay.mp4"] = os.path.join(out_dir, "overlay.mp4")
        write_video(paths["overlay.mp4"], expl, fps, mode=mode)
    return paths
