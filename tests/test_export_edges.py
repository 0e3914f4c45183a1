"""Flights at the edges of the fit's budget: fast hairpins, short plans, long missions.

Every flight here is legal: what the re-timing may use (its further stops, its slowdowns, as
many uploads as the documented budget holds) must be used before a plan is refused, and the
files read back as Crazyswarm2 reads them stay within the limits.
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from tests.test_export import _polyline_trajectory, _read_like_loadcsv, _scenario, check_flight_files
from visplan.export import export, fit_trajectory
from visplan.export.crazyswarm import part_paths
from visplan.export.flight import FitOptions
from visplan.simulate import Trajectory, save_trajectory


def _hairpin_run(turn_deg: float, turn_s: float, speed_m_s: float, dt: float = 0.02) -> Trajectory:
    """1.5 s straight at ``speed_m_s``, a turn of ``turn_deg`` within ``turn_s``, 1.5 s back: no
    step jumps the velocity by half its bounds (so the turn is no stop of its own), but flown at
    speed it needs far more than the limits."""
    scn = _scenario(obstacles=[], input_bounds=[2.0, 2.0, 0.5, 1.5],
                    pois=[{"id": "tag0", "position": [3.9, 3.9, 1.0], "tag_id": 0}])
    heading = np.concatenate([np.zeros(75), np.linspace(0.0, math.radians(turn_deg), max(1, round(turn_s / dt))),
                              np.full(75, math.radians(turn_deg))])
    steps = speed_m_s * dt * np.column_stack([np.cos(heading), np.sin(heading)])
    xy = np.vstack([[-3.0, -2.0], [-3.0, -2.0] + np.cumsum(steps, axis=0)])
    poi = np.asarray(scn.pois[0].position)
    state = np.column_stack([xy, np.ones(len(xy)), np.arctan2(poi[1] - xy[:, 1], poi[0] - xy[:, 0])])
    return Trajectory(scenario=scn, planner="hairpin", dt=dt, t=np.arange(len(state)) * dt, state=state,
                      input=np.diff(state, axis=0) / dt, active_pois=[["tag0"]] * len(state), reached=True,
                      time_to_goal=(len(state) - 1) * dt)


def _written(out) -> list:
    return [p for p in part_paths(out, 40) if p.exists()]


@pytest.mark.parametrize("turn_deg, turn_s, speed_m_s", [
    (180.0, 0.1, 1.5), (170.0, 0.1, 2.0), pytest.param(150.0, 0.3, 2.0, marks=pytest.mark.slow), (180.0, 0.3, 2.0)])
def test_a_fast_hairpin_is_exported_with_the_stops_it_needs(tmp_path, turn_deg, turn_s, speed_m_s):
    traj = _hairpin_run(turn_deg, turn_s, speed_m_s)
    save_trajectory(traj, tmp_path / "hairpin.json")
    stdout = io.StringIO()
    assert export(tmp_path / "hairpin.json", "crazyswarm-csv", tmp_path / "f.csv", stdout=stdout,
                  stderr=io.StringIO()) == 0, stdout.getvalue()
    check_flight_files(_written(tmp_path / "f.csv"))
    fit = fit_trajectory(traj)
    assert fit.ok
    # The turn is flown from rest to rest: the stops closer together than a sharp turn's
    # ``min_leg_s`` are further stops, within their budget.
    stops = np.asarray(fit.retiming.stops_s)
    assert 0 < len(stops) - 2 <= FitOptions().max_stops
    assert np.min(np.diff(stops)) >= FitOptions().min_stop_gap_s - 1e-9


def test_a_hairpin_is_refused_only_once_its_stops_and_slowdowns_are_spent(tmp_path):
    traj = _hairpin_run(180.0, 0.1, 1.5)
    save_trajectory(traj, tmp_path / "hairpin.json")
    stderr = io.StringIO()
    spent = FitOptions(max_stops=1, ramp_scales=(1.0,))
    assert export(tmp_path / "hairpin.json", "crazyswarm-csv", tmp_path / "f.csv", options=spent,
                  stdout=io.StringIO(), stderr=stderr) == 1
    fit = fit_trajectory(traj, spent)
    for name in fit.check.failures:
        leg = int(fit.retiming.leg_of(np.array([fit.check.worst_time_s(name)]))[0])
        clock = (fit.retiming.slowdowns[leg], fit.retiming.ramps_s[leg])
        assert clock == spent.clocks[-1], "the faulty leg is at the slowest clock"
    assert "refused" in stderr.getvalue() and "1 further stops" in stderr.getvalue()


@pytest.mark.parametrize("n_states", range(2, 11))
def test_a_short_plan_is_timed_as_documented_and_exported(tmp_path, n_states):
    """A plan of a few steps at full speed: each leg lasts ``slowdown * L + ramp_s``."""
    rng = np.random.default_rng(n_states)
    scn = _scenario(obstacles=[], pois=[{"id": "tag0", "position": [3.9, 3.9, 1.0], "tag_id": 0}])
    dt = 0.02
    bounds = np.asarray(scn.input_bounds)
    steps = rng.choice([-1.0, 1.0], (n_states - 1, 4)) * bounds * dt
    state = np.vstack([[-1.0, -1.0, 1.0, 0.3], [-1.0, -1.0, 1.0, 0.3] + np.cumsum(steps, axis=0)])
    traj = Trajectory(scenario=scn, planner="short", dt=dt, t=np.arange(n_states) * dt, state=state,
                      input=steps / dt, active_pois=[["tag0"]] * n_states, reached=True,
                      time_to_goal=(n_states - 1) * dt)
    save_trajectory(traj, tmp_path / "short.json")
    assert export(tmp_path / "short.json", "crazyswarm-csv", tmp_path / "f.csv", stdout=io.StringIO(),
                  stderr=io.StringIO()) == 0
    check_flight_files(_written(tmp_path / "f.csv"))
    fit = fit_trajectory(traj)
    clock, options = fit.retiming, FitOptions()
    legs = np.diff(clock.stops_s)
    assert set(clock.ramps_s) <= {c[1] for c in options.clocks}
    expected = np.sum(np.asarray(clock.slowdowns) * legs + np.asarray(clock.ramps_s))
    assert fit.poly.duration_s == pytest.approx(expected, rel=1e-12)
    assert fit.poly.duration_s >= options.ramp_s


def _mission_run(n_legs: int = 12, speed_m_s: float = 0.25):
    """A mission of ``n_legs`` long straight legs, a waypoint (a stop) between each two."""
    scn = _scenario(obstacles=[], start=[-3.0, -3.0, 1.0, 0.0], goal=[-3.0, 3.0, 1.0, 0.0],
                    pois=[{"id": "tag0", "position": [3.9, 0.0, 1.0], "tag_id": 0}])
    ys = np.linspace(-3.0, 3.0, n_legs + 1)
    xs = np.where(np.arange(n_legs + 1) % 2 == 0, -3.0, 3.0)
    return _polyline_trajectory(scn, np.column_stack([xs, ys, np.full_like(xs, 1.0)]), speed_m_s)


@pytest.mark.slow
def test_a_twelve_leg_mission_is_split_into_the_uploads_it_needs_with_or_without_force(tmp_path):
    save_trajectory(_mission_run(), tmp_path / "mission.json")
    outputs = {}
    for force in (False, True):
        out = tmp_path / f"force{force}" / "m.csv"
        out.parent.mkdir()
        stderr = io.StringIO()
        assert export(tmp_path / "mission.json", "crazyswarm-csv", out, force=force, stdout=io.StringIO(),
                      stderr=stderr) == 0
        assert "warning" not in stderr.getvalue()
        outputs[force] = [p.read_bytes() for p in _written(out)]
        check_flight_files(_written(out))
    assert outputs[False] == outputs[True]
    n_parts = len(outputs[False])
    assert 4 < n_parts <= FitOptions().max_uploads
    parts = [_read_like_loadcsv(p) for p in _written(tmp_path / "forceFalse" / "m.csv")]
    assert all(len(d) <= FitOptions().pieces_per_part for d, _ in parts), "two parts share the 4 KiB memory"


def test_a_mission_beyond_the_upload_budget_is_refused_naming_it(tmp_path):
    save_trajectory(_mission_run(), tmp_path / "mission.json")
    stderr = io.StringIO()
    small = FitOptions(max_uploads=4)
    assert export(tmp_path / "mission.json", "crazyswarm-csv", tmp_path / "m.csv", options=small,
                  stdout=io.StringIO(), stderr=stderr) == 1
    assert "up to 4 uploads" in stderr.getvalue() and not (tmp_path / "m.csv").exists()
