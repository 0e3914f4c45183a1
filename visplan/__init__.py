"""visplan: visibility-aware planning for a micro aerial vehicle with a forward camera.

The public API (docs/formats.md)::

    scn = visplan.load_scenario("assets/scenarios/default.json")
    planner = visplan.Planner(scn)
    w = planner.velocity(y)
    W = planner.velocity_batch(Y)
    traj = visplan.simulate(scn, planner="cvf")
    img = visplan.camera_view(scn, y)
"""

from collections.abc import Sequence
from typing import Any

import numpy as np

from visplan.errors import VisplanError
from visplan.fields.cvf import CvfController, Planner, PlanningError
from visplan.scenario import Scenario, ScenarioError, load_scenario, save_scenario
from visplan.simulate import Trajectory, load_trajectory, save_trajectory, simulate


def camera_view(scn: Scenario, y: Sequence[float] | np.ndarray, **options: Any) -> np.ndarray:
    """Synthetic greyscale image ``(H, W) uint8`` seen from state ``y`` (see
    :func:`visplan.render.camera_view`)."""
    from visplan.render import camera_view as render_view

    return render_view(scn, y, **options)


__all__ = [
    "CvfController",
    "Planner",
    "PlanningError",
    "Scenario",
    "ScenarioError",
    "Trajectory",
    "VisplanError",
    "camera_view",
    "load_scenario",
    "load_trajectory",
    "save_scenario",
    "save_trajectory",
    "simulate",
]
