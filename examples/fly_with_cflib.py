"""Fly an exported trajectory on a Crazyflie with cflib's high-level commander.

    visplan run scenario.json --out traj.json
    visplan export traj.json --format crazyswarm-csv --out flight.csv
    visplan fly traj.json                      # the same flight on a simulated Crazyflie first
    python examples/fly_with_cflib.py flight.csv --uri radio://0/80/2M/E7E7E7E7E7

Put the Crazyflie on the floor under the flight's first point (the script refuses to fly from
more than ``--max-start-distance`` away, since the way there is not checked against the
scenario's obstacles). The script resets the position estimator and waits until it has
settled, takes off straight up to the first point, hovers, runs the trajectory and lands at its
current yaw, and lands on any error or Ctrl-C on the way; any failure (no radio, no Crazyflie,
a lost link, a failed upload) ends in one line on stderr after landing, exit code 1. The CSV holds absolute positions in the scenario's
frame, so it is started with ``relative_position=False``: the Crazyflie needs a position
estimate (motion capture, Lighthouse or Loco) in that frame.

A flight exported as several parts (``flight.csv``, ``flight_part2.csv``, ...) is
double-buffered: two parts share the 4 KiB trajectory memory and the next part is uploaded into
the free half while the current one flies. Every part ends at rest where the next one starts,
so the next part starts after the current one has ended plus ``--hand-over`` seconds, whatever
the radio's latency: the Crazyflie hovers at the joint in between. The parts are checked to join
before anything flies (a part left over from another export would not).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from cflib.crazyflie.mem import MemoryElement, Poly4D

COLUMNS = 33
"""duration and 8 coefficients for each of x, y, z, yaw."""

PIECE_BYTES = 132
"""One packed ``Poly4D``: 32 float32 coefficients and a float32 duration."""

JOIN_TOLERANCE_M = 1e-6
"""How far one part may end from where the next starts (m); exports join to round-off."""


class FlightError(Exception):
    """A flight that must not start; its message is the one line printed."""


def read_pieces(path: str | Path) -> np.ndarray:
    """``(P, 33)`` rows of a Crazyswarm2 trajectory CSV (header skipped)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))[1:]
    except OSError as exc:
        raise FlightError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        pieces = np.array([[float(v) for v in row[:COLUMNS]] for row in rows if row], dtype=float)
    except ValueError as exc:
        raise FlightError(f"{path}: not a trajectory CSV ({exc})") from None
    if pieces.ndim != 2 or pieces.shape[1] != COLUMNS or not np.all(np.isfinite(pieces)):
        raise FlightError(f"{path}: expected rows of {COLUMNS} finite numbers after the header")
    if np.any(pieces[:, 0] <= 0.0):
        raise FlightError(f"{path}: a piece has a duration <= 0")
    return pieces


def to_poly4d(pieces: np.ndarray) -> list[Poly4D]:
    """cflib's pieces, coefficients unchanged (ascending powers of local time)."""
    return [
        Poly4D(
            float(row[0]),
            Poly4D.Poly([float(v) for v in row[1:9]]),
            Poly4D.Poly([float(v) for v in row[9:17]]),
            Poly4D.Poly([float(v) for v in row[17:25]]),
            Poly4D.Poly([float(v) for v in row[25:33]]),
        )
        for row in pieces
    ]


def upload(trajectory_mem, pieces: np.ndarray, offset_bytes: int = 0) -> int:
    """Write ``pieces`` into the trajectory memory at ``offset_bytes``; the bytes written.

    Refuses, before touching the radio, a trajectory that would run past the memory's end.
    """
    n_bytes = PIECE_BYTES * len(pieces)
    if offset_bytes + n_bytes > trajectory_mem.size:
        raise ValueError(
            f"{len(pieces)} pieces at offset {offset_bytes} need {offset_bytes + n_bytes} bytes; "
            f"the trajectory memory holds {trajectory_mem.size}"
        )
    trajectory_mem.trajectory = to_poly4d(pieces)
    if not trajectory_mem.write_data_sync(start_addr=offset_bytes):
        raise RuntimeError("trajectory upload failed")
    return n_bytes


