"""Tests for 01_collect: physics checks of the F/T sensor and the impedance loop against
independent references (PyBullet contact forces, geometry), the expert on fixed seeds,
determinism, perturbations, episode I/O and the CLI's bad-input paths. Small images
(16-32 px) keep the whole file to about a minute on 2 cores."""
import importlib
import json
import math
import os
import re

import numpy as np
import pytest

from lib import rotations as rot

C = importlib.import_module("01_collect")


def hold(env, seconds, pos=None, quat=None):
    """Step the env holding a target; returns the list of observations."""
    p0, q0, g = env.commanded()
    pos = p0 if pos is None else pos
    quat = q0 if quat is None else quat
    return [env.step(pos, quat, g) for _ in range(int(round(seconds * C.CONTROL_HZ)))]


def go(env, target, speed_mps=0.02):
    """Move the target in a straight line at speed_mps (like the expert), then hold 0.5 s."""
    p0, q0, g = env.commanded()
    n = max(1, int(math.ceil(np.linalg.norm(target - p0) / (speed_mps / C.CONTROL_HZ))))
    for k in range(1, n + 1):
        env.step(p0 + (target - p0) * k / n, q0, g)
        assert env.status == "running", env.status
    return hold(env, 0.5)[-1]


def test_the_world_steps_at_control_hz_and_ends_on_the_paper_limits():
    """One env.step is 1/CONTROL_HZ s of simulated time made of PHYSICS_HZ / CONTROL_HZ
    physics steps, with no drift of the clock; a world made with the defaults applies
    the paper's 5 N and 100 s (Sec. VII-A); the timeout ends the episode on the step
    that reaches it, not one later."""
    env = C.make_env("peg", seed=1, image_size=8)
    assert (env.force_limit_n, env.timeout_s) == (5.0, 100.0)
    obs = env.reset()
    assert obs["t"] == 0.0
    for k in range(1, 31):
        obs = env.step(*env.commanded())
        assert env._n_phys == k * C.PHYSICS_HZ // C.CONTROL_HZ
        assert obs["t"] == pytest.approx(k / C.CONTROL_HZ, abs=1e-12)
    env.close()
    env = C.make_env("peg", seed=1, image_size=8, timeout_s=0.3)
    env.reset()
    statuses = []
    for _ in range(3):
        env.step(*env.commanded())
        statuses.append(env.status)
    assert statuses == ["running", "running", "timeout"]
    env.close()


def test_rotation_functions_against_pybullet():
    import pybullet as p
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = C.quat_to_mat(q)
        np.testing.assert_allclose(R, np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3), atol=1e-12)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.0, math.pi - 0.01)
        qa = rot.quat_from_axis_angle(axis, angle)
        np.testing.assert_allclose(rot.rotvec_from_matrix(C.quat_to_mat(qa)), axis * angle, atol=1e-9)
        qb = rot.quat_multiply(qa, q)
        np.testing.assert_allclose(C.quat_to_mat(qb), C.quat_to_mat(qa) @ R, atol=1e-12)
        half = rot.slerp(q, qb, 0.5)       # halfway = half the relative rotation
        np.testing.assert_allclose(C.quat_to_mat(half), C.quat_to_mat(rot.quat_from_axis_angle(axis, angle / 2)) @ R,
                                   atol=1e-9)
    # the tool-down orientation points the hand's z axis at the floor
    np.testing.assert_allclose(C.quat_to_mat(C.down_quat(0.3))[:, 2], [0, 0, -1], atol=1e-12)


def test_ft_at_rest_after_tare():
    env = C.make_env("peg", seed=3, image_size=16)
    obs = env.reset()
    obs_list = [obs] + hold(env, 1.0)
    fmag = [np.linalg.norm(o["wrench"][:3]) for o in obs_list]
    assert max(fmag) < 0.2, max(fmag)
    # The raw (untared) reading is the tool's weight (hand + fingers + peg, about 1.1 kg),
    # so the tare removed about 10.9 N: an independent check that the tare did something.
    raw = env.robot.raw_wrench_tcp()
    assert 9.5 < np.linalg.norm(raw[:3]) < 12.5
    env.close()


