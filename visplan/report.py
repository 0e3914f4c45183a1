"""The evaluation report: ``docs/evaluation.md`` regenerated from the bundled figure analogs.

``visplan report [--out docs/]`` lands here. For each of the paper's Figs. 6, 11, 12 and 13 it
runs :func:`visplan.compare.run_comparison` on the bundled analogs (``fig6*``, ``fig11*``,
``fig12*``, ``fig13*``), copies the figures and tables to ``OUT/figures/<scenario>/`` and
sets each claim of the paper next to what the run shows, held or not: a baseline that does
not fail the way the paper says is reported as such. Then every planner runs on seeded random
scenarios, the rates of the sweep stored in ``OUT/sweep`` are included when there is one, and a
last section measures the OccMPC's solve time per control step against one CVF update, in
this one process, and how the OccMPC's behaviour depends on its slack weights.
"""

from __future__ import annotations

import math
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import casadi
import numpy as np

from visplan import metrics
from visplan.atomic import write_atomic
from visplan.baselines.occmpc import OccMpcParams, bench_solve_times, closed_loop
from visplan.compare import (
    FIGURES,
    VIOLATIONS,
    VISIBILITY,
    Row,
    format_number,
    plot_top_view,
    row_of,
    run_comparison,
    run_planners,
)
from visplan.fields.cvf import Planner
from visplan.metrics import VIOLATION_TOL
from visplan.random_scenarios import KINDS, random_scenario
from visplan.scenario import Scenario, bundled_scenarios, load_bundled_scenario
from visplan.simulate import Trajectory
from visplan.start_grid import OUTCOMES, plot_start_grid, start_grid

Rows = dict[str, Row]
Runs = dict[str, Trajectory]


@dataclass(frozen=True)
class Claim:
    """One statement of the paper and how to test it on a comparison's rows and runs."""

    statement: str
    test: Callable[[Rows, Runs], tuple[bool, str]]
    """``(held, evidence)``: whether the run bears the statement out, and the numbers."""


@dataclass(frozen=True)
class Section:
    """One figure of the paper and its bundled analogs."""

    figure: str
    prefix: str
    """Bundled scenarios whose names start with this are the figure's analogs."""
    planners: tuple[str, ...]
    setting: str
    """What the paper's figure shows, in our words."""
    claims: tuple[Claim, ...]
    varied_starts: int = 0
    """How many further admissible starts the CVF is flown from, towards the same goal."""


def _margin(row: Row, kind: str) -> float:
    value = row.max_violation.get(kind)
    return -math.inf if value is None else value


def _violated(row: Row, kinds: Sequence[str]) -> dict[str, float]:
    return {k: _margin(row, k) for k in kinds if _margin(row, k) > VIOLATION_TOL}


def _final_gap_m(traj: Trajectory) -> float:
    goal = np.asarray(traj.scenario.segments()[-1].goal[:3])
    return float(np.linalg.norm(traj.state[-1, :3] - goal))


def _outcome(row: Row, runs: Runs) -> str:
    """Reached or not, and for a run that did not, how far it stopped from the goal."""
    if row.error is not None:
        return f"refused the scenario ({row.error})"
    if row.reached:
        return f"reached the goal in {row.time_to_goal_s:.1f} s"
    traj = runs[row.planner]
    return (f"did not reach the goal within {traj.t[-1]:.0f} s (stopped "
            f"{_final_gap_m(traj):.2f} m from it)")


def _list(violations: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:+.3f}" for k, v in violations.items()) or "none"


def admissible_and_converging(planner: str, kinds: Sequence[str] = VIOLATIONS) -> Callable:
    """The planner reaches the goal and breaks none of ``kinds``."""

    def test(rows: Rows, runs: Runs) -> tuple[bool, str]:
        row = rows[planner]
        broken = _violated(row, kinds)
        held = row.error is None and row.reached and not broken
        return held, f"{planner} {_outcome(row, runs)}; violated: {_list(broken)}"

    return test


