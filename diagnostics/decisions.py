"""Does the policy make the decisions its own history cannot? Offline, on held-out windows.

A copycat policy (Wen et al. 2020, "Fighting copycat agents") predicts the next actions
from the motion it has already made. That is right almost everywhere in a smooth
demonstration, so its loss is low, and wrong exactly where it matters: at the first
move (the history is the start hold; only the image says where the target is) and at
each switch of phase (the history is still the old phase; the image or the wrench says
it is time to change). This tool scores a checkpoint on those windows only.

For each validation window of a kind (below), it compares the xyz displacement that
the policy's first n_action predicted actions add up to (the part 04_rollout executes
before it replans) with the demonstration's, and with two policies that need no
network: "hold" (no motion) and "copy" (the last observed pose increment, repeated).
Kinds:
  start          the first window of each episode (newest observation = step 1);
  switch P>Q     the window whose newest observation is the first one in phase Q,
                 after phase P (01_collect's phase labels, e.g. peg 0>1: first contact).
With --context, also the windows around them (context_windows), to see where a policy
stops following the demonstration:
  phase 0, steps a-b   approach windows whose newest step is in a..b (2-4, 5-9, 10-19):
                       after the first move, is the approach continued or corrected?
  in phase Q           every window whose newest observation is in phase Q, past its
                       first step (e.g. the connector's touch search, phase 1);
  P>Q, k a..b          windows whose newest step is k steps after the episode's first
                       step of phase Q (negative: before it), k in -6..-4, -3..-1,
                       1..2, 3..5: does the policy start the new phase, or only
                       continue it once its history shows it (erase 1>2: the lift)?
Per kind it prints the median error |pred - demo| in mm, lateral (xy) and vertical (z)
apart, the median vertical displacement dz in mm, and the mean cosine of the lateral parts (over windows where the demonstration
moves more than MIN_MOVE_MM sideways). A policy
that reads the image has a cosine near 1 on "start"; a copycat has about 0 there and
the copy baseline's cosine on the switches.

Run:
    .venv/bin/python diagnostics/decisions.py --data data/connector/dataset.npz \
        --ckpt runs/connector_sota/ckpt.pt [more checkpoints]
About 10 s per checkpoint for 20 validation episodes on one core (a minute with --context).
"""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from lib import import_stage as _stage  # noqa: E402

N_ACTION = 8          # 04_rollout's default: actions executed per decision
MIN_MOVE_MM = 0.5     # cosines only where the demonstration moves at least this much
NOISE_SEED = 0        # the sampler's initial noise, fixed: two runs print the same


def decision_windows(ds, pairs):
    """{kind: pair ids} among `pairs`: 'start' and one 'switch P>Q' per phase change."""
    newest = np.asarray(ds.obs_idx)[pairs, -1].astype(np.int64)
    step, phase = np.asarray(ds.step), np.asarray(ds.phase)
    out = {"start": pairs[step[newest] == 1]}
    prev = np.maximum(newest - 1, 0)                # the step before, in the same episode
    change = (step[newest] >= 1) & (phase[newest] != phase[prev])
    for a, b in sorted(set(zip(phase[prev][change].tolist(), phase[newest][change].tolist()))):
        out[f"switch {a}>{b}"] = pairs[change & (phase[prev] == a) & (phase[newest] == b)]
    return {k: v for k, v in out.items() if len(v)}


APPROACH_BINS = ((2, 4), (5, 9), (10, 19))             # newest step, phase 0
SWITCH_BINS = ((-6, -4), (-3, -1), (1, 2), (3, 5))     # newest step - first step of phase Q


