"""Episodes on given layouts: the one done-mask rollout scan, and compiling and timing it.

Below both :mod:`jaxrov.eval` (the comparison protocol) and :mod:`jaxrov.train` (the
greedy evaluation at the end of a run):

* :func:`rollout`: one episode per layout for a batch of layouts, in one ``lax.scan``
  of ``config.max_steps`` decisions; a done mask freezes finished episodes, so each layout
  yields exactly one outcome. Policies have one signature,
  ``policy(key, obs, state) -> action index ()`` for one vehicle (the scan vmaps it).
  A policy with a ``count_names`` attribute returns ``(action, {name: () bool/int})``
  instead; the rollout sums each count over the episode's decisions (``out["counts"]``),
  e.g. a safety shield's interventions.
* :func:`rollout_host`: the same episodes with a host-side stage (NumPy, stateful) between
  the policy's choice and the step, one decision per compiled call (a planner that searches
  in Python, :func:`jaxrov.eval.run_planned`).
* :func:`compile_and_run`: compile a rollout function ahead of time (cached by function,
  static values and argument shapes) and run it, timing compilation and run apart.
* :func:`evaluate_greedy`: greedy (argmax) episodes of a logits function on the held-out
  seeded layouts, as outcome rates, mean return and length.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxrov import grid, task

Policy = Callable[[jax.Array, jax.Array, object], jax.Array]


def rollout(
    policy: Policy,
    env,
    env_params,
    layouts,
    key,
    record_paths: bool = False,
    uses_obs: bool | None = None,
) -> dict:
    """One episode per layout, all in one ``lax.scan`` (trace-time function; jit it).

    ``env``: a :class:`jaxrov.env.CorridorEnv` (``reset_to_layout``, ``step_env``).
    ``uses_obs`` (default: the policy's ``uses_obs`` attribute, else True). ``False``
    (DWA, random) hands the policy ``obs=None`` and carries no observation, so XLA drops
    the observation (ray casts, occupancy grid) from the step: the DWA tuning sweep runs
    about twice as fast. Outcomes are unchanged.

    ``layouts`` batched ``(B, ...)``. Returns ``outcome`` (B,) int32 (task codes; an
    episode still running after ``max_steps`` cannot occur, the step limit truncates it
    as a timeout), ``steps`` (B,) int32, ``return`` (B,) float32, ``path_length_m`` (B,),
    ``min_clearance_m`` (B,) (safety disc to obstacle surface, over the decision points),
    ``start_pos_ned`` (B, 2), ``start_heading_rad`` (B,), and with ``record_paths``
    ``paths_ned`` (B, T + 1, 2).
    """
    if uses_obs is None:
        uses_obs = getattr(policy, "uses_obs", True)
    count_names = tuple(getattr(policy, "count_names", ()))
    init, advance, finish = _episodes(env, env_params, layouts, uses_obs, count_names)
    b = layouts.start_pos_ned.shape[0]
    act = jax.vmap(policy)

    def body(carry, k):
        obs, state = carry[:2]
        k_pol, k_env = jax.random.split(k)
        a, c = act(jax.random.split(k_pol, b), obs, state), None
        if count_names:  # the policy's per-decision counts, summed over live decisions
            a, c = a
        carry, pos = advance(carry, k_env, a, c)
        return carry, (pos if record_paths else None)

    keys = jax.random.split(key, env_params.config.max_steps)
    carry, path = jax.lax.scan(body, init, keys)
    return finish(carry, path if record_paths else None)


def _episodes(env, env_params, layouts, uses_obs: bool, count_names: tuple):
    """``(init, advance, finish)`` of :func:`rollout` (trace-time functions): the carry at
    the layouts' start; ``advance(carry, k_env, actions (B,), counts or None) -> (carry,
    positions (B, 2))``, one decision for every episode (finished ones frozen); and
    ``finish(carry, path (T, B, 2) or None) -> results``."""
    config = env_params.config
    b = layouts.start_pos_ned.shape[0]
    obs, state = jax.vmap(env.reset_to_layout, (0, None))(layouts, env_params)
    if not uses_obs:
        obs = None
    inflated = state.obstacle_radii_m + config.safety_radius_m

    def clearance(pos):
        if config.n_obstacles == 0:
            return jnp.full((b,), jnp.inf)
        return grid.circle_clearance(pos, state.obstacles_ned, inflated)

    step = jax.vmap(env.step_env, (0, 0, 0, None))

    def advance(carry, k_env, a, c):
        obs, state, done, outcome, steps, ret, length, min_clear, counts = carry
        if c is not None:
            counts = {n: counts[n] + jnp.where(~done, c[n], 0).astype(jnp.int32) for n in counts}
        obs2, state2, r, term, info = step(jax.random.split(k_env, b), state, a, env_params)
        done2 = term | info["truncated"]
        live = ~done
        seg = jnp.linalg.norm(state2.pos_ned - state.pos_ned, axis=-1)
        length = jnp.where(live, length + seg, length)
        min_clear = jnp.where(live, jnp.minimum(min_clear, clearance(state2.pos_ned)), min_clear)
        outcome = jnp.where(live & done2, info["outcome"], outcome)
        steps = jnp.where(live, state2.step_count, steps)
        ret = jnp.where(live, ret + r, ret)
        # Freeze finished episodes: each layout yields exactly one episode.
        state = jax.tree_util.tree_map(
            lambda new, old: jnp.where(live.reshape((b,) + (1,) * (new.ndim - 1)), new, old),
            state2,
            state,
        )
        obs = jnp.where(live[:, None], obs2, obs) if uses_obs else None
        carry = (obs, state, done | done2, outcome, steps, ret, length, min_clear, counts)
        return carry, state.pos_ned

    def finish(carry, path):
        _, _, _, outcome, steps, ret, length, min_clear, counts = carry
        out = {
            "outcome": outcome,
            "steps": steps,
            "return": ret,
            "path_length_m": length,
            "min_clearance_m": min_clear,
            "start_pos_ned": layouts.start_pos_ned,
            "start_heading_rad": layouts.start_heading_rad,
        }
        if count_names:
            out["counts"] = counts
        if path is not None:
            out["paths_ned"] = jnp.concatenate(
                [layouts.start_pos_ned[:, None], jnp.swapaxes(path, 0, 1)], axis=1
            )
        return out

    zeros_i = jnp.zeros((b,), jnp.int32)
    init = (
        obs,
        state,
        jnp.zeros((b,), bool),
        zeros_i,
        zeros_i,
        jnp.zeros((b,), jnp.float32),
        jnp.zeros((b,)),
        clearance(state.pos_ned),
        {n: zeros_i for n in count_names},
    )
    return init, advance, finish


def rollout_host(policy: Policy, stage, env, env_params, layouts, key, view=None) -> dict:
    """:func:`rollout` with a host-side ``stage`` (NumPy, Python, with state of its own)
    between the policy's choice and the step: each decision is one compiled call for the
    proposals, ``stage`` on the host, one compiled call for the step.

    ``stage(proposals (B,) int, live (B,) bool, steps (B,) int (decisions taken), view)
    -> actions (B,) int``; ``view``: ``view(state) -> tuple of arrays`` for one vehicle
    (vmapped; e.g. :meth:`jaxrov.env.ShieldedCorridorEnv.shield_view`), handed to ``stage``
    as NumPy ``(B, ...)`` arrays (``()`` when None). The keys are :func:`rollout`'s, so a
    stage that returns the proposals gives :func:`rollout`'s results (a test). The loop ends
    once every episode is done. Returns :func:`rollout`'s fields (no paths, no counts)."""
    init, advance, finish = _episodes(env, env_params, layouts, True, ())
    b = layouts.start_pos_ned.shape[0]
    act = jax.vmap(policy)
    see = jax.vmap(view) if view is not None else (lambda state: ())

    @jax.jit
    def propose(carry, k):
        obs, state = carry[:2]
        k_pol, k_env = jax.random.split(k)
        return act(jax.random.split(k_pol, b), obs, state), see(state), k_env

    @jax.jit
    def decide(carry, k_env, a):
        return advance(carry, k_env, a, None)[0]

    carry = init
    for k in jax.random.split(key, env_params.config.max_steps):
        done = np.asarray(carry[2])
        if done.all():
            break
        a, v, k_env = propose(carry, k)
        steps = np.asarray(carry[1].step_count)
        a = stage(np.asarray(a), ~done, steps, jax.device_get(v))
        carry = decide(carry, k_env, jnp.asarray(a, jnp.int32))
    return jax.device_get(finish(carry, None))


