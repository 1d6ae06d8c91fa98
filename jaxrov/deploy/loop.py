"""The deployment loop: telemetry -> observation -> policy -> setpoint, under the failsafes.

One thread, one socket, no JAX. Per decision (every ``decision_period_s``, paper section
"Action Space"): the observation is :func:`jaxrov.task.observe` of the state estimate
(:mod:`jaxrov.deploy.estimate`: :mod:`jaxrov.estimator` fed with the accepted fixes and the
commanded motion; passthrough, the default, is the latest accepted position and heading
themselves) with the mission's virtual obstacles, exactly as in training; the
policy's heading change ``delta_theta`` gives the target heading ``theta + delta_theta``; the
setpoint is a velocity of ``speed_mps`` along it (local NED, so the vehicle tracks the same
straight 1 m step as the training kinematics, whatever its yaw lag) with yaw = the target
heading and a depth-hold vertical velocity. A policy trained with ``course_keeping``
turns a course over ground instead, and observes in its frame: the setpoint's heading crabs
into the filter's drift estimate (:func:`jaxrov.task.keep_course`), as the environment
steers. The setpoint is re-sent at ``setpoint_rate_hz``
between decisions. Every pass asks :class:`~jaxrov.deploy.safety.SafetyMonitor` what may be
sent. The vehicle stops and holds once its estimated track crosses the gate
(:func:`jaxrov.task.classify` says SUCCESS). Which position each rule uses: the
implausible-jump and staleness rules judge the raw fixes (in front of the filter); the
observation, the gate and the geofence / obstacle stops use the estimate, the latter two
with its 1-sigma counted against us (:meth:`~jaxrov.deploy.safety.SafetyMonitor.check_position`).

The policy decides only at its trained period: a hold (stale or implausible telemetry)
sends zero velocity and keeps the schedule, and a resume continues the current step's
command until the next scheduled decision, so there is never more than one decision per
``decision_period_s`` (within 5 % scheduling jitter). Every command passes one envelope
check before it is sent (:meth:`MissionRunner._send`): finite, horizontal speed at most
``speed_mps``, vertical at most ``max_depth_rate_mps``; anything else is sent as a stop.

One pass of :meth:`MissionRunner._fly` is a sequence of small named steps: ingest what the
link brought (:meth:`~MissionRunner._ingest`, a fix through
:meth:`~MissionRunner._ingest_fix`), check the gate, ask the safety monitor
(:meth:`~MissionRunner._verdict`), pick the command for that verdict
(:meth:`~MissionRunner._command_for`, which calls :meth:`~MissionRunner._decide` at the
trained period), then heartbeats, re-sends and the status record
(:meth:`~MissionRunner._keepalive`). :meth:`~MissionRunner._decide` applies the optional
``action_filter`` (e.g. a safety shield) between the policy and the command.

Every run writes a JSONL log (:class:`~jaxrov.deploy.log.MissionLog`, record kinds and
fields listed there), with a ``shadow`` record: the same policy on the same mission from the
same start in the training rules, the digital twin.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import time

import numpy as np

from jaxrov import grid, task
from jaxrov import sonar as S
from jaxrov.deploy.estimate import VehicleEstimator
from jaxrov.deploy.link import (
    GUIDED,
    MODE_NAMES,
    MSG_ATTITUDE,
    MSG_LOCAL_POSITION_NED,
    VehicleLink,
    mavlink,
)
from jaxrov.deploy.log import MissionLog, read_log
from jaxrov.deploy.safety import ExitCode, SafetyLimits, SafetyMonitor, Verdict
from jaxrov.frames import heading_to_mavlink_yaw, mavlink_yaw_to_heading

__all__ = [
    "Clock",
    "Decision",
    "LoopOptions",
    "MissionLog",
    "MissionRunner",
    "RunResult",
    "SetupError",
    "decide",
    "read_log",
    "shadow_run",
]

#: A decision may come this fraction of a period early (scheduling jitter), never earlier.
DECISION_JITTER = 0.05


class Clock:
    """Mission time in seconds: wall time since creation multiplied by ``time_scale``.

    ``time_scale`` > 1 runs every timer (decisions, rates, timeouts) faster in wall time;
    only for a simulated vehicle that runs on the same scale."""

    def __init__(self, time_scale: float = 1.0):
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.time_scale = float(time_scale)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.time_scale

    def to_wall(self, mission_s: float) -> float:
        return max(0.0, mission_s) / self.time_scale


@dataclasses.dataclass(frozen=True)
class Decision:
    """One decision. obs (D,) float32; action index; heading change and target, rad;
    the pose it was taken from (``pos_ned`` (2,), ``heading_rad``)."""

    obs: np.ndarray
    action: int
    probs: np.ndarray
    delta_theta_rad: float
    target_heading_rad: float
    compute_us: float
    pos_ned: np.ndarray | None = None
    heading_rad: float | None = None
    #: the estimate's 1-sigma position uncertainty per axis, metres (0: passthrough)
    pos_std_m: float = 0.0
    #: seconds from the estimate's time to the decision (passthrough: the fix's age; the
    #: filter's estimate is propagated to the decision: 0)
    estimate_age_s: float = 0.0
    #: the filter's drift-velocity estimate (2,) NED m/s and its 1-sigma per axis, for the
    #: shield (None: passthrough)
    drift_ned_mps: np.ndarray | None = None
    drift_std_mps: float = 0.0
    #: ``(centres (N, 2), radii (N,))`` the obstacles known at this decision, for the
    #: shield: with a sonar, the mission's virtual ones and the built map's blocked cells
    #: nearest the estimate (:func:`jaxrov.sonar.map_obstacles`, as the evaluation's
    #: ``+shield`` plans); None: the mission's obstacles
    known_obstacles: tuple | None = None


def decide(
    policy,
    config: task.CorridorConfig,
    obstacles_ned,
    radii_m,
    pos_ned,
    heading_rad,
    pos_std_m: float = 0.0,
    sonar_map=None,
) -> Decision:
    """Observation (same rules as training) + greedy policy action -> target heading.

    ``policy`` is anything with ``probs(obs)`` (a :class:`~jaxrov.export.NumpyPolicy`);
    ``pos_ned`` (2,), ``heading_rad`` scalar, ``obstacles_ned`` (N, 2), ``radii_m`` (N,);
    ``pos_std_m`` the estimate's 1-sigma (observed by a policy trained with
    ``observe_pos_std``; passthrough: 0); ``sonar_map`` the map the Ping360 built, for a
    policy whose grid reads it (:class:`~jaxrov.deploy.ping360.SonarMapper`)."""
    t0 = time.perf_counter()
    obs = task.observe(
        config,
        np.asarray(pos_ned, np.float32),
        np.float32(heading_rad),
        obstacles_ned,
        radii_m,
        pos_std_m=np.float32(pos_std_m),
        sonar_map=sonar_map,
    )
    probs = np.asarray(policy.probs(obs), np.float64)
    action = int(np.argmax(probs))
    dt_us = (time.perf_counter() - t0) * 1e6
    dtheta = float(config.action_angles_rad[action])
    target = float(grid.wrap_angle(float(heading_rad) + dtheta))
    return Decision(
        obs,
        action,
        probs,
        dtheta,
        target,
        dt_us,
        np.asarray(pos_ned),
        float(heading_rad),
        float(pos_std_m),
    )


def shadow_run(
    policy, config: task.CorridorConfig, obstacles_ned, radii_m, start_ned, start_heading_rad
) -> dict:
    """The digital twin: the same policy on the same mission from the same start, in the
    training rules (no current, no noise), with
    :class:`jaxrov.numpy_env.NumpyCorridorEnv` (NumPy, the rules of :mod:`jaxrov.task`).
    Returns ``{"engine", "trajectory_ned": [[n, e], ...], "headings_rad", "actions",
    "outcome", "episode_return"}``."""
    from jaxrov.numpy_env import NumpyCorridorEnv

    obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
    radii = np.asarray(radii_m, np.float32).reshape(-1)
    pos = np.asarray(start_ned, np.float32)[:2]
    heading = np.float32(start_heading_rad)
    traj, heads, actions = [pos.tolist()], [float(heading)], []
    env = NumpyCorridorEnv(dataclasses.replace(config, n_obstacles=len(radii)), seed=0)
    obs = env.reset(
        layout=dict(
            start_pos_ned=pos,
            start_heading_rad=heading,
            obstacles_ned=obstacles,
            obstacle_radii_m=radii,
            current_ned_mps=np.zeros(2, np.float32),
        )
    )
    info = {"outcome": task.TIMEOUT, "episode_return": 0.0}
    for _ in range(config.max_steps):
        a = int(np.argmax(policy.probs(obs)))
        obs, _, terminated, truncated, info = env.step(a)
        traj.append(np.asarray(env.pos_ned).tolist())
        heads.append(float(env.heading_rad))
        actions.append(a)
        if terminated or truncated:
            break
    return {
        "engine": "jaxrov.numpy_env",
        "trajectory_ned": traj,
        "headings_rad": heads,
        "actions": actions,
        "outcome": task.OUTCOME_NAMES[int(info["outcome"])],
        "episode_return": float(info["episode_return"]),
    }


@dataclasses.dataclass
class LoopOptions:
    """arm: send the arming command (else wait for the pilot to arm). dry_run: decide and log
    but send no mode change, arming or motion command. hold_at_gate_s: zero-velocity hold
    after the gate before exiting. log_telemetry: write every telemetry sample."""

    arm: bool = False
    dry_run: bool = False
    hold_at_gate_s: float = 2.0
    log_telemetry: bool = True
    verbose: bool = True


@dataclasses.dataclass
class RunResult:
    exit_code: ExitCode
    reason: str
    decisions: int
    log_path: str | None
    gate_reached: bool = False


class SetupError(Exception):
    def __init__(self, code: ExitCode, reason: str):
        super().__init__(reason)
        self.code, self.reason = code, reason


class MissionRunner:
    """Runs one mission over an open :class:`~jaxrov.deploy.link.VehicleLink`.

    ``config`` is the task configuration from
    :func:`~jaxrov.deploy.mission.check_policy_compatible`. ``action_filter``, if given, is
    called as ``action_filter(decision)`` with each :class:`Decision` and returns the action
    index to fly or None for "no safe action" (that step is flown as a zero-velocity hold).
    Call :meth:`run` once; :meth:`request_stop` may be called from a signal handler."""

    def __init__(
        self,
        link: VehicleLink,
        policy,
        mission,
        config: task.CorridorConfig,
        options: LoopOptions | None = None,
        clock: Clock | None = None,
        log: MissionLog | None = None,
        printer=print,
        action_filter=None,
        estimator: VehicleEstimator | None = None,
        sonar=None,
    ):
        self.link, self.policy, self.mission, self.config = link, policy, mission, config
        self.opt = options or LoopOptions()
        self.clock = clock or Clock()
        self.log = log or MissionLog(None)
        self.print = printer if self.opt.verbose else (lambda *a, **k: None)
        self.action_filter = action_filter
        self.safety = SafetyMonitor(SafetyLimits.from_mission(mission), self.clock.now())
        # the geofence / obstacle rules run on the state estimate (passthrough: the fix)
        self.safety.check_on_accept = False
        self.est = estimator or VehicleEstimator(None, mission.decision_period_s, "passthrough")
        self.obstacles, self.radii = mission.obstacles, mission.radii
        if config.sonar is not None and sonar is None:
            raise ValueError(
                "this policy's grid reads a Ping360's map: give the runner a SonarMapper"
            )
        self.sonar = sonar  # a jaxrov.deploy.ping360.SonarMapper, or None
        self._sonar_pos: np.ndarray | None = None  # the estimate at the last decision
        # course keeping (a policy trained with it): the course over ground its actions
        # turn, set from the compass at the first decision, as the environment starts it
        self._course: float | None = None
        if config.path_field_resolution_m > 0:
            # The policy observes the mission's cost-to-go field: computed (and remembered)
            # before the flight, not inside the first decision's deadline.
            task.layout_field(config, self.obstacles, self.radii)
        self.acks: dict = {}
        self.raw_fix: np.ndarray | None = None  # last LOCAL_POSITION_NED (n, e, d), as received
        self.att: tuple | None = None  # (stamp_s, yaw, local receipt t) of the last ATTITUDE
        self.new_fix = False
        self.other_heartbeats: list = []
        self.other_vehicles: set = set()  # (sysid, compid) of submarine heartbeats not pinned
        self._signal: int | None = None
        self.decisions = 0
        self.decision_times: list = []  # mission time of every decision
        self.guarded = 0  # commands the envelope check replaced by a stop (must stay 0)
        self.finished = False  # set when run() has decided how it ends
        self._state = None
        self._verdict_now: Verdict | None = None
        self._found: tuple | None = None  # (mode, armed) before we changed anything
        self._we_armed = self._we_set_mode = False
        # flight schedule (mission seconds) and the current step
        self._next_decision = self._next_setpoint = self._next_hb = self._next_status = 0.0
        self._cmd = (0.0, 0.0, 0.0)  # the current step's (vn, ve, heading_rad)
        self._cmd_kind = "motion"
        self._sent_kind = None
        self._gate_t: float | None = None
        self._prev_fix: np.ndarray | None = None
        self._fix_t: float | None = None  # arrival time of the newest accepted fix

    # ---- inputs ----------------------------------------------------------------------
    def request_stop(self, signum: int) -> None:
        self._signal = signum

    def _ingest(self, t: float) -> None:
        """Everything the link brought: vehicle heartbeats, attitude, fixes, ACKs (a filter
        step first when one is due on its timer: set-up, holds)."""
        if self.est.due(t) and not self._decision_near(t):
            self.est.step(t)
        for m in self.link.poll():
            kind = m.get_type()
            if kind == "HEARTBEAT":
                self._ingest_heartbeat(t, m)
            elif not self.link.pinned:
                continue
            elif not self.link.from_vehicle(m):
                self.link.foreign_frames += 1  # another system or component id
                continue
            elif kind == "ATTITUDE":
                self.att = (m.time_boot_ms * 1e-3, float(m.yaw), t)
            elif kind == "LOCAL_POSITION_NED":
                self._ingest_fix(t, m)
            elif kind == "COMMAND_ACK":
                self.acks[int(m.command)] = (int(m.result), t)

    def _decision_near(self, t: float) -> bool:
        """A decision (which steps the filter itself) is due within half a filter period:
        the timer step would only split it (set-up and holds: never)."""
        v = self._verdict_now
        if v is None or v.command != "motion" or self._gate_t is not None:
            return False
        return self._next_decision - t <= 0.5 * self.est.period_s  # due, or overdue

    def _ingest_heartbeat(self, t: float, m) -> None:
        if self.link.is_vehicle_heartbeat(m):
            if not self.link.from_vehicle(m):
                self.other_vehicles.add((m.get_srcSystem(), m.get_srcComponent()))
                self.link.foreign_frames += 1
                return
            if not self.link.pinned:
                self.link.pin(m)
            armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.safety.heartbeat(t, m.custom_mode, armed)
        elif m.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            self.other_heartbeats.append((m.type, m.autopilot))

    def _ingest_fix(self, t: float, m) -> None:
        """A LOCAL_POSITION_NED with the latest ATTITUDE -> the safety monitor.

        The position's own time stamp says when the pose it reports was measured; the
        ATTITUDE's is the vehicle's clock now (the compass has no acoustic latency), so their
        difference, plus the time since that ATTITUDE arrived (it streams at its own rate), is
        the fix's age: up to ``timeouts.fix_age_max_s`` (a USBL fix is 0.5-2 s late), the
        estimator fuses it that late. An ATTITUDE older than ``telemetry_stale_s`` makes no
        sample."""
        stamp = m.time_boot_ms * 1e-3
        raw = np.array([m.x, m.y, m.z], np.float64)
        self.raw_fix = raw
        to = self.mission.timeouts
        age = None
        if self.att is not None and t - self.att[2] <= to.telemetry_stale_s:
            age = self.att[0] + (t - self.att[2]) - stamp  # the vehicle's clock now - the stamp
        if age is None or not -to.telemetry_stale_s <= age <= to.fix_age_max_s:
            return  # no attitude for this fix (or one from another moment): not a sample
        yaw = self.att[1]
        # an out-of-range yaw is passed on unwrapped, so the monitor refuses it
        heading = float(mavlink_yaw_to_heading(yaw)) if abs(yaw) <= math.pi else yaw
        ok = self.safety.telemetry(t, raw, heading, stamp)
        if ok:
            self.new_fix = True
            # the implausible-jump rejection is in front of the filter (only accepted fixes
            # reach it); the geofence and obstacle rules run on the estimate + 1 sigma
            self.est.fix(t, raw, heading, stamp, max(age, 0.0))
            self._fix_t = t  # arrival time of the newest accepted fix (the shield's latency)
            pos, _, std, _ = self.est.current(t)
            self.safety.check_position(pos, std)
        if self.opt.log_telemetry:
            extra = {} if ok else {"reason": self.safety.last_reject}
            self.log.write(
                "telemetry",
                t,
                pos_ned=raw,
                heading_rad=heading,
                stamp_s=stamp,
                fix_age_s=age,
                accepted=ok,
                **extra,
            )

    def link_health(self, t: float) -> dict:
        s, lk = self.safety, self.link
        return {
            "telemetry_age_s": None if s.last_fresh_s is None else t - s.last_fresh_s,
            "heartbeat_age_s": None if s.last_heartbeat_s is None else t - s.last_heartbeat_s,
            "bad_frames": lk.bad_messages,
            "foreign_frames": lk.foreign_frames,
            "rejected_fixes": s.rejected_fixes,
            "signature_rejects": lk.signature_rejects,
        }

    def _pose(self) -> dict:
        return {
            "pos_ned": self.safety.position_ned,
            "depth_m": self.safety.depth_m,
            "heading_rad": self.safety.heading_rad,
        }

    # ---- setup -----------------------------------------------------------------------
    def _pump(self, t_end: float, until, period_s: float = 0.02, action=None) -> bool:
        """Poll (and send our heartbeat) until ``until()`` is true or mission time
        ``t_end``; ``action()`` runs once per mission second (re-sending a request)."""
        next_hb = next_action = self.clock.now()
        while True:
            t = self.clock.now()
            self._ingest(t)
            if self._signal is not None:
                raise SetupError(
                    ExitCode.SIGTERM if self._signal == signal.SIGTERM else ExitCode.SIGINT,
                    "stopped by signal during setup (no motion was commanded)",
                )
            if until():
                return True
            if t >= t_end:
                return False
            if t >= next_hb:
                self.link.send_heartbeat()
                next_hb = t + 1.0
            if action is not None and t >= next_action:
                action()
                next_action = t + 1.0
            self.link.wait(min(period_s, self.clock.to_wall(min(next_hb, t_end) - t) + 1e-3))

    def _setup(self) -> None:
        """Everything checkable before arming, then (unless a dry run) GUIDED and arming."""
        self._wait_for_vehicle()
        self._start_telemetry()
        self._check_start()
        if self.opt.dry_run:
            self.print("dry run: no mode change, no arming, no motion command will be sent")
            return
        self._found = (self.safety.custom_mode, bool(self.safety.armed))
        if self.opt.arm:
            self._enter_guided()  # before arming: a refusal leaves the vehicle disarmed
            self._arm()
        else:
            self._wait_for_pilot()
            self._enter_guided()
        if self.safety.custom_mode != GUIDED:
            raise SetupError(ExitCode.SETUP_REFUSED, "vehicle left GUIDED during setup")
        if not self.safety.armed:
            raise SetupError(ExitCode.SETUP_REFUSED, "vehicle disarmed during setup")
        self.safety.engage()
        self.print("GUIDED and armed, confirmed from HEARTBEAT: starting the crossing")

    def _wait_for_vehicle(self) -> None:
        tmo, lk = self.mission.timeouts, self.link
        t0 = self.clock.now()
        self.print(
            f"waiting for an ArduSub HEARTBEAT from system {lk.target_system}, component "
            f"{lk.target_component} on {lk.url} ..."
        )
        if self._pump(t0 + tmo.heartbeat_wait_s, lambda: self.safety.last_heartbeat_s is not None):
            self.print(
                f"vehicle sysid {lk.target_system}, mode "
                f"{MODE_NAMES.get(self.safety.custom_mode, self.safety.custom_mode)}, "
                f"{'armed' if self.safety.armed else 'disarmed'}"
            )
            return
        extra = ""
        if self.other_vehicles:
            ids = ", ".join(f"system {a} component {b}" for a, b in sorted(self.other_vehicles))
            extra += (
                f"; heard ArduSub HEARTBEATs from {ids}, not the pinned vehicle "
                "(--vehicle-sysid picks the system)"
            )
        if self.other_heartbeats:
            mt, ap = self.other_heartbeats[-1]
            extra += f"; heard a HEARTBEAT of MAV_TYPE {mt}, autopilot {ap}, which is not ArduSub"
        if lk.signature_rejects:
            extra += (
                f"; {lk.signature_rejects} message(s) rejected for a missing or wrong "
                "signature: the vehicle must sign with the same key"
            )
        if lk.foreign_frames:
            extra += f"; {lk.foreign_frames} frame(s) from other addresses than {lk.vehicle_addr}"
        raise SetupError(
            ExitCode.NO_VEHICLE,
            f"no ArduSub vehicle HEARTBEAT (MAV_TYPE_SUBMARINE, ArduPilot, system "
            f"{lk.target_system} component {lk.target_component}) within "
            f"{tmo.heartbeat_wait_s} s on {lk.url}{extra}",
        )

    def _start_telemetry(self) -> None:
        tmo = self.mission.timeouts
        interval = 1.0 / self.mission.telemetry_rate_hz

        def request_streams():
            for msg_id in (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE):
                self.link.request_message_interval(msg_id, interval)

        t1 = self.clock.now()
        if self._pump(
            t1 + tmo.command_s, lambda: self.safety.last_fresh_s is not None, action=request_streams
        ):
            self.log.write("setup", self.clock.now(), event="telemetry", **self._pose())
            return
        if self.link.vehicle_signs and not self.link.signed:
            why = (
                "the vehicle signs its messages and rejects our unsigned commands (signing "
                "mismatch): pass --signing-key with the vehicle's key"
            )
        elif self.safety.last_reject is not None:
            why = f"the last sample was refused: {self.safety.last_reject}"
        else:
            why = "ArduSub needs a position source, e.g. USBL or DVL, and an EKF origin"
        raise SetupError(
            ExitCode.SETUP_REFUSED,
            f"no plausible LOCAL_POSITION_NED + ATTITUDE telemetry within {tmo.command_s} s "
            f"after MAV_CMD_SET_MESSAGE_INTERVAL ({why})",
        )

    def _check_start(self) -> None:
        """The start fix against the geofence and the obstacles, before anything is armed."""
        v = self.safety.start_check()
        if v is not None:
            raise SetupError(v.exit_code, f"at the start: {v.reason}; nothing was armed")

    def _enter_guided(self) -> None:
        if self.safety.custom_mode == GUIDED:
            return
        tmo = self.mission.timeouts
        self.acks.pop(mavlink.MAV_CMD_DO_SET_MODE, None)
        self.print("requesting GUIDED (custom mode 4)")

        def refused():
            a = self.acks.get(mavlink.MAV_CMD_DO_SET_MODE)
            return a is not None and a[0] not in (
                mavlink.MAV_RESULT_ACCEPTED,
                mavlink.MAV_RESULT_IN_PROGRESS,
            )

        self._we_set_mode = True
        self._pump(
            self.clock.now() + tmo.command_s,
            lambda: refused() or self.safety.custom_mode == GUIDED,
            action=lambda: self.link.request_mode(GUIDED),
        )
        if refused():
            raise SetupError(
                ExitCode.SETUP_REFUSED,
                f"vehicle refused GUIDED ({self._ack_text(mavlink.MAV_CMD_DO_SET_MODE)}); "
                "ArduSub needs a position estimate for GUIDED",
            )
        if self.safety.custom_mode != GUIDED:
            raise SetupError(
                ExitCode.SETUP_REFUSED,
                f"GUIDED not confirmed by HEARTBEAT within "
                f"{tmo.command_s} s ({self._ack_text(mavlink.MAV_CMD_DO_SET_MODE)})",
            )
        self.log.write("setup", self.clock.now(), event="guided", **self._pose())

    def _arm(self) -> None:
        if self.safety.armed:
            return
        tmo = self.mission.timeouts
        self.print("arming (--arm)")
        self._we_armed = True
        if not self._pump(
            self.clock.now() + tmo.command_s,
            lambda: bool(self.safety.armed),
            action=lambda: self.link.request_arm(True),
        ):
            raise SetupError(
                ExitCode.SETUP_REFUSED,
                f"vehicle not armed {tmo.command_s} s after MAV_CMD_COMPONENT_ARM_DISARM "
                f"({self._ack_text(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)})",
            )
        self.log.write("setup", self.clock.now(), event="armed", **self._pose())

    def _wait_for_pilot(self) -> None:
        if self.safety.armed:
            return
        tmo = self.mission.timeouts
        self.print(f"waiting up to {tmo.arm_wait_s} s for the pilot to arm (or pass --arm)")
        if not self._pump(self.clock.now() + tmo.arm_wait_s, lambda: bool(self.safety.armed)):
            raise SetupError(
                ExitCode.SETUP_REFUSED,
                f"vehicle not armed within {tmo.arm_wait_s} s; arm it or pass --arm",
            )

    def _restore(self) -> str:
        """After a set-up failure: undo what we changed (disarm if we armed, the mode we
        found if we changed it). Returns what was done, for the reason."""
        if self.opt.dry_run or self._found is None:
            return ""
        mode0, _ = self._found
        tmo, done = self.mission.timeouts, []
        self._signal = None  # a second Ctrl-C must not skip the disarm
        try:
            if self._we_armed and self.safety.armed:
                ok = self._pump(
                    self.clock.now() + tmo.command_s,
                    lambda: self.safety.armed is False,
                    action=lambda: self.link.request_arm(False),
                )
                done.append("disarmed" if ok else "disarm NOT confirmed")
            # our GUIDED back to the mode we found (a mode the pilot chose is left alone)
            if (
                self._we_set_mode
                and mode0 not in (None, GUIDED)
                and self.safety.custom_mode == GUIDED
            ):
                ok = self._pump(
                    self.clock.now() + tmo.command_s,
                    lambda: self.safety.custom_mode == mode0,
                    action=lambda: self.link.request_mode(mode0),
                )
                name = MODE_NAMES.get(mode0, mode0)
                done.append(f"mode {name} restored" if ok else f"mode {name} NOT restored")
        except SetupError:
            done.append("interrupted by a signal")
        if done:
            self.log.write("setup", self.clock.now(), event="restored", actions=done)
        return "; ".join(done)

    def _ack_text(self, command: int) -> str:
        a = self.acks.get(command)
        if a is None:
            return "no COMMAND_ACK"
        name = mavlink.enums["MAV_RESULT"].get(a[0])
        return f"COMMAND_ACK {name.name if name else a[0]}"

    # ---- commands --------------------------------------------------------------------
    def _depth_rate(self) -> float:
        m, z = self.mission, self.safety.depth_m
        if m.depth_m is None or z is None:
            return 0.0
        return float(
            np.clip(
                m.depth_gain_per_s * (m.depth_m - z), -m.max_depth_rate_mps, m.max_depth_rate_mps
            )
        )

    def _envelope(self, cmd) -> tuple:
        """``(vn, ve, vd, yaw_rad)`` to send for ``cmd = (vn, ve, heading_rad)``: finite,
        horizontal speed <= ``speed_mps``, vertical <= ``max_depth_rate_mps``; anything
        else becomes a stop (counted in :attr:`guarded`, which must stay 0)."""
        m = self.mission
        vn, ve, heading = (float(c) for c in cmd)
        vd = self._depth_rate()
        ok = all(math.isfinite(x) for x in (vn, ve, vd, heading))
        ok = ok and math.hypot(vn, ve) <= m.speed_mps * (1 + 1e-9) + 1e-12
        ok = ok and abs(vd) <= m.max_depth_rate_mps * (1 + 1e-9) + 1e-12
        if not ok:
            self.guarded += 1
            h = self.safety.heading_rad
            heading = h if h is not None and math.isfinite(h) else 0.0
            vn = ve = vd = 0.0
        return vn, ve, vd, float(heading_to_mavlink_yaw(heading))

    def _send(self, cmd) -> None:
        """Send setpoint ``cmd = (vn, ve, heading_rad)`` (never in a dry run)."""
        vn, ve, vd, yaw = self._envelope(cmd)
        if not self.opt.dry_run:
            self.link.send_velocity_yaw(vn, ve, vd, yaw)
            self.est.command(self.clock.now(), (vn, ve), float(cmd[2]))

    def _stop_cmd(self):
        h = self.safety.heading_rad if self.safety.heading_rad is not None else 0.0
        return (0.0, 0.0, float(h) if math.isfinite(h) else 0.0)

    # ---- main loop -------------------------------------------------------------------
    def run(self) -> RunResult:
        t = self.clock.now()
        self.log.write(
            "start",
            t,
            mission=self.mission.to_dict(),
            config=dataclasses.asdict(self.config),
            policy_info=getattr(self.policy, "meta", {}).get("info", {}),
            options=dataclasses.asdict(self.opt),
            time_scale=self.clock.time_scale,
            estimator=self.est.describe(),
            url=self.link.url,
            signed=self.link.signed,
            vehicle={"system": self.link.target_system, "component": self.link.target_component},
        )
        try:
            self._setup()
        except SetupError as e:
            undone = self._restore()
            reason = e.reason + (f" (left as found: {undone})" if undone else "")
            return self._end(self.clock.now(), Verdict("none", "stopped", reason, e.code), False)
        if self.sonar is None:
            return self._fly()
        self.sonar.start()  # the head turns while the loop flies
        try:
            return self._fly()
        finally:
            self.sonar.stop()

    def _fly(self) -> RunResult:
        t = self.clock.now()
        self.safety.start_time_s = t
        start_pos, start_heading, _, _ = self.est.current(t)
        shadow = shadow_run(
            self.policy, self.config, self.obstacles, self.radii, start_pos, start_heading
        )
        self.log.write("shadow", t, **shadow)
        self._next_decision = self._next_setpoint = self._next_hb = self._next_status = t
        self._prev_fix = start_pos
        self._cmd = self._stop_cmd()
        while True:
            t = self.clock.now()
            self._ingest(t)
            if self._signal is not None:
                self.safety.request_stop(self._signal)
            if self.new_fix:
                self._check_gate(t)
            if self.sonar is not None:  # a stale map holds as stale telemetry does
                self.safety.sensor_hold = self.sonar.health(t)
            v = self._verdict(t)
            if v.terminal:
                return self._end(t, v, send=v.command == "stop")
            if self._gate_t is not None and t - self._gate_t >= self.opt.hold_at_gate_s:
                self._send(self._stop_cmd())
                v = self.safety.finish(t, "gate reached: holding", ExitCode.GATE_REACHED)
                return self._end(t, v, send=True, gate=True)
            cmd, kind = self._command_for(t, v)
            self._keepalive(t, cmd, kind, v)
            nxt = min(self._next_setpoint, self._next_hb)
            if kind == "motion":
                nxt = min(nxt, self._next_decision)
            self.link.wait(min(0.02, self.clock.to_wall(nxt - t)))

    def _check_gate(self, t: float) -> None:
        """A new accepted fix: did the estimated track cross the gate since the last one?"""
        self.new_fix = False
        fix = self.est.current(t)[0]
        if self._gate_t is None:
            code = int(
                task.classify(
                    self.config,
                    self._prev_fix.astype(np.float32),
                    fix.astype(np.float32),
                    self.obstacles,
                    self.radii,
                )
            )
            if code == task.SUCCESS:
                self._gate_t = t
                self.print(f"gate reached at {fix.round(2).tolist()}: stopping and holding")
                self.log.write("gate", t, pos_ned=fix)
        self._prev_fix = fix

    def _verdict(self, t: float) -> Verdict:
        """The safety monitor's verdict now; transitions are logged and printed."""
        v = self.safety.evaluate(t)
        if self._state != v.state:
            self.log.write(
                "safety",
                t,
                state=v.state,
                reason=v.reason,
                exit_code=None if v.exit_code is None else int(v.exit_code),
            )
            if self._state is not None:
                self.print(f"[{t:7.2f} s] safety: {v.state} ({v.reason})")
            self._state = v.state
        self._verdict_now = v
        return v

    def _command_for(self, t: float, v: Verdict) -> tuple:
        """``(cmd, kind)`` for the verdict: a stop at the gate or in a hold (the decision
        schedule is kept), else the current step's command, decided at the trained period."""
        if self._gate_t is not None:
            return self._stop_cmd(), "gate-hold"
        if v.command == "hold":
            return self._stop_cmd(), "hold"
        if t >= self._next_decision:
            self._decide(t)
        return self._cmd, self._cmd_kind

    def _decide(self, t: float) -> None:
        """One decision: observation + policy (:func:`decide`), the action filter, the
        step's command; the next decision one trained period later."""
        m, period = self.mission, self.mission.decision_period_s
        est = self.est
        gate = est.step(t)  # the filter steps at every decision (passthrough: nothing to do)
        pos, heading, pos_std, heading_std = est.current(t)
        sonar_map = known = None  # known: the sonar's map as obstacles, for the shield
        if self.sonar is not None:
            # the period's pings folded in from the middle of its move, as in training
            mid = pos if self._sonar_pos is None else 0.5 * (self._sonar_pos + pos)
            self._sonar_pos = np.asarray(pos, np.float64)
            sonar_map, reason = self.sonar.fresh_map(t, mid, heading)
            if reason is not None:
                self._sonar_hold(t, reason)
                return
            self.log.write("sonar", t, **self.sonar.record(m.depth_m))
            geom = self.config.sonar
            if self.action_filter is not None:  # what the shield plans on (none: not needed)
                mc, mr = S.map_obstacles(geom, sonar_map, np.asarray(pos, np.float32))
                known = (np.concatenate([self.obstacles, mc]), np.concatenate([self.radii, mr]))
            if len(self.radii):  # the mission's virtual obstacles: known, stamped in
                sonar_map = S.stamp_obstacles(geom, sonar_map, self.obstacles, self.radii)
        keeping = self.config.course_keeping
        estimated_drift = est.drift()  # (drift, its sigma), or None in passthrough
        if keeping and self._course is None:
            self._course = float(heading)
        frame = self._course if keeping else heading  # the frame the policy observes in
        d = decide(
            self.policy, self.config, self.obstacles, self.radii, pos, frame, pos_std, sonar_map
        )
        if known is not None:
            d = dataclasses.replace(d, known_obstacles=known)
        action, filtered = d.action, None
        if self.action_filter is not None:
            # the shield's margin grows with the estimate's sigma and its age (issue 13)
            age = 0.0
            if est.passthrough and self._fix_t is not None:
                age = max(0.0, float(t) - self._fix_t)
            # with course keeping the crab steers out the drift it estimates (the env's
            # shield_view): the shield plans none
            drift, drift_std = (None, 0.0) if keeping else (estimated_drift or (None, 0.0))
            d = dataclasses.replace(
                d,
                estimate_age_s=age,
                drift_ned_mps=drift,
                drift_std_mps=drift_std,
            )
            action = self.action_filter(d)
            filtered = (
                "kept"
                if action == d.action
                else ("no safe action" if action is None else "changed")
            )
        course = None
        if action is None:
            dtheta = target = None
            self._cmd, self._cmd_kind = self._stop_cmd(), "hold"
        else:
            dtheta = float(self.config.action_angles_rad[int(action)])
            target = float(grid.wrap_angle(float(frame) + dtheta))
            if keeping:  # the action turns the course; the heading crabs into the drift
                course = self._course = target
                drift = np.zeros(2) if estimated_drift is None else estimated_drift[0]
                target = float(task.keep_course(course, drift, m.speed_mps))
            self._cmd = (m.speed_mps * math.cos(target), m.speed_mps * math.sin(target), target)
            self._cmd_kind = "motion"
        self.decisions += 1
        self.decision_times.append(t)
        vn, ve, vd, yaw = self._envelope(self._cmd)
        self.log.write(
            "decision",
            t,
            index=self.decisions,
            pos_ned=self.raw_fix,
            heading_rad=self.safety.heading_rad,
            pose=self._pose(),
            estimate={
                "pos_ned": pos,
                "heading_rad": heading,
                "pos_std_m": pos_std,
                "heading_std_rad": heading_std,
            },
            fix_gate=gate,
            fix_stamp_s=est.last_fix_stamp_s,
            obs=d.obs,
            action=None if action is None else int(action),
            policy_action=d.action,
            probs=d.probs,
            delta_theta_rad=dtheta,
            target_heading_rad=target,
            course_rad=course,
            command={"vn": vn, "ve": ve, "vd": vd, "yaw_rad": yaw},
            compute_us=d.compute_us,
            dry_run=self.opt.dry_run,
            filtered=filtered,
            safety={"state": self._verdict_now.state, "reason": self._verdict_now.reason},
            link=self.link_health(t),
        )
        if t - self._next_decision <= DECISION_JITTER * period:
            self._next_decision += period  # on schedule: keep the grid
        else:
            self._next_decision = t + period  # late (after a hold): a full period from now
        self._next_setpoint = t  # send the new setpoint now
        self._sent_kind = None

    def _sonar_hold(self, t: float, reason: str) -> None:
        """No decision on a stale map: hold (under the stale-telemetry rules), say why on
        stderr, and look again shortly."""
        self.safety.sensor_hold = reason
        self._cmd, self._cmd_kind = self._stop_cmd(), "hold"
        self.log.write("sonar", t, hold=reason)
        print(f"[{t:7.2f} s] hold: {reason}", file=sys.stderr, flush=True)
        self._next_decision = t + 0.25 * self.mission.decision_period_s
        self._next_setpoint = t
        self._sent_kind = None

    def _keepalive(self, t: float, cmd, kind: str, v: Verdict) -> None:
        """Our heartbeat (1 Hz), the setpoint (on a change, else re-sent at
        ``setpoint_rate_hz``) and the status record (1 Hz)."""
        if t >= self._next_hb:
            self.link.send_heartbeat()
            self._next_hb = t + 1.0
        if kind != self._sent_kind:
            self.log.write(
                "command",
                t,
                mode=kind,
                vn=cmd[0],
                ve=cmd[1],
                yaw_rad=cmd[2],
                sent=not self.opt.dry_run,
            )
            self._sent_kind = kind
            self._next_setpoint = t
        if t >= self._next_setpoint:
            self._send(cmd)
            self._next_setpoint = t + 1.0 / self.mission.setpoint_rate_hz
        if t >= self._next_status:
            vn, ve, vd, yaw = self._envelope(cmd)
            self.log.write(
                "status",
                t,
                pose=self._pose(),
                raw_fix=self.raw_fix,
                command={"mode": kind, "vn": vn, "ve": ve, "vd": vd, "yaw_rad": yaw},
                safety={"state": v.state, "reason": v.reason},
                last_exit_reason=self.safety.events[-1][1] if self.safety.events else None,
                decisions=self.decisions,
                link=self.link_health(t),
            )
            self._next_status = t + 1.0

    def _end(self, t, v: Verdict, send: bool, gate: bool = False) -> RunResult:
        self.finished = True
        if send and not self.opt.dry_run and self.safety.engaged:
            stop = self._stop_cmd()
            for _ in range(3):  # UDP may drop one; a zero-velocity setpoint is idempotent
                self._send(stop)
            self.log.write("command", t, mode="stop", vn=0.0, ve=0.0, yaw_rad=stop[2], sent=True)
        if not self.opt.dry_run and v.command == "release":
            self.print("the pilot has control: no further setpoints are sent")
        self.log.write(
            "end",
            t,
            exit_code=int(v.exit_code),
            exit_name=v.exit_code.name,
            reason=v.reason,
            decisions=self.decisions,
            gate_reached=gate,
            bad_messages=self.link.bad_messages,
            signature_rejects=self.link.signature_rejects,
            link_errors=self.link.errors,
            safety_events=self.safety.events,
            link=self.link_health(t),
            guarded_commands=self.guarded,
            estimator_gate=dict(self.est.gate_counts),
        )
        line = f"{v.reason} (exit {int(v.exit_code)} {v.exit_code.name})"
        if v.exit_code == ExitCode.GATE_REACHED:
            self.print(f"done: {line}")
        else:  # the reason for a non-zero exit always reaches stderr, even with --quiet
            print(f"stopped: {line}", file=sys.stderr, flush=True)
        return RunResult(v.exit_code, v.reason, self.decisions, self.log.path, gate)
