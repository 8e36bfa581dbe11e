"""Tests of the erase task (tasks/erase.py): the erase rule, the sign of the F/T normal
force, the impedance law while sliding, and the expert on fixed seeds. Physics checks
against independent references (the contact solver's normal forces, the surface's
closed-form coordinates); about 20 s on one core."""
import math

import numpy as np
import pytest

import tasks.erase as E
from lib import import_stage

C = import_stage("01_collect")


def make(seed=0, **kw):
    env = C.make_env("erase", seed, 8, **kw)
    env.render_enabled = False
    env.reset(seed)
    return env


def hold_at(env, pos, quat, steps):
    """Move the target to (pos, quat) in 0.1 s steps of at most 3 mm, then hold."""
    p0, _, g = env.commanded()
    n = max(1, int(math.ceil(np.linalg.norm(pos - p0) / 0.003)))
    for k in range(1, n + 1):
        env.step(p0 + (pos - p0) * k / n, quat, g)
    for _ in range(steps):
        env.step(pos, quat, g)


# ----------------------------------------------------------------------------- the rule
def test_erase_mask_rule():
    hx, hy, _ = E.PAD_HALF_M
    marks = np.array([[0.0, 0.0, 0.0],            # under the centre, on the face
                      [hx - 1e-4, hy - 1e-4, 0.0008],   # inside the corner, 0.8 mm off
                      [hx + 1e-4, 0.0, 0.0],      # just outside the 20 mm side
                      [0.0, hy + 1e-4, 0.0],      # just outside the 30 mm side
                      [0.0, 0.0, 0.0012],         # hovering 1.2 mm below the face
                      [0.0, 0.0, -0.0015]])       # 1.5 mm the other way
    np.testing.assert_array_equal(E.erase_mask(marks, 2.5), [1, 1, 0, 0, 0, 0])
    assert not E.erase_mask(marks, 1.9).any()     # covered and close, but not pressed


def test_hovering_erases_nothing_pressing_erases_the_covered_marks():
    env = make(0, force_limit_n=1e6)
    t = env.task
    S = t.surface
    s_c, u_c = np.median(t.marks_su, axis=0)
    quat = S.tool_quat(s_c)
    hold_at(env, S.point(s_c, u_c, 0.003), quat, 10)            # 3 mm above: no touch
    assert not t.erased.any() and t.contact_force_n() == 0.0
    assert env.task.phase() == 0
    k_n = S.normal_stiffness(s_c)
    hold_at(env, S.point(s_c, u_c, -4.0 / k_n), quat, 10)        # about 4 N into it
    assert t.contact_force_n() > E.ERASE_FORCE_N
    # independent reference: the marks whose centre lies inside the face, in the
    # surface's own (s, u), which for a pad tangent at (s_c, u_c) are the face axes
    x, _, _, _ = env.robot.tcp_pose()
    s_t, u_t, _ = S.coords(x)
    hx, hy, _ = E.PAD_HALF_M
    ds, du = t.marks_su[:, 0] - s_t, t.marks_su[:, 1] - u_t
    inside = (np.abs(ds) < hx - 3e-4) & (np.abs(du) < hy - 3e-4)
    outside = (np.abs(ds) > hx + 3e-4) | (np.abs(du) > hy + 3e-4)
    assert inside.sum() >= 3
    assert t.erased[inside].all() and not t.erased[outside].any()
    assert t.phase() == 1
    # the camera sees it: the erased marks are drawn in the erased colour
    colours = [tuple(np.round(d[7], 3)) for b in sum(t._mark_bodies, [])
               for d in env.p.getVisualShapeData(b, physicsClientId=env.cid)]
    assert colours.count(tuple(np.round(E.ERASED_RGBA, 3))) == t.erased.sum()
    assert colours.count(tuple(np.round(E.INK_RGBA, 3))) == (~t.erased).sum()
    env.close()


