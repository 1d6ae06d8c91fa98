"""The paper's Dynamic Window Approach (DWA) baseline, vectorised in JAX.

The planner of the paper's section "Deterministic Approach: Dynamic Window Approach",
term by term. For each candidate command ``(dtheta, d)``:

* predicted position ``x' = x + d (cos(theta + dtheta), sin(theta + dtheta))``, in jaxrov's
  frame (NED, heading from north clockwise, so the unit vector is (north, east); see
  :mod:`jaxrov.frames`);
* goal cost ``C_goal = ||x' - g||``, ``g`` the centre of the exit gate (``dwa-path``: the
  cost-to-go field at ``x'`` instead, a global plan under the local planner, as a ROS
  navigation stack has it; see :func:`dwa_policy`);
* clearance ``delta = min_i(||x' - o_i|| - r_i - r_robot - m_s)``; a candidate with
  ``delta <= 0`` is rejected;
* ``S_clear = min(1, delta / D_max)`` and ``S_prog = d``;
* ``J = -alpha C_goal + beta S_clear + gamma S_prog``, and the command is the admissible
  ``argmax J``.

The chosen heading change is mapped to the nearest of the environment's discrete actions
and executed by :meth:`jaxrov.env.CorridorEnv.step_env`, exactly as a PPO action is: the
vehicle then turns by that action's angle and advances one step (``config.step_length_m``),
whatever ``d`` the candidate was scored with. So a candidate distance ``d`` other than the
step length is a look-ahead for scoring, not a different motion.

**When every candidate is rejected** (all predicted positions lie within ``r_robot + m_s``
of an obstacle), the vehicle cannot stop (the environment always advances), so the planner
takes the candidate with the *largest* clearance ``delta``: the least bad escape. The
paper does not say what its planner does then.

**Defaults.** The paper gives the form of ``J`` but no numbers. :func:`paper_params` uses
the plainest reading: unit weights ``alpha = beta = gamma = 1``, no extra margin
``m_s = 0`` (the environment's safety radius is ``r_robot``), ``D_max = 2`` m (two steps),
and the environment's 7 heading changes with ``d`` = one step. With a single ``d`` the
progress term is the same for every candidate and drops out of the argmax.

**Extension, off by default**: ``boundary = 1`` adds the workspace walls (all sides except
the exit gate) to the clearance, ``delta_wall = (distance to the nearest wall) - m_s``, so a
predicted point outside the area is rejected too. The paper's formula ignores the walls
(hence its DWA leaves the area); the tuning sweep (:func:`default_sweep`) may switch it on,
because PPO must beat the best DWA we can build.

Everything is a pure function of one vehicle's state; ``jax.vmap`` batches layouts and,
since :class:`DWAParams` is a pytree of arrays, settings too (the tuning sweep runs
settings x layouts in one call).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxrov import disturbance, grid, sonar
from jaxrov.env import controller_pose
from jaxrov.task import CorridorConfig


@struct.dataclass
class DWAParams:
    """One DWA setting, all traced arrays (so settings can be stacked and vmapped).

    alpha, beta, gamma: () float32 weights of ``J = -alpha C_goal + beta S_clear +
    gamma S_prog``. margin_m: () extra safety margin ``m_s``, metres. clear_max_m: ()
    ``D_max``, metres (clearance at which ``S_clear`` saturates at 1). boundary: () float32,
    1 to count the walls in the clearance (extension), 0 for the paper's formula.
    cand_dtheta_rad: (C,) candidate heading changes, radians (positive = starboard).
    cand_d_m: (C,) candidate distances ``d``, metres. cand_valid: (C,) bool, False for
    padding (so settings with different candidate sets share one shape).
    """

    alpha: chex.Array
    beta: chex.Array
    gamma: chex.Array
    margin_m: chex.Array
    clear_max_m: chex.Array
    boundary: chex.Array
    cand_dtheta_rad: chex.Array
    cand_d_m: chex.Array
    cand_valid: chex.Array

    @property
    def num_candidates(self) -> int:
        return int(self.cand_d_m.shape[-1])

    def describe(self) -> dict:
        """A JSON-able description of one (unstacked) setting."""
        valid = np.asarray(self.cand_valid, bool)
        return {
            "alpha": float(self.alpha),
            "beta": float(self.beta),
            "gamma": float(self.gamma),
            "margin_m": float(self.margin_m),
            "clear_max_m": float(self.clear_max_m),
            "boundary": bool(float(self.boundary) > 0.0),
            "headings_deg": sorted(
                {round(float(np.degrees(a)), 6) for a in np.asarray(self.cand_dtheta_rad)[valid]}
            ),
            "distances_m": sorted({round(float(d), 6) for d in np.asarray(self.cand_d_m)[valid]}),
        }


def make_params(
    config: CorridorConfig,
    *,
    alpha: float = 1.0,
    beta: float = 1.0,
    gamma: float = 1.0,
    margin_m: float = 0.0,
    clear_max_m: float = 2.0,
    boundary: bool = False,
    headings_rad: Sequence[float] | None = None,
    distances_m: Sequence[float] | None = None,
    num_candidates: int | None = None,
) -> DWAParams:
    """A DWA setting whose candidates are every ``(heading, distance)`` pair.

    ``headings_rad`` defaults to the environment's action angles, ``distances_m`` to one
    step (``config.step_length_m``). ``num_candidates`` pads the candidate arrays to a
    common length (padding is never chosen). Raises ``ValueError`` for bad values.
    """
    headings = list(config.action_angles_rad if headings_rad is None else headings_rad)
    dists = list((config.step_length_m,) if distances_m is None else distances_m)
    errors = []
    if not headings:
        errors.append("headings_rad must not be empty")
    if not dists or not all(np.isfinite(d) and d > 0 for d in dists):
        errors.append(f"distances_m must be non-empty and positive, got {dists}")
    for name, v in (("alpha", alpha), ("beta", beta), ("gamma", gamma), ("margin_m", margin_m)):
        if not (np.isfinite(v) and v >= 0):
            errors.append(f"{name} must be finite and >= 0, got {v}")
    if not (np.isfinite(clear_max_m) and clear_max_m > 0):
        errors.append(f"clear_max_m (D_max) must be finite and > 0, got {clear_max_m}")
    pairs = list(itertools.product(headings, dists))
    c = len(pairs) if num_candidates is None else num_candidates
    if c < len(pairs):
        errors.append(f"num_candidates {c} is smaller than the {len(pairs)} candidates")
    if errors:
        raise ValueError("invalid DWA parameters: " + "; ".join(errors))
    dth = np.zeros(c, np.float32)
    dd = np.full(c, config.step_length_m, np.float32)
    valid = np.zeros(c, bool)
    for i, (h, d) in enumerate(pairs):
        dth[i], dd[i], valid[i] = h, d, True
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return DWAParams(
        alpha=f(alpha),
        beta=f(beta),
        gamma=f(gamma),
        margin_m=f(margin_m),
        clear_max_m=f(clear_max_m),
        boundary=f(1.0 if boundary else 0.0),
        cand_dtheta_rad=jnp.asarray(dth),
        cand_d_m=jnp.asarray(dd),
        cand_valid=jnp.asarray(valid),
    )


def paper_params(config: CorridorConfig) -> DWAParams:
    """The paper's DWA with our documented defaults (see the module docstring)."""
    return make_params(config)


