"""``python -m visplan.sweep.bench``: what the sweep engine costs, measured on this machine.

Seeded runs (random single-PoI scenarios of every kind, flown by ``cvf``, ``naive``, ``gvg``
and ``straight``) are flown serially in this process (:func:`visplan.sweep.engine.run_serial`,
the reference) and through the engine on a LocalCluster of one worker and on one of two,
each started and warmed up first (run processes started, and every planner's modules
imported, on other runs, so that the one-off start-up is timed on its own; this process is
warmed up the same way). Each repeat takes new seeds, flown by all three, so that no
run finds its scenario drawn already; the figures are medians over the repeats.

Two clocks: wall time, which on a shared machine moves with the others' load (the load
average is printed), and the CPU time of this process and all its children (the scheduler,
the workers, their run processes), which measures the engine's own work whatever the load.
Printed: overhead per run against the serial runs [ms] (in CPU, split into the work per run
and the idle cluster's background work, measured over a few idle seconds), throughput with 1
and 2 workers and their ratio, with the CPU the processes got per second of wall time (which
bounds that ratio on a shared machine), the scheduler's cost per task (no-op tasks), and the
runs per hour of 100 workers at the measured per-run cost.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import psutil
from distributed import Client, LocalCluster

from visplan.sweep.engine import run_serial, run_sweep
from visplan.sweep.spec import SweepSpec, parse_spec

BENCH_PLANNERS = ("cvf", "naive", "gvg", "straight")

IDLE_S = 3.0
"""How long an idle cluster is watched for its background CPU use [s]."""


def bench_spec(seeds: int, first_seed: int = 100) -> SweepSpec:
    """``seeds`` scenarios of each random kind from ``first_seed``, every planner of
    :data:`BENCH_PLANNERS`."""
    return parse_spec({"name": "bench", "blocks": [{
        "scenarios": [{"random": {"count": seeds, "seed": first_seed}}],
        "planners": list(BENCH_PLANNERS), "grid": {"planner.t_max": 60.0}}]})


def _warm_up_spec(workers: int) -> SweepSpec:
    """Runs of every bench planner, enough for each worker to fly each (and so to import
    its modules) before anything is timed."""
    return parse_spec({"name": "warm-up", "blocks": [{
        "scenarios": [{"bundled": "fig11_one_obstacle"}], "planners": list(BENCH_PLANNERS),
        "grid": {"planner.gain": [0.5 + 0.1 * i for i in range(2 * workers)]}}]})


def _noop(i: int) -> int:
    return i


def _tree_cpu_s() -> float:
    """CPU time of this process and of every living descendant [s]."""
    me = psutil.Process()
    total = 0.0
    for proc in [me, *me.children(recursive=True)]:
        with contextlib.suppress(psutil.NoSuchProcess):
            times = proc.cpu_times()
            total += times.user + times.system
    return total


def _timed(work: Callable[[], object]) -> tuple[float, float]:
    """``(wall, CPU of the process tree)`` of ``work()`` [s]."""
    wall, cpu = time.perf_counter(), _tree_cpu_s()
    work()
    return time.perf_counter() - wall, _tree_cpu_s() - cpu


def engine_run(spec: SweepSpec, workers: int, out: Path) -> dict[str, float]:
    """Start a LocalCluster of ``workers``, warm it up, fly ``spec`` into ``out``; its times
    [s], and the wall time of one no-op task on it."""
    tic = time.perf_counter()
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.CRITICAL) as cluster, \
            Client(cluster) as client:
        start_s = time.perf_counter() - tic
        warm_s = run_sweep(_warm_up_spec(workers), out / "warm-up", client=client,
                           stream=None).elapsed_s
        idle_wall_s, idle_cpu_s = _timed(lambda: time.sleep(IDLE_S))
        wall_s, cpu_s = _timed(lambda: run_sweep(spec, out, client=client, stream=None))
        tic = time.perf_counter()
        client.gather(client.map(_noop, range(1000)))
        noop_s = (time.perf_counter() - tic) / 1000
    return {"start_s": start_s, "warm_s": warm_s, "wall_s": wall_s, "cpu_s": cpu_s,
            "noop_s": noop_s, "idle_cpu_share": idle_cpu_s / idle_wall_s}


def measure(seeds: int = 6, repeats: int = 3) -> dict:
    """The engine's figures over ``repeats`` sets of ``3 * seeds * 4`` runs; each set is
    flown serially, then on one worker, then on two, one cluster alive at a time."""
    load = os.getloadavg()[0]
    samples: dict[str, list[float]] = {}
    run_serial(_warm_up_spec(1))
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(repeats):
            spec = bench_spec(seeds, 100 + rep * seeds)
            n = len(spec.runs)
            serial_wall, serial_cpu = _timed(functools.partial(run_serial, spec))
            one = engine_run(spec, 1, Path(tmp) / f"{rep}-1")
            two = engine_run(spec, 2, Path(tmp) / f"{rep}-2")
            for key, value in (
                    ("serial_ms", serial_wall / n), ("engine_1_ms", one["wall_s"] / n),
                    ("overhead_ms", (one["wall_s"] - serial_wall) / n),
                    ("serial_cpu_ms", serial_cpu / n), ("engine_1_cpu_ms", one["cpu_s"] / n),
                    ("overhead_cpu_ms", (one["cpu_s"] - serial_cpu) / n),
                    ("background_cpu_share", one["idle_cpu_share"]),
                    ("per_task_cpu_ms", (one["cpu_s"] - one["idle_cpu_share"] * one["wall_s"]
                                         - serial_cpu) / n),
                    ("runs_per_s_1", n / one["wall_s"]), ("runs_per_s_2", n / two["wall_s"]),
                    ("speedup_2", one["wall_s"] / two["wall_s"]),
                    ("cores_1", one["cpu_s"] / one["wall_s"]),
                    ("cores_2", two["cpu_s"] / two["wall_s"]),
                    ("cluster_start_s", two["start_s"]), ("warm_up_s", two["warm_s"]),
                    ("scheduler_ms_per_task", two["noop_s"])):
                samples.setdefault(key, []).append(value)
    m: dict[str, Any] = {key: statistics.median(values) for key, values in samples.items()}
    for key in ("serial_ms", "engine_1_ms", "overhead_ms", "serial_cpu_ms", "engine_1_cpu_ms",
                "overhead_cpu_ms", "per_task_cpu_ms", "scheduler_ms_per_task"):
        m[key] *= 1e3
    m.update({"runs": n, "repeats": repeats, "load_average": load,
              "scheduler_tasks_per_hour": 3600e3 / m["scheduler_ms_per_task"],
              "runs_per_hour_100_workers_cpu": 100 * 3600e3 / m["engine_1_cpu_ms"],
              "runs_per_hour_100_workers_wall": 100 * 3600e3 / m["engine_1_ms"],
              "speedup_2_all": samples["speedup_2"]})
    return m


def report_lines(m: dict) -> list[str]:
    """The figures of :func:`measure` as lines of text."""
    return [
        f"Sweep engine, {m['repeats']} x {m['runs']} runs ({', '.join(BENCH_PLANNERS)} on "
        f"random scenarios), load average {m['load_average']:.1f} on {os.cpu_count()} cores; "
        "medians over the repeats:",
        f"  per run, wall: serial in one process {m['serial_ms']:.1f} ms, engine on 1 worker "
        f"{m['engine_1_ms']:.1f} ms: overhead {m['overhead_ms']:+.1f} ms",
        f"  per run, CPU of all processes: serial {m['serial_cpu_ms']:.1f} ms, engine "
        f"{m['engine_1_cpu_ms']:.1f} ms: overhead {m['overhead_cpu_ms']:+.1f} ms, of which "
        f"{m['per_task_cpu_ms']:+.1f} ms per run and the rest the cluster's background work "
        f"({100 * m['background_cpu_share']:.1f} % of a core while idle)",
        f"  throughput: {m['runs_per_s_1']:.2f} runs/s with 1 worker, {m['runs_per_s_2']:.2f} "
        f"with 2: {m['speedup_2']:.2f}x (goal: >= 1.8x; each repeat: "
        f"{', '.join(f'{s:.2f}x' for s in m['speedup_2_all'])}); the processes got "
        f"{m['cores_1']:.2f} cores' worth of CPU with 1 worker, {m['cores_2']:.2f} with 2",
        f"  one-off: a 2-worker cluster starts in {m['cluster_start_s']:.1f} s, its run "
        f"processes start and fly their first runs in {m['warm_up_s']:.1f} s",
        f"  scheduler: {m['scheduler_ms_per_task']:.2f} ms per no-op task here, a ceiling of "
        f"{m['scheduler_tasks_per_hour']:,.0f} tasks per hour",
        f"  100 workers: {m['runs_per_hour_100_workers_cpu']:,.0f} runs per hour at "
        f"{m['engine_1_cpu_ms']:.0f} ms of CPU per run (a core each), "
        f"{m['runs_per_hour_100_workers_wall']:,.0f} at this machine's "
        f"{m['engine_1_ms']:.0f} ms of wall time",
    ]


def summary() -> dict[str, float]:
    """The figures of :func:`measure` that are single numbers (for ``visplan bench``)."""
    return {k: v for k, v in measure().items() if isinstance(v, (int, float))}


def main() -> int:
    """Print the figures; exit code 0."""
    for line in report_lines(measure()):
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
