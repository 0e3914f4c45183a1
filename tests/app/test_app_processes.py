"""Plans and baselines in planner processes: a plan far past the time limit (nine 1,000-vertex
stars, whatever kernel flies it: the planner processes fork from a server that keeps the
environment it started with) in one room yields to an edit and to the time limit while a browser in another room scrubs (within 200 ms, as the issue asks); a
geometry build that no step check reaches is stopped at the limit; a baseline never holds up
the plan of the next edit and is given up for it; a planner process killed from outside is
reported and replaced."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import time
from collections.abc import Iterator

import numpy as np
import pytest

from tests.app.test_app_bounded import stars_doc
from tests.app.test_app_hostile import Handle, connect, default_doc
from tests.browser.support import free_port
from visplan.scenario import ScenarioError
from visplan_app.panels import status_text
from visplan_app.plan import InvalidEdit, ObjectRef, parse_document
from visplan_app.processes import ChildFailed, PlanProcesses
from visplan_app.server import Playground, wait_for
from visplan_app.state import SLOW_MARK, PlaygroundState, ReplaceDocument, SetBaseline, SetValue
from visplan_app.worker import PlannerPool

#: The issue's bound on a timeline scrub while another room plans (s).
SCRUB_BOUND_S = 0.2


def star_doc(stars: int = 9, vertices: int = 1000) -> dict:
    """The default scenario with its obstacles replaced by ``stars`` star polygons of
    ``vertices`` vertices each, in a row behind the PoI (the loader takes them; their
    occlusion-free regions take many seconds to build)."""
    doc = default_doc()
    doc["name"] = "stars"
    k = np.arange(vertices)
    radius_m = np.where(k % 2 == 0, 0.3, 0.15)
    angle_rad = 2.0 * np.pi * k / vertices
    doc["obstacles"] = [
        {
            "id": f"star{i}",
            "polygon": np.column_stack(
                [-3.4 + 0.85 * i + radius_m * np.cos(angle_rad), 3.6 + radius_m * np.sin(angle_rad)]
            ).round(5).tolist(),
        }
        for i in range(stars)
    ]
    return doc


def scrub(app: Playground, handle: Handle, t_s: float) -> float:
    """Set a browser's timeline to ``t_s``; the seconds until it is drawn."""
    panel = app.panels[handle.client_id]
    started = time.monotonic()
    app.edits.set_time(panel.client, t_s)
    assert wait_for(lambda: panel.drawn_t_s == t_s, 30.0, 0.001)
    return time.monotonic() - started


def scrub_while(app: Playground, handle: Handle, planning: PlaygroundState, count: int) -> list[float]:
    """Up to ``count`` scrubs of ``handle``'s room, each begun and drawn while ``planning`` plans."""
    published = planning.published
    duration_s = app.panels[handle.client_id].room.state.published.plan.duration_s
    answered = []
    for i in range(count):
        if published.planning_since_s is None:
            break
        t_s = round((0.1 + 0.08 * (i % 10)) * duration_s + 0.001 * i, 3)
        answered_s = scrub(app, handle, t_s)
        if published.planning_since_s is None:
            break
        answered.append(answered_s)
    return answered


class Quiet:
    def publish(self, state, update) -> None:
        pass


@contextlib.contextmanager
def planned_room(tmp_path, **options) -> Iterator[tuple[PlaygroundState, PlannerPool]]:
    """A room of the default scenario planned by a pool of its own (in planner processes), its
    first plan done."""
    state = PlaygroundState(default_doc(), tmp_path)
    pool = PlannerPool(Quiet(), workers=1, **options)
    pool.start()
    pool.attach(state)
    try:
        assert wait_for(state.settled, 120.0)
        yield state, pool
    finally:
        pool.stop()


def planning_for(state: PlaygroundState, seconds: float) -> bool:
    since = state.published.planning_since_s
    return since is not None and time.monotonic() - since > seconds


