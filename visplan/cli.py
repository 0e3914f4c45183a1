"""The ``visplan`` command: run, check, serve, compare, report, film, export, fly, review, sweep, bench.

This module owns argument parsing and the handling of bad input: a scenario or trajectory
that cannot be used, a bad option or an unwritable output ends with one line on stderr
that names the file and the field, and exit code 2, never a traceback. Exit codes
(docs/formats.md): 0 done; 1 ran, but the goal was not reached or a constraint was violated
(``check``: a state is not admissible); 2 bad input.

The subcommands' work lives elsewhere and is imported only when that subcommand runs, so
``visplan --help`` and ``visplan check`` stay light. Those functions return an exit code
(``None`` counts as 0).
"""

from __future__ import annotations

import argparse
import io
import math
import os
import sys
import urllib.parse
from collections.abc import Callable, Iterator, Sequence
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, NoReturn

from visplan.baselines import CONTROLLERS
from visplan.errors import VisplanError
from visplan.fields.cvf import PlanningError
from visplan.metrics import VIOLATION_TOL
from visplan.scenario import Scenario, ScenarioError, load_scenario

EXPORT_FORMATS = ("crazyswarm-csv", "setpoints-csv", "mjcf")
FILM_SUFFIXES = (".mp4", ".gif")
OPTIONAL_PACKAGES = {"casadi": "mpc", "matplotlib": "report", "crazyflow": "sim", "dask": "sweep",
                     "pyarrow": "sweep", "rosbags": "review"}
"""Packages only some commands need -> the extra that installs them."""


class BadInput(VisplanError):
    """An option or an output the command cannot use; its message is the one line printed on
    stderr (it names the option or the file itself)."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 < port < 65536:
        raise argparse.ArgumentTypeError(f"port must lie in 1..65535, got {port}")
    return port


def _origin(text: str) -> str:
    """A page origin for ``serve --allow-origin``: ``http(s)://host[:port]``, nothing more."""
    parts = urllib.parse.urlsplit(text.strip())
    try:
        port_ok = parts.port is None or 0 < parts.port < 65536
    except ValueError:
        port_ok = False
    plain = not (parts.path.strip("/") or parts.query or parts.fragment or parts.username or parts.password)
    if parts.scheme not in ("http", "https") or not parts.hostname or not plain or not port_ok:
        raise argparse.ArgumentTypeError(f"not an origin (scheme://host[:port]): {text!r}")
    return f"{parts.scheme}://{parts.netloc}".lower()


