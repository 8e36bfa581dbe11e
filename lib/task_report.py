"""A task's trained policy beside its scripted expert: rates, time densities, task metrics.

The paper reports its connector and erase results as a success rate next to the
success-only completion-time density of the policy and of the demonstrations (Figs.
bcm_result and erase_result), and for erasing it adds that failures correlate with where
the marks are. This tool draws that for any task from files already on disk:

- the expert: the demonstrations' folder (01_collect output: summary.json for the
  success rate over its attempts, each episode's meta for its duration). Those are the
  training seeds; the policy's are held out, so the two densities compare behaviour, not
  scenes;
- the policy: one or more evaluation folders of 04_rollout (results.jsonl), single
  attempts or the cutoff-and-reset wrapper (whose times are total times, resets included).

Panels: success with its Wilson 95% interval; the success-only time KDE (Scott's rule,
lib/report.gaussian_kde) with the density's modes marked (the paper reads 1-, 2- and
3-attempt successes off them); the outcome of each rollout by failure reason; and for
erase, the fraction of marks erased and the outcome against the blob's placement in its
sampling range (a placement at +-1 lies on the boundary of MARK_CENTRE_RANGE_M).

Run:
    .venv/bin/python lib/task_report.py --data data/erase --eval runs/erase_sota/eval \
        --out runs/erase_sota/report
prints one line per run (success, Wilson interval, time mean / median / p99, modes) and
for erase the success rate by placement, and writes OUT/task_report.png and
OUT/task_report.json. A few seconds, plus for erase about 3 s per seed on a shared core
to rebuild its scene (the blob placement is not in the records; it is cached in the
JSON, so a rerun rebuilds only new seeds).
"""
import argparse
import glob
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                                   # noqa: E402
from lib.files import atomic_write_json, pyplot, save_figure   # noqa: E402
from lib.report import gaussian_kde                            # noqa: E402

MODE_MIN_FRAC = 0.15        # a KDE peak counts as a mode above this share of the highest
PLACEMENT_BINS = (0.0, 0.5, 0.8, 1.0)   # |placement| (fraction of the range): centre..edge
FUSION_NAMES = {"sota": "SO-TA", "ca": "cross-attention", "concat": "concatenation"}
REASON_COLOURS = {"success": "#2ca02c", "force": "#d62728", "timeout": "#ff7f0e"}


class ReportError(ValueError):
    """Bad input to the task report (names the file or flag)."""


def _rollout():
    return import_stage("04_rollout")


def expert_outcomes(data_dir):
    """-> dict(task, attempts, successes, times_s (the demonstrations' durations), seeds)."""
    summ = os.path.join(data_dir, "summary.json")
    if not os.path.exists(summ):
        raise ReportError(f"--data {data_dir}: no summary.json (run 01_collect.py --out {data_dir})")
    with open(summ) as f:
        s = json.load(f)
    pre = import_stage("02_preprocess")
    times, seeds, metas = [], [], []
    for path in sorted(glob.glob(os.path.join(data_dir, "episode_*.npz"))):
        _, meta = pre.read_episode(path)
        if meta.get("success", True):
            # 01_collect writes duration_s; steps at the control rate is the same clock
            times.append(float(meta.get("duration_s", meta["steps"] / meta["control_hz"])))
            seeds.append(int(meta["seed"]))
            metas.append(meta)
    if not times:
        raise ReportError(f"--data {data_dir}: no successful episode_*.npz")
    return {"task": s.get("task", "peg"), "attempts": int(s["attempts"]),
            "successes": int(s["successes"]), "times_s": times, "seeds": seeds,
            "pressing": pressing(metas)}


def pressing(rows):
    """Erase's pressing force in contact (EraseTask.episode_metrics' erase_contact_*),
    averaged over the episodes (demonstration metas or rollout records) that pressed:
    -> dict(n, force_mean_n, in_band), or None where no row holds the statistic (other
    tasks, or files written before it existed)."""
    rows = [r for r in rows if r.get("erase_contact_steps", 0) > 0]
    if not rows:
        return None
    return {"n": len(rows),
            "force_mean_n": float(np.mean([r["erase_contact_force_mean_n"] for r in rows])),
            "in_band": float(np.mean([r["erase_contact_in_band"] for r in rows]))}


