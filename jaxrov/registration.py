"""The corridor task's ids, ``jaxrov/Corridor-v0`` and its density variants, in gymnax's and
Gymnasium's registries.

:mod:`jaxrov` (``__init__``) calls :func:`register_gymnax` / :func:`register_gymnasium` when
that library is imported, before or after jaxrov, without importing either (nor JAX) itself:
``import jaxrov`` stays light for the vehicle. ``gymnax.make(id, pool_size=..., pool_seed=...,
**CorridorConfig overrides)`` builds the :class:`jaxrov.env.CorridorEnv`;
``gymnasium.make(id, ...)`` the NumPy :class:`jaxrov.gymnasium_env.CorridorGymEnv`, and
``gymnasium.make_vec(id, num_envs)`` the JAX-backed
:class:`jaxrov.gymnasium_env.CorridorVectorEnv`.
"""

from __future__ import annotations

import functools

#: Layout-sampler candidates per obstacle for the dense variants: with the default 32 the
#: rejection sampler fails to place 20 obstacles in a few of the 16 384 reset-pool layouts
#: (6 here), which the env refuses rather than hand out; 64 places all of them.
DENSE_CANDIDATES = {20: 64}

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
    if n_obstacles in DENSE_CANDIDATES:
        overrides.setdefault("candidates_per_obstacle", DENSE_CANDIDATES[n_obstacles])
    config = CorridorConfig(n_obstacles=n_obstacles, **overrides)
    return CorridorEnv(config, pool_size=pool_size, pool_seed=pool_seed)


def register_gymnax() -> None:
    """Register :data:`ENV_IDS` with gymnax (idempotent)."""
    import gymnax

    for env_id, n in ENV_IDS.items():
        if env_id not in gymnax.registered_envs:
            gymnax.register(env_id, functools.partial(make_corridor, n_obstacles=n))


def register_gymnasium() -> None:
    """Register :data:`ENV_IDS` with Gymnasium (idempotent), by module path: nothing of
    jaxrov's Gymnasium code is imported until an id is made."""
    import gymnasium

    for env_id, n in ENV_IDS.items():
        if env_id in gymnasium.envs.registration.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="jaxrov.gymnasium_env:CorridorGymEnv",
            vector_entry_point="jaxrov.gymnasium_env:CorridorVectorEnv",
            kwargs={} if n == 10 else {"n_obstacles": n},
            # The env truncates at config.max_steps itself (a TimeLimit would double it).
            max_episode_steps=None,
        )


#: library -> what registers our ids in it, run once that library is imported.
REGISTER = {"gymnax": register_gymnax, "gymnasium": register_gymnasium}
