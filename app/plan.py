"""What the playground shows, computed from the edited scenario by the core (no viser here).

``compute_plan`` turns a scenario document (the JSON shape of docs/formats.md) into a frozen
:class:`Plan`: the CVF trajectory, its constraint margins, the occlusion-free regions and the
virtual obstacles (with ``horizon_s``, a drag preview: the same geometry and only the first
seconds of the flight); ``run_baseline`` adds a baseline's run with the steps where it breaks a
constraint. An edit that cannot be planned raises :class:`InvalidEdit` naming the object it is
about, so the app can put the message next to that object while the last valid plan stays.
``vector_field`` samples the planner on a grid for the field layer.
"""

from __future__ import annotations

import dataclasses
import math
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import shapely

import visplan
from visplan import multi
from visplan.baselines import CONTROLLERS
from visplan.errors import VisplanError
from visplan.fields.cvf import PlanningError, SceneGeometry
from visplan.fields.horizontal import wrap_angle_batch
from visplan.geometry import occlusion_free_region
from visplan.metrics import broken_steps, step_margins, worst_margins
from visplan.scenario import Scenario, ScenarioError, scenario_from_dict

#: The margins a trajectory is judged by, in the order the charts list them.
MARGIN_KEYS = ("fov_h", "fov_v", "front", "occlusion", "collision")



def baseline_names() -> tuple[str, ...]:
    """The core's planners other than the CVF, for the side-by-side overlay."""
    return tuple(name for name in CONTROLLERS if name != "cvf")


@dataclass(frozen=True)
class ObjectRef:
    """An editable object of the scene: ``kind`` in obstacle/poi/start/goal/mission, and its key."""

    kind: str
    key: str = ""


class InvalidEdit(VisplanError):
    """The edited scenario cannot be planned; ``target`` is the object the message is about."""

    def __init__(self, target: ObjectRef | None, message: str):
        super().__init__(message)
        self.target = target


@dataclass(frozen=True)
class BaselineRun:
    """A baseline planner's run: ``violated[k]`` is true where step k breaks a constraint and
    ``worst`` holds each constraint's largest margin, both over every constraint the trajectory
    metrics count (:func:`visplan.metrics.step_margins`, inputs included)."""

    planner: str
    p_world: np.ndarray
    violated: np.ndarray
    reached: bool
    worst: dict[str, float | None]


class DrawingMemo:
    """What the browsers of a room draw from one plan, computed once for all of them: the same
    plan is drawn for every browser of its room, often at the same step (a class watching one
    flight), and the geometry, the field and the camera picture cost far more than sending them.

    Holds the ``capacity`` latest values; a plan sent between processes arrives without them.
    """

    def __init__(self, capacity: int = 64) -> None:
        self.capacity = capacity
        self._values: OrderedDict[Hashable, Any] = OrderedDict()
        self._lock = threading.Lock()

    def __reduce__(self) -> tuple[Any, ...]:
        return DrawingMemo, (self.capacity,)

    def __contains__(self, key: Hashable) -> bool:
        with self._lock:
            return key in self._values

    def get(self, key: Hashable, compute: Callable[[], Any]) -> Any:
        """``compute()``, or what it gave the last time ``key`` was asked for."""
        with self._lock:
            if key in self._values:
                self._values.move_to_end(key)
                return self._values[key]
        # Computed outside the lock: two browsers asking at once may both compute (the same
        # value), but neither waits on the other's drawing.
        value = compute()
        with self._lock:
            self._values[key] = value
            while len(self._values) > self.capacity:
                self._values.popitem(last=False)
        return value