def stack_params(settings: Sequence[DWAParams]) -> DWAParams:
    """Stack settings with the same number of candidates into one batched DWAParams."""
    sizes = {s.num_candidates for s in settings}
    if len(sizes) != 1:
        raise ValueError(
            f"settings must have the same number of candidates (pad with "
            f"num_candidates=...), got sizes {sorted(sizes)}"
        )
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *settings)


def default_sweep(config: CorridorConfig) -> list[dict]:
    """The tuning grid: keyword arguments of :func:`make_params`, one dict per setting.

    ``alpha`` stays 1: scaling ``J`` by a positive constant leaves the argmax unchanged,
    so only ``beta / alpha`` and ``gamma / alpha`` matter. ``gamma`` matters only when the
    candidates have several distances. 5 candidate sets x 4 beta x 4 margins x 2 D_max x
    2 wall settings = 320 settings, plus the paper setting itself (so the tuned DWA is at
    least as good as it on the tuning layouts): 321.
    """
    step = config.step_length_m
    cand_sets = [
        ((step,), (1.0,)),
        ((2 * step,), (1.0,)),
        ((3 * step,), (1.0,)),
        ((step, 2 * step, 3 * step), (0.0, 1.0)),
    ]
    out = []
    for (dists, gammas), beta, margin, dmax, wall in itertools.product(
        cand_sets, (0.25, 1.0, 4.0, 16.0), (0.0, 0.25, 0.5, 1.0), (1.0, 3.0), (False, True)
    ):
        for gamma in gammas:
            out.append(
                dict(
                    alpha=1.0,
                    beta=beta,
                    gamma=gamma,
                    margin_m=margin,
                    clear_max_m=dmax,
                    boundary=wall,
                    distances_m=dists,
                )
            )
    out.append({})  # paper_params
    return out


