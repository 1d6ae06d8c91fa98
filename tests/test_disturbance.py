"""Tests of jaxrov.disturbance: parity, the noiseless defaults, the statistics, masking."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import disturbance as D
from jaxrov import grid, task
from jaxrov.task import CorridorConfig

DT = 2.0
STEP = 1.0

# Jitted once for the JAX side of the tests (eager op-by-op dispatch is slow on a busy CPU).
_fix_jx = jax.jit(D.fix_from_draws)
_drift_jx = jax.jit(D.drift_from_draws, static_argnums=(6, 7))
_step_fix_jx = jax.jit(D.step_fix)
_move_jx = jax.jit(D.drift, static_argnums=(6, 7))
_observe_jx = jax.jit(task.observe, static_argnums=0)
_task_move_jx = jax.jit(task.move, static_argnums=0)
_sample_jx = jax.jit(D.sample_episode, static_argnums=(2, 3))
_classify_jx = jax.jit(task.classify, static_argnums=0)


def _to_jax(tree):
    return jax.tree_util.tree_map(jnp.asarray, tree)


def _assert_tree_close(a, b, rtol=2e-6, atol=2e-6):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype, (x.dtype, y.dtype)
        if x.dtype.kind in "biu":
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


# ---- parity -----------------------------------------------------------------------------
def test_numpy_jax_parity_from_the_same_draws():
    """Episode, fixes and true motion over 30 decisions of 64 episodes: the NumPy and JAX
    evaluations of the one formula agree given the same uniforms."""
    rng = np.random.default_rng(1)
    params = D.training_params()  # the rough ranges and calm episodes
    b = 64
    u_ep = rng.random((b, D.N_EPISODE_DRAWS), dtype=np.float32)
    ep_np = D.episode_from_draws(u_ep, params, DT)
    ep_jx = D.episode_from_draws(jnp.asarray(u_ep), params, DT)
    _assert_tree_close(ep_np, ep_jx)
    fs_np, fs_jx = D.init_fix_state(ep_np), D.init_fix_state(ep_jx)
    pos = np.zeros((b, 2), np.float32)
    head = rng.uniform(-3, 3, b).astype(np.float32)
    cur_np, cur_jx = ep_np.current0_ned_mps, ep_jx.current0_ned_mps
    pos_np, pos_jx, h_np, h_jx = pos, jnp.asarray(pos), head, jnp.asarray(head)
    for _ in range(30):
        uf = rng.random((b, D.N_FIX_DRAWS), dtype=np.float32)
        out_np = D.fix_from_draws(uf, ep_np, fs_np, pos_np, h_np)
        out_jx = _fix_jx(jnp.asarray(uf), ep_jx, fs_jx, pos_jx, h_jx)
        _assert_tree_close(out_np, out_jx, atol=1e-5)
        fs_np, fs_jx = out_np[3], out_jx[3]
        ud = rng.random((b, D.N_DRIFT_DRAWS), dtype=np.float32)
        turn = rng.choice(np.asarray(task.PAPER_ACTION_ANGLES_RAD, np.float32), b)
        pos_np, h_np, cur_np = D.drift_from_draws(ud, ep_np, cur_np, pos_np, h_np, turn, STEP, DT)
        pos_jx, h_jx, cur_jx = _drift_jx(
            jnp.asarray(ud), ep_jx, cur_jx, pos_jx, h_jx, jnp.asarray(turn), STEP, DT
        )
        _assert_tree_close((pos_np, h_np, cur_np), (pos_jx, h_jx, cur_jx), atol=1e-5)


def test_numpy_callers_do_not_need_jax():
    """The NumPy path runs in a fresh interpreter without ever importing JAX."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from jaxrov import disturbance as D, estimator as E\n"
        "rng = np.random.default_rng(0); p = D.robust_params()\n"
        "ep = D.sample_episode(rng, p, 2.0); fs = D.init_fix_state(ep)\n"
        "f, h, v, fs = D.step_fix(rng, ep, fs, np.zeros(2, np.float32), np.float32(0))\n"
        "D.drift(rng, ep, ep.current0_ned_mps, f, h, np.float32(0.2), 1.0, 2.0)\n"
        "s = E.init(f, h, E.EstimatorParams()); s = E.update(s, f, h, v, E.EstimatorParams())\n"
        "assert 'jax' not in sys.modules, 'jax was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ---- the defaults are today's noiseless world -------------------------------------------
