"""Every failsafe by fault injection into the simulated vehicle, over UDP loopback."""

import json
import time

import numpy as np
import pytest

from jaxrov.deploy import link as deploy_link
from jaxrov.imitation import save_constant_policy
from jaxrov.deploy.loop import read_log
from jaxrov.deploy.mission import mission_from_dict
from jaxrov.deploy.safety import ExitCode
from jaxrov.deploy.sim import SimParams, simulated_run
from jaxrov.export import NumpyPolicy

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
