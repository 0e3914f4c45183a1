"""The playground in the hand, in headless chromium with real mouse events: every kind of handle
dragged at the two narrowest supported window sizes moves its object and not the camera, the
whole workspace and the goal are in view and the whole onboard camera picture in the window, a plan of an edit never waits for a slow baseline,
Pause stops a playback at once, and the gvg overlay counts the input bound it breaks.

One server for the module; each test works in a room of its own, so that none depends on what
another left behind.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.browser.support import (
    BROWSER_TESTS,
    choose,
    click_latency_s,
    drag_handle,
    free_port,
    open_session,
    page_pixel,
    scene_canvas,
    wait_for_framed_view,
    wait_until,
)
from visplan_app.layers import GIZMO_PX
from visplan_app.panels import NO_BASELINE, PANEL_WIDTH_PX
from visplan_app.plan import ObjectRef
from visplan_app.server import start_playground, wait_for

pytestmark = BROWSER_TESTS

SIZES = [{"width": 1280, "height": 800}, {"width": 1024, "height": 768}]

HANDLED = [ObjectRef("start"), ObjectRef("goal"), ObjectRef("poi", "tag0"), ObjectRef("obstacle", "crate")]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    playground = start_playground(None, "127.0.0.1", free_port(), tmp_path_factory.mktemp("workdir"))
    assert wait_for(lambda: playground.default_room.state.published.plans_done >= 1, 120.0), playground.default_room.state.published.error
    yield playground
    playground.stop()


def _room(app, client):
    return app.panels[client.client_id].room


def _position(doc: dict, target: ObjectRef) -> np.ndarray:
    """Where the document puts an object (an obstacle by its outline's mean corner)."""
    if target.kind in ("start", "goal"):
        return np.asarray(doc[target.kind][:3], dtype=float)
    if target.kind == "poi":
        return np.asarray(next(p["position"] for p in doc["pois"] if p["id"] == target.key), dtype=float)
    outline = next(o["polygon"] for o in doc["obstacles"] if o["id"] == target.key)
    return np.append(np.mean(np.asarray(outline, dtype=float), axis=0), 0.0)


def _choose_baseline(page, planner: str) -> None:
    """Open the Compare folder and pick a baseline by mouse."""
    page.get_by_text("Compare", exact=True).first.click()
    choose(page, "Baseline", planner)


def _session(app, browser, size: dict, room: str):
    errors: list[str] = []
    page, client = open_session(app, browser, errors, query=f"?room={room}", viewport=size)
    assert wait_for(lambda: _room(app, client).state.settled(), 60.0)
    # Every test here aims the mouse through the camera the server framed the page to.
    assert wait_for_framed_view(page, app, client), "the page shows the view framed for it"
    return page, client, errors


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s['width']}x{s['height']}")
def test_the_workspace_the_goal_and_the_whole_camera_picture_are_in_sight(app, browser, size):
    page, client, errors = _session(app, browser, size, f"view{size['width']}")
    try:
        picture = page.get_by_text("Onboard camera", exact=True).locator("xpath=following::img[1]").bounding_box()
        assert picture is not None
        assert 0 <= picture["x"] and picture["x"] + picture["width"] <= size["width"], picture
        assert 0 <= picture["y"] and picture["y"] + picture["height"] <= size["height"], picture
        # Near its own size (the tag readable), not shrunk to a thumbnail.
        resolution = _room(app, client).state.document()["camera"]["resolution"]
        assert picture["width"] >= 0.95 * resolution[0] and picture["height"] >= 0.95 * resolution[1], picture
        box = scene_canvas(page).bounding_box()
        # The panel is docked beside the 3-D view, not over it.
        assert box["width"] <= size["width"] - PANEL_WIDTH_PX + 2
        doc = _room(app, client).state.document()
        lo, hi = (np.asarray(doc["workspace"][k], dtype=float) for k in ("min", "max"))
        points = [np.array([x, y, z]) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        points.append(np.asarray(doc["goal"][:3], dtype=float))
        for p in points:
            u, v = page_pixel(page, client, p)
            assert box["x"] <= u <= box["x"] + box["width"] and box["y"] <= v <= box["y"] + box["height"], p
        assert errors == []
    finally:
        page.close()


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s['width']}x{s['height']}")
def test_each_handle_dragged_by_mouse_moves_its_object_not_the_camera(app, browser, size):
    page, client, errors = _session(app, browser, size, f"hand{size['width']}")
    try:
        state = _room(app, client).state
        for target in HANDLED:
            before = _position(state.document(), target)
            camera_m = np.array(client.camera.position)
            drag_handle(page, app, client, target, grab_px=0.55 * GIZMO_PX)
            assert wait_until(page, lambda t=target, b=before: _position(state.document(), t)[0] > b[0] + 0.1, 10.0), target
            moved = _position(state.document(), target) - before
            assert abs(moved[1]) < 1e-6 and abs(moved[2]) < 1e-6, f"{target} moved along its x arrow only: {moved}"
            assert np.allclose(client.camera.position, camera_m), f"dragging {target} orbited the camera"
            assert wait_until(page, lambda: state.settled(), 60.0)
            assert state.published.plan.version == state.doc_version or state.published.error is not None
        assert errors == []
    finally:
        page.close()


