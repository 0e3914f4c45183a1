"""The planner pool: a few threads re-plan the rooms, in turn, never two of them on one room.

Recording an edit wakes the pool for that room (:meth:`PlannerPool.wake`). A room with work
waits in one first-in first-out queue; a free thread takes the room at its head, drains all of
its queued edits at once (a burst of drag events is planned once, with the last pose), plans,
publishes, and puts the room back at the tail if more edits came meanwhile. So a room whose
plans are slow delays only itself: the other rooms keep taking turns on the other threads, and
no browser's own view (timeline, camera, layers) ever waits here (:mod:`visplan_app.views`).

The planning itself runs in child processes (:mod:`visplan_app.processes`): a thread hands
its room's document to an idle child and waits for the plan, so the server's interpreter stays
free for the browsers however long a plan takes. (A ``compute`` passed in, as tests do, runs in
the thread itself; it may hand its work to :class:`~visplan_app.processes.PlanProcesses` too.)

While a drag is in progress (edits with ``final=False``) a room gets a *preview*: the field,
the regions and the first seconds of the flight, as many as fit in ``preview_budget_s`` going
by the room's last full plan. Once the mouse has rested for ``rest_s`` (no newer edit) the
plan is *refined* to the whole flight; a released drag or any other edit is planned in full at
once. A re-plan that fails for any reason, its child process dying included, is reported
through the room's published state; the pool goes on.

A baseline overlay (the MPC's takes over a minute on the default scenario) is computed after a
full plan on a lane of its own, one thread and its child: a room's next plan never waits for
it, a newer edit of the room (or another baseline chosen) gives it up at once, so does its own
time limit ``baseline_time_limit_s`` (longer than a plan's, for the MPC), and the room's
``Published.baseline_running`` says which one runs since when.

No plan holds a thread for long: a plan is given up once a newer edit of its room waits and the
plan has gone on for ``cancel_grace_s`` (the newest document is planned instead). For a drag's
moves the grace counts from the run's first simulation step: the geometry built before it is
not thrown away for them, so that a drag over a heavy scenario still shows its previews; any
other edit (a release, an undo, a value) stops the geometry build too. Any run, the geometry
build included, is given up once it has taken ``time_limit_s``: its child is killed, the room
says so and keeps its last plan, and the document is noted in the room's folder, so that a
restart opens it with planning paused (``visplan_app.state.mark_slow``). A ``compute`` run in
the thread stops only between two simulation steps; :meth:`PlannerPool.note_overdue` notes
its document when it runs past the limit before its first step.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import threading
import time
import traceback
import weakref
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from visplan.simulate import Cancelled

from .plan import BaselineRun, InvalidEdit, Plan, parse_document
from .processes import ChildDied, ChildFailed, PlanProcesses, bounded
from .state import (
    MoveObject,
    PlaygroundState,
    Redo,
    SetBaseline,
    Undo,
    apply_edit,
    clear_slow,
    mark_slow,
    obstacle_frames,
    write_json,
)

#: An edit that has waited this long behind a plan in progress is handed to the autosave by the
#: server's housekeeping (every 0.25 s) without waiting for the plan (s). With the writes (a
#: document is checked and written in 0.4 s for 9,000 vertices here, one at a time), a server
#: killed outright (SIGKILL) keeps every edit older than ``AUTOSAVE_BOUND_S``.
WAITING_SAVE_S = 0.25

#: Every edit older than this is in the room's autosave (s; docs/limits.md).
AUTOSAVE_BOUND_S = 2.0

#: What a drag preview may take to plan (s). It should be on screen within one frame of a
#: 30 fps page, and its way there (the planner process's pipe, the drawing) and a drag's wait
#: for the plan before it take about a third of that: planned within 30 ms, previews reached
#: the page's scene p50 34 ms after their drag step here, within 20 ms p50 25 ms.
PREVIEW_BUDGET_S = 0.020

#: The mouse has rested once no edit came for this long (s); then the preview is refined.
REST_S = 0.15

#: Drawing a plan into a browser, counted against the preview budget (s).
DRAW_ALLOWANCE_S = 0.004

#: A preview flies at least this many steps, however slow the room's last plan was.
MIN_PREVIEW_STEPS = 25

#: A plan is given up after this long (s); the status counts up to it.
PLAN_TIME_LIMIT_S = 10.0

#: A baseline run is given up after this long (s): it has a lane of its own, so it may take what
#: the MPC baselines need (``occmpc`` about 90 s on the default scenario here) without holding
#: up any plan.
BASELINE_TIME_LIMIT_S = 300.0

#: A run in progress yields to a newer edit of its room once it has gone on this long (s): a
#: run quicker than this is cheaper to finish than to start again.
CANCEL_GRACE_S = 0.2


@dataclass(frozen=True)
class Batch:
    """One room's share of one turn, taken under its lock: the version of the document after the
    queued edits, whether they changed it or its objects, whether any was final (not mid-drag),
    and when the edits that changed something arrived (``time.monotonic``)."""

    doc: dict
    version: int
    doc_changed: bool
    final: bool
    baseline_changed: bool
    baseline: str | None
    arrivals_s: tuple[float, ...]


@dataclass(frozen=True)
class Update:
    """What a room's publication carries: ``scene`` (its edited objects changed or moved, see
    ``Published.doc``/``poses``), ``plan`` (a new plan or a new refusal to plan)."""

    scene: bool
    plan: bool


class View(Protocol):
    """Where a room's news goes: the browsers in it in the app, a recorder in tests."""

    def publish(self, state: PlaygroundState, update: Update) -> None: ...


