"""``visplan sweep-report DIR``: a sweep's table as markdown, with its figures.

Reads every row stored in ``DIR`` (each run once) and writes ``DIR/report.md``, the figures in
``DIR/figures/`` and ``DIR/summary.md`` (the table per planner alone, which the evaluation
report includes). Rates are shares of each group's runs, with a 95 % Wilson interval where
a rate is the point; a run violates a constraint when its largest margin exceeds the
tolerance (docs/formats.md: positive margins are violations). The figures are drawn with
matplotlib's Agg canvas.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from visplan.baselines import CONTROLLERS, planner_colour
from visplan.compare import VIOLATIONS, occluded_geometry
from visplan.metrics import VIOLATION_TOL
from visplan.scenario import load_scenario
from visplan.sweep.engine import MANIFEST
from visplan.sweep.runs import FAILED
from visplan.sweep.store import read_rows

Row = dict[str, Any]

GROUPS = {"FoV": ("fov_h", "fov_v", "front"), "occlusion": ("occlusion",),
          "collision": ("collision",), "input bound": ("input",),
          "stand-off or workspace": ("standoff", "workspace")}
"""The constraint groups of the tables: a run violates a group if it violates any of them."""

MARGIN_PLOTS = ("fov_h", "fov_v", "occlusion", "collision", "input")

OUTCOMES = {"reached, no violation": "tab:green", "reached, violated": "tab:orange",
            "not reached": "tab:red", "refused": "0.6", "failed": "black"}
"""A run's outcome in the start-grid maps, and its colour."""

Z95 = 1.959964


def violated(row: Row, names: Sequence[str] = VIOLATIONS) -> bool:
    """Whether a flown run broke any of ``names``."""
    return any((row.get(f"max_{name}") or -math.inf) > VIOLATION_TOL for name in names)


def clean(row: Row) -> bool:
    """Reached the goal and broke no constraint."""
    return row["status"] == "done" and bool(row["reached"]) and not violated(row)


def outcome(row: Row) -> str:
    """The row's key of :data:`OUTCOMES`."""
    if row["status"] in FAILED:
        return "failed"
    if row["status"] == "refused":
        return "refused"
    if not row["reached"]:
        return "not reached"
    return "reached, violated" if violated(row) else "reached, no violation"


def wilson(successes: int, n: int) -> tuple[float, float]:
    """The 95 % Wilson score interval of a rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + Z95**2 / (2 * n)) / (1 + Z95**2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / (1 + Z95**2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _pct(k: int, n: int) -> str:
    return f"{100 * k / n:.0f} %" if n else "-"


def _pct_ci(k: int, n: int) -> str:
    if not n:
        return "-"
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.0f} % ({100 * lo:.0f}-{100 * hi:.0f})"


def _median(values: Sequence[float | None], digits: int = 2) -> str:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return f"{np.median(finite):.{digits}f}" if finite else "-"


def _count(rows: Sequence[Row], test: Callable[[Row], bool]) -> int:
    return sum(1 for row in rows if test(row))


def _by(rows: Sequence[Row], *keys: str) -> dict[tuple, list[Row]]:
    """``rows`` grouped by the values of ``keys`` (the first being the planner), in the
    planners' order, then by the other values."""
    groups: dict[tuple, list[Row]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in keys), []).append(row)
    order = _planners(rows)
    return dict(sorted(groups.items(), key=lambda kv: (order.index(kv[0][0]), kv[0][1:])))


def _planners(rows: Sequence[Row]) -> list[str]:
    """The planners of ``rows``: the registered ones in the registry's order, then others."""
    names = set(row["planner"] for row in rows)
    return [p for p in CONTROLLERS if p in names] + sorted(names.difference(CONTROLLERS))


def _table(head: Sequence[str], lines: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(cells) + " |" for cells in lines]
    return out + [""]


def _flown(row: Row) -> bool:
    return row["status"] == "done"


