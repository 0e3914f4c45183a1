"""Export a flight: the planned run as files a Crazyflie flies, re-checked before they are written.

    python examples/04_export.py --out flight/

A planned run is a list of states at a fixed step; a Crazyflie flies smooth piecewise
polynomials (Crazyswarm2's and cflib's high-level commander) or streamed setpoints. The export
fits polynomials to the run, re-times them to the acceleration and jerk the Crazyflie can fly
(at rest at the ends and at every turn back), then re-checks every constraint of the plan on
dense samples of the fit: it refuses (exit 1, nothing written) when no fit keeps them all. This
script plans ``fig11_one_obstacle``, writes its trajectory and exports it twice, as
``crazyswarm-csv`` (the polynomials; fly it with ``examples/fly_with_cflib.py``) and as
``setpoints-csv`` at 50 Hz; ``visplan.export.export`` is what ``visplan export`` runs and
prints the fit's report. docs/export.md describes the columns, the units and the frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import visplan
from visplan.export import export
from visplan.scenario import load_bundled_scenario


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="fig11_one_obstacle", help="a bundled scenario")
    parser.add_argument("--out", type=Path, default=Path("flight"), help="folder to write")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    traj_path = visplan.save_trajectory(visplan.simulate(load_bundled_scenario(args.scenario)), args.out / "traj.json")
    codes = []
    for fmt, name in (("crazyswarm-csv", "flight.csv"), ("setpoints-csv", "setpoints.csv")):
        print(f"--- {fmt}")
        codes.append(export(traj_path, fmt, args.out / name, rate_hz=50.0))
    return max(codes)


if __name__ == "__main__":
    sys.exit(main())
