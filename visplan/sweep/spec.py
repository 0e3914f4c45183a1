"""Sweep specification files: what to run, read from JSON or TOML and expanded into runs.

A spec names its blocks; each block is the product of its scenarios, its planners and its
parameter grid, and may add a grid of starts for one scenario. Every run gets a stable id, a
digest of what it runs (the scenario's content or its generator and seed, the start, the
planner, the parameters), so the same run reached from two blocks, or from the same spec read
again to resume a sweep, is the same row. The format is documented in ``docs/sweeps.md``::

    {"name": "fov-and-gain", "time_limit_s": 120,
     "blocks": [{"scenarios": [{"random": {"kinds": ["crossing"], "count": 20, "seed": 0}}],
                 "planners": ["cvf", "naive"],
                 "grid": {"camera.half_fov_h": [0.5, 0.7], "planner.gain": [0.5, 1.0]}}]}

Bad input raises :class:`SpecError`, whose one line names the file and the field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import itertools
import json
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from visplan import metrics
from visplan.baselines import CONTROLLERS
from visplan.random_scenarios import KINDS
from visplan.scenario import (
    PlannerParams,
    Scenario,
    ScenarioError,
    load_bundled_scenario,
    load_scenario,
    scenario_to_dict,
    validate_scenario,
)
from visplan.start_grid import grid_pose

DEFAULT_TIME_LIMIT_S = 300.0
"""Wall time after which a run is stopped, unless the spec says otherwise [s]."""

MAX_RUNS = 200_000
"""Most runs a spec may ask for (docs/sweeps.md): counted from the spec before any is built."""
CONFIRM_RUNS = 10_000
"""Most runs a sweep starts without ``--yes`` (``confirmed``): hours of work for a small cluster."""
MAX_START_GRID_CELLS = 10_000
"""Most cells of a start grid (``spacing_m`` 0.08 m over 8 m x 8 m): each is checked for an
admissible start when the spec is read."""

SCENE_PARAMETERS = ("camera.half_fov_h", "camera.half_fov_v", "standoff", "vehicle_radius")
"""Grid keys outside ``planner.*``: the camera's half-angles [rad] and two distances [m]."""


class SpecError(ScenarioError):
    """A spec that cannot be used: ``field`` is the path to the bad entry
    (``blocks[0].grid.planner.gain[1]``), ``path`` the spec file; ``located()`` is the one
    line naming both."""


@dataclass(frozen=True)
class Source:
    """Where a run's scenario comes from: a scenario already loaded, or a seeded generator."""

    kind: str
    """``bundled``, ``file``, ``random`` (one PoI) or ``random_multi`` (several watched
    together)."""
    label: str
    """The scenario's name in the table (``fig11_one_obstacle``, ``random-crossing-7``)."""
    category: str
    """The group it is counted in: the generator's kind (``crossing``, ``2 PoIs``),
    ``bundled``, ``file`` or ``start grid``."""
    scenario: Scenario | None = None
    """The loaded scenario (``bundled``, ``file``); ``None`` for a generator."""
    seed: int | None = None
    generator: tuple[tuple[str, Any], ...] = ()
    """The generator's keyword arguments besides the seed."""

    def key(self) -> str:
        """What identifies the scenario: its content, or its generator, arguments and seed."""
        if self.scenario is not None:
            return json.dumps(scenario_to_dict(self.scenario), sort_keys=True)
        return json.dumps([self.kind, self.seed, self.generator], sort_keys=True)


@dataclass(frozen=True)
class RunSpec:
    """One run: a scenario, possibly started elsewhere, flown by one planner with the grid's
    values set."""

    run_id: str
    source: Source
    planner: str
    params: tuple[tuple[str, float], ...]
    """``(grid key, value)`` pairs, in the order of the spec's grid."""
    time_limit_s: float
    start: tuple[float, float, float, float] | None = None
    """A start replacing the scenario's (a start-grid run)."""
    start_index: int | None = None
    """The start's index in its grid."""


@dataclass(frozen=True)
class StartGrid:
    """Starts on a grid over one scenario's workspace, kept where they are admissible."""

    source: Source
    starts: tuple[tuple[float, float, float, float], ...]
    spacing_m: float