def test_ft_matches_summed_contact_force_with_sign():
    """Press the peg on the flat block top through a 10 mm impedance offset along z
    (K_Z_N_PER_M x 10 mm = 5 N)."""
    env = C.make_env("peg", seed=5, image_size=16, force_limit_n=1e3)
    env.reset()
    task = env.task
    _, quat, g = env.commanded()
    c, s = math.cos(task.hole_yaw), math.sin(task.hole_yaw)
    spot = task.hole_xy + 0.030 * np.array([c, s])          # on the block top, off the hole
    go(env, np.r_[spot, task.top_z + 0.005])
    go(env, np.r_[spot, task.top_z - 0.010], speed_mps=0.002)
    obs = hold(env, 1.0)[-1]
    assert env.status == "running"
    # summed contact force ON the tool (world), from PyBullet's contact solver
    f_on_tool = np.zeros(3)
    for cp in env.p.getContactPoints(bodyA=env.robot.id, physicsClientId=env.cid):
        n_on_a = np.array(cp[7])      # contactNormalOnB points from B to A: pushes A along it
        f_on_tool += cp[9] * n_on_a + cp[10] * np.array(cp[11]) + cp[12] * np.array(cp[13])
    assert f_on_tool[2] > 3.5                     # the surface pushes the tool up, ~5 N
    R = C.quat_to_mat(obs["tcp_quat"])
    f_world = R @ obs["wrench"][:3]               # tool on environment, so minus f_on_tool
    assert obs["wrench"][2] > 0                   # documented sign: pushing reads fz > 0
    np.testing.assert_allclose(f_world, -f_on_tool, atol=0.05 * np.linalg.norm(f_on_tool))
    # ~K_z x offset: 500 N/m x 10 mm = 5 N (the contact's softness takes a little)
    expected = C.K_Z_N_PER_M * 0.010
    assert 0.75 * expected < obs["wrench"][2] < 1.1 * expected
    env.close()


def test_ft_moment_about_tcp_matches_r_cross_f():
    """A known external force at a known point of the peg: the tared, filtered wrench
    must read (-F, -(r x F)) in the TCP frame (tool on environment, about the TCP)."""
    env = C.make_env("peg", seed=6, image_size=16)
    env.reset()
    p, rob = env.p, env.robot
    pos, quat, g = env.commanded()
    R = C.quat_to_mat(quat)
    r_tcp = np.array([0.004, -0.003, -0.030])         # TCP frame: 3 cm up the peg, off axis
    F_tcp = np.array([1.5, 2.0, -3.0])                 # on the tool, TCP frame
    ft = np.zeros(6)
    tare = env._tare
    for i in range(C.PHYSICS_HZ):                      # 1 s under the same controller
        rob.apply(rob.torques(pos, R, np.zeros(6)), g)
        x, q, _, _ = rob.tcp_pose()
        Rw = C.quat_to_mat(q)
        p.applyExternalForce(rob.id, rob.tool_link, list(Rw @ F_tcp), list(x + Rw @ r_tcp),
                             p.WORLD_FRAME, physicsClientId=env.cid)
        p.stepSimulation(physicsClientId=env.cid)
        ft += env._alpha * (rob.raw_wrench_tcp() - tare - ft)
    np.testing.assert_allclose(ft[:3], -F_tcp, atol=0.03)
    # the 0.07 N m moment tilts the tool by ~1 mrad against the 60 N m/rad stiffness, which
    # moves the tool's tared weight (10.9 N at ~0.1 m) by ~1.3e-3 N m: a real effect
    np.testing.assert_allclose(ft[3:], -np.cross(r_tcp, F_tcp), atol=2.5e-3)
    env.close()


def test_impedance_step_settles():
    # a 5 cm jump in one 0.1 s step accelerates the 1.1 kg tool hard enough for the
    # wrist sensor to read > 5 N of inertia, so the safety stop is lifted here
    env = C.make_env("peg", seed=1, image_size=16, force_limit_n=1e3)
    env.reset()
    p0, q0, g = env.commanded()
    target = p0 + np.array([0.05, 0.0, 0.0])
    obs = hold(env, 2.0, target, q0)
    err_mm = [1e3 * np.linalg.norm(o["tcp_pos"] - target) for o in obs]
    ang_deg = [math.degrees(np.linalg.norm(rot.rotvec_from_matrix(
        C.quat_to_mat(q0) @ C.quat_to_mat(o["tcp_quat"]).T))) for o in obs]
    assert err_mm[-1] < 1.0 and ang_deg[-1] < 1.0, (err_mm[-1], ang_deg[-1])
    # no oscillation growth: the last half second is quieter than the one before
    assert max(err_mm[-5:]) <= max(err_mm[-10:-5]) + 1e-3
    assert max(err_mm) < 60.0                      # no overshoot beyond the step itself
    env.close()


