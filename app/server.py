"""The playground's server: rooms of browsers, a pool of planner threads, one view thread.

``serve`` is the entry of ``visplan serve``; ``Playground`` is the running app (tests and the
benchmarks start one with ``start_playground`` and stop it when done).

A browser opens ``/?room=NAME`` (or the bare page: the default room) and edits that room's
scenario with every other browser in it; ``/?room=NAME&follow=TEACHER`` (or the Room folder)
shows another room read-only, and *Fork into my room* copies it into the browser's own room.
viser does not tell the server the page's address (the browser opens its websocket at the
page URL with the query cut off, and a ``ClientHandle`` carries no URL), so on connecting a
one-line script in the page copies ``location.search`` into the browser's localStorage, under
the namespace viser's public ``client.local_storage`` reads, and the server reads it from there.
"""

from __future__ import annotations

import asyncio
import errno
import ipaddress
import json
import math
import os
import signal
import socket
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Literal

import numpy as np
import viser
from viser import _messages as viser_messages

from visplan.errors import VisplanError
from visplan.render import Renderer
from visplan.scenario import (
    Scenario,
    ScenarioError,
    bundled_scenarios,
    load_bundled_scenario,
    load_scenario,
    scenario_to_dict,
)

from .layers import LAYERS, BrowserScene
from .layout import check_text, nearest_admissible, pose_checks
from .panels import (
    FOV_RANGE_DEG,
    PANEL_WIDTH_PX,
    ClientGui,
    clamped,
    edit_range,
    input_chart_data,
    make_client_gui,
    margin_chart_data,
    margin_chart_scales,
    object_options,
    room_text,
    set_read_only,
    show_outside,
    show_pose,
    status_text,
    sync_room_gui,
)
from .plan import InvalidEdit, ObjectRef, baseline_names, parse_document
from .rooms import DEFAULT_ROOM, Room, RoomLimit, RoomLimits, Rooms, room_name
from .state import (
    AddObstacle,
    AddPoi,
    DeleteObject,
    MoveObject,
    PlaygroundState,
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
from .views import ClientView, Views
from .worker import PLAN_TIME_LIMIT_S, PlannerPool, Update

DEFAULT_PRESET = "default"

#: The localStorage key (in viser's namespace) the page's query is copied to.
QUERY_KEY = "visplan-page-query"

#: How long a new browser has to report its page's query (s); then it joins the default room.
#: A page answers within a few seconds even in software WebGL next to other busy pages.
QUERY_TIMEOUT_S = 30.0

#: The most of a page's query read (a room and a followed room need under 100 characters).
MAX_QUERY_CHARS = 1000

#: viser's client prefixes the keys of ``client.local_storage`` with this.
_VISER_STORAGE_PREFIX = "viser-user:"

#: How often the status of a room that is planning counts up (s).
STATUS_TICK_S = 0.25

#: While a timeline plays, the 3-D scene (the drone, the field, the teaching layer, the frustum's
#: image), the time slider and the charts are redrawn this often (s); the camera view at every tick.
PLAYBACK_DETAIL_S = 0.5

#: A second Save of the same existing file within this long overwrites it (s).
OVERWRITE_WINDOW_S = 10.0

#: Host names that always mean this machine (a page there is served by this machine).
_LOOPBACK_NAMES = ("localhost",)

#: The websocket close code for a refused origin (RFC 6455: policy violation).
_POLICY_VIOLATION = 1008


class OriginPolicy:
    """Which pages may open the playground's websocket (a page on another site must not drive a
    local playground through the visitor's browser).

    A browser names the page's origin in the handshake's ``Origin`` header. Accepted: an origin
    listed in ``allowed`` (``--allow-origin``, exact ``scheme://host[:port]``), and the
    playground's own origin: ``Origin`` equal to ``http(s)://`` + the ``Host`` the browser
    connected to, where that host is an IP address, ``localhost`` or the ``--host`` served on
    (a name that merely resolves here, as DNS rebinding makes one, is not enough). A handshake
    without ``Origin`` comes from a program, not a page, and is accepted.
    """

    def __init__(self, host: str, allowed: tuple[str, ...] = ()):
        self.host = host.lower()
        self.allowed = frozenset(origin.rstrip("/").lower() for origin in allowed)

    def allows(self, origin: str | None, host_header: str | None) -> bool:
        if origin is None:
            return True
        origin = origin.strip().rstrip("/").lower()
        if origin in self.allowed:
            return True
        parts = urllib.parse.urlsplit(origin)
        if parts.scheme not in ("http", "https") or host_header is None:
            return False
        if parts.netloc != host_header.strip().lower() or parts.hostname is None:
            return False
        return parts.hostname in (*_LOOPBACK_NAMES, self.host) or _is_ip_address(parts.hostname)


def _fits(current: Any, value: Any) -> bool:
    """Whether viser can take ``value`` for a control property holding ``current``: it casts
    a value to the current one's type (a tuple element by element) and lets the error out."""
    try:
        if isinstance(current, tuple):
            if not isinstance(value, list | tuple) or len(value) != len(current):
                return False
            for old, new in zip(current, value, strict=True):
                type(old)(new)
        elif isinstance(current, bool | int | float | str):
            if isinstance(value, dict | list | tuple) or value is None:
                return False
            type(current)(value)
        else:
            return isinstance(value, type(current))
    except (TypeError, ValueError, OverflowError):
        return False
    return True


def guard_gui_updates(interface) -> None:
    """Let through to viser only GUI updates it can take: a page (or any program on the
    websocket) may send a control a value of any type or a property it does not have, and
    viser's handler raises on it, a traceback in the log per message. Idempotent."""
    handlers = interface._incoming_handlers.get(viser_messages.GuiUpdateMessage, [])
    for i, handler in enumerate(handlers):
        gui: Any = getattr(handler, "__self__", None)
        if getattr(handler, "guarded", False) or not hasattr(gui, "_gui_input_handle_from_uuid"):
            continue

        async def checked(client_id, message, handler=handler, gui=gui) -> None:
            control = gui._gui_input_handle_from_uuid.get(message.uuid)
            fits = control is None or all(
                isinstance(name, str) and hasattr(control._impl, name) and _fits(getattr(control._impl, name), value)
                for name, value in message.updates.items())
            if fits:
                await handler(client_id, message)

        checked.guarded = True  # type: ignore[attr-defined]
        handlers[i] = checked


def _is_ip_address(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def served_url(host: str, port: int) -> str:
    """The address a browser opens: an IPv6 host in brackets (RFC 3986), as in ``http://[::1]:8080``."""
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def is_loopback(host: str) -> bool:
    """Whether ``host`` reaches this machine only (``localhost``, ``127.0.0.0/8``, ``::1``)."""
    if host.lower() in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_address(host: str, port: int) -> None:
    """Refuse an address the playground cannot serve on, before anything starts: viser would
    silently serve on the next free port, and the user would open the program that holds this
    one. Raises ``VisplanError`` naming ``--port`` or ``--host``."""
    try:
        addresses = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as error:
        raise VisplanError(f"{host!r} is not an address of this machine ({error.strerror})", field="--host") from None
    family, kind, proto, _, address = addresses[0]
    with socket.socket(family, kind, proto) as probe:
        # As a server sets it, so that connections of a program just stopped (TIME_WAIT) do not count.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                raise VisplanError(
                    f"{port} is in use on {host} (another program, or a playground already running); "
                    "stop it or choose another port",
                    field="--port",
                ) from None
            raise VisplanError(f"cannot serve on {host} port {port}: {error.strerror or error}", field="--host") from None


def initial_document(scenario: str | os.PathLike | Scenario | None, workdir: Path) -> tuple[dict, str]:
    """The document the default room starts with and where it came from.

    ``scenario``: a loaded scenario, or a path that must load (``ScenarioError`` otherwise, for
    the command line to report); without one, the autosave of ``workdir`` if it still loads,
    else the bundled default.
    """
    if isinstance(scenario, Scenario):
        return scenario_to_dict(scenario), f"scenario {scenario.name}"
    if scenario is not None:
        return scenario_to_dict(load_scenario(scenario)), str(scenario)
    autosave = workdir / "autosave.json"
    if autosave.is_file():
        try:
            doc = json.loads(autosave.read_text(encoding="utf-8"))
            parse_document(doc)
            return doc, str(autosave)
        except (OSError, ValueError, InvalidEdit) as error:
            print(f"visplan serve: ignoring {autosave}: {error}", file=sys.stderr)
    return scenario_to_dict(load_bundled_scenario(DEFAULT_PRESET)), f"bundled {DEFAULT_PRESET}"


def page_query(search: str | None) -> tuple[str | None, str | None]:
    """``(room, follow)`` from a page's ``location.search`` (``?room=a&follow=b``)."""
    fields = urllib.parse.parse_qs((search or "").lstrip("?"))
    room = fields.get("room", [None])[0]
    follow = fields.get("follow", [None])[0]
    return room or None, follow or None


def _run_script(client: viser.ClientHandle, source: str) -> None:
    # viser has no public call for this; RunJavascriptMessage is the message its own GUI
    # code sends to load plotly in the page.
    client._websock_connection.queue_message(viser_messages.RunJavascriptMessage(source=source))


@dataclass(frozen=True)
class Fix:
    """A pose that breaks a constraint, and the nearest admissible pose (``x, y, z, yaw``) at
    ``distance_m`` (:func:`visplan_app.layout.nearest_admissible`)."""

    target: ObjectRef
    title: str
    pose: tuple[float, float, float, float]
    distance_m: float


@dataclass
class Panel:
    """One browser: its GUI and scene, its room, and what was last drawn for it.

    ``home``: the room the browser edits (where a fork goes); ``room``: the room it shows, its
    home or, while ``following``, the followed one. ``framed_view``: the camera position and
    aspect its view was last framed for; ``framing_shown``: the page has since reported that
    camera, at the size of view it reports now; ``handled``: it has dragged a handle (its view is
    then never framed again but by *Reset view*). ``lock`` keeps the room's planner thread and
    the view thread from drawing into this browser at once. ``named_file``: the scenario name
    its file name box last followed; ``overwrite``: the existing file a first Save asked about,
    and until when a second Save overwrites it.
    """

    client: viser.ClientHandle
    gui: ClientGui
    scene: BrowserScene
    home: str = DEFAULT_ROOM
    room: Room | None = None
    following: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)
    drawn_objects: tuple | None = None
    drawn_poses: dict = field(default_factory=dict)
    drawn_doc: dict | None = None
    drawn_plan: object = None
    drawn_status: tuple | None = None
    framed_workspace: object = None
    framed_view: tuple[np.ndarray, float] | None = None
    framing_shown: bool = False
    handled: bool = False
    selected: ObjectRef | None = None
    camera_seen: bool = False
    view_plan: object = None
    drawn_t_s: float | None = None
    named_file: object = None
    detail_drawn_s: float = -math.inf
    drawn_image: tuple[object, int] | None = None
    fix: Fix | None = None
    drawn_layout: tuple[int, bool] | None = None
    overwrite: tuple[str, float] | None = None


