"""Choosing the shield's look-ahead: collisions avoided against cost, per k.

    python benchmarks/shield_lookahead.py [--episodes 1000] [--ks 0,1,2,3] [--n-obstacles 10]
        [--margin 0.05] [--json out.json]

Runs two proposers -- uniformly random actions and the paper's DWA (:func:`jaxrov.dwa.
paper_params`) -- on the held-out layouts of seed 0 (:meth:`jaxrov.env.CorridorEnv.layouts`),
each without the shield and with it for every k, noiseless, and reports per run: success,
collision, out-of-area and timeout rates (per episode), the no-safe-action rate and the
intervention rate (per decision), and the batched JAX run time. One jitted ``lax.scan`` per
run over all layouts; finished episodes are frozen.

The environment is stepped in exactly one place, :func:`env_step`, so a change of the step
API (gymnax's 6-tuple) is a one-function edit.
"""

from __future__ import annotations

import argparse
import functools
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxrov import dwa, shield, task
from jaxrov.env import CorridorEnv, EnvParams


def env_step(env: CorridorEnv, params: EnvParams, key, state, action):
    """One decision without auto-reset -> ``(state, done, outcome)``. The only line that
    knows the step's return tuple (a 5-tuple today; gymnax 1.x's 6-tuple is
    ``obs, state, reward, terminated, truncated, info``)."""
    _, state, _, done, info = env.step_env(key, state, action, params)
    return state, done, info["outcome"]


def proposer(name: str, config):
    """``propose(key, state) -> action ()`` for one vehicle."""
    if name == "random":
        return lambda key, state: jax.random.randint(key, (), 0, config.num_actions)
    if name == "dwa":
        p = dwa.paper_params(config)
        return lambda key, state: dwa.action(p, state, config)
    raise ValueError(f"unknown proposer {name!r}; expected 'random' or 'dwa'")


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def rollout(env: CorridorEnv, method: str, shield_cfg, params, layouts, key, margin_m):
    """Episodes on ``layouts`` (batched); ``shield_cfg`` None runs the method unshielded.
    Returns per-episode ``outcome``, ``decisions``, ``interventions``, ``no_safe``."""
    config = params.config
    propose = proposer(method, config)

    def episode(layout, key):
        _, state = env.reset_to_layout(layout, params)

        def body(carry, k):
            state, done, outcome, n_dec, n_int, n_none = carry
            k_prop, k_step = jax.random.split(k)
            a = propose(k_prop, state)
            if shield_cfg is None:
                intervened, any_safe = jnp.bool_(False), jnp.bool_(True)
            else:
                a, intervened, any_safe = shield.filter_action(
                    config,
                    shield_cfg,
                    a,
                    state.pos_ned,
                    state.heading_rad,
                    state.obstacles_ned,
                    state.obstacle_radii_m,
                    margin_m=margin_m,
                )
            new_state, d, o = env_step(env, params, k_step, state, a)
            live = ~done
            state = jax.tree_util.tree_map(lambda n, s: jnp.where(live, n, s), new_state, state)
            outcome = jnp.where(live, o, outcome)
            n_dec = n_dec + live
            n_int = n_int + (live & intervened)
            n_none = n_none + (live & ~any_safe)
            return (state, done | d, outcome, n_dec, n_int, n_none), None

        z = jnp.int32(0)
        init = (state, jnp.bool_(False), z, z, z, z)
        keys = jax.random.split(key, config.max_steps)
        (_, _, outcome, n_dec, n_int, n_none), _ = jax.lax.scan(body, init, keys)
        return {"outcome": outcome, "decisions": n_dec, "interventions": n_int, "no_safe": n_none}

    n = layouts.start_pos_ned.shape[0]
    return jax.vmap(episode)(layouts, jax.random.split(key, n))


def summarise(out) -> dict:
    o = np.asarray(out["outcome"])
    dec = int(np.sum(out["decisions"]))
    return {
        "episodes": int(o.size),
        "success": float(np.mean(o == task.SUCCESS)),
        "collision": float(np.mean(o == task.COLLISION)),
        "collisions": int(np.sum(o == task.COLLISION)),
        "out_of_area": float(np.mean(o == task.OUT_OF_AREA)),
        "timeout": float(np.mean(o == task.TIMEOUT)),
        "decisions": dec,
        "intervention_rate": float(np.sum(out["interventions"]) / max(dec, 1)),
        "no_safe_rate": float(np.sum(out["no_safe"]) / max(dec, 1)),
        "episodes_with_no_safe": int(np.sum(np.asarray(out["no_safe"]) > 0)),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--ks", default="0,1,2,3", help="look-ahead steps to try, comma-separated")
    ap.add_argument("--n-obstacles", type=int, default=10)
    ap.add_argument("--margin", type=float, default=shield.ShieldConfig().margin_m)
    ap.add_argument("--methods", default="random,dwa")
    ap.add_argument(
        "--hold", default="on,off", help="hold_pattern settings to try: on, off or on,off"
    )
    ap.add_argument(
        "--straight", default="3", help="hold_straight_steps values to try with the hold pattern on"
    )
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    ks = [int(k) for k in args.ks.split(",") if k.strip()]
    env = CorridorEnv(task.CorridorConfig(n_obstacles=args.n_obstacles), pool_size=0)
    params = env.default_params
    layouts = env.layouts(0, args.episodes, params)
    key = jax.random.PRNGKey(0)
    rows = []
    print(
        f"{args.episodes} layouts (seed 0), {args.n_obstacles} obstacles, margin "
        f"{args.margin} m, noiseless"
    )
    holds = [h.strip() == "on" for h in args.hold.split(",") if h.strip()]
    print(
        "| method | shield k | hold pattern | success | collision | out of area | timeout | "
        "no-safe (per decision) | episodes with no-safe | intervention rate | run (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for method in args.methods.split(","):
        straights = [int(m) for m in args.straight.split(",") if m.strip()]
        grid_ = [(None, None, None)]
        for hold in holds:
            for m in straights if hold else [0]:
                grid_ += [(k, hold, m) for k in ks]
        for k, hold, m in grid_:
            cfg = (
                None
                if k is None
                else shield.ShieldConfig(
                    lookahead_steps=k,
                    margin_m=args.margin,
                    hold_pattern=hold,
                    hold_straight_steps=m,
                )
            )
            run = functools.partial(
                rollout, env, method, cfg, params, layouts, key, jnp.float32(args.margin)
            )
            jax.block_until_ready(run())  # compile
            t = time.perf_counter()
            out = jax.block_until_ready(run())
            dt = time.perf_counter() - t
            s = summarise(out)
            s.update(
                method=method, lookahead_steps=k, hold_pattern=hold, hold_straight_steps=m, run_s=dt
            )
            rows.append(s)
            print(
                f"| {method} | {'off' if k is None else k} | "
                f"{'' if hold is None else (f'on, {m} straight' if hold else 'off')} | "
                f"{s['success']:.3f} | "
                f"{s['collision']:.3f} ({s['collisions']}) | {s['out_of_area']:.3f} | "
                f"{s['timeout']:.3f} | {s['no_safe_rate']:.5f} | "
                f"{s['episodes_with_no_safe']} | {s['intervention_rate']:.3f} | {dt:.2f} |",
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
