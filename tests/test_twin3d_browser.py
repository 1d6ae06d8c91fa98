"""The twin page's 3D view in a real browser: headless Chromium (Debian's /usr/bin/chromium via
Playwright, no browser download) with WebGL through SwiftShader, software rendering on the CPU.

The pixel tests publish hand-made records into an in-process :class:`TwinServer`, so the
vehicle is exactly where the test puts it; the last test flies ``deploy.run --sim --twin
--twin-site example`` and replays its log. ``JAXROV_TWIN3D_SCREENSHOT=docs/figures/twin3d.png``
and ``JAXROV_TWIN3D_CAMERA_SCREENSHOT=docs/figures/twin3d_camera.png`` save that live mission's
3D panel and virtual camera there (the README's screenshots)."""

import dataclasses
import io
import math
import os
import sys

import numpy as np
import pytest
from test_twin_browser import CHROMIUM, FLAGS, start_and_read_url

from jaxrov.deploy.log import clean
from jaxrov.deploy.mission import check_policy_compatible, load_mission
from jaxrov.deploy.site import EXAMPLE_SITE, load_site
from jaxrov.deploy.twin.example_site import EXAMPLE_TRANSFORM, cells_for_triangles, write_example
from jaxrov.deploy.twin.server import TwinServer

playwright_sync = pytest.importorskip("playwright.sync_api")
Image = pytest.importorskip("PIL.Image")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM}"),
]
# --disable-gpu leaves WebGL to SwiftShader (here 3x the frame rate of --use-angle=swiftshader);
# --enable-unsafe-swiftshader keeps that fallback in Chromium versions that drop it by default
FLAGS_3D = [*FLAGS, "--enable-unsafe-swiftshader"]
DEPTH = 2.0  # the example mission's depth, m


def launch(p, profile, flags):
    return p.chromium.launch_persistent_context(
        str(profile),
        executable_path=CHROMIUM,
        headless=True,
        args=flags,
        viewport={"width": 1700, "height": 950},
    )


@pytest.fixture(scope="module")
def pw():
    with playwright_sync.sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser3d(pw, tmp_path_factory):
    ctx = launch(pw, tmp_path_factory.mktemp("chromium3d"), FLAGS_3D)
    yield ctx
    ctx.close()


@pytest.fixture(scope="module")
def mission():
    return load_mission()  # the bundled example: its site_transform fits example-site.*


def start_record(mission, policy):
    config = check_policy_compatible(mission, policy)
    return clean(
        {
            "kind": "start",
            "t": 0.0,
            "mission": mission.to_dict(),
            "config": dataclasses.asdict(config),
        }
    )


def fix(t, n, e, heading_rad=0.0):
    return {"kind": "telemetry", "t": t, "pos_ned": [n, e, DEPTH], "heading_rad": heading_rad,
            "accepted": True}  # fmt: skip


def open_page(ctx, url, errors):
    page = ctx.new_page()
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_function(
        "window.twin3d && (window.twin3d.error || window.twin3d.siteError || "
        "(window.twin3d.site && window.twin3d.site.loaded))",
        timeout=30000,
    )
    return page


def at(page, n, e, heading_rad=0.0):
    """Wait until the avatar is at (n, e, heading) and two more 3D frames are drawn."""
    page.wait_for_function(
        f"twin3d.avatar && Math.abs(twin3d.avatar.n - {n}) < 1e-6 && "
        f"Math.abs(twin3d.avatar.e - {e}) < 1e-6 && "
        f"Math.abs(twin3d.avatar.heading_rad - {heading_rad}) < 1e-6",
        timeout=10000,
    )
    settle(page)


def settle(page, frames=2):
    f = page.evaluate("twin3d.frames")
    page.wait_for_function(f"twin3d.frames >= {f + frames}", timeout=10000)


def shot(page, selector) -> np.ndarray:
    """The element's pixels as Chromium composited them: (H, W, 3) int."""
    png = page.locator(selector).screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int32)


