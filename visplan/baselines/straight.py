"""The straight waypoint follower: the baseline of the paper's hardware scenario 1.

It flies the shortest collision-free floor-plan path from where it is to the segment's goal,
through the visibility graph of the obstacles grown by the vehicle radius plus a margin (nodes:
their vertices and the goal; edges: segments that stay clear of them), heading toward the goal's
height on the way, and turns its yaw toward the segment's first PoI. It does no FoV or occlusion
reasoning, so the PoI drops out of view where the path passes behind an obstacle or the bearing
turns faster than the yaw-rate bound.

Choices where the paper is silent:

* the path is re-planned at every update from the current position: each graph node carries its
  shortest distance to the goal (Dijkstra once), so a step costs one visibility test per node;
* the velocity points along the first leg with magnitude ``gain * remaining path length`` in the
  plane and ``gain * height error`` vertically, scaled uniformly into the bounds
  (``w = v / max(1, max_i |v_i| / wbar_i)``, as the other controllers): full speed far away, a
  linear slow-down near the goal, at rest there;
* the yaw tracks the bearing to the PoI plus the constant offset that the goal's yaw has from the
  goal's bearing, so that it arrives at the goal's yaw; the rate is ``gain * error``, clipped.

Source: the baseline of the first hardware scenario (Fig. 14) in the paper visplan implements,
"Real-time Visibility-aware Planning for Micro Aerial Vehicles under Limited Field of View
and Occlusion Constraints"; the shortest path through the visibility graph of T. Lozano-Pérez and
M. A. Wesley, "An Algorithm for Planning Collision-Free Paths Among Polyhedral Obstacles",
Communications of the ACM 22(10), 1979.

Demo: ``visplan run assets/scenarios/hw1_waypoints.json --planner straight`` (the points drop
out of view behind the obstacles and off the field of view's edges), or
``python examples/03_compare.py --scenario hw1_waypoints --planners cvf straight``.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.ops import nearest_points

from visplan.fields.cvf import bound_scale
from visplan.fields.horizontal import wrap_angle
from visplan.geometry import obstacle_polygons
from visplan.graphs import distances

_INSIDE_M = 1e-6
"""The clearance test runs against the grown obstacles shrunk by this [m], so that a path along
their edges (and through their vertices) counts as clear."""


def _shortest_to_goal(weights: np.ndarray, goal: int) -> np.ndarray:
    """Distances ``(V,)`` to ``goal`` over a dense symmetric ``(V, V)`` weight matrix (``inf``:
    no edge)."""
    a, b = np.nonzero(np.triu(np.isfinite(weights), k=1))
    return distances(len(weights), np.stack([a, b], axis=1), weights[a, b], goal)


class StraightController:
    """Shortest-path follower for one mission segment; ``velocity(t_s, y) -> (4,)``.

    ``margin_m``: how much farther than the vehicle radius the path keeps from the obstacles
    (less when the goal itself is nearer, so that it stays reachable).
    """

    def __init__(self, scn, segment, margin_m: float = 0.03):
        self.goal = np.asarray(segment.goal, dtype=float)
        self.gain = float(scn.planner.gain)
        self.bounds = np.asarray(scn.input_bounds, dtype=float)
        self.poi_xy = (
            np.asarray(scn.poi(segment.pois[0]).position[:2], dtype=float) if segment.pois else None
        )
        self.yaw_offset = (
            wrap_angle(self.goal[3] - self._bearing(self.goal[:2]))
            if self.poi_xy is not None
            else 0.0
        )
        footprints = obstacle_polygons(scn.obstacles)
        radius_m = float(scn.vehicle_radius)
        # A goal nearer the obstacles than the full clearance stays reachable: the margin shrinks
        # to half of what the goal has beyond the vehicle radius.
        goal_gap_m = min((f.distance(shapely.Point(self.goal[:2])) for f in footprints), default=math.inf)
        clearance_m = radius_m + min(margin_m, 0.5 * max(0.0, goal_gap_m - radius_m))
        # Mitred corners keep the few vertices of the footprints and contain the round grown set,
        # so a path along them keeps the clearance.
        grown = shapely.union_all(
            [f.buffer(clearance_m, join_style="mitre", mitre_limit=2.0) for f in footprints]
        )
        self.grown = grown
        self.blocker = grown.buffer(-_INSIDE_M, join_style="mitre") if not grown.is_empty else grown
        shapely.prepare(self.blocker)
        room = shapely.box(*scn.workspace.min_xy, *scn.workspace.max_xy)
        corners = shapely.get_coordinates(shapely.get_exterior_ring(shapely.get_parts(grown)))
        corners = corners[shapely.contains_xy(room, corners[:, 0], corners[:, 1])]
        self.nodes = np.vstack([np.unique(corners, axis=0), self.goal[None, :2]])
        goal_index = len(self.nodes) - 1
        i, j = np.triu_indices(len(self.nodes), 1)
        clear = self._clear(self.nodes[i], self.nodes[j])
        weights = np.full((len(self.nodes), len(self.nodes)), np.inf)
        lengths = np.linalg.norm(self.nodes[i] - self.nodes[j], axis=1)
        weights[i[clear], j[clear]] = lengths[clear]
        weights[j[clear], i[clear]] = lengths[clear]
        self.to_goal = _shortest_to_goal(weights, goal_index)

    def _bearing(self, p_xy) -> float:
        assert self.poi_xy is not None, "a bearing needs a watched PoI"
        return math.atan2(self.poi_xy[1] - p_xy[1], self.poi_xy[0] - p_xy[0])

    def _clear(self, a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
        """(M,) bool: the segments ``a_xy[k] -> b_xy[k]`` ((M, 2) each) miss the grown obstacles."""
        if self.blocker.is_empty:
            return np.ones(len(a_xy), dtype=bool)
        lines = shapely.linestrings(np.stack([a_xy, b_xy], axis=1))
        return np.asarray(~shapely.intersects(self.blocker, lines))

    def route(self, p_xy) -> tuple[np.ndarray, float]:
        """``(next_xy, length_m)``: the first corner of the shortest path from ``p_xy`` to the goal
        and the path's whole length. From inside the grown obstacles (a start closer to an
        obstacle than the clearance) the path first leaves them at the nearest point."""
        p = np.asarray(p_xy, dtype=float)
        if self.blocker.contains(shapely.Point(p)):
            exit_point = shapely.get_coordinates(nearest_points(self.grown.boundary, shapely.Point(p))[0])[0]
            _, rest = self.route(exit_point)
            return exit_point, float(np.linalg.norm(exit_point - p)) + rest
        clear = self._clear(np.broadcast_to(p, self.nodes.shape), self.nodes)
        cost = np.where(clear, np.linalg.norm(self.nodes - p, axis=1) + self.to_goal, np.inf)
        best = int(np.argmin(cost))
        return self.nodes[best], float(cost[best])

    def velocity(self, t_s: float, y) -> np.ndarray:
        """The input ``[vx, vy, vz, wyaw]`` over ``[t_s, t_s + dt)``, within the bounds."""
        y = np.asarray(y, dtype=float)
        next_xy, length_m = self.route(y[:2])
        leg = next_xy - y[:2]
        leg_m = float(np.linalg.norm(leg))
        v = np.zeros(4)
        if leg_m > 0.0 and math.isfinite(length_m):
            v[:2] = self.gain * length_m * leg / leg_m
        v[2] = self.gain * (self.goal[2] - y[2])
        v[:3] /= bound_scale(v[:3], self.bounds[:3])
        yaw_ref = self.goal[3] if self.poi_xy is None else self._bearing(y[:2]) + self.yaw_offset
        v[3] = float(np.clip(self.gain * wrap_angle(yaw_ref - y[3]), -self.bounds[3], self.bounds[3]))
        return v
