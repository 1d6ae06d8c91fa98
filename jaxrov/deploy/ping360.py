"""The vehicle's Ping360: drive the head over the Ping protocol, check every reply, and build
the map the policy reads.

The device is spoken to with Blue Robotics' own ``bluerobotics-ping`` package (``brping``):
over UDP as BlueOS serves it (``Ping360Link.udp``) or over a serial port
(``Ping360Link.serial``). Each ping is one ``transducer`` request at the head angle the
sweep wants (:func:`jaxrov.sonar.head_angles_grad`, the same sweep the training world runs)
and its ``device_data`` reply: the profile's samples, pooled to the model's bins
(:func:`jaxrov.sonar.pool_samples`). :class:`SonarMapper` keeps the pings of each decision
period and folds them into the log-odds map at the decision's estimated pose with
:func:`jaxrov.sonar.update_map`, the very NumPy code the environment's JAX step runs.

Every reply is checked at this boundary, and anything a map should not be built from is a
:class:`SonarFault` with its reason: no reply (a silent sonar), a device that is not a
Ping360, a reply at another angle than asked (a head that stopped turning), other listening
settings than asked (a range changed behind our back), a profile whose length disagrees
with its header, and messages the parser rejected (bad checksums). The mapper then reports
the map stale, and the loop holds rather than move on it (:meth:`SonarMapper.fresh_map`).
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np

from jaxrov import sonar as S

#: ``device_information.device_type`` of a Ping360 (a Ping1D echosounder is 1).
PING360_DEVICE_TYPE = 2
#: The transmit frequency the viewer uses, kHz.
TRANSMIT_FREQUENCY_KHZ = 750
#: Receiver gain: 0 low, 1 medium, 2 high.
GAIN_SETTING = 1


class SonarFault(Exception):
    """A sonar reply the map must not be built from; ``reason`` says why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class Ping:
    """One checked ping: its mission time, head angle (gradians from the bow) and profile
    pooled to the model's bins (0..1)."""

    t: float
    rel_grad: float
    profile: np.ndarray


def device_angle(rel_grad: float, mount_offset_grad: int = 0) -> int:
    """The device's angle (0..399 gradians) of a head angle relative to the bow."""
    return int(round(rel_grad + mount_offset_grad)) % S.GRAD_PER_TURN


