"""Does the OT plan look at the hole? Patch weights on approach frames against the hole's footprint.

SO-TA's read-out of the image is the effective patch weight of eq. (sota_merge),
zeta_p = sum_l gamma_l Pi_{l,p}. If the policy uses the image to find the hole, the
weight should sit on the patches that show it. This diagnostic replays validation
demonstrations through a checkpoint (05_explain.explain_steps: the windows exactly as
in training) and, on every approach frame (phase 0, before the first touch), compares
zeta with where the hole is in that frame:

- the hole's footprint: the opening and its 5 mm rim band (+-15 mm in the hole frame, on
  the block top) projected through the wrist camera's model (lib/camera.camera_pose,
  checked against Env.wrist_view) into the policy's S x S image, then onto the h x w
  patch grid (patch p covers an (S/h) x (S/w) cell, row-major as sota.py flattens it).
  The hole's pose comes from rebuilding the scene from the episode's seed: privileged, as a
  measurement only; the policy never sees it;
- focus: the share of zeta on the footprint's patches, divided by their share under
  uniform weights (n_hole / N_patch). 1 means no preference, N_patch / n_hole the most;
- contrast: zeta's max / min over the patches of a frame.

By eq. (sota_merge) with uniform beta, zeta_p / beta_p is a gamma-weighted average of
the supplies gamma_l, so zeta can be no more uneven than the sub-query weights gamma
allow (05_explain's docstring): a flat gamma gives a flat zeta whatever the plan does.

Also the leave-one-out modal ratios (eq. modal_ratio) per phase over the same episodes,
and a figure: approach frames of several episodes, each with the footprint's patches
outlined over its zeta heatmap.

Run:
    .venv/bin/python diagnostics/ot_focus.py --ckpt runs/peg_sota/ckpt.pt \
        --data data/peg/dataset.npz --episodes 20 --out runs/peg_sota/ot_focus
writes ot_focus.json and ot_focus.png there. About 1 min for 20 episodes on 2 cores.
"""
import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from lib import import_stage  # noqa: E402
from lib.checkpoint import CheckpointError, load_policy  # noqa: E402
from lib.dataset_files import source_episode  # noqa: E402
from lib.files import atomic_write_json  # noqa: E402
from lib.camera import (HOLE_FOOTPRINT_HALF_M, camera_pose, hole_lattice,  # noqa: E402
                        in_view, to_camera)

C = import_stage("01_collect")
pre = import_stage("02_preprocess")
X = import_stage("05_explain")

FOOTPRINT_GRID = 13           # points per side of the projected lattice
# The first move's frames: the xy servo closes the 20-40 mm in about 2 s, then the peg
# descends over the hole for 10-14 s. So most approach frames show the hole under the peg;
# the frames of steps 1..EARLY_STEPS are those where it is still off to one side and the
# image says which way to go. They are reported apart, and drawn.
EARLY_STEPS = 10


def hole_pixels(tcp_pos, tcp_quat, task, size):
    """(n, 2) pixel (row, col) of the hole footprint's lattice points in the S x S wrist
    image at this TCP pose; points outside the image are dropped. Image up = camera x,
    right = camera y (Env.wrist_view); the field of view is CAMERA_FOV_DEG on both axes."""
    eye, Rc = camera_pose(tcp_pos, tcp_quat, task.tool_tip_in_hand_m)
    d = to_camera(hole_lattice(task, HOLE_FOOTPRINT_HALF_M, FOOTPRINT_GRID), eye, Rc)
    d = d[in_view(d)]
    lim = math.tan(math.radians(C.CAMERA_FOV_DEG / 2))
    row = (1.0 - d[:, 0] / d[:, 2] / lim) / 2.0 * size
    col = (1.0 + d[:, 1] / d[:, 2] / lim) / 2.0 * size
    ok = (row < size) & (col < size)          # in view but on the image's far edge
    return np.stack([row[ok], col[ok]], -1)


