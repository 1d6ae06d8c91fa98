"""Hyperparameter grids x seeds in one compiled program: the bookkeeping around
:mod:`jaxrov.ppo`'s traced hyperparameters (:class:`jaxrov.hparams.HParams`).

    python -m jaxrov.ppo --sweep lr=3e-4,1e-3 --sweep ent_coef=0,0.01 --num-seeds 4

trains the 2 x 2 grid with 4 seeds per point, 16 *members*, in one program and one run
folder. Member ``m = g * K + s`` is grid point ``g`` (the cartesian product of the
``--sweep`` values, the first flag outermost) with seed ``config.seed + s``: every point
starts from the same K initialisations and sees the same layouts, so the points are
compared on common random numbers. A sweep of one point is the plain run, bit for bit.

The run folder is the plain run's (``config.json`` with a ``sweep`` entry, ``checkpoints/``
of the whole member batch, resumable), and:

* ``metrics.jsonl``/``.csv``: one row per update and member, carrying ``member``, ``point``,
  ``seed`` and the member's swept values as ``hp_<name>`` (``hp_lr``: the base learning
  rate; the metric ``lr`` stays the update's annealed rate);
* ``sweep_curves.png``: the training curves per grid point, the mean over its seeds with a
  min-max band;
* ``policies/member<m>.npz``: every member's policy; ``policy.npz``: the best member's
  (:data:`BEST_RULE`);
* ``summary.json``: every member (values, seed, curve statistics, greedy evaluation, policy
  file) and every point (mean and spread over its seeds), and the best member.

Only :data:`jaxrov.hparams.HPARAM_FIELDS` can be swept: every other field changes shapes or
control flow, so it is compiled in (one job per value). Parsing and checks here are pure
Python, so the CLI rejects a bad grid before JAX starts.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import warnings
from collections.abc import Sequence

import numpy as np

from jaxrov.hparams import HPARAM_FIELDS, grid_configs
from jaxrov.ppo import PPOConfig
from jaxrov.run_config import RunConfig

BEST_RULE = (
    "highest final greedy success on the held-out layouts, ties by greedy return, then the "
    "lower member index (an interrupted run, not evaluated: the final training success, "
    "mean over the last chunk); the winner's held-out figure is selection-biased upward"
)
MEMBER_KEYS = ("member", "point")
HP_PREFIX = (
    "hp_"  # a row's swept values: hp_lr, hp_ent_coef, ... (the metric lr is the annealed rate)
)


def parse_sweep(specs: Sequence[str]) -> dict[str, tuple[float, ...]]:
    """``["lr=3e-4,1e-3", "ent_coef=0,0.01"]`` -> ``{"lr": (3e-4, 1e-3), "ent_coef": (0.0,
    0.01)}``, in the order given. ``ValueError`` (what was wrong, what is expected) for a
    malformed spec, a name given twice, an unknown or compiled-in field, a non-number or a
    repeated value."""
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    sweep: dict[str, tuple[float, ...]] = {}
    for spec in specs:
        name, sep, values = spec.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name or not values.strip():
            raise ValueError(f"--sweep expects NAME=V1,V2,..., got {spec!r}")
        if name not in fields:
            raise ValueError(
                f"--sweep {spec!r}: unknown PPO option {name!r}; sweepable: {list(HPARAM_FIELDS)}"
            )
        if name not in HPARAM_FIELDS:
            raise ValueError(
                f"--sweep {spec!r}: {name} cannot vary within one program (it changes shapes or "
                f"control flow, so it is compiled in: run one job per value); sweepable: "
                f"{list(HPARAM_FIELDS)}"
            )
        if name in sweep:
            raise ValueError(f"--sweep {name} given twice; give all its values in one flag")
        vals = []
        for v in values.split(","):
            try:
                x = float(v)
            except ValueError:
                raise ValueError(f"--sweep {name}: {v.strip()!r} is not a number") from None
            if not math.isfinite(x):
                raise ValueError(f"--sweep {name}: {v.strip()!r} is not a finite number")
            vals.append(x)
        if len(set(vals)) != len(vals):
            raise ValueError(f"--sweep {name}: repeated value in {values!r}")
        sweep[name] = tuple(vals)
    return sweep


def grid_points(sweep: dict[str, Sequence[float]]) -> list[dict[str, float]]:
    """The cartesian product of the swept values, the first name outermost."""
    names = list(sweep)
    return [dict(zip(names, vals, strict=True)) for vals in itertools.product(*sweep.values())]


def sweep_config(config: PPOConfig, sweep: dict[str, Sequence[float]]) -> PPOConfig:
    """The configuration the grid's program is built from, every point checked
    (:func:`jaxrov.hparams.grid_configs`). A swept ``max_grad_norm`` sets the configuration's to
    the grid's largest, so gradient clipping is compiled in whenever a point clips."""
    if "max_grad_norm" in sweep:
        config = dataclasses.replace(config, max_grad_norm=max(sweep["max_grad_norm"]))
    grid_configs(config, grid_points(sweep))
    return config


def point_label(point: dict[str, float]) -> str:
    return " ".join(f"{k}={v:g}" for k, v in point.items())


@dataclasses.dataclass(frozen=True)
class Members:
    """Who is who on the member axis of a sweep (or of a plain run: ``sweep`` empty, one
    member per seed)."""

    config: PPOConfig
    sweep: dict

    @property
    def points(self) -> list[dict[str, float]]:
        return grid_points(self.sweep) if self.sweep else [{}]

    @property
    def count(self) -> int:
        return len(self.points) * self.config.num_seeds

    def header(self) -> tuple[str, ...]:
        """The row keys a sweep adds (none for a plain run: its rows stay as they were)."""
        return (*MEMBER_KEYS, *(HP_PREFIX + k for k in self.sweep)) if self.sweep else ()

    def fields(self, m: int) -> dict:
        """Member ``m``'s row fields: ``seed`` (and for a sweep member, point, values)."""
        g, s = divmod(m, self.config.num_seeds)
        out = {"seed": self.config.seed + s}
        if self.sweep:
            out.update(member=m, point=g, **{HP_PREFIX + k: v for k, v in self.points[g].items()})
        return out


