"""Figures and tables of the chapters, beside them: what each stage draws or tabulates.

The chapters compute; this file draws. Each chapter calls the writer of its outputs
(importing this module only when it writes them), and tools/experiments.py uses the same
writers for its report:

    01_collect    contact_sheet      wrist frames over one episode (contact_sheet.png)
    03_train      loss_curves        training and validation loss (loss.png)
    04_rollout    plot_eval          success rate with its Wilson interval beside the
                                     success-time KDE (eval.png, compare.png; the paper's
                                     Figs. peg_ablation / peg_compare)
                  plot_cutoff        Figs. bcm_cutoff_sel and bcm_cutoff (cutoff.png)
                  write_latency      Table III as latency.md (+ latency.json)
    05_explain    make_explain_figure, make_timeseries_figure  (explain.png, ratios_time.png)
                  phases_markdown    phases.md: our shares next to the paper's
                  overlay_heatmap    eq. (heatmap) blended over the frame (figures, video)

Figures use matplotlib's Agg backend and are written atomically (lib.files.save_figure).
"""
import json
import math
import os
import platform
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                                       # noqa: E402
from lib.files import atomic_write, atomic_write_json, pyplot, save_figure  # noqa: E402

HEATMAP_CMAP = "jet"                  # matplotlib colour map of the overlay
OVERLAY_ALPHA = 0.45                  # weight of the colour map over the RGB
MODALITY_COLOURS = {"force": "#d62728", "pose": "#1f77b4", "vision": "#2ca02c"}
PHASE_COLOURS = ("#dddddd", "#ffe08a", "#a6d8f0", "#c8e6a0")


# The chapters, imported when a writer needs them (04_rollout imports torch, which the
# collection's workers never need).
def _collect():
    return import_stage("01_collect")


def _rollout():
    return import_stage("04_rollout")


def _explain():
    return import_stage("05_explain")


def _fmt(v, spec=".1f"):
    return "-" if v is None else format(v, spec)


