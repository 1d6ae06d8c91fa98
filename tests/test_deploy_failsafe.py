"""Every failsafe by fault injection into the simulated vehicle, over UDP loopback."""

import json
import math
import signal
import threading
import time

import numpy as np
import pytest

from jaxrov.deploy import link as deploy_link
from jaxrov.deploy.loop import read_log
from jaxrov.deploy.mission import mission_from_dict
from jaxrov.deploy.safety import ExitCode
from jaxrov.deploy.sim import SecondSender, SimParams, simulated_run
from jaxrov.export import NumpyPolicy
from jaxrov.imitation import save_constant_policy

SCALE = 10.0
MISSION = {
    "name": "failsafe",
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [],
    "depth_m": 1.0,
    "timeouts": {"heartbeat_wait_s": 3, "command_s": 2, "hold_max_s": 10, "max_duration_s": 60},
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}


def mission(**kw):
    d = json.loads(json.dumps(MISSION))
    d.update(kw)
    return mission_from_dict(d, "failsafe-mission")


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """Always holds heading: the vehicle goes straight on, whatever it sees."""
    return NumpyPolicy.load(save_constant_policy(tmp_path_factory.mktemp("c") / "policy.npz"))


def when(cond, timeout_s=20.0):
    t = time.monotonic()
    while not cond():
        if time.monotonic() - t > timeout_s:
            raise AssertionError("condition not reached")
        time.sleep(0.005)


def after_decisions(n, action, then=None):
    def during(sim, runner):
        when(lambda: runner.decisions >= n or runner.finished)
        action(sim)
        if then is not None:
            then(sim, runner)

    return during


def safety_states(log):
    return [(r["state"], r["reason"]) for r in read_log(log) if r["kind"] == "safety"]


def test_vehicle_killed_heartbeat_lost(straight):
    result, sim, _ = simulated_run(
        mission(), straight, time_scale=SCALE, during=after_decisions(2, lambda s: s.kill())
    )
    assert result.exit_code == ExitCode.HEARTBEAT_LOST and "heartbeat lost" in result.reason


@pytest.mark.parametrize(
    "fault,reason", [("freeze", "stale"), ("repeat", "stale"), ("nan", "non-finite")]
)
@pytest.mark.slow
def test_bad_telemetry_holds_then_resumes(straight, tmp_path, fault, reason):
    """Telemetry stops / repeats the same sample / turns NaN for ~3 s (mission): the loop
    sends zero velocity and holds, then resumes on fresh telemetry and completes."""
    marks = {}

    def inject(sim, runner):
        when(lambda: runner.decisions >= 2)
        marks["on"] = sim.now()
        setattr(sim, fault, True)
        when(lambda: sim.now() > marks["on"] + 3.0)
        setattr(sim, fault, False)
        marks["off"] = sim.now()

    log = tmp_path / "m.jsonl"
    result, sim, _ = simulated_run(
        mission(), straight, time_scale=SCALE, during=inject, log_path=log
    )
    assert result.exit_code == ExitCode.GATE_REACHED
    states = safety_states(log)
    assert any(s == "hold" and reason in r for s, r in states), states
    assert [s for s, _ in states].count("active") >= 2  # active, hold, active again
    sp = np.array(sim.setpoint_log)
    during = sp[(sp[:, 0] > marks["on"] + 1.5) & (sp[:, 0] < marks["off"])]
    assert len(during) > 5 and np.allclose(during[:, 1:3], 0.0)  # holding: zero velocity
    later = sp[sp[:, 0] > marks["off"] + 1.0]
    assert np.any(np.linalg.norm(later[:, 1:3], axis=1) > 0.4)  # moving again


def test_telemetry_lost_for_too_long_stops(straight):
    m = mission(timeouts={"heartbeat_wait_s": 3, "command_s": 2, "hold_max_s": 3})
    result, sim, _ = simulated_run(
        m, straight, time_scale=SCALE, during=after_decisions(2, lambda s: s.set_freeze(True))
    )
    assert result.exit_code == ExitCode.TELEMETRY_LOST
    assert np.allclose(sim.setpoint_log[-1][1:3], 0.0)