# ----------------------------------------------------------------------------- the sign
def test_normal_force_from_ft_is_minus_the_projection_and_equals_the_contact_force():
    env = make(1, force_limit_n=1e6)
    S = env.task.surface
    s0 = 0.01
    k_n = S.normal_stiffness(s0)
    for push_n in (2.0, 4.0):
        hold_at(env, S.point(s0, 0.0, -push_n / k_n), S.tool_quat(s0), 15)
        obs = env._obs()
        f_contact = env.task.contact_force_n()        # the contact solver's normal forces
        f_ft = E.normal_force_n(obs["wrench"], obs["tcp_quat"], S.normal(s0))
        assert f_contact > 0.7 * push_n
        assert f_ft == pytest.approx(f_contact, abs=0.1)
        R = C.quat_to_mat(obs["tcp_quat"])
        assert (R @ obs["wrench"][:3]) @ S.normal(s0) < -0.7 * push_n   # the raw projection
    env.close()


# ----------------------------------------------------------------------------- sliding
def slide_forces(absolute_damping, seed=2):
    """Slide along the arc on the TRUE surface at 3 cm/s, 48 mm forward and 48 mm back,
    at a fixed depth for 3 N and with no force loop. -> the contact normal force (N) at
    each sliding step after the start transient, with 01_collect's law (damping the
    error against v_ref) or with the textbook law that damps the absolute velocity
    (v_ref = 0), whose drag Lambda D v couples into the normal by the direction of motion."""
    env = make(seed, force_limit_n=1e6)
    S = env.task.surface
    if absolute_damping:
        law = env.robot.torques
        env.robot.torques = lambda x_d, R_d, v_ref: law(x_d, R_d, np.zeros(6))
    depth = 3.0 / S.normal_stiffness(0.0)
    hold_at(env, S.point(-0.024, 0.0, -depth), S.tool_quat(-0.024), 10)
    path = np.r_[np.arange(1, 17), np.arange(15, -1, -1)] * 0.003 - 0.024
    forces = []
    for k, s in enumerate(path):
        env.step(S.point(s, 0.0, -depth), S.tool_quat(s), env.commanded()[2])
        if k % 16 > 2:                                # after each start transient
            forces.append(env.task.contact_force_n())
    env.close()
    return np.array(forces)


@pytest.mark.slow
def test_feedforward_law_keeps_the_sliding_force_steady():
    f_ff, f_abs = slide_forces(False), slide_forces(True)
    assert f_ff.min() > E.ERASE_FORCE_N
    assert f_ff.std() < 0.3                             # measured 0.12 N (seed 2), 0.19 (seed 3)
    # absolute damping: 0.2 N one way, 5.8 N the other (std 2.6 N, seed 2)
    assert f_abs.std() > 1.5 and f_abs.max() - f_abs.min() > 4.0


def test_pressing_force_metrics_count_hover_as_zero_or_leave_it_out():
    """episode_metrics by hand on a made-up log: the erase-phase steps from the first one
    pressed above 2 N on are [2.5, 0, 3, 1, 5] N; in contact (above 0.5 N) [2.5, 3, 1, 5]."""
    t = object.__new__(E.EraseTask)           # no world: only the log and the marks
    t.erased = np.array([True, True, False, True])
    t._contact_log = [(0, 0.0), (1, 0.3), (1, 2.5), (1, 0.0), (1, 3.0), (1, 1.0), (1, 5.0),
                      (2, 0.0)]
    m = t.episode_metrics()
    assert m["marks_erased"] == 0.75 and m["erase_pressed_steps"] == 5
    assert m["erase_force_mean_n"] == pytest.approx(11.5 / 5)
    assert m["erase_in_band"] == pytest.approx(2 / 5)
    assert m["erase_contact_steps"] == 4
    assert m["erase_contact_force_mean_n"] == pytest.approx(11.5 / 4)
    assert m["erase_contact_in_band"] == pytest.approx(2 / 4)
    t._contact_log = [(1, 0.3), (1, 1.9)]     # never pressed: nothing counted
    m = t.episode_metrics()
    assert m["erase_pressed_steps"] == m["erase_contact_steps"] == 0
    assert m["erase_contact_force_mean_n"] == 0.0


