"""diagnostics/perturb_ends.py: the look-alike block the peg's distractor places, and the
distances of an evaluation's final TCP to it and to the hole, against the scene itself."""
import importlib.util
import json
import os

import numpy as np
import pybullet
import pytest

from lib import import_stage

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
spec = importlib.util.spec_from_file_location("perturb_ends",
                                              os.path.join(ROOT, "diagnostics", "perturb_ends.py"))
pe = importlib.util.module_from_spec(spec)
spec.loader.exec_module(pe)
C = import_stage("01_collect")


def test_the_distractor_records_the_decoy_block_where_its_body_is():
    """One look-alike block, 11-13 cm from the hole (tasks/peg.py), and a visual-only body
    stands at exactly that xy in the simulation; without the distractor, none."""
    env = C.make_env(task="peg", seed=1000, perturb=("distractor",))
    env.render_enabled = False
    try:
        env.reset()
        (d,) = env.task.decoy_xy
        assert 0.11 <= np.linalg.norm(d - env.task.hole_xy) <= 0.13
        cid = env.task.cid
        xy = [np.array(pybullet.getBasePositionAndOrientation(
            pybullet.getBodyUniqueId(i, physicsClientId=cid), physicsClientId=cid)[0][:2])
            for i in range(pybullet.getNumBodies(physicsClientId=cid))]
        assert min(np.linalg.norm(q - d) for q in xy) < 1e-9
    finally:
        env.close()
    target, decoys = pe.scene_targets("peg", 1000, ())
    assert decoys == [] and np.allclose(target, env.task.hole_xy)


def test_ends_measures_to_the_hole_and_to_the_decoy(tmp_path, capsys):
    perturb = ["light", "distractor", "occlusion"]
    target, (decoy,) = pe.scene_targets("peg", 1001, perturb)
    at_decoy = [*(decoy + [0.003, -0.004]), 0.05]            # 5 mm from the decoy's centre
    rest = {"reason": "timeout", "time_s": 100.0, "max_force_n": 1.0, "steps": 1000}
    records = [{"seed": 1001, "success": False, "final_tcp_pos": at_decoy, **rest},
               {"seed": 1000, "success": True, "final_tcp_pos": [*pe.scene_targets(
                   "peg", 1000, perturb)[0], 0.02], **rest}]
    rows = pe.ends(records, "peg", perturb)
    assert [r["seed"] for r in rows] == [1000, 1001]
    assert rows[0]["target_mm"] == pytest.approx(0.0, abs=1e-6)
    assert rows[1]["decoy_mm"] == pytest.approx(5.0, abs=1e-6)
    assert rows[1]["target_mm"] == pytest.approx(np.linalg.norm(np.array(at_decoy[:2]) - target) * 1e3)
    s = pe.summary(rows)
    assert (s["failures"], s["failures_within_10_mm_of_a_decoy"]) == (1, 1)
    ev = tmp_path / "eval"
    ev.mkdir()
    (ev / "eval_config.json").write_text(json.dumps({"task": "peg", "perturb": perturb}))
    (ev / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    pe.main(["--eval", str(ev), "--out", str(tmp_path / "ends.json")])
    assert "ending within 10 mm of a look-alike: 1" in capsys.readouterr().out
    assert json.load(open(tmp_path / "ends.json"))["summary"] == json.loads(json.dumps(s))
    with pytest.raises(SystemExit, match="no results.jsonl / eval_config.json"):
        pe.main(["--eval", str(tmp_path)])
