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
   stream, so with disturbances on (the config's noise knobs are disturbances too) the
   noise draws are common to all methods.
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
from jaxrov import methods as M
from jaxrov import sonar as S
from jaxrov.env import CorridorEnv, EnvParams, Layout
from jaxrov.methods import (  # noqa: F401 (the runners live in jaxrov.methods; kept here too)
    EVAL_CHUNK,
    PLAN_UNCERTAINTY_GAIN,
    SHIELD_SUFFIX,
    Policy,
    ppo_policy,
    random_policy,
    run_chunked,
    run_dwa,
    run_planned,
    run_policy,
    run_random,
    shield_env,
    shielded_policy,
)
from jaxrov.task import CorridorConfig

#: Every method of a plain evaluation, and of a sweep (where the ceilings ``-truth`` exist
#: too), with their table labels: from the registry (:mod:`jaxrov.methods`).
METHODS = M.names()
SWEEP_ALL = M.names(sweep=True)
#: The oracles: shares of the layouts, not controllers (no rollout, no outcome table row).
ORACLES = tuple(m for m in METHODS if M.parse(m).oracle)
#: Ceilings of a sweep (not fair baselines): the same controllers with the TRUE pose under
#: the same disturbances (outcomes, layouts and error sequences unchanged).
CEILING_METHODS = tuple(m for m in SWEEP_ALL if M.parse(m).truth)
SWEEP_METHODS = tuple(m for m in SWEEP_ALL if not M.parse(m).oracle)
LABELS = {m: M.label(m) for m in SWEEP_ALL}
OUTCOMES = ("success", "collision", "out_of_area", "timeout")
#: The paper's table (100 episodes, 10 obstacles), percent: success, collisions, out of area.
PAPER_TABLE = {"dwa": (8, 76, 16), "ppo": (55, 17, 28)}
#: Tuning layouts are indices TUNE_START.. of the evaluation seed: never evaluated on.
TUNE_START = 1_000_000
MAX_EPISODES = TUNE_START
Z95 = 1.959963984540054  # standard normal quantile at 0.975
#: Evaluation seeds below ``TEST_SEED_START`` are for design and tuning (every choice of the
#: presets, the costmap, the filter's start and the cue check was scored on seed 0); seeds
#: from it on are the test seeds that reports are made on, never looked at while designing.
#: Every report records which kind it used (``seed_kind``).
TEST_SEED_START = 1000


def seed_kind(seed: int) -> str:
    """``"design"`` or ``"test"`` (:data:`TEST_SEED_START`)."""
    return "test" if int(seed) >= TEST_SEED_START else "design"


def tuning_seed(seed: int) -> int:
    """The seed whose tuning layouts tune ``dwa-tuned`` for an evaluation on ``seed``: the
    seed itself for a design seed, design seed 0 for a test seed (a test seed's layouts, even
    its tuning indices, are never used to choose anything)."""
    return int(seed) if seed_kind(seed) == "design" else 0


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
def _sweep_outcomes(settings, env_params, layouts, key, path=False):
    """Outcomes ``(S, L)`` of ``S`` stacked DWA settings on ``L`` layouts (``path``:
    ``dwa-path``'s goal term)."""
    run = lambda p: M.dwa_rollout(p, env_params, layouts, key, False, path)["outcome"]  # noqa: E731
    return jax.vmap(run)(settings)


def tune_dwa(
    env: CorridorEnv,
    env_params: EnvParams,
    seed: int,
    num_layouts: int = 256,
    sweep: Sequence[dict] | None = None,
    chunk: int = 64,
    path: bool = False,
) -> tuple[dwa.DWAParams, dict]:
    """Pick the best DWA setting on tuning layouts (indices ``TUNE_START ..`` of
    :func:`tuning_seed` of ``seed``: ``seed`` itself, or design seed 0 for a test seed).

    ``sweep``: keyword dicts of :func:`jaxrov.dwa.make_params` (default
    :func:`jaxrov.dwa.default_sweep`). Settings x layouts run vmapped, ``chunk`` settings
    per compiled call; settings are grouped by candidate count, so a 7-candidate setting
    never pays for padding to 21. Returns the best setting (most successes, then fewest
    collisions) and a report (the top five settings with their tuning scores, timing).
    ``path``: tune ``dwa-path`` (its goal term the cost-to-go; default sweep
    :func:`jaxrov.dwa.path_sweep`).
    """
    config = env_params.config
    if sweep is None:
        sweep = dwa.path_sweep(config) if path else dwa.default_sweep(config)
    sweep = list(sweep)
    if not sweep:
        raise ValueError("the DWA sweep is empty")
    seed = tuning_seed(seed)
    layouts = env.layouts(seed, num_layouts, env_params, start=TUNE_START)
    return _tune_on_layouts(config, env_params, layouts, sweep, seed, chunk, path)


def _tune_on_layouts(config, env_params, layouts, sweep, seed, chunk, path=False):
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
            res, _, _ = rollout.compile_and_run(
                _sweep_outcomes, part, env_params, layouts, key, path=path
            )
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
        "tuning_seed": int(seed),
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
def _specs(methods: Sequence[str], allowed: Sequence[str], policy) -> list[M.Spec]:
    """The methods parsed by the registry, checked against ``allowed`` and the policy."""
    unknown = [m for m in methods if m not in allowed]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from {', '.join(allowed)}")
    specs = [M.parse(m) for m in methods]
    needy = [s.name for s in specs if s.needs_policy]
    if needy and policy is None:
        raise ValueError(f"method {needy[0]} needs a policy (so do: {', '.join(needy)})")
    return specs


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
    specs = _specs(methods, M.names(), policy)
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
    # The paper's table: its planners know the whole map (the paper's DWA, a stronger
    # baseline than the policy's local grid); the sweeps' map-free track gives them the
    # sensed map only (evaluate_sweep), the same information as the policy.
    track = M.track(config)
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
        "seed_kind": seed_kind(seed),
        "track": track,
        "planners_map": "the whole map",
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

    run = M.Run(config, env, env_params, layouts, key, policy=policy, shield_cfg=shield_cfg,
                shield_margin_m=shield_margin_m, plan_uncertainty_gain=plan_uncertainty_gain,
                chunk=chunk, record_paths=record_paths)  # fmt: skip
    results = {}
    tuning = None  # dwa-tuned and dwa-tuned+shield share one tuning
    for spec in specs:
        m = spec.name
        if m == "oracle":
            report["methods"]["oracle"] = _oracle_summary(solvable, oracle_resolution_m, t_oracle)
            continue
        if m == "oracle-kinematic":
            report["methods"][m] = _oracle_summary(kinematic, kinematic_resolution_m, t_kin)
            continue
        extra = {}
        if spec.needs_policy:
            extra["policy_info"] = policy.meta.get("info", {})
            if not spec.plan:
                extra["policy_shield"] = policy.meta.get("shield")
        if spec.needs_tuning:
            if run.tuned is not None:
                extra["tuning"] = {"shared_with": "dwa-tuned"}
            elif tuned is None:
                log(
                    f"dwa-tuned: sweeping {len(dwa.default_sweep(config))} settings on "
                    f"{tune_layouts} tuning layouts ..."
                )
                run.tuned, tuning = tune_dwa(env, env_params, seed, tune_layouts)
                extra["tuning"] = tuning
                log(f"dwa-tuned: best {tuning['best']} ({tuning['seconds']:.1f} s)")
            else:
                run.tuned = params_from_description(config, tuned)
                extra["tuning"] = {"cached": True}
            extra["params"] = run.tuned.describe()
        elif spec.needs_path_tuning:
            if run.tuned_path is not None:
                extra["tuning"] = {"shared_with": "dwa-path"}
            else:
                log(f"dwa-path: sweeping {len(dwa.path_sweep(config))} settings ...")
                run.tuned_path, extra["tuning"] = tune_dwa(
                    env, env_params, seed, tune_layouts, path=True
                )
            extra["params"] = run.tuned_path.describe()
        elif spec.base.name == "dwa":
            extra["params"] = dwa.paper_params(config).describe()
        res, t_compile, t_run, filters = M.run(spec, run)
        results[m] = res
        summary = summarise(res, solvable, kinematic)
        if spec.shield:
            _add_shield_summary(summary, res, shield_cfg, shield_margin_m)
        if filters is not None:
            plan = plan_summary(filters, plan_uncertainty_gain)
            summary["ci95"].update(plan.pop("ci95"))
            summary.update(plan)
        summary.update(extra)
        summary["seconds"] = t_run
        summary["compile_seconds"] = t_compile
        report["methods"][m] = summary
        log(
            f"{m}: success {summary['success']:.1%}, run {t_run:.2f} s for {episodes} layouts "
            f"(compile {t_compile:.1f} s)"
        )
    return Evaluation(report, results, solvable, layouts, config)


# ---- robustness sweeps (issue 12) ------------------------------------------------------
#: Estimators an evaluation sweep can fit (every method decides from the same estimate).
ESTIMATORS = ("kalman", "passthrough")
SWEEP_KEYS = ("success", "collision", "out_of_area", "timeout", "success_on_solvable")


#: The sweep axis of the named harbours (:data:`jaxrov.disturbance.HARBOURS`).
HARBOUR_AXIS = "harbour"


def parse_sweep(text: str) -> tuple[str, list]:
    """``"NAME=v1,v2,..."`` -> ``(NAME, [v1, v2, ...])``, NAME a disturbance parameter or a
    :data:`jaxrov.disturbance.SWEEP_ALIASES` name (numbers), or ``harbour`` (names of
    :data:`jaxrov.disturbance.HARBOURS`); every value is checked (``ValueError``)."""
    name, sep, values = text.partition("=")
    name = name.strip()
    if not sep or not name or not values.strip():
        raise ValueError(f"--sweep {text!r}: expected NAME=v1,v2,... (e.g. current_max_mps=0,0.2)")
    if name == HARBOUR_AXIS:
        names = [v.strip() for v in values.split(",") if v.strip()]
        bad = [v for v in names if v not in D.HARBOURS]
        if bad:
            raise ValueError(f"--sweep {text!r}: unknown harbour(s) {bad}; known: "
                             + ", ".join(D.HARBOURS))  # fmt: skip
        if len(set(names)) != len(names):
            raise ValueError(f"--sweep {text!r}: repeated values")
        return name, names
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


def _harbour_sonar(config, labels: dict, harbour: str | None):
    """The sonar conditions of a condition's harbour (:data:`jaxrov.sonar.HARBOUR_SONAR`;
    None without a sonar, or without a harbour: the model's defaults, the typical water)."""
    h = labels.get(HARBOUR_AXIS, harbour)
    if config.sonar is None or h is None:
        return None
    return jax.tree_util.tree_map(jnp.float32, S.HARBOUR_SONAR[h])


def _sonar_report(config, conds, harbour) -> dict:
    g = config.sonar
    return {
        "range_m": g.range_m,
        "sector_deg": config.sonar_sector_deg,
        "step_grad": g.step_grad,
        "pings_per_decision": g.pings,
        "map_resolution_m": g.resolution_m,
        "conditions": [
            {
                **labels,
                **{
                    k: round(float(v), 6)
                    for k, v in (_harbour_sonar(config, labels, harbour) or S.SonarParams())
                    ._asdict()
                    .items()
                },
            }
            for labels, _ in conds
        ],
    }


def sweep_conditions(
    base: D.DisturbanceParams, obstacles: Sequence[int], sweeps: Sequence[tuple[str, list]]
) -> list[tuple[dict, D.DisturbanceParams]]:
    """The cartesian product ``obstacles x sweep axes``: ``[(labels, params), ...]`` with
    ``labels = {"obstacles": K, name: value, ...}``; every condition starts from ``base``.
    A ``harbour`` axis sets the whole harbour first; the single-knob axes then change it."""
    names = [n for n, _ in sweeps]
    if len(set(names)) != len(names):
        raise ValueError(f"--sweep: an axis is given twice ({names})")
    out = []
    for combo in itertools.product(list(obstacles), *[v for _, v in sweeps]):
        k, values = int(combo[0]), combo[1:]
        p = D.replace(base, obstacle_count=(k, k))
        labels = {"obstacles": k}
        pairs = sorted(zip(names, values, strict=True), key=lambda nv: nv[0] != HARBOUR_AXIS)
        for name, v in pairs:
            p = D.harbour(v, p) if name == HARBOUR_AXIS else D.sweep_value(p, name, v)
        for name, v in zip(names, values, strict=True):
            labels[name] = v if name == HARBOUR_AXIS else float(v)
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


def _guidance_label(report: dict) -> str:
    """``"; every method flies with course keeping"`` for such a report, else empty."""
    return (
        "; every method flies with course keeping"
        if report.get("guidance") == "course keeping"
        else ""
    )


def _seed_label(report: dict) -> str:
    """`` (a test seed)`` for a table's caption."""
    kind = report.get("seed_kind")
    return f" (a {kind} seed)" if kind else ""


def _harbour_label(report: dict) -> str:
    """``, harbour rough`` for a sweep table's caption."""
    name = report.get("harbour")
    return f", harbour {name}" if name else ""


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
    harbour: str | None = None,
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
    specs = _specs(methods, M.names(sweep=True), policy)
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
    if harbour is not None:
        if config.noise_knobs():
            raise ValueError(
                f"harbour {harbour!r} sets every disturbance: drop the config's noise knobs "
                f"{config.noise_knobs()}, or sweep them on top (--sweep NAME=...)"
            )
        base = D.harbour(harbour, base)
    pad = dataclasses.replace(config.without_noise_knobs(), n_obstacles=max(obstacles))
    conds = sweep_conditions(base, obstacles, sweeps)
    env = CorridorEnv(pad, pool_size=0)
    est, est_source = sweep_estimator(estimator, policy)
    track = M.track(pad)
    all_params = [
        env.with_disturbance(env.default_params, p, est).replace(
            sensed_map=track == "map-free", sonar=_harbour_sonar(pad, labels, harbour)
        )
        for labels, p in conds
    ]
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
        "seed_kind": seed_kind(seed),
        "track": track,
        "planners_map": {
            "known-map": "the whole map",
            "map-free": "what the grid has sensed",
            "sonar": "the map the sonar built (its blocked cells nearest the estimate)",
        }[track],
        "sonar": None if pad.sonar is None else _sonar_report(pad, conds, harbour),
        # how every method's actions are flown: heading changes (the paper's), or course
        # changes the vehicle crabs to make good against its drift estimate
        "guidance": "course keeping" if pad.course_keeping else "heading",
        "harbour": harbour,
        "fix_latency_s": None if harbour is None else D.HARBOUR_LATENCY_S[harbour],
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
    if any(spec.needs_tuning for spec in specs):
        if tuned is not None:
            tuned_p = params_from_description(pad, tuned)
            report["tuning"] = {"cached": True, "params": tuned_p.describe()}
        else:
            tuned_p, report["tuning"] = _tune_in_sweep(
                "dwa-tuned", env, all_params, dwa.default_sweep(pad), seed, tune_layouts, log
            )
    tuned_path_p = None
    if any(spec.needs_path_tuning for spec in specs):
        # Map-free: tuned on the same tuning layouts with the known map's field (computed
        # once per layout) rather than the sensed one (planned at every decision: ~100 x
        # the cost for 96 settings); the weights mean the same on either field.
        t_cfg = M.field_config(pad)
        t_env = env if t_cfg is pad else CorridorEnv(t_cfg, pool_size=0)
        t_params = [t_env.with_disturbance(t_env.default_params, p, est) for _, p in conds]
        tuned_path_p, rep = _tune_in_sweep(
            "dwa-path", t_env, t_params, dwa.path_sweep(pad), seed, tune_layouts, log, path=True
        )
        rep["tuned_on"] = "the known map's field" if t_cfg is not pad else "the field it plans on"
        report["tuning_path"] = rep

    shield_cfg = shield_cfg if shield_cfg is not None else shield.ShieldConfig()
    run = M.Run(pad, env, params0, batch, key, policy=policy, tuned=tuned_p,
                tuned_path=tuned_path_p, shield_cfg=shield_cfg, shield_margin_m=shield_margin_m,
                plan_uncertainty_gain=plan_uncertainty_gain, chunk=None)  # fmt: skip
    results, planned, shielded = {}, {}, set()
    for spec in specs:
        if spec.oracle:
            continue
        m = spec.name
        res, t_c, t_r, filters = M.run(spec, run)
        if filters is not None:  # one filter per episode, from the same estimate as the others
            planned[m] = filters
        if spec.shield:
            shielded.add(m)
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
            if m in shielded:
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


def _tune_in_sweep(name, env, params_list, sweep, seed, tune_layouts, log, path=False):
    """Tune a DWA (``path``: ``dwa-path``) once for a whole sweep, on tuning layouts spread
    evenly over its conditions (``params_list``, one per condition, for ``env``). Returns the
    best setting and the report's tuning entry (with the setting)."""
    n_c = len(params_list)
    per = max(1, tune_layouts // n_c)
    t_seed = tuning_seed(seed)
    tl = _concat([env.layouts(t_seed, per, p, start=TUNE_START) for p in params_list])
    log(
        f"{name}: sweeping {len(sweep)} settings on {per} x {n_c} tuning layouts of seed "
        f"{t_seed} ..."
    )
    best, rep = _tune_on_layouts(env.config, params_list[0], tl, sweep, t_seed, 64, path)
    rep["tuning_indices"] = [TUNE_START, TUNE_START + per]
    rep["tuning_layouts"] = per * n_c
    log(f"{name}: best {rep['best']} ({rep['seconds']:.1f} s)")
    return best, {**rep, "params": best.describe()}


def sweep_table(report: dict) -> str:
    """The sweep as a markdown table: success % [95 % interval] per condition and method."""
    methods = [m for m in report["methods"] if m not in ORACLES]
    axes = ["obstacles", *report["sweeps"]]
    kin = "kinematic_solvable" in report["conditions"][0] if report["conditions"] else False
    shares = ["solvable %"] + (["crossable % (vehicle's moves)"] if kin else [])
    head = "| " + " | ".join(axes + shares + [M.label(m) for m in methods])
    lines = [
        f"Success % [95 % Wilson] over {report['episodes']} layouts per condition (seed "
        f"{report['seed']}{_seed_label(report)}{_harbour_label(report)}, estimator "
        f"{report['estimator']}{_estimator_label(report)}); after the slash: "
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
        f"Over {n} identical layouts (seed {report['seed']}{_seed_label(report)}, "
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
            f"| {M.label(m)} | {_pct(s, 'success')} | {_pct(s, 'collision')} | "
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
            lines.append(f"| {M.label(m)} | - | - | - | {s['seconds']:.2f} |")
            continue
        lines.append(
            f"| {M.label(m)} | {f(s['success_path_length_m'], '.2f')} | "
            f"{f(s['success_steps'], '.1f')} | {f(s['success_min_clearance_m'], '.2f')} | "
            f"{s['seconds']:.2f} |"
        )
    planned = {m: s for m, s in report["methods"].items() if "override_rate" in s}
    if planned:
        lines += ["", "| Method | Overrides % of decisions | No plan % of decisions | Searches "
                  "per decision | Margin |", "|---|---|---|---|---|"]  # fmt: skip
        for m, s in planned.items():
            lines.append(
                f"| {M.label(m)} | {_pct(s, 'override_rate')} | {_pct(s, 'uncertified_rate')} "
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
                f"| {M.label(m)} | {_pct(s, 'intervention_rate')} | "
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


# ---- results pages (issue 32): regenerated from the JSON ------------------------------
def _ahead(a: dict, b: dict) -> str:
    """``a`` against ``b`` on success: ``ahead`` / ``behind`` when their 95 % intervals do
    not overlap, else ``tied``."""
    (alo, ahi), (blo, bhi) = a["ci95"]["success"], b["ci95"]["success"]
    return "ahead" if alo > bhi else "behind" if ahi < blo else "tied"


def results_table(report: dict, policy: str = "ppo") -> str:
    """One sweep report as the results page's table: a row per condition, a cell per method
    with success and collisions (%, 95 % Wilson intervals), and where ``policy`` stands
    against each planner with the same information (the methods neither ``-truth`` nor an
    oracle nor itself): ``ahead``, ``tied`` (intervals overlap) or ``behind``."""
    methods = [m for m in report["methods"] if m not in ORACLES]
    axes = ["obstacles", *report["sweeps"]]
    peers = [
        m for m in methods if m != policy and not M.parse(m).truth and not m.startswith(policy)
    ]
    track = report.get("track", "?")
    lines = [
        f"Track **{track}**; seed {report['seed']}{_seed_label(report)}, {report['episodes']} "
        f"layouts per condition{_harbour_label(report)}, estimator {report['estimator']}"
        f"{_estimator_label(report)}; the planners and the shield know "
        f"{report.get('planners_map', 'the whole map')}{_guidance_label(report)}. "
        "Each cell: success % [95 % interval]"
        " · collisions % [95 % interval].",
        "",
        "| " + " | ".join(axes + ["solvable %"] + [M.label(m) for m in methods])
        + (f" | {M.label(policy)} against the planners |" if policy in methods else " |"),
        "|" + "---|" * (len(axes) + 1 + len(methods) + (policy in methods)),
    ]  # fmt: skip
    for c in report["conditions"]:
        cells = [str(c[a]) for a in axes] + [f"{100 * c['solvable']:.1f}"]
        for m in methods:
            s = c["methods"][m]
            cells.append(f"{_pct(s, 'success')} · {_pct(s, 'collision')}")
        if policy in methods:
            p = c["methods"][policy]
            verdict = {m: _ahead(p, c["methods"][m]) for m in peers}
            words = {"tied": "tied with", "behind": "behind"}
            not_ahead = [f"{words[v]} {M.label(m)}" for m, v in verdict.items() if v != "ahead"]
            cells.append("; ".join(not_ahead) if not_ahead else "ahead of all")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def results_page(reports: Sequence[dict], title: str = "Results", command: str = "") -> str:
    """A markdown page of :func:`results_table` per report (one per track), with what made
    it: the command, each report's seed kind, date and commit when recorded."""
    out = [f"# {title}", ""]
    if command:
        out += ["Made by:", "", "```", command, "```", ""]
    for r in reports:
        out += [f"## {r.get('track', 'track ?')}", ""]
        meta = r.get("provenance", {})
        if meta:
            out += [", ".join(f"{k}: {v}" for k, v in meta.items()), ""]
        out += [results_table(r), ""]
    return "\n".join(out)
