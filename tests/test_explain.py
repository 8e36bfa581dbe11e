"""Tests of 05_explain.py (Sec. V-D): heatmap placement and scaling, leave-one-out ratios
of a fusion whose token is provably ignored, parity with the training data path, the
written outputs and the figure's panels, the concatenation baseline and bad input.

Tiny policies (48 px -> 3x3 patch grid, T_w = 3) keep the whole file to a few seconds."""
import csv
import dataclasses
import importlib
import json
import os

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

from lib import checkpoint as ck
from lib.files import pyplot
from lib import report, video
from synthetic import save_synthetic_episode, synthetic_episode

sota = importlib.import_module("sota")
pre = importlib.import_module("02_preprocess")
ex = importlib.import_module("05_explain")

IMAGE_PX = 48          # stride-2 stem, no max-pool, 3 halvings -> 3x3 grid
T_EPISODE = 40


def tiny_config(T_w=3):
    return sota.Config(image_size=IMAGE_PX, resnet_width=8, d_model=32, d_att=16, n_heads=2,
                       unet_dims=(16, 32), d_step=16, N_infer=2, T_w=T_w, T_h=8,
                       channels_last=False)


def fit_normalizer(arrays):
    force = pre.force_features(arrays["wrench"], arrays["gripper_force"]).astype(np.float32)
    pose = pre.pose_features(arrays["tcp_pos"], arrays["tcp_quat"], arrays["gripper_pos"]).astype(np.float32)
    act = pre.action_features(arrays["action_pos"], arrays["action_quat"],
                              arrays["action_gripper"]).astype(np.float32)
    return pre.Normalizer().fit({"force": force[1:], "pose": pose[1:], "action": act[1:]})


def make_policy(fusion="sota", seed=0, mask=()):
    torch.manual_seed(seed)
    return sota.Policy(tiny_config(), fusion=fusion, mask=mask).eval()


def save_ckpt(path, policy, normalizer, task="peg"):
    """A checkpoint with the fields of lib.checkpoint's schema (03_train writes it inside
    its training loop); read back with lib.checkpoint.load_policy."""
    cfg = policy.cfg
    sd = policy.state_dict()
    ckpt = dict(schema_version=ck.SCHEMA_VERSION, step=0, config=dataclasses.asdict(cfg),
                fusion=policy.fusion, mask=list(policy.mask), stats=normalizer.to_dict(),
                feature_layout=dict(pre.FEATURE_LAYOUT, T_w=cfg.T_w, T_h=cfg.T_h),
                task=task, image_size=int(cfg.image_size), model=sd, ema=sd)
    missing = [k for k in ck.REQUIRED_KEYS if k not in ckpt]
    assert not missing, missing
    torch.save(ckpt, path)
    return path


@pytest.fixture(scope="module")
def episode():
    arrays, meta = synthetic_episode(seed=3, T=T_EPISODE, image_size=IMAGE_PX)
    return arrays, meta


@pytest.fixture(scope="module")
def normalizer(episode):
    return fit_normalizer(episode[0])


# ---------------------------------------------------------------------------------------
# eq. (heatmap): placement on the grid and scaling by the visual ratio
# ---------------------------------------------------------------------------------------
def test_heatmap_of_synthetic_zeta_sits_on_its_cell_scaled_by_ratio():
    h = w = 3
    zeta = np.zeros((2, h * w))
    zeta[0, 1 * w + 2] = 0.5          # patch 5 = row 1, column 2 (a transpose would give 2, 1)
    zeta[1, 0 * w + 1] = 0.2          # unnormalised mass (the tied merge sums to sum gamma^2)
    zeta[1, 2 * w + 0] = 0.6
    w_vis = np.array([0.3, 0.6])
    heat = ex.heatmap_grid(zeta, w_vis, (h, w))
    assert heat.shape == (2, 3, 3)
    ref0 = np.zeros((3, 3)); ref0[1, 2] = 0.3
    ref1 = np.zeros((3, 3)); ref1[0, 1] = 0.6 * 0.25; ref1[2, 0] = 0.6 * 0.75
    np.testing.assert_allclose(heat[0], ref0, atol=1e-12)
    np.testing.assert_allclose(heat[1], ref1, atol=1e-12)
    np.testing.assert_allclose(heat.sum((1, 2)), w_vis)
    # Upsampled to the 48 px image: cell (1, 2) is rows 16..31, columns 32..47.
    up = report.upsample_heatmap(heat[0], IMAGE_PX, "nearest")
    cell = np.zeros((IMAGE_PX, IMAGE_PX), bool)
    cell[16:32, 32:48] = True
    np.testing.assert_allclose(up[cell], 0.3, atol=1e-7)
    np.testing.assert_allclose(up[~cell], 0.0, atol=1e-7)
    # Overlay: inside the cell the colour map's top colour, outside its bottom colour.
    import matplotlib
    rgb = np.full((IMAGE_PX, IMAGE_PX, 3), 100, np.uint8)
    ov = report.overlay_heatmap(rgb, heat[0], vmax=0.3, alpha=0.5, cmap="jet")
    for where, value in ((cell, 1.0), (~cell, 0.0)):
        c = np.asarray(matplotlib.colormaps["jet"](value)[:3]) * 255
        want = np.rint(0.5 * 100 + 0.5 * c)
        np.testing.assert_allclose(ov[where], np.broadcast_to(want, (int(where.sum()), 3)), atol=1)


