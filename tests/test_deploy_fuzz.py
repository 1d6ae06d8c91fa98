"""The loop under a fuzzed link (CI size: a few seconds). benchmarks/deploy_fuzz.py runs the
same for longer."""

import json

import pytest

from jaxrov.deploy.mission import mission_from_dict
from jaxrov.deploy.safety import ExitCode
from jaxrov.deploy.sim import fuzz_run
from jaxrov.export import NumpyPolicy
from jaxrov.imitation import save_constant_policy

MISSION = {
    "name": "fuzz",
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [{"ned": [7.0, 9.5], "radius_m": 1.0}],
    "depth_m": 1.0,
    "timeouts": {"heartbeat_wait_s": 3, "command_s": 2, "hold_max_s": 10, "max_duration_s": 60},
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}


@pytest.mark.parametrize("seed,spoof", [(0, False), (1, True)])
@pytest.mark.slow
def test_fuzzed_frames_never_crash_never_exceed_the_envelope(tmp_path, seed, spoof):
    policy = NumpyPolicy.load(save_constant_policy(tmp_path / "p.npz"))
    m = mission_from_dict(json.loads(json.dumps(MISSION)), "fuzz.json")
    r = fuzz_run(
        m,
        policy,
        time_scale=10.0,
        interval_s=0.004,
        seed=seed,
        spoof_heartbeats=spoof,
        max_wall_s=4.0,
    )
    assert r["exit_code"] != ExitCode.ERROR, r
    assert r["frames_sent"] > (20 if spoof else 200) and r["frames_rejected"] > 10
    assert r["commands_outside_envelope"] == 0 and r["commands_with_nan"] == 0, r
    assert r["commands_guarded"] == 0
    assert r["decisions_per_trained_period"] <= 1
    if not spoof:  # no forged vehicle heartbeat: the crossing completes despite the fuzz
        assert r["exit_code"] == ExitCode.GATE_REACHED, r
        assert r["decisions"] >= 5
