"""Benchmarks and timing loops, beside the chapters: the figures of docs/benchmarks.md.

Nothing here is needed to run the method; each command measures one chapter:

    .venv/bin/python tools/bench.py collect --episodes 200 --workers 2 --out runs/collect_bench
        01_collect's expert over 200 seeds (success, F/T walks, steps, forces), the same
        seeds without the walk, physics / rendering speed, passive capture range and the
        touch-down force against speed; writes OUT/benchmark.json (about 3 min, 2 cores).
        With --task connector (--workers 1, 10 min): the same expert figures, the expert
        blind (touch only, 50 seeds), the socket's share of the wrist image and its
        contrast, and the floor impact against the
        final-approach speed in place of the peg's capture range and touch-down
    .venv/bin/python tools/bench.py collect --task erase --episodes 200 --workers 1 --out runs/erase_bench
        tasks/erase.py's expert over 200 seeds (success, marks erased, normal force mean /
        std / time in band), the same expert open loop on 50 seeds, demonstrations per
        minute; writes OUT/benchmark.json
    .venv/bin/python tools/bench.py train --data data/peg/dataset.npz --timed 10 [03_train flags]
        03_train's optimiser steps timed in fp32 and, where the hardware has it, bf16
        autocast: one JSON line per precision (samples/s, FLOP/s against this machine's
        matmul rate, distinct frames per batch, peak memory); a minute or two at quick
    .venv/bin/python tools/bench.py model [--threads 1] [--presets quick paper]
        the parts of one SO-TA decision at batch 1 per preset (encode, fuse, one UNet
        step, full sampling with and without the frame cache), ms as min / median
        (about 1 min on an idle 2-core CPU)

The parts of one decision of a trained policy, which 04_rollout --latency prints under
its Table III, are lib/timing.time_components. On a machine shared with other jobs the
minima are the repeatable figures.
"""
import argparse
import importlib
import json
import math
import os
import sys
import tempfile
import time
from contextlib import nullcontext

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                                   # noqa: E402
from lib.files import atomic_write_json                        # noqa: E402
from lib.task_report import pressing                            # noqa: E402
from lib.timing import times_ms                                # noqa: E402


def _map(fn, jobs, workers, desc):
    """[fn(job) for job in jobs], on `workers` spawned processes when more than one."""
    from tqdm import tqdm
    if workers <= 1:
        return [fn(j) for j in tqdm(jobs, desc=desc)]
    import multiprocessing as mp
    with mp.get_context("spawn").Pool(workers) as pool:
        return list(tqdm(pool.imap(fn, jobs), total=len(jobs), desc=desc))


# ----------------------------------------------------------------------------- 01_collect
C = import_stage("01_collect")


def _bench_one(job):
    """One expert episode, no saving: its outcome and force/search statistics."""
    task, seed, clearance_m = job
    env = C.make_env(task, seed, 8, clearance_m=clearance_m)
    env.render_enabled = False
    _, meta = C.run_episode(seed=seed, env=env)
    env.close()
    return meta


# Episode timeout of the no-touch ablation: long enough for the expert's approach and
# a few seconds of pressing where it lands (the connector's slow final approach and seat
# take longer than the peg's push).
NO_TOUCH_TIMEOUT_S = {"peg": 10.0, "connector": 40.0}


def _run_to_end(env, ex, obs):
    """Step expert `ex` (often one with a sense switched off) from observation `obs`
    until the episode ends. -> the final status."""
    while env.status == "running":
        pos, quat, grip, _ = ex.act(obs)
        obs = env.step(pos, quat, grip)
    return env.status


def _bench_no_touch(job):
    """The expert with its F/T walk switched off (it presses where its approach left it
    and waits): succeeds only when that falls inside the passive capture range."""
    task, seed, clearance_m = job
    env = C.make_env(task, seed, 8, clearance_m=clearance_m,
                     timeout_s=NO_TOUCH_TIMEOUT_S.get(task, 10.0))
    env.render_enabled = False
    obs = env.reset()
    ex = env.expert()
    ex.walk_step_m = 0.0
    ok = _run_to_end(env, ex, obs) == "success"
    env.close()
    return ok


