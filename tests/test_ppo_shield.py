"""PPO with the safety shield's invalid-action mask (issue 13): the masked loss terms, the
masked sampler, the shielded env and an end-to-end shielded run (policy.npz meta)."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import distributions, export, ppo, presets, shield, train
from jaxrov import env as env_mod
from jaxrov.cli import train as cli_train

CFG = presets.make_config(num_envs=4, num_steps=4, num_minibatches=1, hidden_sizes=(8,))


def _mb(key, b=64, a=7, mask=None):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    logits = jax.random.normal(k1, (b, a))
    action = jax.random.randint(k2, (b,), 0, a)
    mb = {
        "obs": jax.random.normal(k3, (b, 5)),
        "action": action,
        "logits": logits,
        "logp": jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)[:, 0],
        "value": jnp.zeros(b),
        "adv": jax.random.normal(k4, (b,)),
        "target": jnp.zeros(b),
    }
    if mask is not None:
        mb["mask"] = mask
    return mb


def test_masked_terms_match_brute_force_over_allowed_actions():
    key = jax.random.PRNGKey(0)
    b, a = 32, 7
    new = jax.random.normal(key, (b, a))
    old = jax.random.normal(jax.random.PRNGKey(1), (b, a))
    mask = jax.random.bernoulli(jax.random.PRNGKey(2), 0.5, (b, a)).at[:, 3].set(True)
    logp, old_logp, ent, kl = distributions.masked_policy_terms(new, old, mask)
    for i in range(b):
        m = np.asarray(mask[i])
        p = np.exp(np.asarray(new[i])[m]) / np.exp(np.asarray(new[i])[m]).sum()
        q = np.exp(np.asarray(old[i])[m]) / np.exp(np.asarray(old[i])[m]).sum()
        np.testing.assert_allclose(np.exp(np.asarray(logp[i])[m]), p, rtol=1e-5)
        assert np.all(np.exp(np.asarray(logp[i])[~m]) == 0.0)
        np.testing.assert_allclose(float(ent[i]), -(p * np.log(p)).sum(), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(float(kl[i]), (q * np.log(q / p)).sum(), rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_loss_with_all_true_mask_equals_unmasked_loss():
    """With nothing masked the masked categorical is the categorical: the same loss."""
    actor, critic = ppo.make_networks(CFG, 7)
    x = jnp.zeros((5,))
    params = ppo.stack_networks(
        {
            "actor": actor.init(jax.random.PRNGKey(0), x),
            "critic": critic.init(jax.random.PRNGKey(1), x),
        }
    )
    one = jax.tree_util.tree_map(lambda p: p[0], params)
    mb = _mb(jax.random.PRNGKey(3))
    plain = ppo.compute_ppo_loss(one, True, 0.2, mb, CFG)
    masked = ppo.compute_ppo_loss(one, True, 0.2, {**mb, "mask": jnp.ones((64, 7), bool)}, CFG)
    np.testing.assert_allclose(float(plain[0]), float(masked[0]), rtol=1e-5, atol=1e-6)
    for k in ("pg", "ent", "kl"):
        np.testing.assert_allclose(float(plain[1][k]), float(masked[1][k]), rtol=1e-4, atol=1e-6)


def test_masked_sampler_never_picks_a_disallowed_action():
    logits = jnp.zeros((4096, 7)).at[:, 0].set(10.0)  # action 0 by far the likeliest
    mask = jnp.ones((4096, 7), bool).at[:, 0].set(False).at[:2048, 1:3].set(False)
    action, logp, _ = ppo._masked_action(jax.random.PRNGKey(0), logits, mask)
    allowed = np.asarray(mask)[np.arange(4096), np.asarray(action)]
    assert allowed.all()
    assert np.all(np.isfinite(np.asarray(logp)))
    np.testing.assert_allclose(np.exp(np.asarray(logp[:2048])), 0.25, rtol=1e-5)  # 4 left


@pytest.mark.slow
def test_shielded_env_mask_is_the_shields_and_changes_nothing_else():
    cfg = env_mod.CorridorConfig()
    sh = shield.ShieldConfig(lookahead_steps=0)
    plain = env_mod.CorridorEnv(cfg, pool_size=0)
    env = env_mod.ShieldedCorridorEnv(cfg, pool_size=0, shield=sh)
    assert not hasattr(plain, "action_mask")
    params = env.default_params
    layouts = env.layouts(3, 8, params)
    _, state = jax.vmap(env.reset_to_layout, (0, None))(layouts, params)
    got = jax.vmap(env.action_mask, (0, None))(state, params)
    want, _ = shield.action_mask(
        cfg, sh, state.pos_ned, state.heading_rad, state.obstacles_ned, state.obstacle_radii_m
    )
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    with pytest.raises(ValueError, match="ShieldConfig"):
        env_mod.ShieldedCorridorEnv(cfg, shield={"lookahead_steps": 0})
    # On the map-free track the mask knows only what the grid has sensed: an obstacle 1 m
    # ahead blocks the straight move on the map, not before the grid has seen it.
    one = jax.tree_util.tree_map(lambda x: x[0], state)
    ahead = one.pos_ned + 1.0 * jnp.stack([jnp.cos(one.heading_rad), jnp.sin(one.heading_rad)])
    one = one.replace(obstacles_ned=one.obstacles_ned.at[0].set(ahead))
    straight = int(np.argmin(np.abs(np.asarray(cfg.action_angles_rad))))
    assert not bool(env.action_mask(one, params)[straight])
    sensed = params.replace(sensed_map=True)
    unseen = one.replace(sensed=jnp.zeros(cfg.n_obstacles, bool))
    assert bool(env.action_mask(unseen, sensed)[straight])
    seen = unseen.replace(sensed=unseen.sensed.at[0].set(True))
    assert not bool(env.action_mask(seen, sensed)[straight])


@pytest.mark.slow
def test_shielded_training_run_has_no_collisions_and_records_the_shield(tmp_path):
    """A tiny ``--shield`` run end to end: no collision or exit in any update (the shield's
    invariant set from safe starts), the settings in config.json and policy.npz."""
    cfg = presets.make_config(
        num_envs=32, num_steps=16, total_steps=32 * 16 * 4, hidden_sizes=(16,), pool_size=256,
        updates_per_chunk=4, eval_layouts=16, num_minibatches=2, update_epochs=1,
    )  # fmt: skip
    # A small backup (1 straight leg) and 4 obstacles keep the compilation short; the
    # guarantee does not depend on the backup's length.
    sh = shield.ShieldConfig(lookahead_steps=0, hold_straight_steps=1)
    res = train.train(
        cfg, {"n_obstacles": 4}, out=str(tmp_path / "run"), log=lambda _: None, shield=sh
    )
    rows = train.read_metrics(res["run_dir"])
    coll = [r["collision_rate"] for r in rows if r["collision_rate"] is not None]
    assert coll and max(coll) == 0.0
    with open(os.path.join(res["run_dir"], "config.json")) as f:
        assert json.load(f)["shield"] == sh.as_dict()
    pol = export.NumpyPolicy.load(os.path.join(res["run_dir"], "policy.npz"))
    assert pol.shield == sh and pol.meta["shield"] == sh.as_dict()


def test_cli_shield_flags_are_checked():
    p = cli_train.build_parser()
    assert cli_train.shield_from_args(p.parse_args([])) is None
    got = cli_train.shield_from_args(p.parse_args(["--shield", "--shield-lookahead", "1"]))
    assert got == shield.ShieldConfig(
        lookahead_steps=1, hold_straight_steps=train.TRAIN_SHIELD_HOLD_STEPS
    )
    assert got.hold_straight_steps < shield.ShieldConfig().hold_straight_steps  # cheaper mask
    assert cli_train.shield_from_args(p.parse_args(["--shield"])).lookahead_steps == (
        train.TRAIN_SHIELD_LOOKAHEAD
    )
    with pytest.raises(ValueError, match="need --shield"):
        cli_train.shield_from_args(p.parse_args(["--shield-margin", "0.2"]))
    with pytest.raises(ValueError, match="lookahead_steps"):
        cli_train.shield_from_args(p.parse_args(["--shield", "--shield-lookahead", "9"]))


def test_policy_file_shield_meta_round_trip_and_bad_values(tmp_path):
    c = env_mod.CorridorConfig()
    rng = np.random.default_rng(0)
    layers = [
        (rng.normal(size=(c.observation_size, 4)), np.zeros(4)),
        (rng.normal(size=(4, 7)), np.zeros(7)),
    ]
    d = c.observation_size
    path = export.save_policy(tmp_path / "p.npz", layers, np.zeros(d), np.ones(d), c)
    pol = export.NumpyPolicy.load(path)
    assert pol.shield is None and pol.shield_config == shield.ShieldConfig()
    sh = shield.ShieldConfig(lookahead_steps=0, margin_m=0.1)
    path = export.save_policy(
        tmp_path / "q.npz", layers, np.zeros(d), np.ones(d), c, shield=sh.as_dict()
    )
    assert export.NumpyPolicy.load(path).shield == sh
    with pytest.raises(ValueError, match="unknown shield setting"):
        export.save_policy(tmp_path / "r.npz", layers, np.zeros(d), np.ones(d), c, shield={"k": 1})


@pytest.mark.slow
def test_shielded_env_plans_from_what_the_observation_was_built_from():
    """Config-knob noise is a disturbance observed through the raw fix: the observation is
    built from the estimate (rebuilt observations equal the env's, through steps and
    auto-resets, with and without a pool), the dynamics are CorridorEnv's draw for draw, and
    the mask plans from that estimate with the margin grown by kappa * sigma (sigma the
    knob's, still water: a pass-through estimates no drift). Noiseless: the true pose."""
    import dataclasses

    from jaxrov import task

    sh = shield.ShieldConfig(lookahead_steps=0, uncertainty_gain=2.0)
    cfg = dataclasses.replace(
        env_mod.CorridorConfig(), position_noise_std_m=0.5, heading_noise_std_rad=0.05
    )
    for pool in (32, 0):
        env = env_mod.ShieldedCorridorEnv(cfg, pool_size=pool, shield=sh)
        plain = env_mod.CorridorEnv(cfg, pool_size=pool)
        params = env.default_params
        assert params.disturbance is not None and params.config.noise_knobs() == {}
        obs, st = env.reset(jax.random.PRNGKey(1), params)
        obs_p, st_p = plain.reset(jax.random.PRNGKey(1), params)
        step, pstep = jax.jit(env.step), jax.jit(plain.step)
        ends, off = 0, 0.0
        for i in range(40):
            np.testing.assert_array_equal(np.asarray(obs), np.asarray(obs_p))
            rebuilt = task.observe(
                params.config,
                st.estimate.pos_ned,
                st.estimate.heading_rad,
                st.obstacles_ned,
                st.obstacle_radii_m,
            )
            np.testing.assert_allclose(np.asarray(rebuilt), np.asarray(obs), atol=1e-5)
            off = max(off, float(jnp.linalg.norm(st.estimate.pos_ned - st.pos_ned)))
            k, a = jax.random.PRNGKey(100 + i), jnp.int32(i % 7)
            obs, st, _, term, trunc, _ = step(k, st, a, params)
            obs_p, st_p, *_ = pstep(k, st_p, a, params)
            ends += int(term | trunc)
        assert ends > 0 and off > 0.1  # the auto-reset was exercised; the fixes are noisy
        pos, heading, std, drift = env.shield_view(st, params)
        np.testing.assert_array_equal(np.asarray(pos), np.asarray(st.estimate.pos_ned))
        assert float(std) == pytest.approx(0.5, abs=1e-6)
        np.testing.assert_array_equal(np.asarray(drift), 0.0)  # still water
        want, _ = shield.action_mask(
            params.config, sh, pos, heading, st.obstacles_ned, st.obstacle_radii_m,
            0.05 + 2.0 * 0.5, drift,
        )  # fmt: skip
        np.testing.assert_array_equal(np.asarray(env.action_mask(st, params)), np.asarray(want))
    # Noiseless: the view is the truth with sigma 0, calm water.
    env = env_mod.ShieldedCorridorEnv(env_mod.CorridorConfig(), pool_size=0, shield=sh)
    _, st = env.reset(jax.random.PRNGKey(0), env.default_params)
    assert st.estimate is None
    pos, _, std, drift = env.shield_view(st, env.default_params)
    np.testing.assert_array_equal(np.asarray(pos), np.asarray(st.pos_ned))
    assert float(std) == 0.0 and drift is None


@pytest.mark.slow
def test_shielded_env_plans_from_the_estimate_in_the_randomised_world():
    from jaxrov import disturbance as D
    from jaxrov import estimator as E

    cfg = env_mod.CorridorConfig()
    sh = shield.ShieldConfig(lookahead_steps=0)
    env = env_mod.ShieldedCorridorEnv(cfg, pool_size=0, shield=sh)
    dist = D.sweep_value(D.from_config(cfg), "position_noise_std_m", 0.5)
    dist = D.sweep_value(dist, "current_max_mps", 0.3)
    params = env.with_disturbance(env.default_params, dist, E.EstimatorParams())
    layouts = env.layouts(0, 6, params)
    _, state = jax.vmap(env.reset_to_layout, (0, None))(layouts, params)
    step = jax.jit(jax.vmap(env.step_env, (0, 0, 0, None)))
    for i in range(8):  # long enough for the filter to lock on to some of the currents
        _, state, *_ = step(
            jax.random.split(jax.random.PRNGKey(i), 6), state, jnp.full(6, 3), params
        )
    pos, heading, std, _ = E.estimate(state.estimate, params.estimator)
    assert float(jnp.min(std)) > 0.0
    assert float(jnp.max(jnp.abs(pos - state.pos_ned))) > 0.0  # the estimate is not the truth
    # the filter's estimate of the current, shrunk by its uncertainty (shield.drift_for)
    drift = shield.drift_for(state.estimate.drift_ned_mps, jnp.sqrt(state.estimate.p_vv))
    assert float(jnp.max(jnp.linalg.norm(drift, axis=-1))) > 0.05
    want, _ = shield.action_mask(
        cfg, sh, pos, heading, state.obstacles_ned, state.obstacle_radii_m,
        sh.margin_m + sh.uncertainty_gain * std, drift,
    )  # fmt: skip
    got = jax.vmap(env.action_mask, (0, None))(state, params)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    calm, _ = shield.action_mask(
        cfg, sh, pos, heading, state.obstacles_ned, state.obstacle_radii_m,
        sh.margin_m + sh.uncertainty_gain * std,
    )  # fmt: skip
    assert not np.array_equal(np.asarray(calm), np.asarray(want))  # the drift matters
