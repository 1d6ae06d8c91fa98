"""USBL fix latency (issue 32): a fix describes the pose ``fix_latency_s`` before it arrives.
The world, the estimator (a delayed-measurement update) and the environment agree on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import disturbance as D
from jaxrov import env as env_mod
from jaxrov import estimator as E

DT = 2.0


def _episode(rng, **fields):
    return D.sample_episode(rng, D.make_params(**fields), DT)


def test_a_late_fix_measures_the_pose_that_far_back_on_the_straight_run():
    rng = np.random.default_rng(0)
    prev = np.array([3.0, 4.0], np.float32)
    now = np.array([3.6, 4.8], np.float32)  # 1 m run in a 2 s decision
    for latency, frac in ((0.0, 0.0), (0.5, 0.25), (1.0, 0.5), (2.0, 1.0), (3.0, 1.0)):
        ep = _episode(rng, fix_latency_s=latency)
        assert float(ep.fix_lag_frac) == pytest.approx(frac)
        fix, _, valid, _ = D.step_fix(rng, ep, D.init_fix_state(ep), now, np.float32(0), prev)
        assert bool(valid)
        np.testing.assert_allclose(fix, now + frac * (prev - now), atol=1e-6)
    # without the pose a decision ago (the first fix: the vehicle waited at the start)
    fix, *_ = D.step_fix(rng, ep, D.init_fix_state(ep), now, np.float32(0))
    np.testing.assert_array_equal(fix, now)


def test_the_latency_is_a_traced_range_and_calm_episodes_have_none():
    rng = np.random.default_rng(1)
    ep = _episode(rng, fix_latency_s=(0.5, 2.0))
    assert 0.5 <= float(ep.fix_latency_s) <= 2.0
    ep = D.sample_episode(rng, D.make_params(fix_latency_s=2.0, calm_prob=1.0), DT)
    assert float(ep.fix_latency_s) == 0.0 and float(ep.fix_lag_frac) == 0.0
    # one compiled fix for every latency; NumPy and JAX from the same draws
    u_ep = rng.random((6, D.N_EPISODE_DRAWS), dtype=np.float32)
    u_fix = rng.random((6, D.N_FIX_DRAWS), dtype=np.float32)
    prev = rng.normal(size=(6, 2)).astype(np.float32)
    now = rng.normal(size=(6, 2)).astype(np.float32)
    head = np.zeros(6, np.float32)
    fix_jx = jax.jit(D.fix_from_draws)
    sizes = []
    for lat in (0.5, 1.7):
        p = D.make_params(fix_latency_s=lat, fix_noise_std_m=0.2)
        ep_np = D.episode_from_draws(u_ep, p, DT)
        out_np = D.fix_from_draws(u_fix, ep_np, D.init_fix_state(ep_np), now, head, prev)
        ep_jx = D.episode_from_draws(jnp.asarray(u_ep), jax.tree.map(jnp.asarray, p), DT)
        out_jx = fix_jx(u_fix, ep_jx, D.init_fix_state(ep_jx), now, head, prev)
        np.testing.assert_allclose(np.asarray(out_jx[0]), out_np[0], atol=1e-5)
        sizes.append(fix_jx._cache_size())  # (shared with other jits of the same function)
    assert sizes[1] == sizes[0]  # another latency: no new compilation


def _track(latency_s, delayed, n=60, seed=0):
    """A vehicle running 0.5 m/s north plus a 0.2 m/s east current the filter must learn;
    fixes ``latency_s`` old with 0.1 m noise. Returns the filter's mean error, last 30."""
    rng = np.random.default_rng(seed)
    p = E.EstimatorParams()
    pos = np.zeros(2, np.float32)
    step = np.array([1.0, 0.0], np.float32)  # commanded per decision
    current = np.array([0.0, 0.2], np.float32)
    s = E.init(pos, np.float32(0.0), p)
    errs = []
    for _ in range(n):
        prev = pos
        pos = (pos + step + DT * current).astype(np.float32)
        s = E.predict(s, step, DT, p)
        seen = pos + (latency_s / DT) * (prev - pos) + rng.normal(0, 0.1, 2).astype(np.float32)
        age = latency_s if delayed else 0.0
        s = E.update(s, seen, np.float32(0.0), True, p, age, step, DT)
        errs.append(float(np.linalg.norm(s.pos_ned - pos)))
    return float(np.mean(errs[-30:])), s


def test_the_delayed_measurement_update_removes_the_lag():
    lagged, _ = _track(2.0, delayed=False)
    delayed, s = _track(2.0, delayed=True)
    # a filter that takes a 2 s old fix for now trails the vehicle by about one decision's run
    assert lagged > 0.7
    assert delayed < 0.15
    np.testing.assert_allclose(s.drift_ned_mps, [0.0, 0.2], atol=0.05)  # the current, learnt
    fresh, _ = _track(0.0, delayed=True)
    assert fresh < 0.15


def test_a_zero_age_is_the_plain_update_bit_for_bit():
    rng = np.random.default_rng(3)
    p = E.EstimatorParams()
    s = E.init(np.zeros(2, np.float32), np.float32(0.0), p)
    s = E.predict(s, np.array([1.0, 0.0], np.float32), DT, p)
    z = rng.normal(size=2).astype(np.float32)
    a = E.update(s, z, np.float32(0.1), True, p)
    b = E.update(s, z, np.float32(0.1), True, p, 0.0, np.array([1.0, 0.0], np.float32), DT)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_the_env_with_a_late_exact_fix_estimates_the_true_pose():
    """Latency alone, an exact fix and an estimate that trusts it: the fix trails the vehicle
    by the latency's share of each step, the delayed update puts the estimate on the truth."""
    env, params = env_mod.make(n_obstacles=10)
    params = env.with_disturbance(params, D.make_params(fix_latency_s=2.0), E.passthrough_params())
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(env.step_env)
    lag, err = [], []
    for i in range(5):
        prev = state.pos_ned
        obs, state, _, done, info = step(jax.random.PRNGKey(i), state, 3, params)
        if bool(done):
            break
        lag.append(float(jnp.linalg.norm(state.fix.last_fix_ned - prev)))
        err.append(float(info["estimate_error_m"]))
    assert len(err) >= 3
    np.testing.assert_allclose(lag, 0.0, atol=1e-5)  # a 2 s old fix: the last decision's pose
    np.testing.assert_allclose(err, 0.0, atol=1e-4)
