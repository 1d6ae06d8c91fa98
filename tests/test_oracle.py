"""jaxrov.oracle on hand-built layouts: an open corridor, a closed wall, a gap just wide enough
and one too narrow, and its free-space raster against a brute-force distance check."""

import numpy as np
import pytest

from jaxrov import grid, oracle
from jaxrov.task import CorridorConfig

CFG = CorridorConfig()  # 25 m (north) x 20 m (east); entry at north 0, exit at north 25
START = np.array([[1.0, 10.0]])


def _wall(gap_centre_m=None, gap_m=0.0, radius=0.5, north=12.5):
    """Circles of radius ``radius`` every 0.5 m along east at ``north`` (overlapping once
    inflated), leaving out those whose inflated disc would reach into the gap."""
    east = np.arange(-1.0, 21.0, 0.5)
    if gap_centre_m is not None:
        reach = radius + CFG.safety_radius_m
        east = east[np.abs(east - gap_centre_m) >= gap_m / 2 + reach]
    centres = np.stack([np.full_like(east, north), east], -1)[None]
    return centres.astype(np.float32), np.full((1, east.size), radius, np.float32)


def test_an_empty_corridor_is_solvable_and_a_closed_wall_is_not():
    none = np.zeros((1, 0, 2), np.float32)
    assert oracle.solvable(CFG, START, none, np.zeros((1, 0), np.float32)).tolist() == [True]
    c, r = _wall()
    assert oracle.solvable(CFG, START, c, r).tolist() == [False]


@pytest.mark.parametrize("gap_m, expected", [(1.0, True), (0.0, False)])
def test_a_gap_in_the_wall(gap_m, expected):
    # gap_m is the clear width left for the vehicle's centre between the inflated discs.
    c, r = _wall(gap_centre_m=10.0, gap_m=gap_m)
    assert oracle.solvable(CFG, START, c, r).tolist() == [expected]


def test_layouts_are_independent_in_one_call():
    c_closed, r_closed = _wall()
    c_open, r_open = _wall(gap_centre_m=4.0, gap_m=1.0)
    n = max(c_closed.shape[1], c_open.shape[1])

    def pad(c, r):  # far-away zero-radius fillers to one obstacle count
        k = n - c.shape[1]
        fill = np.full((1, k, 2), -100.0, np.float32)
        return np.concatenate([c, fill], 1), np.concatenate([r, np.zeros((1, k), np.float32)], 1)

    (c1, r1), (c2, r2) = pad(c_closed, r_closed), pad(c_open, r_open)
    got = oracle.solvable(CFG, np.repeat(START, 3, 0), np.concatenate([c1, c2, c1]),
                          np.concatenate([r1, r2, r1]), chunk=2)  # fmt: skip
    assert got.tolist() == [False, True, False]


def test_free_space_matches_brute_force_distances():
    rng = np.random.default_rng(0)
    centres = rng.uniform([0, 0], [25, 20], (2, 6, 2)).astype(np.float32)
    radii = rng.uniform(0.75, 2.0, (2, 6)).astype(np.float32)
    res = 0.5
    free = oracle.free_space(CFG, centres, radii, res)
    cells, _, shape = oracle.cell_centres(CFG, res)
    pts = cells.reshape(-1, 2)
    for b in range(2):
        d = np.linalg.norm(pts[:, None] - centres[b][None], axis=-1) - radii[b] - 0.5
        want = (d.min(-1) > 0) & grid.point_in_convex_polygon(pts, CFG.workspace)
        assert (free[b].reshape(-1) == want).mean() > 0.999  # float32 ties at the boundary


def test_bad_resolution_is_an_error():
    with pytest.raises(ValueError, match="resolution_m"):
        oracle.solvable(CFG, START, np.zeros((1, 0, 2)), np.zeros((1, 0)), resolution_m=0.0)
