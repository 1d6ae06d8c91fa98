"""A plain single-environment NumPy simulator of the corridor task (Gymnasium-style).

This is what a conventional Python implementation of the paper's environment looks like:
one vehicle, one layout, one ``step`` call per decision. It exists for three reasons:

* it is the baseline that ``benchmarks/env_throughput.py`` compares the batched JAX
  environment against;
* it is the shadow simulation of the deployment loop, which runs on the vehicle's
  companion computer and must not import JAX (this module never does; a test checks it);
* it is an independent driver of the shared rules, so NumPy/JAX parity of whole
  trajectories is testable (``tests/test_env.py``).

It never re-implements the rules: observation, kinematics, outcome and reward are the
functions of :mod:`jaxrov.task`, called on NumPy ``float32`` arrays (the dtype the JAX env
uses, so the two agree to float rounding). Only the layout sampler is its own: a NumPy
rejection sampler that enforces the same constraints as :func:`jaxrov.env.sample_layout`
(start on the entry side facing the goal; non-overlapping circles with centres inside the
workspace, clear of the start zone and of the gate), though it draws different random
numbers, so seeded layouts differ from the JAX env's. To face the JAX env's layouts, pass
one to :meth:`NumpyCorridorEnv.reset`.

Usage::

    env = NumpyCorridorEnv(CorridorConfig(), seed=0)
    obs = env.reset()                       # or env.reset(layout=...)
    obs, reward, terminated, truncated, info = env.step(3)
    info["outcome"]                          # jaxrov.task outcome code
"""

from __future__ import annotations

from typing import Any

import numpy as np

from jaxrov import grid, sonar, task
from jaxrov.task import CorridorConfig

_LAYOUT_FIELDS = (
    "start_pos_ned",
    "start_heading_rad",
    "obstacles_ned",
    "obstacle_radii_m",
    "current_ned_mps",
)


def _sample_in_quad(rng: np.random.Generator, quad: np.ndarray, n: int) -> np.ndarray:
    """``n`` points ``(n, 2)`` uniform in a convex quadrilateral (:func:`grid.quad_point`)."""
    w = rng.uniform(size=n)
    u, v = rng.uniform(size=n), rng.uniform(size=n)
    return grid.quad_point(quad, w, u, v)


def sample_layout(
    rng: np.random.Generator,
    config: CorridorConfig,
    max_tries_per_obstacle: int = 1000,
    max_restarts: int = 100,
) -> dict:
    """Sample one layout with NumPy: the constraints of :func:`jaxrov.env.sample_layout`.

    The start is uniform on the central ``start_lateral_fraction`` of the entry side,
    ``start_offset_m`` inside it, heading straight at the goal. Obstacles are placed one at
    a time by rejection: a candidate (centre uniform in the workspace, radius uniform in
    ``obstacle_radius_range_m``) is kept when it is farther than ``r + safety_radius_m +
    start_clearance_m`` from the start, ``r + safety_radius_m + gate_clearance_m`` from the
    gate segment, and ``r_i + r`` from every obstacle already placed. If an obstacle cannot
    be placed in ``max_tries_per_obstacle`` candidates the layout starts over; after
    ``max_restarts`` a ``RuntimeError`` says the clutter is too dense.

    Returns a dict with the :class:`jaxrov.env.Layout` fields as NumPy ``float32`` arrays.
    """
    n = config.n_obstacles
    lo, hi = config.obstacle_radius_range_m
    r_safe = config.safety_radius_m
    gate = config.gate.astype(np.float64)
    start = np.asarray(config.start_point(np.float32(rng.uniform())), dtype=np.float32)
    to_goal = config.goal - start
    heading = np.float32(np.arctan2(to_goal[1], to_goal[0]))
    chunk = 8
    for _ in range(max_restarts):
        centres = np.zeros((n, 2), np.float64)
        radii = np.zeros((n,), np.float64)
        placed = 0
        tries = 0
        while placed < n and tries < max_tries_per_obstacle:
            # Candidates in small vectorised chunks: most obstacles fit at the first try.
            cand = _sample_in_quad(rng, config.workspace, chunk)
            rad = rng.uniform(lo, hi, size=chunk)
            tries += chunk
            ok = np.linalg.norm(cand - start, axis=-1) > rad + r_safe + config.start_clearance_m
            ok &= grid.point_segment_distance(cand, gate) > rad + r_safe + config.gate_clearance_m
            if placed:
                d = np.linalg.norm(cand[:, None] - centres[None, :placed], axis=-1)
                ok &= np.all(d > rad[:, None] + radii[None, :placed], axis=-1)
            if ok.any():
                j = int(np.argmax(ok))
                centres[placed], radii[placed] = cand[j], rad[j]
                placed += 1
                tries = 0
        if placed == n:
            break
    else:
        raise RuntimeError(
            f"could not place {n} obstacles of radius {lo}-{hi} m after {max_restarts} "
            "restarts; reduce n_obstacles, the radii or the clearances"
        )
    speed = config.current_max_mps * rng.uniform()
    direction = rng.uniform(-np.pi, np.pi)
    current = speed * np.array([np.cos(direction), np.sin(direction)])
    return {
        "start_pos_ned": start,
        "start_heading_rad": heading,
        "obstacles_ned": centres.astype(np.float32),
        "obstacle_radii_m": radii.astype(np.float32),
        "current_ned_mps": current.astype(np.float32),
    }


