"""The evaluation protocol: every method on the same seeded layouts, one jitted scan each.

``python -m jaxrov.eval --compare dwa`` reproduces the paper's table (section "Comparison
with the Reference Algorithm (DWA)": DWA 8 / 76 / 16 % and PPO 55 / 17 / 28 % success /
collisions / out-of-area over 100 episodes) for our policy, with what the paper leaves out:
1000 layouts by default, 95 % Wilson intervals, the timeout share, a tuned DWA, a random
policy, and an oracle that says which layouts can be crossed at all.

The protocol, step by step:

1. **Layouts.** ``env.layouts(seed, episodes)``: layout ``i`` of seed ``s`` is a fixed
   function of ``(s, i)``, so every method sees exactly the same worlds
   (``tests/test_eval.py`` checks the start states are identical across methods).
2. **Rollout.** ``env.reset_to_layout`` then ``env.step_env`` for ``config.max_steps``
   decisions in one ``lax.scan`` over the whole batch; a done mask freezes finished
   episodes, so each layout yields one episode and one outcome (success, collision,
   out of area, timeout: they sum to 1).
3. **Policies** share one signature, ``policy(key, obs, state) -> action index ()``, for
   one vehicle (the rollout vmaps it): PPO reads ``obs``, DWA reads the state (positions
   and obstacles), the random policy reads ``key``. Every method gets the same key
   stream, so with the robustness knobs on (heading noise, observation noise) the noise
   draws are common to all methods too.
4. **Tuned DWA.** :func:`tune_dwa` runs the sweep of :func:`jaxrov.dwa.default_sweep`
   (settings x layouts, vmapped) on *tuning* layouts, indices ``TUNE_START ..`` of the same
   seed, disjoint from the evaluation layouts ``0 .. episodes - 1``, and keeps the best
   success rate (fewest collisions on ties).
5. **Oracle.** :mod:`jaxrov.oracle` marks the layouts where a collision-free path to the
   gate exists; each method's success is also reported over those layouts.

Metrics for successful episodes: path length (metres), steps, and the minimum clearance of
the vehicle's safety disc to the obstacles at the decision points (metres; 0 = touching).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import glob
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxrov import dwa, grid, oracle, task
from jaxrov.env import CorridorEnv, EnvParams, Layout
from jaxrov.task import CorridorConfig

METHODS = ("ppo", "dwa", "dwa-tuned", "random", "oracle")
CONTROLLERS = ("ppo", "dwa", "dwa-tuned", "random")
OUTCOMES = ("success", "collision", "out_of_area", "timeout")
#: The paper's table (100 episodes, 10 obstacles), percent: success, collisions, out of area.
PAPER_TABLE = {"dwa": (8, 76, 16), "ppo": (55, 17, 28)}
LABELS = {"ppo": "PPO", "dwa": "DWA (paper form)", "dwa-tuned": "DWA (tuned)",
          "random": "Random", "oracle": "Oracle"}
#: Tuning layouts are indices TUNE_START.. of the evaluation seed: never evaluated on.
TUNE_START = 1_000_000
MAX_EPISODES = TUNE_START
Z95 = 1.959963984540054  # standard normal quantile at 0.975

Policy = Callable[[jax.Array, jax.Array, object], jax.Array]


# ---- statistics -------------------------------------------------------------------------
def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of ``k`` successes in ``n`` trials (95 % by default)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # Exact ends at k = 0 and k = n (the formula gives them up to rounding).
    return (0.0 if k == 0 else max(0.0, centre - half), 1.0 if k == n else min(1.0, centre + half))


# ---- policies -----------------------------------------------------------------------------
def ppo_policy(logits_fn) -> Policy:
    """Greedy PPO: ``argmax`` of the exported actor's logits (``NumpyPolicy.jax_logits_fn``)."""

    def policy(key, obs, state):
        del key, state
        return jnp.argmax(logits_fn(obs), axis=-1).astype(jnp.int32)

    return policy


def random_policy(config: CorridorConfig) -> Policy:
    """Uniform over the discrete heading changes."""

    def policy(key, obs, state):
        del obs, state
        return jax.random.randint(key, (), 0, config.num_actions, dtype=jnp.int32)

    policy.uses_obs = False
    return policy


