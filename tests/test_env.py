"""The batched JAX environment (jaxrov.env) and the NumPy simulator (jaxrov.numpy_env):
outcomes and auto-reset, determinism, identical layouts, single compilation, layout
constraints and clutter, NumPy/JAX parity of whole trajectories, return scale."""

import functools
import os
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import grid, task
from jaxrov.env import CorridorEnv, Layout, make
from jaxrov.numpy_env import NumpyCorridorEnv, sample_layout
from jaxrov.task import COLLISION, OUT_OF_AREA, RUNNING, SUCCESS, TIMEOUT, CorridorConfig

CFG = CorridorConfig()
ENV = CorridorEnv(CFG, pool_size=512)
# Actions biased towards holding course, so episodes last long enough to be interesting.
ACTION_P = np.array([0.05, 0.1, 0.15, 0.4, 0.15, 0.1, 0.05])


@pytest.fixture(scope="module")
def params():
    return ENV.default_params


# ---- shared jitted functions (compiled once per module) --------------------------------
@functools.partial(jax.jit, static_argnums=(2, 3))
def _random_rollout(key, params, n_envs, n_steps):
    """``n_steps`` auto-resetting steps of ``n_envs`` envs under uniform random actions.
    Returns per-step records ``(n_steps, n_envs)`` (obs reduced to finiteness flags)."""
    k_reset, k_run = jax.random.split(key)
    _, state = jax.vmap(ENV.reset, (0, None))(jax.random.split(k_reset, n_envs), params)
    step = jax.vmap(ENV.step, (0, 0, 0, None))

    def body(state, k):
        k_a, k_s = jax.random.split(k)
        action = jax.random.randint(k_a, (n_envs,), 0, CFG.num_actions)
        obs, state, r, term, trunc, info = step(
            jax.random.split(k_s, n_envs), state, action, params
        )
        done = term | trunc
        rec = {
            "finite": jnp.all(jnp.isfinite(obs), -1)
            & jnp.all(jnp.isfinite(info["final_observation"]), -1),
            "in_unit": jnp.all((obs >= 0) & (obs <= 1), -1),
            "reward": r,
            "done": done,
            "terminated": info["terminated"],
            "truncated": info["truncated"],
            "outcome": info["outcome"],
            "episode_return": info["episode_return"],
            "episode_length": info["episode_length"],
            "step_count": state.step_count,
            "pos": state.pos_ned,
        }
        return state, rec

    _, recs = jax.lax.scan(body, state, jax.random.split(k_run, n_steps))
    return recs


def _scripted_rollout(env):
    """A jitted ``(layouts (B,), actions (B, T), params) -> (obs0 (B, D), records (B, T))``
    of ``env.step_env`` (no auto-reset) from each layout."""

    @jax.jit
    def run(layouts, actions, params):
        def one(layout, acts):
            obs0, s0 = env.reset_to_layout(layout, params)

            def body(s, a):
                obs, s, r, term, info = env.step_env(jax.random.PRNGKey(0), s, a, params)
                done = term | info["truncated"]
                return s, {
                    "pos": s.pos_ned,
                    "heading": s.heading_rad,
                    "obs": obs,
                    "reward": r,
                    "done": done,
                    "outcome": info["outcome"],
                    "terminated": info["terminated"],
                    "truncated": info["truncated"],
                }

            return obs0, jax.lax.scan(body, s0, acts)[1]

        return jax.vmap(one)(layouts, actions)

    return run


_SCRIPTED = _scripted_rollout(ENV)
_OBSERVE = jax.jit(jax.vmap(ENV.observe, (0, None)))
_RESET_TO = jax.jit(ENV.reset_to_layout)
_VRESET_TO = jax.jit(jax.vmap(ENV.reset_to_layout, (0, None)))
_STEP_ENV = jax.jit(ENV.step_env)
_VSTEP_ENV = jax.jit(jax.vmap(ENV.step_env, (0, 0, 0, None)))


@jax.jit
@chex.assert_max_traces(n=1)  # test_jitted_step_compiles_once relies on this
def _VSTEP(key, state, action, params):
    return jax.vmap(ENV.step, (0, 0, 0, None))(key, state, action, params)


N_VSTEP = 64  # the one batch size _VSTEP is called with


def _layout(config, start, heading, obstacles, radii):
    n = config.n_obstacles
    return Layout(
        jnp.asarray(start, jnp.float32),
        jnp.float32(heading),
        jnp.asarray(obstacles, jnp.float32).reshape(n, 2),
        jnp.asarray(radii, jnp.float32).reshape(n),
        jnp.zeros(2, jnp.float32),
    )


def _state_at(params, pos, heading, step_count=0, obstacles=None, radii=None):
    """A hand-built, consistent state on the pool's first layout, moved to ``pos`` /
    ``heading`` (progress and paid milestones match the position)."""
    lay = jax.tree_util.tree_map(lambda x: x[0], params.reset_pool.layouts)
    if obstacles is not None:
        lay = lay.replace(
            obstacles_ned=jnp.asarray(obstacles, jnp.float32),
            obstacle_radii_m=jnp.asarray(radii, jnp.float32),
        )
    else:  # move the obstacles far away so only the walls matter
        lay = lay.replace(obstacles_ned=lay.obstacles_ned - 1000.0)
    _, s = _RESET_TO(lay, params)
    pos = np.asarray(pos, np.float32)
    p = np.float32(task.progress(params.config, pos))
    return s.replace(
        pos_ned=jnp.asarray(pos),
        heading_rad=jnp.float32(heading),
        progress=jnp.float32(p),
        milestones_done=jnp.asarray(p >= np.asarray(params.config.milestones)),
        step_count=jnp.int32(step_count),
    )


# ---- long random rollout: finite, outcomes partition, auto-reset ------------------------
@pytest.fixture(scope="module")
def long_rollout(params):
    recs = _random_rollout(jax.random.PRNGKey(42), params, 32, 10_000)
    return jax.tree_util.tree_map(np.asarray, recs)


