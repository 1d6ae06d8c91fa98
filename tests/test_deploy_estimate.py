"""The state estimate on the vehicle (jaxrov.deploy.estimate) and the rough harbour of the
simulated vehicle, by fault injection over UDP loopback (time-scaled like the other deploy
tests)."""

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxrov import disturbance, estimator, task
from jaxrov.deploy import estimate as dest
from jaxrov.deploy import link as deploy_link
from jaxrov.deploy.loop import read_log
from jaxrov.deploy.mission import MissionError, check_policy_compatible, mission_from_dict
from jaxrov.deploy.report import main as report_main
from jaxrov.deploy.report import read_truth, summarise
from jaxrov.deploy.safety import ExitCode, SafetyLimits, SafetyMonitor
from jaxrov.deploy.shielding import make_filter
from jaxrov.deploy.sim import SimParams, SimulatedSub, simulated_run
from jaxrov.export import NumpyPolicy
from jaxrov.imitation import save_constant_policy

SCALE = 10.0
BASE = {
    "name": "estimate-test",
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [],
    "depth_m": 1.0,
    # heartbeat_lost_s at its bound (10 mission s, 1 s of wall time at 10x): these missions
    # are not about the heartbeat, and 3 s (0.3 s of wall time) failed on a loaded host
    "timeouts": {
        "heartbeat_wait_s": 5,
        "command_s": 5,
        "hold_max_s": 10,
        "max_duration_s": 60,
        "heartbeat_lost_s": 10,
    },
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}


def mission(**kw):
    d = json.loads(json.dumps(BASE))
    d.update(kw)
    return mission_from_dict(d, "estimate-mission")


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    return NumpyPolicy.load(save_constant_policy(tmp_path_factory.mktemp("c") / "policy.npz"))


# ---- parameters: where they come from, bounds ------------------------------------------
def test_params_from_dict_bounds_and_round_trip():
    p = dest.params_from_dict({"fix_std_m": 0.3, "gate_chi2": None, "max_rejects": 4}, "x")
    assert float(p.fix_std_m) == pytest.approx(0.3) and math.isinf(float(p.gate_chi2))
    assert int(p.max_rejects) == 4
    d = dest.params_to_dict(p)
    assert d["gate_chi2"] is None and json.loads(json.dumps(d)) == d
    assert dest.params_to_dict(dest.params_from_dict(d, "again")) == d
    for bad, word in [
        ({"fix_std": 1}, "unknown"),
        ({"fix_std_m": float("nan")}, "finite"),
        ({"fix_std_m": True}, "finite"),
        ({"fix_std_m": 7.0}, "[0.0, 5.0]"),
        ({"adapt_rate": -0.1}, "adapt_rate"),
        ({"max_rejects": 2.5}, "whole"),
        ({"gate_chi2": 0.5}, "gate_chi2"),
        ({"fix_std_m": None}, "finite"),
        ({"fix_std_m": 0.01, "fix_std_min_m": 0.05}, "fix_std_min_m <= fix_std_m"),
    ]:
        with pytest.raises(ValueError, match="where") as e:
            dest.params_from_dict(bad, "where")
        assert word in str(e.value)


def test_mission_estimator_block_is_validated():
    m = mission(estimator={"fix_std_m": 0.3, "update_period_s": 1.0})
    assert m.estimator["params"] == {"fix_std_m": 0.3} and m.estimator["update_period_s"] == 1.0
    for bad, word in [
        ({"fix_std_m": -1}, "estimator.fix_std_m"),
        ({"nonsense": 1}, "unknown"),
        ({"update_period_s": 0.0}, "update_period_s"),
        ({"passthrough": True, "fix_std_m": 0.3}, "passthrough"),
        ({"passthrough": "yes"}, "passthrough"),
        ([1, 2], "object"),
    ]:
        with pytest.raises(MissionError, match=word):
            mission(estimator=bad)


def test_resolve_policy_meta_then_mission_then_passthrough():
    m0, m1 = mission(), mission(estimator={"fix_std_m": 0.3})
    meta = {"estimator": {"fix_std_m": 0.7}}
    p, src, period = dest.resolve(meta, m1)
    assert float(p.fix_std_m) == pytest.approx(0.7) and src == "policy meta" and period == 2.0
    p, src, _ = dest.resolve({}, m1)
    assert float(p.fix_std_m) == pytest.approx(0.3) and src == "mission"
    p, src, _ = dest.resolve({}, m0)
    assert p is None and src.startswith("passthrough")
    assert dest.resolve(meta, m1, "off")[0] is None
    assert dest.resolve({}, m0, "default")[0] == estimator.EstimatorParams()
    assert dest.resolve(meta, mission(estimator={"passthrough": True}))[1] == "policy meta"
    with pytest.raises(ValueError, match="policy meta"):
        dest.resolve({"estimator": {"fix_std_m": "big"}}, m0)


