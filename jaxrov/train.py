"""The training run around :mod:`jaxrov.ppo`: run folder, progress, checkpoints, export, CLI.

``python -m jaxrov.ppo`` (or ``python -m jaxrov.train``) runs :func:`main`, which builds a
:class:`jaxrov.run_config.RunConfig` from a preset and flags, picks the CPU devices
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

With ``sweep`` (``--sweep NAME=V1,V2,...``) the members are grid points x seeds of one
program (:mod:`jaxrov.sweep`: rows carry member, point and values; ``sweep_curves.png``;
``policies/``; ``policy.npz`` is the best member's); see :func:`_finish_sweep`.

The corridor task comes in here (and only here): :func:`cached_trainer` builds the
:class:`jaxrov.env.CorridorEnv` for a configuration and keeps its compiled trainer.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import functools
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np

from jaxrov import distributed, export, rollout, task
from jaxrov import sweep as sweep_mod
from jaxrov.devices import device_note
from jaxrov.hparams import HPARAM_FIELDS, HParams
from jaxrov.networks import ActorLogits, actor_layers
from jaxrov.ppo import TrainState, make_train, seed_slice
from jaxrov.run_config import RunConfig
from jaxrov.shield import ShieldConfig


class Checkpointer:
    """Orbax checkpoints of the :class:`TrainState` under ``run/checkpoints``: ``latest/``
    keeps the last ``keep`` and ``best/`` the one with the highest training success."""

    def __init__(self, run_dir: str, keep: int):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        root = os.path.join(os.path.abspath(run_dir), "checkpoints")

        # With several processes both managers save the same steps: their barriers need
        # distinct names (orbax keys them by step), else the second waits on the first's.
        def mp(name):
            return ocp.options.MultiprocessingOptions(barrier_sync_key_prefix=name)

        opts = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, multiprocessing_options=mp("latest")
        )
        self.latest = ocp.CheckpointManager(os.path.join(root, "latest"), options=opts)
        best_opts = ocp.CheckpointManagerOptions(
            max_to_keep=1,
            create=True,
            best_fn=lambda m: m["arrival_success_mean"],
            best_mode="max",
            multiprocessing_options=mp("best"),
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
# The traced hyperparameters (values in the train state) do not change it either, except
# max_grad_norm's sign: clipping is compiled in when it is > 0.
TRACED_FIELDS = tuple(f for f in HPARAM_FIELDS if f != "max_grad_norm")
_TRAINERS: dict = {}


def make_env_config(env_overrides: dict) -> task.CorridorConfig:
    """The default :class:`CorridorConfig` with field overrides (unknown names: ValueError)."""
    fields = {f.name for f in dataclasses.fields(task.CorridorConfig)}
    unknown = sorted(set(env_overrides) - fields)
    if unknown:
        raise ValueError(f"unknown environment option(s) {unknown}; known: {sorted(fields)}")
    return dataclasses.replace(task.CorridorConfig(), **env_overrides)


def make_env(config: RunConfig, env_cfg: task.CorridorConfig, shield: ShieldConfig | None = None):
    """``(env, env_params)`` of the training world: ``env_cfg`` as it is, or with
    ``config.disturbance == "robust"`` the randomised harbour (issue 12): the config's knobs
    must be off, the obstacle arrays are padded to the range's top (the saved policy keeps
    ``env_cfg``), every episode draws its conditions from ``disturbance.training_params()``
    (the rough harbour of ``robust_params()`` with 8-24 obstacles, 30 % of the episodes calm)
    and the observation is built from the Kalman estimate (``estimator.EstimatorParams()``).
    ``shield``: the env also offers the safety shield's ``action_mask``, which PPO masks with
    (:class:`jaxrov.env.ShieldedCorridorEnv`)."""
    # Imported here, not at the top: gymnax's import runs a JAX computation, which starts
    # the backends, and the CLI must choose the devices (--cpu-devices, --distributed)
    # before that.
    from jaxrov import env as env_mod

    def new_env(cfg, pool_size):
        if shield is None:
            return env_mod.CorridorEnv(cfg, pool_size=pool_size)
        return env_mod.ShieldedCorridorEnv(cfg, pool_size=pool_size, shield=shield)

    if config.disturbance == "none":
        env = new_env(env_cfg, config.pool_size)
        return env, env.default_params
    from jaxrov import disturbance, estimator

    dist = disturbance.training_params()
    k_max = int(dist.obstacle_count[1])
    # 96 placement candidates (not 32): at 20 obstacles one layout in ~16 000 finds no spot
    # for its last obstacle with 32, at 24 three in 65 536 with 64 (none with 96), and the
    # pool refuses broken layouts.
    padded = dataclasses.replace(
        env_cfg,
        n_obstacles=max(k_max, env_cfg.n_obstacles),
        candidates_per_obstacle=max(96, env_cfg.candidates_per_obstacle),
    )
    env = new_env(padded, 0)
    params = env.with_disturbance(env.default_params, dist, estimator.EstimatorParams())
    if config.pool_size == 0:
        return env, params
    key = jax.random.fold_in(jax.random.PRNGKey(env.pool_seed), env_mod.POOL_STREAM)
    return env, env.with_reset_pool(params, key, config.pool_size)


def cached_trainer(
    config: RunConfig,
    env_cfg: task.CorridorConfig,
    devices: Sequence,
    shield: ShieldConfig | None = None,
):
    """``(env, env_params, trainer)`` for a run; runs that differ only in
    :data:`RUN_ONLY_FIELDS` and traced hyperparameters share one (the last four are kept):
    give its ``init`` the run's :class:`HParams`, not the trainer config's defaults.
    ``shield``: train with the safety shield's action mask
    (:class:`jaxrov.env.ShieldedCorridorEnv`)."""
    devices = tuple(devices)
    same = {f: getattr(RunConfig, f) for f in (*RUN_ONLY_FIELDS, *TRACED_FIELDS)}
    same["max_grad_norm"] = float(config.max_grad_norm > 0)
    key = (
        dataclasses.replace(config, **same),
        env_cfg,
        devices,
        shield,
    )
    if key not in _TRAINERS:
        if len(_TRAINERS) >= 4:  # bound the memory held by compiled programs
            _TRAINERS.pop(next(iter(_TRAINERS)))
        env, env_params = make_env(config, env_cfg, shield)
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
    rows = []
    if distributed.is_primary():  # the metric files are process 0's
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
    config: RunConfig,
    env_overrides: dict | None = None,
    out: str | None = None,
    resume: str | None = None,
    log: Callable[[str], None] = print,
    devices: Sequence | None = None,
    stop_after_chunks: int | None = None,
    progress_fn: Callable[[int, dict], None] | None = None,
    sweep: dict | None = None,
    shield: ShieldConfig | None = None,
) -> dict:
    """Run PPO end to end and write the run folder. Returns a dict with the run folder, the
    curves' summary and the greedy evaluation. ``resume``: a run folder to continue (its
    saved configuration is used; ``config`` may only raise ``total_steps``).
    ``stop_after_chunks``: stop (with a checkpoint) after that many chunks in this call, as a
    time-boxed job or Ctrl-C does; the run folder can then be resumed. ``progress_fn(env
    steps, metrics)`` is called after every chunk (default :func:`log_progress`).
    ``sweep``: ``{name: values}`` of :data:`jaxrov.hparams.HPARAM_FIELDS` (:mod:`jaxrov.sweep`):
    the grid x ``num_seeds`` members in one program (a resumed run keeps its saved grid).
    ``shield``: mask the policy with the safety shield (``--shield``); recorded in
    config.json and in ``policy.npz`` (meta ``shield``).

    In a multi-process run (:mod:`jaxrov.distributed`) every process calls this with the
    same arguments; process 0 logs and writes the files and returns the full result, the
    others return ``run_dir``, ``env_steps``, ``state`` (NumPy, whole) and ``interrupted``."""
    env_overrides = dict(env_overrides or {})
    devices = list(devices if devices is not None else jax.devices())
    config.validate(len(devices))
    env_cfg = make_env_config(env_overrides)
    run_dir = _agree_run_dir(out, resume)
    if resume is not None:
        check_resume_processes(run_dir)
    primary = distributed.is_primary()
    log = log if primary else _no_log
    sweep = _check_sweep(config, sweep, resume)
    members = sweep_mod.Members(config, sweep)
    os.makedirs(run_dir, exist_ok=True)
    resolved = {
        "ppo": dataclasses.asdict(config),
        "env_overrides": env_overrides,
        "env": export.config_to_dict(env_cfg),
        "devices": [str(d) for d in devices],
        "processes": jax.process_count(),
        "batch_size": config.batch_size,
        "minibatch_size": config.minibatch_size,
        "num_updates": config.num_updates,
        **({"sweep": {k: list(v) for k, v in sweep.items()}} if sweep else {}),
        "shield": shield.as_dict() if shield is not None else None,
    }

    def write_config():
        if not primary:
            return
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(resolved, f, indent=2)

    if resume is None:
        write_config()
    t_start = time.time()
    env, env_params, trainer = cached_trainer(config, env_cfg, devices, shield)
    header = [*ROW_KEYS, *members.header(), *trainer.metric_names]
    hparams = HParams.create(config, members.points if sweep else None)
    ts = trainer.init(jax.random.PRNGKey(config.seed), hparams)
    ckpt = Checkpointer(run_dir, config.keep_checkpoints)
    rows = []
    if resume is not None:
        ts, rows = _restore(ckpt, trainer, ts, run_dir, header, log)
        write_config()  # only once the run is known to continue (a new total_steps)

    done_updates = _local_update_step(ts)
    total, n_mem, chunk_n = config.num_updates, members.count, config.updates_per_chunk
    progress_fn = progress_fn or log_progress(log, total * config.batch_size, t_start)
    log(
        f"PPO on {env.name}: {config.num_envs} envs x {config.num_steps} steps = "
        f"{config.batch_size} per update, {total} updates ({total * config.batch_size:,} env "
        f"steps), {len(members.points)} grid point(s) x "
        * bool(sweep)
        + f"{config.num_seeds} seed(s), {device_note(config, len(devices))} -> {run_dir}"
    )
    compile_s, n_chunks, session_steps = None, 0, 0
    best_success = ckpt.best_metric()
    t_loop = time.time()
    interrupted = False
    multi = jax.process_count() > 1
    stop_request = distributed.StopRequest() if multi else None
    if stop_request:
        stop_request.__enter__()
    while done_updates < total:
        t0 = time.time()
        try:
            ts, metrics = _run_chunk_checked(trainer, ts, chunk_n, run_dir)
        except KeyboardInterrupt:
            if multi:  # a second Ctrl-C: the processes cannot agree on a checkpoint now
                raise
            # The chunk in flight is lost; the state before it is still valid.
            log(f"interrupted: saving update {done_updates}; continue with --resume {run_dir}")
            interrupted = True
            break
        dt = time.time() - t0
        compile_s = dt if compile_s is None else compile_s  # includes the first run time
        steps = chunk_n * config.batch_size * n_mem
        session_steps += steps
        new_rows = [
            {
                "update": done_updates + i,
                **members.fields(m),
                "env_steps": (done_updates + i + 1) * config.batch_size,
                "steps_per_s": round(steps / dt, 1),
                **{k: _json_value(metrics[k][i, m]) for k in trainer.metric_names},
            }
            for i in range(chunk_n)
            for m in range(n_mem)
        ]
        if primary:
            _write_metrics(run_dir, new_rows, header, first=not rows)
            rows.extend(new_rows)
        done_updates += chunk_n
        n_chunks += 1
        progress_fn(
            done_updates * config.batch_size,
            {
                **metrics,
                "steps_per_s": steps / dt,
                "steps_per_s_session": session_steps / n_mem / (time.time() - t_loop),
            },
        )
        succ = float(np.nanmean(metrics["arrival_success_mean"]))
        stop = stop_after_chunks is not None and n_chunks >= stop_after_chunks
        if stop_request and stop_request.agreed() and not stop:
            log(f"stop requested: saving update {done_updates}; continue with --resume {run_dir}")
            stop = True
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
    if stop_request:
        stop_request.__exit__()
    train_s = time.time() - t_start
    if multi:  # every process: the whole state as NumPy (a collective), for export
        ts = distributed.host_copy(ts)
    if not primary:  # process 0 evaluates and writes the files
        steps = done_updates * config.batch_size
        return {"run_dir": run_dir, "env_steps": steps, "state": ts, "interrupted": interrupted}
    finish = functools.partial(_finish_sweep, members=members) if sweep else _finish
    result = finish(config, trainer, env_cfg, ts, rows, run_dir, done_updates, interrupted, log)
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
                shield=_shield_meta(trainer.env),
                **_world_meta(config, trainer.env_params),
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


def _world_meta(config: RunConfig, env_params) -> dict:
    """The randomised world a policy was trained in, for ``policy.npz``: the estimator's
    parameters (the vehicle runs the same filter with them) and the disturbance ranges;
    nothing for the config's own world (its observation is the raw pose: passthrough)."""
    if config.disturbance == "none" or env_params.estimator is None:
        return {}
    from jaxrov import disturbance, estimator

    host = jax.device_get((env_params.estimator, env_params.disturbance))
    return {
        "estimator": estimator.params_to_dict(host[0]),
        "disturbance": disturbance.as_dict(host[1]),
    }


