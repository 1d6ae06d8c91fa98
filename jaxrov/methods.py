"""The evaluation's methods, each registered once: what it needs and how it runs.

A method is a base controller (:class:`Method`: ``ppo``, ``dwa``, ``dwa-tuned``,
``random``, the oracles) and the wrappers its name adds, ``BASE[-truth][+plan][+shield]``
(:func:`parse`):

* ``-truth``: the ceiling, the same controller deciding from the TRUE pose under the same
  disturbances (sweeps; in a noiseless world it is the method itself);
* ``+plan``: the policy through :class:`jaxrov.planner.ViabilityFilter` (:func:`run_planned`);
* ``+shield``: the action through the safety shield (:func:`shielded_policy`), planning
  from the same estimate as the method.

:func:`run` is the one dispatcher that :func:`jaxrov.eval.evaluate` and
:func:`jaxrov.eval.evaluate_sweep` call for every method, on a :class:`Run` (the world,
its layouts and key, and what the methods need: the policy, the tuned DWA setting, the
shield). The command line's list of methods and its help come from :func:`names` and
:func:`help_text`. Adding a method is one :func:`register` call here, and its test.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxrov import dwa, planner, presets, rollout, shield, task
from jaxrov.env import (
    CorridorEnv,
    EnvParams,
    Layout,
    ShieldedCorridorEnv,
    controller_pose,
    known_obstacles,
)
from jaxrov.task import CorridorConfig

Policy = rollout.Policy
#: Layouts per compiled rollout call in :func:`jaxrov.eval.evaluate`: bounds memory for any
#: number of episodes.
EVAL_CHUNK = 10_000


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


def cue_policy(config: CorridorConfig) -> Policy:
    """Greedy on the path cues (the known map's cost-to-go gained by each action, with its
    one-step check: :func:`jaxrov.task.path_cues`), read from the observation, so from the
    same estimate the policy decides from; ties go to the smaller turn. The global-planner
    baseline of the known-map track: the policy against a planner with the same map."""
    if not config.path_field_resolution_m > 0:
        raise ValueError(
            "method cue follows the path cues: the evaluation world must observe them "
            "(CorridorConfig.path_field_resolution_m > 0, e.g. a --preset robust policy)"
        )
    order_j = _smallest_turn_first(config)
    cue_slice = config.path_cue_slice

    def policy(key, obs, state):
        del key, state
        cues = obs[cue_slice]
        return order_j[jnp.argmax(cues[order_j])]

    return policy


def _smallest_turn_first(config: CorridorConfig):
    """The actions by increasing |turn|: an argmax over cues in this order takes the first
    maximum, so ties go to the smaller turn."""
    order = np.argsort(np.abs(np.asarray(config.action_angles_rad)), kind="stable")
    return jnp.asarray(order, jnp.int32)


def track(config: CorridorConfig) -> str:
    """The evaluation's track for a world: ``known-map`` when it observes the path cues (the
    mission's virtual obstacles, as in the paper's harbour trial), else ``map-free`` (the
    paper's premise: obstacles sensed locally; the planners and the shield then know only
    what the occupancy grid has seen, ``EnvParams.sensed_map``), or ``sonar`` when a
    Ping360 senses the obstacles (the planners and the shield then plan on the map it
    built, :func:`jaxrov.env.known_obstacles`)."""
    if config.sonar_range_m > 0:
        return "sonar"
    return "known-map" if config.path_field_resolution_m > 0 else "map-free"


def field_config(config: CorridorConfig) -> CorridorConfig:
    """The cost-to-go a planner computes: the world's own (known map), or on the map-free
    track the robust preset's (0.5 m cells, 1 m clearance costmap, checked moves), so
    ``cue-sensed`` is ``cue``'s follower on another map."""
    if config.path_field_resolution_m > 0:
        return config
    return dataclasses.replace(
        config,
        sonar_range_m=0.0,  # the field's own config: the map it plans on is given
        path_field_resolution_m=presets.ROBUST_PATH_FIELD_RESOLUTION_M,
        path_field_clearance_m=presets.ROBUST_PATH_FIELD_CLEARANCE_M,
        path_cues_check_moves=True,
    )


