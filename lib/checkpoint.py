"""The checkpoint: what 03_train writes in RUN/ and what evaluation reads back.

RUN/ckpt.pt is a plain dict (torch.load(weights_only=True) opens it): model and EMA
weights, optimiser state, step, the model config (sota.Config as a dict) and the
training config, fusion, mask, the normalisation statistics (02_preprocess.Normalizer),
the dataset's feature layout, the task, the image size and SCHEMA_VERSION, and `dataset`,
the fingerprint of the dataset it was trained on (02_preprocess.dataset_fingerprint;
`03_train --resume` refuses another dataset; checkpoints written before it existed lack
it). RUN/meta.json beside it is the human-readable summary (no weights). `load_policy`
rebuilds the policy from the stored config alone, so 04_rollout and 05_explain never
import the trainer; `weights_digest` identifies the weights an evaluation runs.
"""
import os
import warnings

import numpy as np
import torch

import sota
from lib import brief, import_stage
from lib import layout
from lib.files import format_problem, new_digest

SCHEMA_VERSION = 1            # of ckpt.pt / meta.json; load_policy refuses any other
CKPT_NAME = "ckpt.pt"
META_NAME = "meta.json"
REQUIRED_KEYS = ("schema_version", "config", "fusion", "mask", "stats", "feature_layout",
                 "task", "image_size", "step", "model")


class CheckpointError(Exception):
    """A checkpoint that is missing, unreadable, of another schema or layout."""


def plain(x):
    """numpy -> python lists/numbers, so checkpoints load with torch weights_only."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return x


# load_policy's last read: (file identity, checkpoint without its training state). An
# evaluation reads its checkpoint in run() and again in each worker, and the experiments
# command evaluates one checkpoint under up to eight conditions in one process; the
# weights-only unpickler takes about 0.2 s even for a tiny model. The key is the file's
# inode, size and mtime, so a checkpoint replaced since (a run still training into the
# path) is read again.
_LAST_READ = {}


def _file_key(path):
    st = os.stat(path)
    return os.path.abspath(path), st.st_ino, st.st_size, st.st_mtime_ns


def read_checkpoint(path, cached=False):
    """torch.load with one-line errors -> (checkpoint dict, path); the schema is checked.
    `path` may be the run folder. cached: reuse load_policy's last read of an unchanged
    file (a shallow copy, without the optimiser and scaler state, whose tensors a resumed
    optimiser would update in place)."""
    if os.path.isdir(path):
        path = os.path.join(path, CKPT_NAME)
    if not os.path.exists(path):
        raise CheckpointError(f"{path}: no such checkpoint")
    if cached:
        key = _file_key(path)
        if _LAST_READ.get("key") == key:
            return dict(_LAST_READ["ckpt"], config=dict(_LAST_READ["ckpt"]["config"])), path
        ckpt, path = read_checkpoint(path)
        for k in ("optimizer", "scaler"):       # training state: not needed to act
            ckpt.pop(k, None)
        _LAST_READ.update(key=key, ckpt=ckpt)
        return dict(ckpt, config=dict(ckpt["config"])), path
    # torch warns about what it reads in a damaged file (e.g. a "pickle protocol 70"):
    # those warnings are dropped when the load fails, so the error stays one line
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # not a zip, truncated, pickled foreign objects, ...
            problem = format_problem(path, "torch") or f"truncated or damaged: {brief(e)}"
            raise CheckpointError(f"{path}: not a readable checkpoint ({problem})") from None
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if not isinstance(ckpt, dict) or "schema_version" not in ckpt:
        raise CheckpointError(f"{path}: not an 03_train checkpoint (no schema_version)")
    if ckpt["schema_version"] != SCHEMA_VERSION:
        raise CheckpointError(f"{path}: checkpoint schema_version {ckpt['schema_version']}"
                              f" is not the supported {SCHEMA_VERSION}; retrain or use "
                              f"the code version that wrote it")
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks field {missing[0]!r}")
    # config fields renamed since the checkpoint was written are read under their new
    # name, so that loading and `03_train --resume` both accept an older checkpoint
    ckpt["config"] = {sota.CONFIG_RENAMED.get(k, k): v for k, v in ckpt["config"].items()}
    return ckpt, path


def layout_mismatch(a, b, ignore=("T_w", "T_h")):
    """First field (name, a's value, b's value) where two feature layouts differ, or None.
    T_w and T_h are a dataset's choice (checked against the model config instead)."""
    for k in sorted((set(a) | set(b)) - set(ignore)):
        if plain(a.get(k)) != plain(b.get(k)):
            return k, a.get(k), b.get(k)
    return None