def _shield_meta(env) -> dict | None:
    """The shield a policy was trained with, for ``policy.npz`` (None: unshielded)."""
    shield = getattr(env, "shield", None)
    return shield.as_dict() if shield is not None else None


def _log_summary(result, config, train_s, compile_s, log):
    log(
        f"\nTraining: {result['env_steps']:,} env steps x {config.num_seeds} seed(s) in "
        f"{_fmt_time(train_s)} (first chunk incl. compilation {compile_s or 0:.1f} s)"
    )
    if "sweep" in result:
        for line in sweep_mod.summary_lines(result):
            log(line)
        log(
            f"Run folder: {result['run_dir']} (policy.npz: the best member's, policies/, "
            "metrics.jsonl/csv, sweep_curves.png, checkpoints/, config.json, summary.json)"
        )
        return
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
# Sweeps: grid points x seeds in one program (bookkeeping in jaxrov.sweep)
# ---------------------------------------------------------------------------------------


def _check_sweep(config: RunConfig, sweep: dict | None, resume: str | None) -> dict:
    """The run's grid as ``{name: tuple of values}`` (empty: a plain run), checked against
    ``config``; a resumed run keeps the grid saved in its ``config.json``."""
    sweep = {k: tuple(float(x) for x in v) for k, v in (sweep or {}).items()}
    if resume is not None:
        path = os.path.join(resume, "config.json")
        saved = {}
        if os.path.exists(path):
            with open(path) as f:
                saved = {k: tuple(v) for k, v in json.load(f).get("sweep", {}).items()}
        if sweep and sweep != saved:
            raise ResumeError(
                f"--resume {resume}: its grid is {saved or 'none (a plain run)'}, not {sweep}; "
                "a resumed run keeps its grid (leave --sweep out)"
            )
        sweep = saved
    if sweep:
        sweep_mod.grid_configs(config, sweep_mod.grid_points(sweep))
    return sweep