def measure_capture_range(task="peg", clearance_m=None, offsets_mm=(0.5, 1.0, 1.2, 1.5, 2.0, 3.0),
                          seeds=(0, 1, 2)):
    """Passive capture: the expert is told the hole pose offset by d (along a hole axis
    and along the diagonal) and only presses, with no walking. Returns {d_mm: fraction
    that slid in within 3 s of touching}."""
    out = {}
    for d_mm in offsets_mm:
        caught = []
        for seed in seeds:
            for ang in (0.0, math.pi / 4):
                env = C.make_env(task, seed, 8, clearance_m=clearance_m)
                env.render_enabled = False
                obs = env.reset()
                ex = env.expert()
                th = env.task.hole_yaw + ang
                ex.aim_xy = env.task.hole_xy + d_mm * 1e-3 * np.array([math.cos(th), math.sin(th)])
                ex.deadband_m = 0.0
                ex.walk_step_m = 0.0
                n_press = 0
                while env.status == "running" and n_press < 30 and ex.stage != "insert":
                    pos, quat, grip, _ = ex.act(obs)
                    n_press += ex.stage == "press"
                    obs = env.step(pos, quat, grip)
                caught.append(ex.stage == "insert" or env.status == "success")
                env.close()
        out[float(d_mm)] = float(np.mean(caught))
    return out


def measure_impact(task="peg", speed_mps=0.02, seed=0):
    """Descend onto the flat block top (off the hole) at speed_mps, stop the target at
    the first step whose filtered fz exceeds 1 N (as the expert does), hold 1 s.
    -> (max filtered |f|, max raw |f|) in N, the safety stop lifted to see the peak.
    Shows that the 5 N limit catches a careless approach while the expert's 2 mm/s
    touch stays far below it."""
    env = C.make_env(task, seed, 8, force_limit_n=1e6)
    env.render_enabled = False
    env.reset()
    t = env.task
    p0, q, g = env.commanded()
    spot = np.r_[t.hole_xy + 0.03 * np.array([math.cos(t.hole_yaw), math.sin(t.hole_yaw)]),
                 t.top_z + 0.004]
    for k in range(1, 31):                                 # 3 s to get above the spot
        env.step(p0 + (spot - p0) * k / 30, q, g)
    env.force_log = []
    z = spot[2]
    obs = env.step(spot, q, g)
    while obs["wrench"][2] < 1.0 and z > t.top_z - 0.02:
        z -= speed_mps / C.CONTROL_HZ
        obs = env.step(np.r_[spot[:2], z], q, g)
    for _ in range(10):
        env.step(np.r_[spot[:2], z], q, g)
    log = np.array(env.force_log)
    env.close()
    return float(log[:, 0].max()), float(log[:, 1].max())


def _bench_erase_open_loop(job):
    """The erase expert without touch (EraseExpert(open_loop=True)): it presses to the
    depth its surface estimate gives and never reads the F/T. -> its episode metrics."""
    task, seed, _ = job
    erase = importlib.import_module("tasks.erase")
    env = C.make_env(task, seed, 8)
    env.render_enabled = False
    obs = env.reset(seed)
    ex = erase.EraseExpert(env.task, env._rng_expert, open_loop=True)
    _run_to_end(env, ex, obs)
    out = dict(seed=seed, success=env.status == "success", status=env.status,
               max_force_n=float(env.max_force_n), **env.task.episode_metrics())
    env.close()
    return out


def _erase_stats(metas):
    """Success, marks erased and the erase-phase normal force (N) over episode metas."""
    ok = [m for m in metas if m["success"]]
    return dict(success_rate=len(ok) / len(metas),
                failures={m["seed"]: m["status"] for m in metas if not m["success"]},
                marks_erased_mean=float(np.mean([m["marks_erased"] for m in metas])),
                marks_erased_min=float(min(m["marks_erased"] for m in metas)),
                # per episode: mean and std of the normal force over the erase phase from
                # the first press on (hover as 0 N); here their means over the episodes
                erase_force_mean_n=float(np.mean([m["erase_force_mean_n"] for m in metas])),
                erase_force_std_n=float(np.mean([m["erase_force_std_n"] for m in metas])),
                erase_in_band=float(np.mean([m["erase_in_band"] for m in metas])),
                erase_in_contact=pressing(metas),     # the same in contact only
                max_force_n=float(max(m["max_force_n"] for m in metas)),
                max_force_p50_n=float(np.median([m["max_force_n"] for m in metas])))


