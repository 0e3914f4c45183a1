"""The tracking margin a flight needs, from its own demand, and the view check it drives.

A flown Crazyflie is not where its setpoint is, and its camera, fixed to the body, tilts with
every acceleration: the thrust, and with it the body's z axis, points along ``a + g e_z``
(:mod:`visplan.export.flatness`). The fit knows that tilt exactly. What it cannot know is the
tracking error around it, so it takes an envelope of what the identified model shows
(:class:`TrackingModel`: crazyflow's ``cf2x_L250`` under its Mellinger controller, flown by
``visplan fly`` with 5 mm of estimate noise and a 0.02 N gust, docs/export.md): the position
error and how far a watched PoI's bearing in the camera moves from where the commanded
(tilted) camera at the setpoint would see it, both growing with the speed, acceleration and
jerk demanded around that instant.

The view check (:func:`view_margins`) then holds, on every sample of the fit: every watched
PoI at least that bearing allowance inside every edge of the commanded, tilted camera. A
flight that breaks it is re-timed (a slower clock needs less tilt and tracks closer); one whose
PoI is too close to the edge even at rest (``view_rest``: the level camera, no demand) cannot
be re-timed into keeping it, and is refused, naming the tracking margin to plan with.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from visplan.export.flatness import R_world_body


@dataclass(frozen=True)
class TrackingModel:
    """Envelopes of the identified model's tracking, linear in the demand around an instant.

    The demand at time ``t`` is the largest speed ``v`` (m/s), acceleration ``a`` (m/s^2) and
    jerk ``j`` (m/s^3) the flight commands within ``window_s`` of ``t`` (the controller lags its
    setpoint, so what it was asked a little earlier, or is about to be asked, counts too).
    Coefficients: ``visplan.fly.tracking_study``, the upper envelopes (a linear programme over
    every control step) of 180 flights of 45 plans (the 9 bundled ones, 12 random ones at their
    0.5 m/s bounds, at 1 and at 1.5 m/s), calm and under three seeds of the benchmark's
    disturbance, with 10 % of headroom, rounded up.
    """

    position_m: tuple[float, float, float, float] = (0.06, 0.037, 0.0074, 0.0042)
    """``(c0, c_v, c_a, c_j)``: position error ``c0 + c_v v + c_a a + c_j j`` (m)."""
    bearing_deg: tuple[float, float, float, float] = (5.1, 1.83, 0.40, 0.0)
    """``(b0, b_v, b_a, b_j)``: a watched PoI's bearing off the commanded camera's (deg),
    ``b0 + b_v v + b_a a + b_j j + b_d / d`` at a distance ``d`` (m) from it."""
    bearing_deg_m: float = 1.35
    """``b_d`` (deg m): the position error seen from closer moves the bearing more."""
    window_s: float = 0.5
    """Half-width of the window the demand is taken over (s)."""
    source: str = "crazyflow cf2x_L250, Mellinger, 100 Hz setpoints, 5 mm estimate noise, 0.02 N gust"

    def demand(self, t_s: np.ndarray, speed: np.ndarray, acceleration: np.ndarray, jerk: np.ndarray) -> np.ndarray:
        """``(N, 3)`` windowed maxima of the speed, acceleration and jerk norms at times ``t_s``."""
        t_s = np.asarray(t_s, dtype=float)
        lo = np.searchsorted(t_s, t_s - self.window_s, side="left")
        hi = np.searchsorted(t_s, t_s + self.window_s, side="right")
        values = np.column_stack([speed, acceleration, jerk])
        # A sparse table of maxima over power-of-two spans answers every window in two lookups.
        table = [values]
        while 2 ** len(table) <= len(values):
            prev, half = table[-1], 2 ** (len(table) - 1)
            table.append(np.maximum(prev[:-half], prev[half:]))
        level = np.floor(np.log2(np.maximum(hi - lo, 1))).astype(int)
        out = np.empty_like(values)
        for k in np.unique(level):
            rows = level == k
            span = 2**k
            out[rows] = np.maximum(table[k][lo[rows]], table[k][hi[rows] - span])
        return out

    def position_error_m(self, demand: np.ndarray) -> np.ndarray:
        c0, cv, ca, cj = self.position_m
        return c0 + demand @ np.array([cv, ca, cj])

    def bearing_allowance_rad(self, demand: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
        """``(N, P)`` bearing allowance (rad) for PoIs at ``distance_m`` ``(N, P)``."""
        b0, bv, ba, bj = self.bearing_deg
        base = b0 + demand @ np.array([bv, ba, bj])
        return np.radians(base[:, None] + self.bearing_deg_m / np.maximum(distance_m, 1e-9))


CRAZYFLIE_TRACKING = TrackingModel()
"""The envelopes identified for the Crazyflie that ``visplan fly`` flies (frozen: shared safely)."""


@dataclass(frozen=True)
class ViewCheck:
    """What the view check needs of a scenario: the PoIs, the camera's half-angles, the model."""

    poi_xyz: Mapping[str, tuple[float, float, float]]
    half_fov_h: float
    half_fov_v: float
    model: TrackingModel = CRAZYFLIE_TRACKING


