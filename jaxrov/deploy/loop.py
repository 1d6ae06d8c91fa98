"""The deployment loop: telemetry -> observation -> policy -> setpoint, under the failsafes.

One thread, one socket, no JAX. Per decision (every ``decision_period_s``, paper section
"Action Space"): the observation is :func:`jaxrov.task.observe` of the latest accepted
position and heading with the mission's virtual obstacles, exactly as in training; the
policy's heading change ``delta_theta`` gives the target heading ``theta + delta_theta``; the
setpoint is a velocity of ``speed_mps`` along it (local NED, so the vehicle tracks the same
straight 1 m step as the training kinematics, whatever its yaw lag) with yaw = the target
heading and a depth-hold vertical velocity. The setpoint is re-sent at ``setpoint_rate_hz``
between decisions. Every pass asks :class:`~jaxrov.deploy.safety.SafetyMonitor` what may be
sent. The vehicle stops and holds once its track crosses the gate
(:func:`jaxrov.task.classify` says SUCCESS).

Every run writes a JSONL log (:class:`MissionLog`): a ``start`` record (mission, policy
info, options), ``telemetry``, ``decision`` (observation, action, probabilities, command,
compute time), ``command``, ``safety`` transitions, a ``shadow`` record (the same policy on
the same mission from the same start in the training rules, the digital twin) and an
``end`` record (exit code, reason).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time

import numpy as np

from jaxrov import grid, task
from jaxrov.deploy import link as L
from jaxrov.deploy.safety import ExitCode, SafetyLimits, SafetyMonitor, Verdict
from jaxrov.frames import heading_to_mavlink_yaw, mavlink_yaw_to_heading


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
    """One decision. obs (D,) float32; action index; heading change and target, rad."""

    obs: np.ndarray
    action: int
    probs: np.ndarray
    delta_theta_rad: float
    target_heading_rad: float
    compute_us: float


def decide(
    policy, config: task.CorridorConfig, obstacles_ned, radii_m, pos_ned, heading_rad
) -> Decision:
    """Observation (same rules as training) + greedy policy action -> target heading.

    ``policy`` is anything with ``probs(obs)`` (a :class:`~jaxrov.export.NumpyPolicy`);
    ``pos_ned`` (2,), ``heading_rad`` scalar, ``obstacles_ned`` (N, 2), ``radii_m`` (N,)."""
    t0 = time.perf_counter()
    obs = task.observe(
        config, np.asarray(pos_ned, np.float32), np.float32(heading_rad), obstacles_ned, radii_m
    )
    probs = np.asarray(policy.probs(obs), np.float64)
    action = int(np.argmax(probs))
    dt_us = (time.perf_counter() - t0) * 1e6
    dtheta = float(config.action_angles_rad[action])
    target = float(grid.wrap_angle(float(heading_rad) + dtheta))
    return Decision(obs, action, probs, dtheta, target, dt_us)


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


def _clean(x):
    """JSON-safe copy: arrays -> lists, non-finite floats -> None."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


