"""The files of 02_preprocess: the episodes it reads, the dataset it writes, and their checks.

    PreprocessError                     bad input, naming the file, array, step or flag
    read_episode, check_episode, episode_files
                                        a raw episode (01_collect's format) read and
                                        checked; the episode_*.npz files of --raw
    STEP_ARRAYS, PAIR_ARRAYS, SCHEMA    what dataset.npz holds, per step and per pair
    frames_path_for, write_npy_header   DATASET.frames.npy, streamed: header first, the
                                        frame count fixed at the end
    frames_sample_digest, frames_mismatch, dataset_fingerprint, json_digest
                                        the fingerprints: of the frames file (the pairing
                                        of npz and frames) and of a whole dataset (03_train
                                        stores it in its checkpoints, --resume checks it)
    build_params, dataset_up_to_date    what a build depends on; rerunning skips the work
    Dataset, dataset_meta, load_dataset the dataset opened (frames memory-mapped, checked
                                        against the npz's fingerprint of them)
    source_episode                      one of its raw episode files, found from any folder
    dataset_size_bytes, size_report     the size on disk, predicted from the tables

02_preprocess keeps these names (`02_preprocess.load_dataset`); the features, windows
and the normaliser they store are the chapter's (`load_dataset` builds its Normalizer,
imported when a dataset is opened).
"""
import glob
import json
import os
import sys

import numpy as np

from lib import import_stage
from lib.episode_files import EPISODE_FORMAT, EPISODE_KEYS, EpisodeError, load_episode
from lib.files import format_problem, json_default, new_digest
from lib.layout import ACTION_NAMES, FORCE_NAMES, POSE_NAMES, T_H, T_W

SCHEMA = "sota-dataset"
SCHEMA_VERSION = 1         # bump when the dataset layout or the features change
# Fingerprints (lib.files.new_digest): of the frames file (meta "frames_fingerprint")
# and of a whole dataset (`dataset_fingerprint`, stored in 03_train's checkpoints). The
# loader's cheap check of the frames reads blocks of FRAME_SAMPLE_BYTES: FRAME_SAMPLES
# evenly spaced from the .npy header to the end, and one at each episode's middle frame,
# about 1 MB of a 580 MB file (200 episodes at 80 px). A frames file of another build
# (other episodes, another order, another size, one episode collected anew) differs in
# them; the full digest, checked by the up-to-date check, covers every byte.
FRAME_SAMPLES = 64
FRAME_SAMPLE_BYTES = 4096
HASH_CHUNK_BYTES = 1 << 22  # 4 MB reads when rehashing the whole frames file


# Per-step and per-pair arrays stored in dataset.npz: name -> (width, dtype). Used both to
# write the dataset and to predict its size on disk (`dataset_size_bytes`).
STEP_ARRAYS = {
    "force": (len(FORCE_NAMES), np.float32), "pose": (len(POSE_NAMES), np.float32),
    "action": (len(ACTION_NAMES), np.float32),
    "phase": (1, np.int8), "episode": (1, np.int32), "step": (1, np.int32),
    "t": (1, np.float64),
    # raw streams, for 05_explain and checks (world-frame poses, TCP-frame wrench)
    "tcp_pos": (3, np.float64), "tcp_quat": (4, np.float64),
    "action_pos": (3, np.float64), "action_quat": (4, np.float64),
    "action_gripper": (1, np.float64), "wrench": (6, np.float32),
}
PAIR_ARRAYS = {"obs_idx": (T_W, np.int32), "act_idx": (T_H, np.int32),
               "pair_episode": (1, np.int32), "pair_step": (1, np.int32)}


class PreprocessError(Exception):
    """Bad input: the message names the file, array, step or flag."""


def _chapter():
    """02_preprocess, imported on first use: it imports this module at its top."""
    return import_stage("02_preprocess")


# ---------------------------------------------------------------------------------------
# Episodes: reading and checking
# ---------------------------------------------------------------------------------------
def read_episode(path):
    """Read one episode file with lib.episode_files.load_episode (01_collect's, the one
    reader of the format) and check its contents -> (arrays, meta); PreprocessError naming the file, array or
    step on any problem."""
    try:
        arrays, meta = load_episode(path)
    except EpisodeError as e:
        msg = str(e)
        raise PreprocessError(msg if os.path.basename(path) in msg else f"{path}: {msg}")
    check_episode(arrays, meta, path)
    return arrays, meta


