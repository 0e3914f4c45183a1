"""The planner pool without a browser: coalescing, order, faults, invalid edits, autosave,
drag previews and their refinement, undo, and rooms that do not wait for each other."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.plan import ObjectRef, compute_plan
from visplan_app.server import initial_document, wait_for
from visplan_app.state import MoveObject, PlaygroundState, Redo, SetBaseline, SetValue, Undo, obstacle_frames
from visplan_app.worker import Autosaver, PlannerPool, Update, preview_horizon_s


class RecordingView:
    """Collects what the pool publishes, with the room's error at that moment."""

    def __init__(self):
        self.updates: list[tuple[PlaygroundState, Update, str | None]] = []
        self.lock = threading.Lock()

    def publish(self, state: PlaygroundState, update: Update) -> None:
        with self.lock:
            self.updates.append((state, update, state.published.error))


class GatedCompute:
    """Wraps the real planner: counts calls, can hold them at a gate, can be made to fail."""

    def __init__(self):
        self.calls: list[dict] = []
        self.horizons: list[float | None] = []
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()
        self.fail = False

    def __call__(self, doc: dict, version: int, previous=None, horizon_s=None):
        self.calls.append(doc)
        self.horizons.append(horizon_s)
        self.entered.set()
        self.gate.wait(30.0)
        if self.fail:
            raise RuntimeError("forced fault")
        return compute_plan(doc, version, previous, horizon_s=horizon_s)


@pytest.fixture
def doc() -> dict:
    return scenario_to_dict(load_bundled_scenario("default"))


def start_pool(view, compute, *states, **options) -> PlannerPool:
    pool = PlannerPool(view, compute, **options)
    pool.start()
    for state in states:
        pool.attach(state)
    return pool


@pytest.fixture
def running(doc, tmp_path):
    state = PlaygroundState(doc, tmp_path)
    view = RecordingView()
    compute = GatedCompute()
    pool = start_pool(view, compute, state, workers=1)
    assert wait_for(lambda: state.published.plans_done == 1, 120.0)
    yield state, view, compute, pool
    compute.gate.set()
    pool.stop()


def settled(state: PlaygroundState) -> bool:
    return state.settled()


def _crate_moves(doc: dict, n: int, final_last: bool = True) -> list[MoveObject]:
    frames = obstacle_frames(doc)
    key = doc["obstacles"][0]["id"]
    ox, oy = frames[key].origin_xy
    return [
        MoveObject(ObjectRef("obstacle", key), (ox + 0.004 * i, oy, 0.0), 0.0, final_last and i == n)
        for i in range(1, n + 1)
    ]


def test_a_burst_of_drag_events_is_planned_once_with_the_last_pose(running, doc):
    state, view, compute, worker = running
    compute.gate.clear()
    compute.entered.clear()
    moves = _crate_moves(doc, 40)
    state.record(moves[0])
    assert compute.entered.wait(30.0)
    for move in moves[1:]:
        state.record(move)
    calls_before = len(compute.calls)
    compute.gate.set()
    assert wait_for(lambda: settled(state), 120.0)
    # One plan for the first event (already running), one for the 39 that queued behind it.
    assert len(compute.calls) == calls_before + 1
    centroid = shapely.Polygon(state.doc["obstacles"][0]["polygon"]).centroid
    assert (centroid.x, centroid.y) == pytest.approx(moves[-1].position[:2], abs=1e-9)
    assert state.published.plan.scenario.obstacles[0].polygon == tuple(
        tuple(p) for p in state.doc["obstacles"][0]["polygon"]
    )


def test_edits_apply_in_arrival_order(running):
    state, view, compute, worker = running
    compute.gate.clear()
    compute.entered.clear()
    state.record(SetValue(("planner", "gain"), 1.5))
    assert compute.entered.wait(30.0)
    for gain in (0.7, 1.2, 0.9):
        state.record(SetValue(("planner", "gain"), gain))
    compute.gate.set()
    assert wait_for(lambda: settled(state), 120.0)
    assert state.doc["planner"]["gain"] == 0.9
    assert state.published.plan.scenario.planner.gain == 0.9


