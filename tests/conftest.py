"""Put the repository root on sys.path so tests can import the stages
(`importlib.import_module("01_collect")`) and `sota`."""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
