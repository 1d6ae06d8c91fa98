"""The evaluation's results page, regenerated from saved sweep reports (issue 32).

Each JSON is a report of ``python -m jaxrov.eval ... --sweep harbour=... --json PATH`` (one
track each: the known-map robust policy, the map-free one); the page is one table per track
(:func:`jaxrov.eval.results_table`: success and collisions with 95 % intervals, and where the
policy stands against each planner with the same information). The command, date and commit
of each report are given with ``--note``.

    python benchmarks/results_page.py docs/results/known-map-seed1000.json \\
        docs/results/map-free-seed1000.json --out docs/results/harbours.md
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxrov import eval as jeval


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", help="sweep report JSON files (one per track)")
    ap.add_argument("--out", required=True, help="the markdown page to write")
    ap.add_argument("--title", default="Results: the named harbours, both tracks")
    ap.add_argument(
        "--note", action="append", default=[], help="a line under a report (repeat per report)"
    )
    a = ap.parse_args(argv)
    reports = []
    for i, path in enumerate(a.reports):
        try:
            with open(path) as f:
                r = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            print(f"error: {path}: {e}", file=sys.stderr)
            return 2
        if "conditions" not in r:
            print(f"error: {path} is not a sweep report (no 'conditions')", file=sys.stderr)
            return 2
        if i < len(a.note):
            r["provenance"] = {"made by": a.note[i]}
        reports.append(r)
    with open(a.out, "w") as f:
        f.write(jeval.results_page(reports, a.title))
    print(f"results page written to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
