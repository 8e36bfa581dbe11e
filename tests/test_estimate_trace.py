"""Tests of diagnostics/estimate_trace.py's per-step figures on a hand-made trace: a TCP
descending towards a socket 8 mm away in x, an estimate that reads half of the offset,
and a commanded target 1 mm ahead in x."""
import numpy as np

import diagnostics.estimate_trace as T


def hand_trace():
    out = []
    for k in range(10):
        x = 0.001 * k                                     # the TCP walks +x, 1 mm a step
        tcp = np.array([x, 0.0, 0.05 - 0.004 * k])        # and descends 4 mm a step
        out.append(dict(tcp=tcp, target=tcp + [0.001, 0.0, -0.002], socket=np.array([0.008, 0.0, 0.0]),
                        h=1000.0 * tcp[2] - 10.0, t=0.1 * k, est=np.array([0.5 * (8.0 - 1000.0 * x + 2.0), 0.0])))
    return out


def test_summarize_true_offset_estimate_lead_and_bands():
    seat = np.array([2.0, 0.0, 10.0])                     # seated TCP 2 mm +x of the socket
    r = T.summarize(hand_trace(), seat, bands=(0.0, 10.0, 20.0, 1e9))
    k = np.arange(10)
    np.testing.assert_allclose(r["h"], 40.0 - 4.0 * k)
    np.testing.assert_allclose(r["true"][:, 0], 8.0 - k + 2.0)     # socket - TCP + seat
    np.testing.assert_allclose(r["lead"][:, 0], 1.0)
    np.testing.assert_allclose(r["vx"], np.r_[np.full(9, 10.0), 0.0])   # 1 mm per 0.1 s
    assert np.isclose(r["slope"], 0.5)                    # the estimate reads half the offset
    # bands by h = 40, 36, ..., 4: [0,10) holds h 8, 4 (k 8, 9); [10,20) h 16, 12 (k 6, 7)
    low, mid, high = r["bands"]
    assert (low["n"], mid["n"], high["n"]) == (2, 2, 6)
    assert np.isclose(low["true_x"], 10.0 - 8.5) and np.isclose(low["est_x"], 0.5 * (10.0 - 8.5))
    assert np.isclose(high["lead_x"], 1.0) and np.isclose(high["vx"], 10.0)
    assert np.isclose(low["vx"], 5.0)                     # k 8 moves, k 9 is the last step
