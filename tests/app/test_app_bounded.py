"""The playground bounded: SIGTERM with a plan stuck in its geometry and thousands of edits
queued behind it exits within 5 s with every edit saved; a value set copies only its path."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
import viser
from viser import _messages as viser_messages

from tests.browser.rawclient import RawClient
from tests.browser.support import free_port
from visplan.scenario import load_bundled_scenario, scenario_from_dict, scenario_to_dict
from visplan_app.server import Playground, wait_for
from visplan_app.state import PlaygroundState, SetHalfFov, SetValue, apply_edit, obstacle_frames
from visplan_app.viser_adapter import guard_gui_updates
from visplan_app.worker import WAITING_SAVE_S, PlannerPool

CRATE = "/objects/obstacle_crate"
"""A gizmo of the scene: once the page has it, the browser is in its room and its edits count."""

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
@pytest.mark.alone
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
        assert wait_for(lambda: raw.has_gizmo(CRATE) and "Gain k" in raw.controls, 120.0)
        gains = [round(0.5 + 0.01 * (i % 200), 2) for i in range(3000)]
        for gain in gains:
            raw.set_control("Gain k", gain)
        # The pong comes after the server has read every frame before the ping.
        assert raw.socket.ping().wait(60.0)
        sent_s = time.monotonic()
        server.send_signal(signal.SIGTERM)
        assert server.wait(STOP_BOUND_S + 30.0) == 0, server.stderr.read() if server.stderr else ""
        stopped_s = time.monotonic() - sent_s
        assert stopped_s < STOP_BOUND_S, f"SIGTERM took {stopped_s:.1f} s"
        assert wait_for(lambda: any("every room saved" in line for line in out), 5.0), out
        saved = json.loads((tmp_path / "autosave.json").read_text())
        assert saved["name"] == "stars" and saved["planner"]["gain"] == gains[-1]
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


# ------------------------------------------------------------------ hostile handshakes and values


def _handshake(port: int, hosts: list[str], origin: str) -> bytes:
    """What the server answers a websocket handshake naming ``hosts`` (one Host header each)."""
    key = base64.b64encode(os.urandom(16)).decode()
    request = ("GET / HTTP/1.1\r\n" + "".join(f"Host: {h}\r\n" for h in hosts)
               + f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
               f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: viser-v{viser.__version__}\r\n"
               f"Origin: {origin}\r\n\r\n")
    answer = b""
    with socket.create_connection(("127.0.0.1", port), timeout=10.0) as conn:
        conn.sendall(request.encode())
        while b"\r\n\r\n" not in answer or len(answer.partition(b"\r\n\r\n")[2]) < 4:
            chunk = conn.recv(65536)
            if not chunk:
                break
            answer += chunk
    return answer.partition(b"\r\n\r\n")[2]


@pytest.fixture
def playground(tmp_path):
    app = Playground(scenario_to_dict(load_bundled_scenario("default")), tmp_path, port=free_port())
    try:
        yield app
    finally:
        app.stop()


def test_a_duplicated_host_header_is_refused_with_1008_and_one_line(playground, capfd) -> None:
    port = playground.port
    own = f"127.0.0.1:{port}"
    first = _handshake(port, [own, "evil.example"], f"http://{own}")
    # A close frame (0x88) carrying code 1008, the policy violation.
    assert first[:1] == b"\x88" and int.from_bytes(first[2:4], "big") == 1008
    err = capfd.readouterr().err
    assert "refused a websocket from 1 Origin and 2 Host headers" in err
    assert "Traceback" not in err and "MultipleValuesError" not in err
    assert _handshake(port, [own], f"http://{own}")[:1] != b"\x88", "one Host header of its own is let in"


def test_gui_values_of_the_wrong_type_are_dropped_without_a_traceback(playground, capfd) -> None:
    raw = RawClient(playground.port)
    try:
        assert wait_for(lambda: {"Gain k", "File name", "Load preset"} <= set(raw.controls), 120.0)
        assert wait_for(lambda: playground.default_room.state.settled(), 120.0)
        for label in ("Gain k", "Barrier mu", "File name", "Load preset", "Max vx [m/s]", "Time [s]"):
            for value in ("abc", [1, 2], {"a": 1}, None, [[]]):
                raw.set_control(label, value)
        with raw.lock:
            gain = raw.controls["Gain k"]
        raw.send("GuiUpdateMessage", uuid=gain, updates={"no_such_property": 1, "value": 1.5})
        raw.set_control("Gain k", 1.25)
        assert raw.socket.ping().wait(30.0)
        assert wait_for(lambda: playground.default_room.state.settled() and playground.default_room.state.document()["planner"]["gain"] == 1.25,
                        120.0)
    finally:
        raw.close()
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Error" not in err, err[-2000:]


def test_the_gui_update_guard_wraps_each_handler_once(playground) -> None:
    handlers = playground.server._websock_server._incoming_handlers[viser_messages.GuiUpdateMessage]
    before = list(handlers)
    guard_gui_updates(playground.server._websock_server)
    assert handlers == before and all(getattr(h, "guarded", False) for h in handlers)


class _Published:
    def publish(self, state, update) -> None:
        pass


def test_edits_waiting_behind_a_stuck_plan_reach_the_autosave_before_the_plan_ends(tmp_path) -> None:
    """What a kill keeps: the autosave on disc holds the edits that waited behind a plan that
    never ends, once the housekeeping hands them over (every 0.25 s in the server)."""
    doc = scenario_to_dict(load_bundled_scenario("default"))
    started, release = threading.Event(), threading.Event()

    def stuck(doc, version, previous=None, horizon_s=None):
        started.set()
        release.wait(120.0)
        raise RuntimeError("released by the test")

    state = PlaygroundState(doc, tmp_path)
    pool = PlannerPool(_Published(), compute=stuck, workers=1)
    pool.start()
    pool.attach(state)
    try:
        assert started.wait(60.0)
        autosave = tmp_path / "autosave.json"
        for burst in range(3):
            gains = [round(0.5 + 0.01 * i + 0.001 * burst, 3) for i in range(200)]
            for gain in gains:
                state.record(SetValue(("planner", "gain"), gain))
            time.sleep(WAITING_SAVE_S)
            pool.save_waiting()
            last = gains[-1]
            assert wait_for(lambda last=last: autosave.is_file() and json.loads(autosave.read_text())["planner"]["gain"] == last,
                            60.0)
            with state.lock:
                assert len(state.pending) == 200 * (burst + 1), "the edits still wait for the plan"
        assert not release.is_set() and state.doc["planner"]["gain"] == doc["planner"]["gain"]
    finally:
        release.set()
        pool.stop()
