"""The failsafe state machine, fed by hand (no sockets, no clocks)."""

import math
import signal

import numpy as np
import pytest

from jaxrov.deploy.safety import ExitCode, SafetyLimits, SafetyMonitor, distance_outside_polygon

WS = ((0.0, 0.0), (0.0, 20.0), (25.0, 20.0), (25.0, 0.0))
GUIDED, MANUAL = 4, 19


def monitor(**kw):
    lim = SafetyLimits(
        workspace_ned=WS, obstacles_ned=((10.0, 10.0),), obstacle_radii_m=(1.0,), **kw
    )
    m = SafetyMonitor(lim, start_time_s=0.0)
    m.heartbeat(0.0, GUIDED, True)
    m.engage()
    return m


def fresh(m, t, pos=(5.0, 5.0), heading=0.0, stamp=None):
    return m.telemetry(t, np.array(pos), heading, t if stamp is None else stamp)


def test_fresh_telemetry_allows_motion_and_stale_holds_then_resumes():
    m = monitor()
    assert fresh(m, 0.1)
    assert m.evaluate(0.2).command == "motion"
    m.heartbeat(0.9, GUIDED, True)
    assert m.evaluate(1.05).command == "motion"  # 0.95 s old: not yet stale
    v = m.evaluate(1.2)  # 1.1 s old
    assert (v.command, v.state, v.terminal) == ("hold", "hold", False)
    assert "stale" in v.reason
    assert fresh(m, 1.3, pos=(5.1, 5.0))
    assert m.evaluate(1.35).command == "motion"
    assert any("resume" in e for _, e in m.events)


def test_frozen_samples_with_the_same_stamp_are_not_fresh():
    m = monitor()
    assert fresh(m, 0.1, stamp=0.1)
    for t in (0.5, 0.9, 1.3):
        assert not fresh(m, t, stamp=0.1)  # the same sample re-sent
        m.heartbeat(t, GUIDED, True)
    assert m.evaluate(1.3).command == "hold"


def test_hold_too_long_ends_with_telemetry_lost_and_never_resumes():
    m = monitor(hold_max_s=2.0)
    fresh(m, 0.0)
    for t in np.arange(0.5, 3.6, 0.5):  # hold from 1.5 s (first stale check) to 3.5 s
        m.heartbeat(t, GUIDED, True)
        v = m.evaluate(t)
    assert v.command == "hold"  # held exactly 2.0 s: not yet more than hold_max_s
    m.heartbeat(3.8, GUIDED, True)
    v = m.evaluate(3.8)
    assert v.exit_code == ExitCode.TELEMETRY_LOST and v.command == "stop"
    fresh(m, 3.9, pos=(5.0, 5.1))
    assert m.evaluate(3.9).exit_code == ExitCode.TELEMETRY_LOST  # terminal stays terminal


def test_heartbeat_lost_stops_with_its_exit_code():
    m = monitor()
    for t in np.arange(0.0, 2.9, 0.1):
        fresh(m, t, pos=(5.0 + 0.01 * t, 5.0))
    assert m.evaluate(2.95).command == "motion"  # last heartbeat at 0.0: 2.95 s < 3 s
    v = m.evaluate(3.05)
    assert (v.command, v.exit_code) == ("stop", ExitCode.HEARTBEAT_LOST)
    assert "heartbeat" in v.reason


@pytest.mark.parametrize("bad", [(math.nan, 5.0), (5.0, math.inf)])
def test_non_finite_position_holds_until_a_good_sample(bad):
    m = monitor()
    fresh(m, 0.0)
    assert not fresh(m, 0.1, pos=bad)
    v = m.evaluate(0.15)
    assert v.command == "hold" and "non-finite" in v.reason
    assert fresh(m, 0.2, pos=(5.05, 5.0))
    assert m.evaluate(0.25).command == "motion"


def test_nan_heading_holds():
    m = monitor()
    fresh(m, 0.0)
    assert not m.telemetry(0.1, np.array([5.0, 5.0]), math.nan, 0.1)
    assert m.evaluate(0.1).command == "hold"


def test_single_jump_holds_and_the_old_track_resumes():
    m = monitor(max_speed_mps=1.5, jump_tolerance_m=1.0)
    fresh(m, 0.0, pos=(5.0, 5.0))
    assert not fresh(m, 0.1, pos=(9.0, 5.0))  # 4 m in 0.1 s: impossible
    v = m.evaluate(0.1)
    assert v.command == "hold" and "jumped" in v.reason
    assert fresh(m, 0.2, pos=(5.1, 5.0))  # consistent with the last good fix
    assert m.evaluate(0.2).command == "motion"
    np.testing.assert_allclose(m.position_ned, [5.1, 5.0])


