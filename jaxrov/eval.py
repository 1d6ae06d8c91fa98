"""The evaluation protocol: every method on the same seeded layouts, in jitted scans.

``python -m jaxrov.eval --compare dwa`` (its CLI is :func:`jaxrov.figures.eval_main`)
reproduces the paper's table (section "Comparison with the Reference Algorithm (DWA)":
DWA 8 / 76 / 16 % and PPO 55 / 17 / 28 % success / collisions / out-of-area over 100
episodes) for our policy, with what the paper leaves out:
1000 layouts by default, 95 % Wilson intervals, the timeout share, a tuned DWA, a random
policy, and an oracle that says which layouts can be crossed at all.

The protocol, step by step:

1. **Layouts.** ``env.layouts(seed, episodes)``: layout ``i`` of seed ``s`` is a fixed
   function of ``(s, i)``, so every method sees exactly the same worlds
   (``tests/test_eval.py`` checks the start states are identical across methods).
2. **Rollout** (:func:`jaxrov.rollout.rollout`). ``env.reset_to_layout`` then
   ``env.step_env`` for ``config.max_steps`` decisions in one ``lax.scan`` over the whole
   batch; a done mask freezes finished episodes, so each layout yields one episode and
   one outcome (success, collision, out of area, timeout: they sum to 1).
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
   gate exists; each method's success is also reported over those layouts. The kinematic
   oracle (``oracle-kinematic``) marks those the vehicle's own moves cross
   (:func:`jaxrov.oracle.kinematic_solvable`), and ``success_on_kinematic`` is over those.
6. **ppo+plan** is the exception to the jitted scans: the policy through
   :class:`jaxrov.planner.ViabilityFilter` (NumPy, a search in Python) steps the same
   batched environment one decision per compiled call (:func:`run_planned`), on the same
   layouts with the same draws.

Metrics for successful episodes: path length (metres), steps, and the minimum clearance of
the vehicle's safety disc to the obstacles at the decision points (metres; 0 = touching).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxrov import disturbance as D
from jaxrov import dwa, oracle, planner, rollout, shield, task
from jaxrov import estimator as E
from jaxrov.env import CorridorEnv, EnvParams, Layout, ShieldedCorridorEnv
from jaxrov.task import CorridorConfig

BASE_METHODS = ("ppo", "dwa", "dwa-tuned", "random", "oracle", "oracle-kinematic")
#: The oracles: shares of the layouts, not controllers (no rollout, no outcome table row).
ORACLES = ("oracle", "oracle-kinematic")
#: ``METHOD+shield``: the method's action through the safety shield (:mod:`jaxrov.shield`).
SHIELD_SUFFIX = "+shield"
SHIELDED = tuple(m + SHIELD_SUFFIX for m in ("ppo", "dwa", "dwa-tuned", "random"))
#: PPO through :class:`jaxrov.planner.ViabilityFilter`, flown in the NumPy simulator.
PLANNED = ("ppo+plan", "ppo+plan+shield")
METHODS = BASE_METHODS + SHIELDED + PLANNED
OUTCOMES = ("success", "collision", "out_of_area", "timeout")
#: The paper's table (100 episodes, 10 obstacles), percent: success, collisions, out of area.
PAPER_TABLE = {"dwa": (8, 76, 16), "ppo": (55, 17, 28)}
LABELS = {
    "ppo": "PPO",
    "dwa": "DWA (paper form)",
    "dwa-tuned": "DWA (tuned)",
    "random": "Random",
    "oracle": "Oracle",
    "oracle-kinematic": "Oracle (the vehicle's moves)",
}
LABELS.update({m: LABELS[m.removesuffix(SHIELD_SUFFIX)] + " + shield" for m in SHIELDED})
LABELS["ppo+plan"] = "PPO + viability filter"
LABELS["ppo+plan+shield"] = "PPO + viability filter + shield"
#: Layouts per compiled rollout call in :func:`evaluate`: bounds memory for any --episodes.
EVAL_CHUNK = 10_000
#: Tuning layouts are indices TUNE_START.. of the evaluation seed: never evaluated on.
TUNE_START = 1_000_000
MAX_EPISODES = TUNE_START
Z95 = 1.959963984540054  # standard normal quantile at 0.975

Policy = rollout.Policy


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


def shielded_policy(
    policy: Policy,
    config: CorridorConfig,
    shield_cfg: shield.ShieldConfig,
    margin_m: float | None = None,
    view=None,
) -> Policy:
    """``policy`` with the safety shield between its choice and the environment.

    The shield plans from what the vehicle sees: ``view(state) -> (pos_ned, heading_rad,
    pos_std_m, drift_ned_mps)`` (:meth:`jaxrov.env.ShieldedCorridorEnv.shield_view`, bound to
    the params: the state estimate and its drift estimate in the randomised world, the
    observation's noisy position under the config's position noise, else the true pose), with
    the margin ``margin_m`` (default the shield's) grown by ``uncertainty_gain * pos_std_m``
    (:func:`jaxrov.shield.margin_for`). ``view`` None: the true pose, sigma 0, calm water (a
    noiseless world). Returns ``(action, counts)``: ``intervened`` (the method's choice was
    replaced) and ``no_safe_action`` (the least-unsafe fallback was flown; the vehicle would
    stop and hold), summed per episode by :func:`jaxrov.rollout.rollout`."""

    def shielded(key, obs, state):
        proposed = policy(key, obs, state)
        if view is None:
            pos, heading, pos_std, drift = state.pos_ned, state.heading_rad, None, None
        else:
            pos, heading, pos_std, drift = view(state)
        action, intervened, any_safe = shield.filter_action(
            config,
            shield_cfg,
            proposed,
            pos,
            heading,
            state.obstacles_ned,
            state.obstacle_radii_m,
            shield.margin_for(shield_cfg, pos_std, margin_m=margin_m),
            drift,
        )
        return action, {"intervened": intervened, "no_safe_action": ~any_safe}

    shielded.uses_obs = getattr(policy, "uses_obs", True)
    shielded.count_names = ("intervened", "no_safe_action")
    return shielded


def shield_env(config: CorridorConfig, shield_cfg: shield.ShieldConfig, params: EnvParams):
    """``(env, view)`` for ``METHOD+shield`` runs: a :class:`ShieldedCorridorEnv` (the same
    dynamics and draws as :class:`CorridorEnv`; under the config's position noise its state
    also keeps the observation's position) and its :meth:`~ShieldedCorridorEnv.shield_view`
    bound to ``params``."""
    env = ShieldedCorridorEnv(config, pool_size=0, shield=shield_cfg)
    return env, functools.partial(env.shield_view, params=params)


def run_chunked(run, layouts: Layout, key, chunk: int = EVAL_CHUNK) -> tuple[dict, float, float]:
    """``run(layouts, key) -> (results, compile s, run s)`` over ``chunk`` layouts at a time
    (the last chunk padded to the same shape, so one program serves all): memory stays
    bounded for any number of episodes. Chunk ``i > 0`` runs with ``fold_in(key, i)``; one
    chunk is exactly ``run(layouts, key)``. Returns the concatenated results and the summed
    times."""
    n = int(layouts.start_pos_ned.shape[0])
    if n <= chunk:
        return run(layouts, key)
    parts, t_compile, t_run = [], 0.0, 0.0
    for i, lo in enumerate(range(0, n, chunk)):
        idx = np.minimum(np.arange(lo, lo + chunk), n - 1)
        part = jax.tree_util.tree_map(lambda x: x[idx], layouts)  # noqa: B023
        res, tc, tr = run(part, key if i == 0 else jax.random.fold_in(key, i))
        keep = min(chunk, n - lo)
        parts.append(jax.tree_util.tree_map(lambda x: x[:keep], res))  # noqa: B023
        t_compile, t_run = t_compile + tc, t_run + tr
    return jax.tree_util.tree_map(lambda *x: np.concatenate(x), *parts), t_compile, t_run


#: ``ppo+plan``'s margin grows by this many of the estimate's 1-sigma position uncertainty
#: (per axis) over :data:`jaxrov.planner.FILTER_MARGIN_M` (the vehicle's rule).
PLAN_UNCERTAINTY_GAIN = planner.UNCERTAINTY_GAIN


def run_planned(
    policy,
    config: CorridorConfig,
    env_params: EnvParams,
    layouts: Layout,
    key,
    margin_m: float | None = None,
    uncertainty_gain: float = PLAN_UNCERTAINTY_GAIN,
    shield_cfg: shield.ShieldConfig | None = None,
    shield_margin_m: float | None = None,
) -> tuple:
    """``ppo+plan``: the greedy policy through :class:`jaxrov.planner.ViabilityFilter`, one
    filter per layout, in the JAX environment (:func:`jaxrov.rollout.rollout_host`: the
    rollout's keys, so the same disturbances as every other method). The filter plans from
    what the shield sees (:meth:`jaxrov.env.ShieldedCorridorEnv.shield_view`: the state
    estimate, its sigma and drift estimate in the randomised world, the true pose in a
    noiseless one), with the margin ``margin_m`` (default
    :data:`~jaxrov.planner.FILTER_MARGIN_M`) plus ``uncertainty_gain`` times the sigma.
    With ``shield_cfg`` (``ppo+plan+shield``, the vehicle's ``deploy.run --plan``) the
    filter's actions then go through the NumPy shield, from the same view, with the margin of
    :func:`shielded_policy` (``shield_margin_m`` grown by its gain times the sigma); the
    results add its per-episode ``counts`` (``intervened``, ``no_safe_action``).
    Returns ``(results, filters)``: the fields of :func:`summarise` and the filters with
    their counters (:func:`plan_summary`)."""
    if not (np.isfinite(uncertainty_gain) and uncertainty_gain >= 0):
        raise ValueError(f"uncertainty_gain must be finite and >= 0, got {uncertainty_gain}")
    base = planner.FILTER_MARGIN_M if margin_m is None else float(margin_m)
    n = int(layouts.start_pos_ned.shape[0])
    filters = [planner.ViabilityFilter(config, base) for _ in range(n)]
    env, view = shield_env(config, shield.ShieldConfig(), env_params)

    def see(state):
        return (*view(state), state.obstacles_ned, state.obstacle_radii_m)

    counts = {"intervened": np.zeros(n, np.int32), "no_safe_action": np.zeros(n, np.int32)}

    def stage(proposals, live, steps, v):
        pos, heading, std, drift, obstacles, radii = v
        out = np.array(proposals)
        idx = np.flatnonzero(live)
        for i in idx:
            out[i], _ = filters[i](
                pos[i], heading[i], obstacles[i], radii[i], int(proposals[i]),
                config.max_steps - int(steps[i]), margin_m=base + uncertainty_gain * float(std[i]),
                current_ned_mps=None if drift is None else drift[i],
            )  # fmt: skip
        if shield_cfg is not None and idx.size:  # the live vehicles' shields, in one batch
            out[idx], intervened, any_safe = shield.filter_action(
                config, shield_cfg, out[idx].astype(np.int64), pos[idx], heading[idx],
                obstacles[idx], radii[idx],
                shield.margin_for(shield_cfg, std[idx], margin_m=shield_margin_m),
                None if drift is None else drift[idx],
            )  # fmt: skip
            counts["intervened"][idx] += intervened
            counts["no_safe_action"][idx] += ~any_safe
        return out

    pol = ppo_policy(policy.jax_logits_fn())
    res = rollout.rollout_host(pol, stage, env, env_params, layouts, key, see)
    if shield_cfg is not None:
        res["counts"] = counts
    return res, filters


def plan_summary(
    filters: Sequence[planner.ViabilityFilter], uncertainty_gain: float = PLAN_UNCERTAINTY_GAIN
) -> dict:
    """The filters' share of the decisions: ``override_rate`` (the policy's action had no
    plan after it and a plan's first action was flown instead), ``uncertified_rate`` (no
    plan from the vehicle's pose either: the policy's action was flown), with 95 % Wilson
    intervals; the searches per decision; ``invalidated_rate`` (a kept plan no longer held
    from the next estimate); the margin's ``margin_m`` and ``uncertainty_gain``."""
    total = {k: sum(getattr(f, k) for f in filters) for k in
             ("decisions", "searches", "overrides", "uncertified", "invalidated")}  # fmt: skip
    d = total["decisions"]
    out = {"decisions": d, "searches_per_decision": total["searches"] / d if d else None,
           "margin_m": filters[0].margin_m if filters else None,
           "uncertainty_gain": float(uncertainty_gain), "ci95": {}}  # fmt: skip
    for name, k in (("override_rate", total["overrides"]),
                    ("uncertified_rate", total["uncertified"])):  # fmt: skip
        out[name] = k / d if d else None
        out["ci95"][name] = list(wilson_interval(k, d)) if d else None
    out["invalidated_rate"] = total["invalidated"] / d if d else None
    return out


def shield_summary(result: dict, shield_cfg: shield.ShieldConfig, margin_m=None) -> dict:
    """The shield's share of the decisions: ``intervention_rate`` (the method's choice
    was overridden), ``no_safe_action_rate`` (no action was safe: the least-unsafe one was
    flown), over all decisions of all episodes, with 95 % Wilson intervals. ``margin_m``:
    the base margin the run used (None: the shield's own)."""
    margin_m = shield_cfg.margin_m if margin_m is None else float(margin_m)
    decisions = int(np.sum(result["steps"]))
    out = {"shield": shield_cfg.as_dict(), "shield_margin_m": margin_m, "decisions": decisions}
    for name, key in (("intervention_rate", "intervened"), ("no_safe_action_rate",
                                                             "no_safe_action")):  # fmt: skip
        k = int(np.sum(result["counts"][key]))
        out[name] = k / decisions if decisions else None
        out[name.replace("_rate", "_count")] = k
        out.setdefault("ci95", {})[name] = list(wilson_interval(k, decisions))
    out["episodes_with_intervention"] = float(np.mean(result["counts"]["intervened"] > 0))
    out["episodes_without_safe_action"] = float(np.mean(result["counts"]["no_safe_action"] > 0))
    return out


def _add_shield_summary(summary: dict, result: dict, shield_cfg, margin_m) -> None:
    """Merge :func:`shield_summary` into a method's ``summary`` (its intervals into
    ``summary["ci95"]``)."""
    sh = shield_summary(result, shield_cfg, margin_m)
    summary["ci95"].update(sh.pop("ci95"))
    summary.update(sh)


# ---- running the methods -------------------------------------------------------------
def run_policy(
    policy: Policy,
    env: CorridorEnv,
    env_params: EnvParams,
    layouts: Layout,
    key,
    record_paths: bool = False,
) -> tuple[dict, float, float]:
    """Compile (ahead of time) and run :func:`jaxrov.rollout.rollout`. Returns ``(results as
    NumPy, compile seconds, run seconds)``: run time excludes compilation."""
    fn = lambda lay, k: rollout.rollout(policy, env, env_params, lay, k, record_paths)  # noqa: E731
    return rollout.compile_and_run(fn, layouts, key)


def _dwa_rollout(dwa_params, env_params, layouts, key, record_paths):
    c = env_params.config
    return rollout.rollout(
        dwa.dwa_policy(dwa_params, c),
        CorridorEnv(c, pool_size=0),
        env_params,
        layouts,
        key,
        record_paths,
    )


def _random_rollout(env_params, layouts, key, record_paths):
    c = env_params.config
    return rollout.rollout(
        random_policy(c), CorridorEnv(c, pool_size=0), env_params, layouts, key, record_paths
    )


def _sweep_outcomes(settings, env_params, layouts, key):
    """Outcomes ``(S, L)`` of ``S`` stacked DWA settings on ``L`` layouts."""
    run = lambda p: _dwa_rollout(p, env_params, layouts, key, False)["outcome"]  # noqa: E731
    return jax.vmap(run)(settings)


def run_dwa(
    dwa_params: dwa.DWAParams,
    env_params: EnvParams,
    layouts: Layout,
    key,
    record_paths: bool = False,
) -> tuple[dict, float, float]:
    """:func:`run_policy` for a DWA setting (compiled once per candidate count: the setting
    is a traced argument)."""
    return rollout.compile_and_run(
        _dwa_rollout, dwa_params, env_params, layouts, key, record_paths=record_paths
    )


def run_random(
    env_params: EnvParams, layouts: Layout, key, record_paths: bool = False
) -> tuple[dict, float, float]:
    """:func:`run_policy` for the uniform random policy."""
    return rollout.compile_and_run(
        _random_rollout, env_params, layouts, key, record_paths=record_paths
    )


def summarise(
    result: dict, solvable: np.ndarray | None = None, kinematic: np.ndarray | None = None
) -> dict:
    """Outcome shares with Wilson intervals, and statistics of the successful episodes;
    with ``kinematic`` (:func:`jaxrov.oracle.kinematic_solvable`'s mask) also the success
    over the layouts the vehicle's own moves can cross (``success_on_kinematic``)."""
    outcome = np.asarray(result["outcome"])
    n = int(outcome.size)
    codes = {
        "success": task.SUCCESS,
        "collision": task.COLLISION,
        "out_of_area": task.OUT_OF_AREA,
        "timeout": task.TIMEOUT,
    }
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
        # Episodes that crossed a layout the oracle marks blocked: the oracle misses passages
        # narrower than its cells (at 20 obstacles a policy passed 1 mm from an inflated
        # circle through a gap that 0.025 m cells still close). Counted here and left out of
        # success_on_solvable, which stays the share over the layouts the oracle certifies.
        s["success_on_unsolvable"] = int(np.sum(ok & ~solvable))
    if kinematic is not None:
        m, k = int(np.sum(kinematic)), int(np.sum(ok & kinematic))
        s["success_on_kinematic"] = k / m if m else None
        s["ci95"]["success_on_kinematic"] = list(wilson_interval(k, m)) if m else None
    return s


def _oracle_summary(mask: np.ndarray, resolution_m: float, seconds: float) -> dict:
    k, n = int(np.sum(mask)), int(mask.size)
    return {
        "solvable": k / n,
        "ci95": {"solvable": list(wilson_interval(k, n))},
        "resolution_m": resolution_m,
        "seconds": seconds,
    }


# ---- tuned DWA ---------------------------------------------------------------------------
def tune_dwa(
    env: CorridorEnv,
    env_params: EnvParams,
    seed: int,
    num_layouts: int = 256,
    sweep: Sequence[dict] | None = None,
    chunk: int = 64,
) -> tuple[dwa.DWAParams, dict]:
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
    layouts = env.layouts(seed, num_layouts, env_params, start=TUNE_START)
    return _tune_on_layouts(config, env_params, layouts, sweep, seed, chunk)


def _tune_on_layouts(config, env_params, layouts, sweep, seed, chunk):
    """The body of :func:`tune_dwa` on given (tuning) layouts."""
    num_layouts = int(layouts.start_pos_ned.shape[0])
    n = len(sweep)
    singles = [dwa.make_params(config, **s) for s in sweep]  # validates every setting
    key = jax.random.PRNGKey(seed)

    t0 = time.perf_counter()
    out = np.zeros((n, num_layouts), np.int32)
    groups: dict[int, list[int]] = {}
    for i, p in enumerate(singles):
        groups.setdefault(p.num_candidates, []).append(i)
    for members in groups.values():
        size = min(chunk, len(members))
        for i in range(0, len(members), size):
            ids = members[i : i + size]
            ids_padded = ids + [ids[-1]] * (size - len(ids))  # one shape per group
            part = dwa.stack_params([singles[j] for j in ids_padded])
            res, _, _ = rollout.compile_and_run(_sweep_outcomes, part, env_params, layouts, key)
            out[ids] = res[: len(ids)]
    seconds = time.perf_counter() - t0
    succ = np.mean(out == task.SUCCESS, axis=1)
    coll = np.mean(out == task.COLLISION, axis=1)
    order = np.lexsort((coll, -succ))  # best success first, then fewest collisions
    top = [
        {
            "rank": r + 1,
            "success": float(succ[j]),
            "collision": float(coll[j]),
            **singles[j].describe(),
        }
        for r, j in enumerate(order[:5])
    ]
    report = {
        "tuning_layouts": num_layouts,
        "tuning_indices": [TUNE_START, TUNE_START + num_layouts],
        "settings": n,
        "seconds": seconds,
        "best": top[0],
        "top": top,
    }
    return singles[int(order[0])], report


def params_from_description(config: CorridorConfig, d: dict) -> dwa.DWAParams:
    """Rebuild a DWA setting from :meth:`DWAParams.describe` (a cached tuning result)."""
    try:
        return dwa.make_params(
            config,
            alpha=d["alpha"],
            beta=d["beta"],
            gamma=d["gamma"],
            margin_m=d["margin_m"],
            clear_max_m=d["clear_max_m"],
            boundary=d["boundary"],
            headings_rad=[math.radians(a) for a in d["headings_deg"]],
            distances_m=d["distances_m"],
        )
    except (KeyError, TypeError) as e:
        raise ValueError(f"not a DWA setting description ({e!r}): {d}") from e


def save_tuned(path: str, config: CorridorConfig, summary: dict) -> None:
    """Cache a tuning result: the setting, the task it was tuned for, and how."""
    from jaxrov.export import config_to_dict

    with open(path, "w") as f:
        json.dump(
            {
                "params": summary["params"],
                "config": config_to_dict(config),
                "tuning": summary.get("tuning", {}),
            },
            f,
            indent=2,
        )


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
    diff = sorted(
        k for k in set(want) | set(cache["config"]) if want.get(k) != cache["config"].get(k)
    )
    if diff:
        detail = ", ".join(f"{k} {cache['config'].get(k)} vs {want.get(k)}" for k in diff[:4])
        raise ValueError(
            f"it was tuned for another task ({detail}); delete it or pass "
            "another --tuned path to tune again"
        )
    params_from_description(config, cache["params"])  # validates
    return cache["params"]


# ---- the protocol -----------------------------------------------------------------------
@dataclasses.dataclass
class Evaluation:
    """What :func:`evaluate` returns: the JSON report and the raw per-layout results."""

    report: dict
    results: dict  # method -> rollout results (NumPy)
    solvable: np.ndarray | None
    layouts: Layout
    config: CorridorConfig


def evaluate(
    methods: Sequence[str],
    episodes: int = 1000,
    seed: int = 0,
    obstacles: int | None = None,
    policy=None,
    config: CorridorConfig | None = None,
    tune_layouts: int = 256,
    tuned: dict | None = None,
    record_paths: bool = False,
    oracle_resolution_m: float = oracle.DEFAULT_RESOLUTION_M,
    log=print,
    shield_cfg: shield.ShieldConfig | None = None,
    shield_margin_m: float | None = None,
    chunk: int = EVAL_CHUNK,
    kinematic_resolution_m: float = oracle.KINEMATIC_RESOLUTION_M,
    plan_uncertainty_gain: float = PLAN_UNCERTAINTY_GAIN,
) -> Evaluation:
    """Run ``methods`` on layouts ``0 .. episodes - 1`` of ``seed``.

    ``policy``: a loaded :class:`jaxrov.export.NumpyPolicy` (needed for ``ppo``; its task
    configuration is then the evaluation world, with ``obstacles`` overriding the
    density). ``tuned``: a cached setting (a ``DWAParams.describe()`` dict, as
    :func:`load_tuned` returns) to skip the sweep.
    The oracle always runs (it is cheap) so success over solvable layouts is reported;
    ``oracle-kinematic`` (:func:`jaxrov.oracle.kinematic_solvable`, the vehicle's own moves
    in still water, ~0.05 s a layout at 20 obstacles) adds ``kinematic_solvable`` and each
    method's ``success_on_kinematic``.
    ``METHOD+shield`` runs METHOD through :func:`shielded_policy` with ``shield_cfg``
    (default :class:`~jaxrov.shield.ShieldConfig`, the vehicle's) and ``shield_margin_m``
    (default the config's margin); its summary adds :func:`shield_summary`. Rollouts run
    ``chunk`` layouts per compiled call (:func:`run_chunked`). ``ppo+plan`` and
    ``ppo+plan+shield`` run :func:`run_planned` (``plan_uncertainty_gain``) on all layouts at
    once; their summaries add :func:`plan_summary`.
    """
    if not 1 <= episodes <= MAX_EPISODES:
        raise ValueError(
            f"episodes must be in 1..{MAX_EPISODES} (indices from {TUNE_START} "
            f"are the tuning layouts), got {episodes}"
        )
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    if any(m.startswith("ppo") for m in methods) and policy is None:
        raise ValueError("method ppo needs a policy")
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk must be a positive int, got {chunk!r}")
    shield_cfg = shield_cfg if shield_cfg is not None else shield.ShieldConfig()
    if config is None:
        config = policy.config if policy is not None else CorridorConfig()
    if obstacles is not None:
        config = dataclasses.replace(config, n_obstacles=int(obstacles))
    if policy is not None and policy.observation_size != config.observation_size:
        raise ValueError(
            f"the policy takes {policy.observation_size} observations, the "
            f"evaluation world makes {config.observation_size}"
        )
    env = CorridorEnv(config, pool_size=0)  # no reset pool: evaluation resets to layouts
    env_params = env.default_params
    layouts = env.layouts(seed, episodes, env_params)
    key = jax.random.PRNGKey(seed)

    t0 = time.perf_counter()
    solvable = np.concatenate(
        [
            oracle.solvable_layouts(
                config,
                jax.tree_util.tree_map(lambda x: x[lo : lo + chunk], layouts),  # noqa: B023
                oracle_resolution_m,
            )
            for lo in range(0, episodes, chunk)
        ]
    )
    t_oracle = time.perf_counter() - t0
    report = {
        "episodes": int(episodes),
        "seed": int(seed),
        "obstacles": int(config.n_obstacles),
        "methods": {},
        "solvable": float(np.mean(solvable)),
    }
    log(
        f"oracle: {np.mean(solvable):.1%} of {episodes} layouts solvable "
        f"(grid {oracle_resolution_m} m, {t_oracle:.2f} s)"
    )

    kinematic = None
    if "oracle-kinematic" in methods:
        t0 = time.perf_counter()
        kinematic = oracle.kinematic_solvable_layouts(config, layouts, kinematic_resolution_m)
        t_kin = time.perf_counter() - t0
        report["kinematic_solvable"] = float(np.mean(kinematic))
        log(
            f"oracle-kinematic: {np.mean(kinematic):.1%} of {episodes} layouts crossable by "
            f"the vehicle's moves ({kinematic_resolution_m} m cells, {t_kin:.1f} s)"
        )

    results = {}
    tuned_params = None  # dwa-tuned and dwa-tuned+shield share one tuning
    for m in methods:
        if m == "oracle":
            report["methods"]["oracle"] = _oracle_summary(solvable, oracle_resolution_m, t_oracle)
            continue
        if m == "oracle-kinematic":
            report["methods"][m] = _oracle_summary(kinematic, kinematic_resolution_m, t_kin)
            continue
        if m in PLANNED:
            t0 = time.perf_counter()
            sh = shield_cfg if m.endswith(SHIELD_SUFFIX) else None
            res, filters = run_planned(policy, config, env_params, layouts, key,
                                       uncertainty_gain=plan_uncertainty_gain, shield_cfg=sh,
                                       shield_margin_m=shield_margin_m)  # fmt: skip
            t_run = time.perf_counter() - t0
            results[m] = res
            summary = summarise(res, solvable, kinematic)
            if sh is not None:
                _add_shield_summary(summary, res, shield_cfg, shield_margin_m)
            plan = plan_summary(filters, plan_uncertainty_gain)
            summary["ci95"].update(plan.pop("ci95"))
            summary.update(plan, seconds=t_run, compile_seconds=0.0)
            summary["policy_info"] = policy.meta.get("info", {})
            report["methods"][m] = summary
            log(f"{m}: success {summary['success']:.1%}, {t_run:.1f} s for {episodes} layouts")
            continue
        extra = {}
        base, shielded = m.removesuffix(SHIELD_SUFFIX), m.endswith(SHIELD_SUFFIX)
        if base == "ppo":
            extra["policy_info"] = policy.meta.get("info", {})
            extra["policy_shield"] = policy.meta.get("shield")
            pol = ppo_policy(policy.jax_logits_fn())
        elif base == "random":
            pol = random_policy(config) if shielded else None
        else:
            if base == "dwa":
                p = dwa.paper_params(config)
            elif tuned_params is not None:
                p = tuned_params
                extra["tuning"] = {"shared_with": "dwa-tuned"}
            elif tuned is None:
                log(
                    f"dwa-tuned: sweeping {len(dwa.default_sweep(config))} settings on "
                    f"{tune_layouts} tuning layouts ..."
                )
                p, tune_report = tune_dwa(env, env_params, seed, tune_layouts)
                extra["tuning"] = tune_report
                log(f"dwa-tuned: best {tune_report['best']} ({tune_report['seconds']:.1f} s)")
            else:
                p = params_from_description(config, tuned)
                extra["tuning"] = {"cached": True}
            if base == "dwa-tuned":
                tuned_params = p
            extra["params"] = p.describe()
            pol = dwa.dwa_policy(p, config) if shielded else None
        run_env = env
        if shielded:
            run_env, view = shield_env(config, shield_cfg, env_params)
            pol = shielded_policy(pol, config, shield_cfg, shield_margin_m, view)
        if pol is not None:
            fn = _policy_rollout_fn(pol, run_env, env_params, record_paths)
            run = lambda lay, k: rollout.compile_and_run(fn, lay, k)  # noqa: E731, B023
        elif base == "random":
            run = lambda lay, k: run_random(env_params, lay, k, record_paths)  # noqa: E731
        else:
            run = lambda lay, k: run_dwa(p, env_params, lay, k, record_paths)  # noqa: E731, B023
        res, t_compile, t_run = run_chunked(run, layouts, key, chunk)
        results[m] = res
        summary = summarise(res, solvable, kinematic)
        if shielded:
            _add_shield_summary(summary, res, shield_cfg, shield_margin_m)
        summary.update(extra)
        summary["seconds"] = t_run
        summary["compile_seconds"] = t_compile
        report["methods"][m] = summary
        log(
            f"{m}: success {summary['success']:.1%}, run {t_run:.2f} s for {episodes} layouts "
            f"(compile {t_compile:.1f} s)"
        )
    return Evaluation(report, results, solvable, layouts, config)


def _policy_rollout_fn(pol, env, env_params, record_paths):
    """One rollout function per method, built once, so that every chunk of
    :func:`run_chunked` hits :func:`jaxrov.rollout.compile_and_run`'s cache."""
    return lambda lay, k: rollout.rollout(pol, env, env_params, lay, k, record_paths)


# ---- robustness sweeps (issue 12) ------------------------------------------------------
#: Ceilings of a sweep (not fair baselines): the same controllers with the TRUE pose under
#: the same disturbances (outcomes, layouts and error sequences unchanged).
CEILING_METHODS = ("ppo-truth", "dwa-tuned-truth")
SWEEP_METHODS = tuple(m for m in METHODS if m not in ORACLES) + CEILING_METHODS
LABELS.update({"ppo-truth": "PPO, true pose", "dwa-tuned-truth": "DWA (tuned), true pose"})
#: Estimators an evaluation sweep can fit (every method decides from the same estimate).
ESTIMATORS = ("kalman", "passthrough")
SWEEP_KEYS = ("success", "collision", "out_of_area", "timeout", "success_on_solvable")


def parse_sweep(text: str) -> tuple[str, list[float]]:
    """``"NAME=v1,v2,..."`` -> ``(NAME, [v1, v2, ...])``, NAME a disturbance parameter or a
    :data:`jaxrov.disturbance.SWEEP_ALIASES` name; every value is checked (``ValueError``)."""
    name, sep, values = text.partition("=")
    name = name.strip()
    if not sep or not name or not values.strip():
        raise ValueError(f"--sweep {text!r}: expected NAME=v1,v2,... (e.g. current_max_mps=0,0.2)")
    try:
        vals = [float(v) for v in values.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--sweep {text!r}: the values must be numbers") from None
    if name in ("obstacles", "n_obstacles", "obstacle_count"):
        raise ValueError(f"--sweep {name}: use --obstacles 5,10,... for the obstacle count")
    for v in vals:  # each value through the disturbance model's own checks
        D.sweep_value(D.DisturbanceParams(), name, v)
    if len(set(vals)) != len(vals):
        raise ValueError(f"--sweep {text!r}: repeated values")
    return name, vals


def sweep_conditions(
    base: D.DisturbanceParams, obstacles: Sequence[int], sweeps: Sequence[tuple[str, list]]
) -> list[tuple[dict, D.DisturbanceParams]]:
    """The cartesian product ``obstacles x sweep axes``: ``[(labels, params), ...]`` with
    ``labels = {"obstacles": K, name: value, ...}``; every condition starts from ``base``."""
    names = [n for n, _ in sweeps]
    if len(set(names)) != len(names):
        raise ValueError(f"--sweep: an axis is given twice ({names})")
    out = []
    for combo in itertools.product(list(obstacles), *[v for _, v in sweeps]):
        k, values = int(combo[0]), combo[1:]
        p = D.replace(base, obstacle_count=(k, k))
        labels = {"obstacles": k}
        for name, v in zip(names, values, strict=True):
            p = D.sweep_value(p, name, v)
            labels[name] = float(v)
        out.append((labels, p))
    return out


def _concat(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *trees)


def _slice_result(res: dict, i: int, n: int) -> dict:
    return jax.tree_util.tree_map(lambda v: v[i * n : (i + 1) * n], res)


def _condition_summary(
    res: dict, solvable: np.ndarray, kinematic: np.ndarray | None = None
) -> tuple[dict, int]:
    """A sweep condition's summary of one method, and its ``success_on_unsolvable``."""
    s = summarise(res, solvable, kinematic)
    keys = SWEEP_KEYS + (("success_on_kinematic",) if kinematic is not None else ())
    out = {k: s[k] for k in keys}
    out["ci95"] = {k: s["ci95"][k] for k in keys}
    out["counts"] = s["counts"]
    return out, s["success_on_unsolvable"]


def sweep_estimator(estimator: str, policy=None) -> tuple[E.EstimatorParams | None, str]:
    """``(params or None, source)``: the filter every method of a sweep decides through.

    ``kalman``: the estimator the policy was trained to observe through when its file
    records one (meta ``"estimator"``, as the vehicle's ``deploy.run --estimator auto``
    flies it), else :class:`~jaxrov.estimator.EstimatorParams`' defaults; ``passthrough``:
    None (the raw fix)."""
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    if estimator == "passthrough":
        return None, "passthrough"
    recorded = E.from_policy_meta(getattr(policy, "meta", None))
    if recorded is not None:
        return recorded, "policy"
    return E.EstimatorParams(), "defaults"


def _estimator_label(report: dict) -> str:
    """`` (the policy's, fix sigma 1.0 m at the start)`` for a sweep report's table."""
    src, p = report.get("estimator_source"), report.get("estimator_params")
    if not p:
        return ""
    whose = "the policy's" if src == "policy" else "defaults"
    return f" ({whose}, fix sigma {p['fix_std_m']:g} m at the start)"


def evaluate_sweep(
    methods: Sequence[str],
    episodes: int = 1000,
    seed: int = 0,
    obstacles: Sequence[int] | None = None,
    sweeps: Sequence[tuple[str, list]] = (),
    policy=None,
    config: CorridorConfig | None = None,
    estimator: str = "kalman",
    tune_layouts: int = 256,
    tuned: dict | None = None,
    oracle_resolution_m: float = oracle.DEFAULT_RESOLUTION_M,
    log=print,
    shield_cfg: shield.ShieldConfig | None = None,
    shield_margin_m: float | None = None,
    kinematic_resolution_m: float = oracle.KINEMATIC_RESOLUTION_M,
    plan_uncertainty_gain: float = PLAN_UNCERTAINTY_GAIN,
) -> dict:
    """A robustness sweep: every method on layouts ``0 .. episodes - 1`` of ``seed`` under
    each condition of ``obstacles x sweeps`` (:func:`sweep_conditions`).

    One world for all: ``config.n_obstacles`` becomes the pad ``max(obstacles)``; the base
    disturbances are the config's knobs (:func:`jaxrov.disturbance.from_config`); every method
    decides from the same ``estimator`` estimate (``kalman``: the policy file's recorded
    filter, else :class:`EstimatorParams` defaults, :func:`sweep_estimator`; ``passthrough``:
    the raw fix), on identical layouts and identical error
    sequences (drawn from the layout keys and the rollout key, never from the method). All
    conditions run as one batch through one compiled rollout per method. ``dwa-tuned`` is
    tuned once, on tuning layouts spread evenly over the conditions. The ceilings
    (:data:`CEILING_METHODS`) decide from the true pose. ``METHOD+shield`` runs METHOD through
    :func:`shielded_policy` planning from the same estimate, its margin grown by the
    estimate's sigma (``shield_cfg``, default :class:`~jaxrov.shield.ShieldConfig`;
    ``shield_margin_m`` the base margin); its summaries add :func:`shield_summary`.
    ``ppo+plan`` (:func:`run_planned`, ``plan_uncertainty_gain``) plans from the same
    estimate and drift estimate; its summaries add :func:`plan_summary` (a search in Python:
    far slower than the rest). Returns the JSON report (``episodes``, ``seed``,
    ``conditions``, ...). With ``oracle-kinematic``
    each condition adds ``kinematic_solvable`` (crossable by the vehicle's own moves in
    still water from the true start: the ceiling of a calm condition, a reference under
    currents) and each method ``success_on_kinematic``."""
    if not 1 <= episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be in 1..{MAX_EPISODES}, got {episodes}")
    unknown = [m for m in methods if m not in SWEEP_METHODS + ORACLES]
    if unknown:
        raise ValueError(
            f"unknown sweep method(s) {unknown}; choose from {', '.join(SWEEP_METHODS + ORACLES)}"
        )
    if any(m.startswith("ppo") for m in methods) and policy is None:
        raise ValueError("methods ppo / ppo-truth need a policy")
    if config is None:
        config = policy.config if policy is not None else CorridorConfig()
    if policy is not None and policy.observation_size != config.observation_size:
        raise ValueError(
            f"the policy takes {policy.observation_size} observations, the "
            f"evaluation world makes {config.observation_size}"
        )
    obstacles = [config.n_obstacles] if not obstacles else [int(k) for k in obstacles]
    if min(obstacles) < 0:
        raise ValueError(f"obstacle counts must be >= 0, got {obstacles}")
    base = D.from_config(config)
    pad = dataclasses.replace(
        config,
        n_obstacles=max(obstacles),
        position_noise_std_m=0.0,
        heading_noise_std_rad=0.0,
        current_max_mps=0.0,
    )
    conds = sweep_conditions(base, obstacles, sweeps)
    env = CorridorEnv(pad, pool_size=0)
    est, est_source = sweep_estimator(estimator, policy)
    all_params = [env.with_disturbance(env.default_params, p, est) for _, p in conds]
    params0 = all_params[0]
    n_c = len(conds)
    log(f"sweep: {n_c} condition(s) x {episodes} layouts, estimator {estimator}")

    t0 = time.perf_counter()
    layouts = [env.layouts(seed, episodes, p) for p in all_params]
    with_kin = "oracle-kinematic" in methods
    solvable, kinematic, cache = [], [], {}
    for lay in layouts:
        h = hash(
            np.asarray(lay.obstacles_ned).tobytes()
            + np.asarray(lay.obstacle_radii_m).tobytes()
            + np.asarray(lay.start_pos_ned).tobytes()
            + np.asarray(lay.start_heading_rad).tobytes()
        )
        if h not in cache:  # conditions that differ only in disturbances share the layouts
            cache[h] = (
                oracle.solvable_layouts(pad, lay, oracle_resolution_m),
                oracle.kinematic_solvable_layouts(pad, lay, kinematic_resolution_m)
                if with_kin
                else None,
            )
        solvable.append(cache[h][0])
        kinematic.append(cache[h][1])
    log(
        f"layouts and oracle{' (and the kinematic oracle)' if with_kin else ''}: "
        f"{time.perf_counter() - t0:.1f} s"
    )
    batch = _concat(layouts)
    key = jax.random.PRNGKey(seed)

    report = {
        "episodes": int(episodes),
        "seed": int(seed),
        "estimator": estimator,
        "estimator_source": est_source,
        "estimator_params": None if est is None else E.params_to_dict(est),
        "obstacles": obstacles,
        "sweeps": {name: list(v) for name, v in sweeps},
        "base_disturbance": D.as_dict(base),
        "methods": list(methods),
        "conditions": [],
        "timing": {},
    }
    tuned_p = None
    if any(m.startswith("dwa-tuned") for m in methods):
        if tuned is not None:
            tuned_p = params_from_description(pad, tuned)
            report["tuning"] = {"cached": True, "params": tuned_p.describe()}
        else:
            per = max(1, tune_layouts // n_c)
            tl = _concat([env.layouts(seed, per, p, start=TUNE_START) for p in all_params])
            log(
                f"dwa-tuned: sweeping {len(dwa.default_sweep(pad))} settings on {per} x {n_c} "
                "tuning layouts ..."
            )
            tuned_p, rep = _tune_on_layouts(pad, params0, tl, dwa.default_sweep(pad), seed, 64)
            rep["tuning_indices"] = [TUNE_START, TUNE_START + per]
            rep["tuning_layouts"] = per * n_c
            report["tuning"] = {**rep, "params": tuned_p.describe()}
            log(f"dwa-tuned: best {rep['best']} ({rep['seconds']:.1f} s)")

    shield_cfg = shield_cfg if shield_cfg is not None else shield.ShieldConfig()
    results, planned = {}, {}
    for m in methods:
        if m in ORACLES:
            continue
        t0 = time.perf_counter()
        if m in PLANNED:  # one filter per episode, from the same estimate as the others
            res, filters = run_planned(
                policy, pad, params0, batch, key, uncertainty_gain=plan_uncertainty_gain,
                shield_cfg=shield_cfg if m.endswith(SHIELD_SUFFIX) else None,
                shield_margin_m=shield_margin_m,
            )  # fmt: skip
            t_c, t_r = 0.0, time.perf_counter() - t0
            planned[m] = filters
        elif m.endswith(SHIELD_SUFFIX):  # the method from the estimate, through the shield
            base = m.removesuffix(SHIELD_SUFFIX)
            if base == "ppo":
                pol = ppo_policy(policy.jax_logits_fn())
            elif base == "random":
                pol = random_policy(pad)
            else:
                pol = dwa.dwa_policy(dwa.paper_params(pad) if base == "dwa" else tuned_p, pad)
            senv, view = shield_env(pad, shield_cfg, params0)
            pol = shielded_policy(pol, pad, shield_cfg, shield_margin_m, view)
            res, t_c, t_r = run_policy(pol, senv, params0, batch, key)
        elif m in ("ppo", "ppo-truth"):
            p = params0.replace(observe_truth=(m == "ppo-truth"))
            res, t_c, t_r = run_policy(ppo_policy(policy.jax_logits_fn()), env, p, batch, key)
        elif m == "random":
            res, t_c, t_r = run_random(params0, batch, key)
        elif m == "dwa":
            res, t_c, t_r = run_dwa(dwa.paper_params(pad), params0, batch, key)
        else:
            res, t_c, t_r = rollout.compile_and_run(
                _dwa_truth_rollout if m == "dwa-tuned-truth" else _dwa_rollout,
                tuned_p,
                params0,
                batch,
                key,
                record_paths=False,
            )
        results[m] = res
        report["timing"][m] = {"compile_s": t_c, "run_s": t_r}
        log(f"{m}: {n_c * episodes} episodes in {t_r:.1f} s (compile {t_c:.1f} s)")
    for i, (labels, _) in enumerate(conds):
        c = {**labels, "solvable": float(np.mean(solvable[i])), "methods": {}}
        if with_kin:
            c["kinematic_solvable"] = float(np.mean(kinematic[i]))
        for m, res in results.items():
            part = _slice_result(res, i, episodes)
            c["methods"][m], crossed = _condition_summary(part, solvable[i], kinematic[i])
            if m.endswith(SHIELD_SUFFIX):
                _add_shield_summary(c["methods"][m], part, shield_cfg, shield_margin_m)
            if m in planned:
                part_f = planned[m][i * episodes : (i + 1) * episodes]
                plan = plan_summary(part_f, plan_uncertainty_gain)
                c["methods"][m]["ci95"].update(plan.pop("ci95"))
                c["methods"][m].update(plan)
            if crossed:
                log(
                    f"{m} at {labels}: {crossed} crossing(s) of layouts the oracle marks "
                    "blocked (a passage narrower than its cells), counted as "
                    "success_on_unsolvable"
                )
        report["conditions"].append(c)
    return report


def _dwa_truth_rollout(dwa_params, env_params, layouts, key, record_paths):
    c = env_params.config
    return rollout.rollout(
        dwa.dwa_policy(dwa_params, c, truth=True),
        CorridorEnv(c, pool_size=0),
        env_params,
        layouts,
        key,
        record_paths,
    )


def sweep_table(report: dict) -> str:
    """The sweep as a markdown table: success % [95 % interval] per condition and method."""
    methods = [m for m in report["methods"] if m not in ORACLES]
    axes = ["obstacles", *report["sweeps"]]
    kin = "kinematic_solvable" in report["conditions"][0] if report["conditions"] else False
    shares = ["solvable %"] + (["crossable % (vehicle's moves)"] if kin else [])
    head = "| " + " | ".join(axes + shares + [LABELS[m] for m in methods])
    lines = [
        f"Success % [95 % Wilson] over {report['episodes']} layouts per condition (seed "
        f"{report['seed']}, estimator {report['estimator']}"
        f"{_estimator_label(report)}); after the slash: "
        "success % on solvable layouts.",
        "",
        head + " |",
        "|" + "---|" * (len(axes) + len(shares) + len(methods)),
    ]
    for c in report["conditions"]:
        cells = [str(c[a]) for a in axes] + [f"{100 * c['solvable']:.1f}"]
        if kin:
            cells.append(f"{100 * c['kinematic_solvable']:.1f}")
        for m in methods:
            s = c["methods"][m]
            lo, hi = s["ci95"]["success"]
            sol = s["success_on_solvable"]
            cells.append(
                f"{100 * s['success']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"
                + ("" if sol is None else f" / {100 * sol:.1f}")
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---- presentation ---------------------------------------------------------------------
def _pct(s: dict, name: str) -> str:
    lo, hi = s["ci95"][name]
    return f"{100 * s[name]:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def markdown_table(report: dict) -> str:
    """The paper's table layout, our figures with 95 % intervals, the paper's beside them."""
    n = report["episodes"]
    lines = [
        f"Over {n} identical layouts (seed {report['seed']}, "
        f"{report['obstacles']} obstacles); percent with 95 % Wilson intervals.",
        "",
        "| Method | Success % | Collisions % | Out-of-area % | Timeout % "
        "| Success % on solvable | Paper (100 ep., 10 obst.) S / C / O |",
        "|---|---|---|---|---|---|---|",
    ]
    for m, s in report["methods"].items():
        if m in ORACLES:
            continue
        paper = " / ".join(str(v) for v in PAPER_TABLE[m]) if m in PAPER_TABLE else "-"
        solv = _pct(s, "success_on_solvable") if s.get("success_on_solvable") is not None else "-"
        lines.append(
            f"| {LABELS[m]} | {_pct(s, 'success')} | {_pct(s, 'collision')} | "
            f"{_pct(s, 'out_of_area')} | {_pct(s, 'timeout')} | {solv} | {paper} |"
        )
    lines += [
        "",
        f"Solvable layouts (oracle): {100 * report['solvable']:.1f} %"
        + (
            f"; crossable by the vehicle's moves (oracle-kinematic): "
            f"{100 * report['kinematic_solvable']:.1f} %"
            if "kinematic_solvable" in report
            else ""
        ),
        "",
        "| Method | Path length (m) | Steps | Min. clearance (m) | Run time (s) |",
        "|---|---|---|---|---|",
    ]
    f = lambda v, fmt: "-" if v is None else format(v, fmt)  # noqa: E731
    for m, s in report["methods"].items():
        if m in ORACLES:
            lines.append(f"| {LABELS[m]} | - | - | - | {s['seconds']:.2f} |")
            continue
        lines.append(
            f"| {LABELS[m]} | {f(s['success_path_length_m'], '.2f')} | "
            f"{f(s['success_steps'], '.1f')} | {f(s['success_min_clearance_m'], '.2f')} | "
            f"{s['seconds']:.2f} |"
        )
    planned = {m: s for m, s in report["methods"].items() if "override_rate" in s}
    if planned:
        lines += ["", "| Method | Overrides % of decisions | No plan % of decisions | Searches "
                  "per decision | Margin |", "|---|---|---|---|---|"]  # fmt: skip
        for m, s in planned.items():
            lines.append(
                f"| {LABELS[m]} | {_pct(s, 'override_rate')} | {_pct(s, 'uncertified_rate')} "
                f"| {s['searches_per_decision']:.2f} | {s['margin_m']} m + "
                f"{s.get('uncertainty_gain', 0.0):g} sigma |"
            )
    shielded = {m: s for m, s in report["methods"].items() if "intervention_rate" in s}
    if shielded:
        lines += ["", "| Method | Interventions % of decisions | No safe action % | Shield |",
                  "|---|---|---|---|"]  # fmt: skip
        for m, s in shielded.items():
            c = s["shield"]
            lines.append(
                f"| {LABELS[m]} | {_pct(s, 'intervention_rate')} | "
                f"{_pct(s, 'no_safe_action_rate')} | k={c['lookahead_steps']}, margin "
                f"{s['shield_margin_m']} m |"
            )
    lines.append("")
    lines.append(
        "Path length, steps and clearance: means over successful episodes; clearance "
        "of the safety disc at the decision points. Run time: the jitted rollouts over "
        f"all {n} layouts (in chunks of --chunk layouts), compilation excluded"
        + ("; PPO + viability filter: its host loop (a search in NumPy)." if planned else ".")
    )
    return "\n".join(lines)


if __name__ == "__main__":  # python -m jaxrov.eval: the evaluation command, jaxrov.cli.eval
    import runpy

    runpy.run_module("jaxrov.cli.eval", run_name="__main__", alter_sys=True)
