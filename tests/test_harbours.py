"""The named harbours (disturbance.HARBOURS) as evaluation conditions, and the seed kinds."""

import math

import numpy as np
import pytest

from jaxrov import disturbance as D
from jaxrov import eval as ev
from jaxrov.cli import eval as cli_eval


def test_a_harbour_sets_every_disturbance_and_keeps_the_obstacles():
    base = D.make_params(obstacle_count=(5, 20), fix_noise_std_m=0.9, speed_factor=1.1)
    rough = D.harbour("rough", base)
    assert rough.obstacle_count.tolist() == [5, 20]
    assert rough.fix_noise_std_m.tolist() == [0.5, 0.5]
    assert rough.speed_factor.tolist() == pytest.approx([0.8, 0.8])
    assert rough.current_speed_mps.tolist() == pytest.approx([0.0, 0.2])
    assert float(rough.heading_exec_noise_std_rad[0]) == pytest.approx(math.radians(5.0))
    calm = D.harbour("calm", base)  # the fix noise and the speed mismatch go back to calm
    assert D.as_dict(calm) == D.as_dict(D.make_params(obstacle_count=(5, 20)))
    typical = D.as_dict(D.harbour("typical"))
    for field in D.HARBOURS["typical"]:  # typical lies between calm and rough on every axis
        lo = np.ravel(D.as_dict(calm)[field])
        mid = np.ravel(typical[field])
        hi = np.ravel(D.as_dict(rough)[field])
        assert np.all(np.minimum(lo, hi) <= mid + 1e-9), field
        assert np.all(mid <= np.maximum(lo, hi) + 1e-9), field
    assert set(D.HARBOUR_LATENCY_S) == set(D.HARBOURS)
    with pytest.raises(ValueError, match="unknown harbour"):
        D.harbour("stormy")


def test_the_harbour_axis_parses_and_applies_before_the_single_knobs():
    assert ev.parse_sweep("harbour=calm,rough") == ("harbour", ["calm", "rough"])
    for bad, msg in (("harbour=calm,stormy", "unknown harbour"), ("harbour=calm,calm", "repeat")):
        with pytest.raises(ValueError, match=msg):
            ev.parse_sweep(bad)
    conds = ev.sweep_conditions(
        D.make_params(), [10], [("fix_noise_std_m", [1.0]), ("harbour", ["typical", "rough"])]
    )
    assert [lab for lab, _ in conds] == [
        {"obstacles": 10, "fix_noise_std_m": 1.0, "harbour": "typical"},
        {"obstacles": 10, "fix_noise_std_m": 1.0, "harbour": "rough"},
    ]
    for _, p in conds:  # the knob axis changes the harbour, whichever order they came in
        assert p.fix_noise_std_m.tolist() == [1.0, 1.0]
    assert conds[1][1].dropout_prob.tolist() == pytest.approx([0.1, 0.1])


def test_a_sweep_over_harbours_records_them_and_the_seed_kind():
    rep = ev.evaluate_sweep(
        ["dwa"], episodes=8, sweeps=[("harbour", ["calm", "rough"])], log=lambda *a: None
    )
    assert [c["harbour"] for c in rep["conditions"]] == ["calm", "rough"]
    assert rep["seed_kind"] == "design" and rep["fix_latency_s"] is None
    assert "| obstacles | harbour |" in ev.sweep_table(rep)
    assert "(a design seed)" in ev.sweep_table(rep)
    one = ev.evaluate_sweep(
        ["random"], episodes=4, seed=ev.TEST_SEED_START, harbour="typical", log=lambda *a: None
    )
    assert one["harbour"] == "typical" and one["seed_kind"] == "test"
    assert one["base_disturbance"]["fix_noise_std_m"] == [0.25, 0.25]
    assert "harbour typical" in ev.sweep_table(one)
    assert ev.seed_kind(0) == "design" and ev.seed_kind(ev.TEST_SEED_START + 7) == "test"


def test_the_cli_takes_a_harbour_as_a_sweep():
    a = cli_eval.parse_eval_args(["--methods", "dwa", "--harbour", "rough"])
    assert a.is_sweep and a.harbour == "rough"
    a = cli_eval.parse_eval_args(["--methods", "dwa", "--sweep", "harbour=calm,typical"])
    assert a.sweep_axes == [("harbour", ["calm", "typical"])]
    with pytest.raises(SystemExit):
        cli_eval.parse_eval_args(["--methods", "dwa", "--harbour", "stormy"])


def test_a_test_seed_tunes_dwa_on_a_design_seed():
    assert ev.tuning_seed(3) == 3 and ev.tuning_seed(ev.TEST_SEED_START + 5) == 0
    from jaxrov.env import CorridorEnv

    env = CorridorEnv(pool_size=0)
    sweep = [{"beta": 1.0}, {"beta": 4.0}]
    _, rep = ev.tune_dwa(env, env.default_params, ev.TEST_SEED_START, 4, sweep)
    assert rep["tuning_seed"] == 0