def _positive_number(unit: str):
    """An argument type: a finite number above zero, in ``unit``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(value) and value > 0.0):
            raise argparse.ArgumentTypeError(f"must be a positive number of {unit}, got {text}")
        return value

    return parse


def _whole_number(least: int) -> Callable[[str], int]:
    """An argument type: a whole number of at least ``least``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if value < least:
            raise argparse.ArgumentTypeError(f"must be at least {least}, got {value}")
        return value

    return parse


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``visplan`` argument parser with all subcommands."""
    parser = _Parser(
        prog="visplan",
        description="Visibility-aware planning for a camera drone (docs/formats.md).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Read when the parser is built: a planner registered after this module's import is offered.
    planners = tuple(CONTROLLERS)

    p = sub.add_parser("serve", help="the browser playground")
    p.add_argument("scenario", nargs="?", type=Path, metavar="SCENARIO",
                   help="scenario to open (default: resume the autosave, else the bundled default)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default %(default)s)")
    p.add_argument("--port", type=_port, default=8080, help="port (default %(default)s)")
    p.add_argument("--workdir", type=Path, default=Path("~/.visplan"),
                   help="the only folder the browser reads and writes; autosaves go here, other "
                        "rooms' in rooms/NAME/ (default %(default)s)")
    p.add_argument("--max-rooms", type=_whole_number(1), default=12,
                   help="rooms loaded at once (default %(default)s)")
    p.add_argument("--max-browsers", type=_whole_number(1), default=48,
                   help="browsers connected at once (default %(default)s)")
    p.add_argument("--idle-unload", type=_positive_number("seconds"), default=300.0, metavar="S",
                   help="seconds an empty room stays loaded before it is saved and unloaded (default %(default)s)")
    p.add_argument("--workers", type=_whole_number(1), default=2,
                   help="planner threads shared by the rooms (default %(default)s)")
    p.add_argument("--allow-origin", type=_origin, action="append", default=[], metavar="ORIGIN",
                   help="a page origin (scheme://host[:port]) allowed to open the playground besides "
                        "its own, e.g. behind a reverse proxy; repeat for several (docs/limits.md)")
    p.add_argument("--time-limit", type=_positive_number("seconds"), default=10.0, metavar="S",
                   help="seconds after which a plan in progress is given up (default %(default)s)")

    p = sub.add_parser("run", help="simulate a scenario and write the trajectory")
    p.add_argument("scenario", type=Path, metavar="SCENARIO")
    p.add_argument("--planner", choices=planners, default="cvf",
                   help="controller to fly (default %(default)s)")
    p.add_argument("--out", type=Path, metavar="F", help="trajectory file to write")

    p = sub.add_parser("check", help="is each start, goal and waypoint admissible?")
    p.add_argument("scenario", type=Path, metavar="SCENARIO")

    p = sub.add_parser("compare", help="every planner on one scenario: table and figures")
    p.add_argument("scenario", type=Path, metavar="SCENARIO")
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--planners", nargs="+", choices=planners, metavar="PLANNER",
                   help=f"subset to run (default all: {' '.join(planners)})")

    p = sub.add_parser("report", help="regenerate the evaluation report from the bundled scenarios")
    p.add_argument("--out", type=Path, default=Path("docs"), metavar="DIR",
                   help="folder to write (default %(default)s)")

    p = sub.add_parser("film", help="the onboard camera view along a run")
    p.add_argument("trajectory", type=Path, metavar="TRAJ")
    p.add_argument("--out", type=Path, required=True, metavar="F.mp4|F.gif")

    p = sub.add_parser("export", help="files that fly the run, or simulate it elsewhere")
    p.add_argument("trajectory", type=Path, metavar="TRAJ")
    p.add_argument("--format", choices=EXPORT_FORMATS, required=True, dest="fmt")
    p.add_argument("--out", type=Path, required=True, metavar="F")
    p.add_argument("--force", action="store_true",
                   help="write the best flight fit even when it breaks a constraint")
    p.add_argument("--rate", type=_positive_number("Hz"), default=50.0, metavar="HZ",
                   help="setpoints-csv sample rate (default %(default)s)")

    p = sub.add_parser("fly", help="fly the exported flight on a simulated Crazyflie and re-check it")
    p.add_argument("trajectory", type=Path, metavar="TRAJ")
    p.add_argument("--noise", type=_non_negative, default=0.0, metavar="M",
                   help="standard deviation of the position estimate's noise in m (default %(default)s)")
    p.add_argument("--gust", type=_non_negative, default=0.0, metavar="N",
                   help="peak force of one horizontal gust in N (default %(default)s)")
    p.add_argument("--seed", type=_whole_number(0), default=0, help="seed of the noise and the gust, a whole number >= 0 "
                   "(default %(default)s)")

    p = sub.add_parser("review", help="re-check a flown flight's log against its scenario and plan (docs/review.md)")
    p.add_argument("log", type=Path, metavar="LOG", help="a rosbag2 (its folder, sqlite3 or MCAP) or a CSV of time and pose")
    p.add_argument("--scenario", type=Path, required=True, metavar="S")
    p.add_argument("--plan", type=Path, metavar="TRAJ", help="the trajectory file exported and flown")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder of review.md, review.json, figures")
    p.add_argument("--topic", help="the bag's pose topic (default: the one PoseStamped, Odometry, ... topic found)")
    p.add_argument("--child-frame", metavar="FRAME", help="with --topic /tf: the body's frame")
    p.add_argument("--log-frame", default="world", metavar="FRAME",
                   help="the world frame the bag's poses must be in (default %(default)s)")
    p.add_argument("--offset", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="the log's origin in the scenario's frame in m (default 0 0 0)")
    p.add_argument("--yaw", type=float, default=0.0, metavar="DEG",
                   help="the log's x axis in the scenario's frame in deg (default %(default)s)")
    p.add_argument("--time-zero", type=_non_negative, metavar="S",
                   help="time zero in s after the log's first sample (default: the take-off)")
    p.add_argument("--plan-start", type=float, metavar="S",
                   help="the plan's start in s from time zero (default: least squares)")
    p.add_argument("--hold", type=_non_negative, default=2.0, metavar="S",
                   help="seconds after the plan's end still checked (default %(default)s)")
    p.add_argument("--window", type=float, nargs=2, metavar=("FROM", "TO"), help="check these seconds instead")
    p.add_argument("--columns", default="plain", metavar="MAP",
                   help="a CSV's columns: a preset (plain, cflib) and/or key=column pairs (default %(default)s)")
    p.add_argument("--frames", type=Path, metavar="DIR", help="onboard camera frames named by their time")

    from visplan.sweep.example import EXAMPLE

    p = sub.add_parser("sweep", help="many seeded runs over scenarios, planners and parameters, "
                       "on Dask", epilog=EXAMPLE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", type=Path, metavar="SPEC", help="the sweep's JSON or TOML file")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="folder of the table (Parquet); a sweep started again skips what is there")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_whole_number(1), metavar="N",
                       help="a LocalCluster of N single-threaded workers (default: one per core)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask cluster")
    p.add_argument("--runs-per-task", type=_whole_number(1), default=1, metavar="K",
                   help="runs per Dask task: more relieve a large cluster's scheduler "
                        "(default %(default)s)")
    p.add_argument("--yes", action="store_true",
                   help="start a sweep of more than 10,000 runs (docs/sweeps.md)")

    p = sub.add_parser("sweep-report", help="a sweep's tables and figures as markdown")
    p.add_argument("dir", type=Path, metavar="DIR", help="the folder `visplan sweep` wrote")

    sub.add_parser("bench", help="the benchmark report (further arguments go to it)",
                   add_help=False)
    return parser


def _fmt_margin(name: str, value: float) -> str:
    unit = "m/s or rad/s" if name == "input" else "m"
    shown = f"{value:+.3f}"
    # A margin that rounds to zero is "at the bound", not a violation: no sign for it.
    return f"{name} {shown.lstrip('+-') if float(shown) == 0.0 else shown} {unit}"


def _listing(margins: dict[str, float]) -> str:
    """Margins, worst first: ``"occlusion +0.120 m, fov_h +0.010 m"``."""
    worst = sorted(margins.items(), key=lambda kv: -kv[1])
    return ", ".join(_fmt_margin(k, v) for k, v in worst)


def _checkpoints(scn: Scenario) -> Iterator[tuple[str, tuple[float, ...], tuple[str, ...]]]:
    """Each state a run must be able to start or end in, its name and its watched PoIs."""
    segments = scn.segments()
    yield "start", scn.start, segments[0].pois
    if not scn.mission:
        yield "goal", scn.goal, segments[0].pois
        return
    for k, segment in enumerate(segments):
        yield f"mission[{k}].goal", segment.goal, segment.pois
    if scn.goal != segments[-1].goal:
        yield "goal", scn.goal, segments[-1].pois


def _margins(scn: Scenario, y: Sequence[float], pois: Sequence[str]) -> dict[str, float]:
    """The state's finite constraint margins (a PoI-free or obstacle-free one reads -inf)."""
    from visplan.metrics import state_margins

    return {k: v for k, v in state_margins(scn, y, pois).items() if math.isfinite(v)}


