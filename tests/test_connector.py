"""Tests for tasks/connector.py: the success rule against contact physics (seated and
pressed, not one without the other; a plug on a clutter box does not count), the decoys
are visual only (a dropped box falls through a decoy and lands on a clutter box), and
the expert seats the plug on fixed seeds, deterministically. Rendering is off or at
8-16 px; the file takes about half a minute on 2 cores."""
import importlib
import math

import numpy as np
import pytest

C = importlib.import_module("01_collect")
CN = importlib.import_module("tasks.connector")


def make(seed, size=8):
    env = C.make_env("connector", seed=seed, image_size=size)
    env.render_enabled = False
    return env


def run_expert(env, until=None, max_steps=1000, hook=None):
    """Step the expert until the episode ends or until(expert) is true; hook(obs) after
    each step. -> (last obs, expert)."""
    obs = env.reset()
    ex = env.expert()
    for _ in range(max_steps):
        if env.status != "running" or (until is not None and until(ex)):
            break
        pos, quat, grip, _ = ex.act(obs)
        obs = env.step(pos, quat, grip)
        if hook is not None:
            hook(obs)
    return obs, ex


def press(env, force_n, seconds, hook=None):
    """Hold xy, set the z target f / K_z below the measured TCP (the static press of the
    impedance law), f ramping from the present lead's K_z x lead to force_n by 0.1 N a
    step (a moving target adds its damping force: 0.25 N a step read 0.5 N over K_z x
    lead), for `seconds`; returns the statuses."""
    p0, q, g = env.commanded()
    out = []
    f = C.K_Z_N_PER_M * (env.robot.tcp_pose()[0][2] - p0[2])
    for _ in range(int(round(seconds * C.CONTROL_HZ))):
        f = min(force_n, f + 0.1) if f < force_n else max(force_n, f - 0.1)
        x = env.robot.tcp_pose()[0]
        obs = env.step(np.r_[p0[:2], x[2] - f / C.K_Z_N_PER_M], q, g)
        out.append(env.status)
        if hook is not None:
            hook(obs)
        if env.status != "running":
            break
    return out


def floor_contacts(env):
    """Contact points of the plug link on the fixture that carry the press (normal along
    z; a plug side touching a wall is left out): (positions on the fixture, normal
    forces), from PyBullet's contact solver, independent of the task's bookkeeping."""
    r, t = env.robot, env.task
    cps = [c for c in env.p.getContactPoints(r.id, t.fixture_id, physicsClientId=env.cid)
           if c[3] == r.tool_link and abs(c[7][2]) > 0.9]
    return np.array([c[6] for c in cps]).reshape(-1, 3), np.array([c[9] for c in cps])


@pytest.mark.slow
def test_success_needs_the_plug_on_the_floor_pressed_in_band_for_0_3_s():
    """Seated (the solver's contact points lie on the socket floor) but pressed at 3 N:
    never a success. Pressed to 4.7 N: success exactly on the 4th consecutive step that
    holds (0.3 s after the first), not before. Pressed at 4.7 N on the wall top (not
    seated): never a success."""
    env = make(0)
    run_expert(env, until=lambda ex: ex.stage == "seat")
    assert env.status == "running"
    fz_seen = []
    assert set(press(env, 3.0, 2.0, lambda o: fz_seen.append(o["wrench"][2]))) == {"running"}
    pts, fn = floor_contacts(env)
    assert len(pts) > 0 and fn.sum() > 2.0
    np.testing.assert_allclose(pts[:, 2], env.task.floor_z, atol=1e-4)   # on the floor
    assert 2.8 < np.mean(fz_seen[-5:]) < 3.2                             # K_z x lead
    steps_in_band = []

    def note(o):
        s = env.task.seat_state()
        steps_in_band.append(s["seated"] and s["pressed"] and s["by_link"])
    statuses = press(env, 4.7, 3.0, note)
    assert statuses[-1] == "success"
    k = len(statuses) - 1
    first = k - int(round(0.3 * C.CONTROL_HZ))       # the task's rule: held for 0.3 s
    assert all(steps_in_band[first:k + 1]) and not steps_in_band[first - 1]
    assert 4.5 <= env._ft[2] <= 5.0                  # the task's band, in N
    env.close()

    # not seated: the plug held on the wall top (beside the opening) at 4.7 N
    env = make(0)
    env.reset()
    t = env.task
    p0, q, g = env.commanded()
    side = t.socket_xy + CN._rot2(t.socket_yaw, [0.0, t.half_open[1] + 0.003])
    for k in range(1, 31):
        env.step(np.r_[p0[:2] + (side - p0[:2]) * k / 30, p0[2]], q, g)
    z = p0[2]
    while env.status == "running" and env.robot.tcp_pose()[0][2] > t.top_z + 0.0005:
        z -= 0.0002
        env.step(np.r_[side, z], q, g)
    assert set(press(env, 4.7, 6.0)) == {"running"}
    pts, _ = floor_contacts(env)
    np.testing.assert_allclose(pts[:, 2], t.top_z, atol=1e-4)             # on the wall top
    assert env.task.seat_state()["pressed"] and not env.task.seat_state()["seated"]
    env.close()