@pytest.mark.slow
def test_10k_step_rollout_stays_finite_and_outcomes_partition(long_rollout):
    r = long_rollout
    assert r["reward"].shape == (10_000, 32)
    assert r["finite"].all() and np.isfinite(r["reward"]).all() and np.isfinite(r["pos"]).all()
    assert r["in_unit"].all()
    done, term, trunc, out = r["done"], r["terminated"], r["truncated"], r["outcome"]
    np.testing.assert_array_equal(done, term | trunc)
    assert not (term & trunc).any()  # terminated xor truncated
    # Every finished episode has exactly one outcome; running steps have none.
    np.testing.assert_array_equal(out != RUNNING, done)
    np.testing.assert_array_equal(np.isin(out, [SUCCESS, COLLISION, OUT_OF_AREA]), term)
    np.testing.assert_array_equal(out == TIMEOUT, trunc)
    counts = {name: int((out == code).sum()) for code, name in enumerate(task.OUTCOME_NAMES)}
    assert sum(counts[n] for n in task.OUTCOME_NAMES[1:]) == done.sum()
    assert done.sum() > 1000 and counts["collision"] > 0 and counts["out_of_area"] > 0
    # Episode lengths: truncation exactly at the step limit, never beyond it.
    assert r["episode_length"].max() <= CFG.max_steps
    assert np.all(r["episode_length"][trunc] == CFG.max_steps)
    # Terminal rewards where terminated, progress rewards (non-negative, bounded) otherwise.
    np.testing.assert_array_equal(r["reward"][out == SUCCESS], CFG.b_succ)
    np.testing.assert_array_equal(
        r["reward"][(out == COLLISION) | (out == OUT_OF_AREA)], CFG.b_fail
    )
    running = ~term
    assert np.all(
        (r["reward"][running] >= 0)
        & (r["reward"][running] <= CFG.b_prog + sum(CFG.milestone_bonus))
    )


@pytest.mark.slow
def test_auto_reset_starts_fresh_episodes_and_returns_add_up(long_rollout):
    r = long_rollout
    done = r["done"]
    # The state after a finished episode is a fresh one, otherwise the count goes on.
    np.testing.assert_array_equal(r["step_count"][done], 0)
    np.testing.assert_array_equal(r["step_count"][~done], r["episode_length"][~done])
    # info["episode_return"] is the running sum of the episode's rewards.
    ret = np.zeros(32, np.float64)
    for t in range(2000):
        ret += r["reward"][t]
        np.testing.assert_allclose(r["episode_return"][t], ret, atol=1e-3)
        ret[done[t]] = 0.0


def test_auto_reset_obs_comes_from_the_pool_and_final_observation_is_the_state_reached(params):
    pool = params.reset_pool
    n = N_VSTEP
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    layouts = jax.tree_util.tree_map(lambda x: x[:n], pool.layouts)
    _, state = _VRESET_TO(layouts, params)
    state = state.replace(step_count=jnp.full((n,), CFG.max_steps - 1, jnp.int32))  # all end now
    action = jnp.full((n,), 3, jnp.int32)
    obs, new_state, _, term, trunc, info = _VSTEP(keys, state, action, params)
    done = term | trunc
    assert np.asarray(done).all()
    # The step limit truncates (uniform random rollouts rarely reach it, so check it here).
    trunc = np.asarray(info["truncated"])
    assert trunc.sum() > n // 2
    np.testing.assert_array_equal(np.asarray(info["outcome"])[trunc], TIMEOUT)
    np.testing.assert_array_equal(np.asarray(info["episode_length"]), CFG.max_steps)
    # final_observation is observe(state before the reset), the same state step_env reaches.
    k_step = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
    obs_st, state_st, *_ = _VSTEP_ENV(k_step, state, action, params)
    np.testing.assert_array_equal(info["final_observation"], obs_st)
    np.testing.assert_allclose(info["final_observation"], _OBSERVE(state_st, params), atol=1e-6)
    # The new episode is a pool layout, with that layout's pre-computed observation.
    pool_obs, pool_start = np.asarray(pool.obs), np.asarray(pool.layouts.start_pos_ned)
    for i in range(n):
        rows = np.flatnonzero((pool_obs == np.asarray(obs[i])).all(-1))
        assert rows.size >= 1
        assert any(np.array_equal(pool_start[j], np.asarray(new_state.pos_ned[i])) for j in rows)
    np.testing.assert_allclose(obs, _OBSERVE(new_state, params), atol=1e-6)
    np.testing.assert_array_equal(new_state.step_count, 0)
    assert not np.asarray(new_state.milestones_done).any()
    np.testing.assert_array_equal(new_state.episode_return, 0.0)
    assert not np.allclose(obs, info["final_observation"])


@pytest.mark.slow
def test_reset_pool_rows_give_back_every_field_and_entry():
    """The pool stores its layouts and observations as one row per entry and dtype: the
    fields it gives back, whole or one entry at a time, are the ones it was built from, bit
    for bit (a disturbed pool: float32, int32 and bool fields)."""
    from jaxrov.env import ResetPool

    pool = ENV.with_disturbance(ENV.default_params).reset_pool
    layouts, obs = pool.layouts, pool.obs
    assert layouts.disturbance is not None and obs.shape == (512, CFG.observation_size)
    assert [r.dtype for r in pool.rows] == [jnp.float32, jnp.int32, jnp.bool_]
    again = ResetPool.from_layouts(layouts, obs)
    chex.assert_trees_all_equal(again.layouts, layouts)
    chex.assert_trees_all_equal(again.rows, pool.rows)
    for i in (0, 7, 511):
        layout, o = jax.jit(pool.entry)(jnp.uint32(i))
        chex.assert_trees_all_equal(layout, jax.tree_util.tree_map(lambda x, i=i: x[i], layouts))
        np.testing.assert_array_equal(o, obs[i])
    assert pool.size == 512


def test_full_reset_without_a_pool():
    """Without a pool, step falls back to a full fresh reset (as gymnax does)."""
    env = CorridorEnv(CFG, pool_size=0)
    p = env.default_params
    assert p.reset_pool is None
    _, s = jax.jit(env.reset_to_layout)(
        jax.tree_util.tree_map(lambda x: x[0], ENV.default_params.reset_pool.layouts), p
    )
    s = s.replace(step_count=jnp.int32(CFG.max_steps - 1))
    obs, s2, _, term, trunc, info = jax.jit(env.step)(jax.random.PRNGKey(1), s, 3, p)
    done = term | trunc
    assert bool(done) and int(s2.step_count) == 0
    assert not np.array_equal(s2.obstacles_ned, s.obstacles_ned)
    _check_layout_constraints(
        CFG,
        np.asarray(s2.pos_ned)[None],
        np.asarray(s2.obstacles_ned)[None],
        np.asarray(s2.obstacle_radii_m)[None],
    )