# ----------------------------------------------------------------------------- expert
@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_expert_erases_everything_and_retreats(seed):
    env = C.make_env("erase", seed, 8)
    env.render_enabled = False
    arrays, meta = C.run_episode(seed=seed, env=env)
    assert meta["success"], meta["status"]
    assert meta["marks_erased"] == 1.0
    ph = arrays["phase"]
    assert np.all(np.diff(ph) >= 0) and set(ph) == {0, 1, 2, 3}
    assert 1.5 < meta["erase_force_mean_n"] < 3.5 and meta["max_force_n"] < C.FORCE_LIMIT_N
    # the expert keeps contact while it wipes: leaving the hover out changes little
    assert meta["erase_contact_force_mean_n"] >= meta["erase_force_mean_n"]
    assert meta["erase_contact_in_band"] > 0.9
    assert C.task_phases("erase") == ("approach", "erase", "retreat", "done")
    # determinism: the same seed gives the same episode
    arrays2, meta2 = C.run_episode(seed=seed, env=env)
    np.testing.assert_array_equal(arrays["tcp_pos"], arrays2["tcp_pos"])
    env.close()


def run_expert(seed, open_loop, timeout_s=20.0):
    """The erase expert on `seed`, with or without its F/T loop -> fraction erased."""
    env = make(seed, timeout_s=timeout_s)
    ex = E.EraseExpert(env.task, env._rng_expert, open_loop=open_loop)
    obs = env._obs()
    while env.status == "running":
        pos, quat, grip, _ = ex.act(obs)
        obs = env.step(pos, quat, grip)
    erased = float(env.task.erased.mean())
    env.close()
    return erased


@pytest.mark.slow
def test_touch_is_needed_open_loop_erases_fewer_marks():
    """The same expert without its F/T loop presses to the depth its surface estimate
    gives (+-4 mm in height): too light to erase, or over the 5 N limit."""
    seeds = range(5)
    closed = [run_expert(s, False) for s in seeds]
    blind = [run_expert(s, True) for s in seeds]
    assert min(closed) == 1.0
    assert np.mean(blind) < 0.8                         # measured 0.52 on seeds 0-4


@pytest.mark.slow
def test_expert_actions_pass_the_rollout_clamp_unchanged():
    """What the policy imitates must be executable: 04_rollout's clamp (5 mm and 1 deg a
    step, the task's z lead) leaves every one of the expert's targets as it is."""
    ro = import_stage("04_rollout")
    env = make(4)
    clamp = ro.Clamp.from_env(env)
    assert clamp.max_z_lead_m == env.task.max_z_lead_m
    ex = env.expert()
    obs = env._obs()
    while env.status == "running":
        pos, quat, grip, _ = ex.act(obs)
        p0, q0, g0 = env.commanded()
        clamp(pos, quat, grip, p0, q0, g0, obs["tcp_pos"])
        obs = env.step(pos, quat, grip)
    assert env.status == "success" and clamp.n_clamped == 0
    env.close()


# ----------------------------------------------------------------------------- the render
@pytest.mark.parametrize("seed", [1, 4])
def test_a_wiped_smudge_never_hides_the_ink_beside_it(seed):
    """Where a smudge overlaps a mark still inked, the ink shows (as on paper: a wiped spot
    cannot cover the ink beside it). The marks are erased one at a time, each erasure
    redrawing its group as EraseTask.after_step does, all but the outermost one. The
    reference: the last mark's pixels in the 80 px wrist frame (its segmentation) with
    the smudges drawn equal its pixels with the smudge bodies taken out of the scene.
    With ink and smudges at one height the smudges hid half the last mark on these
    seeds (10 of 20 px, 9 of 20), and at 0.3 mm apart a few pixels (17/19, 16/19)."""
    import diagnostics.erase_visibility as V
    env = C.make_env("erase", seed, 80)
    env.reset(seed)
    t = env.task
    last = int(np.argmax(np.linalg.norm(t.marks_su - t.marks_su.mean(0), axis=1)))
    for i in np.random.default_rng(seed).permutation(E.N_MARKS):
        if i != last:
            t.erased[i] = True
            t._draw_marks([i // E.MARKS_PER_BODY])
    ink = V.ink_bodies(t)
    with_smudges = int(np.isin(V.wrist_buffers(env)[0], ink).sum())
    smudges = [b for g in t._mark_bodies for b in g if b not in ink]
    for b in smudges:
        env.p.removeBody(b, physicsClientId=env.cid)
    alone = int(np.isin(V.wrist_buffers(env)[0], ink).sum())
    env.close()
    assert len(smudges) == 3 and alone >= 10   # three groups of smudges; the mark in view
    assert with_smudges == alone
