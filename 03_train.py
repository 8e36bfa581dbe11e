"""03_train.py: train the SO-TA diffusion policy (paper Sec. III-B and Sec. VII-A).

What it does
    Reads the windowed dataset written by 02_preprocess (`data/TASK/dataset.npz`), builds
    `sota.Policy(cfg, fusion, mask)` and trains the epsilon-prediction objective
    (eq. diff_eps) over normalised pose-action chunks y_0 = a_{t:t+T_h-1}, conditioned on
    Z_fused of the observation window (eq. windowchunk), with the squared-cosine schedule
    (N_diff = 100, in sota.DiffusionSchedule), AdamW with a cosine schedule after a linear
    warm-up, gradient clipping, mixed precision where the hardware has fast bf16 (or
    fp16 on CUDA) and EMA weights for evaluation. The model's image size and
    windows are the dataset's (02_preprocess --image-size, --T-w, --T-h) unless
    --model-json sets them.

    Output, in RUN (= --out):
        ckpt.pt        model + EMA weights, optimiser, step, full config, normalisation
                       statistics, feature layout, schema version, the dataset's
                       fingerprint (written atomically at intervals and at the end;
                       `--resume` continues from it, with the same dataset only)
        meta.json      the human-readable summary of the same (no weights)
        metrics.jsonl  one line per log interval: step, loss, lr, val_loss, samples_per_s
        loss.png       the loss curves, drawn at the end (lib/report.py)
    lib/run_files.py writes and resumes these files.

    Later stages read the checkpoint with `lib.checkpoint.load_policy(path)`, which
    rebuilds the policy from the stored config and checks the schema version and the
    feature layout, without importing this file.

How it is fast on a 2-core CPU (each lever's measured gain is in docs/benchmarks.md;
`tools/bench.py train` times the steps)
    * A batch is drawn as runs of `run_len` consecutive windows of one episode. Windows
      of a run overlap in T_w - 1 frames, so 4 runs of 8 windows hold about 60 distinct
      frames instead of 256. Each distinct frame is encoded once by the ResNet and the
      patch tokens are gathered into (B, T_w, N_patch, d_model) before `fuse`.
    * With a frozen pretrained encoder (--freeze-encoder, the peg's and the connector's
      recipes) --feature-cache K encodes every frame once, at K augmentation shifts,
      before the loop (FeatureCache, lib/batches.py): a step then runs no ResNet at all.
    * One noise draw per window in the quick preset: `Policy.loss(..., n_draws)` makes
      extra draws cheap (a UNet pass each, no ResNet pass), but at equal CPU time a
      short run gained more from more optimiser steps (see TRAIN_PRESETS).
    * channels_last convolutions (set inside sota.Policy) and the fused AdamW kernel.
    * Two intra-op threads in one process, rather than two DDP processes of one thread
      (which pay a gloo all-reduce of every gradient each step).
    * The frames stay memory-mapped and the per-step features are normalised once;
      augmentation is one integer gather per distinct frame in the main process.
      Building a batch is a small part of a step, so there are no DataLoader workers
      (they would compete with the two compute threads).
    * OpenMP threads spin while they wait: when another job shares the two cores, pass
      --threads 1 (two spinning threads then stall each other by more than 20x).

Randomness and resume
    Every random choice of step s (which windows, the image shifts, the diffusion noise
    and timesteps, dropout) is drawn from generators seeded by (seed, rank, s). So a run
    killed after step k and resumed from its checkpoint (weights, EMA, optimiser, step)
    reaches bit-identical weights at step 2k, without storing generator states. Resume
    needs the same dataset: the checkpoint records its fingerprint (task, feature layout,
    normaliser statistics, arrays, frames; 02_preprocess.dataset_fingerprint), and
    --resume with a dataset that differs in any of them is refused (`dataset_mismatch`).

Multi-GPU
    `torchrun --nproc_per_node N 03_train.py ...` trains with DistributedDataParallel
    (NCCL on CUDA, gloo on CPU). --batch-size is the global batch; each rank draws its
    own batch of batch_size / N windows. Rank 0 writes the run directory. The ranks,
    their threads and the DDP wrapper are in lib/distributed.py.

Run
    .venv/bin/python 03_train.py --data data/peg/dataset.npz --fusion sota \
        --preset quick --out runs/peg_sota [--steps N] [--resume]
shows a progress bar and ends with "step 6400/6400  loss ...  val_loss ...  ->
runs/peg_sota/ckpt.pt". Expected (quick preset, 80 px, 2-core CPU): 0.35-0.4 s a step in
fp32 on an AVX2 CPU (the peg's main job trains 4,800 steps: 32 min), about 0.22 s with
bf16 on AMX (TRAIN_PRESETS); the eps-prediction loss falls from about 1 to below 0.05.

Tests: tests/test_train.py (loss falls, EMA formula, exact resume, fresh-process reload,
DDP on 2 gloo processes, sampler, augmentation, schedule, bad input).
"""

