"""Tests of 04_rollout: statistics against closed forms and hand-computed cases, the
clamp, the frame cache, the control loop in the 01_collect world (expert replay, safety
abort, determinism), results.jsonl resume and bad input.

Fast: tiny model (32 px, small widths), short timeouts. About a minute on 2 cores.
"""
import dataclasses
import importlib
import json
import math
import os

import numpy as np
import pytest
import torch

from lib import checkpoint as ck
from lib import eval_workers
from lib import rotations as rot
from lib import report, video
from synthetic import save_synthetic_episode, synthetic_episode

R = importlib.import_module("04_rollout")
pre = importlib.import_module("02_preprocess")
sota = importlib.import_module("sota")

IMAGE_PX = 32


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread, as each evaluation worker uses: with six people sharing two
    cores, two threads per process mostly wait on each other. Restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ---------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------
def _wilson_by_bisection(k, n, z=R.WILSON_Z):
    """Independent reference: the interval is {p : (k/n - p)^2 <= z^2 p (1-p) / n}."""
    p_hat = k / n

    def inside(p):
        return (p_hat - p) ** 2 <= z * z * p * (1 - p) / n

    def edge(a, b):  # a inside, b outside (or at the bound)
        for _ in range(200):
            m = 0.5 * (a + b)
            a, b = (m, b) if inside(m) else (a, m)
        return 0.5 * (a + b)

    lo = 0.0 if inside(0.0) or k == 0 else edge(p_hat, 0.0)
    hi = 1.0 if inside(1.0) or k == n else edge(p_hat, 1.0)
    return lo, hi


@pytest.mark.parametrize("k,n", [(165, 200), (87, 200), (199, 200), (0, 10), (10, 10), (3, 7)])
def test_wilson_matches_its_defining_inequality(k, n):
    lo, hi = R.wilson_interval(k, n)
    ref_lo, ref_hi = _wilson_by_bisection(k, n)
    assert lo == pytest.approx(ref_lo, abs=1e-9)
    assert hi == pytest.approx(ref_hi, abs=1e-9)


def test_wilson_textbook_value():
    # 0 of 10: the upper bound is z^2 / (n + z^2) in closed form.
    z = R.WILSON_Z
    assert R.wilson_interval(0, 10) == pytest.approx((0.0, z * z / (10 + z * z)))


def test_kde_single_point_is_a_gaussian_and_integrates_to_one():
    grid = np.linspace(-10, 30, 4001)
    d = report.gaussian_kde([10.0], grid, bandwidth=2.0)
    ref = np.exp(-0.5 * ((grid - 10.0) / 2.0) ** 2) / (2.0 * math.sqrt(2 * math.pi))
    np.testing.assert_allclose(d, ref, rtol=1e-12)
    x = np.random.default_rng(0).gamma(3.0, 2.0, 300)
    g = np.linspace(-20, 80, 20001)
    assert np.trapezoid(report.gaussian_kde(x, g), g) == pytest.approx(1.0, abs=1e-4)
    # Scott's rule: sigma n^(-1/5)
    assert report.kde_bandwidth(x) == pytest.approx(np.std(x, ddof=1) * 300 ** -0.2)


def test_summary_counts_and_success_only_times():
    rec = [dict(seed=i, success=s, reason=r, time_s=t, max_force_n=1.0, steps=10)
           for i, (s, r, t) in enumerate([(True, "success", 10.0), (True, "success", 20.0),
                                          (True, "success", 60.0), (False, "force", 3.0),
                                          (False, "timeout", 100.0)])]
    s = R.summarize(rec)
    assert (s["n"], s["successes"], s["success_rate"]) == (5, 3, 0.6)
    assert s["success_time_mean_s"] == pytest.approx(30.0)
    assert s["success_time_median_s"] == pytest.approx(20.0)
    assert s["reasons"] == {"success": 3, "force": 1, "timeout": 1}
    assert s["failures"] == {"force": 1, "timeout": 1}        # successes are not failures
    assert (s["ci_low"], s["ci_high"]) == pytest.approx(R.wilson_interval(3, 5))
    assert "marks_erased_mean" not in s                       # the peg has no marks
    for r, m in zip(rec, [1.0, 1.0, 1.0, 0.25, 0.5]):         # the erase task's records
        r["marks_erased"] = m
    assert R.summarize(rec)["marks_erased_mean"] == pytest.approx(0.75)


def test_z_lead_clamp_is_the_tasks():
    assert R.task_limit_m("peg", "max_z_lead_m") == R.MAX_Z_LEAD_M == 0.005
    assert R.task_limit_m("erase", "max_z_lead_m") == 0.008
    # the connector's seat needs 4.5-5 N: its lead passes a press into the band, not a 5 N one
    assert 4.5 < R.task_limit_m("connector", "max_z_lead_m") * R.C.K_Z_N_PER_M < R.C.FORCE_LIMIT_N


def test_n_action_is_the_tasks():
    """Task.n_action where a task sets one (the connector replans every 2 actions), else
    DEFAULT_N_ACTION (04_rollout --n-action defaults to it)."""
    assert R.task_n_action("peg") == R.task_n_action("erase") == R.DEFAULT_N_ACTION == 4
    assert R.task_n_action("connector") == 2


@pytest.mark.parametrize("n", [1, 7, 200])
def test_wilson_bounds_are_exact_at_none_and_all(n):
    assert R.wilson_interval(0, n)[0] == 0.0 and R.wilson_interval(n, n)[1] == 1.0
    assert 0.0 < R.wilson_interval(0, n)[1] < 1.0 and 0.0 < R.wilson_interval(n, n)[0] < 1.0


def test_plot_eval_with_no_and_all_successes(tmp_path):
    """An evaluation with 0 successes (and one with n of n) must still draw its figure."""
    none = [dict(seed=i, success=False, reason="force", time_s=2.0, max_force_n=5.1, steps=20)
            for i in range(200)]
    every = [dict(seed=i, success=True, reason="success", time_s=9.0 + i % 3, max_force_n=1.0,
                  steps=90) for i in range(40)]
    path = str(tmp_path / "eval.png")
    report.plot_eval([("none", none), ("all", every)], path)
    assert os.path.getsize(path) > 1000


# ---------------------------------------------------------------------------------------
# Cutoff-and-reset
# ---------------------------------------------------------------------------------------
def test_cutoff_selection_hand_computed():
    """19 attempts succeed at 2 s, one times out at 100 s.
    t = 1: nothing succeeds within 1 s -> 0%.
    t = 2: a failure costs 2 + 1 s reset; K failures before success ~ Geom(0.05):
           P(K=0) = 0.95, P(K<=1) = 0.9975 > 0.99, so p99 = 2 + 3 = 5 s; ~100% success.
    t = 3: the same, but a failure costs 3 + 1 s -> p99 = 6 s.
    t = 100: a failure spends the whole budget -> 95% < 99.5%, infeasible.
    Selected: t = 2 s with p99 = 5 s."""
    success = [True] * 19 + [False]
    times = [2.0] * 19 + [100.0]
    sel = R.select_cutoff(success, times, candidates=[1, 2, 3, 100], n_sim=20000)
    rows = {r["cutoff_s"]: r for r in sel["table"]}
    assert rows[1.0]["success_rate"] == 0.0 and rows[1.0]["p_s"] is None
    assert rows[2.0]["p_s"] == pytest.approx(5.0)
    assert rows[3.0]["p_s"] == pytest.approx(6.0)
    assert rows[2.0]["success_rate"] == pytest.approx(1.0, abs=1e-3)
    assert rows[100.0]["success_rate"] == pytest.approx(0.95, abs=0.01)
    assert sel["cutoff_s"] == 2.0 and sel["p_s"] == pytest.approx(5.0) and sel["feasible"]
    assert sel["no_cutoff"] == {"success_rate": 0.95, "p_s": pytest.approx(2.0)}


