"""Several PoIs (visplan.multi) against brute force and the inscribed-angle geometry.

The brute force decides visibility by search alone, through ``visplan.camera.fov_margins``: a
dense yaw grid (0.05 deg) and, at every yaw that passes the horizontal margins, a search over
the height for the least worst vertical margin (golden section: the worst vertical margin is
the maximum of ``|z - z_i| - tan(av) zc_i``, convex in ``z``), clipped to floor and ceiling.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tests.checker import comfort_margins
from tests.conftest import SCENARIO_DIR
from visplan import multi
from visplan.camera import fov_margins
from visplan.scenario import Workspace, load_scenario

YAW_STEP = math.radians(0.05)
GOLDEN = 0.5 * (math.sqrt(5.0) - 1.0)
WORKSPACE = Workspace((-2.0, -2.0, 0.0), (2.0, 2.0, 2.0))


def _height_search(pois_xyz, p_xy, yaw, half_fov_v, z_floor, z_ceiling, iterations=40):
    """(K,) bool: some height in [floor, ceiling] keeps every PoI in the vertical FoV at
    the planar poses (p_xy (K, 2), yaw (K,))."""
    lo = np.full(len(yaw), z_floor)
    hi = np.full(len(yaw), z_ceiling)

    def worst(z):
        states = np.column_stack([p_xy, z, yaw])
        _, fov_v, _ = fov_margins(pois_xyz[None, :, :], states[:, None, :], 1.0, half_fov_v)
        return fov_v.max(axis=1)

    a = hi - GOLDEN * (hi - lo)
    b = lo + GOLDEN * (hi - lo)
    fa, fb = worst(a), worst(b)
    for _ in range(iterations):
        left = fa < fb
        hi = np.where(left, b, hi)
        lo = np.where(left, lo, a)
        new = np.where(left, hi - GOLDEN * (hi - lo), lo + GOLDEN * (hi - lo))
        f_new = worst(new)
        a, b, fa, fb = (
            np.where(left, new, b),
            np.where(left, a, new),
            np.where(left, f_new, fb),
            np.where(left, fa, f_new),
        )
    best = np.minimum.reduce([fa, fb, worst(np.full(len(yaw), z_floor)), worst(np.full(len(yaw), z_ceiling))])
    return best <= 1e-12


def _horizontal_ok(pois_xyz, p_xy, yaw, half_fov_h):
    """(K,) bool: every PoI inside the horizontal FoV and in front, at the planar poses."""
    states = np.column_stack([p_xy, np.zeros(len(yaw)), yaw])
    fov_h, _, front = fov_margins(pois_xyz[None, :, :], states[:, None, :], half_fov_h, 0.5)
    return np.all((fov_h <= 0.0) & (front <= 0.0), axis=1)


def _pose_batches(p_xy, yaws, pairs_per_batch=200_000):
    """Yield ``(rows, point, yaw)``: point indices into ``p_xy`` (N, 2) with every yaw of ``yaws``
    (Y,), flattened into batches of about ``pairs_per_batch`` poses."""
    chunk = max(1, pairs_per_batch // len(yaws))
    for start in range(0, len(p_xy), chunk):
        rows = np.arange(start, min(start + chunk, len(p_xy)))
        yield rows, np.repeat(rows, len(yaws)), np.tile(yaws, len(rows))


def horizontal_seen(p_xy, pois_xyz, half_fov_h):
    """(N,) bool: some yaw of the dense grid holds every PoI in the horizontal FoV."""
    yaws = np.arange(-math.pi, math.pi, YAW_STEP)
    return np.array(
        [_horizontal_ok(pois_xyz, np.broadcast_to(p, (len(yaws), 2)), yaws, half_fov_h).any() for p in p_xy],
        dtype=bool,
    )


def brute_feasible(p_xy, pois_xyz, half_fov_h, half_fov_v, z_floor, z_ceiling):
    """(N,) bool by dense yaw and height search.

    Every 20th yaw of the grid is tried first: a witness found there is one of the dense grid, so
    only points without one need the whole grid.
    """
    yaws = np.arange(-math.pi, math.pi, YAW_STEP)
    out = np.zeros(len(p_xy), dtype=bool)
    for grid in (yaws[::20], yaws):
        todo = np.flatnonzero(~out)
        for _, point, yaw in _pose_batches(p_xy[todo], grid):
            ok = _horizontal_ok(pois_xyz, p_xy[todo[point]], yaw, half_fov_h)
            seen = _height_search(pois_xyz, p_xy[todo[point[ok]]], yaw[ok], half_fov_v, z_floor, z_ceiling)
            out[todo[point[ok][seen]]] = True
    return out


def _subtended_angle(p_xy, q_i, q_j):
    """(N,) angle under which points (N, 2) see the segment q_i q_j [rad]."""
    a = q_i[None, :] - p_xy
    b = q_j[None, :] - p_xy
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return np.abs(np.arctan2(cross, np.einsum("ij,ij->i", a, b)))


def _far_from(geometry, points, distance_m):
    """(N,) bool: points (N, 2) farther than ``distance_m`` from the boundary of ``geometry``."""
    if geometry.is_empty:
        return np.ones(len(points), dtype=bool)
    return shapely.distance(geometry.boundary, shapely.points(points)) > distance_m


def _random_pois(rng, n, spread_m=1.2, min_gap_m=0.4):
    """(n, 3) PoIs in the test room, at least ``min_gap_m`` apart, heights 0.3-1.7 m."""
    while True:
        xy = rng.uniform(-spread_m, spread_m, (n, 2))
        gaps = np.linalg.norm(xy[:, None] - xy[None, :], axis=-1) + np.eye(n) * 9.0
        if gaps.min() >= min_gap_m:
            return np.column_stack([xy, rng.uniform(0.3, 1.7, n)])


@settings(max_examples=40, deadline=None)
@given(
    q=st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4),
    ah_deg=st.floats(10.0, 80.0),
    seed=st.integers(0, 2**31),
)
def test_pair_region_is_where_the_pair_subtends_more_than_the_fov(q, ah_deg, seed):
    q_i, q_j = np.array(q[:2]), np.array(q[2:])
    assume(np.linalg.norm(q_i - q_j) >= 0.1)
    ah = math.radians(ah_deg)
    region = multi.pair_region(q_i, q_j, ah)
    rng = np.random.default_rng(seed)
    c = np.linalg.norm(q_i - q_j)
    centre = 0.5 * (q_i + q_j)
    reach = c / (2.0 * math.sin(2.0 * ah)) * 2.5 + c
    points = centre + rng.uniform(-reach, reach, (2000, 2))
    # 1 mm from the boundary: the polygons of the circles must be that close to them.
    far = _far_from(region, points, 1e-3)
    inside = shapely.contains_xy(region, points[:, 0], points[:, 1])
    expected = _subtended_angle(points, q_i, q_j) > 2.0 * ah
    assert np.array_equal(inside[far], expected[far])


def test_pair_region_is_a_union_below_45_degrees_and_a_lens_above():
    q_i, q_j = np.array([-0.5, 0.0]), np.array([0.5, 0.0])
    c = 1.0
    for ah_deg, kind in ((30.0, "union"), (60.0, "lens")):
        theta = math.radians(2.0 * ah_deg)
        radius = c / (2.0 * math.sin(theta))
        offset = radius * abs(math.cos(theta))
        # The minor cap each circle's chord cuts off: half its central angle is theta below
        # 90 deg and pi - theta above.
        cap = radius**2 * (theta if kind == "union" else math.pi - theta) - offset * c / 2.0
        disc = math.pi * radius**2
        area = multi.pair_region(q_i, q_j, math.radians(ah_deg)).area
        # Union: two discs minus their lens (two caps); lens: two caps.
        expected = 2.0 * disc - 2.0 * cap if kind == "union" else 2.0 * cap
        assert area == pytest.approx(expected, rel=1e-3), kind
        # The far side of a circle belongs to the union only.
        far_side = shapely.Point(0.0, offset + radius - 0.01)
        assert multi.pair_region(q_i, q_j, math.radians(ah_deg)).contains(far_side) == (kind == "union")


def test_pair_region_at_45_degrees_is_the_thales_disc():
    q_i, q_j = np.array([0.2, -0.3]), np.array([1.0, 0.3])
    region = multi.pair_region(q_i, q_j, math.pi / 4.0)
    assert isinstance(region, shapely.Polygon)
    assert region.area == pytest.approx(math.pi * 0.5**2, rel=1e-3)
    assert region.centroid.distance(shapely.Point(0.6, 0.0)) < 1e-9


def test_pair_region_contains_the_exact_set():
    # Circumscribed polygons: a keep-out built from them is conservative.
    q_i, q_j = np.array([-0.5, 0.2]), np.array([0.7, -0.1])
    for ah_deg in (20.0, 41.6, 45.0, 55.0, 75.0):
        ah = math.radians(ah_deg)
        region = multi.pair_region(q_i, q_j, ah)
        points = np.random.default_rng(3).uniform(-3.0, 3.0, (20000, 2))
        exact = _subtended_angle(points, q_i, q_j) > 2.0 * ah
        assert shapely.contains_xy(region, points[exact, 0], points[exact, 1]).all()


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 5), ah_deg=st.sampled_from([25.0, 41.6, 60.0, 80.0]))
def test_horizontal_virtual_obstacle_is_where_no_yaw_holds_all(seed, n, ah_deg):
    rng = np.random.default_rng(seed)
    pois = _random_pois(rng, n)
    ah = math.radians(ah_deg)
    obstacle = multi.horizontal_virtual_obstacle(pois[:, :2], ah)
    points = rng.uniform(-2.0, 2.0, (200, 2))
    points = points[_far_from(obstacle, points, 0.01)]
    inside = shapely.contains_xy(obstacle, points[:, 0], points[:, 1])
    assert np.array_equal(inside, ~horizontal_seen(points, pois, ah))


def test_vertical_conflict_disc_is_where_heights_never_meet():
    av = math.radians(35.0)
    pois = np.array([[-0.4, 0.0, 0.4], [0.4, 0.3, 1.6]])
    (centre, radius), = multi.vertical_conflict_discs(pois, av)
    assert centre == pytest.approx((0.0, 0.15))
    assert radius == pytest.approx(1.2 / math.tan(av) / 2.0)
    rng = np.random.default_rng(4)
    points = rng.uniform(-2.0, 2.0, (250, 2))
    disc = shapely.Point(centre).buffer(radius, quad_segs=256)
    points = points[_far_from(disc, points, 0.01)]
    # 1 cm outside the disc the bands still meet over a few degrees of yaw.
    yaws = np.arange(-math.pi, math.pi, math.radians(0.5))
    some = np.array(
        [_height_search(pois, np.broadcast_to(p, (len(yaws), 2)), yaws, av, -10.0, 10.0).any() for p in points]
    )
    assert np.array_equal(some, np.linalg.norm(points - centre, axis=1) > radius)
    assert multi.vertical_conflict_discs(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]), av) == []


CONFIGS = [
    # (n PoIs, horizontal half-angle [deg], vertical half-angle [deg], seed)
    (2, 35.0, 30.0, 11),
    (2, 60.0, 30.0, 12),
    (3, 41.6, 41.4, 13),
    (3, 55.0, 25.0, 14),
    (4, 38.0, 35.0, 15),
    (4, 65.0, 30.0, 16),
]


@pytest.mark.slow
@pytest.mark.parametrize(("n", "ah_deg", "av_deg", "seed"), CONFIGS)
def test_union_agrees_with_brute_force(n, ah_deg, av_deg, seed):
    rng = np.random.default_rng(seed)
    pois = _random_pois(rng, n)
    ah, av = math.radians(ah_deg), math.radians(av_deg)
    vo = multi.virtual_obstacles(pois, ah, av, WORKSPACE)
    lo = np.maximum(pois[:, :2].min(axis=0) - 0.8, WORKSPACE.min_xy)
    hi = np.minimum(pois[:, :2].max(axis=0) + 0.8, WORKSPACE.max_xy)
    points = rng.uniform(lo, hi, (1500, 2))
    points = points[_far_from(vo.union, points, 0.01)]
    blocked = shapely.contains_xy(vo.union, points[:, 0], points[:, 1])
    seen = brute_feasible(points, pois, ah, av, WORKSPACE.floor, WORKSPACE.ceiling)
    agreement = np.mean(blocked == ~seen)
    assert agreement >= 0.999, (agreement, len(points))
    assert 0.05 < blocked.mean() < 0.95


@pytest.mark.slow
@pytest.mark.parametrize(
    "pois",
    [
        [[0.88, 0.85, 0.41], [0.75, -0.57, 1.63]],
        [[0.53, -0.37, 1.08], [-0.1, 1.14, 1.62], [0.68, 0.83, 0.33]],
    ],
)
def test_joint_part_is_infeasible_where_each_test_alone_passes(pois):
    pois = np.array(pois)
    ah, av = math.radians(41.6), math.radians(41.4)
    vo = multi.virtual_obstacles(pois, ah, av, WORKSPACE)
    assert vo.joint.area > 0.02
    assert vo.joint.intersection(shapely.union_all([vo.horizontal, vo.vertical])).area < 1e-9
    rng = np.random.default_rng(7)
    points = rng.uniform(*np.array(vo.joint.bounds).reshape(2, 2), (40_000, 2))
    points = points[shapely.contains_xy(vo.joint.buffer(-0.005), points[:, 0], points[:, 1])][:300]
    assert len(points) >= 100
    assert not brute_feasible(points, pois, ah, av, WORKSPACE.floor, WORKSPACE.ceiling).any()
    # Each test alone passes there: some yaw holds every PoI horizontally, and at the pair's
    # best yaw (toward the midpoint) their height bands meet.
    assert horizontal_seen(points, pois, ah).all()
    for p in points[:30]:
        for i in range(len(pois)):
            for j in range(i + 1, len(pois)):
                pair = pois[[i, j]]
                mid = pair[:, :2].mean(axis=0) - p
                yaw = np.array([math.atan2(mid[1], mid[0])])
                assert _height_search(pair, p[None], yaw, av, WORKSPACE.floor, WORKSPACE.ceiling)[0]


@pytest.mark.slow
def test_union_matches_the_exact_test_to_a_millimetre():
    rng = np.random.default_rng(21)
    for n, ah_deg in ((2, 41.6), (3, 55.0), (4, 41.6)):
        pois = _random_pois(rng, n)
        ah, av = math.radians(ah_deg), math.radians(35.0)
        vo = multi.virtual_obstacles(pois, ah, av, WORKSPACE)
        points = rng.uniform(-2.0, 2.0, (100_000, 2))
        points = points[_far_from(vo.union, points, 1e-3)]
        psi_lo, psi_hi = multi.admissible_yaw_intervals(points, pois, ah, av, WORKSPACE.floor, WORKSPACE.ceiling)
        exact = psi_hi >= psi_lo
        assert np.array_equal(shapely.contains_xy(vo.union, points[:, 0], points[:, 1]), ~exact)


def test_admissible_yaw_interval_is_the_set_the_search_finds():
    rng = np.random.default_rng(5)
    pois = _random_pois(rng, 3)
    ah, av = math.radians(41.6), math.radians(30.0)
    points = rng.uniform(-2.0, 2.0, (3000, 2))
    psi_lo, psi_hi = multi.admissible_yaw_intervals(points, pois, ah, av, 0.0, 2.0)
    some = psi_hi - psi_lo > math.radians(0.5)
    assert some.sum() > 300
    step = math.radians(0.1)
    p = points[some]
    lo, hi = psi_lo[some], psi_hi[some]
    assert np.all((lo > -math.pi) & (lo <= math.pi))
    for yaw, expected in (
        (lo + step, True),
        (0.5 * (lo + hi), True),
        (hi - step, True),
        (lo - step, False),
        (hi + step, False),
    ):
        seen = _horizontal_ok(pois, p, yaw, ah) & _height_search(pois, p, yaw, av, 0.0, 2.0)
        assert np.all(seen == expected)


def test_the_admissible_yaw_interval_handles_few_pois():
    points = np.array([[0.0, 0.0], [1.0, 1.0], [0.5, 0.0]])
    psi_lo, psi_hi = multi.admissible_yaw_intervals(points, np.zeros((0, 3)), 0.7, 0.5, 0.0, 2.0)
    assert np.all(psi_hi - psi_lo == pytest.approx(2.0 * math.pi))
    one = np.array([[0.5, 0.0, 1.0]])
    # Everywhere but on the PoI itself, a single PoI is seen.
    psi_lo, psi_hi = multi.admissible_yaw_intervals(points, one, 0.7, 0.5, 0.0, 2.0)
    assert (psi_hi >= psi_lo).tolist() == [True, True, False]
    vo = multi.virtual_obstacles(one, 0.7, 0.5, WORKSPACE)
    assert vo.union.is_empty and vo.build_time_s >= 0.0


def test_bench_table_rows():
    rows = multi.bench_table(ns=(1, 3), repeats=1)
    assert [r["n_pois"] for r in rows] == [1, 3]
    assert [r["pairs"] for r in rows] == [0, 3]
    assert all(r["total_ms"] >= r["analytic_ms"] * 0.5 > 0.0 for r in rows)
    assert rows[0]["union_area_m2"] == 0.0 < rows[1]["union_area_m2"]


MISSION_SCENARIOS = ("hw1_waypoints", "hw2_heights", "fig9_virtual", "fig10_switch", "fig13_two_pois")


@pytest.mark.parametrize("name", MISSION_SCENARIOS)
def test_mission_waypoints_are_admissible_with_margins(name):
    """The start sees the first leg's PoIs, and every mission goal both its own leg's and the
    next leg's (so the switch of Remark 1 can happen there), with room to spare: 8 deg of yaw,
    0.1 m of height, 0.15 m from occluded regions, obstacles and virtual obstacles, 0.5 m from
    every PoI."""
    scn = load_scenario(SCENARIO_DIR / f"{name}.json")
    legs = scn.segments()
    checks = [("start", scn.start, legs[0].pois)]
    for k, leg in enumerate(legs):
        checks.append((f"mission[{k}]", leg.goal, leg.pois))
        if k + 1 < len(legs):
            checks.append((f"mission[{k}] (next)", leg.goal, legs[k + 1].pois))
    assert scn.goal == legs[-1].goal
    for where, y, ids in checks:
        m = comfort_margins(scn, y, ids)
        assert m["yaw_deg"] >= 8.0 and m["height_m"] >= 0.1, (where, m)
        assert m["occluded_m"] >= 0.15 and m["obstacle_m"] >= 0.15, (where, m)
        assert min(math.dist(y[:2], p.position[:2]) for p in scn.pois) >= 0.5, where
        if len(ids) >= 2:
            pois = [scn.poi(i).position for i in ids]
            vo = multi.virtual_obstacles(pois, scn.camera.half_fov_h, scn.camera.half_fov_v, scn.workspace)
            point = shapely.Point(y[:2])
            assert not vo.union.contains(point) and vo.union.distance(point) >= 0.15, where
    tag_ids = [p.tag_id for p in scn.pois]
    assert len(set(tag_ids)) == len(tag_ids) and all(p.tag_size == 0.16 for p in scn.pois)


def test_virtual_obstacles_lie_across_the_straight_lines_of_figs_9_and_13():
    for name in ("fig9_virtual", "fig13_two_pois"):
        scn = load_scenario(SCENARIO_DIR / f"{name}.json")
        pois = [p.position for p in scn.pois]
        vo = multi.virtual_obstacles(pois, scn.camera.half_fov_h, scn.camera.half_fov_v, scn.workspace)
        line = shapely.LineString([scn.start[:2], scn.goal[:2]])
        assert line.intersection(vo.horizontal).length > 0.3, name


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 4), ah_deg=st.floats(20.0, 80.0))
def test_outside_the_pair_ellipses_the_window_is_the_whole_test(seed, n, ah_deg):
    # Inside the window zc_i >= r_i cos(ah): a pair cuts into it only where
    # r_i + r_j < D_ij / cos(ah), which bounds the grid the joint part is contoured on.
    rng = np.random.default_rng(seed)
    pois = _random_pois(rng, n)
    ah, av = math.radians(ah_deg), math.radians(35.0)
    points = rng.uniform(-2.0, 2.0, (2000, 2))
    dist = np.linalg.norm(points[:, None, :] - pois[None, :, :2], axis=-1)
    outside = np.ones(len(points), dtype=bool)
    for i in range(n):
        for j in range(i + 1, n):
            conflict = abs(pois[i, 2] - pois[j, 2]) / math.tan(av)
            outside &= dist[:, i] + dist[:, j] >= conflict / math.cos(ah)
    full = multi.admissible_yaw_intervals(points[outside], pois, ah, av, 0.0, 2.0)
    # With a vertical half-angle near 90 deg no pair conflicts: the horizontal window alone.
    window = multi.admissible_yaw_intervals(points[outside], pois, ah, math.radians(89.999), 0.0, 2.0)
    width, window_width = full[1] - full[0], window[1] - window[0]
    open_window = window_width >= 0.0
    assert np.allclose(width[open_window], window_width[open_window], atol=1e-9)
    assert np.all(width[~open_window] < 0.0)