@dataclass(frozen=True)
class Plan:
    """Everything drawn from one valid scenario. Arrays are per step of the CVF run.

    ``t_s`` (N,), ``state`` (N, 4) ``[x, y, z, yaw]``, ``input`` (N, 4), ``margins`` name ->
    (N,) signed metres (positive = violated), ``active`` the watched PoI ids per step,
    ``regions`` the exact occlusion-free polygon of each PoI; per mission segment,
    ``region_watched`` the intersection of its watched PoIs' regions and ``virtual`` their
    virtual obstacles (empty for one PoI),
    ``planners`` the CVF of each segment (for the field layer). ``final``: the flight was
    simulated to its end (a preview stops at its horizon); ``plan_ms`` the whole computation, of
    which ``simulate_ms`` the core's simulation. ``drawing`` keeps what its browsers draw of it.
    """

    scenario: Scenario
    version: int
    t_s: np.ndarray
    state: np.ndarray
    input: np.ndarray
    margins: dict[str, np.ndarray]
    active: tuple[tuple[str, ...], ...]
    reached: bool
    time_to_goal_s: float | None
    regions: tuple[tuple[str, shapely.Polygon], ...]
    region_watched: tuple[shapely.Polygon, ...]
    virtual: tuple[VirtualLayer, ...]
    baseline: BaselineRun | None
    planners: tuple[visplan.Planner, ...]
    plan_ms: float
    simulate_ms: float = 0.0
    cpu_ms: float = 0.0
    final: bool = True
    drawing: DrawingMemo = dataclasses.field(default_factory=DrawingMemo, init=False, compare=False, repr=False)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1]) if len(self.t_s) else 0.0

    def step_at(self, t_s: float) -> int:
        """Index of the last step at or before ``t_s`` (clamped to the run)."""
        k = int(np.searchsorted(self.t_s, t_s, side="right")) - 1
        return min(max(k, 0), len(self.t_s) - 1)

    def segment_at(self, k: int) -> int:
        """Index of the mission segment whose PoI set is watched at step ``k``."""
        watched = set(self.active[k])
        for index, segment in enumerate(self.scenario.segments()):
            if set(segment.pois) == watched:
                return index
        return 0


_INDEXED_FIELD = re.compile(r"^(obstacles|pois|mission)\[(\d+)\]")


def target_of_field(doc: dict, field: str) -> ObjectRef | None:
    """The object a scenario field path such as ``obstacles[2].polygon`` belongs to."""
    match = _INDEXED_FIELD.match(field)
    if match:
        group, index = match.group(1), int(match.group(2))
        if group == "mission":
            return ObjectRef("mission", str(index))
        items = (doc.get(group) if isinstance(doc, dict) else None) or []
        if isinstance(items, list) and index < len(items) and isinstance(items[index], dict) and "id" in items[index]:
            return ObjectRef("obstacle" if group == "obstacles" else "poi", str(items[index]["id"]))
        return None
    head = field.split(".", 1)[0].split("[", 1)[0]
    if head in ("start", "goal"):
        return ObjectRef(head)
    return None


_GROUP_TITLES = {"obstacles": "obstacle", "pois": "PoI"}


def named_field(doc: dict, field: str | None) -> str | None:
    """A field path as a browser shows it, objects by their ids: ``pois[0].position[2]`` ->
    ``PoI 'tag0' position[2]``, ``mission[1].goal`` -> ``mission leg 2 goal``; other paths as
    they are."""
    if not field:
        return field
    match = _INDEXED_FIELD.match(field)
    if match is None:
        return field
    group, index = match.group(1), int(match.group(2))
    rest = field[match.end() :].lstrip(".")
    if group == "mission":
        name = f"mission leg {index + 1}"
    else:
        target = target_of_field(doc, field)
        name = f"{_GROUP_TITLES[group]} {target.key!r}" if target is not None else f"{group}[{index}]"
    return f"{name} {rest}" if rest else name


def invalid_edit(doc: dict, error: VisplanError) -> InvalidEdit:
    """The edit error of a core error: on the object its field belongs to, named by id."""
    field = getattr(error, "field", None)
    message = error.message if field is None else f"{named_field(doc, field)}: {error.message}"
    return InvalidEdit(target_of_field(doc, field or ""), message)


def parse_document(doc: dict) -> Scenario:
    """The scenario of a document, or :class:`InvalidEdit` naming the field's object."""
    try:
        return scenario_from_dict(doc)
    except ScenarioError as error:
        raise invalid_edit(doc, error) from error


def run_baseline(scn: Scenario, planner: str) -> BaselineRun:
    """Simulate a baseline planner and mark the steps where it breaks a constraint."""
    traj = visplan.simulate(scn, planner=planner)
    states = np.asarray(traj.state, dtype=float)
    margins = step_margins(scn, states, traj.input, traj.active_pois, traj.margins or None)
    return BaselineRun(planner, states[:, :3].copy(), broken_steps(margins), bool(traj.reached), worst_margins(margins))


#: Grid (m) the joint virtual obstacles are contoured on for drawing: 5 cm builds in about
#: 50 ms for three PoIs where the core's 1 cm default takes a second.
VIRTUAL_GRID_M = 0.05