def test_cutoff_budget_and_tail_hand_computed():
    """Half the attempts succeed at 10 s, half time out; cutoff 10 s, reset 1 s, budget
    100 s. Total = 10 + 11 K with K ~ Geom(1/2), within budget iff K <= 8:
    success = 1 - 0.5^9. Success-only p99: P(K <= k | K <= 8) first exceeds 0.99 at k = 6
    (0.9941; k = 5 gives 0.9863), so p99 = 10 + 66 = 76 s."""
    n_sim = 40000
    tot = R.simulate_cutoff([True, False], [10.0, 100.0], 10.0, n_sim=n_sim)
    ok = ~np.isnan(tot)
    p = 1 - 0.5 ** 9
    assert ok.mean() == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / n_sim))
    assert set(np.unique(tot[ok])) <= {10.0 + 11.0 * k for k in range(9)}
    assert np.percentile(tot[ok], 99) == pytest.approx(76.0)


def test_cutoff_early_abort_costs_its_own_time():
    """A force abort at 0.5 s costs 0.5 + 1 s, not the cutoff: one failure then a 2 s
    success totals 3.5 s."""
    tot = R.simulate_cutoff([True, False], [2.0, 0.5], 5.0, n_sim=5000, seed=1)
    vals = set(np.round(np.unique(tot), 9))
    assert 2.0 in vals and 3.5 in vals and 5.0 in vals


# ---------------------------------------------------------------------------------------
# results.jsonl, summary, figures
# ---------------------------------------------------------------------------------------
def _rec(seed, success=True, t=5.0):
    return dict(seed=seed, success=success, reason="success" if success else "timeout",
                time_s=t if success else 100.0, max_force_n=2.0, steps=int(10 * t))


def test_results_resume_after_torn_write(tmp_path):
    path = str(tmp_path / "results.jsonl")
    R.append_result(path, _rec(1))
    R.append_result(path, _rec(2, False))
    with open(path, "a") as f:  # a crash mid-line
        f.write('{"seed": 3, "succ')
    recs = R.read_results(path)
    assert [r["seed"] for r in recs] == [1, 2]
    R.append_result(path, _rec(3))
    assert [r["seed"] for r in R.read_results(path)] == [1, 2, 3]
    with open(path) as f:
        assert all(json.loads(line) for line in f)


def test_results_bad_line_in_the_middle_is_an_error(tmp_path):
    path = str(tmp_path / "results.jsonl")
    with open(path, "w") as f:
        f.write(json.dumps(_rec(1)) + "\nnot json\n" + json.dumps(_rec(2)) + "\n")
    with pytest.raises(R.RolloutError, match="line 2"):
        R.read_results(path)


def test_analyze_and_compare_write_summary_and_figures(tmp_path):
    a, b = tmp_path / "run_a" / "eval", tmp_path / "run_b" / "eval"
    rng = np.random.default_rng(0)
    for d, p in ((a, 0.9), (b, 0.6)):
        os.makedirs(d)
        for s in range(40):
            R.append_result(str(d / "results.jsonl"),
                            _rec(s, bool(rng.random() < p), float(rng.gamma(3, 3))))
    R.main(["--analyze", "--out", str(a), "--n-sim", "2000", "--quiet"])
    s = json.load(open(a / "summary.json"))
    k = sum(r["success"] for r in R.read_results(str(a / "results.jsonl")))
    assert s["successes"] == k and s["n"] == 40
    assert (s["ci_low"], s["ci_high"]) == pytest.approx(R.wilson_interval(k, 40))
    cut = json.load(open(a / "cutoff.json"))
    assert cut["cutoff_s"] in [r["cutoff_s"] for r in cut["table"]]
    for f in ("eval.png", "cutoff.png"):
        assert os.path.getsize(a / f) > 10_000
    # --cutoff auto takes the selected cutoff of a single-attempt folder
    args = R.build_parser().parse_args(["--cutoff", "auto", "--cutoff-from", str(a)])
    assert R.resolve_cutoff(args) == cut["cutoff_s"]
    R.main(["--compare", str(a), str(b), "--out", str(tmp_path / "cmp")])
    table = json.load(open(tmp_path / "cmp" / "compare.json"))
    assert set(table) == {"run_a/eval", "run_b/eval"}
    assert os.path.getsize(tmp_path / "cmp" / "compare.png") > 10_000


def test_latency_table_writer(tmp_path):
    rows = [dict(n_infer=n, cached_ms=5.0 * n, cached_ms_median=5.0 * n, cached_ms_min=4.0 * n,
                 cached_hz=200.0 / n, uncached_ms=20.0 + 5 * n, uncached_ms_median=20.0 + 5 * n,
                 uncached_ms_min=19.0 + 5 * n, uncached_hz=1000 / (20.0 + 5 * n),
                 z_mae_m=1e-3 / n, cache_speedup=(20.0 + 5 * n) / (5.0 * n)) for n in range(1, 31)]
    info = dict(machine=report.machine_description(1), fusion="sota", image_size=32, data="d.npz",
                n_windows=3, control_hz=10, mask=[], ckpt="c.pt")
    text = report.write_latency(rows, info, str(tmp_path))
    assert "fits the 100 ms deadline: 20." in text
    assert "| Median / min, frame cache (ms) | 5.0 / 4.0 | 10.0 / 8.0 |" in text
    assert json.load(open(tmp_path / "latency.json"))["rows"][0]["n_infer"] == 1


# ---------------------------------------------------------------------------------------
# Clamp
# ---------------------------------------------------------------------------------------
def test_clamp_limits_step_rotation_and_box():
    lo, hi = np.array([0.3, -0.2, 0.0]), np.array([0.7, 0.2, 0.5])
    cl = R.Clamp(lo, hi, max_step_m=0.01, max_step_rad=math.radians(5), gripper_lo=0.0,
                 gripper_hi=0.08)
    prev_p = np.array([0.5, 0.0, 0.2])
    prev_q = np.array([1.0, 0.0, 0.0, 0.0])  # hand down
    rng = np.random.default_rng(0)
    for _ in range(500):
        p = prev_p + rng.normal(0, 0.1, 3)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np_, nq, ng = cl(p, q, rng.normal(0, 1), prev_p, prev_q)
        assert np.linalg.norm(np_ - prev_p) <= 0.01 + 1e-12
        assert np.all(np_ >= lo) and np.all(np_ <= hi)
        assert rot.quat_angle(nq, prev_q) <= math.radians(5) + 1e-9
        assert abs(np.linalg.norm(nq) - 1) < 1e-12 and 0.0 <= ng <= 0.08
        # a clamped rotation keeps the axis of the requested one
        want = rot.quat_multiply(q, rot.quat_conjugate(prev_q))
        got = rot.quat_multiply(nq, rot.quat_conjugate(prev_q))
        want, got = want * np.sign(want[3]), got * np.sign(got[3])
        assert np.dot(want[:3], got[:3]) / np.linalg.norm(want[:3]) / np.linalg.norm(got[:3]) \
            == pytest.approx(1.0, abs=1e-9)
        # a clamped step keeps the direction of the requested one unless the box cut it
        if np.all(np_ > lo) and np.all(np_ < hi):
            d_want, d_got = p - prev_p, np_ - prev_p
            assert np.dot(d_want, d_got) / np.linalg.norm(d_want) / np.linalg.norm(d_got) \
                == pytest.approx(1.0, abs=1e-9)
        prev_p, prev_q = np_, nq
    # inside the limits nothing changes
    p, q, g = cl(prev_p + [0.003, 0, 0], prev_q, 0.04, prev_p, prev_q)
    np.testing.assert_allclose(p, prev_p + [0.003, 0, 0])
    np.testing.assert_allclose(q, prev_q / np.linalg.norm(prev_q))
    assert g == 0.04
    # NaN targets hold the previous one
    p, q, g = cl([np.nan] * 3, [np.nan] * 4, np.nan, prev_p, prev_q, 0.03)
    np.testing.assert_allclose(p, prev_p)
    np.testing.assert_allclose(q, prev_q / np.linalg.norm(prev_q))
    assert g == 0.03


