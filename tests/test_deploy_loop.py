"""The deployment loop end to end over UDP loopback against the simulated ArduSub vehicle."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from jaxrov.deploy import link as deploy_link
from jaxrov.deploy.loop import LoopOptions, read_log
from jaxrov.deploy.mission import mission_from_dict
from jaxrov.deploy.report import main as report_main
from jaxrov.deploy.report import summarise
from jaxrov.deploy.safety import ExitCode
from jaxrov.deploy.sim import simulated_run
from jaxrov.export import NumpyPolicy
from jaxrov.imitation import save_constant_policy
from jaxrov.task import CorridorConfig

SCALE = 10.0  # every timer 10x faster than real time (mission time = 10 x wall time)
MISSION = {
    "name": "test-small",
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [{"ned": [6.0, 6.5], "radius_m": 1.2}],
    "depth_m": 1.0,
    # heartbeat_lost_s at its bound (10 mission s, 1 s of wall time at 10x): these missions
    # are not about the heartbeat, and 3 s (0.3 s of wall time) failed on a loaded host
    "timeouts": {
        "heartbeat_wait_s": 5,
        "command_s": 3,
        "hold_max_s": 10,
        "max_duration_s": 80,
        "heartbeat_lost_s": 10,
    },
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def mission(**kw):
    d = json.loads(json.dumps(MISSION))
    d.update(kw)
    return mission_from_dict(d, "test-mission")


@pytest.fixture(scope="module")
def straight_policy(tmp_path_factory):
    return NumpyPolicy.load(save_constant_policy(tmp_path_factory.mktemp("c") / "policy.npz"))


def min_obstacle_gap(sim, m):
    """Smallest distance (m) from the vehicle's true track to an obstacle's edge."""
    track = np.array([row[1:3] for row in sim.track])
    gaps = np.linalg.norm(track[:, None] - m.obstacles[None], axis=-1) - m.radii
    return float(gaps.min())


@pytest.mark.slow
def test_gate_reached_with_no_collision_and_a_complete_log(demo_policy, tmp_path):
    m = mission()
    log = tmp_path / "mission.jsonl"
    result, sim, _ = simulated_run(m, demo_policy, time_scale=SCALE, log_path=log)
    assert result.exit_code == ExitCode.GATE_REACHED and result.gate_reached
    # the true track never touched an obstacle inflated by the safety radius
    assert min_obstacle_gap(sim, m) > m.safety_radius_m
    final = np.array(sim.track[-1][1:3])
    assert final[0] > 13.5 and abs(final[1] - 6.0) < 3.0  # at the gate (north side, centre 6 m)
    assert abs(sim.track[-1][3] - 1.0) < 0.3  # depth held near 1 m
    # protocol: streams requested, GUIDED via the command, armed, our heartbeat typed correctly
    assert sim.stats["interval_requests"] >= 2 and sim.stats["arm_requests"] >= 1
    assert sim.custom_mode == deploy_link.GUIDED and sim.armed
    assert sim.peer_heartbeat_types == {deploy_link.mavlink.MAV_TYPE_ONBOARD_CONTROLLER}
    assert sim.stats["setpoints_ignored_mask"] == 0 and sim.stats["setpoints_accepted"] > 50
    # re-sent at 10 Hz (>= 5 Hz) between decisions, never near ArduSub's 3 s timeout. Loose
    # bounds on purpose: mission time runs 10x wall time, so a 20 ms scheduler stall on a
    # loaded machine is a 0.2 s gap here (benchmarks/deploy_latency.py times it for real)
    gaps = np.diff([s[0] for s in sim.setpoint_log])
    assert np.median(gaps) < 0.2 and gaps.max() < 3.0
    # the last setpoints are a stop: zero velocity
    assert np.allclose(sim.setpoint_log[-1][1:3], 0.0)
    recs = read_log(log)
    kinds = {r["kind"] for r in recs}
    assert {"start", "telemetry", "decision", "command", "safety", "shadow", "end"} <= kinds
    dec = [r for r in recs if r["kind"] == "decision"]
    assert len(dec) == result.decisions > 5
    assert len(dec[0]["obs"]) == 84 and 0 <= dec[0]["action"] < 7
    stats = summarise(recs)
    assert stats["shadow_outcome"] == "success" and stats["vehicle_outcome"] == "GATE_REACHED"
    assert stats["path_deviation_m"]["max"] < 2.0
    png = tmp_path / "twin.png"
    assert report_main([str(log), "--out", str(png)]) == 0 and png.stat().st_size > 10_000


def test_dry_run_sends_no_motion_mode_or_arming_command(straight_policy, tmp_path):
    m = mission(timeouts={"heartbeat_wait_s": 5, "command_s": 3, "max_duration_s": 8})
    result, sim, _ = simulated_run(
        m,
        straight_policy,
        time_scale=SCALE,
        log_path=tmp_path / "l.jsonl",
        options=LoopOptions(arm=True, dry_run=True, verbose=False),
    )
    assert result.exit_code == ExitCode.MISSION_TIMEOUT
    assert result.decisions >= 3  # it decided and logged
    received = (
        sim.stats["setpoints_accepted"]
        + sim.stats["setpoints_ignored_mode"]
        + sim.stats["setpoints_ignored_mask"]
        + sim.stats["setpoints_ignored_frame"]
    )
    assert received == 0
    assert sim.stats["mode_requests"] == 0 and sim.stats["arm_requests"] == 0
    assert sim.custom_mode == deploy_link.ARDUSUB_MODES["MANUAL"] and not sim.armed


def _garbage_sender(rng, period_s):
    hb = deploy_link.mavlink.MAVLink_heartbeat_message(12, 3, 0, 0, 0, 3)

    def garbage(sim, runner):
        frame = bytes(hb.pack(sim.conn.mav))
        t_end = time.monotonic() + 30
        while not runner.finished and time.monotonic() < t_end:
            sim.send_raw(
                rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
            )
            sim.send_raw(frame[: int(rng.integers(1, len(frame)))])  # truncated frame
            bad = bytearray(frame)
            bad[-1] ^= 0xFF  # bad CRC
            sim.send_raw(bytes(bad))
            sim.send_raw(b"\xfd" + rng.integers(0, 256, size=40, dtype=np.uint8).tobytes())
            time.sleep(period_s)

    return garbage


@pytest.mark.slow
def test_random_and_truncated_bytes_never_crash_the_loop(demo_policy):
    """Garbage every ~30 ms (wall) between the vehicle's frames: the crossing completes."""
    result, sim, runner = simulated_run(
        mission(),
        demo_policy,
        time_scale=SCALE,
        during=_garbage_sender(np.random.default_rng(1), 0.03),
    )
    assert result.exit_code == ExitCode.GATE_REACHED
    assert runner.link.bad_messages > 20 and runner.link.errors == 0


