"""The Ping360 model and the map built from it (jaxrov.sonar): the device's settings, the
head's sweep, the echoes, the profile and its detection, the map update, the grid read from
the map, NumPy/JAX parity, and the sonar world in the environment."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import env as env_mod
from jaxrov import sonar as S
from jaxrov import task
from jaxrov.task import CorridorConfig

CFG = CorridorConfig(sonar_range_m=12.0, grid_directions_rad=task.ROBUST_GRID_DIRECTIONS_RAD)
G = CFG.sonar
QUIET = S.SonarParams(noise=0.0, gain=0.8, p_miss=0.0, p_spurious=0.0)


def test_device_settings_follow_the_firmware_limits():
    s = S.device_settings(12.0)
    assert s == S.DeviceSettings(1200, 533, 32)
    assert S.settings_range_m(s) == pytest.approx(12.0, rel=1e-3)
    # a short range needs fewer samples: the period may not go under 80 ticks
    short = S.device_settings(1.0)
    assert short.sample_period_ticks >= S.MIN_SAMPLE_PERIOD_TICKS
    assert short.number_of_samples < S.MAX_SAMPLES
    assert S.settings_range_m(short) == pytest.approx(1.0, rel=0.02)
    far = S.device_settings(50.0)
    assert S.MIN_TRANSMIT_US <= far.transmit_duration_us <= S.MAX_TRANSMIT_US
    for bad in (0.1, 60.0, float("nan")):
        with pytest.raises(ValueError, match="range"):
            S.device_settings(bad)


def test_pings_per_decision_fall_with_range():
    n = [S.pings_per_decision(r, 0.01, 2.0) for r in (5.0, 12.0, 30.0, 50.0)]
    assert n == sorted(n, reverse=True) and n[-1] >= 1
    assert G.pings == n[1] == 76
    with pytest.raises(ValueError, match="longer than"):
        S.pings_per_decision(50.0, 0.5, 0.5)


def test_the_head_sweeps_its_sector_back_and_forth_and_a_turn_round():
    a = np.concatenate([S.head_angles_grad(G, np.int32(i * G.pings)) for i in range(6)])
    half = G.sector_grad // 2
    assert a.min() >= -half - 1 and a.max() <= half + 1
    assert set(np.abs(np.diff(a)).tolist()) == {float(G.step_grad)}  # one step per ping
    assert (np.diff(np.sign(np.diff(a))) != 0).sum() >= 4  # it turns back at the edges
    full = dataclasses.replace(CFG, sonar_sector_deg=360.0).sonar
    b = S.head_angles_grad(full, np.int32(190))
    assert b.min() > -200 and b.max() <= 200
    assert np.all(np.diff(b) % 400 == full.step_grad)


def test_echoes_come_from_obstacles_and_walls_only():
    pos = np.array([[5.0, 10.0]] * 3, np.float32)
    beams = np.array([0.0, np.pi / 2, -np.pi], np.float32)  # north, east (a wall), south
    centres = np.array([[10.0, 10.0]], np.float32)
    r = S.returns_m(G, pos, beams, centres, np.array([1.0], np.float32))
    # 5 m to the centre, 1 m radius, widened by the beam's half-width at 5 m
    assert r[0] == pytest.approx(5.0 - 1.0 - 5.0 * np.tan(np.radians(1.0)), abs=1e-3)
    assert r[1] == pytest.approx(10.0, abs=1e-4)  # the east side is a quay wall
    assert np.isinf(r[2])  # the entry side is open water (and 5 m away)
    parked = S.returns_m(G, pos, beams, centres, np.array([0.0], np.float32))
    assert np.isinf(parked[0])


def test_a_profile_shows_its_echo_and_its_detection_finds_it():
    u = np.random.default_rng(0).random((G.pings, G.bins + S.DRAWS_PER_PING), dtype=np.float32)
    r = np.full(G.pings, 6.2, np.float32)
    prof = S.profiles(G, QUIET, r, u)
    assert prof.shape == (G.pings, G.bins) and prof.min() >= 0 and prof.max() <= 1
    assert np.all(S.first_return_bin(G, prof) == int(6.2 / G.bin_m))
    assert np.all(prof[:, : G.blank_bins] > S.DETECTION_THRESHOLD)  # ringing, but blanked
    missed = S.profiles(G, QUIET._replace(p_miss=1.0), r, u)
    assert np.all(S.first_return_bin(G, missed) == G.bins)
    nothing = S.profiles(G, QUIET, np.full(G.pings, np.inf, np.float32), u)
    assert np.all(S.first_return_bin(G, nothing) == G.bins)
    spurious = S.profiles(G, QUIET._replace(p_spurious=1.0), np.full(G.pings, np.inf), u)
    det = S.first_return_bin(G, spurious)
    assert np.mean(det < G.bins) > 0.9  # a return where nothing is (but the blanked bins)


def test_pooling_a_device_profile_keeps_the_strongest_sample_per_bin():
    samples = np.zeros(1200, np.uint8)
    samples[600] = 200  # at 6.0 m of 12
    pooled = S.pool_samples(G, samples, 12.0)
    assert pooled.shape == (G.bins,)
    assert int(np.argmax(pooled)) == 12 and pooled[12] == pytest.approx(200 / 255)


def _scan(xp, logodds, pos, heading, centres, radii, params, first_ping=0, est_offset=(0, 0)):
    u = np.random.default_rng(first_ping).random(S.draws_per_decision(G), dtype=np.float32)
    pos = np.asarray(pos, np.float32)
    est = pos + np.asarray(est_offset, np.float32)
    args = [
        np.int32(first_ping),
        (pos, pos),
        np.float32(heading),
        (est, est),
        np.float32(heading),
        np.asarray(centres, np.float32),
        np.asarray(radii, np.float32),
        u,
    ]
    if xp is jnp:
        logodds = jnp.asarray(logodds)
        args = jax.tree_util.tree_map(jnp.asarray, args)
    return S.sense(G, params, logodds, *args)


def test_the_map_marks_the_echo_clears_before_it_and_keeps_behind():
    centres, radii = [[10.0, 10.0]], [1.0]
    m = G.empty_map()
    for k in range(4):
        m, _, _ = _scan(np, m, [4.0, 10.0], 0.0, centres, radii, QUIET, k * G.pings)

    def at(x, y):
        i, j = (int((x - G.map_origin[0]) / 0.5), int((y - G.map_origin[1]) / 0.5))
        return m[i, j]

    assert at(8.7, 10.1) > S.OCCUPIED_LOGODDS  # the obstacle's near face (8.9 m)
    assert at(7.0, 10.1) < 0  # free water before it
    assert at(10.6, 10.1) == 0  # its shadow: never seen
    assert at(4.2, 10.1) == 0  # the blanked bins round the head


def test_numpy_and_jax_build_the_same_map_and_grid():
    centres, radii = [[10.0, 9.0], [7.0, 14.0]], [1.0, 1.5]
    params = S.SonarParams()
    m_np, m_jx = G.empty_map(), jnp.asarray(G.empty_map())
    for k in range(3):
        m_np, p_np, d_np = _scan(np, m_np, [3.0, 10.0], 0.2, centres, radii, params, k * G.pings)
        m_jx, p_jx, d_jx = _scan(jnp, m_jx, [3.0, 10.0], 0.2, centres, radii, params, k * G.pings)
        np.testing.assert_allclose(np.asarray(p_jx), p_np, atol=1.5 / 255)
        np.testing.assert_array_equal(np.asarray(d_jx), d_np)
    np.testing.assert_allclose(np.asarray(m_jx), m_np, atol=1e-5)
    o_np = task.observe(
        CFG, np.array([3.0, 10.0], np.float32), np.float32(0.2), None, None, sonar_map=m_np
    )
    o_jx = task.observe(CFG, jnp.array([3.0, 10.0]), jnp.float32(0.2), None, None, sonar_map=m_jx)
    np.testing.assert_allclose(np.asarray(o_jx), o_np, atol=1e-6)
    assert o_np[2 : 2 + int(np.prod(CFG.grid_shape))].any()


def test_the_grid_read_from_the_map_agrees_with_the_grid_of_the_true_obstacles():
    centres = np.array([[9.0, 8.5], [12.0, 13.0]], np.float32)
    radii = np.array([1.2, 1.5], np.float32)
    pos, heading = np.array([3.0, 10.0], np.float32), np.float32(0.0)
    m = G.empty_map()
    for k in range(6):
        m, _, _ = _scan(np, m, pos, heading, centres, radii, QUIET, k * G.pings)
    cells = slice(2, 2 + int(np.prod(CFG.grid_shape)))
    sensed = task.observe(CFG, pos, heading, centres, radii, sonar_map=m)[cells]
    truth = task.observe(dataclasses.replace(CFG, sonar_range_m=0.0), pos, heading, centres, radii)
    truth = truth[cells]
    # the walls echo too, so the sensed grid may mark more; of what the truth marks, it
    # misses little (the obstacles' hidden far sides do not matter to a path that meets
    # the near side first)
    assert sensed[truth == 1].mean() > 0.9
    assert truth.sum() > 10


def test_a_pose_error_smears_the_map_by_that_error():
    centres, radii = [[10.0, 10.0]], [1.0]
    m_true, m_off = G.empty_map(), G.empty_map()
    for k in range(4):
        m_true, _, _ = _scan(np, m_true, [4.0, 10.0], 0.0, centres, radii, QUIET, k * G.pings)
        m_off, _, _ = _scan(
            np, m_off, [4.0, 10.0], 0.0, centres, radii, QUIET, k * G.pings, est_offset=(0, 2)
        )

    def obstacle_cells(m):  # the occupied cells round the obstacle (not the walls)
        ij = np.argwhere(m > S.OCCUPIED_LOGODDS)
        return ij[(ij[:, 1] > 10) & (ij[:, 1] < 38)]

    shift = obstacle_cells(m_off)[:, 1].mean() - obstacle_cells(m_true)[:, 1].mean()
    assert shift == pytest.approx(4.0, abs=1.0)  # 2 m east = 4 cells


def test_observe_needs_the_map_and_an_empty_map_reads_free():
    pos = np.array([3.0, 10.0], np.float32)
    with pytest.raises(ValueError, match="sonar_map"):
        task.observe(CFG, pos, np.float32(0.0), None, None)
    o = task.observe(CFG, pos, np.float32(0.0), None, None, sonar_map=G.empty_map())
    assert o.shape == (CFG.observation_size,)
    assert not o[2 : 2 + int(np.prod(CFG.grid_shape))].any()


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(sonar_range_m=1.0), "sonar_range_m"),
        (dict(sonar_range_m=8.0), "reach"),
        (dict(sonar_step_grad=0), "sonar_step_grad"),
        (dict(sonar_sector_deg=0.0), "sonar_sector_deg"),
        (dict(sonar_wall_sides=(1, 1)), "sonar_wall_sides"),
        (dict(path_field_resolution_m=0.5), "cost-to-go"),
    ],
)
def test_bad_sonar_configs_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(CFG, **bad)


def test_the_sonar_world_builds_its_map_as_it_goes_and_starts_afresh():
    env = env_mod.CorridorEnv(CFG, pool_size=64)
    params = env.default_params
    key = jax.random.PRNGKey(0)
    obs, state = env.reset(key, params)
    assert state.sonar_map.shape == G.map_shape and int(state.sonar_ping) == 0
    assert not np.asarray(obs[2 : 2 + int(np.prod(CFG.grid_shape))]).any()  # nothing seen yet
    step = jax.jit(env.step)
    seen = []
    for i in range(6):
        obs, state, _, term, trunc, info = step(jax.random.fold_in(key, i), state, 3, params)
        seen.append(int((np.asarray(state.sonar_map) > S.OCCUPIED_LOGODDS).sum()))
        if bool(term | trunc):
            assert int(state.sonar_ping) == 0 and not np.asarray(state.sonar_map).any()
            break
        assert int(state.sonar_ping) == (i + 1) * G.pings
    assert max(seen) > 0  # the walls at least
    batch = jax.vmap(env.reset, (0, None))(jax.random.split(key, 4), params)[1]
    out = jax.jit(jax.vmap(env.step, (0, 0, 0, None)))(
        jax.random.split(key, 4), batch, jnp.full(4, 3), params
    )
    assert out[1].sonar_map.shape == (4,) + G.map_shape


def test_an_obstacle_goes_on_into_the_unknown_cells_beside_a_return():
    m = np.zeros((6, 7), np.float32)
    m[2, 3] = S.LOGODDS_HIT  # one return
    m[2, 4] = -S.LOGODDS_FREE  # a neighbour the beams crossed: known free
    m[5, 6] = 0.3  # a weak vote, below the occupied line, away from the return
    want = np.zeros((6, 7), bool)
    want[1:4, 2:5] = True
    want[2, 4] = False
    np.testing.assert_array_equal(S.blocked_cells(m), want)
    np.testing.assert_array_equal(np.asarray(jax.jit(S.blocked_cells)(jnp.asarray(m))), want)
    assert not S.blocked_cells(np.zeros((4, 4), np.float32)).any()  # nothing seen, nothing read
    edge = np.zeros((3, 3), np.float32)
    edge[0, 0] = S.LOGODDS_HIT  # at the map's corner: no wrap-around
    assert S.blocked_cells(edge).sum() == 4


def test_virtual_obstacles_stamped_into_the_map_read_as_the_grid_of_the_true_ones():
    """A mission's virtual obstacles (known, not in the water) stamped into a map of swept,
    empty water: the grid read from it marks what the grid of the obstacles marks, but for
    the cells' rounding at the rims."""
    centres = np.array([[9.0, 7.0], [14.0, 12.5]], np.float32)
    radii = np.array([1.2, 0.8], np.float32)
    swept = np.full(G.map_shape, -S.LOGODDS_FREE, np.float32)  # the beams crossed it all
    m = S.stamp_obstacles(G, swept, centres, radii)
    cx, cy = S._cell_centres(G)
    inside = np.hypot(cx - 9.0, cy - 7.0) <= 1.2 - 0.5 * G.resolution_m * np.sqrt(2)
    assert np.all(m[inside] == S.LOGODDS_MAX)  # every cell within the circle
    far = np.hypot(cx - 9.0, cy - 7.0) > 1.2 + G.resolution_m * np.sqrt(0.5)
    far &= np.hypot(cx - 14.0, cy - 12.5) > 0.8 + G.resolution_m * np.sqrt(0.5)
    assert np.all(m[far] == -S.LOGODDS_FREE)  # and nothing beyond the cells it meets
    jm = jax.jit(lambda a, c, r: S.stamp_obstacles(G, a, c, r))(
        jnp.asarray(swept), jnp.asarray(centres), jnp.asarray(radii)
    )
    np.testing.assert_array_equal(np.asarray(jm), m)
    pos, heading = np.array([3.0, 7.0], np.float32), np.float32(0.0)
    nos = dataclasses.replace(CFG, sonar_range_m=0.0)
    sigma = dict(pos_std_m=np.float32(0.0))
    want = task.observe(nos, pos, heading, centres, radii, **sigma)
    got = task.observe(CFG, pos, heading, centres, radii, sonar_map=m, **sigma)
    # the cells' squares round each circle out by up to a cell: the stamped grid may mark a
    # few cells more at the rims (the safe side), never fewer
    assert np.all(got >= want) and (got - want).sum() <= 6


