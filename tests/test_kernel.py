"""The C kernel against the Python field it mirrors (visplan/kernel.py, csrc/).

The reference is the Python field: every state here is one of a legal flight (bundled scenarios,
hard single-PoI layouts of ``tests/legal_cases.py``, two-PoI missions whose switch needs a pose
seeing both), moved off it at random, or placed where the field's branches meet (the yaw
barrier's thresholds and pole, the stand-off discs' rims, the modulation cell's corners).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import visplan
from tests.legal_cases import CATEGORIES, legal_case, legal_mission
from visplan import kernel, mission
from visplan.errors import VisplanError
from visplan.fields.cvf import CvfController, Planner, PlanningError, SceneGeometry
from visplan.scenario import bundled_scenarios, load_bundled_scenario
from visplan.simulate import Cancelled, stop_when

VELOCITY_TOL = 1e-9
STATE_TOL = 1e-7


@pytest.fixture(scope="module")
def module():
    with warnings.catch_warnings():
        warnings.simplefilter("error", kernel.KernelUnavailable)
        return kernel.extension("c")


def _scenarios():
    scenarios = [load_bundled_scenario(name) for name in bundled_scenarios()]
    for category in CATEGORIES:
        for seed in range(2):
            case = legal_case(seed, category)
            if case.connected:
                scenarios.append(case.scenario)
    for seed in range(3):
        mission = legal_mission(seed)
        if mission.switchable:
            scenarios.append(mission.scenario)
    return scenarios


@pytest.fixture(scope="module")
def flights():
    """``(scenario, scene, trajectory)`` flown by the Python reference, with every planner the
    flight built kept in its scene."""
    out = []
    for scn in _scenarios():
        scene = SceneGeometry(scn)
        try:
            traj = visplan.simulate(scn, scene=scene, kernel="python")
        except PlanningError:
            continue
        out.append((scn, scene, traj))
    return out


def _barrier_states(planner: Planner, Y: np.ndarray) -> list[tuple[float, ...]]:
    """States of ``Y`` turned so that the yaw sits on the barrier's thresholds and pole."""
    mu, chi = planner.mu, planner.chi
    out = []
    for y in Y:
        f_lo, f_hi, _, _ = planner.window(y[0], y[1], y[3])
        if not f_hi > f_lo:
            continue
        for xi in (chi, chi + 1e-9, chi - 1e-9, 0.5 * chi, mu, 1.0 - mu, 1.0 - chi, 1.0 - chi + 1e-9, 0.0, 1.0):
            out.append((y[0], y[1], y[2], f_lo + xi * (f_hi - f_lo)))
    return out


def _disc_states(planner: Planner, z: float, psi: float, rng) -> list[tuple[float, ...]]:
    out = []
    for cx, cy in planner.disc_centres_xy:
        for offset in (-1e-3, 0.0, 1e-9, 1e-3, 0.5 * planner.range_m):
            r = planner.disc_radius_m + offset
            for theta in rng.uniform(-math.pi, math.pi, 6):
                x, y = cx + r * math.cos(theta), cy + r * math.sin(theta)
                out.append((x, y, z, math.atan2(cy - y, cx - x) + rng.uniform(-0.3, 0.3)))
    return out


def _corner_states(planner: Planner, z: float, rng) -> list[tuple[float, ...]]:
    segments = planner.modulation_geometry.features.segments
    out = []
    for ax, ay in segments[:, :2][rng.permutation(len(segments))[:40]]:
        for dx, dy in ((0.0, 0.0), *rng.normal(0.0, 1e-6, (2, 2)), *rng.normal(0.0, 0.02, (2, 2))):
            x, y = ax + dx, ay + dy
            poi = planner.pois_xy[0]
            out.append((x, y, z, math.atan2(poi[1] - y, poi[0] - x)))
    return out


