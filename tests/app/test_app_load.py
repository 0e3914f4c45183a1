"""Many browsers at once, without a browser: raw websocket clients on 127.0.0.1.

The load test runs ``rooms x clients`` clients, each dragging its room's crate at 10 Hz, in a
process of their own (``tests.browser.rawclient``); the server runs here, so its rooms, its
autosaves and its memory can be read directly. ``VISPLAN_LOAD_S`` sets the duration (8 s by
default; the issue's figure is 60 s, which ``benchmarks/browser_bench.py`` runs and reports).
The scrub test checks that a browser scrubbing one room is answered while another room is
still re-planning a 500-obstacle scenario.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import shapely

from tests.browser.rawclient import RawClient
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.server import Playground, wait_for
from visplan_app.state import SetValue

ROOT = Path(__file__).resolve().parents[2]
CRATE = "/objects/obstacle_crate"


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return float(line.split()[1]) / 1024.0
    return float("nan")


def run_load(app: Playground, rooms: int, per_room: int, seconds: float, hz: float = 10.0, followers: int = 0) -> dict:
    """Drive ``app`` with raw clients from a child process (``rooms x per_room`` dragging, or
    with ``followers`` one teacher dragging and that many following its room); the child's
    summary, plus the RSS samples (MB, one a second) and the server process's CPU seconds
    taken here meanwhile."""
    crate = app.default_room.state.document()["obstacles"][0]
    origin = np.mean(np.asarray(crate["polygon"], dtype=float), axis=0)
    samples: list[float] = []
    done = threading.Event()

    def sample() -> None:
        while not done.wait(1.0):
            samples.append(rss_mb())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    command = [
        sys.executable, "-m", "tests.browser.rawclient", "--port", str(app.port), "--rooms", str(rooms),
        "--per-room", str(per_room), "--hz", str(hz), "--seconds", str(seconds), "--gizmo", CRATE,
        "--origin", str(origin[0]), str(origin[1]), "0.0", "--amplitude", "0.04", "--followers", str(followers),
    ]
    cpu_s, wall_s = time.process_time(), time.monotonic()
    try:
        out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=seconds + 240.0, check=True)
    finally:
        done.set()
        sampler.join()
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["rss_mb"] = samples
    result["cpu_share"] = (time.process_time() - cpu_s) / (time.monotonic() - wall_s)
    return result


@pytest.mark.slow
def test_24_clients_in_6_rooms_dragging_at_10_hz(app):
    seconds = float(os.environ.get("VISPLAN_LOAD_S", "8"))
    result = run_load(app, rooms=6, per_room=4, seconds=seconds)
    assert result["errors"] == []
    assert result["clients"] == 24
    for r in range(6):
        room = app.room(f"load{r}")
        assert wait_for(lambda room=room: room.state.settled(), 120.0), room.state.published.error
        assert result["sent"][f"load{r}"] > 0
        assert room.state.published.faults == 0 and room.state.published.error is None
        # The release of the last drag is in the room's autosave: the crate sits where it was left.
        saved = json.loads((app.rooms.folder(f"load{r}") / "autosave.json").read_text())
        centroid = shapely.Polygon(saved["obstacles"][0]["polygon"]).centroid
        assert (centroid.x, centroid.y) == pytest.approx(result["last"][f"load{r}"][:2], abs=1e-9)
        assert room.state.published.latency_s, "the room's drags were planned and drawn"
    rss = result["rss_mb"]
    if len(rss) >= 6:
        third = len(rss) // 3
        growth = float(np.mean(rss[-third:]) - np.mean(rss[third : 2 * third]))
        assert growth < 64.0, f"memory grew by {growth:.0f} MB over the run: {rss}"


def heavy_document(n_side: tuple[int, int] = (25, 20)) -> dict:
    """The default scenario with 500 specks of 2 cm in the far corner, out of the flight's way."""
    doc = scenario_to_dict(load_bundled_scenario("default"))
    specks = []
    for i in range(n_side[0]):
        for j in range(n_side[1]):
            x, y = 2.9 + 0.04 * i, -3.9 + 0.04 * j
            polygon = [[x, y], [x + 0.02, y], [x + 0.02, y + 0.02], [x, y + 0.02]]
            specks.append({"id": f"speck{i}_{j}", "polygon": polygon, "height": 0.3})
    doc["obstacles"] = doc["obstacles"] + specks
    doc["name"] = "specks"
    return doc


@pytest.mark.slow
def test_a_scrub_is_answered_while_another_room_replans_500_obstacles(app):
    heavy = app.rooms.open("heavy", heavy_document())
    assert len(heavy.state.doc["obstacles"]) == 504
    assert wait_for(lambda: heavy.state.settled(), 300.0), heavy.state.published.error
    scrubber = RawClient(app.port, "?room=light")
    try:
        assert wait_for(lambda: any(p.room is not None and p.room.name == "light" and p.view_plan is not None for p in app.panels.values()), 120.0)
        panel = next(p for p in app.panels.values() if p.room is not None and p.room.name == "light")
        assert wait_for(lambda: "Time [s]" in scrubber.controls, 30.0)
        heavy.state.record(SetValue(("planner", "gain"), 1.2))
        assert wait_for(lambda: app.pool.busy(heavy.state) and heavy.state.doc_version > 1, 30.0)
        t0 = time.perf_counter()
        scrubber.set_control("Time [s]", 3.0)
        assert wait_for(lambda: panel.drawn_t_s == pytest.approx(3.0), 30.0, 0.002)
        answered_s = time.perf_counter() - t0
        still_planning = not heavy.state.settled()
        print(f"scrub answered in {1e3 * answered_s:.0f} ms while the 500-obstacle room was re-planning")
        assert still_planning, "the scrub was answered before the other room's re-plan finished"
        assert wait_for(lambda: heavy.state.settled(), 300.0)
        assert heavy.state.published.plan.scenario.planner.gain == 1.2
    finally:
        scrubber.close()