# ---- the filter on the vehicle against jaxrov.estimator called by hand ---------------------
def test_vehicle_estimator_is_jaxrov_estimator_once_per_decision():
    """Commanded velocity (0.5, 0) m/s, a fix before each decision: the vehicle estimator's
    steps are exactly predict(commanded step) + update(newest fix) with the same params."""
    params = estimator.EstimatorParams()
    ve = dest.VehicleEstimator(params, 2.0)
    rng = np.random.default_rng(0)
    ve.fix(0.0, [1.0, 2.0, 0.5], 0.1, 0.0)
    ve.command(0.0, (0.5, 0.0), 0.1)
    ref = estimator.init(np.float32([1.0, 2.0]), np.float32(0.1), params)
    gates = []
    for k in range(1, 8):
        t = 2.0 * k
        z = np.array([1.0 + 1.0 * k, 2.0]) + rng.normal(0, 0.3, 2)
        if k == 5:
            z = z + [6.0, 0.0]  # a multipath jump, well outside the gate
        ve.fix(t - 0.05, z, 0.1, t - 0.05)
        ve.command(t - 0.05, (0.5, 0.0), 0.1)  # the same command re-sent
        gates.append(ve.step(t))
        ref = estimator.predict(ref, np.float32([1.0, 0.0]), np.float32(2.0), params, 0.0)
        # the fix came 0.05 s before the step: fused as 0.05 s old (the delayed update)
        z32, step = z.astype(np.float32), np.float32([1.0, 0.0])
        ref = estimator.update(ref, z32, np.float32(0.1), True, params, 0.05, step, 2.0)
        np.testing.assert_allclose(ve.state.pos_ned, ref.pos_ned, atol=1e-5)
        np.testing.assert_allclose(ve.state.p_pp, ref.p_pp, rtol=1e-5)
    assert gates[4] == "rejected" and gates.count("accepted") == 6
    pos, h, std, _ = ve.current(14.0)
    assert std == pytest.approx(math.sqrt(float(ref.p_pp) + 0.15**2), rel=1e-5)
    # between steps: propagated with the commanded motion (1 s at 0.5 m/s north)
    pos1, _, std1, _ = ve.current(15.0)
    assert pos1[0] - pos[0] == pytest.approx(0.5 + float(ref.drift_ned_mps[0]), abs=1e-4)
    assert std1 > std
    # the drift the shield is given is the filter's (a copy); passthrough has none
    drift, drift_std = ve.drift()
    np.testing.assert_array_equal(drift, np.asarray(ref.drift_ned_mps, np.float64))
    assert drift_std == pytest.approx(math.sqrt(float(ref.p_vv)), rel=1e-6)
    assert ve.drift()[0] is not drift
    assert dest.VehicleEstimator(None, 2.0).drift() is None


def test_a_late_fix_is_fused_as_the_pose_of_its_stamp():
    """A USBL fix arriving 2 s after the pose it describes (its stamp says so): the vehicle
    estimator's step is the delayed-measurement update with that age, and tracks the vehicle
    where taking the fix for now would trail it by a decision's run."""
    params = estimator.EstimatorParams()
    rng = np.random.default_rng(1)
    late, naive = (dest.VehicleEstimator(params, 2.0) for _ in range(2))
    for ve in (late, naive):
        ve.fix(0.0, [1.0, 2.0, 0.5], 0.0, 0.0)
        ve.command(0.0, (0.5, 0.0), 0.0)
    ref = estimator.init(np.float32([1.0, 2.0]), np.float32(0.0), params)
    err_late, err_naive = [], []
    for k in range(1, 12):
        t = 2.0 * k
        truth = np.array([1.0 + 1.0 * k, 2.0])
        z = truth - [1.0, 0.0] + rng.normal(0, 0.1, 2)  # the pose of 2 s ago
        late.fix(t - 0.05, z, 0.0, t - 2.05, age_s=1.95)
        naive.fix(t - 0.05, z, 0.0, t - 2.05)
        for ve in (late, naive):
            ve.command(t - 0.05, (0.5, 0.0), 0.0)
            assert ve.step(t) == "accepted"
        assert late.last_fix_age_s == pytest.approx(2.0)
        step = np.float32([1.0, 0.0])
        ref = estimator.predict(ref, step, np.float32(2.0), params, 0.0)
        ref = estimator.update(
            ref, z.astype(np.float32), np.float32(0.0), True, params, 2.0, step, 2.0
        )
        np.testing.assert_allclose(late.state.pos_ned, ref.pos_ned, atol=1e-5)
        err_late.append(np.linalg.norm(late.current(t)[0] - truth))
        err_naive.append(np.linalg.norm(naive.current(t)[0] - truth))
    assert np.mean(err_late[-6:]) < 0.15 < 0.7 < np.mean(err_naive[-6:])


