"""``python -m jaxrov.deploy.twin replay mission.jsonl [--speed X] [--port P]``: play a
finished mission on the twin page (``http://127.0.0.1:P/``) with a time slider."""

from __future__ import annotations

import argparse
import os
import sys
import time


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m jaxrov.deploy.twin",
        description="The live digital twin's page, for a finished mission (replay).",
    )
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("replay", help="play a mission.jsonl on the twin page")
    r.add_argument("log", help="mission log (JSONL) written by python -m jaxrov.deploy.run")
    r.add_argument("--speed", type=float, default=1.0, help="x mission time (default 1)")
    r.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0: any free)")
    r.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    r.add_argument(
        "--policy",
        help="the mission's policy.npz: recompute the twin's predictions and divergence "
        "(without it the page shows the logged shadow run only)",
    )
    r.add_argument(
        "--twin-divergence-m",
        type=float,
        default=0.5,
        help="divergence alarm threshold, m (default 0.5)",
    )
    r.add_argument("--paused", action="store_true", help="start paused at the beginning")
    r.add_argument("--duration", type=float, help="serve this many seconds, then exit")
    return ap


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    from jaxrov.deploy.log import read_log
    from jaxrov.deploy.twin import check_web_stack
    from jaxrov.deploy.twin.server import ReplaySource, TwinServer

    if not os.path.isfile(a.log):
        print(f"error: log not found: {a.log}", file=sys.stderr)
        return 3
    try:
        check_web_stack()
        policy = None
        if a.policy:
            from jaxrov.export import NumpyPolicy

            policy = NumpyPolicy.load(a.policy)
        replay = ReplaySource(read_log(a.log), speed=a.speed, playing=not a.paused)
        server = TwinServer(
            a.host, a.port, policy=policy, divergence_m=a.twin_divergence_m, replay=replay
        ).start()
    except (ImportError, ValueError, OSError) as e:
        print(f"error: {a.log}: {e}", file=sys.stderr)
        return 3
    print(
        f"replaying {a.log} ({replay.t1 - replay.t0:.1f} mission s, x{a.speed}) on "
        f"{server.url}  (Ctrl-C to stop)",
        flush=True,
    )
    try:
        t_end = None if a.duration is None else time.monotonic() + a.duration
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
