"""A flown flight re-checked against its scenario and compared with its plan.

The checks are ``visplan fly``'s (:mod:`visplan.fly`): every margin of
:func:`visplan.metrics.trajectory_margins` on the flown position and yaw, its field-of-view
margins with a level camera named ``fov_h_level``, ``fov_v_level``, ``front_level``; and, where
the log holds the attitude, the field of view again with the camera fixed to the tilted body
(:func:`visplan.fly.camera_margins`: ``fov_h``, ``fov_v``, ``front``).

With a plan, the reference is the flight ``visplan export`` fits to it (the same fit, so the
same clock): at review time ``t`` the drone should be at the fit's ``t - plan_start`` (held at
its ends), watching the PoIs the plan watched at the plan time the fit's clock maps that to.
``plan_start`` is given, or found by least squares: the shift of the fit along the log that
minimises the mean squared distance between the flown and the fitted positions, searched at
the log's sample spacing and refined to a millisecond. The states checked run from the plan's
start to ``hold_s`` after its end. Without a plan the PoIs watched are the mission's legs in turn
(a leg ends when the flown position first comes within the goal tolerance of its goal), and the
states checked run from the first sample at the scenario's start (within the goal tolerance) to
the last one at its goal (or the log's end).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from visplan.export import FitOptions, fit_trajectory
from visplan.export.flight import FlightFit
from visplan.export.poly import PlanSamples
from visplan.fields.horizontal import wrap_angle_batch
from visplan.fly import CAMERA_MARGINS, camera_margins
from visplan.metrics import VIOLATION_TOL, trajectory_margins
from visplan.review.frames import Flown
from visplan.review.logs import LogError
from visplan.scenario import Scenario
from visplan.simulate import Trajectory

LEVEL_MARGINS = tuple(f"{name}_level" for name in CAMERA_MARGINS)
VISIBILITY = (*CAMERA_MARGINS, *LEVEL_MARGINS, "occlusion")
"""The margins whose breach is a visibility loss: a watched PoI out of the (tilted or level)
camera's view, or hidden."""
SAFETY = ("collision", "standoff", "workspace")
WRONG_PLAN_M = 1.0
"""Root-mean-square distance [m] from the plan, at the best time shift, beyond which the log is
refused as another flight's (or as in another frame)."""


@dataclass(frozen=True)
class ReviewOptions:
    plan_start_s: float | None = None
    """Review time [s] at which the plan's flight started; ``None``: found by least squares."""
    hold_s: float = 2.0
    """Seconds after the plan's end still checked (``visplan fly`` hovers this long at the end)."""
    window_s: tuple[float, float] | None = None
    """Review times [s] to check from and to, instead of those the plan or the scenario give."""
    fit: FitOptions = FitOptions()
    """The export's fit options (the plan is fitted as ``visplan export`` fitted it)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0.0):
            raise LogError(f"must be a number of seconds >= 0, got {self.hold_s}", "--hold")
        if self.plan_start_s is not None and not math.isfinite(self.plan_start_s):
            raise LogError(f"must be a number of seconds, got {self.plan_start_s}", "--plan-start")
        if self.window_s is not None and not (all(math.isfinite(v) for v in self.window_s)
                                              and self.window_s[0] < self.window_s[1]):
            raise LogError(f"must be two times FROM < TO in seconds, got {self.window_s}", "--window")


@dataclass(frozen=True)
class Breach:
    """A run of consecutive samples breaking one constraint (for one PoI)."""

    constraint: str
    poi: str | None
    """The PoI lost (``None`` for collision, standoff and workspace, which concern no one PoI)."""
    start_s: float
    """Review time of the first sample breaking it [s]."""
    end_s: float
    """Review time of the first sample keeping it again, or of the last sample checked."""
    worst_margin_m: float
    worst_s: float
    ongoing: bool
    """Still broken at the last sample checked."""

    @property
    def length_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True)
class Alignment:
    plan_start_s: float
    """Review time [s] of the plan's start."""
    how: str
    rms_m: float
    """Root-mean-square position error over the plan's flight at that shift [m]."""


