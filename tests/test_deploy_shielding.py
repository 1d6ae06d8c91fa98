"""The shield on the vehicle (issue 13): the NumPy action filter, its log records, the
report, and ``deploy.run`` flying a straight-ahead policy past an obstacle with it on."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from jaxrov import shield
from jaxrov.deploy import report, run
from jaxrov.deploy.log import MissionLog, read_log
from jaxrov.deploy.loop import Decision
from jaxrov.deploy.safety import ExitCode
from jaxrov.deploy.shielding import ShieldFilter
from jaxrov.imitation import save_constant_policy
from jaxrov.task import CorridorConfig

C = CorridorConfig()
STRAIGHT = int(np.argmin(np.abs(np.asarray(C.action_angles_rad))))
MISSION = {
    "name": "shield-test",
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [{"ned": [6.0, 6.0], "radius_m": 1.0}],
    "depth_m": 1.0,
    # heartbeat_lost_s at its bound (10 mission s, 1 s of wall time at 10x): these missions
    # are not about the heartbeat, and 3 s (0.3 s of wall time) failed on a loaded host
    "timeouts": {
        "heartbeat_wait_s": 5,
        "command_s": 5,
        "hold_max_s": 5,
        "max_duration_s": 30,
        "heartbeat_lost_s": 10,
    },
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}


def _decision(pos, heading, action):
    return Decision(np.zeros(3, np.float32), action, np.ones(7) / 7, 0.0, 0.0, 0.0,
                    np.asarray(pos, np.float64), float(heading))  # fmt: skip


def _filter(obstacles, radii, **kw):
    records = []
    log = MissionLog(None, subscribers=[records.append])
    f = ShieldFilter(C, shield.ShieldConfig(), obstacles, radii, log=log, **kw)
    return f, records


def test_filter_keeps_safe_changes_unsafe_and_holds_without_a_safe_action(capsys):
    # Open water in the middle of the default workspace: straight on is safe.
    mid = np.asarray(C.workspace, np.float64).mean(axis=0)
    far = np.array([[100.0, 100.0]], np.float32)
    f, recs = _filter(far, np.array([0.5], np.float32))
    assert f(_decision(mid, 0.0, STRAIGHT)) == STRAIGHT
    assert recs[-1]["intervened"] is False and recs[-1]["shield_mask"] is None
    # An obstacle dead ahead: the proposal is replaced by a safe one, as filter_action says.
    obs = (mid + np.array([2.5, 0.0])).astype(np.float32)[None]
    f, recs = _filter(obs, np.array([0.6], np.float32))
    got = f(_decision(mid, 0.0, STRAIGHT))
    want, intervened, any_safe = shield.filter_action(
        C, shield.ShieldConfig(), np.int64(STRAIGHT), mid.astype(np.float32), np.float32(0.0),
        obs, np.array([0.6], np.float32),
    )  # fmt: skip
    assert intervened and any_safe and got == int(want) != STRAIGHT
    r = recs[-1]
    assert r["kind"] == "shield" and r["policy_action"] == STRAIGHT and r["action"] == got
    assert (
        r["intervened"]
        and r["any_safe"]
        and r["shield_mask"][got]
        and not r["shield_mask"][STRAIGHT]
    )
    # Boxed in: a ring of obstacles around the vehicle, no action safe -> None (hold).
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = (mid + 1.2 * np.stack([np.cos(ang), np.sin(ang)], -1)).astype(np.float32)
    f, recs = _filter(ring, np.full(12, 0.3, np.float32))
    assert f(_decision(mid, 0.0, STRAIGHT)) is None
    assert recs[-1]["any_safe"] is False and recs[-1]["action"] is None
    assert "no safe action" in capsys.readouterr().err and f.no_safe == 1
    with pytest.raises(ValueError, match="margin"):
        ShieldFilter(C, shield.ShieldConfig(), ring, np.full(12, 0.3), margin_m=-1.0)


def test_filter_plans_on_the_obstacles_the_decision_knows_a_sonars_map():
    """A sonar decision carries what is known then (the mission's virtual obstacles and the
    built map's cells): the shield plans on those, not only on the mission's list."""
    import dataclasses

    mid = np.asarray(C.workspace, np.float64).mean(axis=0)
    far = np.array([[100.0, 100.0]], np.float32)
    f, _ = _filter(far, np.array([0.5], np.float32))  # the mission: nothing near
    seen = (mid + np.array([2.5, 0.0])).astype(np.float32)[None]  # the map: a rock ahead
    d = dataclasses.replace(
        _decision(mid, 0.0, STRAIGHT), known_obstacles=(seen, np.array([0.6], np.float32))
    )
    assert f(d) not in (None, STRAIGHT)
    assert f(_decision(mid, 0.0, STRAIGHT)) == STRAIGHT  # without the map: straight on


@pytest.mark.slow
def test_run_flies_a_straight_policy_around_an_obstacle_with_the_shield(tmp_path, capsys):
    """Without the shield, straight ahead ends at the obstacle's hard stop (exit 8); with
    it (the default) the vehicle is steered round (or stopped and held) and the mission
    ends without a geofence stop, every intervention in the log and the report. (A
    constant policy need not find the gate: the mission times out.) Time scale 3: at 10x
    on a loaded machine a 50 ms shield decision is half a second of mission time late,
    and the vehicle was seen to reach the hard stop.)"""
    pol = save_constant_policy(tmp_path / "straight.npz", action=STRAIGHT)
    m = tmp_path / "m.json"
    m.write_text(json.dumps(MISSION))
    common = ["--sim", "--quiet", "--policy", pol, "--mission", str(m)]
    rc_off = run.main(
        common + ["--time-scale", "10", "--log", str(tmp_path / "off.jsonl"), "--no-shield"]
    )
    assert rc_off == ExitCode.OBSTACLE
    assert "shield is OFF" in capsys.readouterr().err
    log = tmp_path / "on.jsonl"
    rc = run.main(common + ["--time-scale", "3", "--log", str(log)])
    assert rc in (ExitCode.GATE_REACHED, ExitCode.MISSION_TIMEOUT), capsys.readouterr().err
    recs = read_log(log)
    sh = [r for r in recs if r["kind"] == "shield"]
    dec = [r for r in recs if r["kind"] == "decision"]
    assert len(sh) == len(dec) and any(r["intervened"] for r in sh)
    assert all(d["action"] == s["action"] for d, s in zip(dec, sh, strict=True))
    stats = report.summarise(recs)
    assert stats["shield"]["interventions"] == sum(r["intervened"] for r in sh) > 0
    assert stats["shield"]["no_safe_action"] == sum(not r["any_safe"] for r in sh)
    assert report.main([str(log), "--out", str(tmp_path / "on.png")]) == 0
    assert (tmp_path / "on.png").stat().st_size > 0


@pytest.mark.slow
def test_margin_grows_with_the_estimate_sigma_and_its_age():
    """One rule (shield.margin_for): base + kappa * sigma + speed * latency, where latency is
    the estimate's age plus the decision's compute time; a proposal safe from an exact
    estimate is overridden once the estimate is uncertain (or old) enough."""
    import dataclasses

    sh = shield.ShieldConfig()
    obs, rad = np.array([[6.0, 6.0]], np.float32), np.array([1.0], np.float32)
    # a start whose straight step is safe, but by less than 0.4 m
    g = np.stack(np.meshgrid(np.arange(1.0, 5.0, 0.05), np.arange(3.0, 9.0, 0.05)), -1)
    pos = g.reshape(-1, 2).astype(np.float32)
    v = shield.clearance(C, sh, pos, np.zeros(len(pos), np.float32), obs[None], rad[None])
    ok = (v[:, STRAIGHT] > sh.margin_m + 0.05) & (v[:, STRAIGHT] < sh.margin_m + 0.4)
    assert ok.any()
    x, y = (float(c) for c in pos[np.argmax(ok)])
    f, records = _filter(obs, rad, speed_mps=0.5)
    exact = _decision([x, y], 0.0, STRAIGHT)
    assert f(exact) == STRAIGHT and not records[-1]["intervened"]
    assert records[-1]["margin_m"] == pytest.approx(sh.margin_m, abs=1e-3)  # compute time only
    for d in (
        dataclasses.replace(exact, pos_std_m=0.3),  # kappa * sigma = 0.45 m
        dataclasses.replace(exact, estimate_age_s=1.0),  # 0.5 m/s for 1 s
    ):
        got = f(d)
        rec = records[-1]
        assert got != STRAIGHT and (rec["intervened"] or not rec["any_safe"])
        want = sh.margin_m + sh.uncertainty_gain * d.pos_std_m + 0.5 * rec["latency_s"]
        assert rec["margin_m"] == pytest.approx(want, rel=1e-5)
        assert rec["latency_s"] >= d.estimate_age_s and rec["pos_std_m"] == d.pos_std_m
    bad = dataclasses.replace(exact, pos_std_m=float("nan"))
    assert f(bad) is None  # not a number: stop and hold
    with pytest.raises(ValueError, match="speed_mps"):
        ShieldFilter(C, sh, obs, rad, speed_mps=-1.0)


def test_filter_plans_with_the_estimates_drift_and_holds_on_a_bad_one(capsys):
    import dataclasses

    mid = np.asarray(C.workspace, np.float64).mean(axis=0)
    obs = (mid + np.array([2.0, 1.0])).astype(np.float32)[None]
    radii = np.array([0.6], np.float32)
    geo = (mid.astype(np.float32), np.float32(0.0), obs, radii)
    # A current setting the vehicle onto the obstacle: the calm-water answer and the
    # drifting one differ, and the filter flies the drifting one.
    drift, std = np.array([0.0, 0.3]), 0.05  # planned as 0.3 - 2 sigma = 0.2 m/s east
    planned = shield.drift_for(drift.astype(np.float32), np.float32(std))
    np.testing.assert_allclose(planned, [0.0, 0.2], atol=1e-6)
    calm = shield.safe_mask(C, shield.ShieldConfig(), *geo)
    drifting = shield.safe_mask(C, shield.ShieldConfig(), *geo, None, planned)
    assert not np.array_equal(calm, drifting)
    f, recs = _filter(obs, radii)
    for a in range(C.num_actions):
        d = dataclasses.replace(_decision(mid, 0.0, a), drift_ned_mps=drift, drift_std_mps=std)
        want, _, any_safe = shield.filter_action(
            C, shield.ShieldConfig(), np.int64(a), *geo, None, planned
        )
        assert f(d) == (int(want) if any_safe else None)
        assert recs[-1]["drift_ned_mps"] == pytest.approx([0.0, 0.2], abs=1e-6)
    for bad, word in (
        ({"drift_ned_mps": np.array([np.nan, 0])}, "drift is not a finite"),
        ({"drift_ned_mps": drift, "drift_std_mps": -1.0}, "drift's sigma is not"),
    ):
        assert f(dataclasses.replace(_decision(mid, 0.0, STRAIGHT), **bad)) is None
        assert word in capsys.readouterr().err
        assert recs[-1]["action"] is None and recs[-1]["drift_ned_mps"] is None


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
