"""The composed control vector field (eq. 23 with the vertical law of eqs. 17-18) and its guard.

Per update, for a state ``y = [x, y, z, psi]`` and goal ``y_g``:

1. attraction in ``phi`` coordinates, ``f_a = k (phi(y_g) - phi(y))`` (METHOD.md: eq. (9) as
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

:class:`CvfController` adds the discrete-time guard of METHOD.md: an input whose step would land
outside the admissible set, or jump across a barrier's pole, is halved (``dt`` stays fixed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from visplan import geometry
from visplan.camera import fov_margins_scalar
from visplan.fields import horizontal, modulation, vertical
from visplan.scenario import MissionSegment


class PlanningError(ValueError):
    """A start or goal the planner refuses; ``field`` names it (``start``, ``goal``, ...)."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


# Least sine between the reference direction and the boundary it is modulated against.
_MIN_REFERENCE_SINE = 0.05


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
    region: object
    features: geometry.BoundaryFeatures

    @classmethod
    def build(cls, reference_xy, region, ws_min_xy, ws_max_xy, range_m: float) -> "ModulationGeometry":
        # Everything outside the cell, out to past the workspace, so that no point the robot can
        # reach lies outside both the cell and its complement.
        excluded = geometry.clip_box(ws_min_xy, ws_max_xy, 4.0).difference(region)
        # Half a centimetre of simplification, well inside the margins, removes the many tiny
        # edges of contoured virtual obstacles and arcs that would crowd the buckets.
        excluded = shapely.simplify(excluded, 0.005, preserve_topology=True)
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

    Per PoI: the exact occlusion-free region and its radial function, and the grown,
    outward-turned shadows the modulation keeps out of; per set of PoIs: the virtual obstacles
    (``visplan.multi``) grown by the modulation margin.
    """

    def __init__(self, scn):
        self.scn = scn
        self.ws_min_xy = tuple(float(v) for v in scn.workspace.min[:2])
        self.ws_max_xy = tuple(float(v) for v in scn.workspace.max[:2])
        self.obstacle_polygons = geometry.obstacle_polygons(scn.obstacles)
        union = shapely.union_all(self.obstacle_polygons) if self.obstacle_polygons else shapely.Polygon()
        self.obstacle_features = geometry.BoundaryFeatures(
            union, self.ws_min_xy, self.ws_max_xy, float(scn.vehicle_radius) + 0.05
        )
        self.grow_m = float(scn.vehicle_radius) + float(scn.planner.modulation_margin)
        self._regions: dict[str, object] = {}
        self._radial: dict[str, geometry.RadialFunction] = {}
        self._shadows: dict[str, object] = {}
        self._virtual: dict[frozenset, object] = {}
        self._planners: dict[tuple, Planner] = {}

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
        """Grown obstacles and outward-turned shadows from a PoI (modulation geometry)."""
        if poi_id not in self._shadows:
            self._shadows[poi_id] = geometry.grown_shadows(
                self._xy(poi_id),
                self.obstacle_polygons,
                self.ws_min_xy,
                self.ws_max_xy,
                self.grow_m,
                float(self.scn.planner.shadow_turn),
            )
        return self._shadows[poi_id]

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
                # A 4 cm contour grid (refined by bisection) is ample for steering: the guard
                # checks the exact FoV of every watched PoI at every step anyway.
                vo = multi.virtual_obstacles(
                    pois, scn.camera.half_fov_h, scn.camera.half_fov_v, scn.workspace, grid_m=0.04
                )
                self._virtual[key] = vo.union.buffer(float(scn.planner.modulation_margin), quad_segs=3)
        return self._virtual[key]

    def planner(self, goal, poi_ids) -> "Planner":
        """The CVF of a goal and PoI set in this scene, built once and shared (the mission
        planner's legs, the playground's field layer)."""
        key = (tuple(float(v) for v in goal), tuple(poi_ids))
        if key not in self._planners:
            self._planners[key] = Planner(self.scn, MissionSegment(key[0], key[1]), scene=self)
        return self._planners[key]

    def blocked(self, poi_ids, with_discs: bool = False):
        """Everything the modulation keeps out of while watching ``poi_ids``; ``with_discs``
        adds every PoI's stand-off disc grown by the margin (the star cells of a reference point
        other than a PoI treat them as obstacles and shadow them too)."""
        parts = [self.grown_shadows(pid) for pid in poi_ids]
        parts.append(self.virtual_obstacles(poi_ids))
        if with_discs:
            radius = float(self.scn.standoff) + float(self.scn.planner.modulation_margin)
            parts.extend(shapely.Point(p.position[:2]).buffer(radius, quad_segs=8) for p in self.scn.pois)
        return shapely.union_all([p for p in parts if not p.is_empty])


class Planner:
    """The CVF for one mission segment: goal, watched PoIs, the scenario's obstacles and bounds.

    ``segment``: a ``MissionSegment`` (goal and PoI ids); default: the scenario's first segment.
    ``reference_xy``: the point whose star-shaped cell of the free set the modulation keeps the
    robot in (default: the PoI, for one PoI; the goal, for several, whose joint free set need not
    be star-shaped — :mod:`visplan.mission` chains cells where one does not reach).
    ``scene``: shared :class:`SceneGeometry` of the scenario (built when not given).
    """

    def __init__(self, scn, segment=None, reference_xy=None, scene: SceneGeometry | None = None):
        self.scn = scn
        self.scene = scene if scene is not None else SceneGeometry(scn)
        segment = segment if segment is not None else scn.segments()[0]
        self.segment = segment
        self.goal = tuple(float(v) for v in segment.goal)
        self.poi_ids = tuple(segment.pois)
        pois = [scn.poi(pid) for pid in self.poi_ids]
        self.pois_xyz = [tuple(float(v) for v in p.position) for p in pois]
        self.pois_xy = [(p[0], p[1]) for p in self.pois_xyz]
        # Every PoI's stand-off disc is kept clear, watched or not.
        self.disc_centres_xy = [(float(p.position[0]), float(p.position[1])) for p in scn.pois]
        self._pois_xyz_np = np.array(self.pois_xyz, dtype=float).reshape(-1, 3)
        self._pois_xy_np = self._pois_xyz_np[:, :2]
        params = scn.planner
        self.params = params
        self.half_fov_h = float(scn.camera.half_fov_h)
        self.half_fov_v = float(scn.camera.half_fov_v)
        self.tan_h = math.tan(self.half_fov_h)
        self.tan_v = math.tan(self.half_fov_v)
        self.bounds = tuple(float(b) for b in scn.input_bounds)
        self.ws_min = tuple(float(v) for v in scn.workspace.min)
        self.ws_max = tuple(float(v) for v in scn.workspace.max)
        self.standoff_m = float(scn.standoff)
        self.vehicle_radius_m = float(scn.vehicle_radius)
        self.range_m = float(params.modulation_range)
        self.margin_m = float(params.modulation_margin)
        self.wall_margin_m = self.margin_m
        self.disc_radius_m = self.standoff_m + self.margin_m

        scene = self.scene
        self.obstacle_polygons = scene.obstacle_polygons
        self.obstacle_features = scene.obstacle_features
        self.regions = {pid: scene.region(pid) for pid in self.poi_ids}
        self.radial = {pid: scene.radial(pid) for pid in self.poi_ids}
        if reference_xy is None:
            reference_xy = self.pois_xy[0] if len(self.poi_ids) == 1 else self.goal[:2]
        reference_xy = (float(reference_xy[0]), float(reference_xy[1]))
        if len(self.poi_ids) == 1 and reference_xy == self.pois_xy[0]:
            # A PoI's own grown shadows are radially closed from it: the free set is the cell.
            cell = geometry.free_piece(reference_xy, scene.grown_shadows(self.poi_ids[0]), self.ws_min[:2], self.ws_max[:2])
        else:
            cell = geometry.star_cell(
                reference_xy, scene.blocked(self.poi_ids, with_discs=True), self.ws_min[:2], self.ws_max[:2], float(params.shadow_turn)
            )
        self.modulation_geometry = ModulationGeometry.build(reference_xy, cell, self.ws_min[:2], self.ws_max[:2], self.range_m)
        self.vertical_pairs = horizontal.vertical_pairs(self.pois_xyz, self.half_fov_v)
        self.xi_goal = self._xi_at(self.goal)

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
        f_lo, f_hi, g_lo, g_hi = horizontal.yaw_window(x, y, psi, self.pois_xy, self.half_fov_h)
        if self.vertical_pairs:
            return horizontal.joint_window(x, y, psi, f_lo, f_hi, g_lo, g_hi, self.vertical_pairs)
        return f_lo, f_hi, g_lo, g_hi

    def _xi_at(self, y) -> float:
        f_lo, f_hi, _, _ = self.window(y[0], y[1], y[3])
        return (y[3] - f_lo) / (f_hi - f_lo) if f_hi > f_lo else math.nan

    # ------------------------------------------------------------ admissibility
    def _margins(self, y):
        """``(name, margin)`` of every exact constraint at a state (FORMATS.md; positive =
        violated), each watched PoI in turn; cheap tests first, so a caller can stop early."""
        x, yy, z = y[0], y[1], y[2]
        yield "workspace", max(
            self.ws_min[0] - x, x - self.ws_max[0], self.ws_min[1] - yy, yy - self.ws_max[1], self.ws_min[2] - z, z - self.ws_max[2]
        )
        for pid, poi in zip(self.poi_ids, self.pois_xyz):
            fh, fv, front = fov_margins_scalar(poi, y, self.tan_h, self.tan_v)
            yield "fov_h", fh
            yield "fov_v", fv
            yield "front", front
            dx, dy = x - poi[0], yy - poi[1]
            r = math.hypot(dx, dy)
            if r > 0.0:
                yield "occlusion", r - self.radial[pid].radius(math.atan2(dy, dx))
        for cx, cy in self.disc_centres_xy:
            yield "standoff", self.standoff_m - math.hypot(x - cx, yy - cy)
        near = self.obstacle_features.nearest(x, yy)
        if near is not None:
            yield "collision", self.vehicle_radius_m - near.distance_m

    def violations(self, y, margin_m: float = 0.0) -> dict[str, float]:
        """Exact constraints at a state (FORMATS.md): ``{name: margin}`` of those violated
        (positive margins), checking each watched PoI; ``margin_m`` tightens every test."""
        out: dict[str, float] = {}
        for name, value in self._margins(y):
            if value > -margin_m and value > out.get(name, -math.inf):
                out[name] = value
        return out

    def admissible(self, y, margin_m: float = 0.0) -> bool:
        """Whether every exact constraint holds at a state with ``margin_m`` to spare."""
        return all(value <= -margin_m for _, value in self._margins(y))

    def planner_margins(self, y) -> dict[str, float]:
        """How far inside the planner's working set a state is (m; negative = outside)."""
        x, yy = y[0], y[1]
        hit = self.modulation_geometry.boundary(x, yy)
        if hit is None:
            inside = self.modulation_geometry.region.covers(shapely.Point(x, yy))
            occ = self.range_m if inside else -self.range_m
        else:
            occ = hit[0]
        disc = min(math.hypot(x - p[0], yy - p[1]) for p in self.disc_centres_xy) - self.disc_radius_m
        wall = min(
            x - self.ws_min[0], self.ws_max[0] - x, yy - self.ws_min[1], self.ws_max[1] - yy
        ) - self.wall_margin_m
        return {"occlusion_set": occ, "standoff_disc": disc, "walls": wall}

    def check_start(self, y, field: str = "start") -> None:
        """Raise :class:`PlanningError` unless the planner can start from ``y``."""
        self._check_state(field, y, goal=False)

    def check_goal(self, field: str = "goal") -> None:
        """Raise :class:`PlanningError` unless the segment's goal is one the planner reaches."""
        self._check_state(field, self.goal, goal=True)

    def _check_state(self, field: str, y, goal: bool) -> None:
        bad = self.violations(y)
        if bad:
            detail = ", ".join(f"{k} violated by {v:.3g}" for k, v in sorted(bad.items()))
            raise PlanningError(field, f"not admissible ({detail})")
        for name, value in self.planner_margins(y).items():
            if value <= 0.0:
                raise PlanningError(
                    field,
                    f"admissible but {-value:.3g} m outside the planner's working set ({name}: the "
                    f"planner keeps {self.margin_m:g} m beyond the vehicle radius and stand-off, "
                    f"and turns shadow edges {math.degrees(self.params.shadow_turn):g} deg outward)",
                )
        if goal:
            mu = float(self.params.mu)
            if not (mu <= self.xi_goal <= 1.0 - mu):
                raise PlanningError(
                    field,
                    f"yaw sits at {self.xi_goal:.3f} of the FoV window; the planner needs it in "
                    f"[{mu:g}, {1 - mu:g}] (barrier parameter mu)",
                )
            z_lo, z_hi, _, _ = vertical.height_band(
                y[0], y[1], y[3], self.pois_xyz, self.tan_v, self.ws_min[2], self.ws_max[2]
            )
            need = 2.0 * float(self.params.eps_z)
            if min(y[2] - z_lo, z_hi - y[2]) < need:
                raise PlanningError(
                    field,
                    f"height within {need:g} m of the vertical FoV band [{z_lo:.3f}, {z_hi:.3f}] m; "
                    f"the planner needs 2 eps_z",
                )

    # -------------------------------------------------------------- the field
    def velocity(self, y) -> tuple[float, float, float, float]:
        """The bounded input ``w = [vx, vy, vz, wyaw]`` at state ``y`` (scalar path)."""
        x, yy, z, psi = float(y[0]), float(y[1]), float(y[2]), float(y[3])
        k = float(self.params.gain)
        mu, chi = float(self.params.mu), float(self.params.chi)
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
            float(self.params.delta),
            float(self.params.eps_z),
            float(self.params.restore_rate),
        )
        b = self.bounds
        scale = max(1.0, abs(fx) / b[0], abs(fy) / b[1], abs(z_rate) / b[2], abs(yaw_rate) / b[3])
        return fx / scale, fy / scale, z_rate / scale, yaw_rate / scale

    def _modulated_planar(self, x: float, yy: float, fx: float, fy: float) -> tuple[float, float]:
        hit = self.modulation_geometry.boundary(x, yy)
        if hit is not None:
            fx, fy = modulation.modulate(fx, fy, hit[0], hit[1], hit[2], self.range_m, True)
        for px, py in self.disc_centres_xy:
            dx, dy = x - px, yy - py
            r = math.hypot(dx, dy)
            if 0.0 < r < self.disc_radius_m + self.range_m:
                e = (dx / r, dy / r)
                fx, fy = modulation.modulate(
                    fx, fy, r - self.disc_radius_m, (-e[0], -e[1]), e, self.range_m, True,
                    float(self.params.tie_break),
                )
        lo_x = self.ws_min[0] + self.wall_margin_m
        hi_x = self.ws_max[0] - self.wall_margin_m
        lo_y = self.ws_min[1] + self.wall_margin_m
        hi_y = self.ws_max[1] - self.wall_margin_m
        for d, n in ((x - lo_x, (-1.0, 0.0)), (hi_x - x, (1.0, 0.0)), (yy - lo_y, (0.0, -1.0)), (hi_y - yy, (0.0, 1.0))):
            if d < self.range_m:
                fx, fy = modulation.modulate(fx, fy, d, n, (-n[0], -n[1]), self.range_m, False)
        return fx, fy

    def velocity_batch(self, Y: np.ndarray) -> np.ndarray:
        """:meth:`velocity` over states ``(N, 4)``, vectorised; returns ``(N, 4)``."""
        Y = np.asarray(Y, dtype=float).reshape(-1, 4)
        k = float(self.params.gain)
        mu, chi = float(self.params.mu), float(self.params.chi)
        xg, yg, zg, _ = self.goal
        f_lo, f_hi, g_lo, g_hi = horizontal.yaw_window_batch(Y, self._pois_xy_np, self.half_fov_h)
        if self.vertical_pairs:
            f_lo, f_hi, g_lo, g_hi = horizontal.joint_window_batch(Y, f_lo, f_hi, g_lo, g_hi, self.vertical_pairs)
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

        z_lo, z_hi, gz_lo, gz_hi = vertical.height_band_batch(
            Y, self._pois_xyz_np, self.tan_v, self.ws_min[2], self.ws_max[2]
        )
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
        b = self.bounds
        scale = np.maximum.reduce([np.ones_like(fx), np.abs(fx) / b[0], np.abs(fy) / b[1], np.abs(z_rate) / b[2], np.abs(yaw_rate) / b[3]])
        scale = np.where(ok, scale, np.inf)
        return np.stack([fx / scale, fy / scale, z_rate / scale, yaw_rate / scale], axis=-1)

    def _modulated_planar_batch(self, P: np.ndarray, f: np.ndarray) -> np.ndarray:
        dist, n_out, e, found = self.modulation_geometry.boundary_batch(P)
        f = modulation.modulate_batch(f, np.where(found, dist, self.range_m), n_out, e, self.range_m, True)
        for px, py in self.disc_centres_xy:
            rel = P - np.array([px, py])
            r = np.linalg.norm(rel, axis=-1)
            e = rel / np.where(r > 0.0, r, 1.0)[:, None]
            d = np.where((r > 0.0) & (r < self.disc_radius_m + self.range_m), r - self.disc_radius_m, self.range_m)
            f = modulation.modulate_batch(f, d, -e, e, self.range_m, True, float(self.params.tie_break))
        m = self.wall_margin_m
        walls = (
            (P[:, 0] - (self.ws_min[0] + m), (-1.0, 0.0)),
            ((self.ws_max[0] - m) - P[:, 0], (1.0, 0.0)),
            (P[:, 1] - (self.ws_min[1] + m), (0.0, -1.0)),
            ((self.ws_max[1] - m) - P[:, 1], (0.0, 1.0)),
        )
        for d, n in walls:
            n_arr = np.broadcast_to(np.array(n), f.shape)
            f = modulation.modulate_batch(f, d, n_arr, -n_arr, self.range_m, False)
        return f

    def xi(self, y) -> float:
        """Where the yaw sits in the current FoV window (0 and 1 are its edges)."""
        return self._xi_at(y)


