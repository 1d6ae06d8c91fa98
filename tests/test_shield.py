"""The safety shield (jaxrov.shield): the look-ahead against brute-force enumeration of action
sequences, zero collisions in the true world for shielded random proposals, the choice of a
replacement, the masked categorical, NumPy/JAX parity, one compilation, vmap."""

import functools
import itertools
import math
import os
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import distributions, shield, task
from jaxrov.env import CorridorEnv
from jaxrov.numpy_env import NumpyCorridorEnv, sample_layout
from jaxrov.task import COLLISION, OUT_OF_AREA, CorridorConfig

CFG = CorridorConfig()
SH = shield.ShieldConfig()
# Scale the episode-level tests: JAXROV_SHIELD_EPISODES=2000 for a long run.
N_EPISODES = int(os.environ.get("JAXROV_SHIELD_EPISODES", "128"))


def _random_state(rng, config=CFG, n_layouts_seed=None):
    """A layout (NumPy sampler) and a random free position/heading in the workspace."""
    lay = sample_layout(rng, config)
    obs, rad = lay["obstacles_ned"], lay["obstacle_radii_m"]
    lo, hi = config.workspace.min(0), config.workspace.max(0)
    while True:
        p = rng.uniform(lo + 0.3, hi - 0.3).astype(np.float32)
        if np.all(np.linalg.norm(obs - p, axis=-1) > rad + config.safety_radius_m + 0.05):
            return p, np.float32(rng.uniform(-np.pi, np.pi)), obs, rad


# ---- an independent brute-force definition (float64, plain loops) --------------------
def _seg_clear(a, b, obs, rad_inf):
    best = np.inf
    d = b - a
    for c, r in zip(obs, rad_inf, strict=True):
        s = np.clip(np.dot(c - a, d) / max(np.dot(d, d), 1e-12), 0.0, 1.0)
        best = min(best, np.linalg.norm(a + s * d - c) - r)
    return best


def _crosses_gate(a, b, g0, g1):
    def cross(u, v):
        return u[0] * v[1] - u[1] * v[0]

    d, e = b - a, g1 - g0
    den = cross(d, e)
    if abs(den) < 1e-12:
        return False
    t = cross(g0 - a, e) / den
    s = cross(g0 - a, d) / den
    return 0 <= t <= 1 and 0 <= s <= 1


def _walls_bf(p, config):
    """Distance inside the rectangle's walls, the gate opening excepted (its posts count)."""
    (n0, e0), (n1, e1) = config.workspace.min(0), config.workspace.max(0)
    g0, g1 = config.gate.astype(np.float64)
    d_exit = n1 - p[0]
    if min(g0[1], g1[1]) <= p[1] <= max(g0[1], g1[1]) and d_exit >= 0:
        d_exit = min(np.linalg.norm(p - g0), np.linalg.norm(p - g1))
    return min(p[0] - n0, p[1] - e0, e1 - p[1], d_exit)


def _step_bf(a, b, obs, rad_inf, config):
    g0, g1 = config.gate.astype(np.float64)
    through = _crosses_gate(a, b, g0, g1)
    c = _seg_clear(a, b, obs, rad_inf)
    return (c if through else min(c, _walls_bf(b, config))), through


def _move_bf(p, h, dtheta, config, drift=(0.0, 0.0)):
    h = h + dtheta
    step = config.step_length_m * np.array([np.cos(h), np.sin(h)])
    return p + step + config.decision_period_s * np.asarray(drift, np.float64), h


def _loop_bf(p, h, obs, rad_inf, config, drift=(0.0, 0.0)):
    """The better holding pattern's disc: the calm loop's circumscribed disc, swept over the
    loop's drift (a drifting loop's corner i is shifted by i D): a capsule."""
    best = -np.inf
    sweep = 8.0 * config.decision_period_s * np.asarray(drift, np.float64)  # 8 steps
    for turn in (-np.pi / 4, np.pi / 4):
        q, hh, corners = p, h, []
        for _ in range(8):
            q, hh = _move_bf(q, hh, turn, config)
            corners.append(q)
        corners = np.array(corners)
        c = corners.mean(0)
        r = np.max(np.linalg.norm(corners - c, axis=-1))
        disc = (
            min(
                _seg_clear(c, c + sweep, obs, rad_inf + r) + r,
                _walls_bf(c, config),
                _walls_bf(c + sweep, config),
            )
            - r
        )
        best = max(best, disc)
    return best