def check_episode(arrays, meta, path="episode"):
    """Shapes, dtypes, lengths, finiteness. NaN names the episode, array and step."""
    name = os.path.basename(str(path))
    for k in EPISODE_KEYS:
        if k not in arrays:
            raise PreprocessError(f"{name}: missing array '{k}'")
    if not isinstance(meta, dict) or "task" not in meta:
        raise PreprocessError(f"{name}: meta lacks 'task'")
    rgb = arrays["rgb"]
    if rgb.ndim != 4 or rgb.shape[3] != 3 or rgb.dtype != np.uint8:
        raise PreprocessError(f"{name}: 'rgb' must be (T, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    T = rgb.shape[0]
    if T < 1:
        raise PreprocessError(f"{name}: empty episode (0 steps)")
    for k, (_, tail) in EPISODE_FORMAT.items():
        if tail is None:
            continue
        a = np.asarray(arrays[k])
        if a.shape != (T,) + tail:
            raise PreprocessError(f"{name}: '{k}' has shape {a.shape}, expected {(T,) + tail} "
                                  f"(T = {T} from 'rgb')")
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            raise PreprocessError(f"{name}: '{k}' is not numeric ({a.dtype})")
        if np.issubdtype(a.dtype, np.floating):
            bad = ~np.isfinite(a.reshape(T, -1)).all(axis=1)
            if bad.any():
                raise PreprocessError(f"{name}: NaN or inf in '{k}' at step {int(np.argmax(bad))}")
    for k in ("tcp_quat", "action_quat"):
        n = np.linalg.norm(arrays[k], axis=-1)
        if (n < 0.5).any() or (n > 1.5).any():
            raise PreprocessError(f"{name}: '{k}' is not a unit quaternion at step "
                                  f"{int(np.argmax((n < 0.5) | (n > 1.5)))} (norm {n.max():.3g})")


def episode_files(raw_dir):
    """Sorted episode_*.npz files of a folder (the dataset and summary files are not)."""
    if not os.path.isdir(raw_dir):
        raise PreprocessError(f"--raw {raw_dir}: no such folder")
    files = sorted(glob.glob(os.path.join(raw_dir, "episode_*.npz")))
    if not files:
        raise PreprocessError(f"--raw {raw_dir}: no episode_*.npz files in the folder")
    return files


# ---------------------------------------------------------------------------------------
# The dataset's files: names, sizes, what a build depends on
# ---------------------------------------------------------------------------------------
def frames_path_for(out_path):
    base = out_path[:-4] if out_path.endswith(".npz") else out_path
    return base + ".frames.npy"


def dataset_size_bytes(n_steps, n_pairs, image_size, T_w=T_W, T_h=T_H):
    """Predicted size on disk of the dataset (frames file + npz payload), from the layout
    tables STEP_ARRAYS / PAIR_ARRAYS. Returns dict(frames, features, total) in bytes.
    Excludes the npz/zip headers and the meta JSON (a few kB)."""
    frames = n_steps * image_size * image_size * 3 + 128  # + .npy header
    feats = sum(n_steps * w * np.dtype(d).itemsize for w, d in STEP_ARRAYS.values())
    widths = {"obs_idx": T_w, "act_idx": T_h}
    feats += sum(n_pairs * widths.get(k, w) * np.dtype(d).itemsize for k, (w, d) in PAIR_ARRAYS.items())
    feats += n_pairs * 4  # train_pairs + val_pairs (int32), together one entry per pair
    return {"frames": frames, "features": feats, "total": frames + feats}


def fmt_bytes(b):
    """A byte count as text: 580.00 MB."""
    for unit, f in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= f:
            return f"{b / f:.2f} {unit}"
    return f"{b} B"


def size_report(n_episodes=200, steps_per_episode=150, sizes=(80, 96, 224)):
    """Lines of text: the dataset size on disk for n_episodes episodes of a given length."""
    n_steps = n_episodes * steps_per_episode
    n_pairs = n_episodes * max(0, steps_per_episode - T_H - 1)
    lines = [f"{n_episodes} episodes x {steps_per_episode} steps = {n_steps} steps, {n_pairs} pairs"]
    for S in sizes:
        b = dataset_size_bytes(n_steps, n_pairs, S)
        copied = n_pairs * T_W * S * S * 3
        lines.append(f"  {S:4d} px: frames {fmt_bytes(b['frames'])} + features "
                     f"{fmt_bytes(b['features'])} = {fmt_bytes(b['total'])} "
                     f"(copying T_w frames per pair would be {fmt_bytes(copied)})")
    return lines


def write_npy_header(f, shape, dtype):
    """Write a .npy v1.0 header. numpy pads it so that the first axis can grow without
    changing its length, which lets us stream frames and fix the count at the end."""
    np.lib.format.write_array_header_1_0(
        f, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False,
            "shape": tuple(int(s) for s in shape)})


