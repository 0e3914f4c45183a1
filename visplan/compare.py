"""Every planner on one scenario: a table and figures in the style of the paper's Figs. 11-12.

``visplan compare SCENARIO --out DIR [--planners ...]`` lands here. Each planner runs through
:func:`visplan.simulate`; the trajectories are saved as ``DIR/trajectory_<planner>.json``, and
from them come

* ``DIR/table.md`` and ``DIR/table.json``: reached, time to goal, path length, the largest
  margin of every constraint (positive = violated, docs/formats.md), the share of states with a
  watched PoI out of sight, the largest ``|input| / bound`` per axis, the update time;
* ``DIR/top_view.png``: obstacles, occluded region (of any PoI), virtual obstacles (of the
  segments that watch several PoIs) and every planner's path (Fig. 11a, Fig. 13);
* ``DIR/velocity.png``: the input of every axis over time against its bound (Fig. 11b);
* ``DIR/margins.png``: the constraint margins over time (Fig. 12, right);
* ``DIR/height.png``: each path seen from above, coloured by height (Fig. 12, left).

The figures need matplotlib (drawn with its Agg canvas, no window). A planner that refuses the scenario (the CVF on an inadmissible start) gets a row saying
why; a baseline that violates a constraint is a result, not an error.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from visplan import geometry, metrics, multi
from visplan.atomic import save_figure, write_atomic
from visplan.baselines import CONTROLLERS, planner_colour
from visplan.scenario import Scenario, load_scenario
from visplan.simulate import Trajectory, save_trajectory, simulate

VIOLATIONS = metrics.CONSTRAINTS
"""The constraints of the table, in its column order."""

VISIBILITY = ("fov_h", "fov_v", "front", "occlusion")
"""The margins whose violation means a watched PoI is out of sight."""

AXES = ("vx", "vy", "vz", "wyaw")

FIGURES = ("top_view.png", "velocity.png", "margins.png", "height.png")
"""The figure files that :func:`compare` writes."""

@dataclass(frozen=True)
class Row:
    """One planner's line of the table."""

    planner: str
    reached: bool
    time_to_goal_s: float | None
    path_length_m: float
    max_violation: dict[str, float | None]
    """Largest margin of each constraint over the run [m, or m/s and rad/s for ``input``]."""
    poi_lost_share: float
    """Share of the states with some watched PoI out of the FoV or occluded."""
    input_ratio: dict[str, float]
    """Largest ``|w_i| / wbar_i`` per axis."""
    update_time_us: dict[str, float | None]
    """Median and 95th percentile of one controller call [us] (the trajectory's metric)."""
    solve_time_us: dict[str, float | None] | None
    """Median and 95th percentile of one optimisation [us], for a planner that solves one
    (an MPC holds its input between solves, so its calls above are mostly the held ones)."""
    trajectory: str
    """File name of the trajectory, next to the table."""
    error: str | None = None
    """Why the planner did not run, if it did not."""

    def to_json(self) -> dict:
        return {
            "planner": self.planner, "reached": self.reached,
            "time_to_goal_s": self.time_to_goal_s, "path_length_m": self.path_length_m,
            "max_violation": self.max_violation, "poi_lost_share": self.poi_lost_share,
            "input_ratio": self.input_ratio, "update_time_us": self.update_time_us,
            "solve_time_us": self.solve_time_us,
            "trajectory": self.trajectory, "error": self.error,
        }


def path_length_m(states: np.ndarray) -> float:
    """Length of the position track of ``states`` ``(N, 4)`` [m]."""
    p = np.asarray(states, dtype=float)[:, :3]
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def step_margins(traj: Trajectory) -> dict[str, np.ndarray]:
    """Per-step margins ``(N,)`` of every constraint of a run (:func:`visplan.metrics.step_margins`)."""
    return metrics.step_margins(traj.scenario, traj.state, traj.input, traj.active_pois, traj.margins or None)