def test_defaults_are_exactly_noiseless():
    """Default params: the fix is the truth bit for bit, never stale; the true motion is
    task.move bit for bit; 10 obstacles of the config's radii (NumPy and JAX)."""
    config = CorridorConfig()
    params = D.make_params()
    assert D.as_dict(params) == D.as_dict(D.DisturbanceParams())
    assert D.as_dict(D.from_config(config)) == D.as_dict(params)
    rng = np.random.default_rng(2)
    b = 256
    pos = rng.uniform(0, 20, (b, 2)).astype(np.float32)
    head = rng.uniform(-math.pi, math.pi, b).astype(np.float32)
    turn = rng.choice(np.asarray(config.action_angles_rad, np.float32), b)
    for to in (np.asarray, jnp.asarray):
        key_or_rng = rng if to is np.asarray else jax.random.PRNGKey(3)
        step_fix, move, ref_move, sample = (
            (D.step_fix, D.drift, task.move, D.sample_episode)
            if to is np.asarray
            else (_step_fix_jx, _move_jx, _task_move_jx, _sample_jx)
        )
        ep = sample(key_or_rng, params, DT, (b,))
        np.testing.assert_array_equal(np.asarray(ep.n_obstacles), 10)
        fs = D.init_fix_state(ep)
        p, h, cur = to(pos), to(head), ep.current0_ned_mps
        for t in range(5):
            k = key_or_rng if to is np.asarray else jax.random.fold_in(key_or_rng, t)
            fix, fix_h, valid, fs = step_fix(k, ep, fs, p, h)
            np.testing.assert_array_equal(np.asarray(fix), np.asarray(p))
            np.testing.assert_array_equal(np.asarray(fix_h), np.asarray(h))
            assert np.all(np.asarray(valid))
            ref_p, ref_h = ref_move(config, p, h, to(turn))
            p, h, cur = move(k, ep, cur, p, h, to(turn), config.step_length_m, DT)
            np.testing.assert_array_equal(np.asarray(p), np.asarray(ref_p))
            np.testing.assert_array_equal(np.asarray(h), np.asarray(ref_h))
            np.testing.assert_array_equal(np.asarray(cur), 0.0)


def test_scale_uniform_matches_jax_random_uniform_bounds():
    """The layout sampler can take traced radius bounds and keep today's draws exactly."""
    key = jax.random.PRNGKey(7)
    ref = jax.random.uniform(key, (1000,), minval=0.75, maxval=2.0)
    got = D.scale_uniform(jax.random.uniform(key, (1000,)), jnp.float32(0.75), jnp.float32(2.0))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))


def test_uniforms_from_bits():
    """Each 32-bit word gives its high then its low 16 bits as k / 2**16 in [0, 1)."""
    words = np.asarray([[0x00000000, 0xFFFFFFFF], [0x80000001, 0x0001FFFF]], np.uint32)
    want = np.asarray([[0, 0, 65535, 65535], [32768, 1, 1, 65535]], np.float32) / 65536
    np.testing.assert_array_equal(D.uniforms_from_bits(words), want)
    np.testing.assert_array_equal(np.asarray(D.uniforms_from_bits(jnp.asarray(words))), want)
    u = np.asarray(D.uniforms(jax.random.PRNGKey(0), 15, (4000,)))
    assert u.shape == (4000, 15) and u.min() >= 0 and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.005 and abs(u.var() - 1 / 12) < 0.002