@pytest.mark.parametrize("seed", [0, 7])
def test_expert_succeeds_with_phases_and_small_force(seed):
    arrays, meta = C.run_episode("peg", seed=seed, image_size=16)
    assert meta["success"], meta
    assert meta["max_force_n"] < C.FORCE_LIMIT_N
    ph = arrays["phase"]
    assert ph[0] == 0 and ph[-1] == 3 and np.all(np.diff(ph) >= 0)
    assert 2 in ph
    T = len(arrays["t"])
    np.testing.assert_allclose(arrays["t"], np.arange(T) / C.CONTROL_HZ, atol=1e-9)
    assert arrays["rgb"].shape == (T, 16, 16, 3) and arrays["rgb"].dtype == np.uint8
    # the first action of an episode starts from the commanded start pose
    assert np.linalg.norm(arrays["action_pos"][0] - arrays["tcp_pos"][0]) < 0.005


def test_expert_servos_on_the_hole_down_to_its_dead_band():
    """The approach closes on the hole itself (no private estimate) and stops correcting
    xy inside the visual dead band, more than the passive capture range away."""
    env = C.make_env("peg", seed=3, image_size=8)
    env.render_enabled = False
    obs = env.reset()
    ex = env.expert()
    d0 = np.linalg.norm(ex.pos[:2] - env.task.hole_xy)
    dist = []
    while env.status == "running" and ex.stage == "approach":
        pos, quat, grip, stage = ex.act(obs)
        if stage == 0:                                 # approach actions only
            dist.append(np.linalg.norm(pos[:2] - env.task.hole_xy))
        obs = env.step(pos, quat, grip)
    band = env.task.vision_deadband_m
    assert d0 > band                                   # this seed starts outside the band
    assert np.all(np.diff(dist) <= 1e-12)              # never away from the hole
    assert (1 - ex.xy_gain) * band <= dist[-1] <= band  # stopped at the band's edge
    assert dist[-1] > 1.2e-3                           # beyond passive capture: touch needed
    env.close()


def test_peg_starts_beyond_touch_range_with_the_hole_in_view():
    """The start is 20-40 mm from the hole and 5-7 cm above the block (PegTask): beyond
    the ~20 mm within which the centre of pressure still points to the opening, so
    only the image says where to go. The camera model projects the hole into the
    wrist image, and a ray test shows the peg never hides most of it."""
    import tools.bench as bench
    t = C.task_class("peg")
    for seed in range(6):
        env = C.make_env("peg", seed=seed, image_size=8)
        env.render_enabled = False
        env.reset()
        x = env.robot.tcp_pose()[0]
        d = np.linalg.norm(x[:2] - env.task.hole_xy)
        # the controller settles the start to well under a millimetre
        assert t.start_offset_m[0] - 1e-3 < d < t.start_offset_m[1] + 1e-3
        h = x[2] - env.task.top_z
        assert t.start_height_m[0] - 1e-3 < h < t.start_height_m[1] + 1e-3
        env.close()
    vis = bench.measure_hole_visibility(seeds=range(6))
    assert vis["seen_share_min"] >= 0.5 and not vis["seeds_below_half"]