class Playground:
    """The running app. Callbacks only record edits; planners and the view thread draw."""

    def __init__(
        self,
        doc: dict,
        workdir: Path,
        host: str = "127.0.0.1",
        port: int = 8080,
        compute=None,
        limits: RoomLimits = RoomLimits(),
        workers: int = 2,
        allow_origins: tuple[str, ...] = (),
        **pool_options,
    ):
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        self.origins = OriginPolicy(host, allow_origins)
        self.refused: set[int] = set()
        self.server = viser.ViserServer(host=host, port=port, label="visplan playground", verbose=False)
        # viser takes every Origin and has no hook in its handshake; its connection callbacks
        # run before the connection's first message is read, so a refused page is closed there
        # (and ``_connect`` ignores it, should a message it sent at once still be read).
        self.server._websock_server.on_client_connect(self._check_origin)
        self.server._websock_server.on_client_disconnect(self._forget_refusal)
        guard_gui_updates(self.server._websock_server)
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        self._initial_camera(doc)
        self.presets = list(bundled_scenarios())
        self.pool = PlannerPool(self, compute, workers=workers, **pool_options)
        self.rooms = Rooms(workdir, doc, limits, attach=self.pool.attach, busy=self.pool.busy)
        self.rooms.open(DEFAULT_ROOM, doc)
        self.views = Views(self._draw_view, self._duration_of)
        self.panels: dict[int, Panel] = {}
        self._renderers: dict[str, tuple[object, Renderer]] = {}
        self._layouts: dict[str, tuple[dict, bool, str, Fix | None]] = {}
        self._stopped = threading.Event()
        self._janitor = threading.Thread(target=self._housekeeping, name="visplan-rooms", daemon=True)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self.pool.start()
        self.views.start()
        self._janitor.start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def default_room(self) -> Room:
        """The default room (loaded again if it was unloaded while empty)."""
        return self.rooms.open(DEFAULT_ROOM)

    @property
    def state(self) -> PlaygroundState:
        """The default room's state."""
        return self.default_room.state

    def room(self, name: str) -> Room:
        """A room by name, loaded if need be (``RoomLimit`` past the limit)."""
        return self.rooms.open(room_name(name))

    def stop(self) -> list:
        """Stop, keeping every edit: the planners give up what they are planning, the browsers
        are disconnected, the edits their last messages made are applied, and every room is
        saved. Returns the saves that failed (``WriteError``, each also on stderr)."""
        self._stopped.set()
        self._janitor.join(5.0)
        self.views.stop()
        self.pool.stop()
        # A message read before the stop waits as a task of viser's event loop until that loop
        # comes round to it, and a loop stopped first drops it: one more round through the loop
        # hands every message read so far to its callback.
        loop = self.server.get_event_loop()
        if loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(asyncio.sleep(0), loop).result(5.0)
            except TimeoutError:
                print("visplan serve: the server's event loop did not answer; stopping it anyway", file=sys.stderr)
        # The changes those messages made are acted on from each browser's queue: before the
        # browsers are disconnected, which would leave an edit no room to go to.
        for panel in list(self.panels.values()):
            panel.gui.edits.close(wait=True)
        self.server.stop()
        # viser runs its other callbacks on its thread pool and stop() does not wait for them;
        # each only records an edit, so waiting for those already queued is short.
        self.server._thread_executor.shutdown(wait=True)
        with self.rooms.lock:
            rooms = list(self.rooms.loaded.values())
        for room in rooms:
            self.pool.flush(room.state)
        return self.rooms.save_all()

    def _housekeeping(self) -> None:
        """Count up the status of the rooms planning, note the plans past the time limit, save
        and unload the idle ones."""
        unload_period_s = min(5.0, max(self.rooms.limits.idle_unload_s / 4.0, 0.05))
        next_unload_s = time.monotonic() + unload_period_s
        while not self._stopped.wait(min(STATUS_TICK_S, unload_period_s)):
            self._show_planning()
            self.pool.note_overdue()
            self.pool.save_waiting()
            if time.monotonic() >= next_unload_s:
                self.rooms.unload_idle()
                next_unload_s = time.monotonic() + unload_period_s

    def _show_planning(self) -> None:
        now_s = time.monotonic()
        for panel in list(self.panels.values()):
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
                        time_limit_s=self.pool.time_limit_s,
                        autosave_error=saving,
                        baseline_s=baseline_s,
                        baseline_limit_s=self.pool.baseline_time_limit_s,
                    )
                    # The plan's outcome replaces the count when it is published.
                    panel.drawn_status = None

    def _initial_camera(self, doc: dict) -> None:
        camera = self.server.initial_camera
        framing = _framing(doc, camera.fov)
        if framing is not None:
            camera.position, camera.look_at = framing
            camera.up = (0.0, 0.0, 1.0)

    # ---------------------------------------------------------------- browsers
    async def _check_origin(self, connection) -> None:
        """Close a websocket opened by a page of a foreign origin (:class:`OriginPolicy`)."""
        raw = self.server._websock_server._live_connections.get(connection.client_id)
        if raw is None or raw.request is None:
            return
        headers = raw.request.headers
        origins, hosts = headers.get_all("Origin"), headers.get_all("Host")
        # A header given twice names no one origin or host: refused, like a foreign one.
        single = len(origins) <= 1 and len(hosts) <= 1
        if single and self.origins.allows(next(iter(origins), None), next(iter(hosts), None)):
            return
        self.refused.add(connection.client_id)
        shown = ", ".join(origins)[:100].encode("ascii", "backslashreplace").decode("ascii")
        why = "origin" if single else f"{len(origins)} Origin and {len(hosts)} Host headers, origin"
        print(f"visplan serve: refused a websocket from {why} {shown!r} (see --allow-origin)", file=sys.stderr)
        await raw.close(_POLICY_VIOLATION, "origin not allowed")

    async def _forget_refusal(self, connection) -> None:
        self.refused.discard(connection.client_id)

    def _connect(self, client: viser.ClientHandle) -> None:
        client_id = client.client_id
        guard_gui_updates(client._websock_connection)
        # A refused page is removed from viser's live connections before its disconnect
        # callback forgets the refusal, so one of the two tests catches it.
        if client_id in self.refused or client_id not in self.server._websock_server._live_connections:
            return
        try:
            self.rooms.admit(client_id)
        except RoomLimit as error:
            client.gui.add_markdown(f"**⚠ {error}**")
            self._notify(client, "Server full", str(error))
            return
        doc = self.default_room.state.document()
        resolution = doc.get("camera", {}).get("resolution", [324, 324])
        gui = make_client_gui(client, self, self.presets, (int(resolution[1]), int(resolution[0])))
        panel = Panel(client, gui, BrowserScene(client, self._moved))
        self.panels[client_id] = panel
        client.camera.on_update(lambda _camera: _camera_reported(panel))
        self.views.add(client_id)
        # The GUI is up while the page reports its address; then the browser enters its room.
        home, follow = page_query(self._read_query(client))
        if client_id not in self.panels:
            return
        try:
            panel.home = room_name(home) if home else DEFAULT_ROOM
        except RoomLimit as error:
            self._notify(client, "Room", f"{error}; you are in the default room")
        # A follower goes straight to the followed room: entering its own first would hand it,
        # for a moment, gizmos it may not drag (and open a room it may never use).
        if follow:
            self.follow(client, follow)
        if panel.room is None:
            self.enter_home(client)

    def enter_home(self, client: viser.ClientHandle) -> None:
        """Enter the browser's own room; past the room limit the page stays out of every room,
        saying why, with *Try again* (putting it into the default room would have every
        student past the limit edit one shared scenario)."""
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is not None:
            return
        try:
            self._enter(panel, panel.home, following=False)
        except RoomLimit as error:
            show_outside(panel.gui, f"{error}. You are in no room: *Try again* once a room is free.")
            return
        show_outside(panel.gui, None)

    def _read_query(self, client: viser.ClientHandle) -> str | None:
        key = json.dumps(_VISER_STORAGE_PREFIX + QUERY_KEY)
        _run_script(client, f"try {{ localStorage.setItem({key}, window.location.search); }} catch (e) {{}}")
        try:
            search = client.local_storage.get_item(QUERY_KEY, timeout=QUERY_TIMEOUT_S)
        except (RuntimeError, TimeoutError):
            return None
        # Whatever the page reports: a real query names two rooms of 32 characters at most.
        return search[:MAX_QUERY_CHARS] if isinstance(search, str) else None

    def _disconnect(self, client: viser.ClientHandle) -> None:
        panel = self.panels.pop(client.client_id, None)
        if panel is not None:
            panel.gui.edits.close()
        self.rooms.forget(client.client_id)
        self.views.drop(client.client_id)
        if panel is not None and panel.room is not None:
            self.rooms.leave(panel.room, client.client_id)
            self._announce(panel.room)

    def _enter(self, panel: Panel, name: str, following: bool) -> None:
        """Show room ``name`` in this browser, to edit or (``following``) to watch."""
        room = self.rooms.open(name)
        client_id = panel.client.client_id
        old = panel.room
        if old is not None:
            self.rooms.leave(old, client_id)
        self.rooms.enter(room, client_id, following)
        with panel.lock:
            panel.room = room
            panel.following = following
            if not following:
                panel.home = name
            panel.drawn_objects = panel.drawn_plan = panel.drawn_status = panel.drawn_doc = panel.drawn_layout = None
            panel.view_plan = None
            set_read_only(panel.gui, following)
            panel.gui.room_name.value = name
        # The address bar names the room, so that a reload (or the address passed on) comes back here.
        query = {"room": panel.home} if panel.home != DEFAULT_ROOM else {}
        if following:
            query["follow"] = name
        search = "?" + urllib.parse.urlencode(query) if query else ""
        _run_script(panel.client, f"history.replaceState(null, '', window.location.pathname + {json.dumps(search)});")
        self._sync(panel)
        self.views.update(client_id, t_s=0.0, playing=False)
        if old is not None and old is not room:
            self._announce(old)
        self._announce(room)

    def _announce(self, room: Room) -> None:
        """Tell every browser of a room who is there."""
        for client_id in sorted(room.browsers):
            panel = self.panels.get(client_id)
            if panel is not None:
                panel.gui.room_status.content = room_text(room.name, len(room.browsers), panel.following, panel.home)

    # ------------------------------------------------------- handlers (record)
    def _editable_state(self, client: viser.ClientHandle) -> PlaygroundState | None:
        """The state of the room this browser may edit, or ``None`` (told why) if following."""
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is None:
            return None
        if panel.following:
            self._notify(client, "Read-only", read_only_text(panel.room.name))
            return None
        return panel.room.state

    def _record(self, client: viser.ClientHandle, edit) -> None:
        state = self._editable_state(client)
        if state is not None:
            state.record(edit)

    def _moved(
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
        panel = self.panels.get(client.client_id)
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
        box = _workspace_box(panel.room.state.published.doc)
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
            self._sync(panel)
            self._notify(panel.client, "Read-only", read_only_text(room.name))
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
        self._sync(panel)

    def preset(self, client: viser.ClientHandle, name: str) -> None:
        # The dropdown's value is whatever the page sends: only a bundled name is looked up.
        if name not in self.presets:
            self._notify(client, "Preset", "choose one of the bundled scenarios")
            return
        try:
            doc = scenario_to_dict(load_bundled_scenario(name))
        except ScenarioError as error:
            self._notify(client, "Preset", str(error))
            return
        self._record(client, ReplaceDocument(doc, f"preset {name}"))

    def load_file(self, client: viser.ClientHandle, name: str) -> None:
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is None or self._editable_state(client) is None:
            return
        try:
            path = scenario_file(panel.room.workdir, name)
            if path.name not in saved_scenarios(panel.room.workdir):
                raise WorkdirError(f"file name {path.name!r}: choose one of the saved scenarios of this room")
            doc = scenario_to_dict(load_scenario(path))
        except (WorkdirError, ScenarioError) as error:
            self._notify(client, "Load failed", str(error))
            return
        self._record(client, ReplaceDocument(doc, f"scenarios/{path.name}"))

    def save_file(self, client: viser.ClientHandle, name: str) -> None:
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is None or self._editable_state(client) is None:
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
                self._notify(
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
            self._notify(client, "Save failed", str(error))
            return
        except OSError as error:
            # The browser's user gets the reason, not the server's folders or temporary names.
            self._notify(client, "Save failed", f"scenarios/{path.name}: {error.strerror or type(error).__name__}")
            return
        except InvalidEdit as error:
            self._notify(client, "Save failed", f"the scenario is not valid: {error.message}")
            return
        saved = room.saved(fresh=True)
        for client_id in room.browsers:
            other = self.panels.get(client_id)
            if other is not None:
                other.gui.saved.options = saved
        self._notify(client, "Saved", f"scenarios/{path.name}", color="green")

    def download(self, client: viser.ClientHandle) -> None:
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is None:
            return
        doc = panel.room.state.document()
        client.send_file_download(f"{suggested_file_name(doc)}.json", json.dumps(doc, indent=2).encode("utf-8"), save_immediately=True)

    def add_obstacle(self, client: viser.ClientHandle) -> None:
        self._record(client, AddObstacle())

    def add_poi(self, client: viser.ClientHandle) -> None:
        panel = self.panels.get(client.client_id)
        room = panel.room if panel is not None and not panel.following else None
        if room is not None and room.state.document().get("mission"):
            self._notify(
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
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is None:
            return
        target = self._chosen(panel, option)
        if target is None:
            return
        if target.kind not in ("obstacle", "poi"):
            self._notify(client, "Delete", f"the {option} is not deleted: move it instead")
            return
        self._record(client, DeleteObject(target))

    def select(self, client: viser.ClientHandle, option: str) -> None:
        """Take the object the Object dropdown names (its handles drawn whole; none for no
        object) and show its pose in the pose fields."""
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is None:
            return
        target = self._chosen(panel, option)
        self._take(panel, target)
        if target is not None:
            with panel.lock:
                panel.selected = target
                self._show_selected(panel)

    def place(self, client: viser.ClientHandle, option: str, pose: tuple[float, float, float, float]) -> None:
        """Put the object the Object dropdown names at a typed pose (``x, y, z`` in m, yaw in
        degrees), as a released drag would; this browser's handle moves there too."""
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is None or self._editable_state(client) is None:
            return
        target = self._chosen(panel, option)
        if target is None:
            self._notify(client, "Apply pose", "choose an object first")
            return
        x, y, z, yaw_deg = pose
        self._moved(target, client, (x, y, z), math.radians(yaw_deg), True, typed=True)

    def _show_selected(self, panel: Panel) -> None:
        """Fill the pose fields from the chosen object's handles (the browser's lock held)."""
        target = panel.selected
        pose = None if target is None else panel.scene.object_pose(target)
        option = None if panel.room is None or target is None else object_options(panel.drawn_doc or {}).get(target)
        if target is not None and pose is not None and option is not None:
            show_pose(panel.gui, option, target, pose)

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

    def join(self, client: viser.ClientHandle, name: str) -> None:
        self._switch(client, name, following=False)

    def follow(self, client: viser.ClientHandle, name: str) -> None:
        self._switch(client, name, following=True)

    def unfollow(self, client: viser.ClientHandle) -> None:
        panel = self.panels.get(client.client_id)
        if panel is not None:
            self._switch(client, panel.home, following=False)

    def _switch(self, client: viser.ClientHandle, name: str, following: bool) -> None:
        panel = self.panels.get(client.client_id)
        if panel is None:
            return
        try:
            name = room_name(name)
            if following and name == panel.home:
                raise RoomLimit(f"room {name!r} is your own room: join it to edit it")
            self._enter(panel, name, following)
        except RoomLimit as error:
            self._notify(client, "Room", str(error))

    def fork(self, client: viser.ClientHandle) -> None:
        """Copy the followed room's scenario into the browser's own room, and go there to edit."""
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is None or not panel.following:
            self._notify(client, "Fork", "follow a room first")
            return
        source = panel.room
        try:
            target = self.rooms.open(panel.home)
        except RoomLimit as error:
            self._notify(client, "Fork", str(error))
            return
        target.state.record(ReplaceDocument(source.state.document(), f"fork of room {source.name}"))
        self._enter(panel, target.name, following=False)

    def set_time(self, client_id: int, t_s: float) -> None:
        # Held to the plan when drawn; a value that is no number at all starts from the beginning.
        held_s = clamped(t_s, 0.0, math.inf)
        self.views.update(client_id, t_s=0.0 if held_s is None else held_s, playing=False)

    def reset_view(self, client: viser.ClientHandle) -> None:
        """Look at the whole workspace of the browser's room again, as a new page does."""
        panel = self.panels.get(client.client_id)
        if panel is not None and panel.room is not None:
            _frame_panel(panel, panel.room.state.published.doc)

    def set_playing(self, client_id: int, playing: bool) -> None:
        view = self.views.get(client_id)
        restart = view is not None and playing and view.t_s >= self._duration_of(client_id) - 1e-9
        if restart:
            self.views.update(client_id, t_s=0.0, playing=True)
        else:
            self.views.update(client_id, playing=playing)

    def set_layer(self, client_id: int, name: str, on: bool) -> None:
        self.views.update(client_id, layers={name: on})

    def _notify(
        self,
        client: viser.ClientHandle | None,
        title: str,
        body: str,
        color: Literal["red", "green", "yellow"] = "red",
    ) -> None:
        if client is not None:
            client.add_notification(title, body, auto_close_seconds=8.0, color=color)

    # ------------------------------------------------- publish (planner threads)
    def publish(self, state: PlaygroundState, update: Update) -> None:
        """A room has news: bring each of its browsers up to date, then their own views."""
        room = self.rooms.of_state(state)
        if room is None:
            return
        browsers = sorted(room.browsers)
        for client_id in browsers:
            panel = self.panels.get(client_id)
            if panel is not None and panel.room is room:
                self._sync(panel)
        if update.plan:
            self.views.mark(browsers)

    def _sync(self, panel: Panel) -> None:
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
        layout = self._layout(room.name, doc, layout_key[1]) if panel.drawn_layout != layout_key else None
        with panel.lock, panel.client.atomic():
            if panel.room is not room:
                return
            scene = panel.scene
            if panel.drawn_objects != objects:
                workspace = doc.get("workspace")
                if workspace != panel.framed_workspace:
                    # A page yet to report its camera is framed when it does (_camera_reported).
                    if panel.camera_seen:
                        _frame_panel(panel, doc)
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
                text, fix = layout
                panel.gui.layout.content = f"<small>{text}</small>" if text else ""
                panel.fix = fix
                if fix is not None:
                    panel.gui.fix_pose.label = f"Move {fix.title} to the nearest admissible pose ({fix.distance_m:.2f} m away)"
                panel.gui.fix_pose.visible = fix is not None
                panel.drawn_layout = layout_key
            if panel.drawn_doc is not doc:
                sync_room_gui(panel.gui, doc, room.saved(), baseline)
                panel.drawn_doc = doc
                self._show_selected(panel)
                if doc.get("name") != panel.named_file:
                    # A new scenario in the room (a preset, a file, a fork) is offered under its own name.
                    panel.gui.file_name.value = suggested_file_name(doc)
                    panel.named_file = doc.get("name")
            if plan is not None and panel.drawn_plan is not plan:
                scene.draw_plan(plan)
                panel.drawn_plan = plan
            shown = (error, target, id(plan), objects, saving)
            if shown != panel.drawn_status:
                scene.show_error(target, error)
                panel.gui.status.content = status_text(plan, error, autosave_error=saving)
                panel.drawn_status = shown

    def _layout(self, room: str, doc: dict, settled: bool) -> tuple[str, Fix | None]:
        """The *Check my layout* line of a room's document and, once ``settled``, the fix of its
        first pose that breaks a constraint (computed once per document, for every browser of
        the room)."""
        cached = self._layouts.get(room)
        if cached is not None and cached[0] is doc and cached[1] == settled:
            return cached[2], cached[3]
        try:
            scn = parse_document(doc)
        except InvalidEdit:
            return "", None
        checks = pose_checks(scn)
        fix = None
        broken = next((check for check in checks if not check.admissible), None)
        found = None if broken is None or not settled else nearest_admissible(scn, broken)
        if broken is not None and found is not None:
            fix = Fix(broken.target, broken.title, found[0], found[1])
        self._layouts[room] = (doc, settled, check_text(checks), fix)
        return check_text(checks), fix

    def fix_pose(self, client: viser.ClientHandle) -> None:
        """Move the pose that breaks a constraint to the nearest admissible pose, as a typed pose."""
        panel = self.panels.get(client.client_id)
        fix = None if panel is None else panel.fix
        if fix is None or self._editable_state(client) is None:
            return
        x, y, z, yaw_rad = fix.pose
        self._moved(fix.target, client, (x, y, z), yaw_rad, True, typed=True)

    # ------------------------------------------------------------ the view thread
    def _duration_of(self, client_id: int) -> float:
        panel = self.panels.get(client_id)
        if panel is None or panel.room is None:
            return 0.0
        plan = panel.room.state.published.plan
        return plan.duration_s if plan is not None else 0.0

    def _camera_image(self, room: Room, plan, y: np.ndarray) -> np.ndarray:
        cached = self._renderers.get(room.name)
        if cached is None or cached[0] is not plan.scenario:
            cached = (plan.scenario, Renderer(plan.scenario))
            self._renderers[room.name] = cached
        grey = cached[1].render(y)
        return np.repeat(grey[:, :, None], 3, axis=2)

    def _draw_view(self, client_id: int, view: ClientView) -> None:
        """One browser's own view at its time, from the last plan of its room."""
        panel = self.panels.get(client_id)
        if panel is None or panel.room is None:
            return
        room = panel.room
        plan = room.state.published.plan
        if plan is None:
            return
        t_s = min(max(view.t_s, 0.0), plan.duration_s)
        k = plan.step_at(t_s)
        y = plan.state[k]
        image = plan.drawing.get(("camera", k), partial(self._camera_image, room, plan, y))
        now_s = time.monotonic()
        replanned = panel.view_plan is not plan
        # While playing, a software-rendered page cannot draw the 3-D scene ten times a second and
        # still answer clicks: each change to it costs the page a quarter of a second of frames
        # (viser draws on for that long after every change). The scene, the charts and the slider
        # follow at PLAYBACK_DETAIL_S, the camera view, a GUI image, at every tick.
        detailed = not view.playing or replanned or now_s - panel.detail_drawn_s >= PLAYBACK_DETAIL_S
        drawn = {
            layer.name: (layer, plan.drawing.get((layer.name, k), partial(layer.compute, plan, k)))
            for layer in LAYERS
            if detailed and layer.scope == "browser" and layer.compute is not None and view.layers.get(layer.name, True)
        }
        with panel.lock:
            if panel.room is not room:
                return
            scene, gui = panel.scene, panel.gui
            # The panel's updates go out as a batch of their own, ahead of the scene's: the page
            # applies a batch of GUI updates alone as it arrives, but one that touches the 3-D
            # scene at its next frame, which a software-rendered page draws a few times a second.
            with panel.client.atomic():
                if replanned:
                    gui.time.max = max(plan.duration_s, plan.scenario.planner.dt)
                    gui.time.step = plan.scenario.planner.dt
                    gui.margins_chart.scales = margin_chart_scales(plan)
                if detailed:
                    gui.time.value = float(t_s)
                    gui.inputs_chart.data = input_chart_data(plan, t_s)
                    gui.margins_chart.data = margin_chart_data(plan, t_s)
                # Sent only when it shows another step: the page swaps a GUI image's address as it
                # applies it, and one applied right after another can cut the first one's load short.
                if panel.drawn_image is None or panel.drawn_image[0] is not plan or panel.drawn_image[1] != k:
                    gui.camera.image = image
                    panel.drawn_image = (plan, k)
                if "teaching" in drawn:
                    gui.why.content = drawn["teaching"][1].why
            if detailed:
                with panel.client.atomic():
                    scene.set_layers(view.layers)
                    scene.show_segment(plan.segment_at(k))
                    scene.draw_drone(plan, y, image)
                    for layer, data in drawn.values():
                        layer.draw(scene, data)
                panel.detail_drawn_s = now_s
            panel.view_plan = plan
            panel.drawn_t_s = t_s


def read_only_text(room: str) -> str:
    """What a follower is told when it tries to edit the room it follows."""
    return f"read-only: you follow room {room} — Fork into my room to edit"


def _workspace_box(doc: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """A document's workspace corners ``(min, max)`` (m), or ``None`` when they do not read."""
    ws = doc.get("workspace", {}) if isinstance(doc, dict) else {}
    try:
        lo, hi = np.asarray(ws["min"], dtype=float), np.asarray(ws["max"], dtype=float)
    except (KeyError, TypeError, ValueError):
        return None
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return None
    return lo, hi


#: Where the camera looks at a workspace from: above the corner in front, left of its centre.
_VIEW_DIRECTION = np.array([-0.35, -0.95, 0.9]) / np.linalg.norm([-0.35, -0.95, 0.9])

#: The 3-D view of the narrowest page supported (1024 x 768, less the docked panel): the
#: aspect a new page is framed for before it has said its own.
NARROWEST_VIEW_ASPECT = (1024 - PANEL_WIDTH_PX) / 768

#: The workspace fills at most this share of the view's width and height.
_FRAME_FILL = 0.9


def fit_view(
    lo: np.ndarray, hi: np.ndarray, fov_v_rad: float, aspect: float
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Camera position and look-at point (the floor's centre) from which the box ``lo``-``hi``
    fills at most :data:`_FRAME_FILL` of a view of vertical field of view ``fov_v_rad`` and
    ``aspect`` (width / height): the nearest such distance along :data:`_VIEW_DIRECTION`."""
    look_at = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    forward = -_VIEW_DIRECTION
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    tan_v = _FRAME_FILL * math.tan(0.5 * fov_v_rad)
    tan_h = tan_v * aspect

    def fits(distance_m: float) -> bool:
        rel = corners - (look_at + distance_m * _VIEW_DIRECTION)
        depth = rel @ forward
        return bool(np.all(depth > 0.0) and np.all(np.abs(rel @ right) <= tan_h * depth)
                    and np.all(np.abs(rel @ up) <= tan_v * depth))

    near_m, far_m = 0.0, 1.0
    while not fits(far_m):
        near_m, far_m = far_m, 2.0 * far_m
    for _ in range(40):
        middle_m = 0.5 * (near_m + far_m)
        near_m, far_m = (near_m, middle_m) if fits(middle_m) else (middle_m, far_m)
    position = look_at + far_m * _VIEW_DIRECTION
    return (float(position[0]), float(position[1]), float(position[2])), (float(look_at[0]), float(look_at[1]), float(look_at[2]))


def _frame(client: viser.ClientHandle, doc: dict) -> tuple[np.ndarray, float] | None:
    """Turn a browser's camera to its whole workspace, fitted to the view the page reports (it
    must have reported its camera once: viser asserts before): the camera position and aspect
    framed for, or ``None`` when the workspace does not read."""
    camera = client.camera
    aspect = camera.aspect if camera.image_height > 0 and camera.image_width > 0 else NARROWEST_VIEW_ASPECT
    framing = _framing(doc, camera.fov, aspect)
    if framing is None:
        return None
    camera.up_direction = (0.0, 0.0, 1.0)
    camera.position, camera.look_at = framing
    return np.asarray(framing[0]), aspect


def _frame_panel(panel: Panel, doc: dict) -> None:
    """Frame a browser's view (:func:`_frame`); the page has yet to show it."""
    panel.framed_view = _frame(panel.client, doc)
    panel.framing_shown = False


#: A view whose aspect changed by more than this share is framed again (a panel docking beside
#: it changes it by a third; a scroll bar, by a percent, is not worth moving the camera for).
RESHAPED = 0.05


def _camera_reported(panel: Panel) -> None:
    """A page reported its camera: frame its workspace if that waited for the camera, or again
    when the view changed shape while the camera still stands where it was framed (a new page
    reports its full width before the panel docks beside the canvas, and a resized window
    deserves the same care); a camera the user has moved is left alone, and so is the camera of
    a page that has dragged a handle: a page slow to lay itself out (software WebGL on a busy
    machine) reports its docked shape seconds late, maybe while its first drag is under way, and
    the view would jump under the mouse."""
    with panel.lock:
        panel.camera_seen = True
        framed, doc = panel.framed_view, panel.drawn_doc
        if doc is None:
            return
        camera = panel.client.camera
        at_framing = framed is not None and bool(np.linalg.norm(np.asarray(camera.position) - framed[0]) < 1e-3)
        reshaped = framed is not None and abs(camera.aspect / framed[1] - 1.0) >= RESHAPED
        if framed is None or (reshaped and at_framing and not panel.handled and not panel.scene.dragging):
            _frame_panel(panel, doc)
        else:
            panel.framing_shown = at_framing and not reshaped


def _framing(
    doc: dict, fov_v_rad: float = math.radians(75.0), aspect: float = NARROWEST_VIEW_ASPECT
) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """Camera position and look-at point that show a document's whole workspace in a view of
    ``fov_v_rad`` and ``aspect`` (:func:`fit_view`), or ``None`` when its workspace does not read."""
    box = _workspace_box(doc)
    return None if box is None else fit_view(box[0], box[1], fov_v_rad, aspect)


def start_playground(
    scenario: str | os.PathLike | Scenario | None,
    host: str,
    port: int,
    workdir: Path,
    compute=None,
    limits: RoomLimits = RoomLimits(),
    workers: int = 2,
    **options,
) -> Playground:
    """Start the playground without blocking (tests, the benchmarks); ``stop()`` it when done."""
    doc, _ = initial_document(scenario, workdir)
    return Playground(doc, workdir, host=host, port=port, compute=compute, limits=limits, workers=workers, **options)


def serve(
    scenario: str | os.PathLike | Scenario | None,
    host: str,
    port: int,
    workdir: Path,
    max_rooms: int = RoomLimits.max_rooms,
    max_browsers: int = RoomLimits.max_browsers,
    idle_unload_s: float = RoomLimits.idle_unload_s,
    workers: int = 2,
    allow_origins: tuple[str, ...] = (),
    time_limit_s: float = PLAN_TIME_LIMIT_S,
) -> int | None:
    """``visplan serve``: run the playground until SIGTERM or SIGINT (Ctrl-C), then stop it
    keeping every edit (:meth:`Playground.stop`); 2 when a room could not be saved (each
    failure on stderr). See :func:`initial_document`,
    :class:`visplan_app.rooms.RoomLimits`, :class:`OriginPolicy` and
    :mod:`visplan_app.worker` (``time_limit_s``).

    Raises ``ScenarioError`` when a ``scenario`` path does not load, ``VisplanError`` when the
    address cannot be served on (:func:`check_address`); warns on stderr when ``host`` is not
    a loopback address.
    """
    limits = RoomLimits(max_rooms, max_browsers, idle_unload_s)
    workdir = Path(workdir).expanduser()
    check_address(host, port)
    if not is_loopback(host):
        print(
            f"visplan serve: warning: --host {host} serves the playground beyond this machine: anyone who "
            "reaches it can open, edit and save scenarios in its rooms; use --allow-origin only for pages you trust",
            file=sys.stderr,
            flush=True,
        )
    doc, source = initial_document(scenario, workdir)
    stopping = threading.Event()

    def request_stop(signum, frame) -> None:
        stopping.set()

    # Installed before the server starts, so that no signal can end it without the flush.
    previous = {number: signal.signal(number, request_stop) for number in (signal.SIGTERM, signal.SIGINT)}
    try:
        app = Playground(
            doc,
            workdir,
            host=host,
            port=port,
            limits=limits,
            workers=workers,
            allow_origins=allow_origins,
            time_limit_s=time_limit_s,
        )
        try:
            if app.port != port:
                raise VisplanError(f"{port} was taken on {host} while the playground started; choose another port", field="--port")
            print(
                f"visplan playground on {served_url(host, app.port)} ({source}; workdir {workdir}); rooms at "
                f"/?room=NAME, at most {limits.max_rooms} rooms and {limits.max_browsers} browsers, an empty "
                f"room unloaded after {limits.idle_unload_s:g} s, plans given up after {time_limit_s:g} s",
                flush=True,
            )
            while not stopping.wait(0.5):
                pass
        finally:
            failures = app.stop()
        if failures:
            return 2
        print("visplan playground stopped; every room saved", flush=True)
        return None
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def wait_for(predicate, timeout_s: float = 30.0, poll_s: float = 0.02) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passes (tests and the benchmark)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())