def bench_erase(n_seeds=200, workers=1, seed=0, speed_episodes=3, open_loop_seeds=50):
    """tasks/erase.py's figures: the expert over n_seeds seeds (success, marks erased,
    normal force mean / std / time in FORCE_BAND_N, steps), the same expert open loop on
    the first open_loop_seeds seeds, and full demonstrations (80 px wrist camera + saved
    file) per minute on one core."""
    t0 = time.time()
    jobs = [("erase", seed + i, None) for i in range(n_seeds)]
    metas = _map(_bench_one, jobs, workers, "expert")
    t_expert = time.time() - t0
    ok = [m for m in metas if m["success"]]
    res = dict(task="erase", n_seeds=n_seeds, seeds=[seed, seed + n_seeds - 1], workers=workers,
               **{f"expert_{k}": v for k, v in _erase_stats(metas).items()},
               steps_mean=float(np.mean([m["steps"] for m in ok])),
               steps_max=int(max(m["steps"] for m in ok)),
               duration_mean_s=float(np.mean([m["duration_s"] for m in ok])),
               expert_wall_s=round(t_expert, 1))
    blind = _map(_bench_erase_open_loop, jobs[:min(n_seeds, open_loop_seeds)], workers, "open loop")
    res.update({f"open_loop_{k}": v for k, v in _erase_stats(blind).items()},
               open_loop_seeds=len(blind))
    with tempfile.TemporaryDirectory() as d:
        t1 = time.time()
        for i in range(speed_episodes):
            a, m = C.run_episode("erase", seed + 20_000 + i, C.IMAGE_SIZE_PX)
            C.save_episode(os.path.join(d, f"e{i}.npz"), a, m)
        res[f"demos_per_min_per_core_{C.IMAGE_SIZE_PX}px"] = 60 * speed_episodes / (time.time() - t1)
    res["seconds"] = round(time.time() - t0, 1)
    return res


