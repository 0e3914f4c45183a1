"""Piecewise polynomials of degree 7 and their constrained least-squares fit.

The Crazyflie's high-level commander flies a trajectory as consecutive pieces; each piece is
four polynomials (x, y, z in m, yaw in rad) of degree 7 in the piece's local time
``tau in [0, duration]`` (s), coefficients in ascending powers. This module holds that
representation, a fit of it to a target signal with continuity and rests enforced exactly
(least squares with equality constraints, solved through the KKT system), and the smooth
retiming that lets a single-integrator plan, which starts at full speed and whose velocity
jumps at a mission's waypoints, begin, end and turn sharply at rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from visplan.errors import VisplanError

N_COEFFS = 8
"""Coefficients per axis and piece: the firmware's polynomials are of degree 7."""

N_AXES = 4
"""x, y, z (m) and yaw (rad)."""


def _derivative_factors(order: int) -> np.ndarray:
    """``k! / (k - order)!`` for k = 0..7 (zero where ``k < order``): d^order/du^order of u^k."""
    k = np.arange(N_COEFFS)
    factors = np.ones(N_COEFFS)
    for j in range(order):
        factors = factors * (k - j)
    return np.where(k >= order, factors, 0.0)


def _basis(u: np.ndarray, order: int) -> np.ndarray:
    """Rows ``d^order/du^order [u^0 .. u^7]`` at ``u`` ``(N,)`` -> ``(N, 8)``."""
    k = np.arange(N_COEFFS)
    powers = np.clip(k - order, 0, None)
    return _derivative_factors(order) * np.asarray(u, dtype=float)[:, None] ** powers


@dataclass(frozen=True)
class PiecewisePoly:
    """Consecutive 4-D polynomial pieces, as Crazyswarm2's CSV and cflib's ``Poly4D`` hold them.

    ``durations_s``: ``(P,)`` piece durations (s); ``coeffs``: ``(P, 4, 8)``, axis order
    x, y, z, yaw, ascending powers of the piece's local time in seconds.
    """

    durations_s: np.ndarray
    coeffs: np.ndarray

    def __post_init__(self) -> None:
        durations = np.asarray(self.durations_s, dtype=float)
        coeffs = np.asarray(self.coeffs, dtype=float)
        if durations.ndim != 1 or coeffs.shape != (durations.size, N_AXES, N_COEFFS):
            raise VisplanError(
                f"coeffs must be (P, {N_AXES}, {N_COEFFS}) for P = {durations.size} durations, "
                f"got {coeffs.shape}"
            )
        if durations.size == 0 or not np.all(durations > 0.0):
            raise VisplanError("a piecewise polynomial needs at least one piece, each of positive duration")
        object.__setattr__(self, "durations_s", durations)
        object.__setattr__(self, "coeffs", coeffs)

    @property
    def n_pieces(self) -> int:
        return int(self.durations_s.size)

    @property
    def t_breaks_s(self) -> np.ndarray:
        """``(P + 1,)`` start times of the pieces and the end time (s)."""
        return np.concatenate([[0.0], np.cumsum(self.durations_s)])

    @property
    def duration_s(self) -> float:
        return float(np.sum(self.durations_s))

    def evaluate(self, t_s: np.ndarray, order: int = 0) -> np.ndarray:
        """Value (``order`` 0) or time derivative at times ``t_s`` ``(N,)`` -> ``(N, 4)``.

        Times outside ``[0, duration]`` extend the first or last piece.
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        breaks = self.t_breaks_s
        piece = np.clip(np.searchsorted(breaks, t_s, side="right") - 1, 0, self.n_pieces - 1)
        tau = t_s - breaks[piece]
        rows = _basis(tau, order)
        return np.einsum("nk,nak->na", rows, self.coeffs[piece])

    def part(self, start: int, stop: int) -> PiecewisePoly:
        """Pieces ``start .. stop - 1``, one piece halved when that would be all (exactly: the
        second half is the same polynomial re-expanded about its mid-time), so that no part is
        a one-row CSV, which Crazyswarm2's reader cannot read."""
        durations, coeffs = self.durations_s[start:stop], self.coeffs[start:stop]
        if durations.size != 1:
            return PiecewisePoly(durations, coeffs)
        half = 0.5 * durations[0]
        k = np.arange(N_COEFFS)
        # Taylor shift: q_j = sum_i c_i binom(i, j) half^(i - j).
        binom = np.array([[math.comb(i, j) for i in k] for j in k], dtype=float)
        shift = binom * half ** np.clip(k[None, :] - k[:, None], 0, None)
        second = np.einsum("ji,ai->aj", shift, coeffs[0])
        return PiecewisePoly(np.array([half, half]), np.stack([coeffs[0], second]))