# ----------------------------------------------------------------------------- 01_collect
def contact_sheet(arrays, meta, path, n=12):
    """A grid of wrist frames over one episode, with time, phase and |f| under each."""
    plt = pyplot()
    phases = _collect().task_phases(meta.get("task") or "peg")
    T = len(arrays["t"])
    idx = np.unique(np.linspace(0, T - 1, min(n, T)).round().astype(int))
    cols = 6
    rows = int(math.ceil(len(idx) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2 * cols, 2.6 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, k in zip(axes.flat, idx):
        ax.imshow(arrays["rgb"][k], interpolation="nearest")
        fmag = float(np.linalg.norm(arrays["wrench"][k][:3]))
        ax.set_title(f"t={arrays['t'][k]:.1f}s {phases[int(arrays['phase'][k])]}\n|f|={fmag:.1f} N",
                     fontsize=8)
    extra = (f" (clearance {meta['clearance_m'] * 1e3:.2f} mm)" if meta.get("clearance_m")
             else f" ({100 * meta['marks_erased']:.0f}% of the marks erased)"
             if "marks_erased" in meta else "")
    fig.suptitle(f"{meta['task']} seed {meta['seed']}: wrist camera {meta['image_size']} px"
                 f"{extra}", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


# ----------------------------------------------------------------------------- 03_train
def loss_curves(metrics_path, png_path, title=""):
    """metrics.jsonl -> the training loss and the EMA validation loss against the step."""
    rows = []
    with open(metrics_path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except ValueError:
                pass    # a line torn by a killed run: the rest still plots
    if not rows:
        return
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label="train loss")
    val = [(r["step"], r["val_loss"]) for r in rows if r.get("val_loss") is not None]
    if val:
        ax.plot(*zip(*val), "o-", ms=3, label="val loss (EMA, fixed noise)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("eps-prediction MSE, eq. (diff_eps)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, png_path, dpi=110)


# ----------------------------------------------------------------------------- 04_rollout
def kde_bandwidth(x):
    """Scott's rule h = sigma n^(-1/5) (s); a floor keeps one point or ties plottable."""
    x = np.asarray(x, float)
    sigma = float(np.std(x, ddof=1)) if x.size > 1 else 0.0
    return max(sigma * x.size ** (-0.2), 0.25)


def gaussian_kde(x, grid, bandwidth=None):
    """Gaussian kernel density of samples x (s) evaluated on grid (s), in 1/s."""
    x = np.asarray(x, float).ravel()
    grid = np.asarray(grid, float)
    if x.size == 0:
        return np.zeros_like(grid)
    h = kde_bandwidth(x) if bandwidth is None else float(bandwidth)
    u = (grid[:, None] - x[None, :]) / h
    return np.exp(-0.5 * u * u).sum(1) / (x.size * h * math.sqrt(2 * math.pi))


def _density_axis(ax, xlabel):
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density (1/s)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def plot_eval(runs, path, title="", styles=None):
    """Success rate with its Wilson 95% interval (left) and success-only completion-time
    KDE (right), in the style of the paper's Figs. peg_ablation / peg_compare.
    runs: list of (label, records). styles: optional, one dict per run with "color",
    "linestyle" (of its density line) and "group": consecutive runs of one group stand
    together, with a gap before the next group (e.g. one condition, two fusions)."""
    plt = pyplot()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.8), gridspec_kw={"width_ratios": [1, 1.6]})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = styles or [{} for _ in runs]
    t_max = max([r["time_s"] for _, rec in runs for r in rec] + [10.0])
    grid = np.linspace(0.0, t_max * 1.05, 400)
    xs, x = [], 0.0
    for i, st in enumerate(styles):
        if i and st.get("group") is not None and st.get("group") != styles[i - 1].get("group"):
            x += 0.6                                      # the gap between two groups
        xs.append(x)
        x += 1.0
    for i, (label, rec) in enumerate(runs):
        s = _rollout().summarize(rec)
        c = styles[i].get("color", colors[i % len(colors)])
        rate = 100 * s["success_rate"]
        err = [[max(0.0, rate - 100 * s["ci_low"])], [max(0.0, 100 * s["ci_high"] - rate)]]
        ax0.bar(xs[i], rate, color=c, yerr=err, capsize=4)
        # upright counts overflow narrow bars: beyond 6 bars they are written vertically
        ax0.text(xs[i], 2, f"{s['successes']}/{s['n']}", ha="center", va="bottom",
                 rotation=0 if len(runs) <= 6 else 90, fontsize=8 if len(runs) <= 6 else 7,
                 color="white" if rate > 25 else "black")
        times = [r["time_s"] for r in rec if r["success"]]
        if times:
            ax1.plot(grid, gaussian_kde(times, grid), color=c, label=f"{label} (n={len(times)})",
                     linestyle=styles[i].get("linestyle", "-"))
            ax1.plot(times, np.zeros(len(times)), "|", color=c, alpha=0.5)
    ax0.set_xticks(xs)
    # steeper labels when there are many bars, so that neighbours do not overlap
    ax0.set_xticklabels([lab for lab, _ in runs], rotation=20 if len(runs) <= 4 else 45,
                        ha="right", fontsize=8)
    ax0.set_ylim(0, 105)
    ax0.set_ylabel("success rate (%), Wilson 95%")
    _density_axis(ax1, "completion time, successes only (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_cutoff(sel, success, time_s, path):
    """Fig. bcm_cutoff_sel (q-th percentile and success rate against the cutoff) beside
    Fig. bcm_cutoff (total time-to-success density with and without the wrapper)."""
    plt = pyplot()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.8))
    tab = sel["table"]
    t = np.array([r["cutoff_s"] for r in tab])
    p = np.array([np.nan if r["p_s"] is None else r["p_s"] for r in tab])
    rate = np.array([r["success_rate"] for r in tab])
    feas = rate >= sel["min_success"]
    q = f"p{sel['percentile']:g}"
    ax0.plot(t, p, color="0.7", lw=1, label=f"{q}, success < {100 * sel['min_success']:g}%")
    ax0.plot(t, np.where(feas, p, np.nan), color="C0", lw=1.5,
             label=f"{q}, success >= {100 * sel['min_success']:g}%")
    ax0.axvline(sel["cutoff_s"], color="k", ls="--", lw=1,
                label=f"selected t = {sel['cutoff_s']:.1f} s ({q} {_fmt(sel['p_s'])} s)")
    ax0.set_xlabel("cutoff t (s)")
    ax0.set_ylabel("success-only total time (s)")
    ax0b = ax0.twinx()
    ax0b.plot(t, 100 * rate, color="C1", lw=1)
    ax0b.axhline(100 * sel["min_success"], color="C1", ls=":", lw=1)
    ax0b.set_ylabel("success rate (%)", color="C1")
    ax0.legend(fontsize=7, loc="lower right")
    tot = _rollout().simulate_cutoff(success, time_s, sel["cutoff_s"], sel["n_sim"], sel["budget_s"],
                          sel["reset_overhead_s"], sel["seed"])
    tot = tot[~np.isnan(tot)]
    base = np.asarray(time_s, float)[np.asarray(success, bool)]
    grid = np.linspace(0, sel["budget_s"], 500)
    if base.size:
        ax1.plot(grid, gaussian_kde(base, grid), color="C3",
                 label=f"single attempt ({100 * sel['no_cutoff']['success_rate']:.1f}%)")
    if tot.size:
        ax1.plot(grid, gaussian_kde(tot, grid), color="C0",
                 label=f"cutoff {sel['cutoff_s']:.1f} s ({100 * sel['success_rate']:.1f}%)")
    _density_axis(ax1, "total time to success (s)")
    fig.tight_layout()
    save_figure(fig, path)


