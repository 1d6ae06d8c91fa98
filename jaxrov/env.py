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
with ``gymnax.make`` (see :mod:`jaxrov._registration`).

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

from jaxrov import grid, task
from jaxrov.task import CorridorConfig

# Key streams: layouts for the reset pool and for evaluation never share keys.
POOL_STREAM = 0
EVAL_STREAM = 1


@struct.dataclass
class Layout:
    """One episode's world. Batched layouts carry a leading axis on every field.

    start_pos_ned: (2,) float32, NED metres. start_heading_rad: () float32.
    obstacles_ned: (N, 2) float32 centres, NED metres. obstacle_radii_m: (N,) float32
    (true radii; the safety radius is added by the rules). current_ned_mps: (2,) float32
    drift current (zero unless ``current_max_mps`` > 0).
    """

    start_pos_ned: chex.Array
    start_heading_rad: chex.Array
    obstacles_ned: chex.Array
    obstacle_radii_m: chex.Array
    current_ned_mps: chex.Array


@struct.dataclass
class ResetPool:
    """Pre-sampled layouts ``(P, ...)`` and their initial observations ``(P, D)``."""

    layouts: Layout
    obs: chex.Array


@struct.dataclass
class EnvState:
    """Traced state of one episode (batched by ``vmap``).

    pos_ned: (2,) NED metres; heading_rad: () from north, clockwise; obstacles_ned (N, 2);
    obstacle_radii_m (N,); current_ned_mps (2,); progress: () in [0, 1];
    milestones_done: (M,) bool; step_count: () int32; episode_return: () float32.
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


@struct.dataclass
class EnvParams:
    """Static configuration plus the (traced) auto-reset pool."""

    config: CorridorConfig = struct.field(pytree_node=False, default_factory=CorridorConfig)
    reset_pool: ResetPool | None = None

    @property
    def max_steps_in_episode(self) -> int:
        """gymnax's name for the step limit (``config.max_steps``)."""
        return self.config.max_steps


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
    d = jnp.linalg.norm(c[:, None] - c[None], axis=-1)
    apart = (d > r[:, None] + r[None]) | jnp.eye(config.n_obstacles, dtype=bool)
    zones = _clear_of_start_and_gate(c, r, layout.start_pos_ned, config)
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


def sample_layout(key: chex.PRNGKey, config: CorridorConfig) -> Layout:
    """Sample one layout: a start on the entry side facing the goal, and ``n_obstacles``
    non-overlapping circles inside the workspace that keep the start and the gate clear.

    Obstacles are placed one at a time (a ``lax.scan``); each takes the first of
    ``candidates_per_obstacle`` candidates that satisfies every constraint. If none does
    (vanishingly rare at densities the config accepts), the last candidate is used anyway,
    so the shapes stay static; :meth:`CorridorEnv.layouts` and the reset pool check every
    layout with :func:`layout_is_valid` and raise a ``ValueError`` rather than hand out a
    broken one.
    """
    n, m = config.n_obstacles, config.candidates_per_obstacle
    k_start, k_obs, k_cur, k_cur_dir = jax.random.split(key, 4)
    start = config.start_point(jax.random.uniform(k_start, ()))
    to_goal = jnp.asarray(config.goal) - start
    heading = jnp.arctan2(to_goal[1], to_goal[0])
    lo, hi = config.obstacle_radius_range_m

    def place(carry, k):
        centres, radii, i = carry
        k_c, k_r = jax.random.split(k)
        cand = _sample_in_quad(k_c, config.workspace, (m,))  # (m, 2)
        rad = jax.random.uniform(k_r, (m,), minval=lo, maxval=hi)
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
    speed = config.current_max_mps * jax.random.uniform(k_cur, ())
    cur_dir = jax.random.uniform(k_cur_dir, (), minval=-jnp.pi, maxval=jnp.pi)
    current = speed * grid.unit_vectors(cur_dir)
    return Layout(
        start.astype(jnp.float32),
        heading.astype(jnp.float32),
        centres,
        radii,
        current.astype(jnp.float32),
    )


def _initial_state(layout: Layout, config: CorridorConfig) -> EnvState:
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
    )


