"""A simulated Ping360 that speaks the Ping protocol over UDP, for tests and ``--sim`` runs.

It answers what a real head answers to the requests :class:`jaxrov.deploy.ping360.Ping360Link`
makes: ``device_information`` (a Ping360, device type 2) and, to each ``transducer``
request, a ``device_data`` message at the asked angle with the asked settings. Its
profiles come from :mod:`jaxrov.sonar`'s model (the one the training world runs), seen
from the simulated vehicle's TRUE pose (``pose_fn``): the model's bins are drawn and each
is repeated over the device samples it covers, so the vehicle's pooling gives back the
model's own bins. Messages are built and parsed with ``bluerobotics-ping``.

``time_scale`` > 0 paces the replies as the head does, a ping's acoustic time plus
``ping_overhead_s`` (divided by the mission's time scale); 0 answers at once (unit tests).

``fault`` makes it misbehave the ways a real link does, for the failsafe tests: ``silent``
(no answer, after ``fault_after`` pings), ``imposter`` (a Ping1D's device type), ``stuck``
(every profile at the first angle it was asked), ``range`` (after ``fault_after`` pings, a
sample period twice the asked one), ``malformed`` (after ``fault_after`` pings, the checksum
is wrong).
"""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time

import numpy as np

from jaxrov import sonar as S

FAULTS = (None, "silent", "imposter", "stuck", "range", "malformed")