# ---- determinism, identical layouts, single compilation ---------------------------------
@pytest.mark.slow
def test_same_key_same_trajectory(params, long_rollout):
    a = _random_rollout(jax.random.PRNGKey(42), params, 32, 10_000)
    for k in ("pos", "reward", "outcome", "step_count"):
        np.testing.assert_array_equal(np.asarray(a[k]), long_rollout[k])
    b = _random_rollout(jax.random.PRNGKey(43), params, 32, 10_000)
    assert not np.array_equal(np.asarray(b["pos"]), long_rollout["pos"])


@pytest.mark.slow
def test_identical_layouts_on_demand(params):
    batch = ENV.layouts(0, 32)  # the parity test's layouts: one compilation for both
    for i in (0, 3, 31):
        one = ENV.layouts(0, 1, start=i)
        chex.assert_trees_all_equal(
            jax.tree_util.tree_map(lambda x, i=i: x[i], batch),
            jax.tree_util.tree_map(lambda x: x[0], one),
        )
    # Another env object with the same config (and another pool) yields the same layouts.
    other = CorridorEnv(CorridorConfig(), pool_size=0)
    chex.assert_trees_all_equal(other.layouts(0, 32), batch)
    # Different indices and seeds give different layouts; the eval set is not the pool.
    assert not np.array_equal(batch.obstacles_ned[0], batch.obstacles_ned[1])
    assert not np.array_equal(ENV.layouts(1, 1).obstacles_ned[0], batch.obstacles_ned[0])
    pool_obs = np.asarray(params.reset_pool.layouts.obstacles_ned)
    assert not (pool_obs == np.asarray(batch.obstacles_ned[0])).all(axis=(1, 2)).any()
    # Resetting onto a layout starts exactly there.
    obs, s = _RESET_TO(jax.tree_util.tree_map(lambda x: x[2], batch), params)
    np.testing.assert_array_equal(s.pos_ned, batch.start_pos_ned[2])
    np.testing.assert_array_equal(s.obstacles_ned, batch.obstacles_ned[2])
    assert int(s.step_count) == 0


def test_jitted_step_compiles_once(params):
    """_VSTEP is wrapped in chex.assert_max_traces(n=1): calling it with new states, keys,
    actions and another reset pool of the same size must not trace it again."""
    n = N_VSTEP
    layouts = jax.tree_util.tree_map(lambda x: x[-n:], params.reset_pool.layouts)
    _, state = _VRESET_TO(layouts, params)
    other_pool = ENV.with_reset_pool(params, jax.random.PRNGKey(9), 512)  # same structure
    for i, p in enumerate([params, params, other_pool, params, other_pool]):
        keys = jax.random.split(jax.random.PRNGKey(i), n)
        action = jnp.asarray((np.arange(n) + i) % CFG.num_actions, jnp.int32)
        _, state, *_ = _VSTEP(keys, state, action, p)
    assert int(np.asarray(state.step_count).max()) > 0
    # A different static config is a different program: that retrace is caught.
    env2 = CorridorEnv(CorridorConfig(max_steps=50), pool_size=0)
    with pytest.raises(AssertionError):
        _VSTEP(keys, state, action, env2.default_params)


# ---- single transitions on hand-built states --------------------------------------------
def test_timeout_truncates_and_termination_wins_at_the_limit(params):
    step = _STEP_ENV
    key = jax.random.PRNGKey(0)
    s = _state_at(params, [10.0, 10.0], 0.0, step_count=CFG.max_steps - 1)
    _, s2, r, term, info = step(key, s, 3, params)
    # step_env (gymnax's hook) returns terminated; the step limit is info["truncated"]
    assert not bool(term) and bool(info["truncated"]) and not bool(info["terminated"])
    assert int(info["outcome"]) == TIMEOUT and int(s2.step_count) == CFG.max_steps
    assert float(r) == pytest.approx(CFG.b_prog * 11.0 / 25.0, rel=1e-5)  # still a progress reward
    s_wall = _state_at(params, [10.0, 19.5], np.pi / 2, step_count=CFG.max_steps - 1)
    _, _, r, term, info = step(key, s_wall, 3, params)
    assert bool(info["terminated"]) and not bool(info["truncated"])
    assert int(info["outcome"]) == OUT_OF_AREA and float(r) == CFG.b_fail
    s_mid = _state_at(params, [10.0, 10.0], 0.0, step_count=5)
    _, _, _, term, info = step(key, s_mid, 3, params)
    assert not bool(term | info["truncated"]) and int(info["outcome"]) == RUNNING


def test_outcomes_through_env_step(params):
    step = _STEP_ENV
    key = jax.random.PRNGKey(0)
    cases = [
        (_state_at(params, [24.5, 10.0], 0.0), SUCCESS, CFG.b_succ),
        (_state_at(params, [24.5, 3.0], 0.0), OUT_OF_AREA, CFG.b_fail),  # exit side, off-gate
        (_state_at(params, [0.5, 10.0], np.pi), OUT_OF_AREA, CFG.b_fail),  # back out the entry
    ]
    # Swept-path collision: a thin obstacle between two clear positions.
    obstacles = np.full((CFG.n_obstacles, 2), -1000.0, np.float32)
    obstacles[4] = [10.5, 10.3]
    radii = np.full(CFG.n_obstacles, 0.05, np.float32)
    cases.append(
        (
            _state_at(params, [10.0, 10.0], 0.0, obstacles=obstacles, radii=radii),
            COLLISION,
            CFG.b_fail,
        )
    )
    for s, outcome, reward in cases:
        _, _, r, term, info = step(key, s, 3, params)
        assert int(info["outcome"]) == outcome and bool(info["terminated"]) and bool(term)
        assert float(r) == reward


