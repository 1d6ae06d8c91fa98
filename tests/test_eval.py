"""The evaluation protocol (jaxrov.eval) and the oracle (jaxrov.oracle): Wilson intervals,
identical layouts across methods, one outcome per episode, the done mask, the oracle on
blocked and open corridors, the DWA tuning sweep, and the CLI (JSON schema, plots, errors
raised before any compilation)."""

import json
import os

import jax
import numpy as np
import pytest

from jaxrov import dwa, grid, oracle, task
from jaxrov import eval as ev
from jaxrov.cli import eval as cli_eval
from jaxrov.env import CorridorEnv
from jaxrov.export import find_policy, save_policy
from jaxrov.task import CorridorConfig

CFG = CorridorConfig()
ENV = CorridorEnv(CFG, pool_size=0)
PARAMS = ENV.default_params
N = 24  # layouts per method: small, but enough for every outcome to show up


def random_weights_policy(path, config=CFG, seed=0):
    rng = np.random.default_rng(seed)
    sizes = [config.observation_size, 128, 128, 128, config.num_actions]
    layers = [
        (rng.normal(0, 1 / np.sqrt(a), (a, b)), rng.normal(0, 0.1, b))
        for a, b in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    return save_policy(
        path,
        layers,
        np.zeros(sizes[0]),
        np.ones(sizes[0]),
        config,
        info={"note": "random weights, test only"},
    )


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    return random_weights_policy(tmp_path_factory.mktemp("run") / "policy.npz")


@pytest.fixture(scope="module")
def evaluation(policy_file):
    from jaxrov.export import NumpyPolicy

    return ev.evaluate(
        ["ppo", "dwa", "random", "oracle", "oracle-kinematic"],
        episodes=N,
        seed=7,
        policy=NumpyPolicy.load(policy_file),
        record_paths=True,
        log=lambda *a: None,
    )


# ---- statistics ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "k, n, lo, hi",
    [
        (8, 100, 0.04109, 0.14998),  # the paper's DWA success
        (55, 100, 0.45245, 0.64385),  # the paper's PPO success
        (0, 10, 0.0, 0.27753),
        (10, 10, 0.72247, 1.0),
        (500, 1000, 0.46907, 0.53093),
    ],
)
def test_wilson_interval_known_values(k, n, lo, hi):
    # Reference values: scipy.stats.binomtest(k, n).proportion_ci(method="wilson").
    assert ev.wilson_interval(k, n) == pytest.approx((lo, hi), abs=1e-5)


def test_wilson_interval_matches_scipy():
    from scipy.stats import binomtest

    for k, n in [(1, 3), (17, 100), (76, 100), (999, 1000), (3, 1000)]:
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert ev.wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)


def test_wilson_interval_rejects_impossible_counts():
    with pytest.raises(ValueError):
        ev.wilson_interval(11, 10)


