"""Tests of jaxrov.export against the trainer's actor: NumPy/JAX parity on 10k observations,
refusal of incompatible files, and a NumPy-only import."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import export, networks, ppo, presets
from jaxrov.task import CorridorConfig


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A paper-sized actor ([128, 128, 128] tanh, 7 logits) with weights and observation
    statistics far from their initial values, written with save_policy."""
    config = CorridorConfig()
    cfg = presets.make_config()
    actor, _ = networks.make_networks(cfg, config.num_actions)
    d = config.observation_size
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros(d))
    # Scrambled weights: logits of order 1 (the init's last layer is scaled by 0.01).
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    params = jax.tree_util.tree_unflatten(
        tree,
        [
            jax.random.normal(k, x.shape) / np.sqrt(x.shape[0] if x.ndim == 2 else 4.0)
            for k, x in zip(keys, leaves, strict=True)
        ],
    )
    rng = np.random.default_rng(2)
    stats = ppo.ObsStats(
        jnp.asarray(rng.uniform(0, 1, d), jnp.float32),
        jnp.asarray(rng.uniform(0.01, 0.3, d), jnp.float32),
        jnp.float32(1e6),
    )
    path = str(tmp_path_factory.mktemp("policy") / "policy.npz")
    export.save_policy(
        path,
        networks.actor_layers(params),
        np.asarray(stats.mean),
        np.asarray(stats.var),
        config,
        obs_clip=cfg.obs_clip,
        info={"test": 1},
    )
    return path, actor, params, stats, cfg


@pytest.mark.slow
def test_numpy_and_flax_actor_agree_on_10k_observations(exported):
    path, actor, params, stats, cfg = exported
    pol = export.NumpyPolicy.load(path)
    rng = np.random.default_rng(3)
    # Observations in [0, 1] as the env makes them, plus some beyond, to exercise the clip.
    obs = rng.uniform(-0.5, 1.5, size=(10_000, pol.observation_size)).astype(np.float32)
    want = np.asarray(actor.apply(params, stats.normalise(jnp.asarray(obs), cfg.obs_clip)))
    got = pol.logits(obs)
    assert np.abs(want).max() > 1.0  # the logits are not all near zero
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    # Same greedy action; an argmax may only differ where the top two logits tie to 1e-5.
    top2 = np.sort(want, -1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > 1e-5
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(pol.act(obs)[clear], want.argmax(-1)[clear])
    np.testing.assert_allclose(pol.probs(obs).sum(-1), 1.0, atol=1e-5)
    # The jnp function of the same weights (used for vectorised evaluation) agrees too.
    np.testing.assert_allclose(np.asarray(pol.jax_logits_fn()(jnp.asarray(obs))), want, atol=1e-5)
    assert pol.meta["hidden_sizes"] == [128, 128, 128] and pol.meta["info"] == {"test": 1}


def _rewrite(src, dst, **changes):
    with np.load(src) as z:
        data = {k: z[k] for k in z.files}
    data.update(changes)
    np.savez(dst, **data)
    return dst


def test_refuses_wrong_format_version(exported, tmp_path):
    bad = _rewrite(
        exported[0], str(tmp_path / "v2.npz"), format_version=np.int64(export.FORMAT_VERSION + 1)
    )
    with pytest.raises(export.PolicyFileError, match="format version 2.*reads version 1"):
        export.NumpyPolicy.load(bad)


def test_refuses_wrong_observation_size(exported, tmp_path):
    with np.load(exported[0]) as z:
        mean, var = z["obs_mean"], z["obs_var"]
    bad = _rewrite(exported[0], str(tmp_path / "size.npz"), obs_mean=mean[:-1], obs_var=var[:-1])
    with pytest.raises(export.PolicyFileError, match="observation size mismatch"):
        export.NumpyPolicy.load(bad)
    pol = export.NumpyPolicy.load(exported[0])
    with pytest.raises(ValueError, match="observation has size 83, the policy expects 84"):
        pol.act(np.zeros(83, np.float32))


def test_importing_export_does_not_import_jax():
    code = (
        "import sys, jaxrov.export, jaxrov.task; "
        "bad = [m for m in sys.modules if m == 'jax' or m.startswith(('jax.', 'flax'))]; "
        "assert not bad, bad; print('OK')"
    )
    p = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert p.returncode == 0 and "OK" in p.stdout, p.stderr
