"""``visplan film`` and ``visplan bench`` through the command line, nothing faked: what a good
input gives, and the one line a bad one gets."""

from __future__ import annotations

import json

import pytest
from PIL import Image

import visplan
from visplan.cli import main
from visplan.scenario import load_bundled_scenario


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """The first second of the CVF's run of fig11_one_obstacle, as a trajectory file's dict."""
    d = visplan.simulate(load_bundled_scenario("fig11_one_obstacle")).to_json()
    n = 51
    d.update(t=d["t"][:n], state=d["state"][:n], input=d["input"][: n - 1], active_pois=d["active_pois"][:n],
             reached=False, time_to_goal=None)
    return d


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_film_writes_a_gif_of_the_run(capsys, tmp_path, short_run) -> None:
    traj = tmp_path / "run.json"
    traj.write_text(json.dumps(short_run))
    code, _, err = run(capsys, "film", traj, "--out", tmp_path / "run.gif")
    assert code == 0
    assert err.rstrip().endswith("9/9 frames")  # 1 s at 8 frames a second, both ends included
    with Image.open(tmp_path / "run.gif") as gif:
        assert gif.n_frames == 9 and gif.size == (648, 324)


@pytest.mark.parametrize(
    "content, expected",
    [
        ("{not json", "not valid JSON"),
        ('{"format": "visplan-scenario"}', "format: expected 'visplan-trajectory'"),
        (None, "state[50][3]: yaw 7 rad is not wrapped"),
    ],
)
def test_film_names_the_file_and_the_field_of_a_bad_trajectory(capsys, tmp_path, short_run, content, expected):
    if content is None:
        short_run["state"][50][3] = 7.0
        content = json.dumps(short_run)
    traj = tmp_path / "bad.json"
    traj.write_text(content)
    code, _, err = run(capsys, "film", traj, "--out", tmp_path / "run.mp4")
    assert code == 2
    line = one_line(err)
    assert line.startswith(f"visplan film: {traj}: ") and expected in line
    assert not (tmp_path / "run.mp4").exists()


def test_film_refuses_a_missing_file_and_an_unwritable_folder(capsys, tmp_path, short_run) -> None:
    code, _, err = run(capsys, "film", tmp_path / "missing.json", "--out", tmp_path / "run.gif")
    assert code == 2 and "cannot read" in one_line(err)
    traj = tmp_path / "run.json"
    traj.write_text(json.dumps(short_run))
    code, _, err = run(capsys, "film", traj, "--out", tmp_path / "no" / "run.gif")
    assert code == 2 and "does not exist" in one_line(err)


@pytest.mark.slow
def test_bench_quick_prints_every_core_figure(capsys) -> None:
    code, out, _ = run(capsys, "bench", "--quick")
    assert code == 0
    lines = out.splitlines()
    for start in ("Scalar update, 1 PoI", "velocity_batch over 10,000 states", "Occlusion-free region,   5",
                  "Occlusion-free region,  20", "Planner build", "Scalar update with 2 PoIs",
                  "Virtual obstacles for 2 PoIs"):
        assert sum(line.startswith(start) for line in lines) == 1, start
    assert not any(line.startswith(("OccMPC", "Camera rendering", "Sweep engine")) for line in lines)


def test_bench_refuses_an_argument_it_does_not_know(capsys) -> None:
    code, out, err = run(capsys, "bench", "--quick", "-n", "3")
    assert code == 2 and out == ""
    assert one_line(err) == "visplan bench: unrecognized arguments: -n 3 (see visplan bench --help)"
