"""*Check my layout*: how near each pose of a scenario (the start, the waypoints, the goal) is to
breaking a constraint, and, for a pose that breaks one, the nearest admissible pose.

Margins are those of ``visplan.metrics.trajectory_margins`` (metres, or the inputs' units; at
most :data:`visplan.metrics.VIOLATION_TOL` holds, above it is broken), taken with the PoIs the
pose's leg watches. The nearest admissible pose (with :data:`SPARE_M` to spare) keeps the
pose's height and is searched on rings around it, each candidate at its own yaw and at the yaw that faces the watched PoIs:
the first ring holding an admissible candidate is the nearest part of the admissible region
(to the ring spacing), so the pose moves into the component of the admissible region nearest
to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from visplan.metrics import VIOLATION_TOL, trajectory_margins
from visplan.scenario import Scenario

from .plan import ObjectRef

#: The rings of the nearest-pose search: this far apart (m), this far out at most (m), and this
#: many candidates around each (a ring of radius r, 2 pi r / count apart: 2 cm at 10 cm out).
RING_STEP_M = 0.05
RING_REACH_M = 4.0
RING_POINTS = 48

#: The pose offered keeps every constraint with this much to spare (m): the planner keeps a
#: working set a little inside the admissible region (a few millimetres beyond the vehicle
#: radius and the walls, shadow edges turned a degree outward, a centimetre or two beyond the
#: virtual obstacles), and a pose on the region's very edge would be refused again.
SPARE_M = 0.1


@dataclass(frozen=True)
class PoseCheck:
    """One pose: what it is called, its object, its state, the PoIs its leg watches, and the
    constraint closest to active with its margin (> :data:`VIOLATION_TOL`: broken)."""

    title: str
    target: ObjectRef
    state: tuple[float, float, float, float]
    pois: tuple[str, ...]
    closest: str
    margin: float

    @property
    def admissible(self) -> bool:
        return self.margin <= VIOLATION_TOL


def _closest(scn: Scenario, states: np.ndarray, pois: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Per state: the largest margin, its constraint's index, the constraints' names."""
    margins = trajectory_margins(scn, states, [list(pois)] * len(states))
    names = [name for name in margins if name != "input"]
    table = np.stack([np.nan_to_num(np.asarray(margins[name], dtype=float), nan=-np.inf) for name in names])
    index = np.argmax(table, axis=0)
    return table[index, np.arange(len(states))], index, names


def pose_checks(scn: Scenario) -> list[PoseCheck]:
    """Every pose of the scenario with its closest constraint: the start (watching the first
    leg's PoIs), each waypoint (its leg's) and the goal (the last leg's)."""
    segments = scn.segments()
    poses = [("start", ObjectRef("start"), scn.start, segments[0].pois)]
    for index, segment in enumerate(segments[:-1]):
        poses.append((f"waypoint {index + 1}", ObjectRef("mission", str(index)), segment.goal, segment.pois))
    poses.append(("goal", ObjectRef("goal"), segments[-1].goal, segments[-1].pois))
    checks = []
    for title, target, state, pois in poses:
        margin, index, names = _closest(scn, np.asarray([state], dtype=float), pois)
        x, y, z, yaw = (float(v) for v in state)
        checks.append(PoseCheck(title, target, (x, y, z, yaw), tuple(pois), names[int(index[0])], float(margin[0])))
    return checks


def check_text(checks: list[PoseCheck]) -> str:
    """The *Check my layout* line: per pose the constraint closest to active and its margin."""
    parts = []
    for check in checks:
        if check.admissible:
            parts.append(f"{check.title}: {check.closest} {-check.margin:.2f} m to spare")
        else:
            parts.append(f"**{check.title}: {check.closest} broken by {check.margin:.2f} m**")
    return "Check my layout: " + "; ".join(parts) + "."


def nearest_admissible(scn: Scenario, check: PoseCheck) -> tuple[tuple[float, float, float, float], float] | None:
    """The pose nearest to a pose that breaks a constraint that keeps every one with
    :data:`SPARE_M` to spare, at its height, and how far it is (m); ``None`` within
    :data:`RING_REACH_M`."""
    x, y, z, yaw = check.state
    watched = [p.position for p in scn.pois if p.id in check.pois]
    angles = np.linspace(0.0, 2.0 * math.pi, RING_POINTS, endpoint=False)
    for radius_m in np.arange(RING_STEP_M, RING_REACH_M + 1e-9, RING_STEP_M):
        xs, ys = x + radius_m * np.cos(angles), y + radius_m * np.sin(angles)
        yaws = [np.full(RING_POINTS, yaw)]
        if watched:
            centre = np.mean(np.asarray(watched, dtype=float)[:, :2], axis=0)
            yaws.append(np.arctan2(centre[1] - ys, centre[0] - xs))
        for yaw_rad in yaws:
            states = np.column_stack([xs, ys, np.full(RING_POINTS, z), yaw_rad])
            margin, _, _ = _closest(scn, states, check.pois)
            ok = np.flatnonzero(margin <= -SPARE_M)
            if len(ok):
                best = int(ok[np.argmin(margin[ok])])
                return (float(xs[best]), float(ys[best]), float(z), float(yaw_rad[best])), float(radius_m)
    return None
