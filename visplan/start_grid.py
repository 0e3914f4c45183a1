"""Which starts reach the goal: the CVF from every pose of a grid (the paper's Fig. 13, over the
whole workspace).

Each grid position gets the pose a user would pick there: the yaw in the middle of the window
of the first segment's PoIs, the height in the middle of the band at that yaw. The pose is *not
admissible* when it breaks an exact constraint (:func:`visplan.metrics.violated`, the one
definition), else the planner flies from it and the outcome is *reached*, *not reached* or
*refused* with the refusal's reason. The exact admissible set is drawn beside it from a finer
grid of the same poses, and split into components by a flood fill of that grid, so the map
states how many admissible starts lie in the goal's component and how many of those are reached.

Units: metres and radians; frames: world x/y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from visplan import metrics
from visplan.atomic import save_figure
from visplan.fields import horizontal, vertical
from visplan.fields.cvf import PlanningError, SceneGeometry
from visplan.scenario import Scenario
from visplan.simulate import simulate

OUTCOMES = ("reached", "not reached", "refused: working set", "refused: not reachable", "refused: other", "not admissible")
"""The outcome classes of a grid start, in the order the map's legend lists them."""


@dataclass(frozen=True)
class GridStart:
    """One start of the grid and what the CVF made of it."""

    pose: tuple[float, float, float, float]
    outcome: str
    """One of :data:`OUTCOMES`."""
    detail: str = ""
    """The refusal or the violated constraints, where there is one."""
    in_goal_component: bool = False
    """Whether the position lies in the exact admissible set's component that holds the goal."""


def grid_pose(scn: Scenario, xy, poi_ids) -> tuple[float, float, float, float] | None:
    """The pose at a position: the yaw in the middle of the joint window of ``poi_ids``, the
    height in the middle of the band there (``None`` where the window is empty)."""
    pois = [scn.poi(pid).position for pid in poi_ids]
    x, y = float(xy[0]), float(xy[1])
    bearing = math.atan2(pois[0][1] - y, pois[0][0] - x)
    f_lo, f_hi, g_lo, g_hi = horizontal.yaw_window(x, y, bearing, [p[:2] for p in pois], scn.camera.half_fov_h)
    pairs = horizontal.vertical_pairs(pois, scn.camera.half_fov_v)
    f_lo, f_hi, _, _ = horizontal.joint_window(x, y, bearing, f_lo, f_hi, g_lo, g_hi, pairs)
    if f_hi <= f_lo:
        return None
    yaw = horizontal.wrap_angle(0.5 * (f_lo + f_hi))
    z_lo, z_hi, _, _ = vertical.height_band(x, y, yaw, pois, math.tan(scn.camera.half_fov_v), scn.workspace.floor, scn.workspace.ceiling)
    if z_hi <= z_lo:
        return None
    return (x, y, 0.5 * (z_lo + z_hi), yaw)


def _admissible_mask(scn: Scenario, xs: np.ndarray, ys: np.ndarray, poi_ids) -> np.ndarray:
    """Whether the grid pose at each (x, y) is admissible: a (len(xs), len(ys)) mask."""
    mask = np.zeros((len(xs), len(ys)), dtype=bool)
    poses, where = [], []
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            pose = grid_pose(scn, (x, y), poi_ids)
            if pose is not None:
                poses.append(pose)
                where.append((i, j))
    if poses:
        margins = metrics.trajectory_margins(scn, np.array(poses), [list(poi_ids)] * len(poses))
        worst = np.max(np.column_stack(list(margins.values())), axis=1)
        ok = worst <= metrics.VIOLATION_TOL
        for (i, j), good in zip(where, ok):
            mask[i, j] = good
    return mask


def flood_labels(mask: np.ndarray) -> np.ndarray:
    """4-connected component labels of a boolean grid (0 outside), by repeated propagation of
    the largest label among each cell's neighbours."""
    labels = np.where(mask, np.arange(1, mask.size + 1).reshape(mask.shape), 0)
    while True:
        grown = labels.copy()
        grown[1:, :] = np.maximum(grown[1:, :], labels[:-1, :])
        grown[:-1, :] = np.maximum(grown[:-1, :], labels[1:, :])
        grown[:, 1:] = np.maximum(grown[:, 1:], labels[:, :-1])
        grown[:, :-1] = np.maximum(grown[:, :-1], labels[:, 1:])
        grown = np.where(mask, grown, 0)
        if np.array_equal(grown, labels):
            return labels
        labels = grown


@dataclass(frozen=True)
class StartGrid:
    """The outcome of every grid start and the exact admissible set beside it."""

    scenario: Scenario
    starts: tuple[GridStart, ...]
    fine_xs: np.ndarray
    fine_ys: np.ndarray
    admissible: np.ndarray
    """The finer grid's admissible poses, ``(len(fine_xs), len(fine_ys))``."""
    goal_component: np.ndarray
    """The part of :attr:`admissible` connected to the goal."""

    def count(self, outcome: str, in_goal_component: bool | None = None) -> int:
        return sum(
            1 for s in self.starts if s.outcome == outcome and (in_goal_component is None or s.in_goal_component == in_goal_component)
        )


