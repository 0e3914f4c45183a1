"""The first view of a page and "Reset view": the whole workspace inside the canvas the docked
panel leaves free, and error labels short enough to stay on it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visplan_app.layers import ERROR_LABEL_CHARS, error_label_text
from visplan_app.panels import PANEL_WIDTH_PX
from visplan_app.server import fit_view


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
