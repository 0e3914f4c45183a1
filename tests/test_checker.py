"""The independent checker, on cases small enough to work out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st

from tests.checker import (
    TOL,
    camera_coordinates,
    check_states,
    check_trajectory,
    check_trajectory_json,
    occluded_region,
    shadow,
    wrap_angle,
)
from visplan.scenario import Camera, Obstacle, Poi, Scenario, Workspace, scenario_to_dict

AH = math.radians(40.0)
AV = math.radians(30.0)


def scene(obstacles=(), pois=((2.0, 0.0, 1.0),), **changes) -> Scenario:
    """A 10 m room with the given obstacle outlines and PoI positions."""
    fields = dict(
        workspace=Workspace((-5.0, -5.0, 0.0), (5.0, 5.0, 3.0)),
        camera=Camera(AH, AV),
        input_bounds=(0.5, 0.5, 0.2, 0.3),
        standoff=0.3,
        vehicle_radius=0.06,
        obstacles=tuple(Obstacle(f"o{i}", tuple(p)) for i, p in enumerate(obstacles)),
        pois=tuple(Poi(f"p{i}", p, i) for i, p in enumerate(pois)),
        start=(0.0, 0.0, 1.0, 0.0),
        goal=(0.0, 1.0, 1.0, 0.0),
    )
    fields.update(changes)
    return Scenario(**fields)


def margins(scn: Scenario, y, pois=None) -> dict[str, float]:
    return check_states(scn, [y], [scn.poi_ids if pois is None else pois]).maxima


def box(x0, y0, x1, y1):
    return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))


# ------------------------------------------------------------------------ camera


def test_camera_frame_axes() -> None:
    # Yaw 0 looks along +x: a point ahead is +zc, one to the left (+y) is -xc, one above -yc.
    y = np.array([0.0, 0.0, 1.0, 0.0])
    assert np.allclose(camera_coordinates([2.0, 0.0, 1.0], y), [0.0, 0.0, 2.0])
    assert np.allclose(camera_coordinates([0.0, 1.0, 1.0], y), [-1.0, 0.0, 0.0])
    assert np.allclose(camera_coordinates([0.0, 0.0, 2.0], y), [0.0, -1.0, 0.0])
    # Yaw 90 degrees looks along +y.
    y_left = np.array([0.0, 0.0, 1.0, math.pi / 2])
    assert np.allclose(camera_coordinates([0.0, 3.0, 1.0], y_left), [0.0, 0.0, 3.0])


def test_poi_straight_ahead() -> None:
    m = margins(scene(), (0.0, 0.0, 1.0, 0.0))
    assert m["fov_h"] == pytest.approx(-math.tan(AH) * 2.0)
    assert m["fov_v"] == pytest.approx(-math.tan(AV) * 2.0)
    assert m["front"] == pytest.approx(-2.0)
    assert m["standoff"] == pytest.approx(0.3 - 2.0)
    assert m["occlusion"] == -math.inf and m["collision"] == -math.inf
    assert m["workspace"] == pytest.approx(-1.0)  # 1 m above the floor


def test_poi_behind_violates_all_three_fov_margins() -> None:
    m = margins(scene(), (0.0, 0.0, 1.0, math.pi))
    assert m["front"] == pytest.approx(2.0)
    assert m["fov_h"] == pytest.approx(math.tan(AH) * 2.0)
    assert m["fov_v"] == pytest.approx(math.tan(AV) * 2.0)


def test_poi_on_the_edge_of_the_horizontal_fov_reads_zero() -> None:
    m = margins(scene(), (0.0, 0.0, 1.0, AH))
    assert abs(m["fov_h"]) < 1e-12
    m = margins(scene(), (0.0, 0.0, 1.0, AH + 0.01))
    assert m["fov_h"] > 0.0


def test_vertical_margin_from_height() -> None:
    # PoI 2 m ahead and 0.5 m below: |yc| = 0.5.
    m = margins(scene(), (0.0, 0.0, 1.5, 0.0))
    assert m["fov_v"] == pytest.approx(0.5 - math.tan(AV) * 2.0)


@given(yaw=st.floats(-math.pi, math.pi), bearing=st.floats(-math.pi, math.pi),
       dist=st.floats(0.5, 4.0))
def test_horizontal_margin_sign_matches_the_angle_test(yaw, bearing, dist) -> None:
    """fov_h < 0 exactly when the PoI's bearing is within ah of the yaw (and ahead)."""
    p_poi = (dist * math.cos(bearing), dist * math.sin(bearing), 1.0)
    off = abs(float(wrap_angle(bearing - yaw)))
    if abs(off - AH) < 1e-6:
        return  # on the edge, rounding decides
    m = margins(scene(pois=(p_poi,)), (0.0, 0.0, 1.0, yaw))
    assert (m["fov_h"] < 0.0) == (off < AH)