def state_at_end(pieces: np.ndarray, end: bool) -> np.ndarray:
    """``(x, y, z, yaw)`` at the first (``end`` False) or last instant of ``pieces``."""
    row = pieces[-1 if end else 0]
    tau = row[0] if end else 0.0
    return np.array([np.polynomial.polynomial.polyval(tau, row[1 + 8 * a : 9 + 8 * a]) for a in range(4)])


def start_state(pieces: np.ndarray) -> tuple[float, float, float, float]:
    """``(x, y, z, yaw)`` at the trajectory's first instant: the constant coefficients."""
    return float(pieces[0, 1]), float(pieces[0, 9]), float(pieces[0, 17]), float(pieces[0, 25])


def part_files(first: Path) -> list[Path]:
    """``F.csv`` and the ``F_part2.csv``, ``F_part3.csv`` ... that follow it, in order."""
    if not first.is_file():
        raise FlightError(f"{first}: no such file")
    files = [first]
    for k in range(2, 1000):
        following = first.with_name(f"{first.stem}_part{k}{first.suffix}")
        if not following.exists():
            break
        files.append(following)
    return files


def check_joins(paths: Sequence[Path], parts: Sequence[np.ndarray]) -> None:
    """Each part must start where the previous one ends (a stale part would not)."""
    for k in range(1, len(parts)):
        gap = float(np.linalg.norm(state_at_end(parts[k - 1], True)[:3] - state_at_end(parts[k], False)[:3]))
        if gap > JOIN_TOLERANCE_M:
            raise FlightError(f"{paths[k]}: starts {gap:.3f} m from where {paths[k - 1].name} ends; "
                              "re-export the flight (a part of another export?)")


class CrazyflieLink:
    """What the flight needs of a connected Crazyflie (cflib's ``SyncCrazyflie``)."""

    def __init__(self, scf) -> None:
        self.scf = scf
        self.commander = scf.cf.high_level_commander
        self.trajectory_mem = scf.cf.mem.get_mems(MemoryElement.TYPE_TRAJ)[0]

    def reset_estimator(self, timeout_s: float = 10.0, spread_m: float = 0.001) -> None:
        """Reset the Kalman estimator and wait until its position variance has settled."""
        from cflib.crazyflie.log import LogConfig
        from cflib.crazyflie.syncLogger import SyncLogger

        cf = self.scf.cf
        cf.param.set_value("kalman.resetEstimation", "1")
        time.sleep(0.1)
        cf.param.set_value("kalman.resetEstimation", "0")
        config = LogConfig(name="variance", period_in_ms=100)
        for name in ("kalman.varPX", "kalman.varPY", "kalman.varPZ"):
            config.add_variable(name, "float")
        history = []
        deadline = time.monotonic() + timeout_s
        with SyncLogger(self.scf, config) as logger:
            for _, data, _ in logger:
                history.append([data["kalman.varPX"], data["kalman.varPY"], data["kalman.varPZ"]])
                recent = np.array(history[-10:])
                if len(recent) == 10 and np.all(recent.max(axis=0) - recent.min(axis=0) < spread_m):
                    return
                if time.monotonic() > deadline:
                    raise FlightError(f"the position estimate did not settle within {timeout_s:g} s")

    def position(self) -> np.ndarray:
        """The estimated position (m), one log sample."""
        from cflib.crazyflie.log import LogConfig
        from cflib.crazyflie.syncLogger import SyncLogger

        config = LogConfig(name="position", period_in_ms=50)
        for name in ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z"):
            config.add_variable(name, "float")
        with SyncLogger(self.scf, config) as logger:
            for _, data, _ in logger:
                return np.array([data["stateEstimate.x"], data["stateEstimate.y"], data["stateEstimate.z"]])
        raise FlightError("no position estimate received")