def test_expand_words_is_murmur_over_a_weyl_sequence_and_looks_random():
    """The per-step words: known values (a hand-computed fmix32), NumPy = JAX bit for bit,
    and over 20 000 seeds the 16-bit uniforms they give have uniform moments, no correlation
    between positions in a step nor between neighbouring seeds, and every value in a byte
    histogram within chance."""

    def fmix(h):  # MurmurHash3 fmix32 in Python integers
        h ^= h >> 16
        h = (h * 0x85EBCA6B) & 0xFFFFFFFF
        h ^= h >> 13
        h = (h * 0xC2B2AE35) & 0xFFFFFFFF
        return h ^ (h >> 16)

    seed = np.asarray([[0x12345678, 0x9ABCDEF0]], np.uint32)
    want = [fmix(0x12345678 ^ fmix((0x9ABCDEF0 + i * 0x9E3779B9) & 0xFFFFFFFF)) for i in (1, 2, 3)]
    assert D.expand_words(seed, 3).tolist() == [want]
    seeds = np.asarray(jax.random.bits(jax.random.PRNGKey(3), (20_000, 2), jnp.uint32))
    got = D.expand_words(seeds, 8)
    np.testing.assert_array_equal(np.asarray(D.expand_words(jnp.asarray(seeds), 8)), got)
    u = D.uniforms_from_bits(got).astype(np.float64)  # (20000, 16)
    assert abs(u.mean() - 0.5) < 0.003 and abs(u.var() - 1 / 12) < 0.001
    c = np.corrcoef(u.T)
    assert np.max(np.abs(c - np.eye(16))) < 0.04  # 4 sigma at n = 20 000 is 0.028
    lag = [np.corrcoef(u[:-1, j], u[1:, j])[0, 1] for j in range(16)]
    assert max(abs(x) for x in lag) < 0.04
    hist = np.bincount((got & 0xFF).ravel(), minlength=256)
    expected = got.size / 256
    assert np.sum((hist - expected) ** 2 / expected) < 256 + 6 * np.sqrt(2 * 256)  # chi2


# ---- statistics match the parameters ----------------------------------------------------
def _run_fixes(params, b=2000, t=60, seed=0, pos=None):
    rng = np.random.default_rng(seed)
    ep = D.sample_episode(rng, params, DT, shape=(b,))
    fs = D.init_fix_state(ep)
    pos = np.zeros((b, 2), np.float32) if pos is None else pos
    head = np.zeros(b, np.float32)
    out = []
    for _ in range(t):
        fix, fix_h, valid, fs = D.step_fix(rng, ep, fs, pos, head)
        out.append((fix, fix_h, valid, fs.bias_ned, fs.dropout_left))
    return ep, [np.stack(x) for x in zip(*out, strict=True)]


def test_episode_draws_cover_their_ranges():
    params = D.robust_params()
    ep = D.sample_episode(np.random.default_rng(4), params, DT, shape=(20000,))
    counts = np.bincount(ep.n_obstacles, minlength=21)
    assert counts[:5].sum() == 0 and counts[5:].min() > 0.8 * 20000 / 16  # U{5..20}
    assert ep.fix_noise_std_m.min() >= 0 and ep.fix_noise_std_m.max() <= 1.0
    assert abs(ep.fix_noise_std_m.mean() - 0.5) < 0.01
    speed = np.linalg.norm(ep.current_mean_ned_mps, axis=-1)
    assert speed.max() <= 0.3 + 1e-6 and abs(speed.mean() - 0.15) < 0.005
    assert ep.speed_factor.min() >= 0.8 and ep.speed_factor.max() <= 1.2
    np.testing.assert_allclose(ep.bias_phi, math.exp(-DT / 60.0), rtol=1e-6)


