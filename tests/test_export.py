"""Flight and simulator export: the files fly the plan, and what they fly keeps the PoIs in view.

The CSV is read back here the way Crazyswarm2's ``loadcsv`` reads it (``np.loadtxt``, one
header row, 33 columns, ascending powers in local time) and evaluated with numpy's own
polynomial routines, not with the exporter's evaluator. Constraints are recomputed with the
tests' independent checker.
"""

from __future__ import annotations

import functools
import importlib.util
import io
import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st
from numpy.polynomial import polynomial as P
from shapely.ops import nearest_points

from tests.checker import check_states
from visplan.camera import poi_in_camera
from visplan.export import export
from visplan.export.crazyswarm import csv_header, part_paths
from visplan.export.flight import FitOptions, fit_flight
from visplan.export.mjcf import scene_mjcf, tag_mounts
from visplan.export.poly import PlanSamples, Retiming, fit_piecewise
from visplan.export.setpoints import SETPOINT_COLUMNS
from visplan.geometry import convex_partition
from visplan.scenario import bundled_scenarios, scenario_from_dict
from visplan.simulate import Trajectory, save_trajectory, simulate

POI_XYZ = (3.0, 0.0, 1.0)
BOX = [[0.5, -0.5], [1.5, -0.5], [1.5, 0.5], [0.5, 0.5]]


def _scenario(**overrides):
    d = {
        "format": "visplan-scenario",
        "version": 1,
        "name": "one-box",
        "workspace": {"min": [-4.0, -4.0, 0.0], "max": [4.0, 4.0, 2.5]},
        "camera": {"half_fov_h": 0.7854, "half_fov_v": 0.5236},
        "input_bounds": [0.5, 0.5, 0.2, 0.3],
        "standoff": 0.3,
        "vehicle_radius": 0.06,
        "obstacles": [{"id": "box", "polygon": BOX, "height": 2.0}],
        "pois": [{"id": "tag0", "position": list(POI_XYZ), "tag_id": 0, "tag_size": 0.16}],
        "start": [-3.0, 3.2, 1.0, -0.5],
        "goal": [2.0, 2.5, 1.2, -0.6],
    }
    d.update(overrides)
    return scenario_from_dict(d)


def _polyline_trajectory(scn, waypoints_xyz, speed_m_s, dt=0.02):
    """A single-integrator run along ``waypoints_xyz`` at constant speed, yaw at the PoI."""
    waypoints = np.asarray(waypoints_xyz, dtype=float)
    lengths = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(lengths)])
    n = int(math.ceil(s[-1] / (speed_m_s * dt)))
    s_k = np.linspace(0.0, s[-1], n + 1)
    xyz = np.stack([np.interp(s_k, s, waypoints[:, a]) for a in range(3)], axis=1)
    poi = np.asarray(scn.pois[0].position)
    yaw = np.arctan2(poi[1] - xyz[:, 1], poi[0] - xyz[:, 0])
    state = np.column_stack([xyz, yaw])
    step = np.diff(np.column_stack([xyz, np.unwrap(yaw)]), axis=0) / dt
    active = [[scn.pois[0].id] for _ in range(len(state))]
    return Trajectory(
        scenario=scn, planner="polyline", dt=dt, t=np.arange(len(state)) * dt, state=state,
        input=step, active_pois=active, reached=True, time_to_goal=n * dt,
    )


def _read_like_loadcsv(path):
    """``(durations (P,), coeffs (P, 4, 8))`` as Crazyswarm2's loader reads the file."""
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=range(33), ndmin=2)
    return data[:, 0], data[:, 1:].reshape(-1, 4, 8)


def _eval_pieces(durations, coeffs, t_s, order=0):
    """Evaluate with numpy's polyval/polyder, piece by piece, ``(N, 4)``."""
    t_s = np.asarray(t_s, dtype=float)
    breaks = np.concatenate([[0.0], np.cumsum(durations)])
    piece_of = np.clip(np.searchsorted(breaks, t_s, side="right") - 1, 0, len(durations) - 1)
    out = np.zeros((len(t_s), 4))
    for k in np.unique(piece_of):
        rows = piece_of == k
        for axis in range(4):
            c = P.polyder(coeffs[k, axis], order) if order else coeffs[k, axis]
            out[rows, axis] = P.polyval(t_s[rows] - breaks[k], c)
    return out


