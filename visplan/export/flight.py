"""The flight fit: polynomials that fly the plan, refined until the re-check passes.

A plan is a single-integrator run (``visplan.simulate``): it starts at full speed and its
velocity jumps wherever the field switches. The fit follows the plan's path on a smooth clock
(:class:`~visplan.export.poly.Retiming`) so that it starts and ends at rest, and is then sampled
densely and checked against every constraint the plan kept: the visibility and safety margins
(through the caller's ``margins_fn``, the one camera and geometry model of ``visplan.metrics``),
the input bounds (the polynomial's velocity against ``input_bounds``), and its distance from
the plan. A fit that breaks something is refined where it breaks it (those pieces are halved)
up to one upload's worth of pieces; a fit whose only fault is speed then tries the next slower
clock; a geometric fault that one upload cannot fix opens the multi-upload budget. The fit is
refused only when the budget of pieces and the slowest allowed clock are exhausted.

Budget: one upload holds 31 pieces (4 KiB, 132 bytes a piece). A flight that needs more is
split into parts of at most 15 pieces, so that two consecutive parts fit in the memory at once
and the next one can be uploaded while the current one flies (``examples/fly_with_cflib.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from visplan.export.poly import PiecewisePoly, PlanSamples, Retiming, fit_piecewise

MarginsFn = Callable[[np.ndarray, list[list[str]]], dict[str, np.ndarray]]
"""``(states (N, 4), active PoI ids per state) -> {name: (N,) margins}``, positive = violated."""

TRAJECTORY_MEMORY_BYTES = 4096
"""The Crazyflie 2.x trajectory memory."""

PIECE_BYTES = 132
"""One uncompressed piece in that memory: 32 float32 coefficients and a float32 duration."""


@dataclass(frozen=True)
class FitOptions:
    """Tolerances and budget of the flight fit."""

    max_position_error_m: float = 0.02
    """Largest allowed distance between the fit and the plan's path on the fit's clock (m)."""
    max_yaw_error_rad: float = math.radians(2.0)
    """Largest allowed yaw difference from the plan on the fit's clock (rad)."""
    max_pieces_per_upload: int = TRAJECTORY_MEMORY_BYTES // PIECE_BYTES
    """Pieces one upload may hold (31 fill the Crazyflie's memory; smaller for a coarser budget)."""
    max_uploads: int = 4
    """Consecutive uploads a flight may use; more than one splits it into double-buffered parts."""
    slowdowns: tuple[float, ...] = (1.0, 1.05, 1.1, 1.2, 1.35, 1.5, 2.0)
    """Clock slowdowns tried in turn when the fit's velocity exceeds the input bounds."""
    ramp_s: float = 1.0
    """Duration of the rest-to-speed ramps at the start, the end and every stop (s)."""
    stop_jump: float = 0.5
    """A jump of the plan's velocity above this fraction of the input bounds (the largest over
    the axes, as at a mission's waypoint) becomes a stop: the flight comes to rest there, so the
    fit turns the plan's corner exactly instead of rounding it."""
    min_leg_s: float = 0.2
    """Plan time (s) kept between stops; a sharp turn closer to the previous one is rounded."""
    initial_piece_s: float = 2.0
    """Piece duration of the first, coarsest fit (s)."""
    min_piece_s: float = 0.1
    """Shortest piece a split may make (s): the coefficients of a shorter one grow as
    ``duration^-7`` and lose the Crazyflie's float32 precision."""
    continuity: int = 3
    """Highest derivative kept continuous across joints (3: jerk, so body rates do not step)."""
    check_rate_hz: float = 200.0
    """Sampling rate of the re-check (Hz)."""
    margin_tolerance: float = 1e-9
    """A margin above this counts as a violation (FORMATS.md's "zero violations")."""

    def __post_init__(self) -> None:
        if self.max_pieces_per_upload < 2 or self.max_uploads < 1:
            raise ValueError("the budget needs at least 2 pieces per upload and 1 upload")
        if not self.slowdowns or min(self.slowdowns) < 1.0 or list(self.slowdowns) != sorted(self.slowdowns):
            raise ValueError(f"slowdowns must be increasing and >= 1, got {self.slowdowns}")
        if self.continuity not in (2, 3):
            raise ValueError(f"continuity must be 2 (acceleration) or 3 (jerk), got {self.continuity}")

    def uploads(self, poly: PiecewisePoly) -> tuple[PiecewisePoly, ...]:
        """The parts of ``poly`` to upload in turn (one when it fits in an upload)."""
        if poly.n_pieces <= self.max_pieces_per_upload:
            return (poly,)
        return poly.split(self.pieces_per_part)

    @property
    def pieces_per_part(self) -> int:
        """Pieces per upload when a flight needs several: two parts share the memory."""
        return self.max_pieces_per_upload // 2

    @property
    def max_pieces(self) -> int:
        """All the pieces the budget allows: one full upload, or the double-buffered parts."""
        return max(self.max_pieces_per_upload, self.pieces_per_part * self.max_uploads)


