"""The vehicle's command lines: every flag of ``jaxrov.deploy``'s commands, defined once.

``python -m jaxrov.deploy.run`` (:func:`run_parser`), ``jaxrov.deploy.sim``
(:func:`sim_parser`), ``jaxrov.deploy.report`` (:func:`report_parser`),
``jaxrov.deploy.twin`` (:func:`twin_parser`) and ``jaxrov.deploy.twin.example_site``
(:func:`example_site_parser`); the 3D twin's site flags (:func:`add_site_flags`, read back by
:func:`site_from_args`); the simulated rough harbour's ``--sim-*`` flags
(:func:`add_harbour_flags`, read back by :func:`harbour_from_args`) are one group that the
simulator and ``deploy.run --sim`` share. argparse lives here and nowhere else in the vehicle
package, which stays NumPy only (the light install); the library's own commands are
:mod:`jaxrov.cli`.
"""

from __future__ import annotations

import argparse
import math

from jaxrov import disturbance
from jaxrov.deploy import link
from jaxrov.deploy.safety import ExitCode

EXIT_CODE_HELP = "\n".join(f"  {int(c):3d}  {c.name}" for c in ExitCode)


def mavlink_id(text: str) -> int:
    try:
        return link.check_id("a MAVLink id", int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a MAVLink system id must be an integer 1..255, got {text!r}"
        ) from None


def run_parser() -> argparse.ArgumentParser:
    """``python -m jaxrov.deploy.run``: the vehicle, the policy, the mission, the simulated
    vehicle, the twin, the shield and the plan."""
    ap = argparse.ArgumentParser(
        prog="python -m jaxrov.deploy.run",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Fly a jaxrov policy across a corridor mission on an ArduSub BlueROV2.",
        epilog="exit status:\n" + EXIT_CODE_HELP,
    )
    ap.add_argument(
        "--connect",
        default="udpin:0.0.0.0:14550",
        help="pymavlink URL of the vehicle (default udpin:0.0.0.0:14550)",
    )
    ap.add_argument("--policy", help="policy.npz (default: newest runs/*/policy.npz)")
    ap.add_argument("--mission", help="mission JSON (default: the bundled example)")
    ap.add_argument("--arm", action="store_true", help="arm the vehicle (else wait for the pilot)")
    ap.add_argument(
        "--dry-run",
        action="store_true",
        help="decide and log, but send no mode change, arming or motion command",
    )
    ap.add_argument(
        "--signing-key", metavar="FILE", help="MAVLink 2 signing key: 32 raw bytes or 64 hex digits"
    )
    ap.add_argument("--log", help="mission log path (default runs/deploy/<time>/mission.jsonl)")
    ap.add_argument(
        "--sim", action="store_true", help="start a simulated ArduSub vehicle in-process"
    )
    ap.add_argument(
        "--sim-current",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("N", "E"),
        help="simulated drift current, m/s",
    )
    ap.add_argument(
        "--sim-noise",
        type=float,
        default=0.0,
        help="simulated position noise std, m (legacy Gauss-Markov model; see --sim-fix-noise-m)",
    )
    ap.add_argument(
        "--sim-require-signing",
        action="store_true",
        help="the simulated vehicle requires signing with --signing-key",
    )
    ap.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="run all timers this many times faster (only with --sim or a loopback URL)",
    )
    ap.add_argument(
        "--source-system",
        type=mavlink_id,
        default=1,
        help="our MAVLink system id, 1..255 (default 1: the vehicle's, as a companion computer)",
    )
    ap.add_argument(
        "--vehicle-sysid",
        type=mavlink_id,
        default=1,
        help="the vehicle's MAVLink system id, 1..255 (default 1); only its autopilot "
        "component (1) is listened to and commanded",
    )
    ap.add_argument(
        "--estimator",
        choices=("auto", "off", "default"),
        default="auto",
        help="state estimate: auto = the policy meta's 'estimator', else the mission's, else "
        "passthrough (estimate = fix); off = passthrough; default = jaxrov.estimator defaults",
    )
    add_harbour_flags(ap)
    ap.add_argument("--quiet", action="store_true")
    # --- twin (issue 15) ---
    ap.add_argument(
        "--twin",
        metavar="[HOST:]PORT",
        help="serve the live digital twin page on PORT (bound to 127.0.0.1 unless HOST is "
        'given; needs pip install "jaxrov[twin]")',
    )
    ap.add_argument(
        "--twin-divergence-m",
        type=float,
        default=0.5,
        help="twin alarm: the vehicle is farther than this (m) from the part of the twin's "
        "predicted path covered since the last decision (default 0.5)",
    )
    ap.add_argument(
        "--twin-stop",
        action="store_true",
        help="add a STOP button to the twin page: it stops the mission as Ctrl-C does; "
        "bound beyond 127.0.0.1 it needs the token printed in the page's URL",
    )
    add_site_flags(ap)
    # --- end twin ---
    # --- sonar (issue 34) ---
    ap.add_argument(
        "--sonar",
        default=None,
        metavar="udp:HOST:PORT|serial:PATH:BAUD",
        help="the Ping360 a sonar policy maps its obstacles from (BlueOS serves it over UDP, "
        "e.g. udp:192.168.2.2:9092); with --sim and none given, a simulated one",
    )
    ap.add_argument(
        "--sonar-mount-grad",
        type=int,
        default=0,
        help="the Ping360's angle (gradians, 0-399) that points at the bow (default 0)",
    )
    # --- shield (issue 13) ---
    ap.add_argument(
        "--no-shield",
        action="store_true",
        help="switch the safety shield off (on by default: the policy's recorded settings, "
        "else the defaults; no safe action -> stop and hold)",
    )
    ap.add_argument(
        "--shield-margin",
        type=float,
        default=None,
        help="shield clearance margin, metres (default: the policy's; grow it with the "
        "position error)",
    )
    # --- end shield ---
    ap.add_argument(
        "--plan",
        action="store_true",
        help="fly the policy through the viability filter before the shield: its action when "
        "a way to the gate starts where it leads, else a plan's (off by default; NumPy, "
        "~0.05 s a decision at 20 obstacles)",
    )
    ap.add_argument(
        "--plan-budget-ms",
        type=float,
        default=None,
        help="--plan: give up each search after this many milliseconds (default "
        "200; 1..1000): no plan found, the policy's action goes to the shield",
    )
    return ap


