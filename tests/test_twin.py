"""The digital twin without a browser: prediction, divergence, the model's tolerance of
records, and the server (publish from another thread, slow clients, replay)."""

import dataclasses
import json
import socket
import threading
import time
import urllib.error
import urllib.request

import demo_support
import numpy as np
import pytest

from jaxrov.deploy.log import clean as _clean
from jaxrov.deploy.log import read_log
from jaxrov.deploy.loop import shadow_run
from jaxrov.deploy.mission import check_policy_compatible
from jaxrov.deploy.sim import SimParams, simulated_run
from jaxrov.deploy.twin.model import TwinModel, divergence_m, point_polyline_distance, predict_path
from jaxrov.deploy.twin.server import ReplaySource, TwinServer, is_loopback, parse_host_port
from jaxrov.export import NumpyPolicy
from jaxrov.imitation import save_constant_policy
from jaxrov.numpy_env import NumpyCorridorEnv


@pytest.fixture(scope="module")
def straight_policy(tmp_path_factory):
    return NumpyPolicy.load(save_constant_policy(tmp_path_factory.mktemp("c") / "policy.npz"))


def start_record(m, policy):
    config = check_policy_compatible(m, policy)
    rec = {"kind": "start", "t": 0.0, "mission": m.to_dict(), "config": dataclasses.asdict(config)}
    return _clean(rec), config


# ---- prediction ---------------------------------------------------------------------------
def test_prediction_matches_shadow_run_and_numpy_env(demo_policy):
    m = demo_support.mission()
    config = check_policy_compatible(m, demo_policy)
    for pos, heading in (((1.0, 6.0), 0.0), ((4.0, 3.5), 0.4), ((8.5, 8.0), -0.6)):
        pred = predict_path(
            demo_policy, config, m.obstacles, m.radii, pos, heading, config.max_steps
        )
        ref = shadow_run(demo_policy, config, m.obstacles, m.radii, np.array(pos), heading)
        np.testing.assert_array_equal(
            np.float32(pred["path_ned"]), np.float32(ref["trajectory_ned"])
        )
        assert pred["actions"] == ref["actions"] and pred["outcome"] == ref["outcome"]
        # brute force: the env stepped by hand with the policy's greedy action
        env = NumpyCorridorEnv(dataclasses.replace(config, n_obstacles=1))
        obs = env.reset(
            layout=dict(
                start_pos_ned=np.float32(pos),
                start_heading_rad=np.float32(heading),
                obstacles_ned=m.obstacles,
                obstacle_radii_m=m.radii,
                current_ned_mps=np.zeros(2, np.float32),
            )
        )
        for k, a in enumerate(pred["actions"]):
            assert a == int(np.argmax(demo_policy.probs(obs)))
            obs, *_ = env.step(a)
            np.testing.assert_allclose(env.pos_ned, pred["path_ned"][k + 1], atol=1e-6)


def test_prediction_horizon_and_straight_line(straight_policy):
    m = demo_support.mission(obstacles=[])
    config = check_policy_compatible(m, straight_policy)
    pred = predict_path(straight_policy, config, m.obstacles, m.radii, (1.0, 3.0), 0.0, 5)
    assert pred["outcome"] == "running" and len(pred["path_ned"]) == 6
    np.testing.assert_allclose(pred["path_ned"], [[1.0 + k, 3.0] for k in range(6)], atol=1e-6)
    full = predict_path(straight_policy, config, m.obstacles, m.radii, (1.0, 2.0), 0.0, 100)
    assert full["outcome"] == "out_of_area"  # (1, 2) north: the exit side outside the gate (3..9 m)
    full = predict_path(straight_policy, config, m.obstacles, m.radii, (1.0, 6.0), 0.0, 100)
    assert full["outcome"] == "success" and len(full["actions"]) == 13


