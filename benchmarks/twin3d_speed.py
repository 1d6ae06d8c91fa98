"""The 3D twin's speed: page updates/s with a 200 000-triangle site, and the loop's decision
timing with the 3D page open or closed (issue 35).

    python benchmarks/twin3d_speed.py [--triangles 7816,200000] [--seconds 10] [--no-mission]
                                      [--time-scale 1] [--json out.json]

1. **The page.** For each site size, the example harbour (``jaxrov.deploy.twin.example_site``,
   a GLB with a finer seabed) is served by an in-process ``TwinServer`` (10 updates/s) while a
   thread publishes a vehicle that moves and turns at every update, and headless Chromium
   (Debian's /usr/bin/chromium via Playwright, WebGL through SwiftShader: software rendering
   on the CPU) shows the page. Measured in the page over ``--seconds``: the 3D frames drawn
   per second (each one the overview and the virtual camera) and the state messages per
   second, then the same with the page drawing at every animation frame (``continuous``:
   what it could draw, were the updates faster). The site's load time is printed too.
2. **The loop.** ``python -m jaxrov.deploy.run --sim`` on the example mission with
   ``--twin --twin-site`` (the largest site), without a page and with the 3D page open in the
   same headless Chromium on the same machine (a worse case than on the vehicle, where the
   browser runs on the tether laptop): the decision's compute time and the decision-interval
   error from each mission log (as ``benchmarks/twin_latency.py``, whose ``fly`` it uses).

Timing on a shared machine is noisy: the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import twin_latency  # noqa: E402  (benchmarks/ is not a package)

FLAGS_3D = [*twin_latency.FLAGS, "--enable-unsafe-swiftshader"]  # WebGL via SwiftShader


def commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE
        )
        return out.stdout.strip() or "n/a"
    except OSError:
        return "n/a"


def feeder(server, stop: threading.Event, rate_hz: float = 10.0) -> None:
    """A vehicle circling inside the example workspace, turning, at ``rate_hz`` fixes."""
    k = 0
    while not stop.is_set():
        a = 0.05 * k
        n, e = 12.5 + 7 * math.cos(a), 10 + 6 * math.sin(a)
        server.publish({"kind": "telemetry", "t": 1.0 + 0.1 * k, "pos_ned": [n, e, 2.0],
                        "heading_rad": a + math.pi / 2, "accepted": True})  # fmt: skip
        k += 1
        stop.wait(1.0 / rate_hz)


def page_rates(ctx, site_path: str, policy, seconds: float) -> dict:
    """Serve ``site_path`` with a moving vehicle; the page's rates (module docstring)."""
    import dataclasses

    from jaxrov.deploy.log import clean
    from jaxrov.deploy.mission import check_policy_compatible, load_mission
    from jaxrov.deploy.site import load_site, transform_from_dict
    from jaxrov.deploy.twin.server import TwinServer

    m = load_mission()
    site = load_site(site_path, transform_from_dict(m.site_transform))
    config = check_policy_compatible(m, policy)
    start = {
        "kind": "start",
        "t": 0.0,
        "mission": m.to_dict(),
        "config": dataclasses.asdict(config),
    }
    out = {"triangles": site.triangles, "bytes": site.size_bytes}
    with TwinServer(port=0, policy=policy, site=site) as server:
        server.publish(clean(start))
        stop = threading.Event()
        th = threading.Thread(target=feeder, args=(server, stop), daemon=True)
        th.start()
        page = ctx.new_page()
        try:
            t0 = time.monotonic()
            page.goto(server.url)
            page.wait_for_function(
                "window.twin3d && (twin3d.error || twin3d.siteError || "
                "(twin3d.site && twin3d.site.loaded))",
                timeout=180000,
            )
            out["load_s"] = time.monotonic() - t0
            err = page.evaluate("twin3d.error || twin3d.siteError")
            if err:
                raise RuntimeError(f"the 3D view failed: {err}")
            out["drawn_triangles"] = page.evaluate("twin3d.site.drawnTriangles")
            for mode in ("updates", "continuous"):
                page.evaluate(f"twin3d.continuous = {'true' if mode == 'continuous' else 'false'}")
                page.wait_for_timeout(2000)  # settle
                q = "[twin3d.frames, twin.messages, performance.now()]"
                f0, m0, c0 = page.evaluate(q)
                page.wait_for_timeout(seconds * 1000)
                f1, m1, c1 = page.evaluate(q)
                dt = (c1 - c0) / 1000
                out[mode] = {"frames_per_s": (f1 - f0) / dt, "messages_per_s": (m1 - m0) / dt}
        finally:
            page.close()
            stop.set()
            th.join(2)
    return out


