"""Every entry point (the five stages, the model and the command-line tools) answers
--help: exit 0 and its own flags listed. One parametrised test holds every --help check.

argparse %-formats each help string, so a literal percent sign in a flag's help (for
example "10% of the steps") crashes --help with a TypeError unless it is written "%%".
This caught exactly that in 01_collect's --search-noise-mm.

Each script runs as `python SCRIPT --help` would run it: in a process of its own, as
__main__, with its own folder first on sys.path and the working directory the
repository's. The processes are forked from one parent that has imported the third-party
libraries once (torch alone takes about 2 s to import on a 2-core CPU), so 19 checks
cost one import instead of 19; none of our own modules is imported before the fork.
"""
import functools
import glob
import json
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
    "diagnostics/encoder_height.py": ("--encoder",),
    "diagnostics/erase_last_mark.py": ("--ckpt",),
    "diagnostics/erase_visibility.py": ("--seeds",),
    "diagnostics/estimate_trace.py": ("--ckpt",),
    "diagnostics/lead_trace.py": ("--help",),
    "diagnostics/learning_curve.py": ("--help",),
    "diagnostics/ot_focus.py": ("--ckpt",),
    "diagnostics/parallax.py": ("--data",),
    "diagnostics/perturb_ends.py": ("--eval",),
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


# Runs in a fresh interpreter: import the heavy third-party libraries, then fork one
# child per script; each child redirects its stdout and stderr to files and runs the
# script as __main__. Prints {script: [exit code, stdout, stderr]} as JSON.
_FORK_RUNNER = r"""
import json, os, runpy, sys, tempfile
import numpy, torch, matplotlib, pybullet, cv2, tqdm   # paid once, inherited by the forks
root, scripts = sys.argv[1], json.loads(sys.argv[2])
out = {}
for script in scripts:
    tmp = tempfile.mkdtemp()
    paths = [os.path.join(tmp, "stdout"), os.path.join(tmp, "stderr")]
    pid = os.fork()
    if pid == 0:                                   # the child: `python SCRIPT --help`
        for fd, path in zip((1, 2), paths):
            os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
        path = os.path.join(root, script)
        sys.argv, sys.path[0] = [path, "--help"], os.path.dirname(path)
        os.chdir(root)
        code = 0
        try:
            runpy.run_path(path, run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:
            import traceback
            traceback.print_exc()
            code = 1
        sys.stdout.flush(); sys.stderr.flush()
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    out[script] = [os.waitstatus_to_exitcode(status)] + [open(p).read() for p in paths]
print(json.dumps(out))
"""


@functools.lru_cache(maxsize=1)
def help_outputs():
    """{script: (exit code, stdout, stderr)} of every entry point's --help, run once."""
    r = subprocess.run([sys.executable, "-c", _FORK_RUNNER, ROOT, json.dumps(sorted(ENTRY_POINTS))],
                       capture_output=True, text=True, cwd="/", timeout=300)
    assert r.returncode == 0, f"the --help runner failed:\n{r.stderr[-2000:]}"
    return json.loads(r.stdout)


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(ENTRY_POINTS))
def test_help_exits_zero(script):
    code, stdout, stderr = help_outputs()[script]
    assert code == 0, f"{script} --help failed:\n{stderr[-800:]}"
    assert "usage:" in stdout
    for flag in ENTRY_POINTS[script]:
        assert flag in stdout, (script, flag)
