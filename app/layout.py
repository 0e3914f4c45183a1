"""*Check my layout*: how near each pose of a scenario (the start, the waypoints, the goal) is to
breaking a constraint, and, for a pose that breaks one, the nearest admissible pose.

Margins are those of ``visplan.metrics.trajectory_margins`` (metres, or the inputs' units; at
most :data:`visplan.metrics.VIOLATION_TOL` holds, above it is broken), taken with the PoIs the
pose's leg watches. The nearest admissible pose (with :data:`SPARE_M` to spare) keeps the
pose's height and is searched on rings around it, each candidate at its own yaw and at the yaw that faces the watched PoIs:
the first ring holding an admissible candidate is the nearest part of the admissible region
(to the ring spacing), so the pose moves into the component of the admissible region nearest
to it.

:func:`exclusion_picture` draws why: for each pose that breaks its closest constraint, or has
less than :data:`NEAR_M` to spare on it, the region or line on the floor that excludes it (the
obstacle's shadow for the PoI, the FoV wedge and the bearing outside it, the height band at the
pose, the stand-off disc, the obstacle grown by the vehicle radius, the workspace wall), in the
teaching views' colours, with a short label and a faint line to the nearest admissible pose. It
returns plain arrays; ``visplan_app.exclusion`` makes them the scene nodes each browser is sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from visplan.camera import fov_margins
from visplan.fields.vertical import height_band
from visplan.geometry import obstacle_polygons, occluded_region
from visplan.metrics import VIOLATION_TOL, trajectory_margins
from visplan.scenario import Scenario

from .plan import ObjectRef
from .teaching import (
    ARC_RADIUS_M,
    BAND_RGB,
    FLOOR_LIFT_M,
    WEDGE_MAX_M,
    WEDGE_RGB,
    WINDOW_BARRIER_RGB,
    WINDOW_FREE_RGB,
    WINDOW_POLE_RGB,
)

#: The rings of the nearest-pose search: this far apart (m), this far out at most (m), and this
#: many candidates around each (a ring of radius r, 2 pi r / count apart: 2 cm at 10 cm out).
RING_STEP_M = 0.05
RING_REACH_M = 4.0
RING_POINTS = 48

#: The pose offered keeps every constraint with this much to spare (m): the planner keeps a
#: working set a little inside the admissible region (a few millimetres beyond the vehicle
#: radius and the walls, shadow edges turned a degree outward, a centimetre or two beyond the
#: virtual obstacles), and a pose on the region's very edge would be refused again.
SPARE_M = 0.1


@dataclass(frozen=True)
class PoseCheck:
    """One pose: what it is called, its object, its state, the PoIs its leg watches, and the
    constraint closest to active with its margin (> :data:`VIOLATION_TOL`: broken)."""

    title: str
    target: ObjectRef
    state: tuple[float, float, float, float]
    pois: tuple[str, ...]
    closest: str
    margin: float

    @property
    def admissible(self) -> bool:
        return self.margin <= VIOLATION_TOL


def _closest(scn: Scenario, states: np.ndarray, pois: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Per state: the largest margin, its constraint's index, the constraints' names."""
    margins = trajectory_margins(scn, states, [list(pois)] * len(states))
    names = [name for name in margins if name != "input"]
    table = np.stack([np.nan_to_num(np.asarray(margins[name], dtype=float), nan=-np.inf) for name in names])
    index = np.argmax(table, axis=0)
    return table[index, np.arange(len(states))], index, names


def pose_checks(scn: Scenario) -> list[PoseCheck]:
    """Every pose of the scenario with its closest constraint: the start (watching the first
    leg's PoIs), each waypoint (its leg's) and the goal (the last leg's)."""
    segments = scn.segments()
    poses = [("start", ObjectRef("start"), scn.start, segments[0].pois)]
    for index, segment in enumerate(segments[:-1]):
        poses.append((f"waypoint {index + 1}", ObjectRef("mission", str(index)), segment.goal, segment.pois))
    poses.append(("goal", ObjectRef("goal"), segments[-1].goal, segments[-1].pois))
    checks = []
    for title, target, state, pois in poses:
        margin, index, names = _closest(scn, np.asarray([state], dtype=float), pois)
        x, y, z, yaw = (float(v) for v in state)
        checks.append(PoseCheck(title, target, (x, y, z, yaw), tuple(pois), names[int(index[0])], float(margin[0])))
    return checks


def check_text(checks: list[PoseCheck]) -> str:
    """The *Check my layout* line: per pose the constraint closest to active and its margin."""
    parts = []
    for check in checks:
        if check.admissible:
            parts.append(f"{check.title}: {check.closest} {-check.margin:.2f} m to spare")
        else:
            parts.append(f"**{check.title}: {check.closest} broken by {check.margin:.2f} m**")
    return "Check my layout: " + "; ".join(parts) + "."


