"""The policy and value networks of :mod:`jaxrov.ppo`, and their stacked form.

* :class:`MLP`: a tanh MLP, orthogonally initialised (PureJaxRL/CleanRL);
  :func:`make_networks` makes the separate actor (logits) and critic (value) of the paper.
* :func:`stack_networks` / :func:`unstack_networks` / :func:`stacked_forward`: the actor
  and the critic as one network with a leading axis of 2, so that one program takes both
  gradient steps (vmapped on one device, or one network per device group).
* :class:`ObsStats`: running mean and variance of the raw observations, which normalise the
  networks' input (kept in the train state, exported with the weights).
* :func:`actor_layers`: the actor's weights as NumPy pairs (what :mod:`jaxrov.export`
  writes); :class:`ActorLogits`: a hashable greedy-logits function for evaluation.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn
from flax import struct

from jaxrov.obsnorm import OBS_NORM_EPS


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
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + OBS_NORM_EPS), -clip, clip)

    def merge(self, batch_mean, batch_var, batch_count) -> ObsStats:
        """Chan et al.'s parallel update of (mean, var, count) with a batch's moments."""
        delta = batch_mean - self.mean
        total = self.count + batch_count
        mean = self.mean + delta * batch_count / total
        m2 = (
            self.var * self.count
            + batch_var * batch_count
            + delta**2 * self.count * batch_count / total
        )
        return ObsStats(mean, m2 / total, total)


class MLP(nn.Module):
    """tanh MLP; ``Dense_0 .. Dense_{L}`` in order (the export reads them in that order).
    Orthogonal init (gain sqrt 2 hidden, ``out_scale`` last) as in PureJaxRL/CleanRL."""

    hidden_sizes: Sequence[int]
    out_size: int
    out_scale: float

    @nn.compact
    def __call__(self, x):
        for h in self.hidden_sizes:
            x = nn.tanh(
                nn.Dense(
                    h,
                    kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)),
                    bias_init=nn.initializers.zeros,
                )(x)
            )
        return nn.Dense(
            self.out_size,
            kernel_init=nn.initializers.orthogonal(self.out_scale),
            bias_init=nn.initializers.zeros,
        )(x)


def make_networks(config, num_actions: int) -> tuple[MLP, MLP]:
    """Separate actor (logits over the actions) and critic (scalar value), as in the paper;
    ``config.hidden_sizes`` (a :class:`jaxrov.ppo.PPOConfig`) for both."""
    actor = MLP(tuple(config.hidden_sizes), num_actions, 0.01)
    critic = MLP(tuple(config.hidden_sizes), 1, 1.0)
    return actor, critic


def _transposed(tree):
    return {k: {"kernel": v["kernel"].swapaxes(-1, -2), "bias": v["bias"]} for k, v in tree.items()}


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
    critic[head] = {
        "kernel": jnp.pad(critic[head]["kernel"], ((0, 0), (0, width))),
        "bias": jnp.pad(critic[head]["bias"], (0, width)),
    }
    return jax.tree_util.tree_map(
        lambda a, c: jnp.stack([a, c]), _transposed(actor), _transposed(critic)
    )


def unstack_networks(stacked: dict) -> dict:
    """The inverse of :func:`stack_networks` (exact)."""
    actor = _transposed(jax.tree_util.tree_map(lambda x: x[0], stacked))
    critic = _transposed(jax.tree_util.tree_map(lambda x: x[1], stacked))
    head = f"Dense_{len(critic) - 1}"
    critic[head] = {"kernel": critic[head]["kernel"][:, :1], "bias": critic[head]["bias"][:1]}
    return {"actor": {"params": actor}, "critic": {"params": critic}}


def actor_layers(actor_params) -> list[tuple[np.ndarray, np.ndarray]]:
    """The actor's ``(kernel (in, out), bias (out,))`` pairs from input to logits."""
    p = actor_params["params"]
    n = len(p)
    return [
        (np.asarray(p[f"Dense_{i}"]["kernel"]), np.asarray(p[f"Dense_{i}"]["bias"]))
        for i in range(n)
    ]


class ActorLogits:
    """The greedy policy's logits of an actor network, ``(policy_params, raw_obs) ->
    logits`` with ``policy_params = (actor params, ObsStats)``. Hashable (by network and
    clip), so it can be a static argument: evaluations of several checkpoints of one
    trainer share one compilation (:func:`jaxrov.rollout.evaluate_greedy`)."""

    def __init__(self, actor: MLP, obs_clip: float):
        self.actor, self.obs_clip = actor, obs_clip

    def __hash__(self):
        return hash((self.actor, self.obs_clip))

    def __eq__(self, other):
        return isinstance(other, ActorLogits) and (self.actor, self.obs_clip) == (
            other.actor,
            other.obs_clip,
        )

    def __call__(self, policy_params, obs):
        params, stats = policy_params
        return self.actor.apply(params, stats.normalise(obs, self.obs_clip))
