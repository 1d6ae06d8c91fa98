"""Figures of evaluations and the README's figures, and their command lines.

Above both :mod:`jaxrov.eval` (the protocol, which draws nothing) and :mod:`jaxrov.render`
(drawing, which knows nothing of evaluation), so neither imports the other:

* :func:`write_plots`: an :class:`jaxrov.eval.Evaluation` as ``outcomes.png`` (stacked
  outcome shares per method) and ``trajectories.png`` (every method's path on the first
  layouts, drawn by :func:`jaxrov.render.plot_trajectories`).
* :func:`readme_figures`: the README's ``layout_observation.png``, ``trajectories.png`` and
  ``episode.gif`` (greedy PPO and the paper-form DWA on one evaluation layout).
* :func:`eval_main` is ``python -m jaxrov.eval`` (the comparison table, ``--json``,
  ``--plots``); :func:`main` is ``python -m jaxrov.figures`` (the README figures).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Sequence

import jax
import matplotlib

# A figure-making CLI must run headless; the library functions never choose a backend (a
# notebook keeps its inline backend).
if __name__ == "__main__":  # pragma: no cover - exercised through the CLI test
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np

from jaxrov import eval as jeval
from jaxrov import oracle, render, task
from jaxrov.env import CorridorEnv
from jaxrov.export import NumpyPolicy, PolicyFileError, find_policy
from jaxrov.task import CorridorConfig


# ---- an evaluation's figures ----------------------------------------------------------
def write_plots(ev: jeval.Evaluation, out_dir: str, num_layouts: int = 4) -> list[str]:
    """Bar chart of the outcomes and trajectory overlays on the first layouts."""
    # A bare Figure (Agg canvas) instead of pyplot: no global backend switch, so calling
    # this from a notebook leaves its inline plots alone.
    from matplotlib.figure import Figure

    os.makedirs(out_dir, exist_ok=True)
    written = []
    methods = [m for m in ev.report["methods"] if m not in jeval.ORACLES]
    colours = {
        "success": "tab:green",
        "collision": "tab:red",
        "out_of_area": "tab:orange",
        "timeout": "tab:gray",
    }
    fig = Figure(figsize=(1.8 + 1.6 * len(methods), 4))
    ax = fig.subplots()
    bottom = np.zeros(len(methods))
    for o in jeval.OUTCOMES:
        v = np.array([100 * ev.report["methods"][m][o] for m in methods])
        ax.bar([jeval.LABELS[m] for m in methods], v, bottom=bottom, color=colours[o], label=o)
        bottom += v
    ax.set_ylabel("% of episodes")
    ax.set_title(
        f"Outcomes over {ev.report['episodes']} layouts ({ev.report['obstacles']} obstacles)"
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    p = os.path.join(out_dir, "outcomes.png")
    fig.savefig(p, dpi=120)
    written.append(p)

    with_paths = [m for m in methods if "paths_ned" in ev.results.get(m, {})]
    if not with_paths:
        return written
    path_colour = {
        "ppo": "tab:blue",
        "dwa": "tab:red",
        "dwa-tuned": "tab:purple",
        "random": "tab:gray",
    }
    k = min(num_layouts, ev.report["episodes"])
    cols = min(k, 2)
    rows = math.ceil(k / cols)
    fig = Figure(figsize=(5.5 * cols, 6.2 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    layouts = jax.tree_util.tree_map(np.asarray, ev.layouts)
    for i in range(rows * cols):
        ax = axes[i // cols][i % cols]
        if i >= k:
            ax.axis("off")
            continue
        paths, outcomes = {}, {}
        for m in with_paths:
            res = ev.results[m]
            paths[jeval.LABELS[m]] = res["paths_ned"][i, : int(res["steps"][i]) + 1]
            outcomes[jeval.LABELS[m]] = int(res["outcome"][i])
        solv = "solvable" if ev.solvable is None or ev.solvable[i] else "UNSOLVABLE"
        render.plot_trajectories(
            ev.config,
            layouts,
            paths,
            ax,
            outcomes=outcomes,
            index=i,
            colors=[path_colour[m] for m in with_paths],
            title=f"layout {i} (seed {ev.report['seed']}, {solv})",
        )
        # Only the paths in the legend, under the panel (panels sit side by side).
        lines = [h for h in ax.get_lines() if h.get_gid() == "trajectory"]
        ax.legend(
            handles=lines,
            fontsize=8,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.09),
            frameon=False,
        )
    fig.tight_layout()
    p = os.path.join(out_dir, "trajectories.png")
    fig.savefig(p, dpi=110)
    written.append(p)
    return written


# ---- README figures ------------------------------------------------------------------------
def readme_figures(
    outdir,
    *,
    seed: int = 0,
    index: int = 0,
    config: CorridorConfig | None = None,
    policy=None,
    dpi: int = 110,
    gif_dpi: int = 80,
) -> list[str]:
    """Make the README's figures and return their paths.

    * ``layout_observation.png`` (no training needed): layout ``index`` of evaluation seed
      ``seed`` (the layouts ``python -m jaxrov.eval --seed`` uses), the observation at the
      start drawn on the layout, and the same observation as the policy's input vector.
    * with ``policy`` (a ``policy.npz`` path or a loaded :class:`jaxrov.export.NumpyPolicy`;
      its task configuration is then the world): ``trajectories.png``, greedy PPO and the
      paper-form DWA on layout ``index`` (run by :func:`jaxrov.eval.evaluate`, so they are
      the evaluation's own episodes), and ``episode.gif``, the PPO episode animated with
      the grid and rays at each decision.

    Samples layouts with :mod:`jaxrov.env` (imports JAX)."""
    if policy is not None and not hasattr(policy, "jax_logits_fn"):
        policy = NumpyPolicy.load(policy)
    if config is None:
        config = policy.config if policy is not None else CorridorConfig()
    outdir = os.fspath(outdir)
    os.makedirs(outdir, exist_ok=True)
    env = CorridorEnv(config, pool_size=0)
    layouts = env.layouts(seed, index + 1)
    lay = render.layout_arrays(layouts, index)
    obs = task.observe(
        config,
        lay["start_pos_ned"].astype(np.float32),
        np.float32(lay["start_heading_rad"]),
        lay["obstacles_ned"].astype(np.float32),
        lay["obstacle_radii_m"].astype(np.float32),
    )

    fig = plt.figure(figsize=(11.5, 6.2), layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[3.0, 1.0])
    ax_l, ax_o = top.subplots(1, 2)
    render.plot_layout(
        config, lay, ax_l, legend=True, title=f"layout {index} of evaluation seed {seed}"
    )
    render.plot_layout(config, lay, ax_o, legend=False, show_start=False)
    render.plot_observation(
        config, lay["start_pos_ned"], lay["start_heading_rad"], ax=ax_o, obs=obs
    )
    ax_o.set_title("observation at the start: grid cells and rays")
    ax_o.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    n_speed = config.grid_shape[0]
    render.plot_observation_vector(
        config,
        obs,
        bottom.subplots(1, 2 + n_speed, width_ratios=[0.4] + [1.2] * n_speed + [1.6]),
    )
    out = [os.path.join(outdir, "layout_observation.png")]
    fig.savefig(out[0], dpi=dpi)
    plt.close(fig)
    if policy is None:
        return out

    ev = jeval.evaluate(
        ["ppo", "dwa"],
        episodes=index + 1,
        seed=seed,
        policy=policy,
        config=config,
        record_paths=True,
        log=lambda *_: None,
    )
    paths, outcomes = {}, {}
    for m, name in (("ppo", "PPO"), ("dwa", "DWA")):
        res = ev.results[m]
        paths[name] = res["paths_ned"][index, : int(res["steps"][index]) + 1]
        outcomes[name] = int(res["outcome"][index])
    ax = render.plot_trajectories(
        config,
        ev.layouts,
        paths,
        outcomes=outcomes,
        index=index,
        title=f"layout {index} of evaluation seed {seed}",
    )
    out.append(os.path.join(outdir, "trajectories.png"))
    ax.figure.savefig(out[-1], dpi=dpi)
    plt.close(ax.figure)
    ppo_path = paths["PPO"]
    out.append(
        render.animate_episode(
            config,
            lay,
            ppo_path,
            render.headings_from_path(ppo_path, lay["start_heading_rad"]),
            os.path.join(outdir, "episode.gif"),
            outcome=outcomes["PPO"],
            dpi=gif_dpi,
            title=f"PPO, layout {index}",
        )
    )
    return out


def main(argv=None) -> int:
    """``python -m jaxrov.figures``: the README's figures."""
    parser = argparse.ArgumentParser(
        prog="python -m jaxrov.figures",
        description="Write the README's figures: the layout and what the vehicle sees "
        "(layout_observation.png) and, with --policy, PPO and DWA on that layout "
        "(trajectories.png) and the PPO episode animated (episode.gif).",
    )
    parser.add_argument(
        "--out", default="docs/figures", help="output directory (default docs/figures)"
    )
    parser.add_argument("--seed", type=int, default=0, help="evaluation layout seed (default 0)")
    parser.add_argument("--index", type=int, default=0, help="layout index in the seed (default 0)")
    parser.add_argument("--policy", default=None, help="policy.npz (or a run folder holding one)")
    parser.add_argument("--dpi", type=int, default=110, help="resolution of the PNGs (default 110)")
    parser.add_argument(
        "--gif-dpi", type=int, default=80, help="resolution of the GIF (default 80)"
    )
    args = parser.parse_args(argv)
    if args.index < 0:
        parser.error(f"--index must be >= 0, got {args.index}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    for name in ("dpi", "gif_dpi"):
        if not 30 <= getattr(args, name) <= 600:
            parser.error(
                f"--{name.replace('_', '-')} must be in 30..600, got {getattr(args, name)}"
            )
    policy = None
    if args.policy is not None:
        try:
            path = find_policy(args.policy)
        except FileNotFoundError as e:
            parser.error(f"--policy: {e}")
        try:
            policy = NumpyPolicy.load(path)
        except PolicyFileError as e:
            parser.error(f"--policy {path}: {e}")
    for path in readme_figures(
        args.out,
        seed=args.seed,
        index=args.index,
        policy=policy,
        dpi=args.dpi,
        gif_dpi=args.gif_dpi,
    ):
        print(f"wrote {path} ({os.path.getsize(path) / 1024:.0f} KB)")
    return 0


# ---- command line --------------------------------------------------------------------
def parse_eval_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m jaxrov.eval",
        description="Evaluate PPO, DWA, a tuned DWA, a random policy and an oracle on the "
        "same seeded layouts (the paper's PPO-vs-DWA table).",
    )
    ap.add_argument(
        "--compare",
        metavar="METHOD",
        choices=[m for m in jeval.METHODS if m != "ppo"],
        help="compare ppo with METHOD (e.g. dwa): the same as --methods ppo,METHOD",
    )
    ap.add_argument(
        "--methods", help=f"comma-separated list of {', '.join(jeval.METHODS)} (default: ppo,dwa)"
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
        "or one of " + ", ".join(sorted(jeval.D.SWEEP_ALIASES)),
    )
    ap.add_argument(
        "--estimator",
        choices=jeval.ESTIMATORS,
        default="kalman",
        help="sweeps only: the state estimate every method decides from (default kalman)",
    )
    ap.add_argument("--json", help="write the report as JSON to this path")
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
    args.is_sweep = bool(args.sweep) or (
        args.obstacle_list is not None and len(args.obstacle_list) > 1
    )
    args.obstacles = args.obstacle_list[0] if args.obstacle_list and not args.is_sweep else None
    allowed = jeval.SWEEP_METHODS + jeval.ORACLES if args.is_sweep else jeval.METHODS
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
    for name in ("json", "plots"):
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
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="evaluation-world (CorridorConfig) override, e.g. --env position_noise_std_m=0.5",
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
        args.shield_cfg = ShieldConfig(lookahead_steps=args.shield_lookahead, margin_m=margin)
    except ValueError as e:
        errors.append(f"--shield-lookahead/--shield-margin: {e}")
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


def eval_main(argv: Sequence[str] | None = None) -> dict:
    """``python -m jaxrov.eval``: the paper's table for the chosen methods (see
    :mod:`jaxrov.eval`), with ``--json`` and ``--plots``."""
    args = parse_eval_args(argv)

    # Everything a user can get wrong is checked here, before any compilation.
    policy = None
    if any(m.removesuffix(jeval.SHIELD_SUFFIX).startswith("ppo") for m in args.method_list):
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
    config = policy.config if policy is not None else CorridorConfig()
    if args.is_sweep:
        return sweep_main(args, policy, config)
    if args.obstacles is not None:
        try:
            config = dataclasses.replace(config, n_obstacles=args.obstacles)
        except ValueError as e:
            raise SystemExit(f"error: --obstacles {args.obstacles}: {e}") from None
    if args.env_overrides:  # shield (issue 13): e.g. position noise for the shield's estimate
        try:
            config = dataclasses.replace(config, **args.env_overrides)
        except (TypeError, ValueError) as e:
            raise SystemExit(f"error: --env {args.env_overrides}: {e}") from None
    tuned = None
    if "dwa-tuned" in args.method_list and args.tuned and os.path.isfile(args.tuned):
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
    if args.tuned and tuned is None and "dwa-tuned" in ev.report["methods"]:
        jeval.save_tuned(args.tuned, config, ev.report["methods"]["dwa-tuned"])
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
    """The sweep branch of :func:`eval_main` (``--sweep`` or an ``--obstacles`` list)."""
    pad = dataclasses.replace(config, n_obstacles=max(args.obstacle_list or [config.n_obstacles]))
    pad = dataclasses.replace(
        pad, position_noise_std_m=0.0, heading_noise_std_rad=0.0, current_max_mps=0.0
    )
    tuned = None
    if any(m.startswith("dwa-tuned") for m in args.method_list) and args.tuned:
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
    if args.plots:
        for p in write_sweep_plots(report, args.plots):
            print(f"plot written to {p}")
    return report


SWEEP_COLOURS = {
    "ppo": "tab:blue",
    "dwa": "tab:red",
    "dwa-tuned": "tab:purple",
    "random": "tab:gray",
    "ppo-truth": "lightsteelblue",
    "dwa-tuned-truth": "thistle",
    # shielded methods: their own colours (the colour cycle would repeat PPO's blue)
    "ppo+shield": "tab:cyan",
    "dwa+shield": "salmon",
    "dwa-tuned+shield": "mediumorchid",
    "random+shield": "silver",
    "ppo+plan": "tab:green",
    "ppo+plan+shield": "darkgreen",
}


def write_sweep_plots(report: dict, out_dir: str, name: str = "robustness.png") -> list[str]:
    """Success (95 % Wilson intervals) against each sweep axis, methods side by side.

    One panel per axis (``obstacles`` and each ``--sweep``); at each value of the axis the
    episodes of every condition with that value are pooled (the other axes marginalised),
    and the interval is the Wilson interval of the pooled counts."""
    from matplotlib.figure import Figure

    os.makedirs(out_dir, exist_ok=True)
    methods = [m for m in report["methods"] if m not in jeval.ORACLES]
    axes_names = ["obstacles", *report["sweeps"]]
    axes_names = [a for a in axes_names if len({c[a] for c in report["conditions"]}) > 1] or [
        "obstacles"
    ]
    fig = Figure(figsize=(1.0 + 4.2 * len(axes_names), 4.0))
    axs = fig.subplots(1, len(axes_names), squeeze=False)[0]
    width = 0.8 / max(1, len(methods))
    for ax, a in zip(axs, axes_names, strict=True):
        values = sorted({c[a] for c in report["conditions"]})
        x = np.arange(len(values))
        for j, m in enumerate(methods):
            k = np.array(
                [
                    sum(
                        c["methods"][m]["counts"]["success"]
                        for c in report["conditions"]
                        if c[a] == v
                    )
                    for v in values
                ]
            )
            n = np.array(
                [
                    sum(
                        sum(c["methods"][m]["counts"].values())
                        for c in report["conditions"]
                        if c[a] == v
                    )
                    for v in values
                ]
            )
            p = 100 * k / n
            ci = (
                np.array(
                    [jeval.wilson_interval(int(kk), int(nn)) for kk, nn in zip(k, n, strict=True)]
                )
                * 100
            )
            ax.bar(
                x + (j - (len(methods) - 1) / 2) * width,
                p,
                width,
                yerr=np.stack([p - ci[:, 0], ci[:, 1] - p]),
                capsize=3,
                color=SWEEP_COLOURS.get(m, None),
                label=jeval.LABELS.get(m, m),
            )
        ax.set_xticks(x, [f"{v:g}" for v in values])
        ax.set_xlabel(a)
        ax.set_ylim(0, 100)
        ax.set_ylabel("success % (95 % Wilson)")
        ax.grid(axis="y", alpha=0.3)
    axs[-1].legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
    fig.suptitle(
        f"Success over {report['episodes']} layouts per condition, estimator "
        f"{report['estimator']} (other axes pooled)",
        fontsize=10,
    )
    fig.tight_layout()
    path = os.path.join(out_dir, name)
    fig.savefig(path, dpi=120)
    return [path]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
