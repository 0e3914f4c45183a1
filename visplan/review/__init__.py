"""Flight review: a flown flight read back from its log and re-checked, ``visplan review``.

A front end (the command line, the playground) calls three pure steps and writes, or draws,
the result:

1. :func:`load_log` reads a rosbag2 (sqlite3 or MCAP, through ``rosbags``) or a CSV into a
   :class:`FlightLog` (the log's frame and clock);
2. :func:`to_scenario` maps it into the scenario's frame and onto the review's clock
   (:class:`LogFrame`: offset, yaw, world frame name, time zero), checking the frame;
3. :func:`review_flight` re-checks every flown state (``visplan fly``'s checks) and compares it
   with the plan, into a :class:`FlightReview`; :func:`write_review` writes it out.

Every refusal is a :class:`LogError` (a :class:`visplan.errors.VisplanError`) naming the
option or the topic. docs/review.md describes the formats, frames and alignment.
"""

from __future__ import annotations

from visplan.review.check import (
    SAFETY,
    VISIBILITY,
    Alignment,
    Breach,
    FlightReview,
    ReviewOptions,
    align_plan,
    breaches,
    review_flight,
)
from visplan.review.frames import Flown, LogFrame, to_scenario
from visplan.review.logs import (
    COLUMN_PRESETS,
    CameraFrame,
    ColumnMap,
    FlightLog,
    LogError,
    load_log,
    parse_column_map,
    read_bag,
    read_camera_frames,
    read_csv,
)
from visplan.review.report import format_summary, review_json, write_review
from visplan.scenario import Scenario
from visplan.simulate import Trajectory

__all__ = [
    "COLUMN_PRESETS", "SAFETY", "VISIBILITY", "Alignment", "Breach", "CameraFrame", "ColumnMap", "FlightLog",
    "FlightReview", "Flown", "LogError", "LogFrame", "ReviewOptions", "align_plan", "breaches", "format_summary",
    "load_log",
    "parse_column_map", "read_bag", "read_camera_frames", "read_csv", "review", "review_flight", "review_json",
    "to_scenario", "write_review",
]


def review(log: FlightLog, scn: Scenario, plan: Trajectory | None = None, frame: LogFrame | None = None,
           options: ReviewOptions | None = None) -> FlightReview:
    """:func:`review_flight` of ``log`` mapped by ``frame`` (the steps 2 and 3 above)."""
    return review_flight(scn, to_scenario(log, scn, frame or LogFrame()), plan, options or ReviewOptions())