@pytest.mark.slow
def test_position_jump_holds_until_the_new_track_is_confirmed(straight, tmp_path):
    log = tmp_path / "m.jsonl"

    def jump(sim):
        sim.jump_ned = np.array([0.0, 3.0])  # 3 m east in one 0.1 s sample

    result, sim, _ = simulated_run(
        mission(), straight, time_scale=SCALE, log_path=log, during=after_decisions(2, jump)
    )
    assert result.exit_code == ExitCode.GATE_REACHED
    states = safety_states(log)
    assert any(s == "hold" and "jumped" in r for s, r in states), states
    events = read_log(log)[-1]["safety_events"]
    assert any("new position track accepted" in e for _, e in events)


def test_jump_outside_the_geofence_stops(straight):
    def jump(sim):
        sim.jump_ned = np.array([0.0, 20.0])  # re-localised 8 m beyond the east side

    result, sim, _ = simulated_run(
        mission(), straight, time_scale=SCALE, during=after_decisions(2, jump)
    )
    assert result.exit_code == ExitCode.GEOFENCE
    assert np.allclose(sim.setpoint_log[-1][1:3], 0.0)


def test_pilot_takes_over_and_is_never_fought(straight):
    marks = {}

    def take_over(sim):
        marks["t"] = sim.now()
        sim.pilot_mode("MANUAL")

    def watch(sim, runner):
        when(lambda: runner.finished)
        marks["ignored_at_exit"] = sim.stats["setpoints_ignored_mode"]
        time.sleep(0.3)  # 3 s mission: nothing more may arrive

    result, sim, _ = simulated_run(
        mission(), straight, time_scale=SCALE, during=after_decisions(2, take_over, watch)
    )
    assert result.exit_code == ExitCode.PILOT_OVERRIDE
    assert sim.custom_mode == deploy_link.ARDUSUB_MODES["MANUAL"]
    assert not [
        m for m in sim.mode_log if m[0] > marks["t"] and m[2] == "command"
    ]  # never switched back
    # setpoints sent before the next HEARTBEAT told the loop (1 Hz) are ignored by ArduSub;
    # after the loop knew, none
    assert sim.stats["setpoints_ignored_mode"] == marks["ignored_at_exit"] <= 25
    assert not any(t > marks["t"] for t, *_ in sim.setpoint_log)


def test_driving_out_of_the_workspace_trips_the_geofence(straight):
    # heading east from the west part of the entry side: straight on, out of the east side
    m = mission(sim={"start_ned": [2, 6], "start_heading_deg": 90})
    result, sim, _ = simulated_run(m, straight, time_scale=SCALE)
    assert result.exit_code == ExitCode.GEOFENCE and "outside the workspace" in result.reason
    east = max(row[2] for row in sim.track)
    assert 14.0 < east < 15.0  # stopped just past the 2 m margin of the 12 m side


def test_virtual_obstacle_closer_than_the_stop_distance_stops(straight):
    m = mission(obstacles=[{"ned": [6.0, 6.2], "radius_m": 1.2}])
    result, sim, _ = simulated_run(m, straight, time_scale=SCALE)
    assert result.exit_code == ExitCode.OBSTACLE
    track = np.array([row[1:3] for row in sim.track])
    gap = np.min(np.linalg.norm(track - [6.0, 6.2], axis=1)) - 1.2
    assert 0.0 < gap < 0.5  # stopped inside the stop distance, before touching it


def test_mission_time_limit(straight):
    m = mission(timeouts={"heartbeat_wait_s": 3, "command_s": 2, "max_duration_s": 6})
    result, _, _ = simulated_run(m, straight, time_scale=SCALE)
    assert result.exit_code == ExitCode.MISSION_TIMEOUT