def test_the_returns_the_log_records_lie_where_the_beams_met_the_obstacle():
    pos, heading = np.array([3.0, 10.0], np.float32), np.float32(0.2)
    rel = S.head_angles_grad(G, np.int32(0))
    centres, radii = np.array([[9.0, 10.5]], np.float32), np.array([1.0], np.float32)
    r = S.returns_m(G, np.repeat(pos[None], G.pings, 0), heading + np.radians(rel * 0.9),
                    centres, radii)  # fmt: skip
    det = np.where(np.isfinite(r) & (r < G.range_m), (r / G.bin_m).astype(np.int32), G.bins)
    pts = S.returns_ned(G, pos, heading, rel, det)
    assert len(pts) == int((det < G.bins).sum()) > 0
    gap = np.hypot(*(pts - centres[0]).T) - radii[0]
    assert np.all(np.abs(gap[gap < 5]) <= G.bin_m + G.range_m * np.tan(np.radians(1)))


def test_the_planners_plan_on_the_built_map_the_policy_reads():
    from jaxrov import dwa
    from jaxrov import methods as M

    assert M.track(CFG) == "sonar"
    env = env_mod.CorridorEnv(CFG, pool_size=0)
    params = env.default_params
    layout = env.layouts(0, 1, params)
    layout = jax.tree_util.tree_map(lambda a: a[0], layout)
    _, state = env.reset_to_layout(layout, params)
    centres, radii = env_mod.known_obstacles(state, CFG)
    assert not np.asarray(radii).any()  # nothing sensed before the first ping
    for i in range(3):
        _, state, *_ = env.step(jax.random.PRNGKey(i), state, 3, params)
    centres, radii = env_mod.known_obstacles(state, CFG)
    seen = np.asarray(radii) > 0
    assert seen.any() and np.all(np.asarray(radii)[seen] == pytest.approx(0.5 * np.sqrt(0.5)))
    occ = np.argwhere(S.blocked_cells(np.asarray(state.sonar_map)))
    cells = occ * G.resolution_m + np.asarray(G.map_origin) + 0.5 * G.resolution_m
    for c in np.asarray(centres)[seen]:  # every planner obstacle is a cell the grid reads
        assert np.min(np.linalg.norm(cells - c, axis=1)) < 1e-4
    with pytest.raises(ValueError, match="built map"):
        env_mod.known_obstacles(state)
    a = dwa.action(dwa.make_params(CFG), state, CFG)
    assert 0 <= int(a) < CFG.num_actions


@pytest.mark.parametrize("range_m", [1.0, 6.0, 12.0, 20.0])
def test_pooling_matches_the_strongest_sample_of_each_bin_at_any_listened_range(range_m):
    x = np.random.default_rng(1).integers(0, 256, (3, 1200)).astype(np.uint8)
    r = (np.arange(1200) + 0.5) * (range_m / 1200)
    k = np.minimum((r / G.bin_m).astype(int), G.bins)
    want = np.zeros((3, G.bins + 1), np.float32)
    for i in range(3):
        np.maximum.at(want[i], k, x[i] / np.float32(255))
    np.testing.assert_array_equal(S.pool_samples(G, x, range_m), want[:, : G.bins])