# ---------------------------------------------------------------------------------------
# A tiny policy and checkpoint
# ---------------------------------------------------------------------------------------
def tiny_config():
    return sota.Config(image_size=IMAGE_PX, resnet_width=8, d_model=32, d_att=16, n_heads=2,
                       unet_dims=(16, 32), d_step=16, N_infer=3, channels_last=False)


def fit_normalizer(seed=0):
    arrays, _ = synthetic_episode(seed, T=80, image_size=IMAGE_PX)
    force = pre.force_features(arrays["wrench"], arrays["gripper_force"])
    pose = pre.pose_features(arrays["tcp_pos"], arrays["tcp_quat"], arrays["gripper_pos"])
    act = pre.action_features(arrays["action_pos"], arrays["action_quat"], arrays["action_gripper"])
    return pre.Normalizer().fit({"force": force[1:], "pose": pose[1:], "action": act[1:]}), arrays


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = sota.Policy(cfg, fusion="sota").eval()
    normalizer, arrays = fit_normalizer()
    return policy, normalizer, arrays


def test_cached_and_uncached_frames_give_the_same_actions(tiny):
    policy, normalizer, arrays = tiny
    runs = {}
    for cached in (True, False):
        runner = R.PolicyRunner(policy, normalizer, n_infer=3, use_cache=cached)
        acts = []
        for k in range(14):  # covers the padded start (repeated frames) and a full window
            obs = {key: arrays[key][k] for key in ("rgb", "wrench", "gripper_force", "tcp_pos",
                                                   "tcp_quat", "gripper_pos")}
            runner.push(obs)
            if k in (1, 3, 9, 13):
                a, _ = runner.decide(R.decision_noise(policy.cfg, seed=7, decision=k))
                acts.append(a)
        runs[cached] = (np.stack(acts), runner.cache.n_encoded)
    # Same noise and inputs: identical up to float32 batch-1 vs batch-T_w convolution.
    np.testing.assert_allclose(runs[True][0], runs[False][0], rtol=0, atol=1e-6)
    assert runs[True][1] == 14           # each frame encoded exactly once
    assert np.ptp(runs[True][0][:, 0, 0]) > 0  # the decisions differ (the test can fail)


def test_decision_noise_is_seeded_per_decision():
    cfg = tiny_config()
    a = R.decision_noise(cfg, 5, 3)
    assert torch.equal(a, R.decision_noise(cfg, 5, 3))
    assert not torch.equal(a, R.decision_noise(cfg, 5, 4))
    assert not torch.equal(a, R.decision_noise(cfg, 6, 3))
    assert not torch.equal(a, R.decision_noise(cfg, 5, 3, attempt=1))
    assert a.shape == (1, cfg.T_h, cfg.d_action)


# ---------------------------------------------------------------------------------------
# The control loop in the 01_collect world
# ---------------------------------------------------------------------------------------
C = importlib.import_module("01_collect")
CKPT_STUB = {"task": "peg", "image_size": IMAGE_PX}


class IdentityNormalizer:
    def normalize(self, name, x):
        return x

    def unnormalize(self, name, x):
        return x


class FixedChunkPolicy:
    """A real tiny policy (encoder and fusion run), whose sampler returns a given chunk."""

    def __init__(self, policy, chunk_fn):
        self.inner, self.cfg, self.chunk_fn = policy, policy.cfg, chunk_fn
        self.n_calls = 0

    def encode_frames(self, img):
        return self.inner.encode_frames(img)

    def fuse(self, *a):
        return self.inner.fuse(*a)

    def sample(self, Z_fused, n_infer, noise=None, generator=None):
        self.n_calls += 1
        return torch.as_tensor(self.chunk_fn(noise), dtype=torch.float32)


class SpyEnv:
    """Records each (previous target, new target) that the rollout sends to env.step."""

    def __init__(self, env):
        self.env, self.sent = env, []

    def __getattr__(self, k):
        return getattr(self.env, k)

    def step(self, pos, quat, grip):
        prev = self.env.commanded()
        self.sent.append((prev, (np.array(pos), np.array(quat), float(grip))))
        return self.env.step(pos, quat, grip)


@pytest.mark.slow
def test_replayed_expert_actions_succeed_through_the_rollout_path():
    """Expert episode -> action_features -> integrate_actions + clamp -> env.step, from the
    same seed: the episode succeeds as the expert's did (checks the action encoding end
    to end and that the clamp leaves expert motions alone)."""
    for seed in range(1000, 1010):  # the first seed the expert solves
        env = C.make_env("peg", seed=seed, image_size=IMAGE_PX, timeout_s=40.0)
        obs = env.reset()
        start_pos, start_quat, _ = env.commanded()
        expert = env.expert()
        targets = []
        while env.status == "running":
            pos, quat, grip, _ = expert.act(obs)
            targets.append((pos, quat, grip))
            obs = env.step(pos, quat, grip)
        expert_status, expert_t = env.status, env.t
        env.close()
        if expert_status == "success":
            break
    assert expert_status == "success"
    act = pre.action_features(np.stack([t[0] for t in targets]), np.stack([t[1] for t in targets]),
                              np.array([t[2] for t in targets]), start_pos, start_quat)
    env = C.make_env("peg", seed=seed, image_size=IMAGE_PX, timeout_s=40.0)
    env.reset()
    clamp = R.Clamp.from_env(env)
    k = 0
    while env.status == "running":
        prev_pos, prev_quat, _ = env.commanded()
        pos, quat, grip = pre.integrate_actions(act[k:k + 1], prev_pos, prev_quat)
        pos, quat, grip = clamp(pos[0], quat[0], float(grip[0]), prev_pos, prev_quat)
        np.testing.assert_allclose(pos, targets[k][0], atol=1e-9)
        env.step(pos, quat, grip)
        k += 1
    assert env.status == "success" and env.t == pytest.approx(expert_t)
    assert clamp.n_clamped == 0
    env.close()


