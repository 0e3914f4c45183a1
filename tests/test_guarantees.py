"""The CVF's guarantees on hard but legal layouts, drawn and labelled apart from the planner.

Cases come from ``tests/legal_cases.py``: obstacles 0.3-0.5 m from the PoI with start and goal
on opposite sides, goals 1-30 cm beside shadow edges, half FoVs of 20-30 degrees, a wall with a
narrow gap, 10-20 obstacles, and two-tag missions whose switch lies in a narrow joint window.
Each is labelled connected (or switchable) by a grid flood fill of the exact admissible set, and
comfortable when start and goal lie 3 cm and 1.5 degrees inside it. What must hold:

* every accepted run breaks no constraint (``tests/checker.py``), the guard never acts, and the
  planar velocity never turns back on itself at two steps in a row (no period-2 chatter);
* at least 99 % of the comfortable connected pairs are accepted and reached;
* every disconnected pair is refused as not reachable, before any flight;
* a refusal for the working set names the constraint and its true distance, which is within
  the planner's stated margins;
* with the guard switched off the field alone keeps every constraint;
* with a tracking margin (``planner.tracking_margin``) the guard never acts either, and every
  accepted run keeps every constraint tightened by that margin.

Every test here flies tens of cases, so all are marked ``slow`` (the full run has them): the
first sample has 8 cases per category, the large one 16 more; the benchmark
``benchmarks/guarantees.py`` runs 100 per category for the report.
"""

from __future__ import annotations

import math
import os
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
import pytest
import shapely

import visplan
from tests.checker import check_states, check_trajectory, occluded_region
from tests.legal_cases import CATEGORIES, legal_case, legal_mission
from visplan.fields.cvf import PlanningError
from visplan.scenario import bundled_scenarios, load_bundled_scenario

QUICK_PER_CATEGORY = 8
SLOW_PER_CATEGORY = 16

pytestmark = pytest.mark.slow


@dataclass(frozen=True)
class Outcome:
    case: object
    refusal: PlanningError | None
    reached: bool = False
    guard_interventions: int = 0
    violations: tuple[str, ...] = ()
    reversals: int = 0
    """Steps at which the planar velocity turns back on itself twice in a row (period-2 chatter)."""
    kept_violations: tuple[str, ...] = ()
    """The constraints tightened by the tracking margin that the run breaks."""


def _fly(case, guarded: bool = True, margin: tuple[float, float] = (0.0, 0.0)) -> Outcome:
    scn = replace(case.scenario, planner=replace(case.scenario.planner, tracking_margin=margin))
    case = replace(case, scenario=scn)
    try:
        traj = visplan.simulate(scn, guarded=guarded)
    except PlanningError as err:
        return Outcome(case, err)
    result = check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt)
    v = traj.input[:, :2]
    speed = np.linalg.norm(v, axis=1)
    moving = (speed[:-1] > 0.05) & (speed[1:] > 0.05)
    # One turn back is a leg or a PoI switch sending the robot the other way; chatter turns back
    # at two steps in a row (there, back, there).
    back = moving & (np.sum(v[:-1] * v[1:], axis=1) < -0.5 * speed[:-1] * speed[1:])
    kept = check_states(scn, traj.state, traj.active_pois, keep=margin) if any(margin) else result
    return Outcome(
        case, None, bool(traj.reached), int(traj.metrics["guard_interventions"]), tuple(result.violations()),
        int(np.sum(back[:-1] & back[1:])), tuple(kept.violations()),
    )


def _single(job) -> Outcome:
    seed, category, guarded, margin = job
    return _fly(legal_case(seed, category), guarded, margin)


def _mission(job) -> Outcome:
    seed, guarded, margin = job
    return _fly(legal_mission(seed), guarded, margin)


def _outcomes(per_category: int, first_seed: int = 0, guarded: bool = True, margin=(0.0, 0.0)) -> list[Outcome]:
    jobs = [(seed, category, guarded, margin) for category in CATEGORIES for seed in range(first_seed, first_seed + per_category)]
    missions = [(seed, guarded, margin) for seed in range(first_seed, first_seed + per_category)]
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return list(pool.map(_single, jobs)) + list(pool.map(_mission, missions))


@pytest.fixture(scope="module")
def quick() -> list[Outcome]:
    return _outcomes(QUICK_PER_CATEGORY)


@pytest.fixture(scope="module")
def large() -> list[Outcome]:
    return _outcomes(SLOW_PER_CATEGORY, first_seed=1000)


def _connected(outcome: Outcome) -> bool:
    return getattr(outcome.case, "connected", getattr(outcome.case, "switchable", False))


def _assert_guarantees(outcomes: list[Outcome]) -> None:
    accepted = [o for o in outcomes if o.refusal is None]
    assert not [(o.case.scenario.name, o.violations) for o in accepted if o.violations]
    assert not [(o.case.scenario.name, o.guard_interventions) for o in accepted if o.guard_interventions]
    assert not [(o.case.scenario.name, o.reversals) for o in accepted if o.reversals]
    comfortable = [o for o in outcomes if _connected(o) and getattr(o.case, "comfortable", True)]
    missed = [(o.case.scenario.name, str(o.refusal)) for o in comfortable if o.refusal is not None or not o.reached]
    assert len(missed) <= len(comfortable) // 100, missed
    cut_off = [o for o in outcomes if not _connected(o)]
    assert not [o.case.scenario.name for o in cut_off if o.refusal is None]
    assert all("not reachable" in o.refusal.message or o.refusal.field.startswith("mission") for o in cut_off)