class SimPing360:
    """A Ping360 on a loopback UDP port (``address``); ``start()`` serves it in a thread."""

    def __init__(
        self,
        geom: S.Geometry,
        pose_fn,
        obstacles_ned,
        radii_m,
        params: S.SonarParams | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        seed: int = 0,
        fault: str | None = None,
        fault_after: int = 0,
        mount_offset_grad: int = 0,
        ping_overhead_s: float = 0.010,
        time_scale: float = 0.0,
    ):
        if fault not in FAULTS:
            raise ValueError(f"fault must be one of {FAULTS}, got {fault!r}")
        self.geom, self.pose_fn = geom, pose_fn
        self.obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
        self.radii = np.asarray(radii_m, np.float32).reshape(-1)
        self.params = params or S.SonarParams()
        self.fault, self.fault_after = fault, int(fault_after)
        self.mount_offset_grad = int(mount_offset_grad)
        self.ping_overhead_s, self.time_scale = float(ping_overhead_s), float(time_scale)
        self.rng = np.random.default_rng(seed)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, int(port)))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.pings = 0
        self._first_angle: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ---- the protocol ----------------------------------------------------------------
    def _reply(self, msg) -> bytes | None:
        from brping import definitions
        from brping.pingmessage import PingMessage

        if self.fault == "silent" and self.pings >= self.fault_after:
            return None
        if msg.message_id == definitions.COMMON_GENERAL_REQUEST:
            if msg.requested_id == definitions.COMMON_DEVICE_INFORMATION:
                out = PingMessage(definitions.COMMON_DEVICE_INFORMATION)
                out.device_type = 1 if self.fault == "imposter" else 2
                out.device_revision, out.firmware_version_major = 1, 3
                out.firmware_version_minor, out.firmware_version_patch = 3, 0
                return bytes(out.pack_msg_data())
            if msg.requested_id == definitions.COMMON_PROTOCOL_VERSION:
                out = PingMessage(definitions.COMMON_PROTOCOL_VERSION)
                out.version_major, out.version_minor, out.version_patch = 1, 0, 0
                return bytes(out.pack_msg_data())
            return None
        if msg.message_id != definitions.PING360_TRANSDUCER:
            return None
        return self._device_data(msg)

    def _device_data(self, req) -> bytes:
        from brping import definitions
        from brping.pingmessage import PingMessage

        self.pings += 1
        faulty = self.pings > self.fault_after
        angle = int(req.angle) % S.GRAD_PER_TURN
        if self._first_angle is None:
            self._first_angle = angle
        if self.fault == "stuck":
            angle = self._first_angle
        n, period = int(req.number_of_samples), int(req.sample_period)
        if self.time_scale > 0:  # a ping takes the head its time (sped up with the mission)
            s = S.DeviceSettings(n, period, int(req.transmit_duration))
            time.sleep(S.ping_period_s(s, self.ping_overhead_s) / self.time_scale)
        if self.fault == "range" and faulty:
            period *= 2
        samples = self.profile(angle, n, period)
        out = PingMessage(definitions.PING360_DEVICE_DATA)
        out.mode, out.gain_setting, out.angle = 1, int(req.gain_setting), angle
        out.transmit_duration, out.sample_period = int(req.transmit_duration), period
        out.transmit_frequency, out.number_of_samples = int(req.transmit_frequency), n
        out.data_length, out.data = n, bytearray(samples.tobytes())
        data = bytes(out.pack_msg_data())
        if self.fault == "malformed" and faulty:
            data = data[:-1] + bytes([data[-1] ^ 0xFF])  # a wrong checksum
        return data

    def profile(self, angle_grad: int, n: int, period_ticks: int) -> np.ndarray:
        """``(n,)`` uint8 samples of one ping at device angle ``angle_grad``, from the true
        pose: the model's bins over the listened range, each repeated over its samples."""
        rng_m = n * period_ticks * S.SAMPLE_TICK_S * S.SPEED_OF_SOUND_MPS / 2
        bins = max(1, int(math.ceil(rng_m / self.geom.bin_m - 1e-9)))
        g = dataclasses.replace(self.geom, range_m=float(rng_m), bins=bins)
        pos, heading = self.pose_fn()
        rel = (angle_grad - self.mount_offset_grad) % S.GRAD_PER_TURN
        rel = rel - S.GRAD_PER_TURN if rel > S.GRAD_PER_TURN // 2 else rel
        bearing = np.float32(heading + rel * 2 * np.pi / S.GRAD_PER_TURN)
        r = S.returns_m(
            g, np.asarray(pos, np.float32)[None], np.asarray([bearing]), self.obstacles, self.radii
        )
        u = self.rng.random((1, g.bins + S.DRAWS_PER_PING), dtype=np.float32)
        prof = S.profiles(g, self.params, r, u)[0]
        k = np.minimum(((np.arange(n) + 0.5) * (rng_m / n) / g.bin_m).astype(int), g.bins - 1)
        return np.round(prof[k] * 255).astype(np.uint8)

    # ---- serving ---------------------------------------------------------------------
    def serve_once(self) -> int:
        """Answer what has arrived (one datagram); returns how many replies were sent."""
        from brping.pingmessage import PingParser

        try:
            data, peer = self.sock.recvfrom(65536)
        except (TimeoutError, OSError):
            return 0
        parser, sent = PingParser(), 0
        for b in data:
            if parser.parse_byte(b) == PingParser.NEW_MESSAGE:
                out = self._reply(parser.rx_msg)
                if out is not None:
                    self.sock.sendto(out, peer)
                    sent += 1
        return sent

    def start(self) -> SimPing360:
        def run():
            while not self._stop.is_set():
                self.serve_once()

        self._thread = threading.Thread(target=run, name="sim-ping360", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.sock.close()


def beside(config, mission, sim, time_scale: float, seed: int = 0, harbour: str | None = None):
    """The simulated Ping360 on a :class:`~jaxrov.deploy.sim.SimulatedSub` (started): it sees
    the simulated water's obstacles (``mission.sim_obstacles``; a mission's virtual ones are
    not in the water, the vehicle stamps them into its map) from the vehicle's true pose, in
    the named ``harbour``'s sonar conditions (:data:`jaxrov.sonar.HARBOUR_SONAR`; None: the
    model's defaults), paced by ``time_scale``."""
    return SimPing360(
        config.sonar,
        lambda: (sim.pos[:2].copy(), float(sim.yaw)),
        mission.sim_obstacles,
        mission.sim_radii,
        params=None if harbour in (None, "training") else S.HARBOUR_SONAR[harbour],
        seed=seed,
        ping_overhead_s=config.sonar_ping_overhead_s,
        time_scale=time_scale,
    ).start()