def nearest_admissible(scn: Scenario, check: PoseCheck) -> tuple[tuple[float, float, float, float], float] | None:
    """The pose nearest to a pose that breaks a constraint that keeps every one with
    :data:`SPARE_M` to spare, at its height, and how far it is (m); ``None`` within
    :data:`RING_REACH_M`."""
    x, y, z, yaw = check.state
    watched = [p.position for p in scn.pois if p.id in check.pois]
    angles = np.linspace(0.0, 2.0 * math.pi, RING_POINTS, endpoint=False)
    for radius_m in np.arange(RING_STEP_M, RING_REACH_M + 1e-9, RING_STEP_M):
        xs, ys = x + radius_m * np.cos(angles), y + radius_m * np.sin(angles)
        yaws = [np.full(RING_POINTS, yaw)]
        if watched:
            centre = np.mean(np.asarray(watched, dtype=float)[:, :2], axis=0)
            yaws.append(np.arctan2(centre[1] - ys, centre[0] - xs))
        for yaw_rad in yaws:
            states = np.column_stack([xs, ys, np.full(RING_POINTS, z), yaw_rad])
            margin, _, _ = _closest(scn, states, check.pois)
            ok = np.flatnonzero(margin <= -SPARE_M)
            if len(ok):
                best = int(ok[np.argmin(margin[ok])])
                return (float(xs[best]), float(ys[best]), float(z), float(yaw_rad[best])), float(radius_m)
    return None


#: A pose with less than this to spare on its closest constraint (m) has its picture drawn too
#: (in orange): less than :data:`SPARE_M`, so that the pose the fix offers is drawn clear.
NEAR_M = 0.05

#: The picture lies this high above the floor (m): over the regions' fills and outlines and the
#: teaching layer's wedge.
PICTURE_Z_M = FLOOR_LIFT_M + 0.015

#: Radius (m) of the ring that marks the pose, and of the one at the nearest admissible pose.
MARK_RADIUS_M = 0.15

#: The teaching views' colours: red for a broken constraint (the yaw window beyond its pole),
#: orange for one nearly broken (the barrier pushing back), green for what is admissible (the
#: yaw window the barrier leaves alone, the height band), and the camera's FoV wedge in the
#: teaching layer's yellow.
BROKEN_RGB = WINDOW_POLE_RGB
NEAR_RGB = WINDOW_BARRIER_RGB
ADMISSIBLE_RGB = WINDOW_FREE_RGB
#: The line to the nearest admissible pose: a pale green, faint beside the picture.
FIX_RGB = (150, 205, 165)


@dataclass(frozen=True, eq=False)
class Exclusion:
    """Why one pose is excluded, or nearly, as drawn on the floor (world frame, m).

    ``fill_world`` (V, 3) and ``fill_faces`` (F, 3): the region that excludes it as triangles
    (none for the height band or a wall), in ``fill_rgb``; ``lines_world`` (S, 2, 3) with
    ``line_rgbs`` (S, 2, 3) uint8 per end: the ring marking the pose and what explains it (the
    line of sight, the bearing to the PoI and the yaws that would see it, the height band, the
    wall); ``fix_world`` (S', 2, 3): the line to the nearest admissible pose and a ring there,
    in :data:`FIX_RGB`; ``label`` at ``label_world``.
    """

    target: ObjectRef
    constraint: str
    broken: bool
    fill_world: np.ndarray
    fill_faces: np.ndarray
    fill_rgb: tuple[int, int, int]
    lines_world: np.ndarray
    line_rgbs: np.ndarray
    fix_world: np.ndarray
    label: str
    label_world: tuple[float, float, float]


def _ring(centre_xy, radius_m: float, z_m: float, count: int = 24) -> np.ndarray:
    """A circle on the plane ``z = z_m`` as segments ``(count, 2, 3)``."""
    angles = np.linspace(0.0, 2.0 * math.pi, count + 1)
    points = np.column_stack([centre_xy[0] + radius_m * np.cos(angles), centre_xy[1] + radius_m * np.sin(angles),
                              np.full(count + 1, z_m)])
    return np.stack([points[:-1], points[1:]], axis=1)


def _segment(a_world, b_world) -> np.ndarray:
    return np.asarray([[a_world, b_world]], dtype=float)


def _arc(centre_xy, z_m: float, yaw_from_rad: float, yaw_to_rad: float, radius_m: float) -> np.ndarray:
    """An arc about ``centre_xy`` counter-clockwise from one heading to the other, as segments."""
    count = max(2, int(math.ceil((yaw_to_rad - yaw_from_rad) / 0.04)))
    yaws = np.linspace(yaw_from_rad, yaw_to_rad, count + 1)
    points = np.column_stack([centre_xy[0] + radius_m * np.cos(yaws), centre_xy[1] + radius_m * np.sin(yaws),
                              np.full(count + 1, z_m)])
    return np.stack([points[:-1], points[1:]], axis=1)


