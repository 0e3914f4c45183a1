"""Sweeps: the spec, a LocalCluster against serial runs, failing runs, the report.

The misbehaving planners are in ``tests/sweep_planners.py``; the runs import it in their own
processes, which find it because the tests put the repository on PYTHONPATH.
"""

from __future__ import annotations

import dataclasses
import json
import os
import textwrap
import tomllib
from pathlib import Path

import pytest

dask = pytest.importorskip("dask")
pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from distributed import Client, LocalCluster  # noqa: E402

from tests.conftest import ROOT  # noqa: E402
from tests.test_cli import assert_one_line_error, run_cli  # noqa: E402
from visplan.metrics import state_margins  # noqa: E402
from visplan.scenario import load_bundled_scenario  # noqa: E402
from visplan.sweep.engine import run_serial, run_sweep  # noqa: E402
from visplan.sweep.example import EXAMPLE  # noqa: E402
from visplan.sweep.report import write_report  # noqa: E402
from visplan.sweep.runs import TIMING_COLUMNS, columns  # noqa: E402
from visplan.sweep.spec import load_spec, parse_spec  # noqa: E402
from visplan.sweep.store import read_rows, row_files  # noqa: E402

SMALL_SPEC = {
    "name": "small",
    "time_limit_s": 60,
    "blocks": [
        {"scenarios": [{"random": {"kinds": ["crossing", "opposite"], "count": 2, "seed": 3}},
                       {"bundled": "fig11_one_obstacle"}],
         "planners": ["cvf", "naive", "straight"],
         "grid": {"planner.t_max": 40.0}},
        {"scenarios": [{"bundled": "fig6_fov45"}], "planners": ["gvg", "cvf"],
         "grid": {"camera.half_fov_h": [0.6, 0.8], "planner.t_max": 40.0}},
        {"start_grid": {"scenario": {"bundled": "fig13_two_pois"}, "spacing_m": 1.3},
         "planners": ["cvf"]},
    ],
}


@pytest.fixture(scope="module")
def repo_on_path():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(ROOT),
                                                               os.environ.get("PYTHONPATH")])))
        yield


@pytest.fixture(scope="module")
def client(repo_on_path):
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster, Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def small_sweep(client, tmp_path_factory):
    spec = parse_spec(SMALL_SPEC, ROOT)
    out = tmp_path_factory.mktemp("small")
    outcome = run_sweep(spec, out, client=client, stream=None)
    return spec, out, outcome


def test_spec_expands_blocks_into_distinct_stable_runs() -> None:
    spec = parse_spec(SMALL_SPEC, ROOT)
    grid = spec.start_grids[0]
    assert len(spec.runs) == 4 * 3 + 3 + 2 * 2 + len(grid.starts)
    assert len({run.run_id for run in spec.runs}) == len(spec.runs)
    assert [r.run_id for r in parse_spec(SMALL_SPEC, ROOT).runs] == [r.run_id for r in spec.runs]
    assert spec.parameters == ("planner.t_max", "camera.half_fov_h")
    scn = grid.source.scenario
    for start in grid.starts:
        assert max(state_margins(scn, start, scn.segments()[0].pois).values()) <= 0.0
    overlapping = {**SMALL_SPEC, "blocks": SMALL_SPEC["blocks"][:1] * 2}
    assert len(parse_spec(overlapping, ROOT).runs) == 4 * 3 + 3


def test_the_help_example_is_a_valid_spec() -> None:
    toml = textwrap.dedent(EXAMPLE.split("\n", 1)[1].split("\nScenario entries")[0])
    spec = parse_spec(tomllib.loads(toml), ROOT)
    assert len(spec.runs) >= 1000 and spec.start_grids


@pytest.mark.slow
def test_a_local_cluster_gives_the_serial_table(small_sweep) -> None:
    spec, out, outcome = small_sweep
    assert outcome.stored_before == 0 and sum(outcome.statuses.values()) == len(spec.runs)
    stored = read_rows(out)
    assert stored.column_names == [name for name, _ in columns(spec.parameters)]
    rows = {row["run_id"]: row for row in stored.to_pylist()}
    assert len(rows) == stored.num_rows == len(spec.runs)
    serial = run_serial(spec)
    assert {row["status"] for row in serial} <= {"done", "refused"}
    assert any(row["reached"] for row in serial) and any(row["max_occlusion"] > 0 for row in serial
                                                         if row["status"] == "done")
    for expected in serial:
        got = rows[expected["run_id"]]
        for name, _ in columns(spec.parameters):
            if name not in TIMING_COLUMNS:
                assert got[name] == expected.get(name), (expected["run_id"], name)


