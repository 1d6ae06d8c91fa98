"""The twin page in a real browser: headless Chromium (Debian's /usr/bin/chromium, driven by
Playwright; no browser download) during a ``deploy.run --sim --twin`` mission over loopback,
then replaying the mission's log.

``JAXROV_TWIN_SCREENSHOT=docs/figures/twin.png`` saves the live page (alarm on) there: the
README's screenshot. ``JAXROV_CHROMIUM`` overrides the browser path."""

import json
import os
import re
import subprocess
import sys
import threading

import demo_support
import pytest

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
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
playwright_sync = pytest.importorskip("playwright.sync_api")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not os.path.exists(CHROMIUM),
        reason=f"no Chromium at {CHROMIUM} (apt-get install chromium)",
    ),
]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    with playwright_sync.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),
            executable_path=CHROMIUM,
            headless=True,
            args=FLAGS,
            viewport={"width": 1020, "height": 870},
        )
        yield ctx
        ctx.close()


def start_and_read_url(cmd, pattern, timeout_s=60):
    """Start ``cmd`` (stdout piped); return (process, first URL printed after ``pattern``,
    the output lines list that a thread keeps filling)."""
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env
    )
    lines, found = [], threading.Event()
    url = {}

    def reader():
        for line in proc.stdout:
            lines.append(line)
            m = re.search(pattern + r"\s*(http://\S+)", line)
            if m and not found.is_set():
                url["u"] = m.group(1)
                found.set()
        found.set()

    threading.Thread(target=reader, daemon=True).start()
    if not found.wait(timeout_s) or "u" not in url:
        proc.kill()
        raise AssertionError(f"no URL from {cmd[:4]}...; output:\n{''.join(lines)}")
    return proc, url["u"], lines


@pytest.fixture(scope="module")
def live_mission(demo_policy_path, tmp_path_factory):
    """``deploy.run --sim --twin`` on the small mission with a 0.35 m/s westward current."""
    tmp = tmp_path_factory.mktemp("live")
    mission = tmp / "mission.json"
    mission.write_text(json.dumps(demo_support.MISSION))
    log = tmp / "mission.jsonl"
    cmd = [sys.executable, "-m", "jaxrov.deploy.run", "--sim", "--time-scale", "4"]
    cmd += ["--policy", demo_policy_path, "--mission", str(mission), "--log", str(log)]
    cmd += ["--sim-current", "0", "-0.35", "--twin", "127.0.0.1:0", "--twin-divergence-m", "0.5"]
    proc, url, lines = start_and_read_url(cmd, "digital twin:")
    yield {"proc": proc, "url": url, "log": log, "lines": lines}
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def marker(page):
    return page.evaluate("window.twin.marker")


def text(page, sel):
    return page.inner_text(sel).strip()


def test_live_page_follows_the_mission_and_raises_the_divergence_alarm(live_mission, browser):
    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(live_mission["url"])
    assert page.title() == "jaxrov twin"
    page.wait_for_function(
        "document.getElementById('safety-state').textContent === 'active'", timeout=30000
    )
    assert text(page, "#mode") == "live" and text(page, "#mission") == "twin-small"
    m1, t1 = marker(page), text(page, "#t")
    tel = []
    for _ in range(6):
        page.wait_for_timeout(130)
        tel.append(text(page, "#tel-age"))
    m2, t2 = marker(page), text(page, "#t")
    moved = ((m2["n"] - m1["n"]) ** 2 + (m2["e"] - m1["e"]) ** 2) ** 0.5
    assert moved > 0.3, (m1, m2)  # ~0.8 s wall x 4 = 3.2 mission s at ~0.5 m/s
    assert t1 != t2 and t2 != "—"
    assert "—" not in tel and len(set(tel)) >= 2, tel  # the telemetry age updates
    assert all(float(v.split()[0]) < 1.0 for v in tel), tel
    assert text(page, "#wall-age") != "—"
    assert text(page, "#rejected-fixes").isdigit()  # the first fixes wait for consistency
    # the loop's link health (decision and 1 Hz status records): heartbeat age, bad frames
    page.wait_for_function("document.getElementById('hb-age').textContent !== '—'")
    hb = []
    for _ in range(4):
        hb.append(text(page, "#hb-age"))
        page.wait_for_timeout(150)
    assert len(set(hb)) >= 2 and all(float(v.split()[0]) < 3.0 for v in hb), hb
    assert text(page, "#rejected").isdigit() and text(page, "#foreign").isdigit()
    assert page.evaluate("window.twin.rate") >= 5.0  # updates per second, measured in the page
    assert text(page, "#prediction") != "—" and "steps" in text(page, "#prediction")
    page.wait_for_function("!document.getElementById('alarm').hidden", timeout=30000)
    shot = os.environ.get("JAXROV_TWIN_SCREENSHOT")
    page.screenshot(path=shot or str(live_mission["log"].with_suffix(".png")))
    assert int(text(page, "#alarms").split()[0]) >= 1
    assert live_mission["proc"].wait(120) == 0, "".join(live_mission["lines"])
    page.wait_for_function(
        "document.getElementById('exit').textContent.startsWith('GATE_REACHED')", timeout=10000
    )
    assert not errors, errors
    page.close()