def loses_sight(planner: str) -> Callable:
    """Some watched PoI leaves the FoV or is occluded along the planner's run."""

    def test(rows: Rows, runs: Runs) -> tuple[bool, str]:
        row = rows[planner]
        broken = _violated(row, VISIBILITY)
        evidence = (f"{planner} {_outcome(row, runs)}; visibility margins violated: "
                    f"{_list(broken)}; PoI lost in {100 * row.poi_lost_share:.1f} % of the steps")
        return bool(broken), evidence

    return test


def exceeds_yaw_rate(planner: str) -> Callable:
    """The planner's yaw rate passes its bound somewhere along the run."""

    def test(rows: Rows, runs: Runs) -> tuple[bool, str]:
        ratio = rows[planner].input_ratio["wyaw"]
        return ratio > 1.0 + VIOLATION_TOL, f"{planner}: largest yaw rate = {ratio:.2f} x its bound"

    return test


def enters_occluded_region(planner: str) -> Callable:
    """Some watched PoI is occluded along the planner's run."""

    def test(rows: Rows, runs: Runs) -> tuple[bool, str]:
        row = rows[planner]
        occ = _margin(row, "occlusion")
        evidence = (f"{planner}: largest occlusion margin {occ:+.3f} m; {planner} "
                    f"{_outcome(row, runs)}")
        if occ <= VIOLATION_TOL and row.error is None and not row.reached:
            evidence += (f"; so it never entered the occluded region (its line of sight kept "
                         f"{-occ:.3f} m from the obstacles) but did not converge either, a "
                         "failure of a different kind")
        return occ > VIOLATION_TOL, evidence

    return test


SECTIONS = (
    Section(
        "Fig. 6", "fig6", ("cvf", "naive", "gvg", "occmpc"),
        "One PoI, no obstacle, a horizontal half FoV of 45 degrees: the CVF against the bare "
        "attraction field `g = y_g - y`.",
        (Claim("The CVF converges while the PoI stays in the FoV.",
               admissible_and_converging("cvf")),
         Claim("The attraction field alone lets the PoI leave the FoV.", loses_sight("naive"))),
    ),
    Section(
        "Fig. 11", "fig11", ("cvf", "gvg", "occmpc", "naive"),
        "One obstacle between the straight path and the PoI, bounds 0.5 / 0.5 / 0.2 / 0.3: "
        "the CVF against the GVG planner with its fixed-yaw policy and against OccMPC.",
        (Claim("The CVF converges with every constraint and input bound kept.",
               admissible_and_converging("cvf")),
         Claim("The GVG planner converges with the PoI in sight (FoV and occlusion).",
               admissible_and_converging("gvg", VISIBILITY + ("collision",))),
         Claim("The GVG planner's yaw rate exceeds its bound.", exceeds_yaw_rate("gvg")),
         Claim("OccMPC, with the straight line to the goal as reference, enters the occluded "
               "region.", enters_occluded_region("occmpc"))),
    ),
    Section(
        "Fig. 12", "fig12", ("cvf", "naive", "gvg", "occmpc"),
        "Height changes with a vertical bound of 0.2 m/s: the full 4-D planner, with the "
        "horizontal and vertical FoV and the obstacle distance over time.",
        (Claim("The CVF's horizontal FoV, vertical FoV and obstacle margins stay non-positive "
               "throughout, and it converges.", admissible_and_converging("cvf")),),
    ),
    Section(
        "Fig. 13", "fig13", ("cvf", "naive", "gvg", "occmpc"),
        "Two PoIs, one goal, several starts: the CVF avoids the occluded region and the "
        "virtual obstacle where the two PoIs cannot be seen together.",
        (Claim("For every tested start, the CVF converges with FoV and occlusion kept for both "
               "PoIs.", admissible_and_converging("cvf")),),
        varied_starts=8,
    ),
)
"""The figures of the paper's evaluation, in order."""