def _closest(margins: dict[str, float]) -> str:
    if not margins:
        return "nothing to keep"
    name = max(margins, key=margins.__getitem__)
    return f"closest: {_fmt_margin(name, margins[name])}"


def _watching(pois: Sequence[str]) -> str:
    return f"watching {', '.join(pois)}" if pois else "watching no PoI"


def cmd_check(args: argparse.Namespace) -> int:
    scn = load_scenario(args.scenario)
    all_ok = True
    for name, y, pois in _checkpoints(scn):
        margins = _margins(scn, y, pois)
        bad = {k: v for k, v in margins.items() if v > VIOLATION_TOL}
        if bad:
            all_ok = False
            print(f"{name} ({_watching(pois)}): NOT admissible: {_listing(bad)}")
        else:
            print(f"{name} ({_watching(pois)}): admissible ({_closest(margins)})")
    return 0 if all_ok else 1


def _writable_target(path: Path, option: str) -> None:
    parent = path.expanduser().parent
    try:
        if not parent.is_dir():
            raise BadInput(f"{option} {path}: folder {parent} does not exist")
        if path.expanduser().is_dir():
            raise BadInput(f"{option} {path}: is a folder, expected a file name")
    except OSError as err:  # a name too long, a folder that cannot be searched
        raise BadInput(f"{option} {path}: {err.strerror or err}") from None


