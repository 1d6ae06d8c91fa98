"""The PPO update's device mesh: its layout, its collectives and the sharded chunk.

A run on ``D`` devices is laid out on a 2-D mesh ``(NET_AXIS, ENV_SHARD_AXIS)``:
``parallel="envs"`` has one network group and ``D`` environment shards; ``parallel=
"networks"`` has two network groups (0 actor, 1 critic) of ``D / 2`` environment shards
each (see :meth:`jaxrov.ppo.PPOConfig.device_split`). :class:`DeviceLayout` gives the
collectives the update uses (``pmean`` over the environment shards, a per-shard key, a
network group's slice of a stacked tree); on one device they are the identity, so the
update is one program whatever the layout. :func:`shard_run` jits a chunk function under
``jax.shard_map`` with the environments split and everything else replicated. How many
devices a run uses is the run's choice (:mod:`jaxrov.devices`); this is the learner's side.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

ENV_SHARD_AXIS = "env_shards"  # environments split across devices
NET_AXIS = "networks"  # with parallel "networks": 0 actor, 1 critic
MEMBER_AXIS = "members"  # the state's leading (seed) axis split across device groups


@dataclasses.dataclass(frozen=True)
class DeviceLayout:
    """``n_net`` network groups x ``n_shard`` environment shards. The methods are the
    collectives of the update; they are valid inside :func:`shard_run`'s program."""

    n_net: int = 1
    n_shard: int = 1
    n_member: int = 1  # groups of devices, each with its share of the seeds (no collective)

    def pmean(self, x):
        """Mean over the environment shards."""
        return jax.lax.pmean(x, ENV_SHARD_AXIS) if self.n_shard > 1 else x

    def psum_networks(self, x):
        """Sum over the network groups (identity with one group)."""
        return jax.lax.psum(x, NET_AXIS) if self.n_net > 1 else x

    def shard_key(self, key):
        """A key per environment shard; the network groups roll out the same shard alike."""
        if self.n_shard == 1:
            return key
        return jax.random.fold_in(key, jax.lax.axis_index(ENV_SHARD_AXIS))

    def is_actor_group(self):
        """Whether this device steps the actor (network group 0)."""
        return jax.lax.axis_index(NET_AXIS) == 0

    def stacked_part(self, tree):
        """This network group's slice of a stacked tree (scalars, e.g. Adam's count, are
        shared); identity without a network split."""
        if self.n_net == 1:
            return tree
        g = jax.lax.axis_index(NET_AXIS)
        return jax.tree_util.tree_map(lambda x: x[g] if x.ndim else x, tree)

    def gather_parts(self, tree):
        """The inverse of :meth:`stacked_part`: both groups' slices, stacked, on each."""
        if self.n_net == 1:
            return tree
        return jax.tree_util.tree_map(
            lambda x: jax.lax.all_gather(x, NET_AXIS) if x.ndim else x, tree
        )


def layout_errors(config, num_devices: int, split: bool = True) -> list[str]:
    """What keeps ``config`` (a :class:`jaxrov.ppo.PPOConfig`) from being laid out on
    ``num_devices`` devices: seeds per group of devices, an even split for parallel
    "networks", and (with ``split``, once every other value is sane) environments and
    minibatches per device. One message each; empty when it fits."""

    def _is_int(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    errors = []
    ms = config.member_shards
    per_group = num_devices // ms if _is_int(ms) and ms > 0 else num_devices
    if _is_int(ms) and ms > 0 and _is_int(config.num_seeds) and config.num_seeds % ms:
        errors.append(
            f"num_seeds {config.num_seeds} is not divisible by member_shards {ms} (each "
            "group of devices runs the same number of seeds)"
        )
    elif _is_int(ms) and ms > 0 and num_devices % ms:
        errors.append(
            f"member_shards {ms} does not divide the {num_devices} device(s) (each "
            "group of seeds gets the same number of devices)"
        )
    if config.parallel not in ("envs", "networks"):
        errors.append(f"parallel must be 'envs' or 'networks', got {config.parallel!r}")
    elif config.parallel == "networks" and per_group > 1 and per_group % 2:
        errors.append(
            f"parallel 'networks' needs an even number of devices (the actor on "
            f"one half, the critic on the other), got {per_group}"
            + (" per group of seeds" if per_group != num_devices else "")
        )
    if split and not errors:
        _, shards = config.device_split(num_devices)
        if config.num_envs % shards:
            errors.append(
                f"num_envs {config.num_envs} is not divisible by the {shards} "
                "devices it is split across"
                + (
                    " (parallel 'networks' splits them within each half of the devices)"
                    if shards != per_group
                    else ""
                )
            )
        elif (config.batch_size // shards) % config.num_minibatches:
            errors.append(
                f"the batch num_envs * num_steps = {config.num_envs} * {config.num_steps} = "
                f"{config.batch_size}"
                + (f" ({config.batch_size // shards} per device)" if shards > 1 else "")
                + f" is not divisible by num_minibatches = {config.num_minibatches}"
            )
    return errors


def shard_run(
    chunk: Callable, devices: Sequence, layout: DeviceLayout
) -> tuple[Callable, Callable]:
    """``chunk(state, num_updates) -> (state, metrics)`` jitted for ``devices``.

    Returns ``(run_chunk, place)``: ``run_chunk(state, num_updates)`` (``num_updates``
    static) and ``place(state)``, which puts a state (e.g. restored from a checkpoint)
    where ``run_chunk`` expects it. With several devices the state's ``env_state`` and
    ``obs`` (axis 1, after the seed axis) are split across the environment shards and the
    rest is replicated; metrics come back replicated. With ``layout.n_member`` > 1 the
    mesh gets a third axis (:data:`MEMBER_AXIS`, outermost, so that on several processes a
    group is one process's devices when the counts allow) and every leaf's leading (seed)
    axis is split across it, metrics' too (``(updates, seeds)``); the update's collectives
    name only the other two axes, so each group trains its own seeds."""
    devices = list(devices)
    if len(devices) == 1:
        run_chunk = jax.jit(chunk, static_argnums=1)

        def place(ts):
            # Uncommitted arrays, as init returns: a restored (device-committed) state would
            # otherwise miss run_chunk's compilation cache and compile it again.
            return jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), ts)

        return run_chunk, place

    mesh = jax.sharding.Mesh(
        np.asarray(devices).reshape(layout.n_member, layout.n_net, layout.n_shard),
        (MEMBER_AXIS, NET_AXIS, ENV_SHARD_AXIS),
    )
    P = jax.sharding.PartitionSpec
    member = MEMBER_AXIS if layout.n_member > 1 else None  # None: replicated, as before

    def specs(ts):
        lead = jax.tree_util.tree_map(lambda x: P(member) if member and x.ndim else P(), ts)
        return lead.replace(
            env_state=jax.tree_util.tree_map(lambda _: P(member, ENV_SHARD_AXIS), ts.env_state),
            obs=P(member, ENV_SHARD_AXIS),
        )

    def place(ts):
        return jax.tree_util.tree_map(
            lambda x, s: jax.device_put(x, jax.sharding.NamedSharding(mesh, s)), ts, specs(ts)
        )

    @functools.partial(jax.jit, static_argnums=1)
    def run_chunk(ts, num_updates):
        f = jax.shard_map(
            lambda s: chunk(s, num_updates),
            mesh=mesh,
            in_specs=(specs(ts),),
            out_specs=(specs(ts), P(None, member)),
            check_vma=False,
        )
        return f(ts)

    return run_chunk, place
