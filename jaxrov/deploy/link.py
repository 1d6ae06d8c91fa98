"""The MAVLink connection to an ArduSub vehicle, and ArduSub's rules for driving it.

What the loop relies on, checked against ArduSub's sources (``ArduSub/GCS_MAVLink_Sub.cpp``,
``ArduSub/mode_guided.cpp``) and the MAVLink common message set:

* The vehicle's HEARTBEAT has ``type = MAV_TYPE_SUBMARINE`` and ``autopilot =
  MAV_AUTOPILOT_ARDUPILOTMEGA``; ``custom_mode`` is the ArduSub mode number
  (:data:`ARDUSUB_MODES`: GUIDED = 4) and ``base_mode & MAV_MODE_FLAG_SAFETY_ARMED`` the
  arming state. We confirm a mode change from the HEARTBEAT, not only from the ACK.
* Telemetry streams are requested with ``MAV_CMD_SET_MESSAGE_INTERVAL`` (param1 message id,
  param2 interval in microseconds).
* A mode change is ``MAV_CMD_DO_SET_MODE`` (param1 ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``,
  param2 the custom mode) or the ``SET_MODE`` message; both are answered with a
  ``COMMAND_ACK`` for ``MAV_CMD_DO_SET_MODE``. GUIDED is refused without a position estimate
  (``ModeGuided::init`` checks ``position_ok()``).
* ``SET_POSITION_TARGET_LOCAL_NED`` is only acted on in GUIDED, in a local/body NED frame.
  ArduSub tests each ignore *group* with ``type_mask & group``: position ignored (any x/y/z
  bit), velocity used, acceleration ignored (any ax/ay/az bit) selects velocity control;
  a mask that ignores no acceleration bit matches no branch and the message is dropped
  silently. We send :data:`VELOCITY_YAW_TYPE_MASK` = 0x09C7: ignore position (0x007),
  acceleration (0x1C0) and yaw rate (0x800); use velocity and yaw.
* ArduSub zeroes a guided velocity after 3 s without a new setpoint
  (``GUIDED_VEL_TIMEOUT_MS``); the loop re-sends at ``setpoint_rate_hz`` (>= 5 Hz).
* Our own HEARTBEAT (1 Hz) says ``MAV_TYPE_ONBOARD_CONTROLLER``, ``MAV_AUTOPILOT_INVALID``.

MAVLink 2 signing (``--signing-key``): we sign everything we send with a 32-byte secret key
and, with a key, accept only correctly signed messages from the vehicle. Signing
*authenticates* (SHA-256 based, truncated 48-bit signature with a timestamp against replay);
it does not *encrypt*: anyone on the link can still read the telemetry and commands.
Provisioning: install the key on the autopilot once over a trusted link (MAVProxy
``signing setup PASSPHRASE`` or Mission Planner's "MAVLink Signing" dialog, which send
SETUP_SIGNING), and store the same 32 bytes on the companion computer
(:func:`key_from_passphrase` reproduces MAVProxy's key). ArduPilot enforces signing only on
its non-USB MAVLink channels: it always accepts unsigned messages on channel 0 (USB on
most boards) and RADIO_STATUS, so check which channel the companion computer uses.
"""

from __future__ import annotations

import os
import socket
import time

# pymavlink picks MAVLink 1 or 2 from the environment when the dialect is loaded; signing
# needs MAVLink 2, and ArduSub speaks it. Set before importing mavutil's dialect.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("ardupilotmega")  # MAVLink 2 (v20) ardupilotmega, whatever was loaded
mavlink = mavutil.mavlink

#: ArduSub flight modes (``custom_mode`` in HEARTBEAT), ``ArduSub/mode.h``.
ARDUSUB_MODES = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "CIRCLE": 7,
    "SURFACE": 9,
    "POSHOLD": 16,
    "MANUAL": 19,
    "MOTOR_DETECT": 20,
    "SURFTRAK": 21,
}
GUIDED = ARDUSUB_MODES["GUIDED"]
MODE_NAMES = {v: k for k, v in ARDUSUB_MODES.items()}

#: Ignore x, y, z (0x007), ax, ay, az (0x1C0) and yaw rate (0x800): velocity + yaw.
VELOCITY_YAW_TYPE_MASK = 0x09C7
POS_IGNORE = 0x007
VEL_IGNORE = 0x038
ACC_IGNORE = 0x1C0
YAW_IGNORE = 0x400

MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED  # 32
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE  # 30

#: Our component id: MAV_COMP_ID_ONBOARD_COMPUTER.
ONBOARD_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
#: The vehicle's autopilot component: MAV_COMP_ID_AUTOPILOT1.
AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1


