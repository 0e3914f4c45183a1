"""The guard's bound (``CvfController(guard_bound=True)``, the default): it skips the planar
checks only where :meth:`Planner.planar_clearance` proves their answer, so it decides every step
as the full check does (``guard_bound=False``) and a flight is the same to the bit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import visplan
from visplan.fields.cvf import CvfController, Planner, PlanningError
from visplan.random_scenarios import KINDS, random_scenario
from visplan.scenario import bundled_scenarios, load_bundled_scenario

GUARD_TOL_M = 1e-7
TRACKING = (0.05, math.radians(3.0))


def _with_tracking(scn):
    return dataclasses.replace(scn, planner=dataclasses.replace(scn.planner, tracking_margin=TRACKING))


def _planners() -> list[Planner]:
    scenarios = [load_bundled_scenario(name) for name in ("default", "fig9_virtual", "hw2_heights")]
    scenarios += [random_scenario(seed, KINDS[seed % 3]) for seed in range(3)]
    planners = []
    for scn in scenarios + [_with_tracking(scn) for scn in scenarios]:
        for segment in scn.segments():
            planners.append(Planner(scn, segment))
    return planners


def test_the_planar_clearance_is_a_sound_bound():
    """Wherever it reports a clearance, every position within it passes the full planar check,
    also on the rim of the disc and beside the obstacles, shadows and discs it is measured to."""
    rng = np.random.default_rng(7)
    checked = 0
    for planner in _planners():
        lo, hi = planner.ws_min[:2], planner.ws_max[:2]
        anchors = rng.uniform(lo, hi, (150, 2))
        for x, y in anchors:
            clearance = planner.planar_clearance(float(x), float(y), GUARD_TOL_M)
            if clearance is None:
                assert planner._planar_margins(float(x), float(y)), "a refusal names a violated constraint"
                continue
            angle = rng.uniform(-math.pi, math.pi, 24)
            radius = clearance * np.concatenate([np.ones(12), rng.uniform(0.0, 1.0, 12)])
            for px, py in np.column_stack([x + radius * np.cos(angle), y + radius * np.sin(angle)]):
                margins = planner._planar_margins(float(px), float(py))
                assert all(value <= -GUARD_TOL_M for _, value in margins), (planner.scn.name, (x, y), clearance, margins)
                checked += 1
    assert checked > 10_000


def test_the_planar_clearance_reaches_far_from_every_boundary():
    """Not a vacuous bound: in the open, the disc spans many steps of a flight."""
    planner = Planner(load_bundled_scenario("default"))
    x, y = planner.scn.start[:2]
    clearance = planner.planar_clearance(x, y, GUARD_TOL_M)
    assert clearance is not None and clearance > 20 * max(planner.bounds[:2]) * planner.scn.planner.dt


def _pushed_run(scn, guard_bound: bool):
    """A naive push to the goal through the guard (it must act), as in test_fields."""
    guard = CvfController(Planner(scn), scn.planner.dt, guard_bound=guard_bound)
    y = tuple(float(v) for v in scn.start)
    goal = np.asarray(scn.goal, dtype=float)
    inputs = []
    for _ in range(600):
        push = goal - np.asarray(y)
        push[3] = math.remainder(push[3], 2 * math.pi)
        push *= 1.0 / max(1.0, float(np.max(np.abs(push) / np.asarray(scn.input_bounds))))
        w = guard.guard(y, tuple(float(v) for v in push))
        inputs.append(w)
        y = tuple(float(v) for v in np.asarray(y) + np.asarray(w) * scn.planner.dt)
    return np.array(inputs), guard.guard_interventions


@pytest.mark.parametrize("tracking", [False, True])
def test_the_guard_decides_as_the_full_check_where_it_acts(tracking):
    scn = load_bundled_scenario("fig11_one_obstacle")
    scn = _with_tracking(scn) if tracking else scn
    fast, fast_count = _pushed_run(scn, guard_bound=True)
    full, full_count = _pushed_run(scn, guard_bound=False)
    assert full_count > 0
    assert fast_count == full_count
    assert np.array_equal(fast, full)


def _flight(scn, guard_bound: bool):
    try:
        return visplan.simulate(scn, guard_bound=guard_bound)
    except PlanningError as err:
        return err.field


@pytest.mark.parametrize("name", bundled_scenarios())
def test_a_flight_is_the_same_with_the_full_check(name):
    scn = load_bundled_scenario(name)
    for variant in (scn, _with_tracking(scn)):
        fast, full = _flight(variant, True), _flight(variant, False)
        if isinstance(full, str):
            assert fast == full
            continue
        assert not isinstance(fast, str)
        assert np.array_equal(fast.state, full.state)
        assert fast.reached == full.reached
        assert fast.metrics["guard_interventions"] == full.metrics["guard_interventions"]


def test_random_flights_are_the_same_with_the_full_check():
    for seed in range(8):
        scn = random_scenario(seed, KINDS[seed % 3])
        fast, full = _flight(scn, True), _flight(scn, False)
        assert not isinstance(fast, str) and not isinstance(full, str)
        assert np.array_equal(fast.state, full.state)
        assert fast.metrics["guard_interventions"] == full.metrics["guard_interventions"]
