"""The training run around :mod:`jaxrov.ppo`: run folder, progress, checkpoints, export, CLI.

``python -m jaxrov.ppo`` (or ``python -m jaxrov.train``) runs :func:`main`, which builds a
:class:`jaxrov.ppo.PPOConfig` from a preset and flags, picks the CPU devices
(:mod:`jaxrov.devices`) and calls :func:`train`:

1. the run folder (``config.json``; with ``resume`` the saved configuration and the latest
   orbax checkpoint, :class:`Checkpointer`);
2. the chunked loop: ``trainer.run_chunk`` scans ``updates_per_chunk`` updates in one
   jitted call; each chunk's per-update metrics are appended to ``metrics.jsonl``/``.csv``
   and handed to ``progress_fn(env_steps, metrics)`` (default: one log line with
   throughput, success, return, KL and ETA); checkpoints every ``checkpoint_every`` chunks
   (``latest/`` and ``best/``);
3. the end: ``training_curves.png``, ``policy.npz`` per seed (:mod:`jaxrov.export`), a
   greedy evaluation on held-out layouts (:func:`jaxrov.rollout.evaluate_greedy`) and
   ``summary.json``.

The corridor task comes in here (and only here): :func:`cached_trainer` builds the
:class:`jaxrov.env.CorridorEnv` for a configuration and keeps its compiled trainer.
"""

from __future__ import annotations

import argparse
import ast
import csv
import dataclasses
import datetime
import functools
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np

from jaxrov import env as env_mod
from jaxrov import export, rollout, task
from jaxrov.devices import auto_cpu_devices, device_note, use_cpu_devices
from jaxrov.networks import ActorLogits, actor_layers
from jaxrov.ppo import PRESETS, PPOConfig, TrainState, make_config, make_train, seed_slice


class Checkpointer:
    """Orbax checkpoints of the :class:`TrainState` under ``run/checkpoints``: ``latest/``
    keeps the last ``keep`` and ``best/`` the one with the highest training success."""

    def __init__(self, run_dir: str, keep: int):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        root = os.path.join(os.path.abspath(run_dir), "checkpoints")
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        self.latest = ocp.CheckpointManager(os.path.join(root, "latest"), options=opts)
        best_opts = ocp.CheckpointManagerOptions(
            max_to_keep=1, create=True, best_fn=lambda m: m["arrival_success_mean"], best_mode="max"
        )
        self.best = ocp.CheckpointManager(os.path.join(root, "best"), options=best_opts)

    def save(self, step: int, ts: TrainState, meta: dict, success: float | None):
        ocp = self.ocp
        args = ocp.args.Composite(state=ocp.args.StandardSave(ts), meta=ocp.args.JsonSave(meta))
        if step not in self.latest.all_steps():
            self.latest.save(step, args=args)
        if success is not None and math.isfinite(success) and step not in self.best.all_steps():
            self.best.save(step, args=args, metrics={"arrival_success_mean": float(success)})

    def best_metric(self) -> float | None:
        step = self.best.best_step()
        if step is None:
            return None
        args = self.ocp.args.Composite(meta=self.ocp.args.JsonRestore())
        meta = self.best.restore(step, args=args)
        return meta["meta"].get("arrival_success_mean")

    def wait(self):
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def restore(self, template: TrainState, which: str = "latest", step: int | None = None):
        """Restore onto ``template``'s structure, dtypes and shardings. -> (state, meta)."""
        ocp = self.ocp
        mngr = self.latest if which == "latest" else self.best
        step = (
            step
            if step is not None
            else (mngr.latest_step() if which == "latest" else mngr.best_step())
        )
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint in {mngr.directory}")
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
        out = mngr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return out["state"], out["meta"]

    def close(self):
        self.wait()
        self.latest.close()
        self.best.close()


def _json_value(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _write_metrics(run_dir: str, rows: list[dict], header: Sequence[str], first: bool):
    with open(os.path.join(run_dir, "metrics.jsonl"), "a") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    path = os.path.join(run_dir, "metrics.csv")
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(header))
        if first:
            w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r[k]) for k in header})


