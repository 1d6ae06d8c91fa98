"""``python -m jaxrov.deploy.run``: fly a policy across a mission on an ArduSub vehicle.

    python -m jaxrov.deploy.run --connect udpin:0.0.0.0:14550 --policy policy.npz \\
        --mission mission.json [--arm] [--dry-run] [--signing-key key.bin] [--vehicle-sysid 1]
    python -m jaxrov.deploy.run --sim          # against an in-process simulated vehicle

Without ``--mission`` the bundled example mission is used; without ``--policy`` the newest
``runs/*/policy.npz``. Everything (mission, policy, key, their compatibility) is checked
before anything is sent to the vehicle; a bad file is one ``error:`` line and exit 3. The
vehicle is pinned by system id (``--vehicle-sysid``) and its autopilot component. The reason for
every non-zero exit goes to stderr, also with ``--quiet``; without ``--signing-key`` on a link
that is not loopback, a warning says what anyone on it can do. Exit status: see
:class:`jaxrov.deploy.safety.ExitCode` (0 = gate reached).
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from urllib.parse import urlparse

from jaxrov.deploy import cli, link
from jaxrov.deploy.estimate import VehicleEstimator
from jaxrov.deploy.log import MissionLog
from jaxrov.deploy.loop import Clock, LoopOptions, MissionRunner
from jaxrov.deploy.mission import MissionError, check_policy_compatible, load_mission, sim_start
from jaxrov.deploy.safety import ExitCode
from jaxrov.export import NumpyPolicy, PolicyFileError, find_policy


class InputError(Exception):
    """A bad input file or argument: exit BAD_INPUT before touching the vehicle."""


def latest_policy(runs_dir: str = "runs") -> str:
    """The newest ``runs/*/policy.npz`` (by modification time): :func:`export.find_policy`."""
    try:
        return find_policy(None, runs_dir)
    except FileNotFoundError:
        raise InputError(
            f"no --policy given and no {runs_dir}/*/policy.npz found (searched "
            f"{os.path.abspath(runs_dir)}). Train one, pass --policy FILE, or fit the NumPy "
            "imitation demo policy: python -m jaxrov.imitation --out "
            "runs/demo-imitation/policy.npz"
        ) from None


def _is_loopback(url: str) -> bool:
    parts = url.split(":")
    host = parts[1] if len(parts) >= 3 else ""
    return host in ("127.0.0.1", "localhost") or urlparse(url).hostname in (
        "127.0.0.1",
        "localhost",
    )


def prepare(args) -> tuple:
    """Load and check every input. Raises :class:`InputError` (nothing sent yet)."""
    if not (math.isfinite(args.time_scale) and args.time_scale > 0):
        raise InputError(f"--time-scale must be > 0, got {args.time_scale}")
    if args.time_scale != 1.0 and not (args.sim or _is_loopback(args.connect)):
        raise InputError(
            "--time-scale other than 1 would scale every safety timeout: it is only "
            "allowed with --sim or a loopback (127.0.0.1) simulated vehicle"
        )
    if args.plan_budget_ms is not None:
        if not args.plan:
            raise InputError("--plan-budget-ms needs --plan")
        if not (math.isfinite(args.plan_budget_ms) and 1.0 <= args.plan_budget_ms <= 1000.0):
            raise InputError(f"--plan-budget-ms must be in 1..1000, got {args.plan_budget_ms}")
    if args.sim_require_signing and not args.signing_key:
        raise InputError("--sim-require-signing needs --signing-key")
    if args.twin_stop and args.twin is None:  # --- twin (issue 15) ---
        raise InputError("--twin-stop needs --twin [HOST:]PORT")
    if args.twin is not None:  # --- twin (issue 15) ---
        from jaxrov.deploy.twin import check_web_stack
        from jaxrov.deploy.twin.server import parse_host_port

        try:
            parse_host_port(args.twin)
            check_web_stack()
        except (ValueError, ImportError) as e:
            raise InputError(str(e)) from e
        if not (math.isfinite(args.twin_divergence_m) and args.twin_divergence_m > 0):
            raise InputError(f"--twin-divergence-m must be > 0 m, got {args.twin_divergence_m}")
    try:
        mission = load_mission(args.mission)
    except MissionError as e:
        raise InputError(str(e)) from e
    except Exception as e:  # noqa: BLE001 - any unreadable file is bad input, not a crash
        raise InputError(f"mission {args.mission}: cannot be read ({type(e).__name__}: {e})") from e
    path = args.policy or latest_policy()
    try:
        policy = NumpyPolicy.load(path)
    except PolicyFileError as e:
        raise InputError(str(e)) from e
    except Exception as e:  # noqa: BLE001
        raise InputError(f"policy {path}: cannot be read ({type(e).__name__}: {e})") from e
    try:
        config = check_policy_compatible(mission, policy)
    except (MissionError, ValueError, TypeError) as e:
        raise InputError(f"{path} cannot fly {mission.source}: {e}") from e
    key = None
    if args.signing_key:
        try:
            key = link.read_signing_key(args.signing_key)
        except ValueError as e:
            raise InputError(str(e)) from e
    try:
        est = VehicleEstimator.for_mission(policy.meta, mission, args.estimator)
    except ValueError as e:
        raise InputError(f"estimator: {e}") from e
    if config.sonar is not None and args.sonar is None and not args.sim:
        raise InputError(
            f"{path} maps its obstacles with a Ping360: give --sonar udp:HOST:PORT (BlueOS) "
            "or serial:PATH:BAUD, or fly --sim (a simulated Ping360 beside the vehicle)"
        )
    if args.sonar is not None:
        parse_sonar(args.sonar)  # a bad spec is refused before anything is opened
    return mission, path, policy, config, key, est