class Ping360Link:
    """One Ping360 over an open ``brping.Ping360`` (see :meth:`udp`, :meth:`serial`).

    ``geom``: the policy's sonar (:attr:`jaxrov.task.CorridorConfig.sonar`), whose range
    sets the device's settings (:func:`jaxrov.sonar.device_settings`); ``mount_offset_grad``:
    the device angle that points at the bow; ``timeout_s``: how long a reply may take."""

    def __init__(self, device, geom: S.Geometry, mount_offset_grad: int = 0, timeout_s=0.5):
        self.device, self.geom = device, geom
        self.mount_offset_grad = int(mount_offset_grad)
        self.timeout_s = float(timeout_s)
        self.settings = S.device_settings(geom.range_m)
        self._checked = False

    @classmethod
    def udp(cls, host: str, port: int, geom: S.Geometry, **kw) -> Ping360Link:
        from brping import Ping360

        dev = Ping360()
        dev.connect_udp(host, int(port))
        return cls(dev, geom, **kw)

    @classmethod
    def serial(cls, path: str, baudrate: int, geom: S.Geometry, **kw) -> Ping360Link:
        from brping import Ping360

        dev = Ping360()
        dev.connect_serial(path, int(baudrate))
        return cls(dev, geom, **kw)

    def close(self) -> None:
        """Close the socket or serial port (``brping`` keeps it as ``iodev``)."""
        io = getattr(self.device, "iodev", None)
        if io is not None:
            io.close()

    def _parser_errors(self) -> int:
        return int(getattr(self.device.parser, "errors", 0))

    def check_device(self) -> None:
        """Ask the device what it is; a silent one, or one that is not a Ping360, is a
        :class:`SonarFault` (nothing is pinged before this passes)."""
        from brping import definitions

        msg = self.device.request(definitions.COMMON_DEVICE_INFORMATION, self.timeout_s)
        if msg is None:
            raise SonarFault(
                f"the sonar is silent: no device_information within {self.timeout_s} s"
            )
        if int(msg.device_type) != PING360_DEVICE_TYPE:
            raise SonarFault(
                f"the device answers as device type {int(msg.device_type)}, not a Ping360 "
                f"({PING360_DEVICE_TYPE}): refusing to map from it"
            )
        self._checked = True

    def ping(self, rel_grad: float, t: float) -> Ping:
        """One ping at ``rel_grad`` gradians from the bow, checked; ``t`` its mission time."""
        from brping import definitions

        if not self._checked:
            self.check_device()
        s, angle = self.settings, device_angle(rel_grad, self.mount_offset_grad)
        errors = self._parser_errors()
        self.device.control_transducer(
            1, GAIN_SETTING, angle, s.transmit_duration_us, s.sample_period_ticks,
            TRANSMIT_FREQUENCY_KHZ, s.number_of_samples, 1, 0,
        )  # fmt: skip
        msg = self.device.wait_message([definitions.PING360_DEVICE_DATA], self.timeout_s)
        bad = self._parser_errors() - errors
        if msg is None:
            if bad:
                raise SonarFault(f"{bad} malformed Ping message(s) (checksum) and no profile")
            raise SonarFault(f"the sonar is silent: no profile within {self.timeout_s} s")
        return Ping(t, float(rel_grad), self._checked_profile(msg, angle))

    def _checked_profile(self, msg, angle: int) -> np.ndarray:
        s = self.settings
        if int(msg.angle) != angle:
            raise SonarFault(
                f"the head answered at {int(msg.angle)} grad when asked {angle}: it has "
                "stopped turning (or the replies are out of order)"
            )
        got = (int(msg.number_of_samples), int(msg.sample_period))
        if got != (s.number_of_samples, s.sample_period_ticks):
            rng = S.settings_range_m(S.DeviceSettings(got[0], got[1], s.transmit_duration_us))
            raise SonarFault(
                f"the sonar listens {got[0]} samples of {got[1]} ticks ({rng:.1f} m), not the "
                f"{s.number_of_samples} of {s.sample_period_ticks} ({self.geom.range_m:.1f} m) "
                "asked: its range changed mid-mission"
            )
        data = bytes(msg.data)
        if int(msg.data_length) != s.number_of_samples or len(data) != s.number_of_samples:
            raise SonarFault(
                f"malformed profile: {len(data)} bytes, header says {int(msg.data_length)}, "
                f"{s.number_of_samples} expected"
            )
        return S.pool_samples(self.geom, np.frombuffer(data, np.uint8), self.geom.range_m)