def test_policy_heatmap_matches_eq_heatmap_on_the_pipelines_grid(episode, normalizer):
    """sota.Policy.heatmap (used by explain_steps) = w_vision * zeta / sum zeta, laid out
    row-major on cfg.grid, the layout heatmap_grid and the overlays assume."""
    policy = make_policy("sota")
    frames, force, pose, obs_idx = ex.episode_inputs(episode[0], IMAGE_PX, policy.cfg.T_w)
    sig = ex.explain_steps(policy, normalizer, frames, force, pose, obs_idx, batch_size=16)
    ref = ex.heatmap_grid(sig["zeta"], sig["ratios"][:, 2], policy.cfg.grid)
    np.testing.assert_allclose(sig["heat"], ref, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(sig["heat"].sum((1, 2)), sig["ratios"][:, 2], rtol=1e-5)
    assert sig["heat"].shape == (T_EPISODE, 3, 3)
    assert np.ptp(sig["heat"].reshape(T_EPISODE, -1), axis=1).max() > 0  # not all uniform


def test_patch_token_p_sees_its_own_image_cell():
    """Patch p = i * w + j of encode_frames is the encoder's cell (i, j): the centroid of
    the gradient of token p w.r.t. the images moves down with i and right with j (a
    transposed layout would swap them). This is what makes the overlay's row-major
    placement right. (The receptive field covers the whole 48 px image, so the centroids
    move by only 1-4 px per cell; 4 images average the texture out.)"""
    policy = make_policy("sota", seed=1)
    h, w = policy.cfg.grid
    img = torch.rand(4, 3, IMAGE_PX, IMAGE_PX, generator=torch.Generator().manual_seed(0))
    yy, xx = torch.meshgrid(torch.arange(IMAGE_PX).float(), torch.arange(IMAGE_PX).float(),
                            indexing="ij")
    x = img.clone().requires_grad_(True)
    Z = policy.encode_frames(x)                               # (4, N_patch, d_model)
    centroid = np.zeros((h, w, 2))                            # (row, column) in px
    for i in range(h):
        for j in range(w):
            g, = torch.autograd.grad(Z[:, i * w + j].pow(2).sum(), x, retain_graph=True)
            g = g.abs().sum((0, 1))                           # (H, W) gradient mass
            centroid[i, j] = [float((g * yy).sum() / g.sum()), float((g * xx).sum() / g.sum())]
    assert (np.diff(centroid[:, :, 0], axis=0) > 0.5).all()   # rows: down with i
    assert (np.diff(centroid[:, :, 1], axis=1) > 0.5).all()   # columns: right with j


# ---------------------------------------------------------------------------------------
# eq. (modal_ratio)
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("fusion", ["sota", "ca"])
def test_ratio_of_a_provably_ignored_token_is_zero(episode, normalizer, fusion):
    """Zero the last layer of the force token encoder: Z_force = 0 at every frame, so
    zeroing it before the frame-wise Transformer changes nothing and its share must be 0,
    while pose and vision keep all of it."""
    policy = make_policy(fusion)
    with torch.no_grad():
        policy.force_enc[-1].weight.zero_()
        policy.force_enc[-1].bias.zero_()
    frames, force, pose, obs_idx = ex.episode_inputs(episode[0], IMAGE_PX, policy.cfg.T_w)
    r = ex.explain_steps(policy, normalizer, frames, force, pose, obs_idx, batch_size=16)["ratios"]
    assert r.shape == (T_EPISODE, 3)
    assert np.abs(r[:, 0]).max() < 1e-6
    assert r[:, 1].min() > 1e-3 and r[:, 2].min() > 1e-3
    np.testing.assert_allclose(r.sum(1), 1.0, atol=1e-6)
    # the untouched policy gives force a real share (so the test can fail)
    r0 = ex.explain_steps(make_policy(fusion), normalizer, frames, force, pose, obs_idx)["ratios"]
    assert r0[:, 0].min() > 1e-3


def test_replay_equals_the_training_windows(tmp_path):
    """explain's per-step windows are the dataset's: for every training pair of a
    02_preprocess dataset, the ratios of the pair's window (normalised as 03_train does)
    equal explain's row of the step the window ends at."""
    raw = tmp_path / "raw"
    raw.mkdir()
    for s in range(2):
        arrays, meta = synthetic_episode(seed=10 + s, T=30, image_size=IMAGE_PX)
        save_synthetic_episode(str(raw / f"episode_{s:05d}.npz"), arrays, meta)
    out = str(tmp_path / "dataset.npz")
    pre.build_dataset(str(raw), out, image_size=IMAGE_PX, val_frac=0.5, seed=0, T_w=3, T_h=8,
                      progress=False)
    ds = pre.load_dataset(out)
    for split in ("train", "val"):   # the split a replayed episode came from
        for path in ds.meta[f"{split}_episodes"]:
            assert ex.episode_split(path, {"info": {"data": out}}) == split
    assert ex.episode_split(str(raw / "episode_00000.npz"), {"info": {}}) == "unknown"
    policy = make_policy("sota", seed=2)
    ep = int(ds.episode[ds.obs_idx[0, -1]])
    arrays, _ = pre.read_episode(str(raw / ds.meta["episode_files"][ep]))
    expl = ex.explain_episode(policy, ds.normalizer, arrays, IMAGE_PX)
    pairs = [j for j in range(len(ds)) if int(ds.episode[ds.obs_idx[j, -1]]) == ep]
    assert len(pairs) == 30 - 8 - 1
    with torch.no_grad():
        for j in pairs:
            win = ds.window(j)
            img = torch.from_numpy(np.asarray(win["frames"])).permute(0, 3, 1, 2).float() / 255
            Z_img = policy.encode_frames(img)[None]
            f = lambda n, x: torch.from_numpy(np.asarray(ds.normalizer.normalize(n, np.asarray(x)), np.float32))[None]
            r = policy.modal_ratios(Z_img, f("force", win["force"]), f("pose", win["pose"]))[0, -1]
            k = int(ds.step[ds.obs_idx[j, -1]])
            np.testing.assert_allclose(expl.ratios[k], r.double().numpy(), atol=2e-5)


# ---------------------------------------------------------------------------------------
# Phases and figure layout
# ---------------------------------------------------------------------------------------
def test_representative_frames_pick_the_middle_of_the_longest_segment():
    phase = np.array([0, 0, 0, 1, 1, 0, 0, 0, 0, 0, 2, 2, 2, 3])
    assert ex.representative_frames(phase) == {0: 7, 1: 3, 2: 11}
    no_search = np.array([0, 0, 0, 2, 2, 3])
    assert ex.representative_frames(no_search) == {0: 1, 2: 3}
    assert ex.representative_frames(np.array([3, 3, 3])) == {3: 1}   # fallback: middle frame
    stats = ex.phase_stats(np.tile([0.2, 0.3, 0.5], (6, 1)), no_search)
    assert set(stats) == {"approach", "insertion", "done"}
    assert stats["approach"]["frames"] == 3 and stats["approach"]["vision"]["mean"] == pytest.approx(0.5)


def _fake_explanation(phase, heat=True):
    T = len(phase)
    rng = np.random.default_rng(0)
    r = rng.random((T, 3)); r /= r.sum(1, keepdims=True)
    zeta = rng.random((T, 9))
    return ex.Explanation(frames=rng.integers(0, 255, (T, IMAGE_PX, IMAGE_PX, 3), dtype=np.uint8),
                          t_s=np.arange(T) / 10.0, phase=np.asarray(phase), ratios=r,
                          zeta=zeta if heat else None,
                          heat=ex.heatmap_grid(zeta, r[:, 2], (3, 3)) if heat else None,
                          fusion="sota" if heat else "concat")


@pytest.mark.parametrize("phase,heat,panels", [
    ([0] * 5 + [1] * 5 + [2] * 5 + [3] * 2, True, 9),   # 3 phases x (RGB, overlay, bars)
    ([0] * 5 + [2] * 5 + [3] * 2, True, 6),             # no search phase: 2 columns
    ([0] * 5 + [1] * 5 + [2] * 5, False, 6),            # concat: no overlay row
])
def test_explain_figure_panel_count(phase, heat, panels):
    fig = report.make_explain_figure(_fake_explanation(phase, heat))
    assert len(report.panel_axes(fig)) == panels
    assert len(fig.axes) == panels + (1 if heat else 0)   # plus the heatmap colour bar
    pyplot().close(fig)


# ---------------------------------------------------------------------------------------
# The CLI end to end
# ---------------------------------------------------------------------------------------
def _read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_cli_writes_all_outputs(tmp_path, episode, normalizer, capsys):
    ckpt = save_ckpt(str(tmp_path / "ckpt.pt"), make_policy("sota"), normalizer)
    ep_path = str(tmp_path / "episode_00000.npz")
    save_synthetic_episode(ep_path, *episode)
    out = str(tmp_path / "explain")
    assert ex.main(["--ckpt", ckpt, "--episode", ep_path, "--out", out, "--no-progress"]) == 0
    assert "approach" in capsys.readouterr().out
    overlay = "overlay" + video.video_format()[1]
    for name in ("ratios.csv", "phases.json", "phases.md", "explain.png", "ratios_time.png",
                 overlay):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    assert not [n for n in os.listdir(out) if "tmp" in n]
    rows = _read_csv(os.path.join(out, "ratios.csv"))
    assert len(rows) == T_EPISODE
    r = np.array([[float(row[f"w_{m}"]) for m in ex.MODALITIES] for row in rows])
    np.testing.assert_allclose(r.sum(1), 1.0, atol=1e-5)
    assert [int(row["phase"]) for row in rows] == episode[0]["phase"].tolist()
    assert all(0 <= int(row["heat_peak_row"]) < 3 for row in rows)
    doc = json.load(open(os.path.join(out, "phases.json")))
    phase = episode[0]["phase"]
    for p, name in enumerate(("approach", "search", "insertion")):
        s = doc["phases"][name]
        assert s["frames"] == int((phase == p).sum())
        assert s["vision"]["mean"] == pytest.approx(r[phase == p, 2].mean(), abs=1e-5)
    assert set(doc["info"]["representative_frames"]) >= {"approach", "search", "insertion"}
    md = open(os.path.join(out, "phases.md")).read()
    assert "38.8" in md and "45.2" in md and "| search |" in md
    import cv2
    img = cv2.imread(os.path.join(out, "explain.png"))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 300
    cap = cv2.VideoCapture(os.path.join(out, overlay))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == T_EPISODE


def test_concat_checkpoint_gives_norm_shares_and_no_heatmap(tmp_path, episode, normalizer, capsys):
    policy = make_policy("concat")
    ckpt = save_ckpt(str(tmp_path / "ckpt.pt"), policy, normalizer)
    ep_path = str(tmp_path / "episode_00000.npz")
    save_synthetic_episode(ep_path, *episode)
    out = str(tmp_path / "explain")
    assert ex.main(["--ckpt", ckpt, "--episode", ep_path, "--out", out, "--no-progress",
                    "--no-video"]) == 0
    assert "no heatmap" in capsys.readouterr().err
    rows = _read_csv(os.path.join(out, "ratios.csv"))
    assert all(row["heat_max"] == "" for row in rows)
    r = np.array([[float(row[f"w_{m}"]) for m in ex.MODALITIES] for row in rows])
    # Independent reference at step k: ||force_mlp(o_force)||, ||o_pose||, ||pooled ResNet||.
    frames, force, pose, obs_idx = ex.episode_inputs(episode[0], IMAGE_PX, policy.cfg.T_w)
    k = 20
    with torch.no_grad():
        img = torch.from_numpy(frames[k:k + 1]).permute(0, 3, 1, 2).float() / 255
        x = (img - policy.pix_mean) / policy.pix_std
        z_vis = policy.resnet(x).mean((2, 3))[0]
        o_f = torch.from_numpy(np.asarray(normalizer.normalize("force", force[k]), np.float32))
        o_p = torch.from_numpy(np.asarray(normalizer.normalize("pose", pose[k]), np.float32))
        n = np.array([policy.force_mlp(o_f).norm().item(), o_p.norm().item(), z_vis.norm().item()])
    np.testing.assert_allclose(r[k], n / n.sum(), atol=1e-5)
    md = open(os.path.join(out, "phases.md")).read()
    assert "norm share" in md
    assert os.path.getsize(os.path.join(out, "explain.png")) > 0
    assert not [n for n in os.listdir(out) if n.startswith("overlay")]


def test_live_rollout_is_explained(tmp_path, normalizer):
    """--live: one short rollout in the 01_collect world (0.5 s timeout), then the same
    outputs; the observations it explains are the ones the rollout saw."""
    ckpt = save_ckpt(str(tmp_path / "ckpt.pt"), make_policy("sota"), normalizer)
    out = str(tmp_path / "live")
    assert ex.main(["--ckpt", ckpt, "--live", "--seed", "1000", "--timeout-s", "0.5",
                    "--out", out, "--no-progress", "--no-video"]) == 0
    rows = _read_csv(os.path.join(out, "ratios.csv"))
    obs = np.load(os.path.join(out, "live_observations.npz"))
    assert len(rows) == len(obs["rgb"]) >= 5
    assert json.load(open(os.path.join(out, "phases.json")))["info"]["rollout"]["reason"] in (
        "timeout", "force", "success")


def test_bad_input_is_one_clear_error(tmp_path, normalizer, capsys):
    ckpt = save_ckpt(str(tmp_path / "ckpt.pt"), make_policy("sota"), normalizer)
    out = str(tmp_path / "o")
    assert ex.main(["--ckpt", ckpt, "--episode", str(tmp_path / "nope.npz"), "--out", out]) == 2
    assert "nope.npz" in capsys.readouterr().err
    assert ex.main(["--ckpt", str(tmp_path / "missing.pt"), "--episode", "x", "--out", out]) == 2
    assert "missing.pt" in capsys.readouterr().err
    assert ex.main(["--ckpt", ckpt, "--out", out]) == 2          # neither --episode nor --live
    assert "--episode" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ex.main(["--ckpt", ckpt, "--episode", "x", "--out", out, "--typo"])


def test_zeta_contrast_is_bounded_by_the_supply_spread(episode, normalizer):
    """The documented limit of eq. (heatmap): Pi's columns sum to beta exactly, so
    zeta_p / beta_p is a gamma-weighted average and lies in [min gamma, max gamma]."""
    assert ex.zeta_contrast(np.full((1, 9), 0.5))[0] == 0.0
    assert ex.zeta_contrast(np.array([[1.0, 2.0, 3.0]]))[0] == pytest.approx(1.0)
    policy = make_policy("sota", seed=4)
    frames, force, pose, obs_idx = ex.episode_inputs(episode[0], IMAGE_PX, policy.cfg.T_w)
    with torch.no_grad():
        Z = policy.encode_frames(sota.frames_to_tensor(frames))
        i = torch.from_numpy(obs_idx)
        n = lambda k, x: torch.from_numpy(np.asarray(normalizer.normalize(k, x), np.float32))[i]
        _, aux = policy.fuse(Z[i], n("force", force), n("pose", pose))
    gamma, zeta = aux["gamma"].numpy(), aux["zeta"].numpy()
    ratio = zeta * policy.cfg.N_patch                     # zeta_p / beta_p
    assert (ratio >= gamma.min(-1, keepdims=True) - 1e-5).all()
    assert (ratio <= gamma.max(-1, keepdims=True) + 1e-5).all()


def test_phase_names_and_paper_shares_are_the_tasks():
    assert [ex.phase_name(p) for p in range(4)] == ["approach", "search", "insertion", "done"]
    assert [ex.phase_name(p, "erase") for p in range(4)] == ["approach", "erase", "retreat", "done"]
    assert ex.phase_name(7, "erase") == "phase7"
    assert ex.paper_pct() is ex.PAPER_PEG_PCT
    assert ex.paper_pct("erase")["retreat"] == {"force": None, "pose": 46.0, "vision": 17.0}
    stats = ex.phase_stats(np.full((4, 3), 1 / 3), np.array([0, 1, 1, 2]), task="erase")
    assert list(stats) == ["approach", "erase", "retreat"]


def test_out_under_a_file_fails_first_and_writes_nothing(tmp_path, episode, normalizer,
                                                        capsys, monkeypatch):
    """Issue 30, case 3: --out some_file/explain was a NotADirectoryError after the whole
    explanation had run; now one line naming --out, before the policy is even loaded."""
    ckpt = save_ckpt(str(tmp_path / "ckpt.pt"), make_policy("sota"), normalizer)
    ep = str(tmp_path / "episode_00000.npz")
    save_synthetic_episode(ep, *episode)
    blocker = tmp_path / "a_file"
    blocker.write_bytes(b"keep me")
    monkeypatch.setattr(ex, "explain_episode", lambda *a, **k: pytest.fail("explained"))
    out = str(blocker / "explain")
    assert ex.main(["--ckpt", ckpt, "--episode", ep, "--out", out, "--no-progress"]) == 2
    assert capsys.readouterr().err == f"error: --out {out}: {blocker} is a file, not a folder\n"
    assert blocker.read_bytes() == b"keep me"
    assert sorted(os.listdir(tmp_path)) == ["a_file", "ckpt.pt", "episode_00000.npz"]
