"""``python -m jaxrov.imitation`` (``jaxrov-imitation``): fit the NumPy imitation demo policy.

Behaviour cloning and DAgger of a privileged expert (:func:`jaxrov.imitation.fit_imitation_policy`),
not PPO: a small policy file for the vehicle's tests and the light install, made without JAX.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from jaxrov.export import NumpyPolicy, save_policy
from jaxrov.imitation import evaluate, fit_imitation_policy
from jaxrov.task import CorridorConfig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m jaxrov.imitation",
        description="Fit the NumPy imitation demo policy (not PPO).",
    )
    ap.add_argument("--out", default="runs/demo-imitation/policy.npz")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=int, default=20000)
    a = ap.parse_args(argv)
    config = CorridorConfig()
    t0 = time.perf_counter()
    layers, mean, var, stats = fit_imitation_policy(config, seed=a.seed, samples=a.samples)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    save_policy(
        a.out,
        layers,
        mean,
        var,
        config,
        info={
            "kind": "imitation-demo",
            "seed": a.seed,
            **stats,
            "note": "behaviour cloning + DAgger of a privileged expert; not PPO",
        },
    )
    pol = NumpyPolicy.load(a.out)
    for n in (3, 10):
        r = evaluate(config, pol.act, seed=123, num=200, n_obstacles=n)
        print(
            f"{n:2d} obstacles, 200 NumPy layouts: "
            + ", ".join(f"{k} {v:.2f}" for k, v in r.items())
        )
    print(
        f"wrote {a.out} ({time.perf_counter() - t0:.1f} s; train agreement "
        f"{stats['train_agreement']:.3f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
