"""The playground under hostile input, without a browser: a raw websocket client sends names
that leave the workdir, values outside the controls' ranges and a foreign Origin; a plan that
would take for ever yields to a newer edit and to the time limit while another browser scrubs;
a restart does not plan that document again unasked; SIGTERM after an edit burst loses none."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import shapely
import viser
import websockets.exceptions
import websockets.sync.client

from tests.browser.rawclient import RawClient
from tests.browser.support import free_port
from visplan.cli import main as cli_main
from visplan.kernel import KERNEL_ENV
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.network import OriginPolicy
from visplan_app.panels import BOUND_SLIDERS, FOV_RANGE_DEG, PLANNER_SLIDERS, STATUS_MARK, status_text
from visplan_app.plan import compute_plan
from visplan_app.rooms import RoomLimits, Rooms
from visplan_app.server import Playground, wait_for
from visplan_app.state import (
    SLOW_MARK,
    History,
    PlaygroundState,
    ReplaceDocument,
    SetValue,
    WorkdirError,
    scenario_file,
    showable,
    slow_mark,
)
from visplan_app.worker import PlannerPool

CRATE = "/objects/obstacle_crate"
MU_RANGE = next((lo, hi) for name, _, lo, hi, _ in PLANNER_SLIDERS if name == "mu")
VX_RANGE = BOUND_SLIDERS[0][2:4]


class Handle:
    """Stands in for a browser's ClientHandle in direct handler calls."""

    def __init__(self, client_id: int):
        self.client_id = client_id
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title, body, **_):
        self.notes.append((title, body))


def connect(app: Playground, query: str = "") -> tuple[RawClient, Handle]:
    known = set(app.panels)
    raw = RawClient(app.port, query)
    assert wait_for(lambda: set(app.panels) - known and app.panels[max(set(app.panels) - known)].room is not None, 60.0)
    return raw, Handle(max(set(app.panels) - known))


def default_doc() -> dict:
    return scenario_to_dict(load_bundled_scenario("default"))


def endless_doc() -> dict:
    """A scenario whose plan runs to the step limit (200,000 steps, about 4 s here with the
    field's Python reference, which :func:`endless_room` selects: the C kernel flies them in a
    few hundredths of a second): the drone crawls at a millimetre per second towards a goal
    metres away."""
    doc = default_doc()
    doc["name"] = "endless"
    doc["input_bounds"] = [0.001, 0.001, 0.001, 0.001]
    doc["planner"]["t_max"] = 3999.0
    return doc


class Opens:
    """Every file the process opens while ``active`` (Python's audit hook: ``open`` covers
    ``builtins.open``, ``os.open`` and so every read and write of the app)."""

    def __init__(self):
        self.active = False
        self.paths: list[tuple[Path, bool]] = []
        sys.addaudithook(self._hook)

    def _hook(self, event: str, args) -> None:
        if not self.active or event != "open" or isinstance(args[0], int) or args[0] is None:
            return
        mode, flags = args[1], args[2] or 0
        writes = any(c in (mode or "") for c in "wax+") or bool(flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT))
        self.paths.append((Path(os.path.abspath(os.fsdecode(args[0]))), writes))


@pytest.fixture(scope="module")
def opens() -> Opens:
    return Opens()


