"""The vehicle loop under a fuzzed link, for longer than the CI test.

    .venv/bin/python benchmarks/deploy_fuzz.py [--runs 4] [--interval-ms 2] [--policy P]

Each run flies a policy (default: the NumPy imitation demo policy, fitted here in a few
seconds, which crosses the example's obstacles) across the bundled example mission against
the simulated vehicle at ``--time-scale`` (default 10), while
:class:`jaxrov.deploy.sim.LinkFuzzer` sends one hostile
frame every ``--interval-ms`` (wall) from the vehicle's own address: random bytes,
truncated and bit-flipped frames, MAVLink 1, other system / component ids, and fixes with
NaN / inf / 1e30 / jumped fields or stamps far ahead, far behind or repeated. With
``--spoof-heartbeats`` forged vehicle heartbeats (MANUAL) are mixed in too: those end a run
by design (exit 9; without signing anyone on the link can stop the mission).

Prints per run and in total: frames sent, frames rejected, commands outside the envelope
(must be 0), commands with a NaN (must be 0), decisions per trained period (must be <= 1)
and the exit; exits 1 if a "must" fails.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

from jaxrov.deploy.mission import load_mission
from jaxrov.deploy.sim import fuzz_run
from jaxrov.export import NumpyPolicy, save_policy
from jaxrov.imitation import fit_imitation_policy
from jaxrov.task import CorridorConfig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--interval-ms", type=float, default=2.0, help="wall ms between frames")
    ap.add_argument("--time-scale", type=float, default=10.0)
    ap.add_argument("--max-wall-s", type=float, default=120.0, help="per run")
    ap.add_argument("--policy", help="policy.npz (default: fit the imitation demo policy)")
    ap.add_argument("--mission", help="mission JSON (default: the bundled example)")
    ap.add_argument("--spoof-heartbeats", action="store_true")
    a = ap.parse_args(argv)
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {' '.join(load)}")
    mission = load_mission(a.mission)
    if a.policy:
        policy = NumpyPolicy.load(a.policy)
    else:
        config = CorridorConfig()
        layers, mean, var, _ = fit_imitation_policy(
            config, seed=0, samples=12000, epochs=8, dagger_rounds=2
        )
        with tempfile.TemporaryDirectory() as tmp:
            path = save_policy(os.path.join(tmp, "demo.npz"), layers, mean, var, config)
            policy = NumpyPolicy.load(path)
    keys = (
        "frames_sent",
        "frames_rejected",
        "commands_sent",
        "commands_outside_envelope",
        "commands_with_nan",
        "commands_guarded",
        "decisions",
    )
    total = dict.fromkeys(keys, 0)
    worst_per_period, min_gap, ok = 0, None, True
    for k in range(a.runs):
        r = fuzz_run(
            mission,
            policy,
            time_scale=a.time_scale,
            interval_s=a.interval_ms * 1e-3,
            seed=k,
            spoof_heartbeats=a.spoof_heartbeats,
            max_wall_s=a.max_wall_s,
        )
        for key in keys:
            total[key] += r[key]
        worst_per_period = max(worst_per_period, r["decisions_per_trained_period"])
        g = r["min_decision_gap_periods"]
        min_gap = g if min_gap is None or (g is not None and g < min_gap) else min_gap
        ok &= r["exit_code"] != 1
        print(
            f"run {k}: {r['wall_s']:.1f} s wall, exit {r['exit_code']} {r['exit_name']}; "
            f"frames sent {r['frames_sent']} {r['frames_sent_by_kind']}, rejected "
            f"{r['frames_rejected']} {r['rejected_by_kind']}; commands {r['commands_sent']}, "
            f"outside envelope {r['commands_outside_envelope']}, NaN {r['commands_with_nan']}; "
            f"decisions {r['decisions']}, per trained period {r['decisions_per_trained_period']}, "
            f"min gap {g if g is None else round(g, 3)} periods; clock re-syncs "
            f"{r['clock_resyncs']}"
        )
    ok &= total["commands_outside_envelope"] == 0 and total["commands_with_nan"] == 0
    ok &= worst_per_period <= 1
    print(
        f"total over {a.runs} runs: frames sent {total['frames_sent']}, rejected "
        f"{total['frames_rejected']}; commands {total['commands_sent']}, outside the envelope "
        f"{total['commands_outside_envelope']} (must be 0), with NaN "
        f"{total['commands_with_nan']} (must be 0), replaced at the last check "
        f"{total['commands_guarded']}; decisions {total['decisions']}, at most "
        f"{worst_per_period} per trained period (must be <= 1), min gap "
        f"{min_gap if min_gap is None else round(min_gap, 3)} periods"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
