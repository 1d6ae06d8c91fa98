"""jaxrov's corridor env as a gymnax 1.x environment: registration (both import orders),
spaces, the 6-tuple step, gymnax's wrappers and Gymnasium converters on it, and the PPO
trainer on another gymnax environment (it knows nothing of the corridor)."""

import subprocess
import sys
import textwrap

import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnax.environments import spaces
from gymnax.wrappers.compat import LegacyStepAPIWrapper
from gymnax.wrappers.purerl import FlattenObservationWrapper, LogWrapper

import jaxrov  # noqa: F401  (registers the ids)
from jaxrov import ppo, presets
from jaxrov.env import CorridorEnv

ENV, PARAMS = gymnax.make("jaxrov/Corridor-v0", n_obstacles=4, pool_size=256)


def _python(code: str) -> str:
    p = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout


@pytest.mark.slow
def test_registration_works_whichever_is_imported_first():
    out = _python("""
        import sys
        import jaxrov
        assert "jax" not in sys.modules and "gymnax" not in sys.modules, "import jaxrov is light"
        import jaxrov.deploy
        assert "jax" not in sys.modules and "gymnax" not in sys.modules
        import importlib.util
        assert importlib.util.find_spec("gymnax") is not None  # a bare lookup changes nothing
        import gymnax
        for i, n in (("", 10), ("-5", 5), ("-15", 15), ("-20", 20)):
            env, params = gymnax.make(f"jaxrov/Corridor{i}-v0", pool_size=8)
            assert env.config.n_obstacles == n and params.config.n_obstacles == n
        print("OK")
    """)
    assert "OK" in out
    out = _python("""
        import gymnax
        import jaxrov
        env, params = gymnax.make("jaxrov/Corridor-20-v0", pool_size=8)
        assert env.config.n_obstacles == 20 and "jaxrov/Corridor-v0" in gymnax.registered_envs
        import importlib, jaxrov as j
        importlib.reload(j)  # registering again is harmless
        print("OK")
    """)
    assert "OK" in out


@pytest.mark.slow
def test_make_passes_options_and_rejects_unknown_ones():
    env, params = gymnax.make("jaxrov/Corridor-5-v0", pool_size=8, max_steps=30)
    assert isinstance(env, CorridorEnv) and env.config.max_steps == 30
    assert params.max_steps_in_episode == 30 and params.reset_pool.obs.shape == (8, 84)
    # the dense variant's sampler gets the candidates it needs for a full reset pool
    assert gymnax.make("jaxrov/Corridor-20-v0", pool_size=8)[0].config.candidates_per_obstacle == 64
    with pytest.raises(ValueError, match="unknown option"):
        gymnax.make("jaxrov/Corridor-v0", bogus=1)


@pytest.mark.slow
def test_spaces_and_the_six_tuple_step():
    a_space, o_space = ENV.action_space(PARAMS), ENV.observation_space(PARAMS)
    assert isinstance(a_space, spaces.Discrete) and a_space.n == 7
    assert isinstance(o_space, spaces.Box) and o_space.shape == (84,)
    obs, state = ENV.reset(jax.random.PRNGKey(0), PARAMS)
    assert bool(o_space.contains(obs))
    assert 0 <= int(a_space.sample(jax.random.PRNGKey(1))) < 7
    # A vehicle at the limit: truncated, not terminated; the reset happened.
    state = state.replace(step_count=jnp.int32(PARAMS.config.max_steps - 1))
    obs2, s2, r, term, trunc, info = ENV.step(jax.random.PRNGKey(2), state, 3)  # default params
    assert bool(trunc) and not bool(term) and int(s2.step_count) == 0
    assert {"final_observation", "terminated", "truncated", "outcome"} <= set(info)
    assert bool(o_space.contains(info["final_observation"]))
    assert not np.allclose(obs2, info["final_observation"])