def test_wild_policy_never_leaves_the_clamp_limits(tiny):
    policy, normalizer, _ = tiny
    rng = np.random.default_rng(0)
    wild = FixedChunkPolicy(policy, lambda noise: rng.normal(0, 1e3, (1, 16, 10)))
    env = SpyEnv(C.make_env("peg", seed=1001, image_size=IMAGE_PX, timeout_s=2.0,
                            force_limit_n=1e9))
    r = R.rollout_episode(wild, normalizer, CKPT_STUB, 1001, n_infer=1, n_action=4,
                          timeout_s=2.0, env=env)
    lo, hi = env.workspace
    assert len(env.sent) == r["steps"] >= 15 and r["clamped"] > 0
    for (p0, q0, _), (p1, q1, g1) in env.sent:
        assert np.linalg.norm(p1 - p0) <= R.MAX_STEP_TRANSLATION_M + 1e-9
        assert rot.quat_angle(q1, q0) <= R.MAX_STEP_ROTATION_RAD + 1e-7
        assert np.all(p1 >= lo - 1e-12) and np.all(p1 <= hi + 1e-12)
        assert R.GRIPPER_RANGE_M[0] <= g1 <= R.GRIPPER_RANGE_M[1]
    env.close()


def _push_down_chunk(dz_m):
    eye6 = np.array([1.0, 0, 0, 0, 1.0, 0])  # 6D of the identity (first two columns)

    def chunk(noise):
        a = np.zeros((1, 16, 10))
        a[..., 2] = dz_m
        a[..., 3:9] = eye6
        a[..., 9] = 2 * C.PEG_RADIUS_M
        return a
    return chunk


def test_safety_abort_fires_when_the_force_threshold_is_crossed(tiny):
    """Driving the peg down at 1 cm per step into the block: the filtered force crosses
    5 N and the episode ends with reason 'force' long before the timeout. With the limit
    out of reach, the same motion runs into the timeout instead."""
    policy, _, _ = tiny
    down = FixedChunkPolicy(policy, _push_down_chunk(-0.01))
    r = R.rollout_episode(down, IdentityNormalizer(), CKPT_STUB, 1002, n_infer=1, n_action=4,
                          timeout_s=5.0, force_limit_n=C.FORCE_LIMIT_N)
    assert r["reason"] == "force" and not r["success"]
    assert r["max_force_n"] > C.FORCE_LIMIT_N and r["time_s"] < 2.0
    r2 = R.rollout_episode(down, IdentityNormalizer(), CKPT_STUB, 1002, n_infer=1, n_action=4,
                           timeout_s=1.5, force_limit_n=1e6)
    assert r2["reason"] == "timeout" and r2["max_force_n"] > C.FORCE_LIMIT_N


def test_same_seed_same_outcome(tiny):
    policy, normalizer, _ = tiny
    # force limit out of reach: an untrained policy may bump into the block
    runs = [R.rollout_episode(policy, normalizer, CKPT_STUB, s, n_infer=2, n_action=4,
                              timeout_s=2.0, force_limit_n=1e6) for s in (1003, 1003, 1004)]
    drop = ("decision_ms",)
    a, b, c = ({k: v for k, v in r.items() if k not in drop} for r in runs)
    assert a == b
    assert a["final_tcp_pos"] != c["final_tcp_pos"]
    assert a["steps"] == 20 and a["decisions"] == 5  # hold at step 0, then 19 policy steps


class NoiseKeyedSpy:
    """The tiny policy, keeping each decision's normalised actions (T_h, 10) under the
    bytes of its initial noise: decision_noise(seed, decision) names the decision, in
    whatever batch and row it was made. Also the batch size of each call."""

    def __init__(self, policy):
        self.inner, self.cfg = policy, policy.cfg
        self.actions, self.batches = {}, []

    def encode_frames(self, img):
        return self.inner.encode_frames(img)

    def fuse(self, *a):
        return self.inner.fuse(*a)

    def sample(self, Z_fused, n_infer, noise=None, generator=None):
        a = self.inner.sample(Z_fused, n_infer, noise=noise)
        self.batches.append(len(a))
        for n, x in zip(noise, a):
            self.actions[n.numpy().tobytes()] = x.numpy().copy()
        return a


@pytest.mark.slow
def test_batched_rollouts_match_one_at_a_time(tiny):
    """rollout_batch (3 slots, 6 seeds: slots refill at different steps) against
    rollout_episode seed by seed. A 0.5 N force limit makes the untrained policy's own
    accelerations abort it at steps 3-5 (the peg starts 5-7 cm above the block, out of
    reach in the 2 s), so the episodes end at different rounds.
    Same outcome per seed; the decisions agree to float32 rounding, not bit for bit:
    the batched calls (convolutions and matmuls at batch 3, the new frames of all slots
    encoded together) sum in another order than at batch 1. Measured here: max |diff|
    of the normalised actions 7e-7 at the first decisions (same observations), 9e-6 over
    all decisions (the states differ by that rounding too); bounds 10x and 100x that.
    A trained policy shows more (9e-4 with an 80 px quick checkpoint at batch 16): the
    first DDIM step divides epsilon's 1e-6 by sqrt(alpha_bar_99) = 5e-4, and this
    untrained one's x0 mostly clips to [-1, 1] there."""
    policy, normalizer, _ = tiny
    seeds = list(range(1000, 1006))
    kw = dict(n_infer=3, n_action=4, timeout_s=2.0, force_limit_n=0.5)
    one, bat = NoiseKeyedSpy(policy), NoiseKeyedSpy(policy)
    ref = {s: R.rollout_episode(one, normalizer, CKPT_STUB, s, **kw) for s in seeds}
    got = list(R.rollout_batch(bat, normalizer, CKPT_STUB, seeds, envs=3, **kw))
    assert sorted(r["seed"] for r in got) == seeds
    for r in got:
        a = ref[r["seed"]]
        for key in ("success", "reason", "steps", "decisions", "time_s", "clamped", "attempt"):
            assert r[key] == a[key], (r["seed"], key)
        np.testing.assert_allclose(r["final_tcp_pos"], a["final_tcp_pos"], rtol=0, atol=1e-5)
    assert len({r["steps"] for r in got}) >= 3, [(r["steps"], r["reason"]) for r in got]
    assert max(bat.batches) == 3 and set(one.batches) == {1}
    assert sum(bat.batches) == sum(r["decisions"] for r in got) and len(bat.batches) < len(one.batches)
    # every decision of every seed was made in both, from its own noise
    assert set(bat.actions) == set(one.actions) and len(one.actions) == sum(r["decisions"] for r in got)
    first = [R.decision_noise(policy.cfg, s, 0)[0].numpy().tobytes() for s in seeds]
    d_first = max(np.abs(bat.actions[k] - one.actions[k]).max() for k in first)
    d_all = max(np.abs(bat.actions[k] - one.actions[k]).max() for k in one.actions)
    assert d_first <= 1e-5 and d_all <= 1e-4
    # ... and the decisions differ from one another (a mix-up of rows would show)
    assert min(np.abs(one.actions[a] - one.actions[b]).max() for a, b in zip(first, first[1:])) > 1e-2


@pytest.mark.slow
def test_batched_evaluation_in_workers_matches_one_at_a_time(ckpt_path, tmp_path):
    """The CLI with --envs-per-worker 2 on 2 spawned workers (seeds split 1000, 1002 /
    1001, 1003) against --envs-per-worker 1 in this process: the same records, but for
    the time each decision took and the last digit of the rounded final TCP."""
    base = ["--ckpt", ckpt_path, "--seed", "1000", "--episodes", "4", "--timeout", "0.8",
            "--n-infer", "2", "--quiet", "--n-sim", "200", "--force-limit", "1.0"]
    R.main(base + ["--out", str(tmp_path / "one"), "--workers", "1", "--envs-per-worker", "1"])
    R.main(base + ["--out", str(tmp_path / "bat"), "--workers", "2", "--envs-per-worker", "2"])
    one, bat = (sorted(R.read_results(str(tmp_path / d / "results.jsonl")), key=lambda r: r["seed"])
                for d in ("one", "bat"))
    assert [r["seed"] for r in bat] == [1000, 1001, 1002, 1003]
    assert json.load(open(tmp_path / "bat" / "eval_config.json"))["envs_per_worker"] == 2
    for a, b in zip(one, bat):
        np.testing.assert_allclose(b.pop("final_tcp_pos"), a.pop("final_tcp_pos"), atol=1e-5)
        assert {k: v for k, v in a.items() if k != "decision_ms"} == \
            {k: v for k, v in b.items() if k != "decision_ms"}


