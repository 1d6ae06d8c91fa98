"""The DWA baseline (jaxrov.dwa): hand-built layouts where it must go straight or turn,
every cost term against a direct NumPy computation, the all-rejected fallback, the
wall extension, batching over settings x layouts, and a whole episode in the env."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import dwa, task
from jaxrov.env import CorridorEnv, Layout
from jaxrov.task import CorridorConfig

CFG = CorridorConfig()
PAPER = dwa.paper_params(CFG)
ANGLES = np.asarray(CFG.action_angles_rad)
FAR = np.array([[24.0, 0.5]] * CFG.n_obstacles, np.float32)  # parked in a corner


@functools.partial(jax.jit, static_argnums=(0,))
def _decide(config, params, pos, heading, obstacles, radii):
    return dwa.decide(params, config, pos, heading, obstacles, radii)


@functools.partial(jax.jit, static_argnums=(0,))
def _terms(config, params, pos, heading, obstacles, radii):
    return dwa.cost_terms(params, config, pos, heading, obstacles, radii)


def decide(pos, heading, obstacles, radii, params=PAPER, config=CFG):
    idx, a, none_ok = _decide(
        config,
        params,
        jnp.asarray(pos, jnp.float32),
        jnp.float32(heading),
        jnp.asarray(obstacles, jnp.float32),
        jnp.asarray(radii, jnp.float32),
    )
    return int(idx), int(a), bool(none_ok)


def with_obstacles(*obs):
    """FAR obstacles with the first few replaced by ``(north, east, radius)`` triples."""
    o, r = FAR.copy(), np.full(CFG.n_obstacles, 0.75, np.float32)
    for i, (n, e, rad) in enumerate(obs):
        o[i], r[i] = (n, e), rad
    return o, r


# ---- behaviour on hand-built layouts -------------------------------------------------
def test_goes_straight_when_the_way_is_clear():
    o, r = with_obstacles()
    _, a, none_ok = decide([1.0, 10.0], 0.0, o, r)  # on the axis, facing the gate (north)
    assert a == 3 and not none_ok  # a_3 = hold heading


def test_turns_towards_the_goal_when_heading_away():
    o, r = with_obstacles()
    _, a, _ = decide([5.0, 10.0], math.radians(60.0), o, r)  # goal lies 60 deg to port
    assert ANGLES[a] == pytest.approx(math.radians(-45.0))


def test_must_turn_away_from_an_obstacle_ahead():
    # Obstacle 2.2 m ahead, a little to starboard: only the two sharp turns end more than
    # r_i + r_robot = 1.5 m from it; both come as close to the goal (straight ahead), so
    # the clearance term decides: port, away from the obstacle.
    o, r = with_obstacles((7.2, 10.15, 1.0))
    t = _terms(CFG, PAPER, jnp.array([5.0, 10.0]), jnp.float32(0.0), jnp.asarray(o), jnp.asarray(r))
    assert np.asarray(t["admissible"]).tolist() == [True] + [False] * 5 + [True]
    np.testing.assert_allclose(t["c_goal"][0], t["c_goal"][6], rtol=1e-6)
    assert t["s_clear"][0] > t["s_clear"][6]
    idx, a, none_ok = decide([5.0, 10.0], 0.0, o, r)
    assert not none_ok
    assert a == 0  # sharp left (-45 deg)


def test_all_rejected_takes_the_largest_clearance():
    # Boxed in: every candidate point is within the inflated obstacles.
    o, r = with_obstacles((6.0, 10.0, 1.0), (5.3, 11.2, 0.8), (5.3, 8.8, 0.8))
    pos = np.array([5.0, 10.0], np.float32)
    idx, a, none_ok = decide(pos, 0.0, o, r)
    assert none_ok
    # NumPy: clearance of each candidate end point, the planner must take the largest.
    pts = pos + np.stack([np.cos(ANGLES), np.sin(ANGLES)], -1)
    delta = np.min(np.linalg.norm(pts[:, None] - o[None], axis=-1) - r - CFG.safety_radius_m, -1)
    assert np.all(delta <= 0)
    assert idx == int(np.argmax(delta)) and a == idx


# ---- each term against a direct computation -----------------------------------------
def numpy_terms(p: dict, pos, heading, obstacles, radii, config=CFG):
    """The paper's formulas, written out candidate by candidate."""
    out = {k: [] for k in ("c_goal", "delta", "s_clear", "s_prog", "j")}
    for dth, d in zip(p["dtheta"], p["d"], strict=True):
        x = pos + d * np.array([math.cos(heading + dth), math.sin(heading + dth)])
        c_goal = float(np.hypot(*(x - config.goal)))
        delta = min(
            float(np.hypot(*(x - o))) - ri - config.safety_radius_m - p["margin"]
            for o, ri in zip(obstacles, radii, strict=True)
        )
        s_clear = min(1.0, delta / p["dmax"])
        j = -p["alpha"] * c_goal + p["beta"] * s_clear + p["gamma"] * d
        for k, v in zip(out, (c_goal, delta, s_clear, d, j), strict=True):
            out[k].append(v)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cost_terms_match_numpy(seed):
    rng = np.random.default_rng(seed)
    kw = dict(
        alpha=rng.uniform(0.2, 2),
        beta=rng.uniform(0.2, 5),
        gamma=rng.uniform(0, 2),
        margin_m=rng.uniform(0, 0.5),
        clear_max_m=rng.uniform(0.5, 3),
        headings_rad=[-0.7, -0.2, 0.0, 0.35],
        distances_m=[0.5, 1.0, 2.5],
    )
    params = dwa.make_params(CFG, **kw)
    pos = rng.uniform([2, 2], [20, 18])
    heading = rng.uniform(-math.pi, math.pi)
    obs = rng.uniform([0, 0], [25, 20], (CFG.n_obstacles, 2))
    radii = rng.uniform(0.75, 2.0, CFG.n_obstacles)
    t = _terms(
        CFG,
        params,
        jnp.asarray(pos, jnp.float32),
        jnp.float32(heading),
        jnp.asarray(obs, jnp.float32),
        jnp.asarray(radii, jnp.float32),
    )
    p = {
        "dtheta": np.asarray(params.cand_dtheta_rad),
        "d": np.asarray(params.cand_d_m),
        "alpha": kw["alpha"],
        "beta": kw["beta"],
        "gamma": kw["gamma"],
        "margin": kw["margin_m"],
        "dmax": kw["clear_max_m"],
    }
    ref = numpy_terms(p, pos, heading, obs, radii)
    for k, v in ref.items():
        np.testing.assert_allclose(np.asarray(t[k]), v, rtol=1e-4, atol=1e-4, err_msg=k)
    np.testing.assert_array_equal(np.asarray(t["admissible"]), ref["delta"] > 0)
    # The decision is the admissible argmax of J.
    idx, _, none_ok = decide(pos, heading, obs, radii, params)
    if not none_ok:
        assert idx == int(np.argmax(np.where(ref["delta"] > 0, ref["j"], -np.inf)))


