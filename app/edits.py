"""The GUI's handlers: each records an edit in the browser's room (or refuses it, saying why);
the planners and the view thread draw what follows. Every handler takes the browser's
``viser.ClientHandle`` first."""

from __future__ import annotations

import json
import math
import time
from typing import TYPE_CHECKING

import numpy as np
import viser

from visplan.scenario import ScenarioError, load_bundled_scenario, load_scenario, scenario_to_dict

from .browsers import Panel, notify, read_only_text, show_selected
from .framing import frame_panel, workspace_box
from .panels import FOV_RANGE_DEG, clamped, edit_range, object_options
from .plan import InvalidEdit, ObjectRef, baseline_names, parse_document
from .rooms import RoomLimit
from .state import (
    AddObstacle,
    AddPoi,
    DeleteObject,
    MoveObject,
    Redo,
    ReplaceDocument,
    SetBaseline,
    SetHalfFov,
    SetValue,
    Undo,
    WorkdirError,
    saved_scenarios,
    scenario_file,
    suggested_file_name,
    write_json,
)

if TYPE_CHECKING:
    from .server import Playground


#: A second Save of the same existing file within this long overwrites it (s).
OVERWRITE_WINDOW_S = 10.0


class EditHandlers:
    """The handlers a browser's GUI calls (:func:`visplan_app.panels.make_client_gui`) and the
    scene's drag callback (:meth:`moved`)."""

    def __init__(self, app: Playground):
        self.app = app

    # ------------------------------------------------------- handlers (record)
    def _in_room(self, client: viser.ClientHandle) -> Panel | None:
        """The browser's panel while it shows a room."""
        panel = self.app.panels.get(client.client_id)
        return panel if panel is not None and panel.room is not None else None

    def _editing(self, client: viser.ClientHandle) -> Panel | None:
        """The browser's panel if it may edit the room it shows, or ``None`` (a follower is told why)."""
        panel = self._in_room(client)
        if panel is not None and panel.following:
            assert panel.room is not None
            notify(client, "Read-only", read_only_text(panel.room.name))
            return None
        return panel

    def _record(self, client: viser.ClientHandle, edit) -> None:
        panel = self._editing(client)
        if panel is not None:
            assert panel.room is not None
            panel.room.state.record(edit)

    def moved(
        self,
        target: ObjectRef,
        client: viser.ClientHandle,
        position_m: tuple[float, float, float],
        yaw_rad: float,
        final: bool,
        typed: bool = False,
    ) -> None:
        """A browser moved an object's handle, or ``typed`` its pose (then its own handle is
        moved too, not only the other browsers'): record the move."""
        panel = self._in_room(client)
        if panel is None or panel.room is None:
            return
        if panel.following:
            self._refuse_drag(panel, target, final)
            return
        panel.selected = target
        if not typed:
            panel.handled = True
        # viser passes on whatever pose the page sends: a non-finite one is dropped, and a
        # position is held inside the workspace (where every object of a scenario must be).
        position = np.asarray(position_m, dtype=float)
        box = workspace_box(panel.room.state.published.doc)
        if box is None or position.shape != (3,) or not (np.all(np.isfinite(position)) and math.isfinite(yaw_rad)):
            return
        x, y, z = (float(v) for v in np.clip(position, box[0], box[1]))
        mover = None if typed else client.client_id
        self._record(client, MoveObject(target, (x, y, z), float(yaw_rad), final, mover))
        if final:
            # A press on an object's grab target takes it (once released: its handle is redrawn).
            self._take(panel, target)

    def _refuse_drag(self, panel: Panel, target: ObjectRef, final: bool) -> None:
        """A follower dragged an object's grab target: say next to the object that the room is
        read-only, and once the mouse is released put the object back where the room has it."""
        room = panel.room
        if room is None:
            return
        if final:
            with panel.lock:
                panel.drawn_objects = None
            self.app.sync.sync(panel)
            notify(panel.client, "Read-only", read_only_text(room.name))
        with panel.lock, panel.client.atomic():
            if panel.room is room:
                panel.scene.show_notice(target, read_only_text(room.name))

    def _take(self, panel: Panel, target: ObjectRef | None) -> None:
        """Draw the handles of ``target`` whole in this browser, the other objects' as grab targets."""
        room = panel.room
        if room is None:
            return
        with room.state.lock:
            doc, frames = room.state.published.doc, room.state.published.frames
        with panel.lock, panel.client.atomic():
            if panel.room is not room or not panel.scene.take(target, doc, frames):
                return
            # The error's label went with the old handles.
            panel.drawn_status = None
        self.app.sync.sync(panel)

    def preset(self, client: viser.ClientHandle, name: str) -> None:
        # The dropdown's value is whatever the page sends: only a bundled name is looked up.
        if name not in self.app.presets:
            notify(client, "Preset", "choose one of the bundled scenarios")
            return
        try:
            doc = scenario_to_dict(load_bundled_scenario(name))
        except ScenarioError as error:
            notify(client, "Preset", str(error))
            return
        self._record(client, ReplaceDocument(doc, f"preset {name}"))

    def load_file(self, client: viser.ClientHandle, name: str) -> None:
        panel = self._editing(client)
        if panel is None or panel.room is None:
            return
        try:
            path = scenario_file(panel.room.workdir, name)
            if path.name not in saved_scenarios(panel.room.workdir):
                raise WorkdirError(f"file name {path.name!r}: choose one of the saved scenarios of this room")
            doc = scenario_to_dict(load_scenario(path))
        except (WorkdirError, ScenarioError) as error:
            notify(client, "Load failed", str(error))
            return
        self._record(client, ReplaceDocument(doc, f"scenarios/{path.name}"))

    def save_file(self, client: viser.ClientHandle, name: str) -> None:
        panel = self._editing(client)
        if panel is None or panel.room is None:
            return
        room = panel.room
        doc = room.state.document()
        try:
            path = scenario_file(room.workdir, name)
            parse_document(doc)
            now_s = time.monotonic()
            confirmed = panel.overwrite is not None and panel.overwrite[0] == path.name and now_s <= panel.overwrite[1]
            if path.exists() and not confirmed:
                panel.overwrite = (path.name, now_s + OVERWRITE_WINDOW_S)
                notify(
                    client,
                    "Overwrite?",
                    f"scenarios/{path.name} exists: press Save again within {OVERWRITE_WINDOW_S:g} s to overwrite it, "
                    "or change the file name",
                    color="yellow",
                )
                return
            panel.overwrite = None
            write_json(path, doc)
        except WorkdirError as error:
            notify(client, "Save failed", str(error))
            return
        except OSError as error:
            # The browser's user gets the reason, not the server's folders or temporary names.
            notify(client, "Save failed", f"scenarios/{path.name}: {error.strerror or type(error).__name__}")
            return
        except InvalidEdit as error:
            notify(client, "Save failed", f"the scenario is not valid: {error.message}")
            return
        saved = room.saved(fresh=True)
        for client_id in room.browsers:
            other = self.app.panels.get(client_id)
            if other is not None:
                other.gui.saved.options = saved
        notify(client, "Saved", f"scenarios/{path.name}", color="green")

    def download(self, client: viser.ClientHandle) -> None:
        panel = self._in_room(client)
        if panel is None or panel.room is None:
            return
        doc = panel.room.state.document()
        client.send_file_download(f"{suggested_file_name(doc)}.json", json.dumps(doc, indent=2).encode("utf-8"), save_immediately=True)

    def add_obstacle(self, client: viser.ClientHandle) -> None:
        self._record(client, AddObstacle())

    def add_poi(self, client: viser.ClientHandle) -> None:
        panel = self.app.panels.get(client.client_id)
        room = panel.room if panel is not None and not panel.following else None
        if room is not None and room.state.document().get("mission"):
            notify(
                client,
                "PoI added",
                "the new PoI is watched by no leg of the mission (its legs keep the PoIs they list); "
                "the scenario file's mission names the PoIs of each leg",
                color="yellow",
            )
        self._record(client, AddPoi())

    def _chosen(self, panel: Panel, option: str) -> ObjectRef | None:
        """The room's object the Object dropdown names, if it is one of them now."""
        assert panel.room is not None
        choices = object_options(panel.room.state.document())
        return next((ref for ref, text in choices.items() if text == option), None)

    def delete(self, client: viser.ClientHandle, option: str) -> None:
        """Delete the obstacle or PoI the Object dropdown names (``"obstacle: ID"``), if it is
        one of the room's objects now; the start and the goals are not deleted."""
        panel = self._in_room(client)
        if panel is None or panel.room is None:
            return
        target = self._chosen(panel, option)
        if target is None:
            return
        if target.kind not in ("obstacle", "poi"):
            notify(client, "Delete", f"the {option} is not deleted: move it instead")
            return
        self._record(client, DeleteObject(target))

    def select(self, client: viser.ClientHandle, option: str) -> None:
        """Take the object the Object dropdown names (its handles drawn whole; none for no
        object) and show its pose in the pose fields."""
        panel = self._in_room(client)
        if panel is None or panel.room is None:
            return
        target = self._chosen(panel, option)
        self._take(panel, target)
        if target is not None:
            with panel.lock:
                panel.selected = target
                show_selected(panel)

    def place(self, client: viser.ClientHandle, option: str, pose: tuple[float, float, float, float]) -> None:
        """Put the object the Object dropdown names at a typed pose (``x, y, z`` in m, yaw in
        degrees), as a released drag would; this browser's handle moves there too."""
        panel = self._editing(client)
        if panel is None or panel.room is None:
            return
        target = self._chosen(panel, option)
        if target is None:
            notify(client, "Apply pose", "choose an object first")
            return
        x, y, z, yaw_deg = pose
        self.moved(target, client, (x, y, z), math.radians(yaw_deg), True, typed=True)

    def set_value(self, client: viser.ClientHandle, path: tuple, value) -> None:
        """Set a field that a slider edits, held to the slider's range (a page may send any
        number); a field no slider edits, or a value that is not a finite number, is ignored."""
        bounds = edit_range(path)
        value = None if bounds is None else clamped(value, *bounds)
        if value is not None:
            self._record(client, SetValue(path, value))

    def set_half_fov(self, client: viser.ClientHandle, axis: str, value_rad: float) -> None:
        lo, hi = (math.radians(v) for v in FOV_RANGE_DEG)
        value = clamped(value_rad, lo, hi)
        if axis in ("h", "v") and value is not None:
            self._record(client, SetHalfFov(axis, value))

    def set_baseline(self, client: viser.ClientHandle, planner: str | None) -> None:
        if planner is None or planner in baseline_names():
            self._record(client, SetBaseline(planner))

    def undo(self, client: viser.ClientHandle) -> None:
        self._record(client, Undo())

    def redo(self, client: viser.ClientHandle) -> None:
        self._record(client, Redo())

    def enter_home(self, client: viser.ClientHandle) -> None:
        self.app.enter_home(client)

    def join(self, client: viser.ClientHandle, name: str) -> None:
        self.app.switch(client, name, following=False)

    def follow(self, client: viser.ClientHandle, name: str) -> None:
        self.app.switch(client, name, following=True)

    def unfollow(self, client: viser.ClientHandle) -> None:
        panel = self.app.panels.get(client.client_id)
        if panel is not None:
            self.app.switch(client, panel.home, following=False)

    def fork(self, client: viser.ClientHandle) -> None:
        """Copy the followed room's scenario into the browser's own room, and go there to edit."""
        panel = self.app.panels.get(client.client_id)
        if panel is None or panel.room is None or not panel.following:
            notify(client, "Fork", "follow a room first")
            return
        source = panel.room
        try:
            target = self.app.rooms.open(panel.home)
        except RoomLimit as error:
            notify(client, "Fork", str(error))
            return
        target.state.record(ReplaceDocument(source.state.document(), f"fork of room {source.name}"))
        self.app.enter(panel, target.name, following=False)

    def set_time(self, client: viser.ClientHandle, t_s: float) -> None:
        # Held to the plan when drawn; a value that is no number at all starts from the beginning.
        held_s = clamped(t_s, 0.0, math.inf)
        self.app.views.update(client.client_id, t_s=0.0 if held_s is None else held_s, playing=False)

    def reset_view(self, client: viser.ClientHandle) -> None:
        """Look at the whole workspace of the browser's room again, as a new page does."""
        panel = self.app.panels.get(client.client_id)
        if panel is not None and panel.room is not None:
            frame_panel(panel, panel.room.state.published.doc)

    def set_playing(self, client: viser.ClientHandle, playing: bool) -> None:
        client_id = client.client_id
        view = self.app.views.get(client_id)
        restart = view is not None and playing and view.t_s >= self.app.drawer.duration_of(client_id) - 1e-9
        if restart:
            self.app.views.update(client_id, t_s=0.0, playing=True)
        else:
            self.app.views.update(client_id, playing=playing)

    def set_layer(self, client: viser.ClientHandle, name: str, on: bool) -> None:
        self.app.views.update(client.client_id, layers={name: on})
        panel = self.app.panels.get(client.client_id)
        if on and panel is not None:
            # A room layer this browser had off is drawn from the room's plan now.
            self.app.sync.sync(panel)

    def fix_pose(self, client: viser.ClientHandle) -> None:
        """Move the pose that breaks a constraint to the nearest admissible pose, as a typed pose."""
        panel = self.app.panels.get(client.client_id)
        fix = None if panel is None else panel.fix
        if fix is None or self._editing(client) is None:
            return
        x, y, z, yaw_rad = fix.pose
        self.moved(fix.target, client, (x, y, z), yaw_rad, True, typed=True)
