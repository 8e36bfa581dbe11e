"""The files of a training run (03_train): the dataset it reads, RUN/ it writes.

    Run                                 a run's state: what the loop and the files use
    dataset_and_config, load_train_dataset, check_dataset
                                        --data, loaded and checked against the model
                                        config, every failure one TrainError line
    save_checkpoint                     RUN/ckpt.pt (lib.checkpoint's schema) and
                                        RUN/meta.json, atomically
    resume_or_start, dataset_mismatch   --resume: the same dataset, fusion, mask and
                                        model config, or a one-line refusal
    Interval, peak_rss_mb, truncate_metrics
                                        what a RUN/metrics.jsonl line sums; the file cut
                                        back to a checkpoint's step
    load_encoder, init_image_pathway    --init-encoder FILE [--freeze-encoder]

Nothing here imports 03_train.
"""
import dataclasses
import json
import os
import resource
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from lib import import_stage
from lib.checkpoint import (CKPT_NAME, META_NAME, SCHEMA_VERSION, layout_mismatch, plain,
                            read_checkpoint)
from lib.files import atomic_torch_save, atomic_write

pre = import_stage("02_preprocess")           # load_dataset, dataset_fingerprint

METRICS_NAME = "metrics.jsonl"
CURVE_NAME = "loss.png"


class TrainError(Exception):
    """A bad input (file, field or flag); main() prints it as one line and exits 1."""


@dataclass
class Run:
    """Everything 03_train's loop needs, built by its `_setup`, and what the files
    of RUN/ below are written from."""
    data: str
    out: str
    fusion: str
    mask: tuple
    cfg: object                  # sota.Config
    tcfg: object                 # 03_train.TrainConfig
    total_steps: int
    rank: int
    world: int
    device: torch.device
    local_B: int                 # windows per rank and step
    ds: object                   # 02_preprocess.Dataset
    maker: object                # lib.batches.BatchMaker
    sampler: object              # 03_train.RunSampler
    val_pairs: np.ndarray        # fixed validation windows, or None
    policy: object               # sota.Policy
    opt: torch.optim.Optimizer
    ema: object                  # sota.EMA
    amp: object                  # autocast context factory
    scaler: object               # GradScaler for fp16 on CUDA, else None
    info: dict                   # run facts stored in the checkpoint and meta.json
    dataset_fp: dict = None      # 02_preprocess.dataset_fingerprint of ds, in the checkpoint
    loss_fn: object = None       # 03_train.PolicyLoss, DDP-wrapped with several ranks
    start_step: int = 0
    last_loss: float = None
    last_val: float = None

    @property
    def is_main(self):
        return self.rank == 0

    @property
    def cuda(self):
        return self.device.type == "cuda"

    @property
    def metrics_path(self):
        return os.path.join(self.out, METRICS_NAME)


def fields_from_data(meta):
    """The model config fields a dataset fixes (its meta): the image size and the windows
    (02_preprocess --image-size, --T-w, --T-h) -> {field: value}. One home for both ways
    in: train() with the preset's config, and --model-json where it does not set them."""
    lay = meta.get("feature_layout") or {}
    out = {"image_size": int(meta["image_size"])} if "image_size" in meta else {}
    out.update({k: int(lay[k]) for k in ("T_w", "T_h") if k in lay})
    return out


def dataset_and_config(data, cfg, fit_to_data):
    """--data loaded, and the model config fitted to it and checked -> (ds, cfg): the
    dataset's image size and windows (T_w, T_h: 02_preprocess --T-w, --T-h) where the
    config is the preset's (fit_to_data; an explicit --model-json must match them),
    the widths of 02_preprocess --extra features."""
    ds = load_train_dataset(data)
    if fit_to_data:
        cfg = dataclasses.replace(cfg, **fields_from_data(ds.meta))
    if pre.extra_of(ds.meta.get("feature_layout")):   # 02_preprocess --extra
        lay = ds.meta["feature_layout"]
        cfg = dataclasses.replace(cfg, d_force=int(lay["d_force"]), d_pose=int(lay["d_pose"]),
                                  d_action=int(lay["d_action"]), extra=pre.extra_of(lay))
    check_dataset(ds, cfg, data)
    return ds, cfg


def load_train_dataset(data):
    """02_preprocess.load_dataset of --data, with every failure as one TrainError line."""
    if not os.path.exists(data):
        raise TrainError(f"--data {data}: no such dataset (build it with 02_preprocess.py)")
    try:
        return pre.load_dataset(data)
    except pre.PreprocessError as e:
        raise TrainError(f"--data: {e}")
    except (OSError, ValueError, KeyError) as e:
        raise TrainError(f"--data {data}: cannot load the dataset ({type(e).__name__}: {e})")


