"""Occlusion avoidance by modulation inside a star-shaped set (eq. 22).

``N = E D E^-1`` with ``E = [e_ref, t]`` (a reference direction and the boundary tangent) and
``D = diag(lambda_r, lambda_t)``. For the occlusion set the reference direction points away from
the PoI, which sits strictly inside the kernel of the modulation set, so that sliding along the
boundary always leads around an occluder on the PoI's side. The closeness to the boundary is
measured in metres (docs/method.md), through a weight ``w = (1 - d / range)^2`` that is 1 on the
boundary and 0 beyond ``range``: ``lambda_r = 1 - w``, ``lambda_t = 1 + w`` (or 1 where no
tangential speed-up is wanted, at the walls, so that sliding along one wall never pushes into the
next). The radial part is modulated only while the attraction points toward the boundary.
"""

from __future__ import annotations

import math

import numpy as np

# Smallest |det E| allowed: a tangent within this sine of the reference direction is turned to
# it, which bounds the amplification of E^-1 near the tangent points of the turned shadows.
_MIN_SINE = 0.008


def modulate(
    fx: float,
    fy: float,
    distance_m: float,
    n_out: tuple[float, float],
    e_ref: tuple[float, float],
    range_m: float,
    tangent_boost: bool,
    tie_break: float = 0.0,
) -> tuple[float, float]:
    """The modulated planar velocity ``N f`` for one boundary.

    ``n_out``: outward unit normal of the free set at the nearest boundary point;
    ``e_ref``: unit reference direction; ``tie_break`` > 0 gives the tangential coefficient at
    least that share of ``|f|`` counter-clockwise, which breaks the saddle of a disc that the
    attraction points straight through.
    """
    nx, ny = n_out
    if distance_m >= range_m or fx * nx + fy * ny <= 0.0:
        return fx, fy
    w = 1.0 if distance_m <= 0.0 else (1.0 - distance_m / range_m) ** 2
    tx, ty = -ny, nx
    ex, ey = e_ref
    det = ex * ty - ey * tx
    if abs(det) < _MIN_SINE:
        det = _MIN_SINE if det >= 0.0 else -_MIN_SINE
    a = (fx * ty - fy * tx) / det
    b = (ex * fy - ey * fx) / det
    if tie_break > 0.0:
        floor = tie_break * math.hypot(fx, fy)
        if abs(b) < floor:
            b = floor
    lam_r = 1.0 - w
    lam_t = 1.0 + w if tangent_boost else 1.0
    return lam_r * a * ex + lam_t * b * tx, lam_r * a * ey + lam_t * b * ty


def modulate_batch(
    f: np.ndarray,
    distance_m: np.ndarray,
    n_out: np.ndarray,
    e_ref: np.ndarray,
    range_m: float,
    tangent_boost: bool,
    tie_break: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Vectorised :func:`modulate` over ``(N, 2)`` velocities, normals and reference directions;
    ``tie_break`` one value or one per row."""
    active = np.flatnonzero((distance_m < range_m) & (np.einsum("ij,ij->i", f, n_out) > 0.0))
    if not len(active):
        return f
    fa = f[active]
    n = n_out[active]
    e = e_ref[active]
    d = distance_m[active]
    w = np.where(d <= 0.0, 1.0, (1.0 - np.clip(d, 0.0, range_m) / range_m) ** 2)
    tx, ty = -n[:, 1], n[:, 0]
    det = e[:, 0] * ty - e[:, 1] * tx
    det = np.where(np.abs(det) < _MIN_SINE, np.where(det >= 0.0, _MIN_SINE, -_MIN_SINE), det)
    a = (fa[:, 0] * ty - fa[:, 1] * tx) / det
    b = (e[:, 0] * fa[:, 1] - e[:, 1] * fa[:, 0]) / det
    tie = np.broadcast_to(np.asarray(tie_break, dtype=float), (len(f),))[active]
    floor = tie * np.hypot(fa[:, 0], fa[:, 1])
    b = np.where((tie > 0.0) & (np.abs(b) < floor), floor, b)
    lam_r_a = (1.0 - w) * a
    lam_t_b = (1.0 + w) * b if tangent_boost else b
    out = f.copy()
    out[active, 0] = lam_r_a * e[:, 0] + lam_t_b * tx
    out[active, 1] = lam_r_a * e[:, 1] + lam_t_b * ty
    return out