# ---------------------------------------------------------------------------------------
# Checkpoints, the evaluation CLI, resume, bad input
# ---------------------------------------------------------------------------------------
def save_tiny_checkpoint(path, policy, normalizer, task="peg", layout=None):
    """A checkpoint in 03_train's format (the keys load_policy reads)."""
    ckpt = dict(schema_version=ck.SCHEMA_VERSION, step=0,
                config=ck.plain(dataclasses.asdict(policy.cfg)), fusion=policy.fusion,
                mask=list(policy.mask), stats=ck.plain(normalizer.to_dict()),
                feature_layout=ck.plain(layout or pre.FEATURE_LAYOUT), task=task,
                image_size=int(policy.cfg.image_size), model=policy.state_dict(), ema=None)
    torch.save(ckpt, path)
    return path


@pytest.fixture(scope="module")
def ckpt_path(tiny, tmp_path_factory):
    policy, normalizer, _ = tiny
    return save_tiny_checkpoint(str(tmp_path_factory.mktemp("ckpt") / "ckpt.pt"), policy, normalizer)


def _main_error(argv, capsys):
    with pytest.raises(SystemExit) as e:
        R.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err  # one clear line
    return err


def test_bad_checkpoints_give_one_line_errors(tiny, tmp_path, capsys):
    policy, normalizer, _ = tiny
    out = str(tmp_path / "eval")
    err = _main_error(["--ckpt", str(tmp_path / "nope.pt"), "--out", out], capsys)
    assert "nope.pt" in err
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(os.urandom(2000))
    assert "corrupt.pt" in _main_error(["--ckpt", str(bad), "--out", out], capsys)
    wipe = save_tiny_checkpoint(str(tmp_path / "wipe.pt"), policy, normalizer, task="wipe")
    assert "task 'wipe'" in _main_error(["--ckpt", wipe, "--out", out], capsys)
    layout = json.loads(json.dumps(pre.FEATURE_LAYOUT))
    layout["d_force"] = 6
    lay = save_tiny_checkpoint(str(tmp_path / "layout.pt"), policy, normalizer, layout=layout)
    assert "feature_layout" in _main_error(["--ckpt", lay, "--out", out], capsys)


def test_bad_flags_give_one_line_errors(ckpt_path, tmp_path, capsys):
    out = str(tmp_path / "eval")
    assert "--perturb" in _main_error(["--ckpt", ckpt_path, "--out", out, "--perturb", "fog"], capsys)
    assert "--mask" in _main_error(["--ckpt", ckpt_path, "--out", out, "--mask", "sound"], capsys)
    assert "not 'wipe'" in _main_error(["--ckpt", ckpt_path, "--out", out, "--task", "wipe"], capsys)
    assert "--n-action" in _main_error(["--ckpt", ckpt_path, "--out", out, "--n-action", "17"], capsys)
    assert "--cutoff" in _main_error(["--ckpt", ckpt_path, "--out", out, "--cutoff", "soon"], capsys)
    assert "--n-infer" in _main_error(["--ckpt", ckpt_path, "--out", out, "--n-infer", "0"], capsys)
    assert "--timeout" in _main_error(["--ckpt", ckpt_path, "--out", out, "--timeout", "-1"], capsys)
    assert "--data" in _main_error(["--ckpt", ckpt_path, "--out", out, "--latency"], capsys)
    assert "--data" in _main_error(["--ckpt", ckpt_path, "--out", out, "--latency", "--data",
                                    str(tmp_path / "none.npz")], capsys)
    with pytest.raises(SystemExit):  # argparse: an unknown flag is an error
        R.main(["--ckpt", ckpt_path, "--out", out, "--episode", "3"])


@pytest.mark.slow
def test_evaluation_appends_resumes_and_matches_across_workers(ckpt_path, tmp_path, monkeypatch):
    """Two seeds in-process, then two more seeds with 2 spawned workers: only the new
    seeds run, and a seed re-run in a worker process gives the same record."""
    out = str(tmp_path / "eval")
    base = ["--ckpt", ckpt_path, "--out", out, "--seed", "1000", "--timeout", "1.0",
            "--n-infer", "2", "--quiet", "--n-sim", "500", "--mask", "force"]
    R.main(base + ["--episodes", "2", "--workers", "1"])
    first = open(os.path.join(out, "results.jsonl")).read()
    assert len(first.splitlines()) == 2
    R.main(base + ["--episodes", "4", "--workers", "2"])
    recs = R.read_results(os.path.join(out, "results.jsonl"))
    assert open(os.path.join(out, "results.jsonl")).read().startswith(first)
    assert sorted(r["seed"] for r in recs) == [1000, 1001, 1002, 1003]
    s = json.load(open(os.path.join(out, "summary.json")))
    assert s["n"] == 4 and s["config"]["mask"] == ["force"]
    # a rerun does nothing new
    calls = []
    monkeypatch.setattr(eval_workers, "_worker_run", lambda seed: calls.append(seed))
    R.main(base + ["--episodes", "4", "--workers", "1"])
    assert calls == []
    # ... nor does one that reaches the same checkpoint through a linked folder
    os.symlink(os.path.dirname(os.path.abspath(ckpt_path)), str(tmp_path / "linked"))
    linked = ["--ckpt", str(tmp_path / "linked" / os.path.basename(ckpt_path))] + base[2:]
    R.main(linked + ["--episodes", "4", "--workers", "1"])
    assert calls == []
    monkeypatch.undo()
    # seed 1002 ran in a spawned worker; in this process it gives the same record
    R.main(["--ckpt", ckpt_path, "--out", str(tmp_path / "again"), "--seed", "1002",
            "--episodes", "1", "--timeout", "1.0", "--n-infer", "2", "--quiet",
            "--n-sim", "500", "--mask", "force", "--workers", "1"])
    again = R.read_results(str(tmp_path / "again" / "results.jsonl"))[0]
    drop = ("decision_ms",)
    assert {k: v for k, v in again.items() if k not in drop} == \
        {k: v for k, v in next(r for r in recs if r["seed"] == 1002).items() if k not in drop}
    # other settings into the same folder are refused
    with pytest.raises(R.RolloutError, match="other settings"):
        R.run(R.build_parser().parse_args(base[:-2] + ["--episodes", "4", "--workers", "1"]))