def fly(link, parts: Sequence[np.ndarray], max_start_distance_m: float = 0.3, takeoff_s: float = 3.0,
        hand_over_s: float = 0.3, sleep: Callable[[float], None] = time.sleep) -> None:
    """Check the estimate and the start, take off, run the parts back to back, land.

    Lands at the current yaw (and stops the motors) on any exception once the motors may be
    running, then re-raises it; a landing that fails too raises a ``FlightError`` naming both.
    """
    link.reset_estimator()
    x, y, z, yaw = start_state(parts[0])
    here = link.position()
    offset = math.hypot(here[0] - x, here[1] - y)
    if offset > max_start_distance_m:
        raise FlightError(f"the Crazyflie is {offset:.2f} m from under the flight's start ({x:.2f}, {y:.2f}); "
                          f"place it within {max_start_distance_m:g} m")
    commander = link.commander
    # Two halves of the memory when the flight comes in parts: one flies, one loads.
    half = PIECE_BYTES * max(len(p) for p in parts) if len(parts) > 1 else 0

    def load(k: int) -> int:
        offset_bytes = (k % 2) * half
        upload(link.trajectory_mem, parts[k], offset_bytes)
        commander.define_trajectory(1 + k % 2, offset_bytes, len(parts[k]))
        return 1 + k % 2

    trajectory_id = load(0)
    try:
        commander.takeoff(z, takeoff_s, yaw=yaw)
        sleep(takeoff_s + 0.5)
        # Straight up from within max_start_distance_m: the last few centimetres to the start.
        commander.go_to(x, y, z, yaw, 2.0)
        sleep(2.5)
        for k, part in enumerate(parts):
            commander.start_trajectory(trajectory_id, time_scale=1.0, relative_position=False)
            started = time.monotonic()
            if k + 1 < len(parts):
                trajectory_id = load(k + 1)
            # The part ends at rest: waiting past its end only lengthens the hover at the joint.
            sleep(max(0.0, float(np.sum(part[:, 0])) + hand_over_s - (time.monotonic() - started)))
    except BaseException as exc:
        try:
            land(commander, takeoff_s, sleep)
        except Exception as landing:
            # The first failure is the one to report; a landing lost with it is worth its words.
            raise FlightError(f"{describe(exc)}; landing failed too: {describe(landing)}") from exc
        raise
    land(commander, takeoff_s, sleep)


def land(commander, duration_s: float, sleep: Callable[[float], None]) -> None:
    """Land straight down at the current yaw (``yaw=None``: a target yaw of 0 would turn the
    Crazyflie on the way down) and stop the motors."""
    commander.land(0.0, duration_s, yaw=None)
    sleep(duration_s + 0.5)
    commander.stop()


def describe(exc: BaseException) -> str:
    """One line for any failure: the message alone for a ``FlightError``, with the kind of
    error otherwise (cflib reports a missing radio or a lost link as a bare ``Exception``)."""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted"
    text = " ".join(str(exc).split()) or "no message"
    return text if isinstance(exc, FlightError) else f"{type(exc).__name__}: {text}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", type=Path, help="the first (or only) part written by visplan export")
    parser.add_argument("--uri", default="radio://0/80/2M/E7E7E7E7E7", help="the Crazyflie's radio URI")
    parser.add_argument("--max-start-distance", type=float, default=0.3, metavar="M",
                        help="how far from under the start the Crazyflie may stand (default %(default)s m)")
    parser.add_argument("--hand-over", type=float, default=0.3, metavar="S",
                        help="hover at each joint between parts (default %(default)s s)")
    args = parser.parse_args(argv)
    try:
        paths = part_files(args.csv)
        parts = [read_pieces(path) for path in paths]
        check_joins(paths, parts)
    except FlightError as exc:
        print(exc, file=sys.stderr)
        return 2
    total_s = sum(float(np.sum(p[:, 0])) for p in parts)
    x, y, z, yaw = start_state(parts[0])
    print(f"{len(parts)} part(s), {sum(len(p) for p in parts)} pieces, {total_s:.1f} s; "
          f"starts at ({x:.3f}, {y:.3f}, {z:.3f}) m, yaw {math.degrees(yaw):.1f} deg")

    # The radio drivers are loaded only to fly, so that the checks above run anywhere.
    import cflib.crtp
    from cflib.crazyflie import Crazyflie
    from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

    # Whatever goes wrong (no radio, no Crazyflie at the URI, a lost link, a failed upload,
    # Ctrl-C), fly() has landed by the time it arrives here: one line says what it was.
    try:
        cflib.crtp.init_drivers()
        with SyncCrazyflie(args.uri, cf=Crazyflie(rw_cache="./cache")) as scf:
            fly(CrazyflieLink(scf), parts, args.max_start_distance, hand_over_s=args.hand_over)
    except (Exception, KeyboardInterrupt) as exc:
        print(f"{args.uri}: flight failed: {describe(exc)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
