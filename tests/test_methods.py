"""The method registry (jaxrov.methods): names, wrappers, the one dispatcher, and that a new
method lands in one place (its register call) for the evaluation, the sweep and the CLI."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import eval as ev
from jaxrov import methods as M
from jaxrov.cli import eval as cli_eval


def test_every_name_parses_back_to_itself_with_its_wrappers():
    plain, sweep = M.names(), M.names(sweep=True)
    assert set(plain) < set(sweep)
    assert plain[:5] == ("ppo", "dwa", "dwa-tuned", "dwa-path", "random")
    assert {"cue", "cue-sensed", "oracle", "oracle-kinematic", "cue+shield"} <= set(plain)
    for name in sweep:
        spec = M.parse(name)
        assert spec.name == name and spec.base.name in M.REGISTRY
        rebuilt = (
            spec.base.name
            + (M.TRUTH_SUFFIX if spec.truth else "")
            + (M.PLAN_SUFFIX if spec.plan else "")
            + (M.SHIELD_SUFFIX if spec.shield else "")
        )
        assert rebuilt == name
    assert [m for m in sweep if M.parse(m).truth] == [
        "ppo-truth", "dwa-tuned-truth", "dwa-path-truth", "cue-truth", "cue-sensed-truth"
    ]  # fmt: skip
    assert M.label("ppo+plan+shield") == "PPO + viability filter + shield"
    assert M.label("dwa-tuned-truth") == "DWA (tuned), true pose"
    assert M.parse("ppo+shield").needs_policy and M.parse("dwa-tuned+shield").needs_tuning
    assert M.parse("oracle").oracle and not M.parse("random").oracle


@pytest.mark.parametrize(
    "name",
    ["nope", "dwa-truth", "random+plan", "oracle+shield", "ppo-truth+shield", "ppo+shield+plan"],
)
def test_unknown_methods_and_wrappers_a_base_does_not_take_are_refused(name):
    with pytest.raises(ValueError, match="unknown method"):
        M.parse(name)


def test_register_refuses_duplicates_and_suffixed_names():
    with pytest.raises(ValueError, match="registered already"):
        M.register(M.Method("ppo", "again", None, "dup", policy=lambda r: None))
    with pytest.raises(ValueError, match="wrapper suffix"):
        M.register(M.Method("x+shield", "x", None, "bad", policy=lambda r: None))


def test_the_cli_lists_and_explains_the_registered_methods(capsys):
    with pytest.raises(SystemExit):
        cli_eval.parse_eval_args(["--help"])
    out = "".join(capsys.readouterr().out.split())  # argparse wraps lines, even at "-"
    for m in M.REGISTRY.values():
        assert "".join(f"{m.name}: {m.help}".split()) in out


@pytest.fixture
def straight():
    """A method registered for the test alone: always the heading change closest to zero."""

    def policy(r):
        a = int(np.argmin(np.abs(np.asarray(r.config.action_angles_rad))))

        def go(key, obs, state):
            del key, obs, state
            return jnp.int32(a)

        go.uses_obs = False
        return go

    method = M.register(
        M.Method("straight", "Straight ahead", "black", "never turns", policy=policy, shield=True)
    )
    yield method
    del M.REGISTRY["straight"]


def test_a_new_method_needs_only_its_register_call(straight):
    assert "straight+shield" in M.names() and "straight" in M.help_text()
    args = cli_eval.parse_eval_args(["--methods", "straight,straight+shield,dwa"])
    assert args.method_list == ["straight", "straight+shield", "dwa"]
    e = ev.evaluate(["straight", "straight+shield", "oracle"], episodes=16, log=lambda *a: None)
    s, sh = e.report["methods"]["straight"], e.report["methods"]["straight+shield"]
    assert s["counts"]["success"] + s["counts"]["collision"] > 0
    assert sh["intervention_rate"] > 0 and sh["collision"] <= s["collision"]
    assert "Straight ahead + shield" in ev.markdown_table(e.report)
    rep = ev.evaluate_sweep(["straight"], episodes=8, obstacles=[5, 10], log=lambda *a: None)
    assert [set(c["methods"]) for c in rep["conditions"]] == [{"straight"}, {"straight"}]
    assert "Straight ahead" in ev.sweep_table(rep)


def test_the_dispatcher_refuses_what_a_method_lacks():
    from jaxrov.env import CorridorEnv

    env = CorridorEnv(pool_size=0)
    r = M.Run(env.config, env, env.default_params, env.layouts(0, 2), jnp.zeros(2, jnp.uint32))
    with pytest.raises(ValueError, match="needs a policy"):
        M.run(M.parse("ppo"), r)
    with pytest.raises(ValueError, match="tuned DWA"):
        M.run(M.parse("dwa-tuned"), r)
    with pytest.raises(ValueError, match="oracle"):
        M.run(M.parse("oracle"), r)


def test_the_cue_follower_flies_the_known_maps_cost_to_go():
    """``cue``: greedy on the observed path cues (the preset's world), from the same
    estimate; it needs a world that observes them, and ties go to the smaller turn."""
    from jaxrov import presets, task

    with pytest.raises(ValueError, match="path cues"):
        ev.evaluate(["cue"], episodes=2, log=lambda *a: None)
    cfg = task.CorridorConfig(**presets.preset_env("robust"))
    e = ev.evaluate(["cue", "dwa"], episodes=48, config=cfg, log=lambda *a: None)
    cue, dwa = e.report["methods"]["cue"], e.report["methods"]["dwa"]
    assert cue["success"] >= 0.9 and cue["success"] > dwa["success"]
    pol = M.cue_policy(cfg)
    a = cfg.num_actions
    obs = jnp.zeros(cfg.observation_size).at[-a:].set(1.0)  # every action gains a full step
    straight = int(np.argmin(np.abs(np.asarray(cfg.action_angles_rad))))
    assert int(pol(None, obs, None)) == straight
    obs = obs.at[-a:].set(jnp.arange(a, dtype=jnp.float32) / a)  # the last action gains most
    assert int(pol(None, obs, None)) == a - 1
    # with the estimate's sigma observed after them, the follower still reads the cues
    sig = task.CorridorConfig(**presets.preset_env("robust-safe"))
    assert sig.path_cue_slice == slice(cfg.observation_size - a, cfg.observation_size)
    obs = jnp.zeros(sig.observation_size).at[sig.path_cue_slice].set(jnp.arange(a) / a)
    assert int(M.cue_policy(sig)(None, obs.at[-1].set(1.0), None)) == a - 1
