"""jaxrov.gymnasium_env: the Gymnasium env (NumPy), its registration, the JAX VectorEnv."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from jaxrov import gymnasium_env, task  # noqa: E402
from jaxrov.gymnasium_env import CorridorGymEnv  # noqa: E402
from jaxrov.numpy_env import NumpyCorridorEnv, seeded_layout  # noqa: E402
from jaxrov.task import CorridorConfig  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_check_env_passes_with_rgb_rendering():
    env = gymnasium.make("jaxrov/Corridor-v0", render_mode="rgb_array").unwrapped
    assert isinstance(env, CorridorGymEnv)
    check_env(env)  # raises on any API violation; warnings are its soft findings
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something was drawn
    env.close()


def test_spaces_and_bounds_hold_over_episodes():
    env = CorridorGymEnv(max_steps=20)
    assert env.action_space == gymnasium.spaces.Discrete(7)
    assert env.observation_space.shape == (84,) and env.observation_space.dtype == np.float32
    rng = np.random.default_rng(0)
    ends = {"terminated": 0, "truncated": 0}
    obs, _ = env.reset(seed=1)
    for _ in range(600):
        assert env.observation_space.contains(obs), obs
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(7)))
        assert isinstance(reward, float) and not (terminated and truncated)
        if truncated:
            assert info["outcome"] == task.TIMEOUT and info["episode_length"] == 20
        if terminated or truncated:
            assert env.observation_space.contains(obs), obs  # the terminal observation too
            ends["terminated" if terminated else "truncated"] += 1
            obs, _ = env.reset()
    assert ends["terminated"] > 0 and ends["truncated"] > 0


def test_steps_match_the_numpy_simulator_on_the_same_layout():
    layout = seeded_layout(CorridorConfig(), 7, 2)
    env = CorridorGymEnv()
    sim = NumpyCorridorEnv(seed=0)
    o_g, _ = env.reset(seed=3, options={"layout": layout})
    o_s = sim.reset(layout)
    np.testing.assert_array_equal(o_g, o_s)
    for a in (3, 4, 4, 3, 2, 3, 3, 3, 5, 3):
        o_g, r_g, te_g, tr_g, _ = env.step(a)
        o_s, r_s, te_s, tr_s, _ = sim.step(a)
        np.testing.assert_array_equal(o_g, o_s)
        assert (r_g, te_g, tr_g) == (r_s, te_s, tr_s)
        if te_s or tr_s:
            break


def test_reset_options_reach_identical_layouts_and_seed_is_reproducible():
    env = CorridorGymEnv()
    a, _ = env.reset(seed=5, options={"layout_seed": 3, "layout_index": 4})
    b, _ = env.reset(seed=99, options={"layout_seed": 3, "layout_index": 4})
    c, _ = env.reset(options={"layout_seed": 3, "layout_index": 5})
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    d, _ = env.reset(seed=11)
    e, _ = env.reset(seed=11)
    np.testing.assert_array_equal(d, e)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"layout_idx": 1})
    with pytest.raises(ValueError, match="layout_index"):
        env.reset(options={"layout_seed": 1, "layout_index": -1})
    with pytest.raises(ValueError, match="not in the action space"):
        env.step(7)
    with pytest.raises(ValueError, match="unknown CorridorConfig field"):
        CorridorGymEnv(n_obstacle=3)


def _fresh_interpreter_json(code: str) -> dict:
    """Run ``code`` in a new Python (this checkout on the path) and parse its last line."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_registered_ids_without_importing_jax_in_a_fresh_interpreter():
    code = (
        "import json, sys, gymnasium as gym\n"
        "out = {}\n"
        # Gymnasium's 'module:id' form imports jaxrov itself.
        "env = gym.make('jaxrov:jaxrov/Corridor-v0')\n"
        "out['default'] = env.unwrapped.config.n_obstacles\n"
        "for n in (5, 15, 20):\n"
        "    e = gym.make(f'jaxrov/Corridor-{n}-v0')\n"
        "    e.reset(seed=0)\n"
        "    out[str(n)] = e.unwrapped.config.n_obstacles\n"
        "out['jax'] = 'jax' in sys.modules\n"
        "print(json.dumps(out))\n"
    )
    out = _fresh_interpreter_json(code)
    assert out == {"default": 10, "5": 5, "15": 15, "20": 20, "jax": False}


