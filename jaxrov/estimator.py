"""The vehicle's state estimate, written once for NumPy and JAX.

One filter for training (vectorised in JAX), for the NumPy simulator and for the companion
computer (:mod:`jaxrov.deploy` never imports JAX): every function picks its array namespace
from its inputs (:func:`jaxrov.grid.namespace`) and uses no Python control flow on values,
so it jits and vmaps.

The model, per NED axis, is a constant-velocity Kalman filter in which the *velocity* is the
unmodelled drift (current, speed mismatch), since the commanded motion is known::

    predict:  p' = p + u + v dt        v' = v            (u: the commanded step, metres)
    update:   z  = p - a v - (a / dt) u + noise    (the position fix, when it is fresh)

A fix ``a`` seconds old (its time stamp says so: the USBL's latency) measures the pose ``a``
before now; over the last decision the vehicle moved ``u + v dt`` in a straight line, so that
pose is ``p - (a / dt)(u + v dt)``: the delayed-measurement update, ``H = [1, -a]`` on
``(p, v)`` with the known commanded part moved to the left-hand side. ``a`` is clipped to the
last decision's ``dt`` (older fixes would need the state further back). ``a = 0`` is the
plain update, bit for bit.

Both axes share one 2 x 2 covariance (``p_pp``, ``p_pv``, ``p_vv``): the process and fix
noise are modelled isotropic, so the covariance is the same on north and east and the filter
is a handful of scalar operations per vehicle. The heading is a scalar filter on the angle
(prediction with the commanded turn, innovations wrapped).

Robustness: an update is gated on the Mahalanobis distance of its innovation (2 degrees of
freedom for the position, 1 for the heading) so a multipath jump of metres is rejected; a
stale fix (``valid = False``, a dropout) only predicts, so the uncertainty grows; after
``max_rejects`` consecutive rejections the filter restarts at the fix, drift forgotten
(re-acquires: it is the filter that must be lost, not the fixes). Optionally the fix noise
variance adapts to the innovations of accepted fixes (``adapt_rate``), since the USBL's
accuracy varies by site and day. The reported 1-sigma position uncertainty adds the assumed
slowly varying fix bias, which no filter on these fixes alone can remove; the safety shield
inflates its margin by it.

With :func:`passthrough_params` (zero fix noise, no gate) the estimate is the fix bit for
bit, so an environment built on the estimate reproduces the noiseless world exactly.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxrov import grid
from jaxrov.grid import namespace

_TINY = 1e-12  # guards 0 / 0 in the gain when both variances are exactly zero

#: chi-square quantiles at p = 0.001 (a good fix is rejected once in a thousand).
CHI2_2DOF_999 = 13.8155
CHI2_1DOF_999 = 10.8276


class EstimatorParams(NamedTuple):
    """Noise model of the filter (scalars; traced leaves, so a sweep does not recompile).

    fix_std_m: assumed (initial) sigma of the fix noise per axis, metres.
    fix_std_min_m, fix_std_max_m: bounds of the adapted sigma.
    adapt_rate: weight of one accepted innovation in the fix-noise estimate (0: fixed).
    bias_std_m: assumed sigma of the slow fix bias, added to the reported uncertainty.
    step_std_m: position process noise per decision, metres (unmodelled motion).
    step_std_frac: process noise proportional to the commanded step (speed mismatch).
    drift_std_mps: prior sigma of the drift velocity at init.
    drift_walk_mps: random walk of the drift velocity, m/s per sqrt(s).
    heading_fix_std_rad: assumed sigma of the heading measurement.
    heading_step_std_rad: heading process noise per decision (turn execution error).
    gate_chi2, heading_gate_chi2: Mahalanobis gates (inf: accept every fresh fix).
    max_rejects: after this many consecutive rejections the fix is trusted again.
    """

    # Starts at the worst fix noise the robust preset trains for (disturbance.robust_params:
    # sigma up to 1 m) and adapts down: started at 0.5 m, the filter trusted a 1 m USBL's
    # first fixes too much: its error stayed near 1 m for the first ~6 decisions, and 59 of
    # a policy's 93 collisions at sigma 1.0 m came in the first 10 (docs/robust-preset.md,
    # "The filter's first fixes").
    fix_std_m: np.ndarray = np.float32(1.0)
    fix_std_min_m: np.ndarray = np.float32(0.05)
    fix_std_max_m: np.ndarray = np.float32(2.0)
    adapt_rate: np.ndarray = np.float32(0.05)
    bias_std_m: np.ndarray = np.float32(0.15)
    step_std_m: np.ndarray = np.float32(0.05)
    step_std_frac: np.ndarray = np.float32(0.12)
    drift_std_mps: np.ndarray = np.float32(0.2)
    drift_walk_mps: np.ndarray = np.float32(0.01)
    heading_fix_std_rad: np.ndarray = np.float32(math.radians(3.0))
    heading_step_std_rad: np.ndarray = np.float32(math.radians(4.0))
    gate_chi2: np.ndarray = np.float32(CHI2_2DOF_999)
    heading_gate_chi2: np.ndarray = np.float32(CHI2_1DOF_999)
    max_rejects: np.ndarray = np.int32(3)


def make_params(**fields) -> EstimatorParams:
    """``EstimatorParams`` with the given fields, float32 (``max_rejects`` int32), validated."""
    out = {}
    for k, v in fields.items():
        if k not in EstimatorParams._fields:
            raise ValueError(
                f"unknown estimator parameter {k!r}; known: {list(EstimatorParams._fields)}"
            )
        out[k] = np.int32(v) if k == "max_rejects" else np.float32(v)
    p = EstimatorParams()._replace(**out)
    errors = [
        f"{k} must be >= 0 (NaN not allowed), got {float(v)}"
        for k, v in p._asdict().items()
        if not float(v) >= 0.0
    ]
    if not float(p.fix_std_min_m) <= float(p.fix_std_m) <= float(p.fix_std_max_m):
        errors.append(
            f"need fix_std_min_m <= fix_std_m <= fix_std_max_m, got {float(p.fix_std_min_m)}, "
            f"{float(p.fix_std_m)}, {float(p.fix_std_max_m)}"
        )
    if not float(p.adapt_rate) <= 1.0:
        errors.append(f"adapt_rate must lie in [0, 1], got {float(p.adapt_rate)}")
    if errors:
        raise ValueError("invalid EstimatorParams: " + "; ".join(errors))
    return p


def passthrough_params(assumed_std_m: float = 0.0) -> EstimatorParams:
    """The estimate *is* the fix (zero fix noise, every fresh fix accepted): the noiseless
    world's observation, bit for bit. A stale fix still predicts with the commanded step.
    It estimates no drift (a shield or planner given it models still water): differencing
    raw fixes would read their noise as a current.

    ``assumed_std_m``: the fix's sigma the estimate reports as its uncertainty (through
    ``bias_std_m``, which only adds to the reported sigma), so that a shield planning from
    the raw fix still grows its margin; the estimate stays the fix."""
    return make_params(
        fix_std_m=0.0,
        fix_std_min_m=0.0,
        adapt_rate=0.0,
        bias_std_m=float(assumed_std_m),
        drift_std_mps=0.0,
        drift_walk_mps=0.0,
        heading_fix_std_rad=0.0,
        gate_chi2=np.inf,
        heading_gate_chi2=np.inf,
    )


class EstimatorState(NamedTuple):
    """Filter state (leading batch axes allowed on every field).

    pos_ned (2,) metres; drift_ned_mps (2,) estimated drift velocity; p_pp, p_pv, p_vv ()
    the per-axis covariance (m^2, m^2/s, m^2/s^2); fix_var () the (adapted) fix noise
    variance, m^2; heading_rad () wrapped; p_h () rad^2; rejects, heading_rejects () int32
    consecutive gated-out fixes."""

    pos_ned: np.ndarray
    drift_ned_mps: np.ndarray
    p_pp: np.ndarray
    p_pv: np.ndarray
    p_vv: np.ndarray
    fix_var: np.ndarray
    heading_rad: np.ndarray
    p_h: np.ndarray
    rejects: np.ndarray
    heading_rejects: np.ndarray


def init(fix_pos_ned, fix_heading_rad, params: EstimatorParams) -> EstimatorState:
    """Start from the first fix: position and heading as measured, drift zero."""
    xp = namespace(fix_pos_ned, fix_heading_rad, *params)
    pos = xp.asarray(fix_pos_ned, dtype=np.float32)
    h = xp.asarray(fix_heading_rad, dtype=np.float32)
    ones = xp.ones(h.shape, np.float32)
    r = xp.asarray(params.fix_std_m, dtype=np.float32) ** 2
    return EstimatorState(
        pos_ned=pos,
        drift_ned_mps=xp.zeros_like(pos),
        p_pp=r * ones,
        p_pv=0.0 * ones,
        p_vv=xp.asarray(params.drift_std_mps, np.float32) ** 2 * ones,
        fix_var=r * ones,
        heading_rad=h,
        p_h=xp.asarray(params.heading_fix_std_rad, np.float32) ** 2 * ones,
        rejects=xp.zeros(h.shape, np.int32),
        heading_rejects=xp.zeros(h.shape, np.int32),
    )


def predict(
    state: EstimatorState,
    commanded_step_ned,
    dt_s,
    params: EstimatorParams,
    heading_change_rad=0.0,
) -> EstimatorState:
    """Propagate over one decision with the commanded step ``(..., 2)`` metres (and the
    commanded heading change, radians): ``p += u + v dt``, ``P = F P F' + Q``."""
    xp = namespace(*state, commanded_step_ned, heading_change_rad, *params)
    s = state
    u = xp.asarray(commanded_step_ned, dtype=np.float32)
    step_len2 = xp.sum(u * u, axis=-1)
    q_p = params.step_std_m**2 + params.step_std_frac**2 * step_len2
    q_v = params.drift_walk_mps**2 * dt_s
    p_pp = s.p_pp + 2.0 * dt_s * s.p_pv + dt_s * dt_s * s.p_vv + q_p
    p_pv = s.p_pv + dt_s * s.p_vv
    h = s.heading_rad + heading_change_rad
    h = xp.where((h >= -np.pi) & (h < np.pi), h, grid.wrap_angle(h))
    return s._replace(
        pos_ned=(s.pos_ned + u + dt_s * s.drift_ned_mps).astype(np.float32),
        p_pp=p_pp.astype(np.float32),
        p_pv=p_pv.astype(np.float32),
        p_vv=(s.p_vv + q_v).astype(np.float32),
        heading_rad=h.astype(np.float32),
        p_h=(s.p_h + params.heading_step_std_rad**2).astype(np.float32),
    )


