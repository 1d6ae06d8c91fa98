"""``python -m jaxrov.deploy.report LOG``: the digital-twin picture of one mission.

Draws the vehicle's track (accepted telemetry) over the shadow simulation's (the same
policy on the same mission from the same start, in the training rules), with the workspace,
the gate and the virtual obstacles (true and inflated by the safety radius), in a map view
(east to the right, north up). Prints the simulation-reality deviation statistics:

* ``step_deviation_m``: distance between the vehicle at decision k and the shadow after
  k - 1 steps (mean / max / final over the decisions both have);
* ``path_deviation_m``: distance from each vehicle fix to the shadow's polyline (mean / p95 /
  max), which does not care about timing;
* ``action_agreement``: fraction of decisions where the vehicle's action equals the shadow's
  at the same step (meaningful while the two tracks are close);
* both outcomes, decision counts and path lengths;
* ``shield``: the safety shield's decisions, interventions and stops without a safe action
  (``shield`` records; marked on the figure);
* ``plan`` (``deploy.run --plan``): the viability filter's decisions, overrides, uncertified
  decisions, kept plans dropped and searches out of time (``plan`` records);
* the state estimate against the raw fix (:mod:`jaxrov.deploy.estimate`): ``estimator``
  (mode, source, filter gate counts, mean 1-sigma), and the deviation from the shadow of the
  raw fix and of the estimate at each decision (``raw_fix_step_deviation_m``,
  ``estimate_step_deviation_m``, and the same to the shadow's polyline: ``*_path_deviation_m``);
* with the simulator's truth log (``--truth``; ``deploy.run --sim`` writes
  ``sim_truth.jsonl`` beside the mission log, found by default): ``truth_error_m``, the
  distance of the raw fix and of the estimate at each decision from the true position at
  the fix's vehicle time stamp, and the true track on the figure. The vehicle side never
  reads this file.

The figure shows the shadow, the accepted telemetry, the raw fix and the estimate at each
decision, and the true track when a truth log is given.
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np

from jaxrov import grid
from jaxrov.deploy import cli
from jaxrov.deploy.log import read_log


def _point_to_polyline(points, line) -> np.ndarray:
    """Distance ``(P,)`` from each point ``(P, 2)`` to the polyline ``(L, 2)``."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    line = np.asarray(line, np.float64).reshape(-1, 2)
    if len(line) == 1:
        return np.linalg.norm(points - line[0], axis=1)
    return grid.point_segment_distance(points, line)


def _path_length(p) -> float:
    p = np.asarray(p, np.float64).reshape(-1, 2)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def _stats(x) -> dict:
    x = np.asarray(x, np.float64)
    return {
        "mean": float(x.mean()),
        "p95": float(np.percentile(x, 95)),
        "max": float(x.max()),
        "n": int(len(x)),
    }


def read_truth(path) -> dict:
    """The simulator's truth log: ``{"header", "track" (T, 3) [stamp_s, n, e], "usbl"}``."""
    rows = read_log(path)
    if not rows or rows[0].get("kind") != "truth_start":
        raise ValueError(f"{path} is not a simulator truth log (no 'truth_start' record)")
    track = np.array(
        [[r["stamp_s"], *r["pos_ned"][:2]] for r in rows if r["kind"] == "track"], np.float64
    ).reshape(-1, 3)
    return {
        "header": rows[0],
        "track": track,
        "usbl": [r for r in rows if r["kind"] == "usbl"],
    }


def truth_at(truth: dict, stamps) -> np.ndarray:
    """True (n, e) ``(K, 2)`` at vehicle time stamps (linear between physics samples)."""
    tr = truth["track"]
    stamps = np.asarray(stamps, np.float64)
    i = np.clip(np.searchsorted(tr[:, 0], stamps), 1, len(tr) - 1)
    t0, t1 = tr[i - 1, 0], tr[i, 0]
    w = np.clip((stamps - t0) / np.maximum(t1 - t0, 1e-9), 0.0, 1.0)[:, None]
    return tr[i - 1, 1:] * (1 - w) + tr[i, 1:] * w


