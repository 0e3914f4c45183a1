"""The playground bounded: SIGTERM with a plan stuck in its geometry and thousands of edits
queued behind it exits within 5 s with every edit saved; a value set copies only its path."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time

import pytest

from tests.browser.rawclient import RawClient
from tests.browser.support import free_port
from visplan.scenario import load_bundled_scenario, scenario_from_dict, scenario_to_dict
from visplan_app.server import wait_for
from visplan_app.state import SetHalfFov, SetValue, apply_edit, obstacle_frames

STOP_BOUND_S = 5.0
"""What SIGTERM may take to end the server, every room saved."""


def _star(cx: float, cy: float, spikes: int = 500) -> list[list[float]]:
    """A 1,000-vertex star: its reflex corners make the occlusion geometry slow to build."""
    return [[round(cx + (0.25 if k % 2 == 0 else 0.12) * math.cos(math.pi * k / spikes), 6),
             round(cy + (0.25 if k % 2 == 0 else 0.12) * math.sin(math.pi * k / spikes), 6)]
            for k in range(2 * spikes)]


def stars_doc() -> dict:
    """The default scenario with nine 1,000-vertex stars (9,018 vertices): its plan takes
    about 85 s here, far past the server's time limit."""
    doc = scenario_to_dict(load_bundled_scenario("default"))
    doc["name"] = "stars"
    doc["obstacles"] += [{"id": f"star{i}", "polygon": _star(-3.5 + 0.6 * (i % 3), 2.3 + 0.6 * (i // 3))}
                         for i in range(9)]
    scenario_from_dict(doc)
    return doc


def _lines(stream, into: list[str]) -> None:
    for line in stream:
        into.append(line)


@pytest.mark.slow
def test_sigterm_with_a_stuck_plan_and_a_queued_burst_exits_within_the_bound_saving_every_edit(tmp_path) -> None:
    (tmp_path / "autosave.json").write_text(json.dumps(stars_doc()))
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "visplan", "serve", "--workdir", str(tmp_path), "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out: list[str] = []
    threading.Thread(target=_lines, args=(server.stdout, out), daemon=True).start()
    raw = None
    try:
        assert wait_for(lambda: any("visplan playground on" in line for line in out), 120.0), out
        raw = RawClient(port)
        assert wait_for(lambda: "Gain k" in raw.controls and "Barrier mu" in raw.controls, 120.0)
        gains = [round(0.5 + 0.01 * (i % 200), 2) for i in range(3000)]
        for i, gain in enumerate(gains):
            raw.set_control("Gain k", gain)
            if i % 10 == 0:
                raw.set_control("Barrier mu", round(0.03 + 0.0001 * (i % 100), 4))
        # The pong comes after the server has read every frame before the ping.
        assert raw.socket.ping().wait(60.0)
        sent_s = time.monotonic()
        server.send_signal(signal.SIGTERM)
        assert server.wait(STOP_BOUND_S + 30.0) == 0, server.stderr.read()
        stopped_s = time.monotonic() - sent_s
        assert stopped_s < STOP_BOUND_S, f"SIGTERM took {stopped_s:.1f} s"
        assert wait_for(lambda: any("every room saved" in line for line in out), 5.0), out
        saved = json.loads((tmp_path / "autosave.json").read_text())
        assert saved["name"] == "stars" and saved["planner"]["gain"] == gains[-1]
        assert saved["planner"]["mu"] == round(0.03 + 0.0001 * (2990 % 100), 4)
    finally:
        if raw is not None:
            raw.close()
        if server.poll() is None:
            server.kill()
            server.wait(10.0)


def _ids(value, into: set[int]) -> set[int]:
    into.add(id(value))
    for child in value.values() if isinstance(value, dict) else value if isinstance(value, list) else ():
        _ids(child, into)
    return into


@pytest.mark.parametrize("edit, path", [
    (SetValue(("planner", "gain"), 2.5), ("planner", "gain")),
    (SetValue(("obstacles", 1, "height"), 1.0), ("obstacles", 1, "height")),
    (SetValue(("vehicle_radius",), 0.1), ("vehicle_radius",)),
    (SetValue(("planner", "new_field"), 1.0), ("planner", "new_field")),
    (SetHalfFov("h", 0.4), ("camera", "half_fov_h")),
])
def test_a_value_set_changes_its_path_and_leaves_the_document_before_it_as_it_was(edit, path) -> None:
    before = stars_doc()
    text_before = json.dumps(before, sort_keys=True)
    after, changed = apply_edit(before, obstacle_frames(before), edit)
    assert not changed and json.dumps(before, sort_keys=True) == text_before
    value = edit.value if isinstance(edit, SetValue) else edit.value_rad
    expected = json.loads(text_before)
    node = expected
    for part in path[:-1]:
        node = node.setdefault(part, {}) if isinstance(part, str) else node[part]
    node[path[-1]] = value
    if isinstance(edit, SetHalfFov):
        # The other half-angle is written out beside the intrinsics it follows from.
        expected["camera"]["half_fov_v"] = after["camera"]["half_fov_v"]
    assert after == expected
    # What the edit did not touch is shared, not copied: the stars' vertices among it.
    assert id(after["obstacles"][-1]["polygon"]) in _ids(before, set())
