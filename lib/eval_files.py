"""The files of an evaluation (04_rollout): the checkpoint it reads, OUT/ it writes.

    RolloutError                        a bad input (checkpoint, flags, folders): one line
    load_checkpoint, check_compatible, set_mask
                                        --ckpt through lib.checkpoint.load_policy, checked
                                        against the world, with the evaluation's zero-mask
    read_results, append_result         OUT/results.jsonl: one line per finished episode,
                                        appended as it ends; a line torn by a crash dropped
    claim_folder                        OUT/eval_config.json: a rerun resumes only the same
                                        settings and weights, or is refused in one line
    folder_results, analyze, compare, print_summary, print_compare
                                        what is derived from a folder: summary.json,
                                        eval.png, cutoff.json + cutoff.png (04_rollout's
                                        summarize and select_cutoff; the figures are
                                        lib/report's), compare.png of several folders

The statistics themselves are 04_rollout's (summarize, select_cutoff), imported when a
folder is analysed.
"""
import json
import math
import os

from lib import brief, import_stage
from lib.checkpoint import CheckpointError, load_policy
from lib.files import atomic_write, atomic_write_json, json_default
from lib.report import _fmt

C = import_stage("01_collect")        # TASKS: the worlds a checkpoint may name


class RolloutError(Exception):
    """Bad input (checkpoint, flags, folders): main() prints it as one line and exits 2."""


def _rollout():
    return import_stage("04_rollout")


# ---------------------------------------------------------------------------------------
# The checkpoint and its compatibility with the world
# ---------------------------------------------------------------------------------------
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
# eval_config.json: one folder, one evaluation
# ---------------------------------------------------------------------------------------
def _same_setting(key, a, b):
    """Does a result folder's stored setting equal this run's? The checkpoint is compared
    as a file, so that the same one reached through another checkout or a linked runs/
    folder resumes the evaluation."""
    if key == "ckpt" and isinstance(a, str) and isinstance(b, str):
        return os.path.realpath(a) == os.path.realpath(b)
    return _jsonable(a) == _jsonable(b)


def claim_folder(settings, envs):
    """Write OUT/eval_config.json (04_rollout.evaluate's settings, and envs, the episodes
    per worker) after checking that the folder holds no results of other settings or of
    other weights under the same --ckpt (RolloutError otherwise)."""
    out = settings["out"]
    cfg_path = os.path.join(out, "eval_config.json")
    fixed = {k: settings[k] for k in ("ckpt", "task", "n_infer", "n_action", "timeout_s",
                                      "force_limit_n", "perturb", "mask", "use_cache",
                                      "cutoff_s", "ckpt_step", "fusion", "max_z_lead_m")}
    if settings.get("max_xy_lead_m"):     # only when on: older result folders stay resumable
        fixed["max_xy_lead_m"] = settings["max_xy_lead_m"]
    if math.isfinite(settings.get("max_rise_m", math.inf)):   # likewise (JSON has no inf)
        fixed["max_rise_m"] = settings["max_rise_m"]
    if settings.get("max_press_step_m"):   # only when on, likewise
        fixed["max_press_step_m"] = settings["max_press_step_m"]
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
    # envs_per_worker is recorded, not matched on resume: it changes the batches, and
    # with them only the float32 rounding of the decisions (rollout_batch).
    atomic_write_json(cfg_path, {**fixed, "envs_per_worker": envs}, sort_keys=True)


# ---------------------------------------------------------------------------------------
# An evaluation folder: summary, cutoff selection, comparison (figures: lib/report.py)
# ---------------------------------------------------------------------------------------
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


def analyze(out_dir, records=None, title="", n_sim=None):
    """summary.json, eval.png, and (for single-attempt runs) cutoff.json + cutoff.png.
    n_sim: bootstrap episodes per candidate cutoff (None: 04_rollout.CUTOFF_N_SIM)."""
    ro = _rollout()
    n_sim = ro.CUTOFF_N_SIM if n_sim is None else n_sim
    if not records:
        records = folder_results(out_dir, "--analyze")
    cfg_path = os.path.join(out_dir, "eval_config.json")
    cfg = json.load(open(cfg_path)) if os.path.exists(cfg_path) else {}
    top = {k: cfg[k] for k in ("task", "fusion", "mask", "perturb", "n_infer", "n_action",
                               "timeout_s", "force_limit_n", "cutoff_s") if k in cfg}
    summary = ro.summarize(records, {"config": cfg, **top})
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
        sel = ro.select_cutoff(success, times, n_sim=n_sim,
                               budget_s=float(cfg.get("timeout_s") or ro.CUTOFF_BUDGET_S))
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
    table = {label: _rollout().summarize(rec) for label, rec in runs}
    atomic_write_json(os.path.join(out_dir, "compare.json"), table, sort_keys=True)
    return table


def _label(d):
    """runs/peg_sota/eval_mask_force -> peg_sota/eval_mask_force"""
    parts = os.path.normpath(d).split(os.sep)
    return "/".join(parts[-2:])


def print_compare(table, out):
    """--compare's lines: each folder's successes with their Wilson interval."""
    for label, s in table.items():
        print(f"{label:32s} {s['successes']}/{s['n']} ({100 * s['success_rate']:.1f}%, "
              f"Wilson {100 * s['ci_low']:.1f}-{100 * s['ci_high']:.1f}%)")
    print(f"wrote {os.path.join(out, 'compare.png')}")


def print_summary(s, out):
    """An evaluation's lines: success with its Wilson interval, success-only times, the
    failures, the lateral offsets where the task has them, the selected cutoff."""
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