def test_replay_plays_the_saved_log(live_mission, demo_policy_path, browser):
    assert live_mission["proc"].wait(120) == 0
    log = str(live_mission["log"])
    cmd = [sys.executable, "-m", "jaxrov.deploy.report", log, "--serve", "--speed", "4"]
    cmd += ["--port", "0", "--policy", demo_policy_path, "--duration", "60"]
    proc, url, lines = start_and_read_url(cmd, r"on")
    try:
        page = browser.new_page()
        page.goto(url)
        page.wait_for_selector("#replay", state="visible", timeout=15000)
        assert text(page, "#mode") == "replay"
        page.wait_for_function("window.twin.marker !== null", timeout=15000)
        v1, m1 = float(page.input_value("#slider")), marker(page)
        page.wait_for_timeout(1000)
        v2, m2 = float(page.input_value("#slider")), marker(page)
        assert v2 > v1 + 1.0, (v1, v2)  # ~4 mission s per wall second
        assert (m1["n"], m1["e"]) != (m2["n"], m2["e"])
        # the slider seeks: back to the start, then fast to the end
        page.click("#play")  # pause
        page.wait_for_function("document.getElementById('play').textContent === 'play'")
        page.eval_on_selector(
            "#slider",
            "s => { s.value = s.min; s.dispatchEvent(new Event('input')); "
            "s.dispatchEvent(new Event('change')); }",
        )
        page.wait_for_function(
            "window.twin.lastState && window.twin.lastState.server.replay.t < 1.0", timeout=5000
        )
        assert page.evaluate("window.twin.trail.length") < 5
        page.select_option("#speed", "50")
        page.click("#play")
        page.wait_for_function(
            "document.getElementById('exit').textContent.startsWith('GATE_REACHED')",
            timeout=20000,
        )
        assert int(text(page, "#alarms").split()[0]) >= 1  # recomputed with --policy
        assert text(page, "#agrees") in ("yes", "NO")
        page.close()
    finally:
        proc.kill()
        proc.wait(10)


