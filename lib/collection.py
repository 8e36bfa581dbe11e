"""01_collect's collection run: many expert episodes into one folder (`collect`).

Each episode runs in a worker process of a spawn pool (one PyBullet DIRECT client each,
torch never imported) or in this process with one worker, under a tqdm progress bar.
Episode i retries with new seeds (RETRY_SEED_STRIDE) until its expert succeeds or
max_attempts is spent; only successes are saved, unless keep_failures. A rerun skips the
episodes already on disk and refuses a folder collected with other settings
(`resume_mismatch`). Then summary.json (every episode on disk plus this run's failed
attempts) and contact_sheet.png (lib.report). 01_collect keeps the names
(`01_collect.collect`); the world and the episode are the chapter's (make_env,
run_episode), imported when a run starts.
"""
import json
import os
import time

import numpy as np

from lib import import_stage
from lib.episode_files import (SCHEMA_VERSION, episode_path, existing_episode_meta,
                               load_episode, save_episode)
from lib.files import atomic_write_json

RETRY_SEED_STRIDE = 100_000     # attempt j of episode i uses seed + i + j * RETRY_SEED_STRIDE


def _chapter():
    """01_collect, imported on first use: it imports this module at its top."""
    return import_stage("01_collect")


def _collect_one(job):
    """Worker: episode i, retrying with new seeds until the expert succeeds.
    Each worker process has its own PyBullet DIRECT client (torch is never imported)."""
    (i, base_seed, task, image_size, perturb, out, keep_failures, max_attempts, timeout_s,
     clearance_m, recovery_noise_m, search_noise_m, late_noise_m) = job
    C = _chapter()
    env = C.make_env(task, base_seed + i, image_size, perturb, timeout_s=timeout_s, clearance_m=clearance_m)
    t0 = time.time()
    failures = []
    try:
        for j in range(max_attempts):
            seed = base_seed + i + j * RETRY_SEED_STRIDE
            arrays, meta = C.run_episode(seed=seed, env=env, recovery_noise_m=recovery_noise_m,
                                         search_noise_m=search_noise_m, late_noise_m=late_noise_m)
            meta.update(episode=i, attempts=j + 1)
            if meta["success"]:
                save_episode(episode_path(out, i), arrays, meta)
                return dict(i=i, ok=True, attempts=j + 1, steps=meta["steps"], failures=failures,
                            seconds=time.time() - t0, search_steps=meta["search_steps"],
                            max_force_n=meta["max_force_n"])
            failures.append(dict(seed=seed, status=meta["status"]))
            if keep_failures:
                save_episode(os.path.join(out, f"failed_{i:05d}_a{j}.npz"), arrays, meta)
    finally:
        env.close()
    return dict(i=i, ok=False, attempts=max_attempts, steps=0, failures=failures,
                seconds=time.time() - t0, search_steps=0, max_force_n=float("nan"))


def resume_mismatch(meta, task, image_size, perturb, recovery_noise_m, search_noise_m,
                    late_noise_m=0.0):
    """(setting, on disk, requested) for the first setting in which an episode already on
    disk differs from this collection's, or None. A resumed collection must not mix, say,
    clean demonstrations with kicked ones: the dataset would silently be neither."""
    want = dict(task=task, image_size=int(image_size), perturb=list(perturb),
                recovery_noise_m=float(recovery_noise_m), search_noise_m=float(search_noise_m),
                late_noise_m=float(late_noise_m))
    for key, v in want.items():
        have = meta.get(key, 0.0 if key.endswith("_noise_m") else None)   # noise: absent = 0
        if have != v:
            return key, have, v
    return None