def summarise(records: list[dict], truth: dict | None = None) -> dict:
    """Deviation statistics of a mission log (see the module docstring); ``truth``: a
    :func:`read_truth` result."""
    by = {}
    for r in records:
        by.setdefault(r["kind"], []).append(r)
    if "start" not in by:
        raise ValueError("not a mission log: no 'start' record")
    tel = np.array(
        [
            r["pos_ned"][:2]
            for r in by.get("telemetry", [])
            if r.get("accepted") and r["pos_ned"][0] is not None
        ],
        np.float64,
    ).reshape(-1, 2)
    dec = by.get("decision", [])
    dec_pos = np.array([d["pos_ned"][:2] for d in dec], np.float64).reshape(-1, 2)
    shadow = by.get("shadow", [None])[0]
    end = by.get("end", [{}])[0]
    out = {
        "vehicle_outcome": end.get("exit_name", "unknown (no end record)"),
        "vehicle_decisions": len(dec),
        "vehicle_path_m": _path_length(tel),
    }
    out.update(shield_summary(records))  # shield (issue 13)
    out.update(plan_summary(records))  # the viability filter (--plan)
    est_dec = [d for d in dec if d.get("estimate") is not None]
    est_pos = np.array([d["estimate"]["pos_ned"] for d in est_dec], np.float64).reshape(-1, 2)
    raw_pos = np.array([d["pos_ned"][:2] for d in est_dec], np.float64).reshape(-1, 2)
    info = by["start"][0].get("estimator")
    if info is not None:
        out["estimator"] = {
            "mode": info.get("mode"),
            "source": info.get("source"),
            "gate": end.get("estimator_gate"),
            "mean_pos_std_m": float(np.mean([d["estimate"]["pos_std_m"] for d in est_dec]))
            if est_dec
            else None,
        }
    if truth is not None and est_dec:
        keep = [i for i, d in enumerate(est_dec) if d.get("fix_stamp_s") is not None]
        if keep:
            true = truth_at(truth, [est_dec[i]["fix_stamp_s"] for i in keep])
            out["truth_error_m"] = {
                "raw_fix": _stats(np.linalg.norm(raw_pos[keep] - true, axis=1)),
                "estimate": _stats(np.linalg.norm(est_pos[keep] - true, axis=1)),
            }
    if shadow is None:
        out["shadow_outcome"] = "none (the run ended before the crossing started)"
        return out
    sh = np.asarray(shadow["trajectory_ned"], np.float64)
    out.update(
        shadow_outcome=shadow["outcome"],
        shadow_steps=len(shadow["actions"]),
        shadow_path_m=_path_length(sh),
        shadow_engine=shadow.get("engine"),
    )
    k = min(len(dec_pos), len(sh))
    if k:
        dev = np.linalg.norm(dec_pos[:k] - sh[:k], axis=1)
        out["step_deviation_m"] = {
            "mean": float(dev.mean()),
            "max": float(dev.max()),
            "final": float(dev[-1]),
            "n": int(k),
        }
        acts = [d["action"] for d in dec][: len(shadow["actions"])]
        same = np.asarray(acts) == np.asarray(shadow["actions"][: len(acts)])
        out["action_agreement"] = float(same.mean()) if len(same) else None
    k = min(len(est_pos), len(sh))
    if k:
        out["raw_fix_step_deviation_m"] = _stats(np.linalg.norm(raw_pos[:k] - sh[:k], axis=1))
        out["estimate_step_deviation_m"] = _stats(np.linalg.norm(est_pos[:k] - sh[:k], axis=1))
        out["raw_fix_path_deviation_m"] = _stats(_point_to_polyline(raw_pos, sh))
        out["estimate_path_deviation_m"] = _stats(_point_to_polyline(est_pos, sh))
    if len(tel):
        pd = _point_to_polyline(tel, sh)
        out["path_deviation_m"] = {
            "mean": float(pd.mean()),
            "p95": float(np.percentile(pd, 95)),
            "max": float(pd.max()),
            "n": int(len(pd)),
        }
    return out