def test_a_crate_dragged_while_occmpc_computes_is_planned_before_the_baseline_ends(app, browser):
    page, client, errors = _session(app, browser, SIZES[0], "mpc")
    state = _room(app, client).state
    try:
        _choose_baseline(page, "occmpc")
        assert wait_until(page, lambda: state.published.baseline_running is not None, 60.0)
        assert wait_until(page, lambda: page.get_by_text("computing baseline occmpc...").count() >= 1, 20.0)
        crate = ObjectRef("obstacle", "crate")
        before = _position(state.document(), crate)
        # A short pull (about 0.3 m here): the crate still hides no PoI from the start or the goal.
        drag_handle(page, app, client, crate, distance_px=15.0)
        assert wait_until(page, lambda: _position(state.document(), crate)[0] > before[0] + 0.05, 10.0)
        assert wait_until(
            page, lambda: state.published.plan.final and state.published.plan.version == state.doc_version, 30.0
        ), (
            f"the CVF plan of the released drag is published: plan {state.published.plan.version} "
            f"final {state.published.plan.final}, document {state.doc_version}, error {state.published.error}"
        )
        assert state.published.plan.baseline is None, "before occmpc is done with the new layout"
        assert errors == []
    finally:
        # The MPC is given up at once when the room no longer asks for it.
        choose(page, "Baseline", NO_BASELINE)
        assert wait_until(page, lambda: state.published.baseline_running is None, 30.0)
        page.close()


@pytest.mark.alone
def test_pause_during_playback_stops_within_half_a_second(app, browser):
    page, client, errors = _session(app, browser, SIZES[0], "play")
    try:
        page.get_by_role("button", name="Play", exact=True).click()
        assert wait_until(page, lambda: app.views.get(client.client_id).playing, 10.0)
        page.wait_for_timeout(1500)
        pause = page.get_by_role("button", name="Pause", exact=True)
        latency_s = click_latency_s(page, pause, lambda: not app.views.get(client.client_id).playing)
        print(f"\nPause stopped the playback {1e3 * latency_s:.0f} ms after the click")
        assert latency_s <= 0.5
        t_s = app.views.get(client.client_id).t_s
        page.wait_for_timeout(500)
        assert app.views.get(client.client_id).t_s == t_s, "and it stays stopped"
        assert errors == []
    finally:
        page.close()


def test_the_gvg_overlay_counts_its_input_bound_breaks(app, browser):
    page, client, errors = _session(app, browser, SIZES[0], "gvg")
    state = _room(app, client).state
    try:
        _choose_baseline(page, "gvg")
        assert wait_until(page, lambda: state.published.plan.baseline is not None, 120.0)
        run = state.published.plan.baseline
        assert run.worst["input"] > 0.0, "gvg breaks the yaw-rate bound on the default scenario"
        assert int(np.sum(run.violated)) > 0
        shown = f"Baseline gvg: {'reaches' if run.reached else 'misses'} the goal, {int(np.sum(run.violated))} of"
        assert wait_until(page, lambda: page.get_by_text(shown).count() >= 1, 20.0), "the status counts them"
        line = page.get_by_text(shown).first.inner_text()
        assert "input +" in line, line
        assert errors == []
    finally:
        page.close()
