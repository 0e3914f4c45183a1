"""The simulator and the trajectory file of docs/formats.md."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import visplan
from tests.checker import check_trajectory_json
from tests.conftest import SCENARIO_DIR
from visplan.fields.cvf import PlanningError
from visplan.scenario import ScenarioError, scenario_to_dict
from visplan.simulate import Trajectory, load_trajectory, save_trajectory


@pytest.fixture(scope="module")
def default_run():
    scn = visplan.load_scenario(SCENARIO_DIR / "default.json")
    return visplan.simulate(scn)


def test_trajectory_file_round_trip(tmp_path, default_run):
    path = save_trajectory(default_run, tmp_path / "traj.json")
    d = json.loads(path.read_text())
    assert d["format"] == "visplan-trajectory" and d["version"] == 1
    assert d["planner"] == "cvf" and d["reached"] is True
    assert len(d["t"]) == len(d["state"]) == len(d["input"]) + 1 == len(d["active_pois"])
    assert set(d["metrics"]["max_violation"]) == {"fov_h", "fov_v", "front", "occlusion", "collision", "workspace", "standoff", "input"}
    assert d["metrics"]["update_time_us"]["median"] > 0
    again = load_trajectory(path)
    assert np.array_equal(again.state, default_run.state)
    assert np.array_equal(again.input, default_run.input)
    assert again.scenario == default_run.scenario
    assert check_trajectory_json(d).ok


def test_metrics_match_the_independent_checker(default_run):
    result = check_trajectory_json(default_run.to_json())
    for name, value in default_run.metrics["max_violation"].items():
        assert value == pytest.approx(result.maxima[name], abs=1e-9)


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(format="something"), "format"),
        (lambda d: d.update(version=7), "version"),
        (lambda d: d.pop("state"), "state"),
        (lambda d: d["state"].__setitem__(0, [0.0, 0.0]), "state[0]"),
        (lambda d: d["input"].append([0.0, 0.0, 0.0, 0.0]), "input"),
        (lambda d: d["scenario"].update(standoff=-1.0), "scenario.standoff"),
        (lambda d: d["t"].__setitem__(3, float("nan")), "t[3]"),
        (lambda d: d["t"].__setitem__(10, 1e9), "t[10]"),
        (lambda d: d.update(t=[], state=[], input=[], active_pois=[]), "t"),
        (lambda d: d["state"][5].__setitem__(3, 7.0), "state[5][3]"),
        (lambda d: d["state"][2].__setitem__(0, 1e300), "state[2]"),
        (lambda d: d["state"][2].__setitem__(1, "1.5"), "state[2][1]"),
        (lambda d: d["active_pois"].__setitem__(4, ["nobody"]), "active_pois[4]"),
        (lambda d: d["active_pois"].pop(), "active_pois"),
        (lambda d: d.update(dt=1e-9), "dt"),
        (lambda d: d.update(planner=["cvf"]), "planner"),
        (lambda d: d.update(planner="\ud800"), "planner"),
        (lambda d: d.update(reached="yes"), "reached"),
        (lambda d: d.update(time_to_goal=float("inf")), "time_to_goal"),
        (lambda d: d["scenario"]["pois"][0].update(id="\ud800"), "scenario.pois[0].id"),
    ],
)
def test_bad_trajectory_files_name_the_field(default_run, mutate, field):
    d = json.loads(json.dumps(default_run.to_json()))
    mutate(d)
    with pytest.raises(ScenarioError) as err:
        Trajectory.from_json(d)
    assert err.value.field == field


def test_inadmissible_start_is_refused_with_the_reason():
    scn = visplan.load_scenario(SCENARIO_DIR / "default.json")
    poi = scn.pois[0].position
    behind = (poi[0] + 0.1, poi[1], poi[2], math.atan2(-poi[1], -poi[0]))
    from dataclasses import replace

    with pytest.raises(PlanningError) as err:
        visplan.simulate(replace(scn, start=behind))
    assert err.value.field == "start"
    assert "standoff" in str(err.value)


def test_velocity_api_matches_the_contract():
    scn = visplan.load_scenario(SCENARIO_DIR / "default.json")
    planner = visplan.Planner(scn)
    y = np.asarray(scn.start)
    w = np.asarray(planner.velocity(y))
    W = planner.velocity_batch(np.stack([y, y]))
    assert w.shape == (4,) and W.shape == (2, 4)
    assert np.allclose(W[0], w, atol=1e-9)
    assert np.all(np.abs(w) <= np.asarray(scn.input_bounds) + 1e-12)


def test_run_stops_at_t_max_when_the_goal_is_far():
    scn = visplan.load_scenario(SCENARIO_DIR / "default.json")
    from dataclasses import replace

    short = replace(scn, planner=replace(scn.planner, t_max=1.0))
    traj = visplan.simulate(short)
    assert not traj.reached and traj.time_to_goal is None
    assert len(traj.input) == 50
    assert scenario_to_dict(traj.scenario)["planner"]["t_max"] == 1.0


def test_unreadable_trajectory_files_name_the_file(tmp_path):
    for path, text in ((tmp_path / "missing.json", None), (tmp_path / "junk.json", "{not json")):
        if text is not None:
            path.write_text(text)
        with pytest.raises(ScenarioError) as err:
            load_trajectory(path)
        assert err.value.field == str(path)


def test_an_mpc_run_reports_its_solve_times_apart_from_the_held_updates():
    from dataclasses import replace

    scn = visplan.load_scenario(SCENARIO_DIR / "fig11_one_obstacle.json")
    short = replace(scn, planner=replace(scn.planner, t_max=1.0))
    traj = visplan.simulate(short, planner="occmpc")
    solve = traj.metrics["solve_time_us"]
    assert solve["median"] > traj.metrics["update_time_us"]["median"]
    assert 0 < solve["median"] <= solve["p95"]
    assert "solve_time_us" not in visplan.simulate(short, planner="naive").metrics