def parse_sonar(spec: str) -> tuple:
    """``udp:HOST:PORT`` or ``serial:PATH:BAUD`` -> ``(kind, where, number)``."""
    kind, _, rest = spec.partition(":")
    where, _, num = rest.rpartition(":")
    if kind not in ("udp", "serial") or not where or not num.isdigit():
        raise InputError(f"--sonar {spec!r}: expected udp:HOST:PORT or serial:PATH:BAUD")
    return kind, where, int(num)


def open_sonar(args, config, mission, sim, clock, seed):
    """``(SonarMapper, simulated device or None)`` for a sonar policy; the device is asked
    what it is before the mission starts (a :class:`SonarFault` otherwise)."""
    from jaxrov.deploy import sim_ping360
    from jaxrov.deploy.ping360 import open_mapper

    sim_sonar = None
    if args.sonar is None:  # --sim: a simulated Ping360 sees the simulated water's obstacles
        sim_sonar = sim_ping360.beside(config, mission, sim, args.time_scale, seed,
                                       args.sim_harbour)  # fmt: skip
        kind, where, num = "udp", *sim_sonar.address
    else:
        kind, where, num = parse_sonar(args.sonar)
    try:
        return open_mapper(kind, where, num, config, clock.now, args.sonar_mount_grad), sim_sonar
    except BaseException:
        if sim_sonar is not None:
            sim_sonar.stop()
        raise


def prepare_site(args, mission):
    """The 3D twin's site model (``--twin-site``), checked before anything is sent, or
    ``None``. Raises :class:`InputError` (one line) for a bad file or transform."""
    from jaxrov.deploy.site import SiteError

    if args.twin is None and (args.twin_site is not None or args.twin_site_axes is not None):
        raise InputError("--twin-site needs --twin [HOST:]PORT")
    try:
        return cli.site_from_args(args, mission.site_transform)
    except SiteError as e:
        raise InputError(str(e)) from e