def footprint_patches(pixels, size, grid_hw):
    """Pixel (row, col) points -> the sorted patch indices (row-major on grid_hw) they fall in."""
    h, w = grid_hw
    r = np.clip((pixels[:, 0] * h / size).astype(int), 0, h - 1)
    c = np.clip((pixels[:, 1] * w / size).astype(int), 0, w - 1)
    return np.unique(r * w + c)


def episode_focus(policy, normalizer, path, grid_hw):
    """One demonstration -> dict of per-approach-frame arrays and the per-step ratios."""
    arrays, meta = C.load_episode(path)
    env = C.make_env(meta["task"], int(meta["seed"]), 8)
    env.render_enabled = False
    env.reset()
    task = env.task
    try:
        expl = X.explain_episode(policy, normalizer, arrays, task=meta["task"])
        S = int(policy.cfg.image_size)
        focus, contrast, share, patches, early = [], [], [], [], []
        for k in np.flatnonzero(expl.phase == 0):
            px = hole_pixels(arrays["tcp_pos"][k], arrays["tcp_quat"][k], task, S)
            if not len(px):
                continue
            P = footprint_patches(px, S, grid_hw)
            z = expl.zeta[k] / expl.zeta[k].sum()
            share.append(z[P].sum())
            focus.append(z[P].sum() / (len(P) / z.size))
            contrast.append(z.max() / max(z.min(), 1e-12))
            patches.append((k, P))
            early.append(1 <= k <= EARLY_STEPS)
    finally:
        env.close()
    return dict(expl=expl, focus=np.array(focus), contrast=np.array(contrast),
                share=np.array(share), patches=patches, early=np.array(early, bool))


