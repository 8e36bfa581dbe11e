"""Writing files atomically: a temporary file in the same folder, then os.replace.

A run killed mid-write then leaves either the old file or the new one under the final
name, never half of one; what it can leave is a NAME.PID.tmp file, which every reader
ignores and the next write of NAME removes (`remove_stale_tmp`). The temporary name
carries the process id, so two processes writing the same path (e.g. the cached robot
URDF) cannot interleave. This is the one home of the pattern for text, JSON, npz, torch
and figure files; of `out_dir_problem`, the check every stage makes of its --out before
it computes anything; of `format_problem`, what a file that np.load or torch.load cannot
read is instead; and of `new_digest`, the hash of every fingerprint.
"""
import contextlib
import glob
import hashlib
import json
import os
import re

import numpy as np

DIGEST_BYTES = 16      # of every fingerprint (blake2b): 128 bits, no accidental collision


def new_digest(data=b""):
    """A blake2b hash of DIGEST_BYTES: the one hash of the datasets', frames' and
    weights' fingerprints (02_preprocess, lib.checkpoint)."""
    return hashlib.blake2b(data, digest_size=DIGEST_BYTES)


# The first bytes of the formats the stages read: an .npz and a torch.save checkpoint are
# zip archives; an .npy file starts with numpy's magic string.
MAGIC = {"npz": (b"PK", "an .npz file", "a zip archive"),
         "torch": (b"PK", "a torch.save file", "a zip archive"),
         "npy": (b"\x93NUMPY", "an .npy file", "an .npy file")}


def format_problem(path, kind):
    """None if the file `path` starts like a file of `kind` ("npz", "npy", "torch"),
    else what it is not, in a few words (None too where it cannot be read: the caller's
    own error says why). np.load takes any file it does not recognise for pickled data,
    so without this check random bytes read as "pickled (object) data"."""
    magic, name, container = MAGIC[kind]
    try:
        with open(path, "rb") as f:
            head = f.read(len(magic))
    except OSError:
        return None
    if head == magic:
        return None
    if not head:
        return f"an empty file, not {name}"
    return f"not {name}: its first bytes are not those of {container}"


def _pid_alive(pid):
    """Is process `pid` running on this machine (in this pid namespace)?"""
    try:
        os.kill(pid, 0)                 # signal 0: only the existence check
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):    # EPERM: it exists, owned by another user;
        return True                     # a pid out of range: not ours to judge
    return True


def remove_stale_tmp(path):
    """Remove the PATH.PID.tmp files that a writer of `path` killed mid-write left, those
    whose process no longer runs; returns their names. The process id stays in the
    temporary name (a fixed name would let two live writers of one path, e.g. two
    01_collect workers caching the URDF, write into the same file), so a killed writer's
    file is recognised by its dead pid instead. A live writer's file is never touched.
    Caveat: a folder shared by two machines (or pid namespaces) cannot see the other's
    processes; removing a file such a writer still writes makes its os.replace fail with
    an error, and the final name still never holds half a file."""
    pattern = re.compile(re.escape(os.path.basename(path)) + r"\.(\d+)\.tmp")
    removed = []
    for tmp in glob.glob(glob.escape(path) + ".*.tmp"):
        m = pattern.fullmatch(os.path.basename(tmp))
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            try:
                os.remove(tmp)
                removed.append(tmp)
            except OSError:             # removed by another writer meanwhile
                pass
    return removed


def out_dir_problem(path):
    """Why the folder `path` cannot be created or written, or None if it can. Walks up to
    the nearest part of the path that exists: a file there (e.g. --out some_file/out) or
    a folder without write permission is the problem. Creates nothing, so a stage can
    check its --out before it computes or writes anything."""
    p = os.path.abspath(path)
    while not os.path.lexists(p):
        p = os.path.dirname(p)
    if not os.path.isdir(p):
        return f"{p} is a file, not a folder" if os.path.isfile(p) else f"{p} is not a folder"
    if not os.access(p, os.W_OK | os.X_OK):
        return f"folder {p} is not writable"
    return None


@contextlib.contextmanager
def atomic_open(path, mode="wb"):
    """`with atomic_open(path) as f:` writes to a temporary file that replaces `path`
    only when the block ends without an exception (the temporary file is removed
    otherwise). Temporary files of earlier, killed writers of `path` are removed first."""
    remove_stale_tmp(path)
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        with open(tmp, mode) as f:
            yield f
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write(path, data):
    """Write `data` (str as UTF-8, or bytes) to `path` atomically."""
    with atomic_open(path, "w" if isinstance(data, str) else "wb") as f:
        f.write(data)


def json_default(o):
    """json.dumps(default=...) for numpy scalars and arrays."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def atomic_write_json(path, obj, indent=2, sort_keys=False):
    """`obj` as indented JSON text with a final newline (numpy values allowed)."""
    atomic_write(path, json.dumps(obj, indent=indent, sort_keys=sort_keys,
                                  default=json_default) + "\n")


def atomic_savez(path, compressed=True, **arrays):
    """np.savez(_compressed) to `path` (keys in the order given)."""
    with atomic_open(path) as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)


def atomic_torch_save(obj, path):
    import torch
    with atomic_open(path) as f:
        torch.save(obj, f)


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path, dpi=120, close=True, **kw):
    """fig.savefig as PNG to `path`, atomically; closes the figure unless close=False."""
    with atomic_open(path) as f:
        fig.savefig(f, format="png", dpi=dpi, **kw)
    if close:
        pyplot().close(fig)
