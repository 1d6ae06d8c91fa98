"""Named runs: the PPO hyperparameters and the world each preset trains in.

A preset is a starting point that CLI flags override field by field: :data:`PRESETS` holds
:class:`jaxrov.run_config.RunConfig` fields, :data:`PRESET_ENV` the environment
(:class:`jaxrov.task.CorridorConfig` fields, ``--env KEY=VALUE`` on top). :func:`make_config`
and :func:`preset_env` build them, refusing an unknown preset or field. The algorithm
(:mod:`jaxrov.ppo`) knows no preset; the run (:mod:`jaxrov.train`) reads them here.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from jaxrov import task
from jaxrov.run_config import RunConfig

#: Named starting points; CLI flags override them field by field.
PRESETS: dict[str, dict[str, Any]] = {
    # Tuned for 2048 environments on a 2-core CPU (see docs/training.md).
    "default": {},
    # The paper's RLlib table. RLlib collects `rollout_fragment_length` 30 steps per
    # environment until `train_batch_size` 1950 steps: 1950 / 30 = 65 environments x 30
    # steps. Its SGD minibatch of 128 does not divide 1950 (RLlib runs 15 of 128 plus one
    # of 30); we run 15 minibatches of 130. RLlib's vf_clip_param clips the squared value
    # error itself (vf_clip_mode "loss"); lr is constant; no gradient clipping (RLlib's
    # grad_clip=None); advantages are standardised (per minibatch here).
    "paper": {
        **dict(num_envs=65, num_steps=30, num_minibatches=15, update_epochs=30),
        **dict(lr=2.5e-4, anneal_lr=False, max_grad_norm=0.0, gamma=0.95, gae_lambda=1.0),
        **dict(clip_eps=0.3, kl_target=0.01, kl_coeff=0.2, ent_coef=0.0, vf_coef=1.0),
        **dict(vf_clip=10.0, vf_clip_mode="loss", total_steps=7020 * 1950, updates_per_chunk=20),
        # 450 sequential gradient steps on 130 samples per update: split the two networks
        # over two devices (two CPU cores) rather than the 65 environments, which don't split.
        "parallel": "networks",
    },
    # Issue 12: one policy over the randomised harbour (disturbance.training_params(): the
    # ranges of robust_params(), 8-24 obstacles, 30 % of the episodes calm; reasons in
    # docs/robustness.md), observing the Kalman estimate. More steps than the
    # default: the distribution is wider (8-24 obstacles, noisy fixes). 20 M rather than
    # 12 M: better in 19 of the sweep's 24 conditions, worse in 4 (docs/robust-preset.md);
    # 4-12 min here.
    "robust": dict(disturbance="robust", total_steps=20_000_000),
    # Issue 32: the map-free track's robust policy. The same harbour and budget as `robust`;
    # its world (PRESET_ENV) has no path cues: the paper's premise, obstacles sensed locally.
    "robust-mapfree": dict(disturbance="robust", total_steps=20_000_000),
    # Issue 33: the robust presets trained risk-aware (PRESET_ENV): the same harbour and
    # budget; about 7 min 30 s with little else running (docs/safety.md).
    "robust-safe": dict(disturbance="robust", total_steps=20_000_000),
    "robust-safe-mapfree": dict(disturbance="robust", total_steps=20_000_000),
    # Issue 34: the map-free risk-aware world, the obstacles sensed by a Ping360 and mapped
    # at the estimated pose (PRESET_ENV); the same harbour and budget. About 17 min on this
    # CPU with evaluations beside it: a sonar env-step is some 20x a map-free one
    # (docs/sonar.md).
    "sonar": dict(disturbance="robust", total_steps=20_000_000),
}


#: The cost-to-go grid's resolution in the robust preset, metres: half the vehicle's 1 m
#: step, so a gap between inflated obstacles reads open or closed to within half a step; a
#: layout's field then costs ~5 ms in NumPy (once per mission). The only value trained.
ROBUST_PATH_FIELD_RESOLUTION_M = 0.5
#: The cost-to-go field's clearance in the robust preset, metres (``path_field_clearance_m``):
#: a metre within 1 m of an inflated obstacle or a wall costs up to 4, so the cues lead
#: through the wide gaps and off the lateral walls, where the plain field's cues led through
#: the narrowest open gap (docs/robustness.md).
ROBUST_PATH_FIELD_CLEARANCE_M = 1.0

#: The environment (:class:`jaxrov.task.CorridorConfig` fields) a preset trains in; ``--env
#: KEY=VALUE`` overrides each field. It is recorded in the run's config.json and policy.npz,
#: from which the evaluation and the vehicle build the same observation. The robust preset's
#: grid looks in more directions than the paper's (reason at the constant), and it observes
#: the path cues of a 0.5 m cost-to-go field (``path_field_resolution_m``) weighed by
#: clearance (``path_field_clearance_m``), checked (``path_cues_check_moves``: read over free
#: cells, a step that would end the episode reads -1): trained so, over 8-24 obstacles, the
#: preset's policy crosses 99.9 / 99.8 % of the solvable 15-obstacle layouts and 96.4 / 97.0 %
#: at 20 (seeds 0 / 1; 93.1 / 92.9 % with unchecked cues, 73.3 % without cues), and 97.4 /
#: 98.1 % at sigma 0.5 m + 0.2 m/s (docs/robustness.md); the cues cost little in training
#: speed, the 24 obstacle slots ~5 %.
PRESET_ENV: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {},
    "robust": {
        "grid_directions_rad": task.ROBUST_GRID_DIRECTIONS_RAD,
        "path_field_resolution_m": ROBUST_PATH_FIELD_RESOLUTION_M,
        "path_field_clearance_m": ROBUST_PATH_FIELD_CLEARANCE_M,
        "path_cues_check_moves": True,
    },
    # The map-free track (the paper's premise: obstacle positions not known a priori): the
    # robust preset's grid, goal cues and rays, no cost-to-go from the mission's map.
    "robust-mapfree": {"grid_directions_rad": task.ROBUST_GRID_DIRECTIONS_RAD},
}
#: Issue 33's risk-aware training (docs/safety.md): a step ending within 1.5 m of an
#: inflated obstacle pays up to 2 (judged on the true pose), and the policy observes its
#: estimate's sigma, so it can learn the berth its pose error needs; on the known-map track
#: the cost-to-go's clearance is 2 m (where the robust preset's is 1 m), so the cues lead wider.
#: On design seed 0 (1 000 layouts, rough harbour, 10 obstacles) the collisions fell from
#: 16.7 % to 11.6 %; at 20 obstacles success fell (72.0 -> 63.1 % typical).
SAFE_ENV = {"near_miss_m": 1.5, "near_miss_penalty": 2.0, "observe_pos_std": True}
PRESET_ENV["robust-safe"] = {**PRESET_ENV["robust"], **SAFE_ENV, "path_field_clearance_m": 2.0}
PRESET_ENV["robust-safe-mapfree"] = {**PRESET_ENV["robust-mapfree"], **SAFE_ENV}
#: Issue 34's sonar track: the map-free risk-aware world with no obstacle known: a Ping360 of
#: 12 m range (76 pings a decision, 2-gradian steps over 150 deg ahead: jaxrov.sonar) builds
#: the map the occupancy grid reads; the quay walls (the lateral sides) echo too.
SONAR_RANGE_M = 12.0
PRESET_ENV["sonar"] = {**PRESET_ENV["robust-safe-mapfree"], "sonar_range_m": SONAR_RANGE_M}


def preset_env(preset: str = "default", overrides: dict | None = None) -> dict:
    """The environment overrides of a run of ``preset``: :data:`PRESET_ENV` with
    ``overrides`` (``--env``) on top; an unknown preset is a ``ValueError``."""
    if preset not in PRESET_ENV:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESET_ENV)}")
    return {**PRESET_ENV[preset], **(overrides or {})}


def make_config(preset: str = "default", **overrides: Any) -> RunConfig:
    """A preset with field overrides; unknown preset or field names are a ``ValueError``."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown PPO option(s) {unknown}; known: {sorted(fields)}")
    values = {**PRESETS[preset], **overrides}
    if "hidden_sizes" in values:
        values["hidden_sizes"] = tuple(values["hidden_sizes"])
    return RunConfig(**values)
