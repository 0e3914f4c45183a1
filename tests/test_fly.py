"""Closed-loop flight in crazyflow: the exported flight flown by the identified Crazyflie model.

Constraints on the flown states are recomputed with the tests' independent checker (the
planner's level-camera model at the flown position and yaw); the tilted camera's margins are
checked against a camera pose built here from the flown quaternion.
"""

from __future__ import annotations

import io
import math
import re

import numpy as np
import pytest

pytest.importorskip("crazyflow")

from tests.checker import check_states  # noqa: E402
from tests.test_export import check_flight_files  # noqa: E402
from visplan.camera import fov_margins  # noqa: E402
from visplan.export.crazyswarm import write_csv_parts  # noqa: E402
from visplan.export.flatness import R_world_body, body_rates, quat_xyzw  # noqa: E402
from visplan.export.flight import FitOptions  # noqa: E402
from visplan.fly import (  # noqa: E402
    BENCH_DISTURBANCE,
    RECOMMENDED_TRACKING_MARGIN,
    CrazyflieSim,
    Disturbance,
    camera_margins,
    fly_file,
    fly_plan,
    fly_trajectory,
    with_tracking_margin,
)
from visplan.random_scenarios import KINDS, random_scenario  # noqa: E402
from visplan.scenario import PlannerParams, bundled_scenarios, load_bundled_scenario  # noqa: E402
from visplan.simulate import save_trajectory, simulate  # noqa: E402

TRACKING_BOUND_M = 0.06
"""Largest tracking error accepted of the model on an undisturbed flight (m)."""


@pytest.fixture(scope="module")
def sim():
    return CrazyflieSim()


def _flight_checks(traj, flown):
    """What every undisturbed flight must show."""
    options = FitOptions()
    assert flown.fit.check.peak_acceleration_m_s2 <= options.max_acceleration_m_s2
    assert flown.fit.check.peak_jerk_m_s3 <= options.max_jerk_m_s3
    assert flown.tracking["max_m"] <= TRACKING_BOUND_M
    assert flown.time_to_goal_s is not None and flown.time_to_goal_s <= flown.flight_s + 2.0
    flown_states = check_states(traj.scenario, flown.state, [list(a) for a in flown.active_pois])
    assert flown_states.ok, flown_states.maxima
    np.testing.assert_allclose(flown.setpoint[0], flown.fit.poly.evaluate(np.zeros(1))[0], atol=1e-9)


def _tilted_fov_margins(scn, flown) -> dict[str, float]:
    """The worst FoV margins on the flown states with the camera fixed to the flown body:
    forward along body x, image right along body -y, image down along body -z."""
    from scipy.spatial.transform import Rotation

    R_world_body = Rotation.from_quat(flown.quat_xyzw).as_matrix()
    worst = {"fov_h": -math.inf, "fov_v": -math.inf, "front": -math.inf}
    for poi in scn.pois:
        watched = np.array([poi.id in ids for ids in flown.active_pois])
        d_body = np.einsum("nij,ni->nj", R_world_body, np.asarray(poi.position) - flown.state[:, :3])[watched]
        forward, right, down = d_body[:, 0], -d_body[:, 1], -d_body[:, 2]
        for name, value in (("fov_h", np.abs(right) - math.tan(scn.camera.half_fov_h) * forward),
                            ("fov_v", np.abs(down) - math.tan(scn.camera.half_fov_v) * forward), ("front", -forward)):
            worst[name] = max(worst[name], float(value.max(initial=-math.inf)))
    return worst


def _every_poi_in_view(traj, flown):
    """What the tracking margin must bring: every constraint kept on the flown states with the
    camera level (the planner's model) and tilted with the body."""
    level = check_states(traj.scenario, flown.state, [list(a) for a in flown.active_pois])
    assert level.ok, level.maxima
    tilted = _tilted_fov_margins(traj.scenario, flown)
    assert max(tilted.values()) <= 1e-9, tilted


@pytest.mark.slow
@pytest.mark.parametrize("name", bundled_scenarios())
def test_every_bundled_plan_flies_within_the_limits_and_keeps_its_constraints(sim, name):
    # Planned without a tracking margin: flown without the export's view check, which refuses
    # some of these (the tilted camera's are not asserted here).
    traj = simulate(load_bundled_scenario(name))
    flown = fly_trajectory(traj, sim, tracking=None)
    _flight_checks(traj, flown)
    assert flown.flown_s_per_wall_s > 1.0


