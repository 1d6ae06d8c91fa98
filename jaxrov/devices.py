"""How many XLA:CPU devices a training run uses: the run loop's side of the devices.

:func:`auto_cpu_devices` picks the count for a configuration (``--cpu-devices auto``),
:func:`use_cpu_devices` asks JAX for it before its first computation, :func:`device_note`
says in words how a run uses them. The update's mesh and collectives are :mod:`jaxrov.mesh`.
"""

from __future__ import annotations

import os

import jax


def auto_cpu_devices(config, cores: int | None = None) -> int:
    """How many XLA:CPU devices (one thread each) a run of ``config`` (a
    :class:`jaxrov.ppo.PPOConfig`) on a ``cores``-core CPU should use: 2 for parallel
    "networks" (one per network), else the most devices up to one per core that the
    environments divide into. XLA:CPU gains little from its own threads on these small
    programs (see docs/training.md), so a device per core is how a CPU run
    uses its cores."""
    cores = cores or os.cpu_count() or 1
    if config.parallel == "networks":
        return 2 if cores >= 2 else 1
    for d in range(cores, 0, -1):
        try:
            config.validate(d)
            return d
        except ValueError:
            continue
    return 1


def use_cpu_devices(n: int) -> int:
    """Ask JAX for ``n`` CPU devices. Only possible before JAX starts its backends (the
    first computation); afterwards the devices it has are kept. Returns the CPU device
    count JAX has (``n`` when it could be set)."""
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # backends already initialised (e.g. called from a notebook)
        pass
    return len(jax.devices("cpu"))


def device_note(config, n: int) -> str:
    """How a run of ``config`` uses ``n`` devices, in words (for logs and benchmarks)."""
    nets, shards = config.device_split(n)
    if nets == 1:
        return f"{n} device(s)" + (" (environments split)" if n > 1 else "")
    split = f", environments split {shards} ways" if shards > 1 else ""
    return f"{n} devices (actor | critic{split})"
