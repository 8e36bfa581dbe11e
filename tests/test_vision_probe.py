"""Tests of lib/vision_probe.py's arithmetic: R^2 against its definition (1 for a perfect
fit, 0 for predicting the mean), and the dual-form ridge regression against the primal
closed form (X^T X + lam n I) w = X^T y on standardised features, and the encoder hand-over
to 03_train (--save-encoder / --init-encoder: the image pathway copied, nothing else). A
few seconds."""
import importlib

import numpy as np
import pytest

vp = importlib.import_module("lib.vision_probe")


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


def _tiny(seed, fusion="sota", **kw):
    import dataclasses
    import torch
    sota = importlib.import_module("sota")
    from test_e2e import TINY_MODEL
    cfg = dataclasses.replace(sota.PRESETS["quick"], image_size=32, **{**TINY_MODEL, **kw})
    torch.manual_seed(seed)
    return sota.Policy(cfg, fusion=fusion)


def test_saved_encoder_loads_into_a_new_policy_and_nothing_else(tmp_path):
    import torch
    T = importlib.import_module("03_train")
    src, dst = _tiny(1), _tiny(2)
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    path = str(tmp_path / "new_dir" / "enc.pt")      # a folder not made yet: made
    vp.save_encoder(src, path)
    n = T.load_encoder(dst, path)
    enc_keys = [k for k in before if k.startswith(vp.ENCODER_PREFIXES)]
    assert n == set(enc_keys) and len(enc_keys) > 0
    s, d = src.state_dict(), dst.state_dict()
    for k in before:
        if k.startswith(vp.ENCODER_PREFIXES):
            assert torch.equal(d[k], s[k]), k                    # copied
        else:
            assert torch.equal(d[k], before[k]), k               # untouched
    with pytest.raises(T.TrainError, match="--init-encoder"):
        T.load_encoder(_tiny(3, resnet_width=8), path)           # another width: refused
    with pytest.raises(T.TrainError, match="not found"):
        T.load_encoder(dst, str(tmp_path / "missing.pt"))


def test_the_concat_baseline_takes_the_resnet_of_a_saved_encoder(tmp_path):
    """concat pools the ResNet's map and has no patch projection: it loads the ResNet
    tensors, leaves the rest seeded, and --freeze-encoder freezes exactly those."""
    import torch
    T = importlib.import_module("03_train")
    src, cat = _tiny(1), _tiny(2, fusion="concat")
    before = {k: v.clone() for k, v in cat.state_dict().items()}
    path = str(tmp_path / "enc.pt")
    vp.save_encoder(src, path)
    loaded = T.init_image_pathway(cat, path, freeze=True)
    resnet = {k for k in before if k.startswith("resnet.")}
    assert loaded == resnet & set(src.state_dict())
    assert not any(k.startswith("patch_proj.") for k in loaded)
    s, d = src.state_dict(), cat.state_dict()
    for k in before:
        assert torch.equal(d[k], s[k] if k in loaded else before[k]), k
    frozen = {n for n, q in cat.named_parameters() if not q.requires_grad}
    assert frozen and frozen <= loaded
    assert all(q.requires_grad for n, q in cat.named_parameters() if not n.startswith("resnet."))


def test_readout_mean_and_flat():
    import torch
    Z = torch.arange(24.0).reshape(2, 3, 4)                   # (n, N_patch, d)
    assert vp.readout(Z, "flat").shape == (2, 12)
    torch.testing.assert_close(vp.readout(Z, "mean"), Z.sum(1) / 3)


def test_demo_labels_are_the_recorded_end_and_first_contact():
    """demo-end: the TCP's xy at each episode's last step; demo-contact: at its first step
    with phase >= 1 (the last step where it never touches), by hand from the arrays."""
    class DS:
        episode = np.array([0, 0, 0, 0, 1, 1, 1])
        phase = np.array([0, 0, 1, 2, 0, 0, 0])
        tcp_pos = np.arange(21, dtype=float).reshape(7, 3)
    end = vp.demo_end_positions(DS, [0, 1])
    touch = vp.demo_contact_positions(DS, [0, 1])
    np.testing.assert_array_equal(end[0], [9.0, 10.0])
    np.testing.assert_array_equal(end[1], [18.0, 19.0])
    np.testing.assert_array_equal(touch[0], [6.0, 7.0])      # step 2, the first in contact
    np.testing.assert_array_equal(touch[1], [18.0, 19.0])    # never touched: its last step
    assert set(vp.LABELS) == {"demo-end", "demo-contact", "demo-extent", "demo-end-extent"}


