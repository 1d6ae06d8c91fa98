"""jaxrov.rollout: the host-stepped rollout is the scan's rollout, decision for decision."""

import jax
import numpy as np
import pytest

from jaxrov import disturbance as D
from jaxrov import estimator as E
from jaxrov import eval as ev
from jaxrov import rollout
from jaxrov.env import CorridorEnv
from jaxrov.task import CorridorConfig


@pytest.mark.slow
def test_a_host_stage_that_keeps_the_proposals_gives_the_scan_s_episodes():
    """Same keys, same draws: with noisy fixes, a current and random actions (each drawn from
    the rollout's key), a stage that returns the proposals reproduces :func:`rollout` exactly;
    it is handed the view for the live episodes only, and the loop stops once all are done."""
    config = CorridorConfig(n_obstacles=10)
    env = CorridorEnv(config, pool_size=0)
    dist = D.make_params(obstacle_count=10, fix_noise_std_m=(0.5, 0.5), current_speed_mps=0.2)
    params = env.with_disturbance(env.default_params, dist, E.EstimatorParams())
    layouts = env.layouts(3, 8, params)
    key = jax.random.PRNGKey(3)
    pol = ev.random_policy(config)
    want = jax.jit(lambda lay, k: rollout.rollout(pol, env, params, lay, k))(layouts, key)
    calls = []

    def stage(proposals, live, steps, view):
        (pos,) = view
        assert pos.shape == (8, 2) and np.all(steps[live] == len(calls))
        calls.append(int(live.sum()))
        return proposals

    got = rollout.rollout_host(pol, stage, env, params, layouts, key, lambda s: (s.pos_ned,))
    for k in ("outcome", "steps", "return", "path_length_m", "min_clearance_m"):
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]), err_msg=k)
    assert len(calls) == int(np.max(want["steps"])) and calls[-1] >= 1
    assert calls == sorted(calls, reverse=True)
