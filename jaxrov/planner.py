"""Plans in the vehicle's own moves: a kinematic search and a viability filter. NumPy only.

:func:`kinematic_plan` searches the vehicle's action set (the heading changes of
``action_angles_rad``, one ``step_length_m`` per decision, still water, an exact pose) for a
way to the exit gate within ``max_steps`` decisions. Every move is judged by
:func:`jaxrov.task.move` and :func:`jaxrov.task.classify`, the environment's own rules, so a
plan it returns is a real action sequence (the tests fly them through the NumPy simulator).
To stay finite it keeps one state per (position cell of ``resolution_m``, heading bin): a
later state in a visited cell and bin is dropped, so it can miss a path only a dropped state
would have found. "A plan" is certain; "no plan" is up to the cells.

:mod:`jaxrov.oracle` uses it as the kinematic oracle (which layouts can this vehicle cross at
all?). :class:`ViabilityFilter` puts it between a policy and the vehicle: the proposal is
flown when some plan to the gate starts where it leads, otherwise the first action of a plan
from where the vehicle is. With an exact pose and the filter's own kinematics a vehicle that
starts with a plan never collides, never leaves the area and reaches the gate in time,
whatever the policy proposes (up to ``margin_m``, which covers the float32 rounding between
the batched search and a one-vehicle simulator). It plans on the given pose: fed an estimate,
it is only as safe as the estimate (grow ``margin_m`` with its uncertainty).

Unlike :mod:`jaxrov.shield` (a vectorised certificate of a few steps and a holding pattern,
JAX and NumPy), this searches all the way to the gate, so it cannot fly holding patterns in
clutter; it is NumPy only and costs ~0.05 s a decision at 20 obstacles (docs/planner.md).
"""

from __future__ import annotations

import time

import numpy as np

from jaxrov import grid, task
from jaxrov.task import CorridorConfig

#: Cell size of the visited set, metres.
RESOLUTION_M = 0.1
#: States expanded per round.
BATCH = 256
#: The viability filter's default extra clearance, metres: covers float32 rounding between
#: the batched search and a one-vehicle simulator (a plan may graze an obstacle at 0).
FILTER_MARGIN_M = 0.02
#: From an estimate, the filter's margin grows by this many of its 1-sigma position
#: uncertainty (per axis) over the margin (``eval``'s ``ppo+plan`` and the vehicle's filter).
UNCERTAINTY_GAIN = 1.0
#: Clearance a kept plan may lose when :class:`ViabilityFilter` checks it again from the next
#: pose, metres (the plan was found with the whole margin; this covers the same rounding).
RECHECK_SLACK_M = 0.01


def _check(resolution_m, margin_m):
    if not (np.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"resolution_m must be finite and > 0, got {resolution_m}")
    if not (np.isfinite(margin_m) and margin_m >= 0):
        raise ValueError(f"margin_m must be finite and >= 0, got {margin_m}")


def _heading_bin_rad(config: CorridorConfig) -> float:
    """Heading bin of the visited set: the smallest non-zero heading change (15 deg for the
    paper's actions, which are all multiples of it, so every reachable heading of a
    calm-water flight is a bin centre: the bins merge no two headings)."""
    turns = [abs(a) for a in config.action_angles_rad if abs(a) > 1e-9]
    return min(turns) if turns else 2.0 * np.pi


