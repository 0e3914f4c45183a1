"""Running a sweep on Dask: a LocalCluster here, or any cluster through its scheduler.

:func:`run_sweep` submits every run not yet stored in the sweep's folder as one Dask task,
writes each row as it comes back (:class:`visplan.sweep.store.RowStore`) and draws a progress
bar. Each worker flies its runs in a child process (:class:`visplan.sweep.sandbox.Sandbox`,
owned by a worker plugin) so that a run past its time limit can be stopped; a worker that dies
is retried by Dask and, when it keeps dying, its run becomes a ``lost`` row. Nothing here
schedules or queues: Dask does, and the same code runs on a laptop, on SLURM through
dask-jobqueue or on Kubernetes through dask-kubernetes.

:func:`run_serial` flies the same runs in this process, one after the other, without a time
limit: the reference the engine is compared with.
"""

from __future__ import annotations

import contextlib
import importlib.util
import itertools
import json
import logging
import math
import os
import socket
import struct
import sys
import threading
import time
import urllib.parse
import warnings
from collections import Counter, OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO, cast

from distributed import Client, LocalCluster, WorkerPlugin, as_completed, get_worker
from distributed.client import FutureCancelledError
from distributed.scheduler import KilledWorker

from visplan.errors import VisplanError, echo
from visplan.scenario import save_scenario
from visplan.sweep.runs import FAILED, columns, exception_text, execute_run, failed_row
from visplan.sweep.sandbox import Sandbox
from visplan.sweep.spec import RunSpec, SweepSpec
from visplan.sweep.store import RowStore, stored_ids

PLUGIN_NAME = "visplan-sweep-sandboxes"

MANIFEST = "sweep.json"
"""The file in a sweep's folder that keeps its spec and its start grids."""

CONNECT_TIMEOUT_S = 20.0
"""Longest wait for an existing scheduler to answer [s]."""

HANDSHAKE_TIMEOUT_S = 10.0
"""Longest wait for the first message of Dask's handshake from a ``tcp://`` scheduler [s]."""

MAX_HANDSHAKE_BYTES = 1_000_000
"""Largest first message taken for Dask's handshake (a scheduler's is a few hundred bytes);
the 8 bytes a service of another protocol sends first read as a length far beyond it."""


class SweepError(VisplanError):
    """A sweep that cannot start (a scheduler that does not answer); the message is one line."""


class SandboxPlugin(WorkerPlugin):
    """Gives each thread of a worker its own :class:`Sandbox`; kills them all at teardown.

    Idempotent: registering it again keeps the running sandboxes."""

    idempotent = True

    def setup(self, worker) -> None:
        self._sandboxes: dict[int, Sandbox] = {}
        self._lock = threading.Lock()

    def teardown(self, worker) -> None:
        with self._lock:
            for sandbox in self._sandboxes.values():
                sandbox.close()
            self._sandboxes.clear()

    def sandbox(self) -> Sandbox:
        with self._lock:
            return self._sandboxes.setdefault(threading.get_ident(), Sandbox())


def fly(runs: tuple[RunSpec, ...]) -> list[dict[str, Any]]:
    """The Dask task: ``runs`` flown one after the other in the calling worker thread's
    sandbox, each within its own time limit."""
    plugin = get_worker().plugins[PLUGIN_NAME]
    assert isinstance(plugin, SandboxPlugin)
    sandbox = plugin.sandbox()
    return [sandbox.run(run) for run in runs]


@dataclass
class SweepOutcome:
    """What a session did."""

    total: int
    """Runs in the spec."""
    stored_before: int
    """Of those, how many were stored before this session and skipped."""
    statuses: Counter = field(default_factory=Counter)
    """Rows written by this session, by status."""
    elapsed_s: float = 0.0
    """Wall time from the first submission to the last row [s]."""
    dashboard: str | None = None

    def summary(self, out_dir: Path) -> str:
        """One line: what is stored now, and what this session added."""
        ran = sum(self.statuses.values())
        counts = ", ".join(f"{n} {status}" for status, n in sorted(self.statuses.items()))
        session = (f"this session ran {ran} in {_duration(self.elapsed_s)} ({counts})" if ran
                   else "nothing left to run")
        return (f"sweep: {self.stored_before + ran} of {self.total} runs stored in {out_dir}; "
                f"{session}")


