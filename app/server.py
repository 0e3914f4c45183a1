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
import json
import os
import signal
import sys
import threading
import time
import urllib.parse
from pathlib import Path

import viser

from visplan.errors import VisplanError
from visplan.scenario import Scenario, bundled_scenarios, load_bundled_scenario, load_scenario, scenario_to_dict

from .browsers import Panel, notify
from .edits import EditHandlers
from .flight import Flight, add_flight_folder
from .framing import camera_reported, framing
from .layers import BrowserScene
from .network import POLICY_VIOLATION, OriginPolicy, check_address, is_loopback, page_query, served_url
from .panels import make_client_gui, room_text, set_read_only, show_outside
from .plan import InvalidEdit, parse_document
from .rooms import DEFAULT_ROOM, Room, RoomLimit, RoomLimits, Rooms, room_name
from .sync import STATUS_TICK_S, RoomSync
from .view_drawing import ViewDrawer
from .views import Views
from .viser_adapter import (
    close_connection,
    guard_client,
    guard_server,
    handshake_headers,
    is_live,
    on_handshake,
    run_script,
    storage_key,
    wait_for_callbacks,
)
from .worker import PLAN_TIME_LIMIT_S, PlannerPool

DEFAULT_PRESET = "default"


#: The localStorage key (in viser's namespace) the page's query is copied to.
QUERY_KEY = "visplan-page-query"


#: How long a new browser has to report its page's query (s); then it joins the default room.
#: A page answers within a few seconds even in software WebGL next to other busy pages.
QUERY_TIMEOUT_S = 30.0


