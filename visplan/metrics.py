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

CONSTRAINTS = ("fov_h", "fov_v", "front", "occlusion", "collision", "standoff", "workspace", "input")
"""Every constraint a run is judged by, in the order tables list them: ``run``'s metrics,
``compare``, sweeps and the playground's overlay and status all count these."""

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
        points = np.asarray(shapely.points(p_xy))
        dist = shapely.distance(points, union)
        # Only a position at no distance from the obstacles can lie inside one: the depth is
        # taken of those alone.
        depth = np.zeros(n)
        touching = np.flatnonzero(dist <= 0.0)
        inside = touching[shapely.contains(union, points[touching])]
        depth[inside] = shapely.distance(points[inside], union.boundary)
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


def broken_constraints(scn, y, poi_ids) -> list[tuple[str, float, str]]:
    """What a state ``[x, y, z, yaw]`` watching ``poi_ids`` breaks, object by object, worst
    first: ``(constraint, margin, phrase)`` where the phrase names the PoIs and obstacles by id
    with the margin, as ``"collision with obstacle 'crate' (0.36 m)"`` or ``"occlusion of PoI
    'tag0' by obstacle 'crate' (0.332 m)"``. The margins of :func:`trajectory_margins` taken per
    object (a union of overlapping obstacles can break by more than each one)."""
    y = np.asarray(y, dtype=float).reshape(4)
    p_xy = shapely.Point(y[:2])
    found: list[tuple[str, float, str]] = []
    footprints = list(zip((o.id for o in scn.obstacles), geometry.obstacle_polygons(scn.obstacles)))
    for obstacle_id, footprint in footprints:
        depth = footprint.boundary.distance(p_xy) if footprint.contains(p_xy) else 0.0
        margin = scn.vehicle_radius - footprint.distance(p_xy) + depth
        if margin > VIOLATION_TOL:
            found.append(("collision", margin, f"collision with obstacle {obstacle_id!r} ({margin:.3g} m)"))
    lo, hi = np.asarray(scn.workspace.min, dtype=float), np.asarray(scn.workspace.max, dtype=float)
    for axis, name in enumerate("xyz"):
        for margin, side in ((lo[axis] - y[axis], f"below the workspace's {name} = {lo[axis]:g} m"),
                             (y[axis] - hi[axis], f"above the workspace's {name} = {hi[axis]:g} m")):
            if margin > VIOLATION_TOL:
                found.append(("workspace", margin, f"workspace: {name} {side} ({margin:.3g} m)"))
    for poi in scn.pois:
        p_poi = np.asarray(poi.position, dtype=float)
        margin = scn.standoff - float(np.linalg.norm(y[:2] - p_poi[:2]))
        if margin > VIOLATION_TOL:
            found.append(("standoff", margin, f"standoff: within {scn.standoff:g} m of PoI {poi.id!r} ({margin:.3g} m)"))
        if poi.id not in poi_ids:
            continue
        fh, fv, front = (float(v) for v in fov_margins(p_poi, y, scn.camera.half_fov_h, scn.camera.half_fov_v))
        for name, margin, what in (("front", front, "behind the camera"), ("fov_h", fh, "out of the horizontal FoV"),
                                   ("fov_v", fv, "out of the vertical FoV")):
            if margin > VIOLATION_TOL:
                found.append((name, margin, f"{name}: PoI {poi.id!r} {what} ({margin:.3g} m)"))
        sight = shapely.LineString([y[:2], p_poi[:2]])
        for obstacle_id, footprint in footprints:
            inside_m = shapely.length(shapely.intersection(sight, footprint))
            margin = inside_m if inside_m > 0.0 else -sight.distance(footprint)
            if margin > VIOLATION_TOL:
                found.append(("occlusion", margin, f"occlusion of PoI {poi.id!r} by obstacle {obstacle_id!r} ({margin:.3g} m)"))
    return sorted(found, key=lambda item: -item[1])


def input_margins(scn, inputs: np.ndarray) -> np.ndarray:
    """Per-step ``max_i |w_i| - wbar_i`` over inputs ``(N, 4)``."""
    inputs = np.asarray(inputs, dtype=float).reshape(-1, 4)
    return np.max(np.abs(inputs) - np.asarray(scn.input_bounds, dtype=float), axis=1)


def step_margins(scn, states, inputs, active_pois, per_step=None) -> dict[str, np.ndarray]:
    """Per-step margins ``(N,)`` of every one of :data:`CONSTRAINTS` over a run of N states and
    its N - 1 inputs: the input of step k (the command flown from state k to state k + 1) is
    charged to state k, and the last state, which no command leaves, gets ``-inf``.
    ``per_step``: the run's :func:`trajectory_margins` when the caller has them already."""
    states = np.asarray(states, dtype=float).reshape(-1, 4)
    out = dict(trajectory_margins(scn, states, active_pois) if per_step is None else per_step)
    charged = np.full(len(states), -np.inf)
    inputs = np.asarray(inputs, dtype=float).reshape(-1, 4)[: len(states)]
    charged[: len(inputs)] = input_margins(scn, inputs)
    out["input"] = charged
    return out


def broken_steps(margins: dict[str, np.ndarray]) -> np.ndarray:
    """``(N,)`` whether step k breaks any constraint of ``margins`` (a margin above
    :data:`VIOLATION_TOL`), as counted by the trajectory metrics."""
    return np.any(np.stack([np.asarray(values, dtype=float) for values in margins.values()]) > VIOLATION_TOL, axis=0)


def worst_margins(margins: dict[str, np.ndarray]) -> dict[str, float | None]:
    """The largest finite margin of each constraint (``None`` where it never applied)."""
    return {name: _finite_max(values) for name, values in margins.items()}


def trajectory_metrics(scn, states, inputs, active_pois, update_times_s=(), per_step=None) -> dict:
    """The ``metrics`` block of a trajectory file: maxima of every margin and update timings
    (``per_step``: the run's :func:`trajectory_margins` when the caller has them already)."""
    maxima = worst_margins(step_margins(scn, states, inputs, active_pois, per_step))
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
