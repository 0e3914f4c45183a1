"""Synthetic onboard camera image: the workspace box, the obstacle prisms and AprilTag PoIs.

The image is what the forward camera of :mod:`visplan.camera` sees from a state
``y = [x, y, z, yaw]`` (m, m, m, rad): greyscale, at the scenario's resolution and
intrinsics, drawn with OpenCV polygon fills.

Hidden surfaces are resolved exactly, without a per-pixel depth search:

* every obstacle is cut into convex pieces once; per frame the pieces are clipped at the
  near plane and mapped to ``(s, w) = (xc / zc, -1 / zc)``. That map is projective, so the
  pieces stay convex, and it turns the camera's rays (one per image column, since the
  camera only yaws) into parallel lines along ``w`` with ``w`` growing with distance;
* for disjoint convex sets under a parallel sweep the "hides" relation has no cycle, so a
  topological sort of the pairwise relations (compared on a shared ray) is a correct
  back-to-front order for any layout: long, touching or non-convex obstacles alike. Prisms
  stand on the floor, so the order along a ray's floor-plan projection is the 3-D order;
* the faces are filled in that order into the grey image and into a face-id buffer; the
  id buffer, with each face's plane as an affine inverse-depth ``1/zc = A u + B v + C``,
  gives the tags their per-pixel occlusion test (a tag may poke into a prism or a wall).

Each PoI is an AprilTag 36h11 marker (``cv2.aruco``) with a one-cell white quiet zone,
``tag_size`` the side of its black square, centred on the PoI in a vertical plane: the one
perpendicular to the horizontal line of sight, or, for a PoI on a wall, the wall's
(:func:`visplan.tags.tag_mounts`). Lens distortion (plumb bob) is added
by rendering a wider undistorted canvas and remapping it, so straight edges bend as a real
lens bends them. :func:`visplan.crosscheck.crosscheck` compares what ``cv2.aruco.ArucoDetector``
finds in these images with what the geometry predicts.
"""

from __future__ import annotations

import functools
import heapq
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
import shapely

from visplan.camera import Pinhole, R_world_cam
from visplan.errors import VisplanError, echo
from visplan.geometry import convex_partition
from visplan.scenario import MAX_WORKSPACE_SIDE_M, Scenario, validate_scenario
from visplan.tags import printed_side_m, tag_image, tag_mounts

_SHIFT = 4
"""Fractional bits of the vertex coordinates given to OpenCV's polygon fills."""
_GRID_M = 1e-6
"""Precision grid of the obstacle overlay [m]."""
_SLIVER_M = 1e-5
"""Regions and pieces thinner than this (area over half the perimeter) are dropped [m]: they
cover no pixel, but a fill rounds even a zero-width wall to a one-pixel line."""
_LIGHT = (-0.4504, -0.3003, 0.8408)
"""Unit direction towards the light in the world frame, for Lambert shading."""


@dataclass(frozen=True)
class Frame:
    """One rendered view.

    ``image``: ``(H, W)`` uint8 grey. ``surface``: ``(H, W)`` int32, what each pixel shows:
    ``-1`` the workspace box (floor, walls, ceiling), ``i >= 0`` obstacle ``i`` (index into
    ``scn.obstacles``), ``-2 - k`` the tag of ``scn.pois[k]``. ``depth``: ``(H, W)`` float,
    the camera-frame ``zc`` [m] of the surface each pixel shows (``inf`` for none).
    """

    image: np.ndarray
    surface: np.ndarray
    depth: np.ndarray


@dataclass(frozen=True)
class _Pieces:
    """Convex pieces of all obstacles, padded to ``M`` vertices by repeating the first one.

    Edge ``k`` of a piece runs from vertex ``k`` to vertex ``k + 1`` (cyclically over all
    ``M``), so the closing edge keeps its index and the padding adds zero-length edges.
    """

    xy: np.ndarray
    """``(P, M, 2)`` counter-clockwise floor-plan vertices [m]."""
    count: np.ndarray
    """``(P,)`` number of real vertices."""
    boundary: np.ndarray
    """``(P, M)`` whether edge ``k`` lies on the obstacle's outline (cuts between pieces don't)."""
    wall_grey: np.ndarray
    """``(P, M)`` Lambert grey of the wall over edge ``k``."""
    top: np.ndarray
    """``(P,)`` height of the prism's top [m]."""
    top_grey: np.ndarray
    """``(P,)`` grey of the top face."""
    obstacle: np.ndarray
    """``(P,)`` index of the obstacle in the scenario."""


def _ccw_ring(polygon: shapely.Polygon) -> np.ndarray:
    """Vertices ``(n, 2)`` of a polygon's outline, counter-clockwise, without repeats."""
    ring = np.asarray(shapely.orient_polygons(polygon).exterior.coords)[:-1]
    keep = np.linalg.norm(ring - np.roll(ring, 1, axis=0), axis=1) > 1e-12
    return ring[keep]


def _grey(normal_world: np.ndarray, base: float) -> np.ndarray:
    """Lambert grey of faces with unit normals ``(..., 3)``: ambient plus diffuse."""
    diffuse = np.clip(normal_world @ np.asarray(_LIGHT), 0.0, 1.0)
    return np.clip(base * (0.45 + 0.55 * diffuse), 0, 255)


def _polygons(geometry) -> list[shapely.Polygon]:
    """The polygons in a shapely result, without slivers, lines and points."""
    return [
        g
        for g in shapely.get_parts(geometry)
        if g.geom_type == "Polygon" and g.area > 0.5 * _SLIVER_M * g.length
    ]