class Progress:
    """The progress bar: runs done (of the whole sweep), failures, rate and time left.

    On a terminal the bar is redrawn in place at most every ``redraw_s``; elsewhere (a log
    file) a line is printed every ``log_s``.
    """

    def __init__(self, total: int, done: int, stream: TextIO | None, redraw_s: float = 0.2,
                 log_s: float = 10.0) -> None:
        self.total, self.done, self.failed, self.fresh = total, done, 0, 0
        self.stream = stream
        self.tty = bool(stream is not None and stream.isatty())
        self.every_s = redraw_s if self.tty else log_s
        self.started = self.drawn = time.monotonic()

    def update(self, status: str) -> None:
        self.done += 1
        self.fresh += 1
        self.failed += status in FAILED
        if time.monotonic() - self.drawn >= self.every_s:
            self._draw()

    def finish(self) -> None:
        self._draw()
        if self.tty and self.stream is not None:
            self.stream.write("\n")

    def line(self) -> str:
        elapsed = time.monotonic() - self.started
        rate = self.fresh / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        width = 30
        filled = int(width * self.done / self.total) if self.total else width
        return (f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} runs, "
                f"{self.failed} failed, {rate:.1f} runs/s, {_duration(left)} left")

    def _draw(self) -> None:
        self.drawn = time.monotonic()
        if self.stream is None:
            return
        self.stream.write(("\r" if self.tty else "") + self.line() + ("" if self.tty else "\n"))
        self.stream.flush()


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


@contextlib.contextmanager
def connect(workers: int | None = None, scheduler: str | None = None) -> Iterator[Client]:
    """A Dask client: on a new LocalCluster of ``workers`` single-threaded processes (default:
    one per core), or on the cluster whose scheduler is at ``scheduler``."""
    if scheduler is not None:
        check_handshake(scheduler)
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as err:
            raise SweepError(f"--scheduler {scheduler}: cannot connect: {err}") from None
        with client:
            yield client
        return
    with warnings.catch_warnings():
        # A busy dashboard port moves to a free one, whose address is printed anyway.
        warnings.filterwarnings("ignore", message="Port .* is already in use", category=UserWarning)
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                               processes=True, dashboard_address="127.0.0.1:8787",
                               silence_logs=logging.CRITICAL)
    with cluster, Client(cluster) as client:
        yield client


def check_handshake(scheduler: str, timeout_s: float = HANDSHAKE_TIMEOUT_S) -> None:
    """Refuse a ``tcp://`` address where no Dask scheduler answers: a Dask server sends its
    handshake, one message framed by its 8-byte length, as soon as a connection opens. A
    listener that sends nothing within ``timeout_s``, or a length no handshake has (another
    protocol's first bytes), raises :class:`SweepError` before Dask's client is let near it
    (it waits its own timeout several times over, or tries to allocate exabytes)."""
    parts = urllib.parse.urlsplit(scheduler if "://" in scheduler else f"tcp://{scheduler}")
    if parts.scheme != "tcp":
        return
    try:
        host, port = parts.hostname, parts.port
    except ValueError as err:
        raise SweepError(f"--scheduler {scheduler}: {err}") from None
    if host is None or port is None:
        raise SweepError(f"--scheduler {scheduler}: expected tcp://HOST:PORT")
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            header = _receive(sock, 8, deadline)
            (length,) = struct.unpack("<Q", header)
            if length > MAX_HANDSHAKE_BYTES:
                raise SweepError(f"--scheduler {scheduler}: the service there does not speak Dask's protocol "
                                 f"(its first bytes are {header!r})")
            _receive(sock, length, deadline)
    except TimeoutError:
        raise SweepError(f"--scheduler {scheduler}: no Dask handshake within {timeout_s:g} s "
                         "(is a scheduler listening there?)") from None
    except OSError as err:
        raise SweepError(f"--scheduler {scheduler}: cannot connect: {err.strerror or err}") from None


