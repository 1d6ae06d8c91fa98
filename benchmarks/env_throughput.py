"""Env-steps per second: the batched JAX corridor env vs a plain single-env NumPy loop.

Both run the same rules (:mod:`jaxrov.task`) on the default (paper) configuration with
uniform random actions, the full 84-dim observation and auto-reset:

* **JAX**: ``--num-envs`` environments under ``jax.vmap(env.step)``, ``--steps`` steps in
  one jitted ``lax.scan``; finished episodes are reset from the env's pre-sampled pool.
  Every observation is folded into a checksum so XLA cannot drop its computation.
  Compilation is timed separately and excluded; the figure is the best of ``--repeats``.
* **NumPy**: one :class:`jaxrov.numpy_env.NumpyCorridorEnv` stepped in a Python loop for
  ``--numpy-steps`` steps, what a Gymnasium-style implementation costs. Measured twice:
  auto-reset by ``reset()`` (a fresh layout from the NumPy rejection sampler) and by
  ``reset(layout)`` from pre-sampled layouts (the JAX env's trick, for a like-for-like
  reset cost). The ratio is reported against both.

Usage::

    python benchmarks/env_throughput.py                  # 2048 envs x 200 steps
    python benchmarks/env_throughput.py --num-envs 4096 --steps 100 --numpy-steps 5000
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--num-envs",
        type=_positive_int,
        default=2048,
        help="parallel JAX environments (default 2048)",
    )
    p.add_argument(
        "--steps",
        type=_positive_int,
        default=200,
        help="steps per jitted lax.scan rollout (default 200)",
    )
    p.add_argument(
        "--repeats",
        type=_positive_int,
        default=5,
        help="timed JAX rollouts; the best is reported (default 5)",
    )
    p.add_argument(
        "--numpy-steps",
        type=_positive_int,
        default=5000,
        help="steps of the single-env NumPy loop (default 5000)",
    )
    p.add_argument(
        "--pool-size",
        type=_positive_int,
        default=16384,
        help="JAX env reset-pool size (default 16384, the env's default)",
    )
    p.add_argument(
        "--devices",
        type=_positive_int,
        default=None,
        help="host (CPU) devices to split the JAX batch across, one thread each "
        "(default: the CPU count; 1 = a single XLA:CPU device, which runs one thread)",
    )
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.devices is None:
        args.devices = os.cpu_count() or 1
    if args.num_envs % args.devices:
        p.error(f"--num-envs {args.num_envs} must be divisible by --devices {args.devices}")
    return args


def _set_host_devices(n: int) -> None:
    """XLA:CPU runs one program on one thread; n host devices run n shards in parallel.
    Must happen before JAX initialises its backend."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def bench_jax(
    num_envs: int, steps: int, repeats: int, pool_size: int, seed: int, devices: int = 1
) -> dict:
    _set_host_devices(devices)
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from jaxrov.env import CorridorEnv

    env = CorridorEnv(pool_size=pool_size, pool_seed=seed)
    t0 = time.perf_counter()
    params = env.default_params
    jax.block_until_ready(params.reset_pool.obs)
    pool_s = time.perf_counter() - t0
    n_act = env.action_space(params).n
    vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    devs = jax.devices()[:devices]
    if len(devs) < devices:
        raise RuntimeError(f"asked for {devices} devices, JAX sees {len(jax.devices())}")
    local_envs = num_envs // devices

    def rollout(key, state, params):
        # Each device steps its own share of the environments with its own keys.
        key = jax.random.fold_in(key, jax.lax.axis_index("d"))

        def body(carry, k):
            state, checksum, episodes = carry
            k_a, k_s = jax.random.split(k)
            action = jax.random.randint(k_a, (local_envs,), 0, n_act)
            obs, state, reward, terminated, truncated, _ = vstep(
                jax.random.split(k_s, local_envs), state, action, params
            )
            done = terminated | truncated
            # Consume the observation so its computation is not dead code.
            return (state, checksum + obs.sum() + reward.sum(), episodes + done.sum()), None

        init = (state, jax.numpy.float32(0.0), jax.numpy.int32(0))
        (state, checksum, episodes), _ = jax.lax.scan(body, init, jax.random.split(key, steps))
        return state, jax.lax.psum(checksum, "d"), jax.lax.psum(episodes, "d")

    mesh = Mesh(np.asarray(devs), ("d",))
    batch, rep = PartitionSpec("d"), PartitionSpec()
    sharded = jax.shard_map(
        rollout, mesh=mesh, in_specs=(rep, batch, rep), out_specs=(batch, rep, rep), check_vma=False
    )
    key = jax.random.PRNGKey(seed)
    k_reset, k_run = jax.random.split(key)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
        jax.random.split(k_reset, num_envs), params
    )
    state = jax.device_put(state, NamedSharding(mesh, batch))
    rollout = sharded
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(k_run, state, params).compile()
    compile_s = time.perf_counter() - t0
    times, cpu_times, episodes = [], [], 0
    for i in range(repeats):
        k = jax.random.fold_in(k_run, i)
        t0, c0 = time.perf_counter(), time.process_time()
        state, checksum, eps = compiled(k, state, params)
        jax.block_until_ready((state, checksum))
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
        episodes += int(eps)
        if not np.isfinite(float(checksum)):
            raise RuntimeError("non-finite observation or reward in the JAX rollout")
    best = min(times)
    return {
        "steps_per_s": num_envs * steps / best,
        "steps_per_cpu_s": num_envs * steps / min(cpu_times),
        "best_s": best,
        "median_s": float(np.median(times)),
        "compile_s": compile_s,
        "pool_s": pool_s,
        "episodes": episodes,
        "env_steps": num_envs * steps * repeats,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in devs],
        "jax_version": jax.__version__,
    }