import copy
import json
import math
import os
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

import sota                                   # the model (Policy, Config, PRESETS, EMA)
from lib import import_stage
from lib import train_cli                     # the flags (--help) and the configs they make
from lib.checkpoint import CKPT_NAME, CheckpointError
# The plumbing has its home in lib/ and keeps its names here too (tr.mixed_precision):
# the batches, autocast, the ranks and threads, the run's state and the files of RUN/.
from lib.batches import (Batch, BatchMaker, FeatureCache, random_shift,  # noqa: F401
                         shift_frames)
from lib.distributed import (close as close_ranks, n_cores, resolve_device,  # noqa: F401
                             mean_over_ranks, start_ranks, weights_in_sync, wrap_ddp)
from lib.files import out_dir_problem
from lib.precision import cpu_has_fast_bf16, mixed_precision  # noqa: F401
from lib.run_files import (CURVE_NAME, METRICS_NAME, Interval, Run, TrainError,  # noqa: F401
                           check_dataset, dataset_and_config, dataset_mismatch,
                           init_image_pathway, load_encoder, load_train_dataset, num_params,
                           peak_rss_mb, resume_or_start, save_checkpoint)

pre = import_stage("02_preprocess")           # dataset, Normalizer, FEATURE_LAYOUT

# ---------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------
VAL_NOISE_SEED = 12345        # fixed noise for the validation loss, so lines compare