def kinematic_plan(
    config: CorridorConfig,
    start_pos_ned,
    start_heading_rad,
    obstacles_ned,
    radii_m,
    *,
    resolution_m: float = RESOLUTION_M,
    batch: int = BATCH,
    margin_m: float = 0.0,
    max_steps: int | None = None,
    current_ned_mps=None,
    time_budget_s: float | None = None,
):
    """An action sequence that flies one layout to the gate, or ``None`` if none was found.

    ``start_pos_ned`` (2,), ``start_heading_rad`` (), ``obstacles_ned`` (N, 2), ``radii_m``
    (N,) (true radii); ``margin_m`` more clearance than the rules ask for (every obstacle
    grown by it). A best-first search: each round expands the ``batch`` open states of
    least ``f = decisions so far + distance to the gate / step length`` by every action at
    once (one :func:`jaxrov.task.move` and one :func:`jaxrov.task.classify` call per round),
    so a crossable layout is usually settled in a few rounds and a blocked one only after
    every kept state is expanded. ``max_steps`` (default ``config.max_steps``) bounds the
    decisions. A state is kept the first time its (cell, heading bin) is reached (see the
    module docstring), so the plan is short but not always the shortest.
    ``current_ned_mps`` (2,): a steady drift added to every step (:func:`jaxrov.task.move`;
    None: still water). ``time_budget_s``: give up (``None``) once the search has run this
    long (a real-time loop's bound; a blocked layout is only settled after every kept state).
    """
    _check(resolution_m, margin_m)
    deadline = None if time_budget_s is None else time.perf_counter() + float(time_budget_s)
    current = None if current_ned_mps is None else np.asarray(current_ned_mps, np.float32)
    if not (isinstance(batch, int) and batch >= 1):
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    limit = config.max_steps if max_steps is None else int(max_steps)
    if limit < 1:
        return None
    obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
    radii = np.asarray(radii_m, np.float32).reshape(-1) + np.float32(margin_m)
    angles = np.asarray(config.action_angles_rad, np.float32)
    n_act = angles.size
    bin_rad = _heading_bin_rad(config)
    n_bins = int(np.ceil(2.0 * np.pi / bin_rad - 1e-6))
    ws = config.workspace.astype(np.float64)
    lo = ws.min(0)
    shape = np.ceil((ws.max(0) - lo) / resolution_m).astype(np.int64) + 1
    visited = np.zeros(int(shape[0] * shape[1] * n_bins), bool)
    gate = config.gate
    step = np.float32(config.step_length_m)

    h0 = np.float32(start_heading_rad)
    # The open states: position, heading, decisions so far, f, and their node's id; the
    # nodes' parents and actions (in blocks, one per round) give the plan back.
    pos = np.asarray(start_pos_ned, np.float32).reshape(1, 2)
    heading, depth, f = np.asarray([h0], np.float32), np.zeros(1, np.int64), np.zeros(1)
    node = np.zeros(1, np.int64)
    parent, action = [np.array([-1])], [np.array([-1])]
    n_nodes = 1
    while pos.shape[0]:
        if deadline is not None and time.perf_counter() > deadline:
            return None
        take = np.argpartition(f, batch - 1)[:batch] if pos.shape[0] > batch else None
        rest = np.ones(pos.shape[0], bool)
        rest[slice(None) if take is None else take] = False
        src = np.repeat(np.flatnonzero(~rest), n_act)  # each child's open state
        act = np.tile(np.arange(n_act), src.size // n_act)
        prev = pos[src]
        new_pos, new_heading = task.move(config, prev, heading[src], angles[act], current)
        new_pos = new_pos.astype(np.float32)
        outcome = task.classify(config, prev, new_pos, obstacles, radii)
        done = np.flatnonzero(outcome == task.SUCCESS)
        if done.size:
            plan, k = [int(act[done[0]])], int(node[src[done[0]]])
            all_parents, all_actions = np.concatenate(parent), np.concatenate(action)
            while k > 0:
                plan.append(int(all_actions[k]))
                k = int(all_parents[k])
            return np.asarray(plan[::-1], np.int64)
        # Inside and clear, with decisions left to take: the search goes on from there.
        run = np.flatnonzero((outcome == task.RUNNING) & (depth[src] + 1 < limit))
        cell = np.floor((new_pos[run] - lo) / resolution_m).astype(np.int64)
        cell = np.clip(cell, 0, shape - 1)
        b = np.rint(grid.wrap_angle(new_heading[run] - h0) / bin_rad).astype(np.int64)
        key = (cell[:, 0] * shape[1] + cell[:, 1]) * n_bins + b % n_bins
        fresh = ~visited[key]
        _, first = np.unique(np.where(fresh, key, -1), return_index=True)
        keep = first[fresh[first]]  # the first child in each unvisited (cell, bin)
        visited[key[keep]] = True
        kept = run[keep]
        parent.append(node[src[kept]])
        action.append(act[kept])
        d = depth[src[kept]] + 1
        to_gate = grid.point_segment_distance(new_pos[kept], gate) / step
        pos = np.concatenate([pos[rest], new_pos[kept]])
        heading = np.concatenate([heading[rest], new_heading[kept].astype(np.float32)])
        depth = np.concatenate([depth[rest], d])
        f = np.concatenate([f[rest], d + to_gate])
        node = np.concatenate([node[rest], n_nodes + np.arange(kept.size)])
        n_nodes += kept.size
    return None


def plan_holds(
    config: CorridorConfig,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    plan,
    *,
    margin_m: float = 0.0,
    current_ned_mps=None,
) -> bool:
    """Whether ``plan`` (action indices) flown from this pose reaches the gate: each step
    inside and clear of the obstacles grown by ``margin_m`` until one crosses the gate (the
    rest of the plan is not flown then). The same rules as :func:`kinematic_plan`."""
    angles = np.asarray(config.action_angles_rad, np.float32)
    pos = np.asarray(pos_ned, np.float32).reshape(1, 2)
    heading = np.asarray(heading_rad, np.float32).reshape(1)
    obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
    radii = np.asarray(radii_m, np.float32).reshape(-1) + np.float32(margin_m)
    current = None if current_ned_mps is None else np.asarray(current_ned_mps, np.float32)
    for a in np.asarray(plan, np.int64).reshape(-1):
        new_pos, heading = task.move(config, pos, heading, angles[a : a + 1], current)
        new_pos = new_pos.astype(np.float32)
        code = int(task.classify(config, pos, new_pos, obstacles, radii)[0])
        if code != task.RUNNING:
            return code == task.SUCCESS
        pos = new_pos
    return False


class ViabilityFilter:
    """Flies a policy's proposal while a plan to the gate starts where it leads.

    Call :meth:`reset` at each episode's start, then :meth:`__call__` once per decision
    with the pose the plan starts from, the obstacles (true radii), the proposed action and
    the decisions left. It keeps the plan that let the last action through: a proposal that
    is that plan's next action is accepted without a search, and when a proposal has no plan
    after it, that plan's next action is flown (it is still a plan from here: the invariant
    behind the module's guarantee). Only the first decision, or one after an uncertified
    decision, searches from the vehicle's pose. ``margin_m``, ``resolution_m``: see
    :func:`kinematic_plan`.

    From an estimate (the vehicle, a noisy simulation) the pose moves between decisions by
    more than the step the plan assumed, so the kept plan is checked again from the new pose
    (:func:`plan_holds`, ``RECHECK_SLACK_M`` less margin: the rounding between the search and
    the simulator) before it is used; one that no longer holds is dropped (``invalidated``)
    and the filter searches from the pose. A call may pass its own ``margin_m`` (grown with
    the estimate's uncertainty) and the drift to plan with (``current_ned_mps``).
    ``time_budget_s`` bounds each search (a real-time loop); a search that runs out counts in
    ``search_timeouts`` and finds no plan.

    Counters ``decisions``, ``searches``, ``overrides``, ``uncertified`` (no plan from the
    vehicle's pose either: the proposal is flown, there is nothing better to fly),
    ``invalidated`` and ``search_timeouts`` add up over episodes.
    """

    def __init__(
        self,
        config: CorridorConfig,
        margin_m: float = FILTER_MARGIN_M,
        resolution_m: float = RESOLUTION_M,
        time_budget_s: float | None = None,
    ):
        _check(resolution_m, margin_m)
        if time_budget_s is not None and not (np.isfinite(time_budget_s) and time_budget_s > 0):
            raise ValueError(f"time_budget_s must be finite and > 0, got {time_budget_s}")
        self.config, self.margin_m, self.resolution_m = config, margin_m, resolution_m
        self.time_budget_s = time_budget_s
        self.decisions = self.searches = self.overrides = self.uncertified = 0
        self.invalidated = self.search_timeouts = 0
        self.reset()

    def reset(self):
        self._plan, self._next = None, 0

    def _search(self, pos, heading, obstacles, radii, steps_left, margin, current):
        self.searches += 1
        t0 = time.perf_counter()
        q = kinematic_plan(self.config, pos, heading, obstacles, radii,
                           resolution_m=self.resolution_m, margin_m=margin,
                           max_steps=steps_left, current_ned_mps=current,
                           time_budget_s=self.time_budget_s)  # fmt: skip
        if q is None and self.time_budget_s is not None:
            self.search_timeouts += time.perf_counter() - t0 > self.time_budget_s
        return q

    def __call__(self, pos_ned, heading_rad, obstacles_ned, radii_m, proposal: int,
                 steps_left: int, *, margin_m: float | None = None,
                 current_ned_mps=None) -> tuple[int, bool]:  # fmt: skip
        """The action to fly and whether it overrides ``proposal``."""
        c = self.config
        if not 0 <= proposal < c.num_actions:
            raise ValueError(f"proposal {proposal} out of range: expected 0..{c.num_actions - 1}")
        margin = self.margin_m if margin_m is None else float(margin_m)
        _check(self.resolution_m, margin)
        current = None
        if current_ned_mps is not None:
            current = np.asarray(current_ned_mps, np.float32).reshape(-1)
            if current.shape != (2,) or not np.all(np.isfinite(current)):
                raise ValueError(f"current_ned_mps must be a finite (2,) NED pair, got {current}")
        self.decisions += 1
        pos = np.asarray(pos_ned, np.float32)
        heading = np.float32(heading_rad)
        obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
        radii = np.asarray(radii_m, np.float32).reshape(-1)
        rest = None if self._plan is None else self._plan[self._next :]
        self._plan, self._next = None, 0
        if rest is not None and len(rest):
            # the plan that let the last action through, if it still holds from this pose
            slack = max(margin - RECHECK_SLACK_M, 0.0)
            holds = len(rest) <= steps_left and plan_holds(
                c, pos, heading, obstacles, radii, rest, margin_m=slack, current_ned_mps=current
            )
            if holds:
                if proposal == int(rest[0]):
                    self._plan, self._next = rest, 1
                    return proposal, False
            else:
                self.invalidated += 1
                rest = None
        else:
            rest = None
        angle = np.float32(c.action_angles_rad[proposal])
        p1, h1 = task.move(c, pos[None], heading[None], angle[None], current)
        p1 = p1.astype(np.float32)
        code = int(task.classify(c, pos[None], p1, obstacles, radii + np.float32(margin))[0])
        if code == task.SUCCESS:
            return proposal, False
        if code == task.RUNNING and steps_left > 1:
            q = self._search(p1[0], h1[0], obstacles, radii, steps_left - 1, margin, current)
            if q is not None:
                self._plan = q
                return proposal, False
        if rest is None:
            rest = self._search(pos, heading, obstacles, radii, steps_left, margin, current)
        if rest is None:
            self.uncertified += 1
            return proposal, False
        self._plan, self._next = rest, 1
        action = int(rest[0])
        self.overrides += action != proposal
        return action, action != proposal
