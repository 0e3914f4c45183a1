"""*Load a flight* in headless chromium: a bag chosen in the page's own file input (viser's upload
button) is reviewed against the room, the flown path is drawn in the 3-D view and the folder
says what the review found.

The bag is the room's plan flown perfectly with a yaw kick over a known second (the flight of
tests/test_review.py), so the review must find the PoI lost there.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

pytest.importorskip("rosbags")

from tests.browser.support import (  # noqa: E402
    BROWSER_TESTS,
    canvas_pixels,
    free_port,
    open_session,
    project,
    scene_canvas,
    wait_for_framed_view,
    wait_until,
)
from tests.test_review import EPOCH_S, KICK_RAD, KICK_S, PLAN_START_S, RATE_HZ, level_quat, write_bag  # noqa: E402
from visplan.export import fit_trajectory  # noqa: E402
from visplan.scenario import load_bundled_scenario  # noqa: E402
from visplan_app.flight import flown_states, plan_trajectory  # noqa: E402
from visplan_app.server import start_playground, wait_for  # noqa: E402

pytestmark = BROWSER_TESTS


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    playground = start_playground(load_bundled_scenario("fig6_fov45"), "127.0.0.1", free_port(),
                                  tmp_path_factory.mktemp("workdir"))
    room = playground.default_room.state
    assert wait_for(lambda: room.settled() and room.published.plan is not None, 120.0), room.published.error
    yield playground
    playground.stop()


def flight_bag(plan, folder):
    """The room's plan flown, its yaw kicked over ``KICK_S``, as an MCAP file."""
    fit = fit_trajectory(plan_trajectory(plan))
    t_flight = np.arange(-PLAN_START_S, fit.poly.duration_s + 2.0, 1.0 / RATE_HZ)
    state = fit.poly.evaluate(np.clip(t_flight, 0.0, fit.poly.duration_s))
    state[(t_flight >= KICK_S[0]) & (t_flight < KICK_S[1]), 3] += KICK_RAD
    bag = write_bag(folder / "bag", EPOCH_S + PLAN_START_S + t_flight, state[:, :3], level_quat(state[:, 3]),
                    storage="mcap")
    return next(bag.glob("*.mcap"))


def cyan_pixels(patch: np.ndarray) -> int:
    """Pixels of a patch of the view in the flown path's cyan (:data:`visplan_app.flight.FLOWN_RGB`,
    blended with what lies under the line's edges), which neither the floor, nor the plan's blue,
    nor the field's arrows come near."""
    r, g, b = (patch[..., i].astype(int) for i in range(3))
    return int(np.sum((r < 150) & (g > 175) & (b > 195)))


def drawn_along(page, client, before: np.ndarray, after: np.ndarray, p_world: np.ndarray) -> float:
    """Share of the points ``p_world`` in view around which the 3-D view turned cyan."""
    box = scene_canvas(page).bounding_box()
    hits = seen = 0
    for p in p_world:
        u, v = (int(round(c)) for c in project(client, p, box["width"], box["height"]))
        if not (4 <= u < after.shape[1] - 4 and 4 <= v < after.shape[0] - 4):
            continue
        seen += 1
        was, now = before[v - 3:v + 4, u - 3:u + 4], after[v - 3:v + 4, u - 3:u + 4]
        hits += int(cyan_pixels(now) >= cyan_pixels(was) + 4)
    return hits / max(seen, 1)


def test_a_bag_loaded_through_the_upload_button_draws_the_flown_path(app, browser, tmp_path):
    errors: list[str] = []
    page, client = open_session(app, browser, errors)
    try:
        assert client is not None and wait_for_framed_view(page, app, client)
        flight = app.flights[client.client_id]
        mcap = flight_bag(app.default_room.state.published.plan, tmp_path)
        page.get_by_text("Flight", exact=True).first.click()
        assert wait_until(page, lambda: page.get_by_text("Load a flight", exact=True).first.is_visible(), 10.0)
        before = canvas_pixels(page)
        # viser's button opens a hidden file input; a user's choice of file lands there.
        page.locator(f"#file_upload_{flight.gui.upload._impl.uuid}").set_input_files(str(mcap))
        assert wait_until(page, lambda: flight.shown is not None, 60.0), flight.gui.status.content
        assert flight.path_node is not None and flight.path_node.name == "/flight/path"
        verdict = page.get_by_text(re.compile(r"\d+ visibility loss"))
        assert wait_until(page, lambda: verdict.first.is_visible(), 30.0), flight.gui.status.content
        assert page.get_by_text(re.compile(r"Flight flight\.mcap|Flight bag\.mcap")).first.is_visible()
        # The flown path shows in the 3-D view in its own colour, along the states checked in view.
        assert flight.shown is not None
        result = flight.shown.review
        # Away from the start's and the goal's drone models, which hide the path where it hovers.
        in_view = result.flown.state[flown_states(result) == 1, :3]
        scn = result.scenario
        clear = [np.linalg.norm(in_view - np.asarray(pose[:3]), axis=1) > 0.5 for pose in (scn.start, scn.goal)]
        along = in_view[clear[0] & clear[1]]
        along = along[:: max(1, len(along) // 20)]
        assert wait_until(page, lambda: drawn_along(page, client, before, canvas_pixels(page), along) >= 0.75, 30.0)
        assert not errors, errors
    finally:
        page.close()