# --------------------------------------------------------------------- occlusion


def test_line_of_sight_through_a_box_reads_the_length_inside() -> None:
    scn = scene(obstacles=[box(0.5, -0.5, 1.2, 0.5)])
    assert margins(scn, (0.0, 0.0, 1.0, 0.0))["occlusion"] == pytest.approx(0.7)


def test_clear_line_of_sight_reads_minus_the_clearance() -> None:
    scn = scene(obstacles=[box(0.5, 0.3, 1.5, 1.0)])
    assert margins(scn, (0.0, 0.0, 1.0, 0.0))["occlusion"] == pytest.approx(-0.3)


def test_line_of_sight_touching_a_corner_reads_zero() -> None:
    scn = scene(obstacles=[((1.0, 0.0), (1.5, 0.5), (1.0, 1.0), (0.5, 0.5))])
    assert margins(scn, (0.0, 0.0, 1.0, 0.0))["occlusion"] == pytest.approx(0.0, abs=1e-12)


def test_low_obstacle_still_blocks_sight() -> None:
    """Obstacles are prisms up to the ceiling for planning, whatever their drawn height."""
    scn = scene(obstacles=[box(0.5, -0.5, 1.2, 0.5)])
    low = Obstacle("o0", box(0.5, -0.5, 1.2, 0.5), height=0.2)
    scn = scn.with_obstacle(low)
    assert margins(scn, (0.0, 0.0, 2.5, 0.0), [])["occlusion"] == -math.inf  # nothing watched
    assert margins(scn, (0.0, 0.0, 2.5, 0.0))["occlusion"] == pytest.approx(0.7)


def test_sight_through_the_notch_of_an_l_is_clear() -> None:
    """A convex hull would call this occluded; the exact polygon does not."""
    l_shape = ((0.5, -1.0), (1.5, -1.0), (1.5, 1.0), (1.2, 1.0), (1.2, -0.7), (0.5, -0.7))
    scn = scene(obstacles=[l_shape], pois=((1.0, 0.5, 1.0),))  # in the notch, 0.2 m from the bar
    assert shapely.Polygon(l_shape).convex_hull.contains(shapely.Point(1.0, 0.5))
    assert margins(scn, (0.0, 0.5, 1.0, 0.0))["occlusion"] == pytest.approx(-0.2)


def test_overlapping_obstacles_are_not_counted_twice() -> None:
    scn = scene(obstacles=[box(0.5, -0.5, 1.2, 0.5), box(0.8, -0.5, 1.5, 0.5)])
    assert margins(scn, (0.0, 0.0, 1.0, 0.0))["occlusion"] == pytest.approx(1.0)


def test_only_watched_pois_count() -> None:
    scn = scene(obstacles=[box(0.5, -0.5, 1.2, 0.5)], pois=((2.0, 0.0, 1.0), (0.0, 2.0, 1.0)))
    y = (0.0, 0.0, 1.0, math.pi / 2)
    assert margins(scn, y, ["p1"])["occlusion"] < 0.0 and margins(scn, y, ["p1"])["fov_h"] < 0
    assert margins(scn, y, ["p0"])["occlusion"] > 0.0 and margins(scn, y, ["p0"])["fov_h"] > 0
    result = check_states(scn, [y, y], [["p0"], ["p1"]])
    assert result.first_violation("occlusion") == 0
    assert result.per_poi["occlusion"][1, 0] == -math.inf


# ---------------------------------------------------------- collision, walls, disc


