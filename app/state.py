"""One room's edited scenario, the edits waiting for a planner, and its undo history, behind one lock.

GUI and gizmo callbacks only call :meth:`PlaygroundState.record`: it appends what changed and
wakes the planner pool. A planner drains the queue in arrival order, applies every edit to the
document with the pure functions below, and plans once per burst. Each browser's own view (its
timeline, layers) is not here but in :mod:`visplan_app.views`: nothing a browser does alone
waits for a planner.

The document is the scenario in its JSON shape (docs/formats.md), so an edit that makes it invalid
can still be held, shown and fixed; it is parsed into a ``Scenario`` only for planning.
Obstacles are moved as rigid bodies: each keeps its polygon in a local frame at its centroid
(:class:`ObstacleFrame`), and a gizmo pose ``(x, y, yaw)`` places that frame in the world.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import shapely

from visplan.atomic import write_atomic
from visplan.errors import VisplanError
from visplan.scenario import AI_DECK_INTRINSICS, AI_DECK_RESOLUTION, MAX_NAME_CHARS, Camera, id_slug

from .plan import ObjectRef, Plan


@dataclass(frozen=True)
class ObstacleFrame:
    """An obstacle's polygon in its own frame: centred at ``origin_xy`` of the world, yaw 0."""

    local_xy: tuple[tuple[float, float], ...]
    origin_xy: tuple[float, float]

    @classmethod
    def of_polygon(cls, polygon_xy) -> ObstacleFrame:
        centroid = shapely.Polygon(polygon_xy).centroid
        cx, cy = float(centroid.x), float(centroid.y)
        return cls(tuple((float(x) - cx, float(y) - cy) for x, y in polygon_xy), (cx, cy))

    def placed(self, x_m: float, y_m: float, yaw_rad: float) -> list[list[float]]:
        """World polygon of the frame placed at ``(x_m, y_m)`` turned by ``yaw_rad``."""
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        return [[x_m + c * u - s * v, y_m + s * u + c * v] for u, v in self.local_xy]


# Edits. Each carries absolute values, so replaying a burst in order equals applying its last
# edit per object: this is what makes coalescing a drag safe.


@dataclass(frozen=True)
class MoveObject:
    """A gizmo moved ``target`` to ``position`` (m) with heading ``yaw_rad``; ``final`` at release.

    ``source``: the browser whose gizmo it was (its own gizmo is not moved back under the mouse).
    """

    target: ObjectRef
    position: tuple[float, float, float]
    yaw_rad: float
    final: bool
    source: int | None = None


@dataclass(frozen=True)
class SetValue:
    """Set one scenario field, addressed by its path in the document (``("planner", "mu")``)."""

    path: tuple[Any, ...]
    value: Any


@dataclass(frozen=True)
class SetHalfFov:
    """Set a half field of view (rad); ``axis`` is ``"h"`` or ``"v"``."""

    axis: str
    value_rad: float


@dataclass(frozen=True)
class ReplaceDocument:
    """Replace the whole scenario (a preset, a loaded file); ``source`` says where it came from."""

    doc: dict
    source: str


@dataclass(frozen=True)
class AddObstacle:
    pass


@dataclass(frozen=True)
class AddPoi:
    pass


@dataclass(frozen=True)
class DeleteObject:
    target: ObjectRef


@dataclass(frozen=True)
class SetBaseline:
    """Which baseline to overlay (``None``: none)."""

    planner: str | None


@dataclass(frozen=True)
class Undo:
    """Go back to the document before the last user action of the room."""


@dataclass(frozen=True)
class Redo:
    """Apply again the action last undone."""


Edit = MoveObject | SetValue | SetHalfFov | ReplaceDocument | AddObstacle | AddPoi | DeleteObject | SetBaseline | Undo | Redo


def half_fovs(camera: dict) -> tuple[float, float]:
    """The half fields of view (rad) a camera entry of a document stands for."""
    if "half_fov_h" in camera and "half_fov_v" in camera:
        return float(camera["half_fov_h"]), float(camera["half_fov_v"])
    pinhole = Camera.from_intrinsics(
        camera.get("intrinsics", AI_DECK_INTRINSICS), camera.get("resolution", AI_DECK_RESOLUTION)
    )
    return pinhole.half_fov_h, pinhole.half_fov_v


def obstacle_frames(doc: dict) -> dict[str, ObstacleFrame]:
    """A fresh frame for every obstacle of the document whose polygon is usable."""
    frames = {}
    for obstacle in doc.get("obstacles", []):
        try:
            frames[str(obstacle["id"])] = ObstacleFrame.of_polygon(obstacle["polygon"])
        except (KeyError, TypeError, ValueError):
            continue
    return frames


