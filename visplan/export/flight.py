"""The flight fit: polynomials that fly the plan, refined until the re-check passes.

A plan is a single-integrator run (``visplan.simulate``): it starts at full speed and its
velocity jumps wherever the field switches. The fit follows the plan's path on a smooth clock
(:class:`~visplan.export.poly.Retiming`) so that it starts and ends at rest, and is then sampled
densely and checked against every constraint the plan kept: the visibility and safety margins
(through the caller's ``margins_fn``, the one camera and geometry model of ``visplan.metrics``),
the input bounds (the polynomial's velocity against ``input_bounds``), its distance from the
plan, and what a Crazyflie can fly: the acceleration and jerk limits of :class:`FitOptions`.

Geometric faults (a margin, the distance from the plan) are refined where they occur: those
pieces are halved, up to one upload's worth of pieces; one that one upload cannot fix opens the
multi-upload budget. Dynamic faults (speed, acceleration, jerk) are re-timed: an acceleration
or jerk peak while the flight cruises (the plan turning fast at full speed) becomes a further
stop, at the plan's sharpest turn near it, so that the corner is flown slowly and exactly;
one in a speed-up or slow-down ramp, or a speed above the bounds, slows that leg's clock to the
next of ``FitOptions.clocks`` (slower, then with longer ramps), and becomes a further stop once
the leg's clock is the slowest. The view through the tracking (:mod:`visplan.export.tracking`)
is a dynamic fault too; a PoI too near the camera's edge even at rest is refused at once. The
fit is refused (``FlightFit.reason``) only when the budget of pieces, of further stops and the
slowest allowed clock are exhausted.

Budget: one upload holds 31 pieces (4 KiB, 132 bytes a piece). A flight that needs more is
split into parts of at most 15 pieces (up to ``FitOptions.max_uploads`` = 16 of them), so that two consecutive parts fit in the memory at once
and the next one can be uploaded while the current one flies (``examples/fly_with_cflib.py``).
Every part ends at rest (a stop), so that the hand-over does not depend on the host's timing,
and holds at least two pieces (Crazyswarm2's CSV reader cannot read a one-row file).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from visplan.errors import VisplanError
from visplan.export.poly import PiecewisePoly, PlanSamples, Retiming, fit_piecewise
from visplan.export.tracking import ViewCheck, ViewReport, view_margins
from visplan.metrics import VIOLATION_TOL

MarginsFn = Callable[[np.ndarray, list[list[str]]], dict[str, np.ndarray]]
"""``(states (N, 4), active PoI ids per state) -> {name: (N,) margins}``, positive = violated."""

TRAJECTORY_MEMORY_BYTES = 4096
"""The Crazyflie 2.x trajectory memory."""

PIECE_BYTES = 132
"""One uncompressed piece in that memory: 32 float32 coefficients and a float32 duration."""

GRAVITY_M_S2 = 9.81

DYNAMIC_FAULTS = ("input", "acceleration", "jerk", "view")
"""Faults that a slower clock or a further stop cures; every other one needs finer pieces."""

LIMIT_FAULTS = ("input", "acceleration", "jerk")
"""The dynamic faults of what the Crazyflie can fly at all (the view aside)."""

PLAN_FAULTS = ("view_rest",)
"""Faults of the plan itself that no fit cures: the fit is refused at once."""

FIRMWARE_TILT_LIMIT_DEG = 20.0
"""Roll and pitch cap of the Crazyflie firmware's default (PID) position controller."""


def tilt_deg(acceleration_m_s2: float) -> float:
    """Largest tilt of the thrust from vertical (deg) that an acceleration of this norm needs.

    The thrust points along ``a + g e_z``; with ``|a| <= A`` it leans at most ``asin(A / g)``.
    """
    return math.degrees(math.asin(min(1.0, acceleration_m_s2 / GRAVITY_M_S2)))