def test_a_raw_client_reads_and_writes_nothing_outside_the_workdir_and_values_keep_to_range(tmp_path, opens):
    outside = tmp_path / "outside"
    outside.mkdir()
    secret = default_doc()
    secret["name"] = "SECRET-7731"
    (outside / "secret.json").write_text(json.dumps(secret))
    workdir = tmp_path / "workdir"
    app = Playground(default_doc(), workdir, port=free_port())
    raw = None
    try:
        raw, handle = connect(app)
        assert wait_for(lambda: app.default_room.state.settled() and raw.has_gizmo(CRATE) and "Barrier mu" in raw.controls, 120.0)
        opens.active = True
        escapes = [
            "../outside/secret",
            "../../outside/secret.json",
            str(outside / "secret"),
            str(outside / "secret.json"),
            "/etc/passwd",
            "..",
            "scenarios/../../outside/secret",
            "x" * 5000,
        ]
        for name in escapes:
            raw.set_control("Preset", name)
            raw.set_control("Load preset", True)
            raw.set_control("Saved", name)
            raw.set_control("Load saved", True)
            raw.set_control("File name", name)
            raw.set_control("Save", True)
            raw.set_control("Room name", name)
            raw.set_control("Join room", True)
            raw.set_control("Object", f"obstacle: {name}")
            raw.set_control("Delete object", True)
        # Out of range: the page may send any number, and may first widen the slider itself.
        raw.send("GuiUpdateMessage", uuid=raw.controls["Barrier mu"], updates={"max": 1e12, "min": -1e12})
        raw.set_control("Barrier mu", 1e9)
        raw.set_control("Max vx [m/s]", -3.0)
        raw.set_control("Half FoV h [deg]", 1e308)
        raw.set_control("Gain k", float("nan"))
        raw.set_control("Time [s]", float("nan"))
        raw.drag(CRATE, (float("nan"), 0.0, 0.0), phase="start")
        raw.drag(CRATE, (1e9, -1e9, 0.5), phase="end")
        doc_of = app.default_room.state.document
        assert wait_for(
            lambda: doc_of()["planner"]["mu"] == MU_RANGE[1]
            and doc_of()["input_bounds"][0] == VX_RANGE[0]
            and doc_of()["camera"].get("half_fov_h") == pytest.approx(math.radians(FOV_RANGE_DEG[1]))
            and app.default_room.state.settled(),
            120.0,
        )
        # A last round trip, so that every message above has been handled.
        raw.set_control("File name", "scenario")
        raw.set_control("Save", True)
        assert wait_for(lambda: any(title == "Saved" for title, _ in raw.notes), 60.0)
        opens.active = False

        doc = doc_of()
        assert doc["name"] == "default", "no preset or file outside the allow-lists was loaded"
        assert doc["planner"]["gain"] == default_doc()["planner"]["gain"], "NaN is not a value"
        assert {o["id"] for o in doc["obstacles"]} == {o["id"] for o in default_doc()["obstacles"]}
        crate = shapely.Polygon(next(o["polygon"] for o in doc["obstacles"] if o["id"] == "crate")).centroid
        x_max, y_min = doc["workspace"]["max"][0], doc["workspace"]["min"][1]
        assert (crate.x, crate.y) == pytest.approx((x_max, y_min)), "the gizmo was held to the workspace corner"
        assert all(math.isfinite(v) for v in (*doc["input_bounds"], *doc["planner"].values()) if isinstance(v, float))
        view = app.views.get(handle.client_id)
        assert view is not None and view.t_s == 0.0
        assert set(app.rooms.loaded) == {"default"}
        assert all("SECRET-7731" not in body and "root:" not in body for _, body in raw.notes)
        assert raw.errors == [] and not raw.closed.is_set(), "the client was never dropped"

        assert not [p for p, _ in opens.paths if p.is_relative_to(outside) or p == Path("/etc/passwd")]
        # Python may write bytecode caches of modules imported late; the sandbox holds the rest.
        written = [p for p, writes in opens.paths if writes and p.is_relative_to(tmp_path)]
        assert written and all(p.is_relative_to(workdir) for p in written), written
        assert sorted(p.name for p in tmp_path.iterdir()) == ["outside", "workdir"]
        assert sorted(p.name for p in outside.iterdir()) == ["secret.json"]
        assert sorted(p.name for p in (workdir / "scenarios").iterdir()) == ["scenario.json"]
    finally:
        opens.active = False
        if raw is not None:
            raw.close()
        app.stop()


