"""The traced hyperparameters of PPO (as rejax does): values of the program, not constants.

:data:`HPARAM_FIELDS` (learning rate, clip, coefficients, gamma, lambda, gradient-norm bound)
are leaves of :class:`jaxrov.ppo.TrainState`, so ``init(key, HParams.create(config, points))``
trains a grid of G points x ``num_seeds`` seeds in one compiled program (:mod:`jaxrov.sweep`);
:func:`grid_configs` checks each point before JAX starts. ``config`` is a
:class:`jaxrov.ppo.PPOConfig` (any frozen dataclass with these fields and ``validate``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import struct

#: The PPOConfig fields that are values of the compiled program (float32 leaves of
#: ``TrainState.hparams``). Every other field changes shapes or control flow and is compiled
#: in; gradient clipping is compiled in when ``config.max_grad_norm > 0``, and a member with
#: ``max_grad_norm`` 0 is then left unclipped.
HPARAM_FIELDS = ("lr", "clip_eps", "ent_coef", "vf_coef", "gamma", "gae_lambda", "max_grad_norm")


@struct.dataclass
class HParams:
    """The traced hyperparameters of one run (leaves ``()``) or of G grid points (``(G,)``)."""

    lr: jax.Array  # the base learning rate (annealed linearly to 0 when anneal_lr)
    clip_eps: jax.Array
    ent_coef: jax.Array
    vf_coef: jax.Array
    gamma: jax.Array
    gae_lambda: jax.Array
    max_grad_norm: jax.Array

    @classmethod
    def create(cls, config, points: Sequence[dict] | None = None) -> HParams:
        """``config``'s values, or one grid point per dict of ``points`` (leaves ``(G,)``),
        each overriding ``config``'s values (checked by :func:`grid_configs`)."""
        if points is None:
            return cls(**{n: jnp.float32(getattr(config, n)) for n in HPARAM_FIELDS})
        rows = grid_configs(config, points)
        return cls(**{n: jnp.asarray([getattr(c, n) for c in rows], jnp.float32)
                      for n in HPARAM_FIELDS})  # fmt: skip


def grid_configs(config, points: Sequence[dict]) -> list:
    """``config`` at each grid point, validated; ``ValueError`` for a field that is not in
    :data:`HPARAM_FIELDS` or a bad value. Pure Python (runs before JAX starts)."""
    rows = []
    for i, pt in enumerate(points):
        bad = sorted(set(pt) - set(HPARAM_FIELDS))
        if bad:
            raise ValueError(
                f"grid point {i}: {bad} cannot vary within one program (compiled in: they change "
                f"shapes or control flow; run one job per value); sweepable: {list(HPARAM_FIELDS)}"
            )
        if pt.get("max_grad_norm", 0) > 0 and not config.max_grad_norm > 0:
            raise ValueError(
                f"grid point {i}: max_grad_norm {pt['max_grad_norm']} > 0 needs gradient "
                "clipping compiled in: give the configuration a max_grad_norm > 0"
            )
        try:
            rows.append(dataclasses.replace(config, **pt).validate())
        except ValueError as e:
            raise ValueError(f"grid point {i} {pt}: {e}") from None
    return rows
