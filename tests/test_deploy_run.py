"""``python -m jaxrov.deploy.run``: inputs refused before the vehicle is contacted, ids,
warnings, and the reason for every non-zero exit on stderr."""

import json
import socket

import numpy as np
import pytest

from jaxrov.deploy import run
from jaxrov.deploy.mission import MissionError, load_mission, mission_from_dict
from jaxrov.deploy.safety import ExitCode
from jaxrov.export import NumpyPolicy, PolicyFileError
from jaxrov.imitation import save_constant_policy

SMALL = {
    "name": "run-test",
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [],
    "depth_m": 1.0,
    "timeouts": {"heartbeat_wait_s": 1, "command_s": 1, "hold_max_s": 5, "max_duration_s": 30},
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}
# For runs against the simulated vehicle at time scale 10: set-up windows of 1 s / 0.5 s of wall
# time. SMALL's 1 s heartbeat wait is 0.1 s of wall time there, one simulated heartbeat period:
# on a loaded machine it races the first heartbeat and ends in exit 4 instead of the exit tested.
SIM_TIMEOUTS = {**SMALL["timeouts"], "heartbeat_wait_s": 10, "command_s": 5}


@pytest.fixture(scope="module")
def good_policy(tmp_path_factory):
    return save_constant_policy(tmp_path_factory.mktemp("p") / "policy.npz")