def check_dataset(ds, cfg, data_path):
    """The dataset must have been built for this model config (one-line errors)."""
    meta = ds.meta
    layout = meta.get("feature_layout")
    if not isinstance(layout, dict):
        raise TrainError(f"{data_path}: dataset meta has no feature_layout")
    try:
        ours = pre.layout_for(layout)
    except pre.PreprocessError as e:
        raise TrainError(f"{data_path}: dataset feature_layout: {e}")
    diff = layout_mismatch(layout, ours)
    if diff:
        raise TrainError(f"{data_path}: dataset feature_layout field {diff[0]!r} is "
                         f"{diff[1]!r} but 02_preprocess.FEATURE_LAYOUT has {diff[2]!r}; "
                         f"rebuild it with 02_preprocess.py")
    for key in ("d_force", "d_pose", "d_action", "T_w", "T_h"):
        if key in layout and hasattr(cfg, key) and layout[key] != getattr(cfg, key):
            raise TrainError(f"{data_path}: dataset feature_layout {key}={layout[key]} "
                             f"does not match the model config {key}={getattr(cfg, key)}")
    size = int(meta.get("image_size", ds.frames.shape[1]))
    if size != cfg.image_size or ds.frames.shape[1:3] != (size, size):
        raise TrainError(f"{data_path}: dataset image_size {size} (frames "
                         f"{tuple(ds.frames.shape[1:3])}) does not match the model config "
                         f"image_size {cfg.image_size}; rebuild with --image-size "
                         f"{cfg.image_size} or pick the matching --preset")