@pytest.mark.slow
def test_a_plug_pressed_on_clutter_in_the_socket_does_not_count():
    """A 0.3 mm clutter shim on the socket floor: the plug sits within the 0.5 mm depth
    tolerance and the wrist reads the 4.75 N press, but the load is on the shim, not on
    the socket (contacts by link), so it never succeeds; the same seed without the shim
    does."""
    def episode(shim):
        env = make(2)
        obs = env.reset()
        t = env.task
        if shim:
            p = env.p
            half = [t.half_open[0] - 0.0002, t.half_open[1] - 0.0002, 0.00015]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=env.cid)
            t.clutter_ids.append(p.createMultiBody(0, col, -1, [*t.socket_xy, t.floor_z + half[2]],
                                                   t.socket_quat, physicsClientId=env.cid))
        ex = env.expert()
        seen = []
        while env.status == "running" and env.t < 40.0:
            pos, quat, grip, _ = ex.act(obs)
            obs = env.step(pos, quat, grip)
            if ex.stage == "seat":
                seen.append((t.seat_state(), t.robot_contacts(), obs["wrench"][2]))
        status = env.status
        env.close()
        return status, seen
    status, seen = episode(shim=True)
    assert status == "running"                               # no success in 40 s
    late = seen[-20:]
    assert all(s["seated"] and s["pressed"] and not s["by_link"] for s, _, _ in late)
    assert all(c["clutter"] > 0 for _, c, _ in late)
    status, _ = episode(shim=False)
    assert status == "success"


def test_decoys_are_visual_only_and_look_like_the_socket():
    """A box dropped onto a decoy's wall falls through it to the board; one dropped onto
    a clutter box lands on top of it. The decoys carry the socket walls' colour."""
    env = make(4)
    env.reset()
    p, cid, t = env.p, env.cid, env.task
    assert p.getCollisionShapeData(t.decoy_id, -1, physicsClientId=cid) == ()
    walls = [v[7] for v in p.getVisualShapeData(t.fixture_id, physicsClientId=cid)][1:]
    decoy = [v[7] for v in p.getVisualShapeData(t.decoy_id, physicsClientId=cid)]
    assert len(decoy) == 4 * CN.N_DECOYS and set(decoy) == set(walls)

    def drop(xy):
        half = 0.001
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[half] * 3, physicsClientId=cid)
        b = p.createMultiBody(0.002, col, -1, [*xy, t.top_z + 0.01], physicsClientId=cid)
        for _ in range(240):
            p.stepSimulation(physicsClientId=cid)
        z = p.getBasePositionAndOrientation(b, physicsClientId=cid)[0][2] - half
        p.removeBody(b, physicsClientId=cid)
        return z
    # the centre of a decoy's first wall (the decoy body sits at the world origin)
    wall_xy = np.array(p.getVisualShapeData(t.decoy_id, physicsClientId=cid)[0][5][:2])
    assert drop(wall_xy) == pytest.approx(t.floor_z, abs=2e-4)          # fell to the board
    xy, _, half, _ = t.clutter[0]
    assert drop(xy) == pytest.approx(t.floor_z + 2 * half[2], abs=2e-4)  # rests on the box
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 5])
def test_expert_seats_the_plug_on_fixed_seeds(seed):
    """Success with phases 0 -> 3 never decreasing, the filtered force under the 5 N
    limit, the plug's bottom on the socket floor (solver contacts) and inside the
    opening; the same seed gives the same episode."""
    arrays, meta = C.run_episode("connector", seed=seed, image_size=16)
    assert meta["success"], meta
    assert meta["max_force_n"] <= C.FORCE_LIMIT_N
    ph = arrays["phase"]
    assert ph[0] == 0 and ph[-1] == 3 and np.all(np.diff(ph) >= 0) and 1 in ph and 2 in ph
    assert np.linalg.norm(arrays["action_pos"][0] - arrays["tcp_pos"][0]) < 1e-3  # holds the start
    env = make(seed)
    run_expert(env)
    assert env.status == "success"
    pts, fn = floor_contacts(env)
    np.testing.assert_allclose(pts[:, 2], env.task.floor_z, atol=1e-4)
    assert np.all(np.abs(env.task.plug_in_socket_frame()[:2]) < env.task.half_open)
    again, _ = C.run_episode("connector", seed=seed, image_size=16)
    assert np.array_equal(again["tcp_pos"], arrays["tcp_pos"])
    assert np.array_equal(again["rgb"], arrays["rgb"])
    env.close()


