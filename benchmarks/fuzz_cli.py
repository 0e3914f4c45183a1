"""The command line under seeded mutations of its input: the table of outcomes by class.

    python benchmarks/fuzz_cli.py [--scale 1.0] [--seed 0] [--heavy] [--time-limit 300]

The cases are those of ``tests/test_cli_fuzz.py`` (``tests/cli_fuzz.py`` lists the classes),
``--scale`` times the large set's counts. Prints one row per class: the cases, how many ended
with exit 0, 1 and 2, how many exit-2 lines name a field or an option, the tracebacks or
signals, the hangs (past ``--time-limit`` seconds), other problems (a stderr of more than one
line for exit 2, a warning, a write past the size limit reported as done), the slowest case
and the worker's peak resident memory; then every problem found.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests import cli_fuzz  # noqa: E402 - the repository root must be on the path first
from tests.test_cli_fuzz import LARGE  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", type=float, default=1.0, help="times the large set's counts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--heavy", action="store_true", help="send mutated files to compare and fly too")
    parser.add_argument("--time-limit", type=float, default=300.0,
                        help="seconds a case may take (the first flight compiles the simulator: over a minute)")
    args = parser.parse_args(argv)
    counts = {cls: max(1, round(n * args.scale)) for cls, n in LARGE.items()}
    with tempfile.TemporaryDirectory() as folder:
        tic = time.perf_counter()
        cases = cli_fuzz.make_cases(Path(folder), counts, args.seed, heavy=args.heavy)
        results = cli_fuzz.run_cases(cases, Path(folder), args.time_limit)
        wall_s = time.perf_counter() - tic
    print(cli_fuzz.table(results))
    print(f"\n{len(results)} cases in {wall_s:.0f} s (seed {args.seed}{', heavy' if args.heavy else ''})")
    found = [(r, p) for r in results for p in cli_fuzz.problems(r)]
    for r, problem in found:
        print(f"- {r['id']}: visplan {' '.join(r['argv'])[:160]} -> {problem}")
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
