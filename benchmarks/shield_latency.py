"""Per-decision cost of the safety shield in NumPy on one core (the vehicle's budget).

    python benchmarks/shield_latency.py [--decisions 2000] [--ks 0,1,2,3] [--drift 0.2]

One :func:`jaxrov.shield.filter_action` call per decision, as the vehicle loop makes it (one
vehicle, NumPy float32, 10 obstacles), from states along shielded random-proposal episodes of
the NumPy simulator (so proposals are unsafe about a quarter of the time, the slow path).
Pinned to one CPU core with BLAS threads off. Reports the median and 99th percentile of the
wall time and the mean CPU time per decision, for each k with the default backup and with it
off, plus the load average (the figure is noisy on a shared machine). ``--drift V`` also times
each setting with a drift velocity of V m/s in a random direction per decision (the shield in
a current, as the vehicle's filter feeds it), alternately with the calm-water timing.
``--rounds R`` times every variant of one k R times, in turn, and reports the median over the
rounds of each figure (the machine is shared: one pass is noisy).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from jaxrov import shield  # noqa: E402
from jaxrov.numpy_env import NumpyCorridorEnv  # noqa: E402
from jaxrov.task import CorridorConfig  # noqa: E402


def states(config: CorridorConfig, n: int, seed: int = 0):
    """``n`` decision states (pos, heading, obstacles, radii, proposed action) from shielded
    random-proposal episodes."""
    env = NumpyCorridorEnv(config, seed=seed)
    rng = np.random.default_rng(seed)
    sh = shield.ShieldConfig()
    out = []
    env.reset()
    while len(out) < n:
        proposed = int(rng.integers(config.num_actions))
        s = (env.pos_ned.copy(), env.heading_rad, env.obstacles_ned, env.obstacle_radii_m)
        out.append((*s, proposed))
        a, _, _ = shield.filter_action(config, sh, proposed, *s)
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
    return out


def time_config(config, sh, samples, drifts=None):
    drifts = [None] * len(samples) if drifts is None else drifts
    wall = np.empty(len(samples))
    cpu0 = time.process_time()
    for i, ((p, h, o, r, a), d) in enumerate(zip(samples, drifts, strict=True)):
        t = time.perf_counter()
        shield.filter_action(config, sh, a, p, h, o, r, None, d)
        wall[i] = time.perf_counter() - t
    cpu = (time.process_time() - cpu0) / len(samples)
    kept = np.array(
        [
            bool(shield.safe_mask(config, sh, p, h, o, r, None, d)[a])
            for (p, h, o, r, a), d in zip(samples, drifts, strict=True)
        ]
    )
    return {
        "median": np.median(wall),
        "p99": np.percentile(wall, 99),
        "cpu": cpu,
        "median_safe": np.median(wall[kept]) if kept.any() else np.nan,
        "median_unsafe": np.median(wall[~kept]) if (~kept).any() else np.nan,
        "unsafe_share": float(np.mean(~kept)),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--decisions", type=int, default=2000)
    ap.add_argument("--ks", default="0,1,2,3")
    ap.add_argument("--drift", type=float, default=0.0, help="also time with a V m/s drift")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds per k")
    args = ap.parse_args(argv)
    if not (np.isfinite(args.drift) and 0.0 <= args.drift <= 2.0):
        ap.error("--drift must be in [0, 2] m/s")
    if args.rounds < 1 or args.decisions < 1:
        ap.error("--rounds and --decisions must be >= 1")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    config = CorridorConfig()
    samples = states(config, args.decisions)
    ang = np.random.default_rng(1).uniform(-np.pi, np.pi, len(samples))
    drifts = list((args.drift * np.stack([np.cos(ang), np.sin(ang)], -1)).astype(np.float32))
    default = shield.ShieldConfig()
    print(f"load average before: {open('/proc/loadavg').read().split()[:3]}")
    print(
        f"{args.decisions} decisions, one core, NumPy, median of {args.rounds} interleaved "
        f"rounds; default {default.as_dict()}"
    )
    print(
        "| k | backup | drift | median (ms) | proposal safe: median | proposal unsafe: median "
        "(share) | p99 (ms) | CPU mean (ms) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for k in [int(x) for x in args.ks.split(",")]:
        variants = []  # (shield, label, drift, decisions)
        for hold in (True, False):
            sh = shield.ShieldConfig(lookahead_steps=k, hold_pattern=hold)
            n = args.decisions if k < 3 or not hold else max(200, args.decisions // 10)
            label = f"{sh.hold_straight_steps} straight + loop" if hold else "off"
            for d in [None] + ([drifts[:n]] if args.drift > 0 else []):
                variants.append((sh, label, d, n))
        runs = [[] for _ in variants]
        for _ in range(args.rounds):
            for (sh, _, d, n), out in zip(variants, runs, strict=True):
                time_config(config, sh, samples[:50], None if d is None else d[:50])  # warm
                out.append(time_config(config, sh, samples[:n], d))
        for (_, label, d, _), out in zip(variants, runs, strict=True):
            t = {key: float(np.median([r[key] for r in out])) for key in out[0]}
            print(
                f"| {k} | {label} | {0.0 if d is None else args.drift:g} m/s | "
                f"{t['median'] * 1e3:.3f} | {t['median_safe'] * 1e3:.3f} | "
                f"{t['median_unsafe'] * 1e3:.3f} ({t['unsafe_share']:.0%}) | "
                f"{t['p99'] * 1e3:.3f} | {t['cpu'] * 1e3:.3f} |"
            )
    print(f"load average after: {open('/proc/loadavg').read().split()[:3]}")


if __name__ == "__main__":
    main()