# ---------------------------------------------------------------------------------------
# Latency (Table III), video, the live cutoff wrapper
# ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_latency_on_validation_windows(tiny, ckpt_path, tmp_path):
    """The table's z MAE is the first-step z error of the cached decision; recomputed here
    through sota's own un-deduplicated path (Policy.encode_obs) with the same noise."""
    policy, normalizer, _ = tiny
    raw = tmp_path / "raw"
    os.makedirs(raw)
    for i in range(4):
        arrays, meta = synthetic_episode(i, T=40, image_size=IMAGE_PX)
        save_synthetic_episode(str(raw / f"episode_{i:05d}.npz"), arrays, meta)
    data = str(tmp_path / "dataset.npz")
    pre.build_dataset(str(raw), data, val_frac=0.25, seed=0, progress=False)
    ds = pre.load_dataset(data)
    rows, pairs = R.measure_latency(policy, normalizer, ds, n_infer_list=(1, 3), n_windows=3,
                                    progress=False)
    assert [r["n_infer"] for r in rows] == [1, 3] and len(pairs) == 3
    assert set(pairs) <= set(np.asarray(ds.val_pairs).tolist())
    z = pre.ACTION_NAMES.index("dtarget_z_m")
    for row in rows:
        errs = []
        for p in pairs:
            w = ds.window(p)
            frames = torch.from_numpy(np.asarray(w["frames"])).permute(0, 3, 1, 2).float()[None] / 255
            f = torch.as_tensor(normalizer.normalize("force", np.asarray(w["force"], np.float64)),
                                dtype=torch.float32)[None]
            q = torch.as_tensor(normalizer.normalize("pose", np.asarray(w["pose"], np.float64)),
                                dtype=torch.float32)[None]
            with torch.no_grad():
                Z_fused, _ = policy.encode_obs(frames, f, q)
                a = policy.sample(Z_fused, row["n_infer"], noise=R.decision_noise(policy.cfg, 0, p))
            act = normalizer.unnormalize("action", a[0].numpy().astype(np.float64))
            errs.append(abs(act[0, z] - float(w["action"][0, z])))
        assert row["z_mae_m"] == pytest.approx(np.mean(errs), rel=1e-4, abs=1e-9)
        assert row["cached_ms"] > 0 and row["uncached_ms"] > 0
    R.main(["--ckpt", ckpt_path, "--latency", "--data", data, "--latency-windows", "2",
            "--threads", "1", "--out", str(tmp_path / "lat"), "--quiet"])
    md = open(tmp_path / "lat" / "latency.md").read()
    comp = json.load(open(tmp_path / "lat" / "latency.json"))["components"]
    assert report.component_model_ms(comp, 3) == pytest.approx(
        comp["encode_frame_ms"] + comp["fuse_ms"] + comp["sample_1_ms"] + 2 * comp["ddim_step_ms"])
    assert "| N_infer | 1 | 2 | 3 | 4 | 5 | 6 | 7 | 8 | 9 | 10 |" in md and "threads" in md


def test_video_is_written(ckpt_path, tmp_path):
    import cv2
    out = tmp_path / "vid"
    R.main(["--ckpt", ckpt_path, "--out", str(out), "--seed", "1005", "--episodes", "1",
            "--timeout", "0.5", "--video", "--workers", "1", "--quiet", "--n-sim", "200"])
    cap = cv2.VideoCapture(str(out / "videos" / ("seed_01005" + video.video_format()[1])))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
        assert frame.shape == (240, 240 + 320, 3)
    steps = R.read_results(str(out / "results.jsonl"))[0]["steps"]
    assert n == steps + 1  # the reset observation, then one frame per step


def test_pinned_opencv_writes_browser_playable_vp9_webm(tmp_path):
    """The pinned opencv-python-headless opens the VP9 writer: the file is a WebM
    (Matroska's EBML magic, codec id V_VP9) that reads back frame for frame."""
    import cv2
    assert video.video_format() == ("VP90", ".webm")
    H, W = 24, 32                                 # third-person size; the wrist is H x H
    frames = [(np.full((16, 16, 3), 40 * i, np.uint8), np.full((H, W, 3), 30 * i, np.uint8))
              for i in range(4)]
    path = video.write_rollout_video(frames, str(tmp_path / "clip.mp4"), fps=10)
    assert path == str(tmp_path / "clip.webm") and os.listdir(tmp_path) == ["clip.webm"]
    data = open(path, "rb").read()
    assert data[:4] == b"\x1a\x45\xdf\xa3" and b"V_VP9" in data
    cap = cv2.VideoCapture(path)
    shapes = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        shapes.append(frame.shape)
    assert shapes == [(H, H + W, 3)] * 4


def test_cutoff_wrapper_live_restarts_until_the_budget(tiny):
    """An untrained policy never succeeds: with a 1 s cutoff, 1 s resets and a 5 s budget
    the wrapper makes attempts of 1, 1, 1 s (+1 s reset each; the third ends at 5 s)."""
    policy, normalizer, _ = tiny
    r = R.rollout_with_cutoff(policy, normalizer, CKPT_STUB, 1006, 1, 4, cutoff_s=1.0,
                              budget_s=5.0, force_limit_n=1e6)
    assert (r["success"], r["reason"], r["attempts"], r["time_s"]) == (False, "timeout", 3, 5.0)
    assert r["attempt_reasons"] == ["timeout"] * 3


def test_live_runner_sees_what_training_saw(tiny, tmp_path):
    """Train/serve skew check: feeding a recorded episode's observations one by one to the
    rollout's PolicyRunner (ObsWindow, normaliser, frame cache) gives, at step i, the
    decision that the dataset's pair ending at step i gives through sota's own path."""
    policy, normalizer, _ = tiny
    raw = tmp_path / "raw"
    os.makedirs(raw)
    arrays, meta = synthetic_episode(11, T=40, image_size=IMAGE_PX)
    save_synthetic_episode(str(raw / "episode_00000.npz"), arrays, meta)
    data = str(tmp_path / "dataset.npz")
    pre.build_dataset(str(raw), data, val_frac=0.0, seed=0, progress=False)
    ds = pre.load_dataset(data)
    by_step = {int(s): p for p, s in enumerate(np.asarray(ds.pair_step))}
    runner = R.PolicyRunner(policy, normalizer, n_infer=2, use_cache=True)
    checked = 0
    for k in range(22):
        runner.push({key: arrays[key][k] for key in ("rgb", "wrench", "gripper_force",
                                                     "tcp_pos", "tcp_quat", "gripper_pos")})
        if k not in (1, 2, 9, 21):
            continue
        noise = R.decision_noise(policy.cfg, 0, k)
        live, _ = runner.decide(noise)
        w = ds.window(by_step[k])
        frames = torch.from_numpy(np.asarray(w["frames"])).permute(0, 3, 1, 2).float()[None] / 255
        f = torch.as_tensor(normalizer.normalize("force", np.asarray(w["force"], np.float64)),
                            dtype=torch.float32)[None]
        q = torch.as_tensor(normalizer.normalize("pose", np.asarray(w["pose"], np.float64)),
                            dtype=torch.float32)[None]
        with torch.no_grad():
            Z_fused, _ = policy.encode_obs(frames, f, q)
            a = policy.sample(Z_fused, 2, noise=noise)
        ref = normalizer.unnormalize("action", a[0].numpy().astype(np.float64))
        np.testing.assert_allclose(live, ref, rtol=0, atol=1e-6)
        checked += 1
    assert checked == 4


