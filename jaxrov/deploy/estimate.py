"""The state estimate on the vehicle: :mod:`jaxrov.estimator` (NumPy) between the link and
the policy.

Where its parameters come from (:func:`resolve`), first match wins:

1. the policy file's meta, key ``"estimator"`` (:data:`META_KEY`): a JSON object of
   :class:`jaxrov.estimator.EstimatorParams` fields, ``{"fix_std_m": 0.5, ...}`` (missing
   fields take the estimator's defaults; ``gate_chi2`` / ``heading_gate_chi2`` may be
   ``null`` for "no gate"), written by the trainer with the policy it trained with it;
2. the mission file's optional ``"estimator"`` block: the same fields, plus
   ``update_period_s`` (vehicle side, see below), or ``{"passthrough": true}``;
3. else passthrough: the estimate *is* the accepted fix (today's behaviour, exactly: the
   float64 fix and heading, 1-sigma 0; no filter runs).

Every field is checked against :data:`PARAM_BOUNDS` wherever it comes from (a bad value is a
:class:`ValueError` naming the source and field; the CLI turns it into exit 3).

How the filter runs on the vehicle (:class:`VehicleEstimator`): it *steps* once per decision
(predict with the commanded displacement since its last step, then update with the newest
fix accepted by the safety monitor since then, or predict only when none came: a USBL gap),
and every ``update_period_s`` (default: the decision period) while no decision is taken
(set-up, holds). One fix per decision period is what training sees, so the parameters mean the
same in training and here; a telemetry stream at 10 Hz is not 10 independent fixes (ArduSub
re-publishes its EKF between USBL updates, whose error is held), and feeding all of them would
make the filter overconfident and restart it on a held multipath jump after ``max_rejects``
samples. Per-decision process noise is scaled to the actual step interval ``dt``:
``step_std_m`` and ``heading_step_std_rad`` by ``sqrt(dt / T)``, ``step_std_frac`` by
``sqrt(T / dt)`` (so a whole decision's variance is the trained one). Between steps,
:meth:`VehicleEstimator.current` propagates the last step's estimate with the commanded
displacement since (the filter's ``predict``, not stored): the geofence and obstacle checks
run on it at every accepted fix.

The commanded motion is the horizontal velocity of every setpoint we sent, integrated over
the time it was in force (zero in a dry run, in set-up and in holds); the commanded heading
change is the setpoint's yaw minus the estimated heading while a motion command is in force
(zero for a stop).
"""

from __future__ import annotations

import math

import numpy as np

from jaxrov import estimator, grid
from jaxrov.estimator import (  # the codec lives with the estimator; re-exported here
    META_KEY,
    PARAM_BOUNDS,
    from_policy_meta,
    params_from_dict,
    params_to_dict,
)

#: Vehicle-side keys of the mission's ``estimator`` block (not filter parameters).
MISSION_KEYS = {"update_period_s", "passthrough", "comment"}
UPDATE_PERIOD_BOUNDS_S = (0.05, 10.0)


def mission_block(d, where: str) -> dict:
    """Validate a mission's ``estimator`` block; returns ``{"passthrough": bool, "params":
    dict (fields) or None, "update_period_s": float or None}``."""
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be an object of estimator parameters")
    rest = {k: v for k, v in d.items() if k not in MISSION_KEYS}
    unknown = sorted(set(rest) - set(PARAM_BOUNDS))
    if unknown:
        raise ValueError(
            f"{where}: unknown field(s) {unknown}; known: "
            f"{sorted(set(PARAM_BOUNDS) | MISSION_KEYS - {'comment'})}"
        )
    passthrough = d.get("passthrough", False)
    if not isinstance(passthrough, bool):
        raise ValueError(f"{where}.passthrough must be true or false, got {passthrough!r}")
    if passthrough and rest:
        raise ValueError(f"{where}: passthrough takes no filter parameters, got {sorted(rest)}")
    period = d.get("update_period_s")
    if period is not None:
        lo, hi = UPDATE_PERIOD_BOUNDS_S
        ok = not isinstance(period, bool) and isinstance(period, (int, float))
        if not (ok and math.isfinite(period) and lo <= period <= hi):
            raise ValueError(f"{where}.update_period_s must lie in [{lo}, {hi}] s, got {period!r}")
        period = float(period)
    params_from_dict(rest, where)  # validate now (at mission load)
    return {
        "passthrough": passthrough,
        "params": None if passthrough or not rest else rest,
        "update_period_s": period,
        "has_params": bool(rest),
    }


