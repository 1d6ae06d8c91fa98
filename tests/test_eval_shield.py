"""``METHOD+shield`` in the evaluation protocol (issue 13): no collision or exit with the
shield, intervention and no-safe-action rates in the report, chunked rollouts that equal
the one-call rollout, and the CLI's shield options."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxrov import eval as jeval
from jaxrov import shield
from jaxrov.cli import eval as cli_eval
from jaxrov.env import CorridorEnv
from jaxrov.task import CorridorConfig


@pytest.fixture(scope="module")
def ev():
    return jeval.evaluate(["dwa", "dwa+shield"], episodes=12, seed=3, chunk=5, log=lambda *_: None)


@pytest.mark.slow
def test_shielded_dwa_never_collides_and_reports_its_interventions(ev):
    rep = ev.report["methods"]
    s, plain = rep["dwa+shield"], rep["dwa"]
    assert s["counts"]["collision"] == 0 and s["counts"]["out_of_area"] == 0
    assert plain["counts"]["collision"] > 0  # the paper DWA does collide: the shield acted
    assert 0 < s["intervention_rate"] <= 1 and s["intervention_count"] > 0
    assert s["no_safe_action_rate"] == 0.0
    assert s["decisions"] == int(ev.results["dwa+shield"]["steps"].sum())
    assert s["shield"] == shield.ShieldConfig().as_dict()
    assert len(ev.results["dwa+shield"]["outcome"]) == 12
    json.dumps(ev.report)  # valid JSON
    assert "Interventions" in jeval.markdown_table(ev.report)


@pytest.mark.slow
def test_chunked_rollout_equals_the_one_call_rollout(ev):
    env = CorridorEnv(CorridorConfig(), pool_size=0)
    params = env.default_params
    layouts = env.layouts(3, 12, params)
    p = jeval.dwa.paper_params(params.config)
    run = lambda lay, k: jeval.run_dwa(p, params, lay, k)  # noqa: E731
    whole, _, _ = jeval.run_chunked(run, layouts, jax.random.PRNGKey(3), chunk=12)
    np.testing.assert_array_equal(whole["outcome"], ev.results["dwa"]["outcome"])
    np.testing.assert_array_equal(whole["steps"], ev.results["dwa"]["steps"])


def test_shielded_policy_wraps_any_policy():
    c = CorridorConfig()
    base = jeval.random_policy(c)
    pol = jeval.shielded_policy(base, c, shield.ShieldConfig(lookahead_steps=0))
    assert pol.uses_obs is False and pol.count_names == ("intervened", "no_safe_action")


def test_cli_shield_options(capsys):
    a = cli_eval.parse_eval_args(
        ["--methods", "dwa+shield", "--env", "position_noise_std_m=0.5", "--shield-margin", "0.3"]
    )
    assert a.env_overrides == {"position_noise_std_m": 0.5}
    assert a.shield_cfg == shield.ShieldConfig(margin_m=0.3)
    g = cli_eval.parse_eval_args(["--methods", "ppo+shield", "--shield-gain", "0.5"])
    assert g.shield_cfg == shield.ShieldConfig(uncertainty_gain=0.5)
    bad_args = (["--env", "nope=1"], ["--shield-lookahead", "7"], ["--chunk", "0"])
    for bad in (*bad_args, ["--shield-gain", "-1"], ["--shield-gain", "nan"]):
        with pytest.raises(SystemExit):
            cli_eval.parse_eval_args(["--methods", "dwa+shield", *bad])
    with pytest.raises(ValueError, match="needs a policy"):
        jeval.evaluate(["ppo+shield"], episodes=2)


@pytest.mark.slow
def test_sweep_runs_shielded_methods_from_the_estimate():
    """METHOD+shield in a robustness sweep: the shield plans from the Kalman estimate (its
    margin grown by kappa * sigma), and the condition reports its interventions."""
    rep = jeval.evaluate_sweep(
        ["random", "random+shield"],
        episodes=6,
        sweeps=[("position_noise_std_m", [0.5])],
        shield_cfg=shield.ShieldConfig(lookahead_steps=0),
        log=lambda *_: None,
    )
    s = rep["conditions"][0]["methods"]["random+shield"]
    plain = rep["conditions"][0]["methods"]["random"]
    assert s["intervention_count"] > 0 and s["decisions"] > 0
    assert s["counts"]["collision"] + s["counts"]["out_of_area"] < (
        plain["counts"]["collision"] + plain["counts"]["out_of_area"]
    )
    json.dumps(rep)
