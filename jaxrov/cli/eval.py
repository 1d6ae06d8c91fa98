"""``python -m jaxrov.eval`` (``jaxrov-eval``): methods on identical layouts, and sweeps.

The paper's table for the chosen methods (:func:`jaxrov.eval.evaluate`), or, with
``--sweep`` or an ``--obstacles`` list, a table over conditions
(:func:`jaxrov.eval.evaluate_sweep`); ``--json`` writes the report, ``--plots`` its figures
(:mod:`jaxrov.figures`). Everything a user can get wrong is checked before any compilation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import sys
from collections.abc import Sequence

import matplotlib

if __name__ == "__main__":  # a command runs headless; the library never picks a backend
    matplotlib.use("Agg")

from jaxrov import eval as jeval  # noqa: E402
from jaxrov import methods as registry  # noqa: E402
from jaxrov import oracle, presets  # noqa: E402
from jaxrov.export import NumpyPolicy, PolicyFileError, find_policy  # noqa: E402
from jaxrov.figures import write_plots, write_sweep_plots  # noqa: E402
from jaxrov.task import CorridorConfig  # noqa: E402


def parse_eval_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m jaxrov.eval",
        description="Evaluate PPO, DWA, a tuned DWA, a random policy and an oracle on the "
        "same seeded layouts (the paper's PPO-vs-DWA table).",
    )
    ap.add_argument(
        "--compare",
        metavar="METHOD",
        choices=[m for m in registry.names() if m != "ppo"],
        help="compare ppo with METHOD (e.g. dwa): the same as --methods ppo,METHOD",
    )
    ap.add_argument(
        "--methods",
        help="comma-separated list of methods (default: ppo,dwa). " + registry.help_text(),
    )
    ap.add_argument(
        "--policy",
        help="policy.npz, or a run folder holding one (default: the latest runs/*/policy.npz)",
    )
    ap.add_argument("--runs-dir", default="runs", help="where to look for runs (default: runs)")
    ap.add_argument(
        "--episodes",
        type=int,
        default=1000,
        help="layouts per method (default 1000; 100 is the paper's count)",
    )
    ap.add_argument("--seed", type=int, default=0, help="layout seed (default 0)")
    ap.add_argument(
        "--obstacles",
        default=None,
        help="obstacles per layout (default: the policy's/paper's 10); a list 5,10,15,20 "
        "makes it an axis of a robustness sweep",
    )
    ap.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="NAME=v1,v2,...",
        help="a robustness sweep axis over a disturbance parameter (repeatable; conditions are "
        "the cartesian product with --obstacles): a jaxrov.disturbance.DisturbanceParams field "
        "or one of " + ", ".join(sorted(jeval.D.SWEEP_ALIASES)) + "; or harbour=calm,typical,rough "
        "(the named harbours of jaxrov.disturbance.HARBOURS)",
    )
    ap.add_argument(
        "--harbour",
        choices=tuple(jeval.D.HARBOURS),
        default=None,
        help="evaluate in this named harbour (jaxrov.disturbance.HARBOURS; makes it a sweep: "
        "every method decides from the same estimate); --sweep axes change it further",
    )
    ap.add_argument(
        "--estimator",
        choices=jeval.ESTIMATORS,
        default="kalman",
        help="sweeps only: the state estimate every method decides from (default kalman)",
    )
    ap.add_argument("--json", help="write the report as JSON to this path")
    ap.add_argument(
        "--markdown",
        metavar="PATH",
        help="a sweep: write its results page (success and collisions with intervals, where "
        "the policy stands against each planner) to PATH; benchmarks/results_page.py "
        "regenerates a page from saved JSON reports",
    )
    ap.add_argument("--plots", help="write outcomes.png and trajectories.png to this folder")
    ap.add_argument(
        "--tune-layouts", type=int, default=256, help="tuning layouts for dwa-tuned (default 256)"
    )
    ap.add_argument(
        "--tuned", help="JSON cache of the tuned DWA: read if it exists, else written after tuning"
    )
    ap.add_argument(
        "--oracle-resolution",
        type=float,
        default=oracle.DEFAULT_RESOLUTION_M,
        help="oracle grid cell, metres (default 0.1)",
    )
    ap.add_argument(
        "--kinematic-resolution",
        type=float,
        default=oracle.KINEMATIC_RESOLUTION_M,
        help="oracle-kinematic's visited-state cell, metres (default 0.1; finer misses fewer "
        "plans and takes longer)",
    )
    ap.add_argument(
        "--plan-uncertainty-gain",
        type=float,
        default=jeval.PLAN_UNCERTAINTY_GAIN,
        help="ppo+plan: the viability filter's margin grows by this many of the estimate's "
        f"1-sigma position uncertainty (default {jeval.PLAN_UNCERTAINTY_GAIN:g}; in [0, 10])",
    )
    add_shield_args(ap)  # shield (issue 13)
    args = ap.parse_args(argv)
    errors = []
    args.obstacle_list, args.sweep_axes = None, []
    if args.obstacles is not None:
        try:
            args.obstacle_list = [int(v) for v in args.obstacles.split(",") if v.strip()]
            if not args.obstacle_list:
                raise ValueError
        except ValueError:
            errors.append(
                f"--obstacles: expected an int or a list like 5,10,15, got {args.obstacles!r}"
            )
            args.obstacle_list = [0]
        if len(set(args.obstacle_list)) != len(args.obstacle_list):
            errors.append(f"--obstacles {args.obstacles}: repeated values")
    for text in args.sweep:
        try:
            args.sweep_axes.append(jeval.parse_sweep(text))
        except ValueError as e:
            errors.append(str(e))
    args.is_sweep = (
        bool(args.sweep)
        or args.harbour is not None
        or (args.obstacle_list is not None and len(args.obstacle_list) > 1)
    )
    args.obstacles = args.obstacle_list[0] if args.obstacle_list and not args.is_sweep else None
    allowed = registry.names(sweep=args.is_sweep)
    if args.compare and args.methods:
        errors.append("give either --compare METHOD or --methods LIST, not both")
    if args.methods:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        bad = [m for m in methods if m not in allowed]
        if bad or not methods:
            errors.append(
                f"--methods: unknown {bad or 'empty list'}; choose from {', '.join(allowed)}"
                + ("" if args.is_sweep else f" ({', '.join(jeval.CEILING_METHODS)}: sweeps only)")
            )
        methods = list(dict.fromkeys(methods))
    else:
        methods = ["ppo", args.compare or "dwa"]
    args.method_list = methods
    if not 1 <= args.episodes <= jeval.MAX_EPISODES:
        errors.append(f"--episodes must be in 1..{jeval.MAX_EPISODES}, got {args.episodes}")
    if args.seed < 0:
        errors.append(f"--seed must be >= 0, got {args.seed}")
    if args.obstacle_list is not None and min(args.obstacle_list) < 0:
        errors.append(f"--obstacles must be >= 0, got {args.obstacle_list}")
    if args.tune_layouts < 1:
        errors.append(f"--tune-layouts must be >= 1, got {args.tune_layouts}")
    if not (math.isfinite(args.oracle_resolution) and 0.01 <= args.oracle_resolution <= 1.0):
        errors.append(f"--oracle-resolution must be in [0.01, 1] m, got {args.oracle_resolution}")
    if not (math.isfinite(args.kinematic_resolution) and 0.01 <= args.kinematic_resolution <= 1.0):
        errors.append(
            f"--kinematic-resolution must be in [0.01, 1] m, got {args.kinematic_resolution}"
        )
    g = args.plan_uncertainty_gain
    if not (math.isfinite(g) and 0.0 <= g <= 10.0):
        errors.append(f"--plan-uncertainty-gain must be in [0, 10] (sigmas), got {g}")
    if args.markdown is not None and not args.is_sweep:
        errors.append("--markdown writes a sweep's results page: give --sweep or --obstacles A,B")
    args.command = "python -m jaxrov.eval " + shlex.join(
        sys.argv[1:] if argv is None else list(argv)
    )
    for name in ("json", "plots", "markdown"):
        v = getattr(args, name)
        if v is not None:
            parent = os.path.dirname(os.path.abspath(v))
            if not os.path.isdir(parent):
                errors.append(f"--{name}: folder {parent} does not exist")
    errors += check_shield_args(args)  # shield (issue 13)
    if errors:
        ap.error("; ".join(errors))
    return args


# ---- shield (issue 13): METHOD+shield options ------------------------------------------
def add_shield_args(ap: argparse.ArgumentParser) -> None:
    from jaxrov.shield import ShieldConfig

    d = ShieldConfig()
    ap.add_argument(
        "--shield-lookahead",
        type=int,
        default=d.lookahead_steps,
        help=f"look-ahead of the shield for METHOD+shield (default {d.lookahead_steps})",
    )
    ap.add_argument(
        "--shield-margin",
        type=float,
        default=None,
        help=f"shield margin, metres (default {d.margin_m}; grow it with position noise)",
    )
    ap.add_argument(
        "--shield-gain",
        type=float,
        default=d.uncertainty_gain,
        help="sigmas of the estimate's uncertainty added to the shield's margin "
        f"(default {d.uncertainty_gain})",
    )
    ap.add_argument(
        "--world",
        choices=tuple(presets.PRESET_ENV),
        default=None,
        help="without a policy (planners only): evaluate in this preset's world "
        "(jaxrov.presets.PRESET_ENV; robust observes the path cues that cue follows); "
        "default the paper's; with a policy its own world is the evaluation world",
    )
    ap.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="evaluation-world (CorridorConfig) override, in sweeps too, e.g. --env "
        "position_noise_std_m=0.5 or --env candidates_per_obstacle=96 (dense layouts)",
    )
    ap.add_argument(
        "--chunk",
        type=int,
        default=jeval.EVAL_CHUNK,
        help=f"layouts per compiled rollout call (default {jeval.EVAL_CHUNK}; bounds memory)",
    )


def check_shield_args(args) -> list[str]:
    """Errors in the shield options; sets ``args.shield_cfg`` and ``args.env_overrides``."""
    import ast

    from jaxrov.shield import ShieldConfig

    errors = []
    try:
        margin = ShieldConfig().margin_m if args.shield_margin is None else args.shield_margin
        args.shield_cfg = ShieldConfig(
            lookahead_steps=args.shield_lookahead,
            margin_m=margin,
            uncertainty_gain=args.shield_gain,
        )
    except ValueError as e:
        errors.append(f"--shield-lookahead/--shield-margin/--shield-gain: {e}")
    if args.chunk < 1:
        errors.append(f"--chunk must be >= 1, got {args.chunk}")
    args.env_overrides = {}
    fields = {f.name for f in dataclasses.fields(CorridorConfig)}
    for item in args.env:
        k, sep, v = item.partition("=")
        if not sep or k.strip() not in fields:
            errors.append(f"--env {item!r}: expected KEY=VALUE with KEY a CorridorConfig field")
            continue
        try:
            args.env_overrides[k.strip()] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            args.env_overrides[k.strip()] = v
    return errors


def main(argv: Sequence[str] | None = None) -> dict:
    """``python -m jaxrov.eval``: the paper's table for the chosen methods (see
    :mod:`jaxrov.eval`), with ``--json`` and ``--plots``."""
    args = parse_eval_args(argv)

    # Everything a user can get wrong is checked here, before any compilation.
    policy = None
    if any(registry.parse(m).needs_policy for m in args.method_list):
        try:
            path = find_policy(args.policy, args.runs_dir)
            policy = NumpyPolicy.load(path)
        except FileNotFoundError as e:
            raise SystemExit(
                f"error: {e}, or leave ppo out with --methods dwa,dwa-tuned,random,oracle"
            ) from None
        except PolicyFileError as e:
            raise SystemExit(f"error: {e}") from None
        print(f"ppo: {path}")
    if policy is not None:
        if args.world is not None:
            raise SystemExit(
                "error: --world names the world of a run without a policy; the policy's own "
                "world is the evaluation world (--env changes it)"
            )
        config = policy.config
    else:
        config = CorridorConfig(**presets.preset_env(args.world or "default"))
    if args.env_overrides:  # e.g. position noise for the shield's estimate, more candidates
        try:
            config = dataclasses.replace(config, **args.env_overrides)
        except (TypeError, ValueError) as e:
            raise SystemExit(f"error: --env {args.env_overrides}: {e}") from None
    if args.is_sweep:
        return sweep_main(args, policy, config)
    if args.obstacles is not None:
        try:
            config = dataclasses.replace(config, n_obstacles=args.obstacles)
        except ValueError as e:
            raise SystemExit(f"error: --obstacles {args.obstacles}: {e}") from None
    tuned = None
    tuned_method = next((m for m in args.method_list if registry.parse(m).needs_tuning), None)
    if tuned_method and args.tuned and os.path.isfile(args.tuned):
        try:
            tuned = jeval.load_tuned(args.tuned, config)
        except (OSError, ValueError) as e:
            raise SystemExit(f"error: --tuned {args.tuned}: {e}") from None
        print(f"dwa-tuned: cached setting from {args.tuned}")

    ev = jeval.evaluate(
        args.method_list,
        episodes=args.episodes,
        seed=args.seed,
        policy=policy,
        config=config,
        tune_layouts=args.tune_layouts,
        tuned=tuned,
        record_paths=args.plots is not None,
        oracle_resolution_m=args.oracle_resolution,
        shield_cfg=args.shield_cfg,
        shield_margin_m=args.shield_margin,
        chunk=args.chunk,
        kinematic_resolution_m=args.kinematic_resolution,
        plan_uncertainty_gain=args.plan_uncertainty_gain,
    )
    print()
    print(jeval.markdown_table(ev.report))
    if args.tuned and tuned is None and tuned_method:
        jeval.save_tuned(args.tuned, config, ev.report["methods"][tuned_method])
        print(f"\ntuned DWA setting written to {args.tuned}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(ev.report, f, indent=2)
        print(f"report written to {args.json}")
    if args.plots:
        for p in write_plots(ev, args.plots):
            print(f"plot written to {p}")
    return ev.report


# ---- robustness sweeps (issue 12) ---------------------------------------------------------
def sweep_main(args, policy, config: CorridorConfig) -> dict:
    """The sweep branch of :func:`main` (``--sweep`` or an ``--obstacles`` list)."""
    pad = dataclasses.replace(
        config.without_noise_knobs(),
        n_obstacles=max(args.obstacle_list or [config.n_obstacles]),
    )
    tuned = None
    if any(registry.parse(m).needs_tuning for m in args.method_list) and args.tuned:
        if os.path.isfile(args.tuned):
            try:
                tuned = jeval.load_tuned(args.tuned, pad)
            except (OSError, ValueError) as e:
                raise SystemExit(f"error: --tuned {args.tuned}: {e}") from None
            print(f"dwa-tuned: cached setting from {args.tuned}")
    try:
        report = jeval.evaluate_sweep(
            args.method_list,
            episodes=args.episodes,
            seed=args.seed,
            obstacles=args.obstacle_list,
            sweeps=args.sweep_axes,
            policy=policy,
            config=config,
            estimator=args.estimator,
            tune_layouts=args.tune_layouts,
            tuned=tuned,
            oracle_resolution_m=args.oracle_resolution,
            shield_cfg=args.shield_cfg,  # shield (issue 13): METHOD+shield in a sweep
            shield_margin_m=args.shield_margin,
            kinematic_resolution_m=args.kinematic_resolution,
            plan_uncertainty_gain=args.plan_uncertainty_gain,
            harbour=args.harbour,
        )
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    print()
    print(jeval.sweep_table(report))
    if args.tuned and tuned is None and "params" in report.get("tuning", {}):
        jeval.save_tuned(args.tuned, pad, report["tuning"])
        print(f"\ntuned DWA setting written to {args.tuned}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
        print(f"report written to {args.json}")
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(jeval.results_page([report], command=args.command))
        print(f"results page written to {args.markdown}")
    if args.plots:
        for p in write_sweep_plots(report, args.plots):
            print(f"plot written to {p}")
    return report


def script() -> int:
    """The ``jaxrov-eval`` console script: :func:`main` on ``sys.argv``, exit status 0."""
    main(sys.argv[1:])
    return 0


if __name__ == "__main__":
    main(sys.argv[1:])
