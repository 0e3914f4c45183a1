"""Your own planner: registered from outside the package, flown by ``run``, ``compare`` and a sweep.

    python examples/06_own_planner.py --out own/
    python examples/06_own_planner.py --scenario fig11_one_obstacle --out own/

A planner is a factory ``factory(scenario, segment) -> controller`` whose controller has
``velocity(t_s, y) -> (4,)``, the input ``[vx, vy, vz, wyaw]`` (m/s, rad/s) held over
``[t_s, t_s + dt)``; one entry ``CONTROLLERS[name] = PlannerEntry(factory, colour)`` in
``visplan.baselines`` registers it, and from then on every list of planners in this process
offers it. Here the planner ``lookat`` flies straight at the segment's goal and turns its yaw
to the bearing of the segment's first point of interest (plus the offset the goal's yaw has
from the goal's bearing, so that it arrives at the goal's yaw), each component clipped to its
bound. Without obstacles (``fig6_fov45``, the default) it keeps the point in view where the
naive field loses it; it knows nothing of occlusion, so on ``fig11_one_obstacle`` it loses the
point behind the box: a result, not an error. The script then

* flies it with ``visplan run`` (``visplan.cli.main``, in this process) and writes the
  trajectory ``OUT/lookat.json`` (exit code 1 where the run breaks a constraint);
* compares it with the CVF and the naive field (``visplan compare``: ``OUT/compare/table.md``,
  the figures with ``lookat`` in its registered colour);
* sweeps it beside the CVF over two seeded random scenarios and the chosen one, in this
  process (``visplan.sweep.engine.run_serial``: the rows ``visplan sweep`` stores), and prints
  each planner's runs done and its largest occlusion margin over them.

``visplan sweep`` flies each run in a process of its own on Dask, where what this script
registered does not exist: there a planner is named ``module:function`` of an importable
module, which each run's process imports and registers (docs/sweeps.md). docs/extending.md
says what else a new planner touches.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from visplan.baselines import CONTROLLERS, PlannerEntry
from visplan.fields.horizontal import wrap_angle
from visplan.scenario import MissionSegment, Scenario


class LookAtController:
    """``k (goal - p)`` in x, y, z and the yaw on the first PoI's bearing, clipped to the bounds."""

    def __init__(self, scn: Scenario, segment: MissionSegment):
        self.goal = np.asarray(segment.goal, dtype=float)
        self.gain = float(scn.planner.gain)
        self.bounds = np.asarray(scn.input_bounds, dtype=float)
        self.poi_xy = np.asarray(scn.poi(segment.pois[0]).position[:2], dtype=float) if segment.pois else None
        self.yaw_offset_rad = 0.0 if self.poi_xy is None else wrap_angle(self.goal[3] - self._bearing(self.goal))

    def _bearing(self, y: np.ndarray) -> float:
        assert self.poi_xy is not None, "a bearing needs a watched PoI"
        return math.atan2(self.poi_xy[1] - y[1], self.poi_xy[0] - y[0])

    def velocity(self, t_s: float, y) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        w = self.gain * (self.goal - y)
        yaw_ref = self.goal[3] if self.poi_xy is None else self._bearing(y) + self.yaw_offset_rad
        w[3] = self.gain * wrap_angle(yaw_ref - y[3])
        # Clipped per component, unlike the CVF's uniform scale: near the bounds the direction turns.
        return np.clip(w, -self.bounds, self.bounds)


def register() -> None:
    """Add ``lookat`` to the registry of this process (again: replaced by the same)."""
    CONTROLLERS["lookat"] = PlannerEntry(LookAtController, "tab:brown")


def main(argv: list[str] | None = None) -> int:
    from visplan.cli import main as visplan_main
    from visplan.scenario import load_bundled_scenario, save_scenario
    from visplan.sweep.engine import run_serial
    from visplan.sweep.spec import parse_spec

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="fig6_fov45", help="a bundled scenario")
    parser.add_argument("--out", type=Path, default=Path("own"), help="folder to write")
    args = parser.parse_args(argv)
    register()
    args.out.mkdir(parents=True, exist_ok=True)
    scenario = str(args.out / f"{args.scenario}.json")
    save_scenario(load_bundled_scenario(args.scenario), scenario)

    code = visplan_main(["run", scenario, "--planner", "lookat", "--out", str(args.out / "lookat.json")])
    print(f"visplan run: exit code {code}")
    code = visplan_main(["compare", scenario, "--planners", "cvf", "naive", "lookat", "--out", str(args.out / "compare")])
    print(f"visplan compare: exit code {code}")

    spec = parse_spec({"name": "own", "blocks": [{
        "scenarios": [{"random": {"kinds": ["crossing"], "count": 2, "seed": 0}}, {"bundled": args.scenario}],
        "planners": ["cvf", "lookat"], "grid": {"planner.t_max": 40.0},
    }]})
    rows = list(run_serial(spec))
    for planner in ("cvf", "lookat"):
        flown = [row for row in rows if row["planner"] == planner]
        done = sum(row["status"] == "done" for row in flown)
        occlusions = [row["max_occlusion"] for row in flown if row.get("max_occlusion") is not None]
        print(f"sweep, {planner}: {done} of {len(flown)} runs done; largest occlusion margin "
              f"{max(occlusions):+.3f} m (positive: the point was hidden)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