def sim_parser(description: str) -> argparse.ArgumentParser:
    """``python -m jaxrov.deploy.sim``: a simulated ArduSub on a MAVLink URL."""
    ap = argparse.ArgumentParser(prog="python -m jaxrov.deploy.sim", description=description)
    ap.add_argument(
        "--connect",
        default="udpout:127.0.0.1:14550",
        help="pymavlink URL (default udpout:127.0.0.1:14550)",
    )
    ap.add_argument("--mission", help="mission file: start position/heading from its 'sim' entry")
    ap.add_argument("--start-ned", type=float, nargs=2, metavar=("N", "E"))
    ap.add_argument("--start-heading-deg", type=float)
    ap.add_argument(
        "--current-ned",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("N", "E"),
        help="drift current, m/s",
    )
    ap.add_argument("--noise-m", type=float, default=0.0, help="USBL-like position noise std, m")
    ap.add_argument("--dropout-rate", type=float, default=0.0, help="telemetry dropouts per second")
    ap.add_argument(
        "--no-position", action="store_true", help="no position estimate (GUIDED refused)"
    )
    ap.add_argument(
        "--require-signing", metavar="KEY_FILE", help="require MAVLink 2 signing with this key"
    )
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--duration", type=float, help="stop after this many (mission) seconds")
    ap.add_argument("--truth-log", help="write the simulator's truth log (JSONL) here at exit")
    add_harbour_flags(ap)
    return ap


def report_parser() -> argparse.ArgumentParser:
    """``python -m jaxrov.deploy.report``: a mission log's figure and statistics."""
    ap = argparse.ArgumentParser(
        prog="python -m jaxrov.deploy.report",
        description="Vehicle vs shadow simulation of a mission log.",
    )
    ap.add_argument("log", help="mission log (JSONL) written by python -m jaxrov.deploy.run")
    ap.add_argument("--out", help="PNG path (default: LOG with .png)")
    ap.add_argument("--json", action="store_true", help="print the statistics as JSON")
    ap.add_argument(
        "--truth",
        help="the simulator's truth log (default: sim_truth.jsonl beside LOG, if there)",
    )
    ap.add_argument(  # twin (issue 15): handled above, listed for --help
        "--serve",
        action="store_true",
        help="play the log on the twin page instead (python -m jaxrov.deploy.twin replay "
        "LOG [--speed X] [--port P] [--policy FILE] [--twin-site FILE])",
    )
    return ap


def twin_parser() -> argparse.ArgumentParser:
    """``python -m jaxrov.deploy.twin replay LOG``: the twin page for a finished mission."""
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
    add_site_flags(r)
    return ap


