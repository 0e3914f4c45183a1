"""One run of a sweep, and its row of the table.

:func:`execute_run` builds the run's scenario (loaded, or drawn by a seeded generator), sets
the grid's parameters and the start, flies it with :func:`visplan.simulate` and returns the
row: plain Python values keyed by :func:`columns`. It never raises: a scenario or start the
core refuses gives a ``refused`` row, anything else that goes wrong an ``error`` row with the
exception. Runs are deterministic, so a row depends on where it ran only through its timing
columns (:data:`TIMING_COLUMNS`).
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

import visplan
from visplan import metrics
from visplan.baselines import CONTROLLERS, PlannerEntry
from visplan.compare import VIOLATIONS, VISIBILITY, path_length_m
from visplan.fields.cvf import PlanningError
from visplan.metrics import VIOLATION_TOL
from visplan.random_scenarios import random_multi_scenario, random_scenario
from visplan.scenario import Scenario, ScenarioError
from visplan.sweep.spec import RunSpec, Source, custom_planner, with_parameters

STATUSES = ("done", "refused", "error", "timeout", "lost")
"""``done`` flown (reached or not); ``refused`` the core refused the scenario or its start;
``error`` the run raised; ``timeout`` stopped at the time limit; ``lost`` its process or its
worker died."""

FAILED = ("error", "timeout", "lost")
"""The statuses that count as failures on the progress bar."""

TIMING_COLUMNS = ("wall_s", "cpu_s", "update_median_us", "update_p95_us", "solve_median_us")
"""Columns that measure the machine rather than the run: the wall and CPU time of the
simulation and its row [s] (not of building the scenario), the controller's update times."""

SCENARIO_CACHE_SIZE = 64
"""Generated scenarios kept by a process, so that the runs of one seed draw it once."""


def columns(parameters: tuple[str, ...]) -> list[tuple[str, str]]:
    """The table's columns in order, ``(name, type)`` with type ``str``, ``int``, ``float``
    or ``bool``; every column may be null. ``parameters``: the grid keys, one column each."""
    cols = [("run_id", "str"), ("scenario", "str"), ("source", "str"), ("category", "str"),
            ("seed", "int"), ("start_index", "int"), ("planner", "str")]
    cols += [(key, "float") for key in parameters]
    cols += [("status", "str"), ("error", "str"),
             ("start_x", "float"), ("start_y", "float"), ("start_z", "float"),
             ("start_yaw", "float"), ("half_fov_h", "float"), ("half_fov_v", "float"),
             ("obstacles", "int"), ("pois", "int"),
             ("reached", "bool"), ("time_to_goal_s", "float"), ("path_length_m", "float"),
             ("final_gap_m", "float"), ("steps", "int")]
    cols += [(f"max_{name}", "float") for name in VIOLATIONS]
    cols += [(f"steps_{name}", "int") for name in VIOLATIONS]
    cols += [("poi_lost_share", "float"), ("guard_interventions", "int")]
    cols += [(name, "float") for name in TIMING_COLUMNS]
    return cols


def identity_row(run: RunSpec) -> dict[str, Any]:
    """The columns a run has before it runs: what it is."""
    row: dict[str, Any] = {"run_id": run.run_id, "scenario": run.source.label,
                           "source": run.source.kind, "category": run.source.category,
                           "seed": run.source.seed, "start_index": run.start_index,
                           "planner": run.planner}
    row.update(dict(run.params))
    return row


def failed_row(run: RunSpec, status: str, error: str) -> dict[str, Any]:
    """The row of a run that produced no trajectory."""
    return {**identity_row(run), "status": status, "error": error}


