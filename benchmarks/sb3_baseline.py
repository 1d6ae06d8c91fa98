"""Training throughput of Stable-Baselines3 PPO on the corridor task with the paper's settings:
the conventional baseline that ``benchmarks/train_throughput.py`` (our JAX trainer) is
compared with.

    python benchmarks/sb3_baseline.py                    # both variants, 20 iterations each
    python benchmarks/sb3_baseline.py --variant no_target_kl --iterations 10
    python benchmarks/sb3_baseline.py --vs-jaxrov 5      # the ratio, measured interleaved

Stable-Baselines3, PyTorch and Gymnasium are benchmark-only extras, not dependencies of
jaxrov. Install them into the project's venv, the CPU build of torch first (a plain
``pip install torch`` pulls a multi-GB CUDA build)::

    .venv/bin/pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
    .venv/bin/pip install stable-baselines3 gymnasium torch==2.13.0

(where a local CPU wheel of torch 2.13.0 is on pip's find-links, as on our machines, the
plain ``pip install torch==2.13.0`` picks it up; pinning torch on the second line stops pip
from replacing it.)

The environment is jaxrov's registered Gymnasium env, ``gymnasium.make("jaxrov/Corridor-v0")``
(:class:`jaxrov.gymnasium_env.CorridorGymEnv`: the NumPy single-vehicle simulator over the
same rules, :mod:`jaxrov.task`; ``Discrete(7)`` actions, ``Box(84,)`` float32 observations),
exactly what an SB3 user gets, 65 copies in a
``DummyVecEnv`` (65 envs x 30 steps = the paper's 1950-step train batch, as our ``paper``
preset), observations normalised by ``VecNormalize`` (running mean/variance, clip 10, no
reward normalisation). The paper's RLlib table mapped to SB3 ``PPO("MlpPolicy")``:

* learning_rate 2.5e-4 (constant), gamma 0.95, gae_lambda 1.0, clip_range 0.3,
  ent_coef 0.0, vf_coef 1.0, n_epochs 30, batch_size 128 (SB3, like RLlib, runs 15
  minibatches of 128 and a truncated one of 30 per epoch; our preset runs 15 of 130);
* clip_range_vf 10.0: SB3 clips the value *prediction* to within 10 of the old one, RLlib
  (and our preset) clips the squared value error at 10; same cost per step;
* target_kl 0.01: in SB3 this is *early stopping* (the epoch loop stops once a minibatch's
  approximate KL exceeds 1.5 x 0.01), not RLlib's adaptive KL penalty (kl_coeff 0.2, kept by
  our preset, which always runs all 30 epochs). Early stopping skips work, so the variant
  ``target_kl`` flatters SB3; the variant ``no_target_kl`` (target_kl=None) always runs the
  30 epochs and is the like-for-like comparison with our preset. The script prints how
  many epochs each variant actually ran per iteration;
* max_grad_norm: SB3 always clips the gradient norm (default 0.5); RLlib's table has
  grad_clip=None, so we pass an infinite bound (the norm is still computed: same cost);
* policy_kwargs net_arch pi=[128, 128, 128], vf=[128, 128, 128] (separate actor and critic),
  activation tanh; device cpu, ``torch.set_num_threads(os.cpu_count())`` (``--threads``
  overrides it: on a machine shared with other busy processes two intra-op threads on two
  cores wait on each other whenever one is descheduled, and the update can slow down
  tenfold; one thread is then the steadier figure).

``--vs-jaxrov R`` measures the ratio in one process: R rounds, each timing a few SB3 iterations
(``no_target_kl``) and then one call of 20 updates of jaxrov's ``paper`` preset (compiled once,
on the devices ``python -m jaxrov.ppo`` gives it); on a shared machine the load drifts, and
interleaving puts both under the same load. It prints each round's ratio and their median.

One iteration = one rollout of 1950 env steps + the 30-epoch update. The first iteration is
excluded (warm-up: allocation, first-call overheads); the rest give env-steps/s, seconds per
iteration (split into rollout and update) and the extrapolated time for the paper's 7020
iterations. The machine (cores, torch version, load average) is printed with the figures;
on a shared machine the load average says how much of it the run had.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings

import numpy as np

PAPER_ITERATIONS = 7020
NUM_ENVS = 65
NUM_STEPS = 30
VARIANTS = ("target_kl", "no_target_kl")
ENV_ID = "jaxrov/Corridor-v0"

_INSTALL_HINT = (
    "this benchmark needs the benchmark-only extras stable-baselines3, gymnasium and torch "
    "(CPU build); install them with\n"
    "    .venv/bin/pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu\n"
    "    .venv/bin/pip install stable-baselines3 gymnasium torch==2.13.0"
)


def _import_extras():
    """Import torch, gymnasium and stable-baselines3, or exit with the install command."""
    try:
        import gymnasium
        import stable_baselines3
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise SystemExit(f"{exc}\n{_INSTALL_HINT}") from None
    return torch, gymnasium, stable_baselines3


def make_model(variant: str, seed: int = 0, verbose: int = 0, threads: int | None = None):
    """SB3 PPO with the paper's settings (see the module docstring) on 65 vectorised,
    observation-normalised corridor envs; ``variant`` is ``"target_kl"`` or
    ``"no_target_kl"``. Returns ``(model, torch)``."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {VARIANTS}")
    torch, gymnasium, sb3 = _import_extras()
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(threads or os.cpu_count() or 1)
    import jaxrov.gymnasium_env  # noqa: F401 - registers jaxrov/Corridor-v0 (import jaxrov does too)

    venv = DummyVecEnv([lambda: gymnasium.make(ENV_ID) for _ in range(NUM_ENVS)])
    venv.seed(seed)
    venv = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=10.0, gamma=0.95)
    with warnings.catch_warnings():
        # 1950 = 15 x 128 + 30: the truncated minibatch is intended (RLlib does the same).
        warnings.filterwarnings("ignore", message=".*truncated mini-batch.*")
        model = sb3.PPO(
            "MlpPolicy",
            venv,
            learning_rate=2.5e-4,
            n_steps=NUM_STEPS,
            batch_size=128,
            n_epochs=30,
            gamma=0.95,
            gae_lambda=1.0,
            clip_range=0.3,
            clip_range_vf=10.0,
            normalize_advantage=True,
            ent_coef=0.0,
            vf_coef=1.0,
            max_grad_norm=float("inf"),
            target_kl=0.01 if variant == "target_kl" else None,
            policy_kwargs=dict(
                net_arch=dict(pi=[128, 128, 128], vf=[128, 128, 128]),
                activation_fn=torch.nn.Tanh,
            ),
            device="cpu",
            seed=seed,
            verbose=verbose,
        )
    return model, torch


