"""Planners that misbehave, for the sweep tests: the specs name them as
``tests.sweep_planners:<factory>`` and the runs import this module in their own processes,
so it imports nothing heavy (the import counts against the run's time limit)."""

from __future__ import annotations

import os
import signal


class _Raises:
    def velocity(self, t_s, y):
        raise RuntimeError("the planner broke down")


class _Hangs:
    def velocity(self, t_s, y):
        while True:
            pass


class _KillsItsProcess:
    def velocity(self, t_s, y):
        os.kill(os.getpid(), signal.SIGKILL)


def raising_planner(scn, segment):
    return _Raises()


def hanging_planner(scn, segment):
    return _Hangs()


def dying_planner(scn, segment):
    return _KillsItsProcess()


class _KillsItsWorker:
    def velocity(self, t_s, y):
        os.kill(os.getppid(), signal.SIGKILL)
        while True:
            pass


def worker_killing_planner(scn, segment):
    return _KillsItsWorker()
