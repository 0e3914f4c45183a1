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
    """The synthetic onboard camera's greyscale picture from a state.

    The scene as the camera sees it (pinhole, looking along the heading): the floor, the
    obstacles' prisms and each PoI's AprilTag marker (:func:`visplan.render.camera_view`,
    which checks every argument; build a :class:`visplan.render.Renderer` for many frames).

    Args:
        scn: the scenario.
        y: the camera's state ``[x, y, z, yaw]`` (m, rad).
        **options: ``distortion`` (five plumb-bob coefficients or ``None``), ``blur`` (px),
            ``noise`` (grey levels), ``rng`` (a ``numpy.random.Generator`` for the noise).

    Returns:
        The picture ``(H, W)`` ``uint8``, of the scenario's camera resolution.

    Raises:
        VisplanError: naming the argument: another kind of ``scn``, a bad ``y``, an unknown
            option or a value out of its range.

    Examples:
        >>> import visplan
        >>> from visplan.scenario import load_bundled_scenario
        >>> scn = load_bundled_scenario("default")
        >>> image = visplan.camera_view(scn, scn.start)
        >>> image.shape, image.dtype.name, bool((visplan.camera_view(scn, scn.start) == image).all())
        ((324, 324), 'uint8', True)
        >>> visplan.camera_view(scn, scn.start, zoom=2)
        Traceback (most recent call last):
        ...
        visplan.errors.VisplanError: zoom: unknown option of camera_view (it takes distortion, blur, noise, rng)
    """
    from visplan.render import camera_view as render_view

    for name in options:
        if name not in _CAMERA_OPTIONS:
            raise VisplanError(f"unknown option of camera_view (it takes {', '.join(_CAMERA_OPTIONS)})", name)
    return render_view(scn, y, **options)


def simulate(scn: Scenario, planner: str = "cvf", **options: Any) -> Trajectory:
    """Fly a scenario's whole mission with a registered planner.

    The arguments are checked first: anything but a valid scenario, a known planner and
    options of the right kinds raises :class:`VisplanError` naming the argument. The CVF's
    run checks its start and goal and flies with the discrete guard; a baseline flies as it
    is, so that its violations show in the metrics.

    Args:
        scn: the scenario.
        planner: a name in ``visplan.baselines.CONTROLLERS`` (``cvf``, ``naive``, ``gvg``,
            ``occmpc``, ``straight`` and any registered since).
        **options: ``scene`` (a shared :class:`visplan.fields.cvf.SceneGeometry`),
            ``guarded`` and ``guard_bound`` (bools), ``kernel`` (``"c"``, ``"python"`` or
            ``None``); :func:`visplan.simulate.simulate` says what each does.

    Returns:
        The run, with every constraint's margin per step in ``traj.margins``.

    Raises:
        ScenarioError: an invalid scenario or an unknown planner.
        PlanningError: a start or goal the CVF refuses, naming it and the constraint.
        VisplanError: an unknown option or one of the wrong kind.

    Examples:
        >>> import visplan
        >>> from visplan.scenario import load_bundled_scenario
        >>> scn = load_bundled_scenario("fig6_fov45")
        >>> cvf, naive = visplan.simulate(scn), visplan.simulate(scn, planner="naive")
        >>> cvf.reached, cvf.metrics["max_violation"]["fov_h"] <= 0.0  # the PoI stays in view
        (True, True)
        >>> naive.metrics["max_violation"]["fov_h"] > 0.0  # the naive field loses it
        True
        >>> visplan.simulate(scn, planner="fast")
        Traceback (most recent call last):
        ...
        visplan.scenario.ScenarioError: planner: unknown planner 'fast'; choose from cvf, naive, ...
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