def read_metrics(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_curves(run_dir: str, rows: list[dict]) -> str | None:
    """The paper's two training figures (success rate and return vs env steps) in one PNG."""
    if not rows:
        return None
    # A bare Figure (Agg canvas) instead of pyplot: no global backend switch, so calling
    # this from a notebook leaves its inline plots alone.
    from matplotlib.figure import Figure

    seeds = sorted({r["seed"] for r in rows})
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for ax, key, title in (
        (axes[0], "arrival_success_mean", "arrival_success_mean"),
        (axes[1], "episode_return_mean", "episode_return_mean"),
    ):
        for s in seeds:
            pts = [(r["env_steps"], r[key]) for r in rows if r["seed"] == s and r[key] is not None]
            if pts:
                x, y = zip(*pts, strict=True)
                ax.plot(
                    np.asarray(x) / 1e6,
                    y,
                    lw=1.0,
                    alpha=0.8 if len(seeds) == 1 else 0.5,
                    label=f"seed {s}" if len(seeds) > 1 else None,
                )
        ax.set_xlabel("environment steps (millions)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.02, 1.02)
    if len(seeds) > 1:
        axes[0].legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(run_dir, "training_curves.png")
    fig.savefig(path, dpi=110)
    return path


def curve_summary(values: Sequence[float | None]) -> dict:
    """Mean / median / min / max of a curve (the paper's statistics), ignoring gaps."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": None, "median": None, "min": None, "max": None}
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def _fmt_time(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


# Fields that do not change the compiled program: runs differing only in these share one
# trainer (and its compilations) within a process, e.g. a run and its resumption.
RUN_ONLY_FIELDS = ("seed", "checkpoint_every", "keep_checkpoints", "eval_layouts", "eval_seed")
_TRAINERS: dict = {}


def make_env_config(env_overrides: dict) -> task.CorridorConfig:
    """The default :class:`CorridorConfig` with field overrides (unknown names: ValueError)."""
    fields = {f.name for f in dataclasses.fields(task.CorridorConfig)}
    unknown = sorted(set(env_overrides) - fields)
    if unknown:
        raise ValueError(f"unknown environment option(s) {unknown}; known: {sorted(fields)}")
    return dataclasses.replace(task.CorridorConfig(), **env_overrides)


def make_env(config: PPOConfig, env_cfg: task.CorridorConfig):
    """``(env, env_params)`` of the training world: ``env_cfg`` as it is, or with
    ``config.disturbance == "robust"`` the randomised harbour (issue 12): the config's knobs
    must be off, the obstacle arrays are padded to the range's top (the saved policy keeps
    ``env_cfg``), every episode draws its conditions from ``disturbance.robust_params()`` and
    the observation is built from the Kalman estimate (``estimator.EstimatorParams()``)."""
    if config.disturbance == "none":
        env = env_mod.CorridorEnv(env_cfg, pool_size=config.pool_size)
        return env, env.default_params
    from jaxrov import disturbance, estimator

    dist = disturbance.robust_params()
    k_max = int(dist.obstacle_count[1])
    # 64 placement candidates (not 32): at 20 obstacles one layout in ~16 000 finds no spot
    # for its last obstacle with 32, and the pool refuses broken layouts.
    padded = dataclasses.replace(
        env_cfg,
        n_obstacles=max(k_max, env_cfg.n_obstacles),
        candidates_per_obstacle=max(64, env_cfg.candidates_per_obstacle),
    )
    env = env_mod.CorridorEnv(padded, pool_size=0)
    params = env.with_disturbance(env.default_params, dist, estimator.EstimatorParams())
    if config.pool_size == 0:
        return env, params
    key = jax.random.fold_in(jax.random.PRNGKey(env.pool_seed), env_mod.POOL_STREAM)
    return env, env.with_reset_pool(params, key, config.pool_size)


def cached_trainer(config: PPOConfig, env_cfg: task.CorridorConfig, devices: Sequence):
    """``(env, env_params, trainer)`` for a run; runs that differ only in
    :data:`RUN_ONLY_FIELDS` share one (the last four are kept)."""
    devices = tuple(devices)
    key = (
        dataclasses.replace(config, **{f: getattr(PPOConfig, f) for f in RUN_ONLY_FIELDS}),
        env_cfg,
        devices,
    )
    if key not in _TRAINERS:
        if len(_TRAINERS) >= 4:  # bound the memory held by compiled programs
            _TRAINERS.pop(next(iter(_TRAINERS)))
        env, env_params = make_env(config, env_cfg)
        _TRAINERS[key] = (env, env_params, make_train(config, env, env_params, list(devices)))
    return _TRAINERS[key]


class ResumeError(ValueError):
    """A run folder that cannot be resumed (the CLI reports it as a usage error)."""


ROW_KEYS = ("update", "seed", "env_steps", "steps_per_s")


def _run_dir(out: str | None, resume: str | None) -> str:
    if resume is not None:
        return resume
    run_dir = out or os.path.join("runs", datetime.datetime.now().strftime("ppo-%Y%m%d-%H%M%S"))
    if os.path.exists(os.path.join(run_dir, "config.json")):
        raise FileExistsError(
            f"{run_dir} already holds a run; pass --resume {run_dir} to "
            "continue it or choose another --out"
        )
    return run_dir


def _restore(ckpt: Checkpointer, trainer, ts, run_dir: str, header, log) -> tuple:
    """The latest checkpoint of ``run_dir`` placed for ``trainer``, and the metric rows
    up to it (rows written after it, by a run stopped mid-way, are dropped)."""
    try:
        ts, meta = ckpt.restore(ts)
    except ValueError as e:  # orbax: the saved tree differs from this version's state
        raise ResumeError(
            f"--resume {run_dir}: its checkpoint does not match this version's training "
            "state (written by an older jaxrov, whose optimiser state had another layout?); "
            f"start a new run. Orbax said: {str(e).strip().splitlines()[0]}"
        ) from e
    log(f"resumed {run_dir} at update {int(meta['update'])} ({int(meta['env_steps']):,} env steps)")
    rows = [r for r in read_metrics(run_dir) if r["update"] < int(meta["update"])]
    for name in ("metrics.jsonl", "metrics.csv"):
        p = os.path.join(run_dir, name)
        if os.path.exists(p):
            os.remove(p)
    if rows:
        _write_metrics(run_dir, rows, header, first=True)
    return trainer.place(ts), rows


def log_progress(log: Callable[[str], None], total_steps: int, t_start: float):
    """The default ``progress_fn``: one line per chunk (steps, throughput, success, return,
    KL, ETA). ``metrics`` holds the chunk's per-update arrays ``(updates, seeds)`` plus
    ``steps_per_s`` (this chunk) and ``steps_per_s_session`` (since the run (re)started)."""

    def progress(env_steps: int, metrics: dict) -> None:
        succ = float(np.nanmean(metrics["arrival_success_mean"]))
        ret = float(np.nanmean(metrics["episode_return_mean"]))
        eta = (total_steps - env_steps) / max(metrics["steps_per_s_session"], 1e-9)
        log(
            f"[{_fmt_time(time.time() - t_start)}] steps {env_steps:>11,} "
            f"({100 * env_steps / total_steps:5.1f}%)  {metrics['steps_per_s']:>9,.0f} steps/s  "
            f"success {succ:6.3f}  return {ret:7.2f}  kl {float(np.mean(metrics['kl'])):.4f}  "
            f"ETA {_fmt_time(eta)}"
        )

    return progress


def train(
    config: PPOConfig,
    env_overrides: dict | None = None,
    out: str | None = None,
    resume: str | None = None,
    log: Callable[[str], None] = print,
    devices: Sequence | None = None,
    stop_after_chunks: int | None = None,
    progress_fn: Callable[[int, dict], None] | None = None,
) -> dict:
    """Run PPO end to end and write the run folder. Returns a dict with the run folder, the
    curves' summary and the greedy evaluation. ``resume``: a run folder to continue (its
    saved configuration is used; ``config`` may only raise ``total_steps``).
    ``stop_after_chunks``: stop (with a checkpoint) after that many chunks in this call, as a
    time-boxed job or Ctrl-C does; the run folder can then be resumed. ``progress_fn(env
    steps, metrics)`` is called after every chunk (default :func:`log_progress`)."""
    env_overrides = dict(env_overrides or {})
    devices = list(devices if devices is not None else jax.devices())
    config.validate(len(devices))
    env_cfg = make_env_config(env_overrides)
    run_dir = _run_dir(out, resume)
    os.makedirs(run_dir, exist_ok=True)
    resolved = {
        "ppo": dataclasses.asdict(config),
        "env_overrides": env_overrides,
        "env": export.config_to_dict(env_cfg),
        "devices": [str(d) for d in devices],
        "batch_size": config.batch_size,
        "minibatch_size": config.minibatch_size,
        "num_updates": config.num_updates,
    }

    def write_config():
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(resolved, f, indent=2)

    if resume is None:
        write_config()
    t_start = time.time()
    env, env_params, trainer = cached_trainer(config, env_cfg, devices)
    header = [*ROW_KEYS, *trainer.metric_names]
    ts = trainer.init(jax.random.PRNGKey(config.seed))
    ckpt = Checkpointer(run_dir, config.keep_checkpoints)
    rows = []
    if resume is not None:
        ts, rows = _restore(ckpt, trainer, ts, run_dir, header, log)
        write_config()  # only once the run is known to continue (a new total_steps)

    done_updates = int(np.asarray(ts.update_step).reshape(-1)[0])
    total, k_seeds, chunk_n = config.num_updates, config.num_seeds, config.updates_per_chunk
    progress_fn = progress_fn or log_progress(log, total * config.batch_size, t_start)
    log(
        f"PPO on {env.name}: {config.num_envs} envs x {config.num_steps} steps = "
        f"{config.batch_size} per update, {total} updates ({total * config.batch_size:,} env "
        f"steps), {k_seeds} seed(s), {device_note(config, len(devices))} -> {run_dir}"
    )
    compile_s, n_chunks, session_steps = None, 0, 0
    best_success = ckpt.best_metric()
    t_loop = time.time()
    interrupted = False
    while done_updates < total:
        t0 = time.time()
        try:
            ts, metrics = trainer.run_chunk(ts, chunk_n)
            metrics = jax.tree_util.tree_map(np.asarray, metrics)
        except KeyboardInterrupt:
            # The chunk in flight is lost; the state before it is still valid.
            log(f"interrupted: saving update {done_updates}; continue with --resume {run_dir}")
            interrupted = True
            break
        dt = time.time() - t0
        compile_s = dt if compile_s is None else compile_s  # includes the first run time
        steps = chunk_n * config.batch_size * k_seeds
        session_steps += steps
        new_rows = [
            {
                "update": done_updates + i,
                "seed": config.seed + s,
                "env_steps": (done_updates + i + 1) * config.batch_size,
                "steps_per_s": round(steps / dt, 1),
                **{k: _json_value(metrics[k][i, s]) for k in trainer.metric_names},
            }
            for i in range(chunk_n)
            for s in range(k_seeds)
        ]
        _write_metrics(run_dir, new_rows, header, first=not rows)
        rows.extend(new_rows)
        done_updates += chunk_n
        n_chunks += 1
        progress_fn(
            done_updates * config.batch_size,
            {
                **metrics,
                "steps_per_s": steps / dt,
                "steps_per_s_session": session_steps / k_seeds / (time.time() - t_loop),
            },
        )
        succ = float(np.nanmean(metrics["arrival_success_mean"]))
        stop = stop_after_chunks is not None and n_chunks >= stop_after_chunks
        if (
            (config.checkpoint_every and n_chunks % config.checkpoint_every == 0)
            or done_updates >= total
            or stop
        ):
            is_best = math.isfinite(succ) and (best_success is None or succ > best_success)
            ckpt.save(
                done_updates,
                ts,
                {
                    "update": done_updates,
                    "env_steps": done_updates * config.batch_size,
                    "arrival_success_mean": _json_value(succ),
                },
                succ if is_best else None,
            )
            best_success = succ if is_best else best_success
        if stop:
            interrupted = True
            break
    if interrupted and (ckpt.latest.latest_step() or 0) < done_updates:
        ckpt.save(
            done_updates,
            ts,
            {
                "update": done_updates,
                "env_steps": done_updates * config.batch_size,
                "arrival_success_mean": None,
            },
            None,
        )
    ckpt.close()
    train_s = time.time() - t_start
    result = _finish(config, trainer, env_cfg, ts, rows, run_dir, done_updates, interrupted, log)
    result.update(train_seconds=train_s, first_chunk_seconds=compile_s)
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(result, f, indent=2, default=str)
    _log_summary(result, config, train_s, compile_s, log)
    result["state"] = ts  # not in summary.json: the final TrainState, for notebooks and tests
    result["interrupted"] = interrupted
    return result


def _finish(config, trainer, env_cfg, ts, rows, run_dir, done_updates, interrupted, log):
    """Curves, one ``policy.npz`` per seed (``policy.npz``: the best one) and the greedy
    evaluation of each (skipped when the run was interrupted: it is meant to be resumed)."""
    k_seeds = config.num_seeds
    plot_curves(run_dir, rows)
    actor_fn = ActorLogits(trainer.actor, config.obs_clip)
    evals, paths = [], []
    for s in range(k_seeds):
        params = seed_slice(ts.params, s)
        stats = seed_slice(ts.obs_stats, s)
        res = (
            None
            if interrupted
            else rollout.evaluate_greedy(
                actor_fn,
                (params["actor"], stats),
                trainer.env,
                trainer.env_params,
                config.eval_layouts,
                config.eval_seed,
            )
        )
        evals.append(res)
        name = "policy.npz" if k_seeds == 1 else f"policy_seed{config.seed + s}.npz"
        info = {
            "run": os.path.abspath(run_dir),
            "seed": config.seed + s,
            "env_steps": done_updates * config.batch_size,
            "greedy_eval": res,
        }
        paths.append(
            export.save_policy(
                os.path.join(run_dir, name),
                actor_layers(jax.device_get(params["actor"])),
                np.asarray(stats.mean),
                np.asarray(stats.var),
                env_cfg,
                obs_clip=config.obs_clip,
                info=info,
            )
        )
    if k_seeds > 1:
        # policy.npz: the seed with the best final training success (not chosen on the
        # held-out evaluation, which stays an unbiased estimate).
        last_succ = [
            np.nanmean(
                [r["arrival_success_mean"] or np.nan for r in rows if r["seed"] == config.seed + s][
                    -config.updates_per_chunk :
                ]
            )
            for s in range(k_seeds)
        ]
        best = int(np.nanargmax(last_succ)) if np.any(np.isfinite(last_succ)) else 0
        shutil.copyfile(paths[best], os.path.join(run_dir, "policy.npz"))
    summary = {}
    for s in range(k_seeds):
        sr = [r for r in rows if r["seed"] == config.seed + s]
        summary[config.seed + s] = {
            "arrival_success_mean": curve_summary([r["arrival_success_mean"] for r in sr]),
            "episode_return_mean": curve_summary([r["episode_return_mean"] for r in sr]),
        }
    return {
        "run_dir": run_dir,
        "env_steps": done_updates * config.batch_size,
        "curves": summary,
        "greedy_eval": evals,
    }


def _log_summary(result, config, train_s, compile_s, log):
    log(
        f"\nTraining: {result['env_steps']:,} env steps x {config.num_seeds} seed(s) in "
        f"{_fmt_time(train_s)} (first chunk incl. compilation {compile_s or 0:.1f} s)"
    )
    for s, cs in result["curves"].items():
        for key in ("arrival_success_mean", "episode_return_mean"):
            c = cs[key]
            if c["mean"] is not None:
                log(
                    f"  seed {s} {key:<21} mean {c['mean']:7.3f}  median {c['median']:7.3f}  "
                    f"min {c['min']:7.3f}  max {c['max']:7.3f}"
                )
    for s, res in enumerate(result["greedy_eval"]):
        if res is None:
            continue
        log(
            f"Greedy evaluation, seed {config.seed + s}, {res['episodes']} held-out layouts "
            f"(layout seed {res['seed']}): success {res['success']:.3f}  collision "
            f"{res['collision']:.3f}  out-of-area {res['out_of_area']:.3f}  timeout "
            f"{res['timeout']:.3f}  return {res['return_mean']:.2f}"
        )
    log(
        f"Run folder: {result['run_dir']} (policy.npz, metrics.jsonl/csv, training_curves.png, "
        "checkpoints/, config.json, summary.json)"
    )


# ---------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------


def _parse_bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")


def _parse_int_tuple(s: str) -> tuple:
    try:
        return tuple(int(x) for x in s.split(",") if x.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from e


def _parse_int(s: str) -> int:
    # Accept 1e6 / 1_000_000 for step counts.
    try:
        return int(s.replace("_", ""))
    except ValueError:
        try:
            f = float(s)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from e
        if not f.is_integer():
            raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None
        return int(f)


def _env_override(s: str):
    if "=" not in s:
        raise argparse.ArgumentTypeError(f"--env expects KEY=VALUE, got {s!r}")
    k, v = s.split("=", 1)
    try:
        val = ast.literal_eval(v)
    except (ValueError, SyntaxError):
        val = v
    return k.strip(), val


def parse_cpu_devices(s: str):
    if s == "auto":
        return s
    n = _parse_int(s)
    if n <= 0:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a positive integer, got {s!r}")
    return n


_CHOICES = {"vf_clip_mode": ("value", "loss"), "parallel": ("envs", "networks")}
_HELP = {
    "parallel": "envs: the environments are split across the devices; networks: the actor "
    "and the critic step at once on two halves of them (the paper preset)",
    "vf_clip_mode": "value: clip V around the old V (PPO2); loss: clip the squared error "
    "(RLlib, the paper preset)",
}


def build_parser() -> argparse.ArgumentParser:
    """Flags generated from :class:`PPOConfig` (``--num-envs``, ``--lr``, ...) plus run options.
    Config flags default to "not given" so that preset values are kept unless overridden."""
    p = argparse.ArgumentParser(
        prog="python -m jaxrov.ppo",
        description="Train the corridor PPO agent (pure JAX). Flags override the preset.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--preset", default="default", help=f"one of {sorted(PRESETS)}")
    p.add_argument("--out", default=None, help="run folder (default runs/ppo-YYYYmmdd-HHMMSS)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument(
        "--env",
        action="append",
        type=_env_override,
        default=[],
        metavar="KEY=VALUE",
        help="environment (CorridorConfig) override, e.g. --env n_obstacles=5",
    )
    p.add_argument(
        "--cpu-devices",
        type=parse_cpu_devices,
        default="auto",
        metavar="N|auto",
        help="XLA:CPU devices to split the work across, one thread each (auto: see "
        "auto_cpu_devices; 2 on a 2-core CPU). No effect on an accelerator, or "
        "when XLA_FLAGS sets --xla_force_host_platform_device_count",
    )
    g = p.add_argument_group("PPO hyperparameters (defaults: the 'default' preset)")
    defaults = PPOConfig()
    for f in dataclasses.fields(PPOConfig):
        flag = "--" + f.name.replace("_", "-")
        d = getattr(defaults, f.name)
        if isinstance(d, bool):
            kw = dict(type=_parse_bool, metavar="BOOL")
        elif isinstance(d, int):
            kw = dict(type=_parse_int)
        elif isinstance(d, float):
            kw = dict(type=float)
        elif isinstance(d, tuple):
            kw = dict(type=_parse_int_tuple, metavar="N,N,...")
        elif f.name in _CHOICES:
            kw = dict(type=str, choices=_CHOICES[f.name])
        else:
            kw = dict(type=str)
        help_ = (_HELP[f.name] + " " if f.name in _HELP else "") + f"(default {d!r})"
        g.add_argument(flag, dest=f.name, default=argparse.SUPPRESS, help=help_, **kw)
    return p


def main(argv: Sequence[str] | None = None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    given = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(PPOConfig)
        if hasattr(args, f.name)
    }
    env_overrides = dict(args.env)
    try:
        if args.resume is not None:
            path = os.path.join(args.resume, "config.json")
            if not os.path.exists(path):
                raise ValueError(f"--resume {args.resume}: no config.json there (not a run folder)")
            with open(path) as f:
                saved = json.load(f)
            base = dict(saved["ppo"])
            changed = {
                k: v
                for k, v in given.items()
                if k != "total_steps"
                and (tuple(v) if isinstance(v, tuple) else v)
                != (tuple(base[k]) if isinstance(base[k], list) else base[k])
            }
            if changed or env_overrides or args.preset != "default":
                raise ValueError(
                    "--resume continues a run with its saved configuration; only "
                    f"--total-steps may change (got {sorted(changed) or ''}"
                    f"{' --env' if env_overrides else ''}"
                    f"{' --preset' if args.preset != 'default' else ''})"
                )
            base.update(given)
            base["hidden_sizes"] = tuple(base["hidden_sizes"])
            config = PPOConfig(**base)
            env_overrides = saved.get("env_overrides", {})
        else:
            config = make_config(args.preset, **given)
        make_env_config(env_overrides)
        config.validate()
        if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
            want = auto_cpu_devices(config) if args.cpu_devices == "auto" else args.cpu_devices
            got = use_cpu_devices(want)
            if args.cpu_devices != "auto" and got != want:
                raise ValueError(
                    f"--cpu-devices {want}: JAX already runs with {got} CPU "
                    "device(s); it can only be set before JAX's first computation"
                )
        config.validate(len(jax.devices()))
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    try:
        return train(
            config,
            env_overrides,
            out=args.out,
            resume=args.resume,
            log=functools.partial(print, flush=True),
        )
    except ResumeError as e:
        parser.error(str(e))


if __name__ == "__main__":
    main(sys.argv[1:])