def test_expert_walk_step_is_a_function_of_the_wrench():
    """Pressing on one rim, the walk moves a constant step away from the centre of
    pressure r = (-ty / fz, tx / fz) (TCP frame), and not at all with no CoP offset."""
    env = C.make_env("peg", seed=2, image_size=8)
    env.render_enabled = False
    obs = env.reset()
    ex = env.expert()
    ex.held_first, ex.stage, ex.z_contact = True, "press", obs["tcp_pos"][2]
    R = C.quat_to_mat(obs["tcp_quat"])
    for r_tcp, moves in (((0.004, 0.0), True), ((0.0, -0.005), True), ((0.0005, 0.0), False)):
        fz = 1.5
        wrench = np.array([0, 0, fz, r_tcp[1] * fz, -r_tcp[0] * fz, 0.0])
        before = ex.pos[:2].copy()
        pos, *_ = ex.act(dict(obs, wrench=wrench))
        step = pos[:2] - before
        r_world = (R @ np.r_[r_tcp, 0.0])[:2]
        if moves:
            assert np.dot(step, r_world) < 0               # away from the rim it rests on
            assert 0.9 * ex.walk_step_m < np.abs(step).max() < 1.5 * ex.walk_step_m
        else:
            np.testing.assert_allclose(step, 0.0, atol=1e-12)
    env.close()


def test_insertion_depth_is_geometric_truth():
    """Independent of the success rule: the peg tip ends below the rim by the required
    depth and laterally within the clearance (no tunnelling through the walls)."""
    env = C.make_env("peg", seed=2, image_size=16)
    _, meta = C.run_episode(seed=2, env=env)
    assert meta["success"]
    h = env.task.tip_in_hole_frame()
    assert h[2] <= -env.task.insert_depth_m
    assert np.all(np.abs(h[:2]) <= env.clearance_m / 2 + 3e-5)   # +0.03 mm soft-contact slack
    env.close()


@pytest.mark.slow
def test_same_seed_same_episode():
    a1, m1 = C.run_episode("peg", seed=4, image_size=16)
    a2, m2 = C.run_episode("peg", seed=4, image_size=16)
    for k in C.EPISODE_KEYS:
        assert np.array_equal(a1[k], a2[k]), k
    a3, _ = C.run_episode("peg", seed=5, image_size=16)
    assert not np.array_equal(a1["tcp_pos"][0], a3["tcp_pos"][0])


@pytest.mark.slow
def test_recovery_noise_kicks_the_executed_approach_target(tmp_path):
    """--recovery-noise-mm: the executed target differs from the expert's label on the
    kicked steps only (always the first move, then approach steps without contact), the
    kicked target is what the arm tracks, the expert continues from it, and exec_pos
    survives a save/load round trip. Without noise the episode has no exec_pos."""
    sigma = 0.002
    clean, _ = C.run_episode("peg", seed=4, image_size=16)
    a, m = C.run_episode("peg", seed=4, image_size=16, recovery_noise_m=sigma)
    assert "exec_pos" not in clean and m["success"]
    d = a["exec_pos"] - a["action_pos"]
    kicked = np.flatnonzero(np.any(d != 0, axis=1))
    assert kicked[0] == 1 and len(kicked) == m["recovery_kicks"] >= 2
    assert np.all(d[:, 2] == 0) and np.all(a["phase"][kicked] == 0)
    assert np.all(np.abs(d[kicked, :2]) < 5 * sigma)
    # up to the first move's label the two episodes are the same; the kick is then executed
    np.testing.assert_array_equal(a["action_pos"][:2], clean["action_pos"][:2])
    np.testing.assert_array_equal(a["tcp_pos"][:2], clean["tcp_pos"][:2])
    kick = d[1, :2]
    moved = a["tcp_pos"][4, :2] - clean["tcp_pos"][4, :2]
    assert np.dot(moved, kick) > 0.3 * np.dot(kick, kick)
    # the expert's next label starts from the kicked target, not from its own
    assert np.linalg.norm(a["action_pos"][2, :2] - a["exec_pos"][1, :2]) < \
        np.linalg.norm(a["action_pos"][2, :2] - a["action_pos"][1, :2])
    path = str(tmp_path / "episode_00000.npz")
    C.save_episode(path, a, m)
    b, _ = C.load_episode(path)
    np.testing.assert_array_equal(b["exec_pos"], a["exec_pos"])


