"""The ``visplan`` command: parsing, exit codes, one-line errors, dispatch, packaging."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import tomllib
import types
from pathlib import Path
from typing import Any

import pytest

from tests.checker import check_trajectory_json
from tests.conftest import ROOT, SCENARIO_DIR, bundled_scenario_paths
from visplan.baselines import CONTROLLERS
from visplan.cli import COMMANDS, OPTIONAL_PACKAGES, build_parser, main
from visplan.random_scenarios import KINDS

DEFAULT = SCENARIO_DIR / "default.json"
FIG6 = SCENARIO_DIR / "fig6_fov45.json"


def run_cli(capsys: pytest.CaptureFixture[str], *argv: Any) -> tuple[int, str, str]:
    """``main(argv)`` with argparse's SystemExit turned into the exit code."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(err: str, *needles: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


# ----------------------------------------------------------------------- parsing


@pytest.mark.parametrize("command", [*COMMANDS, None])
def test_help_exits_zero(capsys, command) -> None:
    code, out, _ = run_cli(capsys, *([command] if command else []), "--help")
    assert code == 0 and "usage: visplan" in out


def test_every_documented_command_is_there() -> None:
    assert set(COMMANDS) | {"bench"} == {
        "serve", "run", "check", "compare", "report", "film", "export", "fly", "review", "sweep",
        "sweep-report", "bench"
    }
    args = build_parser().parse_args(["serve"])
    assert (args.host, args.port, args.scenario) == ("127.0.0.1", 8080, None)
    assert args.workdir == Path("~/.visplan")


def _choices(parser, command: str, option: str) -> tuple[str, ...]:
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    return tuple(next(a for a in sub._actions if option in a.option_strings).choices)


def test_the_planner_options_offer_the_registry_as_it_is_when_the_parser_is_built(monkeypatch) -> None:
    assert _choices(build_parser(), "run", "--planner") == tuple(CONTROLLERS)
    monkeypatch.setitem(CONTROLLERS, "mine", CONTROLLERS["naive"])
    parser = build_parser()
    for command, option in (("run", "--planner"), ("compare", "--planners")):
        assert _choices(parser, command, option) == tuple(CONTROLLERS) and "mine" in tuple(CONTROLLERS)
    assert parser.parse_args(["run", "x.json", "--planner", "mine"]).planner == "mine"


def _listed(row: str, before: str) -> tuple[str, ...]:
    """The names written as a list of code spans right after ``before`` in ``row``."""
    listed = re.search(re.escape(before) + r"((?:`[^`]+`(?:, )?)+)", row)
    assert listed is not None, row
    return tuple(re.findall(r"`([^`]+)`", listed.group(1)))


def test_the_sweep_docs_list_the_registered_planners_and_the_random_kinds() -> None:
    rows = {line.split("|")[1].strip(): line for line in
            (ROOT / "docs" / "sweeps.md").read_text(encoding="utf-8").splitlines() if line.startswith("| `")}
    assert _listed(rows["`planners`"], "registered names (") == tuple(CONTROLLERS)
    assert _listed(rows["`scenarios`"], "`kinds` among ") == KINDS


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        ([], "choose a command"),
        (["launch"], "invalid choice"),
        (["run"], "SCENARIO"),
        (["run", DEFAULT, "--planner", "bogus"], "--planner"),
        (["run", DEFAULT, "--frobnicate"], "unrecognized"),
        (["serve", "--port", "99999"], "1..65535"),
        (["serve", "--port", "http"], "not a port"),
        (["compare", DEFAULT], "--out"),
        (["export", "t.json", "--format", "pdf", "--out", "x"], "--format"),
        (["export", "t.json", "--format", "setpoints-csv", "--out", "x", "--rate", "0"],
         "--rate"),
    ],
    ids=["nothing", "unknown", "no-scenario", "bad-planner", "bad-option", "port-range",
         "port-text", "compare-no-out", "export-format", "export-rate"],
)
def test_usage_errors_are_one_line_and_exit_2(capsys, argv, needle) -> None:
    code, out, err = run_cli(capsys, *argv)
    assert code == 2 and out == ""
    assert_one_line_error(err, needle)


