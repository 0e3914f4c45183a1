"""The teaching views agree with the core: window bands, FoV wedge, height band, the why line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visplan.camera import fov_margins
from visplan.fields.vertical import height_band
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.plan import compute_plan
from visplan_app.teaching import (
    WINDOW_BARRIER_RGB,
    WINDOW_FREE_RGB,
    WINDOW_POLE_RGB,
    teaching_view,
    why_line,
    window_bands,
)


@pytest.fixture(scope="module")
def plan():
    return compute_plan(scenario_to_dict(load_bundled_scenario("default")), 1)


def test_window_bands_tile_the_window_by_what_the_barrier_does():
    bands = window_bands(-0.4, 0.6, mu=0.1, chi=0.02)
    assert bands[0][0] == pytest.approx(-0.4) and bands[-1][1] == pytest.approx(0.6)
    for (_, end, _), (start, _, _) in zip(bands, bands[1:]):
        assert end == pytest.approx(start)
    assert [rgb for *_, rgb in bands] == [
        WINDOW_POLE_RGB, WINDOW_BARRIER_RGB, WINDOW_FREE_RGB, WINDOW_BARRIER_RGB, WINDOW_POLE_RGB
    ]
    assert bands[2][0] == pytest.approx(-0.4 + 0.1) and bands[1][0] == pytest.approx(-0.4 + 0.02)
    assert window_bands(0.3, 0.3, 0.1, 0.02) == []


def test_teaching_view_matches_the_planner_at_every_sampled_step(plan):
    scn = plan.scenario
    for k in np.linspace(0, len(plan.t_s) - 1, 7).astype(int):
        y = plan.state[k]
        view = teaching_view(plan, int(k))
        # The wedge spans the horizontal FoV around the heading, from the drone's floor point.
        rim = view.wedge[1:, :2] - y[:2]
        bearings = np.arctan2(rim[:, 1], rim[:, 0])
        spread = np.abs(np.angle(np.exp(1j * (bearings - y[3]))))
        assert np.max(spread) == pytest.approx(scn.camera.half_fov_h, abs=1e-9)
        assert np.allclose(view.wedge[0, :2], y[:2])
        # The arc covers the planner's yaw window, which holds the drone's yaw.
        planner = plan.planners[plan.segment_at(int(k))]
        f_lo, f_hi, _, _ = planner.window(y[0], y[1], y[3])
        assert f_lo <= y[3] <= f_hi
        arc_xy = view.arc[:-1].reshape(-1, 3)[:, :2] - y[:2]
        arc_yaws = np.arctan2(arc_xy[:, 1], arc_xy[:, 0])
        lo = y[3] + np.angle(np.exp(1j * (arc_yaws - y[3])))
        assert np.min(lo) == pytest.approx(f_lo, abs=1e-6) and np.max(lo) == pytest.approx(f_hi, abs=1e-6)
        # The vertical band is the core's band at this state, and holds the drone's height.
        z_lo, z_hi, _, _ = height_band(y[0], y[1], y[3], planner.pois_xyz, planner.tan_v, scn.workspace.min[2], scn.workspace.max[2])
        assert view.band[0, 0, 2] == pytest.approx(z_lo) and view.band[0, 1, 2] == pytest.approx(z_hi)
        assert z_lo <= y[2] <= z_hi


def test_the_why_line_names_the_constraint_with_least_to_spare(plan):
    scn = plan.scenario
    k = len(plan.t_s) // 3
    y = plan.state[k]
    spares = {}
    for poi_id in plan.active[k]:
        values = fov_margins(np.asarray(scn.poi(poi_id).position), y, scn.camera.half_fov_h, scn.camera.half_fov_v)
        for name, value in zip(("horizontal field of view", "vertical field of view", "PoI in front of the camera"), values):
            spares[f"{name} of {poi_id}"] = -float(value)
    names = {"occlusion": "line of sight past the obstacles", "collision": "obstacle clearance", "workspace": "workspace walls", "standoff": "stand-off distance"}
    for key, name in names.items():
        value = float(plan.margins[key][k])
        if math.isfinite(value):
            spares[name] = -value
    closest = min(spares, key=spares.get)
    line = why_line(plan, k)
    assert f"closest to active is the {closest}," in line
    assert f"{spares[closest]:.3f} m to spare" in line
