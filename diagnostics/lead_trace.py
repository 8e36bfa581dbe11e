"""Replay a policy's rollout and print how far its targets lead the TCP, step by step.

A force abort says only that the filtered |f| passed 5 N. The impedance law turns a
target that leads the TCP into a force (K = 1,500 N/m in x and y: 3.3 mm of lateral lead
is 5 N against a wall), so the lead at the moment of the trip says which way the policy
was pushing. This tool reruns 04_rollout.rollout_episode on the given seeds (same scene,
same decision noise, so the outcome is the evaluation's) with a logging wrapper around
Env.step, and prints the last steps of each: the lead (target - TCP, world frame, mm),
the filtered F/T force (TCP frame, N), the TCP height and, where the task has a target
point, the tool's lateral offset from it (analysis only, never observed). `--mask` zero-masks
inputs at evaluation as 04_rollout's does: how does a policy without touch close the gap?

Run:
    .venv/bin/python diagnostics/lead_trace.py --ckpt runs/peg_concat/ckpt.pt --seeds 1000,1003
    .venv/bin/python diagnostics/lead_trace.py --ckpt runs/peg_sota/ckpt.pt --seeds 1000 --mask force
prints, per seed, the outcome and e.g.
      t  10.58 s  lead x -3.16 y  0.11 z -2.04 mm   f x -5.04 y  0.29 z  0.49 N   z 20.56 mm  off  0.42 mm  force
and with --out FILE.json also writes every step. About 10 s per seed on one core.
"""
import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                           # noqa: E402


def traced(env):
    """Wrap env.step in place; -> the list it appends one dict per control step to:
    target (commanded, m), tcp (m), ft (filtered F/T, TCP frame, N and N m), t (s), status,
    offset (|Task.target_offset_m()|, m, or None where the task has no target point)."""
    log = []
    step = env.step

    def logged(pos, quat, grip):
        obs = step(pos, quat, grip)
        log.append({"target": np.asarray(pos, float).tolist(), "tcp": obs["tcp_pos"].tolist(),
                    "ft": np.asarray(obs["wrench"], float).tolist(), "t": float(env.t),
                    "status": env.status, "offset": lateral_offset(env)})
        return obs
    env.step = logged
    return log


def lateral_offset(env):
    off = env.task.target_offset_m()
    return None if off is None else float(np.hypot(*off))


def trace_line(e):
    lead = 1000 * (np.asarray(e["target"]) - np.asarray(e["tcp"]))
    f = e["ft"]
    return (f"  t {e['t']:6.2f} s  lead x {lead[0]:5.2f} y {lead[1]:5.2f} z {lead[2]:5.2f} mm   "
            f"f x {f[0]:5.2f} y {f[1]:5.2f} z {f[2]:5.2f} N   z {1000 * e['tcp'][2]:6.2f} mm  "
            + (f"off {1000 * e['offset']:5.2f} mm  " if e.get("offset") is not None else "")
            + f"{e['status']}")


def main(argv=None):
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="checkpoint written by 03_train")
    ap.add_argument("--seeds", required=True, help="comma list of held-out scene seeds")
    ap.add_argument("--last", type=int, default=12, help="steps to print before the end "
                    "(0: only the outcome)")
    ap.add_argument("--out", default=None, help="JSON file for every step of every seed")
    ap.add_argument("--mask", default="", help="zero-mask these inputs at evaluation, as "
                    "04_rollout --mask (comma list of force, image, pose)")
    args = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--seeds {args.seeds!r}: expected a comma list of integers")
    if args.last < 0:
        ap.error(f"--last {args.last}: must be >= 0")
    if not os.path.exists(args.ckpt):
        ap.error(f"--ckpt {args.ckpt}: file not found")
    import torch
    import sota
    from lib.eval_cli import parse_list
    from lib.eval_files import RolloutError, load_checkpoint
    C, R = import_stage("01_collect"), import_stage("04_rollout")
    torch.set_num_threads(1)
    try:                                    # the same checks as 04_rollout's --mask
        extra = parse_list(args.mask, set(sota.MASKABLE), "--mask")
        policy, normalizer, ckpt, mask = load_checkpoint(args.ckpt, extra_mask=extra)
    except RolloutError as e:
        ap.error(str(e))
    if mask:
        print(f"zero-masked at evaluation: {', '.join(mask)}")
    out = {}
    for seed in seeds:
        env = C.make_env(ckpt["task"], seed=seed, image_size=int(ckpt["image_size"]))
        log = traced(env)
        try:
            r = R.rollout_episode(policy, normalizer, ckpt, seed, int(policy.cfg.N_infer),
                                  R.task_n_action(ckpt["task"]), C.TIMEOUT_S, env=env)
        finally:
            env.close()
        print(f"seed {seed}: {r['reason']} at {r['time_s']:.2f} s, max |f| {r['max_force_n']:.2f} N")
        if args.last > 0:                   # log[-0:] would be the whole log
            print("\n".join(trace_line(e) for e in log[-args.last:]))
        out[str(seed)] = {"result": {k: r[k] for k in ("success", "reason", "time_s", "max_force_n")},
                          "steps": log}
    if args.out:
        from lib.files import atomic_write_json
        atomic_write_json(args.out, out)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
