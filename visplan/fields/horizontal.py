"""Horizontal FoV: the yaw window, the diffeomorphism ``phi`` and the barrier (eqs. 7-13).

The window of admissible yaws at a planar position is the intersection over the watched PoIs of
``[beta_i - ah, beta_i + ah]``, with ``beta_i = atan2(y_i - y, x_i - x)`` the bearing from the
robot to PoI i (METHOD.md: eq. (8) as printed is off by pi). ``xi = (psi - f_lo) / (f_hi - f_lo)``
places the yaw in that window; ``phi = [x, y, xi]`` has a lower-triangular Jacobian.

Each function has a scalar form (plain floats, for the per-step update) and a ``_batch`` form
over arrays; they compute the same values.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(angle_rad: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    wrapped = math.fmod(angle_rad + math.pi, TWO_PI)
    if wrapped <= 0.0:
        wrapped += TWO_PI
    return wrapped - math.pi


def wrap_angle_batch(angle_rad: np.ndarray) -> np.ndarray:
    """Vectorised :func:`wrap_angle`."""
    wrapped = np.fmod(angle_rad + math.pi, TWO_PI)
    wrapped = np.where(wrapped <= 0.0, wrapped + TWO_PI, wrapped)
    return wrapped - math.pi


def barrier(a: float, b: float, mu: float, chi: float) -> float:
    """Eq. (10): ``min(0, ((a-b+1)^2-(mu+1)^2)/((a-b+1)^2-(chi+1)^2))^2`` for ``a - b > chi``.

    Zero again for ``a - b <= chi`` (the printed formula's second branch); callers keep the
    state from stepping across ``chi`` (the guard of the CVF controller).
    """
    u2 = (a - b + 1.0) ** 2
    den = u2 - (chi + 1.0) ** 2
    if den <= 0.0:
        return 0.0
    ratio = (u2 - (mu + 1.0) ** 2) / den
    return ratio * ratio if ratio < 0.0 else 0.0


def barrier_slope(a: float, b: float, mu: float, chi: float) -> float:
    """``d barrier / d a`` (so ``d/d b = -barrier_slope``)."""
    u = a - b + 1.0
    u2 = u * u
    den = u2 - (chi + 1.0) ** 2
    if den <= 0.0:
        return 0.0
    num = u2 - (mu + 1.0) ** 2
    if num >= 0.0:
        return 0.0
    ratio = num / den
    # d ratio / d a = 2u (den - num) / den^2
    return 2.0 * ratio * (2.0 * u * ((mu + 1.0) ** 2 - (chi + 1.0) ** 2) / (den * den))


def barrier_slope_batch(a: np.ndarray, b, mu: float, chi: float) -> np.ndarray:
    """Vectorised :func:`barrier_slope`."""
    u = a - b + 1.0
    u2 = u * u
    den = u2 - (chi + 1.0) ** 2
    num = u2 - (mu + 1.0) ** 2
    active = (den > 0.0) & (num < 0.0)
    safe_den = np.where(active, den, 1.0)
    ratio = num / safe_den
    slope = 2.0 * ratio * (2.0 * u * ((mu + 1.0) ** 2 - (chi + 1.0) ** 2) / (safe_den * safe_den))
    return np.where(active, slope, 0.0)


def repulsion_slope(xi: float, mu: float, chi: float) -> float:
    """``dP_r/dxi`` of eq. (11), ``P_r = B(xi, 0) + B(1, xi)``."""
    return barrier_slope(xi, 0.0, mu, chi) - barrier_slope(1.0, xi, mu, chi)


def repulsion_slope_batch(xi: np.ndarray, mu: float, chi: float) -> np.ndarray:
    """Vectorised :func:`repulsion_slope`."""
    return barrier_slope_batch(xi, 0.0, mu, chi) - barrier_slope_batch(np.ones_like(xi), xi, mu, chi)


def yaw_window(x: float, y: float, psi: float, pois_xy, half_fov_h: float):
    """The yaw window at (x, y), unwrapped around ``psi``.

    Returns ``(f_lo, f_hi, grad_lo, grad_hi)``: bounds (rad) and their planar gradients
    ``(d/dx, d/dy)`` (the bearing gradients of the PoIs that set them). ``f_hi <= f_lo`` where the
    PoIs' bearings span more than ``2 ah`` (no yaw sees them all).
    """
    f_lo = -math.inf
    f_hi = math.inf
    grad_lo = grad_hi = (0.0, 0.0)
    for x_l, y_l in pois_xy:
        dx = x_l - x
        dy = y_l - y
        r2 = dx * dx + dy * dy
        beta = psi + wrap_angle(math.atan2(dy, dx) - psi)
        grad = (dy / r2, -dx / r2)
        if beta - half_fov_h > f_lo:
            f_lo = beta - half_fov_h
            grad_lo = grad
        if beta + half_fov_h < f_hi:
            f_hi = beta + half_fov_h
            grad_hi = grad
    return f_lo, f_hi, grad_lo, grad_hi


def yaw_window_batch(Y: np.ndarray, pois_xy: np.ndarray, half_fov_h: float):
    """Vectorised :func:`yaw_window` over states ``(N, >=4)``; gradients are ``(N, 2)``."""
    dx = pois_xy[None, :, 0] - Y[:, 0:1]
    dy = pois_xy[None, :, 1] - Y[:, 1:2]
    r2 = dx * dx + dy * dy
    psi = Y[:, 3:4]
    beta = psi + wrap_angle_batch(np.arctan2(dy, dx) - psi)
    i_lo = np.argmax(beta, axis=1)
    i_hi = np.argmin(beta, axis=1)
    rows = np.arange(len(Y))
    grad = np.stack([dy / r2, -dx / r2], axis=-1)
    return (
        beta[rows, i_lo] - half_fov_h,
        beta[rows, i_hi] + half_fov_h,
        grad[rows, i_lo],
        grad[rows, i_hi],
    )
