"""The cost-to-go field and its path cues (``CorridorConfig.path_field_resolution_m``): the
geodesic distance to the gate around the inflated obstacles, NumPy/JAX parity of the field,
the cues and whole trajectories, and the observation's new inputs wherever it is built."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import grid, task
from jaxrov.env import CorridorEnv
from jaxrov.numpy_env import NumpyCorridorEnv
from jaxrov.task import CorridorConfig

CFG = CorridorConfig(n_obstacles=12, path_field_resolution_m=0.5)
ENV = CorridorEnv(CFG, pool_size=64)
RES = CFG.path_field_resolution_m


@pytest.fixture(scope="module")
def params():
    return ENV.default_params


def _wall_with_a_gap():
    """Obstacles across the corridor at north 12 m, from east 0 to 17 m: the way to the gate
    (east 6-14 m on the far side) goes round the east end."""
    centres = np.array([[12.0, e] for e in np.arange(0.5, 17.0, 1.5)], np.float32)
    return centres, np.full(len(centres), 0.6, np.float32)


def test_field_is_a_geodesic_distance_to_the_gate():
    centres, radii = _wall_with_a_gap()
    config = CorridorConfig(n_obstacles=len(centres), path_field_resolution_m=RES)
    field = task.path_field(config, centres, radii)
    cells, _ = grid._field_cells(config.workspace, RES)
    assert field.shape == grid.field_shape(config.workspace, RES) == (51, 41)
    blocked = field >= grid.FIELD_BLOCKED_M
    # Inside an inflated obstacle: blocked; on the gate: (nearly) zero.
    d = np.linalg.norm(cells[:, :, None] - centres, axis=-1) - (radii + config.safety_radius_m)
    assert blocked[(d < 0).any(-1)].all()
    near_gate = grid.point_segment_distance(cells, config.gate) < 1e-6
    assert np.all(field[near_gate & ~blocked] < 1e-6) and (near_gate & ~blocked).any()
    # Never shorter than the straight line, and the wall forces a detour from behind it.
    free = ~blocked
    straight = grid.point_segment_distance(cells, config.gate)
    assert np.all(field[free] >= straight[free] - 1e-4)
    behind = (cells[..., 0] < 10.0) & (cells[..., 1] < 5.0) & free
    assert np.all(field[behind] > straight[behind] + 5.0)
    # Bilinear reads agree with the cells they fall on.
    i, j = 10, 30
    assert grid.path_field_at(field, cells[i, j], config.workspace, RES) == pytest.approx(
        field[i, j]
    )


def _dijkstra_field(config, centres, radii):
    """The reference: the field's graph (8 neighbours, plain costs) solved by Dijkstra in
    float64, from the same free cells and seeds."""
    import heapq

    cells, _ = grid._field_cells(config.workspace, RES)
    inside, d_gate = grid._field_seed(config.workspace, config.gate, RES)
    r = radii + config.safety_radius_m
    d2 = ((cells[..., None, :] - centres) ** 2).sum(-1)
    free = inside & np.all(d2 > r * r, axis=-1)
    best = np.full(free.shape, grid.FIELD_BLOCKED_M)
    seeds = np.argwhere(free & (d_gate <= RES))
    heap = [(float(d_gate[i, j]), (i, j)) for i, j in seeds]
    for v, ij in heap:
        best[ij] = v
    heapq.heapify(heap)
    while heap:
        v, (i, j) = heapq.heappop(heap)
        if v > best[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di or dj) and 0 <= a < free.shape[0] and 0 <= b < free.shape[1]:
                    u = v + RES * math.hypot(di, dj)
                    if free[a, b] and u < best[a, b]:
                        best[a, b] = u
                        heapq.heappush(heap, (u, (a, b)))
    return best


def test_the_sweeps_solve_a_winding_layout_exactly():
    """Three walls with gaps at alternate ends: the way from the entry winds twice across
    the site, so the sweeps need several rounds, and still end where Dijkstra does (NumPy
    and JAX alike)."""
    walls = [(6.0, np.arange(4.0, 20.5, 1.0)), (12.0, np.arange(0.0, 16.5, 1.0))]
    walls.append((18.0, np.arange(4.0, 20.5, 1.0)))
    centres = np.array([[n, e] for n, es in walls for e in es], np.float32)
    radii = np.full(len(centres), 0.6, np.float32)
    config = CorridorConfig(path_field_resolution_m=RES)  # the field takes any obstacles
    field = task.path_field(config, centres, radii)
    want = _dijkstra_field(config, centres, radii)
    np.testing.assert_allclose(field, want, atol=1e-3)
    assert field[2, 20] > 2 * 24.0  # from the entry (24 m from the gate), winding twice
    on_jax = jax.jit(lambda o, r: task.path_field(config, o, r))(jnp.asarray(centres), radii)
    np.testing.assert_allclose(np.asarray(on_jax), field, atol=1e-4)


def test_cues_point_down_the_geodesic():
    centres, radii = _wall_with_a_gap()
    config = CorridorConfig(n_obstacles=len(centres), path_field_resolution_m=RES)
    field = task.path_field(config, centres, radii)
    angles = np.asarray(config.action_angles_rad)
    # Behind the wall at its west end, facing north (the gate): the way round is east.
    cues = task.path_cues(config, np.float32([8.0, 4.0]), np.float32(0.0), field)
    assert cues.shape == (config.num_actions,) and np.all(np.abs(cues) <= 1.0)
    assert angles[np.argmax(cues)] > 0  # a turn to starboard (east) gains the most
    # Open water facing the gate: straight on is (nearly) a full step down the field.
    open_cues = task.path_cues(config, np.float32([18.0, 10.0]), np.float32(0.0), field)
    assert open_cues[np.argmin(np.abs(angles))] > 0.95
    # Facing away from the gate every action loses ground.
    back = task.path_cues(config, np.float32([18.0, 10.0]), np.float32(np.pi), field)
    assert np.all(back < 0)


@pytest.mark.slow
def test_numpy_and_jax_fields_and_observations_agree(params):
    lay = jax.tree_util.tree_map(np.asarray, params.reset_pool.layouts)
    fields = np.asarray(
        jax.jit(jax.vmap(lambda o, r: task.path_field(CFG, o, r)))(
            lay.obstacles_ned[:16], lay.obstacle_radii_m[:16]
        )
    )
    rng = np.random.default_rng(0)
    for i in range(16):
        f_np = task.path_field(CFG, lay.obstacles_ned[i], lay.obstacle_radii_m[i])
        np.testing.assert_allclose(fields[i], f_np, atol=1e-4)
        np.testing.assert_allclose(lay.field[i], f_np, atol=1e-4)  # the pool's own
        pos = rng.uniform([1, 1], [24, 19]).astype(np.float32)
        h = np.float32(rng.uniform(-np.pi, np.pi))
        o_np = task.observe(CFG, pos, h, lay.obstacles_ned[i], lay.obstacle_radii_m[i])
        o_jax = task.observe(
            CFG,
            jnp.asarray(pos),
            jnp.asarray(h),
            jnp.asarray(lay.obstacles_ned[i]),
            jnp.asarray(lay.obstacle_radii_m[i]),
            field=jnp.asarray(lay.field[i]),
        )
        assert o_np.shape == (CFG.observation_size,) == (84 + CFG.num_actions,)
        np.testing.assert_allclose(o_np, np.asarray(o_jax), atol=1e-5)


def test_jax_observe_needs_the_field_and_the_config_is_validated():
    with pytest.raises(ValueError, match="field="):
        task.observe(CFG, jnp.zeros(2), jnp.float32(0), jnp.zeros((12, 2)), jnp.ones(12))
    with pytest.raises(ValueError, match="one vehicle at a time"):
        task.observe(CFG, np.zeros((3, 2)), np.zeros(3), np.zeros((3, 12, 2)), np.ones((3, 12)))
    for bad in (-0.5, 0.05, 3.0, float("nan"), True):
        with pytest.raises(ValueError, match="path_field_resolution_m"):
            CorridorConfig(path_field_resolution_m=bad)
    with pytest.raises(ValueError, match="path_field_resolution_m > 0"):
        task.path_field(CorridorConfig(), np.zeros((10, 2), np.float32), np.ones(10, np.float32))
    assert CorridorConfig().observation_size == 84  # off by default: the paper's vector
    assert "path_field_resolution_m" not in CorridorConfig().observation_spec()
    assert CFG.observation_spec()["path_field_resolution_m"] == RES


@jax.jit
def _scripted(layouts, actions, params):
    def episode(layout, acts):
        obs0, state = ENV.reset_to_layout(layout, params)

        def body(carry, a):
            state, done = carry
            obs, st, r, term, info = ENV.step_env(jax.random.PRNGKey(0), state, a, params)
            rec = {"obs": obs, "reward": r, "outcome": info["outcome"], "done": done}
            return (st, done | term | info["truncated"]), rec

        _, rec = jax.lax.scan(body, (state, jnp.bool_(False)), acts)
        return obs0, rec

    return jax.vmap(episode)(layouts, actions)


@pytest.mark.slow
def test_numpy_jax_trajectory_parity_with_the_cues(params):
    n, t_max = 12, 40
    layouts = ENV.layouts(0, n)
    rng = np.random.default_rng(1)
    actions = rng.choice(CFG.num_actions, size=(n, t_max)).astype(np.int32)
    obs0_j, rec = jax.tree_util.tree_map(np.asarray, _scripted(layouts, actions, params))
    space = ENV.observation_space(params)
    env = NumpyCorridorEnv(CFG)
    for i in range(n):
        obs0 = env.reset(jax.tree_util.tree_map(lambda x, i=i: x[i], layouts))
        np.testing.assert_allclose(obs0, obs0_j[i], atol=1e-5)
        assert space.contains(jnp.asarray(obs0))
        for t in range(t_max):
            obs, r, term, trunc, info = env.step(int(actions[i, t]))
            np.testing.assert_allclose(obs, rec["obs"][i, t], atol=1e-5)
            assert info["outcome"] == rec["outcome"][i, t]
            if term or trunc:
                break
    # A hand-made layout (no field) gets one at reset, the same as the sampler's.
    lay0 = jax.tree_util.tree_map(lambda x: x[0], layouts)
    obs_a, st_a = ENV.reset_to_layout(lay0.replace(field=None), params)
    np.testing.assert_allclose(np.asarray(st_a.field), np.asarray(lay0.field), atol=1e-4)
    np.testing.assert_allclose(np.asarray(obs_a), obs0_j[0], atol=1e-5)


def test_the_vehicle_decision_builds_the_same_observation(params):
    from jaxrov.deploy import loop

    class Argmax:
        def probs(self, obs):
            p = np.zeros(CFG.num_actions)
            p[int(np.argmax(obs[-CFG.num_actions :]))] = 1.0  # follow the best cue
            return p

    lay = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), params.reset_pool.layouts)
    d = loop.decide(Argmax(), CFG, lay.obstacles_ned, lay.obstacle_radii_m, lay.start_pos_ned, 0.3)
    expect = task.observe(
        CFG,
        lay.start_pos_ned,
        np.float32(0.3),
        lay.obstacles_ned,
        lay.obstacle_radii_m,
        field=task.path_field(CFG, lay.obstacles_ned, lay.obstacle_radii_m),
    )
    np.testing.assert_array_equal(d.obs, expect)
    assert d.action == int(np.argmax(expect[-CFG.num_actions :]))


def test_gymnasium_env_with_the_cues_passes_the_checker():
    pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    from jaxrov.gymnasium_env import CorridorGymEnv

    env = CorridorGymEnv(path_field_resolution_m=RES, max_steps=30)
    assert env.observation_space.shape == (84 + 7,)
    assert env.observation_space.low[-7:].tolist() == [-1.0] * 7
    check_env(env)
    obs, _ = env.reset(seed=3)
    for _ in range(30):
        obs, _, term, trunc, _ = env.step(int(np.argmax(obs[-7:])))  # follow the cues
        assert env.observation_space.contains(obs)
        if term or trunc:
            break


def test_a_policy_with_the_cues_passes_the_mission_check_and_the_twin_reads_its_rays(tmp_path):
    import demo_support

    from jaxrov.deploy.log import clean
    from jaxrov.deploy.mission import check_policy_compatible
    from jaxrov.deploy.twin.model import TwinModel
    from jaxrov.export import NumpyPolicy
    from jaxrov.imitation import save_constant_policy

    policy = NumpyPolicy.load(save_constant_policy(tmp_path / "p.npz", CFG))
    m = demo_support.mission()
    config = check_policy_compatible(m, policy)
    assert config.path_field_resolution_m == RES and config.observation_size == 91
    model = TwinModel(policy, divergence_m=0.5)
    start = {
        "kind": "start",
        "t": 0.0,
        "mission": m.to_dict(),
        "config": dataclasses.asdict(config),
    }
    model.feed(clean(start))
    decision = {"kind": "decision", "t": 2.0, "pos_ned": [1.0, 6.0, 1.0], "heading_rad": 0.0}
    model.feed({**decision, "index": 1, "action": 3})
    assert len(model.state()["decision"]["rays"]) == 12  # the rays, not the cues after them


@pytest.mark.slow
def test_a_short_training_with_the_cues_writes_a_policy_that_observes_them(tmp_path):
    from jaxrov import presets, train
    from jaxrov.export import NumpyPolicy

    cfg = presets.make_config(
        num_envs=32, num_steps=8, total_steps=32 * 8 * 2, hidden_sizes=(16,), pool_size=64,
        updates_per_chunk=1, eval_layouts=16, checkpoint_every=0,
    )  # fmt: skip
    env = {"n_obstacles": 6, "path_field_resolution_m": RES}
    res = train.train(cfg, env, out=str(tmp_path / "run"), log=lambda _: None)
    policy = NumpyPolicy.load(tmp_path / "run" / "policy.npz")
    assert policy.config.path_field_resolution_m == RES
    assert policy.observation_size == 91 and policy.spec["path_field_resolution_m"] == RES
    assert res["greedy_eval"][0]["episodes"] == 16


@jax.jit
def _pool_rollout(key, params):
    """16 envs, 120 auto-resetting steps from the pool under random actions: per step the
    observation and what it must have been built from."""
    n = 16
    k0, k1 = jax.random.split(key)
    _, state = jax.vmap(ENV.reset, (0, None))(jax.random.split(k0, n), params)
    step = jax.vmap(ENV.step, (0, 0, 0, None))

    def body(state, k):
        k_a, k_s = jax.random.split(k)
        a = jax.random.randint(k_a, (n,), 0, CFG.num_actions)
        obs, state, *_ = step(jax.random.split(k_s, n), state, a, params)
        rec = (obs, state.pos_ned, state.heading_rad, state.obstacles_ned,
               state.obstacle_radii_m, state.field_index)  # fmt: skip
        return state, rec

    first = (state.obstacles_ned, state.obstacle_radii_m)
    return first, jax.lax.scan(body, state, jax.random.split(k1, 120))[1]


@pytest.mark.slow
def test_episodes_from_the_pool_read_their_own_field(params):
    """The auto-reset does not copy a field into each new episode's state: it reads the
    pool's row (field_index). Every observation must still be the one of its own layout."""
    first, rec = jax.tree_util.tree_map(np.asarray, _pool_rollout(jax.random.PRNGKey(4), params))
    obs, pos, heading, obstacles, radii, index = rec
    pool = jax.tree_util.tree_map(np.asarray, params.reset_pool.layouts)
    own = [task.path_field(CFG, first[0][e], first[1][e]) for e in range(16)]
    assert (index >= 0).any() and (index == -1).any()  # both kinds of episode were seen
    for t in range(0, 120, 3):
        for e in range(16):
            i = index[t, e]
            field = own[e] if i < 0 else pool.field[i]
            if i >= 0:  # the state's layout is that pool entry's
                np.testing.assert_array_equal(obstacles[t, e], pool.obstacles_ned[i])
            expect = task.observe(
                CFG, pos[t, e], heading[t, e], obstacles[t, e], radii[t, e], field=field
            )
            np.testing.assert_allclose(obs[t, e], expect, atol=1e-5)


