"""Each browser's own view: drawn from a snapshot, coalesced, played back to the end."""

from __future__ import annotations

import threading

import pytest

from visplan_app.server import wait_for
from visplan_app.views import Views


class Drawn:
    def __init__(self, gate: threading.Event | None = None):
        self.calls = []
        self.gate = gate

    def __call__(self, client_id, view):
        if self.gate is not None:
            self.gate.wait(10.0)
        self.calls.append((client_id, view.t_s, view.playing, dict(view.layers)))


@pytest.fixture
def views():
    drawn = Drawn()
    running = Views(drawn, lambda client_id: 2.0, tick_s=0.02)
    running.start()
    yield running, drawn
    running.stop()


def test_a_new_view_is_drawn_and_a_scrub_redraws_it(views):
    running, drawn = views
    running.add(7)
    assert wait_for(lambda: any(c[0] == 7 for c in drawn.calls), 10.0)
    running.update(7, t_s=1.25)
    assert wait_for(lambda: any(c[:2] == (7, 1.25) for c in drawn.calls), 10.0)
    running.update(7, layers={"field": False})
    assert wait_for(lambda: any(c[0] == 7 and not c[3]["field"] for c in drawn.calls), 10.0)
    running.drop(7)
    assert running.get(7) is None


def test_scrubs_while_drawing_coalesce_into_the_last():
    gate = threading.Event()
    drawn = Drawn(gate)
    running = Views(drawn, lambda client_id: 2.0)
    running.start()
    try:
        running.add(1)
        for t_s in (0.1, 0.2, 0.3, 0.4, 0.5):
            running.update(1, t_s=t_s)
        gate.set()
        assert wait_for(lambda: drawn.calls and drawn.calls[-1][1] == 0.5, 10.0)
        assert len(drawn.calls) <= 2
    finally:
        gate.set()
        running.stop()


def test_playback_advances_and_stops_at_the_end(views):
    running, drawn = views
    running.add(3)
    running.update(3, t_s=1.7, playing=True)
    assert wait_for(lambda: not running.get(3).playing, 10.0)
    assert running.get(3).t_s == pytest.approx(2.0)
    times = [t for cid, t, _, _ in drawn.calls if cid == 3]
    assert times == sorted(times) and len(set(times)) > 2, "it moved through the time in steps"
