"""An independent recomputation of every constraint of a run, for the tests.

It shares no code with ``visplan`` beyond the scenario loader: the camera frame, the
margins and the occluded region are rebuilt here from docs/method.md and docs/formats.md with numpy
and shapely, so that a planner bug cannot hide behind the same bug in its own metrics.

Margins are signed, in metres (``input`` in m/s or rad/s), positive = violated; "zero
violations" means every margin <= ``TOL``. Per step and per watched PoI, with
``d = p_poi - p`` in the camera frame (x right, y down, z forward):

- ``fov_h = |xc| - tan(ah) zc``, ``fov_v = |yc| - tan(av) zc``, ``front = -zc``;
- ``occlusion``: minus the clearance of the floor-plan segment p -> p_poi from the
  obstacles, or the length of it inside them (obstacles are prisms up to the ceiling);

and per step ``collision`` (vehicle radius minus the signed distance to the nearest
obstacle), ``standoff`` (stand-off radius minus the floor-plan distance to the nearest
PoI), ``workspace`` (how far outside the box), ``input`` (``max_i |w_i| - wbar_i``),
``dynamics`` (``|y[k+1] - (y[k] + w[k] dt)|``, yaw compared wrapped) and ``time``
(``|t[k] - t[0] - k dt|``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from visplan.scenario import Scenario, scenario_from_dict

TOL = 1e-9
"""Margins at or below this count as satisfied."""

POI_MARGINS = ("fov_h", "fov_v", "front", "occlusion")
STATE_MARGINS = ("collision", "standoff", "workspace")


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to (-pi, pi] [rad]."""
    w = np.mod(np.asarray(a, dtype=float) + math.pi, 2.0 * math.pi) - math.pi
    return np.where(w == -math.pi, math.pi, w)


