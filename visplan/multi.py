"""Several PoIs: the yaws that see them all, and the virtual obstacles where there are none.

docs/method.md, "Several PoIs" (the paper's Extension section, Remarks 1 and 2). At a planar position
``p`` the robot sees every PoI ``q_i`` for some yaw ``psi`` and height ``z`` exactly when ``psi``
lies in the intersection of

* the horizontal windows ``[beta_i - ah, beta_i + ah]``, ``beta_i`` the bearing from ``p`` to
  ``q_i`` (:func:`visplan.fields.horizontal.yaw_window_batch`);
* for every pair of PoIs at different heights, the yaws whose height bands meet,
  ``2 |m_ij - p| cos(psi - gamma_ij) >= D_ij`` with ``D_ij = |z_i - z_j| / tan(av)``, ``m_ij`` the
  pair's floor-plan midpoint and ``gamma_ij`` the bearing to it (the bands
  ``z_i -/+ tan(av) zc_i`` meet iff ``zc_i + zc_j >= D_ij``, and ``zc_i + zc_j = 2 (m_ij - p) . u``);
* for every PoI, the yaws whose band meets ``[z_floor, z_ceiling]``: ``tan(av) zc_i`` at least the
  PoI's height outside that range (never binding for a PoI inside the workspace).

Each of these is an arc no longer than a half-turn, and the horizontal window is shorter than a
half-turn (``ah < 90 deg``), so the intersection is one interval or empty.

Where it is empty lie the *virtual obstacles*, built as shapely geometry (floor-plan metres):

* ``horizontal``: the window alone is empty: the union over pairs of the points that see the pair
  under more than ``2 ah`` (:func:`pair_region`), plus the PoIs' convex hull (three or more). O(n^2).
* ``vertical``: a pair's heights alone conflict for every yaw: the discs ``|p - m_ij| < D_ij / 2``.
* ``joint``: every test alone passes but not all together. It has no closed form; it is the zero
  level set of the interval's width, contoured by marching squares on a grid whose edge crossings
  are found by bisection on the exact test, so that the boundary is exact on grid lines. Only a
  box around the ellipses where a pair's test can cut into the window needs the grid.

Circles become polygons circumscribed about them, with a radial excess below ``tol_m``: the
polygons contain the exact sets, so a keep-out built from them is conservative.

Occlusion and the stand-off discs are not part of these sets: the occlusion-free set of several
PoIs is the intersection of their :func:`visplan.geometry.occlusion_free_region`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import cast

import numpy as np
import shapely
from shapely.geometry import MultiLineString, Polygon, box

from visplan.errors import VisplanError
from visplan.fields.horizontal import wrap_angle_batch, yaw_window_batch
from visplan.scenario import Camera, Workspace

_CHUNK_POINTS = 1 << 16
"""Grid points evaluated per batch, so that the (points, pairs) arrays stay a few megabytes."""
_BISECTIONS = 14
"""Halvings of a grid edge when locating a crossing: 1 cm / 2^14 is below a micrometre."""
_SLIVER_M = 1e-3
"""Where the analytic parts' boundary turns inward, the contour's chords cut across the corner and
leave slivers outside them; ``joint`` drops parts narrower than this [m] (``union`` keeps them)."""
_NEAR_POI_M = 1e-12
"""Closer to a PoI than this the bearing is undefined; such a point counts as infeasible."""


def _circle(centre_xy, radius_m: float, tol_m: float) -> Polygon:
    """A regular polygon circumscribed about the circle, its vertices at most ``tol_m`` outside."""
    # A circumscribed n-gon reaches radius / cos(pi / n) at its vertices.
    n = max(16, math.ceil(math.pi / math.acos(radius_m / (radius_m + tol_m))))
    angles = np.arange(n) * (2.0 * math.pi / n)
    vertex_radius = radius_m / math.cos(math.pi / n)
    ring = np.asarray(centre_xy, dtype=float) + vertex_radius * np.stack(
        [np.cos(angles), np.sin(angles)], axis=-1
    )
    return Polygon(ring)


def pair_region(q_i_xy, q_j_xy, half_fov_h: float, tol_m: float = 1e-4) -> Polygon:
    """The floor-plan points that see the PoIs ``q_i``, ``q_j`` (``(2,)`` m) under more than ``2 ah``.

    From those no yaw holds both in a horizontal FoV of half-angle ``half_fov_h`` (rad, in
    ``(0, pi/2)``). With ``c = |q_i - q_j|`` and ``theta = 2 ah``, the inscribed-angle circles
    through both PoIs have radius ``c / (2 sin theta)`` and centres ``m +/- n R |cos theta|``.
    Below ``theta = 90 deg`` the region is the union of their discs (each disc's far cap sees the
    segment under more than ``theta``, its near cap under more than ``pi - theta``); above, the
    near caps alone see it under more than ``theta``: the intersection, a lens. At exactly
    ``90 deg`` both circles are the Thales disc on the segment. Boundary within ``tol_m`` outside
    the exact one. Empty for coincident PoIs.
    """
    q_i = np.asarray(q_i_xy, dtype=float)[:2]
    q_j = np.asarray(q_j_xy, dtype=float)[:2]
    if not 0.0 < half_fov_h < 0.5 * math.pi:
        raise VisplanError(f"half_fov_h must lie in (0, pi/2) rad, got {half_fov_h}")
    chord = q_j - q_i
    c = float(np.hypot(*chord))
    if c == 0.0:
        return Polygon()
    theta = 2.0 * half_fov_h
    radius = c / (2.0 * math.sin(theta))
    mid = 0.5 * (q_i + q_j)
    offset = radius * abs(math.cos(theta))
    if offset <= 1e-12 * radius:
        return _circle(mid, radius, tol_m)
    normal = np.array([-chord[1], chord[0]]) / c
    discs = [_circle(mid + s * offset * normal, radius, tol_m) for s in (1.0, -1.0)]
    if theta < 0.5 * math.pi:
        return cast(Polygon, discs[0].union(discs[1]))
    return cast(Polygon, discs[0].intersection(discs[1]))


def horizontal_virtual_obstacle(pois_xy, half_fov_h: float, tol_m: float = 1e-4):
    """Where no yaw holds every PoI (``(n, >=2)`` m, only x, y used) in the horizontal FoV.

    The union of :func:`pair_region` over the ``n (n - 1) / 2`` pairs and, for three or more PoIs
    not on a line, their convex hull (inside it the bearings surround the robot). Outside the
    hull the bearings' span is their largest pairwise angle, so the pairs cover the rest. A
    shapely (multi)polygon, empty for fewer than two PoIs.
    """
    q = np.asarray(pois_xy, dtype=float).reshape(len(pois_xy), -1)[:, :2]
    pieces = [
        pair_region(q[i], q[j], half_fov_h, tol_m)
        for i in range(len(q))
        for j in range(i + 1, len(q))
    ]
    if len(q) >= 3:
        hull = shapely.MultiPoint([tuple(v) for v in q]).convex_hull
        if isinstance(hull, Polygon):
            pieces.append(hull)
    return shapely.union_all(pieces) if pieces else Polygon()


def _pairs(pois_xyz: np.ndarray, tan_v: float):
    """Pairs at different heights: indices ``(P,)``, ``(P,)``, midpoints ``(P, 2)``, ``D_ij (P,)``."""
    i, j = np.triu_indices(len(pois_xyz), 1)
    conflict = np.abs(pois_xyz[i, 2] - pois_xyz[j, 2]) / tan_v
    keep = conflict > 0.0
    i, j = i[keep], j[keep]
    mid = 0.5 * (pois_xyz[i, :2] + pois_xyz[j, :2])
    return i, j, mid, conflict[keep]


def vertical_conflict_discs(pois_xyz, half_fov_v: float) -> list[tuple[tuple[float, float], float]]:
    """``[(centre_xy, radius_m), ...]``: per pair at different heights, the disc ``|p - m_ij| <
    D_ij / 2`` (``D_ij = |z_i - z_j| / tan(av)``) where their height bands meet for no yaw.

    ``pois_xyz``: ``(n, 3)`` m. Pairs at equal heights have none.
    """
    q = np.asarray(pois_xyz, dtype=float).reshape(-1, 3)
    _, _, mid, conflict = _pairs(q, math.tan(half_fov_v))
    return [((float(m[0]), float(m[1])), float(0.5 * d)) for m, d in zip(mid, conflict, strict=True)]


def _arc_half_width(ratio: np.ndarray) -> np.ndarray:
    """Half-width of ``{psi : cos(psi - centre) >= ratio}`` [rad], continued below zero.

    ``acos(ratio)`` for ``ratio <= 1``; beyond, ``-acosh(ratio)``, so that the interval's width
    stays continuous (its sign is exact) and can be contoured across the conflict discs.
    """
    with np.errstate(invalid="ignore"):
        return np.where(ratio <= 1.0, np.arccos(np.clip(ratio, -1.0, 1.0)), -np.arccosh(np.maximum(ratio, 1.0)))


def _intersect_arcs(lo, hi, centre, arc_centre, half_width):
    """``[lo, hi]`` (N,) intersected with the arcs ``arc_centre +/- half_width`` (N, K) [rad].

    An arc of half-width <= pi/2 meets a window shorter than pi in at most one interval: that of
    the copy of its centre nearest the window's ``centre`` (N,).
    """
    unwrapped = centre[:, None] + wrap_angle_batch(arc_centre - centre[:, None])
    return (
        np.maximum(lo, np.max(unwrapped - half_width, axis=1)),
        np.minimum(hi, np.min(unwrapped + half_width, axis=1)),
    )


@dataclass(frozen=True)
class _YawSet:
    """The exact admissible yaw interval and the slacks of its separate tests, per point."""

    psi_lo: np.ndarray
    """(N,) lower end [rad], in (-pi, pi] where finite."""
    psi_hi: np.ndarray
    """(N,) upper end [rad]; the set is empty where ``psi_hi < psi_lo``."""
    window_m: np.ndarray
    """(N,) width of the horizontal window alone times the nearest PoI's distance (about metres
    of sideways motion); negative where the window is empty."""
    disc_m: np.ndarray
    """(N,) least ``|p - m_ij| - D_ij / 2`` over the pairs [m]; negative inside a conflict disc."""


def _yaw_set(p_xy, pois_xyz, half_fov_h, half_fov_v, z_floor, z_ceiling) -> _YawSet:
    """The admissible yaws at the positions ``p_xy`` (N, 2) [m] for the PoIs ``pois_xyz`` (n, 3)."""
    p = np.asarray(p_xy, dtype=float).reshape(-1, 2)
    q = np.asarray(pois_xyz, dtype=float).reshape(-1, 3)
    n_points = len(p)
    if len(q) == 0:
        full = np.full(n_points, math.pi)
        return _YawSet(-full, full, np.full(n_points, np.inf), np.full(n_points, np.inf))
    tan_v = math.tan(half_fov_v)
    rel = q[None, :, :2] - p[:, None, :]
    dist = np.hypot(rel[..., 0], rel[..., 1])
    bearing = np.arctan2(rel[..., 1], rel[..., 0])
    # The window is unwrapped around the first PoI's bearing: exact whenever it is non-empty.
    Y = np.concatenate([p, np.zeros((n_points, 1)), bearing[:, :1]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        f_lo, f_hi, _, _ = yaw_window_batch(Y, q[:, :2], half_fov_h)
    centre = 0.5 * (f_lo + f_hi)
    lo, hi = f_lo, f_hi

    _, _, mid, conflict = _pairs(q, tan_v)
    disc_m = np.full(n_points, np.inf)
    if len(conflict):
        to_mid = mid[None, :, :] - p[:, None, :]
        rho = np.hypot(to_mid[..., 0], to_mid[..., 1])
        with np.errstate(divide="ignore"):
            ratio = conflict[None, :] / (2.0 * rho)
        lo, hi = _intersect_arcs(lo, hi, centre, np.arctan2(to_mid[..., 1], to_mid[..., 0]), _arc_half_width(ratio))
        disc_m = np.min(rho - 0.5 * conflict[None, :], axis=1)

    # Forward distance each PoI needs for its band to meet the floor-to-ceiling range.
    outside_m = np.maximum(q[:, 2] - z_ceiling, z_floor - q[:, 2]) / tan_v
    binding = outside_m > 0.0
    if np.any(binding):
        with np.errstate(divide="ignore"):
            ratio = outside_m[None, binding] / dist[:, binding]
        lo, hi = _intersect_arcs(lo, hi, centre, bearing[:, binding], _arc_half_width(ratio))

    at_poi = np.any(dist < _NEAR_POI_M, axis=1)
    window_m = np.where(at_poi, -np.inf, (f_hi - f_lo) * np.min(dist, axis=1))
    lo = np.where(at_poi, np.inf, lo)
    hi = np.where(at_poi, -np.inf, hi)
    shift = np.where(np.isfinite(lo), wrap_angle_batch(np.where(np.isfinite(lo), lo, 0.0)) - lo, 0.0)
    return _YawSet(lo + shift, hi + shift, window_m, disc_m)


def admissible_yaw_intervals(
    p_xy, pois_xyz, half_fov_h: float, half_fov_v: float, z_floor: float, z_ceiling: float
) -> tuple[np.ndarray, np.ndarray]:
    """The exact set of yaws at which some height in ``[z_floor, z_ceiling]`` sees every PoI.

    ``p_xy``: ``(N, 2)`` floor-plan positions [m]; ``pois_xyz``: ``(n, 3)`` [m]; half-angles [rad].
    Returns ``(psi_lo, psi_hi)``, each ``(N,)`` [rad]: the set is the one interval
    ``[psi_lo, psi_hi]`` (``psi_lo`` in (-pi, pi], ``psi_hi`` possibly beyond pi), empty where
    ``psi_hi < psi_lo``. With no PoIs every yaw: ``(-pi, pi)``. A point on a PoI counts as empty.
    """
    yaw = _yaw_set(p_xy, pois_xyz, half_fov_h, half_fov_v, z_floor, z_ceiling)
    return yaw.psi_lo, yaw.psi_hi


def _bisect(inside_xy: np.ndarray, outside_xy: np.ndarray, is_inside) -> np.ndarray:
    """Points where segments ``(M, 2) -> (M, 2)`` leave the set ``is_inside((M, 2)) -> (M,)``."""
    a, b = inside_xy.copy(), outside_xy.copy()
    for _ in range(_BISECTIONS):
        mid = 0.5 * (a + b)
        hit = is_inside(mid)
        a = np.where(hit[:, None], mid, a)
        b = np.where(hit[:, None], b, mid)
    return 0.5 * (a + b)


def contour_region(is_inside, lo_xy, hi_xy, grid_m: float):
    """The set ``{p : is_inside(p)}`` inside the box ``lo_xy``-``hi_xy`` [m] as shapely geometry.

    ``is_inside``: ``(M, 2) -> (M,)`` bool, the exact membership test. Marching squares on a grid of
    spacing about ``grid_m``: each grid edge whose ends differ is cut where bisection on
    ``is_inside`` finds the crossing; a saddle cell is resolved by its centre. The cut segments and
    the box's outline are noded and polygonised, and each face is kept if its interior point is
    inside. Features thinner than a grid cell that no grid edge crosses are missed.
    """
    x0, y0 = (float(v) for v in lo_xy)
    x1, y1 = (float(v) for v in hi_xy)
    nx = max(1, math.ceil((x1 - x0) / grid_m))
    ny = max(1, math.ceil((y1 - y0) / grid_m))
    xs = np.linspace(x0, x1, nx + 1)
    ys = np.linspace(y0, y1, ny + 1)
    nodes = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    inside = np.concatenate(
        [is_inside(nodes[k : k + _CHUNK_POINTS]) for k in range(0, len(nodes), _CHUNK_POINTS)]
    ).reshape(ny + 1, nx + 1)
    if not inside.any():
        return Polygon()
    outline = box(x0, y0, x1, y1)
    if inside.all():
        return outline
    grid = nodes.reshape(ny + 1, nx + 1, 2)

    def crossings(cut: np.ndarray, start: np.ndarray, end: np.ndarray, start_inside: np.ndarray):
        # Crossing point per cut edge; NaN elsewhere. Edges are given by their end nodes.
        points = np.full(cut.shape + (2,), np.nan)
        s, e, s_in = start[cut], end[cut], start_inside[cut]
        points[cut] = _bisect(np.where(s_in[:, None], s, e), np.where(s_in[:, None], e, s), is_inside)
        return points

    h_cut = inside[:, :-1] != inside[:, 1:]
    v_cut = inside[:-1, :] != inside[1:, :]
    h_pts = crossings(h_cut, grid[:, :-1], grid[:, 1:], inside[:, :-1])
    v_pts = crossings(v_cut, grid[:-1, :], grid[1:, :], inside[:-1, :])
    # Per cell (row r, column c) its edges in the order bottom, right, top, left.
    edge_cut = np.stack([h_cut[:-1], v_cut[:, 1:], h_cut[1:], v_cut[:, :-1]], axis=-1)
    edge_pts = np.stack([h_pts[:-1], v_pts[:, 1:], h_pts[1:], v_pts[:, :-1]], axis=-2)
    n_cut = edge_cut.sum(axis=-1)
    segments = []
    rows, cols = np.nonzero(n_cut == 2)
    if len(rows):
        which = np.nonzero(edge_cut[rows, cols])[1].reshape(-1, 2)
        ends = edge_pts[rows[:, None], cols[:, None], which]
        segments.append(ends)
    rows, cols = np.nonzero(n_cut == 4)
    if len(rows):
        centres = 0.5 * (grid[rows, cols] + grid[rows + 1, cols + 1])
        joined = is_inside(centres) == inside[rows, cols]
        # Joined through the centre, the corners (r, c) and (r+1, c+1) stay connected and the
        # other two are cut off: bottom-right and top-left; otherwise left-bottom and right-top.
        first = np.where(joined[:, None], [0, 1], [3, 0])
        second = np.where(joined[:, None], [2, 3], [1, 2])
        cell_pts = edge_pts[rows, cols]
        take = np.arange(len(rows))[:, None]
        segments.append(cell_pts[take, first])
        segments.append(cell_pts[take, second])
    lines = [tuple(map(tuple, s)) for s in np.concatenate(segments)]
    linework = shapely.node(MultiLineString([*lines, list(outline.exterior.coords)]))
    faces = np.asarray(shapely.get_parts(shapely.polygonize(shapely.get_parts(linework))))
    if len(faces) == 0:
        return Polygon()
    probes = shapely.get_coordinates(shapely.point_on_surface(faces))
    kept = faces[is_inside(probes)]
    return shapely.union_all(kept) if len(kept) else Polygon()


def _without_slivers(region, width_m: float):
    """``region`` without the parts narrower than ``width_m`` everywhere."""
    parts = [p for p in shapely.get_parts(region) if not p.buffer(-0.5 * width_m).is_empty]
    return shapely.union_all(parts) if parts else Polygon()


@dataclass(frozen=True)
class VirtualObstacles:
    """Where no yaw and height sees every PoI of a set: floor-plan shapely geometry [m], clipped
    to the workspace. ``union`` is what a planner keeps out of and what the playground draws."""

    horizontal: shapely.Geometry
    """The horizontal window alone is empty (pair regions and convex hull, analytic)."""
    vertical: shapely.Geometry
    """A pair's height bands alone never meet (the conflict discs, analytic)."""
    joint: shapely.Geometry
    """The rest of the infeasible set: each test alone passes, not all together (contoured)."""
    union: shapely.Geometry
    """All of them: the whole infeasible set."""
    build_time_s: float
    """Wall time taken to build all of this [s]."""
    grid_m: float
    """Grid spacing of the contour of ``joint`` [m]."""


