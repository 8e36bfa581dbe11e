"""Every entry point (the five stages, the model and the command-line tools) answers
--help: exit 0 and its own flags listed. One parametrised test holds every --help check.

argparse %-formats each help string, so a literal percent sign in a flag's help (for
example "10% of the steps") crashes --help with a TypeError unless it is written "%%".
This caught exactly that in 01_collect's --search-noise-mm.
"""
import glob
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# script -> the flags its --help must list
ENTRY_POINTS = {
    "01_collect.py": ("--search-noise-mm",),
    "02_preprocess.py": ("--image-size", "--val-frac"),
    "03_train.py": ("--fusion",),
    "04_rollout.py": ("--ckpt",),
    "05_explain.py": ("--ckpt",),
    "sota.py": ("--help",),
    "lib/task_report.py": ("--help",),
    "lib/vision_probe.py": ("--data",),
    "tools/bench.py": ("--help",),
    "tools/experiments.py": ("--help",),
    "tools/parity.py": ("--help",),
    "tools/perturb_sheet.py": ("--help",),
    "tools/stats.py": ("--help",),
    "diagnostics/decisions.py": ("--ckpt",),
    "diagnostics/erase_visibility.py": ("--seeds",),
    "diagnostics/lead_trace.py": ("--help",),
    "diagnostics/learning_curve.py": ("--help",),
    "diagnostics/ot_focus.py": ("--ckpt",),
    "diagnostics/parallax.py": ("--data",),
}


def test_every_entry_point_is_listed():
    """Each file with a __main__ block is in ENTRY_POINTS, so a new command gets checked."""
    found = set()
    for pattern in ("*.py", "lib/*.py", "tools/*.py", "diagnostics/*.py", "tasks/*.py",
                    "tests/*.py"):
        for path in glob.glob(os.path.join(ROOT, pattern)):
            with open(path) as f:
                if re.search(r'^if __name__ == "__main__":', f.read(), re.M):
                    found.add(os.path.relpath(path, ROOT))
    assert found == set(ENTRY_POINTS)


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(ENTRY_POINTS))
def test_help_exits_zero(script):
    r = subprocess.run([sys.executable, os.path.join(ROOT, script), "--help"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, f"{script} --help failed:\n{r.stderr[-800:]}"
    assert "usage:" in r.stdout
    for flag in ENTRY_POINTS[script]:
        assert flag in r.stdout, (script, flag)
