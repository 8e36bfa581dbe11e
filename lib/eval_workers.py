"""04_rollout's evaluation over seeds: resumable, spread over W cores.

    evaluate                            the seeds not yet in OUT/results.jsonl, each
                                        appended as it finishes (04_rollout's command)
    run_seeds                           the records of the seeds to run, as they finish:
                                        K = 1 episode at a time per worker (a Pool, or this
                                        process for one worker), or K in lockstep
    _worker_init, _worker_run, _worker_run_batch
                                        a worker: its own copy of the checkpoint (checked
                                        against the weights run() recorded), one episode
                                        (the cutoff wrapper, the --video recordings) or K
                                        at a time (rollout_batch)
    _exit_with_parent                   the watchdog: a worker ends once its parent is gone
    _evaluate_batched, _batch_worker    K > 1 on W > 1: one spawned process per worker,
                                        the records back through one queue

The episodes are 04_rollout's (rollout_episode, rollout_batch, rollout_with_cutoff),
imported when a worker runs one; results.jsonl is written by the caller.
"""
import contextlib
import multiprocessing as mp
import os
import pickle
import queue
import time

import torch

from lib import import_stage
from lib.checkpoint import weights_digest
from lib.eval_files import (RolloutError, append_result, claim_folder, load_checkpoint,
                            read_results)


def _rollout():
    return import_stage("04_rollout")


def evaluate(settings, seeds, workers=1, progress=True, envs_per_worker=1):
    """Run the seeds not yet in OUT/results.jsonl, appending each as it finishes.
    Returns all records (old and new) in seed order.
    envs_per_worker K = 1: one episode at a time per worker (rollout_episode), the seeds
    handed out as workers free up. K > 1 (single attempts; the cutoff wrapper always runs
    one at a time): worker w of W takes the seeds w, w + W, w + 2W, ... of the list to
    run, K at a time (rollout_batch), so the same command forms the same batches.
    OUT/eval_config.json (claim_folder) refuses a folder that holds another
    evaluation's results."""
    out = settings["out"]
    os.makedirs(out, exist_ok=True)
    res_path = os.path.join(out, "results.jsonl")
    envs = int(envs_per_worker) if settings["cutoff_s"] is None else 1
    claim_folder(settings, envs)
    done = {r["seed"] for r in read_results(res_path)}
    todo = [s for s in seeds if s not in done]
    bar = _tqdm(len(todo), progress)
    if todo:
        with contextlib.closing(run_seeds(settings, todo, workers, envs)) as records:
            for r in records:
                append_result(res_path, r)
                bar.update(1)
                bar.set_postfix_str(f"seed {r['seed']} {r['reason']} {r['time_s']:.1f}s")
    bar.close()
    wanted = set(seeds)
    return sorted((r for r in read_results(res_path) if r["seed"] in wanted),
                  key=lambda r: r["seed"])


def _tqdm(total, enabled):
    from tqdm import tqdm
    return tqdm(total=total, disable=not enabled, desc="episodes", unit="ep")


def run_seeds(settings, todo, workers, envs):
    """The records of the seeds `todo` (not run yet), as they finish (04_rollout.evaluate).
    envs K = 1: one episode at a time per worker (_worker_run), the seeds handed out as
    workers free up; K > 1: worker w of W runs todo[w::W], K at a time (_evaluate_batched)."""
    if envs > 1:
        yield from _evaluate_batched(settings, todo, workers, envs)
        return
    if workers <= 1:
        _worker_init(settings)
        it = map(_worker_run, todo)
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(min(workers, len(todo)), _worker_init,
                                            (settings,))
        it = pool.imap_unordered(_worker_run, todo)
    try:
        yield from it
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()


_W = {}  # per-worker state: the loaded policy and the settings


def _exit_with_parent(parent_pid, poll_s=1.0):
    """A worker's watchdog thread: end the process once its parent is gone. A killed
    evaluation (SIGTERM, SIGKILL) runs no clean-up, and its spawned workers would go on
    simulating for nobody, on the cores the next job needs."""
    while os.getppid() == parent_pid:
        time.sleep(poll_s)
    os._exit(1)


