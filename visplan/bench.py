"""``visplan bench``: the benchmark report, printed numbers measured in this process.

Each figure is printed with the run that it is compared against, measured in the same process
on the same machine, so that a slower or faster machine moves both. Timings are wall-clock
(``time.perf_counter_ns``) and include the timer's own overhead (printed too).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from importlib.metadata import entry_points

import numpy as np
import shapely
from shapely import affinity
from shapely.affinity import rotate, translate
from shapely.geometry import Polygon, box

from visplan import geometry
from visplan.baselines.naive import NaiveController
from visplan.camera import AI_DECK_DISTORTION
from visplan.crosscheck import tag_detector
from visplan.errors import VisplanError
from visplan.fields.cvf import Planner
from visplan.random_scenarios import random_scenario
from visplan.render import Renderer
from visplan.scenario import Obstacle, Poi, Scenario, Workspace
from visplan.simulate import simulate


def _per_call_us(fn, args_list) -> np.ndarray:
    out = np.empty(len(args_list))
    clock = time.perf_counter_ns
    for i, args in enumerate(args_list):
        t0 = clock()
        fn(args)
        out[i] = clock() - t0
    return out / 1e3


def _timer_overhead_us(n: int = 20000) -> float:
    clock = time.perf_counter_ns
    samples = []
    for _ in range(n):
        t0 = clock()
        samples.append(clock() - t0)
    return statistics.median(samples) / 1e3


def scalar_update(n_obstacles: int = 5, repeats: int = 3) -> dict:
    """One update of the field, 1 PoI and ``n_obstacles`` obstacles, on the states of a CVF run
    of that scenario: the C kernel's step in a loop in C, ``Planner.velocity`` (the public API,
    on the C kernel) and the Python reference's ``Planner.velocity``; the naive field's update
    on the same states as the baseline."""
    scn = next(
        s for s in (random_scenario(seed, "crossing", n_obstacles=(n_obstacles, n_obstacles)) for seed in range(50))
        if len(s.obstacles) == n_obstacles
    )
    traj = simulate(scn)
    planner = Planner(scn)
    reference = Planner(scn, kernel="python")
    naive = NaiveController(scn, scn.segments()[0])
    states = [tuple(y) for y in traj.state] * repeats
    c_kernel = planner._c_kernel()
    loop_us = 1e6 * c_kernel.step_seconds(traj.state, 20 * repeats) if c_kernel is not None else math.nan
    cvf_us = _per_call_us(planner.velocity, states)
    python_us = _per_call_us(reference.velocity, states)
    naive_us = _per_call_us(lambda y: naive.velocity(0.0, y), states)
    return {
        "obstacles": len(scn.obstacles),
        "calls": len(states),
        "kernel": "c" if c_kernel is not None else "python",
        "c_loop_us": loop_us,
        "median_us": float(np.median(cvf_us)),
        "p95_us": float(np.percentile(cvf_us, 95)),
        "python_median_us": float(np.median(python_us)),
        "naive_median_us": float(np.median(naive_us)),
        "timer_overhead_us": _timer_overhead_us(),
    }


def batch_update(n_states: int = 100_000, repeats: int = 5) -> dict:
    """``Planner.velocity_batch`` over ``n_states`` random states (the C kernel, on both cores);
    the Python reference's vectorised batch and the scalar API on a sample of them as the
    baselines."""
    scn = random_scenario(1, "crossing", n_obstacles=(5, 5))
    planner = Planner(scn)
    reference = Planner(scn, kernel="python")
    rng = np.random.default_rng(0)
    Y = np.column_stack(
        [rng.uniform(-4, 4, (n_states, 2)), rng.uniform(0, 2.5, n_states), rng.uniform(-math.pi, math.pi, n_states)]
    )
    planner.velocity_batch(Y[:1000])
    reference.velocity_batch(Y[:1000])
    times, python_times = [], []
    for _ in range(repeats):
        for who, into in ((planner, times), (reference, python_times)):
            t0 = time.perf_counter()
            who.velocity_batch(Y)
            into.append(time.perf_counter() - t0)
    sample = [tuple(y) for y in Y[:5000]]
    t0 = time.perf_counter()
    for y in sample:
        planner.velocity(y)
    scalar_rate = len(sample) / (time.perf_counter() - t0)
    return {
        "states": n_states,
        "states_per_s": n_states / min(times),
        "median_s": statistics.median(times),
        "python_states_per_s": n_states / min(python_times),
        "scalar_states_per_s": scalar_rate,
    }


def _obstacle_field(n: int, seed: int = 0) -> tuple[list[Polygon], tuple[float, float]]:
    """``n`` rotated rectangles on a jittered grid in an 8 m square, none touching."""
    rng = np.random.default_rng(seed)
    side = math.ceil(math.sqrt(n + 1))
    pitch = 7.6 / side
    cells = [(i, j) for i in range(side) for j in range(side) if (i, j) != (side // 2, side // 2)]
    polygons = []
    for i, j in cells[:n]:
        size = rng.uniform(0.25, 0.6) * pitch
        shape = box(-size / 2, -size / 4, size / 2, size / 4)
        shape = rotate(shape, rng.uniform(0, 180), origin=(0, 0))
        cx = -3.8 + (i + 0.5) * pitch
        cy = -3.8 + (j + 0.5) * pitch
        polygons.append(geometry.obstacle_polygon(translate(shape, cx, cy).exterior.coords))
    q = (-3.8 + (side // 2 + 0.5) * pitch, -3.8 + (side // 2 + 0.5) * pitch)
    return polygons, q


def region_build(counts=(5, 20, 100), repeats: int = 30) -> list[dict]:
    """Exact occlusion-free region and the modulation set for ``counts`` obstacles (ms)."""
    ws = Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5))
    rows = []
    for n in counts:
        polygons, q = _obstacle_field(n)
        exact, modulation = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            geometry.occlusion_free_region(q, polygons, ws)
            t1 = time.perf_counter()
            geometry.modulation_region(q, polygons, (-4, -4), (4, 4), 0.08, math.radians(1.0))
            t2 = time.perf_counter()
            exact.append(t1 - t0)
            modulation.append(t2 - t1)
        rows.append(
            {
                "obstacles": n,
                "exact_median_ms": 1e3 * statistics.median(exact),
                "exact_p95_ms": 1e3 * float(np.percentile(exact, 95)),
                "modulation_median_ms": 1e3 * statistics.median(modulation),
            }
        )
    return rows


def planner_build(repeats: int = 20) -> dict:
    """A whole ``Planner`` (regions, modulation set, buckets) for the default scenario (ms)."""
    from visplan.scenario import load_bundled_scenario

    scn = load_bundled_scenario("default")
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        Planner(scn)
        times.append(time.perf_counter() - t0)
    return {"median_ms": 1e3 * statistics.median(times), "p95_ms": 1e3 * float(np.percentile(times, 95))}


def flight_times(repeats: int = 5) -> list[dict]:
    """The whole closed-loop CVF flight of every bundled scenario, ``simulate`` from the
    scenario to the trajectory with its metrics, setup included (ms), its steps in the C kernel;
    the steps alone (the kernel's own clock, summed); the same flight by the Python reference as
    the baseline, the two alternating so that a change in the machine's load touches both."""
    from visplan.scenario import bundled_scenarios, load_bundled_scenario

    rows = []
    for name in bundled_scenarios():
        scn = load_bundled_scenario(name)
        steps = len(simulate(scn).input)
        fast, reference, steps_s = [], [], []
        for _ in range(repeats):
            for kernel, times in (("c", fast), ("python", reference)):
                t0 = time.perf_counter()
                traj = simulate(scn, kernel=kernel)
                times.append(time.perf_counter() - t0)
                if kernel == "c":
                    steps_s.append(float(np.sum(traj.update_times_s)))
        rows.append(
            {
                "scenario": name,
                "steps": steps,
                "median_ms": 1e3 * statistics.median(fast),
                "steps_median_ms": 1e3 * statistics.median(steps_s),
                "python_median_ms": 1e3 * statistics.median(reference),
            }
        )
    return rows


def sweep_row_cpu(seeds: int = 12) -> dict:
    """CPU time of a sweep run's own work, the CVF flight of a random scenario with its
    metrics (what each row of a sweep costs its run process), with the C kernel and with the
    Python reference, on the same seeded scenarios."""
    scenarios = [random_scenario(seed, kind) for seed in range(seeds) for kind in ("crossing", "opposite")]
    out = {}
    for kernel in ("c", "python"):
        cpu = []
        for scn in scenarios:
            t0 = time.process_time()
            try:
                simulate(scn, kernel=kernel)
            except VisplanError:
                continue
            cpu.append(time.process_time() - t0)
        out[kernel] = 1e3 * statistics.median(cpu)
    return {"runs": len(scenarios), "c_cpu_ms": out["c"], "python_cpu_ms": out["python"]}


def onboard_figures() -> dict | str:
    """The kernel on the Crazyflie's processor, in QEMU (:mod:`visplan.onboard`), or why not."""
    from visplan import onboard

    why = onboard.available()
    if why is not None:
        return why
    result = onboard.check("default", 1000)
    figures = result.qemu.figures
    return {
        "text_bytes": result.build.text_bytes,
        "data_bytes": result.build.data_bytes,
        "stack_bytes": figures["stack_bytes"],
        "frames_bytes": result.build.worst_frame_chain_bytes,
        "blob_bytes": result.blob_bytes,
        "field_insns_mean": figures["field_instructions_mean"],
        "field_insns_max": figures["field_instructions_max"],
        "guard_insns_mean": figures["guard_instructions_mean"],
        "guard_insns_max": figures["guard_instructions_max"],
        "vs_host_float": result.worst(result.qemu.field, result.host_float.field),
        "vs_double": result.worst(result.qemu.field, result.double),
    }


def multi_poi_update(ns=(1, 2, 4, 8), n_states: int = 2000) -> list[dict]:
    """Scalar update time with ``n`` watched PoIs (Remark 2), on states facing them.

    The PoIs stand along one wall at different heights so that a camera in front sees them all;
    the states are drawn in front of them. Also the build time of the virtual obstacles at the
    planner's contour grid.
    """
    from visplan import multi
    from visplan.scenario import MissionSegment, Poi

    rng = np.random.default_rng(0)
    rows = []
    for n in ns:
        pois = tuple(
            Poi(f"tag{i}", (3.5, -1.5 + 3.0 * i / max(n - 1, 1), 0.6 + 1.2 * ((i * 7) % n) / max(n, 1)), tag_id=i)
            for i in range(n)
        )
        scn = replace(random_scenario(0, "any", n_obstacles=(3, 3)), pois=pois, mission=())
        goal = (-2.0, 0.0, 1.2, 0.0)
        planner = Planner(scn, MissionSegment(goal, tuple(p.id for p in pois)))
        states = [
            (float(x), float(y), float(z), float(yaw))
            for x, y, z, yaw in zip(
                rng.uniform(-3.5, -1.0, n_states), rng.uniform(-1.0, 1.0, n_states), rng.uniform(0.8, 1.6, n_states), rng.uniform(-0.2, 0.2, n_states)
            )
        ]
        us = _per_call_us(planner.velocity, states)
        t0 = time.perf_counter()
        if n > 1:
            multi.virtual_obstacles([p.position for p in pois], scn.camera.half_fov_h, scn.camera.half_fov_v, scn.workspace, grid_m=0.04)
        rows.append(
            {
                "n_pois": n,
                "median_us": float(np.median(us)),
                "p95_us": float(np.percentile(us, 95)),
                "virtual_obstacles_ms": 1e3 * (time.perf_counter() - t0) if n > 1 else 0.0,
            }
        )
    return rows


def bench_scene(seed: int = 0, n_obstacles: int = 20, n_tags: int = 3) -> tuple[Scenario, np.ndarray]:
    """A 8 x 8 m room with ``n_obstacles`` disjoint boxes and ``n_tags`` tags, AI-deck camera,
    and the states of a circuit through it (the benchmark's workload)."""
    rng = np.random.default_rng(seed)
    taken = shapely.Point(0.0, 0.0).buffer(1.0)
    obstacles = []
    while len(obstacles) < n_obstacles:
        centre = rng.uniform(-3.5, 3.5, 2)
        size = rng.uniform(0.2, 0.8, 2)
        footprint = affinity.rotate(
            shapely.box(*(centre - size / 2), *(centre + size / 2)), rng.uniform(0, 180)
        )
        if footprint.buffer(0.1).intersects(taken) or not shapely.box(-4, -4, 4, 4).contains(footprint):
            continue
        taken = taken.union(footprint)
        height = float(rng.uniform(0.5, 2.5))
        obstacles.append(Obstacle(f"box{len(obstacles)}", tuple(footprint.exterior.coords[:-1]), height))
    angles = np.linspace(0.0, 2 * math.pi, n_tags, endpoint=False)
    pois = tuple(
        Poi(f"tag{k}", (0.8 * math.cos(a), 0.8 * math.sin(a), 1.0), k, 0.16) for k, a in enumerate(angles)
    )
    scn = Scenario(
        workspace=Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, 2.5)),
        input_bounds=(0.5, 0.5, 0.2, 0.3),
        standoff=0.3,
        obstacles=tuple(obstacles),
        pois=pois,
        start=(-3.0, 0.0, 1.0, 0.0),
        goal=(3.0, 0.0, 1.0, 0.0),
    )
    phase = np.linspace(0.0, 2 * math.pi, 240, endpoint=False)
    states = np.stack(
        [1.6 * np.cos(phase), 1.6 * np.sin(phase), 1.0 + 0.3 * np.sin(3 * phase), phase + math.pi], axis=1
    )
    return scn, states


