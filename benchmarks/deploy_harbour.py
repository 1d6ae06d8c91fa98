"""The vehicle loop in a rough harbour, with and without the state estimator.

    python benchmarks/deploy_harbour.py --policy P --runs 10 [--harbour rough] [--time-scale 5]

N seeded runs of ``deploy.run --sim`` (in-process: :func:`jaxrov.deploy.sim.simulated_run`,
the bundled example mission unless ``--mission``) per arm; arm ``off`` is passthrough (the
estimate is the accepted fix), ``default`` the :mod:`jaxrov.estimator` defaults stepping once
per decision, ``default@P`` the same stepping every P seconds; ``+shield`` adds the vehicle's
shield (:func:`jaxrov.deploy.shielding.make_filter`, as ``deploy.run`` by default) and
``+plan`` the viability filter before it (``deploy.run --plan``), e.g. ``default+plan+shield``.
Without ``+shield`` no action filter runs (the loop alone). The same seeds, hence the same
harbour episodes (noise level, current, speed factor...), in every arm. Per arm: exit codes,
gate reached, and at every decision |estimate - truth| and |raw fix - truth| (the truth is
the simulator's, at the fix's vehicle time stamp; the loop never sees it), and the true
smallest gap to an obstacle's edge. Without ``--policy``: the imitation demo policy (fitted,
~10 s). Prints a table; ``--json`` writes everything.
"""

from __future__ import annotations

import argparse
import importlib.resources
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from jaxrov import disturbance  # noqa: E402
from jaxrov.deploy.estimate import VehicleEstimator  # noqa: E402
from jaxrov.deploy.loop import LoopOptions  # noqa: E402
from jaxrov.deploy.mission import load_mission, mission_from_dict, sim_start  # noqa: E402
from jaxrov.deploy.sim import SimParams, simulated_run  # noqa: E402
from jaxrov.export import NumpyPolicy  # noqa: E402


def truth_at(sim, stamps):
    """True (n, e) at each vehicle time stamp (the sim's physics track)."""
    tr = np.array([(t - sim._boot_s + sim.clock_offset_s, n, e) for t, n, e, *_ in sim.track])
    i = np.clip(np.searchsorted(tr[:, 0], stamps), 1, len(tr) - 1)
    t0, t1 = tr[i - 1, 0], tr[i, 0]
    w = np.clip((np.asarray(stamps) - t0) / np.maximum(t1 - t0, 1e-9), 0.0, 1.0)[:, None]
    return tr[i - 1, 1:] * (1 - w) + tr[i, 1:] * w


def action_filter(arm, mission, policy):
    """The arm's action filter: ``+shield`` and/or ``+plan`` after the estimator's name."""
    from jaxrov.deploy.mission import check_policy_compatible

    parts = arm.split("+")
    unknown = set(parts[1:]) - {"shield", "plan"}
    if unknown:
        raise SystemExit(f"error: arm {arm!r}: unknown filter(s) {sorted(unknown)}")
    config = check_policy_compatible(mission, policy)
    shield_filter = None
    if "shield" in parts[1:]:
        from jaxrov.deploy.shielding import make_filter

        shield_filter = make_filter(policy, config, mission)
    if "plan" in parts[1:]:
        from jaxrov.deploy.planning import PlanThenShield, make_stage

        return PlanThenShield(make_stage(config, mission), shield_filter)
    return shield_filter