def test_clamp_keeps_the_target_within_its_z_lead_of_the_measured_tcp():
    """The force-aware clamp: a target more than max_z_lead_m below the measured TCP is
    raised to that depth (the static press is then at most K_z x lead); above it, and
    with the clamp off (0), the target passes unchanged."""
    lo, hi = np.array([0.3, -0.3, 0.0]), np.array([0.8, 0.3, 0.4])
    tcp = np.array([0.55, 0.0, 0.035])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    cl = R.Clamp(lo, hi, max_z_lead_m=0.005)
    prev = tcp + np.array([0.0, 0.0, -0.0045])
    pos, _, _ = cl(prev + np.array([0.001, 0.0, -0.003]), q, 0.02, prev, q, 0.02, tcp)
    np.testing.assert_allclose(pos, [0.551, 0.0, tcp[2] - 0.005], atol=1e-12)
    assert cl.n_clamped == 1
    ok = prev + np.array([0.0, 0.0, 0.0004])
    pos, _, _ = cl(ok, q, 0.02, prev, q, 0.02, tcp)
    np.testing.assert_allclose(pos, ok, atol=1e-12)
    assert cl.n_clamped == 1
    off = R.Clamp(lo, hi, max_z_lead_m=0.0)
    deep = prev + np.array([0.0, 0.0, -0.003])
    np.testing.assert_allclose(off(deep, q, 0.02, prev, q, 0.02, tcp)[0], deep, atol=1e-12)
    assert R.MAX_Z_LEAD_M * R.C.K_Z_N_PER_M <= 0.5 * R.C.FORCE_LIMIT_N + 1e-9   # 2.5 N


def test_clamp_bounds_the_lateral_lead_only_in_contact():
    """The lateral-lead clamp: in contact (|f| > CONTACT_FORCE_N) a target more than
    max_xy_lead_m from the measured TCP in xy is pulled back along the lead to that
    distance, z untouched; in free air, without a wrench, or with the clamp off, it
    passes unchanged."""
    lo, hi = np.array([0.3, -0.3, 0.0]), np.array([0.8, 0.3, 0.4])
    tcp = np.array([0.55, 0.0, 0.035])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    prev = tcp + np.array([0.0004, 0.0, -0.002])
    want = prev + np.array([0.0016, 0.0012, -0.001])          # lead (2.0, 1.2) mm
    pressed = np.array([0.2, -0.1, 2.0, 0.0, 0.0, 0.0])
    cl = R.Clamp(lo, hi, max_z_lead_m=0.005, max_xy_lead_m=0.0006)
    pos, _, _ = cl(want, q, 0.02, prev, q, 0.02, tcp, pressed)
    lead = np.array([0.002, 0.0012])
    np.testing.assert_allclose(pos[:2], tcp[:2] + lead / np.linalg.norm(lead) * 0.0006, atol=1e-12)
    assert pos[2] == want[2] and cl.n_clamped == 1
    air = np.array([0.01, 0.0, 0.3, 0.0, 0.0, 0.0])
    for w, c in ((air, cl), (None, cl), (pressed, R.Clamp(lo, hi, max_z_lead_m=0.005))):
        np.testing.assert_allclose(c(want, q, 0.02, prev, q, 0.02, tcp, w)[0], want, atol=1e-12)
    assert R.task_limit_m("peg", "max_xy_lead_m") == 0.0006 and R.task_limit_m("erase", "max_xy_lead_m") == 0.0
    assert R.task_limit_m("connector", "max_xy_lead_m") == 0.0006


def test_clamp_bounds_the_step_down_only_in_contact():
    """The press-step clamp: in contact (|f| > CONTACT_FORCE_N) a target more than
    max_press_step_m below the previous target is raised to that depth, x and y
    untouched, and with a blocked TCP the static press then grows by at most K_z times
    it a step; a step up, a step in free air, without a wrench, or with the clamp off
    passes unchanged."""
    lo, hi = np.array([0.3, -0.3, 0.0]), np.array([0.8, 0.3, 0.4])
    tcp = np.array([0.55, 0.0, 0.035])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    prev = tcp + np.array([0.0, 0.0, -0.006])                 # 6 mm lead: 3 N
    want = prev + np.array([0.0002, -0.0001, -0.0008])        # 0.8 mm deeper: 0.4 N more
    pressed = np.array([0.1, 0.0, 3.0, 0.0, 0.0, 0.0])
    cl = R.Clamp(lo, hi, max_z_lead_m=0.0092, max_press_step_m=0.0003)
    pos, _, _ = cl(want, q, 0.02, prev, q, 0.02, tcp, pressed)
    np.testing.assert_allclose(pos, [want[0], want[1], prev[2] - 0.0003], atol=1e-12)
    press_n = (tcp[2] - pos[2]) * R.C.K_Z_N_PER_M
    assert abs(press_n - (0.006 + 0.0003) * R.C.K_Z_N_PER_M) < 1e-9 and cl.n_clamped == 1
    up = prev + np.array([0.0, 0.0, 0.0008])
    air = np.array([0.01, 0.0, 0.3, 0.0, 0.0, 0.0])
    for w, c, x in ((pressed, cl, up), (air, cl, want), (None, cl, want),
                    (pressed, R.Clamp(lo, hi, max_z_lead_m=0.0092), want)):
        np.testing.assert_allclose(c(x, q, 0.02, prev, q, 0.02, tcp, w)[0], x, atol=1e-12)
    assert R.task_limit_m("erase", "max_press_step_m") == 0.0
    assert R.task_limit_m("connector", "max_press_step_m") == 0.0003


def test_clamp_ceiling_is_the_start_height_plus_max_rise():
    """The z ceiling (Task.max_rise_m): once an episode starts with the TCP at z0, no
    target goes above z0 + max_rise_m, whatever the policy asks; below it, and with the
    ceiling off (inf), targets pass unchanged. A new episode sets a new ceiling."""
    lo, hi = np.array([0.3, -0.3, 0.0]), np.array([0.8, 0.3, 0.4])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    start = np.array([0.55, 0.0, 0.140])
    cl = R.Clamp(lo, hi, max_z_lead_m=0.0, max_rise_m=0.0)
    cl.start_episode(start)
    prev = start + np.array([0.0, 0.0, -0.002])
    up = prev + np.array([0.001, 0.0, 0.004])                 # 2 mm above the start
    pos, _, _ = cl(up, q, 0.02, prev, q, 0.02)
    np.testing.assert_allclose(pos, [up[0], up[1], start[2]], atol=1e-15)
    assert cl.n_clamped == 1
    down = prev + np.array([0.0, 0.001, -0.003])
    np.testing.assert_allclose(cl(down, q, 0.02, prev, q, 0.02)[0], down, atol=1e-15)
    cl.start_episode(start + np.array([0.0, 0.0, 0.010]))      # the next attempt's start
    np.testing.assert_allclose(cl(up, q, 0.02, prev, q, 0.02)[0], up, atol=1e-15)
    off = R.Clamp(lo, hi, max_z_lead_m=0.0)                    # default: no ceiling
    off.start_episode(start)
    np.testing.assert_allclose(off(up, q, 0.02, prev, q, 0.02)[0], up, atol=1e-15)
    assert R.task_limit_m("erase", "max_rise_m") == -0.005
    assert R.task_limit_m("peg", "max_rise_m") == R.task_limit_m("connector", "max_rise_m") == math.inf


