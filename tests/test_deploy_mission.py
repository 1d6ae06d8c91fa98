"""Mission files: validation, policy compatibility, and observation parity with the env."""

import copy
import dataclasses
import json

import numpy as np
import pytest

from jaxrov import task
from jaxrov.deploy.loop import decide
from jaxrov.deploy.mission import (
    MissionError,
    check_policy_compatible,
    load_mission,
    mission_from_dict,
    sim_start,
)
from jaxrov.export import NumpyPolicy
from jaxrov.imitation import save_constant_policy
from jaxrov.task import CorridorConfig

BASE = {
    "workspace_ned": [[0, 0], [0, 20], [25, 20], [25, 0]],
    "gate_width_m": 8.0,
    "obstacles": [{"ned": [8, 10], "radius_m": 1.5}, {"ned": [15, 5], "radius_m": 1.0}],
    "depth_m": None,
}


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return NumpyPolicy.load(save_constant_policy(tmp_path_factory.mktemp("p") / "policy.npz"))


def with_(**kw):
    d = copy.deepcopy(BASE)
    d.update(kw)
    return d


def test_bundled_example_loads_and_fits_a_default_policy(policy):
    m = load_mission()
    assert len(m.obstacles_ned) > 0 and m.depth_m is not None
    config = check_policy_compatible(m, policy)
    assert config.observation_size == policy.observation_size == 84
    start, heading = sim_start(m)
    assert np.allclose(start, (1.0, 10.0)) and heading == 0.0


@pytest.mark.parametrize(
    "patch,match",
    [
        ({"workspace_ned": [[0, 0], [0, 20], [25, 20]]}, "4 corners"),
        ({"workspace_ned": [[0, 0], [0, 20], [5, 10], [25, 0]]}, "convex"),
        ({"entry_side": 5}, "entry_side"),
        ({"exit_side": 1}, "opposite"),
        ({"obstacles": [{"ned": [1, 2, 3], "radius_m": 1}]}, r"obstacles\[0\]\.ned"),
        ({"obstacles": [{"ned": [1, 2], "radius_m": -1}]}, "radius_m"),
        ({"obstacles": [{"ned": [1, 2]}]}, "radius_m"),
        ({"speed_mps": float("nan")}, "speed_mps"),
        ({"setpoint_rate_hz": 2}, "3 s"),
        ({"telemetry_rate_hz": 0.5}, "stale"),
        (
            {"timeouts": {"telemetry_stale_s": 2.0, "heartbeat_lost_s": 2.0}},
            "shorter than heartbeat_lost_s",
        ),
        ({"timeouts": {"telemetry_stale": 1.0}}, "unknown timeouts"),
        ({"gate_width_m": 30.0}, "exit side"),
        ({"speed_mps": 2.0}, "max_vehicle_speed_mps"),
        ({"depth": 2.0}, "unknown mission field"),
        ({"sim": {"start_ned": [1]}}, "sim.start_ned"),
        ({"sim": {"obstacles": [{"ned": [1, 2], "radius_m": 0}]}}, r"sim\.obstacles\[0\]\.rad"),
        ({"sim": {"obstacles": {"ned": [1, 2]}}}, "sim.obstacles must be a list"),
        ({"sim": {"rocks": []}}, "sim must be"),
    ],
)
def test_invalid_missions_are_refused_with_the_field_named(patch, match):
    with pytest.raises(MissionError, match=match):
        mission_from_dict(with_(**patch), "m.json")


