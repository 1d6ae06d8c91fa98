"""PPO for the corridor task in pure JAX, PureJaxRL style, with a Brax-style outer loop.

Read top to bottom:

1. :class:`PPOConfig` and :data:`PRESETS`: every hyperparameter, validated before anything
   compiles. ``paper`` is the paper's RLlib table; ``default`` is tuned for fast learning
   with 2048 environments on a CPU.
2. Networks (:class:`MLP`), running observation statistics (:class:`ObsStats`) and the
   :class:`TrainState` (networks, optimiser, statistics, environments, key, KL coefficient).
3. :func:`make_train` ``(config, env, env_params)`` -> :class:`Trainer` whose pure
   ``update`` does one PPO iteration: a rollout of ``num_steps x num_envs`` transitions,
   GAE, then ``update_epochs x num_minibatches`` gradient steps under ``lax.scan``;
   ``run_chunk`` scans several updates in one jitted call and returns per-update scalars.
4. :func:`evaluate_greedy`: the greedy policy on held-out seeded layouts.
5. :func:`train` and :func:`main`: the chunked loop with progress, metrics (JSONL/CSV),
   curves (PNG), orbax checkpoints, ``policy.npz`` export and the final summary.

What it does beyond PureJaxRL:

* **Truncation bootstrap.** A time-limit truncation is not a terminal state. For a
  transition with ``info["truncated"]`` the reward becomes ``r + gamma * V(final_obs)``
  (``final_obs`` is the observation reached before the auto-reset) and the GAE trace is
  still cut there, since the next observation belongs to a new episode.
* **Observation normalisation in the train state** (parallel mean/variance merge of every
  rollout batch), exported with the weights. A rollout and the epochs that learn from it
  use the same statistics (the normalised observations are stored), so the first
  minibatch's probability ratio is exactly 1; statistics are merged after the update.
* **Adaptive KL coefficient** (RLlib): ``kl_coeff`` x1.5 when the update's mean KL exceeds
  ``2 kl_target``, x0.5 when it falls under ``kl_target / 2``.
* **Metrics reduced inside the scan**: one row of scalars per update, never per step.
* **Several devices** (``jax.shard_map``). ``parallel="envs"`` (default): environments are
  split across the ``D`` devices; each rolls out and differentiates its share and gradients
  are averaged (``pmean``), so the update equals the single-device one on the whole batch.
  ``parallel="networks"`` (the paper preset): the actor's and the critic's gradient steps
  run at once on two halves of the devices (they share no parameters), which is what makes
  two CPU cores useful for the paper's 450 small sequential steps per update; the
  environments are split within each half. On one device both are the same program.
  ``--cpu-devices`` gives XLA:CPU one device per core.
* **Several seeds** (``num_seeds``): independent runs ``vmap``-ed in one program.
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
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn
from flax import struct

from jaxrov import env as env_mod
from jaxrov import export, task

# ---------------------------------------------------------------------------------------
# 1. Configuration
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Every hyperparameter of a run. ``batch = num_envs * num_steps`` transitions per update,
    split into ``num_minibatches`` minibatches, ``update_epochs`` passes over it."""

    # rollout
    num_envs: int = 2048
    num_steps: int = 16
    total_steps: int = 3_000_000
    # optimisation
    lr: float = 1e-3
    anneal_lr: bool = True
    update_epochs: int = 4
    num_minibatches: int = 4
    max_grad_norm: float = 0.5  # 0: no gradient clipping
    adam_eps: float = 1e-5
    # PPO objective
    gamma: float = 0.95  # see PRESETS: 0.99 learns to farm the progress reward
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    vf_clip: float = 10.0
    vf_clip_mode: str = "value"  # "value" (PPO2: clip V around the old V) | "loss" (RLlib 2)
    ent_coef: float = 0.01
    norm_adv: bool = True
    kl_target: float = 0.0  # > 0 switches on the adaptive KL penalty
    kl_coeff: float = 0.2  # initial KL coefficient (RLlib's default)
    # networks
    hidden_sizes: tuple = (128, 128, 128)
    obs_clip: float = 10.0
    # devices: "envs" splits the environments across all devices (data parallel);
    # "networks" runs the actor's and the critic's gradient steps on two halves of the
    # devices at once (model parallel; the environments are split within each half)
    parallel: str = "envs"
    # run
    seed: int = 0
    num_seeds: int = 1
    updates_per_chunk: int = 10
    checkpoint_every: int = 5  # chunks between checkpoints (0: only at the end)
    keep_checkpoints: int = 3
    pool_size: int = 16384  # auto-reset pool of pre-sampled layouts (see jaxrov.env)
    eval_layouts: int = 1000
    eval_seed: int = 10_000  # held-out layouts: EVAL_STREAM, and distinct from `seed`

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    def device_split(self, num_devices: int) -> tuple[int, int]:
        """``(network groups, environment shards)`` for ``num_devices`` devices."""
        if self.parallel == "networks" and num_devices > 1:
            return 2, num_devices // 2
        return 1, num_devices

    @property
    def updates_per_call(self) -> int:
        """Updates scanned in one jitted call (a chunk)."""
        return min(self.updates_per_chunk, max(1, math.ceil(self.total_steps / self.batch_size)))

    @property
    def num_updates(self) -> int:
        """``total_steps / batch_size`` rounded up to whole chunks (one compiled shape)."""
        raw = max(1, math.ceil(self.total_steps / self.batch_size))
        return math.ceil(raw / self.updates_per_call) * self.updates_per_call

    def validate(self, num_devices: int = 1) -> PPOConfig:
        """Raise ``ValueError`` listing every bad value; cheap, runs before any compilation."""
        errors = []
        ints_pos = ("num_envs", "num_steps", "total_steps", "update_epochs", "num_minibatches",
                    "num_seeds", "updates_per_chunk", "keep_checkpoints", "eval_layouts")
        for name in ints_pos:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                errors.append(f"{name} must be a positive integer, got {v!r}")
        for name in ("checkpoint_every", "pool_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                errors.append(f"{name} must be a non-negative integer, got {v!r}")
        for name in ("lr", "adam_eps", "clip_eps", "vf_clip", "obs_clip"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                errors.append(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("vf_coef", "ent_coef", "kl_target", "kl_coeff", "max_grad_norm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                errors.append(f"{name} must be a finite number >= 0, got {v!r}")
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                errors.append(f"{name} must lie in [0, 1], got {v!r}")
        if self.vf_clip_mode not in ("value", "loss"):
            errors.append(f"vf_clip_mode must be 'value' or 'loss', got {self.vf_clip_mode!r}")
        hs = self.hidden_sizes
        if not hs or not all(isinstance(h, int) and h > 0 for h in hs):
            errors.append(f"hidden_sizes must be positive integers, got {self.hidden_sizes!r}")
        if self.parallel not in ("envs", "networks"):
            errors.append(f"parallel must be 'envs' or 'networks', got {self.parallel!r}")
        elif self.parallel == "networks" and num_devices > 1 and num_devices % 2:
            errors.append(f"parallel 'networks' needs an even number of devices (the actor on "
                          f"one half, the critic on the other), got {num_devices}")
        if not errors:
            _, shards = self.device_split(num_devices)
            if self.num_envs % shards:
                errors.append(f"num_envs {self.num_envs} is not divisible by the {shards} "
                              "devices it is split across" + (
                                  " (parallel 'networks' splits them within each half of the "
                                  "devices)" if shards != num_devices else ""))
            elif (self.batch_size // shards) % self.num_minibatches:
                errors.append(
                    f"the batch num_envs * num_steps = {self.num_envs} * {self.num_steps} = "
                    f"{self.batch_size}" + (f" ({self.batch_size // shards} per device)"
                                            if shards > 1 else "")
                    + f" is not divisible by num_minibatches = {self.num_minibatches}")
        if errors:
            raise ValueError("invalid PPO configuration: " + "; ".join(errors))
        return self


#: Named starting points; CLI flags override them field by field.
PRESETS: dict[str, dict[str, Any]] = {
    # Tuned for 2048 environments on a 2-core CPU (see the README's training section).
    "default": {},
    # The paper's RLlib table. RLlib collects `rollout_fragment_length` 30 steps per
    # environment until `train_batch_size` 1950 steps: 1950 / 30 = 65 environments x 30
    # steps. Its SGD minibatch of 128 does not divide 1950 (RLlib runs 15 of 128 plus one
    # of 30); we run 15 minibatches of 130. RLlib's vf_clip_param clips the squared value
    # error itself (vf_clip_mode "loss"); lr is constant; no gradient clipping (RLlib's
    # grad_clip=None); advantages are standardised (per minibatch here).
    "paper": dict(
        num_envs=65, num_steps=30, num_minibatches=15, update_epochs=30, lr=2.5e-4,
        anneal_lr=False, gamma=0.95, gae_lambda=1.0, clip_eps=0.3, kl_target=0.01,
        kl_coeff=0.2, ent_coef=0.0, vf_coef=1.0, vf_clip=10.0, vf_clip_mode="loss",
        max_grad_norm=0.0, total_steps=7020 * 1950, updates_per_chunk=20,
        # 450 sequential gradient steps on 130 samples per update: split the two networks
        # over two devices (two CPU cores) rather than the 65 environments, which don't split.
        parallel="networks",
    ),
}


def make_config(preset: str = "default", **overrides: Any) -> PPOConfig:
    """A preset with field overrides; unknown preset or field names are a ``ValueError``."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(PPOConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown PPO option(s) {unknown}; known: {sorted(fields)}")
    values = {**PRESETS[preset], **overrides}
    if "hidden_sizes" in values:
        values["hidden_sizes"] = tuple(values["hidden_sizes"])
    return PPOConfig(**values)


# ---------------------------------------------------------------------------------------
# 2. Networks, observation statistics, train state
# ---------------------------------------------------------------------------------------


class MLP(nn.Module):
    """tanh MLP; ``Dense_0 .. Dense_{L}`` in order (the export reads them in that order).
    Orthogonal init (gain sqrt 2 hidden, ``out_scale`` last) as in PureJaxRL/CleanRL."""

    hidden_sizes: Sequence[int]
    out_size: int
    out_scale: float

    @nn.compact
    def __call__(self, x):
        for h in self.hidden_sizes:
            x = nn.tanh(nn.Dense(h, kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)),
                                 bias_init=nn.initializers.zeros)(x))
        return nn.Dense(self.out_size, kernel_init=nn.initializers.orthogonal(self.out_scale),
                        bias_init=nn.initializers.zeros)(x)


def make_networks(config: PPOConfig, num_actions: int) -> tuple[MLP, MLP]:
    """Separate actor (logits over the actions) and critic (scalar value), as in the paper."""
    actor = MLP(tuple(config.hidden_sizes), num_actions, 0.01)
    critic = MLP(tuple(config.hidden_sizes), 1, 1.0)
    return actor, critic


def _transposed(tree):
    return {k: {"kernel": v["kernel"].swapaxes(-1, -2), "bias": v["bias"]}
            for k, v in tree.items()}


def stacked_forward(layers: dict, x):
    """The MLP on one network of :func:`stack_networks` (kernels ``(out, in)``)."""
    n = len(layers)
    for i in range(n):
        w, b = layers[f"Dense_{i}"]["kernel"], layers[f"Dense_{i}"]["bias"]
        x = jax.lax.dot_general(x, w, (((x.ndim - 1,), (1,)), ((), ()))) + b
        if i < n - 1:
            x = jnp.tanh(x)
    return x


def stack_networks(params: dict) -> dict:
    """``{"actor", "critic"}`` (flax params) -> ``{"Dense_i": {"kernel", "bias"}}`` with a
    leading axis of 2 (0 actor, 1 critic), the form the gradient steps work on. Both
    networks have the same hidden sizes, so one program steps them together (see
    :func:`make_train`); the critic's 1-wide head is zero-padded to the actor's width (the
    padding gets zero gradients and stays zero). Kernels are stored ``(out, in)``: XLA:CPU
    computes a weight gradient in that order, and Adam reading it transposed (strided) at
    every step cost ~10 % of the paper preset's update."""
    actor, critic = params["actor"]["params"], dict(params["critic"]["params"])
    head = f"Dense_{len(critic) - 1}"
    width = actor[head]["bias"].shape[-1] - 1
    critic[head] = {"kernel": jnp.pad(critic[head]["kernel"], ((0, 0), (0, width))),
                    "bias": jnp.pad(critic[head]["bias"], (0, width))}
    return jax.tree_util.tree_map(lambda a, c: jnp.stack([a, c]), _transposed(actor),
                                  _transposed(critic))


def unstack_networks(stacked: dict) -> dict:
    """The inverse of :func:`stack_networks` (exact)."""
    actor = _transposed(jax.tree_util.tree_map(lambda x: x[0], stacked))
    critic = _transposed(jax.tree_util.tree_map(lambda x: x[1], stacked))
    head = f"Dense_{len(critic) - 1}"
    critic[head] = {"kernel": critic[head]["kernel"][:, :1], "bias": critic[head]["bias"][:1]}
    return {"actor": {"params": actor}, "critic": {"params": critic}}


@struct.dataclass
class ObsStats:
    """Running mean/variance of raw observations ``(D,)``; ``count`` transitions seen."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, size: int) -> ObsStats:
        # count 1e-4 as gym's RunningMeanStd: the first batch sets the statistics.
        return cls(jnp.zeros(size, jnp.float32), jnp.ones(size, jnp.float32), jnp.float32(1e-4))

    def normalise(self, obs, clip: float):
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + export.OBS_NORM_EPS), -clip, clip)

    def merge(self, batch_mean, batch_var, batch_count) -> ObsStats:
        """Chan et al.'s parallel update of (mean, var, count) with a batch's moments."""
        delta = batch_mean - self.mean
        total = self.count + batch_count
        mean = self.mean + delta * batch_count / total
        m2 = (self.var * self.count + batch_var * batch_count
              + delta**2 * self.count * batch_count / total)
        return ObsStats(mean, m2 / total, total)


@struct.dataclass
class TrainState:
    """Everything a run needs to continue. With ``num_seeds`` K every leaf has a leading
    ``(K,)`` axis; ``env_state``/``obs`` then have ``(K, num_envs, ...)``."""

    params: dict  # {"actor": ..., "critic": ...}
    opt_state: Any  # optax Adam's state over stack_networks(params)
    obs_stats: ObsStats
    env_state: Any
    obs: jax.Array  # (num_envs, D) raw observations of the current states
    rng: jax.Array
    kl_coeff: jax.Array  # () adaptive KL coefficient (unused when kl_target == 0)
    update_step: jax.Array  # () int32 updates done


class Transition(NamedTuple):
    obs: jax.Array  # normalised
    action: jax.Array
    logp: jax.Array
    logits: jax.Array
    value: jax.Array
    reward: jax.Array  # with gamma * V(final_obs) added on truncation
    done: jax.Array  # terminated | truncated: cuts the GAE trace
    outcome: jax.Array  # task outcome code of the transition (0 while running)
    episode_return: jax.Array
    episode_length: jax.Array


# Per-update scalar metrics, in log order.
METRIC_NAMES = (
    "arrival_success_mean", "episode_return_mean", "episode_length_mean", "num_episodes",
    "collision_rate", "out_of_area_rate", "timeout_rate", "policy_loss", "value_loss",
    "entropy", "kl", "kl_coeff", "clip_frac", "explained_variance", "lr",
)


def bootstrap_truncated(reward, truncated, final_value, gamma: float):
    """Fold a time-limit truncation's continuation into its reward: ``r + gamma V(s_T)``.
    The episode still ends there for GAE (``done``), so nothing leaks across the reset."""
    return reward + gamma * final_value * truncated


def compute_gae(rewards, values, dones, last_value, gamma: float, gae_lambda: float):
    """Generalised advantage estimation over a rollout.

    ``rewards``, ``values``, ``dones`` ``(T, B)`` (``dones[t]``: the episode ended at
    transition ``t``, so ``t + 1`` is a new one); ``last_value`` ``(B,)`` = V of the state
    after the last transition. Returns ``(advantages, value targets)``, each ``(T, B)``.
    """

    def step(carry, x):
        gae, next_value = carry
        r, v, d = x
        nonterminal = 1.0 - d.astype(jnp.float32)
        delta = r + gamma * next_value * nonterminal - v
        gae = delta + gamma * gae_lambda * nonterminal * gae
        return (gae, v), gae

    _, adv = jax.lax.scan(step, (jnp.zeros_like(last_value), last_value),
                          (rewards, values, dones), reverse=True)
    return adv, adv + values


def permutation(key, n: int, rounds: int = 2):
    """A uniformly shuffled ``arange(n)`` (int32), as ``jax.random.permutation`` but ~4x
    cheaper on XLA:CPU, whose sort is fast only for one plain integer array: each round
    sorts ``uint32`` words holding random high bits over the index in the low
    ``ceil(log2 n)`` bits. Equal random parts keep their index order, so each round is a
    sort on ``32 - ceil(log2 n)`` random bits; ``rounds`` of them compose to a permutation
    that is uniform up to ties in every round (``jax.random.permutation`` likewise sorts
    2 rounds of 32-bit keys). For ``n > 2**16`` (under 16 random bits) it falls back to
    ``jax.random.permutation``."""
    if n > 2**16:
        return jax.random.permutation(key, n)
    bits = max(1, (n - 1).bit_length())
    mask = jnp.uint32((1 << bits) - 1)
    perm = jnp.arange(n, dtype=jnp.int32)
    for k in jax.random.split(key, rounds):
        words = (jax.random.bits(k, (n,), jnp.uint32) & ~mask) | jnp.arange(n, dtype=jnp.uint32)
        perm = perm[(jax.lax.sort(words) & mask).astype(jnp.int32)]
    return perm


# ---------------------------------------------------------------------------------------
# 3. The update
# ---------------------------------------------------------------------------------------


class Trainer(NamedTuple):
    """What :func:`make_train` returns. ``init(key) -> TrainState`` (seeds batched),
    ``update(state) -> (state, metrics)`` one pure iteration on one seed and one device,
    ``run_chunk(state, n) -> (state, metrics (n, K) each)`` jitted and sharded,
    ``actor_logits(params, obs_stats, raw_obs) -> logits``, ``place(state)`` puts a state
    (e.g. restored from a checkpoint) where ``run_chunk`` expects it."""

    config: PPOConfig
    env: Any
    env_params: Any
    actor: MLP
    critic: MLP
    num_devices: int
    init: Callable
    update: Callable
    run_chunk: Callable
    actor_logits: Callable
    place: Callable


DEVICE_AXIS = "devices"  # environment shards
NET_AXIS = "networks"  # with parallel "networks": 0 actor, 1 critic


def make_train(config: PPOConfig, env, env_params, devices: Sequence | None = None) -> Trainer:
    """Build the PPO trainer for a gymnax-style ``env`` (``reset``/``step`` with ``info``
    holding ``truncated`` and ``final_obs``). ``devices``: default ``jax.devices()``; with
    more than one, environments are sharded across them."""
    devices = list(devices if devices is not None else jax.devices())
    n_dev = len(devices)
    config.validate(n_dev)
    n_net, n_shard = config.device_split(n_dev)
    num_actions = env.num_actions
    obs_size = env.observation_size(env_params)
    actor, critic = make_networks(config, num_actions)
    envs_local = config.num_envs // n_shard
    batch_local = envs_local * config.num_steps
    mb_local = batch_local // config.num_minibatches
    n_opt_steps = config.num_updates * config.update_epochs * config.num_minibatches
    if config.anneal_lr:
        lr_schedule = optax.linear_schedule(config.lr, 0.0, n_opt_steps)
    else:
        lr_schedule = optax.constant_schedule(config.lr)
    # Adam over the stacked networks (stack_networks); the global-norm clip, which spans
    # both networks, is applied by hand so that it also works with them on two devices.
    tx = optax.adam(lr_schedule, eps=config.adam_eps)
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def pmean(x):
        """Mean over the environment shards."""
        return jax.lax.pmean(x, DEVICE_AXIS) if n_shard > 1 else x

    def device_key(key):
        # Per environment shard; the two network groups roll out the same shard alike.
        return jax.random.fold_in(key, jax.lax.axis_index(DEVICE_AXIS)) if n_shard > 1 else key

    def stacked_part(tree):
        """This network group's slice of a stacked tree (scalars, e.g. Adam's count, are
        shared); identity without a network split."""
        if n_net == 1:
            return tree
        g = jax.lax.axis_index(NET_AXIS)
        return jax.tree_util.tree_map(lambda x: x[g] if x.ndim else x, tree)

    def gather_parts(tree):
        """The inverse of :func:`stacked_part`: both groups' slices, stacked, on each."""
        if n_net == 1:
            return tree
        return jax.tree_util.tree_map(
            lambda x: jax.lax.all_gather(x, NET_AXIS) if x.ndim else x, tree)

    def actor_logits(params, obs_stats, raw_obs):
        return actor.apply(params["actor"], obs_stats.normalise(raw_obs, config.obs_clip))

    @jax.jit
    def init_params(key):
        k_a, k_c, _, _ = jax.random.split(key, 4)
        dummy = jnp.zeros((obs_size,), jnp.float32)
        return {"actor": actor.init(k_a, dummy), "critic": critic.init(k_c, dummy)}

    def init_one(key, params) -> TrainState:
        _, _, k_env, k_run = jax.random.split(key, 4)
        obs, env_state = v_reset(jax.random.split(k_env, config.num_envs), env_params)
        return TrainState(params=params,
                          opt_state=tx.init(stack_networks(params)),
                          obs_stats=ObsStats.create(obs_size), env_state=env_state, obs=obs,
                          rng=k_run, kl_coeff=jnp.float32(config.kl_coeff),
                          update_step=jnp.int32(0))

    def update(ts: TrainState):
        """One PPO iteration for one seed on this device's share of the environments."""
        rng, k_roll, k_perm = jax.random.split(ts.rng, 3)
        k_roll, k_perm = device_key(k_roll), device_key(k_perm)
        stats, params = ts.obs_stats, ts.params

        # -- rollout: num_steps x envs_local transitions, statistics frozen --------------
        def env_step(carry, key):
            env_state, obs = carry
            k_act, k_env = jax.random.split(key)
            nobs = stats.normalise(obs, config.obs_clip)
            logits = actor.apply(params["actor"], nobs)
            value = critic.apply(params["critic"], nobs)[..., 0]
            action = jax.random.categorical(k_act, logits)
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)[:, 0]
            next_obs, env_state, reward, done, info = v_step(
                jax.random.split(k_env, envs_local), env_state, action, env_params)
            # Truncation bootstrap: the time limit is not terminal, so the return goes on
            # past it as V(final_obs) (computed with the rollout's statistics).
            v_final = critic.apply(params["critic"],
                                   stats.normalise(info["final_obs"], config.obs_clip))[..., 0]
            reward = bootstrap_truncated(reward, info["truncated"], v_final, config.gamma)
            tr = Transition(nobs, action, logp, logits, value, reward, done, info["outcome"],
                            info["episode_return"], info["episode_length"])
            return (env_state, next_obs), (tr, obs)

        (env_state, last_obs), (traj, raw_obs) = jax.lax.scan(
            env_step, (ts.env_state, ts.obs), jax.random.split(k_roll, config.num_steps))
        last_nobs = stats.normalise(last_obs, config.obs_clip)
        last_val = critic.apply(params["critic"], last_nobs)[..., 0]

        # -- GAE (the trace is cut at every episode end, truncations included) ----------
        adv, targets = compute_gae(traj.reward, traj.value, traj.done, last_val, config.gamma,
                                   config.gae_lambda)

        # -- epochs x minibatches ------------------------------------------------------
        # The actor and the critic share no parameters and have the same hidden sizes, so
        # they are stepped as one stacked network (stack_networks): on one device a vmap
        # over the pair, which batches their matmuls; with parallel "networks" each device
        # group holds and steps one of them and the groups exchange results at the end.
        def net_loss(p, is_actor, kl_coeff, mb):
            """One network's loss: the actor's (PPO surrogate, entropy, KL) or the critic's
            (value error) on the same head output. Metrics of the other network are 0."""
            out = stacked_forward(p, mb["obs"])
            logp_all = jax.nn.log_softmax(out)
            logp = jnp.take_along_axis(logp_all, mb["action"][:, None], -1)[:, 0]
            ratio = jnp.exp(logp - mb["logp"])
            a = mb["adv"]
            if config.norm_adv:
                # Statistics over the global minibatch when sharded.
                m = pmean(a.mean())
                s = jnp.sqrt(pmean(((a - m) ** 2).mean()))
                a = (a - m) / (s + 1e-8)
            clipped = jnp.clip(ratio, 1 - config.clip_eps, 1 + config.clip_eps)
            pg = -jnp.minimum(ratio * a, clipped * a).mean()
            old_logp_all = jax.nn.log_softmax(mb["logits"])
            kl = jnp.sum(jnp.exp(old_logp_all) * (old_logp_all - logp_all), -1).mean()  # old||new
            ent = -jnp.sum(jnp.exp(logp_all) * logp_all, -1).mean()
            actor_total = pg - config.ent_coef * ent
            if config.kl_target > 0:
                actor_total = actor_total + kl_coeff * kl
            clip_frac = jnp.mean(jnp.abs(ratio - 1.0) > config.clip_eps)

            v, tgt = out[:, 0], mb["target"]
            if config.vf_clip_mode == "value":
                v_clipped = mb["value"] + jnp.clip(v - mb["value"], -config.vf_clip,
                                                   config.vf_clip)
                vf = 0.5 * jnp.maximum((v - tgt) ** 2, (v_clipped - tgt) ** 2).mean()
            else:
                vf = jnp.clip((v - tgt) ** 2, 0.0, config.vf_clip).mean()
            total = jnp.where(is_actor, actor_total, config.vf_coef * vf)
            aux = {"pg": pg, "ent": ent, "kl": kl, "clip_frac": clip_frac}
            aux = {k: jnp.where(is_actor, x, 0.0) for k, x in aux.items()}
            return total, {**aux, "vf": jnp.where(is_actor, 0.0, vf)}

        if n_net == 1:
            def loss_fn(p, kl_coeff, mb):
                totals, aux = jax.vmap(net_loss, in_axes=(0, 0, None, None))(
                    p, jnp.array([True, False]), kl_coeff, mb)
                return totals.sum(), jax.tree_util.tree_map(jnp.sum, aux)
        else:
            def loss_fn(p, kl_coeff, mb):
                return net_loss(p, jax.lax.axis_index(NET_AXIS) == 0, kl_coeff, mb)

        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

        def minibatch(carry, mb):
            p, opt_state = carry
            (_, aux), grads = grad_fn(p, ts.kl_coeff, mb)
            grads = pmean(grads)
            if config.max_grad_norm > 0:
                # optax.clip_by_global_norm over both networks.
                sq = sum(jnp.sum(g * g) for g in jax.tree_util.tree_leaves(grads))
                norm = jnp.sqrt(jax.lax.psum(sq, NET_AXIS) if n_net > 1 else sq)
                scale = jnp.where(norm < config.max_grad_norm, 1.0, config.max_grad_norm / norm)
                grads = jax.tree_util.tree_map(lambda g: g * scale, grads)
            upd, opt_state = tx.update(grads, opt_state, p)
            return (optax.apply_updates(p, upd), opt_state), aux

        flat = {"obs": traj.obs, "action": traj.action, "logp": traj.logp,
                "logits": traj.logits, "value": traj.value, "adv": adv, "target": targets}
        flat = jax.tree_util.tree_map(lambda x: x.reshape((batch_local,) + x.shape[2:]), flat)

        def epoch(carry, key):
            perm = permutation(key, batch_local)
            mbs = jax.tree_util.tree_map(
                lambda x: x[perm].reshape((config.num_minibatches, mb_local) + x.shape[1:]), flat)
            return jax.lax.scan(minibatch, carry, mbs)

        carry = stacked_part((stack_networks(params), ts.opt_state))
        carry, aux = jax.lax.scan(epoch, carry, jax.random.split(k_perm, config.update_epochs))
        stacked, opt_state = gather_parts(carry)
        params = unstack_networks(stacked)
        aux = jax.tree_util.tree_map(lambda x: pmean(x.mean()), aux)
        if n_net > 1:
            aux = jax.lax.psum(aux, NET_AXIS)
        pg, vf, ent, kl, clip_frac = (aux[k] for k in ("pg", "vf", "ent", "kl", "clip_frac"))

        # -- adaptive KL coefficient (RLlib), statistics merge --------------------------
        kl_coeff = ts.kl_coeff
        if config.kl_target > 0:
            kl_coeff = jnp.where(kl > 2.0 * config.kl_target, kl_coeff * 1.5,
                                 jnp.where(kl < 0.5 * config.kl_target, kl_coeff * 0.5, kl_coeff))
        flat_obs = raw_obs.reshape((batch_local, obs_size))
        b_mean = pmean(flat_obs.mean(0))
        b_var = pmean(((flat_obs - b_mean) ** 2).mean(0))
        obs_stats = stats.merge(b_mean, b_var, jnp.float32(config.batch_size))

        # -- metrics, reduced here (episodes that ended during this rollout) -----------
        ended = traj.done.astype(jnp.float32)
        n_ep = jnp.maximum(pmean(ended.sum()), 1e-9) * n_shard  # global count

        def ep_mean(x):
            return pmean((x * ended).sum()) * n_shard / n_ep

        def rate(code):
            return ep_mean((traj.outcome == code).astype(jnp.float32))

        has_ep = n_ep >= 1.0
        var_t = pmean(jnp.var(targets))
        ev = 1.0 - pmean(jnp.var(targets - traj.value)) / jnp.maximum(var_t, 1e-8)
        step = ts.update_step * config.update_epochs * config.num_minibatches
        metrics = {
            "arrival_success_mean": jnp.where(has_ep, rate(task.SUCCESS), jnp.nan),
            "episode_return_mean": jnp.where(has_ep, ep_mean(traj.episode_return), jnp.nan),
            "episode_length_mean": jnp.where(
                has_ep, ep_mean(traj.episode_length.astype(jnp.float32)), jnp.nan),
            "num_episodes": jnp.where(has_ep, n_ep, 0.0),
            "collision_rate": jnp.where(has_ep, rate(task.COLLISION), jnp.nan),
            "out_of_area_rate": jnp.where(has_ep, rate(task.OUT_OF_AREA), jnp.nan),
            "timeout_rate": jnp.where(has_ep, rate(task.TIMEOUT), jnp.nan),
            "policy_loss": pg, "value_loss": vf, "entropy": ent, "kl": kl,
            "kl_coeff": ts.kl_coeff, "clip_frac": clip_frac, "explained_variance": ev,
            "lr": jnp.asarray(lr_schedule(step), jnp.float32),
        }
        new_ts = TrainState(params=params, opt_state=opt_state, obs_stats=obs_stats,
                            env_state=env_state, obs=last_obs, rng=rng, kl_coeff=kl_coeff,
                            update_step=ts.update_step + 1)
        return new_ts, metrics

    vmapped_init = jax.jit(jax.vmap(init_one))

    def init_seeds(key):
        keys = jax.random.split(key, config.num_seeds)
        # Networks are initialised seed by seed, outside vmap: a vmapped orthogonal init
        # runs a batched QR (LAPACK) that was seen to hang intermittently on XLA:CPU.
        ps = [init_params(k) for k in keys]
        params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)
        return vmapped_init(keys, params)

    def chunk(ts: TrainState, num_updates: int):
        # vmap over seeds inside the scan: one row of (K,) scalars per update.
        return jax.lax.scan(lambda s, _: jax.vmap(update)(s), ts, None, length=num_updates)

    if n_dev > 1:
        mesh = jax.sharding.Mesh(np.asarray(devices).reshape(n_net, n_shard),
                                 (NET_AXIS, DEVICE_AXIS))
        P = jax.sharding.PartitionSpec

        def specs(ts):
            # Environments (axis 1 after the seed axis) are split; the rest is replicated.
            rep = jax.tree_util.tree_map(lambda _: P(), ts)
            return rep.replace(
                env_state=jax.tree_util.tree_map(lambda _: P(None, DEVICE_AXIS), ts.env_state),
                obs=P(None, DEVICE_AXIS))

        def shard(ts):
            return jax.tree_util.tree_map(
                lambda x, s: jax.device_put(x, jax.sharding.NamedSharding(mesh, s)), ts, specs(ts))

        @functools.partial(jax.jit, static_argnums=1)
        def run_chunk(ts, num_updates):
            f = jax.shard_map(lambda s: chunk(s, num_updates), mesh=mesh, in_specs=(specs(ts),),
                              out_specs=(specs(ts), P()), check_vma=False)
            return f(ts)

        def init(key):
            return shard(init_seeds(key))

        place = shard
    else:
        run_chunk = jax.jit(chunk, static_argnums=1)

        def init(key):
            return init_seeds(key)

        def place(ts):
            # Uncommitted arrays, as init returns: a restored (device-committed) state would
            # otherwise miss run_chunk's compilation cache and compile it again.
            return jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), ts)

    return Trainer(config, env, env_params, actor, critic, n_dev, init, update, run_chunk,
                   actor_logits, place)


