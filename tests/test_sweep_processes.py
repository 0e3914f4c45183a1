"""Sweeps as separate processes: against a real Dask scheduler and worker, and killed partway
then started again."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

import psutil  # noqa: E402  (a dependency of distributed)
import pyarrow.parquet as pq  # noqa: E402

from tests.conftest import ROOT  # noqa: E402
from visplan.sweep.spec import load_spec  # noqa: E402
from visplan.sweep.store import read_rows, row_files  # noqa: E402

# Real schedulers and workers in processes of their own: tens of seconds each.
pytestmark = pytest.mark.slow

WAIT_S = 120.0
"""Longest wait for a process to come up or go away: only a bound, so a broken test ends."""


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def _spec(tmp_path: Path, spec: dict) -> Path:
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec), encoding="utf-8")
    return path


def _sweep(*args) -> list[str]:
    return [sys.executable, "-m", "visplan", "sweep", *map(str, args)]


def _wait_for(test, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not test():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(0.05)


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_a_sweep_through_a_real_scheduler(tmp_path) -> None:
    spec = _spec(tmp_path, {"name": "remote", "blocks": [{
        "scenarios": [{"random": {"kinds": ["crossing"], "count": 2, "seed": 0}}],
        "planners": ["cvf", "naive", "straight"], "grid": {"planner.t_max": 40.0}}]})
    address_file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
         "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(address_file)],
        env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        _wait_for(address_file.is_file, "the scheduler's address")
        address = json.loads(address_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
             "--nworkers", "1", "--no-dashboard", "--host", "127.0.0.1"],
            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        done = subprocess.run(_sweep(spec, "--out", tmp_path / "out", "--scheduler", address),
                              env=_env(), capture_output=True, text=True, timeout=WAIT_S)
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                _stop(proc)
    assert done.returncode == 0, done.stderr
    assert "dashboard: " in done.stderr
    assert "6/6 runs, 0 failed" in done.stderr
    assert "6 of 6 runs stored" in done.stdout
    rows = read_rows(tmp_path / "out").to_pylist()
    assert sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in load_spec(spec).runs)
    assert all(r["status"] == "done" for r in rows)


def test_a_sweep_killed_partway_and_started_again_stores_every_run_once(tmp_path) -> None:
    # Enough runs that rows flushed once a second are on disk before the last run is flown: the
    # C kernel flies each in a few hundredths of a second.
    spec = _spec(tmp_path, {"name": "resume", "blocks": [{
        "scenarios": [{"random": {"kinds": ["crossing", "opposite"], "count": 30, "seed": 0}}],
        "planners": ["cvf", "naive", "straight"], "grid": {"planner.t_max": 40.0}}]})
    out = tmp_path / "out"
    total = len(load_spec(spec).runs)
    first = subprocess.Popen(_sweep(spec, "--out", out, "--workers", "2"), env=_env(),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: row_files(out), "the first rows on disk")
        family = psutil.Process(first.pid).children(recursive=True)
        first.send_signal(signal.SIGKILL)
        first.wait()
    finally:
        if first.poll() is None:
            first.kill()
    _, alive = psutil.wait_procs(family, timeout=WAIT_S)
    assert not alive, "processes of the killed sweep outlived it"
    stored = {r["run_id"] for r in read_rows(out).to_pylist()}
    assert 0 < len(stored) < total
    again = subprocess.run(_sweep(spec, "--out", out, "--workers", "2"), env=_env(),
                           capture_output=True, text=True, timeout=WAIT_S)
    assert again.returncode == 0, again.stderr
    assert f"({len(stored)} stored already)" in again.stderr
    assert f"this session ran {total - len(stored)} " in again.stdout
    files = row_files(out)
    ids = [i for f in files for i in pq.read_table(f).column("run_id").to_pylist()]
    assert len(ids) == len(set(ids)) == total
    assert stored <= set(ids)
