"""Seeded mutations of scenario and trajectory files, run through every ``visplan`` command.

Used by ``tests/test_cli_fuzz.py`` (a few dozen cases, and a larger run marked slow) and by
``benchmarks/fuzz_cli.py`` (the table of outcomes by class). A case is a command line and the
files it reads, made in a folder from a seeded generator; the cases run in a separate worker
process (``python -m tests.cli_fuzz CASES.json RESULTS.jsonl``) that calls ``visplan.cli.main``
in turn, with the file descriptors 1 and 2 sent to files per case, so that what OpenCV or
FFmpeg print from C is seen as well as Python's output. A case that kills the worker (a
segfault) is the one that started last; one that runs past its time limit is stopped by an
alarm and reported as a hang.

``serve`` is run with the playground's server replaced by a stand-in that returns at once:
what is fuzzed is the command line's handling of its input, not the server (the browser tests
cover that).

The mutation classes:

- ``scenario-value`` / ``trajectory-value``: one node of a bundled scenario (or of a short
  trajectory) replaced by a hostile value (wrong type, ``NaN``, ``1e308``, ``10**400``, a lone
  surrogate, an empty or nested container), deleted, duplicated or scaled;
- ``scenario-text`` / ``trajectory-text``: the file damaged as text (truncated, a byte changed,
  nested 1,000 levels deep, a 5,000-digit number, a byte-order mark, not UTF-8);
- ``scenario-limits``: files past the stated limits (docs/limits.md) or at odd corners
  (``dt = 1e-6``, a 1 km workspace, 5,000 boxes, a 20,000-vertex outline, ids that collide as
  scene names, no PoI, a lone-surrogate id, ``resolution = 10**400``, 1e308 coordinates);
- ``options``: absurd option values (``--rate 1e9``, a 300-character ``--out``, ``--workdir
  /dev/null``, ``--noise nan``);
- ``ascii-terminal``: non-ASCII ids printed to streams whose encoding is ASCII (what
  ``PYTHONIOENCODING=ascii`` or a C locale gives);
- ``disk-full``: every write past 4 kB refused (``RLIMIT_FSIZE``), as on a full disk.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import os
import random
import re
import resource
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
SCENARIO_DIR = ROOT / "assets" / "scenarios"

CLASSES = ("scenario-value", "scenario-text", "scenario-limits", "trajectory-value", "trajectory-text",
           "options", "ascii-terminal", "disk-full")
FILE_SIZE_LIMIT_BYTES = 4096
"""What the ``disk-full`` class lets a process write to any one file."""
FUZZ_T_MAX_S = 3.0
"""Simulated time of a fuzzed run: long enough to move, short enough for many cases."""

_HOSTILE: tuple[Any, ...] = (
    None, True, False, 0, -1, 1e-300, 1e300, 1e308, -1e308, 10**400, 2**63, float("nan"), float("inf"),
    "", "x", "\ud800", "a.b", "\u00e9" * 100, "\n", [], [[]], [None], {}, {"a": 1}, [0.0] * 4, [1e308] * 4,
)
"""Values a mutation puts in place of a node (NaN and inf are written as JSON's missing tokens)."""


@dataclasses.dataclass
class Case:
    """One command line to run and the class of mutation it comes from."""

    id: str
    cls: str
    argv: list[str]
    encoding: str | None = None
    """The encoding of stdout and stderr for this case (``ascii``: as ``PYTHONIOENCODING=ascii``
    sets it), or the worker's own."""


# ------------------------------------------------------------------------------- mutations


def _nodes(doc: Any, path: tuple = ()) -> list[tuple]:
    """Every path into a JSON tree (keys and indices), the root excluded."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for key, value in items:
        out.append((*path, key))
        # Long arrays of numbers (a trajectory's rows): a few of their elements are enough.
        if isinstance(value, list) and len(value) > 8:
            for i in sorted({0, 1, len(value) // 2, len(value) - 1}):
                out.append((*path, key, i))
                if isinstance(value[i], list):
                    out.extend((*path, key, i, j) for j in range(len(value[i])))
        else:
            out.extend(_nodes(value, (*path, key)))
    return out


def _get(doc: Any, path: tuple) -> Any:
    for key in path:
        doc = doc[key]
    return doc


def mutate_doc(doc: Any, rng: random.Random) -> tuple[str, Any]:
    """One seeded structural mutation of a parsed JSON document: ``(description, new doc)``."""
    doc = copy.deepcopy(doc)
    path = rng.choice(_nodes(doc))
    parent, key = _get(doc, path[:-1]), path[-1]
    where = ".".join(str(p) for p in path)
    op = rng.choice(("replace", "replace", "replace", "delete", "duplicate", "scale"))
    if op == "delete":
        del parent[key]
        return f"delete {where}", doc
    if op == "duplicate" and isinstance(parent, list):
        parent.insert(key, copy.deepcopy(parent[key]))
        return f"duplicate {where}", doc
    if op == "scale" and isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
        factor = rng.choice((-1.0, 2.0, 1e6, 1e-6))
        parent[key] = parent[key] * factor
        return f"scale {where} by {factor:g}", doc
    value = rng.choice(_HOSTILE)
    parent[key] = copy.deepcopy(value)
    return f"set {where} = {ascii(value)[:30]}", doc


def mutate_text(text: str, rng: random.Random) -> tuple[str, bytes]:
    """One seeded damage to a file's text: ``(description, bytes)``."""
    data = text.encode("utf-8")
    op = rng.choice(("truncate", "byte", "nest", "digits", "bom", "latin1", "nan", "empty"))
    if op == "truncate":
        cut = rng.randrange(len(data))
        return f"truncated at byte {cut}", data[:cut]
    if op == "byte":
        at = rng.randrange(len(data))
        return f"byte {at} set to {data[at] ^ 0x5A:#x}", data[:at] + bytes([data[at] ^ 0x5A]) + data[at + 1:]
    if op == "nest":
        return "1,000 levels of nesting in name", text.replace('"name": ', '"name": ' + "[" * 1000 + "]" * 1000 + ", \"n\": ", 1).encode()
    if op == "digits":
        return "a 5,000-digit number", text.replace("0.", "1" + "0" * 5000 + ".", 1).encode()
    if op == "bom":
        return "a UTF-8 byte-order mark", b"\xef\xbb\xbf" + data
    if op == "latin1":
        return "a Latin-1 byte in a string", data.replace(b'"', b'"\xe9', 1)
    if op == "nan":
        return "the first 0.0 written NaN", text.replace("0.0", "NaN", 1).encode()
    return "empty file", b""


def _limit_docs(base: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """Well-formed scenarios past the stated limits or at odd corners."""

    def with_(change) -> dict[str, Any]:
        doc = copy.deepcopy(base)
        change(doc)
        return doc

    def square(x: float, y: float, r: float = 0.05, n: int = 4) -> list[list[float]]:
        return [[x + r * math.cos(2 * math.pi * k / n), y + r * math.sin(2 * math.pi * k / n)] for k in range(n)]

    boxes = [{"id": f"b{k}", "polygon": square(-3.9 + 0.11 * (k % 70), 3.5 + 0.11 * (k // 70), 0.04)}
             for k in range(5000)]
    outline = [{"id": "wavy", "polygon": [[3.0 + 0.4 * math.cos(2 * math.pi * k / 20000) * (1 + 0.1 * math.sin(k)),
                                           3.0 + 0.4 * math.sin(2 * math.pi * k / 20000)] for k in range(20000)]}]
    return [
        ("planner.dt = 1e-6", with_(lambda d: d.setdefault("planner", {}).update(dt=1e-6))),
        ("planner.t_max = 1e9", with_(lambda d: d.setdefault("planner", {}).update(t_max=1e9))),
        ("a 1 km workspace", with_(lambda d: d["workspace"].update(min=[-500.0, -500.0, 0.0], max=[500.0, 500.0, 2.5]))),
        ("5,000 boxes", with_(lambda d: d.update(obstacles=boxes))),
        ("a 20,000-vertex outline", with_(lambda d: d.update(obstacles=outline))),
        ("ids a.b and a_b", with_(lambda d: d.update(obstacles=[dict(o, id=i) for o, i in zip(d["obstacles"][:2] * 2, ("a.b", "a_b"))]))),
        ("a lone-surrogate PoI id", with_(lambda d: (d["pois"][0].update(id="\ud800"), d.pop("mission", None)))),
        ("a 300-character id", with_(lambda d: d["obstacles"][0].update(id="o" * 300) if d.get("obstacles") else d.update(name="n" * 300))),
        ("a control character in the name", with_(lambda d: d.update(name="a\x07b"))),
        ("no PoI", with_(lambda d: (d.update(pois=[]), d.pop("mission", None)))),
        ("40 PoIs", with_(lambda d: d.update(pois=[{"id": f"p{k}", "position": [-3.5 + 0.15 * k, -3.5, 1.0]} for k in range(40)]))),
        ("camera.resolution = 10**400", with_(lambda d: d.setdefault("camera", {}).update(resolution=[10**400, 324]))),
        ("1e308 coordinates", with_(lambda d: d["obstacles"][0].update(polygon=[[1e308, 1e308], [-1e308, 1e308], [0.0, -1e308]]) if d.get("obstacles") else d.update(start=[1e308] * 4))),
        ("120,000 obstacles", with_(lambda d: d.update(obstacles=[{"id": f"o{k}", "polygon": [[-3, -3], [-2, -3], [-3, -2]]}
                                                                  for k in range(120_000)]))),
        ("a 500,000-vertex outline", with_(lambda d: d.update(obstacles=[{"id": "o", "polygon": [[k, 0] for k in range(500_000)]}]))),
        ("a mission leg watching no PoI", with_(lambda d: d.update(mission=[{"goal": d["goal"], "pois": []}]))),
        ("an unknown PoI of a megabyte", with_(lambda d: d.update(mission=[{"goal": d["goal"], "pois": ["x" * 1_000_000]}]))),
        ("planner.dt = 1e308", with_(lambda d: d.setdefault("planner", {}).update(dt=1e308, t_max=1.7e308))),
    ]


# ------------------------------------------------------------------------------- the cases


def _big_sweeps() -> list[dict[str, Any]]:
    """Sweep blocks far past the sizes a sweep takes (docs/sweeps.md)."""
    return [
        {"scenarios": [{"bundled": "default"}], "planners": ["cvf"],
         "grid": {"planner.gain": [0.1 + 1e-4 * i for i in range(10_000)], "standoff": [0.2 + 1e-4 * i for i in range(12_000)]}},
        {"scenarios": [{"random": {"count": 10**11}}], "planners": ["cvf"]},
        {"scenarios": [{"random": {"kinds": ["crossing"], "count": 10**5}}], "planners": ["cvf"]},
        {"start_grid": {"scenario": {"bundled": "fig13_two_pois"}, "spacing_m": 1e-4}, "planners": ["cvf"]},
    ]


def _stretched(traj: dict[str, Any], dt_s: float) -> dict[str, Any]:
    """A valid trajectory with its step stretched to ``dt_s``: the same states, a far longer flight."""
    doc = copy.deepcopy(traj)
    doc["dt"] = dt_s
    doc["t"] = [k * dt_s for k in range(len(doc["t"]))]
    return doc


def _write(folder: Path, name: str, data: str | bytes) -> Path:
    path = folder / name
    path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass"))
    return path


def _dumps(doc: Any) -> str:
    """JSON as Python writes it: NaN and Infinity as tokens, lone surrogates escaped."""
    return json.dumps(doc)


def _scenario_command(rng: random.Random, path: Path, folder: Path, tag: str, heavy: bool) -> list[str]:
    command = rng.choice(("check", "check", "run", "run", "run", "serve") + (("compare",) if heavy else ()))
    if command == "run":
        out = folder / f"{tag}.traj.json"
        planner = rng.choice(("cvf", "cvf", "naive", "straight", "gvg"))
        return ["run", str(path), "--planner", planner, "--out", str(out)]
    if command == "compare":
        out = folder / f"{tag}.compare"
        return ["compare", str(path), "--out", str(out), "--planners", "straight", "naive"]
    if command == "serve":
        return ["serve", str(path), "--workdir", str(folder / "workdir")]
    return ["check", str(path)]


def _trajectory_command(rng: random.Random, path: Path, folder: Path, tag: str, heavy: bool) -> list[str]:
    choices = ["film", "film", "export", "export", "export"] + (["fly"] if heavy else [])
    command = rng.choice(choices)
    if command == "film":
        out = folder / f"{tag}.{rng.choice(('mp4', 'gif'))}"
        return ["film", str(path), "--out", str(out)]
    if command == "export":
        fmt = rng.choice(("crazyswarm-csv", "setpoints-csv", "mjcf"))
        out = folder / f"{tag}.{'xml' if fmt == 'mjcf' else 'csv'}"
        return ["export", str(path), "--format", fmt, "--out", str(out)]
    return ["fly", str(path)]


def _bases() -> dict[str, dict[str, Any]]:
    """The bundled scenarios, each run for ``FUZZ_T_MAX_S``."""
    docs = {}
    for path in sorted(SCENARIO_DIR.glob("*.json")):
        doc = json.loads(path.read_text())
        doc.setdefault("planner", {})["t_max"] = FUZZ_T_MAX_S
        docs[path.stem] = doc
    return docs


def short_trajectories() -> dict[str, dict[str, Any]]:
    """Short runs (one PoI, two PoIs) to mutate, as trajectory documents."""
    import visplan
    from visplan.scenario import load_bundled_scenario

    out = {}
    for name in ("fig6_fov45", "fig13_two_pois"):
        scn = load_bundled_scenario(name)
        scn = dataclasses.replace(scn, planner=dataclasses.replace(scn.planner, t_max=1.0))
        out[name] = json.loads(json.dumps(visplan.simulate(scn).to_json()))
    return out


def make_cases(folder: Path, counts: dict[str, int], seed: int, heavy: bool = False) -> list[Case]:
    """``counts[cls]`` cases of each class, their files written under ``folder``.

    ``heavy``: mutated files go to ``compare`` (every figure drawn) and ``fly`` (a simulator
    compiled) too, which take seconds to a minute a case; otherwise those two commands get only
    the ``options`` class's bad inputs.
    """
    rng = random.Random(seed)
    folder.mkdir(parents=True, exist_ok=True)
    scenarios = _bases()
    trajectories = short_trajectories()
    good = _write(folder, "good.traj.json", _dumps(trajectories["fig6_fov45"]))
    scenario = SCENARIO_DIR / "fig6_fov45.json"
    cases: list[Case] = []

    def add(cls: str, argv: list[str], encoding: str | None = None) -> None:
        cases.append(Case(f"{cls}-{len(cases)}", cls, argv, encoding))

    for k in range(counts.get("scenario-value", 0)):
        name = rng.choice(sorted(scenarios))
        what, doc = mutate_doc(scenarios[name], rng)
        path = _write(folder, f"sv{k}.json", _dumps(doc))
        add("scenario-value", _scenario_command(rng, path, folder, f"sv{k}", heavy))
        cases[-1].id += f" {name}: {what}"
    for k in range(counts.get("scenario-text", 0)):
        name = rng.choice(sorted(scenarios))
        what, data = mutate_text(_dumps(scenarios[name]), rng)
        path = _write(folder, f"st{k}.json", data)
        add("scenario-text", _scenario_command(rng, path, folder, f"st{k}", heavy))
        cases[-1].id += f" {name}: {what}"
    limit_docs = _limit_docs(scenarios["default"])
    for k in range(counts.get("scenario-limits", 0)):
        what, doc = limit_docs[k % len(limit_docs)]
        path = _write(folder, f"sl{k}.json", _dumps(doc))
        add("scenario-limits", _scenario_command(rng, path, folder, f"sl{k}", heavy))
        cases[-1].id += f": {what}"
    for cls, damage in (("trajectory-value", "doc"), ("trajectory-text", "text")):
        for k in range(counts.get(cls, 0)):
            name = rng.choice(sorted(trajectories))
            if damage == "doc":
                what, doc = mutate_doc(trajectories[name], rng)
                data: str | bytes = _dumps(doc)
            else:
                what, data = mutate_text(_dumps(trajectories[name]), rng)
            path = _write(folder, f"{cls[0]}{damage[0]}{k}.json", data)
            add(cls, _trajectory_command(rng, path, folder, f"{cls[0]}{damage[0]}{k}", heavy))
            cases[-1].id += f" {name}: {what}"
    long_name = folder / ("n" * 300 + ".json")
    stretched = _write(folder, "long.traj.json", _dumps(_stretched(trajectories["fig6_fov45"], 100.0)))
    options = [
        ["export", str(good), "--format", "setpoints-csv", "--out", str(folder / "r.csv"), "--rate", "1e9"],
        ["export", str(good), "--format", "setpoints-csv", "--out", str(folder / "r.csv"), "--rate", "nan"],
        ["run", str(scenario), "--out", str(long_name)],
        ["film", str(good), "--out", str(folder / ("n" * 300 + ".mp4"))],
        ["export", str(good), "--format", "mjcf", "--out", str(folder / ("n" * 300 + ".xml"))],
        ["serve", "--workdir", "/dev/null"],
        ["fly", str(good), "--noise", "nan"],
        ["fly", str(good), "--gust", "-1"],
        ["film", str(good), "--out", str(folder / "missing" / "f.mp4")],
        ["run", str(folder / "missing.json")],
        ["film", str(folder), "--out", str(folder / "f.gif")],
        ["check", "/dev/zero"],
        ["compare", str(folder / "missing.json"), "--out", str(folder / "c")],
        ["compare", str(good), "--out", str(folder / "c")],
        ["fly", str(scenario)],
        ["fly", str(folder / "missing.json")],
        ["sweep", str(scenario), "--out", str(folder / "sweep")],
        ["sweep", str(good), "--out", str(folder / ("n" * 300))],
        ["sweep-report", str(folder / "missing")],
        ["sweep-report", str(good)],
        ["fly", str(good), "--seed", "-5"],
        *(["sweep", str(_write(folder, f"big{k}.json", json.dumps({"blocks": [block]}))), "--out", str(folder / f"big{k}")]
          for k, block in enumerate(_big_sweeps())),
        *([command, str(stretched), *extra] for command, extra in (
            ("film", ["--out", str(folder / "long.mp4")]),
            ("export", ["--format", "setpoints-csv", "--out", str(folder / "long.csv")]),
            ("fly", []))),
    ]
    for k in range(counts.get("options", 0)):
        add("options", options[k % len(options)])
    for k in range(counts.get("ascii-terminal", 0)):
        doc = copy.deepcopy(scenarios["default"])
        doc["pois"][0]["id"] = rng.choice(("t\u00e4g", "\u6807\u7b7e", "tag\u2013one"))
        doc["obstacles"][0]["id"] = "Kr\u00e4te"
        path = _write(folder, f"at{k}.json", _dumps(doc))
        argv = ["check", str(path)] if k % 2 == 0 else ["run", str(path), "--out", str(folder / f"at{k}.traj.json")]
        add("ascii-terminal", argv, "ascii")
    disk_full = [
        lambda k: ["run", str(scenario), "--out", str(folder / f"df{k}.json")],
        lambda k: ["film", str(good), "--out", str(folder / f"df{k}.mp4")],
        lambda k: ["film", str(good), "--out", str(folder / f"df{k}.gif")],
        lambda k: ["export", str(good), "--format", "setpoints-csv", "--out", str(folder / f"df{k}.csv")],
    ]
    for k in range(counts.get("disk-full", 0)):
        add("disk-full", disk_full[k % len(disk_full)](k))
    return cases


# ------------------------------------------------------------------------------- running


def run_cases(cases: list[Case], folder: Path, time_limit_s: float) -> list[dict[str, Any]]:
    """Run the cases in a worker process (a new one after a case that kills it); one result
    dict per case."""
    return _run_worker(cases, folder, time_limit_s)


def _run_worker(cases: list[Case], folder: Path, time_limit_s: float) -> list[dict[str, Any]]:
    """The cases in one worker; a case that kills it (or blocks where the alarm cannot stop it)
    is recorded, and a new worker goes on with the ones after it."""
    pending = list(cases)
    results: list[dict[str, Any]] = []
    while pending:
        spec = folder / "cases.json"
        out = folder / "results.jsonl"
        spec.write_text(json.dumps({"time_limit_s": time_limit_s,
                                    "cases": [dataclasses.asdict(c) for c in pending]}))
        out.write_text("")
        worker_env = {**os.environ, "PYTHONPATH": str(ROOT)}
        try:
            done = subprocess.run(
                [sys.executable, "-m", "tests.cli_fuzz", str(spec), str(out)], cwd=ROOT, env=worker_env,
                stdin=subprocess.DEVNULL, capture_output=True, timeout=60.0 + 2.0 * time_limit_s * len(pending),
            )
            code, worker_stderr = done.returncode, done.stderr.decode("utf-8", "replace")
        except subprocess.TimeoutExpired:
            code, worker_stderr = None, "timed out"
        lines = [json.loads(line) for line in out.read_text().splitlines()]
        finished = [r for r in lines if "code" in r]
        results.extend(finished)
        finished_ids = {r["id"] for r in finished}
        unfinished = [r["started"] for r in lines if "started" in r and r["started"] not in finished_ids]
        if code == 0 and len(finished) == len(pending):
            break
        if not unfinished:
            raise RuntimeError(f"the fuzz worker failed outside a case (exit {code}): {worker_stderr[-2000:]}")
        index = [c.id for c in pending].index(unfinished[-1])
        crashed = pending[index]
        results.append({**{k: getattr(crashed, k) for k in ("id", "cls", "argv")}, "code": code,
                        "stdout": "", "stderr": "", "hang": code is None,
                        "traceback": None if code is None else f"worker ended by signal {-code} (exit {code})",
                        "seconds": math.nan, "maxrss_mb": math.nan})
        pending = pending[index + 1:]
    return results


class _Hang(BaseException):
    """Raised by the alarm in a case that runs past its time limit (no ``except Exception`` stops it)."""


def _on_alarm(signum, frame) -> None:
    raise _Hang()


@contextlib.contextmanager
def _captured_fds():
    """File descriptors 1 and 2 (and Python's streams) sent to pipes while the block runs;
    yields a list that holds their text once the block is done. Pipes, not files, so that the
    ``disk-full`` limit on file sizes leaves them alone."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    chunks: list[list[bytes]] = [[], []]
    readers = []
    for fd, sink in ((1, chunks[0]), (2, chunks[1])):
        read_end, write_end = os.pipe()
        os.dup2(write_end, fd)
        os.close(write_end)
        reader = threading.Thread(target=_drain, args=(read_end, sink), daemon=True)
        reader.start()
        readers.append(reader)
    texts: list[str] = []
    try:
        yield texts
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)  # closes the pipes' last write ends: the readers see their end
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])
        for reader in readers:
            reader.join()
        texts.extend(b"".join(sink).decode("utf-8", "replace") for sink in chunks)


def _drain(fd: int, sink: list[bytes]) -> None:
    with os.fdopen(fd, "rb", buffering=0) as pipe:
        while data := pipe.read(65536):
            sink.append(data)


def _serve_stand_in(scenario, host, port, workdir, **limits):
    return 0


def _install_serve_stand_in() -> None:
    """``visplan_app.server`` as a module whose ``serve`` returns at once (the real one would
    start a server, and importing it costs seconds)."""
    import types

    module = types.ModuleType("visplan_app.server")
    module.serve = _serve_stand_in
    sys.modules["visplan_app.server"] = module


def _set_encoding(encoding: str | None) -> list[tuple]:
    """Python's stdout and stderr switched to ``encoding``; what to restore afterwards."""
    saved = [(s, s.encoding, s.errors) for s in (sys.stdout, sys.stderr)]
    if encoding is not None:
        for stream in (sys.stdout, sys.stderr):
            stream.reconfigure(encoding=encoding, errors="strict")
    return saved


def _restore_encoding(saved: list[tuple]) -> None:
    for stream, encoding, errors in saved:
        stream.reconfigure(encoding=encoding, errors=errors)


def worker(spec_path: str, out_path: str) -> None:
    """Run every case of ``spec_path`` through ``visplan.cli.main``, one JSON line per case."""
    from visplan.cli import main

    _install_serve_stand_in()
    spec = json.loads(Path(spec_path).read_text())
    signal.signal(signal.SIGALRM, _on_alarm)
    # Past the disk-full class's limit a write fails with EFBIG instead of killing the process.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    hard_fsize = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    with open(out_path, "a") as out:
        for case in spec["cases"]:
            out.write(json.dumps({"started": case["id"]}) + "\n")
            out.flush()
            tb = None
            hang = False
            tic = time.perf_counter()
            streams = _set_encoding(case["encoding"])
            with _captured_fds() as texts:
                signal.setitimer(signal.ITIMER_REAL, spec["time_limit_s"])
                if case["cls"] == "disk-full":
                    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_SIZE_LIMIT_BYTES, hard_fsize))
                try:
                    code = main(case["argv"])
                except SystemExit as stop:
                    code = stop.code if isinstance(stop.code, int) else 1
                except _Hang:
                    code, hang = None, True
                except BaseException:  # noqa: BLE001 - any escape from main is what the fuzz looks for
                    code, tb = None, traceback.format_exc()
                finally:
                    signal.setitimer(signal.ITIMER_REAL, 0)
                    resource.setrlimit(resource.RLIMIT_FSIZE, (hard_fsize, hard_fsize))
            _restore_encoding(streams)
            result = {**{k: case[k] for k in ("id", "cls", "argv")}, "code": code, "stdout": texts[0][-2000:],
                      "stderr": texts[1][-4000:], "traceback": tb, "hang": hang,
                      "seconds": time.perf_counter() - tic,
                      "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
            out.write(json.dumps(result) + "\n")
            out.flush()


# ------------------------------------------------------------------------------- judging


def _error_lines(stderr: str) -> list[str]:
    """stderr without the film's progress bar (redrawn in place with carriage returns)."""
    return [line for line in stderr.replace("\r", "\n").splitlines() if line.strip() and not line.startswith("film [")]


def problems(result: dict[str, Any]) -> list[str]:
    """What is wrong with one case's outcome (empty when it is fine)."""
    found = []
    if result["hang"]:
        found.append("hang")
    if result["traceback"]:
        found.append("traceback: " + result["traceback"].strip().splitlines()[-1])
    if result["code"] not in (0, 1, 2) and not result["hang"] and not result["traceback"]:
        found.append(f"exit code {result['code']}")
    lines = _error_lines(result["stderr"])
    if any("Traceback" in line or "Warning" in line for line in lines):
        found.append("a traceback or warning on stderr: " + " | ".join(lines)[:300])
    if result["code"] == 2:
        if len(lines) != 1:
            found.append(f"exit 2 with {len(lines)} lines on stderr: " + " | ".join(lines)[:300])
        elif not any(Path(a).name[:40] in lines[0] for a in result["argv"] if os.sep in a) \
                and not re.search(r"(^| )--[a-z]", lines[0]):
            found.append(f"exit 2 without the file or the option: {lines[0][:200]}")
    if result["cls"] == "disk-full" and result["code"] == 0:
        found.append("a write past the file size limit reported success")
    return found


def names_a_field(result: dict[str, Any]) -> bool:
    """Whether an exit-2 line names a field (``pois[0].id``, ``t[3]``) or an option (``--rate``)."""
    lines = _error_lines(result["stderr"])
    return bool(lines) and bool(re.search(r"(: |^)(--[a-z-]+|[a-z_]+(\[\d+\])*(\.[a-z_]+(\[\d+\])*)*)(: | )", lines[0]))


def table(results: list[dict[str, Any]]) -> str:
    """The outcome of every class: cases, exit codes, exit 2 naming a field, tracebacks, hangs,
    the slowest case and the worker's peak memory."""
    rows = ["| class | cases | exit 0 | exit 1 | exit 2 | exit 2 naming a field | tracebacks or signals | hangs "
            "| other problems | slowest case | max RSS |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for cls in CLASSES:
        mine = [r for r in results if r["cls"] == cls]
        if not mine:
            continue
        codes = [r["code"] for r in mine]
        exit2 = [r for r in mine if r["code"] == 2]
        crashed = sum(1 for r in mine if r["traceback"])
        hangs = sum(1 for r in mine if r["hang"])
        other = sum(1 for r in mine if problems(r) and not r["traceback"] and not r["hang"])
        slowest = max((r["seconds"] for r in mine if math.isfinite(r["seconds"])), default=math.nan)
        rss = max((r["maxrss_mb"] for r in mine if math.isfinite(r["maxrss_mb"])), default=math.nan)
        rows.append(f"| {cls} | {len(mine)} | {codes.count(0)} | {codes.count(1)} | {len(exit2)} | "
                    f"{sum(names_a_field(r) for r in exit2)} | {crashed} | {hangs} | {other} | {slowest:.1f} s | {rss:.0f} MB |")
    return "\n".join(rows)


if __name__ == "__main__":
    worker(sys.argv[1], sys.argv[2])
