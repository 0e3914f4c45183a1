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

from visplan.baselines import CONTROLLERS
from visplan.errors import VisplanError, echo
from visplan.fields.cvf import CvfController, Planner, PlanningError, SceneGeometry
from visplan.scenario import Scenario, ScenarioError, load_scenario, save_scenario, validate_scenario
from visplan.simulate import Trajectory, load_trajectory, save_trajectory
from visplan.simulate import simulate as _simulate

_CAMERA_OPTIONS = ("distortion", "blur", "noise", "rng")


def camera_view(scn: Scenario, y: Sequence[float] | np.ndarray, **options: Any) -> np.ndarray:
    """Synthetic greyscale image ``(H, W) uint8`` seen from state ``y`` (see
    :func:`visplan.render.camera_view`, which checks every argument)."""
    from visplan.render import camera_view as render_view

    for name in options:
        if name not in _CAMERA_OPTIONS:
            raise VisplanError(f"unknown option of camera_view (it takes {', '.join(_CAMERA_OPTIONS)})", name)
    return render_view(scn, y, **options)


def simulate(scn: Scenario, planner: str = "cvf", **options: Any) -> Trajectory:
    """Fly the scenario ``scn`` with the controller ``planner`` (one of
    ``visplan.baselines.CONTROLLERS``) and return the run (see :func:`visplan.simulate.simulate`
    for ``options``: ``scene``, ``guarded``, ``guard_bound``, ``kernel``).

    The arguments are checked first: anything but a valid scenario, a known planner and
    options of the right kinds raises :class:`VisplanError` naming the argument.
    """
    if not isinstance(scn, Scenario):
        raise VisplanError(f"expected a visplan.Scenario, got {type(scn).__name__}", "scn")
    validate_scenario(scn)
    if not isinstance(planner, str) or planner not in CONTROLLERS:
        raise ScenarioError("planner", f"unknown planner {echo(planner)}; choose from {', '.join(CONTROLLERS)}")
    for name, value in options.items():
        kinds = _SIMULATE_OPTIONS.get(name)
        if kinds is None:
            raise VisplanError(f"unknown option of simulate (it takes {', '.join(_SIMULATE_OPTIONS)})", name)
        if not isinstance(value, kinds):
            raise VisplanError(
                f"expected {' or '.join(k.__name__ for k in kinds)}, got {type(value).__name__}", name)
    return _simulate(scn, planner, **options)


_SIMULATE_OPTIONS: dict[str, tuple[type, ...]] = {
    "scene": (SceneGeometry, type(None)), "guarded": (bool,), "guard_bound": (bool,), "kernel": (str, type(None)),
}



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
