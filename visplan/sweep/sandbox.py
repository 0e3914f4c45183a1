"""A child process that flies runs one at a time, so that a time limit can stop any of them.

A thread cannot be stopped from outside, and a run that loops in Python or in a C extension
ignores every request to end. :class:`Sandbox` therefore keeps one child Python process
(``python -m visplan.sweep.sandbox``) started once and reused: each run is sent to it through a
pipe, and its row comes back the same way. A run that passes its time limit gets its child
killed (``SIGKILL``) and replaced by a fresh one before the next run; a run that kills its
child (a crash, ``os._exit``) is recorded as ``lost`` with the exit status. The child's
stdout is discarded, so a chatty planner cannot corrupt the pipe; its stderr is kept in a
temporary file and its last line goes into a ``lost`` row. The child ends when its parent
does, whether it is waiting for a run or stuck in one.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from multiprocessing.connection import Connection
from typing import Any

from visplan.sweep.runs import execute_run, failed_row
from visplan.sweep.spec import RunSpec

STARTUP_TIMEOUT_S = 120.0
"""Longest wait for a child to import visplan and say it is ready [s]."""

PARENT_CHECK_S = 0.5
"""How often a child looks whether its parent is still alive [s]."""

EXIT_WAIT_S = 5.0
"""How long a child whose pipe closed gets to exit before it is killed [s]."""


class SandboxError(RuntimeError):
    """A child process that did not start."""


class Sandbox:
    """One child process flying runs; not thread-safe (one per thread that runs)."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self._to_child: Connection | None = None
        self._from_child: Connection | None = None
        self._stderr = None

    def run(self, run: RunSpec) -> dict[str, Any]:
        """The row of ``run``, flown in the child within ``run.time_limit_s``."""
        if self._proc is None:
            self._start()
        to_child, from_child = self._to_child, self._from_child
        assert to_child is not None and from_child is not None, "_start connects both ends"
        try:
            to_child.send(run)
            if from_child.poll(run.time_limit_s):
                return from_child.recv()
        except (EOFError, OSError):
            return failed_row(run, "lost", self._death())
        self.close()
        return failed_row(run, "timeout", f"stopped at the time limit of {run.time_limit_s:g} s")

    def close(self) -> None:
        """Kill the child, if there is one."""
        if self._proc is None:
            return
        self._proc.kill()
        self._proc.wait()
        for end in (self._to_child, self._from_child, self._stderr):
            if end is not None:
                end.close()
        self._proc = None

    def _start(self) -> None:
        request_r, request_w = os.pipe()
        result_r, result_w = os.pipe()
        self._stderr = tempfile.TemporaryFile()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "visplan.sweep.sandbox", str(request_r), str(result_w)],
            pass_fds=(request_r, result_w), stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=self._stderr)
        os.close(request_r)
        os.close(result_w)
        self._to_child = Connection(request_w, readable=False)
        self._from_child = Connection(result_r, writable=False)
        try:
            ready = self._from_child.poll(STARTUP_TIMEOUT_S) and self._from_child.recv()
        except (EOFError, OSError):
            ready = False
        if ready != "ready":
            reason = self._death()
            raise SandboxError(f"the run process did not start: {reason}")

    def _death(self) -> str:
        """Why the child is gone, once it is: its exit status and its last line on stderr."""
        proc, stderr = self._proc, self._stderr
        assert proc is not None and stderr is not None, "only a started child dies"
        try:
            code = proc.wait(timeout=EXIT_WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        stderr.seek(0)
        lines = stderr.read().decode(errors="replace").strip().splitlines()
        self.close()
        if code < 0:
            status = f"killed by {signal.Signals(-code).name}"
        else:
            status = f"exited with code {code}"
        return f"the run's process {status}" + (f": {lines[-1]}" if lines else "")


def _exit_with_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_CHECK_S)
    os._exit(1)


def serve(request_fd: int, result_fd: int) -> None:
    """The child's loop: a run in, its row out, until the parent closes the pipe."""
    inbox = Connection(request_fd, writable=False)
    outbox = Connection(result_fd, readable=False)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    cache: OrderedDict = OrderedDict()
    outbox.send("ready")
    while True:
        try:
            run = inbox.recv()
        except EOFError:
            return
        outbox.send(execute_run(run, cache))


if __name__ == "__main__":
    serve(int(sys.argv[1]), int(sys.argv[2]))
