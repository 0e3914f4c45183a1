"""Scenario files: frozen dataclasses, loading with validation, saving.

A scenario is everything a run needs: the workspace box, the camera, the input bounds,
the obstacle prisms, the points of interest (PoIs), start and goal states
``[x, y, z, yaw]`` (m, m, m, rad) and the planner parameters. The file format is the
``visplan-scenario`` version 1 of docs/formats.md; this module is its only reader and writer.

Loading checks that a file is well formed and physically meaningful and names the field
of the first problem it finds (``ScenarioError("obstacles[2].polygon", "not simple")``).
Whether the start or the goal satisfies the visibility constraints is *not* checked
here: such a scenario still loads, so that it can be shown and repaired.

The dataclasses are frozen and built for ``dataclasses.replace``: their ``__post_init__``
turns sequences (lists, numpy arrays) into tuples of floats, so a replaced scenario stays
hashable and compares equal to its loaded twin. ``validate_scenario`` re-checks one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import shapely

from visplan.atomic import write_atomic
from visplan.errors import VisplanError, echo

FORMAT = "visplan-scenario"
VERSION = 1

AI_DECK_RESOLUTION = (324, 324)
"""Width and height of the AI-deck's front camera image [px]."""
AI_DECK_INTRINSICS = (181.9, 182.6, 162.5, 160.8)
"""fx, fy, cx, cy of the AI-deck's front camera [px] (docs/formats.md)."""

APRILTAG_36H11_IDS = 587
"""Number of markers in the AprilTag 36h11 family; valid ``tag_id`` are below it."""

# Limits on the work a scenario may ask for (docs/limits.md). A real scenario stays far inside
# them; they exist so that a mistyped or hostile file is refused at load, naming the field,
# instead of planning for hours or allocating gigabytes.
MAX_FILE_BYTES = 8_000_000
"""Largest scenario file read [bytes] (the bundled ones are under 4 kB)."""
MAX_ID_CHARS = 64
"""Longest obstacle or PoI id [characters]."""
MAX_NAME_CHARS = 200
"""Longest scenario name [characters]."""
MAX_OBSTACLES = 1_000
MAX_POLYGON_VERTICES = 1_000
"""Vertices of one obstacle's outline."""
MAX_TOTAL_VERTICES = 10_000
"""Vertices of all obstacles together."""
MAX_POIS = 16
MAX_MISSION_LEGS = 100
MAX_WORKSPACE_SIDE_M = 100.0
"""Longest horizontal side of the workspace [m] (a large hall or a small yard)."""
MAX_WORKSPACE_HEIGHT_M = 20.0
MIN_DT_S = 1e-4
"""Shortest integration step [s] (10 kHz, ten times the Crazyflie's control loop)."""
MAX_STEPS = 200_000
"""Most integration steps of a run, ``t_max / dt`` (40 min of flight at the default 0.02 s)."""
MAX_FLIGHT_S = 4000.0
"""Longest flight a scenario plans (``t_max``) or a trajectory holds [s]: ``MAX_STEPS`` steps at
the default 0.02 s. What films, exports and flights of a run cost grows with its duration."""
MAX_RESOLUTION_PX = 4096
"""Widest and tallest camera image [px]."""
MIN_HALF_FOV_RAD = 1e-3
"""Narrowest camera half-angle [rad] (0.057 deg, a 30 cm tag seen 300 m away fills it): below,
the focal length in pixels overflows what the renderer and the detector can hold."""


class ScenarioError(VisplanError):
    """A scenario that cannot be used, with the field that is wrong.

    ``field`` is a path into the file (``pois[0].position``, ``planner.dt``) or, for a
    file that cannot be read or parsed, the file name. ``path`` is the file the scenario
    came from, when it came from one. ``str(err)`` is ``"field: message"``.

    Args:
        field: the path into the file of the value at fault, or the file name.
        message: what is wrong with it.
        path: the file, when the scenario came from one.

    Examples:
        >>> import dataclasses, visplan
        >>> from visplan.scenario import load_bundled_scenario, validate_scenario
        >>> scn = dataclasses.replace(load_bundled_scenario("default"), standoff=-1.0)
        >>> try:
        ...     validate_scenario(scn)
        ... except visplan.ScenarioError as err:
        ...     print(repr(err.field), "|", err)
        'standoff' | standoff: must be positive, got -1.0
    """

    field: str

    def __init__(self, field: str, message: str, path: str | None = None) -> None:
        super().__init__(message, field, path)