def test_a_garbage_flood_ends_in_a_documented_failsafe_not_a_crash(straight_policy):
    """A flood that destroys most frames: the loop may fail safe, but never raises."""
    m = mission(
        timeouts={"heartbeat_wait_s": 3, "command_s": 2, "hold_max_s": 3, "max_duration_s": 10}
    )
    result, sim, runner = simulated_run(
        m,
        straight_policy,
        time_scale=SCALE,
        during=_garbage_sender(np.random.default_rng(2), 0.001),
    )
    assert result.exit_code in set(ExitCode) - {ExitCode.ERROR}
    assert runner.link.bad_messages > 100


@pytest.fixture(scope="module")
def keys():
    return os.urandom(32), os.urandom(32)


def stop_after(n):
    def during(sim, runner):
        t_end = time.monotonic() + 20
        while runner.decisions < n and time.monotonic() < t_end:
            time.sleep(0.01)
        runner.request_stop(signal.SIGINT)

    return during


def test_signing_with_the_right_key_is_accepted(straight_policy, keys):
    result, sim, _ = simulated_run(
        mission(),
        straight_policy,
        time_scale=SCALE,
        vehicle_signing_key=keys[0],
        signing_key=keys[0],
        during=stop_after(3),
    )
    assert result.exit_code == ExitCode.SIGINT and result.decisions >= 3
    assert sim.custom_mode == deploy_link.GUIDED and sim.stats["setpoints_accepted"] > 10
    assert sim.stats["rejected_signature"] == 0


def test_unsigned_commands_are_rejected_by_a_vehicle_that_requires_signing(straight_policy, keys):
    m = mission(timeouts={"heartbeat_wait_s": 3, "command_s": 2})
    result, sim, _ = simulated_run(
        m, straight_policy, time_scale=SCALE, vehicle_signing_key=keys[0]
    )
    assert result.exit_code == ExitCode.SETUP_REFUSED  # its stream requests were rejected
    assert sim.stats["rejected_signature"] > 0 and sim.stats["interval_requests"] == 0
    assert sim.stats["setpoints_accepted"] == 0 and sim.custom_mode != deploy_link.GUIDED


def test_wrongly_signed_commands_are_rejected(straight_policy, keys):
    m = mission(timeouts={"heartbeat_wait_s": 3, "command_s": 2})
    result, sim, runner = simulated_run(
        m, straight_policy, time_scale=SCALE, vehicle_signing_key=keys[0], signing_key=keys[1]
    )
    assert result.exit_code == ExitCode.NO_VEHICLE  # and we reject the vehicle's signatures
    assert "signature" in result.reason
    assert sim.stats["rejected_signature"] > 0 and sim.stats["mode_requests"] == 0
    assert sim.stats["setpoints_accepted"] == 0


