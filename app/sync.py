"""Bringing a room's browsers up to date with its published scene and plan, once per room where
the work is the room's and per browser only where the browser differs."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from .browsers import Fix, Panel, show_selected
from .exclusion import LAYOUT_LAYER, exclusion_nodes
from .framing import frame_panel
from .layers import ROOM_LAYERS, room_nodes
from .layout import check_text, exclusion_picture, nearest_admissible, pose_checks
from .panels import status_text, sync_room_gui
from .plan import InvalidEdit, parse_document
from .state import PlaygroundState, suggested_file_name
from .viser_adapter import Node
from .worker import Update

if TYPE_CHECKING:
    from .server import Playground


#: How often the status of a room that is planning counts up (s).
STATUS_TICK_S = 0.25


#: How often a room's *Check my layout* line follows a drag (s).
LAYOUT_PERIOD_S = 0.2


class RoomSync:
    """Where the planners publish a room's news (:class:`visplan_app.worker.View`)."""

    def __init__(self, app: Playground):
        self.app = app
        self.layouts: dict[str, tuple[dict, bool, str, Fix | None, list[Node], float]] = {}

    # ------------------------------------------------- publish (planner threads)
    def publish(self, state: PlaygroundState, update: Update) -> None:
        """A room has news: bring each of its browsers up to date, then their own views."""
        room = self.app.rooms.of_state(state)
        if room is None:
            return
        browsers = sorted(room.browsers)
        for client_id in browsers:
            panel = self.app.panels.get(client_id)
            if panel is not None and panel.room is room:
                self.sync(panel)
        if update.plan:
            self.app.views.mark(browsers)

    def sync(self, panel: Panel) -> None:
        """Draw what a browser lacks of its room's published scene and plan (idempotent)."""
        room = panel.room
        if room is None:
            return
        state = room.state
        with state.lock:
            published = state.published
            doc, frames, poses = published.doc, published.frames, dict(published.poses)
            objects = (room.name, published.objects_version, panel.following)
            plan, error, target = published.plan, published.error, published.error_target
            saving = published.autosave_error
            baseline = state.baseline
            # The nearest admissible pose is looked for once nothing more is coming for the
            # document (planned to the end or refused), not at every step of a drag.
            layout_key = (id(doc), published.final_version >= state.doc_version)
        layout = self.layout(room.name, doc, layout_key[1]) if panel.drawn_layout != layout_key else None
        with panel.lock, panel.client.atomic():
            if panel.room is not room:
                return
            scene = panel.scene
            if panel.drawn_objects != objects:
                workspace = doc.get("workspace")
                if workspace != panel.framed_workspace:
                    # A page yet to report its camera is framed when it does (framing.camera_reported).
                    if panel.camera_seen:
                        frame_panel(panel, doc)
                    else:
                        panel.framed_view = None
                    panel.framed_workspace = workspace
                scene.rebuild_objects(doc, frames, editable=not panel.following)
                panel.drawn_objects = objects
                panel.drawn_poses = {}
                panel.drawn_status = None
            moved = {t: pose for t, pose in poses.items() if panel.drawn_poses.get(t) != pose}
            if moved:
                scene.move_objects(moved)
                panel.drawn_poses.update(moved)
            if layout is not None:
                text, fix, picture = layout
                scene.show_layer(LAYOUT_LAYER, picture)
                panel.gui.layout.content = f"<small>{text}</small>" if text else ""
                panel.fix = fix
                if fix is not None:
                    panel.gui.fix_pose.label = f"Move {fix.title} to the nearest admissible pose ({fix.distance_m:.2f} m away)"
                panel.gui.fix_pose.visible = fix is not None
                panel.drawn_layout = layout_key
            if panel.drawn_doc is not doc:
                sync_room_gui(panel.gui, doc, room.saved(), baseline)
                panel.drawn_doc = doc
                show_selected(panel)
                if doc.get("name") != panel.named_file:
                    # A new scenario in the room (a preset, a file, a fork) is offered under its own name.
                    panel.gui.file_name.value = suggested_file_name(doc)
                    panel.named_file = doc.get("name")
            if plan is not None:
                # A room layer is built once per plan for the whole room, and only when a browser
                # that shows it needs it: a layer every browser has off costs nothing.
                shown = self.app.views.layers(panel.client.client_id)
                for layer in ROOM_LAYERS:
                    if shown.get(layer.name, layer.default) and panel.drawn_layers.get(layer.name) is not plan:
                        scene.show_layer(layer.name, room_nodes(plan, layer))
                        panel.drawn_layers[layer.name] = plan
                panel.drawn_plan = plan
            shown = (error, target, id(plan), objects, saving)
            if shown != panel.drawn_status:
                scene.show_error(target, error)
                panel.gui.status.content = status_text(plan, error, autosave_error=saving)
                panel.drawn_status = shown

    def layout(self, room: str, doc: dict, settled: bool) -> tuple[str, Fix | None, list[Node]]:
        """The *Check my layout* line of a room's document, once ``settled`` the fix of its
        first pose that breaks a constraint, and the floor picture of why its poses are excluded
        (computed once per document, for every browser of the room)."""
        cached = self.layouts.get(room)
        now_s = time.monotonic()
        if cached is not None and cached[0] is doc and cached[1] == settled:
            return cached[2], cached[3], cached[4]
        # A drag makes a document per step, tens a second in a busy room: its line follows at
        # LAYOUT_PERIOD_S (the status says at once when a step is refused), and is exact again
        # once the room settles.
        if cached is not None and not settled and not cached[1] and now_s - cached[5] < LAYOUT_PERIOD_S:
            return cached[2], cached[3], cached[4]
        try:
            scn = parse_document(doc)
        except InvalidEdit:
            return "", None, []
        checks = pose_checks(scn)
        fix = None
        broken = next((check for check in checks if not check.admissible), None)
        found = None if broken is None or not settled else nearest_admissible(scn, broken)
        if broken is not None and found is not None:
            fix = Fix(broken.target, broken.title, found[0], found[1])
        picture = exclusion_nodes(exclusion_picture(scn, checks, None if fix is None else (fix.target, fix.pose)))
        self.layouts[room] = (doc, settled, check_text(checks), fix, picture, now_s)
        return check_text(checks), fix, picture

    def show_planning(self) -> None:
        now_s = time.monotonic()
        for panel in list(self.app.panels.values()):
            room = panel.room
            if room is None:
                continue
            with room.state.lock:
                published = room.state.published
                since_s, plan, error, saving = published.planning_since_s, published.plan, published.error, published.autosave_error
                baseline = published.baseline_running
            planning_s = None if since_s is None else now_s - since_s
            baseline_s = None if baseline is None else (baseline[0], now_s - baseline[1])
            if max(planning_s or 0.0, baseline_s[1] if baseline_s else 0.0) < STATUS_TICK_S:
                continue
            with panel.lock:
                if panel.room is room:
                    panel.gui.status.content = status_text(
                        plan,
                        error,
                        planning_s=planning_s,
                        time_limit_s=self.app.pool.time_limit_s,
                        autosave_error=saving,
                        baseline_s=baseline_s,
                        baseline_limit_s=self.app.pool.baseline_time_limit_s,
                    )
                    # The plan's outcome replaces the count when it is published.
                    panel.drawn_status = None
