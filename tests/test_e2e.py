"""End-to-end smoke test: the five stages joined through their command lines and files.

Two short expert episodes at a tiny image size (one for training, one held out), a few
training steps of a tiny SO-TA policy, one closed-loop rollout with a short timeout, and
the explain step on the held-out episode. This is not a learning test (the policy is far
too small and short-trained to insert the peg); it keeps the stages' file formats and
command lines joined under CI. The real numbers come from `bash reproduce.sh`
(RESULTS.md).
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# no image_size: 03_train takes the dataset's (32 px here, not the quick preset's 80)
TINY_MODEL = {"resnet_width": 16, "d_model": 32, "d_att": 16, "unet_dims": [32, 64],
              "d_step": 16, "n_heads": 2}


def run_stage(*args, timeout=300):
    """Run one stage's CLI like a user would; fail the test with its output if it fails."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, (f"{args[0]} exited {proc.returncode}\n"
                                  f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")
    return proc.stdout


@pytest.mark.slow
def test_five_stages_join(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"

    # 01: two short expert demonstrations at 32 px
    run_stage("01_collect.py", "--task", "peg", "--episodes", "2", "--out", str(data),
              "--seed", "0", "--workers", "1", "--image-size", "32", "--no-progress")
    summary = json.loads((data / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["successes"] == 2
    episodes = sorted(p for p in os.listdir(data) if p.startswith("episode_"))
    assert episodes == ["episode_00000.npz", "episode_00001.npz"]

    # 02: windows; the L-17 rule ties the pair count to the episode lengths; one episode
    # is held out for validation
    run_stage("02_preprocess.py", "--raw", str(data), "--out", str(data / "dataset.npz"),
              "--image-size", "32", "--val-frac", "0.5", "--quiet")
    lengths = [len(np.load(data / e)["t"]) for e in episodes]
    ds = np.load(data / "dataset.npz", allow_pickle=False)
    assert ds["obs_idx"].shape == (sum(L - 17 for L in lengths), 8)
    meta = json.loads(str(ds["meta"][()]))
    assert len(meta["train_episodes"]) == len(meta["val_episodes"]) == 1
    held_out = meta["val_episodes"][0]

    # 03: a few optimiser steps of a tiny SO-TA policy
    run_stage("03_train.py", "--data", str(data / "dataset.npz"), "--fusion", "sota",
              "--preset", "quick", "--out", str(run), "--steps", "4", "--batch-size", "16",
              "--log-every", "2", "--model-json", json.dumps(TINY_MODEL), "--no-progress")
    assert (run / "ckpt.pt").exists() and (run / "meta.json").exists()
    assert json.loads((run / "meta.json").read_text())["image_size"] == 32
    lines = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines() if l]
    assert lines and all(np.isfinite(l["loss"]) for l in lines)

    # 04: one closed-loop rollout on a held-out seed with a short timeout
    run_stage("04_rollout.py", "--ckpt", str(run / "ckpt.pt"), "--episodes", "1",
              "--seed", "1000", "--workers", "1", "--timeout", "2", "--n-infer", "2",
              "--out", str(run / "eval"), "--quiet")
    rows = [json.loads(l) for l in (run / "eval" / "results.jsonl").read_text().splitlines() if l]
    assert len(rows) == 1 and rows[0]["seed"] == 1000
    assert rows[0]["reason"] in ("success", "force", "timeout")
    # a 2 s budget at 10 Hz is at most 20 control steps
    assert rows[0]["steps"] <= 20
    s = json.loads((run / "eval" / "summary.json").read_text())
    assert s["n"] == 1

    # 05: explain the held-out episode (replay), as the paper does
    out = run / "explain"
    run_stage("05_explain.py", "--ckpt", str(run / "ckpt.pt"), "--episode", held_out,
              "--out", str(out), "--no-video", "--no-progress")
    ratios = np.genfromtxt(out / "ratios.csv", delimiter=",", names=True)
    assert len(ratios) == lengths[episodes.index(os.path.basename(held_out))]
    shares = np.stack([ratios["w_force"], ratios["w_pose"], ratios["w_vision"]], -1)
    assert np.all(shares >= 0)
    np.testing.assert_allclose(shares.sum(-1), 1.0, atol=1e-4)
    assert (out / "explain.png").exists()
    assert json.loads((out / "phases.json").read_text())["info"]["episode_split"] == "val"


def test_reproduce_checks_task_before_touching_runs(tmp_path):
    """Issue 30, case 5: `TASK=bogus bash reproduce.sh` truncated an earlier run's
    runs/reproduce_times.tsv.new before it failed; now it fails first, on one line."""
    runs = tmp_path / "runs"
    os.makedirs(runs)
    (runs / "reproduce_times.tsv.new").write_text("collect\t100\n")
    env = dict(os.environ, TASK="bogus", RUNS=str(runs), DATA=str(tmp_path / "data"),
               PY=sys.executable)
    proc = subprocess.run(["bash", os.path.join(ROOT, "reproduce.sh")], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: unknown TASK 'bogus' (01_collect.TASKS: peg, ")
    assert proc.stderr.count("\n") == 1
    assert (runs / "reproduce_times.tsv.new").read_text() == "collect\t100\n"
    assert os.listdir(runs) == ["reproduce_times.tsv.new"] and not (tmp_path / "data").exists()
