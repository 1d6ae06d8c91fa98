"""The corridor environment as pure, batched JAX functions: a gymnax 1.x environment.

``CorridorEnv`` subclasses gymnax's ``Environment`` (spaces from
``gymnax.environments.spaces``, the 1.x step API), so gymnax wrappers and PureJaxRL-style
trainers plug in::

    env = CorridorEnv()                      # or gymnax.make("jaxrov/Corridor-v0")
    params = env.default_params
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)
    env.action_space(params).n, env.observation_space(params).shape   # 7, (84,)

``step`` auto-resets; ``info["final_observation"]`` is the observation reached before
the reset. It batches with ``jax.vmap`` (params broadcast with ``in_axes=None``). The rules
(observation, kinematics, outcome, reward) are those of :mod:`jaxrov.task`, shared with
the NumPy simulator and the deployment loop. ``import jaxrov`` registers the ids
``jaxrov/Corridor-v0`` (10 obstacles, the paper's) and ``jaxrov/Corridor-{5,15,20}-v0``
with ``gymnax.make`` (see :mod:`jaxrov.registration`).

Design choices, and why:

* **Configuration vs data.** ``EnvParams.config`` is a hashable :class:`CorridorConfig`,
  static under ``jit`` (it fixes shapes: obstacles, grid, rays). ``EnvParams.reset_pool``
  is traced data. A jitted ``step`` compiles once per params structure
  (``tests/test_env.py`` proves it with ``chex.assert_max_traces``).
* **Cheap auto-reset from a pre-sampled pool.** gymnax samples a full reset inside every
  ``step`` and selects it with ``where``, so every step pays for layout generation (here
  a rejection sampler, ~20x the cost of a step) although few episodes end. Under ``vmap`` a
  per-env ``cond`` becomes a ``select`` and cannot skip that work. Instead
  ``default_params`` carries a pool of ``pool_size`` layouts *with their initial
  observations* already computed: a reset is a gather. The default pool holds 16 384
  layouts (5.5 MB of initial observations, small enough to stay in cache: 65 536 costs
  ~15 % of the throughput in ``benchmarks/env_throughput.py``), drawn from a key stream
  disjoint from the evaluation layouts, so evaluation stays held out;
  :meth:`CorridorEnv.with_reset_pool` draws a new pool (a trainer can refresh it between
  chunks). With observation noise switched on the initial
  observation is recomputed at reset, since it is then random.
* **Termination vs truncation.** Success, collision and leaving the area terminate; the
  step limit truncates (``step`` returns both flags, as gymnax 1.x does). ``info`` carries
  ``terminated``, ``truncated``, ``outcome`` and ``final_observation``, the observation of
  the state actually reached *before* the auto-reset, which a trainer needs to bootstrap a
  truncated episode with ``V(final_observation)``.
* **Identical layouts on demand.** :func:`layout_key` names layout ``i`` of seed ``s``;
  :meth:`CorridorEnv.layouts` makes a batch of them and :meth:`CorridorEnv.reset_to_layout`
  starts an episode on one, so every controller faces exactly the same layouts.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment as gymnax_env
from gymnax.environments import spaces

from jaxrov import disturbance as D
from jaxrov import estimator as E
from jaxrov import grid, task
from jaxrov import sonar as S
from jaxrov.task import CorridorConfig

# Key streams: layouts for the reset pool and for evaluation never share keys.
POOL_STREAM = 0
EVAL_STREAM = 1
#: ``fold_in(layout key, DISTURBANCE_STREAM)`` draws an episode's disturbances: from the layout
#: key alone, never from a method, so every controller faces the same conditions.
DISTURBANCE_STREAM = 2
#: Uniforms one disturbed step consumes: the position fix, then the true motion.
N_STEP_DRAWS = D.N_FIX_DRAWS + D.N_DRIFT_DRAWS


@struct.dataclass
class Layout:
    """One episode's world. Batched layouts carry a leading axis on every field.

    start_pos_ned: (2,) float32, NED metres. start_heading_rad: () float32.
    obstacles_ned: (N, 2) float32 centres, NED metres. obstacle_radii_m: (N,) float32
    (true radii; the safety radius is added by the rules). current_ned_mps: (2,) float32
    drift current (zero unless ``current_max_mps`` > 0).

    With disturbances (``EnvParams.disturbance`` set; None otherwise): ``disturbance`` the
    episode's drawn conditions (:class:`jaxrov.disturbance.EpisodeDisturbance`; its
    ``n_obstacles`` active slots come first, the others are parked, radius 0), ``fix`` the
    positioning system's state after the first fix, ``first_fix_ned`` (2,) and
    ``first_fix_heading_rad`` () that first fix (the estimator starts from it).

    ``field``: the layout's cost-to-go field ``(H, W)`` (:func:`jaxrov.task.path_field`)
    when ``config.path_field_resolution_m`` > 0, else None.
    """

    start_pos_ned: chex.Array
    start_heading_rad: chex.Array
    obstacles_ned: chex.Array
    obstacle_radii_m: chex.Array
    current_ned_mps: chex.Array
    disturbance: D.EpisodeDisturbance | None = None
    fix: D.FixState | None = None
    first_fix_ned: chex.Array | None = None
    first_fix_heading_rad: chex.Array | None = None
    field: chex.Array | None = None


@struct.dataclass
class ResetPool:
    """Pre-sampled layouts ``(P, ...)`` and their initial observations ``(P, D)``.

    Stored as one row per entry and dtype (``rows``, ``(P, W)`` each; ``spec`` says which
    columns hold which field): the auto-reset gathers every environment's entry at every step
    (and keeps it only where an episode ended), and one gather of a row costs less than one
    gather per field (6 of them in the nominal world, some 30 in a disturbed one; measured
    +8-11 % env-steps/s in both, docs/benchmarks.md). The layouts' cost-to-go ``field``
    ``(P, H, W)``, when the config observes it, stays a table of its own (read a few cells
    at a time, :class:`grid.PooledField`). Build it with :meth:`from_layouts`; read it with
    :attr:`layouts`, :attr:`obs` and :meth:`entry`."""

    rows: tuple
    spec: tuple = struct.field(pytree_node=False)
    field: chex.Array | None = None

    @classmethod
    def from_layouts(cls, layouts: Layout, obs) -> ResetPool:
        """The pool of batched ``layouts`` ``(P, ...)`` and their observations ``obs``
        ``(P, D)``: every field but ``field`` packed into the rows of its dtype."""
        leaves, treedef = jax.tree_util.tree_flatten((obs, layouts.replace(field=None)))
        size = obs.shape[0]
        dtypes, groups, widths, columns = [], [], [], []
        for leaf in leaves:
            dtype = jnp.dtype(leaf.dtype)
            if dtype not in dtypes:
                dtypes.append(dtype)
                groups.append([])
                widths.append(0)
            g = dtypes.index(dtype)
            column = jnp.reshape(leaf, (size, -1))
            columns.append((g, widths[g], column.shape[1], tuple(leaf.shape[1:])))
            groups[g].append(column)
            widths[g] += column.shape[1]
        rows = tuple(jnp.concatenate(g, axis=1) for g in groups)
        return cls(rows=rows, field=layouts.field, spec=(treedef, tuple(columns)))

    def _unpack(self, rows):
        treedef, columns = self.spec
        leaves = [
            jnp.reshape(rows[g][..., o : o + w], rows[g].shape[:-1] + shape)
            for g, o, w, shape in columns
        ]
        return jax.tree_util.tree_unflatten(treedef, leaves)

    @property
    def size(self) -> int:
        """``P``, the number of entries."""
        return self.rows[0].shape[-2]

    @property
    def obs(self):
        """``(P, D)`` the entries' initial observations."""
        return self._unpack(self.rows)[0]

    @property
    def layouts(self) -> Layout:
        """The entries as a batched :class:`Layout` (``field`` included)."""
        return self._unpack(self.rows)[1].replace(field=self.field)

    def entry(self, idx):
        """``(layout, obs)`` of entry ``idx`` (one gather per dtype), its ``field`` None:
        an episode reads it from :attr:`field` by index (:func:`field_source`)."""
        obs, layout = self._unpack(tuple(r[idx] for r in self.rows))
        return layout, obs


