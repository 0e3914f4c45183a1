"""Constraint margins of states and trajectories (docs/formats.md), through the one camera model.

Every margin is signed in the constraint's own unit (m, or m/s and rad/s for inputs), positive
when violated: ``fov_h = |xc| - tan(ah) zc``, ``fov_v = |yc| - tan(av) zc``, ``front = -zc``,
``occlusion`` = minus the clearance of the line of sight from the obstacles (or the length of it
inside them), ``collision`` = vehicle radius minus the distance to the nearest obstacle,
``workspace`` = distance outside the box, ``standoff`` = stand-off radius minus the planar
distance to the PoI, ``input`` = ``max_i |w_i| - wbar_i``.
"""

from __future__ import annotations

import numpy as np
import shapely

from visplan import geometry
from visplan.camera import fov_margins

STATE_MARGINS = ("fov_h", "fov_v", "front", "occlusion", "collision", "workspace", "standoff")

VIOLATION_TOL = 1e-9
"""A margin above this is a violation ("zero violations" means every margin <= 1e-9)."""


def _obstacle_union(scn):
    polygons = geometry.obstacle_polygons(scn.obstacles)
    return shapely.union_all(polygons) if polygons else None


def trajectory_margins(scn, states: np.ndarray, active_pois) -> dict[str, np.ndarray]:
    """Per-step margins ``(N,)`` over a state sequence ``(N, 4)``; PoI margins are maxima over
    each step's watched PoIs (``active_pois[k]``: ids)."""
    states = np.asarray(states, dtype=float).reshape(-1, 4)
    n = len(states)
    out = {name: np.full(n, -np.inf) for name in STATE_MARGINS}
    union = _obstacle_union(scn)
    p_xy = states[:, :2]
    lo = np.asarray(scn.workspace.min, dtype=float)
    hi = np.asarray(scn.workspace.max, dtype=float)
    out["workspace"] = np.max(np.concatenate([lo - states[:, :3], states[:, :3] - hi], axis=1), axis=1)
    if union is not None:
        points = shapely.points(p_xy)
        dist = shapely.distance(points, union)
        inside = shapely.contains(union, points)
        depth = np.where(inside, shapely.distance(points, union.boundary), 0.0)
        out["collision"] = scn.vehicle_radius - dist + depth
    else:
        out["collision"] = np.full(n, -np.inf)
    for poi in scn.pois:
        p_poi = np.asarray(poi.position, dtype=float)
        # Every PoI's stand-off disc is kept clear, watched or not.
        out["standoff"] = np.maximum(out["standoff"], scn.standoff - np.linalg.norm(p_xy - p_poi[:2], axis=1))
        watched = np.array([poi.id in ids for ids in active_pois], dtype=bool)
        if not watched.any():
            continue
        fh, fv, front = fov_margins(p_poi, states, scn.camera.half_fov_h, scn.camera.half_fov_v)
        occlusion = np.full(n, -np.inf)
        if union is not None:
            # Lines of sight of the steps that watch this PoI alone (the others' are not kept);
            # only one at no distance from the obstacles can run inside them, so the
            # intersection, most of the cost, is taken of those alone.
            rows = np.flatnonzero(watched)
            coords = np.stack([p_xy[rows], np.broadcast_to(p_poi[:2], (len(rows), 2))], axis=1)
            lines = np.asarray(shapely.linestrings(coords))
            clearance = shapely.distance(lines, union)
            inside_len = np.zeros(len(rows))
            touching = clearance <= 0.0
            inside_len[touching] = shapely.length(shapely.intersection(lines[touching], union))
            occlusion[rows] = np.where(inside_len > 0.0, inside_len, -clearance)
        for name, value in (("fov_h", fh), ("fov_v", fv), ("front", front), ("occlusion", occlusion)):
            out[name] = np.where(watched, np.maximum(out[name], value), out[name])
    return out


def state_margins(scn, y, poi_ids) -> dict[str, float]:
    """Margins of one state ``[x, y, z, yaw]`` for the PoIs ``poi_ids``."""
    per_step = trajectory_margins(scn, np.asarray(y, dtype=float).reshape(1, 4), [list(poi_ids)])
    return {name: float(values[0]) for name, values in per_step.items()}


def violated(scn, y, poi_ids) -> dict[str, float]:
    """The constraints a state ``[x, y, z, yaw]`` breaks while watching ``poi_ids``:
    ``{name: margin}`` of the margins above :data:`VIOLATION_TOL`. The one test of
    admissibility that ``check``, ``run``, the planner's refusals and the playground share."""
    return {name: value for name, value in state_margins(scn, y, poi_ids).items() if value > VIOLATION_TOL}


def input_margins(scn, inputs: np.ndarray) -> np.ndarray:
    """Per-step ``max_i |w_i| - wbar_i`` over inputs ``(N, 4)``."""
    inputs = np.asarray(inputs, dtype=float).reshape(-1, 4)
    return np.max(np.abs(inputs) - np.asarray(scn.input_bounds, dtype=float), axis=1)


def trajectory_metrics(scn, states, inputs, active_pois, update_times_s=(), per_step=None) -> dict:
    """The ``metrics`` block of a trajectory file: maxima of every margin and update timings
    (``per_step``: the run's :func:`trajectory_margins` when the caller has them already)."""
    if per_step is None:
        per_step = trajectory_margins(scn, states, active_pois)
    maxima = {name: _finite_max(values) for name, values in per_step.items()}
    maxima["input"] = _finite_max(input_margins(scn, inputs)) if len(inputs) else None
    times_us = np.asarray(update_times_s, dtype=float) * 1e6
    timing = (
        {"median": float(np.median(times_us)), "p95": float(np.percentile(times_us, 95))}
        if len(times_us)
        else {"median": None, "p95": None}
    )
    return {"max_violation": maxima, "update_time_us": timing}


def _finite_max(values: np.ndarray) -> float | None:
    finite = np.asarray(values)[np.isfinite(values)]
    return float(finite.max()) if len(finite) else None