# ---- the 3D twin's site model (deploy.run --twin and the replay) --------------------------
def add_site_flags(ap: argparse.ArgumentParser) -> None:
    """``--twin-site FILE`` and its transform flags (:mod:`jaxrov.deploy.site`); each
    transform flag overrides that field of the mission's ``site_transform``."""
    g = ap.add_argument_group(
        "3D twin site model (jaxrov.deploy.site: p_ned = offset + scale * Rz(yaw) @ axes @ "
        "p_model; each flag overrides the mission's site_transform field)"
    )
    g.add_argument(
        "--twin-site",
        metavar="FILE",
        help="draw this site model under the vehicle in the page's 3D view: .glb, .gltf, .ply "
        "or .obj (checked at start; 'example': the bundled example-site.glb)",
    )
    g.add_argument(
        "--twin-site-axes",
        metavar="XYZ",
        help="the NED direction (N S E W U D) of the model's x, y, z axes, e.g. ENU, EUS "
        "(glTF's y-up), NED (default)",
    )
    g.add_argument("--twin-site-scale", type=float, metavar="S", help="model units -> metres")
    g.add_argument(
        "--twin-site-yaw-deg",
        type=float,
        metavar="DEG",
        help="turn the model about the down axis, clockwise from north, degrees",
    )
    g.add_argument(
        "--twin-site-offset",
        type=float,
        nargs=3,
        metavar=("N", "E", "D"),
        help="where the model's origin lies, NED metres",
    )


def example_site_parser(description: str) -> argparse.ArgumentParser:
    """``python -m jaxrov.deploy.twin.example_site``: write the example site model."""
    ap = argparse.ArgumentParser(
        prog="python -m jaxrov.deploy.twin.example_site", description=description
    )
    ap.add_argument("--out", required=True, help="folder to write example-site.<fmt> into")
    ap.add_argument("--triangles", type=int, help="about this many triangles (default 7 816)")
    ap.add_argument("--formats", default="glb,ply", help="comma-separated: glb, ply, obj")
    ap.add_argument("--stem", default="example-site", help="file name without extension")
    return ap


def site_from_args(a, mission_transform: dict | None = None):
    """The checked :class:`~jaxrov.deploy.site.SiteModel` for the parsed flags, or ``None``
    without ``--twin-site``; the transform is ``mission_transform`` (a mission's
    ``site_transform``) with the flags' fields over it. Raises
    :class:`~jaxrov.deploy.site.SiteError` (one line) for a bad file or transform."""
    from jaxrov.deploy import site

    over = {
        "axes": a.twin_site_axes,
        "scale": a.twin_site_scale,
        "yaw_deg": a.twin_site_yaw_deg,
        "offset_ned": None if a.twin_site_offset is None else list(a.twin_site_offset),
    }
    if a.twin_site is None:
        if any(v is not None for v in over.values()):
            raise site.SiteError("the --twin-site-* transform flags need --twin-site FILE")
        return None
    base = None if mission_transform is None else site.transform_from_dict(mission_transform)
    transform = site.merge_transform(base, **over)
    return site.load_site(site.resolve_site_path(a.twin_site), transform)


# ---- the rough-harbour flags (deploy.sim and deploy.run --sim) ---------------------------
#: flag -> (DisturbanceParams field, hard bound (lo, hi) on the values, unit conversion)
HARBOUR_FLAGS = {
    "--sim-fix-noise-m": ("fix_noise_std_m", (0.0, 5.0), 1.0),
    "--sim-bias-m": ("bias_std_m", (0.0, 5.0), 1.0),
    "--sim-outlier-prob": ("outlier_prob", (0.0, 1.0), 1.0),
    "--sim-outlier-jump-m": ("outlier_jump_m", (0.0, 20.0), 1.0),
    "--sim-dropout-prob": ("dropout_prob", (0.0, 1.0), 1.0),
    "--sim-compass-noise-deg": ("heading_fix_noise_std_rad", (0.0, 30.0), math.pi / 180.0),
    "--sim-current-mps": ("current_speed_mps", (0.0, 2.0), 1.0),
    "--sim-speed-factor": ("speed_factor", (0.5, 1.5), 1.0),
    "--sim-fix-latency-s": ("fix_latency_s", (0.0, 5.0), 1.0),
}
HARBOUR_HELP = {
    "--sim-fix-noise-m": "sigma of the USBL fix noise per axis, m (per update)",
    "--sim-bias-m": "stationary sigma of the slowly varying (AR(1), 60 s) fix bias, m",
    "--sim-outlier-prob": "probability that a USBL update is a multipath jump",
    "--sim-outlier-jump-m": "multipath jump size, m (default 1,5 with an outlier prob)",
    "--sim-dropout-prob": "probability that a USBL dropout starts at an update",
    "--sim-compass-noise-deg": "sigma of the compass (ATTITUDE yaw) noise, degrees",
    "--sim-current-mps": "harbour current speed, m/s (direction drawn, slowly veering)",
    "--sim-speed-factor": "speed travelled / commanded (thrust mismatch)",
    "--sim-fix-latency-s": "age of a USBL fix when it arrives, s (acoustic travel, processing)",
}