def _unused_id(prefix: str, taken: set[str]) -> str:
    n = 1
    while f"{prefix}{n}" in taken:
        n += 1
    return f"{prefix}{n}"


def _workspace(doc: dict) -> tuple[list[float], list[float]]:
    ws = doc.get("workspace", {})
    return list(ws.get("min", [-4.0, -4.0, 0.0])), list(ws.get("max", [4.0, 4.0, 2.5]))


def _set_pose4(doc: dict, key: str, position, yaw_rad: float) -> None:
    doc[key] = [float(position[0]), float(position[1]), float(position[2]), float(yaw_rad)]


def _goal_equals_last_mission(doc: dict) -> bool:
    mission = doc.get("mission") or []
    return bool(mission) and list(mission[-1].get("goal", [])) == list(doc.get("goal", []))


def _rebuilt(doc: dict, frames: dict[str, ObstacleFrame]) -> tuple[dict, bool]:
    frames.clear()
    frames.update(obstacle_frames(doc))
    return doc, True


def _copied_along(doc: dict, path: tuple[Any, ...]) -> dict:
    """A copy of ``doc`` in which the containers on ``path`` are copies too (a missing key
    of an object becomes an empty object, as a set value creates it) and all else is shared."""
    top = dict(doc)
    node: Any = top
    for part in path:
        child = node.get(part, {}) if isinstance(part, str) else node[part]
        child = dict(child) if isinstance(child, dict) else list(child)
        node[part] = child
        node = child
    return top


def _index_of(items: Any, key: str) -> int | None:
    return next((i for i, item in enumerate(items or []) if isinstance(item, dict) and str(item.get("id")) == key), None)


def _moved(doc: dict, frames: dict[str, ObstacleFrame], edit: MoveObject) -> dict:
    """The document with ``edit``'s object at its new pose (copied along its path only)."""
    kind, key = edit.target.kind, edit.target.key
    if kind == "obstacle":
        index = _index_of(doc.get("obstacles"), key)
        if index is None or key not in frames:
            return doc
        doc = _copied_along(doc, ("obstacles", index))
        doc["obstacles"][index]["polygon"] = frames[key].placed(edit.position[0], edit.position[1], edit.yaw_rad)
    elif kind == "poi":
        index = _index_of(doc.get("pois"), key)
        if index is None:
            return doc
        doc = _copied_along(doc, ("pois", index))
        doc["pois"][index]["position"] = [float(v) for v in edit.position]
    elif kind == "start":
        doc = dict(doc)
        _set_pose4(doc, "start", edit.position, edit.yaw_rad)
    elif kind == "goal":
        if _goal_equals_last_mission(doc):
            doc = _copied_along(doc, ("mission", len(doc["mission"]) - 1))
            _set_pose4(doc["mission"][-1], "goal", edit.position, edit.yaw_rad)
        else:
            doc = dict(doc)
        _set_pose4(doc, "goal", edit.position, edit.yaw_rad)
    elif kind == "mission":
        index = int(key)
        # A waypoint that another browser has just removed is no longer there to move.
        if 0 <= index < len(doc.get("mission") or []):
            doc = _copied_along(doc, ("mission", index))
            _set_pose4(doc["mission"][index], "goal", edit.position, edit.yaw_rad)
    return doc