def test_a_persistent_offset_is_accepted_only_after_confirm_samples():
    m = monitor(confirm_samples=3)
    fresh(m, 0.0, pos=(5.0, 5.0))
    assert not fresh(m, 0.1, pos=(9.0, 5.0))
    assert not fresh(m, 0.2, pos=(9.05, 5.0))
    assert m.evaluate(0.2).command == "hold"
    assert fresh(m, 0.3, pos=(9.1, 5.0))  # third consistent sample: a new track
    assert m.evaluate(0.3).command == "motion"


def test_a_legitimate_fast_move_is_not_a_jump():
    m = monitor(max_speed_mps=1.5, jump_tolerance_m=0.0)
    fresh(m, 0.0, pos=(5.0, 5.0))
    assert fresh(m, 1.0, pos=(6.4, 5.0))  # 1.4 m in 1 s < 1.5 m/s


def test_geofence_margin_and_obstacle_stop():
    m = monitor(geofence_margin_m=2.0)
    fresh(m, 0.0, pos=(1.0, 5.0))
    assert fresh(m, 1.0, pos=(-1.5, 5.0))  # 1.5 m outside: inside the margin
    assert m.evaluate(1.0).command == "motion"
    assert fresh(m, 2.0, pos=(-2.5, 5.0))  # 2.5 m outside
    v = m.evaluate(2.0)
    assert (v.command, v.exit_code) == ("stop", ExitCode.GEOFENCE)
    m = monitor(obstacle_stop_m=0.5)
    fresh(m, 0.0, pos=(10.0, 7.0))  # 3 m from the centre, 2 m from the edge
    assert m.evaluate(0.0).command == "motion"
    fresh(m, 1.0, pos=(10.0, 8.6))  # 0.4 m from the edge
    v = m.evaluate(1.0)
    assert (v.command, v.exit_code) == ("stop", ExitCode.OBSTACLE)


def test_distance_outside_polygon_matches_brute_force():
    rng = np.random.default_rng(0)
    ws = np.array([[0.0, 0.0], [1.0, 20.0], [24.0, 21.0], [25.0, -1.0]])
    dense = np.concatenate(
        [
            a + np.linspace(0, 1, 4001)[:, None] * (b - a)
            for a, b in zip(ws, np.roll(ws, -1, axis=0), strict=True)
        ]
    )
    for p in rng.uniform(-10, 35, size=(50, 2)):
        d = distance_outside_polygon(p, ws)
        from jaxrov.grid import point_in_convex_polygon

        if point_in_convex_polygon(p, ws):
            assert d == 0.0
        else:
            assert d == pytest.approx(np.min(np.linalg.norm(dense - p, axis=1)), abs=1e-2)


def test_pilot_leaving_guided_releases_control():
    m = monitor()
    fresh(m, 0.0)
    m.heartbeat(0.5, MANUAL, True)
    v = m.evaluate(0.5)
    assert (v.command, v.exit_code) == ("release", ExitCode.PILOT_OVERRIDE)
    m.heartbeat(0.6, GUIDED, True)  # even if GUIDED comes back, we never resume
    assert m.evaluate(0.7).command == "release"


def test_mode_before_engaging_is_not_an_override_but_disarm_after_is():
    lim = SafetyLimits(workspace_ned=WS)
    m = SafetyMonitor(lim, 0.0)
    m.heartbeat(0.0, MANUAL, False)
    fresh(m, 0.0)
    assert m.evaluate(0.1).command == "motion"  # not engaged yet: nothing to override
    m.heartbeat(0.2, GUIDED, True)
    m.engage()
    m.heartbeat(0.3, GUIDED, False)
    assert m.evaluate(0.3).exit_code == ExitCode.PILOT_OVERRIDE


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signals_stop_with_128_plus_signal(sig, code):
    m = monitor()
    fresh(m, 0.0)
    m.request_stop(sig)
    v = m.evaluate(0.1)
    assert v.command == "stop" and int(v.exit_code) == code


def test_mission_time_limit_and_precedence():
    m = monitor(max_duration_s=5.0)
    for t in np.arange(0.0, 5.2, 0.5):
        m.heartbeat(t, GUIDED, True)
        fresh(m, t, pos=(5.0 + 0.1 * t, 5.0))
    assert m.evaluate(5.1).exit_code == ExitCode.MISSION_TIMEOUT
    m = monitor()
    fresh(m, 0.0)
    # both stale and heartbeat-lost: the heartbeat rule wins (it ends the run)
    assert m.evaluate(3.5).exit_code == ExitCode.HEARTBEAT_LOST


