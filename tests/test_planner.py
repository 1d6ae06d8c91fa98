"""jaxrov.planner: plans in the vehicle's own moves fly to the gate in the simulator, walls and
the step limit stop them, and the viability filter keeps any proposer out of trouble."""

import dataclasses

import numpy as np
import pytest
from test_oracle import CFG, START, _wall  # the same hand-built layouts

from jaxrov import oracle, planner
from jaxrov.numpy_env import NumpyCorridorEnv
from jaxrov.task import CorridorConfig


# ---- the kinematic oracle: the vehicle's own moves ------------------------------------------
def _fly(config, start, heading, obstacles, radii, plan):
    """Fly ``plan`` through the NumPy simulator from that layout; its last info."""
    env = NumpyCorridorEnv(dataclasses.replace(config, n_obstacles=len(radii)))
    env.reset({"start_pos_ned": start, "start_heading_rad": heading,
               "obstacles_ned": obstacles, "obstacle_radii_m": radii})  # fmt: skip
    for a in plan:
        _, _, terminated, truncated, info = env.step(int(a))
        if terminated or truncated:
            break
    return info, terminated or truncated


@pytest.mark.slow
def test_kinematic_plans_fly_to_the_gate_in_the_simulator():
    """Every plan is a real action sequence: flown through the NumPy simulator (the same
    rules, one vehicle at a time) it ends at the gate on its last action; and a layout the
    vehicle can cross is one the geometric oracle calls solvable."""
    from jaxrov.env import CorridorEnv

    config = CorridorConfig(n_obstacles=20, candidates_per_obstacle=64)
    env = CorridorEnv(config, pool_size=0)
    lay = env.layouts(3, 6, env.default_params)
    geometric = oracle.solvable_layouts(config, lay)
    found = 0
    for i in range(6):
        args = (np.asarray(lay.start_pos_ned[i]), np.float32(lay.start_heading_rad[i]),
                np.asarray(lay.obstacles_ned[i]), np.asarray(lay.obstacle_radii_m[i]))  # fmt: skip
        plan = planner.kinematic_plan(config, *args)
        if plan is None:
            continue
        found += 1
        assert geometric[i]
        info, over = _fly(config, *args, plan)
        assert over and info["outcome_name"] == "success" and info["episode_length"] == len(plan)
    assert found >= 4  # dense, but most of these layouts are crossable


