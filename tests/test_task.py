"""The task's rules (jaxrov.task): configuration checks, observation, kinematics, outcome
and reward, on hand-built states."""

import dataclasses
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import grid, task
from jaxrov.task import COLLISION, OUT_OF_AREA, RUNNING, SUCCESS, CorridorConfig

CFG = CorridorConfig()
F32 = np.float32


def _p(*xy):
    return np.asarray(xy, F32)


# ---- configuration ---------------------------------------------------------------------
def test_default_config_is_the_papers_world():
    c = CFG
    assert c.observation_size == 84 == 2 + 10 * 7 + 12
    assert c.num_actions == 7 and c.grid_shape == (1, 10, 7)
    np.testing.assert_allclose(np.degrees(c.action_angles_rad), [-45, -30, -15, 0, 15, 30, 45])
    assert c.step_length_m == pytest.approx(1.0)
    np.testing.assert_allclose(c.goal, [25.0, 10.0])
    assert np.linalg.norm(c.gate[1] - c.gate[0]) == pytest.approx(c.gate_width_m)
    # Frozen and hashable, so JAX can treat it as static; equal configs hash equal.
    assert hash(c) == hash(CorridorConfig()) and c == CorridorConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.n_obstacles = 3
    spec = c.observation_spec()
    assert spec["observation_size"] == 84 and spec["num_actions"] == 7


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"obstacle_radius_range_m": (-1.0, 2.0)}, "0 < min <= max"),
        ({"obstacle_radius_range_m": (2.0, 1.0)}, "0 < min <= max"),
        ({"obstacle_radius_range_m": (1.0, 2.0, 3.0)}, r"\(min, max\)"),
        ({"n_obstacles": 200}, "more obstacles than can be placed"),
        ({"n_obstacles": -1}, "non-negative int"),
        ({"n_obstacles": 2.5}, "non-negative int"),
        ({"gate_width_m": 0.0}, "gate_width_m must be finite and > 0"),
        ({"gate_width_m": -3.0}, "gate_width_m must be finite and > 0"),
        ({"gate_width_m": 30.0}, "exceeds the exit side"),
        ({"safety_radius_m": -0.1}, "safety_radius_m"),
        ({"speed_mps": float("nan")}, "speed_mps"),
        ({"decision_period_s": 0.0}, "decision_period_s"),
        ({"position_noise_std_m": -1.0}, "position_noise_std_m"),
        ({"max_steps": 0}, "max_steps"),
        ({"action_angles_rad": ()}, "action_angles_rad"),
        ({"action_angles_rad": (0.0, math.pi)}, r"\(-pi, pi\)"),
        ({"grid_distances_m": (1.0, -2.0)}, "grid_distances_m"),
        ({"grid_speed_scales": (0.0, 1.0)}, "grid_speed_scales"),
        ({"milestones": (0.5,)}, "same length"),
        ({"milestones": (0.0, 0.5, 1.0)}, r"\(0, 1\)"),
        ({"b_fail": 1.0}, "b_fail"),
        ({"near_miss_m": -1.0}, "near_miss_m"),
        ({"near_miss_penalty": 1.0}, "needs near_miss_m"),
        ({"start_offset_m": 30.0}, "corridor length"),
        ({"start_lateral_fraction": 1.5}, "start_lateral_fraction"),
        ({"start_clearance_m": 40.0}, "no room for obstacles"),
        ({"workspace_ned": ((0, 0), (0, 10), (10, 10), (3, 7))}, "convex"),
        ({"workspace_ned": ((0, 0), (0, 10), (10, 10))}, "4 corners"),
        ({"workspace_ned": ((0, 0), (0, 10), (10, float("nan")), (10, 0))}, "finite"),
    ],
)
def test_invalid_config_raises_value_error(overrides, match):
    with pytest.raises(ValueError, match=match):
        CorridorConfig(**overrides)


def test_several_errors_are_reported_together():
    with pytest.raises(ValueError) as e:
        CorridorConfig(safety_radius_m=-1.0, max_steps=0)
    assert "safety_radius_m" in str(e.value) and "max_steps" in str(e.value)


def test_non_rectangular_workspace_is_accepted():
    c = CorridorConfig(workspace_ned=((0, 0), (2, 20), (24, 18), (26, -1)), gate_width_m=6.0)
    np.testing.assert_allclose(np.linalg.norm(c.gate[1] - c.gate[0]), 6.0, rtol=1e-6)
    assert grid.point_in_convex_polygon(c.start_point(np.linspace(0, 1, 5)), c.workspace).all()
    assert task.progress(c, c.goal) == pytest.approx(1.0)