@pytest.mark.slow
def test_search_noise_kicks_only_the_touch_search():
    """--search-noise-mm alone: kicks on search steps only (the task and the expert both
    in phase 1), never on the first move; the episode before the first contact is the
    clean one."""
    clean, _ = C.run_episode("peg", seed=6, image_size=16)
    a, m = C.run_episode("peg", seed=6, image_size=16, search_noise_m=0.0005)
    d = a["exec_pos"] - a["action_pos"]
    kicked = np.flatnonzero(np.any(d != 0, axis=1))
    assert len(kicked) == m["recovery_kicks"] >= 1 and np.all(a["phase"][kicked] == 1)
    first_contact = int(np.flatnonzero(clean["phase"] >= 1)[0])
    np.testing.assert_array_equal(a["tcp_pos"][:first_contact], clean["tcp_pos"][:first_contact])
    assert (C.recovery_kick(np.random.default_rng(0), (0.002, 0.0), 1, 1) is None
            and C.recovery_kick(np.random.default_rng(0), (0.002, 0.0), 1, 0) is not None
            and C.recovery_kick(np.random.default_rng(0), (0.002, 0.001), 5, 2) is None)


def test_reset_reproduces_scene_and_hard_push_trips_force_limit():
    env = C.make_env("peg", seed=9, image_size=16)
    o1 = env.reset()
    hole1 = env.task.hole_xy.copy()
    p0, q0, g = env.commanded()
    # a hard push: drive the peg 10 mm into the block top (15 N if it were allowed)
    c, s = math.cos(env.task.hole_yaw), math.sin(env.task.hole_yaw)
    spot = env.task.hole_xy + 0.03 * np.array([c, s])
    go(env, np.r_[spot, env.task.top_z + 0.003])
    for _ in range(30):
        env.step(np.r_[spot, env.task.top_z - 0.010], q0, g)
        if env.status != "running":
            break
    assert env.status == "force" and env.max_force_n > C.FORCE_LIMIT_N
    with pytest.raises(RuntimeError):
        env.step(p0, q0, g)
    o2 = env.reset()
    assert env.status == "running" and env.max_force_n == 0.0
    assert np.array_equal(hole1, env.task.hole_xy)
    assert np.array_equal(env.privileged()["hole_xy"], hole1)
    assert np.array_equal(o1["tcp_pos"], o2["tcp_pos"]) and np.array_equal(o1["rgb"], o2["rgb"])
    env.close()


def test_workspace_clamps_targets():
    env = C.make_env("peg", seed=0, image_size=16, force_limit_n=1e3)   # a violent jump
    env.reset()
    lo, hi = env.workspace
    _, q, g = env.commanded()
    env.step(hi + 1.0, q, g)
    assert np.array_equal(env.commanded()[0], hi)
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan, 0, 0]), q, g)
    env.close()


def _lockstep_worlds():
    return [C.make_env("peg", seed=3, image_size=16), C.make_env("peg", seed=4, image_size=16),
            C.make_env("erase", seed=1, image_size=16)]


def _expert_target(env, obs, expert, jump):
    """The expert's next target; with jump, 6 cm below the target in force instead, whose
    inertia trips the 5 N limit part-way through the control step."""
    pos, quat, g, _ = expert.act(obs)
    if jump:
        pos = env.commanded()[0] - np.array([0.0, 0.0, 0.06])
    return pos, quat, g


def _trace(o):
    return [o[k].tobytes() for k in ("rgb", "wrench", "tcp_pos", "tcp_quat")] + \
        [o["t"], o["phase"], o["gripper_pos"], o["gripper_force"]]


def test_step_envs_in_lockstep_equals_each_world_stepped_alone(monkeypatch):
    """step_envs (04_rollout's batched evaluation) runs several worlds' physics steps in
    lockstep, in groups with one impedance-law call each (groups of 2 here, so the three
    worlds make a group of two and one of one). Each world must come out bit for bit as
    when it is stepped alone with Env.step: every observation, the force log, the status
    and the physics-step count, also while one world (1) stops part-way through a control
    step on the force limit and the others go on."""
    monkeypatch.setattr(C, "LOCKSTEP_GROUP", 2)
    n_steps, jumper, jump_at = 10, 1, 6
    alone, together = _lockstep_worlds(), _lockstep_worlds()
    traces_alone = []
    for i, env in enumerate(alone):
        obs, ex, tr = env.reset(), env.expert(), []
        for k in range(n_steps):
            if env.status != "running":
                break
            obs = env.step(*_expert_target(env, obs, ex, (i, k) == (jumper, jump_at)))
            tr.append(_trace(obs))
        traces_alone.append(tr)
    obs = [env.reset() for env in together]
    experts = [env.expert() for env in together]
    traces = [[] for _ in together]
    for k in range(n_steps):
        live = [i for i, env in enumerate(together) if env.status == "running"]
        targets = [_expert_target(together[i], obs[i], experts[i], (i, k) == (jumper, jump_at))
                   for i in live]
        for i, o in zip(live, C.step_envs([together[i] for i in live], targets)):
            obs[i] = o
            traces[i].append(_trace(o))
    assert together[jumper].status == "force" and together[jumper]._n_phys % C.SUBSTEPS != 0
    assert [e.status for e in together] == [e.status for e in alone]
    assert sum(e.status == "running" for e in together) == 2
    for a, b in zip(alone, together):
        assert a._n_phys == b._n_phys and a.force_log == b.force_log
        assert a.max_force_n == b.max_force_n
    assert traces == traces_alone
    for env in alone + together:
        env.close()


