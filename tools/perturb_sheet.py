"""What the visual perturbations look like, and a check that they are visual only.

The perturbation experiment (tools/experiments.py) evaluates policies trained on clean
demonstrations under 01_collect's visual perturbations (paper Sec. VII-B, "Generalization
under visual perturbation": illumination, distractor pegs, partial occlusion of the
socket). This tool draws the wrist camera's first frame of a few seeds, one row per seed,
one column per condition (clean, each perturbation alone, all combined), into one PNG,
and replays the scripted expert on one seed with and without all perturbations: the
perturbations must change the pixels and nothing else (same outcome, same TCP
trajectory and wrench, bit for bit), or a drop in success would not be a visual effect.

Run:
    .venv/bin/python tools/perturb_sheet.py --out runs/experiments/perturbation_sheet.png \
        --seeds 1000,1001,1002
prints the PNG path and one line for the physics check, e.g.
    physics unchanged by light,distractor,occlusion (seed 1000, expert): True (success
    both, 90 steps; tcp_pos, tcp_quat, wrench, phase identical; rgb differs)
and exits 1 if the check fails. About 3 s on one shared core (two expert episodes at
16 px, 15 renders).
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                                   # noqa: E402
from lib.files import pyplot, save_figure                      # noqa: E402

SHEET_PX = 128                 # rendered wrist image size in the sheet (policy: 80 px)
CHECK_IMAGE_PX = 16            # the physics check does not look at the pixels much
PHYSICS_KEYS = ("tcp_pos", "tcp_quat", "wrench", "gripper_force", "gripper_pos", "phase", "t",
                "action_pos", "action_quat")


def _collect():
    return import_stage("01_collect")


def conditions():
    """[(label, perturb tuple)]: clean, each perturbation alone, all combined."""
    kinds = tuple(_collect().PERTURBATIONS)
    return [("clean", ())] + [(k, (k,)) for k in kinds] + [("all combined", kinds)]


def first_frames(seeds, task="peg", size=SHEET_PX):
    """{(seed, label): (size, size, 3) uint8}: the wrist image after reset (the scene the
    policy sees first), rendered at `size` px."""
    c = _collect()
    out = {}
    for seed in seeds:
        for label, perturb in conditions():
            env = c.make_env(task, seed=int(seed), image_size=size, perturb=perturb)
            try:
                env.reset()
                out[(int(seed), label)] = env.render_wrist(size)
            finally:
                env.close()
    return out


def physics_unchanged(seed, task="peg", image_size=CHECK_IMAGE_PX):
    """Replay the expert on `seed` clean and with every perturbation. -> dict(same: bool,
    outcome of each, steps, which arrays differ, rgb_differs)."""
    c = _collect()
    a, ma = c.run_episode(task, seed=int(seed), image_size=image_size, perturb=c.PERTURBATIONS)
    b, mb = c.run_episode(task, seed=int(seed), image_size=image_size)
    differ = [k for k in PHYSICS_KEYS if k in a and not np.array_equal(a[k], b[k])]
    same = not differ and ma["status"] == mb["status"]
    return {"seed": int(seed), "same": bool(same), "status_perturbed": ma["status"],
            "status_clean": mb["status"], "steps_perturbed": int(ma["steps"]),
            "steps_clean": int(mb["steps"]), "differ": differ,
            "rgb_differs": bool(not np.array_equal(a["rgb"], b["rgb"])),
            "perturb": list(c.PERTURBATIONS)}


def physics_line(chk):
    """One line for a reader: the check's verdict and what it compared."""
    detail = (f"{chk['status_clean']} both, {chk['steps_clean']} steps" if
              chk["status_clean"] == chk["status_perturbed"] and
              chk["steps_clean"] == chk["steps_perturbed"] else
              f"clean {chk['status_clean']} in {chk['steps_clean']} steps, perturbed "
              f"{chk['status_perturbed']} in {chk['steps_perturbed']} steps")
    arrays = ("; differ: " + ", ".join(chk["differ"])) if chk["differ"] else \
        "; tcp_pos, tcp_quat, wrench, phase identical"
    return (f"physics unchanged by {','.join(chk['perturb'])} (seed {chk['seed']}, expert): "
            f"{chk['same']} ({detail}{arrays}; rgb {'differs' if chk['rgb_differs'] else 'SAME'})")


def perturbation_sheet(path, seeds, task="peg", size=SHEET_PX, check_seed=None):
    """Write the contact sheet PNG and return the physics check of check_seed (default:
    the first seed), whose verdict is printed under the sheet."""
    plt = pyplot()
    seeds = [int(s) for s in seeds]
    frames = first_frames(seeds, task, size)
    chk = physics_unchanged(seeds[0] if check_seed is None else check_seed, task)
    conds = conditions()
    fig, axes = plt.subplots(len(seeds), len(conds), figsize=(2.1 * len(conds), 2.2 * len(seeds)),
                             squeeze=False)
    for i, seed in enumerate(seeds):
        for j, (label, _) in enumerate(conds):
            ax = axes[i, j]
            ax.imshow(frames[(seed, label)], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(label, fontsize=9)
            if j == 0:
                ax.set_ylabel(f"seed {seed}", fontsize=9)
    fig.suptitle(f"{task}: wrist camera after reset ({size} px), visual perturbations of "
                 f"01_collect", fontsize=10)
    fig.text(0.5, 0.01, physics_line(chk), ha="center", fontsize=6.5, wrap=True)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    save_figure(fig, path, dpi=110)
    return chk


def main(argv=None):
    ap = argparse.ArgumentParser(
        allow_abbrev=False,
        description="Contact sheet of the wrist image under each visual perturbation, and "
                    "a check that the perturbations leave the physics unchanged.")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--seeds", default="1000,1001,1002", help="comma list of scene seeds (rows)")
    ap.add_argument("--task", default="peg", help="01_collect task")
    ap.add_argument("--size", type=int, default=SHEET_PX, help="rendered image size in px")
    args = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--seeds {args.seeds!r}: expected a comma list of integers")
    if not seeds:
        ap.error("--seeds: at least one seed")
    chk = perturbation_sheet(args.out, seeds, args.task, args.size)
    print(f"wrote {args.out}")
    print(physics_line(chk))
    return 0 if chk["same"] else 1


if __name__ == "__main__":
    sys.exit(main())