# ---- issue 11: every field, and the vehicle's clock against ours ---------------------


@pytest.mark.parametrize(
    "pos,heading,match",
    [
        ((5.0, 5.0, math.nan), 0.0, "non-finite telemetry (z)"),
        ((5.0, 5.0, 1e30), 0.0, "depth"),
        ((5.0, 5.0, 1.0), math.inf, "non-finite telemetry (yaw)"),
        ((5.0, 5.0, 1.0), 1e30, "heading"),
        ((1e30, 5.0, 1.0), 0.0, "out of range"),
    ],
)
def test_every_field_of_a_fix_must_be_finite_and_in_range(pos, heading, match):
    m = monitor()
    assert m.telemetry(0.1, np.array([5.0, 5.0, 1.0]), 0.0, 0.1)
    assert not m.telemetry(0.2, np.array(pos), heading, 0.2)
    assert match in m.last_reject and m.rejected_fixes == 1
    v = m.evaluate(0.25)
    assert v.command == "hold" and match in v.reason
    assert m.depth_m == 1.0  # the refused depth never replaced the accepted one


def test_one_far_future_stamp_is_refused_and_the_next_real_one_accepted():
    m = monitor()
    assert fresh(m, 0.1, stamp=1000.1)  # the vehicle's clock: 1000 s ahead of ours
    assert not fresh(m, 0.2, stamp=1000.2 + 3600)
    assert "ahead of the vehicle clock" in m.last_reject
    assert fresh(m, 0.3, stamp=1000.3)
    assert m.evaluate(0.35).command == "motion" and m.clock_resyncs == 0


def test_a_clock_restart_is_resynchronised_after_three_consistent_samples():
    m = monitor()
    m.heartbeat(10.0, GUIDED, True)
    assert fresh(m, 10.0, stamp=500.0)
    assert fresh(m, 10.1, stamp=500.1)
    # reboot: time_boot_ms restarts near 0
    assert not fresh(m, 10.2, stamp=0.1) and "backwards" in m.last_reject
    assert not fresh(m, 10.3, stamp=0.2)
    assert m.evaluate(10.3).command == "hold"
    assert fresh(m, 10.4, stamp=0.3)  # the third consistent sample
    assert m.clock_resyncs == 1 and m.evaluate(10.45).command == "motion"
    assert fresh(m, 10.5, stamp=0.4)


def test_inconsistent_far_off_samples_never_resynchronise():
    m = monitor()
    assert fresh(m, 1.0)
    for k, off in enumerate((-400.0, 3600.0, -90.0, 7200.0, -30.0)):
        assert not fresh(m, 1.1 + 0.1 * k, stamp=1.1 + 0.1 * k + off)
    assert m.clock_resyncs == 0
    assert fresh(m, 1.7)


def test_an_out_of_order_sample_is_not_fresh_but_does_not_hold():
    m = monitor()
    assert fresh(m, 1.0) and fresh(m, 1.1)
    assert not fresh(m, 1.15, stamp=1.05) and "out-of-order" in m.last_reject
    assert m.evaluate(1.15).command == "motion"


def test_the_start_check_knows_the_geofence_before_arming():
    m = SafetyMonitor(
        SafetyLimits(workspace_ned=WS, obstacles_ned=((10.0, 10.0),), obstacle_radii_m=(1.0,)),
        0.0,
    )
    assert m.telemetry(0.1, np.array([10.2, 10.0]), 0.0, 0.1)
    v = m.start_check()
    assert v is not None and v.exit_code == ExitCode.OBSTACLE
    m2 = monitor()
    assert fresh(m2, 0.1) and m2.start_check() is None


def test_on_a_vehicle_the_first_fix_needs_three_consistent_samples():
    lim = SafetyLimits(workspace_ned=WS, acquire_samples=3)
    m = SafetyMonitor(lim, 0.0)
    assert not m.telemetry(0.1, np.array([5.0, 5.0]), 0.0, 900.1)  # a stray frame
    assert not m.telemetry(0.2, np.array([60.0, 5.0]), 0.0, 0.2)  # the real track starts
    assert not m.telemetry(0.3, np.array([60.0, 5.1]), 0.0, 0.3)
    assert "acquiring" in m.last_reject and m.position_ned is None
    assert m.telemetry(0.4, np.array([60.0, 5.2]), 0.0, 0.4)
    assert m.start_check().exit_code == ExitCode.GEOFENCE  # the real start, outside
    # a far-future frame after acquisition is refused against the acquired clock
    assert not m.telemetry(0.5, np.array([60.0, 5.2]), 0.0, 3600.5)
