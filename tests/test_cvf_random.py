"""The CVF's guarantees over many seeded random single-PoI scenarios, checked independently.

200 scenarios with random rectangles and L-shapes; a third of them with the straight
start-goal segment crossing the occluded region and a third with start and goal on opposite
sides of the PoI. Every constraint is recomputed from the states by ``tests/checker.py``,
which shares no code with the planner beyond the scenario loader.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
import shapely
from shapely.geometry import box

import visplan
from tests.checker import check_trajectory, occluded_region
from visplan.random_scenarios import KINDS, random_scenario

N_CASES = 200

# Every test here reads the same 200 flights (about a minute on two cores).
pytestmark = pytest.mark.slow


def _run(seed):
    kind = KINDS[seed % len(KINDS)]
    scn = random_scenario(seed, kind)
    return seed, kind, scn, visplan.simulate(scn, planner="cvf")


@pytest.fixture(scope="module")
def runs():
    # The cases are independent: one process per core.
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return list(pool.map(_run, range(N_CASES), chunksize=10))


def test_the_cases_cover_occlusion_crossings_and_opposite_sides(runs):
    crossing = opposite = 0
    for _, _, scn, _ in runs:
        poi = scn.pois[0]
        segment = shapely.LineString([scn.start[:2], scn.goal[:2]])
        occluded = occluded_region(scn, poi.id)
        crossing += segment.intersects(occluded) and not occluded.is_empty
        a = np.subtract(scn.start[:2], poi.position[:2])
        b = np.subtract(scn.goal[:2], poi.position[:2])
        opposite += a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) < math.cos(math.radians(150))
    assert crossing >= N_CASES // 3
    assert opposite >= N_CASES // 3


def test_no_constraint_is_ever_violated(runs):
    broken = {}
    for seed, kind, scn, traj in runs:
        result = check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt)
        if result.violations():
            broken[(seed, kind)] = result.violations()
    assert not broken


def test_at_least_99_percent_reach_the_goal(runs):
    missed = [(seed, kind) for seed, kind, _, traj in runs if not traj.reached]
    assert len(missed) <= N_CASES // 100, missed


def test_the_guard_never_has_to_act(runs):
    acted = [(seed, kind, traj.metrics["guard_interventions"]) for seed, kind, _, traj in runs if traj.metrics["guard_interventions"]]
    assert not acted


def test_states_follow_the_inputs_exactly(runs):
    for _, _, _, traj in runs[:50]:
        predicted = traj.state[:-1] + traj.input * traj.dt
        assert np.array_equal(traj.state[1:, :3], predicted[:, :3])
        yaw_error = np.remainder(traj.state[1:, 3] - predicted[:, 3] + math.pi, 2 * math.pi) - math.pi
        assert np.max(np.abs(yaw_error)) <= 1e-12
        assert np.all(traj.state[:, 3] > -math.pi) and np.all(traj.state[:, 3] <= math.pi)


def test_reached_runs_end_within_the_goal_tolerance(runs):
    for _, _, scn, traj in runs:
        if traj.reached:
            end = traj.state[-1]
            tol_pos, tol_yaw = scn.planner.goal_tolerance
            assert math.dist(end[:3], scn.goal[:3]) <= tol_pos
            assert abs(math.remainder(end[3] - scn.goal[3], 2 * math.pi)) <= tol_yaw
            assert traj.time_to_goal == pytest.approx(len(traj.input) * traj.dt)


def test_the_plan_never_leaves_the_workspace_box(runs):
    for _, _, scn, traj in runs:
        lo, hi = np.asarray(scn.workspace.min), np.asarray(scn.workspace.max)
        assert np.all(traj.state[:, :3] >= lo) and np.all(traj.state[:, :3] <= hi)
        assert box(*lo[:2], *hi[:2]).covers(shapely.MultiPoint(traj.state[:, :2]))