def test_a_failing_replan_is_reported_and_the_worker_goes_on(running):
    state, view, compute, worker = running
    good = state.published.plan
    compute.fail = True
    state.record(SetValue(("planner", "gain"), 1.1))
    assert wait_for(lambda: state.published.faults == 1, 60.0)
    assert "forced fault" in state.published.error
    assert state.published.plan is good, "the last valid plan stays"
    assert view.updates[-1][2] == state.published.error
    assert worker.is_alive()
    compute.fail = False
    state.record(SetValue(("planner", "gain"), 1.2))
    assert wait_for(lambda: state.published.error is None and state.published.plan.scenario.planner.gain == 1.2, 120.0)


def test_an_invalid_edit_names_its_object_and_keeps_the_last_plan(running, doc):
    state, view, compute, worker = running
    good = state.published.plan
    obstacle = doc["obstacles"][0]
    inside = np.mean(np.asarray(obstacle["polygon"]), axis=0)
    poi = doc["pois"][0]
    state.record(MoveObject(ObjectRef("poi", poi["id"]), (inside[0], inside[1], 1.0), 0.0, True))
    assert wait_for(lambda: state.published.error is not None, 60.0)
    assert state.published.error_target == ObjectRef("poi", poi["id"])
    assert f"PoI {poi['id']!r} position" in state.published.error
    assert state.published.plan is good


def test_an_inadmissible_goal_is_shown_on_the_goal(running):
    state, view, compute, worker = running
    # The goal straight behind the drone's view of the PoI: facing away from it.
    goal = list(state.doc["goal"])
    goal[3] = goal[3] + np.pi
    state.record(SetValue(("goal",), goal))
    assert wait_for(lambda: state.published.error is not None, 60.0)
    assert state.published.error_target == ObjectRef("goal")
    assert "goal" in state.published.error


def test_every_loadable_edit_is_autosaved_and_resumed(running, tmp_path):
    state, view, compute, worker = running
    state.record(SetValue(("planner", "gain"), 0.8))
    assert wait_for(lambda: settled(state), 120.0)
    saved = json.loads((tmp_path / "autosave.json").read_text())
    assert saved["planner"]["gain"] == 0.8
    resumed, source = initial_document(None, tmp_path)
    assert resumed == saved and source.endswith("autosave.json")


def test_a_broken_autosave_falls_back_to_the_default(tmp_path):
    (tmp_path / "autosave.json").write_text("{not json")
    doc, source = initial_document(None, tmp_path)
    assert doc == scenario_to_dict(load_bundled_scenario("default"))
    assert "default" in source


def test_baseline_is_added_after_the_plan_and_marks_violations(running):
    state, view, compute, worker = running
    state.record(SetBaseline("naive"))
    assert wait_for(lambda: state.published.plan.baseline is not None, 120.0)
    run = state.published.plan.baseline
    assert run.planner == "naive"
    assert run.violated.shape == (len(run.p_world),)
    state.record(SetBaseline(None))
    assert wait_for(lambda: state.published.plan.baseline is None, 120.0)


def test_an_unplannable_start_is_shown_and_can_be_fixed(doc, tmp_path):
    """A scenario that loads but cannot be planned (an autosave, say) still opens for editing."""
    bad = json.loads(json.dumps(doc))
    bad["goal"][3] += np.pi
    state = PlaygroundState(bad, tmp_path)
    view = RecordingView()
    pool = start_pool(view, compute_plan, state, workers=1)
    try:
        assert wait_for(lambda: state.published.error is not None, 120.0)
        assert state.published.plan is None and state.published.error_target == ObjectRef("goal")
        assert view.updates[0][1].scene, "the objects are drawn so that they can be fixed"
        state.record(SetValue(("goal",), doc["goal"]))
        assert wait_for(lambda: state.published.plan is not None and state.published.error is None, 120.0)
    finally:
        pool.stop()