def planning_field(fcfg: CorridorConfig, config: CorridorConfig):
    """``state -> cost-to-go field``: the layout's (known map, computed at reset), or on the
    map-free track the field of what the grid has seen so far (on the sonar track, of the
    map the sonar built), unknown water free, planned again at every decision (D* Lite's
    free-space assumption). ``config``: the world's."""

    def field(state):
        if state.sensed is None and state.sonar_map is None:
            return state.field
        return task.path_field(fcfg, *known_obstacles(state, config))

    return field


def cue_sensed_policy(config: CorridorConfig, truth: bool = False) -> Policy:
    """Greedy on the path cues of the SENSED map (:func:`planning_field`), from the estimate
    (``truth``: the true pose), the one-step check against the sensed obstacles, ties to the
    smaller turn: ``cue``'s follower with exactly the map-free policy's information."""
    fcfg = field_config(config)
    field_of = planning_field(fcfg, config)
    order_j = _smallest_turn_first(config)

    def policy(key, obs, state):
        del key, obs
        pos, heading = controller_pose(state, truth)
        obstacles, radii = known_obstacles(state, config)
        cues = task.path_cues(fcfg, pos, heading, field_of(state), obstacles, radii)
        return order_j[jnp.argmax(cues[order_j])]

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
    the params: the state estimate and its drift estimate in a disturbed world, the config's
    noise knobs included, else the true pose), with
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
        obstacles, radii = known_obstacles(state, config)  # map-free: what it has sensed
        action, intervened, any_safe = shield.filter_action(
            config,
            shield_cfg,
            proposed,
            pos,
            heading,
            obstacles,
            radii,
            shield.margin_for(shield_cfg, pos_std, margin_m=margin_m),
            drift,
        )
        return action, {"intervened": intervened, "no_safe_action": ~any_safe}

    shielded.uses_obs = getattr(policy, "uses_obs", True)
    shielded.count_names = ("intervened", "no_safe_action")
    return shielded


def shield_env(config: CorridorConfig, shield_cfg: shield.ShieldConfig, params: EnvParams):
    """``(env, view)`` for ``METHOD+shield`` runs: a :class:`ShieldedCorridorEnv` (the same
    dynamics and draws as :class:`CorridorEnv`) and its
    :meth:`~ShieldedCorridorEnv.shield_view` bound to ``params``."""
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
        return (*view(state), *known_obstacles(state, config))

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


def _field_fn(config: CorridorConfig, path: bool):
    if not path:
        return None
    fcfg = field_config(config)
    return planning_field(fcfg, config), fcfg


def dwa_rollout(dwa_params, env_params, layouts, key, record_paths, path=False):
    """DWA's rollout; ``path`` (static): ``dwa-path``, its goal term the cost-to-go."""
    c = env_params.config
    return rollout.rollout(
        dwa.dwa_policy(dwa_params, c, field_fn=_field_fn(c, path)),
        CorridorEnv(c, pool_size=0),
        env_params,
        layouts,
        key,
        record_paths,
    )


def random_rollout(env_params, layouts, key, record_paths):
    c = env_params.config
    return rollout.rollout(
        random_policy(c), CorridorEnv(c, pool_size=0), env_params, layouts, key, record_paths
    )


def run_dwa(
    dwa_params: dwa.DWAParams,
    env_params: EnvParams,
    layouts: Layout,
    key,
    record_paths: bool = False,
    path: bool = False,
) -> tuple[dict, float, float]:
    """:func:`run_policy` for a DWA setting (compiled once per candidate count: the setting
    is a traced argument); ``path``: ``dwa-path``."""
    return rollout.compile_and_run(
        dwa_rollout, dwa_params, env_params, layouts, key, record_paths=record_paths, path=path
    )


def run_random(
    env_params: EnvParams, layouts: Layout, key, record_paths: bool = False
) -> tuple[dict, float, float]:
    """:func:`run_policy` for the uniform random policy."""
    return rollout.compile_and_run(
        random_rollout, env_params, layouts, key, record_paths=record_paths
    )


def policy_rollout_fn(pol, env, env_params, record_paths):
    """One rollout function per method, built once, so that every chunk of
    :func:`run_chunked` hits :func:`jaxrov.rollout.compile_and_run`'s cache."""
    return lambda lay, k: rollout.rollout(pol, env, env_params, lay, k, record_paths)


def dwa_truth_rollout(dwa_params, env_params, layouts, key, record_paths, path=False):
    c = env_params.config
    return rollout.rollout(
        dwa.dwa_policy(dwa_params, c, truth=True, field_fn=_field_fn(c, path)),
        CorridorEnv(c, pool_size=0),
        env_params.replace(observe_truth=True),  # the sensed map, too, seen from the truth
        layouts,
        key,
        record_paths,
    )