# Compiled rollouts, so that e.g. the paper DWA, the tuned DWA and repeated evaluations in
# one process (their parameters are traced arguments) share one compilation.
_COMPILED: dict = {}
_MAX_COMPILED = 32  # bound the memory held by compiled programs


def compile_and_run(fn: Callable, *args, **static) -> tuple[dict, float, float]:
    """``fn(*args, **static)`` compiled ahead of time and run.

    Compiled once per function, static values, argument structure (the env config is part
    of it) and shapes. Returns ``(results as NumPy, compile seconds (0 on a cache hit),
    run seconds)``: the run time excludes compilation."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    sig = (
        fn,
        tuple(sorted(static.items())),
        treedef,
        tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves),
    )
    t_compile = 0.0
    if sig not in _COMPILED:
        if len(_COMPILED) >= _MAX_COMPILED:
            _COMPILED.pop(next(iter(_COMPILED)))
        t0 = time.perf_counter()
        _COMPILED[sig] = jax.jit(functools.partial(fn, **static)).lower(*args).compile()
        t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(_COMPILED[sig](*args))
    t_run = time.perf_counter() - t0
    return jax.tree_util.tree_map(np.asarray, out), t_compile, t_run


@functools.partial(jax.jit, static_argnums=(0, 2))
def _greedy_outcomes(logits_fn, policy_params, env, env_params, layouts):
    def policy(key, obs, state):
        del key, state
        return jnp.argmax(logits_fn(policy_params, obs), -1)

    res = rollout(policy, env, env_params, layouts, jax.random.PRNGKey(0))
    return res["outcome"], res["return"], res["steps"]


def evaluate_greedy(
    logits_fn, policy_params, env, env_params, num_layouts: int = 1000, seed: int = 10_000
) -> dict:
    """Greedy (argmax) episodes on layouts ``0 .. num_layouts-1`` of the held-out seeded set
    ``seed`` (``env.layouts``), ``config.max_steps`` steps each.

    ``logits_fn(policy_params, raw_obs (D,)) -> logits (A,)`` must be hashable (a
    module-level function, a bound method or :class:`jaxrov.ppo.ActorLogits`), so
    evaluations of several checkpoints share one compilation. Returns the rates of each
    outcome (success / collision / out_of_area / timeout) and the mean return and length.
    """
    layouts = env.layouts(seed, num_layouts, env_params)
    outcome, ret, length = _greedy_outcomes(logits_fn, policy_params, env, env_params, layouts)
    outcome = np.asarray(outcome)
    res = {
        name: float(np.mean(outcome == code))
        for code, name in enumerate(task.OUTCOME_NAMES)
        if code != task.RUNNING
    }
    res.update(
        episodes=int(num_layouts),
        return_mean=float(np.mean(ret)),
        length_mean=float(np.mean(length)),
        seed=int(seed),
    )
    return res