def bench_collect(task="peg", n_seeds=100, workers=2, seed=0, clearance_m=None, speed_episodes=3):
    """Everything the "Collection" table of docs/benchmarks.md reports: the expert's success rate, F/T
    walks, episode lengths and forces over n_seeds seeds, the same seeds with the walk
    switched off, physics and rendering speed, the passive capture range and the peak
    force of a touch-down at several speeds. Prints progress, returns a dict."""
    t0 = time.time()
    jobs = [(task, seed + i, clearance_m) for i in range(n_seeds)]
    metas = _map(_bench_one, jobs, workers, "expert")
    t_expert = time.time() - t0
    blind = _map(_bench_no_touch, jobs[:min(n_seeds, 50)], workers, "no touch")
    ok = [m for m in metas if m["success"]]
    res = dict(task=task, clearance_m=clearance_m if clearance_m is not None else C.task_class(task).clearance_m,
               n_seeds=n_seeds, seeds=[seed, seed + n_seeds - 1], workers=workers,
               expert_success_rate=len(ok) / n_seeds,
               failures={m["seed"]: m["status"] for m in metas if not m["success"]},
               searching_fraction=float(np.mean([m["walk_steps"] >= 1 for m in ok])),
               walk_steps_mean=float(np.mean([m["walk_steps"] for m in ok])),
               steps_mean=float(np.mean([m["steps"] for m in ok])),
               steps_median=float(np.median([m["steps"] for m in ok])),
               steps_max=int(max(m["steps"] for m in ok)),
               max_force_n=float(max(m["max_force_n"] for m in ok)),
               max_force_p50_n=float(np.median([m["max_force_n"] for m in ok])),
               contact_spike_max_n=float(max(m["contact_spike_n"] for m in ok)),
               contact_spike_mean_n=float(np.mean([m["contact_spike_n"] for m in ok])),
               contact_spike_raw_max_n=float(max(m["contact_spike_raw_n"] for m in ok)),
               duration_s_median=float(np.median([m["duration_s"] for m in ok])),
               duration_s_max=float(max(m["duration_s"] for m in ok)),
               expert_wall_s=round(t_expert, 1),
               demos_per_min_no_render=60 * n_seeds / t_expert,
               # same seeds, F/T walk off: how often the estimate alone is good enough
               no_touch_success_rate=float(np.mean(blind)), no_touch_seeds=len(blind))
    # physics real-time factor without rendering, one process
    t1, c1 = time.time(), time.process_time()
    sim = sum(_bench_one((task, seed + 10_000 + i, clearance_m))["duration_s"] for i in range(speed_episodes))
    res["physics_realtime_factor"] = sim / (time.time() - t1)
    # the same per CPU second of this process: what an idle core would give
    res["physics_realtime_factor_cpu"] = sim / (time.process_time() - c1)
    # full episodes (physics + rendering + compressed save) per minute on one core
    with tempfile.TemporaryDirectory() as d:
        for size in (C.IMAGE_SIZE_PX, 96, 224):
            t1 = time.time()
            for i in range(speed_episodes):
                a, m = C.run_episode(task, seed + 20_000 + i, size, clearance_m=clearance_m)
                C.save_episode(os.path.join(d, f"e{i}.npz"), a, m)
            res[f"episodes_per_min_per_core_{size}px"] = 60 * speed_episodes / (time.time() - t1)
    if task in NO_VISION_TIMEOUT_S:
        n_blind = n_seeds if task == "peg" else min(n_seeds, 50)
        sight = _map(_bench_no_vision, jobs[:n_blind], workers, "no vision")
        res.update(no_vision_success_rate=float(np.mean(sight)), no_vision_seeds=len(sight))
    if task == "peg":
        res["hole_visibility"] = measure_hole_visibility(seeds=range(seed, seed + n_seeds))
        res["capture_range"] = measure_capture_range(task, clearance_m)
        # (filtered, raw) peak |f| in N when touching the block top at each approach speed
        from tasks.peg import PegExpert
        res["impact_peak_n"] = {f"{v * 1e3:.0f}mm_s": measure_impact(task, v)
                                for v in (PegExpert.approach_speed_mps, 0.01, 0.02, 0.05)}
    elif task == "connector":
        res["socket_visibility"] = measure_socket_visibility(seeds=range(seed, seed + 20))
        res["floor_impact_peak_n"] = {f"{v * 1e3:.0f}mm_s": measure_floor_impact(v, seed)
                                      for v in (0.002, 0.005, 0.02)}
    res["seconds"] = round(time.time() - t0, 1)
    return res


def _dilate(mask, px):
    """Binary dilation by a (2 px + 1) square."""
    out = mask.copy()
    H, W = mask.shape
    for dy in range(-px, px + 1):
        for dx in range(-px, px + 1):
            out[max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)] |= \
                mask[max(-dy, 0):H + min(-dy, 0), max(-dx, 0):W + min(-dx, 0)]
    return out


def _grey(rgb):
    return rgb.astype(float) @ np.array([0.299, 0.587, 0.114])


def measure_socket_visibility(seeds=range(20), size=C.IMAGE_SIZE_PX):
    """The connector socket in the wrist image at the start pose of each seed: the
    image is rendered as is and again with the fixture (board + socket walls) replaced
    by a board alone, both with the same light; the socket's pixels are those whose grey
    level changes. -> medians and ranges over the seeds of its share of the image (%),
    its mean contrast against the board it replaces (grey levels of 255), and whether
    it is in view at all."""
    from tasks.connector import BOARD_COLOR, BOARD_CENTRE_XY, BOARD_HALF_M
    share, contrast, local = [], [], []
    for s in seeds:
        env = C.make_env("connector", s, size)
        obs = env.reset()
        p, cid, t = env.p, env.cid, env.task
        a = _grey(obs["rgb"])
        p.removeBody(t.fixture_id, physicsClientId=cid)
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=list(BOARD_HALF_M), rgbaColor=BOARD_COLOR,
                                 physicsClientId=cid)
        p.createMultiBody(0, -1, vs, [*BOARD_CENTRE_XY, BOARD_HALF_M[2]], physicsClientId=cid)
        b = _grey(env.render_wrist())
        env.close()
        mask = np.abs(a - b) > 0.5
        share.append(100.0 * mask.mean())
        contrast.append(float(np.abs(a - b)[mask].mean()) if mask.any() else 0.0)
        # against the board as the image shows it around the socket (a 3 px ring)
        if mask.any():
            ring = _dilate(mask, 3) & ~mask
            local.append(float(abs(a[mask].mean() - a[ring].mean())))
    q = lambda v: dict(median=float(np.median(v)), min=float(np.min(v)), max=float(np.max(v)))
    return dict(image_size=size, seeds=[min(seeds), max(seeds)], in_view=float(np.mean(np.array(share) > 0)),
                share_pct=q(share), contrast_grey=q(contrast),
                socket_vs_ring_grey=q(local) if local else None)


