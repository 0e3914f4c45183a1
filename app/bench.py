"""Benchmark: a drag step to its preview, and a release to its full plan (``visplan bench``).

A playground runs on a free local port with no browser (``benchmarks/browser_bench.py`` adds
browsers: raw websocket clients and headless chromium). Drags move the crate's gizmo in
1 cm steps at 20 Hz, as a mouse does; every tenth step is a release. Each sample is the time
from the edit's arrival to the plan drawn for it, as the planner pool records it: a drag step
to its *preview* (the field, the regions and the first seconds of the flight), a release to its
*final* plan (the whole flight); when the mouse rests mid-drag the preview is *refined* after
``REST_S``. The plans are computed in planner processes, as the playground's are. The core's ``simulate`` of the whole default flight is timed alone too (the part
the playground does not cut). Goals (issue: the playground): preview p95 <= 30 ms, final p95
<= 50 ms.
"""

from __future__ import annotations

import contextlib
import io
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import visplan
from visplan.scenario import load_bundled_scenario, scenario_to_dict

from .plan import ObjectRef
from .processes import PlanProcesses
from .server import Playground, wait_for
from .state import MoveObject, obstacle_frames


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def percentiles_ms(samples_s) -> tuple[float, float]:
    """Median and 95th percentile (ms) of samples in seconds (NaN for none)."""
    if not len(samples_s):
        return float("nan"), float("nan")
    return 1e3 * statistics.median(samples_s), 1e3 * float(np.percentile(samples_s, 95))


def drag_replan_ms(drags: int = 60, scenario: str = "default") -> dict[str, float]:
    """Drag-step-to-plan and release-to-final latencies (p50, p95 ms), server side; a drag's
    step counts as a preview whether its plan is cut to the preview's horizon or, fitting the
    budget, whole."""
    doc = scenario_to_dict(load_bundled_scenario(scenario))
    computed: list[tuple[bool, float, float]] = []
    # The planner processes the playground plans in, as it does by default, seen from here.
    processes = PlanProcesses(2)

    def compute(d, version, previous=None, horizon_s=None):
        plan = processes.compute_plan(d, version, previous, horizon_s=horizon_s)
        computed.append((plan.final, plan.plan_ms, plan.cpu_ms))
        return plan

    # viser prints a banner on start and a line on stop; the report has its own lines.
    with tempfile.TemporaryDirectory() as workdir, processes, contextlib.redirect_stdout(io.StringIO()):
        app = Playground(doc, Path(workdir), host="127.0.0.1", port=_free_port(), compute=compute)
        try:
            state = app.default_room.state
            if not wait_for(lambda: state.settled(), 120.0):
                raise RuntimeError(f"the first plan did not finish: {state.published.error}")
            key = str(doc["obstacles"][0]["id"])
            ox, oy = obstacle_frames(doc)[key].origin_xy
            state.published.latency_s.clear()
            for i in range(drags):
                # Back and forth by 1 cm steps, away from the PoI and back, so every pose stays valid.
                phase = (i + 1) % 20
                offset = -0.01 * (phase if phase <= 10 else 20 - phase)
                final = (i + 1) % 10 == 0
                state.record(MoveObject(ObjectRef("obstacle", key), (ox, oy + offset, 0.0), 0.0, final))
                if final:
                    if not wait_for(lambda: state.settled(), 60.0, 0.001):
                        raise RuntimeError("a release was not planned")
                else:
                    time.sleep(0.05)
            wait_for(lambda: state.settled(), 60.0)
            samples = list(state.published.latency_s)
            errors = state.published.error
            plan = state.published.plan
            assert plan is not None, "a settled room has a plan"
            simulate_s = []
            for _ in range(5):
                t0 = time.perf_counter()
                visplan.simulate(plan.scenario, planner="cvf")
                simulate_s.append(time.perf_counter() - t0)
        finally:
            app.stop()
    if errors:
        raise RuntimeError(f"the benchmark drag made the scenario invalid: {errors}")
    out: dict[str, float] = {"drags": float(drags)}
    for kind in ("preview", "final", "refined"):
        values = [s for k, s in samples if k == kind]
        out[f"{kind}_n"] = float(len(values))
        out[f"{kind}_p50_ms"], out[f"{kind}_p95_ms"] = percentiles_ms(values)
    for name, final in (("preview", False), ("final", True)):
        wall = [1e-3 * w for f, w, _ in computed[1:] if f == final]
        cpu = [1e-3 * c for f, _, c in computed[1:] if f == final]
        out[f"{name}_compute_p50_ms"], out[f"{name}_compute_p95_ms"] = percentiles_ms(wall)
        out[f"{name}_cpu_p50_ms"], out[f"{name}_cpu_p95_ms"] = percentiles_ms(cpu)
    out["core_simulate_p50_ms"] = 1e3 * statistics.median(simulate_s)
    out["goal_preview_p95_ms"] = 30.0
    out["goal_final_p95_ms"] = 50.0
    return out


def main() -> int:
    r = drag_replan_ms()
    print(
        f"Playground drag ({r['drags']:.0f} steps, default scenario, server side): to preview "
        f"p50 {r['preview_p50_ms']:.1f} ms, p95 {r['preview_p95_ms']:.1f} ms (goal p95 <= 30 ms, {r['preview_n']:.0f} samples); "
        f"release to final p50 {r['final_p50_ms']:.1f} ms, p95 {r['final_p95_ms']:.1f} ms (goal p95 <= 50 ms); "
        f"rest to refined p50 {r['refined_p50_ms']:.1f} ms. Planning alone, wall (CPU of its thread): preview "
        f"p50 {r['preview_compute_p50_ms']:.1f} ({r['preview_cpu_p50_ms']:.1f}) ms, p95 {r['preview_compute_p95_ms']:.1f} "
        f"({r['preview_cpu_p95_ms']:.1f}) ms; full p50 {r['final_compute_p50_ms']:.1f} ({r['final_cpu_p50_ms']:.1f}) ms, "
        f"p95 {r['final_compute_p95_ms']:.1f} ({r['final_cpu_p95_ms']:.1f}) ms; the core's whole-flight simulate "
        f"alone p50 {r['core_simulate_p50_ms']:.1f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