def build_params(files, image_size, val_frac, seed, T_w, T_h, keep_failed, pad_after=0,
                 extra=()):
    """What a dataset depends on, to tell whether a rebuild is needed."""
    params = {"episode_files": [os.path.basename(f) for f in files],
              "image_size": None if image_size is None else int(image_size),
              "val_frac": float(val_frac), "seed": int(seed), "T_w": int(T_w), "T_h": int(T_h),
              "keep_failed": bool(keep_failed), "schema_version": SCHEMA_VERSION}
    if pad_after:              # only when set: datasets built before the option stay valid
        params["pad_after"] = int(pad_after)
    if extra:
        params["extra"] = list(extra)
    return params


def dataset_up_to_date(out_path, raw_dir, image_size=None, val_frac=0.1, seed=0, T_w=T_W,
                       T_h=T_H, keep_failed=False, pad_after=0, extra=()):
    """True if out_path loads, was built from the same episode files (none newer than it)
    with the same settings, and its frames file holds, byte for byte, the frames it was
    built with (the full digest of its frames fingerprint; rehashing reads the whole file,
    about a second for 580 MB): rerunning the stage then skips the work. A dataset built
    before the fingerprint existed is not up to date, so a rerun rebuilds it with one."""
    try:
        files = episode_files(raw_dir)
        if not dataset_meta(out_path).get("frames_fingerprint"):
            return False
        ds = load_dataset(out_path)
    except PreprocessError:
        return False
    want = build_params(files, image_size, val_frac, seed, T_w, T_h, keep_failed, pad_after,
                        extra)
    if ds.meta.get("build_params") != want:
        return False
    t_out = os.path.getmtime(out_path)
    if not all(os.path.getmtime(f) <= t_out for f in files):
        return False
    return frames_mismatch(frames_file_of(out_path, ds.meta), ds.meta["frames_fingerprint"],
                           ds.episode, ds.meta["image_size"] ** 2 * 3, full=True) is None


# ---------------------------------------------------------------------------------------
# Loading and fingerprints
# ---------------------------------------------------------------------------------------
class Dataset:
    """A loaded dataset: per-step arrays (index with obs_idx / act_idx), frames memory-mapped.
    frames (N,S,S,3) uint8 | force (N,9) | pose (N,10) | action (N,10) float32 raw |
    phase (N,) | episode (N,) | step (N,) | obs_idx (P,T_w) | act_idx (P,T_h) |
    pair_episode (P,) | train_pairs, val_pairs (pair indices) | normalizer | meta |
    path (the file load_dataset opened)."""

    def __init__(self, arrays, frames, normalizer, meta, path=None):
        for k, v in arrays.items():
            setattr(self, k, v)
        self.frames = frames
        self.normalizer = normalizer
        self.meta = meta
        self.path = path

    def __len__(self):
        return len(self.obs_idx)

    def window(self, pair):
        """Raw window of one pair: dict(frames (T_w,S,S,3), force (T_w,9), pose (T_w,10),
        action (T_h,10))."""
        o, a = self.obs_idx[pair], self.act_idx[pair]
        return {"frames": self.frames[o], "force": self.force[o], "pose": self.pose[o],
                "action": self.action[a]}


