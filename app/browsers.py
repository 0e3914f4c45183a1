"""One browser of the playground: its GUI, its scene, the room it shows and what was last drawn
for it, and what it is told."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import viser

from .layers import BrowserScene
from .panels import ClientGui, object_options, show_pose
from .plan import ObjectRef
from .rooms import DEFAULT_ROOM, Room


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
    drawn_layers: dict[str, object] = field(default_factory=dict)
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
    drawn_charts: object = None
    fix: Fix | None = None
    drawn_layout: tuple[int, bool] | None = None
    overwrite: tuple[str, float] | None = None


def read_only_text(room: str) -> str:
    """What a follower is told when it tries to edit the room it follows."""
    return f"read-only: you follow room {room} — Fork into my room to edit"


def notify(
    client: viser.ClientHandle | None,
    title: str,
    body: str,
    color: Literal["red", "green", "yellow"] = "red",
) -> None:
    if client is not None:
        client.add_notification(title, body, auto_close_seconds=8.0, color=color)


def show_selected(panel: Panel) -> None:
    """Fill the pose fields from the chosen object's handles (the browser's lock held)."""
    target = panel.selected
    pose = None if target is None else panel.scene.object_pose(target)
    option = None if panel.room is None or target is None else object_options(panel.drawn_doc or {}).get(target)
    if target is not None and pose is not None and option is not None:
        show_pose(panel.gui, option, target, pose)