@dataclass(frozen=True)
class Case:
    """One analog run: its scenario, rows, runs and claim verdicts."""

    scenario: Scenario
    rows: Rows
    runs: Runs
    verdicts: tuple[tuple[bool, str], ...]


def run_section(section: Section, names: Sequence[str], figure_dir: Path) -> list[Case]:
    """Compare on every analog of ``section``; figures and tables go to ``figure_dir/<name>``."""
    cases = []
    for name in names:
        scn = load_bundled_scenario(name)
        with tempfile.TemporaryDirectory() as tmp:
            rows, runs = run_comparison(scn, Path(tmp), section.planners)
            target = figure_dir / name
            target.mkdir(parents=True, exist_ok=True)
            for file_name in FIGURES + ("table.md", "table.json"):
                if (Path(tmp) / file_name).is_file():
                    shutil.copyfile(Path(tmp) / file_name, target / file_name)
        by_name = {row.planner: row for row in rows}
        verdicts = tuple(claim.test(by_name, runs) for claim in section.claims)
        cases.append(Case(scn, by_name, runs, verdicts))
    return cases


def varied_starts(scn: Scenario, count: int, margin_m: float = 0.05,
                  spacing_m: float = 0.4) -> list[tuple[float, float, float, float]]:
    """Up to ``count`` starts, spread over the plan, admissible with ``margin_m`` to spare.

    Candidates lie on a grid, at the watched PoIs' mean height, yawed at their centroid; of
    those whose every margin is at most ``-margin_m``, the ones farthest from the scenario's
    start and from each other are kept (farthest-point order, so the choice is repeatable).
    """
    segment = scn.segments()[0]
    p_poi = np.array([scn.poi(i).position for i in segment.pois], dtype=float)
    (x0, y0, _), (x1, y1, _) = scn.workspace.min, scn.workspace.max
    xs = np.arange(x0 + spacing_m / 2, x1, spacing_m)
    ys = np.arange(y0 + spacing_m / 2, y1, spacing_m)
    grid = np.array([(x, y) for x in xs for y in ys])
    centre = p_poi.mean(axis=0)
    yaw = np.arctan2(centre[1] - grid[:, 1], centre[0] - grid[:, 0])
    states = np.column_stack([grid, np.full(len(grid), centre[2]), yaw])
    margins = metrics.trajectory_margins(scn, states, [segment.pois] * len(states))
    worst = np.max(np.column_stack([m for m in margins.values()]), axis=1)
    admissible = states[worst <= -margin_m]
    chosen: list[np.ndarray] = []
    nearest = np.linalg.norm(admissible[:, :2] - np.asarray(scn.start[:2]), axis=1)
    while len(chosen) < count and len(admissible) and nearest.max() > 0.0:
        i = int(np.argmax(nearest))
        chosen.append(admissible[i])
        nearest = np.minimum(nearest, np.linalg.norm(admissible[:, :2] - admissible[i, :2], axis=1))
    return [(float(y[0]), float(y[1]), float(y[2]), float(y[3])) for y in chosen]


def run_starts(scn: Scenario, starts: Sequence[tuple[float, ...]], figure: Path) -> list[tuple]:
    """The CVF from each start, drawn together into ``figure``: ``(start, row, refusal,
    gvg_row)`` per start.

    Where the CVF refuses a start, the GVG baseline flies from it too (``gvg_row``): a GVG run
    that keeps every PoI in view shows that an admissible path did exist.
    """
    results, runs = [], {}
    for i, start in enumerate(starts):
        moved = replace(scn, start=start)
        trajs, refused = run_planners(moved, ["cvf"])
        if "cvf" not in refused:
            runs[f"start {i + 1}"] = trajs["cvf"]
            results.append((start, row_of(trajs["cvf"], ""), None, None))
            continue
        gvg_runs, _ = run_planners(moved, ["gvg"])
        gvg_row = row_of(gvg_runs["gvg"], "") if "gvg" in gvg_runs else None
        results.append((start, None, str(refused["cvf"]), gvg_row))
    figure.parent.mkdir(parents=True, exist_ok=True)
    plot_top_view(scn, runs, figure)
    return results


