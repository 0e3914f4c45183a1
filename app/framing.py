"""Framing a browser's 3-D view: the camera that shows a document's whole workspace, fitted to
the view the page reports, and when a page is framed again."""

from __future__ import annotations

import math

import numpy as np
import viser

from .browsers import Panel
from .panels import PANEL_WIDTH_PX


def workspace_box(doc: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """A document's workspace corners ``(min, max)`` (m), or ``None`` when they do not read."""
    ws = doc.get("workspace", {}) if isinstance(doc, dict) else {}
    try:
        lo, hi = np.asarray(ws["min"], dtype=float), np.asarray(ws["max"], dtype=float)
    except (KeyError, TypeError, ValueError):
        return None
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return None
    return lo, hi


#: Where the camera looks at a workspace from: above the corner in front, left of its centre.
_VIEW_DIRECTION = np.array([-0.35, -0.95, 0.9]) / np.linalg.norm([-0.35, -0.95, 0.9])


#: The 3-D view of the narrowest page supported (1024 x 768, less the docked panel): the
#: aspect a new page is framed for before it has said its own.
NARROWEST_VIEW_ASPECT = (1024 - PANEL_WIDTH_PX) / 768


#: The workspace fills at most this share of the view's width and height.
_FRAME_FILL = 0.9


def fit_view(
    lo: np.ndarray, hi: np.ndarray, fov_v_rad: float, aspect: float
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Camera position and look-at point (the floor's centre) from which the box ``lo``-``hi``
    fills at most :data:`_FRAME_FILL` of a view of vertical field of view ``fov_v_rad`` and
    ``aspect`` (width / height): the nearest such distance along :data:`_VIEW_DIRECTION`."""
    look_at = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    forward = -_VIEW_DIRECTION
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    tan_v = _FRAME_FILL * math.tan(0.5 * fov_v_rad)
    tan_h = tan_v * aspect

    def fits(distance_m: float) -> bool:
        rel = corners - (look_at + distance_m * _VIEW_DIRECTION)
        depth = rel @ forward
        return bool(np.all(depth > 0.0) and np.all(np.abs(rel @ right) <= tan_h * depth)
                    and np.all(np.abs(rel @ up) <= tan_v * depth))

    near_m, far_m = 0.0, 1.0
    while not fits(far_m):
        near_m, far_m = far_m, 2.0 * far_m
    for _ in range(40):
        middle_m = 0.5 * (near_m + far_m)
        near_m, far_m = (near_m, middle_m) if fits(middle_m) else (middle_m, far_m)
    position = look_at + far_m * _VIEW_DIRECTION
    return (float(position[0]), float(position[1]), float(position[2])), (float(look_at[0]), float(look_at[1]), float(look_at[2]))


def _frame(client: viser.ClientHandle, doc: dict) -> tuple[np.ndarray, float] | None:
    """Turn a browser's camera to its whole workspace, fitted to the view the page reports (it
    must have reported its camera once: viser asserts before): the camera position and aspect
    framed for, or ``None`` when the workspace does not read."""
    camera = client.camera
    aspect = camera.aspect if camera.image_height > 0 and camera.image_width > 0 else NARROWEST_VIEW_ASPECT
    framed = framing(doc, camera.fov, aspect)
    if framed is None:
        return None
    camera.up_direction = (0.0, 0.0, 1.0)
    camera.position, camera.look_at = framed
    return np.asarray(framed[0]), aspect


def frame_panel(panel: Panel, doc: dict) -> None:
    """Frame a browser's view (:func:`_frame`); the page has yet to show it."""
    panel.framed_view = _frame(panel.client, doc)
    panel.framing_shown = False


#: A view whose aspect changed by more than this share is framed again (a panel docking beside
#: it changes it by a third; a scroll bar, by a percent, is not worth moving the camera for).
RESHAPED = 0.05


def camera_reported(panel: Panel) -> None:
    """A page reported its camera: frame its workspace if that waited for the camera, or again
    when the view changed shape while the camera still stands where it was framed (a new page
    reports its full width before the panel docks beside the canvas, and a resized window
    deserves the same care); a camera the user has moved is left alone, and so is the camera of
    a page that has dragged a handle: a page slow to lay itself out (software WebGL on a busy
    machine) reports its docked shape seconds late, maybe while its first drag is under way, and
    the view would jump under the mouse."""
    with panel.lock:
        panel.camera_seen = True
        framed, doc = panel.framed_view, panel.drawn_doc
        if doc is None:
            return
        camera = panel.client.camera
        at_framing = framed is not None and bool(np.linalg.norm(np.asarray(camera.position) - framed[0]) < 1e-3)
        reshaped = framed is not None and abs(camera.aspect / framed[1] - 1.0) >= RESHAPED
        if framed is None or (reshaped and at_framing and not panel.handled and not panel.scene.dragging):
            frame_panel(panel, doc)
        else:
            panel.framing_shown = at_framing and not reshaped


def framing(
    doc: dict, fov_v_rad: float = math.radians(75.0), aspect: float = NARROWEST_VIEW_ASPECT
) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """Camera position and look-at point that show a document's whole workspace in a view of
    ``fov_v_rad`` and ``aspect`` (:func:`fit_view`), or ``None`` when its workspace does not read."""
    box = workspace_box(doc)
    return None if box is None else fit_view(box[0], box[1], fov_v_rad, aspect)