def _floats(values: Iterable[Any]) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class Workspace:
    """The axis-aligned box the robot flies in (world frame, m)."""

    min: tuple[float, float, float]
    """Lower corner ``(x, y, z)``; ``min[2]`` is the floor [m]."""
    max: tuple[float, float, float]
    """Upper corner ``(x, y, z)``; ``max[2]`` is the ceiling [m]."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "min", _floats(self.min))
        object.__setattr__(self, "max", _floats(self.max))

    def beyond_reach(self, p_world) -> np.ndarray:
        """Which positions ``(..., 3)`` [m] lie more than :data:`MAX_WORKSPACE_SIDE_M` outside
        this box (or are not numbers): no state of a run of this scenario is there."""
        p = np.asarray(p_world, dtype=float)
        lo = np.asarray(self.min) - MAX_WORKSPACE_SIDE_M
        hi = np.asarray(self.max) + MAX_WORKSPACE_SIDE_M
        return ~np.all((p >= lo) & (p <= hi), axis=-1)

    @property
    def min_xy(self) -> tuple[float, float]:
        """Lower corner of the floor plan ``(x, y)`` [m]."""
        return (self.min[0], self.min[1])

    @property
    def max_xy(self) -> tuple[float, float]:
        """Upper corner of the floor plan ``(x, y)`` [m]."""
        return (self.max[0], self.max[1])

    @property
    def floor(self) -> float:
        """Lowest allowed height [m]."""
        return self.min[2]

    @property
    def ceiling(self) -> float:
        """Highest allowed height [m]; also the default obstacle height."""
        return self.max[2]

    def contains(self, p_world: Sequence[float]) -> bool:
        """Whether the point ``(x, y, z)`` [m] lies in the closed box."""
        return all(lo <= v <= hi for lo, v, hi in zip(self.min, p_world, self.max, strict=True))


@dataclass(frozen=True)
class Camera:
    """The forward camera: the planner's half-angles and the image's pinhole model.

    A file gives the half-angles, the intrinsics, or both. With intrinsics only, the
    half-angles are the conservative ones, ``atan(min(cx, W - cx) / fx)`` and likewise
    vertically, so that the planner's FoV lies inside the image. With half-angles only,
    ``intrinsics`` is ``None`` and the image is the centred pinhole of that FoV.
    """

    half_fov_h: float
    """Horizontal half-angle of the FoV the planner keeps the PoIs in [rad]."""
    half_fov_v: float
    """Vertical half-angle [rad]."""
    resolution: tuple[int, int] = AI_DECK_RESOLUTION
    """Image width and height [px]."""
    intrinsics: tuple[float, float, float, float] | None = None
    """``(fx, fy, cx, cy)`` [px] as given, or ``None`` when the half-angles define the image."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "half_fov_h", float(self.half_fov_h))
        object.__setattr__(self, "half_fov_v", float(self.half_fov_v))
        object.__setattr__(self, "resolution", tuple(int(v) for v in self.resolution))
        if self.intrinsics is not None:
            object.__setattr__(self, "intrinsics", _floats(self.intrinsics))

    @classmethod
    def from_intrinsics(
        cls,
        intrinsics: Sequence[float],
        resolution: Sequence[int] = AI_DECK_RESOLUTION,
    ) -> Camera:
        """A camera whose half-angles are the conservative ones of a pinhole model."""
        fx, fy, cx, cy = _floats(intrinsics)
        width, height = (int(v) for v in resolution)
        return cls(
            half_fov_h=math.atan(min(cx, width - cx) / fx),
            half_fov_v=math.atan(min(cy, height - cy) / fy),
            resolution=(width, height),
            intrinsics=(fx, fy, cx, cy),
        )

    @classmethod
    def ai_deck(cls) -> Camera:
        """The default: the AI-deck's front camera, 324 x 324 grey."""
        return cls.from_intrinsics(AI_DECK_INTRINSICS, AI_DECK_RESOLUTION)

    @property
    def width(self) -> int:
        """Image width [px]."""
        return self.resolution[0]

    @property
    def height(self) -> int:
        """Image height [px]."""
        return self.resolution[1]

    @property
    def fx(self) -> float:
        """Horizontal focal length [px]."""
        if self.intrinsics is not None:
            return self.intrinsics[0]
        return 0.5 * self.width / math.tan(self.half_fov_h)

    @property
    def fy(self) -> float:
        """Vertical focal length [px]."""
        if self.intrinsics is not None:
            return self.intrinsics[1]
        return 0.5 * self.height / math.tan(self.half_fov_v)

    @property
    def cx(self) -> float:
        """Principal point, column [px]."""
        if self.intrinsics is not None:
            return self.intrinsics[2]
        return 0.5 * self.width

    @property
    def cy(self) -> float:
        """Principal point, row [px]."""
        if self.intrinsics is not None:
            return self.intrinsics[3]
        return 0.5 * self.height

    @property
    def half_angles_follow_intrinsics(self) -> bool:
        """Whether the half-angles are exactly the conservative ones of ``intrinsics``.

        Then a file needs only the intrinsics; otherwise it states the half-angles too.
        """
        if self.intrinsics is None:
            return False
        derived = Camera.from_intrinsics(self.intrinsics, self.resolution)
        return (derived.half_fov_h, derived.half_fov_v) == (self.half_fov_h, self.half_fov_v)


@dataclass(frozen=True)
class Obstacle:
    """A vertical prism standing on the floor.

    For planning every obstacle blocks sight and motion up to the ceiling; ``height``
    is where the camera view draws its top.
    """

    id: str
    polygon: tuple[tuple[float, float], ...]
    """Floor-plan outline ``((x, y), ...)`` [m], a simple polygon in either orientation."""
    height: float | None = None
    """Top of the prism [m], or ``None`` for the workspace ceiling."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "polygon", tuple(_floats(v) for v in self.polygon))
        if self.height is not None:
            object.__setattr__(self, "height", float(self.height))

    def top(self, workspace: Workspace) -> float:
        """Height of the prism's top [m]: its own, or the ceiling by default."""
        return workspace.ceiling if self.height is None else self.height


@dataclass(frozen=True)
class Poi:
    """A point of interest, drawn as an AprilTag 36h11 marker in the camera view."""

    id: str
    position: tuple[float, float, float]
    """``p_world_poi`` [m], the point that must stay visible."""
    tag_id: int
    """Marker id in the 36h11 family (a file's default: the PoI's index)."""
    tag_size: float = 0.16
    """Side of the marker [m]."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _floats(self.position))
        object.__setattr__(self, "tag_id", int(self.tag_id))
        object.__setattr__(self, "tag_size", float(self.tag_size))


@dataclass(frozen=True)
class MissionSegment:
    """One leg of a mission: fly to ``goal`` keeping the PoIs ``pois`` visible."""

    goal: tuple[float, float, float, float]
    """``[x, y, z, yaw]`` (m, m, m, rad)."""
    pois: tuple[str, ...]
    """Ids of the PoIs watched on this leg."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "goal", _floats(self.goal))
        object.__setattr__(self, "pois", tuple(str(p) for p in self.pois))


def _param(default: Any, *, lower: float | None = 0.0, inclusive: bool = False) -> Any:
    """A planner parameter with its default and the bound every one of its numbers obeys.

    Keeping the bound in the field's metadata lets the reader, the writer and the
    validator work over ``dataclasses.fields`` alone, so a new parameter is one line.
    """
    return field(default=default, metadata={"lower": lower, "inclusive": inclusive})


