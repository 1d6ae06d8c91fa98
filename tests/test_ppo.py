"""Tests of jaxrov.ppo: configuration, GAE and truncation bootstrap, observation statistics,
a CI-sized run that learns, the run folder, checkpoints / resume / determinism, the CLI, and
sharding across two (forced host) devices."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from gymnax.environments import spaces

from jaxrov import distributions, export, networks, ppo, presets, rollout, task, train
from jaxrov.cli import train as cli_train

# Learns the corridor with 4 obstacles within ~200k steps (a few seconds once compiled); the
# KL penalty is on so that the adaptive coefficient is exercised. Every run-level test below
# uses this configuration so that they share one compilation (see train.cached_trainer).
LEARN = dict(
    num_envs=256,
    num_steps=16,
    total_steps=200_000,
    hidden_sizes=(64, 64),
    pool_size=1024,
    updates_per_chunk=10,
    eval_layouts=200,
    checkpoint_every=2,
    lr=2e-3,
    kl_target=0.01,
)
EASY_ENV = {"n_obstacles": 4}


def quiet(_):
    pass


# ---- configuration ----------------------------------------------------------------------
def test_presets_and_validation_errors():
    paper = presets.make_config("paper")
    assert (paper.lr, paper.gamma, paper.gae_lambda, paper.clip_eps, paper.kl_target) == (
        2.5e-4,
        0.95,
        1.0,
        0.3,
        0.01,
    )
    assert (paper.update_epochs, paper.num_steps, paper.batch_size) == (30, 30, 1950)
    assert abs(paper.minibatch_size - 128) <= 2 and paper.batch_size % paper.num_minibatches == 0
    assert presets.make_config().num_envs == 2048
    with pytest.raises(ValueError, match="unknown preset"):
        presets.make_config("nope")
    with pytest.raises(ValueError, match="unknown PPO option"):
        presets.make_config(learning_rate=1e-3)
    with pytest.raises(ValueError, match="not divisible by num_minibatches"):
        presets.make_config(num_envs=10, num_steps=3, num_minibatches=4).validate()
    with pytest.raises(ValueError, match="num_envs must be a positive integer"):
        presets.make_config(num_envs=-1).validate()
    with pytest.raises(ValueError, match="gamma must lie in"):
        presets.make_config(gamma=1.5).validate()
    with pytest.raises(ValueError, match="divisible by the 2 devices"):
        presets.make_config(num_envs=33).validate(num_devices=2)
    with pytest.raises(ValueError, match="parallel must be"):
        presets.make_config(parallel="model").validate()
    with pytest.raises(ValueError, match="even number of devices"):
        presets.make_config("paper").validate(num_devices=3)
    # The paper's 65 environments cannot be split, but the networks can: one device each.
    assert paper.parallel == "networks" and paper.validate(num_devices=2)
    assert paper.device_split(2) == (2, 1) and paper.device_split(1) == (1, 1)
    with pytest.raises(ValueError, match="within each half"):
        paper.validate(num_devices=4)
    # Whole chunks: the update count is rounded up to a multiple of the chunk.
    c = presets.make_config(num_envs=4, num_steps=5, total_steps=101, updates_per_chunk=4)
    assert (c.updates_per_chunk, c.num_updates) == (4, 8)


def test_cli_rejects_bad_values_before_compiling(capsys, tmp_path):
    cases = [
        (["--num-envs", "32", "--num-steps", "8", "--num-minibatches", "3"], "not divisible"),
        (["--num-envs", "-5"], "positive integer"),
        (["--preset", "nope"], "unknown preset"),
        (["--env", "bogus=1"], "unknown environment option"),
        (["--resume", str(tmp_path)], "no config.json"),
        (["--lr", "fast"], "invalid float"),
    ]
    for argv, msg in cases:
        with pytest.raises(SystemExit) as e:
            cli_train.main(argv)
        assert e.value.code == 2
        assert msg in capsys.readouterr().err, argv
    assert not os.listdir(tmp_path)


# ---- pieces of the update -------------------------------------------------------------
@pytest.mark.slow
def test_stacked_networks_round_trip_and_forward():
    cfg = presets.make_config(hidden_sizes=(32, 16))
    actor, critic = networks.make_networks(cfg, 7)
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    params = {"actor": actor.init(k1, jnp.zeros(84)), "critic": critic.init(k2, jnp.zeros(84))}
    stacked = networks.stack_networks(params)
    assert stacked["Dense_0"]["kernel"].shape == (2, 32, 84)  # (network, out, in)
    back = networks.unstack_networks(stacked)
    assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(params)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(back), leaves(params), strict=True):
        assert a.shape == b.shape and np.array_equal(a, b)
    x = jax.random.normal(jax.random.PRNGKey(4), (50, 84))
    out = jax.vmap(networks.stacked_forward, in_axes=(0, None))(stacked, x)
    np.testing.assert_allclose(out[0], actor.apply(params["actor"], x), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        out[1, :, :1], critic.apply(params["critic"], x), rtol=1e-5, atol=1e-6
    )
    assert np.all(out[1, :, 1:] == 0)  # the critic's padded head outputs nothing


def test_permutation_is_a_uniform_shuffle():
    perm = jax.jit(distributions.permutation, static_argnums=1)
    for n in (1, 2, 130, 1950, 5000):
        p = np.asarray(perm(jax.random.PRNGKey(n), n))
        assert p.dtype == np.int32 and np.array_equal(np.sort(p), np.arange(n))
    # All 24 orders of 4 items, equally often (chi-square, 23 dof: 99.9 % quantile 49.7).
    keys = jax.random.split(jax.random.PRNGKey(0), 24_000)
    ps = np.asarray(jax.jit(jax.vmap(lambda k: distributions.permutation(k, 4)))(keys))
    _, counts = np.unique(ps @ (4 ** np.arange(4)), return_counts=True)
    assert len(counts) == 24
    assert np.sum((counts - 1000.0) ** 2 / 1000.0) < 49.7
    # Every item equally likely in every position of a long shuffle.
    ps = np.asarray(jax.jit(jax.vmap(lambda k: distributions.permutation(k, 64)))(keys[:6400]))
    first = np.bincount(ps[:, 0], minlength=64)
    assert np.sum((first - 100.0) ** 2 / 100.0) < 110  # 63 dof: 99.9 % quantile 103.4


def test_gae_matches_brute_force():
    rng = np.random.default_rng(0)
    t, b, gamma, lam = 7, 3, 0.9, 0.8
    r = rng.normal(size=(t, b)).astype(np.float32)
    v = rng.normal(size=(t, b)).astype(np.float32)
    d = rng.random((t, b)) < 0.3
    last = rng.normal(size=b).astype(np.float32)
    adv, tgt = ppo.compute_gae(
        jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, lam
    )
    # Brute force: A_t = sum_k (gamma lam)^k delta_{t+k}, stopping after an episode end.
    v_next = np.concatenate([v[1:], last[None]], 0)
    delta = r + gamma * v_next * (1 - d) - v
    want = np.zeros((t, b))
    for i in range(t):
        for j in range(b):
            acc, w = 0.0, 1.0
            for k in range(i, t):
                acc += w * delta[k, j]
                if d[k, j]:
                    break
                w *= gamma * lam
            want[i, j] = acc
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(tgt, want + v, rtol=1e-5, atol=1e-5)


def test_obs_stats_merge_equals_pooled_moments():
    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, size=(n, 5)).astype(np.float32) for n in (50, 200, 7)]
    s = ppo.ObsStats(jnp.zeros(5), jnp.ones(5), jnp.float32(0.0))
    for x in batches:
        s = s.merge(x.mean(0), x.var(0), jnp.float32(len(x)))
    allx = np.concatenate(batches)
    np.testing.assert_allclose(s.mean, allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(s.var, allx.var(0), rtol=1e-4)
    assert float(s.count) == len(allx)


@struct.dataclass
class _ClockState:
    t: jax.Array


class _ForeverEnv:
    """Reward 1 every step, the same observation, truncated (never terminated) every 5
    steps: the true value is 1 / (1 - gamma); without the truncation bootstrap a critic
    that cannot see the clock learns the mean of the 5..1-step partial sums instead.
    (gymnax 1.x's step API, with only the spaces the trainer reads.)"""

    def action_space(self, params=None):
        return spaces.Discrete(2)

    def observation_space(self, params=None):
        return spaces.Box(0.0, 1.0, (3,), jnp.float32)

    def reset(self, key, params):
        return jnp.ones(3), _ClockState(jnp.int32(0))

    def step(self, key, state, action, params):
        t = state.t + 1
        trunc = t >= 5
        obs = jnp.ones(3)
        info = {
            "outcome": jnp.int32(0),
            "final_observation": obs,
            "episode_return": t.astype(jnp.float32),
            "episode_length": t,
        }
        return (
            obs,
            _ClockState(jnp.where(trunc, 0, t)),
            jnp.float32(1.0),
            jnp.bool_(False),
            trunc,
            info,
        )


@pytest.mark.slow
def test_truncation_is_bootstrapped_not_terminal():
    gamma = 0.8  # true value 5; the truncated-as-terminal value would be about 2.3
    cfg = presets.make_config(
        num_envs=16,
        num_steps=10,
        total_steps=16 * 10 * 60,
        hidden_sizes=(8,),
        gamma=gamma,
        gae_lambda=0.95,
        lr=1e-2,
        anneal_lr=False,
        updates_per_chunk=60,
        vf_coef=1.0,
    )
    env = _ForeverEnv()
    trainer = ppo.make_train(cfg, env, None)
    ts, _ = trainer.run_chunk(trainer.init(jax.random.PRNGKey(0)), 60)
    s0 = ppo.seed_slice(ts, 0)
    v = trainer.critic.apply(s0.params["critic"], s0.obs_stats.normalise(jnp.ones(3), 10.0))
    assert abs(float(v[0]) - 1.0 / (1.0 - gamma)) < 0.5, float(v[0])
    np.testing.assert_allclose(
        ppo.bootstrap_truncated(
            jnp.array([1.0, 1.0]), jnp.array([True, False]), jnp.array([4.0, 4.0]), 0.5
        ),
        [3.0, 1.0],
    )


# ---- a run that learns, and its folder ------------------------------------------------
@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("learn") / "run")
    cfg = presets.make_config(**LEARN)
    res = train.train(cfg, EASY_ENV, out=out, log=quiet)
    return cfg, out, res