def _joint_domain(q, half_fov_h, half_fov_v, floor_m, ceiling_m, lo_xy, hi_xy, margin_m):
    """``(lo_xy, hi_xy)`` of a box that holds the joint part of the PoIs ``q`` (n, 3), or ``None``.

    Inside the horizontal window every ``zc_i >= r_i cos(ah)``, so a pair's test cuts into it only
    where ``r_i + r_j < D_ij / cos(ah)``: inside an ellipse with foci at the two PoIs (none when
    that is shorter than their distance). Elsewhere the window is the whole test and its empty
    part is the analytic horizontal one. A PoI outside the height range has a test of its own
    everywhere: then the whole workspace.
    """
    if np.any((q[:, 2] < floor_m) | (q[:, 2] > ceiling_m)):
        return lo_xy, hi_xy
    i, j, mid, conflict = _pairs(q, math.tan(half_fov_v))
    major_m = conflict / math.cos(half_fov_h)
    binding = major_m > np.linalg.norm(q[i, :2] - q[j, :2], axis=1)
    if not np.any(binding):
        return None
    semi_m = 0.5 * major_m[binding, None] + margin_m
    lo = np.maximum(np.min(mid[binding] - semi_m, axis=0), lo_xy)
    hi = np.minimum(np.max(mid[binding] + semi_m, axis=0), hi_xy)
    return (tuple(lo), tuple(hi)) if np.all(lo < hi) else None


