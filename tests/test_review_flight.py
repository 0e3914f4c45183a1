"""Flight review of flights flown by crazyflow: an exported plan flown by ``visplan fly``'s
machinery, calm and with a gust that takes the PoI out of view, logged as Crazyswarm2 records a
flight (rosbag2 in sqlite3 and MCAP, PoseStamped and /tf, at 50 Hz) and as a CSV.

The truth is the tests' own recomputation on the flown states at the simulation's 100 Hz: the
level camera by tests/checker.py, the tilted camera from the flown quaternion with scipy's
rotations. The review, reading the 50 Hz log, must find each loss starting within one log
sample and name its constraint, and find none in the calm flight.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

pytest.importorskip("crazyflow")
pytest.importorskip("rosbags")

from tests.checker import TOL, check_states  # noqa: E402
from tests.test_review import EPOCH_S, STORAGES, write_bag  # noqa: E402
from visplan.cli import main  # noqa: E402
from visplan.export import export, load_flight  # noqa: E402
from visplan.fly import CrazyflieSim, Disturbance, fly_trajectory  # noqa: E402
from visplan.scenario import load_bundled_scenario, scenario_to_dict  # noqa: E402
from visplan.simulate import save_trajectory, simulate  # noqa: E402

pytestmark = pytest.mark.slow

GUST = Disturbance(gust_force_n=0.2, gust_duration_s=1.0, seed=2)
"""A 0.2 N gust (6 m/s^2 on the 33 g model) that pushes the drone across the PoI's bearing in
``fig6_fov45``: the PoI leaves the horizontal field of view for about half a second."""
LOG_EVERY = 2
"""The log keeps every second control step: 50 Hz."""


def _tilted_per_poi(scn, flown) -> dict[tuple[str, str], np.ndarray]:
    from scipy.spatial.transform import Rotation

    R_world_body = Rotation.from_quat(flown.quat_xyzw).as_matrix()
    out = {}
    for poi in scn.pois:
        watched = np.array([poi.id in ids for ids in flown.active_pois])
        d_body = np.einsum("nij,ni->nj", R_world_body, np.asarray(poi.position) - flown.state[:, :3])
        forward, right, down = d_body[:, 0], -d_body[:, 1], -d_body[:, 2]
        for name, value in (("fov_h", np.abs(right) - math.tan(scn.camera.half_fov_h) * forward),
                            ("fov_v", np.abs(down) - math.tan(scn.camera.half_fov_v) * forward), ("front", -forward)):
            out[(poi.id, name)] = np.where(watched, value, -np.inf)
    return out


def truth_runs(scn, flown) -> list[tuple[str, str, float]]:
    """``(poi, constraint, start s)`` of every run of the flown states out of view, at 100 Hz."""
    level = check_states(scn, flown.state, [list(a) for a in flown.active_pois])
    per = {(poi, f"{name}_level" if name != "occlusion" else name): level.per_poi[name][:, j]
           for name in ("fov_h", "fov_v", "front", "occlusion") for j, poi in enumerate(level.poi_ids)}
    per.update(_tilted_per_poi(scn, flown))
    runs = []
    for (poi, name), margin in per.items():
        bad = margin > TOL
        starts = np.flatnonzero(bad & ~np.concatenate([[False], bad[:-1]]))
        runs += [(poi, name, float(flown.t_s[k])) for k in starts]
    return sorted(runs, key=lambda r: (r[2], r[0], r[1]))


def _assert_close(a, b) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for key in a:
            _assert_close(a[key], b[key])
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b):
            _assert_close(x, y)
    elif isinstance(a, float):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-6)
    else:
        assert a == b


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    folder = tmp_path_factory.mktemp("flights")
    scn = load_bundled_scenario("fig6_fov45")
    plan_path = save_trajectory(simulate(scn), folder / "plan.json")
    scn_path = folder / "scenario.json"
    scn_path.write_text(json.dumps(scenario_to_dict(scn)))
    # The plan is exported as it would be flown; `fly` flies that very fit.
    assert export(plan_path, "crazyswarm-csv", folder / "flight.csv") == 0
    sim = CrazyflieSim()
    traj = load_flight(plan_path)
    flown = {"calm": fly_trajectory(traj, sim), "gust": fly_trajectory(traj, sim, disturbance=GUST)}
    return folder, scn, scn_path, plan_path, flown


def _log(flown):
    return EPOCH_S + flown.t_s[::LOG_EVERY], flown.state[::LOG_EVERY, :3], flown.quat_xyzw[::LOG_EVERY]


def _review(capsys, log, scn_path, plan_path, out, *extra) -> tuple[int, dict, str]:
    code = main(["review", str(log), "--scenario", str(scn_path), "--plan", str(plan_path), "--out", str(out),
                 *extra])
    captured = capsys.readouterr()
    assert code in (0, 1), captured.err
    return code, json.loads((out / "review.json").read_text()), (out / "review.md").read_text()


def test_the_gust_takes_the_poi_out_of_view_and_the_calm_flight_does_not(flights):
    _, scn, _, _, flown = flights
    assert truth_runs(scn, flown["calm"]) == []
    lost = truth_runs(scn, flown["gust"])
    assert {name for _, name, _ in lost} >= {"fov_h", "fov_h_level"}


@pytest.mark.parametrize("kind", ["pose", "tf"])
@pytest.mark.parametrize("storage", list(STORAGES))
def test_the_review_finds_every_loss_within_one_log_sample_and_none_in_the_calm_flight(
        flights, capsys, storage, kind):
    folder, scn, scn_path, plan_path, flown = flights
    sample_s = LOG_EVERY * (flown["calm"].t_s[1] - flown["calm"].t_s[0])
    for label, flight in flown.items():
        bag = write_bag(folder / f"{label}_{storage}_{kind}", *_log(flight), storage=storage, kind=kind)
        out = folder / f"review_{label}_{storage}_{kind}"
        code, report, _ = _review(capsys, bag, scn_path, plan_path, out, *(["--child-frame", "cf231"]
                                                                            if kind == "tf" else []))
        truth = truth_runs(scn, flight)
        assert code == (1 if truth else 0)
        assert report["in_view"] == (not truth)
        assert report["log"]["attitude"] is True
        found = [(b["poi"], b["constraint"], b["start_s"]) for b in report["losses"]]
        assert len(found) == len(truth)
        for poi, name, start_s in truth:
            match = [s for p, n, s in found if (p, n) == (poi, name)]
            assert match and min(abs(s - start_s) for s in match) <= sample_s + 1e-6, (poi, name, start_s, found)
        # The log's clock starts with the flight: the plan's start is found at the first samples.
        assert 0.0 <= report["alignment"]["plan_start_s"] <= 2 * sample_s
        assert report["tracking"]["max_m"] == pytest.approx(
            float(np.max(np.linalg.norm(flight.state[::LOG_EVERY, :3] - flight.setpoint[::LOG_EVERY, :3], axis=1))),
            abs=0.02)


def test_a_csv_of_the_same_flight_gives_the_same_report(flights, capsys):
    folder, _, scn_path, plan_path, flown = flights
    t_s, p, q = _log(flown["gust"])
    csv_path = folder / "gust.csv"
    with csv_path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["t", "x", "y", "z", "qx", "qy", "qz", "qw"])
        writer.writerows([[repr(float(v)) for v in (t, *pk, *qk)] for t, pk, qk in zip(t_s, p, q)])
    bag = write_bag(folder / "gust_csv_bag", t_s, p, q, storage="mcap")
    from_bag = _review(capsys, bag, scn_path, plan_path, folder / "from_bag")
    from_csv = _review(capsys, csv_path, scn_path, plan_path, folder / "from_csv")
    assert from_bag[0] == from_csv[0] == 1
    for report in (from_bag[1], from_csv[1]):
        report.pop("log")
    # The bag's stamps are whole nanoseconds, the CSV's times floats: equal to a microsecond.
    _assert_close(from_bag[1], from_csv[1])

    def body(text: str) -> list[str]:
        return [line for line in text.splitlines() if not line.startswith(("- Log:", "- Frame:"))]

    assert body(from_bag[2]) == body(from_csv[2])
    assert "## Visibility losses" in from_csv[2]


def _with_take_off_and_landing(flown, floor_z: float, on_floor_s: float = 3.0, climb_s: float = 2.0,
                               settle_s: float = 2.0):
    """The flight's log with what a real one holds around it: ``on_floor_s`` at rest on the floor
    under the first point, a climb to it over ``climb_s``, a hover of ``settle_s``, the flight, and
    a descent to the floor. Returns the log and the log time of the flight's start."""
    t_s, p, q = _log(flown)
    dt = t_s[1] - t_s[0]
    lead_s = on_floor_s + climb_s + settle_s
    before = np.arange(-lead_s, 0.0, dt)
    rise = np.clip((before + climb_s + settle_s) / climb_s, 0.0, 1.0)
    smooth = rise**3 * (10.0 - 15.0 * rise + 6.0 * rise**2)
    p_before = np.column_stack([np.repeat(p[:1, :2], len(before), axis=0), floor_z + smooth * (p[0, 2] - floor_z)])
    after = np.arange(1, round(climb_s / dt) + 1) * dt
    p_after = np.column_stack([np.repeat(p[-1:, :2], len(after), axis=0),
                               p[-1, 2] + (floor_z - p[-1, 2]) * after / climb_s])
    yaw = 2.0 * np.arctan2(q[0, 2], q[0, 3]), 2.0 * np.arctan2(q[-1, 2], q[-1, 3])
    q_before = np.repeat([[0.0, 0.0, math.sin(0.5 * yaw[0]), math.cos(0.5 * yaw[0])]], len(before), axis=0)
    q_after = np.repeat([[0.0, 0.0, math.sin(0.5 * yaw[1]), math.cos(0.5 * yaw[1])]], len(after), axis=0)
    log = (np.concatenate([t_s[0] + before, t_s, t_s[-1] + after]), np.concatenate([p_before, p, p_after]),
           np.concatenate([q_before, q, q_after]))
    return log, t_s[0]


