"""Planar geometry of occlusion (eqs. 20-21): obstacle prisms, shadows, occlusion-free regions.

Obstacles are vertical prisms the robot can neither fly over nor see through (the paper's 2-D
projection), so occlusion is decided in the floor plane. Two sets are built here:

* the **exact** occlusion-free region ``S`` of a PoI: the workspace rectangle minus every
  obstacle and its shadow. A shadow is the union of one quadrilateral per edge that faces the
  PoI (the edge and its two ends pushed away from the PoI), which is exact for any simple polygon,
  convex or not. ``S`` is star-shaped with the PoI in its kernel; :class:`RadialFunction` gives
  its boundary distance along every ray from the PoI, exactly, and serves membership tests.
* the **modulation set**: a smaller star-shaped set whose obstacles are grown with round corners and
  whose shadow edges are turned outward by a small angle, so that the PoI lies strictly inside its
  kernel and the distance to its boundary varies continuously (docs/method.md, "Occlusion").
  :class:`BoundaryFeatures` answers nearest-boundary queries on it in metres.

Units: metres and radians; frames: world x/y.
"""

from __future__ import annotations

import bisect
import math
from typing import TYPE_CHECKING, NamedTuple, cast

import numpy as np
import shapely
from shapely.geometry import GeometryCollection, MultiPolygon, Polygon, box

if TYPE_CHECKING:
    from visplan.scenario import Scenario


def obstacle_polygon(vertices_world_xy) -> Polygon:
    """A counter-clockwise shapely polygon of an obstacle's footprint."""
    return shapely.geometry.polygon.orient(Polygon(vertices_world_xy), sign=1.0)


def obstacle_polygons(obstacles) -> list[Polygon]:
    """Footprints of scenario obstacles (anything with a ``polygon`` attribute)."""
    return [obstacle_polygon(o.polygon) for o in obstacles]


def _far_distance(ws_min_xy, ws_max_xy) -> float:
    """A length past which every shadow leaves the workspace, from anywhere inside it."""
    return 4.0 * math.hypot(ws_max_xy[0] - ws_min_xy[0], ws_max_xy[1] - ws_min_xy[1]) + 10.0


def _rotate(u: tuple[float, float], angle_rad: float) -> tuple[float, float]:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return c * u[0] - s * u[1], s * u[0] + c * u[1]


def shadow_pieces(
    p_world_poi_xy, polygon: Polygon, far_m: float, turn_rad: float = 0.0
) -> list[Polygon]:
    """The polygon and one quadrilateral per edge that faces the viewpoint; their union is
    the set the polygon hides from it.

    Every ring counts (holes too), so the polygon may be a blocked region with free pockets.
    ``turn_rad`` > 0 turns each pushed-away side outward by that angle (away from the edge's
    angular interior as seen from the viewpoint): the modulation set's widened shadows.
    """
    q = np.asarray(p_world_poi_xy, dtype=float)
    polygon = shapely.geometry.polygon.orient(polygon, sign=1.0)
    pieces = [polygon]
    if polygon.exterior.distance(shapely.Point(q)) <= 1e-12:
        pieces.append(_inward_wedge(q, np.asarray(polygon.exterior.coords)[:-1], far_m))
    qx, qy = float(q[0]), float(q[1])
    # Oriented rings (exterior counter-clockwise, holes clockwise) keep the blocked side on the
    # left of every edge; an edge faces the viewpoint when the viewpoint is on its right.
    facing = []
    for ring in [polygon.exterior, *polygon.interiors]:
        coords = np.asarray(ring.coords)
        facing += _facing_edges(q, coords[:-1], coords[1:])
    for row in facing:
        ax, ay, bx, by, uax, uay, ubx, uby, cos_a, cos_b, to_a, to_b = row
        # A side turned by more than its angle to the edge's own line would swing round to
        # the viewpoint's side of the edge (a viewpoint just beside a long edge sees it under
        # nearly 180 degrees): each side turns by at most half that angle.
        turn_a = min(turn_rad, 0.5 * math.acos(min(1.0, max(-1.0, cos_a))))
        turn_b = min(turn_rad, 0.5 * math.acos(min(1.0, max(-1.0, cos_b))))
        # Seen from the viewpoint a facing edge runs clockwise (a is the angularly larger
        # end), so turning outward means +turn at a and -turn at b.
        ubx_far, uby_far = _rotate((ubx, uby), -turn_b)
        uax_far, uay_far = _rotate((uax, uay), turn_a)
        # The far side follows an arc about the viewpoint: a straight chord between the two
        # far corners would cut into the shadow of an edge seen under a wide angle.
        t_b = math.atan2(uby_far, ubx_far)
        sweep = (math.atan2(uay_far, uax_far) - t_b) % (2.0 * math.pi)
        reach = far_m + max(to_a, to_b)
        steps = int(math.ceil(sweep / (math.pi / 8.0)))
        arc = [(qx + reach * math.cos(t_b + sweep * k / steps), qy + reach * math.sin(t_b + sweep * k / steps)) for k in range(1, steps)]
        piece = Polygon([(ax, ay), (bx, by), (bx + far_m * ubx_far, by + far_m * uby_far), *arc,
                         (ax + far_m * uax_far, ay + far_m * uay_far)])
        pieces.append(piece if piece.is_valid and piece.area > 0.0 else piece.buffer(0))
    return pieces


