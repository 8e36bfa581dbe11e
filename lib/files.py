"""Writing files atomically: a temporary file in the same folder, then os.replace.

A run killed mid-write then leaves either the old file or the new one under the final
name, never half of one; what it can leave is a NAME.PID.tmp file, which every reader
ignores. The temporary name carries the process id, so two processes writing the same
path (e.g. the cached robot URDF) cannot interleave. This is the one home of the pattern
for text, JSON, npz, torch and figure files.
"""
import contextlib
import json
import os

import numpy as np


@contextlib.contextmanager
def atomic_open(path, mode="wb"):
    """`with atomic_open(path) as f:` writes to a temporary file that replaces `path`
    only when the block ends without an exception (the temporary file is removed
    otherwise)."""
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
