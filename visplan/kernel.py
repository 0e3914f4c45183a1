"""The field's step in C (csrc/): choosing it, packing a planner for it, and flying with it.

The C kernel computes what :class:`visplan.fields.cvf.Planner` and
:class:`visplan.fields.cvf.CvfController` compute at each step — the field, its input bound and
its guard — and what :class:`visplan.mission.MissionController` decides at each step (the next
leg's cell, a segment's goal, a switch waiting for a pose that sees both sets). What needs the
geometry's builders (legs, paths, switch poses) stays in Python: a flight is handed to C once
and comes back only where one of those decisions is due.

The Python field is the reference and stays selectable: ``VISPLAN_KERNEL=python`` in the
environment, or ``kernel="python"`` where a function takes it. Without the built extension
(``pip install .`` compiles it), the field runs in Python and says so once, in a warning.

A planner is packed into one *blob* (:func:`planner_blob`): a header, a pool of int32 and a
pool of reals (float64 here, float32 for the vehicle), every array the step reads, with the
buckets of each nearest-boundary grid filled for all cells at once. docs/kernel.md describes it.
"""

from __future__ import annotations

import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from visplan.errors import VisplanError
from visplan.geometry import BoundaryFeatures, RadialFunction, _polygons_of

if TYPE_CHECKING:
    from visplan.fields.cvf import Planner
    from visplan.mission import MissionController

KERNEL_ENV = "VISPLAN_KERNEL"
"""The environment variable that picks the field's implementation: ``c`` (the default) or ``python``."""

KERNELS = ("c", "python")

MAGIC = 0x314B5056
VERSION = 2
N_PARAMS = 32
MAX_POIS = 16

BATCH_THREADS = 2
"""Threads :func:`velocity_batch` splits a large batch over (the kernel releases the interpreter lock)."""

_BATCH_SPLIT_STATES = 20_000
"""Smaller batches run on the calling thread: a thread's start costs more than their work."""


class KernelUnavailable(UserWarning):
    """The C kernel could not be used: the field runs in Python."""


def source_checkout() -> Path:
    """Where a checkout keeps the kernel's C source, beside the package (absent when installed)."""
    return Path(__file__).resolve().parent.parent / "csrc"


def _extension() -> tuple[Any, str | None]:
    """The compiled extension, or ``None`` and why not."""
    try:
        import _visplan_kernel  # ty: ignore[unresolved-import]
    except ImportError as err:
        return None, f"the C kernel is not built ({err}); pip install . builds it"
    source = source_checkout()
    if (source / "visplan_kernel.c").is_file():
        import hashlib

        digest = hashlib.sha256()
        for name in ("visplan_kernel.c", "visplan_kernel.h"):
            digest.update((source / name).read_bytes())
        built = _visplan_kernel.ffi.string(_visplan_kernel.lib.VP_SOURCE_SHA256).decode()
        if built != digest.hexdigest():
            return None, f"the built C kernel is older than {source} (pip install . rebuilds it)"
    if _visplan_kernel.lib.VP_VERSION != VERSION:
        return None, f"the built C kernel has blob version {_visplan_kernel.lib.VP_VERSION}, not {VERSION}"
    return _visplan_kernel, None


def selected(kernel: str | None = None) -> str:
    """The implementation asked for: ``kernel`` when given, else ``$VISPLAN_KERNEL``, else ``c``."""
    value = kernel if kernel is not None else os.environ.get(KERNEL_ENV, "c")
    if value not in KERNELS:
        field = "kernel" if kernel is not None else KERNEL_ENV
        raise VisplanError(f"expected one of {', '.join(KERNELS)}, got {value!r:.40}", field)
    return value


def extension(kernel: str | None = None) -> Any | None:
    """The extension module when the C kernel is selected and usable; else ``None`` (with a
    :class:`KernelUnavailable` warning when C was selected but cannot run)."""
    if selected(kernel) != "c":
        return None
    module, why = _extension()
    if module is None:
        # Said once per process, on one line: a warning at no source line prints none under it.
        warnings.warn_explicit(f"{why}: the field runs in Python", KernelUnavailable, "visplan", 0,
                               module=__name__, registry=globals().setdefault("__warningregistry__", {}))
    return module


