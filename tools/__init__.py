"""Beside the chapters, measuring them: benchmarks (bench.py), the refactor check
(parity.py) and the paper's Sec. VII-B experiments (experiments.py, stats.py,
perturb_sheet.py). README, "Files"."""