# ---- observation -----------------------------------------------------------------------
def _grid_cell(obs, j, k, config=CFG):
    return obs[2 + j * len(config.grid_directions_rad) + k]


def test_observation_on_a_hand_built_state():
    pos, heading = _p(1.0, 10.0), F32(0.0)  # at the start, facing the goal (north)
    obstacles = _p([5.0, 10.0], [12.0, 2.0])
    radii = _p(1.0, 1.0)
    obs = task.observe(CFG, pos, heading, obstacles, radii)
    assert obs.shape == (84,) and obs.dtype == np.float32
    # o1: distance to goal / d_max, |heading error| / pi.
    assert obs[0] == pytest.approx(24.0 / math.hypot(25.0, 20.0), rel=1e-6)
    assert obs[1] == pytest.approx(0.0, abs=1e-6)
    # o2: obstacle dead ahead, 4 m away, inflated to 1.5 m: first hit at 2.5 m.
    straight = [_grid_cell(obs, j, 3) for j in range(10)]
    np.testing.assert_array_equal(straight, [0, 0] + [1] * 8)
    # At +-45 deg the ray passes 4 sin 45 = 2.83 m from the centre: clear.
    assert sum(_grid_cell(obs, j, k) for j in range(10) for k in (0, 6)) == 0
    # o3: rays every 30 deg from north, clipped at 10 m: north 24 -> 1, south 1 m -> 0.1,
    # 150 deg hits the entry side after 1 / cos 30 m.
    rays = obs[-12:]
    assert rays[0] == 1.0 and rays[3] == 1.0 and rays[9] == 1.0
    assert rays[6] == pytest.approx(0.1, rel=1e-5)
    assert rays[5] == pytest.approx(1.0 / math.cos(math.radians(30)) / 10.0, rel=1e-5)
    # Turning to face east flips the heading cue to 1/2.
    obs_e = task.observe(CFG, pos, F32(np.pi / 2), obstacles, radii)
    assert obs_e[1] == pytest.approx(0.5, abs=1e-6)


def _random_states(rng, n):
    """``n`` random vehicle states and 10-obstacle fields in the default workspace."""
    pos = rng.uniform([0, 0], [25, 20], size=(n, 2)).astype(F32)
    heading = rng.uniform(-np.pi, np.pi, size=n).astype(F32)
    obstacles = rng.uniform([0, 0], [25, 20], size=(n, 10, 2)).astype(F32)
    radii = rng.uniform(0.75, 2.0, size=(n, 10)).astype(F32)
    return pos, heading, obstacles, radii


def test_observation_values_are_normalised_on_random_states():
    pos, heading, obstacles, radii = _random_states(np.random.default_rng(0), 256)
    obs = task.observe(CFG, pos, heading, obstacles, radii)
    assert obs.shape == (256, 84) and np.all(np.isfinite(obs))
    assert np.all((obs >= 0.0) & (obs <= 1.0))
    assert set(np.unique(obs[:, 2:72])) <= {0.0, 1.0}
    # Batched equals one by one.
    np.testing.assert_array_equal(
        obs[7], task.observe(CFG, pos[7], heading[7], obstacles[7], radii[7])
    )
    # JAX (jitted) gives the same observation.
    obs_jax = jax.jit(lambda *a: task.observe(CFG, *a))(pos, heading, obstacles, radii)
    np.testing.assert_allclose(np.asarray(obs_jax), obs, atol=1e-5)


def test_optional_velocity_dimension():
    c = CorridorConfig(grid_speed_scales=(0.5, 1.0))
    assert c.grid_shape == (2, 10, 7) and c.observation_size == 2 + 140 + 12
    pos, heading, obstacles, radii = _random_states(np.random.default_rng(1), 128)
    obs = task.observe(c, pos, heading, obstacles, radii)
    assert obs.shape == (128, 154)
    cells = obs[:, 2:142].reshape(128, 2, 10, 7)
    assert np.all(np.diff(cells, axis=2) >= 0)  # monotone in detection distance
    assert np.all(cells[:, 0] <= cells[:, 1])  # the slow row sees half as far
    assert cells[:, 0].sum() < cells[:, 1].sum()
    # The full-speed row is the default grid.
    np.testing.assert_array_equal(
        cells[:, 1].reshape(128, 70), task.observe(CFG, pos, heading, obstacles, radii)[:, 2:72]
    )


