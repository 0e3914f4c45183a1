"""Driving the playground in Debian's chromium: launch flags, projection, pixels, GUI lookups.

Used by the browser tests and by ``benchmarks/browser_bench.py``. Never downloads a browser:
Playwright is pointed at ``/usr/bin/chromium`` (``apt-get install chromium``).
"""

from __future__ import annotations

import io
import math
import os
import socket
import time

import numpy as np
import pytest
from PIL import Image

from visplan_app.layers import GIZMO_PX
from visplan_app.panels import PANEL_WIDTH_PX, object_options

CHROMIUM = "/usr/bin/chromium"

#: The marks of every browser test module (``pytestmark = BROWSER_TESTS``).
BROWSER_TESTS = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Debian's chromium (apt-get install chromium)"),
]
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
VIEWPORT = {"width": 1280, "height": 860}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def launch(playwright):
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


def _is_error(message) -> bool:
    """A console error, except a failed load of an image's blob URL: viser's panel, mounted again
    while a page joins a busy room, revokes the blob of the image it replaces before the old
    element has loaded it; the new element shows the image."""
    return message.type == "error" and not str(message.location.get("url", "")).startswith("blob:")


def open_page(browser, url: str, errors: list[str], viewport: dict | None = None):
    """A page on ``url`` (``viewport``: its size, :data:`VIEWPORT` by default) that appends
    every console error and page error to ``errors``."""
    page = browser.new_page(viewport=viewport or VIEWPORT)
    page.on("console", lambda message: errors.append(message.text) if _is_error(message) else None)
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(url)
    return page


def wait_until(page, predicate, timeout_s: float = 30.0, poll_ms: int = 50) -> bool:
    """Poll ``predicate`` while Playwright pumps the page's events (no ``time.sleep``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        page.wait_for_timeout(poll_ms)
    return bool(predicate())


def _page_pixels(page, box) -> np.ndarray:
    # A clipped page screenshot: an element screenshot would first wait for the element to
    # hold still, which a canvas redrawing at a few frames per second may never do in time.
    clip = {key: box[key] for key in ("x", "y", "width", "height")}
    return np.asarray(Image.open(io.BytesIO(page.screenshot(clip=clip))).convert("RGB"))


def scene_canvas(page):
    """The 3-D canvas (three.js marks it with ``data-engine``; the page has other canvases)."""
    return page.locator("canvas[data-engine]").first


def canvas_pixels(page) -> np.ndarray:
    """The 3-D canvas (the GUI panel is docked beside it), as RGB (H, W, 3)."""
    return _page_pixels(page, scene_canvas(page).bounding_box())


def element_pixels(page, locator) -> np.ndarray:
    """An element's pixels (H, W, 3), as shown on the page (scrolled into view first)."""
    locator.scroll_into_view_if_needed()
    return _page_pixels(page, locator.bounding_box())


def changed_fraction(a: np.ndarray, b: np.ndarray, threshold: int = 24) -> float:
    """Share of pixels whose colour moved by more than ``threshold`` in some channel."""
    if a.shape != b.shape:
        return 1.0
    return float(np.mean(np.max(np.abs(a.astype(int) - b.astype(int)), axis=-1) > threshold))


