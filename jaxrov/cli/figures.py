"""``python -m jaxrov.figures`` (``jaxrov-figures``): the README's figures.

The layout and what the vehicle sees (``layout_observation.png``) and, with ``--policy``, PPO
and DWA on that layout (``trajectories.png``) and the PPO episode animated (``episode.gif``),
drawn by :func:`jaxrov.figures.readme_figures`.
"""

from __future__ import annotations

import argparse
import os
import sys

import matplotlib

if __name__ == "__main__":  # a command runs headless; the library never picks a backend
    matplotlib.use("Agg")

from jaxrov.export import NumpyPolicy, PolicyFileError, find_policy  # noqa: E402
from jaxrov.figures import readme_figures  # noqa: E402


def main(argv=None) -> int:
    """Parse the flags, load the policy, write the figures; the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m jaxrov.figures",
        description="Write the README's figures: the layout and what the vehicle sees "
        "(layout_observation.png) and, with --policy, PPO and DWA on that layout "
        "(trajectories.png) and the PPO episode animated (episode.gif).",
    )
    parser.add_argument(
        "--out", default="docs/figures", help="output directory (default docs/figures)"
    )
    parser.add_argument("--seed", type=int, default=0, help="evaluation layout seed (default 0)")
    parser.add_argument("--index", type=int, default=0, help="layout index in the seed (default 0)")
    parser.add_argument("--policy", default=None, help="policy.npz (or a run folder holding one)")
    parser.add_argument("--dpi", type=int, default=110, help="resolution of the PNGs (default 110)")
    parser.add_argument(
        "--gif-dpi", type=int, default=80, help="resolution of the GIF (default 80)"
    )
    args = parser.parse_args(argv)
    if args.index < 0:
        parser.error(f"--index must be >= 0, got {args.index}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    for name in ("dpi", "gif_dpi"):
        if not 30 <= getattr(args, name) <= 600:
            parser.error(
                f"--{name.replace('_', '-')} must be in 30..600, got {getattr(args, name)}"
            )
    policy = None
    if args.policy is not None:
        try:
            path = find_policy(args.policy)
        except FileNotFoundError as e:
            parser.error(f"--policy: {e}")
        try:
            policy = NumpyPolicy.load(path)
        except PolicyFileError as e:
            parser.error(f"--policy {path}: {e}")
    for path in readme_figures(
        args.out,
        seed=args.seed,
        index=args.index,
        policy=policy,
        dpi=args.dpi,
        gif_dpi=args.gif_dpi,
    ):
        print(f"wrote {path} ({os.path.getsize(path) / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