# Episode timeout of the no-vision ablation: the peg's is the paper's 100 s (the touch
# walk then has all the time a policy would have); the connector's search is bounded by
# its own 40 s budget.
NO_VISION_TIMEOUT_S = {"peg": C.TIMEOUT_S, "connector": 40.0}


def _bench_no_vision(job):
    """The expert blind: it takes the target to be right under its start (aim_xy = the
    start xy, no visual servo), descends, then searches by touch as usual. Succeeds only
    where touch alone recovers the start offset."""
    task, seed, clearance_m = job
    env = C.make_env(task, seed, 8, clearance_m=clearance_m,
                     timeout_s=NO_VISION_TIMEOUT_S.get(task, C.TIMEOUT_S))
    env.render_enabled = False
    obs = env.reset()
    ex = env.expert()
    ex.aim_xy = obs["tcp_pos"][:2].copy()
    ex.deadband_m = float("inf")
    ok = _run_to_end(env, ex, obs) == "success"
    env.close()
    return ok


def measure_hole_visibility(seeds=range(20), grid=7, half_m=None):
    """The peg's hole in the wrist camera at the start pose: a grid x grid lattice of
    points over the opening and its rim band (+-half_m in the hole frame, 0.1 mm above
    the block top) is projected through the camera model (lib/camera.camera_pose);
    a point counts as seen when it lies inside the 60 deg field of view and a ray from
    the camera reaches it without hitting the robot (the peg is what can hide it).
    -> the seen share per seed: min, 5th percentile, median, and the seeds below 50%."""
    from lib.camera import HOLE_FOOTPRINT_HALF_M, camera_pose, hole_lattice, in_view, to_camera
    half_m = HOLE_FOOTPRINT_HALF_M if half_m is None else half_m
    shares = []
    for s in seeds:
        env = C.make_env("peg", s, 8)
        env.render_enabled = False
        env.reset()
        t, p = env.task, env.p
        tp, tq = env.robot.tcp_pose()[:2]
        eye, Rc = camera_pose(tp, tq, t.tool_tip_in_hand_m)
        pts = hole_lattice(t, half_m, grid, dz_m=1e-4)
        seen = sum(p.rayTest(list(eye), list(w), physicsClientId=env.cid)[0][0] != env.robot.id
                   for w in pts[in_view(to_camera(pts, eye, Rc))])
        shares.append(seen / grid ** 2)
        env.close()
    sh = np.array(shares)
    return dict(seeds=[min(seeds), max(seeds)], seen_share_min=float(sh.min()),
                seen_share_p5=float(np.percentile(sh, 5)), seen_share_median=float(np.median(sh)),
                seeds_below_half=[int(s) for s, v in zip(seeds, sh) if v < 0.5])


def measure_floor_impact(speed_mps, seed=0):
    """The expert's episode with its final approach (plug in the socket, down to the
    floor) at speed_mps and the safety stop lifted: -> (max filtered |f|, max raw |f|)
    in N over the steps up to the one at which the expert feels the floor (fz > 1 N),
    before its regulated press starts."""
    env = C.make_env("connector", seed, 8, force_limit_n=1e6)
    env.render_enabled = False
    obs = env.reset()
    ex = env.expert()
    ex.seat_speed_mps = speed_mps
    k_floor = None
    while env.status == "running" and ex.stage != "seat":
        pos, quat, grip, _ = ex.act(obs)
        if ex.stage == "seat":             # this step's action is the press: not sent
            break
        k_floor = len(env.force_log)
        obs = env.step(pos, quat, grip)
    log = np.array(env.force_log[max(k_floor - 5, 0):] if k_floor is not None else [(0.0, 0.0)])
    env.close()
    return float(log[:, 0].max()), float(log[:, 1].max())


