"""The command line of 04_rollout: its flags, and the evaluation settings they make.

    build_parser                        04_rollout.py --help
    parse_list                          --perturb / --mask: a comma list of known names
    check_eval_flags, eval_settings     an evaluation's flags checked (before and after the
                                        checkpoint is loaded: N_infer, T_h and the task's
                                        clamp defaults come from it), each bad one a
                                        RolloutError line; the settings 04_rollout.evaluate
                                        runs and eval_config.json records
    resolve_cutoff                      --cutoff SECONDS, or auto: the cutoff selected from
                                        --cutoff-from's single-attempt results

The defaults are the chapter's (its DEFAULT_*, MAX_Z_LEAD_M and CUTOFF_N_SIM, and the
task's clamp limits) and lib.latency's.
"""
import argparse
import json
import math
import os

from lib import import_stage
from lib.checkpoint import weights_digest
from lib.eval_files import RolloutError, analyze
from lib.latency import LATENCY_REPEATS, LATENCY_WINDOWS

C = import_stage("01_collect")        # TIMEOUT_S, FORCE_LIMIT_N: the defaults of the world


def _rollout():
    return import_stage("04_rollout")


def build_parser():
    """04_rollout.py --help. The defaults are the chapter's protocol (DEFAULT_*,
    MAX_Z_LEAD_M, CUTOFF_N_SIM) and lib.latency's."""
    ro = _rollout()
    ap = argparse.ArgumentParser(
        allow_abbrev=False,  # "--episode 3" is a typo, not --episodes
        description="Closed-loop evaluation of a trained policy in the 01_collect world, "
                    "latency table, cutoff-and-reset (paper Sec. VII).")
    ap.add_argument("--ckpt", help="checkpoint written by 03_train (RUN/ckpt.pt)")
    ap.add_argument("--out", help="output folder (results.jsonl, summary.json, figures)")
    ap.add_argument("--episodes", type=int, default=ro.DEFAULT_EPISODES,
                    help="number of rollouts; seeds SEED .. SEED+EPISODES-1")
    ap.add_argument("--seed", type=int, default=ro.DEFAULT_SEED,
                    help="first rollout seed (seed s gives the same scene for every checkpoint)")
    ap.add_argument("--workers", type=int, default=2,
                    help="worker processes (each uses one torch thread)")
    ap.add_argument("--envs-per-worker", type=int, default=ro.DEFAULT_ENVS_PER_WORKER,
                    metavar="K",
                    help="episodes each worker steps in lockstep, with one batched policy "
                         "call per decision for all of them (same per-seed noise; outcomes "
                         "as one at a time up to float32 rounding; decision_ms is the batch's "
                         "time divided among its episodes). 1 = one episode at a time, the "
                         "reference path; --video episodes and --cutoff always run one at a "
                         f"time (default {ro.DEFAULT_ENVS_PER_WORKER})")
    ap.add_argument("--task", default=None,
                    help="world to evaluate in (default: the checkpoint's task; a different one is an error)")
    ap.add_argument("--perturb", default="",
                    help="comma list of visual perturbations: light,distractor,occlusion")
    ap.add_argument("--mask", default="",
                    help="comma list of modalities to zero-mask at evaluation, added to the "
                         "checkpoint's own mask: image,force,pose")
    ap.add_argument("--n-infer", type=int, default=None,
                    help="DDIM steps per decision, N_infer (default: the checkpoint config's)")
    ap.add_argument("--n-action", type=int, default=None,
                    help="actions of each T_h chunk executed before replanning (default the "
                         f"task's Task.n_action, else {ro.DEFAULT_N_ACTION}; the connector's is 2)")
    ap.add_argument("--timeout", type=float, default=None,
                    help="episode timeout in seconds (default 01_collect.TIMEOUT_S = 100)")
    ap.add_argument("--force-limit", type=float, default=None,
                    help="safety abort threshold in N on the filtered wrist force (default 01_collect.FORCE_LIMIT_N = 5)")
    ap.add_argument("--max-z-lead", type=float, default=None,
                    help="m: keep each target at most this far below the measured TCP in "
                         "z (bounds the static press at K_z x this; 0 = off; default the "
                         f"task's, {ro.MAX_Z_LEAD_M} for the peg)")
    ap.add_argument("--max-xy-lead", type=float, default=None,
                    help="m: in contact (|f| > 1 N), keep each target within this of the "
                         "measured TCP in x and y (bounds the side push at K_xy x this; "
                         "0 = off; default the task's Task.max_xy_lead_m: 0.6 mm for "
                         "peg and connector, off for erase)")
    ap.add_argument("--max-rise", type=float, default=None,
                    help="m: keep each target at most this far above the TCP's height at "
                         "the episode's start (inf = off; default the task's "
                         "Task.max_rise_m: -0.005 for erase, off for peg and connector)")
    ap.add_argument("--max-press-step", type=float, default=None,
                    help="m: in contact (|f| > 1 N), let each target go down at most this "
                         "much below the previous one (bounds how fast the press grows, "
                         "K_z x this a step; 0 = off; default the task's "
                         "Task.max_press_step_m: 0.3 mm for the connector, off for peg "
                         "and erase)")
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
    ap.add_argument("--n-sim", type=int, default=ro.CUTOFF_N_SIM,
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


def parse_list(text, allowed, flag):
    if text is None or text == "" or text == "none":
        return ()
    items = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in items if s not in allowed]
    if bad:
        raise RolloutError(f"{flag}: unknown value(s) {bad}; choose from {sorted(allowed)}")
    return items