def _distance_to_path(points, path):
    """Distance (m) from each point ``(N, 3)`` to the polyline ``path`` ``(M, 3)``."""
    a, b = path[:-1], path[1:]
    ab = b - a
    ab2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    out = []
    for chunk in np.array_split(points, max(1, len(points) // 100)):
        t = np.einsum("nmk,mk->nm", chunk[:, None, :] - a[None], ab) / ab2
        closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
        out.append(np.min(np.linalg.norm(chunk[:, None, :] - closest, axis=2), axis=1))
    return np.concatenate(out)


def _joint_jumps(durations, coeffs, order):
    """Largest jump of derivative ``order`` across the joints."""
    jumps = [
        np.max(np.abs(
            [P.polyval(durations[k], P.polyder(coeffs[k, a], order) if order else coeffs[k, a])
             - P.polyval(0.0, P.polyder(coeffs[k + 1, a], order) if order else coeffs[k + 1, a]) for a in range(4)]
        ))
        for k in range(len(durations) - 1)
    ]
    return max(jumps, default=0.0)


@pytest.fixture(scope="module")
def cvf_run(tmp_path_factory):
    scn = _scenario()
    traj = simulate(scn, planner="cvf")
    assert traj.reached
    path = tmp_path_factory.mktemp("run") / "traj.json"
    save_trajectory(traj, path)
    return traj, path


@pytest.fixture(scope="module")
def cvf_csv(cvf_run, tmp_path_factory):
    """``visplan export`` of the CVF run as Crazyswarm2 CSV: (path, what it printed)."""
    out = tmp_path_factory.mktemp("export") / "flight.csv"
    stdout = io.StringIO()
    assert export(cvf_run[1], "crazyswarm-csv", out, stdout=stdout) == 0
    return out, stdout.getvalue()


def test_crazyswarm_csv_flies_the_cvf_plan(cvf_run, cvf_csv):
    traj, _ = cvf_run
    out, report = cvf_csv
    assert "occlusion" in report and "input" in report and f"wrote {out}" in report

    assert out.read_text().splitlines()[0] == csv_header()
    durations, coeffs = _read_like_loadcsv(out)
    assert 1 <= len(durations) <= 31 and np.all(durations > 0)

    t = np.linspace(0.0, durations.sum(), 1500)
    flown = _eval_pieces(durations, coeffs, t)
    plan_xyz = np.asarray(traj.state)[:, :3]
    # Geometric closeness both ways, independent of any clock: the flight stays on the path...
    assert _distance_to_path(flown[:, :3], plan_xyz).max() <= 0.02
    # ...and covers it, from the start to the end of the plan.
    assert _distance_to_path(plan_xyz[::5], flown[:, :3]).max() <= 0.02
    # Its yaw is the plan's at the nearest plan state (2 deg, plus the turn over those 2 cm).
    nearest = np.argmin(np.linalg.norm(flown[:, None, :3] - plan_xyz[None, ::2], axis=2), axis=1) * 2
    plan_yaw = np.unwrap(np.asarray(traj.state)[:, 3])
    assert np.degrees(np.abs(flown[:, 3] - plan_yaw[nearest])).max() <= 3.0
    np.testing.assert_allclose(flown[0], traj.state[0], atol=1e-9)
    np.testing.assert_allclose(flown[-1, :3], traj.state[-1][:3], atol=1e-9)

    for order in (1, 2):
        assert _joint_jumps(durations, coeffs, order) <= 1e-7
        ends = _eval_pieces(durations, coeffs, [0.0, durations.sum()], order)
        np.testing.assert_allclose(ends, 0.0, atol=1e-9)
    assert _joint_jumps(durations, coeffs, 0) <= 1e-9

    # What it flies keeps every constraint (the tests' own checker), and the input bounds.
    dense = np.linspace(0.0, durations.sum(), 4000)
    states = _eval_pieces(durations, coeffs, dense)
    velocity = _eval_pieces(durations, coeffs, dense, order=1)
    assert check_states(traj.scenario, states, [["tag0"]] * len(states)).ok
    assert np.all(np.abs(velocity) <= np.asarray(traj.scenario.input_bounds) + 1e-9)


def test_fit_stays_within_tolerance_of_the_plan_on_its_clock(cvf_run):
    traj, _ = cvf_run
    plan = PlanSamples.from_arrays(traj.t, traj.state)
    fit = fit_flight(plan, traj.active_pois, np.asarray(traj.scenario.input_bounds),
                     lambda s, a: check_states(traj.scenario, s, a).margins)
    assert fit.ok, fit.reason
    t = np.linspace(0.0, fit.poly.duration_s, 3000)
    reference = plan.at(fit.retiming.plan_time(t))
    flown = fit.poly.evaluate(t)
    assert np.linalg.norm(flown[:, :3] - reference[:, :3], axis=1).max() <= 0.02
    assert np.abs(flown[:, 3] - reference[:, 3]).max() <= math.radians(2.0)
    assert fit.retiming.stops_s == (0.0, plan.duration_s), "the CVF's velocity has no jump to stop at"
    assert fit.poly.duration_s == pytest.approx(fit.retiming.slowdown * plan.duration_s + fit.retiming.ramps_s[0])


def _corner_scenario():
    return _scenario(input_bounds=[0.5, 0.5, 0.2, 0.8], start=[0.0, 1.25, 1.0, -0.4], goal=[1.65, -0.6, 1.0, 0.4])


def _corner_run():
    """Around the occluded region's corner at the box's (1.5, 0.5), 8 cm outside it.

    One arm runs along the box's shadow edge, the other down the box's face towards the PoI.
    The region's corner is the box's: smoothing the turn cuts it, into the box and the sliver
    of shadow beside it, where the line of sight runs through the box.
    """
    scn = _corner_scenario()
    corner = np.array([1.5, 0.5])
    away = corner - np.asarray(POI_XYZ[:2])
    away /= np.linalg.norm(away)
    n_shadow = np.array([away[1], -away[0]])  # the shadow edge's normal, out of the shadow
    n_face = np.array([1.0, 0.0])
    vertex = np.linalg.solve(np.stack([n_shadow, n_face]), [corner @ n_shadow + 0.08, corner @ n_face + 0.08])
    start = vertex + 2.5 * away
    end = np.array([vertex[0], -1.2])
    waypoints = [[*start, 1.0], [*vertex, 1.0], [*end, 1.0]]
    return scn, _polyline_trajectory(scn, waypoints, 0.3)


def test_coarse_fit_cutting_into_the_occluded_region_is_refused(tmp_path):
    scn, traj = _corner_run()
    assert check_states(scn, np.asarray(traj.state), traj.active_pois).ok, "the plan itself is clear"
    traj_path = tmp_path / "corner.json"
    save_trajectory(traj, traj_path)

    # Deliberately coarse: two pieces, no stop at the turn, and the distance to the plan not held.
    coarse = FitOptions(max_pieces_per_upload=2, max_uploads=1, stop_jump=math.inf, max_position_error_m=1.0,
                        max_yaw_error_rad=1.0)
    out = tmp_path / "coarse.csv"
    stderr = io.StringIO()
    assert export(traj_path, "crazyswarm-csv", out, options=coarse, stdout=io.StringIO(), stderr=stderr) == 1
    assert "occlusion" in stderr.getvalue() and "refused" in stderr.getvalue()
    assert not out.exists()

    # The refused fit really cuts into the shadow: the tests' checker agrees.
    plan = PlanSamples.from_arrays(traj.t, traj.state)
    fit = fit_flight(plan, traj.active_pois, np.asarray(scn.input_bounds), lambda s, a: check_states(scn, s, a).margins, coarse)
    cut = check_states(scn, fit.poly.evaluate(fit.check.t_s), [["tag0"]] * fit.check.t_s.size)
    assert cut.maxima["occlusion"] > 0.0

    # --force writes it anyway; the default budget finds a fit that keeps clear.
    assert export(traj_path, "crazyswarm-csv", out, force=True, options=coarse, stdout=io.StringIO(),
                  stderr=io.StringIO()) == 0
    assert out.exists()
    fine = tmp_path / "fine.csv"
    assert export(traj_path, "crazyswarm-csv", fine, stdout=io.StringIO()) == 0
    durations, coeffs = _read_like_loadcsv(fine)
    dense = np.linspace(0.0, durations.sum(), 3000)
    assert check_states(scn, _eval_pieces(durations, coeffs, dense), [["tag0"]] * dense.size).ok


def _zigzag_run(n_legs=14):
    """A long flight with sharp turns, far from every constraint: it needs several uploads."""
    scn = _scenario(obstacles=[], start=[-3.0, -3.0, 1.0, 0.0], goal=[-3.0, 3.0, 1.0, 0.0],
                    pois=[{"id": "tag0", "position": [3.9, 0.0, 1.0], "tag_id": 0}])
    ys = np.linspace(-3.0, 3.0, n_legs + 1)
    xs = np.where(np.arange(n_legs + 1) % 2 == 0, -3.0, -1.0)
    return scn, _polyline_trajectory(scn, np.column_stack([xs, ys, np.full_like(xs, 1.0)]), 0.45)


@pytest.fixture(scope="module")
def zigzag_csv(tmp_path_factory):
    """The zigzag run and ``visplan export`` of it: (trajectory, first file, what it printed)."""
    _, traj = _zigzag_run()
    folder = tmp_path_factory.mktemp("zigzag")
    save_trajectory(traj, folder / "zigzag.json")
    stdout = io.StringIO()
    assert export(folder / "zigzag.json", "crazyswarm-csv", folder / "long.csv", stdout=stdout) == 0
    return traj, folder / "long.csv", stdout.getvalue()


def test_long_flight_is_split_into_double_buffered_uploads_continuous_across_files(zigzag_csv):
    traj, out, report = zigzag_csv
    paths = [p for p in part_paths(out, 10) if p.exists()]
    assert len(paths) >= 2
    assert f"wrote {paths[-1]}" in report
    parts = [_read_like_loadcsv(p) for p in paths]
    assert all(len(d) <= 15 for d, _ in parts), "two parts share the 4 KiB memory"
    durations = np.concatenate([d for d, _ in parts])
    coeffs = np.concatenate([c for _, c in parts])
    for order in range(3):
        assert _joint_jumps(durations, coeffs, order) <= 1e-7 * (1 + 10 * order)
    flown = _eval_pieces(durations, coeffs, np.linspace(0.0, durations.sum(), 3000))
    assert _distance_to_path(flown[:, :3], np.asarray(traj.state)[:, :3]).max() <= 0.02


def test_setpoints_csv_samples_the_flight_at_the_rate(cvf_run, cvf_csv, tmp_path):
    _, traj_path = cvf_run
    csv_out, sp_out = cvf_csv[0], tmp_path / "sp.csv"
    assert export(traj_path, "setpoints-csv", sp_out, rate_hz=25.0, stdout=io.StringIO()) == 0
    header = sp_out.read_text().splitlines()[0].split(",")
    assert tuple(header) == SETPOINT_COLUMNS
    rows = np.loadtxt(sp_out, delimiter=",", skiprows=1)
    col = {name: rows[:, i] for i, name in enumerate(header)}
    np.testing.assert_allclose(np.diff(col["t_s"])[:-1], 1.0 / 25.0, atol=1e-9)
    durations, coeffs = _read_like_loadcsv(csv_out)
    assert col["t_s"][-1] == pytest.approx(durations.sum())
    expected = _eval_pieces(durations, coeffs, col["t_s"])
    expected_v = _eval_pieces(durations, coeffs, col["t_s"], order=1)
    np.testing.assert_allclose(np.column_stack([col["x_m"], col["y_m"], col["z_m"]]), expected[:, :3], atol=1e-6)
    np.testing.assert_allclose(np.column_stack([col["vx_m_s"], col["vy_m_s"], col["vz_m_s"]]), expected_v[:, :3],
                               atol=1e-6)
    expected_a = _eval_pieces(durations, coeffs, col["t_s"], order=2)
    np.testing.assert_allclose(np.column_stack([col["ax_m_s2"], col["ay_m_s2"], col["az_m_s2"]]), expected_a[:, :3],
                               atol=1e-6)
    np.testing.assert_allclose(np.cos(col["yaw_rad"] - expected[:, 3]), 1.0, atol=1e-9)
    assert np.all((col["yaw_rad"] > -math.pi) & (col["yaw_rad"] <= math.pi))
    np.testing.assert_allclose(col["yaw_deg"], np.degrees(col["yaw_rad"]), atol=1e-5)
    np.testing.assert_allclose(col["yaw_rate_deg_s"], np.degrees(col["yaw_rate_rad_s"]), atol=1e-5)
    for name in ("vx_m_s", "vy_m_s", "vz_m_s", "yaw_rate_rad_s"):
        assert col[name][0] == pytest.approx(0.0, abs=1e-9) and col[name][-1] == pytest.approx(0.0, abs=1e-9)


def _load_example():
    path = Path(__file__).resolve().parents[1] / "examples" / "fly_with_cflib.py"
    spec = importlib.util.spec_from_file_location("fly_with_cflib", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _RadioStandIn:
    """Stands in for cflib's memory handler: keeps what would go over the radio, acks it."""

    def __init__(self):
        self.memory = bytearray()

    def write(self, memory, addr, data, flush_queue=False, progress_cb=None):
        end = addr + len(data)
        self.memory.extend(b"\0" * max(0, end - len(self.memory)))
        self.memory[addr:end] = data
        memory.write_done(memory, addr)


def test_cflib_packing_fits_the_trajectory_memory(cvf_csv):
    pytest.importorskip("cflib")
    from cflib.crazyflie.mem import MemoryElement, TrajectoryMemory

    fly = _load_example()
    pieces = fly.read_pieces(cvf_csv[0])
    radio = _RadioStandIn()
    mem = TrajectoryMemory(id=1, type=MemoryElement.TYPE_TRAJ, size=4096, mem_handler=radio)
    n_bytes = fly.upload(mem, pieces)
    assert n_bytes == 132 * len(pieces) == len(radio.memory) <= 4096
    packed = np.array([struct.unpack("<33f", bytes(radio.memory[132 * k : 132 * (k + 1)])) for k in range(len(pieces))])
    # cflib's layout: x, y, z, yaw coefficients (8 float32 each), then the duration.
    np.testing.assert_allclose(packed[:, :32], pieces[:, 1:], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(packed[:, 32], pieces[:, 0], rtol=1e-6)
    # What the Crazyflie flies, in float32, stays within a millimetre of the file's doubles.
    t = np.linspace(0.0, pieces[:, 0].sum(), 2000)
    as_flown = _eval_pieces(packed[:, 32], packed[:, :32].reshape(-1, 4, 8), t)
    as_written = _eval_pieces(pieces[:, 0], pieces[:, 1:].reshape(-1, 4, 8), t)
    assert np.abs(as_flown - as_written).max() <= 1e-3

    full = np.repeat(pieces[:1], 32, axis=0)
    with pytest.raises(ValueError, match="4096"):
        fly.upload(mem, full)
    assert fly.upload(mem, full[:31]) == 4092


def test_cflib_double_buffer_holds_two_parts(zigzag_csv):
    pytest.importorskip("cflib")
    from cflib.crazyflie.mem import MemoryElement, TrajectoryMemory

    fly = _load_example()
    traj, out, _ = zigzag_csv
    parts = [fly.read_pieces(p) for p in fly.part_files(out)]
    assert len(parts) >= 2
    half = 132 * max(len(p) for p in parts)
    mem = TrajectoryMemory(id=1, type=MemoryElement.TYPE_TRAJ, size=4096, mem_handler=_RadioStandIn())
    assert fly.upload(mem, parts[0], 0) + fly.upload(mem, parts[1], half) <= 4096
    assert fly.start_state(parts[0]) == pytest.approx(tuple(traj.state[0]), abs=1e-9)


L_SHAPE = [[0.0, 0.0], [2.0, 0.0], [2.0, 0.5], [0.5, 0.5], [0.5, 2.0], [0.0, 2.0]]


def test_mjcf_loads_in_mujoco_with_every_obstacle_and_tag(cvf_run, tmp_path):
    traj, traj_path = cvf_run
    out = tmp_path / "scene.xml"
    assert export(traj_path, "mjcf", out, stdout=io.StringIO()) == 0
    model = mujoco.MjModel.from_xml_path(str(out))
    assert model.body("obstacle:box").id >= 0
    assert model.geom("tag:tag0").id >= 0

    scn = _scenario(
        obstacles=[{"id": "L", "polygon": L_SHAPE, "height": 1.5}, {"id": "box", "polygon": BOX}],
        pois=[{"id": "tag0", "position": list(POI_XYZ), "tag_id": 0},
              {"id": "far", "position": [-3.0, -3.0, 1.5], "tag_id": 7, "tag_size": 0.2}],
    )
    model = mujoco.MjModel.from_xml_string(scene_mjcf(scn, tag_mounts(scn, None, None)))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for obstacle in scn.obstacles:
        assert model.body(f"obstacle:{obstacle.id}").id >= 0
    for poi in scn.pois:
        geom = model.geom(f"tag:{poi.id}")
        # The plate carries the one-cell quiet zone: 10 cells across for the marker's 8.
        np.testing.assert_allclose(model.geom_size[geom.id][:2], 0.5 * poi.tag_size * 10 / 8)
        assert np.linalg.norm(data.geom_xpos[geom.id] - poi.position) < 0.01

    def hit(x, y):
        geom_id = np.zeros(1, dtype=np.int32)
        distance = mujoco.mj_ray(model, data, np.array([x, y, 3.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geom_id)
        return model.geom(int(geom_id[0])).name if distance >= 0 else None, distance

    # Inside the L's arms the ray meets the prism's top; in its notch (the convex hull of a
    # single mesh would fill it) it reaches the floor.
    name, distance = hit(0.25, 1.5)
    assert name.startswith("obstacle:L:") and distance == pytest.approx(1.5)
    assert hit(1.2, 1.2)[0] == "floor"
    name, distance = hit(1.0, -0.25)
    assert name.startswith("obstacle:box:") and distance == pytest.approx(3.0 - 2.5)


_RENDER_START_VIEW = """
import json, sys
import cv2, mujoco
model = mujoco.MjModel.from_xml_path(sys.argv[1])
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
renderer = mujoco.Renderer(model, 1296, 1296)
renderer.update_scene(data, camera="start_view")
grey = cv2.cvtColor(renderer.render(), cv2.COLOR_RGB2GRAY)
dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters()).detectMarkers(grey)
found = {} if ids is None else {int(i): c.reshape(4, 2).mean(axis=0).tolist() for i, c in zip(ids.ravel(), corners)}
print(json.dumps(found))
"""


@pytest.mark.slow
def test_mjcf_start_view_sees_each_tag_where_the_camera_model_puts_it(cvf_run, tmp_path):
    """MuJoCo renders the onboard view at the start; OpenCV finds the marker at the pixel the
    project's pinhole model predicts, so texture, facing, camera pose and FoV all agree."""
    traj, traj_path = cvf_run
    out = tmp_path / "scene.xml"
    assert export(traj_path, "mjcf", out, stdout=io.StringIO()) == 0
    run = subprocess.run([sys.executable, "-c", _RENDER_START_VIEW, str(out)], capture_output=True, text=True,
                         env={**os.environ, "MUJOCO_GL": "egl"}, timeout=120)
    if run.returncode != 0:
        pytest.skip(f"no headless OpenGL for MuJoCo here: {run.stderr.strip().splitlines()[-1:]}")
    found = {int(k): v for k, v in json.loads(run.stdout).items()}
    scn = traj.scenario
    assert set(found) == {poi.tag_id for poi in scn.pois}
    assert scn.camera.resolution == (324, 324)
    # The planner's camera in both axes: its half-angles span half the image each way.
    focal_px = 648.0 / np.tan([scn.camera.half_fov_h, scn.camera.half_fov_v])
    assert scn.camera.half_fov_h != scn.camera.half_fov_v
    for poi in scn.pois:
        xc, yc, zc = poi_in_camera(np.asarray(poi.position), np.asarray(scn.start))
        predicted = 648.0 + focal_px * np.array([xc, yc]) / zc
        assert np.linalg.norm(np.asarray(found[poi.tag_id]) - predicted) <= 3.0


@st.composite
def _star_polygons(draw):
    """Simple star-shaped polygons with 3..10 vertices, often non-convex."""
    n = draw(st.integers(3, 10))
    angles = np.sort(np.array(draw(st.lists(st.floats(0.0, 2 * np.pi), min_size=n, max_size=n, unique=True))))
    radii = np.array(draw(st.lists(st.floats(0.3, 2.0), min_size=n, max_size=n)))
    polygon = shapely.Polygon(np.column_stack([radii * np.cos(angles), radii * np.sin(angles)]))
    if not polygon.is_valid or polygon.area < 1e-3 or np.min(np.diff(np.append(angles, angles[0] + 2 * np.pi))) < 0.05:
        return shapely.Polygon([(0, 0), (1, 0), (0, 1)])
    return polygon


@given(_star_polygons())
def test_convex_pieces_tile_the_polygon(polygon):
    pieces = convex_partition(list(polygon.exterior.coords)[:-1])
    assert all(piece.convex_hull.area - piece.area <= 1e-9 for piece in pieces)
    assert sum(piece.area for piece in pieces) == pytest.approx(polygon.area, rel=1e-9)
    assert shapely.union_all(pieces).symmetric_difference(polygon).area <= 1e-9
    assert len(pieces) <= max(1, len(polygon.exterior.coords) - 3)


@given(
    n_pieces=st.integers(2, 12),
    seed=st.integers(0, 2**31 - 1),
    continuity=st.sampled_from([2, 3]),
    rest_every=st.integers(0, 4),
)
def test_fit_keeps_continuity_and_rests_exactly(n_pieces, seed, continuity, rest_every):
    rng = np.random.default_rng(seed)
    breaks = np.concatenate([[0.0], np.cumsum(rng.uniform(0.2, 3.0, n_pieces))])
    freq = rng.uniform(0.1, 2.0, (1, 4))
    phase = rng.uniform(0.0, 2 * np.pi, (1, 4))

    def target(t):
        return np.sin(freq * t[:, None] + phase)

    rests = tuple(range(rest_every, n_pieces, rest_every)) if rest_every else ()
    poly = fit_piecewise(target, breaks, continuity, rest_breaks=rests)
    np.testing.assert_allclose(poly.t_breaks_s, breaks)
    scale = 1.0 + np.max(np.abs(poly.coeffs))
    for order in range(continuity + 1):
        assert _joint_jumps(poly.durations_s, poly.coeffs, order) <= 1e-9 * scale
    at_rest = breaks[[0, *rests, n_pieces]]
    np.testing.assert_allclose(_eval_pieces(poly.durations_s, poly.coeffs, at_rest), target(at_rest), atol=1e-9)
    for order in range(1, continuity + 1):
        np.testing.assert_allclose(_eval_pieces(poly.durations_s, poly.coeffs, at_rest, order), 0.0, atol=1e-9 * scale)


@given(
    legs_s=st.lists(st.floats(0.05, 20.0), min_size=1, max_size=5),
    slowdown=st.floats(1.0, 3.0),
    ramp_s=st.floats(0.05, 3.0),
)
def test_retiming_is_monotone_and_rests_at_every_stop(legs_s, slowdown, ramp_s):
    stops = np.concatenate([[0.0], np.cumsum(legs_s)])
    clock = Retiming.make(stops, slowdown, ramp_s)
    t = np.unique(np.concatenate([np.linspace(0.0, clock.duration_s, 4001), clock.flight_stops_s]))
    sigma = clock.plan_time(t)
    np.testing.assert_allclose(clock.plan_time(clock.flight_stops_s), stops, rtol=1e-12, atol=1e-12)
    apart = np.diff(t) > 1e-9  # a stop a round-off away from a grid time says nothing of the rate
    rate = np.diff(sigma)[apart] / np.diff(t)[apart]
    assert np.all(rate >= -1e-6) and np.all(rate <= 1.0 / slowdown + 1e-6)
    h = 1e-6
    for t_stop in clock.flight_stops_s:
        around = np.clip([t_stop - h, t_stop + h], 0.0, clock.duration_s)
        assert np.all(np.abs(clock.plan_time(around) - clock.plan_time(np.array([t_stop]))) <= 1e-9)
    np.testing.assert_allclose(clock.plan_time(clock.flight_time(sigma[::40])), sigma[::40], atol=1e-9)
    lengths = np.diff(stops)
    assert clock.duration_s == pytest.approx(np.sum(slowdown * lengths + ramp_s))


def test_a_mission_waypoint_becomes_a_stop(tmp_path):
    waypoint = [0.0, 2.8, 1.1, -0.5]
    scn = _scenario(mission=[{"goal": waypoint, "pois": ["tag0"]}, {"goal": [2.0, 2.5, 1.2, -0.6], "pois": ["tag0"]}])
    traj = simulate(scn, planner="cvf")
    assert traj.reached
    plan = PlanSamples.from_arrays(traj.t, traj.state)
    fit = fit_flight(plan, traj.active_pois, np.asarray(scn.input_bounds), lambda s, a: check_states(scn, s, a).margins)
    assert fit.ok, fit.reason
    assert len(fit.retiming.stops_s) == 3, "start, the waypoint, the end"
    at_stop = fit.poly.evaluate(fit.retiming.flight_stops_s[1:2])[0]
    assert np.linalg.norm(at_stop[:3] - waypoint[:3]) <= scn.planner.goal_tolerance[0] + 1e-9
    np.testing.assert_allclose(fit.poly.evaluate(fit.retiming.flight_stops_s[1:2], 1), 0.0, atol=1e-8)


def test_a_sharp_turn_becomes_a_stop_and_its_corner_is_kept():
    scn, traj = _corner_run()
    plan = PlanSamples.from_arrays(traj.t, traj.state)
    fit = fit_flight(plan, traj.active_pois, np.asarray(scn.input_bounds), lambda s, a: check_states(scn, s, a).margins)
    assert fit.ok, fit.reason
    assert len(fit.retiming.stops_s) == 3, "start, the turn, the end"
    t_turn = fit.retiming.flight_stops_s[1]
    corner = plan.at(np.array([fit.retiming.stops_s[1]]))[0]
    np.testing.assert_allclose(fit.poly.evaluate(np.array([t_turn]))[0], corner, atol=1e-9)
    for order in (1, 2, 3):
        np.testing.assert_allclose(fit.poly.evaluate(np.array([t_turn]), order), 0.0, atol=1e-8)


def test_bad_input_exits_2_naming_the_file(tmp_path):
    stderr = io.StringIO()
    missing = tmp_path / "missing.json"
    assert export(missing, "crazyswarm-csv", tmp_path / "f.csv", stderr=stderr) == 2
    assert str(missing) in stderr.getvalue() and len(stderr.getvalue().splitlines()) == 1
    stderr = io.StringIO()
    assert export(missing, "gcode", tmp_path / "f.csv", stderr=stderr) == 2
    assert "--format" in stderr.getvalue()


def _read_like_crazyswarm2(path):
    """Crazyswarm2's ``uav_trajectory.loadcsv`` exactly: no ``ndmin``, so one row is 1-D."""
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    return data[:, 0], data[:, 1:].reshape(-1, 4, 8)


def check_flight_files(paths):
    """Read back as Crazyswarm2 does: at rest at every part's ends, within the limits."""
    options = FitOptions()
    for path in paths:
        durations, coeffs = _read_like_crazyswarm2(path)
        assert len(durations) >= 2
        t = np.linspace(0.0, durations.sum(), max(400, int(200 * durations.sum())))
        acc = np.linalg.norm(_eval_pieces(durations, coeffs, t, 2)[:, :3], axis=1)
        jerk = np.linalg.norm(_eval_pieces(durations, coeffs, t, 3)[:, :3], axis=1)
        assert acc.max() <= options.max_acceleration_m_s2 + 1e-6
        assert jerk.max() <= options.max_jerk_m_s3 + 1e-6
        for order in (1, 2):
            np.testing.assert_allclose(_eval_pieces(durations, coeffs, [0.0, durations.sum()], order), 0.0, atol=1e-8)


@pytest.mark.slow
@pytest.mark.parametrize("name", bundled_scenarios())
def test_every_bundled_flight_fits_within_the_limits_and_reads_back(name, tmp_path):
    from visplan.fly import RECOMMENDED_TRACKING_MARGIN, with_tracking_margin
    from visplan.scenario import load_bundled_scenario

    traj = simulate(with_tracking_margin(load_bundled_scenario(name), RECOMMENDED_TRACKING_MARGIN))
    save_trajectory(traj, tmp_path / "t.json")
    stdout = io.StringIO()
    assert export(tmp_path / "t.json", "crazyswarm-csv", tmp_path / "f.csv", stdout=stdout) == 0
    assert "tracking margin this flight needs" in stdout.getvalue()
    check_flight_files([p for p in part_paths(tmp_path / "f.csv", 10) if p.exists()])
    # Planned without a margin, the flight is written only where its PoIs stay far enough
    # inside the tilted camera for the tracking; a refusal says what margin to plan with.
    bare = simulate(load_bundled_scenario(name))
    save_trajectory(bare, tmp_path / "bare.json")
    stderr = io.StringIO()
    code = export(tmp_path / "bare.json", "crazyswarm-csv", tmp_path / "bare.csv", stdout=io.StringIO(), stderr=stderr)
    assert code == 0 or ("view" in stderr.getvalue() and "plan with planner.tracking_margin" in stderr.getvalue())


def _fast_turn_run(turn_deg=75.0, turn_s=0.2, speed=0.5, dt=0.02):
    """Straight at full speed, a turn of ``turn_deg`` within ``turn_s``, straight on: no step of
    the plan jumps its velocity enough to be a stop, but the turn needs ~4 m/s^2 at speed."""
    scn = _scenario(obstacles=[], input_bounds=[0.5, 0.5, 0.2, 0.8],
                    pois=[{"id": "tag0", "position": [3.9, 3.9, 1.0], "tag_id": 0}])
    heading = np.concatenate([np.zeros(75), np.linspace(0.0, math.radians(turn_deg), round(turn_s / dt)),
                              np.full(75, math.radians(turn_deg))])
    xy = np.vstack([[-2.0, -2.0], [-2.0, -2.0] + np.cumsum(speed * dt * np.column_stack([np.cos(heading), np.sin(heading)]), axis=0)])
    poi = np.asarray(scn.pois[0].position)
    yaw = np.arctan2(poi[1] - xy[:, 1], poi[0] - xy[:, 0])
    state = np.column_stack([xy, np.ones(len(xy)), yaw])
    return scn, Trajectory(scenario=scn, planner="turn", dt=dt, t=np.arange(len(state)) * dt, state=state,
                           input=np.diff(state, axis=0) / dt, active_pois=[["tag0"]] * len(state), reached=True,
                           time_to_goal=(len(state) - 1) * dt)


def test_a_fast_turn_is_retimed_within_the_limits_or_refused(tmp_path):
    scn, traj = _fast_turn_run()
    plan = PlanSamples.from_arrays(traj.t, traj.state)

    def margins(s, a):
        return check_states(scn, s, a).margins

    # Followed within 5 mm, the turn flown at speed takes far more than the limit.
    close = dict(max_position_error_m=0.005)
    loose = fit_flight(plan, traj.active_pois, np.asarray(scn.input_bounds), margins,
                       FitOptions(max_acceleration_m_s2=9.0, max_jerk_m_s3=1e4, **close))
    assert loose.ok and loose.check.peak_acceleration_m_s2 > 2.5, loose.check.peak_acceleration_m_s2

    fit = fit_flight(plan, traj.active_pois, np.asarray(scn.input_bounds), margins, FitOptions(**close))
    assert fit.ok and fit.check.peak_acceleration_m_s2 <= 2.0 and fit.check.peak_jerk_m_s3 <= 10.0
    assert len(fit.retiming.stops_s) > len(loose.retiming.stops_s) or fit.retiming.slowdown > loose.retiming.slowdown

    save_trajectory(traj, tmp_path / "turn.json")
    stdout = io.StringIO()
    assert export(tmp_path / "turn.json", "crazyswarm-csv", tmp_path / "turn.csv", options=FitOptions(**close),
                  stdout=stdout) == 0
    assert "peak acceleration" in stdout.getvalue()
    stuck = FitOptions(max_stops=0, slowdowns=(1.0,), **close)
    stderr = io.StringIO()
    assert export(tmp_path / "turn.json", "crazyswarm-csv", tmp_path / "stuck.csv", options=stuck,
                  stdout=io.StringIO(), stderr=stderr) == 1
    assert "acceleration by" in stderr.getvalue() and not (tmp_path / "stuck.csv").exists()


def test_re_export_removes_stale_parts(zigzag_csv, tmp_path):
    _, first, _ = zigzag_csv
    folder = first.parent
    n_before = len([p for p in part_paths(first, 10) if p.exists()])
    assert n_before >= 2
    traj = simulate(_scenario())
    save_trajectory(traj, tmp_path / "short.json")
    stdout = io.StringIO()
    assert export(tmp_path / "short.json", "crazyswarm-csv", first, stdout=stdout) == 0
    assert not any(p.exists() for p in part_paths(first, 10)[1:])
    assert "removed" in stdout.getvalue() and f"{first.stem}_part2" in stdout.getvalue()
    fly = _load_example()
    assert fly.part_files(first) == [first]
    # Re-export the long flight for the tests that share the fixture.
    assert export(folder / "zigzag.json", "crazyswarm-csv", first, stdout=io.StringIO()) == 0


def test_parts_hand_over_at_rest(zigzag_csv):
    _, out, _ = zigzag_csv
    for path in [p for p in part_paths(out, 10) if p.exists()]:
        durations, coeffs = _read_like_crazyswarm2(path)
        assert 2 <= len(durations) <= 15
        for order in (1, 2, 3):
            np.testing.assert_allclose(_eval_pieces(durations, coeffs, [0.0, durations.sum()], order), 0.0, atol=1e-8)


def test_a_one_piece_flight_is_written_as_two_exact_halves(tmp_path):
    scn = _scenario(obstacles=[], pois=[{"id": "tag0", "position": [3.9, 0.0, 1.0], "tag_id": 0}])
    traj = _polyline_trajectory(scn, [[-1.0, 0.0, 1.0], [-0.9, 0.0, 1.0]], 0.3)
    save_trajectory(traj, tmp_path / "short.json")
    assert export(tmp_path / "short.json", "crazyswarm-csv", tmp_path / "short.csv", stdout=io.StringIO()) == 0
    durations, coeffs = _read_like_crazyswarm2(tmp_path / "short.csv")
    assert len(durations) >= 2

    poly = fit_piecewise(lambda t: np.column_stack([np.sin(t), np.cos(t), t, t**2]), np.array([0.0, 0.7, 1.5]))
    halves = poly.part(1, 2)
    assert halves.n_pieces == 2
    t = np.linspace(0.0, 0.8, 200)
    np.testing.assert_allclose(halves.evaluate(t), poly.evaluate(t + 0.7), atol=1e-12)
    for order in (1, 2, 3):
        np.testing.assert_allclose(halves.evaluate(t, order), poly.evaluate(t + 0.7, order), atol=1e-9)


def _traj_json(tmp_path, mutate):
    traj = simulate(_scenario())
    d = traj.to_json()
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    return path


@pytest.mark.parametrize("fmt", ["crazyswarm-csv", "setpoints-csv", "mjcf"])
@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(active_pois=d["active_pois"][:10]), "active_pois"),
        (lambda d: d["active_pois"].__setitem__(3, ["nobody"]), "active_pois[3]"),
        (lambda d: d.update(t=d["t"][:1], state=d["state"][:1], input=[], active_pois=d["active_pois"][:1]), "t"),
    ],
    ids=["active-pois-short", "unknown-poi", "one-state"],
)
def test_inconsistent_trajectory_exits_2_with_one_line(tmp_path, fmt, mutate, field):
    path = _traj_json(tmp_path, mutate)
    stderr = io.StringIO()
    assert export(path, fmt, tmp_path / "out.x", stdout=io.StringIO(), stderr=stderr) == 2
    line = stderr.getvalue()
    assert len(line.splitlines()) == 1 and str(path) in line and f"{field}:" in line
    assert not (tmp_path / "out.x").exists() and not (tmp_path / "out_tags").exists()


def test_bad_rate_and_unwritable_outputs_exit_2(cvf_run, tmp_path):
    _, traj_path = cvf_run
    for rate in (1e9, 0.0, math.nan):
        stderr = io.StringIO()
        assert export(traj_path, "setpoints-csv", tmp_path / "sp.csv", rate_hz=rate, stderr=stderr) == 2
        assert stderr.getvalue().startswith("--rate:") and len(stderr.getvalue().splitlines()) == 1
    stderr = io.StringIO()
    assert export(traj_path, "crazyswarm-csv", tmp_path / "nowhere" / "f.csv", stderr=stderr) == 2
    assert "does not exist" in stderr.getvalue()
    # The MJCF's file name is a folder: the scene cannot be written, and its marker images go too.
    (tmp_path / "scene.xml").mkdir()
    stderr = io.StringIO()
    assert export(traj_path, "mjcf", tmp_path / "scene.xml", stdout=io.StringIO(), stderr=stderr) == 2
    assert len(stderr.getvalue().splitlines()) == 1 and not (tmp_path / "scene_tags").exists()


@pytest.mark.slow
def test_mjcf_tags_sit_flush_on_their_faces_facing_out(tmp_path):
    from visplan.fly import RECOMMENDED_TRACKING_MARGIN, with_tracking_margin
    from visplan.scenario import load_bundled_scenario

    scn = with_tracking_margin(load_bundled_scenario("hw2_heights"), RECOMMENDED_TRACKING_MARGIN)
    traj = simulate(scn)
    save_trajectory(traj, tmp_path / "t.json")
    assert export(tmp_path / "t.json", "mjcf", tmp_path / "scene.xml", stdout=io.StringIO()) == 0
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    column = shapely.Polygon(scn.obstacles[0].polygon)
    for poi in scn.pois:
        back = model.geom(f"tag:{poi.id}:back").id
        centre, R, half = data.geom_xpos[back], data.geom_xmat[back].reshape(3, 3), model.geom_size[back]
        corners = np.array([centre + R @ (half * (2 * np.array(s) - 1)) for s in np.ndindex(2, 2, 2)])
        depth = [column.exterior.distance(shapely.Point(c[:2])) if column.contains(shapely.Point(c[:2])) else 0.0
                 for c in corners]
        assert max(depth) <= 1e-6, f"{poi.id}: the card reaches {max(depth) * 100:.2f} cm into the column"
        normal = R[:, 2]
        assert abs(normal[2]) <= 1e-9
        # Facing out of the face it is mounted on: the face's normal, away from the column.
        nearest = np.asarray(nearest_points(column.exterior, shapely.Point(poi.position[:2]))[0].coords[0])
        assert column.exterior.distance(shapely.Point(centre[:2] - (half[2] + 1e-6) * normal[:2])) <= 2e-6
        assert not column.contains(shapely.Point(centre[:2] + 0.05 * normal[:2]))
        assert np.linalg.norm(nearest - poi.position[:2]) <= 1e-9
    # A tag free of any face still faces where the plan watches it from.
    free = tag_mounts(_scenario(), None, None)["tag0"]
    assert free.support == ""
    toward_start = np.asarray(_scenario().start[:2]) - POI_XYZ[:2]
    np.testing.assert_allclose(free.normal_xy, toward_start / np.linalg.norm(toward_start))


@pytest.mark.slow
def test_mjcf_drone_replays_the_flight(cvf_run, tmp_path):
    traj, traj_path = cvf_run
    assert export(traj_path, "mjcf", tmp_path / "scene.xml", stdout=io.StringIO()) == 0
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))
    data = mujoco.MjData(model)
    plan = PlanSamples.from_arrays(traj.t, traj.state)
    fit = fit_flight(plan, traj.active_pois, np.asarray(traj.scenario.input_bounds),
                     lambda s, a: check_states(traj.scenario, s, a).margins)
    assert model.nkey == len(np.arange(0.0, fit.poly.duration_s, 0.1)) + 1
    drone = model.body("drone")
    assert drone.mocapid[0] >= 0
    for k in (0, model.nkey // 2, model.nkey - 1):
        mujoco.mj_resetDataKeyframe(model, data, k)
        mujoco.mj_forward(model, data)
        expected = fit.poly.evaluate(np.array([data.time]))[0]
        np.testing.assert_allclose(data.xpos[drone.id], expected[:3], atol=1e-5)
        camera = model.camera("onboard").id
        forward = -data.cam_xmat[camera].reshape(3, 3)[:, 2]
        assert math.atan2(forward[1], forward[0]) == pytest.approx(math.remainder(expected[3], 2 * math.pi), abs=1e-4)


_RENDER_ONBOARD = """
import json, sys
import cv2, mujoco
model = mujoco.MjModel.from_xml_path(sys.argv[1])
data = mujoco.MjData(model)
renderer = mujoco.Renderer(model, 1296, 1296)
dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
detector = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
seen = []
poses = json.loads(sys.argv[2])
for pos, quat in poses:
    data.mocap_pos[0], data.mocap_quat[0] = pos, quat
    mujoco.mj_forward(model, data)
    renderer.update_scene(data, camera="onboard")
    _, ids, _ = detector.detectMarkers(cv2.cvtColor(renderer.render(), cv2.COLOR_RGB2GRAY))
    seen.append([] if ids is None else sorted(int(i) for i in ids.ravel()))
print(json.dumps(seen))
"""


def _render_onboard(scene, poses):
    run = subprocess.run([sys.executable, "-c", _RENDER_ONBOARD, str(scene), json.dumps(poses)], capture_output=True,
                         text=True, env={**os.environ, "MUJOCO_GL": "egl"}, timeout=300)
    if run.returncode != 0:
        pytest.skip(f"no headless OpenGL for MuJoCo here: {run.stderr.strip().splitlines()[-1:]}")
    return json.loads(run.stdout)


@pytest.mark.slow
def test_mjcf_onboard_camera_finds_the_mounted_tags_from_the_plan_and_none_from_behind(tmp_path):
    from visplan.fly import RECOMMENDED_TRACKING_MARGIN, with_tracking_margin
    from visplan.scenario import load_bundled_scenario

    scn = with_tracking_margin(load_bundled_scenario("hw2_heights"), RECOMMENDED_TRACKING_MARGIN)
    traj = simulate(scn)
    save_trajectory(traj, tmp_path / "t.json")
    assert export(tmp_path / "t.json", "mjcf", tmp_path / "scene.xml", stdout=io.StringIO()) == 0
    # From the plan's own states (level camera), a sample per watched tag.
    ids = {poi.id: poi.tag_id for poi in scn.pois}
    poses, expected = [], []
    for poi_id in ids:
        watching = [k for k, active in enumerate(traj.active_pois) if active == [poi_id]]
        for k in watching[len(watching) // 3 :: max(1, len(watching) // 3)][:2]:
            x, y, z, yaw = traj.state[k]
            poses.append([[x, y, z], [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]])
            expected.append(ids[poi_id])
    seen = _render_onboard(tmp_path / "scene.xml", poses)
    found = sum(tag in got for tag, got in zip(expected, seen))
    assert found >= 0.75 * len(expected), list(zip(expected, seen))

    # Behind a free-standing tag, looking at its back: blank card, no (mirrored) marker.
    scn = _scenario(obstacles=[])
    traj = simulate(scn)
    save_trajectory(traj, tmp_path / "free.json")
    assert export(tmp_path / "free.json", "mjcf", tmp_path / "free.xml", stdout=io.StringIO()) == 0
    n = tag_mounts(scn, np.asarray(traj.state), traj.active_pois)["tag0"].normal_xy
    front = np.asarray(POI_XYZ) + 1.0 * np.array([n[0], n[1], 0.0])
    behind = np.asarray(POI_XYZ) - 1.0 * np.array([n[0], n[1], 0.0])
    poses = []
    for eye in (front, behind):
        yaw = math.atan2(POI_XYZ[1] - eye[1], POI_XYZ[0] - eye[0])
        poses.append([eye.tolist(), [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]])
    assert _render_onboard(tmp_path / "free.xml", poses) == [[0], []]


class _FakeCommander:
    def __init__(self, log, fail_on=()):
        self.log, self.fail_on, self.calls = log, fail_on, []
        self.error: BaseException = RuntimeError("radio link lost")

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.log.append(name)
            self.calls.append((name, args, kwargs))
            if name in self.fail_on:
                raise self.error
        return call


class _FakeLink:
    """Stands in for a connected Crazyflie: memory acked, commands logged, a fixed estimate."""

    def __init__(self, position, fail_on=()):
        from cflib.crazyflie.mem import MemoryElement, TrajectoryMemory

        self.log = []
        self.commander = _FakeCommander(self.log, fail_on)
        self.trajectory_mem = TrajectoryMemory(id=1, type=MemoryElement.TYPE_TRAJ, size=4096,
                                               mem_handler=_RadioStandIn())
        self._position = np.asarray(position, dtype=float)

    def reset_estimator(self):
        self.log.append("reset_estimator")

    def position(self):
        return self._position


def test_example_checks_the_start_and_lands_on_any_error(zigzag_csv):
    pytest.importorskip("cflib")
    fly = _load_example()
    _, out, _ = zigzag_csv
    parts = [fly.read_pieces(p) for p in fly.part_files(out)]
    x, y, z, _ = fly.start_state(parts[0])

    far = _FakeLink([x + 1.0, y, 0.0])
    with pytest.raises(fly.FlightError, match="from under the flight's start"):
        fly.fly(far, parts, sleep=lambda s: None)
    assert far.log == ["reset_estimator"], "nothing flies before the estimate and the start are checked"

    near = _FakeLink([x + 0.1, y, 0.0])
    fly.fly(near, parts, sleep=lambda s: None)
    assert near.log[:2] == ["reset_estimator", "define_trajectory"]
    assert near.log.count("start_trajectory") == len(parts) and near.log[-2:] == ["land", "stop"]

    failing = _FakeLink([x, y, 0.0], fail_on=("start_trajectory",))
    with pytest.raises(RuntimeError, match="radio link lost"):
        fly.fly(failing, parts, sleep=lambda s: None)
    assert failing.log[-2:] == ["land", "stop"]
    # Every landing keeps the yaw the Crazyflie has (cflib: yaw=None), none turns to yaw 0.
    for link in (near, failing):
        landings = [call for call in link.commander.calls if call[0] == "land"]
        assert landings and all(kwargs.get("yaw", 0.0) is None for _, _, kwargs in landings)
    lost = _FakeLink([x, y, 0.0], fail_on=("start_trajectory", "land"))
    with pytest.raises(fly.FlightError, match="radio link lost; landing failed too"):
        fly.fly(lost, parts, sleep=lambda s: None)


@pytest.mark.parametrize("failure", ["no radio", "upload", "interrupt"])
def test_example_turns_every_failure_into_one_line_after_landing(zigzag_csv, capsys, monkeypatch, failure):
    pytest.importorskip("cflib")
    import cflib.crazyflie.syncCrazyflie as sync
    import cflib.crtp

    fly = _load_example()
    _, out, _ = zigzag_csv
    x, y, _, _ = fly.start_state(fly.read_pieces(out))
    link = _FakeLink([x, y, 0.0])

    class _Connection:
        def __init__(self, uri, cf=None):
            if failure == "no radio":
                raise Exception("Cannot find a Crazyradio Dongle")  # what cflib raises

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(cflib.crtp, "init_drivers", lambda: None)
    monkeypatch.setattr(sync, "SyncCrazyflie", _Connection)
    monkeypatch.setattr(fly, "CrazyflieLink", lambda scf: link)
    monkeypatch.setattr(fly, "fly", functools.partial(fly.fly, sleep=lambda s: None))
    if failure == "upload":
        # The second part's upload fails while the first one flies.
        uploads = iter([True, False])
        monkeypatch.setattr(type(link.trajectory_mem), "write_data_sync", lambda self, start_addr=0: next(uploads))
    if failure == "interrupt":
        link.commander.fail_on, link.commander.error = ("start_trajectory",), KeyboardInterrupt()
    assert fly.main([str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    expected = {"no radio": "Cannot find a Crazyradio Dongle", "upload": "trajectory upload failed",
                "interrupt": "interrupted"}[failure]
    assert expected in err[0] and "flight failed" in err[0]
    if failure != "no radio":
        assert link.log[-2:] == ["land", "stop"], "the line comes after the landing"


def test_example_names_a_missing_or_mismatched_file_in_one_line(zigzag_csv, tmp_path, capsys):
    pytest.importorskip("cflib")
    fly = _load_example()
    assert fly.main([str(tmp_path / "missing.csv")]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "missing.csv" in err
    (tmp_path / "bad.csv").write_text("duration,x^0\n1.0,abc\n")
    assert fly.main([str(tmp_path / "bad.csv")]) == 2
    assert "bad.csv" in capsys.readouterr().err
    # A second part that does not start where the first ends (from another export) is refused.
    _, out, _ = zigzag_csv
    first = fly.part_files(out)[0]
    (tmp_path / "mix.csv").write_text(first.read_text())
    (tmp_path / "mix_part2.csv").write_text(fly.part_files(out)[-1].read_text())
    assert fly.main([str(tmp_path / "mix.csv")]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "mix_part2.csv" in err and "re-export" in err
