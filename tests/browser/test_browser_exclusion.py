"""Why a pose is excluded, in headless chromium: the crate of the default scenario pushed so that
it hides the PoI from the start, the floor around the start turns the picture's red (the crate's
shadow, the start inside it), and after one click on the fix it is gone."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

from tests.browser.support import (
    BROWSER_TESTS,
    canvas_pixels,
    checkbox,
    free_port,
    open_session,
    page_pixel,
    scene_canvas,
    wait_for_framed_view,
    wait_until,
)
from visplan_app.layout import BROKEN_RGB
from visplan_app.plan import ObjectRef
from visplan_app.server import start_playground, wait_for
from visplan_app.state import MoveObject, obstacle_frames

pytestmark = BROWSER_TESTS

#: Half the side of the square of the page looked at around the start's floor point (px).
WINDOW_PX = 100


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    playground = start_playground(None, "127.0.0.1", free_port(), tmp_path_factory.mktemp("workdir"))
    assert wait_for(lambda: playground.default_room.state.published.plans_done >= 1, 120.0), (
        playground.default_room.state.published.error
    )
    yield playground
    playground.stop()


def _red_share(page, client, p_world) -> float:
    """The share of the pixels around a floor point that show the picture's red, at its opacity
    over the floor: red above green by far, green and blue alike (the FoV wedge's yellow, the
    orange outline and the goal's red-brown are not)."""
    box = scene_canvas(page).bounding_box()
    u, v = (page_pixel(page, client, p_world) - (box["x"], box["y"])).astype(int)
    pixels = canvas_pixels(page)[max(v - WINDOW_PX, 0): v + WINDOW_PX, max(u - WINDOW_PX, 0): u + WINDOW_PX].astype(int)
    r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    return float(np.mean((r - g > 35) & (np.abs(g - b) < 25)))


def test_a_start_the_crate_hides_is_drawn_in_the_crates_shadow_until_the_fix_moves_it(app, browser, tmp_path):
    assert BROKEN_RGB[0] - BROKEN_RGB[1] > 100 and BROKEN_RGB[1] == BROKEN_RGB[2], "the red the test looks for"
    errors: list[str] = []
    page, client = open_session(app, browser, errors, query="?room=exclusion")
    try:
        assert client is not None
        panel = app.panels[client.client_id]
        state = panel.room.state
        assert wait_for(lambda: state.settled(), 60.0)
        assert wait_for_framed_view(page, app, client), "the page shows the view framed for it"
        # The field's counter-clockwise arrows are red as well: hidden, only the picture is red.
        checkbox(page, "Vector field").click()
        assert wait_until(page, lambda: not panel.scene.layer_frames["field"].visible, 20.0)
        p_start = (*state.document()["start"][:2], 0.0)
        page.wait_for_timeout(1000)
        before = _red_share(page, client, p_start)
        ox, oy = obstacle_frames(state.document())["crate"].origin_xy
        state.record(MoveObject(ObjectRef("obstacle", "crate"), (ox - 0.6, oy, 0.0), 0.0, final=True))
        assert wait_for(lambda: state.settled() and state.published.error is not None, 60.0), state.published.error
        assert wait_until(page, lambda: "/layers/layout/start/region" in panel.scene.feed.names("/layers/layout/"), 30.0)
        assert wait_until(page, lambda: _red_share(page, client, p_start) > before + 0.15, 30.0), (
            before, _red_share(page, client, p_start))
        button = page.get_by_role("button", name=re.compile(r"Move start to the nearest admissible pose"))
        assert wait_until(page, lambda: button.is_visible(), 30.0), "the fix is offered once the refusal settles"
        fix = panel.fix
        assert fix is not None and "/layers/layout/start/fix" in panel.scene.feed.names("/layers/layout/")
        # The picture with the faint line to the pose the button offers.
        page.wait_for_timeout(500)
        shot = tmp_path / "exclusion.png"
        page.screenshot(path=str(shot))
        assert Image.open(shot).size == (page.viewport_size["width"], page.viewport_size["height"])
        button.click()
        assert wait_for(lambda: state.settled() and state.published.error is None, 60.0), state.published.error
        assert state.document()["start"] == pytest.approx(list(fix.pose))
        assert wait_until(page, lambda: panel.scene.feed.names("/layers/layout/") == [], 30.0)
        assert wait_until(page, lambda: _red_share(page, client, p_start) < before + 0.03, 30.0), (
            before, _red_share(page, client, p_start))
        assert errors == []
    finally:
        page.close()