# ---- the registry ---------------------------------------------------------------------
TRUTH_SUFFIX = "-truth"
PLAN_SUFFIX = "+plan"
SHIELD_SUFFIX = "+shield"


@dataclasses.dataclass
class Run:
    """What the methods of one evaluation share: the world (``config``, ``env``, ``params``),
    the layouts and the rollout key (every method the same), and what a method may need:
    ``policy`` (a :class:`jaxrov.export.NumpyPolicy`), ``tuned`` (the tuned DWA setting,
    set by the caller before a ``dwa-tuned`` method runs), the shield's config and base
    margin, the viability filter's uncertainty gain. ``chunk``: layouts per compiled call
    (None: all at once); ``record_paths``: keep every path."""

    config: CorridorConfig
    env: CorridorEnv
    params: EnvParams
    layouts: Layout
    key: jax.Array
    policy: object = None
    tuned: dwa.DWAParams | None = None
    tuned_path: dwa.DWAParams | None = None
    shield_cfg: shield.ShieldConfig = dataclasses.field(default_factory=shield.ShieldConfig)
    shield_margin_m: float | None = None
    plan_uncertainty_gain: float = PLAN_UNCERTAINTY_GAIN
    chunk: int | None = EVAL_CHUNK
    record_paths: bool = False


@dataclasses.dataclass(frozen=True)
class Method:
    """A base method. ``policy(run) -> Policy`` builds its jittable controller (None: an
    oracle, a share of the layouts rather than a controller); ``rollout(run, truth) ->
    run(layouts, key)`` its plain rollout where that is not the policy's generic one (DWA's
    setting is a traced argument, so the tuning sweep and the run share one program).
    ``needs`` names what it takes from the :class:`Run` (``policy``, ``tuning``); the
    wrappers it accepts are ``truth``, ``plan`` and ``shield``."""

    name: str
    label: str
    colour: str | None
    help: str
    policy: Callable[[Run], Policy] | None = None
    rollout: Callable[[Run, bool], Callable] | None = None
    needs: tuple = ()
    truth: bool = False
    plan: bool = False
    shield: bool = False

    @property
    def oracle(self) -> bool:
        return self.policy is None


REGISTRY: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add a base method (its name must be new and carry no wrapper suffix)."""
    if method.name in REGISTRY:
        raise ValueError(f"method {method.name!r} is registered already")
    if any(s in method.name for s in (TRUTH_SUFFIX, PLAN_SUFFIX, SHIELD_SUFFIX)):
        raise ValueError(f"method {method.name!r}: a base name carries no wrapper suffix")
    REGISTRY[method.name] = method
    return method


@dataclasses.dataclass(frozen=True)
class Spec:
    """A method as named: its base and its wrappers (:func:`parse`)."""

    name: str
    base: Method
    truth: bool = False
    plan: bool = False
    shield: bool = False

    @property
    def oracle(self) -> bool:
        return self.base.oracle

    @property
    def needs_policy(self) -> bool:
        return "policy" in self.base.needs

    @property
    def needs_tuning(self) -> bool:
        return "tuning" in self.base.needs

    @property
    def needs_path_tuning(self) -> bool:
        return "path-tuning" in self.base.needs

    @property
    def label(self) -> str:
        return (
            self.base.label
            + (", true pose" if self.truth else "")
            + (" + viability filter" if self.plan else "")
            + (" + shield" if self.shield else "")
        )

    @property
    def colour(self) -> str | None:
        return _COLOURS.get(self.name, self.base.colour if self.name == self.base.name else None)


#: Colours of the wrapped methods in the figures (the colour cycle would repeat the base's).
_COLOURS = {
    "ppo-truth": "lightsteelblue",
    "dwa-tuned-truth": "thistle",
    "ppo+shield": "tab:cyan",
    "dwa+shield": "salmon",
    "dwa-tuned+shield": "mediumorchid",
    "random+shield": "silver",
    "ppo+plan": "tab:green",
    "ppo+plan+shield": "darkgreen",
}


def parse(name: str) -> Spec:
    """``"BASE[-truth][+plan][+shield]"`` -> :class:`Spec`; a ``ValueError`` names the
    methods there are when the base is unknown or does not take a wrapper."""
    rest = name
    shielded = rest.endswith(SHIELD_SUFFIX)
    rest = rest.removesuffix(SHIELD_SUFFIX)
    planned = rest.endswith(PLAN_SUFFIX)
    rest = rest.removesuffix(PLAN_SUFFIX)
    truth = rest.endswith(TRUTH_SUFFIX)
    rest = rest.removesuffix(TRUTH_SUFFIX)
    base = REGISTRY.get(rest)
    ok = base is not None and (
        (not truth or (base.truth and not planned and not shielded))
        and (not planned or base.plan)
        and (not shielded or base.shield)
    )
    if not ok:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(names(sweep=True))}")
    return Spec(name, base, truth=truth, plan=planned, shield=shielded)


def label(name: str) -> str:
    """A method's label in the tables and figures (``"PPO + shield"``)."""
    return parse(name).label