@dataclass(frozen=True)
class PlannerParams:
    """Parameters of the control vector field (docs/method.md's symbols)."""

    gain: float = _param(1.0)
    """``k``, the gain of the attraction field [1/s]."""
    mu: float = _param(0.05)
    """Where the yaw-window barrier starts to act (fraction of the window)."""
    chi: float = _param(0.025)
    """Where the yaw-window barrier becomes infinite (fraction of the window, < mu)."""
    delta: float = _param(0.1)
    """Distance to a height bound at which the vertical barrier starts to act [m]."""
    eps_z: float = _param(0.02)
    """Distance to a height bound at which the vertical barrier becomes infinite [m]."""
    dt: float = _param(0.02)
    """Integration step [s]."""
    t_max: float = _param(120.0)
    """Longest simulated time before a run counts as not reaching the goal [s]."""
    goal_tolerance: tuple[float, float] = _param((0.05, 0.05))
    """Goal reached within ``(position [m], yaw [rad])``."""
    modulation_range: float = _param(0.5)
    """Distance from a boundary at which the occlusion/stand-off/wall modulation starts [m]."""
    modulation_margin: float = _param(0.02)
    """How far the PoI's own modulation cell keeps beyond the vehicle radius, the stand-off discs
    and the walls, and how far the virtual obstacles are grown [m]."""
    working_margin: float = _param(0.005)
    """How far the working set (the positions the planner starts from, ends at and flies
    through) keeps beyond the vehicle radius, the stand-off discs and the walls [m]."""
    shadow_turn: float = _param(0.0175)
    """Angle by which shadow edges turn outward, for the working set and the cells [rad]
    (about 1 degree: it shaves less than that of bearing seen from the PoI)."""
    restore_rate: float = _param(1.0)
    """``kappa``: rate at which the vertical slide restores the margin to ``eps_z`` [1/s]."""
    tie_break: float = _param(0.05)
    """Least tangential share of the attraction around a stand-off disc (breaks its saddle)."""
    tracking_margin: tuple[float, float] = _param((0.0, 0.0), inclusive=True)
    """``(position [m], angle [rad])`` the planner keeps beyond the exact constraints, so that a
    flight off its plan by that much still keeps them: every obstacle, stand-off disc, wall,
    floor and ceiling that much farther, every line of sight clear from every position within
    that distance, every PoI that angle inside the field of view's edges. Metrics stay exact."""

    def __post_init__(self) -> None:
        for f, hint in _planner_hints().items():
            value = getattr(self, f)
            if _is_tuple_hint(hint):
                object.__setattr__(self, f, _floats(value))
            else:
                object.__setattr__(self, f, float(value))


@functools.cache
def _planner_hints() -> dict[str, Any]:
    hints = typing.get_type_hints(PlannerParams)
    return {f.name: hints[f.name] for f in dataclasses.fields(PlannerParams)}


def _is_tuple_hint(hint: Any) -> bool:
    return typing.get_origin(hint) is tuple


def _tuple_length(hint: Any) -> int | None:
    """Length fixed by ``tuple[float, float]``, or ``None`` for ``tuple[float, ...]``."""
    args = typing.get_args(hint)
    return None if len(args) == 2 and args[1] is Ellipsis else len(args)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A whole scenario file. Build one with keywords; change one with ``replace``.

    Sequences given (lists, arrays) are kept as tuples of floats, so a scenario is hashable and
    equal to its loaded twin. Building one checks nothing: :func:`validate_scenario` does, and
    :func:`load_scenario`, :func:`save_scenario` and :func:`visplan.simulate` call it.

    Args:
        workspace: the box the robot flies in.
        input_bounds: ``wbar`` ``(vx, vy, vz, wyaw)`` [m/s, rad/s].
        standoff: the radius kept from every PoI in the floor plan [m].
        pois: the points that must stay in view.
        start: the state ``[x, y, z, yaw]`` (m, m, m, rad) the run starts from.
        goal: the state it ends at, when there is no ``mission``.
        name: shown in the playground and the reports.
        camera: default, the AI-deck's forward grey camera.
        vehicle_radius: how far the robot's centre keeps from every obstacle [m].
        obstacles: vertical prisms on the floor.
        mission: legs, each to its goal watching its PoIs; default one leg ``start -> goal``.
        planner: the planner's parameters (each with its default).

    Examples:
        >>> import visplan
        >>> from visplan.scenario import Obstacle, Poi, Workspace
        >>> scn = visplan.Scenario(
        ...     workspace=Workspace(min=(-4, -4, 0), max=(4, 4, 2.5)), input_bounds=(0.5, 0.5, 0.2, 0.3),
        ...     standoff=0.3, pois=(Poi("tag0", (3, 0, 1), tag_id=0),),
        ...     obstacles=(Obstacle("box", ((0.5, -0.5), (1.5, -0.5), (1.5, 0.5), (0.5, 0.5))),),
        ...     start=[-3, 2.5, 1, -0.4], goal=[2, 2.5, 1.2, -0.6])
        >>> scn.start, scn.poi_ids
        ((-3.0, 2.5, 1.0, -0.4), ('tag0',))
        >>> scn.segments()[0].pois  # one leg watching every PoI
        ('tag0',)
    """

    workspace: Workspace
    input_bounds: tuple[float, float, float, float]
    """``wbar``: bounds on ``|vx|, |vy|, |vz|`` [m/s] and ``|wyaw|`` [rad/s]."""
    standoff: float
    """Radius of the disc around each PoI (floor plan) the robot keeps out of [m]."""
    pois: tuple[Poi, ...]
    start: tuple[float, float, float, float]
    """``[x, y, z, yaw]`` (m, m, m, rad)."""
    goal: tuple[float, float, float, float]
    """``[x, y, z, yaw]`` (m, m, m, rad); the destination when there is no mission."""
    name: str = "unnamed"
    camera: Camera = field(default_factory=Camera.ai_deck)
    vehicle_radius: float = 0.06
    """How far the robot's centre keeps from every obstacle [m]."""
    obstacles: tuple[Obstacle, ...] = ()
    mission: tuple[MissionSegment, ...] = ()
    """The legs of a mission; empty for one leg ``start -> goal`` watching every PoI."""
    planner: PlannerParams = field(default_factory=PlannerParams)

    def __post_init__(self) -> None:
        object.__setattr__(self, "input_bounds", _floats(self.input_bounds))
        object.__setattr__(self, "standoff", float(self.standoff))
        object.__setattr__(self, "vehicle_radius", float(self.vehicle_radius))
        object.__setattr__(self, "start", _floats(self.start))
        object.__setattr__(self, "goal", _floats(self.goal))
        object.__setattr__(self, "pois", tuple(self.pois))
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        object.__setattr__(self, "mission", tuple(self.mission))

    def segments(self) -> tuple[MissionSegment, ...]:
        """The legs to fly.

        Returns:
            The mission, or one leg to ``goal`` watching every PoI.
        """
        if self.mission:
            return self.mission
        return (MissionSegment(goal=self.goal, pois=self.poi_ids),)

    @property
    def poi_ids(self) -> tuple[str, ...]:
        """Ids of all PoIs, in file order."""
        return tuple(p.id for p in self.pois)

    def poi(self, poi_id: str) -> Poi:
        """The PoI of an id.

        Args:
            poi_id: the PoI's ``id``.

        Returns:
            The PoI.

        Raises:
            ScenarioError: field ``poi_id``, with the known ids, for an id that is not here.
        """
        for p in self.pois:
            if p.id == poi_id:
                return p
        raise _unknown_id("poi_id", poi_id, self.poi_ids)

    def obstacle(self, obstacle_id: str) -> Obstacle:
        """The obstacle of an id.

        Args:
            obstacle_id: the obstacle's ``id``.

        Returns:
            The obstacle.

        Raises:
            ScenarioError: field ``obstacle_id``, with the known ids, for an id that is not here.
        """
        for o in self.obstacles:
            if o.id == obstacle_id:
                return o
        raise _unknown_id("obstacle_id", obstacle_id, tuple(o.id for o in self.obstacles))

    def with_poi(self, poi: Poi) -> Scenario:
        """A copy with one PoI changed or added.

        Args:
            poi: replaces the PoI of its ``id``, or is appended when there is none.

        Returns:
            The new scenario (not validated).
        """
        return dataclasses.replace(self, pois=_replace_by_id(self.pois, poi))

    def with_obstacle(self, obstacle: Obstacle) -> Scenario:
        """A copy with one obstacle changed or added.

        Args:
            obstacle: replaces the obstacle of its ``id``, or is appended when there is none.

        Returns:
            The new scenario (not validated).
        """
        return dataclasses.replace(self, obstacles=_replace_by_id(self.obstacles, obstacle))


