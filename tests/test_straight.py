"""The straight waypoint follower (hardware scenario 1's baseline), checked by the independent
checker: it reaches every goal without collision, and it loses its PoI where it should."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import shapely
import shapely.affinity
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tests.checker import TOL, check_trajectory
from tests.conftest import SCENARIO_DIR, bundled_scenario_paths
from visplan.baselines import CONTROLLERS
from visplan.baselines.straight import StraightController
from visplan.scenario import MissionSegment, Obstacle, load_scenario
from visplan.simulate import simulate


def test_the_registry_builds_it():
    scn = load_scenario(SCENARIO_DIR / "hw1_waypoints.json")
    assert isinstance(CONTROLLERS["straight"](scn, scn.segments()[0]), StraightController)


def _run(scn):
    traj = simulate(scn, "straight")
    result = check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt)
    return traj, result


def _segment_index(active_pois):
    """(K,) index of the mission segment each step belongs to (consecutive PoI sets differ)."""
    ids = [tuple(a) for a in active_pois]
    return np.cumsum([0] + [ids[k] != ids[k - 1] for k in range(1, len(ids))])


@pytest.mark.parametrize("path", bundled_scenario_paths(), ids=lambda p: p.stem)
def test_reaches_every_goal_without_collision(path):
    scn = load_scenario(path)
    traj, result = _run(scn)
    assert traj.reached
    for kind in ("collision", "workspace", "input", "dynamics"):
        assert result.maxima[kind] <= TOL, (kind, result.maxima[kind])
    # At rest at the end: the last input is the slow-down's, from within one step of the goal
    # tolerance.
    tolerance_m = scn.planner.goal_tolerance[0] + max(scn.input_bounds[:3]) * scn.planner.dt
    assert np.abs(traj.input[-1, :3]).max() <= scn.planner.gain * tolerance_m


def test_loses_sight_in_the_hardware_scenario_1_analog():
    scn = load_scenario(SCENARIO_DIR / "hw1_waypoints.json")
    traj, result = _run(scn)
    assert traj.reached
    segment = _segment_index(traj.active_pois)
    occluded = result.margins["occlusion"] > TOL
    out_of_view = (result.margins["fov_h"] > TOL) | (result.margins["fov_v"] > TOL)
    # Behind the crate on the first leg; out of the FoV, not occluded, on a later one.
    assert occluded[segment == 0].any()
    later = segment > 0
    assert (out_of_view & ~occluded & later).any()


def test_path_keeps_the_clearance_and_stops_at_the_goal():
    scn = load_scenario(SCENARIO_DIR / "fig10_switch.json")
    segment = scn.segments()[0]
    controller = StraightController(scn, segment, margin_m=0.03)
    obstacles = shapely.union_all([shapely.Polygon(o.polygon) for o in scn.obstacles])
    # Every corner the path can turn at keeps the vehicle radius plus the margin.
    corners = controller.nodes[:-1]
    assert np.all(shapely.distance(obstacles, shapely.points(corners)) >= scn.vehicle_radius + 0.03 - 1e-9)
    at_goal = controller.velocity(0.0, np.asarray(segment.goal))
    np.testing.assert_allclose(at_goal, 0.0, atol=1e-12)


def test_a_start_inside_the_clearance_first_backs_off():
    scn = load_scenario(SCENARIO_DIR / "fig13_two_pois.json")
    # 8 cm from the box's south face: farther than the vehicle radius, nearer than the clearance.
    start = (0.0, -0.08, scn.start[2], scn.start[3])
    scn = dataclasses.replace(scn, start=start)
    controller = StraightController(scn, scn.segments()[0])
    next_xy, length_m = controller.route(start[:2])
    assert next_xy[1] == pytest.approx(-0.09)
    assert math.isfinite(length_m)
    traj, result = _run(scn)
    assert traj.reached and result.maxima["collision"] <= TOL


def test_a_goal_inside_the_clearance_is_still_reached():
    scn = load_scenario(SCENARIO_DIR / "fig13_two_pois.json")
    # 7 cm from the box's north face: just beyond the vehicle radius.
    goal = (0.0, 0.57, 1.0, scn.goal[3])
    scn = dataclasses.replace(scn, goal=goal, mission=(MissionSegment(goal=goal, pois=("tagA",)),))
    traj, result = _run(scn)
    assert traj.reached and result.maxima["collision"] <= TOL


def test_yaw_turns_toward_the_poi_within_the_rate_bound():
    scn = load_scenario(SCENARIO_DIR / "hw2_heights.json")
    segment = scn.segments()[0]
    controller = StraightController(scn, segment)
    q = np.asarray(scn.poi(segment.pois[0]).position)
    offset = math.remainder(segment.goal[3] - math.atan2(q[1] - segment.goal[1], q[0] - segment.goal[0]), 2 * math.pi)
    y = np.array([0.0, -1.5, 1.0, 0.0])
    target = math.atan2(q[1] - y[1], q[0] - y[0]) + offset
    w = controller.velocity(0.0, y)
    assert abs(w[3]) == pytest.approx(scn.input_bounds[3])
    assert np.sign(w[3]) == np.sign(math.remainder(target - y[3], 2 * math.pi))
    # The height heads for the goal's, the whole vector within the bounds.
    assert np.sign(w[2]) == np.sign(segment.goal[2] - y[2])
    assert np.all(np.abs(w) <= np.asarray(scn.input_bounds) + 1e-12)


def _taut_length(start, goal, convex) -> float:
    """Shortest length from start to goal around one convex polygon: the straight segment if it
    misses the polygon, else the shorter of the two chains of the convex hull of both points and
    the polygon between them."""
    if not shapely.LineString([start, goal]).intersects(convex.buffer(-1e-6)):
        return math.dist(start, goal)
    hull = shapely.MultiPoint([start, goal, *convex.exterior.coords[:-1]]).convex_hull
    ring = np.asarray(hull.exterior.coords)[:-1]
    i = int(np.argmin(np.linalg.norm(ring - start, axis=1)))
    j = int(np.argmin(np.linalg.norm(ring - goal, axis=1)))
    steps = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
    one_way = steps[np.arange(i, i + (j - i) % len(ring)) % len(ring)].sum()
    return float(min(one_way, steps.sum() - one_way))


@settings(max_examples=30, deadline=None)
@given(
    centre=st.tuples(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8)),
    size=st.tuples(st.floats(0.1, 1.2), st.floats(0.1, 1.2)),
    angle_deg=st.floats(0.0, 180.0),
    goal_angle=st.floats(0.0, 2.0 * math.pi),
)
def test_route_is_the_shortest_way_around_a_box(centre, size, angle_deg, goal_angle):
    base = load_scenario(SCENARIO_DIR / "fig13_two_pois.json")
    footprint = shapely.affinity.rotate(
        shapely.box(-size[0] / 2, -size[1] / 2, size[0] / 2, size[1] / 2), angle_deg, origin=(0, 0)
    )
    footprint = shapely.affinity.translate(footprint, *centre)
    start = np.array([-1.7, -1.7])
    goal = 1.6 * np.array([math.cos(goal_angle), math.sin(goal_angle)])
    clearance = base.vehicle_radius + 0.03
    grown = footprint.buffer(clearance, join_style="mitre")
    assume(grown.distance(shapely.Point(goal)) >= 0.02 and grown.distance(shapely.Point(start)) >= 0.02)
    obstacle = Obstacle("box", tuple(footprint.exterior.coords[:-1]))
    scn = dataclasses.replace(base, obstacles=(obstacle,), mission=())
    controller = StraightController(scn, MissionSegment(goal=(*goal, 1.0, 0.0), pois=("tagA",)))
    _, length_m = controller.route(start)
    assert length_m == pytest.approx(_taut_length(start, goal, grown), abs=1e-6)
