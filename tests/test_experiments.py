"""Tests of the experiment tools: tools/stats.py (the exact McNemar test against
hand-computed values and against an enumeration of every outcome, pairing by seed, the
Wilson bounds at k = 0 and k = n in closed form), tools/experiments.py (the plan's folder
names, the per-phase aggregation by hand) and one end-to-end smoke run of the experiments
command at tiny size: 3 demonstrations at 32 px, 2-step trainings of a tiny model, 2
held-out seeds with a 1 s timeout, then a rerun that must skip everything. About 40 s on
one core. Like test_e2e, the smoke run checks that the files join, not what is learned.
"""
import importlib
import itertools
import json
import random

import pytest

from test_e2e import TINY_MODEL, run_stage

stats = importlib.import_module("tools.stats")
video = importlib.import_module("lib.video")
ex = importlib.import_module("tools.experiments")
R = importlib.import_module("04_rollout")


def records(outcomes, first_seed=0):
    """[{seed, success}] from a string of 1 (success) and 0 (failure)."""
    return [{"seed": first_seed + i, "success": ch == "1"} for i, ch in enumerate(outcomes)]


def paired(b, c, both_success=2, both_failure=1):
    """Two record lists on the same seeds with b A-only and c B-only successes."""
    a = "1" * b + "0" * c + "1" * both_success + "0" * both_failure
    bb = "0" * b + "1" * c + "1" * both_success + "0" * both_failure
    return records(a), records(bb)


# ---------------------------------------------------------------------------------------
# McNemar
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("b,c,p", [
    (0, 5, 0.0625),                  # 2 * (1/2)^5
    (5, 0, 0.0625),
    (3, 3, 1.0),                     # 2 * P(X <= 3 | n = 6) = 2 * 42/64 > 1
    (1, 9, 0.021484375),             # 2 * (1 + 10) / 1024
    (0, 1, 1.0),                     # 2 * 1/2
    (0, 0, 1.0),                     # no discordant seed: no evidence
    (2, 8, 2 * (1 + 10 + 45) / 1024),
])
def test_mcnemar_hand_computed(b, c, p):
    a, bb = paired(b, c)
    m = stats.mcnemar(a, bb)
    assert (m["b"], m["c"], m["n_paired"]) == (b, c, b + c + 3)
    assert (m["n_both_success"], m["n_both_failure"], m["n_unpaired"]) == (2, 1, 0)
    assert m["p"] == p                 # exact: integer sums, one division
    assert stats.mcnemar_p(b, c) == p


def test_mcnemar_matches_an_enumeration_of_all_outcomes():
    """Independent reference: under the null each of the n = b + c discordant seeds goes
    either way with probability 1/2; the two-sided p is the share of the 2^n outcomes at
    least as far from n/2 as the observed b."""
    for n in range(1, 11):
        far = [abs(sum(bits) - n / 2) for bits in itertools.product((0, 1), repeat=n)]
        for b in range(n + 1):
            ref = sum(d >= abs(b - n / 2) for d in far) / 2 ** n
            assert stats.mcnemar_p(b, n - b) == pytest.approx(ref, abs=1e-15), (b, n)


def test_mcnemar_pairs_by_seed_and_ignores_unpaired_seeds():
    a = [{"seed": s, "success": s % 2 == 0} for s in range(1, 7)]          # 1..6
    b = [{"seed": s, "success": True} for s in range(4, 10)]               # 4..9
    random.Random(0).shuffle(b)                                            # order is irrelevant
    m = stats.mcnemar(a, b)
    # paired seeds 4, 5, 6: A succeeds on 4 and 6, B on all three -> b = 0, c = 1 (seed 5)
    assert (m["n_paired"], m["b"], m["c"], m["n_both_success"]) == (3, 0, 1, 2)
    assert m["n_unpaired"] == 6 and m["p"] == 1.0
    with pytest.raises(ValueError, match="seed 4 appears twice"):
        stats.mcnemar(a, b + [{"seed": 4, "success": False}])
    with pytest.raises(ValueError):
        stats.mcnemar_p(-1, 2)


def test_wilson_bounds_exact_at_k_0_and_k_n():
    z2 = R.WILSON_Z ** 2
    for n in (1, 7, 200):
        r = stats.rate(records("0" * n))
        assert r["ci_low"] == 0.0 and r["ci_high"] == pytest.approx(z2 / (n + z2), abs=1e-12)
        r = stats.rate(records("1" * n))
        assert r["ci_high"] == 1.0 and r["ci_low"] == pytest.approx(n / (n + z2), abs=1e-12)
        assert (r["k"], r["n"], r["rate"]) == (n, n, 1.0)
    assert stats.rate(records("1" * 165 + "0" * 35))["ci_low"] == pytest.approx(
        R.wilson_interval(165, 200)[0])