def apply_edit(doc: dict, frames: dict[str, ObstacleFrame], edit: Edit) -> tuple[dict, bool]:
    """The document after ``edit`` and whether the set of drawn objects changed.

    When it changed, ``frames`` is re-derived in place from the new document: the redrawn
    gizmos sit at the obstacles' centroids with yaw 0 again.

    Documents are never changed in place once made (the history and the published snapshot
    hold them), so a value set copies only the objects on its path and shares the rest: a
    whole copy per value made 3,000 values queued behind the plan of a 9,000-vertex scene take
    45 s to apply (a server told to stop applies them all before it saves).
    """
    if isinstance(edit, SetValue):
        doc = _copied_along(doc, edit.path[:-1])
        node = doc
        for part in edit.path[:-1]:
            node = node[part]
        node[edit.path[-1]] = edit.value
        return doc, False
    if isinstance(edit, SetHalfFov):
        doc = _copied_along(doc, ("camera",))
        camera = doc["camera"]
        # Half-angles given next to intrinsics override the pinhole's own, so the slider keeps
        # the image model and changes only the constraint (docs/formats.md, camera).
        camera["half_fov_h"], camera["half_fov_v"] = half_fovs(camera)
        camera["half_fov_" + edit.axis] = float(edit.value_rad)
        return doc, False
    if isinstance(edit, MoveObject):
        # A drag sends tens of moves a second per browser: each copies only what it changes.
        return _moved(doc, frames, edit), False
    doc = copy.deepcopy(doc)
    if isinstance(edit, ReplaceDocument):
        return _rebuilt(copy.deepcopy(edit.doc), frames)
    if isinstance(edit, AddObstacle):
        lo, hi = _workspace(doc)
        obstacles = doc.setdefault("obstacles", [])
        new_id = _unused_id("obstacle", {str(o.get("id")) for o in obstacles})
        cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
        half = 0.3
        polygon = [[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]]
        obstacles.append({"id": new_id, "polygon": polygon, "height": round(0.8 * hi[2], 3)})
        return _rebuilt(doc, frames)
    if isinstance(edit, AddPoi):
        lo, hi = _workspace(doc)
        pois = doc.setdefault("pois", [])
        new_id = _unused_id("tag", {str(p.get("id")) for p in pois})
        tag_id = 1 + max([int(p.get("tag_id", 0)) for p in pois] or [-1])
        position = [0.5 * (lo[0] + hi[0]), hi[1] - 0.5, 0.5 * (lo[2] + hi[2])]
        # A mission's legs keep the PoIs they watch: adding the new one to every leg would make
        # goals chosen for the old PoIs inadmissible all at once.
        pois.append({"id": new_id, "position": position, "tag_id": tag_id, "tag_size": 0.16})
        return _rebuilt(doc, frames)
    if isinstance(edit, DeleteObject):
        key = edit.target.key
        if edit.target.kind == "obstacle":
            doc["obstacles"] = [o for o in doc.get("obstacles", []) if str(o.get("id")) != key]
        elif edit.target.kind == "poi":
            doc["pois"] = [p for p in doc.get("pois", []) if str(p.get("id")) != key]
            for segment in doc.get("mission") or []:
                segment["pois"] = [poi_id for poi_id in segment.get("pois", []) if poi_id != key]
        return _rebuilt(doc, frames)
    if isinstance(edit, SetBaseline):
        return doc, False
    raise TypeError(f"unknown edit {edit!r}")


#: Slider or text edits of the same field closer together than this (s) are one action for
#: undo: a slider dragged across its range sends dozens of values.
ACTION_GAP_S = 1.0

#: Undo steps kept per room (each a whole document, a few kB).
HISTORY_LIMIT = 100


def _action_key(edit: Edit):
    """What makes consecutive edits one action (``None``: each is its own)."""
    if isinstance(edit, MoveObject):
        return ("move", edit.target)
    if isinstance(edit, SetValue):
        return ("set", edit.path)
    if isinstance(edit, SetHalfFov):
        return ("fov", edit.axis)
    return None


@dataclass
class History:
    """A room's undo and redo stacks of whole documents, one entry per user action.

    A drag from press to release is one action, and so is a run of changes to one field with no
    gap over ``ACTION_GAP_S``; adding, deleting and loading are one each.
    """

    undo: list[dict] = field(default_factory=list)
    redo: list[dict] = field(default_factory=list)
    limit: int = HISTORY_LIMIT
    _key: Any = None
    _last_s: float = -math.inf

    def changed(self, doc_before: dict, edit: Edit, now_s: float) -> None:
        """Note that ``edit`` changed the document away from ``doc_before``."""
        key = _action_key(edit)
        if key is None or key != self._key or now_s - self._last_s > ACTION_GAP_S:
            self.undo.append(doc_before)
            del self.undo[: -self.limit]
            self.redo.clear()
        released = isinstance(edit, MoveObject) and edit.final
        self._key = None if released else key
        self._last_s = now_s

    def step(self, doc: dict, back: bool) -> dict | None:
        """The document an undo (``back``) or redo leads to from ``doc``, or ``None``."""
        source, target = (self.undo, self.redo) if back else (self.redo, self.undo)
        if not source:
            return None
        target.append(doc)
        self._key = None
        return source.pop()

    def to_json(self) -> dict:
        return {"undo": self.undo, "redo": self.redo}

    @classmethod
    def from_json(cls, data) -> History:
        """A history read back from :meth:`to_json`; anything malformed gives an empty one, and
        a document that is not :func:`showable` is left out."""
        if not isinstance(data, dict):
            return cls()
        undo, redo = data.get("undo"), data.get("redo")
        if not (isinstance(undo, list) and isinstance(redo, list)):
            return cls()
        return cls([d for d in undo if showable(d)], [d for d in redo if showable(d)])


class WorkdirError(VisplanError):
    """A file name the browser asked for that is not a scenario file inside the workdir."""


