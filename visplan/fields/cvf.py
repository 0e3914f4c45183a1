"""The composed control vector field (eq. 23 with the vertical law of eqs. 17-18) and its guard.

Per update, for a state ``y = [x, y, z, psi]`` and goal ``y_g``:

1. attraction in ``phi`` coordinates, ``f_a = k (phi(y_g) - phi(y))`` (docs/method.md: eq. (9) as
   printed has the wrong sign), plus the yaw barrier ``f_r = [0, 0, -dP_r/dxi]``;
2. the planar part modulated: around the occluders inside the PoI's star-shaped modulation set,
   around the stand-off disc of each PoI, and along the workspace walls;
3. back through ``(grad phi)^-1`` (lower triangular): the yaw rate keeps ``xi`` on its course
   while the position slides;
4. the height rate from the hybrid law, computed from the same planar and yaw rates;
5. the input bound, direction-preserving: ``w = v / max(1, max_i |v_i| / wbar_i)``. The paper's
   ``(1/eta) H v`` scales each axis by its own bound, which bends the designed direction (the yaw
   rate no longer matches the motion that ``xi`` was computed for) and always drives at full speed,
   so a discrete run chatters at the goal; the uniform scale keeps the direction, and with it the
   forward invariance of ``xi`` and of the height band, and enforces every bound.

:class:`CvfController` adds the discrete-time guard of docs/method.md: an input whose step would land
outside the admissible set, or jump across a barrier's pole, is halved (``dt`` stays fixed).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from operator import truediv

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from visplan import geometry
from visplan import kernel as kernel_module
from visplan.camera import fov_margins_scalar, poi_in_camera
from visplan.errors import VisplanError
from visplan.fields import horizontal, modulation, vertical
from visplan.scenario import MAX_WORKSPACE_SIDE_M, MissionSegment, Scenario

MIN_BEARING_DISTANCE_M = 1e-9
"""Closer than this to straight above or below a watched PoI (along x and y) a state has no
bearing to it: the API refuses it (the field's gradients there would divide by zero)."""

#: States :meth:`Planner.velocity_batch` works on at once: its temporaries are a few dozen
#: arrays of this many states, whatever the number asked for.
BATCH_STATES = 65_536


class PlanningError(VisplanError):
    """A start, a goal or a state the planner refuses; ``field`` names it (``start``, ``goal``,
    ``y``, ``Y[3]``, ...).

    Args:
        field: what is refused, as the caller named it.
        message: why, with the constraint and by how much where there is one.

    Examples:
        >>> import math, visplan
        >>> from visplan.scenario import load_bundled_scenario
        >>> planner = visplan.Planner(load_bundled_scenario("default"))
        >>> try:
        ...     planner.check_start([-2.6, -2.5, 0.8, 0.902 - math.pi])  # facing away from the tag
        ... except visplan.PlanningError as err:
        ...     print(err.field, "|", err.message[:60])
        start | not admissible: fov_h: PoI 'tag0' out of the horizontal FoV
    """

    field: str

    def __init__(self, field: str, message: str):
        super().__init__(message, field)


def bound_scale(w: Sequence[float] | Sequence[np.ndarray] | np.ndarray, bounds: Sequence[float] | np.ndarray):
    """``max(1, |w_0| / wbar_0, |w_1| / wbar_1, ...)``: what an input ``w`` is divided by to keep
    within the input bounds ``wbar``, every component by the same factor so that the direction
    is kept (and with it the yaw's match to the motion); 1 for an input within them.

    ``w``: the input's components, numbers (the factor is a number) or arrays over as many
    states (an array of factors); ``bounds``: one positive bound per component, in its unit."""
    if isinstance(w[0], np.ndarray):
        return np.maximum.reduce([np.ones_like(w[0]), *map(truediv, map(abs, w), bounds)])
    # Numbers stay Python numbers: the field's Python reference asks for this at every step, and
    # numpy on four numbers would cost several times the arithmetic.
    return max(1.0, *map(truediv, map(abs, w), bounds))


def _check_tracking_margin(scene: SceneGeometry) -> None:
    """Raise :class:`PlanningError` for a tracking margin that leaves no field of view or no
    room to fly in."""
    scn = scene.scn
    room_m = min(np.subtract(scn.workspace.max, scn.workspace.min))
    if scene.half_fov_h > 0.0 and scene.half_fov_v > 0.0 and 2.0 * scene.tracking_m < room_m:
        return
    raise PlanningError(
        "planner.tracking_margin",
        f"[{scene.tracking_m:g} m, {scene.tracking_rad:g} rad] leaves nothing to fly in: the angle must be below "
        f"the camera's half-angles ({scn.camera.half_fov_h:.4g}, {scn.camera.half_fov_v:.4g} rad) and the distance "
        f"below half the workspace's smallest side ({0.5 * room_m:g} m)",
    )


def check_step(scn: Scenario) -> None:
    """Raise :class:`PlanningError` (field ``planner.dt``) for a step the discrete flight cannot
    follow the field with (docs/method.md, "The discrete step"):

    * ``gain * dt <= 1`` and ``restore_rate * dt <= 1``: an Euler step of the attraction (and of
      the height law's restoring term) shrinks the error by ``1 - k dt``, which for ``k dt > 1``
      overshoots and past 2 grows (chatter about the goal);
    * ``|(wbar_x, wbar_y)| dt <= modulation_range / 2``: a step from distance ``d`` of a modulated
      boundary moves toward it by at most ``(1 - (1 - d/R)^2) v dt ~ 2 d v dt / R``, which stays
      below ``d`` only while the planar step is under half the modulation range ``R``;
    * ``wbar_z dt <= delta``: a height step no longer than the height law's slide zone, so that no
      step jumps from outside the zone past the band's bound.
    """
    params = scn.planner
    dt = float(params.dt)
    bx, by, bz, _ = (float(b) for b in scn.input_bounds)
    planar = math.hypot(bx, by)
    # (rate, the longest step it allows [s], why); a rate of 0 bounds nothing.
    limits = [
        (float(params.gain), 1.0 / max(float(params.gain), 1e-300), "planner.gain x dt <= 1 (an Euler step of the "
         "attraction overshoots the goal past it)"),
        (float(params.restore_rate), 1.0 / max(float(params.restore_rate), 1e-300), "planner.restore_rate x dt <= 1 "
         "(the height law's restoring step overshoots past it)"),
        (planar, 0.5 * float(params.modulation_range) / max(planar, 1e-300), "the planar step (input bound x dt) at "
         "most half planner.modulation_range (a step past it can cross a modulated boundary)"),
        (bz, float(params.delta) / max(bz, 1e-300), "the height step (input bound x dt) at most planner.delta (a "
         "step past it can jump the height law's slide zone)"),
    ]
    for rate, most_s, why in limits:
        if rate > 0.0 and dt > most_s * (1.0 + 1e-12):
            raise PlanningError("planner.dt", f"{dt:g} s is too coarse for the field: {why}; at most {most_s:.4g} s "
                                "with these settings (docs/method.md)")


def _fov_slack_rad(scn, y, pois_xyz) -> dict[str, float]:
    """How far inside the camera's exact horizontal and vertical edges the nearest watched PoI
    lies, as an angle [rad] (``fov_h``, ``fov_v``)."""
    p_cam = poi_in_camera(np.asarray(pois_xyz, dtype=float), np.asarray(y, dtype=float))
    across = np.arctan2(np.abs(p_cam[:, 0]), p_cam[:, 2])
    up_down = np.arctan2(np.abs(p_cam[:, 1]), p_cam[:, 2])
    return {
        "fov_h": float(scn.camera.half_fov_h - across.max()),
        "fov_v": float(scn.camera.half_fov_v - up_down.max()),
    }


_GUARD_TOL_M = 1e-7
"""How far inside every constraint the guard keeps each step [m]."""

_BOUND_ROUNDING_M = 1e-9
"""What :meth:`Planner.planar_clearance` keeps below the guard's tolerance for rounding [m]:
the margins are sums of a few metre-sized terms, exact to about 1e-15 m."""


# Least sine between the reference direction and the boundary it is modulated against.
_MIN_REFERENCE_SINE = 0.05
# A goal's yaw keeps at least this far inside its window [rad]: the barrier's band narrows to fit
# the goal (Planner.mu, Planner.chi) and must stay a few integration steps wide.
_MIN_GOAL_YAW_EDGE_RAD = math.radians(0.5)
# A goal's height keeps this many eps_z inside its band: the height law's slide settles the
# margin at eps_z, so a goal beyond that is reached.
_GOAL_HEIGHT_EPS_SHARE = 1.25


@dataclass(frozen=True)
class ModulationGeometry:
    """The star-shaped modulation cell around a reference point (the PoI, or a leg's goal),
    built once per plan.

    Queries use the nearest boundary point, in metres. The reference direction points away from
    the reference point; where it points along or away from that boundary (beside a shadow edge, past the
    edge's asymptote) it is tilted toward the boundary by ``_MIN_REFERENCE_SINE``, which keeps
    ``E`` invertible and makes the slide along a shadow edge run toward the PoI, the way around
    the occluder, rather than out to a dead end at the wall.
    """

    reference_xy: tuple[float, float]
    region: Polygon
    features: geometry.BoundaryFeatures

    @classmethod
    def build(cls, reference_xy, region, ws_min_xy, ws_max_xy, range_m: float) -> ModulationGeometry:
        # Everything outside the cell, out to past the workspace, so that no point the robot can
        # reach lies outside both the cell and its complement.
        excluded = geometry.clip_box(ws_min_xy, ws_max_xy, 4.0).difference(region)
        # A fifth of a millimetre of simplification, well inside the working margin (a path may
        # run a millimetre or two inside the working set), removes the many tiny edges of
        # contoured virtual obstacles and arcs that would crowd the buckets.
        excluded = shapely.simplify(excluded, 0.0002, preserve_topology=True)
        return cls(tuple(reference_xy), region, geometry.BoundaryFeatures(excluded, ws_min_xy, ws_max_xy, range_m))

    def boundary(self, x: float, y: float):
        """``(d, n_out, e_ref)``: signed distance (m, positive inside) to the nearest boundary
        point, its outward normal and the reference direction; ``None`` beyond range."""
        near = self.features.nearest(x, y)
        if near is None:
            return None
        dx = x - self.reference_xy[0]
        dy = y - self.reference_xy[1]
        r = math.hypot(dx, dy)
        if r == 0.0:
            return None
        ex, ey = dx / r, dy / r
        nx, ny = near.normal_out
        c = ex * nx + ey * ny
        if c < _MIN_REFERENCE_SINE:
            ex += (_MIN_REFERENCE_SINE - c) * nx
            ey += (_MIN_REFERENCE_SINE - c) * ny
            norm = math.hypot(ex, ey)
            ex, ey = ex / norm, ey / norm
        return near.distance_m, (nx, ny), (ex, ey)

    def depth(self, x: float, y: float) -> float:
        """Signed distance (m, positive inside) from (x, y) to the cell's boundary, also beyond
        the modulation range."""
        near = self.features.nearest(x, y)
        if near is not None:
            return near.distance_m
        point = shapely.Point(x, y)
        far = float(self.region.exterior.distance(point)) if not self.region.is_empty else math.inf
        return far if self.region.covers(point) else -far

    def boundary_batch(self, P: np.ndarray):
        """Vectorised :meth:`boundary`: ``(d (N,), n_out (N, 2), e_ref (N, 2), found (N,))``."""
        d, n = self.features.nearest_batch(P)
        rel = P - np.asarray(self.reference_xy)
        r = np.linalg.norm(rel, axis=-1)
        found = (d < self.features.range_m) & (r > 0.0)
        e = rel / np.where(r > 0.0, r, 1.0)[:, None]
        c = np.sum(e * n, axis=-1)
        e = e + np.maximum(_MIN_REFERENCE_SINE - c, 0.0)[:, None] * n
        e /= np.maximum(np.linalg.norm(e, axis=-1), 1e-300)[:, None]
        return d, n, e, found


class SceneGeometry:
    """The geometry of one scenario that every segment's planner shares, built on demand.

    Per PoI: the exact occlusion-free region and its radial function, the shadows of the
    obstacles as they are (sides turned outward by ``shadow_turn``) and the grown shadows of the
    PoI's own modulation cell; per set of PoIs: the virtual obstacles (``visplan.multi``) grown by
    the modulation margin, and the **working set**: the positions the planner starts from, ends
    at and flies through. It is the exact admissible floor plan less small stated margins, and
    less the tracking margin ``(m, rad)`` (``planner.tracking_margin``; none by default):

    * ``collision``: the obstacles grown by the vehicle radius plus ``working_margin`` plus ``m``;
    * ``occlusion``: the shadows of the original obstacles, sides turned by ``shadow_turn``,
      grown by ``m`` (so that every position within ``m`` sees the PoI; with no tracking margin
      line of sight needs no clearance, so nothing is grown);
    * ``standoff``: every PoI's stand-off disc grown by ``working_margin`` plus ``m``;
    * ``virtual obstacle``: where no yaw and height see the watched PoIs together within the
      half-angles less ``rad``, grown by ``modulation_margin`` (the yaw window closes there, so
      the field keeps well away);
    * ``workspace``: the walls, moved in by ``working_margin`` plus ``m``.

    The planner's yaw window and height band use the camera's half-angles less ``rad``
    (:attr:`half_fov_h`, :attr:`half_fov_v`) and the floor and ceiling moved in by ``m``.
    """

    def __init__(self, scn: Scenario) -> None:
        self.scn = scn
        self.ws_min_xy = tuple(float(v) for v in scn.workspace.min[:2])
        self.ws_max_xy = tuple(float(v) for v in scn.workspace.max[:2])
        self.obstacle_polygons = geometry.obstacle_polygons(scn.obstacles)
        union = shapely.union_all(self.obstacle_polygons) if self.obstacle_polygons else shapely.Polygon()
        tracking_m, tracking_rad = (float(v) for v in scn.planner.tracking_margin)
        self.tracking_m = tracking_m
        """The tracking margin's distance [m]: kept beyond every metric constraint and line of sight."""
        self.tracking_rad = tracking_rad
        """The tracking margin's angle [rad]: kept inside the field of view's edges."""
        self.half_fov_h = float(scn.camera.half_fov_h) - tracking_rad
        """The horizontal half-angle the planner keeps the PoIs within [rad]."""
        self.half_fov_v = float(scn.camera.half_fov_v) - tracking_rad
        """The vertical half-angle the planner keeps the PoIs within [rad]."""
        self.z_floor_m = float(scn.workspace.min[2]) + tracking_m
        self.z_ceiling_m = float(scn.workspace.max[2]) - tracking_m
        self.obstacle_features = geometry.BoundaryFeatures(
            union, self.ws_min_xy, self.ws_max_xy, float(scn.vehicle_radius) + tracking_m + 0.05
        )
        self.margin_m = float(scn.planner.modulation_margin)
        self.grow_m = float(scn.vehicle_radius) + self.margin_m + tracking_m
        self.turn_rad = float(scn.planner.shadow_turn)
        self.working_margin_m = float(scn.planner.working_margin)
        self.inner_box = self._inner_box(self.working_margin_m + tracking_m)
        self.walls = self._walls(self.working_margin_m + tracking_m)
        self.cell_walls = self._walls(self.margin_m + tracking_m)
        """The walls of the PoI's own modulation cell, moved in by the modulation and tracking margins."""
        # Polygonal buffers run inside the round ones by their chords' sagitta (under 1 mm here).
        grow = float(scn.vehicle_radius) + self.working_margin_m + tracking_m
        self.collision_zone = union.buffer(grow, quad_segs=8) if not union.is_empty else shapely.Polygon()
        disc_m = float(scn.standoff) + self.working_margin_m + tracking_m
        self.discs = shapely.union_all([shapely.Point(p.position[:2]).buffer(disc_m, quad_segs=16) for p in scn.pois])
        self._regions: dict[str, Polygon] = {}
        self._radial: dict[str, geometry.RadialFunction] = {}
        self._grown: dict[str, BaseGeometry] = {}
        self._shadows: dict[str, BaseGeometry] = {}
        self._shadow_features: dict[str, geometry.BoundaryFeatures | None] = {}
        self._virtual: dict[frozenset, BaseGeometry] = {}
        self._working: dict[frozenset, BaseGeometry] = {}
        self._planners: dict[tuple, Planner] = {}
        self.kernel_cache = kernel_module.PackCache()
        """What the C kernel's packing of this scene's planners shares (:mod:`visplan.kernel`)."""

    def _inner_box(self, margin_m: float):
        lo, hi = self.ws_min_xy, self.ws_max_xy
        return shapely.box(lo[0] + margin_m, lo[1] + margin_m, hi[0] - margin_m, hi[1] - margin_m)

    def _walls(self, margin_m: float):
        return geometry.clip_box(self.ws_min_xy, self.ws_max_xy, 4.0).difference(self._inner_box(margin_m))

    def _xy(self, poi_id: str) -> tuple[float, float]:
        p = self.scn.poi(poi_id).position
        return float(p[0]), float(p[1])

    def region(self, poi_id: str):
        """Exact occlusion-free region of a PoI (shapely polygon)."""
        if poi_id not in self._regions:
            self._regions[poi_id] = geometry.occlusion_free_region(self._xy(poi_id), self.obstacle_polygons, self.scn.workspace)
        return self._regions[poi_id]

    def radial(self, poi_id: str) -> geometry.RadialFunction:
        """Radial function of :meth:`region`, for exact line-of-sight tests."""
        if poi_id not in self._radial:
            self._radial[poi_id] = geometry.RadialFunction(self._xy(poi_id), self.region(poi_id))
        return self._radial[poi_id]

    def grown_shadows(self, poi_id: str):
        """Grown obstacles and their outward-turned shadows from a PoI: what the PoI's own
        modulation cell keeps out of (radially closed from the PoI, so the cell is star-shaped
        about it)."""
        if poi_id not in self._grown:
            self._grown[poi_id] = geometry.grown_shadows(
                self._xy(poi_id), self.obstacle_polygons, self.ws_min_xy, self.ws_max_xy, self.grow_m, self.turn_rad
            )
        return self._grown[poi_id]

    def shadows(self, poi_id: str):
        """The obstacles as they are and their shadows from a PoI, sides turned outward, grown
        by the tracking margin."""
        if poi_id not in self._shadows:
            shadows = geometry.turned_shadows(
                self._xy(poi_id), self.obstacle_polygons, self.ws_min_xy, self.ws_max_xy, self.turn_rad
            )
            if self.tracking_m > 0.0 and not shadows.is_empty:
                shadows = shadows.buffer(self.tracking_m, quad_segs=8)
            self._shadows[poi_id] = shadows
        return self._shadows[poi_id]

    def shadow_features(self, poi_id: str) -> geometry.BoundaryFeatures | None:
        """Nearest-boundary queries on the obstacles and their exact shadows from a PoI, out to
        the tracking margin, for the planner's line-of-sight test (``None`` without a tracking
        margin: the exact radial test is the whole test then)."""
        if poi_id not in self._shadow_features:
            features = None
            if self.tracking_m > 0.0:
                # A union of the shadow pieces rather than the workspace less the occlusion-free
                # region, whose difference leaves zero-width slivers along the walls.
                exact = geometry.turned_shadows(self._xy(poi_id), self.obstacle_polygons, self.ws_min_xy, self.ws_max_xy, 0.0)
                features = geometry.BoundaryFeatures(exact, self.ws_min_xy, self.ws_max_xy, self.tracking_m + 0.05)
            self._shadow_features[poi_id] = features
        return self._shadow_features[poi_id]

    def virtual_obstacles(self, poi_ids):
        """Where no yaw and height sees all the PoIs together, grown by the modulation margin
        (empty for one PoI)."""
        key = frozenset(poi_ids)
        if key not in self._virtual:
            if len(key) < 2:
                self._virtual[key] = shapely.Polygon()
            else:
                from visplan import multi

                scn = self.scn
                pois = [scn.poi(pid).position for pid in sorted(key)]
                # A 4 cm contour grid (refined by bisection) is ample: the grown margin covers
                # the contour's error, and the field keeps the FoV through the yaw window.
                heights = replace(
                    scn.workspace,
                    min=(*scn.workspace.min[:2], self.z_floor_m),
                    max=(*scn.workspace.max[:2], self.z_ceiling_m),
                )
                vo = multi.virtual_obstacles(pois, self.half_fov_h, self.half_fov_v, heights, grid_m=0.04)
                self._virtual[key] = shapely.buffer(vo.union, self.margin_m, quad_segs=3)
        return self._virtual[key]

    def working_parts(self, poi_ids) -> dict[str, BaseGeometry]:
        """What the working set gives up while watching ``poi_ids``, by the constraint it
        serves (see the class docstring)."""
        shadows = [self.shadows(pid) for pid in poi_ids]
        return {
            "collision": self.collision_zone,
            "occlusion": shapely.union_all(shadows) if shadows else shapely.Polygon(),
            "standoff": self.discs,
            "virtual obstacle": self.virtual_obstacles(poi_ids),
            "workspace": self.walls,
        }

    def blocked(self, poi_ids):
        """The union of :meth:`working_parts`: everything outside the working set."""
        return shapely.union_all([part for part in self.working_parts(poi_ids).values() if not part.is_empty])

    def working_set(self, poi_ids):
        """Positions the planner may use while watching ``poi_ids`` (a (multi)polygon)."""
        key = frozenset(poi_ids)
        if key not in self._working:
            self._working[key] = self.inner_box.difference(self.blocked(sorted(key)))
        return self._working[key]

    def working_component(self, poi_ids, xy):
        """The connected part of the working set that holds ``xy`` (empty when none does)."""
        point = shapely.Point(xy[0], xy[1])
        for part in geometry._polygons_of(self.working_set(poi_ids)):
            if part.covers(point):
                return part
        return shapely.Polygon()

    def outside_working_set(self, xy, poi_ids) -> tuple[float, list[str]] | None:
        """``None`` inside the working set; else the distance to it (m) and the constraints
        whose margins the position lies in."""
        point = shapely.Point(xy[0], xy[1])
        working = self.working_set(poi_ids)
        if working.covers(point):
            return None
        names = [name for name, part in self.working_parts(poi_ids).items() if not part.is_empty and part.covers(point)]
        return float(working.distance(point)) if not working.is_empty else math.inf, names

    def depth_in_working_set(self, xy, poi_ids) -> float:
        """How far inside the working set a position is (m; negative: outside)."""
        point = shapely.Point(xy[0], xy[1])
        working = self.working_set(poi_ids)
        if working.is_empty:
            return -math.inf
        if working.covers(point):
            return float(working.boundary.distance(point))
        return -float(working.distance(point))

    def planner(self, goal, poi_ids, on_poi: bool | None = None) -> Planner:
        """The CVF of a goal and PoI set in this scene, built once and shared (the mission
        planner's legs, the playground's field layer). ``on_poi``: modulate in the PoI's own
        cell (one PoI only) rather than the goal's star cell; default: the PoI's for one PoI."""
        goal = (float(goal[0]), float(goal[1]), float(goal[2]), float(goal[3]))
        poi_ids = tuple(poi_ids)
        on_poi = len(poi_ids) == 1 if on_poi is None else bool(on_poi and len(poi_ids) == 1)
        key = (goal, poi_ids, on_poi)
        if key not in self._planners:
            reference = self._xy(poi_ids[0]) if on_poi else goal[:2]
            self._planners[key] = Planner(self.scn, MissionSegment(goal, poi_ids), reference_xy=reference, scene=self)
        return self._planners[key]


class Planner:
    """The CVF for one mission segment: goal, watched PoIs, the scenario's obstacles and bounds.

    ``segment``: a ``MissionSegment`` (goal and PoI ids); default: the scenario's first segment.
    ``reference_xy``: the point whose star-shaped cell the modulation keeps the robot in
    (default: the PoI, for one PoI; the goal, for several). The PoI's cell is the paper's: the
    workspace less the grown obstacles and their shadows, turned outward, with the stand-off discs
    modulated on their own; a goal's cell is the part of the working set that the goal sees, the
    discs and walls included in it, so the straight way to the goal is free inside it —
    :mod:`visplan.mission` chains such cells where the PoI's cell does not hold start and goal.
    ``scene``: shared :class:`SceneGeometry` of the scenario (built when not given).

    The yaw barrier's ``mu`` and ``chi`` are the scenario's, narrowed for a goal whose yaw sits
    closer to the window's edge than ``mu``: the barrier must not hold the yaw away from its goal.

    Everything the planner keeps (its window, its height band, the admissibility tests of its
    guard, its start and goal checks) is the exact constraint tightened by the scenario's
    tracking margin (:class:`SceneGeometry`); metrics stay exact.

    Building one checks nothing of the start or the goal: :meth:`check_start` and
    :meth:`check_goal` do, and :func:`visplan.simulate` calls them before it flies.

    Args:
        scn: the scenario (obstacles, PoIs, camera, bounds, planner parameters).
        segment: the leg to plan, its goal and watched PoIs; default ``scn.segments()[0]``.
        reference_xy: ``(x, y)`` [m] of the modulation cell's reference point; default the
            PoI's position for one PoI, else the goal's.
        scene: the scenario's shared :class:`SceneGeometry`; default, built here.
        kernel: ``"c"``, ``"python"`` or ``None`` (``$VISPLAN_KERNEL``, else ``"c"``): who
            computes :meth:`velocity` and :meth:`velocity_batch`.

    Raises:
        PlanningError: field ``planner.tracking_margin``, for a tracking margin that leaves no
            field of view or no room to fly in.

    Examples:
        >>> import visplan
        >>> from visplan.scenario import load_bundled_scenario
        >>> scn = load_bundled_scenario("default")
        >>> planner = visplan.Planner(scn)
        >>> planner.goal == scn.goal, planner.poi_ids
        (True, ('tag0',))
        >>> planner.velocity(scn.goal)  # at the goal the field is still
        (0.0, 0.0, 0.0, 0.0)
    """

    def __init__(
        self, scn: Scenario, segment: MissionSegment | None = None,
        reference_xy: Sequence[float] | None = None, scene: SceneGeometry | None = None,
        kernel: str | None = None,
    ) -> None:
        self.scn = scn
        self.kernel_choice = kernel
        """``c``, ``python`` or ``None`` (``$VISPLAN_KERNEL``, else ``c``): who computes
        :meth:`velocity` and :meth:`velocity_batch` (:mod:`visplan.kernel`)."""
        self._kernel: kernel_module.KernelPlanner | None = None
        self._chosen_kernel: tuple[kernel_module.KernelPlanner | None] | None = None
        self._field: Callable[[float, float, float, float], tuple[float, float, float, float]] | None = None
        """What :meth:`velocity` calls once a state is checked (the kernel's or the reference's)."""
        self.scene = scene if scene is not None else SceneGeometry(scn)
        _check_tracking_margin(self.scene)
        segment = segment if segment is not None else scn.segments()[0]
        self.segment = segment
        self.goal = tuple(float(v) for v in segment.goal)
        self.poi_ids = tuple(segment.pois)
        pois = [scn.poi(pid) for pid in self.poi_ids]
        self.pois_xyz = [(float(p.position[0]), float(p.position[1]), float(p.position[2])) for p in pois]
        self.pois_xy = [(p[0], p[1]) for p in self.pois_xyz]
        self.disc_centres_xy = [(float(p.position[0]), float(p.position[1])) for p in scn.pois]
        self._pois_xyz_np = np.array(self.pois_xyz, dtype=float).reshape(-1, 3)
        self._pois_xy_np = self._pois_xyz_np[:, :2]
        params = scn.planner
        self.params = params
        scene = self.scene
        tracking_m = scene.tracking_m
        self.half_fov_h = scene.half_fov_h
        """Horizontal half-angle the planner keeps the PoIs within (the camera's less the
        tracking margin) [rad]."""
        self.half_fov_v = scene.half_fov_v
        """Vertical half-angle the planner keeps the PoIs within [rad]."""
        self.tan_h = math.tan(self.half_fov_h)
        self.tan_v = math.tan(self.half_fov_v)
        self.bounds = tuple(float(b) for b in scn.input_bounds)
        self._reach_box = (
            tuple(float(v) - MAX_WORKSPACE_SIDE_M for v in scn.workspace.min),
            tuple(float(v) + MAX_WORKSPACE_SIDE_M for v in scn.workspace.max),
        )
        """:meth:`visplan.scenario.Workspace.beyond_reach` for one state, in plain floats: the
        scalar API checks every call against it."""
        self.ws_min = tuple(float(v) + tracking_m for v in scn.workspace.min)
        """Lower corner of the box the planner keeps to (the workspace's, moved in by the
        tracking margin) [m]."""
        self.ws_max = tuple(float(v) - tracking_m for v in scn.workspace.max)
        self.standoff_m = float(scn.standoff) + tracking_m
        """Stand-off radius the planner keeps (the scenario's plus the tracking margin) [m]."""
        self.vehicle_radius_m = float(scn.vehicle_radius) + tracking_m
        """Distance from every obstacle the planner keeps (vehicle radius plus tracking margin) [m]."""
        self.range_m = float(params.modulation_range)
        self.margin_m = float(params.modulation_margin)
        self.disc_radius_m = self.standoff_m + self.margin_m
        # The scalar field's parameters as plain floats, read once rather than per update.
        self._gain = float(params.gain)
        self._height_law = (float(params.delta), float(params.eps_z), float(params.restore_rate))
        self._tie_break = float(params.tie_break)
        self._last_window: tuple[float, float, float, tuple] = (math.nan, math.nan, math.nan, ())

        self.obstacle_polygons = scene.obstacle_polygons
        self.obstacle_features = scene.obstacle_features
        self.regions = {pid: scene.region(pid) for pid in self.poi_ids}
        self.radial = {pid: scene.radial(pid) for pid in self.poi_ids}
        self.shadow_features = {pid: scene.shadow_features(pid) for pid in self.poi_ids}
        self.tracking_m = tracking_m
        if reference_xy is None:
            reference_xy = self.pois_xy[0] if len(self.poi_ids) == 1 else self.goal[:2]
        reference_xy = (float(reference_xy[0]), float(reference_xy[1]))
        self.on_poi = len(self.poi_ids) == 1 and reference_xy == self.pois_xy[0]
        """Whether the modulation cell is the PoI's own (else the goal's star cell)."""
        self.reference_xy = reference_xy
        """The point whose star-shaped cell the modulation keeps the robot in [m]."""
        self.vertical_pairs = horizontal.vertical_pairs(self.pois_xyz, self.half_fov_v)
        self.xi_goal = self._xi_at(self.goal)
        edge = min(self.xi_goal, 1.0 - self.xi_goal) if math.isfinite(self.xi_goal) else 0.0
        self.mu = min(float(params.mu), 0.8 * edge)
        """The barrier's outer threshold for this goal (the scenario's ``mu`` or less)."""
        self.chi = min(float(params.chi), 0.5 * self.mu)
        """The barrier's pole for this goal (the scenario's ``chi`` or less)."""

    def __getstate__(self) -> dict:
        # The kernel's view points into C memory of this process: a copy (a planner process's
        # result) opens the planner again where it is used.
        state = self.__dict__.copy()
        state["_kernel"] = None
        state["_chosen_kernel"] = None
        state["_field"] = None
        return state

    def kernel(self, module) -> kernel_module.KernelPlanner:
        """This planner opened in the C kernel ``module`` (packed on first use)."""
        if self._kernel is None:
            self._kernel = kernel_module.KernelPlanner(self, module)
        return self._kernel

    def _c_kernel(self) -> kernel_module.KernelPlanner | None:
        """The planner in the C kernel when that is selected and built, else ``None``."""
        if self._chosen_kernel is None:
            module = kernel_module.extension(self.kernel_choice)
            self._chosen_kernel = (None if module is None else self.kernel(module),)
        return self._chosen_kernel[0]

    @cached_property
    def modulation_geometry(self) -> ModulationGeometry:
        """The modulation cell and its nearest-boundary queries, built on first use: a mission
        checks many goals with planners whose field it never flies, and the cell is most of a
        planner's build."""
        scene = self.scene
        lo, hi = scene.ws_min_xy, scene.ws_max_xy
        if self.on_poi:
            # A PoI's own grown shadows are radially closed from it: the free set is the cell.
            blocked = shapely.union_all([scene.grown_shadows(self.poi_ids[0]), scene.cell_walls])
            cell = geometry.free_piece(self.reference_xy, blocked, lo, hi)
        else:
            cell = geometry.star_cell(self.reference_xy, scene.blocked(self.poi_ids), lo, hi, float(self.params.shadow_turn))
        return ModulationGeometry.build(self.reference_xy, cell, lo, hi, self.range_m)

    # ----------------------------------------------------------------- regions
    @property
    def region(self):
        """Exact occlusion-free region of all watched PoIs (their intersection)."""
        regions = list(self.regions.values())
        out = regions[0]
        for r in regions[1:]:
            out = out.intersection(r)
        return out

    def window(self, x: float, y: float, psi: float):
        """The yaw window at (x, y) unwrapped around ``psi``: the horizontal FoV window of every
        watched PoI, narrowed to the yaws at which their height bands meet;
        ``(f_lo, f_hi, grad_lo, grad_hi)``."""
        # The guard's check of a step and the next update ask for the window at the same state:
        # the last answer is kept (one tuple, replaced whole, so concurrent readers see a
        # consistent one).
        last = self._last_window
        if last[0] == x and last[1] == y and last[2] == psi:
            return last[3]
        f_lo, f_hi, g_lo, g_hi = horizontal.yaw_window(x, y, psi, self.pois_xy, self.half_fov_h)
        if self.vertical_pairs:
            f_lo, f_hi, g_lo, g_hi = horizontal.joint_window(x, y, psi, f_lo, f_hi, g_lo, g_hi, self.vertical_pairs)
        window = (f_lo, f_hi, g_lo, g_hi)
        self._last_window = (x, y, psi, window)
        return window

    def window_batch(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`window` at states ``(N, 4)``, each unwrapped around its own yaw; an empty
        window has ``f_hi <= f_lo``."""
        Y = np.asarray(Y, dtype=float).reshape(-1, 4)
        f_lo, f_hi, g_lo, g_hi = horizontal.yaw_window_batch(Y, self._pois_xy_np, self.half_fov_h)
        if self.vertical_pairs:
            return horizontal.joint_window_batch(Y, f_lo, f_hi, g_lo, g_hi, self.vertical_pairs)
        return f_lo, f_hi, g_lo, g_hi

    def height_band_batch(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The band of heights ``[z_lo, z_hi]`` [m] that keeps every watched PoI in the vertical
        field of view at states ``(N, 4)``, inside the planner's box, and its gradients; an
        empty band has ``z_hi <= z_lo``."""
        Y = np.asarray(Y, dtype=float).reshape(-1, 4)
        return vertical.height_band_batch(Y, self._pois_xyz_np, self.tan_v, self.ws_min[2], self.ws_max[2])

    def _xi_at(self, y) -> float:
        f_lo, f_hi, _, _ = self.window(y[0], y[1], y[3])
        return (y[3] - f_lo) / (f_hi - f_lo) if f_hi > f_lo else math.nan

    # ------------------------------------------------------------ admissibility
    def _margins(self, y) -> list[tuple[str, float]]:
        """``(name, margin)`` of every constraint the planner keeps at a state (positive =
        violated): the exact constraints tightened by the tracking margin (the half-angles, the
        workspace, the vehicle radius and the stand-off as stated on the planner; line of sight
        clear from every position within the margin), checking each watched PoI. Without a
        tracking margin these are the scalar fast path of :func:`visplan.metrics.state_margins`,
        the one definition."""
        return self._pose_margins(y) + self._planar_margins(y[0], y[1])

    def _pose_margins(self, y) -> list[tuple[str, float]]:
        """The margins of :meth:`_margins` that depend on the height and the yaw: the workspace
        box and each watched PoI's field of view."""
        x, yy, z = y[0], y[1], y[2]
        lo, hi = self.ws_min, self.ws_max
        out = [("workspace", max(lo[0] - x, x - hi[0], lo[1] - yy, yy - hi[1], lo[2] - z, z - hi[2]))]
        for poi in self.pois_xyz:
            fh, fv, front = fov_margins_scalar(poi, y, self.tan_h, self.tan_v)
            out += (("fov_h", fh), ("fov_v", fv), ("front", front))
        return out

    def _planar_margins(self, x: float, yy: float) -> list[tuple[str, float]]:
        """The margins of :meth:`_margins` that depend on the planar position alone: line of
        sight to each watched PoI, the stand-off discs and the obstacles."""
        out = []
        for pid, poi in zip(self.poi_ids, self.pois_xyz):
            dx, dy = x - poi[0], yy - poi[1]
            r = math.hypot(dx, dy)
            if r > 0.0:
                occlusion = r - self.radial[pid].radius(math.atan2(dy, dx))
                features = self.shadow_features[pid]
                near = features.nearest(x, yy) if features is not None else None
                if near is not None:
                    occlusion = max(occlusion, self.tracking_m - near.distance_m)
                out.append(("occlusion", occlusion))
        standoff_m = self.standoff_m
        for cx, cy in self.disc_centres_xy:
            out.append(("standoff", standoff_m - math.hypot(x - cx, yy - cy)))
        near = self.obstacle_features.nearest(x, yy)
        if near is not None:
            out.append(("collision", self.vehicle_radius_m - near.distance_m))
        return out

    def pose_admissible(self, y, margin_m: float = 0.0) -> bool:
        """Whether the constraints on the height and the yaw (:meth:`_pose_margins`) hold with
        ``margin_m`` to spare; :meth:`admissible` is this and the planar ones."""
        for _, value in self._pose_margins(y):
            if value > -margin_m:
                return False
        return True

    def planar_clearance(self, x: float, yy: float, margin_m: float = 0.0) -> float | None:
        """``None`` unless the planar constraints (:meth:`_planar_margins`) hold at (x, yy) with
        ``margin_m`` to spare; else a distance [m] within which they hold at every position.

        Each planar margin is bounded by a distance that shrinks by at most the distance moved
        (1-Lipschitz): the stand-off's is a distance itself; the ray test's margin is at most
        minus :meth:`visplan.geometry.RadialFunction.boundary_distance`, which bounds what it
        accepts; the collision margin, and with a tracking margin the exact shadows' part of
        line of sight, use the signed distance to the segments their queries know, positive
        where the ray test accepts (outside every obstacle and shadow), so at least the
        unsigned distance to those segments (:meth:`visplan.geometry.BoundaryFeatures.boundary_distance`;
        a query beyond range reports nothing, which passes). Each may shrink until its margin
        reaches ``-margin_m`` less :data:`_BOUND_ROUNDING_M`."""
        if any(value > -margin_m for _, value in self._planar_margins(x, yy)):
            return None
        if not self.poi_ids:
            return 0.0
        cap = -margin_m - _BOUND_ROUNDING_M
        clearance_m = math.inf
        for pid, poi in zip(self.poi_ids, self.pois_xyz):
            if x == poi[0] and yy == poi[1]:
                return 0.0
            clearance_m = min(clearance_m, cap + self.radial[pid].boundary_distance(x, yy))
            features = self.shadow_features[pid]
            if features is not None:
                clearance_m = min(clearance_m, cap - self.tracking_m + features.boundary_distance(x, yy))
        for cx, cy in self.disc_centres_xy:
            clearance_m = min(clearance_m, cap - self.standoff_m + math.hypot(x - cx, yy - cy))
        clearance_m = min(clearance_m, cap - self.vehicle_radius_m + self.obstacle_features.boundary_distance(x, yy))
        return max(0.0, clearance_m)

    def violations(self, y, margin_m: float = 0.0) -> dict[str, float]:
        """The planner's constraints (:meth:`_margins`) at a state: ``{name: margin}`` of those
        violated (positive margins), checking each watched PoI; ``margin_m`` tightens every test."""
        out: dict[str, float] = {}
        for name, value in self._margins(y):
            if value > -margin_m and value > out.get(name, -math.inf):
                out[name] = value
        return out

    def admissible(self, y, margin_m: float = 0.0) -> bool:
        """Whether every constraint the planner keeps holds at a state with ``margin_m`` to spare."""
        for _, value in self._margins(y):
            if value > -margin_m:
                return False
        return True

    def planner_margins(self, y) -> dict[str, float]:
        """How far inside the modulation cell a state is (m; negative = outside), and, in the
        PoI's own cell, outside the stand-off discs (which that cell modulates on their own)."""
        x, yy = y[0], y[1]
        out = {"cell": self.modulation_geometry.depth(x, yy)}
        if self.on_poi:
            out["standoff_disc"] = min(math.hypot(x - p[0], yy - p[1]) for p in self.disc_centres_xy) - self.disc_radius_m
        return out

    def check_start(self, y, field: str = "start") -> None:
        """Raise :class:`PlanningError` unless the planner can start from ``y``."""
        self._check_state(field, y, goal=False)

    def check_goal(self, field: str = "goal") -> None:
        """Raise :class:`PlanningError` unless the segment's goal is one the planner reaches."""
        self._check_state(field, self.goal, goal=True)

    def _check_state(self, field: str, y, goal: bool) -> None:
        from visplan.metrics import broken_constraints, state_margins, violated

        if violated(self.scn, y, self.poi_ids):
            raise PlanningError(field, f"not admissible: {'; '.join(p for _, _, p in broken_constraints(self.scn, y, self.poi_ids))}")
        scene = self.scene
        outside = scene.outside_working_set(y[:2], self.poi_ids)
        if outside is not None:
            distance_m, names = outside
            tracking = f"; its tracking margin adds {scene.tracking_m:g} m to each, shadows included" if scene.tracking_m else ""
            raise PlanningError(
                field,
                f"admissible but {distance_m:.3g} m outside the planner's working set ({', '.join(names)}: the "
                f"planner keeps {self.params.working_margin:g} m beyond the vehicle radius, the stand-off and the "
                f"walls, {self.margin_m:g} m beyond the virtual obstacles, and turns shadow edges "
                f"{math.degrees(self.params.shadow_turn):g} deg outward{tracking})",
            )
        kept = self.violations(y) if scene.tracking_m or scene.tracking_rad else {}
        if kept:
            exact = state_margins(self.scn, y, self.poi_ids)
            slack_rad = _fov_slack_rad(self.scn, y, self.pois_xyz)
            detail = ", ".join(
                f"{k} {math.degrees(slack_rad[k]):.3g} deg inside the camera's edge" if k in slack_rad
                else f"{k} {-exact[k]:.3g} m clear"
                for k in sorted(kept)
            )
            raise PlanningError(
                field,
                f"admissible but inside the planner's tracking margin ({detail}; it keeps "
                f"{scene.tracking_m:g} m beyond every obstacle, stand-off disc, wall, floor, ceiling and line of "
                f"sight, and every PoI {math.degrees(scene.tracking_rad):g} deg inside the camera's edges)",
            )
        if goal:
            narrowed = " (narrowed by the tracking margin)" if scene.tracking_m or scene.tracking_rad else ""
            f_lo, f_hi, _, _ = self.window(y[0], y[1], y[3])
            edge_rad = min(y[3] - f_lo, f_hi - y[3])
            if not edge_rad >= _MIN_GOAL_YAW_EDGE_RAD:
                raise PlanningError(
                    field,
                    f"yaw within {math.degrees(max(edge_rad, 0.0)):.2f} deg of the FoV window's edge{narrowed}; the planner "
                    f"needs {math.degrees(_MIN_GOAL_YAW_EDGE_RAD):g} deg",
                )
            z_lo, z_hi, _, _ = vertical.height_band(
                y[0], y[1], y[3], self.pois_xyz, self.tan_v, self.ws_min[2], self.ws_max[2]
            )
            need = _GOAL_HEIGHT_EPS_SHARE * float(self.params.eps_z)
            if min(y[2] - z_lo, z_hi - y[2]) < need:
                raise PlanningError(
                    field,
                    f"height within {need:g} m of the vertical FoV band [{z_lo:.3f}, {z_hi:.3f}] m{narrowed}; "
                    f"the planner needs {_GOAL_HEIGHT_EPS_SHARE:g} eps_z, beyond which its height law settles",
                )

    # -------------------------------------------------------------- the field
    def velocity(self, y: Sequence[float] | np.ndarray) -> tuple[float, float, float, float]:
        """The bounded input ``w = [vx, vy, vz, wyaw]`` at one state (the scalar path).

        It returns a tuple of four floats, where a controller's ``velocity(t_s, y)``
        (:class:`CvfController`, :class:`visplan.baselines.Controller`) returns an array: this
        is the field's hot path, about 2 us a call through the C kernel, and building an array
        from the kernel's four floats would add about 0.25 us (15 %) to every call; the guard
        and the simulation's loop use the floats as they are. ``np.asarray(w)`` makes one.

        Args:
            y: the state ``[x, y, z, yaw]`` (m, m, m, rad): four finite real numbers, a
                sequence or an array of shape ``(4,)``.

        Returns:
            ``(vx, vy, vz, wyaw)`` (m/s, m/s, m/s, rad/s), each within the scenario's
            ``input_bounds`` (the whole vector scaled by one factor, so its direction is kept).

        Raises:
            PlanningError: field ``y``, for anything but four finite real numbers, a position
                more than ``MAX_WORKSPACE_SIDE_M`` outside the workspace, or one within
                :data:`MIN_BEARING_DISTANCE_M` of straight above or below a watched PoI (no
                bearing to it).

        Examples:
            >>> import visplan
            >>> from visplan.scenario import load_bundled_scenario
            >>> scn = load_bundled_scenario("default")
            >>> w = visplan.Planner(scn).velocity(scn.start)
            >>> [round(v, 3) for v in w]  # full speed along x, the yaw turning with the motion
            [0.5, 0.087, 0.058, 0.102]
            >>> visplan.Planner(scn).velocity([0.0, 0.0, 1.0])
            Traceback (most recent call last):
            ...
            visplan.fields.cvf.PlanningError: y: expected a state [x, y, z, yaw] of 4 real numbers, got 3 values
        """
        state = self._state(y)
        if self._field is None:
            c_kernel = self._c_kernel()
            self._field = c_kernel.velocity if c_kernel is not None else self._velocity
        return self._field(*state)

    def _state(self, y, field: str = "y") -> tuple[float, float, float, float]:
        """``y`` as four floats, checked as :meth:`velocity` says (errors name ``field``)."""
        expected = "expected a state [x, y, z, yaw] of 4 real numbers"
        if type(y) in (tuple, list) and len(y) == 4 and all(isinstance(v, float) for v in y):
            # The common case, four floats (numpy's float64 among them): only finiteness is left.
            x, yy, z, psi = float(y[0]), float(y[1]), float(y[2]), float(y[3])
        elif isinstance(y, np.ndarray):
            if y.shape != (4,):
                raise PlanningError(field, f"{expected}, got an array of shape {y.shape}")
            if y.dtype.kind not in "iuf":
                raise PlanningError(field, f"{expected}, got an array of {y.dtype}")
        elif isinstance(y, (str, bytes, bytearray)) or not isinstance(y, Sequence):
            raise PlanningError(field, f"{expected}, got {type(y).__name__}")
        elif len(y) != 4:
            raise PlanningError(field, f"{expected}, got {len(y)} values")
        elif not all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)) for v in y):
            raise PlanningError(field, f"{expected}, got {y!r:.80}")
        if type(y) not in (tuple, list) or not all(isinstance(v, float) for v in y):
            try:
                x, yy, z, psi = float(y[0]), float(y[1]), float(y[2]), float(y[3])
            except OverflowError:
                raise PlanningError(field, f"{expected}, got a number too large for a float: {y!r:.80}") from None
        if not (math.isfinite(x) and math.isfinite(yy) and math.isfinite(z) and math.isfinite(psi)):
            raise PlanningError(field, f"expected finite numbers, got [{x}, {yy}, {z}, {psi}]")
        lo, hi = self._reach_box
        if not (lo[0] <= x <= hi[0] and lo[1] <= yy <= hi[1] and lo[2] <= z <= hi[2]):
            raise PlanningError(field, f"({x:g}, {yy:g}, {z:g}) lies more than {MAX_WORKSPACE_SIDE_M:g} m outside the workspace")
        for poi_id, (px, py) in zip(self.poi_ids, self.pois_xy):
            if abs(x - px) < MIN_BEARING_DISTANCE_M and abs(yy - py) < MIN_BEARING_DISTANCE_M:
                raise PlanningError(field, f"within {MIN_BEARING_DISTANCE_M:g} m of straight above or below PoI {poi_id!r}: "
                                    "the bearing to it is undefined")
        return x, yy, z, psi

    def _velocity(self, x: float, yy: float, z: float, psi: float) -> tuple[float, float, float, float]:
        """:meth:`velocity` at a state already checked (the simulation's own, every step)."""
        k = self._gain
        mu, chi = self.mu, self.chi
        xg, yg, zg, _ = self.goal

        f_lo, f_hi, g_lo, g_hi = self.window(x, yy, psi)
        width = f_hi - f_lo
        if width <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        xi = (psi - f_lo) / width

        fx, fy = self._modulated_planar(x, yy, k * (xg - x), k * (yg - yy))

        xi_rate = k * (self.xi_goal - xi) - horizontal.repulsion_slope(xi, mu, chi)
        # Inverse of the lower-triangular Jacobian of phi = [x, y, xi]:
        # xi' = (psi' - grad(f_lo).p' - xi grad(width).p') / width.
        gx = (1.0 - xi) * g_lo[0] + xi * g_hi[0]
        gy = (1.0 - xi) * g_lo[1] + xi * g_hi[1]
        yaw_rate = width * xi_rate + gx * fx + gy * fy

        z_lo, z_hi, gz_lo, gz_hi = vertical.height_band(
            x, yy, psi, self.pois_xyz, self.tan_v, self.ws_min[2], self.ws_max[2]
        )
        rate_lo = gz_lo[0] * fx + gz_lo[1] * fy + gz_lo[2] * yaw_rate
        rate_hi = gz_hi[0] * fx + gz_hi[1] * fy + gz_hi[2] * yaw_rate
        z_rate = vertical.height_rate(
            z,
            k * (zg - z),
            z_lo,
            z_hi,
            rate_lo,
            rate_hi,
            *self._height_law,
        )
        scale = bound_scale((fx, fy, z_rate, yaw_rate), self.bounds)
        return fx / scale, fy / scale, z_rate / scale, yaw_rate / scale

    def _modulated_planar(self, x: float, yy: float, fx: float, fy: float) -> tuple[float, float]:
        """In the PoI's own cell, the attraction modulated against the nearest boundary only: the
        cell's (walls included) or a stand-off disc. Modulating against each in turn lets one undo
        another where they meet (a period-2 chatter between a disc and a shadow).

        A goal's cell is star-shaped about the goal, so the attraction, which runs along the ray
        to it, never leaves the cell: it goes unmodulated. Modulated, it could only slow down or,
        where the nearest edge faces away from the goal, be turned sideways by the reference
        direction's floor (a one-step swerve at full speed)."""
        if not self.on_poi:
            return fx, fy
        hit = self.modulation_geometry.boundary(x, yy)
        best = hit[0] if hit is not None else self.range_m
        disc = None
        for px, py in self.disc_centres_xy:
            dx, dy = x - px, yy - py
            r = math.hypot(dx, dy)
            if 0.0 < r and r - self.disc_radius_m < best:
                best = r - self.disc_radius_m
                disc = (dx / r, dy / r)
        if disc is not None:
            return modulation.modulate(
                fx, fy, best, (-disc[0], -disc[1]), disc, self.range_m, True, self._tie_break
            )
        if hit is not None:
            return modulation.modulate(fx, fy, hit[0], hit[1], hit[2], self.range_m, True)
        return fx, fy

    def velocity_batch(self, Y: np.ndarray) -> np.ndarray:
        """:meth:`velocity` over many states, vectorised.

        On the C kernel the values are exactly :meth:`velocity`'s; on the Python reference they
        agree to 1e-9 away from the switches of the hybrid height law. Works through
        :data:`BATCH_STATES` states at a time, so that its memory beyond the result does not
        grow with ``N``.

        Args:
            Y: states ``(N, 4)`` (or one ``(4,)``) of real numbers ``[x, y, z, yaw]`` (m, rad).

        Returns:
            The inputs ``(N, 4)`` [m/s, rad/s], row ``i`` at state ``Y[i]``.

        Raises:
            PlanningError: field ``Y`` for another shape or kind of array, ``Y[i]`` for the
                first state :meth:`velocity` would refuse.

        Examples:
            >>> import visplan
            >>> from visplan.scenario import load_bundled_scenario
            >>> scn = load_bundled_scenario("default")
            >>> planner = visplan.Planner(scn)
            >>> W = planner.velocity_batch([scn.start, scn.goal])
            >>> W.shape, W[0].tolist() == list(planner.velocity(scn.start)), W[1].tolist()
            ((2, 4), True, [0.0, 0.0, 0.0, 0.0])
        """
        try:
            Y = np.asarray(Y)
        except (TypeError, ValueError, OverflowError):
            raise PlanningError("Y", "expected states (N, 4) of real numbers") from None
        if Y.dtype.kind not in "iuf":
            raise PlanningError("Y", f"expected states (N, 4) of real numbers, got an array of {Y.dtype}")
        Y = Y.astype(float, copy=False)
        if Y.shape == (4,):
            Y = Y[None, :]
        if Y.ndim != 2 or Y.shape[1] != 4:
            raise PlanningError("Y", f"expected states of shape (N, 4) [x, y, z, yaw], got shape {Y.shape}")
        bad = ~np.isfinite(Y).all(axis=1) | self.scn.workspace.beyond_reach(Y[:, :3])
        for px, py in self.pois_xy:
            bad |= (np.abs(Y[:, 0] - px) < MIN_BEARING_DISTANCE_M) & (np.abs(Y[:, 1] - py) < MIN_BEARING_DISTANCE_M)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            self._state(Y[i], f"Y[{i}]")  # raises, naming what is wrong with it
        c_kernel = self._c_kernel()
        if c_kernel is not None:
            return c_kernel.velocity_batch(Y)
        W = np.empty_like(Y)
        for start in range(0, len(Y), BATCH_STATES):
            W[start : start + BATCH_STATES] = self._velocity_batch(Y[start : start + BATCH_STATES])
        return W

    def _velocity_batch(self, Y: np.ndarray) -> np.ndarray:
        k = float(self.params.gain)
        mu, chi = self.mu, self.chi
        xg, yg, zg, _ = self.goal
        f_lo, f_hi, g_lo, g_hi = self.window_batch(Y)
        width = f_hi - f_lo
        ok = width > 0.0
        safe_width = np.where(ok, width, 1.0)
        xi = (Y[:, 3] - f_lo) / safe_width

        f = self._modulated_planar_batch(Y[:, :2], k * (np.array([xg, yg]) - Y[:, :2]))
        xi_rate = k * (self.xi_goal - xi) - horizontal.repulsion_slope_batch(xi, mu, chi)
        fx, fy = f[:, 0], f[:, 1]
        gx = (1.0 - xi) * g_lo[:, 0] + xi * g_hi[:, 0]
        gy = (1.0 - xi) * g_lo[:, 1] + xi * g_hi[:, 1]
        yaw_rate = safe_width * xi_rate + (gx * fx + gy * fy)

        z_lo, z_hi, gz_lo, gz_hi = self.height_band_batch(Y)
        rate_lo = gz_lo[:, 0] * fx + gz_lo[:, 1] * fy + gz_lo[:, 2] * yaw_rate
        rate_hi = gz_hi[:, 0] * fx + gz_hi[:, 1] * fy + gz_hi[:, 2] * yaw_rate
        z_rate = vertical.height_rate_batch(
            Y[:, 2],
            k * (zg - Y[:, 2]),
            z_lo,
            z_hi,
            rate_lo,
            rate_hi,
            float(self.params.delta),
            float(self.params.eps_z),
            float(self.params.restore_rate),
        )
        scale = np.where(ok, bound_scale((fx, fy, z_rate, yaw_rate), self.bounds), np.inf)
        return np.stack([fx / scale, fy / scale, z_rate / scale, yaw_rate / scale], axis=-1)

    def _modulated_planar_batch(self, P: np.ndarray, f: np.ndarray) -> np.ndarray:
        if not self.on_poi:
            return f
        dist, n_out, e, found = self.modulation_geometry.boundary_batch(P)
        dist = np.where(found, dist, self.range_m)
        tie = np.zeros(len(P))
        for px, py in self.disc_centres_xy:
            rel = P - np.array([px, py])
            r = np.linalg.norm(rel, axis=-1)
            d = r - self.disc_radius_m
            nearer = (r > 0.0) & (d < dist)
            e_disc = rel / np.where(r > 0.0, r, 1.0)[:, None]
            dist = np.where(nearer, d, dist)
            n_out = np.where(nearer[:, None], -e_disc, n_out)
            e = np.where(nearer[:, None], e_disc, e)
            tie = np.where(nearer, float(self.params.tie_break), tie)
        return modulation.modulate_batch(f, dist, n_out, e, self.range_m, True, tie)

    def xi(self, y: Sequence[float] | np.ndarray) -> float:
        """Where the yaw sits in the current FoV window (0 and 1 are its edges)."""
        return self._xi_at(y)


