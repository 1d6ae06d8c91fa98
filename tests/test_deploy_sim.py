"""The simulated ArduSub vehicle's protocol and kinematics, driven by hand over UDP."""

import math
import time

import numpy as np
import pytest

from jaxrov.deploy import link as deploy_link
from jaxrov.deploy.sim import GUIDED_VEL_TIMEOUT_S, SimParams, SimulatedSub

SCALE = 10.0
mav = deploy_link.mavlink


@pytest.fixture
def pair():
    made = []

    def make(**kw):
        sim = SimulatedSub("udpin:127.0.0.1:0", SimParams(**kw), time_scale=SCALE).start()
        link = deploy_link.VehicleLink(f"udpout:127.0.0.1:{sim.local_port}")
        made.append((sim, link))
        return sim, link

    yield make
    for sim, link in made:
        link.close()
        sim.stop()


def collect(link, sim, mission_s, until=None):
    """Messages received over ``mission_s`` of the simulator's time (heartbeat sent each
    0.1 s wall so the vehicle knows where to answer)."""
    out, t_end = [], sim.now() + mission_s
    while sim.now() < t_end:
        link.send_heartbeat()
        out += link.poll()
        if until is not None and until(out):
            break
        time.sleep(0.005)
    return out


def first(msgs, kind, **match):
    for m in msgs:
        if m.get_type() == kind and all(getattr(m, k) == v for k, v in match.items()):
            return m
    return None


def test_heartbeat_mode_ack_and_guided_needs_position(pair):
    sim, link = pair()
    msgs = collect(link, sim, 1.5, until=lambda ms: first(ms, "HEARTBEAT"))
    hb = first(msgs, "HEARTBEAT")
    assert link.is_vehicle_heartbeat(hb) and hb.custom_mode == deploy_link.ARDUSUB_MODES["MANUAL"]
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    link.pin(hb)
    link.request_mode(deploy_link.GUIDED)
    msgs = collect(
        link, sim, 2.5, until=lambda ms: first(ms, "HEARTBEAT", custom_mode=deploy_link.GUIDED)
    )
    ack = first(msgs, "COMMAND_ACK", command=mav.MAV_CMD_DO_SET_MODE)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert first(msgs, "HEARTBEAT", custom_mode=deploy_link.GUIDED) is not None
    # the SET_MODE message path, and the refusal without a position estimate
    sim2, link2 = pair(has_position=False)
    link2.pin(
        first(collect(link2, sim2, 1.5, until=lambda ms: first(ms, "HEARTBEAT")), "HEARTBEAT")
    )
    link2.conn.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, deploy_link.GUIDED)
    msgs = collect(link2, sim2, 1.0, until=lambda ms: first(ms, "COMMAND_ACK"))
    assert first(msgs, "COMMAND_ACK").result == mav.MAV_RESULT_FAILED
    assert sim2.custom_mode == deploy_link.ARDUSUB_MODES["MANUAL"]