def test_collision_margin_outside_and_inside() -> None:
    scn = scene(obstacles=[box(0.5, -0.5, 1.5, 0.5)])
    assert margins(scn, (0.4, 0.0, 1.0, 0.0), [])["collision"] == pytest.approx(0.06 - 0.1)
    assert margins(scn, (0.7, 0.0, 1.0, 0.0), [])["collision"] == pytest.approx(0.06 + 0.2)


def test_workspace_and_standoff() -> None:
    scn = scene()
    assert margins(scn, (5.3, 0.0, 1.0, 0.0), [])["workspace"] == pytest.approx(0.3)
    assert margins(scn, (0.0, 0.0, -0.1, 0.0), [])["workspace"] == pytest.approx(0.1)
    # The disc is in the floor plan: 0.1 m from the PoI horizontally, 1 m below it.
    assert margins(scn, (1.9, 0.0, 0.0, 0.0), [])["standoff"] == pytest.approx(0.2)


# -------------------------------------------------------------- inputs, dynamics


def run_of(scn: Scenario, inputs: np.ndarray, dt: float = 0.1) -> tuple[np.ndarray, ...]:
    """States integrated exactly as docs/formats.md says, from ``scn.start``."""
    states = [np.array(scn.start)]
    for w in inputs:
        y = states[-1] + w * dt
        y[3] = wrap_angle(y[3])
        states.append(y)
    t = np.arange(len(states)) * dt
    return t, np.array(states)


def test_consistent_run_has_no_dynamics_or_input_violation() -> None:
    scn = scene()
    inputs = np.array([[0.1, 0.0, 0.0, 0.2]] * 5)
    t, states = run_of(scn, inputs)
    result = check_trajectory(scn, t, states, inputs, [scn.poi_ids] * len(states), 0.1)
    assert result.ok, result.violations()
    assert result.maxima["dynamics"] <= TOL and result.maxima["time"] <= TOL
    assert result.maxima["input"] == pytest.approx(-0.1)


def test_yaw_wrapping_across_pi_is_consistent() -> None:
    scn = scene(start=(0.0, 0.0, 1.0, math.pi - 0.01), pois=((-2.0, 0.0, 1.0),))
    inputs = np.array([[0.0, 0.0, 0.0, 0.3]] * 3)
    t, states = run_of(scn, inputs)
    assert states[-1, 3] < 0.0
    result = check_trajectory(scn, t, states, inputs, [scn.poi_ids] * len(states), 0.1)
    assert result.maxima["dynamics"] <= TOL


def test_a_jump_and_an_excess_input_are_caught() -> None:
    scn = scene()
    inputs = np.array([[0.1, 0.0, 0.0, 0.0], [0.6, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0, 0.0]])
    t, states = run_of(scn, inputs)
    states[2, 1] += 0.05
    result = check_trajectory(scn, t, states, inputs, [scn.poi_ids] * len(states), 0.1)
    assert result.margins["input"][1] == pytest.approx(0.1)
    assert result.first_violation("input") == 1
    assert result.margins["dynamics"][1] == pytest.approx(0.05)
    assert set(result.violations()) == {"input", "dynamics"}
    assert not result.ok


def test_states_with_as_many_inputs_as_states_are_accepted() -> None:
    scn = scene()
    inputs = np.zeros((4, 4))
    t, states = run_of(scn, inputs[:3])
    result = check_trajectory(scn, t, states, inputs, [scn.poi_ids] * len(states), 0.1)
    assert result.margins["input"].shape == (4,) and result.margins["dynamics"].shape == (3,)


def test_uneven_time_is_caught() -> None:
    scn = scene()
    inputs = np.zeros((3, 4))
    t, states = run_of(scn, inputs)
    t[3] += 0.01
    result = check_trajectory(scn, t, states, inputs, [scn.poi_ids] * len(states), 0.1)
    assert result.violations() == {"time": pytest.approx(0.01)}


def test_trajectory_json_is_read() -> None:
    scn = scene()
    inputs = np.array([[0.1, 0.0, 0.0, 0.0]] * 3)
    t, states = run_of(scn, inputs)
    d = {"format": "visplan-trajectory", "version": 1, "scenario": scenario_to_dict(scn),
         "planner": "hand", "dt": 0.1, "t": t.tolist(), "state": states.tolist(),
         "input": inputs.tolist(), "active_pois": [list(scn.poi_ids)] * len(states)}
    assert check_trajectory_json(d).ok
    with pytest.raises(ValueError, match="not a visplan trajectory"):
        check_trajectory_json({**d, "format": "visplan-scenario"})