def test_out_of_range_concrete_action_raises(params):
    s = _state_at(params, [10.0, 10.0], 0.0)
    key = jax.random.PRNGKey(1)
    for bad in (7, -1, jnp.int32(9), np.array([0, 8])):
        with pytest.raises(ValueError, match="out of range"):
            ENV.step(key, s, bad, params)
    with pytest.raises(ValueError, match="integer"):
        ENV.step(key, s, 2.0, params)
    np_env = NumpyCorridorEnv(CFG, seed=0)
    np_env.reset()
    for bad in (7, -1):
        with pytest.raises(ValueError, match="out of range"):
            np_env.step(bad)
    with pytest.raises(ValueError, match="integer"):
        np_env.step(1.5)


def test_make_errors_and_defaults():
    with pytest.raises(ValueError, match="unknown CorridorConfig field"):
        make(n_obstacle=4)
    with pytest.raises(ValueError, match="n_obstacles"):
        make(n_obstacles=-4)
    with pytest.raises(ValueError, match="pool_size"):
        CorridorEnv(CFG, pool_size=-1)
    with pytest.raises(ValueError, match="CorridorConfig"):
        CorridorEnv({"n_obstacles": 3})
    assert ENV.observation_size() == 84 and ENV.num_actions == 7
    assert ENV.default_params.reset_pool.obs.shape == (512, 84)


def test_velocity_dimension_through_the_env(params):
    env = CorridorEnv(CorridorConfig(grid_speed_scales=(0.5, 1.0)), pool_size=0)
    p = env.default_params
    assert env.observation_size(p) == 154
    _, states = _VRESET_TO(
        jax.tree_util.tree_map(lambda x: x[:64], params.reset_pool.layouts), params
    )
    obs = np.asarray(jax.jit(jax.vmap(env.observe, (0, None)))(states, p))
    assert obs.shape == (64, 154)
    cells = obs[:, 2:142].reshape(64, 2, 10, 7)
    assert np.all(np.diff(cells, axis=2) >= 0) and np.all(cells[:, 0] <= cells[:, 1])
    np.testing.assert_array_equal(
        cells[:, 1].reshape(64, 70), np.asarray(params.reset_pool.obs[:64, 2:72])
    )


# ---- layouts: constraints and clutter ---------------------------------------------------
def _check_layout_constraints(config, start, obstacles, radii):
    """Assert the sampler's constraints on a batch: (B, 2), (B, N, 2), (B, N)."""
    n = config.n_obstacles
    d = np.linalg.norm(obstacles[:, :, None] - obstacles[:, None], axis=-1)
    off_diag = ~np.eye(n, dtype=bool)
    assert np.all((d > radii[:, :, None] + radii[:, None]) | ~off_diag), "obstacles overlap"
    assert grid.point_in_convex_polygon(obstacles, config.workspace).all(), "centre outside"
    assert np.all(
        (radii >= config.obstacle_radius_range_m[0]) & (radii <= config.obstacle_radius_range_m[1])
    )
    d_start = np.linalg.norm(obstacles - start[:, None], axis=-1)
    assert np.all(d_start > radii + config.safety_radius_m + config.start_clearance_m), "start zone"
    g0, g1 = config.gate.astype(np.float64)
    seg = g1 - g0
    s = np.clip(((obstacles - g0) @ seg) / (seg @ seg), 0, 1)
    d_gate = np.linalg.norm(obstacles - (g0 + s[..., None] * seg), axis=-1)
    assert np.all(d_gate > radii + config.safety_radius_m + config.gate_clearance_m), "gate zone"
    # Start on the entry side (start_offset_m inside it), facing the goal.
    a, b = config.entry_side
    np.testing.assert_allclose(
        np.abs(grid.line_distance(start, a, b)), config.start_offset_m, atol=1e-4
    )


def _clutter(config, obstacles, radii, n_points=20_000):
    """Monte Carlo fraction of the workspace covered by the inflated obstacles, per layout."""
    rng = np.random.default_rng(0)
    w = config.workspace
    pts = rng.uniform(w.min(0), w.max(0), size=(n_points, 2))
    pts = pts[grid.point_in_convex_polygon(pts, w)]
    return np.array(
        [
            (grid.circle_clearance(pts, c, r + config.safety_radius_m) <= 0).mean()
            for c, r in zip(obstacles, radii, strict=True)
        ]
    )


def test_jax_layouts_satisfy_constraints_and_paper_clutter(params):
    lay = jax.tree_util.tree_map(np.asarray, params.reset_pool.layouts)
    _check_layout_constraints(CFG, lay.start_pos_ned, lay.obstacles_ned, lay.obstacle_radii_m)
    to_goal = CFG.goal - lay.start_pos_ned
    np.testing.assert_allclose(
        lay.start_heading_rad, np.arctan2(to_goal[:, 1], to_goal[:, 0]), atol=1e-5
    )
    # The paper's clutter: inflated obstacles cover very roughly a fifth to a third.
    frac = _clutter(CFG, lay.obstacles_ned[:256], lay.obstacle_radii_m[:256])
    assert 0.2 <= frac.mean() <= 0.33, frac.mean()


def test_numpy_sampler_satisfies_the_same_constraints():
    rng = np.random.default_rng(0)
    lays = [sample_layout(rng, CFG) for _ in range(128)]
    stack = {k: np.stack([lay[k] for lay in lays]) for k in lays[0]}
    _check_layout_constraints(
        CFG, stack["start_pos_ned"], stack["obstacles_ned"], stack["obstacle_radii_m"]
    )
    frac = _clutter(CFG, stack["obstacles_ned"], stack["obstacle_radii_m"])
    assert 0.2 <= frac.mean() <= 0.33, frac.mean()
    np.testing.assert_array_equal(stack["current_ned_mps"], 0.0)
    # A config that passes the density check but leaves too little room between the start
    # and gate zones: the NumPy sampler says so instead of breaking a constraint.
    crowded = CorridorConfig(
        n_obstacles=14,
        obstacle_radius_range_m=(2.0, 2.5),
        start_clearance_m=8.0,
        gate_clearance_m=8.0,
    )
    with pytest.raises(RuntimeError, match="could not place"):
        sample_layout(rng, crowded, max_tries_per_obstacle=64, max_restarts=3)