@dataclass(frozen=True)
class SweepSpec:
    """A parsed spec: its runs, deduplicated, in the order the blocks give them."""

    name: str
    time_limit_s: float
    runs: tuple[RunSpec, ...]
    parameters: tuple[str, ...]
    """Every grid key of any block, in first-seen order (a column of the table each)."""
    start_grids: tuple[StartGrid, ...]
    text: str
    """The spec file's text, kept with the results."""


def parameter_keys() -> tuple[str, ...]:
    """The grid keys a spec may set: :data:`SCENE_PARAMETERS` and every scalar
    ``planner.*`` parameter of the scenario format."""
    scalars = tuple(f"planner.{f.name}" for f in dataclasses.fields(PlannerParams)
                    if f.type in (float, "float"))
    return SCENE_PARAMETERS + scalars


def with_parameters(scn: Scenario, params: Sequence[tuple[str, float]]) -> Scenario:
    """``scn`` with each grid key set to its value, validated (``ScenarioError``)."""
    for key, value in params:
        section, _, name = key.partition(".")
        if section == "camera":
            scn = dataclasses.replace(scn, camera=dataclasses.replace(scn.camera, **{name: value}))
        elif section == "planner":
            scn = dataclasses.replace(scn, planner=dataclasses.replace(scn.planner,
                                                                       **{name: value}))
        else:
            scn = dataclasses.replace(scn, **{key: value})
    validate_scenario(scn)
    return scn


def custom_planner(name: str):
    """The factory ``module:function`` names (``factory(scenario, segment) -> controller``);
    ``ImportError`` or ``AttributeError`` when it cannot be found."""
    module, _, attribute = name.partition(":")
    return getattr(importlib.import_module(module), attribute)