def test_signing_key_file_formats(tmp_path):
    key = os.urandom(32)
    (tmp_path / "raw").write_bytes(key)
    (tmp_path / "hex").write_text(key.hex() + "\n")
    (tmp_path / "short").write_bytes(key[:16])
    assert (
        deploy_link.read_signing_key(tmp_path / "raw")
        == key
        == deploy_link.read_signing_key(tmp_path / "hex")
    )
    with pytest.raises(ValueError, match="32 raw bytes"):
        deploy_link.read_signing_key(tmp_path / "short")
    import hashlib

    assert (
        deploy_link.key_from_passphrase("harbour") == hashlib.sha256(b"harbour").digest()
    )  # MAVProxy


def run_cli(*args, timeout=60, **kw):
    return subprocess.run(
        [sys.executable, "-m", "jaxrov.deploy.run", *args],
        cwd=kw.pop("cwd", ROOT),
        capture_output=True,
        text=True,
        timeout=timeout,
        **kw,
    )


def test_cli_refuses_bad_inputs_before_contacting_the_vehicle(tmp_path, straight_policy):
    # a UDP socket standing in for the vehicle: nothing may arrive on it
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.3)
    url = f"udpout:127.0.0.1:{sock.getsockname()[1]}"
    bad_mission = tmp_path / "m.json"
    bad_mission.write_text(json.dumps({"workspace_ned": [[0, 0], [0, 1]]}))
    pol = tmp_path / "p.npz"
    save_constant_policy(pol)
    cases = [
        (["--mission", str(bad_mission), "--policy", str(pol)], "workspace_ned"),
        (["--policy", str(tmp_path / "missing.npz")], "not found"),
        (["--policy", str(bad_mission)], "not a readable policy"),
        (["--policy", str(pol), "--signing-key", str(bad_mission)], "signing key"),
        (["--policy", str(pol), "--time-scale", "5"], "loopback"),
    ]
    for extra, msg in cases:
        connect = (
            ["--connect", url]
            if "--time-scale" not in extra
            else ["--connect", "udpout:10.0.0.1:14550"]
        )
        r = run_cli(*connect, *extra)
        assert r.returncode == ExitCode.BAD_INPUT, r.stderr
        assert msg in r.stderr
    with pytest.raises(TimeoutError):
        sock.recv(4096)
    # no policy and no runs/: a clear message
    r = run_cli("--connect", url, cwd=tmp_path, env={**os.environ, "PYTHONPATH": ROOT})
    assert r.returncode == ExitCode.BAD_INPUT and "runs/*/policy.npz" in r.stderr