def machine_description(threads):
    """The CPU, its core count and the torch version and threads: the line under Table III."""
    import torch
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass            # no /proc (not Linux): the CPU stays unnamed
    return {"cpu": cpu, "logical_cpus": os.cpu_count(), "torch_threads": threads,
            "torch": torch.__version__, "device": "cpu", "python": platform.python_version()}


def component_model_ms(comp, n_infer, cached=True):
    """Decision time predicted from time_components (ms)."""
    enc = comp["encode_frame_ms"] if cached else comp["encode_window_ms"]
    return enc + comp["fuse_ms"] + comp["sample_1_ms"] + (n_infer - 1) * comp["ddim_step_ms"]


def write_latency(rows, info, out_dir):
    """latency.json and latency.md (Table III layout: one column per N_infer)."""
    os.makedirs(out_dir, exist_ok=True)
    atomic_write_json(os.path.join(out_dir, "latency.json"), {"rows": rows, **info}, sort_keys=True)
    m = info["machine"]
    head = "| N_infer | " + " | ".join(str(r["n_infer"]) for r in rows) + " |"
    sep = "|---|" + "---:|" * len(rows)

    def line(label, key, fmt):
        return f"| {label} | " + " | ".join(fmt(r[key]) for r in rows) + " |"

    by_n = {r["n_infer"]: {k: (r[f"{k}_ms_median"], r.get(f"{k}_ms_min", math.nan))
                           for k in ("cached", "uncached")} for r in rows}
    deadline = [r["n_infer"] for r in rows if r["cached_ms"] <= 1000.0 / info["control_hz"]]
    text = "\n".join([
        f"Latency of one control decision (batch 1) and first-step z MAE, "
        f"{info['fusion']} policy ({_policy_desc(info)}), {info['image_size']} px, "
        f"{info['n_windows']} validation windows of {info['data']}.",
        f"Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs, torch {m['torch']} "
        f"with {m['torch_threads']} threads, CPU only.",
        "",
        head, sep,
        line("Avg inference time, frame cache (ms)", "cached_ms", lambda v: f"{v:.1f}"),
        line("Equiv. max f_infer, frame cache (Hz)", "cached_hz", _fmt_hz),
        line("Median / min, frame cache (ms)", "n_infer",
             lambda n: "{:.1f} / {:.1f}".format(*by_n[n]["cached"])),
        line("Avg inference time, no cache (ms)", "uncached_ms", lambda v: f"{v:.1f}"),
        line("Median / min, no cache (ms)", "n_infer",
             lambda n: "{:.1f} / {:.1f}".format(*by_n[n]["uncached"])),
        line("Frame-cache speed-up, medians (x)", "cache_speedup", lambda v: f"{v:.2f}"),
        line("z MAE x1e-3 (m)", "z_mae_m",
             (lambda v: f"{1e3 * v:.2f}") if info.get("trained", True) else (lambda v: "-")),
        "",
        f"Largest N_infer whose average decision (frame cache) fits the "
        f"{1000.0 / info['control_hz']:.0f} ms deadline: {max(deadline) if deadline else 'none'}.",
        f"Timing: {info.get('repeats', 1)} runs per window, cached and uncached alternating; "
        f"on a machine shared with other jobs, the min is the closest to an idle machine.",
        *_component_lines(info),
        "",
    ])
    atomic_write(os.path.join(out_dir, "latency.md"), text)
    return text