def _narrow_and_wide():
    """A wall across the corridor at north 12 m with two ways through: a gap 0.3 m wide
    between inflated circles at east 5 m (straight ahead of a start there) and one 3.1 m
    wide at east 9.2 m, a few metres to starboard (inflated radius 1.25 m)."""
    east = [1.1, 3.6, 6.4, 12.0, 14.5, 17.0, 19.5]
    centres = np.array([[12.0, e] for e in east], np.float32)
    radii = np.full(len(east), 0.75, np.float32)
    return centres, radii


def test_the_clearance_costmap_prefers_the_wide_gap():
    centres, radii = _narrow_and_wide()
    plain = CorridorConfig(n_obstacles=len(centres), path_field_resolution_m=RES)
    costed = dataclasses.replace(plain, path_field_clearance_m=1.0)
    f_plain = task.path_field(plain, centres, radii)
    f_cost = task.path_field(costed, centres, radii)
    start, north = np.float32([9.0, 5.0]), np.float32(0.0)
    angles = np.asarray(plain.action_angles_rad)
    # The plain field goes straight through the narrow gap; the costmap turns to the wide one.
    assert abs(angles[np.argmax(task.path_cues(plain, start, north, f_plain))]) < 0.3
    assert angles[np.argmax(task.path_cues(costed, start, north, f_cost))] >= math.radians(30)
    # Far from everything the costmap is the plain distance; near a wall it costs more.
    cells, _ = grid._field_cells(plain.workspace, RES)
    open_water = (cells[..., 0] > 16.0) & (np.abs(cells[..., 1] - 10.0) < 3.0)
    np.testing.assert_allclose(f_cost[open_water], f_plain[open_water], atol=1e-4)
    assert np.all(f_cost >= f_plain - 1e-4)
    # One source: NumPy and JAX agree, and the cues stay in [-1, 1].
    f_jax = jax.jit(lambda o, r: task.path_field(costed, o, r))(jnp.asarray(centres), radii)
    np.testing.assert_allclose(np.asarray(f_jax), f_cost, atol=1e-4)
    cues = task.path_cues(costed, np.float32([5.0, 0.4]), np.float32(1.0), f_cost)
    assert np.all(np.abs(cues) <= 1.0)
    assert costed.observation_spec()["path_field_clearance_m"] == 1.0
    assert "path_field_clearance_m" not in plain.observation_spec()
    for bad in (-1.0, 6.0, True, "1"):
        with pytest.raises(ValueError, match="path_field_clearance_m"):
            dataclasses.replace(plain, path_field_clearance_m=bad)
    with pytest.raises(ValueError, match="set path_field_resolution_m > 0"):
        CorridorConfig(path_field_clearance_m=1.0)


