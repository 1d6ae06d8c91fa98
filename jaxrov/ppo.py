"""PPO in pure JAX, PureJaxRL style: the algorithm only, for any gymnax-style environment.

Read top to bottom: 1. :class:`PPOConfig`, every hyperparameter, validated before anything
compiles; 2. the :class:`TrainState` (its hyperparameters traced, :mod:`jaxrov.hparams`), GAE;
3. :func:`compute_ppo_loss`, one network's loss on a minibatch (Brax-style, top level);
4. :func:`make_train` ``(config, env, env_params)`` -> :class:`Trainer`, whose pure ``update``
does one iteration (a rollout of ``num_steps x num_envs`` transitions, GAE, ``update_epochs x
num_minibatches`` gradient steps under ``lax.scan``) and whose ``run_chunk`` scans several
updates in one jitted call, returning per-update scalars.

Nothing here knows the corridor: the environment gives its spaces, and the outcome rates it
wants logged as ``env.outcome_metrics`` (metric name -> ``info["outcome"]`` code). The
networks and the observation statistics are :mod:`jaxrov.networks`, the masked categorical
:mod:`jaxrov.distributions`, the device mesh :mod:`jaxrov.mesh`; the run around it
(presets, progress, checkpoints, export) is :mod:`jaxrov.train`.

Beyond PureJaxRL:

* **Truncation bootstrap.** A time-limit truncation is not terminal: its reward becomes
  ``r + gamma * V(info["final_observation"])`` and the GAE trace is still cut there.
* **Observation normalisation in the train state** (parallel mean/variance merge of every
  rollout batch, exported with the weights). A rollout and the epochs that learn from it use
  the same statistics, so the first minibatch's probability ratio is exactly 1.
* **Adaptive KL coefficient** (RLlib): x1.5 above ``2 kl_target``, x0.5 under half of it.
* **Metrics reduced inside the scan**: one row of scalars per update, never per step.
* **Several devices**: ``parallel="envs"`` splits the environments and averages gradients
  (equal to the one-device update on the whole batch); ``parallel="networks"`` steps the
  actor and the critic at once on two halves of the devices.
* **Several seeds and hyperparameters as values** (as rejax): ``num_seeds`` runs are
  ``vmap``-ed in one program (``member_shards`` groups of devices share them), and
  :data:`HPARAM_FIELDS` are leaves of the train state, so ``init(key, HParams.create(config,
  points))`` trains a grid of points x seeds in one compiled program (:mod:`jaxrov.sweep`).
* **Invalid-action masking** (MaskablePPO), only when the env has an ``action_mask(state,
  params) -> (A,) bool`` method: actions come from the masked categorical, the mask is stored
  with the transition, and log-probabilities, entropy and KL are over the allowed actions.
  Without the method nothing of it is traced, so unmasked runs are bit-exact as before.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxrov import distributions
from jaxrov.hparams import HParams
from jaxrov.mesh import DeviceLayout, layout_errors, shard_run
from jaxrov.networks import (
    MLP,
    ObsStats,
    make_networks,
    stack_networks,
    stacked_forward,
    unstack_networks,
)

# ---------------------------------------------------------------------------------------
# 1. Configuration
# ---------------------------------------------------------------------------------------


_POSITIVE_INTS = ("num_envs", "num_steps", "total_steps", "update_epochs", "num_minibatches")
_POSITIVE_INTS += ("num_seeds", "member_shards", "updates_per_chunk")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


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
    # the seeds (the state's leading, vmapped axis) split across this many groups of the
    # devices; each group splits its environments (or networks) within itself
    member_shards: int = 1
    updates_per_chunk: int = 10  # updates scanned in one jitted call (at most the run)

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    def device_split(self, num_devices: int) -> tuple[int, int]:
        """``(network groups, environment shards)`` for ``num_devices`` devices (within each
        of the ``member_shards`` groups of them)."""
        num_devices = max(1, num_devices // max(1, self.member_shards))
        if self.parallel == "networks" and num_devices > 1:
            return 2, num_devices // 2
        return 1, num_devices

    def __post_init__(self):
        # A chunk (the updates scanned in one jitted call) is never longer than the run.
        ints = (self.updates_per_chunk, self.total_steps, self.num_envs, self.num_steps)
        if all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in ints):
            raw = max(1, math.ceil(self.total_steps / self.batch_size))
            object.__setattr__(self, "updates_per_chunk", min(self.updates_per_chunk, raw))

    @property
    def num_updates(self) -> int:
        """``total_steps / batch_size`` rounded up to whole chunks (one compiled shape)."""
        raw = max(1, math.ceil(self.total_steps / self.batch_size))
        return math.ceil(raw / self.updates_per_chunk) * self.updates_per_chunk

    def validate(self, num_devices: int = 1) -> PPOConfig:
        """Raise ``ValueError`` listing every bad value; cheap, runs before any compilation."""
        errors = self.errors(num_devices)
        if errors:
            raise ValueError("invalid PPO configuration: " + "; ".join(errors))
        return self

    def errors(self, num_devices: int = 1) -> list[str]:
        """Every bad value, one message each (empty: valid); a subclass adds its own."""
        errors = []
        checks = (  # (fields, test, what they must be)
            (_POSITIVE_INTS, lambda v: _is_int(v) and v > 0, "be a positive integer"),
            (("lr", "adam_eps", "clip_eps", "vf_clip", "obs_clip"),
             lambda v: _is_finite(v) and v > 0, "be a finite number > 0"),
            (("vf_coef", "ent_coef", "kl_target", "kl_coeff", "max_grad_norm"),
             lambda v: _is_finite(v) and v >= 0, "be a finite number >= 0"),
            (("gamma", "gae_lambda"), lambda v: _is_finite(v) and 0 <= v <= 1, "lie in [0, 1]"),
        )  # fmt: skip
        for names, ok, what in checks:
            errors += [f"{n} must {what}, got {getattr(self, n)!r}" for n in names
                       if not ok(getattr(self, n))]  # fmt: skip
        if self.vf_clip_mode not in ("value", "loss"):
            errors.append(f"vf_clip_mode must be 'value' or 'loss', got {self.vf_clip_mode!r}")
        hs = self.hidden_sizes
        if not hs or not all(isinstance(h, int) and h > 0 for h in hs):
            errors.append(f"hidden_sizes must be positive integers, got {self.hidden_sizes!r}")
        return errors + layout_errors(self, num_devices, split=not errors)


# ---------------------------------------------------------------------------------------
# 2. Train state, transitions, GAE
# ---------------------------------------------------------------------------------------


@struct.dataclass
class TrainState:
    """Everything a run needs to continue. Every leaf has a leading member axis: ``(K,)``
    for ``num_seeds`` K, ``(G * K,)`` for a grid of G points (member ``g * K + s``: point g,
    seed s); ``env_state``/``obs`` then have ``(members, num_envs, ...)``."""

    params: dict  # {"actor": ..., "critic": ...}
    opt_state: Any  # optax Adam's state over stack_networks(params)
    obs_stats: ObsStats
    env_state: Any
    obs: jax.Array  # (num_envs, D) raw observations of the current states
    rng: jax.Array
    kl_coeff: jax.Array  # () adaptive KL coefficient (unused when kl_target == 0)
    update_step: jax.Array  # () int32 updates done
    hparams: HParams  # the traced hyperparameters of this member (leaves ())


class Transition(NamedTuple):
    obs: jax.Array  # normalised
    action: jax.Array
    logp: jax.Array
    logits: jax.Array
    value: jax.Array
    reward: jax.Array  # with gamma * V(final_observation) added on truncation
    done: jax.Array  # terminated | truncated: cuts the GAE trace
    outcome: jax.Array  # task outcome code of the transition (0 while running)
    episode_return: jax.Array
    episode_length: jax.Array
    mask: Any = None  # (B, A) bool allowed actions, only for an env with action_mask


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

    _, adv = jax.lax.scan(
        step, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True
    )
    return adv, adv + values


# ---------------------------------------------------------------------------------------
# 3. The loss
# ---------------------------------------------------------------------------------------


def compute_ppo_loss(
    params, is_actor, kl_coeff, mb: dict, config: PPOConfig, pmean=None, hp: HParams | None = None
):
    """One network's loss on a minibatch: the actor's (clipped surrogate, entropy bonus,
    KL penalty) or the critic's (value error), both on one network of
    :func:`stack_networks` (``params``), so the two are one program under ``vmap``.

    ``mb``: ``obs`` (normalised), ``action``, ``logp``, ``logits`` and ``value`` of the
    rollout, ``adv`` and ``target`` from GAE. ``pmean``: the mean over environment shards
    (advantages are standardised over the global minibatch). ``hp``: the traced clip and
    coefficients (default ``config``'s). Returns ``(loss, aux)``;
    ``aux`` holds ``pg``, ``ent``, ``kl``, ``clip_frac`` (0 for the critic) and ``vf``
    (0 for the actor)."""
    pmean = pmean or (lambda x: x)
    hp = HParams.create(config) if hp is None else hp
    out = stacked_forward(params, mb["obs"])
    mask = mb.get("mask")  # invalid-action masking: the stored mask for old and new policy
    if mask is not None:
        logp_all, old_logp_all, ent_b, kl_b = distributions.masked_policy_terms(
            out, mb["logits"], mask
        )
    else:
        logp_all = jax.nn.log_softmax(out)
    logp = jnp.take_along_axis(logp_all, mb["action"][:, None], -1)[:, 0]
    ratio = jnp.exp(logp - mb["logp"])
    a = mb["adv"]
    if config.norm_adv:
        m = pmean(a.mean())
        s = jnp.sqrt(pmean(((a - m) ** 2).mean()))
        a = (a - m) / (s + 1e-8)
    clipped = jnp.clip(ratio, 1 - hp.clip_eps, 1 + hp.clip_eps)
    pg = -jnp.minimum(ratio * a, clipped * a).mean()
    if mask is not None:
        kl, ent = kl_b.mean(), ent_b.mean()
    else:
        old_logp_all = jax.nn.log_softmax(mb["logits"])
        kl = jnp.sum(jnp.exp(old_logp_all) * (old_logp_all - logp_all), -1).mean()  # old||new
        ent = -jnp.sum(jnp.exp(logp_all) * logp_all, -1).mean()
    actor_total = pg - hp.ent_coef * ent
    if config.kl_target > 0:
        actor_total = actor_total + kl_coeff * kl
    clip_frac = jnp.mean(jnp.abs(ratio - 1.0) > hp.clip_eps)

    v, tgt = out[:, 0], mb["target"]
    if config.vf_clip_mode == "value":
        v_clipped = mb["value"] + jnp.clip(v - mb["value"], -config.vf_clip, config.vf_clip)
        vf = 0.5 * jnp.maximum((v - tgt) ** 2, (v_clipped - tgt) ** 2).mean()
    else:
        vf = jnp.clip((v - tgt) ** 2, 0.0, config.vf_clip).mean()
    total = jnp.where(is_actor, actor_total, hp.vf_coef * vf)
    aux = {"pg": pg, "ent": ent, "kl": kl, "clip_frac": clip_frac}
    aux = {k: jnp.where(is_actor, x, 0.0) for k, x in aux.items()}
    return total, {**aux, "vf": jnp.where(is_actor, 0.0, vf)}


# ---------------------------------------------------------------------------------------
# 4. The update
# ---------------------------------------------------------------------------------------

EPISODE_METRICS = ("episode_return_mean", "episode_length_mean", "num_episodes")
LOSS_METRICS = ("policy_loss", "value_loss", "entropy", "kl", "kl_coeff", "clip_frac")
LOSS_METRICS += ("explained_variance", "lr")


def metric_names(env) -> tuple[str, ...]:
    """The per-update scalars :func:`make_train` reports for ``env``, in log order: the
    env's outcome rates (``env.outcome_metrics``, if any), episode statistics, losses."""
    return (*getattr(env, "outcome_metrics", {}), *EPISODE_METRICS, *LOSS_METRICS)


def _episode_stats(info: dict, reward):
    """``(return, length)`` of the episode a transition belongs to, as the env reports it
    (the corridor env's keys, else gymnax's ``LogWrapper``'s); read where episodes end."""
    if "episode_return" in info:
        return info["episode_return"], info["episode_length"]
    if "returned_episode_returns" in info:
        return info["returned_episode_returns"], info["returned_episode_lengths"]
    nan = jnp.full(reward.shape, jnp.nan, jnp.float32)
    return nan, jnp.zeros(reward.shape, jnp.int32)


class Trainer(NamedTuple):
    """What :func:`make_train` returns. ``init(key, hparams=None) -> TrainState`` (seeds
    batched; ``hparams`` an :class:`HParams` of G points: G x K members, default config's),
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
    metric_names: tuple = ()


def make_train(config: PPOConfig, env, env_params, devices: Sequence | None = None) -> Trainer:
    """Build the PPO trainer for a gymnax 1.x ``env`` (a discrete ``action_space``, a flat
    ``observation_space``; ``step`` returns ``(obs, state, reward, terminated, truncated,
    info)`` with ``info["final_observation"]``). Episode returns and lengths come from
    ``info["episode_return"]``/``["episode_length"]`` (the corridor env) or gymnax's
    ``LogWrapper`` keys; ``info["outcome"]`` feeds ``env.outcome_metrics``. ``devices``:
    default ``jax.devices()``; with more than one, environments are sharded across them."""
    devices = list(devices if devices is not None else jax.devices())
    n_dev = len(devices)
    config.validate(n_dev)
    lay = DeviceLayout(*config.device_split(n_dev), n_member=config.member_shards)
    num_actions = int(env.action_space(env_params).n)
    (obs_size,) = env.observation_space(env_params).shape
    outcome_metrics = dict(getattr(env, "outcome_metrics", {}))
    actor, critic = make_networks(config, num_actions)
    envs_local = config.num_envs // lay.n_shard
    batch_local = envs_local * config.num_steps
    mb_local = batch_local // config.num_minibatches
    n_opt_steps = config.num_updates * config.update_epochs * config.num_minibatches

    def lr_schedule(lr):  # lr: the member's traced base learning rate
        if config.anneal_lr:
            return optax.linear_schedule(lr, 0.0, n_opt_steps)
        return optax.constant_schedule(lr)

    def make_tx(lr):
        # Adam over the stacked networks (stack_networks); the global-norm clip, which spans
        # both networks, is applied by hand so that it also works with them on two devices.
        # Built inside the update around the traced lr; its state does not depend on lr.
        return optax.adam(lr_schedule(lr), eps=config.adam_eps)

    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    pmean = lay.pmean
    # Invalid-action masking when the env offers it (see the module docstring).
    mask_fn = getattr(env, "action_mask", None)
    v_mask = jax.vmap(mask_fn, in_axes=(0, None)) if mask_fn is not None else None

    def actor_logits(params, obs_stats, raw_obs):
        return actor.apply(params["actor"], obs_stats.normalise(raw_obs, config.obs_clip))

    @jax.jit
    def init_params(key):
        k_a, k_c, _, _ = jax.random.split(key, 4)
        dummy = jnp.zeros((obs_size,), jnp.float32)
        return {"actor": actor.init(k_a, dummy), "critic": critic.init(k_c, dummy)}

    def init_one(key, params, hp) -> TrainState:
        _, _, k_env, k_run = jax.random.split(key, 4)
        obs, env_state = v_reset(jax.random.split(k_env, config.num_envs), env_params)
        opt_state, stats = make_tx(hp.lr).init(stack_networks(params)), ObsStats.create(obs_size)
        kl0 = jnp.float32(config.kl_coeff)
        return TrainState(params, opt_state, stats, env_state, obs, k_run, kl0, jnp.int32(0), hp)

    # The actor and the critic share no parameters and have the same hidden sizes, so they
    # are stepped as one stacked network (stack_networks): on one device a vmap over the
    # pair, which batches their matmuls; with parallel "networks" each device group holds
    # and steps one of them and the groups exchange results at the end of the epochs.
    def loss_fn(p, kl_coeff, mb, hp):
        net_loss = functools.partial(compute_ppo_loss, config=config, pmean=pmean, hp=hp)
        if lay.n_net == 1:
            totals, aux = jax.vmap(net_loss, in_axes=(0, 0, None, None))(
                p, jnp.array([True, False]), kl_coeff, mb
            )
            return totals.sum(), jax.tree_util.tree_map(jnp.sum, aux)
        return net_loss(p, lay.is_actor_group(), kl_coeff, mb)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def update(ts: TrainState):
        """One PPO iteration for one seed on this device's share of the environments."""
        rng, k_roll, k_perm = jax.random.split(ts.rng, 3)
        k_roll, k_perm = lay.shard_key(k_roll), lay.shard_key(k_perm)
        stats, params, hp = ts.obs_stats, ts.params, ts.hparams
        tx = make_tx(hp.lr)

        # -- rollout: num_steps x envs_local transitions, statistics frozen --------------
        def env_step(carry, key):
            env_state, obs = carry
            k_act, k_env = jax.random.split(key)
            nobs = stats.normalise(obs, config.obs_clip)
            logits = actor.apply(params["actor"], nobs)
            value = critic.apply(params["critic"], nobs)[..., 0]
            if v_mask is None:
                mask = None
                action = jax.random.categorical(k_act, logits)
                logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)
                logp = logp[:, 0]
            else:
                action, logp, mask = _masked_action(k_act, logits, v_mask(env_state, env_params))
            next_obs, env_state, reward, term, trunc, info = v_step(
                jax.random.split(k_env, envs_local), env_state, action, env_params
            )
            # Truncation bootstrap: the time limit is not terminal, so the return goes on
            # past it as V(final_observation) (computed with the rollout's statistics).
            v_final = critic.apply(
                params["critic"], stats.normalise(info["final_observation"], config.obs_clip)
            )[..., 0]
            reward = bootstrap_truncated(reward, trunc & ~term, v_final, hp.gamma)
            ep_return, ep_length = _episode_stats(info, reward)
            outcome = info.get("outcome", jnp.zeros(term.shape, jnp.int32))
            tr = Transition(nobs, action, logp, logits, value, reward, term | trunc, outcome,
                            ep_return, ep_length, mask)  # fmt: skip
            return (env_state, next_obs), (tr, obs)

        (env_state, last_obs), (traj, raw_obs) = jax.lax.scan(
            env_step, (ts.env_state, ts.obs), jax.random.split(k_roll, config.num_steps)
        )
        last_nobs = stats.normalise(last_obs, config.obs_clip)
        last_val = critic.apply(params["critic"], last_nobs)[..., 0]

        # -- GAE (the trace is cut at every episode end, truncations included) ----------
        adv, targets = compute_gae(
            traj.reward, traj.value, traj.done, last_val, hp.gamma, hp.gae_lambda
        )

        # -- epochs x minibatches ------------------------------------------------------
        def minibatch(carry, mb):
            p, opt_state = carry
            (_, aux), grads = grad_fn(p, ts.kl_coeff, mb, hp)
            grads = pmean(grads)
            if config.max_grad_norm > 0:  # compiled in; a member's bound 0 leaves it unclipped
                # optax.clip_by_global_norm over both networks.
                sq = sum(jnp.sum(g * g) for g in jax.tree_util.tree_leaves(grads))
                norm = jnp.sqrt(lay.psum_networks(sq))
                bound = hp.max_grad_norm
                scale = jnp.where((norm < bound) | (bound <= 0), 1.0, bound / norm)
                grads = jax.tree_util.tree_map(lambda g: g * scale, grads)
            upd, opt_state = tx.update(grads, opt_state, p)
            return (optax.apply_updates(p, upd), opt_state), aux

        flat = {"obs": traj.obs, "action": traj.action, "logp": traj.logp, "logits": traj.logits,
                "value": traj.value, "adv": adv, "target": targets}  # fmt: skip
        if traj.mask is not None:
            flat["mask"] = traj.mask
        flat = jax.tree_util.tree_map(lambda x: x.reshape((batch_local,) + x.shape[2:]), flat)

        def epoch(carry, key):
            perm = distributions.permutation(key, batch_local)
            mbs = jax.tree_util.tree_map(
                lambda x: x[perm].reshape((config.num_minibatches, mb_local) + x.shape[1:]), flat
            )
            return jax.lax.scan(minibatch, carry, mbs)

        carry = lay.stacked_part((stack_networks(params), ts.opt_state))
        carry, aux = jax.lax.scan(epoch, carry, jax.random.split(k_perm, config.update_epochs))
        stacked, opt_state = lay.gather_parts(carry)
        params = unstack_networks(stacked)
        aux = lay.psum_networks(jax.tree_util.tree_map(lambda x: pmean(x.mean()), aux))

        # -- adaptive KL coefficient (RLlib), statistics merge --------------------------
        kl_coeff, kl = ts.kl_coeff, aux["kl"]
        if config.kl_target > 0:
            kl_coeff = jnp.where(
                kl > 2.0 * config.kl_target,
                kl_coeff * 1.5,
                jnp.where(kl < 0.5 * config.kl_target, kl_coeff * 0.5, kl_coeff),
            )
        flat_obs = raw_obs.reshape((batch_local, obs_size))
        b_mean = pmean(flat_obs.mean(0))
        b_var = pmean(((flat_obs - b_mean) ** 2).mean(0))
        obs_stats = stats.merge(b_mean, b_var, jnp.float32(config.batch_size))

        # -- metrics, reduced here (episodes that ended during this rollout) -----------
        ended = traj.done.astype(jnp.float32)
        n_ep = jnp.maximum(pmean(ended.sum()), 1e-9) * lay.n_shard  # global count
        has_ep = n_ep >= 1.0

        def ep_mean(x):
            return jnp.where(has_ep, pmean((x * ended).sum()) * lay.n_shard / n_ep, jnp.nan)

        var_t = pmean(jnp.var(targets))
        ev = 1.0 - pmean(jnp.var(targets - traj.value)) / jnp.maximum(var_t, 1e-8)
        step = ts.update_step * config.update_epochs * config.num_minibatches
        metrics = {
            name: ep_mean((traj.outcome == code).astype(jnp.float32))
            for name, code in outcome_metrics.items()
        }
        metrics.update(
            episode_return_mean=ep_mean(traj.episode_return),
            episode_length_mean=ep_mean(traj.episode_length.astype(jnp.float32)),
            num_episodes=jnp.where(has_ep, n_ep, 0.0),
            policy_loss=aux["pg"], value_loss=aux["vf"], entropy=aux["ent"], kl=kl,
            kl_coeff=ts.kl_coeff, clip_frac=aux["clip_frac"], explained_variance=ev,
            lr=jnp.asarray(lr_schedule(hp.lr)(step), jnp.float32),
        )  # fmt: skip
        new_ts = TrainState(params, opt_state, obs_stats, env_state, last_obs, rng, kl_coeff,
                            ts.update_step + 1, hp)  # fmt: skip
        return new_ts, metrics

    vmapped_init = jax.jit(jax.vmap(init_one))

    def init_seeds(key, hparams: HParams | None = None):
        keys = jax.random.split(key, config.num_seeds)
        # Networks are initialised seed by seed, outside vmap: a vmapped orthogonal init
        # runs a batched QR (LAPACK) that was seen to hang intermittently on XLA:CPU.
        ps = [init_params(k) for k in keys]
        params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)
        hp = HParams.create(config) if hparams is None else hparams
        # A grid of G points: member g * K + s is point g with seed s (the same K seeds at
        # every point, so grid points are compared on the same initialisations and layouts).
        g = hp.lr.shape[0] if hp.lr.ndim else 1
        tile = functools.partial(jax.tree_util.tree_map, lambda x: jnp.concatenate([x] * g))
        hp = jax.tree_util.tree_map(lambda x: jnp.repeat(jnp.reshape(x, (-1,)), keys.shape[0]), hp)
        return vmapped_init(tile(keys), tile(params), hp)

    def chunk(ts: TrainState, num_updates: int):
        # vmap over seeds inside the scan: one row of (K,) scalars per update.
        return jax.lax.scan(lambda s, _: jax.vmap(update)(s), ts, None, length=num_updates)

    run_chunk, place = shard_run(chunk, devices, lay)
    init = (lambda key, hp=None: place(init_seeds(key, hp))) if n_dev > 1 else init_seeds
    return Trainer(
        config,
        env,
        env_params,
        actor,
        critic,
        n_dev,
        init,
        update,
        run_chunk,
        actor_logits,
        place,
        metric_names(env),
    )


def _masked_action(key, logits, mask):
    """Sample from the masked categorical: ``(action (B,), log pi(action) (B,), mask)``."""
    action = distributions.masked_sample(key, logits, mask)
    return action, distributions.masked_log_prob(logits, mask, action), mask


def seed_slice(tree, k: int):
    """Member ``k`` (a seed, or a grid point's seed) of a member-batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


if __name__ == "__main__":  # python -m jaxrov.ppo: the training command, jaxrov.cli.train
    import runpy

    runpy.run_module("jaxrov.cli.train", run_name="__main__", alter_sys=True)