def test_restart_after_max_rejects_and_no_fix_steps():
    params = estimator.make_params(max_rejects=2)
    ve = dest.VehicleEstimator(params, 2.0)
    ve.fix(0.0, [0.0, 0.0], 0.0, 0.0)
    out = []
    for k in range(1, 5):
        ve.fix(2.0 * k - 0.1, [20.0, 0.0], 0.0, 2.0 * k - 0.1)  # a new, far track
        out.append(ve.step(2.0 * k))
    assert out == ["rejected", "rejected", "restart", "accepted"]
    assert ve.current(8.0)[0][0] == pytest.approx(20.0, abs=0.5)
    assert ve.step(10.0) == "no-fix" and ve.gate_counts["no-fix"] == 1


def test_process_noise_scales_with_the_step_interval():
    """Two half-period steps grow the uncertainty like one full period (no fix between)."""
    params = estimator.EstimatorParams()
    a, b = dest.VehicleEstimator(params, 2.0), dest.VehicleEstimator(params, 2.0)
    for ve in (a, b):
        ve.fix(0.0, [0.0, 0.0], 0.0, 0.0)
        ve.command(0.0, (0.5, 0.0), 0.0)
    a.step(2.0)
    b.step(1.0)
    b.step(2.0)
    assert float(b.state.p_pp) == pytest.approx(float(a.state.p_pp), rel=0.02)
    np.testing.assert_allclose(a.state.pos_ned, b.state.pos_ned, atol=1e-6)


def test_passthrough_is_the_fix_exactly():
    ve = dest.VehicleEstimator(None, 2.0)
    fix = np.array([1.0 + 1e-12, 2.0 / 3.0, 5.0])
    ve.fix(0.0, fix, 0.123456789, 0.0)
    pos, h, std, hstd = ve.current(3.0)
    assert pos.dtype == np.float64 and np.array_equal(pos, fix[:2])
    assert h == 0.123456789 and std == 0.0 and hstd == 0.0
    assert ve.step(3.0) == "passthrough" and not ve.due(100.0)


def test_geofence_and_obstacle_rules_count_the_uncertainty_against_us():
    lim = SafetyLimits(
        workspace_ned=((0, 0), (0, 10), (10, 10), (10, 0)),
        obstacles_ned=((5.0, 5.0),),
        obstacle_radii_m=(1.0,),
        geofence_margin_m=1.0,
        obstacle_stop_m=0.5,
    )
    for pos, std, code in [
        ((5.0, 6.8), 0.0, None),  # 0.8 m from the edge
        ((5.0, 6.8), 0.4, ExitCode.OBSTACLE),  # 0.8 - 0.4 < 0.5
        ((-0.8, 2.0), 0.0, None),  # 0.8 m outside, margin 1
        ((-0.8, 2.0), 0.3, ExitCode.GEOFENCE),
        ((float("nan"), 2.0), 0.0, ExitCode.GEOFENCE),
    ]:
        s = SafetyMonitor(lim, 0.0)
        s.check_position(pos, std)
        got = None if s.start_check() is None else s.start_check().exit_code
        assert got == code, (pos, std)
        if std:
            assert "1-sigma" in s.start_check().reason


# ---- the simulated rough harbour -------------------------------------------------------
def collect(vl, sim, mission_s, until=None):
    out, t_end = [], sim.now() + mission_s
    while sim.now() < t_end and not (until and until(out)):
        vl.send_heartbeat()
        out += [(sim.now(), m) for m in vl.poll()]
        time.sleep(0.005)
    return out