# ----------------------------------------------------------------------------- 03_train
def matmul_rate(n=2048, reps=5, dtype=None):
    """FLOP/s of an n x n matmul in `dtype` (default fp32) with the current thread count
    (best of reps)."""
    import torch
    dtype = dtype or torch.float32
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return 2.0 * n ** 3 / (1e-3 * times_ms(lambda: a @ b, reps)[0])


def bench_train(args, cfg, tcfg):
    """Time training steps on the dataset, in fp32 and (where the hardware has it) under
    bf16/fp16 autocast, side by side; prints one JSON line of figures per precision."""
    import torch
    tr = import_stage("03_train")
    device = tr.resolve_device(args.device)
    torch.set_num_threads(args.threads or tr.n_cores())
    ds = tr.load_train_dataset(args.data)
    tr.check_dataset(ds, cfg, args.data)
    precisions = [False]
    if tcfg.mixed_precision and tr.mixed_precision(device)[0] is not None:
        precisions.append(True)
    rates = {}
    if device.type == "cpu":
        rates = {False: matmul_rate()}
        # the bf16 reference only where bf16 is hardware: emulated, a 2048^3 bf16 matmul
        # takes seconds, and the figure would describe nothing 03_train runs
        if tr.cpu_has_fast_bf16():
            rates[True] = matmul_rate(dtype=torch.bfloat16)
    return [_bench_train_one(args, cfg, tcfg, ds, device, amp_on, rates)
            for amp_on in precisions]


def _bench_train_one(args, cfg, tcfg, ds, device, amp_on, rates):
    import torch
    from torch.utils.flop_counter import FlopCounterMode
    tr, sota = import_stage("03_train"), import_stage("sota")
    maker = tr.BatchMaker(ds, ds.normalizer, in_ram=args.in_ram)
    sampler = tr.RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, tcfg.run_len, tcfg.seed)
    torch.manual_seed(tcfg.seed)
    mask = tr.parse_mask(args.mask)
    tr.check_encoder_flags(args.init_encoder, args.freeze_encoder, tcfg.feature_cache, mask)
    policy = sota.Policy(cfg, fusion=args.fusion, mask=mask).to(device)
    if args.init_encoder:            # the frozen-encoder recipes: 03_train's own loading
        tr.init_image_pathway(policy, args.init_encoder, args.freeze_encoder)
    cache_s = 0.0
    if tcfg.feature_cache:           # built once before training (03_train.FeatureCache)
        t0 = time.perf_counter()
        maker.cache = tr.FeatureCache(policy, ds.frames, tcfg.feature_cache, tcfg.aug_shift_px,
                                      tcfg.seed, progress=False)
        cache_s = time.perf_counter() - t0
    opt = tr.make_optimizer(policy, tcfg)
    ema = sota.EMA(policy, power=cfg.ema_power, max_decay=cfg.ema_max)
    loss_fn = tr.PolicyLoss(policy, cached=maker.cache is not None)
    cuda = device.type == "cuda"
    amp_dtype, amp, scaler = tr.mixed_precision(device, amp_on)
    B = tcfg.batch_size
    micro = tcfg.micro_batch if 0 < tcfg.micro_batch < B else B
    rng = np.random.default_rng(0)

    def one_step(step):
        t0, c0 = time.perf_counter(), time.process_time()
        batch = maker.make(sampler.batch(step, B), tcfg.aug_shift_px, rng).to(device)
        t_data = time.perf_counter() - t0
        tr.train_step(loss_fn, policy, opt, ema, batch, tcfg, micro, amp, scaler)
        if cuda:
            torch.cuda.synchronize()
        return time.perf_counter() - t0, t_data, batch.img.shape[0], time.process_time() - c0

    # FLOPs are counted (matmuls and convolutions, forward + backward) on an untimed
    # warm-up step; with --timed 1 (a long paper-preset step) on the timed step itself,
    # where the counter's per-op overhead is negligible.
    times, datas, uniq, cpus = [], [], [], []
    fc = FlopCounterMode(display=False)
    if args.timed > 1:
        with fc:
            one_step(0)
        one_step(1)
    for s in range(args.timed):
        with (fc if args.timed == 1 else nullcontext()):
            t, td, u, c = one_step(100 + s)
        times.append(t), datas.append(td), uniq.append(u), cpus.append(c)
    flops = fc.get_total_flops()
    step_s = float(np.median(times))
    mm = rates.get(bool(amp_on), float("nan"))
    res = dict(fusion=args.fusion, preset=args.preset, precision=str(amp_dtype or torch.float32),
               batch_size=B, run_len=tcfg.run_len, freeze_encoder=bool(args.freeze_encoder),
               feature_cache=int(tcfg.feature_cache), feature_cache_build_s=cache_s,
               n_draws=tcfg.n_draws, micro_batch=micro, threads=torch.get_num_threads(),
               steps=args.timed, step_s_median=step_s, step_s_min=float(np.min(times)),
               data_s_median=float(np.median(datas)), cpu_s_median=float(np.median(cpus)),
               samples_per_cpu_s=B / float(np.median(cpus)),
               samples_per_s=B / step_s, distinct_frames_mean=float(np.mean(uniq)),
               flops_per_step=flops, flop_per_s=flops / step_s,
               matmul_flop_per_s=mm, fraction_of_matmul=flops / step_s / mm,
               matmul_fp32_flop_per_s=rates.get(False, float("nan")),
               matmul_bf16_flop_per_s=rates.get(True, float("nan")),
               fraction_of_bf16_matmul=flops / step_s / rates.get(True, float("nan")),
               n_params=tr.num_params(policy), peak_rss_mb=tr.peak_rss_mb(),
               frames_in_ram=maker.frames_in_ram)
    print(json.dumps(res))
    return res


