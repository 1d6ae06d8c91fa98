"""``python -m jaxrov.launch`` (``jaxrov-launch``): start N processes of a command on one host.

``python -m jaxrov.launch -n N [--one-device-each] -- COMMAND ...``: the coordinator's address
and each process's id reach the command through JAX's variables (:mod:`jaxrov.launch`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from jaxrov import launch as launch_mod


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" in argv:
        k = argv.index("--")
        own, command = argv[:k], argv[k + 1 :]
    else:
        own, command = argv, []
    p = argparse.ArgumentParser(
        prog="python -m jaxrov.launch",
        usage="python -m jaxrov.launch -n N [options] -- COMMAND ...",
        description=launch_mod.__doc__.split("\n\n")[0],
    )
    p.add_argument("-n", "--num-processes", type=int, required=True, metavar="N")
    p.add_argument("--host", default="127.0.0.1", help="the coordinator's address")
    p.add_argument("--port", type=int, default=None, help="the coordinator's port (default: free)")
    p.add_argument(
        "--grace", type=float, default=10.0, metavar="S",
        help="seconds between SIGTERM and SIGKILL for the others when one process fails",
    )  # fmt: skip
    p.add_argument(
        "--one-device-each", action="store_true",
        help="process i uses GPU i only (JAX_LOCAL_DEVICE_IDS=i): N GPUs of one node",
    )  # fmt: skip
    args = p.parse_args(own)
    if not command:
        p.error("no command after '--': python -m jaxrov.launch -n N -- COMMAND ...")
    if args.num_processes < 1:
        p.error(f"-n must be >= 1, got {args.num_processes}")
    return launch_mod.launch(
        command, args.num_processes, args.host, args.port, args.grace, args.one_device_each
    )


if __name__ == "__main__":
    sys.exit(main())