def test_fix_noise_sigma_bias_ar1_outliers_and_dropouts():
    # i.i.d. Gaussian with a fixed sigma per episode.
    ep, (fix, _, valid, _, _) = _run_fixes(D.make_params(fix_noise_std_m=0.4), b=2000, t=20)
    err = fix.reshape(-1, 2)
    np.testing.assert_allclose(err.std(0), 0.4, rtol=0.02)
    assert abs(np.corrcoef(fix[1:, :, 0].ravel(), fix[:-1, :, 0].ravel())[0, 1]) < 0.02
    assert valid.all()
    # AR(1) bias: stationary sigma and lag-k autocorrelation phi^k.
    ep, (fix, _, _, bias, _) = _run_fixes(
        D.make_params(bias_std_m=0.3, bias_tau_s=10.0), b=2000, t=40
    )
    phi = math.exp(-DT / 10.0)
    np.testing.assert_allclose(bias.reshape(-1, 2).std(0), 0.3, rtol=0.03)
    for lag in (1, 3):
        r = np.corrcoef(bias[lag:, :, 0].ravel(), bias[:-lag, :, 0].ravel())[0, 1]
        assert abs(r - phi**lag) < 0.02, (lag, r, phi**lag)
    np.testing.assert_array_equal(fix, bias)  # no other noise on: the fix is truth + bias
    # Outliers: rate and jump magnitudes.
    ep, (fix, _, _, _, _) = _run_fixes(
        D.make_params(outlier_prob=0.05, outlier_jump_m=(2.0, 5.0)), b=2000, t=20
    )
    jump = np.linalg.norm(fix, axis=-1)
    hit = jump > 0
    assert abs(hit.mean() - 0.05) < 0.005
    assert jump[hit].min() >= 2.0 - 1e-5 and jump[hit].max() <= 5.0 + 1e-5
    assert abs(jump[hit].mean() - 3.5) < 0.05
    # Dropouts: start rate among fixes not already dropped, lengths U{1..N}, last fix reused.
    n_max = 3
    ep, (fix, _, valid, _, left) = _run_fixes(
        D.make_params(fix_noise_std_m=0.1, dropout_prob=0.1, dropout_max_steps=n_max),
        b=2000,
        t=60,
    )
    assert valid[0].all()  # nothing to reuse before the first fix
    starts = ~valid[1:] & valid[:-1]  # a dropout may start only after a fresh fix
    assert abs(starts.sum() / valid[:-1].sum() - 0.1) < 0.005
    stale = ~valid[1:]
    np.testing.assert_array_equal(fix[1:][stale], fix[:-1][stale])  # the last fix, reused
    assert (fix[1:][valid[1:]] != fix[:-1][valid[1:]]).all()  # a fresh fix is new
    # Lengths of the stale runs: U{1..N}, never longer.
    runs = []
    for e in range(500):
        r = 0
        for v in valid[:, e]:
            if not v:
                r += 1
            elif r:
                runs.append(r)
                r = 0
    counts = np.bincount(runs, minlength=n_max + 1)
    assert counts[0] == 0 and len(counts) == n_max + 1, counts
    np.testing.assert_allclose(counts[1:] / counts.sum(), 1 / n_max, atol=0.04)


