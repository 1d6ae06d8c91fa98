"""``python -m jaxrov.ppo`` (also ``python -m jaxrov.train``, ``jaxrov-train``): train PPO.

The flags are generated from :class:`jaxrov.run_config.RunConfig` (``--num-envs``, ``--lr``,
...; each overrides the preset's value), plus the run's options: ``--preset``, ``--out``,
``--resume``, ``--env KEY=VALUE``, ``--sweep NAME=V1,V2,...``, ``--cpu-devices``, the shield
and the multi-process flags. Bad values are refused by the parser before JAX compiles
anything; the run itself is :func:`jaxrov.train.train`.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import json
import os
import sys
from collections.abc import Sequence

import jax

from jaxrov import distributed
from jaxrov import sweep as sweep_mod
from jaxrov import train as train_lib
from jaxrov.devices import auto_cpu_devices, use_cpu_devices
from jaxrov.hparams import HPARAM_FIELDS
from jaxrov.presets import PRESETS, make_config, preset_env
from jaxrov.run_config import RunConfig
from jaxrov.shield import ShieldConfig


def add_distributed_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "several processes (jax.distributed; python -m jaxrov.launch starts them on one host)"
    )
    g.add_argument(
        "--distributed",
        action="store_true",
        help="join a multi-process run: one global mesh over every process's devices. "
        "Without the three flags below: JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        "JAX_PROCESS_ID, else SLURM / Open MPI detection",
    )
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordination service")  # fmt: skip
    g.add_argument("--num-processes", type=_parse_int, default=None, metavar="N")
    g.add_argument("--process-id", type=_parse_int, default=None, metavar="I")
    g.add_argument("--heartbeat-timeout", type=_parse_int, default=10, metavar="S",
                   help="seconds without heartbeats after which a process counts as dead "
                   "and the others stop")  # fmt: skip


def start_distributed(args, config: RunConfig) -> None:
    """Join the runtime before JAX's first computation (``--distributed``). On CPU each
    process gets ``--cpu-devices`` devices (auto: 1; start one process per core)."""
    if not args.distributed:
        if args.coordinator or args.num_processes is not None or args.process_id is not None:
            raise ValueError("--coordinator, --num-processes and --process-id need --distributed")
        return
    cpu = None
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        cpu = 1 if args.cpu_devices == "auto" else args.cpu_devices
    distributed.init_distributed(
        args.coordinator,
        args.num_processes,
        args.process_id,
        cpu_devices=cpu,
        heartbeat_timeout_s=args.heartbeat_timeout,
    )


def _exit_distributed(e: BaseException) -> None:
    """End a multi-process run's process on an error without JAX's shutdown barrier,
    which would wait for the other processes and then abort."""
    if isinstance(e, distributed.PeerLost):
        distributed.exit_now(str(e))
    import traceback

    traceback.print_exc()
    distributed.exit_now(
        f"process {jax.process_index()}: stopped by the error above; the other processes stop "
        "when their next collective fails",
        1,
    )


# ---------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------


def _parse_bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")


def _parse_int_tuple(s: str) -> tuple:
    try:
        return tuple(int(x) for x in s.split(",") if x.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from e


def _parse_int(s: str) -> int:
    # Accept 1e6 / 1_000_000 for step counts.
    try:
        return int(s.replace("_", ""))
    except ValueError:
        try:
            f = float(s)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from e
        if not f.is_integer():
            raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None
        return int(f)


def _env_override(s: str):
    if "=" not in s:
        raise argparse.ArgumentTypeError(f"--env expects KEY=VALUE, got {s!r}")
    k, v = s.split("=", 1)
    try:
        val = ast.literal_eval(v)
    except (ValueError, SyntaxError):
        val = v
    return k.strip(), val


def parse_cpu_devices(s: str):
    if s == "auto":
        return s
    n = _parse_int(s)
    if n <= 0:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a positive integer, got {s!r}")
    return n


_CHOICES = {"vf_clip_mode": ("value", "loss"), "parallel": ("envs", "networks")}
_HELP = {
    "parallel": "envs: the environments are split across the devices; networks: the actor "
    "and the critic step at once on two halves of them (the paper preset)",
    "vf_clip_mode": "value: clip V around the old V (PPO2); loss: clip the squared error "
    "(RLlib, the paper preset)",
}


def build_parser() -> argparse.ArgumentParser:
    """Flags generated from :class:`RunConfig` (``--num-envs``, ``--lr``, ...) plus run options.
    Config flags default to "not given" so that preset values are kept unless overridden."""
    p = argparse.ArgumentParser(
        prog="python -m jaxrov.ppo",
        description="Train the corridor PPO agent (pure JAX). Flags override the preset.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--preset", default="default", help=f"one of {sorted(PRESETS)}")
    p.add_argument("--out", default=None, help="run folder (default runs/ppo-YYYYmmdd-HHMMSS)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument(
        "--env",
        action="append",
        type=_env_override,
        default=[],
        metavar="KEY=VALUE",
        help="environment (CorridorConfig) override, e.g. --env n_obstacles=5",
    )
    p.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="NAME=V1,V2,...",
        help="train a grid in one program, e.g. --sweep lr=3e-4,1e-3 --sweep ent_coef=0,0.01 "
        f"(the product, x --num-seeds each); NAME one of {', '.join(HPARAM_FIELDS)}",
    )
    p.add_argument(
        "--cpu-devices",
        type=parse_cpu_devices,
        default="auto",
        metavar="N|auto",
        help="XLA:CPU devices to split the work across, one thread each (auto: see "
        "auto_cpu_devices; 2 on a 2-core CPU). No effect on an accelerator, or "
        "when XLA_FLAGS sets --xla_force_host_platform_device_count",
    )
    # --- shield (issue 13) ---
    p.add_argument(
        "--shield",
        action="store_true",
        help="mask the policy with the safety shield (jaxrov.shield): sample, log-probs, "
        "entropy and KL over the shield's allowed actions; recorded in policy.npz",
    )
    p.add_argument(
        "--shield-lookahead",
        type=int,
        default=None,
        metavar="K",
        help="shield look-ahead steps during training (default "
        f"{train_lib.TRAIN_SHIELD_LOOKAHEAD}: with the hold-pattern backup it keeps the "
        "guarantee at a fraction of k=1's cost)",
    )
    p.add_argument(
        "--shield-margin",
        type=float,
        default=None,
        metavar="M",
        help=f"shield clearance margin, metres (default {ShieldConfig().margin_m})",
    )
    # --- end shield ---
    g = p.add_argument_group("PPO hyperparameters (defaults: the 'default' preset)")
    defaults = RunConfig()
    for f in dataclasses.fields(RunConfig):
        flag = "--" + f.name.replace("_", "-")
        d = getattr(defaults, f.name)
        if isinstance(d, bool):
            kw = dict(type=_parse_bool, metavar="BOOL")
        elif isinstance(d, int):
            kw = dict(type=_parse_int)
        elif isinstance(d, float):
            kw = dict(type=float)
        elif isinstance(d, tuple):
            kw = dict(type=_parse_int_tuple, metavar="N,N,...")
        elif f.name in _CHOICES:
            kw = dict(type=str, choices=_CHOICES[f.name])
        else:
            kw = dict(type=str)
        help_ = (_HELP[f.name] + " " if f.name in _HELP else "") + f"(default {d!r})"
        g.add_argument(flag, dest=f.name, default=argparse.SUPPRESS, help=help_, **kw)
    add_distributed_args(p)
    return p


def shield_from_args(args) -> ShieldConfig | None:
    """The training shield from ``--shield``/``--shield-lookahead``/``--shield-margin``
    (None without ``--shield``). Bad values: ValueError."""
    if not args.shield:
        if args.shield_lookahead is not None or args.shield_margin is not None:
            raise ValueError("--shield-lookahead/--shield-margin need --shield")
        return None
    k = train_lib.TRAIN_SHIELD_LOOKAHEAD if args.shield_lookahead is None else args.shield_lookahead
    try:
        return train_lib.training_shield(k, args.shield_margin)
    except ValueError as e:
        raise ValueError(f"--shield: {e}") from None


def main(argv: Sequence[str] | None = None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    given = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(RunConfig)
        if hasattr(args, f.name)
    }
    env_overrides = dict(args.env)
    try:
        sweep = sweep_mod.parse_sweep(args.sweep)
        if args.resume is not None:
            path = os.path.join(args.resume, "config.json")
            if not os.path.exists(path):
                raise ValueError(f"--resume {args.resume}: no config.json there (not a run folder)")
            with open(path) as f:
                saved = json.load(f)
            base = dict(saved["ppo"])
            changed = {
                k: v
                for k, v in given.items()
                if k != "total_steps"
                and (tuple(v) if isinstance(v, tuple) else v)
                != (tuple(base[k]) if isinstance(base[k], list) else base[k])
            }
            if changed or env_overrides or args.preset != "default" or args.shield:
                raise ValueError(
                    "--resume continues a run with its saved configuration; only "
                    f"--total-steps may change (got {sorted(changed) or ''}"
                    f"{' --env' if env_overrides else ''}"
                    f"{' --preset' if args.preset != 'default' else ''})"
                )
            base.update(given)
            base["hidden_sizes"] = tuple(base["hidden_sizes"])
            config = RunConfig(**base)
            env_overrides = saved.get("env_overrides", {})
            saved_shield = saved.get("shield")
            shield = ShieldConfig.from_dict(saved_shield) if saved_shield else None
        else:
            config = make_config(args.preset, **given)
            env_overrides = preset_env(args.preset, env_overrides)
            if sweep:
                config = sweep_mod.sweep_config(config, sweep)
            shield = shield_from_args(args)
        train_lib.make_env_config(env_overrides)
        config.validate()
        start_distributed(args, config)
        if not args.distributed and (
            "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", "")
        ):
            want = auto_cpu_devices(config) if args.cpu_devices == "auto" else args.cpu_devices
            got = use_cpu_devices(want)
            if args.cpu_devices != "auto" and got != want:
                raise ValueError(
                    f"--cpu-devices {want}: JAX already runs with {got} CPU "
                    "device(s); it can only be set before JAX's first computation"
                )
        config.validate(len(jax.devices()))
        if args.resume is not None:
            train_lib.check_resume_processes(args.resume)  # before anything compiles
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    try:
        return train_lib.train(
            config,
            env_overrides,
            out=args.out,
            resume=args.resume,
            log=functools.partial(print, flush=True),
            sweep=sweep,
            shield=shield,
        )
    except (train_lib.ResumeError, FileExistsError) as e:
        parser.error(str(e))
    except Exception as e:
        if jax.process_count() > 1:
            _exit_distributed(e)
        raise


def script() -> int:
    """The ``jaxrov-train`` console script: :func:`main` on ``sys.argv``, exit status 0."""
    main(sys.argv[1:])
    return 0


if __name__ == "__main__":
    main(sys.argv[1:])
