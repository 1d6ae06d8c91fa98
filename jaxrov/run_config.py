"""The run around the algorithm: checkpoints, the reset pool, held-out evaluation, the world.

:class:`RunConfig` is a :class:`jaxrov.ppo.PPOConfig` (the algorithm, its batch shape, seeds
and device split: what :func:`jaxrov.ppo.make_train` reads) with the fields only the run
loop (:mod:`jaxrov.train`) reads. One flat record, so a preset, a ``--flag`` and a saved
``config.json`` name every field the same way; :mod:`jaxrov.presets` holds the named ones.
"""

from __future__ import annotations

import dataclasses

from jaxrov.ppo import PPOConfig

#: The training worlds: ``none`` (the environment config's own world) or ``robust`` (the
#: randomised harbour of :func:`jaxrov.disturbance.training_params`, observed through the
#: Kalman estimate; built by :func:`jaxrov.train.make_env`).
DISTURBANCES = ("none", "robust")


def _is_nonneg_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


@dataclasses.dataclass(frozen=True)
class RunConfig(PPOConfig):
    """A training run: :class:`~jaxrov.ppo.PPOConfig` plus checkpoints, pool, evaluation and
    world."""

    checkpoint_every: int = 5  # chunks between checkpoints (0: only at the end)
    keep_checkpoints: int = 3
    pool_size: int = 16384  # auto-reset pool of pre-sampled layouts (see jaxrov.env)
    eval_layouts: int = 1000
    eval_seed: int = 10_000  # held-out layouts: EVAL_STREAM, and distinct from `seed`
    # the training world, one of DISTURBANCES
    disturbance: str = "none"

    def errors(self, num_devices: int = 1) -> list[str]:
        errors = super().errors(num_devices)
        for name in ("keep_checkpoints", "eval_layouts"):
            v = getattr(self, name)
            if not (_is_nonneg_int(v) and v > 0):
                errors.append(f"{name} must be a positive integer, got {v!r}")
        for name in ("checkpoint_every", "pool_size"):
            if not _is_nonneg_int(getattr(self, name)):
                errors.append(f"{name} must be a non-negative integer, got {getattr(self, name)!r}")
        if self.disturbance not in DISTURBANCES:
            errors.append(f"disturbance must be 'none' or 'robust', got {self.disturbance!r}")
        return errors