def check_id(name: str, value) -> int:
    """A MAVLink system or component id: an integer 1..255 (0 is the broadcast address).
    Raises ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
        raise ValueError(f"{name} must be an integer 1..255 (a MAVLink id), got {value!r}")
    return value


class LinkError(RuntimeError):
    """The connection could not be opened or used."""


def read_signing_key(path: str | os.PathLike) -> bytes:
    """The 32-byte MAVLink 2 secret key stored in ``path``: either 32 raw bytes or 64 hex
    digits (one line). Raises ``ValueError`` with what was found."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"signing key file not found: {path}")
    with open(path, "rb") as f:
        data = f.read()
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(
        f"{path}: a signing key must be 32 raw bytes or 64 hex digits, found {len(data)} bytes"
    )


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing setup PASSPHRASE`` installs: SHA-256 of the
    ASCII passphrase. Write it to a file (mode 600) for ``--signing-key``."""
    import hashlib

    return hashlib.sha256(passphrase.encode("ascii")).digest()


def signing_timestamp() -> int:
    """MAVLink 2 signing timestamp now: units of 10 us since 2015-01-01 00:00 UTC."""
    return int((max(time.time(), 1420070400) - 1420070400) * 100_000)


def _reset_parser(mav) -> None:
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2


def receive(conn, max_messages: int = 1000, learn_clients: bool = True) -> list:
    """Every message available now on a pymavlink connection (non-blocking), including
    BAD_DATA ones. On UDP each datagram is parsed on its own and any partial frame left at
    its end is dropped: a MAVLink frame never spans datagrams, so a corrupt length byte can
    cost at most its own datagram instead of swallowing the next, valid, frames (pymavlink's
    stream parser would). Exceptions from corrupt input are counted as BAD_DATA.

    On UDP every message carries the sender's address as ``m._addr`` (None elsewhere). A
    listening (``udpin``) connection replies to every address it has heard from, as
    pymavlink does, unless ``learn_clients`` is False (the loop pins the vehicle's)."""
    out = []
    if isinstance(conn, mavutil.mavudp):
        for _ in range(max_messages):
            try:
                data, addr = conn.port.recvfrom(65535)
            except OSError:
                break
            if not data:
                break
            if conn.udp_server and learn_clients:
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
            try:
                msgs = conn.mav.parse_buffer(data) or []
            except Exception as e:  # noqa: BLE001 - corrupt input is data, not a crash
                msgs = [mavlink.MAVLink_bad_data(bytearray(data), f"parser error: {e}")]
            _reset_parser(conn.mav)
            for m in msgs:
                m._addr = addr
                if m.get_type() != "BAD_DATA":
                    try:
                        conn.post_message(m)
                    except Exception:  # noqa: BLE001
                        pass
                out.append(m)
        return out
    for _ in range(max_messages):
        try:
            m = conn.recv_msg()
        except Exception as e:  # noqa: BLE001
            m = mavlink.MAVLink_bad_data(bytearray(), f"parser error: {e}")
        if m is None:
            break
        m._addr = None
        out.append(m)
    return out


def is_signed(m) -> bool:
    """The frame carried a MAVLink 2 signature (checked or not: without a key of our own
    pymavlink does not verify it)."""
    try:
        return bool(m.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)
    except AttributeError:  # MAVLink 1 or a message without a header
        return False


class VehicleLink:
    """A pymavlink connection with the few ArduSub operations the loop needs.

    ``url`` is any pymavlink connection string (``udpin:0.0.0.0:14550``,
    ``udpout:192.168.2.2:14550``, ``/dev/ttyACM0``, ``tcp:host:port``). Receiving never
    raises on bad bytes: pymavlink's robust parser turns them into BAD_DATA, which we count
    (:attr:`bad_messages`) and drop.

    The vehicle is pinned: only messages from system ``vehicle_system``, component
    ``vehicle_component`` (the autopilot) are the vehicle's, and every command is addressed
    to it. On UDP the vehicle's address is pinned too: with ``udpout`` the address we call,
    with ``udpin`` the address its first HEARTBEAT came from; datagrams from any other
    address are dropped (:attr:`foreign_frames`) and nothing is sent anywhere else. Without
    signing this stops a second sender on the link, not a spoofer that forges the vehicle's
    address and ids.
    """

    def __init__(
        self,
        url: str,
        source_system: int = 1,
        source_component: int = ONBOARD_COMPONENT,
        signing_key: bytes | None = None,
        baud: int = 115200,
        vehicle_system: int = 1,
        vehicle_component: int = AUTOPILOT_COMPONENT,
    ):
        check_id("source system id", source_system)
        check_id("source component id", source_component)
        check_id("vehicle system id", vehicle_system)
        check_id("vehicle component id", vehicle_component)
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("signing key must be 32 bytes")
        try:
            self.conn = mavutil.mavlink_connection(
                url,
                baud=baud,
                source_system=source_system,
                source_component=source_component,
                dialect="ardupilotmega",
            )
        except Exception as e:  # noqa: BLE001 - any failure to open is the same for the user
            raise LinkError(f"cannot open MAVLink connection {url!r}: {e}") from e
        self.url = url
        self.target_system = vehicle_system
        self.target_component = vehicle_component
        self.pinned = False  # a HEARTBEAT of the vehicle was heard (from its address)
        self.vehicle_addr = None
        self.bad_messages = 0
        self.signature_rejects = 0
        self.foreign_frames = 0  # well-formed frames not from the pinned vehicle
        self.vehicle_signs: bool | None = None  # the vehicle's heartbeats carry a signature
        self.errors = 0
        self.signed = signing_key is not None
        self._t0 = time.monotonic()
        self._udp = isinstance(self.conn, mavutil.mavudp)
        if self._udp and not self.conn.udp_server:
            host, port = self.conn.destination_addr
            try:
                self.vehicle_addr = (socket.gethostbyname(host), int(port))
            except OSError as e:
                raise LinkError(f"cannot resolve {host!r} in {url!r}: {e}") from e
        if signing_key is not None:
            # allow_unsigned_callback None: unsigned or wrongly signed input is rejected.
            self.conn.setup_signing(
                signing_key,
                sign_outgoing=True,
                allow_unsigned_callback=None,
                initial_timestamp=signing_timestamp(),
            )

    @property
    def local_port(self) -> int | None:
        port = getattr(self.conn, "port", None)
        try:
            return port.getsockname()[1]
        except Exception:  # noqa: BLE001 - not a socket
            return None

    def close(self):
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001
            pass

    # ---- receiving -----------------------------------------------------------------
    def wait(self, timeout_s: float) -> None:
        """Block until data may be available or ``timeout_s`` (wall seconds) passes."""
        if timeout_s > 0:
            try:
                self.conn.select(timeout_s)
            except Exception:  # noqa: BLE001
                time.sleep(min(timeout_s, 0.05))

    def poll(self, max_messages: int = 1000) -> list:
        """Every message available now (non-blocking) from the vehicle's address (all
        addresses before a ``udpin`` link has pinned one). Bad bytes are counted, never
        raised."""
        out = []
        for m in receive(self.conn, max_messages, learn_clients=False):
            kind = m.get_type()
            if kind == "BAD_DATA":
                self.bad_messages += 1
                if "signature" in str(getattr(m, "reason", "")).lower():
                    self.signature_rejects += 1
                continue
            addr = getattr(m, "_addr", None)
            if self.vehicle_addr is not None and addr is not None and addr != self.vehicle_addr:
                self.foreign_frames += 1
                continue
            out.append(m)
        return out

    def is_vehicle_heartbeat(self, m) -> bool:
        """A submarine / ArduPilot HEARTBEAT (from any system)."""
        return (
            m.get_type() == "HEARTBEAT"
            and m.type == mavlink.MAV_TYPE_SUBMARINE
            and m.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        )

    def from_vehicle(self, m) -> bool:
        """From the pinned system and component id (the address is checked in poll)."""
        return (
            m.get_srcSystem() == self.target_system
            and m.get_srcComponent() == self.target_component
        )

    def pin(self, heartbeat) -> None:
        """The vehicle's first HEARTBEAT: pin its address (``udpin``) and reply only there."""
        self.pinned = True
        self.vehicle_signs = is_signed(heartbeat)
        addr = getattr(heartbeat, "_addr", None)
        if self._udp and self.conn.udp_server and addr is not None:
            self.vehicle_addr = addr
            self.conn.clients = {addr}
            self.conn.clients_last_alive = {addr: time.time()}

    # ---- sending -------------------------------------------------------------------
    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _send(self, fn, *args) -> bool:
        try:
            fn(*args)
            return True
        except Exception:  # noqa: BLE001 - a failed send is reported by the watchdogs
            self.errors += 1
            return False

    def send_heartbeat(self) -> bool:
        return self._send(
            self.conn.mav.heartbeat_send,
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink.MAV_STATE_ACTIVE,
        )

    def command_long(self, command: int, *params: float) -> bool:
        p = list(params) + [0.0] * (7 - len(params))
        return self._send(
            self.conn.mav.command_long_send,
            self.target_system,
            self.target_component,
            command,
            0,
            *p,
        )

    def request_message_interval(self, message_id: int, interval_s: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``message_id`` every ``interval_s`` seconds."""
        return self.command_long(
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(message_id), float(int(interval_s * 1e6))
        )

    def request_mode(self, custom_mode: int) -> bool:
        """MAV_CMD_DO_SET_MODE with the custom-mode flag (ArduSub answers COMMAND_ACK)."""
        return self.command_long(
            mavlink.MAV_CMD_DO_SET_MODE,
            float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(custom_mode),
        )

    def request_arm(self, arm: bool = True) -> bool:
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def send_velocity_yaw(
        self, vn_mps: float, ve_mps: float, vd_mps: float, yaw_rad: float
    ) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED, velocity + yaw (type_mask 0x09C7), local NED."""
        return self._send(
            self.conn.mav.set_position_target_local_ned_send,
            self.time_boot_ms(),
            self.target_system,
            self.target_component,
            mavlink.MAV_FRAME_LOCAL_NED,
            VELOCITY_YAW_TYPE_MASK,
            0.0,
            0.0,
            0.0,
            float(vn_mps),
            float(ve_mps),
            float(vd_mps),
            0.0,
            0.0,
            0.0,
            float(yaw_rad),
            0.0,
        )

    def send_raw(self, data: bytes) -> bool:
        return self._send(self.conn.write, data)
