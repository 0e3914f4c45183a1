"""The exact occlusion-free region against an independent construction.

``visplan.geometry`` builds the region by an angular sweep over the vertex directions. The
independent construction here is the shadow union: each obstacle edge that faces the PoI casts
the quadrilateral between the edge and its ends pushed far away from the PoI; the workspace
minus the obstacles and all those quadrilaterals is the region (exact for any simple polygon).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.affinity import rotate, translate
from shapely.geometry import Polygon, box

from visplan import geometry
from visplan.scenario import Workspace

WS = Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5))


def union_region(q, polygons, ws):
    """The shadow-union construction of the region visible from q (q outside every obstacle)."""
    q = np.asarray(q, dtype=float)
    far = 100.0
    pieces = list(polygons)
    for polygon in polygons:
        ring = np.asarray(shapely.geometry.polygon.orient(polygon).exterior.coords)
        for a, b in zip(ring[:-1], ring[1:]):
            outward = np.array([b[1] - a[1], a[0] - b[0]])
            if (q - a) @ outward > 0:
                pieces.append(Polygon([a, b, b + far * (b - q), a + far * (a - q)]))
    rect = box(*ws.min[:2], *ws.max[:2])
    region = rect.difference(shapely.union_all(pieces))
    if isinstance(region, Polygon):
        return region
    return min(region.geoms, key=lambda g: g.distance(shapely.Point(q)))


def _edges(polygons, ws):
    lo, hi = ws.min[:2], ws.max[:2]
    rings = [np.asarray(p.exterior.coords) for p in polygons]
    rings.append(np.array([lo, (hi[0], lo[1]), hi, (lo[0], hi[1]), lo], dtype=float))
    return np.concatenate([np.stack([r[:-1], r[1:]], axis=1) for r in rings])


def _first_hit(q, theta, edges):
    """Index of the edge a ray from q at theta meets first, and the distance to it."""
    u = np.array([math.cos(theta), math.sin(theta)])
    a = edges[:, 0] - q
    e = edges[:, 1] - edges[:, 0]
    denom = u[0] * e[:, 1] - u[1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        s = (a[:, 0] * e[:, 1] - a[:, 1] * e[:, 0]) / denom
        t = (a[:, 0] * u[1] - a[:, 1] * u[0]) / denom
    ok = (np.abs(denom) > 1e-15) & (s > 0) & (t >= 0) & (t <= 1)
    s = np.where(ok, s, np.inf)
    i = int(np.argmin(s))
    return i, s[i]


def _random_polygons(rng, n):
    polygons = []
    for _ in range(n):
        for _ in range(50):
            if rng.random() < 0.35:
                a, b, t = rng.uniform(0.5, 1.5), rng.uniform(0.5, 1.5), rng.uniform(0.15, 0.4)
                shape = Polygon([(0, 0), (a, 0), (a, t), (t, t), (t, b), (0, b)])
            else:
                shape = box(0, 0, rng.uniform(0.2, 1.5), rng.uniform(0.2, 1.5))
            shape = translate(rotate(shape, rng.uniform(0, 180)), *rng.uniform(-3.3, 3.3, 2))
            if box(-3.9, -3.9, 3.9, 3.9).contains(shape) and all(shape.distance(p) > 0.05 for p in polygons):
                polygons.append(shapely.geometry.polygon.orient(shape))
                break
    return polygons


def _random_poi(rng, polygons):
    for _ in range(1000):
        q = rng.uniform(-3.9, 3.9, 2)
        if all(p.distance(shapely.Point(q)) > 0.05 for p in polygons):
            return q
    raise RuntimeError("no free PoI position")


@pytest.mark.parametrize("seed", range(40))
def test_region_matches_the_shadow_union_in_area_and_membership(seed):
    rng = np.random.default_rng(seed)
    polygons = _random_polygons(rng, int(rng.integers(1, 8)))
    q = _random_poi(rng, polygons)
    region = geometry.occlusion_free_region(q, polygons, WS)
    reference = union_region(q, polygons, WS)
    assert region.is_valid
    assert region.area == pytest.approx(reference.area, rel=1e-9)
    assert region.symmetric_difference(reference).area <= 1e-9 * reference.area
    points = rng.uniform(-4, 4, (3000, 2))
    boundary_dist = shapely.distance(shapely.points(points), region.boundary)
    far = boundary_dist > 1e-6
    ours = shapely.covers(region, shapely.points(points[far]))
    theirs = shapely.covers(reference, shapely.points(points[far]))
    assert np.array_equal(ours, theirs)


@pytest.mark.parametrize("seed", range(20))
def test_region_membership_is_the_line_of_sight(seed):
    """A point is in the region exactly when its segment to the PoI misses every obstacle."""
    rng = np.random.default_rng(100 + seed)
    polygons = _random_polygons(rng, int(rng.integers(1, 6)))
    q = _random_poi(rng, polygons)
    region = geometry.occlusion_free_region(q, polygons, WS)
    radial = geometry.RadialFunction(q, region)
    union = shapely.union_all(polygons)
    points = rng.uniform(-4, 4, (2000, 2))
    lines = shapely.linestrings(np.stack([points, np.broadcast_to(q, points.shape)], axis=1))
    clear = ~shapely.intersects(lines, union)
    near = shapely.distance(shapely.points(points), region.boundary) < 1e-6
    in_region = shapely.covers(region, shapely.points(points))
    assert np.array_equal(in_region[~near], clear[~near])
    by_radius = np.array([radial.contains(p) for p in points])
    assert np.array_equal(by_radius[~near], clear[~near])


def test_region_of_a_poi_on_an_obstacle_face_is_the_half_plane_in_front():
    face = shapely.geometry.polygon.orient(box(-1.0, -1.0, 1.0, 0.0))
    q = (0.0, 0.0)
    region = geometry.occlusion_free_region(q, [face], WS)
    assert region.area == pytest.approx(8.0 * 4.0, rel=1e-9)
    radial = geometry.RadialFunction(q, region)
    assert radial.radius(math.pi / 2) == pytest.approx(4.0)
    assert radial.radius(-math.pi / 2) == 0.0


@settings(max_examples=60)
@given(st.integers(0, 10_000), st.floats(-math.pi, math.pi))
def test_radial_function_agrees_with_a_ray_cast(seed, theta):
    rng = np.random.default_rng(seed)
    polygons = _random_polygons(rng, 4)
    q = _random_poi(rng, polygons)
    region = geometry.occlusion_free_region(q, polygons, WS)
    radial = geometry.RadialFunction(q, region)
    _, expected = _first_hit(np.asarray(q), theta, _edges(polygons, WS))
    assert radial.radius(theta) == pytest.approx(expected, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("seed", range(15))
def test_modulation_region_is_star_shaped_inside_the_exact_one(seed):
    """The PoI sees every point of the modulation set through it, and the set keeps clear of
    the obstacles by the growth and of the occluded region."""
    rng = np.random.default_rng(200 + seed)
    polygons = _random_polygons(rng, int(rng.integers(1, 6)))
    q = _random_poi(rng, polygons)
    grow = 0.08
    region = geometry.modulation_region(q, polygons, (-4, -4), (4, 4), grow, math.radians(1.0))
    exact = geometry.occlusion_free_region(q, polygons, WS)
    ws_box = box(-4, -4, 4, 4)
    inner = region.intersection(ws_box)
    assert inner.difference(exact).area < 1e-9
    union = shapely.union_all(polygons)
    # The grown corners are polygons inscribed in the arcs (3 segments a quarter turn).
    clearance = min(grow, 0.5 * union.distance(shapely.Point(q))) * math.cos(math.pi / 12)
    assert shapely.distance(inner, union) >= clearance - 1e-9
    points = rng.uniform(-4, 4, (1500, 2))
    inside = points[shapely.covers(region, shapely.points(points))]
    lines = shapely.linestrings(np.stack([inside, np.broadcast_to(q, inside.shape)], axis=1))
    assert np.all(shapely.covers(region.buffer(1e-9), lines))


def test_boundary_features_distance_is_exact():
    rng = np.random.default_rng(7)
    polygons = _random_polygons(rng, 5)
    union = shapely.union_all(polygons)
    features = geometry.BoundaryFeatures(union, (-4, -4), (4, 4), range_m=0.5)
    points = rng.uniform(-4, 4, (3000, 2))
    exact = shapely.distance(shapely.points(points), union.boundary)
    inside = shapely.contains(union, shapely.points(points))
    signed = np.where(inside, -exact, exact)
    dist, normal = features.nearest_batch(points)
    near = signed < 0.5
    assert np.allclose(dist[near], signed[near], atol=1e-12)
    assert np.all(dist[~near] == 0.5)
    for p, d in zip(points[:300], dist[:300]):
        hit = features.nearest(*p)
        assert (hit is None and d == 0.5) or hit.distance_m == pytest.approx(d, abs=1e-12)
    moved = points[near & (dist > 1e-3)] + 1e-4 * normal[near & (dist > 1e-3)]
    closer = shapely.distance(shapely.points(moved), union.boundary)
    assert np.all(closer < exact[near & (dist > 1e-3)])


def test_overlapping_obstacles_are_merged_before_the_sweep():
    a = shapely.geometry.polygon.orient(box(-1.0, -1.0, 0.5, 0.5))
    b = shapely.geometry.polygon.orient(rotate(box(0.0, 0.0, 1.5, 0.6), 30))
    q = (2.5, -2.0)
    region = geometry.occlusion_free_region(q, [a, b], WS)
    reference = union_region(q, [shapely.union_all([a, b])], WS)
    assert region.area == pytest.approx(reference.area, rel=1e-9)


def test_boundary_side_is_right_next_to_a_sharp_spike():
    """A point whose nearest boundary point is the tip of a thin spike is classified by the
    tip's pseudo-normal, not by whichever edge of the spike comes first."""
    spike = Polygon([(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (1.02, 1.0), (1.0, 3.0), (0.98, 1.0), (0.0, 1.0)])
    features = geometry.BoundaryFeatures(spike, (-4, -4), (4, 4), range_m=1.0)
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(0.5, 1.5, 4000), rng.uniform(2.5, 3.8, 4000)])
    exact = shapely.distance(shapely.points(points), spike.boundary)
    signed = np.where(shapely.contains(spike, shapely.points(points)), -exact, exact)
    dist, _ = features.nearest_batch(points)
    near = np.abs(signed) < 1.0
    assert np.allclose(dist[near], signed[near], atol=1e-12)
    for p, s in zip(points[near][:500], signed[near][:500]):
        assert features.nearest(*p).distance_m == pytest.approx(s, abs=1e-12)