# ---- NumPy simulator: parity with the JAX env, API ---------------------------------------
def test_numpy_jax_observation_parity(params):
    rng = np.random.default_rng(5)
    lay = jax.tree_util.tree_map(np.asarray, params.reset_pool.layouts)
    n = 256
    pos = rng.uniform([0, 0], [25, 20], size=(n, 2)).astype(np.float32)
    heading = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    _, states = jax.vmap(ENV.reset_to_layout, (0, None))(
        jax.tree_util.tree_map(lambda x: x[:n], params.reset_pool.layouts), params
    )
    states = states.replace(pos_ned=jnp.asarray(pos), heading_rad=jnp.asarray(heading))
    obs_jax = np.asarray(_OBSERVE(states, params))
    obs_np = np.stack(
        [
            task.observe(CFG, pos[i], heading[i], lay.obstacles_ned[i], lay.obstacle_radii_m[i])
            for i in range(n)
        ]
    )
    np.testing.assert_allclose(obs_jax, obs_np, atol=1e-5)
    assert obs_np[:, 2:72].sum() > 0


def _numpy_episode(env, layout, actions):
    obs0 = env.reset(layout)
    recs = []
    for a in actions:
        obs, r, term, trunc, info = env.step(int(a))
        recs.append(
            (env.pos_ned.copy(), float(env.heading_rad), obs, r, info["outcome"], term, trunc)
        )
        if term or trunc:
            break
    return obs0, recs


def test_numpy_jax_trajectory_parity(params):
    n, t_max = 32, CFG.max_steps
    layouts = ENV.layouts(0, n)
    rng = np.random.default_rng(1)
    actions = rng.choice(CFG.num_actions, size=(n, t_max), p=ACTION_P).astype(np.int32)
    obs0_j, rec_j = jax.tree_util.tree_map(
        np.asarray, _SCRIPTED(layouts, jnp.asarray(actions), params)
    )
    np_env = NumpyCorridorEnv(CFG)
    lengths, outcomes = [], []
    for i in range(n):
        obs0, recs = _numpy_episode(
            np_env, jax.tree_util.tree_map(lambda x, i=i: x[i], layouts), actions[i]
        )
        np.testing.assert_allclose(obs0, obs0_j[i], atol=1e-5)
        for t, (pos, head, obs, r, outcome, term, trunc) in enumerate(recs):
            np.testing.assert_allclose(pos, rec_j["pos"][i, t], atol=1e-5)
            assert abs(grid.wrap_angle(head - rec_j["heading"][i, t])) < 1e-5
            np.testing.assert_allclose(obs, rec_j["obs"][i, t], atol=1e-5)
            assert r == pytest.approx(float(rec_j["reward"][i, t]), abs=1e-5)
            assert outcome == rec_j["outcome"][i, t]
            assert (term, trunc) == (
                bool(rec_j["terminated"][i, t]),
                bool(rec_j["truncated"][i, t]),
            )
        assert rec_j["done"][i, len(recs) - 1] and not rec_j["done"][i, : len(recs) - 1].any()
        lengths.append(len(recs))
        outcomes.append(recs[-1][4])
    assert np.mean(lengths) > 5 and len(set(outcomes)) >= 2  # non-trivial episodes


def test_numpy_jax_parity_with_a_drift_current(params):
    config = CorridorConfig(current_max_mps=0.1)
    env = CorridorEnv(config, pool_size=0)
    rng = np.random.default_rng(2)
    # The knob is a disturbance: each layout carries its drawn current (steady: no wander),
    # which the NumPy simulator reads from the layout.
    layouts = env.layouts(0, 32)
    assert env.default_params.disturbance is not None
    assert float(np.max(np.linalg.norm(np.asarray(layouts.current_ned_mps), axis=1))) > 0.02
    actions = rng.choice(7, size=(32, CFG.max_steps), p=ACTION_P).astype(np.int32)
    _, rec_j = jax.tree_util.tree_map(
        np.asarray, _scripted_rollout(env)(layouts, jnp.asarray(actions), env.default_params)
    )
    np_env = NumpyCorridorEnv(config)
    drifted = 0.0
    for i in range(8):
        _, recs = _numpy_episode(
            np_env, jax.tree_util.tree_map(lambda x, i=i: x[i], layouts), actions[i]
        )
        for t, (pos, _, obs, _, outcome, _, _) in enumerate(recs):
            np.testing.assert_allclose(pos, rec_j["pos"][i, t], atol=1e-5)
            np.testing.assert_allclose(obs, rec_j["obs"][i, t], atol=1e-5)
            assert outcome == rec_j["outcome"][i, t]
        # The current really moved the vehicle: compare with the current-free trajectory.
        _, still = _numpy_episode(
            NumpyCorridorEnv(CFG), jax.tree_util.tree_map(lambda x, i=i: x[i], layouts), actions[i]
        )
        drifted = max(drifted, float(np.linalg.norm(recs[0][0] - still[0][0])))
    assert drifted > 1e-3


def test_numpy_jax_reward_parity_with_the_near_miss_penalty(params):
    config = CorridorConfig(near_miss_m=1.5, near_miss_penalty=1.0)
    env = CorridorEnv(config, pool_size=0)
    layouts = env.layouts(0, 16)
    actions = np.random.default_rng(3).choice(7, size=(16, CFG.max_steps), p=ACTION_P)
    _, rec_j = jax.tree_util.tree_map(
        np.asarray,
        _scripted_rollout(env)(layouts, jnp.asarray(actions, jnp.int32), env.default_params),
    )
    _, rec_plain = jax.tree_util.tree_map(
        np.asarray, _SCRIPTED(layouts, jnp.asarray(actions, jnp.int32), params)
    )
    np_env = NumpyCorridorEnv(config)
    penalised = 0
    for i in range(16):
        _, recs = _numpy_episode(
            np_env, jax.tree_util.tree_map(lambda x, i=i: x[i], layouts), actions[i]
        )
        for t, rec in enumerate(recs):
            assert rec[3] == pytest.approx(float(rec_j["reward"][i, t]), abs=1e-5)
            penalised += int(rec_j["reward"][i, t] < rec_plain["reward"][i, t] - 1e-6)
    assert penalised > 0  # some steps came near an obstacle and paid for it


