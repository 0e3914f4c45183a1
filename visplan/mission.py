"""Missions: segments with their own PoI sets, safe PoI switches, chained star-shaped cells.

A mission segment goes to its goal keeping its PoIs visible. The CVF needs the robot and its
goal inside one star-shaped cell of the free set; with several PoIs the free set (the
intersection of their occlusion-free regions minus the virtual obstacles) need not be
star-shaped, so a segment becomes a chain of *legs*: a shortest path through the free set
(a visibility graph of its corners, kept a little inside it) whose edges each end at a corner
that sees the edge's start, so that every leg runs inside the star cell of its own goal. The robot moves on to the next leg as soon as it is inside that leg's cell,
which joins any start and goal in one connected component of the free set.

Between segments the watched set changes only at a pose where both sets are visible and
unoccluded (Remark 1): the segment's goal itself when it is such a pose, else a switch waypoint
chosen in the joint free set, reached while watching the current set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point

from visplan.fields import horizontal, vertical
from visplan.fields.cvf import CvfController, Planner, PlanningError, SceneGeometry, check_step
from visplan.graphs import shortest_path

_ADVANCE_DEPTH_M = 1e-4
"""How deep inside the next leg's cell the robot moves on, where the leg's goal lies deeper [m]."""


@dataclass(frozen=True)
class Leg:
    """One CVF run: a goal pose and the PoIs watched on the way; it modulates in the PoI's own
    cell (``on_poi``, one PoI) or in the star cell of its goal."""

    goal: tuple[float, float, float, float]
    pois: tuple[str, ...]
    on_poi: bool = False


class MissionPlanner:
    """Free sets, paths, waypoint poses and switch points of one scenario (shared geometry)."""

    def __init__(self, scn, scene: SceneGeometry | None = None):
        self.scn = scn
        self.scene = scene if scene is not None else SceneGeometry(scn)
        params = scn.planner
        self.margin_m = float(params.modulation_margin)
        # Waypoints keep this far inside the free set (the first that leaves a path wins), so
        # that the yaw window and the height band are still wide there.
        self.insets_m = (0.25, 0.12, 0.05, 0.02, 0.008, 0.003, 0.0015)

    def free_set(self, poi_ids):
        """Positions the planner may use while watching ``poi_ids``: the scene's working set."""
        return self.scene.working_set(poi_ids)

    def pose_at(self, xy, poi_ids) -> tuple[float, float, float, float] | None:
        """An admissible pose at a position: the yaw in the middle of the joint window (the
        horizontal FoV window narrowed to where the height bands meet) and the height in the
        middle of the joint band (``None`` where either is empty); both as the planner keeps
        them, tightened by the tracking margin."""
        scn = self.scn
        scene = self.scene
        pois = [scn.poi(pid).position for pid in poi_ids]
        x, y = float(xy[0]), float(xy[1])
        bearing = math.atan2(pois[0][1] - y, pois[0][0] - x)
        f_lo, f_hi = self._window((x, y, 0.0, bearing), poi_ids)
        if f_hi - f_lo <= 0.0:
            return None
        yaw = horizontal.wrap_angle(0.5 * (f_lo + f_hi))
        z_lo, z_hi, _, _ = vertical.height_band(
            x, y, yaw, pois, math.tan(scene.half_fov_v), scene.z_floor_m + 0.1, scene.z_ceiling_m - 0.1
        )
        if z_hi - z_lo <= 4.0 * scn.planner.eps_z:
            return None
        return (x, y, 0.5 * (z_lo + z_hi), yaw)

    def path(self, start_xy, goal_xy, poi_ids) -> list[tuple[float, float]]:
        """Shortest path (list of points, start and goal included) through the free set of
        ``poi_ids``, by a visibility graph of its corners pulled inside it (by the largest of
        ``insets_m`` that still joins start and goal). Edges between corners keep half the inset
        clear of the boundary too: a chord past a curved boundary (a stand-off disc) would
        otherwise graze it, and a leg's goal there would barely see the one before."""
        free = self.free_set(poi_ids)
        for inset in self.insets_m:
            inner = free.buffer(-inset, quad_segs=2).simplify(min(0.01, 0.2 * inset))
            path = _visibility_path(free, free.buffer(-0.5 * inset, quad_segs=2), inner, start_xy, goal_xy)
            if path is not None:
                return path
        # A passage narrower than the smallest inset: its corners may only graze the boundary.
        path = _visibility_path(free, free, inner, start_xy, goal_xy)
        if path is not None:
            return path
        raise PlanningError("goal", "not reachable from the start through the positions that see the PoIs")

    def planner(self, goal, poi_ids, on_poi: bool = False) -> Planner:
        """The CVF of a leg, built once per goal, PoI set and cell (shared through the scene)."""
        return self.scene.planner(goal, poi_ids, on_poi)

    def check_reachable(self, y_from, goal, poi_ids, field: str = "goal", origin: str = "the start") -> None:
        """Raise :class:`PlanningError` unless ``goal`` lies in the component of the working set
        that holds ``y_from`` (the planner flies only inside it)."""
        component = self.scene.working_component(poi_ids, y_from[:2])
        if component.is_empty or not component.covers(Point(goal[:2])):
            raise PlanningError(
                field,
                f"not reachable from {origin}: no way joins them through the positions that keep "
                f"{', '.join(poi_ids)} in view (the working set is split there)",
            )

    def legs(self, y_start, goal, poi_ids) -> list[Leg]:
        """Legs from a state to a goal pose watching ``poi_ids``.

        One leg in the PoI's own cell (the paper's field: modulation around the occluded region)
        when it holds start and goal and the straight way between them keeps clear of every
        stand-off disc and of the crowd near it; else one leg in the goal's star cell when that
        holds the start; else a chain along the shortest path through the working set.

        Each chained leg's cell is the star cell of its own goal: the path's previous corner lies in it
        (the edge between them is in the working set), and the reference point is where the
        attraction vanishes, so the reference direction is never needed where it is undefined.
        The cells' outward-turned shadow edges shave a little more than the working set does, more
        the longer the edge, so an edge whose start falls outside its goal's cell is split in
        half until it does not.
        """
        poi_ids = tuple(poi_ids)
        goal = tuple(goal)
        if len(poi_ids) == 1 and self._poi_cell_fits(y_start, goal, poi_ids):
            return [Leg(goal, poi_ids, on_poi=True)]
        if self._inside(self.planner(goal, poi_ids), y_start):
            return [Leg(goal, poi_ids)]
        self.check_reachable(y_start, goal, poi_ids)
        path = self.path(y_start[:2], goal[:2], poi_ids)
        poses = [tuple(y_start)]
        for b in path[1:]:
            pose = goal if b == path[-1] else self.pose_at(b, poi_ids)
            if pose is None:
                raise PlanningError("goal", f"no admissible pose at the waypoint ({b[0]:.2f}, {b[1]:.2f})")
            poses.append(pose)
        k = 1
        while k < len(poses):
            a, b = poses[k - 1], poses[k]
            if not self._inside(self.planner(b, poi_ids), a, margin_m=0.005) and math.dist(a[:2], b[:2]) > 0.01:
                mid = self.pose_at(((a[0] + b[0]) / 2, (a[1] + b[1]) / 2), poi_ids)
                if mid is not None:
                    poses.insert(k, mid)
                    continue
            k += 1
        return [Leg(pose, poi_ids) for pose in poses[1:]]

    def _poi_cell_fits(self, y_start, goal, poi_ids) -> bool:
        """Whether one leg in the PoI's own cell joins start and goal: both inside it, the
        straight way between them farther than the modulation range from every stand-off disc,
        and no grown shadow within that range of the PoI's disc (where disc and shadow meet, the
        slide around the disc can run into a dead end that only a path avoids)."""
        planner = self.planner(goal, poi_ids, on_poi=True)
        if not (self._inside(planner, y_start) and self._inside(planner, goal)):
            return False
        reach = planner.disc_radius_m + planner.range_m
        segment = shapely.LineString([y_start[:2], goal[:2]])
        if any(segment.distance(Point(c)) < reach for c in planner.disc_centres_xy):
            return False
        crowd = self.scene.grown_shadows(poi_ids[0])
        return crowd.is_empty or crowd.distance(Point(planner.pois_xy[0])) >= reach

    @staticmethod
    def _inside(planner: Planner, y, margin_m: float = 0.02) -> bool:
        return min(planner.planner_margins(y).values()) > margin_m

    def switch_pose(self, from_pose, to_goal, current, following) -> tuple[float, float, float, float]:
        """A pose where both PoI sets are visible, reachable while watching ``current``: the one
        that makes the detour from ``from_pose`` to ``to_goal`` shortest."""
        both = tuple(sorted(set(current) | set(following)))
        joint = self.free_set(both).buffer(-self.insets_m[1])
        joint = joint.intersection(self.scene.working_component(current, from_pose[:2]))
        if self.scene.outside_working_set(to_goal[:2], following) is None:
            joint = joint.intersection(self.scene.working_component(following, to_goal[:2]))
        if joint.is_empty:
            raise PlanningError("mission", f"no position sees {', '.join(both)} together, reachable from here and on to the goal")
        step = 0.1
        minx, miny, maxx, maxy = joint.bounds
        xs, ys = np.meshgrid(np.arange(minx, maxx + step, step), np.arange(miny, maxy + step, step))
        cand = np.column_stack([xs.ravel(), ys.ravel()])
        cand = cand[shapely.covers(joint, shapely.points(cand))]
        if not len(cand):
            cand = np.array([joint.representative_point().coords[0]])
        cost = np.linalg.norm(cand - np.asarray(from_pose[:2]), axis=1) + np.linalg.norm(
            cand - np.asarray(to_goal[:2]), axis=1
        )
        for k in np.argsort(cost):
            pose = self.pose_at(cand[k], both)
            if pose is not None and self._safe_switch(pose, current, both):
                return pose
        raise PlanningError("mission", f"no pose sees {', '.join(both)} together with a yaw the switch can hold")

    def _safe_switch(self, pose, current, both) -> bool:
        """Whether the watched set may switch at ``pose``: its yaw sits where the current set's
        barrier leaves it alone (``xi`` in ``[mu, 1 - mu]``), and the joint window is wide
        enough that arriving within the yaw tolerance (plus a degree) keeps every PoI in view."""
        scn = self.scn
        tol_yaw = float(scn.planner.goal_tolerance[1])
        f_lo, f_hi = self._window(pose, both)
        if min(pose[3] - f_lo, f_hi - pose[3]) < tol_yaw + math.radians(1.0):
            return False
        f_lo, f_hi = self._window(pose, current)
        mu = float(scn.planner.mu)
        return f_lo + mu * (f_hi - f_lo) <= pose[3] <= f_hi - mu * (f_hi - f_lo)

    def _window(self, pose, poi_ids) -> tuple[float, float]:
        """The yaw window at a pose for ``poi_ids`` (horizontal, narrowed to the yaws at which
        the height bands meet, the half-angles less the tracking margin), unwrapped around the
        pose's yaw."""
        pois = [self.scn.poi(pid).position for pid in poi_ids]
        x, y, _, yaw = pose
        f_lo, f_hi, g_lo, g_hi = horizontal.yaw_window(x, y, yaw, [p[:2] for p in pois], self.scene.half_fov_h)
        pairs = horizontal.vertical_pairs(pois, self.scene.half_fov_v)
        f_lo, f_hi, _, _ = horizontal.joint_window(x, y, yaw, f_lo, f_hi, g_lo, g_hi, pairs)
        return f_lo, f_hi