def test_heading_noise_and_motion_disturbances():
    rng = np.random.default_rng(5)
    b = 20000
    sh = math.radians(3.0)
    params = D.make_params(
        heading_fix_noise_std_rad=sh,
        heading_exec_noise_std_rad=0.05,
        speed_factor=(0.8, 1.2),
        current_speed_mps=0.2,
        current_wander_std_mps=0.05,
        current_tau_s=20.0,
    )
    ep = D.sample_episode(rng, params, DT, shape=(b,))
    fs = D.init_fix_state(ep)
    h = np.full(b, 3.1, np.float32)  # near +-pi: the reported heading is wrapped
    _, fix_h, _, _ = D.step_fix(rng, ep, fs, np.zeros((b, 2), np.float32), h)
    err = grid.wrap_angle(fix_h.astype(np.float64) - 3.1)
    assert np.all((fix_h >= -math.pi) & (fix_h < math.pi))
    np.testing.assert_allclose(err.std(), sh, rtol=0.03)
    pos = np.zeros((b, 2), np.float32)
    head = np.zeros(b, np.float32)
    cur = ep.current0_ned_mps
    p2, h2, cur2 = D.drift(rng, ep, cur, pos, head, np.zeros(b, np.float32), STEP, DT)
    np.testing.assert_allclose(grid.wrap_angle(h2).std(), 0.05, rtol=0.03)
    through_water = p2 - DT * cur
    np.testing.assert_allclose(
        np.linalg.norm(through_water, axis=-1), ep.speed_factor * STEP, rtol=1e-5
    )
    # The current wanders around its per-episode mean: AR(1) with the given sigma and tau.
    curs = [cur]
    for _ in range(30):
        _, _, cur = D.drift(rng, ep, cur, pos, head, np.zeros(b, np.float32), STEP, DT)
        curs.append(cur)
    dev = np.stack(curs) - ep.current_mean_ned_mps
    np.testing.assert_allclose(dev.reshape(-1, 2).std(0), 0.05, rtol=0.03)
    r = np.corrcoef(dev[1:, :, 1].ravel(), dev[:-1, :, 1].ravel())[0, 1]
    assert abs(r - math.exp(-DT / 20.0)) < 0.02
    np.testing.assert_allclose(np.linalg.norm(ep.current_mean_ned_mps, axis=-1), 0.2, rtol=1e-5)


# ---- padded obstacles -------------------------------------------------------------------
def test_masked_obstacles_are_invisible_to_the_rules():
    """A layout of k obstacles padded to 20 gives the same observation and outcomes as the
    unpadded layout, for every k (NumPy and JAX), against a brute-force reference."""
    config = CorridorConfig(n_obstacles=20)
    rng = np.random.default_rng(6)
    k_pad = 20
    centres = rng.uniform((0, 0), (25, 20), (k_pad, 2)).astype(np.float32)
    radii = rng.uniform(0.75, 2.0, k_pad).astype(np.float32)
    pos = rng.uniform((2, 2), (23, 18), (64, 2)).astype(np.float32)
    head = rng.uniform(-math.pi, math.pi, 64).astype(np.float32)
    new = pos + 1.5 * grid.unit_vectors(head)
    for k in (0, 1, 7, 20):
        mask = D.obstacle_mask(np.int32(k), k_pad)
        assert mask.shape == (k_pad,) and mask.sum() == k
        c_m, r_m = D.mask_obstacles(centres, radii, mask)
        np.testing.assert_array_equal(c_m[k:], np.broadcast_to(D.PARKED_NED, (k_pad - k, 2)))
        np.testing.assert_array_equal(r_m[k:], 0.0)
        for to in (np.asarray, jnp.asarray) if k == 7 else (np.asarray,):
            observe, classify = (
                (task.observe, task.classify) if to is np.asarray else (_observe_jx, _classify_jx)
            )
            c, r = D.mask_obstacles(to(centres), to(radii), D.obstacle_mask(to(np.int32(k)), 20))
            np.testing.assert_array_equal(np.asarray(c), c_m)
            ck, rk = to(centres[None, :k]), to(radii[None, :k])
            obs = observe(config, to(pos), to(head), c[None], r[None])
            ref_obs = observe(config, to(pos), to(head), ck, rk)  # each backend vs itself
            np.testing.assert_array_equal(np.asarray(obs), np.asarray(ref_obs))
            out = classify(config, to(pos), to(new), c[None], r[None])
            ref_out = np.asarray(classify(config, to(pos), to(new), ck, rk))
            np.testing.assert_array_equal(np.asarray(out), ref_out)
        assert k == 0 or (ref_out == task.COLLISION).any() or k < 7  # the case bites
    batch = D.obstacle_mask(np.asarray([0, 3, 20]), k_pad)
    np.testing.assert_array_equal(batch.sum(-1), [0, 3, 20])