def path_sweep(config: CorridorConfig) -> list[dict]:
    """``dwa-path``'s tuning grid: :func:`default_sweep`'s single-distance candidate sets
    (one, two or three steps ahead), its weights and margins, the walls counted: 3 x 4 x 4 x 2
    = 96 settings. Fewer than ``dwa-tuned``'s 321 because its goal term already goes round
    the obstacles and off the walls (the costmap), and on the map-free track every decision
    plans a field: the mixed-distance sets and the wall-blind settings are left out."""
    return [s for s in default_sweep(config) if s and s["boundary"] and len(s["distances_m"]) == 1]


def build_settings(config: CorridorConfig, sweep: Iterable[dict]) -> DWAParams:
    """Stacked DWAParams ``(S, ...)`` of the settings in ``sweep`` (padded to one size)."""
    sweep = list(sweep)
    if not sweep:
        raise ValueError("the DWA sweep is empty")
    sizes = [
        len(s.get("headings_rad") or config.action_angles_rad)
        * len(s.get("distances_m") or (config.step_length_m,))
        for s in sweep
    ]
    c = max(sizes)
    return stack_params([make_params(config, num_candidates=c, **s) for s in sweep])


# ---- the planner ----------------------------------------------------------------------
def wall_clearance(config: CorridorConfig, points_ned):
    """Signed distance (metres, positive inside) from points ``(..., 2)`` to the workspace
    walls, the exit gate excepted: crossing the gate is the goal, not a wall.

    The workspace is convex, so inside it the distance to the boundary is the smallest
    distance to the sides' lines. On the exit side, a point level with the gate is not
    near a wall; beside the gate its distance is the smaller of the line distance and the
    distance to the gate's end posts.
    """
    xp = grid.namespace(points_ned)
    ws = config.workspace
    orient = float(np.sign(grid.signed_area(ws)))  # interior on the left when positive
    sides = [grid.line_distance(points_ned, ws[i], ws[(i + 1) % 4]) * orient for i in (0, 1, 3)]
    c, d = config.exit_side
    d_exit = grid.line_distance(points_ned, c, d) * orient
    gate = config.gate
    u = (d - c) / np.linalg.norm(d - c)
    s = (points_ned - c) @ u  # position along the exit side, metres from corner c
    s0, s1 = sorted(float((g - c) @ u) for g in gate)
    level_with_gate = (s >= s0) & (s <= s1)
    posts = xp.asarray(gate)
    d_posts = grid.circle_clearance(points_ned, posts, xp.zeros(2, dtype=points_ned.dtype))
    d_exit = xp.where(level_with_gate, np.inf, xp.minimum(d_exit, d_posts))
    return xp.minimum(xp.minimum(xp.minimum(sides[0], sides[1]), sides[2]), d_exit)


def cost_terms(
    params: DWAParams,
    config: CorridorConfig,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    field=None,
    field_config: CorridorConfig | None = None,
) -> dict:
    """Every term of the paper's cost for each candidate of one vehicle.

    ``pos_ned`` (2,), ``heading_rad`` (), ``obstacles_ned`` (N, 2), ``radii_m`` (N,) (true
    radii). ``field``: a cost-to-go field (:func:`jaxrov.task.path_field` of
    ``field_config``): the goal cost is its value at ``x'`` (read over free corners when the
    config checks its moves) rather than the distance to the gate. Returns ``(C,)`` arrays:
    ``x_pred`` (C, 2) predicted positions, ``c_goal``,
    ``delta`` (clearance, metres), ``s_clear``, ``s_prog``, ``j`` (the objective J),
    ``admissible`` (valid and ``delta > 0``).
    """
    headings = heading_rad + params.cand_dtheta_rad  # (C,)
    x_pred = pos_ned + params.cand_d_m[:, None] * grid.unit_vectors(headings)  # (C, 2)
    if field is None:
        c_goal = jnp.linalg.norm(x_pred - jnp.asarray(config.goal), axis=-1)
    else:
        fc = field_config
        c_goal = grid.path_field_at(
            field, x_pred, fc.workspace, fc.path_field_resolution_m, fc.path_cues_check_moves
        )
    delta_obs = (
        grid.circle_clearance(x_pred, obstacles_ned, radii_m)
        - config.safety_radius_m
        - params.margin_m
    )
    if config.n_obstacles == 0:  # static: min over no obstacles is +inf
        delta_obs = jnp.full_like(c_goal, jnp.inf)
    delta_wall = wall_clearance(config, x_pred) - params.margin_m
    delta = jnp.where(params.boundary > 0.0, jnp.minimum(delta_obs, delta_wall), delta_obs)
    s_clear = jnp.minimum(1.0, delta / params.clear_max_m)
    s_prog = params.cand_d_m
    j = -params.alpha * c_goal + params.beta * s_clear + params.gamma * s_prog
    admissible = params.cand_valid & (delta > 0.0)
    return {
        "x_pred": x_pred,
        "c_goal": c_goal,
        "delta": delta,
        "s_clear": s_clear,
        "s_prog": s_prog,
        "j": j,
        "admissible": admissible,
    }


