"""Tests of jaxrov.estimator: it beats the raw fix, rejects multipath, is calibrated, is the
fix itself in passthrough, and the NumPy and JAX runs agree; jit once, vmap."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxrov import disturbance as D
from jaxrov import estimator as E
from jaxrov import grid

DT = 2.0
STEP = 1.0


def simulate(dparams, eparams, b=1000, t=60, turn_rad=0.0, seed=0, inject=None):
    """Fly ``b`` vehicles for ``t`` decisions through the disturbances (NumPy), filtering.

    The estimator predicts with the step commanded from its own heading estimate (the
    vehicle executes the turn from its true heading), as in the environment and on the
    vehicle. ``inject(step, fix) -> fix`` tampers with the fixes. Returns a dict of
    ``(t, b, ...)`` arrays."""
    rng = np.random.default_rng(seed)
    ep = D.sample_episode(rng, dparams, DT, (b,))
    fs = D.init_fix_state(ep)
    pos = np.tile(np.asarray([2.0, 10.0], np.float32), (b, 1))
    head = np.zeros(b, np.float32)
    cur = ep.current0_ned_mps
    fix, fix_h, valid, fs = D.step_fix(rng, ep, fs, pos, head)
    st = E.init(fix, fix_h, eparams)
    turn = np.full(b, turn_rad, np.float32)
    rec = {k: [] for k in ("truth", "fix", "valid", "est", "std", "p_pp", "rejects", "head")}
    for i in range(t):
        _, est_h, _, _ = E.estimate(st, eparams)
        u = STEP * grid.unit_vectors(grid.wrap_angle(est_h + turn))
        st = E.predict(st, u, DT, eparams, turn)
        rec["p_pp"].append(st.p_pp)
        pos, head, cur = D.drift(rng, ep, cur, pos, head, turn, STEP, DT)
        fix, fix_h, valid, fs = D.step_fix(rng, ep, fs, pos, head)
        if inject is not None:
            fix = inject(i, fix)
        st = E.update(st, fix, fix_h, valid, eparams)
        est, est_h, std, _ = E.estimate(st, eparams)
        for k, v in (("truth", pos), ("fix", fix), ("valid", valid), ("est", est), ("std", std)):
            rec[k].append(v)
        rec["rejects"].append(st.rejects)
        rec["head"].append(grid.wrap_angle(est_h - head))
    return {k: np.stack(v) for k, v in rec.items()}


def _rmse(a, b, burn=10):
    return float(np.sqrt(np.mean(np.sum((a[burn:] - b[burn:]) ** 2, axis=-1))))


HARBOUR = D.make_params(
    fix_noise_std_m=0.5,
    bias_std_m=0.1,
    outlier_prob=0.05,
    outlier_jump_m=(2.0, 5.0),
    current_speed_mps=0.1,
    heading_fix_noise_std_rad=math.radians(2.0),
    heading_exec_noise_std_rad=math.radians(2.0),
)


def test_beats_the_raw_fix_on_straight_and_turning_tracks():
    """Gaussian noise + bias + multipath outliers + a current: the estimate's RMSE is well
    under the raw fix's, on a straight line and on a circle (0.15 rad per decision)."""
    eparams = E.EstimatorParams()
    for turn in (0.0, 0.15):
        r = simulate(HARBOUR, eparams, b=500, t=50, turn_rad=turn, seed=1)
        raw, est = _rmse(r["fix"], r["truth"]), _rmse(r["est"], r["truth"])
        assert est < 0.5 * raw, (turn, est, raw)
        assert est < 0.45, (turn, est)
        # Multipath: the raw fix is > 1.5 m off at ~6 % of decisions, the estimate at a
        # few in ten thousand (an outlier accepted early, until the filter restarts).
        err = np.linalg.norm(r["est"] - r["truth"], axis=-1)[10:]
        raw_far = np.mean(np.linalg.norm(r["fix"] - r["truth"], axis=-1)[10:] > 1.5)
        assert raw_far > 0.04 and np.mean(err > 1.5) < 0.05 * raw_far, (raw_far, err)
        assert np.quantile(err, 0.999) < 2.0
        assert np.sqrt(np.mean(r["head"][10:] ** 2)) < math.radians(2.5)


