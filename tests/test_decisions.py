"""Tests of diagnostics/decisions.py: which windows are decisions (by hand on a small layout),
the demonstration's displacement against the actions summed by hand, the scores of an
oracle and of holding still, and predict() through the normaliser with a stand-in
policy that returns the demonstration: it must give back the demonstration's own
displacement. A few seconds."""
import importlib
import types

import numpy as np
import pytest
import torch

from synthetic import synthetic_dataset

dec = importlib.import_module("diagnostics.decisions")
pre = importlib.import_module("02_preprocess")


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return pre.load_dataset(synthetic_dataset(tmp_path_factory.mktemp("decisions"), 3, T=40,
                                              image_size=16, val_frac=0.0))


def test_decision_windows_by_hand():
    # two episodes: steps 0..5 and 0..4; phases 0 0 1 1 2 2 | 0 1 1 1 1
    step = np.r_[np.arange(6), np.arange(5)]
    phase = np.r_[0, 0, 1, 1, 2, 2, 0, 1, 1, 1, 1]
    # one window per step k >= 1 of each episode; newest observed step = k
    newest = np.r_[1, 2, 3, 4, 5, 7, 8, 9, 10]
    d = types.SimpleNamespace(step=step, phase=phase, obs_idx=newest[:, None].repeat(2, 1))
    got = dec.decision_windows(d, np.arange(len(newest)))
    assert sorted(got) == ["start", "switch 0>1", "switch 1>2"]
    np.testing.assert_array_equal(got["start"], [0, 5])          # steps 1 and 7 (= 1 of ep 2)
    np.testing.assert_array_equal(got["switch 0>1"], [1, 5])     # step 2; step 7 (ep 2's 1)
    np.testing.assert_array_equal(got["switch 1>2"], [3])        # step 4
    # --context: windows in each phase past its first step, and around each switch
    ctx = dec.context_windows(d, np.arange(len(newest)))
    assert sorted(ctx) == ["0>1, k -3..-1", "0>1, k 1..2", "0>1, k 3..5", "1>2, k -3..-1",
                           "1>2, k 1..2", "in phase 1", "in phase 2"]   # no approach steps 2+
    np.testing.assert_array_equal(ctx["in phase 1"], [2, 6, 7, 8])
    np.testing.assert_array_equal(ctx["in phase 2"], [4])
    np.testing.assert_array_equal(ctx["0>1, k -3..-1"], [0])      # one step before contact
    np.testing.assert_array_equal(ctx["0>1, k 1..2"], [2, 3, 6, 7])
    np.testing.assert_array_equal(ctx["0>1, k 3..5"], [4, 8])
    np.testing.assert_array_equal(ctx["1>2, k -3..-1"], [0, 1, 2])  # episode 2 never reaches 2
    np.testing.assert_array_equal(ctx["1>2, k 1..2"], [4])
    # later approach steps: one episode, phase 0 for steps 0..5, contact at step 6
    d = types.SimpleNamespace(step=np.arange(7), phase=np.r_[0, 0, 0, 0, 0, 0, 1],
                              obs_idx=np.arange(1, 7)[:, None].repeat(2, 1))
    ctx = dec.context_windows(d, np.arange(6))
    np.testing.assert_array_equal(ctx["phase 0, steps 2-4"], [1, 2, 3])
    np.testing.assert_array_equal(ctx["phase 0, steps 5-9"], [4])
    np.testing.assert_array_equal(ctx["0>1, k -6..-4"], [0, 1])
    assert "phase 0, steps 10-19" not in ctx


def test_displacements_and_scores_by_hand(ds):
    pairs = np.asarray(ds.train_pairs)[:5]
    demo, copy = dec.displacements(ds, pairs, n_action=4)
    for j, p in enumerate(pairs):
        np.testing.assert_allclose(demo[j], sum(ds.action[ds.act_idx[p, k], :3] for k in range(4)))
        np.testing.assert_allclose(copy[j], 4 * ds.pose[ds.obs_idx[p, -1], :3])
    demo = np.array([[0.003, 0.004, -0.001], [0.0, 0.0002, 0.0], [-0.006, 0.0, 0.002]])
    oracle = dec.score(demo, demo)
    assert oracle["err_xy_mm"] == 0 and oracle["err_z_mm"] == 0
    assert oracle["cos_xy"] == pytest.approx(1.0) and oracle["n_moving"] == 2   # 0.2 mm < 0.5
    hold = dec.score(np.zeros_like(demo), demo)
    assert hold["err_xy_mm"] == pytest.approx(5.0)               # median of 5, 0.2, 6 mm
    assert hold["err_z_mm"] == pytest.approx(1.0) and hold["cos_xy"] == 0.0
    flip = dec.score(-demo, demo)
    assert flip["cos_xy"] == pytest.approx(-1.0)


def test_predict_gives_back_the_demonstration_through_the_normaliser(ds):
    """A stand-in policy whose sampler returns the normalised demonstration chunks of the
    windows it is asked about (in order): predict must recover displacements' demo."""
    pairs = np.asarray(ds.train_pairs)[::7][:10]
    norm = ds.normalizer
    chunks = norm.normalize("action", np.asarray(ds.action, np.float64)[ds.act_idx[pairs]])
    calls = []

    class Stand:
        def encode_frames(self, img):
            return torch.zeros(img.shape[0], 2, 4)

        def fuse(self, Z_img, f, p):
            return torch.zeros(Z_img.shape[0], 1, 4), {}

        def sample(self, Z_fused, generator=None):
            a = len(calls) * 4
            calls.append(Z_fused.shape[0])
            return torch.as_tensor(chunks[a:a + Z_fused.shape[0]], dtype=torch.float64)

    got = dec.predict(Stand(), norm, ds, pairs, n_action=8, batch=4)
    demo, _ = dec.displacements(ds, pairs, 8)
    np.testing.assert_allclose(got, demo, atol=1e-9)
    assert calls == [4, 4, 2]


def test_plot_first_moves_writes_a_png(tmp_path):
    rng = np.random.default_rng(0)
    demo = rng.normal(scale=0.004, size=(6, 3))
    path = str(tmp_path / "moves.png")
    dec.plot_first_moves([("a", demo, demo), ("b", demo, -demo)], path)
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