def main(argv=None, subscribers=()) -> int:
    """The CLI. ``subscribers``: callables given every mission-log record as it is written
    (see :class:`jaxrov.deploy.log.MissionLog`), e.g. a live twin."""
    ap = cli.run_parser()
    args = ap.parse_args(argv)

    try:
        harbour, usbl_rate, sim_seed = cli.harbour_from_args(args)
    except ValueError as e:
        ap.error(str(e))
    if harbour is not None and not args.sim:
        ap.error("the --sim-* harbour flags need --sim (they shape the simulated vehicle)")
    say = (lambda *a, **k: None) if args.quiet else (lambda *a, **k: print(*a, **k, flush=True))
    try:
        mission, path, policy, config, key, est = prepare(args)
        site = prepare_site(args, mission)  # the 3D twin's site model (issue 35)
    except InputError as e:
        print(f"error: {e} (exit {int(ExitCode.BAD_INPUT)}; nothing was sent)", file=sys.stderr)
        return int(ExitCode.BAD_INPUT)
    info = policy.meta.get("info", {})
    say(
        f"policy {path} ({info.get('kind', 'trained')}), mission {mission.name!r} "
        f"({len(mission.obstacles_ned)} virtual obstacles"
        + (f", {len(mission.sim_obstacles_ned)} in the simulated water" if args.sim else "")
        + ")"
    )
    if args.sim and mission.sim_obstacles_ned and config.sonar is None:
        print(
            f"warning: {len(mission.sim_obstacles_ned)} obstacle(s) in the simulated water "
            "(sim.obstacles) and a policy without a sonar: nothing on board can see them",
            file=sys.stderr,
        )
    d = est.describe()
    say(f"state estimate: {d['mode']} ({d['source']})")
    sim = None
    url = args.connect
    if args.sim:
        from jaxrov.deploy.sim import SimParams, SimulatedSub

        start, heading = sim_start(mission)
        depth = mission.depth_m if mission.depth_m is not None else 0.0
        sim = SimulatedSub(
            "udpin:127.0.0.1:0",
            SimParams(
                start_ned=(start[0], start[1], depth),
                start_heading_rad=heading,
                current_ned_mps=tuple(args.sim_current),
                position_noise_m=args.sim_noise,
                harbour=harbour,
                usbl_rate_hz=usbl_rate,
                seed=sim_seed,
            ),
            time_scale=args.time_scale,
            signing_key=key if args.sim_require_signing else None,
        ).start()
        url = f"udpout:127.0.0.1:{sim.local_port}"
        say(f"simulated ArduSub vehicle on {url} (time scale {args.time_scale})")
        if harbour is not None:
            from jaxrov.deploy.sim import describe_episode

            say(f"rough harbour: {describe_episode(sim)}")
    log_path = args.log or os.path.join(
        "runs", "deploy", time.strftime("%Y%m%d-%H%M%S"), "mission.jsonl"
    )
    if key is None and not args.sim and not _is_loopback(url):
        print(
            f"WARNING: MAVLink signing is OFF on {url}, which is not a loopback link: anyone "
            "who can reach it can read the telemetry, stop the mission (a forged HEARTBEAT "
            "ends it) or feed a false position. Use --signing-key on any shared network.",
            file=sys.stderr,
            flush=True,
        )
    try:
        vehicle_link = link.VehicleLink(
            url,
            source_system=args.source_system,
            signing_key=key,
            vehicle_system=args.vehicle_sysid,
        )
    except (link.LinkError, ValueError) as e:
        print(f"error: {e} (exit {int(ExitCode.NO_VEHICLE)})", file=sys.stderr)
        if sim:
            sim.stop()
        return int(ExitCode.NO_VEHICLE)
    log = MissionLog(log_path, subscribers=subscribers)
    twin = None
    if args.twin is not None:  # --- twin (issue 15): off the control path, own thread ---
        from jaxrov.deploy.twin import start_twin

        try:
            twin = start_twin(
                args.twin, policy=policy, divergence_m=args.twin_divergence_m, site=site
            )
        except (OSError, RuntimeError) as e:
            print(
                f"error: --twin {args.twin}: {e} "
                f"(exit {int(ExitCode.BAD_INPUT)}; nothing was sent)",
                file=sys.stderr,
            )
            log.close()
            vehicle_link.close()
            if sim:
                sim.stop()
            return int(ExitCode.BAD_INPUT)
        log.subscribe(twin.publish)
        if site is not None:
            say(f"3D twin site: {site.summary()}")
        say(f"digital twin: {twin.url}")
    # --- shield (issue 13): the NumPy shield before every command, unless --no-shield ---
    shield_filter = None
    if not args.no_shield:
        from jaxrov.deploy.shielding import make_filter

        try:
            shield_filter = make_filter(policy, config, mission, args.shield_margin)
        except ValueError as e:
            print(f"error: --shield-margin: {e} (exit {int(ExitCode.BAD_INPUT)})", file=sys.stderr)
            log.close()
            vehicle_link.close()
            if sim:
                sim.stop()
            return int(ExitCode.BAD_INPUT)
        say(
            f"safety shield on: {shield_filter.shield_cfg.as_dict()}, "
            f"margin {shield_filter.margin} m"
        )
    else:
        print("WARNING: --no-shield: the safety shield is OFF", file=sys.stderr, flush=True)
    # --- end shield ---
    action_filter = shield_filter
    if args.plan:  # the viability filter before the shield
        from jaxrov.deploy.planning import DEFAULT_BUDGET_S, PlanThenShield, make_stage

        budget = DEFAULT_BUDGET_S if args.plan_budget_ms is None else args.plan_budget_ms / 1e3
        stage = make_stage(config, mission, budget)
        action_filter = PlanThenShield(stage, shield_filter)
        say(
            f"viability filter on: up to {stage.max_decisions} decisions, "
            f"{budget * 1e3:.0f} ms a search"
        )
    clock, sonar, sim_sonar = Clock(args.time_scale), None, None
    if config.sonar is not None:  # --- sonar (issue 34): the Ping360 the grid reads ---
        from jaxrov.deploy.ping360 import SonarFault

        try:
            sonar, sim_sonar = open_sonar(args, config, mission, sim, clock, sim_seed or 0)
        except (SonarFault, OSError) as e:
            print(f"error: sonar: {e} (exit {int(ExitCode.SETUP_REFUSED)}; the mission did "
                  "not start)", file=sys.stderr)  # fmt: skip
            log.close()
            vehicle_link.close()
            if sim:
                sim.stop()
            if twin is not None:
                twin.stop()
            return int(ExitCode.SETUP_REFUSED)
        say(f"Ping360 on {args.sonar or 'a simulated device'}: {config.sonar.pings} pings a "
            f"decision to {config.sonar.range_m:g} m")  # fmt: skip
    runner = MissionRunner(
        vehicle_link,
        policy,
        mission,
        config,
        LoopOptions(arm=args.arm or args.sim, dry_run=args.dry_run, verbose=not args.quiet),
        clock=clock,
        log=log,
        printer=say,
        action_filter=action_filter,  # shield (issue 13), after the viability filter (--plan)
        estimator=est,
        sonar=sonar,
    )
    if action_filter is not None:  # shield (issue 13) and --plan: their log records
        action_filter.bind(log, runner.clock)
    if twin is not None and args.twin_stop:  # --- twin (issue 15): STOP = Ctrl-C's path ---

        def twin_stop():
            print("twin page: STOP requested (handled as Ctrl-C)", file=sys.stderr, flush=True)
            runner.request_stop(signal.SIGINT)

        twin.on_stop = twin_stop
        say(f"digital twin STOP button enabled: {twin.url}")
    previous = {
        s: signal.signal(s, lambda signum, _f: runner.request_stop(signum))
        for s in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        result = runner.run()
    except Exception as e:  # noqa: BLE001 - last resort: try to stop, then report
        try:
            if not args.dry_run and runner.safety.engaged:
                for _ in range(3):
                    vehicle_link.send_velocity_yaw(
                        0.0,
                        0.0,
                        0.0,
                        0.0
                        if runner.safety.heading_rad is None
                        else float(runner.safety.heading_rad),
                    )
        finally:
            print(
                f"error: internal error {type(e).__name__}: {e} (exit {int(ExitCode.ERROR)}; "
                "a stop was sent if we had engaged)",
                file=sys.stderr,
            )
        return int(ExitCode.ERROR)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        log.close()
        vehicle_link.close()
        if sim:
            sim.stop()
        if sim_sonar is not None:
            sim_sonar.stop()
        if twin is not None:  # twin (issue 15)
            twin.stop()
    truth = ""
    if sim:  # the simulator's truth, beside the log; the loop never read it
        truth = sim.write_truth(os.path.join(os.path.dirname(log_path) or ".", "sim_truth.jsonl"))
        say(f"simulator truth log: {truth}")
    say(f"mission log: {log_path}  (python -m jaxrov.deploy.report {log_path})")
    return int(result.exit_code)


if __name__ == "__main__":
    sys.exit(main())
