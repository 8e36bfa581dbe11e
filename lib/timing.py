"""Timing loops that a stage runs: 04_rollout --latency prints `time_components` (the
parts of one decision) under its Table III. The benchmarks beside the chapters
(tools/bench.py) time with the same `times_ms`.
"""
import time

import numpy as np

from lib import import_stage


def times_ms(fn, reps, warmup=1):
    """Sorted wall times of `reps` calls of fn() in ms, after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return sorted(ts)


def time_components(policy, ds, n_reps=10, seed=0):
    """The parts of one decision, each the minimum over n_reps runs (robust to other
    jobs running): encoding the newest frame, encoding all T_w frames, the
    fusion, and the sampler at N_infer = 1 and 10. A decision with the frame cache then
    costs about encode_frame + fuse + sample_1 + (N_infer - 1) * ddim_step."""
    import torch
    sota, ro = import_stage("sota"), import_stage("04_rollout")
    from lib.latency import window_frames
    cfg = policy.cfg
    p = int(np.asarray(ds.val_pairs)[0])
    frames = window_frames(ds, p, int(cfg.image_size))
    x_all, x_new = sota.frames_to_tensor(frames), sota.frames_to_tensor(frames[-1:])
    o_force = torch.zeros(1, int(cfg.T_w), int(cfg.d_force))
    o_pose = torch.zeros(1, int(cfg.T_w), int(cfg.d_pose))
    noise = ro.decision_noise(cfg, seed, p)

    def best(fn):
        return float(times_ms(fn, n_reps, warmup=0)[0])

    with torch.no_grad():
        Z_img = policy.encode_frames(x_all)[None]
        Z_fused, _ = policy.fuse(Z_img, o_force, o_pose)
        out = {"encode_frame_ms": best(lambda: policy.encode_frames(x_new)),
               "encode_window_ms": best(lambda: policy.encode_frames(x_all)),
               "fuse_ms": best(lambda: policy.fuse(Z_img, o_force, o_pose)),
               "sample_1_ms": best(lambda: policy.sample(Z_fused, 1, noise=noise)),
               "sample_10_ms": best(lambda: policy.sample(Z_fused, 10, noise=noise))}
    out["ddim_step_ms"] = (out["sample_10_ms"] - out["sample_1_ms"]) / 9.0
    out["n_reps"] = n_reps
    return out