def actor_layers(actor_params) -> list[tuple[np.ndarray, np.ndarray]]:
    """The actor's ``(kernel (in, out), bias (out,))`` pairs from input to logits."""
    p = actor_params["params"]
    n = len(p)
    return [(np.asarray(p[f"Dense_{i}"]["kernel"]), np.asarray(p[f"Dense_{i}"]["bias"]))
            for i in range(n)]


def seed_slice(tree, k: int):
    """Seed ``k`` of a seed-batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


# ---------------------------------------------------------------------------------------
# 4. Greedy evaluation on held-out layouts
# ---------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=(0, 2, 4))
def _greedy_rollout(logits_fn, policy_params, env, env_params, max_steps, layouts):
    obs, state = jax.vmap(env.reset_to_layout, in_axes=(0, None))(layouts, env_params)
    n = obs.shape[0]
    step = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))
    keys = jax.random.split(jax.random.PRNGKey(0), n)  # noise keys (noise off by default)

    def body(carry, t):
        obs, state, done, outcome, ret, length = carry
        action = jnp.argmax(logits_fn(policy_params, obs), -1)
        ks = jax.vmap(jax.random.fold_in, (0, None))(keys, t)
        obs2, state2, r, d, info = step(ks, state, action, env_params)
        # Finished episodes are frozen: keep their state, outcome and return.
        keep = lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)
        state = jax.tree_util.tree_map(keep, state, state2)
        obs = keep(obs, obs2)
        outcome = jnp.where(done, outcome, info["outcome"])
        ret = jnp.where(done, ret, ret + r)
        length = jnp.where(done, length, length + 1)
        return (obs, state, done | d, outcome, ret, length), None

    init = (obs, state, jnp.zeros(n, bool), jnp.zeros(n, jnp.int32), jnp.zeros(n),
            jnp.zeros(n, jnp.int32))
    (_, _, done, outcome, ret, length), _ = jax.lax.scan(body, init, jnp.arange(max_steps))
    outcome = jnp.where(done, outcome, task.TIMEOUT)
    return outcome, ret, length


def evaluate_greedy(logits_fn, policy_params, env, env_params, num_layouts: int = 1000,
                    seed: int = 10_000) -> dict:
    """Greedy (argmax) episodes on layouts ``0 .. num_layouts-1`` of the held-out seeded set
    ``seed`` (``env.layouts``), ``config.max_steps`` steps each.

    ``logits_fn(policy_params, raw_obs (B, D)) -> logits (B, A)`` must be hashable (a
    module-level function or a bound method), so evaluations of several checkpoints share
    one compilation. Returns rates of success / collision / out_of_area / timeout and the
    mean return and length.
    """
    layouts = env.layouts(seed, num_layouts, env_params)
    outcome, ret, length = _greedy_rollout(logits_fn, policy_params, env, env_params,
                                           env_params.config.max_steps, layouts)
    outcome = np.asarray(outcome)
    res = {name: float(np.mean(outcome == code)) for code, name in enumerate(task.OUTCOME_NAMES)
           if code != task.RUNNING}
    res.update(episodes=int(num_layouts), return_mean=float(np.mean(ret)),
               length_mean=float(np.mean(length)), seed=int(seed))
    return res


class _ActorFn:
    """Hashable logits function of a trainer's actor, for :func:`evaluate_greedy`."""

    def __init__(self, actor: MLP, obs_clip: float):
        self.actor, self.obs_clip = actor, obs_clip

    def __hash__(self):
        return hash((self.actor, self.obs_clip))

    def __eq__(self, other):
        return (isinstance(other, _ActorFn)
                and (self.actor, self.obs_clip) == (other.actor, other.obs_clip))

    def __call__(self, policy_params, obs):
        params, stats = policy_params
        return self.actor.apply(params, stats.normalise(obs, self.obs_clip))