def goal_reached(scn, y, goal) -> bool:
    """Within the scenario's goal tolerance ``(position m, yaw rad)`` of ``goal``."""
    tol_pos, tol_yaw = scn.planner.goal_tolerance
    return math.dist(y[:3], goal[:3]) <= tol_pos and abs(horizontal.wrap_angle(y[3] - goal[3])) <= tol_yaw


def _visibility_path(free, clear, inner, start_xy, goal_xy):
    """Dijkstra over the visibility graph of ``inner``'s corners plus start and goal, edges
    being segments that ``clear`` covers (``free``, for an edge from the start or to the goal,
    which may lie closer to the boundary); ``None`` when start and goal are not joined."""
    nodes = [tuple(start_xy), tuple(goal_xy)]
    for polygon in _polygons(inner):
        for ring in [polygon.exterior, *polygon.interiors]:
            nodes.extend(tuple(c) for c in np.asarray(ring.coords)[:-1])
    pts = np.asarray(nodes, dtype=float)
    n = len(pts)
    i, j = np.triu_indices(n, k=1)
    lines = np.asarray(shapely.linestrings(np.stack([pts[i], pts[j]], axis=1)))
    at_ends = (i <= 1) | (j <= 1)
    # Each edge is tested against its own set only; prepared, the sets answer the many tests
    # of one query without re-indexing their edges for each.
    shapely.prepare(free)
    shapely.prepare(clear)
    ok = np.empty(len(lines), dtype=bool)
    ok[at_ends] = shapely.covers(free, lines[at_ends])
    ok[~at_ends] = shapely.covers(clear, lines[~at_ends])
    route = shortest_path(n, np.stack([i[ok], j[ok]], axis=1), np.linalg.norm(pts[i[ok]] - pts[j[ok]], axis=1), 0, 1)
    return None if route is None else [tuple(pts[k]) for k in route]