def _final(edit) -> bool:
    """Whether an edit ends what it does (anything but a gizmo's move mid-drag)."""
    return not (isinstance(edit, MoveObject) and not edit.final)


def take_batch(state: PlaygroundState) -> Batch | None:
    """Apply a room's queued edits to its document (its lock held by the caller); ``None`` when
    nothing was queued. Updates the room's history and its published scene snapshot."""
    edits, state.pending = state.pending, []
    if not edits:
        return None
    doc_before = state.doc
    rebuild = final = baseline_changed = False
    moved = {}
    arrivals = []
    for edit, arrived_s in edits:
        if isinstance(edit, (Undo, Redo)):
            doc = state.history.step(state.doc, back=isinstance(edit, Undo))
            if doc is None:
                continue
            state.doc = doc
            state.frames.clear()
            state.frames.update(obstacle_frames(doc))
            rebuild = final = True
            arrivals.append(arrived_s)
            continue
        try:
            doc, changed_objects = apply_edit(state.doc, state.frames, edit)
        except Exception:  # noqa: BLE001 - one edit that does not fit the document (a browser
            # acting on an object another one has just removed) is dropped, so that it can
            # neither stop the planner nor take the other edits with it
            traceback.print_exc(file=sys.stderr)
            continue
        if doc != state.doc or changed_objects:
            state.history.changed(state.doc, edit, arrived_s)
            arrivals.append(arrived_s)
        state.doc = doc
        rebuild |= changed_objects
        final |= _final(edit)
        if isinstance(edit, MoveObject):
            moved[edit.target] = (edit.position, edit.yaw_rad, edit.source)
        if isinstance(edit, SetBaseline) and edit.planner != state.baseline:
            state.baseline = edit.planner
            baseline_changed = True
            arrivals.append(arrived_s)
    doc_changed = rebuild or state.doc != doc_before
    published = state.published
    if doc_changed:
        state.doc_version += 1
        published.doc = copy.deepcopy(state.doc)
        published.frames = dict(state.frames)
        if rebuild:
            published.objects_version += 1
            published.poses = {}
        else:
            published.poses = {**published.poses, **moved}
    return Batch(
        doc=copy.deepcopy(state.doc),
        version=state.doc_version,
        doc_changed=doc_changed,
        final=final,
        baseline_changed=baseline_changed,
        baseline=state.baseline,
        arrivals_s=tuple(arrivals),
    )