def _summary(traj: Any, out: Path | None) -> tuple[str, bool]:
    maxima = {k: v for k, v in traj.metrics.get("max_violation", {}).items() if v is not None}
    violated = {k: v for k, v in maxima.items() if v > VIOLATION_TOL}
    steps = len(traj.t) - 1
    if traj.reached:
        head = f"{traj.planner}: reached the goal in {traj.time_to_goal:.2f} s ({steps} steps)"
    else:
        head = f"{traj.planner}: did not reach the goal in {steps * traj.dt:.2f} s ({steps} steps)"
    body = f"VIOLATED {_listing(violated)}" if violated else f"no violation ({_closest(maxima)})"
    tail = f"; wrote {out}" if out is not None else ""
    return f"{head}; {body}{tail}", traj.reached and not violated


def cmd_run(args: argparse.Namespace) -> int:
    from visplan import simulate
    from visplan.simulate import save_trajectory

    scn = load_scenario(args.scenario)
    if args.out is not None:
        _writable_target(args.out, "--out")
    for name, y, pois in _checkpoints(scn):
        bad = {k: v for k, v in _margins(scn, y, pois).items() if v > VIOLATION_TOL}
        if bad:
            raise BadInput(
                f"{args.scenario}: {name}: not admissible ({_watching(pois)}): {_listing(bad)}"
            )
    try:
        traj = simulate(scn, planner=args.planner)
    except (ScenarioError, PlanningError) as err:
        raise err.with_path(args.scenario) from None
    if args.out is not None:
        save_trajectory(traj, args.out.expanduser())
    line, ok = _summary(traj, args.out)
    print(line)
    return 0 if ok else 1


def _playground() -> Callable[..., int | None]:
    """The server registered under the entry point group ``visplan.serve``: the playground
    installs itself there, so the core never imports it."""
    servers = list(entry_points(group="visplan.serve"))
    if not servers:
        raise BadInput("no playground is installed (pip install visplan with its app)", field="serve")
    return servers[0].load()


def cmd_serve(args: argparse.Namespace) -> int | None:
    if args.scenario is not None:
        load_scenario(args.scenario)  # a bad file is reported here, before any server starts
    workdir = args.workdir.expanduser()
    try:
        (workdir / "scenarios").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise BadInput(f"--workdir {args.workdir}: cannot be used as a folder: {err.strerror or err}") from None
    return _playground()(
        None if args.scenario is None else str(args.scenario),
        host=args.host,
        port=args.port,
        workdir=workdir,
        max_rooms=args.max_rooms,
        max_browsers=args.max_browsers,
        idle_unload_s=args.idle_unload,
        workers=args.workers,
        allow_origins=tuple(args.allow_origin),
        time_limit_s=args.time_limit,
    )


