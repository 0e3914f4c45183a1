"""The playground in headless chromium: one server and one browser for the whole module.

Each test drives the page the way a user does (mouse on a gizmo, typing into a control) and
checks both the server's state and the pixels. Tests run in file order and leave the scenario
as they found it, except that the fault test comes last.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from tests.browser.support import (
    BROWSER_TESTS,
    canvas_pixels,
    changed_fraction,
    checkbox,
    drag,
    element_pixels,
    free_port,
    open_page,
    open_session,
    project,
    scene_canvas,
    set_number,
    take_handle,
    wait_until,
)
from visplan_app.layers import error_label_text, node_of
from visplan_app.plan import ObjectRef, compute_plan
from visplan_app.server import start_playground, wait_for
from visplan_app.state import DeleteObject

pytestmark = BROWSER_TESTS


class SwitchableFault:
    """The real planner, or a forced fault while ``armed`` is set."""

    def __init__(self):
        self.armed = threading.Event()

    def __call__(self, doc: dict, version: int, previous=None, horizon_s=None):
        if self.armed.is_set():
            raise RuntimeError("forced fault for the test")
        return compute_plan(doc, version, previous, horizon_s=horizon_s)


@pytest.fixture(scope="module")
def fault() -> SwitchableFault:
    return SwitchableFault()


@pytest.fixture(scope="module")
def app(tmp_path_factory, fault):
    playground = start_playground(None, "127.0.0.1", free_port(), tmp_path_factory.mktemp("workdir"), compute=fault)
    assert wait_for(lambda: playground.default_room.state.published.plans_done >= 1, 120.0), playground.default_room.state.published.error
    yield playground
    playground.stop()


@pytest.fixture(scope="module")
def session(app, browser):
    """The first browser: its page, its console errors, its viser client."""
    errors: list[str] = []
    page, client = open_session(app, browser, errors)
    yield page, errors, client
    page.close()


def _settled(app) -> bool:
    return app.default_room.state.settled()


def _expand(page, folder: str) -> None:
    """Open a collapsed GUI folder by clicking its title (once)."""
    if not page.get_by_text(folder, exact=True).first.is_visible():
        return
    first_control = {"Camera and bounds": "Half FoV h [deg]", "Planner": "Gain k"}[folder]
    if not page.get_by_text(first_control, exact=True).first.is_visible():
        page.get_by_text(folder, exact=True).first.click()
        page.wait_for_timeout(400)


def test_page_loads_without_errors_and_draws_the_scene(session):
    page, errors, client = session
    pixels = canvas_pixels(page)
    assert errors == []
    non_white = np.mean(np.min(pixels, axis=-1) < 235)
    assert pixels.std() > 10.0 and non_white > 0.05, "the 3-D canvas is blank"
    for label in (
        "Time [s]",
        "Play",
        "Pause",
        "Onboard camera",
        "Vector field",
        "Occlusion-free regions",
        "Virtual obstacles",
        "Planned trajectory",
        "Baseline overlay",
        "Half FoV h [deg]",
        "Max yaw rate [deg/s]",
        "Gain k",
        "Baseline",
        "Load preset",
        "Save",
        "Download JSON",
        "Add obstacle",
        "Delete object",
    ):
        assert page.get_by_text(label, exact=True).count() >= 1, label
    assert page.get_by_role("button", name="Play", exact=True).is_visible()


def test_dragging_an_obstacle_gizmo_replans(app, session):
    page, errors, client = session
    scn = app.default_room.state.published.plan.scenario
    obstacle = scn.obstacles[0]
    take_handle(page, app, client, ObjectRef("obstacle", obstacle.id))
    gizmo = app.panels[client.client_id].scene.gizmos[ObjectRef("obstacle", obstacle.id)]
    origin = np.asarray(gizmo.position, dtype=float)
    # Pull the obstacle 0.3 m along the gizmo axis that points most directly away from the PoI:
    # its shadow shrinks, so the start and the goal stay admissible.
    away = origin[:2] - np.asarray(scn.pois[0].position[:2])
    axis = int(np.argmax(np.abs(away)))
    e_axis = np.eye(3)[axis]
    before_plan = app.default_room.state.published.plan
    before_pixels = canvas_pixels(page)
    box = scene_canvas(page).bounding_box()
    grab = project(client, origin + 0.45 * e_axis, box["width"], box["height"])
    drop = project(client, origin + (0.45 + 0.3 * np.sign(away[axis])) * e_axis, box["width"], box["height"])
    drag(page, (box["x"] + grab[0], box["y"] + grab[1]), (box["x"] + drop[0], box["y"] + drop[1]))
    assert wait_until(page, lambda: _settled(app) and app.default_room.state.published.plan is not before_plan, 60.0)
    moved = np.asarray(gizmo.position, dtype=float)
    assert (moved[axis] - origin[axis]) * np.sign(away[axis]) > 0.15, "the gizmo moved along its axis"
    assert abs(moved[1 - axis] - origin[1 - axis]) < 1e-6
    plan = app.default_room.state.published.plan
    assert app.default_room.state.published.error is None
    assert plan.scenario.obstacle(obstacle.id).polygon != obstacle.polygon
    n = min(len(plan.state), len(before_plan.state))
    assert len(plan.state) != len(before_plan.state) or not np.allclose(plan.state[:n], before_plan.state[:n])
    assert wait_until(page, lambda: changed_fraction(before_pixels, canvas_pixels(page)) > 0.002, 20.0)
    assert errors == []


def _camera_image(page):
    return page.get_by_text("Onboard camera", exact=True).locator("xpath=following::img[1]")


def test_moving_the_timeline_changes_the_camera_image(app, session):
    page, errors, client = session
    image = _camera_image(page)
    before = element_pixels(page, image)
    duration = app.default_room.state.published.plan.duration_s
    set_number(page, "Time [s]", round(0.6 * duration, 2))
    assert wait_until(page, lambda: app.panels[client.client_id].drawn_t_s not in (None, 0.0), 20.0)
    assert app.views.get(client.client_id).t_s == pytest.approx(round(0.6 * duration, 2), abs=0.05)
    assert wait_until(page, lambda: changed_fraction(before, element_pixels(page, image)) > 0.01, 20.0)


def test_an_invalid_edit_shows_its_message_and_keeps_the_plan(app, session):
    page, errors, client = session
    _expand(page, "Camera and bounds")
    good = app.default_room.state.published.plan
    original = round(float(np.degrees(good.scenario.camera.half_fov_h)), 1)
    # A 6 degree half FoV: no yaw keeps the PoI in view from the start and the goal.
    set_number(page, "Half FoV h [deg]", 6)
    assert wait_until(page, lambda: app.default_room.state.published.error is not None, 30.0)
    message = app.default_room.state.published.error
    target = app.default_room.state.published.error_target
    assert "fov_h" in message and target in (ObjectRef("start"), ObjectRef("goal"))
    assert app.default_room.state.published.plan is good
    shown = message.split(" (")[0]
    assert wait_until(page, lambda: page.get_by_text(shown).count() >= 1, 20.0), "the panel shows it"
    # Next to the object: a scene label under the gizmo of the object the message names, its
    # first words (the whole of it is in the status).
    label = app.panels[client.client_id].scene.error_label
    assert label is not None and label.name.startswith(node_of(target) + "/")
    assert label.text == error_label_text(message)
    set_number(page, "Half FoV h [deg]", original)
    assert wait_until(page, lambda: app.default_room.state.published.error is None and _settled(app), 60.0)
    assert wait_until(page, lambda: page.get_by_text(shown).count() == 0, 20.0)


def test_two_browsers_in_one_room_see_the_same_scene(app, browser, session):
    page, errors, client = session
    errors_2: list[str] = []
    page_2, client_2 = open_session(app, browser, errors_2, settle_ms=1500)
    try:
        before_2 = canvas_pixels(page_2)
        page.get_by_text("Objects", exact=True).first.click()
        page.get_by_role("button", name="Add obstacle", exact=True).click()
        assert wait_until(page, lambda: "obstacle1" in {o["id"] for o in app.default_room.state.document()["obstacles"]}, 20.0)
        assert wait_until(page_2, lambda: ObjectRef("obstacle", "obstacle1") in app.panels[client_2.client_id].scene.gizmos, 20.0)
        assert wait_until(page_2, lambda: changed_fraction(before_2, canvas_pixels(page_2)) > 0.002, 20.0)
        # Layer toggles are each browser's own.
        page_2.wait_for_timeout(1000)
        before_2 = canvas_pixels(page_2)
        checkbox(page_2, "Vector field").click()
        assert wait_until(page_2, lambda: not app.views.get(client_2.client_id).layers["field"], 20.0)
        assert app.views.get(client.client_id).layers["field"]
        assert wait_until(page_2, lambda: changed_fraction(before_2, canvas_pixels(page_2)) > 0.002, 20.0)
        assert errors_2 == []
    finally:
        app.default_room.state.record(DeleteObject(ObjectRef("obstacle", "obstacle1")))
        page_2.close()
    assert wait_until(page, lambda: _settled(app) and app.default_room.state.published.error is None, 60.0)
    assert wait_for(lambda: len(app.views.views) == 1, 20.0), "the second browser's view is dropped"


def test_a_forced_fault_in_a_replan_leaves_the_server_serving(app, browser, session, fault):
    page, errors, client = session
    _expand(page, "Planner")
    faults_before = app.default_room.state.published.faults
    fault.armed.set()
    try:
        set_number(page, "Gain k", 1.3)
        assert wait_until(page, lambda: app.default_room.state.published.faults > faults_before, 30.0)
        assert wait_until(page, lambda: page.get_by_text("re-plan failed", exact=False).count() >= 1, 20.0)
    finally:
        fault.armed.clear()
    assert app.pool.is_alive()
    set_number(page, "Gain k", 1.1)
    assert wait_until(page, lambda: app.default_room.state.published.error is None and _settled(app), 60.0)
    assert app.default_room.state.published.plan.scenario.planner.gain == pytest.approx(1.1)
    errors_2: list[str] = []
    page_2 = open_page(browser, f"http://127.0.0.1:{app.port}", errors_2)
    try:
        assert wait_until(page_2, lambda: page_2.get_by_text("Time [s]", exact=True).count() >= 1, 30.0)
    finally:
        page_2.close()
    assert errors == [] and errors_2 == []