def test_message_intervals_are_honoured(pair):
    sim, link = pair()
    link.pin(first(collect(link, sim, 1.5, until=lambda ms: first(ms, "HEARTBEAT")), "HEARTBEAT"))
    link.request_message_interval(deploy_link.MSG_LOCAL_POSITION_NED, 0.2)  # 5 Hz
    link.request_message_interval(deploy_link.MSG_ATTITUDE, 0.1)  # 10 Hz
    msgs = collect(link, sim, 4.0)
    n_pos = sum(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
    n_att = sum(m.get_type() == "ATTITUDE" for m in msgs)
    assert 14 <= n_pos <= 22 and 30 <= n_att <= 42
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert (
        all(a.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL and a.result == 0 for a in acks) and acks
    )


def guided_armed(sim, link):
    link.pin(first(collect(link, sim, 1.5, until=lambda ms: first(ms, "HEARTBEAT")), "HEARTBEAT"))
    link.request_arm(True)
    link.request_mode(deploy_link.GUIDED)
    collect(link, sim, 0.5)
    assert sim.armed and sim.custom_mode == deploy_link.GUIDED


def test_setpoint_type_mask_rules_timeout_and_limits(pair):
    sim, link = pair(start_ned=(0.0, 0.0, 0.0), max_speed_mps=1.0, max_accel_mps2=0.5)
    link.pin(first(collect(link, sim, 1.5, until=lambda ms: first(ms, "HEARTBEAT")), "HEARTBEAT"))
    link.send_velocity_yaw(0.5, 0.0, 0.0, 0.0)  # MANUAL: ignored
    collect(link, sim, 0.3)
    assert sim.stats["setpoints_ignored_mode"] == 1
    guided_armed(sim, link)
    # velocity without the acceleration-ignore bits: ArduSub drops it silently
    link.conn.mav.set_position_target_local_ned_send(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x0807, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0
    )
    collect(link, sim, 0.3)
    assert sim.stats["setpoints_ignored_mask"] == 1 and sim.stats["setpoints_accepted"] == 0
    # 0x09C7: velocity + yaw. Move north-east at 2 m/s asked (capped at 1 m/s), yaw 90 deg
    t0 = sim.now()
    while sim.now() < t0 + 4.0:
        link.send_velocity_yaw(2.0 * math.cos(0.5), 2.0 * math.sin(0.5), 0.0, math.pi / 2)
        collect(link, sim, 0.2)
    speed = np.linalg.norm(sim.vel[:2])
    assert speed == pytest.approx(1.0, abs=0.02)
    assert math.atan2(sim.vel[1], sim.vel[0]) == pytest.approx(0.5, abs=0.02)
    assert sim.yaw == pytest.approx(math.pi / 2, abs=0.02)  # 90 deg at 60 deg/s: reached
    # yaw rate limit: the log shows no faster turn than 60 deg/s
    tr = np.array([(r[0], r[4]) for r in sim.track if r[0] >= t0])
    rate = np.abs(np.diff(np.unwrap(tr[:, 1]))) / np.maximum(np.diff(tr[:, 0]), 1e-9)
    assert rate.max() <= math.radians(60.0) * 1.01
    # stop sending: after ArduSub's 3 s timeout the target is zero and the vehicle stops
    t1 = sim.now()
    collect(link, sim, GUIDED_VEL_TIMEOUT_S - 0.8)
    assert np.linalg.norm(sim.vel[:2]) > 0.9  # still moving before the timeout
    collect(link, sim, 0.8 + 2.5)  # timeout, then 2 s of braking at 0.5 m/s^2
    assert np.linalg.norm(sim.vel[:2]) < 0.05
    assert sim.now() - t1 > GUIDED_VEL_TIMEOUT_S


def test_current_drifts_and_noise_is_on_the_reported_position_only(pair):
    sim, link = pair(
        start_ned=(0.0, 0.0, 0.0),
        current_ned_mps=(0.0, 0.2),
        position_noise_m=0.3,
        noise_correlation_s=0.2,
    )
    link.pin(first(collect(link, sim, 1.5, until=lambda ms: first(ms, "HEARTBEAT")), "HEARTBEAT"))
    link.request_message_interval(deploy_link.MSG_LOCAL_POSITION_NED, 0.1)
    t0, e0 = sim.now(), sim.pos[1]
    msgs = collect(link, sim, 5.0)
    drift = (sim.pos[1] - e0) / (sim.now() - t0)
    assert drift == pytest.approx(0.2, abs=0.03)  # MANUAL, no thrust: drifts with the current
    err = []
    track = np.array([r[:3] for r in sim.track])
    for m in msgs:
        if m.get_type() == "LOCAL_POSITION_NED":
            i = np.searchsorted(track[:, 0], m.time_boot_ms * 1e-3) - 1
            err.append(m.y - track[max(i, 0), 2])
    assert len(err) > 30 and 0.15 < np.std(err) < 0.5
