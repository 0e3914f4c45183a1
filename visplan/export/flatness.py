"""The attitude and body rates that a flight's acceleration and jerk ask of a quadrotor.

Differential flatness (Mellinger and Kumar, ICRA 2011, the map the Crazyflie firmware's
high-level commander applies to its polynomials): the thrust points along ``a + g e_z``, the
body x axis is the heading ``yaw`` projected onto the plane normal to the thrust, and the body
rates follow from the jerk. Frames: world z up; body x forward, z along the thrust.
"""

from __future__ import annotations

import numpy as np

GRAVITY_M_S2 = 9.81


def R_world_body(acceleration_m_s2: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations whose columns are the body axes in the world frame.

    ``acceleration_m_s2``: ``(N, 3)``; ``yaw_rad``: ``(N,)``. At rest: the heading's yaw rotation.
    """
    thrust = np.asarray(acceleration_m_s2, dtype=float) + np.array([0.0, 0.0, GRAVITY_M_S2])
    z_b = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
    yaw = np.asarray(yaw_rad, dtype=float)
    x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
    x_b = np.cross(y_b, z_b)
    return np.stack([x_b, y_b, z_b], axis=2)


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(N, 4)`` in x, y, z, w order (w >= 0) of rotations ``(N, 3, 3)``."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    # The four candidate squared components; each row takes the largest, well away from zero.
    squares = np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], axis=1)
    pick = np.argmax(squares, axis=1)
    q = np.empty((len(R), 4))
    rows = np.arange(len(R))
    big = 0.5 * np.sqrt(squares[rows, pick])
    sym = {(0, 1): R[:, 0, 1] + R[:, 1, 0], (0, 2): R[:, 0, 2] + R[:, 2, 0], (1, 2): R[:, 1, 2] + R[:, 2, 1]}
    skew = (R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1])
    for k in range(4):
        sel = pick == k
        scale = 0.25 / big[sel]
        for j in range(4):
            if j == k:
                q[sel, j] = big[sel]
            elif k == 3 or j == 3:
                q[sel, j] = skew[min(j, k)][sel] * scale
            else:
                q[sel, j] = sym[(min(j, k), max(j, k))][sel] * scale
    q *= np.where(q[:, 3:4] < 0.0, -1.0, 1.0)
    return q


def body_rates(
    acceleration_m_s2: np.ndarray, jerk_m_s3: np.ndarray, yaw_rad: np.ndarray, yaw_rate_rad_s: np.ndarray
) -> np.ndarray:
    """Body-frame angular velocity ``(N, 3)`` (rad/s) that flies the given acceleration, jerk
    and yaw rate, with the body axes of :func:`R_world_body`.

    Roll and pitch rates from ``h = (j - (z_b . j) z_b) / |a + g|``: ``(-h . y_b, h . x_b)``. The
    yaw rate keeps ``y_b`` normal to the heading ``x_c`` (``d/dt (y_b . x_c) = 0``):
    ``(w_x z_b . x_c + yaw_rate y_b . y_c) / (x_b . x_c)``, ``y_c`` the heading's left, exact
    where the firmware's ``yaw_rate z_b . e_z`` is a small-tilt approximation.
    """
    R = R_world_body(acceleration_m_s2, yaw_rad)
    thrust = np.linalg.norm(np.asarray(acceleration_m_s2, dtype=float) + np.array([0.0, 0.0, GRAVITY_M_S2]), axis=1)
    jerk = np.asarray(jerk_m_s3, dtype=float)
    x_b, y_b, z_b = R[:, :, 0], R[:, :, 1], R[:, :, 2]
    h = (jerk - np.sum(z_b * jerk, axis=1, keepdims=True) * z_b) / thrust[:, None]
    w_x, w_y = -np.sum(h * y_b, axis=1), np.sum(h * x_b, axis=1)
    yaw = np.asarray(yaw_rad, dtype=float)
    x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    y_c = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], axis=1)
    w_z = (w_x * np.sum(z_b * x_c, axis=1) + np.asarray(yaw_rate_rad_s, dtype=float) * np.sum(y_b * y_c, axis=1)) \
        / np.sum(x_b * x_c, axis=1)
    return np.stack([w_x, w_y, w_z], axis=1)