@pytest.mark.slow
def test_current_and_noise_still_cross(straight):
    """A 0.05 m/s cross current (about 1.5 m of drift over the crossing) and 0.15 m
    USBL-like noise: the straight policy still makes the 6 m gate from the centre of the
    entry side, and no jump is falsely flagged."""
    p = SimParams(start_ned=(1.0, 6.0, 1.0), current_ned_mps=(0.0, 0.05), position_noise_m=0.15)
    result, sim, runner = simulated_run(mission(), straight, time_scale=SCALE, params=p)
    assert result.exit_code == ExitCode.GATE_REACHED
    final_e = sim.track[-1][2]
    assert final_e > 6.7  # drifted east with the current
    assert not any("jumped" in e for _, e in runner.safety.events)


# ---- issue 11: hostile and broken links ----------------------------------------------


def envelope_ok(sim, m):
    """Every setpoint that reached the vehicle is finite and inside the mission's envelope."""
    raw = np.array([s[1:5] for s in sim.raw_setpoints]).reshape(-1, 4)
    assert np.all(np.isfinite(raw)), "a non-finite value reached the vehicle"
    assert np.all(np.hypot(raw[:, 0], raw[:, 1]) <= m.speed_mps + 1e-6)
    assert np.all(np.abs(raw[:, 2]) <= m.max_depth_rate_mps + 1e-6)
    # every command is addressed to the pinned vehicle, system 1, autopilot component 1
    assert {(s[6], s[7]) for s in sim.raw_setpoints} == {(1, 1)}


@pytest.mark.parametrize(
    "field,value,reason",
    [("z", math.nan, "non-finite"), ("yaw", math.inf, "non-finite"), ("z", 1e30, "depth")],
)
@pytest.mark.slow
def test_a_bad_field_in_a_fix_never_reaches_the_vehicle(straight, tmp_path, field, value, reason):
    """Issue 11.1: finite x, y with a NaN / inf / 1e30 depth or yaw for 2 s: those fixes are
    refused (hold), no such value reaches a command, and the crossing completes."""
    m = mission()

    def inject(sim, runner):
        when(lambda: runner.decisions >= 2)
        sim.override = {field: value}
        t = sim.now()
        when(lambda: sim.now() > t + 2.0)
        sim.override = {}

    log = tmp_path / "m.jsonl"
    result, sim, runner = simulated_run(m, straight, time_scale=SCALE, during=inject, log_path=log)
    assert result.exit_code == ExitCode.GATE_REACHED
    assert any(s == "hold" and reason in r for s, r in safety_states(log)), safety_states(log)
    envelope_ok(sim, m)
    assert runner.guarded == 0  # nothing had to be caught at the last line either
    assert abs(sim.track[-1][3] - 1.0) < 0.3  # depth still held


@pytest.mark.slow
def test_one_far_future_frame_costs_one_sample_not_the_mission(straight, tmp_path):
    """Issue 11.2: a single fix stamped an hour ahead is refused; later real fixes go on."""
    log = tmp_path / "m.jsonl"
    result, sim, runner = simulated_run(
        mission(),
        straight,
        time_scale=SCALE,
        log_path=log,
        during=after_decisions(2, lambda s: s.future_frame(3600.0)),
    )
    assert result.exit_code == ExitCode.GATE_REACHED
    refused = [r for r in read_log(log) if r["kind"] == "telemetry" and not r["accepted"]]
    assert any("ahead of the vehicle clock" in r.get("reason", "") for r in refused)
    assert len(refused) <= 3 and runner.safety.clock_resyncs == 0


@pytest.mark.slow
def test_autopilot_clock_restart_is_resynchronised(straight, tmp_path):
    """Issue 11.2: time_boot_ms restarts from 0 (reboot): re-synchronised after a few
    consistent samples, the crossing completes, and 'stale telemetry' is never the reason."""
    log = tmp_path / "m.jsonl"
    result, sim, runner = simulated_run(
        mission(),
        straight,
        time_scale=SCALE,
        log_path=log,
        during=after_decisions(2, lambda s: s.restart_clock()),
    )
    assert result.exit_code == ExitCode.GATE_REACHED
    assert runner.safety.clock_resyncs == 1
    assert any("re-synchronised" in e for _, e in runner.safety.events)


