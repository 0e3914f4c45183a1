"""Flight and simulator export: the files fly the plan, and what they fly keeps the PoIs in view.

The CSV is read back here the way Crazyswarm2's ``loadcsv`` reads it (``np.loadtxt``, one
header row, 33 columns, ascending powers in local time) and evaluated with numpy's own
polynomial routines, not with the exporter's evaluator. Constraints are recomputed with the
tests' independent checker.
"""

from __future__ import annotations

import importlib.util
import io
import math
import struct
from pathlib import Path

import mujoco
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import polynomial as P

from tests.checker import check_states
from visplan.export import export
from visplan.export.crazyswarm import csv_header, part_paths
from visplan.export.flight import FitOptions, fit_flight
from visplan.export.mjcf import convex_pieces, scene_mjcf, tag_facing
from visplan.export.poly import PlanSamples, Retiming, fit_piecewise
from visplan.export.setpoints import SETPOINT_COLUMNS
from visplan.scenario import scenario_from_dict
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
    breaks = np.concatenate([[0.0], np.cumsum(durations)])
    out = np.zeros((len(t_s), 4))
    for i, t in enumerate(t_s):
        k = min(max(np.searchsorted(breaks, t, side="right") - 1, 0), len(durations) - 1)
        for axis in range(4):
            c = P.polyder(coeffs[k, axis], order) if order else coeffs[k, axis]
            out[i, axis] = P.polyval(t - breaks[k], c)
    return out


