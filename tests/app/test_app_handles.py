"""Handles a hand can take: pose handles lifted off their drone models and apart from each
other, and the exact pose typed into the Objects folder, through a real server and a raw
websocket client (no browser)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import viser
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.app.conftest import settled_playground
from tests.app.test_app_hostile import connect as raw_connect
from visplan_app.layers import GIZMO_PX, HANDLE_APART_M, HANDLE_LIFT_M, handle_lift_m
from visplan_app.plan import ObjectRef
from visplan_app.server import Playground, wait_for


def connect(app: Playground):
    """A raw client whose scene has been drawn (its handles exist)."""
    raw, handle = raw_connect(app)
    assert wait_for(lambda: app.panels[handle.client_id].drawn_objects is not None, 30.0)
    return raw, handle


coordinate = st.floats(-3.0, 3.0).map(lambda v: round(v, 1))


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(coordinate, coordinate, st.sampled_from([0.5, 1.0, 1.5])), min_size=1, max_size=8))
def test_pose_handles_stand_above_their_poses_and_apart_from_each_other(points):
    placed: list[np.ndarray] = []
    for p in points:
        lift_m = handle_lift_m(np.asarray(p, dtype=float), placed)
        assert lift_m >= HANDLE_LIFT_M
        placed.append(np.asarray(p, dtype=float) + (0.0, 0.0, lift_m))
    gaps = [np.linalg.norm(a - b) for i, a in enumerate(placed) for b in placed[:i]]
    assert all(gap >= HANDLE_APART_M - 1e-9 for gap in gaps)


@pytest.fixture
def app(tmp_path):
    with settled_playground(tmp_path, "hw1_waypoints") as playground:
        yield playground


def test_coincident_start_and_goal_get_two_handles_over_their_models(app):
    raw, handle = connect(app)
    try:
        scene = app.panels[handle.client_id].scene
        doc = app.default_room.state.document()
        start, goal = scene.gizmos[ObjectRef("start")], scene.gizmos[ObjectRef("goal")]
        assert np.linalg.norm(np.subtract(doc["start"][:3], doc["goal"][:3])) < 0.1, "the scenario's start and goal coincide"
        assert np.linalg.norm(np.subtract(start.position, goal.position)) >= HANDLE_APART_M - 1e-9
        for target, pose in ((ObjectRef("start"), doc["start"]), (ObjectRef("goal"), doc["goal"])):
            node = scene.gizmos[target]
            assert np.allclose(node.position[:2], pose[:2]) and node.position[2] >= pose[2] + HANDLE_LIFT_M - 1e-9
            (x, y, z), yaw = scene.object_pose(target)
            assert np.allclose((x, y, z), pose[:3]) and math.isclose(yaw, pose[3], abs_tol=1e-6)
    finally:
        raw.close()


def test_a_typed_pose_moves_the_object_exactly_and_its_handle_in_every_browser(app):
    raw, handle = connect(app)
    other, other_handle = connect(app)
    try:
        app.edits.select(handle, "goal")
        gui = app.panels[handle.client_id].gui
        doc = app.default_room.state.document()
        assert [field.value for field in gui.pose[:3]] == pytest.approx([round(v, 3) for v in doc["goal"][:3]])
        app.edits.place(handle, "goal", (0.5, -0.25, 1.2, 90.0))
        assert wait_for(lambda: app.default_room.state.settled() and app.default_room.state.document()["goal"][:3] == [0.5, -0.25, 1.2], 60.0)
        assert app.default_room.state.document()["goal"][3] == pytest.approx(math.pi / 2)
        for h in (handle, other_handle):
            scene = app.panels[h.client_id].scene
            assert wait_for(lambda s=scene: np.allclose(s.object_pose(ObjectRef("goal"))[0], (0.5, -0.25, 1.2)), 10.0)
        assert app.default_room.state.published.error is None or "goal" in app.default_room.state.published.error

        first = app.default_room.state.document()["obstacles"][0]
        app.edits.select(handle, f"obstacle: {first['id']}")
        assert gui.pose[2].disabled and not gui.pose[3].disabled, "an obstacle's height is not its handle's"
        (x, y, _), _ = app.panels[handle.client_id].scene.object_pose(ObjectRef("obstacle", first["id"]))
        app.edits.place(handle, f"obstacle: {first['id']}", (x + 0.1, y, 0.0, 0.0))
        moved = np.asarray(first["polygon"]) + (0.1, 0.0)
        assert wait_for(lambda: app.default_room.state.settled() and np.allclose(app.default_room.state.document()["obstacles"][0]["polygon"], moved), 60.0)
    finally:
        raw.close()
        other.close()


def test_the_start_is_not_deleted_and_the_user_is_told(app):
    raw, handle = connect(app)
    try:
        before = app.default_room.state.document()
        app.edits.delete(handle, "start")
        assert handle.notes and "start" in handle.notes[-1][1]
        assert app.default_room.state.document() == before
    finally:
        raw.close()


def _whole(node) -> bool:
    """A transform gizmo with its arrows (not a grab target's square alone)."""
    return isinstance(node, viser.TransformControlsHandle) and not node.disable_axes


def test_only_the_chosen_object_has_whole_handles_and_taking_another_keeps_every_object_in_place(app):
    raw, handle = connect(app)
    try:
        scene = app.panels[handle.client_id].scene
        assert scene.gizmos and not any(_whole(node) for node in scene.gizmos.values()), "nothing chosen yet"
        for node in scene.gizmos.values():
            # A grab target: the gizmo's square in the floor's plane, of the same fixed screen size.
            assert isinstance(node, viser.TransformControlsHandle) and node.disable_rotations
            assert tuple(node.active_axes) == (True, True, False) and node.scale == GIZMO_PX
        assert not any(isinstance(ring, viser.TransformControlsHandle) for ring in scene.yaw_rings.values())
        for option, target in (("goal", ObjectRef("goal")), ("obstacle: crate", ObjectRef("obstacle", "crate"))):
            standing = {t: np.array(node.position) for t, node in scene.gizmos.items()}
            app.edits.select(handle, option)
            assert scene.chosen == target
            assert [t for t, node in scene.gizmos.items() if _whole(node)] == [target]
            rings = [t for t, ring in scene.yaw_rings.items() if isinstance(ring, viser.TransformControlsHandle)]
            assert rings == ([target] if target.kind == "goal" else [])
            for t, node in scene.gizmos.items():
                np.testing.assert_allclose(node.position, standing[t])
    finally:
        raw.close()
