"""Properties of the field itself: bounds, the scalar/batch agreement, the FoV window and band,
the barrier, and what the naive field does that the CVF does not."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import visplan
from tests.checker import check_trajectory
from tests.conftest import SCENARIO_DIR
from visplan.camera import fov_margins
from visplan.fields import horizontal, vertical
from visplan.random_scenarios import KINDS, random_scenario

states = st.tuples(
    st.floats(-4.0, 4.0), st.floats(-4.0, 4.0), st.floats(0.0, 2.5), st.floats(-math.pi, math.pi)
)


@pytest.fixture(scope="module")
def planners():
    return [visplan.Planner(random_scenario(seed, KINDS[seed % 3])) for seed in range(6)]


@settings(max_examples=200)
@given(st.integers(0, 5), states)
def test_the_input_is_always_within_its_bounds(planners, index, y):
    planner = planners[index]
    w = planner.velocity(y)
    assert all(abs(wi) <= bi * (1 + 1e-12) for wi, bi in zip(w, planner.bounds))


def test_scalar_and_batch_paths_agree(planners):
    rng = np.random.default_rng(3)
    for planner in planners:
        Y = np.column_stack(
            [rng.uniform(-4, 4, (4000, 2)), rng.uniform(0, 2.5, 4000), rng.uniform(-math.pi, math.pi, 4000)]
        )
        scalar = np.array([planner.velocity(y) for y in Y])
        assert np.allclose(planner.velocity_batch(Y), scalar, rtol=0, atol=1e-9)


def test_the_bound_keeps_the_direction(planners):
    """Scaling is uniform: an input at the bound is the unbounded field scaled down."""
    planner = planners[0]
    y = (planner.goal[0] - 3.0, planner.goal[1], planner.goal[2], planner.goal[3])
    w = np.array(planner.velocity(y))
    ratios = np.abs(w) / np.array(planner.bounds)
    assert ratios.max() == pytest.approx(1.0)


@settings(max_examples=200)
@given(states, st.floats(0.3, 1.4), st.floats(0.3, 1.2))
def test_xi_in_the_window_is_exactly_the_horizontal_fov(y, half_fov_h, half_fov_v):
    poi = (0.7, -0.4, 1.1)
    if math.hypot(y[0] - poi[0], y[1] - poi[1]) < 1e-3:
        return
    f_lo, f_hi, _, _ = horizontal.yaw_window(y[0], y[1], y[3], [poi[:2]], half_fov_h)
    xi = (y[3] - f_lo) / (f_hi - f_lo)
    fh, _, front = fov_margins(np.array(poi), np.array(y), half_fov_h, half_fov_v)
    if abs(xi - 0.5) * 2 < 1 - 1e-9:
        assert fh <= 1e-12 and front < 0
    elif abs(xi - 0.5) * 2 > 1 + 1e-9:
        assert fh > 0


@settings(max_examples=200)
@given(states, st.floats(0.3, 1.2))
def test_the_height_band_is_exactly_the_vertical_fov(y, half_fov_v):
    poi = (0.7, -0.4, 1.1)
    tan_v = math.tan(half_fov_v)
    z_lo, z_hi, _, _ = vertical.height_band(y[0], y[1], y[3], [poi], tan_v, -math.inf, math.inf)
    _, fv, _ = fov_margins(np.array(poi), np.array(y), 0.7, half_fov_v)
    if z_lo + 1e-9 < y[2] < z_hi - 1e-9:
        assert fv <= 1e-12
    elif y[2] > z_hi + 1e-9 or y[2] < z_lo - 1e-9:
        assert fv > 0


def test_band_gradients_match_finite_differences():
    poi = [(0.7, -0.4, 1.1), (-1.0, 2.0, 0.6)]
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, y, psi = rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi)
        z_lo, z_hi, g_lo, g_hi = vertical.height_band(x, y, psi, poi, 0.6, -9.0, 9.0)
        h = 1e-6
        for axis in range(3):
            dp = [x, y, psi]
            dp[axis] += h
            lo2, hi2, _, _ = vertical.height_band(*dp, poi, 0.6, -9.0, 9.0)
            assert (hi2 - z_hi) / h == pytest.approx(g_hi[axis], abs=1e-4)
            assert (lo2 - z_lo) / h == pytest.approx(g_lo[axis], abs=1e-4)


def test_barrier_of_eq_10():
    mu, chi = 0.05, 0.025
    assert horizontal.barrier(0.5, 0.0, mu, chi) == 0.0
    assert horizontal.barrier(mu, 0.0, mu, chi) == 0.0
    assert horizontal.barrier(chi + 1e-6, 0.0, mu, chi) > 1e6
    assert horizontal.barrier(chi / 2, 0.0, mu, chi) == 0.0  # the printed formula's second zero
    xs = np.linspace(chi + 1e-4, mu - 1e-4, 50)
    values = [horizontal.barrier(x, 0.0, mu, chi) for x in xs]
    assert all(a > b for a, b in zip(values, values[1:]))
    for x in xs:
        h = 1e-8
        numeric = (horizontal.barrier(x + h, 0.0, mu, chi) - horizontal.barrier(x - h, 0.0, mu, chi)) / (2 * h)
        assert horizontal.barrier_slope(x, 0.0, mu, chi) == pytest.approx(numeric, rel=1e-4)
    assert horizontal.repulsion_slope(0.03, mu, chi) < 0 < horizontal.repulsion_slope(0.97, mu, chi)


def test_xi_relaxes_monotonically_toward_its_goal_value():
    """With the direction-preserving bound the barrier is not needed along a run: xi moves
    toward xi_goal without overshoot."""
    scn = visplan.load_scenario(SCENARIO_DIR / "fig6_fov45.json")
    traj = visplan.simulate(scn)
    planner = visplan.Planner(scn)
    xi = np.array([planner.xi(y) for y in traj.state])
    error = xi - planner.xi_goal
    assert np.all(np.abs(error[1:]) <= np.abs(error[:-1]) + 1e-3)


@pytest.mark.parametrize("name, broken", [("fig6_fov45.json", "fov_h"), ("fig11_one_obstacle.json", "occlusion")])
def test_the_naive_field_breaks_what_the_cvf_keeps(name, broken):
    scn = visplan.load_scenario(SCENARIO_DIR / name)
    naive = visplan.simulate(scn, planner="naive")
    cvf = visplan.simulate(scn, planner="cvf")
    naive_check = check_trajectory(scn, naive.t, naive.state, naive.input, naive.active_pois, naive.dt)
    cvf_check = check_trajectory(scn, cvf.t, cvf.state, cvf.input, cvf.active_pois, cvf.dt)
    assert broken in naive_check.violations()
    assert cvf_check.ok and cvf.reached


def test_the_guard_shrinks_an_input_that_would_break_a_constraint():
    """Fed a field that drives straight at the goal (through the occluded region), the guard
    keeps every step admissible by halving the input, never the step."""
    scn = visplan.load_scenario(SCENARIO_DIR / "fig11_one_obstacle.json")
    planner = visplan.Planner(scn)
    guard = visplan.CvfController(planner, scn.planner.dt)
    y = np.asarray(scn.start, dtype=float)
    goal = np.asarray(scn.goal, dtype=float)
    states = [y]
    inputs = []
    for _ in range(800):
        push = goal - y
        push[3] = math.remainder(push[3], 2 * math.pi)
        push *= 1.0 / max(1.0, float(np.max(np.abs(push) / np.asarray(scn.input_bounds))))
        w = np.asarray(guard.guard(tuple(y), tuple(push)))
        assert np.all(np.abs(w) <= np.abs(push) + 1e-15)
        inputs.append(w)
        y = y + w * scn.planner.dt
        y[3] = math.remainder(y[3], 2 * math.pi)
        states.append(y)
    watched = [[p.id for p in scn.pois]] * len(states)
    t_s = np.arange(len(states)) * scn.planner.dt
    result = check_trajectory(scn, t_s, np.array(states), np.array(inputs), watched, scn.planner.dt)
    assert result.ok, result.violations()
    assert guard.guard_interventions > 0


_anything = st.one_of(
    st.none(),
    st.text(max_size=6),
    st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=2), st.none()), max_size=6),
    st.lists(st.floats(-4.0, 4.0), min_size=0, max_size=8).map(np.array),
    st.integers(1, 5).flatmap(lambda n: st.lists(st.floats(-4.0, 4.0), min_size=n * 4, max_size=n * 4).map(
        lambda v: np.array(v).reshape(n, 4) if n > 1 else np.array(v).reshape(4, 1))),
)


@settings(max_examples=300)
@given(st.integers(0, 5), _anything)
@example(0, [1.3407807929942597e154, 0.0, 0.0, 0.0])  # far outside: its squares overflowed
def test_a_bad_state_is_refused_with_the_one_error_naming_it(planners, index, y):
    """Whatever is passed, velocity returns four bounded finite numbers or raises PlanningError
    (a VisplanError) naming ``y``; nothing else escapes."""
    planner = planners[index]
    try:
        w = planner.velocity(y)
    except visplan.PlanningError as error:
        assert isinstance(error, visplan.VisplanError) and error.field == "y"
        return
    assert len(w) == 4 and all(math.isfinite(wi) and abs(wi) <= bi * (1 + 1e-12) for wi, bi in zip(w, planner.bounds))


def test_the_batch_path_refuses_other_shapes_and_names_the_first_bad_state(planners):
    planner = planners[0]
    for shape in [(4, 3), (2, 6), (3,), (2, 2, 4), (0,)]:
        with pytest.raises(visplan.PlanningError, match=r"shape \(N, 4\)") as caught:
            planner.velocity_batch(np.zeros(shape))
        assert caught.value.field == "Y"
    Y = np.tile([1.0, 1.0, 1.0, 0.0], (5, 1))
    Y[3, 3] = np.nan
    with pytest.raises(visplan.PlanningError, match="finite") as caught:
        planner.velocity_batch(Y)
    assert caught.value.field == "Y[3]"
    poi = planner.pois_xyz[0]
    with pytest.raises(visplan.PlanningError, match="bearing") as caught:
        planner.velocity_batch([[1.0, 1.0, 1.0, 0.0], [poi[0], poi[1], 0.5, 0.0]])
    assert caught.value.field == "Y[1]"
    assert planner.velocity_batch(np.array([1.0, 1.0, 1.0, 0.0])).shape == (1, 4)


def test_the_batch_path_works_in_chunks_with_the_same_values(planners):
    """Past a chunk's worth of states the batch path works chunk by chunk: its values are the
    scalar path's on either side of a chunk boundary."""
    from visplan.fields.cvf import BATCH_STATES

    planner = planners[1]
    rng = np.random.default_rng(5)
    n = BATCH_STATES + 7
    Y = np.column_stack([rng.uniform(-4, 4, (n, 2)), rng.uniform(0, 2.5, n), rng.uniform(-math.pi, math.pi, n)])
    W = planner.velocity_batch(Y)
    assert W.shape == (n, 4)
    edge = list(range(BATCH_STATES - 3, BATCH_STATES + 3))
    assert np.allclose(W[edge], [planner.velocity(Y[i]) for i in edge], rtol=0, atol=1e-9)