def _scan(env, params, n_envs=16, n_steps=60):
    """Uniform random actions for ``n_steps`` on ``n_envs`` wrapped environments."""
    reset = jax.vmap(env.reset, (0, None))
    step = jax.vmap(env.step, (0, 0, 0, None))

    @jax.jit
    def run(key):
        _, state = reset(jax.random.split(key, n_envs), params)

        def body(state, k):
            k_a, k_s = jax.random.split(k)
            a = jax.random.randint(k_a, (n_envs,), 0, 7)
            out = step(jax.random.split(k_s, n_envs), state, a, params)
            return out[1], (out[0], out[2:])

        return jax.lax.scan(body, state, jax.random.split(key, n_steps))[1]

    return jax.device_get(run(jax.random.PRNGKey(0)))


@pytest.mark.slow
def test_log_wrapper_reports_our_episode_returns():
    obs, (r, term, trunc, info) = _scan(LogWrapper(ENV), PARAMS)
    done = term | trunc
    assert done.sum() > 10 and obs.shape == (60, 16, 84)
    np.testing.assert_array_equal(info["returned_episode"], done)
    np.testing.assert_allclose(
        info["returned_episode_returns"][done], info["episode_return"][done], atol=1e-4
    )
    np.testing.assert_array_equal(
        info["returned_episode_lengths"][done], info["episode_length"][done]
    )


@pytest.mark.slow
def test_flatten_and_legacy_step_wrappers():
    flat = FlattenObservationWrapper(ENV)
    assert flat.observation_space(PARAMS).shape == (84,)
    obs, (r, term, trunc, info) = _scan(flat, PARAMS, n_steps=10)
    assert info["final_observation"].shape == (10, 16, 84)
    legacy = LegacyStepAPIWrapper(ENV)  # PureJaxRL's 5-tuple
    _, s = legacy.reset(jax.random.PRNGKey(0), PARAMS)
    s = s.replace(step_count=jnp.int32(PARAMS.config.max_steps - 1))
    out = legacy.step(jax.random.PRNGKey(1), s, 3, PARAMS)
    assert len(out) == 5 and bool(out[3]) and bool(out[4]["truncated"])
    assert legacy.action_space(PARAMS).n == 7  # env.action_space(env_params).n works


@pytest.mark.slow
def test_gymnasium_converters():
    from gymnax.wrappers.gym import GymnaxToGymWrapper, GymnaxToVectorGymWrapper

    g = GymnaxToGymWrapper(ENV, PARAMS, seed=0)
    assert g.action_space.n == 7 and g.observation_space.shape == (84,)
    obs, info = g.reset(seed=3)
    assert g.observation_space.contains(np.asarray(obs)) and info == {}
    ends = 0
    for _ in range(80):
        obs, r, term, trunc, info = g.step(3)
        ends += bool(term) or bool(trunc)
        assert g.observation_space.contains(np.asarray(obs))
    assert ends >= 1  # straight ahead ends episodes; the wrapper's env auto-resets
    v = GymnaxToVectorGymWrapper(ENV, num_envs=4, params=PARAMS, seed=0)
    obs, _ = v.reset(seed=0)
    assert obs.shape == (4, 84) and v.single_action_space.n == 7
    obs, r, term, trunc, info = v.step(np.full(4, 3))
    assert obs.shape == (4, 84) and r.shape == term.shape == trunc.shape == (4,)


@pytest.mark.slow
def test_ppo_trains_on_another_gymnax_env():
    """make_train reads only the gymnax API: CartPole under LogWrapper runs and learns a bit."""
    env, params = gymnax.make("CartPole-v1")
    env = LogWrapper(env)
    cfg = presets.make_config(
        num_envs=16,
        num_steps=32,
        total_steps=16 * 32 * 20,
        hidden_sizes=(32,),
        updates_per_chunk=20,
        num_minibatches=2,
        lr=3e-3,
        anneal_lr=False,
    )
    trainer = ppo.make_train(cfg, env, params)
    assert "arrival_success_mean" not in trainer.metric_names
    _, m = trainer.run_chunk(trainer.init(jax.random.PRNGKey(0)), 20)
    ret = np.asarray(m["episode_return_mean"])[:, 0]
    assert np.all(np.isfinite(m["policy_loss"])) and np.nanmean(ret[-5:]) > np.nanmean(ret[:5])