def test_an_observed_pos_std_is_the_filters_and_the_truth_reads_zero():
    from jaxrov import disturbance as D
    from jaxrov import estimator as E

    config = CorridorConfig(observe_pos_std=True)
    env = CorridorEnv(config, pool_size=0)
    est = E.EstimatorParams()
    rough = env.with_disturbance(env.default_params, D.harbour("rough"), est)
    layouts = env.layouts(0, 4, rough)
    obs0, state = _VRESET(env)(layouts, rough)
    sigma0 = np.asarray(jax.vmap(lambda s: E.estimate(s, est)[2])(state.estimate))
    np.testing.assert_allclose(np.asarray(obs0)[:, -1], sigma0 / task.POS_STD_SCALE_M, atol=1e-6)
    assert np.all(sigma0 > 0.5)  # the filter starts at its worst assumed noise
    actions = jnp.full((4,), 3, jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    step = jax.jit(jax.vmap(env.step_env, (0, 0, 0, None)))
    obs1, state1, _, _, info = step(keys, state, actions, rough)
    np.testing.assert_allclose(
        np.asarray(obs1)[:, -1], np.asarray(info["pos_std_m"]) / task.POS_STD_SCALE_M, atol=1e-6
    )
    observe = jax.jit(jax.vmap(env.observe, (0, None)))
    np.testing.assert_allclose(np.asarray(observe(state1, rough)), np.asarray(obs1), atol=1e-5)
    truth = env.with_disturbance(env.default_params, D.harbour("rough"), est, observe_truth=True)
    obs_t, state_t = _VRESET(env)(env.layouts(0, 4, truth), truth)
    assert np.all(np.asarray(obs_t)[:, -1] == 0.0)
    obs_t1 = step(keys, state_t, actions, truth)[0]
    assert np.all(np.asarray(obs_t1)[:, -1] == 0.0)
    # the auto-reset pool's first observations carry the first fix's sigma too
    pooled = env.with_reset_pool(rough, jax.random.PRNGKey(1), 8)
    assert np.all(np.asarray(pooled.reset_pool.obs)[:, -1] == pytest.approx(sigma0[0] / 2.0))


def _VRESET(env):
    return jax.jit(jax.vmap(env.reset_to_layout, (0, None)))


def test_numpy_env_api_and_layout_inputs():
    env = NumpyCorridorEnv(CFG, seed=3)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(3)
    obs = env.reset()
    assert obs.shape == (84,) and obs.dtype == np.float32 and env.step_count == 0
    np.testing.assert_allclose(obs, env.observe())
    assert env.obstacles_ned.shape == (10, 2) and env.obstacle_radii_m.shape == (10,)
    obs, r, term, trunc, info = env.step(3)
    assert env.step_count == 1 and isinstance(r, float) and info["outcome"] in range(5)
    # Same seed, same episodes; the layout can be a dict.
    a, b = NumpyCorridorEnv(CFG, seed=7), NumpyCorridorEnv(CFG, seed=7)
    np.testing.assert_array_equal(a.reset(), b.reset())
    lay = {k: v.copy() for k, v in a.layout.items()}
    np.testing.assert_array_equal(NumpyCorridorEnv(CFG, seed=99).reset(lay), b.observe())
    with pytest.raises(ValueError, match="shape"):
        env.reset({**lay, "obstacles_ned": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="missing"):
        env.reset({"start_pos_ned": np.zeros(2)})
    # Timeout truncation in a short, obstacle-free world.
    short = NumpyCorridorEnv(CorridorConfig(n_obstacles=0, max_steps=5))
    short.reset()
    res = [short.step(3) for _ in range(5)]
    assert [x[3] for x in res] == [False] * 4 + [True] and not any(x[2] for x in res)
    assert res[-1][4]["outcome"] == TIMEOUT
    with pytest.raises(RuntimeError, match="call reset"):
        short.step(3)


def test_numpy_env_never_imports_jax():
    code = (
        "import sys\n"
        "import jaxrov.numpy_env as ne\n"
        "env = ne.NumpyCorridorEnv(seed=0)\n"
        "env.reset()\n"
        "for _ in range(5):\n"
        "    _, _, term, trunc, _ = env.step(3)\n"
        "    if term or trunc:\n"
        "        env.reset()\n"
        "assert 'jax' not in sys.modules, 'jax was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ---- return scale (paper: best return 18.5, worst -8.7) ---------------------------------
def _scripted_layouts():
    """Three layouts in the default world, one obstacle on the centre line (or none), the
    other nine parked far outside: a clear run, an obstacle 2 m ahead, one 7 m ahead."""
    n = CFG.n_obstacles
    parked = np.stack([-100.0 - 10.0 * np.arange(n), np.full(n, -100.0)], -1)
    out = []
    for ahead in (None, 3.0, 8.0):
        obstacles = parked.copy()
        if ahead is not None:
            obstacles[0] = [ahead, 10.0]
        out.append(_layout(CFG, [1.0, 10.0], 0.0, obstacles, np.ones(n)))
    return out


@pytest.mark.parametrize("backend", ["jax", "numpy"])
def test_scripted_returns_have_the_papers_scale(backend, params):
    lays = _scripted_layouts()
    acts = np.full((32, CFG.max_steps), 3, np.int32)  # hold course
    if backend == "jax":
        padded = lays + [lays[0]] * (32 - len(lays))  # the parity test's shapes: no recompile
        layouts = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *padded)
        _, rec = jax.tree_util.tree_map(np.asarray, _SCRIPTED(layouts, jnp.asarray(acts), params))
        ends = [int(np.argmax(rec["done"][i])) for i in range(3)]
        returns = [float(rec["reward"][i, : e + 1].sum()) for i, e in enumerate(ends)]
        outcomes = [int(rec["outcome"][i, e]) for i, e in enumerate(ends)]
    else:
        env = NumpyCorridorEnv(CFG)
        returns, outcomes = [], []
        for lay in lays:
            _, recs = _numpy_episode(env, lay, acts[0])
            returns.append(env.episode_return)
            outcomes.append(recs[-1][4])
    assert outcomes == [SUCCESS, COLLISION, COLLISION]
    # Straight crossing: b_prog * sum of p_t for p = 2/25 .. 24/25, three milestones, B_succ.
    expected = CFG.b_prog * sum(k / 25 for k in range(2, 25)) + 3.0 + CFG.b_succ
    assert returns[0] == pytest.approx(expected, abs=1e-3) and 17.5 < returns[0] < 19.5
    assert returns[1] == pytest.approx(CFG.b_fail)  # immediate collision
    assert -10.0 < returns[2] < -8.5  # early failure after a few steps of progress


def test_obstacle_free_world_samples_and_steps():
    config = CorridorConfig(n_obstacles=0)
    env = CorridorEnv(config, pool_size=0)
    p = env.default_params
    obs, s = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    assert s.obstacles_ned.shape == (0, 2) and obs.shape == (84,)
    assert not np.asarray(obs[2:72]).any() and np.isfinite(np.asarray(obs)).all()


@pytest.mark.slow
def test_unplaceable_clutter_is_refused_not_silently_overlapped():
    # Passes the config's density estimate, but the clearance zones leave too little room.
    cfg = CorridorConfig(
        n_obstacles=14,
        obstacle_radius_range_m=(2.0, 2.5),
        start_clearance_m=8.0,
        gate_clearance_m=8.0,
    )
    env = CorridorEnv(cfg, pool_size=64)
    with pytest.raises(ValueError, match="could not place 14 obstacles"):
        env.layouts(0, 16)
    with pytest.raises(ValueError, match="could not place"):
        _ = env.default_params


@pytest.mark.slow
def test_layout_is_valid_flags_overlap_and_blocked_start():
    from jaxrov.env import layout_is_valid

    cfg = CorridorConfig(n_obstacles=2)
    env = CorridorEnv(cfg, pool_size=0)
    lay = jax.tree_util.tree_map(lambda x: x[0], env.layouts(0, 1))
    assert bool(layout_is_valid(lay, cfg))
    overlapping = lay.replace(obstacles_ned=jnp.stack([lay.obstacles_ned[0]] * 2))
    assert not bool(layout_is_valid(overlapping, cfg))
    at_start = lay.replace(obstacles_ned=lay.obstacles_ned.at[1].set(lay.start_pos_ned + 1.0))
    assert not bool(layout_is_valid(at_start, cfg))


# ---- disturbances (issue 12): the nominal world is pinned, the disturbed one is checked --
from jaxrov import disturbance as D  # noqa: E402
from jaxrov import estimator as E  # noqa: E402
from jaxrov.env import estimated_pose  # noqa: E402

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "env_golden.npz")
GOLDEN_CASES = {"nominal10": 10, "nominal15": 15, "nominal5": 5}


def _golden_check(name, n, disturbed):
    """Replays the fixture (recorded from the env before the disturbances were integrated,
    by tests/data/make_env_golden.py, whose ``record`` this reruns on today's code). The
    nominal world must be bit-identical (observations, rewards, outcomes, poses, auto-resets
    from the pool); the same world through the disturbed step (every disturbance zero, traced)
    has identical outcomes and floats equal to float32 rounding (another XLA program)."""
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "data"))
    import make_env_golden

    g = np.load(GOLDEN)
    gv = {k.split("/", 1)[1]: g[k] for k in g.files if k.startswith(name + "/")}

    def adapt(env, params):
        out = env.with_disturbance(params, D.from_config(env.config))
        assert out.disturbance is not None and out.reset_pool is not None
        return out

    rec = make_env_golden.record(CorridorConfig(n_obstacles=n), adapt if disturbed else None)
    assert gv["terminated"].sum() > 8  # episodes end and auto-reset from the pool
    for nm, v in rec.items():
        if disturbed and v.dtype.kind == "f":
            np.testing.assert_allclose(v, gv[nm], rtol=0, atol=2e-5, err_msg=f"{name} {nm}")
        else:
            np.testing.assert_array_equal(v, gv[nm], err_msg=f"{name} {nm}")