def test_the_simulated_water_holds_obstacles_the_vehicle_does_not_know():
    m = mission_from_dict(
        with_(obstacles=[], sim={"obstacles": [{"ned": [9, 7], "radius_m": 1.2}]}), "m.json"
    )
    assert m.obstacles.shape == (0, 2)  # nothing virtual: the vehicle is told of nothing
    np.testing.assert_allclose(m.sim_obstacles, [[9, 7]])
    np.testing.assert_allclose(m.sim_radii, [1.2])
    assert mission_from_dict(with_(), "m.json").sim_obstacles.shape == (0, 2)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(MissionError, match="not found"):
        load_mission(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(MissionError, match="not valid JSON"):
        load_mission(bad)
    good = tmp_path / "good.json"
    good.write_text(json.dumps(BASE))
    assert load_mission(good).name == "good"


def test_entry_side_reorders_the_corners():
    m = mission_from_dict(with_(entry_side=1))
    # side 1 (corner 1 -> 2) becomes side 0: the east side is the entry
    assert m.workspace_ned[0] == (0.0, 20.0) and m.workspace_ned[1] == (25.0, 20.0)
    start, heading = sim_start(m)
    assert start[1] == pytest.approx(19.0) and heading == pytest.approx(-np.pi / 2)


def test_incompatible_policy_is_refused(policy, tmp_path):
    m = mission_from_dict(with_(speed_mps=0.8))
    with pytest.raises(MissionError, match="step length"):
        check_policy_compatible(m, policy)
    m = mission_from_dict(with_(safety_radius_m=0.8))
    with pytest.raises(MissionError, match="safety_radius_m"):
        check_policy_compatible(m, policy)
    other = CorridorConfig(ray_angles_rad=tuple(np.radians(np.arange(0, 360, 45))))
    p2 = NumpyPolicy.load(save_constant_policy(tmp_path / "p2.npz", other))
    m = mission_from_dict(BASE)
    assert check_policy_compatible(m, p2).observation_size == other.observation_size
    p2.spec = dict(p2.spec, action_angles_rad=[-0.5, 0.0, 0.5])  # a file whose spec disagrees
    with pytest.raises(MissionError, match="action_angles_rad"):
        check_policy_compatible(m, p2)


def test_observation_parity_with_the_jax_environment(policy):
    """The deploy observation (NumPy, from telemetry) equals the env's for the same state."""
    import jax
    import jax.numpy as jnp

    from jaxrov.env import CorridorEnv, EnvParams, EnvState

    m = mission_from_dict(with_(workspace_ned=[[0, 0], [1, 18], [24, 20], [25, -1]]))
    config = check_policy_compatible(m, policy)
    env = CorridorEnv(config, pool_size=0)
    params = EnvParams(config=config)
    rng = np.random.default_rng(0)
    n = 32
    pos = rng.uniform([1, 1], [23, 17], size=(n, 2)).astype(np.float32)
    heading = rng.uniform(-np.pi, np.pi, size=n).astype(np.float32)
    pos[0], heading[0] = (5.0, 10.0), 0.0  # heading straight at obstacle 0
    state = EnvState(
        pos_ned=jnp.asarray(pos),
        heading_rad=jnp.asarray(heading),
        obstacles_ned=jnp.broadcast_to(jnp.asarray(m.obstacles), (n, 2, 2)),
        obstacle_radii_m=jnp.broadcast_to(jnp.asarray(m.radii), (n, 2)),
        current_ned_mps=jnp.zeros((n, 2)),
        progress=jnp.zeros(n),
        milestones_done=jnp.zeros((n, len(config.milestones)), bool),
        step_count=jnp.zeros(n, jnp.int32),
        episode_return=jnp.zeros(n),
    )
    ref = np.asarray(jax.jit(jax.vmap(env.observe, (0, None)), static_argnums=1)(state, params))
    occupied = 0
    for i in range(n):
        d = decide(policy, config, m.obstacles, m.radii, pos[i], heading[i])
        assert d.obs.shape == ref[i].shape == (config.observation_size,)
        np.testing.assert_allclose(d.obs, ref[i], atol=1e-5)
        occupied += int(d.obs[2:72].sum() > 0)
        want = (heading[i] + config.action_angles_rad[d.action] + np.pi) % (2 * np.pi) - np.pi
        assert d.target_heading_rad == pytest.approx(float(want), abs=1e-6)
    assert occupied >= 3  # the comparison covers occupied grid cells, not only empty ones


def test_corridor_config_keeps_the_policy_rules(policy):
    m = mission_from_dict(with_(gate_width_m=6.0))
    config = m.corridor_config(policy.config)
    base = policy.config
    for f in (
        "action_angles_rad",
        "grid_distances_m",
        "ray_angles_rad",
        "safety_radius_m",
        "ray_max_m",
    ):
        assert getattr(config, f) == getattr(base, f)
    assert config.gate_width_m == 6.0
    assert dataclasses.replace(config).workspace_ned == m.workspace_ned


def test_a_policy_observing_its_sigma_gets_the_vehicles_and_a_mismatch_is_refused(tmp_path):
    cfg = CorridorConfig(observe_pos_std=True)
    sigma_policy = NumpyPolicy.load(save_constant_policy(tmp_path / "s.npz", cfg))
    m = mission_from_dict(with_())
    config = check_policy_compatible(m, sigma_policy)
    assert config.observe_pos_std and config.observation_size == 85
    pos, heading = np.asarray([5.0, 10.0]), 0.0
    d = decide(sigma_policy, config, m.obstacles, m.radii, pos, heading, pos_std_m=0.6)
    assert d.obs[-1] == pytest.approx(0.6 / 2.0) and d.pos_std_m == 0.6
    plain = task.observe(
        CorridorConfig(), pos.astype(np.float32), np.float32(0.0), m.obstacles, m.radii
    )
    np.testing.assert_array_equal(d.obs[:-1], plain)
    # a policy file whose spec says otherwise than the config it is flown with is refused
    forged = copy.copy(sigma_policy)
    forged.spec = {**config.observation_spec(), "observe_pos_std": None}
    with pytest.raises(MissionError, match="observ"):
        check_policy_compatible(m, forged)