def _distance_to_path(points, path):
    """Distance (m) from each point ``(N, 3)`` to the polyline ``path`` ``(M, 3)``."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.einsum("nmk,mk->nm", points[:, None, :] - a[None], ab) / np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None, :] - closest, axis=2), axis=1)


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


def test_crazyswarm_csv_flies_the_cvf_plan(cvf_run, tmp_path):
    traj, traj_path = cvf_run
    out = tmp_path / "flight.csv"
    stdout = io.StringIO()
    assert export(traj_path, "crazyswarm-csv", out, stdout=stdout) == 0
    report = stdout.getvalue()
    assert "occlusion" in report and "input" in report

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
    assert fit.poly.duration_s == pytest.approx(fit.retiming.slowdown * plan.duration_s + fit.retiming.ramp_s)


def _corner_scenario():
    return _scenario(input_bounds=[0.5, 0.5, 0.2, 0.8], start=[0.0, 1.25, 1.0, -0.4], goal=[1.65, -0.6, 1.0, 0.4])


def _corner_run():
    """Around the occluded region's corner at the box's (1.5, 0.5), 6 cm outside it."""
    scn = _corner_scenario()
    corner = np.array([1.5, 0.5])
    away = np.array([1.5 - POI_XYZ[0], 0.5 - POI_XYZ[1]])
    away /= np.linalg.norm(away)
    outward = np.array([-away[1], away[0]])  # normal of the shadow edge, out of the shadow
    offset = 0.06
    start = corner + offset * outward + 1.6 * away
    vertex = corner + offset * (outward + np.array([1.0, 0.0])) / np.linalg.norm(outward + [1.0, 0.0]) * 1.3
    end = np.array([corner[0] + offset + 0.12, -0.55])
    waypoints = [[*start, 1.0], [*vertex, 1.0], [*end, 1.0]]
    return scn, _polyline_trajectory(scn, waypoints, 0.3)


def test_coarse_fit_cutting_into_the_occluded_region_is_refused(tmp_path):
    scn, traj = _corner_run()
    assert check_states(scn, np.asarray(traj.state), traj.active_pois).ok, "the plan itself is clear"
    traj_path = tmp_path / "corner.json"
    save_trajectory(traj, traj_path)

    coarse = FitOptions(max_pieces_per_upload=2, max_uploads=1, max_position_error_m=1.0, max_yaw_error_rad=1.0)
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


def _zigzag_run(n_legs=24):
    """A long flight with sharp turns, far from every constraint: it needs several uploads."""
    scn = _scenario(obstacles=[], start=[-3.0, -3.0, 1.0, 0.0], goal=[-3.0, 3.0, 1.0, 0.0],
                    pois=[{"id": "tag0", "position": [3.9, 0.0, 1.0], "tag_id": 0}])
    ys = np.linspace(-3.0, 3.0, n_legs + 1)
    xs = np.where(np.arange(n_legs + 1) % 2 == 0, -3.0, -1.0)
    return scn, _polyline_trajectory(scn, np.column_stack([xs, ys, np.full_like(xs, 1.0)]), 0.45)


def test_long_flight_is_split_into_double_buffered_uploads_continuous_across_files(tmp_path):
    scn, traj = _zigzag_run()
    traj_path = tmp_path / "zigzag.json"
    save_trajectory(traj, traj_path)
    out = tmp_path / "long.csv"
    stdout = io.StringIO()
    assert export(traj_path, "crazyswarm-csv", out, stdout=stdout) == 0
    paths = [p for p in part_paths(out, 10) if p.exists()]
    assert len(paths) >= 2
    assert f"wrote {paths[-1]}" in stdout.getvalue()
    parts = [_read_like_loadcsv(p) for p in paths]
    assert all(len(d) <= 15 for d, _ in parts), "two parts share the 4 KiB memory"
    durations = np.concatenate([d for d, _ in parts])
    coeffs = np.concatenate([c for _, c in parts])
    for order in range(3):
        assert _joint_jumps(durations, coeffs, order) <= 1e-7 * (1 + 10 * order)
    flown = _eval_pieces(durations, coeffs, np.linspace(0.0, durations.sum(), 3000))
    assert _distance_to_path(flown[:, :3], np.asarray(traj.state)[:, :3]).max() <= 0.02


def test_setpoints_csv_samples_the_flight_at_the_rate(cvf_run, tmp_path):
    traj, traj_path = cvf_run
    csv_out, sp_out = tmp_path / "f.csv", tmp_path / "sp.csv"
    assert export(traj_path, "crazyswarm-csv", csv_out, stdout=io.StringIO()) == 0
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


def test_cflib_packing_fits_the_trajectory_memory(cvf_run, tmp_path):
    pytest.importorskip("cflib")
    from cflib.crazyflie.mem import MemoryElement, TrajectoryMemory

    fly = _load_example()
    _, traj_path = cvf_run
    out = tmp_path / "f.csv"
    assert export(traj_path, "crazyswarm-csv", out, stdout=io.StringIO()) == 0
    pieces = fly.read_pieces(out)
    radio = _RadioStandIn()
    mem = TrajectoryMemory(id=1, type=MemoryElement.TYPE_TRAJ, size=4096, mem_handler=radio)
    n_bytes = fly.upload(mem, pieces)
    assert n_bytes == 132 * len(pieces) == len(radio.memory) <= 4096
    for k, row in enumerate(pieces):
        values = struct.unpack("<33f", bytes(radio.memory[132 * k : 132 * (k + 1)]))
        # cflib's layout: x, y, z, yaw coefficients (8 float32 each), then the duration.
        np.testing.assert_allclose(values[:32], row[1:], rtol=1e-6, atol=1e-6)
        assert values[32] == pytest.approx(row[0], rel=1e-6)

    full = np.repeat(pieces[:1], 32, axis=0)
    with pytest.raises(ValueError, match="4096"):
        fly.upload(mem, full)
    assert fly.upload(mem, full[:31]) == 4092


def test_cflib_double_buffer_holds_two_parts(tmp_path):
    pytest.importorskip("cflib")
    from cflib.crazyflie.mem import MemoryElement, TrajectoryMemory

    fly = _load_example()
    _, traj = _zigzag_run()
    traj_path = tmp_path / "z.json"
    save_trajectory(traj, traj_path)
    out = tmp_path / "z.csv"
    assert export(traj_path, "crazyswarm-csv", out, stdout=io.StringIO()) == 0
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
    model = mujoco.MjModel.from_xml_string(scene_mjcf(scn, tag_facing(scn, None, None)))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for obstacle in scn.obstacles:
        assert model.body(f"obstacle:{obstacle.id}").id >= 0
    for poi in scn.pois:
        geom = model.geom(f"tag:{poi.id}")
        np.testing.assert_allclose(model.geom_size[geom.id][:2], 0.5 * poi.tag_size)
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
    name, distance = hit(-1.5, -1.5)
    assert name.startswith("obstacle:box:") and distance == pytest.approx(3.0 - 2.5)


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


@settings(max_examples=60, deadline=None)
@given(_star_polygons())
def test_convex_pieces_tile_the_polygon(polygon):
    pieces = convex_pieces(list(polygon.exterior.coords)[:-1])
    assert all(piece.convex_hull.area - piece.area <= 1e-9 for piece in pieces)
    assert sum(piece.area for piece in pieces) == pytest.approx(polygon.area, rel=1e-9)
    assert shapely.union_all(pieces).symmetric_difference(polygon).area <= 1e-9
    assert len(pieces) <= max(1, len(polygon.exterior.coords) - 3)


@settings(max_examples=25, deadline=None)
@given(
    n_pieces=st.integers(2, 12),
    seed=st.integers(0, 2**31 - 1),
    continuity=st.sampled_from([2, 3]),
)
def test_fit_keeps_continuity_and_rest_exactly(n_pieces, seed, continuity):
    rng = np.random.default_rng(seed)
    breaks = np.concatenate([[0.0], np.cumsum(rng.uniform(0.2, 3.0, n_pieces))])
    freq = rng.uniform(0.1, 2.0, (1, 4))
    phase = rng.uniform(0.0, 2 * np.pi, (1, 4))
    poly = fit_piecewise(lambda t: np.sin(freq * t[:, None] + phase), breaks, continuity)
    np.testing.assert_allclose(poly.t_breaks_s, breaks)
    scale = 1.0 + np.max(np.abs(poly.coeffs))
    for order in range(continuity + 1):
        left = np.array([poly.evaluate(breaks[k + 1] - 0.0, order) for k in range(n_pieces - 1)])
        for k in range(n_pieces - 1):
            tau = poly.durations_s[k]
            end_of_k = np.einsum("k,ak->a", _powers_row(tau, order), poly.coeffs[k])
            start_of_next = np.einsum("k,ak->a", _powers_row(0.0, order), poly.coeffs[k + 1])
            np.testing.assert_allclose(end_of_k, start_of_next, atol=1e-9 * scale)
        assert left.shape == (n_pieces - 1, 1, 4)
    for order in range(1, continuity + 1):
        np.testing.assert_allclose(poly.evaluate(np.array([0.0, breaks[-1]]), order), 0.0, atol=1e-9 * scale)
    np.testing.assert_allclose(poly.evaluate(np.array([0.0, breaks[-1]])), np.sin(freq * breaks[[0, -1], None] + phase),
                               atol=1e-9)


def _powers_row(tau, order):
    k = np.arange(8)
    factor = np.array([math.perm(int(i), order) for i in k], dtype=float)
    return factor * tau ** np.clip(k - order, 0, None) * (k >= order)


@settings(max_examples=40, deadline=None)
@given(
    plan_s=st.floats(0.1, 60.0),
    slowdown=st.floats(1.0, 3.0),
    ramp_s=st.floats(0.05, 3.0),
)
def test_retiming_is_monotone_and_rests_at_both_ends(plan_s, slowdown, ramp_s):
    clock = Retiming.make(plan_s, slowdown, ramp_s)
    t = np.linspace(0.0, clock.duration_s, 2001)
    sigma = clock.plan_time(t)
    assert sigma[0] == pytest.approx(0.0, abs=1e-12) and sigma[-1] == pytest.approx(plan_s, rel=1e-12)
    rate = np.diff(sigma) / np.diff(t)
    assert np.all(rate >= -1e-12) and np.all(rate <= 1.0 / slowdown + 1e-9)
    assert rate[0] < 0.05 / slowdown and rate[-1] < 0.05 / slowdown
    np.testing.assert_allclose(clock.flight_time(sigma[::50]), t[::50], atol=2e-3)


def test_bad_input_exits_2_naming_the_file(tmp_path):
    stderr = io.StringIO()
    missing = tmp_path / "missing.json"
    assert export(missing, "crazyswarm-csv", tmp_path / "f.csv", stderr=stderr) == 2
    assert str(missing) in stderr.getvalue() and len(stderr.getvalue().splitlines()) == 1
    stderr = io.StringIO()
    assert export(missing, "gcode", tmp_path / "f.csv", stderr=stderr) == 2
    assert "--format" in stderr.getvalue()