# ---- kinematics ------------------------------------------------------------------------
def test_move_wraps_heading_and_adds_current():
    pos, head = task.move(CFG, _p(5.0, 5.0), F32(3.0), F32(math.pi / 4))
    assert -np.pi <= head < np.pi and head == pytest.approx(
        3.0 + math.pi / 4 - 2 * math.pi, abs=1e-6
    )
    np.testing.assert_allclose(pos, _p(5.0, 5.0) + [math.cos(head), math.sin(head)], atol=1e-6)
    cur = _p(0.1, -0.2)
    pos_c, _ = task.move(CFG, _p(5.0, 5.0), F32(0.0), F32(0.0), current_ned_mps=cur)
    np.testing.assert_allclose(pos_c, [6.0 + 0.2, 5.0 - 0.4], atol=1e-6)
    _, head_n = task.move(CFG, _p(5.0, 5.0), F32(0.0), F32(0.1), heading_noise_rad=F32(0.05))
    assert head_n == pytest.approx(0.15, abs=1e-6)


# ---- outcomes --------------------------------------------------------------------------
NO_OBS = (np.zeros((1, 2), F32) - 100.0, _p(0.1))  # one obstacle far outside


def _classify(prev, new, obstacles=NO_OBS[0], radii=NO_OBS[1], config=CFG):
    return int(task.classify(config, _p(*prev), _p(*new), obstacles, radii))


def test_each_outcome_on_hand_built_moves():
    assert _classify((10, 10), (11, 10)) == RUNNING
    # Through the gate (exit side x = 25, gate 6..14 m east).
    assert _classify((24.5, 10), (25.5, 10)) == SUCCESS
    assert _classify((24.5, 13.5), (25.4, 13.9)) == SUCCESS
    # Crossing the exit side outside the gate is leaving the area, not success.
    assert _classify((24.5, 3), (25.5, 3)) == OUT_OF_AREA
    assert _classify((24.5, 15), (25.5, 15)) == OUT_OF_AREA
    # Lateral sides and back through the entry side.
    assert _classify((10, 19.5), (10, 20.5)) == OUT_OF_AREA
    assert _classify((10, 0.5), (10, -0.5)) == OUT_OF_AREA
    assert _classify((0.5, 10), (-0.5, 10)) == OUT_OF_AREA
    # Collision: the end point inside an inflated obstacle.
    obstacles, radii = _p([11.2, 10.0]), _p(0.5)
    assert _classify((10, 10), (11, 10), obstacles, radii) == COLLISION
    # ... and the swept segment: both end points clear, the obstacle in between.
    obstacles, radii = _p([10.5, 10.3]), _p(0.05)  # inflated to 0.55 m
    r_inf = radii + CFG.safety_radius_m
    assert grid.circle_clearance(_p(10, 10), obstacles, r_inf) > 0
    assert grid.circle_clearance(_p(11, 10), obstacles, r_inf) > 0
    assert _classify((10, 10), (11, 10), obstacles, radii) == COLLISION
    # Collision takes precedence over reaching the gate.
    assert _classify((24.5, 10), (25.5, 10), _p([25.0, 10.2]), _p(0.1)) == COLLISION
    # Batched: one call, one outcome per vehicle.
    prev = _p([10, 10], [24.5, 10], [24.5, 3])
    new = _p([11, 10], [25.5, 10], [25.5, 3])
    out = task.classify(
        CFG, prev, new, np.broadcast_to(NO_OBS[0], (3, 1, 2)), np.broadcast_to(NO_OBS[1], (3, 1))
    )
    np.testing.assert_array_equal(out, [RUNNING, SUCCESS, OUT_OF_AREA])


def test_safety_radius_inflates_obstacles_for_collision():
    obstacles, radii = _p([11.0, 10.8]), _p(0.5)  # 0.8 m beside the end point
    assert _classify((10, 10), (11, 10), obstacles, radii) == COLLISION  # 0.5 + 0.5 > 0.8
    c0 = CorridorConfig(safety_radius_m=0.0)
    assert _classify((10, 10), (11, 10), obstacles, radii, config=c0) == RUNNING


# ---- reward ----------------------------------------------------------------------------
def _reward(p_prev, p_new, done=(False, False, False), outcome=RUNNING):
    r, m = task.reward(CFG, F32(p_prev), F32(p_new), np.asarray(done), np.int32(outcome))
    return float(r), np.asarray(m).tolist()


def test_progress_reward_only_when_progress_increases():
    r, m = _reward(0.30, 0.34, (True, False, False))
    assert r == pytest.approx(CFG.b_prog * 0.34, rel=1e-6) and m == [True, False, False]
    assert _reward(0.34, 0.30, (True, False, False))[0] == 0.0  # moving back: no penalty
    assert _reward(0.30, 0.30, (True, False, False))[0] == 0.0  # standing still: nothing


