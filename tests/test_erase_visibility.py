"""Tests of diagnostics/erase_visibility.py: the depth test by hand on an OpenGL camera at the
origin looking down -z, and one replay of the erase expert (about 10 s)."""
import math

import numpy as np
import pytest

import diagnostics.erase_visibility as V


def gl_projection(fov_deg, near, far):
    f = 1.0 / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)],
                     [0, 0, -1, 0]])


def test_marks_seen_by_hand():
    view, proj = np.eye(4), gl_projection(60.0, V.NEAR_M, V.FAR_M)
    depth = np.full((8, 8), 1.0)             # a wall 1 m away everywhere
    depth[:4, 4:] = 0.5                      # an occluder 0.5 m away: top right quarter
    pts = np.array([[-0.1, -0.1, -0.999],    # in front of the wall, bottom left: seen
                    [0.1, 0.1, -0.9],        # top right, behind the occluder: hidden
                    [0.1, 0.1, -0.45],       # top right, in front of the occluder: seen
                    [3.0, 0.0, -1.0],        # outside the 60 deg view
                    [0.0, 0.0, 1.0]])        # behind the camera
    np.testing.assert_array_equal(V.marks_seen(pts, depth, view, proj), [1, 0, 1, 0, 0])


@pytest.mark.slow
def test_replay_counts_the_ink_and_finds_the_lift():
    r = V.replay("erase", 0, 32)
    assert r["status"] == "success" and r["lift"] is not None
    assert r["ink_free_before_lift"] >= 0 and 0.0 <= r["seen_at_lift"] <= 1.0
    assert V.parse_seeds("3-5,9") == [3, 4, 5, 9]