def test_step_envs_checks_every_target_before_any_world_moves():
    envs = [C.make_env("peg", seed=s, image_size=8) for s in (0, 1)]
    for env in envs:
        env.reset()
    before = [(env._n_phys, env.commanded()[0]) for env in envs]
    targets = [env.commanded() for env in envs]
    targets[1] = (np.array([np.nan, 0.0, 0.0]),) + targets[1][1:]
    with pytest.raises(ValueError, match="non-finite"):
        C.step_envs(envs, targets)
    assert [(env._n_phys, env.commanded()[0].tolist()) for env in envs] == \
        [(n, c.tolist()) for n, c in before]
    for env in envs:
        env.close()


def test_the_wrist_render_leaves_out_only_arm_links_outside_its_view():
    """render_wrist hides the arm links whose boxes lie wholly outside the camera's view
    (TinyRenderer transforms every triangle, in view or not). Each frame must be the one
    drawn with every link shown: the wrist view at the start (all 8 outside), and a view
    from the side that sees the arm (its links in view stay, and hiding them all would
    change the frame); the links' colours come back after each render."""
    env = C.make_env("peg", seed=0, image_size=32)
    env.reset()
    rb = env.robot

    def drawn(view, cull):
        hidden = rb.hide_links_outside_view(*view) if cull else []
        try:
            return env._render(*view, C.CAMERA_FOV_DEG, 32, 32), hidden
        finally:
            rb.show_links(hidden)

    wrist = env.wrist_view()
    full, _ = drawn(wrist, cull=False)
    culled, hidden = drawn(wrist, cull=True)
    assert len(hidden) == 8 and np.array_equal(culled, full)
    assert np.array_equal(env.render_wrist(32), full)
    side = (np.array([0.3, -0.9, 0.6]), np.array([0.1, 0.0, 0.35]), [0.0, 0.0, 1.0])
    full, _ = drawn(side, cull=False)
    culled, hidden = drawn(side, cull=True)
    assert len(hidden) < 8 and np.array_equal(culled, full)
    for link in rb.cull_rgba:
        env.p.changeVisualShape(rb.id, link, rgbaColor=[1, 1, 1, 0], physicsClientId=env.cid)
    none, _ = drawn(side, cull=False)
    rb.show_links(list(rb.cull_rgba))
    assert not np.array_equal(none, full)
    assert np.array_equal(drawn(side, cull=False)[0], full)
    env.close()


@pytest.mark.slow
def test_perturbations_are_seeded_and_visible():
    def first_frame(perturb, seed=11):
        env = C.make_env("peg", seed=seed, image_size=32, perturb=perturb)
        rgb = env.reset()["rgb"]
        env.close()
        return rgb
    clean = first_frame(())
    for kind in C.PERTURBATIONS:
        a, b = first_frame((kind,)), first_frame((kind,))
        assert np.array_equal(a, b), kind
        assert np.abs(a.astype(int) - clean).mean() > 0.5, kind
    combo = first_frame("light,distractor,occlusion")
    assert not np.array_equal(combo, clean)
    # visual only: the physics of a perturbed episode is the clean one's, bit for bit
    a, _ = C.run_episode("peg", seed=11, image_size=16, perturb=C.PERTURBATIONS)
    b, _ = C.run_episode("peg", seed=11, image_size=16)
    assert np.array_equal(a["tcp_pos"], b["tcp_pos"]) and np.array_equal(a["wrench"], b["wrench"])
    assert not np.array_equal(a["rgb"], b["rgb"])


