"""gymnax ids for the corridor task: ``jaxrov/Corridor-v0`` and its density variants.

:func:`register` adds them to gymnax's registry; :mod:`jaxrov` (``__init__``) calls it
when gymnax is imported, before or after jaxrov, without importing gymnax or JAX itself.
``gymnax.make(id, pool_size=..., pool_seed=..., **CorridorConfig overrides)`` builds the
:class:`jaxrov.env.CorridorEnv`.
"""

from __future__ import annotations

import functools

#: id -> obstacles per layout (the paper's 10 is ``Corridor-v0``).
ENV_IDS = {
    "jaxrov/Corridor-v0": 10,
    "jaxrov/Corridor-5-v0": 5,
    "jaxrov/Corridor-15-v0": 15,
    "jaxrov/Corridor-20-v0": 20,
}


def make_corridor(n_obstacles: int = 10, pool_size: int = 16384, pool_seed: int = 0, **overrides):
    """A :class:`jaxrov.env.CorridorEnv` with ``n_obstacles`` and other
    :class:`jaxrov.task.CorridorConfig` overrides (unknown names: ``ValueError``)."""
    import dataclasses

    from jaxrov.env import CorridorEnv
    from jaxrov.task import CorridorConfig

    fields = {f.name for f in dataclasses.fields(CorridorConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for the jaxrov corridor env; known: pool_size, "
            f"pool_seed, {', '.join(sorted(fields))}"
        )
    config = CorridorConfig(n_obstacles=n_obstacles, **overrides)
    return CorridorEnv(config, pool_size=pool_size, pool_seed=pool_seed)


def register() -> None:
    """Register :data:`ENV_IDS` with gymnax (idempotent)."""
    import gymnax

    for env_id, n in ENV_IDS.items():
        if env_id not in gymnax.registered_envs:
            gymnax.register(env_id, functools.partial(make_corridor, n_obstacles=n))