def _component_lines(info):
    comp = info.get("components")
    if not comp:
        return []
    dl = 1000.0 / info["control_hz"]
    model = {n: component_model_ms(comp, n) for n in range(1, 11)}
    fits = [n for n, v in model.items() if v <= dl]
    return [
        "",
        f"Parts of a decision, each the min of {comp['n_reps']} runs (ms): newest frame "
        f"{comp['encode_frame_ms']:.1f}, all T_w frames {comp['encode_window_ms']:.1f}, fusion "
        f"{comp['fuse_ms']:.1f}, sampler at N_infer=1 {comp['sample_1_ms']:.1f}, each further "
        f"DDIM step {comp['ddim_step_ms']:.1f}.",
        "Predicted with the frame cache (ms): " + ", ".join(
            f"N={n} {v:.0f}" for n, v in model.items()) +
        f"; largest N_infer within {dl:.0f} ms by this model: {max(fits) if fits else 'none'}.",
    ]


def _fmt_hz(v):
    return f"{v:.0f}" if v >= 10 else f"{v:.1f}"


def _policy_desc(info):
    n = info.get("n_params")
    size = f"{n / 1e6:.1f} M parameters, " if n else ""
    if info.get("trained", True):
        return f"{size}checkpoint {info.get('ckpt')}"
    return f"{size}untrained '{info.get('preset')}' preset: timings only, no z MAE"


# ----------------------------------------------------------------------------- 05_explain
def upsample_heatmap(heat, size_px, mode="nearest"):
    """(h, w) -> (size_px, size_px). 'nearest' keeps the patch cells as squares: cell
    (i, j) covers rows [i*S/h, (i+1)*S/h) and columns [j*S/w, (j+1)*S/w) of the image,
    the cell's share of the encoder's input. 'bilinear' is smoother, for display."""
    import cv2
    interp = {"nearest": cv2.INTER_NEAREST, "bilinear": cv2.INTER_LINEAR}[mode]
    return cv2.resize(np.asarray(heat, np.float32), (size_px, size_px), interpolation=interp)


def overlay_heatmap(rgb, heat, vmax, alpha=OVERLAY_ALPHA, cmap=HEATMAP_CMAP, mode="nearest",
                    vmin=0.0):
    """RGB (S, S, 3) uint8 blended with the colour-mapped heatmap (h, w). The colour scale
    [vmin, vmax] is shared across an episode (heat_range), so the w_vision scaling stays
    visible from frame to frame."""
    import matplotlib
    up = (upsample_heatmap(heat, rgb.shape[0], mode) - vmin) / max(float(vmax) - vmin, 1e-12)
    colour = matplotlib.colormaps[cmap](np.clip(up, 0.0, 1.0))[..., :3] * 255.0
    out = (1.0 - alpha) * rgb.astype(np.float64) + alpha * colour
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def heat_range(heat):
    """(vmin, vmax) of the colour scale: the episode's range of eq. (heatmap) values. A
    near-uniform zeta (an untrained or image-blind policy) otherwise paints every cell the
    same colour; the colour bar gives the absolute values."""
    lo, hi = float(np.min(heat)), float(np.max(heat))
    return (lo, hi) if hi > lo else (0.0, max(hi, 1e-12))