# ---- rollout ------------------------------------------------------------------------------
def rollout(policy: Policy, env: CorridorEnv, env_params: EnvParams, layouts: Layout, key,
            record_paths: bool = False, uses_obs: bool | None = None) -> dict:
    """One episode per layout, all in one ``lax.scan`` (trace-time function; jit it).

    ``uses_obs`` (default: the policy's ``uses_obs`` attribute, else True). ``False``
    (DWA, random) hands the policy ``obs=None`` and carries no
    observation, so XLA drops the observation (ray casts, occupancy grid) from the step:
    the tuning sweep runs about twice as fast. Outcomes are unchanged.

    ``layouts`` batched ``(B, ...)``. Returns ``outcome`` (B,) int32 (task codes),
    ``steps`` (B,) int32, ``path_length_m`` (B,), ``min_clearance_m`` (B,) (safety disc to
    obstacle surface, over the decision points), ``start_pos_ned`` (B, 2),
    ``start_heading_rad`` (B,), and with ``record_paths`` ``paths_ned`` (B, T + 1, 2).
    """
    config = env_params.config
    b = layouts.start_pos_ned.shape[0]
    obs, state = jax.vmap(env.reset_to_layout, (0, None))(layouts, env_params)
    if uses_obs is None:
        uses_obs = getattr(policy, "uses_obs", True)
    if not uses_obs:
        obs = None
    inflated = state.obstacle_radii_m + config.safety_radius_m

    def clearance(pos):
        if config.n_obstacles == 0:
            return jnp.full((b,), jnp.inf)
        return grid.circle_clearance(pos, state.obstacles_ned, inflated)

    step = jax.vmap(env.step_env, (0, 0, 0, None))
    act = jax.vmap(policy)

    def body(carry, k):
        obs, state, done, outcome, steps, length, min_clear = carry
        k_pol, k_env = jax.random.split(k)
        a = act(jax.random.split(k_pol, b), obs, state)
        obs2, state2, _, done2, info = step(jax.random.split(k_env, b), state, a, env_params)
        live = ~done
        seg = jnp.linalg.norm(state2.pos_ned - state.pos_ned, axis=-1)
        length = jnp.where(live, length + seg, length)
        min_clear = jnp.where(live, jnp.minimum(min_clear, clearance(state2.pos_ned)), min_clear)
        outcome = jnp.where(live & done2, info["outcome"], outcome)
        steps = jnp.where(live, state2.step_count, steps)
        # Freeze finished episodes: each layout yields exactly one episode.
        state = jax.tree_util.tree_map(
            lambda new, old: jnp.where(live.reshape((b,) + (1,) * (new.ndim - 1)), new, old),
            state2, state)
        obs = jnp.where(live[:, None], obs2, obs) if uses_obs else None
        carry = (obs, state, done | done2, outcome, steps, length, min_clear)
        return carry, (state.pos_ned if record_paths else None)

    init = (obs, state, jnp.zeros((b,), bool), jnp.zeros((b,), jnp.int32),
            jnp.zeros((b,), jnp.int32), jnp.zeros((b,)), clearance(state.pos_ned))
    keys = jax.random.split(key, config.max_steps)
    (_, _, _, outcome, steps, length, min_clear), path = jax.lax.scan(body, init, keys)
    out = {"outcome": outcome, "steps": steps, "path_length_m": length,
           "min_clearance_m": min_clear, "start_pos_ned": layouts.start_pos_ned,
           "start_heading_rad": layouts.start_heading_rad}
    if record_paths:
        out["paths_ned"] = jnp.concatenate([layouts.start_pos_ned[:, None],
                                            jnp.swapaxes(path, 0, 1)], axis=1)
    return out


def run_policy(policy: Policy, env: CorridorEnv, env_params: EnvParams, layouts: Layout,
               key, record_paths: bool = False) -> tuple[dict, float, float]:
    """Compile (ahead of time) and run :func:`rollout`. Returns ``(results as NumPy,
    compile seconds, run seconds)``: run time excludes compilation."""
    fn = jax.jit(lambda lay, k: rollout(policy, env, env_params, lay, k, record_paths))
    t0 = time.perf_counter()
    compiled = fn.lower(layouts, key).compile()
    t1 = time.perf_counter()
    out = jax.block_until_ready(compiled(layouts, key))
    t2 = time.perf_counter()
    return {k: np.asarray(v) for k, v in out.items()}, t1 - t0, t2 - t1


