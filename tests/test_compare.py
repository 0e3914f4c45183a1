"""`visplan compare`: the table and the figures, and the table against an independent check."""

from __future__ import annotations

import dataclasses
import json
import math

import imageio.v3 as iio
import numpy as np
import pytest

from tests.checker import TOL, check_states, check_trajectory_json
from tests.conftest import SCENARIO_DIR
from visplan import compare as cmp
from visplan import report
from visplan.scenario import load_scenario

PLANNERS = ["cvf", "naive", "gvg", "occmpc"]


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """fig11 compared over 9 simulated seconds (long enough for the naive field to enter
    the occluded region and for the GVG's yaw rate to pass its bound)."""
    scn = load_scenario(SCENARIO_DIR / "fig11_one_obstacle.json")
    scn = dataclasses.replace(scn, planner=dataclasses.replace(scn.planner, t_max=9.0))
    out = tmp_path_factory.mktemp("compare")
    rows, runs = cmp.run_comparison(scn, out, PLANNERS)
    return scn, out, json.loads((out / "table.json").read_text()), rows, runs


@pytest.mark.slow
def test_compare_writes_its_table_figures_and_trajectories(compared):
    _, out, table, _, _ = compared
    assert [row["planner"] for row in table["rows"]] == PLANNERS
    markdown = (out / "table.md").read_text()
    for name in PLANNERS:
        assert sum(line.startswith(f"| {name} |") for line in markdown.splitlines()) == 1
        assert (out / f"trajectory_{name}.json").is_file()
    for figure in cmp.FIGURES:
        image = iio.imread(out / figure)
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 300
        # Not a blank canvas: a drawn figure has many distinct colours.
        assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50


def _maximum(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(finite.max()) if finite.size else None


@pytest.mark.slow
def test_table_matches_an_independent_recomputation_from_the_trajectory_files(compared):
    scn, out, table, _, _ = compared
    bounds = np.asarray(scn.input_bounds)
    for row in table["rows"]:
        d = json.loads((out / row["trajectory"]).read_text())
        check = check_trajectory_json(d)
        for kind in cmp.VIOLATIONS:
            expected = _maximum(check.margins[kind])
            got = row["max_violation"][kind]
            if expected is None:
                assert got is None, (row["planner"], kind)
            else:
                assert got == pytest.approx(expected, abs=1e-9), (row["planner"], kind)
        lost = np.zeros(len(d["state"]), dtype=bool)
        for kind in ("fov_h", "fov_v", "front", "occlusion"):
            lost |= check.margins[kind] > TOL
        assert row["poi_lost_share"] == pytest.approx(lost.mean(), abs=1e-12)
        states = np.asarray(d["state"])
        length = np.sum(np.linalg.norm(np.diff(states[:, :3], axis=0), axis=1))
        assert row["path_length_m"] == pytest.approx(length, rel=1e-12)
        inputs = np.asarray(d["input"])
        ratio = np.abs(inputs).max(axis=0) / bounds
        assert [row["input_ratio"][a] for a in cmp.AXES] == pytest.approx(ratio.tolist())
        assert row["reached"] == d["reached"]
        assert row["time_to_goal_s"] == d["time_to_goal"]
        assert row["update_time_us"] == d["metrics"]["update_time_us"]


@pytest.mark.slow
def test_the_comparison_shows_the_baselines_failures(compared):
    """Within the first seconds the naive field is occluded and the GVG overturns the
    yaw-rate bound; the CVF breaks nothing."""
    _, _, table, _, _ = compared
    rows = {row["planner"]: row for row in table["rows"]}
    assert rows["naive"]["max_violation"]["occlusion"] > 0.1
    assert rows["naive"]["poi_lost_share"] > 0.1
    assert rows["gvg"]["input_ratio"]["wyaw"] > 1.5
    assert all(v is None or v <= TOL for v in rows["cvf"]["max_violation"].values())


def test_a_planner_that_refuses_gets_a_row_saying_why(tmp_path, minimal_scenario_dict):
    # Facing away from the PoI: the CVF refuses the start; the naive field flies anyway.
    minimal_scenario_dict["start"] = [-3.0, 2.5, 1.0, math.pi]
    minimal_scenario_dict["planner"] = {"t_max": 1.0}
    path = tmp_path / "away.json"
    path.write_text(json.dumps(minimal_scenario_dict))
    assert cmp.compare(path, tmp_path / "out", ["cvf", "naive"]) == 0
    table = json.loads((tmp_path / "out" / "table.json").read_text())
    cvf, naive = table["rows"]
    assert cvf["error"] and "start" in cvf["error"]
    assert naive["error"] is None and naive["max_violation"]["fov_h"] > 0.0
    assert "refused" in (tmp_path / "out" / "table.md").read_text()
    assert (tmp_path / "out" / "top_view.png").is_file()


@pytest.mark.slow
def test_report_claims_read_the_comparison(compared):
    _, _, _, rows, runs = compared
    by_name = {row.planner: row for row in rows}
    held, evidence = report.enters_occluded_region("naive")(by_name, runs)
    assert held and "occlusion margin +" in evidence
    held, evidence = report.exceeds_yaw_rate("gvg")(by_name, runs)
    assert held and "x its bound" in evidence
    held, evidence = report.loses_sight("cvf")(by_name, runs)
    assert not held
    held, evidence = report.admissible_and_converging("occmpc")(by_name, runs)
    assert not held and "did not reach the goal within 9 s" in evidence


def test_report_says_when_a_figure_has_no_bundled_analog(tmp_path):
    section = report.SECTIONS[-1]
    text = report.section_markdown(section, [], tmp_path / "figures", tmp_path)
    assert f"No `{section.prefix}*` analog is bundled yet" in text


@pytest.mark.slow
def test_report_section_runs_an_analog_and_links_its_figures(tmp_path):
    fig6 = report.SECTIONS[0]
    section = dataclasses.replace(fig6, planners=("cvf", "naive"))
    figure_dir = tmp_path / "figures"
    cases = report.run_section(section, ["fig6_fov45"], figure_dir)
    assert [held for held, _ in cases[0].verdicts] == [True, True]
    text = report.section_markdown(section, cases, figure_dir, tmp_path)
    links = [line.split("](")[1].rstrip(")") for line in text.splitlines() if line.startswith("![")]
    assert len(links) == len(cmp.FIGURES)
    assert all((tmp_path / link).is_file() for link in links)
    assert "| naive |" in text and "**yes**" in text


def test_varied_starts_are_admissible_spread_and_repeatable():
    scn = load_scenario(SCENARIO_DIR / "fig13_two_pois.json")
    starts = report.varied_starts(scn, 6)
    assert len(starts) == 6 and starts == report.varied_starts(scn, 6)
    check = check_states(scn, np.array(starts), [scn.segments()[0].pois] * len(starts))
    for kind in ("fov_h", "fov_v", "front", "occlusion", "collision", "standoff", "workspace"):
        assert check.maxima[kind] <= -0.05 + 1e-9, kind
    xy = np.array(starts)[:, :2]
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e9
    assert gaps.min() >= 0.4 - 1e-9