class CvfController:
    """The CVF as a controller for :func:`visplan.simulate.simulate`, with the discrete guard.

    The guard halves an input (never the step ``dt``) whose step would leave the planner's
    admissible set (the exact one tightened by the tracking margin, with a tolerance of ``1e-7`` m) or jump across the yaw barrier's pole at ``chi`` (below
    which eq. (10) is zero again); after ``max_halvings`` it holds still, which is admissible.

    The constraints on height and yaw are checked at every step; those on the planar position
    alone (line of sight, stand-off, obstacles) only where a step leaves the disc around the
    last position they were checked at within which they are known to hold
    (:meth:`Planner.planar_clearance`; ``guard_bound=True``): the guard decides the same either
    way.

    Args:
        planner: the CVF of the segment to fly.
        dt_s: the simulation's fixed step [s] (the guard checks the state one step ahead).
        max_halvings: halvings of the input tried before holding still.
        guarded: ``False`` flies the field without the guard.
        guard_bound: ``False`` checks every constraint at every step.

    Examples:
        >>> import visplan
        >>> from visplan.scenario import load_bundled_scenario
        >>> scn = load_bundled_scenario("default")
        >>> controller = visplan.CvfController(visplan.Planner(scn), scn.planner.dt)
        >>> controller.velocity(0.0, scn.start).round(3)
        array([0.5  , 0.087, 0.058, 0.102])
        >>> controller.guard_interventions  # the field kept every constraint by itself
        0
    """

    def __init__(
        self, planner: Planner, dt_s: float, max_halvings: int = 12, guarded: bool = True, guard_bound: bool = True
    ):
        self.planner = planner
        self.dt_s = float(dt_s)
        self.max_halvings = max_halvings
        self.guarded = guarded
        """``False`` flies the field alone (to show that it keeps every constraint by itself)."""
        self.guard_bound = guard_bound
        """``False`` runs the full admissibility check at every step (the reference the bound is
        tested against; the flight is the same)."""
        self.guard_interventions = 0
        self._clear_disc = (math.nan, math.nan, 0.0)
        """``(x, y, radius)`` [m]: a disc where the planar constraints hold (none at first)."""

    def velocity(self, t_s: float, y) -> np.ndarray:
        """The guarded input over ``[t_s, t_s + dt_s)`` (:class:`visplan.baselines.Controller`).

        Args:
            t_s: the time [s] (unused: the field depends on the state alone).
            y: the state ``[x, y, z, yaw]`` (m, rad), already checked (the simulation's own).

        Returns:
            ``[vx, vy, vz, wyaw]`` (m/s, rad/s), shape ``(4,)``: the field's input, halved as
            often as the guard needed (zero when no halving keeps the state admissible).
        """
        w = self.planner._velocity(float(y[0]), float(y[1]), float(y[2]), float(y[3]))
        return np.array(self.guard(y, w) if self.guarded else w)

    def guard(self, y, w) -> tuple[float, float, float, float]:
        """The largest ``w / 2^j`` whose step keeps the state admissible.

        Args:
            y: the state ``[x, y, z, yaw]`` (m, rad).
            w: the input to apply over one step ``dt_s`` [m/s, rad/s].

        Returns:
            ``w`` itself, ``w / 2^j`` for the smallest ``j <= max_halvings`` whose step stays
            admissible without crossing the yaw barrier's pole, or zeros.
        """
        planner = self.planner
        chi = planner.chi
        xi_now = None
        for j in range(self.max_halvings + 1):
            s = self.dt_s / (2**j)
            y_next = (
                y[0] + w[0] * s,
                y[1] + w[1] * s,
                y[2] + w[2] * s,
                horizontal.wrap_angle(y[3] + w[3] * s),
            )
            if self._admissible(y_next):
                xi_next = planner.xi(y_next)
                crosses = False
                if not chi < xi_next < 1.0 - chi:
                    # Only a step that ends beyond a pole can have jumped across it.
                    xi_now = planner.xi(y) if xi_now is None else xi_now
                    crosses = (xi_now > chi >= xi_next) or (xi_now < 1.0 - chi <= xi_next)
                if not crosses:
                    if not j:
                        return tuple(w)
                    self.guard_interventions += 1
                    return tuple(v / (2**j) for v in w)
        self.guard_interventions += 1
        return 0.0, 0.0, 0.0, 0.0

    def _admissible(self, y) -> bool:
        planner = self.planner
        if not self.guard_bound:
            return planner.admissible(y, margin_m=_GUARD_TOL_M)
        if not planner.pose_admissible(y, margin_m=_GUARD_TOL_M):
            return False
        x_a, y_a, clearance_m = self._clear_disc
        if math.hypot(y[0] - x_a, y[1] - y_a) <= clearance_m:
            return True
        clearance = planner.planar_clearance(y[0], y[1], margin_m=_GUARD_TOL_M)
        if clearance is None:
            return False
        self._clear_disc = (y[0], y[1], clearance)
        return True
