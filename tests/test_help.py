"""Every entry point (the five stages and the command-line tools) answers --help: exit 0 and its own flags listed.

argparse %-formats each help string, so a literal percent sign in a flag's help (for
example "10% of the steps") crashes --help with a TypeError unless it is written "%%".
This caught exactly that in 01_collect's --search-noise-mm.
"""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# (script, a flag its --help must list)
ENTRY_POINTS = [
    ("01_collect.py", "--search-noise-mm"),
    ("02_preprocess.py", "--image-size"),
    ("03_train.py", "--fusion"),
    ("04_rollout.py", "--ckpt"),
    ("05_explain.py", "--ckpt"),
    ("tools/bench.py", "--help"),
    ("tools/decisions.py", "--ckpt"),
    ("tools/erase_visibility.py", "--seeds"),
    ("tools/experiments.py", "--help"),
    ("tools/lead_trace.py", "--help"),
    ("tools/ot_focus.py", "--ckpt"),
    ("tools/learning_curve.py", "--help"),
    ("tools/parallax.py", "--data"),
    ("tools/parity.py", "--help"),
    ("tools/perturb_sheet.py", "--help"),
    ("tools/task_report.py", "--help"),
    ("tools/vision_probe.py", "--data"),
]


@pytest.mark.slow
@pytest.mark.parametrize("script,flag", ENTRY_POINTS)
def test_help_exits_zero(script, flag):
    r = subprocess.run([sys.executable, os.path.join(ROOT, script), "--help"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, f"{script} --help failed:\n{r.stderr[-800:]}"
    assert "usage:" in r.stdout and flag in r.stdout
