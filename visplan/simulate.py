"""Single-integrator simulation of a whole mission, and the trajectory file (FORMATS.md).

``y[k+1] = y[k] + w[k] dt`` with the yaw wrapped to (-pi, pi]; the step ``dt`` is fixed. Each
mission segment runs until its goal is within the goal tolerance, then the next one starts from
where the robot is; the run stops at ``t_max`` or when the last goal is reached.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from visplan import metrics
from visplan.baselines import CONTROLLERS
from visplan.fields.horizontal import wrap_angle
from visplan.scenario import Scenario, ScenarioError, scenario_from_dict, scenario_to_dict

TRAJECTORY_FORMAT = "visplan-trajectory"
TRAJECTORY_VERSION = 1


@dataclass
class Trajectory:
    """A simulated run: ``state[k]`` at ``t[k]``; ``input[k]`` applied over ``[t[k], t[k+1])``
    (one fewer input than states); ``active_pois[k]`` the PoIs watched at ``t[k]``."""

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
        """The trajectory file's content as a JSON-ready dict."""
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
    def from_json(cls, d: dict) -> "Trajectory":
        """Read a trajectory dict; raises :class:`ScenarioError` naming the bad field."""
        if not isinstance(d, dict) or d.get("format") != TRAJECTORY_FORMAT:
            raise ScenarioError("format", f"expected {TRAJECTORY_FORMAT!r}")
        if d.get("version") != TRAJECTORY_VERSION:
            raise ScenarioError("version", f"expected {TRAJECTORY_VERSION}, got {d.get('version')!r}")
        try:
            scn = scenario_from_dict(d["scenario"])
        except ScenarioError as err:
            raise ScenarioError(f"scenario.{err.field}", err.message) from None
        except KeyError:
            raise ScenarioError("scenario", "missing") from None
        arrays = {}
        for name, width in (("t", None), ("state", 4), ("input", 4)):
            if name not in d:
                raise ScenarioError(name, "missing")
            try:
                arr = np.asarray(d[name], dtype=float)
            except (TypeError, ValueError):
                raise ScenarioError(name, "not an array of numbers") from None
            if width is not None and (arr.size and (arr.ndim != 2 or arr.shape[1] != width)):
                raise ScenarioError(name, f"expected rows of {width} numbers")
            if not np.all(np.isfinite(arr)):
                raise ScenarioError(name, "non-finite number")
            arrays[name] = arr.reshape(-1, width) if width else arr
        if len(arrays["state"]) != len(arrays["t"]):
            raise ScenarioError("state", "needs one row per time")
        if len(arrays["input"]) not in (len(arrays["t"]) - 1, 0):
            raise ScenarioError("input", "needs one row fewer than the states")
        return cls(
            scenario=scn,
            planner=str(d.get("planner", "")),
            dt=float(d.get("dt", scn.planner.dt)),
            t=arrays["t"],
            state=arrays["state"],
            input=arrays["input"],
            active_pois=[list(ids) for ids in d.get("active_pois", [])],
            reached=bool(d.get("reached", False)),
            time_to_goal=d.get("time_to_goal"),
            metrics=dict(d.get("metrics", {})),
        )


def save_trajectory(traj: Trajectory, path: str | os.PathLike) -> Path:
    """Write a trajectory file."""
    path = Path(path)
    path.write_text(json.dumps(traj.to_json()) + "\n", encoding="utf-8")
    return path


def load_trajectory(path: str | os.PathLike) -> Trajectory:
    """Read a trajectory file; errors name the file and the field."""
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ScenarioError(str(path), f"not JSON ({err.msg} at line {err.lineno})") from None
    except UnicodeDecodeError:
        raise ScenarioError(str(path), "not JSON: not UTF-8 text") from None
    except OSError as err:
        raise ScenarioError(str(path), f"cannot read: {err.strerror or err}") from None
    return Trajectory.from_json(d)


def mission_controller(scn: Scenario, planner: str = "cvf", scene=None, guarded: bool = True):
    """The controller that runs a whole mission with the named planner (``scene``: a shared
    :class:`visplan.fields.cvf.SceneGeometry` of ``scn`` for the CVF; ``guarded=False``: the
    CVF without its discrete guard)."""
    from visplan.mission import MissionController, SegmentSequence

    if planner not in CONTROLLERS:
        raise ScenarioError("planner", f"unknown planner {planner!r}; choose from {', '.join(CONTROLLERS)}")
    if planner == "cvf":
        return MissionController(scn, scene, guarded)
    return SegmentSequence(scn, CONTROLLERS[planner])


def simulate(scn: Scenario, planner: str = "cvf", scene=None, guarded: bool = True) -> Trajectory:
    """Run the whole mission with the named controller (``visplan.baselines.CONTROLLERS``).

    ``scene``: the scenario's :class:`visplan.fields.cvf.SceneGeometry` when the caller has one
    already (the playground shares it with its field layer), so the geometry is built once.
    ``guarded=False`` flies the CVF without its discrete guard (the safety net that shrinks an
    input whose step would leave the admissible set), to show the field keeps it by itself.

    Raises ``PlanningError`` (a ``ValueError`` with ``field``) when the CVF refuses a start or goal.
    """
    dt = float(scn.planner.dt)
    n_max = int(math.ceil(float(scn.planner.t_max) / dt - 1e-9))
    controller = mission_controller(scn, planner, scene, guarded)
    y = tuple(float(v) for v in scn.start)
    controller.start(y)
    states = [y]
    inputs = []
    active = []
    times = []
    clock = time.perf_counter
    while not controller.finished(y) and len(inputs) < n_max:
        tic = clock()
        w = controller.velocity(len(inputs) * dt, np.asarray(y))
        times.append(clock() - tic)
        w = tuple(float(v) for v in w)
        active.append(list(controller.active_pois))
        inputs.append(w)
        y = (y[0] + w[0] * dt, y[1] + w[1] * dt, y[2] + w[2] * dt, wrap_angle(y[3] + w[3] * dt))
        states.append(y)
    reached = controller.finished(y)
    active.append(list(controller.active_pois))
    state_arr = np.array(states, dtype=float)
    input_arr = np.array(inputs, dtype=float).reshape(-1, 4)
    times_arr = np.array(times)
    per_step = metrics.trajectory_margins(scn, state_arr, active)
    run_metrics = metrics.trajectory_metrics(scn, state_arr, input_arr, active, times_arr, per_step)
    interventions = getattr(controller, "guard_interventions", None)
    if interventions is not None:
        run_metrics["guard_interventions"] = int(interventions)
    solves = getattr(controller, "solve_times_s", None)
    if solves:
        # An MPC holds its input between solves: its update time above is mostly the held
        # calls, so the solves are reported on their own.
        solves_us = np.asarray(solves) * 1e6
        run_metrics["solve_time_us"] = {"median": float(np.median(solves_us)), "p95": float(np.percentile(solves_us, 95))}
    return Trajectory(
        scenario=scn,
        planner=planner,
        dt=dt,
        t=np.arange(len(states)) * dt,
        state=state_arr,
        input=input_arr,
        active_pois=active,
        reached=reached,
        time_to_goal=len(inputs) * dt if reached else None,
        metrics=run_metrics,
        update_times_s=times_arr,
        margins=per_step,
    )