@struct.dataclass
class EnvState:
    """Traced state of one episode (batched by ``vmap``).

    pos_ned: (2,) NED metres; heading_rad: () from north, clockwise; obstacles_ned (N, 2);
    obstacle_radii_m (N,); current_ned_mps (2,); progress: () in [0, 1];
    milestones_done: (M,) bool; step_count: () int32; episode_return: () float32.

    ``pos_ned``, ``heading_rad`` and ``current_ned_mps`` are the TRUE pose and current: outcomes
    are judged on them. With disturbances (None otherwise): ``disturbance`` the episode's
    conditions, ``fix`` the positioning system's state (:class:`jaxrov.disturbance.FixState`),
    ``estimate`` the state estimator's (:class:`jaxrov.estimator.EstimatorState`): the
    observation, and every baseline, use ``estimate.pos_ned`` / ``estimate.heading_rad``
    (:func:`estimated_pose`). ``field``: the layout's cost-to-go field when the config
    observes it (None otherwise), valid while ``field_index`` is -1; an episode that the
    pool's auto-reset started reads its field from the pool's table at row ``field_index``
    (``field`` then still holds an earlier episode's: see :func:`field_source`).
    ``sonar_map`` ``(H, W)`` and ``sonar_ping`` (): with a sonar (``config.sonar_range_m``),
    the log-odds map built so far (:mod:`jaxrov.sonar`, at the observed pose) and the pings
    since the episode began (the head's place in its sweep); None otherwise.
    ``course_rad`` and ``crab_rad`` (): with ``config.course_keeping`` in a disturbed world,
    the course over ground the actions turn (in the estimate's frame: the vehicle's
    compass) and the crab angle last steered against the estimated drift (course minus the
    commanded heading, :func:`jaxrov.task.keep_course`); None otherwise.
    """

    pos_ned: chex.Array
    heading_rad: chex.Array
    obstacles_ned: chex.Array
    obstacle_radii_m: chex.Array
    current_ned_mps: chex.Array
    progress: chex.Array
    milestones_done: chex.Array
    step_count: chex.Array
    episode_return: chex.Array
    disturbance: D.EpisodeDisturbance | None = None
    fix: D.FixState | None = None
    estimate: E.EstimatorState | None = None
    field: chex.Array | None = None
    field_index: chex.Array | None = None
    sensed: chex.Array | None = None
    sonar_map: chex.Array | None = None
    sonar_ping: chex.Array | None = None
    course_rad: chex.Array | None = None
    crab_rad: chex.Array | None = None


@struct.dataclass
class EnvParams:
    """Static configuration plus the (traced) auto-reset pool and disturbances.

    ``disturbance``: None (the nominal world: the disturbances compile out) or
    :class:`jaxrov.disturbance.DisturbanceParams`, every range a traced leaf, so one compiled
    program covers a distribution and a sweep does not recompile; ``config.n_obstacles`` is
    then the static pad ``k_pad >= obstacle_count[1]``. ``estimator``: the filter's noise
    model (None: :func:`jaxrov.estimator.passthrough_params`, the estimate is the fix).
    ``sensed_map`` (static; the map-free track's evaluation): the state remembers which
    obstacles the occupancy grid has seen (``EnvState.sensed``, from the observed pose), and
    the planners and the shield plan on those only (:func:`known_obstacles`).
    ``observe_truth`` (static): build the observation from the true pose (the ceiling: what
    a policy with perfect positioning achieves under the same disturbances). Build them with
    :meth:`CorridorEnv.with_disturbance`, which checks them. ``sonar``: the world's sonar
    conditions when the config has a sonar (None: :class:`jaxrov.sonar.SonarParams`'
    defaults; :data:`jaxrov.sonar.HARBOUR_SONAR` names a harbour's), traced.
    """

    config: CorridorConfig = struct.field(pytree_node=False, default_factory=CorridorConfig)
    reset_pool: ResetPool | None = None
    disturbance: D.DisturbanceParams | None = None
    estimator: E.EstimatorParams | None = None
    observe_truth: bool = struct.field(pytree_node=False, default=False)
    sensed_map: bool = struct.field(pytree_node=False, default=False)
    sonar: S.SonarParams | None = None

    @property
    def max_steps_in_episode(self) -> int:
        """gymnax's name for the step limit (``config.max_steps``)."""
        return self.config.max_steps


def known_obstacles(state: EnvState, config: CorridorConfig | None = None):
    """``(obstacles_ned, radii_m)`` a planner or shield may use in this state: the mission's
    map, or on the map-free track (``EnvParams.sensed_map``) what the grid has seen so far,
    or with a sonar the built map's blocked cells nearest the estimated pose
    (:func:`jaxrov.sonar.map_obstacles`; ``config`` then needed for its geometry)."""
    if state.sonar_map is not None:
        if config is None or config.sonar is None:
            raise ValueError("a sonar world's obstacles are its built map: pass its config")
        return S.map_obstacles(config.sonar, state.sonar_map, estimated_pose(state)[0])
    return D.known_obstacles(state.obstacles_ned, state.obstacle_radii_m, state.sensed)