def test_harbour_fix_error_is_held_per_usbl_update_with_gaps_and_compass_noise():
    """Streamed at 10 Hz, the error changes only at the 2 Hz USBL updates; a dropout is a
    gap in LOCAL_POSITION_NED (not in ATTITUDE); the compass is noisy; the sim keeps the
    truth. The same seed draws the same episode."""
    h = disturbance.make_params(
        fix_noise_std_m=0.5,
        dropout_prob=0.4,
        dropout_max_steps=2,
        heading_fix_noise_std_rad=math.radians(5.0),
        current_speed_mps=0.2,
        speed_factor=0.8,
    )
    p = SimParams(start_ned=(0.0, 0.0, 0.0), harbour=h, usbl_rate_hz=2.0, seed=3)
    sim = SimulatedSub("udpin:127.0.0.1:0", p, time_scale=SCALE).start()
    vl = deploy_link.VehicleLink(f"udpout:127.0.0.1:{sim.local_port}")
    try:
        hb = lambda ms: any(m.get_type() == "HEARTBEAT" for _, m in ms)  # noqa: E731
        got = collect(vl, sim, 5.0, until=hb)
        vl.pin(next(m for _, m in got if m.get_type() == "HEARTBEAT"))
        for mid in (deploy_link.MSG_LOCAL_POSITION_NED, deploy_link.MSG_ATTITUDE):
            vl.request_message_interval(mid, 0.1)
        got = collect(vl, sim, 12.0)
    finally:
        vl.close()
        sim.stop()
    assert sim.speed_factor == pytest.approx(0.8)
    assert float(np.hypot(*sim.episode.current_mean_ned_mps)) == pytest.approx(0.2, abs=1e-6)
    track = np.array([r[:3] for r in sim.track])
    fixes = [m for _, m in got if m.get_type() == "LOCAL_POSITION_NED"]
    atts = [m for _, m in got if m.get_type() == "ATTITUDE"]
    boot = sim._boot_s
    err = []
    for m in fixes:
        i = np.searchsorted(track[:, 0], m.time_boot_ms * 1e-3 + boot) - 1
        err.append((m.time_boot_ms * 1e-3, m.x - track[i, 1], m.y - track[i, 2]))
    err = np.array(err)
    # held: successive fixes mostly share their error (it changes at most twice a second)
    changes = np.sum(np.hypot(*np.diff(err[:, 1:], axis=0).T) > 0.05)
    assert changes <= 2.0 * 12.0 * 1.2 and np.std(err[:, 1]) > 0.2
    gaps = np.diff(err[:, 0])
    assert gaps.max() >= 0.45  # a dropout: half a second or more without a fix
    att_t = np.array([m.time_boot_ms * 1e-3 for m in atts])
    for i in np.flatnonzero(gaps >= 0.45):  # the compass went on through every USBL gap
        inside = (att_t > err[i, 0]) & (att_t < err[i + 1, 0])
        assert inside.sum() >= 2
    yaw_err = np.array([m.yaw for m in atts])  # the vehicle is not turning: yaw ~ 0 + noise
    assert 0.03 < np.std(yaw_err) < 0.15
    assert len(sim.usbl_log) >= 20 and any(not r[-1] for r in sim.usbl_log)
    again = SimulatedSub("udpin:127.0.0.1:0", p, time_scale=SCALE)
    try:
        for a, b in zip(again.episode, sim.episode, strict=True):
            np.testing.assert_array_equal(a, b)
    finally:
        again.stop()


@pytest.mark.slow
def test_passthrough_decisions_are_todays(straight, tmp_path):
    """No estimator anywhere: each decision's estimate *is* the accepted fix (float64, bit
    for bit), the observation is task.observe of it, and the target is its heading + the
    action's angle: the loop decides as before the estimator existed."""
    log = tmp_path / "m.jsonl"
    m = mission(obstacles=[{"ned": [7.0, 8.5], "radius_m": 1.0}])
    result, sim, runner = simulated_run(m, straight, time_scale=SCALE, log_path=log)
    assert result.exit_code == ExitCode.GATE_REACHED
    recs = read_log(log)
    assert recs[0]["estimator"]["mode"] == "passthrough"
    dec = [r for r in recs if r["kind"] == "decision"]
    assert len(dec) > 5
    cfg = runner.config
    for r in dec:
        assert r["estimate"]["pos_ned"] == r["pose"]["pos_ned"]
        assert r["estimate"]["heading_rad"] == r["pose"]["heading_rad"]
        assert r["estimate"]["pos_std_m"] == 0.0 and r["fix_gate"] == "passthrough"
        obs = task.observe(
            cfg,
            np.asarray(r["pose"]["pos_ned"], np.float32),
            np.float32(r["pose"]["heading_rad"]),
            m.obstacles,
            m.radii,
        )
        np.testing.assert_array_equal(np.asarray(r["obs"], np.float32), obs)
        want = float(cfg.action_angles_rad[r["action"]]) + r["pose"]["heading_rad"]
        assert r["target_heading_rad"] == pytest.approx(math.remainder(want, 2 * math.pi))
    end = recs[-1]
    assert end["estimator_gate"] == {"accepted": 0, "rejected": 0, "restart": 0, "no-fix": 0}


