"""Atomic writes (``visplan.atomic``): a failed or killed write leaves the previous file whole."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT
from visplan.atomic import WriteError, atomic_path, write_atomic


def test_write_replaces_the_file_and_leaves_nothing_else(tmp_path: Path) -> None:
    path = tmp_path / "f.json"
    path.write_text("old")
    assert write_atomic(path, "new \u00e4") == path
    assert path.read_text(encoding="utf-8") == "new \u00e4"
    write_atomic(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]


def test_a_new_file_gets_the_permissions_of_an_ordinary_write(tmp_path: Path) -> None:
    write_atomic(tmp_path / "atomic", "x")
    (tmp_path / "plain").write_text("x")
    assert (tmp_path / "atomic").stat().st_mode == (tmp_path / "plain").stat().st_mode


def test_a_failure_inside_the_block_keeps_the_old_file_and_removes_the_temporary(tmp_path: Path) -> None:
    path = tmp_path / "film.mp4"
    path.write_bytes(b"old film")
    with pytest.raises(RuntimeError), atomic_path(path) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".mp4" and tmp.name.startswith(".film.mp4.")
        tmp.write_bytes(b"half a")
        raise RuntimeError("encoder failed")
    assert path.read_bytes() == b"old film"
    assert [p.name for p in tmp_path.iterdir()] == ["film.mp4"]


@pytest.mark.parametrize("name", ["missing/f.json", "n" * 300 + ".json"], ids=["no-folder", "name-too-long"])
def test_an_impossible_write_is_one_line_naming_the_file(tmp_path: Path, name: str) -> None:
    with pytest.raises(WriteError) as err:
        write_atomic(tmp_path / name, "x")
    assert str(err.value).startswith(f"cannot write {tmp_path / name}: ")
    assert len(str(err.value).splitlines()) == 1
    assert isinstance(err.value, OSError)


def test_renaming_onto_a_folder_fails_and_leaves_no_temporary(tmp_path: Path) -> None:
    (tmp_path / "out.json").mkdir()
    with pytest.raises(WriteError, match="out.json"):
        write_atomic(tmp_path / "out.json", "x")
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


_WRITER = """
import sys
from visplan.simulate import load_trajectory, save_trajectory
traj = load_trajectory(sys.argv[1])
print("ready", flush=True)
while True:
    save_trajectory(traj, sys.argv[1])
"""


@pytest.mark.slow
def test_sigkill_during_trajectory_writes_leaves_a_whole_file(tmp_path: Path) -> None:
    """A writer killed at a moment of a loop of saves, and a reader reading all the while: the
    file is always a whole trajectory, never empty or cut short."""
    import visplan
    from visplan.scenario import load_bundled_scenario
    from visplan.simulate import save_trajectory

    path = tmp_path / "traj.json"
    save_trajectory(visplan.simulate(load_bundled_scenario("hw1_waypoints")), path)
    for delay_s in (0.05, 0.13, 0.31):
        writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                                  env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert writer.stdout.readline() == b"ready\n"
        end = time.monotonic() + delay_s
        reads = 0
        while time.monotonic() < end:
            assert json.loads(path.read_text())["format"] == "visplan-trajectory"
            reads += 1
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        writer.stdout.close()
        assert reads and json.loads(path.read_text())["format"] == "visplan-trajectory"
        for leftover in tmp_path.glob(".traj.json.*.tmp.json"):
            leftover.unlink()  # a killed process cannot clean up after itself; the file itself is whole
