"""Rooms: names, limits, where their files live, unloading an idle room and loading it back."""

from __future__ import annotations

import json
import os

import pytest

from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.rooms import DEFAULT_ROOM, RoomLimit, RoomLimits, Rooms, room_name
from visplan_app.state import SetValue
from visplan_app.worker import take_batch


@pytest.fixture
def doc() -> dict:
    return scenario_to_dict(load_bundled_scenario("default"))


def rooms_of(tmp_path, doc, **limits) -> Rooms:
    return Rooms(tmp_path, doc, RoomLimits(**limits), attach=lambda state: None, busy=lambda state: False)


@pytest.mark.parametrize("bad", ["", "a b", "../up", "x" * 33, "é", "a/b"])
def test_a_bad_room_name_is_refused_with_the_rule(bad):
    with pytest.raises(RoomLimit, match="letters, digits"):
        room_name(bad)


def test_each_room_has_its_own_folder_and_the_default_keeps_the_workdir(tmp_path, doc):
    rooms = rooms_of(tmp_path, doc)
    assert rooms.open(DEFAULT_ROOM).workdir == tmp_path
    alpha = rooms.open("alpha")
    assert alpha.workdir == tmp_path / "rooms" / "alpha" and (alpha.workdir / "scenarios").is_dir()
    assert rooms.open("alpha") is alpha
    assert alpha.state is not rooms.open(DEFAULT_ROOM).state


def test_past_the_room_limit_a_new_room_is_refused_with_the_open_ones(tmp_path, doc):
    rooms = rooms_of(tmp_path, doc, max_rooms=2)
    rooms.open("a")
    rooms.open("b")
    with pytest.raises(RoomLimit, match=r"2 rooms are open.*\(a, b\)"):
        rooms.open("c")
    rooms.open(DEFAULT_ROOM)


def test_past_the_browser_limit_a_browser_is_refused(tmp_path, doc):
    rooms = rooms_of(tmp_path, doc, max_browsers=2)
    rooms.admit(1)
    rooms.admit(2)
    with pytest.raises(RoomLimit, match="full: 2 browsers"):
        rooms.admit(3)
    rooms.forget(1)
    rooms.admit(3)


def test_an_idle_room_is_saved_unloaded_and_comes_back_with_its_history(tmp_path, doc):
    rooms = rooms_of(tmp_path, doc, idle_unload_s=10.0)
    room = rooms.open("alpha")
    rooms.enter(room, 5, follower=False)
    room.state.record(SetValue(("planner", "gain"), 1.6))
    with room.state.lock:
        take_batch(room.state)
    rooms.leave(room, 5)
    left_s = room.empty_since
    assert rooms.unload_idle(left_s + 5.0) == []
    assert rooms.unload_idle(left_s + 10.0) == ["alpha"]
    assert "alpha" not in rooms.loaded
    assert json.loads((room.workdir / "autosave.json").read_text())["planner"]["gain"] == 1.6
    back = rooms.open("alpha")
    assert back.state.doc["planner"]["gain"] == 1.6
    assert back.state.history.undo and back.state.history.undo[-1]["planner"]["gain"] == doc["planner"].get("gain", 1.0)


def test_a_room_with_a_browser_or_with_work_stays(tmp_path, doc):
    busy_rooms = Rooms(tmp_path, doc, RoomLimits(idle_unload_s=0.0), attach=lambda s: None, busy=lambda s: True)
    busy_rooms.open("a")
    assert busy_rooms.unload_idle() == []
    rooms = rooms_of(tmp_path, doc, idle_unload_s=0.0)
    room = rooms.open("b")
    rooms.enter(room, 1, follower=True)
    assert rooms.unload_idle() == []


def test_the_saved_listing_follows_the_folder_and_a_save(tmp_path, doc):
    room = rooms_of(tmp_path, doc).open("alpha")
    folder = room.workdir / "scenarios"
    assert room.saved() == []
    (folder / "one.json").write_text("{}")
    # A folder's time may not move between two writes close together: a save lists afresh.
    assert room.saved(fresh=True) == ["one.json"]
    (folder / "two.json").write_text("{}")
    changed_ns = folder.stat().st_mtime_ns + 1_000_000_000
    os.utime(folder, ns=(changed_ns, changed_ns))
    assert room.saved() == ["one.json", "two.json"]
    (folder / "two.json").unlink()
    os.utime(folder, ns=(changed_ns, changed_ns))
    assert room.saved() == ["one.json", "two.json"], "listed again only when the folder changed"
    assert room.saved(fresh=True) == ["one.json"]
