"""The one thread that re-plans: drains the recorded edits, plans once per burst, publishes.

While a drag is in progress (edits with ``final=False``) the worker plans the CVF run only; the
baseline overlay, which can take seconds for the MPC, is recomputed once the drag ends and no
newer edit waits. A re-plan that fails for any reason is reported through the published state
and the GUI; the loop goes on.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from visplan_app.plan import InvalidEdit, ObjectRef, Plan, compute_plan, parse_document, run_baseline
from visplan_app.state import (
    ClientView,
    MoveObject,
    ObstacleFrame,
    PlaygroundState,
    SetBaseline,
    apply_edit,
    write_json_atomic,
)

#: How often playing timelines advance (s); the software-rendered page draws at about 10 fps.
PLAYBACK_TICK_S = 0.1


@dataclass(frozen=True)
class Batch:
    """The worker's share of one wake-up, taken under the lock: the document after the queued
    edits, whether they changed it or the objects, whether any was final (not mid-drag)."""

    doc: dict
    frames: dict[str, ObstacleFrame]
    version: int
    rebuild: bool
    doc_changed: bool
    final: bool
    baseline_changed: bool
    baseline: str | None
    views: dict[int, ClientView]


@dataclass(frozen=True)
class Update:
    """One publication: the document and plan to draw, and the browsers whose view changed.

    ``rebuild``: the set of objects changed, so the editable scene is drawn anew.
    ``new_plan``: ``plan`` differs from the one last published (every layer is redrawn).
    ``views``: a snapshot of each browser view to refresh (all of them after a new plan).
    """

    doc: dict
    frames: dict[str, ObstacleFrame]
    rebuild: bool
    plan: Plan | None
    new_plan: bool
    error: str | None
    error_target: ObjectRef | None
    views: dict[int, ClientView]


class View(Protocol):
    """Where updates go: the viser scene in the app, a recorder in tests."""

    def publish(self, update: Update) -> None: ...


class Worker:
    """Re-plans off the callbacks' threads; see the module docstring.

    ``compute(doc, version, previous_plan)`` plans a document (the core's CVF by default);
    ``tick_s`` is the playback step.
    """

    def __init__(
        self,
        state: PlaygroundState,
        view: View,
        compute: Callable[[dict, int, Plan | None], Plan] = compute_plan,
        tick_s: float = PLAYBACK_TICK_S,
    ):
        self.state = state
        self.view = view
        self.compute = compute
        self.tick_s = tick_s
        self._thread = threading.Thread(target=self._run, name="visplan-replan", daemon=True)
        self._was_playing: set[int] = set()
        self._last_tick = time.monotonic()

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self.state.stop()
        self._thread.join(timeout_s)

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            try:
                self._handle(batch)
            except Exception:  # noqa: BLE001 - the server must outlive any failure of a publish
                traceback.print_exc(file=sys.stderr)

    def _take_batch(self) -> Batch | None:
        """Wait for work, then (under the lock) apply the queued edits and snapshot the views."""
        state = self.state
        with state.changed:
            while not state.stopping:
                playing = any(view.playing for view in state.clients.values())
                if state.pending or any(view.dirty for view in state.clients.values()):
                    break
                if playing:
                    state.changed.wait(self.tick_s)
                    break
                state.changed.wait()
            if state.stopping:
                return None
            edits, state.pending = state.pending, []
            self._advance_playback()
            doc_before = state.doc
            rebuild = False
            final = False
            baseline_changed = False
            for edit in edits:
                try:
                    state.doc, changed_objects = apply_edit(state.doc, state.frames, edit)
                except Exception:  # noqa: BLE001 - one edit that does not fit the document (a
                    # browser acting on an object another one has just removed) is dropped,
                    # so that it can neither stop the worker nor take the other edits with it
                    traceback.print_exc(file=sys.stderr)
                    continue
                rebuild |= changed_objects
                final |= not (isinstance(edit, MoveObject) and not edit.final)
                if isinstance(edit, SetBaseline) and edit.planner != state.baseline:
                    state.baseline = edit.planner
                    baseline_changed = True
            doc_changed = rebuild or state.doc != doc_before
            if doc_changed:
                state.doc_version += 1
            views = {}
            for client_id, view in state.clients.items():
                if view.dirty or doc_changed or baseline_changed:
                    views[client_id] = copy.deepcopy(view)
                    view.dirty = False
            return Batch(
                doc=copy.deepcopy(state.doc),
                frames=dict(state.frames),
                version=state.doc_version,
                rebuild=rebuild,
                doc_changed=doc_changed,
                final=final,
                baseline_changed=baseline_changed,
                baseline=state.baseline,
                views=views,
            )

    def _advance_playback(self) -> None:
        """Move every playing timeline on by the wall time since the last tick (lock held)."""
        now = time.monotonic()
        elapsed = now - self._last_tick
        self._last_tick = now
        plan = self.state.published.plan
        duration = plan.duration_s if plan is not None else 0.0
        playing_now = set()
        for client_id, view in self.state.clients.items():
            if not view.playing:
                continue
            playing_now.add(client_id)
            if client_id in self._was_playing:
                view.t_s = view.t_s + elapsed
            if view.t_s >= duration:
                view.t_s = duration
                view.playing = False
            view.dirty = True
        self._was_playing = playing_now

    def _handle(self, batch: Batch) -> None:
        published = self.state.published
        new_plan = False
        if batch.doc_changed:
            self._autosave(batch.doc)
            try:
                plan = self.compute(batch.doc, batch.version, published.plan)
            except InvalidEdit as error:
                self._set_result(error=error.message, target=error.target)
            except Exception as error:  # noqa: BLE001 - a broken re-plan is shown, never fatal
                traceback.print_exc(file=sys.stderr)
                with self.state.lock:
                    published.faults += 1
                self._set_result(error=f"re-plan failed ({type(error).__name__}): {error}", target=None)
            else:
                with self.state.lock:
                    published.plan = plan
                    published.plans_done += 1
                self._set_result(error=None, target=None)
                new_plan = True
        self._publish(batch.doc, batch.frames, batch.rebuild, new_plan, batch.views)
        plan = published.plan
        if plan is not None and batch.final and (new_plan or batch.baseline_changed):
            self._add_baseline(batch.doc, batch.frames, plan, batch.baseline)

    def _add_baseline(self, doc, frames, plan: Plan, baseline: str | None) -> None:
        """Second phase of a final edit: the baseline overlay, unless newer edits wait."""
        if baseline is None and plan.baseline is None:
            return
        with self.state.lock:
            if self.state.pending:
                return
        run = None
        if baseline is not None:
            try:
                run = run_baseline(plan.scenario, baseline)
            except Exception as error:  # noqa: BLE001 - a baseline that fails is shown, never fatal
                traceback.print_exc(file=sys.stderr)
                self._set_result(error=f"baseline {baseline} failed ({type(error).__name__}): {error}", target=None)
        with self.state.lock:
            if self.state.pending or self.state.published.plan is not plan:
                return
            plan = dataclasses.replace(plan, baseline=run)
            self.state.published.plan = plan
            views = {client_id: copy.deepcopy(view) for client_id, view in self.state.clients.items()}
        self._publish(doc, frames, False, True, views)

    def _set_result(self, error: str | None, target: ObjectRef | None) -> None:
        with self.state.lock:
            self.state.published.error = error
            self.state.published.error_target = target

    def _autosave(self, doc: dict) -> None:
        """Keep the last loadable document on disc, so a reload or restart loses nothing."""
        try:
            parse_document(doc)
        except InvalidEdit:
            return
        try:
            write_json_atomic(self.state.workdir / "autosave.json", doc)
        except OSError as error:
            self._set_result(error=f"autosave failed: {error}", target=None)

    def _publish(self, doc, frames, rebuild: bool, new_plan: bool, views: dict[int, ClientView]) -> None:
        with self.state.lock:
            published = self.state.published
            plan, error, target = published.plan, published.error, published.error_target
            if new_plan:
                views = {client_id: copy.deepcopy(view) for client_id, view in self.state.clients.items()}
        self.view.publish(Update(doc, frames, rebuild, plan, new_plan, error, target, views))
        if plan is not None:
            with self.state.lock:
                published.drawn_version = max(published.drawn_version, plan.version)
