"""Hard but legal single-PoI layouts, drawn from the exact admissible set and labelled apart
from the planner.

Nothing here asks ``visplan`` what it accepts: the admissible positions are rebuilt from the
constraints (FoV, line of sight past the original obstacles, the vehicle radius, the stand-off
discs, the workspace) with shapely and ``tests.checker``; a start-goal pair is labelled connected
or not by a flood fill of a 5 mm grid of that set (``scipy.ndimage.label``, 4-connected: it
joins every passage wider than 7.1 mm in any direction), and *comfortable* when both poses lie
at least 3 cm (and, for the angles, 1.5 degrees) inside every constraint.

For one PoI an admissible yaw and height exist at every admissible position (the bearing and
the PoI's own height), and the set of them varies continuously, so the 4-D admissible set is
connected exactly where its floor plan is: the flood fill is planar.

Categories (each seeded):

* ``near``: one to three obstacles 0.3-0.5 m from the PoI, start and goal on opposite sides;
* ``shadow_goal``: the goal 1-30 cm beside a shadow edge, on its visible side;
* ``narrow_fov``: half FoVs of 20-30 degrees;
* ``corridor``: a wall with a narrow gap (0.25-0.5 m) between start and goal;
* ``clutter``: 10-20 obstacles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import shapely
from scipy import ndimage
from shapely.affinity import rotate, translate

from tests.checker import occluded_region
from visplan.scenario import Camera, MissionSegment, Obstacle, Poi, Scenario, Workspace

CATEGORIES = ("near", "shadow_goal", "narrow_fov", "corridor", "clutter")
COMFORT_M = 0.03
"""How far inside every metric constraint a comfortable pose lies [m]."""
COMFORT_RAD = math.radians(1.5)
"""How far inside every angular constraint (yaw window, shadow edge bearing) [rad]."""
GRID_M = 0.005


@dataclass(frozen=True)
class LegalCase:
    """A scenario whose start and goal are admissible, labelled independently."""

    scenario: Scenario
    category: str
    seed: int
    connected: bool
    """Start and goal in one component of the admissible floor plan (grid flood fill)."""
    comfortable: bool
    """Both at least ``COMFORT_M`` and ``COMFORT_RAD`` inside the exact set."""
    goal_to_shadow_m: float
    """Floor-plan distance from the goal to the nearest occluded point [m]."""


def admissible_floor_plan(scn: Scenario) -> shapely.Geometry:
    """Positions where some yaw and height keep every PoI visible: the workspace less the
    obstacles grown by the vehicle radius, the shadows of the obstacles as they are and the
    stand-off discs (one PoI: a pose exists wherever these hold)."""
    ws = shapely.box(*scn.workspace.min_xy, *scn.workspace.max_xy)
    blocked = [shapely.Polygon(o.polygon).buffer(scn.vehicle_radius, quad_segs=32) for o in scn.obstacles]
    blocked += [occluded_region(scn, p.id) for p in scn.pois]
    blocked += [shapely.Point(p.position[:2]).buffer(scn.standoff, quad_segs=64) for p in scn.pois]
    return ws.difference(shapely.union_all(blocked))


def label_grid(scn: Scenario, region: shapely.Geometry) -> tuple[np.ndarray, np.ndarray]:
    """Component labels of the grid cells whose centres lie in ``region`` (4-connected), and
    the grid's origin; 0 = outside."""
    lo = np.asarray(scn.workspace.min_xy)
    hi = np.asarray(scn.workspace.max_xy)
    nx, ny = np.ceil((hi - lo) / GRID_M).astype(int)
    xs = lo[0] + (np.arange(nx) + 0.5) * GRID_M
    ys = lo[1] + (np.arange(ny) + 0.5) * GRID_M
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    inside = shapely.contains_xy(region, X, Y)
    labels, _ = ndimage.label(inside)
    return labels, lo


def grid_label(labels: np.ndarray, origin: np.ndarray, p_xy) -> int:
    i, j = ((np.asarray(p_xy[:2]) - origin) / GRID_M).astype(int)
    return int(labels[i, j])