# ---- divergence ---------------------------------------------------------------------------
def test_divergence_hand_cases_and_brute_force():
    path = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]
    # covered after 1 s at 0.5 m/s: (0, 0) -> (0.5, 0)
    assert divergence_m(path, 0.5, 1.0, [0.5, 0.3]) == pytest.approx(0.3)
    assert divergence_m(path, 0.5, 1.0, [0.2, 0.0]) == pytest.approx(0.0)  # lagging: fine
    assert divergence_m(path, 0.5, 1.0, [1.5, 0.0]) == pytest.approx(1.0)  # ahead: diverged
    assert divergence_m(path, 0.5, 0.0, [0.3, 0.4]) == pytest.approx(0.5)  # just decided
    assert divergence_m(path, 0.5, -1.0, [0.3, 0.4]) == pytest.approx(0.5)
    assert divergence_m(path, 0.5, 99.0, [1.0, 3.0]) == pytest.approx(2.0)  # whole path
    rng = np.random.default_rng(0)
    for _ in range(200):
        pts = np.cumsum(rng.normal(size=(rng.integers(1, 6), 2)), axis=0)
        speed, el, p = rng.uniform(0.1, 1.0), rng.uniform(0, 8), rng.normal(size=2) * 3
        # brute force: dense samples of the covered arc length
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0], np.cumsum(seg)])
        s = np.linspace(0, min(speed * el, cum[-1]), 4001)
        samples = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], -1)
        brute = np.min(np.linalg.norm(samples - p, axis=1))
        assert divergence_m(pts, speed, el, p) == pytest.approx(brute, abs=2e-3 * (1 + cum[-1]))
    assert point_polyline_distance([0, 1], [[0, 0]]) == pytest.approx(1.0)


# ---- the model ----------------------------------------------------------------------------
def test_model_alarm_on_synthetic_records(straight_policy):
    m = demo_support.mission(obstacles=[])
    start, config = start_record(m, straight_policy)
    model = TwinModel(straight_policy, divergence_m=0.5)
    model.feed(start)
    model.feed(
        {
            "kind": "decision",
            "t": 2.0,
            "index": 1,
            "pos_ned": [1.0, 6.0, 1.0],
            "heading_rad": 0.0,
            "action": 3,
        }
    )
    st = model.state()
    assert st["twin"]["path_ned"][1] == pytest.approx([2.0, 6.0])
    assert st["twin"]["agrees"] is True and st["twin"]["outcome"] == "success"
    assert st["decision"]["grid"] is not None and len(st["decision"]["rays"]) == 12  # observed
    model.feed(
        {
            "kind": "telemetry",
            "t": 3.0,
            "pos_ned": [1.5, 6.3, 1.0],
            "heading_rad": 0.0,
            "accepted": True,
        }
    )
    st = model.state()
    assert st["twin"]["divergence_m"] == pytest.approx(0.3) and not st["twin"]["alarm"]
    model.feed(
        {
            "kind": "telemetry",
            "t": 3.5,
            "pos_ned": [1.7, 6.8, 1.0],
            "heading_rad": 0.0,
            "accepted": True,
        }
    )
    st = model.state()
    assert st["twin"]["divergence_m"] == pytest.approx(0.8) and st["twin"]["alarm"]
    assert st["twin"]["alarm_count"] == 1 and st["twin"]["alarm_last_t"] == 3.5
    # a rejected fix is drawn, not used
    model.feed({"kind": "telemetry", "t": 3.6, "pos_ned": [9.0, 9.0, 1.0], "accepted": False})
    st = model.state()
    assert st["twin"]["divergence_m"] == pytest.approx(0.8) and st["link"]["rejected_fixes"] == 1
    assert model.fixes[-1] == [9.0, 9.0, False] and model.trail[-1] == [1.7, 6.8]
    # the next decision is judged against the old prediction, then refreshes it
    model.feed(
        {
            "kind": "decision",
            "t": 4.0,
            "index": 2,
            "pos_ned": [2.0, 7.0, 1.0],
            "heading_rad": 0.0,
            "action": 3,
        }
    )
    st = model.state()
    assert st["twin"]["alarm"] is False and st["twin"]["divergence_m"] == 0.0
    assert st["twin"]["divergence_max_m"] == pytest.approx(1.0)
    assert st["twin"]["path_ned"][0] == pytest.approx([2.0, 7.0])