# Compiled rollouts whose policy parameters are traced arguments (DWA settings), so the
# paper DWA, the tuned DWA and repeated evaluations in one process share one compilation.
_COMPILED: dict = {}


def _compiled(fn, *args, **static):
    """``fn(*args, **static)`` compiled ahead of time, once per function, static values,
    argument structure (the env config is part of it) and shapes. Returns
    ``(compiled, compile seconds)`` (0 on a cache hit)."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    sig = (fn, tuple(sorted(static.items())), treedef,
           tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves))
    if sig in _COMPILED:
        return _COMPILED[sig], 0.0
    t0 = time.perf_counter()
    compiled = jax.jit(functools.partial(fn, **static)).lower(*args).compile()
    _COMPILED[sig] = compiled
    return compiled, time.perf_counter() - t0


def _dwa_rollout(dwa_params, env_params, layouts, key, record_paths):
    c = env_params.config
    return rollout(dwa.dwa_policy(dwa_params, c), CorridorEnv(c, pool_size=0), env_params,
                   layouts, key, record_paths)


def _random_rollout(env_params, layouts, key, record_paths):
    c = env_params.config
    return rollout(random_policy(c), CorridorEnv(c, pool_size=0), env_params, layouts, key,
                   record_paths)


def _sweep_outcomes(settings, env_params, layouts, key):
    """Outcomes ``(S, L)`` of ``S`` stacked DWA settings on ``L`` layouts."""
    run = lambda p: _dwa_rollout(p, env_params, layouts, key, False)["outcome"]  # noqa: E731
    return jax.vmap(run)(settings)


def run_dwa(dwa_params: dwa.DWAParams, env_params: EnvParams, layouts: Layout, key,
            record_paths: bool = False) -> tuple[dict, float, float]:
    """:func:`run_policy` for a DWA setting (compiled once per candidate count)."""
    fn, t_compile = _compiled(_dwa_rollout, dwa_params, env_params, layouts, key,
                              record_paths=record_paths)
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(dwa_params, env_params, layouts, key))
    return {k: np.asarray(v) for k, v in out.items()}, t_compile, time.perf_counter() - t0


def run_random(env_params: EnvParams, layouts: Layout, key,
               record_paths: bool = False) -> tuple[dict, float, float]:
    """:func:`run_policy` for the uniform random policy."""
    fn, t_compile = _compiled(_random_rollout, env_params, layouts, key,
                              record_paths=record_paths)
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(env_params, layouts, key))
    return {k: np.asarray(v) for k, v in out.items()}, t_compile, time.perf_counter() - t0


def summarise(result: dict, solvable: np.ndarray | None = None) -> dict:
    """Outcome shares with Wilson intervals, and statistics of the successful episodes."""
    outcome = np.asarray(result["outcome"])
    n = int(outcome.size)
    codes = {"success": task.SUCCESS, "collision": task.COLLISION,
             "out_of_area": task.OUT_OF_AREA, "timeout": task.TIMEOUT}
    counts = {name: int(np.sum(outcome == c)) for name, c in codes.items()}
    if sum(counts.values()) != n:
        raise RuntimeError(f"{n - sum(counts.values())} episodes have no final outcome")
    s = {name: counts[name] / n for name in OUTCOMES}
    s["ci95"] = {name: list(wilson_interval(counts[name], n)) for name in OUTCOMES}
    s["counts"] = counts
    ok = outcome == task.SUCCESS
    def mean(x):  # None when undefined (no success; no obstacles to clear): valid JSON
        v = float(np.mean(x[ok])) if ok.any() else None
        return v if v is not None and math.isfinite(v) else None

    s["success_path_length_m"] = mean(result["path_length_m"])
    s["success_steps"] = mean(result["steps"])
    s["success_min_clearance_m"] = mean(result["min_clearance_m"])
    if solvable is not None:
        m = int(np.sum(solvable))
        k = int(np.sum(ok & solvable))
        s["success_on_solvable"] = k / m if m else None
        s["ci95"]["success_on_solvable"] = list(wilson_interval(k, m)) if m else None
        s["success_on_unsolvable"] = int(np.sum(ok & ~solvable))  # must be 0: a check
    return s


# ---- tuned DWA ---------------------------------------------------------------------------
def tune_dwa(env: CorridorEnv, env_params: EnvParams, seed: int, num_layouts: int = 256,
             sweep: Sequence[dict] | None = None, chunk: int = 64) -> tuple[dwa.DWAParams, dict]:
    """Pick the best DWA setting on tuning layouts (indices ``TUNE_START ..`` of ``seed``).

    ``sweep``: keyword dicts of :func:`jaxrov.dwa.make_params` (default
    :func:`jaxrov.dwa.default_sweep`). Settings x layouts run vmapped, ``chunk`` settings
    per compiled call; settings are grouped by candidate count, so a 7-candidate setting
    never pays for padding to 21. Returns the best setting (most successes, then fewest
    collisions) and a report (the top five settings with their tuning scores, timing).
    """
    config = env_params.config
    sweep = list(dwa.default_sweep(config) if sweep is None else sweep)
    if not sweep:
        raise ValueError("the DWA sweep is empty")
    n = len(sweep)
    singles = [dwa.make_params(config, **s) for s in sweep]  # validates every setting
    layouts = env.layouts(seed, num_layouts, env_params, start=TUNE_START)
    key = jax.random.PRNGKey(seed)

    t0 = time.perf_counter()
    out = np.zeros((n, num_layouts), np.int32)
    groups: dict[int, list[int]] = {}
    for i, p in enumerate(singles):
        groups.setdefault(p.num_candidates, []).append(i)
    for members in groups.values():
        size = min(chunk, len(members))
        for i in range(0, len(members), size):
            ids = members[i:i + size]
            ids_padded = ids + [ids[-1]] * (size - len(ids))  # one shape per group
            part = dwa.stack_params([singles[j] for j in ids_padded])
            fn, _ = _compiled(_sweep_outcomes, part, env_params, layouts, key)
            out[ids] = np.asarray(fn(part, env_params, layouts, key))[: len(ids)]
    seconds = time.perf_counter() - t0
    succ = np.mean(out == task.SUCCESS, axis=1)
    coll = np.mean(out == task.COLLISION, axis=1)
    order = np.lexsort((coll, -succ))  # best success first, then fewest collisions
    top = [{"rank": r + 1, "success": float(succ[j]), "collision": float(coll[j]),
            **singles[j].describe()} for r, j in enumerate(order[:5])]
    report = {"tuning_layouts": num_layouts,
              "tuning_indices": [TUNE_START, TUNE_START + num_layouts],
              "settings": n, "seconds": seconds, "best": top[0], "top": top}
    return singles[int(order[0])], report


def params_from_description(config: CorridorConfig, d: dict) -> dwa.DWAParams:
    """Rebuild a DWA setting from :meth:`DWAParams.describe` (a cached tuning result)."""
    try:
        return dwa.make_params(config, alpha=d["alpha"], beta=d["beta"], gamma=d["gamma"],
                               margin_m=d["margin_m"], clear_max_m=d["clear_max_m"],
                               boundary=d["boundary"],
                               headings_rad=[math.radians(a) for a in d["headings_deg"]],
                               distances_m=d["distances_m"])
    except (KeyError, TypeError) as e:
        raise ValueError(f"not a DWA setting description ({e!r}): {d}") from e


def save_tuned(path: str, config: CorridorConfig, summary: dict) -> None:
    """Cache a tuning result: the setting, the task it was tuned for, and how."""
    from jaxrov.export import config_to_dict

    with open(path, "w") as f:
        json.dump({"params": summary["params"], "config": config_to_dict(config),
                   "tuning": summary.get("tuning", {})}, f, indent=2)


def load_tuned(path: str, config: CorridorConfig) -> dict:
    """The cached setting in ``path`` (see :func:`save_tuned`); ``ValueError`` if it is not
    one, or was tuned for another task (a different density, say)."""
    from jaxrov.export import config_to_dict

    with open(path) as f:
        try:
            cache = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"not JSON ({e})") from None
    if not isinstance(cache, dict) or not {"params", "config"} <= set(cache):
        raise ValueError("not a tuned-DWA cache (expected keys params, config)")
    want = config_to_dict(config)
    diff = sorted(k for k in set(want) | set(cache["config"])
                  if want.get(k) != cache["config"].get(k))
    if diff:
        detail = ", ".join(f"{k} {cache['config'].get(k)} vs {want.get(k)}" for k in diff[:4])
        raise ValueError(f"it was tuned for another task ({detail}); delete it or pass "
                         "another --tuned path to tune again")
    params_from_description(config, cache["params"])  # validates
    return cache["params"]


# ---- the protocol -----------------------------------------------------------------------
def find_policy(path: str | None, runs_dir: str = "runs") -> str:
    """Resolve ``--policy``: a ``policy.npz``, a run folder holding one, or (None) the most
    recently written ``runs/*/policy.npz``. Raises ``FileNotFoundError`` with advice."""
    if path is None:
        found = glob.glob(os.path.join(runs_dir, "*", "policy.npz"))
        if not found:
            raise FileNotFoundError(
                f"no policy given and none found under {runs_dir}/*/policy.npz: train one "
                "(python -m jaxrov.ppo) or pass --policy PATH, or leave ppo out with "
                "--methods dwa,dwa-tuned,random,oracle")
        return max(found, key=os.path.getmtime)
    if os.path.isdir(path):
        f = os.path.join(path, "policy.npz")
        if not os.path.isfile(f):
            raise FileNotFoundError(f"run folder {path} holds no policy.npz")
        return f
    if not os.path.isfile(path):
        raise FileNotFoundError(f"policy file not found: {path}")
    return path