def nearest_action(config: CorridorConfig, dtheta_rad):
    """Index of the environment action whose heading change is nearest ``dtheta_rad``."""
    angles = jnp.asarray(config.action_angles_rad, jnp.float32)
    err = jnp.abs(grid.wrap_angle(dtheta_rad[..., None] - angles))
    return jnp.argmin(err, axis=-1).astype(jnp.int32)


def decide(
    params: DWAParams,
    config: CorridorConfig,
    pos_ned,
    heading_rad,
    obstacles_ned,
    radii_m,
    field=None,
    field_config=None,
):
    """One DWA decision. Returns ``(candidate index (), action index (), all_rejected ())``.

    The admissible ``argmax J``; if no candidate is admissible, the valid candidate with
    the largest clearance ``delta`` (see the module docstring). ``field``: see
    :func:`cost_terms`.
    """
    t = cost_terms(
        params, config, pos_ned, heading_rad, obstacles_ned, radii_m, field, field_config
    )
    best = jnp.argmax(jnp.where(t["admissible"], t["j"], -jnp.inf))
    fallback = jnp.argmax(jnp.where(params.cand_valid, t["delta"], -jnp.inf))
    none_ok = ~jnp.any(t["admissible"])
    idx = jnp.where(none_ok, fallback, best)
    return idx, nearest_action(config, params.cand_dtheta_rad[idx]), none_ok


def action(params: DWAParams, state, config: CorridorConfig, truth: bool = False, field_fn=None):
    """The DWA action index for one :class:`jaxrov.env.EnvState`.

    It plans from the pose a controller may know: the state estimate in a disturbed world
    (``state.estimate``, the same noisy estimate PPO's observation is built from), the true
    pose otherwise. ``truth=True`` plans from the true pose whatever the world (the ceiling
    of a sweep, not a fair baseline). It plans around the obstacles the vehicle knows: the
    map, or on the map-free track what its grid has seen (``state.sensed``), or on the sonar
    track the map it has built (:func:`jaxrov.sonar.map_obstacles`, from the planning pose).
    ``field_fn``: ``(field_fn(state) -> field, its config)``, the goal term's cost-to-go."""
    pos, heading = controller_pose(state, truth)
    if getattr(state, "sonar_map", None) is not None:  # the sonar track: the built map
        obstacles, radii = sonar.map_obstacles(config.sonar, state.sonar_map, pos)
    else:
        obstacles, radii = disturbance.known_obstacles(
            state.obstacles_ned, state.obstacle_radii_m, getattr(state, "sensed", None)
        )
    field, fcfg = (None, None) if field_fn is None else (field_fn[0](state), field_fn[1])
    _, a, _ = decide(params, config, pos, heading, obstacles, radii, field, fcfg)
    return a


def dwa_policy(params: DWAParams, config: CorridorConfig, truth: bool = False, field_fn=None):
    """DWA as a policy with the common signature ``policy(key, obs, state) -> action``
    (see :mod:`jaxrov.eval`): it ignores ``key`` and ``obs`` and reads the pose (the
    estimate, see :func:`action`) and the obstacle map from the state, as the paper's
    planner does. ``field_fn`` (see :func:`action`): ``dwa-path``, the goal term read from
    a cost-to-go field."""

    def policy(key, obs, state):
        del key, obs
        return action(params, state, config, truth, field_fn)

    policy.uses_obs = False  # lets the rollout skip computing observations
    return policy