def test_each_milestone_is_paid_once():
    r, m = _reward(0.24, 0.26)
    assert r == pytest.approx(CFG.b_prog * 0.26 + 1.0, rel=1e-6) and m == [True, False, False]
    r_back, m_back = _reward(0.26, 0.24, m)
    assert r_back == 0.0 and m_back == [True, False, False]  # retreating keeps it paid
    r_again, m_again = _reward(0.24, 0.26, m_back)
    assert r_again == pytest.approx(CFG.b_prog * 0.26, rel=1e-6) and m_again == m
    # One big step over two milestones pays both.
    r2, m2 = _reward(0.20, 0.55)
    assert r2 == pytest.approx(CFG.b_prog * 0.55 + 2.0, rel=1e-6) and m2 == [True, True, False]
    r3, m3 = _reward(0.70, 0.80, m2)
    assert r3 == pytest.approx(CFG.b_prog * 0.80 + 1.0, rel=1e-6) and m3 == [True, True, True]


def test_terminal_rewards_replace_the_progress_term():
    assert _reward(0.5, 0.6, outcome=COLLISION)[0] == CFG.b_fail
    assert _reward(0.5, 0.4, outcome=OUT_OF_AREA)[0] == CFG.b_fail
    assert _reward(0.95, 1.0, (True, True, True), outcome=SUCCESS)[0] == CFG.b_succ
    assert _reward(0.2, 0.3, outcome=SUCCESS)[0] == CFG.b_succ


def test_reward_batched_numpy_matches_jax():
    rng = np.random.default_rng(2)
    p0 = rng.uniform(0, 1, 512).astype(F32)
    p1 = np.clip(p0 + rng.uniform(-0.1, 0.1, 512), 0, 1).astype(F32)
    done = rng.uniform(size=(512, 3)) < 0.3
    outcome = rng.integers(0, 4, 512).astype(np.int32)
    r_np, m_np = task.reward(CFG, p0, p1, done, outcome)
    r_jx, m_jx = jax.jit(lambda *a: task.reward(CFG, *a))(p0, p1, done, outcome)
    np.testing.assert_allclose(np.asarray(r_jx), r_np, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m_jx), m_np)
    assert isinstance(r_jx, jnp.ndarray)


def test_near_miss_penalty_reads_the_true_clearance_on_running_steps_only():
    cfg = dataclasses.replace(CFG, near_miss_m=1.0, near_miss_penalty=2.0)
    obstacles, radii = _p([10.0, 10.0]), np.asarray([1.0], F32)  # inflated radius 1.5 m
    # 0.25 m from the inflated circle: 2.0 * (1 - 0.25) = 1.5 taken off the progress term
    pos = np.asarray([10.0, 11.75], F32)
    c = task.obstacle_clearance(cfg, pos, obstacles, radii)
    assert float(c) == pytest.approx(0.25, abs=1e-6)
    done = np.zeros(3, bool)
    r, _ = task.reward(cfg, F32(0.30), F32(0.34), done, np.int32(RUNNING), c)
    assert float(r) == pytest.approx(CFG.b_prog * 0.34 - 1.5, rel=1e-5)
    # beyond near_miss_m: the paper's reward, exactly
    far = task.obstacle_clearance(cfg, np.asarray([10.0, 13.0], F32), obstacles, radii)
    r_far, _ = task.reward(cfg, F32(0.30), F32(0.34), done, np.int32(RUNNING), far)
    assert float(r_far) == float(task.reward(CFG, F32(0.30), F32(0.34), done, np.int32(RUNNING))[0])
    # a terminal step pays the terminal reward alone
    r_col, _ = task.reward(cfg, F32(0.30), F32(0.34), done, np.int32(COLLISION), F32(-0.1))
    assert float(r_col) == CFG.b_fail
    with pytest.raises(ValueError, match="pass clearance_m"):
        task.reward(cfg, F32(0.30), F32(0.34), done, np.int32(RUNNING))
    # NumPy and JAX agree
    r_jx, _ = jax.jit(lambda c: task.reward(cfg, F32(0.30), F32(0.34), done, np.int32(RUNNING), c))(
        c
    )
    assert float(r_jx) == pytest.approx(float(r), abs=1e-6)


