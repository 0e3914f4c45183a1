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
``tag_size`` the side of its black square, standing in the vertical plane perpendicular to
the horizontal line of sight and centred on the PoI. Lens distortion (plumb bob) is added
by rendering a wider undistorted canvas and remapping it, so straight edges bend as a real
lens bends them. :func:`crosscheck` compares what ``cv2.aruco.ArucoDetector`` finds in these
images with what the geometry predicts.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from visplan.camera import Pinhole, R_world_cam

AI_DECK_DISTORTION = (-0.070, -0.0064, -0.0027, -0.0020, 0.0)
"""Plumb-bob coefficients ``(k1, k2, p1, p2, k3)`` measured for the AI-deck camera."""

TAG_CELLS = 8
"""Cells across a 36h11 marker's black square (6 data cells and a one-cell border)."""
QUIET_CELLS = 1
"""White cells drawn around the black square, so the border has contrast on any background."""

_SHIFT = 4
"""Fractional bits of the vertex coordinates given to OpenCV's polygon fills."""
_GRID_M = 1e-6
"""Precision grid of the obstacle overlay [m]."""
_SLIVER_M = 1e-5
"""Regions and pieces thinner than this (area over half the perimeter) are dropped [m]: they
cover no pixel, but a fill rounds even a zero-width wall to a one-pixel line."""
_LIGHT = np.array([-0.45, -0.3, 0.84]) / np.linalg.norm([-0.45, -0.3, 0.84])
"""Direction towards the light in the world frame, for Lambert shading."""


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


def _convex_pieces(polygon: shapely.Polygon) -> list[shapely.Polygon]:
    """A convex partition of a simple polygon using only its own vertices.

    Constrained Delaunay triangles, then neighbours merged while the union stays convex
    (Hertel-Mehlhorn style), so convex obstacles stay one piece and L shapes become two.
    """
    if polygon.convex_hull.area - polygon.area <= 1e-9 * max(polygon.area, 1.0):
        return [polygon]
    pieces = _polygons(shapely.constrained_delaunay_triangles(polygon))
    merged = True
    while merged:
        merged = False
        for i in range(len(pieces)):
            for j in range(i + 1, len(pieces)):
                shared = pieces[i].intersection(pieces[j])
                if shared.length <= 1e-9:
                    continue
                union = shapely.union(pieces[i], pieces[j]).normalize()
                if union.geom_type == "Polygon" and union.convex_hull.area - union.area <= 1e-9:
                    pieces[i] = union
                    del pieces[j]
                    merged = True
                    break
            if merged:
                break
    return pieces


def _grey(normal_world: np.ndarray, base: float) -> np.ndarray:
    """Lambert grey of faces with unit normals ``(..., 3)``: ambient plus diffuse."""
    diffuse = np.clip(normal_world @ _LIGHT, 0.0, 1.0)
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
        for piece in _convex_pieces(region):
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
    xc = np.array(xc, dtype=float)
    zc = np.array(zc, dtype=float)
    keep = (zc >= near_m).any(axis=1)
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