def _finish_sweep(config, trainer, env_cfg, ts, rows, run_dir, done_updates, interrupted, log,
                  members):  # fmt: skip
    """The end of a sweep: ``sweep_curves.png``, every member's greedy evaluation (skipped
    when interrupted) and ``policies/member<m>.npz``, ``policy.npz`` = the best member's
    (:data:`jaxrov.sweep.BEST_RULE`), and the summary of every member and grid point."""
    sweep_mod.plot_comparison(run_dir, rows, members)
    actor_fn = ActorLogits(trainer.actor, config.obs_clip)
    os.makedirs(os.path.join(run_dir, "policies"), exist_ok=True)
    member_rows, evals = [], []
    for m in range(members.count):
        params, stats = seed_slice(ts.params, m), seed_slice(ts.obs_stats, m)
        res = None
        if not interrupted:
            res = rollout.evaluate_greedy(
                actor_fn, (params["actor"], stats), trainer.env, trainer.env_params,
                config.eval_layouts, config.eval_seed,
            )  # fmt: skip
        evals.append(res)
        fields = members.fields(m)
        point = members.points[fields["point"]]
        rel = os.path.join("policies", f"member{m}.npz")
        info = {"run": os.path.abspath(run_dir), **fields, "hparams": point,
                "env_steps": done_updates * config.batch_size, "greedy_eval": res}  # fmt: skip
        export.save_policy(
            os.path.join(run_dir, rel), actor_layers(jax.device_get(params["actor"])),
            np.asarray(stats.mean), np.asarray(stats.var), env_cfg, obs_clip=config.obs_clip,
            info=info, shield=_shield_meta(trainer.env),
            **_world_meta(config, trainer.env_params),
        )  # fmt: skip
        mine = [r for r in rows if r["member"] == m]
        member_rows.append({
            "member": m, "point": fields["point"], "seed": fields["seed"], "hparams": point,
            "final_train_success": _json_value(
                sweep_mod.final_success(rows, m, config.updates_per_chunk)
            ),
            "curves": {k: curve_summary([r[k] for r in mine])
                       for k in ("arrival_success_mean", "episode_return_mean")},
            "greedy_eval": res, "policy": rel,
        })  # fmt: skip
    finals = [
        math.nan if r["final_train_success"] is None else r["final_train_success"]
        for r in member_rows
    ]
    best = sweep_mod.best_member(evals, finals)
    shutil.copyfile(
        os.path.join(run_dir, member_rows[best]["policy"]), os.path.join(run_dir, "policy.npz")
    )
    return {
        "run_dir": run_dir,
        "env_steps": done_updates * config.batch_size,
        "sweep": {k: list(v) for k, v in members.sweep.items()},
        "num_seeds": config.num_seeds,
        "best": {
            **{k: member_rows[best][k] for k in ("member", "point", "seed", "hparams")},
            "greedy_eval": evals[best],
            "rule": sweep_mod.BEST_RULE,
        },  # fmt: skip
        "points": sweep_mod.point_summary(member_rows, members),
        "members": member_rows,
        "greedy_eval": evals,
    }


