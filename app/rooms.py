"""Rooms: each a scenario document with its own autosave, planner state, undo history and files.

A browser joins a room by name (``/?room=NAME`` or the Room panel); the room named
``DEFAULT_ROOM`` keeps the playground's files where they always were (``workdir/autosave.json``,
``workdir/scenarios/``), any other room keeps them in ``workdir/rooms/NAME/``. A room is loaded
on first use (from its autosave, else from the starting document) and, once no browser has
been in it for ``idle_unload_s``, saved (document and undo history) and unloaded. ``max_rooms``
bounds the rooms loaded at once and ``max_browsers`` the browsers connected at once; past
either, :class:`RoomLimit` says so.
"""

from __future__ import annotations

import copy
import json
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from visplan.atomic import WriteError
from visplan.errors import VisplanError

from .plan import InvalidEdit, parse_document
from .state import History, PlaygroundState, remove_left_temps, saved_scenarios, slow_mark, write_json

DEFAULT_ROOM = "default"

#: A room name: letters, digits, ``-`` and ``_``, at most 32 characters.
ROOM_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")


@dataclass(frozen=True)
class RoomLimits:
    """How many rooms and browsers one server takes, and when an empty room is unloaded."""

    max_rooms: int = 12
    """Rooms loaded at once (an unloaded room frees its place and reloads from disc)."""
    max_browsers: int = 48
    """Browsers connected at once, over all rooms."""
    idle_unload_s: float = 300.0
    """Seconds a room stays loaded with no browser in it."""


class RoomLimit(VisplanError):
    """A room cannot be opened or a browser admitted; the message says why, for the page."""


def room_name(text: str) -> str:
    """A valid room name from what a browser sent; ``RoomLimit`` naming the problem otherwise."""
    name = str(text).strip()
    if not ROOM_NAME.fullmatch(name):
        raise RoomLimit(f"room name {name[:40]!r}: use 1 to 32 letters, digits, '-' or '_'")
    return name


@dataclass
class Room:
    """A loaded room: its state, where its files live, who is in it.

    ``editors`` edit it; ``followers`` watch it read-only. ``empty_since`` is when the last
    browser left (``None`` while any is in).
    """

    name: str
    state: PlaygroundState
    workdir: Path
    editors: set[int] = field(default_factory=set)
    followers: set[int] = field(default_factory=set)
    empty_since: float | None = None
    _listing: tuple[int, list[str]] | None = field(default=None, repr=False)

    @property
    def browsers(self) -> set[int]:
        return self.editors | self.followers

    def saved(self, fresh: bool = False) -> list[str]:
        """The room's saved scenarios (:func:`saved_scenarios`), listed again only when its
        folder changed or when ``fresh`` (after a save: a folder's time may not move between
        two writes close together): every edit redraws each browser's panel, and a class of
        browsers would otherwise read the folder at every step of every drag."""
        try:
            changed_ns = (self.workdir / "scenarios").stat().st_mtime_ns
        except OSError:
            return []
        if fresh or self._listing is None or self._listing[0] != changed_ns:
            self._listing = (changed_ns, saved_scenarios(self.workdir))
        return list(self._listing[1])

    def save(self) -> None:
        """Write the document (when it loads) and the undo history to the room's folder.

        Raises ``WriteError`` naming the file when a write fails (the room's state says so
        until a write succeeds)."""
        with self.state.lock:
            doc = copy.deepcopy(self.state.doc)
            history = copy.deepcopy(self.state.history.to_json())
        try:
            self.workdir.mkdir(parents=True, exist_ok=True)
            try:
                parse_document(doc)
            except InvalidEdit:
                pass
            else:
                write_json(self.workdir / "autosave.json", doc)
            write_json(self.workdir / "history.json", history)
        except OSError as error:
            failure = error if isinstance(error, WriteError) else WriteError(self.workdir, error.strerror or str(error))
            with self.state.lock:
                self.state.published.autosave_error = f"saving room {self.name} failed: {failure}"
            raise failure from None
        with self.state.lock:
            self.state.published.autosave_error = None


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