def test_holds_and_resumes_never_decide_faster_than_trained(straight, tmp_path):
    """Issue 11.3: a NaN fix twice a second: holds and resumes, but the policy decides at
    most once per decision period (the resume continues the current step)."""
    m = mission(
        timeouts={"heartbeat_wait_s": 3, "command_s": 2, "hold_max_s": 10, "max_duration_s": 14}
    )

    def flicker(sim, runner):
        when(lambda: runner.decisions >= 1)
        while not runner.finished:
            sim.nan = True
            t = sim.now()
            when(lambda t=t: sim.now() > t + 0.1 or runner.finished)
            sim.nan = False
            when(lambda t=t: sim.now() > t + 0.5 or runner.finished)

    log = tmp_path / "m.jsonl"
    result, sim, runner = simulated_run(m, straight, time_scale=SCALE, during=flicker, log_path=log)
    assert result.exit_code in (ExitCode.GATE_REACHED, ExitCode.MISSION_TIMEOUT)
    holds = [s for s, _ in safety_states(log)].count("hold")
    assert holds >= 5  # it did hold and resume many times
    gaps = np.diff(runner.decision_times)
    assert len(gaps) >= 3 and gaps.min() >= (1 - 0.05) * m.decision_period_s - 1e-9
    envelope_ok(sim, m)


@pytest.mark.parametrize(
    "patch,code",
    [
        ({"obstacles": [{"ned": [1.2, 6.0], "radius_m": 0.5}]}, ExitCode.OBSTACLE),
        ({"sim": {"start_ned": [-4, 6], "start_heading_deg": 0}}, ExitCode.GEOFENCE),
    ],
)
def test_a_start_the_geofence_refuses_is_refused_before_arming(straight, patch, code):
    """Issue 11.4: starting inside an obstacle's stop distance or outside the workspace
    exits before any mode change or arming."""
    result, sim, _ = simulated_run(mission(**patch), straight, time_scale=SCALE)
    assert result.exit_code == code and "at the start" in result.reason
    assert sim.stats["arm_requests"] == 0 and sim.stats["mode_requests"] == 0
    assert not sim.armed and sim.custom_mode == deploy_link.ARDUSUB_MODES["MANUAL"]
    assert not sim.raw_setpoints


def test_refused_guided_leaves_the_vehicle_disarmed(straight):
    """Issue 11.4: GUIDED is requested before arming, so a refusal leaves it as found."""
    p = SimParams(start_ned=(1.0, 6.0, 1.0), has_position=False)
    result, sim, _ = simulated_run(mission(), straight, time_scale=SCALE, params=p)
    assert result.exit_code == ExitCode.SETUP_REFUSED and "refused GUIDED" in result.reason
    assert not sim.armed and sim.stats["arm_requests"] == 0
    assert sim.custom_mode == deploy_link.ARDUSUB_MODES["MANUAL"]


def test_refused_arming_restores_the_mode_we_found(straight, tmp_path):
    p = SimParams(start_ned=(1.0, 6.0, 1.0), arm_refused=True)
    log = tmp_path / "m.jsonl"
    result, sim, _ = simulated_run(mission(), straight, time_scale=SCALE, params=p, log_path=log)
    assert result.exit_code == ExitCode.SETUP_REFUSED and "not armed" in result.reason
    assert not sim.armed and sim.custom_mode == deploy_link.ARDUSUB_MODES["MANUAL"]
    assert "MANUAL restored" in result.reason
    assert not sim.raw_setpoints


