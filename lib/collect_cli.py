"""The command line of 01_collect: its flags (`01_collect.py --help`) and their checks.

`parse_args(argv)` parses; `check_args(args)` refuses a bad value with one "error: ..."
line (SystemExit) and returns what the flags mean in the chapter's units. The defaults
and the valid names are the chapter's (TASKS, PERTURBATIONS, IMAGE_SIZE_PX, TIMEOUT_S,
RECOVERY_KICK_P), read from it; 01_collect keeps both names (`01_collect.parse_args`).
"""
import argparse

from lib import import_stage
from lib.collection import RETRY_SEED_STRIDE


def _chapter():
    """01_collect, imported on first use: it imports this module at its top."""
    return import_stage("01_collect")


def parse_args(argv=None):
    """The parsed flags of `01_collect.py` (argparse's usage error on an unknown one)."""
    C = _chapter()
    ap = argparse.ArgumentParser(description="Collect scripted expert demonstrations in the "
                                 "PyBullet world (one .npz per episode, summary.json, contact sheet).")
    ap.add_argument("--task", default="peg", help=f"task name, one of: {', '.join(C.TASKS)}")
    ap.add_argument("--episodes", type=int, default=200, help="number of successful episodes to save")
    ap.add_argument("--out", default="data/peg", help="output folder (created; existing episodes are kept)")
    ap.add_argument("--seed", type=int, default=0, help="base seed: episode i uses seed+i "
                    f"(retry j: +j*{RETRY_SEED_STRIDE})")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (one PyBullet client each)")
    ap.add_argument("--image-size", type=int, default=C.IMAGE_SIZE_PX,
                    help=f"wrist camera size in px ({C.IMAGE_SIZE_PX} quick, 224 paper)")
    ap.add_argument("--perturb", default="", help=f"comma list of visual perturbations: {','.join(C.PERTURBATIONS)}")
    ap.add_argument("--keep-failures", action="store_true", help="also save failed attempts as failed_*.npz")
    ap.add_argument("--max-attempts", type=int, default=5, help="attempts (new seeds) per episode before giving up")
    ap.add_argument("--timeout", type=float, default=C.TIMEOUT_S, help="episode timeout in s")
    ap.add_argument("--clearance-mm", type=float, default=None,
                    help="override the task's total clearance in mm (experiments; default: the task's)")
    ap.add_argument("--recovery-noise-mm", type=float, default=0.0,
                    help="recovery demonstrations: sd (mm, per xy axis) of the kicks given to the "
                         "executed approach target, on the first move and on "
                         f"{C.RECOVERY_KICK_P:.0%}% of later approach steps (0 = none)")
    ap.add_argument("--search-noise-mm", type=float, default=0.0,
                    help="recovery demonstrations in the touch search: sd (mm, per xy axis) of the "
                         f"kicks on {C.RECOVERY_KICK_P:.0%}% of its steps (0 = none)")
    ap.add_argument("--late-noise-mm", type=float, default=0.0,
                    help="late recovery kicks: sd (mm, per xy axis) of kicks on "
                         f"{C.RECOVERY_KICK_P:.0%}% of the approach steps less than "
                         "12 mm above the wall top (connector; 0 = none)")
    ap.add_argument("--gui", action="store_true", help="watch one episode in the PyBullet GUI (no saving)")
    ap.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return ap.parse_args(argv)


def check_args(args):
    """-> (perturb: tuple of names, clearance_m: float or None), or SystemExit naming the
    flag and its valid values."""
    C = _chapter()
    perturb = tuple(x for x in args.perturb.split(",") if x)
    if args.task not in C.TASKS:
        raise SystemExit(f"error: unknown --task {args.task!r}; valid tasks: {', '.join(C.TASKS)}")
    bad = [k for k in perturb if k not in C.PERTURBATIONS]
    if bad:
        raise SystemExit(f"error: unknown --perturb {bad[0]!r}; valid: {', '.join(C.PERTURBATIONS)}")
    if args.episodes < 1 or args.workers < 1 or args.image_size < 8 or args.max_attempts < 1:
        raise SystemExit("error: --episodes, --workers, --max-attempts must be >= 1 and --image-size >= 8")
    clearance_m = None if args.clearance_mm is None else args.clearance_mm * 1e-3
    if clearance_m is not None and not 0.0 <= clearance_m < 0.01:
        raise SystemExit(f"error: --clearance-mm must be in [0, 10), got {args.clearance_mm}")
    for flag, v in (("--recovery-noise-mm", args.recovery_noise_mm), ("--search-noise-mm", args.search_noise_mm),
                    ("--late-noise-mm", args.late_noise_mm)):
        if not 0.0 <= v <= 10.0:
            raise SystemExit(f"error: {flag} must be in [0, 10], got {v}")
    return perturb, clearance_m