SIDE = [{"ned": [7.0, 8.8], "radius_m": 0.8}]  # its edge 2 m east of the straight track


def _jump_for(mission_s, east_m):
    def during(sim, runner):
        while sim.pos[0] < 5.8 and not runner.finished:  # abeam of the obstacle
            time.sleep(0.002)
        sim.jump_ned = np.array([0.0, east_m])  # multipath: fixes 3 m east, held
        t = sim.now()
        while sim.now() < t + mission_s and not runner.finished:
            time.sleep(0.002)
        sim.jump_ned = np.zeros(2)

    return during


@pytest.mark.slow
def test_a_multipath_jump_stops_on_the_raw_fix_but_not_with_the_estimator(straight, tmp_path):
    """A 3 m multipath jump towards an obstacle held for 3.5 s (the USBL's error is held
    between updates, so the safety monitor re-acquires it as a new track after 3 agreeing
    fixes). On the raw fix (passthrough) that ends in exit 8 although the true track stays
    2 m from the obstacle; with the estimator the filter's gate rejects it and the vehicle
    crosses (the true position would not have caused an exit either)."""
    m_raw = mission(obstacles=SIDE)
    r, sim, _ = simulated_run(m_raw, straight, time_scale=SCALE, during=_jump_for(3.5, 3.0))
    true_gap = np.min(
        np.linalg.norm(np.array([t[1:3] for t in sim.track]) - m_raw.obstacles[0], axis=1)
    )
    assert r.exit_code == ExitCode.OBSTACLE and true_gap - 0.8 > m_raw.obstacle_stop_m + 1.0
    m_est = mission(obstacles=SIDE, estimator={"fix_std_m": 0.3, "max_rejects": 4})
    log = tmp_path / "est.jsonl"
    r, sim, runner = simulated_run(
        m_est, straight, time_scale=SCALE, during=_jump_for(3.5, 3.0), log_path=log
    )
    assert r.exit_code == ExitCode.GATE_REACHED, r.reason
    assert any("new position track" in e for _, e in runner.safety.events)  # it got through
    assert runner.est.gate_counts["rejected"] >= 1 and runner.est.gate_counts["restart"] == 0
    # one filter step per decision in flight (a timer step never splits one): the few extra
    # are the set-up's and the two short holds' on the jump
    assert runner.decisions <= runner.est.steps <= runner.decisions + 6
    recs = read_log(log)
    dec = [x for x in recs if x["kind"] == "decision"]
    assert all(x["estimate"]["pos_std_m"] > 0 for x in dec)
    assert max(abs(x["estimate"]["pos_ned"][1] - 6.0) for x in dec) < 0.6
    # the report, with the simulator's truth: the estimate is nearer the truth than the fixes
    truth = sim.write_truth(tmp_path / "sim_truth.jsonl")
    stats = summarise(recs, read_truth(truth))
    err = stats["truth_error_m"]
    assert err["estimate"]["max"] < 0.6 and err["raw_fix"]["max"] > 2.5
    assert stats["estimator"]["mode"] == "kalman" and stats["estimator"]["gate"]["rejected"] >= 1
    png = tmp_path / "twin.png"
    assert report_main([str(log), "--out", str(png)]) == 0 and png.stat().st_size > 10_000


def _dropouts_only():
    return disturbance.make_params(dropout_prob=0.5, dropout_max_steps=2)


