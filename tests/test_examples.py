"""The numbered examples run as a user runs them, and do what their docstrings say."""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NUMBERED = sorted(EXAMPLES.glob("[0-9][0-9]_*.py"))


def run_example(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXAMPLES / name), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_the_examples_are_numbered_and_explained() -> None:
    assert [p.name[:3] for p in NUMBERED] == ["01_", "02_", "03_", "04_", "05_", "06_"]
    for path in [*NUMBERED, EXAMPLES / "fly_with_cflib.py"]:
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")))
        assert doc is not None and len(doc) > 300, path.name
        assert f"examples/{path.name}" in doc, f"{path.name}: its docstring shows how to run it"


def test_plan_a_scenario_writes_a_trajectory_the_commands_read(tmp_path) -> None:
    done = run_example("01_plan_a_scenario.py", "--out", "traj.json", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "reached the goal" in done.stdout and "violated: nothing" in done.stdout
    traj = json.loads((tmp_path / "traj.json").read_text())
    assert traj["format"] == "visplan-trajectory" and traj["reached"]


def test_plan_a_scenario_names_a_bad_file_in_one_line(tmp_path) -> None:
    (tmp_path / "bad.json").write_text('{"format": "visplan-scenario", "version": 1}')
    done = run_example("01_plan_a_scenario.py", "bad.json", cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.startswith("bad.json: ") and len(done.stderr.strip().splitlines()) == 1


def test_camera_view_saves_views_and_finds_every_visible_tag(tmp_path) -> None:
    done = run_example("02_camera_view.py", "--views", "3", "--out", "views", cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    images = sorted((tmp_path / "views").glob("view_*.png"))
    assert len(images) == 3
    assert cv2.imread(str(images[0]), cv2.IMREAD_GRAYSCALE).shape == (324, 324)
    assert "geometry says visible" in done.stdout


@pytest.mark.slow
def test_compare_writes_the_table_and_shows_the_baselines_losing_sight(tmp_path) -> None:
    done = run_example("03_compare.py", "--planners", "cvf", "naive", "--out", "compare", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    rows = {row["planner"]: row for row in json.loads((tmp_path / "compare" / "table.json").read_text())["rows"]}
    assert rows["cvf"]["max_violation"]["occlusion"] <= 1e-9 < rows["naive"]["max_violation"]["occlusion"]
    assert "tab:blue" in done.stdout and (tmp_path / "compare" / "top_view.png").is_file()


def test_export_writes_both_flight_files(tmp_path) -> None:
    done = run_example("04_export.py", "--out", "flight", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "flight" / "flight.csv").is_file()
    header, *samples = (tmp_path / "flight" / "setpoints.csv").read_text().splitlines()
    assert len(samples) > 50 * 13  # 50 Hz over a flight longer than the plan's 13.8 s


@pytest.mark.slow
def test_sweep_prints_one_row_per_run(tmp_path) -> None:
    done = run_example("05_sweep.py", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "12 runs"
    assert len([line for line in lines[2:] if " done " in line]) == 12


def test_a_planner_registered_outside_the_package_flies_through_run_compare_and_a_sweep(tmp_path) -> None:
    done = run_example("06_own_planner.py", "--out", "own", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "visplan run: exit code 0" in done.stdout and "visplan compare: exit code 0" in done.stdout
    traj = json.loads((tmp_path / "own" / "lookat.json").read_text())
    assert traj["planner"] == "lookat" and traj["reached"]
    rows = {row["planner"]: row for row in json.loads((tmp_path / "own" / "compare" / "table.json").read_text())["rows"]}
    assert list(rows) == ["cvf", "naive", "lookat"]
    # Its yaw follows the point's bearing: it keeps the point in view where the naive field loses it.
    assert rows["lookat"]["max_violation"]["fov_h"] < 0.0 < rows["naive"]["max_violation"]["fov_h"]
    swept = dict(re.findall(r"^sweep, (\w+): 3 of 3 runs done; largest occlusion margin (\S+) m", done.stdout, re.M))
    # Random crossing scenarios: the CVF keeps the point in sight, the planner blind to occlusion does not.
    assert float(swept["cvf"]) < 0.0 < float(swept["lookat"])