def shield_summary(records: list[dict]) -> dict:
    """``{"shield": {decisions, interventions, no_safe_action, max_compute_us,
    max_drift_mps}}`` from the ``shield`` records, or ``{"shield": "off"}`` when the mission
    flew without it. ``max_drift_mps``: the largest drift speed the shield planned with (the
    filter's current estimate, shrunk); None when it planned in calm water throughout."""
    sh = [r for r in records if r["kind"] == "shield"]
    if not sh:
        return {"shield": "off (no shield records)"}
    us = [r["compute_us"] for r in sh if r.get("compute_us") is not None]
    drift = [math.hypot(*r["drift_ned_mps"][:2]) for r in sh if r.get("drift_ned_mps")]
    return {
        "shield": {
            "decisions": len(sh),
            "interventions": sum(1 for r in sh if r.get("intervened")),
            "no_safe_action": sum(1 for r in sh if not r.get("any_safe")),
            "max_compute_us": float(max(us)) if us else None,
            "max_drift_mps": float(max(drift)) if drift else None,
        }
    }


def plan_summary(records: list[dict]) -> dict:
    """``{"plan": {decisions, overrides, uncertified, invalidated, search_timeouts,
    max_compute_us}}`` from the ``plan`` records (:mod:`jaxrov.deploy.planning`), or nothing
    when the mission flew without ``--plan``."""
    pl = [r for r in records if r["kind"] == "plan"]
    if not pl:
        return {}
    us = [r["compute_us"] for r in pl if r.get("compute_us") is not None]
    return {
        "plan": {
            "decisions": len(pl),
            "overrides": sum(1 for r in pl if r.get("overridden")),
            "uncertified": sum(1 for r in pl if not r.get("certified")),
            "invalidated": sum(1 for r in pl if r.get("invalidated")),
            "search_timeouts": sum(int(r.get("search_timeouts") or 0) for r in pl),
            "max_compute_us": float(max(us)) if us else None,
        }
    }


def _plot_shield(ax, records: list[dict], en) -> None:
    """Interventions (orange triangles) and stops without a safe action (black squares)."""
    for marker, colour, label, pick in (
        ("^", "tab:orange", "shield intervened", lambda r: r.get("intervened") and r["any_safe"]),
        ("s", "black", "no safe action: hold", lambda r: not r.get("any_safe")),
    ):
        pts = [r["pos_ned"][:2] for r in records if r["kind"] == "shield" and pick(r)]
        pts = np.array([p for p in pts if p is not None and None not in p], np.float64)
        if len(pts):
            ax.plot(*en(pts.reshape(-1, 2)), marker, color=colour, ms=7, ls="", label=label)