def _triangles(region) -> tuple[np.ndarray, np.ndarray]:
    """A (multi)polygon on the picture's plane as triangles: vertices (3T, 2), faces (T, 3)."""
    if region is None or region.is_empty:
        return np.zeros((0, 2)), np.zeros((0, 3), dtype=np.int64)
    triangles = shapely.get_parts(shapely.constrained_delaunay_triangles(region))
    corners = shapely.get_coordinates(triangles).reshape(-1, 4, 2)[:, :3]
    return corners.reshape(-1, 2), np.arange(3 * len(corners), dtype=np.int64).reshape(-1, 3)


def _sight_margins(scn: Scenario, p_xy, pois) -> np.ndarray:
    """``(len(pois), obstacles)``: each obstacle's occlusion margin of each PoI's line of sight
    from ``p_xy`` (its length inside the obstacle, or minus its clearance), as in
    ``visplan.metrics``."""
    footprints = np.asarray(obstacle_polygons(scn.obstacles), dtype=object)
    lines = np.asarray(shapely.linestrings([[p_xy, poi.position[:2]] for poi in pois]))[:, None]
    inside_m = shapely.length(shapely.intersection(lines, footprints[None, :]))
    return np.where(inside_m > 0.0, inside_m, -shapely.distance(lines, footprints[None, :]))


def _collision_margins(scn: Scenario, p_xy) -> np.ndarray:
    """Each obstacle's collision margin at ``p_xy`` (the vehicle radius minus the clearance, or
    plus the depth inside), as in ``visplan.metrics``."""
    footprints = np.asarray(obstacle_polygons(scn.obstacles), dtype=object)
    point = shapely.Point(p_xy)
    depth = np.where(shapely.contains(footprints, point), shapely.distance(shapely.boundary(footprints), point), 0.0)
    return scn.vehicle_radius - shapely.distance(footprints, point) + depth