def _with_sensed(state: EnvState, params: EnvParams, pos, heading) -> EnvState:
    """``state`` with its memory of sensed obstacles grown by what the grid sees from
    ``(pos, heading)`` (a map-free evaluation; otherwise ``state`` itself)."""
    if not params.sensed_map:
        return state
    now = task.sensed(params.config, pos, heading, state.obstacles_ned, state.obstacle_radii_m)
    return state.replace(sensed=now if state.sensed is None else state.sensed | now)


def estimated_pose(state: EnvState):
    """``(pos_ned (2,), heading_rad ())`` a controller may use: the estimator's estimate
    when the world is disturbed, else the (noiseless) true pose. With course keeping the
    angle is the course the vehicle makes good (``state.course_rad``), the frame its actions
    turn."""
    if state.estimate is None:
        return state.pos_ned, state.heading_rad
    if state.course_rad is not None:
        return state.estimate.pos_ned, state.course_rad
    return state.estimate.pos_ned, state.estimate.heading_rad


def true_pose(state: EnvState):
    """``(pos_ned (2,), heading_rad ())``, the truth in the frame of :func:`estimated_pose`:
    with course keeping the true heading plus the crab angle (the course made good but for
    the drift estimate's error)."""
    if state.crab_rad is None:
        return state.pos_ned, state.heading_rad
    return state.pos_ned, grid.wrap_angle(state.heading_rad + state.crab_rad)


def controller_pose(state: EnvState, truth: bool = False):
    """:func:`true_pose` when ``truth`` (a ceiling, not a fair baseline), else
    :func:`estimated_pose`: the pose every method plans from."""
    return true_pose(state) if truth else estimated_pose(state)


def layout_key(seed: int, index, stream: int = EVAL_STREAM) -> chex.PRNGKey:
    """The key of layout ``index`` in the seeded set ``seed``: layouts are reproducible one by
    one, whatever batch they are generated in."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), stream), index)


def _sample_in_quad(key, quad: np.ndarray, shape) -> jax.Array:
    """Points ``shape + (2,)`` uniform in a convex quadrilateral (:func:`grid.quad_point`)."""
    k_tri, k_u, k_v = jax.random.split(key, 3)
    w = jax.random.uniform(k_tri, shape)
    u = jax.random.uniform(k_u, shape)
    v = jax.random.uniform(k_v, shape)
    return grid.quad_point(quad, w, u, v)


def _clear_of_start_and_gate(centres, radii, start, config: CorridorConfig):
    """Whether circles ``(..., 2)``, ``(...)`` keep the start zone and the whole gate
    segment clear by their clearances (plus the safety radius). Returns ``(...)`` bool."""
    r = radii + config.safety_radius_m
    ok = jnp.linalg.norm(centres - start, axis=-1) > r + config.start_clearance_m
    d_gate = grid.point_segment_distance(centres, jnp.asarray(config.gate))
    return ok & (d_gate > r + config.gate_clearance_m)


def layout_is_valid(layout: Layout, config: CorridorConfig) -> jax.Array:
    """Whether one layout meets the constraints the sampler rejects candidates for: the
    start and gate zones clear, no two obstacles overlapping. () bool. (Centres lie inside
    the workspace by construction.)"""
    c, r = layout.obstacles_ned, layout.obstacle_radii_m
    active = r > 0.0  # parked (padding) slots have radius 0; true radii are > 0
    d = jnp.linalg.norm(c[:, None] - c[None], axis=-1)
    apart = (d > r[:, None] + r[None]) | jnp.eye(config.n_obstacles, dtype=bool)
    apart |= ~active[:, None] | ~active[None]
    zones = _clear_of_start_and_gate(c, r, layout.start_pos_ned, config) | ~active
    return jnp.all(apart) & jnp.all(zones)


def _raise_if_invalid(n_bad, num: int, config: CorridorConfig) -> None:
    n_bad = int(n_bad)
    if n_bad:
        raise ValueError(
            f"the layout sampler could not place {config.n_obstacles} obstacles of radius "
            f"{config.obstacle_radius_range_m} m in {n_bad} of {num} layouts while keeping them "
            f"apart and clear of the start ({config.start_clearance_m} m) and the gate "
            f"({config.gate_clearance_m} m): use fewer or smaller obstacles, smaller "
            "clearances, or more candidates_per_obstacle"
        )


def sample_layout(
    key: chex.PRNGKey,
    config: CorridorConfig,
    disturbance: D.DisturbanceParams | None = None,
) -> Layout:
    """Sample one layout: a start on the entry side facing the goal, and ``n_obstacles``
    non-overlapping circles inside the workspace that keep the start and the gate clear.

    Obstacles are placed one at a time (a ``lax.scan``); each takes the first of
    ``candidates_per_obstacle`` candidates that satisfies every constraint. If none does
    (vanishingly rare at densities the config accepts), the last candidate is used anyway,
    so the shapes stay static; :meth:`CorridorEnv.layouts` and the reset pool check every
    layout with :func:`layout_is_valid` and raise a ``ValueError`` rather than hand out a
    broken one.

    With ``disturbance`` (:class:`jaxrov.disturbance.DisturbanceParams`, traced) the episode's
    conditions are drawn from ``fold_in(key, DISTURBANCE_STREAM)``: K obstacles from its range
    (``config.n_obstacles`` is the pad; slots from K on are parked), radii from its range, the
    current, and the first position fix. The first K slots are exactly the K-obstacle layout
    of the undisturbed sampler (``split(k, K)`` is a prefix of ``split(k, k_pad)``).
    """
    n, m = config.n_obstacles, config.candidates_per_obstacle
    # Four keys, two unused since the drift current became a disturbance: the layouts of a
    # seed stay those of every earlier version.
    k_start, k_obs, _, _ = jax.random.split(key, 4)
    start = config.start_point(jax.random.uniform(k_start, ()))
    to_goal = jnp.asarray(config.goal) - start
    heading = jnp.arctan2(to_goal[1], to_goal[0])
    if disturbance is None:
        lo, hi = config.obstacle_radius_range_m
    else:
        k_dist = jax.random.fold_in(key, DISTURBANCE_STREAM)
        episode = D.sample_episode(k_dist, disturbance, config.decision_period_s)
        lo, hi = disturbance.obstacle_radius_m[0], disturbance.obstacle_radius_m[1]

    def place(carry, k):
        centres, radii, i = carry
        k_c, k_r = jax.random.split(k)
        cand = _sample_in_quad(k_c, config.workspace, (m,))  # (m, 2)
        if disturbance is None:
            rad = jax.random.uniform(k_r, (m,), minval=lo, maxval=hi)
        else:  # the same draws from a traced range
            rad = D.scale_uniform(jax.random.uniform(k_r, (m,)), lo, hi)
        ok = _clear_of_start_and_gate(cand, rad, start, config)
        # No overlap with obstacles already placed (slots >= i are not placed yet).
        d_obs = jnp.linalg.norm(cand[:, None] - centres[None], axis=-1)  # (m, n)
        placed = jnp.arange(n) < i
        ok &= jnp.all((d_obs > rad[:, None] + radii[None]) | ~placed[None], axis=-1)
        j = jnp.where(jnp.any(ok), jnp.argmax(ok), m - 1)
        centres = centres.at[i].set(cand[j])
        radii = radii.at[i].set(rad[j])
        return (centres, radii, i + 1), None

    init = (jnp.zeros((n, 2), jnp.float32), jnp.zeros((n,), jnp.float32), jnp.int32(0))
    if n > 0:  # static; an empty scan would still trace ``place`` on size-0 arrays
        (centres, radii, _), _ = jax.lax.scan(place, init, jax.random.split(k_obs, n))
    else:
        centres, radii = init[0], init[1]
    field = None
    if disturbance is not None:
        active = D.obstacle_mask(episode.n_obstacles, n)
        centres, radii = D.mask_obstacles(centres, radii, active)
    if config.path_field_resolution_m > 0:
        field = task.path_field(config, centres, radii)
    if disturbance is not None:
        start32, heading32 = start.astype(jnp.float32), heading.astype(jnp.float32)
        u_fix = D.uniforms(jax.random.fold_in(k_dist, 1), D.N_FIX_DRAWS)
        fix_pos, fix_h, _, fix_state = D.fix_from_draws(
            u_fix, episode, D.init_fix_state(episode), start32, heading32
        )
        return Layout(
            start32,
            heading32,
            centres,
            radii,
            episode.current0_ned_mps,
            disturbance=episode,
            fix=fix_state,
            first_fix_ned=fix_pos,
            first_fix_heading_rad=fix_h,
            field=field,
        )
    return Layout(
        start.astype(jnp.float32),
        heading.astype(jnp.float32),
        centres,
        radii,
        jnp.zeros((2,), jnp.float32),  # still water: a current is a disturbance
        field=field,
    )


def _initial_state(
    layout: Layout, config: CorridorConfig, estimator: E.EstimatorParams | None = None
) -> EnvState:
    extra = {}
    if layout.disturbance is not None:
        extra = dict(
            disturbance=layout.disturbance,
            fix=layout.fix,
            estimate=E.init(layout.first_fix_ned, layout.first_fix_heading_rad, _filter(estimator)),
        )
        if config.course_keeping:
            extra.update(course_rad=layout.first_fix_heading_rad, crab_rad=jnp.float32(0.0))
    return EnvState(
        pos_ned=layout.start_pos_ned,
        heading_rad=layout.start_heading_rad,
        obstacles_ned=layout.obstacles_ned,
        obstacle_radii_m=layout.obstacle_radii_m,
        current_ned_mps=layout.current_ned_mps,
        progress=task.progress(config, layout.start_pos_ned).astype(jnp.float32),
        milestones_done=jnp.zeros((len(config.milestones),), bool),
        step_count=jnp.int32(0),
        episode_return=jnp.float32(0.0),
        field=layout.field,
        field_index=None if layout.field is None else jnp.int32(-1),
        **extra,
        **_empty_sonar(config),
    )


def _empty_sonar(config: CorridorConfig) -> dict:
    """A new episode's sonar state: the empty map, no ping yet (nothing without a sonar)."""
    if config.sonar is None:
        return {}
    return dict(sonar_map=config.sonar.empty_map(jnp), sonar_ping=jnp.int32(0))


