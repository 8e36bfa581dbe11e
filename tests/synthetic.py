"""Synthetic episodes in 01_collect's file format: a test fixture for every stage.

Fast (no physics, no rendering) and seeded, so the tests of 02_preprocess, 03_train,
04_rollout and 05_explain can build datasets and train tiny policies in seconds. The
motion is plausible (approach, contact with a rising push, a small spiral, insertion)
but it is not the simulated task: learning results on it mean nothing.

    from synthetic import synthetic_episode, save_synthetic_episode
    arrays, meta = synthetic_episode(seed=0, T=40, image_size=32)
    save_synthetic_episode("raw/episode_00000.npz", arrays, meta)
    out = synthetic_dataset("tmp/data", n_episodes=4, T=40, image_size=32)  # dataset.npz
"""
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                                   # noqa: E402
from lib.files import atomic_savez                             # noqa: E402
from lib.rotations import quat_multiply, quat_normalize        # noqa: E402

C = import_stage("01_collect")


def synthetic_episode(seed=0, T=150, image_size=32, task="peg"):
    """A plausible episode in 01_collect's exact format (arrays, meta), fast and seeded.
    Approach (40%): a smooth descent from ~10 cm above a hole at a random xy, with a yaw
    correction; search (30%): contact, Fz rising to ~3-4 N (TCP frame, hand z down), a
    small spiral; insertion (25%): descent by 2 cm; done: the last steps. Quaternions are
    normalised; the targets lead the TCP by one step; images show a dark hole drifting
    towards the centre as the TCP approaches it."""
    rng = np.random.default_rng(seed)
    T = int(T)
    if T < 4:
        raise ValueError("synthetic_episode: T >= 4")
    t = np.arange(T) / C.CONTROL_HZ
    n_app, n_search = int(0.4 * T), int(0.3 * T)
    n_ins = int(0.25 * T)
    phase = np.full(T, 3, np.int8)
    phase[:n_app] = 0
    phase[n_app:n_app + n_search] = 1
    phase[n_app + n_search:n_app + n_search + n_ins] = 2
    hole = np.array([0.5, 0.0, 0.05]) + np.r_[rng.uniform(-0.025, 0.025, 2), 0.0]
    start = hole + np.r_[rng.uniform(-0.03, 0.03, 2), 0.10]
    s = np.clip(np.arange(T) / max(n_app - 1, 1), 0, 1)
    smooth = 3 * s ** 2 - 2 * s ** 3
    # target trajectory (world), one step ahead of the TCP
    tgt = start[None] + smooth[:, None] * (hole + np.r_[rng.normal(0, 0.002, 2), 0.0] - start)[None]
    k_s = np.clip(np.arange(T) - n_app, 0, n_search)
    ang = 0.6 * k_s
    r = 0.0005 * k_s / max(n_search, 1) * 4
    tgt[:, 0] += r * np.cos(ang)
    tgt[:, 1] += r * np.sin(ang)
    k_i = np.clip(np.arange(T) - n_app - n_search, 0, n_ins)
    tgt[:, 2] -= 0.02 * k_i / max(n_ins, 1)
    yaw0 = rng.uniform(-0.17, 0.17)
    yaw = yaw0 * (1 - smooth) + 0.002 * np.sin(0.3 * np.arange(T))
    down = np.array([1.0, 0.0, 0.0, 0.0])  # hand z pointing down: 180 deg about x
    qyaw = np.stack([np.zeros(T), np.zeros(T), np.sin(yaw / 2), np.cos(yaw / 2)], -1)
    tgt_q = quat_normalize(quat_multiply(qyaw, down))
    tcp_pos = np.concatenate([start[None], tgt[:-1]]) + rng.normal(0, 5e-5, (T, 3))
    tcp_quat = quat_normalize(np.concatenate([tgt_q[:1], tgt_q[:-1]]) + rng.normal(0, 1e-4, (T, 4)))
    contact = (phase >= 1).astype(float)
    fz = contact * (3.0 + 0.5 * np.sin(0.5 * np.arange(T))) * np.clip((np.arange(T) - n_app + 1) / 5, 0, 1)
    wrench = np.zeros((T, 6))
    wrench[:, 2] = -fz  # hand z points down: a push on the table reads -z in the TCP frame
    wrench[:, 0:2] = contact[:, None] * rng.normal(0, 0.3, (T, 2))
    wrench[:, 3:5] = contact[:, None] * rng.normal(0, 0.02, (T, 2))
    wrench += rng.normal(0, 0.01, (T, 6))
    # images: grey table, dark hole at the projected offset, per-seed tint
    S = int(image_size)
    yy, xx = np.mgrid[0:S, 0:S]
    tint = rng.uniform(0.8, 1.2, 3)
    rgb = np.empty((T, S, S, 3), np.uint8)
    for k in range(T):
        h = max(tcp_pos[k, 2] - hole[2], 0.02)
        cx = S / 2 + (hole[0] - tcp_pos[k, 0]) / h * S * 0.5
        cy = S / 2 + (hole[1] - tcp_pos[k, 1]) / h * S * 0.5
        rad = max(0.01 / h * S * 0.5, 1.0)
        img = 150 + 40 * (xx / S)[..., None] * tint
        img = np.where((((xx - cx) ** 2 + (yy - cy) ** 2) < rad ** 2)[..., None], 30.0, img)
        rgb[k] = np.clip(img + rng.normal(0, 2, (S, S, 3)), 0, 255).astype(np.uint8)
    arrays = {
        "rgb": rgb, "wrench": wrench.astype(np.float32),
        "gripper_force": (20.0 + rng.normal(0, 0.05, T)).astype(np.float32),
        "tcp_pos": tcp_pos, "tcp_quat": tcp_quat,
        "gripper_pos": (0.01 + rng.normal(0, 1e-5, T)).astype(np.float32),
        "action_pos": tgt, "action_quat": tgt_q,
        "action_gripper": np.zeros(T, np.float32),  # 0 = closed on the peg
        "phase": phase, "t": t,
    }
    meta = {"task": task, "seed": int(seed), "success": True, "status": "success",
            "clearance_m": 0.001, "image_size": S, "schema_version": C.SCHEMA_VERSION,
            "control_hz": C.CONTROL_HZ, "steps": T, "synthetic": True}
    return arrays, meta


def save_synthetic_episode(path, arrays, meta):
    """Write an episode in the 01_collect file format, atomically. Unlike
    01_collect.save_episode it writes whatever arrays it is given, so that tests can
    write broken episodes too."""
    atomic_savez(path, meta=np.array(json.dumps(meta)), **arrays)



def synthetic_dataset(root, n_episodes=4, T=40, image_size=32, val_frac=0.25, **build_kw):
    """n_episodes synthetic episodes (seeds 0..n-1) in root/raw, built by 02_preprocess
    into root/dataset.npz; returns that path."""
    raw = os.path.join(str(root), "raw")
    os.makedirs(raw, exist_ok=True)
    for i in range(n_episodes):
        arrays, meta = synthetic_episode(seed=i, T=T, image_size=image_size)
        save_synthetic_episode(os.path.join(raw, f"episode_{i:05d}.npz"), arrays, meta)
    out = os.path.join(str(root), "dataset.npz")
    import_stage("02_preprocess").build_dataset(raw, out, image_size=image_size,
                                                val_frac=val_frac, progress=False, **build_kw)
    return out