@dataclasses.dataclass
class Evaluation:
    """What :func:`evaluate` returns: the JSON report and the raw per-layout results."""

    report: dict
    results: dict  # method -> rollout results (NumPy)
    solvable: np.ndarray | None
    layouts: Layout
    config: CorridorConfig


def evaluate(methods: Sequence[str], episodes: int = 1000, seed: int = 0,
             obstacles: int | None = None, policy=None, config: CorridorConfig | None = None,
             tune_layouts: int = 256, tuned: dict | None = None, record_paths: bool = False,
             oracle_resolution_m: float = oracle.DEFAULT_RESOLUTION_M,
             log=print) -> Evaluation:
    """Run ``methods`` on layouts ``0 .. episodes - 1`` of ``seed``.

    ``policy``: a loaded :class:`jaxrov.export.NumpyPolicy` (needed for ``ppo``; its task
    configuration is then the evaluation world, with ``obstacles`` overriding the
    density). ``tuned``: a cached setting (a ``DWAParams.describe()`` dict, as
    :func:`load_tuned` returns) to skip the sweep.
    The oracle always runs (it is cheap) so success over solvable layouts is reported.
    """
    if not 1 <= episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be in 1..{MAX_EPISODES} (indices from {TUNE_START} "
                         f"are the tuning layouts), got {episodes}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    if "ppo" in methods and policy is None:
        raise ValueError("method ppo needs a policy")
    if config is None:
        config = policy.config if policy is not None else CorridorConfig()
    if obstacles is not None:
        config = dataclasses.replace(config, n_obstacles=int(obstacles))
    if policy is not None and policy.observation_size != config.observation_size:
        raise ValueError(f"the policy takes {policy.observation_size} observations, the "
                         f"evaluation world makes {config.observation_size}")
    env = CorridorEnv(config, pool_size=0)  # no reset pool: evaluation resets to layouts
    env_params = env.default_params
    layouts = env.layouts(seed, episodes, env_params)
    key = jax.random.PRNGKey(seed)

    t0 = time.perf_counter()
    solvable = oracle.solvable_layouts(config, layouts, oracle_resolution_m)
    t_oracle = time.perf_counter() - t0
    report = {"episodes": int(episodes), "seed": int(seed), "obstacles": int(config.n_obstacles),
              "methods": {}, "solvable": float(np.mean(solvable))}
    log(f"oracle: {np.mean(solvable):.1%} of {episodes} layouts solvable "
        f"(grid {oracle_resolution_m} m, {t_oracle:.2f} s)")

    results = {}
    for m in methods:
        if m == "oracle":
            k = int(np.sum(solvable))
            report["methods"]["oracle"] = {
                "solvable": float(np.mean(solvable)),
                "ci95": {"solvable": list(wilson_interval(k, episodes))},
                "resolution_m": oracle_resolution_m, "seconds": t_oracle}
            continue
        extra = {}
        if m == "ppo":
            extra["policy_info"] = policy.meta.get("info", {})
            res, t_compile, t_run = run_policy(ppo_policy(policy.jax_logits_fn()), env,
                                               env_params, layouts, key, record_paths)
        elif m == "random":
            res, t_compile, t_run = run_random(env_params, layouts, key, record_paths)
        else:
            if m == "dwa":
                p = dwa.paper_params(config)
            elif tuned is None:
                log(f"dwa-tuned: sweeping {len(dwa.default_sweep(config))} settings on "
                    f"{tune_layouts} tuning layouts ...")
                p, tune_report = tune_dwa(env, env_params, seed, tune_layouts)
                extra["tuning"] = tune_report
                log(f"dwa-tuned: best {tune_report['best']} ({tune_report['seconds']:.1f} s)")
            else:
                p = params_from_description(config, tuned)
                extra["tuning"] = {"cached": True}
            extra["params"] = p.describe()
            res, t_compile, t_run = run_dwa(p, env_params, layouts, key, record_paths)
        results[m] = res
        summary = summarise(res, solvable)
        summary.update(extra)
        summary["seconds"] = t_run
        summary["compile_seconds"] = t_compile
        report["methods"][m] = summary
        log(f"{m}: success {summary['success']:.1%}, run {t_run:.2f} s for {episodes} layouts "
            f"(compile {t_compile:.1f} s)")
    return Evaluation(report, results, solvable, layouts, config)


# ---- presentation ---------------------------------------------------------------------
def _pct(s: dict, name: str) -> str:
    lo, hi = s["ci95"][name]
    return f"{100 * s[name]:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def markdown_table(report: dict) -> str:
    """The paper's table layout, our figures with 95 % intervals, the paper's beside them."""
    n = report["episodes"]
    lines = [f"Over {n} identical layouts (seed {report['seed']}, "
             f"{report['obstacles']} obstacles); percent with 95 % Wilson intervals.", "",
             "| Method | Success % | Collisions % | Out-of-area % | Timeout % "
             "| Success % on solvable | Paper (100 ep., 10 obst.) S / C / O |",
             "|---|---|---|---|---|---|---|"]
    for m, s in report["methods"].items():
        if m == "oracle":
            continue
        paper = " / ".join(str(v) for v in PAPER_TABLE[m]) if m in PAPER_TABLE else "-"
        solv = (_pct(s, "success_on_solvable") if s.get("success_on_solvable") is not None
                else "-")
        lines.append(f"| {LABELS[m]} | {_pct(s, 'success')} | {_pct(s, 'collision')} | "
                     f"{_pct(s, 'out_of_area')} | {_pct(s, 'timeout')} | {solv} | {paper} |")
    lines += ["", f"Solvable layouts (oracle): {100 * report['solvable']:.1f} %", "",
              "| Method | Path length (m) | Steps | Min. clearance (m) | Run time (s) |",
              "|---|---|---|---|---|"]
    f = lambda v, fmt: "-" if v is None else format(v, fmt)  # noqa: E731
    for m, s in report["methods"].items():
        if m == "oracle":
            lines.append(f"| Oracle | - | - | - | {s['seconds']:.2f} |")
            continue
        lines.append(f"| {LABELS[m]} | {f(s['success_path_length_m'], '.2f')} | "
                     f"{f(s['success_steps'], '.1f')} | {f(s['success_min_clearance_m'], '.2f')} | "
                     f"{s['seconds']:.2f} |")
    lines.append("")
    lines.append("Path length, steps and clearance: means over successful episodes; clearance "
                 "of the safety disc at the decision points. Run time: one jitted scan over "
                 f"all {n} layouts, compilation excluded.")
    return "\n".join(lines)


def write_plots(ev: Evaluation, out_dir: str, num_layouts: int = 4) -> list[str]:
    """Bar chart of the outcomes and trajectory overlays on the first layouts."""
    # A bare Figure (Agg canvas) instead of pyplot: no global backend switch, so calling
    # this from a notebook leaves its inline plots alone.
    from matplotlib.figure import Figure

    os.makedirs(out_dir, exist_ok=True)
    written = []
    methods = [m for m in ev.report["methods"] if m != "oracle"]
    colours = {"success": "tab:green", "collision": "tab:red", "out_of_area": "tab:orange",
               "timeout": "tab:gray"}
    fig = Figure(figsize=(1.8 + 1.6 * len(methods), 4))
    ax = fig.subplots()
    bottom = np.zeros(len(methods))
    for o in OUTCOMES:
        v = np.array([100 * ev.report["methods"][m][o] for m in methods])
        ax.bar([LABELS[m] for m in methods], v, bottom=bottom, color=colours[o], label=o)
        bottom += v
    ax.set_ylabel("% of episodes")
    ax.set_title(f"Outcomes over {ev.report['episodes']} layouts "
                 f"({ev.report['obstacles']} obstacles)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    p = os.path.join(out_dir, "outcomes.png")
    fig.savefig(p, dpi=120)
    written.append(p)

    with_paths = [m for m in methods if "paths_ned" in ev.results.get(m, {})]
    if not with_paths:
        return written
    from jaxrov import render  # the paper's 2D tool: workspace, gate, inflated obstacles

    path_colour = {"ppo": "tab:blue", "dwa": "tab:red", "dwa-tuned": "tab:purple",
                   "random": "tab:gray"}
    k = min(num_layouts, ev.report["episodes"])
    cols = min(k, 2)
    rows = math.ceil(k / cols)
    fig = Figure(figsize=(5.5 * cols, 6.2 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    layouts = jax.tree_util.tree_map(np.asarray, ev.layouts)
    for i in range(rows * cols):
        ax = axes[i // cols][i % cols]
        if i >= k:
            ax.axis("off")
            continue
        paths, outcomes = {}, {}
        for m in with_paths:
            res = ev.results[m]
            paths[LABELS[m]] = res["paths_ned"][i, : int(res["steps"][i]) + 1]
            outcomes[LABELS[m]] = int(res["outcome"][i])
        solv = "solvable" if ev.solvable is None or ev.solvable[i] else "UNSOLVABLE"
        render.plot_trajectories(ev.config, layouts, paths, ax, outcomes=outcomes, index=i,
                                 colors=[path_colour[m] for m in with_paths],
                                 title=f"layout {i} (seed {ev.report['seed']}, {solv})")
        # Only the paths in the legend, under the panel (panels sit side by side).
        lines = [h for h in ax.get_lines() if h.get_gid() == "trajectory"]
        ax.legend(handles=lines, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.09),
                  frameon=False)
    fig.tight_layout()
    p = os.path.join(out_dir, "trajectories.png")
    fig.savefig(p, dpi=110)
    written.append(p)
    return written


# ---- command line --------------------------------------------------------------------
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m jaxrov.eval",
        description="Evaluate PPO, DWA, a tuned DWA, a random policy and an oracle on the "
                    "same seeded layouts (the paper's PPO-vs-DWA table).")
    ap.add_argument("--compare", metavar="METHOD", choices=[m for m in METHODS if m != "ppo"],
                    help="compare ppo with METHOD (e.g. dwa): the same as --methods ppo,METHOD")
    ap.add_argument("--methods", help=f"comma-separated list of {', '.join(METHODS)} "
                                      "(default: ppo,dwa)")
    ap.add_argument("--policy", help="policy.npz, or a run folder holding one "
                                     "(default: the latest runs/*/policy.npz)")
    ap.add_argument("--runs-dir", default="runs", help="where to look for runs (default: runs)")
    ap.add_argument("--episodes", type=int, default=1000,
                    help="layouts per method (default 1000; 100 is the paper's count)")
    ap.add_argument("--seed", type=int, default=0, help="layout seed (default 0)")
    ap.add_argument("--obstacles", type=int, default=None,
                    help="obstacles per layout (default: the policy's/paper's 10)")
    ap.add_argument("--json", help="write the report as JSON to this path")
    ap.add_argument("--plots", help="write outcomes.png and trajectories.png to this folder")
    ap.add_argument("--tune-layouts", type=int, default=256,
                    help="tuning layouts for dwa-tuned (default 256)")
    ap.add_argument("--tuned", help="JSON cache of the tuned DWA: read if it exists, else "
                                    "written after tuning")
    ap.add_argument("--oracle-resolution", type=float, default=oracle.DEFAULT_RESOLUTION_M,
                    help="oracle grid cell, metres (default 0.1)")
    args = ap.parse_args(argv)
    errors = []
    if args.compare and args.methods:
        errors.append("give either --compare METHOD or --methods LIST, not both")
    if args.methods:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods:
            errors.append(f"--methods: unknown {bad or 'empty list'}; "
                          f"choose from {', '.join(METHODS)}")
        methods = list(dict.fromkeys(methods))
    else:
        methods = ["ppo", args.compare or "dwa"]
    args.method_list = methods
    if not 1 <= args.episodes <= MAX_EPISODES:
        errors.append(f"--episodes must be in 1..{MAX_EPISODES}, got {args.episodes}")
    if args.seed < 0:
        errors.append(f"--seed must be >= 0, got {args.seed}")
    if args.obstacles is not None and args.obstacles < 0:
        errors.append(f"--obstacles must be >= 0, got {args.obstacles}")
    if args.tune_layouts < 1:
        errors.append(f"--tune-layouts must be >= 1, got {args.tune_layouts}")
    if not (math.isfinite(args.oracle_resolution) and 0.01 <= args.oracle_resolution <= 1.0):
        errors.append(f"--oracle-resolution must be in [0.01, 1] m, got {args.oracle_resolution}")
    for name in ("json", "plots"):
        v = getattr(args, name)
        if v is not None:
            parent = os.path.dirname(os.path.abspath(v))
            if not os.path.isdir(parent):
                errors.append(f"--{name}: folder {parent} does not exist")
    if errors:
        ap.error("; ".join(errors))
    return args


def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(argv)
    from jaxrov.export import NumpyPolicy, PolicyFileError

    # Everything a user can get wrong is checked here, before any compilation.
    policy = None
    if "ppo" in args.method_list:
        try:
            path = find_policy(args.policy, args.runs_dir)
            policy = NumpyPolicy.load(path)
        except (FileNotFoundError, PolicyFileError) as e:
            raise SystemExit(f"error: {e}") from None
        print(f"ppo: {path}")
    config = policy.config if policy is not None else CorridorConfig()
    if args.obstacles is not None:
        try:
            config = dataclasses.replace(config, n_obstacles=args.obstacles)
        except ValueError as e:
            raise SystemExit(f"error: --obstacles {args.obstacles}: {e}") from None
    tuned = None
    if "dwa-tuned" in args.method_list and args.tuned and os.path.isfile(args.tuned):
        try:
            tuned = load_tuned(args.tuned, config)
        except (OSError, ValueError) as e:
            raise SystemExit(f"error: --tuned {args.tuned}: {e}") from None
        print(f"dwa-tuned: cached setting from {args.tuned}")

    ev = evaluate(args.method_list, args.episodes, args.seed, None, policy, config,
                  args.tune_layouts, tuned, record_paths=args.plots is not None,
                  oracle_resolution_m=args.oracle_resolution)
    print()
    print(markdown_table(ev.report))
    if args.tuned and tuned is None and "dwa-tuned" in ev.report["methods"]:
        save_tuned(args.tuned, config, ev.report["methods"]["dwa-tuned"])
        print(f"\ntuned DWA setting written to {args.tuned}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(ev.report, f, indent=2)
        print(f"report written to {args.json}")
    if args.plots:
        for p in write_plots(ev, args.plots):
            print(f"plot written to {p}")
    return ev.report


if __name__ == "__main__":
    main(sys.argv[1:])