def bench_fps(n_frames: int = 600, seed: int = 0) -> dict:
    """Rendering and detection speed on :func:`bench_scene` (20 boxes, 3 tags, 324 x 324).

    Returns ``fps`` and ``ms_per_frame`` of :meth:`Renderer.render` (wall clock) and
    ``cpu_fps`` (per second of this process's CPU time), the same with the AI-deck
    distortion (``distorted_*``), and the detection time per frame of
    :func:`tag_detector` (``detect_ms_median``, ``detect_ms_p95``).
    """
    scn, states = bench_scene(seed)
    result: dict[str, float] = {"width": scn.camera.width, "height": scn.camera.height,
              "obstacles": len(scn.obstacles), "tags": len(scn.pois), "frames": n_frames}
    for key, distortion in (("", None), ("distorted_", AI_DECK_DISTORTION)):
        renderer = Renderer(scn, distortion=distortion)
        renderer.render(states[0])
        start, start_cpu = time.perf_counter(), time.process_time()
        for k in range(n_frames):
            renderer.render(states[k % len(states)])
        elapsed = time.perf_counter() - start
        cpu = time.process_time() - start_cpu
        result[f"{key}fps"] = n_frames / elapsed
        result[f"{key}ms_per_frame"] = 1e3 * elapsed / n_frames
        # Frames per CPU second: on a shared machine wall time also counts the others' work.
        result[f"{key}cpu_fps"] = n_frames / max(cpu, 1e-9)
    renderer = Renderer(scn)
    detector = tag_detector()
    times = []
    for y in states[: max(n_frames, 1)]:
        image = renderer.render(y)
        start = time.perf_counter()
        detector.detectMarkers(image)
        times.append(time.perf_counter() - start)
    result["detect_ms_median"] = 1e3 * float(np.median(times))
    result["detect_ms_p95"] = 1e3 * float(np.percentile(times, 95))
    return result


