"""The vehicle's Ping360 over the Ping protocol (jaxrov.deploy.ping360) against the simulated
device (jaxrov.deploy.sim_ping360) on loopback UDP: the map it builds, and every bad input
the loop must hold on (a silent sonar, a device that is not a Ping360, a stuck head, a range
changed mid-mission, malformed messages, a stale map)."""

import numpy as np
import pytest

from jaxrov import sonar as S
from jaxrov import task
from jaxrov.deploy.ping360 import Ping360Link, SonarFault, SonarMapper, device_angle
from jaxrov.deploy.sim_ping360 import SimPing360

CFG = task.CorridorConfig(sonar_range_m=12.0, grid_directions_rad=task.ROBUST_GRID_DIRECTIONS_RAD)
G = CFG.sonar
POSE = (np.array([4.0, 10.0], np.float32), 0.0)
CENTRES, RADII = np.array([[10.0, 10.0]], np.float32), np.array([1.0], np.float32)


@pytest.fixture
def rig(request):
    fault, after = getattr(request, "param", (None, 0))
    sim = SimPing360(G, lambda: POSE, CENTRES, RADII, fault=fault, fault_after=after).start()
    link = Ping360Link.udp(*sim.address, G, timeout_s=0.3)
    clock = {"t": 0.0}
    mapper = SonarMapper(link, G, clock=lambda: clock["t"], stale_s=1.0)
    yield sim, link, mapper, clock
    sim.stop()


def test_the_mapper_builds_the_map_from_the_device_and_the_grid_sees_the_obstacle(rig):
    sim, link, mapper, clock = rig
    for _decision in range(3):
        for _ in range(G.pings):
            assert mapper.ping_next() is not None
        clock["t"] += 2.0
        m, reason = mapper.fresh_map(clock["t"] - 1.0, *POSE)
        assert reason is None
    assert sim.pings == mapper.pings == 3 * G.pings
    occ = np.argwhere(m > S.OCCUPIED_LOGODDS) * G.resolution_m + np.asarray(G.map_origin)
    near_face = occ[(np.abs(occ[:, 1] - 10.0) < 1.0) & (occ[:, 0] > 7.0) & (occ[:, 0] < 10.0)]
    assert len(near_face) >= 2  # the obstacle's face, 9 m north
    obs = task.observe(CFG, POSE[0], np.float32(POSE[1]), None, None, sonar_map=m)
    grid = obs[2 : 2 + int(np.prod(CFG.grid_shape))].reshape(10, 17)
    assert grid[5:, 8].all() and not grid[:3, 8].any()  # straight ahead: blocked from ~4.5 m


def test_the_device_angle_wraps_round_the_turn():
    assert device_angle(-10.0) == 390 and device_angle(10.0, mount_offset_grad=200) == 210


@pytest.mark.parametrize(
    "rig, match",
    [
        (("silent", 0), "silent"),
        (("imposter", 0), "not a Ping360"),
        (("stuck", 0), "stopped turning"),
        (("range", 2), "range changed mid-mission"),
        (("malformed", 2), "malformed"),
    ],
    indirect=["rig"],
)
def test_each_bad_reply_is_a_fault_and_the_map_goes_stale(rig, match):
    sim, link, mapper, clock = rig
    before = mapper.map.copy()
    with pytest.raises(SonarFault, match=match):
        for _ in range(6):
            link.ping(float(S.head_angles_grad(G, np.int32(_))[0]), 0.0)
    # the mapper remembers it and the loop is told not to fly on the map
    for _ in range(6):
        mapper.ping_next()
    clock["t"] = 0.5
    m, reason = mapper.fresh_map(clock["t"], *POSE)
    assert m is None and reason.startswith("sonar:")
    np.testing.assert_array_equal(mapper.map, before)


def test_a_sonar_that_stops_answering_leaves_a_stale_map(rig):
    sim, link, mapper, clock = rig
    for _ in range(10):
        mapper.ping_next()
    assert mapper.fresh_map(0.5, *POSE)[1] is None
    clock["t"] = 3.0  # no ping since 0 s
    m, reason = mapper.fresh_map(3.0, *POSE)
    assert m is None and "no ping for 3.0 s" in reason
    m, reason = SonarMapper(link, G).fresh_map(0.0, *POSE)
    assert m is None and "no ping yet" in reason