def policy_outcomes(eval_dir):
    """-> (records, eval_config) of one 04_rollout folder."""
    res = os.path.join(eval_dir, "results.jsonl")
    cfg_path = os.path.join(eval_dir, "eval_config.json")
    if not (os.path.exists(res) and os.path.exists(cfg_path)):
        raise ReportError(f"--eval {eval_dir}: no results.jsonl / eval_config.json "
                          f"(04_rollout.py --out {eval_dir})")
    records = _rollout().read_results(res)
    if not records:
        raise ReportError(f"--eval {eval_dir}: results.jsonl holds no rollout")
    with open(cfg_path) as f:
        return records, json.load(f)


def density_modes(times, grid):
    """Local maxima of the KDE above MODE_MIN_FRAC of its highest peak -> [t (s)]."""
    if len(times) < 3:
        return []
    d = gaussian_kde(times, grid)
    peak = (d[1:-1] > d[:-2]) & (d[1:-1] >= d[2:]) & (d[1:-1] >= MODE_MIN_FRAC * d.max())
    return [float(t) for t in grid[1:-1][peak]]


def time_stats(times):
    t = np.asarray(times, float)
    if not t.size:
        return {"n": 0, "mean_s": None, "median_s": None, "p99_s": None}
    return {"n": int(t.size), "mean_s": float(t.mean()), "median_s": float(np.median(t)),
            "p99_s": float(np.percentile(t, 99))}


def erase_placements(seeds, cache):
    """{seed: (s, u) blob centre as a fraction of MARK_CENTRE_RANGE_M} by rebuilding each
    scene (deterministic in its seed); `cache` holds the ones computed before."""
    c = import_stage("01_collect")
    from tasks import erase
    rng_m = np.array(erase.MARK_CENTRE_RANGE_M)
    out = {}
    for seed in seeds:
        key = str(int(seed))
        if key not in cache:
            env = c.make_env("erase", seed=int(seed), image_size=16)
            try:
                env.reset()
                cache[key] = [float(v) for v in np.asarray(env.task.blob_centre_su) / rng_m]
            finally:
                env.close()
        out[int(seed)] = cache[key]
    return out


def placement_table(records, placements):
    """Success rate and mean marks erased by |placement| = max(|s|, |u|) bins."""
    def bin_of(r):                       # the last bin includes its upper edge, 1.0
        c = max(abs(v) for v in placements[r["seed"]])
        return min(int(np.searchsorted(PLACEMENT_BINS, c, side="right")) - 1,
                   len(PLACEMENT_BINS) - 2)
    rows = []
    edges = PLACEMENT_BINS
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        sel = [r for r in records if bin_of(r) == i]
        k = sum(1 for r in sel if r["success"])
        ci = _rollout().wilson_interval(k, len(sel))
        rows.append({"bin": [lo, hi], "n": len(sel), "successes": k,
                     "ci_low": ci[0], "ci_high": ci[1],
                     "marks_erased_mean": float(np.mean([r.get("marks_erased", 0.0) for r in sel]))
                     if sel else None})
    return rows


def build_report(data_dir, eval_dirs, labels=None, cache=None):
    """Everything the figure and the printout need, as one JSON-able dict."""
    ex = expert_outcomes(data_dir)
    runs = []
    for i, d in enumerate(eval_dirs):
        rec, cfg = policy_outcomes(d)
        if cfg.get("task", ex["task"]) != ex["task"]:
            raise ReportError(f"--eval {d}: task {cfg.get('task')!r}, but --data holds "
                              f"{ex['task']!r}")
        name = FUSION_NAMES.get(cfg.get("fusion"), "policy")
        label = labels[i] if labels else (f"{name}, cutoff {cfg['cutoff_s']:g} s"
                                         if cfg.get("cutoff_s") else name)
        runs.append({"label": label, "dir": d, "config": cfg, "records": rec})
    t_max = max([max(ex["times_s"])] + [r["time_s"] for run in runs for r in run["records"]])
    grid = np.linspace(0.0, 1.05 * t_max, 600)
    ex_lo, ex_hi = _rollout().wilson_interval(ex["successes"], ex["attempts"])
    out = {"task": ex["task"], "data": data_dir,
           "expert": {"successes": ex["successes"], "attempts": ex["attempts"],
                      "ci_low": ex_lo, "ci_high": ex_hi, "time": time_stats(ex["times_s"]),
                      "modes_s": density_modes(ex["times_s"], grid), "times_s": ex["times_s"],
                      "pressing": ex["pressing"]},
           "runs": []}
    cache = {} if cache is None else cache
    for run in runs:
        rec = run["records"]
        s = _rollout().summarize(rec)
        times = [r["time_s"] for r in rec if r["success"]]
        row = {"label": run["label"], "dir": run["dir"], "n": s["n"], "successes": s["successes"],
               "ci_low": s["ci_low"], "ci_high": s["ci_high"], "reasons": s["reasons"],
               "time": time_stats(times), "modes_s": density_modes(times, grid),
               "times_s": times, "cutoff_s": run["config"].get("cutoff_s"),
               "attempts": [int(r.get("attempts", 1)) for r in rec if r["success"]]}
        if ex["task"] == "erase":
            pl = erase_placements([r["seed"] for r in rec], cache)
            row["marks_erased"] = [float(r.get("marks_erased", 0.0)) for r in rec]
            row["placement"] = {str(k): v for k, v in pl.items()}
            row["success_by_seed"] = {str(r["seed"]): bool(r["success"]) for r in rec}
            row["by_placement"] = placement_table(rec, pl)
            row["pressing"] = {"successes": pressing([r for r in rec if r["success"]]),
                               "all": pressing(rec)}
        out["runs"].append(row)
    out["placement_cache"] = cache
    return out


