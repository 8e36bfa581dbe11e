"""Tests of tools/vision_probe.py's arithmetic: R^2 against its definition (1 for a perfect
fit, 0 for predicting the mean), and the dual-form ridge regression against the primal
closed form (X^T X + lam n I) w = X^T y on standardised features. No encoder, < 1 s."""
import importlib

import numpy as np
import pytest

vp = importlib.import_module("tools.vision_probe")


def test_r2_by_definition():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(50, 2))
    assert vp.r2(y, y) == pytest.approx([1.0, 1.0])
    assert vp.r2(y, np.broadcast_to(y.mean(0), y.shape)) == pytest.approx([0.0, 0.0], abs=1e-12)
    half = y.mean(0) + 0.5 * (y - y.mean(0))                 # residual = half the deviation
    assert vp.r2(y, half) == pytest.approx([0.75, 0.75])


def test_dual_ridge_equals_the_primal_closed_form():
    rng = np.random.default_rng(1)
    n, d, lam = 30, 80, 0.3                                  # n < d: the probe's case
    X, Y = rng.normal(size=(n, d)) * 3 + 1, rng.normal(size=(n, 2))
    Xn = rng.normal(size=(7, d)) * 3 + 1
    mu, sd = X.mean(0), X.std(0) + 1e-6
    Xs = (X - mu) / sd
    W = np.linalg.solve(Xs.T @ Xs + lam * n * np.eye(d), Xs.T @ (Y - Y.mean(0)))
    expect = ((Xn - mu) / sd) @ W + Y.mean(0)
    assert vp.ridge_fit(X, Y, lam)(Xn) == pytest.approx(expect, rel=1e-9, abs=1e-9)