class Rooms:
    """The loaded rooms of a server and the limits on them; thread-safe.

    ``start_doc``: the document a room with no autosave starts from. ``attach(state)`` is called
    for every room loaded (the planner pool hooks it); ``busy(state)`` tells whether a room still
    has planning to do, so that it is never unloaded mid-plan.
    """

    def __init__(self, workdir: Path, start_doc: dict, limits: RoomLimits, attach, busy):
        self.workdir = workdir
        self.start_doc = copy.deepcopy(start_doc)
        self.limits = limits
        self._attach = attach
        self._busy = busy
        self.lock = threading.Lock()
        self.loaded: dict[str, Room] = {}
        self.browsers: set[int] = set()

    def folder(self, name: str) -> Path:
        return self.workdir if name == DEFAULT_ROOM else self.workdir / "rooms" / name

    def _load(self, name: str, doc: dict | None) -> Room:
        folder = self.folder(name)
        (folder / "scenarios").mkdir(parents=True, exist_ok=True)
        remove_left_temps(folder)
        if doc is None:
            doc = self._resumed(folder)
        history = History.from_json(_read_json(folder / "history.json"))
        slow_s = slow_mark(folder, doc)
        paused = None
        if slow_s is not None:
            paused = (
                f"planning is paused: this scenario's last plan ran {slow_s:.1f} s and was given up at "
                "the time limit; edit it (or load a preset) to plan again"
            )
        room = Room(name, PlaygroundState(doc, folder, history, paused), folder, empty_since=time.monotonic())
        self.loaded[name] = room
        self._attach(room.state)
        return room

    def _resumed(self, folder: Path) -> dict:
        saved = _read_json(folder / "autosave.json")
        if saved is not None:
            try:
                parse_document(saved)
                return saved
            except InvalidEdit as error:
                print(f"visplan serve: ignoring {folder / 'autosave.json'}: {error}", file=sys.stderr)
        return copy.deepcopy(self.start_doc)

    def open(self, name: str, doc: dict | None = None) -> Room:
        """The loaded room ``name``, loading it (``doc``: its document, else its autosave)."""
        with self.lock:
            room = self.loaded.get(name)
            if room is not None:
                return room
            if name != DEFAULT_ROOM and len(self.loaded) >= self.limits.max_rooms:
                open_names = ", ".join(sorted(self.loaded))
                raise RoomLimit(
                    f"room {name!r} cannot open: {len(self.loaded)} rooms are open, the limit of this "
                    f"server; join one of them ({open_names}) or wait until one is empty for "
                    f"{self.limits.idle_unload_s:g} s"
                )
            return self._load(name, doc)

    def of_state(self, state: PlaygroundState) -> Room | None:
        """The loaded room whose state this is."""
        with self.lock:
            return next((room for room in self.loaded.values() if room.state is state), None)

    def admit(self, client_id: int) -> None:
        """Count a new browser in, or ``RoomLimit`` when the server is full."""
        with self.lock:
            if len(self.browsers) >= self.limits.max_browsers:
                raise RoomLimit(
                    f"this playground is full: {len(self.browsers)} browsers are connected, its limit; "
                    "try again later"
                )
            self.browsers.add(client_id)

    def enter(self, room: Room, client_id: int, follower: bool) -> None:
        with self.lock:
            (room.followers if follower else room.editors).add(client_id)
            room.empty_since = None

    def leave(self, room: Room, client_id: int) -> None:
        with self.lock:
            room.editors.discard(client_id)
            room.followers.discard(client_id)
            if not room.browsers:
                room.empty_since = time.monotonic()

    def forget(self, client_id: int) -> None:
        """A browser disconnected."""
        with self.lock:
            self.browsers.discard(client_id)

    def unload_idle(self, now_s: float | None = None) -> list[str]:
        """Save and unload every room empty for ``idle_unload_s``; their names."""
        now_s = time.monotonic() if now_s is None else now_s
        with self.lock:
            idle = [
                room
                for room in self.loaded.values()
                if room.empty_since is not None
                and now_s - room.empty_since >= self.limits.idle_unload_s
                and not self._busy(room.state)
            ]
            unloaded = []
            for room in idle:
                # Saved under the lock: a browser opening the room meanwhile reloads what is saved.
                try:
                    room.save()
                except WriteError as error:
                    # Kept loaded: unloading it would lose what could not be written.
                    print(f"visplan serve: {error}", file=sys.stderr)
                    continue
                del self.loaded[room.name]
                unloaded.append(room.name)
        return unloaded

    def save_all(self) -> list[WriteError]:
        """Save every loaded room; the failures (each also reported on stderr)."""
        with self.lock:
            rooms = list(self.loaded.values())
        failures = []
        for room in rooms:
            try:
                room.save()
            except WriteError as error:
                print(f"visplan serve: {error}", file=sys.stderr)
                failures.append(error)
        return failures