# ---------------------------------------------------------------------------------------
# Issue 30: --out under a file; an evaluation folder never mixes two checkpoints
# ---------------------------------------------------------------------------------------
def test_out_under_a_file_is_one_line_and_writes_nothing(ckpt_path, tmp_path, capsys):
    """--out some_file/eval was a NotADirectoryError after the checkpoint loaded; now one
    line naming --out, for an evaluation, --compare and --latency alike."""
    blocker = tmp_path / "a_file"
    blocker.write_bytes(b"keep me")
    out = str(blocker / "eval")
    for extra in (["--ckpt", ckpt_path], ["--compare", str(tmp_path)],
                  ["--latency", "--ckpt", ckpt_path, "--data", str(tmp_path / "d.npz")]):
        err = _main_error(extra + ["--out", out], capsys)
        assert err == f"error: --out {out}: {blocker} is a file, not a folder"
    assert blocker.read_bytes() == b"keep me" and os.listdir(tmp_path) == ["a_file"]


@pytest.mark.slow
def test_evaluation_folder_refuses_another_checkpoint_under_the_same_path(tiny, tmp_path,
                                                                          monkeypatch, capsys):
    """A checkpoint replaced under the same path (same step, other weights) must not add
    its episodes to the first one's results; a folder written before the weights were
    recorded still resumes."""
    policy, normalizer, _ = tiny
    run = tmp_path / "run"
    os.makedirs(run)
    ckpt = save_tiny_checkpoint(str(run / "ckpt.pt"), policy, normalizer)
    out = str(tmp_path / "eval")
    monkeypatch.setattr(eval_workers, "_worker_run", lambda seed: _rec(seed))   # no simulation
    argv = ["--ckpt", ckpt, "--out", out, "--episodes", "2", "--workers", "1", "--quiet",
            "--n-sim", "200"]
    R.main(argv)
    before = {f: open(os.path.join(out, f), "rb").read() for f in os.listdir(out)}
    torch.manual_seed(1)
    other = sota.Policy(policy.cfg, fusion="sota").eval()
    save_tiny_checkpoint(ckpt, other, normalizer)                     # retrained, same step
    err = _main_error(argv[:5] + ["4"] + argv[6:], capsys)
    assert err == (f"error: {out}: holds results of other weights saved under --ckpt "
                   f"{os.path.abspath(ckpt)} (ckpt_weights differ: the checkpoint was "
                   f"replaced); use another --out or delete it")
    assert {f: open(os.path.join(out, f), "rb").read() for f in os.listdir(out)} == before
    cfg = json.load(open(os.path.join(out, "eval_config.json")))
    assert cfg["ckpt_weights"] == ck.weights_digest({"model": policy.state_dict(), "ema": None})
    # a folder from before the weights were recorded: resumed, and recorded from now on
    del cfg["ckpt_weights"]
    with open(os.path.join(out, "eval_config.json"), "w") as f:
        json.dump(cfg, f)
    R.main(argv[:5] + ["3"] + argv[6:])
    assert len(R.read_results(os.path.join(out, "results.jsonl"))) == 3
    assert json.load(open(os.path.join(out, "eval_config.json")))["ckpt_weights"] == \
        ck.weights_digest(torch.load(ckpt, weights_only=True))


def test_a_worker_that_reads_other_weights_refuses_to_run(ckpt_path, monkeypatch):
    """A checkpoint replaced between run()'s check and a worker's own load (a run still
    training into the same path) must not add that worker's episodes to the folder."""
    settings = {"ckpt": ckpt_path, "task": "peg", "extra_mask": [], "ckpt_weights": "0" * 32}
    monkeypatch.setattr(eval_workers, "_W", {})
    eval_workers._worker_init(settings)
    with pytest.raises(R.RolloutError, match="replaced while the evaluation started"):
        eval_workers._worker_run(1000)
    with pytest.raises(R.RolloutError, match="replaced while the evaluation started"):
        next(eval_workers._worker_run_batch([1000], 1))


@pytest.mark.slow
def test_an_evaluation_worker_ends_when_its_parent_is_killed(tmp_path):
    """_exit_with_parent: a spawned worker whose main process is SIGKILLed (no clean-up
    runs) ends by itself instead of simulating on for nobody."""
    import signal
    import subprocess
    import sys
    import time
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    pid_file = tmp_path / "child.pid"
    # the parent: spawns a child that runs the watchdog and then sleeps for a minute
    code = (
        "import importlib, multiprocessing as mp, os, sys, time\n"
        f"sys.path.insert(0, {root!r})\n"
        "def child(path):\n"
        "    import threading\n"
        "    W = importlib.import_module('lib.eval_workers')\n"
        "    threading.Thread(target=W._exit_with_parent, args=(os.getppid(), 0.05), daemon=True).start()\n"
        "    open(path, 'w').write(str(os.getpid()))\n"
        "    time.sleep(60)\n"
        "if __name__ == '__main__':\n"
        f"    p = mp.get_context('spawn').Process(target=child, args=({str(pid_file)!r},))\n"
        "    p.start()\n"
        "    time.sleep(60)\n")
    script = tmp_path / "parent.py"       # a file: spawn re-imports the child function from it
    script.write_text(code)
    parent = subprocess.Popen([sys.executable, str(script)], cwd=root)
    try:
        t0 = time.time()
        while not (pid_file.exists() and pid_file.read_text()) and time.time() - t0 < 60:
            assert parent.poll() is None, "the parent process failed to start its worker"
            time.sleep(0.05)
        child = int(pid_file.read_text())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        t0 = time.time()
        alive = True
        while alive and time.time() - t0 < 10:
            try:
                os.kill(child, 0)
                # a zombie has ended; only the reaper is missing
                alive = "zombie" not in open(f"/proc/{child}/status").read()
            except (ProcessLookupError, FileNotFoundError):
                alive = False
            time.sleep(0.05)
        assert not alive, "the worker outlived its killed parent by 10 s"
    finally:
        if parent.poll() is None:
            parent.kill()


def test_evaluation_defaults_to_the_tasks_n_action():
    """04_rollout's --n-action, not given, resolves to the checkpoint task's Task.n_action
    (recorded in eval_config.json); given, it is kept."""
    import sota
    from lib import eval_cli
    cfg = sota.PRESETS["quick"]
    for task, given, expect in (("connector", None, 2), ("peg", None, 4), ("connector", 3, 3)):
        argv = ["--ckpt", "x.pt"] + ([] if given is None else ["--n-action", str(given)])
        args = eval_cli.build_parser().parse_args(argv)
        ckpt = {"task": task, "model": {"w": torch.zeros(1)}}   # weights only for the digest
        settings, _ = eval_cli.eval_settings(args, ckpt, cfg, (), [], [])
        assert settings["n_action"] == expect == args.n_action


def test_evaluation_defaults_to_the_tasks_press_step():
    """04_rollout's --max-press-step, not given, resolves to the task's
    Task.max_press_step_m (the connector's 0.3 mm, off elsewhere); given, it is kept; a
    negative one is an error naming the flag."""
    import sota
    from lib import eval_cli
    cfg = sota.PRESETS["quick"]
    ckpt = {"model": {"w": torch.zeros(1)}}
    for task, given, expect in (("connector", None, 0.0003), ("peg", None, 0.0), ("connector", "0", 0.0)):
        argv = ["--ckpt", "x.pt"] + ([] if given is None else ["--max-press-step", given])
        settings, _ = eval_cli.eval_settings(eval_cli.build_parser().parse_args(argv),
                                             dict(ckpt, task=task), cfg, (), [], [])
        assert settings["max_press_step_m"] == expect
    args = eval_cli.build_parser().parse_args(["--ckpt", "x.pt", "--max-press-step", "-0.001"])
    with pytest.raises(R.RolloutError, match="--max-press-step"):
        eval_cli.eval_settings(args, dict(ckpt, task="connector"), cfg, (), [], [])