def test_padding_is_never_chosen_and_nearest_action():
    o, r = with_obstacles()
    padded = dwa.make_params(CFG, headings_rad=[math.radians(20.0)], num_candidates=5)
    idx, a, _ = decide([5.0, 10.0], math.radians(-80.0), o, r, padded)
    assert idx == 0  # the one valid candidate, although padding at dtheta=0 scores better
    assert a == 4  # 20 deg maps to the nearest action, +15 deg
    got = dwa.nearest_action(CFG, jnp.radians(jnp.array([-50.0, -24.0, 0.4, 37.0, 170.0])))
    assert np.asarray(got).tolist() == [0, 1, 3, 5, 6]


def test_wall_clearance_and_boundary_extension():
    pts = jnp.array([[1.0, 1.0], [24.9, 10.0], [24.9, 1.0], [12.0, -0.5], [10.0, 19.0]])
    wc = np.asarray(dwa.wall_clearance(CFG, pts))
    # Level with the gate there is no wall; beside it, the exit side is one.
    np.testing.assert_allclose(wc, [1.0, 10.0, 0.1, -0.5, 1.0], atol=1e-5)
    # Near the east wall heading east: the paper's formula ignores the wall, the
    # extension rejects candidates that would leave the area.
    o, r = with_obstacles()
    pos, heading = [12.0, 19.4], math.radians(90.0)
    walls = dwa.make_params(CFG, boundary=True, margin_m=0.0)
    t = _terms(
        CFG,
        walls,
        jnp.asarray(pos, jnp.float32),
        jnp.float32(heading),
        jnp.asarray(o),
        jnp.asarray(r),
    )
    x = np.asarray(t["x_pred"])
    outside = x[:, 1] > 20.0
    assert outside.any()
    assert not np.asarray(t["admissible"])[outside].any()
    _, a_walls, _ = decide(pos, heading, o, r, walls)
    assert a_walls == 0  # the turn that stays the farthest from the wall