def phases_markdown(stats, info):
    """phases.md: our per-phase mean (std) in percent next to the paper's peg numbers."""
    ex = _explain()
    lines = [f"# Modal influence ratios by phase ({info.get('fusion', '?')})", ""]
    for key in ("ckpt", "episode", "episode_split", "task", "frames", "mask", "weights"):
        if key in info:
            lines.append(f"- {key}: {info[key]}")
    if info.get("note"):
        lines += ["", f"Note: {info['note']}"]
    figure = ("Sec. VII-B, Fig. peg_explain (peg-in-hole" if (info.get("task") or "peg") == "peg"
              else "Sec. 'Curved-surface mark erasing', Fig. erase_explain (erasing")
    lines += ["", "Shares in percent of eq. (modal_ratio): ours = mean (std) over the phase's "
              f"frames; paper = the SO-TA policy of {figure}, "
              "real robot, its own demonstrations).", "",
              "| phase | frames | force ours | force paper | pose ours | pose paper "
              "| vision ours | vision paper |",
              "|---|---|---|---|---|---|---|---|"]
    paper_all = ex.paper_pct(info.get("task"))
    for name, s in stats.items():
        paper = paper_all.get(name, {})
        cells = [name, str(s["frames"])]
        for m in ex.MODALITIES:
            cells.append(f"{100 * s[m]['mean']:.1f} ({100 * s[m]['std']:.1f})")
            cells.append(_fmt_pct(paper.get(m)) if name in paper_all else "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    contrast = {n: s["zeta_contrast"] for n, s in stats.items() if "zeta_contrast" in s}
    if contrast:
        lines += ["", "Heatmap contrast, (max - min) / mean of zeta over the patches (0 = "
                  "uniform; bounded by the spread of the supply gamma, see 05_explain.py): "
                  + ", ".join(f"{n} {100 * c:.1f}%" for n, c in contrast.items()) + "."]
    missing = [p for p in paper_all if p not in stats]
    if missing:
        lines += ["", f"Phases absent from this episode: {', '.join(missing)}."]
    if (info.get("task") or "peg") == "peg":
        lines += ["", "The paper reports vision for search but not its pose / force split; its "
                  "'after contact' pose 45.2% and force 36.1% are read as the insertion phase "
                  "(they sum to 100 with the insertion vision share 18.7%).", ""]
    else:
        lines += ["", "For this task the paper gives numbers only where shown; the rows above "
                  "compare to its Sec. 'Curved-surface mark erasing' where it has them.", ""]
    return "\n".join(lines)


def _fmt_pct(x):
    return "-" if x is None else f"{x:.1f}"


def panel_axes(fig):
    """The figure's panels (colour bars excluded)."""
    return [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]


def _draw_bars(ax, ratios_k, stats_p=None, paper_pct=None, legend=False):
    """The frame's ratios as bars, the phase's mean (std) as black ticks, the paper's
    numbers for the phase (where it gives them) as grey diamonds."""
    ex = _explain()
    x = np.arange(len(ex.MODALITIES))
    ax.bar(x, 100 * np.asarray(ratios_k), color=[MODALITY_COLOURS[m] for m in ex.MODALITIES])
    top = 100 * np.asarray(ratios_k, float)
    if stats_p is not None:
        top = np.maximum(top, [100 * (stats_p[m]["mean"] + stats_p[m]["std"]) for m in ex.MODALITIES])
    for xi, v, y in zip(x, ratios_k, top):
        ax.text(xi, y + 2, f"{100 * v:.1f}", ha="center", fontsize=7)
    if stats_p is not None:  # the phase's mean and std as a black tick with error bar
        ax.errorbar(x, [100 * stats_p[m]["mean"] for m in ex.MODALITIES],
                    yerr=[100 * stats_p[m]["std"] for m in ex.MODALITIES],
                    fmt="_", color="k", ms=14, capsize=3, label="phase mean (std)")
    if paper_pct:
        known = [(xi, paper_pct[m]) for xi, m in zip(x, ex.MODALITIES) if paper_pct.get(m) is not None]
        if known:
            ax.plot(*zip(*known), "D", color="0.5", ms=4, mfc="none", label="paper (SO-TA)")
    if legend:
        ax.legend(fontsize=6, loc="upper left", frameon=False)
    ax.set_xticks(x, ex.MODALITIES, fontsize=7)
    ax.set_ylim(0, 100)
    ax.tick_params(labelsize=7)


def make_explain_figure(expl, reps=None, stats=None, mode="nearest"):
    """Like Fig. peg_explain: one column per representative frame; rows RGB, heatmap
    overlay (not for concat) and the frame's ratios as bars (with the phase's mean and
    std). Returns the matplotlib figure: 3 (concat: 2) panels per column."""
    ex = _explain()
    plt = pyplot()
    reps = ex.representative_frames(expl.phase) if reps is None else reps
    stats = ex.phase_stats(expl.ratios, expl.phase, expl.zeta, expl.task) if stats is None else stats
    cols = list(reps.items())
    rows = 3 if expl.heat is not None else 2
    fig, axes = plt.subplots(rows, len(cols), figsize=(2.4 * len(cols) + 0.6, 2.3 * rows),
                             squeeze=False)
    vmin, vmax = heat_range(expl.heat) if expl.heat is not None else (0.0, 1.0)
    for c, (p, k) in enumerate(cols):
        ax = axes[0, c]
        ax.imshow(expl.frames[k])
        ax.set_title(f"{ex.phase_name(p, expl.task)}\nstep {k}, t={expl.t_s[k]:.1f} s", fontsize=8)
        ax.axis("off")
        if expl.heat is not None:
            ax = axes[1, c]
            ax.imshow(overlay_heatmap(expl.frames[k], expl.heat[k], vmax, mode=mode, vmin=vmin))
            ax.set_title(f"eq. (heatmap), peak {expl.heat[k].max():.3f}", fontsize=7)
            ax.axis("off")
        _draw_bars(axes[rows - 1, c], expl.ratios[k], stats.get(ex.phase_name(p, expl.task)),
                   ex.paper_pct(expl.task).get(ex.phase_name(p, expl.task)), legend=(c == 0))
        if c == 0:
            axes[rows - 1, c].set_ylabel("share (%)", fontsize=7)
    if expl.heat is not None:
        import matplotlib
        sm = matplotlib.cm.ScalarMappable(cmap=HEATMAP_CMAP,
                                          norm=matplotlib.colors.Normalize(vmin, vmax))
        fig.colorbar(sm, ax=list(axes[1]), fraction=0.04, pad=0.02)
    title = (f"{expl.fusion}: OT heatmap (eq. heatmap) and modal influence ratios by phase"
             if expl.heat is not None else
             f"{expl.fusion}: no patch weights, so no heatmap; block norm shares by phase")
    fig.suptitle(title, fontsize=9, y=1.0)
    return fig


def make_timeseries_figure(expl, reps=None):
    """The three ratios over the episode (percent), phases shaded, the representative
    frames marked."""
    ex = _explain()
    plt = pyplot()
    reps = ex.representative_frames(expl.phase) if reps is None else reps
    fig, ax = plt.subplots(figsize=(8, 3))
    t = expl.t_s
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0 / _collect().CONTROL_HZ
    shaded = set()
    for p, s, e in ex.phase_segments(expl.phase):
        lab = ex.phase_name(p, expl.task) if p not in shaded else None
        shaded.add(p)
        ax.axvspan(t[s] - dt / 2, t[e - 1] + dt / 2,
                   color=PHASE_COLOURS[p % len(PHASE_COLOURS)], alpha=0.6, lw=0, label=lab)
    for i, m in enumerate(ex.MODALITIES):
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