def _backup_bf(p, h, obs, rad_inf, config, m_max, drift=(0.0, 0.0)):
    best = -np.inf
    for m in range(m_max + 1):
        q, worst, done = p, np.inf, False
        for _ in range(m):
            q2, _ = _move_bf(q, h, 0.0, config, drift)
            c, through = _step_bf(q, q2, obs, rad_inf, config)
            worst = min(worst, c)
            q = q2
            if through:
                done = True
                break
        if not done:
            worst = min(worst, _loop_bf(q, h, obs, rad_inf, config, drift))
        best = max(best, worst)
    return best


def brute_force_clearance(config, sh, pos, heading, obs, rad, drift=(0.0, 0.0)):
    """k-step clearance per first action by enumerating all A**(k+1) action sequences,
    every step drifting by ``decision_period_s * drift``."""
    angles = np.asarray(config.action_angles_rad, np.float64)
    rad_inf = np.asarray(rad, np.float64) + config.safety_radius_m
    obs = np.asarray(obs, np.float64)
    out = np.full(len(angles), -np.inf)
    for seq in itertools.product(range(len(angles)), repeat=sh.lookahead_steps + 1):
        p, h, worst, done = np.asarray(pos, np.float64), float(heading), np.inf, False
        for a in seq:
            p2, h = _move_bf(p, h, angles[a], config, drift)
            c, through = _step_bf(p, p2, obs, rad_inf, config)
            worst = min(worst, c)
            p = p2
            if through:
                done = True
                break
        if not done and sh.hold_pattern:
            m = sh.hold_straight_steps
            worst = min(worst, _backup_bf(p, h, obs, rad_inf, config, m, drift))
        out[seq[0]] = max(out[seq[0]], worst)
    return out


@pytest.mark.parametrize(
    "sh",
    [
        shield.ShieldConfig(lookahead_steps=0, hold_pattern=False),
        shield.ShieldConfig(lookahead_steps=2, hold_pattern=False),
        shield.ShieldConfig(lookahead_steps=0, hold_straight_steps=0),
        shield.ShieldConfig(lookahead_steps=1, hold_straight_steps=3),
    ],
    ids=lambda s: f"k{s.lookahead_steps}-hold{int(s.hold_pattern)}-m{s.hold_straight_steps}",
)
def test_lookahead_matches_brute_force_enumeration(sh):
    rng = np.random.default_rng(1)
    n_unsafe = n_safe = 0
    for _ in range(6):
        p, h, o, r = _random_state(rng)
        want = brute_force_clearance(CFG, sh, p, h, o, r)
        got = shield.clearance(CFG, sh, p, h, o, r)
        assert got.shape == (CFG.num_actions,) and got.dtype == np.float32
        fin = np.isfinite(want)
        np.testing.assert_array_equal(np.isfinite(got), fin)
        np.testing.assert_allclose(got[fin], want[fin], atol=2e-4)
        clear_cut = np.abs(want - sh.margin_m) > 2e-4
        mask = shield.safe_mask(CFG, sh, p, h, o, r)
        np.testing.assert_array_equal(mask[clear_cut], (want > sh.margin_m)[clear_cut])
        n_safe += int(mask.sum())
        n_unsafe += int((~mask).sum())
    assert n_safe > 0 and n_unsafe > 0  # the states exercise both answers


def _drift(rng, n=None, top=0.3):
    """Random drift velocities up to ``top`` m/s, float32 ``(2,)`` (or ``(n, 2)``)."""
    speed, ang = rng.uniform(0.05, top, n), rng.uniform(-np.pi, np.pi, n)
    return np.stack([speed * np.cos(ang), speed * np.sin(ang)], -1).astype(np.float32)


