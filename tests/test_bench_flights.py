"""``visplan bench`` reports the whole closed-loop flight of every bundled scenario."""

from __future__ import annotations

import pytest

from visplan import bench
from visplan.scenario import bundled_scenarios


@pytest.mark.slow
def test_the_flight_figures_cover_every_bundled_scenario():
    rows = bench.flight_times(repeats=1)
    assert [row["scenario"] for row in rows] == list(bundled_scenarios())
    for row in rows:
        assert row["steps"] > 0
        assert row["median_ms"] > 0.0 and row["python_median_ms"] > 0.0
        assert 0.0 < row["steps_median_ms"] < row["median_ms"]
