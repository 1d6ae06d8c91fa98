"""Decision timing with and without the live twin and a connected browser.

    python benchmarks/twin_latency.py [--policy runs/x/policy.npz] [--time-scale 1] [--repeats 1]

The twin must never delay a decision (issue 15). We fly ``python -m jaxrov.deploy.run --sim``
(the real CLI, a separate process, the bundled example mission, real time by default) in
three configurations, interleaved ``--repeats`` times:

* ``no twin``: the bare loop;
* ``twin, no page``: ``--twin 127.0.0.1:0`` (server thread, predictions at each decision);
* ``twin + browser``: the same with the page open in headless Chromium (Debian's
  /usr/bin/chromium via Playwright), so the server broadcasts 10 updates/s. The browser runs
  on the same machine here: a worse case than on the vehicle, where it runs on the laptop.

From each mission log: the decision's compute time (``compute_us``: observation + policy,
what :func:`jaxrov.deploy.loop.decide` measures) and the decision-interval error
(|t_k - t_(k-1) - decision period|, how late the loop got to a decision). Then, in this
process, the cost of :meth:`TwinServer.publish` (what the loop's MissionLog calls per
record) with a page connected. Timing on a shared machine is noisy: the load average is
printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHROMIUM = os.environ.get("JAXROV_CHROMIUM", "/usr/bin/chromium")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def loadavg() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "n/a"


def fly(policy: str, log: str, time_scale: float, twin: bool, browser_ctx=None, extra=()) -> dict:
    """One ``deploy.run --sim`` mission (``extra``: more flags, e.g. ``--twin-site F``)."""
    cmd = [sys.executable, "-m", "jaxrov.deploy.run", "--sim", "--policy", policy]
    cmd += ["--log", log, "--time-scale", str(time_scale), *extra]
    if twin:
        cmd += ["--twin", "127.0.0.1:0"]
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env
    )
    out, url, got_url = [], {}, threading.Event()

    def reader():
        for line in proc.stdout:
            out.append(line)
            m = re.search(r"digital twin:\s*(http://\S+)", line)
            if m:
                url["u"] = m.group(1)
                got_url.set()
        got_url.set()

    threading.Thread(target=reader, daemon=True).start()
    page = None
    if browser_ctx is not None:
        got_url.wait(60)
        page = browser_ctx.new_page()
        page.goto(url["u"])
    rc = proc.wait(900)
    page_rate = frames3d = None
    if page is not None:
        page_rate = page.evaluate("window.twin.messages")
        frames3d = page.evaluate("window.twin3d ? window.twin3d.frames : null")
        page.close()
    if rc != 0:
        raise RuntimeError(f"mission failed (exit {rc}):\n{''.join(out)}")
    with open(log) as f:
        recs = [json.loads(line) for line in f if line.strip()]
    dec = [r for r in recs if r["kind"] == "decision"]
    start = next(r for r in recs if r["kind"] == "start")
    period = start["mission"]["decision_period_s"]
    t = np.array([d["t"] for d in dec])
    return {
        "compute_us": np.array([d["compute_us"] for d in dec]),
        "interval_err_ms": np.abs(np.diff(t) - period) * 1e3 / time_scale,  # wall ms
        "decisions": len(dec),
        "page_messages": page_rate,
        "page_frames3d": frames3d,
    }


def demo_policy(tmp: str) -> str:
    """Fit the NumPy imitation demo policy (as the tests do) into ``tmp``; its path."""
    from jaxrov.export import save_policy
    from jaxrov.imitation import fit_imitation_policy
    from jaxrov.task import CorridorConfig

    policy = os.path.join(tmp, "policy.npz")
    c = CorridorConfig()
    layers, mean, var, _ = fit_imitation_policy(c, seed=0, samples=12000, epochs=8, dagger_rounds=2)
    save_policy(policy, layers, mean, var, c, info={"kind": "imitation-demo"})
    return policy


def bench_publish(n: int = 20000) -> np.ndarray:
    """publish() cost (us) with one page connected over a WebSocket (Python client)."""
    from websockets.sync.client import connect

    from jaxrov.deploy.twin.server import TwinServer

    out = np.empty(n)
    with TwinServer(port=0) as server:
        with connect(f"ws://127.0.0.1:{server.port}/ws") as ws:
            stop = threading.Event()

            def drain():
                while not stop.is_set():
                    try:
                        ws.recv(timeout=0.5)
                    except TimeoutError:
                        pass
                    except Exception:  # noqa: BLE001 - closed
                        return

            th = threading.Thread(target=drain, daemon=True)
            th.start()
            server.publish({"kind": "start", "t": 0.0})
            for i in range(n):
                rec = {"kind": "telemetry", "t": 0.1 * i, "pos_ned": [1.0, 10.0 + 1e-4 * i, 2.0]}
                t0 = time.perf_counter()
                server.publish(rec)
                out[i] = (time.perf_counter() - t0) * 1e6
                if i % 100 == 0:
                    time.sleep(0.001)
            stop.set()
    return out


def stats(a, unit) -> str:
    if len(a) == 0:
        return "n/a"
    return (
        f"p50 {np.median(a):7.1f} {unit}  p99 {np.percentile(a, 99):7.1f}  "
        f"max {np.max(a):7.1f}  (n {len(a)})"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", help="policy.npz (default: fit the NumPy imitation demo)")
    ap.add_argument("--time-scale", type=float, default=1.0, help="1 = real time (report this)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-browser", action="store_true", help="skip the Chromium configuration")
    a = ap.parse_args(argv)
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {loadavg()}")
    tmp = tempfile.mkdtemp(prefix="twin-latency-")
    policy = a.policy or demo_policy(tmp)
    configs = ["no twin", "twin, no page"]
    pw = ctx = None
    if not a.no_browser and os.path.exists(CHROMIUM):
        from playwright.sync_api import sync_playwright

        pw = sync_playwright().start()
        ctx = pw.chromium.launch_persistent_context(
            tempfile.mkdtemp(prefix="chromium-"),
            executable_path=CHROMIUM,
            headless=True,
            args=FLAGS,
        )
        configs.append("twin + browser")
    results = {c: [] for c in configs}
    try:
        for k in range(a.repeats):
            for c in configs:
                log = os.path.join(tmp, f"{c.replace(' ', '_').replace(',', '')}-{k}.jsonl")
                r = fly(policy, log, a.time_scale, c != "no twin", ctx if "browser" in c else None)
                results[c].append(r)
                extra = f", page got {r['page_messages']} updates" if r["page_messages"] else ""
                print(f"  run {k} {c:<15} {r['decisions']} decisions{extra}, load {loadavg()}")
    finally:
        if ctx is not None:
            ctx.close()
            pw.stop()
    print(f"decision timing, example mission, time scale {a.time_scale} (wall ms / us):")
    for c in configs:
        cu = np.concatenate([r["compute_us"] for r in results[c]])
        ie = np.concatenate([r["interval_err_ms"] for r in results[c]])
        print(f"  {c:<15} compute      {stats(cu, 'us')}")
        print(f"  {'':<15} interval err {stats(ie, 'ms')}")
    p = bench_publish()
    print(f"TwinServer.publish() with a page connected: {stats(p, 'us')}")
    print(f"load average after: {loadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