def _facing_edges(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> list[list[float]]:
    """Per edge ``a -> b`` (``(N, 2)`` each) that faces the viewpoint ``q`` and
    does not touch it: ``[ax, ay, bx, by, ua (2), ub (2), cos_a, cos_b, |a - q|, |b - q|]``, the
    unit directions from ``q`` to its ends and the cosines of their angles to the edge's line.

    Lengths and products go through ``np.vecdot``, which rounds as the one-vector dot of
    ``np.linalg.norm`` does: the pieces come out bit for bit as when built edge by edge."""
    edge = b - a
    to_a = np.sqrt(np.vecdot(a - q, a - q))
    to_b = np.sqrt(np.vecdot(b - q, b - q))
    length = np.sqrt(np.vecdot(edge, edge))
    facing = np.vecdot(q - a, np.stack([edge[:, 1], -edge[:, 0]], axis=1))
    keep = (np.minimum(to_a, to_b) > 1e-12) & (facing > 1e-12 * (length + 1.0))
    a, b, edge, to_a, to_b, length = a[keep], b[keep], edge[keep], to_a[keep], to_b[keep], length[keep]
    ua = (a - q) / to_a[:, None]
    ub = (b - q) / to_b[:, None]
    along = edge / length[:, None]
    return np.column_stack([a, b, ua, ub, np.vecdot(-ua, along), np.vecdot(ub, along), to_a, to_b]).tolist()


def _inward_wedge(q: np.ndarray, ring: np.ndarray, far_m: float) -> Polygon:
    """For a PoI on a polygon's boundary: the cone of directions that enter the polygon at once.

    Every ray into it is blocked right away, so the whole cone is occluded: the half-plane behind
    a face the PoI sits on, or the interior angle's wedge at a vertex it sits on.
    """
    n = len(ring)
    for i in range(n):
        a, b = ring[i], ring[(i + 1) % n]
        if np.linalg.norm(a - q) <= 1e-12:
            # At a vertex of a counter-clockwise ring the interior runs counter-clockwise from
            # the next vertex's direction to the previous one's.
            u_from = ring[(i + 1) % n] - q
            u_to = ring[i - 1] - q
            break
        e = b - a
        cross = e[0] * (q - a)[1] - e[1] * (q - a)[0]
        t = np.dot(q - a, e) / np.dot(e, e)
        if abs(cross) <= 1e-12 * np.linalg.norm(e) and 0.0 < t < 1.0:
            u_from, u_to = e, -e
            break
    else:
        return Polygon()
    start = math.atan2(u_from[1], u_from[0])
    sweep = (math.atan2(u_to[1], u_to[0]) - start) % (2.0 * math.pi)
    steps = max(2, int(math.ceil(sweep / (math.pi / 4.0))) + 1)
    fan = [q + far_m * np.array([math.cos(start + sweep * k / (steps - 1)), math.sin(start + sweep * k / (steps - 1))]) for k in range(steps)]
    return Polygon([q, *fan])


def occlusion_free_region(p_world_poi_xy, obstacles, workspace) -> Polygon:
    """Exact occlusion-free region ``S`` (eq. 21) of a PoI: star-shaped, PoI in its kernel.

    ``obstacles``: scenario obstacles or shapely polygons; ``workspace``: a scenario
    ``Workspace`` (its x/y extent is used). Computed by an angular sweep: between two
    consecutive directions of obstacle or workspace vertices seen from the PoI, the first edge a
    ray meets does not change, so the region there is the triangle between the PoI and that
    edge's line; the corners are exact line intersections. Overlapping obstacles are merged
    first, so that no two edges cross.
    """
    polygons = [o if isinstance(o, Polygon) else obstacle_polygon(o.polygon) for o in obstacles]
    lo, hi = workspace.min[:2], workspace.max[:2]
    q = np.asarray(p_world_poi_xy, dtype=float)
    if len(polygons) > 1:
        tree = shapely.STRtree(polygons)
        pairs = tree.query(polygons, predicate="intersects")
        if np.any(pairs[0] != pairs[1]):
            polygons = _polygons_of(shapely.union_all(polygons))
    rings = [np.asarray(ring.coords) for p in polygons for ring in [p.exterior, *p.interiors]]
    rings.append(np.array([lo, (hi[0], lo[1]), hi, (lo[0], hi[1]), lo], dtype=float))
    edges = np.concatenate([np.stack([r[:-1], r[1:]], axis=1) for r in rings])
    rel = edges - q
    angles = np.unique(np.arctan2(rel[:, 0, 1], rel[:, 0, 0]))
    angles = np.concatenate([angles, [angles[0] + 2.0 * math.pi]])
    keep = np.diff(angles) > 1e-14
    t0, t1 = angles[:-1][keep], angles[1:][keep]
    mid = 0.5 * (t0 + t1)
    first = _first_edges(mid, rel)
    blocked = _rays_into_obstacles(q, mid, polygons)
    a = rel[first, 0]
    e = rel[first, 1] - a
    starts = _line_hits(t0, a, e)
    ends = _line_hits(t1, a, e)
    starts[blocked] = 0.0
    ends[blocked] = 0.0
    corners = np.empty((2 * len(mid), 2))
    corners[0::2] = starts
    corners[1::2] = ends
    step = np.linalg.norm(np.diff(corners, axis=0, append=corners[:1]), axis=1)
    corners = corners[step > 1e-12] + q
    return Polygon(corners)


PAIR_BUDGET = 1 << 20
"""Most (ray or cell, edge) pairs evaluated at once: about 8 MB a temporary array, whatever the
number of edges (a 2,000-vertex scene with a matrix of every pair would take gigabytes)."""

_SPAN_SLACK_RAD = 1e-7
"""How far past an edge's angular span a ray still counts as a candidate for it: far above the
rounding of ``atan2``, so that every ray the exact test says hits the edge is tried."""


def _first_edges(theta: np.ndarray, rel_edges: np.ndarray, budget: int = PAIR_BUDGET) -> np.ndarray:
    """For rays from the origin at ascending angles ``theta`` (less than a turn apart), the index
    of the edge each meets first (0 where none is met).

    Only the rays inside an edge's angular span (seen from the origin, plus a little slack) are
    tried against it, with the exact test, at most ``budget`` pairs at a time: the work follows
    the number of edges a ray crosses, not rays x edges. Equally near edges go to the lowest
    index, as ``argmin`` over every edge would.
    """
    best = np.zeros(len(theta), dtype=int)
    if not len(theta) or not len(rel_edges):
        return best
    best_s = np.full(len(theta), np.inf)
    a, b = rel_edges[:, 0], rel_edges[:, 1]
    sweep = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    lo = np.arctan2(a[:, 1], a[:, 0]) + np.minimum(sweep, 0.0) - _SPAN_SLACK_RAD
    lo = theta[0] + np.mod(lo - theta[0], 2.0 * math.pi)
    hi = lo + np.abs(sweep) + 2.0 * _SPAN_SLACK_RAD
    first = np.searchsorted(theta, lo, side="left")
    count = np.searchsorted(theta, hi, side="right") - first
    wrapped = np.searchsorted(theta, hi - 2.0 * math.pi, side="right")  # rays [0, wrapped) past a turn
    pairs = np.cumsum(count + wrapped)
    group_start = 0
    while group_start < len(rel_edges):
        done = pairs[group_start - 1] if group_start else 0
        group_end = max(group_start + 1, int(np.searchsorted(pairs, done + budget, side="right")))
        edges = np.arange(group_start, min(group_end, len(rel_edges)))
        starts = np.concatenate([first[edges], np.zeros(len(edges), dtype=int)])
        lengths = np.concatenate([count[edges], wrapped[edges]])
        owner = np.concatenate([edges, edges])
        offsets = np.cumsum(lengths) - lengths
        ray = np.arange(lengths.sum()) - np.repeat(offsets - starts, lengths)
        edge = np.repeat(owner, lengths)
        s = _ray_edge_hits(theta[ray], rel_edges[edge])
        order = np.lexsort((edge, s, ray))
        ray, edge, s = ray[order], edge[order], s[order]
        lead = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1]]) if len(ray) else np.zeros(0, dtype=int)
        better = s[lead] < best_s[ray[lead]]
        best_s[ray[lead[better]]] = s[lead[better]]
        best[ray[lead[better]]] = edge[lead[better]]
        group_start = group_end
    return best