def _observe_layout(layout: Layout, config: CorridorConfig) -> jax.Array:
    return task.observe(
        config,
        layout.start_pos_ned,
        layout.start_heading_rad,
        layout.obstacles_ned,
        layout.obstacle_radii_m,
    )


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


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
        self.config = config if config is not None else CorridorConfig()
        if not isinstance(self.config, CorridorConfig):
            raise ValueError(f"config must be a CorridorConfig, got {type(self.config).__name__}")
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
        """``[d_goal / d_max, |heading error| / pi, grid cells, rays / ray_max]``, float32.
        Everything lies in [0, 1] except the goal distance, which is >= 0 and may exceed 1
        far from the goal (it is not clipped)."""
        c = params.config if params is not None else self.config
        high = np.ones(c.observation_size, np.float32)
        high[0] = np.inf
        return spaces.Box(0.0, jnp.asarray(high), (c.observation_size,), jnp.float32)

    @property
    def default_params(self) -> EnvParams:
        """Params with this env's config and a reset pool (built once, then cached)."""
        if self._default_params is None:
            params = EnvParams(config=self.config)
            if self.pool_size > 0:
                key = jax.random.fold_in(jax.random.PRNGKey(self.pool_seed), POOL_STREAM)
                params = self.with_reset_pool(params, key, self.pool_size)
            self._default_params = params
        return self._default_params

    def with_reset_pool(self, params: EnvParams, key: chex.PRNGKey, size: int) -> EnvParams:
        """``params`` with a fresh pool of ``size`` layouts drawn from ``key``."""
        layouts, obs, n_bad = _make_pool(key, size, params.config)
        _raise_if_invalid(n_bad, size, params.config)
        return params.replace(reset_pool=ResetPool(layouts=layouts, obs=obs))

    def layouts(
        self, seed: int, num: int, params: EnvParams | None = None, start: int = 0
    ) -> Layout:
        """Layouts ``start .. start + num - 1`` of the seeded evaluation set ``seed``."""
        config = (params or EnvParams(config=self.config)).config
        layouts, n_bad = _make_layouts(int(seed), jnp.arange(start, start + num), config)
        _raise_if_invalid(n_bad, num, config)
        return layouts

    def reset_to_layout(self, layout: Layout, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """Start an episode on a given layout (deterministic; no observation noise)."""
        state = _initial_state(layout, params.config)
        return _observe_layout(layout, params.config), state

    def reset(
        self, key: chex.PRNGKey, params: EnvParams | None = None
    ) -> tuple[jax.Array, EnvState]:
        """Start an episode on a freshly sampled layout."""
        return self.reset_env(key, self.default_params if params is None else params)

    def reset_env(self, key: chex.PRNGKey, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """gymnax's reset hook: a layout from :func:`sample_layout`."""
        k_layout, k_noise = jax.random.split(key)
        layout = sample_layout(k_layout, params.config)
        state = _initial_state(layout, params.config)
        return self._noisy_observe(k_noise, state, params.config), state

    def is_truncated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """The step limit ``config.max_steps`` is reached."""
        return state.step_count >= params.config.max_steps

    def observe(self, state: EnvState, params: EnvParams, *_) -> jax.Array:
        """The noiseless observation of ``state``: ``(observation_size,)`` float32. (Not
        gymnax's ``observe(key, state, action, params)`` hook, which this class does not
        use: its ``step`` and ``reset`` are its own.)"""
        c = params.config
        return task.observe(
            c, state.pos_ned, state.heading_rad, state.obstacles_ned, state.obstacle_radii_m
        )

    def _noisy_observe(self, key, state: EnvState, config: CorridorConfig) -> jax.Array:
        pos = state.pos_ned
        if config.position_noise_std_m > 0.0:  # static: noise off compiles it out
            pos = pos + config.position_noise_std_m * jax.random.normal(key, (2,))
        return task.observe(
            config, pos, state.heading_rad, state.obstacles_ned, state.obstacle_radii_m
        )

    def step_env(self, key, state: EnvState, action, params: EnvParams):
        """One decision without auto-reset (gymnax's hook). Returns ``obs, state, reward,
        terminated, info``; ``info["truncated"]`` says the step limit was reached (then
        ``info["outcome"]`` is ``TIMEOUT``), ``terminated`` never includes it."""
        c = params.config
        self._check_action(action, c)
        # Keys are split only for the noise that is switched on (static): threefry is a
        # noticeable share of a step on CPU.
        k_head, k_obs = (
            jax.random.split(key)
            if c.heading_noise_std_rad > 0.0 and c.position_noise_std_m > 0.0
            else (key, key)
        )
        angles = jnp.asarray(c.action_angles_rad, jnp.float32)
        dtheta = angles[jnp.clip(action, 0, c.num_actions - 1)]
        noise = (
            c.heading_noise_std_rad * jax.random.normal(k_head, ())
            if c.heading_noise_std_rad > 0.0
            else None
        )
        current = state.current_ned_mps if c.current_max_mps > 0.0 else None
        pos, heading = task.move(c, state.pos_ned, state.heading_rad, dtheta, current, noise)
        outcome = task.classify(c, state.pos_ned, pos, state.obstacles_ned, state.obstacle_radii_m)
        p = task.progress(c, pos).astype(jnp.float32)
        r, milestones = task.reward(c, state.progress, p, state.milestones_done, outcome)
        steps = state.step_count + 1
        terminated = outcome != task.RUNNING
        truncated = (~terminated) & (steps >= c.max_steps)
        outcome = jnp.where(truncated, task.TIMEOUT, outcome).astype(jnp.int32)
        new_state = state.replace(
            pos_ned=pos.astype(jnp.float32),
            heading_rad=heading.astype(jnp.float32),
            progress=p,
            milestones_done=milestones,
            step_count=steps,
            episode_return=state.episode_return + r,
        )
        obs = self._noisy_observe(k_obs, new_state, c)
        info = {
            "terminated": terminated,
            "truncated": truncated,
            "outcome": outcome,
            "episode_return": new_state.episode_return,
            "episode_length": steps,
            "progress": p,
        }
        return obs, new_state, r, terminated, info

    def step(self, key, state: EnvState, action, params: EnvParams | None = None):
        """One decision; a finished episode is replaced by a new one (from the pool when
        ``params.reset_pool`` is set, else by a full fresh reset as gymnax does).

        Returns gymnax 1.x's ``(obs, state, reward, terminated, truncated, info)``.
        ``info`` describes the transition just taken (``terminated``, ``truncated``,
        ``outcome``, ``episode_return``, ``episode_length``, ``progress``) and holds
        ``final_observation``, the observation of the state reached before the reset;
        the returned ``obs`` and ``state`` are those of the new episode where it ended."""
        params = self.default_params if params is None else params
        c = params.config
        noisy = c.position_noise_std_m > 0.0 or c.heading_noise_std_rad > 0.0  # static
        # Without noise the step draws no random numbers, so the key goes to the reset draw
        # alone: threefry is a large share of a CPU step (one split saved per env-step).
        k_step, k_reset = jax.random.split(key) if noisy else (key, key)
        obs_st, state_st, reward, terminated, info = self.step_env(k_step, state, action, params)
        truncated = info["truncated"]
        done = terminated | truncated
        if params.reset_pool is not None:
            pool = params.reset_pool
            k_idx, k_noise = (
                jax.random.split(k_reset) if c.position_noise_std_m > 0.0 else (k_reset, k_reset)
            )
            # One draw of raw bits (randint draws twice to remove a modulo bias that is at
            # most pool_size / 2**32 here, and none for a power-of-two pool).
            idx = jax.random.bits(k_idx, (), jnp.uint32) % jnp.uint32(pool.obs.shape[0])
            layout = jax.tree_util.tree_map(lambda x: x[idx], pool.layouts)
            state_re = _initial_state(layout, c)
            obs_re = (
                self._noisy_observe(k_noise, state_re, c)
                if c.position_noise_std_m > 0.0
                else pool.obs[idx]
            )
        else:
            obs_re, state_re = self.reset_env(k_reset, params)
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
    shield's allowed actions (:func:`jaxrov.shield.action_mask`, never empty) from the
    true state. A trainer that finds the method masks its policy (``jaxrov.ppo``); the
    dynamics, observations and rewards are :class:`CorridorEnv`'s, unchanged."""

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

    def action_mask(self, state: EnvState, params: EnvParams) -> jax.Array:
        """``(A,)`` bool: the actions the shield allows from ``state``."""
        from jaxrov import shield as shield_mod

        allowed, _ = shield_mod.action_mask(
            params.config,
            self.shield,
            state.pos_ned,
            state.heading_rad,
            state.obstacles_ned,
            state.obstacle_radii_m,
        )
        return allowed


def _layouts_from_keys(keys, config: CorridorConfig) -> Layout:
    return jax.vmap(lambda k: sample_layout(k, config))(keys)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _make_layouts(seed: int, indices, config: CorridorConfig):
    keys = jax.vmap(lambda i: layout_key(seed, i))(indices)
    layouts = _layouts_from_keys(keys, config)
    return layouts, _count_invalid(layouts, config)


def _count_invalid(layouts: Layout, config: CorridorConfig) -> jax.Array:
    return jnp.sum(~jax.vmap(lambda lay: layout_is_valid(lay, config))(layouts))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _make_pool(key, size: int, config: CorridorConfig):
    layouts = _layouts_from_keys(jax.random.split(key, size), config)
    obs = jax.vmap(lambda lay: _observe_layout(lay, config))(layouts)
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
