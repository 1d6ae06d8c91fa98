"""The vehicle loop over many missions in a named harbour: what ``deploy.run --sim`` flies.

    python benchmarks/deploy_missions.py --policy P [--harbour rough] [--missions 20]
        [--obstacles 10] [--seed 1000] [--arms default+shield] [--time-scale 5] [--json OUT]

Mission ``i`` is the evaluation's layout ``i`` of ``--seed`` (a test seed by default:
:func:`jaxrov.eval.seed_kind`) with ``--obstacles`` obstacles, written as a mission (the
example mission's timeouts and geofence, its obstacles virtual) and flown by
:func:`jaxrov.deploy.sim.simulated_run`, the code ``python -m jaxrov.deploy.run --sim
--sim-harbour H --sim-seed i`` runs, in harbour ``H`` of :data:`jaxrov.disturbance.HARBOURS`
(latency included). ``--sensed`` moves the obstacles into the simulated water (``sim.obstacles``:
none virtual), where only a sonar policy's simulated Ping360 finds them. Per arm (see
``benchmarks/deploy_harbour.py``): missions at the gate, true
collisions (the simulator's own track within the safety radius of an obstacle: the task's
collision, which the loop never sees), the loop's exit codes, and the estimate's error.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import importlib.resources
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from deploy_harbour import one_run  # noqa: E402

from jaxrov import disturbance  # noqa: E402
from jaxrov.deploy.mission import mission_from_dict  # noqa: E402
from jaxrov.export import NumpyPolicy  # noqa: E402


def missions_from_layouts(
    policy, n: int, obstacles: int, seed: int, sensed: bool = False
) -> list[dict]:
    """The evaluation's layouts ``0 .. n - 1`` of ``seed`` as mission dicts (JAX, once);
    ``sensed``: the obstacles in the simulated water only (``sim.obstacles``), none virtual."""
    from jaxrov.env import CorridorEnv

    config = dataclasses.replace(
        policy.config.without_noise_knobs(), n_obstacles=obstacles, candidates_per_obstacle=96
    )
    lay = CorridorEnv(config, pool_size=0).layouts(seed, n)
    res = importlib.resources.files("jaxrov.deploy").joinpath("missions", "example.json")
    base = json.loads(res.read_text())
    for k in ("site_transform", "comment"):
        base.pop(k, None)
    out = []
    for i in range(n):
        d = json.loads(json.dumps(base))
        d["name"] = f"seed{seed}-layout{i}"
        d["workspace_ned"] = [list(map(float, c)) for c in config.workspace_ned]
        d["gate_width_m"] = float(config.gate_width_m)
        d["safety_radius_m"] = float(config.safety_radius_m)
        d["obstacles"] = [
            {"ned": [float(x) for x in o], "radius_m": float(r)}
            for o, r in zip(
                np.asarray(lay.obstacles_ned[i]), np.asarray(lay.obstacle_radii_m[i]), strict=True
            )
        ]
        d["sim"] = {
            "start_ned": [float(x) for x in np.asarray(lay.start_pos_ned[i])],
            "start_heading_deg": float(np.degrees(float(lay.start_heading_rad[i]))),
        }
        if sensed:
            d["sim"]["obstacles"], d["obstacles"] = d["obstacles"], []
        out.append(d)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", required=True, help="policy.npz")
    ap.add_argument("--harbour", choices=tuple(disturbance.HARBOURS), default="rough")
    ap.add_argument("--missions", type=int, default=20)
    ap.add_argument("--obstacles", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1000, help="layout seed (default: a test seed)")
    ap.add_argument("--arms", default="default+shield", help="comma list (deploy_harbour.py)")
    ap.add_argument("--time-scale", type=float, default=5.0)
    ap.add_argument(
        "--sensed",
        action="store_true",
        help="the obstacles in the simulated water only, none virtual: a sonar policy must "
        "find them with its simulated Ping360 (issue 34)",
    )
    ap.add_argument("--json", help="write every run here")
    a = ap.parse_args(argv)
    if not 1 <= a.missions <= 1000:
        ap.error(f"--missions must be 1..1000, got {a.missions}")
    from jaxrov.eval import seed_kind

    policy = NumpyPolicy.load(a.policy)
    harbour = disturbance.harbour(a.harbour)
    if a.sensed and policy.config.sonar is None:
        ap.error("--sensed needs a sonar policy: nothing else on board can see the obstacles")
    dicts = missions_from_layouts(policy, a.missions, a.obstacles, a.seed, a.sensed)
    runs = []
    for arm in a.arms.split(","):
        for i, d in enumerate(dicts):
            m = mission_from_dict(d, d["name"])
            r = one_run(m, policy, harbour, i, arm, a.time_scale, a.harbour)
            gap = r.get("true_min_gap_m", np.inf)
            r["true_collision"] = bool(gap < m.safety_radius_m)
            r["mission"] = d["name"]
            runs.append(r)
            print(
                f"{arm:>16} {d['name']:>18}: {r['exit_name']:<15} gate {r['gate']!s:<5} "
                f"true gap {gap:5.2f} m{'  COLLISION' if r['true_collision'] else ''}",
                flush=True,
            )
    print()
    summary = {}
    for arm in a.arms.split(","):
        rs = [r for r in runs if r["arm"] == arm]
        err = np.concatenate([r.get("est_err_m", []) for r in rs])
        summary[arm] = {
            "missions": len(rs),
            "gate": sum(r["gate"] for r in rs),
            "true_collisions": sum(r["true_collision"] for r in rs),
            "exits": dict(collections.Counter(r["exit_name"] for r in rs)),
            "est_err_m_mean": float(err.mean()) if len(err) else None,
            "est_err_m_p90": float(np.percentile(err, 90)) if len(err) else None,
        }
        s = summary[arm]
        print(
            f"{arm}: {s['gate']}/{s['missions']} at the gate, {s['true_collisions']} true "
            f"collisions, exits {s['exits']}, |estimate - truth| mean {s['est_err_m_mean']:.2f} m"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {
                    "policy": a.policy,
                    "harbour": a.harbour,
                    "obstacles": a.obstacles,
                    "obstacles_where": "the simulated water (sonar)" if a.sensed else "virtual",
                    "seed": a.seed,
                    "seed_kind": seed_kind(a.seed),
                    "time_scale": a.time_scale,
                    "summary": summary,
                    "runs": runs,
                },
                f,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