def test_pairwise_table_over_result_folders(tmp_path, capsys):
    outcomes = {"sota": "1111111111", "ca": "1111100000", "concat": "1111111110"}
    dirs = []
    for name, o in outcomes.items():
        d = tmp_path / f"peg_{name}" / "eval"
        d.mkdir(parents=True)
        for r in records(o, 1000):
            R.append_result(str(d / "results.jsonl"),
                            dict(r, reason="success" if r["success"] else "timeout",
                                 time_s=10.0, max_force_n=1.0, steps=100))
        dirs.append(str(d))
    assert stats.main(dirs + ["--json", str(tmp_path / "pairs.json")]) == 0
    out = capsys.readouterr().out
    assert "peg_sota/eval" in out and "10/10" in out and "5/10" in out
    doc = json.load(open(tmp_path / "pairs.json"))
    assert doc["rates"]["peg_ca/eval"]["k"] == 5
    rows = {(p["label_a"], p["label_b"]): p for p in doc["pairs"]}
    assert len(rows) == 3
    p = rows[("peg_sota/eval", "peg_ca/eval")]
    assert (p["b"], p["c"], p["p"]) == (5, 0, 0.0625)
    p = rows[("peg_ca/eval", "peg_concat/eval")]
    assert (p["b"], p["c"], p["p"]) == (0, 4, 0.125)
    assert stats.main([str(tmp_path / "nowhere")]) == 2


# ---------------------------------------------------------------------------------------
# The plan and the aggregation
# ---------------------------------------------------------------------------------------
def test_plan_folder_names_match_reproduce_sh_and_cover_the_issue():
    plan = ex.build_plan()
    names = {exp: {c.key: (c.training.name("peg"), c.eval_name()) for c in conds}
             for exp, conds in plan.items()}
    assert names["fusion"] == {"sota": ("peg_sota", "eval"), "ca": ("peg_ca", "eval"),
                               "concat": ("peg_concat", "eval")}
    # reproduce.sh baselines writes these two; the experiments reuse them
    assert names["ablation"]["sota_eval_no_force"] == ("peg_sota", "eval_mask_force")
    assert names["ablation"]["sota_eval_no_image"] == ("peg_sota", "eval_mask_image")
    # masked in training and evaluated with the same mask
    vision_only = next(c for c in plan["ablation"] if c.key == "concat_vision_only")
    assert vision_only.training.mask == vision_only.eval_mask == ("force", "pose")
    assert names["ablation"]["concat_vision_only"] == ("peg_concat_mask_force_pose", "eval")
    # the paper's success rates are the peg's: another task's report shows none
    assert next(c for c in plan["fusion"] if c.key == "ca").paper_pct == 93.0
    other = ex.build_plan("erase")
    assert [c.key for c in other["fusion"]] == [c.key for c in plan["fusion"]]
    assert all(c.paper_pct is None and c.paper_k is None
               for conds in other.values() for c in conds)
    perturbs = {c.perturb for c in plan["perturbation"]}
    assert perturbs == {(), ("light",), ("distractor",), ("occlusion",),
                        ("light", "distractor", "occlusion")}
    assert ex.Condition("x", "x", ex.SOTA, perturb=("light",)).eval_name("_timeout2s") == \
        "eval_perturb_light_timeout2s"