def _analytic_parts(q: np.ndarray, half_fov_h: float, half_fov_v: float, room, tol_m: float):
    """``(horizontal, vertical)`` of the PoIs ``q`` (n, 3), clipped to the ``room`` polygon."""
    horizontal = shapely.intersection(horizontal_virtual_obstacle(q[:, :2], half_fov_h, tol_m), room)
    discs = [_circle(c, r, tol_m) for c, r in vertical_conflict_discs(q, half_fov_v)]
    vertical = shapely.intersection(shapely.union_all(discs), room) if discs else Polygon()
    return horizontal, vertical


def virtual_obstacles(
    pois_xyz, half_fov_h: float, half_fov_v: float, workspace, grid_m: float = 0.01, tol_m: float = 1e-4
) -> VirtualObstacles:
    """The virtual obstacles of the PoIs ``pois_xyz`` (``(n, 3)`` m) inside ``workspace`` (a
    scenario ``Workspace``: its floor plan clips them, its floor and ceiling bound the heights).

    ``grid_m``: spacing of the grid the joint part is contoured on; ``tol_m``: how far the
    polygons of circles may lie outside them. The joint part is contoured with a slack that lets
    it reach a few grid cells into the horizontal and vertical parts, so that the union has no
    seams; ``joint`` is then that set minus the other two.
    """
    tic = time.perf_counter()
    q = np.asarray(pois_xyz, dtype=float).reshape(-1, 3)
    lo_xy, hi_xy = workspace.min[:2], workspace.max[:2]
    floor_m, ceiling_m = workspace.min[2], workspace.max[2]
    horizontal, vertical = _analytic_parts(q, half_fov_h, half_fov_v, box(*lo_xy, *hi_xy), tol_m)
    # Reaching three cells into the analytic parts keeps the contour's corners, where its zero
    # curve meets their boundaries, inside them: only its exact crossings stay visible.
    overlap_m = 3.0 * grid_m

    def in_joint(p: np.ndarray) -> np.ndarray:
        yaw = _yaw_set(p, q, half_fov_h, half_fov_v, floor_m, ceiling_m)
        return (yaw.psi_hi < yaw.psi_lo) & (yaw.window_m > -overlap_m) & (yaw.disc_m > -overlap_m)

    domain = _joint_domain(q, half_fov_h, half_fov_v, floor_m, ceiling_m, lo_xy, hi_xy, overlap_m + grid_m)
    reach = contour_region(in_joint, *domain, grid_m) if domain is not None else Polygon()
    analytic = shapely.union_all([horizontal, vertical])
    union = shapely.union_all([analytic, reach])
    joint = _without_slivers(shapely.difference(reach, analytic), _SLIVER_M)
    return VirtualObstacles(
        horizontal=horizontal,
        vertical=vertical,
        joint=joint,
        union=union,
        build_time_s=time.perf_counter() - tic,
        grid_m=float(grid_m),
    )