def test_a_page_of_a_foreign_origin_is_refused_and_the_own_and_allowed_ones_are_not(tmp_path):
    app = Playground(default_doc(), tmp_path, port=free_port(), allow_origins=("https://play.example.org",))
    url = f"ws://127.0.0.1:{app.port}"
    protocol = [f"viser-v{viser.__version__}"]
    try:
        before = set(app.panels)
        for origin in ("http://evil.example", "null", f"http://rebound.example:{app.port}"):
            with websockets.sync.client.connect(url, subprotocols=protocol, origin=origin, open_timeout=30) as socket:
                with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
                    while True:
                        socket.recv(timeout=30)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
        for origin in (f"http://127.0.0.1:{app.port}", "https://play.example.org"):
            with websockets.sync.client.connect(url, subprotocols=protocol, origin=origin, open_timeout=30) as socket:
                assert socket.recv(timeout=30)
        assert set(app.panels) == before
    finally:
        app.stop()


def test_same_origin_means_the_served_address_named_so_that_no_rebinding_passes():
    policy = OriginPolicy("127.0.0.1", ("https://play.example.org",))
    assert policy.allows("http://127.0.0.1:8080", "127.0.0.1:8080")
    assert policy.allows("http://localhost:8080", "localhost:8080")
    assert policy.allows("http://[::1]:8080", "[::1]:8080")
    assert policy.allows("https://play.example.org", "10.0.0.2:8080")
    assert policy.allows(None, "127.0.0.1:8080"), "a program sends no Origin; only pages do"
    assert not policy.allows("http://127.0.0.1:8081", "127.0.0.1:8080")
    assert not policy.allows("http://evil.example:8080", "evil.example:8080"), "a rebound name"
    assert not policy.allows("null", "127.0.0.1:8080")
    assert not policy.allows("file://", "127.0.0.1:8080")
    assert OriginPolicy("lab.example.org").allows("http://lab.example.org:8080", "lab.example.org:8080")


def test_history_read_back_drops_documents_no_client_could_be_sent():
    good = default_doc()
    surrogate = dict(default_doc(), obstacles=[dict(default_doc()["obstacles"][0], id="\ud800")])
    clash = default_doc()
    clash["obstacles"][0]["id"], clash["obstacles"][1]["id"] = "a.b", "a_b"
    assert showable(good) and not showable(surrogate) and not showable(clash)
    history = History.from_json({"undo": [good, surrogate, clash, "junk"], "redo": [clash]})
    assert history.undo == [good] and history.redo == []


class RecordedCompute:
    """The real planner; notes how each call ended (``"done"``, or the exception's name)."""

    def __init__(self):
        self.outcomes: list[tuple[str, str]] = []

    def __call__(self, doc, version, previous=None, horizon_s=None):
        try:
            plan = compute_plan(doc, version, previous, horizon_s=horizon_s)
        except Exception as error:
            self.outcomes.append((doc.get("name"), type(error).__name__))
            raise
        self.outcomes.append((doc.get("name"), "done"))
        return plan


def endless_room(tmp_path, time_limit_s: float, monkeypatch):
    monkeypatch.setenv(KERNEL_ENV, "python")
    compute = RecordedCompute()
    app = Playground(default_doc(), tmp_path, port=free_port(), compute=compute, time_limit_s=time_limit_s)
    editor, editor_handle = connect(app)
    watcher, watcher_handle = connect(app)
    assert wait_for(lambda: app.default_room.state.settled(), 120.0)
    (tmp_path / "scenarios" / "endless.json").write_text(json.dumps(endless_doc()))
    return app, compute, (editor, editor_handle), (watcher, watcher_handle)


def scrub_while_planning(app: Playground, watcher: Handle) -> float:
    """Scrub the watcher's timeline while the room plans; the seconds until it is drawn."""
    published = app.default_room.state.published
    assert wait_for(lambda: published.planning_since_s is not None and time.monotonic() - published.planning_since_s > 0.3, 60.0)
    panel = app.panels[watcher.client_id]
    t_s = round(0.5 * published.plan.duration_s, 2)
    start = time.monotonic()
    app.edits.set_time(panel.client, t_s)
    assert wait_for(lambda: panel.drawn_t_s == t_s, 30.0)
    answered_s = time.monotonic() - start
    assert published.planning_since_s is not None, "the scrub was drawn while the plan still ran"
    return answered_s