def test_kinematic_oracle_on_walls_and_the_step_limit():
    none = (np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    plan = planner.kinematic_plan(CFG, START[0], 0.0, *none)
    assert plan is not None and len(plan) == 24  # 1 m -> 25 m north, straight
    assert set(plan.tolist()) == {3}  # hold the heading
    # 23 decisions are too few for 24 m, though the geometry is open.
    short = CorridorConfig(max_steps=23)
    # A "no" expands every kept state: coarse cells keep these exhaustive searches quick.
    assert planner.kinematic_plan(short, START[0], 0.0, *none, resolution_m=0.5) is None
    assert oracle.solvable(short, START, none[0][None], none[1][None]).tolist() == [True]
    c, r = _wall()
    assert planner.kinematic_plan(CFG, START[0], 0.0, c[0], r[0], resolution_m=0.5) is None
    c, r = _wall(gap_centre_m=4.0, gap_m=1.0)  # the gap 6 m east of the start
    plan = planner.kinematic_plan(CFG, START[0], 0.0, c[0], r[0])
    assert plan is not None
    info, _ = _fly(CFG, START[0], np.float32(0.0), c[0], r[0], plan)
    assert info["outcome_name"] == "success"
    got = oracle.kinematic_solvable(CFG, np.repeat(START, 2, 0), np.zeros(2),
                                    np.concatenate([c, c]), np.concatenate([r, r]))  # fmt: skip
    assert got.tolist() == [True, True]


def test_kinematic_bad_resolution_is_an_error():
    with pytest.raises(ValueError, match="resolution_m"):
        planner.kinematic_plan(CFG, START[0], 0.0, np.zeros((0, 2)), np.zeros(0), resolution_m=-1)
    with pytest.raises(ValueError, match="margin_m"):
        planner.ViabilityFilter(CFG, margin_m=float("nan"))
    with pytest.raises(ValueError, match="proposal 7 out of range"):
        planner.ViabilityFilter(CFG)(START[0], 0.0, np.zeros((0, 2)), np.zeros(0), 7, 10)


def test_max_steps_argument_is_the_config_s_limit():
    none = (np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    assert planner.kinematic_plan(CFG, START[0], 0.0, *none, max_steps=24) is not None
    got = planner.kinematic_plan(CFG, START[0], 0.0, *none, max_steps=23, resolution_m=0.5)
    assert got is None
    assert planner.kinematic_plan(CFG, START[0], 0.0, *none, max_steps=0) is None


def _fly_filtered(config, layout, propose, filt):
    """One episode of the NumPy simulator, ``propose(obs, env)`` through ``filt``."""
    env = NumpyCorridorEnv(config)
    obs = env.reset(layout)
    filt.reset()
    while True:
        a, _ = filt(env.pos_ned, env.heading_rad, env.obstacles_ned, env.obstacle_radii_m,
                    propose(obs, env), config.max_steps - env.step_count)  # fmt: skip
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            return info["outcome_name"]


FIELDS = ("start_pos_ned", "start_heading_rad", "obstacles_ned", "obstacle_radii_m")


@pytest.mark.parametrize("proposer", ["sharp-left", "random"])
@pytest.mark.slow
def test_the_viability_filter_takes_any_proposer_to_the_gate(proposer):
    """With the exact pose a filtered vehicle that starts with a plan reaches the gate: no
    collision, no exit, no timeout, whatever is proposed (here a sharp left turn every
    decision, or uniform random actions, at 20 obstacles)."""
    from jaxrov.env import CorridorEnv

    config = CorridorConfig(n_obstacles=20, candidates_per_obstacle=64)
    lay = CorridorEnv(config, pool_size=0).layouts(5, 3, CorridorEnv(config).default_params)
    rng = np.random.default_rng(0)
    propose = {
        "sharp-left": lambda obs, env: 0,
        "random": lambda obs, env: int(rng.integers(config.num_actions)),
    }[proposer]
    filt = planner.ViabilityFilter(config)
    for i in range(3):
        layout = {k: np.asarray(getattr(lay, k)[i]) for k in FIELDS}
        if planner.kinematic_plan(config, layout["start_pos_ned"], layout["start_heading_rad"],
                                  layout["obstacles_ned"], layout["obstacle_radii_m"],
                                  margin_m=filt.margin_m) is None:  # fmt: skip
            continue
        assert _fly_filtered(config, layout, propose, filt) == "success"
    assert filt.overrides > 0 and filt.uncertified == 0
    assert filt.decisions >= filt.overrides


def test_the_viability_filter_leaves_a_viable_proposal_alone():
    """Holding the heading down an empty corridor is viable at every decision: never
    overridden, and after the first search the kept plan answers without searching."""
    filt = planner.ViabilityFilter(CFG)
    none = {"start_pos_ned": START[0], "start_heading_rad": np.float32(0.0),
            "obstacles_ned": np.zeros((0, 2), np.float32),
            "obstacle_radii_m": np.zeros(0, np.float32)}  # fmt: skip
    assert _fly_filtered(dataclasses.replace(CFG, n_obstacles=0), none, lambda o, e: 3, filt) == (
        "success"
    )
    assert (filt.overrides, filt.uncertified, filt.decisions) == (0, 0, 24)
    assert filt.searches == 1


# ---- from an estimate: a drift, a recheck of the kept plan, a time budget ---------------------
EAST = np.array([0.0, 0.1], np.float32)  # a 0.1 m/s current towards the east


def test_plans_made_for_a_current_hold_in_that_current():
    """A plan through a 1 m gap made for still water misses the gap in a cross current
    (0.2 m a decision towards the east); planned with the current, it holds. ``plan_holds``
    agrees with the simulator on the calm plan, and a plan cut short does not hold."""
    c, r = _wall(gap_centre_m=4.0, gap_m=1.0)
    calm = planner.kinematic_plan(CFG, START[0], 0.0, c[0], r[0])
    assert planner.plan_holds(CFG, START[0], 0.0, c[0], r[0], calm)
    assert not planner.plan_holds(CFG, START[0], 0.0, c[0], r[0], calm[:-1])
    assert not planner.plan_holds(CFG, START[0], 0.0, c[0], r[0], calm, current_ned_mps=EAST)
    drifting = planner.kinematic_plan(CFG, START[0], 0.0, c[0], r[0], current_ned_mps=EAST)
    assert drifting is not None and drifting.tolist() != calm.tolist()
    assert planner.plan_holds(CFG, START[0], 0.0, c[0], r[0], drifting, current_ned_mps=EAST)


def test_a_search_out_of_time_finds_no_plan():
    none = (np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    assert planner.kinematic_plan(CFG, START[0], 0.0, *none, time_budget_s=1e-9) is None
    filt = planner.ViabilityFilter(CFG, time_budget_s=1e-9)
    assert filt(START[0], 0.0, *none, 3, CFG.max_steps) == (3, False)
    assert filt.search_timeouts == filt.searches == 2 and filt.uncertified == 1
    with pytest.raises(ValueError, match="time_budget_s"):
        planner.ViabilityFilter(CFG, time_budget_s=0.0)


def test_a_kept_plan_that_no_longer_holds_from_the_next_estimate_is_dropped():
    """The filter lets a proposal through on a plan from where it leads; the next estimate
    is 2 m further east than that step (a position fix correcting the estimate), where the
    kept plan would hit the wall: it is dropped and the filter plans from the new pose, so
    what it flies still reaches the gate from there."""
    c, r = _wall(gap_centre_m=4.0, gap_m=1.0)
    filt = planner.ViabilityFilter(CFG)
    action, overridden = filt(START[0], 0.0, c[0], r[0], 3, CFG.max_steps)
    assert (action, overridden, filt.invalidated) == (3, False, 0)
    moved = START[0] + np.array([CFG.step_length_m, 2.0], np.float32)
    action, _ = filt(moved, 0.0, c[0], r[0], 3, CFG.max_steps - 1)
    assert filt.invalidated == 1 and filt.uncertified == 0
    rest = filt._plan[filt._next :]
    p1, h1 = planner.task.move(CFG, moved[None], np.float32([0.0]),
                               np.float32([CFG.action_angles_rad[action]]))  # fmt: skip
    assert planner.plan_holds(CFG, p1[0], h1[0], c[0], r[0], rest)


@pytest.mark.slow
def test_a_margin_wider_than_the_gap_leaves_the_proposal_uncertified():
    """A call's own margin (grown with the estimate's sigma): 1 m more clearance on every
    obstacle closes the 1 m gap, so nothing is certified and the proposal is flown."""
    c, r = _wall(gap_centre_m=4.0, gap_m=1.0)
    filt = planner.ViabilityFilter(CFG)
    args = (START[0], 0.0, c[0], r[0], 3, CFG.max_steps)
    assert filt(*args, margin_m=1.0) == (3, False) and filt.uncertified == 1
    assert filt(*args) == (3, False) and filt.uncertified == 1  # the filter's own: a plan
    with pytest.raises(ValueError, match="margin_m"):
        filt(*args, margin_m=-0.1)
    with pytest.raises(ValueError, match="current_ned_mps"):
        filt(*args, current_ned_mps=[0.0, np.nan])
