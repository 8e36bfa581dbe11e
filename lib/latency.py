"""Table III: the latency of one control decision against N_infer (04_rollout --latency).

    measure_latency                     one decision at batch 1 on held-out validation
                                        windows, with the frame cache and without, and the
                                        first-step z MAE against the demonstrated action
    window_frames                       a dataset pair's T_w frames at the model's size
    run_latency                         --latency: a trained --ckpt, or an untrained policy
                                        of --latency-preset's size (timings only), timed
                                        and written as latency.md + latency.json

Under the table, lib/timing.time_components times the parts of one decision; the table
is drawn by lib/report.write_latency. A decision's noise is 04_rollout.decision_noise,
the one the closed loop draws.
"""
import os
import time

import numpy as np
import torch

import sota
from lib import import_stage
from lib.eval_files import RolloutError, load_checkpoint

C = import_stage("01_collect")        # CONTROL_HZ: the deadline a decision must meet
pre = import_stage("02_preprocess")   # load_dataset, preprocess_image, ACTION_NAMES

LATENCY_N_INFER = tuple(range(1, 11))  # Table III columns
LATENCY_WINDOWS = 20            # validation windows timed per N_infer
LATENCY_REPEATS = 2             # timings per window and N_infer


def window_frames(ds, pair, image_size):
    """The T_w frames of a dataset pair at the model's input size, (T_w, S, S, 3) uint8."""
    frames = np.asarray(ds.frames[np.asarray(ds.obs_idx[pair])])
    if frames.shape[1] != image_size:
        frames = np.stack([pre.preprocess_image(f, image_size) for f in frames])
    return frames


def measure_latency(policy, normalizer, ds, n_infer_list=LATENCY_N_INFER,
                    n_windows=LATENCY_WINDOWS, repeats=LATENCY_REPEATS, seed=0, progress=True):
    """Time one control decision (batch 1) on held-out validation windows, with the
    frame cache (only the newest frame encoded; the other T_w-1 already cached) and
    without (all T_w frames encoded), and the first-step z MAE (m) against the
    demonstrated action. Same windows and same noise for every N_infer.
    Returns (rows, pairs): one row per N_infer, and the validation pair indices used."""
    cfg = policy.cfg
    decision_noise = import_stage("04_rollout").decision_noise
    val = np.asarray(ds.val_pairs)
    if val.size == 0:
        raise RolloutError("--data: the dataset has no validation pairs")
    rng = np.random.default_rng(seed)
    pick = rng.choice(val, size=min(n_windows, val.size), replace=False)
    z_idx = pre.ACTION_NAMES.index("dtarget_z_m")    # world z: Table III's first-step z MAE
    windows = []
    for p in pick:
        oi = np.asarray(ds.obs_idx[p])
        ai = np.asarray(ds.act_idx[p])
        frames = window_frames(ds, p, int(cfg.image_size))
        o_force = torch.as_tensor(normalizer.normalize("force", np.asarray(ds.force[oi], np.float64)),
                                  dtype=torch.float32)[None]
        o_pose = torch.as_tensor(normalizer.normalize("pose", np.asarray(ds.pose[oi], np.float64)),
                                 dtype=torch.float32)[None]
        with torch.no_grad():
            old_tokens = policy.encode_frames(sota.frames_to_tensor(frames[:-1]))
        windows.append({"frames": frames, "force": o_force, "pose": o_pose, "old": old_tokens,
                        "z_true": float(ds.action[ai[0], z_idx]),
                        "noise": decision_noise(cfg, seed, int(p))})

    def decide(w, n, cached):
        if cached:  # the newest frame only; the other T_w-1 come from the cache
            z_new = policy.encode_frames(sota.frames_to_tensor(w["frames"][-1:]))
            Z_img = torch.cat([w["old"], z_new])[None]
        else:
            Z_img = policy.encode_frames(sota.frames_to_tensor(w["frames"]))[None]
        Z_fused, _ = policy.fuse(Z_img, w["force"], w["pose"])
        return policy.sample(Z_fused, n, noise=w["noise"])

    rows = []
    with torch.no_grad():
        for _ in range(3):  # warm-up: allocator, oneDNN kernel selection
            decide(windows[0], max(n_infer_list), True)
            decide(windows[0], 1, False)
        for n in _progress(n_infer_list, progress):
            row = {"n_infer": int(n)}
            ms = {True: [], False: []}
            err = []
            for w in windows:
                # Cached and uncached alternate, so load from other processes on a shared
                # machine hits both alike; the min is the closest to an idle machine.
                for r in range(repeats):
                    for cached in (True, False):
                        t0 = time.perf_counter()
                        a = decide(w, n, cached)
                        ms[cached].append(1000.0 * (time.perf_counter() - t0))
                        if cached and r == 0:
                            act = normalizer.unnormalize("action", a[0].numpy().astype(np.float64))
                            err.append(abs(float(act[0, z_idx]) - w["z_true"]))
            for cached in (True, False):
                key = "cached" if cached else "uncached"
                row[f"{key}_ms"] = float(np.mean(ms[cached]))
                row[f"{key}_ms_median"] = float(np.median(ms[cached]))
                row[f"{key}_ms_min"] = float(np.min(ms[cached]))
                row[f"{key}_hz"] = 1000.0 / float(np.mean(ms[cached]))  # Table III's row
            row["z_mae_m"] = float(np.mean(err))
            row["cache_speedup"] = row["uncached_ms_median"] / row["cached_ms_median"]
            rows.append(row)
    return rows, [int(p) for p in pick]


