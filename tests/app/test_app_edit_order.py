"""A browser's changes are acted on in the order it sent them, with the values they carried
(app/panels.py EditQueue): viser's thread pool would run the callbacks of two controls in no
set order, and a callback reading its control late could find a value a redraw had put back."""

from __future__ import annotations

from tests.app.test_app_hostile import connect, default_doc
from tests.browser.rawclient import RawClient
from tests.browser.support import free_port
from visplan_app.server import Playground, wait_for


def test_a_preset_press_then_a_slider_edit_leave_the_slider_s_value(tmp_path):
    app = Playground(default_doc(), tmp_path, port=free_port())
    raw = None
    try:
        raw, _ = connect(app)
        assert wait_for(lambda: app.default_room.state.settled() and {"Load preset", "Gain k"} <= set(raw.controls), 120.0)
        for k in range(8):
            gain = round(1.05 + 0.1 * k, 2)
            raw.set_control("Load preset", True)
            raw.set_control("Gain k", gain)
            assert raw.socket.ping().wait(30.0)
            assert wait_for(lambda g=gain: app.default_room.state.settled() and app.default_room.state.document()["planner"]["gain"] == g, 60.0), (
                f"round {k}: the preset, pressed first, undid the gain {gain} sent after it"
            )
    finally:
        if raw is not None:
            raw.close()
        app.stop()


def test_a_change_made_before_the_page_has_said_its_room_is_made_in_that_room(tmp_path):
    """A page shows its controls while the server waits for its address (seconds, for a page
    slow to answer): a change made meanwhile waits for the browser's room instead of being lost."""
    app = Playground(default_doc(), tmp_path, port=free_port())
    raw = RawClient(app.port, "?room=late", hold_query=True)
    try:
        assert wait_for(lambda: "Gain k" in raw.controls and raw.held, 60.0)
        panel = next(p for p in app.panels.values() if p.client.client_id is not None)
        assert panel.room is None, "the browser is in no room until its page has said which"
        raw.set_control("Gain k", 1.35)
        assert raw.socket.ping().wait(30.0)
        raw.answer_query()
        late = app.room("late").state
        assert wait_for(lambda: late.settled() and late.document()["planner"]["gain"] == 1.35, 60.0), late.document()["planner"]
        assert app.default_room.state.document()["planner"]["gain"] != 1.35
    finally:
        raw.close()
        app.stop()