# ---- compiled once, vmapped, validated ----------------------------------------------------
@jax.jit
@chex.assert_max_traces(n=1)
def _jit_rollout(key, params):
    """20 decisions of one episode: sample, fix, move (a scan), under jit."""
    k_ep, k_run = jax.random.split(key)
    ep = D.sample_episode(k_ep, params, DT)

    def body(carry, k):
        fs, pos, head, cur = carry
        k_f, k_d = jax.random.split(k)
        fix, fix_h, valid, fs = D.step_fix(k_f, ep, fs, pos, head)
        pos, head, cur = D.drift(k_d, ep, cur, pos, head, jnp.float32(0.1), STEP, DT)
        return (fs, pos, head, cur), (fix, valid)

    init = (D.init_fix_state(ep), jnp.zeros(2), jnp.float32(0.0), ep.current0_ned_mps)
    _, (fix, valid) = jax.lax.scan(body, init, jax.random.split(k_run, 20))
    return ep.n_obstacles, fix, valid


def test_compiles_once_across_params_and_vmaps_over_a_sweep():
    """Different values (noiseless, robust, a sweep point) reuse one compiled program; the
    same program vmaps over a stacked sweep and matches the one-by-one calls."""
    key = jax.random.PRNGKey(0)
    sweep = [D.sweep_value(D.make_params(), "position_noise_std_m", v) for v in (0.0, 0.5, 1.0)]
    outs = [_jit_rollout(key, p) for p in [D.make_params(), D.robust_params(), *sweep]]
    # Noiseless: consecutive fixes are exactly one commanded step apart; robust: not.
    steps = np.linalg.norm(np.diff(np.asarray(outs[0][1]), axis=0), axis=-1)
    np.testing.assert_allclose(steps, STEP, rtol=1e-5)
    assert np.abs(np.linalg.norm(np.diff(np.asarray(outs[1][1]), axis=0), axis=-1) - 1).max() > 0.1
    n_obs, fix, valid = jax.vmap(_jit_rollout, in_axes=(None, 0))(key, D.stack(sweep))
    assert fix.shape == (3, 20, 2) and n_obs.shape == (3,)
    for i, o in enumerate(outs[2:]):
        np.testing.assert_allclose(np.asarray(fix[i]), np.asarray(o[1]), rtol=1e-6, atol=1e-6)


def test_calm_episodes_are_noiseless_and_leave_rough_ones_bit_for_bit():
    """``calm_prob``: that share of the episodes draws no error, no current and the commanded
    speed (its obstacle count still drawn); the other episodes are exactly those of
    ``calm_prob = 0`` from the same uniforms (NumPy and JAX)."""
    config = CorridorConfig()
    mixed_p = D.training_params()
    # The training distribution is the rough harbour with calm episodes and its own counts.
    rough_p = D.replace(D.robust_params(), obstacle_count=mixed_p.obstacle_count)
    assert D.as_dict(D.replace(mixed_p, calm_prob=0.0)) == D.as_dict(rough_p)
    assert list(mixed_p.obstacle_count) == list(D.TRAINING_OBSTACLE_COUNT)
    calm_prob = np.float32(D.TRAINING_CALM_PROB)
    assert rough_p.calm_prob == 0.0 and mixed_p.calm_prob == calm_prob
    b = 20000
    u = np.random.default_rng(7).random((b, D.N_EPISODE_DRAWS), dtype=np.float32)
    for to in (np.asarray, jnp.asarray):
        rough, mixed = (D.episode_from_draws(to(u), p, DT) for p in (rough_p, mixed_p))
        calm = u[:, 14] < calm_prob
        assert abs(calm.mean() - calm_prob) < 0.015
        for name, r, m in zip(D.EpisodeDisturbance._fields, rough, mixed, strict=True):
            r, m = np.asarray(r), np.asarray(m)
            np.testing.assert_array_equal(m[~calm], r[~calm], err_msg=name)
            if name in ("n_obstacles", "bias_phi", "current_phi", "dropout_max_steps") or (
                name.startswith("outlier_jump")
            ):
                np.testing.assert_array_equal(m[calm], r[calm], err_msg=name)
            else:
                np.testing.assert_array_equal(m[calm], 1.0 if name == "speed_factor" else 0.0)
        assert np.asarray(rough.fix_noise_std_m)[calm].max() > 0.9  # rough had drawn noise
    # A calm episode's fix is the truth and its motion task.move, bit for bit.
    ep = D.episode_from_draws(u[calm][:256], mixed_p, DT)
    rng = np.random.default_rng(8)
    pos = rng.uniform(0, 20, (256, 2)).astype(np.float32)
    head = rng.uniform(-math.pi, math.pi, 256).astype(np.float32)
    turn = rng.choice(np.asarray(config.action_angles_rad, np.float32), 256)
    fix, fix_h, valid, _ = D.step_fix(rng, ep, D.init_fix_state(ep), pos, head)
    np.testing.assert_array_equal(fix, pos)
    np.testing.assert_array_equal(fix_h, head)
    assert valid.all()
    p, h, cur = D.drift(rng, ep, ep.current0_ned_mps, pos, head, turn, config.step_length_m, DT)
    ref_p, ref_h = task.move(config, pos, head, turn)
    np.testing.assert_array_equal(p, ref_p)
    np.testing.assert_array_equal(h, ref_h)
    np.testing.assert_array_equal(cur, 0.0)
    with pytest.raises(ValueError, match="calm_prob is a probability"):
        D.make_params(calm_prob=1.5)
    with pytest.raises(ValueError, match="calm_prob is a scalar"):
        D.make_params(calm_prob=(0.1, 0.2))