def save_checkpoint(run, step, last_loss, last_val):
    """RUN/ckpt.pt (lib.checkpoint's schema) and RUN/meta.json, atomically (rank 0 only);
    with keep_every, also a copy RUN/ckpt_STEP.pt."""
    if not run.is_main:
        return
    cfg, tcfg = run.cfg, run.tcfg
    ckpt = dict(
        schema_version=SCHEMA_VERSION, step=step, config=plain(dataclasses.asdict(cfg)),
        train_config=plain(dataclasses.asdict(tcfg)), fusion=run.fusion, mask=list(run.mask),
        stats=plain(run.ds.normalizer.to_dict()),
        feature_layout=plain(run.ds.meta["feature_layout"]),
        task=run.ds.meta.get("task"), image_size=int(cfg.image_size),
        model=run.policy.state_dict(), ema=run.ema.model.state_dict(), ema_step=run.ema.step,
        optimizer=run.opt.state_dict(), scaler=run.scaler.state_dict() if run.scaler else None,
        loss=last_loss, val_loss=last_val, info=plain(run.info), dataset=run.dataset_fp)
    atomic_torch_save(ckpt, os.path.join(run.out, CKPT_NAME))
    if tcfg.keep_every and step % tcfg.keep_every == 0:
        atomic_torch_save(ckpt, os.path.join(run.out, f"ckpt_{step:06d}.pt"))
    meta = dict(schema_version=SCHEMA_VERSION, step=step, task=run.ds.meta.get("task"),
                image_size=int(cfg.image_size), loss=last_loss, val_loss=last_val,
                config=ckpt["config"], train_config=ckpt["train_config"],
                feature_layout=ckpt["feature_layout"], info=ckpt["info"], dataset=run.dataset_fp,
                dataset_meta={k: v for k, v in plain(run.ds.meta).items()
                              if k not in ("episodes", "episode_files")},
                written_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    atomic_write(os.path.join(run.out, META_NAME), json.dumps(meta, indent=1) + "\n")


def load_encoder(policy, path):
    """Copy image-pathway weights (the ResNet and the patch projection; written by
    lib/vision_probe.py --save-encoder) into a new policy. Everything else keeps its
    seeded initialisation, and training then goes on as usual: the policy's loss is
    unchanged, only where its encoder starts. The concatenation baseline has no patch
    projection (it pools the ResNet's map), so it takes the ResNet alone: with the mean
    read-out the encoder was pretrained through, the pooled map already holds what the
    probe read (a 1x1 projection commutes with the mean). Returns the names copied."""
    if not os.path.exists(path):
        raise TrainError(f"--init-encoder {path}: file not found")
    blob = torch.load(path, map_location="cpu", weights_only=False)
    own = policy.state_dict()
    usable = {k: v for k, v in blob["weights"].items() if k in own}
    bad = [k for k, v in usable.items() if own[k].shape != v.shape]
    if bad or not any(k.startswith("resnet.") for k in usable):
        bad = bad or sorted(set(blob["weights"]) - set(own))
        raise TrainError(f"--init-encoder {path}: weights do not fit this model "
                         f"({len(bad)} of {len(blob['weights'])} tensors, e.g. {bad[:1]}); "
                         f"it was written for {blob.get('config', {}).get('resnet_width')}-"
                         f"channel stage 1, this model has {policy.cfg.resnet_width}")
    policy.load_state_dict(usable, strict=False)
    return set(usable)


def init_image_pathway(policy, path, freeze):
    """--init-encoder path [--freeze-encoder]: load the image-pathway weights and, with
    freeze, take exactly those tensors out of training (no gradient; AdamW skips them)."""
    loaded = load_encoder(policy, path)
    if freeze:
        for name, q in policy.named_parameters():
            if name in loaded:
                q.requires_grad_(False)
    return loaded


def resume_or_start(run, resume):
    """Continue from RUN/ckpt.pt (weights, EMA, optimiser, scaler, step; the same dataset,
    fusion, mask and model config required) when resume is set; a fresh run refuses to
    overwrite one. Metrics lines of steps not covered by the checkpoint are dropped.
    Every check comes before anything in RUN is written."""
    ckpt_path = os.path.join(run.out, CKPT_NAME)
    if run.is_main:
        os.makedirs(run.out, exist_ok=True)
    if not os.path.exists(ckpt_path):
        if resume and run.is_main:
            print(f"note: --resume but {ckpt_path} does not exist yet; starting afresh",
                  file=sys.stderr)
        if run.is_main:
            truncate_metrics(run.metrics_path, 0)      # lines of a run killed before a ckpt
        return
    if not resume:
        raise TrainError(f"{ckpt_path} exists: pass --resume to continue that run, "
                         f"or choose another --out")
    ckpt, _ = read_checkpoint(ckpt_path)
    diff, unchecked = dataset_mismatch(ckpt, run.dataset_fp)
    if diff:
        key, a, b = diff
        show = repr if key == "task" else (lambda v: f"digest {v[:12]}")
        raise TrainError(f"--resume: {ckpt_path} was trained on another dataset than --data "
                         f"{run.data}: {pre.FINGERPRINT_FIELDS[key]} {show(a)} there, "
                         f"{show(b)} here; to train on this dataset, start a new run with "
                         f"another --out")
    if unchecked and run.is_main:
        print(f"note: --resume: {ckpt_path} and --data {run.data} agree on "
              f"{', '.join(pre.FINGERPRINT_FIELDS[k] for k in pre.FINGERPRINT_FIELDS if k not in unchecked)}; "
              f"the {', '.join(pre.FINGERPRINT_FIELDS[k] for k in unchecked)} cannot be compared "
              f"(not recorded by the older checkpoint or dataset)", file=sys.stderr)
    for key, want in (("fusion", run.fusion), ("mask", list(run.mask)),
                      ("config", plain(dataclasses.asdict(run.cfg)))):
        if plain(ckpt[key]) != plain(want):
            raise TrainError(f"--resume: {ckpt_path} was trained with another {key} "
                             f"({ckpt[key]!r}, asked {want!r})")
    run.policy.load_state_dict(ckpt["model"])
    run.ema.model.load_state_dict(ckpt["ema"])
    run.ema.step = int(ckpt["ema_step"])
    run.opt.load_state_dict(ckpt["optimizer"])
    if run.scaler is not None and ckpt.get("scaler"):
        run.scaler.load_state_dict(ckpt["scaler"])
    run.start_step = int(ckpt["step"])
    run.last_loss, run.last_val = ckpt.get("loss"), ckpt.get("val_loss")
    if run.is_main:
        truncate_metrics(run.metrics_path, run.start_step)


def dataset_mismatch(ckpt, fp):
    """Where the dataset a checkpoint was trained on differs from the one of fingerprint
    `fp` (02_preprocess.dataset_fingerprint) -> ((field, the checkpoint's value, fp's) or
    None, [fields that could not be compared]). A checkpoint written before it recorded
    the fingerprint is compared on what it always stored: the task, the feature layout and
    the normaliser statistics. A field is skipped (listed) where either side lacks it,
    e.g. the frames of a dataset built before 02_preprocess recorded their digest."""
    have = ckpt.get("dataset")
    if not isinstance(have, dict):
        have = {"task": ckpt.get("task"), "feature_layout": pre.json_digest(ckpt["feature_layout"]),
                "stats": pre.json_digest(ckpt["stats"])}
    unchecked = []
    for key in pre.FINGERPRINT_FIELDS:
        a, b = have.get(key), fp.get(key)
        if a is None or b is None:
            unchecked.append(key)
        elif a != b:
            return (key, a, b), unchecked
    return None, unchecked


class Interval:
    """Sums over the steps since the last metrics line."""

    def __init__(self):
        self.loss, self.n, self.seconds, self.samples = 0.0, 0, 0.0, 0

    def add(self, loss, samples, seconds):
        self.loss += loss
        self.n += 1
        self.samples += samples
        self.seconds += seconds


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def num_params(module):
    return int(sum(p.numel() for p in module.parameters()))


def truncate_metrics(path, step):
    """Keep the metrics lines of steps <= step (a resumed run redoes the rest)."""
    if not os.path.exists(path):
        return
    keep = []
    with open(path) as f:
        for line in f:
            try:
                if json.loads(line)["step"] <= step:
                    keep.append(line if line.endswith("\n") else line + "\n")
            except (ValueError, KeyError):
                pass        # a line cut by a kill
    atomic_write(path, "".join(keep))