def collect(task, episodes, out, seed=0, workers=2, image_size=None, perturb=(),
            keep_failures=False, max_attempts=5, timeout_s=None, progress=True, clearance_m=None,
            recovery_noise_m=0.0, search_noise_m=0.0, late_noise_m=0.0):
    """Collect `episodes` successful expert episodes into `out` (resumable). -> summary.
    image_size / timeout_s None: 01_collect's IMAGE_SIZE_PX / TIMEOUT_S."""
    from tqdm import tqdm
    C = _chapter()
    image_size = C.IMAGE_SIZE_PX if image_size is None else image_size
    timeout_s = C.TIMEOUT_S if timeout_s is None else timeout_s
    C.make_env(task, seed, image_size, perturb).close()        # validates names early
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, f".write_test_{os.getpid()}")
        open(probe, "w").close()
        os.remove(probe)
    except OSError as e:
        raise SystemExit(f"error: output folder {out!r} is not writable ({e.strerror})")
    todo = []
    for i in range(episodes):
        meta = existing_episode_meta(episode_path(out, i))
        if meta is None:
            todo.append(i)
            continue
        bad = resume_mismatch(meta, task, image_size, perturb, recovery_noise_m, search_noise_m,
                              late_noise_m)
        if bad:
            raise SystemExit(f"error: {episode_path(out, i)} was collected with {bad[0]}={bad[1]!r}, "
                             f"this run asks for {bad[2]!r}: use another --out folder")
    t0 = time.time()
    jobs = [(i, seed, task, image_size, tuple(perturb), out, keep_failures, max_attempts, timeout_s,
             clearance_m, recovery_noise_m, search_noise_m, late_noise_m) for i in todo]
    results = []
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"collect {task}",
               unit="ep", disable=not progress)
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(workers) as pool:
            for r in pool.imap_unordered(_collect_one, jobs):
                results.append(r)
                bar.update(1)
    else:
        for job in jobs:
            results.append(_collect_one(job))
            bar.update(1)
    bar.close()
    seconds = time.time() - t0
    # The summary covers every episode on disk (earlier runs included) plus this run's
    # failed attempts, so a resumed collection reports the same totals.
    metas = []
    for i in range(episodes):
        path = episode_path(out, i)
        if os.path.exists(path):
            metas.append(load_episode(path)[1])
    prev = {}
    sp = os.path.join(out, "summary.json")
    if os.path.exists(sp) and len(todo) < episodes:
        try:
            prev = json.load(open(sp))
        except (OSError, json.JSONDecodeError):
            prev = {}
    attempts = sum(m.get("attempts", 1) for m in metas) + sum(r["attempts"] for r in results if not r["ok"])
    successes = len(metas)
    steps = int(sum(m["steps"] for m in metas))
    search = [m.get("walk_steps", 0) for m in metas]
    summary = dict(task=task, episodes=successes, attempts=int(attempts), successes=successes,
                   expert_success_rate=successes / max(attempts, 1), steps=steps,
                   seconds=round(seconds + prev.get("seconds", 0.0) * (len(todo) < episodes), 2),
                   clearance_m=clearance_m if clearance_m is not None else C.task_class(task).clearance_m,
                   image_size=image_size, seed=seed,
                   perturb=list(perturb), workers=workers, requested=episodes,
                   failed_episodes=[r["i"] for r in results if not r["ok"]],
                   failure_status={s: sum(f["status"] == s for r in results for f in r["failures"])
                                   for s in ("force", "timeout")},
                   searching_fraction=float(np.mean([s >= 1 for s in search])) if search else 0.0,
                   mean_steps=steps / max(successes, 1),
                   max_force_n=max([m["max_force_n"] for m in metas], default=0.0),
                   contact_spike_max_n=max([m.get("contact_spike_n", 0.0) for m in metas], default=0.0),
                   schema_version=SCHEMA_VERSION)
    atomic_write_json(sp, summary)
    if metas:
        from lib.report import contact_sheet
        first = min(i for i in range(episodes) if os.path.exists(episode_path(out, i)))
        a, m = load_episode(episode_path(out, first))
        contact_sheet(a, m, os.path.join(out, "contact_sheet.png"))
    return summary