def names(sweep: bool = False) -> tuple[str, ...]:
    """Every method name, in the order of the tables: the bases, the shielded ones, the
    planned ones, then (``sweep``: the ceilings exist only there) the ``-truth`` ones."""
    bases = tuple(REGISTRY)
    out = bases + tuple(m + SHIELD_SUFFIX for m in bases if REGISTRY[m].shield)
    for m in bases:
        if REGISTRY[m].plan:
            out += (m + PLAN_SUFFIX, m + PLAN_SUFFIX + SHIELD_SUFFIX)
    if sweep:
        out += tuple(m + TRUTH_SUFFIX for m in bases if REGISTRY[m].truth)
    return out


def help_text() -> str:
    """The methods and wrappers, one line each (the CLI's ``--methods`` help)."""
    lines = [f"{m.name}: {m.help}" for m in REGISTRY.values()]
    lines.append(f"METHOD{SHIELD_SUFFIX}: through the safety shield ("
                 + ", ".join(m for m, b in REGISTRY.items() if b.shield) + ")")  # fmt: skip
    lines.append(f"METHOD{PLAN_SUFFIX}[{SHIELD_SUFFIX}]: through the viability filter ("
                 + ", ".join(m for m, b in REGISTRY.items() if b.plan) + ")")  # fmt: skip
    lines.append(f"METHOD{TRUTH_SUFFIX}: sweeps only, the true pose (ceiling; "
                 + ", ".join(m for m, b in REGISTRY.items() if b.truth) + ")")  # fmt: skip
    return "; ".join(lines)


def run(spec: Spec, r: Run) -> tuple[dict, float, float, list | None]:
    """Run one method on ``r``'s layouts: ``(results, compile s, run s, filters)``, the
    filters those of a ``+plan`` method (:func:`jaxrov.eval.plan_summary`), else None."""
    if spec.oracle:
        raise ValueError(f"{spec.name} is an oracle: it has no rollout")
    if spec.needs_policy and r.policy is None:
        raise ValueError(f"method {spec.name} needs a policy")
    if spec.needs_tuning and r.tuned is None:
        raise ValueError(f"method {spec.name} needs the tuned DWA setting (Run.tuned)")
    if spec.needs_path_tuning and r.tuned_path is None:
        raise ValueError(f"method {spec.name} needs the tuned dwa-path setting (Run.tuned_path)")
    if spec.plan:
        t0 = time.perf_counter()
        res, filters = run_planned(
            r.policy, r.config, r.params, r.layouts, r.key,
            uncertainty_gain=r.plan_uncertainty_gain,
            shield_cfg=r.shield_cfg if spec.shield else None,
            shield_margin_m=r.shield_margin_m,
        )  # fmt: skip
        return res, 0.0, time.perf_counter() - t0, filters
    if spec.base.rollout is not None and not spec.shield:
        go = spec.base.rollout(r, spec.truth)
    else:  # the generic rollout of the method's policy (through the shield, or the truth)
        env, params, pol = r.env, r.params, spec.base.policy(r)
        if spec.shield:
            env, view = shield_env(r.config, r.shield_cfg, r.params)
            pol = shielded_policy(pol, r.config, r.shield_cfg, r.shield_margin_m, view)
        elif spec.truth:
            params = r.params.replace(observe_truth=True)
        fn = policy_rollout_fn(pol, env, params, r.record_paths)
        go = lambda lay, k: rollout.compile_and_run(fn, lay, k)  # noqa: E731
    n = int(r.layouts.start_pos_ned.shape[0])
    res, t_compile, t_run = run_chunked(go, r.layouts, r.key, r.chunk or n)
    return res, t_compile, t_run, None