# ------------------------------------------------------------------- bad scenarios


def _write(tmp_path: Path, name: str, content: str | dict[str, Any]) -> Path:
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


@pytest.mark.parametrize("command", ["run", "check", "compare", "serve"])
def test_bad_scenario_files_exit_2_naming_file_and_field(
    capsys, tmp_path, minimal_scenario_dict, command
) -> None:
    extra = ["--out", tmp_path / "out"] if command == "compare" else []
    missing = tmp_path / "missing.json"
    code, _, err = run_cli(capsys, command, missing, *extra)
    assert code == 2
    assert_one_line_error(err, str(missing), "cannot read")

    garbled = _write(tmp_path, "garbled.json", "{ not json")
    code, _, err = run_cli(capsys, command, garbled, *extra)
    assert code == 2
    assert_one_line_error(err, str(garbled), "not valid JSON")

    minimal_scenario_dict["obstacles"][0]["polygon"] = [[0, 0], [1, 1], [1, 0], [0, 1]]
    bowtie = _write(tmp_path, "bowtie.json", minimal_scenario_dict)
    code, _, err = run_cli(capsys, command, bowtie, *extra)
    assert code == 2
    assert_one_line_error(err, str(bowtie), "obstacles[0].polygon", "not simple")


def test_trajectory_given_as_a_scenario(capsys, tmp_path) -> None:
    path = _write(tmp_path, "t.json", {"format": "visplan-trajectory", "version": 1})
    code, _, err = run_cli(capsys, "check", path)
    assert code == 2
    assert_one_line_error(err, str(path), "format", "visplan-scenario")


@pytest.mark.parametrize("command", ["film", "export", "fly"])
def test_a_trajectory_whose_last_time_is_1e9_is_refused_naming_it(capsys, tmp_path, command) -> None:
    """Once a hang of the export (a billion seconds of flight to sample)."""
    import dataclasses

    from visplan import simulate
    from visplan.scenario import load_bundled_scenario

    scn = load_bundled_scenario("fig6_fov45")
    d = simulate(dataclasses.replace(scn, planner=dataclasses.replace(scn.planner, t_max=0.5))).to_json()
    d["t"][-1] = 1e9
    path = _write(tmp_path, "late.json", d)
    extra = {"film": ["--out", tmp_path / "f.mp4"], "export": ["--format", "setpoints-csv", "--out", tmp_path / "f.csv"]}
    code, _, err = run_cli(capsys, command, path, *extra.get(command, []))
    assert code == 2
    assert_one_line_error(err, str(path), f"t[{len(d['t']) - 1}]", "the step is fixed")
    assert not list(tmp_path.glob("f.*"))


def test_unwritable_outputs_exit_2_naming_the_file(capsys, tmp_path) -> None:
    code, _, err = run_cli(capsys, "run", FIG6, "--out", tmp_path / ("n" * 300 + ".json"))
    assert code == 2
    assert_one_line_error(err, "--out", "File name too long")
    code, _, err = run_cli(capsys, "serve", "--workdir", "/dev/null")
    assert code == 2
    assert_one_line_error(err, "--workdir /dev/null", "cannot be used as a folder")


def test_non_ascii_ids_print_on_an_ascii_terminal(capsys, tmp_path) -> None:
    d = json.loads(DEFAULT.read_text())
    d["pois"][0]["id"] = "t\u00e4g"
    path = _write(tmp_path, "umlaut.json", d)
    sys.stdout.reconfigure(encoding="ascii")
    try:
        code, out, err = run_cli(capsys, "check", path)
    finally:
        sys.stdout.reconfigure(encoding="utf-8", errors="strict")
    assert (code, err) == (0, "")
    assert "watching t\\xe4g" in out


# ------------------------------------------------------------------------ check


def test_check_bundled_default_is_admissible(capsys) -> None:
    code, out, err = run_cli(capsys, "check", DEFAULT)
    assert (code, err) == (0, "")
    lines = out.strip().splitlines()
    assert [line.split(" ")[0] for line in lines] == ["start", "goal"]
    assert all("admissible (closest:" in line for line in lines)