#: A saved scenario's name: ASCII letters, digits and ``_``, then also ``-`` and ``.``, at most
#: 64 characters, ``.json`` optional. Nothing else reaches the disc: no separator, no ``..``,
#: no hidden or temporary name, nothing a shell takes for an option, no character a file
#: system may refuse.
SCENARIO_FILE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,63}")


def scenario_file(workdir: Path, name: str) -> Path:
    """The path of scenario ``name`` in ``workdir/scenarios``; never a path outside it.

    ``name`` must match :data:`SCENARIO_FILE_NAME` (``.json`` is added when missing); a name
    that resolves outside the folder (through a symlink) is refused too.
    """
    text = name.strip() if isinstance(name, str) else ""
    stem = text[: -len(".json")] if text.endswith(".json") else text
    if not SCENARIO_FILE_NAME.fullmatch(stem) or ".." in stem:
        shown = text if text.isprintable() else text.encode("unicode_escape", "backslashreplace").decode("ascii")
        raise WorkdirError(
            f"file name {shown[:80]!r}: use 1 to 64 letters, digits, '_', '-' or '.' ('-' and '.' not first), "
            "a plain name inside the scenarios folder"
        )
    folder = (workdir / "scenarios").resolve()
    path = (folder / f"{stem}.json").resolve()
    if path.parent != folder:
        raise WorkdirError(f"file name {stem!r} leaves the scenarios folder")
    return path


def suggested_file_name(doc: dict) -> str:
    """The file name a document is offered to be saved (and downloaded) under: its ``name`` in
    the characters :data:`SCENARIO_FILE_NAME` allows, ``scenario`` when nothing of it is left."""
    stem = id_slug(str(doc.get("name") or "")).lstrip("-")[:64].rstrip("_")
    return stem if SCENARIO_FILE_NAME.fullmatch(stem) else "scenario"


def saved_scenarios(workdir: Path) -> list[str]:
    """Names of the scenario files in ``workdir/scenarios`` that a browser may load, sorted."""
    folder = workdir / "scenarios"
    if not folder.is_dir():
        return []
    return sorted(
        p.name
        for p in folder.glob("*.json")
        if p.is_file() and not p.is_symlink() and SCENARIO_FILE_NAME.fullmatch(p.stem) and ".." not in p.stem
    )


def write_json(path: Path, data) -> None:
    """Write ``data`` as JSON atomically (``visplan.atomic``): a crash or a full disc mid-write
    leaves the old file whole; ``WriteError`` (an ``OSError``) names the file and the reason."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(data, indent=2))


#: A temporary file of a write to one of the room's JSON files that a killed process left
#: behind (``visplan.atomic``'s name, or the fixed name earlier versions used).
_LEFT_TEMP = re.compile(r"\.[^/]+\.json\.(?:[0-9a-f]{8}\.tmp\.json|tmp)")


def remove_left_temps(folder: Path) -> list[Path]:
    """Delete the temporary files an interrupted write left in ``folder`` and its ``scenarios``
    (a room's folder is written by one server only); the paths removed."""
    removed = []
    for where in (folder, folder / "scenarios"):
        if not where.is_dir():
            continue
        for path in where.iterdir():
            if _LEFT_TEMP.fullmatch(path.name) and path.is_file() and not path.is_symlink():
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


#: Where a room notes the document whose plan ran past the time limit, so that a restart does
#: not plan it again unasked.
SLOW_MARK = "planning.json"


def document_digest(doc: dict) -> str:
    """A fingerprint of a document (the same after a round trip through its JSON file)."""
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode("utf-8", "backslashreplace")).hexdigest()


def mark_slow(folder: Path, doc: dict, elapsed_s: float) -> None:
    """Note that planning ``doc`` took ``elapsed_s`` and was given up (see :func:`slow_mark`)."""
    write_json(folder / SLOW_MARK, {"digest": document_digest(doc), "elapsed_s": round(elapsed_s, 3)})


def clear_slow(folder: Path) -> None:
    """Forget the note of :func:`mark_slow` (the room's document planned in time)."""
    try:
        (folder / SLOW_MARK).unlink(missing_ok=True)
    except OSError as error:
        # A note that stays only pauses the next start on this very document.
        print(f"visplan serve: {error}", file=sys.stderr)


