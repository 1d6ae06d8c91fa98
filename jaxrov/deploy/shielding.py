"""The safety shield on the vehicle: an ``action_filter`` for
:class:`~jaxrov.deploy.loop.MissionRunner` (NumPy only, never JAX).

Before every command the policy's greedy action goes through
:func:`jaxrov.shield.filter_action` from the decision's pose estimate, with the settings the
policy was trained with (``policy.npz`` meta ``shield``) or :data:`VEHICLE_DEFAULT`
(k = 0 with the hold-pattern backup: the measured choice within the 0.5 ms budget, see the
docs/shield.md; the guarantee holds at every k with the backup). The
filter returns

* the policy's action when it is safe;
* the nearest safe heading change when it is not (an *intervention*);
* ``None`` when no action is safe: the loop flies that step as a zero-velocity hold, and
  the filter says why on stderr. The simulation's least-unsafe fallback is never flown
  on the vehicle.

**The margin** is the one rule of :func:`jaxrov.shield.margin_for`, as in training and
evaluation: ``base + kappa * pos_std_m + speed * latency``, ``base`` the shield's margin
(or ``--shield-margin``), ``kappa`` its ``uncertainty_gain``, ``pos_std_m`` the decision's
estimate sigma (:mod:`jaxrov.deploy.estimate`; 0 in passthrough), and ``latency`` the
seconds between the estimate and the command: the estimate's age (passthrough: since the
fix arrived; the filter's estimate is propagated to the decision) plus the decision's own
compute time (observation + policy, then this filter's), flown at the mission's speed.

**The drift.** With a state estimator the decision carries its drift-velocity estimate
(``drift_ned_mps``, the current as the filter sees it, and its sigma ``drift_std_mps``); the
shield's kinematics add it to every step, shrunk by its uncertainty
(:func:`jaxrov.shield.drift_for`, as in the randomised simulation); in passthrough there is
none and the shield plans in calm water. A drift that is not a finite pair of numbers, or a
sigma that is not a finite number >= 0, stops and holds, like a bad position sigma.

Every decision writes one ``shield`` record to the mission log (``policy_action``,
``action`` (the shield's; null = stop and hold), ``intervened``, ``any_safe``,
``shield_mask`` (the safe actions, (A,) bool; logged only when the proposal was unsafe,
null otherwise, to keep the log small), ``margin_m`` (the
margin used), ``base_margin_m``, ``pos_std_m``, ``drift_ned_mps`` (the drift planned with,
after the shrinking; null in calm water), ``latency_s``, ``compute_us``);
:mod:`jaxrov.deploy.report` counts and plots them.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from jaxrov import shield

#: The vehicle's shield for a policy that recorded none: k = 0 + backup, 12 straight steps
#: (the whole tree every decision: p50 0.37 ms for a safe proposal, an intervention or none
#: safe alike, p99 0.58-0.66 ms, load ~1; k = 1: 0.77 ms).
VEHICLE_DEFAULT = shield.ShieldConfig(lookahead_steps=0)


def planning_drift(decision) -> tuple:
    """``(drift, why)``: the decision's drift estimate as the shield and the viability filter
    plan with it (:func:`jaxrov.shield.drift_for`, shrunk by its sigma; None in passthrough),
    or ``(None, reason)`` when the drift is not a finite NED pair or its sigma not a finite
    number >= 0 (the caller stops and holds, or plans nothing)."""
    drift = getattr(decision, "drift_ned_mps", None)
    if drift is None:
        return None, None
    drift = np.asarray(drift, np.float64).reshape(-1)
    drift_std = float(getattr(decision, "drift_std_mps", 0.0) or 0.0)
    if drift.shape != (2,) or not np.all(np.isfinite(drift)):
        return None, "the estimate's drift is not a finite NED pair"
    if not (np.isfinite(drift_std) and drift_std >= 0.0):
        return None, "the drift's sigma is not a finite number >= 0"
    return shield.drift_for(drift.astype(np.float32), np.float32(drift_std)), None


class ShieldFilter:
    """``action_filter(decision) -> action index | None`` (see the module docstring).

    ``config``: the task rules the mission flies (``check_policy_compatible``);
    ``obstacles_ned`` (N, 2), ``radii_m`` (N,) the mission's (virtual) obstacles, true
    radii. ``margin_m`` overrides the shield's base margin; ``speed_mps`` the mission's
    speed (the latency term of the margin; 0 leaves it out). ``log``/``clock``: where the
    ``shield`` records go (set them later with :meth:`bind`)."""

    def __init__(
        self,
        config,
        shield_cfg: shield.ShieldConfig,
        obstacles_ned,
        radii_m,
        margin_m: float | None = None,
        log=None,
        clock=None,
        stderr=None,
        speed_mps: float = 0.0,
    ):
        if not isinstance(shield_cfg, shield.ShieldConfig):
            raise ValueError(f"shield_cfg must be a ShieldConfig, got {type(shield_cfg).__name__}")
        if margin_m is not None and not (np.isfinite(margin_m) and margin_m >= 0.0):
            raise ValueError(f"shield margin must be finite and >= 0 metres, got {margin_m!r}")
        self.config, self.shield_cfg = config, shield_cfg
        self.obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
        self.radii = np.asarray(radii_m, np.float32).reshape(-1)
        if not (np.isfinite(speed_mps) and speed_mps >= 0.0):
            raise ValueError(f"speed_mps must be finite and >= 0, got {speed_mps!r}")
        self.margin_m = margin_m
        self.speed_mps = float(speed_mps)
        self.last_margin = self.margin
        self.last_latency = None  # seconds, of the latest decision (None before the first)
        self.last_drift = None  # NED m/s, the drift the latest decision was planned with
        self.log, self.clock = log, clock
        self.stderr = stderr
        self.decisions = self.interventions = self.no_safe = 0

    def bind(self, log, clock) -> ShieldFilter:
        self.log, self.clock = log, clock
        return self

    @property
    def margin(self) -> float:
        """The base margin, metres (before the estimate's sigma and the latency)."""
        return self.shield_cfg.margin_m if self.margin_m is None else float(self.margin_m)

    def margin_for(self, decision, elapsed_s: float = 0.0) -> tuple[float, float]:
        """``(margin_m, latency_s)`` for ``decision``: :func:`jaxrov.shield.margin_for` with
        the decision's sigma and ``latency_s = estimate age + its compute time +
        elapsed_s`` (this filter's own time so far) at the mission's speed."""
        std = float(getattr(decision, "pos_std_m", 0.0) or 0.0)
        latency = (
            float(getattr(decision, "estimate_age_s", 0.0) or 0.0)
            + float(decision.compute_us) * 1e-6
            + float(elapsed_s)
        )
        if not (np.isfinite(std) and std >= 0.0 and np.isfinite(latency) and latency >= 0.0):
            return float("nan"), latency
        m = shield.margin_for(self.shield_cfg, std, self.speed_mps * latency, self.margin)
        return float(m), latency

    def _say(self, text: str) -> None:
        print(text, file=self.stderr or sys.stderr, flush=True)

    def __call__(self, decision) -> int | None:
        t0 = time.perf_counter()
        self.decisions += 1
        self.last_drift = None
        if decision.pos_ned is None or decision.heading_rad is None:
            self._say("shield: the decision has no pose estimate: stop and hold")
            self._write(decision, None, False, False, None, t0)
            return None
        margin, self.last_latency = self.margin_for(decision, time.perf_counter() - t0)
        self.last_margin = margin
        if not np.isfinite(margin):
            self._say("shield: the estimate's sigma or age is not a finite number: stop and hold")
            self._write(decision, None, False, False, None, t0)
            return None
        drift, why = planning_drift(decision)
        if why is not None:
            self._say(f"shield: {why}: stop and hold")
            self._write(decision, None, False, False, None, t0)
            return None
        self.last_drift = drift
        pos = np.asarray(decision.pos_ned, np.float32)[:2]
        args = (self.config, self.shield_cfg)
        known = getattr(decision, "known_obstacles", None)  # a sonar's map, else the mission's
        centres, radii = (self.obstacles, self.radii) if known is None else known
        geo = (pos, np.float32(decision.heading_rad), centres, radii)
        # The whole tree every time: the same latency for a safe proposal and an unsafe one
        # (a subtree first is cheaper when safe, but an intervention then builds both).
        action, intervened, any_safe, mask = shield.filter_action(
            *args,
            np.int64(decision.action),
            *geo,
            margin,
            drift,
            return_mask=True,
            subtree_first=False,
        )
        if not (intervened or not any_safe):
            mask = None  # logged only when the proposal was unsafe (module docstring)
        if not any_safe:
            self.no_safe += 1
            self._say(
                f"shield: no safe action from ({pos[0]:.2f}, {pos[1]:.2f}) m NED, heading "
                f"{np.degrees(decision.heading_rad):.0f} deg (margin {margin:.2f} m): "
                "stop and hold"
            )
            self._write(decision, None, bool(intervened), False, mask, t0)
            return None
        if intervened:
            self.interventions += 1
        self._write(decision, int(action), bool(intervened), True, mask, t0)
        return int(action)

    def _write(self, d, action, intervened, any_safe, mask, t0) -> None:
        if self.log is None:
            return
        self.log.write(
            "shield",
            self.clock.now() if self.clock is not None else 0.0,
            index=self.decisions,
            pos_ned=None if d.pos_ned is None else np.asarray(d.pos_ned)[:2],
            policy_action=int(d.action),
            action=action,
            intervened=bool(intervened),
            any_safe=bool(any_safe),
            shield_mask=None if mask is None else np.asarray(mask, bool).tolist(),
            margin_m=self.last_margin,
            base_margin_m=self.margin,
            pos_std_m=float(getattr(d, "pos_std_m", 0.0) or 0.0),
            drift_ned_mps=self.last_drift,  # the log writes arrays as lists
            latency_s=self.last_latency,
            compute_us=(time.perf_counter() - t0) * 1e6,
        )


def make_filter(policy, config, mission, margin_m=None, shield_cfg=None) -> ShieldFilter:
    """The vehicle's shield for ``policy`` on ``mission``: ``shield_cfg``, else the
    policy's recorded settings (meta ``shield``), else :data:`VEHICLE_DEFAULT`."""
    cfg = shield_cfg
    if cfg is None:
        cfg = getattr(policy, "shield", None) or VEHICLE_DEFAULT
    return ShieldFilter(
        config, cfg, mission.obstacles, mission.radii, margin_m, speed_mps=mission.speed_mps
    )