def test_perturbation_figure_stands_condition_by_condition():
    """figure_order: the perturbation bars go clean, each perturbation alone, all of them,
    SO-TA then concat within each; one colour per fusion, one group per condition; the
    ablation keeps the plan's order, grouped by fusion, in the same colours."""
    plan = ex.build_plan()
    conds = plan["perturbation"]
    named = [(c.label, [{"seed": 0, "success": True}]) for c in conds]
    runs, styles = ex.figure_order("perturbation", conds, named)
    assert [lab for lab, _ in runs] == [
        "SO-TA, clean", "concat, clean", "SO-TA, light", "concat, light",
        "SO-TA, distractor", "concat, distractor", "SO-TA, occlusion", "concat, occlusion",
        "SO-TA, all perturbations", "concat, all perturbations"]
    assert [st["color"] for st in styles] == ["C0", "C1"] * 5
    assert [st["group"] for st in styles] == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    # a condition that did not run yet leaves no hole and no error
    runs2, styles2 = ex.figure_order("perturbation", conds, named[1:])
    assert len(runs2) == len(styles2) == 9
    # the ablation groups by fusion, its colours the same as the perturbation's
    abl = plan["ablation"]
    named = [(c.label, [{"seed": 0, "success": True}]) for c in abl]
    runs, styles = ex.figure_order("ablation", abl, named)
    assert runs == named
    assert [st["color"] for st in styles] == ["C1"] * 4 + ["C0"] * 3
    assert [st["group"] for st in styles] == ["concat"] * 4 + ["sota"] * 3
    fus = [(c.label, []) for c in plan["fusion"]]
    assert [st["color"] for st in ex.figure_order("fusion", plan["fusion"], fus)[1]] == \
        ["C0", "C2", "C1"]


def test_phase_aggregation_by_hand():
    def phase(p, frames, force, pose):
        return {"phase": p, "frames": frames, "force": {"mean": force}, "pose": {"mean": pose},
                "vision": {"mean": 1.0 - force - pose}}
    eps = [{"phases": {"approach": phase(0, 30, 0.2, 0.3), "search": phase(1, 10, 0.4, 0.4)}},
           {"phases": {"search": phase(1, 30, 0.5, 0.3), "approach": phase(0, 10, 0.4, 0.3)}},
           {"phases": {"approach": phase(0, 20, 0.3, 0.3)}}]
    agg = ex.aggregate_phases(eps)
    assert list(agg) == ["approach", "search"]                # task order, not dict order
    a = agg["approach"]
    assert (a["episodes"], a["frames"]) == (3, 60)
    assert a["force"]["mean"] == pytest.approx(0.3)            # (0.2 + 0.4 + 0.3) / 3
    assert a["force"]["sd"] == pytest.approx(0.1)              # sample sd of 0.2, 0.4, 0.3
    assert (a["force"]["min"], a["force"]["max"]) == (0.2, 0.4)
    assert a["force"]["frame_weighted_mean"] == pytest.approx((6 + 4 + 6) / 60)
    assert a["vision"]["mean"] == pytest.approx(0.4)
    s = agg["search"]
    assert s["episodes"] == 2 and s["vision"]["mean"] == pytest.approx(0.2)


# ---------------------------------------------------------------------------------------
# End to end, tiny
def test_every_training_gets_the_tasks_recipe_flags():
    """reproduce.sh passes the task's TRAIN_FLAGS on; every fusion and training mask gets
    them alike, so the conditions differ only in what the experiment varies."""
    args = ex.build_parser().parse_args(
        ["--init-encoder", "runs/peg_encoder/encoder.pt", "--freeze-encoder",
         "--feature-cache", "4", "--steps", "10"])
    runner = object.__new__(ex.Runner)
    runner.args, runner.data, runner.task, runner.runs = args, "d.npz", "peg", "runs"
    for t in ex.trainings_needed(ex.build_plan(), ex.EXPERIMENTS):
        argv = runner.train_argv(t)
        i = argv.index("--init-encoder")
        assert argv[i + 1] == "runs/peg_encoder/encoder.pt", t
        assert "--freeze-encoder" in argv and argv[argv.index("--feature-cache") + 1] == "4"
    bare = object.__new__(ex.Runner)
    bare.args, bare.data, bare.task, bare.runs = ex.build_parser().parse_args([]), "d", "peg", "r"
    argv = bare.train_argv(ex.SOTA)
    assert not {"--init-encoder", "--freeze-encoder", "--feature-cache"} & set(argv)


# ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_experiments_command_end_to_end_and_resume(tmp_path):
    data, runs = tmp_path / "data", tmp_path / "runs"
    run_stage("01_collect.py", "--task", "peg", "--episodes", "3", "--out", str(data),
              "--seed", "0", "--workers", "1", "--image-size", "32", "--no-progress")
    run_stage("02_preprocess.py", "--raw", str(data), "--out", str(data / "dataset.npz"),
              "--image-size", "32", "--val-frac", "0.34", "--quiet")
    cmd = ["tools/experiments.py", "--data", str(data / "dataset.npz"), "--runs", str(runs),
           "--episodes", "2", "--seed", "1000", "--workers", "1", "--steps", "2",
           "--batch-size", "16", "--model-json", json.dumps(TINY_MODEL), "--train-threads", "1",
           "--timeout", "1", "--n-infer", "1", "--n-sim", "200", "--quiet"]
    out = run_stage(*cmd)
    rep = runs / "experiments"
    doc = json.loads((rep / "experiments.json").read_text())
    n_cond = {"fusion": 3, "ablation": 7, "perturbation": 10}
    for exp, n in n_cond.items():
        conds = doc["experiments"][exp]["conditions"]
        assert len(conds) == n and all(c["n"] == 2 and c["k"] is not None for c in conds), exp
        assert len(doc["experiments"][exp]["pairs"]) == n * (n - 1) // 2
        assert (rep / f"{exp}.png").stat().st_size > 0
    # each evaluation ran with the mask and perturbation its condition names
    cfg = json.loads((runs / "peg_concat_mask_force_pose" / "eval_timeout1s_ninfer1" /
                      "eval_config.json").read_text())
    assert cfg["mask"] == ["force", "pose"] and cfg["perturb"] == [] and cfg["timeout_s"] == 1.0
    cfg = json.loads((runs / "peg_sota" / "eval_mask_pose_timeout1s_ninfer1" /
                      "eval_config.json").read_text())
    assert cfg["mask"] == ["pose"]
    cfg = json.loads((runs / "peg_concat" / "eval_perturb_light_distractor_occlusion_timeout1s"
                      "_ninfer1" / "eval_config.json").read_text())
    assert cfg["perturb"] == ["light", "distractor", "occlusion"] and cfg["mask"] == []
    # interpretability: the one validation episode; the three shares of a phase sum to 1
    interp = doc["interpretability"]
    assert interp["n_episodes"] == 1 and interp["asked"] == 20
    for row in interp["phases"].values():
        assert sum(row[m]["mean"] for m in ("force", "pose", "vision")) == pytest.approx(1.0)
    assert (rep / "interpretability.png").stat().st_size > 0
    assert interp["task"] == "peg" and (rep / "heatmaps.png").stat().st_size > 0
    maps = ex.phase_maps(interp["per_episode"], str(rep / "explain"))
    assert sorted(m[0] for m in maps) == sorted(interp["phases"])      # every phase
    order = [m[0] for m in maps]                                      # in task order
    assert order == [n for n in ("approach", "search", "insertion", "done") if n in order]
    assert all(rgb.shape == (32, 32, 3) and rgb.dtype.name == "uint8" for _, _, rgb, _ in maps)
    # videos: an untrained policy only fails; the replay repeats the evaluated episode
    vids = doc["videos"]
    assert {v["experiment"] for v in vids} == {"fusion", "ablation", "perturbation"}
    for v in vids:
        assert v["reproduced"] and (rep / v["file"]).stat().st_size > 0
        assert v["file"].endswith(video.video_format()[1])
    assert doc["perturbation_sheet"]["check"]["same"]
    assert (rep / "perturbation_sheet.png").stat().st_size > 0
    md = (rep / "experiments.md").read_text()
    assert "| SO-TA | `peg_sota/eval_timeout1s_ninfer1` | " in md and "165/200" in md
    assert "McNemar, 45 pairs" in md and "38.8" in md
    assert out.count(": todo") == 6 and out.count(" todo (0/2 seeds)") == 17

    # what counts as complete: the seeds, the checkpoint step and the settings
    d, seeds = str(runs / "peg_sota" / "eval_mask_pose_timeout1s_ninfer1"), [1000, 1001]
    assert ex.eval_status(d, seeds, 2, {"mask": ["pose"], "timeout_s": 1.0}) == ("complete", 2)
    assert ex.eval_status(d, seeds, 2, {"mask": []})[0] == "other settings"
    assert ex.eval_status(d, seeds, 3, {})[0] == "stale"
    assert ex.eval_status(d, seeds + [1002], 2, {}) == ("partial", 2)

    # a rerun finds everything on disk: nothing trained, evaluated or replayed
    mtimes = {p: p.stat().st_mtime for p in runs.glob("*/ckpt.pt")}
    results = {p: p.read_text() for p in runs.glob("*/*/results.jsonl")}
    out = run_stage(*cmd)
    assert out.count("complete (step 2), skipped") == 6
    assert out.count("complete (2/2 seeds), skipped") == 17
    assert out.count("exists, skipped") == len(vids)
    assert {p: p.stat().st_mtime for p in runs.glob("*/ckpt.pt")} == mtimes
    assert {p: p.read_text() for p in runs.glob("*/*/results.jsonl")} == results