def _sonar_params(params: EnvParams) -> S.SonarParams:
    return S.SonarParams() if params.sonar is None else params.sonar


def _sonar_uniforms(words, config: CorridorConfig):
    """The sonar's uniforms for one decision from two uint32 seed words."""
    n = S.draws_per_decision(config.sonar)
    return D.uniforms_from_bits(D.expand_words(words, (n + 1) // 2))[:n]


def _first_pose(state: EnvState, params: EnvParams):
    """The pose the first observation is built from (the first fix's estimate, or truth)."""
    return controller_pose(state, params.observe_truth)


def _observe_layout(layout: Layout, config: CorridorConfig, observe_truth: bool, pos_std_m):
    """The first observation of ``layout``; ``pos_std_m`` the sigma it reports
    (:func:`_pos_std` of the episode's initial state)."""
    disturbed = layout.disturbance is not None and not observe_truth
    return task.observe(
        config,
        layout.first_fix_ned if disturbed else layout.start_pos_ned,
        layout.first_fix_heading_rad if disturbed else layout.start_heading_rad,
        layout.obstacles_ned,
        layout.obstacle_radii_m,
        field=layout.field,
        pos_std_m=pos_std_m,
        sonar_map=None if config.sonar is None else config.sonar.empty_map(jnp),
    )


def _filter(estimator: E.EstimatorParams | None) -> E.EstimatorParams:
    """The filter's parameters (None: :func:`jaxrov.estimator.passthrough_params`)."""
    return E.passthrough_params() if estimator is None else estimator


def _pos_std(state: EnvState, estimator, observe_truth: bool):
    """The sigma the observation reports: the estimate's, 0 for the truth."""
    if state.estimate is None or observe_truth:
        return jnp.float32(0.0)
    return E.estimate(state.estimate, _filter(estimator))[2]


def field_source(state: EnvState, params: EnvParams):
    """What the observation reads an episode's cost-to-go field from: None (the config does
    not observe it), ``state.field``, or, with a reset pool, a :class:`grid.PooledField`
    (the pool's row ``state.field_index`` for an episode the auto-reset drew from it)."""
    if state.field is None:
        return None
    pool = params.reset_pool
    if pool is None or pool.field is None:
        return state.field
    return grid.PooledField(state.field, pool.field, state.field_index)


def _pool_episode(pool: ResetPool, idx, state: EnvState, config, estimator=None):
    """``(initial state, initial observation)`` of pool entry ``idx``, without gathering its
    field: the episode reads it from the pool (``field_index``); the field leaf keeps
    ``state``'s, so the auto-reset's select leaves it alone."""
    layout, obs = pool.entry(idx)
    state_re = _initial_state(layout, config, estimator)
    if state.field is None:
        return state_re, obs
    return state_re.replace(field=state.field, field_index=idx.astype(jnp.int32)), obs


def knob_world(config: CorridorConfig) -> tuple[D.DisturbanceParams, E.EstimatorParams | None]:
    """The disturbed world a config's noise knobs name (:data:`jaxrov.task.NOISE_KNOBS`):
    :func:`jaxrov.disturbance.from_config` (i.i.d. fix noise, execution noise on each turn, a
    still current drawn up to ``current_max_mps``), observed through the raw fix: a
    pass-through estimator that reports ``position_noise_std_m`` as its sigma
    (:func:`jaxrov.estimator.passthrough_params`; None, the plain pass-through, without
    position noise)."""
    sigma = config.position_noise_std_m
    return D.from_config(config), (E.passthrough_params(sigma) if sigma > 0.0 else None)


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _judge(c: CorridorConfig, state: EnvState, pos):
    """The task's verdict on the TRUE move ``state.pos_ned -> pos``:
    ``(outcome, progress, reward, milestones_done, step_count, terminated, truncated)``;
    the step limit truncates (outcome TIMEOUT) an episode nothing else ended."""
    obstacles = (state.obstacles_ned, state.obstacle_radii_m)
    outcome = task.classify(c, state.pos_ned, pos, *obstacles)
    p = task.progress(c, pos).astype(jnp.float32)
    r, milestones = task.move_reward(
        c, state.progress, p, state.milestones_done, outcome, pos, *obstacles
    )
    steps = state.step_count + 1
    terminated = outcome != task.RUNNING
    truncated = (~terminated) & (steps >= c.max_steps)
    outcome = jnp.where(truncated, task.TIMEOUT, outcome).astype(jnp.int32)
    return outcome, p, r, milestones, steps, terminated, truncated


class CorridorEnv(gymnax_env.Environment):
    """The paper's corridor crossing as a gymnax 1.x environment. See the module docstring."""

    #: ``info["outcome"]`` codes by name (index = code; 0 while the episode runs).
    outcome_names = task.OUTCOME_NAMES
    #: The outcome rates a trainer logs per update (metric name -> outcome code).
    outcome_metrics = {
        "arrival_success_mean": task.SUCCESS,
        "collision_rate": task.COLLISION,
        "out_of_area_rate": task.OUT_OF_AREA,
        "timeout_rate": task.TIMEOUT,
    }

    def __init__(
        self, config: CorridorConfig | None = None, pool_size: int = 16384, pool_seed: int = 0
    ):
        if not isinstance(pool_size, int) or pool_size < 0:
            raise ValueError(f"pool_size must be a non-negative int, got {pool_size!r}")
        config = config if config is not None else CorridorConfig()
        if not isinstance(config, CorridorConfig):
            raise ValueError(f"config must be a CorridorConfig, got {type(config).__name__}")
        # The config as given, its noise knobs included (the world they name: knob_world);
        # the world runs the config without them.
        self._knob_config = config
        self.config = config.without_noise_knobs()
        self.pool_size = pool_size
        self.pool_seed = pool_seed
        self._default_params = None

    # ---- gymnax API ------------------------------------------------------------------
    @property
    def name(self) -> str:
        return "BlueROV2Corridor-v0"

    @property
    def num_actions(self) -> int:
        return self.config.num_actions

    def observation_size(self, params: EnvParams | None = None) -> int:
        return (params.config if params is not None else self.config).observation_size

    def action_space(self, params: EnvParams | None = None) -> spaces.Discrete:
        """``config.num_actions`` heading changes (``config.action_angles_rad``)."""
        return spaces.Discrete((params.config if params is not None else self.config).num_actions)

    def observation_space(self, params: EnvParams | None = None) -> spaces.Box:
        """``[d_goal / d_max, |heading error| / pi, grid cells, rays / ray_max]`` (then the
        path cues in [-1, 1], and the estimate's sigma, when the config observes them),
        float32. Everything else lies in [0, 1] except the goal distance, which is >= 0 and
        may exceed 1 far from the goal (it is not clipped)."""
        c = params.config if params is not None else self.config
        low = np.zeros(c.observation_size, np.float32)
        low[c.path_cue_slice] = -1.0  # the path cues (task.path_cues) lie in [-1, 1]
        high = np.ones(c.observation_size, np.float32)
        high[0] = np.inf
        return spaces.Box(jnp.asarray(low), jnp.asarray(high), (c.observation_size,), jnp.float32)

    @property
    def default_params(self) -> EnvParams:
        """Params with this env's config and a reset pool (built once, then cached)."""
        if self._default_params is None:
            params = self.world_params
            if self.pool_size > 0:
                key = jax.random.fold_in(jax.random.PRNGKey(self.pool_seed), POOL_STREAM)
                params = self.with_reset_pool(params, key, self.pool_size)
            self._default_params = params
        return self._default_params

    @property
    def noise_knobs(self) -> dict:
        """The config's noise knobs that are on (``CorridorConfig.noise_knobs``): this env
        runs them as disturbances (:func:`knob_world`)."""
        return self._knob_config.noise_knobs()

    @property
    def world_params(self) -> EnvParams:
        """Params of this env's world without a reset pool: the nominal world, or with noise
        knobs set the disturbed world they name (:func:`knob_world`)."""
        if not self.noise_knobs:
            return EnvParams(config=self.config)
        disturbance, estimator = knob_world(self._knob_config)
        return self._disturbed(EnvParams(config=self.config), disturbance, estimator, False)

    def with_reset_pool(self, params: EnvParams, key: chex.PRNGKey, size: int) -> EnvParams:
        """``params`` with a fresh pool of ``size`` layouts drawn from ``key`` (with their
        episodes' disturbances and first fixes when ``params.disturbance`` is set)."""
        layouts, obs, n_bad = _make_pool(
            key, size, params.config, params.disturbance, params.observe_truth, params.estimator
        )
        _raise_if_invalid(n_bad, size, params.config)
        return params.replace(reset_pool=ResetPool.from_layouts(layouts, obs))

    def with_disturbance(
        self,
        params: EnvParams | None = None,
        disturbance: D.DisturbanceParams | None = None,
        estimator: E.EstimatorParams | None = None,
        observe_truth: bool = False,
        pool_key: chex.PRNGKey | None = None,
    ) -> EnvParams:
        """``params`` (default: this env's) in a disturbed world, checked here.

        ``disturbance`` default: the params' own (an env built with noise knobs has them), else
        :func:`knob_world` of the config (the knobs as ranges: the same world, now with traced
        leaves), with that world's estimator unless ``estimator`` is given. Disturbances given
        with the knobs set are refused (they would count twice). ``config.n_obstacles`` (the
        pad) must hold the largest count. A reset pool, if ``params`` has one, is drawn again
        (from ``pool_key``, default this env's pool key) so its episodes carry the
        disturbances."""
        params = self.default_params if params is None else params
        c = params.config
        if disturbance is None:  # the params' own disturbances, or the config's knobs
            if params.disturbance is not None:
                disturbance, own_estimator = params.disturbance, params.estimator
            else:
                disturbance, own_estimator = knob_world(c)
            estimator = own_estimator if estimator is None else estimator
            c = c.without_noise_knobs()
        elif self.noise_knobs or c.noise_knobs():
            raise ValueError(
                f"CorridorConfig knobs {self.noise_knobs or c.noise_knobs()} are set and "
                "disturbances are given: the knobs would count twice; set them to 0 and put "
                "them in the DisturbanceParams (disturbance.from_config(config) translates them)"
            )
        out = self._disturbed(params.replace(config=c), disturbance, estimator, observe_truth)
        if params.reset_pool is not None:
            if pool_key is None:
                pool_key = jax.random.fold_in(jax.random.PRNGKey(self.pool_seed), POOL_STREAM)
            out = self.with_reset_pool(out, pool_key, params.reset_pool.size)
        return out

    @staticmethod
    def _disturbed(params: EnvParams, disturbance, estimator, observe_truth) -> EnvParams:
        """Checked params of the disturbed world (without a reset pool)."""
        c = params.config
        if not isinstance(disturbance, D.DisturbanceParams):
            raise ValueError(
                f"disturbance must be a DisturbanceParams, got {type(disturbance).__name__}"
            )
        D.validate(disturbance)
        k_max = int(np.max(np.asarray(disturbance.obstacle_count)[..., 1]))
        if k_max > c.n_obstacles:
            raise ValueError(
                f"disturbance.obstacle_count reaches {k_max} but CorridorConfig.n_obstacles "
                f"(the static pad) is {c.n_obstacles}: set n_obstacles >= {k_max}"
            )
        if estimator is not None and not isinstance(estimator, E.EstimatorParams):
            raise ValueError(
                f"estimator must be an EstimatorParams, got {type(estimator).__name__}"
            )
        return EnvParams(
            config=c,
            disturbance=D.DisturbanceParams(*(jnp.asarray(v) for v in disturbance)),
            estimator=None
            if estimator is None
            else E.EstimatorParams(*(jnp.asarray(v) for v in estimator)),
            observe_truth=bool(observe_truth),
        )

    def layouts(
        self, seed: int, num: int, params: EnvParams | None = None, start: int = 0
    ) -> Layout:
        """Layouts ``start .. start + num - 1`` of the seeded evaluation set ``seed`` (with
        their episodes' disturbances when ``params.disturbance`` is set: drawn from the layout
        key, so every method, and every condition of a sweep, reuses the same draws)."""
        params = params or self.world_params
        config = params.config
        layouts, n_bad = _make_layouts(
            int(seed), jnp.arange(start, start + num), config, params.disturbance
        )
        _raise_if_invalid(n_bad, num, config)
        return layouts

    def reset_to_layout(self, layout: Layout, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """Start an episode on a given layout (deterministic: a disturbed layout carries its
        first fix; the estimator starts from it)."""
        if (layout.disturbance is None) != (params.disturbance is None):
            raise ValueError(
                "the layout and the params disagree on disturbances: make the layouts with "
                "these params (env.layouts(seed, n, params))"
            )
        c = params.config
        if c.path_field_resolution_m > 0 and layout.field is None:  # a hand-made layout
            layout = layout.replace(
                field=task.path_field(c, layout.obstacles_ned, layout.obstacle_radii_m)
            )
        elif c.path_field_resolution_m <= 0 and layout.field is not None:
            layout = layout.replace(field=None)  # made for a config that observes it
        state = _initial_state(layout, c, params.estimator)
        state = _with_sensed(state, params, *_first_pose(state, params))
        obs = _observe_layout(
            layout, c, params.observe_truth, _pos_std(state, params.estimator, params.observe_truth)
        )
        return obs, state

    def reset(
        self, key: chex.PRNGKey, params: EnvParams | None = None
    ) -> tuple[jax.Array, EnvState]:
        """Start an episode on a freshly sampled layout."""
        return self.reset_env(key, self.default_params if params is None else params)

    def reset_env(self, key: chex.PRNGKey, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """gymnax's reset hook: a layout from :func:`sample_layout`."""
        k_layout = jax.random.split(key)[0]
        layout = sample_layout(k_layout, params.config, params.disturbance)
        state = _initial_state(layout, params.config, params.estimator)
        state = _with_sensed(state, params, *_first_pose(state, params))
        sigma = _pos_std(state, params.estimator, params.observe_truth)
        return _observe_layout(layout, params.config, params.observe_truth, sigma), state

    def is_truncated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """The step limit ``config.max_steps`` is reached."""
        return state.step_count >= params.config.max_steps

    def observe(self, state: EnvState, params: EnvParams, *_) -> jax.Array:
        """The noiseless observation of ``state``: ``(observation_size,)`` float32. (Not
        gymnax's ``observe(key, state, action, params)`` hook, which this class does not
        use: its ``step`` and ``reset`` are its own.)"""
        c = params.config
        pos, heading = controller_pose(state, params.observe_truth)
        return task.observe(
            c,
            pos,
            heading,
            state.obstacles_ned,
            state.obstacle_radii_m,
            field=field_source(state, params),
            pos_std_m=_pos_std(state, params.estimator, params.observe_truth),
            sonar_map=state.sonar_map,
        )

    def step_env(self, key, state: EnvState, action, params: EnvParams):
        """One decision without auto-reset (gymnax's hook). Returns ``obs, state, reward,
        terminated, info``; ``info["truncated"]`` says the step limit was reached (then
        ``info["outcome"]`` is ``TIMEOUT``), ``terminated`` never includes it."""
        self._check_action(action, params.config)
        u = D.uniforms(key, N_STEP_DRAWS) if params.disturbance is not None else None
        su = None
        if params.config.sonar is not None:
            k_sonar = jax.random.fold_in(key, 1)
            su = _sonar_uniforms(jax.random.bits(k_sonar, (2,), jnp.uint32), params.config)
        return self._transition(u, state, action, params, su)

    def _transition(self, u, state: EnvState, action, params: EnvParams, su=None):
        """One decision, the world's one step skeleton: move, judge, fix, estimate, observe.

        ``u``: the step's ``N_STEP_DRAWS`` uniforms in a disturbed world, None in the nominal
        one. Each stage chooses statically (``params.disturbance is None``): the nominal world
        draws nothing and compiles to the lean program (the vehicle moves as commanded, the
        estimate is the truth), the disturbed one runs the estimator's prediction with the
        commanded turn and step (from the estimated heading), the TRUE motion (execution
        error, speed mismatch, current), the fix of the true pose and its fusion, and builds
        the observation from the estimate (or from the truth, ``observe_truth``). The outcome
        and the reward are always judged on the true move. With a sonar, the decision's pings
        (``su``, their uniforms) leave the true poses along the move and update the map at
        the observed ones (:func:`jaxrov.sonar.sense`) before the observation reads it."""
        c = params.config
        if c.noise_knobs():
            raise ValueError(
                f"EnvParams.config sets the noise knobs {c.noise_knobs()}: the world takes "
                "them as disturbances; build the params with CorridorEnv(config).default_params "
                "or env.with_disturbance()"
            )
        disturbed = params.disturbance is not None  # static
        angles = jnp.asarray(c.action_angles_rad, jnp.float32)
        dtheta = angles[jnp.clip(action, 0, c.num_actions - 1)]
        # ---- move
        if disturbed:
            est_p = _filter(params.estimator)
            e = state.disturbance
            course = crab = None
            if c.course_keeping:  # the action turns the course; steer it against the drift
                course = grid.wrap_angle(state.course_rad + dtheta)
                target = task.keep_course(course, state.estimate.drift_ned_mps, c.speed_mps)
                crab = grid.wrap_angle(course - target)
                dtheta = grid.wrap_angle(target - state.estimate.heading_rad)
            commanded = c.step_length_m * grid.unit_vectors(state.estimate.heading_rad + dtheta)
            est = E.predict(state.estimate, commanded, c.decision_period_s, est_p, dtheta)
            pos, heading, current = D.drift_from_draws(
                u[D.N_FIX_DRAWS :],
                e,
                state.current_ned_mps,
                state.pos_ned,
                state.heading_rad,
                dtheta,
                c.step_length_m,
                c.decision_period_s,
            )
        else:
            pos, heading = task.move(c, state.pos_ned, state.heading_rad, dtheta)
            pos, heading = pos.astype(jnp.float32), heading.astype(jnp.float32)
        # ---- judge (the true move)
        outcome, p, r, milestones, steps, terminated, truncated = _judge(c, state, pos)
        # ---- fix and estimate
        if disturbed:
            # the fix is e.fix_latency_s old: of the pose that far back on this decision's
            # straight run; its time stamp tells the estimator so
            fix_pos, fix_h, valid, fix_state = D.fix_from_draws(
                u[: D.N_FIX_DRAWS], e, state.fix, pos, heading, state.pos_ned
            )
            est = E.update(
                est, fix_pos, fix_h, valid, est_p, e.fix_latency_s, commanded, c.decision_period_s
            )
            obs_pos, obs_h, pos_std, _ = E.estimate(est, est_p)
            body_h = obs_h  # the compass: the sonar's head turns with the hull
            extra = dict(current_ned_mps=current, fix=fix_state, estimate=est)
            if course is not None:
                obs_h = course
                extra.update(course_rad=course, crab_rad=crab)
            estimate_error = jnp.linalg.norm(est.pos_ned - pos)
        else:  # the estimate is the truth
            obs_pos, obs_h, pos_std, valid = pos, heading, jnp.float32(0.0), jnp.bool_(True)
            body_h = heading
            extra, estimate_error = {}, jnp.float32(0.0)
        new_state = state.replace(
            pos_ned=pos,
            heading_rad=heading,
            progress=p,
            milestones_done=milestones,
            step_count=steps,
            episode_return=state.episode_return + r,
            **extra,
        )
        # ---- observe (and remember what the grid saw, on the map-free track)
        obs_std = pos_std
        if params.observe_truth:
            (obs_pos, obs_h), obs_std = true_pose(new_state), jnp.float32(0.0)
            body_h = heading
        new_state = _with_sensed(new_state, params, obs_pos, obs_h)
        if c.sonar is not None:
            prev_obs = state.pos_ned
            if disturbed and not params.observe_truth:
                prev_obs = state.estimate.pos_ned
            sonar_map, _, _ = S.sense(
                c.sonar,
                _sonar_params(params),
                state.sonar_map,
                state.sonar_ping,
                (state.pos_ned, pos),
                heading,
                (prev_obs, obs_pos),
                body_h,
                state.obstacles_ned,
                state.obstacle_radii_m,
                su,
            )
            new_state = new_state.replace(
                sonar_map=sonar_map, sonar_ping=state.sonar_ping + c.sonar.pings
            )
        obs = task.observe(
            c,
            obs_pos,
            obs_h,
            state.obstacles_ned,
            state.obstacle_radii_m,
            field=field_source(new_state, params),
            pos_std_m=obs_std,
            sonar_map=new_state.sonar_map,
        )
        info = {
            "terminated": terminated,
            "truncated": truncated,
            "outcome": outcome,
            "episode_return": new_state.episode_return,
            "episode_length": steps,
            "progress": p,
            "estimate_error_m": estimate_error,
            "pos_std_m": pos_std,
            "fix_valid": valid,
        }
        return obs, new_state, r, terminated, info

    def step(self, key, state: EnvState, action, params: EnvParams | None = None):
        """One decision; a finished episode is replaced by a new one (from the pool when
        ``params.reset_pool`` is set, else by a full fresh reset as gymnax does).

        Returns gymnax 1.x's ``(obs, state, reward, terminated, truncated, info)``.
        ``info`` describes the transition just taken (``terminated``, ``truncated``,
        ``outcome``, ``episode_return``, ``episode_length``, ``progress``) and holds
        ``final_observation``, the observation of the state reached before the reset;
        the returned ``obs`` and ``state`` are those of the new episode where it ended.

        Random numbers: with a pool, ONE draw of raw bits per step (word 0 picks the pool
        entry; in a disturbed world words 1-2 seed the step's uniforms,
        :func:`jaxrov.disturbance.expand_words`, one threefry pair rather than one per
        word) and the reset is a gather that draws nothing. Threefry is a large share of a
        CPU step, so the nominal world splits no key at all."""
        params = self.default_params if params is None else params
        self._check_action(action, params.config)
        pool, disturbed = params.reset_pool, params.disturbance is not None
        has_sonar = params.config.sonar is not None
        u = su = None
        if pool is None:
            k_step, k_reset = jax.random.split(key) if disturbed or has_sonar else (key, key)
            if disturbed:
                u = D.uniforms(k_step, N_STEP_DRAWS)
            if has_sonar:
                su = _sonar_uniforms(
                    jax.random.bits(jax.random.fold_in(k_step, 1), (2,), jnp.uint32),
                    params.config,
                )
        elif disturbed or has_sonar:
            words = jax.random.bits(key, (5,) if has_sonar else (3,), jnp.uint32)
            if disturbed:
                u = D.uniforms_from_bits(D.expand_words(words[1:3], (N_STEP_DRAWS + 1) // 2))
            if has_sonar:
                su = _sonar_uniforms(words[3:5], params.config)
            pool_word = words[0]
        else:
            pool_word = jax.random.bits(key, (), jnp.uint32)
        obs_st, state_st, reward, terminated, info = self._transition(u, state, action, params, su)
        truncated = info["truncated"]
        done = terminated | truncated
        if pool is None:
            obs_re, state_re = self.reset_env(k_reset, params)
        else:
            idx = pool_word % jnp.uint32(pool.size)
            state_re, obs_re = _pool_episode(pool, idx, state_st, params.config, params.estimator)
            state_re = _with_sensed(state_re, params, *_first_pose(state_re, params))
        state = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), state_re, state_st)
        obs = jnp.where(done, obs_re, obs_st)
        return obs, state, reward, terminated, truncated, {**info, "final_observation": obs_st}

    @staticmethod
    def _check_action(action, config: CorridorConfig):
        if _is_tracer(action):
            return  # traced: out-of-range indices are clipped, as jnp indexing would
        a = np.asarray(action)
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"action must be an integer index, got dtype {a.dtype}")
        if np.any((a < 0) | (a >= config.num_actions)):
            raise ValueError(
                f"action {a.tolist()} out of range: expected 0..{config.num_actions - 1}"
            )


class ShieldedCorridorEnv(CorridorEnv):
    """:class:`CorridorEnv` that also offers ``action_mask(state, params)``: the safety
    shield's allowed actions (:func:`jaxrov.shield.action_mask`, never empty) from what the
    vehicle sees (:meth:`shield_view`). A trainer that finds the method masks its policy
    (``jaxrov.ppo``); the dynamics, observations and rewards are :class:`CorridorEnv`'s,
    unchanged (same draws from the same keys)."""

    def __init__(
        self,
        config: CorridorConfig | None = None,
        pool_size: int = 16384,
        pool_seed: int = 0,
        shield=None,
    ):
        from jaxrov import shield as shield_mod

        super().__init__(config, pool_size, pool_seed)
        self.shield = shield if shield is not None else shield_mod.ShieldConfig()
        if not isinstance(self.shield, shield_mod.ShieldConfig):
            raise ValueError(f"shield must be a ShieldConfig, got {type(self.shield).__name__}")

    # ---- what the shield plans from ---------------------------------------------------
    def shield_view(self, state: EnvState, params: EnvParams):
        """``(pos_ned (2,), heading_rad (), pos_std_m (), drift_ned_mps (2,) or None)``: the
        pose the method's observation is built from, its 1-sigma position uncertainty per
        axis, and the drift the shield's kinematics add to every step.

        * disturbed world (``params.disturbance``, noise knobs included): the state
          estimator's estimate (:func:`jaxrov.estimator.estimate`), its sigma and its drift
          estimate (what the vehicle's shield is given); the truth, sigma 0 and the true
          current, with ``observe_truth``;
        * nominal: the true pose, sigma 0 (the estimate is exact), calm water;
        * with course keeping the heading is the course (:func:`estimated_pose`) and the
          drift what the crab does not cancel: none from the estimate (the vehicle steers
          out the drift it estimates), the estimate's error with ``observe_truth``. The
          along-course share of the drift, a change in the speed made good, is not modelled.
        """
        from jaxrov import shield as shield_mod

        if params.disturbance is None:
            return state.pos_ned, state.heading_rad, jnp.float32(0.0), None
        keeping = state.course_rad is not None
        if params.observe_truth:
            drift = state.current_ned_mps
            if keeping:
                drift = drift - state.estimate.drift_ned_mps
            return *true_pose(state), jnp.float32(0.0), drift
        pos, heading, pos_std, _ = E.estimate(state.estimate, _filter(params.estimator))
        if keeping:
            return pos, state.course_rad, pos_std, None
        drift = shield_mod.drift_for(state.estimate.drift_ned_mps, jnp.sqrt(state.estimate.p_vv))
        return pos, heading, pos_std, drift

    def shield_margin(self, pos_std_m, margin_m=None):
        """The margin for a view's sigma: :func:`jaxrov.shield.margin_for`."""
        from jaxrov import shield as shield_mod

        return shield_mod.margin_for(self.shield, pos_std_m, margin_m=margin_m)

    def action_mask(self, state: EnvState, params: EnvParams) -> jax.Array:
        """``(A,)`` bool: the actions the shield allows from :meth:`shield_view`, with the
        margin grown by the view's uncertainty, on the obstacles the vehicle knows
        (:func:`known_obstacles`: the map, what the grid has sensed, or the sonar's map)."""
        from jaxrov import shield as shield_mod

        pos, heading, pos_std, drift = self.shield_view(state, params)
        obstacles, radii = known_obstacles(state, params.config)
        allowed, _ = shield_mod.action_mask(
            params.config,
            self.shield,
            pos,
            heading,
            obstacles,
            radii,
            self.shield_margin(pos_std),
            drift,
        )
        return allowed


def _layouts_from_keys(keys, config: CorridorConfig, disturbance=None) -> Layout:
    return jax.vmap(lambda k: sample_layout(k, config, disturbance))(keys)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _make_layouts(seed: int, indices, config: CorridorConfig, disturbance=None):
    keys = jax.vmap(lambda i: layout_key(seed, i))(indices)
    layouts = _layouts_from_keys(keys, config, disturbance)
    return layouts, _count_invalid(layouts, config)


def _count_invalid(layouts: Layout, config: CorridorConfig) -> jax.Array:
    return jnp.sum(~jax.vmap(lambda lay: layout_is_valid(lay, config))(layouts))


@functools.partial(jax.jit, static_argnums=(1, 2, 4))
def _make_pool(
    key, size: int, config: CorridorConfig, disturbance=None, observe_truth=False, estimator=None
):
    layouts = _layouts_from_keys(jax.random.split(key, size), config, disturbance)

    def first_obs(lay):
        sigma = _pos_std(_initial_state(lay, config, estimator), estimator, observe_truth)
        return _observe_layout(lay, config, observe_truth, sigma)

    obs = jax.vmap(first_obs)(layouts)
    return layouts, obs, _count_invalid(layouts, config)


def make(config: CorridorConfig | None = None, **overrides: Any) -> tuple[CorridorEnv, EnvParams]:
    """``make(n_obstacles=15)`` -> ``(env, params)``; keyword overrides go to
    :class:`CorridorConfig` (unknown names are a ``ValueError``)."""
    base = config or CorridorConfig()
    fields = {f.name for f in dataclasses.fields(CorridorConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown CorridorConfig field(s) {unknown}; known: {sorted(fields)}")
    env = CorridorEnv(dataclasses.replace(base, **overrides))
    return env, env.default_params