@dataclass(frozen=True)
class FlightReview:
    """The review of one flight, on the states checked.

    ``t_s`` ``(M,)`` review times; ``state`` ``(M, 4)``; ``active_pois`` the PoIs watched at
    each; ``margins`` every constraint's margin ``(M,)`` (positive = violated, the maximum over
    the watched PoIs); ``poi_margins[(poi, name)]`` the visibility margins of each PoI alone;
    ``reference`` ``(M, 4)`` the plan's flight at each time (``None`` without a plan);
    ``plan_path`` ``(K, 4)`` the plan's flight sampled at 20 Hz.
    """

    scenario: Scenario
    flown: Flown
    t_s: np.ndarray
    state: np.ndarray
    active_pois: tuple[tuple[str, ...], ...]
    margins: dict[str, np.ndarray]
    poi_margins: dict[tuple[str, str], np.ndarray]
    losses: tuple[Breach, ...]
    violations: tuple[Breach, ...]
    """Breaches of collision, standoff and workspace."""
    reference: np.ndarray | None
    plan_path: np.ndarray | None
    alignment: Alignment | None
    window_how: str
    fit: FlightFit | None

    @property
    def in_view(self) -> bool:
        """Every watched PoI stayed in view on every state checked."""
        return not self.losses

    @property
    def attitude(self) -> bool:
        return self.flown.quat_xyzw is not None

    @property
    def tracking_error_m(self) -> np.ndarray | None:
        return None if self.reference is None else np.linalg.norm(self.state[:, :3] - self.reference[:, :3], axis=1)

    @property
    def yaw_error_rad(self) -> np.ndarray | None:
        return None if self.reference is None else np.abs(wrap_angle_batch(self.state[:, 3] - self.reference[:, 3]))

    @property
    def tracking(self) -> dict[str, float]:
        """Position (m) and yaw (deg) errors against the plan: max, 95th percentile, rms."""
        e, yaw = self.tracking_error_m, self.yaw_error_rad
        if e is None or yaw is None:
            return {}
        yaw_deg = np.degrees(yaw)
        return {"max_m": float(e.max()), "p95_m": float(np.percentile(e, 95)), "rms_m": float(np.sqrt(np.mean(e**2))),
                "yaw_max_deg": float(yaw_deg.max()), "yaw_p95_deg": float(np.percentile(yaw_deg, 95))}

    @property
    def worst_margins(self) -> dict[str, float]:
        """The worst margin of each constraint that applied (positive = violated)."""
        return {name: float(values.max()) for name, values in self.margins.items() if np.isfinite(values).any()}


def breaches(t_s: np.ndarray, margin: np.ndarray, constraint: str, poi: str | None) -> list[Breach]:
    """Each run of consecutive samples of ``margin`` ``(M,)`` above :data:`VIOLATION_TOL`."""
    bad = np.asarray(margin) > VIOLATION_TOL
    edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    found = []
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        worst = a + int(np.argmax(margin[a:b]))
        ongoing = b == len(t_s)
        found.append(Breach(constraint, poi, float(t_s[a]), float(t_s[b - 1] if ongoing else t_s[b]),
                            float(margin[worst]), float(t_s[worst]), bool(ongoing)))
    return found


def _plan_positions(fit: FlightFit, u_s: np.ndarray) -> np.ndarray:
    return fit.poly.evaluate(np.clip(u_s, 0.0, fit.poly.duration_s))