def _states_for(planner: Planner, traj, rng) -> np.ndarray:
    Y = traj.state
    moved = Y[rng.integers(0, len(Y), 150)] + rng.normal(0.0, 1.0, (150, 4)) * (0.3, 0.3, 0.2, 0.5)
    z, psi = float(Y[0, 2]), float(Y[0, 3])
    rows = [*map(tuple, Y[:: max(1, len(Y) // 150)]), *map(tuple, moved),
            *_barrier_states(planner, Y[rng.integers(0, len(Y), 12)]),
            *_disc_states(planner, z, psi, rng), *_corner_states(planner, z, rng)]
    keep = []
    for y in rows:
        try:
            keep.append(planner._state(y))
        except PlanningError:
            continue
    return np.array(keep, dtype=float)


@pytest.fixture(scope="module")
def cases(flights):
    """``(planner, states)`` for every planner the flights built."""
    rng = np.random.default_rng(7)
    out = []
    for _, scene, traj in flights:
        for planner in scene._planners.values():
            out.append((planner, _states_for(planner, traj, rng)))
    return out


def test_the_c_kernel_is_built_and_current(module):
    assert module is not None


def test_c_and_python_give_the_same_velocity_on_ten_thousand_states(module, cases):
    total = 0
    worst = 0.0
    for planner, Y in cases:
        c = planner.kernel(module)
        W_py = np.array([planner._velocity(*y) for y in Y])
        W_c = np.array([c.velocity(*y) for y in Y])
        assert np.array_equal(np.isnan(W_py), np.isnan(W_c))
        finite = np.isfinite(W_py)
        worst = max(worst, float(np.max(np.abs(W_py[finite] - W_c[finite]), initial=0.0)))
        # The batch runs the same step: the same numbers, bit for bit.
        assert np.array_equal(c.velocity_batch(Y), W_c, equal_nan=True)
        total += len(Y)
    assert total >= 10_000
    assert worst <= VELOCITY_TOL


def test_the_public_api_runs_on_the_c_kernel_and_agrees(module, flights):
    scn, _, traj = flights[0]
    planner = Planner(scn)
    reference = Planner(scn, kernel="python")
    Y = traj.state
    assert planner._c_kernel() is not None and reference._c_kernel() is None
    W = planner.velocity_batch(Y)
    assert np.max(np.abs(W - reference.velocity_batch(Y))) <= VELOCITY_TOL
    assert np.max(np.abs(np.array(planner.velocity(Y[3])) - W[3])) <= VELOCITY_TOL
    # Past the size that splits a batch over two threads: the same numbers.
    copies = 30_000 // len(Y) + 1
    assert np.array_equal(planner.velocity_batch(np.tile(Y, (copies, 1))), np.tile(W, (copies, 1)))


@pytest.mark.parametrize("guard_bound", [True, False])
def test_c_and_python_guards_keep_the_same_input(module, cases, guard_bound):
    """Inputs far beyond the field's (up to 8 times it, turned at random) make the guard halve
    them: both guards keep the same input and count the same intervention."""
    rng = np.random.default_rng(11)
    halved = 0
    for planner, Y in cases[::3]:
        c = planner.kernel(module)
        dt = float(planner.scn.planner.dt)
        for y in Y[rng.permutation(len(Y))[:60]]:
            w = np.array(planner._velocity(*y)) * rng.uniform(1.0, 8.0) + rng.normal(0.0, 0.3, 4)
            python = CvfController(planner, dt, guard_bound=guard_bound)
            expected = python.guard(tuple(y), tuple(w))
            got, interventions = c.guard(y, w, dt, guard_bound)
            assert np.allclose(got, expected, rtol=0.0, atol=1e-12), (planner.goal, tuple(y))
            assert interventions == python.guard_interventions
            halved += interventions
    assert halved > 50


def _assert_same_flight(a, b):
    assert len(a.state) == len(b.state)
    assert np.max(np.abs(a.state - b.state)) <= STATE_TOL
    assert a.active_pois == b.active_pois
    assert a.reached == b.reached
    assert a.metrics["guard_interventions"] == b.metrics["guard_interventions"]
    for name, value in a.metrics.items():
        if name not in ("update_time_us", "guard_interventions"):
            assert b.metrics[name] == pytest.approx(value, abs=1e-7), name


def test_whole_flights_agree(module, flights):
    switches = 0
    for scn, _, reference in flights:
        flown = visplan.simulate(scn, kernel="c")
        _assert_same_flight(reference, flown)
        switches += sum(1 for a, b in zip(flown.active_pois, flown.active_pois[1:]) if a != b)
    assert switches >= 3


@pytest.mark.parametrize("options", [{"guarded": False}, {"guard_bound": False}])
def test_flights_agree_without_the_guard_and_with_the_full_check(module, flights, options):
    for scn, _, _ in flights[::4]:
        _assert_same_flight(visplan.simulate(scn, kernel="python", **options), visplan.simulate(scn, kernel="c", **options))


def test_a_guard_that_acts_acts_the_same_in_c(module, monkeypatch):
    """Coarse steps (gain 1, dt 2.5 s: each step outruns the field; refused by the flight, flown
    here anyway) make the guard act on the hard layouts; both kernels fly the same flights with
    the same interventions."""
    monkeypatch.setattr(mission, "check_step", lambda scn: None)
    acted = 0
    for seed in range(4):
        case = legal_case(seed, "near")
        scn = replace(case.scenario, planner=replace(case.scenario.planner, gain=1.0, dt=2.5))
        reference = visplan.simulate(scn, kernel="python")
        acted += reference.metrics["guard_interventions"]
        _assert_same_flight(reference, visplan.simulate(scn, kernel="c"))
    assert acted > 0


def test_a_stop_check_cancels_a_c_flight():
    scn = load_bundled_scenario("default")
    calls = []

    def stop():
        calls.append(1)
        return len(calls) > 1

    with stop_when(stop), pytest.raises(Cancelled):
        visplan.simulate(scn, kernel="c")
    assert len(calls) == 2


def test_python_is_chosen_by_the_environment(monkeypatch):
    def no_flight(*args, **kwargs):
        raise AssertionError("the C kernel flew")

    monkeypatch.setattr(kernel, "fly", no_flight)
    monkeypatch.setenv(kernel.KERNEL_ENV, "python")
    assert visplan.simulate(load_bundled_scenario("fig6_fov45")).reached
    assert Planner(load_bundled_scenario("fig6_fov45"))._c_kernel() is None


def test_a_bad_choice_names_the_variable(monkeypatch):
    monkeypatch.setenv(kernel.KERNEL_ENV, "fortran")
    with pytest.raises(VisplanError, match="VISPLAN_KERNEL"):
        visplan.simulate(load_bundled_scenario("fig6_fov45"))
    with pytest.raises(VisplanError, match="kernel: expected one of c, python"):
        visplan.simulate(load_bundled_scenario("fig6_fov45"), kernel="fast")


def test_a_missing_extension_is_said_in_one_line_and_python_flies(monkeypatch):
    monkeypatch.setattr(kernel, "_extension", lambda: (None, "the C kernel is not built (test)"))
    with pytest.warns(kernel.KernelUnavailable, match="the C kernel is not built .*: the field runs in Python") as record:
        traj = visplan.simulate(load_bundled_scenario("fig6_fov45"))
    assert traj.reached
    assert all("\n" not in str(w.message) for w in record)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_corrupt_blob_is_refused_or_read_without_harm(module, data):
    """The vehicle receives a blob over the radio: whatever its bytes, opening it either fails
    with an error code or gives a planner whose step returns (no read outside the blob)."""
    planner = Planner(load_bundled_scenario("fig11_one_obstacle"))
    blob = kernel.planner_blob(planner, module).copy()
    ints = blob[: 4 * (len(blob) // 4)].view(np.int32)
    n_ints = int(ints[3])
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, n_ints - 1))
        value = data.draw(st.sampled_from([-1, 0, 1, 2**31 - 1, int(ints[i]) + 1, int(ints[i]) * 7]))
        ints[i] = (value + 2**31) % 2**32 - 2**31
    ffi, lib = module.ffi, module.lib
    view = ffi.new("vp_planner *")
    code = lib.vp_open(ffi.from_buffer(blob), len(blob), view)
    assert code in (0, -1)
    if code == 0:
        w = ffi.new("double[4]")
        lib.vp_velocity(view, ffi.new("double[4]", tuple(planner.goal)), w)


_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**1100), 2**1100), st.booleans(), st.none(),
    st.complex_numbers(), st.text(max_size=4), st.binary(max_size=4),
)
_ARGUMENTS = st.one_of(
    _VALUES, st.lists(_VALUES, max_size=6), st.tuples(_VALUES, _VALUES, _VALUES, _VALUES),
    st.dictionaries(st.integers(0, 3), _VALUES, max_size=4),
    st.lists(st.lists(_VALUES, min_size=4, max_size=4), max_size=3),
    st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(0, 3), st.floats(-4, 4)).map(list),
)


@pytest.fixture(scope="module")
def api_planners():
    scn = load_bundled_scenario("default")
    return {kernel_name: Planner(scn, kernel=kernel_name) for kernel_name in kernel.KERNELS}


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=_ARGUMENTS, which=st.sampled_from(kernel.KERNELS))
def test_the_field_takes_any_python_value_and_raises_only_its_own_error(api_planners, value, which):
    for call in (api_planners[which].velocity, api_planners[which].velocity_batch):
        try:
            out = np.asarray(call(value))
        except VisplanError:
            continue
        assert np.all(np.isfinite(out))


def test_a_planner_and_its_scene_cross_to_another_process(module):
    """The playground's planner processes send planners and scenes back: the copy opens the
    kernel again and computes the same field."""
    import pickle

    scn = load_bundled_scenario("default")
    scene = SceneGeometry(scn)
    traj = visplan.simulate(scn, scene=scene)
    planner = next(iter(scene._planners.values()))
    assert planner._c_kernel() is not None
    copy = pickle.loads(pickle.dumps(planner))
    assert np.array_equal(copy.velocity_batch(traj.state), planner.velocity_batch(traj.state))
    assert pickle.loads(pickle.dumps(scene)).kernel_cache is not None