def test_rejects_injected_multipath_jumps_and_reacquires_after_a_real_offset():
    quiet = D.make_params(fix_noise_std_m=0.1)
    eparams = E.EstimatorParams()
    jump = np.asarray([3.0, -2.5], np.float32)  # a 3.9 m multipath jump at one decision

    def one_jump(i, fix):
        return fix + jump if i == 25 else fix

    r = simulate(quiet, eparams, b=200, t=30, seed=2, inject=one_jump)
    err = np.linalg.norm(r["est"] - r["truth"], axis=-1)
    assert err[25].max() < 0.5, err[25].max()  # the jump did not move the estimate
    assert (r["rejects"][25] == 1).all() and (r["rejects"][26] == 0).all()
    # A persistent offset (the fix was right, the filter wrong): trusted after max_rejects.
    n = int(eparams.max_rejects)

    def offset(i, fix):
        return fix + jump if i >= 20 else fix

    r = simulate(quiet, eparams, b=200, t=30, seed=3, inject=offset)
    assert (r["rejects"][20 : 20 + n] == np.arange(1, n + 1)[:, None]).all()
    moved = np.linalg.norm(r["est"] - (r["truth"] + jump), axis=-1)
    assert moved[20 + n :].max() < 0.5, moved[20 + n :].max()


def test_reported_sigma_is_calibrated():
    """A world the filter models exactly (white fix noise of known sigma, a constant
    current, no process noise): the normalised squared errors average 1 per axis. With the
    sigma unknown (assumed 2x too large) the adapted fix noise recovers it: calibrated again
    after ~40 decisions. (With the default, larger process noise the filter errs on the
    cautious side: see the harbour test.)"""
    world = D.make_params(fix_noise_std_m=0.3, current_speed_mps=0.1)
    eparams = E.make_params(
        fix_std_m=0.3,
        adapt_rate=0.0,
        bias_std_m=0.0,
        step_std_m=0.0,
        step_std_frac=0.0,
        drift_walk_mps=0.0,
    )
    r = simulate(world, eparams, b=2000, t=40, seed=4)
    nees = np.sum((r["est"] - r["truth"]) ** 2, -1) / r["std"] ** 2 / 2.0
    assert 0.9 < nees[10:].mean() < 1.1, nees[10:].mean()
    assert _rmse(r["est"], r["truth"]) < 0.5 * _rmse(r["fix"], r["truth"])
    adaptive = eparams._replace(fix_std_m=np.float32(0.6), adapt_rate=np.float32(0.05))
    r = simulate(world, adaptive, b=2000, t=60, seed=5)
    nees = np.sum((r["est"] - r["truth"]) ** 2, -1) / r["std"] ** 2 / 2.0
    assert nees[:10].mean() < 0.5  # starts over-cautious (sigma assumed 0.6 m)
    assert 0.75 < nees[40:].mean() < 1.25, nees[40:].mean()


def test_dropouts_only_predict_and_the_uncertainty_grows():
    world = D.make_params(fix_noise_std_m=0.3, dropout_prob=0.2, dropout_max_steps=3)
    eparams = E.make_params(fix_std_m=0.3, adapt_rate=0.0)
    r = simulate(world, eparams, b=500, t=40, seed=6)
    stale = ~r["valid"]
    assert stale[10:].mean() > 0.2
    # A stale fix only predicts: the reported uncertainty grows over every stale decision.
    grew = r["std"][1:][stale[1:]] > r["std"][:-1][stale[1:]]
    assert grew.all()
    std_stale, std_fresh = r["std"][10:][stale[10:]].mean(), r["std"][10:][~stale[10:]].mean()
    assert std_stale > std_fresh
    assert _rmse(r["est"], r["truth"]) < 0.45


def test_passthrough_is_the_fix_bit_for_bit():
    """In the noiseless world, with passthrough params, the estimate is the fix (= the
    truth) exactly, even with a current the filter does not know about."""
    world = D.make_params(current_speed_mps=0.2)
    r = simulate(world, E.passthrough_params(), b=200, t=30, turn_rad=0.3, seed=7)
    np.testing.assert_array_equal(r["est"], r["fix"])
    np.testing.assert_array_equal(r["est"], r["truth"])
    assert (r["head"] == 0).all()


