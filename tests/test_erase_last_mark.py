"""Tests of diagnostics/erase_last_mark.py's per-seed summary on a trace built by hand:
the step of the last erasure, the left mark's rank from the blob centre, the TCP's
closest approach to it and the force while over it, where it lies outside the other
marks and how near the pad came along the arc and the axis, and the shares after the
last erasure (every figure worked out below from the trace itself)."""
import numpy as np

import diagnostics.erase_last_mark as L
from tasks.erase import Cylinder

# a cylinder so wide that near its top line the arc s is world x and the axis u world y
# (yaw 0; s = R atan(x / R) is x to 1e-10 m at x = 50 mm)
FLAT = Cylinder(top=(0.0, 0.0, 0.1), yaw=0.0, radius=1000.0)


def _step(left, tcp_xy, force, seen=False, ink=0):
    return dict(left=np.array(left), tcp=np.r_[tcp_xy, 0.1], seen=seen, ink_px=ink, force=force)


def test_summary_of_a_hand_made_trace():
    # three marks on a line from the blob centre at x = 0: 10, 20 and 30 mm out
    marks = np.array([[0.010, 0.0, 0.1], [0.020, 0.0, 0.1], [0.030, 0.0, 0.1]])
    centre = np.array([0.0, 0.0, 0.1])
    trace = [
        _step([1, 1, 1], (0.010, 0.0), 3.0),
        _step([0, 1, 1], (0.020, 0.0), 3.0),            # mark 0 erased here (step 1)
        _step([0, 0, 1], (0.027, 0.0), 1.5),            # mark 1 erased here (step 2): the last
        _step([0, 0, 1], (0.034, 0.004), 0.2, seen=True, ink=5),
        _step([0, 0, 1], (0.050, 0.0), 0.0, ink=3),
    ]
    r = L.summarize_seed(dict(seed=7, reason="timeout"), trace, marks, centre, FLAT)
    assert r["n_left"] == 1 and r["last_erase_step"] == 2 and r["steps"] == 5
    (m,) = r["left"]
    assert m["rank"] == 3                                     # the outermost of three
    assert np.isclose(m["closest_mm"], 3.0)                   # step 2: 3 mm short of it
    # within 5 mm of it: step 2 only (3 mm, 1.5 N); step 3 is sqrt(4^2 + 4^2) = 5.7 mm away
    assert np.isclose(m["force_near_n"], 1.5)
    # 10 mm past the other marks along the arc, inside them along the axis
    assert np.isclose(m["out_s_mm"], 10.0) and np.isclose(m["out_u_mm"], 0.0)
    # the pad's best pass: |ds| 20, 10, 3, 4, 20 mm and |du| 0, 0, 0, 4, 0 mm against the
    # half sizes 10 / 15 mm give shortfalls 10, 0, -7, -6, 10: step 2
    assert np.isclose(m["best_ds_mm"], 3.0) and np.isclose(m["best_du_mm"], 0.0)
    assert np.isclose(m["shortfall_mm"], -7.0)
    # after the last erasure: steps 2, 3, 4
    assert np.isclose(r["seen_after"], 1 / 3)
    assert np.isclose(r["ink_after"], 2 / 3)
    assert np.isclose(r["contact_after"], 1 / 3)              # 1.5 N > 0.5 N; 0.2 and 0 not


def test_a_clean_trace_leaves_nothing():
    marks = np.array([[0.01, 0.0, 0.1]])
    trace = [_step([1], (0.0, 0.0), 0.0), _step([0], (0.01, 0.0), 3.0)]
    r = L.summarize_seed(dict(seed=1, reason="success"), trace, marks, np.zeros(3), FLAT)
    assert r["n_left"] == 0 and r["left"] == [] and r["last_erase_step"] == 1


def test_a_mark_the_pad_never_covers_along_the_axis():
    # two marks 20 mm apart along the axis (world y); the pad slides along the arc at
    # y = 0 and never over the second: |du| 20 mm against the half width 15 mm
    marks = np.array([[0.0, 0.0, 0.1], [0.0, 0.020, 0.1]])
    trace = [_step([1, 1], (-0.005, 0.0), 3.0), _step([0, 1], (0.0, 0.0), 3.0),
             _step([0, 1], (0.005, 0.0), 3.0)]
    r = L.summarize_seed(dict(seed=2, reason="timeout"), trace, marks, np.zeros(3), FLAT)
    (m,) = r["left"]
    assert np.isclose(m["out_s_mm"], 0.0) and np.isclose(m["out_u_mm"], 20.0)
    assert np.isclose(m["best_du_mm"], 20.0) and np.isclose(m["shortfall_mm"], 5.0)