def test_the_rollout_clamp_defaults_to_the_tasks_z_lead():
    """04_rollout's force-aware clamp takes the task's max_z_lead_m unless told: the
    connector's lets a press into the 4.5-5 N seat band through (the expert seats at about
    4.6 N, its largest lead 9.18 mm) and bounds a static press under the 5 N abort; the
    peg's stays 5 mm (2.5 N)."""
    R = importlib.import_module("04_rollout")
    for task, lead in (("connector", 0.0092), ("peg", 0.005)):
        env = C.make_env(task, seed=0, image_size=8)
        assert R.Clamp.from_env(env).max_z_lead_m == lead
        assert R.Clamp.from_env(env, {"max_z_lead_m": 0.002}).max_z_lead_m == 0.002
        with pytest.raises(R.RolloutError, match="max_z_lead"):
            R.Clamp.from_env(env, {"max_z_lead": 0.002})       # a misspelt limit is an error
        env.close()
    lead = C.task_class("connector").max_z_lead_m
    assert CN.SEAT_FORCE_BAND_N[0] < lead * C.K_Z_N_PER_M < C.FORCE_LIMIT_N


@pytest.mark.slow
def test_perturbations_are_visible_and_visual_only():
    """Distractors (loose plugs, a third decoy) and the occluding plate change the wrist
    image from the first frame on and leave the physics bit for bit as it was."""
    a, _ = C.run_episode("connector", seed=3, image_size=16, perturb=("distractor", "occlusion"))
    b, _ = C.run_episode("connector", seed=3, image_size=16)
    assert np.array_equal(a["tcp_pos"], b["tcp_pos"]) and np.array_equal(a["wrench"], b["wrench"])
    for kind in ("distractor", "occlusion"):
        env = C.make_env("connector", seed=3, image_size=32, perturb=(kind,))
        rgb = env.reset()["rgb"].astype(int)
        env.close()
        env = C.make_env("connector", seed=3, image_size=32)
        clean = env.reset()["rgb"].astype(int)
        env.close()
        assert np.abs(rgb - clean).mean() > 0.3, kind      # measured 0.57-1.35 (seeds 3, 7, 11)


def test_wrist_camera_parallax_confounds_x_with_height_not_y():
    """lib/camera's camera model is Env.wrist_view's (to 1e-6 m), and its geometry is
    the one RESULTS.md states: with the camera 8 cm off the tool axis along x, raising the
    hand moves a point below the tool in the image's x-related coordinate (v) about as much
    as an x offset of 8 cm times the height change over the depth, and leaves the
    y-related coordinate (u) alone."""
    from diagnostics import parallax as PX
    from lib.camera import camera_pose
    for task in ("connector", "peg"):
        eye_err, axis_err = PX.check_camera(task, 3)
        assert eye_err < 1e-6 and axis_err < 1e-6, (task, eye_err, axis_err)
    env = C.make_env("connector", 3, 8)
    try:
        env.reset()
        tp, tq = env.robot.tcp_pose()[:2]
        tip = env.task.tool_tip_in_hand_m
    finally:
        env.close()
    target = np.r_[tp[:2], tp[2] - 0.02]             # 2 cm straight below the TCP

    def uv(tcp, point):
        eye, Rc = camera_pose(tcp, tq, tip)
        d = Rc.T @ (point - eye)
        return np.array([d[1] / d[2], d[0] / d[2]]), d[2]

    (u0, v0), depth = uv(tp, target)
    (u_h, v_h), _ = uv(tp + [0, 0, 0.015], target)               # the hand 15 mm higher
    (u_x, v_x), _ = uv(tp, target + [0.010, 0, 0])                # the point 10 mm along x
    assert abs(u_h - u0) < 0.02 * abs(v_h - v0)                   # no y parallax
    # a 15 mm rise looks like an x offset of about 1 cm (10.9 mm here): the two are
    # of one size, so one image cannot separate them
    dx_equiv = 0.010 * (v_h - v0) / (v_x - v0)
    assert 0.008 < abs(dx_equiv) < 0.014, dx_equiv


def test_target_xyz_is_the_opening_each_task_records():
    """Task.target_xyz (what diagnostics/parallax and lib/vision_probe regress on) is the
    privileged record's target at the top of its fixture, for the two insertion tasks,
    and the seated expert ends inside the opening below it; erase has no single target."""
    for task, key in (("connector", "socket_xy"), ("peg", "hole_xy")):
        env = C.make_env(task, 4, 8)
        env.render_enabled = False
        try:
            env.reset()
            priv = env.privileged()
            s = env.task.target_xyz()
            np.testing.assert_allclose(s, np.r_[priv[key], priv["top_z"]], atol=1e-12)
            if task == "connector":
                run_expert(env)
                assert env.status == "success"
                x = env.robot.tcp_pose()[0]
                # seated: the plug's bottom below the socket's top, within the opening
                assert x[2] < s[2] and np.linalg.norm(x[:2] - s[:2]) < 1.5e-3, (x, s)
        finally:
            env.close()
    env = C.make_env("erase", 4, 8)
    try:
        env.reset()
        assert env.task.target_xyz() is None
    finally:
        env.close()