@pytest.mark.slow
def test_a_sweep_started_again_runs_nothing(small_sweep, client) -> None:
    spec, out, _ = small_sweep
    before = read_rows(out)
    outcome = run_sweep(spec, out, client=client, stream=None)
    assert outcome.stored_before == len(spec.runs) and not outcome.statuses
    assert read_rows(out).equals(before)


@pytest.mark.slow
def test_several_runs_per_task_give_the_same_table(small_sweep, client, tmp_path) -> None:
    spec, out, _ = small_sweep
    run_sweep(spec, tmp_path, client=client, runs_per_task=4, stream=None)
    drop = list(TIMING_COLUMNS)
    one, four = (read_rows(d).drop_columns(drop).sort_by("run_id") for d in (out, tmp_path))
    assert one.equals(four)


@pytest.mark.slow
def test_raising_hanging_and_dying_runs_become_rows(client, tmp_path) -> None:
    spec = parse_spec({"time_limit_s": 3, "blocks": [{
        "scenarios": [{"bundled": "fig11_one_obstacle"}],
        "planners": ["tests.sweep_planners:hanging_planner", "tests.sweep_planners:raising_planner",
                     "tests.sweep_planners:dying_planner", "cvf", "naive"]}]}, ROOT)
    outcome = run_sweep(spec, tmp_path, client=client, stream=None)
    rows = {row["planner"].rpartition(":")[2]: row for row in read_rows(tmp_path).to_pylist()}
    assert outcome.statuses == {"done": 2, "timeout": 1, "error": 1, "lost": 1}
    assert rows["hanging_planner"]["status"] == "timeout"
    assert "time limit of 3 s" in rows["hanging_planner"]["error"]
    assert rows["raising_planner"]["status"] == "error"
    assert rows["raising_planner"]["error"].startswith("RuntimeError: the planner broke down")
    assert rows["dying_planner"]["status"] == "lost"
    assert "killed by SIGKILL" in rows["dying_planner"]["error"]
    assert rows["cvf"]["status"] == rows["naive"]["status"] == "done"
    assert rows["cvf"]["reached"] and rows["cvf"]["max_occlusion"] < 0


@pytest.mark.slow
def test_a_run_that_kills_its_worker_is_a_row_and_the_sweep_ends(repo_on_path,
                                                                 tmp_path) -> None:
    spec = parse_spec({"blocks": [{
        "scenarios": [{"bundled": "fig6_fov45"}],
        "planners": ["naive", "tests.sweep_planners:worker_killing_planner"]}]}, ROOT)
    # Dask gives up on a task at the first worker that dies running it (by default it tries
    # three more workers, and this run would kill each of them). One task a thread on the
    # worker at a time: by default Dask hands a one-thread worker two, and the other run, queued
    # behind the killing one, died with it now and then.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}), \
            LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                         dashboard_address=":0") as cluster, Client(cluster) as own:
        outcome = run_sweep(spec, tmp_path, client=own, stream=None)
    rows = {row["planner"]: row for row in read_rows(tmp_path).to_pylist()}
    assert outcome.statuses == {"lost": 1, "done": 1}
    lost = rows["tests.sweep_planners:worker_killing_planner"]
    assert lost["status"] == "lost" and lost["error"].startswith("its worker died")
    assert rows["naive"]["status"] == "done"