def planner_table(rows: Sequence[Row]) -> list[str]:
    """Reach and violation rates per planner, shares of its runs."""
    head = (["planner", "runs", "reached (95 % CI)", "reached, no violation (95 % CI)"]
            + [f"{group} violated" for group in GROUPS]
            + ["refused", "failed", "median time to goal [s]", "median path [m]",
               "median update [us]"])
    lines = []
    for (planner,), group in _by(rows, "planner").items():
        n = len(group)
        flown = [row for row in group if _flown(row)]
        lines.append(
            [f"`{planner}`", str(n), _pct_ci(_count(flown, lambda r: r["reached"]), n),
             _pct_ci(_count(group, clean), n)]
            + [_pct(_count(flown, lambda r, names=names: violated(r, names)), n)
               for names in GROUPS.values()]
            + [_pct(_count(group, lambda r: r["status"] == "refused"), n),
               _pct(_count(group, lambda r: r["status"] in FAILED), n),
               _median([r["time_to_goal_s"] for r in flown if r["reached"]], 1),
               _median([r["path_length_m"] for r in flown]),
               _median([r["update_median_us"] for r in flown], 1)])
    return _table(head, lines)


def category_table(rows: Sequence[Row]) -> list[str]:
    """The same rates per planner and scenario category."""
    head = (["planner", "category", "runs", "reached", "reached, no violation"]
            + [f"{group} violated" for group in ("FoV", "occlusion", "collision")]
            + ["refused", "failed"])
    lines = []
    for (planner, category), group in _by(rows, "planner", "category").items():
        n = len(group)
        flown = [row for row in group if _flown(row)]
        lines.append([f"`{planner}`", category, str(n),
                      _pct(_count(flown, lambda r: r["reached"]), n), _pct(_count(group, clean), n)]
                     + [_pct(_count(flown, lambda r, g=g: violated(r, GROUPS[g])), n)
                        for g in ("FoV", "occlusion", "collision")]
                     + [_pct(_count(group, lambda r: r["status"] == "refused"), n),
                        _pct(_count(group, lambda r: r["status"] in FAILED), n)])
    return _table(head, lines)


def margin_table(rows: Sequence[Row]) -> list[str]:
    """Per planner and constraint: how many flown runs broke it, their worst margins, and
    the median number of violating steps among those that did."""
    head = ["planner", "constraint", "flown runs", "violated in", "median worst margin",
            "95th percentile", "largest", "median violating steps (violating runs)"]
    lines = []
    for (planner,), group in _by([r for r in rows if _flown(r)], "planner").items():
        for name in MARGIN_PLOTS:
            worst = [r[f"max_{name}"] for r in group if r[f"max_{name}"] is not None]
            if not worst:
                continue
            bad = [r for r in group if violated(r, (name,))]
            steps = [r[f"steps_{name}"] for r in bad]
            lines.append([f"`{planner}`", name, str(len(group)), _pct(len(bad), len(group)),
                          _margin(float(np.median(worst))),
                          _margin(float(np.percentile(worst, 95))), _margin(max(worst)),
                          f"{np.median(steps):.0f}" if steps else "-"])
    return _table(head, lines)


def swept(rows: Sequence[Row], parameters: Sequence[str]) -> list[str]:
    """The grid keys that take more than one value in the table."""
    return [key for key in parameters
            if len({row.get(key) for row in rows if row.get(key) is not None}) > 1]


def _margin(value: float) -> str:
    """A margin with its sign; one too small for three decimals in scientific notation, so
    that a violation does not read as zero."""
    return f"{value:+.3f}" if value == 0.0 or abs(value) >= 5e-4 else f"{value:+.1e}"


