"""Setpoints to stream at a fixed rate, sampled from the re-checked flight polynomials.

For cflib's streaming commands: ``send_position_setpoint(x, y, z, yaw_deg)`` takes the yaw
in degrees and ``send_full_state_setpoint`` the acceleration too and rates in deg/s, so both
units are written. Columns (one header row): ``t_s, x_m, y_m, z_m, vx_m_s, vy_m_s, vz_m_s,
ax_m_s2, ay_m_s2, az_m_s2, yaw_rad, yaw_deg, yaw_rate_rad_s, yaw_rate_deg_s``; yaw wrapped to
(-pi, pi] as in the trajectory file. The rows start and end at rest, at the flight's first and
last instant.
"""

from __future__ import annotations

import math

import numpy as np

from visplan.errors import VisplanError
from visplan.export.poly import PiecewisePoly

MAX_RATE_HZ = 1000.0
"""The Crazyflie's control loop rate: setpoints streamed faster would never be used."""

SETPOINT_COLUMNS = (
    "t_s", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "ax_m_s2", "ay_m_s2", "az_m_s2",
    "yaw_rad", "yaw_deg", "yaw_rate_rad_s", "yaw_rate_deg_s",
)


def sample_setpoints(poly: PiecewisePoly, rate_hz: float) -> np.ndarray:
    """``(N, 14)`` rows of :data:`SETPOINT_COLUMNS` every ``1 / rate_hz`` s, the end included."""
    if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= MAX_RATE_HZ):
        raise VisplanError(f"rate must be a number of Hz in (0, {MAX_RATE_HZ:g}], got {rate_hz}")
    n_steps = math.floor(poly.duration_s * rate_hz + 1e-9)
    t_s = np.arange(n_steps + 1) / rate_hz
    if t_s[-1] < poly.duration_s:
        t_s = np.append(t_s, poly.duration_s)
    state = poly.evaluate(t_s)
    velocity = poly.evaluate(t_s, order=1)
    acceleration = poly.evaluate(t_s, order=2)
    yaw = np.pi - np.mod(np.pi - state[:, 3], 2.0 * np.pi)
    return np.column_stack([
        t_s, state[:, :3], velocity[:, :3], acceleration[:, :3],
        yaw, np.degrees(yaw), velocity[:, 3], np.degrees(velocity[:, 3]),
    ])


def format_setpoints_csv(rows: np.ndarray) -> str:
    """CSV text of :func:`sample_setpoints`' rows, with the header."""
    lines = [",".join(SETPOINT_COLUMNS)] + [",".join(f"{v:.9g}" for v in row) for row in rows]
    return "\n".join(lines) + "\n"