def _dwa_run(setting: Callable[[Run], dwa.DWAParams], path: bool = False):
    def make(r: Run, truth: bool):
        p = setting(r)
        if truth:
            return lambda lay, k: rollout.compile_and_run(
                dwa_truth_rollout, p, r.params, lay, k, record_paths=r.record_paths, path=path
            )
        return lambda lay, k: run_dwa(p, r.params, lay, k, r.record_paths, path)

    return make


def _cue_sensed(r: Run) -> Policy:
    if not (r.params.sensed_map or r.config.sonar_range_m > 0):
        raise ValueError(
            "method cue-sensed is the map-free track's planner: evaluate a map-free world (a "
            "--preset robust-mapfree policy, or --world robust-mapfree); on the known map, cue"
        )
    return cue_sensed_policy(r.config)


def _cue_sensed_run(r: Run, truth: bool):
    _cue_sensed(r)  # the same check
    params = r.params.replace(observe_truth=True) if truth else r.params
    fn = policy_rollout_fn(cue_sensed_policy(r.config, truth), r.env, params, r.record_paths)
    return lambda lay, k: rollout.compile_and_run(fn, lay, k)


def _random_run(r: Run, truth: bool):
    del truth  # the random policy ignores the pose
    return lambda lay, k: run_random(r.params, lay, k, r.record_paths)


def _paper_dwa(r: Run) -> dwa.DWAParams:
    return dwa.paper_params(r.config)


def _tuned_dwa(r: Run) -> dwa.DWAParams:
    return r.tuned


def _tuned_path_dwa(r: Run) -> dwa.DWAParams:
    return r.tuned_path


register(Method(
    "ppo", "PPO", "tab:blue", "the trained policy, greedy (needs --policy)",
    policy=lambda r: ppo_policy(r.policy.jax_logits_fn()),
    needs=("policy",), truth=True, plan=True, shield=True,
))  # fmt: skip
register(Method(
    "dwa", "DWA (paper form)", "tab:red", "the Dynamic Window Approach as the paper sets it",
    policy=lambda r: dwa.dwa_policy(_paper_dwa(r), r.config),
    rollout=_dwa_run(_paper_dwa), shield=True,
))  # fmt: skip
register(Method(
    "dwa-tuned", "DWA (tuned)", "tab:purple",
    "DWA with the best setting of a sweep on tuning layouts (--tuned caches it)",
    policy=lambda r: dwa.dwa_policy(_tuned_dwa(r), r.config),
    rollout=_dwa_run(_tuned_dwa), needs=("tuning",), truth=True, shield=True,
))  # fmt: skip
register(Method(
    "dwa-path", "DWA on the cost-to-go (tuned)", "tab:pink",
    "DWA whose goal term is the cost-to-go field (the known map's; map-free: of what it has "
    "sensed, planned again each decision), tuned on tuning layouts: a ROS-style global + local "
    "planner",
    policy=lambda r: dwa.dwa_policy(
        _tuned_path_dwa(r), r.config, field_fn=_field_fn(r.config, True)
    ),
    rollout=_dwa_run(_tuned_path_dwa, path=True), needs=("path-tuning",), truth=True,
    shield=True,
))  # fmt: skip
register(Method(
    "random", "Random", "tab:gray", "uniform over the heading changes",
    policy=lambda r: random_policy(r.config), rollout=_random_run, shield=True,
))  # fmt: skip
register(Method(
    "cue", "Cue follower (known map)", "tab:olive",
    "greedy on the path cues, the known map's cost-to-go from the same estimate (the world must "
    "observe them: a --preset robust policy)",
    policy=lambda r: cue_policy(r.config), truth=True, shield=True,
))  # fmt: skip
register(Method(
    "cue-sensed", "Cue follower (sensed map)", "goldenrod",
    "greedy on the cost-to-go of what the grid has sensed so far, unknown water free, planned "
    "again each decision (the map-free track's planner)",
    policy=_cue_sensed, rollout=_cue_sensed_run, truth=True, shield=True,
))  # fmt: skip
register(Method(
    "oracle", "Oracle", None, "the share of layouts with a collision-free path (a grid search)"
))  # fmt: skip
register(Method(
    "oracle-kinematic", "Oracle (the vehicle's moves)", None,
    "the share of layouts the vehicle's own moves cross in still water",
))  # fmt: skip