@pytest.fixture
def silent_vehicle():
    """A UDP socket standing in for the vehicle: nothing may arrive on it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    yield f"udpout:127.0.0.1:{sock.getsockname()[1]}", sock
    sock.close()


def _policy_variant(src, dst, **changes):
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(dst, **arrays)
    return dst


def _bad_missions(tmp_path):
    good = json.dumps(SMALL)
    cases = {
        "non-utf8": b"\xff\xfe{" + good.encode()[1:],
        "400-digit int": good.replace('"gate_width_m": 6.0', '"gate_width_m": ' + "9" * 400),
        "deep nesting": '{"comment": ' + "[" * 200_000 + "]" * 200_000 + "}",
        "top-level list": "[1, 2]",
        "NaN literal": good.replace('"depth_m": 1.0', '"depth_m": NaN'),
        "string number": good.replace('"gate_width_m": 6.0', '"gate_width_m": "6"'),
        "obstacles object": good.replace('"obstacles": []', '"obstacles": {"a": 1}'),
        "huge obstacle": good.replace('"obstacles": []', '"obstacles": [{"ned": [1e999, 1]}]'),
        "int corner": good.replace("[14, 0]]", "[" + "9" * 400 + ", 0]]"),
        "only workspace": json.dumps({"workspace_ned": SMALL["workspace_ned"]}),
        "setpoint flood": good[:-1] + ', "setpoint_rate_hz": 1e6}',
        "empty": "",
    }
    out = []
    for name, text in cases.items():
        p = tmp_path / f"{name.replace(' ', '_')}.json"
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        out.append((name, p))
    return out


def _bad_policies(tmp_path, good):
    s = np.array
    cases = {
        "meta not JSON": {"meta_json": s("{not json")},
        "meta a list": {"meta_json": s("[1, 2]")},
        "meta without config": {"meta_json": s(json.dumps({"spec": {"observation_size": 84}}))},
        "meta deep": {"meta_json": s("[" * 100_000 + "]" * 100_000)},
        "text format_version": {"format_version": s("1")},
        "float format_version": {"format_version": np.float64(1.0)},
        "no obs_mean": {"obs_mean": None},
        "1-d kernel": {"actor_w0": np.zeros(84, np.float32)},
        "text weights": {"actor_b0": s(["a"] * 7)},
        "negative clip": {"obs_clip": np.float32(-1)},
    }
    out = [
        (n, _policy_variant(good, tmp_path / f"{i}.npz", **c))
        for i, (n, c) in enumerate(cases.items())
    ]
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "truncated.npz").write_bytes(open(good, "rb").read()[:300])
    out += [("empty file", tmp_path / "empty.npz"), ("truncated zip", tmp_path / "truncated.npz")]
    return out


def _one_clear_line(err: str) -> bool:
    lines = [x for x in err.splitlines() if x.strip()]
    return len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err


def test_every_malformed_file_is_one_line_and_exit_3_with_nothing_sent(
    tmp_path, good_policy, silent_vehicle, capsys
):
    url, sock = silent_vehicle
    mission = tmp_path / "good.json"
    mission.write_text(json.dumps(SMALL))
    cases = [
        (n, ["--mission", str(p), "--policy", good_policy]) for n, p in _bad_missions(tmp_path)
    ]
    cases += [
        (n, ["--mission", str(mission), "--policy", str(p)])
        for n, p in _bad_policies(tmp_path, good_policy)
    ]
    for name, args in cases:
        rc = run.main(["--connect", url, *args])
        err = capsys.readouterr().err
        assert rc == ExitCode.BAD_INPUT, (name, err)
        assert _one_clear_line(err), (name, err)
    with pytest.raises(TimeoutError):
        sock.recv(4096)


def test_the_loaders_raise_their_own_errors(tmp_path, good_policy):
    for _name, p in _bad_missions(tmp_path):
        with pytest.raises(MissionError):
            load_mission(p)
    for _name, p in _bad_policies(tmp_path, good_policy):
        with pytest.raises(PolicyFileError):
            NumpyPolicy.load(p)


@pytest.mark.parametrize(
    "patch,match",
    [
        ({"setpoint_rate_hz": 1e6}, "setpoint_rate_hz must be <= 50"),
        ({"timeouts": {"heartbeat_lost_s": 3600}}, "heartbeat_lost_s must be <= 10"),
        ({"timeouts": {"telemetry_stale_s": 100}}, "telemetry_stale_s must be <= 2"),
        ({"timeouts": {"hold_max_s": 1e9}}, "hold_max_s must be <= 120"),
        ({"max_depth_rate_mps": 5}, "max_depth_rate_mps must be <= 1"),
    ],
)
def test_a_mission_cannot_loosen_the_failsafes(patch, match):
    d = {**SMALL, **patch}
    with pytest.raises(MissionError, match=match):
        mission_from_dict(d, "m.json")


@pytest.mark.parametrize("field", ["gate_width_m", "obstacles", "depth_m"])
def test_required_fields_are_required(field):
    d = {k: v for k, v in SMALL.items() if k != field}
    with pytest.raises(MissionError, match="required"):
        mission_from_dict(d, "m.json")
    # null depth is an explicit "keep the current depth"
    assert mission_from_dict({**SMALL, "depth_m": None}).depth_m is None


@pytest.mark.parametrize("flag", ["--source-system", "--vehicle-sysid"])
@pytest.mark.parametrize("value", ["300", "0", "-1", "x"])
def test_invalid_mavlink_ids_are_refused(flag, value, capsys):
    with pytest.raises(SystemExit) as e:
        run.main([flag, value])
    assert e.value.code == ExitCode.USAGE and "1..255" in capsys.readouterr().err


def test_quiet_still_says_why_on_stderr(tmp_path, good_policy, capsys):
    """Issue 11.8: exit 7 (start outside the workspace) with --quiet: nothing on stdout, the
    reason on stderr."""
    m = tmp_path / "m.json"
    outside = {"start_ned": [-5, 6], "start_heading_deg": 0}
    m.write_text(json.dumps({**SMALL, "timeouts": SIM_TIMEOUTS, "sim": outside}))
    log = tmp_path / "l.jsonl"
    rc = run.main(
        ["--sim", "--quiet", "--time-scale", "10", "--policy", good_policy, "--mission", str(m)]
        + ["--log", str(log)]
    )
    out, err = capsys.readouterr()
    assert rc == ExitCode.GEOFENCE
    assert out == "" and "outside the workspace" in err and "exit 7" in err


def test_signing_off_on_a_non_loopback_link_warns_loudly(tmp_path, good_policy, capsys):
    m = tmp_path / "m.json"
    m.write_text(json.dumps(SMALL))
    rc = run.main(
        ["--connect", "udpin:0.0.0.0:0", "--quiet", "--policy", good_policy]
        + ["--mission", str(m), "--log", str(tmp_path / "l.jsonl")]
    )
    err = capsys.readouterr().err
    assert rc == ExitCode.NO_VEHICLE and "no ArduSub vehicle HEARTBEAT" in err
    assert "WARNING: MAVLink signing is OFF" in err


def test_a_vehicle_that_requires_signing_is_named_as_such(tmp_path, good_policy, capsys):
    """Issue 11.7: the vehicle signs and rejects our unsigned commands."""
    from jaxrov.deploy.sim import simulated_run

    mission = mission_from_dict({**SMALL, "timeouts": SIM_TIMEOUTS}, "m.json")
    policy = NumpyPolicy.load(good_policy)
    result, sim, _ = simulated_run(mission, policy, time_scale=10.0, vehicle_signing_key=bytes(32))
    assert result.exit_code == ExitCode.SETUP_REFUSED
    assert "signing mismatch" in result.reason and "position source" not in result.reason
