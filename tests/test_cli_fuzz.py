"""Every command under seeded mutations of its input files: exit 0, 1 or 2, never a traceback.

The cases come from ``tests/cli_fuzz.py`` (its docstring lists the classes) and run in a
worker process, so that a segfault or a hang is seen as such. Each must end with exit 0, 1 or
2, nothing from Python or C on stderr that looks like a traceback or a warning, one line on
stderr for exit 2 that names the file or the option, a write past the file size limit reported
as a failure, and within the time limit. The quick set (every class and command, a few cases
each) runs in the quick loop (seed 0 under ``CI``, a fresh one otherwise, shown on failure);
the larger one is marked slow and also sends mutated files to ``compare`` and ``fly``.
"""

from __future__ import annotations

import os
import random

import pytest

from tests import cli_fuzz

QUICK = {"scenario-value": 3, "scenario-text": 2, "scenario-limits": 18, "trajectory-value": 3,
         "trajectory-text": 2, "options": 28, "ascii-terminal": 1, "disk-full": 2}
"""Every class and every stated limit, in a few seconds: the quick loop's share."""
LARGE = {"scenario-value": 40, "scenario-text": 20, "scenario-limits": 18, "trajectory-value": 40,
         "trajectory-text": 20, "options": 28, "ascii-terminal": 6, "disk-full": 8}
"""About three minutes here; ``benchmarks/fuzz_cli.py --scale N`` runs N times as many."""


def _seed() -> int:
    return 0 if os.environ.get("CI") else random.SystemRandom().randrange(1 << 30)


def _failures(results: list[dict]) -> list[str]:
    return [f"{r['id']}: visplan {' '.join(r['argv'])[:200]} -> {p}" for r in results for p in cli_fuzz.problems(r)]


def _leftovers(folder) -> list[str]:
    """Temporary files of atomic writes still on disk: every failed write must remove its own."""
    return [p.name for p in folder.rglob(".*.tmp*")]


def test_every_command_survives_the_quick_mutations(tmp_path):
    seed = _seed()
    cases = cli_fuzz.make_cases(tmp_path, QUICK, seed)
    results = cli_fuzz.run_cases(cases, tmp_path, time_limit_s=30.0)
    assert len(results) == len(cases)
    assert {r["cls"] for r in results} == set(cli_fuzz.CLASSES)
    assert {r["argv"][0] for r in results} >= {"check", "run", "serve", "film", "export", "compare", "fly", "sweep",
                                               "sweep-report"}
    assert not _failures(results), f"seed {seed}:\n" + "\n".join(_failures(results))
    assert not _leftovers(tmp_path)
    # The limits are refused naming the field, whatever command reads the file.
    limits = [r for r in results if r["cls"] == "scenario-limits" and r["code"] == 2]
    assert len(limits) >= 16 and all(cli_fuzz.names_a_field(r) for r in limits)
    assert all(r["code"] == 2 for r in results if r["cls"] == "disk-full")


@pytest.mark.slow
def test_every_command_survives_the_large_mutations(tmp_path):
    seed = _seed()
    cases = cli_fuzz.make_cases(tmp_path, LARGE, seed, heavy=True)
    # The first flight a worker flies compiles the simulator: over a minute on a loaded machine.
    results = cli_fuzz.run_cases(cases, tmp_path, time_limit_s=300.0)
    assert len(results) == len(cases)
    assert not _failures(results), f"seed {seed}:\n" + "\n".join(_failures(results))
    assert not _leftovers(tmp_path)