def test_model_tolerates_missing_unknown_and_future_fields(straight_policy):
    model = TwinModel(straight_policy)
    junk = [
        {"kind": "telemetry"},  # before any start, no fields
        {"kind": "decision", "t": 1.0},
        {"kind": "start", "t": 0.0},  # no mission, no config
        {"kind": "telemetry", "t": 1.0, "pos_ned": [None, None, None]},
        {"kind": "telemetry", "t": 1.0, "pos_ned": "x"},
        {"kind": "decision", "t": 2.0, "pos_ned": [1, 2, 0], "obs": [1, 2]},
        {"kind": "weather", "t": 2.5, "wind": 3},
        {"t": 3.0},
        "not a dict",
        {"kind": "end", "t": 4.0},
    ]
    for r in junk:
        model.feed(r)
    st = model.state()
    json.dumps(st, allow_nan=False)
    assert st["twin"]["path_ned"] is None and "configuration" in st["twin"]["error"]
    assert st["link"]["heartbeat_age_s"] is None and st["safety"]["state"] == "ended"
    # tomorrow's records: link health, safety state and the shield's mask
    m = demo_support.mission()
    start, _ = start_record(m, straight_policy)
    model.feed(start)
    model.feed(
        {
            "kind": "telemetry",
            "t": 1.0,
            "pos_ned": [1, 6, 1],
            "heading_rad": 0.0,
            "accepted": True,
            "telemetry_age_s": 0.04,
            "heartbeat_age_s": 0.7,
            "rejected_frames": 2,
            "safety_state": "active",
        }
    )
    # the rewritten loop's decision record: estimate ("pose"), nested safety and link health,
    # the policy's own action and what an action filter made of it
    model.feed(
        {
            "kind": "decision",
            "t": 2.0,
            "pos_ned": [1.3, 6.2, 1],
            "heading_rad": 0.3,
            "pose": {"pos_ned": [1.1, 6.0], "heading_rad": 0.0, "depth_m": 1.0},
            "action": 2,
            "policy_action": 3,
            "filtered": "changed",
            "probs": [0, 0, 0, 1, 0, 0, 0],
            "shield_mask": [1, 1, 0, 1, 1, 1, 0],
            "safety": {"state": "hold", "reason": "stale telemetry"},
            "link": {"telemetry_age_s": 0.04, "heartbeat_age_s": 0.7, "bad_frames": 2,
                     "foreign_frames": 1, "rejected_fixes": 5, "signature_rejects": 0},
        }
    )  # fmt: skip
    st = model.state()
    link = st["link"]
    assert (
        link["telemetry_age_s"] == pytest.approx(0.04) and link["telemetry_age_source"] == "record"
    )
    assert link["heartbeat_age_s"] == pytest.approx(0.7) and link["rejected_frames"] == 2
    assert link["foreign_frames"] == 1 and link["rejected_fixes"] == 5
    assert st["safety"]["state"] == "hold" and st["safety"]["reason"] == "stale telemetry"
    assert st["decision"]["shield_mask"] == [1, 1, 0, 1, 1, 1, 0]
    assert st["decision"]["filtered"] == "changed" and st["decision"]["policy_action"] == 3
    # the twin starts from the estimate the decision used, and runs the bare policy
    assert st["twin"]["path_ned"][0] == pytest.approx([1.1, 6.0]) and st["twin"]["agrees"]
    later = model.state(now_t=2.5)["link"]  # ages grow while no record arrives
    assert later["telemetry_age_s"] == pytest.approx(0.54)
    assert later["heartbeat_age_s"] == pytest.approx(1.2)


@pytest.mark.slow
def test_model_on_simulated_missions_alarm_only_with_a_current(demo_policy, tmp_path):
    """The loop's own records: with no current the vehicle stays within 0.5 m of the twin;
    a 0.35 m/s cross current pushes it off by more (about current x decision period)."""
    m = demo_support.mission()
    maxima = {}
    for name, current in (("calm", (0.0, 0.0)), ("current", (0.0, -0.35))):
        start, heading = (1.0, 6.0, 1.0), 0.0
        params = SimParams(start_ned=start, start_heading_rad=heading, current_ned_mps=current)
        log = tmp_path / f"{name}.jsonl"
        result, _, _ = simulated_run(m, demo_policy, time_scale=10.0, params=params, log_path=log)
        assert result.exit_code.name == "GATE_REACHED", (name, result.reason)
        model = TwinModel(demo_policy, divergence_m=0.5)
        for r in read_log(log):
            model.feed(r)
        st = model.state()["twin"]
        assert st["predictions"] >= 3
        maxima[name] = (st["divergence_max_m"], st["alarm_count"])
    assert maxima["calm"][0] < 0.35 and maxima["calm"][1] == 0, maxima
    assert maxima["current"][0] > 0.5 and maxima["current"][1] >= 1, maxima


# ---- the server ---------------------------------------------------------------------------
def ws_url(server):
    return f"ws://127.0.0.1:{server.port}/ws"


