"""The tracking margin (``planner.tracking_margin`` = [m, rad]): what the planner keeps beyond
the exact constraints, recomputed here from the scenario with shapely and ``tests.checker``
rather than read back from the planner.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
import shapely
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import visplan
from tests.checker import check_states, check_trajectory, obstacle_union, occluded_region
from visplan.fields.cvf import Planner, PlanningError, SceneGeometry
from visplan.random_scenarios import random_scenario
from visplan.scenario import (
    Camera,
    Obstacle,
    PlannerParams,
    Poi,
    Scenario,
    Workspace,
    bundled_scenarios,
    load_bundled_scenario,
    save_scenario,
)

MARGIN = (0.05, math.radians(3.0))
"""A tracking margin for the unit tests: 5 cm and 3 degrees."""


def _scenario(margin=MARGIN, pois=None) -> Scenario:
    """One or two PoIs, two boxes; shadow edges all but unturned, so that the working set is
    the exact admissible set less the stated margins alone."""
    pois = pois or (Poi("tag0", (2.0, 0.2, 1.2), tag_id=0),)
    return Scenario(
        workspace=Workspace((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5)),
        input_bounds=(0.5, 0.5, 0.2, 0.3),
        standoff=0.3,
        pois=pois,
        start=(-2.0, -2.0, 1.2, 0.5),
        goal=(1.0, 1.4, 1.2, -0.876),
        camera=Camera(half_fov_h=0.7, half_fov_v=0.6),
        obstacles=(
            Obstacle("box", ((0.4, -0.3), (1.0, -0.3), (1.0, 0.4), (0.4, 0.4))),
            Obstacle("bar", ((-1.0, 1.0), (0.2, 1.3), (0.1, 1.6), (-1.1, 1.3))),
        ),
        planner=PlannerParams(shadow_turn=1e-6, tracking_margin=margin),
    )


def _independent_working_set(scn: Scenario, margin) -> shapely.Geometry:
    """The exact admissible floor plan less the working margin and the tracking margin."""
    keep_m = scn.planner.working_margin + margin[0]
    inner = shapely.box(*np.add(scn.workspace.min_xy, keep_m), *np.subtract(scn.workspace.max_xy, keep_m))
    blocked = [obstacle_union(scn).buffer(scn.vehicle_radius + keep_m, quad_segs=32)]
    for poi in scn.pois:
        hidden = occluded_region(scn, poi.id)
        blocked.append(hidden.buffer(margin[0], quad_segs=32) if margin[0] else hidden)
        blocked.append(shapely.Point(poi.position[:2]).buffer(scn.standoff + keep_m, quad_segs=32))
    return inner.difference(shapely.union_all(blocked))


@pytest.mark.parametrize("margin", [(0.0, 0.0), MARGIN])
def test_the_working_set_shrinks_by_the_tracking_margin(margin):
    scn = _scenario(margin)
    working = SceneGeometry(scn).working_set(("tag0",))
    expected = _independent_working_set(scn, margin)
    xs, ys = np.meshgrid(np.arange(-3.0, 3.0, 0.02), np.arange(-3.0, 3.0, 0.02))
    points = shapely.points(np.column_stack([xs.ravel(), ys.ravel()]))
    # Away from the boundary by more than the polygonal buffers' chords (under 1 mm).
    clear = shapely.distance(points, expected.boundary) > 0.003
    np.testing.assert_array_equal(shapely.covers(working, points[clear]), shapely.covers(expected, points[clear]))
    if margin[0]:
        band = shapely.covers(_independent_working_set(scn, (0.0, 0.0)), points[clear]) & ~shapely.covers(
            expected, points[clear]
        )
        # Hundreds of grid points lie in the band that the margin gives up.
        assert band.sum() > 500


def _bearing(scn, xy, poi_id="tag0") -> float:
    q = scn.poi(poi_id).position
    return math.atan2(q[1] - xy[1], q[0] - xy[0])


def test_the_yaw_window_shrinks_by_the_tracking_angle():
    rng = np.random.default_rng(3)
    pair = (Poi("tag0", (2.0, 0.2, 1.2), tag_id=0), Poi("tag1", (2.0, -1.5, 1.2), tag_id=1))
    for scn in (_scenario(), _scenario(pois=pair)):
        planner = Planner(scn, dataclasses.replace(scn.segments()[0], pois=tuple(p.id for p in scn.pois)))
        kept = scn.camera.half_fov_h - MARGIN[1]
        for xy in rng.uniform(-2.5, 0.0, (40, 2)):
            bearings = [_bearing(scn, xy, p.id) for p in scn.pois]
            psi = bearings[0]
            f_lo, f_hi, _, _ = planner.window(xy[0], xy[1], psi)
            unwrapped = [psi + math.remainder(b - psi, 2.0 * math.pi) for b in bearings]
            assert f_lo == pytest.approx(max(unwrapped) - kept, abs=1e-12)
            assert f_hi == pytest.approx(min(unwrapped) + kept, abs=1e-12)


def test_the_height_band_shrinks_by_the_tracking_margin():
    scn = _scenario()
    q = scn.pois[0].position
    xy = (1.0, 1.4)
    yaw = _bearing(scn, xy)
    forward_m = math.dist(xy, q[:2])
    top = min(q[2] + math.tan(scn.camera.half_fov_v - MARGIN[1]) * forward_m, scn.workspace.ceiling - MARGIN[0])
    bottom = max(q[2] - math.tan(scn.camera.half_fov_v - MARGIN[1]) * forward_m, scn.workspace.floor + MARGIN[0])
    goal = (xy[0], xy[1], top - 0.01, yaw)
    with pytest.raises(PlanningError) as refusal:
        Planner(dataclasses.replace(scn, goal=goal)).check_goal()
    band = re.search(r"vertical FoV band \[([0-9.-]+), ([0-9.-]+)\] m", refusal.value.message)
    assert band, refusal.value.message
    assert float(band.group(1)) == pytest.approx(bottom, abs=1e-3)
    assert float(band.group(2)) == pytest.approx(top, abs=1e-3)
    # Without the margin the same goal sits well inside the band.
    Planner(dataclasses.replace(scn, goal=goal, planner=dataclasses.replace(scn.planner, tracking_margin=(0.0, 0.0)))).check_goal()


def test_the_planners_admissibility_test_is_the_exact_one_tightened():
    scn = _scenario()
    planner = Planner(scn)
    rng = np.random.default_rng(7)
    n = 3000
    xy = rng.uniform(-3.05, 3.05, (n, 2))
    bearings = np.array([_bearing(scn, p) for p in xy])
    states = np.column_stack([xy, rng.uniform(-0.05, 2.55, n), bearings + rng.uniform(-0.8, 0.8, n)])
    exact = check_states(scn, states, [["tag0"]] * n)
    kept = check_states(scn, states, [["tag0"]] * n, keep=MARGIN)
    # States at a boundary (within a micrometre) could go either way.
    decided = np.min([np.abs(v) for v in kept.margins.values()], axis=0) > 1e-6
    outside_obstacles = exact.margins["collision"] < scn.vehicle_radius
    sample = np.flatnonzero(decided & outside_obstacles)
    ok = np.all([v <= 0.0 for v in kept.margins.values()], axis=0)
    exact_ok = np.all([v <= 0.0 for v in exact.margins.values()], axis=0)
    assert [planner.admissible(tuple(states[k])) for k in sample] == list(ok[sample])
    # Hundreds of the states are admissible but inside the margin: the test tells them apart.
    assert (exact_ok & ~ok)[sample].sum() > 200


def test_refusals_name_the_constraint_and_the_true_distance_inside_the_margin():
    scn = _scenario()
    q = scn.pois[0].position
    # A start 3 cm beyond the vehicle radius and working margin from the box, on the PoI's side:
    # 2 cm inside the margin.
    box_edge_x = 1.0
    start_xy = (box_edge_x + scn.vehicle_radius + scn.planner.working_margin + 0.03, -0.1)
    start = (*start_xy, q[2], _bearing(scn, start_xy))
    with pytest.raises(PlanningError) as refusal:
        Planner(dataclasses.replace(scn, start=start)).check_start(start)
    found = re.search(r"admissible but ([0-9.e-]+) m outside the planner's working set \(([a-z ,]+):", refusal.value.message)
    assert found and "collision" in found.group(2).split(", "), refusal.value.message
    assert float(found.group(1)) == pytest.approx(0.02, abs=1e-3)
    # The PoI 1 degree inside the camera's edge, the margin 3 degrees.
    start_xy = (-2.0, -2.0)
    start = (*start_xy, q[2], _bearing(scn, start_xy) + scn.camera.half_fov_h - math.radians(1.0))
    with pytest.raises(PlanningError) as refusal:
        Planner(dataclasses.replace(scn, start=start)).check_start(start)
    found = re.search(r"fov_h ([0-9.]+) deg inside the camera's edge", refusal.value.message)
    assert found and float(found.group(1)) == pytest.approx(1.0, abs=1e-3), refusal.value.message


def test_a_margin_that_leaves_no_field_of_view_is_refused_naming_it(tmp_path, capsys):
    from visplan.cli import main

    scn = _scenario((0.0, 0.65))
    with pytest.raises(PlanningError) as refusal:
        Planner(scn)
    assert refusal.value.field == "planner.tracking_margin" and "half-angles" in refusal.value.message
    path = save_scenario(scn, tmp_path / "wide.json")
    assert main(["run", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "planner.tracking_margin" in err[0]


def test_a_negative_margin_is_rejected_by_the_loader(minimal_scenario_dict):
    from visplan.scenario import ScenarioError, scenario_from_dict

    minimal_scenario_dict["planner"] = {"tracking_margin": [0.05, -0.1]}
    with pytest.raises(ScenarioError, match=r"planner\.tracking_margin\[1\]"):
        scenario_from_dict(minimal_scenario_dict)
    minimal_scenario_dict["planner"] = {"tracking_margin": [0.05, 0.1]}
    assert scenario_from_dict(minimal_scenario_dict).planner.tracking_margin == (0.05, 0.1)


def _keeps_the_margin(scn, margin):
    traj = visplan.simulate(scn)
    assert traj.reached, scn.name
    assert traj.metrics["guard_interventions"] == 0, scn.name
    assert check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt).ok, scn.name
    kept = check_states(scn, traj.state, traj.active_pois, keep=margin)
    assert kept.ok, (scn.name, kept.violations())


@pytest.mark.parametrize("name", bundled_scenarios())
def test_every_bundled_plan_keeps_the_recommended_margin(name):
    from visplan.fly import RECOMMENDED_TRACKING_MARGIN, with_tracking_margin

    _keeps_the_margin(with_tracking_margin(load_bundled_scenario(name), RECOMMENDED_TRACKING_MARGIN), RECOMMENDED_TRACKING_MARGIN)


@pytest.mark.parametrize("seed", range(6))
def test_random_plans_keep_the_recommended_margin(seed):
    from visplan.fly import RECOMMENDED_TRACKING_MARGIN

    params = PlannerParams(tracking_margin=RECOMMENDED_TRACKING_MARGIN)
    scn = random_scenario(seed, ("any", "crossing", "opposite")[seed % 3], planner=params)
    _keeps_the_margin(scn, RECOMMENDED_TRACKING_MARGIN)


def test_scalar_and_batch_paths_agree_with_the_margin_on():
    from visplan.fly import RECOMMENDED_TRACKING_MARGIN, with_tracking_margin

    params = PlannerParams(tracking_margin=RECOMMENDED_TRACKING_MARGIN)
    scenarios = [random_scenario(seed, "crossing", planner=params) for seed in range(2)]
    scenarios += [with_tracking_margin(load_bundled_scenario(name), RECOMMENDED_TRACKING_MARGIN) for name in ("fig13_two_pois", "fig9_virtual")]
    rng = np.random.default_rng(5)
    for scn in scenarios:
        planner = Planner(scn)
        Y = np.column_stack([rng.uniform(-4, 4, (3000, 2)), rng.uniform(0, 2.5, 3000), rng.uniform(-math.pi, math.pi, 3000)])
        scalar = np.array([planner.velocity(y) for y in Y])
        np.testing.assert_allclose(planner.velocity_batch(Y), scalar, rtol=0, atol=1e-9)


# The tracking margin a flight needs (visplan.export.tracking): the view check of the export.


@given(values=arrays(np.float64, st.integers(1, 60), elements=st.floats(0.0, 10.0)),
       window_s=st.floats(0.0, 0.4), dt=st.floats(0.005, 0.05))
def test_the_demand_is_the_largest_value_within_the_window(values, window_s, dt):
    from visplan.export.tracking import TrackingModel

    t = np.arange(values.size) * dt
    model = TrackingModel(window_s=window_s)
    demand = model.demand(t, values, 2.0 * values, values[::-1].copy())
    # A sample a rounding error from the window's edge may fall either side of it (t[k] - w and
    # t[j] - t[k] round differently): the demand lies between the maxima over the window 1e-12 s
    # narrower and 1e-12 s wider, and equals both wherever no sample sits on the edge.
    for k in range(values.size):
        inside = np.abs(t - t[k]) <= window_s - 1e-12
        inside[k] = True
        near = np.abs(t - t[k]) <= window_s + 1e-12
        for column, series in enumerate((values, 2.0 * values, values[::-1])):
            assert series[inside].max() <= demand[k, column] <= series[near].max()


@given(direction=arrays(np.float64, 3, elements=st.floats(-1.0, 1.0)), axis=arrays(np.float64, 3, elements=st.floats(-1.0, 1.0)),
       delta=st.floats(0.0, 0.3), half_h=st.floats(0.2, 1.2), half_v=st.floats(0.2, 1.2))
def test_inside_angles_agree_with_the_fov_margins_and_move_no_more_than_the_camera(direction, axis, delta, half_h, half_v):
    from scipy.spatial.transform import Rotation

    from visplan.export.tracking import inside_angles

    assume(np.linalg.norm(direction) > 0.1 and np.linalg.norm(axis) > 0.1)
    angle = float(inside_angles(direction[None], half_h, half_v)[0])
    x, y, z = direction
    tan_margin = max(abs(x) - math.tan(half_h) * z, abs(y) - math.tan(half_v) * z)
    if abs(angle) > 1e-9:
        assert (angle > 0) == (tan_margin < 0)
    turned = Rotation.from_rotvec(axis / np.linalg.norm(axis) * delta).apply(direction)
    assert abs(float(inside_angles(turned[None], half_h, half_v)[0]) - angle) <= delta + 1e-9


def _hover_view(poi, yaw=0.0, acceleration=(0.0, 0.0, 0.0)):
    from visplan.export.tracking import ViewCheck, view_margins

    check = ViewCheck({"tag0": poi}, 0.7, 0.5)
    n = 5
    t = np.arange(n) * 0.01
    states = np.tile([0.0, 0.0, 1.0, yaw], (n, 1))
    acc = np.tile([*acceleration, 0.0], (n, 1))
    return view_margins(check, t, states, np.zeros((n, 4)), acc, np.zeros((n, 4)), [["tag0"]] * n)


def test_the_view_check_holds_the_allowance_inside_the_commanded_tilted_camera():
    from visplan.export.tracking import CRAZYFLIE_TRACKING

    distance = 2.0
    allowance = math.radians(CRAZYFLIE_TRACKING.bearing_deg[0] + CRAZYFLIE_TRACKING.bearing_deg_m / distance)
    # Level, at rest: a PoI ``x`` below the top edge of the image.
    for inside in (allowance - 0.01, allowance + 0.01):
        elevation = 0.5 - inside
        poi = (distance * math.cos(elevation), 0.0, 1.0 + distance * math.sin(elevation))
        margins, report = _hover_view(poi)
        assert margins["view"][0] == pytest.approx(allowance - inside, abs=1e-9)
        np.testing.assert_allclose(margins["view"], margins["view_rest"])
        assert report.tilt_deg == 0.0 and report.needed_deg == pytest.approx(math.degrees(allowance))
    # Accelerating forward pitches the camera down by the thrust's tilt: the PoI, 12 degrees
    # below the top edge when level, is that much closer to it.
    elevation = 0.5 - math.radians(12.0)
    poi = (distance * math.cos(elevation), 0.0, 1.0 + distance * math.sin(elevation))
    level, _ = _hover_view(poi)
    tilted, report = _hover_view(poi, acceleration=(1.5, 0.0, 0.0))
    tilt = math.atan2(1.5, 9.81)
    assert report.tilt_deg == pytest.approx(math.degrees(tilt))
    # The allowance grows with the acceleration demanded; the rest of the change is the tilt.
    grown = math.radians(CRAZYFLIE_TRACKING.bearing_deg[2] * 1.5)
    assert tilted["view"][0] - level["view"][0] == pytest.approx(tilt + grown, abs=1e-9)
    np.testing.assert_allclose(tilted["view_rest"], level["view_rest"])
    # Backwards, nose up: the PoI drops away from the top edge.
    backwards, _ = _hover_view(poi, acceleration=(-1.5, 0.0, 0.0))
    assert backwards["view"][0] < level["view"][0]


def _hover_plan(inside_deg, tracking_margin=(0.0, 0.0)):
    """A plan hovering 2 m in front of a PoI that sits ``inside_deg`` below the top of the image."""
    from visplan.scenario import scenario_from_dict
    from visplan.simulate import Trajectory

    half_v = 0.5
    elevation = half_v - math.radians(inside_deg)
    poi = [2.0 * math.cos(elevation), 0.0, 1.0 + 2.0 * math.sin(elevation)]
    scn = scenario_from_dict({
        "format": "visplan-scenario", "version": 1, "name": "hover",
        "workspace": {"min": [-4.0, -4.0, 0.0], "max": [4.0, 4.0, 2.5]},
        "camera": {"half_fov_h": 0.7, "half_fov_v": half_v}, "input_bounds": [0.5, 0.5, 0.2, 0.3],
        "standoff": 0.3, "pois": [{"id": "tag0", "position": poi, "tag_id": 0}],
        "start": [0.0, 0.0, 1.0, 0.0], "goal": [0.1, 0.0, 1.0, 0.0],
        "planner": {"tracking_margin": list(tracking_margin)},
    })
    n = 11
    state = np.column_stack([np.linspace(0.0, 0.1, n), np.zeros(n), np.ones(n), np.zeros(n)])
    return Trajectory(scenario=scn, planner="hover", dt=0.02, t=np.arange(n) * 0.02, state=state,
                      input=np.diff(state, axis=0) / 0.02, active_pois=[["tag0"]] * n, reached=True,
                      time_to_goal=0.2)


def test_the_export_states_the_margin_and_refuses_a_poi_too_near_the_edge_for_the_tracking(tmp_path):
    import io

    from visplan.export import export
    from visplan.simulate import save_trajectory

    save_trajectory(_hover_plan(2.0), tmp_path / "edge.json")
    stdout, stderr = io.StringIO(), io.StringIO()
    assert export(tmp_path / "edge.json", "crazyswarm-csv", tmp_path / "f.csv", stdout=stdout, stderr=stderr) == 1
    assert "tracking margin this flight needs" in stdout.getvalue()
    assert "view_rest" in stderr.getvalue() and "plan with planner.tracking_margin" in stderr.getvalue()
    assert not (tmp_path / "f.csv").exists()
    # Written anyway with --force, with a warning; written as it is 14 degrees inside.
    assert export(tmp_path / "edge.json", "crazyswarm-csv", tmp_path / "f.csv", force=True, stdout=io.StringIO(),
                  stderr=io.StringIO()) == 0
    save_trajectory(_hover_plan(14.0, (0.06, 0.14)), tmp_path / "clear.json")
    stdout = io.StringIO()
    assert export(tmp_path / "clear.json", "crazyswarm-csv", tmp_path / "g.csv", stdout=stdout) == 0
    report = stdout.getvalue()
    needed = re.search(r"tracking margin this flight needs \(.*\): ([0-9.]+) cm and its PoIs ([0-9.]+) deg", report)
    assert needed, report
    assert "the plan keeps planner.tracking_margin [0.06, 0.14]" in report
    assert 5.0 <= float(needed.group(1)) <= 15.0 and 5.0 <= float(needed.group(2)) <= 14.0


def test_identify_tracking_finds_the_envelope_of_its_samples():
    from visplan.fly import identify_tracking

    rng = np.random.default_rng(4)
    samples = []
    for _ in range(3):
        demand = rng.uniform(0.0, [1.5, 2.0, 10.0], (400, 3))
        distance = rng.uniform(0.5, 4.0, 400)
        # Below the envelopes (0.03 + 0.02 v + 0.01 a) m and (2 + 1 v + 0.5 / d) deg, some on them.
        on = rng.random(400) < 0.1
        scale = np.where(on, 1.0, rng.uniform(0.2, 1.0, 400))
        samples.append({"demand": demand, "distance_m": distance,
                        "position_error_m": scale * (0.03 + 0.02 * demand[:, 0] + 0.01 * demand[:, 1]),
                        "tracking_bearing_deg": scale * (2.0 + demand[:, 0] + 0.5 / distance),
                        "level_bearing_deg": np.zeros((400, 2))})
    model = identify_tracking(samples, headroom=1.0)
    np.testing.assert_allclose(model.position_m, (0.03, 0.02, 0.01, 0.0), atol=1e-6)
    np.testing.assert_allclose((*model.bearing_deg, model.bearing_deg_m), (2.0, 1.0, 0.0, 0.0, 0.5), atol=1e-5)
    doubled = identify_tracking(samples, headroom=2.0)
    np.testing.assert_allclose(doubled.position_m, 2.0 * np.asarray(model.position_m), atol=1e-9)