class SonarMapper:
    """The map the policy reads, built from a :class:`Ping360Link`'s pings.

    :meth:`ping_next` makes the sweep's next ping (:meth:`start` runs it in a thread, as the
    head turns while the loop flies); :meth:`fresh_map` folds the pings since the last call
    into the map at the decision's estimated pose, or says why the map is stale: a fault
    since the last good ping, no ping within ``stale_s``, or a head that did not move."""

    def __init__(self, link: Ping360Link, geom: S.Geometry, clock=time.monotonic, stale_s=1.0):
        self.link, self.geom, self.clock = link, geom, clock
        self.stale_s = float(stale_s)
        self.map = geom.empty_map()
        self.pings = 0  # made since the mission began: the head's place in its sweep
        #: ``(R, 2)`` the first returns of the pings :meth:`fresh_map` folded in last, NED
        self.returns_ned = np.zeros((0, 2), np.float32)
        self._new: list[Ping] = []
        self._fault: str | None = None
        self._last_t: float | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def ping_next(self) -> Ping | None:
        """The sweep's next ping; a fault is remembered (the next :meth:`fresh_map` reports
        it) and returns None."""
        rel = float(S.head_angles_grad(self.geom, np.int32(self.pings))[0])
        try:
            p = self.link.ping(rel, self.clock())
        except SonarFault as e:
            with self._lock:
                self._fault = e.reason  # stale until the next good ping
            return None
        with self._lock:
            self._new.append(p)
            self.pings += 1
            self._last_t, self._fault = p.t, None
        return p

    def start(self) -> None:
        def run():
            while not self._stop.is_set():
                if self.ping_next() is None:
                    self._stop.wait(0.2)  # a fault: retry, slowly

        self._thread = threading.Thread(target=run, name="ping360", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def health(self, t: float) -> str | None:
        """Why the map is not fit to fly on now (None: it is), without taking the pings."""
        with self._lock:
            fault, last = self._fault, self._last_t
        return self._stale(t, fault, last)

    def _stale(self, t: float, fault, last) -> str | None:
        if fault is not None:
            return f"sonar: {fault}"
        if last is None or t - last > self.stale_s:
            age = "no ping yet" if last is None else f"no ping for {t - last:.1f} s"
            return f"sonar: {age} (the map is stale)"
        return None

    def occupied(self) -> list:
        """The occupied cells' ``[row, column]`` (what the mission log records)."""
        return np.argwhere(S.occupied_cells(self.map)).tolist()

    def record(self, depth_m: float | None = None) -> dict:
        """The mission log's ``sonar`` record fields: the pings so far, the occupied cells,
        the last period's returns (``sonar_returns_ned``, ``[n, e, d]``) and the built map
        as obstacles (``map_obstacles_ned``, ``map_obstacle_radii_m``: every cell the grid
        reads as blocked): the names the twin draws (``twin.model.SONAR_FIELDS``)."""
        d = float(depth_m or 0.0)
        centres, radii = S.blocked_circles(self.geom, self.map)
        return {
            "pings": self.pings,
            "occupied": self.occupied(),
            "sonar_returns_ned": [[float(n), float(e), d] for n, e in self.returns_ned],
            "map_obstacles_ned": np.round(centres.astype(np.float64), 3).tolist(),
            "map_obstacle_radii_m": np.round(radii.astype(np.float64), 4).tolist(),
        }

    def fresh_map(self, t: float, pos_ned, heading_rad):
        """``(map, None)`` with the pings since the last call folded in at ``pos_ned``,
        ``heading_rad`` (the estimate), or ``(None, reason)`` when the map must not be
        flown on."""
        with self._lock:
            new, self._new = self._new, []
            fault, last = self._fault, self._last_t
        reason = self._stale(t, fault, last)
        if reason is not None:
            return None, reason
        if len(new) >= 3 and len({p.rel_grad for p in new}) == 1:
            return None, "sonar: the head has not moved this period (the map is stale)"
        if new:
            prof = np.stack([p.profile for p in new])
            rel = np.asarray([p.rel_grad for p in new], np.float32)
            det = S.first_return_bin(self.geom, prof)
            self.returns_ned = S.returns_ned(self.geom, pos_ned, heading_rad, rel, det)
            self.map = S.update_map(
                self.geom,
                self.map,
                np.asarray(pos_ned, np.float32),
                np.float32(heading_rad),
                rel,
                det,
            )
        return self.map, None


def open_mapper(kind: str, where: str, num: int, config, clock, mount_offset_grad: int = 0):
    """A :class:`SonarMapper` on the Ping360 at ``kind`` (``udp``: host, port; ``serial``:
    path, baud), after asking the device what it is (:class:`SonarFault` if it is silent or
    not a Ping360)."""
    opener = Ping360Link.udp if kind == "udp" else Ping360Link.serial
    link = opener(where, num, config.sonar, mount_offset_grad=mount_offset_grad)
    try:
        link.check_device()
    except BaseException:
        link.close()
        raise
    return SonarMapper(link, config.sonar, clock=clock)