def _random_shape(rng: np.random.Generator, size=(0.2, 1.4)) -> shapely.Polygon:
    if rng.random() < 0.3:
        a, b, t = rng.uniform(0.6, 1.4), rng.uniform(0.6, 1.4), rng.uniform(0.2, 0.4)
        shape = shapely.Polygon([(0, 0), (a, 0), (a, t), (t, t), (t, b), (0, b)])
    else:
        shape = shapely.box(0.0, 0.0, rng.uniform(*size), rng.uniform(*size))
    shape = rotate(shape, rng.uniform(0.0, 180.0), origin="centroid")
    c = shape.centroid
    return translate(shape, -c.x, -c.y)


def _obstacles(polygons) -> tuple[Obstacle, ...]:
    return tuple(
        Obstacle(f"obs{i}", tuple((round(float(x), 6), round(float(y), 6)) for x, y in np.asarray(p.exterior.coords)[:-1]), None)
        for i, p in enumerate(polygons)
    )


def _place(rng, polygons, q, inner, min_gap_m, poi_range_m=(0.6, math.inf), size=(0.2, 1.4)) -> None:
    """Add one random obstacle inside ``inner`` at ``poi_range_m`` from the PoI."""
    for _ in range(60):
        shape = translate(_random_shape(rng, size), *rng.uniform(inner.bounds[0], inner.bounds[2], 2))
        d = shape.distance(q)
        if inner.contains(shape) and poi_range_m[0] <= d <= poi_range_m[1] and all(shape.distance(p) >= min_gap_m for p in polygons):
            polygons.append(shape)
            return


def _near_obstacle(rng, q: shapely.Point, polygons) -> None:
    """An obstacle whose nearest point lies 0.3-0.5 m from the PoI."""
    for _ in range(60):
        shape = _random_shape(rng, (0.2, 0.8))
        direction = rng.uniform(0.0, 2.0 * math.pi)
        u = np.array([math.cos(direction), math.sin(direction)])
        target = rng.uniform(0.3, 0.5)
        # Slide the shape out along u until its nearest point is at the target distance.
        lo_s, hi_s = 0.0, 3.0
        for _ in range(40):
            s = 0.5 * (lo_s + hi_s)
            if translate(shape, *(np.asarray(q.coords[0]) + s * u)).distance(q) < target:
                lo_s = s
            else:
                hi_s = s
        placed = translate(shape, *(np.asarray(q.coords[0]) + hi_s * u))
        if shapely.box(-3.8, -3.8, 3.8, 3.8).contains(placed) and all(placed.distance(p) >= 0.15 for p in polygons):
            polygons.append(placed)
            return


def _corridor(rng, q: shapely.Point, polygons) -> None:
    """A long wall between two halves of the workspace with one narrow gap, away from the PoI."""
    gap = rng.uniform(0.25, 0.5)
    thickness = rng.uniform(0.1, 0.3)
    offset = rng.uniform(0.8, 1.8) * (1 if rng.random() < 0.5 else -1)
    gap_at = rng.uniform(-2.0, 2.0)
    angle = rng.uniform(-30.0, 30.0)
    left = shapely.box(-3.6, offset, gap_at - gap / 2, offset + thickness)
    right = shapely.box(gap_at + gap / 2, offset, 3.6, offset + thickness)
    centre = np.asarray(q.coords[0])
    for wall in (left, right):
        wall = translate(rotate(wall, angle, origin=(0.0, 0.0)), *centre)
        wall = wall.intersection(shapely.box(-3.8, -3.8, 3.8, 3.8))
        if isinstance(wall, shapely.Polygon) and wall.area > 0.01:
            polygons.append(shapely.geometry.polygon.orient(wall))