@pytest.mark.parametrize(
    "name",  # one case in the fast lane, every case in the full suite
    [
        n if n == "nominal10" else pytest.param(n, marks=pytest.mark.slow)
        for n in sorted(GOLDEN_CASES)
    ],
)
def test_nominal_world_matches_the_pre_disturbance_env_exactly(name):
    _golden_check(name, GOLDEN_CASES[name], disturbed=False)


@pytest.mark.parametrize("name", ["nominal10", "nominal5"])
@pytest.mark.slow
def test_zero_disturbances_through_the_disturbed_step_match_it_exactly(name):
    _golden_check(name, GOLDEN_CASES[name], disturbed=True)


@pytest.mark.slow
def test_padded_layouts_keep_the_k_obstacle_layouts_and_park_the_rest():
    env = CorridorEnv(CorridorConfig(n_obstacles=20), pool_size=0)
    for k in (5, 15):
        p = env.with_disturbance(env.default_params, D.make_params(obstacle_count=k))
        lay = env.layouts(4, 6, p)
        ref = CorridorEnv(CorridorConfig(n_obstacles=k), pool_size=0).layouts(4, 6)
        np.testing.assert_array_equal(np.asarray(lay.obstacles_ned)[:, :k], ref.obstacles_ned)
        np.testing.assert_array_equal(np.asarray(lay.obstacle_radii_m)[:, :k], ref.obstacle_radii_m)
        assert np.all(np.asarray(lay.obstacle_radii_m)[:, k:] == 0)
        assert np.all(np.asarray(lay.obstacles_ned)[:, k:] == D.PARKED_NED[0])
        assert np.all(np.asarray(lay.disturbance.n_obstacles) == k)
        # Observations ignore the parked slots.
        obs, _ = jax.vmap(env.reset_to_layout, (0, None))(lay, p)
        ref_obs, _ = jax.vmap(ref_env_reset(k), (0, None))(ref, None)
        np.testing.assert_array_equal(np.asarray(obs), np.asarray(ref_obs))


def ref_env_reset(k):
    e = CorridorEnv(CorridorConfig(n_obstacles=k), pool_size=0)
    return lambda lay, _: e.reset_to_layout(lay, e.default_params)