# ---------------------------------------------------------------------------- packing


class _Pools:
    """The two pools of a blob as they are filled: int32 records and arrays, and reals."""

    HEADER = 6

    def __init__(self) -> None:
        self.ints: list[np.ndarray] = [np.zeros(self.HEADER, dtype=np.int32)]
        self.n_ints = self.HEADER
        self.reals: list[np.ndarray] = []
        self.n_reals = 0
        self.records: dict[int, int] = {}

    def add_ints(self, values) -> int:
        arr = np.ascontiguousarray(values, dtype=np.int32).ravel()
        offset = self.n_ints
        self.ints.append(arr)
        self.n_ints += len(arr)
        return offset

    def add_indices(self, values, narrow: bool) -> int:
        """Non-negative indices as int32, or as uint16 packed two to an int32 (``narrow``)."""
        if not narrow:
            return self.add_ints(values)
        packed = np.ascontiguousarray(values, dtype=np.uint16).ravel()
        padded = np.zeros(2 * ((len(packed) + 1) // 2), dtype=np.uint16)
        padded[: len(packed)] = packed
        return self.add_ints(padded.view(np.int32))

    def add_reals(self, values) -> int:
        arr = np.ascontiguousarray(values, dtype=np.float64).ravel()
        offset = self.n_reals
        self.reals.append(arr)
        self.n_reals += len(arr)
        return offset

    def blob(self, record: int, real_dtype) -> np.ndarray:
        """The blob as an 8-byte aligned array (uint64 storage, read as bytes)."""
        ints = np.concatenate(self.ints)
        ints[: self.HEADER] = (MAGIC, VERSION, np.dtype(real_dtype).itemsize, len(ints), self.n_reals, record)
        reals = np.concatenate(self.reals).astype(real_dtype) if self.reals else np.zeros(0, dtype=real_dtype)
        head = ints.tobytes()
        head += b"\0" * (-len(head) % 8)
        raw = head + reals.tobytes()
        storage = np.zeros((len(raw) + 7) // 8, dtype=np.uint64)
        storage.view(np.uint8)[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
        return storage.view(np.uint8)[: len(raw)]


@dataclass(frozen=True)
class _Buckets:
    start: np.ndarray
    items: np.ndarray


def _buckets(lib: Any, ffi: Any, features: BoundaryFeatures) -> _Buckets:
    """Every cell's candidate list of a nearest-boundary grid, filled in C."""
    ox, oy, cell_m, ni, nj = features.grid
    seg = np.ascontiguousarray(features.segments, dtype=np.float64).reshape(-1, 10)
    n_cells = ni * nj
    start = np.zeros(n_cells + 1, dtype=np.int32)
    cell_min = np.empty(n_cells, dtype=np.float64)
    cursor = np.empty(n_cells, dtype=np.int32)
    args = (ffi.from_buffer("double[]", seg), len(seg), ox, oy, cell_m, ni, nj, features.range_m,
            ffi.from_buffer("int32_t[]", start))
    scratch = (ffi.from_buffer("double[]", cell_min), ffi.from_buffer("int32_t[]", cursor))
    total = lib.vp_fill_buckets(*args, ffi.NULL, *scratch)
    items = np.zeros(max(int(total), 1), dtype=np.int32)
    lib.vp_fill_buckets(*args, ffi.from_buffer("int32_t[]", items), *scratch)
    return _Buckets(start, items[: int(total)])


class PackCache:
    """Bucket lists of the nearest-boundary grids a scene's planners share (its obstacles, its
    PoIs' shadows), filled once: held by :class:`visplan.fields.cvf.SceneGeometry`."""

    def __init__(self) -> None:
        self._buckets: dict[int, tuple[BoundaryFeatures, _Buckets]] = {}

    def __getstate__(self) -> dict:
        # Keyed by the ids of this process's objects: a copy starts empty.
        return {"_buckets": {}}

    def buckets(self, lib: Any, ffi: Any, features: BoundaryFeatures) -> _Buckets:
        key = id(features)
        if key not in self._buckets:
            # The features object is kept with its lists, so that its id is never reused.
            self._buckets[key] = (features, _buckets(lib, ffi, features))
        return self._buckets[key][1]


def _pack_features(pools: _Pools, module: Any, cache: PackCache, features: BoundaryFeatures) -> int:
    key = id(features)
    if key in pools.records:
        return pools.records[key]
    buckets = cache.buckets(module.lib, module.ffi, features)
    ox, oy, cell_m, ni, nj = features.grid
    # 16-bit indices where every one fits: they are most of a vehicle's blob.
    narrow = max(len(buckets.items), len(features.segments)) <= np.iinfo(np.uint16).max
    record = pools.add_ints([
        len(features.segments), pools.add_reals(features.segments), ni, nj, pools.add_indices(buckets.start, narrow),
        pools.add_indices(buckets.items, narrow), len(buckets.items), pools.add_reals([ox, oy, cell_m, features.range_m]),
        2 if narrow else 4,
    ])
    pools.records[key] = record
    return record


def _pack_radial(pools: _Pools, radial: RadialFunction) -> int:
    rows, segments, star = radial.table
    return pools.add_ints([len(rows), pools.add_reals(rows), len(segments), pools.add_reals(segments), int(star)])


def _params(planner: Planner) -> list[float]:
    params = planner.params
    values = [
        *planner.goal, planner.half_fov_h, planner.tan_h, planner.tan_v, *planner.bounds, *planner.ws_min,
        *planner.ws_max, planner.standoff_m, planner.vehicle_radius_m, planner.range_m, planner.disc_radius_m,
        float(params.gain), float(params.delta), float(params.eps_z), float(params.restore_rate),
        float(params.tie_break), planner.mu, planner.chi, planner.xi_goal, planner.tracking_m, *planner.reference_xy,
    ]
    assert len(values) == N_PARAMS, "the kernel's parameter list (csrc/visplan_kernel.c, P_*)"
    return values


def planner_blob(planner: Planner, module: Any, real_dtype: Any = np.float64) -> np.ndarray:
    """The planner packed for the kernel: everything its step reads (``real_dtype`` float64
    for the host, float32 for the vehicle's single-precision build)."""
    if len(planner.poi_ids) > MAX_POIS:
        raise VisplanError(f"pois: the kernel watches at most {MAX_POIS} PoIs at once, got {len(planner.poi_ids)}")
    pools = _Pools()
    cache = planner.scene.kernel_cache
    radial = [_pack_radial(pools, planner.radial[pid]) for pid in planner.poi_ids]
    shadow = []
    for pid in planner.poi_ids:
        features = planner.shadow_features[pid]
        shadow.append(-1 if features is None else _pack_features(pools, module, cache, features))
    geometry = planner.modulation_geometry
    cell = _pack_features(pools, module, cache, geometry.features)
    rings = []
    for polygon in _polygons_of(geometry.region):
        for ring in (polygon.exterior, *polygon.interiors):
            coords = np.asarray(ring.coords, dtype=float)[:-1]
            rings += [len(coords), pools.add_reals(coords)]
    obstacles = _pack_features(pools, module, cache, planner.obstacle_features)
    record = pools.add_ints([
        len(planner.poi_ids), pools.add_reals(planner.pois_xyz), pools.add_ints(radial), pools.add_ints(shadow),
        len(planner.vertical_pairs), pools.add_reals(np.reshape(planner.vertical_pairs, -1)),
        len(planner.disc_centres_xy), pools.add_reals(np.reshape(planner.disc_centres_xy, -1)),
        int(planner.on_poi), cell, len(rings) // 2, pools.add_ints(rings), obstacles,
        pools.add_reals(_params(planner)),
    ])
    return pools.blob(record, real_dtype)


class KernelPlanner:
    """One planner opened in the kernel: its blob and the decoded view the C functions take."""

    def __init__(self, planner: Planner, module: Any) -> None:
        self.module = module
        self.blob = planner_blob(planner, module)
        ffi, lib = module.ffi, module.lib
        self.view = ffi.new("vp_planner *")
        code = lib.vp_open(ffi.from_buffer(self.blob), len(self.blob), self.view)
        if code != 0:
            raise VisplanError(f"the C kernel refused the packed planner (code {code})")
        # Looked up once: the scalar path is a few hundred nanoseconds of C beside them.
        self._new, self._unpack, self._velocity = ffi.new, ffi.unpack, lib.vp_velocity

    def velocity(self, x: float, y: float, z: float, psi: float) -> tuple[float, float, float, float]:
        """The field at a state already checked (:meth:`visplan.fields.cvf.Planner._velocity`);
        safe from several threads (each call has its own buffers: cffi passes the list as a
        temporary array)."""
        w = self._new("double[4]")
        self._velocity(self.view, [x, y, z, psi], w)
        vx, vy, vz, wyaw = self._unpack(w, 4)
        return vx, vy, vz, wyaw

    def velocity_batch(self, Y: np.ndarray) -> np.ndarray:
        """The field at states ``(N, 4)`` already checked; large batches on two threads."""
        Y = np.ascontiguousarray(Y, dtype=np.float64)
        W = np.empty_like(Y)
        ffi, lib = self.module.ffi, self.module.lib

        def run(lo: int, hi: int) -> None:
            lib.vp_velocity_batch(self.view, ffi.from_buffer("double[]", Y[lo:hi]), hi - lo,
                                  ffi.from_buffer("double[]", W[lo:hi]))

        n = len(Y)
        if n < _BATCH_SPLIT_STATES:
            run(0, n)
            return W
        bounds = np.linspace(0, n, BATCH_THREADS + 1).astype(int)
        with ThreadPoolExecutor(BATCH_THREADS) as pool:
            list(pool.map(run, bounds[:-1], bounds[1:]))
        return W

    def guard(self, y, w, dt_s: float, guard_bound: bool = True, max_halvings: int = 12) -> tuple[tuple[float, ...], int]:
        """A fresh guard's answer to input ``w`` at ``y`` (:meth:`visplan.fields.cvf.CvfController.guard`):
        the input kept and whether it intervened."""
        ffi, lib = self.module.ffi, self.module.lib
        m = ffi.new("vp_mission *")
        m.dt_s, m.max_halvings, m.guard_bound = dt_s, max_halvings, int(guard_bound)
        lib.vp_reset_guard(m)
        out = ffi.new("double[4]")
        lib.vp_guard(self.view, m, ffi.new("double[4]", [float(v) for v in y]), ffi.new("double[4]", [float(v) for v in w]), out)
        return (out[0], out[1], out[2], out[3]), int(m.guard_interventions)

    def step_seconds(self, Y: np.ndarray, repeats: int) -> float:
        """Seconds per step of the C loop alone over the states (no binding per call)."""
        Y = np.ascontiguousarray(Y, dtype=np.float64)
        ffi = self.module.ffi
        return float(self.module.lib.vp_bench_steps(self.view, ffi.from_buffer("double[]", Y), len(Y), repeats))


# ---------------------------------------------------------------------------- flying


@dataclass
class Flight:
    """A mission flown by the kernel: ``states (n + 1, 4)``, ``inputs (n, 4)``, the watched set
    at each state, each step's time [s] and the guard's interventions."""

    states: np.ndarray
    inputs: np.ndarray
    active_pois: list[list[str]]
    step_s: np.ndarray
    guard_interventions: int


STOP_CHECK_STEPS = 256
"""Steps flown between two calls of a stop check (:func:`visplan.simulate.stop_when`)."""


class _Chain:
    """The legs of the controller's current chain, opened in the kernel, as vp_run takes them."""

    def __init__(self, controller: MissionController, module: Any) -> None:
        ffi = module.ffi
        self.planners = [p.kernel(module) for p in controller._planners]
        self.legs = ffi.new("vp_planner *[]", [k.view for k in self.planners])
        depths = list(controller._advance_depth_m) or [0.0]
        self.depths = ffi.new("double[]", depths)
        self.legs_list = controller._legs


def fly(controller: MissionController, y0, n_max: int, stop, module: Any) -> Flight:
    """Fly a started :class:`visplan.mission.MissionController` from ``y0`` for at most
    ``n_max`` steps, the steps in C; the controller's Python decisions run where C stops for
    them. ``stop``: a check called every :data:`STOP_CHECK_STEPS` steps (``None``: none)."""
    from visplan.simulate import Cancelled

    ffi, lib = module.ffi, module.lib
    states = np.empty((n_max + 1, 4))
    states[0] = y0
    inputs = np.empty((n_max, 4))
    step_s = np.empty(n_max)
    scn = controller.scn
    m = ffi.new("vp_mission *")
    m.tol_pos_m, m.tol_yaw_rad = (float(v) for v in scn.planner.goal_tolerance)
    m.dt_s = controller.dt_s
    m.max_halvings = 12
    m.guarded = int(controller.guarded)
    m.guard_bound = int(controller.guard_bound)
    lib.vp_reset_guard(m)
    y = ffi.new("double[4]", [float(v) for v in y0])
    done = ffi.new("int32_t *")
    marks = [(0, list(controller.active_pois))]
    chain = _Chain(controller, module)
    target = None
    k = 0
    while k < n_max:
        if chain.legs_list is not controller._legs:
            chain = _Chain(controller, module)
            lib.vp_reset_guard(m)
        m.n_legs = len(chain.planners)
        m.leg_index = controller._leg_index
        segment = controller.segments[controller.segment_index]
        m.segment_goal = [float(v) for v in segment.goal]
        m.more_segments = int(controller.segment_index + 1 < len(controller.segments))
        m.pending = int(controller._pending_switch is not None)
        if m.pending:
            target = controller.mission.planner(segment.goal, segment.pois).kernel(module)
        limit = n_max - k if stop is None else min(n_max - k, STOP_CHECK_STEPS)
        code = lib.vp_run(
            chain.legs, chain.depths, target.view if m.pending and target is not None else ffi.NULL, m, y, limit,
            ffi.cast("double *", ffi.from_buffer(states)) + 4 * (k + 1), ffi.cast("double *", ffi.from_buffer(inputs)) + 4 * k,
            ffi.cast("double *", ffi.from_buffer(step_s)) + k, done,
        )
        if code < 0:
            raise VisplanError(f"the C kernel refused the flight (code {code})")
        k += int(done[0])
        if m.leg_index != controller._leg_index:
            controller._use_leg(int(m.leg_index))
        if code == lib.VP_EXIT_FINISHED:
            break
        if code == lib.VP_EXIT_STEPS:
            if stop is not None and stop():
                raise Cancelled(f"stopped after {k} of at most {n_max} steps")
            continue
        # The kernel stopped where the mission's next decision needs the geometry: take it in
        # Python at this step, then fly the step's input from C.
        controller._step = k
        active = list(controller.active_pois)
        controller._advance_segment(tuple(y))
        if list(controller.active_pois) != active:
            marks.append((k, list(controller.active_pois)))
        m.skip_first_advance = 1
    n = k
    active_pois: list[list[str]] = []
    for (start, ids), (end, _) in zip(marks, [*marks[1:], (n + 1, None)]):
        active_pois.extend(list(ids) for _ in range(end - start))
    return Flight(states[: n + 1].copy(), inputs[:n].copy(), active_pois, step_s[:n].copy(), int(m.guard_interventions))