def tag_image(tag_id: int, cell_px: int) -> np.ndarray:
    """AprilTag 36h11 marker ``tag_id`` with its white quiet zone, ``cell_px`` pixels a cell."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    marker = cv2.aruco.generateImageMarker(dictionary, int(tag_id), TAG_CELLS * cell_px, borderBits=1)
    pad = QUIET_CELLS * cell_px
    return cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)


def tag_corners(p_world_poi: np.ndarray, p_world_cam: np.ndarray, side_m: float) -> np.ndarray:
    """World corners ``(..., 4, 3)`` of a square of side ``side_m`` facing the camera.

    The square stands in the vertical plane perpendicular to the horizontal line of sight
    from ``p_world_cam`` to ``p_world_poi`` (both ``(..., 3)``), centred on the PoI. Corners
    in ArUco's order as the camera sees them: top-left, top-right, bottom-right, bottom-left.
    """
    p_world_poi = np.asarray(p_world_poi, dtype=float)
    p_world_cam = np.asarray(p_world_cam, dtype=float)
    sight = p_world_poi[..., :2] - p_world_cam[..., :2]
    sight = sight / np.maximum(np.linalg.norm(sight, axis=-1, keepdims=True), 1e-12)
    zeros = np.zeros(sight.shape[:-1] + (1,))
    right = np.concatenate([sight[..., 1:2], -sight[..., 0:1], zeros], axis=-1)
    up = np.concatenate([zeros, zeros, zeros + 1.0], axis=-1)
    half = 0.5 * side_m
    signs = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
    return (
        p_world_poi[..., None, :]
        + half * signs[:, 0, None] * right[..., None, :]
        + half * signs[:, 1, None] * up[..., None, :]
    )


class Renderer:
    """The camera view of one scenario; build once, then :meth:`render` many states.

    ``distortion``: plumb-bob ``(k1, k2, p1, p2, k3)`` or ``None`` for an ideal pinhole
    (:data:`AI_DECK_DISTORTION` looks like the real camera). ``near_m``: the near plane [m],
    below the vehicle radius so that no admissible state ever cuts an obstacle with it.
    """

    def __init__(self, scn, *, distortion=None, near_m: float = 0.02, max_cell_px: int = 32):
        self.scn = scn
        self.pinhole = Pinhole.from_camera(scn.camera, distortion or (0.0,) * 5)
        self.near_m = float(near_m)
        self._pieces = _build_pieces(scn)
        self._ws_min = np.asarray(scn.workspace.min, dtype=float)
        self._ws_max = np.asarray(scn.workspace.max, dtype=float)
        self._setup_canvas()
        self._tag_levels = [
            self._tag_pyramid(poi.tag_id, max_cell_px) for poi in scn.pois
        ]
        self._p_world_poi = np.array([poi.position for poi in scn.pois], dtype=float).reshape(-1, 3)
        self._tag_full_m = np.array(
            [poi.tag_size * (TAG_CELLS + 2 * QUIET_CELLS) / TAG_CELLS for poi in scn.pois]
        )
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
        v, u = np.mgrid[0:height, 0:width]
        self._pixel_u = u.astype(np.float64)
        self._pixel_v = v.astype(np.float64)

    @staticmethod
    def _tag_pyramid(tag_id: int, max_cell_px: int) -> list[np.ndarray]:
        """Marker images at 1, 2, 4, ... px a cell: each frame samples the level just above
        its on-screen size, so small tags are area-averaged rather than aliased."""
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
        grey, _, _ = self._draw(np.asarray(y, dtype=float))
        return self._finish(grey, blur, noise, rng)

    def render_frame(self, y, *, blur: float = 0.0, noise: float = 0.0, rng=None) -> Frame:
        """The image and what each of its pixels shows (see :class:`Frame`)."""
        grey, ids, faces = self._draw(np.asarray(y, dtype=float))
        image = self._finish(grey, blur, noise, rng)
        surface = faces.labels()[ids]
        coef = faces.coefficient_table()[ids]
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

    def _draw(self, y: np.ndarray):
        """Canvas grey image, face-id buffer and the faces behind the ids."""
        width, height = self._canvas_size
        grey = np.zeros((height, width), dtype=np.uint8)
        ids = np.zeros((height, width), dtype=np.uint16)
        faces = _Faces(self, y, grey, ids)
        self._draw_box(faces)
        inside = self._draw_obstacles(faces)
        if inside is not None:
            grey[:] = 30
            ids[:] = faces.add_plane(np.zeros(3), inside)
            return grey, ids, faces
        self._draw_tags(faces)
        return grey, ids, faces

    def _draw_box(self, faces: _Faces) -> None:
        """Floor, ceiling and the four walls of the workspace, seen from inside."""
        xc, zc = faces.to_cam2d(self._floor_xy)
        x_f, z_f, _ = _clip_front(xc, zc, np.ones(4, dtype=bool), self.near_m)
        if len(x_f) >= 3:
            for height, grey_level in ((self._ws_min[2], 120), (self._ws_max[2], 175)):
                faces.fill_horizontal(x_f, z_f, height, grey_level, -1)
        self._draw_grid(faces)
        ends = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
        x_w, z_w, keep = _clip_segments(xc[ends], zc[ends], self.near_m)
        for k in np.flatnonzero(keep):
            faces.fill_wall(x_w[k], z_w[k], self._ws_min[2], self._ws_max[2], float(self._box_wall_grey[k]), -1)

    def _draw_grid(self, faces: _Faces) -> None:
        """Darker floor lines, drawn into the grey image only (the id stays the floor's)."""
        if len(self._grid) == 0:
            return
        xc, zc = faces.to_cam2d(self._grid.reshape(-1, 2))
        xc, zc, keep = _clip_segments(xc.reshape(-1, 2), zc.reshape(-1, 2), self.near_m)
        u, v = faces.project(xc[keep], faces.p_world_cam[2] - self._ws_min[2], zc[keep])
        pts = np.rint(np.stack([u, v], axis=-1) * (1 << _SHIFT)).astype(np.int64)
        # Ends a hair in front of the near plane land far outside the image; OpenCV clips
        # lines itself but wants coordinates within int32 after the shift.
        pts = np.clip(pts, -(1 << 28), 1 << 28)
        for a, b in pts.tolist():
            cv2.line(faces.grey, a, b, 95, 1, cv2.LINE_8, _SHIFT)

    def _draw_obstacles(self, faces: _Faces):
        """Walls and tops of the prisms, back to front. Returns the index of the obstacle
        the camera is inside (the view is then that obstacle's inside), else ``None``."""
        pc = self._pieces
        if len(pc.count) == 0:
            return None
        cam = faces.p_world_cam
        xc, zc = faces.to_cam2d(pc.xy.reshape(-1, 2))
        xc = xc.reshape(pc.xy.shape[:2])
        zc = zc.reshape(pc.xy.shape[:2])
        # The camera sits at the origin of (xc, zc): inside a piece iff left of every CCW
        # edge (the padding's zero-length edges pass the test).
        edge_x = np.roll(xc, -1, axis=1) - xc
        edge_z = np.roll(zc, -1, axis=1) - zc
        inside = np.all(edge_z * xc - edge_x * zc >= 0.0, axis=1) & (cam[2] <= pc.top)
        if inside.any():
            return int(pc.obstacle[np.flatnonzero(inside)[0]])
        near = self.near_m
        front = zc >= near
        any_front = front.any(axis=1)
        boundary = pc.boundary.copy()
        for p in np.flatnonzero(any_front & ~front.all(axis=1)):
            n = pc.count[p]
            x_c, z_c, b_c = _clip_front(xc[p, :n], zc[p, :n], pc.boundary[p, :n], near)
            m = len(x_c)
            xc[p, :m], zc[p, :m], boundary[p, :m] = x_c, z_c, b_c
            xc[p, m:], zc[p, m:], boundary[p, m:] = x_c[0], z_c[0], False
        keep = np.flatnonzero(any_front)
        s = xc[keep] / zc[keep]
        in_view = (s.max(axis=1) >= self._s_view[0]) & (s.min(axis=1) <= self._s_view[1])
        keep, s = keep[in_view], s[in_view]
        if len(keep) == 0:
            return None
        order = _back_to_front(s, -1.0 / zc[keep], self._s_view)
        u_all, v_top, v_bot = faces.project_prism(xc[keep], zc[keep], pc.top[keep], self._ws_min[2])
        x_next = np.roll(xc, -1, axis=1)
        z_next = np.roll(zc, -1, axis=1)
        # A wall faces the camera when the origin lies outside its CCW edge's line.
        facing = boundary & (xc * z_next - zc * x_next < 0.0)
        width = xc.shape[1]
        for q in order:
            p = keep[q]
            label = int(pc.obstacle[p])
            for k in np.flatnonzero(facing[p]).tolist():
                ends = [k, (k + 1) % width]
                faces.fill_wall_projected(
                    u_all[q, ends], v_top[q, ends], v_bot[q, ends], xc[p, ends], zc[p, ends],
                    float(pc.wall_grey[p, k]), label,
                )
            if cam[2] > pc.top[p]:
                faces.fill_horizontal_projected(
                    u_all[q], v_top[q], cam[2] - pc.top[p], float(pc.top_grey[p]), label
                )
        return None

    def _draw_tags(self, faces: _Faces) -> None:
        """Each PoI's marker, far to near, hidden per pixel behind nearer faces."""
        if len(self._p_world_poi) == 0:
            return
        cam = faces.p_world_cam
        R = faces.R_world_cam
        distance = np.linalg.norm(self._p_world_poi[:, :2] - cam[:2], axis=1)
        for k in np.argsort(-distance):
            if distance[k] < 1e-9:
                continue
            corners = tag_corners(self._p_world_poi[k], cam, self._tag_full_m[k])
            p_cam = (corners - cam) @ R
            self._draw_tag(faces, k, p_cam)

    def _draw_tag(self, faces: _Faces, k: int, p_cam: np.ndarray) -> None:
        near = self.near_m
        top_left, top_right, _, bottom_left = p_cam
        # The square is vertical, so the near plane cuts it along a vertical line: cut its
        # top edge in (xc, zc) and extrude.
        x_c, z_c, keep = _clip_segments(
            np.array([[top_left[0], top_right[0]]]), np.array([[top_left[2], top_right[2]]]), near
        )
        if not keep[0]:
            return
        x_c, z_c = x_c[0], z_c[0]
        y_top, y_bot = top_left[1], bottom_left[1]
        u = self._fx * x_c / z_c + self._cx
        quad = np.array(
            [[u[0], self._fy * y_top / z_c[0] + self._cy], [u[1], self._fy * y_top / z_c[1] + self._cy],
             [u[1], self._fy * y_bot / z_c[1] + self._cy], [u[0], self._fy * y_bot / z_c[0] + self._cy]]
        )
        width, height = self._canvas_size
        x0 = max(int(math.floor(quad[:, 0].min())), 0)
        y0 = max(int(math.floor(quad[:, 1].min())), 0)
        x1 = min(int(math.ceil(quad[:, 0].max())), width - 1)
        y1 = min(int(math.ceil(quad[:, 1].max())), height - 1)
        if x1 < x0 or y1 < y0:
            return
        roi_w, roi_h = x1 - x0 + 1, y1 - y0 + 1
        mask = np.zeros((roi_h, roi_w), dtype=np.uint8)
        cv2.fillConvexPoly(mask, faces.fixed(quad - [x0, y0]), 1, cv2.LINE_8, _SHIFT)
        # Tag plane as an inverse-depth function of the pixel, then the per-pixel test.
        normal = np.cross(p_cam[1] - p_cam[0], p_cam[3] - p_cam[0])
        coef = faces.plane_coefficients(normal, p_cam[0])
        u_roi = self._pixel_u[y0 : y1 + 1, x0 : x1 + 1]
        v_roi = self._pixel_v[y0 : y1 + 1, x0 : x1 + 1]
        inv_depth_tag = coef[0] * u_roi + coef[1] * v_roi + coef[2]
        ids_roi = faces.ids[y0 : y1 + 1, x0 : x1 + 1]
        table = faces.coefficient_table()[ids_roi]
        inv_depth_surface = table[..., 0] * u_roi + table[..., 1] * v_roi + table[..., 2]
        visible = (mask > 0) & (inv_depth_tag > inv_depth_surface * (1.0 + 1e-9))
        if not visible.any():
            return
        # Sample the pyramid level whose resolution just exceeds the on-screen size.
        on_screen_px = self._fx * self._tag_full_m[k] / max(min(z_c), near)
        levels = self._tag_levels[k]
        level = next((img for img in levels if img.shape[0] >= on_screen_px), levels[-1])
        src_px = level.shape[0]
        step = self._tag_full_m[k] / src_px
        right = (p_cam[1] - p_cam[0]) / np.linalg.norm(p_cam[1] - p_cam[0])
        down = (p_cam[3] - p_cam[0]) / np.linalg.norm(p_cam[3] - p_cam[0])
        origin = p_cam[0] + 0.5 * step * (right + down)
        K = np.array([[self._fx, 0.0, self._cx - x0], [0.0, self._fy, self._cy - y0], [0.0, 0.0, 1.0]])
        H_roi_tag = K @ np.column_stack([step * right, step * down, origin])
        warped = cv2.warpPerspective(
            level, H_roi_tag, (roi_w, roi_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        faces.grey[y0 : y1 + 1, x0 : x1 + 1][visible] = warped[visible]
        ids_roi[visible] = faces.add_plane(coef, -2 - int(k))


class _Faces:
    """Per-frame drawing state: the buffers and the plane and label of every face id."""

    def __init__(self, renderer: Renderer, y: np.ndarray, grey: np.ndarray, ids: np.ndarray):
        self.r = renderer
        self.p_world_cam = y[:3]
        self.R_world_cam = R_world_cam(float(y[3]))
        self._cos = math.cos(float(y[3]))
        self._sin = math.sin(float(y[3]))
        self.grey = grey
        self.ids = ids
        self._coef = [np.zeros(3)]
        self._labels = [-1]

    def to_cam2d(self, xy_world: np.ndarray):
        """Camera ``(xc, zc)`` [m] of floor-plan points ``(N, 2)``."""
        dx = xy_world[:, 0] - self.p_world_cam[0]
        dy = xy_world[:, 1] - self.p_world_cam[1]
        return self._sin * dx - self._cos * dy, self._cos * dx + self._sin * dy

    def project(self, xc, yc, zc):
        """Canvas pixel ``(u, v)`` of camera points (``zc >= near``)."""
        return self.r._fx * xc / zc + self.r._cx, self.r._fy * yc / zc + self.r._cy

    def project_prism(self, xc, zc, top, floor):
        """Columns and the rows of top and bottom of prism vertices ``(k, M)``."""
        inv = 1.0 / zc
        u = self.r._fx * xc * inv + self.r._cx
        v_top = self.r._fy * (self.p_world_cam[2] - top)[:, None] * inv + self.r._cy
        v_bot = self.r._fy * (self.p_world_cam[2] - floor) * inv + self.r._cy
        return u, v_top, v_bot

    @staticmethod
    def fixed(uv: np.ndarray) -> np.ndarray:
        return np.rint(np.asarray(uv) * (1 << _SHIFT)).astype(np.int32)

    def plane_coefficients(self, normal_cam: np.ndarray, point_cam: np.ndarray) -> np.ndarray:
        """``(A, B, C)`` with ``1 / zc = A u + B v + C`` on the plane through ``point_cam``."""
        d = float(normal_cam @ point_cam)
        fx, fy, cx, cy = self.r._fx, self.r._fy, self.r._cx, self.r._cy
        nx, ny, nz = normal_cam
        return np.array([nx / (fx * d), ny / (fy * d), (nz - nx * cx / fx - ny * cy / fy) / d])

    def add_plane(self, coef: np.ndarray, label: int) -> int:
        self._coef.append(coef)
        self._labels.append(label)
        return len(self._coef) - 1

    def coefficient_table(self) -> np.ndarray:
        return np.array(self._coef)

    def labels(self) -> np.ndarray:
        return np.array(self._labels, dtype=np.int32)

    def _fill(self, uv: np.ndarray, coef: np.ndarray, grey_level: float, label: int) -> None:
        pts = self.fixed(uv)
        face = self.add_plane(coef, label)
        cv2.fillConvexPoly(self.grey, pts, int(grey_level), cv2.LINE_8, _SHIFT)
        cv2.fillConvexPoly(self.ids, pts, face, cv2.LINE_8, _SHIFT)

    def fill_horizontal(self, xc, zc, height_world, grey_level, label) -> None:
        """A horizontal polygon at ``height_world`` [m] given by its clipped ``(xc, zc)``."""
        yc = self.p_world_cam[2] - height_world
        if abs(yc) < 1e-9:
            return
        u, v = self.project(xc, yc, zc)
        coef = self.plane_coefficients(np.array([0.0, 1.0, 0.0]), np.array([0.0, yc, 1.0]))
        self._fill(np.stack([u, v], axis=1), coef, grey_level, label)

    def fill_horizontal_projected(self, u, v, yc, grey_level, label) -> None:
        """A horizontal polygon ``yc`` [m] below the camera, its vertices already projected."""
        coef = self.plane_coefficients(np.array([0.0, 1.0, 0.0]), np.array([0.0, yc, 1.0]))
        self._fill(np.stack([u, v], axis=1), coef, grey_level, label)

    def fill_wall(self, xc, zc, z_bottom, z_top, grey_level, label) -> None:
        """A vertical wall from ``z_bottom`` to ``z_top`` [m] over a segment cut at the near plane."""
        cam_z = self.p_world_cam[2]
        u, v_top = self.project(xc, cam_z - z_top, zc)
        _, v_bot = self.project(xc, cam_z - z_bottom, zc)
        self.fill_wall_projected(u, v_top, v_bot, xc, zc, grey_level, label)

    def fill_wall_projected(self, u, v_top, v_bot, xc, zc, grey_level, label) -> None:
        """A vertical wall over the floor-plan segment ``(xc, zc)``, its corners projected."""
        edge = np.array([xc[1] - xc[0], 0.0, zc[1] - zc[0]])
        normal = np.array([edge[2], 0.0, -edge[0]])
        if not normal.any():
            return
        coef = self.plane_coefficients(normal, np.array([xc[0], 0.0, zc[0]]))
        uv = np.array([[u[0], v_top[0]], [u[1], v_top[1]], [u[1], v_bot[1]], [u[0], v_bot[0]]])
        self._fill(uv, coef, grey_level, label)


def camera_view(scn, y, *, distortion=None, blur: float = 0.0, noise: float = 0.0, rng=None) -> np.ndarray:
    """Grey image ``(H, W)`` uint8 of scenario ``scn`` from state ``y = [x, y, z, yaw]``.

    One-off convenience over :class:`Renderer`; build a ``Renderer`` to render many frames.
    """
    return Renderer(scn, distortion=distortion).render(y, blur=blur, noise=noise, rng=rng)


def bench_scene(seed: int = 0, n_obstacles: int = 20, n_tags: int = 3):
    """A 8 x 8 m room with ``n_obstacles`` disjoint boxes and ``n_tags`` tags, AI-deck camera,
    and the states of a circuit through it (the benchmark's workload)."""
    from visplan.scenario import Obstacle, Poi, Scenario, Workspace

    rng = np.random.default_rng(seed)
    taken = shapely.Point(0.0, 0.0).buffer(1.0)
    obstacles = []
    while len(obstacles) < n_obstacles:
        centre = rng.uniform(-3.5, 3.5, 2)
        size = rng.uniform(0.2, 0.8, 2)
        footprint = shapely.affinity.rotate(
            shapely.box(*(centre - size / 2), *(centre + size / 2)), rng.uniform(0, 180)
        )
        if footprint.buffer(0.1).intersects(taken) or not shapely.box(-4, -4, 4, 4).contains(footprint):
            continue
        taken = taken.union(footprint)
        height = float(rng.uniform(0.5, 2.5))
        obstacles.append(Obstacle(f"box{len(obstacles)}", tuple(footprint.exterior.coords[:-1]), height))
    angles = np.linspace(0.0, 2 * math.pi, n_tags, endpoint=False)
    pois = tuple(
        Poi(f"tag{k}", (0.8 * math.cos(a), 0.8 * math.sin(a), 1.0), k, 0.16) for k, a in enumerate(angles)
    )
    scn = Scenario(
        workspace=Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5)),
        input_bounds=(0.5, 0.5, 0.2, 0.3),
        standoff=0.3,
        obstacles=tuple(obstacles),
        pois=pois,
        start=(-3.0, 0.0, 1.0, 0.0),
        goal=(3.0, 0.0, 1.0, 0.0),
    )
    phase = np.linspace(0.0, 2 * math.pi, 240, endpoint=False)
    states = np.stack(
        [1.6 * np.cos(phase), 1.6 * np.sin(phase), 1.0 + 0.3 * np.sin(3 * phase), phase + math.pi], axis=1
    )
    return scn, states


def bench_fps(n_frames: int = 600, seed: int = 0) -> dict:
    """Rendering and detection speed on :func:`bench_scene` (20 boxes, 3 tags, 324 x 324).

    Returns ``fps`` and ``ms_per_frame`` of :meth:`Renderer.render`, the same with the
    AI-deck distortion, and ``detect_ms`` (median and p95) of ``ArucoDetector`` per frame.
    """
    scn, states = bench_scene(seed)
    result = {"width": scn.camera.width, "height": scn.camera.height,
              "obstacles": len(scn.obstacles), "tags": len(scn.pois), "frames": n_frames}
    for key, distortion in (("", None), ("distorted_", AI_DECK_DISTORTION)):
        renderer = Renderer(scn, distortion=distortion)
        renderer.render(states[0])
        start = time.perf_counter()
        for k in range(n_frames):
            renderer.render(states[k % len(states)])
        elapsed = time.perf_counter() - start
        result[f"{key}fps"] = n_frames / elapsed
        result[f"{key}ms_per_frame"] = 1e3 * elapsed / n_frames
    renderer = Renderer(scn)
    detector = _detector()
    times = []
    for y in states:
        image = renderer.render(y)
        start = time.perf_counter()
        detector.detectMarkers(image)
        times.append(time.perf_counter() - start)
    result["detect_ms_median"] = 1e3 * float(np.median(times))
    result["detect_ms_p95"] = 1e3 * float(np.percentile(times, 95))
    return result


def _detector() -> cv2.aruco.ArucoDetector:
    """OpenCV's AprilTag 36h11 detector with its default parameters (no corner refinement)."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