def plot_report(rep, path):
    plt = pyplot()
    erase = rep["task"] == "erase"
    ncol = 4 if erase else 3
    fig, axes = plt.subplots(1, ncol, figsize=(4.1 * ncol, 3.8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    ex = rep["expert"]
    bars = [("expert (demos)", ex["successes"], ex["attempts"], ex["ci_low"], ex["ci_high"], "0.4")]
    bars += [(r["label"], r["successes"], r["n"], r["ci_low"], r["ci_high"], colors[i % 10])
             for i, r in enumerate(rep["runs"])]
    ax = axes[0]
    for i, (lab, k, n, lo, hi, c) in enumerate(bars):
        rate = 100 * k / n
        ax.bar(i, rate, color=c, yerr=[[rate - 100 * lo], [100 * hi - rate]], capsize=4)
        ax.text(i, 2, f"{k}/{n}", ha="center", va="bottom", fontsize=8,
                color="white" if rate > 12 else "black")
    ax.set_xticks(range(len(bars)))
    ax.set_xticklabels([b[0] for b in bars], rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%), Wilson 95%")
    ax.set_title(f"{rep['task']}: success", fontsize=9)

    ax = axes[1]
    t_max = max(ex["times_s"] + [t for r in rep["runs"] for t in r["times_s"]])
    grid = np.linspace(0.0, 1.05 * t_max, 600)
    series = [("expert (demos)", ex["times_s"], ex["modes_s"], "0.4")]
    series += [(r["label"], r["times_s"], r["modes_s"], colors[i % 10])
               for i, r in enumerate(rep["runs"])]
    for lab, times, modes, c in series:
        if not times:
            continue
        ax.plot(grid, gaussian_kde(times, grid), color=c,
                label=f"{lab}: n={len(times)}, mean {np.mean(times):.1f} s")
        ax.plot(times, np.zeros(len(times)), "|", color=c, alpha=0.5)
        for m in modes:
            ax.axvline(m, color=c, ls=":", lw=0.8)
    ax.set_xlabel("completion time, successes only (s); dotted: density modes")
    ax.set_ylabel("density (1/s)")
    ax.legend(fontsize=7)
    ax.set_title("success-only time density", fontsize=9)

    ax = axes[2]
    names = [k for k in rep["runs"][0]["reasons"]] if rep["runs"] else []
    for i, r in enumerate(rep["runs"]):
        left = 0
        for j, name in enumerate(names):
            v = r["reasons"].get(name, 0)
            ax.barh(i, v, left=left, color=REASON_COLOURS.get(name, plt.cm.Pastel1(j)),
                    label=name if i == 0 else None)
            if v:
                ax.text(left + v / 2, i, str(v), ha="center", va="center", fontsize=7)
            left += v
    ax.set_yticks(range(len(rep["runs"])))
    ax.set_yticklabels([r["label"] for r in rep["runs"]], fontsize=8)
    ax.set_xlabel("rollouts")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("outcome by reason", fontsize=9)

    if erase:
        ax = axes[3]
        r = rep["runs"][0]
        for ok, c, lab in ((True, "C2", "success"), (False, "C3", "failure")):
            pts = np.array([r["placement"][s] for s, v in r["success_by_seed"].items() if v == ok])
            if len(pts):
                ax.scatter(pts[:, 0], pts[:, 1], s=14, color=c, label=f"{lab} ({len(pts)})",
                           alpha=0.8)
        ax.add_patch(plt.Rectangle((-1, -1), 2, 2, fill=False, ls="--", color="0.5"))
        ax.set_xlim(-1.15, 1.15)
        ax.set_ylim(-1.15, 1.15)
        ax.set_aspect("equal")
        ax.set_xlabel("blob centre along the arc s (fraction of range)")
        ax.set_ylabel("along the axis u (fraction of range)")
        ax.legend(fontsize=7, loc="upper right")
        ax.set_title(f"{r['label']}: outcome by mark placement", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def summary_lines(rep):
    def line(lab, k, n, lo, hi, t, modes):
        tt = "-" if t["n"] == 0 else (f"mean {t['mean_s']:.1f} s, median {t['median_s']:.1f} s, "
                                      f"p99 {t['p99_s']:.1f} s")
        return (f"{lab:28s} {k}/{n} = {100 * k / n:.1f}% (Wilson 95% {100 * lo:.1f}-{100 * hi:.1f}%); "
                f"success-only time {tt}; modes {', '.join(f'{m:.1f}' for m in modes) or '-'} s")
    ex = rep["expert"]
    out = [line("expert (demonstrations)", ex["successes"], ex["attempts"], ex["ci_low"],
                ex["ci_high"], ex["time"], ex["modes_s"])]
    def press(lab, p):
        if p:
            out.append(f"{'':28s} pressing in contact, {lab}: {p['force_mean_n']:.2f} N mean, "
                       f"{100 * p['in_band']:.0f}% of the steps in band ({p['n']} episodes)")
    press("the expert", ex.get("pressing"))
    for r in rep["runs"]:
        out.append(line(r["label"], r["successes"], r["n"], r["ci_low"], r["ci_high"], r["time"],
                        r["modes_s"]))
        for k, p in r.get("pressing", {}).items():
            press(k, p)
        out.append(f"{'':28s} reasons {', '.join(f'{k} {v}' for k, v in r['reasons'].items())}")
        if "marks_erased" in r:
            out.append(f"{'':28s} marks erased, mean {100 * np.mean(r['marks_erased']):.1f}%")
            for b in r["by_placement"]:
                if b["n"]:
                    out.append(f"{'':28s} placement |c| in [{b['bin'][0]:.1f}, {b['bin'][1]:.1f}]: "
                               f"{b['successes']}/{b['n']} (Wilson {100 * b['ci_low']:.0f}-"
                               f"{100 * b['ci_high']:.0f}%), marks {100 * b['marks_erased_mean']:.1f}%")
    return out


def build_parser():
    ap = argparse.ArgumentParser(
        allow_abbrev=False,
        description="A task's policy beside its expert: success with Wilson intervals, "
                    "success-only time densities and their modes, outcomes by reason, and "
                    "for erase the outcome by mark placement.")
    ap.add_argument("--data", required=True, help="demonstrations folder (01_collect --out)")
    ap.add_argument("--eval", nargs="+", required=True, metavar="DIR",
                    help="04_rollout evaluation folder(s) of that task")
    ap.add_argument("--labels", default=None, help="comma list, one label per --eval folder")
    ap.add_argument("--out", required=True, help="folder for task_report.png / .json")
    return ap


def run(args):
    labels = args.labels.split(",") if args.labels else None
    if labels and len(labels) != len(args.eval):
        raise ReportError(f"--labels: {len(labels)} labels for {len(args.eval)} --eval folders")
    js = os.path.join(args.out, "task_report.json")
    cache = {}
    if os.path.exists(js):
        with open(js) as f:
            cache = json.load(f).get("placement_cache", {})
    rep = build_report(args.data, args.eval, labels, cache)
    os.makedirs(args.out, exist_ok=True)
    atomic_write_json(js, rep)
    plot_report(rep, os.path.join(args.out, "task_report.png"))
    print("\n".join(summary_lines(rep)))
    print(f"wrote {os.path.join(args.out, 'task_report.png')} and task_report.json")
    return 0


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