def row_of(traj: Trajectory, trajectory_file: str) -> Row:
    """The table row of one run, recomputed from its states and inputs."""
    margins = step_margins(traj)
    lost = np.zeros(len(traj.state), dtype=bool)
    for name in VISIBILITY:
        lost |= margins[name] > metrics.VIOLATION_TOL
    bounds = np.asarray(traj.scenario.input_bounds, dtype=float)
    peak = np.max(np.abs(traj.input), axis=0) / bounds if len(traj.input) else np.zeros(4)
    return Row(
        planner=traj.planner,
        reached=bool(traj.reached),
        time_to_goal_s=traj.time_to_goal,
        path_length_m=path_length_m(traj.state),
        max_violation=metrics.worst_margins({name: margins[name] for name in VIOLATIONS}),
        poi_lost_share=float(lost.mean()) if len(lost) else 0.0,
        input_ratio={axis: float(v) for axis, v in zip(AXES, peak)},
        update_time_us=dict(traj.metrics.get("update_time_us", {"median": None, "p95": None})),
        solve_time_us=traj.metrics.get("solve_time_us"),
        trajectory=trajectory_file,
    )


def _refused_row(planner: str, error: Exception) -> Row:
    return Row(planner, False, None, 0.0, {name: None for name in VIOLATIONS}, 0.0,
               {axis: 0.0 for axis in AXES}, {"median": None, "p95": None}, None, "", str(error))


def format_number(value: float | None, digits: int = 3) -> str:
    """A number for the tables, ``-`` for none or a non-finite one."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}f}"


def _violation(value: float | None) -> str:
    """A margin, in bold when violated; a violation too small for three decimals is shown in
    scientific notation, so that it does not read as zero."""
    if value is None or value <= metrics.VIOLATION_TOL:
        return format_number(value)
    return f"**{value:.3f}**" if value >= 5e-4 else f"**{value:.1e}**"


def table_markdown(scenario_name: str, rows: Sequence[Row]) -> str:
    """The table as Markdown: one line per planner."""
    head = (["planner", "reached", "time to goal [s]", "path [m]"]
            + [f"max {name}" for name in VIOLATIONS] + ["PoI lost [% steps]"]
            + [f"max \\|{axis}\\|/bound" for axis in AXES]
            + ["update median [us]", "update p95 [us]", "solve median [us]"])
    lines = [f"Scenario `{scenario_name}`. Margins in m (input: m/s, rad/s), positive = "
             "violated (bold); PoI lost = share of states with a watched PoI outside the FoV "
             "or occluded.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r.error is not None:
            lines.append(f"| {r.planner} | refused: {r.error} |" + " |" * (len(head) - 2))
            continue
        cells = ([r.planner, "yes" if r.reached else "no", format_number(r.time_to_goal_s, 2),
                  format_number(r.path_length_m, 2)]
                 + [_violation(r.max_violation[name]) for name in VIOLATIONS]
                 + [format_number(100.0 * r.poi_lost_share, 1)]
                 + [format_number(r.input_ratio[axis], 2) for axis in AXES]
                 + [format_number(r.update_time_us.get("median"), 1),
                    format_number(r.update_time_us.get("p95"), 1),
                    format_number(r.solve_time_us.get("median") if r.solve_time_us else None, 1)])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def occluded_geometry(scn: Scenario, poi_ids: Sequence[str]):
    """Union of the occluded regions of ``poi_ids`` (shapely; empty without obstacles)."""
    regions = [geometry.occluded_region(scn.poi(i).position[:2], scn.obstacles, scn.workspace)
               for i in poi_ids]
    return shapely.union_all(regions) if regions else shapely.Polygon()


def virtual_geometry(scn: Scenario):
    """Union of the virtual obstacles of every segment that watches several PoIs (shapely)."""
    parts = []
    for segment in scn.segments():
        if len(segment.pois) > 1:
            p_world_poi = np.array([scn.poi(i).position for i in segment.pois], dtype=float)
            parts.append(multi.virtual_obstacles(p_world_poi, scn.camera.half_fov_h,
                                                 scn.camera.half_fov_v, scn.workspace).union)
    return shapely.union_all(parts) if parts else shapely.Polygon()


def _fill(ax, geom, label: str | None = None, **style) -> None:
    """Draw the polygons of a shapely geometry, holes included; one legend entry at most."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    for poly in shapely.get_parts(geom):
        # Set operations on the workspace leave slivers of no area; they are not drawn.
        if poly.geom_type != "Polygon" or poly.area < 1e-9:
            continue
        rings = [np.asarray(poly.exterior.coords)[:, :2]]
        rings += [np.asarray(r.coords)[:, :2] for r in poly.interiors]
        vertices = np.concatenate(rings)
        codes = np.concatenate([[MplPath.MOVETO] + [MplPath.LINETO] * (len(r) - 2)
                                + [MplPath.CLOSEPOLY] for r in rings])
        ax.add_patch(PathPatch(MplPath(vertices, codes), label=label, **style))
        label = None


