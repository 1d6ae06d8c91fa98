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


# ---- the kinematic oracle: the vehicle's own moves ------------------------------------------
def _fly(config, start, heading, obstacles, radii, plan):
    """Fly ``plan`` through the NumPy simulator from that layout; its last info."""
    import dataclasses

    from jaxrov.numpy_env import NumpyCorridorEnv

    env = NumpyCorridorEnv(dataclasses.replace(config, n_obstacles=len(radii)))
    env.reset({"start_pos_ned": start, "start_heading_rad": heading,
               "obstacles_ned": obstacles, "obstacle_radii_m": radii})  # fmt: skip
    for a in plan:
        _, _, terminated, truncated, info = env.step(int(a))
        if terminated or truncated:
            break
    return info, terminated or truncated


def test_kinematic_plans_fly_to_the_gate_in_the_simulator():
    """Every plan is a real action sequence: flown through the NumPy simulator (the same
    rules, one vehicle at a time) it ends at the gate on its last action; and a layout the
    vehicle can cross is one the geometric oracle calls solvable."""
    from jaxrov.env import CorridorEnv

    config = CorridorConfig(n_obstacles=20, candidates_per_obstacle=64)
    env = CorridorEnv(config, pool_size=0)
    lay = env.layouts(3, 6, env.default_params)
    geometric = oracle.solvable_layouts(config, lay)
    found = 0
    for i in range(6):
        args = (np.asarray(lay.start_pos_ned[i]), np.float32(lay.start_heading_rad[i]),
                np.asarray(lay.obstacles_ned[i]), np.asarray(lay.obstacle_radii_m[i]))  # fmt: skip
        plan = oracle.kinematic_plan(config, *args)
        if plan is None:
            continue
        found += 1
        assert geometric[i]
        info, over = _fly(config, *args, plan)
        assert over and info["outcome_name"] == "success" and info["episode_length"] == len(plan)
    assert found >= 4  # dense, but most of these layouts are crossable


def test_kinematic_oracle_on_walls_and_the_step_limit():
    none = (np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    plan = oracle.kinematic_plan(CFG, START[0], 0.0, *none)
    assert plan is not None and len(plan) == 24  # 1 m -> 25 m north, straight
    assert set(plan.tolist()) == {3}  # hold the heading
    # 23 decisions are too few for 24 m, though the geometry is open.
    short = CorridorConfig(max_steps=23)
    # A "no" expands every kept state: coarse cells keep these exhaustive searches quick.
    assert oracle.kinematic_plan(short, START[0], 0.0, *none, resolution_m=0.5) is None
    assert oracle.solvable(short, START, none[0][None], none[1][None]).tolist() == [True]
    c, r = _wall()
    assert oracle.kinematic_plan(CFG, START[0], 0.0, c[0], r[0], resolution_m=0.5) is None
    c, r = _wall(gap_centre_m=4.0, gap_m=1.0)  # the gap 6 m east of the start
    plan = oracle.kinematic_plan(CFG, START[0], 0.0, c[0], r[0])
    assert plan is not None
    info, _ = _fly(CFG, START[0], np.float32(0.0), c[0], r[0], plan)
    assert info["outcome_name"] == "success"
    got = oracle.kinematic_solvable(CFG, np.repeat(START, 2, 0), np.zeros(2),
                                    np.concatenate([c, c]), np.concatenate([r, r]))  # fmt: skip
    assert got.tolist() == [True, True]


def test_kinematic_bad_resolution_is_an_error():
    with pytest.raises(ValueError, match="resolution_m"):
        oracle.kinematic_plan(CFG, START[0], 0.0, np.zeros((0, 2)), np.zeros(0), -1.0)