def test_time_zero_at_the_take_off_and_the_plan_found_after_it(flights, capsys):
    folder, scn, scn_path, plan_path, flown = flights
    floor_z = scn.workspace.floor
    for label, flight in flown.items():
        (t_s, p, q), flight_start = _with_take_off_and_landing(flight, floor_z)
        take_off = t_s[np.flatnonzero(p[:, 2] - floor_z > 0.1)[0]]
        bag = write_bag(folder / f"{label}_take_off", t_s, p, q, storage="mcap")
        code, report, text = _review(capsys, bag, scn_path, plan_path, folder / f"review_{label}_take_off")
        assert report["time_zero"]["how"].startswith("the take-off")
        assert report["time_zero"]["log_s"] == pytest.approx(take_off, abs=1e-6)
        shift = flight_start - take_off
        sample_s = t_s[1] - t_s[0]
        assert shift <= report["alignment"]["plan_start_s"] <= shift + 2 * sample_s
        # The floor, the climb and the descent are not checked: a loss there is no loss of the flight.
        truth = truth_runs(scn, flight)
        assert code == (1 if truth else 0)
        found = [(b["poi"], b["constraint"], b["start_s"]) for b in report["losses"]]
        assert len(found) == len(truth)
        for poi, name, start_s in truth:
            assert min(abs(s - (start_s + shift)) for p_, n, s in found if (p_, n) == (poi, name)) <= sample_s + 1e-6
