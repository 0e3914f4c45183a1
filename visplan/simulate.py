"""Single-integrator simulation of a whole mission, and the trajectory file (docs/formats.md).

``y[k+1] = y[k] + w[k] dt`` with the yaw wrapped to (-pi, pi]; the step ``dt`` is fixed. Each
mission segment runs until its goal is within the goal tolerance, then the next one starts from
where the robot is; the run stops at ``t_max`` or when the last goal is reached.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from visplan import kernel as kernel_module
from visplan import metrics
from visplan.atomic import write_atomic
from visplan.baselines import CONTROLLERS
from visplan.fields.horizontal import wrap_angle
from visplan.scenario import (
    MAX_FLIGHT_S,
    MAX_ID_CHARS,
    MAX_STEPS,
    MAX_WORKSPACE_SIDE_M,
    MIN_DT_S,
    NonFinite,
    Scenario,
    ScenarioError,
    check_flight_time,
    check_text,
    parse_json,
    read_text_file,
    scenario_from_dict,
    scenario_to_dict,
)

if TYPE_CHECKING:
    from visplan.fields.cvf import SceneGeometry
    from visplan.mission import MissionController, SegmentSequence


class Cancelled(Exception):
    """A run given up because its caller's stop check (:func:`stop_when`) asked for it; not an
    error of the scenario."""


# A context variable rather than a parameter: a caller (the playground's planner threads) can
# bound every run made on its behalf, also those started by code it does not own.
_STOP_CHECK: contextvars.ContextVar[Callable[[], bool] | None] = contextvars.ContextVar("visplan_stop_check", default=None)


@contextlib.contextmanager
def stop_when(check: Callable[[], bool]) -> Iterator[None]:
    """Within this block (in this thread), :func:`simulate` calls ``check()`` before every step
    and raises :class:`Cancelled` as soon as it returns true."""
    token = _STOP_CHECK.set(check)
    try:
        yield
    finally:
        _STOP_CHECK.reset(token)


TRAJECTORY_FORMAT = "visplan-trajectory"
TRAJECTORY_VERSION = 1


@dataclass
class Trajectory:
    """A simulated run: ``state[k]`` at ``t[k]``; ``input[k]`` applied over ``[t[k], t[k+1])``
    (one fewer input than states); ``active_pois[k]`` the PoIs watched at ``t[k]``.

    :func:`visplan.simulate` and :func:`load_trajectory` make one; its file is the
    ``visplan-trajectory`` of docs/formats.md (:meth:`to_json`, :meth:`from_json`).

    Args:
        scenario: the scenario flown.
        planner: the registered planner's name (``visplan.baselines.CONTROLLERS``).
        dt: the fixed step [s].
        t: times ``(N,)`` [s], ``t[k] = k * dt``.
        state: states ``(N, 4)`` ``[x, y, z, yaw]`` (m, rad).
        input: inputs ``(N - 1, 4)`` ``[vx, vy, vz, wyaw]`` (m/s, rad/s).
        active_pois: the ids of the PoIs watched at each state.
        reached: whether the last goal was reached within ``t_max``.
        time_to_goal: when it was [s], else ``None``.
        metrics: ``max_violation`` per constraint (positive: broken) and the update times.
        update_times_s: each step's controller time [s] (not stored in the file).
        margins: each constraint's margin per step (not stored in the file).

    Examples:
        >>> import visplan
        >>> from visplan.scenario import load_bundled_scenario
        >>> traj = visplan.simulate(load_bundled_scenario("fig6_fov45"))
        >>> traj.reached, traj.state.shape, traj.input.shape, traj.dt, float(traj.t[1])
        (True, (668, 4), (667, 4), 0.02, 0.02)
        >>> traj.metrics["max_violation"]["fov_h"] < 0  # the PoI stayed inside the horizontal FoV
        True
    """

    scenario: Scenario
    planner: str
    dt: float
    t: np.ndarray
    state: np.ndarray
    input: np.ndarray
    active_pois: list[list[str]]
    reached: bool
    time_to_goal: float | None
    metrics: dict = field(default_factory=dict)
    update_times_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    margins: dict[str, np.ndarray] = field(default_factory=dict)
    """Per-step constraint margins (``visplan.metrics.trajectory_margins``) of a simulated run;
    not stored in the file, which keeps only their maxima."""

    def to_json(self) -> dict:
        """The trajectory file's content.

        Returns:
            A dict of JSON types (docs/formats.md), the scenario whole inside it.
        """
        return {
            "format": TRAJECTORY_FORMAT,
            "version": TRAJECTORY_VERSION,
            "scenario": scenario_to_dict(self.scenario),
            "planner": self.planner,
            "dt": self.dt,
            "t": self.t.tolist(),
            "state": self.state.tolist(),
            "input": self.input.tolist(),
            "active_pois": [list(ids) for ids in self.active_pois],
            "reached": self.reached,
            "time_to_goal": self.time_to_goal,
            "metrics": self.metrics,
        }

    @classmethod
    def from_json(cls, d: dict) -> Trajectory:
        """Read a trajectory dict (:meth:`to_json`'s, or a file's JSON).

        Checks what every reader relies on: the scenario; ``t`` evenly spaced by ``dt`` from 0
        (docs/formats.md: the step is fixed) and at most ``MAX_STEPS`` steps; one state of four
        finite numbers per time, near the workspace, the yaw wrapped to [-pi, pi]; one input
        fewer (or none); one ``active_pois`` entry per state naming the scenario's PoIs.

        Args:
            d: the trajectory's JSON object.

        Returns:
            The trajectory, without per-step ``margins`` and ``update_times_s``.

        Raises:
            ScenarioError: naming the field at fault (``t[1]``, ``scenario.pois[0].position``).

        Examples:
            >>> import visplan
            >>> from visplan.scenario import load_bundled_scenario
            >>> d = visplan.simulate(load_bundled_scenario("fig6_fov45")).to_json()
            >>> visplan.Trajectory.from_json(d).reached
            True
            >>> d["t"][1] = 0.5
            >>> visplan.Trajectory.from_json(d)
            Traceback (most recent call last):
            ...
            visplan.scenario.ScenarioError: t[1]: expected 1 * dt = 0.02 s (the step is fixed), got 0.5
        """
        if not isinstance(d, dict) or d.get("format") != TRAJECTORY_FORMAT:
            raise ScenarioError("format", f"expected {TRAJECTORY_FORMAT!r}")
        if d.get("version") != TRAJECTORY_VERSION or isinstance(d.get("version"), bool):
            raise ScenarioError("version", f"expected {TRAJECTORY_VERSION}, got {d.get('version')!r}")
        if "scenario" not in d:
            raise ScenarioError("scenario", "missing")
        try:
            scn = scenario_from_dict(d["scenario"])
        except ScenarioError as err:
            raise ScenarioError(f"scenario.{err.field}", err.message) from None
        planner = d.get("planner", "")
        if not isinstance(planner, str):
            raise ScenarioError("planner", f"expected a string, got {_kind(planner)}")
        check_text(planner, "planner", MAX_ID_CHARS)
        dt = _finite_number(d.get("dt", scn.planner.dt), "dt")
        if not dt >= MIN_DT_S:
            raise ScenarioError("dt", f"must be at least {MIN_DT_S:g} s (docs/limits.md), got {dt:g}")
        for name in ("t", "state"):
            if name not in d:
                raise ScenarioError(name, "missing")
        t = _number_rows(d["t"], "t", None)
        if not len(t):
            raise ScenarioError("t", "empty; a run holds at least its start")
        if len(t) > MAX_STEPS + 1:
            raise ScenarioError("t", f"{len(t)} times; at most {MAX_STEPS + 1} (docs/limits.md)")
        # Before the clock check, whose products a step of 1e308 s would overflow.
        if not dt <= MAX_FLIGHT_S:
            raise ScenarioError("dt", f"at most {MAX_FLIGHT_S:g} s (docs/limits.md), got {dt:g}")
        check_flight_time(dt, len(t) - 1)
        off_clock = np.abs(t - dt * np.arange(len(t))) > 1e-6 * dt * np.maximum(1.0, np.arange(len(t)))
        if np.any(off_clock):
            k = int(np.argmax(off_clock))
            raise ScenarioError(f"t[{k}]", f"expected {k} * dt = {k * dt:g} s (the step is fixed), got {t[k]:g}")
        state = _number_rows(d["state"], "state", 4)
        if len(state) != len(t):
            raise ScenarioError("state", f"needs one row per time ({len(t)}), got {len(state)}")
        _check_states(state, scn)
        inputs = _number_rows(d.get("input", []), "input", 4)
        if len(inputs) not in (len(t) - 1, 0):
            raise ScenarioError("input", f"needs one row fewer than the states ({len(t) - 1}), got {len(inputs)}")
        active = _active_pois(d.get("active_pois"), len(t), set(scn.poi_ids))
        reached = d.get("reached", False)
        if not isinstance(reached, bool):
            raise ScenarioError("reached", f"expected true or false, got {_kind(reached)}")
        time_to_goal = d.get("time_to_goal")
        if time_to_goal is not None:
            time_to_goal = _finite_number(time_to_goal, "time_to_goal")
        run_metrics = d.get("metrics", {})
        if not isinstance(run_metrics, dict):
            raise ScenarioError("metrics", f"expected an object, got {_kind(run_metrics)}")
        return cls(
            scenario=scn,
            planner=planner,
            dt=dt,
            t=t,
            state=state,
            input=inputs,
            active_pois=active,
            reached=reached,
            time_to_goal=time_to_goal,
            metrics=dict(run_metrics),
        )


def _kind(value) -> str:
    """What a JSON value is, for a message."""
    if isinstance(value, NonFinite):
        return f"{value.token} (not a JSON number)"
    for kinds, name in ((bool, "a boolean"), ((int, float), "a number"), (str, "a string"),
                        (dict, "an object"), (list, "an array")):
        if isinstance(value, kinds):
            return name
    return "null" if value is None else type(value).__name__


def _finite_number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(where, f"expected a number, got {_kind(value)}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise ScenarioError(where, "not a finite number")
    return number


def _number_rows(value, where: str, width: int | None) -> np.ndarray:
    """An array of finite numbers: ``(N,)`` for ``width`` None, else ``(N, width)``; the first
    bad element is named (``state[12][3]``)."""
    if not isinstance(value, list):
        raise ScenarioError(where, f"expected an array, got {_kind(value)}")
    expected = (len(value),) if width is None else (len(value), width)
    try:
        arr = np.array(value)
    except (ValueError, OverflowError):  # rows of different lengths, an integer too large
        arr = np.zeros(0, dtype=object)
    # numpy would read "1.5" or true as numbers: only an array it reads as numbers is taken whole.
    if arr.dtype.kind in "iuf" and (arr.shape == expected or not value):
        arr = arr.astype(float).reshape(expected)
        if np.all(np.isfinite(arr)):
            return arr
    rows = []
    for i, row in enumerate(value):
        if width is None:
            rows.append(_finite_number(row, f"{where}[{i}]"))
            continue
        if not isinstance(row, list) or len(row) != width:
            shown = f"{len(row)} values" if isinstance(row, list) else _kind(row)
            raise ScenarioError(f"{where}[{i}]", f"expected a row of {width} numbers, got {shown}")
        rows.append([_finite_number(v, f"{where}[{i}][{j}]") for j, v in enumerate(row)])
    return np.array(rows, dtype=float).reshape(expected)


def _check_states(state: np.ndarray, scn: Scenario) -> None:
    """States near the workspace (a run that left it by more than the loader's reach of
    ``MAX_WORKSPACE_SIDE_M`` is not a run of this scenario) with the yaw wrapped."""
    far = scn.workspace.beyond_reach(state[:, :3])
    if np.any(far):
        k = int(np.argmax(far))
        raise ScenarioError(f"state[{k}]", f"position more than {MAX_WORKSPACE_SIDE_M:g} m outside the workspace "
                            "(docs/limits.md)")
    unwrapped = np.abs(state[:, 3]) > math.pi + 1e-9
    if np.any(unwrapped):
        k = int(np.argmax(unwrapped))
        raise ScenarioError(f"state[{k}][3]", f"yaw {state[k, 3]:g} rad is not wrapped to [-pi, pi]")


def _active_pois(value, n_states: int, known: set[str]) -> list[list[str]]:
    if not isinstance(value, list):
        raise ScenarioError("active_pois", f"expected an array, got {_kind(value)}")
    if len(value) != n_states:
        raise ScenarioError("active_pois", f"needs one entry per state ({n_states}), got {len(value)}")
    active = []
    for k, ids in enumerate(value):
        if not isinstance(ids, list):
            raise ScenarioError(f"active_pois[{k}]", f"expected an array of PoI ids, got {_kind(ids)}")
        for poi_id in ids:
            if not isinstance(poi_id, str) or poi_id not in known:
                shown = repr(poi_id) if isinstance(poi_id, str) else _kind(poi_id)
                raise ScenarioError(f"active_pois[{k}]", f"unknown PoI {shown} (the scenario has "
                                    f"{', '.join(sorted(known)) or 'none'})")
        active.append(list(ids))
    return active


def save_trajectory(traj: Trajectory, path: str | os.PathLike) -> Path:
    """Write a trajectory file atomically: a crash or a full disk half-way leaves the previous
    file whole (:func:`visplan.atomic.write_atomic`).

    Args:
        traj: the run.
        path: the file to write (``visplan-trajectory`` version 1, docs/formats.md).

    Returns:
        The path written.

    Raises:
        visplan.atomic.WriteError: the file cannot be written.

    Examples:
        >>> import pathlib, tempfile, visplan
        >>> from visplan.scenario import load_bundled_scenario
        >>> traj = visplan.simulate(load_bundled_scenario("fig6_fov45"), planner="naive")
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = visplan.save_trajectory(traj, pathlib.Path(tmp) / "naive.json")
        ...     again = visplan.load_trajectory(path)
        >>> again.planner, bool((again.state == traj.state).all()), again.metrics == traj.metrics
        ('naive', True, True)
    """
    return write_atomic(path, json.dumps(traj.to_json()) + "\n")


MAX_TRAJECTORY_BYTES = 100_000_000
"""Largest trajectory file read [bytes]: ``MAX_STEPS`` steps of a run take about 40 MB."""


def load_trajectory(path: str | os.PathLike) -> Trajectory:
    """Read a trajectory file (what ``visplan run --out`` and :func:`save_trajectory` write).

    Args:
        path: the file (at most :data:`MAX_TRAJECTORY_BYTES`).

    Returns:
        The trajectory, as :meth:`Trajectory.from_json` reads it.

    Raises:
        ScenarioError: naming the field (``state[12][3]``) and, in ``err.path``, the file.

    Examples:
        >>> import pathlib, tempfile, visplan
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = pathlib.Path(tmp) / "run.json"
        ...     _ = path.write_text('{"format": "visplan-trajectory", "version": 2}')
        ...     try:
        ...         visplan.load_trajectory(path)
        ...     except visplan.ScenarioError as err:
        ...         print(err, "| in", pathlib.Path(err.path).name)
        version: expected 1, got 2 | in run.json
    """
    source = os.fspath(path)
    d = parse_json(read_text_file(path, MAX_TRAJECTORY_BYTES), source)
    try:
        return Trajectory.from_json(d)
    except ScenarioError as err:
        raise err.with_path(source) from None


def mission_controller(
    scn: Scenario, planner: str = "cvf", scene: SceneGeometry | None = None, guarded: bool = True,
    guard_bound: bool = True,
) -> MissionController | SegmentSequence:
    """The controller that runs a whole mission with the named planner (``scene``: a shared
    :class:`visplan.fields.cvf.SceneGeometry` of ``scn`` for the CVF; ``guarded=False``: the
    CVF without its discrete guard; ``guard_bound=False``: the guard checks every step in full)."""
    from visplan.mission import MissionController, SegmentSequence

    if planner not in CONTROLLERS:
        raise ScenarioError("planner", f"unknown planner {planner!r}; choose from {', '.join(CONTROLLERS)}")
    if planner == "cvf":
        return MissionController(scn, scene, guarded, guard_bound)
    return SegmentSequence(scn, CONTROLLERS[planner])


def simulate(
    scn: Scenario, planner: str = "cvf", scene: SceneGeometry | None = None, guarded: bool = True,
    guard_bound: bool = True, kernel: str | None = None,
) -> Trajectory:
    """Run the whole mission with the named controller (``visplan.baselines.CONTROLLERS``).

    ``scene``: the scenario's :class:`visplan.fields.cvf.SceneGeometry` when the caller has one
    already (the playground shares it with its field layer), so the geometry is built once.
    ``guarded=False`` flies the CVF without its discrete guard (the safety net that shrinks an
    input whose step would leave the admissible set), to show the field keeps it by itself.
    ``guard_bound=False`` has the guard check every step in full instead of skipping the checks
    that a bound from the last full one proves (:class:`visplan.fields.cvf.CvfController`): the
    same flight, slower; the reference the bound is tested against.
    ``kernel``: ``c`` flies the CVF's steps in the C kernel, ``python`` in the Python reference
    (default: ``$VISPLAN_KERNEL``, else ``c``; :mod:`visplan.kernel`). With the C kernel a stop
    check is called every :data:`visplan.kernel.STOP_CHECK_STEPS` steps.

    Raises ``PlanningError`` (a ``ValueError`` with ``field``) when the CVF refuses a start or goal,
    :class:`Cancelled` when the stop check of an enclosing :func:`stop_when` says so.
    """
    stop = _STOP_CHECK.get()
    dt = float(scn.planner.dt)
    n_max = int(math.ceil(float(scn.planner.t_max) / dt - 1e-9))
    controller = mission_controller(scn, planner, scene, guarded, guard_bound)
    y = tuple(float(v) for v in scn.start)
    controller.start(y)
    module = kernel_module.extension(kernel) if planner == "cvf" else None
    if module is not None:
        from visplan.mission import MissionController

        assert isinstance(controller, MissionController), "the CVF's controller"
        flight = kernel_module.fly(controller, y, n_max, stop, module)
        reached = controller.finished(tuple(flight.states[-1]))
        return _trajectory(scn, planner, dt, flight.states, flight.inputs, flight.active_pois, reached,
                           flight.step_s, flight.guard_interventions, None)
    states = [y]
    inputs = []
    active = []
    times = []
    clock = time.perf_counter
    while not controller.finished(y) and len(inputs) < n_max:
        if stop is not None and stop():
            raise Cancelled(f"stopped after {len(inputs)} of at most {n_max} steps")
        tic = clock()
        w = controller.velocity(len(inputs) * dt, y)
        times.append(clock() - tic)
        w = tuple(w.tolist())
        active.append(list(controller.active_pois))
        inputs.append(w)
        y = (y[0] + w[0] * dt, y[1] + w[1] * dt, y[2] + w[2] * dt, wrap_angle(y[3] + w[3] * dt))
        states.append(y)
    reached = controller.finished(y)
    active.append(list(controller.active_pois))
    return _trajectory(scn, planner, dt, np.array(states, dtype=float), np.array(inputs, dtype=float).reshape(-1, 4),
                       active, reached, np.array(times), controller.guard_interventions, controller.solve_times_s)


def _trajectory(scn: Scenario, planner: str, dt: float, state_arr: np.ndarray, input_arr: np.ndarray,
                active: list[list[str]], reached: bool, times_arr: np.ndarray, interventions: int | None,
                solves: list[float] | None) -> Trajectory:
    """A flown run with its per-step margins and metrics."""
    per_step = metrics.trajectory_margins(scn, state_arr, active)
    run_metrics = metrics.trajectory_metrics(scn, state_arr, input_arr, active, times_arr, per_step)
    if interventions is not None:
        run_metrics["guard_interventions"] = int(interventions)
    if solves:
        # An MPC holds its input between solves: its update time above is mostly the held
        # calls, so the solves are reported on their own.
        solves_us = np.asarray(solves) * 1e6
        run_metrics["solve_time_us"] = {"median": float(np.median(solves_us)), "p95": float(np.percentile(solves_us, 95))}
    return Trajectory(
        scenario=scn,
        planner=planner,
        dt=dt,
        t=np.arange(len(state_arr)) * dt,
        state=state_arr,
        input=input_arr,
        active_pois=active,
        reached=reached,
        time_to_goal=len(input_arr) * dt if reached else None,
        metrics=run_metrics,
        update_times_s=times_arr,
        margins=per_step,
    )
