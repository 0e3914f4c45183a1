"""Drag latency, the load of many browsers, and update to changed pixels in headless chromium.

    python benchmarks/browser_bench.py [--updates 12] [--load-seconds 60] [--screenshots docs/screenshots]

First the drag-to-preview and release-to-final latencies of ``visplan_app.bench`` (server
side). Then the load: raw websocket clients (``tests.browser.rawclient``, in a process of their
own) dragging their room's crate at 10 Hz, for rooms x clients of 1 x 1, 2 x 2 and 6 x 4; the
figure is the p95 from a drag event's arrival to the plan drawn for it, over every room, with
the single client's as the reference (goal: 6 x 4 within 2x of it).

Starts the playground on the default scenario, opens it in Debian's chromium (Playwright with
``executable_path``; never a downloaded browser) and, for each sample, moves an obstacle on
the server (as a drag event would) and polls the 3-D canvas until its pixels change; then the
same for a change that needs no re-plan (layers toggled for that browser), which isolates the
way from the server to the pixels. Prints medians and p95 in ms and, for reference, how long
one canvas screenshot takes (the polling step, so the resolution of the figures). With ``--screenshots`` it also writes PNGs of
the playground.
"""

from __future__ import annotations

import argparse
import base64
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.app.test_app_load import run_load  # noqa: E402 - the repository root must be on the path first
from tests.browser.support import (  # noqa: E402
    canvas_pixels,
    changed_fraction,
    click_latency_s,
    client_of,
    drag_handle,
    free_port,
    launch,
    open_page,
    open_session,
    scene_canvas,
    view_drawn,
    wait_for_framed_view,
    wait_until,
)
from visplan.scenario import bundled_scenarios, load_bundled_scenario, scenario_to_dict  # noqa: E402
from visplan_app.bench import drag_replan_ms, percentiles_ms  # noqa: E402
from visplan_app.plan import ObjectRef  # noqa: E402
from visplan_app.server import DEFAULT_PRESET, Playground, wait_for  # noqa: E402
from visplan_app.state import MoveObject, ReplaceDocument, SetBaseline, obstacle_frames  # noqa: E402


def _settled(app) -> bool:
    return app.default_room.state.settled()