def seeded_layout(config: CorridorConfig, seed: int, index: int) -> dict:
    """Layout ``index`` of the NumPy seeded layout set ``seed``: :func:`sample_layout` from
    a generator seeded by ``(seed, index)`` alone, so the same pair gives the same layout in
    every process and on every machine (for a given NumPy bit generator, PCG64), whatever
    was drawn before. A different set from the JAX env's :meth:`jaxrov.env.CorridorEnv.layouts`
    (another sampler); pass one of those to :meth:`NumpyCorridorEnv.reset` to face it."""
    for name, v in (("seed", seed), ("index", index)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
            raise ValueError(f"{name} must be an int >= 0, got {v!r}")
    return sample_layout(np.random.default_rng([int(seed), int(index)]), config)


def _layout_dict(layout: Any, config: CorridorConfig) -> dict:
    """A layout given as a dict or as an object with the Layout attributes (for instance
    one element of :meth:`jaxrov.env.CorridorEnv.layouts`) -> validated NumPy dict."""
    get = layout.get if isinstance(layout, dict) else lambda k, d: getattr(layout, k, d)
    out = {}
    for name in _LAYOUT_FIELDS:
        value = get(name, None)
        if value is None:
            if name != "current_ned_mps":
                raise ValueError(f"layout is missing {name!r}; expected fields {_LAYOUT_FIELDS}")
            value = np.zeros(2, np.float32)  # optional: still water
        out[name] = np.asarray(value, dtype=np.float32)
    n = config.n_obstacles
    shapes = {
        "start_pos_ned": (2,),
        "start_heading_rad": (),
        "obstacles_ned": (n, 2),
        "obstacle_radii_m": (n,),
        "current_ned_mps": (2,),
    }
    for name, shape in shapes.items():
        if out[name].shape != shape:
            raise ValueError(
                f"layout {name} has shape {out[name].shape}, expected {shape} for a config "
                f"with n_obstacles={n}"
            )
    # One finiteness test over every field (a reset's share of a step is large); the
    # offending field is looked for only when it fails.
    if not np.isfinite(np.concatenate([a.ravel() for a in out.values()])).all():
        name = next(k for k, a in out.items() if not np.isfinite(a).all())
        raise ValueError(f"layout {name} must be finite, got {out[name].tolist()}")
    if n and out["obstacle_radii_m"].min() < 0:
        raise ValueError(
            f"layout obstacle radii must be >= 0, got {out['obstacle_radii_m'].tolist()}"
        )
    return out


class NumpyCorridorEnv:
    """The corridor task for one vehicle, in NumPy, with a Gymnasium-style API.

    ``reset(layout=None) -> obs`` and ``step(action) -> (obs, reward, terminated,
    truncated, info)``; ``info["outcome"]`` is the :mod:`jaxrov.task` outcome code
    (``TIMEOUT`` when truncated). After ``terminated or truncated`` call ``reset`` again.

    State attributes (NED metres, radians, float32): ``pos_ned`` (2,), ``heading_rad`` (),
    ``obstacles_ned`` (N, 2), ``obstacle_radii_m`` (N,) true radii, ``current_ned_mps``
    (2,), ``progress`` (), ``milestones_done`` (M,) bool, ``step_count`` int,
    ``episode_return`` float, ``done`` bool.

    The robustness knobs of the config (observation position noise, heading noise, drift
    current) are honoured, drawn from the env's own ``numpy.random.Generator``.
    """

    def __init__(self, config: CorridorConfig | None = None, seed: int = 0):
        self.config = config if config is not None else CorridorConfig()
        if not isinstance(self.config, CorridorConfig):
            raise ValueError(f"config must be a CorridorConfig, got {type(self.config).__name__}")
        self.rng = np.random.default_rng(seed)
        # float32 scalars, indexed without NumPy
        self._angle_list = list(np.asarray(self.config.action_angles_rad, np.float32))
        self._num_actions = self.config.num_actions
        self._heading_noise = self.config.heading_noise_std_rad > 0.0
        self._drift = self.config.current_max_mps > 0.0
        self.pos_ned = None
        self.done = True

    @property
    def num_actions(self) -> int:
        return self.config.num_actions

    @property
    def observation_size(self) -> int:
        return self.config.observation_size

    def reset(self, layout: Any = None) -> np.ndarray:
        """Start an episode on ``layout`` (a dict or an object with the
        :class:`jaxrov.env.Layout` fields), or on a freshly sampled one. Returns the
        observation ``(observation_size,)`` float32."""
        c = self.config
        lay = sample_layout(self.rng, c) if layout is None else _layout_dict(layout, c)
        self.layout = lay
        self.pos_ned = lay["start_pos_ned"].copy()
        self.heading_rad = np.float32(lay["start_heading_rad"])
        self.obstacles_ned = lay["obstacles_ned"]
        self.obstacle_radii_m = lay["obstacle_radii_m"]
        self.current_ned_mps = lay["current_ned_mps"]
        # The layout's cost-to-go field, once per episode (when the config observes it).
        self.field = (
            task.path_field(c, self.obstacles_ned, self.obstacle_radii_m)
            if c.path_field_resolution_m > 0
            else None
        )
        self.progress = np.float32(task.progress(c, self.pos_ned))
        self.milestones_done = np.zeros((len(c.milestones),), bool)
        self.step_count = 0
        self.episode_return = 0.0
        self.done = False
        # with a sonar: the map it builds (empty before the first ping), pings so far
        self.sonar_map = None if c.sonar is None else c.sonar.empty_map()
        self.sonar_ping = 0
        return self._noisy_observe()

    def observe(self) -> np.ndarray:
        """The noiseless observation of the current state, ``(observation_size,)``."""
        return task.observe(
            self.config,
            self.pos_ned,
            self.heading_rad,
            self.obstacles_ned,
            self.obstacle_radii_m,
            field=self.field,
            pos_std_m=np.float32(0.0),
            sonar_map=self.sonar_map,
        )

    def _noisy_observe(self, inside=None) -> np.ndarray:
        """The observation from the (noisy) position fix; ``inside``: whether the true
        position is inside the workspace, when the step's outcome says so (a noiseless
        fix then needs no second inside test)."""
        c = self.config
        pos = self.pos_ned
        if c.position_noise_std_m > 0.0:
            pos = (pos + c.position_noise_std_m * self.rng.standard_normal(2)).astype(np.float32)
            inside = None  # the fix, not the true position, is observed
        # as the knobs' JAX world: the raw fix observed, the knob reported as its sigma
        return task.observe(
            c,
            pos,
            self.heading_rad,
            self.obstacles_ned,
            self.obstacle_radii_m,
            inside,
            self.field,
            np.float32(c.position_noise_std_m),
            self.sonar_map,
        )

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Take action ``action`` (an int in ``0 .. num_actions - 1``)."""
        if self.done:  # also before the first reset
            if self.pos_ned is None:
                raise RuntimeError("call reset() before step()")
            raise RuntimeError("the episode is over (terminated or truncated); call reset()")
        if type(action) is not int:  # the common case (a Python int) skips the checks below
            a = np.asarray(action)
            if a.shape != () or not np.issubdtype(a.dtype, np.integer):
                raise ValueError(f"action must be a scalar integer index, got {action!r}")
            action = int(a)
        if not 0 <= action < self._num_actions:
            raise ValueError(f"action {action} out of range: expected 0..{self._num_actions - 1}")
        c = self.config
        noise = (
            np.float32(c.heading_noise_std_rad * self.rng.standard_normal())
            if self._heading_noise
            else None
        )
        current = self.current_ned_mps if self._drift else None
        prev = self.pos_ned
        pos, heading = task.move(
            c, prev, self.heading_rad, self._angle_list[action], current, noise
        )
        if pos.dtype != np.float32:
            pos = pos.astype(np.float32)
        code = task.classify(c, prev, pos, self.obstacles_ned, self.obstacle_radii_m)
        outcome = int(code)
        p = task.progress(c, pos)
        if type(p) is not np.float32:
            p = np.float32(p)
        r, self.milestones_done = task.move_reward(
            c,
            self.progress,
            p,
            self.milestones_done,
            code,
            pos,
            self.obstacles_ned,
            self.obstacle_radii_m,
        )
        r = float(r)
        if c.sonar is not None:  # the decision's pings (the map at the true pose: no filter)
            u = self.rng.random(sonar.draws_per_decision(c.sonar), dtype=np.float32)
            move = (prev, pos)
            self.sonar_map, _, _ = sonar.sense(
                c.sonar, sonar.SonarParams(), self.sonar_map, np.int32(self.sonar_ping),
                move, heading, move, heading, self.obstacles_ned, self.obstacle_radii_m, u,
            )  # fmt: skip
            self.sonar_ping += c.sonar.pings
        self.pos_ned, self.heading_rad, self.progress = pos, heading, p
        self.step_count += 1
        self.episode_return += r
        terminated = outcome != task.RUNNING
        truncated = (not terminated) and self.step_count >= c.max_steps
        if truncated:
            outcome = task.TIMEOUT
        self.done = terminated or truncated
        # A running step ended inside the workspace (classify's own test).
        obs = self._noisy_observe(True if outcome == task.RUNNING else None)
        info = {
            "outcome": outcome,
            "outcome_name": task.OUTCOME_NAMES[outcome],
            "progress": float(p),
            "episode_return": self.episode_return,
            "episode_length": self.step_count,
        }
        return obs, r, terminated, truncated, info
