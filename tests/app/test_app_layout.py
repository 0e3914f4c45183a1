"""*Check my layout* and the move to the nearest admissible pose: the margins recomputed apart
with ``visplan.metrics.violated``, no admissible pose nearer than the one offered, and the
playground's button that makes an inadmissible goal admissible again in one click."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from tests.app.test_app_hostile import connect
from tests.browser.support import free_port
from visplan.metrics import violated
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.layout import RING_STEP_M, SPARE_M, check_text, nearest_admissible, pose_checks
from visplan_app.plan import ObjectRef, parse_document
from visplan_app.server import Playground, wait_for
from visplan_app.state import MoveObject, ReplaceDocument, obstacle_frames


def _crate_pushed(dx_m: float) -> dict:
    """The default scenario with its crate pushed ``dx_m`` along x (0.9 m hides the PoI from the goal)."""
    doc = scenario_to_dict(load_bundled_scenario("default"))
    crate = next(o for o in doc["obstacles"] if o["id"] == "crate")
    crate["polygon"] = [[x + dx_m, y] for x, y in crate["polygon"]]
    return doc


def test_every_pose_of_the_default_scenario_has_its_closest_constraint_to_spare():
    scn = load_bundled_scenario("default")
    checks = pose_checks(scn)
    assert [c.title for c in checks] == ["start", "goal"]
    for check in checks:
        assert check.admissible and not violated(scn, check.state, check.pois)
        assert check.margin == pytest.approx(max(m for m in _margins(scn, check) if math.isfinite(m)))
    text = check_text(checks)
    assert text.startswith("Check my layout: start: ") and "goal: " in text and "to spare" in text


def _at(check, state):
    """The same pose check at another state."""
    return type(check)(check.title, check.target, tuple(state), check.pois, check.closest, check.margin)


def _margins(scn, check):
    from visplan.metrics import state_margins

    return [v for name, v in state_margins(scn, check.state, check.pois).items() if name != "input"]


@pytest.mark.parametrize("dx_m", [0.9, 1.1])
def test_the_nearest_admissible_pose_is_admissible_and_nothing_nearer_is(dx_m):
    scn = parse_document(_crate_pushed(dx_m))
    broken = [c for c in pose_checks(scn) if not c.admissible]
    assert [c.target for c in broken] == [ObjectRef("goal")], "the pushed crate hides the PoI from the goal"
    assert violated(scn, broken[0].state, broken[0].pois)
    assert f"goal: {broken[0].closest} broken by" in check_text(pose_checks(scn))
    found = nearest_admissible(scn, broken[0])
    assert found is not None
    pose, distance_m = found
    assert not violated(scn, pose, broken[0].pois), "recomputed apart"
    assert max(_margins(scn, _at(broken[0], pose))) <= -SPARE_M
    assert pose[2] == broken[0].state[2]
    assert math.hypot(pose[0] - broken[0].state[0], pose[1] - broken[0].state[1]) == pytest.approx(distance_m)
    # Nothing with that much to spare nearer by more than a ring's spacing, at the pose's yaw or
    # facing the PoIs.
    x, y, z, yaw = broken[0].state
    poi = np.asarray(scn.poi(broken[0].pois[0]).position, dtype=float)
    for radius_m in np.arange(0.01, distance_m - RING_STEP_M, 0.01):
        for angle in np.linspace(0.0, 2.0 * math.pi, 180, endpoint=False):
            px, py = x + radius_m * math.cos(angle), y + radius_m * math.sin(angle)
            for heading in (yaw, math.atan2(poi[1] - py, poi[0] - px)):
                assert max(_margins(scn, _at(broken[0], (px, py, z, heading)))) > -SPARE_M, (px, py, heading)


@pytest.fixture
def app(tmp_path):
    playground = Playground(scenario_to_dict(load_bundled_scenario("default")), tmp_path, port=free_port())
    assert wait_for(lambda: playground.default_room.state.settled(), 120.0)
    yield playground
    playground.stop()


def test_one_click_moves_an_inadmissible_goal_to_the_offered_pose_and_the_plan_follows(app):
    raw, handle = connect(app)
    try:
        panel = app.panels[handle.client_id]
        assert wait_for(lambda: "Check my layout: start: " in panel.gui.layout.content, 30.0)
        assert not panel.gui.fix_pose.visible
        before_plan = app.default_room.state.published.plan
        app.default_room.state.record(ReplaceDocument(_crate_pushed(0.0), "start"))
        doc = app.default_room.state.document()
        ox, oy = obstacle_frames(doc)["crate"].origin_xy
        app.default_room.state.record(MoveObject(ObjectRef("obstacle", "crate"), (ox + 0.9, oy, 0.0), 0.0, final=True))
        assert wait_for(lambda: app.default_room.state.settled() and app.default_room.state.published.error is not None, 60.0), app.default_room.state.document()["obstacles"]
        assert wait_for(lambda: panel.fix is not None and panel.gui.fix_pose.visible, 30.0)
        assert "goal" in panel.gui.fix_pose.label and " m away)" in panel.gui.fix_pose.label
        assert "broken by" in panel.gui.layout.content
        kept = app.default_room.state.published.plan
        assert kept is not None and kept.version <= before_plan.version + 1, "the last valid plan stays"
        fix = panel.fix
        app.edits.fix_pose(handle)
        assert wait_for(lambda: app.default_room.state.settled() and app.default_room.state.published.error is None, 60.0), app.default_room.state.published.error
        assert app.default_room.state.document()["goal"] == pytest.approx(list(fix.pose))
        assert wait_for(lambda: not panel.gui.fix_pose.visible and "broken" not in panel.gui.layout.content, 30.0)
        assert copy.deepcopy(app.default_room.state.published.plan.scenario.goal) == pytest.approx(fix.pose)
    finally:
        raw.close()