@pytest.mark.parametrize("est", [None, {"fix_std_m": 0.2}])
@pytest.mark.slow
def test_usbl_dropouts_hold_then_resume(straight, est):
    """USBL gaps of 1-2 s (1 Hz updates): the stale-telemetry rule holds (zero velocity)
    and the loop resumes on the next fix, with or without the estimator (it does not license
    dead reckoning); no exit 10, at most one decision per trained period."""
    kw = {} if est is None else {"estimator": est}
    m = mission(**kw)
    p = SimParams(start_ned=(1.0, 6.0, 1.0), harbour=_dropouts_only(), seed=5)
    r, sim, runner = simulated_run(m, straight, time_scale=SCALE, params=p)
    assert r.exit_code == ExitCode.GATE_REACHED, r.reason
    ev = [e for _, e in runner.safety.events]
    assert any(e.startswith("hold: stale telemetry") for e in ev)
    assert any(e.startswith("resume") for e in ev)
    assert sum(not u[-1] for u in sim.usbl_log) >= 2
    times = np.asarray(runner.decision_times)
    assert np.diff(times).min() >= 0.95 * m.decision_period_s * 0.99
    if est is not None:
        assert runner.est.gate_counts["no-fix"] >= 1 or runner.est.gate_counts["accepted"] > 3


@pytest.mark.slow
def test_late_usbl_fixes_are_stamped_late_and_fused_by_their_age(straight, tmp_path):
    """The simulated vehicle's fixes 2 s late (``fix_latency_s``): LOCAL_POSITION_NED reports
    the pose of its own stamp, 2 s behind ATTITUDE's; the loop reads the age from the two,
    the estimator fuses each fix that late, and the mission reaches the gate."""
    m = mission(estimator={"fix_std_m": 0.2})
    p = SimParams(
        start_ned=(1.0, 6.0, 1.0), harbour=disturbance.make_params(fix_latency_s=2.0), seed=2
    )
    log = tmp_path / "m.jsonl"
    r, sim, runner = simulated_run(m, straight, time_scale=SCALE, params=p, log_path=log)
    assert r.exit_code == ExitCode.GATE_REACHED, r.reason
    assert sim.fix_latency_s == 2.0
    ages = [x["fix_age_s"] for x in read_log(log) if x["kind"] == "telemetry" and x["accepted"]]
    assert ages and np.median(ages) == pytest.approx(2.0, abs=0.1)
    assert runner.est.last_fix_age_s == pytest.approx(2.0, abs=0.3)


@pytest.mark.slow
def test_moderate_rough_harbour_demo_policy_reaches_the_gate(demo_policy, tmp_path):
    """The demo policy in a moderately rough harbour (0.2 m fix noise, 0.1 m bias, 3 %
    multipath jumps of 1-3 m, 5 % dropouts, 2 deg compass noise, a 0.1 m/s current, 0.9-1.1
    speed factor) with the default estimator crosses the test site (one obstacle)."""
    h = disturbance.make_params(
        fix_noise_std_m=0.2,
        bias_std_m=0.1,
        outlier_prob=0.03,
        outlier_jump_m=(1.0, 3.0),
        dropout_prob=0.05,
        dropout_max_steps=3,
        heading_fix_noise_std_rad=math.radians(2.0),
        current_speed_mps=0.1,
        speed_factor=(0.9, 1.1),
    )
    m = mission(
        obstacles=[{"ned": [6.0, 6.5], "radius_m": 1.2}],
        estimator={"fix_std_m": 0.3, "bias_std_m": 0.1},
        timeouts={"heartbeat_wait_s": 5, "command_s": 3, "hold_max_s": 10, "max_duration_s": 80},
    )
    p = SimParams(start_ned=(1.0, 6.0, 1.0), harbour=h, seed=0)
    log = tmp_path / "m.jsonl"
    config = check_policy_compatible(m, demo_policy)
    shield_filter = make_filter(demo_policy, config, m)  # deploy.run's default: shield on
    r, sim, runner = simulated_run(
        m, demo_policy, time_scale=SCALE, params=p, log_path=log, action_filter=shield_filter
    )
    track = np.array([t[1:3] for t in sim.track])
    true_gap = np.min(np.linalg.norm(track - m.obstacles[0], axis=1)) - m.radii[0]
    assert true_gap > 0.0  # never touched the obstacle, whatever the exit
    # the exit is the gate, or the documented conservative obstacle stop (estimate + 1 sigma)
    assert r.exit_code in (ExitCode.GATE_REACHED, ExitCode.OBSTACLE), r.reason
    if r.exit_code == ExitCode.OBSTACLE:
        assert "1-sigma" in r.reason
    recs = read_log(log)
    dec = [x for x in recs if x["kind"] == "decision"]
    assert {x["fix_gate"] for x in dec} <= {"accepted", "rejected", "restart", "no-fix"}
    # the shield planned with the filter's drift estimate (shrunk by its sigma; the current
    # is 0.1 m/s)
    drifts = [x["drift_ned_mps"] for x in recs if x["kind"] == "shield"]
    assert drifts and all(d is not None and len(d) == 2 for d in drifts)
    assert max(math.hypot(*d) for d in drifts) < 0.3
    top = summarise(recs)["shield"]["max_drift_mps"]
    assert top == pytest.approx(max(math.hypot(*d) for d in drifts))