class StubPlan:
    """Just what the worker reads of a plan; the planner itself is not under test here."""

    def __init__(self, doc: dict, version: int):
        self.doc = doc
        self.version = version
        self.baseline = None
        self.duration_s = 1.0
        self.final = True


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(gains=st.lists(st.floats(0.1, 3.0), min_size=1, max_size=30), pauses=st.lists(st.booleans(), max_size=30))
def test_any_burst_ends_in_its_last_edit_planned_in_order(tmp_path, doc, gains, pauses):
    calls: list[tuple[int, float]] = []

    def stub(d: dict, version: int, previous=None, horizon_s=None) -> StubPlan:
        calls.append((version, d["planner"]["gain"]))
        return StubPlan(d, version)

    state = PlaygroundState(doc, tmp_path)
    worker = start_pool(RecordingView(), stub, state, workers=1)
    try:
        for gain, pause in zip(gains, pauses + [False] * len(gains)):
            state.record(SetValue(("planner", "gain"), gain))
            if pause:
                wait_for(lambda: settled(state), 10.0, 0.001)
        assert wait_for(lambda: settled(state), 30.0, 0.001)
    finally:
        worker.stop()
    assert state.doc["planner"]["gain"] == gains[-1]
    assert state.published.plan.doc["planner"]["gain"] == gains[-1]
    versions = [version for version, _ in calls]
    assert versions == sorted(set(versions)), "each document version is planned once, in order"
    assert len(calls) <= len(gains) + 1


def test_an_edit_of_a_vanished_object_is_dropped_and_the_worker_goes_on(running):
    state, view, compute, worker = running
    state.record(MoveObject(ObjectRef("mission", "3"), (0.0, 0.0, 1.0), 0.0, True))
    state.record(MoveObject(ObjectRef("obstacle", "no-such-obstacle"), (0.0, 0.0, 0.0), 0.0, True))
    state.record(SetValue(("planner", "gain"), 1.3))
    assert wait_for(lambda: settled(state) and state.published.plan.scenario.planner.gain == 1.3, 120.0)
    assert worker.is_alive()


def test_a_drag_is_previewed_then_refined_to_the_same_flight_when_the_mouse_rests(running, doc):
    state, view, compute, worker = running
    full_before = state.published.plan
    # A budget no whole flight fits in, however quickly this machine plans the default one.
    worker.preview_budget_s = 1e-3
    assert preview_horizon_s(full_before, worker.preview_budget_s) is not None, "the flight needs a preview"
    move = _crate_moves(doc, 1, final_last=False)[0]
    state.record(move)
    assert wait_for(lambda: state.published.plan.version > full_before.version, 60.0)
    preview = state.published.plan
    assert not preview.final and preview.duration_s < full_before.duration_s
    assert wait_for(lambda: state.published.plan.final and state.published.plan.version == preview.version, 60.0)
    refined = state.published.plan
    assert compute.horizons[-2] is not None and compute.horizons[-1] is None
    # The preview is the first part of the very flight the refinement plans.
    assert np.array_equal(refined.state[: len(preview.state)], preview.state)
    kinds = {kind for kind, _ in state.published.latency_s}
    assert {"preview", "refined"} <= kinds


def test_undo_restores_the_previous_plan_exactly_and_redo_the_edit(running):
    state, view, compute, worker = running
    before_doc = state.document()
    before = state.published.plan
    state.record(SetValue(("planner", "gain"), 1.7))
    assert wait_for(lambda: settled(state) and state.published.plan.scenario.planner.gain == 1.7, 120.0)
    edited = state.published.plan
    state.record(Undo())
    assert wait_for(lambda: settled(state) and state.published.plan.scenario.planner.gain != 1.7, 120.0)
    undone = state.published.plan
    assert state.document() == before_doc
    assert np.array_equal(undone.state, before.state) and np.array_equal(undone.input, before.input)
    for name in before.margins:
        assert np.array_equal(undone.margins[name], before.margins[name])
    state.record(Redo())
    assert wait_for(lambda: settled(state) and state.published.plan.scenario.planner.gain == 1.7, 120.0)
    assert np.array_equal(state.published.plan.state, edited.state)