def load_spec(path: str | os.PathLike, *, confirmed: bool = True) -> SweepSpec:
    """Read, check and expand the spec file at ``path`` (``.toml``, else JSON); ``confirmed``
    as in :func:`parse_spec`."""
    source = os.fspath(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise SpecError(source, f"cannot read: {reason}") from None
    try:
        if Path(path).suffix.lower() == ".toml":
            raw = tomllib.loads(text)
        else:
            raw = json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        kind = "TOML" if Path(path).suffix.lower() == ".toml" else "JSON"
        raise SpecError(source, f"not valid {kind}: {err}") from None
    try:
        return parse_spec(raw, Path(path).resolve().parent, text, Path(path).stem, confirmed=confirmed)
    except SpecError as err:
        raise SpecError(err.field, err.message, source) from None


def parse_spec(raw: Any, base_dir: Path | None = None, text: str = "",
               default_name: str = "sweep", *, confirmed: bool = True) -> SweepSpec:
    """Check and expand a spec already read into ``raw``; scenario files are found from
    ``base_dir`` (default: the current folder).

    The runs are counted before any is built: a spec of more than :data:`MAX_RUNS` runs is
    refused, and one of more than :data:`CONFIRM_RUNS` unless ``confirmed`` (the command
    line's ``--yes``)."""
    base_dir = Path.cwd() if base_dir is None else base_dir
    top = _mapping(raw, "spec")
    _keys(top, "spec", required=("blocks",), optional=("name", "time_limit_s"))
    name = _string(top.get("name", default_name), "name")
    limit = _positive(top.get("time_limit_s", DEFAULT_TIME_LIMIT_S), "time_limit_s")
    blocks = _list(top["blocks"], "blocks")
    runs: dict[str, RunSpec] = {}
    parameters: dict[str, None] = {}
    grids = []
    sizes = [_block_size(_mapping(block, f"blocks[{b}]"), f"blocks[{b}]", base_dir) for b, block in enumerate(blocks)]
    if sum(sizes) > MAX_RUNS or (sum(sizes) > CONFIRM_RUNS and not confirmed):
        big = max(range(len(sizes)), key=sizes.__getitem__)
        need = (f"at most {MAX_RUNS}" if sum(sizes) > MAX_RUNS else
                f"more than {CONFIRM_RUNS} start only with --yes")
        raise SpecError("blocks" if len(sizes) > 1 else "blocks[0]",
                        f"{sum(sizes)} runs ({f'blocks[{big}]: {sizes[big]}; ' if len(sizes) > 1 else ''}"
                        f"scenarios and starts x parameter combinations x planners); {need} (docs/sweeps.md)")
    for b, block in enumerate(blocks):
        where = f"blocks[{b}]"
        block_runs, keys, grid = _block(_mapping(block, where), where, base_dir, limit)
        parameters.update(dict.fromkeys(keys))
        for run in block_runs:
            runs.setdefault(run.run_id, run)
        if grid is not None:
            grids.append(grid)
    return SweepSpec(name, limit, tuple(runs.values()), tuple(parameters), tuple(grids), text)


def _block_size(block: Mapping[str, Any], where: str, base_dir: Path) -> int:
    """How many runs a block asks for, from its counts alone (nothing loaded or built): its
    scenarios and start-grid cells times its parameter combinations times its planners."""
    _keys(block, where, required=("planners",), optional=("scenarios", "grid", "start_grid"))
    places = 0
    for i, entry in enumerate(_list(block["scenarios"], f"{where}.scenarios") if "scenarios" in block else []):
        places += _source_count(entry, f"{where}.scenarios[{i}]")
    if "start_grid" in block:
        places += _start_grid_cells(_mapping(block["start_grid"], f"{where}.start_grid"), f"{where}.start_grid",
                                    base_dir)[2]
    combos = math.prod(len(values) if isinstance(values, list) else 1
                       for values in _mapping(block.get("grid", {}), f"{where}.grid").values())
    return places * combos * len(_list(block["planners"], f"{where}.planners"))


def _source_count(value: Any, where: str) -> int:
    """The scenarios one entry of ``scenarios`` names (``count`` of each kind of a generator)."""
    entry = _mapping(value, where)
    args = next(iter(entry.values())) if len(entry) == 1 else None
    if not isinstance(args, dict) or next(iter(entry)) not in ("random", "random_multi"):
        return 1
    count = _integer(args.get("count", 1), f"{where}.{next(iter(entry))}.count", lower=1)
    kinds = args.get("kinds", list(KINDS)) if next(iter(entry)) == "random" else [None]
    return count * (len(kinds) if isinstance(kinds, list) else 1)


def _start_grid_cells(args: Mapping[str, Any], where: str, base_dir: Path) -> tuple[Source, float, int]:
    """A start grid's scenario, spacing and cells, refused past :data:`MAX_START_GRID_CELLS`
    before any cell is checked."""
    _keys(args, where, required=("scenario", "spacing_m"))
    sources = _sources(args["scenario"], f"{where}.scenario", base_dir)
    scn = sources[0].scenario
    if scn is None:
        raise SpecError(f"{where}.scenario", "needs a bundled or file scenario")
    spacing = _positive(args["spacing_m"], f"{where}.spacing_m")
    (x0, y0, _), (x1, y1, _) = scn.workspace.min, scn.workspace.max
    cells = math.ceil((x1 - x0) / spacing) * math.ceil((y1 - y0) / spacing)
    if cells > MAX_START_GRID_CELLS:
        raise SpecError(f"{where}.spacing_m", f"a {spacing:g} m grid over the {x1 - x0:g} m x {y1 - y0:g} m "
                        f"workspace has {cells} cells; at most {MAX_START_GRID_CELLS} (docs/sweeps.md)")
    return sources[0], spacing, cells


def _block(block: Mapping[str, Any], where: str, base_dir: Path, limit: float):
    _keys(block, where, required=("planners",), optional=("scenarios", "grid", "start_grid"))
    if "scenarios" not in block and "start_grid" not in block:
        raise SpecError(f"{where}.scenarios", "missing (a block needs scenarios or a start_grid)")
    planners = _planners(block["planners"], f"{where}.planners")
    grid = _grid(block.get("grid", {}), f"{where}.grid")
    entries = _list(block["scenarios"], f"{where}.scenarios") if "scenarios" in block else []
    placed: list[tuple[Source, tuple | None, int | None]] = [
        (source, None, None) for i, entry in enumerate(entries)
        for source in _sources(entry, f"{where}.scenarios[{i}]", base_dir)]
    start_grid = None
    if "start_grid" in block:
        start_grid = _start_grid(block["start_grid"], f"{where}.start_grid", base_dir)
        placed += [(start_grid.source, start, i) for i, start in enumerate(start_grid.starts)]
    keys = tuple(key for key, _ in grid)
    combos = list(itertools.product(*(values for _, values in grid)))
    # The grid sets the camera, the distances and the planner: the obstacles play no part.
    reference = dataclasses.replace(load_bundled_scenario("default"), obstacles=())
    for combo in combos:
        try:
            with_parameters(reference, tuple(zip(keys, combo)))
        except ScenarioError as err:
            raise SpecError(f"{where}.grid", f"{err} (with {_combo_text(keys, combo)})") from None
    runs = []
    source_keys = {id(source): source.key() for source, _, _ in placed}
    for (source, start, index), combo, planner in itertools.product(placed, combos, planners):
        params = tuple(zip(keys, (float(v) for v in combo)))
        identity = json.dumps([source_keys[id(source)], start, planner, params], sort_keys=True)
        run_id = hashlib.sha1(identity.encode()).hexdigest()[:16]
        runs.append(RunSpec(run_id, source, planner, params, limit, start, index))
    return runs, keys, start_grid


def _combo_text(keys: Sequence[str], combo: Sequence[float]) -> str:
    return ", ".join(f"{k} = {v:g}" for k, v in zip(keys, combo))


def _planners(value: Any, where: str) -> tuple[str, ...]:
    names = []
    for i, item in enumerate(_list(value, where)):
        name = _string(item, f"{where}[{i}]")
        if name in CONTROLLERS:
            names.append(name)
            continue
        if ":" not in name:
            raise SpecError(f"{where}[{i}]", f"unknown planner {name!r}; choose from "
                            f"{', '.join(CONTROLLERS)}, or give module:function")
        try:
            factory = custom_planner(name)
        except (ImportError, AttributeError) as err:
            raise SpecError(f"{where}[{i}]", f"cannot load {name!r}: {err}") from None
        if not callable(factory):
            raise SpecError(f"{where}[{i}]", f"{name!r} is not callable")
        names.append(name)
    if len(set(names)) != len(names):
        raise SpecError(where, "names a planner twice")
    return tuple(names)


def _grid(value: Any, where: str) -> tuple[tuple[str, tuple[float, ...]], ...]:
    allowed = parameter_keys()
    grid = []
    for key, values in _mapping(value, where).items():
        if key not in allowed:
            raise SpecError(f"{where}.{key}", f"not a sweepable parameter; choose from "
                            f"{', '.join(allowed)}")
        items = values if isinstance(values, list) else [values]
        if not items:
            raise SpecError(f"{where}.{key}", "empty list")
        numbers = tuple(_number(v, f"{where}.{key}" + (f"[{i}]" if isinstance(values, list)
                                                         else ""))
                        for i, v in enumerate(items))
        if len(set(numbers)) != len(numbers):
            raise SpecError(f"{where}.{key}", "repeats a value")
        grid.append((key, numbers))
    return tuple(grid)


def _sources(value: Any, where: str, base_dir: Path) -> list[Source]:
    entry = _mapping(value, where)
    if len(entry) != 1:
        raise SpecError(where, "needs exactly one of bundled, file, random, random_multi")
    (kind, arg), = entry.items()
    if kind == "bundled":
        name = _string(arg, f"{where}.bundled")
        try:
            scn = load_bundled_scenario(name)
        except ScenarioError as err:
            raise SpecError(f"{where}.bundled", err.message) from None
        return [Source("bundled", name, "bundled", scn)]
    if kind == "file":
        file_name = _string(arg, f"{where}.file")
        path = base_dir / Path(file_name).expanduser()
        try:
            scn = load_scenario(path)
        except ScenarioError as err:
            detail = err.message if err.field == err.path else str(err)
            raise SpecError(f"{where}.file", f"{file_name}: {detail}") from None
        return [Source("file", scn.name, "file", scn)]
    if kind == "random":
        args = _mapping(arg, f"{where}.random")
        _keys(args, f"{where}.random", required=("count",), optional=("kinds", "seed", "obstacles"))
        kinds = args.get("kinds", list(KINDS))
        for i, k in enumerate(_list(kinds, f"{where}.random.kinds")):
            if k not in KINDS:
                raise SpecError(f"{where}.random.kinds[{i}]",
                                f"unknown kind {k!r}; choose from {', '.join(KINDS)}")
        count, seed = _counts(args, f"{where}.random")
        obstacles = _range(args.get("obstacles", [1, 5]), f"{where}.random.obstacles")
        return [Source("random", f"random-{k}-{s}", k, None, s,
                       (("kind", k), ("n_obstacles", obstacles)))
                for k in kinds for s in range(seed, seed + count)]
    if kind == "random_multi":
        args = _mapping(arg, f"{where}.random_multi")
        _keys(args, f"{where}.random_multi", required=("count",),
              optional=("pois", "seed", "obstacles"))
        pois = _integer(args.get("pois", 2), f"{where}.random_multi.pois", lower=2)
        count, seed = _counts(args, f"{where}.random_multi")
        obstacles = _range(args.get("obstacles", [0, 4]), f"{where}.random_multi.obstacles")
        return [Source("random_multi", f"random-{pois}pois-{s}", f"{pois} PoIs", None, s,
                       (("n_obstacles", obstacles), ("n_pois", pois)))
                for s in range(seed, seed + count)]
    raise SpecError(f"{where}.{kind}", "unknown source; choose from bundled, file, random, "
                    "random_multi")


def _start_grid(value: Any, where: str, base_dir: Path) -> StartGrid:
    loaded, spacing, _ = _start_grid_cells(_mapping(value, where), where, base_dir)
    assert loaded.scenario is not None, "a start grid's scenario is loaded"
    source = dataclasses.replace(loaded, category="start grid")
    starts = grid_starts(loaded.scenario, spacing)
    if not starts:
        raise SpecError(where, f"no admissible start on a {spacing:g} m grid")
    return StartGrid(source, starts, spacing)


def grid_starts(scn: Scenario, spacing_m: float
                ) -> tuple[tuple[float, float, float, float], ...]:
    """Starts at the centres of a ``spacing_m`` grid over the workspace, each the pose one
    would pick there (:func:`visplan.start_grid.grid_pose`: the yaw in the middle of the first
    leg's PoIs' joint window, the height in the middle of the band), kept where it breaks no
    exact constraint (:func:`visplan.metrics.violated`); the planners' working sets are left
    to the planners."""
    poi_ids = scn.segments()[0].pois
    (x0, y0, _), (x1, y1, _) = scn.workspace.min, scn.workspace.max
    starts = []
    for y in np.arange(y0 + spacing_m / 2, y1, spacing_m):
        for x in np.arange(x0 + spacing_m / 2, x1, spacing_m):
            pose = grid_pose(scn, (x, y), poi_ids)
            if pose is not None and not metrics.violated(scn, pose, poi_ids):
                starts.append(tuple(round(float(v), 9) for v in pose))
    return tuple(starts)


def _counts(args: Mapping[str, Any], where: str) -> tuple[int, int]:
    return (_integer(args["count"], f"{where}.count", lower=1),
            _integer(args.get("seed", 0), f"{where}.seed", lower=0))


def _range(value: Any, where: str) -> tuple[int, int]:
    items = _list(value, where)
    if len(items) != 2:
        raise SpecError(where, f"expected [least, most], got {len(items)} numbers")
    lo, hi = (_integer(v, f"{where}[{i}]", lower=0) for i, v in enumerate(items))
    if lo > hi:
        raise SpecError(where, f"least {lo} is above most {hi}")
    return lo, hi


def _keys(d: Mapping[str, Any], where: str, required: Sequence[str],
          optional: Sequence[str] = ()) -> None:
    for key in required:
        if key not in d:
            raise SpecError(f"{where}.{key}" if where != "spec" else key, "missing")
    for key in d:
        if key not in required and key not in optional:
            known = ", ".join((*required, *optional))
            raise SpecError(f"{where}.{key}" if where != "spec" else key,
                            f"unknown key (expected {known})")


def _type_name(value: Any) -> str:
    return {bool: "a boolean", str: "a string", list: "a list", dict: "a table"}.get(
        type(value), "a number" if isinstance(value, (int, float)) else type(value).__name__)


def _mapping(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, dict):
        raise SpecError(where, f"expected a table of keys, got {_type_name(value)}")
    return value


def _list(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise SpecError(where, f"expected a list, got {_type_name(value)}")
    if not value:
        raise SpecError(where, "empty list")
    return value


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise SpecError(where, f"expected a non-empty string, got {_type_name(value)}")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SpecError(where, f"expected a number, got {_type_name(value)}")
    if not math.isfinite(value):
        raise SpecError(where, f"must be finite, got {value}")
    return float(value)


def _positive(value: Any, where: str) -> float:
    number = _number(value, where)
    if number <= 0.0:
        raise SpecError(where, f"must be positive, got {value}")
    return number


def _integer(value: Any, where: str, lower: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SpecError(where, f"expected a whole number, got {_type_name(value)}")
    if value < lower:
        raise SpecError(where, f"must be at least {lower}, got {value}")
    return value
