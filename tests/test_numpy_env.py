"""jaxrov.numpy_env: the NumPy sampler's constraints checked by brute force, and episodes on
hand-built layouts (a straight crossing, a head-on obstacle, the step limit)."""

import numpy as np
import pytest

from jaxrov import grid, task
from jaxrov.numpy_env import NumpyCorridorEnv, sample_layout
from jaxrov.task import CorridorConfig

CFG = CorridorConfig()


def _dense_gate_distance(points, gate, n=4001):
    s = np.linspace(0, 1, n)[:, None]
    samples = gate[0] + s * (gate[1] - gate[0])
    return np.min(np.linalg.norm(points[:, None] - samples[None], axis=-1), -1)


def test_sampled_layouts_meet_every_constraint():
    rng = np.random.default_rng(0)
    r_safe = CFG.safety_radius_m
    for _ in range(20):
        lay = sample_layout(rng, CFG)
        c, r = lay["obstacles_ned"].astype(np.float64), lay["obstacle_radii_m"]
        assert c.shape == (CFG.n_obstacles, 2)
        assert grid.point_in_convex_polygon(c, CFG.workspace).all()
        lo, hi = CFG.obstacle_radius_range_m
        assert np.all((r >= lo) & (r <= hi))
        d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(r)) * 1e9
        assert np.all(d > r[:, None] + r[None])
        start = lay["start_pos_ned"]
        assert np.all(np.linalg.norm(c - start, axis=-1) > r + r_safe + CFG.start_clearance_m)
        gate = CFG.gate.astype(np.float64)
        assert np.all(_dense_gate_distance(c, gate) > r + r_safe + CFG.gate_clearance_m - 1e-2)


def _layout(obstacles=(), radii=(), start=(1.0, 10.0), n=None):
    n = CFG.n_obstacles if n is None else n
    c = np.full((n, 2), -100.0, np.float32)
    rr = np.zeros(n, np.float32)
    if len(obstacles):
        c[: len(obstacles)], rr[: len(radii)] = obstacles, radii
    return {"start_pos_ned": np.float32(start), "start_heading_rad": np.float32(0.0),
            "obstacles_ned": c, "obstacle_radii_m": rr}  # fmt: skip


def test_a_straight_crossing_pays_progress_milestones_and_success():
    env = NumpyCorridorEnv(CFG)
    env.reset(_layout())
    rewards, p_prev = [], np.float32(task.progress(CFG, np.float32([1.0, 10.0])))
    for _ in range(CFG.max_steps):
        obs, r, term, trunc, info = env.step(3)  # straight ahead (north)
        rewards.append(r)
        if term or trunc:
            break
        p = np.float32(info["progress"])
        paid = [m for m in CFG.milestones if p_prev < m <= p]
        assert r == pytest.approx(CFG.b_prog * p + len(paid), abs=1e-5)
        p_prev = p
    assert term and info["outcome"] == task.SUCCESS and rewards[-1] == CFG.b_succ
    assert info["episode_return"] == pytest.approx(sum(rewards), abs=1e-4)
    assert info["episode_length"] == len(rewards) == 24  # 1 m to 25 m, 1 m steps
    with pytest.raises(RuntimeError, match="reset"):
        env.step(3)


def test_a_head_on_obstacle_is_a_collision_and_the_limit_truncates():
    env = NumpyCorridorEnv(CFG)
    env.reset(_layout(obstacles=[(5.0, 10.0)], radii=[1.0]))
    outcomes = []
    for _ in range(10):
        _, r, term, trunc, info = env.step(3)
        outcomes.append(info["outcome"])
        if term:
            break
    # The swept step from 3 m to 4 m touches the disc of radius 1 + 0.5 around 5 m.
    assert outcomes[-1] == task.COLLISION and r == CFG.b_fail and len(outcomes) == 3
    short = NumpyCorridorEnv(CorridorConfig(max_steps=3))
    short.reset(_layout(start=(1.0, 10.0), n=10))
    res = [short.step(0) for _ in range(3)]  # a hard turn: circles, stays inside for 3 steps
    assert [x[3] for x in res] == [False, False, True] and res[-1][4]["outcome"] == task.TIMEOUT


def test_the_hand_written_timing_baseline_agrees_with_the_shared_rules():
    """benchmarks/numpy_straightforward.py times the shared simulator against a lean
    hand-written one; the comparison is only fair while both do the same work, so the
    benchmark's own step-by-step check must hold (observation, reward, outcome)."""
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "numpy_straightforward.py")
    spec = importlib.util.spec_from_file_location("numpy_straightforward", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(3)
    layouts = [sample_layout(rng, CFG) for _ in range(8)]
    actions = rng.integers(0, CFG.num_actions, size=600).tolist()
    share, n = mod.compare(CFG, layouts, actions)
    assert n == 600 and share == 1.0


def test_reset_refuses_a_bad_layout_by_name_and_keeps_the_episode_it_had():
    env = NumpyCorridorEnv(CFG)
    env.reset(_layout())
    before = env.pos_ned.copy()
    bad = [
        ({"start_pos_ned": None}, "missing 'start_pos_ned'"),
        ({"obstacles_ned": np.zeros((3, 2), np.float32)}, "obstacles_ned has shape"),
        ({"start_heading_rad": np.float32(np.nan)}, "start_heading_rad must be finite"),
        ({"current_ned_mps": np.float32([0.1, np.inf])}, "current_ned_mps must be finite"),
        ({"obstacle_radii_m": np.full(CFG.n_obstacles, -1.0, np.float32)}, "radii must be >= 0"),
    ]
    for change, message in bad:
        lay = {**_layout(), **change}
        lay = {k: v for k, v in lay.items() if v is not None}
        with pytest.raises(ValueError, match=message):
            env.reset(lay)
        np.testing.assert_array_equal(env.pos_ned, before)
    env.reset(_layout())  # no current given: still water
    assert env.current_ned_mps.tolist() == [0.0, 0.0]