def slow_mark(folder: Path, doc: dict) -> float | None:
    """How long planning ``doc`` ran before it was given up, when the room noted exactly this
    document (:func:`mark_slow`); ``None`` otherwise."""
    try:
        mark = json.loads((folder / SLOW_MARK).read_text(encoding="utf-8"))
        if mark["digest"] == document_digest(doc):
            return float(mark["elapsed_s"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def _showable_text(value) -> bool:
    return not isinstance(value, str) or (value.isprintable() and len(value) <= MAX_NAME_CHARS)


def showable(doc) -> bool:
    """Whether a document read back from the room's own files is safe to draw and send: a JSON
    object whose every string is printable (no lone surrogate: no encoding can send one) and at
    most ``MAX_NAME_CHARS`` long, whose obstacle and PoI ids differ as scene names
    (:func:`visplan.scenario.id_slug`). The loader holds scenario files to this and more; the
    undo history is the one thing the app reads back unparsed, since it may hold documents
    that do not plan."""
    if not isinstance(doc, dict):
        return False
    stack: list[dict | list] = [doc]
    while stack:
        node = stack.pop()
        items = list(node.items()) if isinstance(node, dict) else list(enumerate(node))
        for key, value in items:
            if not (_showable_text(key) and _showable_text(value)):
                return False
            if isinstance(value, (dict, list)):
                stack.append(value)
    for group in ("obstacles", "pois"):
        items = doc.get(group, [])
        if not isinstance(items, list):
            continue
        slugs = [id_slug(str(item.get("id"))) for item in items if isinstance(item, dict)]
        if len(set(slugs)) != len(slugs):
            return False
    return True


@dataclass
class Published:
    """What a planner last produced for a room; read by the drawing code, the tests, the benchmark.

    ``doc``, ``frames``, ``poses`` and ``objects_version`` describe the edited scene as last taken
    from the queue (``poses``: the last gizmo pose of each moved object, with the browser that
    moved it; ``objects_version`` counts the times the set of objects changed). ``plan`` is the
    last valid plan (``plan_final``: planned to the end, not a drag preview), ``drawn_version`` the
    document version of the plan last drawn, ``final_version`` the last document version planned
    to the end or refused (so nothing more is coming for it), ``latency_s`` recent (kind, seconds) from an edit's
    arrival to the plan drawn for it, kind ``"preview"`` (a drag's step, however far its plan
    went), ``"final"`` (an edit that ends: a release, a value) or ``"refined"`` (the whole plan
    after a drag rests). ``planning_since_s``
    (``time.monotonic``) while a plan is in progress, ``baseline_running`` (planner, since) while
    a baseline runs; ``autosave_error`` the last failure to write the room's files, until a
    write succeeds.
    """

    doc: dict = field(default_factory=dict)
    frames: dict[str, ObstacleFrame] = field(default_factory=dict)
    poses: dict[ObjectRef, tuple[tuple[float, float, float], float, int | None]] = field(default_factory=dict)
    objects_version: int = 0
    plan: Plan | None = None
    plan_final: bool = False
    error: str | None = None
    error_target: ObjectRef | None = None
    plans_done: int = 0
    drawn_version: int = -1
    final_version: int = -1
    faults: int = 0
    latency_s: deque = field(default_factory=lambda: deque(maxlen=4096))
    planning_since_s: float | None = None
    baseline_running: tuple[str, float] | None = None
    autosave_error: str | None = None


class PlaygroundState:
    """One room's document, its pending edits and its history, behind one lock.

    ``wake`` is called (lock released) whenever an edit is recorded: the planner pool hooks it.
    ``paused``: why the opening document is not planned (it ran past the time limit before);
    the first edit plans again.
    """

    def __init__(self, doc: dict, workdir: Path, history: History | None = None, paused: str | None = None):
        self.lock = threading.Lock()
        self.workdir = workdir
        self.doc = copy.deepcopy(doc)
        self.frames = obstacle_frames(doc)
        self.doc_version = 0
        self.baseline: str | None = None
        self.pending: list[tuple[Edit, float]] = [(ReplaceDocument(copy.deepcopy(doc), "start"), time.monotonic())]
        self.history = history if history is not None else History()
        self.published = Published(doc=copy.deepcopy(doc), frames=dict(self.frames))
        self.paused = paused
        self.wake: Callable[[], None] = lambda: None
        # A document handed to the autosave writer and not yet on disc (or refused by it).
        self.autosave_due = False

    def record(self, edit: Edit) -> None:
        """Queue an edit for a planner (callbacks call only this)."""
        with self.lock:
            self.pending.append((edit, time.monotonic()))
        self.wake()

    def document(self) -> dict:
        """A copy of the current document (for saving and downloading)."""
        with self.lock:
            return copy.deepcopy(self.doc)

    def settled(self) -> bool:
        """Nothing queued, the current document planned to the end (or refused) and autosaved."""
        with self.lock:
            return not self.pending and self.published.final_version == self.doc_version and not self.autosave_due