def _solid_regions(scn) -> list[tuple[shapely.Polygon, float, int]]:
    """Floor-plan regions with disjoint interiors, each under one flat top ``(region, top, obstacle)``.

    Overlapping obstacles form one solid whose top is, at each point, the highest of those
    covering it; the region is labelled with that obstacle (the lower index on a tie).
    Obstacles are cut to the workspace box.
    """
    ws = scn.workspace
    room = shapely.box(*ws.min_xy, *ws.max_xy)
    regions: list[tuple[shapely.Polygon, float, int]] = []
    for index, obstacle in enumerate(scn.obstacles):
        # What lies beyond the walls or above the ceiling is never seen from inside.
        top = min(obstacle.top(ws), ws.ceiling)
        # On a micrometre grid, so that cut lines meet in shared vertices, not in
        # near-duplicates 1e-16 m apart that triangulate into slivers.
        rest = shapely.intersection(shapely.Polygon(obstacle.polygon), room, grid_size=_GRID_M)
        split = []
        for shape, shape_top, label in regions:
            common = shapely.intersection(shape, rest, grid_size=_GRID_M)
            if common.area <= 1e-12:
                split.append((shape, shape_top, label))
                continue
            higher = (shape_top, label) if shape_top >= top else (top, index)
            split += [
                (part, shape_top, label)
                for part in _polygons(shapely.difference(shape, rest, grid_size=_GRID_M))
            ]
            split += [(part, *higher) for part in _polygons(common)]
            rest = shapely.MultiPolygon(_polygons(shapely.difference(rest, shape, grid_size=_GRID_M)))
        regions = split + [(part, top, index) for part in _polygons(rest)]
    return regions


def _edge_key(a, b) -> frozenset:
    return frozenset((tuple(np.round(a, 8)), tuple(np.round(b, 8))))


def _build_pieces(scn) -> _Pieces:
    rings, boundaries, tops, owners = [], [], [], []
    for region, top, label in _solid_regions(scn):
        outline_edges = set()
        for ring in (region.exterior, *region.interiors):
            coords = np.asarray(ring.coords)
            outline_edges.update(_edge_key(a, b) for a, b in zip(coords[:-1], coords[1:]))
        for piece in convex_partition(region):
            ring = _ccw_ring(piece)
            rings.append(ring)
            boundaries.append(
                [_edge_key(a, b) in outline_edges for a, b in zip(ring, np.roll(ring, -1, axis=0))]
            )
            tops.append(top)
            owners.append(label)
    # One more vertex than the largest piece: clipping a convex polygon by a plane adds one.
    width = max((len(r) for r in rings), default=3) + 1
    n = len(rings)
    xy = np.zeros((n, width, 2))
    boundary = np.zeros((n, width), dtype=bool)
    for p, (ring, flags) in enumerate(zip(rings, boundaries)):
        xy[p, : len(ring)] = ring
        xy[p, len(ring) :] = ring[0]
        boundary[p, : len(ring)] = flags
    edge = np.roll(xy, -1, axis=1) - xy
    length = np.linalg.norm(edge, axis=2, keepdims=True)
    outward = np.concatenate(
        [edge[..., 1:2], -edge[..., 0:1], np.zeros_like(length)], axis=2
    ) / np.maximum(length, 1e-12)
    return _Pieces(
        xy=xy,
        count=np.array([len(r) for r in rings], dtype=int),
        boundary=boundary,
        wall_grey=_grey(outward, 205.0),
        top=np.array(tops, dtype=float),
        top_grey=np.full(n, float(_grey(np.array([0.0, 0.0, 1.0]), 225.0))),
        obstacle=np.array(owners, dtype=int),
    )


def _clip_front(xc: np.ndarray, zc: np.ndarray, boundary: np.ndarray, near_m: float):
    """Sutherland-Hodgman cut of one convex polygon to ``zc >= near_m``.

    Returns the kept vertices and, per output edge, whether it is part of the outline
    (the new edge along the near plane is not).
    """
    out_x, out_z, out_b = [], [], []
    n = len(xc)
    for k in range(n):
        j = (k + 1) % n
        inside_k = zc[k] >= near_m
        inside_j = zc[j] >= near_m
        if inside_k:
            out_x.append(xc[k])
            out_z.append(zc[k])
            out_b.append(boundary[k])
        if inside_k != inside_j:
            t = (near_m - zc[k]) / (zc[j] - zc[k])
            out_x.append(xc[k] + t * (xc[j] - xc[k]))
            out_z.append(near_m)
            out_b.append(bool(boundary[k]) and not inside_k)
    return np.array(out_x), np.array(out_z), np.array(out_b, dtype=bool)


def _clip_segments(xc: np.ndarray, zc: np.ndarray, near_m: float):
    """Cut floor-plan segments ``(N, 2)`` (their two ends in ``(xc, zc)``) to ``zc >= near_m``.

    Returns the cut ends and a ``(N,)`` mask of the segments with anything in front.
    """
    keep = (zc >= near_m).any(axis=1)
    if (zc >= near_m).all():
        return xc, zc, keep
    xc = np.array(xc, dtype=float)
    zc = np.array(zc, dtype=float)
    for a, b in ((0, 1), (1, 0)):
        behind = keep & (zc[:, a] < near_m)
        t = (near_m - zc[behind, a]) / (zc[behind, b] - zc[behind, a])
        xc[behind, a] += t * (xc[behind, b] - xc[behind, a])
        zc[behind, a] = near_m
    return xc, zc, keep


