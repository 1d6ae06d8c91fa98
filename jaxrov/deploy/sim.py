"""A simulated ArduSub vehicle: a MAVLink peer with the behaviour the loop relies on.

``python -m jaxrov.deploy.sim --connect udpout:127.0.0.1:14550`` (the default: it sends to a
loop listening with ``--connect udpin:0.0.0.0:14550``, as a BlueOS vehicle does), or
``--connect udpin:127.0.0.1:14551`` to wait for the loop to call it.

What it does, as ArduSub does (see :mod:`jaxrov.deploy.link` for the sources checked):

* HEARTBEAT at 1 Hz as ``MAV_TYPE_SUBMARINE`` / ``MAV_AUTOPILOT_ARDUPILOTMEGA``, the mode
  in ``custom_mode``, ``MAV_MODE_FLAG_SAFETY_ARMED`` when armed; starts in MANUAL, disarmed.
* ``MAV_CMD_DO_SET_MODE`` (COMMAND_LONG) and ``SET_MODE`` -> COMMAND_ACK for
  MAV_CMD_DO_SET_MODE; GUIDED is refused (``MAV_RESULT_FAILED``) without a position estimate.
* ``MAV_CMD_COMPONENT_ARM_DISARM`` -> COMMAND_ACK; ``MAV_CMD_SET_MESSAGE_INTERVAL`` ->
  COMMAND_ACK, then LOCAL_POSITION_NED / ATTITUDE at the requested interval (-1 stops it).
* ``SET_POSITION_TARGET_LOCAL_NED`` only in GUIDED and armed, in a local/body NED frame, with
  ArduSub's type_mask groups (position ignored + velocity used + acceleration ignored ->
  velocity control; no acceleration-ignore bit -> silently dropped); the yaw field is used
  unless ignored; the guided velocity is zeroed 3 s after the last setpoint.
* Kinematics: horizontal velocity follows the target with an acceleration limit, capped
  speed; yaw turns towards its target at a yaw-rate limit; depth likewise. Optional drift
  current (added to the ground velocity), USBL-like position noise (first-order
  Gauss-Markov) and telemetry dropouts, and required MAVLink 2 signing (unsigned or
  wrongly signed input is rejected and counted).

The rough harbour (``SimParams.harbour``, a :class:`jaxrov.disturbance.DisturbanceParams`;
flags ``--sim-*`` on this module and on ``deploy.run --sim``): one episode is drawn at start
(:func:`jaxrov.disturbance.sample_episode`, NumPy, seeded). At every USBL update
(``usbl_rate_hz``, default 1 Hz: the low end of a Water Linked-class USBL's 1-4 Hz)
:func:`jaxrov.disturbance.step_fix` draws what the positioning system reports: the error
``fix - truth`` (i.i.d. noise, the AR(1) bias, a multipath jump with ``outlier_prob``) is
held until the next update, while ArduSub keeps re-publishing LOCAL_POSITION_NED at the
requested interval as truth + that error (its EKF carries the relative motion between USBL
fixes); a dropout (``dropout_prob``, up to ``dropout_max_steps`` updates) publishes *no*
LOCAL_POSITION_NED until the next good update, as a USBL gap looks on the link (ATTITUDE goes
on: the compass is on the vehicle). The fix latency (``fix_latency_s``, one value per episode)
makes every LOCAL_POSITION_NED the pose of that long ago, stamped with that moment's
``time_boot_ms`` (ATTITUDE keeps the present's stamp: the loop reads the fix's age from the
two). ATTITUDE's yaw gets compass noise
(``heading_fix_noise_std_rad``, drawn per message). The true motion gets the speed mismatch
(thrust gives ``speed_factor`` x the commanded velocity) and the current (the episode's mean
plus its AR(1) wander, updated per USBL update with :func:`jaxrov.disturbance.drift`'s
formula), added to the ground velocity. ``heading_exec_noise_std_rad`` and the obstacle
count/radius ranges are not used here: yaw follows its own rate-limited controller, and the
obstacles are the mission's. The truth stays on this side (:attr:`SimulatedSub.track`,
:attr:`SimulatedSub.usbl_log`, :meth:`SimulatedSub.write_truth`); the loop only sees the link.

Fault injection for tests (attributes/methods of :class:`SimulatedSub`): :meth:`kill`,
``freeze`` (telemetry stops, heartbeat goes on), ``repeat`` (the same sample is re-sent
with the same timestamp), ``nan`` (NaN north/east), ``override`` (a field of the reported
fix, ``x y z yaw``, replaced by a value: NaN, inf, 1e30...), ``jump_ned`` (an offset on
reported positions), ``clock_offset_s`` (added to ``time_boot_ms``),
:meth:`restart_clock` (``time_boot_ms`` restarts from 0, as after an autopilot reboot),
:meth:`future_frame` (one fix stamped far ahead), :meth:`pilot_mode` (the pilot switches
mode), :meth:`send_as` (a frame packed with any system/component id, sent from the
vehicle's own address), :meth:`send_raw` (bytes). :class:`SecondSender` is another
MAVLink peer on another address; :class:`LinkFuzzer` sends random, truncated, bit-flipped,
MAVLink 1, foreign-id and implausible frames from the vehicle's address. Every setpoint
that arrives, accepted or not, is kept in ``raw_setpoints`` (the envelope checks).
Every time in here is *mission* time: wall time multiplied by ``time_scale``.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import sys
import threading
import time

import numpy as np

from jaxrov import disturbance, grid
from jaxrov.deploy import cli, link
from jaxrov.deploy.link import mavlink

GUIDED_VEL_TIMEOUT_S = 3.0  # ArduSub GUIDED_VEL_TIMEOUT_MS


@dataclasses.dataclass
class SimParams:
    """Vehicle and environment model. Speeds m/s, angles rad, times s (mission time)."""

    start_ned: tuple = (1.0, 10.0, 0.0)
    start_heading_rad: float = 0.0
    max_speed_mps: float = 1.0
    max_accel_mps2: float = 0.5
    max_yaw_rate_rps: float = math.radians(60.0)
    max_depth_rate_mps: float = 0.3
    current_ned_mps: tuple = (0.0, 0.0)
    position_noise_m: float = 0.0
    noise_correlation_s: float = 2.0
    dropout_rate_per_s: float = 0.0
    dropout_duration_s: tuple = (0.5, 2.0)
    has_position: bool = True
    arm_refused: bool = False  # arming checks fail: MAV_CMD_COMPONENT_ARM_DISARM refused
    physics_dt_s: float = 0.02
    seed: int = 0
    #: the rough harbour (:mod:`jaxrov.disturbance`, NumPy): None = off. One episode is
    #: drawn at start (seeded by ``seed``); see :class:`SimulatedSub` for what it does.
    harbour: disturbance.DisturbanceParams | None = None
    #: USBL update rate: a new position error (noise, bias, multipath, dropout) per update
    usbl_rate_hz: float = 1.0


class SimulatedSub:
    """The simulated vehicle. ``start()`` runs it in a thread; ``run()`` in the caller."""

    def __init__(
        self,
        url: str = "udpin:127.0.0.1:0",
        params: SimParams | None = None,
        time_scale: float = 1.0,
        signing_key: bytes | None = None,
        system_id: int = 1,
    ):
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.p = params or SimParams()
        self.time_scale = float(time_scale)
        self.conn = link.mavutil.mavlink_connection(
            url, source_system=system_id, source_component=1, dialect="ardupilotmega"
        )
        self.require_signing = signing_key is not None
        if signing_key is not None:
            self.conn.setup_signing(
                signing_key,
                sign_outgoing=True,
                allow_unsigned_callback=None,
                initial_timestamp=link.signing_timestamp(),
            )
        self.rng = np.random.default_rng(self.p.seed)
        self._init_harbour()
        self.lock = threading.Lock()
        # vehicle state
        self.pos = np.asarray(self.p.start_ned, np.float64).copy()
        self.vel = np.zeros(3)
        self.yaw = float(self.p.start_heading_rad)
        self.custom_mode = link.ARDUSUB_MODES["MANUAL"]
        self.armed = False
        self.target_vel = np.zeros(3)
        self.target_yaw: float | None = None
        self.last_setpoint_s = -1e9
        self.noise = np.zeros(2)
        self.dropout_until_s = -1.0
        self.intervals = {}  # message id -> interval s
        self._next_send = {}
        # faults
        self.freeze = False
        self.repeat = False
        self.nan = False
        self.override: dict = {}  # field (x, y, z, yaw) -> reported value
        self.jump_ned = np.zeros(2)
        self.clock_offset_s = 0.0
        self._boot_s = 0.0  # mission time at which time_boot_ms was 0
        self._future: list = []  # pending one-off far-future frames (seconds ahead)
        self._killed = False
        self.killed_at_s = None
        self.freeze_at_s = None
        self._stop = threading.Event()
        self._thread = None
        self._last_tel = None
        # statistics for tests
        self.stats = {
            "setpoints_accepted": 0,
            "setpoints_ignored_mode": 0,
            "setpoints_ignored_mask": 0,
            "setpoints_ignored_frame": 0,
            "rejected_signature": 0,
            "bad_data": 0,
            "mode_requests": 0,
            "arm_requests": 0,
            "interval_requests": 0,
            "peer_heartbeats": 0,
            "setpoints_misaddressed": 0,
        }
        self.nonzero_setpoints = 0
        self.peer_heartbeat_types = set()
        self.track = []  # (t, n, e, d, yaw, mode, armed)
        self.setpoint_log = []  # (t, vn, ve, vd, yaw) of every accepted setpoint
        # (t, vx, vy, vz, yaw, type_mask, target_system, target_component) of every
        # SET_POSITION_TARGET_LOCAL_NED received, whatever happened to it
        self.raw_setpoints = []
        self.system_id = system_id
        self.heartbeat_times = []  # t of every HEARTBEAT sent
        self.mode_log = []  # (t, mode, source) of every mode change
        self._t0_wall = time.monotonic()

    # ---- the rough harbour ---------------------------------------------------------------
    def _init_harbour(self) -> None:
        p = self.p
        self.episode = None
        self.current = np.zeros(2)  # the harbour current now (m/s), on top of current_ned_mps
        self.speed_factor = 1.0
        self.fix_error = np.zeros(2)  # fix - truth of the last good USBL update (held)
        self.usbl_dropout = False  # True: no LOCAL_POSITION_NED until the next good update
        self.usbl_log: list = []  # (t, true n, e, fix n, e, valid) per USBL update
        self.fix_latency_s = 0.0  # a position fix reports the pose this long ago
        self._next_usbl: float | None = None
        if p.harbour is None:
            return
        rate = p.usbl_rate_hz
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 0.1 <= rate <= 10.0):
            raise ValueError(f"usbl_rate_hz must lie in [0.1, 10] Hz, got {rate!r}")
        params = disturbance.validate(p.harbour)
        self._h_rng = np.random.default_rng([int(p.seed), 12])  # apart from the legacy noise
        self._usbl_dt = 1.0 / float(rate)
        self.episode = disturbance.sample_episode(self._h_rng, params, self._usbl_dt)
        self.fix_state = disturbance.init_fix_state(self.episode)
        self.current = np.asarray(self.episode.current0_ned_mps, np.float64)
        self.speed_factor = float(self.episode.speed_factor)
        self.fix_latency_s = float(self.episode.fix_latency_s)

    def _usbl(self, t: float) -> None:
        """One USBL update when due: a new held fix error (or a dropout), the current's
        wander one step on."""
        if self.episode is None or (self._next_usbl is not None and t < self._next_usbl):
            return
        nxt = (t if self._next_usbl is None else self._next_usbl) + self._usbl_dt
        self._next_usbl = nxt if nxt > t else t + self._usbl_dt
        with self.lock:
            truth = self.pos[:2].astype(np.float32)
            yaw = np.float32(self.yaw)
        ep, f32 = self.episode, np.float32
        fix, _, valid, self.fix_state = disturbance.step_fix(
            self._h_rng, ep, self.fix_state, truth, yaw
        )
        _, _, cur = disturbance.drift(
            self._h_rng, ep, self.current.astype(f32), truth, yaw, f32(0.0), 0.0, self._usbl_dt
        )
        with self.lock:
            if bool(valid):
                self.fix_error = np.asarray(fix, np.float64) - np.asarray(truth, np.float64)
            self.usbl_dropout = not bool(valid)
            self.current = np.asarray(cur, np.float64)
        self.usbl_log.append((t, *truth.tolist(), *np.asarray(fix).tolist(), bool(valid)))

    def write_truth(self, path) -> str:
        """The simulator's own truth log (JSONL), for ``deploy.report --truth``: a header,
        then every physics sample (``track``: t, stamp_s on the vehicle's clock as sent in
        ``time_boot_ms``, pos_ned, yaw) and every USBL update (``usbl``)."""
        import json

        boot, off = self._boot_s, self.clock_offset_s
        head = {
            "kind": "truth_start",
            "harbour": None if self.p.harbour is None else disturbance.as_dict(self.p.harbour),
            "episode": None
            if self.episode is None
            else {k: np.asarray(v).tolist() for k, v in self.episode._asdict().items()},
            "usbl_rate_hz": self.p.usbl_rate_hz,
            "seed": self.p.seed,
        }
        with open(path, "w") as f:
            f.write(json.dumps(head) + "\n")
            for t, n, e, d, yaw, *_ in list(self.track):
                rec = {"kind": "track", "t": t, "stamp_s": t - boot + off}
                rec.update(pos_ned=[n, e, d], yaw=yaw)
                f.write(json.dumps(rec) + "\n")
            for t, tn, te, fn, fe, valid in list(self.usbl_log):
                rec = {"kind": "usbl", "t": t, "stamp_s": t - boot + off, "truth_ned": [tn, te]}
                rec.update(fix_ned=[fn, fe], valid=valid)
                f.write(json.dumps(rec) + "\n")
        return str(path)

    # ---- time ------------------------------------------------------------------------
    def now(self) -> float:
        return (time.monotonic() - self._t0_wall) * self.time_scale

    @property
    def local_port(self) -> int:
        return self.conn.port.getsockname()[1]

    def time_boot_ms(self, t=None) -> int:
        t = self.now() if t is None else t
        return int(max(0.0, t - self._boot_s + self.clock_offset_s) * 1000) & 0xFFFFFFFF

    def restart_clock(self) -> None:
        """``time_boot_ms`` restarts from 0 (the clock side of an autopilot reboot)."""
        self._boot_s = self.now()

    def future_frame(self, ahead_s: float = 3600.0) -> None:
        """Send one LOCAL_POSITION_NED + ATTITUDE pair stamped ``ahead_s`` in the future."""
        self._future.append(float(ahead_s))

    def send_as(self, msg, system: int, component: int = 1, mavlink1: bool = False) -> None:
        """Pack ``msg`` (a pymavlink message object) as system/component, unsigned, and send
        it from the vehicle's own socket (a spoofer on the vehicle's address)."""
        mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        self.send_raw(bytes(msg.pack(mav, force_mavlink1=mavlink1)))

    # ---- control of the thread -------------------------------------------------------
    def start(self) -> SimulatedSub:
        self._thread = threading.Thread(target=self.run, name="SimulatedSub", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001
            pass

    def kill(self) -> None:
        """The vehicle dies: nothing is sent or received any more."""
        self.killed_at_s = self.now()
        self._killed = True

    def set_freeze(self, on: bool = True) -> None:
        """Telemetry stops (heartbeats go on); records the time for the latency benchmark."""
        self.freeze_at_s = self.now() if on else None
        self.freeze = on

    def pilot_mode(self, mode: int | str) -> None:
        """The pilot switches the mode from the joystick (no ACK goes to the loop)."""
        with self.lock:
            self.custom_mode = link.ARDUSUB_MODES[mode] if isinstance(mode, str) else int(mode)
            self.mode_log.append((self.now(), self.custom_mode, "pilot"))

    def send_raw(self, data: bytes) -> None:
        try:
            self.conn.write(data)
        except Exception:  # noqa: BLE001
            pass

    # ---- main loop ---------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        t_prev = self.now()
        next_hb = t_prev
        while not self._stop.is_set():
            t = self.now()
            if duration_s is not None and t > duration_s:
                break
            if self._killed:
                time.sleep(0.01)
                continue
            self._receive(t)
            with self.lock:
                self._physics(t_prev, t)
            self._usbl(t)
            t_prev = t
            if t >= next_hb:
                self._send_heartbeat()
                next_hb = t + 1.0
            self._send_telemetry(t)
            try:
                self.conn.select(self.p.physics_dt_s / self.time_scale)
            except Exception:  # noqa: BLE001
                time.sleep(0.002)

    def _receive(self, t):
        for m in link.receive(self.conn, 200):
            try:
                self._handle(t, m)
            except Exception:  # noqa: BLE001
                self.stats["bad_data"] += 1

    def _ack(self, command, result):
        try:
            self.conn.mav.command_ack_send(command, result)
        except Exception:  # noqa: BLE001
            pass

    def _set_mode(self, mode: int) -> int:
        self.stats["mode_requests"] += 1
        if mode not in link.MODE_NAMES:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if mode == link.GUIDED and not self.p.has_position:
            return mavlink.MAV_RESULT_FAILED  # ModeGuided::init needs position_ok()
        with self.lock:
            if mode == link.GUIDED and self.custom_mode != link.GUIDED:
                self.target_vel[:] = 0.0  # GUIDED starts holding position
                self.target_yaw = None
            self.custom_mode = mode
            self.mode_log.append((self.now(), mode, "command"))
        return mavlink.MAV_RESULT_ACCEPTED

    def _handle(self, t, m):
        kind = m.get_type()
        if kind == "BAD_DATA":
            self.stats["bad_data"] += 1
            if "signature" in str(getattr(m, "reason", "")).lower():
                self.stats["rejected_signature"] += 1
            return
        if kind == "HEARTBEAT":
            self.stats["peer_heartbeats"] += 1
            self.peer_heartbeat_types.add(int(m.type))
            return
        if kind == "SET_MODE":
            if not m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self._ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_UNSUPPORTED)
            else:
                self._ack(mavlink.MAV_CMD_DO_SET_MODE, self._set_mode(int(m.custom_mode)))
            return
        if kind == "COMMAND_LONG":
            cmd = m.command
            if cmd == mavlink.MAV_CMD_DO_SET_MODE:
                if not int(m.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                    self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)
                else:
                    self._ack(cmd, self._set_mode(int(m.param2)))
            elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self.stats["arm_requests"] += 1
                if m.param1 > 0.5 and self.p.arm_refused:
                    self._ack(cmd, mavlink.MAV_RESULT_FAILED)
                    return
                with self.lock:
                    self.armed = m.param1 > 0.5
                    if not self.armed:
                        self.target_vel[:] = 0.0
                self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
            elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.stats["interval_requests"] += 1
                msg_id, us = int(m.param1), float(m.param2)
                if msg_id not in (link.MSG_LOCAL_POSITION_NED, link.MSG_ATTITUDE):
                    self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)
                    return
                if us < 0:
                    self.intervals.pop(msg_id, None)
                else:
                    self.intervals[msg_id] = 0.25 if us == 0 else us * 1e-6  # 0: default rate
                    self._next_send[msg_id] = t
                self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
            else:
                self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)
            return
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(t, m)

    def _handle_setpoint(self, t, m):
        self.raw_setpoints.append(
            (
                t,
                float(m.vx),
                float(m.vy),
                float(m.vz),
                float(m.yaw),
                int(m.type_mask),
                int(m.target_system),
                int(m.target_component),
            )
        )
        if m.target_system not in (0, self.system_id):
            self.stats["setpoints_misaddressed"] += 1
            return
        with self.lock:
            if self.custom_mode != link.GUIDED:
                self.stats["setpoints_ignored_mode"] += 1
                return
            if m.coordinate_frame not in (
                mavlink.MAV_FRAME_LOCAL_NED,
                mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
                mavlink.MAV_FRAME_BODY_NED,
                mavlink.MAV_FRAME_BODY_OFFSET_NED,
                mavlink.MAV_FRAME_BODY_FRD,
            ):
                self.stats["setpoints_ignored_frame"] += 1
                return
            mask = int(m.type_mask)
            pos_ignore, vel_ignore = bool(mask & link.POS_IGNORE), bool(mask & link.VEL_IGNORE)
            acc_ignore, yaw_ignore = bool(mask & link.ACC_IGNORE), bool(mask & link.YAW_IGNORE)
            if not (pos_ignore and not vel_ignore and acc_ignore):
                # position targets are not modelled; anything else ArduSub drops silently
                self.stats["setpoints_ignored_mask"] += 1
                return
            v = np.array([m.vx, m.vy, m.vz], np.float64)
            if not np.all(np.isfinite(v)):
                self.stats["setpoints_ignored_mask"] += 1
                return
            if m.coordinate_frame in (
                mavlink.MAV_FRAME_BODY_NED,
                mavlink.MAV_FRAME_BODY_OFFSET_NED,
                mavlink.MAV_FRAME_BODY_FRD,
            ):
                c, s = math.cos(self.yaw), math.sin(self.yaw)
                v[:2] = [c * v[0] - s * v[1], s * v[0] + c * v[1]]
            self.target_vel = v
            if not yaw_ignore and math.isfinite(m.yaw):
                rel = m.coordinate_frame == mavlink.MAV_FRAME_BODY_OFFSET_NED
                self.target_yaw = (self.yaw + m.yaw) if rel else float(m.yaw)
            self.last_setpoint_s = t
            self.stats["setpoints_accepted"] += 1
            self.setpoint_log.append((t, float(v[0]), float(v[1]), float(v[2]), float(m.yaw)))
            if np.linalg.norm(v[:2]) > 1e-6:
                self.nonzero_setpoints += 1

    def _physics(self, t0, t1):
        p = self.p
        dt_total = max(0.0, t1 - t0)
        n = max(1, int(math.ceil(dt_total / p.physics_dt_s)))
        dt = dt_total / n
        for _ in range(n):
            guided = self.custom_mode == link.GUIDED and self.armed
            if guided and t1 - self.last_setpoint_s > GUIDED_VEL_TIMEOUT_S:
                self.target_vel = np.zeros(3)  # ArduSub: velocity times out after 3 s
            target = self.target_vel if guided else np.zeros(3)
            # horizontal velocity: acceleration-limited tracking, speed cap
            dv = self.speed_factor * target[:2] - self.vel[:2]  # thrust: speed mismatch
            nd = np.linalg.norm(dv)
            lim = p.max_accel_mps2 * dt
            if nd > lim:
                dv *= lim / nd
            vh = self.vel[:2] + dv
            sp = np.linalg.norm(vh)
            if sp > p.max_speed_mps:
                vh *= p.max_speed_mps / sp
            vz = float(np.clip(target[2], -p.max_depth_rate_mps, p.max_depth_rate_mps))
            self.vel = np.array([vh[0], vh[1], vz])
            if guided and self.target_yaw is not None:
                err = (self.target_yaw - self.yaw + math.pi) % (2 * math.pi) - math.pi
                step = p.max_yaw_rate_rps * dt
                self.yaw += float(np.clip(err, -step, step))
                self.yaw = (self.yaw + math.pi) % (2 * math.pi) - math.pi
            drift = np.array(
                [
                    p.current_ned_mps[0] + self.current[0],
                    p.current_ned_mps[1] + self.current[1],
                    0.0,
                ]
            )
            self.pos = self.pos + (self.vel + drift) * dt
        # USBL-like noise: first-order Gauss-Markov, stationary std position_noise_m
        if p.position_noise_m > 0 and dt_total > 0:
            a = math.exp(-dt_total / p.noise_correlation_s)
            self.noise = a * self.noise + math.sqrt(
                1 - a * a
            ) * p.position_noise_m * self.rng.normal(size=2)
        if p.dropout_rate_per_s > 0 and t1 > self.dropout_until_s:
            if self.rng.random() < p.dropout_rate_per_s * dt_total:
                self.dropout_until_s = t1 + self.rng.uniform(*p.dropout_duration_s)
        self.track.append((t1, *self.pos.tolist(), self.yaw, self.custom_mode, self.armed))

    def _send_heartbeat(self):
        base = (
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if self.custom_mode == link.GUIDED:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        self.heartbeat_times.append(self.now())
        try:
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_SUBMARINE,
                mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                base,
                self.custom_mode,
                state,
            )
        except Exception:  # noqa: BLE001
            pass

    def _send_telemetry(self, t):
        if self.freeze or t < self.dropout_until_s:
            return
        while self._future:
            ahead = self._future.pop(0)
            with self.lock:
                pos, vel, yaw = self.pos.copy(), self.vel.copy(), self.yaw
            stamp = self.time_boot_ms(t + ahead)
            self._send_fix(stamp, pos, vel, yaw, both=True)
        for msg_id, interval in list(self.intervals.items()):
            if t < self._next_send.get(msg_id, 0.0):
                continue
            self._next_send[msg_id] = max(self._next_send.get(msg_id, t) + interval, t)
            is_pos = msg_id == link.MSG_LOCAL_POSITION_NED
            if is_pos and self.usbl_dropout:
                continue  # a USBL gap: no position to publish (the compass goes on)
            if self.repeat and self._last_tel is not None:
                stamp, pos, vel, yaw = self._last_tel
            else:
                lag = self.fix_latency_s if is_pos else 0.0
                with self.lock:
                    # a late fix: the pose (and its stamp) of ``lag`` seconds ago
                    pos = self._pose_at(t - lag) if lag > 0.0 else self.pos.copy()
                    pos[:2] += self.noise + self.jump_ned + self.fix_error
                    if self.nan:
                        pos[:2] = np.nan
                    vel, yaw = self.vel.copy(), self.yaw
                    sigma_h = (
                        0.0 if self.episode is None else self.episode.heading_fix_noise_std_rad
                    )
                    if float(sigma_h) > 0.0:
                        yaw = float(grid.wrap_angle(yaw + float(sigma_h) * self._h_rng.normal()))
                    for i, k in enumerate("xyz"):
                        if k in self.override:
                            pos[i] = self.override[k]
                    yaw = self.override.get("yaw", yaw)
                stamp = self.time_boot_ms(t - lag)
                self._last_tel = (stamp, pos, vel, yaw)
            self._send_fix(stamp, pos, vel, yaw, position=is_pos)

    def _pose_at(self, t: float) -> np.ndarray:
        """The true position at time ``t`` (the physics sample at or before it; the first
        one before the track starts)."""
        i = bisect.bisect_right(self.track, t, key=lambda r: r[0])
        row = self.track[max(i - 1, 0)] if self.track else None
        return self.pos.copy() if row is None else np.asarray(row[1:4], np.float64)

    def _send_fix(self, stamp, pos, vel, yaw, position=True, both=False):
        try:
            if both or not position:
                self.conn.mav.attitude_send(stamp, 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
            if both or position:
                self.conn.mav.local_position_ned_send(stamp, *pos.tolist(), *vel.tolist())
        except Exception:  # noqa: BLE001
            pass


class SecondSender:
    """Another MAVLink peer on another UDP address (a spoofer, a second GCS), sending to
    ``port`` on 127.0.0.1 as system/component ``system``/``component``."""

    def __init__(self, port: int, system: int = 1, component: int = 1):
        self.conn = link.mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}",
            source_system=system,
            source_component=component,
            dialect="ardupilotmega",
        )
        self.sent = 0

    def heartbeat(self, mode: int | str = "MANUAL", armed: bool = True) -> None:
        mode = link.ARDUSUB_MODES[mode] if isinstance(mode, str) else int(mode)
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        self.conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_SUBMARINE,
            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base,
            mode,
            mavlink.MAV_STATE_ACTIVE,
        )
        self.sent += 1

    def fix(self, stamp_ms: int, ned, yaw: float = 0.0) -> None:
        self.conn.mav.attitude_send(stamp_ms, 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
        self.conn.mav.local_position_ned_send(stamp_ms, *[float(x) for x in ned], 0.0, 0.0, 0.0)
        self.sent += 2

    def close(self) -> None:
        self.conn.close()


class LinkFuzzer:
    """Hostile and broken frames from the vehicle's own address (the hardest place: address
    pinning cannot help there). :meth:`burst` sends one frame of a random kind and counts it
    in :attr:`sent` by kind:

    * ``random``: random bytes; ``truncated``: a valid frame cut short; ``bitflip``: a valid
      frame with one to four distinct bits flipped; ``mavlink1``: a valid frame in MAVLink 1
      (a fix, an ACK, or a heartbeat with the vehicle's true state);
    * ``foreign``: HEARTBEAT / fix / ACK frames from another system or component id;
    * ``implausible``: a fix from the vehicle's ids with a NaN, inf, 1e30 or jumped field,
      or a time stamp far ahead, far behind or repeated.

    Spoofed vehicle heartbeats with a non-GUIDED mode are left out unless
    ``spoof_heartbeats``: one of those ends the mission by design (exit 9; without signing,
    anyone on the link can stop it)."""

    KINDS = ("random", "truncated", "bitflip", "mavlink1", "foreign", "implausible")

    def __init__(self, sim: SimulatedSub, seed: int = 0, spoof_heartbeats: bool = False):
        self.sim, self.rng = sim, np.random.default_rng(seed)
        self.spoof_heartbeats = spoof_heartbeats
        self.sent = {k: 0 for k in self.KINDS}

    def _fix_msgs(self, stamp_ms, pos, yaw):
        stamp_ms = int(stamp_ms) & 0xFFFFFFFF
        return [
            mavlink.MAVLink_attitude_message(stamp_ms, 0.0, 0.0, yaw, 0.0, 0.0, 0.0),
            mavlink.MAVLink_local_position_ned_message(stamp_ms, *pos, 0.0, 0.0, 0.0),
        ]

    def _valid(self):
        sim, r = self.sim, self.rng
        with sim.lock:
            pos, yaw = [float(x) for x in sim.pos], float(sim.yaw)
            mode, armed = sim.custom_mode, sim.armed
        if self.spoof_heartbeats:  # a forged MANUAL heartbeat: the pilot "took over"
            mode, armed = link.ARDUSUB_MODES["MANUAL"], True
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        stamp = sim.time_boot_ms()
        choices = self._fix_msgs(stamp, pos, yaw) + [
            mavlink.MAVLink_command_ack_message(int(r.integers(0, 600)), int(r.integers(0, 10))),
            # without spoofing: the vehicle's true state, so a frame that survives intact
            # (two flips of one bit cancel) says nothing new
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, 3, 3
            ),
        ]
        return choices[int(r.integers(0, len(choices)))]

    def burst(self) -> str:
        sim, r = self.sim, self.rng
        kind = self.KINDS[int(r.integers(0, len(self.KINDS)))]
        mav = mavlink.MAVLink(None, srcSystem=sim.system_id, srcComponent=1)
        if kind == "random":
            sim.send_raw(r.integers(0, 256, size=int(r.integers(1, 300)), dtype=np.uint8).tobytes())
        elif kind in ("truncated", "bitflip"):
            frame = bytearray(self._valid().pack(mav))
            if kind == "truncated":
                frame = frame[: int(r.integers(1, len(frame)))]
            else:
                bits = r.choice(8 * len(frame), size=int(r.integers(1, 5)), replace=False)
                for b in bits:  # distinct bits: the frame really is corrupted
                    frame[int(b) // 8] ^= 1 << (int(b) % 8)
            sim.send_raw(bytes(frame))
        elif kind == "mavlink1":
            sim.send_as(self._valid(), sim.system_id, 1, mavlink1=True)
        elif kind == "foreign":
            system = int(r.integers(1, 256))
            component = int(r.integers(2, 256)) if system == sim.system_id else 1
            msg = self._valid()
            sim.send_as(msg, system, component)
        else:
            self._implausible()
        self.sent[kind] += 1
        return kind

    def _implausible(self):
        sim, r = self.sim, self.rng
        with sim.lock:
            pos, yaw = [float(x) for x in sim.pos], float(sim.yaw)
        stamp = sim.time_boot_ms()
        bad = [math.nan, math.inf, -math.inf, 1e30, -1e30]
        how = int(r.integers(0, 6))
        if how <= 2:  # a bad value in x, y or z (or yaw)
            field = int(r.integers(0, 4))
            value = bad[int(r.integers(0, len(bad)))]
            if field == 3:
                yaw = value
            else:
                pos[field] = value
        elif how == 3:  # a jump
            pos[int(r.integers(0, 2))] += float(r.choice([-1, 1]) * r.uniform(5, 500))
        elif how == 4:  # far ahead / far behind
            stamp += int(r.choice([-1, 1]) * r.uniform(5e3, 4e9))
        else:  # the same stamp as a real one just sent
            stamp = sim._last_tel[0] if sim._last_tel else stamp
        for m in self._fix_msgs(stamp, pos, yaw):
            sim.send_as(m, sim.system_id, 1)

    @property
    def total(self) -> int:
        return sum(self.sent.values())


def simulated_run(
    mission,
    policy,
    *,
    time_scale: float = 10.0,
    params: SimParams | None = None,
    vehicle_signing_key: bytes | None = None,
    signing_key: bytes | None = None,
    options=None,
    log_path=None,
    during=None,
    join_timeout_s: float = 120.0,
    vehicle_system: int = 1,
    sim_system: int | None = None,
    action_filter=None,
    subscribers=(),
    estimator="auto",
    sonar_harbour: str | None = None,
):
    """Fly ``policy`` on ``mission`` against a :class:`SimulatedSub` over UDP loopback
    (127.0.0.1, ephemeral port), the way ``run --sim`` does, for tests and notebooks.

    ``during(sim, runner)`` runs in a second thread alongside the loop (fault injection).
    The loop pins system ``vehicle_system``; the simulated vehicle is system ``sim_system``
    (default: the same). ``action_filter`` and ``subscribers`` go to the runner and its log.
    ``estimator``: a :class:`~jaxrov.deploy.estimate.VehicleEstimator`, or a choice for
    :func:`~jaxrov.deploy.estimate.resolve` (``auto``: policy meta, mission, passthrough).
    A sonar policy flies on a simulated Ping360 beside the vehicle
    (:func:`jaxrov.deploy.sim_ping360.beside`: it sees ``mission.sim_obstacles``, in the
    ``sonar_harbour``'s sonar conditions), as ``run --sim`` does.
    Returns ``(result, sim, runner)``; the simulated vehicle is stopped."""
    from jaxrov.deploy.estimate import VehicleEstimator
    from jaxrov.deploy.loop import Clock, LoopOptions, MissionLog, MissionRunner
    from jaxrov.deploy.mission import check_policy_compatible, sim_start

    config = check_policy_compatible(mission, policy)
    if not isinstance(estimator, VehicleEstimator):
        estimator = VehicleEstimator.for_mission(getattr(policy, "meta", {}), mission, estimator)
    if params is None:
        start, heading = sim_start(mission)
        depth = mission.depth_m or 0.0
        params = SimParams(start_ned=(start[0], start[1], depth), start_heading_rad=heading)
    sim = SimulatedSub(
        "udpin:127.0.0.1:0",
        params,
        time_scale=time_scale,
        signing_key=vehicle_signing_key,
        system_id=vehicle_system if sim_system is None else sim_system,
    ).start()
    vl = link.VehicleLink(
        f"udpout:127.0.0.1:{sim.local_port}",
        signing_key=signing_key,
        vehicle_system=vehicle_system,
    )
    clock = Clock(time_scale)
    sonar = sim_sonar = None
    if config.sonar is not None:
        from jaxrov.deploy import sim_ping360
        from jaxrov.deploy.ping360 import open_mapper

        sim_sonar = sim_ping360.beside(config, mission, sim, time_scale, params.seed or 0,
                                       sonar_harbour)  # fmt: skip
        try:
            sonar = open_mapper("udp", *sim_sonar.address, config, clock.now)
        except BaseException:
            sim_sonar.stop()
            vl.close()
            sim.stop()
            raise
    log = MissionLog(log_path, subscribers=subscribers)
    runner = MissionRunner(
        vl,
        policy,
        mission,
        config,
        options or LoopOptions(arm=True, verbose=False),
        clock=clock,
        log=log,
        action_filter=action_filter,
        estimator=estimator,
        sonar=sonar,
    )
    if hasattr(action_filter, "bind"):  # a ShieldFilter logs to the mission log (as run does)
        action_filter.bind(log, runner.clock)
    worker = None
    if during is not None:
        worker = threading.Thread(target=during, args=(sim, runner), daemon=True)
        worker.start()
    try:
        result = runner.run()
    finally:
        log.close()
        vl.close()
        if worker is not None:
            worker.join(timeout=join_timeout_s)
        if sim_sonar is not None:
            sim_sonar.stop()
        sim.stop()
    return result, sim, runner


def fuzz_run(
    mission,
    policy,
    *,
    time_scale: float = 10.0,
    interval_s: float = 0.005,
    seed: int = 0,
    spoof_heartbeats: bool = False,
    max_wall_s: float = 60.0,
    log_path=None,
) -> dict:
    """Fly ``policy`` on ``mission`` while a :class:`LinkFuzzer` sends one hostile frame every
    ``interval_s`` wall seconds from the vehicle's address. Returns the figures the
    deployment guarantees rest on: frames sent (by kind), frames rejected (bad bytes,
    foreign address or ids, refused fixes, bad signatures), commands outside the envelope
    and commands with a non-finite field (both must be 0), decisions per trained period
    (must be <= 1: the most decisions in any window of ``1 - DECISION_JITTER`` periods) and
    the smallest gap between decisions, in periods."""
    from jaxrov.deploy.loop import DECISION_JITTER

    fuzzers = []

    def during(sim, runner):
        fz = LinkFuzzer(sim, seed=seed, spoof_heartbeats=spoof_heartbeats)
        fuzzers.append(fz)
        t_end = time.monotonic() + max_wall_s
        while not runner.finished and time.monotonic() < t_end:
            fz.burst()
            time.sleep(interval_s)
        if not runner.finished:
            runner.request_stop(2)  # SIGINT: the wall-clock budget is spent

    t0 = time.monotonic()
    result, sim, runner = simulated_run(
        mission, policy, time_scale=time_scale, during=during, log_path=log_path
    )
    raw = np.array([s[1:5] for s in sim.raw_setpoints], np.float64).reshape(-1, 4)
    finite = np.all(np.isfinite(raw), axis=1)
    with np.errstate(invalid="ignore"):
        outside = (np.hypot(raw[:, 0], raw[:, 1]) > mission.speed_mps + 1e-6) | (
            np.abs(raw[:, 2]) > mission.max_depth_rate_mps + 1e-6
        )
    period = mission.decision_period_s
    times = np.asarray(runner.decision_times)
    window = (1 - DECISION_JITTER) * period
    per_period = max(
        (int(np.sum((times >= t) & (times < t + window - 1e-9))) for t in times), default=0
    )
    lk, sf = runner.link, runner.safety
    fz = fuzzers[0] if fuzzers else LinkFuzzer(sim)
    return {
        "exit_code": int(result.exit_code),
        "exit_name": result.exit_code.name,
        "reason": result.reason,
        "wall_s": time.monotonic() - t0,
        "frames_sent": fz.total,
        "frames_sent_by_kind": dict(fz.sent),
        "frames_rejected": lk.bad_messages + lk.foreign_frames + sf.rejected_fixes,
        "rejected_by_kind": {
            "bad_bytes": lk.bad_messages,
            "foreign_address_or_id": lk.foreign_frames,
            "refused_fixes": sf.rejected_fixes,
            "bad_signature": lk.signature_rejects,
        },
        "commands_sent": int(len(raw)),
        "commands_outside_envelope": int(np.sum(outside & finite)),
        "commands_with_nan": int(np.sum(~finite)),
        "commands_guarded": runner.guarded,
        "decisions": runner.decisions,
        "decisions_per_trained_period": per_period,
        "min_decision_gap_periods": float(np.diff(times).min() / period)
        if len(times) > 1
        else None,
        "clock_resyncs": sf.clock_resyncs,
    }


def main(argv=None) -> int:
    ap = cli.sim_parser(__doc__.split("\n")[0])
    a = ap.parse_args(argv)
    try:
        harbour, usbl_rate, seed = cli.harbour_from_args(a)
    except ValueError as e:
        ap.error(str(e))
    params = SimParams(
        current_ned_mps=tuple(a.current_ned),
        position_noise_m=a.noise_m,
        dropout_rate_per_s=a.dropout_rate,
        has_position=not a.no_position,
        harbour=harbour,
        usbl_rate_hz=usbl_rate,
        seed=seed,
    )
    start, heading = a.start_ned, a.start_heading_deg
    if a.mission:
        from jaxrov.deploy.mission import MissionError, load_mission, sim_start

        try:
            m = load_mission(a.mission)
        except MissionError as e:
            print(f"error: {e}", file=sys.stderr)
            return 3
        s, h = sim_start(m)
        start = start or s
        heading = math.radians(heading) if heading is not None else h
    elif heading is not None:
        heading = math.radians(heading)
    if start is not None:
        params.start_ned = (float(start[0]), float(start[1]), 0.0)
    if heading is not None:
        params.start_heading_rad = float(heading)
    key = None
    if a.require_signing:
        try:
            key = link.read_signing_key(a.require_signing)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 3
    sim = SimulatedSub(a.connect, params, time_scale=a.time_scale, signing_key=key)
    print(
        f"simulated ArduSub on {a.connect} (time scale {a.time_scale}); Ctrl-C to stop", flush=True
    )
    if harbour is not None:
        print(f"rough harbour: {describe_episode(sim)}", flush=True)
    try:
        sim.run(a.duration)
    except KeyboardInterrupt:
        pass
    if a.truth_log:
        print(f"truth log: {sim.write_truth(a.truth_log)}", flush=True)
    return 0


def describe_episode(sim: SimulatedSub) -> str:
    """One line: the drawn harbour episode."""
    e = sim.episode
    if e is None:
        return "calm"
    cur = np.asarray(e.current_mean_ned_mps, np.float64)
    return (
        f"fix noise {float(e.fix_noise_std_m):.2f} m, bias {float(e.bias_std_m):.2f} m, "
        f"multipath {float(e.outlier_prob):.1%} ({float(e.outlier_jump_lo_m):.1f}-"
        f"{float(e.outlier_jump_hi_m):.1f} m), dropouts {float(e.dropout_prob):.1%} (<= "
        f"{int(e.dropout_max_steps)} updates), compass "
        f"{math.degrees(float(e.heading_fix_noise_std_rad)):.1f} deg, current "
        f"{float(np.hypot(*cur)):.2f} m/s, speed x{float(e.speed_factor):.2f}, USBL "
        f"{sim.p.usbl_rate_hz:g} Hz (seed {sim.p.seed})"
    )


if __name__ == "__main__":
    sys.exit(main())