def context_windows(ds, pairs):
    """{kind: pair ids} among `pairs` for the kinds of --context (module docstring)."""
    newest = np.asarray(ds.obs_idx)[pairs, -1].astype(np.int64)
    step, phase = np.asarray(ds.step), np.asarray(ds.phase)
    episode = np.cumsum(step == 0) - 1                  # frames are stored episode by episode
    prev = np.maximum(newest - 1, 0)
    st, ph, ep = step[newest], phase[newest], episode[newest]
    out = {}
    for a, b in APPROACH_BINS:
        out[f"phase 0, steps {a}-{b}"] = pairs[(ph == 0) & (st >= a) & (st <= b)]
    for q in sorted(set(ph.tolist()) - {0}):
        out[f"in phase {q}"] = pairs[(ph == q) & (phase[prev] == q) & (st >= 1)]
    # the first frame of each phase in each episode, and the phase before it
    first = np.flatnonzero((step >= 1) & (phase != np.roll(phase, 1)))
    for a_ph, q in sorted(set(zip(phase[first - 1].tolist(), phase[first].tolist()))):
        at = {int(episode[i]): int(i) for i in first if phase[i - 1] == a_ph and phase[i] == q}
        k = np.array([newest[j] - at[e] if e in at else 10 ** 6 for j, e in enumerate(ep)])
        for a, b in SWITCH_BINS:
            out[f"{a_ph}>{q}, k {a}..{b}"] = pairs[(k >= a) & (k <= b)]
    return {k: v for k, v in out.items() if len(v)}


def displacements(ds, pairs, n_action=N_ACTION):
    """(demo, copy) xyz displacements (n, 3) in m over the first n_action actions."""
    act = np.asarray(ds.action, np.float64)[np.asarray(ds.act_idx)[pairs, :n_action], :3]
    last = np.asarray(ds.pose, np.float64)[np.asarray(ds.obs_idx)[pairs, -1], :3]
    return act.sum(axis=1), n_action * last


def score(pred, demo, min_move_m=MIN_MOVE_MM / 1000):
    """dict(err_xy_mm, err_z_mm: median |pred - demo| of the lateral and the vertical part;
    cos_xy: mean cosine of the lateral parts, where the demonstration's moves > min_move).
    Lateral and vertical apart: a constant descent makes any xyz cosine look good."""
    pred, demo = np.asarray(pred, np.float64), np.asarray(demo, np.float64)
    a, b = pred[:, :2], demo[:, :2]
    moving = np.linalg.norm(b, axis=1) > min_move_m
    cos = ((a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1),
                                       1e-12))[moving]
    return dict(err_xy_mm=float(np.median(1000 * np.linalg.norm(a - b, axis=1))),
                err_z_mm=float(np.median(1000 * np.abs(pred[:, 2] - demo[:, 2]))),
                dz_mm=float(np.median(1000 * pred[:, 2])),
                cos_xy=float(cos.mean()) if moving.any() else float("nan"),
                n=len(pred), n_moving=int(moving.sum()))


@torch.no_grad()
def predict(policy, normalizer, ds, pairs, n_action=N_ACTION, batch=32):
    """The policy's xyz displacement (n, 3) in m over its first n_action actions, per
    window. The windows are batched as in training (03_train.BatchMaker: distinct frames
    encoded once, features normalised by the checkpoint's normaliser)."""
    maker = _stage("03_train").BatchMaker(ds, normalizer)
    g = torch.Generator().manual_seed(NOISE_SEED)
    out = []
    for a in range(0, len(pairs), batch):
        bt = maker.make(np.asarray(pairs[a:a + batch]))
        Z_fused, _ = policy.fuse(policy.encode_frames(bt.img)[bt.inv], bt.force, bt.pose)
        x = policy.sample(Z_fused, generator=g).float().numpy().astype(np.float64)
        act = normalizer.unnormalize("action", x)                 # (b, T_h, 10)
        out.append(act[:, :n_action, :3].sum(axis=1))
    return np.concatenate(out)