def parameter_table(rows: Sequence[Row], key: str) -> list[str]:
    """Reached and reached-with-no-violation per value of ``key`` and planner (the planners
    whose runs set it)."""
    planners = _planners([row for row in rows if row.get(key) is not None])
    values = sorted({row[key] for row in rows if row.get(key) is not None})
    head = [key] + [f"`{p}` reached / no violation" for p in planners]
    lines = []
    for value in values:
        cells = [f"{value:g}"]
        for planner in planners:
            group = [r for r in rows if r["planner"] == planner and r.get(key) == value]
            n = len(group)
            cells.append(f"{_pct(_count(group, lambda r: _flown(r) and r['reached']), n)} / "
                         f"{_pct(_count(group, clean), n)} (of {n})" if n else "-")
        lines.append(cells)
    return _table(head, lines)


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def plot_rates(rows: Sequence[Row], path: Path) -> Path:
    """Reached and reached-with-no-violation per planner, bars with 95 % intervals."""
    planners = _planners(rows)
    fig = _figure(1.3 * len(planners) + 2.5, 3.6)
    ax = fig.add_subplot()
    x = np.arange(len(planners))
    for offset, (label, test) in zip((-0.2, 0.2), (
            ("reached", lambda r: _flown(r) and r["reached"]),
            ("reached, no violation", clean))):
        rates, low, high = [], [], []
        for planner in planners:
            group = [r for r in rows if r["planner"] == planner]
            k, n = _count(group, test), len(group)
            lo, hi = wilson(k, n)
            rates.append(k / n)
            low.append(max(0.0, k / n - lo))
            high.append(max(0.0, hi - k / n))
        ax.bar(x + offset, rates, 0.4, yerr=[low, high], capsize=3, label=label)
    ax.set_xticks(x, planners)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("share of runs")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    return path


def plot_margins(rows: Sequence[Row], path: Path) -> Path:
    """Distribution of each run's worst margin per constraint and planner (box: quartiles,
    whiskers: 5th-95th percentile); above the line at zero is a violation."""
    flown = [r for r in rows if _flown(r)]
    planners = _planners(flown)
    fig = _figure(3.2 * len(MARGIN_PLOTS), 3.6)
    axes = fig.subplots(1, len(MARGIN_PLOTS))
    for ax, name in zip(axes, MARGIN_PLOTS):
        data = [[r[f"max_{name}"] for r in flown if r["planner"] == p
                 and r[f"max_{name}"] is not None] for p in planners]
        shown = [(p, d) for p, d in zip(planners, data) if d]
        if shown:
            ax.boxplot([d for _, d in shown], tick_labels=[p for p, _ in shown],
                       whis=(5, 95), showfliers=False)
        ax.axhline(0.0, color="tab:red", lw=0.8)
        ax.set_title(f"worst {name} [{'m/s, rad/s' if name == 'input' else 'm'}]", fontsize=9)
        ax.tick_params(axis="x", labelrotation=45, labelsize=8)
    fig.savefig(path, dpi=110)
    return path


def plot_against(rows: Sequence[Row], key: str, path: Path, bins: np.ndarray | None = None,
                 label: str | None = None) -> Path:
    """Reached (dashed) and reached with no violation (solid) per planner against the
    column ``key``; ``bins``: edges for a continuous column, its values otherwise."""
    fig = _figure(5.5, 3.6)
    ax = fig.add_subplot()
    for planner in _planners(rows):
        group = [r for r in rows if r["planner"] == planner and r.get(key) is not None]
        if bins is None:
            centres = sorted({r[key] for r in group})
            members = [[r for r in group if r[key] == v] for v in centres]
        else:
            centres = list(0.5 * (bins[1:] + bins[:-1]))
            index = np.digitize([r[key] for r in group], bins[1:-1])
            members = [[r for r, i in zip(group, index) if i == k] for k in range(len(centres))]
        kept = [(c, m) for c, m in zip(centres, members) if m]
        xs = [c for c, _ in kept]
        (line,) = ax.plot(xs, [_count(m, clean) / len(m) for _, m in kept], marker="o",
                          color=planner_colour(planner), label=planner)
        ax.plot(xs, [_count(m, lambda r: _flown(r) and r["reached"]) / len(m) for _, m in kept],
                ls="--", color=line.get_color())
    ax.set_xlabel(label or key)
    ax.set_ylabel("share of runs")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=8, title="solid: no violation, dashed: reached", title_fontsize=7)
    fig.savefig(path, dpi=110)
    return path


def _fill(ax, geom, **style) -> None:
    for poly in shapely.get_parts(geom):
        if poly.geom_type == "Polygon" and poly.area > 1e-9:
            ax.fill(*poly.exterior.xy, **style)