def test_demo_extent_is_the_future_range_of_the_recorded_xy():
    """demo-extent: from each step on, the largest and smallest future x and y minus the xy
    now, (x_max, y_max, x_min, y_min), against a brute-force loop over the future steps;
    probe_frames takes such per-step labels as they are (in mm), for the steps of the
    asked phases only."""
    rng = np.random.default_rng(3)

    class DS:
        episode = np.array([0] * 6 + [1] * 4)
        phase = np.array([0, 0, 1, 1, 1, 2, 0, 1, 1, 2])
        tcp_pos = rng.normal(size=(10, 3)) * 0.01
    lab = vp.demo_extent_labels(DS, [0, 1])
    for e in (0, 1):
        xy = DS.tcp_pos[DS.episode == e, :2]
        for k in range(len(xy)):
            fut = xy[k:]
            expect = [fut[:, 0].max() - xy[k, 0], fut[:, 1].max() - xy[k, 1],
                      fut[:, 0].min() - xy[k, 0], fut[:, 1].min() - xy[k, 1]]
            np.testing.assert_allclose(lab[e][k], expect, rtol=0, atol=1e-15)
    assert (lab[0][-1] == 0).all()                          # the last step has no future
    idx, y = vp.probe_frames(DS, [0, 1], lab, phases=(1,))
    assert list(idx) == [2, 4, 7]                            # contact steps, every 2nd per episode
    np.testing.assert_allclose(y, 1000 * np.array([lab[0][2], lab[0][4], lab[1][1]]))
    r, rmse = vp._by_axis(y, y + np.array([0.0, 0.0, 1.0, 3.0]))
    assert r[0] < 1 and rmse == pytest.approx((0.5, 1.5))   # x: columns 0, 2; y: 1, 3
    both = vp.demo_end_extent_labels(DS, [0, 1])             # demo-end offset, then the extents
    for e in (0, 1):
        xy = DS.tcp_pos[DS.episode == e, :2]
        np.testing.assert_allclose(both[e][:, :2], xy[-1] - xy, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(both[e][:, 2:], lab[e])


def test_height_head_is_linear_in_z_and_h_z_and_plain_without_height():
    """HeightHead (--height-head): offset = W0 z + h W1 z + b. Targets of the off-axis
    camera's form, y = (1 + 0.5 h) u (the image offset u scaled by the depth), are fitted
    exactly by least squares on [z, h z] and not on z alone (R^2 1/(1 + 0.25 var h) for
    independent h); the head with the least-squares weights predicts what the closed form
    does. Without the height it is torch.nn.Linear(d, 2) drawn from the same seed, so the
    encoders pretrained before it are unchanged."""
    import torch
    rng = np.random.default_rng(3)
    n, d = 400, 3
    Z, h = rng.normal(size=(n, d)), rng.normal(size=n)
    Y = np.stack([(1 + 0.5 * h) * Z[:, 0], (1 - 0.2 * h) * Z[:, 1]], 1)
    aug = np.c_[Z, h[:, None] * Z, np.ones(n)]
    coef = np.linalg.lstsq(aug, Y, rcond=None)[0]                       # (2 d + 1, 2)
    assert vp.r2(Y, aug @ coef) == pytest.approx([1.0, 1.0], abs=1e-12)
    plain = np.c_[Z, np.ones(n)]
    r_plain = vp.r2(Y, plain @ np.linalg.lstsq(plain, Y, rcond=None)[0])
    assert r_plain[0] == pytest.approx(1 / 1.25, abs=0.05) and r_plain[1] < 0.99
    head = vp.HeightHead(d).double()
    with torch.no_grad():
        head.w0.weight.copy_(torch.tensor(coef[:d].T))
        head.w0.bias.copy_(torch.tensor(coef[-1]))
        head.w1.weight.copy_(torch.tensor(coef[d:2 * d].T))
        out = head(torch.tensor(Z), torch.tensor(h)).numpy()
    np.testing.assert_allclose(out, aug @ coef, rtol=1e-12, atol=1e-12)
    torch.manual_seed(0)
    ref = torch.nn.Linear(d, 2)
    torch.manual_seed(0)
    bare = vp.HeightHead(d, with_height=False)
    assert bare.w1 is None and list(bare.parameters())[0].shape == (2, d)
    assert torch.equal(bare.w0.weight, ref.weight) and torch.equal(bare.w0.bias, ref.bias)
    z = torch.tensor(Z, dtype=torch.float32)
    assert torch.equal(bare(z, torch.tensor(h, dtype=torch.float32)), ref(z))


def test_z_att_probe_reads_the_training_window_of_each_frame(tmp_path):
    """encode_z_att (--token z_att) rebuilds the window ending at a step from the episode
    layout (02_preprocess.window_steps). The reference is the dataset's own windows
    (obs_idx, from episode_windows): for every pair, z_att of its last observed step
    equals the fusion's z_sota on Dataset.window(pair), fused directly."""
    import torch
    from synthetic import synthetic_dataset
    pre = importlib.import_module("02_preprocess")
    sota = importlib.import_module("sota")
    ds = pre.load_dataset(synthetic_dataset(tmp_path, 2, T=30, image_size=32, seed=0))
    policy = _tiny(4).eval()
    pairs = np.arange(0, len(ds), 5)
    last = np.asarray(ds.obs_idx)[pairs, -1]
    got = vp.encode_z_att(policy, ds.normalizer, ds, last, batch=3)
    f32 = lambda x: torch.tensor(np.asarray(x), dtype=torch.float32)
    with torch.no_grad():
        for row, j in zip(got, pairs):
            w = ds.window(j)
            Z = policy.encode_frames(sota.frames_to_tensor(w["frames"]))[None]
            _, aux = policy.fuse(Z, f32(ds.normalizer.normalize("force", w["force"]))[None],
                                 f32(ds.normalizer.normalize("pose", w["pose"]))[None])
            np.testing.assert_allclose(row, aux["z_att"][0, -1].numpy(), rtol=1e-5, atol=1e-6)
    assert got.shape == (len(pairs), policy.cfg.d_att)
    with pytest.raises(SystemExit, match="concatenation has no attention"):
        vp.encode_z_att(_tiny(4, fusion="concat"), ds.normalizer, ds, last[:1])
