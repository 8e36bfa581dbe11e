"""Same seeds, same artifacts: a before/after check for refactors that must not change behaviour.

`record` runs the five stages through their command lines at a tiny size into a
folder: 2 expert episodes at 32 px (seed 0), preprocess, 5 optimiser steps of a tiny
SO-TA policy on one thread, one 3 s closed-loop rollout (seed 1000) and the explain
step on episode 0. `compare` checks two such folders for exact equality: every array of
every episode_*.npz and of dataset.npz, the memory-mapped frames, every tensor of
ckpt.pt (model, EMA, optimiser state), the metrics and rollout lines, the modal ratios
and phase table, and the JSON metadata (timings and the folder name left out).

Run (about 15 s per record on one core):
    .venv/bin/python tools/parity.py record /tmp/ref      # on the old commit
    .venv/bin/python tools/parity.py record /tmp/new      # on the new commit
    .venv/bin/python tools/parity.py compare /tmp/ref /tmp/new
prints one line per compared file and "identical" (exit 0), or the first differences
(exit 1).
"""
import argparse
import glob
import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY_MODEL = {"image_size": 32, "resnet_width": 16, "d_model": 32, "d_att": 16,
              "unet_dims": [32, 64], "d_step": 16, "n_heads": 2}
# values that depend on the clock, the machine or the folder, not on the seeds
VOLATILE_KEYS = {"seconds", "samples_per_s", "peak_rss_mb", "written_utc", "decision_ms",
                 "wall_s"}


def _run(*args):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    print("$", " ".join(args), flush=True)
    subprocess.run([sys.executable, *args], cwd=ROOT, env=env, check=True,
                   stdout=subprocess.DEVNULL)


def record(out):
    raw = os.path.join(out, "raw")
    _run("01_collect.py", "--task", "peg", "--episodes", "2", "--out", raw, "--seed", "0",
         "--workers", "1", "--image-size", "32", "--no-progress")
    _run("02_preprocess.py", "--raw", raw, "--out", os.path.join(out, "dataset.npz"),
         "--image-size", "32", "--quiet")
    _run("03_train.py", "--data", os.path.join(out, "dataset.npz"), "--fusion", "sota",
         "--preset", "quick", "--out", os.path.join(out, "run"), "--steps", "5",
         "--batch-size", "16", "--log-every", "1", "--threads", "1",
         "--model-json", json.dumps(TINY_MODEL), "--no-progress")
    ckpt = os.path.join(out, "run", "ckpt.pt")
    _run("04_rollout.py", "--ckpt", ckpt, "--episodes", "1", "--seed", "1000", "--workers", "1",
         "--timeout", "3", "--n-infer", "2", "--out", os.path.join(out, "run", "eval"), "--quiet")
    _run("05_explain.py", "--ckpt", ckpt, "--episode", os.path.join(raw, "episode_00000.npz"),
         "--out", os.path.join(out, "run", "explain"), "--no-video", "--no-progress")


def _strip(obj, root):
    """JSON-like object without the volatile keys and with the folder `root` written
    as "ROOT" in strings, for comparison."""
    if isinstance(obj, dict):
        return {k: _strip(v, root) for k, v in obj.items() if k not in VOLATILE_KEYS}
    if isinstance(obj, (list, tuple)):
        return [_strip(v, root) for v in obj]
    if isinstance(obj, str):
        return obj.replace(root, "ROOT")
    return obj


def _same_arrays(a, b, where, diffs):
    if a.dtype != b.dtype or a.shape != b.shape:
        diffs.append(f"{where}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}")
    elif a.dtype.kind in "fc":
        if not np.array_equal(a, b, equal_nan=True):
            diffs.append(f"{where}: max |diff| {np.nanmax(np.abs(a - b)):.3g}")
    elif not np.array_equal(a, b):
        diffs.append(f"{where}: values differ")


