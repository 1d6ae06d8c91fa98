"""The twin's web server: Starlette + uvicorn in its own thread, a WebSocket to the page.

:class:`TwinServer` owns one thread with one asyncio event loop. The control loop only
calls :meth:`TwinServer.publish` (a ``deque.append``: thread-safe in CPython, O(1), never
blocks, no lock shared with the server). Every ``1 / rate_hz`` seconds the server thread
drains the queue into its :class:`~jaxrov.deploy.twin.model.TwinModel` (which computes the
twin's prediction at each decision record, off the control path) and wakes every
connected page; a burst is drained over several ticks (``feed_budget_s`` a tick), so the
pages never freeze while it is fed. Each page has one pending-update flag, not a queue: a
slow page gets fewer, newer updates (coalesced) and never holds up the others or the loop;
a page that cannot take an update for ``send_timeout_s`` is dropped. Updates carry the
latest state plus the trail points the page has not yet received.

Routes: ``/`` the page, ``/static/*`` its assets (package data: no CDN, no web font; three.js
vendored under ``static/vendor/three``), ``/api/state`` the latest state as JSON,
``/api/site`` and ``/site/NAME`` the 3D view's site model (its description, its files),
``/ws`` the WebSocket (JSON messages, see :meth:`TwinServer._message`), ``/api/stop``
(POST; only with ``on_stop``, see :class:`TwinServer`). Read-only by default: otherwise the
only messages a page may send are replay controls (play, pause, seek, speed), and only to a
replay. Bound to loopback, requests must name a loopback ``Host`` (a DNS-rebinding page
cannot read the twin).
"""

from __future__ import annotations

import asyncio
import collections
import hmac
import ipaddress
import itertools
import json
import math
import os
import secrets
import socket
import threading
import time

from jaxrov.deploy.twin.model import TwinModel, to_json_safe

STATIC_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1", "[::1]")