def starts_markdown(scn: Scenario, results: Sequence[tuple], figure: Path, out: Path) -> str:
    """A table of the CVF's runs from the varied starts, and their figure."""
    rel = os.path.relpath(figure, out).replace(os.sep, "/")
    flown = [row for _, row, _, _ in results if row is not None]
    clean = [row for row in flown if row.reached and not _violated(row, VIOLATIONS)]
    seen = [g for _, row, _, g in results if row is None and g is not None and g.reached
            and not _violated(g, VISIBILITY + ("collision",))]
    refused = len(results) - len(flown)
    if not refused:
        verdict = "The paper's claim holds for every start tested."
    elif seen:
        verdict = (f"From {len(seen)} of the refused starts the GVG baseline reaches the goal "
                   "with both PoIs in view throughout (its input bounds aside), so an "
                   "admissible path does exist there: the claim holds for the starts the CVF "
                   "accepts, not for every admissible one.")
    else:
        verdict = ("Whether an admissible path exists from the refused starts is not shown "
                   "here (the GVG baseline loses a PoI from each of them too).")
    lines = [f"#### `{scn.name}` from {len(results)} further starts", "",
             "Starts spread over the admissible set (every margin at most -5 cm, at the PoIs' "
             "mean height, yawed at their centroid), towards the same goal. The CVF flew "
             f"{len(flown)} of them and reached the goal with no violation from {len(clean)}; "
             f"it refused {refused}. {verdict}", "",
             "| | start [x, y, z, yaw] | CVF | violated | GVG from a refused start |",
             "|---|---|---|---|---|"]
    for i, (start, row, refusal, gvg_row) in enumerate(results):
        where = f"start {i + 1} | [" + ", ".join(f"{v:.2f}" for v in start) + "]"
        if row is None:
            gvg_text = "-" if gvg_row is None else (
                f"{'reached' if gvg_row.reached else 'not reached'}; violated: "
                f"{_list(_violated(gvg_row, VIOLATIONS))}")
            lines.append(f"| {where} | refused: {refusal} | - | {gvg_text} |")
            continue
        outcome = (f"reached in {row.time_to_goal_s:.1f} s" if row.reached
                   else "did not reach the goal")
        lines.append(f"| {where} | {outcome} | {_list(_violated(row, VIOLATIONS))} | |")
    lines += ["", f"![{scn.name}: the CVF from every start it accepted]({rel})", ""]
    return "\n".join(lines)


def starts_claim_row(scn: Scenario, results: Sequence[tuple]) -> str:
    """A line of the claims table for the CVF's runs from further starts."""
    clean = sum(1 for _, row, _, _ in results
                if row is not None and row.reached and not _violated(row, VIOLATIONS))
    refused = sum(1 for _, row, _, _ in results if row is None)
    verdict = "yes" if clean == len(results) else f"in {clean} of {len(results)} starts"
    return (f"| The same from further admissible starts (listed below). | **{verdict}** | "
            f"`{scn.name}`: reached with no violation from {clean} of {len(results)} starts; "
            f"refused {refused} |")


