"""Plan a scenario: load it, ask the planner for one velocity, fly the whole mission, read the result.

    python examples/01_plan_a_scenario.py                       # the bundled fig11_one_obstacle
    python examples/01_plan_a_scenario.py my_scenario.json --out traj.json

The control vector field is a feedback law: ``Planner.velocity(y)`` turns a state
``[x, y, z, yaw]`` into a velocity command within the input bounds, with no optimisation online.
``visplan.simulate`` integrates it from the scenario's start with the scenario's fixed step and
records every state, input and constraint margin. A margin is positive when its constraint is
violated; "no violation" means every margin stays at or below ``VIOLATION_TOL`` (1e-9). The
trajectory file written here is what ``visplan film``, ``export`` and ``fly`` read
(docs/formats.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import visplan
from visplan.metrics import VIOLATION_TOL, state_margins
from visplan.scenario import load_bundled_scenario


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", type=Path, help="a scenario file (default: fig11_one_obstacle)")
    parser.add_argument("--out", type=Path, default=Path("traj.json"), help="trajectory file to write")
    args = parser.parse_args(argv)
    try:
        scn = visplan.load_scenario(args.scenario) if args.scenario else load_bundled_scenario("fig11_one_obstacle")
    except visplan.VisplanError as err:  # every error bad input causes: it names the file and the field
        print(err.located(), file=sys.stderr)
        return 2

    watched = scn.segments()[0].pois
    margins = state_margins(scn, scn.start, watched)
    print(f"{scn.name}: start {scn.start}, watching {', '.join(watched)}")
    print("  start margins (m, <= 0 kept): " + ", ".join(f"{k} {v:+.3f}" for k, v in margins.items()))

    planner = visplan.Planner(scn)
    w = planner.velocity(scn.start)
    print(f"  first command [vx, vy, vz, wyaw]: {np.round(w, 4).tolist()} (bounds {list(scn.input_bounds)})")

    traj = visplan.simulate(scn, planner="cvf")
    worst = {k: v for k, v in traj.metrics["max_violation"].items() if v is not None}
    violated = sorted(k for k, v in worst.items() if v > VIOLATION_TOL)
    if traj.reached:
        print(f"  reached the goal in {traj.time_to_goal:.2f} s ({len(traj.t) - 1} steps of {traj.dt} s)")
    else:
        print(f"  did not reach the goal in {traj.t[-1]:.2f} s")
    print("  largest margins over the run: " + ", ".join(f"{k} {v:+.3f}" for k, v in worst.items()))
    print(f"  violated: {', '.join(violated) if violated else 'nothing'}")
    visplan.save_trajectory(traj, args.out)
    print(f"  wrote {args.out}")
    return 0 if traj.reached and not violated else 1


if __name__ == "__main__":
    sys.exit(main())