#: The most of a page's query read (a room and a followed room need under 100 characters).
MAX_QUERY_CHARS = 1000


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
        on_handshake(self.server, self._check_origin, self._forget_refusal)
        guard_server(self.server)
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        self._initial_camera(doc)
        self.presets = list(bundled_scenarios())
        self.edits = EditHandlers(self)
        self.sync = RoomSync(self)
        self.drawer = ViewDrawer(self)
        self.pool = PlannerPool(self.sync, compute, workers=workers, **pool_options)
        self.rooms = Rooms(workdir, doc, limits, attach=self.pool.attach, busy=self.pool.busy)
        self.rooms.open(DEFAULT_ROOM, doc)
        self.views = Views(self.drawer.draw, self.drawer.duration_of)
        self.panels: dict[int, Panel] = {}
        self.flights: dict[int, Flight] = {}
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
        wait_for_callbacks(self.server)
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
            self.sync.show_planning()
            self.pool.note_overdue()
            self.pool.save_waiting()
            if time.monotonic() >= next_unload_s:
                self.rooms.unload_idle()
                next_unload_s = time.monotonic() + unload_period_s

    def _initial_camera(self, doc: dict) -> None:
        camera = self.server.initial_camera
        framed = framing(doc, camera.fov)
        if framed is not None:
            camera.position, camera.look_at = framed
            camera.up = (0.0, 0.0, 1.0)

    # ---------------------------------------------------------------- browsers
    async def _check_origin(self, client_id: int) -> None:
        """Close a websocket opened by a page of a foreign origin (:class:`OriginPolicy`)."""
        headers = handshake_headers(self.server, client_id)
        if headers is None:
            return
        origins, hosts = headers.get_all("Origin"), headers.get_all("Host")
        # A header given twice names no one origin or host: refused, like a foreign one.
        single = len(origins) <= 1 and len(hosts) <= 1
        if single and self.origins.allows(next(iter(origins), None), next(iter(hosts), None)):
            return
        self.refused.add(client_id)
        shown = ", ".join(origins)[:100].encode("ascii", "backslashreplace").decode("ascii")
        why = "origin" if single else f"{len(origins)} Origin and {len(hosts)} Host headers, origin"
        print(f"visplan serve: refused a websocket from {why} {shown!r} (see --allow-origin)", file=sys.stderr)
        await close_connection(self.server, client_id, POLICY_VIOLATION, "origin not allowed")

    async def _forget_refusal(self, client_id: int) -> None:
        self.refused.discard(client_id)

    def _connect(self, client: viser.ClientHandle) -> None:
        client_id = client.client_id
        guard_client(client)
        # A refused page is removed from viser's live connections before its disconnect
        # callback forgets the refusal, so one of the two tests catches it.
        if client_id in self.refused or not is_live(self.server, client_id):
            return
        try:
            self.rooms.admit(client_id)
        except RoomLimit as error:
            client.gui.add_markdown(f"**⚠ {error}**")
            notify(client, "Server full", str(error))
            return
        doc = self.default_room.state.document()
        resolution = doc.get("camera", {}).get("resolution", [324, 324])
        gui = make_client_gui(client, self.edits, self.presets, (int(resolution[1]), int(resolution[0])))
        panel = Panel(client, gui, BrowserScene(client, self.edits.moved))
        self.panels[client_id] = panel
        client.camera.on_update(lambda _camera: camera_reported(panel))
        self.views.add(client_id)
        self.flights[client_id] = add_flight_folder(
            client, lambda: panel.room.state.published.plan if panel.room is not None else None,
            camera_shape=(int(resolution[1]), int(resolution[0])))
        # The GUI is up while the page reports its address; then the browser enters its room.
        home, follow = page_query(self._read_query(client))
        if client_id not in self.panels:
            return
        try:
            panel.home = room_name(home) if home else DEFAULT_ROOM
        except RoomLimit as error:
            notify(client, "Room", f"{error}; you are in the default room")
        # A follower goes straight to the followed room: entering its own first would hand it,
        # for a moment, gizmos it may not drag (and open a room it may never use).
        if follow:
            self.edits.follow(client, follow)
        if panel.room is None:
            self.enter_home(client)
        panel.gui.edits.open()

    def enter_home(self, client: viser.ClientHandle) -> None:
        """Enter the browser's own room; past the room limit the page stays out of every room,
        saying why, with *Try again* (putting it into the default room would have every
        student past the limit edit one shared scenario)."""
        panel = self.panels.get(client.client_id)
        if panel is None or panel.room is not None:
            return
        try:
            self.enter(panel, panel.home, following=False)
        except RoomLimit as error:
            show_outside(panel.gui, f"{error}. You are in no room: *Try again* once a room is free.")
            return
        show_outside(panel.gui, None)

    def _read_query(self, client: viser.ClientHandle) -> str | None:
        key = json.dumps(storage_key(QUERY_KEY))
        run_script(client, f"try {{ localStorage.setItem({key}, window.location.search); }} catch (e) {{}}")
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
        flight = self.flights.pop(client.client_id, None)
        if flight is not None:
            flight.close()
        if panel is not None and panel.room is not None:
            self.rooms.leave(panel.room, client.client_id)
            self._announce(panel.room)

    def enter(self, panel: Panel, name: str, following: bool) -> None:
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
            panel.drawn_layers = {}
            panel.view_plan = None
            set_read_only(panel.gui, following)
            panel.gui.room_name.value = name
        # The address bar names the room, so that a reload (or the address passed on) comes back here.
        query = {"room": panel.home} if panel.home != DEFAULT_ROOM else {}
        if following:
            query["follow"] = name
        search = "?" + urllib.parse.urlencode(query) if query else ""
        run_script(panel.client, f"history.replaceState(null, '', window.location.pathname + {json.dumps(search)});")
        self.sync.sync(panel)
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

    def switch(self, client: viser.ClientHandle, name: str, following: bool) -> None:
        panel = self.panels.get(client.client_id)
        if panel is None:
            return
        try:
            name = room_name(name)
            if following and name == panel.home:
                raise RoomLimit(f"room {name!r} is your own room: join it to edit it")
            self.enter(panel, name, following)
        except RoomLimit as error:
            notify(client, "Room", str(error))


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