def _compare_npz(pa, pb, roots, diffs):
    with np.load(pa, allow_pickle=False) as A, np.load(pb, allow_pickle=False) as B:
        if sorted(A.files) != sorted(B.files):
            diffs.append(f"{pa}: keys {sorted(A.files)} vs {sorted(B.files)}")
            return
        for k in A.files:
            a, b = A[k], B[k]
            if k == "meta" or k.endswith("_json"):
                ja, jb = json.loads(str(a)), json.loads(str(b))
                if _strip(ja, roots[0]) != _strip(jb, roots[1]):
                    diffs.append(f"{pa}[{k}]: JSON differs")
            else:
                _same_arrays(a, b, f"{os.path.basename(pa)}[{k}]", diffs)


def _flatten(obj, prefix=""):
    """(name, leaf) pairs of a nested checkpoint dict/list."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _flatten(v, f"{prefix}/{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _flatten(v, f"{prefix}/{i}")
    else:
        yield prefix, obj


def _compare_ckpt(pa, pb, roots, diffs):
    import torch
    A = dict(_flatten(torch.load(pa, map_location="cpu", weights_only=False)))
    B = dict(_flatten(torch.load(pb, map_location="cpu", weights_only=False)))
    if sorted(A) != sorted(B):
        diffs.append(f"ckpt keys differ: {sorted(set(A) ^ set(B))[:5]}")
        return 0
    n = 0
    for k in sorted(A):
        a, b = A[k], B[k]
        if isinstance(a, torch.Tensor):
            n += 1
            _same_arrays(a.float().numpy() if a.dtype == torch.bfloat16 else a.numpy(),
                         b.float().numpy() if b.dtype == torch.bfloat16 else b.numpy(),
                         f"ckpt{k}", diffs)
        elif isinstance(a, np.ndarray):
            _same_arrays(a, b, f"ckpt{k}", diffs)
        elif k.split("/")[-1] not in VOLATILE_KEYS and _strip(a, roots[0]) != _strip(b, roots[1]):
            diffs.append(f"ckpt{k}: {a!r} vs {b!r}")
    return n


def compare(a, b):
    a, b = os.path.abspath(a), os.path.abspath(b)
    diffs = []
    eps_a = sorted(glob.glob(os.path.join(a, "raw", "episode_*.npz")))
    eps_b = sorted(glob.glob(os.path.join(b, "raw", "episode_*.npz")))
    if [os.path.basename(p) for p in eps_a] != [os.path.basename(p) for p in eps_b] or not eps_a:
        diffs.append(f"episode files: {eps_a} vs {eps_b}")
    for pa in eps_a:
        pb = os.path.join(b, "raw", os.path.basename(pa))
        if os.path.exists(pb):
            _compare_npz(pa, pb, (a, b), diffs)
            print("episode", os.path.basename(pa))
    _compare_npz(os.path.join(a, "dataset.npz"), os.path.join(b, "dataset.npz"), (a, b), diffs)
    print("dataset.npz")
    for frames in sorted(glob.glob(os.path.join(a, "*.npy"))):
        _same_arrays(np.load(frames), np.load(os.path.join(b, os.path.basename(frames))),
                     os.path.basename(frames), diffs)
        print(os.path.basename(frames))
    n = _compare_ckpt(os.path.join(a, "run", "ckpt.pt"), os.path.join(b, "run", "ckpt.pt"), (a, b),
                      diffs)
    print(f"ckpt.pt ({n} tensors)")
    for name in ("metrics.jsonl", "eval/results.jsonl"):
        rows = [[json.loads(l) for l in open(os.path.join(d, "run", name)) if l.strip()]
                for d in (a, b)]
        if _strip(rows[0], a) != _strip(rows[1], b):
            diffs.append(f"{name}: rows differ")
        print(name)
    for name in ("explain/ratios.csv", "explain/phases.json"):
        ta, tb = (open(os.path.join(d, "run", name)).read().replace(d, "ROOT") for d in (a, b))
        if ta != tb:
            diffs.append(f"{name}: text differs")
        print(name)
    if diffs:
        print("DIFFERENT:\n  " + "\n  ".join(diffs[:20]))
        return 1
    print("identical")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("record", help="run collect/preprocess/train at tiny size").add_argument("out")
    c = sub.add_parser("compare", help="exact comparison of two recorded folders")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args(argv)
    if args.cmd == "record":
        record(args.out)
        return 0
    return compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