def test_observed_pos_std_is_the_last_input_scaled_and_required():
    cfg = dataclasses.replace(CFG, observe_pos_std=True)
    assert cfg.observation_size == CFG.observation_size + 1
    assert cfg.observation_spec()["observe_pos_std"] is True
    args = (np.asarray([5.0, 10.0], F32), F32(0.0), _p([12.0, 10.0]), np.asarray([1.0], F32))
    plain = task.observe(CFG, *args)
    for sigma, want in [(0.0, 0.0), (0.5, 0.5 / task.POS_STD_SCALE_M), (9.0, 1.0)]:
        o = task.observe(cfg, *args, pos_std_m=F32(sigma))
        np.testing.assert_array_equal(o[:-1], plain)
        assert o[-1] == pytest.approx(want)
        o_jx = jax.jit(lambda s: task.observe(cfg, *args, pos_std_m=s))(F32(sigma))
        np.testing.assert_allclose(np.asarray(o_jx), o, atol=1e-6)
    with pytest.raises(ValueError, match="pass pos_std_m"):
        task.observe(cfg, *args)


def test_rules_run_without_importing_jax():
    code = (
        "import sys, numpy as np\n"
        "from jaxrov import task, frames\n"
        "c = task.CorridorConfig()\n"
        "p = np.array([1.0, 10.0], np.float32); h = np.float32(0.0)\n"
        "o = task.observe(c, p, h, np.ones((10, 2), np.float32), np.ones(10, np.float32))\n"
        "q, h2 = task.move(c, p, h, np.float32(0.2))\n"
        "k = task.classify(c, p, q, np.ones((10, 2), np.float32), np.ones(10, np.float32))\n"
        "task.reward(c, task.progress(c, p), task.progress(c, q), np.zeros(3, bool), k)\n"
        "frames.ned_to_image(q)\n"
        "assert o.shape == (84,)\n"
        "assert 'jax' not in sys.modules, 'jax was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_milestone_is_paid_only_when_crossed():
    """Issue 10: with start_offset_m 8 the start (p0 = 0.32) is past the 0.25 milestone; the
    first forward step pays b_prog * p only (the paper's 0.162), not the bonus too."""
    c = CorridorConfig(start_offset_m=8.0)
    start = c.start_point(np.float32(0.5)).astype(np.float32)
    p0 = np.float32(task.progress(c, start))
    assert abs(p0 - 0.32) < 1e-6
    heading = np.float32(math.atan2(*(np.asarray(c.goal) - start)[::-1]))
    pos, _ = task.move(c, start, heading, np.float32(0.0))
    p1 = np.float32(task.progress(c, pos))
    for xp in (np, jnp):
        done = xp.zeros(3, bool)
        r, paid = task.reward(c, xp.float32(p0), xp.float32(p1), done, xp.int32(RUNNING))
        assert abs(float(r) - c.b_prog * float(p1)) < 1e-6 and not np.asarray(paid).any()
        assert abs(float(r) - 0.162) < 1e-3, float(r)
        # crossing 0.5 later pays it, once
        r2, paid2 = task.reward(c, xp.float32(0.49), xp.float32(0.51), paid, xp.int32(RUNNING))
        assert abs(float(r2) - (c.b_prog * 0.51 + 1.0)) < 1e-5
        assert np.asarray(paid2).tolist() == [False, True, False]
        r3, _ = task.reward(c, xp.float32(0.49), xp.float32(0.52), paid2, xp.int32(RUNNING))
        assert abs(float(r3) - c.b_prog * 0.52) < 1e-5


def test_keep_course_points_the_made_good_velocity_along_the_course():
    """``keep_course``: water velocity along the returned heading plus the drift points along
    the course (NumPy and JAX alike); no drift, or one along the course, steers the course
    itself; a cross-current beyond the largest crab is fought at that crab."""
    rng = np.random.default_rng(0)
    course = rng.uniform(-np.pi, np.pi, 64).astype(np.float32)
    drift = rng.uniform(-0.3, 0.3, (64, 2)).astype(np.float32)
    h = task.keep_course(course, drift, 0.5)
    np.testing.assert_allclose(
        np.asarray(task.keep_course(jnp.asarray(course), drift, 0.5)), h, atol=1e-5
    )
    v = 0.5 * np.stack([np.cos(h), np.sin(h)], -1) + drift
    u = np.stack([np.cos(course), np.sin(course)], -1)
    np.testing.assert_allclose(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0], 0.0, atol=1e-6)
    assert np.all(np.sum(u * v, -1) > 0)
    np.testing.assert_allclose(task.keep_course(course, np.zeros((64, 2)), 0.5), course, atol=1e-6)
    np.testing.assert_allclose(task.keep_course(course, 0.2 * u, 0.5), course, atol=1e-6)
    # a 1 m/s current from port at 0.5 m/s: the crab is asin(0.8), not a NaN
    strong = task.keep_course(np.float32(0.0), np.array([0.0, 1.0], np.float32), 0.5)
    assert float(strong) == pytest.approx(-math.asin(task.MAX_CRAB_SINE), abs=1e-6)
