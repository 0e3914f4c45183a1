"""Shared test setup: hypothesis profiles, the bundled scenarios, a minimal scenario dict, and
what keeps the suite right when pytest-xdist runs it in several processes.

Hypothesis runs without deadlines (speed belongs to the benchmarks) and, under ``CI``,
with more examples and a fixed seed so that a failure reproduces.

In parallel (``-n auto --dist loadgroup``, the configured default), the tests that share a
module-scoped fixture run in one worker, so that it is built once, and so do all the browser
tests, so that one chromium at a time draws the pixels they measure; every other test goes to
whichever worker is free. A test marked ``alone`` (it bounds a time, or a race that other work
on the machine would skew) runs while no other worker runs a test, and no other test starts
until it ends: a shared lock for every test, an exclusive one for those.
"""

from __future__ import annotations

import copy
import fcntl
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings

from visplan.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIO_DIR = ROOT / "assets" / "scenarios"

MINIMAL_SCENARIO: dict[str, Any] = {
    "format": "visplan-scenario",
    "version": 1,
    "workspace": {"min": [-4.0, -4.0, 0.0], "max": [4.0, 4.0, 2.5]},
    "input_bounds": [0.5, 0.5, 0.2, 0.3],
    "standoff": 0.3,
    "obstacles": [
        {"id": "box", "polygon": [[0.5, -0.5], [1.5, -0.5], [1.5, 0.5], [0.5, 0.5]]}
    ],
    "pois": [{"id": "tag0", "position": [3.0, 0.0, 1.0]}],
    "start": [-3.0, 2.5, 1.0, -0.4],
    "goal": [2.0, 2.5, 1.2, -0.6],
}
"""The least a scenario file must say; everything else takes its default."""


def pytest_configure(config: pytest.Config) -> None:
    # crazyflow (tests/test_fly.py) needs scipy's array API mode, set before scipy is imported.
    os.environ.setdefault("SCIPY_ARRAY_API", "1")
    settings.register_profile("dev", max_examples=25, deadline=None)
    settings.register_profile("ci", max_examples=150, deadline=None, derandomize=True)
    settings.load_profile("ci" if os.environ.get("CI") else "dev")


_SHARED_SCOPES = ("class", "module", "package")
_LOCK_DIR = pytest.StashKey[Path]()


def _xdist_group(item: pytest.Item) -> str | None:
    """The worker group a test joins: ``browser``, its module's when it uses a fixture shared
    beyond one test (built once per worker that runs any of its users), else none."""
    if item.get_closest_marker("browser"):
        return "browser"
    fixtures = getattr(item, "_fixtureinfo", None)
    if fixtures is not None and any(d.scope in _SHARED_SCOPES for defs in fixtures.name2fixturedefs.values() for d in defs):
        return item.nodeid.split("::")[0]
    return None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        group = None if item.get_closest_marker("xdist_group") else _xdist_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node) -> None:
    """pytest-xdist's controller, for each worker it starts: where the run's locks are."""
    if _LOCK_DIR not in node.config.stash:
        node.config.stash[_LOCK_DIR] = Path(tempfile.mkdtemp(prefix="visplan-tests-"))
    node.workerinput["visplan_lock_dir"] = str(node.config.stash[_LOCK_DIR])


def pytest_unconfigure(config: pytest.Config) -> None:
    if _LOCK_DIR in config.stash:
        shutil.rmtree(config.stash[_LOCK_DIR], ignore_errors=True)


@contextmanager
def _turn(folder: Path, exclusive: bool) -> Iterator[None]:
    """The run's lock, shared or exclusive. Every taker first passes a turnstile, which a test
    waiting to run alone holds while it waits, so that the other workers' next tests queue
    behind it instead of keeping the shared lock taken for ever."""
    with open(folder / "turnstile", "a") as turnstile, open(folder / "tests", "a") as tests:
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        try:
            fcntl.flock(tests, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            fcntl.flock(turnstile, fcntl.LOCK_UN)
        yield


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    # The whole protocol: the setup and teardown of module fixtures (a whole sample of flights,
    # say) load the machine as much as a test does.
    folder = getattr(item.config, "workerinput", {}).get("visplan_lock_dir")
    if folder is None:
        return (yield)
    with _turn(Path(folder), item.get_closest_marker("alone") is not None):
        return (yield)


def bundled_scenario_paths() -> list[Path]:
    """The scenario files in ``assets/scenarios`` of this source tree, sorted."""
    return sorted(SCENARIO_DIR.glob("*.json"))


@pytest.fixture
def minimal_scenario_dict() -> dict[str, Any]:
    """A fresh copy of ``MINIMAL_SCENARIO`` to mutate."""
    return copy.deepcopy(MINIMAL_SCENARIO)


@pytest.fixture(scope="session")
def default_scenario() -> Scenario:
    """``assets/scenarios/default.json`` of this source tree."""
    return load_scenario(SCENARIO_DIR / "default.json")
