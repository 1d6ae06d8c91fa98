"""The two tracks (issue 32): the map-free world's memory of what the grid has sensed, the
planners with the same information (``cue-sensed``, ``dwa-path``), and the results page."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrov import disturbance as D
from jaxrov import dwa, grid, presets, task
from jaxrov import env as env_mod
from jaxrov import eval as ev
from jaxrov import methods as M

KNOWN = task.CorridorConfig(**presets.PRESET_ENV["robust"])
MAPFREE = task.CorridorConfig(**presets.PRESET_ENV["robust-mapfree"])


def test_the_grid_senses_what_lies_in_its_reach_only():
    pos, heading = np.array([5.0, 10.0], np.float32), np.float32(0.0)  # facing north
    obstacles = np.array([[10.0, 10.0], [0.0, 10.0], [30.0, 10.0], [10.0, 10.0]], np.float32)
    radii = np.array([1.0, 1.0, 1.0, 0.0], np.float32)  # ahead, behind, too far, parked
    seen = task.sensed(MAPFREE, pos, heading, obstacles, radii)
    assert seen.tolist() == [True, False, False, False]
    seen_jx = task.sensed(MAPFREE, jnp.asarray(pos), jnp.asarray(heading), obstacles, radii)
    assert np.asarray(seen_jx).tolist() == seen.tolist()
    kept, r = D.known_obstacles(obstacles, radii, seen)
    assert r.tolist() == [1.0, 0.0, 0.0, 0.0] and kept[1].tolist() == list(D.PARKED_NED)


def test_the_map_free_world_remembers_what_it_has_sensed():
    env = env_mod.CorridorEnv(dataclasses.replace(MAPFREE, n_obstacles=20), pool_size=0)
    params = env.default_params.replace(sensed_map=True)
    layout = jax.tree.map(lambda x: x[0], env.layouts(1000, 1, params))
    _, state = env.reset_to_layout(layout, params)
    step = jax.jit(env.step_env)
    counts = [int(state.sensed.sum())]
    for i in range(12):
        prev = state.sensed
        _, state, _, done, _ = step(jax.random.PRNGKey(i), state, 3, params)
        assert bool(jnp.all(state.sensed >= prev))  # a memory: never forgets
        counts.append(int(state.sensed.sum()))
        if bool(done):
            break
    assert counts[-1] > counts[0] and counts[-1] <= 20
    # the known-map world has no memory: the planners know the map
    _, s2 = env.reset_to_layout(layout, env.default_params)
    assert s2.sensed is None
    assert env_mod.known_obstacles(s2)[0] is s2.obstacles_ned


def test_cue_sensed_with_everything_sensed_is_the_cue_follower():
    """With the whole map sensed, the sensed map's follower chooses as ``cue`` does on the
    known map: the same field, cues and tie-break, planned at the decision."""
    n = 12
    known = env_mod.CorridorEnv(dataclasses.replace(KNOWN, n_obstacles=n), pool_size=0)
    free = env_mod.CorridorEnv(dataclasses.replace(MAPFREE, n_obstacles=n), pool_size=0)
    p_known = known.default_params
    p_free = free.default_params.replace(sensed_map=True)
    layouts = known.layouts(0, 6, p_known)
    cue, sensed = M.cue_policy(known.config), M.cue_sensed_policy(free.config)
    for i in range(6):
        lay = jax.tree.map(lambda x: x[i], layouts)  # noqa: B023
        obs_k, s_k = known.reset_to_layout(lay, p_known)
        _, s_f = free.reset_to_layout(lay.replace(field=None), p_free)
        s_f = s_f.replace(sensed=jnp.ones(n, bool))
        assert int(sensed(None, None, s_f)) == int(cue(None, obs_k, s_k))
    with pytest.raises(ValueError, match="map-free track"):
        run = M.Run(known.config, known, p_known, layouts, jax.random.PRNGKey(0))
        M.REGISTRY["cue-sensed"].policy(run)


def test_dwa_path_reads_its_goal_from_the_field():
    c = dataclasses.replace(KNOWN, n_obstacles=3)
    obstacles = jnp.asarray([[12.0, 10.0], [5.0, 3.0], [20.0, 15.0]], jnp.float32)
    radii = jnp.asarray([2.0, 1.0, 1.0], jnp.float32)
    field = task.path_field(c, obstacles, radii)
    p = dwa.paper_params(c)
    pos, h = jnp.asarray([8.0, 10.0]), jnp.float32(0.0)
    t = dwa.cost_terms(p, c, pos, h, obstacles, radii, field, c)
    want = grid.path_field_at(field, t["x_pred"], c.workspace, c.path_field_resolution_m, True)
    np.testing.assert_allclose(t["c_goal"], want)
    straight = dwa.cost_terms(p, c, pos, h, obstacles, radii)
    assert not np.allclose(straight["c_goal"], t["c_goal"])
    assert len(dwa.path_sweep(c)) == 96
    assert all(s["boundary"] for s in dwa.path_sweep(c))


def _fake(success, collision, n=2000):
    k, j = round(success * n), round(collision * n)
    return {
        "success": success,
        "collision": collision,
        "ci95": {
            "success": list(ev.wilson_interval(k, n)),
            "collision": list(ev.wilson_interval(j, n)),
        },
    }


def test_the_results_table_says_where_the_policy_does_not_beat_a_planner():
    report = {
        "track": "known-map",
        "seed": 1000,
        "seed_kind": "test",
        "episodes": 2000,
        "estimator": "kalman",
        "sweeps": {"harbour": ["calm", "rough"]},
        "methods": ["ppo", "cue", "dwa-tuned", "ppo-truth"],
        "conditions": [
            {"obstacles": 10, "harbour": "calm", "solvable": 1.0, "methods": {
                "ppo": _fake(0.99, 0.01), "cue": _fake(0.999, 0.0),
                "dwa-tuned": _fake(0.90, 0.09), "ppo-truth": _fake(0.99, 0.01)}},
            {"obstacles": 10, "harbour": "rough", "solvable": 1.0, "methods": {
                "ppo": _fake(0.90, 0.09), "cue": _fake(0.70, 0.29),
                "dwa-tuned": _fake(0.89, 0.10), "ppo-truth": _fake(0.99, 0.01)}},
        ],
    }  # fmt: skip
    table = ev.results_table(report)
    assert "Track **known-map**" in table and "(a test seed)" in table
    rows = table.splitlines()[4:]
    assert rows[0].endswith("| behind Cue follower (known map) |")
    assert rows[1].endswith("| tied with DWA (tuned) |")
    assert "99.0 [" in rows[0] and " · 1.0 [" in rows[0]
    page = ev.results_page([report], command="python -m jaxrov.eval ...")
    assert page.startswith("# Results") and "## known-map" in page


@pytest.mark.slow
def test_a_map_free_sweep_plans_on_the_sensed_map(tmp_path):
    from jaxrov.cli import eval as cli_eval

    md = tmp_path / "page.md"
    rep = cli_eval.main(
        ["--world", "robust-mapfree", "--methods", "cue-sensed,dwa-path,dwa-tuned"]
        + ["--obstacles", "10", "--sweep", "harbour=typical", "--episodes", "8"]
        + ["--tune-layouts", "4", "--markdown", str(md)]
    )
    assert rep["track"] == "map-free"
    assert rep["tuning_path"]["tuned_on"] == "the known map's field"
    assert "Track **map-free**" in md.read_text()
    assert "--markdown" in md.read_text()  # the command that made it
    with pytest.raises(SystemExit):
        cli_eval.main(["--world", "robust", "--methods", "cue", "--markdown", str(md)])
