"""The planners by name: the CVF and the baselines of the paper's evaluation.

Each entry of :data:`CONTROLLERS` is a :class:`PlannerEntry`: a factory that builds a
:class:`Controller` for one mission segment, with the colour its runs have in every figure.
A controller has ``velocity(t_s, y) -> (4,)``, the input applied over ``[t, t + dt)``. Only the
CVF carries the discrete guard; the baselines run as they are, so that their violations show.
A new planner is one entry here (the command line, the comparison, the sweeps and the
playground list what is here).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from visplan.scenario import MissionSegment, Scenario


class Controller(Protocol):
    """A feedback law for one mission segment."""

    def velocity(self, t_s: float, y: np.ndarray) -> np.ndarray:
        """The input ``[vx, vy, vz, wyaw]`` (m/s, rad/s) at time ``t_s`` from state ``y``."""
        ...


@dataclass(frozen=True)
class PlannerEntry:
    """A planner in the registry: ``build(scenario, segment)`` makes its controller;
    ``colour`` (a matplotlib colour) draws its runs, ``None`` for the figures' own cycle."""

    build: Callable[[Scenario, MissionSegment], Controller]
    colour: str | None = None

    def __call__(self, scn: Scenario, segment: MissionSegment) -> Controller:
        return self.build(scn, segment)


def _cvf(scn: Scenario, segment: MissionSegment) -> Controller:
    from visplan.fields.cvf import CvfController, Planner

    return CvfController(Planner(scn, segment), scn.planner.dt)


def _naive(scn: Scenario, segment: MissionSegment) -> Controller:
    from visplan.baselines.naive import NaiveController

    return NaiveController(scn, segment)


def _gvg(scn: Scenario, segment: MissionSegment) -> Controller:
    from visplan.baselines.gvg import GvgController

    return GvgController(scn, segment)


def _occmpc(scn: Scenario, segment: MissionSegment) -> Controller:
    from visplan.baselines.occmpc import OccMpcController

    return OccMpcController(scn, segment)


def _straight(scn: Scenario, segment: MissionSegment) -> Controller:
    from visplan.baselines.straight import StraightController

    return StraightController(scn, segment)


# The paper's colours where it has them (Fig. 11: proposed blue, GVG red, OccMPC purple).
CONTROLLERS: dict[str, PlannerEntry] = {
    "cvf": PlannerEntry(_cvf, "tab:blue"),
    "naive": PlannerEntry(_naive, "tab:green"),
    "gvg": PlannerEntry(_gvg, "tab:red"),
    "occmpc": PlannerEntry(_occmpc, "tab:purple"),
    "straight": PlannerEntry(_straight, "tab:orange"),
}
"""Planner name -> :class:`PlannerEntry`. A sweep's ``module:function`` planner joins it in the
process that flies it."""


def planner_colour(name: str) -> str | None:
    """The colour of planner ``name``'s runs in figures (``None``: not registered, or none)."""
    entry = CONTROLLERS.get(name)
    return entry.colour if entry is not None else None