# ---- the protocol --------------------------------------------------------------------
@pytest.mark.slow
def test_layouts_identical_across_methods_and_batches(evaluation):
    res = evaluation.results
    for m in ("dwa", "random"):
        np.testing.assert_array_equal(res[m]["start_pos_ned"], res["ppo"]["start_pos_ned"])
        np.testing.assert_array_equal(res[m]["paths_ned"][:, 0], res["ppo"]["paths_ned"][:, 0])
    # A second evaluation (other methods, other call) sees the same layouts, and layout i
    # does not depend on the batch it is drawn in.
    again = ENV.layouts(7, N, PARAMS)
    for a, b in zip(
        jax.tree_util.tree_leaves(evaluation.layouts), jax.tree_util.tree_leaves(again), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    part = ENV.layouts(7, 5, PARAMS, start=10)
    np.testing.assert_array_equal(
        np.asarray(part.obstacles_ned), np.asarray(again.obstacles_ned)[10:15]
    )
    # The tuning layouts are other layouts.
    tune = ENV.layouts(7, N, PARAMS, start=ev.TUNE_START)
    assert not np.allclose(np.asarray(tune.obstacles_ned), np.asarray(again.obstacles_ned))


def test_every_episode_has_one_outcome_and_shares_sum_to_one(evaluation):
    for m in ("ppo", "dwa", "random"):
        res, s = evaluation.results[m], evaluation.report["methods"][m]
        assert set(np.unique(res["outcome"])) <= {
            task.SUCCESS,
            task.COLLISION,
            task.OUT_OF_AREA,
            task.TIMEOUT,
        }
        assert sum(s[o] for o in ev.OUTCOMES) == pytest.approx(1.0)
        assert sum(s["counts"].values()) == N
        for o in ev.OUTCOMES:
            lo, hi = s["ci95"][o]
            assert 0.0 <= lo <= s[o] <= hi <= 1.0


def test_done_mask_freezes_finished_episodes(evaluation):
    for m in ("ppo", "dwa", "random"):
        res = evaluation.results[m]
        steps, paths = res["steps"], res["paths_ned"]
        assert np.all((steps >= 1) & (steps <= CFG.max_steps))
        seg = np.linalg.norm(np.diff(paths, axis=1), axis=-1)  # (B, T)
        for i in range(N):
            # One step length per decision while running, nothing once done.
            np.testing.assert_allclose(seg[i, : steps[i]], CFG.step_length_m, rtol=1e-4)
            assert np.all(seg[i, steps[i] :] == 0.0)
        np.testing.assert_allclose(res["path_length_m"], steps * CFG.step_length_m, rtol=1e-4)
        # Timeouts are exactly the episodes that used every step.
        assert np.all((res["outcome"] == task.TIMEOUT) == (steps == CFG.max_steps))


def test_success_statistics_and_oracle_consistency(evaluation):
    s = evaluation.report["methods"]["dwa"]
    res = evaluation.results["dwa"]
    ok = res["outcome"] == task.SUCCESS
    assert ok.any(), "the paper-form DWA should cross some of 24 layouts"
    assert s["success_steps"] == pytest.approx(res["steps"][ok].mean())
    # Minimum clearance of a successful episode: positive (it never touched an obstacle).
    assert s["success_min_clearance_m"] > 0.0
    for m in ("ppo", "dwa", "random"):
        assert evaluation.report["methods"][m]["success_on_unsolvable"] == 0
    assert evaluation.report["methods"]["oracle"]["solvable"] == evaluation.report["solvable"]


def test_kinematic_oracle_in_the_evaluation(evaluation):
    """oracle-kinematic: the share of layouts the vehicle's own moves cross, and every
    method's success over them. Every layout a method crossed here (calm water, the true
    pose) is one the kinematic oracle crosses: that success was such a plan (the search keeps
    one state per cell and heading, so this holds on these 24 layouts, not as a theorem)."""
    rep = evaluation.report
    kin_share = rep["methods"]["oracle-kinematic"]["solvable"]
    assert kin_share == rep["kinematic_solvable"]
    lo, hi = rep["methods"]["oracle-kinematic"]["ci95"]["solvable"]
    assert lo <= kin_share <= hi
    n_kin = round(kin_share * N)
    for m in ("ppo", "dwa", "random"):
        s = rep["methods"][m]
        n_ok = s["counts"]["success"]
        assert s["success_on_kinematic"] == pytest.approx(n_ok / n_kin)
    assert "crossable by the vehicle's moves" in ev.markdown_table(rep)


def test_ppo_rollout_is_greedy_on_the_exported_weights(evaluation, policy_file):
    from jaxrov.export import NumpyPolicy

    pol = NumpyPolicy.load(policy_file)
    res = evaluation.results["ppo"]
    # Replay layout 0 with the NumPy runtime: same actions, same path.
    obs, state = ENV.reset_to_layout(
        jax.tree_util.tree_map(lambda x: x[0], evaluation.layouts), PARAMS
    )
    key = jax.random.PRNGKey(0)
    step = jax.jit(ENV.step_env)
    for t in range(min(15, int(res["steps"][0]))):
        a = int(pol.act(np.asarray(obs)))
        obs, state, _, _, _ = step(key, state, np.int32(a), PARAMS)
        np.testing.assert_allclose(np.asarray(state.pos_ned), res["paths_ned"][0, t + 1], atol=1e-4)


# ---- the oracle ----------------------------------------------------------------------
def _wall_of_obstacles(gap_centre_removed: bool, radius: float):
    """Ten circles across the corridor at 12 m north, centres 1, 3, ..., 19 m east."""
    east = np.arange(1.0, 20.0, 2.0)
    obs = np.stack([np.full(10, 12.0), east], axis=-1)
    radii = np.full(10, radius)
    if gap_centre_removed:  # move the circle at 9 m east out of the way
        obs[4] = (2.0, 1.0)
        radii[4] = 0.2
    return obs[None], radii[None]


@pytest.mark.parametrize(
    "removed, radius, expected",
    [
        (False, 1.2, False),  # inflated radius 1.7 > half the spacing: a closed wall
        (True, 1.2, True),  # one circle removed: a 0.6 m gap between inflated circles
        (True, 1.52, False),  # the gap is gone (inflated 2.02 > 2 m half-distance)
        (True, 1.45, True),  # a 0.1 m gap: narrow, still open on a 0.05 m grid
    ],
)
def test_oracle_blocked_and_open_corridors(removed, radius, expected):
    obs, radii = _wall_of_obstacles(removed, radius)
    start = np.array([[1.0, 10.0]])
    res = 0.05 if radius == 1.45 else oracle.DEFAULT_RESOLUTION_M
    assert bool(oracle.solvable(CFG, start, obs, radii, res)[0]) is expected


def test_oracle_free_space_matches_the_geometry_kernel(evaluation):
    lay = jax.tree_util.tree_map(lambda x: np.asarray(x)[:3], evaluation.layouts)
    free = oracle.free_space(CFG, lay.obstacles_ned, lay.obstacle_radii_m)
    centres, _, shape = oracle.cell_centres(CFG, oracle.DEFAULT_RESOLUTION_M)
    assert free.shape == (3,) + shape == (3, 250, 200)
    clear = grid.circle_clearance(
        centres.reshape(-1, 2)[None],
        np.asarray(lay.obstacles_ned)[:, None],
        np.asarray(lay.obstacle_radii_m)[:, None] + CFG.safety_radius_m,
    )
    np.testing.assert_array_equal(free.reshape(3, -1), clear > 0)


# ---- tuned DWA -----------------------------------------------------------------------
def test_tuning_picks_the_better_setting():
    # alpha = 0 has no goal attraction: it wanders until it times out or leaves.
    sweep = [dict(alpha=0.0, beta=1.0), dict(), dict(alpha=0.0, beta=2.0)]
    best, report = ev.tune_dwa(ENV, PARAMS, seed=7, num_layouts=N, sweep=sweep)
    assert report["settings"] == 3 and report["tuning_indices"][0] == ev.TUNE_START
    assert report["best"]["alpha"] == 1.0
    assert best.describe() == dwa.paper_params(CFG).describe()
    assert report["top"][0]["success"] >= report["top"][-1]["success"]


def test_tuned_setting_round_trips_through_its_description():
    p = dwa.make_params(
        CFG, beta=4.0, margin_m=0.5, clear_max_m=1.0, boundary=True, distances_m=[2.0]
    )
    q = ev.params_from_description(CFG, json.loads(json.dumps(p.describe())))
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    with pytest.raises(ValueError, match="not a DWA setting"):
        ev.params_from_description(CFG, {"alpha": 1.0})


# ---- command line --------------------------------------------------------------------
def test_cli_json_schema_and_plots(tmp_path, policy_file, capsys):
    out = tmp_path / "report.json"
    plots = tmp_path / "plots"
    tuned = tmp_path / "tuned.json"
    ev.save_tuned(
        str(tuned), CFG, {"params": dwa.make_params(CFG, beta=4.0, distances_m=[2.0]).describe()}
    )
    cli_eval.main(
        [
            "--methods",
            "ppo,dwa,dwa-tuned,random,oracle",
            "--policy",
            str(policy_file),
            "--episodes",
            str(N),
            "--seed",
            "7",
            "--json",
            str(out),
            "--plots",
            str(plots),
            "--tuned",
            str(tuned),
        ]
    )
    text = capsys.readouterr().out
    assert "| Method | Success % | Collisions % | Out-of-area % | Timeout %" in text
    assert "| DWA (paper form) |" in text and "8 / 76 / 16" in text and "55 / 17 / 28" in text
    rep = json.loads(out.read_text())
    keys = {"episodes", "seed", "seed_kind", "track", "obstacles", "methods", "solvable"}
    assert set(rep) == keys | {"planners_map"} and rep["track"] == "map-free"  # the paper's
    assert rep["planners_map"] == "the whole map"  # the paper's DWA knows the map
    assert (rep["episodes"], rep["seed"], rep["obstacles"]) == (N, 7, 10)
    assert rep["seed_kind"] == "design"
    assert 0.0 <= rep["solvable"] <= 1.0
    assert set(rep["methods"]) == {"ppo", "dwa", "dwa-tuned", "random", "oracle"}
    for m in ("ppo", "dwa", "dwa-tuned", "random"):
        s = rep["methods"][m]
        assert sum(s[o] for o in ev.OUTCOMES) == pytest.approx(1.0)
        for o in ev.OUTCOMES:
            assert 0.0 <= s[o] <= 1.0
            lo, hi = s["ci95"][o]
            assert 0.0 <= lo <= s[o] <= hi <= 1.0
        assert s["seconds"] > 0
    assert rep["methods"]["dwa-tuned"]["params"]["distances_m"] == [2.0]
    for f in ("outcomes.png", "trajectories.png"):
        assert (plots / f).stat().st_size > 10_000


def test_cli_finds_the_latest_run(tmp_path, policy_file):
    runs = tmp_path / "runs"
    for i, name in enumerate(("old", "new")):
        (runs / name).mkdir(parents=True)
        p = random_weights_policy(runs / name / "policy.npz", seed=i)
        os.utime(p, (1_000_000 + i, 1_000_000 + i))
    assert find_policy(None, str(runs)) == str(runs / "new" / "policy.npz")
    assert find_policy(str(runs / "old"), str(runs)) == str(runs / "old" / "policy.npz")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--methods", "ppo,dwa,astar"], "unknown"),
        (["--compare", "dwa", "--methods", "dwa"], "not both"),
        (["--episodes", "0", "--methods", "dwa"], "--episodes"),
        (["--seed", "-1", "--methods", "dwa"], "--seed"),
        (["--json", "/no/such/folder/r.json", "--methods", "dwa"], "does not exist"),
    ],
)
def test_cli_rejects_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli_eval.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_errors_come_before_any_compilation(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("compiled before checking the arguments")

    monkeypatch.setattr(ev, "evaluate", boom)
    with pytest.raises(SystemExit, match="none found under"):
        cli_eval.main(["--compare", "dwa", "--runs-dir", str(tmp_path / "empty")])
    with pytest.raises(SystemExit, match="policy file not found"):
        cli_eval.main(["--policy", str(tmp_path / "missing.npz")])
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(SystemExit, match="not a readable policy"):
        cli_eval.main(["--policy", str(bad)])
    with pytest.raises(SystemExit, match="--obstacles 200"):
        cli_eval.main(["--methods", "dwa", "--obstacles", "200"])
    cache = tmp_path / "tuned.json"
    cache.write_text("{}")
    with pytest.raises(SystemExit, match="not a tuned-DWA cache"):
        cli_eval.main(["--methods", "dwa-tuned", "--tuned", str(cache)])
    ev.save_tuned(str(cache), CFG, {"params": dwa.paper_params(CFG).describe()})
    with pytest.raises(SystemExit, match="tuned for another task .n_obstacles 10 vs 15"):
        cli_eval.main(["--methods", "dwa-tuned", "--tuned", str(cache), "--obstacles", "15"])


# ---- robustness sweeps (issue 12) -------------------------------------------------------
@pytest.mark.slow
def test_sweep_cli_json_schema_plots_and_common_random_numbers(tmp_path, policy_file, capsys):
    out, plots, tuned = tmp_path / "sweep.json", tmp_path / "plots", tmp_path / "tuned.json"
    ev.save_tuned(str(tuned), CFG, {"params": dwa.make_params(CFG, beta=4.0).describe()})
    argv = ["--methods", "ppo,dwa-tuned,dwa-tuned-truth,dwa,random,oracle-kinematic"]
    argv += ["--policy", str(policy_file)]
    argv += ["--seed", "7", "--episodes", "12", "--obstacles", "5,10", "--tuned", str(tuned)]
    argv += ["--sweep", "position_noise_std_m=0,1.0", "--sweep", "current_max_mps=0,0.3"]
    argv += ["--estimator", "passthrough", "--json", str(out), "--plots", str(plots)]
    cli_eval.main(argv)
    text = capsys.readouterr().out
    assert "| obstacles | position_noise_std_m | current_max_mps | solvable % | crossable" in text
    rep = json.loads(out.read_text())
    assert (rep["episodes"], rep["seed"]) == (12, 7)
    assert (rep["estimator_source"], rep["estimator_params"]) == ("passthrough", None)
    conds = rep["conditions"]
    assert len(conds) == 2 * 2 * 2
    assert [(c["obstacles"], c["position_noise_std_m"], c["current_max_mps"]) for c in conds][
        :3
    ] == [
        (5, 0.0, 0.0),
        (5, 0.0, 0.3),
        (5, 1.0, 0.0),
    ]
    for c in conds:
        assert 0.0 <= c["solvable"] <= 1.0 and 0.0 <= c["kinematic_solvable"] <= 1.0
        assert set(c["methods"]) == {"ppo", "dwa-tuned", "dwa-tuned-truth", "dwa", "random"}
        for s in c["methods"].values():
            keys = set(ev.SWEEP_KEYS) | {"success_on_kinematic"}
            assert keys <= set(s) and keys <= set(s["ci95"])
            assert sum(s[o] for o in ev.OUTCOMES) == pytest.approx(1.0)
    assert (plots / "robustness.png").stat().st_size > 10_000
    # The noiseless condition with K obstacles is today's K-obstacle evaluation exactly
    # (same layouts, the estimate is the truth), and the estimate-fed DWA equals the
    # truth-fed one there; under 1 m noise they part.
    for k in (5, 10):
        today = ev.evaluate(["dwa"], episodes=12, seed=7, obstacles=k, log=lambda *a: None)
        c0 = next(c for c in conds if c["obstacles"] == k and c["position_noise_std_m"] == 0.0)
        if c0["current_max_mps"] == 0.0:
            assert c0["methods"]["dwa"]["counts"] == today.report["methods"]["dwa"]["counts"]
            assert c0["solvable"] == today.report["solvable"]
    calm = [c for c in conds if c["position_noise_std_m"] == 0.0]
    for c in calm:
        assert c["methods"]["dwa-tuned"]["counts"] == c["methods"]["dwa-tuned-truth"]["counts"]


def test_sweep_estimator_is_the_one_the_policy_was_trained_with():
    """A sweep's Kalman filter is the policy file's recorded one (as the vehicle flies it),
    else the defaults; a bad recorded value is refused, naming the field."""
    from types import SimpleNamespace

    from jaxrov import estimator as E

    trained = SimpleNamespace(meta={"estimator": {"fix_std_m": 0.7, "adapt_rate": 0.1}})
    p, src = ev.sweep_estimator("kalman", trained)
    assert src == "policy" and float(p.fix_std_m) == pytest.approx(0.7)
    assert (
        float(p.adapt_rate) == pytest.approx(0.1) and p.step_std_m == E.EstimatorParams().step_std_m
    )
    for policy in (None, SimpleNamespace(meta={})):
        assert ev.sweep_estimator("kalman", policy) == (E.EstimatorParams(), "defaults")
    assert ev.sweep_estimator("passthrough", trained) == (None, "passthrough")
    with pytest.raises(ValueError, match="policy meta 'estimator'.fix_std_m must lie in"):
        ev.sweep_estimator("kalman", SimpleNamespace(meta={"estimator": {"fix_std_m": -1}}))
    with pytest.raises(ValueError, match="estimator must be one of"):
        ev.sweep_estimator("ekf", trained)
    rep = {"estimator_source": src, "estimator_params": {"fix_std_m": 0.7}}
    assert ev._estimator_label(rep) == " (the policy's, fix sigma 0.7 m at the start)"


def test_sweep_conditions_and_parsing():
    assert ev.parse_sweep("current_max_mps=0,0.2") == ("current_max_mps", [0.0, 0.2])
    for bad, msg in [
        ("current_max_mps", "NAME=v1"),
        ("warp=1,2", "unknown disturbance"),
        ("fix_noise_std_m=-1", ">= 0"),
        ("outlier_prob=2", "probability"),
        ("obstacles=5,10", "--obstacles"),
        ("speed_factor=a", "numbers"),
    ]:
        with pytest.raises(ValueError, match=msg):
            ev.parse_sweep(bad)
    from jaxrov import disturbance as D

    conds = ev.sweep_conditions(D.make_params(), [5, 20], [("current_max_mps", [0.0, 0.2])])
    assert [c[0] for c in conds] == [
        {"obstacles": 5, "current_max_mps": 0.0},
        {"obstacles": 5, "current_max_mps": 0.2},
        {"obstacles": 20, "current_max_mps": 0.0},
        {"obstacles": 20, "current_max_mps": 0.2},
    ]
    assert list(conds[3][1].current_speed_mps) == [0.0, pytest.approx(0.2)]
    assert list(conds[3][1].obstacle_count) == [20, 20]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--methods", "dwa", "--obstacles", "5,x"], "--obstacles"),
        (["--methods", "dwa", "--sweep", "warp=1"], "unknown disturbance"),
        (["--methods", "dwa-tuned-truth"], "sweeps only"),
        (["--methods", "oracle-kinematic", "--kinematic-resolution", "0"], "--kinematic-res"),
        (["--methods", "dwa", "--plan-uncertainty-gain", "-1"], "--plan-uncertainty-gain"),
        (["--methods", "dwa", "--plan-uncertainty-gain", "nan"], "--plan-uncertainty-gain"),
    ],
)
def test_sweep_cli_rejects_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli_eval.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_crossings_of_layouts_the_oracle_blocks_are_counted_not_fatal():
    """The oracle can miss a passage narrower than its cells (a policy threaded one at 20
    obstacles): such a success is reported as ``success_on_unsolvable`` and kept out of
    ``success_on_solvable``, the share over the layouts the oracle certifies."""
    outcome = np.array([task.SUCCESS, task.SUCCESS, task.COLLISION, task.SUCCESS])
    result = {
        "outcome": outcome,
        "path_length_m": np.ones(4, np.float32),
        "steps": np.full(4, 20),
        "min_clearance_m": np.ones(4, np.float32),
    }
    solvable = np.array([True, True, True, False])
    s = ev.summarise(result, solvable)
    assert s["success"] == 0.75 and s["success_on_unsolvable"] == 1
    assert s["success_on_solvable"] == pytest.approx(2 / 3)
    assert ev.summarise(result, np.ones(4, bool))["success_on_unsolvable"] == 0