def stats(a) -> dict:
    a = np.asarray(a, np.float64)
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(a.size)}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--triangles", default="7816,200000", help="site sizes, comma-separated")
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per rate")
    ap.add_argument("--policy", help="policy.npz (default: fit the NumPy imitation demo)")
    ap.add_argument("--time-scale", type=float, default=1.0, help="the missions' (1: real time)")
    ap.add_argument("--no-mission", action="store_true", help="skip the decision timing")
    ap.add_argument("--json", help="also write the figures here")
    a = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    from jaxrov.deploy.twin.example_site import cells_for_triangles, write_example
    from jaxrov.export import NumpyPolicy

    head = {"commit": commit(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "cpus": os.cpu_count(), "load_before": twin_latency.loadavg()}  # fmt: skip
    print(f"commit {head['commit']}, {head['date']}, {head['cpus']} CPUs, "
          f"load average {head['load_before']}")  # fmt: skip
    tmp = tempfile.mkdtemp(prefix="twin3d-speed-")
    policy_path = a.policy or twin_latency.demo_policy(tmp)
    policy = NumpyPolicy.load(policy_path)
    sizes = [int(x) for x in a.triangles.split(",")]
    sites = {}
    for n in sizes:
        cells = (72, 52) if n == 7816 else cells_for_triangles(n)
        sites[n] = write_example(tmp, cells, ("glb",), stem=f"site-{n}")["glb"]
    result = {**head, "pages": {}, "missions": {}}
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            tempfile.mkdtemp(prefix="chromium-"),
            executable_path=twin_latency.CHROMIUM,
            headless=True,
            args=FLAGS_3D,
            viewport={"width": 1700, "height": 950},
        )
        try:
            renderer = ctx.new_page()
            renderer.set_content("<canvas id=c></canvas>")
            result["webgl"] = renderer.evaluate(
                "(() => { const g = document.getElementById('c').getContext('webgl2'); "
                "const x = g && g.getExtension('WEBGL_debug_renderer_info'); "
                "return g ? g.getParameter(x ? x.UNMASKED_RENDERER_WEBGL : g.RENDERER) : null; })()"
            )
            renderer.close()
            print(f"WebGL: {result['webgl']}")
            print(f"page, 10 updates/s from the server, vehicle moving ({a.seconds:.0f} s each):")
            for n, path in sites.items():
                r = page_rates(ctx, path, policy, a.seconds)
                result["pages"][str(n)] = r
                print(
                    f"  {r['drawn_triangles']:>7} triangles ({r['bytes'] / 1e6:.1f} MB, loaded in "
                    f"{r['load_s']:.1f} s): {r['updates']['frames_per_s']:5.1f} 3D frames/s at "
                    f"{r['updates']['messages_per_s']:.1f} messages/s; continuous "
                    f"{r['continuous']['frames_per_s']:5.1f} frames/s  "
                    f"(load {twin_latency.loadavg()})"
                )
            if not a.no_mission:
                big = sites[max(sites)]
                print(f"decision timing, example mission, --twin-site ({max(sites)} triangles), "
                      f"time scale {a.time_scale}:")  # fmt: skip
                for name, browser in (("3D page closed", None), ("3D page open", ctx)):
                    log = os.path.join(tmp, name.replace(" ", "_") + ".jsonl")
                    r = twin_latency.fly(
                        policy_path, log, a.time_scale, True, browser, ("--twin-site", big)
                    )
                    cu, ie = stats(r["compute_us"] / 1e3), stats(r["interval_err_ms"])
                    result["missions"][name] = {"compute_ms": cu, "interval_err_ms": ie,
                                                "decisions": r["decisions"],
                                                "page_frames3d": r["page_frames3d"]}  # fmt: skip
                    fr = f", page drew {r['page_frames3d']} 3D frames" if browser else ""
                    print(
                        f"  {name:<15} compute p50 {cu['p50']:.2f} ms p99 {cu['p99']:.2f}; "
                        f"interval error p50 {ie['p50']:.1f} ms p99 {ie['p99']:.1f} max "
                        f"{ie['max']:.1f} ({r['decisions']} decisions{fr}; load "
                        f"{twin_latency.loadavg()})"
                    )
        finally:
            ctx.close()
    result["load_after"] = twin_latency.loadavg()
    print(f"load average after: {result['load_after']}")
    ok = all(r["updates"]["frames_per_s"] >= 5.0 for r in result["pages"].values())
    print(f"issue 35's bar (>= 5 updates/s with every site): {'met' if ok else 'NOT met'}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