def fit_piecewise(
    target: Callable[[np.ndarray], np.ndarray],
    t_breaks_s: np.ndarray,
    continuity: int = 3,
    rest_breaks: np.ndarray | tuple[int, ...] = (),
    samples_per_s: float = 100.0,
) -> PiecewisePoly:
    """Least-squares fit of ``target`` with pieces between ``t_breaks_s``, at rest at both ends.

    ``target(t_s (N,)) -> (N, 4)`` is the signal to follow. The fit minimises the integral of
    the squared error (sampled per piece, at least 16 samples and ``samples_per_s`` each) subject
    to, exactly: derivatives of orders 0..``continuity`` equal across every joint; at the first
    and last break and at the interior breaks ``rest_breaks`` (indices into ``t_breaks_s``), the
    value of ``target`` and derivatives 1..``continuity`` zero. Each piece is solved in
    normalised time ``u = tau / duration`` and converted back, which keeps the system well
    conditioned whatever the durations.
    """
    t_breaks_s = np.asarray(t_breaks_s, dtype=float)
    durations = np.diff(t_breaks_s)
    n_pieces = durations.size
    rest = sorted({0, n_pieces, *(int(i) for i in rest_breaks)})
    n_vars = N_COEFFS * n_pieces
    n_cons = (continuity + 1) * (n_pieces - 1) + (continuity + 1) * len(rest)
    if n_cons > n_vars:
        raise VisplanError(f"C{continuity} with {len(rest)} rests leaves no freedom to {n_pieces} pieces")

    gram = np.zeros((n_pieces, N_COEFFS, N_COEFFS))
    rhs = np.zeros((n_pieces, N_COEFFS, N_AXES))
    for p in range(n_pieces):
        n_samples = max(16, math.ceil(durations[p] * samples_per_s))
        u = (np.arange(n_samples) + 0.5) / n_samples
        rows = _basis(u, 0)
        weight = durations[p] / n_samples
        gram[p] = weight * rows.T @ rows
        rhs[p] = weight * rows.T @ target(t_breaks_s[p] + u * durations[p])

    cons = np.zeros((n_cons, n_vars))
    cons_rhs = np.zeros((n_cons, N_AXES))
    rest_values = target(t_breaks_s[rest])
    row = 0
    for order in range(continuity + 1):
        at_start = _basis(np.zeros(1), order)[0]
        at_end = _basis(np.ones(1), order)[0]
        # Rows scaled by the shorter duration^order so every order weighs alike in the solve.
        for p in range(n_pieces - 1):
            scale = min(durations[p], durations[p + 1]) ** order
            cons[row, N_COEFFS * p : N_COEFFS * (p + 1)] = at_end * scale / durations[p] ** order
            cons[row, N_COEFFS * (p + 1) : N_COEFFS * (p + 2)] = -at_start * scale / durations[p + 1] ** order
            row += 1
        # A rest is pinned on the piece that starts there (the last break: the piece ending there).
        for value, i in zip(rest_values, rest):
            p, basis = (i, at_start) if i < n_pieces else (n_pieces - 1, at_end)
            cons[row, N_COEFFS * p : N_COEFFS * (p + 1)] = basis
            cons_rhs[row] = value if order == 0 else 0.0
            row += 1

    # KKT system [[G, C^T], [C, 0]] [a; lambda] = [r; d] by its Schur complement: G is block
    # diagonal (one 8 x 8 Gram matrix per piece), so G^-1 costs P small solves and only the
    # constraints' system is dense, several times smaller than the whole KKT matrix.
    g_inv_r = np.linalg.solve(gram, rhs)
    g_inv_ct = np.linalg.solve(gram, cons.T.reshape(n_pieces, N_COEFFS, n_cons))
    schur = cons @ g_inv_ct.reshape(n_vars, n_cons)
    multipliers = np.linalg.solve(schur, cons @ g_inv_r.reshape(n_vars, N_AXES) - cons_rhs)
    solution = g_inv_r - np.einsum("pkm,ma->pka", g_inv_ct, multipliers)
    # The Schur complement squares the conditioning: one projection step back onto the
    # constraints makes continuity and rest hold to round-off again.
    residual = cons @ solution.reshape(n_vars, N_AXES) - cons_rhs
    solution = solution - np.einsum("pkm,ma->pka", g_inv_ct, np.linalg.solve(schur, residual))
    coeffs_u = solution.transpose(0, 2, 1)
    k = np.arange(N_COEFFS)
    coeffs_t = coeffs_u / durations[:, None, None] ** k
    return PiecewisePoly(durations, coeffs_t)