def plot_start_grid(scn, rows: Sequence[Row], spacing_m: float, path: Path) -> Path:
    """Fig. 13's map for every planner: each start of the grid coloured by its outcome, over
    the obstacles, the region where a watched PoI is occluded, the PoIs and the goal."""
    planners = _planners(rows)
    fig = _figure(4.2 * len(planners) + 1.5, 4.4)
    axes = np.atleast_1d(fig.subplots(1, len(planners), squeeze=False)[0])
    (x0, y0, _), (x1, y1, _) = scn.workspace.min, scn.workspace.max
    hidden = occluded_geometry(scn, scn.segments()[0].pois)
    obstacles = shapely.union_all([shapely.Polygon(o.polygon) for o in scn.obstacles])
    for ax, planner in zip(axes, planners):
        _fill(ax, hidden, color="tab:brown", alpha=0.2, lw=0)
        _fill(ax, obstacles, color="0.45")
        for name, colour in OUTCOMES.items():
            cells = [r for r in rows if r["planner"] == planner and outcome(r) == name]
            for r in cells:
                ax.add_patch(_cell(r, spacing_m, colour))
            if cells:
                ax.plot([], [], marker="s", ls="none", color=colour, label=name)
        for poi in scn.pois:
            ax.plot(*poi.position[:2], marker="*", ms=13, color="gold", mec="black", ls="none")
        goal = scn.segments()[-1].goal
        ax.plot(goal[0], goal[1], marker="X", ms=10, color="tab:blue", mec="black", ls="none")
        ax.set_aspect("equal")
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_title(f"{planner}", fontsize=10)
        ax.legend(fontsize=7, loc="lower left")
    fig.suptitle(f"{scn.name}: outcome by start (star: PoI, cross: goal, brown: occluded, "
                 "blank: no admissible start)",
                 fontsize=10)
    fig.savefig(path, dpi=110)
    return path


def _cell(row: Row, spacing_m: float, colour: str):
    from matplotlib.patches import Rectangle

    side = 0.9 * spacing_m
    return Rectangle((row["start_x"] - side / 2, row["start_y"] - side / 2), side, side,
                     color=colour, alpha=0.85, lw=0)


def start_grid_table(rows: Sequence[Row]) -> list[str]:
    head = ["planner", "starts"] + list(OUTCOMES)
    lines = []
    for (planner,), group in _by(rows, "planner").items():
        counts = Counter(outcome(r) for r in group)
        lines.append([f"`{planner}`", str(len(group))] + [str(counts[k]) for k in OUTCOMES])
    return _table(head, lines)


def failure_table(rows: Sequence[Row], most: int = 15) -> list[str]:
    """The commonest reasons of failed runs, with how many runs each stopped."""
    reasons = Counter((r["status"], r["planner"], (r["error"] or "")[:160])
                      for r in rows if r["status"] in FAILED)
    if not reasons:
        return ["No run raised, hung or lost its process.", ""]
    lines = [[status, f"`{planner}`", str(n), error.replace("|", "\\|")]
             for (status, planner, error), n in reasons.most_common(most)]
    return _table(["status", "planner", "runs", "reason"], lines)


def cost_table(rows: Sequence[Row]) -> list[str]:
    """Wall and CPU time of a flown run per planner (the simulation, not the scenario's
    drawing), and what one core does in an hour at the mean CPU time."""
    head = ["planner", "flown runs", "median wall per run [s]", "95th percentile [s]",
            "median CPU per run [s]", "total CPU [min]", "runs per core-hour"]
    lines = []
    for (planner,), group in _by([r for r in rows if _flown(r)], "planner").items():
        wall = np.array([r["wall_s"] for r in group if r["wall_s"] is not None])
        cpu = np.array([r["cpu_s"] for r in group if r["cpu_s"] is not None])
        if not wall.size or not cpu.size:
            continue
        lines.append([f"`{planner}`", str(len(group)), f"{np.median(wall):.3f}",
                      f"{np.percentile(wall, 95):.3f}", f"{np.median(cpu):.3f}",
                      f"{cpu.sum() / 60:.1f}", f"{3600 / cpu.mean():,.0f}"])
    return _table(head, lines)