def inside_angles(d_cam: np.ndarray, half_fov_h: float, half_fov_v: float) -> np.ndarray:
    """Angle (rad) of camera-frame directions ``d_cam`` ``(..., 3)`` inside the nearest edge of
    the field of view (negative outside): the angle to the nearest of its four edge planes.

    A rotation of the camera by ``delta`` changes each of these angles by at most ``delta``.
    """
    x, y, z = np.abs(d_cam[..., 0]), np.abs(d_cam[..., 1]), d_cam[..., 2]
    norm = np.maximum(np.linalg.norm(d_cam, axis=-1), 1e-12)
    horizontal = (math.sin(half_fov_h) * z - math.cos(half_fov_h) * x) / norm
    vertical = (math.sin(half_fov_v) * z - math.cos(half_fov_v) * y) / norm
    return np.arcsin(np.clip(np.minimum(horizontal, vertical), -1.0, 1.0))


def _camera_directions(poi_xyz: np.ndarray, position: np.ndarray, R_world_body_: np.ndarray) -> np.ndarray:
    """``(N, P, 3)`` PoI directions in the camera fixed to the body (z forward along body x,
    x right along body -y, y down along body -z)."""
    d_world = poi_xyz[None, :, :] - position[:, None, :]
    d_body = np.einsum("nji,npj->npi", R_world_body_, d_world)
    return np.stack([-d_body[..., 1], -d_body[..., 2], d_body[..., 0]], axis=-1)


@dataclass(frozen=True)
class ViewReport:
    """The margin a flight needs and what it keeps (maxima and minima over its samples)."""

    position_error_m: float
    """Largest position error the model expects of the flight (m)."""
    tracking_deg: float
    """Largest bearing allowance beyond the commanded tilt (deg)."""
    tilt_deg: float
    """Largest commanded tilt (deg)."""
    needed_deg: float
    """How far inside the level camera's edges the flight needs its PoIs (deg): the tilt's own
    bearing change plus the allowance, at the worst sample."""
    spare_deg: float
    """The least that any watched PoI stays inside the tilted camera beyond the allowance (deg;
    negative: the view check fails there)."""
    model: str
    """Where the model's envelopes come from (:attr:`TrackingModel.source`)."""


def view_margins(
    check: ViewCheck,
    t_s: np.ndarray,
    states: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    jerk: np.ndarray,
    active_pois: Sequence[Sequence[str]],
) -> tuple[dict[str, np.ndarray], ViewReport]:
    """Margins (rad, positive = violated) ``view`` (the tilted camera at the commanded attitude,
    less the bearing allowance) and ``view_rest`` (the level camera less the allowance at rest)
    of a flight sampled at ``t_s`` ``(N,)``, and its :class:`ViewReport`."""
    model = check.model
    n = len(t_s)
    ids = [poi_id for poi_id in check.poi_xyz if any(poi_id in a for a in active_pois)]
    speed = np.linalg.norm(velocity[:, :3], axis=1)
    demand = model.demand(t_s, speed, np.linalg.norm(acceleration[:, :3], axis=1), np.linalg.norm(jerk[:, :3], axis=1))
    tilt = np.degrees(np.arccos(np.clip((acceleration[:, 2] + 9.81) / np.linalg.norm(
        acceleration[:, :3] + [0.0, 0.0, 9.81], axis=1), -1.0, 1.0)))
    position_error = model.position_error_m(demand)
    if not ids:
        empty = np.full(n, -np.inf)
        return {"view": empty, "view_rest": empty.copy()}, ViewReport(
            float(position_error.max()), 0.0, float(tilt.max()), 0.0, math.inf, model.source)
    poi_xyz = np.array([check.poi_xyz[i] for i in ids], dtype=float)
    watched = np.array([[i in a for i in ids] for a in active_pois], dtype=bool)
    position = np.asarray(states[:, :3], dtype=float)
    tilted = R_world_body(acceleration[:, :3], states[:, 3])
    level = R_world_body(np.zeros((n, 3)), states[:, 3])
    d_tilted = _camera_directions(poi_xyz, position, tilted)
    inside_tilted = inside_angles(d_tilted, check.half_fov_h, check.half_fov_v)
    inside_level = inside_angles(_camera_directions(poi_xyz, position, level), check.half_fov_h, check.half_fov_v)
    distance = np.linalg.norm(d_tilted, axis=-1)
    allowance = model.bearing_allowance_rad(demand, distance)
    at_rest = model.bearing_allowance_rad(np.zeros_like(demand), distance)
    view = np.where(watched, allowance - inside_tilted, -np.inf).max(axis=1)
    view_rest = np.where(watched, at_rest - inside_level, -np.inf).max(axis=1)
    needed = np.where(watched, allowance + inside_level - inside_tilted, -np.inf)
    report = ViewReport(
        position_error_m=float(position_error.max()),
        tracking_deg=float(np.degrees(np.where(watched, allowance, -np.inf).max())),
        tilt_deg=float(tilt.max()),
        needed_deg=float(np.degrees(needed.max())),
        spare_deg=float(np.degrees(-view.max())),
        model=model.source,
    )
    return {"view": view, "view_rest": view_rest}, report
