"""The app's handlers with a browser-less client: presets, save/load inside the room's folder,
download, and rooms: independent, followed read-only, forked."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tests.browser.rawclient import RawClient
from tests.browser.support import free_port
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app import edits
from visplan_app.browsers import read_only_text
from visplan_app.network import page_query
from visplan_app.plan import ObjectRef
from visplan_app.rooms import RoomLimit, RoomLimits
from visplan_app.server import Playground, wait_for
from visplan_app.state import scenario_file, suggested_file_name


class Handle:
    """Stands in for a browser's ClientHandle in direct handler calls: its id, and what the app
    sends it (downloads, notifications)."""

    def __init__(self, client_id: int):
        self.client_id = client_id
        self.files: list[tuple[str, bytes]] = []
        self.notes: list[tuple[str, str]] = []

    def send_file_download(self, filename, content, save_immediately=False):
        self.files.append((filename, content))

    def add_notification(self, title, body, **_):
        self.notes.append((title, body))


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    doc = scenario_to_dict(load_bundled_scenario("default"))
    playground = Playground(doc, tmp_path_factory.mktemp("workdir"), port=free_port(), limits=RoomLimits(max_rooms=5))
    assert wait_for(lambda: playground.default_room.state.settled(), 120.0)
    yield playground
    playground.stop()


def connect(app, query: str = "") -> tuple[RawClient, Handle]:
    known = set(app.panels)
    raw = RawClient(app.port, query)
    assert wait_for(lambda: set(app.panels) - known and app.panels[max(set(app.panels) - known)].room is not None, 60.0)
    return raw, Handle(max(set(app.panels) - known))


@pytest.fixture(scope="module")
def browser(app):
    raw, handle = connect(app)
    yield handle
    raw.close()


def test_the_page_query_names_the_room_and_the_followed_room():
    assert page_query("?room=alice&follow=teacher") == ("alice", "teacher")
    assert page_query("") == (None, None) and page_query(None) == (None, None)
    assert page_query("?room=") == (None, None)


def test_save_and_load_stay_inside_the_scenarios_folder(app, browser):
    app.edits.save_file(browser, "mine")
    saved = app.workdir / "scenarios" / "mine.json"
    assert json.loads(saved.read_text()) == app.default_room.state.document()
    assert browser.notes[-1][0] == "Saved"
    for name in ("../evil", "/tmp/evil.json", "..\\evil"):
        app.edits.save_file(browser, name)
        assert browser.notes[-1][0] == "Save failed"
    assert not (app.workdir / "evil.json").exists() and not (app.workdir.parent / "evil.json").exists()
    assert sorted(p.name for p in (app.workdir / "scenarios").iterdir()) == ["mine.json"]
    app.edits.load_file(browser, "../autosave")
    assert browser.notes[-1][0] == "Load failed"
    gui = app.panels[browser.client_id].gui
    assert "saved" in gui.saved.label.lower() and "mine.json" in gui.saved.options


def test_save_asks_before_it_overwrites_and_a_failed_write_shows_no_server_path(app, browser, monkeypatch):
    target = app.workdir / "scenarios" / "twice.json"
    app.edits.save_file(browser, "twice")
    assert browser.notes[-1][0] == "Saved" and json.loads(target.read_text()) == app.default_room.state.document()
    target.write_text("{}")
    app.edits.save_file(browser, "twice")
    title, body = browser.notes[-1]
    assert title == "Overwrite?" and "scenarios/twice.json exists" in body and "press Save again" in body
    assert target.read_text() == "{}", "nothing is overwritten on the first Save"
    app.edits.save_file(browser, "twice")
    assert browser.notes[-1][0] == "Saved" and json.loads(target.read_text()) == app.default_room.state.document()
    target.write_text("{}")
    monkeypatch.setattr(edits, "OVERWRITE_WINDOW_S", 0.0)
    app.edits.save_file(browser, "twice")
    app.edits.save_file(browser, "twice")
    assert browser.notes[-1][0] == "Overwrite?" and target.read_text() == "{}", "a late second Save asks again"
    monkeypatch.undo()
    (app.workdir / "scenarios" / "folder.json").mkdir()
    app.edits.save_file(browser, "folder")
    app.edits.save_file(browser, "folder")
    title, body = browser.notes[-1]
    assert title == "Save failed" and body.startswith("scenarios/folder.json: ")
    assert str(app.workdir) not in body and ".tmp" not in body and "Errno" not in body


def test_the_file_name_follows_the_loaded_scenario_in_each_browser(app, browser):
    raw, other = connect(app, "?room=names")
    try:
        gui, other_gui = app.panels[browser.client_id].gui, app.panels[other.client_id].gui
        assert wait_for(lambda: other_gui.file_name.value == "default", 30.0)
        app.edits.preset(browser, "fig6_fov45")
        name = scenario_to_dict(load_bundled_scenario("fig6_fov45"))["name"]
        assert wait_for(lambda: gui.file_name.value == suggested_file_name({"name": name}), 60.0)
        assert other_gui.file_name.value == "default", "another room's browser keeps its own name"
        other_gui.file_name.value = "my_copy"
        app.edits.preset(other, "default")
        assert wait_for(lambda: app.room("names").state.settled(), 60.0)
        assert other_gui.file_name.value == "my_copy", "the same scenario name leaves a typed name alone"
    finally:
        raw.close()
        app.edits.preset(browser, "default")
        assert wait_for(lambda: app.default_room.state.document()["name"] == "default" and app.default_room.state.settled(), 120.0)


@pytest.mark.parametrize(
    ("name", "stem"),
    [("default", "default"), ("fig 6: FoV 45°", "fig_6__FoV_45"), ("-lead", "lead"), ("", "scenario"), ("___", "scenario"),
     ("x" * 200, "x" * 64)],
)
def test_suggested_file_names_are_names_the_save_accepts(name, stem, tmp_path):
    assert suggested_file_name({"name": name}) == stem
    assert scenario_file(tmp_path, stem).name == f"{stem}.json"


def test_load_replaces_the_scenario_of_the_room(app, browser):
    other = scenario_to_dict(load_bundled_scenario("fig6_fov45"))
    (app.workdir / "scenarios" / "other.json").write_text(json.dumps(other))
    app.edits.load_file(browser, "other")
    assert wait_for(lambda: app.default_room.state.document()["name"] == other["name"] and app.default_room.state.settled(), 120.0)
    assert app.default_room.state.published.plan.scenario.name == other["name"]
    app.edits.preset(browser, "default")
    assert wait_for(lambda: app.default_room.state.document()["name"] == "default" and app.default_room.state.settled(), 120.0)


def test_a_broken_file_is_refused_with_its_field(app, browser):
    bad = scenario_to_dict(load_bundled_scenario("default"))
    bad["pois"][0]["position"] = ["high", 0, 1]
    (app.workdir / "scenarios" / "bad.json").write_text(json.dumps(bad))
    before = app.default_room.state.document()
    app.edits.load_file(browser, "bad")
    title, body = browser.notes[-1]
    assert title == "Load failed" and "pois[0].position" in body
    assert app.default_room.state.document() == before


def test_download_sends_the_current_scenario_as_json(app, browser):
    app.edits.download(browser)
    filename, content = browser.files[-1]
    assert filename == "default.json"
    assert json.loads(content) == app.default_room.state.document()


CRATE = "/objects/obstacle_crate"


def test_rooms_follow_and_fork(app):
    teacher, teacher_handle = connect(app, "?room=teacher")
    other, _ = connect(app, "?room=other")
    follower, follower_handle = connect(app, "?room=student&follow=teacher")
    try:
        room_t, room_o = app.room("teacher"), app.room("other")
        assert wait_for(lambda: room_t.state.settled() and room_o.state.settled(), 120.0)
        panel_f = app.panels[follower_handle.client_id]
        assert panel_f.following and panel_f.room is room_t and panel_f.home == "student"
        assert wait_for(lambda: teacher.has_gizmo(CRATE) and follower.has_gizmo(CRATE), 60.0)
        other_plan, other_doc = room_o.state.published.plan, room_o.state.document()

        # A follower's drag of an object's grab target is refused, said next to the object and undone.
        crate = ObjectRef("obstacle", "crate")
        at = np.array(panel_f.scene.gizmos[crate].position)
        teacher_doc = room_t.state.document()
        follower.drag(CRATE, at + (0.0, 0.45, 0.0), phase="start")
        follower.drag(CRATE, at + (0.0, 0.45, 0.0), phase="end")
        assert wait_for(lambda: panel_f.scene.notice_label is not None, 30.0)
        assert panel_f.scene.notice_label.text.endswith(read_only_text("teacher"))
        assert panel_f.scene.notice_label.name.startswith("/objects/obstacle_crate/")
        assert wait_for(lambda: np.allclose(panel_f.scene.gizmos[crate].position, at), 30.0), "put back"
        assert room_t.state.document() == teacher_doc

        teacher.drag(CRATE, (0.0, 0.45, 1.0), phase="start")
        teacher.drag(CRATE, (0.0, 0.45, 1.0), phase="end")
        assert wait_for(lambda: room_t.state.settled() and room_t.state.document() != other_doc, 120.0)
        # The follower is drawn the teacher's new plan; the other room did not move.
        assert wait_for(lambda: panel_f.drawn_plan is room_t.state.published.plan, 30.0)
        assert room_o.state.published.plan is other_plan and room_o.state.document() == other_doc

        # A follower's edit is refused; a fork copies the room and is its own afterwards.
        app.edits.add_obstacle(follower_handle)
        assert follower_handle.notes[-1][0] == "Read-only"
        app.edits.fork(follower_handle)
        room_s = app.room("student")
        assert wait_for(lambda: room_s.state.settled() and room_s.state.document() == room_t.state.document(), 120.0)
        assert not panel_f.following and panel_f.room is room_s
        assert wait_for(lambda: follower.has_gizmo(CRATE), 60.0)
        forked = room_s.state.document()
        teacher.drag(CRATE, (0.0, 0.5, 1.0), phase="end")
        assert wait_for(lambda: room_t.state.settled() and room_t.state.document() != forked, 120.0)
        assert room_s.state.document() == forked
        assert (app.rooms.folder("student") / "autosave.json").is_file()
    finally:
        for raw in (teacher, other, follower):
            raw.close()


def test_past_the_room_limit_a_browser_is_told_and_stays_where_it_is(app, browser):
    with pytest.raises(RoomLimit):
        for i in range(10):
            app.room(f"fill{i}")
    app.edits.join(browser, "one-too-many")
    title, body = browser.notes[-1]
    assert title == "Room" and "rooms are open, the limit" in body
    assert app.panels[browser.client_id].room.name == "default"


def test_past_the_room_limit_a_new_page_stays_out_of_every_room_with_try_again(app):
    """A page whose room cannot be opened is not put into the default room (every student past
    the limit would edit one scenario): it is in no room, says why, and offers *Try again*."""
    known = set(app.panels)
    raw = RawClient(app.port, "?room=late-student")
    try:
        assert wait_for(lambda: set(app.panels) - known and "rooms are open" in app.panels[max(set(app.panels) - known)].gui.status.content, 60.0)
        panel = app.panels[max(set(app.panels) - known)]
        assert panel.room is None and panel.gui.try_again.visible
        assert "Try again" in panel.gui.status.content and "rooms are open" in panel.gui.room_status.content
        assert all(panel.client.client_id not in room.browsers for room in app.rooms.loaded.values())
        app.enter_home(panel.client)
        assert panel.room is None and panel.gui.try_again.visible, "still full"
        # A room is freed: Try again enters the page's own room.
        assert app.rooms.unload_idle(now_s=time.monotonic() + 1e6)
        app.enter_home(panel.client)
        assert panel.room is not None and panel.room.name == "late-student" and not panel.gui.try_again.visible
    finally:
        raw.close()