def drawn(img) -> bool:
    """Not a blank canvas: many colours and real contrast."""
    colours = len(np.unique(img.reshape(-1, 3) // 8, axis=0))
    return colours > 50 and float(img.std()) > 10


def near(mask, xy, r=7) -> float:
    """Share of ``mask`` pixels set within ``r`` px of ``xy`` ({"x", "y"})."""
    x, y = round(xy["x"]), round(xy["y"])
    return float(mask[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1].mean())


def test_glb_site_is_drawn_the_avatar_moves_and_the_virtual_camera_turns(
    browser3d, mission, demo_policy
):
    site = load_site(EXAMPLE_SITE, EXAMPLE_TRANSFORM)
    errors = []
    with TwinServer(port=0, policy=demo_policy, site=site) as server:
        server.publish(start_record(mission, demo_policy))
        server.publish(fix(1.0, 4.0, 10.0))
        page = open_page(browser3d, server.url, errors)
        assert page.evaluate("twin3d.error") is None and page.evaluate("twin3d.siteError") is None
        assert page.evaluate("twin3d.site.drawnTriangles") == site.triangles == 7816
        at(page, 4.0, 10.0)
        a = shot(page, "#overview")
        assert drawn(a)
        p1 = page.evaluate(f"twin3d.project(4, 10, {DEPTH})")
        server.publish(fix(2.0, 14.0, 6.0))
        at(page, 14.0, 6.0)
        b = shot(page, "#overview")
        p2 = page.evaluate(f"twin3d.project(14, 6, {DEPTH})")
        assert (
            p1["visible"]
            and p2["visible"]
            and math.dist((p1["x"], p1["y"]), (p2["x"], p2["y"])) > 40
        )
        changed = np.abs(a - b).sum(-1) > 40
        # the avatar left p1 and appeared at p2 (the new trail runs between them)...
        assert near(changed, p1) > 0.05 and near(changed, p2) > 0.05, (
            near(changed, p1),
            near(changed, p2),
        )
        # ... and nothing else moved: the orbit camera holds, pixels far from p1-p2 are the same
        h, w = changed.shape
        yy, xx = np.mgrid[0:h, 0:w]
        d1, d2 = np.array([p1["x"], p1["y"]]), np.array([p2["x"], p2["y"]])
        u = np.clip(
            ((xx - d1[0]) * (d2 - d1)[0] + (yy - d1[1]) * (d2 - d1)[1]) / np.sum((d2 - d1) ** 2),
            0,
            1,
        )
        far = np.hypot(xx - (d1[0] + u * (d2 - d1)[0]), yy - (d1[1] + u * (d2 - d1)[1])) > 40
        assert changed[far].mean() < 0.002, changed[far].mean()

        # the virtual camera: looking north along the basin, then east at the quay wall
        c0 = shot(page, "#vcam")
        settle(page)
        assert np.abs(shot(page, "#vcam") - c0).mean() < 1.0  # the same pose, the same image
        server.publish(fix(3.0, 14.0, 6.0, math.pi / 2))
        at(page, 14.0, 6.0, math.pi / 2)
        c1 = shot(page, "#vcam")
        assert drawn(c0) and drawn(c1)
        assert np.abs(c1 - c0).mean() > 10, np.abs(c1 - c0).mean()

        # the follow camera: behind the vehicle, the avatar in the middle of the overview
        page.select_option("#cam-mode", "follow")
        settle(page)
        c = page.evaluate(f"twin3d.project(14, 6, {DEPTH})")
        assert page.evaluate("twin3d.mode") == "follow"
        assert abs(c["x"] - 320) < 5 and 200 < c["y"] < 400, c  # canvas 640 x 400
        assert np.abs(shot(page, "#overview") - b).mean() > 10  # a different view

        # sonar returns and a built map, when a record carries them (model.SONAR_FIELDS)
        sonar = {"kind": "sonar", "t": 3.5, "sonar_returns_ned": [[16, 6, 2], [16, 7, 2.5]]}
        server.publish({**sonar, "map_obstacles_ned": [[17.0, 6.0]], "map_obstacle_radii_m": [0.4]})
        page.wait_for_function("twin3d.counts.sonar === 2 && twin3d.counts.map === 1")
        page.close()
    assert not errors, errors


def test_ply_site_is_drawn(browser3d, mission, demo_policy, tmp_path):
    """A PLY large enough (50 000 triangles) to be cut for speed: tiles for the virtual
    camera, a vertex-clustered copy for the overview (twin3d.js, splitLarge)."""
    cells = cells_for_triangles(50_000)
    site = load_site(write_example(tmp_path, cells, ("ply",))["ply"], EXAMPLE_TRANSFORM)
    errors = []
    with TwinServer(port=0, policy=demo_policy, site=site) as server:
        server.publish(start_record(mission, demo_policy))
        server.publish(fix(1.0, 4.0, 10.0))
        page = open_page(browser3d, server.url, errors)
        assert page.evaluate("twin3d.siteError") is None
        assert page.evaluate("twin3d.site.format") == "ply"
        assert page.evaluate("twin3d.site.drawnTriangles") == site.triangles
        assert page.evaluate("twin3d.site.split") == 1
        assert 10_000 < page.evaluate("twin3d.site.overviewTriangles") < 0.8 * site.triangles
        at(page, 4.0, 10.0)
        assert drawn(shot(page, "#vcam"))  # the camera's tiles
        with_site = shot(page, "#overview")
        page.evaluate("twin3d.setSiteVisible(false)")
        settle(page)
        without = shot(page, "#overview")
        assert drawn(with_site)
        share = float((np.abs(with_site - without).sum(-1) > 40).mean())
        assert share > 0.2, share  # the seabed and quays fill most of the overview
        page.close()
    assert not errors, errors


def test_obj_site_is_drawn(browser3d, mission, demo_policy, tmp_path):
    site = load_site(write_example(tmp_path, formats=("obj",))["obj"], EXAMPLE_TRANSFORM)
    with TwinServer(port=0, policy=demo_policy, site=site) as server:
        server.publish(start_record(mission, demo_policy))
        server.publish(fix(1.0, 4.0, 10.0))
        page = open_page(browser3d, server.url, [])
        assert page.evaluate("twin3d.siteError") is None
        assert page.evaluate("twin3d.site.drawnTriangles") == site.triangles == 7816
        at(page, 4.0, 10.0)
        assert drawn(shot(page, "#overview"))
        page.close()


def test_a_site_the_browser_cannot_draw_shows_the_error_and_the_2d_twin_runs(
    pw, browser3d, mission, demo_policy, tmp_path
):
    path = write_example(tmp_path, formats=("glb",))["glb"]
    site = load_site(path, EXAMPLE_TRANSFORM)
    with open(path, "r+b") as f:  # the file changes on disk after the start-up check
        f.truncate(4000)
    with TwinServer(port=0, policy=demo_policy, site=site) as server:
        server.publish(start_record(mission, demo_policy))
        server.publish(fix(1.0, 4.0, 10.0))
        page = open_page(browser3d, server.url, [])
        assert page.evaluate("twin3d.siteError") is not None
        assert "could not be drawn" in page.inner_text("#err3d")
        server.publish(fix(2.0, 9.0, 12.0))
        page.wait_for_function("window.twin.marker && window.twin.marker.n === 9", timeout=10000)
        page.wait_for_function("twin3d.avatar.n === 9")  # the rest of the 3D view goes on
        page.close()
        # a browser without WebGL: the 3D panel says so, the 2D map still follows
        ctx = launch(pw, tmp_path / "nowebgl", [*FLAGS, "--disable-webgl", "--disable-3d-apis"])
        try:
            page = ctx.new_page()
            page.goto(server.url)
            page.wait_for_function("window.twin3d && window.twin3d.error", timeout=30000)
            assert "WebGL" in page.inner_text("#err3d")
            server.publish(fix(3.0, 11.0, 12.0))
            page.wait_for_function("window.twin.marker && window.twin.marker.n === 11")
        finally:
            ctx.close()


def test_live_mission_and_its_replay_play_in_3d(browser3d, demo_policy_path, tmp_path):
    log = tmp_path / "mission.jsonl"
    cmd = [sys.executable, "-m", "jaxrov.deploy.run", "--sim", "--time-scale", "6"]
    cmd += ["--policy", demo_policy_path, "--log", str(log), "--twin", "127.0.0.1:0"]
    cmd += ["--twin-site", "example"]
    proc, url, lines = start_and_read_url(cmd, "digital twin:")
    try:
        assert any("3D twin site: example-site.glb" in ln for ln in lines)
        page = open_page(browser3d, url, [])
        assert page.evaluate("twin3d.site && twin3d.site.loaded"), page.inner_text("#err3d")
        page.wait_for_function("twin3d.avatar && twin3d.counts.prediction > 1", timeout=30000)
        a1 = page.evaluate("twin3d.avatar")
        page.wait_for_timeout(1200)
        a2 = page.evaluate("twin3d.avatar")
        assert math.dist((a1["n"], a1["e"]), (a2["n"], a2["e"])) > 0.5, (a1, a2)
        assert page.evaluate("twin3d.rate") >= 5.0  # 3D frames per second, in the page
        settle(page)
        shots = tmp_path / "shots"
        shots.mkdir()
        page.locator("#wrap3d").screenshot(
            path=os.environ.get("JAXROV_TWIN3D_SCREENSHOT") or str(shots / "twin3d.png")
        )
        page.locator("#vcam").screenshot(
            path=os.environ.get("JAXROV_TWIN3D_CAMERA_SCREENSHOT") or str(shots / "camera.png")
        )
        assert proc.wait(120) == 0, "".join(lines)
        page.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    cmd = [sys.executable, "-m", "jaxrov.deploy.report", str(log), "--serve", "--speed", "10"]
    cmd += ["--port", "0", "--duration", "60", "--twin-site", "example"]
    proc, url, lines = start_and_read_url(cmd, r"on")
    try:
        page = open_page(browser3d, url, [])
        assert page.evaluate("twin3d.site && twin3d.site.loaded")
        page.wait_for_function("twin3d.avatar !== null", timeout=15000)
        a1 = page.evaluate("twin3d.avatar")
        page.wait_for_timeout(1000)
        a2 = page.evaluate("twin3d.avatar")
        assert (a1["n"], a1["e"]) != (a2["n"], a2["e"])
        page.close()
    finally:
        proc.kill()
        proc.wait(10)