def test_cli_sim_runs_without_jax_and_sigterm_stops_it(tmp_path):
    """``run --sim`` in a fresh interpreter: it flies (through the viability filter and the
    shield), never imports JAX, and SIGTERM sends a stop before exiting 143."""
    pol = tmp_path / "p.npz"
    save_constant_policy(pol)
    log = tmp_path / "m.jsonl"
    code = (
        "import sys, threading, os, signal, time\n"
        "from jaxrov.deploy import run\n"
        "def kill():\n"
        "    t = time.monotonic()\n"
        f"    while time.monotonic() - t < 30:\n"
        f"        if os.path.exists({str(log)!r}) and \\\n"
        f"                open({str(log)!r}).read().count('\"decision\"') >= 3:\n"
        "            os.kill(os.getpid(), signal.SIGTERM); return\n"
        "        time.sleep(0.02)\n"
        "threading.Thread(target=kill, daemon=True).start()\n"
        f"rc = run.main(['--sim', '--plan', '--policy', {str(pol)!r}, '--time-scale', '10',\n"
        "               '--quiet',\n"
        f"               '--log', {str(log)!r}])\n"
        "import jaxrov.deploy.report, jaxrov.imitation\n"
        "print('RC', rc, 'JAX', any(m == 'jax' or m.startswith('jax.') for m in sys.modules))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert "RC 143 JAX False" in r.stdout, r.stdout + r.stderr
    recs = read_log(log)
    end = recs[-1]
    assert end["kind"] == "end" and end["exit_code"] == 143 and "SIGTERM" in end["reason"]
    stop = [x for x in recs if x["kind"] == "command" and x["mode"] == "stop"]
    assert stop and stop[-1]["vn"] == 0.0 and stop[-1]["t"] <= end["t"]


def test_waiting_for_the_pilot_to_arm_without_arm_flag(straight_policy):
    m = mission(timeouts={"heartbeat_wait_s": 3, "command_s": 2, "arm_wait_s": 30})

    def pilot_arms(sim, runner):
        time.sleep(0.3)
        assert not sim.armed  # the loop did not arm it
        with sim.lock:
            sim.armed = True
        stop_after(2)(sim, runner)

    result, sim, _ = simulated_run(
        m,
        straight_policy,
        time_scale=SCALE,
        during=pilot_arms,
        options=LoopOptions(arm=False, verbose=False),
    )
    assert sim.stats["arm_requests"] == 0
    assert result.exit_code == ExitCode.SIGINT and result.decisions >= 2


def test_guided_refused_without_a_position_estimate(straight_policy):
    from jaxrov.deploy.sim import SimParams

    m = mission(timeouts={"heartbeat_wait_s": 3, "command_s": 2})
    result, sim, _ = simulated_run(
        m,
        straight_policy,
        time_scale=SCALE,
        params=SimParams(start_ned=(1.0, 6.0, 1.0), has_position=False),
    )
    assert result.exit_code == ExitCode.SETUP_REFUSED and "refused GUIDED" in result.reason
    assert (
        sim.custom_mode == deploy_link.ARDUSUB_MODES["MANUAL"]
        and sim.stats["setpoints_accepted"] == 0
    )


def test_threads_do_not_leak():
    assert not [t for t in threading.enumerate() if t.name == "SimulatedSub" and t.is_alive()]


def test_shadow_run_is_the_numpy_env_rollout(demo_policy):
    """The shadow simulation is the greedy policy stepped in jaxrov.numpy_env from the
    mission's start, over the mission's obstacles."""
    from jaxrov import task
    from jaxrov.deploy.loop import shadow_run
    from jaxrov.deploy.mission import check_policy_compatible, load_mission, sim_start

    m = load_mission()
    config = check_policy_compatible(m, demo_policy)
    start, heading = sim_start(m)
    a = shadow_run(demo_policy, config, m.obstacles, m.radii, start, heading)
    assert a["engine"] == "jaxrov.numpy_env"
    # Replay the recorded actions with the task rules directly: same path, same outcome.
    pos, head = np.asarray(start, np.float32)[:2], np.float32(heading)
    obst, radii = np.asarray(m.obstacles, np.float32), np.asarray(m.radii, np.float32)
    code = task.RUNNING
    for k, act in enumerate(a["actions"]):
        obs = task.observe(config, pos, head, obst, radii)
        assert int(np.argmax(demo_policy.probs(obs))) == act
        new_pos, head = task.move(config, pos, head, np.float32(config.action_angles_rad[act]))
        code = int(task.classify(config, pos, new_pos, obst, radii))
        pos = np.asarray(new_pos, np.float32)
        np.testing.assert_allclose(pos, a["trajectory_ned"][k + 1], atol=1e-5)
    assert task.OUTCOME_NAMES[code if code != task.RUNNING else task.TIMEOUT] == a["outcome"]


@pytest.mark.slow
def test_the_action_filter_sits_between_the_policy_and_the_command(straight_policy, tmp_path):
    """The place for a safety shield: ``action_filter(decision)`` returns the action to fly,
    or None for "no safe action" (that step is a zero-velocity hold)."""
    m = mission(timeouts={"heartbeat_wait_s": 3, "command_s": 2, "max_duration_s": 7})
    seen = []

    def no_safe_action(d):
        seen.append(d.action)
        return None

    log = tmp_path / "l.jsonl"
    result, sim, _ = simulated_run(
        m, straight_policy, time_scale=SCALE, action_filter=no_safe_action, log_path=log
    )
    assert result.exit_code == ExitCode.MISSION_TIMEOUT and len(seen) == result.decisions >= 3
    assert sim.setpoint_log and np.allclose([s[1:3] for s in sim.setpoint_log], 0.0)
    dec = [r for r in read_log(log) if r["kind"] == "decision"]
    assert all(r["filtered"] == "no safe action" and r["action"] is None for r in dec)

    # a filter that turns: the command follows the filter, not the policy
    right = int(np.argmax(np.asarray(CorridorConfig().action_angles_rad)))
    result, sim, _ = simulated_run(
        m, straight_policy, time_scale=SCALE, action_filter=lambda d: right, log_path=log
    )
    dec = [r for r in read_log(log) if r["kind"] == "decision"]
    assert dec and all(r["action"] == right and r["filtered"] == "changed" for r in dec)
    assert dec[0]["delta_theta_rad"] == pytest.approx(max(CorridorConfig().action_angles_rad))