def test_check_reports_the_failing_constraint_and_margin(capsys, tmp_path, default_scenario):
    d = json.loads(DEFAULT.read_text())
    d["start"][3] += math.pi  # facing away from the PoI
    code, out, _ = run_cli(capsys, "check", _write(tmp_path, "away.json", d))
    assert code == 1
    start_line = out.splitlines()[0]
    assert start_line.startswith("start (watching tag0): NOT admissible:")
    assert re.search(r"front \+\d+\.\d{3} m", start_line)
    assert re.search(r"fov_h \+\d+\.\d{3} m", start_line)
    assert "goal (watching tag0): admissible" in out


def test_check_lists_every_mission_goal(capsys, tmp_path) -> None:
    d = json.loads(DEFAULT.read_text())
    d["mission"] = [{"goal": d["start"], "pois": ["tag0"]}, {"goal": d["goal"], "pois": ["tag0"]}]
    code, out, _ = run_cli(capsys, "check", _write(tmp_path, "m.json", d))
    assert code == 0
    assert [line.split(" ")[0] for line in out.strip().splitlines()] == [
        "start", "mission[0].goal", "mission[1].goal"
    ]


# -------------------------------------------------------------------------- run


def test_run_refuses_an_inadmissible_start(capsys, tmp_path) -> None:
    d = json.loads(DEFAULT.read_text())
    d["start"][3] += math.pi
    path = _write(tmp_path, "away.json", d)
    code, out, err = run_cli(capsys, "run", path, "--out", tmp_path / "t.json")
    assert code == 2 and out == ""
    assert_one_line_error(err, str(path), "start", "not admissible", "fov_h +")
    assert not (tmp_path / "t.json").exists()


def test_run_checks_the_output_folder_first(capsys, tmp_path) -> None:
    code, _, err = run_cli(capsys, "run", FIG6, "--out", tmp_path / "no" / "t.json")
    assert code == 2
    assert_one_line_error(err, "--out", "does not exist")


def test_run_cvf_writes_a_trajectory_the_checker_accepts(capsys, tmp_path) -> None:
    out_path = tmp_path / "t.json"
    code, out, err = run_cli(capsys, "run", FIG6, "--out", out_path)
    assert (code, err) == (0, "")
    assert out.startswith("cvf: reached the goal in ") and "no violation" in out
    assert out.strip().endswith(f"wrote {out_path}")
    d = json.loads(out_path.read_text())
    assert d["reached"] is True
    result = check_trajectory_json(d)
    assert result.ok, result.violations()


def test_run_naive_violation_exits_1(capsys) -> None:
    code, out, _ = run_cli(capsys, "run", FIG6, "--planner", "naive")
    assert code == 1
    assert "VIOLATED" in out and "fov_h +" in out


@pytest.mark.parametrize("path", bundled_scenario_paths(), ids=lambda p: p.stem)
def test_every_bundled_scenario_runs_clean_with_the_cvf(capsys, tmp_path, path) -> None:
    out_path = tmp_path / "t.json"
    code, out, _ = run_cli(capsys, "run", path, "--out", out_path)
    assert code == 0, out
    result = check_trajectory_json(json.loads(out_path.read_text()))
    assert result.ok, result.violations()


# --------------------------------------------------------------------- dispatch


class Recorder:
    """Stands in for a subcommand's function and remembers how it was called."""

    def __init__(self, result: int | None = None) -> None:
        self.calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
        self.result = result

    def __call__(self, *args: Any, **kwargs: Any) -> int | None:
        self.calls.append((args, kwargs))
        return self.result


def fake_module(monkeypatch, name: str, **functions: Any) -> None:
    module = types.ModuleType(name)
    module.__dict__.update(functions)
    monkeypatch.setitem(sys.modules, name, module)
    parent = name.rpartition(".")[0]
    if parent not in sys.modules:
        monkeypatch.setitem(sys.modules, parent, types.ModuleType(parent))


