"""Tests of the optional input features (02_preprocess --extra): the centre of pressure
on the tool face (cop, F/T) in closed form and by a physics check on the connector's wall
top, the TCP's height (height, pose) in closed form, then for both together the dataset /
live parity and a training -> checkpoint -> rollout round trip. About 20 s on a 2-core
CPU."""
import importlib
import os

import numpy as np
import pytest

from lib import checkpoint as ck
from lib.rotations import quat_to_matrix
from synthetic import save_synthetic_episode, synthetic_episode

pre = importlib.import_module("02_preprocess")
tr = importlib.import_module("03_train")
R = importlib.import_module("04_rollout")
C = importlib.import_module("01_collect")
sota = importlib.import_module("sota")


def test_cop_is_the_point_of_a_support_force():
    """A force F = (fx, fy, fz) applied at r = (rx, ry, 0) on the tool face has the moment
    r x F about the TCP; the feature must return (rx, ry) whatever the side force, and
    the first nine columns must be the paper's features unchanged."""
    rng = np.random.default_rng(0)
    r = np.c_[rng.uniform(-0.006, 0.006, 50), rng.uniform(-0.003, 0.003, 50), np.zeros(50)]
    F = np.c_[rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(0.6, 5.0, 50)]
    wrench = np.c_[F, np.cross(r, F)]
    g = rng.uniform(0, 40, 50)
    out = pre.force_features(wrench, g, ("cop",))
    assert out.shape == (50, 11)
    np.testing.assert_allclose(out[:, 9:], r[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[:, :9], pre.force_features(wrench, g))
    # free air: a few mN and uN m of noise give well under 0.1 mm, a pull gives no blow-up
    air = pre.force_features(np.array([[0.002, -0.001, 0.003, 2e-5, -1e-5, 0.0],
                                       [0.0, 0.0, -2.0, 0.001, 0.001, 0.0]]), np.zeros(2), ("cop",))
    assert np.all(np.abs(air[0, 9:]) < 1e-4)
    np.testing.assert_allclose(air[1, 9:], [-0.001 / pre.COP_FZ_FLOOR_N, 0.001 / pre.COP_FZ_FLOOR_N])
    with pytest.raises(pre.PreprocessError, match="--extra 'tilt'"):
        pre.feature_layout(("tilt",))


@pytest.mark.slow
def test_cop_points_at_the_wall_the_plug_rests_on():
    """Physics: the connector's expert lands the plug on the wall top off the opening's
    centre, and the plug's edge over a wall bears the load, so the centre of pressure,
    mapped to the world, points from the plug's centre toward the side it overhangs. The
    plug rocks on the wall top and the reading is noisy (measured on seeds 1-10: 79% of
    the steps with the side force released point that way, 50% would be no signal), so
    the check is on the fraction over seeds 1-4."""
    agree = []
    for seed in (1, 2, 3, 4):
        env = C.make_env("connector", seed, 32)
        env.render_enabled = False
        obs = env.reset()
        expert = env.expert()
        try:
            for _ in range(600):
                pos, quat, grip, _ = expert.act(obs)
                w = obs["wrench"]
                off = obs["tcp_pos"][:2] - env.task.socket_xy
                # searching, pressed, side load released, and past the 0.4 mm clearance
                if (expert.stage == "search" and w[2] > 1.0 and np.linalg.norm(w[:2]) < 0.15
                        and np.linalg.norm(off) > 0.0006):
                    cop = pre.force_features(w[None], np.zeros(1), ("cop",))[0, 9:]
                    r_world = (quat_to_matrix(obs["tcp_quat"]) @ np.r_[cop, 0.0])[:2]
                    assert np.all(np.abs(cop) < 0.0075)      # on the 12 x 6 mm face (+ margin)
                    agree.append(r_world @ off > 0)
                if env.status != "running" or expert.stage in ("insert", "seat"):
                    break
                obs = env.step(pos, quat, grip)
        finally:
            env.close()
    assert len(agree) >= 40 and np.mean(agree) > 0.65, (len(agree), np.mean(agree))


def test_height_is_the_tcp_z_after_the_increments():
    rng = np.random.default_rng(1)
    T = 20
    pos = np.cumsum(rng.normal(0, 0.002, (T, 3)), axis=0) + [0.5, 0.0, 0.04]
    q = rng.normal(size=(T, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    g = rng.uniform(0, 0.04, T)
    out = pre.pose_features(pos, q, g, ("height",))
    assert out.shape == (T, 11)
    np.testing.assert_array_equal(out[:, :10], pre.pose_features(pos, q, g))
    np.testing.assert_array_equal(out[:, 10], pos[:, 2])
    # a force extra adds no pose column, a pose extra no force column
    assert pre.pose_features(pos, q, g, ("cop",)).shape == (T, 10)
    assert pre.force_features(np.ones((3, 6)), np.zeros(3), ("height",)).shape == (3, 9)
    lay = pre.feature_layout(("height",))
    assert lay["d_pose"] == 11 and lay["d_force"] == 9 and lay["names"]["pose"][-1] == "tcp_z_m"
    assert "cop_fz_floor_n" not in lay


@pytest.fixture(scope="module")
def extra_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("cop_raw")
    for i, (seed, T) in enumerate(((0, 40), (1, 36), (2, 44), (3, 38))):
        a, m = synthetic_episode(seed, T, 32)
        save_synthetic_episode(str(d / f"episode_{i:05d}.npz"), a, m)
    out = str(d / "dataset.npz")
    pre.build_dataset(str(d), out, val_frac=0.25, seed=0, progress=False, extra=["cop", "height"])
    return str(d), out


def test_extra_dataset_layout_and_live_parity(extra_data):
    raw, out = extra_data
    ds = pre.load_dataset(out)
    lay = ds.meta["feature_layout"]
    assert lay["d_force"] == 11 and lay["names"]["force"][-2:] == ["cop_x_m", "cop_y_m"]
    assert lay["d_pose"] == 11 and lay["names"]["pose"][-1] == "tcp_z_m" and ds.pose.shape[1] == 11
    assert pre.extra_of(lay) == ("cop", "height") and ds.force.shape[1] == 11
    assert pre.dataset_up_to_date(out, raw, val_frac=0.25, extra=["cop", "height"])
    assert not pre.dataset_up_to_date(out, raw, val_frac=0.25, extra=["cop"])
    assert not pre.dataset_up_to_date(out, raw, val_frac=0.25)
    # the paper's layout has no extra key, so datasets built before stay valid
    assert "extra" not in pre.FEATURE_LAYOUT
    a, _ = pre.read_episode(os.path.join(raw, ds.meta["episode_files"][0]))
    w = pre.ObsWindow(8, extra=("cop", "height"))
    pairs = np.flatnonzero(ds.pair_episode == 0)
    for k in range(12):
        w.push({key: a[key][k] for key in a})
        if k >= 1:
            np.testing.assert_array_equal(w.force(), ds.force[ds.obs_idx[pairs[k - 1]]])
            np.testing.assert_array_equal(w.pose(), ds.pose[ds.obs_idx[pairs[k - 1]]])


def tiny_cfg_tcfg():
    """A tiny model and a 2-step training: enough to write a loadable checkpoint."""
    cfg = sota.Config.from_dict({**sota.dataclasses.asdict(sota.Config()), "image_size": 32,
                                 "resnet_width": 16, "d_model": 32, "d_att": 16,
                                 "unet_dims": [32, 64], "d_step": 16, "n_heads": 2, "N_infer": 2})
    tcfg = tr.TrainConfig(epochs=1, samples_per_epoch=64, batch_size=8, run_len=8, lr=1e-3,
                          warmup_steps=1, log_every=2, ckpt_every=1000, val_pairs_max=8)
    return cfg, tcfg


def train_tiny(data, out):
    """-> (cfg, tcfg, policy, normalizer, ckpt) of a 2-step tiny run on `data` into `out`."""
    cfg, tcfg = tiny_cfg_tcfg()
    tr.train(data, out, cfg=cfg, tcfg=tcfg, steps=2, threads=1, progress=False)
    return (cfg, tcfg) + tuple(ck.load_policy(out))


@pytest.mark.slow
def test_cop_policy_trains_loads_and_acts(extra_data, tmp_path):
    raw, data = extra_data
    out = str(tmp_path / "run")
    cfg, tcfg, policy, normalizer, ckpt = train_tiny(data, out)
    assert policy.cfg.d_force == 11 and policy.cfg.d_pose == 11
    assert tuple(policy.cfg.extra) == ("cop", "height")
    runner = R.PolicyRunner(policy, normalizer, n_infer=2)
    assert runner.window.extra == ("cop", "height")
    a, _ = synthetic_episode(0, 40, 32)
    for k in range(3):
        runner.push({key: a[key][k] for key in ("rgb", "wrench", "gripper_force", "tcp_pos",
                                                "tcp_quat", "gripper_pos")})
    act, _ = runner.decide(R.decision_noise(policy.cfg, 0, 2))
    assert act.shape == (cfg.T_h, 10) and np.all(np.isfinite(act))
    # a checkpoint whose config forgot the extra feature is refused with one line
    bad = dict(ckpt, config=dict(ckpt["config"], extra=[]))
    import torch
    torch.save(bad, str(tmp_path / "bad.pt"))
    with pytest.raises(ck.CheckpointError, match="extra"):
        ck.load_policy(str(tmp_path / "bad.pt"))
    # a checkpoint written before the field's rename (force_extra) still loads
    old = dict(ckpt, config={("force_extra" if k == "extra" else k): v
                             for k, v in ckpt["config"].items()})
    torch.save(old, str(tmp_path / "old.pt"))
    assert tuple(ck.load_policy(str(tmp_path / "old.pt"))[0].cfg.extra) == ("cop", "height")
    # ... and such a run resumes: 03_train --resume compares the configs under the new name
    full = torch.load(os.path.join(out, "ckpt.pt"), map_location="cpu", weights_only=True)
    os.makedirs(tmp_path / "old_run")
    torch.save(dict(full, config={("force_extra" if k == "extra" else k): v
                                  for k, v in full["config"].items()}),
               str(tmp_path / "old_run" / "ckpt.pt"))
    tr.train(data, str(tmp_path / "old_run"), cfg=cfg, tcfg=tcfg, steps=3, threads=1,
             progress=False, resume=True)
    assert ck.read_checkpoint(str(tmp_path / "old_run"))[0]["step"] == 3


def test_lead_z_is_the_targets_z_minus_the_measured_tcps():
    """The 'lead_z' action column, in closed form: target_k z - tcp_k z (m), after the
    paper's ten action columns, which stay as they were; it needs the measured TCP."""
    rng = np.random.default_rng(3)
    T = 30
    tgt = np.cumsum(rng.normal(0, 1e-3, (T, 3)), axis=0)
    tcp = tgt + rng.normal(0, 2e-3, (T, 3))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    g = np.full(T, 0.02)
    out = pre.action_features(tgt, q, g, tcp_pos=tcp, extra=("lead_z",))
    assert out.shape == (T, 11)
    np.testing.assert_array_equal(out[:, :10], pre.action_features(tgt, q, g))
    np.testing.assert_allclose(out[:, 10], tgt[:, 2] - tcp[:, 2], rtol=0, atol=1e-15)
    lay = pre.feature_layout(("lead_z",))
    assert lay["d_action"] == 11 and lay["names"]["action"][-1] == "lead_z_m"
    assert lay["d_force"] == 9 and lay["d_pose"] == 10
    with pytest.raises(ValueError, match="lead_z"):
        pre.action_features(tgt, q, g, extra=("lead_z",))


@pytest.mark.slow
def test_lead_z_policy_commands_z_against_the_measured_tcp(tmp_path):
    """A policy trained with --extra lead_z has d_action 11, and 04_rollout's Episode
    commands each target's z as the TCP z measured at that step plus the chunk's lead,
    deepening it by at most MAX_LEAD_DEEPEN_M a step, while x and y chain the increments
    from the target in force (checked step by step in the peg world with hand-made
    chunks)."""
    d = tmp_path / "raw"
    d.mkdir()
    for i, (seed, T) in enumerate(((0, 40), (1, 36), (2, 44))):
        a, m = synthetic_episode(seed, T, 32)
        save_synthetic_episode(str(d / f"episode_{i:05d}.npz"), a, m)
    data = str(d / "dataset.npz")
    pre.build_dataset(str(d), data, val_frac=0.34, seed=0, progress=False, extra=["lead_z"])
    ds = pre.load_dataset(data)
    assert ds.action.shape[1] == 11
    out = str(tmp_path / "run")
    cfg, tcfg, policy, normalizer, ckpt = train_tiny(data, out)
    assert policy.cfg.d_action == 11 and tuple(policy.cfg.extra) == ("lead_z",)
    ep = R.Episode(policy, normalizer, ckpt, seed=4, n_infer=2, n_action=1, timeout_s=5.0,
                   task="peg")
    try:
        ep.start()
        act = np.zeros((cfg.T_h, 11))
        act[:, 3] = act[:, 7] = 1.0           # 6D of the identity: no rotation
        act[:, 0] = 0.001                     # +1 mm in x a step
        act[:, 10] = -0.002                   # 2 mm below the measured TCP
        ep.max_lead_deepen_m = 0.0             # first without the deepening limit
        for _ in range(5):
            tcp = np.array(ep.obs["tcp_pos"], float)
            prev = np.array(ep.env.commanded()[0], float)
            ep.act(act, 0.0)
            now = np.array(ep.env.commanded()[0], float)
            assert now[2] == pytest.approx(tcp[2] - 0.002, abs=1e-12)
            np.testing.assert_allclose(now[:2], prev[:2] + [0.001, 0.0], atol=1e-12)
        # with it: from the 2 mm now in force, a chunk asking 8 mm deepens 0.6 mm a step
        # (3.8 mm after three, inside the peg's 5 mm z-lead clamp), and one asking to rise
        # is followed at once
        ep.max_lead_deepen_m = R.MAX_LEAD_DEEPEN_M
        act[:, 0] = 0.0
        act[:, 10] = -0.008
        want = -0.002
        for _ in range(3):
            tcp = np.array(ep.obs["tcp_pos"], float)
            ep.act(act, 0.0)
            want -= R.MAX_LEAD_DEEPEN_M
            assert ep.env.commanded()[0][2] == pytest.approx(tcp[2] + want, abs=1e-12)
        act[:, 10] = 0.002
        tcp = np.array(ep.obs["tcp_pos"], float)
        ep.act(act, 0.0)
        assert ep.env.commanded()[0][2] == pytest.approx(tcp[2] + 0.002, abs=1e-12)
    finally:
        ep.close()
