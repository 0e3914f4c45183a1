"""Benchmark: a drag step to re-planned layers, server side (``visplan bench`` prints it).

A playground runs on a free local port with no browser. Each sample moves an obstacle's gizmo
by 1 cm (a drag ``update`` event, as the browser sends it) and waits until the worker has
planned the new document and published every shared layer (wall time, and the process's CPU
time, which other programs on the machine do not inflate). One browser's own view (vector
field, camera image, charts) is timed separately on the same plans, since it needs no socket,
and so is the core's ``simulate`` alone, the part of a re-plan that the playground cannot cut.
Goal (issue: the playground): p95 <= 50 ms for the default scenario.
"""

from __future__ import annotations

import contextlib
import io
import socket
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import visplan
from visplan.render import Renderer
from visplan.scenario import load_bundled_scenario, scenario_to_dict
from visplan_app.panels import input_chart_data, margin_chart_data
from visplan_app.plan import ObjectRef, vector_field
from visplan_app.server import Playground, wait_for
from visplan_app.state import MoveObject, obstacle_frames


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _percentiles(samples_s: list[float]) -> tuple[float, float]:
    return 1e3 * statistics.median(samples_s), 1e3 * float(np.percentile(samples_s, 95))


def drag_replan_ms(drags: int = 40, scenario: str = "default") -> dict[str, float]:
    """Drag step to re-planned shared layers (p50, p95 ms) and one browser's view (p50, p95 ms)."""
    doc = scenario_to_dict(load_bundled_scenario(scenario))
    # viser prints a banner on start and a line on stop; the report has its own lines.
    with tempfile.TemporaryDirectory() as workdir, contextlib.redirect_stdout(io.StringIO()):
        app = Playground(doc, Path(workdir), host="127.0.0.1", port=_free_port())
        try:
            state = app.state
            if not wait_for(lambda: state.published.plans_done >= 1, 120.0):
                raise RuntimeError(f"the first plan did not finish: {state.published.error}")
            obstacle = doc["obstacles"][0]
            key = str(obstacle["id"])
            ox, oy = obstacle_frames(doc)[key].origin_xy
            replan_s, replan_cpu_s, view_s = [], [], []
            renderer = None
            for i in range(drags):
                # Back and forth by 1 cm steps, away from the PoI and back, so every pose stays valid.
                phase = (i + 1) % 20
                offset = -0.01 * (phase if phase <= 10 else 20 - phase)
                version = state.doc_version
                t0 = time.perf_counter()
                cpu0 = time.process_time()
                state.record(MoveObject(ObjectRef("obstacle", key), (ox, oy + offset, 0.0), 0.0, final=False))
                if not wait_for(lambda: state.published.drawn_version > version or state.published.error, 60.0, 0.0005):
                    raise RuntimeError("a re-plan did not finish")
                replan_s.append(time.perf_counter() - t0)
                replan_cpu_s.append(time.process_time() - cpu0)
                plan = state.published.plan
                t1 = time.perf_counter()
                if renderer is None or renderer[0] != plan.version:
                    renderer = (plan.version, Renderer(plan.scenario))
                y = plan.state[0]
                renderer[1].render(y)
                vector_field(plan, y, 0)
                input_chart_data(plan, 0.0)
                margin_chart_data(plan, 0.0)
                view_s.append(time.perf_counter() - t1)
            errors = state.published.error
            simulate_s = []
            for _ in range(5):
                t0 = time.perf_counter()
                visplan.simulate(plan.scenario, planner="cvf")
                simulate_s.append(time.perf_counter() - t0)
        finally:
            app.stop()
    if errors:
        raise RuntimeError(f"the benchmark drag made the scenario invalid: {errors}")
    replan_p50, replan_p95 = _percentiles(replan_s)
    cpu_p50, cpu_p95 = _percentiles(replan_cpu_s)
    view_p50, view_p95 = _percentiles(view_s)
    return {
        "drags": float(drags),
        "p50_ms": replan_p50,
        "p95_ms": replan_p95,
        "cpu_p50_ms": cpu_p50,
        "cpu_p95_ms": cpu_p95,
        "core_simulate_p50_ms": 1e3 * statistics.median(simulate_s),
        "one_view_p50_ms": view_p50,
        "one_view_p95_ms": view_p95,
        "goal_p95_ms": 50.0,
    }


def main() -> int:
    result = drag_replan_ms()
    print(
        f"Playground drag to re-planned layers ({result['drags']:.0f} drags, default scenario): "
        f"p50 {result['p50_ms']:.1f} ms, p95 {result['p95_ms']:.1f} ms (goal: p95 <= 50 ms; CPU time "
        f"p50 {result['cpu_p50_ms']:.1f} ms, p95 {result['cpu_p95_ms']:.1f} ms; of which the core's "
        f"simulate alone p50 {result['core_simulate_p50_ms']:.1f} ms); "
        f"one browser's view (field, camera, charts): p50 {result['one_view_p50_ms']:.1f} ms, "
        f"p95 {result['one_view_p95_ms']:.1f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
