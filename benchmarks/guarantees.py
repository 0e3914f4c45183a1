"""Rates of the CVF's guarantees on hard but legal layouts, by category: ``docs/guarantees.md``.

    python benchmarks/guarantees.py [--cases 150] [--missions 80] [--unguarded 20] [--out docs]

The cases are those of ``tests/test_guarantees.py`` (``tests/legal_cases.py``: drawn from the
exact admissible set, labelled by a grid flood fill, never by the planner). For each category:
how many pairs are connected, how many of the comfortable connected ones (start and goal 3 cm
and 1.5 degrees inside the exact set) are accepted and reached, how the others end, and that no
accepted run breaks a constraint, needs the guard or chatters (its planar velocity turning back
at two steps in a row). A sample is flown again with the guard off.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.legal_cases import CATEGORIES  # noqa: E402
from tests.test_guarantees import Outcome, _mission, _single  # noqa: E402 - the repository root must be on the path first


def _reason(outcome: Outcome) -> str:
    message = outcome.refusal.message
    if "not reachable" in message:
        return "not reachable"
    if "working set" in message:
        return "working set"
    return "other"


def _row(name: str, outcomes: list[Outcome]) -> str:
    connected = [o for o in outcomes if getattr(o.case, "connected", getattr(o.case, "switchable", False))]
    comfortable = [o for o in connected if getattr(o.case, "comfortable", True)]
    ok = [o for o in comfortable if o.refusal is None and o.reached]
    cut_off = [o for o in outcomes if o not in connected]
    cut_refused = [o for o in cut_off if o.refusal is not None]
    accepted = [o for o in outcomes if o.refusal is None]
    refused = Counter(_reason(o) for o in outcomes if o.refusal is not None)
    share = f"{100.0 * len(ok) / len(comfortable):.1f} %" if comfortable else "-"
    refusals = ", ".join(f"{k} {v}" for k, v in sorted(refused.items())) or "none"
    return (
        f"| {name} | {len(outcomes)} | {len(connected)} | {len(comfortable)} | {len(ok)} ({share}) | "
        f"{len(accepted)} | {sum(o.reached for o in accepted)} | {refusals} | {len(cut_refused)} of {len(cut_off)} | "
        f"{sum(1 for o in accepted if o.violations)} | {sum(1 for o in accepted if o.guard_interventions)} | "
        f"{sum(1 for o in accepted if o.reversals)} |"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=150, help="cases per category")
    parser.add_argument("--missions", type=int, default=80, help="two-tag missions")
    parser.add_argument("--unguarded", type=int, default=20, help="cases per category flown with the guard off")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "docs")
    args = parser.parse_args()
    seeds = range(args.first_seed, args.first_seed + args.cases)
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        by_category = {c: list(pool.map(_single, [(s, c, True, (0.0, 0.0)) for s in seeds])) for c in CATEGORIES}
        missions = list(pool.map(_mission, [(s, True, (0.0, 0.0)) for s in range(args.first_seed, args.first_seed + args.missions)]))
        unguarded = [
            o for c in CATEGORIES for o in pool.map(_single, [(s, c, False, (0.0, 0.0)) for s in range(args.first_seed, args.first_seed + args.unguarded)])
        ]
    everything = [o for rows in by_category.values() for o in rows] + missions
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    lines = [
        "# Guarantees on hard legal layouts",
        "",
        f"Measured by `python benchmarks/guarantees.py --cases {args.cases} --missions {args.missions} "
        f"--unguarded {args.unguarded}` (seeds from {args.first_seed}; commit `{commit or 'unknown'}`). "
        "Cases are drawn from the exact admissible set and labelled by a 5 mm grid flood fill, apart from "
        "the planner (`tests/legal_cases.py`): obstacles 0.3-0.5 m from the PoI with start and goal on "
        "opposite sides (`near`), goals 1-30 cm beside a shadow edge (`shadow_goal`), half FoVs of 20-30 "
        "degrees (`narrow_fov`), a wall with a 0.25-0.5 m gap (`corridor`), 10-20 obstacles (`clutter`), and "
        "two-tag missions whose switch lies in a narrow joint window (`mission`, connected = switchable). "
        "*Comfortable*: start and goal at least 3 cm and 1.5 degrees inside the exact set.",
        "",
        "| category | cases | connected | comfortable connected | of those reached | accepted | accepted and reached "
        "| refused (reason) | disconnected refused | runs with a violation | runs the guard acted in "
        "| runs with chatter |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    lines += [_row(c, rows) for c, rows in by_category.items()]
    lines.append(_row("mission", missions))
    lines.append(_row("**all**", everything))
    lines += [
        "",
        f"With the guard switched off ({len(unguarded)} cases, {args.unguarded} per category): "
        f"{sum(1 for o in unguarded if o.refusal is None and o.violations)} runs break a constraint "
        f"(of {sum(1 for o in unguarded if o.refusal is None)} flown), "
        f"{sum(1 for o in unguarded if o.refusal is None and o.reached)} reach the goal.",
        "",
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "guarantees.md").write_text("\n".join(lines), encoding="utf-8")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