# --------------------------------------------------------------- occluded region


def _hidden_by_sampling(q, polygon, points) -> np.ndarray:
    """Ground truth: the segment from the PoI to the point meets the polygon (other than at
    the PoI itself, which may sit on a wall)."""
    away = points - q
    near_q = q + 1e-7 * away / np.linalg.norm(away, axis=1, keepdims=True)
    lines = shapely.linestrings(np.stack([near_q, points], axis=1))
    return shapely.intersects(lines, shapely.Polygon(polygon))


@pytest.mark.parametrize(
    ("q", "polygon"),
    [
        ((0.0, 0.0), box(1.0, -0.5, 2.0, 0.5)),
        ((0.0, 0.0), ((1.0, -1.0), (2.5, -1.0), (2.5, 1.0), (2.0, 1.0), (2.0, -0.5), (1.0, -0.5))),
        ((1.0, 0.0), box(1.0, -0.5, 2.0, 0.5)),  # the PoI on the box's wall
        ((0.0, 0.0), ((1.0, -2.0), (1.2, -2.0), (1.2, 2.0), (1.0, 2.0))),  # a long thin wall
        ((0.0, 0.0), ((1.0, 0.0), (3.0, 0.2), (1.5, 0.5), (3.0, 1.5), (0.8, 1.0))),  # a star
    ],
    ids=["box", "l-shape", "poi-on-wall", "wall", "star"],
)
def test_shadow_matches_brute_force(q, polygon) -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-5.0, 5.0, size=(4000, 2))
    hidden = shapely.contains_xy(shadow(q, polygon, 40.0), points[:, 0], points[:, 1])
    truth = _hidden_by_sampling(np.array(q), polygon, points)
    # Points within a hair of a shadow edge may go either way.
    edge = shadow(q, polygon, 40.0).boundary
    near = shapely.distance(shapely.points(points), edge) < 1e-9
    assert np.array_equal(hidden[~near], truth[~near])
    assert truth.sum() > 50  # the case is not vacuous


def test_occluded_region_is_clipped_to_the_workspace_and_empty_without_obstacles() -> None:
    scn = scene(obstacles=[box(3.0, -0.5, 3.5, 0.5)])
    hidden = occluded_region(scn, "p0")
    assert shapely.box(-5, -5, 5, 5).contains(hidden)
    # The wedge from the box's near face (1 m wide at x = 3) to the wall (3 m wide at x = 5).
    assert hidden.area == pytest.approx((1.0 + 3.0) / 2 * 2.0)
    assert occluded_region(scene(), "p0").is_empty


@given(angle=st.floats(-math.pi, math.pi), shift=st.tuples(st.floats(-1, 1), st.floats(-1, 1)))
def test_margins_do_not_depend_on_where_the_room_is(angle, shift) -> None:
    """Turning and moving the whole scene (and the robot with it) changes no margin."""
    c, s = math.cos(angle), math.sin(angle)

    def move(p):
        return (c * p[0] - s * p[1] + shift[0], s * p[0] + c * p[1] + shift[1])

    outline = ((0.5, -0.2), (1.0, -0.2), (1.0, 0.6), (0.5, 0.6))
    y = (0.0, 0.3, 1.2, 0.4)
    base = scene(obstacles=[outline], pois=((2.0, 0.5, 1.0),),
                 workspace=Workspace((-50.0, -50.0, 0.0), (50.0, 50.0, 3.0)))
    turned = scene(obstacles=[tuple(move(p) for p in outline)],
                   pois=((*move((2.0, 0.5)), 1.0),),
                   workspace=Workspace((-50.0, -50.0, 0.0), (50.0, 50.0, 3.0)))
    a = margins(base, y)
    b = margins(turned, (*move(y[:2]), y[2], y[3] + angle))
    for name in ("fov_h", "fov_v", "front", "occlusion", "collision", "standoff"):
        assert b[name] == pytest.approx(a[name], abs=1e-9), name