@pytest.mark.parametrize(
    "sh",
    [
        shield.ShieldConfig(lookahead_steps=1, hold_pattern=False),
        shield.ShieldConfig(lookahead_steps=0, hold_straight_steps=3),
        shield.ShieldConfig(lookahead_steps=1, hold_straight_steps=2),
    ],
    ids=lambda s: f"k{s.lookahead_steps}-hold{int(s.hold_pattern)}-m{s.hold_straight_steps}",
)
def test_drifting_lookahead_matches_brute_force_enumeration(sh):
    rng = np.random.default_rng(3)
    for _ in range(5):
        p, h, o, r = _random_state(rng)
        d = _drift(rng)
        want = brute_force_clearance(CFG, sh, p, h, o, r, d)
        got = shield.clearance(CFG, sh, p, h, o, r, d)
        fin = np.isfinite(want)
        np.testing.assert_array_equal(np.isfinite(got), fin)
        np.testing.assert_allclose(got[fin], want[fin], atol=2e-4)
        calm = shield.clearance(CFG, sh, p, h, o, r)
        assert not np.allclose(got, calm)  # the drift changes the answer


def test_drifting_loop_capsule_covers_the_drifting_loop():
    """The capsule the shield tests for a drifting holding pattern (the calm loop's disc swept
    over the loop's drift) holds every corner of the loop flown with the drift (so every leg:
    a capsule is convex)."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        d = _drift(rng, top=0.5).astype(np.float64)
        p, h = rng.uniform(0, 20, 2), rng.uniform(-np.pi, np.pi)
        sweep = 8.0 * CFG.decision_period_s * d
        for turn in (-np.pi / 4, np.pi / 4):
            q, hh, calm = p, h, []
            for _ in range(8):
                q, hh = _move_bf(q, hh, turn, CFG)
                calm.append(q)
            c = np.mean(calm, axis=0)
            r = np.max(np.linalg.norm(np.array(calm) - c, axis=-1))
            q, hh, drifting = p, h, [p]
            for _ in range(8):
                q, hh = _move_bf(q, hh, turn, CFG, d)
                drifting.append(q)
            s = np.clip((np.array(drifting) - c) @ sweep / (sweep @ sweep), 0.0, 1.0)
            dist = np.linalg.norm(np.array(drifting) - (c + s[:, None] * sweep), axis=-1)
            assert np.all(dist <= r + 1e-9)


def test_drift_zero_is_calm_water_and_bad_drift_is_refused():
    p, h, o, r = _states(16)
    zero = np.zeros_like(p)
    np.testing.assert_array_equal(
        shield.clearance(CFG, SH, p, h, o, r, zero), shield.clearance(CFG, SH, p, h, o, r)
    )
    with pytest.raises(ValueError, match="drift_ned_mps must have pos_ned's shape"):
        shield.safe_mask(CFG, SH, p, h, o, r, None, zero[:, :1])
    with pytest.raises(ValueError, match="drift_ned_mps must be finite"):
        shield.filter_action(CFG, SH, 3, p[0], h[0], o[0], r[0], None, np.array([np.nan, 0.0]))


def test_drifting_shield_numpy_jax_parity_and_the_true_drifting_step_stays_clear():
    """With the drift known exactly (the estimate exact), every safe action's step, flown
    in the true world with that current, neither collides nor leaves the area; JAX (the
    segment form it uses with a drift) agrees with NumPy."""
    sh = shield.ShieldConfig(lookahead_steps=1, hold_straight_steps=2)
    p, h, o, r = _states(64, seed=5)
    d = _drift(np.random.default_rng(5), 64)
    v_np = shield.clearance(CFG, sh, p, h, o, r, d)
    v_jx = np.asarray(
        jax.jit(lambda *a: shield.clearance(CFG, sh, *a))(*map(jnp.asarray, (p, h, o, r, d)))
    )
    fin = np.isfinite(v_np)
    np.testing.assert_array_equal(np.isfinite(v_jx), fin)
    np.testing.assert_allclose(v_jx[fin], v_np[fin], atol=1e-5)
    safe, n_safe = v_np > sh.margin_m, 0
    for i, a in zip(*np.nonzero(safe), strict=True):
        p2, _ = task.move(CFG, p[i], h[i], CFG.action_angles_rad[a], d[i])
        out = task.classify(CFG, p[i], np.asarray(p2, np.float32), o[i], r[i])
        assert int(out) not in (COLLISION, OUT_OF_AREA)
        n_safe += 1
    assert n_safe > 50 and (~safe).sum() > 10


def test_gate_crossing_is_safe_and_beside_the_gate_is_not():
    c = CFG
    north_end = float(c.workspace[:, 0].max())
    no_obs, no_rad = np.zeros((1, 2), np.float32) - 50.0, np.ones(1, np.float32)
    goal = c.goal
    for sh in (shield.ShieldConfig(lookahead_steps=2), shield.ShieldConfig(hold_pattern=False)):
        # 0.5 m before the gate's centre heading at it: straight on crosses the gate, safe.
        p = np.array([north_end - 0.5, goal[1]], np.float32)
        assert shield.safe_mask(c, sh, p, np.float32(0.0), no_obs, no_rad)[3]
        # Beside the gate (1 m east of the post), heading north: straight on leaves the area.
        post_e = float(c.gate[:, 1].max())
        p = np.array([north_end - 0.5, post_e + 1.0], np.float32)
        assert not shield.safe_mask(c, sh, p, np.float32(0.0), no_obs, no_rad)[3]


def test_filter_keeps_a_safe_proposal_and_picks_the_nearest_safe_turn():
    sh = shield.ShieldConfig(lookahead_steps=0, hold_pattern=False, margin_m=0.05)
    c = CFG
    heading = np.float32(math.radians(10.0))
    p = np.array([10.0, 10.0], np.float32)
    # An obstacle straight ahead blocks the -15, 0, +15 degree steps but not +-30.
    ahead = p + 1.3 * np.array([math.cos(heading), math.sin(heading)], np.float32)
    obs, rad = ahead[None].astype(np.float32), np.array([0.1], np.float32)
    mask = shield.safe_mask(c, sh, p, heading, obs, rad)
    np.testing.assert_array_equal(mask, [True, True, False, False, False, True, True])
    for proposed in (0, 1, 5, 6):
        a, intervened, any_safe = shield.filter_action(c, sh, proposed, p, heading, obs, rad)
        assert (int(a), bool(intervened), bool(any_safe)) == (proposed, False, True)
    # 2 -> 1 (15 deg away; 5 is 45 deg away), 4 -> 5.
    assert int(shield.filter_action(c, sh, 2, p, heading, obs, rad)[0]) == 1
    assert int(shield.filter_action(c, sh, 4, p, heading, obs, rad)[0]) == 5
    # 3: 1 and 5 are both 30 deg away; heading 10 deg east of north, so 1 (-20 deg) makes
    # more northward progress than 5 (+40 deg).
    a, intervened, any_safe = shield.filter_action(c, sh, 3, p, heading, obs, rad)
    assert (int(a), bool(intervened), bool(any_safe)) == (1, True, True)
    # Mirror the heading: now 5 wins the tie.
    a, _, _ = shield.filter_action(
        c, sh, 3, p, -heading, (p + (ahead - p) * [1, -1])[None].astype(np.float32), rad
    )
    assert int(a) == 5


def test_no_safe_action_takes_the_one_safe_for_the_most_steps():
    c = CFG
    sh = shield.ShieldConfig(lookahead_steps=2, hold_pattern=False, margin_m=0.0)
    # Inside a closed ring of obstacles (1.6 m of free radius once inflated): every first
    # step is clear, every second step hits (two 1 m steps end >= 1.85 m from the start).
    p = np.array([12.0, 10.0], np.float32)
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = (p + 2.3 * np.stack([np.cos(ang), np.sin(ang)], -1)).astype(np.float32)
    far = ring, np.full(16, 0.2, np.float32)
    a, intervened, any_safe = shield.filter_action(c, sh, 3, p, np.float32(0.0), *far)
    assert not bool(any_safe) and bool(intervened)
    horizon = [
        shield.safe_mask(
            c,
            shield.ShieldConfig(lookahead_steps=j, hold_pattern=False, margin_m=0.0),
            p,
            np.float32(0.0),
            *far,
        )
        for j in range(3)
    ]
    steps = np.sum(horizon, axis=0)
    np.testing.assert_array_equal(steps, 1)  # one step safe, none two
    v1 = shield.clearance(
        c, shield.ShieldConfig(lookahead_steps=1, hold_pattern=False), p, np.float32(0.0), *far
    )
    assert int(a) == int(np.argmax(v1))  # the least bad second step
    allowed, any_safe2 = shield.action_mask(c, sh, p, np.float32(0.0), *far)
    assert not bool(any_safe2) and allowed.sum() == 1 and allowed[int(a)]


def test_margin_is_monotone_and_may_be_traced():
    rng = np.random.default_rng(3)
    p, h, o, r = _random_state(rng)
    masks = [shield.safe_mask(CFG, SH, p, h, o, r, margin_m=m) for m in (0.0, 0.2, 0.5, 50.0)]
    for tight, loose in zip(masks[1:], masks[:-1], strict=True):
        assert np.all(loose | ~tight)  # a larger margin never allows more
    assert not masks[-1].any()
    f = jax.jit(
        lambda m: shield.safe_mask(
            CFG, SH, jnp.asarray(p), jnp.asarray(h), jnp.asarray(o), jnp.asarray(r), margin_m=m
        )
    )
    for m, want in zip((0.0, 0.2, 0.5, 50.0), masks, strict=True):
        np.testing.assert_array_equal(np.asarray(f(jnp.float32(m))), want)


# ---- the guarantee in the true world ---------------------------------------------------
def test_shielded_random_proposals_never_collide_numpy_env():
    """Full episodes in the NumPy simulator, uniformly random proposals through the shield
    (exact estimate): no collision, no exit, and a safe action at every decision."""
    rng = np.random.default_rng(7)
    env = NumpyCorridorEnv(CFG, seed=7)
    n_eps = max(8, N_EPISODES // 16)
    outcomes, no_safe, decisions = [], 0, 0
    for _ in range(n_eps):
        env.reset()
        done = False
        while not done:
            proposed = int(rng.integers(CFG.num_actions))
            a, _, any_safe = shield.filter_action(
                CFG,
                SH,
                proposed,
                env.pos_ned,
                env.heading_rad,
                env.obstacles_ned,
                env.obstacle_radii_m,
            )
            no_safe += not bool(any_safe)
            decisions += 1
            _, _, term, trunc, info = env.step(int(a))
            done = term or trunc
        outcomes.append(info["outcome"])
    outcomes = np.array(outcomes)
    assert decisions > 20 * n_eps
    assert no_safe == 0
    assert np.sum(outcomes == COLLISION) == 0 and np.sum(outcomes == OUT_OF_AREA) == 0


_ENV = CorridorEnv(CFG, pool_size=0)


@functools.partial(jax.jit, static_argnums=(0,))
def _shielded_rollout(sh, layouts, key, margin_m):
    params = _ENV.default_params

    def episode(layout, key):
        _, state = _ENV.reset_to_layout(layout, params)

        def body(carry, k):
            state, done, outcome, n_none, n_int = carry
            k_a, k_s = jax.random.split(k)
            proposed = jax.random.randint(k_a, (), 0, CFG.num_actions)
            a, intervened, any_safe = shield.filter_action(
                CFG,
                sh,
                proposed,
                state.pos_ned,
                state.heading_rad,
                state.obstacles_ned,
                state.obstacle_radii_m,
                margin_m=margin_m,
            )
            _, new, _, d, info = _ENV.step_env(k_s, state, a, params)
            live = ~done
            state = jax.tree_util.tree_map(lambda x, y: jnp.where(live, x, y), new, state)
            outcome = jnp.where(live, info["outcome"], outcome)
            return (
                state,
                done | d,
                outcome,
                n_none + (live & ~any_safe),
                n_int + (live & intervened),
            ), None

        z = jnp.int32(0)
        (_, _, outcome, n_none, n_int), _ = jax.lax.scan(
            body, (state, jnp.bool_(False), z, z, z), jax.random.split(key, CFG.max_steps)
        )
        return outcome, n_none, n_int

    n = layouts.start_pos_ned.shape[0]
    return jax.vmap(episode)(layouts, jax.random.split(key, n))


@pytest.mark.slow
def test_shielded_random_proposals_never_collide_jax_env():
    layouts = _ENV.layouts(5, N_EPISODES)
    outcome, n_none, n_int = _shielded_rollout(
        SH, layouts, jax.random.PRNGKey(0), jnp.float32(SH.margin_m)
    )
    outcome = np.asarray(outcome)
    assert int(np.sum(n_none)) == 0
    assert np.sum(outcome == COLLISION) == 0 and np.sum(outcome == OUT_OF_AREA) == 0
    assert int(np.sum(n_int)) > 0  # random proposals are unsafe often enough to be tested


# ---- parity, compilation, batching -----------------------------------------------------
def _states(n, seed=11):
    rng = np.random.default_rng(seed)
    ps, hs, os_, rs = zip(*(_random_state(rng) for _ in range(n)), strict=True)
    return np.stack(ps), np.stack(hs), np.stack(os_), np.stack(rs)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_numpy_jax_parity(k):
    sh = shield.ShieldConfig(lookahead_steps=k, hold_straight_steps=2)
    p, h, o, r = _states(24)
    actions = np.random.default_rng(k).integers(0, CFG.num_actions, size=24)
    v_np = shield.clearance(CFG, sh, p, h, o, r)

    @jax.jit
    def jax_side(a, p, h, o, r):  # jitted: eager JAX compiles every op on its own
        return (
            shield.clearance(CFG, sh, p, h, o, r),
            shield.safe_mask(CFG, sh, p, h, o, r),
            shield.filter_action(CFG, sh, a, p, h, o, r),
        )

    v_jx, mask_jx, got_jx = jax_side(jnp.asarray(actions), *map(jnp.asarray, (p, h, o, r)))
    v_jx = np.asarray(v_jx)
    fin = np.isfinite(v_np)
    np.testing.assert_array_equal(np.isfinite(v_jx), fin)
    np.testing.assert_allclose(v_jx[fin], v_np[fin], atol=1e-5)
    np.testing.assert_array_equal(shield.safe_mask(CFG, sh, p, h, o, r), np.asarray(mask_jx))
    got_np = shield.filter_action(CFG, sh, actions, p, h, o, r)
    for a, b in zip(got_np, got_jx, strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    # One vehicle at a time (the vehicle's fast path) agrees with the batch.
    for i in range(24):
        one = shield.filter_action(CFG, sh, int(actions[i]), p[i], h[i], o[i], r[i])
        assert [int(x) for x in one] == [int(x[i]) for x in got_np]


@jax.jit
@chex.assert_max_traces(n=1)
def _jit_filter(action, pos, heading, obs, rad, margin):
    return shield.filter_action(CFG, SH, action, pos, heading, obs, rad, margin_m=margin)


def test_jit_compiles_once_and_vmap_matches_batch():
    p, h, o, r = _states(6, seed=2)
    acts = np.arange(6) % CFG.num_actions
    outs = [
        _jit_filter(jnp.int32(acts[i]), p[i], h[i], o[i], r[i], jnp.float32(0.05 + 0.01 * i))
        for i in range(6)
    ]
    vm = jax.vmap(_jit_filter)(
        jnp.asarray(acts, jnp.int32), p, h, o, r, jnp.full(6, 0.05, jnp.float32)
    )
    batch = shield.filter_action(CFG, SH, acts, p, h, o, r)
    for j in range(3):
        np.testing.assert_array_equal(np.asarray(vm[j]), batch[j])
    assert int(outs[0][0]) == int(batch[0][0])


# ---- the masked categorical ------------------------------------------------------------
def test_masked_categorical_against_brute_force():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 2, size=(50, 7)).astype(np.float32)
    logits_q = rng.normal(0, 2, size=(50, 7)).astype(np.float32)
    mask = rng.uniform(size=(50, 7)) < 0.5
    mask[0] = False  # all disallowed: left unmasked
    mask[1] = True
    acts = np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in mask])
    for xp in (np, jnp):
        lp = np.asarray(distributions.masked_log_softmax(xp.asarray(logits), xp.asarray(mask)))
        ent = np.asarray(distributions.masked_entropy(xp.asarray(logits), xp.asarray(mask)))
        kl = np.asarray(
            distributions.masked_kl(xp.asarray(logits), xp.asarray(logits_q), xp.asarray(mask))
        )
        lpa = np.asarray(
            distributions.masked_log_prob(xp.asarray(logits), xp.asarray(mask), xp.asarray(acts))
        )
        for i in range(50):
            allowed = mask[i] if mask[i].any() else np.ones(7, bool)
            z = logits[i][allowed].astype(np.float64)
            p = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
            zq = logits_q[i][allowed].astype(np.float64)
            q = np.exp(zq - zq.max()) / np.exp(zq - zq.max()).sum()
            np.testing.assert_allclose(np.exp(lp[i][allowed]), p, rtol=1e-5, atol=1e-7)
            assert np.all(np.exp(lp[i][~allowed]) == 0.0)
            np.testing.assert_allclose(ent[i], -(p * np.log(p)).sum(), rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(kl[i], (p * np.log(p / q)).sum(), rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(
                lpa[i], np.log(p[np.flatnonzero(allowed) == acts[i]].sum()), rtol=1e-5, atol=1e-6
            )


def test_masked_categorical_gradients_are_finite_and_ignore_masked_logits():
    logits = jnp.array([0.3, -1.0, 2.0, 0.5, 0.0, 1.0, -0.2])
    mask = jnp.array([True, False, True, False, False, True, True])

    def loss(z):
        return (
            distributions.masked_entropy(z, mask)
            + distributions.masked_log_prob(z, mask, 2)
            + distributions.masked_kl(z, z * 0.5, mask)
        )

    g = jax.jit(jax.grad(loss))(logits)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_array_equal(np.asarray(g)[~np.asarray(mask)], 0.0)
    samples = jax.jit(jax.vmap(lambda k: distributions.masked_sample(k, logits, mask)))(
        jax.random.split(jax.random.PRNGKey(0), 2000)
    )
    assert np.all(np.asarray(mask)[np.asarray(samples)])


# ---- boundaries ------------------------------------------------------------------------
def test_bad_input_is_a_clear_error():
    p, h, o, r = _states(1)
    with pytest.raises(ValueError, match="lookahead_steps must be in"):
        shield.ShieldConfig(lookahead_steps=9)
    with pytest.raises(ValueError, match="margin_m must be finite"):
        shield.ShieldConfig(margin_m=-1.0)
    with pytest.raises(ValueError, match="unknown shield setting"):
        shield.ShieldConfig.from_dict({"lookahead": 2})
    assert shield.ShieldConfig.from_dict(SH.as_dict()) == SH
    with pytest.raises(ValueError, match="radii_m must have shape"):
        shield.safe_mask(CFG, SH, p[0], h[0], o[0], r[0][:-1])
    with pytest.raises(ValueError, match="pos_ned must be"):
        shield.safe_mask(CFG, SH, p[0][:1], h[0], o[0], r[0])
    with pytest.raises(ValueError, match="action must be integer indices in 0..6"):
        shield.filter_action(CFG, SH, 7, p[0], h[0], o[0], r[0])
    with pytest.raises(ValueError, match="margin_m must be finite"):
        shield.safe_mask(CFG, SH, p[0], h[0], o[0], r[0], margin_m=-0.1)
    odd = CorridorConfig(
        action_angles_rad=tuple(math.radians(d) for d in (-50, 0, 50)),
        grid_directions_rad=tuple(math.radians(d) for d in (-50, 0, 50)),
    )
    with pytest.raises(ValueError, match="hold_pattern needs the sharpest turn"):
        shield.safe_mask(odd, SH, p[0], h[0], o[0], r[0])
    shield.safe_mask(odd, shield.ShieldConfig(hold_pattern=False), p[0], h[0], o[0], r[0])


def test_numpy_callers_never_import_jax():
    code = (
        "import sys, numpy as np\n"
        "from jaxrov import distributions, shield\n"
        "from jaxrov.task import CorridorConfig\n"
        "c = CorridorConfig()\n"
        "a = shield.filter_action(c, shield.ShieldConfig(), 3, np.array([5., 10.], np.float32),"
        " np.float32(0), np.array([[8., 10.]], np.float32), np.ones(1, np.float32))\n"
        "distributions.masked_entropy(np.zeros(7), np.ones(7, bool))\n"
        "assert 'jax' not in sys.modules, 'jax was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_task_rules_agree_with_the_shield_at_zero_margin():
    """A step the shield calls collision-free at margin 0 is one task.classify calls no
    collision, and vice versa, away from float ties (clearance within 1e-4 of 0)."""
    rng = np.random.default_rng(5)
    n_checked = 0
    for _ in range(40):
        p, h, o, r = _random_state(rng)
        ends, _ = task.move(CFG, p[None], h, np.asarray(CFG.action_angles_rad, np.float32))
        ends = ends.astype(np.float32)
        clear, _ = shield.step_clearance(CFG, p[None], ends, o[None], r[None])
        seg = np.asarray(
            [
                _seg_clear(p.astype(np.float64), e.astype(np.float64), o, r + CFG.safety_radius_m)
                for e in ends
            ]
        )
        out = task.classify(CFG, np.broadcast_to(p, ends.shape), ends, o, r)
        away = np.abs(seg) > 1e-4
        np.testing.assert_array_equal((out == COLLISION)[away], (seg <= 0)[away])
        np.testing.assert_array_equal(
            (clear <= 0)[away & (out != OUT_OF_AREA)],
            (out == COLLISION)[away & (out != OUT_OF_AREA)],
        )
        n_checked += int(away.sum())
    assert n_checked > 200


def test_margin_rule_and_the_certified_fallback():
    """margin_for: base + kappa * sigma + latency (arrays broadcast; None counts 0). When no
    action clears a margin grown from uncertainty, the fallback is the action with the
    largest full clearance (its certificate holds at a smaller margin)."""
    sh = shield.ShieldConfig(lookahead_steps=0, uncertainty_gain=2.0)
    assert shield.margin_for(sh) == sh.margin_m
    np.testing.assert_allclose(
        shield.margin_for(sh, np.array([0.0, 0.5]), 0.1, margin_m=0.2), [0.3, 1.3]
    )
    assert shield.ShieldConfig.from_dict({"lookahead_steps": 0}).uncertainty_gain == 1.75
    for bad in (-1.0, float("nan"), True, 11.0):
        with pytest.raises(ValueError, match="uncertainty_gain"):
            shield.ShieldConfig(uncertainty_gain=bad)
    rng = np.random.default_rng(5)
    seen = 0
    for _ in range(20):
        p, h, o, r = _random_state(rng)
        v = shield.clearance(CFG, sh, p, h, o, r)
        if not 0.0 < v.max():
            continue
        big = float(v.max()) + 0.01  # nothing is safe at this margin
        a, intervened, any_safe = shield.filter_action(CFG, sh, 0, p, h, o, r, big)
        allowed, any2 = shield.action_mask(CFG, sh, p, h, o, r, big)
        assert not any_safe and not any2
        assert int(a) == int(np.argmax(v)) and allowed.sum() == 1 and allowed[np.argmax(v)]
        seen += 1
    assert seen > 0


def test_drift_for_shrinks_an_uncertain_drift_to_calm_water():
    d = np.array([[0.3, 0.4], [0.03, 0.04], [0.0, 0.0]], np.float32)  # 0.5, 0.05, 0 m/s
    got = shield.drift_for(d, np.float32(0.1), gain=2.0)
    np.testing.assert_allclose(got[0], d[0] * (1 - 0.2 / 0.5), rtol=1e-6)  # locked on: kept
    np.testing.assert_array_equal(got[1:], 0.0)  # within 2 sigma of zero: calm water
    assert shield.drift_for(None, 0.1) is None
    got_jx = jax.jit(shield.drift_for)(jnp.asarray(d), jnp.asarray([0.1, 0.1, 0.1]))
    np.testing.assert_allclose(np.asarray(got_jx), got, atol=1e-7)


def test_filter_action_returns_the_mask_it_computed():
    p, h, o, r = _states(24, seed=9)
    seen_unsafe = seen_safe = 0
    for i in range(24):
        mask = shield.safe_mask(CFG, SH, p[i], h[i], o[i], r[i])
        for a in (0, 3, 6):
            a_, intervened, any_safe, got = shield.filter_action(
                CFG, SH, a, p[i], h[i], o[i], r[i], return_mask=True
            )
            assert (a_, intervened, any_safe) == shield.filter_action(
                CFG, SH, a, p[i], h[i], o[i], r[i]
            )
            if mask[a]:  # one NumPy vehicle, safe proposal: only its subtree was built
                assert got is None
                seen_safe += 1
            else:
                np.testing.assert_array_equal(got, mask)
                seen_unsafe += 1
            whole = shield.filter_action(
                CFG, SH, a, p[i], h[i], o[i], r[i], return_mask=True, subtree_first=False
            )
            assert whole[:3] == (a_, intervened, any_safe)
            np.testing.assert_array_equal(whole[3], mask)  # the whole tree: always a mask
    batch = shield.filter_action(CFG, SH, np.full(24, 3), p, h, o, r, return_mask=True)
    np.testing.assert_array_equal(batch[3], shield.safe_mask(CFG, SH, p, h, o, r))
    assert seen_safe and seen_unsafe