def bench_numpy(numpy_steps: int, seed: int, pooled: bool) -> dict:
    from jaxrov.numpy_env import NumpyCorridorEnv, sample_layout

    env = NumpyCorridorEnv(seed=seed)
    rng = np.random.default_rng(seed + 1)
    pool = [sample_layout(rng, env.config) for _ in range(256)] if pooled else None
    actions = rng.integers(0, env.num_actions, size=numpy_steps)
    env.reset(pool[0] if pooled else None)
    episodes = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(numpy_steps):
        _, _, terminated, truncated, _ = env.step(int(actions[i]))
        if terminated or truncated:
            episodes += 1
            env.reset(pool[episodes % len(pool)] if pooled else None)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "steps_per_s": numpy_steps / dt,
        "steps_per_cpu_s": numpy_steps / cpu,
        "seconds": dt,
        "episodes": episodes,
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    print(
        "machine: "
        f"{os.cpu_count()} CPU cores ({platform.processor() or platform.machine()}), "
        f"{platform.system()} {platform.release()}, Python {sys.version.split()[0]}, "
        f"NumPy {np.__version__}"
    )
    jx = bench_jax(args.num_envs, args.steps, args.repeats, args.pool_size, args.seed, args.devices)
    print(f"jax: {jx['jax_version']}, backend {jx['backend']}, devices {jx['devices']}")
    print(
        f"JAX batched env: {args.num_envs} envs x {args.steps} steps (lax.scan), "
        f"best of {args.repeats}: {jx['best_s'] * 1e3:.1f} ms "
        f"(median {jx['median_s'] * 1e3:.1f} ms) -> {jx['steps_per_s'] / 1e6:.2f}M env-steps/s "
        f"wall-clock ({jx['steps_per_cpu_s'] / 1e6:.2f}M per CPU-second of this process)"
    )
    print(
        f"  compile {jx['compile_s']:.2f} s (excluded); reset pool of {args.pool_size} "
        f"layouts built in {jx['pool_s']:.2f} s (excluded); {jx['episodes']} episodes "
        f"finished in {jx['env_steps']} env-steps"
    )
    ratios, cpu_ratios = [], []
    for pooled, label in (
        (False, "reset() samples a fresh layout"),
        (True, "reset(layout) from pre-sampled layouts"),
    ):
        npy = bench_numpy(args.numpy_steps, args.seed, pooled)
        ratio = jx["steps_per_s"] / npy["steps_per_s"]
        cpu_ratio = jx["steps_per_cpu_s"] / npy["steps_per_cpu_s"]
        ratios.append(ratio)
        cpu_ratios.append(cpu_ratio)
        print(
            f"NumPy single env, {label}: {args.numpy_steps} steps in {npy['seconds']:.2f} s "
            f"({npy['episodes']} episodes) -> {npy['steps_per_s']:.0f} env-steps/s wall-clock "
            f"({npy['steps_per_cpu_s']:.0f} per CPU-second); "
            f"JAX/NumPy = {ratio:.0f}x wall-clock, {cpu_ratio:.0f}x per CPU-second"
        )
    print(
        f"summary: JAX {jx['steps_per_s'] / 1e6:.2f}M env-steps/s, "
        f"{min(ratios):.0f}x-{max(ratios):.0f}x the single-env NumPy loop wall-clock; "
        f"per CPU-second {jx['steps_per_cpu_s'] / 1e6:.2f}M, "
        f"{min(cpu_ratios):.0f}x-{max(cpu_ratios):.0f}x"
    )
    print(
        "note: wall-clock figures are the headline; on a machine shared with other work they "
        "understate an idle machine (check the load average); CPU-second figures count all "
        "threads of this process"
    )
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (1 min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