# ---- the same filter on JAX ------------------------------------------------------------
def _filter_scan(fixes, fix_h, valid, steps, turns, params):
    """The filter over recorded fixes ``(T, ...)`` under jit/scan (any leading batch)."""
    st0 = E.init(fixes[0], fix_h[0], params)

    def body(st, x):
        z, zh, v, u, dth = x
        st = E.predict(st, u, DT, params, dth)
        st = E.update(st, z, zh, v, params)
        pos, h, std, _ = E.estimate(st, params)
        return st, (pos, h, std, st.rejects)

    _, out = jax.lax.scan(body, st0, (fixes[1:], fix_h[1:], valid[1:], steps, turns))
    return out


_jax_filter = jax.jit(chex.assert_max_traces(_filter_scan, n=1))
_jax_filter_per_episode = jax.jit(jax.vmap(_filter_scan, in_axes=(1, 1, 1, 1, 1, None)))


def _recorded_inputs(b=64, t=40, seed=8):
    rng = np.random.default_rng(seed)
    ep = D.sample_episode(rng, D.robust_params(), DT, (b,))
    fs = D.init_fix_state(ep)
    pos = np.zeros((b, 2), np.float32)
    head = np.zeros(b, np.float32)
    cur = ep.current0_ned_mps
    fixes, fix_hs, valids, steps, turns = [], [], [], [], []
    for i in range(t + 1):
        if i:
            turn = rng.choice(np.radians([-45, -15, 0, 15, 45]).astype(np.float32), b)
            steps.append(STEP * grid.unit_vectors(head + turn).astype(np.float32))
            turns.append(turn)
            pos, head, cur = D.drift(rng, ep, cur, pos, head, turn, STEP, DT)
        f, fh, v, fs = D.step_fix(rng, ep, fs, pos, head)
        fixes.append(f)
        fix_hs.append(fh)
        valids.append(v)
    return tuple(np.stack(x) for x in (fixes, fix_hs, valids, steps, turns))


def _numpy_filter(fixes, fix_h, valid, steps, turns, params):
    st = E.init(fixes[0], fix_h[0], params)
    out = []
    for i in range(1, len(fixes)):
        st = E.predict(st, steps[i - 1], DT, params, turns[i - 1])
        st = E.update(st, fixes[i], fix_h[i], valid[i], params)
        pos, h, std, _ = E.estimate(st, params)
        out.append((pos, h, std, st.rejects))
    return tuple(np.stack(x) for x in zip(*out, strict=True))


def test_numpy_jax_parity_jit_once_and_vmap():
    """The filter gives the same estimates on NumPy and under jit/scan on JAX; a second
    parameter set reuses the compiled program; vmap over episodes matches the batch."""
    inputs = _recorded_inputs()
    params = E.EstimatorParams()
    ref = _numpy_filter(*inputs, params)
    got = _jax_filter(*(jnp.asarray(x) for x in inputs), params)
    for a, b in zip(ref[:3], got[:3], strict=True):
        np.testing.assert_allclose(np.asarray(b), a, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(got[3]), ref[3])
    assert ref[3].max() >= 1  # the robust world's outliers were gated out somewhere
    # New values, same structure: no retrace (assert_max_traces would raise).
    other = E.make_params(fix_std_m=0.8, gate_chi2=9.21, adapt_rate=0.0)
    got2 = _jax_filter(*(jnp.asarray(x) for x in inputs), other)
    assert not np.allclose(np.asarray(got2[0]), np.asarray(got[0]))
    # vmap over the episode axis (moved to the front) equals the batched call.
    per_ep = _jax_filter_per_episode(*(jnp.asarray(x) for x in inputs), params)
    np.testing.assert_allclose(
        np.asarray(per_ep[0]), np.swapaxes(np.asarray(got[0]), 0, 1), rtol=1e-6, atol=1e-6
    )


def test_bad_params_are_refused():
    import pytest

    with pytest.raises(ValueError, match="unknown estimator parameter"):
        E.make_params(fix_sigma=0.3)
    with pytest.raises(ValueError, match="fix_std_min_m <= fix_std_m"):
        E.make_params(fix_std_m=0.01)
    with pytest.raises(ValueError, match="adapt_rate"):
        E.make_params(adapt_rate=2.0)
    with pytest.raises(ValueError, match=">= 0"):
        E.make_params(step_std_m=-1.0)
