"""Where do the rollouts of a perturbed evaluation end: at the target, or at a look-alike?

Under the distractor perturbation (01_collect.PERTURBATIONS) the peg's world gets a decoy
block that looks exactly like the real one, 11-13 cm from the hole and visual-only (no
collision), so a policy that follows it touches nothing and times out. An evaluation
record keeps the final TCP position but not the scene. This tool rebuilds each seed's
scene with the evaluation's perturbations (same seed, same scene: Env.reset, no rollout,
no render) and measures, for every record, the final TCP's xy distance to the target
(Task.target_xyz) and to the nearest look-alike (Task.decoy_xy, world xy).

Run:
    .venv/bin/python diagnostics/perturb_ends.py \\
        --eval runs/peg_sota/eval_perturb_light_distractor_occlusion
prints the failures' count, how many end within 10 and 20 mm of a look-alike, the
percentiles of both distances, and with --out FILE.json also writes one row per seed.
About 0.1 s per seed on one core. The connector's decoy_xy lists its two built-in decoy
sockets (the distractor's third one is not recorded); erase has none.
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                           # noqa: E402
from lib.eval_files import RolloutError               # noqa: E402
from lib.files import atomic_write_json                # noqa: E402
from lib.task_report import ReportError, policy_outcomes  # noqa: E402

NEAR_MM = (10.0, 20.0)          # "ends at the look-alike": within these xy distances


def scene_targets(task, seed, perturb):
    """Rebuild the seed's scene. -> (target xy, [look-alike xy, ...]), world, metres."""
    env = import_stage("01_collect").make_env(task=task, seed=int(seed), perturb=tuple(perturb))
    env.render_enabled = False
    try:
        env.reset()
        decoys = [np.asarray(d, float)[:2] for d in env.task.decoy_xy]
        return np.asarray(env.task.target_xyz(), float)[:2], decoys
    finally:
        env.close()


def ends(records, task, perturb):
    """One row per record: seed, success, mm from the target, mm from the nearest
    look-alike (None where the scene has none)."""
    rows = []
    for r in sorted(records, key=lambda r: r["seed"]):
        target, decoys = scene_targets(task, r["seed"], perturb)
        tcp = np.asarray(r["final_tcp_pos"], float)[:2]
        d_decoy = min(float(np.linalg.norm(tcp - d)) for d in decoys) * 1e3 if decoys else None
        rows.append({"seed": int(r["seed"]), "success": bool(r["success"]),
                     "target_mm": float(np.linalg.norm(tcp - target)) * 1e3,
                     "decoy_mm": d_decoy})
    return rows


def summary(rows):
    fails = [r for r in rows if not r["success"]]
    out = {"records": len(rows), "failures": len(fails)}
    with_decoy = [r for r in fails if r["decoy_mm"] is not None]
    for mm in NEAR_MM:
        out[f"failures_within_{mm:g}_mm_of_a_decoy"] = sum(r["decoy_mm"] < mm for r in with_decoy)
    for key in ("target_mm", "decoy_mm"):
        v = [r[key] for r in fails if r[key] is not None]
        out[f"failures_{key}_p10_p50_p90"] = (np.percentile(v, [10, 50, 90]).round(1).tolist()
                                              if v else None)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--eval", required=True, metavar="DIR",
                    help="an 04_rollout output folder (results.jsonl, eval_config.json)")
    ap.add_argument("--out", metavar="FILE.json", help="also write the rows and the summary")
    args = ap.parse_args(argv)
    try:            # results.jsonl read as 04_rollout resumes it (lib.eval_files.read_results)
        records, cfg = policy_outcomes(args.eval)
    except (ReportError, RolloutError) as e:
        raise SystemExit(f"error: {e}")
    except ValueError as e:
        raise SystemExit(f"error: --eval {args.eval}: eval_config.json is not JSON ({e})")
    if "task" not in cfg:
        raise SystemExit(f"error: --eval {args.eval}: eval_config.json has no field 'task'")
    task, perturb = cfg["task"], cfg.get("perturb") or []
    rows = ends(records, task, perturb)
    s = summary(rows)
    print(f"{task}, perturb {','.join(perturb) or 'none'}: {s['failures']} failures of "
          f"{s['records']} records")
    for mm in NEAR_MM:
        print(f"  ending within {mm:g} mm of a look-alike: {s[f'failures_within_{mm:g}_mm_of_a_decoy']}")
    print(f"  final xy distance, failures, p10/p50/p90 (mm): to the target "
          f"{s['failures_target_mm_p10_p50_p90']}, to the nearest look-alike "
          f"{s['failures_decoy_mm_p10_p50_p90']}")
    if args.out:
        atomic_write_json(args.out, {"eval": args.eval, "summary": s, "rows": rows})
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