def test_make_params_rejects_bad_values():
    with pytest.raises(ValueError, match="clear_max_m"):
        dwa.make_params(CFG, clear_max_m=0.0)
    with pytest.raises(ValueError, match="distances_m"):
        dwa.make_params(CFG, distances_m=[1.0, -1.0])
    with pytest.raises(ValueError, match="num_candidates"):
        dwa.make_params(CFG, num_candidates=3)
    with pytest.raises(ValueError, match="same number of candidates"):
        dwa.stack_params([PAPER, dwa.make_params(CFG, distances_m=[1.0, 2.0])])


def test_describe_round_trip():
    p = dwa.make_params(CFG, beta=4.0, margin_m=0.5, boundary=True, distances_m=[2.0])
    d = p.describe()
    assert d["beta"] == 4.0 and d["boundary"] is True and d["distances_m"] == [2.0]
    assert d["headings_deg"] == [-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0]


# ---- batching ------------------------------------------------------------------------
@pytest.mark.slow
def test_vmapped_over_settings_and_layouts_matches_single_calls():
    env = CorridorEnv(CFG, pool_size=0)
    lay = env.layouts(3, 6, env.default_params)
    sweep = [dict(), dict(beta=8.0, margin_m=0.5), dict(distances_m=[1.0, 2.0, 3.0], gamma=0.0)]
    settings = dwa.build_settings(CFG, sweep)  # padded to 21 candidates
    f = jax.jit(
        jax.vmap(
            jax.vmap(
                lambda p, pos, h, o, r: dwa.decide(p, CFG, pos, h, o, r)[1], (None, 0, 0, 0, 0)
            ),
            (0, None, None, None, None),
        )
    )
    got = np.asarray(
        f(
            settings,
            lay.start_pos_ned,
            lay.start_heading_rad,
            lay.obstacles_ned,
            lay.obstacle_radii_m,
        )
    )
    assert got.shape == (3, 6)
    for s, kw in enumerate(sweep):
        p = dwa.make_params(CFG, **kw)
        for i in range(6):
            _, a, _ = decide(
                lay.start_pos_ned[i],
                lay.start_heading_rad[i],
                lay.obstacles_ned[i],
                lay.obstacle_radii_m[i],
                p,
            )
            assert got[s, i] == a


@pytest.mark.slow
def test_policy_runs_an_open_corridor_to_the_gate():
    cfg = CorridorConfig(n_obstacles=0)
    env = CorridorEnv(cfg, pool_size=0)
    params = env.default_params
    policy = dwa.dwa_policy(dwa.paper_params(cfg), cfg)
    lay = Layout(
        jnp.array([1.0, 4.0]), jnp.float32(0.3), jnp.zeros((0, 2)), jnp.zeros((0,)), jnp.zeros(2)
    )
    _, state = env.reset_to_layout(lay, params)

    @jax.jit
    def run(state):
        def body(s, k):
            _, s2, _, term, info = env.step_env(k, s, policy(k, None, s), params)
            done = term | info["truncated"]
            return s2, (done, info["outcome"])

        return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(0), 30))

    _, (done, outcome) = run(state)
    first = int(np.argmax(np.asarray(done)))
    assert np.asarray(done).any() and int(outcome[first]) == task.SUCCESS
    assert 24 <= first + 1 <= 27  # about the straight-line crossing, 24 m at 1 m a step


def test_default_sweep_is_valid_and_contains_the_paper_setting():
    sweep = dwa.default_sweep(CFG)
    assert len(sweep) == 321 and {} in sweep
    settings = [dwa.make_params(CFG, **s).describe() for s in sweep]
    assert PAPER.describe() in settings
    assert len({repr(s) for s in settings}) == len(settings)  # no duplicates