@dataclass(frozen=True)
class FlightCheck:
    """Dense re-check of a fit: per-sample margins (positive = violated) and their maxima.

    ``margins`` holds the visibility and safety margins of ``margins_fn``, ``input`` (m/s or
    rad/s above the bound), ``position_error`` (m) and ``yaw_error`` (rad) beyond their
    tolerances, all on the samples ``t_s`` (s of flight time).
    """

    t_s: np.ndarray
    margins: dict[str, np.ndarray]
    position_error_m: float
    yaw_error_rad: float
    max_position_error_m: float
    max_yaw_error_rad: float
    tolerance: float

    @property
    def max_margins(self) -> dict[str, float]:
        return {name: float(np.max(values)) for name, values in self.margins.items()}

    @property
    def failures(self) -> tuple[str, ...]:
        """Names of the broken constraints, worst first."""
        broken = [(v, k) for k, v in self.max_margins.items() if v > self.tolerance]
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
    """The parts to upload in turn (one when the whole flight fits in one upload)."""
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
) -> FlightCheck:
    """Sample ``poly`` at ``options.check_rate_hz`` (and at its joints) and measure every margin."""
    n_samples = math.ceil(poly.duration_s * options.check_rate_hz) + 1
    t_s = np.union1d(np.linspace(0.0, poly.duration_s, n_samples), poly.t_breaks_s)
    sigma_s = retiming.plan_time(t_s)
    states = poly.evaluate(t_s)
    velocity = poly.evaluate(t_s, order=1)
    active = [list(active_pois[k]) for k in plan.step_index(sigma_s)]

    margins = {name: np.asarray(values, dtype=float) for name, values in margins_fn(states, active).items()}
    margins["input"] = np.max(np.abs(velocity) - np.asarray(input_bounds, dtype=float), axis=1)
    reference = plan.at(sigma_s)
    position_error = np.linalg.norm(states[:, :3] - reference[:, :3], axis=1)
    yaw_error = np.abs(states[:, 3] - reference[:, 3])
    margins["position_error"] = position_error - options.max_position_error_m
    margins["yaw_error"] = yaw_error - options.max_yaw_error_rad
    return FlightCheck(
        t_s, margins, float(position_error.max()), float(yaw_error.max()),
        options.max_position_error_m, options.max_yaw_error_rad, options.margin_tolerance,
    )


def _pieces_to_split(check: FlightCheck, poly: PiecewisePoly, names: Sequence[str]) -> np.ndarray:
    """Pieces holding a violation of any of ``names``, worst first."""
    breaks = poly.t_breaks_s
    worst = np.full(poly.n_pieces, -np.inf)
    piece = np.clip(np.searchsorted(breaks, check.t_s, side="right") - 1, 0, poly.n_pieces - 1)
    for name in names:
        values = check.margins[name]
        bad = values > check.tolerance
        np.maximum.at(worst, piece[bad], values[bad])
    order = np.argsort(-worst)
    return order[np.isfinite(worst[order])]


