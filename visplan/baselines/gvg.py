"""GVG baseline: a generalised Voronoi graph path with a fixed-yaw policy (Fig. 11, Hayet et al.).

Hayet et al. plan a path inside the landmark's visibility region and then choose the yaw.
Here the path runs along the generalised Voronoi graph (GVG) of that region's boundary: the
points equidistant to two different "objects", an object being a connected part of what
the watched PoIs cannot be seen from (obstacles, their occluded regions, the stand-off
discs) and the workspace walls counting as one more. The graph is built from the ordinary
Voronoi diagram of densely sampled boundaries: the edges that separate samples of two
different objects are kept, and together they trace where the nearest object changes.
Parts closer than the vehicle radius to an object or a wall are cut away.

The start and the goal join the graph at the nearest graph vertex they reach on a clear
segment, and Dijkstra's algorithm gives the shortest route along it. The robot follows the
path as fast as the position bounds allow (``ds/dt = min_i wbar_i / |dp_i/ds|``), its height
moving linearly in the normalised arc length ``tau``, and its yaw follows the fixed-yaw
policy of the evaluation section (docs/method.md, "The baselines")::

    psi(tau) = beta(tau) + (1 - tau) * off_s + tau * off_g

with ``beta`` the bearing from the robot to the PoI (the printed ``atan2(y, x) + pi`` with the
PoI at the origin), ``off_s`` and ``off_g`` the start and goal yaws' offsets from that bearing.
The yaw rate is whatever this policy asks for: it is never clipped, so the method's known
weakness (Fig. 11b) shows as an input violation.

Source: the first baseline of Fig. 11 in the paper visplan implements, "Real-time Visibility-aware Planning for Micro Aerial Vehicles under Limited Field of View
and Occlusion Constraints", after
J.-B. Hayet, H. Carlos, C. Esteves and R. Murrieta-Cid, "Motion Planning for Maintaining
Landmarks Visibility with a Differential Drive Robot", Robotics and Autonomous Systems, 2014
(first as J.-B. Hayet, C. Esteves and R. Murrieta-Cid, "A Motion Planner for Maintaining
Landmark Visibility with a Differential Drive Robot", Algorithmic Foundations of Robotics VIII,
WAFR 2008). The graph is the generalized Voronoi graph of H. Choset and J. Burdick,
"Sensor-Based Exploration: The Hierarchical Generalized Voronoi Graph", The International
Journal of Robotics Research 19(2), 2000.

Demo: ``visplan run assets/scenarios/fig11_one_obstacle.json --planner gvg`` (it reaches the
goal, its yaw rate beyond the bound: ``input`` violated), or
``python examples/03_compare.py --planners cvf gvg``.

Units: metres, seconds, radians; ``xy`` arrays are ``(N, 2)``, world frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPoint, Point, Polygon, box

from visplan import geometry, multi
from visplan.fields.horizontal import wrap_angle
from visplan.graphs import shortest_path

if TYPE_CHECKING:
    from visplan.scenario import MissionSegment, Scenario


@dataclass(frozen=True)
class VoronoiGraph:
    """An undirected graph of GVG vertices, edges weighted by their length."""

    p_world_node_xy: np.ndarray
    """(M, 2) vertex positions [m]."""
    edges: np.ndarray
    """(E, 2) int indices into ``p_world_node_xy``."""
    length_m: np.ndarray
    """(E,) edge lengths [m]."""


def gvg_objects(scn: Scenario, poi_ids: Sequence[str]) -> list[Polygon]:
    """The regions the GVG keeps away from: where the watched PoIs cannot be seen.

    The union, inside the workspace, of the obstacles, the occluded region of every watched
    PoI, the stand-off discs and, for several PoIs, their virtual obstacles (no yaw and height
    sees them all), split into its connected parts. Hayet et al. plan inside the landmark's
    visibility region, so the graph is that of its boundary; without PoIs it is the graph of
    the obstacles alone.
    """
    room = box(*scn.workspace.min[:2], *scn.workspace.max[:2])
    parts: list[shapely.Geometry] = list(geometry.obstacle_polygons(scn.obstacles))
    for poi_id in poi_ids:
        q = scn.poi(poi_id).position
        parts.append(geometry.occluded_region(q[:2], scn.obstacles, scn.workspace))
        parts.append(Point(q[:2]).buffer(scn.standoff, quad_segs=16))
    if len(poi_ids) > 1:
        p_world_poi = np.array([scn.poi(i).position for i in poi_ids], dtype=float)
        parts.append(multi.virtual_obstacles(p_world_poi, scn.camera.half_fov_h,
                                             scn.camera.half_fov_v, scn.workspace).union)
    blocked = shapely.union_all(parts).intersection(room)
    # Clipping shadows to the room leaves slivers of no width along the walls; as objects of
    # their own they would sprout graph pieces that lead nowhere.
    return [g for g in shapely.get_parts(blocked) if isinstance(g, Polygon) and g.area > 1e-6]


def boundary_samples(objects: Sequence[Polygon], room: Polygon,
                     spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on every object's boundary and on the walls, at most ``spacing_m`` apart.

    Returns ``(p_world_xy (S, 2), label (S,))``: label ``i`` for ``objects[i]``, ``-1`` for
    the walls (the room's boundary). Duplicate points are dropped, since the Voronoi diagram
    merges them.
    """
    rings = [(np.asarray(r.coords)[:-1, :2], i) for i, obj in enumerate(objects)
             for r in [obj.exterior, *obj.interiors]]
    rings.append((np.asarray(room.exterior.coords)[:-1, :2], -1))
    points, labels = [], []
    for ring, label in rings:
        a = ring
        b = np.roll(ring, -1, axis=0)
        n_per_edge = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / spacing_m)).astype(int)
        for p, q, n in zip(a, b, n_per_edge):
            f = np.arange(n)[:, None] / n
            points.append(p + f * (q - p))
            labels.append(np.full(n, label))
    p_xy = np.concatenate(points)
    label = np.concatenate(labels)
    _, first = np.unique(np.round(p_xy, 12), axis=0, return_index=True)
    keep = np.sort(first)
    return p_xy[keep], label[keep]


