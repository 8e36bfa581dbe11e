"""diagnostics/ot_focus: the hole's footprint from the camera model lands where the renderer
draws the hole, and pixels map onto the patch grid row-major, as sota.py flattens it."""
import importlib

import numpy as np

import diagnostics.ot_focus as F

C = importlib.import_module("01_collect")


def test_projected_hole_matches_the_rendered_dark_opening():
    """Against PyBullet's own rendering: the hole's floor and rim band are the only
    near-black pixels of the start image; their centroid is within 4 px (of 80) of the
    projected opening's. The rows differ most, because the camera sees part of the floor
    35 mm below the block top, beyond the opening's near edge."""
    for seed in (0, 1, 2):
        env = C.make_env("peg", seed, 80)
        obs = env.reset()
        dark = obs["rgb"].astype(float).sum(-1) < 3 * 45
        rows, cols = np.nonzero(dark)
        px = F.hole_pixels(obs["tcp_pos"], obs["tcp_quat"], env.task, 80)
        env.close()
        assert len(rows) >= 2 and len(px) > 0
        opening = np.abs(px - px.mean(0)).max() > 0       # a footprint, not a point
        assert opening
        assert abs(rows.mean() - px[:, 0].mean()) < 4.0
        assert abs(cols.mean() - px[:, 1].mean()) < 4.0


def test_footprint_patches_are_row_major_cells():
    px = np.array([[0.0, 0.0], [15.9, 15.9], [16.0, 0.0], [79.9, 79.9], [40.0, 17.0]])
    # 80 px on a 5 x 5 grid: 16 px cells; (40, 17) is row 2, column 1
    assert F.footprint_patches(px, 80, (5, 5)).tolist() == [0, 5, 11, 24]