def test_sweep_names_and_validation():
    p = D.sweep_value(D.make_params(), "current_max_mps", 0.2)
    np.testing.assert_allclose(p.current_speed_mps, (0.0, 0.2))
    p = D.sweep_value(p, "position_noise_std_m", 0.5)
    np.testing.assert_allclose(p.fix_noise_std_m, (0.5, 0.5))
    p = D.sweep_value(p, "obstacles", 15)
    assert p.obstacle_count.dtype == np.int32 and p.obstacle_count.tolist() == [15, 15]
    p = D.sweep_value(p, "bias_tau_s", 30)
    assert float(p.bias_tau_s) == 30.0
    with pytest.raises(ValueError, match="unknown disturbance parameter"):
        D.sweep_value(p, "fog_density", 1.0)
    with pytest.raises(ValueError, match="lo <= hi"):
        D.make_params(fix_noise_std_m=(1.0, 0.5))
    with pytest.raises(ValueError, match="probability"):
        D.make_params(outlier_prob=1.5)
    with pytest.raises(ValueError, match=">= 0"):
        D.make_params(current_speed_mps=-0.1)
    with pytest.raises(ValueError, match="whole numbers"):
        D.make_params(obstacle_count=(5, 7.5))
    with pytest.raises(ValueError, match="is a scalar"):
        D.make_params(bias_tau_s=(1.0, 2.0))


def test_jax_key_properties_phase_2_relies_on():
    """Two properties of JAX's (partitionable) threefry that let the wired env keep today's
    draws exactly: padding the obstacle scan from K to k_pad keys leaves the first K keys
    (so the first K slots of a padded layout are today's K-obstacle layout), and word 0 of
    ``bits(key, (3,))`` is ``bits(key, ())`` (today's reset-pool index), so one draw can
    serve the pool index and seed the 16 disturbance uniforms. A JAX upgrade that breaks either
    fails here first."""
    key = jax.random.PRNGKey(11)
    np.testing.assert_array_equal(
        np.asarray(jax.random.key_data(jax.random.split(key, 10))),
        np.asarray(jax.random.key_data(jax.random.split(key, 20)[:10])),
    )
    one = jax.random.bits(key, (), jnp.uint32)
    three = jax.random.bits(key, (3,), jnp.uint32)
    assert int(one) == int(three[0])
