"""Mission files: the site, the virtual obstacles and the limits of one deployment.

A mission is a JSON object (an example ships as ``jaxrov/deploy/missions/example.json``)::

    {
      "name": "harbour-example",
      "workspace_ned": [[0, 0], [0, 20], [25, 20], [25, 0]],   # 4 corners, local NED metres
      "entry_side": 0,                 # side k = corner k -> k+1; the exit side is k+2
      "gate_width_m": 8.0,             # gate centred on the exit side
      "obstacles": [{"ned": [9, 7], "radius_m": 1.2}, ...],    # virtual obstacles
      "depth_m": 2.0,                  # target depth (positive down); null: keep depth
      "speed_mps": 0.5, "decision_period_s": 2.0,
      "safety_radius_m": 0.5,          # must equal the policy's (it shapes the observation)
      "geofence": {"margin_m": 2.0, "obstacle_stop_m": 0.5},
      "timeouts": {"telemetry_stale_s": 1.0, "heartbeat_lost_s": 3.0, ...},
      "setpoint_rate_hz": 10, "telemetry_rate_hz": 10,
      "max_vehicle_speed_mps": 1.5, "jump_tolerance_m": 1.0,
      "sim": {"start_ned": [1, 10], "start_heading_deg": 0,   # only for the simulated vehicle;
              "obstacles": [...]},     # physical ones it does not know: its sonar must find them
      "estimator": {"fix_std_m": 0.3, "update_period_s": 2.0}, # optional, see deploy.estimate
      "site_transform": {"axes": "EUS", "scale": 1.0, "yaw_deg": 0.0,  # optional: the 3D
                         "offset_ned": [12.5, 10.0, 0.0]}     # twin's site model -> NED
    }

Local NED is the frame ArduSub reports in ``LOCAL_POSITION_NED`` (origin at its EKF origin);
survey the corners and obstacles in that frame. ``workspace_ned``, ``gate_width_m``,
``obstacles`` and ``depth_m`` are required (``"obstacles": []`` and ``"depth_m": null`` say
"none" explicitly). Every field is checked on load against hard bounds
(:data:`TIMEOUT_BOUNDS` and the others below: a mission may tighten a failsafe, never loosen
it), and a bad or malformed file (not UTF-8, huge integers, deep nesting, wrong types)
raises :class:`MissionError` naming the field, before anything is sent to a vehicle.

The task configuration the policy sees is the *policy's* :class:`~jaxrov.task.CorridorConfig`
with the mission's site substituted (:meth:`Mission.corridor_config`);
:func:`check_policy_compatible` refuses a mission whose observation or action space would
differ from the one the policy was trained on.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import math
import os

import numpy as np

from jaxrov import grid
from jaxrov.deploy.estimate import mission_block
from jaxrov.deploy.site import SiteError, transform_from_dict
from jaxrov.task import CorridorConfig

EXAMPLE_MISSION = "example.json"
MAX_MISSION_BYTES = 1 << 20


class MissionError(ValueError):
    """A mission file that cannot be flown: unreadable, invalid or incompatible."""


@dataclasses.dataclass(frozen=True)
class Timeouts:
    """Watchdog limits, seconds (mission time; see ``time_scale`` in :mod:`jaxrov.deploy.run`).

    telemetry_stale_s: position/attitude older than this -> zero velocity and hold.
    heartbeat_lost_s: no vehicle HEARTBEAT for this long -> stop and exit.
    hold_max_s: holding (stale or implausible telemetry) longer than this -> stop and exit.
    heartbeat_wait_s: wait this long for the first vehicle HEARTBEAT at start.
    command_s: wait this long for a COMMAND_ACK / mode / arming confirmation.
    arm_wait_s: without ``--arm``, wait this long for the pilot to arm the vehicle.
    max_duration_s: the whole crossing; past it -> stop and exit (mission timeout).
    fix_age_max_s: a position fix stamped more than this before the vehicle's clock (the
      ATTITUDE of the same moment) is not used: a USBL fix arrives 0.5-2 s after the pose
      it describes, and the estimator fuses it that late (a delayed-measurement update).
    """

    telemetry_stale_s: float = 1.0
    heartbeat_lost_s: float = 3.0
    hold_max_s: float = 30.0
    heartbeat_wait_s: float = 15.0
    command_s: float = 5.0
    arm_wait_s: float = 60.0
    max_duration_s: float = 400.0
    fix_age_max_s: float = 3.0


@dataclasses.dataclass(frozen=True)
class Mission:
    """A validated mission. Arrays are NED metres; see the module docstring for the file."""

    name: str
    workspace_ned: tuple  # ((n, e),) * 4, reordered so that side 0 is the entry side
    gate_width_m: float
    obstacles_ned: tuple  # ((n, e),) * N
    obstacle_radii_m: tuple  # (r,) * N, true radii
    depth_m: float | None
    speed_mps: float
    decision_period_s: float
    safety_radius_m: float
    geofence_margin_m: float
    obstacle_stop_m: float
    timeouts: Timeouts
    setpoint_rate_hz: float
    telemetry_rate_hz: float
    max_vehicle_speed_mps: float
    jump_tolerance_m: float
    depth_gain_per_s: float
    max_depth_rate_mps: float
    sim_start_ned: tuple | None
    sim_start_heading_rad: float | None
    source: str = "<dict>"
    #: the optional ``estimator`` block, validated (:func:`jaxrov.deploy.estimate.mission_block`)
    estimator: dict | None = None
    #: the optional ``site_transform``: the 3D twin's site model frame -> this mission's NED
    #: (:func:`jaxrov.deploy.site.transform_from_dict`), as a validated dict
    site_transform: dict | None = None
    #: the simulated water's own obstacles (``sim.obstacles``): physical, unknown to the
    #: vehicle, seen only by its sensors (the simulated Ping360) and by the simulator's truth
    sim_obstacles_ned: tuple = ()
    sim_obstacle_radii_m: tuple = ()

    @property
    def obstacles(self) -> np.ndarray:
        """``(N, 2)`` float32 obstacle centres, NED metres."""
        return np.asarray(self.obstacles_ned, np.float32).reshape(-1, 2)

    @property
    def radii(self) -> np.ndarray:
        """``(N,)`` float32 true obstacle radii, metres."""
        return np.asarray(self.obstacle_radii_m, np.float32).reshape(-1)

    @property
    def sim_obstacles(self) -> np.ndarray:
        """``(M, 2)`` float32: the simulated water's physical obstacles (``sim.obstacles``)."""
        return np.asarray(self.sim_obstacles_ned, np.float32).reshape(-1, 2)

    @property
    def sim_radii(self) -> np.ndarray:
        return np.asarray(self.sim_obstacle_radii_m, np.float32).reshape(-1)

    @property
    def workspace(self) -> np.ndarray:
        return np.asarray(self.workspace_ned, np.float64)

    def corridor_config(self, base: CorridorConfig) -> CorridorConfig:
        """``base`` (the policy's training configuration) with this mission's site: the
        workspace, gate, obstacle count, speed and decision period. Observation layout,
        action angles and the safety radius stay the policy's."""
        try:
            return dataclasses.replace(
                base.without_noise_knobs(),
                workspace_ned=self.workspace_ned,
                gate_width_m=self.gate_width_m,
                n_obstacles=0,  # obstacles are given, not sampled: skip the sampler checks
                speed_mps=self.speed_mps,
                decision_period_s=self.decision_period_s,
            )
        except ValueError as e:
            raise MissionError(
                f"{self.source}: the mission's site is not a valid task ({e})"
            ) from e

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return json.loads(json.dumps(d))