# ---- flags --------------------------------------------------------------------------
def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "jaxrov.deploy.run", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    "args,word",
    [
        (["--sim", "--sim-fix-noise-m", "-1"], "--sim-fix-noise-m must lie in [0.0, 5.0]"),
        (["--sim", "--sim-outlier-prob", "2"], "--sim-outlier-prob must lie in"),
        (["--sim", "--sim-speed-factor", "1.2,0.9"], "LO <= HI"),
        (["--sim", "--sim-current-mps", "abc"], "a number or a range"),
        (["--sim", "--sim-usbl-rate-hz", "0"], "--sim-usbl-rate-hz must lie in"),
        (["--sim", "--sim-dropout-max", "0"], "--sim-dropout-max must be 1..20"),
        (["--sim-fix-noise-m", "0.3"], "need --sim"),
        (["--sim", "--estimator", "maybe"], "invalid choice"),
    ],
)
def test_bad_harbour_flags_exit_2_with_the_reason(args, word):
    r = run_cli(*args)
    assert r.returncode == 2 and word in r.stderr, r.stderr


def test_bad_estimator_in_policy_meta_exits_3(tmp_path):
    src = save_constant_policy(tmp_path / "p.npz")
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta_json"]))
    meta["estimator"] = {"fix_std_m": -2}
    arrays["meta_json"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "bad.npz", **arrays)
    r = run_cli("--sim", "--policy", str(tmp_path / "bad.npz"))
    assert r.returncode == 3 and "policy meta 'estimator'.fix_std_m" in r.stderr, r.stderr


def test_sim_cli_rough_preset_prints_its_episode():
    r = subprocess.run(
        [sys.executable, "-m", "jaxrov.deploy.sim", "--sim-harbour", "rough", "--sim-seed", "4"]
        + ["--duration", "0.5", "--time-scale", "10", "--connect", "udpout:127.0.0.1:9"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "rough harbour: fix noise" in r.stdout and "seed 4" in r.stdout


@pytest.mark.slow
def test_course_keeping_holds_the_track_in_a_cross_current(tmp_path):
    """A policy trained with ``course_keeping`` flies its course over ground: in a steady
    0.15 m/s cross-current the loop crabs into the filter's drift estimate (the setpoint's
    heading, logged beside the course) and ends far nearer the straight track than the same
    straight policy steering headings, which the current carries sideways."""
    m = mission(estimator={"fix_std_m": 0.3})
    p = SimParams(start_ned=(1.0, 6.0, 1.0), current_ned_mps=(0.0, 0.15), seed=0)
    east = {}
    for keeping in (False, True):
        path = tmp_path / f"k{keeping}"
        path.mkdir()
        cfg = task.CorridorConfig(course_keeping=keeping)
        pol = NumpyPolicy.load(save_constant_policy(path / "policy.npz", cfg))
        log = path / "m.jsonl"
        _, sim, _ = simulated_run(m, pol, time_scale=SCALE, params=p, log_path=log)
        track = np.array([t[1:3] for t in sim.track])  # the truth, which the loop never sees
        dec = [r for r in read_log(log) if r["kind"] == "decision"]
        assert len(dec) > 5
        ahead = track[track[:, 0] <= 10.0]  # up to 10 m north, before the gate or the fence
        east[keeping] = float(np.max(np.abs(ahead[:, 1] - 6.0)))
        if keeping:
            assert all(r["course_rad"] == pytest.approx(0.0, abs=1e-6) for r in dec)
            assert min(r["target_heading_rad"] for r in dec[3:]) < -0.1  # crabs to port
        else:
            assert all(r["course_rad"] is None for r in dec)
    assert east[False] > 1.5
    assert east[True] < 0.5 * east[False]
