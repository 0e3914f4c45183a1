"""Rooms in headless chromium: a teacher's room, a follower, a fork, undo with Ctrl+Z.

One server and two pages for the whole module: the teacher at ``/?room=teacher`` and a student
at ``/?room=student&follow=teacher``, with the default room left alone as the "other room".
Tests run in file order: the follower watches, then forks, then the teacher undoes.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.browser.support import BROWSER_TESTS, canvas_pixels, changed_fraction, free_port, open_session, wait_until
from visplan_app.plan import ObjectRef
from visplan_app.server import start_playground, wait_for

pytestmark = BROWSER_TESTS


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    playground = start_playground(None, "127.0.0.1", free_port(), tmp_path_factory.mktemp("workdir"))
    assert wait_for(lambda: playground.default_room.state.settled(), 120.0), playground.default_room.state.published.error
    yield playground
    playground.stop()


@pytest.fixture(scope="module")
def pages(app, browser):
    errors: list[str] = []
    teacher = open_session(app, browser, errors, settle_ms=1000, query="?room=teacher")
    student = open_session(app, browser, errors, settle_ms=1000, query="?room=student&follow=teacher")
    yield teacher, student, errors
    teacher[0].close()
    student[0].close()


def _click(page, label: str) -> None:
    # A dispatched click: with two software-rendered pages on two cores, waiting for a button
    # to hold still on screen (what a pointer click waits for) can take longer than a test may.
    page.get_by_role("button", name=label, exact=True).dispatch_event("click")


def _open_objects(page) -> None:
    if not page.get_by_role("button", name="Add obstacle", exact=True).count():
        page.get_by_text("Objects", exact=True).first.dispatch_event("click")
        assert wait_until(page, lambda: page.get_by_role("button", name="Add obstacle", exact=True).count() == 1, 20.0)


def test_the_address_puts_each_page_in_its_room(app, pages):
    (teacher_page, teacher), (student_page, student), errors = pages
    assert app.panels[teacher.client_id].room.name == "teacher"
    panel = app.panels[student.client_id]
    assert panel.room.name == "teacher" and panel.following and panel.home == "student"
    assert wait_until(student_page, lambda: student_page.get_by_text("Following room", exact=False).count() >= 1, 20.0)
    assert student_page.get_by_role("button", name="Fork into my room", exact=True).is_visible()
    _open_objects(student_page)
    assert student_page.get_by_role("button", name="Add obstacle", exact=True).is_disabled()
    assert all(handle.disabled for handle in app.panels[student.client_id].gui.editing)
    assert errors == []


def test_a_follower_sees_the_teachers_edit_and_the_other_room_does_not(app, pages):
    (teacher_page, teacher), (student_page, student), errors = pages
    room = app.room("teacher")
    other_plan, other_doc = app.default_room.state.published.plan, app.default_room.state.document()
    before_student = canvas_pixels(student_page)
    _open_objects(teacher_page)
    _click(teacher_page, "Add obstacle")
    assert wait_until(teacher_page, lambda: room.state.settled() and len(room.state.document()["obstacles"]) == len(other_doc["obstacles"]) + 1, 60.0)
    student_panel = app.panels[student.client_id]
    assert wait_until(student_page, lambda: student_panel.drawn_plan is room.state.published.plan, 30.0)
    assert ObjectRef("obstacle", "obstacle1") in student_panel.scene.gizmos
    assert wait_until(student_page, lambda: changed_fraction(before_student, canvas_pixels(student_page)) > 0.002, 20.0)
    assert app.default_room.state.published.plan is other_plan and app.default_room.state.document() == other_doc
    assert errors == []


def test_a_fork_is_the_students_own_room_afterwards(app, pages):
    (teacher_page, teacher), (student_page, student), errors = pages
    teacher_room = app.room("teacher")
    _click(student_page, "Fork into my room")
    student_room = app.room("student")
    assert wait_until(
        student_page, lambda: student_room.state.settled() and student_room.state.document() == teacher_room.state.document(), 60.0
    )
    panel = app.panels[student.client_id]
    assert panel.room is student_room and not panel.following
    assert wait_until(student_page, lambda: student_page.url.endswith("/?room=student"), 20.0), "the address names the room"
    forked = student_room.state.document()
    _click(teacher_page, "Add obstacle")
    assert wait_until(teacher_page, lambda: teacher_room.state.settled() and len(teacher_room.state.document()["obstacles"]) == len(forked["obstacles"]) + 1, 60.0)
    assert student_room.state.document() == forked
    assert wait_until(student_page, lambda: student_page.get_by_role("button", name="Add obstacle", exact=True).is_enabled(), 20.0)
    assert errors == []


def test_ctrl_z_restores_the_previous_plan_exactly(app, pages):
    (teacher_page, teacher), _, errors = pages
    room = app.room("teacher")
    assert wait_until(teacher_page, lambda: room.state.settled(), 60.0)
    before, before_doc = room.state.published.plan, room.state.document()
    _open_objects(teacher_page)
    _click(teacher_page, "Add obstacle")
    assert wait_until(teacher_page, lambda: room.state.settled() and room.state.document() != before_doc, 60.0)
    edited = room.state.published.plan
    teacher_page.mouse.click(40, 700)
    teacher_page.keyboard.press("Control+z")
    assert wait_until(teacher_page, lambda: room.state.settled() and room.state.document() == before_doc, 60.0)
    undone = room.state.published.plan
    assert undone is not before, "planned again from the restored document"
    assert np.array_equal(undone.state, before.state) and np.array_equal(undone.input, before.input)
    assert all(np.array_equal(undone.margins[name], before.margins[name]) for name in before.margins)
    _click(teacher_page, "Redo")
    assert wait_until(teacher_page, lambda: room.state.settled() and room.state.document() != before_doc, 60.0)
    assert np.array_equal(room.state.published.plan.state, edited.state)
    assert errors == []