def resolve(policy_meta: dict, mission, choice: str = "auto") -> tuple:
    """``(params or None for passthrough, source, update_period_s)``.

    ``choice``: ``auto`` (policy meta, then mission, then passthrough), ``off``
    (passthrough), ``default`` (the estimator's default parameters, :mod:`jaxrov.estimator`).
    Raises ValueError for a bad meta or mission value."""
    block = getattr(mission, "estimator", None) or {}
    period = block.get("update_period_s") or mission.decision_period_s
    if choice == "off":
        return None, "passthrough (--estimator off)", period
    if choice == "default":
        return estimator.EstimatorParams(), "defaults (--estimator default)", period
    if choice != "auto":
        raise ValueError(f"--estimator must be auto, off or default, got {choice!r}")
    recorded = from_policy_meta(policy_meta)
    if recorded is not None:
        return recorded, "policy meta", period
    if block.get("passthrough"):
        return None, "passthrough (mission)", period
    if block.get("has_params"):
        return params_from_dict(block["params"], "mission estimator"), "mission", period
    return None, "passthrough (no estimator in the policy or the mission)", period


class VehicleEstimator:
    """The filter on the vehicle (see the module docstring). ``params`` None: passthrough."""

    def __init__(self, params: estimator.EstimatorParams | None, period_s: float, source=""):
        self.params = params
        self.passthrough = params is None
        self.period_s = float(period_s)
        self.source = source
        self.state: estimator.EstimatorState | None = None
        self._fix = None  # latest accepted (pos (2,), heading) as received (float64)
        # accepted fix not yet used by a filter step: (pos, heading, stamp, local time measured)
        self._pending = None
        self._t_last_step = None
        self._t_integrated = None
        self._disp = np.zeros(2)  # commanded displacement since the last step, m
        self._vel = np.zeros(2)  # commanded horizontal velocity now (m/s)
        self._cmd_heading: float | None = None  # yaw of the motion command in force
        self.last_gate = "none"  # accepted | rejected | restart | no-fix | passthrough
        self.last_fix_stamp_s: float | None = None
        self.last_fix_age_s: float | None = None  # age of the fix the last step fused, s
        self.steps = 0
        self.gate_counts = {"accepted": 0, "rejected": 0, "restart": 0, "no-fix": 0}

    @classmethod
    def for_mission(cls, policy_meta: dict, mission, choice: str = "auto") -> VehicleEstimator:
        """The estimator :func:`resolve` picks for this policy and mission."""
        params, source, period = resolve(policy_meta, mission, choice)
        return cls(params, period, source)

    def describe(self) -> dict:
        return {
            "mode": "passthrough" if self.passthrough else "kalman",
            "source": self.source,
            "params": None if self.passthrough else params_to_dict(self.params),
            "update_period_s": None if self.passthrough else self.period_s,
        }

    @property
    def ready(self) -> bool:
        return self._fix is not None

    # ---- inputs --------------------------------------------------------------------
    def command(self, t: float, vel_ne, heading_rad: float | None) -> None:
        """The horizontal velocity (and yaw, None for a stop) now in force, from ``t``."""
        self._integrate(t)
        v = np.asarray(vel_ne, np.float64)
        self._vel = v if np.all(np.isfinite(v)) else np.zeros(2)
        moving = float(np.hypot(*self._vel)) > 0.0
        self._cmd_heading = float(heading_rad) if moving and heading_rad is not None else None

    def fix(
        self, t: float, pos_ned, heading_rad: float, stamp_s: float, age_s: float = 0.0
    ) -> None:
        """A fix the safety monitor accepted (plausible: the jump check is in front), received
        at ``t`` and ``age_s`` old then (its time stamp against the vehicle's clock: a USBL
        fix describes the pose of its stamp, the acoustic latency before)."""
        p = np.asarray(pos_ned, np.float64)[:2].copy()
        self._fix = (p, float(heading_rad))
        self.last_fix_stamp_s = float(stamp_s)
        if self.passthrough:
            self.last_gate = "passthrough"
            return
        if self.state is None:
            self.state = estimator.init(p.astype(np.float32), np.float32(heading_rad), self.params)
            self._t_last_step = self._t_integrated = float(t)
            self._disp[:] = 0.0
            self.last_gate = "accepted"
            return
        self._pending = (p, float(heading_rad), float(stamp_s), float(t) - max(float(age_s), 0.0))

    # ---- the filter ------------------------------------------------------------------
    def _integrate(self, t: float) -> None:
        if self._t_integrated is not None and t > self._t_integrated:
            self._disp += self._vel * (t - self._t_integrated)
        self._t_integrated = float(t) if self._t_integrated is None else max(self._t_integrated, t)

    def _scaled(self, dt: float):
        p, T = self.params, self.period_s
        r = max(dt, 1e-6) / T
        return p._replace(
            step_std_m=np.float32(p.step_std_m * math.sqrt(r)),
            step_std_frac=np.float32(p.step_std_frac / math.sqrt(r)),
            heading_step_std_rad=np.float32(p.heading_step_std_rad * math.sqrt(r)),
        )

    def _predicted(self, t: float):
        self._integrate(t)
        s = self.state
        dt = float(t - self._t_last_step)
        if dt <= 1e-6:
            return s
        dh = 0.0
        if self._cmd_heading is not None:
            dh = float(grid.wrap_angle(self._cmd_heading - float(s.heading_rad)))
        return estimator.predict(
            s, self._disp.astype(np.float32), np.float32(dt), self._scaled(dt), np.float32(dh)
        )

    def due(self, t: float) -> bool:
        """A step is due on the timer (no decision for ``update_period_s``, 5 % early ok)."""
        return (
            not self.passthrough
            and self.state is not None
            and t - self._t_last_step >= 0.95 * self.period_s
        )

    def step(self, t: float) -> str:
        """One filter step now (predict, then update with the pending fix). Returns the gate
        result: accepted | rejected | restart | no-fix (passthrough: passthrough)."""
        if self.passthrough or self.state is None:
            return self.last_gate
        prior = self._predicted(t)
        p = self.params
        dt = np.float32(max(float(t - self._t_last_step), 1e-6))
        disp = self._disp.astype(np.float32)
        age = np.float32(0.0)
        if self._pending is None:
            z, zh, valid = prior.pos_ned, prior.heading_rad, False
        else:
            z, zh, _, t_measured = self._pending
            z, zh, valid = z.astype(np.float32), np.float32(zh), True
            age = np.float32(max(float(t) - t_measured, 0.0))  # the delayed update's age
        post = estimator.update(prior, z, zh, np.bool_(valid), p, age, disp, dt)
        self.last_fix_age_s = float(age) if valid else None
        if not valid:
            gate = "no-fix"
        else:
            # the filter's own gate (estimator.update): d^2 = |nu|^2 / (H P H' + R)
            _, nu, _, hph = estimator.delayed_innovation(prior, z, age, disp, dt)
            nu = np.asarray(nu, np.float64)
            d2 = float(nu @ nu) / max(float(hph + prior.fix_var), 1e-12)
            if d2 <= float(p.gate_chi2):
                gate = "accepted"
            elif int(post.rejects) == 0:
                gate = "restart"
            else:
                gate = "rejected"
        self.state = post
        self._pending = None
        self._t_last_step = float(t)
        self._disp[:] = 0.0
        self.last_gate = gate
        self.gate_counts[gate] += 1
        self.steps += 1
        return gate

    # ---- outputs -----------------------------------------------------------------------
    def current(self, t: float) -> tuple:
        """``(pos_ned (2,) float64, heading_rad, pos_std_m, heading_std_rad)`` now: the last
        step's estimate propagated with the commanded motion since (passthrough: the
        accepted fix itself, 1-sigma 0)."""
        if self._fix is None:
            raise RuntimeError("no accepted fix yet")
        if self.passthrough:
            p, h = self._fix
            return p.copy(), h, 0.0, 0.0
        pos, h, std, hstd = estimator.estimate(self._predicted(t), self.params)
        return np.asarray(pos, np.float64), float(h), float(std), float(hstd)

    def drift(self) -> tuple[np.ndarray, float] | None:
        """``(drift (2,) NED m/s, its 1-sigma per axis)``: the filter's drift-velocity
        estimate (the current, speed mismatch), which the safety shield adds to its
        kinematics (:func:`jaxrov.shield.drift_for`); None for passthrough (no filter, no
        estimate: the shield then plans in calm water)."""
        if self.passthrough or self.state is None:
            return None
        d = np.asarray(self.state.drift_ned_mps, np.float64).copy()
        return d, float(np.sqrt(self.state.p_vv))


__all__ = [
    "META_KEY",
    "PARAM_BOUNDS",
    "VehicleEstimator",
    "from_policy_meta",
    "mission_block",
    "params_from_dict",
    "params_to_dict",
    "resolve",
]
