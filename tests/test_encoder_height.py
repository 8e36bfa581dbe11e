"""Tests of diagnostics/encoder_height.py's per-band table against figures worked out by
hand: an estimate that reads the offset in full in one band and at half in another."""
import numpy as np

import diagnostics.encoder_height as H


def test_band_table_slope_bias_and_rmse():
    x = np.array([-4.0, -2.0, 0.0, 2.0, 4.0])
    y = np.c_[np.r_[x, x], np.zeros(10)]
    h = np.r_[np.full(5, 5.0), np.full(5, 30.0)]
    # low band: the estimate is half the label plus 1 mm; high band: exact
    pred = np.c_[np.r_[0.5 * x + 1.0, x], np.zeros(10)]
    low, high = H.band_table(h, y, pred, bands=(0.0, 10.0, 40.0))
    assert low["n"] == 5 and np.isclose(low["slope"], 0.5) and np.isclose(low["bias"], 1.0)
    # errors -0.5 x + 1 at x = -4..4: 3, 2, 1, 0, -1 -> mean square (9+4+1+0+1)/5 = 3
    assert np.isclose(low["rmse"], np.sqrt(3.0))
    assert np.isclose(low["label_sd"], np.sqrt(8.0))
    assert np.isclose(high["slope"], 1.0) and np.isclose(high["rmse"], 0.0)


def test_band_table_skips_nearly_empty_bands():
    y = np.zeros((4, 2)); y[:, 0] = [1, 2, 3, 4]
    rows = H.band_table(np.array([1.0, 2.0, 3.0, 50.0]), y, y, bands=(0.0, 10.0, 40.0, 100.0))
    assert [r["n"] for r in rows] == [3]