def _receive(sock: socket.socket, size: int, deadline: float) -> bytes:
    """Exactly ``size`` bytes from ``sock`` before ``deadline`` (``TimeoutError`` otherwise)."""
    data = bytearray()
    while len(data) < size:
        left = deadline - time.monotonic()
        if left <= 0.0:
            raise TimeoutError
        sock.settimeout(left)
        chunk = sock.recv(min(size - len(data), 65536))
        if not chunk:
            raise ConnectionResetError("the connection closed during the handshake")
        data += chunk
    return bytes(data)


def _has_bokeh() -> bool:
    return importlib.util.find_spec("bokeh") is not None


def dashboard_line(client: Client) -> tuple[str, str | None]:
    """A line on the Dask dashboard, and its address when it serves one (it needs bokeh
    where the scheduler runs)."""
    link = client.dashboard_link if "dashboard" in client.scheduler_info()["services"] else None
    if link is None:
        return "dashboard: none (the scheduler runs without one)", None
    if not client.run_on_scheduler(_has_bokeh):
        return (f"dashboard: none at {link} (bokeh is not installed where the scheduler runs: "
                "pip install bokeh)"), None
    return f"dashboard: {link}", link


def write_manifest(spec: SweepSpec, out_dir: Path) -> None:
    """Keep the spec's text and every start grid's scenario in the sweep's folder (added to
    those of earlier sessions), so that the report needs nothing else."""
    path = out_dir / MANIFEST
    manifest = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
    grids = {g["scenario"]: g for g in manifest.get("start_grids", [])}
    for grid in spec.start_grids:
        file_name = f"start_grid_{grid.source.label}.json"
        assert grid.source.scenario is not None, "a start grid's scenario is loaded when the spec is read"
        save_scenario(grid.source.scenario, out_dir / file_name)
        grids[grid.source.label] = {"scenario": grid.source.label, "file": file_name,
                                    "spacing_m": grid.spacing_m, "starts": len(grid.starts)}
    manifest.update({"name": spec.name, "time_limit_s": spec.time_limit_s,
                     "runs": len(spec.runs), "parameters": list(spec.parameters),
                     "start_grids": list(grids.values()), "spec": spec.text})
    path.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")


def _refuse_foreign_rows(stored: set[str], spec: SweepSpec, out_dir: Path) -> None:
    """A folder whose table holds runs this spec does not have belongs to another sweep: the
    tables would mix and the report count the other's runs under this name."""
    foreign = stored - {run.run_id for run in spec.runs}
    if not foreign:
        return
    path = out_dir / MANIFEST
    try:
        owner = json.loads(path.read_text(encoding="utf-8")).get("name") if path.is_file() else None
    except (OSError, ValueError, AttributeError):
        owner = None
    of = f"of the sweep {echo(owner)}" if isinstance(owner, str) else "of another spec"
    raise SweepError(f"--out {out_dir}: holds {len(foreign)} runs {of} that {echo(spec.name)} does not have; "
                     "choose another folder (a sweep started again in its own folder skips what is there)")


def _rows_of(future, runs: tuple[RunSpec, ...]) -> list[dict[str, Any]]:
    """The rows a finished task brought back, or one failed row per run of a task that did
    not finish."""
    if future.status == "finished":
        return future.result()
    if future.status == "cancelled":
        reason = ("lost", "the task was cancelled (the scheduler lost it)")
    else:
        try:
            err = future.exception()
        except FutureCancelledError as cancelled:
            reason = ("lost", f"the task was cancelled: {cancelled}")
        else:
            reason = (("lost", f"its worker died: {err}") if isinstance(err, KilledWorker)
                      else ("error", exception_text(err)))
    return [failed_row(run, *reason) for run in runs]