@pytest.mark.slow
def test_the_report_has_its_tables_and_figures(small_sweep) -> None:
    spec, out, _ = small_sweep
    report = write_report(out)
    text = report.read_text(encoding="utf-8")
    for heading in ("## Per planner", "## Per planner and scenario category",
                    "## Worst margins", "## Against `camera.half_fov_h`",
                    "## Starts over `fig13_two_pois` (Fig. 13)", "## Failures", "## Cost"):
        assert heading in text
    figures = [line.split("](")[1].rstrip(")") for line in text.splitlines()
               if line.startswith("![")]
    assert "figures/start_grid_fig13_two_pois.png" in figures
    for figure in figures:
        assert (out / figure).stat().st_size > 5000, figure
    cvf_runs = sum(run.planner == "cvf" for run in spec.runs)
    assert f"| `cvf` | {cvf_runs} |" in (out / "summary.md").read_text(encoding="utf-8")


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("name", "text", "needles"),
    [
        ("a.json", "{", ["a.json", "not valid JSON"]),
        ("a.toml", "name = ", ["a.toml", "not valid TOML"]),
        ("a.json", "{}", ["a.json: blocks: missing"]),
        ("a.json", '{"blocks": [{"scenarios": [{"bundled": "default"}], "planners": ["mpc"]}]}',
         ["blocks[0].planners[0]", "unknown planner 'mpc'"]),
        ("a.json", '{"blocks": [{"scenarios": [{"bundled": "nope"}], "planners": ["cvf"]}]}',
         ["blocks[0].scenarios[0].bundled", "no bundled scenario 'nope'"]),
        ("a.json", '{"blocks": [{"scenarios": [{"file": "missing.json"}], "planners": ["cvf"]}]}',
         ["blocks[0].scenarios[0].file", "missing.json", "cannot read"]),
        ("a.json", '{"blocks": [{"scenarios": [{"random": {"count": 0}}], "planners": ["cvf"]}]}',
         ["blocks[0].scenarios[0].random.count", "at least 1"]),
        ("a.json", '{"blocks": [{"scenarios": [{"random": {"count": 2, "kinds": ["far"]}}],'
                   ' "planners": ["cvf"]}]}', ["blocks[0].scenarios[0].random.kinds[0]", "far"]),
        ("a.json", '{"blocks": [{"scenarios": [{"bundled": "default"}], "planners": ["cvf"],'
                   ' "grid": {"planner.gain": [1, -1]}}]}',
         ["blocks[0].grid", "planner.gain", "must be above 0"]),
        ("a.json", '{"blocks": [{"scenarios": [{"bundled": "default"}], "planners": ["cvf"],'
                   ' "grid": {"planner.speed": [1]}}]}',
         ["blocks[0].grid.planner.speed", "not a sweepable parameter"]),
        ("a.json", '{"blocks": [{"scenarios": [{"bundled": "default"}], "planners": ["cvf"],'
                   ' "grid": {"planner.gain": ["fast"]}}]}',
         ["blocks[0].grid.planner.gain[0]", "expected a number"]),
        ("a.json", '{"time_limit_s": 0, "blocks": []}', ["time_limit_s", "must be positive"]),
        ("a.json", '{"blocks": [{"planners": ["cvf"], "start_grid": {"scenario": '
                   '{"bundled": "default"}, "spacing_m": 0.5}, "extra": 1}]}',
         ["blocks[0].extra", "unknown key"]),
    ],
    ids=["json", "toml", "no-blocks", "planner", "bundled", "file", "count", "kind",
         "grid-value", "grid-key", "grid-type", "time-limit", "unknown-key"],
)
def test_a_bad_spec_is_one_line_naming_the_field(capsys, tmp_path, name, text, needles) -> None:
    spec = _write(tmp_path, name, text)
    code, out, err = run_cli(capsys, "sweep", spec, "--out", tmp_path / "out")
    assert code == 2 and not out
    assert_one_line_error(err, *needles)
    assert not (tmp_path / "out").exists()


def test_a_spec_file_is_read_relative_to_its_folder(tmp_path) -> None:
    scenario = json.loads((ROOT / "assets/scenarios/fig11_one_obstacle.json").read_text())
    (tmp_path / "mine.json").write_text(json.dumps({**scenario, "name": "mine"}))
    spec = load_spec(_write(tmp_path, "s.toml", '[[blocks]]\nplanners = ["cvf"]\n'
                            'scenarios = [{ file = "mine.json" }]\n'))
    expected = dataclasses.replace(load_bundled_scenario("fig11_one_obstacle"), name="mine")
    assert [(r.source.label, r.source.scenario) for r in spec.runs] == [("mine", expected)]


def test_an_empty_sweep_folder_is_bad_input(capsys, tmp_path) -> None:
    code, _, err = run_cli(capsys, "sweep-report", tmp_path)
    assert code == 2
    assert_one_line_error(err, "no rows-*.parquet files")
    assert not row_files(tmp_path)
