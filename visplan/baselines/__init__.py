"""Controllers by name: the CVF and the baselines of the paper's evaluation.

Each entry builds a controller for one mission segment; a controller has
``velocity(t_s, y) -> (4,)``, the input applied over ``[t, t + dt)``. Only the CVF carries the
discrete guard; the baselines run as they are, so that their violations show.
"""

from __future__ import annotations


def _cvf(scn, segment):
    from visplan.fields.cvf import CvfController, Planner

    return CvfController(Planner(scn, segment), scn.planner.dt)


def _naive(scn, segment):
    from visplan.baselines.naive import NaiveController

    return NaiveController(scn, segment)


def _gvg(scn, segment):
    from visplan.baselines.gvg import GvgController

    return GvgController(scn, segment)


def _occmpc(scn, segment):
    from visplan.baselines.occmpc import OccMpcController

    return OccMpcController(scn, segment)


def _straight(scn, segment):
    from visplan.baselines.straight import StraightController

    return StraightController(scn, segment)


CONTROLLERS = {"cvf": _cvf, "naive": _naive, "gvg": _gvg, "occmpc": _occmpc, "straight": _straight}
"""Planner name -> ``factory(scenario, segment) -> controller``."""
