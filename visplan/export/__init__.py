"""Files that fly a planned run, or simulate it elsewhere: ``visplan export``.

- ``crazyswarm-csv``: piecewise polynomials for Crazyswarm2 and cflib's high-level commander
  (:mod:`visplan.export.crazyswarm`), fitted and re-checked by :mod:`visplan.export.flight`.
- ``setpoints-csv``: the same re-checked flight sampled at ``rate_hz`` for streaming
  (:mod:`visplan.export.setpoints`).
- ``mjcf``: a MuJoCo scene of the scenario (:mod:`visplan.export.mjcf`).

Files written for ``--out F.ext``: ``F.ext``; for a flight too long for one upload also
``F_part2.ext``, ``F_part3.ext`` ... (double-buffered parts, flown in order); for ``mjcf`` also
the marker images in ``F_tags/``.

The two flight formats refuse (exit 1, the reason on stderr, no file written) when no fit
within the trajectory memory's budget keeps every constraint the plan is held to; ``force``
writes the best fit found anyway, with a warning, and exits 0.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import TextIO

import numpy as np

from visplan.export.crazyswarm import write_csv_parts
from visplan.export.flight import FitOptions, FlightFit, fit_flight
from visplan.export.mjcf import tag_facing, write_scene
from visplan.export.poly import PlanSamples
from visplan.export.setpoints import format_setpoints_csv, sample_setpoints
from visplan.metrics import trajectory_margins
from visplan.simulate import Trajectory, load_trajectory

__all__ = ["FORMATS", "FitOptions", "FlightFit", "export", "fit_trajectory", "format_report"]

FORMATS = ("crazyswarm-csv", "setpoints-csv", "mjcf")


def fit_trajectory(traj: Trajectory, options: FitOptions = FitOptions()) -> FlightFit:
    """The re-checked flight fit of a planned run (``ValueError`` if it has nothing to fly)."""
    scn = traj.scenario
    plan = PlanSamples.from_arrays(traj.t, traj.state)

    def margins(states: np.ndarray, active: list[list[str]]) -> dict[str, np.ndarray]:
        return trajectory_margins(scn, states, active)

    return fit_flight(plan, traj.active_pois, np.asarray(scn.input_bounds), margins, options)


def format_report(fit: FlightFit) -> str:
    """What ``visplan export`` prints: the fit's size and clock, its distance from the plan, and
    every margin of the dense re-check next to the plan's own (maxima; positive = violated)."""
    check, clock = fit.check, fit.retiming
    n_turns = len(clock.stops_s) - 2
    lines = [
        f"fit: {fit.poly.n_pieces} pieces in {len(fit.uploads)} upload(s) "
        f"({' + '.join(str(p.n_pieces) for p in fit.uploads)}), {fit.attempts} fit(s) tried",
        f"clock: {fit.poly.duration_s:.2f} s of flight for {clock.plan_duration_s:.2f} s of plan "
        f"(slowdown {clock.slowdown:g}, {clock.ramp_s:g} s ramps, at rest at the ends"
        + (f" and at {n_turns} sharp turn(s))" if n_turns else ")"),
        f"distance from the plan: {check.position_error_m * 100:.2f} cm and "
        f"{math.degrees(check.yaw_error_rad):.3f} deg of yaw (allowed "
        f"{check.max_position_error_m * 100:g} cm, {math.degrees(check.max_yaw_error_rad):g} deg)",
        f"margins over {check.t_s.size} samples      fit       plan",
    ]
    for name, value in check.max_margins.items():
        if name in ("position_error", "yaw_error") or not math.isfinite(value):
            continue  # distances are reported above; -inf: nothing watched or no obstacle
        plan_value = fit.plan_max_margins.get(name, math.nan)
        unit = "m/s, rad/s" if name == "input" else "m"
        lines.append(f"  {name:<12}{value:+11.4f}{plan_value:+11.4f}  {unit}")
    return "\n".join(lines)


def export(
    traj_path: str | os.PathLike[str],
    fmt: str,
    out_path: str | os.PathLike[str],
    force: bool = False,
    rate_hz: float = 50.0,
    options: FitOptions = FitOptions(),
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
) -> int:
    """Write ``fmt`` for the trajectory file ``traj_path`` to ``out_path``; the exit code.

    0 written; 1 refused (no fit within the budget keeps every constraint, and not ``force``);
    2 bad input (an unreadable trajectory, an unknown format, a bad rate, an unwritable path),
    with one line on ``stderr`` that names the file.
    """
    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    if fmt not in FORMATS:
        print(f"--format: unknown format {fmt!r}; expected one of {', '.join(FORMATS)}", file=stderr)
        return 2
    if fmt == "setpoints-csv" and not (math.isfinite(rate_hz) and rate_hz > 0.0):
        print(f"--rate: must be a positive number of Hz, got {rate_hz}", file=stderr)
        return 2
    try:
        traj = load_trajectory(traj_path)
        fit = None if fmt == "mjcf" else fit_trajectory(traj, options)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"{traj_path}: {exc}", file=stderr)
        return 2

    if fit is not None:
        print(format_report(fit), file=stdout)
        if not fit.ok and not force:
            print(f"{traj_path}: refused: {fit.reason}", file=stderr)
            return 1
        if not fit.ok:
            print(f"{traj_path}: warning (--force): {fit.reason}", file=stderr)
    out_path = Path(out_path)
    try:
        if fmt == "crazyswarm-csv":
            written = write_csv_parts(fit.uploads, out_path)
        elif fmt == "setpoints-csv":
            out_path.write_text(format_setpoints_csv(sample_setpoints(fit.poly, rate_hz)))
            written = [out_path]
        else:
            facing = tag_facing(traj.scenario, np.asarray(traj.state), traj.active_pois)
            written = write_scene(traj.scenario, facing, out_path)
    except OSError as exc:
        print(f"{out_path}: {exc}", file=stderr)
        return 2
    for path in written:
        print(f"wrote {path}", file=stdout)
    return 0
