"""Bounded everywhere: inputs far past the limits are refused before the work they ask for,
and whatever a caller passes wrongly raises ``VisplanError`` naming the argument.

The hang cases run in a subprocess held to a memory limit and a wall-time limit (the limit
is a guard against a hang, far above what the refusal takes, not a measurement).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import visplan
from tests.conftest import ROOT
from visplan import scenario as scenario_module
from visplan.errors import MAX_ECHO_CHARS, VisplanError, echo
from visplan.scenario import MAX_OBSTACLES, MAX_POLYGON_VERTICES, ScenarioError, scenario_from_dict

HANG_GUARD_S = 120.0
"""Wall time after which a subprocess counts as hung (the refusals take about a second)."""
MEMORY_CAP_BYTES = 2_000_000_000
"""Address space a subprocess may use: building the huge files' objects would take more."""


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP_BYTES, MEMORY_CAP_BYTES))


def run_visplan(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``visplan ARGV`` in a subprocess held to :data:`MEMORY_CAP_BYTES` and
    :data:`HANG_GUARD_S`."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "visplan", *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=HANG_GUARD_S, preexec_fn=_limit_memory, check=False)


def _write(path: Path, doc: dict[str, Any]) -> Path:
    path.write_text(json.dumps(doc, separators=(",", ":")), encoding="utf-8")
    return path


def _triangle(k: int) -> dict[str, Any]:
    return {"id": f"o{k}", "polygon": [[-3, -3], [-2, -3], [-3, -2]]}


def test_far_too_many_obstacles_are_counted_before_any_is_read(minimal_scenario_dict, monkeypatch) -> None:
    doc = copy.deepcopy(minimal_scenario_dict)
    doc["obstacles"] = [_triangle(k) for k in range(MAX_OBSTACLES + 1)]
    doc["obstacles"][-1]["polygon"] = "not even an array"
    read: list[str] = []
    original = scenario_module._read_obstacle
    monkeypatch.setattr(scenario_module, "_read_obstacle", lambda v, where: read.append(where) or original(v, where))
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(doc)
    assert err.value.field == "obstacles" and f"at most {MAX_OBSTACLES}" in err.value.message
    assert read == []


def test_far_too_many_vertices_are_counted_before_any_is_read(minimal_scenario_dict, monkeypatch) -> None:
    doc = copy.deepcopy(minimal_scenario_dict)
    doc["obstacles"].append({"id": "star", "polygon": [[0.0, 0.0]] * (MAX_POLYGON_VERTICES + 1)})
    read: list[str] = []
    original = scenario_module._read_obstacle
    monkeypatch.setattr(scenario_module, "_read_obstacle", lambda v, where: read.append(where) or original(v, where))
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(doc)
    assert err.value.field == "obstacles[1].polygon" and read == []


@pytest.mark.slow
@pytest.mark.parametrize("what", ["obstacles", "vertices"])
def test_files_far_over_the_counts_are_refused_within_bounds(what, minimal_scenario_dict, tmp_path) -> None:
    doc = copy.deepcopy(minimal_scenario_dict)
    if what == "obstacles":
        doc["obstacles"] = [_triangle(k) for k in range(120_000)]
        expected = "obstacles: 120000 entries; at most 1000"
    else:
        doc["obstacles"] = [{"id": "o", "polygon": [[round(1e-5 * k, 5), 0.0] for k in range(500_000)]}]
        expected = "obstacles[0].polygon: 500000 vertices; at most 1000"
    path = _write(tmp_path / "huge.json", doc)
    assert path.stat().st_size > 5_000_000
    done = run_visplan("check", path.name, cwd=tmp_path)
    assert done.returncode == 2 and expected in done.stderr and len(done.stderr.splitlines()) == 1


def test_a_mission_leg_watching_no_poi_is_refused_by_run(tmp_path) -> None:
    doc = json.loads((ROOT / "assets" / "scenarios" / "fig10_switch.json").read_text(encoding="utf-8"))
    doc["mission"][0]["pois"] = []
    path = _write(tmp_path / "leg.json", doc)
    done = run_visplan("run", path.name, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == "visplan run: leg.json: mission[0].pois: empty; a leg of a mission watches at least one PoI"


def test_an_unknown_poi_of_a_megabyte_is_echoed_cut(minimal_scenario_dict, tmp_path) -> None:
    doc = copy.deepcopy(minimal_scenario_dict)
    doc["mission"] = [{"goal": doc["goal"], "pois": ["x" * 1_000_000]}]
    path = _write(tmp_path / "long.json", doc)
    done = run_visplan("check", path.name, cwd=tmp_path)
    assert done.returncode == 2
    assert len(done.stderr) < 300 and "(1000000 characters)" in done.stderr


def test_echo_cuts_to_the_stated_length() -> None:
    assert echo("tag0") == "'tag0'"
    long = echo("é" * 10_000)
    assert long.startswith("'éé") and long.endswith("... (10000 characters)")
    assert len(long) <= MAX_ECHO_CHARS + len("... (10000 characters)")


def test_a_flight_longer_than_the_limit_is_refused(minimal_scenario_dict) -> None:
    minimal_scenario_dict["planner"] = {"t_max": 1e308, "dt": 1e307}
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(minimal_scenario_dict)
    assert err.value.field == "planner.t_max" and "at most 4000 s" in err.value.message


def test_unknown_ids_raise_the_one_error(default_scenario) -> None:
    with pytest.raises(VisplanError) as err:
        default_scenario.poi("y" * 500)
    assert err.value.field == "poi_id" and len(str(err.value)) < 300
    with pytest.raises(VisplanError) as err:
        default_scenario.obstacle(None)  # type: ignore[arg-type]
    assert err.value.field == "obstacle_id"


# ------------------------------------------------------------------ any Python value


def _arrays() -> st.SearchStrategy[np.ndarray]:
    shapes = st.sampled_from([(), (3,), (4,), (5,), (1, 4), (4, 1), (0,)])
    dtypes = st.sampled_from([np.float64, np.float32, np.int64, np.uint8, np.bool_, np.complex128, np.str_])
    return st.tuples(dtypes, shapes).flatmap(lambda ds: hnp.arrays(ds[0], ds[1]))


SCALARS = (st.none() | st.booleans() | st.integers() | st.integers(min_value=2**1023, max_value=2**1100)
           | st.floats() | st.complex_numbers() | st.text(max_size=12) | st.binary(max_size=12)
           | st.sampled_from([object(), Path("."), slice(1), Ellipsis, np.float64("nan"), np.int64(3)]))
VALUES = st.recursive(
    SCALARS | _arrays(),
    lambda inner: (st.lists(inner, max_size=6) | st.tuples(inner, inner, inner, inner)
                   | st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=10,
)
"""Arbitrary Python values: what a caller may pass where a state, an option or a file goes."""
STATES = VALUES | st.tuples(*[st.floats() | st.integers(-(2**1100), 2**1100)] * 4) | hnp.arrays(np.float64, 4)


def _only_visplan_errors(call) -> None:
    try:
        call()
    except VisplanError as err:
        assert err.field or err.path, f"names no argument: {err}"
        assert len(str(err)) < 1000, f"a long message: {str(err)[:200]}..."


@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(y=STATES, options=st.dictionaries(st.sampled_from(["distortion", "blur", "noise", "rng", "sharpen"]),
                                         VALUES | st.floats(), max_size=2))
def test_camera_view_takes_any_value_raising_only_the_one_error(default_scenario, y, options) -> None:
    def call() -> None:
        image = visplan.camera_view(default_scenario, y, **options)
        assert image.shape == (default_scenario.camera.height, default_scenario.camera.width)
        assert image.dtype == np.uint8

    _only_visplan_errors(call)


@settings(max_examples=40)
@given(scn=VALUES)
def test_camera_view_and_simulate_take_any_scenario_value_raising_only_the_one_error(scn) -> None:
    _only_visplan_errors(lambda: visplan.camera_view(scn, (0.0, 0.0, 1.0, 0.0)))
    _only_visplan_errors(lambda: visplan.simulate(scn))


@settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(planner=VALUES | st.sampled_from(["cvf", "CVF", "straight", "straight\n"]),
       options=st.dictionaries(st.sampled_from(["scene", "guarded", "guard_bound", "kernel", "planner_x"]),
                               VALUES, max_size=2))
def test_simulate_takes_any_argument_value_raising_only_the_one_error(default_scenario, planner, options) -> None:
    short = dataclasses.replace(default_scenario, planner=dataclasses.replace(default_scenario.planner, t_max=0.2))
    _only_visplan_errors(lambda: visplan.simulate(short, planner, **options))


@settings(max_examples=60)
@given(path=VALUES)
def test_load_scenario_takes_any_value_raising_only_the_one_error(path) -> None:
    with pytest.raises(VisplanError) as err:
        visplan.load_scenario(path)
    assert err.value.field is not None and len(str(err.value)) < 1000


@settings(max_examples=60)
@given(doc=VALUES)
def test_any_json_like_document_raises_only_the_one_error(doc) -> None:
    with pytest.raises(ScenarioError):
        scenario_from_dict(doc)


# ------------------------------------------------------------- a run's duration


def _sparse_trajectory(tmp_path: Path, dt_s: float, states: int) -> Path:
    """A valid run of the bundled default, its first ``states`` states stretched to ``dt_s``."""
    from visplan.scenario import load_bundled_scenario

    scn = load_bundled_scenario("default")
    d = visplan.simulate(dataclasses.replace(scn, planner=dataclasses.replace(scn.planner, t_max=3.0)),
                         planner="naive").to_json()
    d["dt"] = dt_s
    d["t"] = [k * dt_s for k in range(states)]
    for name, count in (("state", states), ("active_pois", states), ("input", states - 1)):
        d[name] = d[name][:count]
    return _write(tmp_path / f"dt{dt_s:g}.json", d)


@pytest.mark.parametrize("command", ["film", "export", "fly"])
def test_a_run_longer_than_the_flight_limit_is_refused_before_any_work(command, tmp_path) -> None:
    path = _sparse_trajectory(tmp_path, 100.0, 60)
    extra = {"film": ["--out", "f.mp4"], "export": ["--format", "setpoints-csv", "--out", "f.csv"]}
    done = run_visplan(command, path.name, *extra.get(command, []), cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr == (f"visplan {command}: {path.name}: t: 59 steps of dt = 100 s last 5900 s; "
                           "at most 4000 s (docs/limits.md)\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_a_film_draws_each_state_once_however_many_frames_show_it(tmp_path, monkeypatch) -> None:
    from visplan import film as film_module
    from visplan.simulate import load_trajectory

    traj = load_trajectory(_sparse_trajectory(tmp_path, 2.0, 6))
    drawn: list[int] = []
    original = film_module._state_frame
    monkeypatch.setattr(film_module, "_state_frame", lambda t, k, *a: drawn.append(k) or original(t, k, *a))
    frames = [(n, total) for n, total, _ in film_module.film_frames(traj, 15.0)]
    assert len(frames) == frames[0][1] == 10 * 15 + 1
    assert drawn == list(range(6))


@pytest.mark.parametrize("fps", [0, -1.0, float("nan"), 1e9, "15", True])
def test_a_film_refuses_a_frame_rate_it_cannot_hold(fps, tmp_path) -> None:
    from visplan.film import film

    with pytest.raises(VisplanError) as err:
        film(tmp_path / "none.json", tmp_path / "f.mp4", fps=fps)
    assert err.value.field == "fps"


def test_fly_refuses_a_negative_seed(tmp_path) -> None:
    path = _sparse_trajectory(tmp_path, 0.02, 10)
    done = run_visplan("fly", path.name, "--seed", "-5", cwd=tmp_path)
    assert done.returncode == 2 and len(done.stderr.splitlines()) == 1
    assert "--seed: must be at least 0, got -5" in done.stderr


def test_a_trajectory_of_enormous_steps_is_refused_on_one_line_before_numpy_can_warn(tmp_path) -> None:
    """``dt = 1e308`` beside an ordinary clock: the clock check's products would overflow."""
    path = _sparse_trajectory(tmp_path, 0.02, 60)
    d = json.loads(path.read_text())
    d["dt"] = 1e308
    path.write_text(json.dumps(d))
    for command in ("fly", "film"):
        done = run_visplan(command, path.name, *(["--out", "f.gif"] if command == "film" else []), cwd=tmp_path)
        assert done.returncode == 2
        assert done.stderr.count("\n") == 1 and "Warning" not in done.stderr
        assert "dt: at most 4000 s" in done.stderr