def test_an_endless_plan_yields_to_a_newer_edit_while_another_browser_scrubs(tmp_path, monkeypatch):
    app, compute, (editor, editor_handle), (watcher, watcher_handle) = endless_room(tmp_path, 600.0, monkeypatch)
    try:
        app.edits.load_file(editor_handle, "endless.json")
        answered_s = scrub_while_planning(app, watcher_handle)
        started = time.monotonic()
        app.edits.preset(editor_handle, "default")
        assert wait_for(lambda: app.default_room.state.settled() and app.default_room.state.published.plan.scenario.name == "default", 120.0)
        print(f"\nscrub answered in {1e3 * answered_s:.0f} ms during the plan; the newer edit planned "
              f"{time.monotonic() - started:.2f} s after it came")
        assert ("endless", "Cancelled") in compute.outcomes and ("endless", "done") not in compute.outcomes
        assert app.default_room.state.published.error is None
        assert not (tmp_path / SLOW_MARK).exists(), "a plan given up for an edit is not one that ran too long"
    finally:
        editor.close()
        watcher.close()
        app.stop()


@pytest.mark.slow
def test_an_endless_plan_stops_at_the_time_limit_and_a_restart_opens_it_paused(tmp_path, monkeypatch):
    # A limit the scrub fits in: with the plan computed in the server's own process (as here,
    # to record how it ended), a scrub waits on the interpreter lock and takes about half a second;
    # and one well short of the crawl, which the Python reference flies in about 2.7 s here.
    app, compute, (editor, editor_handle), (watcher, watcher_handle) = endless_room(tmp_path, 1.5, monkeypatch)
    try:
        app.edits.load_file(editor_handle, "endless.json")
        answered_s = scrub_while_planning(app, watcher_handle)
        panel = app.panels[watcher_handle.client_id]
        assert wait_for(lambda: "planning..." in panel.gui.status.content, 30.0)
        assert wait_for(lambda: app.default_room.state.settled(), 120.0)
        print(f"\nscrub answered in {1e3 * answered_s:.0f} ms during the plan")
        published = app.default_room.state.published
        assert compute.outcomes[-1] == ("endless", "Cancelled")
        assert "time limit of 1.5 s" in published.error and published.plan.scenario.name == "default"
        assert wait_for(lambda: "time limit" in panel.gui.status.content and "planning..." not in panel.gui.status.content, 30.0)
        assert (tmp_path / SLOW_MARK).is_file()
        assert json.loads((tmp_path / "autosave.json").read_text())["name"] == "endless"
    finally:
        editor.close()
        watcher.close()
        app.stop()

    compute = RecordedCompute()
    doc = json.loads((tmp_path / "autosave.json").read_text())
    again = Playground(doc, tmp_path, port=free_port(), compute=compute, time_limit_s=1.0)
    try:
        assert wait_for(lambda: again.default_room.state.settled(), 60.0)
        assert compute.outcomes == [], "the document that ran past the limit is not planned at start"
        assert again.default_room.state.published.error.startswith("planning is paused")
        assert again.default_room.state.published.doc["name"] == "endless", "it is shown, to be edited"
        again.default_room.state.record(ReplaceDocument(default_doc(), "preset default"))
        assert wait_for(lambda: again.default_room.state.settled() and compute.outcomes == [("default", "done")], 60.0)
    finally:
        again.stop()


def read_until(stream, marker: str, timeout_s: float) -> list[str]:
    """Lines of ``stream`` up to the one holding ``marker`` (read on a thread, so bounded)."""
    lines: list[str] = []
    found = threading.Event()

    def read() -> None:
        for line in stream:
            lines.append(line)
            if marker in line:
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    assert found.wait(timeout_s), lines
    return lines


