"""The app tests' shared fixture: a playground on a bundled scenario, its first plan settled."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.browser.support import free_port
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.server import Playground, wait_for


@contextmanager
def settled_playground(workdir: Path, scenario: str = "default") -> Iterator[Playground]:
    """A playground on the bundled ``scenario`` in ``workdir``, once its first plan is settled;
    stopped on leaving."""
    playground = Playground(scenario_to_dict(load_bundled_scenario(scenario)), workdir, port=free_port())
    try:
        assert wait_for(lambda: playground.default_room.state.settled(), 120.0)
        yield playground
    finally:
        playground.stop()


@pytest.fixture
def app(tmp_path) -> Iterator[Playground]:
    """A playground on the default scenario (a module may define its own ``app``)."""
    with settled_playground(tmp_path) as playground:
        yield playground
