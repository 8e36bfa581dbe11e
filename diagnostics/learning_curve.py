"""How long must I train? Closed-loop success and the vision probe against training samples.

For each checkpoint that 03_train kept (`--keep-every N` writes RUN/ckpt_STEP.pt), this
evaluates the policy in closed loop with 04_rollout on tuning seeds (5000 onwards by
default: never the final evaluation seeds, which start at 1000) and runs the linear
vision probe (lib/vision_probe.py), then draws both against training samples
(steps x batch size) into RUN/curve/curve.png and writes RUN/curve/curve.json. Every
evaluation is resumable (04_rollout keeps results.jsonl), so rerunning only adds what
is missing.

Run:
    .venv/bin/python diagnostics/learning_curve.py --run runs/peg_sota --data data/peg/dataset.npz \
        [--episodes 40 --seed 5000 --workers 2]
About 1-2 minutes per checkpoint at 40 seeds on 2 cores.
"""
import argparse
import glob
import json
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from lib.files import atomic_write_json, pyplot, save_figure  # noqa: E402


def checkpoints(run):
    """[(step, path)] of the kept checkpoints, in step order."""
    out = []
    for path in glob.glob(os.path.join(run, "ckpt_*.pt")):
        m = re.search(r"ckpt_(\d+)\.pt$", path)
        if m:
            out.append((int(m.group(1)), path))
    return sorted(out)


def evaluate(path, out, episodes, seed, workers, extra=()):
    """04_rollout on `episodes` seeds from `seed` -> its summary dict (resumable)."""
    summary = os.path.join(out, "summary.json")
    if os.path.exists(summary):
        with open(summary) as f:
            s = json.load(f)
        if s.get("n") == episodes and min(s.get("seeds", [seed])) == seed:
            return s
    cmd = [sys.executable, os.path.join(ROOT, "04_rollout.py"), "--ckpt", path, "--out", out,
           "--episodes", str(episodes), "--seed", str(seed), "--workers", str(workers),
           "--quiet", *extra]
    subprocess.run(cmd, check=True)
    with open(summary) as f:
        return json.load(f)


def plot(rows, path, title):
    plt = pyplot()
    x = [r["samples"] / 1000 for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    rate = [100 * r["success_rate"] for r in rows]
    err = [[max(0, 100 * (r["success_rate"] - r["ci_low"])) for r in rows],
           [max(0, 100 * (r["ci_high"] - r["success_rate"])) for r in rows]]
    ax.errorbar(x, rate, yerr=err, marker="o", capsize=4, color="C0",
                label="closed-loop success (Wilson 95%)")
    ax.set_xlabel("training samples (thousands of windows)")
    ax.set_ylabel("success (%)", color="C0")
    ax.set_ylim(0, 105)
    if any(r.get("probe_r2") is not None for r in rows):
        ax2 = ax.twinx()
        ax2.plot(x, [r.get("probe_r2") for r in rows], marker="s", color="C1",
                 label="vision probe R$^2$ (hole offset)")
        if rows[0].get("probe_r2_init") is not None:
            ax2.axhline(rows[0]["probe_r2_init"], color="C1", ls=":", lw=1,
                        label="probe R$^2$, untrained encoder")
        ax2.set_ylim(0, 1.02)
        ax2.set_ylabel("probe R$^2$", color="C1")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="lower right")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="03_train run folder with ckpt_STEP.pt files")
    p.add_argument("--data", help="dataset.npz (for the vision probe; omit to skip it)")
    p.add_argument("--episodes", type=int, default=40, help="rollouts per checkpoint")
    p.add_argument("--seed", type=int, default=5000, help="first tuning seed")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    ckpts = checkpoints(args.run)
    if not ckpts:
        raise SystemExit(f"error: --run {args.run}: no ckpt_STEP.pt files (train with --keep-every)")
    out_dir = os.path.join(args.run, "curve")
    os.makedirs(out_dir, exist_ok=True)
    probes = {}
    if args.data:
        from lib import vision_probe
        probe_file = os.path.join(out_dir, "probe.jsonl")
        done = set()
        if os.path.exists(probe_file):
            for line in open(probe_file):
                done.add(json.loads(line)["ckpt"])
        todo = [path for _, path in ckpts if path not in done]
        if todo or "init" not in done:
            vision_probe.main(["--data", args.data, "--out", probe_file, "--ckpt", *(
                todo or [ckpts[0][1]])] + (["--init"] if "init" not in done else []))
        for line in open(probe_file):
            r = json.loads(line)
            probes[r["ckpt"]] = 0.5 * (r["r2_x"] + r["r2_y"])
    import torch
    rows = []
    for step, path in ckpts:
        batch = torch.load(path, map_location="cpu", weights_only=False)["train_config"]["batch_size"]
        s = evaluate(path, os.path.join(out_dir, f"eval_{step:06d}"), args.episodes, args.seed,
                     args.workers)
        rows.append(dict(step=step, samples=step * batch, success_rate=s["success_rate"],
                         successes=s["successes"], n=s["n"], ci_low=s["ci_low"],
                         ci_high=s["ci_high"], failures=s.get("failures"),
                         final_offset_mm_median=s.get("final_offset_mm_median"),
                         probe_r2=probes.get(path), probe_r2_init=probes.get("init")))
        print(f"step {step:6d} ({step * batch / 1000:.0f}k samples): success "
              f"{s['successes']}/{s['n']} (Wilson {100 * s['ci_low']:.0f}-{100 * s['ci_high']:.0f}%), "
              f"final offset {s.get('final_offset_mm_median')} mm, probe R2 {probes.get(path)}",
              flush=True)
    atomic_write_json(os.path.join(out_dir, "curve.json"), rows, indent=1)
    plot(rows, os.path.join(out_dir, "curve.png"), f"learning curve: {args.run}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
