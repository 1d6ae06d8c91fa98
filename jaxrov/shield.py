"""A safety shield between a method's action and the vehicle, written once for NumPy and JAX.

Preemptive shielding (Alshiekh et al., "Safe Reinforcement Learning via Shielding", 2018):
before an action is executed, the shield decides which of the ``A`` heading changes are
*safe* from the current state, and replaces an unsafe choice. Training masks the policy's
logits instead (invalid-action masking, Huang & Ontanon 2020), with the masked categorical's
log-probabilities, entropy and KL over the allowed actions only (:mod:`jaxrov.distributions`).

**What "safe" means.** An action is safe when

* its swept step (:func:`jaxrov.task.move`, the environment's kinematics and step length)
  stays farther than ``margin_m`` from every obstacle inflated by the safety radius, i.e.
  the segment's clearance (:func:`jaxrov.grid.segment_circle_clearance`) exceeds the margin
  -- :func:`jaxrov.task.classify` calls a collision at clearance <= 0;
* and either the step crosses the exit gate (success ends the episode, as in
  :func:`jaxrov.task.classify`, where collision is checked first, then the gate), or its end
  point lies more than ``margin_m`` inside the workspace walls (the exit side level with the
  gate is not a wall; :func:`jaxrov.task.classify` calls leaving the area on the end point
  alone, and the workspace is convex, so a step between two inside points stays inside);
* and, from the end of that step, ``lookahead_steps`` (``k``) more steps of some actions
  stay clear in the same sense (a step that crosses the gate needs no continuation);
* and (``hold_pattern``, on by default) from the end of those, a *backup manoeuvre* is
  clear: ``j`` straight steps (``0 <= j <= hold_straight_steps``) and then a holding
  pattern, the sharpest turn repeated until the vehicle is back where it began (an octagon
  of 1 m sides for 45-degree turns; tested through its circumscribed disc).

All of it is one max-min over the ``A ** (k + 1)`` action sequences of the look-ahead tree,
evaluated as vectorised array expressions: the *k-step clearance* of an action is
``min(step clearance, max over the next action of its (k-1)-step clearance)``, with the
backup's clearance at the leaves, and an action is safe exactly when its k-step clearance
exceeds the margin. The same number ranks unsafe actions for the fallback.

**Why the backup.** A look-ahead alone promises ``k + 1`` steps, not more: a vehicle that
cannot stop and turns at most 45 degrees a step needs room to turn round, and a k-step
shield walks into dead ends from which no action is safe (measured: docs/shield.md). With the
backup the set of allowed states is invariant: if action ``a`` is safe at ``s``, then at the
next state the rest of its certificate (the remaining tree path, then what is left of the
backup -- fewer straight steps, or the same closed loop) certifies some action again. So,
with an exact state estimate and the shield's kinematics, a shielded vehicle that starts
with a safe action never collides and never leaves the area, whatever it proposes.

**A current.** Given a drift velocity (``drift_ned_mps``, the state estimator's estimate,
shrunk towards zero by its uncertainty: :func:`drift_for`), every step of the model drifts
with it: the tree's steps and the backups' straight legs exactly, each holding pattern through
the capsule its disc sweeps over one drifting loop. A drifting loop does not close, so the
safe set is no longer invariant: the certificate covers the look-ahead and one loop. With the
true current the vehicle stays clear far more often than with a calm-water model, not always
(measured: docs/robustness.md).

**What it does not cover.** The model is the noiseless kinematics from the *estimated*
state: heading noise and position error (and a drift the estimator has not yet seen) are
covered only by the margin (``margin_m`` is a per-call, possibly traced, value so it can grow
with a state estimator's uncertainty). The episode's step limit is not modelled (a holding
pattern can time out).
When no action is safe (only possible from a state the shield did not lead to, or under
estimation error), the simulation takes the least-unsafe action -- the one clear for the
most steps, then the largest clearance; the vehicle must stop and hold (``any_safe`` False).

Every function takes one vehicle's state or a batch with any leading dimensions, picks its
array namespace from the inputs (:func:`jaxrov.grid.namespace`; NumPy callers never import
JAX), and is jit/vmap-able with :class:`ShieldConfig` and :class:`~jaxrov.task.CorridorConfig`
static.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from jaxrov import grid, task
from jaxrov.grid import namespace
from jaxrov.task import CorridorConfig

#: The largest look-ahead accepted: the tree has ``A ** (k + 1)`` leaves (7**5 = 16 807 at
#: k = 4), beyond which a decision no longer fits a control period on a companion computer.
MAX_LOOKAHEAD_STEPS = 4

#: Two heading changes closer than this (radians) count as equally far from the proposed one
#: when the shield picks a replacement (float rounding of the action table).
_ANGLE_TIE_RAD = 1e-4


@dataclasses.dataclass(frozen=True)
class ShieldConfig:
    """Static settings of the shield. Hashable, so JAX treats it as static.

    * ``lookahead_steps`` ``k``: after the action's own step, ``k`` more steps of any actions
      must stay clear (0 = only the action's own step, then the backup).
    * ``margin_m``: clearance, metres, demanded beyond the safety radius from every obstacle
      and inside the walls; a call's ``margin_m`` argument overrides it (for instance with a
      traced value grown from a state estimator's uncertainty).
    * ``uncertainty_gain`` ``kappa``: where the shield plans from a state *estimate*, its margin
      grows with the estimate's 1-sigma position uncertainty (per axis):
      ``margin_m + kappa * pos_std_m`` (:func:`margin_for`; on the vehicle also plus the
      distance flown during the decision's latency). The environment's and the evaluation's
      shield (``ShieldedCorridorEnv.shield_view``) and the vehicle's
      (:mod:`jaxrov.deploy.shielding`) apply the same rule. With an exact estimate
      (``pos_std_m`` 0, the noiseless world) it has no effect.
    * ``hold_pattern``: the end of the look-ahead must also be able to fly a backup
      manoeuvre, ``0..hold_straight_steps`` straight steps and then a closed holding
      pattern (the sharpest turn repeated, a 45-degree octagon of 1 m sides here). Without
      it the shield only looks ``k + 1`` steps ahead and can lead the vehicle into a state
      with no safe action; with it the safe set is invariant (module docstring).

    The defaults are the measured choice (docs/shield.md): with the backup, zero
    collisions and zero decisions without a safe action for random and DWA proposals on 1000
    held-out layouts at every k tried (0..2); k = 1 with 6 straight steps gave DWA 97.7 %
    success (93.4 % at k = 0, 98.7 % at k = 2) at about the 0.5 ms NumPy budget; each further
    step of look-ahead costs about 7x. 12 straight steps instead of 6 (the backup may pass a
    gap before it loops) give DWA 98.0 % (93.9 % at k = 0) and a policy trained at 10
    obstacles, flown at 20, 68.6 % instead of 62.9 % (unshielded 66.4 %), for 5-12 % more
    NumPy time per decision (k = 0: 0.23 ms median); training uses 4
    (:data:`jaxrov.train.TRAIN_SHIELD_HOLD_STEPS`: the JAX mask's cost grows with them).
    """

    lookahead_steps: int = 1
    margin_m: float = 0.05
    hold_pattern: bool = True
    hold_straight_steps: int = 12
    uncertainty_gain: float = 1.75

    def __post_init__(self):
        k = self.lookahead_steps
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise ValueError(f"lookahead_steps must be an int, got {k!r}")
        if not 0 <= int(k) <= MAX_LOOKAHEAD_STEPS:
            raise ValueError(
                f"lookahead_steps must be in 0..{MAX_LOOKAHEAD_STEPS} (the tree has "
                f"A**(k+1) leaves), got {k}"
            )
        object.__setattr__(self, "lookahead_steps", int(k))
        m = float(self.margin_m)
        if not (math.isfinite(m) and m >= 0.0):
            raise ValueError(f"margin_m must be finite and >= 0 metres, got {self.margin_m!r}")
        object.__setattr__(self, "margin_m", m)
        if not isinstance(self.hold_pattern, (bool, np.bool_)):
            raise ValueError(f"hold_pattern must be True or False, got {self.hold_pattern!r}")
        object.__setattr__(self, "hold_pattern", bool(self.hold_pattern))
        m = self.hold_straight_steps
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 0 <= m <= 20:
            raise ValueError(f"hold_straight_steps must be an int in 0..20, got {m!r}")
        object.__setattr__(self, "hold_straight_steps", int(m))
        g = self.uncertainty_gain
        if isinstance(g, bool) or not isinstance(g, (int, float, np.floating, np.integer)):
            raise ValueError(f"uncertainty_gain must be a number >= 0, got {g!r}")
        if not (math.isfinite(float(g)) and 0.0 <= float(g) <= 10.0):
            raise ValueError(f"uncertainty_gain must be in [0, 10] (sigmas), got {g!r}")
        object.__setattr__(self, "uncertainty_gain", float(g))

    def as_dict(self) -> dict:
        """Plain settings for a policy file or a log (``ShieldConfig(**d)`` rebuilds it)."""
        return {
            "lookahead_steps": self.lookahead_steps,
            "margin_m": self.margin_m,
            "hold_pattern": self.hold_pattern,
            "hold_straight_steps": self.hold_straight_steps,
            "uncertainty_gain": self.uncertainty_gain,
        }

    @classmethod
    def from_dict(cls, d: dict) -> ShieldConfig:
        """Rebuild from :meth:`as_dict`; unknown keys are an error (a newer file format);
        missing ones take the defaults (an older file: no ``uncertainty_gain``)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown shield setting(s) {unknown}; known: {sorted(known)}")
        return cls(**d)


def margin_for(shield_cfg: ShieldConfig, pos_std_m=None, latency_m=None, margin_m=None):
    """The margin a shield planning from a state estimate demands, metres:
    ``base + kappa * pos_std_m + latency_m``, ``base`` = ``margin_m`` (default
    ``shield_cfg.margin_m``), ``kappa`` = ``shield_cfg.uncertainty_gain``, ``pos_std_m`` the
    estimate's 1-sigma position uncertainty per axis, ``latency_m`` the distance the vehicle
    moves between the estimate's time and the command taking effect (the vehicle's; 0 in
    simulation, where a decision takes no time). Any of them may be arrays (traced or NumPy,
    broadcasting); None counts as 0. Pass the result as ``margin_m`` to the shield."""
    base = shield_cfg.margin_m if margin_m is None else margin_m
    out = base
    if pos_std_m is not None:
        out = out + shield_cfg.uncertainty_gain * pos_std_m
    if latency_m is not None:
        out = out + latency_m
    return out


def drift_for(drift_ned_mps, drift_std_mps, gain: float = 2.0):
    """The drift a shield planning from an estimate models, NED m/s ``(..., 2)``: the
    estimate shrunk towards calm water by ``gain`` of its 1-sigma uncertainty per axis,
    ``d * max(0, 1 - gain * sigma / |d|)`` (a soft threshold). A drift the filter cannot tell
    from zero is planned as zero, so fix noise does not become a phantom current; a current it
    has locked on to is modelled almost whole. NumPy or traced arrays; None gives None."""
    if drift_ned_mps is None:
        return None
    xp = namespace(drift_ned_mps, drift_std_mps)
    d = xp.asarray(drift_ned_mps, dtype=np.float32)
    speed = xp.sqrt(xp.sum(d * d, axis=-1, keepdims=True))
    std = xp.asarray(drift_std_mps, dtype=np.float32)[..., None]
    scale = xp.maximum(1.0 - gain * std / xp.maximum(speed, 1e-9), 0.0)
    return (d * scale).astype(np.float32)


# ---- geometry of one step --------------------------------------------------------------
@functools.lru_cache(maxsize=64)
def _walls(config: CorridorConfig):
    """Per-config constants of :func:`wall_clearance`, computed once (NumPy, float32).

    ``grid.line_distance`` is affine in the point, so each side's signed distance (positive
    inside) is ``p . w_i + b_i``; the coefficients are read off ``grid.line_distance`` itself
    at three points, so the geometry stays grid.py's. Also the gate's end points and the
    exit side's direction, for the stretch level with the gate.
    """
    ws = config.workspace.astype(np.float64)
    orient = float(np.sign(grid.signed_area(ws)))  # interior on the left when positive
    basis = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    w, b = [], []
    for i in range(4):
        d = grid.line_distance(basis, ws[i], ws[(i + 1) % 4]) * orient
        w.append(d[1:] - d[0])
        b.append(d[0])
    c, e = ws[2], ws[3]
    u = (e - c) / np.linalg.norm(e - c)
    s0, s1 = sorted(float((g - c) @ u) for g in config.gate.astype(np.float64))
    f = np.float32
    return {
        "w": np.asarray(w, f),  # (4, 2)
        "b": np.asarray(b, f),  # (4,)
        "u": u.astype(f),
        "u_off": f(c @ u),  # s = p . u - c . u, the position along the exit side
        "s0": f(s0),
        "s1": f(s1),
        "gate": config.gate.astype(f),
    }


def wall_clearance(config: CorridorConfig, points_ned):
    """Signed distance, metres, of points ``(..., 2)`` inside the workspace walls (negative
    outside). The gate is not a wall: level with it the exit side's nearest wall point is a
    gate post (once past the exit line, a point counts as outside: a step that gets there
    without crossing the gate has left the area). Inside the convex workspace this is the
    distance to the nearest wall."""
    xp = namespace(points_ned)
    k = _walls(config)
    x, y = points_ned[..., 0, None], points_ned[..., 1, None]
    d = x * k["w"][:, 0] + y * k["w"][:, 1] + k["b"]  # (..., 4) to each side's line
    s = points_ned[..., 0] * k["u"][0] + points_ned[..., 1] * k["u"][1] - k["u_off"]
    d_exit = d[..., 2]
    level_with_gate = (s >= k["s0"]) & (s <= k["s1"]) & (d_exit >= 0.0)
    # Level with the gate (and inside) the nearest exit wall is where it ends: a gate post.
    g = k["gate"]
    d_posts = xp.sqrt(
        xp.minimum(
            (x[..., 0] - g[0, 0]) ** 2 + (y[..., 0] - g[0, 1]) ** 2,
            (x[..., 0] - g[1, 0]) ** 2 + (y[..., 0] - g[1, 1]) ** 2,
        )
    )
    d_exit = xp.where(level_with_gate, d_posts, d_exit)
    return xp.minimum(xp.minimum(d[..., 0], d[..., 1]), xp.minimum(d_exit, d[..., 3]))


def step_clearance(config: CorridorConfig, prev_pos_ned, pos_ned, obstacles_ned, radii_m):
    """Clearance, metres, of the step ``prev -> pos`` and whether it crosses the gate.

    ``min(segment clearance from the obstacles inflated by the safety radius, wall clearance
    of the end point)``, the wall term dropped when the step crosses the gate (success, the
    test of :func:`jaxrov.task.classify`). Shapes broadcast: ``prev_pos_ned``, ``pos_ned``
    ``(..., 2)``, ``obstacles_ned`` ``(..., N, 2)``, ``radii_m`` ``(..., N)`` true radii.
    Returns ``((...), (...) bool)``.
    """
    xp = namespace(prev_pos_ned, pos_ned, obstacles_ned, radii_m)
    obs = grid.segment_circle_clearance(
        prev_pos_ned, pos_ned, obstacles_ned, radii_m + config.safety_radius_m
    )
    gate = _walls(config)["gate"]
    through_gate = grid.segments_intersect(prev_pos_ned, pos_ned, gate[0], gate[1])
    walls = xp.where(through_gate, np.inf, wall_clearance(config, pos_ned))
    return xp.minimum(obs, walls), through_gate


# ---- the look-ahead tree ---------------------------------------------------------------
def _check_shapes(pos_ned, heading_rad, obstacles_ned, radii_m):
    """Shapes are static even under jit, so they are checked for JAX and NumPy alike."""
    p, h, o, r = (np.shape(x) for x in (pos_ned, heading_rad, obstacles_ned, radii_m))
    problems = []
    if len(p) < 1 or p[-1] != 2:
        problems.append(f"pos_ned must be (..., 2) NED metres, got shape {p}")
    elif h != p[:-1]:
        problems.append(f"heading_rad must have shape {p[:-1]} (pos_ned's leading dims), got {h}")
    if len(o) < 2 or o[-1] != 2:
        problems.append(f"obstacles_ned must be (..., N, 2) NED metres, got shape {o}")
    elif r != o[:-1]:
        problems.append(f"radii_m must have shape {o[:-1]} (obstacles_ned's (..., N)), got {r}")
    if problems:
        raise ValueError("shield input: " + "; ".join(problems))


def _evaluate(
    config: CorridorConfig,
    shield_cfg: ShieldConfig,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    first_action: int | None = None,
    drift_ned_mps=None,
):
    """The look-ahead tree (:class:`_Tree`) and the first step's end points ``(..., A, 2)``.
    ``first_action`` (a Python int) builds only that action's subtree: ``(..., 1)``.
    ``drift_ned_mps`` ``(..., 2)`` (or None): the drift velocity the shield's kinematics add to
    every step (:func:`_drift`).

    Every segment (the tree's steps, the backups' straight legs) and every holding-pattern
    disc is laid out first; the geometry then runs once on the flattened lot, because on one
    vehicle in NumPy the number of array operations, not their size, is the cost.
    """
    if not isinstance(config, CorridorConfig):
        raise ValueError(f"config must be a CorridorConfig, got {type(config).__name__}")
    if not isinstance(shield_cfg, ShieldConfig):
        raise ValueError(f"shield_cfg must be a ShieldConfig, got {type(shield_cfg).__name__}")
    _check_shapes(pos_ned, heading_rad, obstacles_ned, radii_m)
    xp = namespace(pos_ned, heading_rad, obstacles_ned, radii_m, drift_ned_mps)
    f32 = np.float32
    drift = _drift(drift_ned_mps, np.shape(pos_ned), xp)
    p = xp.asarray(pos_ned, dtype=f32)
    h = xp.asarray(heading_rad, dtype=f32)
    obs = xp.asarray(obstacles_ned, dtype=f32)[..., None, :, :]  # (..., 1, N, 2)
    rad = xp.asarray(radii_m, dtype=f32)[..., None, :] + f32(config.safety_radius_m)
    lead = p.shape[:-1]
    angles = np.asarray(config.action_angles_rad, f32)
    k, m = shield_cfg.lookahead_steps, shield_cfg.hold_straight_steps
    hold = shield_cfg.hold_pattern

    if xp is np or drift is not None:
        # One vehicle on the vehicle: fewest array operations; and the drifting kinematics,
        # whose backups no longer lie along the heading's ray (_evaluate_segments).
        return _evaluate_segments(
            config, p, h, obs, rad, lead, angles, k, m, hold, first_action, drift, xp
        )
    # 1. Lay out the segments: the tree, one more action axis per level ...
    starts, ends, p, h = _tree_segments(config, p, h, angles, k, first_action, xp)

    # 2. The tree's geometry, once, on the flattened segments.
    def flat(x):
        return xp.reshape(x, lead + (-1, 2))

    seg_start = xp.concatenate([flat(x) for x in starts], axis=-2)
    seg_end = xp.concatenate([flat(x) for x in ends], axis=-2)
    gate = _walls(config)["gate"]
    through = grid.segments_intersect(seg_start, seg_end, gate[0], gate[1])
    obs_clear = grid.segment_circle_clearance(seg_start, seg_end, obs, rad)  # (..., S)
    step = xp.minimum(obs_clear, xp.where(through, np.inf, wall_clearance(config, seg_end)))

    # 3. Back to the tree's shapes.
    levels = _split_levels(step, through, ends, lead, xp)
    leaf = levels[-1][0]
    if hold:
        # The leaf must also be able to fly a backup, so that the set of states the shield
        # allows is closed under its own choices (module docstring).
        o_lead = obs.shape[:-3]  # obs is (..., 1, N, 2): one singleton per tree level
        o = xp.reshape(obs, o_lead + (1,) * (k + 1) + obs.shape[-2:])
        r = xp.reshape(rad, o_lead + (1,) * (k + 1) + rad.shape[-1:])
        backup = _backup_clearance(config, m, p, h, o, r)
        leaf = xp.minimum(leaf, xp.where(levels[-1][1], np.inf, backup))
    return _Tree(levels, leaf, xp), ends[0]


@functools.lru_cache(maxsize=64)
def _hold_discs(config: CorridorConfig):
    """The two holding patterns of a config, in the vehicle's frame (NumPy constants).

    A holding pattern repeats the sharpest left (or right) action ``n = 360 deg / |angle|``
    times: a closed regular polygon of side ``step_length_m``, flown forever by a vehicle
    that can fly it once. Its corners are found by flying it with :func:`jaxrov.task.move`
    from the origin at heading 0; returned: the polygon's centre ``(2, 2)`` (left, right) in
    (forward, starboard) metres, its circumradius, metres (every leg is a chord of that
    circle, so a clear disc means a clear pattern), and the longer pattern's number of steps
    (8 for 45-degree turns: how long a drifting loop drifts, :func:`_evaluate_segments`).
    """
    centres, radii, steps = [], [], []
    for angle in (min(config.action_angles_rad), max(config.action_angles_rad)):
        n = 2.0 * math.pi / abs(angle) if angle != 0.0 else math.inf
        if not (math.isfinite(n) and abs(n - round(n)) < 1e-6 and round(n) >= 3):
            raise ValueError(
                f"hold_pattern needs the sharpest turn to divide 360 degrees (a closed "
                f"polygon), got {math.degrees(angle):.4g} deg; use ShieldConfig("
                "hold_pattern=False) with these action angles"
            )
        p, h, corners = np.zeros(2), 0.0, []
        for _ in range(round(n)):
            p, h = task.move(config, p, h, angle)
            corners.append(p)
        corners = np.asarray(corners, np.float64)
        if np.linalg.norm(corners[-1]) > 1e-6 * config.step_length_m * n:
            raise ValueError("hold pattern does not close: action angles or step length odd")
        c = corners.mean(axis=0)
        centres.append(c)
        radii.append(float(np.max(np.linalg.norm(corners - c, axis=-1))))
        steps.append(round(n))
    return np.asarray(centres, np.float32), np.float32(max(radii) * (1.0 + 1e-6)), max(steps)


def _drift(drift_ned_mps, pos_shape, xp):
    """The drift velocity as float32 ``pos_shape`` (``(..., 2)`` NED m/s), or None. Shapes are
    checked for JAX and NumPy alike; NumPy values must be finite (what the vehicle's filter
    gives it; a traced drift is the caller's estimator's, trusted like a traced margin)."""
    if drift_ned_mps is None:
        return None
    if np.shape(drift_ned_mps) != tuple(pos_shape):
        raise ValueError(
            f"shield input: drift_ned_mps must have pos_ned's shape {tuple(pos_shape)} "
            f"(NED m/s), got {np.shape(drift_ned_mps)}"
        )
    if namespace(drift_ned_mps) is np and not np.all(np.isfinite(drift_ned_mps)):
        raise ValueError(f"drift_ned_mps must be finite (NED m/s), got {drift_ned_mps!r}")
    return xp.asarray(drift_ned_mps, dtype=np.float32)


def _backup_clearance(config: CorridorConfig, m: int, pos, heading, obs, rad):
    """Clearance ``(...)`` of the best backup manoeuvre from each leaf ``pos`` ``(..., 2)``,
    ``heading`` ``(...)``: ``j`` straight steps (``0 <= j <= m``), then a holding pattern
    (either turn; its circumscribed disc must clear the obstacles and the walls). ``obs``
    ``(..., N, 2)``, ``rad`` ``(..., N)`` inflated radii.

    Every manoeuvre lies along the leaf's ray, so one projection of the obstacles into the
    ray's frame serves all (:func:`jaxrov.grid.along_ray_clearance`): the first ``j`` straight
    steps are the one segment of length ``j`` steps, and the discs are points in that frame.
    The family is closed under taking its first step (what is left of ``j`` straight steps and
    a loop is ``j - 1`` steps and the same loop; what is left of a loop is the same loop),
    which is what makes the shield's safe set invariant. Straight steps that cross the gate
    end the manoeuvre (success): no loop after them, and the walls past the gate do not count
    (later steps only lower the smaller values of the max below, so they need no masking).
    """
    xp = namespace(pos, heading, obs, rad)
    L = np.float32(config.step_length_m)
    lengths = np.arange(m + 1, dtype=np.float32) * L  # the first j straight steps, j = 0..m
    local, disc_radius, _ = _hold_discs(config)  # (2, 2) (forward, starboard), ()
    # The discs begun after j steps, in the ray's frame: (m + 1, 2 sides, 2) flattened.
    frame = np.stack([lengths[:, None] + local[:, 0], np.broadcast_to(local[:, 1], (m + 1, 2))])
    frame = np.moveaxis(frame, 0, -1).reshape(-1, 2)
    # The first j steps for j >= 1 (j = 0 is the leaf, which the tree's last step covers).
    seg_obs, disc_obs = grid.along_ray_clearance(pos, heading, obs, rad, lengths[1:], frame)
    inf = xp.full(seg_obs.shape[:-1] + (1,), np.inf, dtype=seg_obs.dtype)
    seg_obs = xp.concatenate([inf, seg_obs], axis=-1)  # (..., m + 1)
    disc_obs = xp.reshape(disc_obs, disc_obs.shape[:-1] + (m + 1, 2))
    u = grid.unit_vectors(heading)[..., None, :]  # (..., 1, 2)
    points = pos[..., None, :] + lengths[:, None] * u  # (..., m + 1, 2): ends of the steps
    ch, sh = u[..., 0], u[..., 1]  # (..., 1)
    rot = xp.stack([ch * local[:, 0] - sh * local[:, 1], sh * local[:, 0] + ch * local[:, 1]], -1)
    centres = points[..., :, None, :] + rot[..., None, :, :]  # (..., m + 1, 2 sides, 2)
    # One wall call for the discs' centres and the steps' ends (NumPy: fewer operations).
    lead = centres.shape[:-3]
    walls_all = wall_clearance(
        config,
        xp.concatenate([xp.reshape(centres, lead + (2 * (m + 1), 2)), points[..., 1:, :]], -2),
    )
    disc_walls = xp.reshape(walls_all[..., : 2 * (m + 1)], lead + (m + 1, 2))
    loops = xp.max(xp.minimum(disc_obs, disc_walls), axis=-1) - disc_radius  # (..., m + 1)
    if m == 0:
        return xp.minimum(seg_obs[..., 0], loops[..., 0])
    gate = _walls(config)["gate"]
    through = grid.segments_intersect(points[..., :-1, :], points[..., 1:, :], gate[0], gate[1])
    walls = xp.where(through, np.inf, walls_all[..., 2 * (m + 1) :])  # (..., m) at the ends
    # Prefix minima over steps 1..j, and "the gate was crossed by step < j", for j = 0..m:
    # one masked reduction each over a constant triangle (no scan).
    tri = np.tril(np.ones((m + 1, m), bool), -1)  # tri[j, i]: step i (0-based) is among the first j
    w_prefix = xp.min(xp.where(tri, walls[..., None, :], np.inf), axis=-1)  # (..., m + 1)
    done = xp.any(tri & through[..., None, :], axis=-1)
    prefix = xp.minimum(seg_obs, w_prefix)
    return xp.max(xp.minimum(prefix, xp.where(done, np.inf, loops)), axis=-1)


def _tree_segments(config, p, h, angles, k, first_action, xp, drift=None):
    """The look-ahead tree's steps, level by level (one more action axis per level; level 0
    only ``first_action`` when given): ``(starts, ends, leaf positions, leaf headings)``.
    ``drift`` ``(..., 2)``: every step also drifts by ``decision_period_s * drift``
    (:func:`jaxrov.task.move`'s current)."""
    starts, ends = [], []
    lead = p.shape[:-1]
    for level in range(k + 1):
        p_prev, h_prev = p[..., None, :], h[..., None]
        turn = (
            angles[first_action : first_action + 1]
            if level == 0 and first_action is not None
            else angles
        )
        cur = None if drift is None else xp.reshape(drift, lead + (1,) * (level + 1) + (2,))
        p, h = task.move(config, p_prev, h_prev, turn, cur)
        starts.append(xp.broadcast_to(p_prev, p.shape))
        ends.append(p)
    return starts, ends, p, h


def _split_levels(step, through, ends, lead, xp):
    """Flattened per-segment ``step`` clearances and gate crossings ``(..., S)`` cut back
    into one ``(clearance, crosses gate)`` pair per entry of ``ends``, each of that entry's
    shape (less its last axis)."""
    pieces, off = [], 0
    for x in ends:
        n = int(np.prod(x.shape[len(lead) : -1]))
        shape = x.shape[:-1]
        pieces.append(
            (
                xp.reshape(step[..., off : off + n], shape),
                xp.reshape(through[..., off : off + n], shape),
            )
        )
        off += n
    return pieces


def _evaluate_segments(config, p, h, obs, rad, lead, angles, k, m, hold, first_action, drift, xp):
    """:func:`_evaluate` on laid-out segments: every segment (the tree's steps, the backups'
    straight steps) and every holding-pattern disc (a zero-length segment) is laid out first
    and the geometry runs once on the flattened lot. In NumPy, where on one vehicle the
    number of array operations, not their size, is the cost, this is about 1.3x faster per
    decision than the ray-frame form JAX uses without drift (measured;
    ``tests/test_shield.py`` checks both against brute force and against each other).

    With a ``drift`` ``(..., 2)`` (m/s) every step also drifts by ``D = decision_period_s *
    drift``: the tree's steps and the backups' straight legs exactly (:func:`jaxrov.task.move`
    with the drift as its current), and each holding pattern through the capsule its calm
    disc sweeps over the ``n`` steps of one loop (corner ``i`` is the calm corner shifted by
    ``i D``, within the disc's radius of the centre moved ``i D``; so every corner, and every
    leg, lies within that radius of the segment from the centre to the centre moved ``n D``).
    Obstacles are tested against that segment, the walls at its two ends: exact for the
    sides' lines (the distance to a line is affine along the segment), an approximation where
    the capsule passes a gate post (:func:`wall_clearance` measures to the post there, whose
    nearest point on the segment may lie between the ends). A drifting loop does not close, so
    the certificate then covers the look-ahead and one loop, not forever (module docstring)."""
    f32 = np.float32
    # 1. Lay out the segments: the tree, one more action axis per level ...
    starts, ends, p, h = _tree_segments(config, p, h, angles, k, first_action, xp, drift)
    centres = None
    if hold:
        # ... then, from every leaf, the backups: m straight legs, and the holding-pattern
        # discs begun at the leaf and after each leg (_backup_value).
        origins = p[..., None, :]
        leaf_lead = lead + (1,) * (k + 1)  # the drift against a leaf's (..., A, ..., A) axes
        if m:
            cur = None if drift is None else xp.reshape(drift, leaf_lead + (1, 2))
            legs, _ = task.move(config, np.zeros(2, f32), h[..., None], np.zeros(m, f32), cur)
            s_ends = p[..., None, :] + xp.cumsum(legs, axis=-2)  # (..., m, 2)
            starts.append(xp.concatenate([origins, s_ends[..., :-1, :]], axis=-2))
            ends.append(s_ends)
            origins = xp.concatenate([origins, s_ends], axis=-2)  # (..., m + 1, 2)
        local, disc_radius, loop_steps = _hold_discs(config)  # (2, 2) (fwd, stbd), (), n
        ch, sh = xp.cos(h)[..., None, None], xp.sin(h)[..., None, None]  # (..., 1, 1)
        cn = origins[..., 0, None] + ch * local[:, 0] - sh * local[:, 1]  # (..., m + 1, 2)
        ce = origins[..., 1, None] + sh * local[:, 0] + ch * local[:, 1]
        centres = xp.stack([cn, ce], axis=-1)  # (..., m + 1, 2, 2)
        swept = centres  # where the loop's disc has drifted by its end
        if drift is not None:
            loop_s = f32(loop_steps * config.decision_period_s)
            swept = centres + xp.reshape(drift, leaf_lead + (1, 1, 2)) * loop_s  # + n D

    # 2. The geometry, once.
    def flat(x):
        return xp.reshape(x, lead + (-1, 2))

    seg_start = xp.concatenate([flat(x) for x in starts], axis=-2)
    seg_end = xp.concatenate([flat(x) for x in ends], axis=-2)
    n_seg = seg_start.shape[-2]
    gate = _walls(config)["gate"]
    through = grid.segments_intersect(seg_start, seg_end, gate[0], gate[1])
    if centres is not None:  # a disc's centre is a zero-length segment: one kernel call
        seg_start = xp.concatenate([seg_start, flat(centres)], axis=-2)
        seg_end = xp.concatenate([seg_end, flat(swept)], axis=-2)
    obs_clear = grid.segment_circle_clearance(seg_start, seg_end, obs, rad)  # (..., S [+ C])
    walls = wall_clearance(config, seg_end)
    if drift is not None and centres is not None:  # a drifting loop: walls at both ends
        loop_walls = wall_clearance(config, flat(centres))
        walls = xp.concatenate([walls[..., :n_seg], xp.minimum(walls[..., n_seg:], loop_walls)], -1)
    step = xp.minimum(obs_clear[..., :n_seg], xp.where(through, np.inf, walls[..., :n_seg]))

    # 3. Back to the tree's shapes.
    pieces = _split_levels(step, through, ends, lead, xp)
    levels = pieces[: k + 1]
    leaf = levels[-1][0]
    if hold:
        disc = xp.minimum(obs_clear[..., n_seg:], walls[..., n_seg:])
        disc = xp.reshape(disc, centres.shape[:-1]) - disc_radius
        loops = xp.max(disc, axis=-1)  # (..., m + 1)
        legs = pieces[k + 1] if m else None
        backup = _backup_value_segments(legs, loops, xp)
        # The leaf must also be able to fly a backup, so that the set of states the shield
        # allows is closed under its own choices (module docstring).
        leaf = xp.minimum(leaf, xp.where(levels[-1][1], np.inf, backup))
    return _Tree(levels, leaf, xp), ends[0]


def _backup_value_segments(legs, loops, xp):
    """Clearance ``(...)`` of the best backup manoeuvre from each leaf: ``j`` straight legs
    (``0 <= j <= m``), then a holding pattern. ``legs`` is ``(clearance, crosses gate)`` of
    the ``m`` straight legs ``(..., m)`` (None for m = 0); ``loops`` ``(..., m + 1)`` the
    better holding pattern's clearance begun after ``j`` legs. The family is closed under
    taking its first step (what is left of ``j`` straight legs and a loop is ``j - 1`` legs
    and a loop; what is left of a loop is the same loop), which is what makes the shield's
    safe set invariant. Straight legs that cross the gate need no loop after them.
    """
    if legs is None:
        return loops[..., 0]
    clear, through_gate = legs
    gate_by = xp.cumsum(through_gate.astype(np.int32), axis=-1) > 0  # gate crossed by leg i
    leg = xp.where(gate_by & ~through_gate, np.inf, clear)  # legs after the gate do not count
    if xp is np:
        prefix = np.minimum.accumulate(leg, axis=-1)
    else:
        import jax

        prefix = jax.lax.cummin(leg, axis=leg.ndim - 1)
    inf = xp.full(prefix[..., :1].shape, np.inf, dtype=prefix.dtype)
    prefix = xp.concatenate([inf, prefix], axis=-1)  # clearance of the first j legs
    done = xp.concatenate([xp.zeros_like(gate_by[..., :1]), gate_by], axis=-1)
    return xp.max(xp.minimum(prefix, xp.where(done, np.inf, loops)), axis=-1)


class _Tree:
    """The per-level step clearances of the look-ahead tree; ``value(j)`` is the j-step
    clearance ``(..., A)`` (computed on demand: the fallback needs every horizon, a safe
    proposal only the deepest)."""

    def __init__(self, levels, leaf, xp):
        self.levels, self.leaf, self.xp, self._cache = levels, leaf, xp, {}
        self.k = len(levels) - 1

    def value(self, j: int):
        if j not in self._cache:
            xp = self.xp
            value = self.leaf if j == self.k else self.levels[j][0]
            for clear, through_gate in reversed(self.levels[:j]):
                best_next = xp.max(value, axis=-1)  # the best continuation from each node
                value = xp.minimum(clear, xp.where(through_gate, np.inf, best_next))
            self._cache[j] = value
        return self._cache[j]

    def values(self):
        return [self.value(j) for j in range(self.k + 1)]


def _margin(shield_cfg: ShieldConfig, margin_m, xp):
    """The margin as a float32 array ``(..., 1)`` that broadcasts against ``(..., A)``."""
    if margin_m is None:
        return xp.asarray(shield_cfg.margin_m, dtype=np.float32)[..., None]
    if namespace(margin_m) is np:
        m = np.asarray(margin_m, dtype=np.float32)
        if not np.all(np.isfinite(m) & (m >= 0.0)):
            raise ValueError(f"margin_m must be finite and >= 0 metres, got {margin_m!r}")
    # traced: the caller's estimator is trusted to give metres >= 0
    return xp.asarray(margin_m, dtype=np.float32)[..., None]


def _least_unsafe(values, m):
    """Index ``(...)`` of the least-unsafe action when none clears the margin ``m``.

    * When some action's full k-step clearance (look-ahead and backup) is still positive,
      the one with the largest: its whole certificate holds at a smaller margin, which is
      what a margin grown from an estimate's uncertainty gives way to (measured: docs/shield.md);
      the guarantee then holds for an estimate error below that clearance.
    * Otherwise the one safe for the most steps (j-step clearance > margin for the largest
      j), then, among those, the largest clearance at the first horizon it fails. The
      clearances shrink with j, so counting the horizons that pass gives how many steps an
      action stays safe.

    First index on ties."""
    xp = namespace(values[0], m)
    horizon = sum((v > m).astype(np.int32) for v in values)  # (..., A) in 0..k+1
    stacked = xp.stack(values, axis=-1)  # (..., A, k+1)
    k = len(values) - 1
    at_fail = xp.take_along_axis(stacked, xp.minimum(horizon, k)[..., None], axis=-1)[..., 0]
    longest = horizon == xp.max(horizon, axis=-1, keepdims=True)
    by_horizon = xp.argmax(xp.where(longest, at_fail, -np.inf), axis=-1)
    full = values[-1]
    certified = xp.max(full, axis=-1) > 0.0
    return xp.where(certified, xp.argmax(full, axis=-1), by_horizon).astype(np.int32)


def clearance(
    config: CorridorConfig,
    shield_cfg: ShieldConfig,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    drift_ned_mps=None,
):
    """The k-step clearance of every action, metres: ``(..., A)`` float32.

    For action ``a``: the largest, over continuations of ``k`` more actions, of the smallest
    clearance along the path (obstacles inflated by the safety radius; walls; the gate ends
    the path). Positive means no collision and no exit for ``k + 1`` steps along the best
    continuation; an action is safe when it exceeds the margin (:func:`safe_mask`).

    ``pos_ned`` ``(..., 2)`` estimated position, NED metres; ``heading_rad`` ``(...)``;
    ``obstacles_ned`` ``(..., N, 2)``; ``radii_m`` ``(..., N)`` true radii (the safety radius
    is added here). ``drift_ned_mps`` ``(..., 2)`` (every public function takes it): the
    estimated drift velocity (a current; the state estimator's), which the shield's
    kinematics then add to every step; None: calm water.
    """
    tree, _ = _evaluate(
        config, shield_cfg, pos_ned, heading_rad, obstacles_ned, radii_m, None, drift_ned_mps
    )
    return tree.value(tree.k)


def safe_mask(
    config: CorridorConfig,
    shield_cfg: ShieldConfig,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    margin_m=None,
    drift_ned_mps=None,
):
    """Which actions are safe: ``(..., A)`` bool, k-step clearance > ``margin_m`` (default
    ``shield_cfg.margin_m``; may be a traced ``()`` or ``(...)`` array). May be all False."""
    value = clearance(
        config, shield_cfg, pos_ned, heading_rad, obstacles_ned, radii_m, drift_ned_mps
    )
    return value > _margin(shield_cfg, margin_m, namespace(value, margin_m))


def action_mask(
    config: CorridorConfig,
    shield_cfg: ShieldConfig,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    margin_m=None,
    drift_ned_mps=None,
):
    """The actions a masked policy may choose, never empty: the safe ones, or, where none
    is safe, only the least-unsafe one (the fallback of :func:`filter_action`). Returns
    ``(allowed (..., A) bool, any_safe (...) bool)``; pass ``allowed`` to
    :func:`jaxrov.distributions.mask_logits` and the ``masked_*`` helpers."""
    tree, _ = _evaluate(
        config, shield_cfg, pos_ned, heading_rad, obstacles_ned, radii_m, None, drift_ned_mps
    )
    xp = namespace(tree.value(tree.k), margin_m)
    m = _margin(shield_cfg, margin_m, xp)
    safe = tree.value(tree.k) > m
    any_safe = xp.any(safe, axis=-1)
    least_unsafe = xp.arange(safe.shape[-1]) == _least_unsafe(tree.values(), m)[..., None]
    return xp.where(any_safe[..., None], safe, least_unsafe), any_safe


def filter_action(
    config: CorridorConfig,
    shield_cfg: ShieldConfig,
    action,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    margin_m=None,
    drift_ned_mps=None,
    return_mask: bool = False,
    subtree_first: bool = True,
):
    """Shield one proposed action (or a batch). Returns ``(action, intervened, any_safe)``,
    and with ``return_mask`` also the safe actions ``(..., A)`` bool that were computed on
    the way (None when only the proposal's subtree was: one NumPy vehicle with a safe
    proposal), so a caller that logs the mask does not build the tree twice.
    ``subtree_first`` (one NumPy vehicle): try the proposal's own subtree first, a seventh
    of the work, and build the whole tree only when it is unsafe -- the cheapest median; off,
    every decision builds the whole tree once -- the same time whatever the proposal, which
    is what a control loop with a deadline wants (measured: docs/shield.md).

    * the proposed ``action`` ``(...)`` int when it is safe (``intervened`` False);
    * otherwise the safe action whose heading change is nearest the proposed one; ties
      (one on each side) go to the one whose step ends with more corridor progress
      (:func:`jaxrov.task.progress`), then to the lower index;
    * when no action is safe (``any_safe`` False), the least-unsafe one: the action safe for
      the most steps, then the largest clearance at the step it fails (lower index on
      ties). In simulation this is executed; on the vehicle, ``any_safe`` False means stop
      and hold.

    Returns ``action`` int32 ``(...)``, ``intervened`` bool ``(...)`` (the action was
    changed), ``any_safe`` bool ``(...)``.
    """
    n = config.num_actions
    args = (config, shield_cfg, pos_ned, heading_rad, obstacles_ned, radii_m)
    if namespace(action) is np:
        a = np.asarray(action)
        if not np.issubdtype(a.dtype, np.integer) or np.any((a < 0) | (a >= n)):
            raise ValueError(f"action must be integer indices in 0..{n - 1}, got {action!r}")
        geo = (pos_ned, heading_rad, obstacles_ned, radii_m, drift_ned_mps)
        if subtree_first and a.ndim == 0 and namespace(*geo) is np:
            # One vehicle in NumPy (the vehicle loop): the proposal's own subtree first, a
            # seventh of the work; when it is safe there is nothing to choose.
            sub, _ = _evaluate(*args, first_action=int(a), drift_ned_mps=drift_ned_mps)
            if bool(np.all(sub.value(sub.k) > _margin(shield_cfg, margin_m, np))):
                out = (np.int32(a), np.False_, np.True_)
                return (*out, None) if return_mask else out
    tree, end = _evaluate(*args, drift_ned_mps=drift_ned_mps)
    xp = namespace(tree.value(tree.k), action, margin_m)
    m = _margin(shield_cfg, margin_m, xp)
    safe = tree.value(tree.k) > m
    if namespace(action) is np:
        a = np.asarray(action)
    else:
        a = xp.clip(xp.asarray(action), 0, n - 1)  # traced: clipped, as env indexing does
    a = xp.broadcast_to(a, safe.shape[:-1]).astype(np.int32)
    any_safe = xp.any(safe, axis=-1)
    proposed_safe = xp.take_along_axis(safe, a[..., None], axis=-1)[..., 0]
    angles = np.asarray(config.action_angles_rad, np.float32)
    turn = xp.abs(xp.asarray(angles)[a][..., None] - angles)  # (..., A)
    turn = xp.where(safe, turn, np.inf)
    nearest = safe & (turn <= xp.min(turn, axis=-1, keepdims=True) + _ANGLE_TIE_RAD)
    prog = task.progress(config, end)  # (..., A)
    replacement = xp.argmax(xp.where(nearest, prog, -np.inf), axis=-1).astype(np.int32)
    fallback = _least_unsafe(tree.values(), m)
    chosen = xp.where(proposed_safe, a, xp.where(any_safe, replacement, fallback))
    chosen = chosen.astype(np.int32)
    if return_mask:
        return chosen, chosen != a, any_safe, safe
    return chosen, chosen != a, any_safe