def run_sweep(spec: SweepSpec, out_dir: Path, *, workers: int | None = None,
              scheduler: str | None = None, client: Client | None = None,
              runs_per_task: int = 1, stream: TextIO | None = sys.stderr,
              flush_s: float = 1.0) -> SweepOutcome:
    """Run every run of ``spec`` not yet stored in ``out_dir``, storing rows as they come.

    ``runs_per_task`` consecutive runs make one Dask task (a large cluster's scheduler then
    handles that many times fewer tasks; each run keeps its own time limit).

    The cluster is ``client``'s when given, else one from :func:`connect`. The run
    processes stay on a given client's workers, for its next sweep, until its cluster closes
    or ``client.unregister_worker_plugin(PLUGIN_NAME)``; on a cluster of its own they end with
    the sweep. Messages and the progress bar go to ``stream`` (``None``: silent).
    ``KeyboardInterrupt`` stores the rows that arrived before it and propagates.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    store = RowStore(out_dir, columns(spec.parameters), flush_s)
    done = stored_ids(out_dir)
    _refuse_foreign_rows(done, spec, out_dir)
    pending = [run for run in spec.runs if run.run_id not in done]
    outcome = SweepOutcome(total=len(spec.runs), stored_before=len(spec.runs) - len(pending))
    write_manifest(spec, out_dir)
    if pending:
        with contextlib.ExitStack() as stack:
            own_client = client is None
            if own_client:
                client = stack.enter_context(connect(workers, scheduler))
            _say(stream, f"sweep {spec.name}: {len(pending)} runs to go of {len(spec.runs)} "
                         f"({outcome.stored_before} stored already), "
                         f"{_threads(client)} worker threads so far")
            line, outcome.dashboard = dashboard_line(client)
            _say(stream, line)
            client.register_plugin(SandboxPlugin(), name=PLUGIN_NAME)
            if own_client:
                stack.callback(client.unregister_worker_plugin, PLUGIN_NAME)
            progress = Progress(len(spec.runs), outcome.stored_before, stream)
            tic = time.monotonic()
            try:
                for row in _submit_all(client, pending, runs_per_task):
                    store.add(row)
                    outcome.statuses[row["status"]] += 1
                    progress.update(row["status"])
            finally:
                store.flush()
                progress.finish()
            outcome.elapsed_s = time.monotonic() - tic
    store.compact()
    return outcome


def _submit_all(client: Client, runs: list[RunSpec], runs_per_task: int
                ) -> Iterator[dict[str, Any]]:
    """Rows of ``runs`` as their tasks finish; a few times the cluster's threads are in
    flight at a time, so that the scheduler never holds a whole large sweep."""
    window = max(64, 4 * _threads(client))
    batches = (tuple(runs[i:i + runs_per_task]) for i in range(0, len(runs), runs_per_task))
    by_key: dict[Any, tuple[RunSpec, ...]] = {}

    def submit(batch: tuple[RunSpec, ...]):
        future = client.submit(fly, batch, key=f"visplan-runs-{batch[0].run_id}-{len(batch)}")
        by_key[future.key] = batch
        return future

    flying = as_completed([submit(batch) for batch in itertools.islice(batches, window)])
    for future in flying:
        yield from _rows_of(future, by_key.pop(future.key))
        future.release()
        following = next(batches, None)
        if following is not None:
            flying.add(submit(following))


def run_serial(spec: SweepSpec) -> list[dict[str, Any]]:
    """Every run of ``spec`` flown in this process, in order, without a time limit."""
    cache: OrderedDict = OrderedDict()
    return [execute_run(run, cache) for run in spec.runs]


def _threads(client: Client) -> int:
    """Worker threads of the cluster now (a synchronous client answers at once)."""
    return sum(cast(dict[str, int], client.nthreads()).values())


def _say(stream: TextIO | None, text: str) -> None:
    if stream is not None:
        print(text, file=stream, flush=True)
