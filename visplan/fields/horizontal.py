"""Horizontal FoV: the yaw window, the diffeomorphism ``phi`` and the barrier (eqs. 7-13).

The window of admissible yaws at a planar position is the intersection over the watched PoIs of
``[beta_i - ah, beta_i + ah]``, with ``beta_i = atan2(y_i - y, x_i - x)`` the bearing from the
robot to PoI i (docs/method.md: eq. (8) as printed is off by pi). ``xi = (psi - f_lo) / (f_hi - f_lo)``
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
    """Vectorised :func:`yaw_window` over states ``(N, >=4)``; gradients are ``(N, 2)``.
    Loops over the (few) PoIs so that every array stays one-dimensional."""
    n = len(Y)
    psi = Y[:, 3]
    f_lo = np.full(n, -np.inf)
    f_hi = np.full(n, np.inf)
    lo_x = lo_y = hi_x = hi_y = np.zeros(n)
    for x_l, y_l in np.asarray(pois_xy, dtype=float).reshape(-1, 2):
        dx = x_l - Y[:, 0]
        dy = y_l - Y[:, 1]
        r2 = dx * dx + dy * dy
        beta = psi + wrap_angle_batch(np.arctan2(dy, dx) - psi)
        take_lo = beta - half_fov_h > f_lo
        take_hi = beta + half_fov_h < f_hi
        f_lo = np.where(take_lo, beta - half_fov_h, f_lo)
        f_hi = np.where(take_hi, beta + half_fov_h, f_hi)
        gx = dy / r2
        gy = -dx / r2
        lo_x = np.where(take_lo, gx, lo_x)
        lo_y = np.where(take_lo, gy, lo_y)
        hi_x = np.where(take_hi, gx, hi_x)
        hi_y = np.where(take_hi, gy, hi_y)
    return f_lo, f_hi, np.stack([lo_x, lo_y], axis=-1), np.stack([hi_x, hi_y], axis=-1)


def vertical_pairs(pois_xyz, half_fov_v: float) -> list[tuple[float, float, float]]:
    """``(m_x, m_y, D)`` for every pair of PoIs at different heights: the midpoint of their
    floor positions and ``D = |z_i - z_j| / tan(av)`` (docs/method.md, "Several PoIs")."""
    tan_v = math.tan(half_fov_v)
    pairs = []
    for i in range(len(pois_xyz)):
        for j in range(i + 1, len(pois_xyz)):
            d = abs(pois_xyz[i][2] - pois_xyz[j][2]) / tan_v
            if d > 0.0:
                pairs.append((0.5 * (pois_xyz[i][0] + pois_xyz[j][0]), 0.5 * (pois_xyz[i][1] + pois_xyz[j][1]), d))
    return pairs


def joint_window(x: float, y: float, psi: float, f_lo, f_hi, grad_lo, grad_hi, pairs):
    """The yaw window narrowed to the yaws at which every pair of PoIs shares a height band.

    A pair is compatible at yaw ``psi`` iff ``2 |m - p| cos(psi - gamma) >= D`` (``gamma`` the
    bearing to the midpoint ``m``): an interval ``gamma -+ acos(D / (2 |m - p|))``. Keeping the
    yaw inside it keeps the intersected height band non-empty, which the vertical law needs.
    Returns the narrowed ``(f_lo, f_hi, grad_lo, grad_hi)``; empty (``f_hi <= f_lo``) inside a
    pair's conflict disc.
    """
    for m_x, m_y, d in pairs:
        dx = m_x - x
        dy = m_y - y
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        u = d / (2.0 * r) if r > 0.0 else math.inf
        if u >= 1.0:
            return f_lo, f_lo, grad_lo, grad_lo
        gamma = psi + wrap_angle(math.atan2(dy, dx) - psi)
        half = math.acos(u)
        g_gamma = (dy / r2, -dx / r2)
        # d acos(u) / dp = -du/dp / sqrt(1 - u^2), du/dp = u (m - p) / r^2.
        k = -u / (r2 * math.sqrt(1.0 - u * u))
        g_half = (k * dx, k * dy)
        if gamma - half > f_lo:
            f_lo = gamma - half
            grad_lo = (g_gamma[0] - g_half[0], g_gamma[1] - g_half[1])
        if gamma + half < f_hi:
            f_hi = gamma + half
            grad_hi = (g_gamma[0] + g_half[0], g_gamma[1] + g_half[1])
    return f_lo, f_hi, grad_lo, grad_hi


def joint_window_batch(Y: np.ndarray, f_lo, f_hi, grad_lo, grad_hi, pairs):
    """Vectorised :func:`joint_window`."""
    f_lo, f_hi = f_lo.copy(), f_hi.copy()
    grad_lo, grad_hi = grad_lo.copy(), grad_hi.copy()
    for m_x, m_y, d in pairs:
        dx = m_x - Y[:, 0]
        dy = m_y - Y[:, 1]
        r2 = dx * dx + dy * dy
        r = np.sqrt(r2)
        u = np.where(r > 0.0, d / (2.0 * np.where(r > 0.0, r, 1.0)), np.inf)
        conflict = u >= 1.0
        us = np.where(conflict, 0.0, u)
        gamma = Y[:, 3] + wrap_angle_batch(np.arctan2(dy, dx) - Y[:, 3])
        half = np.arccos(us)
        safe_r2 = np.where(r2 > 0.0, r2, 1.0)
        g_gamma = np.stack([dy / safe_r2, -dx / safe_r2], axis=-1)
        k = -us / (safe_r2 * np.sqrt(1.0 - us * us))
        g_half = np.stack([k * dx, k * dy], axis=-1)
        lower = gamma - half
        upper = gamma + half
        take_lo = lower > f_lo
        take_hi = upper < f_hi
        f_lo = np.where(take_lo, lower, f_lo)
        grad_lo = np.where(take_lo[:, None], g_gamma - g_half, grad_lo)
        f_hi = np.where(take_hi, upper, f_hi)
        grad_hi = np.where(take_hi[:, None], g_gamma + g_half, grad_hi)
        f_hi = np.where(conflict, f_lo, f_hi)
    return f_lo, f_hi, grad_lo, grad_hi