def test_serve_dispatch(capsys, monkeypatch, tmp_path) -> None:
    serve = Recorder()
    fake_module(monkeypatch, "visplan_app.server", serve=serve)
    assert run_cli(capsys, "serve")[0] == 0
    assert run_cli(capsys, "serve", DEFAULT, "--host", "0.0.0.0", "--port", "9000",
                   "--workdir", tmp_path)[0] == 0
    (first_args, first_kw), (second_args, second_kw) = serve.calls
    assert first_args == (None,)
    rooms = {"max_rooms": 12, "max_browsers": 48, "idle_unload_s": 300.0, "workers": 2, "allow_origins": (), "time_limit_s": 10.0}
    assert first_kw == {"host": "127.0.0.1", "port": 8080, "workdir": Path("~/.visplan").expanduser(), **rooms}
    assert second_args == (str(DEFAULT),)
    assert second_kw == {"host": "0.0.0.0", "port": 9000, "workdir": tmp_path, **rooms}
    run_cli(capsys, "serve", "--max-rooms", "3", "--max-browsers", "5", "--idle-unload", "9", "--workers", "1")
    assert serve.calls[-1][1] == {"host": "127.0.0.1", "port": 8080, "workdir": Path("~/.visplan").expanduser(),
                                  "max_rooms": 3, "max_browsers": 5, "idle_unload_s": 9.0, "workers": 1,
                                  "allow_origins": (), "time_limit_s": 10.0}


def test_compare_report_film_export_bench_dispatch(capsys, monkeypatch, tmp_path) -> None:
    compare, report, film = Recorder(), Recorder(0), Recorder(1)
    export, bench = Recorder(2), Recorder()
    fake_module(monkeypatch, "visplan.compare", compare=compare)
    fake_module(monkeypatch, "visplan.report", report=report)
    fake_module(monkeypatch, "visplan.film", film=film)
    fake_module(monkeypatch, "visplan.export", export=export)
    fake_module(monkeypatch, "visplan.bench", main=bench)

    assert run_cli(capsys, "compare", DEFAULT, "--out", tmp_path,
                   "--planners", "cvf", "naive")[0] == 0
    (scn,), kwargs = compare.calls[0]
    assert scn.name == "default"
    assert kwargs == {"out_dir": tmp_path, "planners": ["cvf", "naive"]}

    assert run_cli(capsys, "report")[0] == 0
    assert report.calls == [((), {"out_dir": Path("docs")})]

    assert run_cli(capsys, "film", "t.json", "--out", tmp_path / "f.gif")[0] == 1
    assert film.calls == [((Path("t.json"), tmp_path / "f.gif"), {"progress": sys.stderr})]

    # The command line loads the trajectory first to check its duration: a real file.
    import dataclasses

    from visplan import simulate
    from visplan.scenario import load_bundled_scenario

    scn = load_bundled_scenario("fig6_fov45")
    traj = _write(tmp_path, "t.json", simulate(dataclasses.replace(
        scn, planner=dataclasses.replace(scn.planner, t_max=0.5))).to_json())
    assert run_cli(capsys, "export", traj, "--format", "mjcf", "--out", "s.xml")[0] == 2
    assert export.calls == [((traj, "mjcf", Path("s.xml")),
                             {"force": False, "rate_hz": 50.0})]

    assert run_cli(capsys, "bench", "--quick", "-n", "3")[0] == 0
    assert bench.calls == [((["--quick", "-n", "3"],), {})]


def test_film_wants_a_video_file_name(capsys, monkeypatch, tmp_path) -> None:
    fake_module(monkeypatch, "visplan.film", film=Recorder())
    code, _, err = run_cli(capsys, "film", "t.json", "--out", tmp_path / "f.avi")
    assert code == 2
    assert_one_line_error(err, "--out", ".mp4 or .gif")


def test_compare_out_must_be_a_folder(capsys, monkeypatch, tmp_path) -> None:
    fake_module(monkeypatch, "visplan.compare", compare=Recorder())
    file_path = tmp_path / "file"
    file_path.write_text("")
    code, _, err = run_cli(capsys, "compare", DEFAULT, "--out", file_path)
    assert code == 2
    assert_one_line_error(err, "--out", "not a folder")