def _load_problem(path, e, kind="npz"):
    """Why np.load failed on `path`, in a few words: np.load calls any file that is not a
    zip or .npy "pickled (object) data", so a file of another kind is named as such."""
    return format_problem(path, kind) or f"{type(e).__name__}: {e}"


def dataset_meta(path):
    """The `meta` dict of a dataset file, without loading its arrays (PreprocessError if
    the file is missing or not a dataset)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"][()]))
    except Exception as e:
        raise PreprocessError(f"{path}: cannot read the dataset meta ({_load_problem(path, e)})")


def frames_file_of(path, meta):
    """The frames file of the dataset `path` (meta "frames_file", beside it)."""
    return os.path.join(os.path.dirname(os.path.abspath(path)), meta["frames_file"])


def frames_sample_digest(path, header_bytes, frame_bytes, rows):
    """blake2b of the file size and of blocks of FRAME_SAMPLE_BYTES: FRAME_SAMPLES evenly
    spaced from the first (the .npy header) to the last, and one at the start of each
    frame row in `rows` (the episodes' middle frames): the cheap check of a frames file."""
    h = new_digest()
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        h.update(str(size).encode())
        last = max(size - FRAME_SAMPLE_BYTES, 0)
        even = np.linspace(0, last, FRAME_SAMPLES).round().astype(np.int64)
        at_rows = np.minimum(header_bytes + np.asarray(rows, np.int64) * frame_bytes, last)
        for off in sorted(set(even.tolist()) | set(at_rows.tolist())):
            f.seek(off)
            h.update(f.read(FRAME_SAMPLE_BYTES))
    return h.hexdigest()


def _episode_middles(episode):
    """Row of each episode's middle frame, from the per-step episode ids (as _read_all
    records them: rows n_e + L_e // 2)."""
    _, first, count = np.unique(np.asarray(episode), return_index=True, return_counts=True)
    return first + count // 2


def frames_mismatch(fr, fp, episode, frame_bytes, full=False):
    """How the frames file `fr` differs from the fingerprint `fp` (meta
    "frames_fingerprint") of a dataset with per-step episode ids `episode` and frames of
    `frame_bytes`, or None if it matches: its size, then its sampled blocks, and with
    full=True the digest of every frame byte (reads the whole file)."""
    size = os.path.getsize(fr)
    if size != fp["bytes"]:
        return f"{size} bytes, the dataset recorded {fp['bytes']}"
    if frames_sample_digest(fr, fp["header_bytes"], frame_bytes,
                            _episode_middles(episode)) != fp["sampled_blake2b"]:
        return "its sampled blocks differ from the recorded fingerprint"
    if full:
        h = new_digest()
        with open(fr, "rb") as f:
            f.seek(fp["header_bytes"])
            for chunk in iter(lambda: f.read(HASH_CHUNK_BYTES), b""):
                h.update(chunk)
        if h.hexdigest() != fp["blake2b"]:
            return "its frame bytes differ from the recorded digest"
    return None


def json_digest(obj):
    """blake2b of `obj` as canonical JSON (sorted keys, numpy values as lists): the
    fingerprint of a feature layout or of normaliser statistics, equal for equal values
    whether they come from a dataset or from a checkpoint."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default)
    return new_digest(text.encode()).hexdigest()


# The fields of `dataset_fingerprint`, with what each one identifies (for messages).
FINGERPRINT_FIELDS = {"task": "task", "feature_layout": "feature layout",
                      "stats": "normaliser statistics",
                      "arrays": "features, windows and train/val split",
                      "frames": "frames (dataset.frames.npy content)"}


def dataset_fingerprint(ds):
    """What identifies a loaded dataset for a training run: the task, and digests of the
    feature layout, the normaliser statistics, the per-step and per-pair arrays (features,
    windows, split) and the frames (the full digest of its frames fingerprint; None for a
    dataset built before that was recorded). 03_train stores it in the checkpoint, and
    --resume refuses a dataset whose fingerprint differs in any field (FINGERPRINT_FIELDS).
    Hashing the arrays takes about 20 ms for 30,000 steps; the frames are not reread."""
    h = new_digest()
    for k in ("train_pairs", "val_pairs", *STEP_ARRAYS, *PAIR_ARRAYS):
        a = np.ascontiguousarray(getattr(ds, k))
        h.update(f"{k} {a.dtype.str} {a.shape};".encode())
        h.update(a.tobytes())
    return {"task": ds.meta.get("task"),
            "feature_layout": json_digest(ds.meta.get("feature_layout")),
            "stats": json_digest(ds.normalizer.to_dict()),
            "arrays": h.hexdigest(),
            "frames": (ds.meta.get("frames_fingerprint") or {}).get("blake2b")}


_NOTED = set()      # datasets without a frames fingerprint already noted in this process


def load_dataset(path, mmap=True):
    """Open a dataset written by build_dataset. Frames are memory-mapped (mmap=True).
    The frames file must match the npz's record of it (size and sampled blocks of its
    frames fingerprint): a PreprocessError otherwise, e.g. after a rebuild killed between
    writing the two files. A dataset built before the fingerprint was recorded still loads,
    with a note on stderr (once per file) that its frames are unchecked; rerunning
    02_preprocess rebuilds it with one (`dataset_up_to_date`)."""
    if not os.path.isfile(path):
        raise PreprocessError(f"{path}: no such dataset file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:
        raise PreprocessError(f"{path}: cannot read dataset ({_load_problem(path, e)})")
    for k in ("meta", "stats", "train_pairs", "val_pairs", *STEP_ARRAYS, *PAIR_ARRAYS):
        if k not in arrays:
            raise PreprocessError(f"{path}: missing array '{k}'")
    meta = json.loads(str(arrays.pop("meta")[()]))
    if meta.get("schema") != SCHEMA or meta.get("schema_version") != SCHEMA_VERSION:
        raise PreprocessError(f"{path}: schema {meta.get('schema')} v{meta.get('schema_version')}, "
                              f"this code reads {SCHEMA} v{SCHEMA_VERSION}; rebuild the dataset")
    normalizer = _chapter().Normalizer.from_dict(json.loads(str(arrays.pop("stats")[()])))
    fr = frames_file_of(path, meta)
    if not os.path.isfile(fr):
        raise PreprocessError(f"{path}: frames file {fr} is missing")
    try:
        frames = np.load(fr, mmap_mode="r" if mmap else None, allow_pickle=False)
    except Exception as e:
        raise PreprocessError(f"{fr}: cannot read frames ({_load_problem(fr, e, 'npy')})")
    N = len(arrays["force"])
    S = meta["image_size"]
    if frames.shape != (N, S, S, 3):
        raise PreprocessError(f"{fr}: frames {frames.shape}, expected {(N, S, S, 3)}")
    fp = meta.get("frames_fingerprint")
    if fp:
        problem = frames_mismatch(fr, fp, arrays["episode"], S * S * 3)
        if problem:
            raise PreprocessError(f"{fr}: not the frames {os.path.basename(path)} was built "
                                  f"with ({problem}; e.g. a rebuild killed between the two "
                                  f"files); rebuild the dataset with 02_preprocess.py --force")
    elif os.path.abspath(path) not in _NOTED:
        _NOTED.add(os.path.abspath(path))
        print(f"note: {path} records no frames fingerprint (built before 02_preprocess "
              f"recorded one), so {os.path.basename(fr)} is not checked against it; rerun "
              f"02_preprocess.py to rebuild it", file=sys.stderr)
    return Dataset(arrays, frames, normalizer, meta, path)


def source_episode(meta, data_path, name):
    """The raw episode file `name` (a file name or a path as the dataset's meta records it)
    of the dataset at data_path. 02_preprocess records the --raw folder as it was given,
    relative to the folder it ran in; from any other folder the file is looked up beside
    the dataset (reproduce.sh writes data/TASK/dataset.npz among its episodes). -> a path:
    the recorded one where neither place holds the file, so that the reader's
    EpisodeError names what the meta says."""
    recorded = os.path.join(meta["source"], os.path.basename(name))
    if os.path.isfile(recorded):
        return recorded
    beside = os.path.join(os.path.dirname(os.path.abspath(data_path)), os.path.basename(name))
    return beside if os.path.isfile(beside) else recorded