def test_checked_cues_mark_the_moves_that_end_the_episode():
    # One small obstacle whose inflated disc (0.1 + 0.5 m) the straight step from (12, 10)
    # north cuts, though both ends of the step lie outside it; and a vehicle facing the
    # west wall, 0.6 m from it.
    centres = np.array([[12.5, 10.5], [3.0, 15.0]], np.float32)
    radii = np.array([0.1, 0.5], np.float32)
    plain = CorridorConfig(n_obstacles=2, path_field_resolution_m=RES, path_field_clearance_m=1.0)
    checked = dataclasses.replace(plain, path_cues_check_moves=True)
    field = task.path_field(plain, centres, radii)
    angles = np.asarray(plain.action_angles_rad)
    cue_jit = jax.jit(lambda p, h, f, o, r: task.path_cues(checked, p, h, f, o, r))
    for pos, heading in (([12.0, 10.0], 0.0), ([12.0, 0.6], -np.pi / 2), ([18.0, 10.0], 0.3)):
        pos, heading = np.float32(pos), np.float32(heading)
        cues = task.path_cues(checked, pos, heading, field, centres, radii)
        here = grid.path_field_at(field, pos, plain.workspace, RES, free_corners=True)
        scale = 1.0 + task.PATH_FIELD_CLEARANCE_GAIN  # a costmap metre costs up to this
        for a, angle in enumerate(angles):  # each action's step judged on its own
            end, _ = task.move(plain, pos, heading, np.float32(angle))
            outcome = task.classify(plain, pos, end, centres, radii)
            ahead = grid.path_field_at(field, end, plain.workspace, RES, free_corners=True)
            gain = np.clip((here - ahead) / (plain.step_length_m * scale), -1.0, 1.0)
            fatal = outcome in (task.COLLISION, task.OUT_OF_AREA)
            want = -1.0 if fatal else gain
            np.testing.assert_allclose(cues[a], want, atol=1e-6, err_msg=f"{pos} {a} {outcome}")
        jax_cues = cue_jit(pos, heading, jnp.asarray(field), jnp.asarray(centres), radii)
        np.testing.assert_allclose(np.asarray(jax_cues), cues, atol=1e-5)
        obs = task.observe(checked, pos, heading, centres, radii)
        np.testing.assert_array_equal(obs[-plain.num_actions :], cues)
    straight = int(np.argmin(np.abs(angles)))
    assert task.path_cues(plain, np.float32([12, 10]), np.float32(0), field)[straight] > -1
    cut = task.path_cues(checked, np.float32([12, 10]), np.float32(0), field, centres, radii)
    assert cut[straight] == -1  # the step that cuts the disc's edge
    west = np.float32(-np.pi / 2)
    wall = task.path_cues(checked, np.float32([12, 0.6]), west, field, centres, radii)
    assert np.all(wall[np.abs(angles) < 0.5] == -1)  # the steps that leave the workspace
    with pytest.raises(ValueError, match="needs the layout's obstacles"):
        task.path_cues(checked, np.float32([12, 10]), np.float32(0), field)
    assert checked.observation_spec()["path_cues_check_moves"] is True
    assert "path_cues_check_moves" not in plain.observation_spec()
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match="path_cues_check_moves must be True or False"):
            dataclasses.replace(plain, path_cues_check_moves=bad)
    with pytest.raises(ValueError, match="path_cues_check_moves marks the path cues"):
        CorridorConfig(path_cues_check_moves=True)


