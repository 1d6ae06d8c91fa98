"""What the disturbances and the estimator add to an env-step (issue 12: keep >= 80 %).

Times, interleaved and best of ``--repeats``, ``--steps`` decisions of ``--num-envs``
vehicles in one jitted ``lax.scan``:

* **env**: today's ``jax.vmap(CorridorEnv.step)`` with uniform random actions (the
  ``benchmarks/env_throughput.py`` workload);
* **extra**: the per-decision work phase 2 adds to it: one draw of 9 raw words (the
  env's reset-pool word and 16 uniforms, :func:`jaxrov.disturbance.uniforms_from_bits`),
  :func:`jaxrov.disturbance.fix_from_draws`, :func:`jaxrov.disturbance.drift_from_draws`,
  :func:`jaxrov.estimator.predict`, ``update`` and ``estimate``, under the ``robust`` ranges.

and reports the throughput an env doing both would keep, ``t_env / (t_env + t_extra)``:
gross, and net of the per-env key split, the actions and the reset-pool word that the env
step already pays for (timed alone and subtracted). Estimates: in one fused program XLA may
overlap part of the work, or lose some fusion. Usage::

    python benchmarks/disturbance_overhead.py --num-envs 2048 --steps 100
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxrov import disturbance as D
from jaxrov import estimator as E
from jaxrov import grid
from jaxrov.env import CorridorEnv


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num-envs", type=int, default=2048)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args(argv)
    n, t = a.num_envs, a.steps
    env = CorridorEnv()
    params = env.default_params
    cfg = env.config
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    _, state0 = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

    @jax.jit
    def run_env(key, state):
        def body(carry, k):
            state, acc = carry
            ka, ks = jax.random.split(k)
            act = jax.random.randint(ka, (n,), 0, cfg.num_actions)
            obs, state, r, done, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, n), state, act, params
            )
            return (state, acc + obs.sum() + r.sum()), None

        (_, acc), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(key, t))
        return acc

    dparams = D.robust_params()
    eparams = E.EstimatorParams()
    step, dt = cfg.step_length_m, cfg.decision_period_s

    def one(key, ep, fs, est, pos, head, cur, turn):
        # One draw of raw bits: word 0 would be the env's reset-pool index (which the env
        # step above already draws on its own, so this slightly over-counts), the next 8
        # give the 16 uniforms: no second key split (dearer than the words under vmap).
        words = jax.random.bits(key, (1 + 8,), jnp.uint32)
        u = D.uniforms_from_bits(words[1:])
        _, est_h, _, _ = E.estimate(est, eparams)
        est = E.predict(est, step * grid.unit_vectors(est_h + turn), dt, eparams, turn)
        pos, head, cur = D.drift_from_draws(u[D.N_FIX_DRAWS :], ep, cur, pos, head, turn, step, dt)
        fix, fix_h, valid, fs = D.fix_from_draws(u[: D.N_FIX_DRAWS], ep, fs, pos, head)
        est = E.update(est, fix, fix_h, valid, eparams)
        e_pos, e_h, e_std, _ = E.estimate(est, eparams)
        return fs, est, pos, head, cur, e_pos.sum() + e_h + e_std

    ep = jax.vmap(lambda k: D.sample_episode(k, dparams, dt))(keys)
    fs0 = D.init_fix_state(ep)
    pos0, head0 = state0.pos_ned, state0.heading_rad
    est0 = E.init(pos0, head0, eparams)

    @jax.jit
    def run_extra(key, fs, est, pos, head, cur):
        def body(carry, k):
            fs, est, pos, head, cur, acc = carry
            ka, ks = jax.random.split(k)
            turn = jnp.asarray(cfg.action_angles_rad)[
                jax.random.randint(ka, (n,), 0, cfg.num_actions)
            ]
            fs, est, pos, head, cur, s = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0, 0))(
                jax.random.split(ks, n), ep, fs, est, pos, head, cur, turn
            )
            return (fs, est, pos, head, cur, acc + s.sum()), None

        init = (fs, est, pos, head, cur, 0.0)
        (*_, acc), _ = jax.lax.scan(body, init, jax.random.split(key, t))
        return acc

    @jax.jit
    def run_keys(key):
        """What ``run_extra`` shares with the env step: the per-env keys, the actions and
        the env's own reset-pool word (subtracted from ``run_extra`` for the net figure)."""

        def body(acc, k):
            ka, ks = jax.random.split(k)
            turn = jnp.asarray(cfg.action_angles_rad)[
                jax.random.randint(ka, (n,), 0, cfg.num_actions)
            ]
            words = jax.vmap(lambda kk: jax.random.bits(kk, (), jnp.uint32))(
                jax.random.split(ks, n)
            )
            return acc + turn.sum() + (words >> 16).astype(jnp.float32).sum(), None

        acc, _ = jax.lax.scan(body, 0.0, jax.random.split(key, t))
        return acc

    args_extra = (fs0, est0, pos0, head0, ep.current0_ned_mps)
    run_env(jax.random.PRNGKey(1), state0).block_until_ready()  # compile
    run_extra(jax.random.PRNGKey(1), *args_extra).block_until_ready()
    run_keys(jax.random.PRNGKey(1)).block_until_ready()
    best_env, best_extra, best_keys = np.inf, np.inf, np.inf
    for r in range(a.repeats):
        t0 = time.perf_counter()
        run_env(jax.random.PRNGKey(2 + r), state0).block_until_ready()
        t1 = time.perf_counter()
        run_extra(jax.random.PRNGKey(2 + r), *args_extra).block_until_ready()
        t2 = time.perf_counter()
        run_keys(jax.random.PRNGKey(2 + r)).block_until_ready()
        t3 = time.perf_counter()
        best_env, best_extra = min(best_env, t1 - t0), min(best_extra, t2 - t1)
        best_keys = min(best_keys, t3 - t2)
    net = max(best_extra - best_keys, 0.0)
    sps = n * t / best_env
    print(f"env step:              {best_env:.3f} s for {n} x {t}  ({sps:,.0f} env-steps/s)")
    print(f"disturbance+filter:    {best_extra:.3f} s gross, {net:.3f} s net of what the env")
    print(f"                       step already pays: keys, actions, pool word ({best_keys:.3f} s)")
    print(
        f"throughput kept:       {best_env / (best_env + net):.1%} net, "
        f"{best_env / (best_env + best_extra):.1%} gross (estimates)"
    )


if __name__ == "__main__":
    main()
