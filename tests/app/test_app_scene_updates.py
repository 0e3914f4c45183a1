"""A re-plan updates the scene in place: the nodes a browser has are updated, not removed and
added again; the nodes that did not change are not sent; a room layer no browser shows is not
computed at all; followers are sent the room's nodes built once.

Read from the messages raw websocket clients receive (``tests.browser.rawclient``), not from
the server's own bookkeeping.
"""

from __future__ import annotations

import time

import pytest

from tests.browser.rawclient import RawClient
from visplan_app.layers import LAYERS
from visplan_app.plan import ObjectRef
from visplan_app.server import Playground, wait_for
from visplan_app.state import MoveObject, SetValue

CREATES = {"LineSegmentsMessage", "MeshMessage", "PointCloudMessage", "FrameMessage"}
TITLE = {layer.name: layer.title for layer in LAYERS}


def _panels_of(app: Playground, room: str, count: int) -> list:
    assert wait_for(lambda: len([p for p in app.panels.values() if p.room is not None and p.room.name == room]) == count, 60.0)
    return [p for p in app.panels.values() if p.room is not None and p.room.name == room]


def _drawn(app: Playground, room: str, panels: list, plan_before=None) -> object:
    state = app.room(room).state
    assert wait_for(lambda: state.settled() and state.published.plan is not plan_before, 120.0), state.published.error
    plan = state.published.plan
    assert wait_for(lambda: all(p.drawn_plan is plan and p.view_plan is plan for p in panels), 60.0)
    return plan


def _after(client: RawClient, mark: int, prefix: str) -> list[tuple[str, str]]:
    with client.lock:
        return [(kind, name) for kind, name in client.log[mark:] if isinstance(name, str) and name.startswith(prefix)]


def _settle(clients: list[RawClient], quiet_s: float = 0.5, timeout_s: float = 30.0) -> None:
    """Until no client has received anything for ``quiet_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        counts = [c.received for c in clients]
        time.sleep(quiet_s)
        if counts == [c.received for c in clients]:
            return
    raise AssertionError("the clients kept receiving")


def test_a_replan_updates_the_nodes_in_place_and_sends_nothing_for_unchanged_layers(app):
    client = RawClient(app.port, "?room=inplace")
    try:
        (panel,) = _panels_of(app, "inplace", 1)
        first = _drawn(app, "inplace", [panel])
        assert wait_for(lambda: any(name == "/layers/trajectory/path" for _, name in client.log), 30.0)
        _settle([client])
        mark = len(client.log)
        # A gain changes the flight, not the geometry: regions and virtual obstacles stay.
        app.room("inplace").state.record(SetValue(("planner", "gain"), 1.3))
        second = _drawn(app, "inplace", [panel], first)
        assert second.state.shape != first.state.shape or (second.state != first.state).any()
        _settle([client])
        trajectory = _after(client, mark, "/layers/trajectory/")
        assert ("SceneNodeUpdateMessage", "/layers/trajectory/path") in trajectory, trajectory
        assert not [m for m in trajectory if m[0] in CREATES or m[0] == "RemoveSceneNodeMessage"], trajectory
        for unchanged in ("/layers/regions/", "/layers/virtual/"):
            assert _after(client, mark, unchanged) == [], f"{unchanged} was sent although it did not change"
        # The browser's own layers at its step moved with the plan, in place too.
        field = _after(client, mark, "/layers/field/")
        assert field and not [m for m in field if m[0] in CREATES or m[0] == "RemoveSceneNodeMessage"], field
    finally:
        client.close()


def test_a_room_layer_no_browser_shows_is_not_computed_and_is_drawn_once_one_does(app):
    clients = [RawClient(app.port, "?room=quiet") for _ in range(2)]
    try:
        panels = _panels_of(app, "quiet", 2)
        first = _drawn(app, "quiet", panels)
        for client in clients:
            assert wait_for(lambda c=client: TITLE["regions"] in c.controls, 30.0)
            client.set_control(TITLE["regions"], False)
        assert wait_for(lambda: all(not app.views.layers(p.client.client_id)["regions"] for p in panels), 30.0)
        _settle(clients)
        marks = [len(c.log) for c in clients]
        state = app.room("quiet").state
        crate = state.document()["obstacles"][0]
        x, y = (sum(v[i] for v in crate["polygon"]) / len(crate["polygon"]) for i in (0, 1))
        state.record(MoveObject(ObjectRef("obstacle", "crate"), (x + 0.1, y, 0.0), 0.0, final=True))
        plan = _drawn(app, "quiet", panels, first)
        _settle(clients)
        assert ("nodes", "regions") not in plan.drawing, "a layer no browser shows was computed"
        assert ("nodes", "trajectory") in plan.drawing
        for client, mark in zip(clients, marks):
            assert _after(client, mark, "/layers/regions/") == []
            assert _after(client, mark, "/layers/trajectory/")
        clients[0].set_control(TITLE["regions"], True)
        assert wait_for(lambda: ("nodes", "regions") in plan.drawing, 30.0)
        assert wait_for(lambda: _after(clients[0], marks[0], "/layers/regions/poi_"), 30.0)
        _settle(clients)
        assert _after(clients[1], marks[1], "/layers/regions/") == [], "the browser with the layer off got it too"
    finally:
        for client in clients:
            client.close()


def test_followers_get_the_teachers_plan_in_the_same_messages_built_once(app):
    teacher = RawClient(app.port, "?room=lesson")
    followers = [RawClient(app.port, f"?room=pupil{i}&follow=lesson") for i in range(3)]
    everyone = [teacher, *followers]
    try:
        panels = _panels_of(app, "lesson", 4)
        first = _drawn(app, "lesson", panels)
        _settle(everyone)
        marks = [len(c.log) for c in everyone]
        app.room("lesson").state.record(SetValue(("planner", "gain"), 0.9))
        plan = _drawn(app, "lesson", panels, first)
        _settle(everyone)
        room_nodes = plan.drawing.get(("nodes", "trajectory"), lambda: pytest.fail("the trajectory's nodes were not built"))
        assert [node.name for node in room_nodes] == ["/layers/trajectory/path", "/layers/trajectory/ground_track"]
        sent = [_after(c, m, "/layers/") for c, m in zip(everyone, marks)]
        assert all(s == sent[0] for s in sent), "every browser of the room gets the same layer messages"
        assert ("SceneNodeUpdateMessage", "/layers/trajectory/path") in sent[0]
    finally:
        for client in everyone:
            client.close()
