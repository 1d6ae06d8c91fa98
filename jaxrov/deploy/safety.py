"""Failsafes as a pure state machine: fed timestamps and telemetry, it says what may be sent.

No sockets, no clocks of its own: the loop calls :meth:`SafetyMonitor.heartbeat`,
:meth:`SafetyMonitor.telemetry` and :meth:`SafetyMonitor.evaluate` with its own times
(seconds, mission time), so every rule is tested by feeding it sequences
(``tests/test_deploy_safety.py``) and again by fault injection over UDP
(``tests/test_deploy_failsafe.py``).

:meth:`SafetyMonitor.evaluate` returns a :class:`Verdict` whose ``command`` is one of

* ``"motion"``: the policy may command motion;
* ``"hold"``: send a zero-velocity setpoint and keep holding (resumable);
* ``"stop"``: send a zero-velocity setpoint, then end the run with ``exit_code``;
* ``"release"``: send nothing more (the pilot has control), end the run with ``exit_code``.

Rules, in order of precedence:

1. a stop already decided stays decided (terminal states never resume);
2. SIGINT / SIGTERM -> ``stop`` (exit 130 / 143);
3. no vehicle HEARTBEAT for ``heartbeat_lost_s`` -> ``stop`` (exit 6);
4. the vehicle left GUIDED or was disarmed after we engaged -> ``release`` (exit 9); we never
   switch it back;
5. a position outside the workspace by more than ``geofence_margin_m`` -> ``stop``
   (exit 7); within ``obstacle_stop_m`` of a virtual obstacle's edge -> ``stop`` (exit 8).
   On the vehicle these run on the state estimate after every accepted fix, its 1-sigma
   counted against us (:meth:`SafetyMonitor.check_position`; passthrough: the fix itself,
   sigma 0); standalone (``check_on_accept``) on every accepted fix;
6. the mission has run longer than ``max_duration_s`` -> ``stop`` (exit 11);
7. telemetry older than ``telemetry_stale_s``, or the latest sample implausible (non-finite,
   or a jump faster than ``max_speed_mps`` allows plus ``jump_tolerance_m``) -> ``hold``;
   holding longer than ``hold_max_s`` -> ``stop`` (exit 10);
8. otherwise ``motion``.

A position track that jumped is re-acquired only after ``confirm_samples`` consecutive
samples agree with one another (a genuine re-localisation), never from one sample; the same
holds for a new vehicle clock (see :meth:`SafetyMonitor.telemetry`).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import signal

import numpy as np

from jaxrov import grid

#: Deepest plausible |z| (m) in LOCAL_POSITION_NED; a BlueROV2 is rated to 300 m.
MAX_DEPTH_M = 1000.0


class ExitCode(enum.IntEnum):
    """Exit status of ``python -m jaxrov.deploy.run`` (documented in docs/deployment.md)."""

    GATE_REACHED = 0  # success: the vehicle crossed the gate and holds
    ERROR = 1  # unexpected internal error (a bug: please report it)
    USAGE = 2  # bad command-line arguments (argparse)
    BAD_INPUT = 3  # mission, policy or signing-key file invalid or incompatible
    NO_VEHICLE = 4  # no ArduSub HEARTBEAT (submarine, ArduPilot) at start
    SETUP_REFUSED = 5  # no telemetry, GUIDED refused/unconfirmed, or not armed in time
    HEARTBEAT_LOST = 6  # vehicle HEARTBEAT lost during the mission
    GEOFENCE = 7  # outside the workspace plus the geofence margin
    OBSTACLE = 8  # closer to a virtual obstacle than the stop distance
    PILOT_OVERRIDE = 9  # the vehicle left GUIDED or was disarmed: the pilot has control
    TELEMETRY_LOST = 10  # held for stale/implausible telemetry longer than hold_max_s
    MISSION_TIMEOUT = 11  # max_duration_s elapsed before the gate
    SIGINT = 128 + signal.SIGINT  # 130: Ctrl-C (a stop command was sent first)
    SIGTERM = 128 + signal.SIGTERM  # 143: SIGTERM (a stop command was sent first)


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    """Thresholds (seconds, metres, m/s) and the geometry the geofence checks.

    workspace_ned: (4, 2) corners; obstacles_ned (N, 2); obstacle_radii_m (N,) true radii.
    """

    workspace_ned: tuple
    obstacles_ned: tuple = ()
    obstacle_radii_m: tuple = ()
    geofence_margin_m: float = 2.0
    obstacle_stop_m: float = 0.5
    telemetry_stale_s: float = 1.0
    heartbeat_lost_s: float = 3.0
    hold_max_s: float = 30.0
    max_duration_s: float = 400.0
    max_speed_mps: float = 1.5
    jump_tolerance_m: float = 1.0
    confirm_samples: int = 3
    acquire_samples: int = 1  # consistent fixes needed before the first one is believed
    guided_mode: int = 4

    @classmethod
    def from_mission(cls, mission) -> SafetyLimits:
        t = mission.timeouts
        return cls(
            workspace_ned=mission.workspace_ned,
            obstacles_ned=mission.obstacles_ned,
            obstacle_radii_m=mission.obstacle_radii_m,
            geofence_margin_m=mission.geofence_margin_m,
            obstacle_stop_m=mission.obstacle_stop_m,
            telemetry_stale_s=t.telemetry_stale_s,
            heartbeat_lost_s=t.heartbeat_lost_s,
            hold_max_s=t.hold_max_s,
            max_duration_s=t.max_duration_s,
            max_speed_mps=mission.max_vehicle_speed_mps,
            jump_tolerance_m=mission.jump_tolerance_m,
            acquire_samples=3,  # on a vehicle, one stray first frame must not be the start
        )


@dataclasses.dataclass(frozen=True)
class Verdict:
    """What the loop may do now. ``state``: active | hold | stopped | released."""

    command: str
    state: str
    reason: str
    exit_code: ExitCode | None = None

    @property
    def terminal(self) -> bool:
        return self.exit_code is not None


def distance_outside_polygon(point, vertices) -> float:
    """Distance (m) from ``point`` (2,) to a convex polygon ``vertices`` (V, 2); 0 inside."""
    p = np.asarray(point, np.float64)
    v = np.asarray(vertices, np.float64)
    if bool(grid.point_in_convex_polygon(p, v)):
        return 0.0
    return float(grid.point_segment_distance(p, np.concatenate([v, v[:1]])))  # closed ring


class SafetyMonitor:
    """The failsafe state machine (see the module docstring). Times are seconds."""

    def __init__(self, limits: SafetyLimits, start_time_s: float):
        self.limits = limits
        self.start_time_s = float(start_time_s)
        self._ws = np.asarray(limits.workspace_ned, np.float64)
        self._obs = np.asarray(limits.obstacles_ned, np.float64).reshape(-1, 2)
        self._radii = np.asarray(limits.obstacle_radii_m, np.float64).reshape(-1)
        self.last_heartbeat_s: float | None = None
        self.custom_mode: int | None = None
        self.armed: bool | None = None
        self.engaged = False  # we confirmed GUIDED: leaving it now is a pilot override
        self.last_fresh_s: float | None = None  # local time of the last accepted sample
        self.position_ned: np.ndarray | None = None  # last accepted (2,)
        self.heading_rad: float | None = None
        self.depth_m: float | None = None
        self._last_stamp_s: float | None = None  # vehicle time of the last accepted sample
        self._clock_offset_s = -math.inf  # vehicle time - local time, least-latency estimate
        self._resync: list = []  # consecutive samples on a new vehicle clock (t, stamp)
        self._acquiring: list = []  # consecutive first fixes (t, stamp, pos)
        self.clock_resyncs = 0
        self.rejected_fixes = 0
        self.last_reject: str | None = None  # why the last sample was not accepted
        self._implausible_reason: str | None = None
        self._candidate: list = []  # consecutive implausible samples (stamp, pos)
        self._hold_since_s: float | None = None
        self._terminal: Verdict | None = None
        self._pending: Verdict | None = None  # a stop found while ingesting telemetry
        self.events: list = []  # (time, message) of every rule that fired
        # geofence / obstacle rules on every accepted fix; False: the caller runs
        # :meth:`check_position` itself (the loop, on its state estimate)
        self.check_on_accept = True

    # ---- inputs --------------------------------------------------------------------
    def heartbeat(self, t_s: float, custom_mode: int, armed: bool) -> None:
        """A vehicle HEARTBEAT received at ``t_s``."""
        self.last_heartbeat_s = float(t_s)
        self.custom_mode = int(custom_mode)
        self.armed = bool(armed)
        if self.engaged and self._pending is None and self._terminal is None:
            if self.custom_mode != self.limits.guided_mode:
                self._pending = Verdict(
                    "release",
                    "released",
                    f"vehicle left GUIDED (mode {self.custom_mode}): the pilot has control",
                    ExitCode.PILOT_OVERRIDE,
                )
            elif not self.armed:
                self._pending = Verdict(
                    "release",
                    "released",
                    "vehicle disarmed: the pilot has control",
                    ExitCode.PILOT_OVERRIDE,
                )

    def engage(self) -> None:
        """GUIDED is confirmed: from now on leaving it is a pilot override."""
        self.engaged = True

    def telemetry(self, t_s: float, position_ned, heading_rad: float, stamp_s: float) -> bool:
        """A position + heading sample: local receipt time ``t_s``, vehicle time ``stamp_s``
        (``time_boot_ms / 1000``), ``position_ned`` (n, e, d) or (n, e). Returns True when
        it was accepted as fresh and plausible; else :attr:`last_reject` says why.

        Every field that reaches the observation or a command must be finite and in range
        (north, east within 1e5 m, depth within :data:`MAX_DEPTH_M`, heading within +-pi).
        Timestamps are checked against the local clock: the first sample fixes the offset
        between the vehicle's clock and ours; a sample stamped more than
        ``telemetry_stale_s`` ahead of it is rejected (a single far-future frame costs one
        sample, nothing more), one stamped that far behind is stale. The vehicle's clock is
        re-synchronised when it restarts (a reboot or ``time_boot_ms`` restart: stamps go
        backwards) or jumps, once ``confirm_samples`` consecutive samples agree on the new
        offset. A sample whose vehicle time does not advance is not fresh (frozen), nor is
        one older than the last by less than ``telemetry_stale_s`` (out of order); neither
        holds. The first fix is believed once ``acquire_samples`` consecutive fixes agree
        (3 on a vehicle, :meth:`SafetyLimits.from_mission`), so one stray frame cannot be the
        start or fix the clock offset."""
        lim = self.limits
        p = np.asarray(position_ned, np.float64).reshape(-1)
        heading, stamp_s, t_s = float(heading_rad), float(stamp_s), float(t_s)
        if self._last_stamp_s is not None and stamp_s == self._last_stamp_s:
            self.last_reject = "frozen telemetry (vehicle time did not advance)"
            return False  # the same sample again: frozen telemetry is not fresh telemetry
        last = self._last_stamp_s
        if last is not None and last - lim.telemetry_stale_s <= stamp_s < last:
            # older than the last accepted one, by less than a clock restart: out of order
            self.last_reject = f"out-of-order sample ({stamp_s - last:+.3f} s)"
            return False  # not fresh, not a reason to hold
        reason = clock = None
        resynced = False
        if p.shape not in ((2,), (3,)):
            reason = f"position has {p.size} fields"
        elif not (np.all(np.isfinite(p)) and math.isfinite(heading) and math.isfinite(stamp_s)):
            bad = [n for n, v in zip("xyz", p, strict=False) if not math.isfinite(v)]
            bad += [] if math.isfinite(heading) else ["yaw"]
            bad += [] if math.isfinite(stamp_s) else ["time_boot_ms"]
            reason = f"non-finite telemetry ({', '.join(bad)})"
        elif np.any(np.abs(p[:2]) > 1e5):
            reason = f"position {p[:2].tolist()} out of range"
        elif len(p) == 3 and abs(p[2]) > MAX_DEPTH_M:
            reason = f"depth {p[2]:.4g} m out of range (|z| <= {MAX_DEPTH_M} m)"
        elif abs(heading) > math.pi + 1e-3:
            reason = f"heading {heading:.4g} rad out of range (-pi..pi)"
        elif self.position_ned is None and lim.acquire_samples > 1:
            reason = self._acquire(t_s, stamp_s, p)
        else:
            clock = self._check_clock(t_s, stamp_s)
            if clock == "resync":
                resynced, clock = True, None
            reason = clock
        pos = p if reason is None else None
        if reason is None and self.position_ned is not None:
            # elapsed vehicle time; across a clock re-synchronisation, our own clock
            resynced = resynced or self._last_stamp_s is None
            dt = t_s - self.last_fresh_s if resynced else stamp_s - self._last_stamp_s
            n = 3 if len(pos) == 3 and self.depth_m is not None else 2
            prev = np.r_[self.position_ned, [self.depth_m]] if n == 3 else self.position_ned
            jump = float(np.linalg.norm(pos[:n] - prev))
            allowed = lim.max_speed_mps * max(dt, 0.0) + lim.jump_tolerance_m
            if jump > allowed:
                reason = f"position jumped {jump:.2f} m in {dt:.2f} s (allowed {allowed:.2f} m)"
                if self._confirm(stamp_s, pos):
                    self._event(t_s, f"new position track accepted after {reason}")
                    reason = None
        if reason is not None:
            self.rejected_fixes += 1
            self.last_reject = reason
            if self._implausible_reason is None:
                self._event(t_s, f"implausible telemetry: {reason}")
            self._implausible_reason = reason
            return False
        self._candidate = []
        self._implausible_reason = None
        #: a sensor the decisions need is not fit to fly on (the sonar's map is stale): a hold
        #: under the stale-telemetry rules, set by the loop (None: fine)
        self.sensor_hold: str | None = None
        self.last_reject = None
        self.position_ned, self.heading_rad = pos[:2].copy(), heading
        if len(pos) == 3:
            self.depth_m = float(pos[2])
        self._last_stamp_s = stamp_s
        self.last_fresh_s = t_s
        self._clock_offset_s = max(self._clock_offset_s, stamp_s - t_s)
        self._check_geofence()
        return True

    def _acquire(self, t_s: float, stamp_s: float, pos) -> str | None:
        """The first fix: believed (None) once ``acquire_samples`` consecutive fixes agree on
        the vehicle's clock offset and on a track it could have driven."""
        lim, a = self.limits, self._acquiring
        if a:
            t0, s0, p0 = a[-1]
            dt = stamp_s - s0
            ok = (
                dt > 0
                and abs((stamp_s - t_s) - (s0 - t0)) <= lim.telemetry_stale_s
                and float(np.linalg.norm(pos[:2] - p0[:2]))
                <= lim.max_speed_mps * dt + lim.jump_tolerance_m
            )
            if not ok:
                a.clear()
        a.append((t_s, stamp_s, pos))
        if len(a) < lim.acquire_samples:
            return f"acquiring the track: {len(a)} of {lim.acquire_samples} consistent fixes"
        self._clock_offset_s = max(s - t for t, s, _ in a)
        self._acquiring = []
        return None

    def _check_clock(self, t_s: float, stamp_s: float) -> str | None:
        """None (plausible), "resync" (a new vehicle clock confirmed), or why not."""
        tol = self.limits.telemetry_stale_s
        offset = stamp_s - t_s
        if self._clock_offset_s == -math.inf:
            self._clock_offset_s = offset  # the first sample fixes the offset
            return None
        skew = offset - self._clock_offset_s
        backwards = self._last_stamp_s is not None and stamp_s < self._last_stamp_s - tol
        if abs(skew) <= tol and not backwards:
            self._resync = []
            return None
        if skew < -tol and not backwards:
            self._resync = []
            return f"stale sample (stamped {-skew:.2f} s behind the vehicle clock)"
        # ahead of the vehicle's clock, or its clock went backwards: a one-off frame, or
        # a new clock (reboot, time_boot_ms restart) that consecutive samples confirm
        r = self._resync
        if r and not (stamp_s > r[-1][1] and abs(offset - (r[-1][1] - r[-1][0])) <= tol):
            r.clear()
        r.append((t_s, stamp_s))
        if len(r) >= self.limits.confirm_samples:
            self._event(
                t_s,
                f"vehicle clock re-synchronised ({skew:+.2f} s: autopilot reboot or "
                "time_boot_ms restart) after "
                f"{len(r)} consistent samples",
            )
            self._resync = []
            self._clock_offset_s = offset
            self._last_stamp_s = None  # the old clock's stamps mean nothing on the new one
            self.clock_resyncs += 1
            return "resync"
        if backwards:
            return (
                f"telemetry time went backwards ({stamp_s - self._last_stamp_s:+.3f} s): "
                "re-synchronising the vehicle clock"
            )
        return f"timestamp {skew:+.2f} s ahead of the vehicle clock"

    def _confirm(self, stamp_s, pos) -> bool:
        """Track consecutive jumped samples; True once ``confirm_samples`` agree."""
        c = self._candidate
        if c:
            ps, pp = c[-1]
            dt = stamp_s - ps
            ok = dt > 0 and np.linalg.norm(pos - pp) <= (
                self.limits.max_speed_mps * dt + self.limits.jump_tolerance_m
            )
            if not ok:
                c.clear()
        c.append((stamp_s, pos))
        return len(c) >= self.limits.confirm_samples

    def _check_geofence(self) -> None:
        if self.check_on_accept:
            self.check_position(self.position_ned)

    def check_position(self, pos_ned, std_m: float = 0.0) -> None:
        """The geofence (exit 7) and obstacle (exit 8) rules on a position ``(2,)``.

        ``std_m``: its 1-sigma uncertainty (the vehicle's state estimate), counted against
        us on both rules: outside the workspace by more than ``geofence_margin_m - std_m``,
        or within ``obstacle_stop_m + std_m`` of an obstacle's edge, stops. With ``std_m = 0``
        (no estimator: the accepted fix itself) these are the plain rules."""
        if self._pending is not None or self._terminal is not None:
            return
        p = np.asarray(pos_ned, np.float64)[:2]
        std = float(std_m)
        if not (np.all(np.isfinite(p)) and math.isfinite(std) and std >= 0.0):
            self._pending = Verdict(
                "stop",
                "stopped",
                f"position estimate not finite ({p.tolist()}, 1-sigma {std})",
                ExitCode.GEOFENCE,
            )
            return
        where = "" if std == 0.0 else f" (estimate, 1-sigma {std:.2f} m counted)"
        out = distance_outside_polygon(p, self._ws)
        if out + std > self.limits.geofence_margin_m:
            self._pending = Verdict(
                "stop",
                "stopped",
                f"geofence: {out:.2f} m outside the workspace (margin "
                f"{self.limits.geofence_margin_m} m) at {p.round(2).tolist()}{where}",
                ExitCode.GEOFENCE,
            )
        elif len(self._radii):
            gap = np.linalg.norm(self._obs - p, axis=1) - self._radii
            i = int(np.argmin(gap))
            if gap[i] - std < self.limits.obstacle_stop_m:
                self._pending = Verdict(
                    "stop",
                    "stopped",
                    f"geofence: {gap[i]:.2f} m from virtual obstacle {i} "
                    f"(stop distance {self.limits.obstacle_stop_m} m){where}",
                    ExitCode.OBSTACLE,
                )

    def start_check(self) -> Verdict | None:
        """Before arming: the stop the first accepted fix already calls for (outside the
        workspace, inside an obstacle's stop distance), or None."""
        return self._pending

    def request_stop(self, signum: int) -> None:
        """SIGINT / SIGTERM received."""
        code = ExitCode.SIGTERM if signum == signal.SIGTERM else ExitCode.SIGINT
        if self._terminal is None:
            self._pending = Verdict(
                "stop", "stopped", f"{signal.Signals(signum).name} received", code
            )

    def finish(
        self, t_s: float, reason: str, exit_code: ExitCode, command: str = "stop"
    ) -> Verdict:
        """End the run from outside the rules (gate reached, setup failure)."""
        if self._terminal is None:
            self._terminal = Verdict(command, "stopped", reason, exit_code)
            self._event(t_s, reason)
        return self._terminal

    # ---- the decision ----------------------------------------------------------------
    def _event(self, t_s, msg):
        self.events.append((float(t_s), msg))

    def _end(self, t_s, verdict: Verdict) -> Verdict:
        self._terminal = verdict
        self._event(t_s, verdict.reason)
        return verdict

    def evaluate(self, t_s: float) -> Verdict:
        """What may be sent at time ``t_s``."""
        lim = self.limits
        if self._terminal is not None:
            return self._terminal
        if self._pending is not None and self._pending.exit_code in (
            ExitCode.SIGINT,
            ExitCode.SIGTERM,
        ):
            return self._end(t_s, self._pending)
        hb = self.last_heartbeat_s
        if hb is None or t_s - hb > lim.heartbeat_lost_s:
            since = "never received" if hb is None else f"none for {t_s - hb:.2f} s"
            return self._end(
                t_s,
                Verdict(
                    "stop",
                    "stopped",
                    f"vehicle heartbeat lost ({since}; limit {lim.heartbeat_lost_s} s)",
                    ExitCode.HEARTBEAT_LOST,
                ),
            )
        if self._pending is not None:
            return self._end(t_s, self._pending)
        if t_s - self.start_time_s > lim.max_duration_s:
            return self._end(
                t_s,
                Verdict(
                    "stop",
                    "stopped",
                    f"mission time limit {lim.max_duration_s} s reached",
                    ExitCode.MISSION_TIMEOUT,
                ),
            )
        hold = None
        if self.last_fresh_s is None or t_s - self.last_fresh_s > lim.telemetry_stale_s:
            age = (
                "none yet" if self.last_fresh_s is None else f"{t_s - self.last_fresh_s:.2f} s old"
            )
            hold = f"stale telemetry ({age}; limit {lim.telemetry_stale_s} s)"
        elif self._implausible_reason is not None:
            hold = self._implausible_reason
        elif self.sensor_hold is not None:
            hold = self.sensor_hold
        if hold is not None:
            if self._hold_since_s is None:
                self._hold_since_s = float(t_s)
                self._event(t_s, f"hold: {hold}")
            if t_s - self._hold_since_s > lim.hold_max_s:
                return self._end(
                    t_s,
                    Verdict(
                        "stop",
                        "stopped",
                        f"held {t_s - self._hold_since_s:.1f} s (limit {lim.hold_max_s} s): {hold}",
                        ExitCode.TELEMETRY_LOST,
                    ),
                )
            return Verdict("hold", "hold", hold)
        if self._hold_since_s is not None:
            self._event(t_s, "resume: fresh plausible telemetry")
            self._hold_since_s = None
        return Verdict("motion", "active", "ok")