def test_with_disturbance_refuses_bad_combinations():
    env = CorridorEnv(CorridorConfig(), pool_size=0)
    with pytest.raises(ValueError, match="static pad"):
        env.with_disturbance(None, D.make_params(obstacle_count=(5, 20)))
    noisy = CorridorEnv(CorridorConfig(position_noise_std_m=0.5), pool_size=0)
    with pytest.raises(ValueError, match="count twice"):
        noisy.with_disturbance(None, D.make_params())
    p = noisy.with_disturbance()  # the knobs translated, and zeroed in the config
    assert p.config.position_noise_std_m == 0.0
    assert float(p.disturbance.fix_noise_std_m[1]) == 0.5
    with pytest.raises(ValueError, match="disagree"):
        env.reset_to_layout(env.layouts(0, 1), p)


ROBUST_ENV = CorridorEnv(CorridorConfig(n_obstacles=20), pool_size=256)


@functools.partial(jax.jit, static_argnums=(2,))
@chex.assert_max_traces(n=1)
def _robust_run(params, key, n_steps):
    b = 64
    _, state = jax.vmap(ROBUST_ENV.reset, (0, None))(jax.random.split(key, b), params)
    vstep = jax.vmap(ROBUST_ENV.step, (0, 0, 0, None))

    def body(state, k):
        k_a, k_s = jax.random.split(k)
        a = jax.random.randint(k_a, (b,), 0, 7)
        obs, state2, r, term, trunc, info = vstep(jax.random.split(k_s, b), state, a, params)
        true_obs = jax.vmap(
            lambda s: task.observe(
                CorridorConfig(n_obstacles=20),
                s.pos_ned,
                s.heading_rad,
                s.obstacles_ned,
                s.obstacle_radii_m,
            )
        )(state2)
        est_pos, _ = jax.vmap(estimated_pose)(state2)
        rec = dict(
            finite=jnp.all(jnp.isfinite(obs)),
            err=info["estimate_error_m"],
            std=info["pos_std_m"],
            valid=info["fix_valid"],
            done=term | trunc,
            outcome=info["outcome"],
            obs_differs=jnp.any(obs != true_obs, -1),
            est_err_state=jnp.linalg.norm(est_pos - state2.pos_ned, axis=-1),
            k=state2.disturbance.n_obstacles,
        )
        return state2, rec

    return jax.lax.scan(body, state, jax.random.split(key, n_steps))[1]


@pytest.mark.slow
def test_randomised_world_one_program_many_conditions():
    base = ROBUST_ENV.with_disturbance(
        ROBUST_ENV.default_params, D.robust_params(), E.EstimatorParams()
    )
    rec = jax.tree_util.tree_map(np.asarray, _robust_run(base, jax.random.PRNGKey(1), 120))
    assert rec["finite"].all()
    assert set(np.unique(rec["k"])) <= set(range(5, 21)) and len(np.unique(rec["k"])) > 5
    assert (~rec["valid"]).any() and rec["valid"].mean() > 0.8  # dropouts happen, rarely
    assert 0.05 < np.median(rec["err"]) < 1.0  # the estimate is off, by a plausible amount
    assert (rec["std"] > 0).all()
    assert rec["obs_differs"].mean() > 0.5  # the policy sees the estimate, not the truth
    # The same compiled program, a different condition: no recompilation (max_traces=1).
    calm = ROBUST_ENV.with_disturbance(ROBUST_ENV.default_params, D.make_params(obstacle_count=7))
    calm = calm.replace(estimator=base.estimator)
    rec2 = jax.tree_util.tree_map(np.asarray, _robust_run(calm, jax.random.PRNGKey(1), 120))
    assert (rec2["k"] == 7).all() and rec2["valid"].all()
    np.testing.assert_allclose(rec2["est_err_state"], 0.0, atol=2e-5)  # noiseless: exact


def test_course_keeping_crabs_into_the_estimated_current():
    """With ``course_keeping`` the action turns the course over ground and the vehicle
    steers into the current its filter estimates: once the filter has the current, a
    straight step makes good its course exactly (no cross-track drift), where the paper's
    heading steering drifts sideways by the current's cross component; the observation is
    built in the course's frame."""
    from jaxrov import disturbance as D
    from jaxrov import estimator as E

    est = E.EstimatorParams()
    harbour = D.make_params(current_speed_mps=0.2)
    cross = {}
    for keeping in (False, True):
        env = CorridorEnv(CorridorConfig(course_keeping=keeping), pool_size=0)
        p = env.with_disturbance(env.default_params, harbour, est)
        _, state = _VRESET(env)(env.layouts(0, 16, p), p)
        state = state.replace(estimate=state.estimate._replace(drift_ned_mps=state.current_ned_mps))
        course0 = np.asarray(estimated_pose(state)[1])
        keys = jax.random.split(jax.random.PRNGKey(0), 16)
        straight = jnp.full((16,), 3, jnp.int32)
        obs1, state1, *_ = jax.jit(jax.vmap(env.step_env, (0, 0, 0, None)))(
            keys, state, straight, p
        )
        step = np.asarray(state1.pos_ned - state.pos_ned)
        u = np.stack([np.cos(course0), np.sin(course0)], -1)
        cross[keeping] = u[:, 0] * step[:, 1] - u[:, 1] * step[:, 0]
        assert np.all(u[:, 0] * step[:, 0] + u[:, 1] * step[:, 1] > 0.5)  # it went ahead
        if keeping:
            pos, course = estimated_pose(state1)
            np.testing.assert_allclose(np.asarray(course), course0, atol=1e-6)  # straight on
            crab = np.asarray(state1.crab_rad)
            assert np.max(np.abs(crab)) > 0.05  # it steered off its course to hold it
            want = jax.vmap(functools.partial(task.observe, env.config))(
                pos, course, state1.obstacles_ned, state1.obstacle_radii_m
            )
            np.testing.assert_allclose(np.asarray(obs1), np.asarray(want), atol=1e-5)
        else:
            assert state1.course_rad is None and state1.crab_rad is None
    assert np.max(np.abs(cross[False])) > 0.2  # 0.2 m/s for 2 s, across the track
    np.testing.assert_allclose(cross[True], 0.0, atol=2e-5)