def test_the_cases_are_legal_and_hard_as_labelled(quick):
    for outcome in quick:
        scn = outcome.case.scenario
        checkpoints = [(scn.start, scn.segments()[0].pois)] + [(s.goal, s.pois) for s in scn.segments()]
        for y, pois in checkpoints:
            assert not check_states(scn, np.array([y]), [list(pois)]).violations(), scn.name
        category = getattr(outcome.case, "category", "mission")
        q = scn.pois[0].position[:2]
        if category == "near":
            gaps = [shapely.Polygon(o.polygon).distance(shapely.Point(q)) for o in scn.obstacles]
            assert 0.3 - 1e-6 <= min(gaps) <= 0.5 + 1e-6
            a, b = np.subtract(scn.start[:2], q), np.subtract(scn.goal[:2], q)
            assert a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) < math.cos(math.radians(150.0))
        elif category == "shadow_goal":
            assert 0.005 <= occluded_region(scn, "tag0").distance(shapely.Point(scn.goal[:2])) <= 0.31
        elif category in ("narrow_fov", "mission"):
            assert 20.0 <= math.degrees(scn.camera.half_fov_h) <= 30.0
        elif category == "clutter":
            assert 10 <= len(scn.obstacles) <= 20
    categories = {getattr(o.case, "category", "mission") for o in quick}
    assert categories == set(CATEGORIES) | {"mission"}


def test_guarantees_hold_on_a_quick_sample(quick):
    _assert_guarantees(quick)


def test_guarantees_hold_on_a_large_sample(large):
    _assert_guarantees(large)


def test_refusals_name_the_constraint_and_the_true_distance(quick):
    pattern = re.compile(r"admissible but ([0-9.e-]+) m outside the planner's working set \(([a-z ,]+):")
    seen = 0
    for outcome in quick:
        if outcome.refusal is None or "working set" not in outcome.refusal.message:
            continue
        scn = outcome.case.scenario
        match = pattern.search(outcome.refusal.message)
        assert match, outcome.refusal.message
        distance_m = float(match.group(1))
        names = set(match.group(2).split(", "))
        field_xy = scn.start[:2] if outcome.refusal.field == "start" else scn.goal[:2]
        q = np.asarray(scn.pois[0].position[:2])
        # An admissible position is at most the stated margin from the working set: the working
        # margin for the metric constraints, the shadow turn's shave for line of sight.
        reach = scn.planner.working_margin
        if "occlusion" in names:
            reach = max(reach, np.linalg.norm(np.asarray(field_xy) - q) * math.sin(scn.planner.shadow_turn))
        assert 0.0 < distance_m <= reach + 1e-3, outcome.refusal.message
        seen += 1
    assert seen <= len(quick) // 10


def test_the_field_alone_keeps_every_constraint():
    for outcome in _outcomes(3, first_seed=500, guarded=False):
        assert not outcome.violations, (outcome.case.scenario.name, outcome.violations)


def test_with_a_tracking_margin_the_guard_never_acts_and_every_run_keeps_the_margin():
    # The cases keep 3 cm and 1.5 degrees inside the exact constraints, not inside a margin:
    # one that fits within that (2 cm, 1 degree) leaves them plannable. (The recommended
    # margin refuses most of them; the bundled and random plans drawn for it keep it:
    # tests/test_tracking_margin.py.)
    margin = (0.02, math.radians(1.0))
    outcomes = _outcomes(3, first_seed=700, margin=margin)
    accepted = [o for o in outcomes if o.refusal is None]
    assert not [(o.case.scenario.name, o.violations) for o in accepted if o.violations]
    assert not [(o.case.scenario.name, o.kept_violations) for o in accepted if o.kept_violations]
    assert not [(o.case.scenario.name, o.guard_interventions) for o in accepted if o.guard_interventions]
    assert not [(o.case.scenario.name, o.reversals) for o in accepted if o.reversals]
    assert all(o.reached for o in accepted)
    assert len(accepted) >= 0.9 * len(outcomes), [str(o.refusal) for o in outcomes if o.refusal]


def test_a_disconnected_pair_is_refused_before_flight_by_the_command_line(tmp_path, capsys):
    from visplan.cli import main
    from visplan.scenario import save_scenario

    case = next(c for c in (legal_case(seed, "near") for seed in range(200)) if not c.connected)
    path = save_scenario(case.scenario, tmp_path / "cut_off.json")
    assert main(["run", str(path)]) == 2
    assert "not reachable" in capsys.readouterr().err


@pytest.mark.parametrize("name", bundled_scenarios())
def test_every_bundled_scenario_is_flown_without_the_guard_acting(name):
    scn = load_bundled_scenario(name)
    traj = visplan.simulate(scn)
    assert traj.reached
    assert traj.metrics["guard_interventions"] == 0
    assert not check_trajectory(scn, traj.t, traj.state, traj.input, traj.active_pois, traj.dt).violations()


def test_check_and_run_agree_that_every_stand_off_disc_counts(tmp_path, capsys):
    from dataclasses import replace

    from visplan.cli import main
    from visplan.scenario import save_scenario

    scn = load_bundled_scenario("hw1_waypoints")
    # 20 cm from tagB, which the first leg does not watch, facing tagA, which it does.
    start = (1.0, 1.75, 1.0, float(np.arctan2(1.95 - 1.75, 0.0 - 1.0)))
    path = save_scenario(replace(scn, start=start), tmp_path / "near_tag_b.json")
    assert main(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert "start (watching tagA): NOT admissible" in out and "standoff" in out
    assert main(["run", str(path)]) == 2
    assert "standoff" in capsys.readouterr().err
    margins = visplan.metrics.state_margins(scn, start, ["tagA"])
    assert margins["standoff"] == pytest.approx(0.1)