def camera_coordinates(p_world_poi: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``(..., 3)`` camera-frame coordinates ``(xc right, yc down, zc forward)`` [m].

    ``p_world_poi`` (..., 3), ``y`` (..., 4) states ``[x, y, z, yaw]``; broadcasts.
    """
    d = np.asarray(p_world_poi, dtype=float) - np.asarray(y, dtype=float)[..., :3]
    yaw = np.asarray(y, dtype=float)[..., 3]
    c, s = np.cos(yaw), np.sin(yaw)
    zc = c * d[..., 0] + s * d[..., 1]
    xc = s * d[..., 0] - c * d[..., 1]
    yc = -d[..., 2]
    return np.stack([xc, yc, zc], axis=-1)


def obstacle_union(scn: Scenario) -> shapely.Geometry:
    """The floor-plan union of all obstacle polygons (empty when there are none)."""
    return shapely.union_all([shapely.Polygon(o.polygon) for o in scn.obstacles])


def _signed_distance(points_xy: np.ndarray, region: shapely.Geometry) -> np.ndarray:
    """Distance from each point to ``region``, negative by the depth inside it [m]."""
    if region.is_empty:
        return np.full(len(points_xy), np.inf)
    pts = shapely.points(points_xy)
    outside = shapely.distance(pts, region)
    depth = shapely.distance(pts, region.boundary)
    return np.where(shapely.contains(region, pts), -depth, outside)


def occlusion_margins(
    p_xy: np.ndarray, p_world_poi_xy: np.ndarray, blockers: shapely.Geometry
) -> np.ndarray:
    """Occlusion margin of the segments ``p_xy[k] -> p_world_poi_xy[k]`` ((K, 2) each).

    Length of the segment inside ``blockers`` when it meets them, minus its clearance
    from them otherwise [m]. Touching a blocker reads 0: on the boundary, not violated.
    """
    if blockers.is_empty:
        return np.full(len(p_xy), -np.inf)
    lines = shapely.linestrings(np.stack([p_xy, p_world_poi_xy], axis=1))
    inside = shapely.length(shapely.intersection(lines, blockers))
    clearance = shapely.distance(lines, blockers)
    return np.where(inside > 0.0, inside, -clearance)


def watched_mask(scn: Scenario, active_pois: Sequence[Sequence[str]]) -> np.ndarray:
    """``(K, P)`` booleans: step k watches PoI p (P in the scenario's PoI order)."""
    index = {poi_id: j for j, poi_id in enumerate(scn.poi_ids)}
    mask = np.zeros((len(active_pois), len(index)), dtype=bool)
    for k, ids in enumerate(active_pois):
        for poi_id in ids:
            mask[k, index[poi_id]] = True
    return mask


@dataclass(frozen=True)
class CheckResult:
    """Per-step margins of a run, recomputed; positive = violated."""

    margins: dict[str, np.ndarray]
    """Name -> (K,) margins per step (``input`` and ``dynamics``: per input / step)."""
    per_poi: dict[str, np.ndarray]
    """``fov_h``, ``fov_v``, ``front``, ``occlusion`` -> (K, P); -inf where not watched."""
    poi_ids: tuple[str, ...]

    @property
    def maxima(self) -> dict[str, float]:
        """Largest margin of each kind over the run (-inf when there is nothing to check)."""
        return {k: float(np.max(v)) if v.size else -math.inf for k, v in self.margins.items()}

    def violations(self, tol: float = TOL) -> dict[str, float]:
        """The kinds whose largest margin exceeds ``tol``, with that margin."""
        return {k: v for k, v in self.maxima.items() if v > tol}

    @property
    def ok(self) -> bool:
        """Zero violations: every margin <= ``TOL``."""
        return not self.violations()

    def first_violation(self, kind: str, tol: float = TOL) -> int | None:
        """Index of the first step whose ``kind`` margin exceeds ``tol``, or ``None``."""
        over = np.flatnonzero(self.margins[kind] > tol)
        return int(over[0]) if over.size else None


def check_states(
    scn: Scenario, states: np.ndarray, active_pois: Sequence[Sequence[str]], keep: tuple[float, float] = (0.0, 0.0)
) -> CheckResult:
    """Margins of the states ``(K, 4)`` watching ``active_pois[k]`` at step k.

    ``keep`` ``(m, rad)``: every constraint tightened by a tracking margin (what a planner
    keeping it claims): half-angles ``rad`` smaller, the vehicle radius and the stand-off ``m``
    larger, the box ``m`` smaller on every side, and line of sight clear from every point
    within ``m`` (``occlusion`` is then at least ``m`` minus the distance to the occluded
    region).
    """
    Y = np.atleast_2d(np.asarray(states, dtype=float))
    if Y.shape[1] != 4 or len(active_pois) != len(Y):
        raise ValueError(f"states {Y.shape} and {len(active_pois)} PoI lists do not match")
    keep_m, keep_rad = keep
    K = len(Y)
    P_world = np.array([p.position for p in scn.pois], dtype=float).reshape(-1, 3)
    mask = watched_mask(scn, active_pois)

    cam = camera_coordinates(P_world[None, :, :], Y[:, None, :])
    xc, yc, zc = cam[..., 0], cam[..., 1], cam[..., 2]
    per_poi = {
        "fov_h": np.abs(xc) - math.tan(scn.camera.half_fov_h - keep_rad) * zc,
        "fov_v": np.abs(yc) - math.tan(scn.camera.half_fov_v - keep_rad) * zc,
        "front": -zc,
    }
    blockers = obstacle_union(scn)
    occ = np.full((K, len(P_world)), -np.inf)
    for j in range(len(P_world)):
        rows = np.flatnonzero(mask[:, j])
        if rows.size:
            poi_xy = np.broadcast_to(P_world[j, :2], (rows.size, 2))
            occ[rows, j] = occlusion_margins(Y[rows, :2], poi_xy, blockers)
            hidden = occluded_region(scn, scn.pois[j].id) if keep_m > 0.0 else shapely.Polygon()
            if not hidden.is_empty:
                near_hidden = keep_m - shapely.distance(shapely.points(Y[rows, :2]), hidden)
                occ[rows, j] = np.maximum(occ[rows, j], near_hidden)
    per_poi["occlusion"] = occ
    per_poi = {k: np.where(mask, v, -np.inf) for k, v in per_poi.items()}

    margins = {k: v.max(axis=1, initial=-np.inf) for k, v in per_poi.items()}
    margins["collision"] = scn.vehicle_radius + keep_m - _signed_distance(Y[:, :2], blockers)
    if len(P_world):
        dist_xy = np.linalg.norm(Y[:, None, :2] - P_world[None, :, :2], axis=-1)
        margins["standoff"] = scn.standoff + keep_m - dist_xy.min(axis=1)
    else:
        margins["standoff"] = np.full(K, -np.inf)
    lo = np.asarray(scn.workspace.min) + keep_m
    hi = np.asarray(scn.workspace.max) - keep_m
    margins["workspace"] = np.maximum(lo - Y[:, :3], Y[:, :3] - hi).max(axis=1)
    return CheckResult(margins=margins, per_poi=per_poi, poi_ids=scn.poi_ids)


def check_trajectory(
    scn: Scenario,
    t: np.ndarray,
    states: np.ndarray,
    inputs: np.ndarray,
    active_pois: Sequence[Sequence[str]],
    dt: float,
) -> CheckResult:
    """Margins of a whole run: the states' constraints plus inputs, dynamics and time.

    ``states`` (K, 4) at ``t`` (K,); ``inputs`` (K, 4) or (K - 1, 4), ``inputs[k]``
    applied over ``[t[k], t[k] + dt)``.
    """
    result = check_states(scn, states, active_pois)
    Y = np.atleast_2d(np.asarray(states, dtype=float))
    W = np.asarray(inputs, dtype=float).reshape(-1, 4)
    T = np.asarray(t, dtype=float)
    if len(T) != len(Y) or len(W) not in (len(Y), len(Y) - 1):
        raise ValueError(f"t {T.shape}, states {Y.shape}, inputs {W.shape} do not match")
    margins = dict(result.margins)
    margins["input"] = (np.abs(W) - np.asarray(scn.input_bounds)).max(axis=1)
    n = len(Y) - 1
    predicted = Y[:n] + W[:n] * dt
    residual = np.abs(Y[1:] - predicted)
    residual[:, 3] = np.abs(wrap_angle(Y[1:, 3] - predicted[:, 3]))
    margins["dynamics"] = residual.max(axis=1) if n else np.zeros(0)
    margins["time"] = np.abs(T - T[0] - np.arange(len(T)) * dt) if len(T) else np.zeros(0)
    return CheckResult(margins=margins, per_poi=result.per_poi, poi_ids=result.poi_ids)


def check_trajectory_json(d: Mapping[str, Any]) -> CheckResult:
    """``check_trajectory`` of a parsed ``visplan-trajectory`` file."""
    if d.get("format") != "visplan-trajectory":
        raise ValueError(f"not a visplan trajectory: format {d.get('format')!r}")
    scn = scenario_from_dict(d["scenario"])
    return check_trajectory(
        scn,
        np.asarray(d["t"], dtype=float),
        np.asarray(d["state"], dtype=float),
        np.asarray(d["input"], dtype=float),
        d["active_pois"],
        float(d["dt"]),
    )


def _half_plane(a: np.ndarray, u: np.ndarray, n: np.ndarray, reach_m: float) -> shapely.Polygon:
    """The half-plane through ``a`` along unit ``u`` on the side of unit normal ``n``, cut
    to a square of side ``2 reach_m``."""
    return shapely.Polygon([a - reach_m * u, a + reach_m * u,
                            a + reach_m * (u + n), a + reach_m * (n - u)])


def _perp(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


def shadow(
    p_world_poi_xy: Sequence[float], polygon: Sequence[Sequence[float]], reach_m: float
) -> shapely.Geometry:
    """The floor-plan region the simple ``polygon`` hides from the point ``p_world_poi_xy``,
    within ``reach_m`` of it.

    A point is hidden when the segment to it crosses an edge, that is when it lies in the
    edge's cone seen from the PoI and beyond the edge's line: the union over the edges of
    those three half-planes' intersections, plus the polygon itself. Exact for non-convex
    polygons, and robust when the PoI lies on or near an edge's line (where a quadrilateral
    "pushed away" from the PoI would fold into a sliver).
    """
    q = np.asarray(p_world_poi_xy, dtype=float)
    V = np.asarray(polygon, dtype=float)
    pieces = [shapely.Polygon(V)]
    for i in range(len(V)):
        a, b = V[i], V[(i + 1) % len(V)]
        qa, qb, ab = a - q, b - q, b - a
        cross = qa[0] * qb[1] - qa[1] * qb[0]
        if abs(cross) <= 1e-12 * (np.dot(qa, qa) + np.dot(qb, qb)):
            continue  # the edge lies on a line through the PoI: it hides no area
        ua, ub, uab = (v / np.linalg.norm(v) for v in (qa, qb, ab))
        na = _perp(ua) * np.sign(np.dot(_perp(ua), qb))
        nb = _perp(ub) * np.sign(np.dot(_perp(ub), qa))
        n_behind = -_perp(uab) * np.sign(np.dot(_perp(uab), q - a))
        piece = shapely.intersection_all([
            _half_plane(q, ua, na, reach_m),
            _half_plane(q, ub, nb, reach_m),
            _half_plane(a, uab, n_behind, reach_m),
        ])
        pieces.append(piece)
    return shapely.union_all(pieces)


def occluded_region(scn: Scenario, poi_id: str) -> shapely.Geometry:
    """Floor-plan points of the workspace from which an obstacle hides PoI ``poi_id``."""
    q = scn.poi(poi_id).position[:2]
    ws = shapely.box(*scn.workspace.min_xy, *scn.workspace.max_xy)
    extent = np.asarray([v for o in scn.obstacles for v in o.polygon] or [q]) - q
    reach = 4.0 * (math.dist(scn.workspace.min_xy, scn.workspace.max_xy)
                   + float(np.abs(extent).sum(axis=1).max()))
    shadows = [shadow(q, o.polygon, reach) for o in scn.obstacles]
    return shapely.intersection(ws, shapely.union_all(shadows))


def comfort_margins(scn: Scenario, y: Sequence[float], poi_ids: Sequence[str]) -> dict[str, float]:
    """How comfortably state ``y`` is admissible for ``poi_ids`` (larger = safer).

    ``yaw_deg``: smallest angle between the yaw and an edge of a PoI's horizontal
    window; ``height_m``: smallest distance to the ends of the admissible height band (the
    vertical FoV band intersected with floor and ceiling); ``occluded_m``: distance to
    the nearest occluded region; ``poi_m``: floor-plan distance to the nearest watched
    PoI; ``obstacle_m``: clearance of the body (centre distance minus vehicle radius).
    """
    p = np.asarray(y[:3], dtype=float)
    yaw_deg, height_m, occluded_m, poi_m = math.inf, math.inf, math.inf, math.inf
    for poi_id in poi_ids:
        q = np.asarray(scn.poi(poi_id).position)
        bearing = math.atan2(q[1] - p[1], q[0] - p[0])
        off = abs(float(wrap_angle(y[3] - bearing)))
        yaw_deg = min(yaw_deg, math.degrees(scn.camera.half_fov_h - off))
        zc = float(camera_coordinates(q, np.asarray(y, dtype=float))[2])
        half_band = math.tan(scn.camera.half_fov_v) * zc
        lo = max(q[2] - half_band, scn.workspace.floor)
        hi = min(q[2] + half_band, scn.workspace.ceiling)
        height_m = min(height_m, p[2] - lo, hi - p[2])
        hidden = occluded_region(scn, poi_id)
        if not hidden.is_empty:
            occluded_m = min(occluded_m, hidden.distance(shapely.Point(p[:2])))
        poi_m = min(poi_m, math.dist(p[:2], q[:2]))
    obstacle_m = float(
        -scn.vehicle_radius + _signed_distance(p[None, :2], obstacle_union(scn))[0]
    )
    return {
        "yaw_deg": yaw_deg,
        "height_m": height_m,
        "occluded_m": occluded_m,
        "poi_m": poi_m,
        "obstacle_m": obstacle_m,
    }