# ----------------------------------------------------------------------------- sota
def _min_median(fn, reps):
    """(min, median) wall time of fn() in ms after one warm-up call. The minimum is the
    better estimate on a machine shared with other jobs; the median shows the spread."""
    ts = times_ms(fn, reps)
    return ts[0], ts[len(ts) // 2]


def time_policy(cfg, fusion="sota", reps=5):
    """Times one decision's pieces at batch 1 (ms, (min, median)). Returns a dict."""
    import torch
    sota = import_stage("sota")
    pol = sota.Policy(cfg, fusion).eval()
    S = cfg.image_size
    g = torch.Generator().manual_seed(0)
    frames = torch.rand(1, cfg.T_w, 3, S, S, generator=g)
    of = torch.randn(1, cfg.T_w, cfg.d_force, generator=g)
    op = torch.randn(1, cfg.T_w, cfg.d_pose, generator=g)
    noise = torch.randn(1, cfg.T_h, cfg.d_action, generator=g)
    s = torch.tensor([cfg.N_diff - 1])
    with torch.no_grad():
        Z_img = pol.encode_frames(frames[0]).unsqueeze(0)            # (1, T_w, N_patch, d)
        films = pol.unet.film_cond(pol.fuse(Z_img, of, op)[0])

        def forward():          # encode all T_w frames + fuse + one denoiser step
            Z_fused, _ = pol.encode_obs(frames, of, op)
            return pol.unet(noise, s, pol.unet.film_cond(Z_fused))

        def sample_cached():    # rollout with a frame cache: only the newest frame is new
            z_new = pol.encode_frames(frames[0, -1:]).unsqueeze(0)
            Z_fused, _ = pol.fuse(torch.cat([Z_img[:, 1:], z_new], 1), of, op)
            return pol.sample(Z_fused, cfg.N_infer, noise=noise)

        out = {
            "encode_Tw": _min_median(lambda: pol.encode_frames(frames[0]), reps),
            "encode_1": _min_median(lambda: pol.encode_frames(frames[0, -1:]), reps),
            "fuse": _min_median(lambda: pol.fuse(Z_img, of, op), reps),
            "unet_step": _min_median(lambda: pol.unet(noise, s, films), reps),
            "forward": _min_median(forward, reps),
            "sample_all": _min_median(lambda: pol.sample(pol.encode_obs(frames, of, op)[0],
                                                      cfg.N_infer, noise=noise), reps),
            "sample_cached": _min_median(sample_cached, reps),
        }
    out["params_m"] = sum(p.numel() for p in pol.parameters()) / 1e6
    return out


def print_model_timings(presets, threads, reps, reps_paper):
    import torch
    sota = import_stage("sota")
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f} (other jobs raise the medians: trust the minima)")
    print(f"\nTimings of one decision, SO-TA, batch 1, {threads} thread(s), ms as min / median")
    for name in presets:
        cfg = sota.PRESETS[name]
        t = time_policy(cfg, "sota", reps if name == "quick" else reps_paper)
        f = lambda k: f"{t[k][0]:7.1f} / {t[k][1]:7.1f}"
        print(f"{name}: {cfg.image_size} px, grid {cfg.grid[0]}x{cfg.grid[1]}, "
              f"{t['params_m']:.1f} M params, N_infer = {cfg.N_infer}")
        print(f"  encode T_w = {cfg.T_w} frames        {f('encode_Tw')}")
        print(f"  encode the newest frame        {f('encode_1')}")
        print(f"  fuse (tokens -> Z_fused)       {f('fuse')}")
        print(f"  one UNet denoising step        {f('unet_step')}")
        print(f"  forward pass (all frames + fuse + 1 step)   {f('forward')}")
        print(f"  full sampling, all T_w frames encoded       {f('sample_all')}")
        print(f"  full sampling, frame cache (newest frame)   {f('sample_cached')}")