# ---------------------------------------------------------------------------------------
# Several processes (python -m jaxrov.ppo --distributed; jaxrov.distributed)
# ---------------------------------------------------------------------------------------


def _no_log(_msg: str) -> None:
    """The log of processes other than 0: the run's lines come from process 0 only."""


def _agree_run_dir(out: str | None, resume: str | None) -> str:
    """:func:`_run_dir` decided by process 0 for every process: the default folder's name
    holds the time, which processes need not read alike, and an existing run must stop all
    of them, not only the one that looked first. The folder must be on a file system that
    every process sees under the same path (orbax's multi-process checkpoints need it too)."""
    if jax.process_count() == 1:
        return _run_dir(out, resume)
    answer = ""
    if distributed.is_primary():
        try:
            answer = "ok:" + _run_dir(out, resume)
        except FileExistsError as e:
            answer = "exists:" + str(e)
    answer = distributed.broadcast_text(answer)
    kind, _, text = answer.partition(":")
    if kind == "exists":
        raise FileExistsError(text)
    return text


def check_resume_processes(run_dir: str) -> None:
    """Refuse to resume ``run_dir`` with another number of processes than wrote it: every
    process restores its own environment shards and random streams, so another process
    count would not continue the same run. (Runs from before multi-process training hold
    no count: one process.)"""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        return
    with open(path) as f:
        saved = json.load(f).get("processes", 1)
    if saved != jax.process_count():
        how = (
            f"python -m jaxrov.launch -n {saved} -- python -m jaxrov.ppo --distributed "
            f"--resume {run_dir}"
            if saved > 1
            else f"python -m jaxrov.ppo --resume {run_dir} (without --distributed)"
        )
        raise ResumeError(
            f"--resume {run_dir}: the run was trained by {saved} process(es), this one has "
            f"{jax.process_count()}; resume it with the same number of processes: {how}"
        )


