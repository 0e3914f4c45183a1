"""The first view of a page and "Reset view": the whole workspace inside the canvas the docked
panel leaves free, framed again when the panel docks but never under a drag, and error labels
short enough to stay on it."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.browsers import Panel
from visplan_app.framing import NARROWEST_VIEW_ASPECT, camera_reported, fit_view, framing
from visplan_app.layers import ERROR_LABEL_CHARS, error_label_text
from visplan_app.panels import PANEL_WIDTH_PX


def _pixels(position, look_at, points, fov_v_rad: float, width_px: float, height_px: float) -> np.ndarray:
    """Pinhole projection written out apart from ``fit_view`` (z up, looking at ``look_at``)."""
    forward = np.subtract(look_at, position)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rel = np.asarray(points) - position
    depth = rel @ forward
    assert np.all(depth > 0.0)
    focal_px = 0.5 * height_px / math.tan(0.5 * fov_v_rad)
    return np.stack([0.5 * width_px + focal_px * (rel @ right) / depth, 0.5 * height_px + focal_px * (rel @ down) / depth], axis=1)


def _corners(lo, hi) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


@pytest.mark.parametrize("window", [(1024, 768), (1280, 800), (1920, 1080)])
def test_the_default_workspace_fills_the_free_canvas_without_leaving_it(window):
    width_px, height_px = window[0] - PANEL_WIDTH_PX, window[1]
    lo, hi = np.array([-4.0, -4.0, 0.0]), np.array([4.0, 4.0, 2.5])
    fov = math.radians(75.0)
    position, look_at = fit_view(lo, hi, fov, width_px / height_px)
    uv = _pixels(np.asarray(position), look_at, _corners(lo, hi), fov, width_px, height_px)
    assert np.all(uv >= 0.0) and np.all(uv[:, 0] <= width_px) and np.all(uv[:, 1] <= height_px)
    # Not lost in the distance either: the box spans most of the view one way or the other
    # (less than the 0.9 fill, as the camera turns about the floor's centre, not the box's).
    spans = (np.ptp(uv[:, 0]) / width_px, np.ptp(uv[:, 1]) / height_px)
    assert max(spans) >= 0.7


@settings(max_examples=60, deadline=None)
@given(
    size=st.tuples(st.floats(0.5, 200.0), st.floats(0.5, 200.0), st.floats(0.2, 30.0)),
    aspect=st.floats(0.3, 3.0),
    fov_deg=st.floats(20.0, 110.0),
)
def test_any_workspace_is_framed_whole(size, aspect, fov_deg):
    lo = np.array([-0.3 * size[0], 1.0, 0.0])
    hi = lo + np.asarray(size)
    fov = math.radians(fov_deg)
    position, look_at = fit_view(lo, hi, fov, aspect)
    uv = _pixels(np.asarray(position), look_at, _corners(lo, hi), fov, 1000.0 * aspect, 1000.0)
    assert np.all(uv >= -1e-6) and np.all(uv[:, 0] <= 1000.0 * aspect + 1e-6) and np.all(uv[:, 1] <= 1000.0 + 1e-6)


def test_long_error_labels_are_cut_and_point_at_the_status():
    short = "collision with obstacle 'crate'"
    assert error_label_text(short) == f"⚠ {short}"
    long = "start: not admissible: collision with obstacle 'crate' (0.36 m); occlusion of PoI 'tag0'"
    label = error_label_text(long)
    assert label.endswith("(see status)") and len(label) <= ERROR_LABEL_CHARS + len("⚠  (see status)")
    assert long.startswith(label[2:].split("…")[0])


class _Camera:
    """What a page reports of its camera, and what the server sets on it (viser's ``CameraHandle``)."""

    def __init__(self, position, width_px: int, height_px: int):
        self.position, self.look_at, self.up_direction = np.asarray(position, dtype=float), np.zeros(3), None
        self.fov = math.radians(75.0)
        self.image_width, self.image_height = width_px, height_px

    @property
    def aspect(self) -> float:
        return self.image_width / self.image_height


def _report(panel: Panel, width_px: int, height_px: int, position=None) -> None:
    """The page reports its view's size and where its camera stands (where it was put, by default)."""
    camera = panel.client.camera
    camera.image_width, camera.image_height = width_px, height_px
    if position is not None:
        camera.position = np.asarray(position, dtype=float)
    camera_reported(panel)


def _docking_page(scene_dragging=()):
    doc = scenario_to_dict(load_bundled_scenario("default"))
    initial = framing(doc, math.radians(75.0), NARROWEST_VIEW_ASPECT)[0]
    panel = Panel(SimpleNamespace(camera=_Camera(initial, 1024, 768)), None, SimpleNamespace(dragging=set(scene_dragging)))  # type: ignore[arg-type]
    panel.drawn_doc = doc
    return panel, doc


def test_a_page_is_framed_for_its_docked_view_and_says_when_it_shows_that_view():
    panel, doc = _docking_page()
    _report(panel, 1024, 768)
    assert panel.framed_view is not None and panel.framed_view[1] == 1024 / 768 and not panel.framing_shown
    _report(panel, 1024, 768)
    assert panel.framing_shown, "the page reported the camera it was framed to"
    # The panel docks: framed again for the narrower view, which the page has yet to show.
    _report(panel, 664, 768)
    assert panel.framed_view[1] == 664 / 768 and not panel.framing_shown
    np.testing.assert_allclose(panel.client.camera.position, framing(doc, math.radians(75.0), 664 / 768)[0])
    # A report sent before the page took the new camera does not count as showing it.
    _report(panel, 664, 768, position=framing(doc, math.radians(75.0), 1024 / 768)[0])
    assert not panel.framing_shown
    _report(panel, 664, 768, position=panel.framed_view[0])
    assert panel.framing_shown


@pytest.mark.parametrize("how", ["dragging", "dragged"])
def test_a_page_that_drags_a_handle_is_not_framed_again_when_it_docks_late(how):
    """A page slow to lay itself out reports its docked shape seconds late, maybe during its
    first drag: the camera must not jump under the mouse."""
    panel, _doc = _docking_page(scene_dragging=("start",) if how == "dragging" else ())
    _report(panel, 1024, 768)
    framed = panel.framed_view
    panel.handled = how == "dragged"
    _report(panel, 664, 768)
    assert panel.framed_view is framed and not panel.framing_shown
    np.testing.assert_allclose(panel.client.camera.position, framed[0])
