"""Planner processes: the core's planning runs in child processes that the server can kill.

A plan holds the interpreter it runs in, and Python lets one thread run at a time; so the
server keeps its own interpreter for the browsers (a timeline scrub, a camera move) and hands
every plan and baseline run to a child process. The children are few and persistent: started
when the pool starts, from a fork server that has imported the planner once (``forkserver``
with those modules preloaded; a plain ``fork`` is not safe in a process with threads): a new
child answers in about 5 ms here, where a spawned one takes 0.2 s and half a second more for
its first plan, importing what the fork server had imported.

A thread that wants a result takes an idle child (starting one if none is idle), sends it the
job and waits, looking at the stop check of its :func:`bounded` block every ``POLL_S``. When
the check says stop, the child is killed (``SIGKILL``: whatever it was doing, the geometry
built before a run included) and a fresh one takes its place; the thread raises
:class:`~visplan.simulate.Cancelled` as an in-process run would. A child that dies by itself
(a crash, the kernel's OOM killer) raises :class:`ChildDied` and is replaced likewise.

A script run by its path (``python script.py``, not ``python -m``) is imported again by every
child, as ``multiprocessing`` does with any main module: it must keep its work under ``if
__name__ == "__main__"``, and its imports add to a child's start (``python -m visplan serve``
and ``python -m pytest`` start a child in milliseconds).

What goes over the pipe is pickled: the document and, of the previous plan, only its virtual
obstacle layers (the one part :func:`~visplan_app.plan.compute_plan` reuses; a whole default
plan is about 330 kB and 2 ms of pickling each way, the layers under a kilobyte), and back the
new :class:`~visplan_app.plan.Plan`.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterator
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Protocol

from visplan.errors import VisplanError
from visplan.scenario import Scenario
from visplan.simulate import Cancelled, stop_when

from .plan import BaselineRun, Plan, VirtualLayer, compute_plan, run_baseline

#: How often a thread waiting on a child looks at its stop check (s): a tenth of the shortest
#: grace a run is given before it yields, and cheap (a poll of a pipe).
POLL_S = 0.01

#: The modules a child needs, imported once by the fork server (the planner, shapely, numpy).
PRELOAD = ("visplan_app.processes",)

#: How long a killed or stopped child may take to be reaped (s).
REAP_S = 5.0


class ChildDied(RuntimeError):
    """A planner process ended while it worked (a crash, a kill from outside)."""


class ChildFailed(RuntimeError):
    """A job raised something other than a ``VisplanError`` (which is raised again as it was) in
    its child; ``kind`` is the exception's type name (the traceback went to the child's stderr,
    which is the server's). A result that cannot be pickled is one such failure."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class RunBound(Protocol):
    """When a run is given up: ``expired()`` is asked while it runs; ``stepping()`` is told once
    the run reaches its first simulation step (before that the geometry is being built)."""

    def stepping(self) -> None: ...

    def expired(self) -> bool: ...


_BOUND: ContextVar[RunBound | None] = ContextVar("visplan_app_run_bound", default=None)


@contextlib.contextmanager
def bounded(bound: RunBound) -> Iterator[None]:
    """Give up the runs inside the block once ``bound`` expires: a run in this thread between two
    simulation steps (:func:`visplan.simulate.stop_when`), a run in a child at once."""

    def check() -> bool:
        bound.stepping()
        return bound.expired()

    token = _BOUND.set(bound)
    try:
        with stop_when(check):
            yield
    finally:
        _BOUND.reset(token)


@dataclass(frozen=True)
class Reused:
    """What a child gets of the previous plan: the parts :func:`compute_plan` reuses."""

    virtual: tuple[VirtualLayer, ...]


def _plan_job(doc: dict, version: int, reused: Reused | None, horizon_s: float | None) -> Plan:
    return compute_plan(doc, version, reused, horizon_s=horizon_s)


def _serve(conn: multiprocessing.connection.Connection) -> None:
    """A child's loop: a job in, its outcome out, until the server closes the pipe."""
    # Ctrl-C in a terminal reaches the whole process group; the server decides what stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            function, args = conn.recv()
        except (EOFError, OSError):
            return
        stepping = False

        def told() -> bool:
            nonlocal stepping
            if not stepping:
                stepping = True
                conn.send(("stepping", None))
            return False

        try:
            with stop_when(told):
                result = function(*args)
            conn.send(("done", result))
        except VisplanError as error:
            # The user's error (an unplannable edit, say) crosses whole: it pickles intact.
            conn.send(("raised", error))
        except Exception as error:  # noqa: BLE001 - every failure goes back to the server
            traceback.print_exc(file=sys.stderr)
            conn.send(("failed", (type(error).__name__, str(error))))


