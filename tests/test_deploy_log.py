"""The mission log: records as written, live subscribers, and a subscriber that fails."""

import json

import pytest

from jaxrov.deploy.log import MissionLog, read_log
from jaxrov.deploy.mission import mission_from_dict
from jaxrov.deploy.safety import ExitCode
from jaxrov.deploy.sim import simulated_run
from jaxrov.export import NumpyPolicy
from jaxrov.imitation import save_constant_policy

MISSION = {
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [],
    "depth_m": 1.0,
    "timeouts": {"heartbeat_wait_s": 3, "command_s": 2, "max_duration_s": 60},
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}


def test_subscribers_get_every_record_exactly_as_written(tmp_path, capsys):
    seen, calls = [], []

    def bad(rec):
        calls.append(rec["kind"])
        raise RuntimeError("boom")

    log = MissionLog(tmp_path / "l.jsonl", subscribers=[seen.append, bad])
    log.write("start", 0.0, x=float("nan"), arr=[1, 2])
    log.write("end", 1.23456, y=1)
    log.close()
    assert seen == read_log(tmp_path / "l.jsonl")
    assert seen[0] == {"kind": "start", "t": 0.0, "x": None, "arr": [1, 2]}
    assert calls == ["start"]  # dropped after it raised, reported once
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "RuntimeError: boom" in err
    # no file: subscribers still called
    mem = []
    MissionLog(None, subscribers=[mem.append]).write("status", 2.0)
    assert mem == [{"kind": "status", "t": 2.0}]


@pytest.mark.slow
def test_a_live_subscriber_sees_what_a_supervisor_needs(tmp_path):
    policy = NumpyPolicy.load(save_constant_policy(tmp_path / "p.npz"))
    m = mission_from_dict(json.loads(json.dumps(MISSION)), "m.json")
    live = []

    def failing(rec):
        if rec["kind"] == "decision":
            raise ValueError("a broken twin")

    result, _, _ = simulated_run(
        m,
        policy,
        time_scale=10.0,
        log_path=tmp_path / "l.jsonl",
        subscribers=[live.append, failing],
    )
    assert result.exit_code == ExitCode.GATE_REACHED  # the failing subscriber changed nothing
    assert live == read_log(tmp_path / "l.jsonl")
    dec = next(r for r in live if r["kind"] == "decision")
    for key in ("pos_ned", "pose", "obs", "action", "command", "safety", "link"):
        assert key in dec
    assert set(dec["link"]) == {
        "telemetry_age_s",
        "heartbeat_age_s",
        "bad_frames",
        "foreign_frames",
        "rejected_fixes",
        "signature_rejects",
    }
    status = [r for r in live if r["kind"] == "status"]
    assert len(status) >= 5
    for key in ("pose", "raw_fix", "command", "safety", "last_exit_reason", "link"):
        assert key in status[-1]
    assert live[-1]["kind"] == "end" and live[-1]["exit_code"] == 0


@pytest.mark.parametrize("line", ['{"kind": "start", "t": 0}\n{"kind": "en'])
def test_read_log_skips_a_truncated_last_line(tmp_path, line):
    (tmp_path / "l.jsonl").write_text(line)
    assert read_log(tmp_path / "l.jsonl") == [{"kind": "start", "t": 0}]