class CvfController:
    """The CVF as a controller for :func:`visplan.simulate.simulate`, with the discrete guard.

    The guard halves an input (never the step ``dt``) whose step would leave the exact admissible
    set (with a tolerance of ``1e-7`` m) or jump across the yaw barrier's pole at ``chi`` (below
    which eq. (10) is zero again); after ``max_halvings`` it holds still, which is admissible.
    """

    def __init__(self, planner: Planner, dt_s: float, max_halvings: int = 12):
        self.planner = planner
        self.dt_s = float(dt_s)
        self.max_halvings = max_halvings
        self.guard_interventions = 0

    def velocity(self, t_s: float, y) -> np.ndarray:
        w = self.planner.velocity(y)
        return np.array(self.guard(y, w))

    def guard(self, y, w) -> tuple[float, float, float, float]:
        """The largest ``w / 2^j`` whose step keeps the state admissible."""
        planner = self.planner
        chi = float(planner.params.chi)
        xi_now = None
        for j in range(self.max_halvings + 1):
            s = self.dt_s / (2**j)
            y_next = (
                y[0] + w[0] * s,
                y[1] + w[1] * s,
                y[2] + w[2] * s,
                horizontal.wrap_angle(y[3] + w[3] * s),
            )
            if planner.admissible(y_next, margin_m=1e-7):
                xi_next = planner.xi(y_next)
                crosses = False
                if not chi < xi_next < 1.0 - chi:
                    # Only a step that ends beyond a pole can have jumped across it.
                    xi_now = planner.xi(y) if xi_now is None else xi_now
                    crosses = (xi_now > chi >= xi_next) or (xi_now < 1.0 - chi <= xi_next)
                if not crosses:
                    if j:
                        self.guard_interventions += 1
                    return tuple(v / (2**j) for v in w)
        self.guard_interventions += 1
        return 0.0, 0.0, 0.0, 0.0
