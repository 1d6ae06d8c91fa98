"""The safety shield on the vehicle: an ``action_filter`` for
:class:`~jaxrov.deploy.loop.MissionRunner` (NumPy only, never JAX).

Before every command the policy's greedy action goes through
:func:`jaxrov.shield.filter_action` from the decision's pose estimate, with the settings the
policy was trained with (``policy.npz`` meta ``shield``) or :data:`VEHICLE_DEFAULT`
(k = 0 with the hold-pattern backup: the measured choice within the 0.5 ms budget, see the
README's "Safety shield" section; the guarantee holds at every k with the backup). The
filter returns

* the policy's action when it is safe;
* the nearest safe heading change when it is not (an *intervention*);
* ``None`` when no action is safe: the loop flies that step as a zero-velocity hold, and
  the filter says why on stderr. The simulation's least-unsafe fallback is never flown
  on the vehicle.

Every decision writes one ``shield`` record to the mission log (``policy_action``,
``action`` (the shield's; null = stop and hold), ``intervened``, ``any_safe``,
``shield_mask`` (the safe actions, (A,) bool; computed only when the proposal was unsafe,
null otherwise, to keep a safe decision at the proposal's subtree), ``margin_m``,
``compute_us``); :mod:`jaxrov.deploy.report` counts and plots them.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from jaxrov import shield

#: The vehicle's shield for a policy that recorded none: k = 0 + backup (NumPy p50 0.25 ms
#: for a safe proposal, 1.0 ms for an intervention at load ~17; k = 1: 0.49 ms / 40 ms).
VEHICLE_DEFAULT = shield.ShieldConfig(lookahead_steps=0)


class ShieldFilter:
    """``action_filter(decision) -> action index | None`` (see the module docstring).

    ``config``: the task rules the mission flies (``check_policy_compatible``);
    ``obstacles_ned`` (N, 2), ``radii_m`` (N,) the mission's (virtual) obstacles, true
    radii. ``margin_m`` overrides the shield's margin (grow it with the position
    estimate's uncertainty). ``log``/``clock``: where the ``shield`` records go (set them
    later with :meth:`bind`)."""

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
    ):
        if not isinstance(shield_cfg, shield.ShieldConfig):
            raise ValueError(f"shield_cfg must be a ShieldConfig, got {type(shield_cfg).__name__}")
        if margin_m is not None and not (np.isfinite(margin_m) and margin_m >= 0.0):
            raise ValueError(f"shield margin must be finite and >= 0 metres, got {margin_m!r}")
        self.config, self.shield_cfg = config, shield_cfg
        self.obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
        self.radii = np.asarray(radii_m, np.float32).reshape(-1)
        self.margin_m = margin_m
        self.log, self.clock = log, clock
        self.stderr = stderr
        self.decisions = self.interventions = self.no_safe = 0

    def bind(self, log, clock) -> ShieldFilter:
        self.log, self.clock = log, clock
        return self

    @property
    def margin(self) -> float:
        return self.shield_cfg.margin_m if self.margin_m is None else float(self.margin_m)

    def _say(self, text: str) -> None:
        print(text, file=self.stderr or sys.stderr, flush=True)

    def __call__(self, decision) -> int | None:
        t0 = time.perf_counter()
        self.decisions += 1
        if decision.pos_ned is None or decision.heading_rad is None:
            self._say("shield: the decision has no pose estimate: stop and hold")
            self._write(decision, None, False, False, None, t0)
            return None
        pos = np.asarray(decision.pos_ned, np.float32)[:2]
        args = (self.config, self.shield_cfg)
        geo = (pos, np.float32(decision.heading_rad), self.obstacles, self.radii)
        action, intervened, any_safe = shield.filter_action(
            *args, np.int64(decision.action), *geo, self.margin_m
        )
        mask = None
        if intervened or not any_safe:
            mask = shield.safe_mask(*args, *geo, self.margin_m)
        if not any_safe:
            self.no_safe += 1
            self._say(
                f"shield: no safe action from ({pos[0]:.2f}, {pos[1]:.2f}) m NED, heading "
                f"{np.degrees(decision.heading_rad):.0f} deg (margin {self.margin:.2f} m): "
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
            margin_m=self.margin,
            compute_us=(time.perf_counter() - t0) * 1e6,
        )


def make_filter(policy, config, mission, margin_m=None, shield_cfg=None) -> ShieldFilter:
    """The vehicle's shield for ``policy`` on ``mission``: ``shield_cfg``, else the
    policy's recorded settings (meta ``shield``), else :data:`VEHICLE_DEFAULT`."""
    cfg = shield_cfg
    if cfg is None:
        cfg = getattr(policy, "shield", None) or VEHICLE_DEFAULT
    return ShieldFilter(config, cfg, mission.obstacles, mission.radii, margin_m)
