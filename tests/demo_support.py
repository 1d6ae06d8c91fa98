"""Shared by the deployment and twin tests: the demo policy (an imitation fit in NumPy,
cached in pytest's cache under a hash of every module that produces it) and a small mission
for the twin."""

import hashlib
import json

from jaxrov.deploy.mission import mission_from_dict
from jaxrov.export import save_policy
from jaxrov.task import CorridorConfig

MISSION = {
    "name": "twin-small",
    "workspace_ned": [[0, 0], [0, 12], [14, 12], [14, 0]],
    "gate_width_m": 6.0,
    "obstacles": [{"ned": [6.0, 6.5], "radius_m": 1.2}],
    "depth_m": 1.0,
    # generous setup timeouts (mission s): at time scale 10 on a loaded CI machine
    # heartbeat_lost_s at its bound (10 mission s, 1 s of wall time at 10x): these missions
    # are not about the heartbeat, and 3 s (0.3 s of wall time) failed on a loaded host
    "timeouts": {
        "heartbeat_wait_s": 30,
        "command_s": 10,
        "hold_max_s": 10,
        "max_duration_s": 80,
        "heartbeat_lost_s": 10,
    },
    "sim": {"start_ned": [1, 6], "start_heading_deg": 0},
}


def mission(**kw):
    d = json.loads(json.dumps(MISSION))
    d.update(kw)
    return mission_from_dict(d, "twin-test-mission")


def demo_policy_path(request, tmp_path_factory) -> str:
    """The imitation demo policy file (jaxrov.imitation, ~3 s), cached in pytest's cache
    under a hash of the fit's settings and of every module that shapes the file: the
    fitter, the rules, the geometry, the format."""
    import jaxrov.export
    import jaxrov.grid
    import jaxrov.imitation
    import jaxrov.task

    kw = dict(seed=0, samples=12000, epochs=8, dagger_rounds=2)
    h = hashlib.sha256(repr(kw).encode())
    for mod in (jaxrov.imitation, jaxrov.task, jaxrov.grid, jaxrov.export):
        with open(mod.__file__, "rb") as f:
            h.update(f.read())
    try:
        cache = request.config.cache.mkdir("jaxrov-deploy")
    except Exception:  # noqa: BLE001 - no cache (e.g. -p no:cacheprovider)
        cache = tmp_path_factory.mktemp("policy")
    path = cache / f"imitation-{h.hexdigest()[:16]}.npz"
    if not path.exists():
        config = CorridorConfig()
        layers, mean, var, _ = jaxrov.imitation.fit_imitation_policy(config, **kw)
        save_policy(path, layers, mean, var, config, info={"kind": "imitation-demo"})
    return str(path)
