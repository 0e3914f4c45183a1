"""The discrete step the CVF's flight accepts (visplan.fields.cvf.check_step): every accepted
gain and step flies the hard legal layouts and the bundled scenarios without breaking a
constraint (the field alone, judged by the independent checker) and without the guard acting;
a step past any of the stated bounds is refused, naming planner.dt."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

import visplan
from tests.checker import check_trajectory
from tests.legal_cases import CATEGORIES, legal_case, legal_mission
from visplan.cli import main
from visplan.fields.cvf import PlanningError, SceneGeometry, check_step
from visplan.scenario import bundled_scenarios, load_bundled_scenario, save_scenario


def _longest_step_s(scn) -> float:
    """The bounds of check_step's docstring, recomputed from the parameters."""
    p = scn.planner
    bx, by, bz, _ = scn.input_bounds
    return min(1.0 / p.gain, 1.0 / p.restore_rate, 0.5 * p.modulation_range / math.hypot(bx, by), p.delta / bz)


def _scenarios(per_category: int):
    out = [load_bundled_scenario(name) for name in bundled_scenarios()]
    for category in CATEGORIES:
        out += [c.scenario for c in (legal_case(seed, category) for seed in range(per_category)) if c.connected]
    out += [m.scenario for m in (legal_mission(seed) for seed in range(per_category)) if m.switchable]
    return out


def _with(scn, gain: float, dt: float):
    return replace(scn, planner=replace(scn.planner, gain=gain, dt=dt, t_max=max(scn.planner.t_max, 300 * dt)))


def _sweep(scenarios, gains) -> tuple[int, list]:
    flown, broken = 0, []
    for scn in scenarios:
        for gain in gains:
            longest = _longest_step_s(_with(scn, gain, 0.02))
            for dt in sorted({0.02, 0.5 * longest, longest}):
                trial = _with(scn, gain, dt)
                check_step(trial)
                # One geometry for both flights of a trial: it depends on the scenario alone.
                scene = SceneGeometry(trial)
                for guarded in (True, False):
                    try:
                        traj = visplan.simulate(trial, scene=scene, guarded=guarded)
                    except PlanningError as err:
                        assert err.field != "planner.dt"
                        continue
                    flown += 1
                    violations = check_trajectory(trial, traj.t, traj.state, traj.input, traj.active_pois, traj.dt).violations()
                    if violations or traj.metrics["guard_interventions"]:
                        broken.append((scn.name, gain, dt, guarded, violations, traj.metrics["guard_interventions"]))
    return flown, broken


def test_every_accepted_step_flies_clean_on_a_quick_sample():
    flown, broken = _sweep(_scenarios(1), (0.5, 1.0, 4.0))
    assert flown >= 100
    assert not broken


@pytest.mark.slow
def test_every_accepted_step_flies_clean_on_a_large_sample():
    flown, broken = _sweep(_scenarios(2), (0.25, 2.0, 10.0))
    assert flown >= 250
    assert not broken


@pytest.mark.parametrize(("gain", "dt", "said"), [
    (3.0, 0.7, "planner.gain x dt <= 1"),
    (10.0, 0.25, "planner.gain x dt <= 1"),
    (5.0, 0.5, "planner.gain x dt <= 1"),
    (1.0, 2.5, "planner.gain x dt <= 1"),
    (1.0, 0.4, "half planner.modulation_range"),
])
def test_a_step_past_a_bound_is_refused_naming_planner_dt(gain, dt, said):
    scn = _with(load_bundled_scenario("default"), gain, dt)
    with pytest.raises(PlanningError, match=said) as caught:
        visplan.simulate(scn)
    assert caught.value.field == "planner.dt"


def test_the_height_and_restoring_bounds_are_stated_too():
    scn = load_bundled_scenario("default")
    tall = replace(scn, input_bounds=(0.1, 0.1, 2.0, 0.3), planner=replace(scn.planner, dt=0.1))
    with pytest.raises(PlanningError, match="planner.delta"):
        check_step(tall)
    restoring = replace(scn, planner=replace(scn.planner, restore_rate=20.0, dt=0.1))
    with pytest.raises(PlanningError, match="restore_rate x dt <= 1"):
        check_step(restoring)


def test_the_command_line_refuses_it_with_exit_2_and_one_line(tmp_path, capsys):
    path = save_scenario(_with(load_bundled_scenario("default"), 3.0, 0.7), tmp_path / "coarse.json")
    assert main(["run", str(path), "--out", str(tmp_path / "t.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "planner.dt" in err and len(err.splitlines()) == 1