def test_a_set_up_failure_after_we_armed_disarms(straight):
    """The pilot switches mode the moment we arm: set-up fails, and we disarm (the pilot's
    mode is left alone)."""

    def pilot(sim, runner):
        when(lambda: sim.armed or runner.finished)
        sim.pilot_mode("STABILIZE")

    result, sim, _ = simulated_run(mission(), straight, time_scale=SCALE, during=pilot)
    assert result.exit_code == ExitCode.SETUP_REFUSED and "disarmed" in result.reason
    assert not sim.armed and sim.custom_mode == deploy_link.ARDUSUB_MODES["STABILIZE"]
    assert not sim.raw_setpoints


def _spoof(kind):
    """Spoofed MANUAL heartbeats (and a false track) during the crossing, every 50 ms wall."""

    def during(sim, runner):
        when(lambda: runner.decisions >= 2 or runner.finished)
        hb = deploy_link.mavlink.MAVLink_heartbeat_message(
            deploy_link.mavlink.MAV_TYPE_SUBMARINE,
            deploy_link.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            deploy_link.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | deploy_link.mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
            deploy_link.ARDUSUB_MODES["MANUAL"],
            4,
            3,
        )
        other = SecondSender(runner.link.local_port) if kind == "second-sender" else None
        t_end = time.monotonic() + 20
        while not runner.finished and time.monotonic() < t_end:
            if kind == "other-component":
                sim.send_as(hb, 1, 42)
            elif kind == "other-system":
                sim.send_as(hb, 2, 1)
            elif kind == "vehicle-ids":
                sim.send_as(hb, 1, 1)
            else:  # another address, the vehicle's ids, and a consistent false track
                other.heartbeat("MANUAL")
                other.fix(sim.time_boot_ms(), (6.0, 6.0, 1.0))
            time.sleep(0.05)
        if other is not None:
            other.close()

    return during


@pytest.mark.parametrize("kind", ["other-component", "other-system", "second-sender"])
@pytest.mark.slow
def test_spoofed_heartbeats_and_tracks_are_ignored(straight, kind):
    """Issue 11.9: the vehicle is pinned by system id, component id and address."""
    m = mission(obstacles=[{"ned": [6.0, 8.5], "radius_m": 1.0}])
    result, sim, runner = simulated_run(m, straight, time_scale=SCALE, during=_spoof(kind))
    assert result.exit_code == ExitCode.GATE_REACHED, result.reason
    assert runner.link.foreign_frames > 10
    envelope_ok(sim, m)


def test_without_signing_a_forged_vehicle_heartbeat_stops_the_mission(straight):
    """What is NOT guaranteed without signing: a frame forged with the vehicle's address and
    ids is the vehicle's. It can stop the mission (here: exit 9), never make it command
    beyond its envelope."""
    m = mission()
    result, sim, _ = simulated_run(m, straight, time_scale=SCALE, during=_spoof("vehicle-ids"))
    assert result.exit_code == ExitCode.PILOT_OVERRIDE
    envelope_ok(sim, m)


def test_with_signing_a_forged_vehicle_heartbeat_is_rejected(straight):
    key = bytes(range(32))

    def during(sim, runner):
        _spoof("vehicle-ids")(sim, runner)

    def stop_later(sim, runner):
        threading.Thread(target=during, args=(sim, runner), daemon=True).start()
        when(lambda: runner.decisions >= 5 or runner.finished)
        runner.request_stop(signal.SIGINT)

    result, sim, runner = simulated_run(
        mission(),
        straight,
        time_scale=SCALE,
        vehicle_signing_key=key,
        signing_key=key,
        during=stop_later,
    )
    assert result.exit_code == ExitCode.SIGINT and result.decisions >= 5
    assert runner.link.signature_rejects > 10


def test_a_vehicle_with_another_system_id_is_not_taken(straight):
    m = mission(timeouts={"heartbeat_wait_s": 2, "command_s": 2})
    result, sim, _ = simulated_run(m, straight, time_scale=SCALE, sim_system=2)
    assert result.exit_code == ExitCode.NO_VEHICLE and "system 2 component 1" in result.reason
    assert sim.stats["mode_requests"] == 0 and sim.stats["interval_requests"] == 0