def plot_top_view(scn: Scenario, trajs: dict[str, Trajectory], path: Path) -> Path:
    """Top view: workspace, occluded region, obstacles, PoIs, start, goals, every path."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 6.0), layout="constrained")
    ax = fig.add_subplot()
    (x0, y0, _), (x1, y1, _) = scn.workspace.min, scn.workspace.max
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="black", lw=1.0)
    hidden = occluded_geometry(scn, scn.poi_ids)
    _fill(ax, hidden, facecolor="tab:brown", alpha=0.25, edgecolor="none",
          label="occluded region")
    _fill(ax, virtual_geometry(scn), facecolor="tab:cyan", alpha=0.35, edgecolor="none",
          label="virtual obstacle")
    _fill(ax, shapely.union_all(geometry.obstacle_polygons(scn.obstacles)),
          facecolor="0.55", edgecolor="0.2", label="obstacles")
    for poi in scn.pois:
        ax.plot(*poi.position[:2], marker="*", ms=14, color="gold", mec="black", ls="none")
        ax.add_patch(_circle(poi.position[:2], scn.standoff))
    for name, traj in trajs.items():
        (line,) = ax.plot(traj.state[:, 0], traj.state[:, 1], color=planner_colour(name), lw=1.8,
                          label=name)
        colour = line.get_color()
        ax.plot(*traj.state[0, :2], marker="o", ms=4, color=colour, ls="none")
        step = max(1, len(traj.state) // 12)
        heading = traj.state[::step]
        ax.quiver(heading[:, 0], heading[:, 1], np.cos(heading[:, 3]), np.sin(heading[:, 3]),
                  color=colour, scale=25, width=0.004, alpha=0.8)
    ax.plot(*scn.start[:2], marker="o", ms=8, color="black", ls="none", label="start")
    goals = np.array([s.goal for s in scn.segments()])
    ax.plot(goals[:, 0], goals[:, 1], marker="X", ms=9, color="tab:red", mec="black", ls="none",
            label="goal")
    ax.set_aspect("equal")
    ax.set_xlim(x0 - 0.2, x1 + 0.2)
    ax.set_ylim(y0 - 0.2, y1 + 0.2)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{scn.name}: paths (arrows: camera heading)")
    ax.legend(loc="best", fontsize=8)
    save_figure(fig, path)
    return path


def _circle(centre_xy, radius_m: float):
    from matplotlib.patches import Circle

    return Circle(tuple(centre_xy), radius_m, fill=False, ls=":", color="0.3")


def plot_velocity(scn: Scenario, trajs: dict[str, Trajectory], path: Path) -> Path:
    """Each input axis over time, every planner, with the bounds dashed."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 7.0), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    labels = ("vx [m/s]", "vy [m/s]", "vz [m/s]", "yaw rate [rad/s]")
    for i, ax in enumerate(axes):
        bound = scn.input_bounds[i]
        for name, traj in trajs.items():
            ax.plot(traj.t[:-1], traj.input[:, i], color=planner_colour(name), lw=1.2, label=name)
        ax.axhline(bound, color="black", ls="--", lw=0.8)
        ax.axhline(-bound, color="black", ls="--", lw=0.8)
        ax.set_ylabel(labels[i])
    axes[0].legend(loc="upper right", fontsize=8, ncol=len(trajs))
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"{scn.name}: inputs against their bounds (dashed)")
    save_figure(fig, path)
    return path


def plot_margins(scn: Scenario, trajs: dict[str, Trajectory], path: Path) -> Path:
    """FoV, line-of-sight and collision margins over time (positive = violated)."""
    from matplotlib.figure import Figure

    shown = ("fov_h", "fov_v", "front", "occlusion", "collision")
    fig = Figure(figsize=(7.5, 8.0), layout="constrained")
    axes = fig.subplots(len(shown), 1, sharex=True)
    per_run = {name: step_margins(traj) for name, traj in trajs.items()}
    for ax, margin in zip(axes, shown):
        for name, traj in trajs.items():
            values = per_run[name][margin]
            values = np.where(np.isfinite(values), values, np.nan)
            ax.plot(traj.t, values, color=planner_colour(name), lw=1.2, label=name)
        ax.axhline(0.0, color="black", lw=0.8)
        ax.set_ylabel(f"{margin} [m]")
    axes[0].legend(loc="lower right", fontsize=8, ncol=len(trajs))
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"{scn.name}: constraint margins (> 0 violated)")
    save_figure(fig, path)
    return path