def draw(rows, grid_hw, path):
    """Up to 8 episodes: an early approach frame (step 2: the hole still off to one side),
    RGB with its zeta heatmap over it and the hole's patches outlined."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle
    rows = rows[:8]
    fig, axes = plt.subplots(2, len(rows), figsize=(2.2 * len(rows), 4.6), squeeze=False)
    h, w = grid_hw
    for j, (name, expl, (k, P), f) in enumerate(rows):
        img = expl.frames[k]
        S = img.shape[0]
        z = expl.zeta[k].reshape(h, w)
        axes[0, j].imshow(img)
        axes[0, j].set_title(f"{name}\nstep {k}", fontsize=7)
        axes[1, j].imshow(img)
        axes[1, j].imshow(z, cmap="inferno", alpha=0.55, extent=(0, S, S, 0),
                          vmin=z.min(), vmax=z.max())
        for p in P:
            r, c = divmod(int(p), w)
            axes[1, j].add_patch(Rectangle((c * S / w, r * S / h), S / w, S / h, fill=False,
                                           edgecolor="cyan", lw=1.2))
        axes[1, j].set_title(f"focus {f:.2f}, max/min {z.max() / max(z.min(), 1e-12):.2f}",
                             fontsize=7)
        for a in axes[:, j]:
            a.set_xticks([]); a.set_yticks([])
    axes[0, 0].set_ylabel("wrist RGB", fontsize=8)
    axes[1, 0].set_ylabel("zeta (own range), hole patches", fontsize=8)
    fig.suptitle("Where the OT plan weighs the image on approach frames (cyan: the hole's patches)",
                 fontsize=9)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="checkpoint of 03_train (sota or ca fusion)")
    ap.add_argument("--data", required=True, help="dataset.npz of 02_preprocess (its validation episodes)")
    ap.add_argument("--episodes", type=int, default=20, help="validation episodes to replay")
    ap.add_argument("--out", required=True, help="folder for ot_focus.json and ot_focus.png")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: must be at least 1")
    try:
        policy, normalizer, ckpt = load_policy(args.ckpt)
    except CheckpointError as e:
        raise SystemExit(f"error: --ckpt: {e}")
    if policy.fusion == "concat":
        raise SystemExit("error: --ckpt: a concat policy has no patch weights to measure")
    try:
        meta = pre.dataset_meta(args.data)
    except pre.PreprocessError as e:
        raise SystemExit(f"error: --data: {e}")
    if meta.get("task") != "peg":
        raise SystemExit(f"error: --data: task {meta.get('task')!r}; the footprint is the peg's hole")
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as e:
        raise SystemExit(f"error: --out {args.out}: {e.strerror}")
    grid_hw = tuple(policy.cfg.grid)
    files = [source_episode(meta, args.data, f) for f in meta["val_episodes"]][:args.episodes]
    from tqdm import tqdm
    per_ep, rows, ratios, phases = [], [], [], []
    for f in tqdm(files, desc="ot focus", unit="ep"):
        r = episode_focus(policy, normalizer, f, grid_hw)
        name = os.path.basename(f).replace("episode_", "ep ").replace(".npz", "")
        ratios.append(r["expl"].ratios)
        phases.append(r["expl"].phase)
        if len(r["focus"]):
            per_ep.append(dict(episode=os.path.basename(f), frames=len(r["focus"]),
                               focus_mean=float(r["focus"].mean()),
                               focus_early_mean=float(r["focus"][r["early"]].mean())
                               if r["early"].any() else None,
                               share_mean=float(r["share"].mean()),
                               contrast_median=float(np.median(r["contrast"]))))
            j = min(2, len(r["patches"]) - 1)           # step 2 where the approach has it
            rows.append((name, r["expl"], r["patches"][j], float(r["focus"][j])))
    ratios, phases = np.concatenate(ratios), np.concatenate(phases)
    by_phase = {}
    for p in np.unique(phases):
        m = ratios[phases == p].mean(0)
        by_phase[X.phase_name(int(p), "peg")] = dict(zip(("force", "pose", "vision"),
                                                         map(float, m)), frames=int((phases == p).sum()))
    fm = np.array([e["focus_mean"] for e in per_ep])
    res = dict(ckpt=os.path.abspath(args.ckpt), step=int(ckpt["step"]), episodes=len(files),
               approach_frames=int(sum(e["frames"] for e in per_ep)),
               focus_mean=float(fm.mean()), focus_min_episode=float(fm.min()),
               focus_early_mean=float(np.mean([e["focus_early_mean"] for e in per_ep
                                               if e["focus_early_mean"] is not None])),
               early_steps=EARLY_STEPS,
               focus_max_episode=float(fm.max()),
               share_on_hole_mean=float(np.mean([e["share_mean"] for e in per_ep])),
               contrast_median=float(np.median([e["contrast_median"] for e in per_ep])),
               modal_ratios_by_phase=by_phase, per_episode=per_ep,
               grid=list(grid_hw), footprint_half_m=HOLE_FOOTPRINT_HALF_M)
    atomic_write_json(os.path.join(args.out, "ot_focus.json"), res)
    draw(rows, grid_hw, os.path.join(args.out, "ot_focus.png"))
    print(f"{len(files)} episodes, {res['approach_frames']} approach frames: focus on the hole "
          f"{res['focus_mean']:.2f} (1 = uniform; per episode {res['focus_min_episode']:.2f}-"
          f"{res['focus_max_episode']:.2f}; steps 1-{EARLY_STEPS} {res['focus_early_mean']:.2f}), "
          f"zeta share on the hole's patches "
          f"{res['share_on_hole_mean']:.3f}, zeta max/min median {res['contrast_median']:.2f}")
    for ph, v in by_phase.items():
        print(f"  {ph:10s} force {v['force']:.3f}  pose {v['pose']:.3f}  vision {v['vision']:.3f}  "
              f"({v['frames']} frames)")
    print(f"wrote {os.path.join(args.out, 'ot_focus.json')} and ot_focus.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
