"""Deployment latency: per-decision compute, and the reaction to lost telemetry.

    .venv/bin/python benchmarks/deploy_latency.py [--policy runs/x/policy.npz] [--trials 5]

1. Per-decision compute (target <= 1 ms on the companion computer's CPU): the observation
   (:func:`jaxrov.task.observe` on the bundled example mission, 6 virtual obstacles) plus
   the policy's forward pass (``NumpyPolicy.probs``) -- exactly :func:`jaxrov.deploy.loop.decide`
   -- for random states; NumPy only. Measured for the given policy file, or for policies with
   random weights of a few sizes (the cost does not depend on the weights' values).
3. The safety shield's decision (target <= 0.5 ms, NumPy, one core), ``--shield-ks``:
   :class:`jaxrov.deploy.shielding.ShieldFilter` exactly as the vehicle calls it after
   :func:`~jaxrov.deploy.loop.decide`, for each look-ahead ``k``, split by what happened
   (proposal safe: only its subtree is evaluated; intervention: the full tree plus the
   logged mask; no safe action: the same, then hold), and the whole decision + shield.
2. Reaction time from telemetry loss to the stop command (target <= 1.5 s): in real time
   (``--time-scale 1``), the simulated vehicle stops sending telemetry while the loop drives
   it; we measure, on the vehicle's clock, from the freeze (and from the last sample it sent)
   to the first zero-velocity setpoint it receives. The design value is the stale threshold
   (1 s) plus at most one loop pass.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time

import numpy as np

from jaxrov.deploy.loop import decide
from jaxrov.deploy.mission import check_policy_compatible, load_mission
from jaxrov.deploy.sim import simulated_run
from jaxrov.export import NumpyPolicy, save_policy
from jaxrov.imitation import save_constant_policy
from jaxrov.task import CorridorConfig


def random_policy(path, hidden, seed=0):
    config = CorridorConfig()
    rng = np.random.default_rng(seed)
    sizes = [config.observation_size, *hidden, config.num_actions]
    layers = [
        (rng.normal(0, 1 / np.sqrt(i), (i, o)), rng.normal(0, 0.1, o))
        for i, o in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    save_policy(path, layers, rng.uniform(0, 1, sizes[0]), rng.uniform(0.5, 1.5, sizes[0]), config)
    return NumpyPolicy.load(path)


def bench_decision(policy, label, n=3000, seed=0):
    mission = load_mission()
    config = check_policy_compatible(mission, policy)
    rng = np.random.default_rng(seed)
    ws = mission.workspace
    pos = rng.uniform(ws.min(0), ws.max(0), size=(n, 2)).astype(np.float32)
    head = rng.uniform(-np.pi, np.pi, size=n).astype(np.float32)
    for i in range(50):  # warm-up
        decide(policy, config, mission.obstacles, mission.radii, pos[i], head[i])
    t_obs, t_all = [], []
    for i in range(n):
        t0 = time.perf_counter()
        d = decide(policy, config, mission.obstacles, mission.radii, pos[i], head[i])
        t_all.append(time.perf_counter() - t0)
        t1 = time.perf_counter()
        policy.probs(d.obs)
        t_obs.append(time.perf_counter() - t1)
    a, p = np.array(t_all) * 1e6, np.array(t_obs) * 1e6
    print(
        f"  {label:<34} decision mean {a.mean():6.1f} us  p50 {np.median(a):6.1f}  "
        f"p99 {np.percentile(a, 99):6.1f}  max {a.max():7.1f}   (policy alone p50 "
        f"{np.median(p):5.1f} us)"
    )
    return a


def bench_shield(policy, ks, n=600, seed=1):
    """Shield latency per case (see the module docstring, item 3). Returns
    ``{k: {case: microseconds array}}``."""
    from jaxrov import shield
    from jaxrov.deploy.shielding import ShieldFilter

    mission = load_mission()
    config = check_policy_compatible(mission, policy)
    rng = np.random.default_rng(seed)
    ws = mission.workspace
    pos = rng.uniform(ws.min(0), ws.max(0), size=(n, 2)).astype(np.float32)
    head = rng.uniform(-np.pi, np.pi, size=n).astype(np.float32)
    decisions = [decide(policy, config, mission.obstacles, mission.radii, p, h)
                 for p, h in zip(pos, head, strict=True)]  # fmt: skip
    out = {}
    for k in ks:
        f = ShieldFilter(
            config, shield.ShieldConfig(lookahead_steps=k), mission.obstacles, mission.radii,
            stderr=open(os.devnull, "w"),  # noqa: SIM115 - the no-safe message, muted
        )  # fmt: skip
        for d in decisions[:20]:  # warm-up
            f(d)
        cases = {"safe proposal": [], "intervention": [], "no safe action": [], "all": []}
        total = []
        for d in decisions:
            before = (f.interventions, f.no_safe)
            t0 = time.perf_counter()
            f(d)
            dt = (time.perf_counter() - t0) * 1e6
            case = "safe proposal"
            if f.no_safe > before[1]:
                case = "no safe action"
            elif f.interventions > before[0]:
                case = "intervention"
            cases[case].append(dt)
            cases["all"].append(dt)
            total.append(dt + d.compute_us)
        line = ", ".join(
            f"{c} {len(v)}x p50 {np.median(v):7.1f} p99 {np.percentile(v, 99):7.1f}"
            for c, v in cases.items() if v
        )  # fmt: skip
        print(f"  k={k}: {line} us;  decide+shield p50 {np.median(total):7.1f} us")
        out[k] = {c: np.array(v) for c, v in cases.items()}
    return out


def bench_reaction(trials: int, time_scale: float):
    mission = load_mission()
    with tempfile.TemporaryDirectory() as tmp:
        policy = NumpyPolicy.load(save_constant_policy(os.path.join(tmp, "p.npz")))
    out = []
    for k in range(trials):
        marks = {}

        def freeze(sim, runner, k=k, marks=marks):
            t_end = time.monotonic() + 60
            while runner.decisions < 2 and not runner.finished and time.monotonic() < t_end:
                time.sleep(0.002)
            time.sleep(0.037 * k / time_scale)  # vary the phase against the 10 Hz telemetry
            marks["last_sample"] = (sim._last_tel[0] * 1e-3) if sim._last_tel else None
            sim.set_freeze(True)
            marks["freeze"] = sim.freeze_at_s
            while not runner.finished and time.monotonic() < t_end:
                stops = [
                    s
                    for s in sim.setpoint_log
                    if s[0] > marks["freeze"] and abs(s[1]) < 1e-9 and abs(s[2]) < 1e-9
                ]
                if stops:
                    marks["stop"] = stops[0][0]
                    break
                time.sleep(0.002)
            runner.request_stop(signal.SIGINT)

        simulated_run(mission, policy, time_scale=time_scale, during=freeze)
        if "stop" not in marks:
            print(f"  trial {k}: no stop command observed")
            continue
        r_freeze = (marks["stop"] - marks["freeze"]) / 1.0
        r_last = marks["stop"] - marks["last_sample"]
        out.append((r_freeze, r_last))
        print(
            f"  trial {k}: freeze -> stop {r_freeze:.3f} s, last sample -> stop {r_last:.3f} s "
            "(mission seconds)"
        )
    return np.array(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", help="policy.npz to time (default: random-weight policies)")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="1 = real time (the figure to report); >1 only for a quick check",
    )
    ap.add_argument("--skip-reaction", action="store_true")
    ap.add_argument(
        "--shield-ks", default="0,1", help="shield look-aheads to time ('' to skip; default 0,1)"
    )
    a = ap.parse_args(argv)
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs")
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"load average: {load}")
    print("1. per-decision compute (observation + policy), example mission, NumPy:")
    if a.policy:
        bench_decision(NumpyPolicy.load(a.policy), os.path.basename(a.policy))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            for hidden in ((64, 64), (256, 256)):
                pol = random_policy(os.path.join(tmp, f"p{hidden[0]}.npz"), hidden)
                bench_decision(pol, f"MLP 84-{'-'.join(map(str, hidden))}-7")
    ks = [int(k) for k in a.shield_ks.split(",") if k.strip()]
    if ks:
        print("3. safety shield decision (ShieldFilter, as on the vehicle), example mission:")
        with tempfile.TemporaryDirectory() as tmp:
            pol = NumpyPolicy.load(a.policy) if a.policy else random_policy(
                os.path.join(tmp, "p.npz"), (64, 64)
            )  # fmt: skip
            bench_shield(pol, ks)
    if not a.skip_reaction:
        print(
            f"2. reaction time, telemetry loss -> zero-velocity setpoint (time scale "
            f"{a.time_scale}, stale threshold 1.0 s):"
        )
        r = bench_reaction(a.trials, a.time_scale)
        if len(r):
            print(
                f"  over {len(r)} trials: freeze -> stop mean {r[:, 0].mean():.3f} s, max "
                f"{r[:, 0].max():.3f} s; last sample -> stop mean {r[:, 1].mean():.3f} s, max "
                f"{r[:, 1].max():.3f} s (target <= 1.5 s)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
