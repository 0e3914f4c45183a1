"""The one camera model: forward pinhole at the centre of mass, yaw only (eqs. 2-6).

Frames: world z up; body x forward (heading ``yaw``, counter-clockwise from world +x);
camera frame as in OpenCV: z forward (body x), x right (body -y), y down (world -z).

Every consumer of visibility (the planner, the metrics, the renderer, the exporter's re-check)
goes through these functions, so the sign conventions live in one place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

AI_DECK_DISTORTION = (-0.070, -0.0064, -0.0027, -0.0020, 0.0)
"""Plumb-bob coefficients ``(k1, k2, p1, p2, k3)`` measured for the AI-deck camera."""


def R_body_cam() -> np.ndarray:
    """Rotation taking camera-frame vectors to the body frame: the camera looks along body x,
    its x (right) is body -y and its y (down) is body -z. ``R_world_cam(yaw)`` is the body's
    yaw rotation times this."""
    return np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def R_world_cam(yaw: float | np.ndarray) -> np.ndarray:
    """Rotation taking camera-frame vectors to the world frame, ``(..., 3, 3)``.

    Columns are the camera's x (right), y (down) and z (forward) axes in world coordinates
    (:func:`R_body_cam` turned by the heading ``yaw``).
    """
    c = np.cos(yaw)
    s = np.sin(yaw)
    zero = np.zeros_like(c)
    x_axis = np.stack([s, -c, zero], axis=-1)
    y_axis = np.stack([zero, zero, zero - 1.0], axis=-1)
    z_axis = np.stack([c, s, zero], axis=-1)
    return np.stack([x_axis, y_axis, z_axis], axis=-1)


def poi_in_camera(p_world_poi: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Camera-frame coordinates ``[xc, yc, zc]`` (m) of a point seen from state ``y``.

    ``p_world_poi``: ``(..., 3)``; ``y``: ``(..., 4)`` states ``[x, y, z, yaw]``; broadcasting.
    """
    p_world_poi = np.asarray(p_world_poi, dtype=float)
    y = np.asarray(y, dtype=float)
    d = p_world_poi - y[..., :3]
    c = np.cos(y[..., 3])
    s = np.sin(y[..., 3])
    z_c = c * d[..., 0] + s * d[..., 1]
    x_c = s * d[..., 0] - c * d[..., 1]
    y_c = -d[..., 2]
    return np.stack([x_c, y_c, z_c], axis=-1)


def fov_margins(
    p_world_poi: np.ndarray, y: np.ndarray, half_fov_h: float, half_fov_v: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed FoV margins (m, positive = violated) of docs/formats.md: ``(fov_h, fov_v, front)``.

    Multiplied out (``|xc| - tan(ah) zc`` rather than ``|xc / zc| - tan(ah)``) so that a point
    behind the camera reads as violated and nothing divides by zero.
    """
    p_cam = poi_in_camera(p_world_poi, y)
    x_c, y_c, z_c = p_cam[..., 0], p_cam[..., 1], p_cam[..., 2]
    fov_h = np.abs(x_c) - math.tan(half_fov_h) * z_c
    fov_v = np.abs(y_c) - math.tan(half_fov_v) * z_c
    return fov_h, fov_v, -z_c


def fov_margins_scalar(
    p_world_poi: tuple[float, float, float],
    y: tuple[float, float, float, float],
    tan_h: float,
    tan_v: float,
) -> tuple[float, float, float]:
    """Scalar twin of :func:`fov_margins` in plain floats, for the per-step guard."""
    dx = p_world_poi[0] - y[0]
    dy = p_world_poi[1] - y[1]
    dz = p_world_poi[2] - y[2]
    c = math.cos(y[3])
    s = math.sin(y[3])
    z_c = c * dx + s * dy
    x_c = s * dx - c * dy
    return abs(x_c) - tan_h * z_c, abs(dz) - tan_v * z_c, -z_c


@dataclass(frozen=True)
class Pinhole:
    """Pinhole intrinsics in pixels, with optional plumb-bob distortion ``(k1, k2, p1, p2, k3)``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_camera(cls, camera, distortion=(0.0, 0.0, 0.0, 0.0, 0.0)) -> Pinhole:
        """Intrinsics of a scenario's ``Camera`` (its ``fx, fy, cx, cy, resolution``)."""
        width, height = camera.resolution
        return cls(camera.fx, camera.fy, camera.cx, camera.cy, int(width), int(height), tuple(distortion))

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(..., 2)`` of camera-frame points ``(..., 3)`` (zc > 0 assumed)."""
        p_cam = np.asarray(p_cam, dtype=float)
        x_n = p_cam[..., 0] / p_cam[..., 2]
        y_n = p_cam[..., 1] / p_cam[..., 2]
        k1, k2, p1, p2, k3 = self.distortion
        if any(self.distortion):
            r2 = x_n * x_n + y_n * y_n
            radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            x_d = x_n * radial + 2.0 * p1 * x_n * y_n + p2 * (r2 + 2.0 * x_n * x_n)
            y_d = y_n * radial + p1 * (r2 + 2.0 * y_n * y_n) + 2.0 * p2 * x_n * y_n
            x_n, y_n = x_d, y_d
        return np.stack([self.fx * x_n + self.cx, self.fy * y_n + self.cy], axis=-1)


def lens_fold_radius(distortion: tuple[float, float, float, float, float]) -> float:
    """Normalised radius ``r = |(xc, yc)| / zc`` where the radial distortion stops growing.

    The smallest positive root of ``d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)]``; ``inf`` when
    it keeps growing. Beyond it the plumb-bob model maps points back towards the centre.
    """
    k1, k2, _, _, k3 = distortion
    roots = np.roots([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0]) if any((k1, k2, k3)) else []
    r2 = [z.real for z in np.atleast_1d(roots) if abs(z.imag) < 1e-12 and z.real > 0.0]
    return math.sqrt(min(r2)) if r2 else math.inf
