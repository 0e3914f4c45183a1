"""Piecewise polynomials of degree 7 and their constrained least-squares fit.

The Crazyflie's high-level commander flies a trajectory as consecutive pieces; each piece is
four polynomials (x, y, z in m, yaw in rad) of degree 7 in the piece's local time
``tau in [0, duration]`` (s), coefficients in ascending powers. This module holds that
representation, a fit of it to a target signal with continuity and rest enforced exactly
(least squares with equality constraints, solved through the KKT system), and the smooth
retiming that lets a single-integrator plan, which starts at full speed, begin and end at rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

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
            raise ValueError(
                f"coeffs must be (P, {N_AXES}, {N_COEFFS}) for P = {durations.size} durations, "
                f"got {coeffs.shape}"
            )
        if durations.size == 0 or not np.all(durations > 0.0):
            raise ValueError("a piecewise polynomial needs at least one piece, each of positive duration")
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

    def split(self, max_pieces: int) -> tuple[PiecewisePoly, ...]:
        """Consecutive parts of at most ``max_pieces`` pieces each, in flight order."""
        return tuple(
            PiecewisePoly(self.durations_s[i : i + max_pieces], self.coeffs[i : i + max_pieces])
            for i in range(0, self.n_pieces, max_pieces)
        )


def fit_piecewise(
    target: Callable[[np.ndarray], np.ndarray],
    t_breaks_s: np.ndarray,
    continuity: int = 3,
    samples_per_s: float = 100.0,
) -> PiecewisePoly:
    """Least-squares fit of ``target`` with pieces between ``t_breaks_s``, at rest at both ends.

    ``target(t_s (N,)) -> (N, 4)`` is the signal to follow. The fit minimises the integral of
    the squared error (sampled per piece, at least 16 samples and ``samples_per_s`` each) subject
    to, exactly: derivatives of orders 0..``continuity`` equal across every joint, the end
    values equal to ``target`` at the first and last break, and derivatives 1..``continuity``
    zero at both ends. Each piece is solved in normalised time ``u = tau / duration`` and
    converted back, which keeps the KKT matrix well conditioned whatever the durations.
    """
    t_breaks_s = np.asarray(t_breaks_s, dtype=float)
    durations = np.diff(t_breaks_s)
    n_pieces = durations.size
    n_vars = N_COEFFS * n_pieces
    n_cons = (continuity + 1) * (n_pieces + 1)
    if n_cons > n_vars:
        raise ValueError(f"C{continuity} rest-to-rest needs at least {continuity + 1} pieces' freedom")

    gram = np.zeros((n_vars, n_vars))
    rhs = np.zeros((n_vars, N_AXES))
    for p in range(n_pieces):
        n_samples = max(16, math.ceil(durations[p] * samples_per_s))
        u = (np.arange(n_samples) + 0.5) / n_samples
        rows = _basis(u, 0)
        weight = durations[p] / n_samples
        block = slice(N_COEFFS * p, N_COEFFS * (p + 1))
        gram[block, block] = 2.0 * weight * rows.T @ rows
        rhs[block] = 2.0 * weight * rows.T @ target(t_breaks_s[p] + u * durations[p])

    cons = np.zeros((n_cons, n_vars))
    cons_rhs = np.zeros((n_cons, N_AXES))
    ends = target(t_breaks_s[[0, -1]])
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
        cons[row, :N_COEFFS] = at_start
        cons_rhs[row] = ends[0] if order == 0 else 0.0
        row += 1
        cons[row, n_vars - N_COEFFS :] = at_end
        cons_rhs[row] = ends[1] if order == 0 else 0.0
        row += 1

    kkt = np.block([[gram, cons.T], [cons, np.zeros((n_cons, n_cons))]])
    solution = np.linalg.solve(kkt, np.vstack([rhs, cons_rhs]))[:n_vars]
    coeffs_u = solution.reshape(n_pieces, N_COEFFS, N_AXES).transpose(0, 2, 1)
    k = np.arange(N_COEFFS)
    coeffs_t = coeffs_u / durations[:, None, None] ** k
    return PiecewisePoly(durations, coeffs_t)


def _smootherstep_integral(x: np.ndarray) -> np.ndarray:
    """Integral from 0 to ``x`` of ``6x^5 - 15x^4 + 10x^3`` (0 at 0, 1/2 at 1)."""
    return x**6 - 3.0 * x**5 + 2.5 * x**4


@dataclass(frozen=True)
class Retiming:
    """A monotone clock ``sigma(t)`` mapping flight time to plan time, at rest at both ends.

    The plan's clock rate ``d sigma / dt`` rises from 0 to ``1 / slowdown`` over ``ramp_s``
    along a quintic smootherstep (so the rate's first two derivatives vanish at the ends too),
    stays there, and falls back to 0 over the last ``ramp_s``. Each ramp costs ``ramp_s / 2``
    of extra time: the flight lasts ``slowdown * plan_duration_s + ramp_s``. Following the plan
    on this clock keeps its path and its yaw along the path, and slows every speed by at least
    ``slowdown``.
    """

    plan_duration_s: float
    slowdown: float
    ramp_s: float

    @classmethod
    def make(cls, plan_duration_s: float, slowdown: float, ramp_s: float) -> Retiming:
        """The retiming, with the ramp shortened when the plan is too short for two ramps."""
        if plan_duration_s <= 0.0 or slowdown < 1.0 or ramp_s <= 0.0:
            raise ValueError("need a positive plan duration and ramp, and a slowdown >= 1")
        return cls(plan_duration_s, slowdown, min(ramp_s, slowdown * plan_duration_s))

    @property
    def duration_s(self) -> float:
        return self.slowdown * self.plan_duration_s + self.ramp_s

    def plan_time(self, t_s: np.ndarray) -> np.ndarray:
        """``sigma(t)`` (s of plan time) at flight times ``t_s`` ``(N,)``, clipped to the flight."""
        t_s = np.clip(np.asarray(t_s, dtype=float), 0.0, self.duration_s)
        ramp, rate = self.ramp_s, 1.0 / self.slowdown
        head = rate * ramp * _smootherstep_integral(np.clip(t_s / ramp, 0.0, 1.0))
        middle = rate * np.clip(t_s - ramp, 0.0, self.duration_s - 2.0 * ramp)
        from_end = np.clip((self.duration_s - t_s) / ramp, 0.0, 1.0)
        tail = rate * ramp * (0.5 - _smootherstep_integral(from_end))
        return head + middle + tail

    def flight_time(self, sigma_s: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`plan_time`, to well under a millisecond (for placing breaks)."""
        grid = np.linspace(0.0, self.duration_s, max(2, math.ceil(self.duration_s * 1e4)) + 1)
        return np.interp(sigma_s, self.plan_time(grid), grid)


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
            raise ValueError(f"need t (M,) and state (M, 4) with M >= 2, got {t_s.shape} and {states.shape}")
        if not np.all(np.diff(t_s) > 0.0):
            raise ValueError("trajectory times must increase")
        states[:, 3] = np.unwrap(states[:, 3])
        return cls(t_s - t_s[0], states)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def at(self, sigma_s: np.ndarray) -> np.ndarray:
        """States ``(N, 4)`` at plan times ``sigma_s`` ``(N,)``, linearly interpolated."""
        sigma_s = np.asarray(sigma_s, dtype=float)
        return np.stack([np.interp(sigma_s, self.t_s, self.states[:, a]) for a in range(N_AXES)], axis=-1)

    def step_index(self, sigma_s: np.ndarray) -> np.ndarray:
        """Index of the plan step that contains each plan time (for its active PoIs)."""
        return np.clip(np.searchsorted(self.t_s, sigma_s, side="right") - 1, 0, self.t_s.size - 1)