def start_grid(scn: Scenario, n_side: int = 21, fine_m: float = 0.02) -> StartGrid:
    """Fly the CVF from ``n_side`` x ``n_side`` starts over the workspace (inset half a cell)."""
    poi_ids = scn.segments()[0].pois
    lo, hi = np.asarray(scn.workspace.min_xy), np.asarray(scn.workspace.max_xy)
    step = (hi - lo) / n_side
    fine_xs = np.arange(lo[0] + fine_m / 2, hi[0], fine_m)
    fine_ys = np.arange(lo[1] + fine_m / 2, hi[1], fine_m)
    admissible = _admissible_mask(scn, fine_xs, fine_ys, poi_ids)
    labels = flood_labels(admissible)
    gi = min(int((scn.goal[0] - lo[0]) / fine_m), len(fine_xs) - 1)
    gj = min(int((scn.goal[1] - lo[1]) / fine_m), len(fine_ys) - 1)
    goal_label = labels[gi, gj]
    component = (labels == goal_label) & (goal_label > 0)
    scene = SceneGeometry(scn)
    starts = []
    for i in range(n_side):
        for j in range(n_side):
            xy = lo + (np.array([i, j]) + 0.5) * step
            fi = min(int((xy[0] - lo[0]) / fine_m), len(fine_xs) - 1)
            fj = min(int((xy[1] - lo[1]) / fine_m), len(fine_ys) - 1)
            starts.append(_fly_from(scn, scene, xy, poi_ids, bool(component[fi, fj])))
    return StartGrid(scn, tuple(starts), fine_xs, fine_ys, admissible, component)


def _fly_from(scn: Scenario, scene: SceneGeometry, xy, poi_ids, in_component: bool) -> GridStart:
    pose = grid_pose(scn, xy, poi_ids)
    if pose is None:
        return GridStart((float(xy[0]), float(xy[1]), math.nan, math.nan), "not admissible", "no yaw sees every PoI")
    bad = metrics.violated(scn, pose, poi_ids)
    if bad:
        return GridStart(pose, "not admissible", ", ".join(sorted(bad)))
    try:
        traj = simulate(replace(scn, start=pose), scene=scene)
    except PlanningError as err:
        if "working set" in err.message:
            kind = "refused: working set"
        elif "not reachable" in err.message:
            kind = "refused: not reachable"
        else:
            kind = "refused: other"
        return GridStart(pose, kind, str(err), in_component)
    broken = {k: v for k, v in traj.metrics["max_violation"].items() if v is not None and v > metrics.VIOLATION_TOL}
    outcome = "reached" if traj.reached and not broken else "not reached"
    return GridStart(pose, outcome, ", ".join(sorted(broken)), in_component)


COLOURS = {
    "reached": "#1a9850",
    "not reached": "#d73027",
    "refused: working set": "#fdae61",
    "refused: not reachable": "#4575b4",
    "refused: other": "#984ea3",
    "not admissible": "#bdbdbd",
}


def plot_start_grid(grid: StartGrid, path: str | Path) -> Path:
    """The map: the exact admissible set (white: the goal's component, buff: other components,
    grey: not admissible), obstacles, PoIs, the goal, and every grid start coloured by its
    outcome. Needs matplotlib (Agg, no window)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon as PatchPolygon

    scn = grid.scenario
    fig = Figure(figsize=(6.4, 6.4 * (scn.workspace.max[1] - scn.workspace.min[1]) / (scn.workspace.max[0] - scn.workspace.min[0]) + 0.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    shade = np.where(grid.goal_component, 2, np.where(grid.admissible, 1, 0)).T
    extent = (scn.workspace.min[0], scn.workspace.max[0], scn.workspace.min[1], scn.workspace.max[1])
    shades = ListedColormap(["#d9d9d9", "#fee0b6", "#ffffff"])
    ax.imshow(shade, origin="lower", extent=extent, cmap=shades, vmin=0, vmax=2, interpolation="nearest")
    for obstacle in scn.obstacles:
        ax.add_patch(PatchPolygon(np.asarray(obstacle.polygon), closed=True, color="#404040"))
    for poi in scn.pois:
        ax.plot(poi.position[0], poi.position[1], marker="*", color="black", markersize=12)
    for outcome in OUTCOMES:
        pts = np.array([s.pose[:2] for s in grid.starts if s.outcome == outcome]).reshape(-1, 2)
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 1], s=14, color=COLOURS[outcome], label=f"{outcome} ({len(pts)})", edgecolors="none")
    ax.plot(scn.goal[0], scn.goal[1], marker="X", color="black", markersize=11, label="goal")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{scn.name}: CVF from {len(grid.starts)} grid starts (white: admissible, goal's component)", fontsize=8)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    return path
