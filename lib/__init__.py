"""Helpers that several chapters share, each with one home (README, "Files").

    lib.files       atomic writes of text, JSON, npz, torch and figure files
    lib.rotations   quaternions (x, y, z, w), rotation matrices and the 6D rotation,
                    element by element (bit-identical for one row or a whole episode)
    lib.checkpoint  the checkpoint schema and `load_policy`: what 03_train writes and
                    04_rollout / 05_explain read, without importing the trainer
    import_stage    (here) import a chapter whose file name starts with a digit

The chapters keep the method; this package keeps the plumbing they would otherwise copy.
"""
import importlib


def import_stage(name):
    """The chapter module `name` ("01_collect", ..., "sota"). A file name that starts
    with a digit cannot be imported with an import statement; importlib caches the
    module, so every caller shares one copy. Importing a chapter only defines things."""
    return importlib.import_module(name)
