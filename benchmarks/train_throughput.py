"""Training throughput of jaxrov.ppo: env-steps/s of whole PPO updates (rollout + GAE +
epochs x minibatches), for the default and the paper preset; compilation timed apart.

    python benchmarks/train_throughput.py                # both presets
    python benchmarks/train_throughput.py --preset paper --updates 40 --cpu-devices 2
    python benchmarks/train_throughput.py --preset default --shield none,0,1   # shield cost

``--shield`` lists look-aheads ``k`` to time with the safety shield's action mask in the
rollout and the masked loss (``none``: unshielded). All variants are compiled first and then
timed in turn, ``--repeats`` rounds, so each round's ratio compares calls made seconds apart;
the median of those per-round ratios is the reported cost.

The figure is env steps (transitions collected and learned from) per second of wall clock,
after compilation, with everything the update does; environment construction (the reset
pool) and compilation are reported separately. Each preset runs on the XLA:CPU devices
``python -m jaxrov.ppo`` would give it (``--cpu-devices auto``: ``jaxrov.devices.auto_cpu_devices``)
and, for comparison in the same process, on one device. Stable-Baselines3 PPO with the paper's
settings on the same task is measured by ``benchmarks/sb3_baseline.py`` (it needs torch and
stable-baselines3, which are not project dependencies); run both in one session to compare.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from jaxrov import devices as jdevices
from jaxrov import ppo, presets, train
from jaxrov.cli import train as cli_train
from jaxrov.task import CorridorConfig

# jaxrov.env is not imported here: it imports gymnax, whose import runs a JAX computation and
# so fixes the device count before --cpu-devices could set it (train.make_env imports it late).


def prepare(preset: str, updates: int, devices, shield=None, **overrides) -> dict:
    """Build, initialise and compile one trainer: what :func:`time_chunk` then calls."""
    cfg = presets.make_config(preset, updates_per_chunk=updates, **overrides)
    t0 = time.perf_counter()
    env, params = train.make_env(cfg, CorridorConfig(), shield)
    jax.block_until_ready(params.reset_pool.obs)
    t_env = time.perf_counter() - t0
    trainer = ppo.make_train(cfg, env, params, devices)
    t0 = time.perf_counter()
    ts = trainer.init(jax.random.PRNGKey(0))
    jax.block_until_ready(ts.obs)
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = trainer.run_chunk.lower(ts, updates).compile()
    t_compile = time.perf_counter() - t0
    return {
        "compiled": compiled,
        "ts": ts,
        "times": [],
        "cpu": [],
        "updates": updates,
        "steps": updates * cfg.batch_size * cfg.num_seeds,
        "preset": preset,
        "num_envs": cfg.num_envs,
        "num_steps": cfg.num_steps,
        "epochs": cfg.update_epochs,
        "minibatches": cfg.num_minibatches,
        "seeds": cfg.num_seeds,
        "devices": len(devices),
        "split": jdevices.device_note(cfg, len(devices)),
        "env_pool_s": t_env,
        "init_s": t_init,
        "compile_s": t_compile,
    }


def time_chunk(run: dict) -> None:
    """One timed call of a prepared trainer (``updates`` PPO updates), appended to its
    wall-clock and CPU-time lists."""
    t0, c0 = time.perf_counter(), time.process_time()
    run["ts"], m = run["compiled"](run["ts"])
    jax.block_until_ready(m)
    run["times"].append(time.perf_counter() - t0)
    run["cpu"].append(time.process_time() - c0)


def summary(run: dict) -> dict:
    """The figures of a prepared and timed trainer."""
    times, n = run["times"], run["updates"]
    out = {k: v for k, v in run.items() if k not in ("compiled", "ts", "times", "cpu")}
    out.update(
        steps_per_s_best=run["steps"] / min(times),
        steps_per_s_median=run["steps"] / float(np.median(times)),
        s_per_update=min(times) / n,
        s_per_update_median=float(np.median(times)) / n,
        # CPU seconds of this process (all its threads) per update: on a shared machine
        # far less sensitive to the other processes' load than the wall clock
        cpu_s_per_update=min(run["cpu"]) / n,
    )
    return out


def measure(preset: str, updates: int, repeats: int, devices, shield=None, **overrides) -> dict:
    run = prepare(preset, updates, devices, shield, **overrides)
    for _ in range(repeats):
        time_chunk(run)
    return summary(run)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=["default", "paper", "both"], default="both")
    p.add_argument(
        "--updates",
        type=int,
        default=None,
        help="updates per timed call (default: 10 default / 20 paper)",
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--num-seeds", type=int, default=None)
    p.add_argument(
        "--cpu-devices",
        type=cli_train.parse_cpu_devices,
        default="auto",
        metavar="N|auto",
        help="XLA:CPU devices (auto: as python -m jaxrov.ppo)",
    )
    p.add_argument(
        "--no-single-device", action="store_true", help="skip the one-device comparison run"
    )
    p.add_argument(
        "--shield",
        default=None,
        help="comma-separated shield look-aheads to compare, 'none' = unshielded (e.g. none,0,1)",
    )
    args = p.parse_args(argv)
    if args.shield:
        return shield_main(args)
    presets = ["default", "paper"] if args.preset == "both" else [args.preset]
    over = {
        k: v
        for k, v in (("num_envs", args.num_envs), ("num_seeds", args.num_seeds))
        if v is not None
    }
    want = {
        pr: (
            jdevices.auto_cpu_devices(presets.make_config(pr, **over))
            if args.cpu_devices == "auto"
            else args.cpu_devices
        )
        for pr in presets
    }
    have = jdevices.use_cpu_devices(max(want.values()))
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"devices: {jax.devices()}  cpus: {os.cpu_count()}  load average: {load}")
    for preset in presets:
        n = args.updates or (10 if preset == "default" else 20)
        counts = [min(want[preset], have, len(jax.devices()))]
        if counts[0] > 1 and not args.no_single_device:
            counts.append(1)
        for k in counts:
            r = measure(preset, n, args.repeats, jax.devices()[:k], **over)
            print(
                f"{preset:>8}: {r['num_envs']} envs x {r['num_steps']} steps, {r['epochs']} "
                f"epochs x {r['minibatches']} minibatches, {r['seeds']} seed(s), "
                f"{r['split']}: {r['steps_per_s_best']:,.0f} env-steps/s best, "
                f"{r['steps_per_s_median']:,.0f} median ({r['s_per_update'] * 1e3:.1f} "
                f"ms/update); compile {r['compile_s']:.1f} s, init {r['init_s']:.1f} s, "
                f"reset pool {r['env_pool_s']:.1f} s"
            )
            if preset == "paper":
                hours = 7020 * r["s_per_update"] / 3600
                runs = f" for {r['seeds']} runs at once" if r["seeds"] > 1 else ""
                print(
                    f"          the paper's 7020 x 1950 steps would take {hours:.2f} h{runs} "
                    "(compare: python benchmarks/sb3_baseline.py --threads 1)"
                )


def shield_main(args) -> None:
    """Cost per update of the shield's action mask, one preset, on one device."""

    preset = "default" if args.preset == "both" else args.preset
    n = args.updates or (10 if preset == "default" else 20)
    over = {k: v for k, v in (("num_envs", args.num_envs),) if v is not None}
    jdevices.use_cpu_devices(1)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"devices: {jax.devices()[:1]}  cpus: {os.cpu_count()}  load average: {load}")
    kinds = [s.strip() for s in args.shield.split(",") if s.strip()]
    cfgs = {k: None if k == "none" else train.training_shield(int(k)) for k in kinds}
    # All variants compiled first, then timed in turn, round after round: each round's
    # ratios compare calls made seconds apart, under the same load.
    runs = {k: prepare(preset, n, jax.devices()[:1], c, **over) for k, c in cfgs.items()}
    for _ in range(args.repeats):
        for run in runs.values():
            time_chunk(run)
    rows = {k: summary(r) for k, r in runs.items()}
    base = runs.get("none")
    for k, r in rows.items():
        rel = ""
        if base is not None:
            ratios = np.asarray(runs[k]["times"]) / np.asarray(base["times"])
            rel = (
                f"  {np.median(ratios):.2f}x unshielded (median of {len(ratios)} interleaved "
                f"rounds; range {ratios.min():.2f}-{ratios.max():.2f}x; best-of "
                f"{r['s_per_update'] / rows['none']['s_per_update']:.2f}x; CPU time "
                f"{r['cpu_s_per_update'] / rows['none']['cpu_s_per_update']:.2f}x)"
            )
        print(
            f"shield {k:>4}: {r['num_envs']} envs x {r['num_steps']} steps: "
            f"{r['s_per_update'] * 1e3:.1f} ms/update best, "
            f"{r['s_per_update_median'] * 1e3:.1f} median (CPU {r['cpu_s_per_update'] * 1e3:.1f} "
            f"ms), {r['steps_per_s_best']:,.0f} env-steps/s best; compile "
            f"{r['compile_s']:.1f} s{rel}"
        )
    print(f"load average after: {os.getloadavg() if hasattr(os, 'getloadavg') else None}")


if __name__ == "__main__":
    main()
