"""Regenerate tests/data/env_golden.npz: trajectories of the environment as it was before the
disturbances were integrated (issue 12, commit 5ade4c1), which ``tests/test_env.py``
pins the nominal world to. Run once from the repository root; do not rerun it on newer code
unless the nominal world is meant to change.

    PYTHONPATH=$PWD python tests/data/make_env_golden.py
"""

import os

import jax
import numpy as np

from jaxrov.env import CorridorEnv
from jaxrov.task import CorridorConfig

CASES = {
    "nominal10": CorridorConfig(),
    "nominal15": CorridorConfig(n_obstacles=15),
    "nominal5": CorridorConfig(n_obstacles=5),
}
B, T = 8, 110


def record(config, adapt=None):
    """The trajectories; ``adapt(env, params) -> params`` (tests) changes the params."""
    env = CorridorEnv(config, pool_size=64, pool_seed=7)
    params = env.default_params
    if adapt is not None:
        params = adapt(env, params)
    layouts = env.layouts(3, B, params)
    obs0, state = jax.vmap(env.reset_to_layout, (0, None))(layouts, params)
    actions = jax.random.randint(jax.random.PRNGKey(11), (T, B), 0, config.num_actions)
    keys = jax.random.split(jax.random.PRNGKey(12), T * B).reshape(T, B, 2)
    vstep = jax.vmap(env.step, (0, 0, 0, None))

    def body(state, xs):
        k, a = xs
        obs, state, r, term, trunc, info = vstep(k, state, a, params)
        return state, (
            obs,
            r,
            term,
            trunc,
            info["outcome"],
            state.pos_ned,
            state.heading_rad,
            info["final_observation"],
        )

    _, out = jax.jit(lambda s: jax.lax.scan(body, s, (keys, actions)))(state)
    names = ("obs", "reward", "terminated", "truncated", "outcome", "pos", "heading", "final_obs")
    rec = {n: np.asarray(v) for n, v in zip(names, out, strict=True)}
    rec["final_obs"] = rec["final_obs"].sum(-1)  # a checksum keeps the fixture small
    rec["obs0"] = np.asarray(obs0)
    rec["actions"] = np.asarray(actions)
    rec["obstacles"] = np.asarray(layouts.obstacles_ned)
    rec["radii"] = np.asarray(layouts.obstacle_radii_m)
    rec["start"] = np.asarray(layouts.start_pos_ned)
    return rec


if __name__ == "__main__":
    out = {}
    for name, cfg in CASES.items():
        for k, v in record(cfg).items():
            out[f"{name}/{k}"] = v
    path = os.path.join(os.path.dirname(__file__), "env_golden.npz")
    np.savez_compressed(path, **out)
    print(path, sum(v.nbytes for v in out.values()), "bytes raw")
