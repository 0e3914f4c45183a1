"""*Check my layout* and the move to the nearest admissible pose: the margins recomputed apart
with ``visplan.metrics.violated``, no admissible pose nearer than the one offered, and the
playground's button that makes an inadmissible goal admissible again in one click; the floor
picture of why a pose is excluded, its regions recomputed apart with shapely and the metrics,
updated in place in a browser's scene and gone once the pose is admissible."""

from __future__ import annotations

import copy
import math
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest
import shapely
from shapely.geometry.base import BaseGeometry

from tests.app.test_app_hostile import connect
from tests.app.test_app_scene_feed import feed_of
from visplan.metrics import violated
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.exclusion import exclusion_nodes
from visplan_app.layers import BrowserScene
from visplan_app.layout import (
    ADMISSIBLE_RGB,
    BROKEN_RGB,
    MARK_RADIUS_M,
    NEAR_RGB,
    RING_STEP_M,
    SPARE_M,
    WEDGE_RGB,
    check_text,
    exclusion_picture,
    nearest_admissible,
    pose_checks,
)
from visplan_app.plan import ObjectRef, parse_document
from visplan_app.server import wait_for
from visplan_app.state import MoveObject, ReplaceDocument, obstacle_frames
from visplan_app.teaching import BAND_RGB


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


@pytest.mark.parametrize("dx_m", [0.9, pytest.param(1.1, marks=pytest.mark.slow)])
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
        # The floor shows why, with the line to the pose the button offers.
        assert {"/layers/layout/goal/region", "/layers/layout/goal/fix"} <= set(panel.scene.feed.names("/layers/layout/"))
        kept = app.default_room.state.published.plan
        assert kept is not None and kept.version <= before_plan.version + 1, "the last valid plan stays"
        fix = panel.fix
        app.edits.fix_pose(handle)
        assert wait_for(lambda: app.default_room.state.settled() and app.default_room.state.published.error is None, 60.0), app.default_room.state.published.error
        assert app.default_room.state.document()["goal"] == pytest.approx(list(fix.pose))
        assert wait_for(lambda: not panel.gui.fix_pose.visible and "broken" not in panel.gui.layout.content, 30.0)
        assert panel.scene.feed.names("/layers/layout/") == [], "nothing is drawn once the goal is admissible"
        assert copy.deepcopy(app.default_room.state.published.plan.scenario.goal) == pytest.approx(fix.pose)
    finally:
        raw.close()


def _crate_shadow(scn, poi_id: str) -> BaseGeometry:
    """The crate's shadow from a PoI, built apart: the crate is convex, so what it hides is the
    convex hull of its corners and of those corners pushed far away from the PoI, clipped to the
    workspace."""
    corners = np.asarray(scn.obstacle("crate").polygon, dtype=float)
    p_poi = np.asarray(scn.poi(poi_id).position[:2], dtype=float)
    away = (corners - p_poi) / np.linalg.norm(corners - p_poi, axis=1, keepdims=True)
    hull = shapely.MultiPoint(np.vstack([corners, corners + 100.0 * away])).convex_hull
    return hull.intersection(shapely.box(*scn.workspace.min[:2], *scn.workspace.max[:2]))


def _drawn_region(exclusion) -> BaseGeometry:
    """The floor region a picture fills: the union of its triangles."""
    corners = exclusion.fill_world[exclusion.fill_faces][:, :, :2]
    return shapely.union_all(shapely.polygons(corners))


def _lines_of(exclusion, rgb) -> np.ndarray:
    """A picture's segments drawn in one colour."""
    return exclusion.lines_world[np.all(exclusion.line_rgbs[:, 0] == np.asarray(rgb), axis=1)]


def _with_goal(goal) -> dict:
    doc = scenario_to_dict(load_bundled_scenario("default"))
    doc["goal"] = [float(v) for v in goal]
    return doc