def _polygons(geometry) -> list:
    if geometry.is_empty:
        return []
    return list(geometry.geoms) if hasattr(geometry, "geoms") else [geometry]


class MissionController:
    """The CVF over a whole mission: legs, cells and PoI switches, each step guarded.

    ``active_pois`` is the set the robot keeps visible at the current step; ``switches`` records
    ``(step, from_set, to_set)`` for every change of it.
    """

    solve_times_s: list[float] | None = None
    """The CVF solves no optimisation: no solve times."""

    def __init__(self, scn, scene: SceneGeometry | None = None, guarded: bool = True, guard_bound: bool = True):
        self.scn = scn
        self.guarded = guarded
        self.guard_bound = guard_bound
        """``False``: the guard checks every step in full (:class:`visplan.fields.cvf.CvfController`)."""
        self.mission = MissionPlanner(scn, scene)
        self.scene = self.mission.scene
        self.dt_s = float(scn.planner.dt)
        self.segments = scn.segments()
        self.segment_index = 0
        self.active_pois = tuple(self.segments[0].pois)
        self.switches: list[tuple[int, tuple[str, ...], tuple[str, ...]]] = []
        self._legs: list[Leg] = []
        self._leg_index = 0
        self._pending_switch: tuple[str, ...] | None = None
        self._controller: CvfController | None = None
        self._planners: list[Planner] = []
        self._step = 0
        self._past_interventions = 0

    @property
    def guard_interventions(self) -> int:
        """Steps at which the guard had to shrink the input, over the whole run so far."""
        current = self._controller.guard_interventions if self._controller is not None else 0
        return self._past_interventions + current

    @property
    def planner(self) -> Planner | None:
        """The planner of the current leg."""
        return self._controller.planner if self._controller is not None else None

    def start(self, y) -> None:
        """Plan from the start state; raises :class:`PlanningError` for a refused start or goal,
        or a step the discrete flight cannot follow the field with (:func:`visplan.fields.cvf.check_step`)."""
        check_step(self.scn)
        y = tuple(float(v) for v in y)
        fields = ["goal"] if len(self.segments) == 1 else [f"mission[{k}].goal" for k in range(len(self.segments))]
        for field, segment in zip(fields, self.segments):
            self.mission.planner(segment.goal, segment.pois).check_goal(field)
        first = self.segments[0]
        self.mission.planner(first.goal, first.pois).check_start(y)
        self.mission.check_reachable(y, first.goal, first.pois, fields[0])
        # A later segment starts where the previous one ends when that pose serves both sets;
        # otherwise from a switch pose that sees both: one must exist, reachable both ways.
        for k in range(1, len(self.segments)):
            before, segment = self.segments[k - 1], self.segments[k]
            if set(before.pois) != set(segment.pois) and not self._switchable_at(before.goal, segment):
                try:
                    self.mission.switch_pose(before.goal, segment.goal, before.pois, segment.pois)
                except PlanningError as err:
                    raise PlanningError(f"mission[{k}]", err.message) from None
            elif self.scene.outside_working_set(before.goal[:2], segment.pois) is None:
                self.mission.check_reachable(before.goal, segment.goal, segment.pois, fields[k], fields[k - 1])
        self._plan_segment(y)

    def _plan_segment(self, y) -> None:
        segment = self.segments[self.segment_index]
        self._set_legs(self.mission.legs(y, segment.goal, segment.pois))
        self._pending_switch = None

    def _set_legs(self, legs: list[Leg]) -> None:
        self._legs = legs
        self._planners = [self.mission.planner(leg.goal, leg.pois, leg.on_poi) for leg in legs]
        # Where a path hugs a boundary, a leg's goal may lie less than 0.1 mm inside the next
        # cell: then half its depth will do, since the robot converges to the goal.
        self._advance_depth_m = [
            min(_ADVANCE_DEPTH_M, 0.5 * min(nxt.planner_margins(leg.goal).values()))
            for leg, nxt in zip(legs, self._planners[1:])
        ]
        self._leg_index = 0
        self._use_leg(0)

    def _use_leg(self, index: int) -> None:
        self._leg_index = index
        if self._controller is not None:
            self._past_interventions += self._controller.guard_interventions
        self._controller = CvfController(self._planners[index], self.dt_s, guarded=self.guarded, guard_bound=self.guard_bound)

    def finished(self, y) -> bool:
        """Whether the last segment's goal is reached."""
        last = self.segment_index == len(self.segments) - 1
        return last and self._pending_switch is None and goal_reached(self.scn, y, self.segments[-1].goal)

    def _advance(self, y) -> None:
        self._advance_leg(y)
        self._advance_segment(y)

    def _advance_leg(self, y) -> None:
        nxt = self._leg_index + 1
        if nxt < len(self._planners):
            # Move on once inside the next leg's cell, and only then: the straight way to a
            # goal is free only from inside its star cell. This leg's goal lies inside that
            # cell (MissionPlanner.legs), and the robot converges to it, so it gets there.
            if min(self._planners[nxt].planner_margins(y).values()) > self._advance_depth_m[self._leg_index]:
                self._use_leg(nxt)

    def _advance_segment(self, y) -> None:
        """The step's decision on the mission's segments: a pending switch, or the next segment
        once this one's goal is reached (the C kernel flies the steps between them)."""
        if self._pending_switch is not None:
            if self._can_start_segment(y):
                self._switch(self._pending_switch, y)
            return
        segment = self.segments[self.segment_index]
        if self.segment_index + 1 < len(self.segments) and goal_reached(self.scn, y, segment.goal):
            following = tuple(self.segments[self.segment_index + 1].pois)
            self.segment_index += 1
            if set(following) == set(self.active_pois):
                self._plan_segment(y)
                return
            if self._can_start_segment(y):
                self._switch(following, y)
                return
            pose = self.mission.switch_pose(y, self.segments[self.segment_index].goal, self.active_pois, following)
            self._set_legs(self.mission.legs(y, pose, self.active_pois))
            self._pending_switch = following

    def _can_start_segment(self, y) -> bool:
        """Whether the watched set may switch to the current segment's PoIs here."""
        return self._switchable_at(y, self.segments[self.segment_index])

    def _switchable_at(self, y, segment) -> bool:
        """Whether ``segment``'s PoIs are all visible at ``y``, with a small margin, and ``y`` is
        inside its working set, in the component that holds the segment's goal."""
        target = self.mission.planner(segment.goal, segment.pois)
        if target.violations(y, margin_m=0.01) or self.scene.depth_in_working_set(y[:2], segment.pois) <= 0.02:
            return False
        return self.scene.working_component(segment.pois, y[:2]).covers(Point(segment.goal[:2]))

    def _switch(self, following, y) -> None:
        self.switches.append((self._step, tuple(self.active_pois), tuple(following)))
        self.active_pois = tuple(following)
        self._plan_segment(y)

    def velocity(self, t_s: float, y) -> np.ndarray:
        """The guarded CVF input for the current leg."""
        y = tuple(map(float, y))
        self._advance(y)
        self._step += 1
        assert self._controller is not None, "start() plans the first leg"
        return self._controller.velocity(t_s, y)