def range_arg(flag: str):
    field, (lo, hi), _ = HARBOUR_FLAGS[flag]

    def parse(text: str):
        try:
            vals = [float(x) for x in str(text).split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{flag} takes a number or a range LO,HI, got {text!r}"
            ) from None
        if len(vals) not in (1, 2) or not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(
                f"{flag} takes a finite number or a range LO,HI, got {text!r}"
            )
        a, b = vals[0], vals[-1]
        if a > b or a < lo or b > hi:
            raise argparse.ArgumentTypeError(
                f"{flag} must lie in [{lo}, {hi}] (a range LO,HI with LO <= HI), got {text!r}"
            )
        return (a, b)

    return parse


def add_harbour_flags(ap: argparse.ArgumentParser) -> None:
    """The ``--sim-*`` rough-harbour flags (see the module docstring)."""
    g = ap.add_argument_group(
        "simulated rough harbour (jaxrov.disturbance; values: a number or a range LO,HI drawn "
        "once per run)"
    )
    g.add_argument(
        "--sim-harbour",
        choices=("calm", "typical", "rough", "training"),
        default="calm",
        help="calm: no disturbance (default); typical, rough: the evaluation's named harbours "
        "(jaxrov.disturbance.HARBOURS); training: the robust preset's ranges "
        "(jaxrov.disturbance.robust_params); the flags below override its fields",
    )
    for flag, help_ in HARBOUR_HELP.items():
        g.add_argument(flag, type=range_arg(flag), metavar="V|LO,HI", help=help_)
    g.add_argument(
        "--sim-dropout-max",
        type=int,
        metavar="N",
        help="a dropout lasts 1..N USBL updates (default 3)",
    )
    g.add_argument(
        "--sim-usbl-rate-hz",
        type=float,
        default=1.0,
        metavar="HZ",
        help="USBL update rate, 0.1-10 Hz (default 1: a Water Linked-class USBL does 1-4 Hz); "
        "LOCAL_POSITION_NED is still streamed at the requested interval",
    )
    g.add_argument("--sim-seed", type=int, default=0, help="seed of the harbour draws")


def harbour_from_args(a) -> tuple:
    """``(DisturbanceParams or None, usbl_rate_hz, seed)`` from the parsed flags; raises
    ValueError (what was wrong, which flag) for a bad combination."""
    fields = {}
    for flag, (field, _, scale) in HARBOUR_FLAGS.items():
        v = getattr(a, flag[2:].replace("-", "_"))
        if v is not None:
            fields[field] = (v[0] * scale, v[1] * scale)
    n = a.sim_dropout_max
    if n is not None:
        if not 1 <= n <= 20:
            raise ValueError(f"--sim-dropout-max must be 1..20 USBL updates, got {n}")
        fields["dropout_max_steps"] = n
    rate = a.sim_usbl_rate_hz
    if not (math.isfinite(rate) and 0.1 <= rate <= 10.0):
        raise ValueError(f"--sim-usbl-rate-hz must lie in [0.1, 10] Hz, got {rate}")
    if a.sim_harbour == "calm" and not fields:
        return None, rate, a.sim_seed
    if a.sim_harbour == "training":
        base = disturbance.robust_params()
    else:  # the named harbours: the evaluation's conditions, on the vehicle
        base = disturbance.harbour(a.sim_harbour)
    if a.sim_harbour == "calm":
        if float(fields.get("outlier_prob", (0.0, 0.0))[1]) > 0 and "outlier_jump_m" not in fields:
            fields["outlier_jump_m"] = (1.0, 5.0)
        if (
            float(fields.get("dropout_prob", (0.0, 0.0))[1]) > 0
            and "dropout_max_steps" not in fields
        ):
            fields["dropout_max_steps"] = 3
        # no obstacle sampling here: the mission's obstacles are the obstacles
    try:
        return disturbance.replace(base, **fields), rate, a.sim_seed
    except ValueError as e:
        raise ValueError(f"--sim-* harbour flags: {e}") from e
