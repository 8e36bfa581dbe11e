"""Beside the chapters: benchmarks, figures and tables, videos, test fixtures and the experiments (README, "Files")."""