@pytest.mark.slow
@pytest.mark.alone
def test_an_endless_plan_yields_to_an_edit_and_to_the_time_limit_while_another_room_scrubs(tmp_path):
    app = Playground(default_doc(), tmp_path, port=free_port(), time_limit_s=1.5)
    editor = watcher = None
    try:
        editor, _ = connect(app)
        watcher, watcher_handle = connect(app, "?room=other")
        room_a, room_b = app.default_room.state, app.room("other").state
        assert app.panels[watcher_handle.client_id].room.state is room_b
        assert wait_for(lambda: room_a.settled() and room_b.settled(), 120.0)
        scrubs = []

        room_a.record(ReplaceDocument(stars_doc(), "test"))
        assert wait_for(lambda: planning_for(room_a, 0.3), 60.0)
        (working,), _ = app.pool.processes.pids()
        scrubs += scrub_while(app, watcher_handle, room_a, 10)
        room_a.record(ReplaceDocument(default_doc(), "test"))
        assert wait_for(lambda: room_a.settled() and room_a.published.plan.scenario.name == "default", 60.0)
        assert room_a.published.error is None and not (tmp_path / SLOW_MARK).exists()
        assert working not in sum(app.pool.processes.pids(), []), "the endless plan's process was killed"

        room_a.record(ReplaceDocument(stars_doc(), "test"))
        assert wait_for(lambda: planning_for(room_a, 0.3), 60.0)
        scrubs += scrub_while(app, watcher_handle, room_a, 10)
        assert wait_for(lambda: room_a.settled(), 60.0)
        assert "time limit of 1.5 s" in room_a.published.error and room_a.published.plan.scenario.name == "default"
        assert (tmp_path / SLOW_MARK).is_file()

        ms = 1e3 * np.array(scrubs)
        print(f"\n{len(ms)} scrubs of room B while room A planned: p50 {np.median(ms):.1f} ms, "
              f"p95 {np.percentile(ms, 95):.1f} ms, max {ms.max():.1f} ms")
        assert len(scrubs) >= 15, "the scrubs ran while the plan did"
        assert max(scrubs) < SCRUB_BOUND_S
    finally:
        for client in (editor, watcher):
            if client is not None:
                client.close()
        app.stop()


@pytest.mark.slow
@pytest.mark.alone
def test_a_geometry_build_past_the_time_limit_is_stopped_and_the_server_answers(tmp_path):
    doc = star_doc()
    parse_document(doc)  # the loader takes it
    limit_s = 2.0
    app = Playground(default_doc(), tmp_path, port=free_port(), time_limit_s=limit_s)
    watcher = None
    try:
        watcher, handle = connect(app)
        state = app.default_room.state
        assert wait_for(state.settled, 120.0)
        state.record(ReplaceDocument(doc, "test"))
        assert wait_for(lambda: state.published.planning_since_s is not None, 30.0, 0.001)
        since_s = state.published.planning_since_s
        assert wait_for(state.settled, 60.0, 0.005)
        stopped_after_s = time.monotonic() - since_s
        print(f"\nnine 1,000-vertex stars: the room was free {stopped_after_s:.2f} s after its plan began (limit {limit_s:g} s)")
        assert "time limit of 2 s" in state.published.error
        assert stopped_after_s < limit_s + 1.0
        assert scrub(app, handle, 1.0) < SCRUB_BOUND_S
        state.record(ReplaceDocument(default_doc(), "test"))
        assert wait_for(lambda: state.settled() and state.published.error is None, 60.0)
        assert state.published.plan.scenario.name == "default"
    finally:
        if watcher is not None:
            watcher.close()
        app.stop()


@pytest.mark.slow
def test_a_final_edit_gives_up_a_geometry_build_at_once(tmp_path):
    with planned_room(tmp_path, time_limit_s=600.0) as (state, pool):
        state.record(ReplaceDocument(star_doc(), "test"))
        assert wait_for(lambda: planning_for(state, 0.5), 60.0)
        (working,), _ = pool.processes.pids()
        state.record(SetValue(("planner", "gain"), 1.2))
        # Had the build gone on, its process would have been given back, not killed.
        assert wait_for(lambda: working not in sum(pool.processes.pids(), []), 60.0), "the build was given up"
        # The newest document is planned: the edit is taken once the killed run has handed back.
        assert wait_for(lambda: state.doc["planner"]["gain"] == 1.2 and planning_for(state, 0.0), 30.0)
        assert not (tmp_path / SLOW_MARK).exists()


