"""The episode file: one .npz per demonstration, which 01_collect records and writes and
02_preprocess (and every replay: 05_explain, the tools, the diagnostics) reads.

    EPISODE_FORMAT, EPISODE_KEYS    the arrays of an episode (name -> dtype, shape per step)
    OPTIONAL_FORMAT, META_KEYS      the optional arrays; the meta fields every file has
    save_episode, load_episode      the one writer (atomic) and the one reader of the format
    EpisodeError                    a missing, unreadable or malformed file, by file and field
    episode_path, existing_episode_meta
                                    where episode i of a folder lives; its meta, or None

01_collect keeps these names (`01_collect.load_episode`); SCHEMA_VERSION is the format's
version, written into every episode's meta and checked on reading.
"""
import json
import os

import numpy as np

from lib.files import atomic_savez, format_problem

SCHEMA_VERSION = 1         # of the episode format: bump when its arrays or meta fields change

# The arrays of an episode file: name -> (dtype, shape after the T steps); rgb is
# (T, H, W, 3). Step k holds observation k and action k (the target for [t_k, t_k+1)).
EPISODE_FORMAT = {
    "rgb": (np.uint8, None), "wrench": (np.float32, (6,)), "gripper_force": (np.float32, ()),
    "tcp_pos": (np.float64, (3,)), "tcp_quat": (np.float64, (4,)),
    "gripper_pos": (np.float32, ()), "action_pos": (np.float64, (3,)),
    "action_quat": (np.float64, (4,)), "action_gripper": (np.float32, ()),
    "phase": (np.int8, ()), "t": (np.float64, ()),
}
EPISODE_KEYS = tuple(EPISODE_FORMAT)
# Written only by a collection with recovery noise (--recovery-noise-mm): the target
# actually executed at step k, when it differs from the expert's label action_pos[k].
OPTIONAL_FORMAT = {"exec_pos": (np.float64, (3,))}
META_KEYS = ("task", "seed", "success", "clearance_m", "image_size", "schema_version", "control_hz")


class EpisodeError(ValueError):
    """An episode file that is missing, unreadable or not in the episode format."""


def save_episode(path, arrays, meta):
    """Write one episode .npz atomically (tmp file + os.replace): a killed run never
    leaves a half-written episode under the final name."""
    missing = [k for k in EPISODE_KEYS if k not in arrays]
    if missing:
        raise EpisodeError(f"{path}: missing arrays {missing}")
    atomic_savez(path, meta=np.array(json.dumps(meta)),
                 **{k: np.asarray(arrays[k]) for k in EPISODE_KEYS + tuple(OPTIONAL_FORMAT)
                    if k in arrays})


def load_episode(path):
    """-> (arrays dict, meta dict); EpisodeError with the file and field on bad input."""
    if not os.path.isfile(path):
        raise EpisodeError(f"{path}: no such episode file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
            meta_raw = z["meta"] if "meta" in z.files else None
    except Exception as e:                       # zipfile/pickle/truncation errors
        # np.load calls any file that is not a zip or .npy "pickled data": say what it is
        problem = format_problem(path, "npz") or f"{type(e).__name__}: {e}"
        raise EpisodeError(f"{path}: unreadable episode file ({problem})") from None
    if meta_raw is None:
        raise EpisodeError(f"{path}: missing field 'meta'")
    try:
        meta = json.loads(str(meta_raw))
    except json.JSONDecodeError:
        raise EpisodeError(f"{path}: field 'meta' is not a JSON string") from None
    missing = [k for k in EPISODE_KEYS if k not in arrays] + [k for k in META_KEYS if k not in meta]
    if missing:
        raise EpisodeError(f"{path}: missing field {missing[0]!r}")
    if meta["schema_version"] != SCHEMA_VERSION:
        raise EpisodeError(f"{path}: schema_version {meta['schema_version']} != {SCHEMA_VERSION}")
    T = len(arrays["t"])
    bad = [k for k in EPISODE_KEYS + tuple(OPTIONAL_FORMAT) if k in arrays and len(arrays[k]) != T]
    if bad:
        raise EpisodeError(f"{path}: field {bad[0]!r} has {len(arrays[bad[0]])} steps, 't' has {T}")
    return arrays, meta


def episode_path(out, i):
    return os.path.join(out, f"episode_{i:05d}.npz")


def existing_episode_meta(path):
    """The metadata of a readable episode file at path, or None (missing or broken)."""
    try:
        return load_episode(path)[1]
    except EpisodeError:
        return None
