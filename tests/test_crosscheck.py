"""The synthetic camera cross-checked by OpenCV's AprilTag detector.

Wherever geometry says a watched tag is unoccluded, fully in view with a 5 px margin and
at least 20 px across both ways, the detector must find it in the rendered image; wherever geometry
says it is occluded or out of view, it must not. Checked on random poses around random
prisms (many hidden tags), and along CVF runs of the bundled and of random scenarios
sampled at the AI-deck's 8 frames a second (the planner keeps its tags in view).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st

import visplan
from tests.conftest import bundled_scenario_paths
from visplan.camera import AI_DECK_DISTORTION, lens_fold_radius
from visplan.crosscheck import crosscheck, crosscheck_states, sample_times
from visplan.geometry import sight_blocked
from visplan.random_scenarios import KINDS, random_scenario
from visplan.scenario import Obstacle, Poi, Scenario, Workspace

N_RANDOM_RUNS = 20


def random_poses(scn, n, rng):
    """Poses outside the obstacles, looking roughly at the first PoI (often past it)."""
    union = shapely.union_all([shapely.Polygon(o.polygon) for o in scn.obstacles]).buffer(0.06)
    lo = np.asarray(scn.workspace.min) + [0.1, 0.1, 0.3]
    hi = np.asarray(scn.workspace.max) - [0.1, 0.1, 0.3]
    poi = np.asarray(scn.pois[0].position)
    states = []
    while len(states) < n:
        p = rng.uniform(lo, hi)
        if union.contains(shapely.Point(p[:2])) or np.linalg.norm(poi[:2] - p[:2]) < 0.3:
            continue
        bearing = math.atan2(poi[1] - p[1], poi[0] - p[0])
        states.append([*p, bearing + rng.normal(0.0, 0.5)])
    return np.array(states)


def assert_agrees(result):
    assert result["disagreements"] == []
    assert result["visible_rate"] == 1.0 and result["hidden_rate"] == 1.0
    if result["visible"]:
        assert result["max_corner_error_px"] < 2.5


def pooled(results):
    keys = ("visible", "found_when_visible", "hidden", "found_when_hidden")
    return {k: sum(r[k] for r in results) for k in keys}


@pytest.mark.slow
@pytest.mark.parametrize(
    "options",
    [{}, {"distortion": AI_DECK_DISTORTION, "blur": 0.6, "noise": 2.0}],
    ids=["pinhole", "lens-blur-noise"],
)
def test_random_poses_around_random_prisms(options):
    results = []
    for seed in range(20):
        scn = random_scenario(seed)
        rng = np.random.default_rng(seed)
        states = random_poses(scn, 30, rng)
        result = crosscheck_states(scn, states, [[scn.pois[0].id]] * len(states), rng=rng, **options)
        assert_agrees(result)
        results.append(result)
    totals = pooled(results)
    assert totals["visible"] >= 30 and totals["hidden"] >= 150, totals


@pytest.mark.parametrize("path", bundled_scenario_paths(), ids=lambda p: p.stem)
def test_cvf_runs_of_bundled_scenarios(path):
    scn = visplan.load_scenario(path)
    traj = visplan.simulate(scn, planner="cvf")
    result = crosscheck(scn, traj, rate_hz=8.0)
    assert result["frames"] >= 8 * traj.t[-1] - 1
    assert_agrees(result)


@pytest.mark.slow
def test_cvf_runs_of_random_scenarios():
    results = []
    for seed in range(N_RANDOM_RUNS):
        scn = random_scenario(seed, KINDS[seed % len(KINDS)])
        traj = visplan.simulate(scn, planner="cvf")
        result = crosscheck(scn, traj, rate_hz=8.0)
        assert_agrees(result)
        results.append(result)
    assert pooled(results)["visible"] >= 10 * N_RANDOM_RUNS


def test_sample_times_pick_the_nearest_state_at_8_hz():
    t = np.arange(0.0, 2.001, 0.02)
    index = sample_times(t, 8.0)
    np.testing.assert_allclose(t[index], np.arange(0.0, 2.001, 0.125), atol=0.01 + 1e-9)


def test_lens_fold_radius_is_where_the_radial_map_turns():
    r_fold = lens_fold_radius(AI_DECK_DISTORTION)
    k1, k2, _, _, k3 = AI_DECK_DISTORTION
    r = np.linspace(0.0, 3.0, 30001)
    r_d = r * (1 + k1 * r**2 + k2 * r**4 + k3 * r**6)
    assert r_fold == pytest.approx(r[np.argmax(r_d)], abs=1e-3)
    assert lens_fold_radius((0.0,) * 5) == math.inf


def _scene(obstacles):
    return Scenario(
        workspace=Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5)),
        input_bounds=(0.5, 0.5, 0.2, 0.3),
        standoff=0.3,
        obstacles=tuple(obstacles),
        pois=(Poi("t", (3.0, 0.0, 1.0), 0, 0.16),),
        start=(-3.0, 0.0, 1.0, 0.0),
        goal=(3.0, 0.0, 1.0, 0.0),
    )


@given(st.lists(st.floats(-3.9, 3.9), min_size=6, max_size=6), st.floats(0.2, 2.4))
def test_sight_blocked_matches_dense_sampling(ends, height):
    """A prism blocks a segment iff some point of it is inside, below the top: checked
    against 4001 samples, and against the prisms grown by 5 mm for grazes between them."""
    box = shapely.box(-0.8, -0.3, 0.4, 0.9)
    ell = shapely.Polygon([(1.0, 1.0), (2.5, 1.0), (2.5, 1.4), (1.4, 1.4), (1.4, 2.5), (1.0, 2.5)])
    scn = _scene([
        Obstacle("box", tuple(box.exterior.coords[:-1]), height),
        Obstacle("ell", tuple(ell.exterior.coords[:-1])),
    ])
    a = np.array([ends[0], ends[1], 0.1 + abs(ends[2]) * 0.6])
    b = np.array([ends[3], ends[4], 0.1 + abs(ends[5]) * 0.6])
    points = a + np.linspace(0.0, 1.0, 4001)[:, None] * (b - a)

    def sampled(grow):
        in_box = shapely.contains_xy(box.buffer(grow), points[:, 0], points[:, 1])
        in_ell = shapely.contains_xy(ell.buffer(grow), points[:, 0], points[:, 1])
        return bool(((in_box & (points[:, 2] <= height + grow)) | in_ell).any())

    exact = bool(sight_blocked(scn, a, b[None])[0])
    assert sampled(0.0) <= exact <= sampled(0.005)