def voronoi_graph(objects: Sequence[Polygon], room: Polygon, clearance_m: float,
                  spacing_m: float = 0.05) -> VoronoiGraph:
    """The generalised Voronoi graph of ``objects`` and the walls, kept ``clearance_m`` clear.

    Parts of the graph closer than ``clearance_m`` to an object or to a wall (passages too
    narrow for the vehicle) are cut away. Without objects the graph is empty.
    """
    if not objects:
        return VoronoiGraph(np.zeros((0, 2)), np.zeros((0, 2), dtype=int), np.zeros(0))
    p_xy, label = boundary_samples(objects, room, spacing_m)
    lines = shapely.voronoi_polygons(MultiPoint(p_xy), extend_to=room, only_edges=True)
    ends = shapely.get_coordinates(shapely.get_parts(lines)).reshape(-1, 2, 2)
    # Each Voronoi edge separates the two sites nearest to points just off either side of
    # it; it belongs to the GVG when those sites lie on different objects. (Merging the
    # cells per object instead trips GEOS on the many cocircular samples of a straight edge.)
    along = ends[:, 1] - ends[:, 0]
    length = np.linalg.norm(along, axis=1)
    ends, along, length = ends[length > 1e-9], along[length > 1e-9], length[length > 1e-9]
    normal = np.column_stack([-along[:, 1], along[:, 0]]) / length[:, None]
    mid = ends.mean(axis=1)
    offset = 1e-4 * np.minimum(spacing_m, length)[:, None] * normal
    tree = shapely.STRtree(np.asarray(shapely.points(p_xy)))
    left = tree.query_nearest(shapely.points(mid + offset), all_matches=False)[1]
    right = tree.query_nearest(shapely.points(mid - offset), all_matches=False)[1]
    on_gvg = label[left] != label[right]
    free = room.buffer(-clearance_m, join_style="mitre").difference(
        shapely.union_all(objects).buffer(clearance_m))
    gvg = shapely.intersection(shapely.union_all(shapely.linestrings(ends[on_gvg])), free)
    return _graph_from_lines(gvg)