def _pose(rng, scn: Scenario, xy, comfortable_angles: bool) -> tuple[float, float, float, float] | None:
    """An admissible yaw and height at a position: the yaw at least 1.5 degrees inside the
    window (when asked), the height at least 3 cm inside the band."""
    poi = np.asarray(scn.pois[0].position)
    bearing = math.atan2(poi[1] - xy[1], poi[0] - xy[0])
    ah = scn.camera.half_fov_h
    keep = COMFORT_RAD if comfortable_angles else 1e-3
    yaw = bearing + rng.uniform(-ah + keep, ah - keep)
    zc = math.hypot(poi[0] - xy[0], poi[1] - xy[1]) * math.cos(yaw - bearing)
    half = math.tan(scn.camera.half_fov_v) * zc
    lo = max(poi[2] - half, scn.workspace.floor) + COMFORT_M
    hi = min(poi[2] + half, scn.workspace.ceiling) - COMFORT_M
    if hi <= lo:
        return None
    yaw = math.remainder(yaw, 2.0 * math.pi)
    return (float(xy[0]), float(xy[1]), float(rng.uniform(lo, hi)), float(yaw))


def _bearing_clear(q_xy, p_xy, occluded, angle_rad: float) -> bool:
    """Whether the arc about the PoI through p, ``angle_rad`` to either side, avoids the
    occluded region (the position is that far in bearing from every shadow edge)."""
    rel = np.asarray(p_xy) - np.asarray(q_xy)
    r = math.hypot(*rel)
    t0 = math.atan2(rel[1], rel[0])
    ts = t0 + np.linspace(-angle_rad, angle_rad, 31)
    arc = shapely.LineString(np.column_stack([q_xy[0] + r * np.cos(ts), q_xy[1] + r * np.sin(ts)]))
    return occluded.is_empty or not arc.intersects(occluded)


def _shadow_goal_xy(rng, scn: Scenario, occluded, region) -> np.ndarray | None:
    """A point 1-30 cm (floor plan) beside a shadow edge, on its visible side, in ``region``."""
    boundary = occluded.boundary
    q = np.asarray(scn.pois[0].position[:2])
    for _ in range(200):
        at = boundary.interpolate(rng.uniform(0.0, boundary.length))
        p = np.asarray(at.coords[0])
        rel = p - q
        r = np.linalg.norm(rel)
        if r < 0.5:
            continue
        u = rel / r
        n = np.array([-u[1], u[0]]) * (1 if rng.random() < 0.5 else -1)
        d = rng.uniform(0.01, 0.30)
        cand = p + d * n
        point = shapely.Point(cand)
        if region.contains(point) and abs(occluded.distance(point) - d) < 0.3 * d:
            return cand
    return None