def delayed_innovation(state: EstimatorState, fix_pos_ned, fix_age_s=0.0, step_ned=0.0, dt_s=1.0):
    """The position fix against the prediction, the fix ``fix_age_s`` old (see
    :func:`update`): ``(z_now, nu, a, hph)``, the fix carried forward to now
    (``z + a v + (a / dt) u``; ``z`` itself when ``a = 0``), the innovation ``z_now - p``, the
    age used (clipped to ``[0, dt]``) and ``H P H' = p_pp - 2 a p_pv + a^2 p_vv``. The gate's
    distance is ``|nu|^2 / (hph + fix_var)``."""
    xp = namespace(*state, fix_pos_ned, fix_age_s, step_ned, dt_s)
    s = state
    z = xp.asarray(fix_pos_ned, dtype=np.float32)
    dt = xp.maximum(xp.asarray(dt_s, dtype=np.float32), 1e-6)
    a = xp.clip(xp.asarray(fix_age_s, dtype=np.float32), 0.0, dt)
    ahead = a[..., None] * s.drift_ned_mps + (a / dt)[..., None] * step_ned
    z_now = xp.where((a > 0.0)[..., None], z + ahead, z)
    hph = s.p_pp + a * (a * s.p_vv - 2.0 * s.p_pv)
    return z_now, z_now - s.pos_ned, a, hph


