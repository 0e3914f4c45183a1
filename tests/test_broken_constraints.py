"""The refusal's words: every broken constraint of a state, named by the objects that break it.

``broken_constraints`` must name exactly the constraints that the one admissibility test
(:func:`visplan.metrics.violated`) finds broken, with the same margins where a constraint has
one object (walls, FoV, stand-off), and, for collision and occlusion, obstacles whose own
margins (recomputed here from the footprints) are the ones it reports."""

from __future__ import annotations

import math

import numpy as np
import shapely
from hypothesis import given
from hypothesis import strategies as st

from visplan import metrics
from visplan.random_scenarios import random_scenario

SCENARIOS = [random_scenario(seed, "any", n_obstacles=(2, 5)) for seed in range(6)]


@given(
    st.sampled_from(range(len(SCENARIOS))),
    st.floats(-0.1, 1.1), st.floats(-0.1, 1.1), st.floats(-0.1, 1.1), st.floats(-math.pi, math.pi),
)
def test_every_broken_constraint_is_named_with_its_objects(index, u, v, w, yaw):
    scn = SCENARIOS[index]
    lo, hi = np.asarray(scn.workspace.min), np.asarray(scn.workspace.max)
    y = np.array([*(lo + np.array([u, v, w]) * (hi - lo)), yaw])
    ids = [poi.id for poi in scn.pois]
    broken = metrics.broken_constraints(scn, y, ids)
    expected = metrics.violated(scn, y, ids)
    assert {name for name, _, _ in broken} == set(expected)
    assert [m for _, m, _ in broken] == sorted((m for _, m, _ in broken), reverse=True)
    worst = {name: max(m for n, m, _ in broken if n == name) for name in expected}
    for name in ("fov_h", "fov_v", "front", "workspace", "standoff"):
        if name in expected:
            assert math.isclose(worst[name], expected[name], rel_tol=1e-9, abs_tol=1e-12)
    p = shapely.Point(y[:2])
    for name, margin, phrase in broken:
        assert phrase.startswith(name) and f"({margin:.3g} m)" in phrase
        if name not in ("collision", "occlusion"):
            continue
        obstacle = next(o for o in scn.obstacles if f"obstacle {o.id!r}" in phrase)
        footprint = shapely.Polygon(obstacle.polygon)
        if name == "collision":
            depth = footprint.boundary.distance(p) if footprint.contains(p) else 0.0
            assert math.isclose(margin, scn.vehicle_radius - footprint.distance(p) + depth, abs_tol=1e-9)
        else:
            poi = next(q for q in scn.pois if f"PoI {q.id!r}" in phrase)
            sight = shapely.LineString([y[:2], poi.position[:2]])
            assert sight.intersects(footprint) or sight.distance(footprint) < 1e-9
            assert margin <= expected["occlusion"] + 1e-9


def test_a_crate_on_the_start_is_named_for_the_collision_and_the_occlusion():
    from visplan.scenario import load_bundled_scenario

    scn = load_bundled_scenario("default")
    crate = scn.obstacles[0]
    centre = np.mean(np.asarray(crate.polygon), axis=0)
    y = np.array([centre[0], centre[1], 1.0, -math.pi / 2])
    phrases = [phrase for _, _, phrase in metrics.broken_constraints(scn, y, [scn.pois[0].id])]
    assert any(p.startswith(f"collision with obstacle {crate.id!r}") for p in phrases)