_REQUIRED = object()


def _num(d, key, default, *, lo=None, hi=None, lo_open=False, allow_none=False, where=""):
    if default is _REQUIRED and key not in d:
        raise MissionError(f"{where}{key} is required")
    v = d.get(key, default)
    if v is None and allow_none:
        return None
    try:
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    except OverflowError:  # an integer too large for a float
        ok = False
    if not ok:
        shown = repr(v) if not isinstance(v, int) else f"an integer of {len(str(abs(v)))} digits"
        raise MissionError(f"{where}{key} must be a finite number, got {shown[:80]}")
    v = float(v)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise MissionError(f"{where}{key} must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise MissionError(f"{where}{key} must be <= {hi}, got {v}")
    return v


_TOP_KEYS = {
    "name",
    "workspace_ned",
    "entry_side",
    "exit_side",
    "gate_width_m",
    "obstacles",
    "depth_m",
    "speed_mps",
    "decision_period_s",
    "safety_radius_m",
    "geofence",
    "timeouts",
    "setpoint_rate_hz",
    "telemetry_rate_hz",
    "max_vehicle_speed_mps",
    "jump_tolerance_m",
    "depth_gain_per_s",
    "max_depth_rate_mps",
    "sim",
    "estimator",
    "site_transform",
    "comment",
}


#: Hard bounds on the limits a mission may set: ``(lo, hi)``, seconds / Hz / m / m/s. A
#: mission can tighten a failsafe, never loosen it past these (docs/deployment.md).
TIMEOUT_BOUNDS = {
    # the loop keeps re-sending the last setpoint while telemetry is fresh, so ArduSub's own
    # 3 s guided-velocity timeout never fires: 2 s of dead reckoning is one 1 m step at 0.5 m/s
    "telemetry_stale_s": (0.1, 2.0),
    # after this we stop commanding; ArduSub's GCS failsafe (FS_GCS_TIMEOUT, 5 s default)
    # covers the other direction (our heartbeats lost)
    "heartbeat_lost_s": (0.5, 10.0),
    "hold_max_s": (1.0, 120.0),
    "heartbeat_wait_s": (1.0, 300.0),
    "command_s": (0.5, 30.0),
    "arm_wait_s": (1.0, 600.0),
    "max_duration_s": (1.0, 3600.0),
    # one 2 s decision and a margin: the estimator's delayed update reaches back one decision
    "fix_age_max_s": (0.1, 5.0),
}
#: (lo, hi) of the other limits: below 5 Hz ArduSub's 3 s guided-velocity timeout is too
#: close; above 50 Hz the setpoints flood a radio link for nothing.
SETPOINT_RATE_BOUNDS_HZ = (5.0, 50.0)
TELEMETRY_RATE_MAX_HZ = 50.0
MAX_DEPTH_M = 300.0  # a BlueROV2's rated depth
REQUIRED_FIELDS = ("workspace_ned", "gate_width_m", "obstacles", "depth_m")


def _obstacles(items, where: str) -> tuple[list, list]:
    """``(centres, radii)`` of a list of ``{"ned": [n, e], "radius_m": r}``, checked."""
    if not isinstance(items, list):
        raise MissionError(f"{where} must be a list of {{'ned': [n, e], 'radius_m': r}}")
    centres, radii = [], []
    for i, ob in enumerate(items):
        if not isinstance(ob, dict) or set(ob) - {"ned", "radius_m", "comment"} or "ned" not in ob:
            raise MissionError(
                f"{where}[{i}] must be {{'ned': [north, east], 'radius_m': r}}, got {ob!r}"
            )
        c = np.asarray(ob["ned"], dtype=np.float64) if isinstance(ob["ned"], list) else None
        if c is None or c.shape != (2,) or not np.all(np.isfinite(c)):
            raise MissionError(f"{where}[{i}].ned must be [north, east] metres, got {ob['ned']!r}")
        r = _num(ob, "radius_m", None, lo=0.0, lo_open=True, where=f"{where}[{i}].")
        centres.append(tuple(float(x) for x in c))
        radii.append(r)
    return centres, radii


def mission_from_dict(d: dict, source: str = "<dict>") -> Mission:
    """Validate a mission dictionary (the parsed JSON). Raises :class:`MissionError`,
    naming the field, for every malformed or out-of-bounds value."""
    try:
        return _mission_from_dict(d, source)
    except MissionError:
        raise
    except (TypeError, ValueError, OverflowError, RecursionError, KeyError, IndexError) as e:
        raise MissionError(f"{source}: malformed mission ({type(e).__name__}: {e})") from e


def _mission_from_dict(d: dict, source: str) -> Mission:
    w = f"{source}: "
    if not isinstance(d, dict):
        raise MissionError(f"{w}a mission must be a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - _TOP_KEYS)
    if unknown:
        raise MissionError(f"{w}unknown mission field(s) {unknown}; known: {sorted(_TOP_KEYS)}")
    missing = [k for k in REQUIRED_FIELDS if k not in d]
    if missing:
        raise MissionError(
            f"{w}required field(s) missing: {missing} (workspace_ned: 4 corners [north, east] "
            "m; gate_width_m; obstacles: a list, [] for none; depth_m: metres, null to keep "
            "the current depth)"
        )
    try:
        ws = grid.validate_convex_quadrilateral(d["workspace_ned"])
    except (ValueError, TypeError) as e:
        raise MissionError(f"{w}workspace_ned: {e}") from e
    entry = d.get("entry_side", 0)
    if isinstance(entry, bool) or not isinstance(entry, int) or not 0 <= entry <= 3:
        raise MissionError(
            f"{w}entry_side must be a side index 0..3 (side k = corner k -> k+1), got {entry!r}"
        )
    exit_side = d.get("exit_side", (entry + 2) % 4)
    if exit_side != (entry + 2) % 4:
        raise MissionError(
            f"{w}exit_side must be the side opposite the entry side "
            f"({(entry + 2) % 4} for entry_side {entry}), got {exit_side!r}"
        )
    ws = np.roll(ws, -entry, axis=0)  # the task's convention: side 0 entry, side 2 exit

    centres, radii = _obstacles(d.get("obstacles", []), f"{w}obstacles")

    geo = d.get("geofence", {})
    tmo = d.get("timeouts", {})
    for name, sub, cls_keys in (
        ("geofence", geo, {"margin_m", "obstacle_stop_m"}),
        ("timeouts", tmo, {f.name for f in dataclasses.fields(Timeouts)}),
    ):
        if not isinstance(sub, dict):
            raise MissionError(f"{w}{name} must be an object")
        bad = sorted(set(sub) - cls_keys - {"comment"})
        if bad:
            raise MissionError(f"{w}unknown {name} field(s) {bad}; known: {sorted(cls_keys)}")
    safety_radius = _num(d, "safety_radius_m", 0.5, lo=0.0, hi=5.0, where=w)
    timeouts = Timeouts(
        **{
            f.name: _num(
                tmo,
                f.name,
                f.default,
                lo=TIMEOUT_BOUNDS[f.name][0],
                hi=TIMEOUT_BOUNDS[f.name][1],
                where=f"{w}timeouts.",
            )
            for f in dataclasses.fields(Timeouts)
        }
    )
    if timeouts.telemetry_stale_s >= timeouts.heartbeat_lost_s:
        raise MissionError(
            f"{w}timeouts.telemetry_stale_s ({timeouts.telemetry_stale_s}) must be "
            f"shorter than heartbeat_lost_s ({timeouts.heartbeat_lost_s})"
        )
    setpoint_rate = _num(
        d, "setpoint_rate_hz", 10.0, lo=0.0, lo_open=True, hi=SETPOINT_RATE_BOUNDS_HZ[1], where=w
    )
    if setpoint_rate < SETPOINT_RATE_BOUNDS_HZ[0]:
        raise MissionError(
            f"{w}setpoint_rate_hz must be >= 5 (ArduSub drops a guided velocity "
            f"after 3 s without a setpoint; we re-send well inside that), got "
            f"{setpoint_rate}"
        )
    telemetry_rate = _num(
        d, "telemetry_rate_hz", 10.0, lo=0.0, lo_open=True, hi=TELEMETRY_RATE_MAX_HZ, where=w
    )
    if 1.0 / telemetry_rate >= timeouts.telemetry_stale_s:
        raise MissionError(
            f"{w}telemetry_rate_hz {telemetry_rate} is too slow for "
            f"timeouts.telemetry_stale_s {timeouts.telemetry_stale_s}: every "
            "sample would already be stale"
        )
    sim = d.get("sim", {})
    if not isinstance(sim, dict) or set(sim) - {
        "start_ned",
        "start_heading_deg",
        "obstacles",
        "comment",
    }:
        raise MissionError(
            f"{w}sim must be {{'start_ned': [n, e], 'start_heading_deg': deg, 'obstacles': [...]}}"
        )
    sim_centres, sim_radii = _obstacles(sim.get("obstacles", []), f"{w}sim.obstacles")
    start = sim.get("start_ned")
    if start is not None:
        s = np.asarray(start, dtype=np.float64)
        if s.shape != (2,) or not np.all(np.isfinite(s)):
            raise MissionError(f"{w}sim.start_ned must be [north, east] metres, got {start!r}")
        start = (float(s[0]), float(s[1]))
    heading = _num(sim, "start_heading_deg", None, allow_none=True, where=f"{w}sim.")
    est = None
    if "estimator" in d:
        try:
            est = mission_block(d["estimator"], f"{w}estimator")
        except ValueError as e:
            raise MissionError(str(e)) from e
    site_transform = None
    if "site_transform" in d:
        try:
            site_transform = transform_from_dict(d["site_transform"], "site_transform").as_dict()
        except SiteError as e:
            raise MissionError(f"{w}{e}") from e
    name = d.get("name", os.path.splitext(os.path.basename(source))[0])
    if not isinstance(name, str):
        raise MissionError(f"{w}name must be a string")
    m = Mission(
        name=name,
        workspace_ned=tuple(tuple(float(c) for c in p) for p in ws),
        gate_width_m=_num(d, "gate_width_m", _REQUIRED, lo=0.0, lo_open=True, where=w),
        obstacles_ned=tuple(centres),
        obstacle_radii_m=tuple(radii),
        depth_m=_num(d, "depth_m", _REQUIRED, lo=0.0, hi=MAX_DEPTH_M, allow_none=True, where=w),
        speed_mps=_num(d, "speed_mps", 0.5, lo=0.0, lo_open=True, hi=3.0, where=w),
        decision_period_s=_num(d, "decision_period_s", 2.0, lo=0.0, lo_open=True, hi=60.0, where=w),
        safety_radius_m=safety_radius,
        geofence_margin_m=_num(geo, "margin_m", 2.0, lo=0.0, hi=10.0, where=f"{w}geofence."),
        obstacle_stop_m=_num(
            geo, "obstacle_stop_m", safety_radius, lo=0.0, hi=10.0, where=f"{w}geofence."
        ),
        timeouts=timeouts,
        setpoint_rate_hz=setpoint_rate,
        telemetry_rate_hz=telemetry_rate,
        max_vehicle_speed_mps=_num(
            d, "max_vehicle_speed_mps", 1.5, lo=0.0, lo_open=True, hi=3.0, where=w
        ),
        jump_tolerance_m=_num(d, "jump_tolerance_m", 1.0, lo=0.0, hi=10.0, where=w),
        depth_gain_per_s=_num(d, "depth_gain_per_s", 0.5, lo=0.0, hi=5.0, where=w),
        max_depth_rate_mps=_num(d, "max_depth_rate_mps", 0.2, lo=0.0, hi=1.0, where=w),
        sim_start_ned=start,
        sim_start_heading_rad=None if heading is None else math.radians(heading),
        sim_obstacles_ned=tuple(sim_centres),
        sim_obstacle_radii_m=tuple(sim_radii),
        source=source,
        estimator=est,
        site_transform=site_transform,
    )
    if m.speed_mps > m.max_vehicle_speed_mps:
        raise MissionError(
            f"{w}speed_mps {m.speed_mps} exceeds max_vehicle_speed_mps {m.max_vehicle_speed_mps}"
        )
    exit_len = float(np.linalg.norm(ws[3] - ws[2]))
    if m.gate_width_m > exit_len + 1e-9:
        raise MissionError(
            f"{w}gate_width_m {m.gate_width_m} exceeds the exit side length {exit_len:.2f} m"
        )
    return m


def load_mission(path: str | os.PathLike | None = None) -> Mission:
    """Load and validate a mission file; ``None`` loads the bundled example."""
    if path is None:
        res = importlib.resources.files("jaxrov.deploy").joinpath("missions", EXAMPLE_MISSION)
        text, source = res.read_text(), f"<bundled {EXAMPLE_MISSION}>"
    else:
        source = os.fspath(path)
        if not os.path.isfile(source):
            raise MissionError(f"mission file not found: {source}")
        size = os.path.getsize(source)
        if size > MAX_MISSION_BYTES:
            raise MissionError(
                f"{source} is {size} bytes; a mission file is at most {MAX_MISSION_BYTES}"
            )
        try:
            with open(source, "rb") as f:
                text = f.read().decode("utf-8")
        except UnicodeDecodeError as e:
            raise MissionError(f"{source} is not UTF-8 text ({e})") from e
        except OSError as e:
            raise MissionError(f"{source} cannot be read ({e})") from e
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise MissionError(f"{source} is not valid JSON ({e})") from e
    except RecursionError as e:
        raise MissionError(f"{source} is nested too deeply to be a mission") from e
    except ValueError as e:  # e.g. an integer with more digits than Python converts
        raise MissionError(f"{source} is not a valid mission JSON ({e})") from e
    return mission_from_dict(d, source)


#: Observation/action keys of :meth:`CorridorConfig.observation_spec` that must agree.
_SPEC_KEYS = (
    "observation_size",
    "num_actions",
    "action_angles_rad",
    "grid_distances_m",
    "grid_directions_rad",
    "grid_speed_scales",
    "ray_angles_rad",
    "ray_max_m",
    "safety_radius_m",
    "path_field_resolution_m",
    "path_field_clearance_m",
    "path_cues_check_moves",
    "observe_pos_std",
    "course_keeping",
    "layout",
)


def check_policy_compatible(mission: Mission, policy) -> CorridorConfig:
    """The task configuration to fly ``policy`` on ``mission``, or :class:`MissionError`.

    Refuses when the observation the mission would produce differs in layout from the one
    in the policy file's ``spec`` (sizes, grid, rays, action angles), when the mission's
    safety radius differs from the policy's (it inflates the obstacles in the observation),
    or when the mission's step length (speed x decision period) differs from training by
    more than 5 % (the grid's detection distances are counted in steps)."""
    base = policy.config
    config = mission.corridor_config(base)
    spec = config.observation_spec()
    pspec = getattr(policy, "spec", None) or base.observation_spec()
    for k in _SPEC_KEYS:
        a, b = spec.get(k), pspec.get(k)
        if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
            same = (
                b is not None
                and np.shape(a) == np.shape(b)
                and np.allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-6)
            )
        elif isinstance(a, float) or isinstance(b, float):
            same = b is not None and abs(float(a) - float(b)) < 1e-6
        else:
            same = a == b
        if not same:
            raise MissionError(
                f"policy and mission disagree on the observation: {k} is {b!r} "
                f"in the policy file but {a!r} for this mission"
            )
    if abs(mission.safety_radius_m - base.safety_radius_m) > 1e-6:
        raise MissionError(
            f"{mission.source}: safety_radius_m {mission.safety_radius_m} differs from the "
            f"policy's {base.safety_radius_m} m (it inflates obstacles in the observation); "
            "use geofence.obstacle_stop_m to stop further from obstacles instead"
        )
    if getattr(policy, "observation_size", config.observation_size) != config.observation_size:
        raise MissionError(
            f"policy takes {policy.observation_size} inputs, the mission's "
            f"observation has {config.observation_size}"
        )
    if getattr(policy, "num_actions", config.num_actions) != config.num_actions:
        raise MissionError(
            f"policy has {policy.num_actions} actions, expected {config.num_actions}"
        )
    step, step0 = config.step_length_m, base.step_length_m
    if abs(step - step0) > 0.05 * step0:
        raise MissionError(
            f"{mission.source}: step length {mission.speed_mps} m/s x "
            f"{mission.decision_period_s} s = {step:.3f} m, but the policy was trained with "
            f"{base.speed_mps} m/s x {base.decision_period_s} s = {step0:.3f} m steps"
        )
    return config


def sim_start(mission: Mission, offset_m: float = 1.0) -> tuple[tuple, float]:
    """Start of the simulated vehicle: the mission's ``sim`` entry, else ``offset_m`` inside
    the middle of the entry side, heading along the inward normal (towards the exit side).
    Returns ``((north, east), heading_rad)``."""
    ws = mission.workspace
    a, b = ws[0], ws[1]
    n = grid.inward_normal(a, b, ws)
    start = mission.sim_start_ned
    if start is None:
        p = 0.5 * (a + b) + offset_m * n
        start = (float(p[0]), float(p[1]))
    heading = mission.sim_start_heading_rad
    if heading is None:
        heading = float(math.atan2(n[1], n[0]))
    return start, heading