def _graph_from_lines(lines: shapely.Geometry) -> VoronoiGraph:
    """Vertices and edges of every linestring in ``lines``; coincident vertices are merged."""
    parts = [g for g in shapely.get_parts(lines) if isinstance(g, LineString) and not g.is_empty]
    if not parts:
        return VoronoiGraph(np.zeros((0, 2)), np.zeros((0, 2), dtype=int), np.zeros(0))
    coords = [np.asarray(g.coords)[:, :2] for g in parts]
    starts = np.cumsum([0] + [len(c) for c in coords])
    all_xy = np.concatenate(coords)
    p_node_xy, node_of = np.unique(np.round(all_xy, 9), axis=0, return_inverse=True)
    node_of = node_of.ravel()
    a = np.concatenate([node_of[s : e - 1] for s, e in zip(starts[:-1], starts[1:])])
    b = np.concatenate([node_of[s + 1 : e] for s, e in zip(starts[:-1], starts[1:])])
    edges = np.stack([a, b], axis=1)
    edges = edges[edges[:, 0] != edges[:, 1]]
    length_m = np.linalg.norm(p_node_xy[edges[:, 0]] - p_node_xy[edges[:, 1]], axis=1)
    return VoronoiGraph(p_node_xy, edges, length_m)


def shortest_route(graph: VoronoiGraph, source: int, target: int) -> list[int] | None:
    """Shortest vertex sequence from ``source`` to ``target``, or None if apart."""
    return shortest_path(len(graph.p_world_node_xy), graph.edges, graph.length_m, source, target)


def _components(graph: VoronoiGraph) -> np.ndarray:
    """(M,) a label per vertex, equal for vertices joined by the graph."""
    parent = np.arange(len(graph.p_world_node_xy))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in graph.edges.tolist():
        parent[root(a)] = root(b)
    return np.array([root(i) for i in range(len(parent))])


def _entries(graph: VoronoiGraph, label: np.ndarray, p_xy: np.ndarray,
             blocked: shapely.Geometry, clearance_m: float) -> dict[int, tuple[int, float]]:
    """Per graph component: the nearest vertex that ``p_xy`` reaches on a clear segment, and
    its distance.

    The segment may come no nearer to the objects than ``p_xy`` itself is (capped at the
    clearance), so a point close to an object still joins the graph without cutting into it.
    Only the 400 nearest vertices are tried.
    """
    dist = np.linalg.norm(graph.p_world_node_xy - p_xy, axis=1)
    needed = min(clearance_m, Point(p_xy).distance(blocked)) - 1e-9
    found: dict[int, tuple[int, float]] = {}
    for i in np.argsort(dist)[:400]:
        if label[i] in found:
            continue
        if LineString([p_xy, graph.p_world_node_xy[i]]).distance(blocked) >= needed:
            found[int(label[i])] = (int(i), float(dist[i]))
    return found


def gvg_path(start_xy: Sequence[float] | np.ndarray, goal_xy: Sequence[float] | np.ndarray, objects: Sequence[Polygon],
             room: Polygon, clearance_m: float, spacing_m: float = 0.05) -> np.ndarray:
    """The planar path start -> GVG -> goal as an ``(K, 2)`` polyline [m].

    The straight segment is returned when there are no objects (the graph is empty) or when
    no piece of the graph is reached from both the start and the goal.
    """
    p_start = np.asarray(start_xy, dtype=float)
    p_goal = np.asarray(goal_xy, dtype=float)
    graph = voronoi_graph(objects, room, clearance_m, spacing_m)
    if len(graph.edges) == 0:
        return np.stack([p_start, p_goal])
    blocked = shapely.union_all(objects)
    label = _components(graph)
    from_start = _entries(graph, label, p_start, blocked, clearance_m)
    from_goal = _entries(graph, label, p_goal, blocked, clearance_m)
    shared = set(from_start) & set(from_goal)
    if not shared:
        return np.stack([p_start, p_goal])
    # The graph may fall apart into pieces (spurs cut off by the clearance); join the start
    # and the goal through the piece both reach most directly.
    piece = min(shared, key=lambda c: from_start[c][1] + from_goal[c][1])
    route = shortest_route(graph, from_start[piece][0], from_goal[piece][0])
    raw = np.concatenate([p_start[None], graph.p_world_node_xy[route], p_goal[None]])
    # Voronoi edges of sampled boundaries zigzag at the sample scale; dropping that zigzag
    # keeps the speed along the path (set by the per-axis bounds) from jittering. It is kept
    # only if it comes no nearer to the objects than the raw path.
    smooth = np.asarray(LineString(raw).simplify(0.5 * spacing_m).coords)
    if _clearance(smooth, blocked) >= _clearance(raw, blocked) - 1e-9:
        return _drop_repeats(smooth)
    return _drop_repeats(raw)


