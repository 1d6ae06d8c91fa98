"""The cost-to-go field's speed (:func:`jaxrov.grid.path_field`), the price of a sensed-map
planner (``cue-sensed``, ``dwa-path`` on the map-free and sonar tracks), which plans the field
of what the vehicle has sensed at every decision.

* ``jax``: ``jax.vmap`` of the field over ``--batch`` random layouts of ``--obstacles``
  circles (the map-free track's field: 0.5 m cells, the 1 m clearance costmap; 48 is the
  sonar track's, its built map's blocked cells), jitted;
  milliseconds per batch, best and median of ``--repeats``;
* ``numpy``: the same field of one layout in NumPy (the vehicle's), milliseconds per field.

Under ``vmap`` the relaxation's ``while_loop`` runs until the slowest layout of the batch has
converged. Run it at two commits (a ``git worktree``) to compare.

    python benchmarks/path_field_speed.py --batch 2000 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=2000)
    ap.add_argument("--obstacles", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.obstacles < 1 or args.repeats < 1:
        ap.error("--batch, --obstacles and --repeats must be at least 1")

    import jax
    import jax.numpy as jnp

    from jaxrov import methods, task
    from jaxrov.task import CorridorConfig

    config = methods.field_config(CorridorConfig())  # the field takes any number of circles
    rng = np.random.default_rng(0)
    lo, hi = np.min(config.workspace, axis=0), np.max(config.workspace, axis=0)
    centres = rng.uniform(lo, hi, (args.batch, args.obstacles, 2)).astype(np.float32)
    radii = rng.uniform(0.3, 1.5, (args.batch, args.obstacles)).astype(np.float32)

    fields = jax.jit(jax.vmap(lambda o, r: task.path_field(config, o, r)))
    o, r = jnp.asarray(centres), jnp.asarray(radii)
    fields(o, r).block_until_ready()  # compile
    jax_ms = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        fields(o, r).block_until_ready()
        jax_ms.append(1e3 * (time.perf_counter() - t))

    n_np = min(args.batch, 50)
    np_ms = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        for i in range(n_np):
            task.path_field(config, centres[i], radii[i])
        np_ms.append(1e3 * (time.perf_counter() - t) / n_np)

    out = {
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "batch": args.batch,
        "obstacles": args.obstacles,
        "field_shape": list(np.asarray(fields(o[:1], r[:1])).shape[1:]),
        "jax_batch_ms": {"best": min(jax_ms), "median": float(np.median(jax_ms))},
        "numpy_field_ms": {"best": min(np_ms), "median": float(np.median(np_ms))},
    }
    print(json.dumps(out, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()
