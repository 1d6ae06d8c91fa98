"""``python -m jaxrov.deploy.twin replay mission.jsonl [--speed X] [--port P] [--twin-site F]``:
play a finished mission on the twin page (``http://127.0.0.1:P/``) with a time slider, in 2D
and 3D (the site's transform: the logged mission's ``site_transform`` under the flags)."""

from __future__ import annotations

import os
import sys
import time

from jaxrov.deploy import cli


def main(argv=None) -> int:
    a = cli.twin_parser().parse_args(argv)
    from jaxrov.deploy.log import read_log
    from jaxrov.deploy.site import SiteError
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
        site = cli.site_from_args(a, replay.site_transform())  # the 3D twin (issue 35)
        server = TwinServer(
            a.host,
            a.port,
            policy=policy,
            divergence_m=a.twin_divergence_m,
            replay=replay,
            site=site,
        ).start()
    except SiteError as e:  # before the ValueError below: the message names the site file
        print(f"error: {e}", file=sys.stderr)
        return 3
    except (ImportError, ValueError, OSError) as e:
        print(f"error: {a.log}: {e}", file=sys.stderr)
        return 3
    if site is not None:
        print(f"3D twin site: {site.summary()}", flush=True)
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
