"""Seeded random scenarios for tests, benchmarks and the detection cross-check.

Obstacles are rotated rectangles and L-shapes (non-convex) that do not overlap; starts and goals
are drawn inside the planner's working set (the exact admissible set minus the planner's stated
margins, see :meth:`visplan.Planner.planner_margins`) with an admissible yaw and height.
``kind`` asks for a start–goal pair whose straight segment crosses the occluded region
(``"crossing"``) or that lies on opposite sides of the PoI (``"opposite"``).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import shapely
from shapely.affinity import rotate, translate
from shapely.geometry import Polygon, box

from visplan.errors import VisplanError, echo
from visplan.fields import horizontal, vertical
from visplan.fields.cvf import Planner, PlanningError
from visplan.scenario import Camera, Obstacle, PlannerParams, Poi, Scenario, Workspace

KINDS = ("any", "crossing", "opposite")


def _random_obstacles(rng, n_range, keep_clear_xy, clearance_m: float) -> tuple[Obstacle, ...]:
    polygons: list[Polygon] = []
    for _ in range(int(rng.integers(n_range[0], n_range[1] + 1))):
        for _ in range(30):
            shape = translate(_random_obstacle(rng), *rng.uniform(-3.2, 3.2, 2))
            inside = box(-3.8, -3.8, 3.8, 3.8).contains(shape)
            clear = all(shape.distance(p) > 0.3 for p in polygons)
            if inside and clear and all(shape.distance(shapely.Point(q)) > clearance_m for q in keep_clear_xy):
                polygons.append(shape)
                break
    return tuple(
        Obstacle(f"obs{i}", tuple((float(x), float(y)) for x, y in np.asarray(p.exterior.coords)[:-1]), None)
        for i, p in enumerate(polygons)
    )


def _random_obstacle(rng: np.random.Generator) -> Polygon:
    if rng.random() < 0.3:
        a, b, t = rng.uniform(0.6, 1.4), rng.uniform(0.6, 1.4), rng.uniform(0.2, 0.4)
        shape = Polygon([(0, 0), (a, 0), (a, t), (t, t), (t, b), (0, b)])
    else:
        shape = box(0.0, 0.0, rng.uniform(0.2, 1.4), rng.uniform(0.2, 1.4))
    shape = rotate(shape, rng.uniform(0.0, 180.0), origin="centroid")
    c = shape.centroid
    return translate(shape, -c.x, -c.y)


def random_scenario(
    seed: int,
    kind: str = "any",
    n_obstacles: tuple[int, int] = (1, 5),
    max_tries: int = 400,
    planner: PlannerParams = PlannerParams(),
) -> Scenario:
    """A random admissible single-PoI scenario; raises ``RuntimeError`` if none is found.

    ``planner``: its planner parameters; the start and goal keep to their working set and
    tracking margin."""
    if not isinstance(kind, str) or kind not in KINDS:
        raise VisplanError(f"expected one of {', '.join(KINDS)}, got {echo(kind)}", "kind")
    rng = np.random.default_rng(seed)
    ws = Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5))
    for _ in range(max_tries):
        half_fov_h = math.radians(rng.uniform(30.0, 50.0))
        half_fov_v = math.radians(rng.uniform(25.0, 40.0))
        q = rng.uniform(-3.0, 3.0, 2)
        poi = Poi("tag0", (float(q[0]), float(q[1]), float(rng.uniform(0.4, 2.0))), tag_id=0)
        obstacles = _random_obstacles(rng, n_obstacles, [q], 0.6)
        base = Scenario(
            workspace=ws,
            input_bounds=(0.5, 0.5, 0.2, 0.3),
            standoff=0.3,
            pois=(poi,),
            start=(0.0, 0.0, 1.0, 0.0),
            goal=(0.0, 0.0, 1.0, 0.0),
            name=f"random-{kind}-{seed}",
            camera=Camera(half_fov_h=half_fov_h, half_fov_v=half_fov_v),
            obstacles=obstacles,
            planner=planner,
        )
        pair = _draw_pair(rng, base, kind)
        if pair is not None:
            start, goal = pair
            return replace(base, start=start, goal=goal)
    raise VisplanError(f"no admissible {kind} scenario found for seed {seed}", "seed")




def _draw_pose(rng, planner: Planner, clearance_m: float):
    scn = planner.scn
    for _ in range(200):
        x, y = rng.uniform(-3.8, 3.8, 2)
        margins = planner.planner_margins((x, y, 1.0, 0.0))
        if min(margins.values()) < clearance_m:
            continue
        f_lo, f_hi, _, _ = planner.window(x, y, 0.0)
        yaw = horizontal.wrap_angle(f_lo + rng.uniform(0.1, 0.9) * (f_hi - f_lo))
        z_lo, z_hi, _, _ = vertical.height_band(x, y, yaw, planner.pois_xyz, planner.tan_v, 0.1, scn.workspace.max[2] - 0.1)
        if z_hi - z_lo < 0.2:
            continue
        z = rng.uniform(z_lo + 0.05, z_hi - 0.05)
        pose = (float(x), float(y), float(z), float(yaw))
        if not planner.violations(pose, margin_m=1e-3):
            return pose
    return None


def _draw_pair(rng, base: Scenario, kind: str):
    planner = Planner(base)
    occluded = box(-4, -4, 4, 4).difference(planner.region)
    q = np.asarray(planner.pois_xy[0])
    for _ in range(60):
        start = _draw_pose(rng, planner, 0.03)
        goal = _draw_pose(rng, planner, 0.03)
        if start is None or goal is None:
            return None
        if math.dist(start[:2], goal[:2]) < 1.0:
            continue
        if kind == "crossing" and not shapely.LineString([start[:2], goal[:2]]).intersects(occluded):
            continue
        if kind == "opposite":
            a = np.asarray(start[:2]) - q
            b = np.asarray(goal[:2]) - q
            if a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) > math.cos(math.radians(150.0)):
                continue
        candidate = replace(base, start=start, goal=goal)
        try:
            checked = Planner(candidate)
            checked.check_start(start)
            checked.check_goal()
        except PlanningError:
            continue
        return start, goal
    return None


def random_multi_scenario(seed: int, n_pois: int = 2, n_obstacles: tuple[int, int] = (0, 4), max_tries: int = 200) -> Scenario:
    """A random scenario watching ``n_pois`` PoIs at different heights together, with start
    and goal admissible and in one connected component of the free set (the positions where
    some yaw and height see every PoI, outside the planner's margins); half FoVs on both sides
    of 45 degrees. Raises ``RuntimeError`` if none is found."""
    from visplan.mission import MissionPlanner

    rng = np.random.default_rng(10_000 + seed)
    ws = Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5))
    for _ in range(max_tries):
        qs = []
        while len(qs) < n_pois:
            q = rng.uniform(-3.0, 3.0, 2)
            if all(np.linalg.norm(q - other) > 1.0 for other in qs):
                qs.append(q)
        pois = tuple(
            Poi(f"tag{i}", (float(q[0]), float(q[1]), float(rng.uniform(0.5, 2.0))), tag_id=i) for i, q in enumerate(qs)
        )
        base = Scenario(
            workspace=ws,
            input_bounds=(0.5, 0.5, 0.2, 0.3),
            standoff=0.3,
            pois=pois,
            start=(0.0, 0.0, 1.0, 0.0),
            goal=(0.0, 0.0, 1.0, 0.0),
            name=f"random-{n_pois}pois-{seed}",
            camera=Camera(half_fov_h=math.radians(rng.uniform(35.0, 60.0)), half_fov_v=math.radians(rng.uniform(30.0, 45.0))),
            obstacles=_random_obstacles(rng, n_obstacles, qs, 0.6),
        )
        ids = tuple(p.id for p in pois)
        free = MissionPlanner(base).free_set(ids)
        parts = [p for p in getattr(free, "geoms", [free]) if p.area > 1.0]
        if not parts:
            continue
        inner = max(parts, key=lambda p: p.area).buffer(-0.05)
        part = max(getattr(inner, "geoms", [inner]), key=lambda p: p.area)
        if part.is_empty:
            continue
        planner = Planner(base)
        poses = []
        for _ in range(400):
            xy = rng.uniform(-3.9, 3.9, 2)
            if not part.covers(shapely.Point(xy)):
                continue
            f_lo, f_hi, _, _ = planner.window(xy[0], xy[1], math.atan2(qs[0][1] - xy[1], qs[0][0] - xy[0]))
            if f_hi - f_lo < math.radians(6.0):
                continue
            yaw = horizontal.wrap_angle(f_lo + rng.uniform(0.15, 0.85) * (f_hi - f_lo))
            z_lo, z_hi, _, _ = vertical.height_band(xy[0], xy[1], yaw, planner.pois_xyz, planner.tan_v, 0.1, 2.4)
            if z_hi - z_lo < 0.2:
                continue
            pose = (float(xy[0]), float(xy[1]), float(rng.uniform(z_lo + 0.05, z_hi - 0.05)), float(yaw))
            if planner.violations(pose, margin_m=1e-3):
                continue
            if poses and math.dist(poses[0][:2], pose[:2]) < 1.5:
                continue
            poses.append(pose)
            if len(poses) == 2:
                break
        if len(poses) < 2:
            continue
        candidate = replace(base, start=poses[0], goal=poses[1])
        try:
            Planner(candidate).check_goal()
        except PlanningError:
            continue
        return candidate
    raise VisplanError(f"no admissible {n_pois}-PoI scenario found for seed {seed}", "seed")
