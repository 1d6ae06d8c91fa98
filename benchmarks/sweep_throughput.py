"""A hyperparameter grid in one program against the same runs one after another.

    python benchmarks/sweep_throughput.py                       # 4 x 4 grid, 1 seed, 2 rounds
    python benchmarks/sweep_throughput.py --steps 409600 --rounds 3

Both sides train the same 16 members (lr x ent_coef, 4 values each) with the same
configuration and the same env steps per member, end to end through ``jaxrov.train.train``
(run folder, metrics, checkpoint at the end, greedy evaluation of every member, policies):

* **grid**: ``train(config, sweep=GRID)``, one program whose member axis is 16;
* **sequential**: 16 ``train(config at point g)`` calls in this process. They share one
  compilation (the hyperparameters are traced values, so the program is the same); the
  first call's compilation is reported apart, which is what each of 16 separate
  ``python -m jaxrov.ppo`` processes would pay again.

The two sides are interleaved round by round so that both see the machine's load, which
is printed beside the figures (the project's CPU is shared).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time

import jax
import numpy as np

from jaxrov import devices as jdevices
from jaxrov import presets, sweep, train

GRID = {"lr": (3e-4, 1e-3, 2e-3, 3e-3), "ent_coef": (0.0, 0.003, 0.01, 0.03)}


def quiet(_):
    pass


def run_grid(cfg, root: str, tag: str) -> dict:
    t0 = time.perf_counter()
    res = train.train(cfg, out=os.path.join(root, tag), log=quiet, sweep=GRID)
    return {"wall_s": time.perf_counter() - t0, "first_chunk_s": res["first_chunk_seconds"],
            "success": [e["success"] for e in res["greedy_eval"]]}  # fmt: skip


def run_sequential(cfg, root: str, tag: str) -> dict:
    t0 = time.perf_counter()
    first, succ = [], []
    for g, point in enumerate(sweep.grid_points(GRID)):
        c = dataclasses.replace(cfg, **point)
        res = train.train(c, out=os.path.join(root, f"{tag}-{g}"), log=quiet)
        first.append(res["first_chunk_seconds"])
        succ.append(res["greedy_eval"][0]["success"])
    return {"wall_s": time.perf_counter() - t0, "first_chunk_s": first[0], "success": succ}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=204_800, help="env steps per member")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--eval-layouts", type=int, default=100)
    args = p.parse_args(argv)
    cfg = presets.make_config(
        num_envs=args.num_envs, num_steps=16, total_steps=args.steps, updates_per_chunk=10,
        checkpoint_every=0, eval_layouts=args.eval_layouts, pool_size=4096,
    )  # fmt: skip
    cfg = sweep.sweep_config(cfg, GRID)
    jdevices.use_cpu_devices(jdevices.auto_cpu_devices(cfg))
    n_dev = len(jax.devices())
    members = len(sweep.grid_points(GRID))
    per_member = cfg.num_updates * cfg.batch_size
    print(
        f"{members} members (lr {GRID['lr']} x ent_coef {GRID['ent_coef']}), {cfg.num_envs} envs "
        f"x {cfg.num_steps} steps, {cfg.update_epochs} epochs x {cfg.num_minibatches} "
        f"minibatches, hidden {cfg.hidden_sizes}, {per_member:,} env steps per member "
        f"({members * per_member:,} in all), {jdevices.device_note(cfg, n_dev)}, eval "
        f"{cfg.eval_layouts} layouts per member; cpus {os.cpu_count()}"
    )
    out = {"grid": [], "sequential": []}
    with tempfile.TemporaryDirectory() as root:
        for r in range(args.rounds):
            order = ("grid", "sequential") if r % 2 == 0 else ("sequential", "grid")
            for side in order:
                load = os.getloadavg()
                fn = run_grid if side == "grid" else run_sequential
                res = fn(cfg, root, f"{side}{r}")
                out[side].append(res)
                print(
                    f"round {r + 1}/{args.rounds} {side:>10}: {res['wall_s']:6.1f} s wall "
                    f"({members * per_member / res['wall_s']:,.0f} env-steps/s), first chunk "
                    f"incl. compilation {res['first_chunk_s']:.1f} s, mean greedy success "
                    f"{np.mean(res['success']):.3f}; load average before "
                    f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}",
                    flush=True,
                )
    g = np.asarray([x["wall_s"] for x in out["grid"]])
    s = np.asarray([x["wall_s"] for x in out["sequential"]])
    comp = np.median([x["first_chunk_s"] for x in out["sequential"]])
    print(
        f"grid in one program: median {np.median(g):.1f} s; 16 sequential runs: median "
        f"{np.median(s):.1f} s (sharing one compilation; 16 separate processes would each add "
        f"~{comp:.0f} s of first chunk) -> {np.median(s) / np.median(g):.2f}x; "
        f"load average now {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )


if __name__ == "__main__":
    main()
