"""``python -m jaxrov.deploy.run`` with a sonar policy: it needs a Ping360, refuses one that
is not, flies the simulated vehicle on the map the simulated Ping360 builds, and holds (and
says why) when the sonar goes silent mid-mission, under the stale-telemetry rules."""

import json

import numpy as np
import pytest

from jaxrov import presets
from jaxrov.deploy import run
from jaxrov.deploy.safety import ExitCode
from jaxrov.deploy.sim_ping360 import SimPing360
from jaxrov.imitation import save_constant_policy
from jaxrov.task import CorridorConfig

MISSION = {
    "name": "sonar-run-test",
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [],
    "depth_m": 1.0,
    "timeouts": {
        "heartbeat_wait_s": 10,
        "command_s": 5,
        "hold_max_s": 5,
        "max_duration_s": 60,
        "heartbeat_lost_s": 10,
    },
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}
SONAR = CorridorConfig(**presets.preset_env("sonar"))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("sonar-run")
    (d / "mission.json").write_text(json.dumps(MISSION))
    return str(d / "mission.json"), save_constant_policy(d / "policy.npz", SONAR), d


def _args(files, *extra):
    mission, policy, d = files
    return ["--mission", mission, "--policy", policy, "--log", str(d / "m.jsonl"), *extra]


def _records(files, kind):
    with open(files[2] / "m.jsonl") as f:
        return [r for r in map(json.loads, f) if r.get("kind") == kind]


def test_a_sonar_policy_needs_a_sonar_and_a_good_spec(files, capsys):
    assert run.main(_args(files, "--connect", "udpout:127.0.0.1:9")) == ExitCode.BAD_INPUT
    assert "Ping360" in capsys.readouterr().err
    rc = run.main(_args(files, "--sim", "--sonar", "tcp:somewhere"))
    assert rc == ExitCode.BAD_INPUT and "udp:HOST:PORT" in capsys.readouterr().err


def test_a_device_that_is_not_a_ping360_is_refused(files, capsys):
    sim = SimPing360(SONAR.sonar, lambda: (np.zeros(2), 0.0), [], [], fault="imposter").start()
    try:
        host, port = sim.address
        rc = run.main(_args(files, "--sim", "--time-scale", "10", "--sonar", f"udp:{host}:{port}"))
    finally:
        sim.stop()
    assert rc == ExitCode.SETUP_REFUSED
    assert "not a Ping360" in capsys.readouterr().err


def test_the_simulated_vehicle_flies_on_the_simulated_sonar_map(files):
    rc = run.main(_args(files, "--sim", "--time-scale", "10", "--quiet"))
    assert rc == ExitCode.GATE_REACHED
    recs = [r for r in _records(files, "sonar") if "pings" in r]
    assert recs and recs[-1]["pings"] > recs[0]["pings"] > 0
    # the head's pace: about the trained pings a decision (not as fast as UDP answers)
    per = np.diff([r["pings"] for r in recs])
    assert np.median(per) <= 1.5 * SONAR.sonar.pings
    assert max(len(r["occupied"]) for r in recs) > 0  # the quay walls echo


def test_a_sensed_only_mission_maps_the_water_and_logs_what_the_twin_draws(tmp_path):
    """No virtual obstacle: one in the simulated water only (``sim.obstacles``), beside the
    path. The simulated Ping360 finds it, the log's sonar records carry the returns and the
    built map near it, and the twin (a replay feeds the same model) shows them."""
    from jaxrov.deploy.log import read_log
    from jaxrov.deploy.twin.model import TwinModel

    rock = [7.0, 10.0]
    m = {**MISSION, "sim": {**MISSION["sim"], "obstacles": [{"ned": rock, "radius_m": 0.6}]}}
    (tmp_path / "m.json").write_text(json.dumps(m))
    policy = save_constant_policy(tmp_path / "p.npz", SONAR)
    log = tmp_path / "log.jsonl"
    args = ["--mission", str(tmp_path / "m.json"), "--policy", policy, "--log", str(log)]
    assert run.main([*args, "--sim", "--time-scale", "10", "--quiet"]) == ExitCode.GATE_REACHED
    recs = [r for r in read_log(str(log)) if r.get("kind") == "sonar" and "pings" in r]
    assert recs
    near = lambda pts: [p for p in pts if np.hypot(p[0] - rock[0], p[1] - rock[1]) < 1.5]  # noqa: E731
    returns = [p for r in recs for p in r["sonar_returns_ned"]]
    assert near(returns) and all(p[2] == MISSION["depth_m"] for p in returns)
    last = recs[-1]
    assert near(last["map_obstacles_ned"])
    assert len(last["map_obstacle_radii_m"]) == len(last["map_obstacles_ned"])
    model = TwinModel()
    for r in read_log(str(log)):
        model.feed(r)
    shown = model.state()["sonar"]
    assert shown["map_obstacles_ned"] == [list(c) for c in last["map_obstacles_ned"]]
    assert near(shown["map_obstacles_ned"])


def test_a_sonar_that_goes_silent_mid_mission_holds_and_says_why(files, capsys):
    start = (np.array([1.0, 6.0]), 0.0)
    sim = SimPing360(
        SONAR.sonar, lambda: start, [], [], fault="silent", fault_after=120, time_scale=10.0
    ).start()
    try:
        host, port = sim.address
        rc = run.main(_args(files, "--sim", "--time-scale", "10", "--sonar", f"udp:{host}:{port}"))
    finally:
        sim.stop()
    err = capsys.readouterr().err
    assert rc == ExitCode.TELEMETRY_LOST, err
    assert "sonar: the sonar is silent" in err  # why, on stderr
    holds = [r for r in _records(files, "safety") if r["state"] == "hold"]
    assert holds and holds[0]["reason"].startswith("sonar:")  # and in the mission log
    assert any(r.get("pings") for r in _records(files, "sonar"))  # it had flown on the map
