"""The paper's baselines: the GVG path with its fixed-yaw policy, and the OccMPC.

Geometry is checked against shapely directly, runs against the independent checker; MPC
runs are kept to a few simulated seconds (each solve takes milliseconds).
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, Polygon, box

from tests.checker import check_trajectory_json, occluded_region
from tests.conftest import bundled_scenario_paths
from visplan import camera
from visplan.baselines import gvg, occmpc
from visplan.scenario import load_scenario, scenario_from_dict
from visplan.simulate import load_trajectory, save_trajectory, simulate

SCENARIOS = bundled_scenario_paths()
FIG11 = next(p for p in SCENARIOS if p.name.startswith("fig11"))
FIG6 = next(p for p in SCENARIOS if p.name.startswith("fig6"))


def _short(scn, t_max_s: float):
    return dataclasses.replace(scn, planner=dataclasses.replace(scn.planner, t_max=t_max_s))


# --- the generalised Voronoi graph -------------------------------------------------------

ROOM = box(-4.0, -3.0, 4.0, 3.0)
BOXES = [box(-2.0, -1.0, -1.0, 1.0), Polygon([(1.0, -2.0), (2.5, -2.0), (2.5, 0.5),
                                              (2.0, 0.5), (2.0, -1.5), (1.0, -1.5)])]


def _distances(p_xy: np.ndarray, objects, room) -> np.ndarray:
    """(N, n_objects + 1): distance of each point to each object, and to the walls."""
    pts = shapely.points(p_xy)
    cols = [shapely.distance(pts, o) for o in objects] + [shapely.distance(pts, room.exterior)]
    return np.column_stack(cols)


def test_gvg_vertices_are_equidistant_to_their_two_nearest_objects():
    graph = gvg.voronoi_graph(BOXES, ROOM, clearance_m=0.06, spacing_m=0.05)
    assert len(graph.edges) > 50
    d = np.sort(_distances(graph.p_world_node_xy, BOXES, ROOM), axis=1)
    # Sampling the boundaries every 5 cm moves the bisector by about h^2 / (8 d) < 1 cm.
    assert np.max(d[:, 1] - d[:, 0]) < 0.01


def test_gvg_keeps_its_clearance_and_surrounds_each_obstacle():
    graph = gvg.voronoi_graph(BOXES, ROOM, clearance_m=0.3, spacing_m=0.05)
    d = _distances(graph.p_world_node_xy, BOXES, ROOM)
    assert d.min() >= 0.3 - 1e-9
    lines = shapely.union_all(shapely.linestrings(graph.p_world_node_xy[graph.edges]))
    # Each obstacle lies in a bounded face of the graph: the graph's polygonised faces
    # cover every obstacle.
    faces = shapely.union_all(list(shapely.get_parts(shapely.polygonize([lines]))))
    for obstacle in BOXES:
        assert faces.buffer(1e-6).contains(obstacle)


def test_gvg_is_empty_without_objects_and_the_path_is_then_straight():
    assert len(gvg.voronoi_graph([], ROOM, 0.06).edges) == 0
    path = gvg.gvg_path((-3.0, 0.0), (3.0, 1.0), [], ROOM, 0.06)
    np.testing.assert_allclose(path, [[-3.0, 0.0], [3.0, 1.0]])


def test_shortest_route_is_the_shortest_and_none_when_apart():
    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 5.0], [9.0, 9.0], [9.0, 8.0]])
    edges = np.array([[0, 1], [1, 2], [0, 3], [3, 2], [4, 5]])
    length = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1)
    graph = gvg.VoronoiGraph(nodes, edges, length)
    assert gvg.shortest_route(graph, 0, 2) == [0, 1, 2]
    assert gvg.shortest_route(graph, 0, 4) is None


def test_gvg_path_joins_start_and_goal_and_stays_where_the_poi_is_seen():
    scn = load_scenario(FIG11)
    objects = gvg.gvg_objects(scn, scn.poi_ids)
    room = box(*scn.workspace.min[:2], *scn.workspace.max[:2])
    path = gvg.gvg_path(scn.start[:2], scn.goal[:2], objects, room, scn.vehicle_radius)
    np.testing.assert_allclose(path[0], scn.start[:2])
    np.testing.assert_allclose(path[-1], scn.goal[:2])
    hidden = occluded_region(scn, scn.poi_ids[0])
    assert LineString(path).distance(hidden) > 0.0
    # The straight segment crosses the occluded region: the graph is what avoids it.
    assert LineString([scn.start[:2], scn.goal[:2]]).intersects(hidden)


@settings(max_examples=40)
@given(st.floats(-math.pi, math.pi), st.floats(-0.7, 0.7), st.floats(-0.7, 0.7))
def test_fixed_yaw_starts_and_ends_at_the_given_yaws_within_the_offsets(turn, off_s, off_g):
    s = np.linspace(0.0, 1.0, 200)
    p_xy = np.column_stack([-3.0 + 6.0 * s, -1.0 + np.sin(3.0 * s + turn)])
    q = np.array([0.0, 1.5])
    d = q - p_xy
    beta = np.arctan2(d[:, 1], d[:, 0])
    yaw_start, yaw_goal = beta[0] + off_s, beta[-1] + off_g
    psi = gvg.fixed_yaw(s, p_xy, q, yaw_start, yaw_goal)
    assert psi[0] == pytest.approx(yaw_start, abs=1e-12)
    assert math.remainder(psi[-1] - yaw_goal, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    offset = np.abs(np.remainder(psi - beta + math.pi, 2 * math.pi) - math.pi)
    assert np.all(offset <= max(abs(off_s), abs(off_g)) + 1e-9)


def test_timed_path_runs_each_segment_at_the_bounds():
    path_xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [2.0, 3.0]])
    bounds = (0.5, 0.4, 0.2)
    timed = gvg.time_path(path_xy, 1.0, 1.6, bounds)
    v = np.diff(timed.p_world_knot, axis=0) / np.diff(timed.t_knot_s)[:, None]
    ratio = np.abs(v) / np.asarray(bounds)
    assert np.all(ratio <= 1.0 + 1e-12)
    np.testing.assert_allclose(ratio.max(axis=1), 1.0)
    np.testing.assert_allclose(timed.tau_knot[[0, -1]], [0.0, 1.0])
    np.testing.assert_allclose(timed.p_world_knot[[0, -1], 2], [1.0, 1.6])


def test_gvg_on_fig11_keeps_the_poi_in_sight_but_breaks_the_yaw_rate_bound():
    """Fig. 11b: the fixed-yaw policy asks for more yaw rate than allowed."""
    scn = load_scenario(FIG11)
    traj = simulate(scn, planner="gvg")
    result = check_trajectory_json(traj.to_json())
    assert traj.reached
    for kind in ("fov_h", "fov_v", "front", "occlusion", "collision", "dynamics"):
        assert result.maxima[kind] <= 1e-9, kind
    bounds = np.asarray(scn.input_bounds)
    assert np.all(np.abs(traj.input[:, :3]) <= bounds[:3] + 1e-12)
    assert np.max(np.abs(traj.input[:, 3])) > 1.5 * bounds[3]


# --- the OccMPC's smooth geometry -------------------------------------------------------

def _sx_function(builder):
    p = ca.SX.sym("p", 2)
    return ca.Function("f", [p], [builder(p)])


PIECE = np.array([[0.5, -1.5], [1.5, -1.5], [1.5, -1.0], [0.5, -1.0]])


@settings(max_examples=60)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_line_of_sight_separation_has_the_sign_of_the_true_clearance(x, y):
    q = np.array([0.7, 0.4])
    f = _sx_function(lambda p: occmpc.los_separation(p, q, PIECE, 0.01))
    segment = LineString([(x, y), tuple(q)])
    piece = Polygon(PIECE)
    clearance = segment.distance(piece)
    sep = float(f([x, y]))
    if clearance > 0.05:
        assert 0.0 < sep <= clearance + 0.01 * math.log(10) + 1e-9
    elif segment.intersection(piece).length > 0.05:
        assert sep < 0.0


@settings(max_examples=60)
@given(st.floats(-1.0, 3.0), st.floats(-3.0, 1.0))
def test_point_separation_is_the_clearance_away_from_corners(x, y):
    f = _sx_function(lambda p: occmpc.point_separation(p, PIECE, 0.01))
    piece = Polygon(PIECE)
    sep = float(f([x, y]))
    true = Point(x, y).distance(piece) or -Point(x, y).distance(piece.exterior)
    assert sep <= max(true, 0.0) + 0.01 * math.log(4) + 1e-9
    assert np.sign(sep) == np.sign(true) or abs(true) < 0.02


def test_convex_pieces_cover_a_non_convex_polygon_exactly():
    shelf = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (0.5, 1.0), (0.5, -0.5), (-1.0, -0.5)]
    pieces = occmpc.convex_pieces(shelf)
    assert len(pieces) > 1
    polys = [Polygon(p) for p in pieces]
    assert all(p.exterior.is_ccw and p.area == pytest.approx(p.convex_hull.area) for p in polys)
    assert shapely.union_all(polys).symmetric_difference(Polygon(shelf)).area < 1e-12
    assert occmpc.convex_pieces(PIECE)[0].shape == (4, 2)


@settings(max_examples=40)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.0, 2.0), st.floats(-4.0, 4.0))
def test_mpc_camera_model_is_the_camera_module(x, y, z, yaw):
    q = np.array([0.3, -0.8, 1.1])
    p = ca.SX.sym("p", 3)
    psi = ca.SX.sym("psi")
    f = ca.Function("cam", [p, psi], list(occmpc.camera_coordinates(p, psi, q)))
    got = np.array([float(v) for v in f([x, y, z], yaw)])
    np.testing.assert_allclose(got, camera.poi_in_camera(q, np.array([x, y, z, yaw])), atol=1e-12)


def test_reference_runs_straight_to_the_goal_at_the_bounds_and_stops_there():
    scn = load_scenario(FIG11)
    problem = occmpc.OccMpcProblem(occmpc.MpcModel.from_scenario(scn, scn.poi_ids))
    y0 = np.array([0.0, 0.0, 1.0, 0.0])
    ref = problem.reference(y0, np.array([1.0, 0.0, 1.0, 0.0]))
    np.testing.assert_allclose(ref[:, 0], np.minimum(1.0, 0.05 * np.arange(1, 21)))
    np.testing.assert_allclose(ref[:, 1:], np.tile([0.0, 1.0], (20, 1)))


# --- the OccMPC in closed loop ----------------------------------------------------------

@pytest.mark.slow
def test_occmpc_solves_at_10_hz_holds_its_input_and_keeps_the_bounds():
    scn = load_scenario(FIG11)
    states, inputs, controller = occmpc.closed_loop(scn, t_max_s=2.0)
    assert len(inputs) == 100
    assert len(controller.solve_times_s) == len(controller.solve_cpu_times_s) == 20
    held = inputs.reshape(20, 5, 4)
    np.testing.assert_array_equal(held, np.repeat(held[:, :1], 5, axis=1))
    assert np.all(np.abs(inputs) <= np.asarray(scn.input_bounds))
    assert np.abs(inputs).max() > 0.1
    assert all(s in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
               for s in controller.statuses)


@pytest.mark.slow
def test_occmpc_keeps_the_poi_in_view_where_the_naive_field_loses_it():
    """Fig. 6: the soft FoV constraint does hold when it can (exact-penalty weights)."""
    scn = load_scenario(FIG6)
    naive = check_trajectory_json(simulate(scn, planner="naive").to_json())
    assert naive.maxima["fov_h"] > 0.05
    traj = simulate(scn, planner="occmpc")
    result = check_trajectory_json(traj.to_json())
    assert traj.reached
    assert result.maxima["fov_h"] < 1e-3
    assert result.maxima["input"] <= 1e-9


@pytest.mark.slow
def test_bench_solve_times_reports_per_step_statistics():
    stats = occmpc.bench_solve_times(load_scenario(FIG11), t_max_s=1.0)
    assert stats["n_solves"] == 10
    assert 0.0 < stats["median_ms"] <= stats["p95_ms"]
    assert 0.0 < stats["cpu_median_ms"] <= stats["cpu_p95_ms"]
    assert stats["horizon"] == 20


# --- every bundled scenario -------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
@pytest.mark.parametrize("planner,t_max_s", [("gvg", None), ("occmpc", 1.5)])
def test_baseline_runs_on_every_bundled_scenario_and_writes_a_valid_trajectory(
        path, planner, t_max_s, tmp_path):
    scn = load_scenario(path)
    if t_max_s is not None:
        scn = _short(scn, t_max_s)
    traj = simulate(scn, planner=planner)
    out = save_trajectory(traj, tmp_path / "traj.json")
    again = load_trajectory(out)
    assert again.planner == planner
    np.testing.assert_array_equal(again.state, traj.state)
    result = check_trajectory_json(again.to_json())
    assert result.maxima["dynamics"] <= 1e-9
    assert result.maxima["time"] <= 1e-9
    bounds = np.asarray(scn.input_bounds)
    axes = slice(0, 3) if planner == "gvg" else slice(0, 4)
    assert np.all(np.abs(again.input[:, axes]) <= bounds[axes] + 1e-12)
    assert scenario_from_dict(again.to_json()["scenario"]) == again.scenario