# ----------------------------------------------------------------------------- CLI
def main(argv=None):
    ap = argparse.ArgumentParser(description="Benchmarks of the chapters (docs/benchmarks.md).")
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("collect", help="01_collect's expert over many seeds, speed, forces")
    c.add_argument("--task", default="peg")
    c.add_argument("--episodes", type=int, default=200, help="seeds of the expert runs")
    c.add_argument("--seed", type=int, default=0, help="first seed")
    c.add_argument("--workers", type=int, default=2)
    c.add_argument("--clearance-mm", type=float, default=None,
                   help="override the task's total clearance in mm (default: the task's)")
    c.add_argument("--out", default="runs/collect_bench", help="folder of benchmark.json")
    t = sub.add_parser("train", help="03_train's steps timed (then any 03_train flags)")
    t.add_argument("--timed", type=int, default=10, metavar="N", help="timed training steps")
    m = sub.add_parser("model", help="the parts of one SO-TA decision at each preset")
    m.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: on a shared 2-core machine, 2 threads "
                        "stall on each other's barriers and time the other jobs)")
    m.add_argument("--reps", type=int, default=15, help="timed repetitions at the quick preset")
    m.add_argument("--reps-paper", type=int, default=3, help="timed repetitions at the paper preset")
    m.add_argument("--presets", nargs="+", default=["quick", "paper"], choices=("quick", "paper"))
    args, rest = ap.parse_known_args(argv)
    if args.what != "train" and rest:
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    if args.what == "collect":
        clearance_m = None if args.clearance_mm is None else args.clearance_mm * 1e-3
        if args.task == "erase":
            res = bench_erase(args.episodes, args.workers, args.seed)
        else:
            res = bench_collect(args.task, args.episodes, args.workers, args.seed, clearance_m)
        print(json.dumps(res, indent=2))
        os.makedirs(args.out, exist_ok=True)
        atomic_write_json(os.path.join(args.out, "benchmark.json"), res)
    elif args.what == "train":
        if args.timed < 1:
            ap.error("--timed must be >= 1")
        tr = import_stage("03_train")
        targs = tr.build_parser().parse_args(rest)
        targs.timed = args.timed
        try:
            bench_train(targs, *tr.configs_from_args(targs))
        except tr.TrainError as e:
            raise SystemExit(f"error: {e}")
    else:
        if args.threads < 1 or args.reps < 1 or args.reps_paper < 1:
            ap.error("--threads, --reps and --reps-paper must be >= 1")
        print_model_timings(args.presets, args.threads, args.reps, args.reps_paper)
    return 0


if __name__ == "__main__":
    sys.exit(main())