def one_run(mission, policy, harbour, seed, arm, time_scale, sonar_harbour=None):
    filt = action_filter(arm, mission, policy)
    arm_est = arm.split("+")[0]
    start, heading = sim_start(mission)
    params = SimParams(
        start_ned=(start[0], start[1], mission.depth_m or 0.0),
        start_heading_rad=heading,
        harbour=harbour,
        seed=seed,
    )
    if arm_est == "off":
        est = "off"
    else:
        period = mission.decision_period_s
        if "@" in arm_est:
            period = float(arm_est.split("@")[1])
        est = VehicleEstimator(VehicleEstimator.for_mission({}, mission, "default").params, period)
    recs = []
    t0 = time.monotonic()
    result, sim, runner = simulated_run(
        mission,
        policy,
        time_scale=time_scale,
        params=params,
        options=LoopOptions(arm=True, verbose=False, log_telemetry=False),
        subscribers=[recs.append],
        estimator=est,
        join_timeout_s=5.0,
        action_filter=filt,
        sonar_harbour=sonar_harbour,
    )
    dec = [r for r in recs if r["kind"] == "decision" and r.get("fix_stamp_s") is not None]
    plans = [r for r in recs if r["kind"] == "plan"]
    shields = [r for r in recs if r["kind"] == "shield"]
    out = {
        "seed": seed,
        "arm": arm,
        "exit_code": int(result.exit_code),
        "exit_name": result.exit_code.name,
        "reason": result.reason,
        "gate": bool(result.gate_reached),
        "decisions": result.decisions,
        "wall_s": time.monotonic() - t0,
        "fix_noise_std_m": float(sim.episode.fix_noise_std_m),
        "current_mps": float(np.hypot(*np.asarray(sim.episode.current_mean_ned_mps))),
        "plan_overrides": sum(bool(r["overridden"]) for r in plans),
        "shield_interventions": sum(bool(r["intervened"]) for r in shields),
        "shield_stops": sum(not r["any_safe"] for r in shields),
    }
    if dec:
        stamps = np.array([r["fix_stamp_s"] for r in dec])
        truth = truth_at(sim, stamps)
        raw = np.array([r["pos_ned"][:2] for r in dec], np.float64)
        est_p = np.array([r["estimate"]["pos_ned"] for r in dec], np.float64)
        out["raw_err_m"] = np.linalg.norm(raw - truth, axis=1).tolist()
        out["est_err_m"] = np.linalg.norm(est_p - truth, axis=1).tolist()
        out["pos_std_m"] = [r["estimate"]["pos_std_m"] for r in dec]
    track = np.array([r[1:3] for r in sim.track])
    # the virtual obstacles and the simulated water's own (a sonar-only mission's)
    centres = np.concatenate([mission.obstacles, mission.sim_obstacles])
    radii = np.concatenate([mission.radii, mission.sim_radii])
    if len(radii):
        gaps = np.linalg.norm(track[:, None] - centres[None], axis=-1) - radii
        out["true_min_gap_m"] = float(gaps.min())
    sonar = [r for r in recs if r["kind"] == "sonar"]
    if sonar:
        out["sonar_holds"] = sum("hold" in r for r in sonar)
        out["pings"] = max((r.get("pings", 0) for r in sonar), default=0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", help="policy.npz (default: fit the imitation demo policy)")
    ap.add_argument("--mission", help="mission JSON (default: the bundled example)")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--harbour", choices=("rough", "moderate"), default="rough")
    ap.add_argument(
        "--arms",
        default="off,default",
        help="comma list: off, default, default@P, each optionally +shield and/or +plan",
    )
    ap.add_argument("--time-scale", type=float, default=5.0)
    ap.add_argument(
        "--obstacle-stop-m",
        type=float,
        help="override the mission's geofence.obstacle_stop_m (default: the mission's)",
    )
    ap.add_argument("--json", help="write every run here")
    a = ap.parse_args(argv)
    mission = load_mission(a.mission)
    if a.obstacle_stop_m is not None:  # the same mission with another stop distance
        if a.mission:
            with open(a.mission) as f:
                raw = json.load(f)
        else:
            res = importlib.resources.files("jaxrov.deploy").joinpath("missions", "example.json")
            raw = json.loads(res.read_text())
        raw.setdefault("geofence", {})["obstacle_stop_m"] = a.obstacle_stop_m
        mission = mission_from_dict(raw, f"{mission.source}, obstacle_stop_m {a.obstacle_stop_m}")
    if a.policy:
        policy = NumpyPolicy.load(a.policy)
    else:
        from jaxrov.export import save_policy
        from jaxrov.imitation import fit_imitation_policy
        from jaxrov.task import CorridorConfig

        path = "/tmp/jaxrov-deploy-harbour-demo.npz"
        if not os.path.exists(path):
            c = CorridorConfig()
            layers, mean, var, _ = fit_imitation_policy(
                c, seed=0, samples=12000, epochs=8, dagger_rounds=2
            )
            save_policy(path, layers, mean, var, c, info={"kind": "imitation-demo"})
        policy = NumpyPolicy.load(path)
    if a.harbour == "rough":
        harbour = disturbance.robust_params()
    else:  # moderate: the rough preset's kinds of disturbance at about half its levels
        harbour = disturbance.replace(
            disturbance.robust_params(),
            fix_noise_std_m=(0.1, 0.3),
            bias_std_m=(0.0, 0.15),
            outlier_prob=(0.0, 0.03),
            dropout_prob=(0.0, 0.05),
            current_speed_mps=(0.0, 0.15),
            speed_factor=(0.9, 1.1),
        )
    arms = [x.strip() for x in a.arms.split(",") if x.strip()]
    runs = []
    for seed in range(a.seed0, a.seed0 + a.runs):
        for arm in arms:
            r = one_run(mission, policy, harbour, seed, arm, a.time_scale)
            runs.append(r)
            print(
                f"seed {seed:3d} {arm:>12}: exit {r['exit_code']:2d} {r['exit_name']:<15} "
                f"sigma {r['fix_noise_std_m']:.2f} m current {r['current_mps']:.2f} m/s "
                f"decisions {r['decisions']:3d} min gap {r.get('true_min_gap_m', math.nan):.2f} m "
                f"est err {np.mean(r.get('est_err_m', [math.nan])):.2f} raw "
                f"{np.mean(r.get('raw_err_m', [math.nan])):.2f}",
                flush=True,
            )
    print(
        f"\nharbour {a.harbour}, {a.runs} seeds, time scale {a.time_scale}, obstacle_stop_m "
        f"{mission.obstacle_stop_m}, load {os.getloadavg()}"
    )
    print(
        "| arm | gate reached | exits | mean abs(estimate - truth) | mean abs(raw fix - truth) "
        "| true smallest gap | plan overrides | shield interventions / stops |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for arm in arms:
        rs = [r for r in runs if r["arm"] == arm]
        exits = {}
        for r in rs:
            exits[r["exit_code"]] = exits.get(r["exit_code"], 0) + 1
        est = np.concatenate([r.get("est_err_m", []) for r in rs])
        raw = np.concatenate([r.get("raw_err_m", []) for r in rs])
        ex = ", ".join(f"{k}: {v}" for k, v in sorted(exits.items()))
        gate = sum(r["gate"] for r in rs)
        gap = min((r.get("true_min_gap_m", math.inf) for r in rs), default=math.inf)
        print(
            f"| {arm} | {gate}/{len(rs)} | {ex} | {est.mean():.3f} m (n {len(est)}) | "
            f"{raw.mean():.3f} m | {gap:.2f} m | {sum(r['plan_overrides'] for r in rs)} | "
            f"{sum(r['shield_interventions'] for r in rs)} / "
            f"{sum(r['shield_stops'] for r in rs)} |"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "runs": runs}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
