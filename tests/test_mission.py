"""Several PoIs and missions: the guarantees hold for every watched set, and PoI switches
happen only where both sets are visible and unoccluded (Remark 1)."""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

import visplan
from tests.checker import check_states, check_trajectory
from tests.conftest import SCENARIO_DIR
from visplan.random_scenarios import random_multi_scenario

MISSIONS = ["hw1_waypoints.json", "hw2_heights.json", "fig10_switch.json"]
N_RANDOM = 60
"""Random scenarios per PoI count (2 and 3): 200 in all."""


@pytest.fixture(scope="module", params=MISSIONS)
def mission_run(request):
    scn = visplan.load_scenario(SCENARIO_DIR / request.param)
    return scn, visplan.simulate(scn)


def test_missions_reach_every_goal_keeping_the_active_set_visible(mission_run):
    scn, traj = mission_run
    assert traj.reached
    result = check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt)
    assert result.ok, result.violations()
    for goal in (segment.goal for segment in scn.mission):
        assert np.min(np.linalg.norm(traj.state[:, :3] - np.asarray(goal[:3]), axis=1)) <= scn.planner.goal_tolerance[0]


def test_switches_happen_only_where_both_sets_are_visible(mission_run):
    scn, traj = mission_run
    sets = [tuple(sorted(ids)) for ids in traj.active_pois]
    switches = [k for k in range(1, len(sets)) if sets[k] != sets[k - 1]]
    expected = sum(1 for a, b in zip(scn.mission, scn.mission[1:]) if set(a.pois) != set(b.pois))
    assert len(switches) == expected
    for k in switches:
        both = sorted(set(sets[k - 1]) | set(sets[k]))
        assert check_states(scn, traj.state[k : k + 1], [both]).ok


def test_the_active_sets_follow_the_mission_in_order(mission_run):
    scn, traj = mission_run
    order = []
    for ids in traj.active_pois:
        if not order or order[-1] != tuple(ids):
            order.append(tuple(ids))
    wanted = []
    for segment in scn.mission:
        if not wanted or wanted[-1] != tuple(segment.pois):
            wanted.append(tuple(segment.pois))
    assert order == wanted


def test_the_straight_follower_loses_sight_in_the_hardware_scenario_1():
    scn = visplan.load_scenario(SCENARIO_DIR / "hw1_waypoints.json")
    traj = visplan.simulate(scn, planner="straight")
    result = check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt)
    assert set(result.violations()) & {"fov_h", "fov_v", "occlusion"}


def _run(case):
    n_pois, seed = case
    scn = random_multi_scenario(seed, n_pois)
    return n_pois, seed, scn, visplan.simulate(scn)


@pytest.fixture(scope="module")
def random_runs():
    cases = [(n_pois, seed) for n_pois in (2, 3) for seed in range(N_RANDOM)]
    # The cases are independent: one process per core.
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return list(pool.map(_run, cases, chunksize=5))


@pytest.mark.slow
def test_random_multi_poi_runs_never_lose_a_watched_poi(random_runs):
    broken = {}
    for n_pois, seed, scn, traj in random_runs:
        result = check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt)
        if not result.ok:
            broken[(n_pois, seed)] = result.violations()
    assert not broken


@pytest.mark.slow
def test_random_multi_poi_runs_reach_the_goal(random_runs):
    missed = [(n_pois, seed) for n_pois, seed, _, traj in random_runs if not traj.reached]
    assert len(missed) <= len(random_runs) // 100, missed


@pytest.mark.slow
def test_the_guard_never_has_to_act_on_random_multi_poi_runs(random_runs):
    acted = [(n_pois, seed) for n_pois, seed, _, traj in random_runs if traj.metrics["guard_interventions"]]
    assert not acted


def test_a_fig13_start_the_old_margins_refused_is_flown():
    from dataclasses import replace

    scn = replace(visplan.load_scenario(SCENARIO_DIR / "fig13_two_pois.json"), start=(1.80, -1.00, 1.05, 2.18))
    traj = visplan.simulate(scn)
    assert traj.reached
    assert traj.metrics["guard_interventions"] == 0
    result = check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt)
    assert not result.violations()


def test_a_start_inside_the_collision_margin_is_refused_with_its_true_distance():
    from dataclasses import replace

    from visplan.fields.cvf import PlanningError

    scn = visplan.load_scenario(SCENARIO_DIR / "fig13_two_pois.json")
    # 2 mm beyond the vehicle radius from the box's top face (y = 0.5), facing both tags:
    # admissible, but inside the working margin, so 3 mm (0.005 - 0.002) from the working set.
    start = (0.0, 0.5 + scn.vehicle_radius + 0.002, 1.05, float(np.pi / 2))
    assert not check_states(scn, np.array([start]), [list(scn.poi_ids)]).violations()
    with pytest.raises(PlanningError) as err:
        visplan.simulate(replace(scn, start=start))
    assert err.value.field == "start"
    assert "0.003 m outside the planner's working set (collision" in err.value.message