# ---------------------------------------------------------------------------------------
# 5. The run: chunked loop, logs, checkpoints, export
# ---------------------------------------------------------------------------------------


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
            max_to_keep=1, create=True, best_fn=lambda m: m["arrival_success_mean"],
            best_mode="max")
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
        step = step if step is not None else (mngr.latest_step() if which == "latest"
                                              else mngr.best_step())
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint in {mngr.directory}")
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
        out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                         meta=ocp.args.JsonRestore()))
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
    for ax, key, title in ((axes[0], "arrival_success_mean", "arrival_success_mean"),
                           (axes[1], "episode_return_mean", "episode_return_mean")):
        for s in seeds:
            pts = [(r["env_steps"], r[key]) for r in rows if r["seed"] == s and r[key] is not None]
            if pts:
                x, y = zip(*pts, strict=True)
                ax.plot(np.asarray(x) / 1e6, y, lw=1.0, alpha=0.8 if len(seeds) == 1 else 0.5,
                        label=f"seed {s}" if len(seeds) > 1 else None)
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
    return {"mean": float(v.mean()), "median": float(np.median(v)), "min": float(v.min()),
            "max": float(v.max())}


def _fmt_time(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


# Fields that do not change the compiled program: runs differing only in these share one
# trainer (and its compilations) within a process, e.g. a run and its resumption.
_RUN_ONLY_FIELDS = ("seed", "checkpoint_every", "keep_checkpoints", "eval_layouts", "eval_seed")
_TRAINERS: dict = {}


def _cached_trainer(config: PPOConfig, env_cfg: task.CorridorConfig, devices: tuple):
    key = (dataclasses.replace(config, **{f: getattr(PPOConfig, f) for f in _RUN_ONLY_FIELDS}),
           env_cfg, devices)
    if key not in _TRAINERS:
        if len(_TRAINERS) >= 4:  # bound the memory held by compiled programs
            _TRAINERS.pop(next(iter(_TRAINERS)))
        env = env_mod.CorridorEnv(env_cfg, pool_size=config.pool_size)
        env_params = env.default_params
        _TRAINERS[key] = (env, env_params, make_train(config, env, env_params, list(devices)))
    return _TRAINERS[key]


class ResumeError(ValueError):
    """A run folder that cannot be resumed (the CLI reports it as a usage error)."""


def _device_note(config: PPOConfig, n: int) -> str:
    nets, shards = config.device_split(n)
    if nets == 1:
        return f"{n} device(s)" + (" (environments split)" if n > 1 else "")
    return (f"{n} devices (actor | critic" + (f", environments split {shards} ways" if shards > 1
                                              else "") + ")")


def train(config: PPOConfig, env_overrides: dict | None = None, out: str | None = None,
          resume: str | None = None, log: Callable[[str], None] = print,
          devices: Sequence | None = None, stop_after_chunks: int | None = None) -> dict:
    """Run PPO end to end and write the run folder. Returns a dict with the run folder, the
    curves' summary and the greedy evaluation. ``resume``: a run folder to continue (its
    saved configuration is used; ``config`` may only raise ``total_steps``).
    ``stop_after_chunks``: stop (with a checkpoint) after that many chunks in this call, as a
    time-boxed job or Ctrl-C does; the run folder can then be resumed."""
    env_overrides = dict(env_overrides or {})
    devices = list(devices if devices is not None else jax.devices())
    config.validate(len(devices))
    env_cfg = _make_env_config(env_overrides)
    if resume is not None:
        run_dir = resume
    else:
        run_dir = out or os.path.join("runs", datetime.datetime.now().strftime("ppo-%Y%m%d-%H%M%S"))
        if os.path.exists(os.path.join(run_dir, "config.json")):
            raise FileExistsError(f"{run_dir} already holds a run; pass --resume {run_dir} to "
                                  "continue it or choose another --out")
    os.makedirs(run_dir, exist_ok=True)
    resolved = {"ppo": dataclasses.asdict(config), "env_overrides": env_overrides,
                "env": export.config_to_dict(env_cfg), "devices": [str(d) for d in devices],
                "batch_size": config.batch_size, "minibatch_size": config.minibatch_size,
                "num_updates": config.num_updates}

    def write_config():
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(resolved, f, indent=2)

    if resume is None:
        write_config()
    t_start = time.time()
    env, env_params, trainer = _cached_trainer(config, env_cfg, tuple(devices))
    ts = trainer.init(jax.random.PRNGKey(config.seed))
    ckpt = Checkpointer(run_dir, config.keep_checkpoints)
    rows = read_metrics(run_dir) if resume else []
    if resume is not None:
        try:
            ts, meta = ckpt.restore(ts)
        except ValueError as e:  # orbax: the saved tree differs from this version's state
            raise ResumeError(
                f"--resume {run_dir}: its checkpoint does not match this version's training "
                "state (written by an older jaxrov, whose optimiser state had another layout?); "
                f"start a new run. Orbax said: {str(e).strip().splitlines()[0]}") from e
        ts = trainer.place(ts)
        write_config()  # only once the run is known to continue (a new total_steps)
        log(f"resumed {run_dir} at update {int(meta['update'])} "
            f"({int(meta['env_steps']):,} env steps)")
        # Drop metric rows written after the checkpoint (the run was stopped mid-way).
        rows = [r for r in rows if r["update"] < int(meta["update"])]
        for name in ("metrics.jsonl", "metrics.csv"):
            p = os.path.join(run_dir, name)
            if os.path.exists(p):
                os.remove(p)
        header = ["update", "seed", "env_steps", "steps_per_s", *METRIC_NAMES]
        if rows:
            _write_metrics(run_dir, rows, header, first=True)
    header = ["update", "seed", "env_steps", "steps_per_s", *METRIC_NAMES]

    done_updates = int(np.asarray(ts.update_step).reshape(-1)[0])
    total = config.num_updates
    k_seeds = config.num_seeds
    log(f"PPO on {env.name}: {config.num_envs} envs x {config.num_steps} steps = "
        f"{config.batch_size} per update, {total} updates ({total * config.batch_size:,} env "
        f"steps), {k_seeds} seed(s), {_device_note(config, len(devices))} -> {run_dir}")
    chunk_n = config.updates_per_call
    compile_s = None
    n_chunks = 0
    best_success = ckpt.best_metric()
    steps_done_this_session = 0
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
        if compile_s is None:
            compile_s = dt  # includes the first chunk's run time
        steps = chunk_n * config.batch_size * k_seeds
        steps_done_this_session += steps
        sps = steps / dt
        new_rows = []
        for i in range(chunk_n):
            u = done_updates + i
            for s in range(k_seeds):
                r = {"update": u, "seed": config.seed + s, "env_steps": (u + 1) * config.batch_size,
                     "steps_per_s": round(sps, 1)}
                r.update({k: _json_value(metrics[k][i, s]) for k in METRIC_NAMES})
                new_rows.append(r)
        _write_metrics(run_dir, new_rows, header, first=not rows)
        rows.extend(new_rows)
        done_updates += chunk_n
        n_chunks += 1
        succ = float(np.nanmean(metrics["arrival_success_mean"]))
        ret = float(np.nanmean(metrics["episode_return_mean"]))
        rate_all = steps_done_this_session / (time.time() - t_loop)
        eta = (total - done_updates) * config.batch_size * k_seeds / max(rate_all, 1e-9)
        log(f"[{_fmt_time(time.time() - t_start)}] steps {done_updates * config.batch_size:>11,} "
            f"({100 * done_updates / total:5.1f}%)  {sps:>9,.0f} steps/s  "
            f"success {succ:6.3f}  return {ret:7.2f}  kl {float(np.mean(metrics['kl'])):.4f}  "
            f"ETA {_fmt_time(eta)}")
        stop = stop_after_chunks is not None and n_chunks >= stop_after_chunks
        if ((config.checkpoint_every and n_chunks % config.checkpoint_every == 0)
                or done_updates >= total or stop):
            is_best = math.isfinite(succ) and (best_success is None or succ > best_success)
            ckpt.save(done_updates, ts, {"update": done_updates,
                                         "env_steps": done_updates * config.batch_size,
                                         "arrival_success_mean": _json_value(succ)},
                      succ if is_best else None)
            best_success = succ if is_best else best_success
        if stop:
            interrupted = True
            break
    if interrupted and (ckpt.latest.latest_step() or 0) < done_updates:
        ckpt.save(done_updates, ts, {"update": done_updates,
                                     "env_steps": done_updates * config.batch_size,
                                     "arrival_success_mean": None}, None)
    ckpt.close()
    train_s = time.time() - t_start

    # -- export, evaluation, summary -------------------------------------------------
    plot_curves(run_dir, rows)
    actor_fn = _ActorFn(trainer.actor, config.obs_clip)
    evals, paths = [], []
    for s in range(k_seeds):
        params = seed_slice(ts.params, s)
        stats = seed_slice(ts.obs_stats, s)
        # An interrupted run is exported but not evaluated (it is meant to be resumed).
        res = None if interrupted else evaluate_greedy(
            actor_fn, (params["actor"], stats), env, env_params, config.eval_layouts,
            config.eval_seed)
        evals.append(res)
        name = "policy.npz" if k_seeds == 1 else f"policy_seed{config.seed + s}.npz"
        info = {"run": os.path.abspath(run_dir), "seed": config.seed + s,
                "env_steps": done_updates * config.batch_size, "greedy_eval": res}
        paths.append(export.save_policy(os.path.join(run_dir, name),
                                        actor_layers(jax.device_get(params["actor"])),
                                        np.asarray(stats.mean), np.asarray(stats.var), env_cfg,
                                        obs_clip=config.obs_clip, info=info))
    if k_seeds > 1:
        # policy.npz: the seed with the best final training success (not chosen on the
        # held-out evaluation, which stays an unbiased estimate).
        last_succ = [np.nanmean([r["arrival_success_mean"] or np.nan for r in rows
                                 if r["seed"] == config.seed + s][-chunk_n:])
                     for s in range(k_seeds)]
        best = int(np.nanargmax(last_succ)) if np.any(np.isfinite(last_succ)) else 0
        shutil.copyfile(paths[best], os.path.join(run_dir, "policy.npz"))
    summary = {}
    for s in range(k_seeds):
        sr = [r for r in rows if r["seed"] == config.seed + s]
        summary[config.seed + s] = {
            "arrival_success_mean": curve_summary([r["arrival_success_mean"] for r in sr]),
            "episode_return_mean": curve_summary([r["episode_return_mean"] for r in sr]),
        }
    result = {"run_dir": run_dir, "train_seconds": train_s, "first_chunk_seconds": compile_s,
              "env_steps": done_updates * config.batch_size, "curves": summary,
              "greedy_eval": evals}
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(result, f, indent=2, default=str)

    log(f"\nTraining: {done_updates * config.batch_size:,} env steps x {k_seeds} seed(s) in "
        f"{_fmt_time(train_s)} (first chunk incl. compilation {compile_s or 0:.1f} s)")
    for s, cs in summary.items():
        for key in ("arrival_success_mean", "episode_return_mean"):
            c = cs[key]
            if c["mean"] is not None:
                log(f"  seed {s} {key:<21} mean {c['mean']:7.3f}  median {c['median']:7.3f}  "
                    f"min {c['min']:7.3f}  max {c['max']:7.3f}")
    for s, res in enumerate(evals):
        if res is None:
            continue
        log(f"Greedy evaluation, seed {config.seed + s}, {res['episodes']} held-out layouts "
            f"(layout seed {res['seed']}): success {res['success']:.3f}  collision "
            f"{res['collision']:.3f}  out-of-area {res['out_of_area']:.3f}  timeout "
            f"{res['timeout']:.3f}  return {res['return_mean']:.2f}")
    log(f"Run folder: {run_dir} (policy.npz, metrics.jsonl/csv, training_curves.png, "
        "checkpoints/, config.json, summary.json)")
    result["state"] = ts  # not in summary.json: the final TrainState, for notebooks and tests
    result["interrupted"] = interrupted
    return result


def _make_env_config(env_overrides: dict) -> task.CorridorConfig:
    fields = {f.name for f in dataclasses.fields(task.CorridorConfig)}
    unknown = sorted(set(env_overrides) - fields)
    if unknown:
        raise ValueError(f"unknown environment option(s) {unknown}; known: {sorted(fields)}")
    return dataclasses.replace(task.CorridorConfig(), **env_overrides)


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


def auto_cpu_devices(config: PPOConfig, cores: int | None = None) -> int:
    """How many XLA:CPU devices (one thread each) a run on a ``cores``-core CPU should use:
    2 for parallel "networks" (one per network), else the most devices up to one per core
    that the environments divide into. XLA:CPU gains little from its own threads on
    these small programs (see the README's training section), so a device per core is
    how a CPU run uses its cores."""
    cores = cores or os.cpu_count() or 1
    if config.parallel == "networks":
        return 2 if cores >= 2 else 1
    for d in range(cores, 0, -1):
        try:
            config.validate(d)
            return d
        except ValueError:
            continue
    return 1


def use_cpu_devices(n: int) -> int:
    """Ask JAX for ``n`` CPU devices. Only possible before JAX starts its backends (the
    first computation); afterwards the devices it has are kept. Returns the CPU device
    count JAX has (``n`` when it could be set)."""
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # backends already initialised (e.g. called from a notebook)
        pass
    return len(jax.devices("cpu"))


def _parse_cpu_devices(s: str):
    if s == "auto":
        return s
    n = _parse_int(s)
    if n <= 0:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a positive integer, got {s!r}")
    return n


_CHOICES = {"vf_clip_mode": ("value", "loss"), "parallel": ("envs", "networks")}
_HELP = {"parallel": "envs: the environments are split across the devices; networks: the actor "
                     "and the critic step at once on two halves of them (the paper preset)",
         "vf_clip_mode": "value: clip V around the old V (PPO2); loss: clip the squared error "
                         "(RLlib, the paper preset)"}


def build_parser() -> argparse.ArgumentParser:
    """Flags generated from :class:`PPOConfig` (``--num-envs``, ``--lr``, ...) plus run options.
    Config flags default to "not given" so that preset values are kept unless overridden."""
    p = argparse.ArgumentParser(
        prog="python -m jaxrov.ppo",
        description="Train the corridor PPO agent (pure JAX). Flags override the preset.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", default="default", help=f"one of {sorted(PRESETS)}")
    p.add_argument("--out", default=None, help="run folder (default runs/ppo-YYYYmmdd-HHMMSS)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument("--env", action="append", type=_env_override, default=[], metavar="KEY=VALUE",
                   help="environment (CorridorConfig) override, e.g. --env n_obstacles=5")
    p.add_argument("--cpu-devices", type=_parse_cpu_devices, default="auto", metavar="N|auto",
                   help="XLA:CPU devices to split the work across, one thread each (auto: see "
                        "auto_cpu_devices; 2 on a 2-core CPU). No effect on an accelerator, or "
                        "when XLA_FLAGS sets --xla_force_host_platform_device_count")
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
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(PPOConfig)
             if hasattr(args, f.name)}
    env_overrides = dict(args.env)
    try:
        if args.resume is not None:
            path = os.path.join(args.resume, "config.json")
            if not os.path.exists(path):
                raise ValueError(f"--resume {args.resume}: no config.json there (not a run folder)")
            with open(path) as f:
                saved = json.load(f)
            base = dict(saved["ppo"])
            changed = {k: v for k, v in given.items() if k != "total_steps" and
                       (tuple(v) if isinstance(v, tuple) else v) != (
                           tuple(base[k]) if isinstance(base[k], list) else base[k])}
            if changed or env_overrides or args.preset != "default":
                raise ValueError("--resume continues a run with its saved configuration; only "
                                 f"--total-steps may change (got {sorted(changed) or ''}"
                                 f"{' --env' if env_overrides else ''}"
                                 f"{' --preset' if args.preset != 'default' else ''})")
            base.update(given)
            base["hidden_sizes"] = tuple(base["hidden_sizes"])
            config = PPOConfig(**base)
            env_overrides = saved.get("env_overrides", {})
        else:
            config = make_config(args.preset, **given)
        _make_env_config(env_overrides)
        config.validate()
        if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
            want = (auto_cpu_devices(config) if args.cpu_devices == "auto"
                    else args.cpu_devices)
            got = use_cpu_devices(want)
            if args.cpu_devices != "auto" and got != want:
                raise ValueError(f"--cpu-devices {want}: JAX already runs with {got} CPU "
                                 "device(s); it can only be set before JAX's first computation")
        config.validate(len(jax.devices()))
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    try:
        return train(config, env_overrides, out=args.out, resume=args.resume,
                     log=functools.partial(print, flush=True))
    except ResumeError as e:
        parser.error(str(e))


if __name__ == "__main__":
    main(sys.argv[1:])