def _smootherstep_integral(x: np.ndarray) -> np.ndarray:
    """Integral from 0 to ``x`` of ``6x^5 - 15x^4 + 10x^3`` (0 at 0, 1/2 at 1)."""
    return x**6 - 3.0 * x**5 + 2.5 * x**4


@dataclass(frozen=True)
class Retiming:
    """A monotone clock ``sigma(t)`` mapping flight time to plan time, at rest at every stop.

    The plan is cut at ``stops_s`` (plan times: 0, the plan's sharp turns, its end) into legs,
    each flown ``slowdowns[k]`` times slower than planned. On each leg the plan's clock rate
    ``d sigma / dt`` rises from 0 to ``1 / slowdown`` along a quintic smootherstep over
    its ramp (``ramps_s[k]``; so the rate's first two derivatives vanish at rest too), stays
    there, and falls back to 0 over the last ramp. A ramp costs half its duration of extra time:
    a leg of plan length ``L`` lasts ``slowdown * L + ramp``; one too short to cruise
    (``slowdown * L < ramp``) ramps up over half of that and down over the other half. Following the plan on this clock keeps its path and its yaw along the path, slows
    every speed of a leg by at least its slowdown (accelerations by its square), and turns a
    sharp turn of the plan, where a single integrator's velocity jumps, into a smooth stop and
    start.
    """

    stops_s: tuple[float, ...]
    slowdowns: tuple[float, ...]
    """One slowdown (>= 1) per leg."""
    ramps_s: tuple[float, ...]
    """One ramp duration (s) per leg."""

    @classmethod
    def make(
        cls, stops_s: Sequence[float] | np.ndarray, slowdown: float | Sequence[float],
        ramp_s: float | Sequence[float],
    ) -> Retiming:
        """The retiming through the plan times ``stops_s`` (first 0, last the plan's duration);
        ``slowdown`` and ``ramp_s``: one for every leg, or one per leg."""
        stops = tuple(float(v) for v in stops_s)
        if len(stops) < 2 or stops[0] != 0.0 or not all(b > a for a, b in zip(stops, stops[1:])):
            raise VisplanError(f"stops must increase from 0, got {stops}")
        per_leg = np.broadcast_to(np.asarray(slowdown, dtype=float), (len(stops) - 1,))
        ramps = np.broadcast_to(np.asarray(ramp_s, dtype=float), (len(stops) - 1,))
        if np.any(per_leg < 1.0) or np.any(ramps <= 0.0):
            raise VisplanError("need positive ramps and slowdowns >= 1")
        return cls(stops, tuple(float(v) for v in per_leg), tuple(float(v) for v in ramps))

    @property
    def slowdown(self) -> float:
        """The largest slowdown of any leg."""
        return max(self.slowdowns)

    @property
    def plan_duration_s(self) -> float:
        return self.stops_s[-1]

    @property
    def _legs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per leg: plan length, clock rate while cruising, ramp and flight duration (s).

        A leg lasts ``slowdown * L + ramp`` whatever its length. One shorter than its ramps
        (``slowdown * L < ramp``) never cruises: its clock speeds up over half of it and slows
        down over the other half, to a peak rate below ``1 / slowdown`` that still covers ``L``.
        """
        length = np.diff(self.stops_s)
        slowdown = np.asarray(self.slowdowns)
        duration = slowdown * length + np.asarray(self.ramps_s)
        ramp = np.minimum(self.ramps_s, 0.5 * duration)
        # A ramp covers half of what cruising would over its time: L = rate (duration - ramp).
        return length, length / (duration - ramp), ramp, duration

    @property
    def flight_stops_s(self) -> np.ndarray:
        """Flight times ``(K + 1,)`` at which the flight is at rest."""
        return np.concatenate([[0.0], np.cumsum(self._legs[3])])

    @property
    def duration_s(self) -> float:
        return float(np.sum(self._legs[3]))

    def leg_of(self, t_s: np.ndarray) -> np.ndarray:
        """Index of the leg each flight time ``t_s`` ``(N,)`` lies in."""
        return np.clip(np.searchsorted(self.flight_stops_s, t_s, side="right") - 1, 0, len(self.slowdowns) - 1)

    def in_ramp(self, t_s: np.ndarray) -> np.ndarray:
        """Whether each flight time lies in a leg's speed-up or slow-down ramp."""
        _, _, ramp, duration = self._legs
        leg = self.leg_of(t_s)
        tau = np.asarray(t_s, dtype=float) - self.flight_stops_s[leg]
        return (tau < ramp[leg]) | (duration[leg] - tau < ramp[leg])

    def plan_time(self, t_s: np.ndarray) -> np.ndarray:
        """``sigma(t)`` (s of plan time) at flight times ``t_s`` ``(N,)``, clipped to the flight."""
        _, rate_all, ramp_all, duration_all = self._legs
        flight_stops = self.flight_stops_s
        t_s = np.clip(np.asarray(t_s, dtype=float), 0.0, flight_stops[-1])
        leg = self.leg_of(t_s)
        tau, ramp, duration = t_s - flight_stops[leg], ramp_all[leg], duration_all[leg]
        rate = rate_all[leg]
        head = rate * ramp * _smootherstep_integral(np.clip(tau / ramp, 0.0, 1.0))
        middle = rate * np.clip(tau - ramp, 0.0, duration - 2.0 * ramp)
        tail = rate * ramp * (0.5 - _smootherstep_integral(np.clip((duration - tau) / ramp, 0.0, 1.0)))
        return np.asarray(self.stops_s)[leg] + head + middle + tail

    def flight_time(self, sigma_s: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`plan_time` (bisection on the monotone clock, to 1e-12 s)."""
        sigma_s = np.clip(np.asarray(sigma_s, dtype=float), 0.0, self.plan_duration_s)
        lo = np.zeros_like(sigma_s)
        hi = np.full_like(sigma_s, self.duration_s)
        for _ in range(64):
            mid = 0.5 * (lo + hi)
            below = self.plan_time(mid) < sigma_s
            lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
        return 0.5 * (lo + hi)


@dataclass(frozen=True)
class PlanSamples:
    """A planned single-integrator run: ``t_s (M,)`` and ``states (M, 4)``, yaw unwrapped.

    Between steps the plan moves at constant input, so linear interpolation is exact.
    """

    t_s: np.ndarray
    states: np.ndarray

    @classmethod
    def from_arrays(cls, t_s: np.ndarray, states: np.ndarray) -> PlanSamples:
        """Samples from the trajectory file's arrays; yaw unwrapped (wrapped in the file)."""
        t_s = np.asarray(t_s, dtype=float)
        states = np.array(states, dtype=float)
        if t_s.ndim != 1 or t_s.size < 2 or states.shape != (t_s.size, N_AXES):
            raise VisplanError(f"need t (M,) and state (M, 4) with M >= 2, got {t_s.shape} and {states.shape}")
        if not np.all(np.diff(t_s) > 0.0):
            raise VisplanError("trajectory times must increase")
        states[:, 3] = np.unwrap(states[:, 3])
        return cls(t_s - t_s[0], states)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def at(self, sigma_s: np.ndarray) -> np.ndarray:
        """States ``(N, 4)`` at plan times ``sigma_s`` ``(N,)``, linearly interpolated."""
        sigma_s = np.asarray(sigma_s, dtype=float)
        return np.stack([np.interp(sigma_s, self.t_s, self.states[:, a]) for a in range(N_AXES)], axis=-1)

    def sharp_turns(
        self, input_bounds: np.ndarray, min_jump: float, min_leg_s: float, max_turns: int
    ) -> np.ndarray:
        """Plan times (s), increasing, where the velocity jumps by more than ``min_jump``.

        The jump is ``max_i |w_i(after) - w_i(before)| / wbar_i`` between consecutive steps.
        The largest jumps are taken first, at most ``max_turns``, each at least ``min_leg_s``
        from the ends and from the turns already taken, so every leg has room to start and stop.
        """
        velocity = np.diff(self.states, axis=0) / np.diff(self.t_s)[:, None]
        jump = np.max(np.abs(np.diff(velocity, axis=0)) / np.asarray(input_bounds, dtype=float), axis=1)
        taken = [0.0, self.duration_s]
        for k in np.argsort(-jump, kind="stable"):
            if jump[k] <= min_jump or len(taken) - 2 >= max_turns:
                break
            t = float(self.t_s[k + 1])
            if min(abs(t - other) for other in taken) >= min_leg_s:
                taken.append(t)
        return np.sort(taken[2:])

    def step_index(self, sigma_s: np.ndarray) -> np.ndarray:
        """Index of the plan step that contains each plan time (for its active PoIs)."""
        return np.clip(np.searchsorted(self.t_s, sigma_s, side="right") - 1, 0, self.t_s.size - 1)
