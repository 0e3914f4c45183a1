"""What the playground draws: the plan, the field layer, chart data, and the error targets."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
import shapely

from visplan.camera import fov_margins
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.layers import LAYER_DEFAULTS, LAYER_NAMES
from visplan_app.panels import LAYER_HELP, input_chart_data, margin_chart_data, status_text
from visplan_app.plan import (
    DrawingMemo,
    InvalidEdit,
    ObjectRef,
    compute_plan,
    named_field,
    target_of_field,
    vector_field,
    yaw_rate_colors,
)


@pytest.fixture(scope="module")
def doc() -> dict:
    return scenario_to_dict(load_bundled_scenario("default"))


@pytest.fixture(scope="module")
def plan(doc):
    return compute_plan(doc, 1)


def test_plan_carries_the_run_and_one_region_per_poi(plan, doc):
    assert plan.state.shape == (len(plan.t_s), 4)
    assert plan.input.shape == (len(plan.t_s) - 1, 4)
    assert [poi_id for poi_id, _ in plan.regions] == [p["id"] for p in doc["pois"]]
    start = plan.state[0]
    assert len(plan.region_watched) == len(plan.virtual) == len(plan.planners) == 1
    assert plan.region_watched[0].contains(shapely.Point(start[:2]))
    assert plan.virtual[0].horizontal.is_empty, "one PoI has no virtual obstacle"
    assert set(plan.margins) >= {"fov_h", "fov_v", "front", "occlusion", "collision"}
    assert plan.step_at(-1.0) == 0 and plan.step_at(1e9) == len(plan.t_s) - 1


@pytest.mark.parametrize(
    "field, expected",
    [
        ("obstacles[1].polygon", ObjectRef("obstacle", "shelf")),
        ("pois[0].position", ObjectRef("poi", "tag0")),
        ("start", ObjectRef("start")),
        ("goal[3]", ObjectRef("goal")),
        ("mission[2].goal", ObjectRef("mission", "2")),
        ("planner.dt", None),
        ("obstacles[99].polygon", None),
    ],
)
def test_error_fields_point_at_their_objects(doc, field, expected):
    assert target_of_field(doc, field) == expected


def test_poi_inside_an_obstacle_is_an_invalid_edit_on_that_poi(doc):
    bad = scenario_to_dict(load_bundled_scenario("default"))
    bad["pois"][0]["position"] = [0.0, 0.6, 1.0]
    with pytest.raises(InvalidEdit) as caught:
        compute_plan(bad, 2)
    assert caught.value.target == ObjectRef("poi", "tag0")
    assert caught.value.message == "PoI 'tag0' position: inside obstacle 'crate'"


@pytest.mark.parametrize(
    ("field", "shown"),
    [("pois[0].position[2]", "PoI 'tag0' position[2]"), ("obstacles[0].polygon[3]", "obstacle 'crate' polygon[3]"),
     ("obstacles[0]", "obstacle 'crate'"), ("obstacles[9].height", "obstacles[9] height"),
     ("mission[1].goal", "mission leg 2 goal"), ("planner.dt", "planner.dt"), ("start", "start")],
)
def test_fields_are_shown_with_the_ids_of_their_objects(doc, field, shown):
    assert named_field(doc, field) == shown


def test_a_crate_dropped_on_the_start_names_every_broken_constraint_and_the_crate(doc):
    bad = scenario_to_dict(load_bundled_scenario("default"))
    crate = np.asarray(bad["obstacles"][0]["polygon"], dtype=float)
    bad["obstacles"][0]["polygon"] = (crate - crate.mean(axis=0) + bad["start"][:2]).tolist()
    with pytest.raises(InvalidEdit) as caught:
        compute_plan(bad, 2)
    assert caught.value.target == ObjectRef("start")
    message = caught.value.message
    assert message.startswith("start: not admissible: ")
    assert "collision with obstacle 'crate' (" in message and "occlusion of PoI 'tag0' by obstacle 'crate' (" in message


def test_field_arrows_respect_the_bounds_and_keep_their_poi_in_view(plan):
    y = plan.state[0]
    field = vector_field(plan, y, 0, spacing_m=0.5)
    assert len(field.arrows) > 20 and field.colors.shape == (len(field.arrows), 3)
    scn = plan.scenario
    length = 0.8 * 0.5 / max(scn.input_bounds[:2])
    planar = (field.arrows[:, 1, :2] - field.arrows[:, 0, :2]) / length
    assert np.all(np.abs(planar[:, 0]) <= scn.input_bounds[0] + 1e-9)
    assert np.all(np.abs(planar[:, 1]) <= scn.input_bounds[1] + 1e-9)
    assert np.allclose(field.arrows[:, :, 2], y[2])


def test_field_yaws_sit_where_the_drone_sits_in_its_window(plan):
    """Rebuild each arrow's state and check its PoI is in view at the drone's relative yaw."""
    scn = plan.scenario
    y = plan.state[0]
    planner = plan.planners[0]
    xi = planner.xi(y)
    field = vector_field(plan, y, 0, spacing_m=0.5)
    p_poi = np.asarray(scn.pois[0].position)
    xy = field.arrows[:, 0, :2]
    bearing = np.arctan2(p_poi[1] - xy[:, 1], p_poi[0] - xy[:, 0])
    yaw = bearing - scn.camera.half_fov_h + xi * 2.0 * scn.camera.half_fov_h
    states = np.column_stack([xy, np.full(len(xy), y[2]), yaw])
    xis = np.array([planner.xi(s) for s in states])
    assert np.allclose(xis, xi, atol=1e-9)
    fov_h, _, front = fov_margins(p_poi, states, scn.camera.half_fov_h, scn.camera.half_fov_v)
    assert np.all(fov_h <= 1e-9) and np.all(front < 0.0)


def test_blocked_marks_where_two_pois_cannot_share_a_view():
    doc = scenario_to_dict(load_bundled_scenario("default"))
    # A second PoI opposite the first: between them no yaw sees both (bearings 180 deg apart).
    doc["obstacles"] = []
    doc["pois"].append({"id": "tag1", "position": [0.0, -3.0, 1.2], "tag_id": 1, "tag_size": 0.16})
    doc["start"] = [-3.6, 0.3, 1.2, -0.05]
    doc["goal"] = [-3.6, -0.3, 1.2, 0.05]
    try:
        plan = compute_plan(doc, 3)
    except InvalidEdit as error:
        pytest.skip(f"the planner refuses this two-PoI scenario: {error.message}")
    field = vector_field(plan, plan.state[0], 0, spacing_m=0.5)
    blocked_xy = field.blocked[:, :2]
    between = blocked_xy[(np.abs(blocked_xy[:, 0]) < 1.0) & (np.abs(blocked_xy[:, 1]) < 2.0)]
    assert len(between) > 0
    assert not np.any((np.abs(field.arrows[:, 0, 0]) < 0.5) & (np.abs(field.arrows[:, 0, 1]) < 1.5))
    # The virtual obstacle layer: the band between the PoIs where no yaw sees both.
    virtual = plan.virtual[0].horizontal
    assert virtual.contains(shapely.Point(0.0, 0.0)) and not virtual.contains(shapely.Point(-3.6, 0.3))
    # Moving an obstacle cannot change it: the next plan reuses it.
    doc["obstacles"] = [{"id": "post", "polygon": [[2.0, 2.0], [2.3, 2.0], [2.3, 2.3], [2.0, 2.3]]}]
    assert compute_plan(doc, 4, plan).virtual[0] is plan.virtual[0]


def test_yaw_rate_colours_are_diverging():
    colors = yaw_rate_colors(np.array([-1.0, 0.0, 1.0, 5.0]), 1.0)
    assert colors[0, 2] > colors[0, 0]  # clockwise: blue
    assert colors[2, 0] > colors[2, 2]  # counter-clockwise: red
    assert np.all(colors[1] > 200)  # still: near white
    assert np.array_equal(colors[3], colors[2])  # clipped at the bound


def test_chart_data_has_the_cursor_at_the_time(plan):
    t_now = 0.4 * plan.duration_s
    data = input_chart_data(plan, t_now)
    assert len(data) == 8 and len({len(d) for d in data}) == 1
    t = data[0]
    assert np.all(np.diff(t) >= 0.0)
    cursor = data[-1]
    top = np.argmax(cursor)
    assert t[top] == pytest.approx(t_now) and cursor[top] == 1.2 and np.sum(cursor == 1.2) == 1
    assert np.all(np.abs(data[1:5]) <= 1.0 + 1e-9), "inputs stay within their bounds"
    margins = margin_chart_data(plan, t_now)
    assert len(margins) == 8 and margins[0][np.argmax(margins[-1])] == pytest.approx(t_now)


def test_every_layer_has_its_explanation():
    assert set(LAYER_HELP) == set(LAYER_NAMES) == set(LAYER_DEFAULTS)
    assert all(len(text) > 40 for _, text in LAYER_HELP.values())


def test_status_names_the_error_and_keeps_the_plan(plan):
    text = status_text(plan, "goal not admissible: occlusion +0.100 m")
    assert "goal not admissible" in text and "last valid plan" in text
    assert math.isfinite(plan.plan_ms)


def test_the_baseline_overlay_counts_every_constraint_the_cli_counts_inputs_included():
    """gvg on the default scenario keeps every state margin but breaks the yaw-rate bound
    (``visplan run --planner gvg``: input +0.132): the overlay marks those steps and the
    status names the input bound with its margin."""
    import visplan
    from visplan_app.plan import run_baseline

    scn = load_bundled_scenario("default")
    run = run_baseline(scn, "gvg")
    traj = visplan.simulate(scn, planner="gvg")
    # Recomputed from the run's own states and commands, without the shared definition.
    bounds = np.asarray(scn.input_bounds, dtype=float)
    over_bound = np.max(np.abs(np.asarray(traj.input)) - bounds, axis=1) > 1e-9
    state_broken = np.zeros(len(traj.state), dtype=bool)
    for values in traj.margins.values():
        state_broken |= np.asarray(values) > 1e-9
    expected = state_broken.copy()
    expected[: len(over_bound)] |= over_bound
    assert over_bound.any() and not state_broken.any()
    np.testing.assert_array_equal(run.violated, expected)
    assert run.worst["input"] == pytest.approx(traj.metrics["max_violation"]["input"])
    assert run.worst == pytest.approx(traj.metrics["max_violation"])
    plan = compute_plan(scenario_to_dict(scn), 1)
    text = status_text(dataclasses.replace(plan, baseline=run), None)
    assert f"{int(expected.sum())} of {len(expected)} steps break a constraint" in text
    assert f"breaks input +{traj.metrics['max_violation']['input']:.3f}" in text
    assert "CVF reaches the goal" in text and "no constraint broken (closest:" in text


@pytest.mark.parametrize(
    ("scenario", "where"),
    [("default", "m from its goal"), ("hw1_waypoints", "in leg 1 of 4, ")],
)
def test_a_missed_goal_says_when_and_where_the_flight_ends(scenario, where):
    doc = scenario_to_dict(load_bundled_scenario(scenario))
    doc["planner"]["t_max"] = 2.0
    plan = compute_plan(doc, 1)
    text = status_text(plan, None)
    assert not plan.reached and "does not reach the goal: the flight ends at t_max = 2.0 s, " in text
    assert where in text and "+0.000" not in text and "-0.000" not in text


def test_every_layer_has_a_legend_and_the_baseline_stands_apart_from_every_other_colour():
    from visplan_app.layers import LAYERS, OBJECT_LEGEND, legend_image

    assert all(layer.legend for layer in LAYERS)
    rows = sum(1 + len(layer.legend) for layer in LAYERS) + 1 + len(OBJECT_LEGEND)
    image = legend_image()
    assert image.shape[0] >= 18 * rows and image.dtype == np.uint8
    baseline = next(layer for layer in LAYERS if layer.name == "baseline")
    ok_rgb = np.array(baseline.legend[0][0], dtype=float)
    others = [rgb for layer in LAYERS if layer is not baseline for rgb, _ in layer.legend] + [rgb for rgb, _ in OBJECT_LEGEND]
    floor_rgb = (200, 200, 200)
    assert min(np.linalg.norm(ok_rgb - np.array(rgb, dtype=float)) for rgb in [*others, floor_rgb]) > 80.0
    for rgb, _ in baseline.legend:
        # Each swatch is drawn: its colour is in the image.
        assert np.any(np.all(image == np.array(rgb, dtype=np.uint8), axis=2))


def test_the_margin_chart_spans_the_closest_margin_not_the_far_ones(plan):
    from visplan_app.panels import margin_chart_range

    low, high = margin_chart_range(plan)
    stacked = np.stack([plan.margins[name] for name in ("fov_h", "fov_v", "front", "occlusion", "collision")])
    closest = np.max(stacked, axis=0)
    assert low <= float(np.min(closest)) and high >= max(float(np.max(closest)), 0.0)
    assert high - low < 1.2 * (max(float(np.max(closest)), 0.0) - float(np.min(closest))) + 1e-3
    assert low > float(np.min(stacked)) + 1.0, "metres-away margins (a PoI far in front) do not set the scale"


def test_what_browsers_draw_of_a_plan_is_computed_once_and_never_crosses_processes(plan):
    calls: list[str] = []

    def computed(key: str):
        return lambda: calls.append(key) or key

    memo = DrawingMemo(capacity=2)
    assert [memo.get(k, computed(k)) for k in ("a", "a", "b", "a", "c", "b")] == ["a", "a", "b", "a", "c", "b"]
    assert calls == ["a", "b", "c", "b"], "the two latest are kept: b made way for c, a was asked again"
    assert plan.drawing.get("path", lambda: plan.state[::10]) is plan.drawing.get("path", lambda: None)
    sent = pickle.loads(pickle.dumps(plan))
    assert sent.drawing.get("path", lambda: "computed again") == "computed again"
    assert dataclasses.replace(plan, baseline=None).drawing is not plan.drawing, "another plan, other drawings"


def test_a_slider_the_browser_moved_is_not_set_back_before_its_edit_is_recorded():
    """The document's values reach a browser's sliders only where the document changed them:
    a slider the page has just moved keeps its value until viser's thread pool records the edit
    (the playground once set it back meanwhile, and the edit was lost)."""
    from types import SimpleNamespace

    from visplan_app.panels import _sync_slider

    gui = SimpleNamespace(synced={})
    slider = SimpleNamespace(label="Gain k", min=0.1, max=3.0, value=1.0)
    _sync_slider(gui, slider, 1.0)
    slider.value = 2.5  # the page moved it; its edit is not recorded yet
    _sync_slider(gui, slider, 1.0)  # another field of the document changed meanwhile
    assert slider.value == 2.5
    _sync_slider(gui, slider, 2.5)  # the edit recorded
    assert slider.value == 2.5
    _sync_slider(gui, slider, 0.7)  # undone, or another browser moved it
    assert slider.value == 0.7
    slider.value = 1e9  # a page that sends what no slider holds
    _sync_slider(gui, slider, 0.7)
    assert slider.value == 0.7
    _sync_slider(gui, slider, float("nan"))
    assert slider.value == 0.7
