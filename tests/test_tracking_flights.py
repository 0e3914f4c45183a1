"""Every accepted export keeps every PoI in view when flown: random plans, fast sharp turns and
fast look-up plans, exported without ``--force`` and flown in crazyflow with estimate noise and
gusts, with the camera tilted as the flown body tilts.

The tilted camera is rebuilt here from the flown quaternion (``tests.test_fly``), the planner's
level-camera constraints recomputed with the tests' own checker.
"""

from __future__ import annotations

import io
import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

pytest.importorskip("crazyflow")

from tests.checker import check_states  # noqa: E402
from tests.test_fly import _tilted_fov_margins  # noqa: E402
from visplan.export import export, fit_trajectory  # noqa: E402
from visplan.export.flatness import R_world_body  # noqa: E402
from visplan.fly import BENCH_DISTURBANCE, RECOMMENDED_TRACKING_MARGIN, CrazyflieSim, Disturbance, fly_trajectory  # noqa: E402
from visplan.random_scenarios import KINDS, random_scenario  # noqa: E402
from visplan.scenario import Camera, PlannerParams, Poi, Scenario, Workspace  # noqa: E402
from visplan.simulate import save_trajectory, simulate  # noqa: E402

FAST_BOUNDS = (1.5, 1.5, 0.5, 1.0)
"""Input bounds of the fast plans: 1.5 m/s across, 0.5 m/s up and down, 1 rad/s of yaw."""

SHARP_TURN_DEG = 45.0
"""A fast plan turns sharply when its heading turns this much within 0.2 s at 0.5 m/s or more."""

DISTURBANCES = (Disturbance(), BENCH_DISTURBANCE, replace(BENCH_DISTURBANCE, seed=1),
                replace(BENCH_DISTURBANCE, seed=2))
"""Calm, and 5 mm of estimate noise with a 0.02 N gust at three random times and headings."""


def _params() -> PlannerParams:
    return PlannerParams(tracking_margin=RECOMMENDED_TRACKING_MARGIN)


def sharpest_turn_deg(traj, window_s: float = 0.2, min_speed_m_s: float = 0.5) -> float:
    """The largest turn of the plan's horizontal heading within ``window_s`` at speed."""
    velocity = np.diff(traj.state[:, :2], axis=0) / traj.dt
    speed = np.linalg.norm(velocity, axis=1)
    k = max(1, round(window_s / traj.dt))
    heading = np.arctan2(velocity[:, 1], velocity[:, 0])
    turn = np.abs(np.angle(np.exp(1j * (heading[k:] - heading[:-k]))))
    at_speed = (speed[k:] >= min_speed_m_s) & (speed[:-k] >= min_speed_m_s)
    return math.degrees(float(turn[at_speed].max(initial=0.0)))


def _look_up_scenario(seed: int) -> Scenario:
    """A PoI high above (2.1-2.35 m, near the ceiling) seen from 1 m up, 5.5 m away: the fast
    plan accelerates towards it, pitching the camera down and the PoI up in the image."""
    rng = np.random.default_rng(seed)
    poi = np.array([3.0, rng.uniform(-0.5, 0.5), rng.uniform(2.1, 2.35)])
    start = np.array([-2.5, rng.uniform(-1.0, 1.0), rng.uniform(0.9, 1.2)])
    goal = np.array([rng.uniform(0.2, 0.6), rng.uniform(-0.5, 0.5), poi[2] - rng.uniform(0.9, 1.0)])

    def facing(p):
        return (*map(float, p), math.atan2(poi[1] - p[1], poi[0] - p[0]))

    return Scenario(workspace=Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5)), input_bounds=FAST_BOUNDS, standoff=0.3,
                    pois=(Poi("tag0", tuple(map(float, poi)), tag_id=0),), start=facing(start), goal=facing(goal),
                    camera=Camera(half_fov_h=0.7, half_fov_v=0.6), obstacles=(), planner=_params(),
                    name=f"look-up-{seed}")


@cache
def plans() -> tuple[tuple[str, Scenario], ...]:
    """12 random plans at their 0.5 m/s bounds, 6 fast ones with sharp turns, 4 fast look-up
    plans: ``(kind, scenario)``."""
    chosen = [("random", random_scenario(seed, KINDS[seed % 3], planner=_params())) for seed in range(12)]
    sharp = []
    for seed in range(60):
        scn = replace(random_scenario(seed, KINDS[seed % 3], planner=_params()), input_bounds=FAST_BOUNDS)
        scn = replace(scn, name=f"{scn.name}-fast")
        if sharpest_turn_deg(_plan(scn)) >= SHARP_TURN_DEG:
            sharp.append(("sharp", scn))
        if len(sharp) == 6:
            break
    return tuple(chosen + sharp + [("look-up", _look_up_scenario(seed)) for seed in range(4)])


@cache
def _plan(scn: Scenario):
    return simulate(scn)


@pytest.fixture(scope="module")
def sim():
    return CrazyflieSim()