def best_member(evals: Sequence[dict | None], final_success: Sequence[float]) -> int:
    """The member :data:`BEST_RULE` picks."""
    if all(e is not None for e in evals):
        keys = [(e["success"], e["return_mean"], -m) for m, e in enumerate(evals)]
    else:
        keys = [
            (s if math.isfinite(s) else -math.inf, 0.0, -m) for m, s in enumerate(final_success)
        ]
    return max(range(len(keys)), key=lambda m: keys[m])


def final_success(rows: Sequence[dict], member: int, last: int, key: str = "member") -> float:
    """Mean training success of ``member`` over its ``last`` rows (NaN if none finished)."""
    v = [r["arrival_success_mean"] for r in rows if r[key] == member][-last:]
    v = [x for x in v if x is not None]
    return float(np.mean(v)) if v else math.nan


def plot_comparison(run_dir: str, rows: Sequence[dict], members: Members) -> str | None:
    """``sweep_curves.png``: success and return vs env steps per grid point (the mean over
    its seeds, a min-max band over them)."""
    if not rows:
        return None
    from matplotlib import colormaps
    from matplotlib.figure import Figure  # no pyplot: leaves a notebook's backend alone

    points = members.points
    cmap = colormaps["tab10" if len(points) <= 10 else "tab20"]
    fig = Figure(figsize=(12, 4.4))
    axes = fig.subplots(1, 2)
    for ax, key in zip(axes, ("arrival_success_mean", "episode_return_mean"), strict=True):
        for g, point in enumerate(points):
            by_update: dict[int, list[float]] = {}
            for r in rows:
                if r["point"] == g:
                    by_update.setdefault(r["env_steps"], []).append(
                        np.nan if r[key] is None else r[key]
                    )
            x = np.asarray(sorted(by_update), np.float64) / 1e6
            y = np.asarray([by_update[k] for k in sorted(by_update)], np.float64)
            with warnings.catch_warnings():  # all-NaN updates stay gaps
                warnings.simplefilter("ignore", RuntimeWarning)
                lo, mean, hi = np.nanmin(y, 1), np.nanmean(y, 1), np.nanmax(y, 1)
            colour = cmap(g % cmap.N)
            if y.shape[1] > 1:
                ax.fill_between(x, lo, hi, color=colour, alpha=0.18, lw=0)
            ax.plot(x, mean, color=colour, lw=1.4, label=point_label(point))
        ax.set_xlabel("environment steps per member (millions)")
        ax.set_title(key)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.02, 1.02)
    k = members.config.num_seeds
    fig.suptitle(
        f"{len(points)} grid point(s) x {k} seed(s): mean over seeds"
        + (", band min-max" if k > 1 else ""),
        fontsize=10,
    )
    axes[1].legend(fontsize=7, loc="lower right", ncol=2 if len(points) > 8 else 1)
    fig.tight_layout()
    path = os.path.join(run_dir, "sweep_curves.png")
    fig.savefig(path, dpi=110)
    return path


def point_summary(member_rows: Sequence[dict], members: Members) -> list[dict]:
    """Per grid point: its values and the mean / std / min / max over its seeds of the
    greedy success and return and of the final training success."""
    out = []
    k = members.config.num_seeds
    for g, point in enumerate(members.points):
        ms = member_rows[g * k : (g + 1) * k]
        entry = {"point": g, "hparams": point, "members": [m["member"] for m in ms]}
        stats = {
            "greedy_success": [m["greedy_eval"]["success"] for m in ms if m["greedy_eval"]],
            "greedy_return": [m["greedy_eval"]["return_mean"] for m in ms if m["greedy_eval"]],
            "final_train_success": [m["final_train_success"] for m in ms],
        }
        for name, v in stats.items():
            v = np.asarray([x for x in v if x is not None and math.isfinite(x)], np.float64)
            entry[name] = (
                {
                    "mean": float(v.mean()),
                    "std": float(v.std()),
                    "min": float(v.min()),
                    "max": float(v.max()),
                }  # fmt: skip
                if v.size
                else None
            )
        out.append(entry)
    return out


def summary_lines(summary: dict) -> list[str]:
    """A table per grid point for the log, then the best member."""
    lines = [
        f"\nSweep: {len(summary['points'])} point(s) x {summary['num_seeds']} seed(s) = "
        f"{len(summary['members'])} members in one program"
    ]
    width = max(len(point_label(p["hparams"])) for p in summary["points"])
    lines.append(
        f"  {'point':<{width}}  train success (final)   greedy success (held-out)   greedy return"
    )
    for p in summary["points"]:
        t, s, r = p["final_train_success"], p["greedy_success"], p["greedy_return"]

        def f(x, digits=3):
            return (
                "      -      " if x is None else f"{x['mean']:.{digits}f} ± {x['std']:.{digits}f}"
            )

        lines.append(
            f"  {point_label(p['hparams']):<{width}}  {f(t):>21}   {f(s):>25}   {f(r, 2):>13}"
        )
    b = summary["best"]
    lines.append(
        f"Best member {b['member']} ({point_label(b['hparams'])}, seed {b['seed']}) -> policy.npz; "
        f"rule: {BEST_RULE}"
    )
    return lines