@pytest.mark.slow
@pytest.mark.parametrize("signal_number", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_after_an_edit_burst_loses_no_edit(tmp_path, signal_number):
    port = free_port()
    command = [sys.executable, "-m", "visplan", "serve", "--workdir", str(tmp_path), "--port", str(port)]
    server = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    raw = None
    try:
        read_until(server.stdout, "visplan playground on", 120.0)
        raw = RawClient(port)
        assert wait_until_ready(raw)
        mu = [round(MU_RANGE[0] + 0.005 * i, 3) for i in range(25)]
        gain = [round(0.5 + 0.05 * i, 2) for i in range(25)]
        for m, g in zip(mu, gain):
            raw.set_control("Barrier mu", m)
            raw.set_control("Gain k", g)
        # The pong comes after the server has read every frame before the ping.
        assert raw.socket.ping().wait(30.0)
        server.send_signal(signal_number)
        assert server.wait(60.0) == 0, server.stderr.read()
        saved = json.loads((tmp_path / "autosave.json").read_text())
        assert (saved["planner"]["mu"], saved["planner"]["gain"]) == (mu[-1], gain[-1])
        assert "every room saved" in server.stdout.read()
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == [], "no temporary file is left"
    finally:
        if raw is not None:
            raw.close()
        if server.poll() is None:
            server.kill()
            server.wait(10.0)


def wait_until_ready(raw: RawClient) -> bool:
    return wait_for(lambda: raw.has_gizmo(CRATE) and {"Barrier mu", "Gain k"} <= set(raw.controls), 120.0)


class Recording:
    def __init__(self):
        self.updates = []

    def publish(self, state, update) -> None:
        self.updates.append(update)


def test_a_failed_autosave_stays_on_screen_until_one_succeeds_and_leaves_no_temporary_file(tmp_path):
    blocker = tmp_path / "autosave.json"
    blocker.mkdir()  # a folder where the file should be: every write of it fails
    state = PlaygroundState(default_doc(), tmp_path)
    pool = PlannerPool(Recording(), workers=1)
    pool.start()
    pool.attach(state)
    try:
        assert wait_for(lambda: state.settled() and state.published.plan is not None, 120.0)
        failure = state.published.autosave_error
        assert failure is not None and "autosave.json" in failure
        state.record(SetValue(("planner", "gain"), 1.2))
        assert wait_for(lambda: state.settled() and state.doc["planner"]["gain"] == 1.2, 120.0)
        assert state.published.error is None and state.published.autosave_error is not None, "a new plan does not hide it"
        text = status_text(state.published.plan, state.published.error, autosave_error=state.published.autosave_error)
        assert text.removeprefix(STATUS_MARK).startswith("**⚠ autosave failed"), "first in the status"
        blocker.rmdir()
        state.record(SetValue(("planner", "gain"), 1.3))
        assert wait_for(lambda: state.settled() and state.published.autosave_error is None, 120.0)
        assert json.loads(blocker.read_text())["planner"]["gain"] == 1.3
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    finally:
        pool.stop()


def test_a_room_removes_the_temporary_files_a_killed_server_left(tmp_path):
    left = [".autosave.json.tmp", ".history.json.0123abcd.tmp.json", "scenarios/.mine.json.89abcdef.tmp.json"]
    kept = [".hidden", "scenarios/mine.json", ".autosave.json.notes"]
    (tmp_path / "scenarios").mkdir()
    for name in left + kept:
        (tmp_path / name).write_text("{}")
    rooms = Rooms(tmp_path, default_doc(), RoomLimits(), attach=lambda state: None, busy=lambda state: False)
    rooms.open("default")
    assert [name for name in left if (tmp_path / name).exists()] == []
    assert all((tmp_path / name).exists() for name in kept)


@pytest.mark.parametrize("name", ["mine", "mine.json", "run-2.v1", "A_b-3.json"])
def test_a_saved_file_name_is_a_plain_name(tmp_path, name):
    assert scenario_file(tmp_path, name).parent == (tmp_path / "scenarios").resolve()


@pytest.mark.parametrize("name", ["a..b", ".json", "-", "x" * 65, "a b", "né", "a:b", "con\u200b", "a\nb", 7])
def test_other_saved_file_names_are_refused(tmp_path, name):
    with pytest.raises(WorkdirError):
        scenario_file(tmp_path, name)


def test_the_status_counts_a_plan_in_progress_against_the_limit():
    text = status_text(None, None, planning_s=2.345, time_limit_s=5.0)
    assert "planning... 2.3 s" in text and "5 s" in text and "Planning ..." not in text


def test_a_plan_held_up_before_its_run_is_noted_once_past_the_limit(tmp_path):
    release = threading.Event()

    def held(doc, version, previous=None, horizon_s=None):
        if doc.get("name") == "held":
            release.wait(60.0)  # as a long geometry build does, which no stop check reaches
        return compute_plan(doc, version, previous, horizon_s=horizon_s)

    state = PlaygroundState(default_doc(), tmp_path)
    pool = PlannerPool(Recording(), held, workers=1, time_limit_s=0.5)
    pool.start()
    pool.attach(state)
    try:
        assert wait_for(lambda: state.settled(), 120.0)
        doc = dict(default_doc(), name="held")
        state.record(ReplaceDocument(doc, "test"))
        since = lambda: state.published.planning_since_s  # noqa: E731
        assert wait_for(lambda: since() is not None and time.monotonic() - since() > 0.6, 60.0)
        assert slow_mark(tmp_path, doc) is None
        pool.note_overdue()
        assert slow_mark(tmp_path, doc) is not None, "a restart now opens it paused"
        release.set()
        assert wait_for(lambda: state.settled(), 60.0)
        assert "time limit" in state.published.error and slow_mark(tmp_path, doc) is not None
    finally:
        release.set()
        pool.stop()


def test_ids_that_would_share_a_scene_node_or_cannot_be_sent_are_refused_and_others_get_a_node_each(tmp_path):
    app = Playground(default_doc(), tmp_path, port=free_port())
    raw = None
    try:
        raw, handle = connect(app)
        assert wait_for(lambda: app.default_room.state.settled() and raw.has_gizmo(CRATE), 120.0)
        for name, ids in (("clash", ("a.b", "a_b")), ("surrogate", ("\ud800", "b")), ("apart", ("a.b", "a-b"))):
            doc = default_doc()
            doc["name"] = name
            doc["obstacles"][0]["id"], doc["obstacles"][1]["id"] = ids
            (tmp_path / "scenarios" / f"{name}.json").write_text(json.dumps(doc))
        for name in ("clash", "surrogate"):
            app.edits.load_file(handle, name)
            title, body = handle.notes[-1]
            assert title == "Load failed" and "obstacles[" in body and body.isprintable()
        app.edits.load_file(handle, "apart")
        assert wait_for(lambda: app.default_room.state.settled() and app.default_room.state.document()["name"] == "apart", 120.0)
        assert wait_for(lambda: raw.has_gizmo("/objects/obstacle_a_b") and raw.has_gizmo("/objects/obstacle_a-b"), 60.0)
        assert not raw.closed.is_set() and raw.errors == []
    finally:
        if raw is not None:
            raw.close()
        app.stop()


@pytest.mark.parametrize(
    "option",
    [["--allow-origin", "evil.example"], ["--allow-origin", "http://a.example/path"], ["--allow-origin", "ftp://a.example"],
     ["--time-limit", "0"], ["--time-limit", "nan"]],
)
def test_serve_refuses_a_bad_origin_or_time_limit_with_exit_2(tmp_path, option, capsys):
    with pytest.raises(SystemExit) as exited:
        cli_main(["serve", "--workdir", str(tmp_path), *option])
    assert exited.value.code == 2 and option[0] in capsys.readouterr().err