def test_parse_host_port_and_loopback():
    assert parse_host_port("8765") == ("127.0.0.1", 8765)
    assert parse_host_port("0.0.0.0:80") == ("0.0.0.0", 80)
    assert parse_host_port("[::1]:0") == ("::1", 0)
    for bad in ("", "x", "host:", "1:99999", ":-1"):
        with pytest.raises(ValueError, match=r"\[HOST:\]PORT"):
            parse_host_port(bad)
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.2.2")


@pytest.mark.slow
def test_publish_from_another_thread_reaches_a_page(straight_policy):
    from websockets.sync.client import connect

    m = demo_support.mission()
    start, _ = start_record(m, straight_policy)
    with TwinServer(port=0, policy=straight_policy, rate_hz=20) as server:
        with connect(ws_url(server)) as ws:
            first = json.loads(ws.recv(timeout=5))
            assert first["type"] == "full" and first["state"]["records"] == 0
            assert first["state"]["pose"] is None  # nothing yet: the page shows "-"
            n = 3000
            durations = []

            def producer():
                server.publish(start)
                for i in range(n):
                    rec = {
                        "kind": "telemetry",
                        "t": 0.01 * i,
                        "pos_ned": [1 + 0.004 * i, 6, 1],
                        "heading_rad": 0.0,
                        "accepted": True,
                    }
                    t0 = time.perf_counter()
                    server.publish(rec)
                    durations.append(time.perf_counter() - t0)

            th = threading.Thread(target=producer)
            th.start()
            th.join(10)
            trail, msgs, t_end = [], [], time.monotonic() + 10
            while time.monotonic() < t_end:
                msg = json.loads(ws.recv(timeout=5))
                msgs.append(msg)
                trail = msg["trail"] if msg["type"] == "full" else trail + msg["trail"]
                if msg["state"]["records"] == n + 1:
                    break
            assert msgs[-1]["state"]["records"] == n + 1, "not every record reached the model"
            assert len(trail) == n and trail[-1] == pytest.approx([1 + 0.004 * (n - 1), 6])
            assert msgs[-1]["state"]["pose"]["pos_ned"] == trail[-1]
            # A deque append: cheap (the median; a single publish can still be descheduled
            # for a second on a loaded host, so no bound on the slowest one) ...
            assert np.median(durations) < 50e-6
            assert server.stats["dropped"] == 0
            # ... and it never waits for the server: with the server's loop stalled (a
            # blocking callback on it), publishes from this thread still all return.
            stall, stalled = threading.Event(), threading.Event()
            server._loop.call_soon_threadsafe(lambda: (stalled.set(), stall.wait(10)))
            assert stalled.wait(5), "the server's loop did not run the stalling callback"
            rec = {"kind": "telemetry", "t": 30.0, "pos_ned": [13, 6, 1], "heading_rad": 0.0}
            try:
                pub = threading.Thread(target=lambda: [server.publish(rec) for _ in range(100)])
                pub.start()
                pub.join(5)
                assert not pub.is_alive(), "publish waited for the stalled server loop"
            finally:
                stall.set()
            n += 100  # the same record again: the trail and the count grow by 100
            t0 = time.monotonic()
            count = 0
            while time.monotonic() - t0 < 2.0:  # 40 at the nominal rate; a slow host: fewer
                ws.recv(timeout=5)
                count += 1
            assert count >= 10, f"{count} updates in 2 s at rate_hz 20"
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/api/state") as r:
            st = json.loads(r.read())
        assert st["state"]["server"]["mode"] == "live" and st["state"]["records"] == n + 1
        for path in ("/", "/static/twin.js", "/static/twin.css"):
            with urllib.request.urlopen(f"http://127.0.0.1:{server.port}{path}") as r:
                body = r.read().decode()
                assert r.status == 200 and "http://" not in body and "https://" not in body


