"""The cost of cross-process all-reduces: training env-steps/s of 2 processes x 1 CPU device
(``jax.distributed``, gloo over loopback) against 1 process x 2 devices, the same program.

    python benchmarks/distributed_throughput.py                 # 3 rounds, default preset
    python benchmarks/distributed_throughput.py --rounds 5 --preset paper --total-steps 97500

Each round runs both set-ups one after the other (``python -m jaxrov.launch -n 2 -- python
-m jaxrov.ppo --distributed`` and ``python -m jaxrov.ppo --cpu-devices 2``), so that both see
the same machine load; the figure is the median of each run's per-chunk steps/s without its
first chunk (compilation). It also prints what one update all-reduces: the stacked actor and
critic gradients after every minibatch, plus the per-update statistics.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np


def _chunk_rates(run_dir: str) -> list[float]:
    """Each chunk's steps/s (its rows share it), without the first (compilation)."""
    chunk = json.load(open(os.path.join(run_dir, "config.json")))["ppo"]["updates_per_chunk"]
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    rates = {}
    for r in rows:
        rates.setdefault(r["update"] // chunk, r["steps_per_s"])
    return [rates[k] for k in sorted(rates)][1:]


def allreduce_bytes(preset: str, **overrides) -> dict:
    """Bytes one PPO update all-reduces across the environment shards (float32), for
    ``parallel="envs"`` (with "networks" each half all-reduces its own network only)."""
    from jaxrov import presets

    cfg = presets.make_config(preset, **overrides)
    h = cfg.hidden_sizes
    sizes = (84, *h, 7)  # the stacked pair: the critic's 1-wide head padded to the actor's 7
    per_net = sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    grads = 2 * per_net  # actor + critic, stacked
    steps = cfg.update_epochs * cfg.num_minibatches
    # per minibatch: the gradients, the advantage mean and std (2 scalars x 2 networks);
    # per update: observation mean and variance (2 x 84), ~12 metric scalars, aux means
    per_update = steps * (grads + 4) + 2 * 84 + 32
    return {
        "params_per_network": per_net,
        "gradient_allreduces_per_update": steps,
        "bytes_per_update": 4 * per_update,
        "batch": cfg.batch_size,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--preset", default="default")
    p.add_argument("--total-steps", default="1310720")  # 40 updates of 2048 x 16
    args, extra = p.parse_known_args(argv)
    py = sys.executable
    common = ["--preset", args.preset, "--total-steps", args.total_steps, "--eval-layouts", "1",
              "--checkpoint-every", "0", *extra]  # fmt: skip
    results = {"2 processes x 1 device": [], "1 process x 2 devices": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name in results:
                out = os.path.join(tmp, f"{r}-{name[0]}")
                if name.startswith("2"):
                    launcher = [py, "-m", "jaxrov.launch", "-n", "2", "--"]
                    cmd = [*launcher, py, "-m", "jaxrov.ppo", "--distributed",
                           "--cpu-devices", "1", "--out", out, *common]  # fmt: skip
                else:
                    cmd = [py, "-m", "jaxrov.ppo", "--cpu-devices", "2", "--out", out, *common]
                load0 = os.getloadavg()[0]
                subprocess.run(cmd, check=True, capture_output=True, text=True)
                rates = _chunk_rates(out)
                med = float(np.median(rates))
                results[name].append(med)
                print(f"round {r + 1}/{args.rounds}  {name:<24} {med:>9,.0f} env-steps/s "
                      f"(median of {len(rates)} chunks; load {load0:.1f} -> "
                      f"{os.getloadavg()[0]:.1f})", flush=True)  # fmt: skip
    a, b = (np.asarray(v) for v in results.values())
    print(f"\nmedian over rounds: 2 processes {np.median(a):,.0f}, 1 process x 2 devices "
          f"{np.median(b):,.0f} env-steps/s; ratio {np.median(a / b):.2f} "
          f"(min {np.min(a / b):.2f}, max {np.max(a / b):.2f})")  # fmt: skip
    vol = allreduce_bytes(args.preset)
    print(f"all-reduced per update: {vol['gradient_allreduces_per_update']} gradient "
          f"all-reduces of {2 * vol['params_per_network']:,} float32 + statistics = "
          f"{vol['bytes_per_update'] / 1e6:.2f} MB per update of {vol['batch']:,} env steps; "
          f"load average now {' '.join(f'{x:.1f}' for x in os.getloadavg())}")  # fmt: skip


if __name__ == "__main__":
    main()
