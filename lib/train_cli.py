"""The command line of 03_train: its flags, and the configs they make.

`build_parser(TRAIN_PRESETS)` is `03_train.py --help`; `configs_from_args(args,
TRAIN_PRESETS)` turns the parsed flags into (sota.Config, 03_train.TrainConfig): the
preset's, with each given flag's override checked (a bad value is one TrainError line).
"""
import argparse
import copy
import dataclasses
import json
import os

import sota
from lib import import_stage
from lib.run_files import TrainError, fields_from_data

pre = import_stage("02_preprocess")           # dataset_meta: the dataset's image size


# Flags that override one TrainConfig field of the preset: (field, type, least, help).
TRAIN_FLAGS = (
    ("epochs", int, 1, "override the preset's epochs"),
    ("samples_per_epoch", int, 1, "override samples per epoch"),
    ("batch_size", int, 1, "global batch size B (windows)"),
    ("run_len", int, 1, "consecutive windows per run (1 = i.i.d.)"),
    ("micro_batch", int, 0, "accumulate gradients over chunks of this many windows (0 = off)"),
    ("n_draws", int, 1, "noise draws per encoded window"),
    ("lr", float, 0, "peak learning rate"),
    ("warmup_steps", int, 0, "linear warm-up steps"),
    ("log_every", int, 1, "steps between metrics lines"),
    ("ckpt_every", int, 1, "steps between checkpoints"),
    ("keyframe_weight", float, 1, "draw windows whose expert action changes (xy motion, a "
     "change of z step) this many times more often than the rest (1 = uniform)"),
    ("start_weight", float, 1, "draw the windows whose history still holds the start (the "
     "first T_w steps of an episode) this many times more often (1 = off)"),
    ("feature_cache", int, 0, "with --freeze-encoder: encode every frame once, at this many "
     "augmentation shifts (the first unshifted), instead of at every step (0 = off)"),
    ("keep_every", int, 0, "also keep a copy ckpt_STEP.pt every this many steps (learning curves)"),
    ("seed", int, 0, "seed of weights, batches, noise"),
)


def build_parser(train_presets):
    p = argparse.ArgumentParser(
        description="Train the SO-TA diffusion policy (paper Sec. III-B, VII-A).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="dataset.npz written by 02_preprocess.py")
    p.add_argument("--out", help="run directory (ckpt.pt, meta.json, metrics.jsonl, loss.png)")
    p.add_argument("--fusion", default="sota", choices=sota.FUSIONS, help="fusion backbone")
    p.add_argument("--mask", default="none",
                   help="zero-mask inputs: none, or a comma list of force,pose,image")
    p.add_argument("--preset", default="quick", choices=sorted(train_presets),
                   help="model sizes (sota.PRESETS) and training settings (TRAIN_PRESETS)")
    p.add_argument("--steps", type=int, help="optimiser steps (overrides epochs x samples)")
    for field, typ, _, text in TRAIN_FLAGS:
        p.add_argument("--" + field.replace("_", "-"), type=typ, help=text)
    p.add_argument("--model-json",
                   help="JSON object (or a path to one) of sota.Config fields overriding "
                        "the preset's model, e.g. '{\"d_model\": 64}'; image_size, T_w and "
                        "T_h default to the dataset's")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="auto = cuda when available")
    p.add_argument("--threads", type=int,
                   help="torch CPU threads (default: cores / processes on this node)")
    p.add_argument("--in-ram", action="store_true",
                   help="copy the frames into RAM (default: memory-mapped, as fast here)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint")
    p.add_argument("--stop-after", type=int,
                   help="stop (with a checkpoint) after this many steps of this call")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--init-encoder", metavar="FILE",
                   help="start a new run's image encoder from these weights "
                        "(lib/vision_probe.py --supervised N --save-encoder FILE)")
    p.add_argument("--freeze-encoder", action="store_true",
                   help="with --init-encoder: keep those weights fixed while the rest trains")
    p.add_argument("--fp32", action="store_true",
                   help="no autocast: plain fp32 even where the CPU or GPU has fast bf16")
    return p


def _model_overrides(args):
    """--model-json as a dict of sota.Config fields; image_size, T_w and T_h from the
    dataset where the JSON does not set them (and the dataset can be read; train()
    reports it otherwise)."""
    over = {}
    if args.model_json:
        text = args.model_json
        if os.path.exists(text):
            try:
                with open(text) as f:
                    text = f.read()
            except OSError as e:
                raise TrainError(f"--model-json {args.model_json}: cannot read it ({e.strerror})")
        try:
            over = json.loads(text)
            assert isinstance(over, dict)
        except (ValueError, AssertionError):
            raise TrainError("--model-json: not a JSON object")
        fields = {f.name for f in dataclasses.fields(sota.Config)}
        bad = [k for k in over if k not in fields]
        if bad:
            raise TrainError(f"--model-json: sota.Config has no field {bad[0]!r}")
    # the fields the dataset fixes follow it where the JSON does not set them; a missing
    # or unreadable dataset is left to train(), which reports it in one line when loading
    try:
        meta = pre.dataset_meta(args.data)
    except pre.PreprocessError:
        meta = {}
    if isinstance(meta, dict):
        over = {**fields_from_data(meta), **over}
    return over


def configs_from_args(args, train_presets):
    """(sota.Config, TrainConfig): the preset's, with the flags' overrides."""
    try:        # sota.Config checks the fields' types and ranges (ValueError, one line)
        cfg = dataclasses.replace(copy.deepcopy(sota.PRESETS[args.preset]),
                                  **_model_overrides(args))
    except ValueError as e:
        raise TrainError(f"--model-json: {str(e).removeprefix('error: ')}")
    tcfg = copy.deepcopy(train_presets[args.preset])
    for field, _, least, _ in TRAIN_FLAGS:
        v = getattr(args, field)
        if v is None:
            continue
        name = "--" + field.replace("_", "-")
        if field == "lr" and not v > 0:
            raise TrainError(f"{name} must be > 0 (got {v})")
        if v < least:
            raise TrainError(f"{name} must be >= {least} (got {v})")
        setattr(tcfg, field, v)
    if args.fp32:
        tcfg.mixed_precision = False
    return cfg, tcfg
