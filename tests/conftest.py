"""Shared test setup: hypothesis profiles, the bundled scenarios, a minimal scenario dict.

Hypothesis runs without deadlines (speed belongs to the benchmarks) and, under ``CI``,
with more examples and a fixed seed so that a failure reproduces.
"""

from __future__ import annotations

import copy
import os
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