def _progress(it, enabled):
    from tqdm import tqdm
    return tqdm(list(it), disable=not enabled, desc="N_infer", unit="N")



def run_latency(args, extra_mask):
    """--latency: with --ckpt, the trained policy; with --latency-preset, an untrained
    policy of that sota.PRESETS size (timings only: the z MAE is then meaningless)."""
    if not args.data:
        raise RolloutError("--latency needs --data DATASET (02_preprocess output)")
    if not os.path.exists(args.data):
        raise RolloutError(f"--data {args.data}: file not found")
    if bool(args.ckpt) == bool(args.latency_preset):
        raise RolloutError("--latency needs exactly one of --ckpt or --latency-preset")
    torch.set_num_threads(args.threads)
    try:
        ds = pre.load_dataset(args.data)
    except pre.PreprocessError as e:
        raise RolloutError(str(e))
    if args.ckpt:
        policy, normalizer, ckpt, mask = load_checkpoint(args.ckpt, args.task, extra_mask)
        fusion, trained = ckpt.get("fusion"), True
    else:
        if args.latency_preset not in sota.PRESETS:
            raise RolloutError(f"--latency-preset {args.latency_preset!r}: one of "
                               f"{sorted(sota.PRESETS)}")
        torch.manual_seed(0)
        fusion, mask, trained = args.fusion, tuple(extra_mask), False
        policy = sota.Policy(sota.PRESETS[args.latency_preset], fusion=fusion, mask=mask).eval()
        normalizer = ds.normalizer
    rows, pairs = measure_latency(policy, normalizer, ds, n_windows=args.latency_windows,
                                  repeats=args.latency_repeats, progress=not args.quiet)
    from lib.timing import time_components
    from lib.report import machine_description, write_latency
    components = time_components(policy, ds)
    n_params = sum(p.numel() for p in policy.parameters())
    info = {"machine": machine_description(torch.get_num_threads()), "fusion": fusion,
            "image_size": int(policy.cfg.image_size), "ckpt": args.ckpt,
            "preset": args.latency_preset, "trained": trained, "n_params": n_params,
            "data": args.data, "n_windows": len(pairs), "control_hz": C.CONTROL_HZ,
            "mask": list(mask), "pairs": pairs, "repeats": args.latency_repeats,
            "components": components}
    print(write_latency(rows, info, args.out))

