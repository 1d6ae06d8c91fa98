"""Env-steps per second of the randomised harbour (issue 12) against today's nominal world,
measured interleaved in one process (so machine load hits both alike).

Three worlds, each ``--num-envs`` environments under ``jax.vmap(env.step)`` for ``--steps``
steps in one jitted ``lax.scan`` with uniform random actions and pool auto-reset, as
``benchmarks/env_throughput.py`` does (one XLA:CPU device here):

* ``nominal``: ``CorridorEnv()`` defaults (``EnvParams.disturbance`` None: today's step);
* ``zero``: the same world through the disturbed step (every disturbance zero, traced);
* ``robust``: ``disturbance.training_params()`` (8-24 obstacles padded to 24) with the Kalman
  estimate, on the paper's grid: the cost of the randomised world itself;
* ``preset``: the same with the observation of ``--preset robust`` (``presets.PRESET_ENV``: 17
  grid directions, not 7, and the path cues of the layout's cost-to-go field), what that
  preset trains on;
* ``preset_no_cues``: the preset's world without the path cues (what they cost);
* ``preset_unchecked``: the preset's world with the cues unchecked (what the check costs);
* with ``--ref REV``, ``ref_nominal``: the nominal world of the package as it was at git ref
  ``REV`` (``_ref_package.py``: loaded beside this checkout as ``jaxrov_ref``), and where the
  ref has ``presets.py`` (6e06eb5 on) ``ref_robust``, its randomised training world. Issue 12
  asks the randomised world to keep 80 % of "today's" throughput, the nominal world when the
  issue was written: ``--ref cf52fc8`` (the last commit before that round's work) times it
  interleaved.

Rounds alternate the worlds; the figure per world is the best round, the ratio is
robust / nominal of the best rounds (and the median of per-round ratios).

    python benchmarks/robust_throughput.py --num-envs 2048 --steps 200 --rounds 5
    python benchmarks/robust_throughput.py --steps 50 --rounds 8 --ref cf52fc8
"""

from __future__ import annotations

import argparse
import importlib
import os
import tempfile

import numpy as np
from _ref_package import load_ref_module
from _scan import compile_worlds, timed_round


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num-envs", type=int, default=2048)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--pool-size", type=int, default=16384)
    p.add_argument(
        "--ref",
        default=None,
        help="also time the nominal world of this git ref's package (e.g. cf52fc8, the code "
        "issue 12 measured 'today's throughput' on)",
    )
    args = p.parse_args(argv)
    tmp = tempfile.TemporaryDirectory() if args.ref else None

    from jaxrov import presets, train
    from jaxrov.env import CorridorEnv

    nominal = CorridorEnv(pool_size=args.pool_size)
    worlds = {"nominal": (nominal, nominal.default_params)}
    worlds["zero"] = (nominal, nominal.with_disturbance(nominal.default_params))
    # The training worlds themselves (train.make_env: padded to 24, 96 placement candidates,
    # the Kalman estimate, the reset pool), on the paper's grid and on the preset's.
    config = presets.make_config("robust", pool_size=args.pool_size)
    worlds["robust"] = train.make_env(config, train.make_env_config({}))
    worlds["preset"] = train.make_env(config, train.make_env_config(presets.preset_env("robust")))
    # The preset's world without its path cues, and with them unchecked: what the cues and
    # their step check cost, interleaved.
    no_cues = presets.preset_env(
        "robust",
        {
            "path_field_resolution_m": 0.0,
            "path_field_clearance_m": 0.0,
            "path_cues_check_moves": False,
        },
    )
    worlds["preset_no_cues"] = train.make_env(config, train.make_env_config(no_cues))
    unchecked = presets.preset_env("robust", {"path_cues_check_moves": False})
    worlds["preset_unchecked"] = train.make_env(config, train.make_env_config(unchecked))
    if args.ref:
        ref_env = load_ref_module(args.ref, "env", tmp.name).CorridorEnv(pool_size=args.pool_size)
        worlds["ref_nominal"] = (ref_env, ref_env.default_params)
        # The ref's randomised training world too, where the ref has presets.make_config
        # (from 6e06eb5 on): "the randomised world is no slower than today" (issue 31).
        ref_train = importlib.import_module("jaxrov_ref.train")
        try:
            ref_presets = importlib.import_module("jaxrov_ref.presets")
        except ModuleNotFoundError:
            ref_presets = None
        if ref_presets is not None:
            ref_config = ref_presets.make_config("robust", pool_size=args.pool_size)
            worlds["ref_robust"] = ref_train.make_env(ref_config, ref_train.make_env_config({}))
    n, t = args.num_envs, args.steps

    compiled, states = compile_worlds(worlds, n, t, 7)
    best = {k: np.inf for k in worlds}
    ratios, cue_ratios, ref_ratios, same_ratios, same_robust = [], [], [], [], []
    for r in range(args.rounds):
        times = timed_round(worlds, compiled, states, r)
        best = {k: min(best[k], v) for k, v in times.items()}
        ratios.append(times["nominal"] / times["robust"])
        cue_ratios.append(times["preset_no_cues"] / times["preset"])
        if args.ref:
            ref_ratios.append(times["ref_nominal"] / times["robust"])
            same_ratios.append(times["ref_nominal"] / times["nominal"])
        if "ref_robust" in times:
            same_robust.append(times["ref_robust"] / times["robust"])
        print(
            f"round {r + 1}: "
            + ", ".join(f"{k} {n * t / v / 1e6:.2f}M/s" for k, v in times.items())
            + f"; robust/nominal {ratios[-1]:.0%}"
        )
    print(
        "best: "
        + ", ".join(f"{k} {n * t / v / 1e6:.2f}M env-steps/s" for k, v in best.items())
        + f"; robust/nominal {best['nominal'] / best['robust']:.0%} (best rounds), "
        f"{np.median(ratios):.0%} (median of rounds); zero/nominal "
        f"{best['nominal'] / best['zero']:.0%}; preset/nominal "
        f"{best['nominal'] / best['preset']:.0%}; preset/preset_no_cues "
        f"{best['preset_no_cues'] / best['preset']:.0%} (best rounds), "
        f"{np.median(cue_ratios):.0%} (median of rounds); preset/preset_unchecked "
        f"{best['preset_unchecked'] / best['preset']:.0%} (best rounds)"
    )
    if "ref_robust" in best:
        print(
            f"robust here / at {args.ref}: {best['ref_robust'] / best['robust']:.2f}x (best "
            f"rounds), {np.median(same_robust):.2f}x (median of rounds)"
        )
    if args.ref:
        print(
            f"robust / nominal at {args.ref}: {best['ref_nominal'] / best['robust']:.0%} (best "
            f"rounds), {np.median(ref_ratios):.0%} (median of rounds); nominal here / at "
            f"{args.ref}: {best['ref_nominal'] / best['nominal']:.2f}x (best rounds), "
            f"{np.median(same_ratios):.2f}x (median of rounds)"
        )
        tmp.cleanup()
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (1 min), one XLA:CPU device")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