def fit_flight(
    plan: PlanSamples,
    active_pois: Sequence[Sequence[str]],
    input_bounds: np.ndarray,
    margins_fn: MarginsFn,
    options: FitOptions = FitOptions(),
) -> FlightFit:
    """The coarsest fit of ``plan`` that passes the re-check, or the finest tried and the reason.

    ``active_pois[k]`` are the PoIs watched at plan step ``k``; ``input_bounds`` ``(4,)`` the
    plan's ``wbar`` (m/s, m/s, m/s, rad/s).
    """
    plan_max_margins = {
        name: float(np.max(values)) for name, values in margins_fn(plan.states, [list(a) for a in active_pois]).items()
    }
    plan_velocity = np.diff(plan.states, axis=0) / np.diff(plan.t_s)[:, None]
    plan_max_margins["input"] = float(np.max(np.abs(plan_velocity) - np.asarray(input_bounds, dtype=float)))
    plan_failures = tuple(name for name, value in plan_max_margins.items() if value > options.margin_tolerance)
    # On a clock slowed by s the fit flies the plan's speeds over s: a plan faster than its
    # bounds needs at least that much slowdown, so the clocks below it are not worth a fit.
    speed_ratio = float(np.max(np.abs(plan_velocity) / np.asarray(input_bounds, dtype=float)))
    slowdowns = [s for s in options.slowdowns if s >= speed_ratio - 1e-9] or [options.slowdowns[-1]]
    max_pieces = options.max_pieces
    turns = plan.sharp_turns(input_bounds, options.stop_jump, options.min_leg_s, max_turns=max_pieces - 1)
    stops = np.concatenate([[0.0], turns, [plan.duration_s]])
    retiming = Retiming.make(stops, slowdowns[0], options.ramp_s)
    # Breaks live on the plan's clock, so that a slower clock keeps each piece on the same stretch.
    flight_stops = retiming.flight_stops_s
    leg_s = np.diff(flight_stops)
    per_leg = np.maximum(1, np.ceil(leg_s / options.initial_piece_s)).astype(int)
    while per_leg.sum() > max_pieces:
        per_leg[np.argmax(per_leg)] -= 1
    flight_breaks = np.concatenate(
        [np.linspace(a, b, n, endpoint=False) for a, b, n in zip(flight_stops, flight_stops[1:], per_leg)]
        + [flight_stops[-1:]]
    )
    initial_breaks = retiming.plan_time(flight_breaks)
    initial_breaks[np.searchsorted(flight_breaks, flight_stops)] = stops
    # Memory is free up to one full upload, time is not: each clock gets the pieces of one
    # upload before a slower clock is tried; only a geometric failure that one upload cannot
    # fix (a slower clock flies the same path) opens the multi-upload budget.
    single = options.max_pieces_per_upload
    fits_one_upload = len(initial_breaks) - 1 <= single < max_pieces
    caps = (single, max_pieces) if fits_one_upload else (max_pieces,)
    attempts = 0
    for cap in caps:
        for slowdown in slowdowns:
            retiming = Retiming.make(stops, slowdown, options.ramp_s)
            sigma_breaks = initial_breaks
            while True:
                poly, check = _fit_and_check(plan, sigma_breaks, stops, retiming, active_pois, input_bounds,
                                             margins_fn, options)
                attempts += 1
                if check.ok:
                    return FlightFit(poly, retiming, check, attempts, "", options.uploads(poly), plan_max_margins)
                splittable = _pieces_to_split(check, poly, check.failures)
                splittable = splittable[poly.durations_s[splittable] >= 2.0 * options.min_piece_s]
                split = np.sort(splittable[: max(0, cap - poly.n_pieces)])
                if split.size == 0:
                    break
                midpoints = 0.5 * (sigma_breaks[split] + sigma_breaks[split + 1])
                sigma_breaks = np.sort(np.concatenate([sigma_breaks, midpoints]))
            if any(name != "input" for name in check.failures):
                break
    reason = _refusal(check, poly, retiming, options, plan_failures)
    return FlightFit(poly, retiming, check, attempts, reason, options.uploads(poly), plan_max_margins)


def _fit_and_check(
    plan: PlanSamples,
    sigma_breaks: np.ndarray,
    stops: np.ndarray,
    retiming: Retiming,
    active_pois: Sequence[Sequence[str]],
    input_bounds: np.ndarray,
    margins_fn: MarginsFn,
    options: FitOptions,
) -> tuple[PiecewisePoly, FlightCheck]:
    """The fit with breaks at plan times ``sigma_breaks`` (the stops among them), and its check."""
    t_breaks = retiming.flight_time(sigma_breaks)
    rest_breaks = np.searchsorted(sigma_breaks, stops)
    t_breaks[rest_breaks] = retiming.flight_stops_s

    def target(t_s: np.ndarray) -> np.ndarray:
        return plan.at(retiming.plan_time(t_s))

    poly = fit_piecewise(target, t_breaks, continuity=options.continuity, rest_breaks=rest_breaks[1:-1])
    return poly, check_fit(poly, retiming, plan, active_pois, input_bounds, margins_fn, options)


def _refusal(
    check: FlightCheck,
    poly: PiecewisePoly,
    retiming: Retiming,
    options: FitOptions,
    plan_failures: tuple[str, ...],
) -> str:
    """One sentence: the budget, and what the last fit tried still breaks, by how much and when."""
    worst = check.max_margins
    units = {"input": " m/s or rad/s", "yaw_error": " rad"}
    broken = ", ".join(
        f"{name} by {worst[name]:.4g}{units.get(name, ' m')} at t = {check.worst_time_s(name):.2f} s"
        for name in check.failures
    )
    text = (
        f"no fit within the budget ({options.max_pieces} pieces in up to {options.max_uploads} uploads, "
        f"slowdown up to {options.slowdowns[-1]:g}) keeps every constraint; the last one tried "
        f"({poly.n_pieces} pieces, slowdown {retiming.slowdown:g}) breaks {broken}"
    )
    if plan_failures:
        text += f" (the plan itself breaks {', '.join(plan_failures)})"
    return text