@dataclass(frozen=True)
class FitOptions:
    """Tolerances, limits and budget of the flight fit."""

    max_position_error_m: float = 0.02
    """Largest allowed distance between the fit and the plan's path on the fit's clock (m)."""
    max_yaw_error_rad: float = math.radians(2.0)
    """Largest allowed yaw difference from the plan on the fit's clock (rad)."""
    max_acceleration_m_s2: float = 2.0
    """Largest norm of the commanded acceleration (m/s^2). 2.0 leans the thrust at most
    ``asin(2.0 / 9.81)`` = 11.8 degrees, which leaves 8 of the 20 degrees that the Crazyflie
    firmware's default position controller allows (3.4 m/s^2 in any direction) to its own
    feedback; below the 2.9 m/s^2 of climb a Crazyflie 2.1 carrying an AI-deck can still add."""
    max_jerk_m_s3: float = 10.0
    """Largest norm of the commanded jerk (m/s^3). The thrust axis turns at ``|j| / |a + g|``:
    10 m/s^3 is at most 1.3 rad/s (73 deg/s) of roll or pitch rate fed forward."""
    max_pieces_per_upload: int = TRAJECTORY_MEMORY_BYTES // PIECE_BYTES
    """Pieces one upload may hold (31 fill the Crazyflie's memory; smaller for a coarser budget)."""
    max_uploads: int = 16
    """Consecutive uploads a flight may use; more than one splits it into double-buffered parts
    (16 parts of 15 pieces: several minutes of flight)."""
    slowdowns: tuple[float, ...] = (1.0, 1.05, 1.1, 1.2, 1.35, 1.5, 2.0)
    """Clock slowdowns tried in turn on a leg that is too fast for the bounds or the limits."""
    ramp_s: float = 1.0
    """Duration of the rest-to-speed ramps at the start, the end and every stop (s)."""
    ramp_scales: tuple[float, ...] = (1.0, 2.0, 3.0)
    """Ramps tried in turn, in ``ramp_s``, on a leg at the slowest clock whose ramps are still too
    sharp (a speed-up that tilts the camera too far for a PoI near its edge, say)."""
    stop_jump: float = 0.5
    """A jump of the plan's velocity above this fraction of the input bounds (the largest over
    the axes, as at a mission's waypoint) becomes a stop: the flight comes to rest there, so the
    fit turns the plan's corner exactly instead of rounding it."""
    min_leg_s: float = 0.2
    """Plan time (s) kept between the plan's sharp turns taken as stops; a sharp turn closer to
    the previous one is rounded, unless a further stop is needed there."""
    min_stop_gap_s: float = 0.02
    """Plan time (s) kept between a further stop (or a joint between uploads) and any other
    stop: one step of a plan at 50 Hz, so that a tight turn can be flown as straight moves
    from rest to rest, one plan step each."""
    max_stops: int = 24
    """Further stops the re-timing may add to cure acceleration, jerk and view faults; a mission's
    waypoints, the plan's sharp turns and the joints between uploads come on top."""
    initial_piece_s: float = 2.0
    """Piece duration of the first, coarsest fit (s)."""
    min_piece_s: float = 0.1
    """Shortest piece a split may make (s): the coefficients of a shorter one grow as
    ``duration^-7`` and lose the Crazyflie's float32 precision."""
    continuity: int = 3
    """Highest derivative kept continuous across joints (3: jerk, so body rates do not step)."""
    check_rate_hz: float = 200.0
    """Sampling rate of the re-check (Hz)."""
    margin_tolerance: float = VIOLATION_TOL
    """A margin above this counts as a violation (``visplan.metrics.VIOLATION_TOL``)."""

    def __post_init__(self) -> None:
        if self.max_pieces_per_upload < 2 or self.max_uploads < 1:
            raise VisplanError("the budget needs at least 2 pieces per upload and 1 upload")
        if self.max_uploads > 1 and self.max_pieces_per_upload < 4:
            raise VisplanError("double-buffered uploads need at least 4 pieces per upload (2 per part)")
        if not self.slowdowns or min(self.slowdowns) < 1.0 or list(self.slowdowns) != sorted(self.slowdowns):
            raise VisplanError(f"slowdowns must be increasing and >= 1, got {self.slowdowns}")
        if not self.ramp_scales or self.ramp_scales[0] != 1.0 or list(self.ramp_scales) != sorted(self.ramp_scales):
            raise VisplanError(f"ramp_scales must increase from 1, got {self.ramp_scales}")
        if self.continuity not in (2, 3):
            raise VisplanError(f"continuity must be 2 (acceleration) or 3 (jerk), got {self.continuity}")
        for name in ("max_acceleration_m_s2", "max_jerk_m_s3"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise VisplanError(f"{name} must be a positive number, got {value}")
        if self.max_acceleration_m_s2 >= GRAVITY_M_S2:
            raise VisplanError(f"max_acceleration_m_s2 must stay below g = {GRAVITY_M_S2} m/s^2 "
                             f"(a Crazyflie cannot push down), got {self.max_acceleration_m_s2}")

    @property
    def pieces_per_part(self) -> int:
        """Pieces per upload when a flight needs several: two parts share the memory."""
        return self.max_pieces_per_upload // 2

    @property
    def max_pieces(self) -> int:
        """All the pieces the budget allows: one full upload, or the double-buffered parts."""
        return max(self.max_pieces_per_upload, self.pieces_per_part * self.max_uploads)

    @property
    def clocks(self) -> tuple[tuple[float, float], ...]:
        """A leg's clocks, tried in turn: ``(slowdown, ramp in s)``, every slowdown with the
        shortest ramp, then the slowest with longer ramps."""
        return tuple((s, self.ramp_s) for s in self.slowdowns) + tuple(
            (self.slowdowns[-1], k * self.ramp_s) for k in self.ramp_scales[1:])

    @property
    def max_tilt_deg(self) -> float:
        """The tilt that ``max_acceleration_m_s2`` may need (deg)."""
        return tilt_deg(self.max_acceleration_m_s2)


@dataclass(frozen=True)
class FlightCheck:
    """Dense re-check of a fit: per-sample margins (positive = violated) and their maxima.

    ``margins`` holds the visibility and safety margins of ``margins_fn``, ``input`` (m/s or
    rad/s above the bound), ``acceleration`` (m/s^2) and ``jerk`` (m/s^3) above their limits,
    ``position_error`` (m) and ``yaw_error`` (rad) beyond their tolerances, all on the samples
    ``t_s`` (s of flight time).
    """

    t_s: np.ndarray
    margins: dict[str, np.ndarray]
    position_error_m: float
    yaw_error_rad: float
    peak_acceleration_m_s2: float
    peak_jerk_m_s3: float
    options: FitOptions
    view: ViewReport | None = None
    """The tracking margin the flight needs and keeps, when the view was checked."""

    @property
    def max_margins(self) -> dict[str, float]:
        return {name: float(np.max(values)) for name, values in self.margins.items()}

    @property
    def failures(self) -> tuple[str, ...]:
        """Names of the broken constraints, worst first."""
        broken = [(v, k) for k, v in self.max_margins.items() if v > self.options.margin_tolerance]
        return tuple(name for _, name in sorted(broken, reverse=True))

    @property
    def ok(self) -> bool:
        return not self.failures

    def worst_time_s(self, name: str) -> float:
        return float(self.t_s[int(np.argmax(self.margins[name]))])


@dataclass(frozen=True)
class FlightFit:
    """The chosen fit, its clock, its re-check, and why it was refused (empty when accepted)."""

    poly: PiecewisePoly
    retiming: Retiming
    check: FlightCheck
    attempts: int
    reason: str
    uploads: tuple[PiecewisePoly, ...]
    """The parts to upload in turn (one when the whole flight fits in one upload); each ends at
    rest and holds at least two pieces (:meth:`PiecewisePoly.part`)."""
    plan_max_margins: dict[str, float] = field(default_factory=dict)
    """The plan's own margins (max over its steps), for comparison."""

    @property
    def ok(self) -> bool:
        return not self.reason


def check_fit(
    poly: PiecewisePoly,
    retiming: Retiming,
    plan: PlanSamples,
    active_pois: Sequence[Sequence[str]],
    input_bounds: np.ndarray,
    margins_fn: MarginsFn,
    options: FitOptions,
    view: ViewCheck | None = None,
) -> FlightCheck:
    """Sample ``poly`` at ``options.check_rate_hz`` (and at its joints) and measure every margin
    (with ``view``, the tilted camera's too: :func:`visplan.export.tracking.view_margins`)."""
    n_samples = math.ceil(poly.duration_s * options.check_rate_hz) + 1
    t_s = np.union1d(np.linspace(0.0, poly.duration_s, n_samples), poly.t_breaks_s)
    sigma_s = retiming.plan_time(t_s)
    states = poly.evaluate(t_s)
    velocity = poly.evaluate(t_s, order=1)
    acceleration_xyz, jerk_xyz = poly.evaluate(t_s, order=2), poly.evaluate(t_s, order=3)
    acceleration = np.linalg.norm(acceleration_xyz[:, :3], axis=1)
    jerk = np.linalg.norm(jerk_xyz[:, :3], axis=1)
    active = [list(active_pois[int(k)]) for k in plan.step_index(sigma_s)]

    margins = {name: np.asarray(values, dtype=float) for name, values in margins_fn(states, active).items()}
    report = None
    if view is not None:
        view_values, report = view_margins(view, t_s, states, velocity, acceleration_xyz, jerk_xyz, active)
        margins.update(view_values)
    margins["input"] = np.max(np.abs(velocity) - np.asarray(input_bounds, dtype=float), axis=1)
    margins["acceleration"] = acceleration - options.max_acceleration_m_s2
    margins["jerk"] = jerk - options.max_jerk_m_s3
    reference = plan.at(sigma_s)
    position_error = np.linalg.norm(states[:, :3] - reference[:, :3], axis=1)
    yaw_error = np.abs(states[:, 3] - reference[:, 3])
    margins["position_error"] = position_error - options.max_position_error_m
    margins["yaw_error"] = yaw_error - options.max_yaw_error_rad
    return FlightCheck(
        t_s, margins, float(position_error.max()), float(yaw_error.max()),
        float(acceleration.max()), float(jerk.max()), options, report,
    )


def _pieces_to_split(check: FlightCheck, poly: PiecewisePoly, names: Sequence[str]) -> np.ndarray:
    """Pieces holding a violation of any of ``names``, worst first."""
    breaks = poly.t_breaks_s
    worst = np.full(poly.n_pieces, -np.inf)
    piece = np.clip(np.searchsorted(breaks, check.t_s, side="right") - 1, 0, poly.n_pieces - 1)
    for name in names:
        values = check.margins[name]
        bad = values > check.options.margin_tolerance
        np.maximum.at(worst, piece[bad], values[bad])
    order = np.argsort(-worst)
    return order[np.isfinite(worst[order])]


@dataclass
class _Schedule:
    """What the fit search varies: the stops (plan times), each leg's clock, the breaks."""

    stops: list[float]
    levels: list[int]
    """Index into ``FitOptions.clocks`` per leg."""
    sigma_breaks: np.ndarray
    """Piece breaks on the plan's clock; the stops among them."""

    def retiming(self, options: FitOptions) -> Retiming:
        clocks = [options.clocks[k] for k in self.levels]
        return Retiming.make(self.stops, [c[0] for c in clocks], [c[1] for c in clocks])

    further: int = 0
    """Stops added to cure dynamic faults (what ``FitOptions.max_stops`` counts)."""

    def add_stop(self, sigma: float, options: FitOptions, further: bool = True) -> bool:
        """Make the plan time ``sigma`` a stop, if it keeps ``min_stop_gap_s`` from the others
        and, for a ``further`` stop (not a joint between uploads), the budget has room."""
        if further and self.further >= options.max_stops:
            return False
        # A plan step's own length off by round-off still counts as one step.
        if min(abs(sigma - s) for s in self.stops) < options.min_stop_gap_s - 1e-9:
            return False
        self.further += further
        # The stop becomes a break: the nearest break moves onto it when that keeps the pieces
        # long enough, so the piece count does not grow.
        breaks = self.sigma_breaks.copy()
        nearest = int(np.argmin(np.abs(breaks - sigma)))
        if breaks[nearest] != sigma:
            movable = breaks[nearest] not in self.stops
            if movable and min(sigma - breaks[nearest - 1], breaks[nearest + 1] - sigma) > 0.5 * options.min_piece_s:
                breaks[nearest] = sigma
            else:
                breaks = np.sort(np.append(breaks, sigma))
        self.sigma_breaks = breaks
        leg = int(np.searchsorted(self.stops, sigma)) - 1
        self.stops.insert(leg + 1, sigma)
        self.levels.insert(leg + 1, self.levels[leg])
        return True


def _initial_breaks(stops: Sequence[float], retiming: Retiming, options: FitOptions) -> np.ndarray:
    """Evenly spaced breaks of about ``initial_piece_s`` per leg."""
    flight_stops = retiming.flight_stops_s
    leg_s = np.diff(flight_stops)
    per_leg = np.maximum(1, np.ceil(leg_s / options.initial_piece_s)).astype(int)
    while per_leg.sum() > options.max_pieces:
        per_leg[np.argmax(per_leg)] -= 1
    flight_breaks = np.concatenate(
        [np.linspace(a, b, n, endpoint=False) for a, b, n in zip(flight_stops, flight_stops[1:], per_leg)]
        + [flight_stops[-1:]]
    )
    sigma_breaks = retiming.plan_time(flight_breaks)
    sigma_breaks[np.searchsorted(flight_breaks, flight_stops)] = stops
    return sigma_breaks


def _turns_near(plan: PlanSamples, sigma: float, input_bounds: np.ndarray, window_s: float) -> list[float]:
    """The plan times within ``window_s`` of ``sigma`` where the plan's velocity turns, the
    sharpest first, then ``sigma`` itself."""
    velocity = np.diff(plan.states, axis=0) / np.diff(plan.t_s)[:, None]
    jump = np.max(np.abs(np.diff(velocity, axis=0)) / input_bounds, axis=1)
    near = np.flatnonzero((np.abs(plan.t_s[1:-1] - sigma) <= window_s) & (jump > 0.0))
    return [float(plan.t_s[1 + k]) for k in near[np.argsort(-jump[near], kind="stable")]] + [sigma]


def _retime(check: FlightCheck, schedule: _Schedule, retiming: Retiming, plan: PlanSamples,
            input_bounds: np.ndarray, options: FitOptions, names: Sequence[str] = DYNAMIC_FAULTS) -> bool:
    """Cure the fit's dynamic faults: a further stop at a cruise peak, else a slower leg.

    Returns whether anything changed (nothing can when every faulty leg is at the slowest
    clock and no stop can be added).
    """
    # Per faulty leg: its worst dynamic fault (value, flight time, whether it lies in cruise).
    faulty_legs: dict[int, tuple[float, float, bool]] = {}
    for name in names:
        if name not in check.margins:
            continue  # the view, when it was not checked
        values = check.margins[name]
        for k in np.flatnonzero(values > options.margin_tolerance):
            t = float(check.t_s[k])
            leg = int(retiming.leg_of(np.array([t]))[0])
            if leg not in faulty_legs or values[k] > faulty_legs[leg][0]:
                cruise = name != "input" and not bool(retiming.in_ramp(np.array([t]))[0])
                faulty_legs[leg] = (float(values[k]), t, cruise)
    changed = False
    # From the last leg back, so that the legs' indices stay valid while inserting stops. A
    # peak while cruising asks for a stop first; one in a ramp (or a speed) for a slower clock
    # first, and for a stop once the leg's clock is the slowest allowed: the shorter legs on
    # either side of it never reach full speed.
    for leg in sorted(faulty_legs, reverse=True):
        _, t_worst, cruise = faulty_legs[leg]
        slower = schedule.levels[leg] + 1 < len(options.clocks)
        if not cruise and slower:
            schedule.levels[leg] += 1
            changed = True
            continue
        sigma = float(retiming.plan_time(np.array([t_worst]))[0])
        if any(schedule.add_stop(turn, options) for turn in _turns_near(plan, sigma, input_bounds, options.min_leg_s)):
            changed = True
        elif slower:
            schedule.levels[leg] += 1
            changed = True
    return changed


def _parts(poly: PiecewisePoly, retiming: Retiming, options: FitOptions) -> list[tuple[int, int]]:
    """Piece ranges ``[a, b)`` of the uploads: each ends at rest, at most ``pieces_per_part``."""
    if poly.n_pieces <= options.max_pieces_per_upload:
        return [(0, poly.n_pieces)]
    rest = np.searchsorted(poly.t_breaks_s, retiming.flight_stops_s - 1e-9)
    parts, start = [], 0
    for a, b in zip(rest, rest[1:]):
        if b - start > options.pieces_per_part and a > start:
            parts.append((start, int(a)))
            start = int(a)
    parts.append((start, poly.n_pieces))
    return parts


def _fix_parts(parts: list[tuple[int, int]], schedule: _Schedule, options: FitOptions) -> bool:
    """A stop inside each part too long for its half of the memory; whether one was added."""
    changed = False
    for a, b in reversed(parts):
        if b - a > options.pieces_per_part:
            changed |= schedule.add_stop(float(schedule.sigma_breaks[a + options.pieces_per_part]), options,
                                         further=False)
    return changed


def fit_flight(
    plan: PlanSamples,
    active_pois: Sequence[Sequence[str]],
    input_bounds: np.ndarray,
    margins_fn: MarginsFn,
    options: FitOptions = FitOptions(),
    view: ViewCheck | None = None,
) -> FlightFit:
    """The coarsest fit of ``plan`` that passes the re-check, or the finest tried and the reason.

    ``active_pois[k]`` are the PoIs watched at plan step ``k``; ``input_bounds`` ``(4,)`` the
    plan's ``wbar`` (m/s, m/s, m/s, rad/s); ``view``: the PoIs and camera to hold in the tilted
    camera with the tracking model's allowance (none: the view is not checked).
    """
    input_bounds = np.asarray(input_bounds, dtype=float)
    plan_max_margins = {
        name: float(np.max(values)) for name, values in margins_fn(plan.states, [list(a) for a in active_pois]).items()
    }
    plan_velocity = np.diff(plan.states, axis=0) / np.diff(plan.t_s)[:, None]
    plan_max_margins["input"] = float(np.max(np.abs(plan_velocity) - input_bounds))
    plan_failures = tuple(name for name, value in plan_max_margins.items() if value > options.margin_tolerance)
    # On a clock slowed by s the fit flies the plan's speeds over s: a plan faster than its
    # bounds needs at least that much slowdown, so the clocks below it are not worth a fit.
    speed_ratio = float(np.max(np.abs(plan_velocity) / input_bounds))
    first_level = next((k for k, s in enumerate(options.slowdowns) if s >= speed_ratio - 1e-9),
                       len(options.slowdowns) - 1)
    turns = plan.sharp_turns(input_bounds, options.stop_jump, options.min_leg_s, max_turns=options.max_pieces - 1)
    stops = [0.0, *(float(t) for t in turns), plan.duration_s]
    levels = [first_level] * (len(stops) - 1)
    schedule = _Schedule(stops, levels, _initial_breaks(stops, Retiming.make(stops, options.slowdowns[first_level],
                                                                             options.ramp_s), options))
    # Memory is free up to one full upload, time is not: the pieces of one upload are tried
    # before the flight is split; only a geometric failure that one upload cannot fix (a
    # slower clock flies the same path) opens the multi-upload budget.
    single = options.max_pieces_per_upload
    caps = (single, options.max_pieces) if schedule.sigma_breaks.size - 1 <= single < options.max_pieces \
        else (options.max_pieces,)
    attempts = 0
    for cap in caps:
        while schedule.sigma_breaks.size - 1 <= options.max_pieces:
            retiming = schedule.retiming(options)
            poly, check = _fit_and_check(plan, schedule, retiming, active_pois, input_bounds, margins_fn, options,
                                         view)
            attempts += 1
            parts = _parts(poly, retiming, options)
            if check.ok and _parts_fit(parts, options):
                uploads = tuple(poly.part(a, b) for a, b in parts)
                return FlightFit(poly, retiming, check, attempts, "", uploads, plan_max_margins)
            # A fault of the plan itself is refused once the flight keeps its limits: the margin
            # that the refusal names is then that of a flight the Crazyflie can fly.
            limits = [name for name in check.failures if name in LIMIT_FAULTS]
            if any(name in PLAN_FAULTS for name in check.failures):
                if not limits or not _retime(check, schedule, retiming, plan, input_bounds, options, limits):
                    break
                continue
            # Geometric faults need finer pieces. Dynamic ones are re-timed: finer pieces would
            # follow the plan's corners and its velocity steps more closely, sharpening them.
            geometric = [name for name in check.failures if name not in DYNAMIC_FAULTS]
            if geometric:
                if _refine(check, poly, schedule, cap, geometric, options):
                    continue
                break
            if check.failures:
                if not _retime(check, schedule, retiming, plan, input_bounds, options):
                    break
                continue
            if not _fix_parts(parts, schedule, options):
                break
        if any(name in PLAN_FAULTS for name in check.failures):
            break
    uploads = tuple(poly.part(a, b) for a, b in parts)
    reason = _refusal(check, poly, retiming, options, plan_failures, parts)
    return FlightFit(poly, retiming, check, attempts, reason, uploads, plan_max_margins)


def _parts_fit(parts: list[tuple[int, int]], options: FitOptions) -> bool:
    if len(parts) == 1:
        return True
    return all(b - a <= options.pieces_per_part for a, b in parts) and len(parts) <= options.max_uploads


def _refine(check: FlightCheck, poly: PiecewisePoly, schedule: _Schedule, cap: int, names: Sequence[str],
            options: FitOptions) -> bool:
    """Halve the pieces holding a fault of ``names``, worst first, up to ``cap`` pieces; whether
    any was."""
    splittable = _pieces_to_split(check, poly, names)
    splittable = splittable[poly.durations_s[splittable] >= 2.0 * options.min_piece_s]
    split = np.sort(splittable[: max(0, cap - poly.n_pieces)])
    if split.size == 0:
        return False
    breaks = schedule.sigma_breaks
    schedule.sigma_breaks = np.sort(np.concatenate([breaks, 0.5 * (breaks[split] + breaks[split + 1])]))
    return True


def _fit_and_check(
    plan: PlanSamples,
    schedule: _Schedule,
    retiming: Retiming,
    active_pois: Sequence[Sequence[str]],
    input_bounds: np.ndarray,
    margins_fn: MarginsFn,
    options: FitOptions,
    view: ViewCheck | None,
) -> tuple[PiecewisePoly, FlightCheck]:
    """The fit with the schedule's breaks (the stops among them), and its check.

    A break that is not a stop and lies within ``min_piece_s`` of flight time of a stop is
    dropped from the schedule (a stop added next to it would make a piece too short to hold).
    """
    t_breaks = retiming.flight_time(schedule.sigma_breaks)
    t_breaks[np.searchsorted(schedule.sigma_breaks, schedule.stops)] = retiming.flight_stops_s
    is_stop = np.isin(schedule.sigma_breaks, schedule.stops)
    gap_to_stop = np.min(np.abs(t_breaks[:, None] - retiming.flight_stops_s[None, :]), axis=1)
    keep = is_stop | (gap_to_stop >= options.min_piece_s)
    schedule.sigma_breaks, t_breaks = schedule.sigma_breaks[keep], t_breaks[keep]
    rest_breaks = np.searchsorted(schedule.sigma_breaks, schedule.stops)

    def target(t_s: np.ndarray) -> np.ndarray:
        return plan.at(retiming.plan_time(t_s))

    poly = fit_piecewise(target, t_breaks, continuity=options.continuity, rest_breaks=rest_breaks[1:-1])
    return poly, check_fit(poly, retiming, plan, active_pois, input_bounds, margins_fn, options, view)


def _refusal(
    check: FlightCheck,
    poly: PiecewisePoly,
    retiming: Retiming,
    options: FitOptions,
    plan_failures: tuple[str, ...],
    parts: list[tuple[int, int]],
) -> str:
    """One sentence: the budget, and what the last fit tried still breaks, by how much and when."""
    worst = check.max_margins
    units = {"input": " m/s or rad/s", "yaw_error": " rad", "acceleration": " m/s^2", "jerk": " m/s^3",
             "view": " rad", "view_rest": " rad"}
    broken = ", ".join(
        f"{name} by {worst[name]:.4g}{units.get(name, ' m')} at t = {check.worst_time_s(name):.2f} s"
        for name in check.failures
    ) or f"the upload budget ({len(parts)} parts of {', '.join(str(b - a) for a, b in parts)} pieces)"
    text = (
        f"no fit within the budget ({options.max_pieces} pieces in up to {options.max_uploads} uploads, "
        f"{options.max_stops} further stops, slowdown up to {options.slowdowns[-1]:g}, ramps up to "
        f"{options.clocks[-1][1]:g} s) keeps every constraint and "
        f"limit; the last one tried ({poly.n_pieces} pieces, {len(retiming.stops_s) - 2} stops, slowdown up to "
        f"{retiming.slowdown:g}) breaks {broken}"
    )
    if plan_failures:
        text += f" (the plan itself breaks {', '.join(plan_failures)})"
    if check.view is not None and ("view" in check.failures or "view_rest" in check.failures):
        text += (f"; the flight's tracking needs its PoIs {check.view.needed_deg:.1f} deg inside the level camera's "
                 f"edges and {100 * check.view.position_error_m:.1f} cm: plan with planner.tracking_margin "
                 f"[{check.view.position_error_m:.3f}, {math.radians(check.view.needed_deg):.4f}] or more")
    return text