def section_markdown(section: Section, cases: Sequence[Case], figure_dir: Path, out: Path,
                     extra_claims: Sequence[str] = ()) -> str:
    """The section of one figure: claims against runs (``extra_claims``: further lines of
    that table), then each analog's table and figures."""
    lines = [f"## {section.figure}", "", section.setting, ""]
    if not cases:
        lines += [f"No `{section.prefix}*` analog is bundled yet, so this figure is not "
                  "reproduced here.", ""]
        return "\n".join(lines)
    lines += ["| the paper says | held here? | what the run shows |", "|---|---|---|"]
    for i, claim in enumerate(section.claims):
        held = [case.verdicts[i][0] for case in cases]
        verdict = ("yes" if all(held) else "no" if not any(held)
                   else f"in {sum(held)} of {len(held)} cases")
        evidence = "<br>".join(f"`{case.scenario.name}`: {case.verdicts[i][1]}"
                               for case in cases)
        lines.append(f"| {claim.statement} | **{verdict}** | {evidence} |")
    lines += [*extra_claims, ""]
    for case in cases:
        rel = os.path.relpath(figure_dir / case.scenario.name, out).replace(os.sep, "/")
        table = (figure_dir / case.scenario.name / "table.md").read_text(encoding="utf-8")
        lines += [f"### `{case.scenario.name}`", "", table, ""]
        lines += [f"![{case.scenario.name}: {figure}]({rel}/{figure})"
                  for figure in FIGURES if (figure_dir / case.scenario.name / figure).is_file()]
        lines.append("")
    return "\n".join(lines)


def _cost_markdown(cases: Sequence[Case]) -> str:
    """OccMPC per control step against the CVF per update on every analog; on the Fig. 11
    analogs, OccMPC with lighter slack weights too."""
    lines = ["## Computational cost", "",
             "The paper claims the CVF costs a fraction of an MPC. Measured here in one "
             "process: the OccMPC's IPOPT solve per control step (warm-started, horizon "
             "20 x 0.1 s, one solve per 10 Hz step, 30 s of closed loop) against one CVF "
             "update, as the simulator's controller call (with the guard, wall time) and as a "
             "bare `Planner.velocity` on the states of the CVF's run. Wall times move with the "
             "machine's load; process CPU times much less, so the ratios are taken on those "
             "where both exist.", "",
             "| scenario | OccMPC solve median / p95, wall [ms] | CPU median [ms] | converged | "
             "CVF controller call median, wall [us] | `Planner.velocity` CPU median [us] | "
             "solve / `velocity` (CPU) | solve / call (wall) |",
             "|---|---|---|---|---|---|---|---|"]
    for case in cases:
        stats = bench_solve_times(case.scenario)
        cvf = case.rows.get("cvf")
        call_us = cvf.update_time_us.get("median") if cvf is not None else None
        run = case.runs.get("cvf")
        bare_us = _planner_update_cpu_us(case.scenario, run.state) if run is not None else None
        lines.append(f"| `{case.scenario.name}` | {stats['median_ms']:.2f} / "
                     f"{stats['p95_ms']:.2f} | {stats['cpu_median_ms']:.2f} | "
                     f"{100 * stats['converged_share']:.0f} % | {format_number(call_us, 1)} | "
                     f"{format_number(bare_us, 1)} | "
                     f"{_ratio(stats['cpu_median_ms'] * 1e3, bare_us)} | "
                     f"{_ratio(stats['median_ms'] * 1e3, call_us)} |")
    lines += ["", "### OccMPC and its slack weights", "",
              "The OccMPC's soft constraints carry an L1 weight of 1000 per metre of "
              "violation, above the multipliers of the hard-constrained problem (an exact "
              "penalty), fixed before any run. The same scenarios with both slack weights "
              "100 and 10,000 times lighter, to see whether the failure the paper reports "
              "appears with softer penalties:", "",
              "| scenario | slack weights (L1, L2) | reached | max occlusion [m] | "
              "max fov_h [m] | PoI lost [% steps] |", "|---|---|---|---|---|---|"]
    for case in (c for c in cases if c.scenario.name.startswith("fig11")):
        default = OccMpcParams()
        row = case.rows["occmpc"]
        lines.append(_weights_line(case.scenario.name, default, row.reached,
                                   _margin(row, "occlusion"), _margin(row, "fov_h"),
                                   row.poi_lost_share))
        for scale in (1e-2, 1e-4):
            params = OccMpcParams(w_slack_l1=default.w_slack_l1 * scale,
                                  w_slack_l2=default.w_slack_l2 * scale)
            lines.append(_weights_line(case.scenario.name, params, *_closed_loop_summary(
                case.scenario, params)))
    lines.append("")
    return "\n".join(lines)