def update(
    state: EstimatorState,
    fix_pos_ned,
    fix_heading_rad,
    fix_valid,
    params: EstimatorParams,
    fix_age_s=0.0,
    step_ned=0.0,
    dt_s=1.0,
) -> EstimatorState:
    """Fuse a fix (position ``(..., 2)``, heading ``(...)``, ``fix_valid`` ``(...)`` bool).

    ``fix_age_s`` ``(...)``: how old the position fix is (seconds; 0: it describes now);
    ``step_ned`` ``(..., 2)`` and ``dt_s``: the commanded step and the period of the last
    :func:`predict` (the motion the fix's age reaches back into). See the module docstring.

    A stale fix changes nothing. A fresh one is accepted when its Mahalanobis distance is
    within the gate (or after ``max_rejects`` rejections in a row, when the filter restarts
    its position at the fix). The update is written ``x' = z - (R / S) nu`` (the same as
    ``x + (P / S) nu``) so that ``R = 0`` gives ``x' = z`` exactly."""
    xp = namespace(*state, fix_pos_ned, fix_heading_rad, fix_valid, *params)
    s = state
    valid = xp.asarray(fix_valid, dtype=bool)

    # ---- position (2 dof, isotropic), the fix a = age seconds old: H = [1, -a] ----
    z_now, nu, a, hph = delayed_innovation(s, fix_pos_ned, fix_age_s, step_ned, dt_s)
    r = s.fix_var
    nu2 = xp.sum(nu * nu, axis=-1)
    # P H' = (p_pp - a p_pv, p_pv - a p_vv)
    big_s = xp.maximum(hph + r, _TINY)
    d2 = nu2 / big_s
    within = d2 <= params.gate_chi2
    forced = ~within & (s.rejects + 1 > params.max_rejects)
    accept = valid & within
    restart = valid & forced
    g_p = s.p_pp - a * s.p_pv
    g_v = s.p_pv - a * s.p_vv
    k_v = g_v / big_s
    # x + (g_p / S) nu, written z_now - ((S - g_p) / S) nu: exactly z_now when R = 0 = a
    upd_pos = z_now - ((r + a * (a * s.p_vv - s.p_pv)) / big_s)[..., None] * nu
    upd_drift = s.drift_ned_mps + k_v[..., None] * nu
    upd_pp = s.p_pp - g_p * (g_p / big_s)
    upd_pv = s.p_pv - g_p * k_v
    upd_vv = s.p_vv - g_v * k_v
    # a = 0: the forms the filter always had (P R / S), bit for bit
    upd_pp = xp.where(a > 0.0, upd_pp, s.p_pp * (r / big_s))
    upd_pv = xp.where(a > 0.0, upd_pv, s.p_pv * (r / big_s))
    upd_vv = xp.where(a > 0.0, upd_vv, s.p_vv - s.p_pv * k_v)
    # Adapt R from accepted innovations: E[nu nu'] = H P H' + R per axis.
    r_obs = 0.5 * nu2 - hph
    lo, hi = params.fix_std_min_m**2, params.fix_std_max_m**2
    r_new = xp.clip((1.0 - params.adapt_rate) * r + params.adapt_rate * r_obs, lo, hi)
    r_new = xp.where(params.adapt_rate > 0.0, r_new, r)

    pos = xp.where(accept[..., None], upd_pos, xp.where(restart[..., None], z_now, s.pos_ned))
    # A restart also forgets the drift: a wrong drift is what usually lost the filter (an
    # accepted outlier kicks the velocity, and the good fixes after it are gated out).
    drift = xp.where(
        accept[..., None], upd_drift, xp.where(restart[..., None], 0.0, s.drift_ned_mps)
    )
    p_pp = xp.where(accept, upd_pp, xp.where(restart, r, s.p_pp))
    p_pv = xp.where(accept, upd_pv, xp.where(restart, 0.0, s.p_pv))
    p_vv = xp.where(accept, upd_vv, xp.where(restart, params.drift_std_mps**2, s.p_vv))
    fix_var = xp.where(accept, r_new, r)
    rejects = xp.where(valid, xp.where(accept | restart, 0, s.rejects + 1), s.rejects)

    # ---- heading (1 dof, wrapped) ----
    zh = xp.asarray(fix_heading_rad, dtype=np.float32)
    rh = params.heading_fix_std_rad**2
    nu_h = grid.wrap_angle(zh - s.heading_rad)
    s_h = xp.maximum(s.p_h + rh, _TINY)
    h_within = nu_h * nu_h / s_h <= params.heading_gate_chi2
    h_forced = ~h_within & (s.heading_rejects + 1 > params.max_rejects)
    h_new = zh - (rh / s_h) * nu_h
    h_new = xp.where((h_new >= -np.pi) & (h_new < np.pi), h_new, grid.wrap_angle(h_new))
    h_accept = h_within | h_forced
    heading = xp.where(h_accept, h_new, s.heading_rad)
    p_h = xp.where(h_within, s.p_h * (rh / s_h), xp.where(h_forced, rh, s.p_h))
    h_rejects = xp.where(h_accept, 0, s.heading_rejects + 1)

    f32 = lambda x: x.astype(np.float32)  # noqa: E731
    return EstimatorState(
        pos_ned=f32(pos),
        drift_ned_mps=f32(drift),
        p_pp=f32(p_pp),
        p_pv=f32(p_pv),
        p_vv=f32(p_vv),
        fix_var=f32(fix_var),
        heading_rad=f32(heading),
        p_h=f32(p_h),
        rejects=rejects.astype(np.int32),
        heading_rejects=h_rejects.astype(np.int32),
    )


