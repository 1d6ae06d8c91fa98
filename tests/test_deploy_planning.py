"""The viability filter on the vehicle (``deploy.run --plan``): the stage before the shield,
its log records and report, and a straight-ahead policy flown to the gate through it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_deploy_shielding import MISSION, STRAIGHT, C, _decision

from jaxrov import planner
from jaxrov.deploy import report, run
from jaxrov.deploy.log import MissionLog, read_log
from jaxrov.deploy.planning import PlanStage, PlanThenShield
from jaxrov.deploy.safety import ExitCode
from jaxrov.imitation import save_constant_policy

OBSTACLE = (np.array([[6.0, 6.0]], np.float32), np.array([1.0], np.float32))


def _stage(obstacles=OBSTACLE, max_decisions=C.max_steps):
    records = []
    stage = PlanStage(C, *obstacles, max_decisions, log=MissionLog(None, [records.append]))
    return stage, records


def test_stage_keeps_a_viable_proposal_and_overrides_one_into_a_dead_end(capsys):
    """In the default corridor, straight on from the entry is viable. Facing the west wall
    1.5 m away it is not (every turn of 45 degrees at most still leaves the area): the
    stage flies a plan's first action, which the simulator's rules bear out. No pose: the
    proposal passes to the shield, and stderr says why."""
    start = np.array([1.0, 10.0])
    stage, recs = _stage()
    assert stage(_decision(start, 0.0, STRAIGHT)) == STRAIGHT
    r = recs[-1]
    assert r["kind"] == "plan" and r["certified"] and not r["overridden"] and r["searches"] == 1
    assert r["steps_left"] == C.max_steps and r["margin_m"] == pytest.approx(0.02)
    west = np.array([12.0, 1.5])
    stage, recs = _stage()
    got = stage(_decision(west, -np.pi / 2, STRAIGHT))
    assert got != STRAIGHT and recs[-1]["overridden"] and recs[-1]["certified"]
    rest = stage.filter._plan[stage.filter._next :]
    p1, h1 = planner.task.move(C, west[None].astype(np.float32), np.float32([-np.pi / 2]),
                               np.float32([C.action_angles_rad[got]]))  # fmt: skip
    assert planner.plan_holds(C, p1[0], h1[0], *OBSTACLE, rest)
    # the estimate's sigma widens the margin, by the evaluation's rule
    stage, recs = _stage()
    stage(dataclasses.replace(_decision(start, 0.0, STRAIGHT), pos_std_m=0.5))
    assert recs[-1]["margin_m"] == pytest.approx(0.02 + planner.UNCERTAINTY_GAIN * 0.5)
    d = dataclasses.replace(_decision(start, 0.0, STRAIGHT), pos_ned=None)
    assert stage(d) == STRAIGHT and not recs[-1]["certified"]
    assert "no pose estimate" in capsys.readouterr().err
    d = dataclasses.replace(_decision(start, 0.0, STRAIGHT), drift_ned_mps=np.array([np.nan, 0]))
    assert stage(d) == STRAIGHT and "drift" in capsys.readouterr().err
    with pytest.raises(ValueError, match="max_decisions"):
        PlanStage(C, *OBSTACLE, 0)


def test_the_shield_gets_the_stage_s_action_and_its_time():
    seen = []

    def shield(d):
        seen.append(d)
        return None  # the shield's stop and hold stays the shield's

    stage, _ = _stage()
    d = _decision(np.array([12.0, 1.5]), -np.pi / 2, STRAIGHT)
    assert PlanThenShield(stage, shield)(d) is None
    assert seen[0].action != STRAIGHT and seen[0].compute_us > d.compute_us


@pytest.mark.slow
def test_run_with_plan_steers_a_straight_policy_off_the_obstacle(tmp_path, capsys):
    """A policy that always holds its heading, with an obstacle dead ahead: without the
    shield it ends at the obstacle's hard stop (exit 8, the shield's test). With ``--plan``,
    the viability filter alone (``--no-shield``) turns it away (no hard stop, no geofence
    stop), and with the shield each decision has a ``plan`` record before its ``shield``
    one, counted by the report. The filter keeps a way to the gate open; it does not fly
    it: a policy that never turns to the gate wanders till the mission's time is up."""
    pol = save_constant_policy(tmp_path / "straight.npz", action=STRAIGHT)
    m = tmp_path / "m.json"
    m.write_text(json.dumps(MISSION))
    argv = ["--sim", "--quiet", "--policy", pol, "--mission", str(m), "--plan"]
    argv += ["--time-scale", "5"]
    ends = (ExitCode.GATE_REACHED, ExitCode.MISSION_TIMEOUT)
    rc = run.main(argv + ["--no-shield", "--log", str(tmp_path / "alone.jsonl")])
    assert rc in ends, capsys.readouterr().err
    log = tmp_path / "plan.jsonl"
    rc = run.main(argv + ["--log", str(log)])
    assert rc in ends, capsys.readouterr().err
    recs = read_log(log)
    pl = [r for r in recs if r["kind"] == "plan"]
    sh = [r for r in recs if r["kind"] == "shield"]
    assert len(pl) == len(sh) == sum(r["kind"] == "decision" for r in recs)
    assert any(r["overridden"] for r in pl) and all(r["policy_action"] == STRAIGHT for r in pl)
    assert [r["action"] for r in pl] == [r["policy_action"] for r in sh]
    stats = report.summarise(recs)["plan"]
    assert stats["decisions"] == len(pl)
    assert stats["overrides"] == sum(r["overridden"] for r in pl) and stats["max_compute_us"] > 0


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--plan-budget-ms", "100"], "--plan-budget-ms needs --plan"),
        (["--plan", "--plan-budget-ms", "0"], "--plan-budget-ms must be in 1..1000"),
        (["--plan", "--plan-budget-ms", "nan"], "--plan-budget-ms must be in 1..1000"),
    ],
)
def test_plan_options_are_checked_before_anything_is_sent(tmp_path, extra, message, capsys):
    m = tmp_path / "m.json"
    m.write_text(json.dumps(MISSION))
    rc = run.main(["--sim", "--quiet", "--mission", str(m), *extra])
    assert rc == ExitCode.BAD_INPUT and message in capsys.readouterr().err
