"""Occlusion avoidance by modulation inside a star-shaped set (eq. 22).

``N = E D E^-1`` with ``E = [e_ref, t]`` (a reference direction and the boundary tangent) and
``D = diag(lambda_r, lambda_t)``. For the occlusion set the reference direction points away from
the PoI, which sits strictly inside the kernel of the modulation set, so that sliding along the
boundary always leads around an occluder on the PoI's side. The closeness to the boundary is
measured in metres (METHOD.md), through a weight ``w = (1 - d / range)^2`` that is 1 on the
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
    tie_break: float = 0.0,
) -> np.ndarray:
    """Vectorised :func:`modulate` over ``(N, 2)`` velocities, normals and reference directions."""
    active = (distance_m < range_m) & (np.sum(f * n_out, axis=-1) > 0.0)
    w = np.where(distance_m <= 0.0, 1.0, (1.0 - np.clip(distance_m, 0.0, range_m) / range_m) ** 2)
    t = np.stack([-n_out[:, 1], n_out[:, 0]], axis=-1)
    det = e_ref[:, 0] * t[:, 1] - e_ref[:, 1] * t[:, 0]
    det = np.where(np.abs(det) < _MIN_SINE, np.where(det >= 0.0, _MIN_SINE, -_MIN_SINE), det)
    a = (f[:, 0] * t[:, 1] - f[:, 1] * t[:, 0]) / det
    b = (e_ref[:, 0] * f[:, 1] - e_ref[:, 1] * f[:, 0]) / det
    if tie_break > 0.0:
        floor = tie_break * np.linalg.norm(f, axis=-1)
        b = np.where(np.abs(b) < floor, floor, b)
    lam_r = 1.0 - w
    lam_t = 1.0 + w if tangent_boost else np.ones_like(w)
    out = (lam_r * a)[:, None] * e_ref + (lam_t * b)[:, None] * t
    return np.where(active[:, None], out, f)
