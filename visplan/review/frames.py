"""The log's frames stated and checked: its world frame against the scenario's, its time zero.

The log's world frame maps into the scenario's by a yaw about z and an offset:
``p_scn = Rz(yaw) p_log + offset``, ``yaw_scn = yaw_log + yaw`` (the attitude turned by the same
yaw). A bag states the frame of its poses (``header.frame_id``, a ``/tf`` parent): it must be
``world_frame``. The positions mapped must lie in the scenario's workspace: a flight whose
median position is more than :data:`WRONG_FRAME_M` outside it was logged in another frame
(or against another scenario), and is refused.

Time zero: the take-off (the first sample higher than :data:`TAKEOFF_HEIGHT_M` above the
scenario's floor; the first sample of a log that starts in the air) or a given number of
seconds after the log's first sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from visplan.review.logs import FlightLog, LogError
from visplan.scenario import Scenario

WRONG_FRAME_M = 0.5
"""Median distance outside the workspace [m] beyond which a log is refused as in another frame."""
TAKEOFF_HEIGHT_M = 0.1
"""Height above the scenario's floor [m] that marks the take-off."""


@dataclass(frozen=True)
class LogFrame:
    """How a log's world frame and clock relate to the scenario's."""

    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Position of the log's origin in the scenario's frame [m]."""
    yaw_rad: float = 0.0
    """Yaw of the log's x axis in the scenario's frame [rad]."""
    world_frame: str = "world"
    """The frame a bag's poses must be stated in."""
    time_zero_s: float | None = None
    """Seconds after the log's first sample that count as time zero; ``None``: the take-off."""

    def __post_init__(self) -> None:
        if len(self.offset_m) != 3 or not all(math.isfinite(v) for v in self.offset_m):
            raise LogError(f"must be three finite numbers (x y z in m), got {self.offset_m}", "--offset")
        if not math.isfinite(self.yaw_rad):
            raise LogError(f"must be a finite angle, got {self.yaw_rad}", "--yaw")
        if self.time_zero_s is not None and not (math.isfinite(self.time_zero_s) and self.time_zero_s >= 0.0):
            raise LogError(f"must be a number of seconds >= 0, got {self.time_zero_s}", "--time-zero")


@dataclass(frozen=True)
class Flown:
    """A log in the scenario's frame, on the review's clock.

    ``t_s`` ``(N,)`` seconds from time zero; ``state`` ``(N, 4)`` ``[x, y, z, yaw]`` (m, rad,
    scenario frame, yaw unwrapped); ``quat_xyzw`` ``(N, 4)`` or ``None`` (no attitude logged).
    """

    t_s: np.ndarray
    state: np.ndarray
    quat_xyzw: np.ndarray | None
    log: FlightLog
    frame: LogFrame
    time_zero_log_s: float
    """Time zero on the log's clock [s]."""
    time_zero_how: str


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a b`` of quaternions x, y, z, w (broadcast)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def to_scenario(log: FlightLog, scn: Scenario, frame: LogFrame = LogFrame()) -> Flown:
    """``log`` in the scenario's frame and from its time zero; ``LogError`` when the frame the
    log states is not ``frame.world_frame``, or its positions do not lie in the workspace."""
    if log.frame_id is not None and log.frame_id.lstrip("/") != frame.world_frame.lstrip("/"):
        raise LogError(f"{log.source}: poses in frame {log.frame_id!r}, not the world frame {frame.world_frame!r} "
                       "(--log-frame names the log's world frame; --offset and --yaw map it to the scenario's)")
    c, s = math.cos(frame.yaw_rad), math.sin(frame.yaw_rad)
    R_scn_log = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p_scn = log.p_log @ R_scn_log.T + np.asarray(frame.offset_m)
    yaw = log.yaw_rad + frame.yaw_rad
    quat = None
    if log.quat_xyzw is not None:
        turn = np.array([0.0, 0.0, math.sin(0.5 * frame.yaw_rad), math.cos(0.5 * frame.yaw_rad)])
        quat = _quat_multiply(turn, log.quat_xyzw)
    lo, hi = np.asarray(scn.workspace.min), np.asarray(scn.workspace.max)
    outside_m = np.linalg.norm(np.maximum(0.0, np.maximum(lo - p_scn, p_scn - hi)), axis=1)
    median_m = float(np.median(outside_m))
    if median_m > WRONG_FRAME_M:
        raise LogError(f"{log.source}: the flown positions lie outside the scenario's workspace (the median "
                       f"{median_m:.2f} m beyond it): is the log's world frame the scenario's? (--offset, --yaw)")
    if frame.time_zero_s is None:
        airborne = np.flatnonzero(p_scn[:, 2] - scn.workspace.floor > TAKEOFF_HEIGHT_M)
        first = int(airborne[0]) if airborne.size else 0
        how = ("the log's first sample (it starts in the air)" if first == 0 and airborne.size else
               f"the take-off (first sample {TAKEOFF_HEIGHT_M:g} m above the floor)" if airborne.size else
               "the log's first sample (it never leaves the floor)")
        zero = float(log.t_s[first])
    else:
        zero = float(log.t_s[0] + frame.time_zero_s)
        how = f"given: {frame.time_zero_s:g} s after the log's first sample"
        if zero > log.t_s[-1]:
            raise LogError(f"{frame.time_zero_s:g} s is beyond the log's end "
                           f"({log.t_s[-1] - log.t_s[0]:.2f} s after its first sample)", "--time-zero")
    return Flown(log.t_s - zero, np.column_stack([p_scn, yaw]), quat, log, frame, log.origin_s + zero, how)