def _lower_envelope(s0, w0, s1, w1, s_star):
    """Smallest ``w`` of the edges ``(s0, w0)-(s1, w1)`` ``(..., E)`` crossing ``s_star`` ``(..., S)``.

    Returns ``(..., S)``; ``inf`` where no edge crosses. Edges with ``s0 == s1`` lie along
    a ray and never bound the envelope alone, so they are skipped.
    """
    s0, w0, s1, w1 = (a[..., None, :] for a in (s0, w0, s1, w1))
    s_star = s_star[..., None]
    ds = s1 - s0
    lo = np.minimum(s0, s1)
    hi = np.maximum(s0, s1)
    crosses = (s_star >= lo) & (s_star <= hi) & (np.abs(ds) > 1e-15)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = w0 + (s_star - s0) * (w1 - w0) / ds
    return np.where(crosses, w, np.inf).min(axis=-1)


def _back_to_front(s: np.ndarray, w: np.ndarray, s_view: tuple[float, float]) -> list[int]:
    """A drawing order (far to near) of convex pieces given in ``(s, w)`` ``(k, E)``.

    Two pieces are related where their ``s`` ranges overlap inside the view; the one with
    the smaller ``w`` on a shared ray is in front. The relation is acyclic for disjoint
    convex pieces; ties at touching pieces could still make a cycle numerically, and then
    the farthest remaining piece is drawn next.
    """
    k = s.shape[0]
    if k <= 1:
        return list(range(k))
    s_lo = np.maximum(s.min(axis=1), s_view[0])
    s_hi = np.minimum(s.max(axis=1), s_view[1])
    i, j = np.triu_indices(k, 1)
    lo = np.maximum(s_lo[i], s_lo[j])
    hi = np.minimum(s_hi[i], s_hi[j])
    related = hi - lo > 1e-12
    i, j, lo, hi = i[related], j[related], lo[related], hi[related]
    far_first = np.argsort(-w.min(axis=1), kind="stable")
    if len(i) == 0:
        return far_first.tolist()
    # Three rays per pair: the entry depths differ on all but a measure-zero set, and the
    # ray with the largest gap is the one least disturbed by rounding.
    s_star = lo[:, None] + (hi - lo)[:, None] * np.array([0.25, 0.5, 0.75])
    s1 = np.roll(s, -1, axis=1)
    w1 = np.roll(w, -1, axis=1)
    w_i = _lower_envelope(s[i], w[i], s1[i], w1[i], s_star)
    w_j = _lower_envelope(s[j], w[j], s1[j], w1[j], s_star)
    gap = np.where(np.isfinite(w_i) & np.isfinite(w_j), w_j - w_i, 0.0)
    best = gap[np.arange(len(i)), np.abs(gap).argmax(axis=1)]
    front = np.where(best > 0, i, j)
    back = np.where(best > 0, j, i)
    decided = best != 0
    front, back = front[decided], back[decided]
    # Kahn's algorithm on "back is drawn before front".
    blockers = np.bincount(front, minlength=k)
    successors: list[list[int]] = [[] for _ in range(k)]
    for b, f in zip(back.tolist(), front.tolist()):
        successors[b].append(f)
    rank = np.empty(k, dtype=int)
    rank[far_first] = np.arange(k)
    ready = [(int(rank[p]), int(p)) for p in np.flatnonzero(blockers == 0)]
    heapq.heapify(ready)
    blockers = blockers.tolist()
    done = [False] * k
    order: list[int] = []
    while len(order) < k:
        if not ready:
            p = next(int(q) for q in far_first if not done[q])
            ready.append((int(rank[p]), p))
        _, p = heapq.heappop(ready)
        if done[p]:
            continue
        done[p] = True
        order.append(p)
        for f in successors[p]:
            blockers[f] -= 1
            if blockers[f] == 0 and not done[f]:
                heapq.heappush(ready, (int(rank[f]), f))
    return order