def preview_horizon_s(plan: Plan | None, budget_s: float) -> float | None:
    """How many seconds of flight a preview can simulate within ``budget_s``, judged by the
    room's last full plan; ``None`` when the whole flight fits (or nothing is known yet)."""
    if plan is None or not plan.final or len(plan.t_s) < 2 or plan.simulate_ms <= 0.0:
        return None
    per_step_s = 1e-3 * plan.simulate_ms / (len(plan.t_s) - 1)
    other_s = 1e-3 * (plan.plan_ms - plan.simulate_ms) + DRAW_ALLOWANCE_S
    steps = (budget_s - other_s) / per_step_s
    if steps >= len(plan.t_s):
        return None
    return max(steps, MIN_PREVIEW_STEPS) * plan.scenario.planner.dt


class _PlanBound:
    """When a plan is given up (module docstring): the pool stops, the time limit has passed, or
    a newer edit waits and the run has gone on for the grace, counted from its first step unless
    that edit is final (then from the start: only a drag's moves wait for the geometry)."""

    def __init__(self, pool: PlannerPool, state: PlaygroundState, started_s: float):
        self.pool = pool
        self.state = state
        self.started_s = started_s
        self.stepping_s: float | None = None

    def stepping(self) -> None:
        if self.stepping_s is None:
            self.stepping_s = time.monotonic()

    def expired(self) -> bool:
        now_s = time.monotonic()
        # Read without the room's lock: a list's truth is read whole, and a check that misses
        # an edit by one look sees it at the next.
        pending = self.state.pending
        if not pending:
            newer = False
        elif self.stepping_s is not None:
            newer = now_s - self.stepping_s >= self.pool.cancel_grace_s
        else:
            newer = now_s - self.started_s >= self.pool.cancel_grace_s and any(_final(edit) for edit, _ in pending)
        return self.pool.stopping or newer or now_s - self.started_s >= self.pool.time_limit_s


class _BaselineBound:
    """When a baseline run is given up: the pool stops, the time limit has passed, or its room
    moved on (a newer document or another baseline chosen), which makes its result useless."""

    def __init__(self, pool: PlannerPool, state: PlaygroundState, job: _BaselineJob, started_s: float):
        self.pool = pool
        self.state = state
        self.job = job
        self.started_s = started_s

    def stepping(self) -> None:
        pass

    def expired(self) -> bool:
        # Read without the room's lock, as _PlanBound does: an int and a name are read whole.
        return (
            self.pool.stopping
            or not self.job.current(self.state)
            or time.monotonic() - self.started_s >= self.pool.baseline_time_limit_s
        )


@dataclass(frozen=True)
class _BaselineJob:
    """A baseline to run against a room's full plan."""

    plan: Plan
    planner: str

    def current(self, state: PlaygroundState) -> bool:
        """Whether the room still wants it: the same document and the same baseline chosen."""
        return state.doc_version == self.plan.version and state.baseline == self.planner


class Autosaver:
    """Writes the rooms' autosaves on a thread of its own, the newest document of each room only,
    so that a plan never waits on a write and its flush to the disc (a drag gives a document
    every tenth of a second, and a class of rooms many at once).

    ``write(state, doc)`` is called on that thread; ``stop`` writes what is still due first.
    """

    def __init__(self, write: Callable[[PlaygroundState, dict], None]):
        self._write = write
        self._cond = threading.Condition()
        self._due: dict[PlaygroundState, dict] = {}
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="visplan-autosave", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def put(self, state: PlaygroundState, doc: dict) -> None:
        """Save ``doc`` as the room's autosave soon, in place of any older one still due."""
        with state.lock:
            state.autosave_due = True
        with self._cond:
            self._due[state] = doc
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._due and not self._stopping:
                    self._cond.wait()
                if not self._due:
                    return
                state = next(iter(self._due))
                doc = self._due.pop(state)
            try:
                self._write(state, doc)
            except Exception:  # noqa: BLE001 - the writer must outlive any failure of a publish
                traceback.print_exc(file=sys.stderr)
            with self._cond, state.lock:
                # Still due when a newer document came while this one was written.
                state.autosave_due = state in self._due