def test_slow_client_is_coalesced_then_dropped_without_holding_others():
    from websockets.sync.client import connect

    with TwinServer(port=0, rate_hz=20, send_timeout_s=0.5, send_buffer_bytes=16384) as server:
        # a page that connects and never reads: a raw socket, tiny receive buffer
        slow = socket.socket()
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.connect(("127.0.0.1", server.port))
        slow.sendall(
            b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade"
            b"\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        with connect(ws_url(server)) as ws:
            ws.recv(timeout=5)
            server.publish({"kind": "start", "t": 0.0})
            t_pub = time.perf_counter()
            for i in range(40000):  # big messages: fills the slow page's buffers
                server.publish(
                    {
                        "kind": "telemetry",
                        "t": 0.001 * i,
                        "pos_ned": [0.0001 * i, 1.0, 0.0],
                        "accepted": True,
                    }
                )
            # publish is a deque append (~20 ms for all 40 000 on an idle core); a publish that
            # waited on the stalled page would take the send timeout per message instead
            assert time.perf_counter() - t_pub < 15.0
            # the reading page keeps getting updates until the backlog is fed and the stalled
            # page dropped (a slow host takes seconds: the deadline is generous, the counts
            # are what is checked)
            t0, got, st = time.monotonic(), 0, None
            while time.monotonic() - t0 < 30.0:
                st = json.loads(ws.recv(timeout=10))["state"]
                got += 1
                fed = st["records"] + st["server"]["stats"]["dropped"] == 40001
                if got >= 5 and fed and server.stats["clients_dropped"] >= 1:
                    break
            assert got >= 5, f"the reading page got {got} updates (rate_hz 20)"
            # every record reached the model or was counted as dropped (queue bound 20000)
            assert st["records"] + st["server"]["stats"]["dropped"] == 40001
            assert st["server"]["stats"]["dropped"] > 0
            assert server.stats["clients_dropped"] >= 1
            assert server.stats["clients"] == 1
        slow.close()


@pytest.mark.slow
def test_a_burst_is_fed_over_several_ticks_while_the_page_gets_updates():
    """A backlog is fed a budget per tick, not in one go: the page sees the twin catch up.
    Each record is made to take 1 ms, so 1 000 of them (a second of feeding) span ~40 ticks
    of a 20 Hz server with its 25 ms budget; fed in one tick, no update would show a
    partial count."""
    from websockets.sync.client import connect

    with TwinServer(port=0, rate_hz=20) as server:
        feed = server.model.feed

        def slow_feed(rec):
            time.sleep(0.001)
            feed(rec)

        server.model.feed = slow_feed
        with connect(ws_url(server)) as ws:
            ws.recv(timeout=5)
            server.publish({"kind": "start", "t": 0.0})
            for i in range(1000):
                server.publish({"kind": "telemetry", "t": 0.1 * i, "pos_ned": [0.0, 1.0, 0.0]})
            partial, t0 = set(), time.monotonic()
            while time.monotonic() - t0 < 30.0:
                n = json.loads(ws.recv(timeout=10))["state"]["records"]
                if n == 1001:
                    break
                partial.add(n)
            assert n == 1001
            assert len(partial - {0}) >= 5, f"updates while the burst was fed: {sorted(partial)}"
        assert server.stats["tick_ms_max"] < 1000


def test_replay_source_plays_seeks_and_clamps(straight_policy):
    m = demo_support.mission(obstacles=[])
    start, _ = start_record(m, straight_policy)
    recs = (
        [start]
        + [
            {
                "kind": "telemetry",
                "t": float(k),
                "pos_ned": [1 + 0.5 * k, 6, 1],
                "heading_rad": 0.0,
                "accepted": True,
            }
            for k in range(1, 11)
        ]
        + [{"kind": "end", "t": 10.0, "exit_name": "GATE_REACHED", "reason": "gate"}]
    )
    with pytest.raises(ValueError, match="start"):
        ReplaySource(recs[1:])
    with pytest.raises(ValueError, match="speed"):
        ReplaySource(recs, speed=0)
    r = ReplaySource(recs, speed=1.0, playing=False)
    model = TwinModel()
    r.advance(model, model.feed)
    assert model.records == 1  # t = 0: the start record only
    r.seek(5.0)
    r.advance(model, model.feed)
    assert model.state()["pose"]["pos_ned"] == [3.5, 6.0] and len(model.trail) == 5
    epoch = model.epoch
    r.seek(2.0)  # back: rebuilt from the start record
    r.advance(model, model.feed)
    assert model.epoch != epoch and len(model.trail) == 2
    r.seek(99)
    r.advance(model, model.feed)
    assert r.t == 10.0 and not r.playing and model.state()["end"]["exit_name"] == "GATE_REACHED"
    r.set_speed(100.0)
    r.play()  # at the end: starts over
    time.sleep(0.05)
    r.advance(model, model.feed)
    r.advance(model, model.feed)
    assert r.playing and 0.0 <= r.t < 10.0


def test_run_cli_refuses_a_bad_twin_address(capsys):
    from jaxrov.deploy.run import main

    assert main(["--sim", "--twin", "nohost:notaport"]) == 3
    assert "[HOST:]PORT" in capsys.readouterr().err
    assert main(["--sim", "--twin", "0", "--twin-divergence-m", "-1"]) == 3
    assert "--twin-divergence-m" in capsys.readouterr().err
    assert main(["--sim", "--twin-stop"]) == 3
    assert "--twin-stop needs --twin" in capsys.readouterr().err


def test_replay_cli_refuses_bad_logs(tmp_path, capsys):
    from jaxrov.deploy.report import main as report_main
    from jaxrov.deploy.twin.__main__ import main as twin_main

    assert twin_main(["replay", str(tmp_path / "missing.jsonl")]) == 3
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"kind": "telemetry", "t": 1.0}\n')
    assert report_main([str(bad), "--serve", "--port", "0"]) == 3  # delegates to the replay
    assert "no 'start' record" in capsys.readouterr().err
    assert twin_main(["replay", str(bad), "--speed", "0"]) == 3