def _unknown_id(argument: str, value: Any, known: Sequence[str]) -> ScenarioError:
    shown = ", ".join(echo(k) for k in known[:MAX_POIS]) or "none"
    more = f" and {len(known) - MAX_POIS} more" if len(known) > MAX_POIS else ""
    return ScenarioError(argument, f"no such id {echo(value)}; known: {shown}{more}")


def _replace_by_id(items: tuple[Any, ...], new: Any) -> tuple[Any, ...]:
    if any(item.id == new.id for item in items):
        return tuple(new if item.id == new.id else item for item in items)
    return (*items, new)


# ---------------------------------------------------------------------------- reading


def _json_type(value: Any) -> str:
    if isinstance(value, NonFinite):
        return f"{value.token} (not a JSON number)"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if value is None:
        return "null"
    if isinstance(value, Mapping):
        return "an object"
    if isinstance(value, (list, tuple)):
        return "an array"
    return type(value).__name__


def _mapping(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ScenarioError(where, f"expected an object, got {_json_type(value)}")
    return value


def _check_keys(
    d: Mapping[str, Any], where: str, required: Iterable[str], optional: Iterable[str] = ()
) -> None:
    required = tuple(required)
    allowed = (*required, *optional)
    prefix = f"{where}." if where else ""
    for key in d:
        if key not in allowed:
            raise ScenarioError(
                f"{prefix}{key if len(key) <= MAX_ID_CHARS else echo(key)}",
                f"unknown key (allowed here: {', '.join(allowed)})",
            )
    for key in required:
        if key not in d:
            raise ScenarioError(f"{prefix}{key}", "missing")


def _number(value: Any, where: str) -> float:
    # bool is an int subclass in Python, but `true` is not a number in a scenario.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(where, f"expected a number, got {_json_type(value)}")
    try:
        return float(value)
    except OverflowError:
        raise ScenarioError(where, "not a finite number") from None


def _integer(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(where, f"expected an integer, got {_json_type(value)}")
    return value


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise ScenarioError(where, f"expected a string, got {_json_type(value)}")
    return value


def _array(value: Any, where: str, length: int | None = None) -> Sequence[Any]:
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
        raise ScenarioError(where, f"expected an array, got {_json_type(value)}")
    if length is not None and len(value) != length:
        raise ScenarioError(where, f"expected {length} values, got {len(value)}")
    return value


@typing.overload
def _vector(value: Any, where: str, length: Literal[2]) -> tuple[float, float]: ...


@typing.overload
def _vector(value: Any, where: str, length: Literal[3]) -> tuple[float, float, float]: ...


@typing.overload
def _vector(value: Any, where: str, length: Literal[4]) -> tuple[float, float, float, float]: ...


@typing.overload
def _vector(value: Any, where: str, length: int | None) -> tuple[float, ...]: ...


def _vector(value: Any, where: str, length: int | None) -> tuple[float, ...]:
    return tuple(
        _number(v, f"{where}[{i}]") for i, v in enumerate(_array(value, where, length))
    )


def _read_workspace(value: Any) -> Workspace:
    d = _mapping(value, "workspace")
    _check_keys(d, "workspace", ("min", "max"))
    return Workspace(
        min=_vector(d["min"], "workspace.min", 3), max=_vector(d["max"], "workspace.max", 3)
    )


def _read_camera(value: Any) -> Camera:
    d = _mapping(value, "camera")
    _check_keys(d, "camera", (), ("half_fov_h", "half_fov_v", "resolution", "intrinsics"))
    resolution: tuple[int, int] = AI_DECK_RESOLUTION
    if "resolution" in d:
        raw = _array(d["resolution"], "camera.resolution", 2)
        resolution = (_integer(raw[0], "camera.resolution[0]"), _integer(raw[1], "camera.resolution[1]"))
        _check_resolution(resolution)
    intrinsics: tuple[float, float, float, float] | None = None
    if "intrinsics" in d:
        intrinsics = _vector(d["intrinsics"], "camera.intrinsics", 4)
    given = [k for k in ("half_fov_h", "half_fov_v") if k in d]
    if len(given) == 1:
        other = "half_fov_v" if given == ["half_fov_h"] else "half_fov_h"
        raise ScenarioError(f"camera.{other}", f"missing (camera.{given[0]} is given)")
    if not given:
        if intrinsics is None:
            raise ScenarioError("camera", "give half_fov_h and half_fov_v, or intrinsics")
        _check_intrinsics(intrinsics, resolution)
        return Camera.from_intrinsics(intrinsics, resolution)
    return Camera(
        half_fov_h=_number(d["half_fov_h"], "camera.half_fov_h"),
        half_fov_v=_number(d["half_fov_v"], "camera.half_fov_v"),
        resolution=resolution,
        intrinsics=intrinsics,
    )


def _read_obstacle(value: Any, where: str) -> Obstacle:
    d = _mapping(value, where)
    _check_keys(d, where, ("id", "polygon"), ("height",))
    vertices = _array(d["polygon"], f"{where}.polygon")
    polygon = tuple(_vector(v, f"{where}.polygon[{i}]", 2) for i, v in enumerate(vertices))
    height = _number(d["height"], f"{where}.height") if "height" in d else None
    return Obstacle(id=_string(d["id"], f"{where}.id"), polygon=polygon, height=height)


def _read_poi(value: Any, where: str, index: int) -> Poi:
    d = _mapping(value, where)
    _check_keys(d, where, ("id", "position"), ("tag_id", "tag_size"))
    return Poi(
        id=_string(d["id"], f"{where}.id"),
        position=_vector(d["position"], f"{where}.position", 3),
        tag_id=_integer(d["tag_id"], f"{where}.tag_id") if "tag_id" in d else index,
        tag_size=_number(d["tag_size"], f"{where}.tag_size") if "tag_size" in d else 0.16,
    )


def _read_segment(value: Any, where: str) -> MissionSegment:
    d = _mapping(value, where)
    _check_keys(d, where, ("goal", "pois"))
    pois = _array(d["pois"], f"{where}.pois")
    return MissionSegment(
        goal=_vector(d["goal"], f"{where}.goal", 4),
        pois=tuple(_string(p, f"{where}.pois[{i}]") for i, p in enumerate(pois)),
    )


def _read_planner(value: Any) -> PlannerParams:
    d = _mapping(value, "planner")
    hints = _planner_hints()
    _check_keys(d, "planner", (), hints)
    values: dict[str, Any] = {}
    for name, raw in d.items():
        where = f"planner.{name}"
        if _is_tuple_hint(hints[name]):
            values[name] = _vector(raw, where, _tuple_length(hints[name]))
        else:
            values[name] = _number(raw, where)
    return PlannerParams(**values)


_TOP_REQUIRED = ("format", "version", "workspace", "input_bounds", "standoff", "pois",
                 "start", "goal")
_TOP_OPTIONAL = ("name", "camera", "vehicle_radius", "obstacles", "mission", "planner")


def scenario_from_dict(d: Mapping[str, Any]) -> Scenario:
    """The scenario a parsed JSON object describes; ``ScenarioError`` on the first problem."""
    d = _mapping(d, "scenario")
    if "format" in d and d["format"] != FORMAT:
        raise ScenarioError("format", f"expected {FORMAT!r}, got {echo(d['format'])}")
    if "version" in d and (isinstance(d["version"], bool) or d["version"] != VERSION):
        raise ScenarioError("version", f"unsupported {echo(d['version'])} (this reads {VERSION})")
    _check_keys(d, "", _TOP_REQUIRED, _TOP_OPTIONAL)
    obstacles = _array(d.get("obstacles", []), "obstacles")
    pois = _array(d["pois"], "pois")
    if "mission" in d and not _array(d["mission"], "mission"):
        raise ScenarioError("mission", "empty; leave it out for one leg start -> goal")
    # Counted before anything is built: a file far past the limits is refused at once.
    _check_counts(
        {"obstacles": len(obstacles), "pois": len(pois), "mission": len(d.get("mission", []))},
        (len(o["polygon"]) if isinstance(o, Mapping) and isinstance(o.get("polygon"), list) else 0
         for o in obstacles),
    )
    scn = Scenario(
        name=_string(d.get("name", "unnamed"), "name"),
        workspace=_read_workspace(d["workspace"]),
        camera=_read_camera(d["camera"]) if "camera" in d else Camera.ai_deck(),
        input_bounds=_vector(d["input_bounds"], "input_bounds", 4),
        standoff=_number(d["standoff"], "standoff"),
        vehicle_radius=_number(d.get("vehicle_radius", 0.06), "vehicle_radius"),
        obstacles=tuple(_read_obstacle(o, f"obstacles[{i}]") for i, o in enumerate(obstacles)),
        pois=tuple(_read_poi(p, f"pois[{i}]", i) for i, p in enumerate(pois)),
        start=_vector(d["start"], "start", 4),
        goal=_vector(d["goal"], "goal", 4),
        mission=tuple(
            _read_segment(s, f"mission[{i}]") for i, s in enumerate(d.get("mission", []))
        ),
        planner=_read_planner(d["planner"]) if "planner" in d else PlannerParams(),
    )
    validate_scenario(scn)
    return scn


# ------------------------------------------------------------------------- validation


def _finite(values: Sequence[float], where: str) -> None:
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise ScenarioError(f"{where}[{i}]", f"not a finite number ({v})")


def _finite_scalar(value: float, where: str) -> None:
    if not math.isfinite(value):
        raise ScenarioError(where, f"not a finite number ({value})")


def _positive(values: Sequence[float], where: str) -> None:
    for i, v in enumerate(values):
        if not v > 0.0:
            raise ScenarioError(f"{where}[{i}]", f"must be positive, got {v}")


def id_slug(item_id: str) -> str:
    """The id as a name in the playground's scene tree: every character but ASCII letters,
    digits, ``_`` and ``-`` becomes ``_``. Ids of one kind must differ here too (the loader
    checks), so that two objects never share a scene node."""
    return "".join(c if c.isascii() and (c.isalnum() or c in "_-") else "_" for c in item_id) or "_"


def check_text(value: str, where: str, max_chars: int) -> None:
    """Printable text that any output can carry: no control characters, no lone surrogates
    (which no encoding can write), not longer than ``max_chars``."""
    if not value.isprintable():
        bad = next(c for c in value if not c.isprintable())
        raise ScenarioError(
            where, f"must be printable text, got {ascii(value)[:80]} (character {ascii(bad)})"
        )
    if len(value) > max_chars:
        raise ScenarioError(where, f"longer than {max_chars} characters ({len(value)})")


def _unique_ids(items: Sequence[Obstacle] | Sequence[Poi], where: str) -> None:
    seen: set[str] = set()
    slugs: dict[str, int] = {}
    """Scene name -> index of the item that has it."""
    for i, item in enumerate(items):
        if not item.id:
            raise ScenarioError(f"{where}[{i}].id", "empty")
        check_text(item.id, f"{where}[{i}].id", MAX_ID_CHARS)
        if item.id in seen:
            raise ScenarioError(f"{where}[{i}].id", f"duplicate id {echo(item.id)}")
        slug = id_slug(item.id)
        if slug in slugs:
            other = items[slugs[slug]].id
            raise ScenarioError(
                f"{where}[{i}].id",
                f"{echo(item.id)} and {where}[{slugs[slug]}].id {echo(other)} are both {echo(slug)} as scene "
                "names (only ASCII letters, digits, _ and - tell ids apart there)",
            )
        seen.add(item.id)
        slugs[slug] = i


_MOST_ENTRIES = {"obstacles": MAX_OBSTACLES, "pois": MAX_POIS, "mission": MAX_MISSION_LEGS}


def _check_counts(entries: Mapping[str, int], polygon_vertices: Iterable[int]) -> None:
    """The counts of docs/limits.md: ``entries`` of ``obstacles``, ``pois`` and ``mission``,
    the vertices of each obstacle's outline in turn."""
    for name, count in entries.items():
        if count > _MOST_ENTRIES[name]:
            raise ScenarioError(name, f"{count} entries; at most {_MOST_ENTRIES[name]} (docs/limits.md)")
    total = 0
    for i, count in enumerate(polygon_vertices):
        if count > MAX_POLYGON_VERTICES:
            raise ScenarioError(
                f"obstacles[{i}].polygon",
                f"{count} vertices; at most {MAX_POLYGON_VERTICES} (docs/limits.md)",
            )
        total += count
        if total > MAX_TOTAL_VERTICES:
            raise ScenarioError(
                f"obstacles[{i}].polygon",
                f"{total} vertices in obstacles[0..{i}]; at most {MAX_TOTAL_VERTICES} in all "
                "(docs/limits.md)",
            )


def _check_workspace_size(ws: Workspace) -> None:
    for i, most in ((0, MAX_WORKSPACE_SIDE_M), (1, MAX_WORKSPACE_SIDE_M), (2, MAX_WORKSPACE_HEIGHT_M)):
        if ws.max[i] - ws.min[i] > most:
            raise ScenarioError(
                f"workspace.max[{i}]",
                f"the workspace spans {ws.max[i] - ws.min[i]:g} m along {'xyz'[i]}; at most "
                f"{most:g} m (docs/limits.md)",
            )


def _inside(ws: Workspace, p_world: Sequence[float], where: str) -> None:
    if not ws.contains(p_world[:3]):
        shown = ", ".join(f"{v:g}" for v in p_world[:3])
        raise ScenarioError(where, f"position ({shown}) is outside the workspace")


def _check_intrinsics(intrinsics: Sequence[float], resolution: Sequence[int]) -> None:
    _finite(intrinsics, "camera.intrinsics")
    fx, fy, cx, cy = intrinsics
    width, height = resolution
    for i, (name, v) in enumerate((("fx", fx), ("fy", fy))):
        if not v > 0.0:
            raise ScenarioError(f"camera.intrinsics[{i}]", f"{name} must be positive, got {v}")
    for i, name, v, size in ((2, "cx", cx, width), (3, "cy", cy, height)):
        if not 0.0 < v < size:
            raise ScenarioError(
                f"camera.intrinsics[{i}]", f"{name} must lie inside the image (0, {size}), got {v}"
            )


def _check_resolution(resolution: Sequence[int]) -> None:
    for i, v in enumerate(resolution):
        if not 0 < v <= MAX_RESOLUTION_PX:
            raise ScenarioError(
                f"camera.resolution[{i}]",
                f"must be positive and at most {MAX_RESOLUTION_PX} px, got {v if abs(v) < 10**9 else f'about 10^{len(str(abs(v))) - 1}'}",
            )


def _validate_camera(cam: Camera) -> None:
    _check_resolution(cam.resolution)
    if cam.intrinsics is not None:
        _check_intrinsics(cam.intrinsics, cam.resolution)
    for name in ("half_fov_h", "half_fov_v"):
        v = getattr(cam, name)
        if not MIN_HALF_FOV_RAD <= v < 0.5 * math.pi:
            axis = 0 if name == "half_fov_h" else 1
            field = f"camera.{name}" if cam.intrinsics is None else f"camera.intrinsics[{axis}]"
            given = "" if cam.intrinsics is None else f"{'fy' if axis else 'fx'} gives a half-angle that "
            raise ScenarioError(
                field,
                f"{given}must lie in [{MIN_HALF_FOV_RAD:g}, pi/2) rad, got {v} ({math.degrees(v):g} deg) (docs/limits.md)",
            )


def _validate_obstacle(obs: Obstacle, ws: Workspace, where: str) -> shapely.Polygon:
    for i, vertex in enumerate(obs.polygon):
        if len(vertex) != 2:
            raise ScenarioError(f"{where}.polygon[{i}]", f"expected 2 values, got {len(vertex)}")
        _finite(vertex, f"{where}.polygon[{i}]")
        outside_m = max(ws.min[0] - vertex[0], vertex[0] - ws.max[0], ws.min[1] - vertex[1], vertex[1] - ws.max[1])
        if outside_m > MAX_WORKSPACE_SIDE_M:
            raise ScenarioError(
                f"{where}.polygon[{i}]",
                f"({vertex[0]:g}, {vertex[1]:g}) lies {outside_m:g} m outside the workspace; at most "
                f"{MAX_WORKSPACE_SIDE_M:g} m (docs/limits.md)",
            )
    if len(set(obs.polygon)) < 3:
        raise ScenarioError(f"{where}.polygon", "needs at least 3 distinct vertices")
    if not shapely.LinearRing(obs.polygon).is_simple:
        raise ScenarioError(f"{where}.polygon", "not simple (its edges cross or touch)")
    polygon = shapely.Polygon(obs.polygon)
    if not polygon.is_valid or polygon.area <= 0.0:
        raise ScenarioError(f"{where}.polygon", "not a valid polygon with positive area")
    if obs.height is not None:
        _finite_scalar(obs.height, f"{where}.height")
        if not obs.height > ws.floor:
            raise ScenarioError(
                f"{where}.height", f"must be above the floor ({ws.floor:g} m), got {obs.height}"
            )
    return polygon


def _validate_planner(params: PlannerParams) -> None:
    for f in dataclasses.fields(PlannerParams):
        value = getattr(params, f.name)
        values = value if isinstance(value, tuple) else (value,)
        for i, v in enumerate(values):
            where = f"planner.{f.name}" + (f"[{i}]" if isinstance(value, tuple) else "")
            _finite_scalar(v, where)
            lower = f.metadata.get("lower")
            if lower is None:
                continue
            if f.metadata.get("inclusive") and not v >= lower:
                raise ScenarioError(where, f"must be at least {lower:g}, got {v}")
            if not f.metadata.get("inclusive") and not v > lower:
                raise ScenarioError(where, f"must be above {lower:g}, got {v}")
    if not params.chi < params.mu < 0.5:
        raise ScenarioError(
            "planner.chi", f"need chi < mu < 0.5, got chi {params.chi}, mu {params.mu}"
        )
    if not params.eps_z < params.delta:
        raise ScenarioError(
            "planner.eps_z", f"must be below delta ({params.delta}), got {params.eps_z}"
        )
    if not params.t_max <= MAX_FLIGHT_S:
        raise ScenarioError(
            "planner.t_max", f"at most {MAX_FLIGHT_S:g} s (docs/limits.md), got {params.t_max:g}"
        )
    if not params.dt < params.t_max:
        raise ScenarioError("planner.dt", f"must be below t_max ({params.t_max}), got {params.dt}")
    if not params.dt >= MIN_DT_S:
        raise ScenarioError(
            "planner.dt", f"must be at least {MIN_DT_S:g} s (docs/limits.md), got {params.dt:g}"
        )
    if params.t_max / params.dt > MAX_STEPS:
        raise ScenarioError(
            "planner.t_max",
            f"t_max / dt = {params.t_max:g} / {params.dt:g} = {params.t_max / params.dt:.0f} steps; "
            f"at most {MAX_STEPS} (docs/limits.md)",
        )


def check_flight_time(dt_s: float, steps: int) -> None:
    """A run of ``steps`` steps of ``dt_s`` seconds lasts at most :data:`MAX_FLIGHT_S`: what
    its film, export or flight costs grows with that duration. ``ScenarioError`` naming ``t``."""
    if steps * dt_s > MAX_FLIGHT_S:
        raise ScenarioError(
            "t", f"{steps} steps of dt = {dt_s:g} s last {steps * dt_s:g} s; at most {MAX_FLIGHT_S:g} s (docs/limits.md)"
        )


def validate_scenario(scn: Scenario) -> None:
    """Raise ``ScenarioError`` for the first problem in ``scn`` (one built by ``replace``, say).

    Checks values, not admissibility: a start that cannot see a PoI passes.
    """
    check_text(scn.name, "name", MAX_NAME_CHARS)
    ws = scn.workspace
    _finite(ws.min, "workspace.min")
    _finite(ws.max, "workspace.max")
    for i, (lo, hi) in enumerate(zip(ws.min, ws.max, strict=True)):
        if not lo < hi:
            raise ScenarioError(
                f"workspace.max[{i}]", f"must exceed workspace.min[{i}] ({lo} >= {hi})"
            )
    _check_workspace_size(ws)
    _check_counts(
        {"obstacles": len(scn.obstacles), "pois": len(scn.pois), "mission": len(scn.mission)},
        (len(obs.polygon) for obs in scn.obstacles),
    )
    _validate_camera(scn.camera)
    _finite(scn.input_bounds, "input_bounds")
    _positive(scn.input_bounds, "input_bounds")
    _finite_scalar(scn.standoff, "standoff")
    if not scn.standoff > 0.0:
        raise ScenarioError("standoff", f"must be positive, got {scn.standoff}")
    _finite_scalar(scn.vehicle_radius, "vehicle_radius")
    if not scn.vehicle_radius >= 0.0:
        raise ScenarioError("vehicle_radius", f"must not be negative, got {scn.vehicle_radius}")

    _unique_ids(scn.obstacles, "obstacles")
    polygons = [
        _validate_obstacle(obs, ws, f"obstacles[{i}]") for i, obs in enumerate(scn.obstacles)
    ]

    _unique_ids(scn.pois, "pois")
    for i, poi in enumerate(scn.pois):
        where = f"pois[{i}]"
        _finite(poi.position, f"{where}.position")
        _inside(ws, poi.position, f"{where}.position")
        point = shapely.Point(poi.position[:2])
        for obs, polygon in zip(scn.obstacles, polygons, strict=True):
            # contains() is strict: a tag on an obstacle's wall is fine, one inside is not.
            if polygon.contains(point):
                raise ScenarioError(f"{where}.position", f"inside obstacle {obs.id!r}")
        if not 0 <= poi.tag_id < APRILTAG_36H11_IDS:
            raise ScenarioError(
                f"{where}.tag_id", f"must lie in 0..{APRILTAG_36H11_IDS - 1}, got {poi.tag_id}"
            )
        _finite_scalar(poi.tag_size, f"{where}.tag_size")
        if not poi.tag_size > 0.0:
            raise ScenarioError(f"{where}.tag_size", f"must be positive, got {poi.tag_size}")

    for name in ("start", "goal"):
        _finite(getattr(scn, name), name)
        _inside(ws, getattr(scn, name), name)
    known = set(scn.poi_ids)
    for k, segment in enumerate(scn.mission):
        where = f"mission[{k}]"
        _finite(segment.goal, f"{where}.goal")
        _inside(ws, segment.goal, f"{where}.goal")
        if not segment.pois:
            raise ScenarioError(f"{where}.pois", "empty; a leg of a mission watches at least one PoI")
        for j, poi_id in enumerate(segment.pois):
            if poi_id not in known:
                raise ScenarioError(f"{where}.pois[{j}]", f"unknown PoI {echo(poi_id)}")
            if poi_id in segment.pois[:j]:
                raise ScenarioError(f"{where}.pois[{j}]", f"PoI {echo(poi_id)} named twice")
    _validate_planner(scn.planner)


# ---------------------------------------------------------------------------- writing


def _camera_to_dict(cam: Camera) -> dict[str, Any]:
    d: dict[str, Any] = {}
    if not cam.half_angles_follow_intrinsics:
        d["half_fov_h"] = cam.half_fov_h
        d["half_fov_v"] = cam.half_fov_v
    d["resolution"] = list(cam.resolution)
    if cam.intrinsics is not None:
        d["intrinsics"] = list(cam.intrinsics)
    return d


def _obstacle_to_dict(obs: Obstacle) -> dict[str, Any]:
    d: dict[str, Any] = {"id": obs.id, "polygon": [list(v) for v in obs.polygon]}
    if obs.height is not None:
        d["height"] = obs.height
    return d


def scenario_to_dict(scn: Scenario) -> dict[str, Any]:
    """The JSON object of ``scn``, defaults filled in; ``scenario_from_dict`` inverts it."""
    d: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "name": scn.name,
        "workspace": {"min": list(scn.workspace.min), "max": list(scn.workspace.max)},
        "camera": _camera_to_dict(scn.camera),
        "input_bounds": list(scn.input_bounds),
        "standoff": scn.standoff,
        "vehicle_radius": scn.vehicle_radius,
        "obstacles": [_obstacle_to_dict(o) for o in scn.obstacles],
        "pois": [
            {"id": p.id, "position": list(p.position), "tag_id": p.tag_id, "tag_size": p.tag_size}
            for p in scn.pois
        ],
        "start": list(scn.start),
        "goal": list(scn.goal),
    }
    if scn.mission:
        d["mission"] = [{"goal": list(s.goal), "pois": list(s.pois)} for s in scn.mission]
    d["planner"] = {
        f.name: (list(v) if isinstance(v := getattr(scn.planner, f.name), tuple) else v)
        for f in dataclasses.fields(PlannerParams)
    }
    return d


def _dumps(value: Any, indent: int = 0) -> str:
    """JSON with arrays of plain values on one line, so vertices and states read as rows."""
    pad = "  " * (indent + 1)
    if isinstance(value, Mapping):
        if not value:
            return "{}"
        items = (f"{pad}{json.dumps(k)}: {_dumps(v, indent + 1)}" for k, v in value.items())
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(value, list):
        if all(not isinstance(v, (Mapping, list)) for v in value):
            return "[" + ", ".join(json.dumps(v) for v in value) + "]"
        if all(isinstance(v, list) and not any(isinstance(x, (Mapping, list)) for x in v)
               for v in value):
            return "[" + ", ".join(_dumps(v) for v in value) + "]"
        items = (pad + _dumps(v, indent + 1) for v in value)
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    return json.dumps(value, allow_nan=False)


def dumps_scenario(scn: Scenario) -> str:
    """The text of a scenario file for ``scn`` (validated first)."""
    validate_scenario(scn)
    return _dumps(scenario_to_dict(scn)) + "\n"


def save_scenario(scn: Scenario, path: str | os.PathLike[str]) -> Path:
    """Validate a scenario and write its file atomically.

    A reader (or an autosave interrupted half-way) never sees a truncated scenario
    (:func:`visplan.atomic.write_atomic`): the text goes to a temporary file beside ``path``,
    renamed once whole.

    Args:
        scn: the scenario.
        path: the file to write (``visplan-scenario`` version 1, docs/formats.md).

    Returns:
        The path written.

    Raises:
        ScenarioError: the first problem :func:`validate_scenario` finds (nothing is written).
        visplan.atomic.WriteError: the file cannot be written (the previous one stays whole).

    Examples:
        >>> import pathlib, tempfile, visplan
        >>> from visplan.scenario import load_bundled_scenario
        >>> scn = load_bundled_scenario("fig6_fov45")
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = visplan.save_scenario(scn, pathlib.Path(tmp) / "fov45.json")
        ...     print(path.name, visplan.load_scenario(path) == scn)
        fov45.json True
    """
    return write_atomic(path, dumps_scenario(scn))


class NonFinite:
    """A ``NaN``, ``Infinity`` or ``-Infinity`` token that Python's JSON reader accepts but JSON
    does not: kept as this marker so that the field holding it is named when it is refused."""

    def __init__(self, token: str) -> None:
        self.token = token

    def __repr__(self) -> str:
        return self.token


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for key, value in pairs:
        if key in d:
            raise ValueError(f"duplicate key {echo(key)}")
        d[key] = value
    return d


def parse_json(text: str, source: str) -> Any:
    """The JSON value of ``text`` (a scenario or a trajectory file named ``source``).

    A syntax error, a duplicate key or nesting too deep for the reader raise ``ScenarioError``
    naming ``source`` (with the line and column of a syntax error); ``NaN`` and ``Infinity``
    come back as :class:`NonFinite`, refused by the reader of the field that holds them.
    """
    try:
        return json.loads(text, parse_constant=NonFinite, object_pairs_hook=_reject_duplicates)
    except RecursionError:
        raise ScenarioError(source, "not valid JSON: nested too deeply", source) from None
    except ValueError as err:
        raise ScenarioError(source, f"not valid JSON: {err}", source) from None


def parse_scenario_text(text: str, source: str) -> Scenario:
    """The scenario in the JSON ``text``; errors name ``source`` (a file name)."""
    d = parse_json(text, source)
    try:
        return scenario_from_dict(d)
    except ScenarioError as err:
        raise err.with_path(source) from None


def read_text_file(path: str | os.PathLike[str], max_bytes: int) -> str:
    """The UTF-8 text of a file at most ``max_bytes`` long; ``ScenarioError`` naming the file
    (or the argument ``path``, when it is no file name)."""
    # open() takes an int as a file descriptor (0: stdin) and bytes as a name: only text names.
    source = os.fspath(path) if isinstance(path, (str, os.PathLike)) else None
    if not isinstance(source, str):
        raise ScenarioError("path", f"expected a file name (str or os.PathLike), got {type(path).__name__}")
    shown = source if len(source) <= MAX_NAME_CHARS and source.isprintable() else echo(source)
    try:
        with open(source, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as err:
        raise ScenarioError(shown, f"cannot read: {err.strerror or err}", shown) from None
    except ValueError as err:  # a NUL character in the name
        raise ScenarioError(shown, f"cannot read: {err}", shown) from None
    if len(data) > max_bytes:
        raise ScenarioError(
            source, f"larger than {max_bytes / 1e6:g} MB (docs/limits.md)", source
        )
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(source, "not valid JSON: not UTF-8 text", source) from None


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Read and validate a scenario file.

    Admissibility is not checked: a start or goal that breaks a constraint still loads, so
    that it can be shown and fixed (``visplan check`` says which constraint and by how much).

    Args:
        path: the file (``visplan-scenario`` version 1, docs/formats.md; at most
            :data:`MAX_FILE_BYTES`).

    Returns:
        The scenario, defaults filled in.

    Raises:
        ScenarioError: naming the field at fault (``obstacles[2].polygon``), or the file for
            one that cannot be read or is not JSON; ``err.path`` is the file.

    Examples:
        >>> import pathlib, tempfile, visplan
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = pathlib.Path(tmp) / "bad.json"
        ...     _ = path.write_text('{"format": "visplan-scenario", "version": 1}')
        ...     try:
        ...         visplan.load_scenario(path)
        ...     except visplan.ScenarioError as err:
        ...         print(err, "| in", pathlib.Path(err.path).name)
        workspace: missing | in bad.json
    """
    return parse_scenario_text(read_text_file(path, MAX_FILE_BYTES), os.fspath(path))


def _bundled_dir() -> Traversable:
    return resources.files("visplan_assets").joinpath("scenarios")


def bundled_scenarios() -> tuple[str, ...]:
    """Names of the scenarios shipped with visplan (``default``, ``fig6_fov45``, ...)."""
    return tuple(
        sorted(
            entry.name.removesuffix(".json")
            for entry in _bundled_dir().iterdir()
            if entry.name.endswith(".json")
        )
    )


def load_bundled_scenario(name: str = "default") -> Scenario:
    """A scenario shipped with visplan, by name; ``ScenarioError`` for a name not in
    :func:`bundled_scenarios`.

    The name is looked up in that list, never joined to a path, so a name from a client
    (``"../../home/me/notes"``, an absolute path) cannot reach a file outside the bundle.
    """
    bundled = bundled_scenarios()
    if not isinstance(name, str) or name not in bundled:
        shown = ascii(name)[:80] if isinstance(name, str) else type(name).__name__
        raise ScenarioError("name", f"no bundled scenario {shown}; bundled: {', '.join(bundled)}")
    entry = _bundled_dir().joinpath(f"{name}.json")
    return parse_scenario_text(entry.read_text(encoding="utf-8"), f"{name}.json")