def legal_case(seed: int, category: str, max_tries: int = 200) -> LegalCase:
    """One case of ``category``; raises ``RuntimeError`` when no layout is found."""
    if category not in CATEGORIES:
        raise ValueError(f"category must be one of {CATEGORIES}, got {category!r}")
    rng = np.random.default_rng([seed, CATEGORIES.index(category), 7])
    ws = Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5))
    inner = shapely.box(-3.8, -3.8, 3.8, 3.8)
    for _ in range(max_tries):
        q_xy = rng.uniform(-2.5, 2.5, 2)
        q = shapely.Point(q_xy)
        poi = Poi("tag0", (float(q_xy[0]), float(q_xy[1]), float(rng.uniform(0.5, 2.0))), tag_id=0)
        half_h = math.radians(rng.uniform(20.0, 30.0) if category == "narrow_fov" else rng.uniform(30.0, 55.0))
        half_v = math.radians(rng.uniform(25.0, 40.0))
        polygons: list[shapely.Polygon] = []
        if category == "near":
            for _ in range(int(rng.integers(1, 4))):
                _near_obstacle(rng, q, polygons)
            for _ in range(int(rng.integers(0, 3))):
                _place(rng, polygons, q, inner, 0.3)
        elif category == "corridor":
            _corridor(rng, q, polygons)
            for _ in range(int(rng.integers(0, 3))):
                _place(rng, polygons, q, inner, 0.3)
        elif category == "clutter":
            for _ in range(int(rng.integers(10, 21))):
                _place(rng, polygons, q, inner, 0.1, (0.4, math.inf), (0.15, 0.7))
        else:
            for _ in range(int(rng.integers(1, 6))):
                _place(rng, polygons, q, inner, 0.3)
        if not polygons or any(p.covers(q) for p in polygons):
            continue
        scn = Scenario(
            workspace=ws,
            input_bounds=(0.5, 0.5, 0.2, 0.3),
            standoff=0.3,
            pois=(poi,),
            start=(0.0, 0.0, 1.0, 0.0),
            goal=(0.0, 0.0, 1.0, 0.0),
            name=f"legal-{category}-{seed}",
            camera=Camera(half_fov_h=half_h, half_fov_v=half_v),
            obstacles=_obstacles(polygons),
        )
        region = admissible_floor_plan(scn)
        occluded = occluded_region(scn, "tag0")
        comfortable_set = region.buffer(-COMFORT_M)
        if comfortable_set.is_empty:
            continue
        start_xy = _sample(rng, comfortable_set)
        if start_xy is None:
            continue
        if category == "shadow_goal":
            if occluded.is_empty:
                continue
            goal_xy = _shadow_goal_xy(rng, scn, occluded, region)
        elif category == "near":
            goal_xy = _opposite(rng, comfortable_set, q_xy, start_xy)
        else:
            goal_xy = _sample(rng, comfortable_set, far_from=start_xy)
        if goal_xy is None:
            continue
        start = _pose(rng, scn, start_xy, True)
        goal = _pose(rng, scn, goal_xy, True)
        if start is None or goal is None:
            continue
        labels, origin = label_grid(scn, region)
        a, b = grid_label(labels, origin, start), grid_label(labels, origin, goal)
        if a == 0 or b == 0:
            continue
        comfortable = all(
            comfortable_set.contains(shapely.Point(p[:2])) and _bearing_clear(q_xy, p[:2], occluded, COMFORT_RAD)
            for p in (start, goal)
        )
        return LegalCase(
            scenario=replace(scn, start=start, goal=goal),
            category=category,
            seed=seed,
            connected=a == b,
            comfortable=comfortable,
            goal_to_shadow_m=float(occluded.distance(shapely.Point(goal[:2]))) if not occluded.is_empty else math.inf,
        )
    raise RuntimeError(f"no legal {category} case for seed {seed}")


def _sample(rng, region, far_from=None, tries: int = 400):
    minx, miny, maxx, maxy = region.bounds
    for _ in range(tries):
        p = rng.uniform([minx, miny], [maxx, maxy])
        if far_from is not None and math.dist(p, far_from) < 1.0:
            continue
        if region.contains(shapely.Point(p)):
            return p
    return None


def _opposite(rng, region, q_xy, start_xy, tries: int = 400):
    a = np.asarray(start_xy) - q_xy
    for _ in range(tries):
        p = _sample(rng, region, far_from=start_xy, tries=1)
        if p is None:
            continue
        b = p - q_xy
        if a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) < math.cos(math.radians(150.0)):
            return p
    return None


@dataclass(frozen=True)
class LegalMission:
    """A two-segment mission (watch ``tag0`` to its goal, then ``tag1`` to the end) whose
    PoI switch needs a pose that sees both, labelled independently."""

    scenario: Scenario
    seed: int
    switchable: bool
    """Some position sees both tags (yaw window at least 2 x 1.5 degrees wide), lies in the
    component of ``tag0``'s admissible floor plan that holds the start and the first goal, and in
    the component of ``tag1``'s that holds the last goal (grid flood fills)."""
    joint_window_deg: float
    """The widest joint yaw window over those positions [deg]."""


def _single(scn: Scenario, poi_id: str) -> Scenario:
    return replace(scn, pois=tuple(p for p in scn.pois if p.id == poi_id) + tuple(p for p in scn.pois if p.id != poi_id))


def _admissible_for(scn: Scenario, poi_id: str) -> shapely.Geometry:
    """The admissible floor plan watching one PoI (every PoI's stand-off disc kept)."""
    ws = shapely.box(*scn.workspace.min_xy, *scn.workspace.max_xy)
    blocked = [shapely.Polygon(o.polygon).buffer(scn.vehicle_radius, quad_segs=32) for o in scn.obstacles]
    blocked.append(occluded_region(scn, poi_id))
    blocked += [shapely.Point(p.position[:2]).buffer(scn.standoff, quad_segs=64) for p in scn.pois]
    return ws.difference(shapely.union_all(blocked))


