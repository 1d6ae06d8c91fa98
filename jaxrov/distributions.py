"""The trainer's distributions: the masked categorical and a cheap uniform shuffle.

The masked categorical is a distribution over the allowed actions only.

Invalid-action masking (MaskablePPO; Huang & Ontanon 2020): disallowed actions get the finite
logit :data:`MASKED_LOGIT`, so they have probability exactly 0 in float32 while ``0 * logit``
terms stay 0 (``-inf`` would turn entropy and KL into NaN). Log-probabilities, entropy and KL
are sums over the allowed actions. The trainer (:mod:`jaxrov.ppo`) samples and learns with it;
the safety shield (:mod:`jaxrov.shield`) is one source of masks. Nothing here knows the
corridor. :func:`permutation` shuffles the minibatches. Every function but
:func:`masked_sample` and :func:`permutation` runs on NumPy or JAX arrays alike
(:func:`jaxrov.grid.namespace`), and importing this module never imports JAX.
"""

from __future__ import annotations

import numpy as np

from jaxrov.grid import namespace

#: Logit given to disallowed actions by :func:`mask_logits`: finite, so ``0 * logit`` terms
#: stay 0 (``-inf`` would turn entropy and KL into NaN), and far enough below any real logit
#: that ``exp`` of it underflows to exactly 0 in float32.
MASKED_LOGIT = -1e9


def mask_logits(logits, mask):
    """Logits ``(..., A)`` with disallowed actions set to :data:`MASKED_LOGIT`. A row whose
    ``mask`` ``(..., A)`` bool is all False is left unmasked (never the case for
    :func:`jaxrov.shield.action_mask`'s output, which always allows the least-unsafe action)."""
    xp = namespace(logits, mask)
    keep = mask | ~xp.any(mask, axis=-1, keepdims=True)
    return xp.where(keep, logits, xp.asarray(MASKED_LOGIT, dtype=logits.dtype))


def _effective_mask(mask):
    xp = namespace(mask)
    return mask | ~xp.any(mask, axis=-1, keepdims=True)


def masked_log_softmax(logits, mask):
    """Log-probabilities ``(..., A)`` of the masked categorical: normalised over the allowed
    actions; disallowed entries are :data:`MASKED_LOGIT`-sized negatives (probability 0)."""
    xp = namespace(logits, mask)
    z = mask_logits(logits, mask)
    z = z - xp.max(z, axis=-1, keepdims=True)
    return z - xp.log(xp.sum(xp.exp(z), axis=-1, keepdims=True))


def masked_log_prob(logits, mask, action):
    """``log pi(action)`` ``(...)`` under the masked categorical (``action`` ``(...)`` int)."""
    xp = namespace(logits, mask, action)
    logp = masked_log_softmax(logits, mask)
    return xp.take_along_axis(logp, xp.asarray(action)[..., None].astype(np.int32), axis=-1)[..., 0]


def masked_entropy(logits, mask):
    """Entropy ``(...)`` of the masked categorical, a sum over the allowed actions only."""
    xp = namespace(logits, mask)
    logp = masked_log_softmax(logits, mask)
    keep = _effective_mask(mask)
    return -xp.sum(xp.where(keep, xp.exp(logp) * logp, 0.0), axis=-1)


def masked_kl(logits_p, logits_q, mask):
    """``KL(p || q)`` ``(...)`` of two masked categoricals sharing one mask (the same state
    under the old and the new policy), a sum over the allowed actions only."""
    xp = namespace(logits_p, logits_q, mask)
    logp = masked_log_softmax(logits_p, mask)
    logq = masked_log_softmax(logits_q, mask)
    keep = _effective_mask(mask)
    return xp.sum(xp.where(keep, xp.exp(logp) * (logp - logq), 0.0), axis=-1)


def masked_policy_terms(logits, old_logits, mask):
    """Everything a masked policy-gradient loss needs from two log-softmaxes:
    ``(log pi_new (..., A), log pi_old (..., A), entropy of new (...), KL(old || new) (...))``
    of the masked categoricals sharing ``mask`` (the same values as :func:`masked_log_softmax`,
    :func:`masked_entropy` and :func:`masked_kl`, which compute three more log-softmaxes
    between them; the trainer calls this once per minibatch and network)."""
    xp = namespace(logits, old_logits, mask)
    keep = _effective_mask(mask)
    logp = masked_log_softmax(logits, mask)
    old = masked_log_softmax(old_logits, mask)
    ent = -xp.sum(xp.where(keep, xp.exp(logp) * logp, 0.0), axis=-1)
    kl = xp.sum(xp.where(keep, xp.exp(old) * (old - logp), 0.0), axis=-1)
    return logp, old, ent, kl


def masked_sample(key, logits, mask):
    """Sample actions ``(...)`` from the masked categorical (JAX only: needs a PRNG key)."""
    import jax

    return jax.random.categorical(key, mask_logits(logits, mask), axis=-1)


def permutation(key, n: int, rounds: int = 2):
    """A uniformly shuffled ``arange(n)`` (int32), as ``jax.random.permutation`` but ~4x
    cheaper on XLA:CPU, whose sort is fast only for one plain integer array: each round
    sorts ``uint32`` words holding random high bits over the index in the low
    ``ceil(log2 n)`` bits. Equal random parts keep their index order, so each round is a
    sort on ``32 - ceil(log2 n)`` random bits; ``rounds`` of them compose to a permutation
    that is uniform up to ties in every round (``jax.random.permutation`` likewise sorts
    2 rounds of 32-bit keys). For ``n > 2**16`` (under 16 random bits) it falls back to
    ``jax.random.permutation``."""
    import jax
    import jax.numpy as jnp

    if n > 2**16:
        return jax.random.permutation(key, n)
    bits = max(1, (n - 1).bit_length())
    mask = jnp.uint32((1 << bits) - 1)
    perm = jnp.arange(n, dtype=jnp.int32)
    for k in jax.random.split(key, rounds):
        words = (jax.random.bits(k, (n,), jnp.uint32) & ~mask) | jnp.arange(n, dtype=jnp.uint32)
        perm = perm[(jax.lax.sort(words) & mask).astype(jnp.int32)]
    return perm