def _folder_target(path: Path, option: str) -> Path:
    out = path.expanduser()
    if out.exists() and not out.is_dir():
        raise BadInput(f"{option} {path}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise BadInput(f"{option} {path}: cannot be used as a folder: {err.strerror or err}") from None
    return out


def cmd_compare(args: argparse.Namespace) -> int | None:
    scn = load_scenario(args.scenario)
    out = _folder_target(args.out, "--out")
    from visplan.compare import compare

    code = compare(scn, out_dir=out, planners=args.planners)
    print(f"compare: wrote {out / 'table.md'}, {out / 'table.json'} and the figures in {out}")
    return code


def cmd_report(args: argparse.Namespace) -> int | None:
    out = _folder_target(args.out, "--out")
    from visplan.report import report

    return report(out_dir=out)


def cmd_film(args: argparse.Namespace) -> int | None:
    if args.out.suffix.lower() not in FILM_SUFFIXES:
        raise BadInput(f"--out {args.out}: expected a file name ending in .mp4 or .gif")
    _writable_target(args.out, "--out")
    from visplan.film import film

    return film(args.trajectory, args.out.expanduser(), progress=sys.stderr)


def _flight_time_checked(path: Path) -> None:
    """Refuse a trajectory file whose run lasts past ``MAX_FLIGHT_S`` before its export or
    flight does work in proportion to that duration."""
    from visplan.scenario import check_flight_time
    from visplan.simulate import load_trajectory

    traj = load_trajectory(path)
    try:
        check_flight_time(traj.dt, len(traj.t) - 1)
    except ScenarioError as err:
        raise err.with_path(path) from None


def cmd_export(args: argparse.Namespace) -> int | None:
    from visplan.export import export

    _flight_time_checked(args.trajectory)
    return export(
        args.trajectory, args.fmt, args.out.expanduser(), force=args.force, rate_hz=args.rate
    )


def cmd_fly(args: argparse.Namespace) -> int | None:
    from visplan.fly import Disturbance, fly_file

    _flight_time_checked(args.trajectory)
    return fly_file(args.trajectory, Disturbance(args.noise, args.gust, seed=args.seed))


def cmd_review(args: argparse.Namespace) -> int:
    from visplan.export import load_flight
    from visplan.review import (
        LogError,
        LogFrame,
        ReviewOptions,
        format_summary,
        load_log,
        parse_column_map,
        review,
        write_review,
    )

    scn = load_scenario(args.scenario)
    plan = None if args.plan is None else load_flight(args.plan)
    if args.plan_start is not None and plan is None:
        raise BadInput("--plan-start: needs --plan")
    out = _folder_target(args.out, "--out")
    try:
        frame = LogFrame(tuple(args.offset), math.radians(args.yaw), args.log_frame, args.time_zero)
        options = ReviewOptions(args.plan_start, args.hold, None if args.window is None else tuple(args.window))
        log = load_log(args.log, args.topic, args.child_frame, args.log_frame, parse_column_map(args.columns),
                       args.frames)
        result = review(log, scn, plan, frame, options)
    except LogError as err:
        raise (err.with_path(args.log) if err.path is None and err.field is None else err) from None
    path = write_review(result, out)
    print(f"{format_summary(result)}; wrote {path}")
    return 0 if result.in_view else 1


def cmd_sweep(args: argparse.Namespace) -> int | None:
    from visplan.sweep.spec import load_spec

    spec = load_spec(args.spec, confirmed=args.yes)
    out = _folder_target(args.out, "--out")
    from visplan.sweep.engine import run_sweep

    outcome = run_sweep(spec, out, workers=args.workers, scheduler=args.scheduler,
                        runs_per_task=args.runs_per_task)
    print(outcome.summary(out))
    return 0


def cmd_sweep_report(args: argparse.Namespace) -> int | None:
    from visplan.sweep.report import write_report

    if not args.dir.is_dir():
        raise BadInput(f"{args.dir}: not a folder")
    try:
        path = write_report(args.dir)
    except FileNotFoundError as err:
        raise BadInput(str(err)) from None
    print(f"sweep-report: wrote {path} and its figures")
    return 0


def cmd_bench(argv: list[str]) -> int | None:
    from visplan.bench import main as bench_main

    return bench_main(argv)


COMMANDS = {
    "serve": cmd_serve,
    "run": cmd_run,
    "check": cmd_check,
    "compare": cmd_compare,
    "report": cmd_report,
    "film": cmd_film,
    "export": cmd_export,
    "fly": cmd_fly,
    "review": cmd_review,
    "sweep": cmd_sweep,
    "sweep-report": cmd_sweep_report,
}


def _one_line(err: VisplanError) -> str:
    return " ".join(err.located().split("\n"))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``visplan`` command; returns the exit code.

    Bad input, every :class:`visplan.errors.VisplanError` (a scenario, a trajectory or a spec
    that cannot be used, a start the planner refuses, a bad option, a file that cannot be
    written), ends as one line on stderr and exit code 2, and so does a command whose optional
    package is not installed; anything else is a bug and keeps its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    # Ids and names may hold any printable character; a terminal or a log that cannot show one
    # (PYTHONIOENCODING=ascii, a C locale) gets an escape instead of a UnicodeEncodeError.
    for stream in (sys.stdout, sys.stderr):
        if isinstance(stream, io.TextIOWrapper):
            stream.reconfigure(errors="backslashreplace")
    # `fly`, `bench` and `report` may fly in crazyflow, which needs scipy's array API mode set
    # before anything imports scipy (visplan.fly.CrazyflieSim).
    os.environ.setdefault("SCIPY_ARRAY_API", "1")
    parser = build_parser()
    try:
        # The benchmark parses its own options; everything after `bench` is handed on.
        if argv[:1] == ["bench"]:
            return cmd_bench(argv[1:]) or 0
        args = parser.parse_args(argv)
        if args.command is None:
            parser.error("choose a command")
        return COMMANDS[args.command](args) or 0
    except VisplanError as err:
        print(f"visplan {argv[0]}: {_one_line(err)}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as err:
        package = (err.name or "").partition(".")[0]
        if package not in OPTIONAL_PACKAGES:
            raise
        print(f"visplan {argv[0]}: needs {package}, which is not installed: "
              f"pip install 'visplan[{OPTIONAL_PACKAGES[package]}]'", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