def test_import_jaxrov_first_registers_once_gymnasium_loads_and_stays_light():
    code = (
        "import json, sys\n"
        "import jaxrov\n"
        "out = {'light': not any(m in sys.modules for m in ('gymnasium', 'gymnax', 'jax'))}\n"
        "import gymnasium as gym\n"
        "out['registered'] = 'jaxrov/Corridor-20-v0' in gym.envs.registration.registry\n"
        "out['lazy'] = 'jaxrov.gymnasium_env' not in sys.modules\n"
        "out['made'] = gym.make('jaxrov/Corridor-v0').unwrapped.config.n_obstacles\n"
        "print(json.dumps(out))\n"
    )
    out = _fresh_interpreter_json(code)
    assert out == {"light": True, "registered": True, "lazy": True, "made": 10}


# ---- the JAX-backed VectorEnv ---------------------------------------------------------
@pytest.fixture(scope="module")
def venv():
    pytest.importorskip("jax")
    v = gymnasium.make_vec("jaxrov/Corridor-v0", num_envs=4, pool_size=64, max_steps=15)
    assert isinstance(v, gymnasium_env.CorridorVectorEnv)
    yield v
    v.close()


@pytest.mark.slow
def test_vector_env_autoresets_in_the_same_step(venv):
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (4, 84) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(40):
        obs, reward, terminated, truncated, info = venv.step(rng.integers(0, 7, size=4))
        assert obs.shape == (4, 84) and reward.shape == (4,)
        assert venv.observation_space.contains(obs)
        done = terminated | truncated
        if done.any():
            np.testing.assert_array_equal(info["_final_obs"], done)
            fin = info["final_info"]
            assert np.all(fin["episode_length"][done] <= 15)
            assert np.all(fin["outcome"][truncated] == task.TIMEOUT)
            # The returned observation is the next episode's first one, not the final one.
            assert not np.array_equal(obs[done], info["final_obs"][done])
            finished += int(done.sum())
    assert finished > 0
    with pytest.raises(ValueError, match="actions must be 4 integers"):
        venv.step(np.zeros(3, int))


@pytest.mark.slow
def test_vector_env_matches_the_gym_env_on_the_jax_evaluation_layouts(venv):
    import jax

    obs_v, _ = venv.reset(options={"layout_seed": 2})
    layouts = venv.jax_env.layouts(2, 4, venv.params)
    actions = np.random.default_rng(1).integers(0, 7, size=(10, 4))
    singles = []
    for k in range(4):
        env = CorridorGymEnv(max_steps=15)
        o, _ = env.reset(options={"layout": jax.tree.map(lambda x, k=k: np.asarray(x[k]), layouts)})
        np.testing.assert_allclose(obs_v[k], o, atol=1e-5)
        singles.append(env)
    alive = np.ones(4, bool)
    for t in range(10):
        obs_v, r_v, te_v, tr_v, info = venv.step(actions[t])
        for k in np.flatnonzero(alive):
            o, r, te, tr, _ = singles[k].step(int(actions[t, k]))
            seen = info["final_obs"][k] if (te_v[k] or tr_v[k]) else obs_v[k]
            np.testing.assert_allclose(seen, o, atol=1e-4)
            assert (bool(te_v[k]), bool(tr_v[k])) == (te, tr)
            assert r_v[k] == pytest.approx(r, abs=1e-5)
            alive[k] = not (te or tr)


def test_sb3_ppo_trains_briefly_on_the_gym_env():
    sb3 = pytest.importorskip("stable_baselines3")
    pytest.importorskip("torch")
    env = gymnasium.make("jaxrov/Corridor-v0")
    model = sb3.PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=256)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))