def plot_first_moves(panels, path):
    """One panel per checkpoint: each start window's xy displacement over the executed
    actions, the demonstration's (grey) and the policy's (red), both from the origin,
    in mm. panels: [(title, demo (n, 3), pred (n, 3))]."""
    from lib.files import pyplot, save_figure
    plt = pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.8), squeeze=False)
    lim = max(np.abs(1000 * np.r_[d[:, :2], q[:, :2]]).max() for _, d, q in panels) * 1.1
    for ax, (title, demo, pred) in zip(axes[0], panels):
        for d, q in zip(1000 * demo[:, :2], 1000 * pred[:, :2]):
            ax.annotate("", d, (0, 0), arrowprops=dict(arrowstyle="->", color="0.6", lw=1.2))
            ax.annotate("", q, (0, 0), arrowprops=dict(arrowstyle="->", color="tab:red", lw=1.0))
            ax.plot(*np.c_[d, q], ":", color="tab:red", lw=0.6)    # which arrow is whose
        sc = score(pred, demo)
        ax.set_title(f"{title}\ncos {sc['cos_xy']:+.2f}, error {sc['err_xy_mm']:.1f} mm", fontsize=9)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.axhline(0, color="0.85", lw=0.5)
        ax.axvline(0, color="0.85", lw=0.5)
        ax.set_xlabel("x (mm, world)")
    axes[0][0].set_ylabel("y (mm, world)")
    fig.suptitle("First move, 8 executed actions: demonstration (grey) vs policy (red)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, bbox_inches="tight")


def evaluate(policy, normalizer, ds, pairs, n_action=N_ACTION, context=False):
    """{kind: {'policy'|'hold'|'copy'|'demo': score}} on the decision windows among
    `pairs` (and the context windows, with context=True). 'demo' scores the
    demonstration against itself: only its dz (the demonstrated descent or lift) says
    anything."""
    res = {}
    kinds = decision_windows(ds, pairs)
    if context:
        kinds.update(context_windows(ds, pairs))
    for kind, ids in kinds.items():
        demo, copy = displacements(ds, ids, n_action)
        res[kind] = {"policy": score(predict(policy, normalizer, ds, ids, n_action), demo),
                     "hold": score(np.zeros_like(demo), demo),
                     "copy": score(copy, demo),
                     "demo": score(demo, demo)}
    return res


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="dataset.npz of 02_preprocess")
    p.add_argument("--ckpt", nargs="+", required=True, help="checkpoints of 03_train")
    p.add_argument("--split", choices=("val", "train"), default="val",
                   help="windows of the validation episodes (default) or of the training ones")
    p.add_argument("--n-action", type=int, default=N_ACTION, help="actions summed per decision")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--context", action="store_true",
                   help="also score the windows around the decisions: later approach steps, "
                        "every window in each phase, and the steps before and after each switch")
    p.add_argument("--plot", metavar="PNG",
                   help="also draw each checkpoint's first moves beside the demonstration's")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    pre, rollout = _stage("02_preprocess"), _stage("04_rollout")
    if not os.path.exists(args.data):
        raise SystemExit(f"error: --data {args.data}: file not found")
    try:
        ds = pre.load_dataset(args.data)
    except pre.PreprocessError as e:
        raise SystemExit(f"error: --data: {e}")
    pairs = np.asarray(ds.val_pairs if args.split == "val" else ds.train_pairs, np.int64)
    if len(pairs) == 0:
        raise SystemExit(f"error: --data {args.data}: no {args.split} windows")
    if not 1 <= args.n_action <= int(ds.meta["T_h"]):
        raise SystemExit(f"error: --n-action {args.n_action}: must be in 1..T_h={ds.meta['T_h']}")
    panels = []
    for path in args.ckpt:
        try:
            policy, normalizer, ckpt, _ = rollout.load_checkpoint(path)
        except rollout.RolloutError as e:
            raise SystemExit(f"error: {e}")
        print(f"{path} (step {ckpt['step']}, {args.split} windows; per policy: median "
              f"error xy, z in mm, mean cosine xy; then the median dz in mm of the "
              f"policy and of the demonstration):")
        for kind, r in evaluate(policy, normalizer, ds, pairs, args.n_action, args.context).items():
            cells = " | ".join(f"{who} {s['err_xy_mm']:5.2f} {s['err_z_mm']:5.2f} {s['cos_xy']:+.2f}"
                               for who, s in r.items() if who != "demo")
            print(f"  {kind:16s} n {r['policy']['n']:4d} ({r['policy']['n_moving']:4d} move in xy)"
                  f"  {cells} | dz {r['policy']['dz_mm']:+6.2f} / {r['demo']['dz_mm']:+6.2f}",
                  flush=True)
        if args.plot:
            ids = decision_windows(ds, pairs)["start"]
            panels.append((f"{os.path.basename(os.path.dirname(os.path.abspath(path)))} "
                           f"step {ckpt['step']}", displacements(ds, ids, args.n_action)[0],
                           predict(policy, normalizer, ds, ids, args.n_action)))
    if args.plot:
        plot_first_moves(panels, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