def is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_host_port(spec: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``"PORT"``, ``"HOST:PORT"`` or ``"[V6]:PORT"`` -> ``(host, port)``; ValueError with
    the expected form otherwise. Port 0 picks a free port."""
    s = str(spec).strip()
    host, _, port = s.rpartition(":")
    host = host.strip("[]") or default_host
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not 0 <= p <= 65535:
        raise ValueError(
            f"--twin expects [HOST:]PORT (e.g. 8765 or 0.0.0.0:8765, port 0..65535), got {spec!r}"
        )
    return host, p


#: Trail points (and position fixes) per websocket message, at most (:meth:`TwinServer._message`).
MAX_POINTS_PER_MESSAGE = 5000


class ReplaySource:
    """Plays a finished mission log into a :class:`TwinModel` at ``speed`` x mission time.

    Driven by the server thread (:meth:`advance` once per tick). Controls: :meth:`play`,
    :meth:`pause`, :meth:`seek` (mission seconds), :meth:`set_speed`."""

    def __init__(self, records: list[dict], speed: float = 1.0, playing: bool = True):
        recs = [r for r in records if isinstance(r, dict)]
        if not any(r.get("kind") == "start" for r in recs):
            raise ValueError("not a mission log: no 'start' record")
        self.records = recs
        ts = [float(r["t"]) for r in recs if isinstance(r.get("t"), (int, float))]
        self.t0, self.t1 = (min(ts), max(ts)) if ts else (0.0, 0.0)
        self.set_speed(speed)
        self.t = self.t0
        self.playing = bool(playing)
        self._i = 0
        self._wall = None
        self._seek_to = None

    def set_speed(self, speed: float) -> None:
        speed = float(speed)
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"replay speed must be > 0, got {speed}")
        self.speed = speed

    def play(self) -> None:
        if self.t >= self.t1:
            self.seek(self.t0)
        self.playing = True

    def pause(self) -> None:
        self.playing = False

    def seek(self, t: float) -> None:
        self._seek_to = min(max(float(t), self.t0), self.t1)

    def advance(self, model: TwinModel, feed, deadline: float | None = None) -> None:
        """Feed the records up to the replay's clock. With ``deadline`` (a
        ``time.monotonic()`` value) stop feeding there; the next call goes on from where this
        one stopped (a seek across a long log is fed over several ticks, not in one)."""
        now = time.monotonic()
        if self._seek_to is not None:
            target, self._seek_to = self._seek_to, None
            if target < self.t:
                self._i = 0  # re-fed from the start record, which rebuilds the model
            self.t = target
        elif self.playing and self._wall is not None:
            self.t = min(self.t1, self.t + (now - self._wall) * self.speed)
        self._wall = now
        recs = self.records
        while self._i < len(recs):
            t = recs[self._i].get("t")
            if isinstance(t, (int, float)) and t > self.t:
                break
            feed(recs[self._i])
            self._i += 1
            if deadline is not None and time.monotonic() >= deadline:
                break
        if self.t >= self.t1 and self._i >= len(recs):
            self.playing = False

    def site_transform(self) -> dict | None:
        """The logged mission's ``site_transform`` (the 3D twin's site frame), if any."""
        start = next(r for r in self.records if r.get("kind") == "start")
        m = start.get("mission")
        st = m.get("site_transform") if isinstance(m, dict) else None
        return st if isinstance(st, dict) else None

    def info(self) -> dict:
        return {
            "t0": self.t0,
            "t1": self.t1,
            "t": self.t,
            "speed": self.speed,
            "playing": self.playing,
            "records": len(self.records),
            "fed": self._i,
        }


class _Client:
    def __init__(self):
        self.wake = asyncio.Event()
        self.epoch = None
        self.static_version = None
        self.n_trail = 0
        self.n_fixes = 0
        self.sent = 0


class TwinServer:
    """Serve the twin page on ``host:port`` (port 0: a free one; see :attr:`port`).

    ``policy``: the mission's :class:`~jaxrov.export.NumpyPolicy` for the prediction
    (optional); ``divergence_m``: the alarm threshold (m, see
    :mod:`jaxrov.deploy.twin.model`); ``horizon_steps``: prediction length limit;
    ``rate_hz``: page updates per second; ``replay``: a :class:`ReplaySource` (then
    :meth:`publish` is not used); ``max_pending``: records waiting to be fed before the
    oldest are dropped (counted in ``stats["dropped"]``); ``send_timeout_s``: a page that
    takes no update for this long is disconnected; ``send_buffer_bytes``: the kernel send
    buffer of each page's connection (default: the system's), which with uvicorn's 64 KiB
    write buffer bounds the memory a stalled page can hold.

    ``on_stop``: a callable that requests the mission's stop through the loop's safety path
    (``lambda: runner.request_stop(signal.SIGINT)``, the same as Ctrl-C); given, the page
    shows a STOP button (two clicks) that POSTs ``/api/stop``. The request must carry the
    header ``X-Twin-Stop: 1`` (a cross-site page cannot send it without a CORS preflight,
    which is never granted) and, when ``require_token`` (default: bound beyond loopback),
    ``X-Twin-Token``: :attr:`token`, which :attr:`url` carries as ``?token=``.

    ``site``: a checked :class:`~jaxrov.deploy.site.SiteModel` for the page's 3D view
    (``/api/site`` describes it, ``/site/NAME`` serves its files and nothing else).

    ``start()`` binds (raising ``OSError`` with the address if it cannot) and returns once
    serving; ``stop()`` ends the thread."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        policy=None,
        divergence_m: float = 0.5,
        horizon_steps: int = 50,
        rate_hz: float = 10.0,
        replay: ReplaySource | None = None,
        max_pending: int = 20000,
        send_timeout_s: float = 10.0,
        send_buffer_bytes: int | None = None,
        on_stop=None,
        require_token: bool | None = None,
        site=None,
    ):
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 100):
            raise ValueError(f"rate_hz must be in (0, 100], got {rate_hz}")
        self.host, self._port = host, int(port)
        self.model = TwinModel(policy, divergence_m=divergence_m, horizon_steps=horizon_steps)
        self.rate_hz = float(rate_hz)
        #: seconds of record feeding per tick at most (half the tick period, at most 50 ms)
        self.feed_budget_s = min(0.5 / self.rate_hz, 0.05)
        self.replay = replay
        self.send_timeout_s = float(send_timeout_s)
        self.send_buffer_bytes = send_buffer_bytes
        self.on_stop = on_stop  # may be set after start(); read at each request
        self.site = site
        self.require_token = (not is_loopback(host)) if require_token is None else require_token
        self.token = secrets.token_urlsafe(16) if self.require_token else None
        self.stop_requests = 0
        self._queue: collections.deque = collections.deque(maxlen=int(max_pending))
        self._max_pending = int(max_pending)
        self._clients: set = set()
        self._loop = None
        self._server = None
        self._thread = None
        self._ready = threading.Event()
        self._startup_error = None
        self._last_publish = None
        self._last_fed = None
        self._publish_count = itertools.count(1)
        self._n_published = 0
        self._n_popped = 0
        self._tick = 0
        self._state_cache = (None, None)
        self.stats = {
            "published": 0,
            "dropped": 0,
            "fed": 0,
            "feed_errors": 0,
            "last_feed_error": None,
            "ticks": 0,
            "messages_sent": 0,
            "clients": 0,
            "clients_dropped": 0,
            "tick_ms_max": 0.0,
        }

    # ---- the control loop's side ------------------------------------------------------
    def publish(self, record: dict) -> None:
        """Hand one mission-log record to the twin. Thread-safe, O(1), never blocks, never
        raises for a bad record (the server thread skips it). Do not mutate ``record``
        afterwards."""
        now = time.monotonic()
        self._queue.append((now, record))  # a full deque drops its oldest entry
        self._n_published = next(self._publish_count)  # atomic in CPython, any thread
        self._last_publish = now

    # ---- life cycle -------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self._port

    @property
    def url(self) -> str:
        h = self.host
        if h in ("0.0.0.0", "::", ""):
            h = socket.gethostname()
        elif ":" in h:
            h = f"[{h}]"
        tok = f"?token={self.token}" if self.token and self.on_stop is not None else ""
        return f"http://{h}:{self._port}/{tok}"

    def start(self, timeout_s: float = 15.0) -> TwinServer:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if self.send_buffer_bytes:  # inherited by every accepted connection (Linux)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, int(self.send_buffer_bytes))
        try:
            sock.bind((self.host, self._port))
        except OSError as e:
            sock.close()
            raise OSError(e.errno, f"twin server cannot bind {self.host}:{self._port}: {e}") from e
        sock.listen(64)
        sock.setblocking(False)
        self._port = sock.getsockname()[1]
        self._thread = threading.Thread(
            target=self._thread_main, args=(sock,), name="TwinServer", daemon=True
        )
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"twin server did not start within {timeout_s} s")
        if self._startup_error is not None:
            raise RuntimeError(f"twin server failed to start: {self._startup_error}")
        return self

    def stop(self, timeout_s: float = 5.0, flush_s: float = 1.0) -> None:
        """Stop serving. First waits (up to ``flush_s``) until the records published so far
        have reached the pages, so they show how the mission ended."""
        t_end = time.monotonic() + max(0.0, flush_s)
        tick = self._tick
        while (
            self._thread is not None
            and self._thread.is_alive()
            and time.monotonic() < t_end
            and (self._queue or self._tick < tick + 2)
        ):
            time.sleep(0.01)
        srv, loop = self._server, self._loop
        if srv is not None:
            srv.should_exit = True
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(lambda: None)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ---- the server thread ------------------------------------------------------------
    def _thread_main(self, sock) -> None:
        try:
            asyncio.run(self._main(sock))
        except BaseException as e:  # noqa: BLE001 - report, never take the process down
            self._startup_error = f"{type(e).__name__}: {e}"
            self._ready.set()

    def _app(self):
        from starlette.applications import Starlette
        from starlette.middleware import Middleware
        from starlette.middleware.trustedhost import TrustedHostMiddleware
        from starlette.responses import FileResponse, JSONResponse, Response
        from starlette.routing import Mount, Route, WebSocketRoute
        from starlette.staticfiles import StaticFiles

        async def index(_request):
            return FileResponse(
                os.path.join(STATIC_DIR, "index.html"), headers={"Cache-Control": "no-store"}
            )

        async def favicon(_request):
            return Response(status_code=204)

        async def stop(request):
            if self.on_stop is None or self.replay is not None:
                return JSONResponse({"error": "this twin is read-only (no STOP)"}, 404)
            if request.headers.get("x-twin-stop") != "1":
                return JSONResponse({"error": "missing header X-Twin-Stop: 1"}, 403)
            if self.require_token and not hmac.compare_digest(
                request.headers.get("x-twin-token", ""), self.token or ""
            ):
                return JSONResponse({"error": "wrong or missing X-Twin-Token"}, 403)
            self.stop_requests += 1
            try:
                self.on_stop()
            except Exception as e:  # noqa: BLE001 - say so; Ctrl-C still works
                return JSONResponse({"error": f"stop failed: {type(e).__name__}: {e}"}, 500)
            return JSONResponse({"stopping": True})

        async def state(_request):
            return JSONResponse(json.loads(self._message(None)))

        async def site_info(_request):  # the 3D view's site model (issue 35)
            return JSONResponse({"site": None if self.site is None else self.site.info()})

        async def site_file(request):
            name = request.path_params["name"]
            path = None if self.site is None else self.site.files.get(name)
            if path is None:  # only the checked model's own files are served
                return JSONResponse({"error": f"no site file {name!r}"}, 404)
            return FileResponse(path, headers={"Cache-Control": "no-store"})

        middleware = []
        if is_loopback(self.host):
            middleware.append(
                Middleware(TrustedHostMiddleware, allowed_hosts=["127.0.0.1", "localhost", "[::1]"])
            )
        return Starlette(
            routes=[
                Route("/", index),
                Route("/api/state", state),
                Route("/api/site", site_info),
                Route("/site/{name:path}", site_file),
                Route("/favicon.ico", favicon),
                Route("/api/stop", stop, methods=["POST"]),
                WebSocketRoute("/ws", self._ws),
                Mount("/static", StaticFiles(directory=STATIC_DIR), name="static"),
            ],
            middleware=middleware,
        )

    async def _main(self, sock) -> None:
        import uvicorn

        self._loop = asyncio.get_running_loop()
        config = uvicorn.Config(
            self._app(),
            log_level="warning",
            lifespan="off",
            ws="websockets-sansio",
            access_log=False,
            ws_ping_interval=None,
        )
        self._server = uvicorn.Server(config)
        pump = asyncio.create_task(self._pump())
        serve = asyncio.create_task(self._server.serve(sockets=[sock]))
        while not self._server.started and not serve.done():
            await asyncio.sleep(0.01)
        if serve.done() and serve.exception() is not None:
            self._startup_error = repr(serve.exception())
        self._ready.set()
        try:
            await serve
        finally:
            pump.cancel()
            for c in list(self._clients):
                c.wake.set()

    def _feed(self, rec, published_at: float | None = None) -> None:
        try:
            self.model.feed(rec)
            self.stats["fed"] += 1
            self._last_fed = published_at
        except Exception as e:  # noqa: BLE001 - one bad record must not stop the twin
            self.stats["feed_errors"] += 1
            self.stats["last_feed_error"] = f"{type(e).__name__}: {e}"

    async def _pump(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while True:
            t0 = time.monotonic()
            # a burst (a backlog, a long seek) is fed over several ticks: the pages keep
            # getting updates meanwhile (fed in one go, 20 000 records held every page ~1 s)
            deadline = t0 + self.feed_budget_s
            q = self._queue
            while q and time.monotonic() < deadline:
                at, rec = q.popleft()
                self._n_popped += 1
                self._feed(rec, at)
            # exact once the producer pauses: published = popped + queued + dropped
            self.stats["published"] = n_pub = self._n_published
            self.stats["dropped"] = max(0, n_pub - self._n_popped - len(q))
            if self.replay is not None:
                try:
                    self.replay.advance(self.model, self._feed, deadline)
                except Exception as e:  # noqa: BLE001 - the page goes on with what it has
                    self.stats["feed_errors"] += 1
                    self.stats["last_feed_error"] = f"replay: {type(e).__name__}: {e}"
            self._tick += 1
            self.stats["ticks"] = self._tick
            for c in self._clients:
                c.wake.set()
            dt = (time.monotonic() - t0) * 1e3
            self.stats["tick_ms_max"] = max(self.stats["tick_ms_max"], dt)
            nxt = max(nxt + period, time.monotonic() + 0.2 * period)
            await asyncio.sleep(nxt - time.monotonic())

    def _now_t(self):
        """Mission time now: the replay's clock, or live the last record's time plus the wall
        time since it was published, times the mission's time scale."""
        if self.replay is not None:
            return self.replay.t
        m = self.model
        if m.t is None or self._last_fed is None:
            return None
        scale = m.static.get("time_scale") or 1.0
        return m.t + (time.monotonic() - self._last_fed) * float(scale)

    def _state_json(self) -> str:
        tick, js = self._state_cache
        if tick != self._tick or js is None:
            try:
                st = self.model.state(self._now_t())
            except Exception as e:  # noqa: BLE001 - a page that says why beats a dead page
                st = {"error": f"twin state failed: {type(e).__name__}: {e}"}
            st["server"] = {
                "mode": "replay" if self.replay is not None else "live",
                "rate_hz": self.rate_hz,
                "tick": self._tick,
                "wall_age_s": None
                if self._last_publish is None
                else time.monotonic() - self._last_publish,
                "stats": dict(self.stats),
                "replay": None if self.replay is None else self.replay.info(),
                "stop_enabled": self.on_stop is not None and self.replay is None,
                "stop_needs_token": self.require_token,
                "stop_requests": self.stop_requests,
            }
            js = json.dumps(to_json_safe(st), allow_nan=False, default=str)
            self._state_cache = (self._tick, js)
        return js

    def _message(self, client: _Client | None) -> str:
        """``{"type": "full" | "delta", "epoch", "state", "trail": [[n, e]...] new points,
        "fixes": [[n, e, accepted]...] new fixes, "static": mission geometry (full only)}``.
        ``full`` (static + trail from its start) when the client is new or the model was
        rebuilt. At most :data:`MAX_POINTS_PER_MESSAGE` trail points and as many fixes go in one
        message; the rest follow in the next ones (after a burst of records, one message
        holding them all outgrew a websocket client's 1 MiB frame limit)."""
        m = self.model
        full = (
            client is None or client.epoch != m.epoch or client.static_version != m.static_version
        )
        n_trail, n_fixes = (0, 0) if full else (client.n_trail, client.n_fixes)
        cap = MAX_POINTS_PER_MESSAGE
        trail, fixes = m.trail[n_trail : n_trail + cap], m.fixes[n_fixes : n_fixes + cap]
        head = {"type": "full" if full else "delta", "epoch": m.epoch}
        if full:
            head["static"] = m.static
        if client is not None:
            client.epoch, client.static_version = m.epoch, m.static_version
            client.n_trail, client.n_fixes = n_trail + len(trail), n_fixes + len(fixes)
        body = json.dumps(
            to_json_safe({**head, "trail": trail, "fixes": fixes}), allow_nan=False, default=str
        )
        return body[:-1] + ', "state": ' + self._state_json() + "}"

    async def _ws(self, ws) -> None:
        from starlette.websockets import WebSocketDisconnect

        await ws.accept()
        client = _Client()
        self._clients.add(client)
        self.stats["clients"] = len(self._clients)
        reader = asyncio.create_task(self._read(ws))
        try:
            client.wake.set()
            while not (self._server is not None and self._server.should_exit):
                await client.wake.wait()
                client.wake.clear()
                if reader.done():
                    break
                msg = self._message(client)
                try:
                    await asyncio.wait_for(ws.send_text(msg), self.send_timeout_s)
                except TimeoutError:
                    self.stats["clients_dropped"] += 1
                    break
                client.sent += 1
                self.stats["messages_sent"] += 1
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        except Exception:  # noqa: BLE001 - a websocket library's closed-connection error
            pass
        finally:
            reader.cancel()
            self._clients.discard(client)
            self.stats["clients"] = len(self._clients)
            try:
                await ws.close()
            except Exception:  # noqa: BLE001
                pass

    async def _read(self, ws) -> None:
        """Replay controls from the page; anything else (and anything in live mode) is
        ignored: the twin is read-only."""
        while True:
            try:
                text = await ws.receive_text()
            except Exception:  # noqa: BLE001 - disconnected
                return
            r = self.replay
            if r is None:
                continue
            try:
                cmd = json.loads(text)
                c = cmd.get("cmd")
                if c == "play":
                    r.play()
                elif c == "pause":
                    r.pause()
                elif c == "seek":
                    r.seek(float(cmd["t"]))
                elif c == "speed":
                    r.set_speed(float(cmd["speed"]))
            except (ValueError, TypeError, KeyError, AttributeError):
                continue
