"""The edited document: rigid obstacle moves, object edits, workdir-confined file names."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st

from visplan.scenario import load_bundled_scenario, scenario_from_dict, scenario_to_dict
from visplan_app.plan import ObjectRef
from visplan_app.state import (
    AddObstacle,
    AddPoi,
    DeleteObject,
    History,
    MoveObject,
    ObstacleFrame,
    ReplaceDocument,
    SetHalfFov,
    SetValue,
    WorkdirError,
    apply_edit,
    half_fovs,
    obstacle_frames,
    saved_scenarios,
    scenario_file,
)


@pytest.fixture
def doc() -> dict:
    return scenario_to_dict(load_bundled_scenario("default"))


L_SHAPE = ((0.0, 0.0), (2.0, 0.0), (2.0, 0.5), (0.5, 0.5), (0.5, 1.5), (0.0, 1.5))


@given(
    x=st.floats(-3.0, 3.0),
    y=st.floats(-3.0, 3.0),
    yaw=st.floats(-math.pi, math.pi),
)
def test_placed_obstacle_is_the_same_shape_moved(x, y, yaw):
    frame = ObstacleFrame.of_polygon(L_SHAPE)
    original = shapely.Polygon(L_SHAPE)
    placed = shapely.Polygon(frame.placed(x, y, yaw))
    assert placed.area == pytest.approx(original.area, rel=1e-9)
    assert placed.length == pytest.approx(original.length, rel=1e-9)
    assert placed.centroid.x == pytest.approx(x, abs=1e-9)
    assert placed.centroid.y == pytest.approx(y, abs=1e-9)
    # The first edge points along +x in the frame, so once placed it points along yaw.
    p0, p1 = frame.placed(x, y, yaw)[:2]
    heading = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
    assert math.remainder(heading - yaw, 2.0 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_frame_at_its_own_origin_gives_the_polygon_back():
    frame = ObstacleFrame.of_polygon(L_SHAPE)
    back = frame.placed(*frame.origin_xy, 0.0)
    for (u, v), (p, q) in zip(back, L_SHAPE):
        assert u == pytest.approx(p, abs=1e-12) and v == pytest.approx(q, abs=1e-12)


def test_moving_an_obstacle_changes_only_its_polygon(doc):
    frames = obstacle_frames(doc)
    key = doc["obstacles"][0]["id"]
    ox, oy = frames[key].origin_xy
    edit = MoveObject(ObjectRef("obstacle", key), (ox + 1.0, oy - 0.5, 9.9), 0.3, final=True)
    new, rebuilt = apply_edit(doc, frames, edit)
    assert not rebuilt
    moved = shapely.Polygon(new["obstacles"][0]["polygon"])
    assert moved.centroid.x == pytest.approx(ox + 1.0) and moved.centroid.y == pytest.approx(oy - 0.5)
    assert new["obstacles"][1:] == doc["obstacles"][1:]
    assert {k: v for k, v in new.items() if k != "obstacles"} == {k: v for k, v in doc.items() if k != "obstacles"}
    assert doc == scenario_to_dict(load_bundled_scenario("default")), "apply_edit must not mutate its input"


def test_burst_of_moves_equals_its_last_move(doc):
    frames = obstacle_frames(doc)
    key = doc["obstacles"][1]["id"]
    ox, oy = frames[key].origin_xy
    moves = [MoveObject(ObjectRef("obstacle", key), (ox + 0.01 * i, oy, 0.0), 0.002 * i, final=False) for i in range(50)]
    replayed = doc
    for move in moves:
        replayed, _ = apply_edit(replayed, frames, move)
    last, _ = apply_edit(doc, frames, moves[-1])
    assert replayed == last


def test_start_goal_and_poi_moves(doc):
    frames = obstacle_frames(doc)
    new, _ = apply_edit(doc, frames, MoveObject(ObjectRef("start"), (-1.0, -2.0, 1.1), 0.25, True))
    assert new["start"] == [-1.0, -2.0, 1.1, 0.25]
    new, _ = apply_edit(new, frames, MoveObject(ObjectRef("goal"), (1.0, 2.0, 1.3), -0.5, True))
    assert new["goal"] == [1.0, 2.0, 1.3, -0.5]
    poi = doc["pois"][0]["id"]
    new, _ = apply_edit(new, frames, MoveObject(ObjectRef("poi", poi), (0.5, 3.2, 1.0), 0.0, True))
    assert new["pois"][0]["position"] == [0.5, 3.2, 1.0]


def test_goal_move_keeps_the_last_mission_goal_with_it(doc):
    doc["mission"] = [{"goal": list(doc["goal"]), "pois": [doc["pois"][0]["id"]]}]
    new, _ = apply_edit(doc, obstacle_frames(doc), MoveObject(ObjectRef("goal"), (1.0, 2.0, 1.3), -0.5, True))
    assert new["mission"][-1]["goal"] == new["goal"] == [1.0, 2.0, 1.3, -0.5]


def test_waypoint_move_changes_only_its_segment(doc):
    poi = doc["pois"][0]["id"]
    doc["mission"] = [{"goal": [-1.0, -2.0, 1.0, 1.0], "pois": [poi]}, {"goal": list(doc["goal"]), "pois": [poi]}]
    new, _ = apply_edit(doc, {}, MoveObject(ObjectRef("mission", "0"), (-1.5, -2.5, 1.1), 1.2, True))
    assert new["mission"][0]["goal"] == [-1.5, -2.5, 1.1, 1.2]
    assert new["mission"][1] == doc["mission"][1] and new["goal"] == doc["goal"]


def test_no_move_changes_the_document_it_starts_from_and_each_shares_what_it_leaves(doc):
    poi = doc["pois"][0]["id"]
    doc["mission"] = [{"goal": [-1.0, -2.0, 1.0, 1.0], "pois": [poi]}, {"goal": list(doc["goal"]), "pois": [poi]}]
    frames = obstacle_frames(doc)
    obstacle = doc["obstacles"][0]["id"]
    moves = [
        MoveObject(ObjectRef("obstacle", obstacle), (0.3, 0.2, 0.0), 0.4, False),
        MoveObject(ObjectRef("poi", poi), (0.5, 3.2, 1.0), 0.0, False),
        MoveObject(ObjectRef("start"), (-1.0, -2.0, 1.1), 0.25, False),
        MoveObject(ObjectRef("goal"), (1.0, 2.0, 1.3), -0.5, False),
        MoveObject(ObjectRef("mission", "0"), (-1.5, -2.5, 1.1), 1.2, False),
    ]
    for move in moves:
        before = copy.deepcopy(doc)
        new, _ = apply_edit(doc, frames, move)
        assert doc == before, f"{move.target} changed the document it was applied to"
        assert new != doc
        # The history holds every document: what a move did not touch is the same object.
        assert new["camera"] is doc["camera"] and new["planner"] is doc["planner"]
        if move.target.kind != "obstacle":
            assert new["obstacles"] is doc["obstacles"]


def test_add_and_delete_objects_keep_the_document_loadable(doc):
    frames = obstacle_frames(doc)
    new, rebuilt = apply_edit(doc, frames, AddObstacle())
    assert rebuilt and len(new["obstacles"]) == len(doc["obstacles"]) + 1
    added = new["obstacles"][-1]["id"]
    assert added in frames and added not in {o["id"] for o in doc["obstacles"]}
    new, _ = apply_edit(new, frames, AddPoi())
    assert len(new["pois"]) == 2 and new["pois"][1]["tag_id"] != new["pois"][0]["tag_id"]
    scenario_from_dict(new)
    new, _ = apply_edit(new, frames, DeleteObject(ObjectRef("obstacle", added)))
    assert added not in frames and [o["id"] for o in new["obstacles"]] == [o["id"] for o in doc["obstacles"]]
    new, _ = apply_edit(new, frames, DeleteObject(ObjectRef("poi", new["pois"][1]["id"])))
    assert new["pois"] == doc["pois"]


def test_a_poi_added_to_a_mission_is_watched_by_no_leg_and_the_mission_still_plans():
    from visplan_app.plan import compute_plan

    doc = scenario_to_dict(load_bundled_scenario("hw1_waypoints"))
    new, _ = apply_edit(doc, obstacle_frames(doc), AddPoi())
    added = new["pois"][-1]["id"]
    assert [leg["pois"] for leg in new["mission"]] == [leg["pois"] for leg in doc["mission"]]
    assert all(added not in leg["pois"] for leg in new["mission"])
    plan = compute_plan(new, 1)
    assert plan.reached and all(added not in watched for watched in plan.active)


def test_half_fov_slider_keeps_the_pinhole_and_the_other_axis(doc):
    assert "intrinsics" in doc["camera"]
    h0, v0 = half_fovs(doc["camera"])
    new, _ = apply_edit(doc, {}, SetHalfFov("h", 0.5))
    assert new["camera"]["intrinsics"] == doc["camera"]["intrinsics"]
    assert half_fovs(new["camera"]) == (0.5, pytest.approx(v0))
    scn = scenario_from_dict(new)
    assert scn.camera.half_fov_h == pytest.approx(0.5) and scn.camera.half_fov_v == pytest.approx(v0)
    assert h0 == pytest.approx(load_bundled_scenario("default").camera.half_fov_h)


def test_set_value_and_replace(doc):
    new, _ = apply_edit(doc, {}, SetValue(("planner", "mu"), 0.08))
    assert new["planner"]["mu"] == 0.08
    new, _ = apply_edit(new, {}, SetValue(("input_bounds", 3), 0.4))
    assert new["input_bounds"][3] == 0.4
    other = scenario_to_dict(load_bundled_scenario("fig6_fov45"))
    frames = {}
    replaced, rebuilt = apply_edit(new, frames, ReplaceDocument(copy.deepcopy(other), "preset"))
    assert rebuilt and replaced == other and set(frames) == {o["id"] for o in other["obstacles"]}


@pytest.mark.parametrize(
    "name",
    ["../escape", "..", "/etc/passwd", "a/b", "a\\b", ".hidden", "", "   ", "x\x00y", "../../autosave"],
)
def test_scenario_file_rejects_paths_that_leave_the_folder(tmp_path, name):
    with pytest.raises(WorkdirError):
        scenario_file(tmp_path, name)


@given(st.text(min_size=1, max_size=30))
def test_scenario_file_never_resolves_outside(name):
    workdir = Path("/tmp/visplan-workdir-check")
    try:
        path = scenario_file(workdir, name)
    except WorkdirError:
        return
    assert path.parent == (workdir / "scenarios").resolve()
    assert path.suffix == ".json"


def test_symlink_out_of_the_folder_is_rejected_and_not_listed(tmp_path):
    folder = tmp_path / "scenarios"
    folder.mkdir()
    outside = tmp_path / "secret.json"
    outside.write_text("{}")
    (folder / "link.json").symlink_to(outside)
    (folder / "mine.json").write_text("{}")
    with pytest.raises(WorkdirError):
        scenario_file(tmp_path, "link.json")
    assert saved_scenarios(tmp_path) == ["mine.json"]
    assert scenario_file(tmp_path, "mine") == (folder / "mine.json").resolve()


def test_history_makes_one_step_of_a_drag_and_of_a_quick_run_on_one_field(doc):
    history = History()
    crate = ObjectRef("obstacle", doc["obstacles"][0]["id"])
    docs = [dict(doc, name=f"v{i}") for i in range(6)]
    history.changed(docs[0], MoveObject(crate, (0.0, 0.0, 0.0), 0.0, False), 0.0)
    history.changed(docs[1], MoveObject(crate, (0.1, 0.0, 0.0), 0.0, True), 0.1)
    history.changed(docs[2], SetValue(("planner", "gain"), 1.0), 5.0)
    history.changed(docs[3], SetValue(("planner", "gain"), 1.1), 5.5)
    history.changed(docs[4], SetValue(("planner", "gain"), 1.2), 7.0)
    assert history.undo == [docs[0], docs[2], docs[4]]
    assert history.step(docs[5], back=True) == docs[4]
    assert history.redo == [docs[5]]
    history.changed(docs[4], AddPoi(), 8.0)
    assert history.redo == [], "a new action drops what was undone"
    assert History.from_json(history.to_json()).undo == history.undo
    assert History.from_json("garbage").undo == []