@dataclass(frozen=True)
class VirtualLayer:
    """The virtual obstacles of one set of PoIs, split as ``visplan.multi`` builds them; ``key``
    is what they depend on (PoIs, FoV, workspace), so a drag of an obstacle reuses them."""

    key: tuple
    horizontal: shapely.Geometry
    vertical: shapely.Geometry
    joint: shapely.Geometry

    @classmethod
    def of(cls, scn: Scenario, poi_ids, previous: tuple[VirtualLayer, ...]) -> VirtualLayer:
        pois = tuple(tuple(scn.poi(poi_id).position) for poi_id in poi_ids)
        key = (pois, scn.camera.half_fov_h, scn.camera.half_fov_v, scn.workspace.min, scn.workspace.max)
        for layer in previous:
            if layer.key == key:
                return layer
        if len(pois) < 2:
            empty = shapely.Polygon()
            return cls(key, empty, empty, empty)
        vo = multi.virtual_obstacles(
            pois, scn.camera.half_fov_h, scn.camera.half_fov_v, scn.workspace, grid_m=VIRTUAL_GRID_M
        )
        return cls(key, vo.horizontal, vo.vertical, vo.joint)


class Reusable(Protocol):
    """What :func:`compute_plan` reuses of the last plan: a :class:`Plan`, or just these parts of
    it (all a planner process is sent, :mod:`visplan_app.processes`)."""

    @property
    def virtual(self) -> tuple[VirtualLayer, ...]: ...


def compute_plan(doc: dict, version: int, previous: Reusable | None = None, horizon_s: float | None = None) -> Plan:
    """Plan the whole mission of ``doc``; raises :class:`InvalidEdit` for an unplannable edit.

    ``previous``: the last plan (:class:`Reusable`), whose parts that the edit cannot have
    changed are reused.
    ``horizon_s``: simulate only the first seconds of the flight (a preview while dragging);
    the core's ``simulate`` stops at the scenario's ``t_max``, so the preview runs a copy of the
    scenario with ``t_max`` cut to the horizon.
    """
    t0 = time.perf_counter()
    cpu0 = time.thread_time()
    scn = parse_document(doc)
    segments = scn.segments()
    scene = SceneGeometry(scn)
    planners = []
    for index, segment in enumerate(segments):
        # Only the last segment's goal is the scenario's ``goal``; the others are waypoints.
        last = index == len(segments) - 1
        target = ObjectRef("goal") if last or not scn.mission else ObjectRef("mission", str(index))
        name = "goal" if target.kind == "goal" else f"mission[{index}].goal"
        try:
            planner = scene.planner(segment.goal, segment.pois)
            planner.check_goal(name)
        except PlanningError as error:
            raise InvalidEdit(target, f"{named_field(doc, error.field)}: {error.message}") from error
        planners.append(planner)
    flown = scn
    if horizon_s is not None and horizon_s < scn.planner.t_max:
        flown = dataclasses.replace(scn, planner=dataclasses.replace(scn.planner, t_max=float(horizon_s)))
    t_sim = time.perf_counter()
    try:
        traj = visplan.simulate(flown, planner="cvf", scene=scene)
    except PlanningError as error:
        raise invalid_edit(doc, error) from error
    simulate_ms = 1e3 * (time.perf_counter() - t_sim)
    states = np.asarray(traj.state, dtype=float)
    margins = traj.margins
    known = {poi_id: region for planner in planners for poi_id, region in planner.regions.items()}
    regions = tuple(
        (
            poi.id,
            known[poi.id]
            if poi.id in known
            else occlusion_free_region(np.asarray(poi.position[:2]), scn.obstacles, scn.workspace),
        )
        for poi in scn.pois
    )
    region_watched = tuple(planner.region for planner in planners)
    reusable = previous.virtual if previous is not None else ()
    virtual = tuple(VirtualLayer.of(scn, segment.pois, reusable) for segment in segments)
    return Plan(
        scenario=scn,
        version=version,
        t_s=np.asarray(traj.t, dtype=float),
        state=states,
        input=np.asarray(traj.input, dtype=float),
        margins=margins,
        active=tuple(tuple(ids) for ids in traj.active_pois),
        reached=bool(traj.reached),
        time_to_goal_s=None if traj.time_to_goal is None else float(traj.time_to_goal),
        regions=regions,
        region_watched=region_watched,
        virtual=virtual,
        baseline=None,
        planners=tuple(planners),
        plan_ms=1e3 * (time.perf_counter() - t0),
        simulate_ms=simulate_ms,
        cpu_ms=1e3 * (time.thread_time() - cpu0),
        final=flown is scn or bool(traj.reached),
    )


@dataclass(frozen=True)
class Field:
    """The field layer: arrows (N, 2, 3) with colours (N, 3) uint8, grey marks (M, 3)."""

    arrows: np.ndarray
    colors: np.ndarray
    blocked: np.ndarray