def bench_table(ns=(1, 2, 4, 8), seed: int = 0, repeats: int = 3) -> list[dict]:
    """Build times of the virtual obstacles for ``n`` PoIs (Remark 2's O(n^2)), one row per n.

    The PoIs are seeded random points in a 4 x 4 x 2 m room with the AI-deck's half-angles.
    Per row: ``n_pois``, ``pairs``, ``analytic_ms`` (pair regions, hull and discs: the O(n^2)
    part), ``total_ms`` (with the contoured joint part, whose grid evaluation is O(n^2) per point
    too and whose grid grows with the pairs' ellipses), both the best of ``repeats``, and
    ``union_area_m2``.
    """
    camera = Camera.ai_deck()
    workspace = Workspace((-2.0, -2.0, 0.0), (2.0, 2.0, 2.0))
    room = box(*workspace.min[:2], *workspace.max[:2])
    rng = np.random.default_rng(seed)
    rows = []
    for n in ns:
        q = np.column_stack([rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(0.3, 1.7, n)])
        analytic_s = math.inf
        total_s = math.inf
        for _ in range(repeats):
            tic = time.perf_counter()
            _analytic_parts(q, camera.half_fov_h, camera.half_fov_v, room, 1e-4)
            analytic_s = min(analytic_s, time.perf_counter() - tic)
            vo = virtual_obstacles(q, camera.half_fov_h, camera.half_fov_v, workspace)
            total_s = min(total_s, vo.build_time_s)
        rows.append(
            {
                "n_pois": int(n),
                "pairs": int(n * (n - 1) // 2),
                "analytic_ms": 1e3 * analytic_s,
                "total_ms": 1e3 * total_s,
                "union_area_m2": float(shapely.area(vo.union)),
            }
        )
    return rows