def plot(records: list[dict], out_png: str, truth: dict | None = None) -> str:
    """Write the digital-twin figure (matplotlib Agg) to ``out_png``."""
    # A bare Figure (Agg canvas) instead of pyplot: no global backend switch, so calling
    # this from a notebook leaves its inline plots alone.
    try:
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle, Polygon
    except ImportError as exc:  # the vehicle install (numpy + pymavlink) has no matplotlib
        raise ImportError(
            f"the digital-twin figure needs matplotlib ({exc}): pip install matplotlib (or "
            "'jaxrov[train]'); the statistics, summarise(read_log(path)), need only NumPy"
        ) from None

    from jaxrov.export import config_from_dict

    start = next(r for r in records if r["kind"] == "start")
    config = config_from_dict(start["config"])
    mission = start["mission"]
    ws = np.asarray(config.workspace, np.float64)
    en = lambda p: (np.asarray(p)[..., 1], np.asarray(p)[..., 0])  # map view: x east, y north
    fig = Figure(figsize=(6.5, 7.5))
    ax = fig.subplots()
    ax.add_patch(
        Polygon(
            np.stack(en(ws), axis=-1), closed=True, fill=False, lw=1.5, color="k", label="workspace"
        )
    )
    g = np.asarray(config.gate)
    ax.plot(*en(g), color="tab:green", lw=5, alpha=0.6, label="gate")
    for c, r in zip(mission["obstacles_ned"], mission["obstacle_radii_m"], strict=True):
        ax.add_patch(Circle((c[1], c[0]), r, color="tab:gray", alpha=0.6))
        ax.add_patch(
            Circle((c[1], c[0]), r + config.safety_radius_m, fill=False, ls="--", color="tab:gray")
        )
    shadow = next((r for r in records if r["kind"] == "shadow"), None)
    if shadow is not None:
        sh = np.asarray(shadow["trajectory_ned"])
        ax.plot(
            *en(sh),
            "o-",
            color="tab:orange",
            ms=3,
            lw=1.5,
            label=f"shadow simulation ({shadow['outcome']})",
        )
    tel = np.array(
        [
            r["pos_ned"][:2]
            for r in records
            if r["kind"] == "telemetry" and r.get("accepted") and r["pos_ned"][0] is not None
        ]
    ).reshape(-1, 2)
    end = next((r for r in records if r["kind"] == "end"), {})
    if len(tel):
        ax.plot(
            *en(tel),
            "-",
            color="tab:blue",
            lw=1.5,
            label=f"vehicle ({end.get('exit_name', 'no end record')})",
        )
    decs = [r for r in records if r["kind"] == "decision"]
    dec = np.array([r["pos_ned"][:2] for r in decs]).reshape(-1, 2)
    if len(dec):
        ax.plot(*en(dec), "x", color="tab:blue", ms=5, label="raw fix at each decision")
    est = np.array(
        [r["estimate"]["pos_ned"] for r in decs if r.get("estimate") is not None]
    ).reshape(-1, 2)
    start = next(r for r in records if r["kind"] == "start")
    if len(est) and (start.get("estimator") or {}).get("mode") not in (None, "passthrough"):
        ax.plot(*en(est), "s-", color="tab:purple", ms=3, lw=1.2, label="estimate (decisions)")
    if truth is not None and len(truth["track"]):
        ax.plot(*en(truth["track"][:, 1:]), "--", color="k", lw=0.8, label="true track (sim)")
    _plot_shield(ax, records, en)  # shield (issue 13)
    ax.set_aspect("equal")
    pad = 2.0
    ax.set_xlim(ws[:, 1].min() - pad, ws[:, 1].max() + pad)
    ax.set_ylim(ws[:, 0].min() - pad, ws[:, 0].max() + pad)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{mission.get('name', '')}: vehicle vs shadow simulation")
    ax.legend(loc="lower left", fontsize=8, bbox_to_anchor=(0.0, 1.06), ncol=2)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    return out_png


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if "--serve" in args:  # --- twin (issue 15): the replay page, jaxrov.deploy.twin ---
        from jaxrov.deploy.twin.__main__ import main as twin_main

        return twin_main(["replay", *[x for x in args if x != "--serve"]])
    ap = cli.report_parser()
    a = ap.parse_args(args)
    if not os.path.isfile(a.log):
        print(f"error: log not found: {a.log}", file=sys.stderr)
        return 3
    records = read_log(a.log)
    truth_path = a.truth
    if truth_path is None:
        guess = os.path.join(os.path.dirname(a.log) or ".", "sim_truth.jsonl")
        truth_path = guess if os.path.isfile(guess) else None
    elif not os.path.isfile(truth_path):
        print(f"error: truth log not found: {truth_path}", file=sys.stderr)
        return 3
    try:
        truth = None if truth_path is None else read_truth(truth_path)
        stats = summarise(records, truth)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    out = a.out or os.path.splitext(a.log)[0] + ".png"
    plot(records, out, truth)
    if a.json:
        print(json.dumps(stats, indent=2))
    else:
        for k, v in stats.items():
            if isinstance(v, dict) and all(isinstance(x, dict) for x in v.values()):
                v = "; ".join(
                    f"{kk}: "
                    + ", ".join(
                        f"{a}: {b:.3f}" if isinstance(b, float) else f"{a}: {b}"
                        for a, b in vv.items()
                    )
                    for kk, vv in v.items()
                )
            elif isinstance(v, dict):
                v = ", ".join(
                    f"{kk} {vv:.3f}" if isinstance(vv, float) else f"{kk} {vv}"
                    for kk, vv in v.items()
                )
            elif isinstance(v, float):
                v = f"{v:.3f}"
            print(f"{k:>18}: {v}")
    print(f"figure: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