def _why(scn: Scenario, check: PoseCheck, rgb, z_m: float):
    """What excludes a pose by its closest constraint: ``(region or None, region colour,
    [(segments, colour)], what breaking it is called, what its edge is called)``."""
    x, y, z, yaw = check.state
    p_xy = np.array([x, y])
    watched = [poi for poi in scn.pois if poi.id in check.pois]
    if check.closest == "occlusion":
        margins = _sight_margins(scn, p_xy, watched)
        i, j = np.unravel_index(int(np.argmax(margins)), margins.shape)
        poi, obstacle = watched[i], scn.obstacles[j]
        region = occluded_region(poi.position[:2], [obstacle], scn.workspace)
        sight = _segment((x, y, z_m), (*poi.position[:2], z_m))
        return (region, rgb, [(sight, rgb)], f"{obstacle.id} hides {poi.id}",
                f"the shadow of {obstacle.id} from {poi.id}")
    if check.closest in ("fov_h", "front", "fov_v"):
        p_pois = np.asarray([poi.position for poi in watched], dtype=float)
        fh, fv, front = fov_margins(p_pois, np.asarray(check.state), scn.camera.half_fov_h, scn.camera.half_fov_v)
        poi = watched[int(np.argmax({"fov_h": fh, "front": front, "fov_v": fv}[check.closest]))]
    if check.closest in ("fov_h", "front"):
        half = float(scn.camera.half_fov_h)
        bearings = np.arctan2(p_pois[:, 1] - y, p_pois[:, 0] - x)
        # As far as the PoI, but no further than the teaching layer's wedge reaches.
        reach_m = min(max(float(np.hypot(poi.position[0] - x, poi.position[1] - y)), ARC_RADIUS_M), WEDGE_MAX_M)
        rim = _arc((x, y), z_m, yaw - half, yaw + half, reach_m)[:, 0, :2]
        wedge = Polygon([(x, y), *rim, (x + reach_m * math.cos(yaw + half), y + reach_m * math.sin(yaw + half))])
        parts = [(_segment((x, y, z_m), (*poi.position[:2], z_m)), rgb)]
        # The headings that would see every watched PoI: each bearing's FoV, taken about the
        # offending PoI's bearing so that they overlap where they can.
        centre = math.atan2(poi.position[1] - y, poi.position[0] - x)
        turned = centre + (bearings - centre + math.pi) % (2.0 * math.pi) - math.pi
        yaw_lo, yaw_hi = float(np.max(turned)) - half, float(np.min(turned)) + half
        if yaw_hi > yaw_lo:
            parts.append((_arc((x, y), z_m + 0.005, yaw_lo, yaw_hi, ARC_RADIUS_M), ADMISSIBLE_RGB))
        if check.closest == "front":
            return wedge, WEDGE_RGB, parts, f"{poi.id} behind the camera", f"having {poi.id} behind the camera"
        return wedge, WEDGE_RGB, parts, f"{poi.id} out of the FoV", f"the FoV's edge at {poi.id}"
    if check.closest == "fov_v":
        z_lo, z_hi, _, _ = height_band(x, y, yaw, p_pois, math.tan(scn.camera.half_fov_v),
                                       float(scn.workspace.min[2]), float(scn.workspace.max[2]))
        tick_m = 0.08
        parts = [(_segment((x - tick_m, y, z), (x + tick_m, y, z)), rgb)]
        if z_hi > z_lo:
            band = [[(x, y, z_lo), (x, y, z_hi)], [(x - tick_m, y, z_lo), (x + tick_m, y, z_lo)],
                    [(x - tick_m, y, z_hi), (x + tick_m, y, z_hi)]]
            parts.append((np.asarray(band, dtype=float), BAND_RGB))
            nearest_z = min(max(z, z_lo), z_hi)
            parts.append((_segment((x, y, z), (x, y, nearest_z)), rgb))
        parts.append((_segment((x, y, z_m), (x, y, z)), rgb))
        return None, rgb, parts, f"height out of the band that sees {poi.id}", f"the height band's edge at {poi.id}"
    if check.closest == "standoff":
        distances = [math.hypot(poi.position[0] - x, poi.position[1] - y) for poi in scn.pois]
        poi = scn.pois[int(np.argmin(distances))]
        disc = shapely.Point(poi.position[:2]).buffer(scn.standoff, quad_segs=16)
        return disc, rgb, [], f"within the stand-off of {poi.id}", f"the stand-off disc of {poi.id}"
    if check.closest == "collision":
        j = int(np.argmax(_collision_margins(scn, p_xy)))
        obstacle = scn.obstacles[j]
        grown = obstacle_polygons([obstacle])[0].buffer(scn.vehicle_radius, quad_segs=8)
        return grown, rgb, [], f"hits {obstacle.id}", f"{obstacle.id}"
    lo, hi = np.asarray(scn.workspace.min, dtype=float), np.asarray(scn.workspace.max, dtype=float)
    p = np.array([x, y, z])
    side = int(np.argmax(np.concatenate([lo - p, p - hi])))
    axis, bound = side % 3, (lo if side < 3 else hi)[side % 3]
    if axis == 2:
        wall = _segment(p, (x, y, bound))
    else:
        ends = np.array([[lo[0], lo[1], z_m], [hi[0], hi[1], z_m]])
        ends[:, axis] = bound
        foot = np.array([x, y, z_m])
        foot[axis] = bound
        wall = np.concatenate([ends[None], _segment((x, y, z_m), foot)])
    name = f"{'xyz'[axis]} = {bound:g} m"
    return None, rgb, [(wall, rgb)], f"beyond the wall {name}", f"the wall {name}"


def exclusion_picture(
    scn: Scenario, checks: list[PoseCheck], fix: tuple[ObjectRef, tuple[float, float, float, float]] | None = None
) -> tuple[Exclusion, ...]:
    """The picture of why each pose that breaks its closest constraint, or has less than
    :data:`NEAR_M` to spare on it, is excluded (see the module docstring); ``fix``: a pose's
    target and the nearest admissible pose :func:`nearest_admissible` found for it."""
    z_m = float(scn.workspace.min[2]) + PICTURE_Z_M
    picture = []
    for check in checks:
        if check.margin <= -NEAR_M:
            continue
        broken = not check.admissible
        rgb = BROKEN_RGB if broken else NEAR_RGB
        region, fill_rgb, parts, breaking, edge = _why(scn, check, rgb, z_m)
        x, y = check.state[:2]
        parts.append((_ring((x, y), MARK_RADIUS_M, z_m + 0.005), rgb))
        lines = np.concatenate([segments for segments, _ in parts])
        rgbs = np.concatenate([np.tile(np.asarray(colour, dtype=np.uint8), (len(segments), 2, 1)) for segments, colour in parts])
        corners_xy, faces = _triangles(region)
        fix_world = np.zeros((0, 2, 3))
        if fix is not None and fix[0] == check.target:
            to_xy = fix[1][:2]
            fix_world = np.concatenate([_segment((x, y, z_m), (*to_xy, z_m)), _ring(to_xy, MARK_RADIUS_M, z_m)])
        if broken:
            label = f"{check.title}: {breaking} (by {check.margin:.2f} m)"
        else:
            label = f"{check.title}: {-check.margin:.2f} m from {edge}"
        picture.append(Exclusion(
            check.target, check.closest, broken,
            np.column_stack([corners_xy, np.full(len(corners_xy), z_m)]), faces, fill_rgb,
            lines, rgbs, fix_world, label, (float(x), float(y), z_m),
        ))
    return tuple(picture)