#: The field's arrows at the yaw-rate bound counter-clockwise, still, and clockwise.
YAW_CCW_RGB = (210, 40, 40)
YAW_STILL_RGB = (235, 235, 235)
YAW_CW_RGB = (40, 80, 210)


def yaw_rate_colors(w_yaw: np.ndarray, bound: float) -> np.ndarray:
    """Diverging colours (N, 3) uint8: blue turning clockwise, white still, red counter-clockwise."""
    s = np.clip(np.asarray(w_yaw, dtype=float) / max(bound, 1e-12), -1.0, 1.0)[:, None]
    white, red, blue = (np.array(rgb, dtype=float) for rgb in (YAW_STILL_RGB, YAW_CCW_RGB, YAW_CW_RGB))
    rgb = np.where(s >= 0.0, white + s * (red - white), white - s * (blue - white))
    return rgb.astype(np.uint8)


def grid_points(scn: Scenario, spacing_m: float) -> np.ndarray:
    """Cell centres (N, 2) of a square grid over the workspace floor."""
    (x0, y0, _), (x1, y1, _) = scn.workspace.min, scn.workspace.max
    xs = np.arange(x0 + 0.5 * spacing_m, x1, spacing_m)
    ys = np.arange(y0 + 0.5 * spacing_m, y1, spacing_m)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    return np.column_stack([gx.ravel(), gy.ravel()])


def vector_field(plan: Plan, y_drone: np.ndarray, segment: int, spacing_m: float = 0.4) -> Field:
    """Planar CVF velocity on a grid at the drone's height, each yaw at the drone's ``xi``.

    A grid point gets a grey mark instead of an arrow where no yaw sees every watched PoI,
    where no height does for that yaw, or where an obstacle hides a watched PoI; points inside
    an obstacle or a stand-off disc get nothing.
    """
    scn = plan.scenario
    seg = scn.segments()[segment]
    planner = plan.planners[segment]
    p_pois = np.array([scn.poi(poi_id).position for poi_id in seg.pois], dtype=float).reshape(-1, 3)
    xy = grid_points(scn, spacing_m)
    grown = shapely.union_all([shapely.Polygon(o.polygon).buffer(scn.vehicle_radius) for o in scn.obstacles])
    standoff = shapely.union_all([shapely.Point(p[:2]).buffer(scn.standoff) for p in p_pois])
    blocked_geometry = shapely.union(grown, standoff) if scn.obstacles else standoff
    free = ~shapely.contains_xy(blocked_geometry, xy[:, 0], xy[:, 1])
    xy = xy[free]
    seen = shapely.contains_xy(planner.region, xy[:, 0], xy[:, 1])
    xi = planner.xi(np.asarray(y_drone, dtype=float))
    xi = 0.5 if not math.isfinite(xi) else min(max(xi, 0.0), 1.0)
    # The window depends on position only; unwrapping it around yaw 0 is as good as any.
    planar = np.column_stack([xy, np.zeros((len(xy), 2))])
    f_lo, f_hi, _, _ = planner.window_batch(planar)
    planar[:, 3] = wrap_angle_batch(f_lo + xi * (f_hi - f_lo))
    z_lo, z_hi, _, _ = planner.height_band_batch(planar)
    ok = seen & (f_hi > f_lo) & (z_hi > z_lo)
    # Where the drone's height lies outside a point's band, sample at the nearest admissible
    # height: the field is defined only inside the band, and the arrow is still drawn level.
    planar[:, 2] = np.clip(float(y_drone[2]), z_lo, np.maximum(z_lo, z_hi))
    Y = planar[ok]
    W = np.asarray(planner.velocity_batch(Y), dtype=float) if len(Y) else np.zeros((0, 4))
    finite = np.all(np.isfinite(W), axis=1)
    Y, W = Y[finite], W[finite]
    v_max = max(scn.input_bounds[0], scn.input_bounds[1])
    length = 0.8 * spacing_m / max(v_max, 1e-12)
    z_draw = float(y_drone[2])
    start = np.column_stack([Y[:, :2], np.full(len(Y), z_draw)])
    end = start + np.column_stack([W[:, :2] * length, np.zeros(len(W))])
    blocked = np.column_stack([xy[~ok], np.full(int(np.sum(~ok)), z_draw)])
    return Field(np.stack([start, end], axis=1), yaw_rate_colors(W[:, 3], scn.input_bounds[3]), blocked)
