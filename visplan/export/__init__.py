"""Files that fly a planned run, or simulate it elsewhere: ``visplan export``.

- ``crazyswarm-csv``: piecewise polynomials for Crazyswarm2 and cflib's high-level commander
  (:mod:`visplan.export.crazyswarm`), fitted and re-checked by :mod:`visplan.export.flight`.
- ``setpoints-csv``: the same re-checked flight sampled at ``rate_hz`` for streaming
  (:mod:`visplan.export.setpoints`).
- ``mjcf``: a MuJoCo scene of the scenario (:mod:`visplan.export.mjcf`).

Files written for ``--out F.ext``: ``F.ext``; for a flight too long for one upload also
``F_part2.ext``, ``F_part3.ext`` ... (double-buffered parts, flown in order, each ending at
rest); for ``mjcf`` also the marker images in ``F_tags/``. Parts of an earlier, longer export
under the same name (``F_partN.ext`` beyond the last one written) are removed, so that a
script that flies every part it finds flies this flight only.

Every format is fitted and re-checked (``docs/export.md``); each refuses (exit 1, the reason on
stderr, no file written) when no fit within the budget (of uploads, further stops and clocks)
keeps every constraint the plan is held to, the acceleration and jerk limits, and every
watched PoI in the tilted camera through the tracking the flight needs
(:mod:`visplan.export.tracking`); ``force`` writes the best fit found anyway, with a warning,
and exits 0.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
from pathlib import Path
from typing import TextIO

import numpy as np

from visplan.atomic import write_atomic
from visplan.errors import VisplanError
from visplan.export.crazyswarm import write_csv_parts
from visplan.export.flight import FIRMWARE_TILT_LIMIT_DEG, FitOptions, FlightFit, fit_flight, tilt_deg
from visplan.export.mjcf import tag_mounts, write_scene
from visplan.export.poly import PlanSamples
from visplan.export.setpoints import MAX_RATE_HZ, format_setpoints_csv, sample_setpoints
from visplan.export.tracking import CRAZYFLIE_TRACKING, TrackingModel, ViewCheck
from visplan.metrics import trajectory_margins
from visplan.scenario import ScenarioError
from visplan.simulate import Trajectory, load_trajectory

__all__ = [
    "FORMATS", "FitOptions", "FlightFit", "export", "fit_trajectory", "format_report", "load_flight",
]

FORMATS = ("crazyswarm-csv", "setpoints-csv", "mjcf")


def load_flight(path: str | os.PathLike[str]) -> Trajectory:
    """A trajectory file that a flight can be fitted to; ``ScenarioError`` names the bad field.

    Beyond what :func:`visplan.simulate.load_trajectory` checks (one ``active_pois`` entry per
    state, naming only PoIs the scenario holds, among others): at least two states.
    """
    traj = load_trajectory(path)
    n_states = len(traj.t)
    if n_states < 2:
        raise ScenarioError("t", f"a flight needs at least 2 states, got {n_states}", os.fspath(path))
    return traj


def fit_trajectory(traj: Trajectory, options: FitOptions = FitOptions(),
                   tracking: TrackingModel | None = CRAZYFLIE_TRACKING) -> FlightFit:
    """The re-checked flight fit of a planned run (``ValueError`` if it has nothing to fly).

    ``tracking``: the model whose tracking the watched PoIs must stay in view through, in the
    camera tilted as the flight commands (:mod:`visplan.export.tracking`); None checks the
    planner's level camera alone.
    """
    scn = traj.scenario
    plan = PlanSamples.from_arrays(traj.t, traj.state)

    def margins(states: np.ndarray, active: list[list[str]]) -> dict[str, np.ndarray]:
        return trajectory_margins(scn, states, active)

    view = None if tracking is None else ViewCheck(
        {poi.id: poi.position for poi in scn.pois}, scn.camera.half_fov_h, scn.camera.half_fov_v, tracking)
    return fit_flight(plan, traj.active_pois, np.asarray(scn.input_bounds), margins, options, view)


def format_report(fit: FlightFit, plan_tracking_margin: tuple[float, float] = (0.0, 0.0)) -> str:
    """What ``visplan export`` prints: the fit's size and clock, its distance from the plan, its
    peak acceleration and jerk, the tracking margin it needs (next to the one the plan was
    planned with, ``plan_tracking_margin``) and every margin of the dense re-check next to the
    plan's own (maxima; positive = violated)."""
    check, clock, options = fit.check, fit.retiming, fit.check.options
    n_turns = len(clock.stops_s) - 2
    slowdowns = sorted(set(clock.slowdowns))
    slowdown = f"slowdown {slowdowns[0]:g}" if len(slowdowns) == 1 else \
        f"slowdowns {slowdowns[0]:g}-{slowdowns[-1]:g} by leg"
    ramps = sorted(set(clock.ramps_s))
    ramp = f"{ramps[0]:g} s ramps" if len(ramps) == 1 else f"{ramps[0]:g}-{ramps[-1]:g} s ramps by leg"
    lines = [
        f"fit: {fit.poly.n_pieces} pieces in {len(fit.uploads)} upload(s) "
        f"({' + '.join(str(p.n_pieces) for p in fit.uploads)}), {fit.attempts} fit(s) tried",
        f"clock: {fit.poly.duration_s:.2f} s of flight for {clock.plan_duration_s:.2f} s of plan "
        f"({slowdown}, {ramp}, at rest at the ends"
        + (f" and at {n_turns} stop(s))" if n_turns else ")"),
        f"distance from the plan: {check.position_error_m * 100:.2f} cm and "
        f"{math.degrees(check.yaw_error_rad):.3f} deg of yaw (allowed "
        f"{options.max_position_error_m * 100:g} cm, {math.degrees(options.max_yaw_error_rad):g} deg)",
        f"peak acceleration {check.peak_acceleration_m_s2:.2f} m/s^2 (limit {options.max_acceleration_m_s2:g}: "
        f"tilt {tilt_deg(check.peak_acceleration_m_s2):.1f} deg, at most {options.max_tilt_deg:.1f}; the firmware "
        f"caps {FIRMWARE_TILT_LIMIT_DEG:g}), peak jerk {check.peak_jerk_m_s3:.2f} m/s^3 (limit "
        f"{options.max_jerk_m_s3:g})",
    ]
    if check.view is not None:
        view = check.view
        lines.append(
            f"tracking margin this flight needs ({view.model}): {100 * view.position_error_m:.1f} cm and its "
            f"PoIs {view.needed_deg:.1f} deg inside the level camera's edges (tilt up to {view.tilt_deg:.1f} deg, "
            f"tracking up to {view.tracking_deg:.1f} deg); the plan keeps planner.tracking_margin "
            f"[{plan_tracking_margin[0]:g}, {plan_tracking_margin[1]:.4g}], the tightest PoI "
            f"{view.spare_deg:+.1f} deg beyond the tracking in the tilted camera")
    lines.append(f"margins over {check.t_s.size} samples      fit       plan")
    for name, value in check.max_margins.items():
        if name in ("position_error", "yaw_error", "acceleration", "jerk", "view", "view_rest") or not math.isfinite(value):
            continue  # reported above; -inf: nothing watched or no obstacle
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

    0 written; 1 refused (no fit within the budget keeps every constraint and limit, and not
    ``force``); 2 bad input (an unreadable or inconsistent trajectory, an unknown format, a bad
    rate, an unwritable path), with one line on ``stderr`` that names the file and the field.
    """
    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    if fmt not in FORMATS:
        print(f"--format: unknown format {fmt!r}; expected one of {', '.join(FORMATS)}", file=stderr)
        return 2
    if fmt == "setpoints-csv" and not (math.isfinite(rate_hz) and 0.0 < rate_hz <= MAX_RATE_HZ):
        print(f"--rate: must be a number of Hz in (0, {MAX_RATE_HZ:g}] (the Crazyflie's control loop "
              f"rate), got {rate_hz:g}", file=stderr)
        return 2
    out_path = Path(out_path)
    if not out_path.parent.is_dir():
        print(f"{out_path}: folder {out_path.parent} does not exist", file=stderr)
        return 2
    try:
        traj = load_flight(traj_path)
        fit = fit_trajectory(traj, options)
    except VisplanError as exc:
        print(exc.with_path(str(traj_path)).located(), file=stderr)
        return 2

    print(format_report(fit, traj.scenario.planner.tracking_margin), file=stdout)
    if not fit.ok and not force:
        print(f"{traj_path}: refused: {fit.reason}", file=stderr)
        return 1
    if not fit.ok:
        print(f"{traj_path}: warning (--force): {fit.reason}", file=stderr)
    removed: list[Path] = []
    try:
        if fmt == "crazyswarm-csv":
            written, removed = write_csv_parts(fit.uploads, out_path)
        elif fmt == "setpoints-csv":
            write_atomic(out_path, format_setpoints_csv(sample_setpoints(fit.poly, rate_hz)))
            written = [out_path]
        else:
            written = _write_mjcf(traj, fit, out_path)
    except OSError as exc:
        print(f"{out_path}: {exc.strerror or exc}", file=stderr)
        return 2
    for path in written:
        print(f"wrote {path}", file=stdout)
    for path in removed:
        print(f"removed {path} (a part of an earlier export under this name)", file=stdout)
    return 0


def _write_mjcf(traj: Trajectory, fit: FlightFit, out_path: Path) -> list[Path]:
    """The scene with the flight's replay; on failure nothing it created is left behind."""
    tag_dir = out_path.with_name(f"{out_path.stem}_tags")
    existed = tag_dir.exists()
    mounts = tag_mounts(traj.scenario, np.asarray(traj.state), traj.active_pois)
    try:
        return write_scene(traj.scenario, mounts, out_path, fit.poly)
    except OSError:
        if not existed:
            shutil.rmtree(tag_dir, ignore_errors=True)
        raise