def estimate(state: EstimatorState, params: EstimatorParams):
    """``(pos_ned (..., 2), heading_rad (...), pos_std_m (...), heading_std_rad (...))``: the
    estimate the observation is built from, and its 1-sigma uncertainty per axis (the filter's
    own plus the assumed fix bias that no filter on these fixes can remove)."""
    xp = namespace(*state, *params)
    pos_std = xp.sqrt(state.p_pp + params.bias_std_m**2)
    return state.pos_ned, state.heading_rad, pos_std.astype(np.float32), xp.sqrt(state.p_h)


# -- The JSON codec: a policy file's meta and a mission's block name the filter by its fields.

#: The policy-meta key: ``meta["estimator"] = {EstimatorParams field: number (or null)}``.
META_KEY = "estimator"

#: Hard bounds ``(lo, hi)`` of every parameter on the vehicle (wherever it comes from).
#: ``None`` upper bound for a gate: ``null`` / inf means "no gate" (every fresh fix used).
PARAM_BOUNDS = {
    "fix_std_m": (0.0, 5.0),
    "fix_std_min_m": (0.0, 5.0),
    "fix_std_max_m": (0.0, 10.0),
    "adapt_rate": (0.0, 1.0),
    "bias_std_m": (0.0, 3.0),
    "step_std_m": (0.0, 2.0),
    "step_std_frac": (0.0, 1.0),
    "drift_std_mps": (0.0, 1.0),
    "drift_walk_mps": (0.0, 0.5),
    "heading_fix_std_rad": (0.0, 0.5),
    "heading_step_std_rad": (0.0, 0.5),
    "gate_chi2": (1.0, None),
    "heading_gate_chi2": (1.0, None),
    "max_rejects": (1, 20),
}