def plot_height(scn: Scenario, trajs: dict[str, Trajectory], path: Path) -> Path:
    """Top view of every path coloured by height (Fig. 12, left), one panel per planner."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.0 * len(trajs), 4.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(trajs), squeeze=False)[0])
    (x0, y0, z0), (x1, y1, z1) = scn.workspace.min, scn.workspace.max
    points = None
    for ax, (name, traj) in zip(axes, trajs.items()):
        _fill(ax, occluded_geometry(scn, scn.poi_ids), facecolor="tab:brown", alpha=0.25,
              edgecolor="none")
        _fill(ax, shapely.union_all(geometry.obstacle_polygons(scn.obstacles)),
              facecolor="0.55", edgecolor="0.2")
        points = ax.scatter(traj.state[:, 0], traj.state[:, 1], c=traj.state[:, 2], s=3,
                            cmap="viridis", vmin=z0, vmax=z1)
        for poi in scn.pois:
            ax.plot(*poi.position[:2], marker="*", ms=12, color="gold", mec="black", ls="none")
        ax.set_aspect("equal")
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_title(name)
    if points is not None:
        fig.colorbar(points, ax=list(axes), label="z [m]")
    save_figure(fig, path)
    return path


def run_planners(scn: Scenario, planners: Sequence[str]) -> tuple[dict[str, Trajectory],
                                                                  dict[str, Exception]]:
    """Simulate ``scn`` with each planner; refusals (``ValueError``) are collected, not raised."""
    trajs, refused = {}, {}
    for name in planners:
        try:
            trajs[name] = simulate(scn, planner=name)
        except ValueError as err:
            refused[name] = err
    return trajs, refused


def compare(scn: Scenario | str | os.PathLike, out_dir: str | os.PathLike,
            planners: Sequence[str] | None = None) -> int:
    """Run ``planners`` (default: every registered one) on a scenario and write to ``out_dir``.

    Returns 0: a planner that fails or refuses is a result of the comparison, not an error.
    """
    if not isinstance(scn, Scenario):
        scn = load_scenario(scn)
    run_comparison(scn, Path(out_dir), planners)
    return 0


def run_comparison(scn: Scenario, out: Path, planners: Sequence[str] | None = None
                   ) -> tuple[list[Row], dict[str, Trajectory]]:
    """What :func:`compare` writes, also returned: the rows and the trajectories by planner."""
    names = list(planners) if planners else list(CONTROLLERS)
    out.mkdir(parents=True, exist_ok=True)
    trajs, refused = run_planners(scn, names)
    rows = []
    for name in names:
        if name in refused:
            rows.append(_refused_row(name, refused[name]))
            continue
        file_name = f"trajectory_{name}.json"
        save_trajectory(trajs[name], out / file_name)
        rows.append(row_of(trajs[name], file_name))
    write_tables(scn.name, rows, out)
    write_figures(scn, trajs, out)
    return rows, trajs


def write_tables(scenario_name: str, rows: Sequence[Row], out: Path) -> tuple[Path, Path]:
    """``table.md`` and ``table.json`` in ``out``."""
    md = out / "table.md"
    write_atomic(md, table_markdown(scenario_name, rows))
    js = out / "table.json"
    write_atomic(js, json.dumps({"scenario": scenario_name, "tolerance": metrics.VIOLATION_TOL,
                                 "rows": [r.to_json() for r in rows]}, indent=2) + "\n")
    return md, js


def write_figures(scn: Scenario, trajs: dict[str, Trajectory], out: Path) -> list[Path]:
    """The figures of :data:`FIGURES` in ``out`` (nothing but the top view without runs)."""
    paths = [plot_top_view(scn, trajs, out / FIGURES[0])]
    if trajs:
        paths.append(plot_velocity(scn, trajs, out / FIGURES[1]))
        paths.append(plot_margins(scn, trajs, out / FIGURES[2]))
        paths.append(plot_height(scn, trajs, out / FIGURES[3]))
    return paths