def _optional_sections(scalar: dict) -> list[str]:
    """Figures of the parts that live in optional modules: printed when those are installed."""
    lines = []
    try:
        from visplan.baselines.occmpc import bench_solve_times
        from visplan.scenario import load_bundled_scenario
    except ImportError as err:
        lines.append(f"OccMPC solve time: not measured ({err})")
    else:
        mpc = bench_solve_times(load_bundled_scenario("fig11_one_obstacle"))
        solve_us = 1e3 * mpc["median_ms"]
        lines.append(
            f"OccMPC solve per control step: median {mpc['median_ms']:.2f} ms, p95 {mpc['p95_ms']:.2f} ms; the C "
            f"kernel's step is {solve_us / scalar['c_loop_us']:,.0f}x faster (goal: >= 5000x), Planner.velocity "
            f"{solve_us / scalar['median_us']:,.0f}x (goal: >= 2000x), the Python reference "
            f"{solve_us / scalar['python_median_us']:,.0f}x"
        )
    try:
        from visplan.fly import bench_lines
    except ImportError as err:
        lines.append(f"Flights on crazyflow: not measured ({err})")
    else:
        try:
            lines.extend(bench_lines())
        except ModuleNotFoundError as err:
            lines.append(f"Flights on crazyflow: not measured ({err}; pip install '.[sim]')")
    lines.append(_figures("Camera rendering", bench_fps()))
    # Packages built on visplan add their benchmarks under the entry point group `visplan.bench`
    # (a title -> a function returning named figures): the playground adds its drag-to-re-plan.
    measures: list[tuple[str, Callable[[], dict]]] = []
    for entry in entry_points(group="visplan.bench"):
        try:
            measures.append((entry.name, entry.load()))
        except ImportError as err:
            lines.append(f"{entry.name}: not measured ({err})")
    try:
        from visplan.sweep.bench import summary
    except ImportError as err:
        lines.append(f"Sweep engine: not measured ({err})")
    else:
        measures.append(("Sweep engine", summary))
    lines.extend(_figures(title, measure()) for title, measure in measures)
    return lines