def weights_digest(ckpt, use_ema=True):
    """blake2b of the weights `load_policy` takes from a checkpoint dict (the EMA weights
    when there are any and use_ema), tensor by tensor in name order: the same for the
    same weights whatever else the file holds. 04_rollout records it, so an evaluation
    folder never mixes the episodes of two checkpoints saved under one path."""
    weights = ckpt["ema"] if use_ema and ckpt.get("ema") is not None else ckpt["model"]
    h = new_digest()
    for name in sorted(weights):
        t = weights[name].detach().cpu().contiguous()
        h.update(f"{name} {t.dtype} {tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def load_policy(path, device="cpu", use_ema=True):
    """Rebuild the trained policy from RUN/ckpt.pt (or RUN).

    Returns (policy in eval mode on `device`, 02_preprocess.Normalizer, ckpt dict without
    the optimiser state). Raises CheckpointError with a one-line message for a missing or
    corrupt file, another schema version, or a feature layout that differs from
    02_preprocess.FEATURE_LAYOUT (the features this code computes; its home is lib/layout).
    """
    ckpt, path = read_checkpoint(path, cached=True)
    try:
        ours = layout.layout_for(ckpt["feature_layout"])
    except layout.LayoutError as e:
        raise CheckpointError(f"{path}: checkpoint feature_layout: {e}")
    diff = layout_mismatch(ckpt["feature_layout"], ours)
    if diff:
        raise CheckpointError(f"{path}: checkpoint feature_layout field {diff[0]!r} is "
                              f"{diff[1]!r} but 02_preprocess.FEATURE_LAYOUT has {diff[2]!r}")
    if list(layout.extra_of(ckpt["feature_layout"])) != list(ckpt["config"].get("extra", ())):
        raise CheckpointError(f"{path}: checkpoint feature_layout extra "
                              f"{list(layout.extra_of(ckpt['feature_layout']))} differs from "
                              f"its model config's {list(ckpt['config'].get('extra', ()))}")
    for key in ("T_w", "T_h", "d_force", "d_pose", "d_action"):
        if ckpt["feature_layout"].get(key) != ckpt["config"].get(key):
            raise CheckpointError(f"{path}: checkpoint feature_layout {key}="
                                  f"{ckpt['feature_layout'].get(key)} differs from its model "
                                  f"config {key}={ckpt['config'].get(key)}")
    try:
        cfg = sota.Config.from_dict(ckpt["config"])
        policy = sota.Policy(cfg, fusion=ckpt["fusion"], mask=tuple(ckpt["mask"]))
        key = "ema" if use_ema and ckpt.get("ema") is not None else "model"
        policy.load_state_dict(ckpt[key])
    except (TypeError, ValueError, KeyError, RuntimeError) as e:
        raise CheckpointError(f"{path}: checkpoint does not match sota.Policy ({brief(e, 160)})")
    # The normaliser is 02_preprocess's (and so loads the world): only a caller that acts
    # needs it, so the stage is imported here, not when this module is.
    normalizer = import_stage("02_preprocess").Normalizer.from_dict(ckpt["stats"])
    policy.to(device).eval()
    return policy, normalizer, ckpt       # read without the optimiser and scaler state