def check_eval_flags(args):
    """The flags of an evaluation that need no checkpoint to check."""
    if not args.ckpt:
        raise RolloutError("--ckpt is required (or use --compare / --analyze)")
    if args.episodes < 1:
        raise RolloutError(f"--episodes {args.episodes}: must be >= 1")
    if args.workers < 1:
        raise RolloutError(f"--workers {args.workers}: must be >= 1")
    if args.envs_per_worker < 1:
        raise RolloutError(f"--envs-per-worker {args.envs_per_worker}: must be >= 1")


def eval_settings(args, ckpt, cfg, perturb, mask, extra_mask):
    """-> (settings, seeds) of an evaluation of the loaded checkpoint `ckpt` (its
    sota.Config cfg and zero-mask `mask`): the flags checked against it, the task's
    clamp limits where --max-z-lead / --max-xy-lead / --max-rise are not given (written back to
    args), --cutoff resolved."""
    ro = _rollout()
    n_infer = int(cfg.N_infer) if args.n_infer is None else args.n_infer
    if not 1 <= n_infer <= int(cfg.N_diff):
        raise RolloutError(f"--n-infer {n_infer}: must be in 1..N_diff={cfg.N_diff}")
    if args.timeout is not None and not args.timeout > 0:
        raise RolloutError(f"--timeout {args.timeout}: must be > 0 s")
    if args.max_z_lead is None:
        args.max_z_lead = ro.task_limit_m(args.task or ckpt["task"], "max_z_lead_m")
    if not args.max_z_lead >= 0:
        raise RolloutError(f"--max-z-lead {args.max_z_lead}: must be >= 0 m")
    if args.max_xy_lead is None:
        args.max_xy_lead = ro.task_limit_m(args.task or ckpt["task"], "max_xy_lead_m")
    if not args.max_xy_lead >= 0:
        raise RolloutError(f"--max-xy-lead {args.max_xy_lead}: must be >= 0 m")
    if args.max_rise is None:
        args.max_rise = ro.task_limit_m(args.task or ckpt["task"], "max_rise_m")
    if math.isnan(args.max_rise):
        raise RolloutError(f"--max-rise {args.max_rise}: must be a number of m, or inf (off)")
    if args.max_press_step is None:
        args.max_press_step = ro.task_limit_m(args.task or ckpt["task"], "max_press_step_m")
    if not args.max_press_step >= 0:
        raise RolloutError(f"--max-press-step {args.max_press_step}: must be >= 0 m")
    if args.force_limit is not None and not args.force_limit > 0:
        raise RolloutError(f"--force-limit {args.force_limit}: must be > 0 N")
    if args.n_action is None:
        args.n_action = ro.task_n_action(args.task or ckpt["task"])
    if not 1 <= args.n_action <= int(cfg.T_h):
        raise RolloutError(f"--n-action {args.n_action}: must be in 1..T_h={cfg.T_h}")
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
        "max_xy_lead_m": float(args.max_xy_lead), "max_rise_m": float(args.max_rise),
        "max_press_step_m": float(args.max_press_step),
        "ckpt_weights": weights_digest(ckpt),
    }
    return settings, seeds