def params_from_dict(d, where: str) -> EstimatorParams:
    """Validated :class:`EstimatorParams` from a JSON object of its fields
    (others refused). Raises ValueError naming ``where`` and the field."""
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a JSON object of estimator parameters, got {d!r:.80}")
    unknown = sorted(set(d) - set(PARAM_BOUNDS))
    if unknown:
        raise ValueError(
            f"{where}: unknown estimator parameter(s) {unknown}; known: {sorted(PARAM_BOUNDS)}"
        )
    out = {}
    for k, v in d.items():
        lo, hi = PARAM_BOUNDS[k]
        if v is None and hi is None:
            out[k] = math.inf  # no gate
            continue
        ok = not isinstance(v, bool) and isinstance(v, (int, float))
        try:
            ok = ok and math.isfinite(v)
        except OverflowError:
            ok = False
        if not ok:
            raise ValueError(f"{where}.{k} must be a finite number, got {v!r:.80}")
        if k == "max_rejects" and v != int(v):
            raise ValueError(f"{where}.{k} must be a whole number, got {v!r}")
        if v < lo or (hi is not None and v > hi):
            raise ValueError(
                f"{where}.{k} must lie in [{lo}, {'inf' if hi is None else hi}], got {v!r}"
            )
        out[k] = v
    try:
        return make_params(**out)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from e


def params_to_dict(params: EstimatorParams) -> dict:
    """The JSON form of :data:`META_KEY` (inf gates as ``None``)."""
    out = {}
    for k, v in params._asdict().items():
        v = float(v) if k != "max_rejects" else int(v)
        out[k] = None if isinstance(v, float) and math.isinf(v) else v
    return out


def from_policy_meta(policy_meta: dict | None) -> EstimatorParams | None:
    """The filter a policy file records (meta :data:`META_KEY`: the one it was trained to
    observe through), validated; None when it records none. Raises ValueError naming the
    field for a bad value."""
    meta = (policy_meta or {}).get(META_KEY)
    return None if meta is None else params_from_dict(meta, f"policy meta '{META_KEY}'")


__all__ = [
    "META_KEY",
    "PARAM_BOUNDS",
    "EstimatorParams",
    "EstimatorState",
    "delayed_innovation",
    "estimate",
    "from_policy_meta",
    "init",
    "make_params",
    "params_from_dict",
    "params_to_dict",
    "passthrough_params",
    "predict",
    "update",
]