def test_a_whole_drag_is_one_undo_step(running, doc):
    state, view, compute, worker = running
    before = state.document()
    for move in _crate_moves(doc, 8):
        state.record(move)
    assert wait_for(lambda: settled(state), 120.0)
    assert state.document() != before
    state.record(Undo())
    assert wait_for(lambda: settled(state) and state.document() == before, 120.0)
    state.record(Undo())
    assert wait_for(lambda: settled(state), 120.0)
    assert state.document() == before, "nothing older to undo: the document stays"


def test_a_slow_room_does_not_hold_up_another(doc, tmp_path):
    slow_doc = json.loads(json.dumps(doc))
    slow_doc["name"] = "slow"
    release = threading.Event()
    slow_started = threading.Event()

    def compute(d, version, previous=None, horizon_s=None):
        if d["name"] == "slow" and version > 1:
            slow_started.set()
            release.wait(60.0)
        return compute_plan(d, version, previous, horizon_s=horizon_s)

    slow = PlaygroundState(slow_doc, tmp_path / "slow")
    quick = PlaygroundState(doc, tmp_path / "quick")
    pool = start_pool(RecordingView(), compute, slow, quick, workers=2)
    try:
        assert wait_for(lambda: settled(slow) and settled(quick), 120.0)
        slow.record(SetValue(("planner", "gain"), 1.4))
        assert slow_started.wait(30.0)
        quick.record(SetValue(("planner", "gain"), 1.3))
        assert wait_for(lambda: settled(quick), 120.0)
        assert quick.published.plan.scenario.planner.gain == 1.3
        assert not slow.settled(), "the quick room was planned while the slow one was still planning"
    finally:
        release.set()
        pool.stop()


def test_preview_horizon_follows_the_last_full_plan(running):
    state, view, compute, worker = running
    plan = state.published.plan
    assert preview_horizon_s(None, 0.03) is None
    assert preview_horizon_s(plan, 1e3 * plan.plan_ms) is None, "a budget the whole flight fits in needs no preview"
    short = preview_horizon_s(plan, 0.0)
    assert short is not None and short == pytest.approx(25 * plan.scenario.planner.dt)


def test_the_autosave_writer_keeps_only_the_newest_document_and_the_room_settles_after_it(doc, tmp_path):
    """A write is slow (a disc flush): documents that came meanwhile are written as the newest
    alone, and the room counts as settled only once that one is on disc."""
    state = PlaygroundState(doc, tmp_path)
    state.pending.clear()
    state.published.final_version = state.doc_version
    written: list[float] = []
    entered, release = threading.Event(), threading.Event()

    def write(room: PlaygroundState, document: dict) -> None:
        entered.set()
        release.wait(30.0)
        written.append(document["planner"]["gain"])

    writer = Autosaver(write)
    writer.start()
    try:
        writer.put(state, {**doc, "planner": {**doc["planner"], "gain": 0.1}})
        assert entered.wait(30.0)
        for gain in (0.2, 0.3, 0.4):
            writer.put(state, {**doc, "planner": {**doc["planner"], "gain": gain}})
        assert not state.settled()
        release.set()
        assert wait_for(state.settled, 30.0)
        assert written == [0.1, 0.4]
        writer.put(state, {**doc, "planner": {**doc["planner"], "gain": 0.5}})
    finally:
        writer.stop()
    assert written[-1] == 0.5, "stop writes what is still due"
    assert state.settled()