def test_turned_shadow_sides_never_swing_to_the_viewpoints_side():
    # From 1 cm beside a 4 m wall the wall spans almost 180 degrees: a side turned by its full
    # degree would swing past the wall's own line and shadow the viewpoint's side.
    wall = shapely.box(-2.0, 0.0, 2.0, 0.2)
    viewpoint = (0.3, -0.01)
    far = 30.0
    pieces = geometry.shadow_pieces(viewpoint, wall, far, turn_rad=math.radians(1.0))
    shadow = shapely.union_all(pieces)
    near_side = shapely.box(-10.0, -10.0, 10.0, 0.0)
    assert shadow.intersection(near_side).area < 1e-9
    # and it still covers the exact shadow (the turn only widens it), far behind the wall too
    exact = shapely.union_all(geometry.shadow_pieces(viewpoint, wall, far, turn_rad=0.0))
    near = shapely.Point(viewpoint).buffer(10.0)
    assert exact.difference(shadow).intersection(near).area < 1e-9
    assert exact.covers(shapely.Point(0.0, 5.0)) and exact.covers(shapely.Point(-3.0, 1.0))


def _first_edges_by_matrix(theta, rel_edges):
    """The first edge of every ray by the full rays x edges matrix (the exact test, no pruning)."""
    hits = [_first_hit(np.zeros(2), t, rel_edges) for t in theta]
    return np.array([index if np.isfinite(s) else 0 for index, s in hits], dtype=int)


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("budget", [1, 7, 1 << 20])
def test_first_edges_of_the_sweep_match_every_pair_tried(seed, budget):
    """The sweep tries only the rays within each edge's angular span, a few pairs at a time: it
    must pick the edge that trying every pair picks, for loose edges and for rings alike."""
    rng = np.random.default_rng(300 + seed)
    n = int(rng.integers(1, 40))
    if seed % 2:
        ring = rng.uniform(-4, 4, (n + 1, 2))
        rel = np.stack([ring[:-1], ring[1:]], axis=1)
    else:
        rel = rng.uniform(-4, 4, (n, 2, 2))
    angles = np.unique(np.arctan2(rel[:, 0, 1], rel[:, 0, 0]))
    theta = np.sort(np.concatenate([
        0.5 * (angles[:-1] + angles[1:]), rng.uniform(angles[0], angles[0] + 2.0 * math.pi, 60)
    ]))
    assert np.array_equal(geometry._first_edges(theta, rel, budget), _first_edges_by_matrix(theta, rel))


def test_a_five_thousand_vertex_outline_gives_the_shadow_union_region():
    """An outline whose rays x edges matrix would hold 25 million pairs (over a gigabyte in its
    temporaries); the sweep tries a few per ray."""
    angle = np.linspace(0.0, 2.0 * math.pi, 5_000, endpoint=False)
    radius = 1.0 + 0.3 * np.sin(7.0 * angle)
    wavy = shapely.geometry.polygon.orient(Polygon(np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])))
    q = (3.0, 0.5)
    region = geometry.occlusion_free_region(q, [wavy], WS)
    reference = union_region(q, [wavy], WS)
    assert region.symmetric_difference(reference).area <= 1e-9 * reference.area