def _matrix(wxyz) -> np.ndarray:
    w, x, y, z = (float(v) for v in wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def project(client, p_world, width_px: float, height_px: float) -> tuple[float, float]:
    """Pixel of a world point in a browser's view (viser cameras: OpenCV axes, vertical fov)."""
    camera = client.camera
    p_cam = _matrix(camera.wxyz).T @ (np.asarray(p_world, dtype=float) - np.asarray(camera.position))
    focal = 0.5 * height_px / math.tan(0.5 * camera.fov)
    return 0.5 * width_px + focal * p_cam[0] / p_cam[2], 0.5 * height_px + focal * p_cam[1] / p_cam[2]


def drag(page, start_px, end_px, steps: int = 12, step_ms: int = 60) -> float:
    """Press at ``start_px``, move in steps to ``end_px``, release (page coordinates); the
    ``time.time()`` just before the release (the clock of screencast frames)."""
    page.mouse.move(*start_px)
    page.mouse.down()
    for i in range(1, steps + 1):
        s = i / steps
        page.mouse.move(start_px[0] + s * (end_px[0] - start_px[0]), start_px[1] + s * (end_px[1] - start_px[1]))
        page.wait_for_timeout(step_ms)
    released_s = time.time()
    page.mouse.up()
    return released_s


def page_pixel(page, client, p_world) -> np.ndarray:
    """Page coordinates (px) of a world point in a browser's 3-D view."""
    box = scene_canvas(page).bounding_box()
    u, v = project(client, p_world, box["width"], box["height"])
    return np.array([box["x"] + u, box["y"] + v])


#: drei's PivotControls draws a gizmo's x arrow in this colour (``#ff2060``).
X_ARROW_RGB = (255, 32, 96)


def _x_arrow_pixels(page, app, client, target) -> int:
    """Pixels of the x arrow's colour along an object's +x arrow (a few spots, as a label drawn
    over part of it may hide the rest)."""
    count = 0
    for out_px in (0.3 * GIZMO_PX, 0.45 * GIZMO_PX, 0.6 * GIZMO_PX, 0.75 * GIZMO_PX):
        x, y = _handle_grab(page, app, client, target, out_px)
        clip = {"x": x - 4, "y": y - 4, "width": 9, "height": 9}
        patch = np.asarray(Image.open(io.BytesIO(page.screenshot(clip=clip))).convert("RGB")).astype(int)
        # Near that colour only: the field's counter-clockwise arrows, (210, 40, 40), lie within 60.
        count += int(np.sum(np.max(np.abs(patch - np.array(X_ARROW_RGB)), axis=-1) < 30))
    return count


def _handle_grab(page, app, client, target, grab_px: float) -> np.ndarray:
    """The page point ``grab_px`` out along an object's +x arrow from its handle's centre."""
    panel = app.panels[client.client_id]
    # Under the browser's lock: a redraw of its objects empties the gizmos before it fills them.
    with panel.lock:
        handle = np.asarray(panel.scene.gizmos[target].position, dtype=float)
    centre = page_pixel(page, client, handle)
    along = page_pixel(page, client, handle + (0.05, 0.0, 0.0)) - centre
    return centre + grab_px * along / np.linalg.norm(along)


def take_handle(page, app, client, target, timeout_s: float = 30.0) -> None:
    """Choose an object in the *Objects* folder by mouse (unless it is the chosen one) and wait
    until the page draws its x arrow: only the chosen object's handles have arrows, the others
    a grab target."""
    scene = app.panels[client.client_id].scene
    if scene.chosen == target:
        return
    before = _x_arrow_pixels(page, app, client, target)
    # The folder is left as it was found (a test may open it itself), the column scrolled back.
    opened = not page.get_by_text("Object", exact=True).first.is_visible()
    if opened:
        page.get_by_text("Objects", exact=True).first.click()
    choose(page, "Object", object_options(scene_doc(app, client))[target])
    if opened:
        page.get_by_text("Objects", exact=True).first.click()
    page.get_by_text("Camera view", exact=True).first.scroll_into_view_if_needed()
    assert wait_until(page, lambda: scene.chosen == target, timeout_s), f"{target} taken"
    assert wait_until(page, lambda: _x_arrow_pixels(page, app, client, target) > before, timeout_s), f"{target}'s x arrow drawn"


def scene_doc(app, client) -> dict:
    """The document a browser's room last published (what its scene is drawn from)."""
    return app.panels[client.client_id].room.state.published.doc


def drag_handle(page, app, client, target, distance_px: float = 60.0, grab_px: float = 44.0) -> float:
    """Take an object (:func:`take_handle`), press on its handle ``grab_px`` out along its +x
    arrow (a handle smaller than that cannot be taken there), pull ``distance_px`` along the
    arrow, release: :func:`drag`."""
    take_handle(page, app, client, target)
    grab = _handle_grab(page, app, client, target, grab_px)
    along = _handle_grab(page, app, client, target, grab_px + 1.0) - grab
    along /= np.linalg.norm(along)
    return drag(page, tuple(grab), tuple(grab + distance_px * along), step_ms=50)


_RECORD_POINTER_DOWN = r"""
() => {
  window.__visplanPressedAt = null;
  window.addEventListener("pointerdown", (e) => { window.__visplanPressedAt = (performance.timeOrigin + e.timeStamp) / 1000; },
                          { capture: true, once: true });
}
"""


def click_latency_s(page, locator, done, timeout_s: float = 10.0) -> float:
    """Click the middle of ``locator`` with the mouse and return the seconds from the page's
    pointer-down event (its own timestamp, taken when the browser got the click, so any wait
    behind a long frame is counted) until ``done()`` holds, polled from here every 5 ms."""
    box = locator.bounding_box()
    page.evaluate(_RECORD_POINTER_DOWN)
    page.mouse.click(box["x"] + 0.5 * box["width"], box["y"] + 0.5 * box["height"])
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        time.sleep(0.005)
    answered_s = time.time()
    if not done():
        raise TimeoutError(f"no answer within {timeout_s:g} s of the click")
    return answered_s - float(page.evaluate("window.__visplanPressedAt"))


def number_input(page, label: str):
    """The number box beside a labelled slider or number control."""
    row = page.get_by_text(label, exact=True).locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
    return row.locator("input.mantine-NumberInput-input").first


def checkbox(page, label: str):
    """The checkbox beside a label."""
    row = page.get_by_text(label, exact=True).locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
    return row.locator("input[type=checkbox]").first


def choose(page, label: str, option: str) -> None:
    """Pick ``option`` in the dropdown beside ``label``, by mouse."""
    row = page.get_by_text(label, exact=True).locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
    row.locator("input").first.click()
    page.get_by_role("option", name=option, exact=True).click()


def set_number(page, label: str, value: float) -> None:
    box = number_input(page, label)
    box.click()
    box.fill(f"{value:g}")
    box.press("Enter")


def client_of(app, known: set[int]):
    """The browser that connected last (not among ``known`` ids)."""
    clients = app.server.get_clients()
    new = [cid for cid in clients if cid not in known]
    return clients[new[-1]] if new else None


def view_drawn(app, client) -> bool:
    """The browser's own view (drone, camera, field, charts) has been drawn once."""
    panel = app.panels.get(client.client_id)
    return panel is not None and panel.view_plan is not None


def view_framed(page, app, client) -> bool:
    """The page shows the view the server framed for it, laid out as it stays: the panel docked
    beside the 3-D canvas, the canvas's shape reported, and the framed camera reported back."""
    panel = app.panels.get(client.client_id)
    box = scene_canvas(page).bounding_box()
    if panel is None or box is None or box["width"] > page.viewport_size["width"] - PANEL_WIDTH_PX + 2:
        return False
    camera = client.camera
    reported_aspect = camera.image_width / max(camera.image_height, 1)
    return panel.framing_shown and abs(reported_aspect * box["height"] / box["width"] - 1.0) < 0.01


def wait_for_framed_view(page, app, client, timeout_s: float = 60.0) -> bool:
    """Wait for :func:`view_framed`. A page slow to lay itself out (software WebGL on a busy
    machine) reports its docked shape seconds after it has drawn the scene, and is framed again
    then; a drag begun before would see the camera jump. The mouse hovers over the canvas's
    corner meanwhile: a page renders, and so reports where its camera went, only when something
    asks it for a frame."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if view_framed(page, app, client):
            return True
        box = scene_canvas(page).bounding_box()
        if box is not None:
            page.mouse.move(box["x"] + 4 + (time.monotonic() % 1.0), box["y"] + 4)
        page.wait_for_timeout(100)
    return view_framed(page, app, client)


def open_session(app, browser, errors: list[str], settle_ms: int = 2500, query: str = "", viewport: dict | None = None):
    """A new page on the playground (``query``: e.g. ``?room=a``; ``viewport`` as for
    :func:`open_page`), once its viser client has drawn its own view: ``(page, client)``;
    console errors land in ``errors``."""
    known = set(app.server.get_clients())
    page = open_page(browser, f"http://127.0.0.1:{app.port}/{query}", errors, viewport)
    assert wait_until(page, lambda: client_of(app, known) is not None, 30.0)
    client = client_of(app, known)
    assert wait_until(page, lambda: view_drawn(app, client), 60.0)
    page.wait_for_timeout(settle_ms)
    return page, client