def test_free_corner_reads_ignore_blocked_cells():
    centres, radii = _wall_with_a_gap()
    config = CorridorConfig(n_obstacles=len(centres), path_field_resolution_m=RES)
    field = task.path_field(config, centres, radii)
    blocked = np.float32(grid.FIELD_BLOCKED_M)
    cells, _ = grid._field_cells(config.workspace, RES)
    # Cell corners beside the wall: free, with a blocked neighbour to the north.
    free = field < blocked
    edge = free[:-1, :] & ~free[1:, :]
    i, j = np.argwhere(edge)[0]
    point = (cells[i, j] + cells[i + 1, j]) / 2  # half-way to the blocked corner
    args = (config.workspace, RES)
    mixed = grid.path_field_at(field, point, *args)
    clean = grid.path_field_at(field, point, *args, free_corners=True)
    assert mixed > 40.0  # half of the 100 m of the blocked corner
    np.testing.assert_allclose(clean, field[i, j], rtol=1e-6)  # the free corner's value
    inside = np.argwhere(~free[:-1, :-1] & ~free[1:, :-1] & ~free[:-1, 1:] & ~free[1:, 1:])[0]
    assert (
        grid.path_field_at(field, cells[tuple(inside)] + 0.1, *args, free_corners=True) == blocked
    )
    rng = np.random.default_rng(1)
    pts = rng.uniform([0, 0], [25, 20], (200, 2)).astype(np.float32)
    want = grid.path_field_at(field, pts, *args, free_corners=True)
    got = jax.jit(lambda f, p: grid.path_field_at(f, p, *args, free_corners=True))(field, pts)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)
    assert np.all((want < blocked) | (want == blocked))
    # With no blocked cell, both reads are the same bilinear value.
    ramp = np.arange(field.size, dtype=np.float32).reshape(field.shape) / 40.0
    np.testing.assert_allclose(
        grid.path_field_at(ramp, pts, *args, free_corners=True),
        grid.path_field_at(ramp, pts, *args),
        rtol=1e-6,
    )