def test_bad_names_give_clear_errors():
    with pytest.raises(ValueError, match="peg"):
        C.make_env("nope")
    with pytest.raises(ValueError, match="occlusion"):
        C.make_env("peg", perturb=("fog",))
    with pytest.raises(SystemExit, match="valid tasks: peg"):
        C.main(["--task", "nope", "--out", "/tmp/unused"])
    with pytest.raises(SystemExit, match="light"):
        C.main(["--perturb", "fog", "--out", "/tmp/unused"])
    with pytest.raises(SystemExit):
        C.main(["--no-such-flag"])


def test_unwritable_output_folder(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(SystemExit, match="not writable"):
        C.collect("peg", 1, str(blocker / "sub"), workers=1, image_size=16, progress=False)


def test_episode_io_roundtrip_and_errors(tmp_path):
    arrays, meta = C.run_episode("peg", seed=0, image_size=16)
    path = str(tmp_path / "ep.npz")
    C.save_episode(path, arrays, meta)
    a2, m2 = C.load_episode(path)
    assert m2 == json.loads(json.dumps(meta))
    for k in C.EPISODE_KEYS:
        assert np.array_equal(arrays[k], a2[k])
    with pytest.raises(C.EpisodeError, match="no such"):
        C.load_episode(str(tmp_path / "missing.npz"))
    (tmp_path / "bad.npz").write_bytes(open(path, "rb").read()[:1000])
    with pytest.raises(C.EpisodeError, match="bad.npz"):
        C.load_episode(str(tmp_path / "bad.npz"))
    a3 = dict(arrays)
    a3.pop("wrench")
    np.savez(str(tmp_path / "nowrench.npz"), meta=np.array(json.dumps(meta)), **a3)
    with pytest.raises(C.EpisodeError, match="wrench"):
        C.load_episode(str(tmp_path / "nowrench.npz"))


@pytest.mark.slow
def test_collect_resumes_after_a_kill(tmp_path):
    out = str(tmp_path / "d")
    s1 = C.collect("peg", 2, out, seed=0, workers=1, image_size=16, progress=False)
    assert s1["episodes"] == 2 and s1["attempts"] >= 2 and os.path.exists(os.path.join(out, "contact_sheet.png"))
    for key in ("task", "episodes", "attempts", "successes", "expert_success_rate", "steps", "seconds"):
        assert key in s1
    p0, p1 = C.episode_path(out, 0), C.episode_path(out, 1)
    mtime0 = os.stat(p0).st_mtime_ns
    good1 = open(p1, "rb").read()
    # a kill mid-way: episode 1 half written under its final name is impossible with
    # atomic writes, but a leftover .tmp is possible; also simulate a corrupt file.
    open(p1 + ".tmp", "wb").write(good1[:500])
    open(p1, "wb").write(good1[:500])
    s2 = C.collect("peg", 3, out, seed=0, workers=1, image_size=16, progress=False)
    assert s2["episodes"] == 3
    assert os.stat(p0).st_mtime_ns == mtime0                 # kept, not redone
    a1, m1 = C.load_episode(p1)                               # redone, same seed, same data
    assert m1["seed"] == 1
    with np.load(p1) as z:
        assert np.array_equal(z["tcp_pos"], np.load(__import__("io").BytesIO(good1))["tcp_pos"])
    assert sorted(f for f in os.listdir(out) if f.endswith(".npz")) == \
        ["episode_00000.npz", "episode_00001.npz", "episode_00002.npz"]
    # resuming with other settings would mix two kinds of demonstration: refused, by name
    for kw, name in ((dict(image_size=24), "image_size=16"),
                     (dict(image_size=16, recovery_noise_m=0.002), "recovery_noise_m=0.0"),
                     (dict(image_size=16, perturb=("light",)), "perturb=[]")):
        with pytest.raises(SystemExit, match=re.escape(f"episode_00000.npz was collected with {name}")):
            C.collect("peg", 4, out, seed=0, workers=1, progress=False, **kw)
    assert os.stat(p0).st_mtime_ns == mtime0 and not os.path.exists(C.episode_path(out, 3))


def test_failed_attempts_counted_not_saved_unless_asked(tmp_path):
    # a 0.3 s timeout makes every attempt fail (status "timeout")
    out = str(tmp_path / "f")
    s = C.collect("peg", 1, out, workers=1, image_size=16, max_attempts=2, timeout_s=0.3,
                  progress=False)
    assert s["episodes"] == 0 and s["attempts"] == 2 and s["expert_success_rate"] == 0.0
    assert s["failure_status"]["timeout"] == 2 and s["failed_episodes"] == [0]
    assert not [f for f in os.listdir(out) if f.endswith(".npz")]
    out2 = str(tmp_path / "g")
    C.collect("peg", 1, out2, workers=1, image_size=16, max_attempts=2, timeout_s=0.3,
              keep_failures=True, progress=False)
    kept = sorted(f for f in os.listdir(out2) if f.endswith(".npz"))
    assert kept == ["failed_00000_a0.npz", "failed_00000_a1.npz"]
    a, m = C.load_episode(os.path.join(out2, kept[1]))
    assert not m["success"] and m["status"] == "timeout" and m["seed"] == C.RETRY_SEED_STRIDE


@pytest.mark.slow
def test_parallel_workers_write_the_same_episodes(tmp_path):
    out = str(tmp_path / "par")
    s = C.collect("peg", 2, out, seed=20, workers=2, image_size=16, progress=False)
    assert s["episodes"] == 2
    a, m = C.load_episode(C.episode_path(out, 1))
    ref, _ = C.run_episode("peg", seed=21, image_size=16)
    assert m["seed"] == 21
    for k in C.EPISODE_KEYS:
        assert np.array_equal(a[k], ref[k]), k


@pytest.mark.slow
def test_cli_killed_mid_run_leaves_only_whole_episodes_and_resumes(tmp_path):
    import signal
    import subprocess
    import sys
    import time
    out = str(tmp_path / "kill")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, os.path.join(root, "01_collect.py"), "--episodes", "40",
                             "--workers", "1", "--image-size", "16", "--out", out, "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not (os.path.isdir(out) and
                                               any(f.startswith("episode_") for f in os.listdir(out))):
            time.sleep(0.05)
        time.sleep(0.3)                                   # likely mid-episode or mid-write
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = sorted(f for f in os.listdir(out) if f.startswith("episode_") and f.endswith(".npz"))
    assert done, "no episode was written before the kill"
    for f in done:
        C.load_episode(os.path.join(out, f))              # every final-named file is whole
    n = len(done) + 1
    s = C.collect("peg", n, out, workers=1, image_size=16, progress=False)
    assert s["episodes"] == n and s["successes"] == n
    assert C.main(["--episodes", str(n), "--out", out, "--workers", "1", "--image-size", "16",
                   "--no-progress"]) == 0                 # nothing left to do