def test_stop_button_stops_the_mission_through_the_safety_path(demo_policy_path, browser, tmp_path):
    mission = tmp_path / "mission.json"
    mission.write_text(json.dumps(demo_support.MISSION))
    cmd = [sys.executable, "-m", "jaxrov.deploy.run", "--sim", "--time-scale", "4"]
    cmd += [
        "--policy",
        demo_policy_path,
        "--mission",
        str(mission),
        "--log",
        str(tmp_path / "m.jsonl"),
    ]
    cmd += ["--twin", "127.0.0.1:0", "--twin-stop"]
    proc, url, lines = start_and_read_url(cmd, "STOP button enabled:")
    try:
        page = browser.new_page()
        page.goto(url)
        page.wait_for_function(
            "document.getElementById('safety-state').textContent === 'active'", timeout=30000
        )
        page.wait_for_selector("#stop", state="visible")
        page.click("#stop")
        assert text(page, "#stop") == "confirm STOP" and proc.poll() is None  # one click: armed
        page.click("#stop")
        page.wait_for_function(
            "document.getElementById('stop-status').textContent === 'stop requested'"
        )
        assert proc.wait(60) == 130, "".join(lines)  # ExitCode.SIGINT, as Ctrl-C
        page.wait_for_function(
            "document.getElementById('exit').textContent.startsWith('SIGINT')", timeout=10000
        )
        assert "STOP requested" in "".join(lines)
        page.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def _replay_of(demo_policy_path, records, speed):
    """A twin server (in-process) replaying a ``start`` record for the demo mission and then
    ``records``: ``(server, policy)``."""
    import dataclasses

    from jaxrov.deploy.log import clean as _clean
    from jaxrov.deploy.mission import check_policy_compatible
    from jaxrov.deploy.twin.server import ReplaySource, TwinServer
    from jaxrov.export import NumpyPolicy

    policy = NumpyPolicy.load(demo_policy_path)
    m = demo_support.mission()
    config = check_policy_compatible(m, policy)
    start = _clean({"kind": "start", "t": 0.0, "mission": m.to_dict(),
                    "config": dataclasses.asdict(config)})  # fmt: skip
    replay = ReplaySource([start, *records], speed=speed)
    return TwinServer(port=0, policy=policy, replay=replay)


def test_page_shows_dashes_for_missing_fields_and_the_shield_mask(demo_policy_path, browser):
    """Tomorrow's fields (link health, safety state, the shield's mask) when present, "—"
    for what a record lacks; served in-process from a replay of hand-made records."""
    recs = [
        {"kind": "telemetry", "t": 0.5, "pos_ned": [1.0, 6.0, 1.0], "accepted": True},
        {"kind": "decision", "t": 1.0, "index": 1, "pos_ned": [1.0, 6.0, 1.0],
         "heading_rad": 0.0, "action": 3, "probs": [0.1, 0.1, 0.1, 0.4, 0.1, 0.1, 0.1],
         "shield_mask": [True, True, False, True, True, False, True],
         "heartbeat_age_s": 0.42, "rejected_frames": 3, "safety_state": "active"},
    ]  # fmt: skip
    with _replay_of(demo_policy_path, recs, speed=50) as server:
        page = browser.new_page()
        page.goto(server.url)
        page.wait_for_function(
            "document.getElementById('action').textContent.includes('shield allows 5/7')",
            timeout=15000,
        )
        assert text(page, "#hb-age") == "0.42 s" and text(page, "#rejected") == "3"
        assert text(page, "#safety-state") == "active"
        assert text(page, "#heading") == "—"  # the telemetry record has no heading
        assert text(page, "#exit") == "—" and text(page, "#command") == "—"
        assert "steps" in text(page, "#prediction")
        page.close()


def test_page_draws_the_sonar_returns_and_the_built_map(demo_policy_path, browser):
    """A ``sonar`` record's returns and built map (the fields the loop logs, model.SONAR_FIELDS)
    drawn on the 2D map; a later record replaces them."""
    recs = [
        {"kind": "telemetry", "t": 0.5, "pos_ned": [1.0, 6.0, 1.0], "accepted": True},
        {"kind": "sonar", "t": 1.0, "pings": 76, "sonar_returns_ned": [[8, 6, 1], [8, 7, 1]],
         "map_obstacles_ned": [[8.25, 6.25], [8.25, 6.75], [8.75, 6.25]],
         "map_obstacle_radii_m": [0.3536, 0.3536, 0.3536]},
        {"kind": "sonar", "t": 2.0, "pings": 152, "sonar_returns_ned": [[9, 6, 1]],
         "map_obstacles_ned": [[8.25, 6.25], [8.25, 6.75], [8.75, 6.25], [9.25, 6.25]],
         "map_obstacle_radii_m": [0.3536, 0.3536, 0.3536, "bad"]},
    ]  # fmt: skip
    with _replay_of(demo_policy_path, recs, speed=20) as server:
        page = browser.new_page()
        page.goto(server.url)
        page.wait_for_function(
            "window.twin.sonarDrawn.returns === 1 && window.twin.sonarDrawn.cells === 3",
            timeout=15000,
        )  # the second record's: one return, three cells (the row with a bad radius dropped)
        page.close()
