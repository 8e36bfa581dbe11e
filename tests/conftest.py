"""Put the repository root on sys.path so tests can import the stages
(`importlib.import_module("01_collect")`) and `sota`."""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

# Under pytest-xdist (-n 2) each worker is a process of its own: one torch thread each,
# and one for the stages the tests start, so that two workers share two cores without
# waiting on each other's OpenMP threads (a test that needs 2 threads sets them itself).
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch
    torch.set_num_threads(1)
