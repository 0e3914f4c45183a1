"""Each browser's own view (its room, timeline, playback, layers) and the one thread drawing them.

A scrub, a press of Play or a layer toggle marks the browser's view dirty; the view thread
redraws it at once from the last plan its room published (the drone and its camera image, the
vector field, the charts, the teaching layer). It never plans and never waits for a planner,
so a browser scrubbing in one room is answered while another room is busy re-planning. Many
marks between two draws coalesce into one draw; playing timelines advance every ``tick_s``.
"""

from __future__ import annotations

import copy
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .layers import LAYER_DEFAULTS

#: How often playing timelines advance (s); the software-rendered page draws at about 10 fps.
PLAYBACK_TICK_S = 0.1


@dataclass
class ClientView:
    """One browser's own view: its time on the timeline, playback, and layer toggles."""

    t_s: float = 0.0
    playing: bool = False
    layers: dict[str, bool] = field(default_factory=lambda: dict(LAYER_DEFAULTS))
    dirty: bool = True


class Views:
    """The browsers' views and the thread that draws them.

    ``draw(client_id, view)`` draws one browser from a snapshot of its view;
    ``duration_of(client_id)`` is the length (s) of the plan its room shows now.
    """

    def __init__(
        self,
        draw: Callable[[int, ClientView], None],
        duration_of: Callable[[int], float],
        tick_s: float = PLAYBACK_TICK_S,
    ):
        self.draw = draw
        self.duration_of = duration_of
        self.tick_s = tick_s
        self.lock = threading.Lock()
        self._changed = threading.Condition(self.lock)
        self.views: dict[int, ClientView] = {}
        self._stopping = False
        self._was_playing: set[int] = set()
        self._last_tick_s = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="visplan-views", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        with self._changed:
            self._stopping = True
            self._changed.notify_all()
        self._thread.join(timeout_s)

    def add(self, client_id: int) -> None:
        with self._changed:
            self.views[client_id] = ClientView()
            self._changed.notify()

    def drop(self, client_id: int) -> None:
        with self._changed:
            self.views.pop(client_id, None)

    def get(self, client_id: int) -> ClientView | None:
        with self.lock:
            view = self.views.get(client_id)
            return copy.deepcopy(view) if view is not None else None

    def layers(self, client_id: int) -> dict[str, bool]:
        """The layer switches of a browser (the defaults for one not known)."""
        with self.lock:
            view = self.views.get(client_id)
            return dict(view.layers) if view is not None else dict(LAYER_DEFAULTS)

    def update(self, client_id: int, **changes: Any) -> None:
        """Change a browser's view (``t_s``, ``playing``, or ``layers={name: on}``) and redraw it."""
        with self._changed:
            view = self.views.get(client_id)
            if view is None:
                return
            for name, value in changes.items():
                if name == "layers":
                    view.layers.update(value)
                else:
                    setattr(view, name, value)
            view.dirty = True
            self._changed.notify()

    def mark(self, client_ids) -> None:
        """Redraw these browsers (their room published a new plan)."""
        with self._changed:
            for client_id in client_ids:
                view = self.views.get(client_id)
                if view is not None:
                    view.dirty = True
            self._changed.notify()

    def _run(self) -> None:
        while True:
            with self._changed:
                while not self._stopping:
                    if any(view.dirty for view in self.views.values()):
                        break
                    if any(view.playing for view in self.views.values()):
                        # Ticks at a fixed rate: waiting a whole tick after drawing would slow
                        # playback by the drawing time of every browser.
                        self._changed.wait(max(self._last_tick_s + self.tick_s - time.monotonic(), 0.0))
                        break
                    self._changed.wait()
                if self._stopping:
                    return
                playing = [client_id for client_id, view in self.views.items() if view.playing]
            durations = {client_id: self.duration_of(client_id) for client_id in playing}
            with self._changed:
                self._advance(durations)
                todo = {}
                for client_id, view in self.views.items():
                    if view.dirty:
                        todo[client_id] = copy.deepcopy(view)
                        view.dirty = False
            for client_id, view in todo.items():
                try:
                    self.draw(client_id, view)
                except Exception:  # noqa: BLE001 - one browser (e.g. one leaving) must not stall the rest
                    traceback.print_exc(file=sys.stderr)

    def _advance(self, durations: dict[int, float]) -> None:
        """Move every playing timeline on by the wall time since the last tick (lock held)."""
        now = time.monotonic()
        elapsed = now - self._last_tick_s
        self._last_tick_s = now
        playing_now = set()
        for client_id, duration in durations.items():
            view = self.views.get(client_id)
            if view is None or not view.playing:
                continue
            playing_now.add(client_id)
            if client_id in self._was_playing:
                view.t_s += elapsed
            if view.t_s >= duration:
                view.t_s = duration
                view.playing = False
            view.dirty = True
        self._was_playing = playing_now