def align_plan(t_s: np.ndarray, p_scn: np.ndarray, fit: FlightFit) -> tuple[float, float]:
    """The review time [s] of the plan's start that puts the fit closest to the flown positions
    (least squares), and the rms distance there [m]; the fit must lie within the log."""
    duration = fit.poly.duration_s
    if t_s[-1] - t_s[0] < duration:
        raise LogError(f"the log ({t_s[-1] - t_s[0]:.2f} s) is shorter than the plan's flight ({duration:.2f} s): "
                       "give the plan's start with --plan-start", "--plan")
    u = np.linspace(0.0, duration, max(2, math.ceil(duration * 50.0) + 1))
    ref = fit.poly.evaluate(u)[:, :3]

    def cost(shifts: np.ndarray) -> np.ndarray:
        when = shifts[:, None] + u[None, :]
        flown = np.stack([np.interp(when, t_s, p_scn[:, a]) for a in range(3)], axis=-1)
        return np.mean(np.sum((flown - ref) ** 2, axis=-1), axis=1)

    step = float(np.median(np.diff(t_s)))
    shifts = np.arange(t_s[0], t_s[-1] - duration + 0.5 * step, step)
    costs = np.concatenate([cost(chunk) for chunk in np.array_split(shifts, max(1, len(shifts) // 256))])
    best = int(np.argmin(costs))
    lo, hi = shifts[max(best - 1, 0)], shifts[min(best + 1, len(shifts) - 1)]
    # Golden-section search between the grid's neighbours of the best shift.
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    while hi - lo > 1e-3:
        a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
        ca, cb = cost(np.array([a, b]))
        lo, hi = (lo, b) if ca <= cb else (a, hi)
    shift = 0.5 * (lo + hi)
    return shift, float(math.sqrt(cost(np.array([shift]))[0]))


def _legs_watched(scn: Scenario, state: np.ndarray) -> tuple[tuple[str, ...], ...]:
    """The PoIs of the mission's leg each state flies (a leg ends at its goal, reached)."""
    legs = scn.segments()
    tolerance_m = scn.planner.goal_tolerance[0]
    watched, k = [], 0
    for p in state[:, :3]:
        watched.append(tuple(legs[k].pois))
        if k < len(legs) - 1 and np.linalg.norm(p - np.asarray(legs[k].goal[:3])) <= tolerance_m:
            k += 1
    return tuple(watched)


def _near(state: np.ndarray, target: Sequence[float], tolerance_m: float) -> np.ndarray:
    return np.flatnonzero(np.linalg.norm(state[:, :3] - np.asarray(target[:3]), axis=1) <= tolerance_m)


def _margins(scn: Scenario, state: np.ndarray, quat: np.ndarray | None,
             active: Sequence[Sequence[str]]) -> dict[str, np.ndarray]:
    """``visplan fly``'s margins of the flown states: the level camera's FoV renamed ``*_level``
    and, with the attitude, the tilted camera's."""
    margins = {f"{name}_level" if name in CAMERA_MARGINS else name: values
               for name, values in trajectory_margins(scn, state, [list(a) for a in active]).items()}
    if quat is not None:
        margins.update(camera_margins(scn, state[:, :3], quat, active)[0])
    return margins


def review_flight(scn: Scenario, flown: Flown, plan: Trajectory | None = None,
                  options: ReviewOptions = ReviewOptions()) -> FlightReview:
    """Re-check ``flown`` against ``scn`` (and compare it with ``plan``, a ``visplan run``
    trajectory, the one exported and flown); ``LogError`` when the log cannot be matched."""
    t_all, state_all = flown.t_s, flown.state
    fit = alignment = None
    if plan is not None:
        unknown = sorted({p for ids in plan.active_pois for p in ids} - set(scn.poi_ids))
        if unknown:
            raise LogError(f"watches PoI(s) {', '.join(unknown)} that the scenario does not hold", "--plan")
        try:
            fit = fit_trajectory(plan, options.fit)
        except ValueError as err:
            raise LogError(f"cannot be fitted as the export fits it: {err}", "--plan") from None
        if options.plan_start_s is None:
            start, rms = align_plan(t_all, state_all[:, :3], fit)
            how = "least squares over the time shift"
        else:
            start = options.plan_start_s
            u = np.clip(t_all - start, 0.0, fit.poly.duration_s)
            inside = (t_all >= start) & (t_all <= start + fit.poly.duration_s)
            if not inside.any():
                raise LogError(f"the plan's flight ({fit.poly.duration_s:.2f} s from {start:g} s) misses the log "
                               f"({t_all[0]:.2f} s to {t_all[-1]:.2f} s)", "--plan-start")
            error = state_all[inside, :3] - _plan_positions(fit, u[inside])[:, :3]
            rms = float(np.sqrt(np.mean(np.sum(error**2, axis=1))))
            how = "given"
        if rms > WRONG_PLAN_M:
            raise LogError(f"{flown.log.source}: the flown path is {rms:.2f} m (rms) from the plan at the best time "
                           "shift: another flight, or another frame? (--offset, --yaw, --plan-start)")
        alignment = Alignment(start, how, rms)
        window = (start, start + fit.poly.duration_s + options.hold_s)
        window_how = f"from the plan's start to {options.hold_s:g} s after its end"
    else:
        tolerance_m = scn.planner.goal_tolerance[0]
        at_start, at_goal = _near(state_all, scn.start, tolerance_m), _near(state_all, scn.segments()[-1].goal,
                                                                              tolerance_m)
        first = int(at_start[0]) if at_start.size else 0
        reached = bool(at_goal.size) and at_goal[-1] >= first
        last = int(at_goal[-1]) if reached else len(t_all) - 1
        window = (float(t_all[first]), float(t_all[last]))
        window_how = (("from the first sample at the scenario's start" if at_start.size else "from the log's start")
                      + (" to the last at its goal" if reached else " to the log's end"))
    if options.window_s is not None:
        window, window_how = options.window_s, "given"
    rows = np.flatnonzero((t_all >= window[0] - 1e-9) & (t_all <= window[1] + 1e-9))
    if rows.size < 2:
        raise LogError(f"fewer than two samples between {window[0]:.2f} s and {window[1]:.2f} s to check",
                       "--window" if options.window_s is not None else None)
    t_s, state = t_all[rows], state_all[rows]
    quat = None if flown.quat_xyzw is None else flown.quat_xyzw[rows]
    reference = plan_path = None
    if fit is not None and plan is not None and alignment is not None:
        u = np.clip(t_s - alignment.plan_start_s, 0.0, fit.poly.duration_s)
        reference = fit.poly.evaluate(u)
        steps = PlanSamples.from_arrays(plan.t, plan.state).step_index(fit.retiming.plan_time(u))
        active = tuple(tuple(plan.active_pois[int(k)]) for k in steps)
        plan_path = fit.poly.evaluate(np.linspace(0.0, fit.poly.duration_s,
                                                  max(2, math.ceil(fit.poly.duration_s * 20.0) + 1)))
    else:
        active = _legs_watched(scn, state)
    margins = _margins(scn, state, quat, active)
    poi_margins: dict[tuple[str, str], np.ndarray] = {}
    for poi in scn.pois:
        alone = [(poi.id,) if poi.id in ids else () for ids in active]
        if any(alone):
            poi_margins.update({(poi.id, name): values for name, values in _margins(scn, state, quat, alone).items()
                                if name in VISIBILITY})
    losses = sorted((b for (poi, name), values in poi_margins.items() for b in breaches(t_s, values, name, poi)),
                    key=lambda b: (b.start_s, b.poi or "", VISIBILITY.index(b.constraint)))
    violations = sorted((b for name in SAFETY for b in breaches(t_s, margins[name], name, None)),
                        key=lambda b: (b.start_s, b.constraint))
    return FlightReview(scn, flown, t_s, state, active, margins, poi_margins, tuple(losses), tuple(violations),
                        reference, plan_path, alignment, window_how, fit)