def test_bare_loop_imports_no_web_stack_and_the_twin_no_jax():
    import os
    import subprocess
    import sys

    code = (
        "import sys, jaxrov.deploy.run, jaxrov.deploy.loop, jaxrov.deploy.twin, "
        "jaxrov.deploy.twin.server, jaxrov.deploy.twin.model\n"
        "bad = [m for m in ('starlette', 'uvicorn', 'websockets', 'jax') if m in sys.modules]\n"
        "assert not bad, bad"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=root)


def test_stop_endpoint_needs_its_header_and_token_and_calls_the_safety_path():
    calls = []

    def post(server, headers):
        req = urllib.request.Request(
            f"http://127.0.0.1:{server.port}/api/stop", data=b"", method="POST", headers=headers
        )
        try:
            with urllib.request.urlopen(req) as r:
                return r.status
        except urllib.error.HTTPError as e:
            return e.code

    with TwinServer(port=0) as server:  # read-only by default
        assert post(server, {"X-Twin-Stop": "1"}) == 404
        assert json.loads(server._message(None))["state"]["server"]["stop_enabled"] is False
    with TwinServer(port=0, on_stop=lambda: calls.append(1)) as server:  # loopback: no token
        assert server.token is None and "token" not in server.url
        assert post(server, {}) == 403 and not calls  # a plain cross-site form post
        assert post(server, {"X-Twin-Stop": "1"}) == 200 and calls == [1]
        # a DNS-rebinding page names another Host: refused on a loopback bind
        assert post(server, {"X-Twin-Stop": "1", "Host": "evil.example"}) == 400
        assert calls == [1]
    with TwinServer(port=0, on_stop=lambda: calls.append(2), require_token=True) as server:
        assert server.token and f"?token={server.token}" in server.url
        assert post(server, {"X-Twin-Stop": "1"}) == 403
        assert post(server, {"X-Twin-Stop": "1", "X-Twin-Token": "x" + server.token}) == 403
        assert calls == [1]
        assert post(server, {"X-Twin-Stop": "1", "X-Twin-Token": server.token}) == 200
        assert calls == [1, 2] and server.stop_requests == 1
    assert TwinServer("192.0.2.1", 0, on_stop=print).require_token  # beyond loopback (unbound)


def test_live_telemetry_age_grows_while_no_fix_arrives():
    with TwinServer(port=0, rate_hz=20) as server:
        server.publish({"kind": "start", "t": 0.0, "time_scale": 2.0})
        server.publish({"kind": "telemetry", "t": 1.0, "pos_ned": [1, 2, 0], "accepted": True})
        time.sleep(0.2)

        def age():  # the state is computed inside the call: bracket it with the wall clock
            t0 = time.monotonic()
            a = json.loads(server._message(None))["state"]["link"]["telemetry_age_s"]
            return a, t0, time.monotonic()

        a1, s1, e1 = age()
        time.sleep(0.5)
        a2, s2, e2 = age()
        # the age grows at twice the wall clock (time scale 2), however the host schedules us
        assert a1 is not None and 2 * (s2 - e1) - 0.02 <= a2 - a1 <= 2 * (e2 - s1) + 0.02
        assert a2 - a1 >= 0.98  # at least 0.5 s wall x 2