def _rel(path: Path, base: Path) -> str:
    return os.path.relpath(path, base).replace(os.sep, "/")


def write_report(sweep_dir: str | os.PathLike) -> Path:
    """Write ``report.md``, ``summary.md`` and ``figures/`` in ``sweep_dir``; returns the
    report's path. ``FileNotFoundError`` when the folder holds no rows."""
    out = Path(sweep_dir)
    rows = read_rows(out).to_pylist()
    manifest_path = out / MANIFEST
    manifest = json.loads(manifest_path.read_text(encoding="utf-8")) if manifest_path.is_file() else {}
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    statuses = Counter(r["status"] for r in rows)
    name = manifest.get("name", out.name)
    intro = (f"{len(rows)} runs ({', '.join(f'{n} {s}' for s, n in statuses.most_common())}) "
             f"of {len(_planners(rows))} planners over {len({r['scenario'] for r in rows})} "
             f"scenarios, each run stopped after {manifest.get('time_limit_s', '?'):g} s of wall "
             "time at most. Rates are shares of each planner's runs (a refused or failed run "
             "counts as not reaching the goal); a constraint is violated when its largest "
             f"margin exceeds {VIOLATION_TOL:g} (m, or m/s and rad/s for the input bound).")
    summary = [f"Sweep `{name}`: {intro}", "", *planner_table(rows)]
    parts = [f"# Sweep `{name}`", "",
             f"Written by `visplan sweep-report` from the table in this folder "
             f"(`rows-*.parquet`). {intro}", "",
             "## Per planner", "", *planner_table(rows),
             f"![reach rates per planner]({_rel(plot_rates(rows, figures / 'rates.png'), out)})",
             "", "## Per planner and scenario category", "", *category_table(rows),
             "## Worst margins", "",
             "Each flown run's largest margin per constraint (box: quartiles, whiskers: 5th "
             "and 95th percentiles; above zero is a violation).", "",
             f"![margins]({_rel(plot_margins(rows, figures / 'margins.png'), out)})", "",
             *margin_table(rows)]
    for key in swept(rows, manifest.get("parameters", [])):
        figure = plot_against([r for r in rows if r.get(key) is not None], key,
                              figures / f"against_{key}.png")
        parts += [f"## Against `{key}`", "", *parameter_table(rows, key),
                  f"![rates against {key}]({_rel(figure, out)})", ""]
    fov = [r for r in rows if r["half_fov_h"] is not None]
    if len({round(r["half_fov_h"], 3) for r in fov}) > 3:
        figure = plot_against([{**r, "half_fov_h_deg": math.degrees(r["half_fov_h"])}
                               for r in fov], "half_fov_h_deg", figures / "against_fov.png",
                              np.arange(25.0, 65.1, 5.0), "horizontal half FoV of the scenario [deg]")
        parts += ["## Against the scenario's horizontal half FoV", "",
                  "Random scenarios draw their FoV; the runs binned by it (5 degree bins):", "",
                  f"![rates against the half FoV]({_rel(figure, out)})", ""]
    for grid in manifest.get("start_grids", []):
        grid_rows = [r for r in rows if r["category"] == "start grid"
                     and r["scenario"] == grid["scenario"]]
        if not grid_rows:
            continue
        scn = load_scenario(out / grid["file"])
        figure = plot_start_grid(scn, grid_rows, grid["spacing_m"],
                                 figures / f"start_grid_{grid['scenario']}.png")
        parts += [f"## Starts over `{grid['scenario']}` (Fig. 13)", "",
                  f"Every start of a {grid['spacing_m']:g} m grid that keeps the exact "
                  "constraints (yawed at the PoIs), towards the scenario's goal.", "",
                  *start_grid_table(grid_rows), f"![start grid]({_rel(figure, out)})", ""]
    parts += ["## Failures", "", *failure_table(rows), "## Cost", "", *cost_table(rows)]
    if manifest.get("spec"):
        parts += ["## The spec", "", "```", manifest["spec"].strip(), "```", ""]
    (out / "summary.md").write_text("\n".join(summary), encoding="utf-8")
    report = out / "report.md"
    report.write_text("\n".join(parts), encoding="utf-8")
    return report