@pytest.mark.slow
def test_ci_run_learns(learned):
    cfg, out, res = learned
    rows = train.read_metrics(out)
    succ = [r["arrival_success_mean"] for r in rows]
    assert succ[0] < 0.3  # the untrained policy seldom arrives
    assert np.mean(succ[-5:]) > 0.7, succ[-5:]
    ev = res["greedy_eval"][0]
    assert ev["episodes"] == 200 and ev["success"] > 0.6, ev
    assert abs(ev["success"] + ev["collision"] + ev["out_of_area"] + ev["timeout"] - 1) < 1e-6
    # The same held-out layouts with the untrained network: far worse.
    env, env_params, trainer = train.cached_trainer(
        cfg, train.make_env_config(EASY_ENV), tuple(jax.devices())
    )
    ts0 = ppo.seed_slice(trainer.init(jax.random.PRNGKey(123)), 0)
    ev0 = rollout.evaluate_greedy(
        networks.ActorLogits(trainer.actor, cfg.obs_clip),
        (ts0.params["actor"], ts0.obs_stats),
        env,
        env_params,
        200,
        cfg.eval_seed,
    )
    assert ev0["success"] < 0.2 and ev["success"] > ev0["success"] + 0.4


@pytest.mark.slow
def test_run_folder_contents(learned):
    cfg, out, res = learned
    conf = json.load(open(os.path.join(out, "config.json")))
    assert conf["ppo"]["num_envs"] == 256 and conf["env"]["n_obstacles"] == 4
    rows = train.read_metrics(out)
    assert len(rows) == cfg.num_updates
    assert [r["env_steps"] for r in rows] == [(i + 1) * cfg.batch_size for i in range(len(rows))]
    for key in (
        "arrival_success_mean",
        "episode_return_mean",
        "steps_per_s",
        "policy_loss",
        "value_loss",
        "kl",
        "entropy",
    ):
        assert all(np.isfinite(r[key]) for r in rows), key
    with open(os.path.join(out, "metrics.csv")) as f:
        assert f.readline().strip().split(",")[:4] == ["update", "seed", "env_steps", "steps_per_s"]
    with open(os.path.join(out, "training_curves.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    latest = sorted(int(d) for d in os.listdir(os.path.join(out, "checkpoints", "latest")))
    assert latest[-1] == cfg.num_updates and len(latest) <= cfg.keep_checkpoints
    assert len(os.listdir(os.path.join(out, "checkpoints", "best"))) == 1
    summ = json.load(open(os.path.join(out, "summary.json")))
    c = summ["curves"]["0"]["arrival_success_mean"]
    assert c["min"] <= c["median"] <= c["max"] and c["min"] <= c["mean"] <= c["max"]
    pol = export.NumpyPolicy.load(os.path.join(out, "policy.npz"))
    assert pol.config.n_obstacles == 4 and pol.meta["info"]["greedy_eval"]["success"] > 0.6


@pytest.mark.slow
def test_exported_policy_matches_trained_actor_on_real_observations(learned):
    cfg, out, res = learned
    pol = export.NumpyPolicy.load(os.path.join(out, "policy.npz"))
    ts = ppo.seed_slice(res["state"], 0)
    env, env_params, trainer = train.cached_trainer(
        cfg, train.make_env_config(EASY_ENV), tuple(jax.devices())
    )
    obs = np.asarray(env_params.reset_pool.obs[:500])
    obs = np.concatenate([obs, np.asarray(ts.obs)])  # starts and mid-episode states
    want = np.asarray(trainer.actor_logits(ts.params, ts.obs_stats, jnp.asarray(obs)))
    np.testing.assert_allclose(pol.logits(obs), want, atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(pol.act(obs), want.argmax(-1))


@pytest.mark.slow
def test_checkpoint_restore_round_trip(learned):
    cfg, out, res = learned
    env, env_params, trainer = train.cached_trainer(
        cfg, train.make_env_config(EASY_ENV), tuple(jax.devices())
    )
    template = trainer.init(jax.random.PRNGKey(99))
    ck = train.Checkpointer(out, cfg.keep_checkpoints)
    restored, meta = ck.restore(template)
    ck.close()
    assert meta["update"] == cfg.num_updates
    for a, b in zip(
        jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(res["state"]), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ---- resume, determinism, CLI ----------------------------------------------------------
def _rows(out):
    return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in train.read_metrics(out)]


@pytest.mark.slow
def test_resume_and_determinism(learned, tmp_path):
    cfg, a, res_a = learned
    b, c = str(tmp_path / "b"), str(tmp_path / "c")
    res_b = train.train(cfg, EASY_ENV, out=b, log=quiet, stop_after_chunks=2)
    assert res_b["interrupted"] and res_b["greedy_eval"] == [None]
    # Same seed, same metrics (to the last bit).
    assert _rows(b) == _rows(a)[:20]
    with pytest.raises(FileExistsError, match="--resume"):
        train.train(cfg, EASY_ENV, out=b, log=quiet)
    res_b2 = train.train(cfg, EASY_ENV, resume=b, log=quiet)
    # Stopped + resumed == straight through: identical metrics, final state and evaluation.
    assert _rows(a) == _rows(b) and len(_rows(b)) == cfg.num_updates
    for x, y in zip(
        jax.tree_util.tree_leaves(res_a["state"]),
        jax.tree_util.tree_leaves(res_b2["state"]),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert res_a["greedy_eval"] == res_b2["greedy_eval"]
    # Another seed gives another run.
    train.train(dataclasses.replace(cfg, seed=1), EASY_ENV, out=c, log=quiet, stop_after_chunks=1)
    assert _rows(c)[0]["policy_loss"] != _rows(a)[0]["policy_loss"]
    # RLlib's adaptive KL rule, applied between consecutive updates.
    rows = _rows(a)
    assert len({r["kl_coeff"] for r in rows}) > 1
    for r0, r1 in zip(rows, rows[1:], strict=False):
        k = r0["kl_coeff"] * (1.5 if r0["kl"] > 0.02 else 0.5 if r0["kl"] < 0.005 else 1.0)
        assert r1["kl_coeff"] == pytest.approx(k, rel=1e-6)


@pytest.mark.slow
def test_cli_smoke_and_resume_guard(tmp_path, capsys):
    out = str(tmp_path / "cli")
    argv = ["--out", out, "--env", "n_obstacles=4"]
    for k, v in LEARN.items():
        argv += [
            f"--{k.replace('_', '-')}",
            ",".join(map(str, v)) if isinstance(v, tuple) else str(v),
        ]
    res = cli_train.main(argv)
    text = capsys.readouterr().out
    assert "steps/s" in text and "ETA" in text
    assert "arrival_success_mean  mean" in text and "Greedy evaluation" in text
    assert "out-of-area" in text and res["env_steps"] == 50 * 4096
    for name in (
        "policy.npz",
        "metrics.jsonl",
        "metrics.csv",
        "training_curves.png",
        "config.json",
        "summary.json",
    ):
        assert os.path.isfile(os.path.join(out, name)), name
    with pytest.raises(SystemExit):
        cli_train.main(["--resume", out, "--lr", "0.1"])
    assert "only --total-steps may change" in capsys.readouterr().err
    # A checkpoint that does not fit the training state (here: the saved configuration was
    # edited) is a usage error, and the run folder is left as it was.
    path = os.path.join(out, "config.json")
    with open(path) as f:
        saved = json.load(f)
    saved["ppo"]["hidden_sizes"] = [64]
    with open(path, "w") as f:
        json.dump(saved, f)
    before = open(path).read()
    with pytest.raises(SystemExit) as e:
        cli_train.main(["--resume", out, "--total-steps", "300000"])
    assert e.value.code == 2 and "does not match" in capsys.readouterr().err
    assert open(path).read() == before


# ---- several devices -------------------------------------------------------------------
def _run_on_host_devices(code: str, n: int):
    """Run ``code`` in a fresh interpreter whose JAX sees ``n`` forced CPU host devices (the
    count is fixed when JAX starts, so it cannot be changed in this process); it must print
    OK."""
    env = {
        **os.environ,
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={n}",
        "JAX_PLATFORMS": "cpu",
    }
    p = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
    )
    assert p.returncode == 0 and "OK" in p.stdout, p.stderr[-3000:]


@pytest.mark.slow
def test_network_split_equals_the_unsplit_update():
    """parallel "networks" steps the actor and the critic on different devices; the update
    must be the same as on one device (clipped and unclipped gradients), and with 4 devices
    (2 network groups x 2 environment shards, clipped) the same as the 2-shard data-parallel
    one."""
    code = textwrap.dedent("""
        import jax, numpy as np
        from jaxrov import env as env_mod, ppo, presets
        devs = jax.devices()
        assert len(devs) == 4
        env = env_mod.CorridorEnv(env_mod.task.CorridorConfig(n_obstacles=4), pool_size=256)

        def one_update(devices, **kw):
            cfg = presets.make_config(num_envs=8, num_steps=8, total_steps=128,
                                  hidden_sizes=(32, 32), num_minibatches=2, update_epochs=3,
                                  updates_per_chunk=2, **kw)
            tr = ppo.make_train(cfg, env, env.default_params, devices)
            ts, m = tr.run_chunk(tr.init(jax.random.PRNGKey(0)), 2)
            return jax.device_get((ts.params, ts.opt_state, m))

        def close(a, b):
            for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
                np.testing.assert_allclose(x, y, rtol=2e-4, atol=2e-6)

        for clip in (0.0, 0.5):
            kw = dict(max_grad_norm=clip, kl_target=0.01)
            ref = one_update(devs[:1], **kw)
            close(one_update(devs[:2], parallel="networks", **kw), ref)
        # 4 devices with the clipped update only (its norm spans both groups and both shards;
        # each configuration is a ~15 s compile)
        clipped = dict(max_grad_norm=0.5, kl_target=0.01)
        close(one_update(devs[:4], parallel="networks", **clipped),
              one_update(devs[:2], parallel="envs", **clipped))
        print("OK")
    """)
    _run_on_host_devices(code, 4)


@pytest.mark.slow
def test_sharded_training_on_two_host_devices():
    code = textwrap.dedent("""
        import jax, numpy as np
        from jaxrov import env as env_mod, ppo, presets
        assert len(jax.devices()) == 2
        cfg = presets.make_config(num_envs=32, num_steps=8, total_steps=512, hidden_sizes=(16,),
                              num_minibatches=2, update_epochs=2, updates_per_chunk=2,
                              num_seeds=2)  # seeds vmapped inside the sharded program
        env = env_mod.CorridorEnv(env_mod.task.CorridorConfig(n_obstacles=4), pool_size=256)
        tr = ppo.make_train(cfg, env, env.default_params)
        assert tr.num_devices == 2
        ts = tr.init(jax.random.PRNGKey(0))
        ts, m = tr.run_chunk(ts, 2)
        assert len(ts.obs.sharding.device_set) == 2            # environments split
        assert ts.obs.addressable_shards[0].data.shape == (2, 16, 84)  # (seeds, envs/2, D)
        leaf = jax.tree_util.tree_leaves(ts.params)[0]
        a, b = (np.asarray(s.data) for s in leaf.addressable_shards)
        assert leaf.sharding.is_fully_replicated and np.array_equal(a, b)
        assert not np.array_equal(a[0], a[1])  # two seeds, two networks
        assert m["policy_loss"].shape == (2, 2)  # (updates, seeds)
        assert all(np.all(np.isfinite(v)) for k, v in m.items() if k not in
                   ("arrival_success_mean", "episode_return_mean", "episode_length_mean",
                    "collision_rate", "out_of_area_rate", "timeout_rate"))
        assert int(ts.update_step[0]) == 2
        print("OK")
    """)
    _run_on_host_devices(code, 2)


@pytest.mark.slow
def test_robust_preset_trains_on_the_randomised_harbour():
    """--preset robust (issue 12): the env is padded to 24 obstacles, its params carry the
    robust ranges and the Kalman estimator, and the pool's episodes their disturbances."""
    from jaxrov import disturbance as D
    from jaxrov import train as train_mod
    from jaxrov.task import CorridorConfig

    config = presets.make_config("robust", pool_size=32)
    assert config.disturbance == "robust"
    env, params = train_mod.make_env(config, CorridorConfig())
    assert env.config.n_obstacles == 24 and params.estimator is not None
    assert D.as_dict(params.disturbance) == D.as_dict(D.training_params())
    k = np.asarray(params.reset_pool.layouts.disturbance.n_obstacles)
    assert k.shape == (32,) and k.min() >= 8 and k.max() <= 24
    # Some episodes calm (an exact fix, still water, the commanded speed), most rough.
    ep = params.reset_pool.layouts.disturbance
    calm = np.asarray(ep.fix_noise_std_m) == 0
    assert 0 < calm.sum() < 16
    np.testing.assert_array_equal(np.asarray(ep.speed_factor)[calm], 1.0)
    np.testing.assert_array_equal(np.asarray(ep.current_mean_ned_mps)[calm], 0.0)
    with pytest.raises(ValueError, match="disturbance must be"):
        presets.make_config(disturbance="storm").validate()


def test_robust_preset_trains_with_its_wider_grid(monkeypatch, tmp_path):
    """--preset robust trains in PRESET_ENV's environment (the grid's 17 directions and the
    checked path cues of a clearance costmap; train() records its env overrides in config.json and
    the config in policy.npz); --env overrides a field of it; the other presets keep the
    paper's observation."""
    from jaxrov import train as train_mod
    from jaxrov.task import PAPER_ACTION_ANGLES_RAD, ROBUST_GRID_DIRECTIONS_RAD

    seen = []
    monkeypatch.setattr(train_mod, "train", lambda config, env, **kw: seen.append(env))
    out = str(tmp_path / "r")
    cli_train.main(["--preset", "robust", "--out", out])
    cli_train.main(["--preset", "robust", "--out", out, "--env", "grid_directions_rad=(0.0,)"])
    cli_train.main(["--out", out, "--env", "n_obstacles=5"])
    field = {
        "path_field_resolution_m": presets.ROBUST_PATH_FIELD_RESOLUTION_M,
        "path_field_clearance_m": presets.ROBUST_PATH_FIELD_CLEARANCE_M,
        "path_cues_check_moves": True,
    }
    assert seen == [
        {"grid_directions_rad": ROBUST_GRID_DIRECTIONS_RAD, **field},
        {"grid_directions_rad": (0.0,), **field},
        {"n_obstacles": 5},
    ]
    robust = train_mod.make_env_config(seen[0])
    assert robust.grid_shape == (1, 10, 17) and robust.observation_size == 184 + 7
    assert robust.path_field_clearance_m == 1.0 and robust.path_cues_check_moves
    # The paper's directions are among them (every other one of the middle nine).
    assert robust.grid_directions_rad[4:13:2] == pytest.approx(PAPER_ACTION_ANGLES_RAD[1:6])
    paper = train_mod.make_env_config(seen[2])
    assert paper.grid_directions_rad == PAPER_ACTION_ANGLES_RAD
    assert paper.path_field_resolution_m == 0 and paper.observation_size == 84
    assert paper.path_field_clearance_m == 0 and not paper.path_cues_check_moves
    assert set(presets.PRESET_ENV) == set(presets.PRESETS)
    with pytest.raises(ValueError, match="unknown preset"):
        presets.preset_env("storm")
    # the risk-aware presets: the robust worlds plus the penalty and the observed sigma
    safe = task.CorridorConfig(**presets.preset_env("robust-safe"))
    assert safe.observation_size == robust.observation_size + 1 and safe.observe_pos_std
    assert safe.near_miss_penalty > 0 and safe.path_field_clearance_m == 2.0
    safe_free = task.CorridorConfig(**presets.preset_env("robust-safe-mapfree"))
    assert safe_free.path_field_resolution_m == 0 and safe_free.near_miss_m == 1.5


@pytest.mark.slow
def test_robust_policy_records_its_estimator_and_world(tmp_path):
    """A policy trained in the randomised harbour carries the estimator's parameters (the
    vehicle's ``--estimator auto`` runs the same filter from them) and the disturbance
    ranges; a policy of the config's own world carries neither (passthrough on the vehicle)."""
    from jaxrov import disturbance as D
    from jaxrov import estimator as E
    from jaxrov import export
    from jaxrov import train as train_mod
    from jaxrov.deploy import estimate
    from jaxrov.task import CorridorConfig

    config = presets.make_config("robust", pool_size=32)
    _, params = train_mod.make_env(config, CorridorConfig())
    world = train_mod._world_meta(config, params)
    assert world["disturbance"] == D.as_dict(D.training_params())
    assert train_mod._world_meta(presets.make_config(), params) == {}
    rng = np.random.default_rng(0)
    d = CorridorConfig().observation_size
    layers = [(rng.normal(size=(d, 8)), np.zeros(8)), (rng.normal(size=(8, 7)), np.zeros(7))]
    path = export.save_policy(
        tmp_path / "p.npz", layers, np.zeros(d), np.ones(d), CorridorConfig(), **world
    )
    meta = export.NumpyPolicy.load(path).meta
    mission = types.SimpleNamespace(estimator=None, decision_period_s=1.0)
    got, source, _ = estimate.resolve(meta, mission)
    assert source == "policy meta" and tuple(got._asdict()) == E.EstimatorParams()._fields
    assert all(float(a) == float(b) for a, b in zip(got, E.EstimatorParams(), strict=True))
    assert meta["disturbance"]["obstacle_count"] == list(D.TRAINING_OBSTACLE_COUNT)
    bad = dict(world["estimator"], fix_std_m=-1.0)
    with pytest.raises(ValueError, match="fix_std_m"):
        export.save_policy(tmp_path / "q.npz", layers, np.zeros(d), np.ones(d),
                           CorridorConfig(), estimator=bad)  # fmt: skip
