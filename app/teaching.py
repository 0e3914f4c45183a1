"""The teaching views of the timeline: what the planner sees and does at one step of a plan.

At the drone's state the core gives the yaw window (``Planner.window``), where the yaw sits in
it (``Planner.xi``), the barrier's parameters ``mu`` and ``chi``, the height band
(``visplan.fields.vertical.height_band``), the exact constraint margins (``Plan.margins``,
``visplan.camera.fov_margins`` per PoI) and how deep the state is inside the planner's working
set (``Planner.planner_margins``). From these this module builds, with no viser:

- the FoV wedge on the floor: the camera's horizontal field of view around the heading;
- the yaw window as an arc around the drone, coloured by what the barrier does there: green
  where it leaves the yaw alone (``mu <= xi <= 1 - mu``), orange where it pushes back
  (``chi < xi < mu``), red beyond its pole (``xi <= chi``), which the guard never lets the yaw
  cross;
- the vertical band at the drone's position: the heights at which every watched PoI is in the
  vertical field of view;
- a "why" line naming the constraint closest to active and what the field is doing about it.

Lengths in metres, angles in radians; points are world ``(x, y, z)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from visplan.camera import fov_margins
from visplan.fields.vertical import height_band

from .plan import Plan

#: Radius (m) of the yaw-window arc around the drone's floor point.
ARC_RADIUS_M = 0.6

#: The wedge reaches the nearest watched PoI, but no further than this (m).
WEDGE_MAX_M = 3.0

#: Height above the floor (m) of the floor drawings, above the region fills.
FLOOR_LIFT_M = 0.02

WINDOW_FREE_RGB = (40, 170, 80)
WINDOW_BARRIER_RGB = (240, 150, 20)
WINDOW_POLE_RGB = (220, 40, 40)
#: The camera's FoV on the floor.
WEDGE_RGB = (250, 200, 60)
BAND_RGB = (40, 170, 80)
HEADING_RGB = (20, 20, 20)

#: What each margin of ``Plan.margins`` is called in the "why" line.
CONSTRAINT_NAMES = {
    "fov_h": "horizontal field of view",
    "fov_v": "vertical field of view",
    "front": "PoI in front of the camera",
    "occlusion": "line of sight past the obstacles",
    "collision": "obstacle clearance",
    "workspace": "workspace walls",
    "standoff": "stand-off distance",
}

#: What each of ``Planner.planner_margins`` is called when the modulation acts on it.
WORKING_SET_NAMES = {
    "occlusion_set": "the shadow and obstacle edges",
    "standoff_disc": "a stand-off disc",
    "walls": "a wall",
}

INPUT_NAMES = ("vx", "vy", "vz", "yaw rate")


@dataclass(frozen=True)
class Teaching:
    """The teaching layer at one step.

    ``wedge`` (K, 3): a triangle fan on the floor, its first point the drone's floor point;
    ``arc`` (M, 2, 3) segments with ``arc_colors`` (M, 2, 3) uint8 (per end, as viser takes
    them); ``band`` (P, 2, 3) segments with ``band_colors``; ``why`` the sentence for the panel.
    """

    wedge: np.ndarray
    arc: np.ndarray
    arc_colors: np.ndarray
    band: np.ndarray
    band_colors: np.ndarray
    why: str


def _arc_points(centre_xy, z_m: float, yaw_from: float, yaw_to: float, radius_m: float, step_rad: float = 0.04):
    n = max(2, int(math.ceil(abs(yaw_to - yaw_from) / step_rad)) + 1)
    yaws = np.linspace(yaw_from, yaw_to, n)
    return np.column_stack(
        [centre_xy[0] + radius_m * np.cos(yaws), centre_xy[1] + radius_m * np.sin(yaws), np.full(n, z_m)]
    )


def _polyline(points: np.ndarray) -> np.ndarray:
    return np.stack([points[:-1], points[1:]], axis=1)


def window_bands(f_lo: float, f_hi: float, mu: float, chi: float) -> list[tuple[float, float, tuple[int, int, int]]]:
    """The yaw window ``[f_lo, f_hi]`` split by what the barrier does: ``(from, to, rgb)``."""
    width = f_hi - f_lo
    if width <= 0.0:
        return []
    cuts = [
        (0.0, chi, WINDOW_POLE_RGB),
        (chi, mu, WINDOW_BARRIER_RGB),
        (mu, 1.0 - mu, WINDOW_FREE_RGB),
        (1.0 - mu, 1.0 - chi, WINDOW_BARRIER_RGB),
        (1.0 - chi, 1.0, WINDOW_POLE_RGB),
    ]
    return [(f_lo + a * width, f_lo + b * width, rgb) for a, b, rgb in cuts if b > a]


def _closest_constraint(plan: Plan, k: int, y: np.ndarray, poi_ids) -> tuple[str, float]:
    """The exact constraint with the least to spare at step ``k``: (its name, spare in m)."""
    scn = plan.scenario
    best_name, best_spare = "", math.inf
    per_poi = ("fov_h", "fov_v", "front")
    for poi_id in poi_ids:
        p_poi = np.asarray(scn.poi(poi_id).position, dtype=float)
        values = fov_margins(p_poi, y, scn.camera.half_fov_h, scn.camera.half_fov_v)
        for name, value in zip(per_poi, values):
            if -float(value) < best_spare:
                best_name, best_spare = f"{CONSTRAINT_NAMES[name]} of {poi_id}", -float(value)
    for name, values in plan.margins.items():
        if name in per_poi or name not in CONSTRAINT_NAMES or k >= len(values):
            continue
        value = float(values[k])
        if math.isfinite(value) and -value < best_spare:
            best_name, best_spare = CONSTRAINT_NAMES[name], -value
    return best_name, best_spare


def why_line(plan: Plan, k: int) -> str:
    """What holds the drone at step ``k``: the constraint closest to active, then what the
    field does now (the yaw barrier, the modulation near an edge, an input at its bound)."""
    y = plan.state[k]
    segment = plan.segment_at(k)
    planner = plan.planners[segment]
    params = plan.scenario.planner
    name, spare = _closest_constraint(plan, k, y, plan.active[k])
    if not name:
        return "Why: no watched PoI at this step."
    state = "violated by" if spare < 0.0 else "with"
    amount = f"{abs(spare):.3f} m" + ("" if spare < 0.0 else " to spare")
    parts = [f"Why: closest to active is the {name}, {state} {amount}."]
    xi = planner.xi(y)
    mu, chi = float(params.mu), float(params.chi)
    if math.isfinite(xi) and (xi < mu or xi > 1.0 - mu):
        edge = min(xi, 1.0 - xi)
        parts.append(f"The yaw barrier pushes the heading back (xi {edge:.3f} from an edge; acts below mu {mu:g}, pole at chi {chi:g}).")
    working = planner.planner_margins(y)
    near = min(working, key=working.__getitem__)
    if working[near] < float(params.modulation_range):
        parts.append(f"The modulation steers along {WORKING_SET_NAMES.get(near, near)} ({working[near]:.3f} m away).")
    if k < len(plan.input):
        ratios = np.abs(plan.input[k]) / np.asarray(plan.scenario.input_bounds, dtype=float)
        axis = int(np.argmax(ratios))
        if ratios[axis] >= 1.0 - 1e-6:
            parts.append(f"The {INPUT_NAMES[axis]} bound limits the speed.")
    return " ".join(parts)


def teaching_view(plan: Plan, k: int) -> Teaching:
    """The teaching layer of ``plan`` at step ``k`` (see the module docstring)."""
    scn = plan.scenario
    y = plan.state[k]
    x_m, y_m, z_m, psi = (float(v) for v in y)
    segment = plan.segment_at(k)
    planner = plan.planners[segment]
    z_floor = float(scn.workspace.min[2]) + FLOOR_LIFT_M
    centre = (x_m, y_m)

    watched = [np.asarray(scn.poi(poi_id).position[:2], dtype=float) for poi_id in plan.active[k]]
    reach = min([float(np.hypot(*(p - np.array(centre)))) for p in watched] or [WEDGE_MAX_M])
    reach = min(max(reach, ARC_RADIUS_M), WEDGE_MAX_M)
    half = float(scn.camera.half_fov_h)
    rim = _arc_points(centre, z_floor, psi - half, psi + half, reach)
    wedge = np.vstack([[x_m, y_m, z_floor], rim])

    f_lo, f_hi, _, _ = planner.window(x_m, y_m, psi)
    arcs, colours = [], []
    for a, b, rgb in window_bands(f_lo, f_hi, float(scn.planner.mu), float(scn.planner.chi)):
        seg = _polyline(_arc_points(centre, z_floor + 0.005, a, b, ARC_RADIUS_M))
        arcs.append(seg)
        colours.append(np.tile(np.array(rgb, dtype=np.uint8), (len(seg), 2, 1)))
    tip = np.array([[x_m, y_m, z_floor + 0.006], [x_m + 1.15 * ARC_RADIUS_M * math.cos(psi), y_m + 1.15 * ARC_RADIUS_M * math.sin(psi), z_floor + 0.006]])
    arcs.append(tip[None])
    colours.append(np.array([[HEADING_RGB, HEADING_RGB]], dtype=np.uint8))

    z_lo, z_hi, _, _ = height_band(
        x_m, y_m, psi, planner.pois_xyz, planner.tan_v, float(scn.workspace.min[2]), float(scn.workspace.max[2])
    )
    tick = 0.08
    band = []
    if z_hi > z_lo:
        band.append([[x_m, y_m, z_lo], [x_m, y_m, z_hi]])
        for z in (z_lo, z_hi):
            band.append([[x_m - tick, y_m, z], [x_m + tick, y_m, z]])
    band_arr = np.asarray(band, dtype=float).reshape(-1, 2, 3)
    band_colors = np.tile(np.array(BAND_RGB, dtype=np.uint8), (len(band_arr), 2, 1))
    return Teaching(
        wedge=wedge,
        arc=np.concatenate(arcs, axis=0),
        arc_colors=np.concatenate(colours, axis=0),
        band=band_arr,
        band_colors=band_colors,
        why=why_line(plan, k),
    )
