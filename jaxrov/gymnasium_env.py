"""The corridor task for Gymnasium (and so Stable-Baselines3, RLlib, CleanRL ...).

Two environments, same rules (:mod:`jaxrov.task`):

* :class:`CorridorGymEnv`, a ``gymnasium.Env`` on the NumPy simulator
  (:class:`jaxrov.numpy_env.NumpyCorridorEnv`): one vehicle, no JAX imported;
* :class:`CorridorVectorEnv`, a ``gymnasium.vector.VectorEnv`` whose ``num_envs``
  vehicles are stepped by the JAX environment (:class:`jaxrov.env.CorridorEnv`) under one
  jitted ``vmap``: what to hand a vectorised trainer that wants throughput.

Registered ids (``import jaxrov`` registers them with Gymnasium once Gymnasium is imported,
without importing this module)::

    import gymnasium as gym
    import jaxrov  # registers the ids below (or: gym.make("jaxrov:jaxrov/Corridor-v0"))

    env = gym.make("jaxrov/Corridor-v0", render_mode="rgb_array")   # 10 obstacles
    gym.make("jaxrov/Corridor-20-v0")                               # 5, 15, 20 obstacles too
    gym.make("jaxrov/Corridor-v0", n_obstacles=12, max_steps=150)    # any CorridorConfig field
    venv = gym.make_vec("jaxrov/Corridor-v0", num_envs=1024)        # the JAX-backed VectorEnv

Gymnasium 1.x has no plugin entry points any more (``load_plugin_envs`` and the
``gymnasium.envs`` entry-point group went with 1.0), so an id needs an import first:
``import jaxrov``, or the ``"module:id"`` form ``gym.make("jaxrov:jaxrov/Corridor-v0")``,
which Gymnasium resolves by importing the module itself.

Spaces: ``Discrete(num_actions)`` (7: the paper's heading changes, ``a_3`` holds the
heading) and ``Box(observation_size,)`` float32 (84) in the observation's real bounds:
every entry in ``[0, 1]`` except the goal distance ``d_goal / d_max``, which can exceed 1
by one step outside the workspace (the last observation of an episode that left it), so
its upper bound is ``(d_max + step + drift) / d_max`` (``inf`` with position noise).

Episodes: success, collision and leaving the area *terminate*; the step limit
(``config.max_steps``) *truncates*. ``info`` carries ``outcome`` (a :mod:`jaxrov.task`
code), ``outcome_name``, ``progress``, ``episode_return`` and ``episode_length``.

Identical layouts on demand: ``reset(options={"layout_seed": s, "layout_index": i})``
starts on layout ``i`` of the NumPy seeded set ``s`` (:func:`jaxrov.numpy_env.seeded_layout`:
the same layout on every machine and every call); ``reset(options={"layout": layout})``
starts on any given layout, for instance one of the JAX evaluation set
(``jaxrov.env.CorridorEnv().layouts(seed, n)``, element ``i``), so a Gymnasium agent can
face exactly the layouts jaxrov's evaluation uses. ``reset(seed=...)`` seeds the layout
sampler and the noise (Gymnasium's ``np_random``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - depends on the install
    raise ImportError(
        f"jaxrov.gymnasium_env needs Gymnasium ({exc}); install it with "
        "`pip install 'jaxrov[gym]'` (or `pip install gymnasium`)"
    ) from None

from jaxrov import registration, task
from jaxrov.numpy_env import NumpyCorridorEnv, seeded_layout
from jaxrov.task import CorridorConfig

#: Obstacle counts of the registered density variants ``jaxrov/Corridor-<n>-v0``.
DENSITY_VARIANTS = (5, 15, 20)
ENV_ID = "jaxrov/Corridor-v0"

_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(CorridorConfig))
_OPTION_KEYS = ("layout", "layout_seed", "layout_index")


def make_config(config: CorridorConfig | None = None, **overrides: Any) -> CorridorConfig:
    """``config`` (default: the paper's) with ``overrides`` of its fields, validated."""
    base = CorridorConfig() if config is None else config
    if not isinstance(base, CorridorConfig):
        raise ValueError(f"config must be a CorridorConfig, got {type(base).__name__}")
    unknown = sorted(set(overrides) - set(_CONFIG_FIELDS))
    if unknown:
        raise ValueError(
            f"unknown CorridorConfig field(s) {unknown}; the fields are {list(_CONFIG_FIELDS)}"
        )
    return dataclasses.replace(base, **overrides) if overrides else base


def observation_bounds(config: CorridorConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 ``(observation_size,)``: the range every observation of
    ``config`` lies in (see the module docstring)."""
    low = np.zeros(config.observation_size, np.float32)
    high = np.ones(config.observation_size, np.float32)
    low[config.path_cue_slice] = -1.0  # the path cues (task.path_cues) lie in [-1, 1]
    if config.position_noise_std_m > 0.0:
        high[0] = np.inf  # Gaussian position noise is unbounded
    else:
        # The goal lies on the boundary; a step starts inside the workspace and moves at
        # most one step length plus one period of drift.
        reach = (
            config.d_max
            + config.step_length_m
            + config.decision_period_s * (config.current_max_mps)
        )
        high[0] = np.nextafter(np.float32(reach / config.d_max), np.float32(np.inf))
    return low, high


class CorridorGymEnv(gymnasium.Env):
    """The corridor crossing for one vehicle as a ``gymnasium.Env`` (NumPy, no JAX).

    Args:
      config: a :class:`CorridorConfig` (default: the paper's world).
      render_mode: ``None`` or ``"rgb_array"`` (the layout, the path so far and the
        vehicle, drawn by :mod:`jaxrov.render` with matplotlib).
      **overrides: CorridorConfig fields to change, e.g. ``n_obstacles=15``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self, config: CorridorConfig | None = None, render_mode: str | None = None, **overrides
    ):
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported; use None or 'rgb_array'"
            )
        self.config = make_config(config, **overrides)
        self.render_mode = render_mode
        self.sim = NumpyCorridorEnv(self.config, seed=0)
        self.action_space = spaces.Discrete(self.config.num_actions)
        low, high = observation_bounds(self.config)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._path: list[np.ndarray] = []
        self._outcome = task.RUNNING
        self._figure = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.sim.rng = self.np_random  # seeded by Gymnasium: layouts and noise
        layout = self._layout_from_options(options)
        obs = self.sim.reset(layout=layout)
        self._path = [self.sim.pos_ned.copy()]
        self._outcome = task.RUNNING
        return obs, {"progress": float(self.sim.progress), "outcome": task.RUNNING}

    def _layout_from_options(self, options):
        if options is None:
            return None
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict, got {type(options).__name__}")
        unknown = sorted(set(options) - set(_OPTION_KEYS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; expected some of {_OPTION_KEYS}")
        if "layout" in options:
            if "layout_seed" in options or "layout_index" in options:
                raise ValueError("give either options['layout'] or layout_seed/layout_index")
            return options["layout"]
        if "layout_seed" in options or "layout_index" in options:
            seed, index = options.get("layout_seed", 0), options.get("layout_index", 0)
            for name, v in (("layout_seed", seed), ("layout_index", index)):
                if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                    raise ValueError(f"options[{name!r}] must be an int >= 0, got {v!r}")
            return seeded_layout(self.config, int(seed), int(index))
        return None

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(
                f"action {action!r} is not in the action space {self.action_space} "
                f"(an integer 0..{self.config.num_actions - 1})"
            )
        obs, reward, terminated, truncated, info = self.sim.step(int(action))
        self._path.append(self.sim.pos_ned.copy())
        self._outcome = info["outcome"]
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; make the env with render_mode='rgb_array'"
            )
            return None
        if self.sim.pos_ned is None:
            raise RuntimeError("call reset() before render()")
        # A bare Agg figure: no pyplot, no GUI backend, no global figure registry.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        from jaxrov import render

        if self._figure is None:
            self._figure = Figure(figsize=(4.8, 4.8), dpi=80)
            FigureCanvasAgg(self._figure)
        fig = self._figure
        fig.clear()
        ax = fig.add_subplot()
        outcome = {} if self._outcome == task.RUNNING else {"vehicle": self._outcome}
        render.plot_trajectories(
            self.config,
            self.sim.layout,
            {"vehicle": np.asarray(self._path)},
            ax=ax,
            outcomes=outcome,
            legend=None,
            title=f"step {self.sim.step_count}, return {self.sim.episode_return:+.2f}",
        )
        render.heading_arrow(ax, self.sim.pos_ned, float(self.sim.heading_rad), "ned")
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self):
        self._figure = None
        super().close()


class CorridorVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` corridor vehicles stepped together by the JAX environment.

    One jitted ``vmap`` of :meth:`jaxrov.env.CorridorEnv.step` per :meth:`step`, on
    whatever JAX device is the default; observations, rewards and flags come back as
    NumPy arrays. Finished episodes are replaced from the JAX env's pre-sampled reset pool.

    Autoreset: ``metadata["autoreset_mode"]`` is ``AutoresetMode.SAME_STEP``: in the step
    where an episode ends the returned observation is already the first one of the next
    episode (reward, ``terminated`` and ``truncated`` are those of the step just taken),
    and the observation actually reached is in ``info["final_obs"]`` (rows where
    ``info["_final_obs"]``), with that episode's ``outcome``, ``episode_return`` and
    ``episode_length`` in ``info["final_info"]`` (rows where ``info["_final_info"]``):
    Gymnasium's same-step convention, which is what the JAX env does natively. Bootstrap a
    truncated episode from ``final_obs``, not from the returned observation.

    ``reset(seed=s)`` draws fresh layouts from ``s``; ``reset(options={"layout_seed": s})``
    starts vehicle ``k`` on layout ``k`` of the JAX evaluation set ``s``
    (:meth:`jaxrov.env.CorridorEnv.layouts`), the layouts ``jaxrov.eval`` uses. Needs JAX
    (``pip install 'jaxrov[train]'``); for a NumPy-only batch use
    ``gymnasium.make_vec(..., vectorization_mode="sync")``.
    """

    metadata = {
        "render_modes": [],
        "autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        config: CorridorConfig | None = None,
        pool_size: int = 16384,
        seed: int = 0,
        render_mode: str | None = None,
        **overrides,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError("the JAX-backed vector env does not render; use CorridorGymEnv")
        try:
            import jax
            import jax.numpy as jnp
        except ImportError as exc:
            raise ImportError(
                f"CorridorVectorEnv runs the JAX environment and needs JAX ({exc}); install "
                "`pip install 'jaxrov[train]'`, or vectorise the NumPy env with "
                "gymnasium.make_vec(..., vectorization_mode='sync')"
            ) from None
        from jaxrov.env import CorridorEnv

        self._jax, self._jnp = jax, jnp
        self.config = make_config(config, **overrides)
        self.num_envs = num_envs
        self.render_mode = None
        self.jax_env = CorridorEnv(self.config, pool_size=pool_size, pool_seed=seed)
        self.params = self.jax_env.default_params
        low, high = observation_bounds(self.config)
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        self.single_action_space = spaces.Discrete(self.config.num_actions)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        env, params = self.jax_env, self.params

        def _reset(key):
            return jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)

        def _reset_to(layouts):
            return jax.vmap(env.reset_to_layout, in_axes=(0, None))(layouts, params)

        def _step(key, state, action):
            key, sub = jax.random.split(key)
            out = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(sub, num_envs), state, action, params
            )
            if len(out) == 6:  # gymnax 1.x: obs, state, reward, terminated, truncated, info
                obs, state, reward, terminated, truncated, info = out
                final_obs = info["final_observation"]
            else:  # the 5-tuple API of jaxrov <= 0.1 (done, info["final_obs"])
                obs, state, reward, _, info = out
                terminated, truncated = info["terminated"], info["truncated"]
                final_obs = info["final_obs"]
            extra = {k: info[k] for k in ("outcome", "episode_return", "episode_length")}
            return key, state, obs, reward, terminated, truncated, final_obs, extra

        self._reset_fn = jax.jit(_reset)
        self._reset_to_fn = jax.jit(_reset_to)
        self._step_fn = jax.jit(_step)
        self._key = jax.random.PRNGKey(seed)
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        jax = self._jax
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
                raise ValueError(f"seed must be an int (one seed for the batch), got {seed!r}")
            self._key = jax.random.PRNGKey(int(seed))
        options = {} if options is None else dict(options)
        unknown = sorted(set(options) - {"layout_seed"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; expected 'layout_seed'")
        if "layout_seed" in options:
            layouts = self.jax_env.layouts(int(options["layout_seed"]), self.num_envs, self.params)
            obs, self._state = self._reset_to_fn(layouts)
        else:
            self._key, sub = jax.random.split(self._key)
            obs, self._state = self._reset_fn(sub)
        return np.asarray(obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(
                f"actions must be {self.num_envs} integers (shape ({self.num_envs},)), got "
                f"shape {a.shape} dtype {a.dtype}"
            )
        if np.any((a < 0) | (a >= self.config.num_actions)):
            raise ValueError(f"actions must lie in 0..{self.config.num_actions - 1}, got {a}")
        out = self._step_fn(self._key, self._state, self._jnp.asarray(a, self._jnp.int32))
        self._key, self._state, obs, reward, terminated, truncated, final_obs, extra = out
        terminated = np.asarray(terminated)
        truncated = np.asarray(truncated)
        done = terminated | truncated
        extra = {k: np.asarray(v) for k, v in extra.items()}
        info: dict[str, Any] = {
            "outcome": extra["outcome"],
            "_outcome": np.ones(self.num_envs, bool),
        }
        if done.any():
            info["final_obs"] = np.asarray(final_obs)
            info["_final_obs"] = done
            info["final_info"] = {**extra, **{"_" + k: done for k in extra}}
            info["_final_info"] = done
        return np.asarray(obs), np.asarray(reward), terminated, truncated, info


def register_envs() -> None:
    """Register ``jaxrov/Corridor-v0`` and the density variants with Gymnasium
    (idempotent; :func:`jaxrov.registration.register_gymnasium`). The single env is
    :class:`CorridorGymEnv`, the vector entry point :class:`CorridorVectorEnv`."""
    registration.register_gymnasium()


register_envs()
