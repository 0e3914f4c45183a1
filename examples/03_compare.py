"""Compare planners: the CVF beside baselines on one scenario, as a table and figures.

    python examples/03_compare.py --out compare/
    python examples/03_compare.py --planners cvf naive gvg occmpc straight --out compare/

Every planner registered in ``visplan.baselines.CONTROLLERS`` flies the same mission from the
same start: the CVF, the naive attraction field, a Voronoi-graph path with a fixed yaw policy
(gvg), a soft-constraint MPC (occmpc, needs CasADi and takes a while) and the shortest
collision-free path (straight). ``visplan.compare.run_comparison`` writes what ``visplan compare``
writes (``table.md``, ``table.json``, each run's trajectory and four figures, each planner in
its registered colour) and returns the rows, which this script prints: whether the goal was
reached, and the largest margin of each visibility constraint (positive = violated). A baseline
that breaks a constraint is a result, not an error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from visplan.baselines import CONTROLLERS
from visplan.compare import run_comparison
from visplan.scenario import load_bundled_scenario


def _shown(margin: float | None) -> str:
    return "-" if margin is None else f"{margin:+.3f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="fig11_one_obstacle", help="a bundled scenario")
    parser.add_argument("--planners", nargs="+", choices=tuple(CONTROLLERS), default=["cvf", "naive", "straight"])
    parser.add_argument("--out", type=Path, default=Path("compare"), help="folder to write")
    args = parser.parse_args(argv)
    rows, _ = run_comparison(load_bundled_scenario(args.scenario), args.out, args.planners)
    print(f"{'planner':<10}{'colour':<12}{'reached':<9}{'fov_h':>9}{'fov_v':>9}{'occlusion':>11}{'PoI lost':>10}")
    for row in rows:
        margins = "".join(f"{_shown(row.max_violation.get(k)):>{w}}" for k, w in (("fov_h", 9), ("fov_v", 9),
                                                                                   ("occlusion", 11)))
        colour = CONTROLLERS[row.planner].colour or "-"
        print(f"{row.planner:<10}{colour:<12}{str(row.reached):<9}{margins}{row.poi_lost_share:>10.0%}")
    print(f"wrote {args.out / 'table.md'} and the figures in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