def _clearance(path_xy: np.ndarray, blocked: shapely.Geometry) -> float:
    return float(LineString(path_xy).distance(blocked)) if len(path_xy) > 1 else np.inf


def _drop_repeats(path_xy: np.ndarray) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path_xy, axis=0), axis=1) > 1e-12])
    return path_xy[keep]


@dataclass(frozen=True)
class TimedPath:
    """A 3-D polyline timed so that every position axis stays within its bound.

    The height is linear in the normalised planar arc length ``tau``.
    """

    t_knot_s: np.ndarray
    """(K,) arrival time at each vertex [s]."""
    p_world_knot: np.ndarray
    """(K, 3) vertex positions [m]."""
    tau_knot: np.ndarray
    """(K,) normalised planar arc length at each vertex, 0 at the start, 1 at the goal."""

    @property
    def duration_s(self) -> float:
        return float(self.t_knot_s[-1])

    def at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position ``(N, 3)`` and ``tau`` ``(N,)`` at times ``t_s`` ``(N,)``, held at the ends."""
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self.duration_s)
        p = np.stack([np.interp(t, self.t_knot_s, self.p_world_knot[:, i]) for i in range(3)], -1)
        return p, np.interp(t, self.t_knot_s, self.tau_knot)


def time_path(path_xy: np.ndarray, z_start_m: float, z_goal_m: float,
              speed_bounds: Sequence[float]) -> TimedPath:
    """Time ``path_xy`` at the fastest rate the bounds ``(vx, vy, vz)`` [m/s] allow."""
    s_xy = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path_xy, axis=0), axis=1))])
    total = s_xy[-1]
    tau = s_xy / total if total > 0 else np.ones_like(s_xy)
    z = z_start_m + tau * (z_goal_m - z_start_m)
    p_knot = np.column_stack([path_xy, z])
    step = np.abs(np.diff(p_knot, axis=0))
    bound = np.asarray(speed_bounds, dtype=float)
    dt = np.max(step / bound, axis=1)
    if len(p_knot) == 1 or total == 0.0:
        # Start and goal share (x, y): only the height changes.
        dt = np.array([abs(z_goal_m - z_start_m) / bound[2]])
        p_knot = np.stack([p_knot[0], np.append(path_xy[-1], z_goal_m)])
        tau = np.array([0.0, 1.0])
    return TimedPath(np.concatenate([[0.0], np.cumsum(dt)]), p_knot, tau)


def fixed_yaw(tau: np.ndarray, p_world_xy: np.ndarray, p_world_poi_xy: np.ndarray,
              yaw_start: float, yaw_goal: float) -> np.ndarray:
    """The fixed-yaw policy at ``tau`` ``(N,)`` along positions ``p_world_xy`` ``(N, 2)``.

    ``psi = beta + (1 - tau) off_s + tau off_g`` with ``beta`` the bearing to the PoI,
    unwrapped along the samples (so pass them in path order, densely enough that the bearing
    moves less than pi between neighbours), the first sample at ``tau = 0`` and the last at
    ``tau = 1``. The result is unwrapped too: ``psi[0]`` equals ``yaw_start`` and ``psi[-1]``
    equals ``yaw_goal`` modulo 2 pi.
    """
    d = np.asarray(p_world_poi_xy) - np.asarray(p_world_xy)
    beta = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    # Shift the whole bearing by turns so that the start offset is the short way round and
    # the policy starts exactly at the start yaw.
    beta = beta + 2.0 * np.pi * np.round((yaw_start - beta[0]) / (2.0 * np.pi))
    off_s = yaw_start - beta[0]
    off_g = wrap_angle(float(yaw_goal - beta[-1]))
    return beta + (1.0 - tau) * off_s + tau * off_g


class GvgController:
    """Follows the GVG path of one mission segment with the fixed-yaw policy.

    The path is planned at the first call, from the state the segment starts in. Each call
    returns the input that lands the state exactly on the timed reference one step later
    (the scenario's ``dt``): position axes within their bounds by construction, the yaw rate
    unclipped. With several watched PoIs the yaw policy aims at their centroid; with none the
    bearing term is dropped and the yaw interpolates from the start to the goal yaw.
    """

    def __init__(self, scn: Scenario, segment: MissionSegment, spacing_m: float = 0.05):
        self._scn = scn
        self._goal = np.asarray(segment.goal, dtype=float)
        self._poi_ids = segment.pois
        pois = [scn.poi(poi_id).position for poi_id in segment.pois]
        self._p_world_target_xy = np.mean(pois, axis=0)[:2] if pois else None
        self._spacing_m = spacing_m
        self._t0_s: float | None = None
        self._path: TimedPath | None = None
        self._yaw_knot: np.ndarray | None = None

    @property
    def path(self) -> TimedPath | None:
        """The timed path, once the first call has planned it."""
        return self._path

    def _plan(self, y: np.ndarray) -> None:
        scn = self._scn
        room = box(*scn.workspace.min[:2], *scn.workspace.max[:2])
        path_xy = gvg_path(y[:2], self._goal[:2], gvg_objects(scn, self._poi_ids), room,
                           scn.vehicle_radius, self._spacing_m)
        # Densify so that the yaw policy, interpolated between vertices, keeps its shape.
        path_xy = _densify(path_xy, self._spacing_m)
        self._path = time_path(path_xy, float(y[2]), float(self._goal[2]), scn.input_bounds[:3])
        tau = self._path.tau_knot
        if self._p_world_target_xy is None:
            yaw_goal = y[3] + wrap_angle(self._goal[3] - y[3])
            self._yaw_knot = (1.0 - tau) * y[3] + tau * yaw_goal
        else:
            self._yaw_knot = fixed_yaw(tau, self._path.p_world_knot[:, :2],
                                       self._p_world_target_xy, float(y[3]), float(self._goal[3]))

    def reference(self, t_s: np.ndarray) -> np.ndarray:
        """The reference state ``(N, 4)`` (yaw unwrapped) at segment times ``t_s`` ``(N,)``."""
        if self._path is None or self._yaw_knot is None:
            raise RuntimeError("no path yet: the first velocity() call plans it")
        p, _ = self._path.at(t_s)
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self._path.duration_s)
        yaw = np.interp(t, self._path.t_knot_s, self._yaw_knot)
        return np.column_stack([p, yaw])

    def velocity(self, t_s: float, y: np.ndarray) -> np.ndarray:
        """Input ``(4,)`` [m/s, rad/s] applied over ``[t_s, t_s + dt)``."""
        y = np.asarray(y, dtype=float)
        if self._t0_s is None:
            self._t0_s = t_s
            self._plan(y)
        dt = self._scn.planner.dt
        target = self.reference(np.array([t_s - self._t0_s + dt]))[0]
        w = (target - y) / dt
        w[3] = wrap_angle(target[3] - y[3]) / dt
        bound = np.asarray(self._scn.input_bounds[:3], dtype=float)
        w[:3] = np.clip(w[:3], -bound, bound)
        return w


def _densify(path_xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Insert vertices so that no segment is longer than ``spacing_m``."""
    pieces = [path_xy[:1]]
    for p, q in zip(path_xy[:-1], path_xy[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(q - p) / spacing_m)))
        f = np.arange(1, n + 1)[:, None] / n
        pieces.append(p + f * (q - p))
    return np.concatenate(pieces)
