"""The viability filter on the vehicle (``deploy.run --plan``): a stage before the safety
shield that keeps a way to the gate open. NumPy only, never JAX.

Each decision's greedy action goes through :class:`jaxrov.planner.ViabilityFilter` from the
decision's pose estimate before the shield sees it (:class:`PlanThenShield`):

* the policy's action when :func:`jaxrov.planner.kinematic_plan` finds a way to the gate
  from where it leads, within the decisions left;
* otherwise the next action of the plan kept from the last decision, if that plan still
  holds from the new estimate (:func:`jaxrov.planner.plan_holds`), or the first action of a
  plan from the estimate (an *override*);
* the policy's action when no plan is found (*uncertified*: the shield still guards it).

The shield then checks whatever the stage proposes, as it checks the policy's action without
``--plan``: the stage never makes a command less safe, and a stop-and-hold stays the
shield's. The stage only ever delays a decision by its searches, which count in the
shield's latency margin (the decision's ``compute_us`` grows by the stage's time).

**The margin** is :data:`jaxrov.planner.FILTER_MARGIN_M` plus
:data:`jaxrov.planner.UNCERTAINTY_GAIN` times the estimate's 1-sigma position uncertainty,
the rule of the evaluation's ``ppo+plan``; the drift is the shield's
(:func:`jaxrov.deploy.shielding.planning_drift`: :func:`jaxrov.shield.drift_for` of the
estimator's drift estimate; calm water in passthrough). **The decisions left** are the
trained episode's limit or the mission's ``max_duration_s`` over its decision period,
whichever is fewer, less those taken. **Each search** gives up after ``time_budget_s``
(``--plan-budget-ms``; a decision makes at most two), so a blocked layout costs a bounded
delay, not a missed decision.

Every decision writes one ``plan`` record (``policy_action``, ``action`` (the stage's),
``overridden``, ``certified``, ``searches``, ``invalidated`` (a kept plan no longer held
from this estimate), ``search_timeouts``, ``margin_m``, ``steps_left``, ``compute_us``);
:mod:`jaxrov.deploy.report` counts them.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from jaxrov import planner
from jaxrov.deploy.shielding import planning_drift

#: Each search's time budget on the vehicle, seconds (``--plan-budget-ms``): a crossable
#: layout is settled in ~0.05 s at 20 obstacles on a laptop core (docs/planner.md).
DEFAULT_BUDGET_S = 0.2


class PlanStage:
    """``stage(decision) -> action index`` (see the module docstring); never None.

    ``config``: the task rules the mission flies; ``obstacles_ned`` (N, 2), ``radii_m``
    (N,) the mission's obstacles (true radii); ``max_decisions`` the decisions a crossing
    may take."""

    def __init__(
        self,
        config,
        obstacles_ned,
        radii_m,
        max_decisions: int,
        time_budget_s: float = DEFAULT_BUDGET_S,
        log=None,
        clock=None,
        stderr=None,
    ):
        if not (isinstance(max_decisions, int) and max_decisions >= 1):
            raise ValueError(f"max_decisions must be a positive int, got {max_decisions!r}")
        self.config, self.max_decisions = config, max_decisions
        self.obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
        self.radii = np.asarray(radii_m, np.float32).reshape(-1)
        self.filter = planner.ViabilityFilter(config, time_budget_s=time_budget_s)
        self.log, self.clock, self.stderr = log, clock, stderr
        self.decisions = 0

    def bind(self, log, clock) -> PlanStage:
        self.log, self.clock = log, clock
        return self

    def _say(self, text: str) -> None:
        print(text, file=self.stderr or sys.stderr, flush=True)

    def _counters(self) -> tuple:
        f = self.filter
        return f.searches, f.invalidated, f.search_timeouts, f.overrides, f.uncertified

    def __call__(self, decision) -> int:
        t0 = time.perf_counter()
        before = self._counters()
        self.decisions += 1
        steps_left = max(1, self.max_decisions - (self.decisions - 1))
        proposal = int(decision.action)
        std = float(getattr(decision, "pos_std_m", 0.0) or 0.0)
        margin = planner.FILTER_MARGIN_M + planner.UNCERTAINTY_GAIN * std
        drift, why = planning_drift(decision)
        if decision.pos_ned is None or decision.heading_rad is None:
            why = "the decision has no pose estimate"
        elif not (math.isfinite(margin) and std >= 0.0):
            why = "the estimate's sigma is not a finite number >= 0"
        if why is not None:  # nothing to plan from: the shield decides (it stops and holds)
            self._say(f"plan: {why}: the policy's action goes to the shield unplanned")
            self.filter.reset()
            self._write(decision, proposal, None, margin, steps_left, before, t0)
            return proposal
        action, _ = self.filter(
            np.asarray(decision.pos_ned, np.float32)[:2],
            float(decision.heading_rad),
            self.obstacles,
            self.radii,
            proposal,
            steps_left,
            margin_m=margin,
            current_ned_mps=drift,
        )
        self._write(decision, int(action), drift, margin, steps_left, before, t0)
        return int(action)

    def _write(self, d, action, drift, margin, steps_left, before, t0) -> None:
        if self.log is None:
            return
        searches, invalidated, timeouts, overrides, uncertified = (
            now - then for now, then in zip(self._counters(), before, strict=True)
        )
        self.log.write(
            "plan",
            self.clock.now() if self.clock is not None else 0.0,
            index=self.decisions,
            pos_ned=None if d.pos_ned is None else np.asarray(d.pos_ned)[:2],
            policy_action=int(d.action),
            action=int(action),
            overridden=bool(overrides),
            certified=not uncertified and d.pos_ned is not None,
            searches=searches,
            invalidated=bool(invalidated),
            search_timeouts=timeouts,
            margin_m=float(margin),
            drift_ned_mps=drift,
            steps_left=steps_left,
            compute_us=(time.perf_counter() - t0) * 1e6,
        )


class PlanThenShield:
    """``action_filter`` for :class:`~jaxrov.deploy.loop.MissionRunner`: :class:`PlanStage`,
    then the shield (``None``: no shield, the stage's action is flown). The shield gets the
    decision with the stage's action and ``compute_us`` grown by the stage's time (its
    latency margin); its ``shield`` record's ``policy_action`` is then the stage's."""

    def __init__(self, plan: PlanStage, shield_filter=None):
        self.plan, self.shield = plan, shield_filter

    def bind(self, log, clock) -> PlanThenShield:
        self.plan.bind(log, clock)
        if self.shield is not None:
            self.shield.bind(log, clock)
        return self

    def __call__(self, decision) -> int | None:
        t0 = time.perf_counter()
        action = self.plan(decision)
        if self.shield is None:
            return action
        spent_us = (time.perf_counter() - t0) * 1e6
        return self.shield(
            dataclasses.replace(decision, action=action, compute_us=decision.compute_us + spent_us)
        )


def make_stage(config, mission, time_budget_s: float = DEFAULT_BUDGET_S) -> PlanStage:
    """The vehicle's plan stage for ``mission``: its obstacles, and as many decisions as the
    trained episode or the mission's duration allows."""
    by_time = int(mission.timeouts.max_duration_s // mission.decision_period_s)
    return PlanStage(
        config,
        mission.obstacles,
        mission.radii,
        max(1, min(config.max_steps, by_time)),
        time_budget_s,
    )
