"""How well the sonar's built map stands for the obstacles, along a policy's own episodes.

    python benchmarks/sonar_map_quality.py --policy runs/sonar [--harbour calm]
        [--episodes 300] [--seed 0] [--json OUT]

At every live decision of the sonar policy's greedy episodes (layouts ``0 .. episodes - 1``
of ``--seed``, 10 obstacles, the named harbour's disturbances and sonar conditions), the
occupancy grid read from the built map (``jaxrov.sonar.map_grid``, what the policy observes)
is compared with the grid of the true obstacles at the same estimated pose (the map-free
track's grid, ``task._occupancy_u``):

* ``missed``: the cells the true grid blocks and the map's grid reads free, over the cells
  the true grid blocks (an obstacle the vehicle does not see);
* ``extra``: the cells the map's grid blocks and the true grid leaves free, over the free
  ones (the quay walls, which the true grid leaves to the boundary rays, count here, as do
  spurious returns and the unknown cells read on beside a return).

Also the episodes' success and collision rates, and for each collision (``collisions``), at
the decision before it: the cells of the true grid the map's grid missed and added, and the
hit obstacle's bearing off the bow. Design seeds only: this is a design tool.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np


def measure(policy_path: str, harbour: str, episodes: int, seed: int) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxrov import disturbance as D
    from jaxrov import eval as EV
    from jaxrov import export, task
    from jaxrov import grid as G
    from jaxrov import methods as M
    from jaxrov import sonar as S
    from jaxrov.env import CorridorEnv, estimated_pose

    pol = export.NumpyPolicy.load(export.find_policy(policy_path))
    config = dataclasses.replace(
        pol.config.without_noise_knobs(), n_obstacles=10, candidates_per_obstacle=96
    )
    if config.sonar is None:
        raise SystemExit(f"{policy_path}: not a sonar policy")
    true_grid = dataclasses.replace(config, sonar_range_m=0.0)
    env = CorridorEnv(config, pool_size=0)
    est, _ = EV.sweep_estimator("kalman", pol)
    base = D.harbour(harbour, D.from_config(pol.config.without_noise_knobs()))
    params = env.with_disturbance(env.default_params, base, est).replace(
        sonar=EV._harbour_sonar(config, {}, harbour)
    )
    n = episodes
    layouts = env.layouts(seed, n, params)
    act = jax.vmap(M.ppo_policy(pol.jax_logits_fn()))
    step = jax.vmap(env.step_env, (0, 0, 0, None))
    k = len(config.grid_directions_rad)

    def grids(st):
        pos, h = estimated_pose(st)
        u = G.rotated_directions(jnp, h, config._observation_directions)[:k]
        built = S.map_grid(config.sonar, st.sonar_map, pos, u, config.grid_distance_table)
        true = task._occupancy_u(true_grid, jnp, pos, u, st.obstacles_ned, st.obstacle_radii_m)
        return built.reshape(-1) > 0.5, true.reshape(-1) > 0.5

    @jax.jit
    def run(obs, state, key):
        def body(c, k_t):
            obs, st, prev, done, outcome, counts = c
            a = act(jax.random.split(k_t, n), obs, st)
            obs2, st2, _, term, info = step(jax.random.split(k_t, n), st, a, params)
            live = ~done
            built, true = jax.vmap(grids)(st2)
            new = jnp.stack(
                [(true & ~built).sum(-1), true.sum(-1), (built & ~true).sum(-1), (~true).sum(-1)]
            )
            counts = counts + jnp.where(live, new, 0).sum(-1)
            keep = lambda a, b: jnp.where(live.reshape((n,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
            prev = jax.tree_util.tree_map(keep, st, prev)  # the state each decision left
            st = jax.tree_util.tree_map(keep, st2, st)
            fin = term | info["truncated"]
            outcome = jnp.where(live & fin, info["outcome"], outcome)
            return (keep(obs2, obs), st, prev, done | fin, outcome, counts), None

        z = jnp.zeros(n, jnp.int32)
        c0 = (obs, state, state, jnp.zeros(n, bool), z, jnp.zeros(4, jnp.int32))
        return jax.lax.scan(body, c0, jax.random.split(key, config.max_steps))[0]

    obs, state = jax.vmap(env.reset_to_layout, (0, None))(layouts, params)
    _, last, prev, _, outcome, c = jax.device_get(run(obs, state, jax.random.PRNGKey(seed)))
    collisions = []
    for i in np.flatnonzero(outcome == task.COLLISION):
        before = jax.tree_util.tree_map(lambda a: a[i], prev)  # noqa: B023
        built, true = (np.asarray(g) for g in grids(before))
        pos, h = (np.asarray(v) for v in estimated_pose(before))
        centres, radii = np.asarray(last.obstacles_ned[i]), np.asarray(last.obstacle_radii_m[i])
        j = int(np.argmin(np.linalg.norm(centres - np.asarray(last.pos_ned[i]), axis=1) - radii))
        off = np.arctan2(*(centres[j] - pos)[::-1]) - h
        collisions.append(
            {
                "layout": int(i),
                "grid_missed": int((true & ~built).sum()),
                "grid_extra": int((built & ~true).sum()),
                "grid_cells": int(true.size),
                "bearing_off_bow_deg": round(float(np.degrees(np.angle(np.exp(1j * off)))), 1),
            }
        )
    return {
        "policy": policy_path,
        "harbour": harbour,
        "episodes": n,
        "seed": seed,
        "seed_kind": EV.seed_kind(seed),
        "success": float(np.mean(outcome == task.SUCCESS)),
        "collision": float(np.mean(outcome == task.COLLISION)),
        "missed": float(c[0] / max(c[1], 1)),
        "extra": float(c[2] / max(c[3], 1)),
        "collisions": collisions,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--harbour", choices=("calm", "typical", "rough"), default="calm")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    if not 1 <= a.episodes <= 10000:
        ap.error(f"--episodes must be 1..10000, got {a.episodes}")
    out = measure(a.policy, a.harbour, a.episodes, a.seed)
    print(json.dumps(out))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