def _worker_init(settings):
    import threading
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    torch.set_num_threads(1)
    policy, normalizer, ckpt, _ = load_checkpoint(settings["ckpt"], settings["task"],
                                                  settings["extra_mask"])
    # A worker loads the checkpoint again: a run still training into the same path may
    # have replaced it since run() recorded its weights. Reported by the first episode
    # (_check_weights), not here: a Pool restarts a failing initializer forever.
    changed = (settings.get("ckpt_weights") and
               weights_digest(ckpt) != settings["ckpt_weights"])
    _W.update(settings=settings, policy=policy, normalizer=normalizer, ckpt=ckpt,
              weights_changed=bool(changed))


def _check_weights():
    if _W.get("weights_changed"):
        raise RolloutError(f"--ckpt {_W['settings']['ckpt']}: replaced while the evaluation "
                           f"started (a worker read other weights); rerun once nothing writes it")


def _episode_kw(s):
    """The settings every episode of an evaluation takes (rollout_episode / rollout_batch)."""
    return dict(task=s["task"], use_cache=s["use_cache"], force_limit_n=s["force_limit_n"],
                limits={k: s[k] for k in _rollout().CLAMP_DEFAULTS})


def _worker_run(seed):
    _check_weights()
    s = _W["settings"]
    record = seed in s["video_seeds"]
    ro = _rollout()
    kw = _episode_kw(s)
    if s["cutoff_s"] is not None:
        # the episode's timeout is the wrapper's total budget (100 s in the paper)
        r = ro.rollout_with_cutoff(_W["policy"], _W["normalizer"], _W["ckpt"], seed,
                                   s["n_infer"], s["n_action"], s["cutoff_s"],
                                   budget_s=s["timeout_s"], perturb=s["perturb"], **kw)
    else:
        r = ro.rollout_episode(_W["policy"], _W["normalizer"], _W["ckpt"], seed, s["n_infer"],
                               s["n_action"], s["timeout_s"], s["perturb"], record=record, **kw)
        if record:
            os.makedirs(os.path.join(s["out"], "videos"), exist_ok=True)
            from lib.video import VideoError, write_rollout_video
            try:
                write_rollout_video(r.pop("frames"),
                                    os.path.join(s["out"], "videos", f"seed_{seed:05d}.webm"))
            except VideoError as e:
                raise RolloutError(str(e))
    return r


def _evaluate_batched(settings, todo, workers, envs):
    """The records of the seeds `todo`, as they finish: in this process (workers 1) or in
    W spawned workers, worker w running todo[w::W] K = envs at a time (_batch_worker)."""
    n = min(workers, len(todo))
    if n <= 1:
        _worker_init(settings)
        yield from _worker_run_batch(todo, envs)
        return
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_batch_worker, args=(settings, todo[w::n], envs, q),
                         daemon=True) for w in range(n)]
    for p in procs:
        p.start()
    try:
        running = n
        while running:
            try:
                kind, payload = q.get(timeout=2.0)
            except queue.Empty:
                dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise RolloutError(f"an evaluation worker died (exit code {dead[0]}) "
                                       f"without a message; rerun to resume")
                continue
            if kind == "record":
                yield payload
            elif kind == "done":
                running -= 1
            else:
                raise payload
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()


def _batch_worker(settings, seeds, envs, q):
    """A spawned worker of _evaluate_batched: ("record", r) per finished episode, then
    ("done", None); or ("error", exception), re-raised in the main process."""
    try:
        _worker_init(settings)
        for r in _worker_run_batch(seeds, envs):
            q.put(("record", r))
        q.put(("done", None))
    except BaseException as e:      # also KeyboardInterrupt: the main process decides
        try:
            pickle.dumps(e)
        except Exception:
            e = RolloutError(f"evaluation worker: {type(e).__name__}: {e}")
        q.put(("error", e))


def _worker_run_batch(seeds, envs):
    """One worker's seeds: those with a video one at a time (_worker_run: the recording
    path), the others K = envs at a time (rollout_batch)."""
    _check_weights()
    s = _W["settings"]
    video = [x for x in seeds if x in s["video_seeds"]]
    for seed in video:
        yield _worker_run(seed)
    yield from _rollout().rollout_batch(_W["policy"], _W["normalizer"], _W["ckpt"],
                                        [x for x in seeds if x not in video], s["n_infer"],
                                        s["n_action"], s["timeout_s"], s["perturb"],
                                        envs=envs, **_episode_kw(s))