def test_renders_have_the_right_shape_and_show_the_scene():
    env = C.make_env("peg", seed=0, image_size=24)
    obs = env.reset()
    assert obs["rgb"].shape == (24, 24, 3) and obs["rgb"].dtype == np.uint8
    big = env.render_third_person(64, 48)
    assert big.shape == (48, 64, 3) and big.dtype == np.uint8
    # the wrist view holds the blue peg (bottom centre) and the orange block
    img = env.render_wrist(64).astype(int)
    blue = (img[..., 2] > img[..., 0] + 60).mean()
    orange = ((img[..., 0] > 150) & (img[..., 1] > 80) & (img[..., 2] < 90)).mean()
    assert blue > 0.03 and orange > 0.05, (blue, orange)
    env.close()


def test_random_bytes_episode_is_named_as_not_an_npz_file(tmp_path):
    """Issue 30, case 5: np.load calls random bytes "pickled (object) data", which
    misleads: the error now says the file is not an .npz file."""
    path = tmp_path / "episode_00000.npz"
    path.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(C.EpisodeError) as e:
        C.load_episode(str(path))
    assert str(e.value) == (f"{path}: unreadable episode file (not an .npz file: its first "
                            f"bytes are not those of a zip archive)")
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(C.EpisodeError, match=r"empty\.npz: unreadable episode file \(an empty "
                       r"file, not an \.npz file\)"):
        C.load_episode(str(tmp_path / "empty.npz"))