class _Child:
    """One planner process and the server's end of its pipe."""

    def __init__(self, context):
        self.conn, child_end = context.Pipe()
        self.process = context.Process(target=_serve, args=(child_end,), name="visplan-planner", daemon=True)
        self.process.start()
        child_end.close()

    def run(self, function: Callable, args: tuple, bound: RunBound | None):
        """The job's result; :class:`Cancelled` (the child killed) once ``bound`` expires."""
        try:
            self.conn.send((function, args))
            while True:
                if self.conn.poll(POLL_S):
                    kind, value = self.conn.recv()
                    if kind == "stepping":
                        if bound is not None:
                            bound.stepping()
                        continue
                    break
                if bound is not None and bound.expired():
                    self.kill()
                    raise Cancelled("the planner process was stopped")
        except (EOFError, OSError) as error:
            self.kill()
            raise ChildDied(f"the planner process died ({self.exit_text()})") from error
        if kind == "raised":
            raise value
        if kind == "failed":
            raise ChildFailed(*value)
        return value

    def exit_text(self) -> str:
        code = self.process.exitcode
        if code is None:
            return "no exit status"
        if code < 0:
            return f"signal {signal.Signals(-code).name}"
        return f"exit status {code}"

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(REAP_S)
        self.conn.close()


class PlanProcesses:
    """``size`` persistent planner processes (see the module docstring); ``compute_plan`` and
    ``run_baseline`` take the arguments of their namesakes in :mod:`visplan_app.plan`.

    ``method``: the ``multiprocessing`` start method, ``"forkserver"`` (the modules of
    ``PRELOAD`` imported once for all children) or ``"spawn"`` (each child imports them).
    """

    def __init__(self, size: int = 1, method: str = "forkserver"):
        if size < 1:
            raise ValueError(f"size: need at least 1, got {size}")
        self.size = size
        self._context = multiprocessing.get_context(method)
        if method == "forkserver":
            self._context.set_forkserver_preload(list(PRELOAD))
        self._lock = threading.Lock()
        self._idle: list[_Child] = []
        self._busy: set[_Child] = set()
        self._stopped = False

    def start(self) -> None:
        """Start the children now, so that the first plan does not wait for them."""
        children = [_Child(self._context) for _ in range(self.size)]
        with self._lock:
            self._idle.extend(children)

    def stop(self) -> None:
        """Kill every child, idle or working (a working one's thread gets :class:`ChildDied`
        or, if its stop check says so first, :class:`Cancelled`)."""
        with self._lock:
            self._stopped = True
            children, self._idle = [*self._idle, *self._busy], []
        for child in children:
            child.kill()

    def __enter__(self) -> PlanProcesses:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def pids(self) -> tuple[list[int], list[int]]:
        """The process ids of the children: (working, idle)."""
        with self._lock:
            working, idle = list(self._busy), list(self._idle)
        return [c.process.pid for c in working if c.process.pid], [c.process.pid for c in idle if c.process.pid]

    def compute_plan(self, doc: dict, version: int, previous: Plan | None = None, horizon_s: float | None = None) -> Plan:
        reused = Reused(previous.virtual) if previous is not None else None
        return self._run(_plan_job, (doc, version, reused, horizon_s))

    def run_baseline(self, scn: Scenario, planner: str) -> BaselineRun:
        return self._run(run_baseline, (scn, planner))

    def _run(self, function: Callable, args: tuple):
        child = self._take()
        try:
            return child.run(function, args, _BOUND.get())
        finally:
            self._give_back(child)

    def _take(self) -> _Child:
        with self._lock:
            if self._stopped:
                raise Cancelled("the planner processes are stopped")
            child = self._idle.pop() if self._idle else None
            if child is not None:
                self._busy.add(child)
                return child
        child = _Child(self._context)
        with self._lock:
            self._busy.add(child)
        return child

    def _give_back(self, child: _Child) -> None:
        """Back to the idle ones after its job, or, killed or dead, replaced by a fresh one."""
        alive = child.process.is_alive()
        with self._lock:
            self._busy.discard(child)
            keep = alive and not self._stopped and len(self._idle) < self.size
            if keep:
                self._idle.append(child)
        if not keep:
            child.kill()
        if not alive:
            self._replace()

    def _replace(self) -> None:
        """A fresh child for one killed or dead, so that the next job finds one started."""
        with self._lock:
            if self._stopped or len(self._idle) + len(self._busy) >= self.size:
                return
        child = _Child(self._context)
        with self._lock:
            if self._stopped:
                stale = child
            else:
                self._idle.append(child)
                stale = None
        if stale is not None:
            stale.kill()