def test_the_start_the_crate_hides_the_poi_from_is_drawn_inside_the_crates_shadow():
    scn = parse_document(_crate_pushed(-0.6))
    checks = pose_checks(scn)
    start = checks[0]
    assert not start.admissible and start.closest == "occlusion" and checks[1].admissible
    found = nearest_admissible(scn, start)
    assert found is not None
    picture = exclusion_picture(scn, checks, (start.target, found[0]))
    # The goal keeps half a metre to spare: only the start is drawn.
    assert [e.target for e in picture] == [ObjectRef("start")]
    why = picture[0]
    assert why.broken and why.constraint == "occlusion" and why.fill_rgb == BROKEN_RGB
    assert why.label == f"start: crate hides tag0 (by {start.margin:.2f} m)"
    region = _drawn_region(why)
    assert region.contains(shapely.Point(scn.start[:2])), "the refused start lies in the drawn region"
    shadow = _crate_shadow(scn, "tag0")
    assert region.symmetric_difference(shadow).area < 1e-6 * shadow.area, "the region is the crate's shadow"
    assert not region.contains(shapely.Point(scn.goal[:2]))
    assert np.all(why.fill_world[:, 2] > scn.workspace.min[2]), "on the floor, above it"
    # The pose is ringed in the same red, and a faint line runs to the pose the fix offers.
    ring = _lines_of(why, BROKEN_RGB)
    assert np.any(np.abs(np.linalg.norm(ring[:, 0, :2] - scn.start[:2], axis=1) - MARK_RADIUS_M) < 1e-9)
    assert why.fix_world[0, 0, :2] == pytest.approx(scn.start[:2])
    assert why.fix_world[0, 1, :2] == pytest.approx(found[0][:2])


@pytest.mark.parametrize("turn_rad", [1.3, math.pi])
def test_a_goal_turned_away_is_drawn_with_its_fov_wedge_and_the_bearing_outside_it(turn_rad):
    goal = load_bundled_scenario("default").goal
    scn = parse_document(_with_goal((*goal[:3], goal[3] + turn_rad)))
    checks = pose_checks(scn)
    assert not checks[1].admissible and checks[1].closest == "fov_h"
    (why,) = exclusion_picture(scn, checks)
    assert why.target == ObjectRef("goal") and "tag0 out of the FoV" in why.label
    assert why.fill_rgb == WEDGE_RGB, "the teaching layer's wedge colour"
    x, y, _, yaw = scn.goal
    poi = np.asarray(scn.poi("tag0").position, dtype=float)
    bearing = math.atan2(poi[1] - y, poi[0] - x)
    wedge = _drawn_region(why)
    half = scn.camera.half_fov_h
    for r_m in (0.3, 1.0, 2.5):
        assert not wedge.contains(shapely.Point(x + r_m * math.cos(bearing), y + r_m * math.sin(bearing))), r_m
        for heading in (yaw - 0.95 * half, yaw, yaw + 0.95 * half):
            assert wedge.contains(shapely.Point(x + r_m * math.cos(heading), y + r_m * math.sin(heading))), (r_m, heading)
    bearing_line = _lines_of(why, BROKEN_RGB)[0]
    assert bearing_line[:, :2] == pytest.approx(np.array([[x, y], poi[:2]]))
    # The green arc: headings that would see the PoI (recomputed with the metrics).
    arc = _lines_of(why, ADMISSIBLE_RGB).reshape(-1, 3)
    assert len(arc)
    for point in arc:
        heading = math.atan2(point[1] - y, point[0] - x)
        assert not violated(scn, (x, y, scn.goal[2], heading), ("tag0",)), heading


def test_a_goal_too_low_to_see_the_poi_is_drawn_with_the_height_band_at_it():
    scn = parse_document(_with_goal((0.0, 2.0, 0.1, math.pi / 2)))
    checks = pose_checks(scn)
    assert checks[1].closest == "fov_v" and not checks[1].admissible
    (why,) = exclusion_picture(scn, checks)
    band = _lines_of(why, BAND_RGB)
    upright = band[np.abs(band[:, 0, 2] - band[:, 1, 2]) > 1e-9]
    (z_lo, z_hi), = np.sort(upright[:, :, 2], axis=1)
    assert upright[0, :, :2] == pytest.approx(np.array([[0.0, 2.0], [0.0, 2.0]]))
    assert not z_lo <= 0.1 <= z_hi
    for z_m, seen in ((z_lo + 0.01, True), (z_hi - 0.01, True), (z_lo - 0.01, False)):
        assert bool(violated(scn, (0.0, 2.0, z_m, math.pi / 2), ("tag0",))) != seen, z_m