@pytest.mark.slow
def test_ppo_through_the_viability_filter(policy_file):
    """ppo+plan: the random-weights policy through the viability filter, stepping the
    evaluation's environment on its layouts: no collision and no exit on a layout the vehicle
    can cross (the filter's guarantee with the true pose), where the bare policy mostly
    fails; the report carries the filter's counters and its table."""
    from jaxrov.export import NumpyPolicy

    rep = ev.evaluate(
        ["ppo", "ppo+plan", "oracle-kinematic"],
        episodes=6,
        seed=7,
        policy=NumpyPolicy.load(policy_file),
        log=lambda *a: None,
    ).report
    s = rep["methods"]["ppo+plan"]
    assert rep["kinematic_solvable"] == 1.0  # these six layouts are crossable
    assert s["success"] == 1.0 and s["success_on_kinematic"] == 1.0
    assert rep["methods"]["ppo"]["success"] < 0.5
    assert 0 < s["override_rate"] < 1 and s["uncertified_rate"] == 0.0
    assert s["decisions"] >= s["counts"]["success"] and s["searches_per_decision"] > 0
    assert "| PPO + viability filter |" in ev.markdown_table(rep)


@pytest.mark.slow
def test_ppo_plan_in_a_sweep_plans_from_the_estimate(policy_file):
    """ppo+plan and ppo+plan+shield in a robustness sweep: from the Kalman estimate under
    noisy fixes and a current, on the layouts and draws of the other methods. Kept plans
    are dropped when the next estimate moves them into trouble; the shielded one reports the
    shield's interventions too; both end in a collision or an exit less often than the bare
    policy (random weights here), the planner alone crossing more often too (the shielded one
    may hold instead: a timeout is its price, as in the README)."""
    from jaxrov.export import NumpyPolicy

    rep = ev.evaluate_sweep(
        ["ppo", "ppo+plan", "ppo+plan+shield"],
        episodes=4,
        seed=7,
        sweeps=[("position_noise_std_m", [0.5]), ("current_max_mps", [0.2])],
        policy=NumpyPolicy.load(policy_file),
        log=lambda *a: None,
    )
    c = rep["conditions"][0]["methods"]
    plan, both = c["ppo+plan"], c["ppo+plan+shield"]
    assert plan["invalidated_rate"] > 0 and plan["decisions"] > 0
    assert plan["uncertainty_gain"] == ev.PLAN_UNCERTAINTY_GAIN
    assert "intervention_rate" in both and "intervention_rate" not in plan
    unsafe = {m: c[m]["collision"] + c[m]["out_of_area"] for m in c}
    assert unsafe["ppo+plan"] < unsafe["ppo"] and unsafe["ppo+plan+shield"] < unsafe["ppo"]
    assert plan["success"] > c["ppo"]["success"]
    json.dumps(rep)