def exception_text(err: BaseException) -> str:
    """``Type: message (at file:line)``, the line being the innermost frame that raised."""
    frames = traceback.extract_tb(err.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    return f"{type(err).__name__}: {err}{where}"


def build_scenario(source: Source, cache: OrderedDict | None = None) -> Scenario:
    """The source's scenario: the loaded one, or the generator's draw (kept in ``cache``)."""
    if source.scenario is not None:
        return source.scenario
    key = source.key()
    if cache is not None and key in cache:
        cache.move_to_end(key)
        return cache[key]
    args = dict(source.generator)
    assert source.seed is not None, "a generated scenario has its seed"
    if source.kind == "random":
        scn = random_scenario(source.seed, args["kind"], n_obstacles=tuple(args["n_obstacles"]))
    else:
        scn = random_multi_scenario(source.seed, n_pois=args["n_pois"],
                                    n_obstacles=tuple(args["n_obstacles"]))
    if cache is not None:
        cache[key] = scn
        while len(cache) > SCENARIO_CACHE_SIZE:
            cache.popitem(last=False)
    return scn


def execute_run(run: RunSpec, cache: OrderedDict | None = None) -> dict[str, Any]:
    """Fly one run in this process and return its row (never raises an ``Exception``)."""
    try:
        scn = build_scenario(run.source, cache)
    except Exception as err:
        return failed_row(run, "error", f"scenario: {exception_text(err)}")
    try:
        if run.start is not None:
            scn = dataclasses.replace(scn, start=run.start)
        scn = with_parameters(scn, run.params)
    except ScenarioError as err:
        return failed_row(run, "refused", f"scenario: {err}")
    facts = scenario_facts(scn)
    tic, cpu_tic = time.perf_counter(), time.process_time()
    try:
        if run.planner not in CONTROLLERS:
            # A module:function planner joins the registry of the process that flies it.
            CONTROLLERS[run.planner] = PlannerEntry(custom_planner(run.planner))
        traj = visplan.simulate(scn, planner=run.planner)
    except (PlanningError, ScenarioError) as err:
        return {**failed_row(run, "refused", str(err)), **facts}
    except Exception as err:
        return {**failed_row(run, "error", exception_text(err)), **facts}
    wall_s, cpu_s = time.perf_counter() - tic, time.process_time() - cpu_tic
    return {**identity_row(run), "status": "done", "error": None, **facts,
            **trajectory_columns(traj), "wall_s": wall_s, "cpu_s": cpu_s}


def scenario_facts(scn: Scenario) -> dict[str, Any]:
    """The columns that describe the scenario a run flew."""
    x, y, z, yaw = scn.start
    return {"start_x": x, "start_y": y, "start_z": z, "start_yaw": yaw,
            "half_fov_h": scn.camera.half_fov_h, "half_fov_v": scn.camera.half_fov_v,
            "obstacles": len(scn.obstacles), "pois": len(scn.pois)}


def trajectory_columns(traj) -> dict[str, Any]:
    """The result columns of a simulated run: outcome, worst margin and number of violating
    steps per constraint (docs/formats.md margins, positive = violated), timings."""
    margins = metrics.step_margins(traj.scenario, traj.state, traj.input, traj.active_pois, traj.margins or None)
    out: dict[str, Any] = {}
    lost = np.zeros(len(traj.state), dtype=bool)
    for name in VIOLATIONS:
        values = np.asarray(margins[name], dtype=float)
        finite = values[np.isfinite(values)]
        out[f"max_{name}"] = float(finite.max()) if finite.size else None
        out[f"steps_{name}"] = int(np.count_nonzero(values > VIOLATION_TOL))
        if name in VISIBILITY:
            lost |= values > VIOLATION_TOL
    goal = np.asarray(traj.scenario.segments()[-1].goal[:3], dtype=float)
    update = traj.metrics.get("update_time_us", {})
    solve = traj.metrics.get("solve_time_us") or {}
    interventions = traj.metrics.get("guard_interventions")
    out.update({
        "reached": bool(traj.reached),
        "time_to_goal_s": None if traj.time_to_goal is None else float(traj.time_to_goal),
        "path_length_m": path_length_m(traj.state),
        "final_gap_m": float(np.linalg.norm(traj.state[-1, :3] - goal)),
        "steps": len(traj.input),
        "poi_lost_share": float(lost.mean()),
        "guard_interventions": None if interventions is None else int(interventions),
        "update_median_us": update.get("median"),
        "update_p95_us": update.get("p95"),
        "solve_median_us": solve.get("median"),
    })
    return out
