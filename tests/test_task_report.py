"""Tests of lib/task_report.py and diagnostics/lead_trace.py: the density modes against
samples of a known two-component mixture, the expert and policy rates against counts written into the files
(Wilson bounds from 04_rollout, tested there), the erase placement bins by hand, and
clear errors for missing folders (synthetic episodes and hand-written records, no
simulation), and the lead tracer's log against one real Env.step. A few seconds."""
import importlib
import json
import os

import numpy as np
import pytest

tr = importlib.import_module("lib.task_report")
syn = importlib.import_module("synthetic")
R = importlib.import_module("04_rollout")


def test_density_modes_find_the_components_of_a_mixture():
    rng = np.random.default_rng(0)
    two = np.r_[rng.normal(15.0, 1.5, 150), rng.normal(40.0, 2.0, 100)]
    grid = np.linspace(0, 60, 601)
    modes = tr.density_modes(two, grid)
    assert len(modes) == 2
    assert abs(modes[0] - 15.0) < 1.5 and abs(modes[1] - 40.0) < 2.0
    assert len(tr.density_modes(rng.normal(20.0, 2.0, 200), grid)) == 1
    assert tr.density_modes([10.0, 11.0], grid) == []          # too few to say


def _fake_task(tmp_path, n_demo=3, outcomes="1101", task="connector", cutoff=None):
    data = tmp_path / "data"
    data.mkdir()
    steps = [120, 140, 160][:n_demo]
    for i, T in enumerate(steps):
        arrays, meta = syn.synthetic_episode(seed=i, T=T, image_size=16, task=task)
        syn.save_synthetic_episode(str(data / f"episode_{i:05d}.npz"), arrays, meta)
    (data / "summary.json").write_text(json.dumps(
        {"task": task, "attempts": n_demo + 1, "successes": n_demo}))
    ev = tmp_path / "eval"
    ev.mkdir()
    (ev / "eval_config.json").write_text(json.dumps(
        {"task": task, "fusion": "sota", "cutoff_s": cutoff}))
    for i, ch in enumerate(outcomes):
        R.append_result(str(ev / "results.jsonl"), {
            "seed": 1000 + i, "success": ch == "1", "reason": "success" if ch == "1" else "timeout",
            "time_s": 20.0 + i if ch == "1" else 100.0, "max_force_n": 3.0, "steps": 200,
            "attempts": 1 + i % 2})
    return str(data), str(ev)


def test_report_counts_and_times_come_from_the_files(tmp_path):
    data, ev = _fake_task(tmp_path, cutoff=12.0)
    rep = tr.build_report(data, [ev])
    ex = rep["expert"]
    assert (ex["successes"], ex["attempts"]) == (3, 4)
    assert ex["times_s"] == pytest.approx([12.0, 14.0, 16.0])     # steps / 10 Hz
    assert (ex["ci_low"], ex["ci_high"]) == pytest.approx(R.wilson_interval(3, 4))
    run = rep["runs"][0]
    assert run["label"] == "SO-TA, cutoff 12 s"
    assert (run["successes"], run["n"]) == (3, 4)
    assert run["times_s"] == [20.0, 21.0, 23.0]
    assert run["time"]["median_s"] == 21.0
    assert run["reasons"]["timeout"] == 1
    assert run["attempts"] == [1, 2, 2]                            # successes only
    out = tmp_path / "rep"
    assert tr.main(["--data", data, "--eval", ev, "--out", str(out)]) == 0
    assert (out / "task_report.png").stat().st_size > 10_000


def test_placement_bins_by_hand():
    recs = [{"seed": s, "success": ok, "marks_erased": m} for s, ok, m in
            [(0, True, 1.0), (1, False, 0.9), (2, True, 1.0), (3, False, 0.5), (4, False, 0.8)]]
    pl = {0: [0.1, -0.2], 1: [0.6, 0.0], 2: [-0.3, 0.7], 3: [0.95, 0.2], 4: [0.1, -1.0]}
    rows = tr.placement_table(recs, pl)
    assert [r["n"] for r in rows] == [1, 2, 2]                     # |c| bins 0-.5, .5-.8, .8-1
    assert [r["successes"] for r in rows] == [1, 1, 0]
    assert rows[2]["marks_erased_mean"] == pytest.approx(0.65)


def test_pressing_averages_the_episodes_that_pressed():
    rows = [{"erase_contact_steps": 10, "erase_contact_force_mean_n": 3.0, "erase_contact_in_band": 1.0},
            {"erase_contact_steps": 5, "erase_contact_force_mean_n": 2.0, "erase_contact_in_band": 0.5},
            {"erase_contact_steps": 0, "erase_contact_force_mean_n": 0.0, "erase_contact_in_band": 0.0},
            {"seed": 7}]                          # a record written before the statistic
    p = tr.pressing(rows)
    assert p == {"n": 2, "force_mean_n": 2.5, "in_band": 0.75}
    assert tr.pressing([{"seed": 1}]) is None


def test_missing_folders_are_one_line_errors(tmp_path, capsys):
    data, ev = _fake_task(tmp_path)
    assert tr.main(["--data", str(tmp_path / "nope"), "--eval", ev, "--out", str(tmp_path)]) == 2
    assert "--data" in capsys.readouterr().err
    assert tr.main(["--data", data, "--eval", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "--eval" in capsys.readouterr().err
    os.remove(os.path.join(ev, "eval_config.json"))
    assert tr.main(["--data", data, "--eval", ev, "--labels", "a,b", "--out", str(tmp_path)]) == 2


def test_lead_trace_logs_what_the_env_did():
    lt = importlib.import_module("diagnostics.lead_trace")
    C = importlib.import_module("01_collect")
    env = C.make_env("peg", seed=0, image_size=16)
    try:
        env.reset()
        log = lt.traced(env)
        pos, quat, g = env.commanded()
        target = pos + np.array([0.002, 0.0, 0.0])          # 2 mm sideways in free space
        obs = env.step(target, quat, g)
        assert len(log) == 1
        e = log[0]
        assert e["target"] == pytest.approx(target.tolist())
        assert e["tcp"] == obs["tcp_pos"].tolist() and e["ft"] == obs["wrench"].tolist()
        lead_x = e["target"][0] - e["tcp"][0]
        assert 0.0 < lead_x < 0.002                          # moving towards it, not there
        assert "lead x" in lt.trace_line(e) and e["status"] == "running"
        # the peg has a target point: the logged offset is the task's own, as a length
        off = env.task.target_offset_m()
        assert e["offset"] == pytest.approx(float(np.hypot(*off)))
        assert f"off {1000 * e['offset']:5.2f} mm" in lt.trace_line(e)
    finally:
        env.close()