class MissionLog:
    """JSONL mission log, one record per line, flushed as written (a crash keeps the log)."""

    def __init__(self, path: str | os.PathLike | None):
        self.path = None if path is None else os.fspath(path)
        self._f = None
        # --- twin (issue 15): callables given every record dict, exactly as written ---
        self.subscribers: list = []
        if self.path is not None:
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            self._f = open(self.path, "w", buffering=1)

    def write(self, kind: str, t: float, **fields) -> None:
        if self._f is None and not self.subscribers:  # twin (issue 15): "and not ..."
            return
        rec = _clean({"kind": kind, "t": round(float(t), 4), **fields})
        if self._f is not None:
            self._f.write(json.dumps(rec) + "\n")
        for fn in self.subscribers:  # --- twin (issue 15): a subscriber never stops the loop
            try:
                fn(rec)
            except Exception:  # noqa: BLE001
                pass

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def read_log(path) -> list[dict]:
    """The records of a mission log (skips a truncated last line)."""
    out = []
    with open(path) as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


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
    :func:`~jaxrov.deploy.mission.check_policy_compatible`.
    Call :meth:`run` once; :meth:`request_stop` may be called from a signal handler."""

    def __init__(
        self,
        link: L.VehicleLink,
        policy,
        mission,
        config: task.CorridorConfig,
        options: LoopOptions | None = None,
        clock: Clock | None = None,
        log: MissionLog | None = None,
        printer=print,
    ):
        self.link, self.policy, self.mission, self.config = link, policy, mission, config
        self.opt = options or LoopOptions()
        self.clock = clock or Clock()
        self.log = log or MissionLog(None)
        self.print = printer if self.opt.verbose else (lambda *a, **k: None)
        self.safety = SafetyMonitor(SafetyLimits.from_mission(mission), self.clock.now())
        self.obstacles, self.radii = mission.obstacles, mission.radii
        self.acks: dict = {}
        self.pos3: np.ndarray | None = None  # last LOCAL_POSITION_NED (n, e, d), accepted
        self.att: tuple | None = None  # (stamp_s, yaw)
        self.new_fix = False
        self.other_heartbeats: list = []
        self._signal: int | None = None
        self.decisions = 0
        self.finished = False  # set when run() has decided how it ends
        self._state = None

    # ---- inputs ----------------------------------------------------------------------
    def request_stop(self, signum: int) -> None:
        self._signal = signum

    def _ingest(self, t: float) -> None:
        for m in self.link.poll():
            kind = m.get_type()
            if kind == "HEARTBEAT":
                if self.link.is_vehicle_heartbeat(m):
                    if self.link.target_system == 0:
                        self.link.lock_target(m)
                    if m.get_srcSystem() == self.link.target_system:
                        armed = bool(m.base_mode & L.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                        self.safety.heartbeat(t, m.custom_mode, armed)
                elif m.type not in (L.mavlink.MAV_TYPE_GCS, L.mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                    self.other_heartbeats.append((m.type, m.autopilot))
                continue
            if not self.link.from_vehicle(m) or self.link.target_system == 0:
                continue
            if kind == "ATTITUDE":
                self.att = (m.time_boot_ms * 1e-3, float(m.yaw))
            elif kind == "LOCAL_POSITION_NED":
                self._position(t, m)
            elif kind == "COMMAND_ACK":
                self.acks[int(m.command)] = (int(m.result), t)

    def _position(self, t, m) -> None:
        stamp = m.time_boot_ms * 1e-3
        pos3 = np.array([m.x, m.y, m.z], np.float64)
        if self.att is None or abs(self.att[0] - stamp) > self.mission.timeouts.telemetry_stale_s:
            return  # no attitude for this fix: not a complete sample
        heading = (
            float(mavlink_yaw_to_heading(self.att[1])) if math.isfinite(self.att[1]) else math.nan
        )
        ok = self.safety.telemetry(t, pos3[:2], heading, stamp)
        if ok:
            self.pos3 = pos3
            self.new_fix = True
        if self.opt.log_telemetry:
            self.log.write(
                "telemetry", t, pos_ned=pos3, heading_rad=heading, stamp_s=stamp, accepted=ok
            )

    # ---- setup -----------------------------------------------------------------------
    def _pump(self, t_end: float, until, period_s: float = 0.02, action=None) -> bool:
        """Poll (and send our heartbeat) until ``until()`` is true or mission time
        ``t_end``; ``action(t)`` runs once per mission second (re-sending a request)."""
        next_hb = next_action = self.clock.now()
        while True:
            t = self.clock.now()
            self._ingest(t)
            if self._signal is not None:
                raise SetupError(
                    ExitCode.SIGTERM if self._signal == signal.SIGTERM else ExitCode.SIGINT,
                    "stopped by signal during setup (nothing was commanded)",
                )
            if until():
                return True
            if t >= t_end:
                return False
            if t >= next_hb:
                self.link.send_heartbeat()
                next_hb = t + 1.0
            if action is not None and t >= next_action:
                action(t)
                next_action = t + 1.0
            self.link.wait(min(period_s, self.clock.to_wall(min(next_hb, t_end) - t) + 1e-3))

    def _setup(self) -> None:
        tmo = self.mission.timeouts
        t0 = self.clock.now()
        self.print(f"waiting for an ArduSub HEARTBEAT on {self.link.url} ...")
        if not self._pump(
            t0 + tmo.heartbeat_wait_s, lambda: self.safety.last_heartbeat_s is not None
        ):
            extra = ""
            if self.other_heartbeats:
                mt, ap = self.other_heartbeats[-1]
                extra = (
                    f"; heard a HEARTBEAT of MAV_TYPE {mt}, autopilot {ap}, which is not ArduSub"
                )
            if self.link.signature_rejects:
                extra += (
                    f"; {self.link.signature_rejects} message(s) rejected for a missing or wrong "
                    "signature: the vehicle must sign with the same key"
                )
            raise SetupError(
                ExitCode.NO_VEHICLE,
                f"no ArduSub vehicle HEARTBEAT (MAV_TYPE_SUBMARINE, "
                f"ArduPilot) within {tmo.heartbeat_wait_s} s on {self.link.url}{extra}",
            )
        self.print(
            f"vehicle sysid {self.link.target_system}, mode "
            f"{L.MODE_NAMES.get(self.safety.custom_mode, self.safety.custom_mode)}, "
            f"{'armed' if self.safety.armed else 'disarmed'}"
        )
        interval = 1.0 / self.mission.telemetry_rate_hz

        def request_streams(_t):
            for msg_id in (L.MSG_LOCAL_POSITION_NED, L.MSG_ATTITUDE):
                self.link.request_message_interval(msg_id, interval)

        t1 = self.clock.now()
        if not self._pump(
            t1 + tmo.command_s, lambda: self.safety.last_fresh_s is not None, action=request_streams
        ):
            raise SetupError(
                ExitCode.SETUP_REFUSED,
                f"no plausible LOCAL_POSITION_NED + ATTITUDE telemetry within "
                f"{tmo.command_s} s after MAV_CMD_SET_MESSAGE_INTERVAL (ArduSub needs "
                "a position source, e.g. USBL or DVL, and an EKF origin)",
            )
        self.log.write(
            "setup",
            self.clock.now(),
            event="telemetry",
            pos_ned=self.safety.position_ned,
            heading_rad=self.safety.heading_rad,
        )
        if self.opt.dry_run:
            self.print("dry run: no mode change, no arming, no motion command will be sent")
            return
        if not self.safety.armed:
            if self.opt.arm:
                self.print("arming (--arm)")
                ok = self._pump(
                    self.clock.now() + tmo.command_s,
                    lambda: bool(self.safety.armed),
                    action=lambda _t: self.link.request_arm(True),
                )
                if not ok:
                    raise SetupError(
                        ExitCode.SETUP_REFUSED,
                        f"vehicle not armed {tmo.command_s} s "
                        f"after MAV_CMD_COMPONENT_ARM_DISARM ({self._ack_text(400)})",
                    )
            else:
                self.print(f"waiting up to {tmo.arm_wait_s} s for the pilot to arm (or pass --arm)")
                if not self._pump(
                    self.clock.now() + tmo.arm_wait_s, lambda: bool(self.safety.armed)
                ):
                    raise SetupError(
                        ExitCode.SETUP_REFUSED,
                        f"vehicle not armed within {tmo.arm_wait_s} s; arm it or pass --arm",
                    )
        if self.safety.custom_mode != L.GUIDED:
            self.acks.pop(L.mavlink.MAV_CMD_DO_SET_MODE, None)
            self.print("requesting GUIDED (custom mode 4)")

            def refused():
                a = self.acks.get(L.mavlink.MAV_CMD_DO_SET_MODE)
                return a is not None and a[0] not in (
                    L.mavlink.MAV_RESULT_ACCEPTED,
                    L.mavlink.MAV_RESULT_IN_PROGRESS,
                )

            self._pump(
                self.clock.now() + tmo.command_s,
                lambda: refused() or self.safety.custom_mode == L.GUIDED,
                action=lambda _t: self.link.request_mode(L.GUIDED),
            )
            if refused():
                raise SetupError(
                    ExitCode.SETUP_REFUSED,
                    f"vehicle refused GUIDED "
                    f"({self._ack_text(L.mavlink.MAV_CMD_DO_SET_MODE)}); ArduSub "
                    "needs a position estimate for GUIDED",
                )
            if self.safety.custom_mode != L.GUIDED:
                raise SetupError(
                    ExitCode.SETUP_REFUSED,
                    f"GUIDED not confirmed by HEARTBEAT within "
                    f"{tmo.command_s} s ({self._ack_text(L.mavlink.MAV_CMD_DO_SET_MODE)})",
                )
        if not self.safety.armed:
            raise SetupError(ExitCode.SETUP_REFUSED, "vehicle disarmed during setup")
        self.safety.engage()
        self.print("GUIDED confirmed from HEARTBEAT.custom_mode: starting the crossing")

    def _ack_text(self, command: int) -> str:
        a = self.acks.get(command)
        if a is None:
            return "no COMMAND_ACK"
        name = L.mavlink.enums["MAV_RESULT"].get(a[0])
        return f"COMMAND_ACK {name.name if name else a[0]}"

    # ---- commands --------------------------------------------------------------------
    def _depth_rate(self) -> float:
        m = self.mission
        if m.depth_m is None or self.pos3 is None:
            return 0.0
        return float(
            np.clip(
                m.depth_gain_per_s * (m.depth_m - self.pos3[2]),
                -m.max_depth_rate_mps,
                m.max_depth_rate_mps,
            )
        )

    def _send(self, t, cmd) -> None:
        """Send setpoint ``cmd = (vn, ve, yaw_rad)`` (never in a dry run)."""
        vd = self._depth_rate()
        if not self.opt.dry_run:
            self.link.send_velocity_yaw(cmd[0], cmd[1], vd, heading_to_mavlink_yaw(cmd[2]))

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
            url=self.link.url,
            signed=self.link.signed,
        )
        try:
            self._setup()
        except SetupError as e:
            return self._end(
                self.clock.now(), Verdict("none", "stopped", e.reason, e.code), send=False
            )
        return self._fly()

    def _fly(self) -> RunResult:
        m, cfg = self.mission, self.config
        t = self.clock.now()
        self.safety.start_time_s = t
        start_pos, start_heading = self.safety.position_ned.copy(), float(self.safety.heading_rad)
        self.log.write(
            "shadow",
            t,
            **shadow_run(self.policy, cfg, self.obstacles, self.radii, start_pos, start_heading),
        )
        period, sp_period = m.decision_period_s, 1.0 / m.setpoint_rate_hz
        next_decision = next_setpoint = next_hb = t
        prev_fix = start_pos
        cmd = self._stop_cmd()
        cmd_kind = "hold"
        gate_t = None
        while True:
            t = self.clock.now()
            self._ingest(t)
            if self._signal is not None:
                self.safety.request_stop(t, self._signal)
            if t >= next_hb:
                self.link.send_heartbeat()
                next_hb = t + 1.0
            if self.new_fix:
                self.new_fix = False
                fix = self.safety.position_ned
                if gate_t is None:
                    code = int(
                        task.classify(
                            cfg,
                            prev_fix.astype(np.float32),
                            fix.astype(np.float32),
                            self.obstacles,
                            self.radii,
                        )
                    )
                    if code == task.SUCCESS:
                        gate_t = t
                        self.print(f"gate reached at {fix.round(2).tolist()}: stopping and holding")
                        self.log.write("gate", t, pos_ned=fix)
                prev_fix = fix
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
            if v.terminal:
                return self._end(t, v, send=v.command == "stop")
            if gate_t is not None:
                new, kind = self._stop_cmd(), "gate-hold"
                if t - gate_t >= self.opt.hold_at_gate_s:
                    self._send(t, new)
                    v = self.safety.finish(t, "gate reached: holding", ExitCode.GATE_REACHED)
                    return self._end(t, v, send=True, gate=True)
            elif v.command == "hold":
                new, kind = self._stop_cmd(), "hold"
                next_decision = t  # decide again as soon as telemetry is usable
            else:
                if t >= next_decision:
                    d = decide(
                        self.policy,
                        cfg,
                        self.obstacles,
                        self.radii,
                        self.safety.position_ned,
                        self.safety.heading_rad,
                    )
                    self.decisions += 1
                    vn, ve = (
                        m.speed_mps * math.cos(d.target_heading_rad),
                        m.speed_mps * math.sin(d.target_heading_rad),
                    )
                    cmd = (vn, ve, d.target_heading_rad)
                    self.log.write(
                        "decision",
                        t,
                        index=self.decisions,
                        pos_ned=self.pos3,
                        heading_rad=self.safety.heading_rad,
                        obs=d.obs,
                        action=d.action,
                        probs=d.probs,
                        delta_theta_rad=d.delta_theta_rad,
                        target_heading_rad=d.target_heading_rad,
                        command={
                            "vn": vn,
                            "ve": ve,
                            "vd": self._depth_rate(),
                            "yaw_rad": heading_to_mavlink_yaw(d.target_heading_rad),
                        },
                        compute_us=d.compute_us,
                        dry_run=self.opt.dry_run,
                    )
                    next_decision = max(next_decision + period, t + 0.5 * period)
                    next_setpoint = t  # send the new setpoint now
                    cmd_kind = None
                new, kind = cmd, "motion"
            if kind != cmd_kind:
                self.log.write(
                    "command",
                    t,
                    mode=kind,
                    vn=new[0],
                    ve=new[1],
                    yaw_rad=new[2],
                    sent=not self.opt.dry_run,
                )
                cmd_kind = kind
                next_setpoint = t
            if t >= next_setpoint:
                self._send(t, new)
                next_setpoint = t + sp_period
            nxt = min(next_setpoint, next_hb, next_decision if kind == "motion" else next_setpoint)
            self.link.wait(min(0.02, self.clock.to_wall(nxt - t)))

    def _end(self, t, v: Verdict, send: bool, gate: bool = False) -> RunResult:
        self.finished = True
        if send and not self.opt.dry_run and self.safety.engaged:
            stop = self._stop_cmd()
            for _ in range(3):  # UDP may drop one; a zero-velocity setpoint is idempotent
                self._send(t, stop)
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
        )
        level = "done" if v.exit_code == ExitCode.GATE_REACHED else "stopped"
        self.print(f"{level}: {v.reason} (exit {int(v.exit_code)} {v.exit_code.name})")
        return RunResult(v.exit_code, v.reason, self.decisions, self.log.path, gate)