@pytest.mark.slow
@pytest.mark.parametrize("name", bundled_scenarios())
def test_every_bundled_plan_with_the_tracking_margin_keeps_every_poi_in_view(sim, name):
    traj = simulate(with_tracking_margin(load_bundled_scenario(name), RECOMMENDED_TRACKING_MARGIN))
    calm = fly_trajectory(traj, sim)
    _flight_checks(traj, calm)
    _every_poi_in_view(traj, calm)
    _every_poi_in_view(traj, fly_trajectory(traj, sim, disturbance=BENCH_DISTURBANCE))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(20))
def test_random_plans_fly_within_the_limits_and_keep_their_constraints(sim, seed, tmp_path):
    params = PlannerParams(tracking_margin=RECOMMENDED_TRACKING_MARGIN)
    traj = simulate(random_scenario(seed, KINDS[seed % len(KINDS)], planner=params))
    assert traj.reached
    flown = fly_trajectory(traj, sim)
    _flight_checks(traj, flown)
    _every_poi_in_view(traj, flown)
    # The files of that very fit, read back as Crazyswarm2 reads them.
    written, _ = write_csv_parts(flown.fit.uploads, tmp_path / "f.csv")
    check_flight_files(written)


@pytest.mark.slow
def test_disturbances_are_seeded_and_cost_tracking(sim):
    traj = simulate(load_bundled_scenario("fig11_one_obstacle"))
    calm = fly_trajectory(traj, sim)
    rough = Disturbance(position_noise_m=0.01, gust_force_n=0.03, gust_duration_s=1.0, seed=4)
    first = fly_trajectory(traj, sim, disturbance=rough)
    again = fly_trajectory(traj, sim, disturbance=rough)
    other = fly_trajectory(traj, sim, disturbance=Disturbance(0.01, 0.03, 1.0, seed=5))
    np.testing.assert_array_equal(first.state, again.state)
    assert not np.array_equal(first.state, other.state)
    assert first.tracking["max_m"] > calm.tracking["max_m"] + 0.01
    with pytest.raises(ValueError, match="position_noise_m"):
        Disturbance(position_noise_m=-1.0)


@pytest.mark.slow
def test_fly_plan_takes_arrays_and_returns_the_flown_path(sim):
    traj = simulate(load_bundled_scenario("fig6_fov45"))
    flown = fly_plan(traj.scenario, traj.t, traj.state, traj.active_pois, sim)
    with pytest.raises(AttributeError):
        flown.state = None
    n = flown.t_s.size
    assert flown.state.shape == flown.setpoint.shape == (n, 4) and flown.quat_xyzw.shape == (n, 4)
    np.testing.assert_allclose(np.diff(flown.t_s), 1.0 / sim.model.control_hz)
    assert flown.t_s[-1] >= flown.flight_s + sim.model.hold_s - 0.011
    # Hovering at the end, the drone sits within the tracking error of the plan's last point.
    assert np.linalg.norm(flown.state[-1, :3] - traj.state[-1, :3]) <= TRACKING_BOUND_M


@pytest.mark.slow
def test_level_camera_margins_are_the_planner_models(sim):
    scn = load_bundled_scenario("fig13_two_pois")
    rng = np.random.default_rng(1)
    states = np.column_stack([rng.uniform(-2, 2, (50, 2)), rng.uniform(0.5, 2.0, 50), rng.uniform(-3, 3, 50)])
    level = np.column_stack([np.zeros((50, 2)), np.sin(0.5 * states[:, 3]), np.cos(0.5 * states[:, 3])])
    active = [[p.id for p in scn.pois]] * 50
    margins, _ = camera_margins(scn, states[:, :3], level, active)
    expected = [fov_margins(np.asarray(p.position), states, scn.camera.half_fov_h, scn.camera.half_fov_v)
                for p in scn.pois]
    for k, name in enumerate(("fov_h", "fov_v", "front")):
        np.testing.assert_allclose(margins[name], np.max([e[k] for e in expected], axis=0), atol=1e-12)
    # Pitched nose-down by 10 degrees, a PoI level with the camera appears above the image centre.
    pitch = math.radians(10.0)
    nose_down = np.array([[0.0, math.sin(0.5 * pitch), 0.0, math.cos(0.5 * pitch)]])
    scn_poi = scn.pois[0].position
    _, bearing = camera_margins(scn, np.array([[scn_poi[0] - 2.0, scn_poi[1], scn_poi[2]]]), nose_down,
                                [[scn.pois[0].id]])
    assert bearing[0, 0, 1] == pytest.approx(-pitch, abs=1e-9)


