"""Vertical FoV: the admissible height band and the hybrid height law (eqs. 14-18).

For a fixed planar pose the heights that keep PoI i in the vertical FoV are
``z_i - tan(av) zc_i <= z <= z_i + tan(av) zc_i`` (docs/method.md: the paper's "by symmetry" is about
``z_i``), with ``zc_i`` the PoI's forward distance; the band is the intersection over the watched
PoIs and the workspace's floor and ceiling.

The hybrid law (17) follows the desired rate toward ``z_g`` (mode ``d_d``) unless the robot is
within ``delta`` of a bound and the desired rate would leave the band; then the rate slides along
the bound (modes ``d_m``): the directional derivative of the bound along the planar and yaw motion.
Choice where the paper is silent: the slide carries a restoring term ``kappa (m - eps_z)`` on the
margin ``m``, so that a discrete run does not drift through the bound's curvature and the margin
settles at ``eps_z`` at worst; where both bounds are within ``delta`` and their slides conflict
(the narrow tube), the rate tracks the band's centre instead of holding altitude, because a
shrinking tube cannot be held at a fixed height.
"""

from __future__ import annotations

import math

import numpy as np


def height_band(x: float, y: float, psi: float, pois_xyz, tan_v: float, z_floor: float, z_ceiling: float):
    """``(z_lo, z_hi, grad_lo, grad_hi)``: the band and the gradients of its bounds with respect
    to ``(x, y, psi)`` (zero where the floor or the ceiling is the bound)."""
    c = math.cos(psi)
    s = math.sin(psi)
    z_hi = z_ceiling
    z_lo = z_floor
    grad_hi = grad_lo = (0.0, 0.0, 0.0)
    for x_l, y_l, z_l in pois_xyz:
        dx = x_l - x
        dy = y_l - y
        zc = c * dx + s * dy
        # d zc / d(x, y, psi); d zc / d psi = -xc.
        g = (-c * tan_v, -s * tan_v, (c * dy - s * dx) * tan_v)
        upper = z_l + tan_v * zc
        lower = z_l - tan_v * zc
        if upper < z_hi:
            z_hi = upper
            grad_hi = g
        if lower > z_lo:
            z_lo = lower
            grad_lo = (-g[0], -g[1], -g[2])
    return z_lo, z_hi, grad_lo, grad_hi


def height_band_batch(Y: np.ndarray, pois_xyz: np.ndarray, tan_v: float, z_floor: float, z_ceiling: float):
    """Vectorised :func:`height_band`; gradients are ``(N, 3)``. Loops over the (few) PoIs so
    that every array stays one-dimensional."""
    c = np.cos(Y[:, 3])
    s = np.sin(Y[:, 3])
    n = len(Y)
    z_hi = np.full(n, float(z_ceiling))
    z_lo = np.full(n, float(z_floor))
    zero = np.zeros(n)
    hi_x = hi_y = hi_p = lo_x = lo_y = lo_p = zero
    for x_l, y_l, z_l in np.asarray(pois_xyz, dtype=float).reshape(-1, 3):
        dx = x_l - Y[:, 0]
        dy = y_l - Y[:, 1]
        zc = c * dx + s * dy
        g_psi = (c * dy - s * dx) * tan_v
        upper = z_l + tan_v * zc
        lower = z_l - tan_v * zc
        take_hi = upper < z_hi
        take_lo = lower > z_lo
        z_hi = np.where(take_hi, upper, z_hi)
        z_lo = np.where(take_lo, lower, z_lo)
        hi_x = np.where(take_hi, -c * tan_v, hi_x)
        hi_y = np.where(take_hi, -s * tan_v, hi_y)
        hi_p = np.where(take_hi, g_psi, hi_p)
        lo_x = np.where(take_lo, c * tan_v, lo_x)
        lo_y = np.where(take_lo, s * tan_v, lo_y)
        lo_p = np.where(take_lo, -g_psi, lo_p)
    return z_lo, z_hi, np.stack([lo_x, lo_y, lo_p], axis=-1), np.stack([hi_x, hi_y, hi_p], axis=-1)


def height_rate(
    z: float,
    z_rate_desired: float,
    z_lo: float,
    z_hi: float,
    rate_lo: float,
    rate_hi: float,
    delta: float,
    eps_z: float,
    kappa: float,
) -> float:
    """The hybrid law (17) for the height rate.

    ``rate_lo``, ``rate_hi``: directional derivatives of the bounds along the planar and yaw motion.
    """
    m_hi = z_hi - z
    m_lo = z - z_lo
    cap_hi = rate_hi + kappa * (m_hi - eps_z) if m_hi < delta else math.inf
    cap_lo = rate_lo - kappa * (m_lo - eps_z) if m_lo < delta else -math.inf
    if cap_lo > cap_hi:
        return 0.5 * (rate_lo + rate_hi) + kappa * (0.5 * (z_lo + z_hi) - z)
    if z_rate_desired > cap_hi:
        return cap_hi
    if z_rate_desired < cap_lo:
        return cap_lo
    return z_rate_desired


def height_rate_batch(z, z_rate_desired, z_lo, z_hi, rate_lo, rate_hi, delta, eps_z, kappa):
    """Vectorised :func:`height_rate`."""
    m_hi = z_hi - z
    m_lo = z - z_lo
    cap_hi = np.where(m_hi < delta, rate_hi + kappa * (m_hi - eps_z), np.inf)
    cap_lo = np.where(m_lo < delta, rate_lo - kappa * (m_lo - eps_z), -np.inf)
    clipped = np.minimum(np.maximum(z_rate_desired, cap_lo), cap_hi)
    centre = 0.5 * (rate_lo + rate_hi) + kappa * (0.5 * (z_lo + z_hi) - z)
    return np.where(cap_lo > cap_hi, centre, clipped)