def measure(variant: str, iterations: int, seed: int = 0, threads: int | None = None) -> dict:
    """Train ``iterations`` PPO iterations (1950 env steps each) and time each one.

    Returns wall-clock figures over iterations 2..N (the first is warm-up): ``steps_per_s``
    (env steps / s, mean over the timed iterations), ``s_per_iter`` (mean),
    ``s_per_iter_median``, ``rollout_s`` / ``update_s`` (mean per iteration), ``epochs_mean``
    (epochs started per update, the last one cut short when target_kl stops early; 30
    otherwise), ``paper_hours`` (7020 x s_per_iter).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    model, _ = make_model(variant, seed, threads=threads)
    starts, rollout_ends, epochs = [], [], []

    class Clock(BaseCallback):
        # SB3's learn loop: on_rollout_start, steps, on_rollout_end, then train(); so the
        # time between two rollout starts is one full iteration, rollout end -> next start
        # is the update. model._n_updates counts epochs started (early stopping cuts one short).
        def _on_rollout_start(self) -> None:
            if starts:
                epochs.append(self.model._n_updates - sum(epochs))
            starts.append(time.perf_counter())

        def _on_rollout_end(self) -> None:
            rollout_ends.append(time.perf_counter())

        def _on_step(self) -> bool:
            return True

    batch = NUM_ENVS * NUM_STEPS
    model.learn(total_timesteps=iterations * batch, callback=Clock(), progress_bar=False)
    starts.append(time.perf_counter())
    epochs.append(model._n_updates - sum(epochs))
    if len(rollout_ends) != iterations or len(starts) != iterations + 1:
        raise RuntimeError(
            f"expected {iterations} iterations, timed {len(rollout_ends)}: SB3's learn loop "
            "changed; check the Clock callback"
        )
    starts = np.asarray(starts)
    ends = np.asarray(rollout_ends)
    iter_s = np.diff(starts)[1:]
    rollout_s = (ends - starts[:-1])[1:]
    update_s = (starts[1:] - ends)[1:]
    s_per_iter = float(iter_s.mean())
    return {
        "variant": variant,
        "iterations_timed": len(iter_s),
        "steps_per_s": batch / s_per_iter,
        "s_per_iter": s_per_iter,
        "s_per_iter_median": float(np.median(iter_s)),
        "s_per_iter_best": float(iter_s.min()),
        "rollout_s": float(rollout_s.mean()),
        "update_s": float(update_s.mean()),
        "epochs_mean": float(np.mean(epochs[1:])),
        "epochs_min": int(np.min(epochs[1:])),
        "paper_hours": PAPER_ITERATIONS * s_per_iter / 3600,
    }


def jaxrov_paper_timer(updates: int = 20):
    """jaxrov's ``paper`` preset, compiled, on the CPU devices its CLI would use. Returns
    ``(time_call, note)``; ``time_call()`` runs ``updates`` updates and returns env-steps/s."""
    import jax

    from jaxrov import devices, ppo, presets

    cfg = presets.make_config("paper", updates_per_chunk=updates)
    n = min(devices.use_cpu_devices(devices.auto_cpu_devices(cfg)), len(jax.devices()))
    # Only now: importing the env imports gymnax, whose import runs a JAX computation and so
    # fixes the device count (it pinned this comparison to one device).
    from jaxrov import env as env_mod

    env = env_mod.CorridorEnv(pool_size=cfg.pool_size)
    trainer = ppo.make_train(cfg, env, env.default_params, jax.devices()[:n])
    state = {"ts": trainer.init(jax.random.PRNGKey(0))}
    compiled = trainer.run_chunk.lower(state["ts"], updates).compile()

    def time_call() -> float:
        t0 = time.perf_counter()
        state["ts"], m = compiled(state["ts"])
        jax.block_until_ready(m)
        return updates * cfg.batch_size / (time.perf_counter() - t0)

    time_call()  # warm-up
    return time_call, devices.device_note(cfg, n)


def compare_with_jaxrov(rounds: int, iterations: int, seed: int, threads: int) -> None:
    time_jaxrov, note = jaxrov_paper_timer()
    ratios = []
    for r in range(rounds):
        sb3 = measure("no_target_kl", iterations, seed + r, threads)
        sb3_sps = NUM_ENVS * NUM_STEPS / sb3["s_per_iter_median"]
        ours = time_jaxrov()
        ratios.append(ours / sb3_sps)
        load = os.getloadavg() if hasattr(os, "getloadavg") else None
        print(
            f"round {r + 1}/{rounds}: SB3 {sb3_sps:,.0f} env-steps/s (median of "
            f"{sb3['iterations_timed']} iterations), jaxrov paper preset {ours:,.0f} "
            f"({note}): {ratios[-1]:.1f}x; load average {load}"
        )
    print(
        f"jaxrov / SB3, paper settings: median {np.median(ratios):.1f}x over {rounds} rounds "
        f"(min {min(ratios):.1f}x, max {max(ratios):.1f}x)"
    )


def _cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", choices=[*VARIANTS, "both"], default="both")
    p.add_argument(
        "--iterations",
        type=int,
        default=20,
        help="PPO iterations of 1950 env steps each; the first is not timed (default 20)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads (default: os.cpu_count())",
    )
    p.add_argument(
        "--vs-jaxrov",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="measure jaxrov's paper preset against SB3 (no_target_kl) in ROUNDS interleaved "
        "rounds of --iterations SB3 iterations each, and print the ratio",
    )
    args = p.parse_args(argv)
    if args.vs_jaxrov < 0:
        p.error(f"--vs-jaxrov must be >= 0, got {args.vs_jaxrov}")
    if args.iterations < 2:
        p.error(f"--iterations must be >= 2 (the first is warm-up), got {args.iterations}")
    if args.threads is not None and args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")
    threads = args.threads or os.cpu_count() or 1
    torch, _, sb3 = _import_extras()
    variants = list(VARIANTS) if args.variant == "both" else [args.variant]
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(
        f"machine: {_cpu_name()}, cpus {os.cpu_count()}, "
        f"torch {torch.__version__} ({threads} threads), stable-baselines3 "
        f"{sb3.__version__}, load average {load}"
    )
    if args.vs_jaxrov:
        compare_with_jaxrov(args.vs_jaxrov, args.iterations, args.seed, threads)
        return
    for variant in variants:
        r = measure(variant, args.iterations, args.seed, threads)
        load = os.getloadavg() if hasattr(os, "getloadavg") else None
        print(
            f"{variant:>12}: {NUM_ENVS} envs x {NUM_STEPS} steps, 30 epochs x 128 minibatch, "
            f"{r['iterations_timed']} iterations timed: {r['steps_per_s']:,.0f} env-steps/s "
            f"(median {NUM_ENVS * NUM_STEPS / r['s_per_iter_median']:,.0f}, best "
            f"{NUM_ENVS * NUM_STEPS / r['s_per_iter_best']:,.0f}); {r['s_per_iter']:.2f} "
            f"s/iteration (median {r['s_per_iter_median']:.2f}, best {r['s_per_iter_best']:.2f}; "
            f"rollout {r['rollout_s']:.2f} + update {r['update_s']:.2f}); epochs started per "
            f"update {r['epochs_mean']:.1f} (min {r['epochs_min']})"
        )
        print(
            f"              the paper's {PAPER_ITERATIONS} iterations would take "
            f"{r['paper_hours']:.1f} h; load average after: {load}"
        )


if __name__ == "__main__":
    main()