@functools.lru_cache(maxsize=8)
def _pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pixel's column and row, ``(height, width)`` floats each, read-only: shared by the
    renderers of one canvas size (the playground builds one for every edit of a scene)."""
    v, u = np.mgrid[0:height, 0:width]
    u, v = u.astype(np.float64), v.astype(np.float64)
    u.setflags(write=False)
    v.setflags(write=False)
    return u, v


class Renderer:
    """The camera view of one scenario; build once, then :meth:`render` many states.

    ``distortion``: plumb-bob ``(k1, k2, p1, p2, k3)`` or ``None`` for an ideal pinhole
    (:data:`visplan.camera.AI_DECK_DISTORTION` looks like the real camera). ``near_m``: the near plane [m],
    below the vehicle radius so that no admissible state ever cuts an obstacle with it.
    ``max_cell_px``: resolution of the largest marker image [px a cell]; closer tags are
    magnified from it.
    """

    def __init__(
        self, scn: Scenario, *, distortion: tuple[float, float, float, float, float] | None = None,
        near_m: float = 0.02, max_cell_px: int = 32,
    ) -> None:
        self.pinhole = Pinhole.from_camera(scn.camera, distortion or (0.0,) * 5)
        self.near_m = float(near_m)
        self._pieces = _build_pieces(scn)
        self._ws_min = np.asarray(scn.workspace.min, dtype=float)
        self._ws_max = np.asarray(scn.workspace.max, dtype=float)
        self._setup_canvas()
        self._tag_levels = [
            self._tag_pyramid(poi.tag_id, max_cell_px) for poi in scn.pois
        ]
        self._mount_xy = tag_mounts(scn)
        # A wall tag is drawn a millimetre proud of its wall (the card's thickness), so that
        # the per-pixel depth test does not fight over a PoI placed exactly on the face.
        proud = np.nan_to_num(np.concatenate([self._mount_xy, np.zeros((len(scn.pois), 1))], axis=1))
        self._p_world_poi = np.array([poi.position for poi in scn.pois], dtype=float).reshape(-1, 3) + 1e-3 * proud
        self._tag_full_m = np.array([printed_side_m(poi.tag_size) for poi in scn.pois])
        x0, y0 = self._ws_min[:2]
        x1, y1 = self._ws_max[:2]
        self._floor_xy = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        inward = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
        self._box_wall_grey = _grey(inward, 190.0)
        self._grid = self._floor_grid()

    # ---------------------------------------------------------------- set-up

    def _setup_canvas(self) -> None:
        """Size and principal point of the undistorted canvas that covers the distorted image."""
        ph = self.pinhole
        self._fx, self._fy = ph.fx, ph.fy
        if not any(ph.distortion):
            self._canvas_size = (ph.width, ph.height)
            self._cx, self._cy = ph.cx, ph.cy
            self._remap = None
        else:
            u, v = np.meshgrid(np.arange(ph.width, dtype=np.float64), np.arange(ph.height, dtype=np.float64))
            distorted = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
            undistorted = cv2.undistortPoints(
                distorted, ph.K, np.array(ph.distortion), R=np.eye(3), P=ph.K,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
            ).reshape(ph.height, ph.width, 2)
            self._check_canvas(undistorted)
            lo = np.floor(undistorted.reshape(-1, 2).min(axis=0)) - 2
            hi = np.ceil(undistorted.reshape(-1, 2).max(axis=0)) + 2
            self._canvas_size = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
            self._cx, self._cy = ph.cx - lo[0], ph.cy - lo[1]
            self._remap = (
                (undistorted[..., 0] - lo[0]).astype(np.float32),
                (undistorted[..., 1] - lo[1]).astype(np.float32),
            )
        width, height = self._canvas_size
        self._s_view = ((-0.5 - self._cx) / self._fx, (width - 0.5 - self._cx) / self._fx)
        self._pixel_u, self._pixel_v = _pixel_grid(width, height)

    def _check_canvas(self, undistorted: np.ndarray) -> None:
        """A lens model the canvas can undo: every pixel's ray found, within a canvas of at most
        :data:`MAX_CANVAS_SCALE` times the image's sides (a wild model would ask for gigabytes)."""
        ph = self.pinhole
        span = np.ptp(undistorted.reshape(-1, 2), axis=0) if np.isfinite(undistorted).all() else None
        if span is None or span[0] > MAX_CANVAS_SCALE * ph.width or span[1] > MAX_CANVAS_SCALE * ph.height:
            raise VisplanError(
                f"{echo(tuple(ph.distortion))} cannot be undone over the image: it maps its pixels "
                f"{'nowhere' if span is None else f'over {span[0]:.3g} x {span[1]:.3g} px'}; at most "
                f"{MAX_CANVAS_SCALE:g} times the image's sides (docs/limits.md)", "distortion")

    @staticmethod
    def _tag_pyramid(tag_id: int, max_cell_px: int) -> list[np.ndarray]:
        """Marker images at 1, 2, 4, ... px a cell: each frame samples the level just above
        its on-screen size, so a small tag is not point-sampled from a large image."""
        levels = []
        cell = 1
        while cell <= max_cell_px:
            levels.append(tag_image(tag_id, cell))
            cell *= 2
        return levels

    def _floor_grid(self) -> np.ndarray:
        """Floor lines every metre, ``(L, 2, 2)`` floor-plan segments [m]."""
        lo, hi = self._ws_min[:2], self._ws_max[:2]
        xs = np.arange(math.ceil(lo[0]), math.floor(hi[0]) + 1, dtype=float)
        ys = np.arange(math.ceil(lo[1]), math.floor(hi[1]) + 1, dtype=float)
        along_y = np.stack(
            [np.stack([xs, np.full_like(xs, lo[1])], 1), np.stack([xs, np.full_like(xs, hi[1])], 1)], 1
        )
        along_x = np.stack(
            [np.stack([np.full_like(ys, lo[0]), ys], 1), np.stack([np.full_like(ys, hi[0]), ys], 1)], 1
        )
        return np.concatenate([along_y, along_x]).reshape(-1, 2, 2)

    # ---------------------------------------------------------------- per frame

    def render(self, y, *, blur: float = 0.0, noise: float = 0.0, rng=None) -> np.ndarray:
        """Grey image ``(H, W)`` uint8 from state ``y = [x, y, z, yaw]``.

        ``blur``: Gaussian sigma [px]; ``noise``: sigma of additive Gaussian noise [grey
        levels], drawn from ``rng`` (a ``numpy.random.Generator``, a fresh one if ``None``).
        """
        grey, _, _ = self._draw(np.asarray(y, dtype=float), every_id=False)
        return self._finish(grey, blur, noise, rng)

    def render_frame(self, y, *, blur: float = 0.0, noise: float = 0.0, rng=None) -> Frame:
        """The image and what each of its pixels shows (see :class:`Frame`)."""
        grey, ids, faces = self._draw(np.asarray(y, dtype=float), every_id=True)
        image = self._finish(grey, blur, noise, rng)
        surface = faces.labels[ids]
        coef = faces.coef[ids]
        with np.errstate(divide="ignore"):
            depth = 1.0 / (coef[..., 0] * self._pixel_u + coef[..., 1] * self._pixel_v + coef[..., 2])
        if self._remap is not None:
            surface = cv2.remap(surface.astype(np.float32), *self._remap, cv2.INTER_NEAREST)
            depth = cv2.remap(depth.astype(np.float32), *self._remap, cv2.INTER_NEAREST)
        return Frame(image=image, surface=surface.astype(np.int32), depth=depth)

    def _finish(self, grey: np.ndarray, blur: float, noise: float, rng) -> np.ndarray:
        if self._remap is not None:
            grey = cv2.remap(grey, *self._remap, cv2.INTER_LINEAR)
        if blur > 0.0:
            grey = cv2.GaussianBlur(grey, (0, 0), blur)
        if noise > 0.0:
            rng = np.random.default_rng() if rng is None else rng
            noisy = grey.astype(np.float32) + rng.normal(0.0, noise, grey.shape).astype(np.float32)
            grey = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return grey

    def _draw(self, y: np.ndarray, every_id: bool):
        """Canvas grey image, face-id buffer and the faces behind the ids.

        Ids are written only where a tag may need them (faces whose bounding box meets a
        tag's), unless ``every_id``: the fills into the id buffer are half the cost.
        """
        view = _View.of(y)
        width, height = self._canvas_size
        grey = np.zeros((height, width), dtype=np.uint8)
        ids = np.zeros((height, width), dtype=np.uint16)
        tags = self._tag_quads(view)
        rois = np.array([t[2] for t in tags], dtype=float).reshape(-1, 4)
        box = self._box_faces(view)
        solid = self._obstacle_faces(view)
        if isinstance(solid, int):
            grey[:] = 30
            return grey, ids, _FaceTable(np.zeros((1, 3)), np.array([solid], dtype=np.int32))
        faces = _FaceBatch.concat([box, solid])
        need_id = every_id | _boxes_meet(faces.bbox, rois)
        n_box = len(box.grey)
        for f in range(n_box):
            cv2.fillConvexPoly(grey, faces.points[f], faces.grey[f], cv2.LINE_8, _SHIFT)
            if need_id[f]:
                cv2.fillConvexPoly(ids, faces.points[f], f + 1, cv2.LINE_8, _SHIFT)
        self._draw_grid(view, grey)
        for f in range(n_box, len(faces.grey)):
            cv2.fillConvexPoly(grey, faces.points[f], faces.grey[f], cv2.LINE_8, _SHIFT)
            if need_id[f]:
                cv2.fillConvexPoly(ids, faces.points[f], f + 1, cv2.LINE_8, _SHIFT)
        table = _FaceTable(
            np.concatenate([np.zeros((1, 3)), faces.coef]),
            np.concatenate([[-1], faces.label]).astype(np.int32),
        )
        for k, quad, roi, coef, frame in tags:
            table = self._draw_tag(grey, ids, table, k, quad, roi, coef, frame)
        return grey, ids, table

    def _box_faces(self, view: _View) -> _FaceBatch:
        """Floor, ceiling and the walls of the workspace that face the camera from inside."""
        xc, zc = view.to_cam2d(self._floor_xy)
        x_f, z_f, _ = _clip_front(xc, zc, np.ones(4, dtype=bool), self.near_m)
        batches = []
        if len(x_f) >= 3:
            for height, grey_level in ((self._ws_min[2], 120), (self._ws_max[2], 175)):
                y_c = view.p_world_cam[2] - height
                if abs(y_c) > 1e-9:
                    u = self._fx * x_f / z_f + self._cx
                    v = self._fy * y_c / z_f + self._cy
                    batches.append(_FaceBatch.horizontal(
                        self, u[None], v[None], np.array([y_c]), np.array([grey_level]), np.array([-1])
                    ))
        ends = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
        inward = xc[ends[:, 0]] * zc[ends[:, 1]] - zc[ends[:, 0]] * xc[ends[:, 1]] > 0.0
        x_w, z_w, keep = _clip_segments(xc[ends], zc[ends], self.near_m)
        keep &= inward
        if keep.any():
            batches.append(_FaceBatch.walls(
                self, view, x_w[keep], z_w[keep], self._ws_max[2], self._ws_min[2],
                self._box_wall_grey[keep], np.full(keep.sum(), -1),
            ))
        return _FaceBatch.concat(batches)

    def _draw_grid(self, view: _View, grey: np.ndarray) -> None:
        """Darker floor lines, into the grey image only (the floor's id stays under them)."""
        if len(self._grid) == 0:
            return
        xc, zc = view.to_cam2d(self._grid.reshape(-1, 2))
        xc, zc, keep = _clip_segments(xc.reshape(-1, 2), zc.reshape(-1, 2), self.near_m)
        u = self._fx * xc[keep] / zc[keep] + self._cx
        v = self._fy * (view.p_world_cam[2] - self._ws_min[2]) / zc[keep] + self._cy
        # Ends a hair in front of the near plane land far outside the image; OpenCV clips
        # lines itself but wants fixed-point coordinates within int32.
        pts = np.clip(np.rint(np.stack([u, v], axis=-1) * (1 << _SHIFT)), -(1 << 28), 1 << 28)
        cv2.polylines(grey, list(pts.astype(np.int32)), False, 95, 1, cv2.LINE_8, _SHIFT)

    def _obstacle_faces(self, view: _View) -> _FaceBatch | int:
        """Front walls and visible tops of the prisms, back to front; or the index of the
        obstacle the camera is inside (the view is then that obstacle's inside)."""
        pc = self._pieces
        if len(pc.count) == 0:
            return _FaceBatch.concat([])
        cam = view.p_world_cam
        xc, zc = view.to_cam2d(pc.xy.reshape(-1, 2))
        xc = xc.reshape(pc.xy.shape[:2])
        zc = zc.reshape(pc.xy.shape[:2])
        # The camera sits at the origin of (xc, zc): inside a piece iff left of every CCW
        # edge (the padding's zero-length edges pass the test).
        x_next = np.roll(xc, -1, axis=1)
        z_next = np.roll(zc, -1, axis=1)
        turn = xc * z_next - zc * x_next
        inside = np.all(turn >= 0.0, axis=1) & (cam[2] <= pc.top)
        if inside.any():
            return int(pc.obstacle[np.flatnonzero(inside)[0]])
        near = self.near_m
        front = zc >= near
        any_front = front.any(axis=1)
        boundary = pc.boundary
        straddle = np.flatnonzero(any_front & ~front.all(axis=1))
        if len(straddle):
            boundary = boundary.copy()
            for p in straddle:
                n = pc.count[p]
                x_c, z_c, b_c = _clip_front(xc[p, :n], zc[p, :n], pc.boundary[p, :n], near)
                m = len(x_c)
                xc[p, :m], zc[p, :m], boundary[p, :m] = x_c, z_c, b_c
                xc[p, m:], zc[p, m:], boundary[p, m:] = x_c[0], z_c[0], False
            x_next = np.roll(xc, -1, axis=1)
            z_next = np.roll(zc, -1, axis=1)
            turn = xc * z_next - zc * x_next
        keep = np.flatnonzero(any_front)
        s = xc[keep] / zc[keep]
        in_view = (s.max(axis=1) >= self._s_view[0]) & (s.min(axis=1) <= self._s_view[1])
        keep, s = keep[in_view], s[in_view]
        if len(keep) == 0:
            return _FaceBatch.concat([])
        keep = keep[_back_to_front(s, -1.0 / zc[keep], self._s_view)]
        # A wall faces the camera when the origin lies outside its CCW edge's line.
        facing = boundary[keep] & (turn[keep] < 0.0)
        piece, edge = np.nonzero(facing)
        walls = _FaceBatch.walls(
            self, view,
            np.stack([xc[keep][piece, edge], x_next[keep][piece, edge]], axis=1),
            np.stack([zc[keep][piece, edge], z_next[keep][piece, edge]], axis=1),
            pc.top[keep][piece], self._ws_min[2],
            pc.wall_grey[keep][piece, edge], pc.obstacle[keep][piece],
        )
        below = np.flatnonzero(cam[2] > pc.top[keep])
        y_c = cam[2] - pc.top[keep][below]
        tops = _FaceBatch.horizontal(
            self, self._fx * xc[keep][below] / zc[keep][below] + self._cx,
            self._fy * y_c[:, None] / zc[keep][below] + self._cy,
            y_c, pc.top_grey[keep][below], pc.obstacle[keep][below],
        )
        # Draw piece by piece, walls before the top: both come from the same convex piece,
        # so within it nothing overlaps but the order keeps the seams consistent.
        rank = np.concatenate([piece, below])
        return _FaceBatch.concat([walls, tops]).take(np.argsort(rank, kind="stable"))

    def _tag_quads(self, view: _View) -> list:
        """Per PoI in view, far to near: the projected quiet-zone square cut at the near
        plane, its pixel box, its inverse-depth plane and its camera-frame frame
        ``(top-left corner, unit right, on-screen size estimate)``."""
        if len(self._p_world_poi) == 0:
            return []
        cam = view.p_world_cam
        sight = self._p_world_poi[:, :2] - cam[:2]
        distance = np.linalg.norm(sight, axis=1)
        mounted = np.isfinite(self._mount_xy[:, 0])
        # A wall tag is seen from the front only; a free one turns to the camera.
        seen = np.where(mounted, np.einsum("ij,ij->i", sight, np.nan_to_num(self._mount_xy)) < 0.0,
                        distance > 1e-9)
        free_sight = sight / np.maximum(distance, 1e-12)[:, None]
        sight = np.where(mounted[:, None], -np.nan_to_num(self._mount_xy), free_sight)
        index = np.flatnonzero(seen)
        sight = sight[index]
        # Camera frame: the tag's normal is the horizontal line of sight, its down is the
        # camera's y, its right is horizontal and perpendicular to the sight.
        normal = np.stack([view.sin * sight[:, 0] - view.cos * sight[:, 1], np.zeros(len(sight)),
                           view.cos * sight[:, 0] + view.sin * sight[:, 1]], axis=1)
        right = np.stack([normal[:, 2], np.zeros(len(sight)), -normal[:, 0]], axis=1)
        centre = (self._p_world_poi[index] - cam) @ view.R_world_cam
        half = 0.5 * self._tag_full_m[index]
        top_left = centre - half[:, None] * (right + [0.0, 1.0, 0.0])
        top_right = top_left + 2.0 * half[:, None] * right
        x_c, z_c, keep = _clip_segments(
            np.stack([top_left[:, 0], top_right[:, 0]], axis=1),
            np.stack([top_left[:, 2], top_right[:, 2]], axis=1), self.near_m,
        )
        u = self._fx * x_c / z_c + self._cx
        v_top = self._fy * top_left[:, 1:2] / z_c + self._cy
        v_bot = self._fy * (top_left[:, 1:2] + 2.0 * half[:, None]) / z_c + self._cy
        quads = np.stack([np.stack([u[:, 0], u[:, 1], u[:, 1], u[:, 0]], axis=1),
                          np.stack([v_top[:, 0], v_top[:, 1], v_bot[:, 1], v_bot[:, 0]], axis=1)], axis=2)
        lo = np.maximum(np.floor(quads.min(axis=1)), 0).astype(int)
        width, height = self._canvas_size
        hi = np.minimum(np.ceil(quads.max(axis=1)), [width - 1, height - 1]).astype(int)
        keep &= (hi >= lo).all(axis=1)
        d = np.einsum("ij,ij->i", normal, centre)
        coef = np.stack([normal[:, 0] / (self._fx * d), np.zeros_like(d),
                         (normal[:, 2] - normal[:, 0] * self._cx / self._fx) / d], axis=1)
        size_px = self._fx * 2.0 * half / np.maximum(np.minimum(top_left[:, 2], top_right[:, 2]), self.near_m)
        out = []
        for j in np.argsort(-distance[index]):
            if keep[j]:
                out.append((int(index[j]), quads[j], (*lo[j], *hi[j]), coef[j],
                            (top_left[j], right[j], float(size_px[j]))))
        return out

    def _draw_tag(self, grey, ids, table: _FaceTable, k, quad, roi, coef, frame) -> _FaceTable:
        """One marker, hidden per pixel behind nearer faces; returns the table with its id."""
        x0, y0, x1, y1 = roi
        roi_w, roi_h = x1 - x0 + 1, y1 - y0 + 1
        mask = np.zeros((roi_h, roi_w), dtype=np.uint8)
        cv2.fillConvexPoly(mask, _fixed(quad - [x0, y0]), 1, cv2.LINE_8, _SHIFT)
        u_roi = self._pixel_u[y0 : y1 + 1, x0 : x1 + 1]
        v_roi = self._pixel_v[y0 : y1 + 1, x0 : x1 + 1]
        ids_roi = ids[y0 : y1 + 1, x0 : x1 + 1]
        surface = table.coef[ids_roi]
        inv_depth_surface = surface[..., 0] * u_roi + surface[..., 1] * v_roi + surface[..., 2]
        inv_depth_tag = coef[0] * u_roi + coef[2]
        visible = (mask > 0) & (inv_depth_tag > inv_depth_surface * (1.0 + 1e-9))
        if not visible.any():
            return table
        top_left, right, size_px = frame
        # Sample the pyramid level whose resolution just exceeds the on-screen size.
        levels = self._tag_levels[k]
        level = next((img for img in levels if img.shape[0] >= size_px), levels[-1])
        step = self._tag_full_m[k] / level.shape[0]
        down = np.array([0.0, 1.0, 0.0])
        origin = top_left + 0.5 * step * (right + down)
        K_roi = np.array([[self._fx, 0.0, self._cx - x0], [0.0, self._fy, self._cy - y0], [0.0, 0.0, 1.0]])
        H_roi_tag = K_roi @ np.column_stack([step * right, step * down, origin])
        warped = cv2.warpPerspective(
            level, H_roi_tag, (roi_w, roi_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        grey[y0 : y1 + 1, x0 : x1 + 1][visible] = warped[visible]
        ids_roi[visible] = len(table.labels)
        return _FaceTable(
            np.concatenate([table.coef, coef[None]]),
            np.concatenate([table.labels, [-2 - k]]).astype(np.int32),
        )


@dataclass(frozen=True)
class _View:
    """The camera pose of one frame."""

    p_world_cam: np.ndarray
    R_world_cam: np.ndarray
    cos: float
    sin: float

    @classmethod
    def of(cls, y: np.ndarray) -> _View:
        yaw = float(y[3])
        return cls(y[:3], R_world_cam(yaw), math.cos(yaw), math.sin(yaw))

    def to_cam2d(self, xy_world: np.ndarray):
        """Camera ``(xc, zc)`` [m] of floor-plan points ``(N, 2)``."""
        dx = xy_world[:, 0] - self.p_world_cam[0]
        dy = xy_world[:, 1] - self.p_world_cam[1]
        return self.sin * dx - self.cos * dy, self.cos * dx + self.sin * dy


@dataclass(frozen=True)
class _FaceTable:
    """Inverse-depth plane ``(A, B, C)`` and label of each face id (id 0: nothing)."""

    coef: np.ndarray
    labels: np.ndarray


@dataclass(frozen=True)
class _FaceBatch:
    """Faces ready to fill, in drawing order: fixed-point polygons, grey, plane, label, box."""

    points: list
    grey: list
    coef: np.ndarray
    label: np.ndarray
    bbox: np.ndarray

    @classmethod
    def make(cls, u, v, coef, grey_level, label) -> _FaceBatch:
        """Faces from vertex columns and rows ``(F, V)``."""
        uv = np.stack([u, v], axis=-1)
        bbox = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1) if len(uv) else np.zeros((0, 4))
        return cls(list(_fixed(uv)), np.rint(grey_level).astype(int).tolist(), coef, np.asarray(label), bbox)

    @classmethod
    def walls(cls, renderer, view, xc, zc, z_top, z_bottom, grey_level, label) -> _FaceBatch:
        """Vertical walls over floor-plan segments ``(F, 2)`` in ``(xc, zc)``, from
        ``z_bottom`` to ``z_top`` [m] (scalars or ``(F,)``)."""
        r = renderer
        cam_z = view.p_world_cam[2]
        u = r._fx * xc / zc + r._cx
        v_top = r._fy * (cam_z - np.broadcast_to(z_top, len(xc)))[:, None] / zc + r._cy
        v_bot = r._fy * (cam_z - z_bottom) / zc + r._cy
        nx = zc[:, 1] - zc[:, 0]
        nz = xc[:, 0] - xc[:, 1]
        d = nx * xc[:, 0] + nz * zc[:, 0]
        coef = np.stack([nx / (r._fx * d), np.zeros_like(d), (nz - nx * r._cx / r._fx) / d], axis=1)
        return cls.make(
            np.stack([u[:, 0], u[:, 1], u[:, 1], u[:, 0]], axis=1),
            np.stack([v_top[:, 0], v_top[:, 1], v_bot[:, 1], v_bot[:, 0]], axis=1),
            coef, grey_level, label,
        )

    @classmethod
    def horizontal(cls, renderer, u, v, y_c, grey_level, label) -> _FaceBatch:
        """Horizontal polygons ``y_c`` [m] below the camera (``(F,)``), vertices ``(F, V)``."""
        r = renderer
        b = 1.0 / (r._fy * y_c)
        coef = np.stack([np.zeros_like(b), b, -r._cy * b], axis=1)
        return cls.make(u, v, coef, grey_level, label)

    @classmethod
    def concat(cls, batches) -> _FaceBatch:
        batches = [b for b in batches if len(b.grey)]
        if not batches:
            return cls([], [], np.zeros((0, 3)), np.zeros(0, dtype=int), np.zeros((0, 4)))
        return cls(
            [p for b in batches for p in b.points],
            [g for b in batches for g in b.grey],
            np.concatenate([b.coef for b in batches]),
            np.concatenate([b.label for b in batches]),
            np.concatenate([b.bbox for b in batches]),
        )

    def take(self, order: np.ndarray) -> _FaceBatch:
        return _FaceBatch(
            [self.points[i] for i in order], [self.grey[i] for i in order],
            self.coef[order], self.label[order], self.bbox[order],
        )


def _fixed(uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates as the fixed-point integers the fills take."""
    return np.rint(np.asarray(uv) * (1 << _SHIFT)).astype(np.int32)


def _boxes_meet(bbox: np.ndarray, rois: np.ndarray) -> np.ndarray:
    """Whether each face box ``(F, 4)`` meets any pixel box ``(R, 4)`` (``x0, y0, x1, y1``)."""
    if len(rois) == 0:
        return np.zeros(len(bbox), dtype=bool)
    meets = (
        (bbox[:, None, 0] <= rois[None, :, 2] + 1)
        & (bbox[:, None, 2] >= rois[None, :, 0] - 1)
        & (bbox[:, None, 1] <= rois[None, :, 3] + 1)
        & (bbox[:, None, 3] >= rois[None, :, 1] - 1)
    )
    return cast(np.ndarray, np.asarray(meets).any(axis=1))


MAX_CANVAS_SCALE = 4.0
"""Widest undistorted canvas a lens model may ask for, in image sides (the AI-deck's: 1.4)."""
MAX_BLUR_PX = 100.0
"""Largest blur sigma of :func:`camera_view` [px]: a third of the AI-deck image."""
MAX_NOISE_GREY = 1000.0
"""Largest noise sigma of :func:`camera_view` [grey levels]: already four times the range."""


def _real(value: object) -> float | None:
    """``value`` as a float when it is a finite real number (not a boolean), else ``None``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        return None
    try:
        number = float(value)
    except (OverflowError, TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _numbers(values: object, field: str, count: int, what: str) -> tuple[float, ...]:
    """Exactly ``count`` finite real numbers, from a sequence or a 1-d array; a
    :class:`VisplanError` naming ``field`` otherwise."""
    if isinstance(values, np.ndarray) and values.shape != (count,):
        raise VisplanError(f"expected {what} of shape ({count},), got an array of shape {values.shape}", field)
    if isinstance(values, str | bytes | bytearray) or not isinstance(values, Sequence | np.ndarray):
        raise VisplanError(f"expected {what}, got {type(values).__name__}", field)
    if len(values) != count:
        raise VisplanError(f"expected {what}, got {len(values)} values", field)
    parsed = [_real(v) for v in values]
    for i, v in enumerate(parsed):
        if v is None:
            raise VisplanError(f"expected a finite real number, got {echo(values[i])}", f"{field}[{i}]")
    return tuple(cast(list[float], parsed))


def _bounded(value: object, field: str, most: float) -> float:
    number = _real(value)
    if number is None or not 0.0 <= number <= most:
        raise VisplanError(f"expected a number in [0, {most:g}] (docs/limits.md), got {echo(value)}", field)
    return number


def camera_view(
    scn: Scenario, y: Sequence[float] | np.ndarray, *, distortion: tuple[float, float, float, float, float] | None = None,
    blur: float = 0.0, noise: float = 0.0, rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Grey image ``(H, W)`` uint8 of scenario ``scn`` from state ``y = [x, y, z, yaw]``.

    One-off convenience over :class:`Renderer`; build a ``Renderer`` to render many frames.
    Every argument is checked: ``y`` four finite numbers at most ``MAX_WORKSPACE_SIDE_M``
    outside the workspace; ``distortion`` ``None`` or five finite numbers the canvas can undo;
    ``blur`` and ``noise`` within :data:`MAX_BLUR_PX` and :data:`MAX_NOISE_GREY`; ``rng`` a
    ``numpy.random.Generator`` or ``None``. Anything else raises :class:`VisplanError` naming
    the argument.
    """
    if not isinstance(scn, Scenario):
        raise VisplanError(f"expected a visplan.Scenario, got {type(scn).__name__}", "scn")
    validate_scenario(scn)
    state = _numbers(y, "y", 4, "a state [x, y, z, yaw] of 4 numbers")
    if scn.workspace.beyond_reach(state[:3]):
        raise VisplanError(
            f"({state[0]:g}, {state[1]:g}, {state[2]:g}) lies more than {MAX_WORKSPACE_SIDE_M:g} m outside the "
            "workspace", "y")
    lens = None if distortion is None else cast(
        tuple[float, float, float, float, float],
        _numbers(distortion, "distortion", 5, "plumb-bob coefficients (k1, k2, p1, p2, k3)"))
    blur_px = _bounded(blur, "blur", MAX_BLUR_PX)
    noise_grey = _bounded(noise, "noise", MAX_NOISE_GREY)
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise VisplanError(f"expected a numpy.random.Generator or None, got {type(rng).__name__}", "rng")
    return Renderer(scn, distortion=lens).render(np.asarray(state), blur=blur_px, noise=noise_grey, rng=rng)