@pytest.mark.slow
def test_a_baseline_never_holds_up_the_next_plan_and_a_newer_edit_gives_it_up(tmp_path):
    app = Playground(default_doc(), tmp_path, port=free_port())
    client = None
    try:
        client, handle = connect(app)
        state = app.default_room.state
        panel = app.panels[handle.client_id]
        assert wait_for(state.settled, 120.0)
        state.record(SetBaseline("occmpc"))
        assert wait_for(lambda: state.published.baseline_running is not None, 60.0)
        first_run = state.published.baseline_running
        assert first_run[0] == "occmpc"
        assert wait_for(lambda: "computing baseline occmpc..." in panel.gui.status.content, 30.0)
        assert "planning..." not in panel.gui.status.content
        (working, *_), _ = app.pool.processes.pids()

        state.record(SetValue(("planner", "gain"), 1.3))
        assert wait_for(lambda: state.settled() and state.published.plan.scenario.planner.gain == 1.3, 60.0)
        assert state.published.plan.baseline is None, "the edit's plan came before any baseline finished"
        # The first run was given up (its process killed) and one for the new plan begun.
        assert wait_for(lambda: (state.published.baseline_running or first_run)[1] > first_run[1], 30.0)
        assert working not in sum(app.pool.processes.pids(), [])
        assert state.published.error is None

        state.record(SetBaseline(None))
        assert wait_for(lambda: state.published.baseline_running is None, 30.0)
        assert wait_for(lambda: "computing baseline" not in panel.gui.status.content, 30.0)
        assert state.published.plan.baseline is None and state.published.error is None
    finally:
        if client is not None:
            client.close()
        app.stop()


@pytest.mark.slow
def test_a_planner_process_killed_from_outside_is_reported_and_replaced(tmp_path):
    with planned_room(tmp_path) as (state, pool):
        state.record(ReplaceDocument(stars_doc(), "test"))
        assert wait_for(lambda: planning_for(state, 0.3), 60.0)
        (working,), idle = pool.processes.pids()
        os.kill(working, signal.SIGKILL)
        assert wait_for(state.settled, 30.0)
        assert state.published.faults == 1
        assert state.published.error.startswith("re-plan failed (ChildDied): the planner process died (signal SIGKILL)")
        assert state.published.plan.scenario.name == "default", "the last valid plan stays"
        assert wait_for(lambda: len(pool.processes.pids()[1]) == pool.processes.size, 30.0), "it was replaced"
        assert working not in pool.processes.pids()[1] and set(idle) <= set(pool.processes.pids()[1])
        edited = default_doc()
        edited["planner"]["gain"] = 1.2
        state.record(ReplaceDocument(edited, "test"))
        assert wait_for(lambda: state.settled() and state.published.error is None, 60.0)
        assert state.published.plan.scenario.planner.gain == 1.2
        assert pool.is_alive()


def test_a_failure_in_a_planner_process_names_its_exception_and_an_invalid_edit_its_object():
    with PlanProcesses(1) as processes:
        doc = default_doc()
        doc["pois"][0]["position"] = [0.0, 0.6, 1.0]  # inside the crate
        with pytest.raises(InvalidEdit) as invalid:
            processes.compute_plan(doc, 1)
        assert invalid.value.target == ObjectRef("poi", "tag0") and "PoI 'tag0'" in str(invalid.value)
        with pytest.raises(ScenarioError, match="unknown planner"):
            processes.run_baseline(parse_document(default_doc()), "no-such-planner")
        # A scenario the caller cannot have built (visplan.simulate refuses one that is not a
        # Scenario as bad input): a bug in the child, not an input.
        broken = dataclasses.replace(parse_document(default_doc()), planner=None)  # type: ignore[arg-type]
        with pytest.raises(ChildFailed) as failed:
            processes.run_baseline(broken, "naive")
        assert failed.value.kind == "AttributeError" and "NoneType" in str(failed.value)
        assert len(sum(processes.pids(), [])) == 1, "a failure leaves the process serving"
        plan = processes.compute_plan(default_doc(), 2)
        assert plan.final and plan.version == 2


def test_the_status_counts_a_baseline_run_against_its_own_limit():
    text = status_text(None, None, time_limit_s=10.0, baseline_s=("occmpc", 3.25), baseline_limit_s=300.0)
    assert "computing baseline occmpc... 3.2 s** (given up at 300 s)" in text and "planning..." not in text
    both = status_text(None, None, planning_s=0.5, time_limit_s=10.0, baseline_s=("naive", 1.0), baseline_limit_s=300.0)
    assert "planning... 0.5 s** (given up at 10 s)" in both and "computing baseline naive... 1.0 s" in both
