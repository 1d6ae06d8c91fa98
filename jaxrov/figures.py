"""Figures of evaluations and the README's figures.

Above both :mod:`jaxrov.eval` (the protocol, which draws nothing) and :mod:`jaxrov.render`
(drawing, which knows nothing of evaluation), so neither imports the other:

* :func:`write_plots`: an :class:`jaxrov.eval.Evaluation` as ``outcomes.png`` (stacked
  outcome shares per method) and ``trajectories.png`` (every method's path on the first
  layouts, drawn by :func:`jaxrov.render.plot_trajectories`).
* :func:`readme_figures`: the README's ``layout_observation.png``, ``trajectories.png`` and
  ``episode.gif`` (greedy PPO and the paper-form DWA on one evaluation layout).
* :func:`write_sweep_plots`: a sweep's report as success against each condition.

Their commands are :mod:`jaxrov.cli.eval` (``python -m jaxrov.eval``) and
:mod:`jaxrov.cli.figures` (``python -m jaxrov.figures``).
"""

from __future__ import annotations

import math
import os

import jax
import matplotlib.pyplot as plt
import numpy as np

from jaxrov import eval as jeval
from jaxrov import methods as registry
from jaxrov import render, task
from jaxrov.env import CorridorEnv
from jaxrov.export import NumpyPolicy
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
        ax.bar([registry.label(m) for m in methods], v, bottom=bottom, color=colours[o], label=o)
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
            paths[registry.label(m)] = res["paths_ned"][i, : int(res["steps"][i]) + 1]
            outcomes[registry.label(m)] = int(res["outcome"][i])
        solv = "solvable" if ev.solvable is None or ev.solvable[i] else "UNSOLVABLE"
        render.plot_trajectories(
            ev.config,
            layouts,
            paths,
            ax,
            outcomes=outcomes,
            index=i,
            colors=[registry.parse(m).colour for m in with_paths],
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
        pos_std_m=np.float32(0.0),  # the noiseless world's start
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
        values = list(dict.fromkeys(c[a] for c in report["conditions"]))  # as swept
        if a != "harbour":
            values = sorted(values)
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
                color=registry.parse(m).colour,
                label=registry.label(m),
            )
        ax.set_xticks(x, [v if isinstance(v, str) else f"{v:g}" for v in values])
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


if __name__ == "__main__":  # python -m jaxrov.figures: the command, jaxrov.cli.figures
    import runpy

    runpy.run_module("jaxrov.cli.figures", run_name="__main__", alter_sys=True)
