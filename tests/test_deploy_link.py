"""The MAVLink link: the vehicle pinned by ids and address, replies only to it."""

import time

import pytest

from jaxrov.deploy import link as deploy_link
from jaxrov.deploy.sim import SecondSender, SimulatedSub


def _poll_until(lk, cond, timeout_s=10.0):  # generous: a loaded CI host
    out, t = [], time.monotonic()
    while time.monotonic() - t < timeout_s:
        out += lk.poll()
        if cond(out):
            return out
        time.sleep(0.01)
    raise AssertionError("condition not reached")


def test_udpin_pins_the_first_vehicle_heartbeat_address_and_replies_only_there():
    lk = deploy_link.VehicleLink("udpin:127.0.0.1:0")
    sim = SimulatedSub(f"udpout:127.0.0.1:{lk.local_port}", time_scale=10.0).start()
    spoofer = SecondSender(lk.local_port, system=1, component=1)
    try:
        msgs = _poll_until(lk, lambda ms: any(lk.is_vehicle_heartbeat(m) for m in ms))
        hb = next(m for m in msgs if lk.is_vehicle_heartbeat(m))
        assert lk.from_vehicle(hb)
        lk.pin(hb)
        assert lk.vehicle_addr == hb._addr
        for _ in range(5):
            spoofer.heartbeat("MANUAL")
        time.sleep(0.1)
        _poll_until(lk, lambda ms: lk.foreign_frames >= 5)
        before = sim.stats["peer_heartbeats"]
        lk.send_heartbeat()
        spoofer.conn.port.settimeout(0.3)
        with pytest.raises(OSError):  # nothing is sent to the spoofer's address
            spoofer.conn.port.recvfrom(4096)
        t = time.monotonic()
        while sim.stats["peer_heartbeats"] == before and time.monotonic() - t < 3:
            time.sleep(0.01)
        assert sim.stats["peer_heartbeats"] > before  # the vehicle got it
    finally:
        spoofer.close()
        sim.stop()
        lk.close()


def test_udpout_accepts_only_the_address_it_calls():
    sim = SimulatedSub("udpin:127.0.0.1:0", time_scale=10.0).start()
    lk = deploy_link.VehicleLink(f"udpout:127.0.0.1:{sim.local_port}")
    lk.send_heartbeat()  # binds our socket; the vehicle learns our address
    spoofer = SecondSender(lk.local_port, system=1, component=1)
    try:
        for _ in range(5):
            spoofer.heartbeat("MANUAL")
        msgs = _poll_until(
            lk, lambda ms: lk.foreign_frames >= 5 and any(lk.is_vehicle_heartbeat(m) for m in ms)
        )
        assert msgs and all(m._addr == lk.vehicle_addr for m in msgs)
    finally:
        spoofer.close()
        sim.stop()
        lk.close()


@pytest.mark.parametrize(
    "kw", [{"source_system": 300}, {"vehicle_system": 0}, {"source_component": True}]
)
def test_invalid_ids_are_refused(kw):
    with pytest.raises(ValueError, match="1..255"):
        deploy_link.VehicleLink("udpin:127.0.0.1:0", **kw)
