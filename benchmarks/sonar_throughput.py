"""Issue 34's two speed figures: the sonar world's env-steps per second against the map-free
world's, interleaved in one process, and the vehicle's NumPy map update per decision.

* ``mapfree``: the training world of ``--preset robust-safe-mapfree`` (``train.make_env``: the
  randomised harbour, 8-24 obstacles padded to 24, the Kalman estimate, the reset pool);
* ``sonar``: the same world with ``--preset sonar``'s Ping360 (76 pings a decision, the map
  built at the estimate, the grid read from it).

Each world runs ``--num-envs`` environments under ``jax.vmap(env.step)`` for ``--steps`` steps
in one jitted ``lax.scan`` with uniform random actions, as ``benchmarks/robust_throughput.py``
does; rounds alternate the worlds and the figure per world is its best round.

The vehicle's side (NumPy, ``jaxrov.deploy.ping360.SonarMapper.fresh_map``'s work): one
decision's pings (their device profiles pooled to the model's bins), their detections and
the map update, then the observation read from the map; best and median of ``--repeats``.

    python benchmarks/sonar_throughput.py --num-envs 2048 --steps 50 --rounds 5
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _scan import compile_worlds, timed_round


def numpy_decision(repeats: int) -> dict:
    """Milliseconds of the vehicle's per-decision sonar work in NumPy."""
    from jaxrov import presets, task
    from jaxrov import sonar as S

    config = task.CorridorConfig(**presets.preset_env("sonar"))
    g = config.sonar
    rng = np.random.default_rng(0)
    centres = rng.uniform(2, 18, (10, 2)).astype(np.float32)
    radii = rng.uniform(0.75, 2.0, 10).astype(np.float32)
    pos, heading = np.array([3.0, 10.0], np.float32), np.float32(0.1)
    n = S.device_settings(g.range_m).number_of_samples
    # a decision's device profiles (1200 samples each): what the link hands the mapper
    rel = S.head_angles_grad(g, np.int32(0))
    r = S.returns_m(g, np.repeat(pos[None], g.pings, 0), heading + np.radians(rel * 0.9),
                    centres, radii)  # fmt: skip
    prof = S.profiles(g, S.SonarParams(), r, rng.random((g.pings, g.bins + 4), np.float32))
    k = np.minimum(((np.arange(n) + 0.5) * (g.range_m / n) / g.bin_m).astype(int), g.bins - 1)
    raw = np.round(prof[:, k] * 255).astype(np.uint8)
    m = g.empty_map()
    update, observe = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pooled = S.pool_samples(g, raw, g.range_m)  # the mapper pools as each ping comes
        det = S.first_return_bin(g, pooled)
        m = S.update_map(g, m, pos, heading, rel, det)
        t1 = time.perf_counter()
        task.observe(config, pos, heading, None, None, pos_std_m=np.float32(0.3), sonar_map=m)
        t2 = time.perf_counter()
        update.append((t1 - t0) * 1e3)
        observe.append((t2 - t1) * 1e3)
    return {
        "pings": g.pings,
        "samples_per_ping": n,
        "map_update_ms": {"best": min(update), "median": float(np.median(update))},
        "observe_ms": {"best": min(observe), "median": float(np.median(observe))},
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num-envs", type=int, default=2048)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--pool-size", type=int, default=16384)
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args(argv)

    from jaxrov import presets, train

    out = {"numpy_decision": numpy_decision(args.repeats)}
    print(json.dumps(out["numpy_decision"]))
    config = presets.make_config("sonar", pool_size=args.pool_size)
    worlds = {
        name: train.make_env(config, train.make_env_config(presets.preset_env(preset)))
        for name, preset in (("mapfree", "robust-safe-mapfree"), ("sonar", "sonar"))
    }
    n, t = args.num_envs, args.steps

    compiled, states = compile_worlds(worlds, n, t)
    best = dict.fromkeys(worlds, np.inf)
    ratios = []
    for r in range(args.rounds):
        times = timed_round(worlds, compiled, states, r)
        best = {k: min(best[k], v) for k, v in times.items()}
        ratios.append(times["mapfree"] / times["sonar"])
        print(f"round {r + 1}: " + ", ".join(f"{k} {n * t / v:,.0f}/s" for k, v in times.items()))
    out["env_steps_per_s"] = {k: n * t / v for k, v in best.items()}
    out["sonar_over_mapfree"] = {
        "best_rounds": best["mapfree"] / best["sonar"],
        "median_of_rounds": float(np.median(ratios)),
    }
    print(json.dumps(out))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
