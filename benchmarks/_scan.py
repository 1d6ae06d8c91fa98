"""The batched rollout the env benchmarks time: ``n`` environments under ``jax.vmap(env.step)``
for ``t`` steps in one ``lax.scan``, uniform random actions, the observations and rewards
summed into a checksum (so nothing is optimised away)."""


def random_action_scan(env, n: int, t: int, num_actions: int):
    """``run(key, state, params) -> (state, checksum)``, to jit."""
    import jax
    import jax.numpy as jnp

    vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def run(key, state, params):
        def body(carry, k):
            state, checksum = carry
            k_a, k_s = jax.random.split(k)
            a = jax.random.randint(k_a, (n,), 0, num_actions)
            # obs, state, reward first: gymnax 1.x's 6-tuple, or an older ref's 5-tuple
            obs, state, r = vstep(jax.random.split(k_s, n), state, a, params)[:3]
            return (state, checksum + obs.sum() + r.sum()), None

        (state, c), _ = jax.lax.scan(body, (state, jnp.float32(0)), jax.random.split(key, t))
        return state, c

    return run


def compile_worlds(worlds: dict, n: int, t: int, num_actions=None, log=print):
    """``(compiled, states)``: each world's ``(env, params)`` reset ``n``-wide and its
    :func:`random_action_scan` compiled ahead of time (``num_actions`` None: the env's)."""
    import time

    import jax

    compiled, states = {}, {}
    for name, (env, params) in worlds.items():
        _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
            jax.random.split(jax.random.PRNGKey(0), n), params
        )
        t0 = time.perf_counter()
        run = random_action_scan(env, n, t, num_actions or env.num_actions)
        compiled[name] = jax.jit(run).lower(jax.random.PRNGKey(1), state, params).compile()
        log(f"{name}: compiled in {time.perf_counter() - t0:.1f} s")
        states[name] = state
    return compiled, states


def timed_round(worlds: dict, compiled: dict, states: dict, r: int) -> dict:
    """One round: each world's scan in turn (``states`` carried on), its seconds."""
    import time

    import jax
    import numpy as np

    times = {}
    for name, (_, params) in worlds.items():
        t0 = time.perf_counter()
        states[name], c = compiled[name](jax.random.PRNGKey(r), states[name], params)
        jax.block_until_ready(c)
        times[name] = time.perf_counter() - t0
        if not np.isfinite(float(c)):
            raise RuntimeError(f"{name}: non-finite observation or reward")
    return times