def test_a_goal_in_the_stand_off_disc_or_the_crate_is_drawn_with_the_disc_or_the_grown_crate():
    scn = parse_document(_with_goal((0.0, 2.8, 1.2, math.pi / 2)))
    (why,) = exclusion_picture(scn, pose_checks(scn))
    disc = _drawn_region(why)
    poi = shapely.Point(scn.poi("tag0").position[:2])
    assert why.constraint == "standoff" and disc.contains(shapely.Point(scn.goal[:2]))
    assert disc.area == pytest.approx(math.pi * scn.standoff**2, rel=0.01)
    assert shapely.hausdorff_distance(shapely.get_exterior_ring(disc), poi) == pytest.approx(scn.standoff)
    scn = parse_document(_with_goal((0.0, 0.6, 1.2, math.pi / 2)))
    (why,) = exclusion_picture(scn, pose_checks(scn))
    grown = _drawn_region(why)
    crate = shapely.Polygon(scn.obstacle("crate").polygon)
    assert why.constraint == "collision" and "hits crate" in why.label
    assert grown.contains(crate) and crate.buffer(scn.vehicle_radius + 1e-6).contains(grown)


def test_a_goal_nearly_at_a_wall_is_drawn_in_orange_with_that_wall():
    scn = parse_document(_with_goal((3.97, -3.0, 1.4, 1.9)))
    (why,) = exclusion_picture(scn, pose_checks(scn))
    assert not why.broken and why.constraint == "workspace" and why.label == "goal: 0.03 m from the wall x = 4 m"
    wall = _lines_of(why, NEAR_RGB)[0]
    assert wall[:, :2] == pytest.approx(np.array([[4.0, -4.0], [4.0, 4.0]]))
    assert len(why.fill_faces) == 0


def test_nothing_is_drawn_once_the_refused_pose_is_moved_where_the_fix_puts_it():
    assert exclusion_picture(load_bundled_scenario("default"), pose_checks(load_bundled_scenario("default"))) == ()
    doc = _crate_pushed(-0.6)
    scn = parse_document(doc)
    found = nearest_admissible(scn, pose_checks(scn)[0])
    assert found is not None
    doc["start"] = list(found[0])
    fixed = parse_document(doc)
    assert pose_checks(fixed)[0].admissible and exclusion_picture(fixed, pose_checks(fixed)) == ()


def _show(feed, nodes) -> Counter[str]:
    """Show a picture's nodes through a browser's feed, as the room's sync does: the messages it
    sent for them, by kind (``SceneFeed.counts``)."""
    before = Counter(feed.counts)
    BrowserScene.show_layer(SimpleNamespace(feed=feed, segment_shown=0), "layout", nodes)  # type: ignore[arg-type]
    return Counter(feed.counts) - before


def test_a_browsers_picture_is_updated_in_place_and_removed_once_nothing_is_excluded():
    feed, _ = feed_of()
    scn = parse_document(_crate_pushed(-0.6))
    checks = pose_checks(scn)
    found = nearest_admissible(scn, checks[0])
    assert found is not None
    nodes = exclusion_nodes(exclusion_picture(scn, checks, (checks[0].target, found[0])))
    base = "/layers/layout/start"
    names = {base, *(f"{base}/{part}" for part in ("region", "why", "fix", "label"))}
    assert {node.name for node in nodes} == names
    assert _show(feed, nodes)["create"] == len(names)
    # The crate pushed further: the same nodes, sent in place (the shadow and the lines moved,
    # the frame did not); the line to the fix (not looked for yet) removed.
    scn = parse_document(_crate_pushed(-0.8))
    sent = _show(feed, exclusion_nodes(exclusion_picture(scn, pose_checks(scn))))
    assert sent["create"] == 0 and sent["update"] >= 2 and sent["remove"] == 1 and sent["unchanged"] >= 1, sent
    assert set(feed.names("/layers/layout/")) == names - {f"{base}/fix"}
    # The start admissible again: every node of the picture removed.
    assert _show(feed, exclusion_nodes(()))["remove"] == len(names) - 1
    assert feed.names("/layers/layout/") == []