def test_the_batch_holds_fast_sharp_turns_and_look_up_plans():
    kinds = [kind for kind, _ in plans()]
    assert len(kinds) >= 20 and kinds.count("sharp") >= 5 and kinds.count("look-up") >= 3
    for kind, scn in plans():
        traj = _plan(scn)
        assert traj.reached, scn.name
        if kind == "sharp":
            assert sharpest_turn_deg(traj) >= SHARP_TURN_DEG
            assert np.max(np.abs(np.diff(traj.state[:, :2], axis=0)) / traj.dt) > 1.0, "fast"
        if kind == "look-up":
            # Accelerating towards the PoI pitches the commanded camera down: somewhere the PoI
            # sits at least 4 degrees higher in the tilted image than in the level one.
            fit = fit_trajectory(traj)
            t = fit.check.t_s
            states, acc = fit.poly.evaluate(t), fit.poly.evaluate(t, 2)[:, :3]
            d = np.asarray(scn.pois[0].position) - states[:, :3]
            up_tilted = np.arcsin(np.einsum("ni,ni->n", R_world_body(acc, states[:, 3])[:, :, 2], d)
                                  / np.linalg.norm(d, axis=1))
            up_level = np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1))
            assert np.degrees(np.max(up_tilted - up_level)) >= 4.0
            assert np.degrees(np.max(up_level)) >= 15.0, "the PoI high above"


@pytest.mark.slow
@pytest.mark.parametrize("index", range(22))
def test_an_accepted_export_keeps_every_poi_in_the_tilted_camera_when_flown(sim, index, tmp_path):
    kind, scn = plans()[index]
    traj = _plan(scn)
    save_trajectory(traj, tmp_path / "t.json")
    stdout, stderr = io.StringIO(), io.StringIO()
    assert export(tmp_path / "t.json", "crazyswarm-csv", tmp_path / "f.csv", stdout=stdout, stderr=stderr) == 0, \
        stderr.getvalue()
    assert "tracking margin this flight needs" in stdout.getvalue()
    for disturbance in DISTURBANCES:
        flown = fly_trajectory(traj, sim, disturbance=disturbance)
        tilted = _tilted_fov_margins(scn, flown)
        assert max(tilted.values()) <= 0.0, (scn.name, kind, disturbance, tilted)
        level = check_states(scn, flown.state, [list(a) for a in flown.active_pois])
        assert level.ok, (scn.name, kind, disturbance, level.maxima)
        assert flown.time_to_goal_s is not None


@pytest.mark.slow
def test_the_shipped_tracking_model_covers_the_bundled_flights(sim):
    """The bundled plans of ``visplan.fly.tracking_study`` flown again, calm and disturbed: every
    control step lies under the shipped model's envelopes."""
    from visplan.export.tracking import CRAZYFLIE_TRACKING
    from visplan.fly import STUDY_DISTURBANCES, demand_samples, study_scenarios

    bundled = [scn for scn in study_scenarios() if not scn.name.startswith("random")]
    assert len(bundled) == 9
    for scn in bundled:
        traj = _plan(scn)
        for disturbance in STUDY_DISTURBANCES:
            rows = demand_samples(scn, fly_trajectory(traj, sim, disturbance=disturbance, tracking=None))
            assert np.all(CRAZYFLIE_TRACKING.position_error_m(rows["demand"]) >= rows["position_error_m"])
            allowance = CRAZYFLIE_TRACKING.bearing_allowance_rad(rows["demand"], rows["distance_m"][:, None])[:, 0]
            assert np.all(np.degrees(allowance) >= rows["tracking_bearing_deg"]), scn.name


@pytest.mark.slow
def test_planned_without_a_margin_a_flight_is_written_only_where_it_keeps_every_poi_in_view(sim):
    """The batch planned with ``tracking_margin`` [0, 0]: what the export writes keeps every PoI
    in the tilted camera when flown; what it refuses it refuses for the view, and at least one
    of those, flown anyway (without the view check), loses its PoI."""
    from visplan.export.tracking import CRAZYFLIE_TRACKING
    from visplan.scenario import PlannerParams

    lost_when_refused = 0
    for kind, scn in plans():
        bare = replace(scn, planner=PlannerParams(), name=f"{scn.name}-bare")
        traj = _plan(bare)
        fit = fit_trajectory(traj)
        if not fit.ok:
            assert "view" in fit.reason and "plan with planner.tracking_margin" in fit.reason, (bare.name, fit.reason)
        for disturbance in DISTURBANCES:
            flown = fly_trajectory(traj, sim, disturbance=disturbance, tracking=CRAZYFLIE_TRACKING if fit.ok else None)
            worst = max(_tilted_fov_margins(bare, flown).values())
            if fit.ok:
                assert worst <= 0.0, (bare.name, kind, disturbance, worst)
            else:
                lost_when_refused += worst > 0.0
    assert lost_when_refused >= 1