# ------------------------------------------------------------- the real entry point


def test_python_dash_m_visplan(tmp_path) -> None:
    ok = subprocess.run([sys.executable, "-m", "visplan", "check", str(DEFAULT)],
                        capture_output=True, text=True, cwd=ROOT, stdin=subprocess.DEVNULL)
    assert ok.returncode == 0 and "start" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "visplan", "run", str(tmp_path / "no.json")],
                         capture_output=True, text=True, cwd=ROOT, stdin=subprocess.DEVNULL)
    assert bad.returncode == 2 and bad.stdout == ""
    assert_one_line_error(bad.stderr, "no.json", "cannot read")


# -------------------------------------------------------------------- packaging


def _pyproject() -> dict[str, Any]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_source_package_is_packaged() -> None:
    """pyproject lists packages explicitly (app/ installs as visplan_app): none is missing."""
    setuptools = _pyproject()["tool"]["setuptools"]
    folders = {name: ROOT / path for name, path in setuptools["package-dir"].items()}
    expected = set(folders)
    for name in ("visplan", "visplan_app"):
        for init in folders[name].rglob("__init__.py"):
            rel = init.parent.relative_to(folders[name])
            expected.add(".".join([name, *rel.parts]))
    assert set(setuptools["packages"]) == expected


def test_the_core_never_imports_the_playground() -> None:
    """Imports point one way: the playground reaches `visplan serve` and `visplan bench` through
    entry points, so no module of the core names it (a core installed alone still imports)."""
    naming = [str(path.relative_to(ROOT)) for path in (ROOT / "visplan").rglob("*.py")
              if "visplan_app" in path.read_text(encoding="utf-8")]
    assert naming == []
    groups = _pyproject()["project"]["entry-points"]
    assert groups["visplan.serve"] == {"playground": "visplan_app.server:serve"}
    assert set(groups["visplan.bench"].values()) == {"visplan_app.bench:drag_replan_ms"}


def test_console_script_and_extras() -> None:
    project = _pyproject()["project"]
    assert project["scripts"] == {"visplan": "visplan.cli:main"}
    assert project["requires-python"] == ">=3.11"
    assert "casadi" in " ".join(project["optional-dependencies"]["mpc"])


def test_readme_and_ci_run_the_same_test_command() -> None:
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```(?:sh|bash)?\n(.*?)```", readme, flags=re.S)
    commands = [line for block in blocks[:1] for line in block.strip().splitlines()]
    assert commands[0] == "pip install . && visplan serve"
    test_command = commands[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "set -euo pipefail" in ci
    assert test_command.rsplit("&& ", 1)[-1] in ci
    for step in test_command.split(" && "):
        assert step.split()[0] in ci


def test_installed_playground_is_this_source_tree() -> None:
    """The tests import the playground as ``visplan_app``: it must be today's app/, not a copy
    left by an older ``pip install .`` (``pip install -e .`` keeps them the same)."""
    import visplan_app

    installed = Path(visplan_app.__file__).parent
    stale = [p.name for p in (ROOT / "app").glob("*.py")
             if not (installed / p.name).is_file()
             or (installed / p.name).read_bytes() != p.read_bytes()]
    assert not stale, f"{installed} differs from app/ in {stale}: reinstall with pip install -e ."


def test_a_missing_optional_package_names_the_extra(capsys, monkeypatch) -> None:
    def needs_casadi(*args: Any, **kwargs: Any) -> None:
        raise ModuleNotFoundError("No module named 'casadi'", name="casadi")

    fake_module(monkeypatch, "visplan.report", report=needs_casadi)
    code, _, err = run_cli(capsys, "report")
    assert code == 2
    assert_one_line_error(err, "needs casadi", "pip install 'visplan[mpc]'")
    extras = _pyproject()["project"]["optional-dependencies"]
    for package, extra in OPTIONAL_PACKAGES.items():
        assert any(req.startswith(package) for req in extras[extra])
        assert any(req.startswith(package) for req in extras["test"])
