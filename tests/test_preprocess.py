"""Tests of 02_preprocess: rotations, features, windows, normaliser, images, the dataset
file, live/dataset parity, bad input and the CLI. About 10 s on a 2-core CPU."""
import hashlib
import importlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from lib import dataset_files
from lib import rotations as rot
from synthetic import save_synthetic_episode, synthetic_episode

pp = importlib.import_module("02_preprocess")
C = importlib.import_module("01_collect")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
S_IMG = 16  # small frames keep the tests fast


# ---------------------------------------------------------------- independent references
def rodrigues(axis, angle):
    """Rotation matrix from axis-angle (textbook formula, independent of the code)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def random_rotations(rng, n):
    """Haar-random rotations from the QR of Gaussian matrices (sign-fixed)."""
    out = []
    for _ in range(n):
        Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
        Q = Q @ np.diag(np.sign(np.diag(R)))
        if np.linalg.det(Q) < 0:
            Q[:, 0] = -Q[:, 0]
        out.append(Q)
    return np.array(out)


def write_episodes(folder, specs, image_size=S_IMG):
    """specs: list of (seed, T). Writes episode_NNNNN.npz files; returns their paths."""
    paths = []
    for i, (seed, T) in enumerate(specs):
        a, m = synthetic_episode(seed, T, image_size)
        p = os.path.join(folder, f"episode_{i:05d}.npz")
        save_synthetic_episode(p, a, m)
        paths.append(p)
    return paths


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("raw")
    specs = [(s, L) for s, L in zip(range(6), (40, 55, 31, 60, 18, 47))]
    write_episodes(str(d), specs)
    out = str(d / "dataset.npz")
    summary = pp.build_dataset(str(d), out, image_size=12, val_frac=0.34, seed=3, progress=False)
    return {"dir": str(d), "out": out, "summary": summary, "specs": specs,
            "ds": pp.load_dataset(out)}


# ---------------------------------------------------------------- rotations
def test_quat_to_matrix_matches_rodrigues():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.normal(size=3)
        angle = rng.uniform(-np.pi, np.pi)
        k = axis / np.linalg.norm(axis)
        q = np.r_[k * np.sin(angle / 2), np.cos(angle / 2)]  # (x, y, z, w)
        np.testing.assert_allclose(rot.quat_to_matrix(q), rodrigues(axis, angle), atol=1e-12)


def test_matrix_quat_round_trip_including_half_turns():
    rng = np.random.default_rng(1)
    Rs = np.concatenate([random_rotations(rng, 200),
                         np.array([rodrigues(a, np.pi) for a in np.eye(3)]),
                         np.array([rodrigues(rng.normal(size=3), np.pi - 1e-9)])])
    q = rot.matrix_to_quat(Rs)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(rot.quat_to_matrix(q), Rs, atol=1e-9)


def test_rot6d_round_trip_random_rotations():
    R = random_rotations(np.random.default_rng(2), 500)
    d6 = rot.rot6d_from_matrix(R)
    assert d6.shape == (500, 6)
    np.testing.assert_allclose(d6[:, :3], R[:, :, 0], atol=0)  # first two columns
    np.testing.assert_allclose(d6[:, 3:], R[:, :, 1], atol=0)
    np.testing.assert_allclose(rot.matrix_from_rot6d(d6), R, atol=1e-6)


def test_noisy_rot6d_maps_to_a_valid_rotation():
    rng = np.random.default_rng(3)
    d6 = rot.rot6d_from_matrix(random_rotations(rng, 300)) + rng.normal(0, 0.3, (300, 6))
    d6 = np.concatenate([d6, rng.normal(0, 1, (100, 6)), np.zeros((1, 6)),
                         np.array([[1, 0, 0, 2, 0, 0.0]])])  # degenerate: zero, parallel
    R = rot.matrix_from_rot6d(d6)
    assert np.all(np.isfinite(R))
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    # Gram-Schmidt keeps the direction of the first column and the plane of the first two
    a1 = d6[:300, :3] / np.linalg.norm(d6[:300, :3], axis=-1, keepdims=True)
    np.testing.assert_allclose(R[:300, :, 0], a1, atol=1e-12)
    assert np.all(np.einsum("ni,ni->n", R[:300, :, 1], d6[:300, 3:]) > 0)


# ---------------------------------------------------------------- features
def test_force_features_reference_values_and_zero_vectors():
    w = np.array([[3.0, 0.0, -4.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                  [0.003, 0.0, -0.004, 0.0, 0.0, 0.0005]])  # below the direction floors
    f = pp.force_features(w, np.array([20.0, 0.0, 5.0, 1.0]))
    assert f.shape == (4, 9) and np.all(np.isfinite(f))
    np.testing.assert_allclose(f[0], [5, 0.6, 0, -0.8, 0, 0, 0, 0, 20])
    np.testing.assert_allclose(f[1], [0, 0, 0, 0, 1, 0, 1, 0, 0])
    np.testing.assert_allclose(f[2], [0, 0, 0, 0, 0, 0, 0, 0, 5])
    ff, ft = pp.FORCE_FLOOR_N, pp.TORQUE_FLOOR_NM
    np.testing.assert_allclose(f[3], [0.005, 0.003 / ff, 0, -0.004 / ff, 0.0005, 0, 0, 0.0005 / ft, 1])
    # above the floors: magnitude x direction gives back the wrench, directions are unit
    rng = np.random.default_rng(4)
    w = rng.normal(0, 3, (50, 6))
    w[:, :3] *= np.maximum(1, ff * 1.01 / np.linalg.norm(w[:, :3], axis=1))[:, None]
    w[:, 3:] *= np.maximum(1, ft * 1.01 / np.linalg.norm(w[:, 3:], axis=1))[:, None]
    f = pp.force_features(w, np.zeros(50))
    np.testing.assert_allclose(f[:, 0:1] * f[:, 1:4], w[:, :3], atol=1e-12)
    np.testing.assert_allclose(f[:, 4:5] * f[:, 5:8], w[:, 3:], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(f[:, 1:4], axis=1), 1, atol=1e-12)
    # continuous across the floor (no jump from zeros to a unit vector)
    v = np.array([[0, 0, ff * (1 - 1e-9), 0, 0, 0], [0, 0, ff * (1 + 1e-9), 0, 0, 0]])
    d = pp.force_features(v, np.zeros(2))[:, 3]
    assert abs(d[0] - d[1]) < 1e-8 and abs(d[1] - 1) < 1e-8
    assert len(pp.FORCE_NAMES) == pp.FEATURE_LAYOUT["d_force"] == 9


def test_pose_features_reference_increments():
    # rotate about world z by 0.1 rad per step while moving 1 mm in x and 2 mm in z
    th = 0.1
    q = np.array([[0, 0, np.sin(k * th / 2), np.cos(k * th / 2)] for k in range(4)])
    pos = np.array([[0.001 * k, 0.0, 0.002 * k] for k in range(4)])
    f = pp.pose_features(pos, q, np.array([0.01, 0.02, 0.03, 0.04]))
    assert f.shape == (4, 10)
    np.testing.assert_allclose(f[0], [0, 0, 0, 1, 0, 0, 0, 1, 0, 0.01], atol=1e-15)
    c, s = np.cos(th), np.sin(th)
    for k in range(1, 4):
        np.testing.assert_allclose(f[k], [0.001, 0, 0.002, c, s, 0, -s, c, 0, 0.01 * (k + 1)],
                                   atol=1e-12)
    # the increment is the world-frame (left) one: R_k = dR R_{k-1}, not R_{k-1} dR
    R0 = rodrigues([1, 0, 0], np.pi)  # hand pointing down
    dR = rodrigues([0.3, -0.2, 1.0], 0.2)
    qs = rot.matrix_to_quat(np.stack([R0, dR @ R0]))
    f = pp.pose_features(np.zeros((2, 3)), qs, np.zeros(2))
    np.testing.assert_allclose(rot.matrix_from_rot6d(f[1, 3:9]), dR, atol=1e-9)


def test_action_features_start_argument_and_sign_invariance():
    a, _ = synthetic_episode(5, 30, 8)
    f = pp.action_features(a["action_pos"], a["action_quat"], a["action_gripper"])
    g = pp.action_features(a["action_pos"], -a["action_quat"], a["action_gripper"])  # q ~ -q
    np.testing.assert_allclose(f, g, atol=1e-12)
    start_p = a["action_pos"][0] - np.array([0.001, 0, 0])
    h = pp.action_features(a["action_pos"], a["action_quat"], a["action_gripper"],
                           start_pos=start_p, start_quat=a["action_quat"][0])
    np.testing.assert_allclose(h[0, :3], [0.001, 0, 0], atol=1e-15)
    np.testing.assert_allclose(h[1:], f[1:])


def test_action_features_from_executed_targets():
    """Recovery noise (01_collect --recovery-noise-mm): each label is taken from the target
    executed before it. By hand: row k's translation is action_pos[k] - exec_pos[k-1], the
    rotation and gripper columns are untouched, and integrating a row from the executed
    target in force gives back the label."""
    a, _ = synthetic_episode(5, 30, 8)
    rng = np.random.default_rng(3)
    e = a["action_pos"].copy()
    kicked = [1, 7, 8, 20]
    e[kicked, :2] += rng.normal(0, 0.002, (len(kicked), 2))
    f = pp.action_features(a["action_pos"], a["action_quat"], a["action_gripper"])
    g = pp.action_features(a["action_pos"], a["action_quat"], a["action_gripper"], exec_pos=e)
    for k in range(1, 30):
        np.testing.assert_allclose(g[k, :3], a["action_pos"][k] - e[k - 1], atol=1e-15)
    np.testing.assert_array_equal(g[:, 3:], f[:, 3:])
    unaffected = [k for k in range(1, 30) if k - 1 not in kicked]
    np.testing.assert_allclose(g[unaffected], f[unaffected], atol=1e-15)
    assert not np.allclose(g[2, :3], f[2, :3])        # the step after the kick at 1
    for k in (2, 9, 21):
        p, _, _ = pp.integrate_actions(g[k:k + 1], e[k - 1], a["action_quat"][k - 1])
        np.testing.assert_allclose(p[0], a["action_pos"][k], atol=1e-12)
    h = pp.action_features(a["action_pos"], a["action_quat"], a["action_gripper"],
                           exec_pos=a["action_pos"])
    np.testing.assert_allclose(h, f, atol=1e-15)       # no kick: the plain labels


def test_build_dataset_uses_exec_pos_when_an_episode_has_it(tmp_path):
    a, m = synthetic_episode(0, 30, 8)
    e = a["action_pos"].copy()
    e[5, :2] += 0.003
    save_synthetic_episode(str(tmp_path / "episode_00000.npz"), dict(a, exec_pos=e), m)
    pp.build_dataset(str(tmp_path), str(tmp_path / "dataset.npz"), image_size=8, val_frac=0.0,
                     progress=False)
    ds = pp.load_dataset(str(tmp_path / "dataset.npz"))
    want = pp.action_features(a["action_pos"], a["action_quat"], a["action_gripper"], exec_pos=e)
    np.testing.assert_allclose(ds.action[6, :3], want[6, :3], atol=1e-7)     # float32 storage
    np.testing.assert_allclose(ds.action[6, :2], a["action_pos"][6, :2] - e[5, :2], atol=1e-7)


def test_unlabelled_steps_drop_the_windows_whose_executed_actions_all_fall_inside(tmp_path):
    """An episode whose meta marks steps [10, 30) as a perturbation (erase's shifted first
    raster): of its windows i = 1..43 (L = 60, T_h = 16), those whose first 4 actions lie
    in 10..29, i = 10..26, are not trained on; the rest are kept as they are."""
    a, m = synthetic_episode(0, 60, 8)
    save_synthetic_episode(str(tmp_path / "episode_00000.npz"), a, dict(m, unlabelled_steps=[10, 30]))
    pp.build_dataset(str(tmp_path), str(tmp_path / "dataset.npz"), image_size=8, val_frac=0.0,
                     progress=False)
    ds = pp.load_dataset(str(tmp_path / "dataset.npz"))
    assert list(ds.pair_step) == list(range(1, 10)) + list(range(27, 44))
    np.testing.assert_array_equal(ds.act_idx[:, 0], ds.pair_step)       # one episode, row = step


def test_integrate_actions_reproduces_random_trajectory():
    rng = np.random.default_rng(6)
    T = 40
    pos = np.cumsum(rng.normal(0, 0.01, (T, 3)), 0)
    Rs = [random_rotations(rng, 1)[0]]
    for _ in range(T - 1):  # large random steps (up to ~1 rad) to stress the chain
        Rs.append(rodrigues(rng.normal(size=3), rng.uniform(-1, 1)) @ Rs[-1])
    quat = rot.matrix_to_quat(np.array(Rs)) * rng.choice([-1, 1], (T, 1))  # random signs
    grip = rng.uniform(0, 0.04, T)
    act = pp.action_features(pos, quat, grip)
    p, q, g = pp.integrate_actions(act[1:], pos[0], quat[0])
    np.testing.assert_allclose(p, pos[1:], atol=1e-6)
    np.testing.assert_allclose(rot.quat_to_matrix(q), np.array(Rs[1:]), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1, atol=1e-12)
    np.testing.assert_allclose(g, grip[1:])
    assert np.all(np.sum(q[1:] * q[:-1], -1) > 0) and np.dot(q[0], quat[0]) > 0  # continuous signs
    # batched: (B, T_h, 10) with per-sample starts
    P, Q, G = pp.integrate_actions(np.stack([act[1:17], act[5:21]]), np.stack([pos[0], pos[4]]),
                                   np.stack([quat[0], quat[4]]))
    np.testing.assert_allclose(P[1], pos[5:21], atol=1e-6)
    np.testing.assert_allclose(rot.quat_to_matrix(Q[1]), np.array(Rs[5:21]), atol=1e-6)


# ---------------------------------------------------------------- windows
def test_window_count_rule_random_lengths():
    rng = np.random.default_rng(7)
    for L in list(rng.integers(18, 400, 30)) + [17, 5, 1, 18]:
        o, a = pp.episode_windows(int(L))
        assert len(o) == len(a) == max(0, L - 17)
        assert o.shape[1:] == (8,) and a.shape[1:] == (16,) and o.dtype == a.dtype == np.int32
        if len(o):
            assert o.min() >= 1, "step 0 (no pose increment) is never observed"
            assert a.max() == L - 2, "the terminal step's action is never a target"
            assert np.all(o[:, -1] == a[:, 0]), "the chunk starts at the last observed step"
            assert np.all(np.diff(a, axis=1) == 1)
    o, a = pp.episode_windows(30, T_w=2, T_h=8)  # other sizes: L - T_h - 1 pairs
    assert o.shape == (21, 2) and a.shape == (21, 8) and a.max() == 28 and o.min() == 1
    # the paper's totals: any 198 lengths summing to 32,974 steps give 29,608 pairs
    for n_ep, steps, pairs in ((198, 32974, 29608), (199, 35374, 31991)):
        L = np.full(n_ep, steps // n_ep)
        L[: steps - L.sum()] += 1
        assert sum(len(pp.episode_windows(int(x))[0]) for x in L) == pairs


def test_pad_after_adds_the_last_windows_with_the_terminal_action_repeated():
    """pad_after = k: k more windows per episode; their chunks run into the terminal step
    L-1 (its recorded action) and repeat it; the first L-17 windows are unchanged, and
    the newest observed step never passes L-2 (the last executed action)."""
    L = 40
    o0, a0 = pp.episode_windows(L)
    for k in (1, 7, 15):
        o, a = pp.episode_windows(L, pad_after=k)
        assert len(o) == L - 17 + k
        np.testing.assert_array_equal(o[:len(o0)], o0)
        np.testing.assert_array_equal(a[:len(a0)], a0)
        assert a.max() == L - 1 and o[:, -1].max() == L - 17 + k <= L - 2
        last = a[-1]                            # i = L - 17 + k, by hand
        i = L - 17 + k
        np.testing.assert_array_equal(last, [min(i + j, L - 1) for j in range(16)])
        np.testing.assert_array_equal(o[:, -1], a[:, 0])
    with pytest.raises(pp.PreprocessError, match="pad-after"):
        pp.episode_windows(L, pad_after=16)


def test_build_dataset_with_pad_after_adds_k_windows_per_episode(built, tmp_path):
    """The same episodes built with pad_after = 5: 5 more pairs per episode, their actions
    the terminal step's row repeated; the settings are recorded, so the unpadded dataset
    is not taken for up to date with them."""
    out = str(tmp_path / "pad.npz")
    s = pp.build_dataset(built["dir"], out, image_size=12, val_frac=0.34, seed=3,
                         progress=False, pad_after=5)
    assert s["pairs"] == built["summary"]["pairs"] + 5 * built["summary"]["episodes"]
    ds = pp.load_dataset(out)
    assert ds.meta["build_params"]["pad_after"] == 5 and "L-1" in ds.meta["window_rule"]
    last = np.flatnonzero(ds.pair_episode == 0)[-1]
    end = np.flatnonzero(ds.episode == 0)[-1]                   # episode 0's terminal step
    assert ds.act_idx[last, -1] == end and ds.obs_idx[last, -1] == end - 16 + 5
    assert pp.dataset_up_to_date(out, built["dir"], 12, 0.34, 3, pad_after=5)
    assert not pp.dataset_up_to_date(built["out"], built["dir"], 12, 0.34, 3, pad_after=5)


def test_padding_repeats_the_edge_step_never_zeros():
    o, _ = pp.episode_windows(40)
    np.testing.assert_array_equal(o[0], np.ones(8))  # pair i = 1: all copies of step 1
    np.testing.assert_array_equal(o[2], [1, 1, 1, 1, 1, 1, 2, 3])
    np.testing.assert_array_equal(o[7], np.arange(1, 9))  # first unpadded window
    np.testing.assert_array_equal(pp.window_steps(3), [1, 1, 1, 1, 1, 1, 2, 3])
    np.testing.assert_array_equal(pp.window_steps(0), np.zeros(8))


def test_dataset_windows_hold_the_padded_values(built):
    ds = built["ds"]
    first = np.flatnonzero(ds.pair_step == 1)
    for p in first:
        e = ds.pair_episode[p]
        step1 = np.flatnonzero((ds.episode == e) & (ds.step == 1))[0]
        np.testing.assert_array_equal(ds.force[ds.obs_idx[p]], np.repeat(ds.force[step1][None], 8, 0))
        np.testing.assert_array_equal(ds.frames[ds.obs_idx[p]],
                                      np.repeat(ds.frames[step1][None], 8, 0))
        assert np.abs(ds.pose[ds.obs_idx[p]]).sum() > 0


# ---------------------------------------------------------------- normaliser
def test_normalizer_min_max_flat_dims_and_round_trip():
    rng = np.random.default_rng(8)
    x = np.c_[rng.uniform(-3, 7, 100), np.full(100, 5.0), 1 + rng.uniform(0, 5e-5, 100)]
    n = pp.Normalizer().fit({"pose": x})
    y = n.normalize("pose", x)
    np.testing.assert_allclose([y[:, 0].min(), y[:, 0].max()], [-1, 1], atol=1e-12)
    np.testing.assert_allclose(y[:, 1], 0.0)  # flat: shifted to its centre, not scaled
    centre = (x[:, 2].min() + x[:, 2].max()) / 2
    np.testing.assert_allclose(y[:, 2], x[:, 2] - centre, atol=1e-15)
    np.testing.assert_array_equal(n.flat("pose"), [False, True, True])
    back = n.unnormalize("pose", y)
    np.testing.assert_allclose(back[:, 0], x[:, 0], atol=1e-12)
    # flat dims come back as the training constant, whatever the network says there
    np.testing.assert_allclose(n.unnormalize("pose", y + 0.05)[:, 1:], np.tile([5.0, centre], (100, 1)))
    loose = pp.Normalizer(hold_flat=False).fit({"pose": x})
    np.testing.assert_allclose(loose.unnormalize("pose", y), x, atol=1e-12)
    assert pp.Normalizer.from_dict(json.loads(json.dumps(loose.to_dict()))).hold_flat is False
    m = pp.Normalizer.from_dict(json.loads(json.dumps(n.to_dict())))
    np.testing.assert_array_equal(m.normalize("pose", x), y)
    torch = pytest.importorskip("torch")
    t = torch.tensor(x, dtype=torch.float32)
    np.testing.assert_allclose(m.normalize("pose", t).numpy(), y, atol=1e-5)
    assert m.normalize("pose", t).dtype == torch.float32
    with pytest.raises(KeyError, match="force"):
        m.normalize("force", x)


def test_normalised_training_windows_lie_in_unit_box(built):
    ds = built["ds"]
    tp = ds.train_pairs
    for name, arr, idx in (("force", ds.force, ds.obs_idx), ("pose", ds.pose, ds.obs_idx),
                           ("action", ds.action, ds.act_idx)):
        y = ds.normalizer.normalize(name, arr[idx[tp]])
        assert y.min() >= -1 - 1e-5 and y.max() <= 1 + 1e-5, name
        assert y.max() > 0.99  # some dimension spans the box (not a degenerate fit)
    # statistics come from the training split only: recompute them independently
    rows = np.unique(ds.obs_idx[tp])
    np.testing.assert_allclose(ds.normalizer.stats["force"]["min"], ds.force[rows].min(0), rtol=1e-6)
    np.testing.assert_allclose(ds.normalizer.stats["force"]["max"], ds.force[rows].max(0), rtol=1e-6)


def test_statistics_ignore_validation_episodes(tmp_path):
    write_episodes(str(tmp_path), [(0, 30), (1, 30), (2, 30)])
    s1 = _build(tmp_path, val_frac=0.34, seed=1)
    ds1 = pp.load_dataset(str(tmp_path / "d.npz"))
    val_file = ds1.meta["val_episodes"][0]
    a, m = pp.read_episode(val_file)
    a["wrench"] = a["wrench"] * 100  # an extreme validation episode
    save_synthetic_episode(val_file, a, m)
    _build(tmp_path, val_frac=0.34, seed=1)
    ds2 = pp.load_dataset(str(tmp_path / "d.npz"))
    assert ds2.meta["val_episodes"] == [val_file] and s1["val_pairs"] == 13
    val_rows = np.unique(ds2.obs_idx[ds2.val_pairs])
    assert ds2.force[val_rows, 0].max() > 10 * ds2.normalizer.stats["force"]["max"][0]
    assert ds2.normalizer.to_dict() == ds1.normalizer.to_dict()


# ---------------------------------------------------------------- images
def test_preprocess_image_centre_crop_and_area_resize():
    rng = np.random.default_rng(9)
    img = rng.integers(0, 256, (12, 20, 3), dtype=np.uint8)  # H 12, W 20 -> crop x 4..16
    out = pp.preprocess_image(img, 6)
    ref = img[:, 4:16].astype(float).reshape(6, 2, 6, 2, 3).mean((1, 3))  # 2x2 block means
    assert out.shape == (6, 6, 3) and out.dtype == np.uint8
    assert np.abs(out.astype(float) - ref).max() <= 1.0  # cv2 rounds; reference is exact
    np.testing.assert_array_equal(pp.preprocess_image(img, 12), img[:, 4:16])
    sq = img[:, :12]
    assert pp.preprocess_image(sq, 12) is sq


# ---------------------------------------------------------------- dataset file
def test_dataset_counts_split_and_meta(built):
    ds, specs, s = built["ds"], built["specs"], built["summary"]
    lengths = [L for _, L in specs if L >= 18]
    assert s["episodes"] == len(lengths) == 6 and s["steps"] == sum(lengths)
    assert len(ds) == s["pairs"] == sum(L - 17 for L in lengths)
    assert ds.frames.shape == (sum(lengths), 12, 12, 3) and isinstance(ds.frames, np.memmap)
    assert ds.force.shape == (sum(lengths), 9) and ds.pose.shape[1] == ds.action.shape[1] == 10
    assert ds.obs_idx.dtype == ds.act_idx.dtype == np.int32
    # split by episode: no episode in both, all pairs covered, 2 of 6 held out
    tr, va = set(ds.pair_episode[ds.train_pairs]), set(ds.pair_episode[ds.val_pairs])
    assert not tr & va and len(va) == 2 and len(ds.train_pairs) + len(ds.val_pairs) == len(ds)
    assert len(ds.meta["val_episodes"]) == 2 and all(os.path.isfile(p) for p in ds.meta["val_episodes"])
    # chunks and windows never cross episodes
    assert np.all(ds.episode[ds.obs_idx] == ds.pair_episode[:, None])
    assert np.all(ds.episode[ds.act_idx] == ds.pair_episode[:, None])
    m = ds.meta
    assert (m["T_w"], m["T_h"], m["image_size"], m["task"]) == (8, 16, 12, "peg")
    assert m["feature_layout"]["d_force"] == 9 and m["schema_version"] == pp.SCHEMA_VERSION
    assert m["source"] == built["dir"] and len(m["episode_files"]) == 6
    assert json.load(open(os.path.join(built["dir"], "stats.json"))) == ds.normalizer.to_dict()


def test_source_episode_finds_the_raw_files_from_another_folder(built, tmp_path, monkeypatch):
    """The meta records --raw as given; a relative one read from elsewhere is looked up
    beside the dataset, and a file in neither place keeps the recorded path (its error)."""
    name = built["ds"].meta["episode_files"][0]
    rel = {**built["ds"].meta, "source": "raw_as_given"}       # relative to another cwd
    monkeypatch.chdir(tmp_path)
    assert not os.path.exists(os.path.join("raw_as_given", name))
    found = pp.source_episode(rel, built["out"], name)
    assert found == os.path.join(built["dir"], name) and os.path.isfile(found)
    assert pp.source_episode(rel, built["out"], "episode_99999.npz") == os.path.join(
        "raw_as_given", "episode_99999.npz")
    assert built["ds"].path == built["out"]


def test_dataset_features_match_the_episode_files(built):
    ds = built["ds"]
    for e, path in enumerate(os.path.join(built["dir"], f) for f in ds.meta["episode_files"]):
        a, m = pp.read_episode(path)
        rows = ds.episode == e
        np.testing.assert_array_equal(ds.step[rows], np.arange(len(a["t"])))
        np.testing.assert_array_equal(
            ds.pose[rows], pp.pose_features(a["tcp_pos"], a["tcp_quat"], a["gripper_pos"]).astype(np.float32))
        np.testing.assert_array_equal(ds.phase[rows], a["phase"])
        frames = np.stack([pp.preprocess_image(f, 12) for f in a["rgb"]])
        np.testing.assert_array_equal(ds.frames[rows], frames)
        # integrating a stored chunk from the target in force reproduces the targets
        p = np.flatnonzero(ds.pair_episode == e)[-1]
        k = ds.act_idx[p]
        i = ds.step[k[0]]  # the chunk starts at step i; target i-1 is the one in force
        pos, quat, _ = pp.integrate_actions(ds.action[k].astype(np.float64), a["action_pos"][i - 1],
                                            a["action_quat"][i - 1])
        np.testing.assert_allclose(pos, a["action_pos"][i:i + 16], atol=1e-6)  # float32 storage
        np.testing.assert_allclose(rot.quat_to_matrix(quat), rot.quat_to_matrix(a["action_quat"][i:i + 16]),
                                   atol=1e-6)


def test_dataset_loadable_with_plain_numpy(built):
    with np.load(built["out"], allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        obs_idx, force = z["obs_idx"], z["force"]
    frames = np.load(os.path.join(built["dir"], meta["frames_file"]), mmap_mode="r")
    assert isinstance(frames, np.memmap) and frames.shape[0] == len(force)
    np.testing.assert_array_equal(frames[obs_idx[5]], built["ds"].frames[built["ds"].obs_idx[5]])


def test_size_on_disk_matches_the_layout_prediction(built):
    s = built["summary"]
    assert s["frames_bytes"] == s["predicted"]["frames"]  # exact: raw .npy
    extra = s["npz_bytes"] - s["predicted"]["features"]  # zip headers + meta/stats JSON
    assert 0 < extra < 40_000
    b = pp.dataset_size_bytes(30000, 26600, 224)
    assert b["frames"] == 30000 * 224 * 224 * 3 + 128


def test_same_seed_same_dataset(built, tmp_path):
    out = str(tmp_path / "again.npz")
    pp.build_dataset(built["dir"], out, image_size=12, val_frac=0.34, seed=3, progress=False)
    a = pp.load_dataset(out)
    b = built["ds"]
    for k in ("train_pairs", "val_pairs", "force", "pose", "action", "obs_idx", "act_idx"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    np.testing.assert_array_equal(a.frames, b.frames)
    c = pp.build_dataset(built["dir"], str(tmp_path / "other.npz"), 12, 0.34, seed=4, progress=False)
    assert c["pairs"] == len(b)


def test_short_and_failed_episodes_are_skipped(tmp_path):
    write_episodes(str(tmp_path), [(0, 30), (1, 17), (2, 25)])
    a, m = synthetic_episode(3, 30, S_IMG)
    m["success"] = False
    save_synthetic_episode(str(tmp_path / "episode_00003.npz"), a, m)
    s = pp.build_dataset(str(tmp_path), str(tmp_path / "d.npz"), val_frac=0.0, progress=False)
    assert (s["episodes"], s["skipped"], s["pairs"], s["val_pairs"]) == (2, 2, 13 + 8, 0)
    s = pp.build_dataset(str(tmp_path), str(tmp_path / "d.npz"), val_frac=0.0, keep_failed=True,
                         progress=False)
    assert s["episodes"] == 3 and s["image_size"] == S_IMG


# ---------------------------------------------------------------- live path parity
def test_obswindow_matches_dataset_windows_exactly(built):
    ds = built["ds"]
    for e in (0, 3):
        a, _ = pp.read_episode(os.path.join(built["dir"], ds.meta["episode_files"][e]))
        L = len(a["t"])
        w = pp.ObsWindow(8, image_size=12)
        pairs = np.flatnonzero(ds.pair_episode == e)
        for k in range(L):
            w.push({key: a[key][k] for key in a})  # the obs dict of step k
            assert w.ready == (k >= 1)
            if 1 <= k <= L - 17:
                p = pairs[k - 1]
                assert ds.pair_step[p] == k
                np.testing.assert_array_equal(w.force(), ds.force[ds.obs_idx[p]])
                np.testing.assert_array_equal(w.pose(), ds.pose[ds.obs_idx[p]])
                np.testing.assert_array_equal(w.frames(), ds.frames[ds.obs_idx[p]])
            if k == 0:
                assert np.all(np.isfinite(w.pose())) and w.frames().shape == (8, 12, 12, 3)
    with pytest.raises(RuntimeError):
        pp.ObsWindow(8).force()


def test_obswindow_rounds_live_values_like_the_recorder(built):
    """Live obs arrive in float64; 01_collect stores some streams as float32. Values that
    differ only below float32 resolution must give the same features."""
    ds = built["ds"]
    a, _ = pp.read_episode(os.path.join(built["dir"], ds.meta["episode_files"][1]))
    w = pp.ObsWindow(8, image_size=12)
    pairs = np.flatnonzero(ds.pair_episode == 1)
    for k in range(12):
        obs = {key: a[key][k] for key in a}
        for key in ("wrench", "gripper_force", "gripper_pos"):
            x = np.asarray(obs[key], np.float64)
            obs[key] = x + 1e-3 * np.spacing(np.abs(x).astype(np.float32)).astype(np.float64)
        w.push(obs)
        if k >= 1:
            np.testing.assert_array_equal(w.force(), ds.force[ds.obs_idx[pairs[k - 1]]])
            np.testing.assert_array_equal(w.pose(), ds.pose[ds.obs_idx[pairs[k - 1]]])


def test_episodes_written_by_01_collect_are_read(tmp_path):
    for i in range(2):
        a, m = synthetic_episode(i, 25, S_IMG)
        C.save_episode(str(tmp_path / f"episode_{i:05d}.npz"), a, m)
    s = _build(tmp_path, val_frac=0.5)
    assert (s["episodes"], s["pairs"]) == (2, 16)


# ---------------------------------------------------------------- synthetic episodes
def test_synthetic_episode_is_in_the_episode_format():
    a, m = synthetic_episode(11, 120, 24)
    pp.check_episode(a, m, "synthetic")
    assert set(a) == set(C.EPISODE_KEYS) and a["rgb"].shape == (120, 24, 24, 3)
    np.testing.assert_allclose(np.linalg.norm(a["tcp_quat"], axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(a["action_quat"], axis=1), 1, atol=1e-12)
    assert list(np.unique(a["phase"])) == [0, 1, 2, 3] and np.all(np.diff(a["phase"]) >= 0)
    fn = np.linalg.norm(a["wrench"][:, :3], axis=1)
    assert fn[a["phase"] == 1].mean() > 2.0 > 0.1 > fn[a["phase"] == 0].mean()
    assert np.abs(np.diff(a["tcp_pos"], axis=0)).max() < 0.01  # smooth: < 1 cm per step
    assert m["task"] == "peg" and m["image_size"] == 24 and m["success"] is True
    b, _ = synthetic_episode(11, 120, 24)
    np.testing.assert_array_equal(a["rgb"], b["rgb"])


# ---------------------------------------------------------------- bad input
def _build(folder, **kw):
    return pp.build_dataset(str(folder), str(folder / "d.npz"), progress=False, **kw)


def test_empty_or_missing_folder(tmp_path):
    with pytest.raises(pp.PreprocessError, match="no episode_"):
        _build(tmp_path)
    with pytest.raises(pp.PreprocessError, match="no such folder"):
        _build(tmp_path / "nope")


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_corrupt_npz_names_the_file(tmp_path, damage):
    paths = write_episodes(str(tmp_path), [(0, 20), (1, 20)])
    raw = open(paths[1], "rb").read()
    with open(paths[1], "wb") as f:
        f.write(raw[: len(raw) // 2] if damage == "truncate" else b"not a zip file at all")
    with pytest.raises(pp.PreprocessError, match="episode_00001.npz"):
        _build(tmp_path)


def test_missing_array_names_the_array(tmp_path):
    a, m = synthetic_episode(0, 20, S_IMG)
    del a["wrench"]
    with open(tmp_path / "episode_00000.npz", "wb") as f:
        np.savez(f, meta=np.array(json.dumps(m)), **a)
    with pytest.raises(pp.PreprocessError, match="wrench"):
        _build(tmp_path)


def test_nan_names_the_episode_and_step(tmp_path):
    write_episodes(str(tmp_path), [(0, 20)])
    a, m = synthetic_episode(1, 25, S_IMG)
    a["tcp_pos"][13, 1] = np.nan
    save_synthetic_episode(str(tmp_path / "episode_00001.npz"), a, m)
    with pytest.raises(pp.PreprocessError, match=r"episode_00001\.npz.*tcp_pos.*step 13"):
        _build(tmp_path)


def test_wrong_shape_and_length(tmp_path):
    a, m = synthetic_episode(0, 20, S_IMG)
    a["action_quat"] = a["action_quat"][:-1]
    save_synthetic_episode(str(tmp_path / "episode_00000.npz"), a, m)
    with pytest.raises(pp.PreprocessError, match="episode_00000.npz.*action_quat"):
        _build(tmp_path)


def test_mixed_image_sizes_or_tasks(tmp_path):
    write_episodes(str(tmp_path), [(0, 20)], image_size=S_IMG)
    a, m = synthetic_episode(1, 20, S_IMG + 8)
    save_synthetic_episode(str(tmp_path / "episode_00001.npz"), a, m)
    with pytest.raises(pp.PreprocessError, match="episode_00001.npz.*mixed image sizes"):
        _build(tmp_path)
    a, m = synthetic_episode(1, 20, S_IMG, task="wipe")
    save_synthetic_episode(str(tmp_path / "episode_00001.npz"), a, m)
    with pytest.raises(pp.PreprocessError, match="episode_00001.npz.*mixed tasks"):
        _build(tmp_path)


def test_load_dataset_errors(built, tmp_path):
    with pytest.raises(pp.PreprocessError, match="no such dataset"):
        pp.load_dataset(str(tmp_path / "none.npz"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(pp.PreprocessError, match="bad.npz"):
        pp.load_dataset(str(bad))
    with np.load(built["out"]) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta["schema_version"] = 999
    arrays["meta"] = np.array(json.dumps(meta))
    with open(tmp_path / "old.npz", "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(pp.PreprocessError, match="schema"):
        pp.load_dataset(str(tmp_path / "old.npz"))


# ---------------------------------------------------------------- CLI
def _cli(*args):
    return subprocess.run([sys.executable, os.path.join(ROOT, "02_preprocess.py"), *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_cli_builds_and_reports(tmp_path):
    write_episodes(str(tmp_path), [(0, 30), (1, 40)])
    r = _cli("--raw", str(tmp_path), "--out", str(tmp_path / "ds.npz"), "--image-size", "8",
             "--val-frac", "0.5", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "episodes 2" in r.stdout and "steps 70" in r.stdout and "pairs 36" in r.stdout
    assert "on disk" in r.stdout
    assert pp.load_dataset(str(tmp_path / "ds.npz")).frames.shape == (70, 8, 8, 3)


@pytest.mark.slow
def test_cli_skips_an_up_to_date_dataset(tmp_path):
    write_episodes(str(tmp_path), [(0, 30)])
    args = ("--raw", str(tmp_path), "--out", str(tmp_path / "ds.npz"), "--val-frac", "0", "--quiet")
    assert _cli(*args).returncode == 0
    r = _cli(*args)
    assert r.returncode == 0 and "up to date" in r.stdout
    r = _cli(*args, "--image-size", "8")  # other settings: rebuilt
    assert "episodes 1" in r.stdout
    write_episodes(str(tmp_path), [(0, 30), (1, 20)])  # a new episode: rebuilt
    r = _cli(*args, "--image-size", "8")
    assert "episodes 2" in r.stdout
    assert "episodes 2" in _cli(*args, "--image-size", "8", "--force").stdout


def test_cli_errors_and_size_report(tmp_path):
    """(Its --help is checked in tests/test_help.py, with every entry point's.)"""
    r = _cli("--raw", str(tmp_path), "--out", str(tmp_path / "ds.npz"))
    assert r.returncode != 0 and "error:" in r.stderr and "no episode_" in r.stderr
    assert r.stderr.strip().count("\n") == 0  # one line, no traceback
    assert _cli("--bogus").returncode == 2
    r = _cli("--size-report")
    assert r.returncode == 0 and "224 px" in r.stdout and "96 px" in r.stdout


# ---------------------------------------------------------------- the frames and the index
def _file_bytes(*paths):
    return {str(p): open(p, "rb").read() for p in paths}


def test_frames_fingerprint_is_recorded_and_a_copied_dataset_loads(built, tmp_path):
    meta = built["ds"].meta
    fr = os.path.join(built["dir"], meta["frames_file"])
    fp = meta["frames_fingerprint"]
    raw = open(fr, "rb").read()
    assert fp["bytes"] == len(raw) and fp["header_bytes"] == built["ds"].frames.offset
    assert fp["blake2b"] == hashlib.blake2b(raw[fp["header_bytes"]:], digest_size=16).hexdigest()
    # copied elsewhere (new times, new folder): still the same dataset, it loads as is
    for p in (built["out"], fr):
        (tmp_path / os.path.basename(p)).write_bytes(open(p, "rb").read())
    ds = pp.load_dataset(str(tmp_path / "dataset.npz"))
    np.testing.assert_array_equal(ds.frames, built["ds"].frames)


def test_frames_of_another_build_are_refused(tmp_path):
    """One byte changed in the frames file: the loader refuses it naming the file, the
    up-to-date check (every byte rehashed) says rebuild; the npz is left as it was."""
    write_episodes(str(tmp_path), [(0, 25), (1, 25)])
    out = str(tmp_path / "ds.npz")
    pp.build_dataset(str(tmp_path), out, val_frac=0, progress=False)
    fr = pp.frames_path_for(out)
    assert pp.dataset_up_to_date(out, str(tmp_path), val_frac=0)
    raw = bytearray(open(fr, "rb").read())
    raw[len(raw) // 2] ^= 0xFF
    open(fr, "wb").write(bytes(raw))
    before = _file_bytes(out, fr)
    with pytest.raises(pp.PreprocessError, match=r"ds\.frames\.npy: not the frames ds\.npz "
                       r"was built with .*rebuild the dataset with 02_preprocess\.py --force"):
        pp.load_dataset(out)
    assert not pp.dataset_up_to_date(out, str(tmp_path), val_frac=0)
    assert _file_bytes(out, fr) == before


def test_an_episode_collected_anew_is_caught_by_its_middle_frame(tmp_path, monkeypatch):
    """The cheap check reads each episode's middle frame besides the evenly spaced
    blocks: with only 2 of those (the file's first and last 4 kB), new frames for the
    middle episode alone are still refused."""
    monkeypatch.setattr(dataset_files, "FRAME_SAMPLES", 2)
    paths = write_episodes(str(tmp_path), [(0, 25), (1, 25), (2, 25)])
    out = str(tmp_path / "ds.npz")
    pp.build_dataset(str(tmp_path), out, val_frac=0, progress=False)
    old_npz = open(out, "rb").read()
    save_synthetic_episode(paths[1], *synthetic_episode(7, 25, S_IMG))   # collected anew
    pp.build_dataset(str(tmp_path), out, val_frac=0, progress=False)
    open(out, "wb").write(old_npz)         # killed before the new npz replaced the old one
    with pytest.raises(pp.PreprocessError, match="sampled blocks differ"):
        pp.load_dataset(out)


def test_killed_rebuild_never_pairs_the_old_index_with_new_frames(tmp_path, capsys):
    """Issue 30, case 2: a rebuild over an existing dataset, killed right after the new
    frames replaced the old ones, the same episodes in another order (the frame count
    matches). The old npz must not load with the new frames, and a rerun without
    --force must rebuild (not say "up to date")."""
    raw = tmp_path / "raw"
    os.makedirs(raw)
    paths = write_episodes(str(raw), [(0, 25), (1, 25), (2, 25)])
    out = str(tmp_path / "ds.npz")
    args = ["--raw", str(raw), "--out", out, "--val-frac", "0", "--quiet"]
    assert pp.main(args) == 0
    old_npz = open(out, "rb").read()
    # the same episodes in another order, with their old times (e.g. copied with cp -p)
    a, b = open(paths[0], "rb").read(), open(paths[1], "rb").read()
    open(paths[0], "wb").write(b)
    open(paths[1], "wb").write(a)
    t_old = os.path.getmtime(out) - 100
    for p in paths:
        os.utime(p, (t_old, t_old))
    assert pp.main(args + ["--force"]) == 0
    with open(out, "wb") as f:             # killed before the new npz replaced the old one
        f.write(old_npz)
    capsys.readouterr()
    with pytest.raises(pp.PreprocessError, match=r"ds\.frames\.npy: not the frames ds\.npz "
                       r"was built with .*--force"):
        pp.load_dataset(out)
    assert not pp.dataset_up_to_date(out, str(raw), val_frac=0)
    assert pp.main(args) == 0              # no --force: rebuilt, not "up to date"
    assert "up to date" not in capsys.readouterr().out
    ds = pp.load_dataset(out)
    for e, p in enumerate(paths):          # each episode's frames are its own again
        np.testing.assert_array_equal(ds.frames[ds.episode == e], C.load_episode(p)[0]["rgb"])
    assert pp.main(args) == 0 and "up to date" in capsys.readouterr().out


def test_a_dataset_without_frames_fingerprint_loads_with_a_note_and_is_rebuilt(tmp_path, capsys):
    write_episodes(str(tmp_path), [(0, 25)])
    out = str(tmp_path / "ds.npz")
    pp.build_dataset(str(tmp_path), out, val_frac=0, progress=False)
    with np.load(out) as z:                # as 02_preprocess wrote it before issue 30
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    del meta["frames_fingerprint"]
    arrays["meta"] = np.array(json.dumps(meta))
    with open(out, "wb") as f:
        np.savez(f, **arrays)
    capsys.readouterr()
    assert len(pp.load_dataset(out)) == 25 - 17
    assert "records no frames fingerprint" in capsys.readouterr().err
    assert not pp.dataset_up_to_date(out, str(tmp_path), val_frac=0)


def test_random_bytes_dataset_is_not_called_pickled_data(tmp_path):
    (tmp_path / "ds.npz").write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(pp.PreprocessError) as e:
        pp.load_dataset(str(tmp_path / "ds.npz"))
    assert "not an .npz file" in str(e.value) and "pickled" not in str(e.value)


def test_out_that_cannot_be_a_dataset_file_is_one_line_and_writes_nothing(tmp_path):
    """Issue 30, case 3: --out under a file (and --out an existing folder) is one error
    line naming --out, before any episode is read; nothing is written."""
    raw = tmp_path / "raw"
    os.makedirs(raw)
    write_episodes(str(raw), [(0, 25)])
    blocker = tmp_path / "a_file"
    blocker.write_bytes(b"keep me")
    before = sorted(os.listdir(tmp_path)), sorted(os.listdir(raw))
    for out, says in ((blocker / "out" / "ds.npz", f"{blocker} is a file, not a folder"),
                      (raw, "is a folder; give the dataset file")):
        with pytest.raises(SystemExit) as e:
            pp.main(["--raw", str(raw), "--out", str(out), "--quiet"])
        assert e.value.code.startswith(f"error: --out {out}: ")
        assert says in e.value.code and "\n" not in e.value.code
    assert blocker.read_bytes() == b"keep me"
    assert (sorted(os.listdir(tmp_path)), sorted(os.listdir(raw))) == before