def _local_update_step(ts) -> int:
    """The update count, read from this process's first shard (the seeds may be split
    across processes, ``member_shards``; they all count alike)."""
    x = ts.update_step
    if isinstance(x, jax.Array) and not (x.is_fully_addressable or x.is_fully_replicated):
        x = x.addressable_data(0)
    return int(np.asarray(x).reshape(-1)[0])


def _run_chunk_checked(trainer, ts, chunk_n: int, run_dir: str):
    """``trainer.run_chunk`` and its metrics on the host (every seed's, also those other
    processes train); with several processes a failed collective (a peer that died)
    becomes :class:`jaxrov.distributed.PeerLost`."""
    try:
        ts, metrics = trainer.run_chunk(ts, chunk_n)
        if jax.process_count() > 1:
            return ts, distributed.host_copy(metrics)
        return ts, jax.tree_util.tree_map(np.asarray, metrics)
    except jax.errors.JaxRuntimeError as e:
        if jax.process_count() == 1:
            raise
        raise distributed.PeerLost(distributed.peer_lost_message(e, run_dir)) from e


#: The shield's look-ahead while training (``--shield-lookahead``): see docs/shield.md for
#: the measured cost per update of k = 0 vs 1.
TRAIN_SHIELD_LOOKAHEAD = 0
#: The training mask's backup: up to 4 straight steps before the holding pattern, where the
#: evaluation's and the vehicle's shield allow 12 (``ShieldConfig``'s default). The JAX mask's
#: cost grows with them (6.5 us per state at 6, 12.4 at 12, one XLA:CPU device), and so does
#: the shield's cost per update: 1.33-1.35x at 6, 1.14-1.16x at 4 (2 048 envs, interleaved,
#: docs/shield.md). 4 is a certified mask too (it allows a subset of 12's actions), it is what
#: ``policy.npz`` records and the vehicle then applies for a shield-trained policy, and a
#: policy trained with it does as well through the evaluation shield (docs/shield.md).
TRAIN_SHIELD_HOLD_STEPS = 4


def training_shield(lookahead_steps: int = TRAIN_SHIELD_LOOKAHEAD, margin_m=None) -> ShieldConfig:
    """The shield ``--shield`` trains with: look-ahead ``lookahead_steps``, margin ``margin_m``
    (default the shield's), :data:`TRAIN_SHIELD_HOLD_STEPS` straight steps in the backup."""
    m = ShieldConfig().margin_m if margin_m is None else margin_m
    return ShieldConfig(
        lookahead_steps=lookahead_steps, margin_m=m, hold_straight_steps=TRAIN_SHIELD_HOLD_STEPS
    )


if __name__ == "__main__":  # python -m jaxrov.train: the training command, jaxrov.cli.train
    import runpy

    runpy.run_module("jaxrov.cli.train", run_name="__main__", alter_sys=True)