@dataclass
class TrainConfig:
    """Optimisation and sampling settings (the model's sizes live in sota.Config)."""
    epochs: int                # training length = epochs * samples_per_epoch windows
    samples_per_epoch: int     # an 'epoch' is a bookkeeping unit, as in the paper
    batch_size: int            # B, global over all ranks (paper: 256)
    run_len: int               # consecutive windows of one episode per run (1 = i.i.d.)
    lr: float                  # peak learning rate of AdamW
    warmup_steps: int          # linear warm-up, then cosine decay to 0
    betas: tuple = (0.95, 0.999)
    weight_decay: float = 1e-6
    grad_clip: float = 1.0     # max global grad norm
    n_draws: int = 1           # noise draws per encoded observation window
    micro_batch: int = 0       # >0: accumulate gradients over chunks of this many windows
    aug_shift_px: int = 4      # random shift of +-px per distinct frame (train only)
    feature_cache: int = 0     # >0 (frozen encoder only): Z_img of every frame computed once
                               # for this many shifts (FeatureCache); 0 encodes every step
    log_every: int = 100       # steps between metrics lines (and validation)
    ckpt_every: int = 500      # steps between checkpoints
    keep_every: int = 0        # >0: also keep ckpt_STEP.pt every this many steps (curves)
    keyframe_weight: float = 1.0  # >1: draw windows where the action changes this much more often
    start_weight: float = 1.0  # >1: draw the windows whose history still holds the start this much more often
    val_pairs_max: int = 256   # validation windows (fixed subset, fixed noise)
    seed: int = 0
    mixed_precision: bool = True  # autocast where the hardware has fast bf16 (or fp16)

    def total_steps(self):
        return max(1, (self.epochs * self.samples_per_epoch) // self.batch_size)


TRAIN_PRESETS = {
    # Quick: a short CPU run, tuned by equal-CPU-time runs on 80 px synthetic data
    # (val loss of the EMA weights after the same CPU time, B = 64 unless said):
    #   lr 3e-4: n_draws 4 (150 steps) 0.43 | 2 (190) 0.37 | 1 (230) 0.33
    #   lr 1e-3: n_draws 4 (150) 0.17 | 1 (230) 0.13 | 1, B = 32 (460 steps) 0.074
    #   lr 3e-3: n_draws 1 (230) 0.082
    #   A short run is limited by optimiser steps: one noise draw per window, a small
    #   batch (4 runs of 8 windows) and a high peak lr win.
    # Length: 6,400 steps (205k windows, about 27 min on 2 cores with bf16) is what the
    # 45-minute main job leaves after collection and evaluation. keyframe_weight 4: the
    # windows where the expert's action changes (the visual approach, touch-down, the
    # walk) are 27% of the data and carry what must be learnt; drawn 4x as often they
    # are 57% of the batches. keep_every: checkpoints for the learning curve.
    "quick": TrainConfig(epochs=50, samples_per_epoch=4096, batch_size=32, run_len=8,
                         lr=1e-3, warmup_steps=200, n_draws=1, log_every=200,
                         ckpt_every=400, keep_every=1600, keyframe_weight=4.0),
    # Paper: 4,000 epochs x 8,192 samples, B = 256, lr 1e-4 with 500 warm-up steps
    # (Diffusion Policy's defaults). micro_batch 32 keeps a 224 px CPU step near 4 GB;
    # on a GPU pass --micro-batch 0.
    "paper": TrainConfig(epochs=4000, samples_per_epoch=8192, batch_size=256, run_len=8,
                         lr=1e-4, warmup_steps=500, n_draws=1, micro_batch=32,
                         log_every=200, ckpt_every=2000, val_pairs_max=512),
}

FUSIONS = sota.FUSIONS                        # ("sota", "ca", "concat")
MASKABLE = sota.MASKABLE                      # ("force", "pose", "image")


# ---------------------------------------------------------------------------------------
# Training: the loop, one optimiser step, the metrics lines
# ---------------------------------------------------------------------------------------
def train(data, out, fusion="sota", mask=(), preset="quick", cfg=None, tcfg=None,
          device="auto", resume=False, steps=None, stop_after=None, threads=None,
          in_ram=False, progress=True, argv=None, callback=None, init_encoder=None,
          freeze_encoder=False):
    """Train a policy; returns a dict(step, total_steps, loss, val_loss, policy, ema, info).

    cfg (sota.Config) and tcfg (TrainConfig) default to the preset's; the preset's model
    then takes the dataset's image size, while a given cfg must match the dataset.
    `steps` overrides the preset's length; `stop_after` ends this call after that many
    steps (with a checkpoint) as if the run had been killed, for time-boxed jobs and
    resume tests. callback(step, policy, ema), if given, runs after every optimiser step
    (tests, probes). init_encoder: a file of image-pathway weights (load_encoder) that
    replaces the fresh initialisation of a new run; freeze_encoder keeps those weights
    fixed (no gradient, no update). The torch thread count is set for
    the run and restored afterwards.
    """
    threads_before = torch.get_num_threads()
    try:
        run = _setup(data, out, fusion, mask, preset, cfg, tcfg, device, resume, steps,
                     threads, in_ram, argv, init_encoder, freeze_encoder, progress)
        return _train_loop(run, stop_after, progress, callback)
    finally:
        torch.set_num_threads(threads_before)


def _train_loop(run, stop_after, progress, callback):
    """The loop: set the lr, draw the step's batch, one optimiser step (train_step), log
    and validate every log_every steps, save every ckpt_every steps and at the end."""
    tcfg, policy, opt, ema = run.tcfg, run.policy, run.opt, run.ema
    end_step = run.total_steps if stop_after is None else min(run.total_steps,
                                                              run.start_step + int(stop_after))
    bar = _progress_bar(run, progress)
    micro = tcfg.micro_batch if 0 < tcfg.micro_batch < run.local_B else run.local_B
    interval = Interval()
    last_loss, last_val = run.last_loss, run.last_val
    policy.train()
    step = run.start_step
    while step < end_step:
        t0 = time.perf_counter()
        lr = lr_at(step, tcfg, run.total_steps)
        for g in opt.param_groups:
            g["lr"] = lr
        # Every random draw of this step comes from (seed, rank, step): exact resume.
        aug_rng = np.random.default_rng(step_seed(tcfg.seed, run.rank, step, 1))
        torch.manual_seed(step_seed(tcfg.seed, run.rank, step, 2))
        batch = run.maker.make(run.sampler.batch(step, run.local_B), tcfg.aug_shift_px, aug_rng)
        batch = batch.to(run.device, non_blocking=run.cuda)
        step_loss = train_step(run.loss_fn, policy, opt, ema, batch, tcfg, micro, run.amp,
                               run.scaler, ddp=run.world > 1)
        step += 1
        if callback is not None:
            callback(step, policy, ema)
        if not math.isfinite(step_loss):
            raise TrainError(f"loss is {step_loss} at step {step} (lower --lr?)")
        if run.cuda:
            torch.cuda.synchronize()
        interval.add(step_loss, len(batch) * run.world, time.perf_counter() - t0)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{step_loss:.4f}", lr=f"{lr:.2e}", refresh=False)
        if step % tcfg.log_every == 0 or step == end_step:
            last_loss, last_val = log_interval(run, step, lr, interval, last_val)
        if (step % tcfg.ckpt_every == 0 or step == end_step
                or (tcfg.keep_every and step % tcfg.keep_every == 0)):
            save_checkpoint(run, step, last_loss, last_val)
    if bar is not None:
        bar.close()
    _finish(run, step, last_loss, last_val)
    return dict(step=step, total_steps=run.total_steps, loss=last_loss, val_loss=last_val,
                policy=policy, ema=ema, info=run.info)


def train_step(loss_fn, policy, opt, ema, batch, tcfg, micro, amp, scaler=None, ddp=False):
    """One optimiser step on `batch`: eq. (diff_eps) loss (accumulated over chunks of
    `micro` windows), backward, global-norm clipping, AdamW, EMA. Returns the loss."""
    opt.zero_grad(set_to_none=True)
    chunks = list(batch.split(micro)) if micro < len(batch) else [batch]
    step_loss = 0.0
    for i, b in enumerate(chunks):
        weight = len(b) / len(batch)     # the mean over the whole batch
        # DDP all-reduces the gradients once, on the last chunk
        sync = loss_fn.no_sync() if ddp and i < len(chunks) - 1 else nullcontext()
        with sync:
            with amp():
                loss = loss_fn(b.img, b.inv, b.force, b.pose, b.actions, tcfg.n_draws)
            scaled = loss * weight
            (scaler.scale(scaled) if scaler else scaled).backward()
        step_loss += float(loss.detach()) * weight
    if scaler:
        scaler.unscale_(opt)
    torch.nn.utils.clip_grad_norm_(policy.parameters(), tcfg.grad_clip)
    if scaler:
        scaler.step(opt)
        scaler.update()
    else:
        opt.step()
    ema.update(policy)
    return step_loss


def lr_at(step, tcfg, total_steps):
    """Linear warm-up over warmup_steps, then cosine decay to 0 at total_steps."""
    warm = min(tcfg.warmup_steps, max(total_steps - 1, 0))
    if step < warm:
        return tcfg.lr * (step + 1) / warm
    progress = (step - warm) / max(1, total_steps - warm)
    return tcfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def step_seed(seed, rank, step, stream):
    """A 63-bit seed that depends only on (seed, rank, step, stream)."""
    ss = np.random.SeedSequence([int(seed), int(rank), int(step), int(stream)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def log_interval(run, step, lr, interval, last_val):
    """One metrics.jsonl line (rank 0): the interval's mean training loss over all ranks,
    the validation loss of the EMA weights (fixed windows, fixed noise), the speed.
    Resets `interval`; returns (loss, val_loss)."""
    last_loss = mean_over_ranks(interval.loss / interval.n, run.world, run.device)
    sps = interval.samples / max(interval.seconds, 1e-9)
    if run.is_main:
        last_val = validation_loss(run.ema.model, run.maker, run.val_pairs, run.local_B,
                                   run.tcfg.n_draws, run.device, run.amp)
        row = dict(step=step, epoch=step * run.tcfg.batch_size / run.tcfg.samples_per_epoch,
                   loss=last_loss, lr=lr, val_loss=last_val, samples_per_s=sps,
                   peak_rss_mb=peak_rss_mb())
        with open(run.metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
    interval.__init__()
    return last_loss, last_val


def _progress_bar(run, progress):
    if not (progress and run.is_main):
        return None
    from tqdm import tqdm
    return tqdm(total=run.total_steps, initial=run.start_step, desc=f"train {run.fusion}",
                dynamic_ncols=True, mininterval=1.0)


def _finish(run, step, last_loss, last_val):
    """After the loop: with DDP, check that all ranks hold the same weights (and save
    that fact); at the end of the whole run, draw the loss curves."""
    if run.world > 1:
        run.info["ddp_weights_in_sync"] = weights_in_sync(run.policy, run.world, run.device)
        save_checkpoint(run, step, last_loss, last_val)
        dist.barrier()
    if run.is_main and step >= run.total_steps and os.path.exists(run.metrics_path):
        from lib.report import loss_curves
        loss_curves(run.metrics_path, os.path.join(run.out, CURVE_NAME),
                    title=f"{run.ds.meta.get('task', '')} {run.fusion} "
                          f"mask={'+'.join(run.mask) or 'none'}")


# ---------------------------------------------------------------------------------------
# Setup: the arguments, the ranks, the data, the model, the optimiser
# ---------------------------------------------------------------------------------------
def check_encoder_flags(init_encoder, freeze_encoder, feature_cache, mask):
    """--init-encoder / --freeze-encoder / --feature-cache / --mask combinations that
    cannot work (one-line TrainError)."""
    if freeze_encoder and not init_encoder:
        raise TrainError("--freeze-encoder needs --init-encoder FILE (the weights to keep)")
    if feature_cache and not freeze_encoder:
        raise TrainError("--feature-cache needs --freeze-encoder: a trained encoder's "
                         "tokens change at every step")
    if feature_cache and "image" in mask:
        raise TrainError("--feature-cache with --mask image: there is nothing to cache")


def _setup(data, out, fusion, mask, preset, cfg, tcfg, device, resume, steps, threads,
           in_ram, argv, init_encoder=None, freeze_encoder=False, progress=True):
    """Check the arguments, start the ranks, load the data, build the model, optimiser
    and EMA (seeded), and resume from RUN/ckpt.pt when asked -> Run."""
    if fusion not in FUSIONS:
        raise TrainError(f"--fusion: unknown fusion {fusion!r} (choose from {', '.join(FUSIONS)})")
    mask = parse_mask(",".join(mask)) if not isinstance(mask, str) else parse_mask(mask)
    if preset not in TRAIN_PRESETS:
        raise TrainError(f"--preset: unknown preset {preset!r}")
    problem = out_dir_problem(out)       # before anything is computed or written
    if problem:
        raise TrainError(f"--out {out}: {problem}")
    fit_to_data = cfg is None
    cfg = copy.deepcopy(cfg if cfg is not None else sota.PRESETS[preset])
    tcfg = copy.deepcopy(tcfg if tcfg is not None else TRAIN_PRESETS[preset])
    total_steps = int(steps) if steps is not None else tcfg.total_steps()
    if total_steps < 1:
        raise TrainError(f"--steps must be >= 1 (got {total_steps})")

    rank, world, local_rank, device, threads = start_ranks(device, threads, tcfg.batch_size)
    ds, cfg = dataset_and_config(data, cfg, fit_to_data)
    maker = BatchMaker(ds, ds.normalizer, in_ram=in_ram)
    weights = keyframe_weights(ds, tcfg.keyframe_weight) if tcfg.keyframe_weight != 1 else None
    if tcfg.start_weight != 1:
        w_start = start_weights(ds, tcfg.start_weight, cfg.T_w)
        weights = w_start if weights is None else weights * w_start
    sampler = RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, tcfg.run_len,
                         seed=tcfg.seed, rank=rank, window_weight=weights)
    val_pairs = None
    if len(ds.val_pairs):
        val_pairs = RunSampler(ds.val_pairs, ds.obs_idx, ds.episode,
                               tcfg.run_len).fixed_runs(tcfg.val_pairs_max)

    torch.manual_seed(tcfg.seed)                 # the initial weights
    policy = sota.Policy(cfg, fusion=fusion, mask=mask).to(device)  # channels_last inside
    check_encoder_flags(init_encoder, freeze_encoder, tcfg.feature_cache, mask)
    if init_encoder:                             # before the EMA copies the weights
        init_image_pathway(policy, init_encoder, freeze_encoder)
    opt = make_optimizer(policy, tcfg)
    ema = sota.EMA(policy, power=cfg.ema_power, max_decay=cfg.ema_max)
    amp_dtype, amp, scaler = mixed_precision(device, tcfg.mixed_precision)
    info = dict(fusion=fusion, mask=list(mask), preset=preset, data=os.path.abspath(data),
                world_size=world, device=str(device), threads=int(threads),
                amp=str(amp_dtype) if amp_dtype else None, total_steps=total_steps,
                n_params=num_params(policy), frames_in_ram=maker.frames_in_ram,
                argv=argv, init_encoder=os.path.abspath(init_encoder) if init_encoder else None,
                freeze_encoder=bool(freeze_encoder))
    run = Run(data, out, fusion, mask, cfg, tcfg, total_steps, rank, world, device,
              tcfg.batch_size // world, ds, maker, sampler, val_pairs, policy, opt, ema,
              amp, scaler, info, dataset_fp=pre.dataset_fingerprint(ds))
    resume_or_start(run, resume)
    # after resume: the tokens of the weights in use; none for a run already finished
    # (reproduce.sh's later modes rerun this stage and find it done)
    if tcfg.feature_cache and run.start_step < run.total_steps:
        maker.cache = FeatureCache(policy, ds.frames, tcfg.feature_cache, tcfg.aug_shift_px,
                                   tcfg.seed, progress=progress and run.is_main)
        info["feature_cache_mb"] = round(maker.cache.megabytes, 1)
    run.loss_fn = PolicyLoss(policy, cached=maker.cache is not None)
    if world > 1:
        # With the image masked the policy skips its ResNet: those weights get no grad.
        run.loss_fn = wrap_ddp(run.loss_fn, device, local_rank, find_unused="image" in mask)
    return run


def make_optimizer(policy, tcfg):
    """AdamW (Diffusion Policy's betas and weight decay). The fused kernel took 13 ms a
    step for the 9 M-parameter quick model against 45 ms for the default (foreach), one
    thread; it computes the same update."""
    kw = dict(lr=tcfg.lr, betas=tuple(tcfg.betas), weight_decay=tcfg.weight_decay)
    try:
        return torch.optim.AdamW(policy.parameters(), fused=True, **kw)
    except (RuntimeError, TypeError):   # a device or dtype without the fused kernel
        return torch.optim.AdamW(policy.parameters(), **kw)


def parse_mask(text):
    """'none' | 'force' | 'pose' | 'force,pose' | ... -> sorted tuple of modality names."""
    if text is None or text.strip().lower() in ("", "none"):
        return ()
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in MASKABLE]
    if bad:
        raise TrainError(f"--mask: unknown modality {bad[0]!r} (choose from "
                         f"none or a comma list of {', '.join(MASKABLE)})")
    return tuple(sorted(set(names)))


# ---------------------------------------------------------------------------------------
# Batches: runs of consecutive windows (their frames and shifts: lib/batches.py)
# ---------------------------------------------------------------------------------------
def keyframe_weights(ds, weight, xy_min_m=5e-5, dz_change_m=1e-4):
    """Per-pair sampling weights that favour the windows where the expert's action
    changes (keyframe-focused imitation, Wen et al. 2021): `weight` for a window whose
    action chunk moves in xy (the visual approach, the walk by touch) or whose z step
    changes between consecutive actions (touch-down, entering the hole), 1 elsewhere
    (the constant descent and the steady push, most of an episode). From the actions
    alone, no privileged state."""
    act = np.asarray(ds.action, np.float64)[np.asarray(ds.act_idx)]      # (P, T_h, 10)
    moves_xy = np.abs(act[:, :, 0:2]).max(axis=(1, 2)) > xy_min_m
    dz_changes = np.abs(np.diff(act[:, :, 2], axis=1)).max(axis=1) > dz_change_m
    return np.where(moves_xy | dz_changes, float(weight), 1.0)


def start_weights(ds, weight, n_start):
    """Per-pair weights: `weight` for the windows whose newest observation is one of the
    first `n_start` steps of its episode, 1 elsewhere. There the history is the start
    hold and says nothing about where to go: the first decision must come from the image
    (and it is one window in a hundred). Every later window of a smooth approach can be
    predicted from the motion it has already made, which is what a copycat policy
    learns instead (Wen et al. 2020)."""
    local = np.asarray(ds.step)[np.asarray(ds.obs_idx)[:, -1]]    # step within its episode
    return np.where(local < int(n_start), float(weight), 1.0)


class RunSampler:
    """Draws batches as runs of `run_len` consecutive windows of one episode.

    The pairs are ordered by (episode, newest observed step). A run starts at any of
    the n + run_len - 1 offsets -(run_len - 1) .. n - 1 of an episode with n pairs and
    is clipped to the episode, so every window is covered by exactly run_len of the
    offsets: windows are drawn uniformly, the first and last ones of an episode (the
    approach and the final push) as often as the middle ones. Runs at an episode's ends
    are shorter. The batch of step s depends only on (seed, rank, s): resume needs no
    sampler state.
    """

    def __init__(self, pairs, obs_idx, episode, run_len, seed=0, rank=0, window_weight=None):
        pairs = np.asarray(pairs, dtype=np.int64)
        if pairs.size == 0:
            raise TrainError("the dataset has no training windows")
        newest = np.asarray(obs_idx)[pairs, -1].astype(np.int64)
        ep = np.asarray(episode)[newest]
        order = np.lexsort((newest, ep))
        self.pairs = pairs[order]
        _, first, count = np.unique(ep[order], return_index=True, return_counts=True)
        lo, hi = [], []
        for f, n in zip(first, count):
            s = np.arange(f - run_len + 1, f + n)          # all offsets touching e
            lo.append(np.maximum(s, f))
            hi.append(np.minimum(s + run_len, f + n))
        self.lo, self.hi = np.concatenate(lo), np.concatenate(hi)
        self.run_len, self.seed, self.rank = run_len, seed, rank
        # window_weight (per pair id, optional): a run is drawn in proportion to the
        # mean weight of its windows (keyframe_weights); None keeps the uniform draw.
        self.p_run = None
        if window_weight is not None:
            w = np.asarray(window_weight, np.float64)[self.pairs]
            c = np.r_[0.0, np.cumsum(w)]
            run_w = (c[self.hi] - c[self.lo]) / (self.hi - self.lo)
            self.p_run = run_w / run_w.sum()

    def runs(self, step, batch_size):
        """The runs of `step`: a list of pair-id arrays, batch_size ids in all."""
        rng = np.random.default_rng(step_seed(self.seed, self.rank, step, 0))
        out, have = [], 0
        while have < batch_size:
            n_runs = -(-(batch_size - have) // self.run_len)
            ks = (rng.integers(0, len(self.lo), size=n_runs) if self.p_run is None
                  else rng.choice(len(self.lo), size=n_runs, p=self.p_run))
            for k in ks:
                take = min(self.hi[k] - self.lo[k], batch_size - have)
                if take > 0:
                    out.append(self.pairs[self.lo[k]:self.lo[k] + take])
                    have += take
        return out

    def batch(self, step, batch_size):
        """(batch_size,) pair ids for `step`."""
        return np.concatenate(self.runs(step, batch_size))

    def fixed_runs(self, n_pairs):
        """A deterministic spread of runs (for validation), about n_pairs windows."""
        full = np.flatnonzero(self.hi - self.lo == self.run_len)
        cand = full if len(full) else np.arange(len(self.lo))
        n_runs = max(1, min(len(cand), -(-n_pairs // self.run_len)))
        pick = cand[np.unique(np.linspace(0, len(cand) - 1, n_runs).round().astype(int))]
        runs = [self.pairs[self.lo[k]:self.hi[k]] for k in pick]
        return np.concatenate(runs)[:n_pairs]


# ---------------------------------------------------------------------------------------
# The loss of one batch, as a module (so DDP can wrap it)
# ---------------------------------------------------------------------------------------
class PolicyLoss(nn.Module):
    """eq. (diff_eps) for a Batch: encode distinct frames once, gather, fuse, denoise.
    cached: the batches carry the frames' tokens (FeatureCache) in place of images."""

    def __init__(self, policy, cached=False):
        super().__init__()
        self.policy, self.cached = policy, bool(cached)

    def forward(self, img, inv, force, pose, actions, n_draws: int = 1):
        # (U, N_patch, d_model), or (U, 1, d_vis) for concat
        Z = img if self.cached else self.policy.encode_frames(img)
        # Gather each window's frames: (B, T_w, N_patch, d_model). index_select, not
        # Z[inv]: the backward of advanced indexing (index_put_ with accumulate) adds the
        # gradients of a frame shared by several windows in a thread-dependent order on
        # the CPU, so two 2-thread runs with one seed drifted apart in the last bits;
        # index_select's backward (index_add_) adds them in a fixed order.
        Z_img = Z.index_select(0, inv.reshape(-1)).view(*inv.shape, *Z.shape[1:])
        Z_fused, _ = self.policy.fuse(Z_img, force, pose)   # (B, T_w, d)
        return self.policy.loss(Z_fused, actions, n_draws=n_draws)


@torch.no_grad()
def validation_loss(policy, maker, pairs, batch_size, n_draws, device, amp):
    """Mean loss over fixed windows with fixed noise (VAL_NOISE_SEED), eval mode."""
    if pairs is None or len(pairs) == 0:
        return None
    was_training = policy.training
    policy.eval()
    loss_fn = PolicyLoss(policy, cached=maker.cache is not None)
    total, n = 0.0, 0
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(VAL_NOISE_SEED)
        for a in range(0, len(pairs), batch_size):
            b = maker.make(pairs[a:a + batch_size]).to(device)
            with amp():
                loss = loss_fn(b.img, b.inv, b.force, b.pose, b.actions, n_draws)
            total += float(loss) * len(b)
            n += len(b)
    policy.train(was_training)
    return total / n


# ---------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------
def build_parser():
    """`03_train.py --help`: lib/train_cli.py's flags with this chapter's presets."""
    return train_cli.build_parser(TRAIN_PRESETS)


def configs_from_args(args):
    """(sota.Config, TrainConfig): the preset's, with the flags' overrides."""
    return train_cli.configs_from_args(args, TRAIN_PRESETS)


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        parse_mask(args.mask)
        cfg, tcfg = configs_from_args(args)
        if not args.out:
            raise TrainError("--out is required (the run directory)")
        res = train(args.data, args.out, fusion=args.fusion, mask=args.mask,
                    preset=args.preset, cfg=cfg, tcfg=tcfg, device=args.device,
                    resume=args.resume, steps=args.steps, stop_after=args.stop_after,
                    threads=args.threads, in_ram=args.in_ram,
                    progress=not args.no_progress, argv=list(sys.argv if argv is None else argv),
                    init_encoder=args.init_encoder, freeze_encoder=args.freeze_encoder)
    except (TrainError, CheckpointError) as e:
        raise SystemExit(f"error: {e}")
    finally:
        close_ranks()
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"step {res['step']}/{res['total_steps']}  loss {res['loss']}  "
              f"val_loss {res['val_loss']}  -> {os.path.join(args.out, CKPT_NAME)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
