"""A sweep: many seeded runs over scenarios, planners and parameters, as a table of rows.

    python examples/05_sweep.py                      # in this process, printed
    python examples/05_sweep.py --workers 2 --out sweep/   # on a local Dask cluster, stored as Parquet

A sweep spec (here a dict; ``visplan sweep`` reads the same keys from TOML or JSON) is a list of
blocks, each the product of its scenarios, its planners and its parameter grid. Here: two
seeded random "crossing" scenarios and the bundled ``fig11_one_obstacle``, flown by the CVF and
the naive field, at two attraction gains. ``parse_spec`` checks and expands it into runs with
stable ids; ``run_serial`` flies them one after the other in this process, ``run_sweep`` on a
Dask cluster with each run in a sandboxed process and a time limit, storing each row as it
arrives (a sweep started again skips the stored runs). Each row holds the run's outcome and the
largest margin of every constraint (positive = violated); ``visplan sweep-report DIR`` turns a
stored table into rates and figures (docs/sweeps.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from visplan.sweep.engine import run_serial, run_sweep
from visplan.sweep.spec import parse_spec

SPEC = {
    "name": "example",
    "blocks": [
        {
            "scenarios": [
                {"random": {"kinds": ["crossing"], "count": 2, "seed": 0}},
                {"bundled": "fig11_one_obstacle"},
            ],
            "planners": ["cvf", "naive"],
            "grid": {"planner.gain": [0.8, 1.2], "planner.t_max": 40.0},
        }
    ],
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, help="run on a local Dask cluster of this many workers")
    parser.add_argument("--out", type=Path, default=Path("sweep"), help="the table's folder (with --workers)")
    args = parser.parse_args(argv)
    spec = parse_spec(SPEC)
    print(f"{len(spec.runs)} runs")
    if args.workers:
        outcome = run_sweep(spec, args.out, workers=args.workers)
        print(outcome.summary(args.out))
        return 0
    print(f"{'scenario':<22}{'planner':<8}{'gain':>6}  {'status':<8}{'to goal [s]':>12}{'max occlusion':>15}")
    for row in run_serial(spec):
        time_s, occlusion = row.get("time_to_goal_s"), row.get("max_occlusion")
        print(f"{row['scenario']:<22}{row['planner']:<8}{row['planner.gain']:>6.1f}  {row['status']:<8}"
              f"{'-' if time_s is None else f'{time_s:.2f}':>12}{'-' if occlusion is None else f'{occlusion:+.3f}':>15}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