def legal_mission(seed: int, max_tries: int = 200) -> LegalMission:
    """A mission whose switch lies in a narrow joint window: half FoVs of 20-30 degrees and
    two tags at one height (so that their height bands always meet) 2-4 m apart."""
    rng = np.random.default_rng([seed, 99])
    ws = Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5))
    inner = shapely.box(-3.8, -3.8, 3.8, 3.8)
    for _ in range(max_tries):
        q0 = rng.uniform(-3.0, 3.0, 2)
        q1 = rng.uniform(-3.0, 3.0, 2)
        if not 2.0 <= math.dist(q0, q1) <= 4.0:
            continue
        z_tag = float(rng.uniform(0.6, 1.8))
        pois = (Poi("tag0", (float(q0[0]), float(q0[1]), z_tag), tag_id=0), Poi("tag1", (float(q1[0]), float(q1[1]), z_tag), tag_id=1))
        polygons: list[shapely.Polygon] = []
        for _ in range(int(rng.integers(0, 4))):
            _place(rng, polygons, shapely.MultiPoint([q0, q1]), inner, 0.3)
        half_h = math.radians(rng.uniform(20.0, 30.0))
        scn = Scenario(
            workspace=ws,
            input_bounds=(0.5, 0.5, 0.2, 0.3),
            standoff=0.3,
            pois=pois,
            start=(0.0, 0.0, 1.0, 0.0),
            goal=(0.0, 0.0, 1.0, 0.0),
            name=f"legal-mission-{seed}",
            camera=Camera(half_fov_h=half_h, half_fov_v=math.radians(rng.uniform(25.0, 40.0))),
            obstacles=_obstacles(polygons),
        )
        a0, a1 = _admissible_for(scn, "tag0"), _admissible_for(scn, "tag1")
        c0, c1 = a0.buffer(-COMFORT_M), a1.buffer(-COMFORT_M)
        start_xy, goal0_xy = _sample(rng, c0), _sample(rng, c0)
        goal1_xy = _sample(rng, c1)
        if start_xy is None or goal0_xy is None or goal1_xy is None:
            continue
        start, goal0 = _pose(rng, _single(scn, "tag0"), start_xy, True), _pose(rng, _single(scn, "tag0"), goal0_xy, True)
        goal1 = _pose(rng, _single(scn, "tag1"), goal1_xy, True)
        if start is None or goal0 is None or goal1 is None:
            continue
        labels0, origin = label_grid(scn, a0)
        labels1, _ = label_grid(scn, a1)
        l0 = grid_label(labels0, origin, start)
        if l0 == 0 or grid_label(labels0, origin, goal0) != l0 or grid_label(labels1, origin, goal1) == 0:
            continue
        # The joint window at each grid cell: 2 ah minus the angle between the two bearings.
        lo = np.asarray(ws.min_xy)
        nx, ny = labels0.shape
        X, Y = np.meshgrid(lo[0] + (np.arange(nx) + 0.5) * GRID_M, lo[1] + (np.arange(ny) + 0.5) * GRID_M, indexing="ij")
        b0 = np.arctan2(q0[1] - Y, q0[0] - X)
        b1 = np.arctan2(q1[1] - Y, q1[0] - X)
        width = 2.0 * half_h - np.abs(np.remainder(b0 - b1 + math.pi, 2.0 * math.pi) - math.pi)
        joint = (labels0 == l0) & (labels1 == grid_label(labels1, origin, goal1)) & (width >= 2.0 * COMFORT_RAD)
        mission = (MissionSegment(goal0, ("tag0",)), MissionSegment(goal1, ("tag1",)))
        return LegalMission(
            scenario=replace(scn, start=start, goal=goal1, mission=mission),
            seed=seed,
            switchable=bool(joint.any()),
            joint_window_deg=float(math.degrees(width[joint].max())) if joint.any() else 0.0,
        )
    raise RuntimeError(f"no legal mission for seed {seed}")