class SegmentSequence:
    """A per-segment controller (a baseline) run over a mission: the next segment starts when
    the current goal is within tolerance; the watched set is the segment's, with no switch logic
    (a baseline that loses sight of the new set shows it)."""

    guard_interventions: int | None = None
    """The baselines fly without a guard: nothing to count."""

    def __init__(self, scn, factory):
        self.scn = scn
        self.factory = factory
        self.segments = scn.segments()
        self.segment_index = 0
        self.active_pois = tuple(self.segments[0].pois)
        self.switches: list[tuple[int, tuple[str, ...], tuple[str, ...]]] = []
        self._controller = None
        self._earlier_solves_s: list[float] = []
        self._step = 0

    @property
    def solve_times_s(self) -> list[float] | None:
        """Wall times of every optimisation the segment controllers ran (``None`` for a
        controller that solves nothing)."""
        current = getattr(self._controller, "solve_times_s", None)
        if current is None:
            return None
        return self._earlier_solves_s + list(current)

    def start(self, y) -> None:
        """Build the first segment's controller."""
        self._controller = self.factory(self.scn, self.segments[0])

    def finished(self, y) -> bool:
        """Whether the last segment's goal is reached."""
        return self.segment_index == len(self.segments) - 1 and goal_reached(self.scn, y, self.segments[-1].goal)

    def velocity(self, t_s: float, y) -> np.ndarray:
        """The segment controller's input, moving to the next segment at each goal."""
        if self.segment_index + 1 < len(self.segments) and goal_reached(self.scn, y, self.segments[self.segment_index].goal):
            self.segment_index += 1
            following = tuple(self.segments[self.segment_index].pois)
            if following != self.active_pois:
                self.switches.append((self._step, self.active_pois, following))
            self.active_pois = following
            self._earlier_solves_s.extend(getattr(self._controller, "solve_times_s", None) or [])
            self._controller = self.factory(self.scn, self.segments[self.segment_index])
        self._step += 1
        assert self._controller is not None, "start() builds the first segment's controller"
        return np.asarray(self._controller.velocity(t_s, np.asarray(y)), dtype=float)