def _ray_edge_hits(theta: np.ndarray, rel_edges: np.ndarray) -> np.ndarray:
    """Distance along each ray at ``theta`` to the edge paired with it, ``inf`` for a miss."""
    ux, uy = np.cos(theta), np.sin(theta)
    a = rel_edges[:, 0]
    e = rel_edges[:, 1] - a
    denom = ux * e[:, 1] - uy * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (a[:, 0] * e[:, 1] - a[:, 1] * e[:, 0]) / denom
        t = (a[:, 0] * uy - a[:, 1] * ux) / denom
    hit = (denom != 0.0) & (s > 0.0) & (t >= 0.0) & (t <= 1.0)
    return np.where(hit, s, np.inf)


def _line_hits(theta: np.ndarray, a: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Points where rays from the origin at ``theta`` meet the lines through ``a`` along ``e``."""
    u = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    denom = u[:, 0] * e[:, 1] - u[:, 1] * e[:, 0]
    s = (a[:, 0] * e[:, 1] - a[:, 1] * e[:, 0]) / np.where(denom == 0.0, 1.0, denom)
    return s[:, None] * u


def _rays_into_obstacles(q: np.ndarray, theta: np.ndarray, polygons) -> np.ndarray:
    """Rays that enter an obstacle at once: only a PoI on an obstacle's boundary has them."""
    blocked = np.zeros(len(theta), dtype=bool)
    point = shapely.Point(q)
    for polygon in polygons:
        if polygon.exterior.distance(point) <= 1e-12:
            probe = q + 1e-7 * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
            blocked |= shapely.contains(polygon, shapely.points(probe))
    return blocked


def occluded_region(p_world_poi_xy, obstacles, workspace):
    """The workspace rectangle minus the occlusion-free region (obstacles included)."""
    rect = box(*workspace.min[:2], *workspace.max[:2])
    return rect.difference(occlusion_free_region(p_world_poi_xy, obstacles, workspace))


def _piece_with_point(region, p_xy) -> Polygon:
    """The polygon of a (multi)polygon that holds or touches a point; ``S`` is connected."""
    if isinstance(region, Polygon):
        return region
    point = shapely.Point(p_xy)
    parts = list(region.geoms) if isinstance(region, MultiPolygon) else []
    if not parts:
        return Polygon()
    return min(parts, key=lambda part: part.distance(point))


class RadialFunction:
    """Distance from a PoI to the boundary of its star-shaped region along each ray, exactly.

    Built from the region's boundary vertices sorted by angle around the PoI; a query finds the
    boundary edge a ray crosses by bisection and intersects the ray with it: O(log n).
    Directions the region does not reach (behind a face the PoI sits on) have radius 0.
    Edge coordinates are relative to the PoI.
    """

    def __init__(self, p_world_poi_xy, region: Polygon):
        self.q = (float(p_world_poi_xy[0]), float(p_world_poi_xy[1]))
        if region.is_empty:
            coords = np.zeros((0, 2))
        else:
            coords = np.asarray(shapely.geometry.polygon.orient(region, 1.0).exterior.coords)[:-1]
        rel = coords - np.array(self.q)
        rel = rel[np.hypot(rel[:, 0], rel[:, 1]) > 1e-12]
        spans = []
        n = len(rel)
        for i in range(n):
            a = rel[i]
            b = rel[(i + 1) % n]
            sweep = math.atan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])
            if sweep > 1e-15:
                spans.append((math.atan2(a[1], a[0]), sweep, a, b))
        # Each edge is stored twice, shifted by -2 pi, so a query in (-pi, pi] finds an edge that
        # starts before -pi as well as one that starts in [-pi, pi).
        rows = []
        for t0, sweep, a, b in spans:
            for shift in (-2.0 * math.pi, 0.0):
                rows.append((t0 + shift, t0 + shift + sweep, a[0], a[1], b[0], b[1]))
        rows.sort(key=lambda row: row[0])
        table = np.array(rows, dtype=float).reshape(-1, 6)
        self._starts = table[:, 0].tolist()
        self._rows = [tuple(row) for row in table.tolist()]
        # What bounds the set of positions the ray test accepts (``r < radius``): the edges the
        # rays meet, and where the radius jumps between two of them (a wall or an edge the PoI
        # sits on, an edge along a ray), a piece of the region's own boundary. Spans that overlap
        # (a region not star-shaped about the PoI) would jump elsewhere: no distance is known then.
        ring = np.vstack([coords, coords[:1]]) if len(coords) else coords
        ring_edges = np.column_stack([ring[:-1], ring[1:]]) if len(ring) > 1 else np.zeros((0, 4))
        span_edges = np.array([(*a, *b) for _, _, a, b in spans], dtype=float).reshape(-1, 4) + np.tile(self.q, 2)
        segments = np.vstack([ring_edges, span_edges])
        self._boundary_columns = _segment_columns(segments) if len(segments) else None
        ordered = sorted((t0, sweep) for t0, sweep, _, _ in spans)
        self._star = all(
            nxt[0] + (2.0 * math.pi if k + 1 == len(ordered) else 0.0) >= t0 + sweep - 1e-9
            for k, ((t0, sweep), nxt) in enumerate(zip(ordered, ordered[1:] + ordered[:1]))
        )

    @property
    def table(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """What the C kernel packs: the rows ``(start, end, ax, ay, bx, by)`` sorted by start,
        the boundary segments ``(ax, ay, ex, ey)`` that bound the ray test, and whether the
        region is star-shaped about the PoI (else :meth:`boundary_distance` is 0)."""
        rows = np.array(self._rows, dtype=float).reshape(-1, 6)
        columns = self._boundary_columns
        segments = np.column_stack(columns[:4]) if columns is not None else np.zeros((0, 4))
        return rows, segments, self._star

    def edge(self, theta_rad: float) -> tuple[float, float, float, float] | None:
        """The boundary edge ``(ax, ay, bx, by)`` (relative to the PoI) that the ray crosses."""
        theta = math.atan2(math.sin(theta_rad), math.cos(theta_rad))
        i = bisect.bisect_right(self._starts, theta) - 1
        for j in (i, i - 1):
            if j >= 0:
                start, end, ax, ay, bx, by = self._rows[j]
                if start - 1e-12 <= theta <= end + 1e-12:
                    return ax, ay, bx, by
        return None

    def radius(self, theta_rad: float) -> float:
        """Boundary distance (m) along the ray at world angle ``theta_rad`` from the PoI."""
        edge = self.edge(theta_rad)
        return 0.0 if edge is None else _ray_hit(theta_rad, *edge)

    def boundary_distance(self, x: float, y: float) -> float:
        """A lower bound [m] on how far inside the region a point the ray test accepts lies:
        the distance from (x, y) to the nearest edge a ray meets or piece of the region's
        boundary (0 where it is not known).

        Why it bounds the ray test: the accepted positions form a set whose boundary lies on
        those segments, so a point within this distance of an accepted point, the straight way
        there touching none of them, is accepted too; and its ray meets its edge at least this
        far beyond it, ``radius - r >= boundary_distance`` (the guard's bound relies on both)."""
        if self._boundary_columns is None or not self._star:
            return 0.0
        return float(_point_segment_distance(x, y, self._boundary_columns).min())

    def contains(self, p_world_xy, margin_m: float = 0.0) -> bool:
        """Whether a point lies in the region, at least ``margin_m`` inside along its ray."""
        dx = p_world_xy[0] - self.q[0]
        dy = p_world_xy[1] - self.q[1]
        r = math.hypot(dx, dy)
        if r == 0.0:
            return True
        return r <= self.radius(math.atan2(dy, dx)) - margin_m


def _ray_hit(theta: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance along the unit ray at ``theta`` from the origin to the line through a and b."""
    ux, uy = math.cos(theta), math.sin(theta)
    ex, ey = bx - ax, by - ay
    denom = ux * ey - uy * ex
    if denom == 0.0:
        return math.hypot(ax, ay)
    return (ax * ey - ay * ex) / denom


class NearestBoundary(NamedTuple):
    """Signed distance (m, positive on the free side) and the outward unit normal there (a
    named tuple: the field builds one per query, a few per control step)."""

    distance_m: float
    normal_out: tuple[float, float]


class BoundaryFeatures:
    """Exact nearest-boundary queries on a union of polygons (the region the robot keeps out of).

    Every boundary segment is kept with the direction of the excluded side; a uniform grid of
    buckets lists, per cell, the few segments that can be the nearest one within ``range_m``
    for some point of the cell, so a query looks at a handful of segments. Beyond ``range_m`` a
    query reports nothing (``None``; ``range_m`` in the batch form).
    """

    def __init__(self, excluded, ws_min_xy, ws_max_xy, range_m: float, cell_m: float = 0.1):
        rows = []
        for polygon in _polygons_of(excluded):
            rings = [(polygon.exterior, True)] + [(hole, False) for hole in polygon.interiors]
            for ring, is_exterior in rings:
                coords = np.asarray(ring.coords)[:-1]
                keep = np.linalg.norm(coords - np.roll(coords, -1, axis=0), axis=1) > 1e-12
                coords = coords[keep]
                if len(coords) < 3:
                    continue
                # The excluded side lies left of a counter-clockwise exterior and of a clockwise
                # hole; ``sign`` flips the left normal for the other two cases.
                sign = 1.0 if ring.is_ccw == is_exterior else -1.0
                a = coords
                b = np.roll(coords, -1, axis=0)
                e = b - a
                n = sign * np.stack([-e[:, 1], e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
                # Pseudo-normals at the vertices (sum of the two edges' normals) decide the side
                # of a point whose nearest boundary point is a vertex, even at a sharp spike.
                at_a = n + np.roll(n, 1, axis=0)
                at_a /= np.maximum(np.linalg.norm(at_a, axis=1), 1e-300)[:, None]
                at_b = np.roll(at_a, -1, axis=0)
                rows.append(np.column_stack([a, b, n, at_a, at_b]))
        self.range_m = float(range_m)
        segments = np.concatenate(rows) if rows else np.zeros((0, 10))
        # Only segments that can be within range of the workspace matter.
        reach = box(ws_min_xy[0], ws_min_xy[1], ws_max_xy[0], ws_max_xy[1]).buffer(self.range_m + cell_m, join_style="mitre")
        lines = shapely.linestrings(segments[:, :4].reshape(-1, 2, 2))
        self.segments = segments[shapely.intersects(reach, lines)] if len(segments) else segments
        lo = np.asarray(ws_min_xy, dtype=float) - cell_m
        hi = np.asarray(ws_max_xy, dtype=float) + cell_m
        self._origin = lo
        self._cell_m = cell_m
        self._shape = tuple(int(v) for v in np.maximum(1, np.ceil((hi - lo) / cell_m).astype(int)))
        # Candidate lists are built per cell on first use: a run visits a few hundred cells,
        # so building all of them up front would cost most of a re-plan.
        self._buckets: dict[int, list[int]] = {}
        # The batch path's view of the same lists: a padded matrix and each cell's row in it.
        self._row_of_cell = np.full(self._shape[0] * self._shape[1], -1, dtype=int)
        self._padded_rows: list[list[int]] = []
        self._padded = np.full((0, 1), -1, dtype=int)
        self._half_diag = cell_m * math.sqrt(0.5)
        self._segment_tuples = [tuple(s) for s in self.segments.tolist()]
        """Per segment ``(ax, ay, bx, by, nx, ny, pseudo-normal at a (2), at b (2))``, the
        normals pointing into the excluded side."""
        seg = self.segments
        e = seg[:, 2:4] - seg[:, 0:2]
        self._columns = (seg[:, 0], seg[:, 1], e[:, 0], e[:, 1], 1.0 / np.maximum(np.sum(e * e, axis=1), 1e-300))
        self._fill_columns = _segment_columns(seg)
        # The scalar query's view, in plain floats: ``(ax, ay, ex, ey, |e|^2)`` per segment and
        # the grid's corner and last indices.
        self._spans = [(ax, ay, bx - ax, by - ay, (bx - ax) * (bx - ax) + (by - ay) * (by - ay))
                       for ax, ay, bx, by in self.segments[:, :4].tolist()]
        self._origin_x, self._origin_y = float(lo[0]), float(lo[1])
        self._last_i, self._last_j = self._shape[0] - 1, self._shape[1] - 1

    @property
    def grid(self) -> tuple[float, float, float, int, int]:
        """The bucket grid: its corner ``(x, y)`` [m], cell side [m] and cell counts along x
        and y (cell ``(i, j)`` is the flat index ``i * nj + j``)."""
        return self._origin_x, self._origin_y, self._cell_m, self._shape[0], self._shape[1]

    def _fill(self, cells: np.ndarray) -> None:
        """Candidate lists of ``cells`` (flat indices) not built yet: the segments that can be
        the nearest one within range for some point of the cell, i.e. those whose distance from
        the centre is within a cell diagonal of the least one (triangle inequality)."""
        known = self._buckets
        missing = np.array(sorted(set(np.asarray(cells).ravel().tolist()).difference(known)), dtype=int)
        if not len(missing):
            return
        if not len(self.segments):
            self._buckets.update((c, []) for c in missing.tolist())
            return
        i, j = np.divmod(missing, self._shape[1])
        centre_x = self._origin[0] + (i + 0.5) * self._cell_m
        centre_y = self._origin[1] + (j + 0.5) * self._cell_m
        h = self._half_diag
        reach = self.range_m + h
        # Segments farther than ``reach`` from every centre are in no list (the least distance of
        # a centre beyond ``reach`` keeps none): bounding the centres by a disc drops most of
        # them at once (a block of cells sees the few boundaries around it). The slack covers
        # rounding in the bound.
        lo_x, hi_x = float(centre_x.min()), float(centre_x.max())
        lo_y, hi_y = float(centre_y.min()), float(centre_y.max())
        spread = 0.5 * math.hypot(hi_x - lo_x, hi_y - lo_y)
        to_disc = _point_segment_distance(0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y), self._fill_columns)
        near = np.flatnonzero(to_disc <= reach + spread + 1e-9)
        if not len(near):
            known.update((c, []) for c in missing.tolist())
            return
        columns = tuple(column[near] for column in self._fill_columns)
        rows = max(1, PAIR_BUDGET // len(near))
        for start in range(0, len(missing), rows):
            block = slice(start, start + rows)
            dist = _point_segment_distance(centre_x[block, None], centre_y[block, None], columns)
            keep = (dist <= reach) & (dist <= dist.min(axis=1, keepdims=True) + 2.0 * h)
            # Row-major order keeps each list in ascending segment order (nearest() keeps the
            # first of equally near segments).
            segs = near[np.nonzero(keep)[1]].tolist()
            ends = np.cumsum(np.count_nonzero(keep, axis=1)).tolist()
            begin = 0
            for cell, end in zip(missing[block].tolist(), ends):
                known[cell] = segs[begin:end]
                begin = end

    def _bucket(self, cell: int) -> list[int]:
        if cell not in self._buckets:
            # A run moves on to neighbouring cells: fill the aligned 8 x 8 block at once.
            i, j = divmod(cell, self._shape[1])
            i0, j0 = 8 * (i // 8), 8 * (j // 8)
            rows = np.arange(i0, min(i0 + 8, self._shape[0]))[:, None]
            self._fill((rows * self._shape[1] + np.arange(j0, min(j0 + 8, self._shape[1]))).ravel())
        return self._buckets[cell]

    def _cell(self, x: float, y: float) -> int:
        i = int((x - self._origin_x) / self._cell_m)
        j = int((y - self._origin_y) / self._cell_m)
        i = 0 if i < 0 else (self._last_i if i > self._last_i else i)
        j = 0 if j < 0 else (self._last_j if j > self._last_j else j)
        return i * self._shape[1] + j

    def nearest(self, x: float, y: float) -> NearestBoundary | None:
        """Nearest boundary within range of the point (x, y), or ``None`` beyond it."""
        best_d2 = math.inf
        best = None
        cell = self._cell(x, y)
        bucket = self._buckets.get(cell)
        for s in bucket if bucket is not None else self._bucket(cell):
            ax, ay, ex, ey, len2 = self._spans[s]
            t = ((x - ax) * ex + (y - ay) * ey) / len2
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            cx, cy = ax + t * ex, ay + t * ey
            d2 = (x - cx) ** 2 + (y - cy) ** 2
            if d2 < best_d2:
                best_d2 = d2
                best = (cx, cy, s, t)
        if best is None:
            return None
        cx, cy, s, t = best
        row = self._segment_tuples[s]
        d = math.sqrt(best_d2)
        if 0.0 < t < 1.0 or d <= 1e-12:
            nx, ny = row[4], row[5]
            side = (x - cx) * nx + (y - cy) * ny
            n_out = (nx, ny)
            signed = -side
        else:
            px, py = (row[6], row[7]) if t == 0.0 else (row[8], row[9])
            inside = (x - cx) * px + (y - cy) * py > 0.0
            n_out = ((x - cx) / d, (y - cy) / d) if inside else ((cx - x) / d, (cy - y) / d)
            signed = -d if inside else d
        if signed >= self.range_m:
            return None
        return NearestBoundary(signed, n_out)

    def boundary_distance(self, x: float, y: float) -> float:
        """Unsigned distance [m] from (x, y) to the nearest boundary segment :meth:`nearest`
        knows, at any range (``inf`` without segments): one pass over all of them."""
        if not len(self.segments):
            return math.inf
        return float(_point_segment_distance(x, y, self._fill_columns).min())

    def nearest_batch(self, p_world_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`nearest`: signed distances ``(N,)`` (``range_m`` where none is
        near) and outward normals ``(N, 2)``."""
        p = np.asarray(p_world_xy, dtype=float).reshape(-1, 2)
        dist = np.full(len(p), self.range_m)
        normal = np.zeros((len(p), 2))
        if not len(self.segments):
            return dist, normal
        i = np.clip(((p[:, 0] - self._origin[0]) / self._cell_m).astype(int), 0, self._shape[0] - 1)
        j = np.clip(((p[:, 1] - self._origin[1]) / self._cell_m).astype(int), 0, self._shape[1] - 1)
        cells = i * self._shape[1] + j
        new_cells = np.unique(cells[self._row_of_cell[cells] < 0])
        if len(new_cells):
            self._fill(new_cells)
            for c in new_cells.tolist():
                self._row_of_cell[c] = len(self._padded_rows)
                self._padded_rows.append(self._buckets[c])
            width = max(1, max(map(len, self._padded_rows)))
            self._padded = np.full((len(self._padded_rows), width), -1, dtype=int)
            for row, bucket in enumerate(self._padded_rows):
                self._padded[row, : len(bucket)] = bucket
        cand = self._padded[self._row_of_cell[cells]]
        rows = np.flatnonzero(cand[:, 0] >= 0)
        if not len(rows):
            return dist, normal
        # Ragged pairs (point, candidate segment): cells hold few candidates on average but a
        # few hold many, so padding every row to the widest would waste most of the work.
        pair_row, pair_col = np.nonzero(cand[rows] >= 0)
        seg_all = cand[rows[pair_row], pair_col]
        ax, ay, ex, ey, inv_len2 = (column[seg_all] for column in self._columns)
        rx = p[rows[pair_row], 0] - ax
        ry = p[rows[pair_row], 1] - ay
        t = np.clip((rx * ex + ry * ey) * inv_len2, 0.0, 1.0)
        dx = rx - t * ex
        dy = ry - t * ey
        d2 = dx * dx + dy * dy
        starts = np.flatnonzero(np.r_[True, pair_row[1:] != pair_row[:-1]])
        row_min = np.minimum.reduceat(d2, starts)
        counts = np.diff(np.r_[starts, len(pair_row)])
        is_min = d2 == np.repeat(row_min, counts)
        first = np.flatnonzero(is_min)
        first = first[np.r_[True, pair_row[first[1:]] != pair_row[first[:-1]]]]
        seg = seg_all[first]
        tk = t[first]
        d = np.sqrt(d2[first])
        to_p = np.stack([dx[first], dy[first]], axis=-1)
        rows_seg = self.segments[seg]
        interior = ((tk > 0.0) & (tk < 1.0)) | (d <= 1e-12)
        pseudo = np.where((tk == 0.0)[:, None], rows_seg[:, 6:8], rows_seg[:, 8:10])
        inside = np.sum(to_p * pseudo, axis=-1) > 0.0
        safe_d = np.where(d > 1e-12, d, 1.0)
        to_c = -to_p / safe_d[:, None]
        signed = np.where(interior, -np.sum(to_p * rows_seg[:, 4:6], axis=-1), np.where(inside, -d, d))
        n_out = np.where(interior[:, None], rows_seg[:, 4:6], np.where(inside[:, None], -to_c, to_c))
        near = signed < self.range_m
        dist[rows[near]] = signed[near]
        normal[rows[near]] = n_out[near]
        return dist, normal


def _polygons_of(geometry) -> list[Polygon]:
    if isinstance(geometry, Polygon):
        return [] if geometry.is_empty else [geometry]
    if hasattr(geometry, "geoms"):
        return [g for g in geometry.geoms if isinstance(g, Polygon) and not g.is_empty]
    return []


def _segment_columns(seg: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(ax, ay, ex, ey, |e|^2)`` of segments ``(N, >=4)`` (``e = b - a``; the squared length
    floored away from zero) for :func:`_point_segment_distance`."""
    ax, ay = seg[:, 0], seg[:, 1]
    ex, ey = seg[:, 2] - ax, seg[:, 3] - ay
    return ax, ay, ex, ey, np.maximum(ex * ex + ey * ey, 1e-300)


def _point_segment_distance(px: np.ndarray | float, py: np.ndarray | float, columns: tuple[np.ndarray, ...]) -> np.ndarray:
    """Distances between points ``(px, py)`` and segments given by :func:`_segment_columns`
    (broadcasting), one coordinate array at a time: the work of a bucket fill is a few thousand
    pairs, where stacked ``(..., 2)`` arrays cost more in numpy's overhead than in arithmetic."""
    ax, ay, ex, ey, e2 = columns
    rx = px - ax
    ry = py - ay
    t = np.clip((rx * ex + ry * ey) / e2, 0.0, 1.0)
    dx = px - (ax + t * ex)
    dy = py - (ay + t * ey)
    return np.sqrt(dx * dx + dy * dy)


def convex_partition(polygon) -> list[Polygon]:
    """Convex polygons, without overlaps, whose union is a simple polygon (a shapely polygon or
    its vertices), using only its own vertices.

    Constrained Delaunay triangles, then neighbours across a shared edge merged while the union
    stays convex, largest first (Hertel-Mehlhorn style): a convex polygon comes back as itself
    and an L shape as two pieces.
    """
    polygon = cast(Polygon, (polygon if isinstance(polygon, Polygon) else Polygon(polygon)).normalize())
    if _is_convex(polygon):
        return [polygon]
    triangles = cast(GeometryCollection, shapely.constrained_delaunay_triangles(polygon))
    pieces = [cast(Polygon, tri.normalize()) for tri in triangles.geoms]
    merged = True
    while merged:
        merged = False
        pieces.sort(key=lambda piece: -piece.area)
        for i in range(len(pieces)):
            for j in range(i + 1, len(pieces)):
                if pieces[i].intersection(pieces[j]).length <= 1e-12:
                    continue
                union = shapely.union(pieces[i], pieces[j]).normalize()
                if isinstance(union, Polygon) and _is_convex(union):
                    pieces[i] = cast(Polygon, shapely.simplify(union, 1e-12))
                    del pieces[j]
                    merged = True
                    break
            if merged:
                break
    return pieces


def _is_convex(polygon: Polygon) -> bool:
    return polygon.convex_hull.area - polygon.area <= 1e-9 * max(polygon.area, 1.0)


def clip_box(ws_min_xy, ws_max_xy, margin_m: float) -> Polygon:
    """The workspace's floor rectangle grown by ``margin_m`` on every side."""
    return box(ws_min_xy[0] - margin_m, ws_min_xy[1] - margin_m, ws_max_xy[0] + margin_m, ws_max_xy[1] + margin_m)


def grown_shadows(p_world_poi_xy, polygons, ws_min_xy, ws_max_xy, grow_m: float, turn_rad: float, quad_segs: int = 3):
    """Union of the obstacles grown by ``grow_m`` (round corners) and their outward-turned
    shadows from a PoI: what the modulation keeps out of for that PoI.

    Growth is capped at half the PoI's distance from each obstacle so that the PoI stays outside
    every grown obstacle (it must lie strictly inside the kernel of the complement).
    """
    q = shapely.Point(p_world_poi_xy)
    far_m = _far_distance(ws_min_xy, ws_max_xy)
    pieces = []
    for polygon in polygons:
        grow = min(grow_m, 0.5 * polygon.distance(q))
        grown = obstacle_polygon(polygon.buffer(grow, quad_segs=quad_segs).exterior.coords)
        pieces.extend(shadow_pieces(p_world_poi_xy, grown, far_m, turn_rad))
    return shapely.union_all(pieces).intersection(clip_box(ws_min_xy, ws_max_xy, 3.0)) if pieces else Polygon()


def turned_shadows(p_world_poi_xy, polygons, ws_min_xy, ws_max_xy, turn_rad: float):
    """Union of the obstacles as they are and their shadows from a PoI, the shadow sides turned
    outward by ``turn_rad``: the positions the working set gives up for line of sight. Line of
    sight needs no clearance, so nothing is grown; the turn shaves less than ``turn_rad`` of
    bearing seen from the PoI, nothing at the casting vertex."""
    far_m = _far_distance(ws_min_xy, ws_max_xy)
    pieces = [piece for polygon in polygons for piece in shadow_pieces(p_world_poi_xy, polygon, far_m, turn_rad)]
    return shapely.union_all(pieces).intersection(clip_box(ws_min_xy, ws_max_xy, 3.0)) if pieces else Polygon()


def modulation_region(
    p_world_poi_xy,
    polygons,
    ws_min_xy,
    ws_max_xy,
    grow_m: float,
    turn_rad: float,
    quad_segs: int = 3,
) -> Polygon:
    """The star-shaped set the modulation keeps the robot in for one PoI: a box around the
    workspace minus :func:`grown_shadows`. The box reaches 2 m past the workspace, so that its
    own sides never count as a boundary nearby."""
    blocked = grown_shadows(p_world_poi_xy, polygons, ws_min_xy, ws_max_xy, grow_m, turn_rad, quad_segs)
    return free_piece(p_world_poi_xy, blocked, ws_min_xy, ws_max_xy)


def free_piece(reference_xy, blocked, ws_min_xy, ws_max_xy) -> Polygon:
    """The connected part of a box 2 m around the workspace minus ``blocked`` that holds (or
    is nearest to) the reference point."""
    return _piece_with_point(clip_box(ws_min_xy, ws_max_xy, 2.0).difference(blocked), reference_xy)


def star_cell(reference_xy, blocked, ws_min_xy, ws_max_xy, turn_rad: float) -> Polygon:
    """The part of the free set (a box around the workspace minus ``blocked``) that a reference
    point sees, with the shadow edges turned outward by ``turn_rad``: star-shaped with the
    reference point strictly inside its kernel, for the modulation."""
    far_m = _far_distance(ws_min_xy, ws_max_xy)
    pieces = []
    for polygon in _polygons_of(blocked):
        pieces.extend(shadow_pieces(reference_xy, polygon, far_m, turn_rad))
    return free_piece(reference_xy, shapely.union_all(pieces) if pieces else Polygon(), ws_min_xy, ws_max_xy)


def sight_blocked(scn: Scenario, p_world_cam: np.ndarray, p_world_targets: np.ndarray) -> np.ndarray:
    """Whether the segment from the camera to each target ``(N, 3)`` passes through a prism
    below its top, or the target lies outside the workspace box: ``(N,)`` bool.

    Exact for prisms: the segment's height is linear along its floor-plan projection, so it
    passes a prism iff it is above the top at both ends of each piece of that projection
    inside the footprint.
    """
    targets = np.atleast_2d(np.asarray(p_world_targets, dtype=float))
    cam = np.asarray(p_world_cam, dtype=float)
    lo = np.asarray(scn.workspace.min)
    hi = np.asarray(scn.workspace.max)
    blocked = ~np.all((targets >= lo) & (targets <= hi), axis=1)
    if not scn.obstacles:
        return blocked
    polygons = np.array([shapely.Polygon(o.polygon) for o in scn.obstacles])
    tops = np.array([o.top(scn.workspace) for o in scn.obstacles])
    # The ends themselves, for segments too short for shapely to intersect.
    for end in (cam[None], targets):
        inside = shapely.contains_xy(polygons[None, :], end[:, 0:1], end[:, 1:2]) & (end[:, 2:3] <= tops)
        blocked |= inside.any(axis=1)
    lines = np.asarray(shapely.linestrings(
        np.stack([np.broadcast_to(cam[:2], targets[:, :2].shape), targets[:, :2]], axis=1)
    ))
    pieces = np.asarray(shapely.intersection(lines[:, None], polygons[None, :])).ravel()
    # A point of contact is a graze, or a target on the prism's wall (a tag on it): only
    # a stretch of positive length inside a footprint can hide anything.
    pieces[shapely.length(pieces) <= 1e-12] = None
    coords, flat = shapely.get_coordinates(pieces, return_index=True)
    if len(coords) == 0:
        return blocked
    target, obstacle = np.divmod(flat, len(polygons))
    length = np.linalg.norm(targets[target, :2] - cam[:2], axis=1)
    fraction = np.linalg.norm(coords - cam[:2], axis=1) / np.maximum(length, 1e-12)
    z = cam[2] + fraction * (targets[target, 2] - cam[2])
    under = z <= tops[obstacle] + 1e-9
    blocked[np.unique(target[under])] = True
    return blocked
