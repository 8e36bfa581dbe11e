"""Where does a failing erase policy leave its last ink, and could its camera see it?

Most of the erase policy's held-out failures are timeouts with one or two of the 40
marks left (docs/notebook/erase.md, 2026-12-23 evening). This tool runs the policy in
closed loop on the given seeds, exactly as 04_rollout does (its Episode, batch 1, the
task's clamps), and at every control step also renders the wrist camera's segmentation
and depth at the policy's size (diagnostics/erase_visibility.py's buffers) to record,
for the marks still inked:

  seen         whether any of them is in the frame and not occluded (the depth test);
  ink px       the pixels of ink in the frame;
  nearest      the TCP's xy distance to the nearest of them (mm), and the normal force.

Per left mark it also says where it lies in the blob, in the true surface's (s, u)
(arc, axis): its distance outside the other marks' extent along each (0 when inside),
and the TCP's closest approach split the same way: the step with the smallest shortfall
max(|ds| - 10 mm, |du| - 15 mm) against the pad's half sizes, and that step's |ds|, |du|.
A shortfall above 0 on every step means the pad was never over the mark, at any force.

Per seed it prints the outcome, the marks left, each left mark's rank by distance from
the blob's centre (40 = the outermost of the 40), how close the TCP came to it over the
whole episode and the largest force while within 5 mm of it (the erase rule needs the
pad over it with more than 2 N), and, over the steps after the last mark that was
erased, the share with a left mark seen, with ink in the frame, and in contact.
Privileged scene state, for diagnosis only: the policy never sees any of it.

Run (about 1-2 min a seed for a timeout, one core):
    .venv/bin/python diagnostics/erase_last_mark.py --ckpt runs/erase_sota/ckpt.pt --seeds 1002,1003
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                           # noqa: E402
from diagnostics.erase_visibility import (ink_bodies, marks_seen, parse_seeds,  # noqa: E402
                                          wrist_buffers)
from tasks.erase import PAD_HALF_M                     # noqa: E402

NEAR_MARK_M = 0.005     # "over the mark": the TCP within 5 mm of it in xy
CONTACT_N = 0.5         # in contact: the pad-surface normal force above 0.5 N


def traced_episode(ro, policy, normalizer, ckpt, seed, settings):
    """One closed-loop episode (04_rollout.Episode) with a per-step trace -> (result, trace)."""
    trace = []

    def observe(ep, obs):
        task = ep.env.task
        left = ~task.erased
        seg, depth, view, proj = wrist_buffers(ep.env)
        pts = task.marks_world[left]
        log = task._contact_log
        trace.append(dict(
            left=left.copy(), tcp=np.asarray(obs["tcp_pos"], float).copy(),
            seen=bool(marks_seen(pts, depth, view, proj).any()) if len(pts) else False,
            ink_px=int(np.isin(seg, ink_bodies(task)).sum()),
            force=float(log[-1][1]) if log else 0.0))

    ep = ro.Episode(policy, normalizer, ckpt, seed, settings["n_infer"], settings["n_action"],
                    settings["timeout_s"], task=settings["task"], observe=observe)
    try:
        out = ep.run()
        task = ep.env.task
        marks, centre = task.marks_world.copy(), task.surface.point(*task.blob_centre_su)
        surface = task.surface
    finally:
        ep.close()
    return out, trace, marks, centre, surface


def outside_extent(v, m):
    """How far (m) coordinate v[m] lies outside the range of the other entries of v."""
    rest = np.delete(v, m)
    return float(max(v[m] - rest.max(), rest.min() - v[m], 0.0))


def summarize_seed(out, trace, marks, centre, surface):
    """The per-seed figures of the module docstring -> dict."""
    left_end = trace[-1]["left"]
    tcp = np.array([t["tcp"] for t in trace])
    force = np.array([t["force"] for t in trace])
    n_left = np.array([t["left"].sum() for t in trace])
    # the step after which nothing more was erased
    changed = np.flatnonzero(np.diff(n_left) != 0)
    last = int(changed[-1]) + 1 if len(changed) else 0
    after = trace[last:]
    rank = np.argsort(np.argsort(np.linalg.norm(marks[:, :2] - centre[:2], axis=1))) + 1
    ms, mu, _ = surface.coords(marks)
    ts, tu, _ = surface.coords(tcp)
    pad_s, pad_u = PAD_HALF_M[0], PAD_HALF_M[1]
    left_rows = []
    for m in np.flatnonzero(left_end):
        d = np.linalg.norm(tcp[:, :2] - marks[m, :2], axis=1)
        near = d < NEAR_MARK_M
        ds, du = np.abs(ts - ms[m]), np.abs(tu - mu[m])
        k = int(np.argmin(np.maximum(ds - pad_s, du - pad_u)))
        left_rows.append(dict(rank=int(rank[m]), closest_mm=1000 * float(d.min()),
                              force_near_n=float(force[near].max()) if near.any() else None,
                              out_s_mm=1000 * outside_extent(ms, m), out_u_mm=1000 * outside_extent(mu, m),
                              best_ds_mm=1000 * float(ds[k]), best_du_mm=1000 * float(du[k]),
                              shortfall_mm=1000 * float(max(ds[k] - pad_s, du[k] - pad_u))))
    return dict(seed=out["seed"], reason=out["reason"], n_left=int(left_end.sum()),
                last_erase_step=last, steps=len(trace), left=left_rows,
                seen_after=float(np.mean([t["seen"] for t in after])) if after else 0.0,
                ink_after=float(np.mean([t["ink_px"] > 0 for t in after])) if after else 0.0,
                contact_after=float(np.mean([t["force"] > CONTACT_N for t in after])) if after else 0.0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="an erase checkpoint written by 03_train")
    ap.add_argument("--seeds", default="1002,1003", help="seeds: 1000-1009 or 1,2,3")
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError:
        raise SystemExit(f"error: --seeds {args.seeds!r}: expected e.g. 1000-1009 or 1,2,3")
    import torch
    torch.set_num_threads(1)
    ro = import_stage("04_rollout")
    from lib.eval_files import load_checkpoint
    try:
        policy, normalizer, ckpt, _ = load_checkpoint(args.ckpt)
    except ro.RolloutError as e:
        raise SystemExit(f"error: {e}")
    C = import_stage("01_collect")
    if not hasattr(C.task_class(ckpt["task"]), "_draw_marks"):
        raise SystemExit(f"error: --ckpt {args.ckpt}: task '{ckpt['task']}' has no ink marks")
    settings = dict(task=ckpt["task"], n_infer=int(policy.cfg.N_infer),
                    n_action=ro.task_n_action(ckpt["task"]), timeout_s=C.TIMEOUT_S)
    print("seed, outcome, marks left: (rank from the centre, closest TCP mm, most N within 5 mm; "
          "outside the other marks along s / u mm; the pad's best pass |ds| / |du| mm, shortfall mm); "
          "after the last erasure: steps, share with a left mark seen / ink in view / in contact")
    for s in seeds:
        out, trace, marks, centre, surface = traced_episode(ro, policy, normalizer, ckpt, s, settings)
        r = summarize_seed(out, trace, marks, centre, surface)
        left = "; ".join(f"({m['rank']}, {m['closest_mm']:.1f}, "
                         f"{'-' if m['force_near_n'] is None else format(m['force_near_n'], '.1f')}; "
                         f"out {m['out_s_mm']:.1f} / {m['out_u_mm']:.1f}; pass {m['best_ds_mm']:.1f} / "
                         f"{m['best_du_mm']:.1f}, {m['shortfall_mm']:+.1f})"
                         for m in r["left"])
        print(f"  {s}  {r['reason']:8s}  left {r['n_left']}: {left or '-'}  after step "
              f"{r['last_erase_step']}: {r['steps'] - r['last_erase_step']} steps, seen "
              f"{r['seen_after']:.0%} / ink {r['ink_after']:.0%} / contact {r['contact_after']:.0%}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