def random_markdown(seeds: Sequence[int], planners: Sequence[str], t_max_s: float) -> str:
    """Every planner on seeded random single-PoI scenarios: how often each one fails, how."""
    counts = {name: {"runs": 0, "refused": 0, "reached": 0, "clean": 0, "fov": 0,
                     "occlusion": 0, "collision": 0, "input": 0} for name in planners}
    lost = {name: [] for name in planners}
    for seed in seeds:
        scn = random_scenario(seed, KINDS[seed % len(KINDS)])
        scn = replace(scn, planner=replace(scn.planner, t_max=t_max_s))
        runs, refused = run_planners(scn, planners)
        for name in planners:
            c = counts[name]
            c["runs"] += 1
            if name in refused:
                c["refused"] += 1
                continue
            row = row_of(runs[name], "")
            c["reached"] += row.reached
            c["clean"] += not _violated(row, VIOLATIONS)
            c["fov"] += bool(_violated(row, ("fov_h", "fov_v", "front")))
            c["occlusion"] += bool(_violated(row, ("occlusion",)))
            c["collision"] += bool(_violated(row, ("collision",)))
            c["input"] += bool(_violated(row, ("input",)))
            lost[name].append(row.poi_lost_share)
    lines = ["## Beyond the figures: random scenarios", "",
             f"{len(seeds)} seeded random single-PoI scenarios (`visplan.random_scenarios`, "
             f"seeds {seeds[0]}-{seeds[-1]}, kinds {' / '.join(KINDS)} in turn: one to five "
             "random obstacles, start and goal admissible with the CVF's stated margins, the "
             "`crossing` ones with the straight path through the occluded region, the "
             "`opposite` ones on either side of the PoI), every planner with `t_max` = "
             f"{t_max_s:g} s. Shares of the runs:", "",
             "| planner | reached | no violation | FoV violated | occluded | collision | "
             "input bound exceeded | refused | median PoI lost [% steps] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name in planners:
        c = counts[name]
        share = {k: f"{100 * v / c['runs']:.0f} %" for k, v in c.items() if k != "runs"}
        median_lost = f"{100 * np.median(lost[name]):.1f}" if lost[name] else "-"
        lines.append(f"| {name} | {share['reached']} | {share['clean']} | {share['fov']} | "
                     f"{share['occlusion']} | {share['collision']} | {share['input']} | "
                     f"{share['refused']} | {median_lost} |")
    lines.append("")
    return "\n".join(lines)


def _flown_markdown() -> str:
    """The flown-tracking table (``visplan.fly``), or why it is missing."""
    try:
        from visplan.fly import tracking_markdown, tracking_rows

        return tracking_markdown(tracking_rows())
    except ModuleNotFoundError as err:
        return f"## Flown on a simulated Crazyflie\n\nNot measured: {err} (`pip install '.[sim]'`).\n"


def sweep_markdown(out: Path) -> str:
    """The rates of the sweep in ``out/sweep`` (its ``summary.md``, written by
    ``visplan sweep-report``) and a link to its report; nothing without one."""
    summary = out / "sweep" / "summary.md"
    if not summary.is_file():
        return ""
    return "\n".join([
        "## Beyond the figures: a sweep of many runs", "",
        "The claims above rest on a handful of scenarios; the sweep in `sweep/` (its spec "
        "`sweep/spec.toml`, run with `visplan sweep`, see `sweeps.md`) gives rates over many. "
        "Its [report](sweep/report.md) breaks them down by scenario category, constraint, "
        "swept parameter and start (the Fig. 13 map).", "",
        summary.read_text(encoding="utf-8").strip(), ""])


def _planner_update_cpu_us(scn: Scenario, states: np.ndarray, repeats: int = 5) -> float:
    """Median process CPU time of one ``Planner.velocity`` call over ``states`` [us].

    Each state is timed over ``repeats`` calls at once, since one call is short next to the
    CPU clock's own cost.
    """
    planner = Planner(scn)
    times = []
    for y in states:
        y = tuple(float(v) for v in y)
        tic = time.process_time()
        for _ in range(repeats):
            planner.velocity(y)
        times.append((time.process_time() - tic) / repeats)
    return float(np.median(times) * 1e6)


def _ratio(numerator: float, denominator: float | None) -> str:
    return f"{numerator / denominator:,.0f}x" if denominator else "-"


def _weights_line(name: str, params: OccMpcParams, reached: bool, occlusion_m: float,
                  fov_h_m: float, lost_share: float) -> str:
    return (f"| `{name}` | {params.w_slack_l1:g}, {params.w_slack_l2:g} | "
            f"{'yes' if reached else 'no'} | {occlusion_m:+.3f} | {fov_h_m:+.3f} | "
            f"{100 * lost_share:.1f} |")


def _closed_loop_summary(scn: Scenario, params: OccMpcParams) -> tuple[bool, float, float, float]:
    """OccMPC with ``params`` on the first segment: reached, max occlusion, max fov_h, lost."""
    states, _, _ = closed_loop(scn, params)
    segment = scn.segments()[0]
    margins = metrics.trajectory_margins(scn, states, [segment.pois] * len(states))
    lost = np.zeros(len(states), dtype=bool)
    for kind in VISIBILITY:
        lost |= margins[kind] > VIOLATION_TOL
    gap = np.linalg.norm(states[-1, :3] - np.asarray(segment.goal[:3]))
    return (bool(gap <= scn.planner.goal_tolerance[0]), float(np.max(margins["occlusion"])),
            float(np.max(margins["fov_h"])), float(lost.mean()))


HEADER = """# Evaluation: the CVF against the paper's baselines

This file is written by `visplan report` (`visplan/report.py`); do not edit it by hand. Every
number comes from runs made when it was written, on the bundled analogs of the paper's
figures (`assets/scenarios/fig*.json`). Each figure's section sets the paper's claims next
to what the runs show; a claim that does not hold here is marked **no**.

Planners: `cvf` the control vector field (with its guard); `naive` the attraction field
`g = y_g - y`; `gvg` a path along the generalised Voronoi graph of the region where the PoIs
are seen, followed at the position bounds, with the paper's fixed-yaw policy and its yaw rate
unclipped; `occmpc` a CasADi/IPOPT MPC with FoV and occlusion as soft constraints and the
straight line to the goal as reference (horizon 20 x 0.1 s, re-solved at 10 Hz,
warm-started; weights in `visplan/baselines/occmpc.py`). The baselines run without the CVF's
guard, so their violations show.

Margins are signed, in metres (`input` in m/s or rad/s), positive = violated, as [formats.md](formats.md)
defines them; "PoI lost" is the share of states with a watched PoI outside the FoV or
occluded. Update times are per controller call, so OccMPC's median is that of a held input;
its solve time per control step is in the last section.
"""


START_GRID_SCENARIOS = ("fig13_two_pois", "fig11_one_obstacle")
"""The bundled scenarios mapped start by start: the two-PoI one of Fig. 13 and a one-PoI one."""


def start_grid_markdown(figure_dir: Path, out: Path, n_side: int = 21) -> str:
    """Fig. 13 over the whole workspace: the CVF from ``n_side`` x ``n_side`` grid starts of
    each :data:`START_GRID_SCENARIOS`, counted by outcome, and their maps."""
    lines = ["## Which starts reach the goal (Fig. 13 over a grid)", "",
             f"The CVF from {n_side} x {n_side} grid starts towards each scenario's goal, each start "
             "yawed at the middle of the PoIs' joint window and at the middle of the height band "
             "there. The exact admissible set of those poses is shaded beside them (from a 2 cm "
             "grid, split into components by a flood fill): the goal is to reach the goal from every "
             "admissible start in the goal's component.", "",
             "| scenario | " + " | ".join(OUTCOMES) + " | admissible in the goal's component | of those reached |",
             "|---|" + "---|" * (len(OUTCOMES) + 2)]
    maps = []
    for name in START_GRID_SCENARIOS:
        grid = start_grid(load_bundled_scenario(name), n_side)
        figure = plot_start_grid(grid, figure_dir / name / "start_grid.png")
        in_component = sum(1 for s in grid.starts if s.in_goal_component)
        reached = grid.count("reached", True)
        counts = " | ".join(str(grid.count(outcome)) for outcome in OUTCOMES)
        lines.append(f"| `{name}` | {counts} | {in_component} | {reached} |")
        missed = [s for s in grid.starts if s.in_goal_component and s.outcome != "reached"]
        rel = os.path.relpath(figure, out).replace(os.sep, "/")
        maps.append(f"![{name}: outcome of every grid start]({rel})")
        for start in missed:
            pose = ", ".join(f"{v:.2f}" for v in start.pose)
            maps.append(f"- `{name}` [{pose}]: {start.outcome}; {start.detail}")
    return "\n".join(lines + [""] + maps + [""])


def guarantees_markdown(out: Path) -> str:
    """The hard-layout rates that ``benchmarks/guarantees.py`` measured, from
    ``out/guarantees.md`` (the benchmark writes it; the tests draw the same cases)."""
    path = out / "guarantees.md"
    if not path.is_file():
        return ("## Guarantees on hard legal layouts\n\nRun `python benchmarks/guarantees.py` "
                "to measure them (it writes `guarantees.md` here).\n")
    body = path.read_text(encoding="utf-8").split("\n", 1)[1]
    return "## Guarantees on hard legal layouts\n" + body


def report(out_dir: str | os.PathLike = "docs") -> int:
    """Regenerate ``out_dir/evaluation.md`` and ``out_dir/figures/``; returns 0."""
    out = Path(out_dir)
    figure_dir = out / "figures"
    figure_dir.mkdir(parents=True, exist_ok=True)
    names = bundled_scenarios()
    parts = [HEADER]
    all_cases: list[Case] = []
    for section in SECTIONS:
        analogs = [n for n in names if n.startswith(section.prefix)
                   and not n[len(section.prefix):][:1].isdigit()]
        cases = run_section(section, analogs, figure_dir)
        all_cases.extend(cases)
        claims, starts_parts = [], []
        for case in cases if section.varied_starts else ():
            figure = figure_dir / case.scenario.name / "starts.png"
            starts = varied_starts(case.scenario, section.varied_starts)
            results = run_starts(case.scenario, starts, figure)
            claims.append(starts_claim_row(case.scenario, results))
            starts_parts.append(starts_markdown(case.scenario, results, figure, out))
        parts.append(section_markdown(section, cases, figure_dir, out, claims))
        parts.extend(starts_parts)
    parts.append(start_grid_markdown(figure_dir, out))
    parts.append(guarantees_markdown(out))
    parts.append(random_markdown(range(20), ("cvf", "naive", "gvg", "occmpc"), 60.0))
    parts.append(_flown_markdown())
    parts.append(sweep_markdown(out))
    parts.append(_cost_markdown(all_cases))
    casadi_version = casadi.__version__  # pyright: ignore[reportAttributeAccessIssue] (set at import, not typed)
    parts.append(f"Measured on {platform.machine()} with {os.cpu_count()} cores, Python "
                 f"{platform.python_version()}, CasADi {casadi_version}.\n")
    write_atomic(out / "evaluation.md", "\n".join(parts))
    return 0
