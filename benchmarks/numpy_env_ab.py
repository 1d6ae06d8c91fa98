"""The single-env NumPy simulator of a git ref against this checkout's, interleaved in one process.

Timing two versions in separate processes on a shared machine mostly measures the load at the
moment; stepping both alternately in one process compares them under the same load. The ref's
package is loaded as a second one, ``jaxrov_ref`` (``_ref_package.py``), and its
``numpy_env`` used; each side steps :class:`NumpyCorridorEnv` on 64 pre-sampled
layouts with the same random actions (the "reset(layout) from pre-sampled layouts" line of
``benchmarks/env_throughput.py``), ``--rounds`` times each, alternating; the best round of
each is reported (steps/s wall-clock and per CPU-second) with their ratio.

Usage::

    python benchmarks/numpy_env_ab.py                 # against main
    python benchmarks/numpy_env_ab.py --ref HEAD~3 --steps 5000 --rounds 7
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
from _ref_package import load_ref_module


def make_run(mod, steps: int, seed: int):
    env = mod.NumpyCorridorEnv(seed=seed)
    rng = np.random.default_rng(seed + 1)
    pool = [mod.sample_layout(rng, env.config) for _ in range(64)]
    actions = rng.integers(0, env.num_actions, size=steps).tolist()

    def run():
        env.reset(pool[0])
        k = 0
        t0, c0 = time.perf_counter(), time.process_time()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                k += 1
                env.reset(pool[k % len(pool)])
        return steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)

    return run


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ref", default="main", help="git ref to compare against (default main)")
    p.add_argument("--steps", type=int, default=3000, help="steps per round (default 3000)")
    p.add_argument("--rounds", type=int, default=5, help="rounds per side (default 5)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.steps <= 0 or args.rounds <= 0:
        p.error("--steps and --rounds must be positive")
    import jaxrov.numpy_env as here

    with tempfile.TemporaryDirectory() as tmp:
        ref = load_ref_module(args.ref, "numpy_env", tmp)
        runs = {
            args.ref: make_run(ref, args.steps, args.seed),
            "this checkout": make_run(here, args.steps, args.seed),
        }
        best = {k: (0.0, 0.0) for k in runs}
        for _ in range(args.rounds):
            for k, run in runs.items():
                wall, cpu = run()
                best[k] = (max(best[k][0], wall), max(best[k][1], cpu))
    for k, (wall, cpu) in best.items():
        print(f"{k}: best {wall:.0f} env-steps/s wall-clock, {cpu:.0f} per CPU-second")
    (w_ref, c_ref), (w_here, c_here) = best.values()
    print(
        f"this checkout / {args.ref}: {w_here / w_ref:.2f}x wall-clock, {c_here / c_ref:.2f}x "
        f"per CPU-second; load average {os.getloadavg()[0]:.2f} (1 min)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