def _figures(title: str, figures: dict[str, float]) -> str:
    return f"{title}: " + ", ".join(f"{k} {v:.4g}" for k, v in figures.items())


@dataclass(frozen=True)
class Sizes:
    """How much each figure of the report measures."""

    scalar_repeats: int = 3
    batch_states: int = 100_000
    batch_repeats: int = 5
    region_obstacles: tuple[int, ...] = (5, 20, 100)
    region_repeats: int = 30
    planner_repeats: int = 20
    poi_counts: tuple[int, ...] = (1, 2, 4, 8)
    virtual_repeats: int = 3
    flight_repeats: int = 5
    sweep_seeds: int = 12


QUICK = Sizes(scalar_repeats=1, batch_states=10_000, batch_repeats=1, region_obstacles=(5, 20), region_repeats=3,
              planner_repeats=3, poi_counts=(1, 2), virtual_repeats=1, flight_repeats=1, sweep_seeds=2)
"""``visplan bench --quick``: every core figure once, in seconds; a smoke run, too short to compare."""


def report(include_optional: bool = True, sizes: Sizes = Sizes()) -> list[str]:
    """The benchmark report as lines of text (``include_optional``: also the figures of the
    optional modules and of the packages registered under ``visplan.bench``)."""
    lines = []
    s = scalar_update(repeats=sizes.scalar_repeats)
    lines.append(
        f"Scalar update, 1 PoI, {s['obstacles']} obstacles ({s['calls']} calls): the C kernel's step in a C loop "
        f"{s['c_loop_us']:.3f} us; Planner.velocity ({s['kernel']} kernel) median {s['median_us']:.2f} us, p95 "
        f"{s['p95_us']:.2f} us (goal: median <= 10 us); Python reference median {s['python_median_us']:.2f} us "
        f"({s['python_median_us'] / s['median_us']:.1f}x); naive field on the same states: median "
        f"{s['naive_median_us']:.2f} us; timer overhead {s['timer_overhead_us']:.3f} us per call"
    )
    b = batch_update(sizes.batch_states, sizes.batch_repeats)
    lines.append(
        f"velocity_batch over {b['states']:,} states: {b['states_per_s'] / 1e6:.2f} million states/s "
        f"(goal: >= 2 million); Python reference's batch {b['python_states_per_s'] / 1e6:.2f} million states/s "
        f"({b['states_per_s'] / b['python_states_per_s']:.1f}x); scalar API {b['scalar_states_per_s'] / 1e3:.0f} "
        f"thousand states/s"
    )
    for row in region_build(sizes.region_obstacles, sizes.region_repeats):
        lines.append(
            f"Occlusion-free region, {row['obstacles']:>3} obstacles: exact median {row['exact_median_ms']:.2f} ms "
            f"(p95 {row['exact_p95_ms']:.2f} ms; goal for 20: <= 1 ms); modulation set median "
            f"{row['modulation_median_ms']:.2f} ms"
        )
    p = planner_build(sizes.planner_repeats)
    lines.append(f"Planner build, default scenario: median {p['median_ms']:.2f} ms, p95 {p['p95_ms']:.2f} ms")
    for row in flight_times(sizes.flight_repeats):
        goal = "; goal: <= 10 ms, steps <= 1 ms" if row["scenario"] == "default" else ""
        lines.append(
            f"Whole flight, {row['scenario']} ({row['steps']} steps; setup and metrics included): median "
            f"{row['median_ms']:.2f} ms, its steps {row['steps_median_ms']:.3f} ms{goal}; Python reference "
            f"{row['python_median_ms']:.2f} ms ({row['python_median_ms'] / row['median_ms']:.1f}x)"
        )
    base = None
    for row in multi_poi_update(sizes.poi_counts):
        base = base or row["median_us"]
        lines.append(
            f"Scalar update with {row['n_pois']} PoIs: median {row['median_us']:.2f} us ({row['median_us'] / base:.2f}x one PoI), "
            f"p95 {row['p95_us']:.2f} us; virtual obstacles built in {row['virtual_obstacles_ms']:.1f} ms (4 cm contour grid)"
        )
    from visplan import multi

    for row in multi.bench_table(sizes.poi_counts, repeats=sizes.virtual_repeats):
        lines.append(
            f"Virtual obstacles for {row['n_pois']} PoIs ({row['pairs']} pairs): analytic part {row['analytic_ms']:.2f} ms, "
            f"with the contoured joint part at 5 mm {row['total_ms']:.1f} ms"
        )
    row = sweep_row_cpu(sizes.sweep_seeds)
    lines.append(
        f"Sweep row (a CVF flight of a random scenario with its metrics, {row['runs']} runs): CPU median "
        f"{row['c_cpu_ms']:.2f} ms with the C kernel, {row['python_cpu_ms']:.2f} ms with the Python reference "
        f"({row['python_cpu_ms'] / row['c_cpu_ms']:.1f}x)"
    )
    onboard = onboard_figures()
    if isinstance(onboard, str):
        lines.append(f"Onboard (Cortex-M4F in QEMU): not measured ({onboard})")
    else:
        lines.append(
            f"Onboard (STM32F405 build, float, -Os; QEMU mps2-an386, instructions counted through -icount): kernel "
            f"code {onboard['text_bytes']:,} bytes, static data {onboard['data_bytes']} bytes, the default plan's "
            f"blob {onboard['blob_bytes']:,} bytes; stack {onboard['stack_bytes']:.0f} bytes measured "
            f"(frames of the deepest chain {onboard['frames_bytes']} bytes); field step {onboard['field_insns_mean']:.0f} "
            f"instructions mean, {onboard['field_insns_max']:.0f} max; guard {onboard['guard_insns_mean']:.0f} mean, "
            f"{onboard['guard_insns_max']:.0f} max (at one instruction a cycle, a field step takes "
            f"{onboard['field_insns_mean'] / 168:.1f} us at 168 MHz: a lower bound); against the host's float build "
            f"{onboard['vs_host_float']:.1e}, the double build {onboard['vs_double']:.1e} of the input bounds"
        )
    if include_optional:
        lines.extend(_optional_sections(s))
    return lines


def main(args: Sequence[str] | None = None) -> int:
    """``visplan bench [--quick]``: print the report; exit code 0. An argument it does not know
    raises :class:`visplan.errors.VisplanError` (the command line's exit code 2)."""
    parser = argparse.ArgumentParser(prog="visplan bench", description="The benchmark report: numbers measured "
                                     "in this process, each beside the run it is compared with.")
    parser.add_argument("--quick", action="store_true",
                        help="the core figures only, each measured briefly: a smoke run, too short to compare")
    options, unknown = parser.parse_known_args(list(args or []))
    if unknown:
        raise VisplanError(f"unrecognized arguments: {' '.join(unknown)} (see visplan bench --help)")
    lines = report(include_optional=False, sizes=QUICK) if options.quick else report()
    for line in lines:
        print(line, flush=True)
    return 0
