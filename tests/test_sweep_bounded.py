"""Sweeps sized before they are built: specs far past the limits refused at once, a spec past
the confirmation count only with ``--yes``, a scheduler address that does not answer Dask's
handshake refused within its timeout, a folder holding another spec's table refused."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
from pathlib import Path

import pytest

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from distributed import Scheduler  # noqa: E402

from tests.test_bounded import run_visplan  # noqa: E402
from visplan.cli import build_parser  # noqa: E402
from visplan.sweep import spec as spec_module  # noqa: E402
from visplan.sweep.engine import MANIFEST, SweepError, check_handshake, run_sweep  # noqa: E402
from visplan.sweep.runs import columns, failed_row  # noqa: E402
from visplan.sweep.spec import (  # noqa: E402
    CONFIRM_RUNS,
    MAX_RUNS,
    MAX_START_GRID_CELLS,
    SpecError,
    parse_spec,
)
from visplan.sweep.store import RowStore, stored_ids  # noqa: E402


def _spec(**block) -> dict:
    return {"name": "big", "blocks": [{"planners": ["cvf"], **block}]}


@pytest.fixture
def nothing_built(monkeypatch):
    """Records every combination checked, start grid searched and random source expanded."""
    built: list[str] = []
    with_parameters, grid_starts = spec_module.with_parameters, spec_module.grid_starts
    monkeypatch.setattr(spec_module, "with_parameters", lambda *a: built.append("combination") or with_parameters(*a))
    monkeypatch.setattr(spec_module, "grid_starts", lambda *a: built.append("start grid") or grid_starts(*a))
    return built


@pytest.mark.parametrize("block, field, needle", [
    ({"scenarios": [{"bundled": "default"}],
      "grid": {"planner.gain": [0.1 + 1e-4 * i for i in range(10_000)],
               "standoff": [0.2 + 1e-4 * i for i in range(6_000)]}},
     "blocks[0]", f"60000000 runs (scenarios and starts x parameter combinations x planners); at most {MAX_RUNS}"),
    ({"scenarios": [{"random": {"count": 10**11}}]}, "blocks[0]", "300000000000 runs"),
    ({"start_grid": {"scenario": {"bundled": "fig13_two_pois"}, "spacing_m": 0.0001}},
     "blocks[0].start_grid.spacing_m", f"1600000000 cells; at most {MAX_START_GRID_CELLS}"),
], ids=["grid-product", "count", "start-grid-spacing"])
def test_a_spec_far_past_the_limits_is_refused_before_anything_is_built(block, field, needle, nothing_built) -> None:
    for confirmed in (True, False):
        with pytest.raises(SpecError) as err:
            parse_spec(_spec(**block), confirmed=confirmed)
        assert err.value.field == field and needle in err.value.message
    assert nothing_built == []


def test_a_sweep_past_the_confirmation_count_needs_yes(nothing_built) -> None:
    spec = _spec(scenarios=[{"random": {"kinds": ["crossing"], "count": CONFIRM_RUNS + 1}}])
    with pytest.raises(SpecError) as err:
        parse_spec(spec, confirmed=False)
    assert err.value.field == "blocks[0]"
    assert f"{CONFIRM_RUNS + 1} runs" in err.value.message and "only with --yes" in err.value.message
    assert nothing_built == []
    assert len(parse_spec(spec, confirmed=True).runs) == CONFIRM_RUNS + 1
    assert len(parse_spec(_spec(scenarios=[{"random": {"kinds": ["crossing"], "count": CONFIRM_RUNS}}]),
                          confirmed=False).runs) == CONFIRM_RUNS


def test_the_command_line_asks_for_yes_and_says_its_count(tmp_path) -> None:
    (tmp_path / "s.json").write_text(json.dumps(_spec(scenarios=[{"random": {"kinds": ["crossing"],
                                                                              "count": 10**5}}])))
    done = run_visplan("sweep", "s.json", "--out", "out", cwd=tmp_path)
    assert done.returncode == 2 and len(done.stderr.splitlines()) == 1
    assert "blocks[0]: 100000 runs" in done.stderr and "only with --yes" in done.stderr
    assert not (tmp_path / "out").exists()
    help_text = " ".join(build_parser()._subparsers._group_actions[0].choices["sweep"].format_help().split())  # type: ignore[union-attr]
    assert f"more than {CONFIRM_RUNS:,} runs" in help_text


def test_count_1e11_is_refused_within_a_memory_bound(tmp_path) -> None:
    (tmp_path / "s.json").write_text(json.dumps(_spec(scenarios=[{"random": {"count": 10**11}}])))
    done = run_visplan("sweep", "s.json", "--out", "out", "--yes", cwd=tmp_path)
    assert done.returncode == 2 and f"at most {MAX_RUNS}" in done.stderr


def _listener(first_bytes: bytes | None) -> tuple[socket.socket, int]:
    """A TCP listener that sends ``first_bytes`` to the first connection (or nothing), then
    holds it open until the listener is closed."""
    server = socket.create_server(("127.0.0.1", 0))
    closed = threading.Event()

    def serve() -> None:
        with server.accept()[0] as conn:
            if first_bytes:
                conn.sendall(first_bytes)
            closed.wait(30.0)

    threading.Thread(target=serve, daemon=True).start()
    return server, server.getsockname()[1]


@pytest.mark.parametrize("first_bytes, needle", [
    (None, "no Dask handshake within 0.5 s"),
    (b"HTTP/1.1 400 Bad Request\r\n\r\n", "does not speak Dask's protocol"),
], ids=["silent", "other-protocol"])
def test_a_scheduler_address_without_dask_is_refused(first_bytes, needle) -> None:
    server, port = _listener(first_bytes)
    with server, pytest.raises(SweepError, match=needle):
        check_handshake(f"tcp://127.0.0.1:{port}", timeout_s=0.5)


def test_a_dask_scheduler_passes_the_handshake_check() -> None:
    async def probe() -> None:
        async with Scheduler(host="127.0.0.1", port=0, dashboard_address=":0") as scheduler:
            await asyncio.get_running_loop().run_in_executor(None, check_handshake, scheduler.address)

    asyncio.run(probe())


def _stored(out: Path, spec_doc: dict) -> set[str]:
    spec = parse_spec(spec_doc)
    store = RowStore(out, columns(spec.parameters))
    for run in spec.runs:
        store.add(failed_row(run, "error", "stored by a test"))
    store.flush()
    (out / MANIFEST).write_text(json.dumps({"name": spec.name}))
    return {run.run_id for run in spec.runs}


def test_a_folder_holding_another_specs_table_is_refused(tmp_path) -> None:
    old = _stored(tmp_path, {"name": "old", "blocks": [{"scenarios": [{"bundled": "fig11_one_obstacle"}],
                                                        "planners": ["naive", "straight"]}]})
    new = parse_spec({"name": "new", "blocks": [{"scenarios": [{"bundled": "fig6_fov45"}], "planners": ["naive"]}]})
    with pytest.raises(SweepError, match="holds 2 runs of the sweep 'old' that 'new' does not have"):
        run_sweep(new, tmp_path, stream=None)
    assert stored_ids(tmp_path) == old
    assert json.loads((tmp_path / MANIFEST).read_text()) == {"name": "old"}


def test_a_folder_of_the_same_spec_resumes(tmp_path) -> None:
    doc = {"name": "same", "blocks": [{"scenarios": [{"bundled": "fig11_one_obstacle"}], "planners": ["naive"]}]}
    stored = _stored(tmp_path, doc)
    outcome = run_sweep(parse_spec(doc), tmp_path, stream=None)
    assert (outcome.total, outcome.stored_before, sum(outcome.statuses.values())) == (1, 1, 0)
    assert stored_ids(tmp_path) == stored