class PlannerPool:
    """``workers`` threads re-planning the rooms attached to it and one thread running their
    baselines; see the module docstring.

    ``compute(doc, version, previous_plan, horizon_s=None)`` plans a document in the planner
    thread; by default (``None``) the CVF's plan is computed by ``processes``, planner processes
    started with the pool (one per thread). Baselines always run in those processes. Runs are
    bounded by ``time_limit_s`` and ``cancel_grace_s``, baselines by ``baseline_time_limit_s``
    (module docstring).
    """

    def __init__(
        self,
        view: View,
        compute: Callable[..., Plan] | None = None,
        workers: int = 2,
        preview_budget_s: float = PREVIEW_BUDGET_S,
        rest_s: float = REST_S,
        time_limit_s: float = PLAN_TIME_LIMIT_S,
        cancel_grace_s: float = CANCEL_GRACE_S,
        baseline_time_limit_s: float = BASELINE_TIME_LIMIT_S,
    ):
        if workers < 1:
            raise ValueError(f"workers: need at least 1, got {workers}")
        if not time_limit_s > 0.0:
            raise ValueError(f"time_limit_s: must be positive, got {time_limit_s}")
        if not baseline_time_limit_s > 0.0:
            raise ValueError(f"baseline_time_limit_s: must be positive, got {baseline_time_limit_s}")
        self.view = view
        self.processes = PlanProcesses(workers + 1)
        # Children are started ahead only for the default; a compute of its own needs one only
        # once a baseline is chosen.
        self._warm = compute is None
        self.compute = self.processes.compute_plan if compute is None else compute
        self.preview_budget_s = preview_budget_s
        self.rest_s = rest_s
        self.time_limit_s = time_limit_s
        self.baseline_time_limit_s = baseline_time_limit_s
        self.cancel_grace_s = cancel_grace_s
        # Rooms whose plan yielded to a newer edit: planned again even if that edit changed nothing.
        self._interrupted: set[PlaygroundState] = set()
        # The plans in progress: when each started, its document, whether it is noted as slow.
        self._in_progress: dict[PlaygroundState, list] = {}
        self._cond = threading.Condition()
        self._queue: deque[PlaygroundState] = deque()
        self._running: set[PlaygroundState] = set()
        self._unrefined: dict[PlaygroundState, tuple[int, float]] = {}
        # The baseline lane: at most one job per room, in the order they came (a dict keeps it).
        self._baseline_cond = threading.Condition()
        self._baseline_jobs: dict[PlaygroundState, _BaselineJob] = {}
        self._baseline_room: PlaygroundState | None = None
        self._stopping = False
        self._threads = [
            threading.Thread(target=self._run, name=f"visplan-planner-{i}", daemon=True) for i in range(workers)
        ]
        self._baseline_thread = threading.Thread(target=self._run_baselines, name="visplan-baseline", daemon=True)
        self._autosaver = Autosaver(self._autosave)
        # Keeps the rooms' batches and their waiting edits handed to the autosave in the order
        # they were made (an older document handed over last would stay on disc until the next edit).
        self._saving = threading.Lock()
        # Per room, the last waiting edit whose document was handed to the autosave.
        self._waiting_saved: weakref.WeakKeyDictionary[PlaygroundState, object] = weakref.WeakKeyDictionary()

    @property
    def stopping(self) -> bool:
        return self._stopping

    def start(self) -> None:
        if self._warm:
            self.processes.start()
        for thread in self._threads:
            thread.start()
        self._baseline_thread.start()
        self._autosaver.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the threads and the planner processes; a run in progress is given up."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        with self._baseline_cond:
            self._baseline_cond.notify_all()
        for thread in (*self._threads, self._baseline_thread):
            if thread.is_alive():
                thread.join(timeout_s)
        self._autosaver.stop(timeout_s)
        self.processes.stop()

    def note_overdue(self) -> None:
        """Note the document of every plan in progress past the time limit (called now and then:
        a ``compute`` run in the thread cannot be stopped while it builds its geometry, and a
        server killed then would otherwise plan the same document again at its restart)."""
        now_s = time.monotonic()
        with self._cond:
            overdue = [(state, entry) for state, entry in self._in_progress.items() if not entry[2] and now_s - entry[0] >= self.time_limit_s]
            for _, entry in overdue:
                entry[2] = True
        for state, (started_s, doc, _) in overdue:
            try:
                mark_slow(state.workdir, doc, now_s - started_s)
            except OSError as error:
                print(f"visplan serve: {error}", file=sys.stderr)

    def save_waiting(self) -> None:
        """Hand the autosave the document of each room whose edits have waited
        :data:`WAITING_SAVE_S` behind a plan: its document with them applied (to copies; its
        planner's turn applies them as usual), so that a kill loses no edit older than
        :data:`AUTOSAVE_BOUND_S` however long the plan takes."""
        now_s = time.monotonic()
        with self._cond:
            waiting = [*self._running, *self._queue]
        for state in waiting:
            with self._saving:
                with state.lock:
                    pending, doc, frames = list(state.pending), state.doc, dict(state.frames)
                if not pending or now_s - pending[0][1] < WAITING_SAVE_S or self._waiting_saved.get(state) is pending[-1][0]:
                    continue
                self._waiting_saved[state] = pending[-1][0]
                for edit, _ in pending:
                    if isinstance(edit, (Undo, Redo)):
                        break  # a step through the history is the planner's turn to take
                    try:
                        doc, _ = apply_edit(doc, frames, edit)
                    except Exception:  # noqa: BLE001 - take_batch drops an edit that does not fit too
                        continue
                self._autosaver.put(state, doc)

    def flush(self, state: PlaygroundState) -> None:
        """Apply the room's queued edits to its document without planning (at shutdown, once
        the threads are stopped), so that saving the room keeps them."""
        with state.lock:
            take_batch(state)

    def is_alive(self) -> bool:
        return all(thread.is_alive() for thread in (*self._threads, self._baseline_thread)) and self._autosaver.is_alive()

    def attach(self, state: PlaygroundState) -> None:
        """Plan this room from now on (its first plan is queued at once)."""
        state.wake = lambda: self.wake(state)
        self.wake(state)

    def wake(self, state: PlaygroundState) -> None:
        """The room has new edits: queue it unless it is queued or being planned already."""
        with self._cond:
            if state not in self._running and state not in self._queue:
                self._queue.append(state)
                self._cond.notify()

    def busy(self, state: PlaygroundState) -> bool:
        """Whether the room has planning queued, running or waiting for the mouse to rest, or a
        baseline queued or running."""
        with self._cond:
            queued = state in self._running or state in self._queue or state in self._unrefined
        with self._baseline_cond:
            queued = queued or state in self._baseline_jobs or state is self._baseline_room
        with state.lock:
            return queued or bool(state.pending) or state.autosave_due

    # ------------------------------------------------------------ the threads
    def _next(self) -> PlaygroundState | None:
        with self._cond:
            while not self._stopping:
                now = time.monotonic()
                for state, (_, due_s) in list(self._unrefined.items()):
                    if due_s <= now and state not in self._running and state not in self._queue:
                        self._queue.append(state)
                if self._queue:
                    state = self._queue.popleft()
                    self._running.add(state)
                    return state
                dues = [due_s for _, due_s in self._unrefined.values()]
                self._cond.wait(max(min(dues) - now, 0.001) if dues else None)
            return None

    def _run(self) -> None:
        while True:
            state = self._next()
            if state is None:
                return
            try:
                self._turn(state)
            except Exception:  # noqa: BLE001 - the server must outlive any failure of a publish
                traceback.print_exc(file=sys.stderr)
            finally:
                with self._cond:
                    self._running.discard(state)
                    with state.lock:
                        more = bool(state.pending)
                    if more and state not in self._queue:
                        self._queue.append(state)
                    self._cond.notify()

    def _turn(self, state: PlaygroundState) -> None:
        """One room's turn: its queued edits, else the refinement that came due."""
        with self._saving:
            with state.lock:
                batch = take_batch(state)
            if batch is not None and batch.doc_changed:
                self._autosaver.put(state, batch.doc)
        if batch is not None:
            with self._cond:
                interrupted = state in self._interrupted
                self._interrupted.discard(state)
            with state.lock:
                paused, state.paused = state.paused, None
            if batch.doc_changed:
                self.view.publish(state, Update(scene=True, plan=False))
            if paused is not None:
                self._set_result(state, batch.version, error=paused, target=None)
                return
            if batch.doc_changed or interrupted:
                horizon = None if batch.final else preview_horizon_s(self._last_full(state), self.preview_budget_s)
                # Named by what the user did, not by how far the plan went: a drag's step whose
                # whole flight fits the preview's budget is still a drag's step.
                kind = "final" if batch.final else "preview"
                plan = self._plan(state, batch.doc, batch.version, horizon, batch.arrivals_s, kind)
                if plan is not None and not plan.final:
                    with self._cond:
                        self._unrefined[state] = (batch.version, time.monotonic() + self.rest_s)
                        self._cond.notify()
            else:
                plan = None
            if batch.final and (plan is None or plan.final) and (batch.doc_changed or batch.baseline_changed):
                self._add_baseline(state, batch.baseline)
            return
        with self._cond:
            version, due_s = self._unrefined.get(state, (None, 0.0))
            if version is None or due_s > time.monotonic():
                return
            del self._unrefined[state]
        with state.lock:
            if state.doc_version != version:
                return
            doc = copy.deepcopy(state.doc)
            rested_s = due_s - self.rest_s
        if self._plan(state, doc, version, None, (rested_s,), "refined") is not None:
            self._add_baseline(state, state.baseline)

    def _last_full(self, state: PlaygroundState) -> Plan | None:
        with state.lock:
            plan = state.published.plan
        return plan if plan is not None and plan.final else None

    def _plan(self, state, doc, version: int, horizon_s, arrivals_s, kind: str) -> Plan | None:
        published = state.published
        started_s = time.monotonic()
        with state.lock:
            previous = published.plan
            published.planning_since_s = started_s
        with self._cond:
            self._in_progress[state] = [started_s, doc, False]
        try:
            with bounded(_PlanBound(self, state, started_s)):
                plan = self.compute(doc, version, previous, horizon_s=horizon_s)
        except Cancelled:
            self._given_up(state, doc, version, time.monotonic() - started_s)
            return None
        except InvalidEdit as error:
            self._set_result(state, version, error=error.message, target=error.target)
            return None
        except Exception as error:  # noqa: BLE001 - a broken re-plan is shown, never fatal
            if self._stopping:
                return None
            _report(error)
            with state.lock:
                published.faults += 1
            self._set_result(state, version, error=f"re-plan failed ({_kind(error)}): {error}", target=None)
            return None
        finally:
            with state.lock:
                published.planning_since_s = None
            with self._cond:
                self._in_progress.pop(state, None)
        if plan.final:
            clear_slow(state.workdir)
        with state.lock:
            if version < (published.plan.version if published.plan is not None else -1):
                return None
            published.plan = plan
            published.plan_final = plan.final
            published.plans_done += 1
            published.error = None
            published.error_target = None
            if plan.final:
                published.final_version = max(published.final_version, version)
        if plan.final:
            with self._cond:
                entry = self._unrefined.get(state)
                if entry is not None and entry[0] <= version:
                    del self._unrefined[state]
        self.view.publish(state, Update(scene=False, plan=True))
        now = time.monotonic()
        with state.lock:
            published.drawn_version = max(published.drawn_version, version)
            published.latency_s.extend((kind, now - t) for t in arrivals_s)
        return plan

    def _given_up(self, state: PlaygroundState, doc: dict, version: int, elapsed_s: float) -> None:
        """A run was stopped: for a newer edit (planned next), or at the time limit (said, and
        the document noted so that a restart does not plan it again unasked)."""
        if self._stopping:
            return
        if elapsed_s < self.time_limit_s:
            with self._cond:
                self._interrupted.add(state)
            return
        try:
            mark_slow(state.workdir, doc, elapsed_s)
        except OSError as error:
            print(f"visplan serve: {error}", file=sys.stderr)
        self._set_result(
            state,
            version,
            error=(
                f"planning stopped after {elapsed_s:.1f} s, the time limit of {self.time_limit_s:g} s; "
                "make the scenario smaller (fewer obstacles or vertices, fewer steps: planner.t_max / "
                "planner.dt) or edit it to plan again"
            ),
            target=None,
        )

    def _set_result(self, state, version: int, error: str, target) -> None:
        with state.lock:
            state.published.error = error
            state.published.error_target = target
            state.published.final_version = max(state.published.final_version, version)
        self.view.publish(state, Update(scene=False, plan=True))

    # ------------------------------------------------------------ the baseline lane
    def _add_baseline(self, state: PlaygroundState, baseline: str | None) -> None:
        """Second phase of a full plan: queue its baseline overlay on the baseline lane (or take
        the overlay off), unless newer edits wait."""
        with state.lock:
            plan = state.published.plan
            if state.pending or plan is None or not plan.final:
                return
        if baseline is not None:
            with self._baseline_cond:
                self._baseline_jobs[state] = _BaselineJob(plan, baseline)
                self._baseline_cond.notify()
            return
        with self._baseline_cond:
            self._baseline_jobs.pop(state, None)
        if plan.baseline is None:
            return
        with state.lock:
            if state.published.plan is not plan:
                return
            state.published.plan = dataclasses.replace(plan, baseline=None)
        self.view.publish(state, Update(scene=False, plan=True))

    def _run_baselines(self) -> None:
        while True:
            with self._baseline_cond:
                while not self._stopping and not self._baseline_jobs:
                    self._baseline_cond.wait()
                if self._stopping:
                    return
                state = next(iter(self._baseline_jobs))
                job = self._baseline_jobs.pop(state)
                self._baseline_room = state
            try:
                self._baseline(state, job)
            except Exception:  # noqa: BLE001 - the server must outlive any failure of a publish
                traceback.print_exc(file=sys.stderr)
            finally:
                with self._baseline_cond:
                    self._baseline_room = None

    def _baseline(self, state: PlaygroundState, job: _BaselineJob) -> None:
        """Run one baseline and add it to its plan, if the room still shows that plan."""
        published = state.published
        started_s = time.monotonic()
        with state.lock:
            if not job.current(state) or published.plan is not job.plan:
                return
            published.baseline_running = (job.planner, started_s)
        run: BaselineRun | None = None
        error = None
        try:
            with bounded(_BaselineBound(self, state, job, started_s)):
                run = self.processes.run_baseline(job.plan.scenario, job.planner)
        except Cancelled:
            if time.monotonic() - started_s >= self.baseline_time_limit_s:
                error = f"baseline {job.planner} stopped at its time limit of {self.baseline_time_limit_s:g} s"
        except Exception as failure:  # noqa: BLE001 - a baseline that fails is shown, never fatal
            _report(failure)
            error = f"baseline {job.planner} failed ({_kind(failure)}): {failure}"
        finally:
            with state.lock:
                published.baseline_running = None
        with state.lock:
            if job.current(state) and published.plan is job.plan and not self._stopping:
                if run is not None:
                    published.plan = dataclasses.replace(job.plan, baseline=run)
                if error is not None:
                    published.error = error
        # Published in any case: the status line stops counting the run.
        self.view.publish(state, Update(scene=False, plan=True))

    def _autosave(self, state: PlaygroundState, doc: dict) -> None:
        """Keep the room's last loadable document on disc, so a reload or restart loses nothing."""
        try:
            parse_document(doc)
        except InvalidEdit:
            return
        try:
            write_json(state.workdir / "autosave.json", doc)
        except OSError as error:
            failure = f"autosave failed: {error}"
        else:
            failure = None
        with state.lock:
            changed = state.published.autosave_error != failure
            state.published.autosave_error = failure
        if changed:
            self.view.publish(state, Update(scene=False, plan=True))


def _kind(error: Exception) -> str:
    """The name a failure is shown by: a child's failure by the exception it raised there."""
    return error.kind if isinstance(error, ChildFailed) else type(error).__name__


def _report(error: Exception) -> None:
    """A failure on stderr: the traceback, unless its child printed it already."""
    if isinstance(error, ChildFailed):
        return
    if isinstance(error, ChildDied):
        print(f"visplan serve: {error}; a new one takes its place", file=sys.stderr)
        return
    traceback.print_exception(error, file=sys.stderr)
