"""How long the evaluation protocol takes: each method over N layouts (one jitted scan,
compilation reported apart), the oracle, and the DWA tuning sweep.

    python benchmarks/eval_speed.py [--episodes 1000] [--tune-layouts 256] [--no-tune]

PPO is timed with random weights of the paper's shape [84, 128, 128, 128, 7] (the speed
does not depend on the values), so no trained policy is needed.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import jax
import numpy as np

from jaxrov import dwa, oracle
from jaxrov import eval as ev
from jaxrov.env import CorridorEnv
from jaxrov.export import NumpyPolicy, save_policy


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--tune-layouts", type=int, default=256)
    ap.add_argument("--no-tune", action="store_true")
    args = ap.parse_args()
    env = CorridorEnv(pool_size=0)
    params = env.default_params
    c = params.config
    t = time.perf_counter()
    layouts = jax.block_until_ready(env.layouts(0, args.episodes, params))
    print(f"layouts: {args.episodes} in {time.perf_counter() - t:.2f} s (incl. compile)")
    key = jax.random.PRNGKey(0)

    rng = np.random.default_rng(0)
    sizes = [c.observation_size, 128, 128, 128, c.num_actions]
    layers = [
        (rng.normal(0, 1 / np.sqrt(a), (a, b)), np.zeros(b))
        for a, b in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    with tempfile.TemporaryDirectory() as d:
        path = save_policy(
            os.path.join(d, "policy.npz"), layers, np.zeros(sizes[0]), np.ones(sizes[0]), c
        )
        policy = NumpyPolicy.load(path)
    runs = {
        "ppo": lambda: ev.run_policy(
            ev.ppo_policy(policy.jax_logits_fn()), env, params, layouts, key
        ),
        "dwa": lambda: ev.run_dwa(dwa.paper_params(c), params, layouts, key),
        "dwa (21 candidates)": lambda: ev.run_dwa(
            dwa.make_params(c, distances_m=[1.0, 2.0, 3.0]), params, layouts, key
        ),
        "random": lambda: ev.run_random(params, layouts, key),
    }
    # The scan always runs max_steps decisions for every layout (finished ones frozen):
    # "scan steps" counts those, "live steps" only the decisions of running episodes.
    print(
        f"| Method | Run (s) for {args.episodes} layouts | Scan steps / s | Live steps / s "
        "| Compile (s) |"
    )
    print("|---|---|---|---|---|")
    for name, run in runs.items():
        res, t_compile, _ = run()
        best = min(run()[2] for _ in range(3))  # compiled already: best of 3
        steps = int(np.sum(res["steps"]))
        scan = args.episodes * c.max_steps
        print(
            f"| {name} | {best:.3f} | {scan / best:,.0f} | {steps / best:,.0f} | {t_compile:.2f} |"
        )
    t = time.perf_counter()
    s = oracle.solvable_layouts(c, layouts)
    print(
        f"| oracle (0.1 m grid) | {time.perf_counter() - t:.3f} | - | - | - |  "
        f"({s.mean():.1%} solvable)"
    )
    if not args.no_tune:
        n = len(dwa.default_sweep(c))
        t = time.perf_counter()
        _, rep = ev.tune_dwa(env, params, 0, args.tune_layouts)
        print(
            f"tuning sweep: {n} settings x {args.tune_layouts} layouts in "
            f"{time.perf_counter() - t:.1f} s (incl. compile); best {rep['best']}"
        )


if __name__ == "__main__":
    main()