def measure_load(doc: dict, rooms: int, per_room: int, seconds: float) -> dict[str, float]:
    """p50/p95 (ms) from a drag's arrival to its plan drawn, over all rooms of a load run."""
    with tempfile.TemporaryDirectory() as workdir:
        app = Playground(doc, Path(workdir), host="127.0.0.1", port=free_port())
        try:
            assert wait_for(lambda: _settled(app), 120.0)
            result = run_load(app, rooms, per_room, seconds)
            samples = []
            for r in range(rooms):
                room = app.room(f"load{r}")
                wait_for(room.state.settled, 120.0)
                samples += [s for kind, s in room.state.published.latency_s if kind == "preview"]
        finally:
            app.stop()
    p50, p95 = percentiles_ms(samples)
    rss = result["rss_mb"]
    edits_per_client = [result["sent"][f"load{r}"] for r in range(rooms) for _ in range(per_room)]
    return {
        "p50_ms": p50,
        "p95_ms": p95,
        "samples": float(len(samples)),
        "sent": float(sum(result["sent"].values())),
        "errors": float(len(result["errors"])),
        "rss_start_mb": rss[len(rss) // 3] if rss else float("nan"),
        "rss_end_mb": rss[-1] if rss else float("nan"),
        "cpu_share": result["cpu_share"],
        # Per browser, per edit made in its room (every browser of a room receives each of them).
        "kb_per_edit": 1e-3 * float(np.mean([b / max(e, 1) for b, e in zip(result["bytes"], edits_per_client)])),
        "messages_per_edit": float(np.mean([m / max(e, 1) for m, e in zip(result["received"], edits_per_client)])),
    }


def measure_follow(doc: dict, followers: int, seconds: float) -> dict[str, float]:
    """A teacher's drags at 10 Hz to every follower's scene: p50/p95 (ms) over the drags of the
    time until the last of ``followers`` had the object at the drag's pose, and a plan drawn
    after it; what each follower received per drag; the server's CPU share and memory."""
    with tempfile.TemporaryDirectory() as workdir:
        app = Playground(doc, Path(workdir), host="127.0.0.1", port=free_port())
        try:
            assert wait_for(lambda: _settled(app), 120.0)
            result = run_load(app, 1, 1, seconds, followers=followers)
            room = app.room("class")
            wait_for(room.state.settled, 120.0)
            server_s = [s for kind, s in room.state.published.latency_s if kind == "preview"]
        finally:
            app.stop()
    pose_p50, pose_p95 = percentiles_ms(result["every_follower_pose_s"])
    plan_p50, plan_p95 = percentiles_ms(result["every_follower_plan_s"])
    server_p50, server_p95 = percentiles_ms(server_s)
    rss = result["rss_mb"]
    drags = max(result["drags"], 1)
    return {
        "pose_p50_ms": pose_p50, "pose_p95_ms": pose_p95, "plan_p50_ms": plan_p50, "plan_p95_ms": plan_p95,
        "server_p50_ms": server_p50, "server_p95_ms": server_p95, "drags": float(result["drags"]),
        "missing": float(result["missing"]), "errors": float(len(result["errors"])), "cpu_share": result["cpu_share"],
        "rss_start_mb": rss[len(rss) // 3] if rss else float("nan"), "rss_end_mb": rss[-1] if rss else float("nan"),
        "kb_per_edit": 1e-3 * float(np.mean(result["bytes"])) / drags,
        "messages_per_edit": float(np.mean(result["received"])) / drags,
    }


def _until_changed(page, before: np.ndarray, t0: float, shot_s: list[float]) -> float:
    while True:
        t_shot = time.perf_counter()
        now = canvas_pixels(page)
        shot_s.append(time.perf_counter() - t_shot)
        if changed_fraction(before, now) > 0.001:
            return time.perf_counter() - t0
        if time.perf_counter() - t0 > 30.0:
            raise RuntimeError("the canvas did not change within 30 s")


def measure_view_updates(app, page, client, updates: int) -> dict[str, float]:
    """A change that needs no re-plan (a layer toggled for this browser) to changed pixels."""
    samples, shot_s = [], []
    for i in range(updates):
        page.wait_for_timeout(700)
        before = canvas_pixels(page)
        t0 = time.perf_counter()
        app.views.update(client.client_id, layers={"trajectory": i % 2 == 1, "field": i % 2 == 1})
        samples.append(_until_changed(page, before, t0, shot_s))
    app.views.update(client.client_id, layers={"trajectory": True, "field": True})
    return {"median_ms": 1e3 * statistics.median(samples), "p95_ms": 1e3 * float(np.percentile(samples, 95))}


def measure_updates(app, page, updates: int) -> dict[str, float]:
    doc = app.default_room.state.document()
    obstacle = doc["obstacles"][0]
    key = str(obstacle["id"])
    ox, oy = obstacle_frames(doc)[key].origin_xy
    samples, shot_s = [], []
    for i in range(updates):
        assert wait_until(page, lambda: _settled(app), 60.0)
        page.wait_for_timeout(700)
        before = canvas_pixels(page)
        offset = -0.15 if i % 2 == 0 else 0.0
        t0 = time.perf_counter()
        app.default_room.state.record(MoveObject(ObjectRef("obstacle", key), (ox, oy + offset, 0.0), 0.0, final=False))
        samples.append(_until_changed(page, before, t0, shot_s))
    return {
        "median_ms": 1e3 * statistics.median(samples),
        "p95_ms": 1e3 * float(np.percentile(samples, 95)),
        "screenshot_ms": 1e3 * statistics.median(shot_s),
    }


class Screencast:
    """The page's frames as the compositor hands them over (DevTools ``Page.startScreencast``),
    each with its own timestamp: what the user saw when, not when a screenshot got taken."""

    def __init__(self, page):
        self.page = page
        self.frames: list[tuple[float, bytes]] = []
        self.cdp = page.context.new_cdp_session(page)
        self.cdp.on("Page.screencastFrame", self._frame)
        self.cdp.send("Page.startScreencast", {"format": "jpeg", "quality": 80, "everyNthFrame": 1})

    def _frame(self, params: dict) -> None:
        self.frames.append((float(params["metadata"]["timestamp"]), base64.b64decode(params["data"])))
        self.cdp.send("Page.screencastFrameAck", {"sessionId": params["sessionId"]})

    def stop(self) -> None:
        self.cdp.send("Page.stopScreencast")

    def first_change_after(self, t_s: float, box: dict, timeout_s: float = 5.0) -> float | None:
        """Seconds from ``t_s`` (``time.time()``) to the first frame whose 3-D view (``box``, in
        page px) differs from the last frame before ``t_s``; ``None`` when none does within
        ``timeout_s`` (the previews of a drag had shown all its release changes)."""
        before = [frame for frame in self.frames if frame[0] <= t_s]
        if not before:
            return None
        reference = _view_of(before[-1][1], box)
        seen = len(before)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            # Frames arrive while Playwright waits; each is looked at once.
            for stamp_s, data in self.frames[seen:]:
                seen += 1
                if stamp_s > t_s and changed_fraction(reference, _view_of(data, box)) > CHANGED_SHARE:
                    return stamp_s - t_s
            self.page.wait_for_timeout(50)
        return None


#: A frame "changed" where this share of the 3-D view's pixels did (about 80 px of 916 x 860).
CHANGED_SHARE = 1e-4


def _view_of(jpeg: bytes, box: dict) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    x, y = int(box["x"]), int(box["y"])
    return image[y : y + int(box["height"]), x : x + int(box["width"])]


def measure_mouse_drags(app, page, client, samples: int) -> dict[str, dict[str, float]]:
    """Mouse-up to changed pixels of the 3-D view, for a real mouse drag of each kind of handle
    (``samples`` drags each, back and forth along its x arrow), by screencast frame timestamps."""
    cast = Screencast(page)
    box = scene_canvas(page).bounding_box()
    state = app.panels[client.client_id].room.state
    out = {}
    try:
        for target in (ObjectRef("start"), ObjectRef("goal"), ObjectRef("poi", "tag0"), ObjectRef("obstacle", "crate")):
            latencies, unchanged = [], 0
            for i in range(samples):
                assert wait_until(page, lambda: state.settled(), 60.0)
                page.wait_for_timeout(800)
                version = state.doc_version
                released_s = drag_handle(page, app, client, target, distance_px=12.0 if i % 2 == 0 else -12.0)
                if not wait_until(page, lambda v=version: state.doc_version > v, 10.0):
                    raise RuntimeError(f"a mouse drag of the {target.kind}'s handle did not move it")
                latency_s = cast.first_change_after(released_s, box)
                if latency_s is None:
                    unchanged += 1
                else:
                    latencies.append(latency_s)
            ms = 1e3 * np.asarray(latencies) if latencies else np.array([np.nan])
            out[target.kind] = {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "unchanged": unchanged}
    finally:
        cast.stop()
    return out


#: The onboard camera's image element, for ``document.evaluate`` in the page.
_CAMERA_IMAGE = r"""const image = () => document.evaluate("//*[text()='Onboard camera']/following::img[1]", document,
  null, XPathResult.FIRST_ORDERED_NODE_TYPE, null).singleNodeValue;"""

#: Counts, at every animation frame, whether the onboard camera's image shows a new picture.
_COUNT_CAMERA_FRAMES = r"""
() => {
  const seen = { shown: [], frames: [] };
  window.__visplanCamera = seen;
  """ + _CAMERA_IMAGE + r"""
  let last = null;
  const tick = () => {
    const now = (performance.timeOrigin + performance.now()) / 1000;
    const img = image();
    const src = img ? img.src : null;
    seen.frames.push(now);
    if (src !== last) { seen.shown.push(now); last = src; }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}
"""

_CAMERA_JPEG_BYTES = r"""
async () => {
  """ + _CAMERA_IMAGE + r"""
  const img = image();
  for (let i = 0; i < 20; i++) {
    try { return (await (await fetch(img.src)).blob()).size; } catch (e) {}
  }
  return -1;
}
"""


def measure_playback(app, browser, browsers: int, seconds: float, pauses: int = 10) -> dict[str, float]:
    """``browsers`` pages, each playing the flight of its own view: camera pictures the server
    sent and pictures the page showed a second per page (median over pages), animation frames a
    second, the JPEG's size, and the time from a mouse click on Pause (the page's own
    pointer-down timestamp) to the server's view stopping, p50 and p95 over ``pauses`` plays."""
    pages = []
    try:
        for _ in range(browsers):
            errors: list[str] = []
            pages.append(open_session(app, browser, errors, settle_ms=500, query="?room=playback"))
        for page, _client in pages:
            page.evaluate(_COUNT_CAMERA_FRAMES)
        for page, client in pages:
            page.get_by_role("button", name="Play", exact=True).click()
            assert wait_until(page, lambda c=client: app.views.get(c.client_id).playing, 30.0)
        # Each timeline from a time of its own (half a second apart, well ahead of the flight's
        # end), playing: the pages started one after another (a software-rendered page takes
        # seconds to load), and the first may have flown to the end meanwhile.
        for index, (_page, client) in enumerate(pages):
            app.views.update(client.client_id, t_s=0.5 * index, playing=True)
        # What the server sends each page, a picture whenever its view shows another step, read
        # on a thread of its own: Playwright calls at that rate would cost the pages frames.
        sent_steps: list[set] = [set() for _ in pages]
        done = threading.Event()

        def count_sent() -> None:
            while not done.wait(0.01):
                for steps, (_page, client) in zip(sent_steps, pages):
                    drawn = app.panels[client.client_id].drawn_image
                    if drawn is not None:
                        steps.add(drawn[1])

        counter = threading.Thread(target=count_sent, daemon=True)
        t0 = time.time()
        counter.start()
        pages[0][0].wait_for_timeout(1e3 * seconds)
        done.set()
        counter.join()
        t1 = time.time()
        shown, frames = [], []
        for page, _client in pages:
            seen = page.evaluate("window.__visplanCamera")
            shown.append(sum(t0 <= t <= t1 for t in seen["shown"]) / (t1 - t0))
            frames.append(sum(t0 <= t <= t1 for t in seen["frames"]) / (t1 - t0))
        sent = [len(steps) / (t1 - t0) for steps in sent_steps]
        jpeg_bytes = pages[0][0].evaluate(_CAMERA_JPEG_BYTES)
        # Pause, while the other pages play on: from the page's own pointer-down to the server's
        # view stopped, over several plays.
        page, client = pages[0]
        play, pause = (page.get_by_role("button", name=name, exact=True) for name in ("Play", "Pause"))
        pause_s = []
        for _ in range(pauses):
            if not app.views.get(client.client_id).playing:
                play.click()
                assert wait_until(page, lambda: app.views.get(client.client_id).playing, 30.0)
            page.wait_for_timeout(600)
            pause_s.append(click_latency_s(page, pause, lambda: not app.views.get(client.client_id).playing, 30.0))
    finally:
        for page, _client in pages:
            page.close()
    return {
        "sent_per_s": float(np.median(sent)),
        "sent_min_per_s": float(np.min(sent)),
        "shown_per_s": float(np.median(shown)),
        "shown_min_per_s": float(np.min(shown)),
        "frames_per_s": float(np.median(frames)),
        "jpeg_kb": jpeg_bytes / 1e3,
        "pause_p50_ms": 1e3 * float(np.median(pause_s)),
        "pause_p95_ms": 1e3 * float(np.percentile(pause_s, 95)),
    }


def _expand(page, folder: str) -> None:
    page.get_by_text(folder, exact=True).first.click()
    page.wait_for_timeout(500)


def _move_obstacle(app, key: str, x_m: float, y_m: float, yaw_rad: float) -> None:
    """Move an obstacle as a released drag would (every browser's gizmo follows the edit)."""
    app.default_room.state.record(MoveObject(ObjectRef("obstacle", key), (x_m, y_m, 0.0), yaw_rad, final=True))


def _shoot(page, path: Path) -> Path:
    """Screenshot with the panel scrolled back to its top (status and timeline in view)."""
    page.get_by_text("Timeline", exact=True).first.scroll_into_view_if_needed()
    page.wait_for_timeout(300)
    page.screenshot(path=str(path))
    return path


#: The two narrowest windows the playground is laid out for; the first view is shot at each.
FIRST_VIEW_SIZES = ({"width": 1024, "height": 768}, {"width": 1280, "height": 800})


def take_screenshots(app, browser, out: Path) -> list[Path]:
    """The playground as a user sees it: the first view at 1024x768 and 1280x800, overview,
    mid-flight with charts, baseline overlay, an invalid edit, virtual obstacles."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    errors: list[str] = []
    for size in FIRST_VIEW_SIZES:
        page, client = open_session(app, browser, errors, viewport=size)
        wait_for_framed_view(page, app, client)
        close = page.locator(".mantine-Notification-closeButton")
        if close.count():
            close.first.click()
            page.wait_for_timeout(500)
        page.screenshot(path=str(out / f"playground_first_view_{size['width']}x{size['height']}.png"))
        written.append(out / f"playground_first_view_{size['width']}x{size['height']}.png")
        page.close()
    known = set(app.server.get_clients())
    page = open_page(browser, f"http://127.0.0.1:{app.port}", errors)
    page.set_viewport_size({"width": 1600, "height": 1000})
    assert wait_until(page, lambda: client_of(app, known) is not None, 30.0)
    client = client_of(app, known)
    assert wait_until(page, lambda: view_drawn(app, client), 60.0)
    page.wait_for_timeout(3000)
    # The "software WebGL" notice of a headless browser covers a corner of the view.
    close = page.locator(".mantine-Notification-closeButton")
    if close.count():
        close.first.click()
        page.wait_for_timeout(500)
    written.append(_shoot(page, out / "playground_overview.png"))

    duration = app.default_room.state.published.plan.duration_s
    app.views.update(client.client_id, t_s=0.55 * duration)
    _expand(page, "Charts")
    page.get_by_text("Camera view", exact=True).first.click()
    assert wait_until(page, lambda: app.panels[client.client_id].drawn_t_s not in (None, 0.0), 20.0)
    page.wait_for_timeout(2500)
    written.append(_shoot(page, out / "playground_timeline_charts.png"))
    page.get_by_text("Camera view", exact=True).first.click()
    _expand(page, "Charts")

    app.default_room.state.record(SetBaseline("naive"))
    assert wait_until(page, lambda: app.default_room.state.published.plan.baseline is not None, 120.0)
    page.wait_for_timeout(2500)
    written.append(_shoot(page, out / "playground_baseline_overlay.png"))
    app.default_room.state.record(SetBaseline(None))

    # An invalid edit: the crate pushed over so that it hides the PoI from the goal.
    doc = app.default_room.state.document()
    key = str(doc["obstacles"][0]["id"])
    ox, oy = obstacle_frames(doc)[key].origin_xy
    _move_obstacle(app, key, ox + 0.9, oy, 0.3)
    assert wait_until(page, lambda: app.default_room.state.published.error is not None, 60.0)
    page.wait_for_timeout(2500)
    written.append(_shoot(page, out / "playground_invalid_edit.png"))
    _move_obstacle(app, key, ox, oy, 0.0)
    assert wait_until(page, lambda: app.default_room.state.published.error is None, 60.0)

    several = [
        name
        for name in bundled_scenarios()
        if any(len(segment.pois) >= 2 for segment in load_bundled_scenario(name).segments())
    ]
    several.sort(key=lambda name: "virtual" not in name)
    if several:
        app.default_room.state.record(ReplaceDocument(scenario_to_dict(load_bundled_scenario(several[0])), "preset"))
        assert wait_until(page, lambda: app.default_room.state.document()["name"] == several[0] and _settled(app), 120.0)
        page.wait_for_timeout(3000)
        written.append(_shoot(page, out / "playground_virtual_obstacles.png"))
        app.default_room.state.record(ReplaceDocument(scenario_to_dict(load_bundled_scenario(DEFAULT_PRESET)), "preset"))
    page.close()
    if errors:
        print("console errors while taking screenshots:", *errors, sep="\n  ", file=sys.stderr)
    return written


def measure_class_page(doc: dict, browser, followers: int, drags: int, viewport: dict) -> dict[str, dict[str, float]]:
    """Mouse-up to changed pixels of a real page (the teacher, in the default room) while
    ``followers`` raw clients follow its room."""
    with tempfile.TemporaryDirectory() as workdir:
        app = Playground(doc, Path(workdir), host="127.0.0.1", port=free_port())
        watchers = None
        try:
            assert wait_for(lambda: _settled(app), 120.0)
            errors: list[str] = []
            page, client = open_session(app, browser, errors, settle_ms=2000, viewport=viewport)
            if followers:
                watchers = subprocess.Popen(
                    [sys.executable, "-m", "tests.browser.rawclient", "--port", str(app.port), "--followers", str(followers),
                     "--watch", "default", "--seconds", "600"],
                    cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                )
                assert wait_for(lambda: len(app.default_room.browsers) == followers + 1, 120.0)
                page.wait_for_timeout(3000)
            result = measure_mouse_drags(app, page, client, drags)
            page.close()
            return result
        finally:
            if watchers is not None:
                watchers.kill()
                watchers.wait()
            app.stop()


def _print_page_drags(doc: dict, browser, followers: int, drags: int) -> None:
    for width, height in ((1024, 768), (1280, 800)):
        drags_ms = measure_class_page(doc, browser, followers, drags, {"width": width, "height": height})
        print(
            f"Page at {width}x{height}, {followers} followers watching, {drags} real mouse drags of each handle: "
            "mouse-up to changed pixels (screencast frame timestamps) "
            + "; ".join(
                f"{kind} median {d['median_ms']:.0f} ms, p95 {d['p95_ms']:.0f} ms"
                + (f" ({d['unchanged']} releases changed nothing the previews had not shown)" if d["unchanged"] else "")
                for kind, d in drags_ms.items()
            )
            + (" (goal p95 <= 1000)" if followers else ""),
            flush=True,
        )


def _print_drag() -> None:
    drag = drag_replan_ms()
    print(
        f"Drag to preview p50 {drag['preview_p50_ms']:.1f} ms, p95 {drag['preview_p95_ms']:.1f} ms (goal p95 <= 30); "
        f"release to final p50 {drag['final_p50_ms']:.1f} ms, p95 {drag['final_p95_ms']:.1f} ms (goal p95 <= 50); "
        f"planning CPU: preview p50 {drag['preview_cpu_p50_ms']:.1f} ms, full p50 {drag['final_cpu_p50_ms']:.1f} ms",
        flush=True,
    )


def _print_load(doc: dict, seconds: float) -> None:
    single = None
    for rooms, per_room in ((1, 1), (2, 2), (6, 4)) if seconds > 0 else ():
        load = measure_load(doc, rooms, per_room, seconds)
        single = single or load["p95_ms"]
        print(
            f"Load {rooms} rooms x {per_room} clients at 10 Hz for {seconds:g} s: drag to drawn plan "
            f"p50 {load['p50_ms']:.0f} ms, p95 {load['p95_ms']:.0f} ms ({load['p95_ms'] / single:.1f}x the single "
            f"client; goal 6 x 4 <= 2x); {load['sent']:.0f} drags sent; {load['errors']:.0f} errors; server CPU "
            f"{100 * load['cpu_share']:.0f} % of a core, RSS {load['rss_start_mb']:.0f} -> {load['rss_end_mb']:.0f} MB; "
            f"per browser per edit {load['kb_per_edit']:.1f} kB in {load['messages_per_edit']:.1f} messages",
            flush=True,
        )


def _print_class(doc: dict, followers: int, seconds: float) -> None:
    if seconds <= 0:
        return
    run = measure_follow(doc, followers, seconds)
    print(
        f"Class: 1 teacher dragging at 10 Hz, {followers} followers, {seconds:g} s, {run['drags']:.0f} drags: to every "
        f"follower's scene p50 {run['pose_p50_ms']:.0f} ms, p95 {run['pose_p95_ms']:.0f} ms (the object moved), "
        f"p50 {run['plan_p50_ms']:.0f} ms, p95 {run['plan_p95_ms']:.0f} ms (a plan drawn after it; goal p95 <= 500); "
        f"drag to plan queued for all, on the server, p50 {run['server_p50_ms']:.0f} ms, p95 {run['server_p95_ms']:.0f} ms; "
        f"{run['missing']:.0f} follower-drags never seen; {run['errors']:.0f} errors; server CPU {100 * run['cpu_share']:.0f} % "
        f"of a core, RSS {run['rss_start_mb']:.0f} -> {run['rss_end_mb']:.0f} MB; per follower per drag "
        f"{run['kb_per_edit']:.1f} kB in {run['messages_per_edit']:.1f} messages",
        flush=True,
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=12, help="samples (default %(default)s)")
    parser.add_argument("--drags", type=int, default=6, help="mouse drags of each kind of handle (default %(default)s)")
    parser.add_argument("--play-seconds", type=float, default=8.0, help="playback measured (default %(default)s)")
    parser.add_argument("--screenshots", type=Path, default=None, help="also write PNGs into this folder")
    parser.add_argument("--scenario", default="default", help="bundled scenario (default %(default)s)")
    parser.add_argument("--load-seconds", type=float, default=60.0, help="duration of each load run, 0 for none (default %(default)s)")
    parser.add_argument("--class-size", type=int, default=30, help="followers of the teacher's room in the class run (default %(default)s)")
    parser.add_argument(
        "--parts", default="drag,load,class,class-page,page", help="which parts to run, comma-separated (default %(default)s)"
    )
    args = parser.parse_args(argv)
    parts = set(args.parts.split(","))
    from playwright.sync_api import sync_playwright

    doc = scenario_to_dict(load_bundled_scenario(args.scenario))
    if "drag" in parts:
        _print_drag()
    if "load" in parts:
        _print_load(doc, args.load_seconds)
    if "class" in parts:
        _print_class(doc, args.class_size, args.load_seconds)
    if "class-page" in parts:
        with sync_playwright() as playwright:
            browser = launch(playwright)
            try:
                _print_page_drags(doc, browser, args.class_size, args.drags)
            finally:
                browser.close()
    if "page" not in parts:
        return 0

    with tempfile.TemporaryDirectory() as workdir, sync_playwright() as playwright:
        app = Playground(doc, Path(workdir), host="127.0.0.1", port=free_port())
        browser = launch(playwright)
        try:
            assert wait_for(lambda: app.default_room.state.published.plans_done >= 1, 120.0)
            errors: list[str] = []
            _print_page_drags(doc, browser, 0, args.drags)
            for browsers in (1, 6):
                play = measure_playback(app, browser, browsers, args.play_seconds)
                print(
                    f"Playback with {browsers} browser(s), {args.play_seconds:g} s: camera pictures sent "
                    f"{play['sent_per_s']:.1f}/s per browser (slowest {play['sent_min_per_s']:.1f}/s), shown "
                    f"{play['shown_per_s']:.1f}/s per browser (median; slowest {play['shown_min_per_s']:.1f}/s; "
                    f"goal >= 8), animation frames {play['frames_per_s']:.1f}/s, JPEG {play['jpeg_kb']:.1f} kB "
                    f"(goal <= 60); Pause click to playback stopped p50 {play['pause_p50_ms']:.0f} ms, p95 {play['pause_p95_ms']:.0f} ms "
                    "(goal p95 <= 200)",
                    flush=True,
                )
            page, client = open_session(app, browser, errors, settle_ms=2000)
            result = measure_updates(app, page, args.updates)
            view = measure_view_updates(app, page, client, args.updates)
            page.close()
            print(
                f"Update to changed pixels in headless chromium ({args.updates} updates, {args.scenario}): "
                f"obstacle moved on the server: median {result['median_ms']:.0f} ms, p95 {result['p95_ms']:.0f} ms "
                f"(includes the re-plan); layer toggled (no re-plan): median {view['median_ms']:.0f} ms, "
                f"p95 {view['p95_ms']:.0f} ms; one canvas screenshot, the polling step, takes "
                f"{result['screenshot_ms']:.0f} ms"
            )
            if args.screenshots is not None:
                for path in take_screenshots(app, browser, args.screenshots):
                    print(f"wrote {path}")
        finally:
            browser.close()
            app.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
