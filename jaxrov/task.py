"""The corridor task's rules, written once for NumPy and JAX.

This module holds what the paper calls the environment's ``step()``: the configuration
(:class:`CorridorConfig`), the observation ``o = [o1, o2, o3]``, the kinematics, the
outcome of a move and the shaped reward. It never imports JAX: the batched JAX
environment (:mod:`jaxrov.env`), the NumPy reference simulator (:mod:`jaxrov.numpy_env`,
used by the benchmark and the deployment loop's shadow simulation) and the deployment
loop itself all call these functions, so training, baseline and vehicle see exactly the
same world. Geometry comes from :mod:`jaxrov.grid`.

Section references are to the reference paper (``shared/reference/paper.tex``).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from jaxrov import grid, sonar
from jaxrov.grid import const_like
from jaxrov.grid import kernel_namespace as namespace  # numpy's fast twin for NumPy

# Outcome codes reported in ``info["outcome"]`` (0 while an episode is running).
RUNNING, SUCCESS, COLLISION, OUT_OF_AREA, TIMEOUT = 0, 1, 2, 3, 4
OUTCOME_NAMES = ("running", "success", "collision", "out_of_area", "timeout")

#: The paper's 7 discrete heading changes (section "Action Space"), radians; a_0 = sharp
#: left (-45 deg), a_3 = hold heading, a_6 = sharp right (+45 deg).
PAPER_ACTION_ANGLES_RAD = tuple(
    math.radians(d) for d in (-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0)
)

#: The occupancy grid's directions in the robust preset (``python -m jaxrov.ppo --preset
#: robust``), radians: -60 to +60 deg in 7.5 deg steps (17), where the paper's grid looks along
#: its 7 actions (-45 to +45 deg in 15). Measured over the 24-condition robustness sweep
#: (docs/robustness.md): more directions, finer or wider, gain 2-3 points on average there.
ROBUST_GRID_DIRECTIONS_RAD = tuple(math.radians(7.5 * i) for i in range(-8, 9))
#: The costmap's weight at contact (``CorridorConfig.path_field_clearance_m``): a metre
#: touching an obstacle or a wall costs ``1 + gain``, so a narrow gap is taken only when
#: going round costs more than about three times its length.
PATH_FIELD_CLEARANCE_GAIN = 3.0


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _tuple(x) -> tuple:
    return tuple(float(v) for v in np.asarray(x, dtype=np.float64).ravel())


#: The config's old noise knobs: names for disturbances (:func:`jaxrov.disturbance.from_config`).
NOISE_KNOBS = ("position_noise_std_m", "heading_noise_std_rad", "current_max_mps")


#: The estimate's sigma that reads 1 in the observation (``observe_pos_std``), metres: twice
#: the rough harbour's fix noise, beyond which every berth is too narrow anyway.
POS_STD_SCALE_M = 2.0


@dataclasses.dataclass(frozen=True)
class CorridorConfig:
    """Static configuration of the corridor task. Hashable, so JAX treats it as static.

    The defaults reproduce the paper's world, sized for a BlueROV2 Heavy:

    * ``workspace_ned``: a 25 m (north) x 20 m (east) rectangle, a harbour test area of
      "tens of metres" that an acoustic (USBL) fix covers. Corners in order; side 0
      (corner 0 -> 1) is the entry side, side 2 (corner 2 -> 3) the exit side. Any strictly
      convex quadrilateral is accepted (a surveyed site is rarely a rectangle).
    * ``gate_width_m`` 8 m: the exit gate, centred on the exit side; its centre is the goal
      ``g``. Crossing the exit side outside the gate is leaving the area.
    * ``safety_radius_m`` 0.5 m: the BlueROV2 Heavy footprint is about 0.46 x 0.58 m, half
      its diagonal 0.37 m, rounded up for heading error. Obstacles are inflated by it for
      the occupancy grid and for collisions.
    * ``obstacle_radius_range_m`` (0.75, 2.0) with ``n_obstacles`` 10: mooring blocks to
      rock outcrops; inflated by the safety radius they cover about 23 % of the area (the
      paper's clutter, "roughly a fifth to a third").
    * ``speed_mps`` 0.5 and ``decision_period_s`` 2 s: BlueROV2 cruising speed and one
      decision every 2 s (the rate a USBL fix supports), hence a 1 m step.
    * ``max_steps`` 100: four times the straight-line crossing (about 24 steps), enough for
      any detour; the limit truncates (it is not a failure of the task).
    * Observation: 10 detection distances (1..10 m, one step to ten) x the 7 action
      directions = 70 grid cells; 12 boundary rays every 30 deg, 10 m long; plus the 2 goal
      cues: the paper's 84-dimensional vector.
    * Reward: ``b_prog`` 0.45, milestones +1 each, ``B_succ`` +10, ``B_fail`` -10: a clean
      crossing collects about 5.4 + 3 + 10 = +18.4 (the paper's best return, 18.5) and an
      early failure about -9 to -10 (the paper's worst, -8.7).
    * ``near_miss_m``, ``near_miss_penalty`` (0: off, the paper's reward): a risk-aware
      reward for training under an uncertain pose. A running step that ends ``c`` metres
      from the nearest inflated obstacle, ``c < near_miss_m``, pays ``near_miss_penalty *
      (1 - c / near_miss_m)``: judged on the TRUE pose, so the policy learns the berth its
      estimate's error needs (it observes only the estimate). Reward only: the outcome is
      unchanged.
    * Noise knobs (off by default): position noise on each fix (USBL-like), heading noise
      on each executed turn, and a per-episode drift current. They are names for the
      simplest disturbances: :class:`jaxrov.env.CorridorEnv` translates them into
      :class:`jaxrov.disturbance.DisturbanceParams` (:func:`jaxrov.disturbance.from_config`),
      the world's one source of noise, and :meth:`without_noise_knobs` is the config the
      world then runs.
    * ``path_field_resolution_m`` (0: off, the paper's observation): when > 0, the
      observation ends with one more input per action, the cost-to-go that action gains in
      one step (:func:`path_cues`): the layout's geodesic distance to the gate around the
      inflated obstacles (:func:`path_field`), on a grid of this resolution. The map is the
      mission's virtual obstacles, which the vehicle knows; the cue tells the policy which
      way round the clutter leads to the gate, where the local grid sees only 10 m.
    * ``path_field_clearance_m`` (0: off): when > 0, the field is a costmap, each metre
      within this distance of an obstacle or a wall costing up to
      ``1 + PATH_FIELD_CLEARANCE_GAIN`` (:func:`grid.path_field`), so the cues lead through
      wide gaps and away from the walls unless a narrow way saves more than it costs.
    * ``path_cues_check_moves`` (False: off): when True, the cues read the field over the
      free corners of its cells (``grid.path_field_at(..., free_corners=True)``), and an
      action whose one step would end the episode by :func:`classify` (its swept segment
      touches an inflated obstacle, or it ends outside the workspace) reads -1
      (:func:`path_cues`). The plain bilinear read mixes in the 100 m of a blocked corner,
      so beside an obstacle a safe step and a fatal one both read -1, and a step that cuts
      an obstacle's edge between two free cells reads as safe.
    * ``observe_pos_std`` (False: off): when True, the observation ends with one more
      input, the state estimate's 1-sigma position uncertainty per axis over
      :data:`POS_STD_SCALE_M`, clipped to [0, 1] (the noiseless world's and the truth's
      0), so one policy can learn how wide a berth its estimate needs: wide in a rough
      harbour, tight in calm water. Every caller then passes ``pos_std_m`` to
      :func:`observe` (the vehicle its filter's, :meth:`VehicleEstimator.current`).
    * ``course_keeping`` (False: off, the paper's heading steering): when True, an action
      turns the vehicle's course over ground, and the vehicle steers the heading that
      makes it good against the drift its state estimator estimates (:func:`keep_course`,
      the crab angle); the observation is built in the course's frame. In the nominal world
      (no estimator) the course is the heading. The vehicle's loop steers the same way for
      a policy trained with it (the policy file records it).
    * ``sonar_range_m`` (0: off, the grid reads the mission's obstacles): when > 0, the
      obstacles are sensed by a Ping360 scanning sonar of this range (:mod:`jaxrov.sonar`)
      and the occupancy grid reads the map the vehicle builds from its pings, at its
      estimated pose (every caller then passes ``sonar_map`` to :func:`observe`). The
      head sweeps ``sonar_sector_deg`` centred on the bow (360: full turns) in steps of
      ``sonar_step_grad`` gradians, a ping taking its acoustic time plus
      ``sonar_ping_overhead_s``; the map's cells are ``sonar_map_resolution_m``; the
      workspace sides ``sonar_wall_sides`` are quay walls that echo (the default: the two
      lateral sides; the entry and exit are open water). The boundary rays still read the
      surveyed workspace (a geofence the vehicle knows, open sides included).
    """

    workspace_ned: tuple = ((0.0, 0.0), (0.0, 20.0), (25.0, 20.0), (25.0, 0.0))
    gate_width_m: float = 8.0
    n_obstacles: int = 10
    obstacle_radius_range_m: tuple = (0.75, 2.0)
    safety_radius_m: float = 0.5
    start_offset_m: float = 1.0
    start_lateral_fraction: float = 0.5
    start_clearance_m: float = 2.0
    gate_clearance_m: float = 1.5
    speed_mps: float = 0.5
    decision_period_s: float = 2.0
    max_steps: int = 100
    action_angles_rad: tuple = PAPER_ACTION_ANGLES_RAD
    grid_distances_m: tuple = tuple(float(d) for d in range(1, 11))
    grid_directions_rad: tuple = PAPER_ACTION_ANGLES_RAD
    grid_speed_scales: tuple = (1.0,)
    ray_angles_rad: tuple = tuple(math.radians(30.0 * i) for i in range(12))
    ray_max_m: float = 10.0
    b_prog: float = 0.45
    milestones: tuple = (0.25, 0.5, 0.75)
    milestone_bonus: tuple = (1.0, 1.0, 1.0)
    b_succ: float = 10.0
    b_fail: float = -10.0
    near_miss_m: float = 0.0
    near_miss_penalty: float = 0.0
    position_noise_std_m: float = 0.0
    heading_noise_std_rad: float = 0.0
    current_max_mps: float = 0.0
    candidates_per_obstacle: int = 32
    path_field_resolution_m: float = 0.0
    path_field_clearance_m: float = 0.0
    path_cues_check_moves: bool = False
    observe_pos_std: bool = False
    course_keeping: bool = False
    sonar_range_m: float = 0.0
    sonar_sector_deg: float = 150.0
    sonar_step_grad: int = 2
    sonar_ping_overhead_s: float = 0.010
    sonar_map_resolution_m: float = 0.5
    sonar_wall_sides: tuple = (1, 3)

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        ws = grid.validate_convex_quadrilateral(self.workspace_ned)
        set_("workspace_ned", tuple(tuple(float(c) for c in p) for p in ws))
        for name in (
            "action_angles_rad",
            "grid_distances_m",
            "grid_directions_rad",
            "grid_speed_scales",
            "ray_angles_rad",
            "milestones",
            "milestone_bonus",
            "obstacle_radius_range_m",
            "sonar_wall_sides",
        ):
            set_(name, _tuple(getattr(self, name)))
        errors = []

        def need(ok, msg):
            if not ok:
                errors.append(msg)

        lo, hi = (self.obstacle_radius_range_m + (0.0, 0.0))[:2]
        need(len(self.obstacle_radius_range_m) == 2, "obstacle_radius_range_m must be (min, max)")
        need(0.0 < lo <= hi, f"obstacle radii must satisfy 0 < min <= max, got ({lo}, {hi})")
        need(
            isinstance(self.n_obstacles, int) and self.n_obstacles >= 0,
            f"n_obstacles must be a non-negative int, got {self.n_obstacles!r}",
        )
        for name in (
            "safety_radius_m",
            "start_clearance_m",
            "gate_clearance_m",
            "position_noise_std_m",
            "heading_noise_std_rad",
            "current_max_mps",
            "near_miss_m",
            "near_miss_penalty",
        ):
            v = getattr(self, name)
            need(math.isfinite(v) and v >= 0.0, f"{name} must be finite and >= 0, got {v}")
        need(
            (self.near_miss_penalty > 0) <= (self.near_miss_m > 0),
            f"near_miss_penalty {self.near_miss_penalty} needs near_miss_m > 0",
        )
        for name in ("speed_mps", "decision_period_s", "ray_max_m", "gate_width_m"):
            v = getattr(self, name)
            need(math.isfinite(v) and v > 0.0, f"{name} must be finite and > 0, got {v}")
        need(
            0.0 <= self.start_lateral_fraction <= 1.0,
            f"start_lateral_fraction must be in [0, 1], got {self.start_lateral_fraction}",
        )
        need(
            isinstance(self.max_steps, int) and self.max_steps > 0,
            f"max_steps must be a positive int, got {self.max_steps!r}",
        )
        need(len(self.action_angles_rad) >= 1, "action_angles_rad must not be empty")
        need(
            all(abs(a) < math.pi for a in self.action_angles_rad),
            "every action angle must lie in (-pi, pi)",
        )
        need(
            len(self.grid_distances_m) >= 1 and all(d > 0 for d in self.grid_distances_m),
            "grid_distances_m must be non-empty and positive",
        )
        need(len(self.grid_directions_rad) >= 1, "grid_directions_rad must not be empty")
        need(
            len(self.grid_speed_scales) >= 1 and all(s > 0 for s in self.grid_speed_scales),
            "grid_speed_scales must be non-empty and positive",
        )
        need(
            len(self.milestones) == len(self.milestone_bonus),
            "milestones and milestone_bonus must have the same length",
        )
        need(all(0.0 < m < 1.0 for m in self.milestones), "milestones must lie in (0, 1)")
        need(self.b_fail <= 0.0, f"b_fail must be <= 0 (a penalty), got {self.b_fail}")
        need(self.candidates_per_obstacle >= 1, "candidates_per_obstacle must be >= 1")
        r = self.path_field_resolution_m
        need(
            isinstance(r, float | int)
            and not isinstance(r, bool)
            and (r == 0.0 or 0.1 <= r <= 2.0),
            f"path_field_resolution_m must be 0 (off) or in [0.1, 2.0] m, got {r!r}",
        )
        m = self.path_field_clearance_m
        need(
            isinstance(m, float | int) and not isinstance(m, bool) and 0.0 <= m <= 5.0,
            f"path_field_clearance_m must be 0 (off) or in (0, 5] m, got {m!r}",
        )
        need(
            not m or r > 0,
            "path_field_clearance_m weighs the cost-to-go field: set path_field_resolution_m > 0",
        )
        c = self.path_cues_check_moves
        need(
            isinstance(c, bool | np.bool_),
            f"path_cues_check_moves must be True or False, got {c!r}",
        )
        need(
            isinstance(self.observe_pos_std, bool | np.bool_),
            f"observe_pos_std must be True or False, got {self.observe_pos_std!r}",
        )
        need(
            isinstance(self.course_keeping, bool | np.bool_),
            f"course_keeping must be True or False, got {self.course_keeping!r}",
        )
        need(
            not c or r > 0,
            "path_cues_check_moves marks the path cues: set path_field_resolution_m > 0 "
            "(or path_cues_check_moves=False)",
        )
        self._check_sonar(need)
        exit_len = float(np.linalg.norm(ws[3] - ws[2]))
        need(
            self.gate_width_m <= exit_len + 1e-9,
            f"gate_width_m {self.gate_width_m} exceeds the exit side length {exit_len:.3f} m",
        )
        entry_len = float(np.linalg.norm(ws[1] - ws[0]))
        depth = abs(float(grid.line_distance(ws[2:4].mean(0), ws[0], ws[1])))
        need(
            self.start_offset_m < depth,
            f"start_offset_m {self.start_offset_m} must be less than the corridor "
            f"length {depth:.3f}",
        )
        need(entry_len > 0, "entry side has zero length")
        if errors:
            raise ValueError("invalid CorridorConfig: " + "; ".join(errors))
        self._check_density()

    def _check_sonar(self, need):
        r = self.sonar_range_m
        need(
            isinstance(r, float | int) and not isinstance(r, bool) and (r == 0 or 2.0 <= r <= 50.0),
            f"sonar_range_m must be 0 (off: the mission's obstacles) or in [2, 50] m, got {r!r}",
        )
        if not r:
            return
        need(
            0.0 < self.sonar_sector_deg <= 360.0,
            f"sonar_sector_deg must be in (0, 360], got {self.sonar_sector_deg!r}",
        )
        need(
            isinstance(self.sonar_step_grad, int) and 1 <= self.sonar_step_grad <= 10,
            f"sonar_step_grad must be an int in 1..10 gradians, got {self.sonar_step_grad!r}",
        )
        need(
            0.0 <= self.sonar_ping_overhead_s <= 1.0,
            f"sonar_ping_overhead_s must be in [0, 1] s, got {self.sonar_ping_overhead_s!r}",
        )
        need(
            0.1 <= self.sonar_map_resolution_m <= 2.0,
            f"sonar_map_resolution_m must be in [0.1, 2] m, got {self.sonar_map_resolution_m!r}",
        )
        need(
            all(s in (0, 1, 2, 3) for s in self.sonar_wall_sides)
            and len(set(self.sonar_wall_sides)) == len(self.sonar_wall_sides),
            f"sonar_wall_sides must be distinct workspace sides 0..3, got {self.sonar_wall_sides}",
        )
        need(
            self.path_field_resolution_m == 0,
            "the sonar track observes no cost-to-go of the mission's map: set "
            "path_field_resolution_m 0 with sonar_range_m",
        )
        need(
            self.sonar_range_m >= max(self.grid_distances_m),
            f"sonar_range_m {r} is shorter than the occupancy grid's reach "
            f"{max(self.grid_distances_m)} m",
        )

    @functools.cached_property
    def sonar(self):
        """The sonar's :class:`jaxrov.sonar.Geometry` (None: ``sonar_range_m`` 0, the grid
        reads the mission's obstacles)."""
        if not self.sonar_range_m:
            return None
        return sonar.Geometry.make(
            self.workspace,
            self.sonar_range_m,
            self.sonar_sector_deg,
            self.sonar_step_grad,
            self.sonar_ping_overhead_s,
            self.sonar_map_resolution_m,
            self.sonar_wall_sides,
            self.decision_period_s,
            self.safety_radius_m,
        )

    def _check_density(self):
        """Refuse a clutter the sampler cannot place (more obstacles than fit)."""
        if self.n_obstacles == 0:
            return
        lo, hi = self.obstacle_radius_range_m
        mean_area = math.pi * (lo * lo + lo * hi + hi * hi) / 3.0  # E[pi r^2], r ~ U(lo, hi)
        ws_area = abs(float(grid.signed_area(self.workspace)))
        fill = self.n_obstacles * mean_area / ws_area
        if fill > 0.5:
            raise ValueError(
                f"{self.n_obstacles} obstacles of radius {lo}-{hi} m would cover {fill:.0%} of "
                f"the {ws_area:.0f} m^2 workspace: more obstacles than can be placed without "
                "overlap (keep it under 50%)"
            )
        # Some free room must remain for centres away from the start and the gate.
        rng = np.random.default_rng(0)
        pts = rng.uniform(self.workspace.min(0), self.workspace.max(0), size=(4096, 2))
        pts = pts[grid.point_in_convex_polygon(pts, self.workspace)]
        start = self.start_point(0.5)
        ok = (
            np.linalg.norm(pts - start, axis=-1)
            > hi + self.safety_radius_m + self.start_clearance_m
        ) & (
            np.linalg.norm(pts - self.goal, axis=-1)
            > hi + self.safety_radius_m + self.gate_clearance_m
        )
        if ok.mean() < 0.05:
            raise ValueError(
                "the start and gate clearance zones leave no room for obstacles; reduce "
                "start_clearance_m / gate_clearance_m or the obstacle radii"
            )

    def noise_knobs(self) -> dict:
        """``{name: value}`` of the :data:`NOISE_KNOBS` that are switched on."""
        return {k: getattr(self, k) for k in NOISE_KNOBS if getattr(self, k) != 0.0}

    def without_noise_knobs(self) -> CorridorConfig:
        """This config with the :data:`NOISE_KNOBS` off (what the world runs once they are
        translated into disturbances)."""
        if not self.noise_knobs():
            return self
        return dataclasses.replace(self, **dict.fromkeys(NOISE_KNOBS, 0.0))

    # ---- derived geometry (NumPy constants) ----------------------------------------------
    # Computed once per config and cached (the config is frozen, so they cannot go stale;
    # ``cached_property`` writes the instance dict directly, which a frozen dataclass
    # allows, and hashing / equality still see only the fields). The arrays are read-only
    # so a caller cannot corrupt the cache. Recomputing them on every call cost the
    # single-env NumPy simulator about a third of its step time.
    @functools.cached_property
    def workspace(self) -> np.ndarray:
        """``(4, 2)`` corners, NED metres."""
        return _frozen(np.asarray(self.workspace_ned, dtype=np.float32))

    @functools.cached_property
    def entry_side(self) -> np.ndarray:
        return _frozen(self.workspace[0:2].copy())

    @functools.cached_property
    def exit_side(self) -> np.ndarray:
        return _frozen(self.workspace[2:4].copy())

    @functools.cached_property
    def goal(self) -> np.ndarray:
        """Goal ``g``: the centre of the exit gate, NED metres."""
        return _frozen(self.exit_side.mean(axis=0))

    @functools.cached_property
    def _goal_xy(self) -> tuple:
        """The goal's north and east as float32 scalars (unpacked once, not per call)."""
        return tuple(self.goal)

    @functools.cached_property
    def gate(self) -> np.ndarray:
        """``(2, 2)`` gate end points on the exit side, NED metres."""
        a, b = self.exit_side
        u = (b - a) / np.linalg.norm(b - a)
        return _frozen(
            np.stack(
                [self.goal - 0.5 * self.gate_width_m * u, self.goal + 0.5 * self.gate_width_m * u]
            )
        )

    @functools.cached_property
    def _gate_xy(self) -> tuple:
        """The gate's end points as four float32 scalars ``(ax, ay, bx, by)``."""
        return tuple(self.gate.ravel())

    @functools.cached_property
    def d_max(self) -> float:
        """Normaliser of the goal distance: the largest distance between two corners."""
        w = self.workspace
        return float(np.max(np.linalg.norm(w[:, None] - w[None], axis=-1)))

    @functools.cached_property
    def grid_distance_table(self) -> np.ndarray:
        """``(S, J)`` float32 detection distances of the occupancy grid, one row per speed
        scale: ``grid_speed_scales[s] * grid_distances_m[j]``."""
        return _frozen(
            np.asarray(self.grid_speed_scales, np.float32)[:, None]
            * np.asarray(self.grid_distances_m, np.float32)[None, :]
        )

    @functools.cached_property
    def _side_corners(self) -> tuple:
        """Entry side ``a, b`` and exit side ``c, d`` as four read-only ``(2,)`` arrays,
        the same objects on every call (grid caches what it derives from them by identity)."""
        return tuple(_frozen(self.workspace[i].copy()) for i in range(4))

    @functools.cached_property
    def _observation_directions(self) -> tuple:
        """The grid directions then the boundary-ray angles, as one tuple (radians)."""
        return self.grid_directions_rad + self.ray_angles_rad

    @functools.cached_property
    def _milestone_arrays(self) -> tuple:
        """``milestones`` and ``milestone_bonus`` as read-only float32 ``(M,)`` arrays."""
        return (
            _frozen(np.asarray(self.milestones, np.float32)),
            _frozen(np.asarray(self.milestone_bonus, np.float32)),
        )

    @property
    def step_length_m(self) -> float:
        return self.speed_mps * self.decision_period_s

    @property
    def num_actions(self) -> int:
        return len(self.action_angles_rad)

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """(speeds, distances, directions) of the occupancy grid."""
        return (
            len(self.grid_speed_scales),
            len(self.grid_distances_m),
            len(self.grid_directions_rad),
        )

    @property
    def observation_size(self) -> int:
        cues = self.num_actions if self.path_field_resolution_m > 0 else 0
        sigma = 1 if self.observe_pos_std else 0
        return 2 + int(np.prod(self.grid_shape)) + len(self.ray_angles_rad) + cues + sigma

    @property
    def path_cue_slice(self) -> slice:
        """Where the path cues lie in the observation (after the goal cues, the grid and
        the rays; before the estimate's sigma when ``observe_pos_std``); empty without cues."""
        start = 2 + int(np.prod(self.grid_shape)) + len(self.ray_angles_rad)
        return slice(start, start + (self.num_actions if self.path_field_resolution_m > 0 else 0))

    @property
    def path_field_iterations(self) -> int:
        """The most relaxation rounds of the cost-to-go field (:func:`grid.path_field`):
        twice the grid's rows plus columns, a bound, not a budget. A round of four sweeps
        carries the distance round a corner or two, so layouts converge in a few rounds
        (2 to 4 on random layouts of 10 obstacles)."""
        h, w = grid.field_shape(self.workspace, self.path_field_resolution_m)
        return 2 * (h + w)

    def entry_inward_normal(self) -> np.ndarray:
        return self._entry_inward_normal.copy()

    @functools.cached_property
    def _entry_inward_normal(self) -> np.ndarray:
        a, b = self.entry_side
        return grid.inward_normal(a, b, self.workspace).astype(np.float32)

    def start_point(self, lateral):
        """Start position for a lateral coordinate ``lateral`` in [0, 1] along the central
        ``start_lateral_fraction`` of the entry side, ``start_offset_m`` inside it.
        Works on NumPy or JAX scalars/arrays ``(...)``; returns ``(..., 2)``."""
        xp = namespace(lateral)
        a, b = self.entry_side
        f = self.start_lateral_fraction
        s = (0.5 - 0.5 * f + f * xp.asarray(lateral, dtype=np.float32))[..., None]
        return a + s * (b - a) + self.start_offset_m * self.entry_inward_normal()

    def observation_spec(self) -> dict:
        """What a policy file records about the observation and action spaces."""
        spec = {
            "observation_size": self.observation_size,
            "num_actions": self.num_actions,
            "action_angles_rad": list(self.action_angles_rad),
            "grid_distances_m": list(self.grid_distances_m),
            "grid_directions_rad": list(self.grid_directions_rad),
            "grid_speed_scales": list(self.grid_speed_scales),
            "ray_angles_rad": list(self.ray_angles_rad),
            "ray_max_m": self.ray_max_m,
            "safety_radius_m": self.safety_radius_m,
            "layout": (
                "[d_goal/d_max, |heading_err|/pi, grid(speed, distance, direction), rays/ray_max]"
            ),
        }
        if self.path_field_resolution_m > 0:  # absent otherwise: older policy files agree
            spec["path_field_resolution_m"] = self.path_field_resolution_m
            spec["layout"] = spec["layout"][:-1] + ", path_cues(action)]"
        if self.path_field_clearance_m > 0:
            spec["path_field_clearance_m"] = self.path_field_clearance_m
        if self.path_cues_check_moves:
            spec["path_cues_check_moves"] = True
        if self.observe_pos_std:
            spec["observe_pos_std"] = True
            spec["pos_std_scale_m"] = POS_STD_SCALE_M
            spec["layout"] = spec["layout"][:-1] + ", pos_std/pos_std_scale_m]"
        if self.course_keeping:
            spec["course_keeping"] = True
        if self.sonar_range_m:
            for k in ("range_m", "sector_deg", "step_grad", "map_resolution_m", "wall_sides"):
                v = getattr(self, "sonar_" + k)
                spec["sonar_" + k] = list(v) if isinstance(v, tuple) else v
        return spec


# ---- observation (section "Observation Space") ------------------------------------------
def goal_cues(config: CorridorConfig, pos_ned, heading_rad):
    """o1 = (distance to goal / d_max, |heading error to goal| / pi); ``(..., 2)``."""
    xp = namespace(pos_ned, heading_rad)
    gx, gy = config._goal_xy
    px, py = grid.xy_components(pos_ned)
    tx, ty = gx - px, gy - py  # to the goal, componentwise
    dist = xp.sqrt(tx * tx + ty * ty)
    err = grid.wrap_angle(xp.arctan2(ty, tx) - heading_rad)
    return xp.stack([dist / config.d_max, xp.abs(err) / np.pi], axis=-1)


def occupancy(config: CorridorConfig, pos_ned, heading_rad, obstacles_ned, radii_m):
    """o2: the occupancy grid ``(..., S, J, K)`` over obstacles inflated by the safety
    radius; ``S`` is the optional velocity dimension (``grid_speed_scales``)."""
    xp = namespace(pos_ned, heading_rad, obstacles_ned)
    u = grid.rotated_directions(xp, heading_rad, config.grid_directions_rad)
    return _occupancy_u(config, xp, pos_ned, u, obstacles_ned, radii_m)


def _occupancy_u(config, xp, pos_ned, u, obstacles_ned, radii_m):
    """:func:`occupancy` along the grid directions' unit vectors ``u`` ``(..., K, 2)``
    (what :func:`grid.occupancy_grid` computes from the heading)."""
    return grid.occupancy_grid_u(
        xp,
        pos_ned,
        u,
        obstacles_ned,
        radii_m + grid.const_like(config.safety_radius_m, radii_m),
        config.grid_distance_table,
    )


def sensed(config: CorridorConfig, pos_ned, heading_rad, obstacles_ned, radii_m):
    """``(..., N)`` bool: which obstacles the occupancy grid reaches from this pose: one of its
    points (each direction at each of its distances) lies within the obstacle inflated by the
    safety radius. (:func:`occupancy` marks a cell by the ray's first hit, over all obstacles
    at once; this asks per obstacle, at the grid's points.) What a map-free vehicle can know of
    an obstacle: that it has been in reach."""
    xp = namespace(pos_ned, heading_rad, obstacles_ned)
    u = grid.rotated_directions(xp, heading_rad, config.grid_directions_rad)  # (..., K, 2)
    d = xp.asarray(np.unique(config.grid_distance_table).astype(np.float32))  # (J,)
    pts = pos_ned[..., None, None, :] + d[:, None, None] * u[..., None, :, :]  # (..., J, K, 2)
    pts = xp.reshape(pts, pts.shape[:-3] + (-1, 2))
    diff = pts[..., :, None, :] - obstacles_ned[..., None, :, :]  # (..., P, N, 2)
    r = radii_m + grid.const_like(config.safety_radius_m, radii_m)
    inside = xp.sum(diff * diff, axis=-1) <= (r * r)[..., None, :]
    return xp.any(inside, axis=-2) & (radii_m > 0)


def boundary_rays(config: CorridorConfig, pos_ned, heading_rad):
    """o3: q rays, distance to the workspace boundary / ray_max, clipped to [0, 1]
    (0 once the vehicle is outside the workspace)."""
    xp = namespace(pos_ned, heading_rad)
    u = grid.rotated_directions(xp, heading_rad, config.ray_angles_rad)
    return _boundary_rays_u(config, xp, pos_ned, u)


def _boundary_rays_u(config, xp, pos_ned, u, inside=None):
    """:func:`boundary_rays` along the rays' unit vectors ``u`` ``(..., q, 2)``; ``inside``
    as :func:`observe` takes it."""
    d = grid.ray_convex_exit_u(xp, pos_ned, u, config.workspace, inside)
    # The exit distance is >= 0 (0 outside), so only the upper end needs clipping.
    return xp.minimum(d / grid.const_like(config.ray_max_m, d), grid.const_like(1.0, d))


def path_field(config: CorridorConfig, obstacles_ned, radii_m):
    """The layout's cost-to-go field ``(H, W)`` (:func:`grid.path_field` on the grid of
    ``config.path_field_resolution_m``): the geodesic distance to the gate around the
    obstacles inflated by the safety radius. Computed once per layout (an env's reset, a
    mission's start). NumPy or jax.numpy, picked from the obstacles."""
    if not config.path_field_resolution_m > 0:
        raise ValueError("path_field needs config.path_field_resolution_m > 0")
    return grid.path_field(
        config.workspace,
        config.gate,
        obstacles_ned,
        radii_m + grid.const_like(config.safety_radius_m, radii_m),
        config.path_field_resolution_m,
        config.path_field_iterations,
        config.path_field_clearance_m,
        PATH_FIELD_CLEARANCE_GAIN,
    )


def layout_field(config: CorridorConfig, obstacles_ned, radii_m) -> np.ndarray:
    """:func:`path_field` of a NumPy layout, remembered for the last few layouts (by value):
    what a NumPy caller that observes one mission decision by decision (the vehicle, the
    twin) computes once."""
    o = np.ascontiguousarray(obstacles_ned, np.float32)
    r = np.ascontiguousarray(radii_m, np.float32)
    return _layout_field(config, o.shape, o.tobytes(), r.tobytes())


@functools.lru_cache(maxsize=8)
def _layout_field(config, shape, obstacles, radii):
    o = np.frombuffer(obstacles, np.float32).reshape(shape)
    field = path_field(config, o, np.frombuffer(radii, np.float32))
    field.setflags(write=False)
    return field


def path_cues(
    config: CorridorConfig, pos_ned, heading_rad, field, obstacles_ned=None, radii_m=None
):
    """For each action, the cost-to-go it gains in one step (the move of :func:`move`
    without drift), in steps: ``(field(pos) - field(pos + step u_a)) / step``, clipped to
    [-1, 1]; ``(..., A)``. 1: the action goes straight down the geodesic to the gate; -1:
    it goes back, or into a blocked cell. ``field`` the layout's :func:`path_field` (or a
    :class:`grid.PooledField` that reads it from a table). On a costmap
    (``config.path_field_clearance_m`` > 0) a metre costs up to ``1 + gain``, so the drop
    is divided by ``step * (1 + gain)`` instead: 1 is still the most a step can gain.
    With ``config.path_cues_check_moves`` the field is read over free corners only, and an
    action whose step :func:`classify` would end as a collision or an exit reads -1
    (``obstacles_ned`` ``(N, 2)`` and the true ``radii_m`` ``(N,)`` then needed)."""
    xp = namespace(pos_ned, heading_rad)
    u = grid.rotated_directions(xp, heading_rad, config.action_angles_rad)  # (A, 2)
    step = config.step_length_m
    res, free = config.path_field_resolution_m, config.path_cues_check_moves
    end = pos_ned + step * u  # (A, 2): each action's step
    here = grid.path_field_at(field, pos_ned, config.workspace, res, free)
    ahead = grid.path_field_at(field, end, config.workspace, res, free)
    scale = step * (1.0 + PATH_FIELD_CLEARANCE_GAIN if config.path_field_clearance_m > 0 else 1.0)
    cues = xp.clip((here - ahead) / scale, -1.0, 1.0)
    if not config.path_cues_check_moves:
        return cues
    if obstacles_ned is None or radii_m is None:
        raise ValueError("path_cues_check_moves needs the layout's obstacles_ned and radii_m")
    out = classify(config, pos_ned, end, obstacles_ned, radii_m)
    return xp.where((out == COLLISION) | (out == OUT_OF_AREA), const_like(-1.0, cues), cues)


def observe(
    config: CorridorConfig,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    inside=None,
    field=None,
    pos_std_m=None,
    sonar_map=None,
):
    """The full observation ``o = [o1, o2, o3]`` (and ``o4``, the path cues, when
    ``config.path_field_resolution_m`` > 0) as float32 ``(..., observation_size)``.

    ``pos_ned`` ``(..., 2)``, ``heading_rad`` ``(...)``, ``obstacles_ned`` ``(..., N, 2)``,
    ``radii_m`` ``(..., N)`` (true radii: the safety radius is added here). ``inside``
    ``(...)`` bool, optional: whether ``pos_ned`` is inside the workspace as
    :func:`classify` decides it (``grid.point_in_convex_polygon``), for a caller that knows
    it already (a step whose outcome is ``RUNNING`` ended inside); the boundary rays read 0
    outside. ``None`` (the default) computes it. ``field``: the layout's
    :func:`path_field`, for the path cues of one vehicle (NumPy callers may omit it:
    :func:`layout_field` computes and remembers it; JAX callers must pass it).
    ``pos_std_m`` ``(...)``: the estimate's 1-sigma position uncertainty, observed when
    ``config.observe_pos_std`` (required then; 0 for the truth), ignored otherwise.
    ``sonar_map`` ``(H, W)``: the log-odds map built from the sonar (required when
    ``config.sonar_range_m`` > 0: the grid reads it instead of the obstacles, which are then
    ignored; :func:`jaxrov.sonar.Geometry.empty_map` before the first ping).
    """
    sigma_in = [pos_std_m] if config.observe_pos_std and pos_std_m is not None else []
    xp = namespace(pos_ned, heading_rad, obstacles_ned, radii_m, *sigma_in)
    pos_ned = xp.asarray(pos_ned, dtype=np.float32)
    heading_rad = xp.asarray(heading_rad, dtype=np.float32)[()]  # one vehicle: a scalar
    o1 = goal_cues(config, pos_ned, heading_rad)
    # The grid directions and the boundary rays rotated by the heading in one go (the same
    # values as rotating each set on its own), then split.
    u = grid.rotated_directions(xp, heading_rad, config._observation_directions)
    k = len(config.grid_directions_rad)
    geom = config.sonar
    if geom is not None:
        if sonar_map is None or pos_ned.ndim != 1:
            raise ValueError(
                "this config senses the obstacles with the sonar: pass sonar_map= (the "
                "vehicle's log-odds map, sonar.Geometry.empty_map() before the first ping), "
                "one vehicle at a time"
            )
        o2 = sonar.map_grid(geom, sonar_map, pos_ned, u[:k, :], config.grid_distance_table)
        o2 = o2.astype(np.float32)
    else:
        o2 = _occupancy_u(
            config,
            xp,
            pos_ned,
            u[..., :k, :],
            xp.asarray(obstacles_ned, dtype=np.float32),
            xp.asarray(radii_m, dtype=np.float32),
        )
    o3 = _boundary_rays_u(config, xp, pos_ned, u[..., k:, :], inside)
    lead = o1.shape[:-1]
    parts = [o1, xp.reshape(o2, lead + (-1,)), o3]
    if config.path_field_resolution_m > 0:
        if pos_ned.ndim != 1:
            raise ValueError(
                "the path cues are observed one vehicle at a time (vmap over vehicles): got "
                f"positions of shape {pos_ned.shape}"
            )
        if field is None:
            if xp is not grid.fast_numpy:  # a field per step would be a silent slowdown
                raise ValueError(
                    "this config observes the cost-to-go field: pass the layout's "
                    "field= (task.path_field, once per layout)"
                )
            field = layout_field(config, obstacles_ned, radii_m)
        cues = path_cues(config, pos_ned, heading_rad, field, obstacles_ned, radii_m)
        parts.append(cues.astype(np.float32))
    if config.observe_pos_std:
        if pos_std_m is None:
            raise ValueError(
                "this config observes the estimate's uncertainty: pass pos_std_m (the "
                "filter's 1-sigma position error per axis, metres; 0 for the true pose)"
            )
        sigma = xp.asarray(pos_std_m, dtype=np.float32) / np.float32(POS_STD_SCALE_M)
        parts.append(xp.clip(xp.broadcast_to(sigma, lead), 0.0, 1.0)[..., None])
    out = xp.concatenate(parts, axis=-1)
    return out if out.dtype == np.float32 else out.astype(np.float32)


# ---- dynamics, outcome, reward (sections "Action Space", "Reward Shaping") --------------
def move(
    config: CorridorConfig,
    pos_ned,
    heading_rad,
    heading_change_rad,
    current_ned_mps=None,
    heading_noise_rad=None,
):
    """Apply a heading change, then advance one step: ``theta' = theta + dtheta (wrapped)``,
    ``x' = x + step (cos theta', sin theta')`` plus the drift of the current over one
    decision period. Returns ``(pos', heading')``."""
    heading = heading_rad + heading_change_rad
    if heading_noise_rad is not None:
        heading = heading + heading_noise_rad
    heading = grid.wrap_angle(heading)
    u = grid.unit_vectors(heading)
    pos = pos_ned + grid.const_like(config.step_length_m, u) * u
    if current_ned_mps is not None:
        pos = pos + config.decision_period_s * current_ned_mps
    return pos, heading


#: The largest crab angle course keeping steers, as the sine of its angle to the course: a
#: cross-current faster than this share of the vehicle's speed is fought at this angle.
MAX_CRAB_SINE = 0.8


def keep_course(course_rad, drift_ned_mps, speed_mps):
    """The heading that makes good ``course_rad`` over ground against a drift velocity
    ``drift_ned_mps`` ``(..., 2)`` NED m/s at water speed ``speed_mps``: the vehicle crabs
    into the cross-current, ``h = c - asin(d_perp / s)``, where ``d_perp`` is the drift's
    component to starboard of the course (clipped to :data:`MAX_CRAB_SINE`), so
    ``s (cos h, sin h) + d`` points along the course; the along-course component changes the
    speed made good, not the direction. What the environment (``course_keeping``) and the
    vehicle steer with the filter's drift estimate. NumPy or traced; returns ``(...)``."""
    xp = namespace(course_rad, drift_ned_mps)
    d = xp.asarray(drift_ned_mps, dtype=np.float32)
    c = xp.asarray(course_rad, dtype=np.float32)
    cross = xp.cos(c) * d[..., 1] - xp.sin(c) * d[..., 0]
    sine = xp.clip(cross / np.float32(speed_mps), -MAX_CRAB_SINE, MAX_CRAB_SINE)
    return grid.wrap_angle(c - xp.arcsin(sine)).astype(np.float32)


def classify(config: CorridorConfig, prev_pos_ned, pos_ned, obstacles_ned, radii_m):
    """Outcome code of the move ``prev -> pos`` (``RUNNING`` if the episode goes on).

    Collision (the swept segment touches an obstacle inflated by the safety radius) takes
    precedence, then success (the segment crosses the exit gate), then leaving the
    workspace (the vehicle's centre outside the quadrilateral)."""
    xp = namespace(prev_pos_ned, pos_ned, obstacles_ned)
    # The three tests of grid.segment_circle_hit, grid.segments_intersect and
    # grid.point_in_convex_polygon, on the end points' components taken once.
    (sx, sy), (ex, ey) = grid.xy_components(prev_pos_ned), grid.xy_components(pos_ned)
    radii = radii_m + const_like(config.safety_radius_m, radii_m)
    hit = grid.segment_circle_hit_xy(xp, sx, sy, ex, ey, obstacles_ned, radii)
    through_gate = grid.segments_intersect_xy(xp, sx, sy, ex, ey, *config._gate_xy)
    inside = grid.inside_convex_xy(xp, ex, ey, config.workspace)
    return xp.where(
        hit, COLLISION, xp.where(through_gate, SUCCESS, xp.where(inside, RUNNING, OUT_OF_AREA))
    )


def obstacle_clearance(config: CorridorConfig, pos_ned, obstacles_ned, radii_m):
    """Metres from ``pos_ned`` ``(..., 2)`` to the nearest obstacle inflated by the safety
    radius (negative inside one; large with no obstacles): what the near-miss penalty reads."""
    return grid.circle_clearance(
        pos_ned, obstacles_ned, radii_m + const_like(config.safety_radius_m, radii_m)
    )


def progress(config: CorridorConfig, pos_ned):
    """Normalised corridor progress ``p in [0, 1]``."""
    return grid.corridor_progress(pos_ned, *config._side_corners)


def reward(config: CorridorConfig, p_prev, p_new, milestones_done, outcome, clearance_m=None):
    """The paper's shaped reward (section "Reward Shaping", "Final Instantaneous Reward").

    ``b_prog * p_t`` plus the bonus of each milestone crossed by this step
    (``p_prev < m <= p_t``, each paid at most once) when ``p`` increased, else 0;
    ``B_fail`` on collision or leaving the area; ``B_succ`` at the gate. Terminal rewards
    replace the progress term. ``milestones_done`` ``(..., M)`` bool. With
    ``config.near_miss_penalty`` > 0, ``clearance_m`` (...) is the new position's clearance to
    the nearest inflated obstacle (:func:`obstacle_clearance`), and a running step pays the
    near-miss penalty (see :class:`CorridorConfig`).
    Returns ``(reward (...), milestones_done')``.
    """
    xp = namespace(p_prev, p_new, milestones_done, *([] if clearance_m is None else [clearance_m]))
    m, bonus = config._milestone_arrays
    # Paid when crossed (p_prev < m <= p_new, so p advanced), once: a start beyond a
    # milestone does not pay it on the first forward step.
    crossed = (grid.as_column(xp, p_prev) < m) & (grid.as_column(xp, p_new) >= m)
    newly = crossed > milestones_done  # crossed, not paid before
    r_prog = xp.where(
        p_new > p_prev,
        config.b_prog * p_new + xp.sum(newly * bonus, axis=-1),
        const_like(0.0, p_new),
    )
    if config.near_miss_penalty > 0:
        if clearance_m is None:
            raise ValueError(
                "this config pays a near-miss penalty: pass clearance_m "
                "(task.obstacle_clearance of the new position, on the true pose)"
            )
        closeness = xp.clip(1.0 - clearance_m / config.near_miss_m, 0.0, 1.0)
        r_prog = r_prog - const_like(config.near_miss_penalty, r_prog) * closeness
    r = xp.where(
        outcome == SUCCESS,
        const_like(config.b_succ, r_prog),
        xp.where(
            (outcome == COLLISION) | (outcome == OUT_OF_AREA),
            const_like(config.b_fail, r_prog),
            r_prog,
        ),
    )
    return (r if r.dtype == np.float32 else r.astype(np.float32)), milestones_done | newly


def move_reward(
    config: CorridorConfig, p_prev, p_new, milestones_done, outcome, pos_ned, obstacles_ned, radii_m
):
    """:func:`reward` of a move that ends at ``pos_ned`` (the TRUE pose): the clearance the
    near-miss penalty reads (:func:`obstacle_clearance`) is computed only when the config pays
    it. What the JAX and the NumPy environment call."""
    clearance = None
    if config.near_miss_penalty > 0:
        clearance = obstacle_clearance(config, pos_ned, obstacles_ned, radii_m)
    return reward(config, p_prev, p_new, milestones_done, outcome, clearance)