def test_flat_attitude_and_rates():
    rng = np.random.default_rng(0)
    acc = rng.uniform(-3, 3, (200, 3))
    yaw = rng.uniform(-math.pi, math.pi, 200)
    R = R_world_body(acc, yaw)
    np.testing.assert_allclose(np.einsum("nij,nik->njk", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    thrust = acc + [0.0, 0.0, 9.81]
    np.testing.assert_allclose(R[:, :, 2], thrust / np.linalg.norm(thrust, axis=1, keepdims=True), atol=1e-12)
    q = quat_xyzw(R)
    x, y, z, w = q.T
    rebuilt = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)
    np.testing.assert_allclose(rebuilt, R, atol=1e-12)
    # Body rates: R^T dR/dt = [w]x along a smooth motion, by finite differences.
    t = np.linspace(0.0, 2.0, 2001)
    acc_t = np.column_stack([np.sin(2 * t), 0.5 * np.cos(3 * t), 0.3 * np.sin(t)])
    jerk_t = np.column_stack([2 * np.cos(2 * t), -1.5 * np.sin(3 * t), 0.3 * np.cos(t)])
    yaw_t, yaw_rate = 0.4 * t, np.full_like(t, 0.4)
    R_t = R_world_body(acc_t, yaw_t)
    skew = np.einsum("nji,njk->nik", R_t[1:-1], (R_t[2:] - R_t[:-2]) / (2 * (t[1] - t[0])))
    finite = np.column_stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]])
    np.testing.assert_allclose(body_rates(acc_t, jerk_t, yaw_t, yaw_rate)[1:-1], finite, atol=1e-5)


@pytest.mark.slow
def test_fly_command_exit_codes(sim, tmp_path, capsys):
    traj = simulate(load_bundled_scenario("fig6_fov45"))
    path = tmp_path / "traj.json"
    save_trajectory(traj, path)
    out = io.StringIO()
    assert fly_file(path, stdout=out, sim=sim) == 0
    report = out.getvalue()
    assert "tracking error: max" in report and "no violation on the flown states" in report
    assert "tracking margin this flight needs" in report
    allowance = re.search(r"closest to the export's allowance ([0-9.]+) of ([0-9.]+) deg", report)
    assert allowance and float(allowance.group(1)) <= float(allowance.group(2)), report
    stderr = io.StringIO()
    assert fly_file(tmp_path / "missing.json", stderr=stderr) == 2
    assert len(stderr.getvalue().splitlines()) == 1 and "missing.json" in stderr.getvalue()
    stderr = io.StringIO()
    tight = FitOptions(max_acceleration_m_s2=0.05)
    assert fly_file(path, options=tight, stdout=io.StringIO(), stderr=stderr) == 1
    assert "refused" in stderr.getvalue() and "acceleration" in stderr.getvalue()


@pytest.mark.parametrize("args, option", [(["--noise", "-0.1"], "--noise"), (["--gust", "nan"], "--gust"),
                                          (["--seed", "x"], "--seed")])
def test_fly_command_rejects_bad_numbers_in_one_line(capsys, tmp_path, args, option):
    from visplan.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["fly", str(tmp_path / "t.json"), *args])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and option in err


def test_the_flown_tracking_table_says_which_plans_the_export_writes():
    from visplan.fly import tracking_markdown

    def row(scenario, margin, exported, violations):
        return {"scenario": scenario, "tracking_margin": margin, "exported": exported, "disturbed": False,
                "flight_s": 10.0, "max_m": 0.05, "p95_m": 0.04, "yaw_max_deg": 0.5, "bearing_h_max_deg": 1.0,
                "bearing_v_max_deg": 5.0, "worst_level": ("fov_h", -0.1), "worst_tilted": ("fov_v", 0.01),
                "violations": violations, "time_to_goal_s": 9.0, "flown_s_per_wall_s": 50.0}

    rows = [row("a", (0.0, 0.0), False, {"fov_v": 0.01}), row("b", (0.0, 0.0), True, {}),
            row("a", RECOMMENDED_TRACKING_MARGIN, True, {})]
    text = tracking_markdown(rows)
    assert "| `a` | none | refused | no |" in text and "| `b` | none | yes | no |" in text
    assert "Tracking margin none: 1 of 2 flights keep every PoI in view" in text
    assert "1 of them exported, of which 1 keep them" in text
