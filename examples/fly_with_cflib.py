"""Fly an exported trajectory on a Crazyflie with cflib's high-level commander.

    visplan run scenario.json --out traj.json
    visplan export traj.json --format crazyswarm-csv --out flight.csv
    python examples/fly_with_cflib.py flight.csv --uri radio://0/80/2M/E7E7E7E7E7

The script takes off to the flight's first point, flies to it, runs the trajectory and
lands. A flight exported as several parts (``flight.csv``, ``flight_part2.csv``, ...) is
double-buffered: two parts share the 4 KiB trajectory memory, and the next part is uploaded
into the free half while the current one flies, so the joints stay smooth. The Crazyflie needs
a position estimate (motion capture, Lighthouse or Loco) in the frame the scenario uses.
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from cflib.crazyflie.mem import MemoryElement, Poly4D

COLUMNS = 33
"""duration and 8 coefficients for each of x, y, z, yaw."""

PIECE_BYTES = 132
"""One packed ``Poly4D``: 32 float32 coefficients and a float32 duration."""


def read_pieces(path: str | Path) -> np.ndarray:
    """``(P, 33)`` rows of a Crazyswarm2 trajectory CSV (header skipped)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))[1:]
    pieces = np.array([[float(v) for v in row[:COLUMNS]] for row in rows if row], dtype=float)
    if pieces.ndim != 2 or pieces.shape[1] != COLUMNS:
        raise ValueError(f"{path}: expected {COLUMNS} columns per piece")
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


def start_state(pieces: np.ndarray) -> tuple[float, float, float, float]:
    """``(x, y, z, yaw)`` at the trajectory's first instant: the constant coefficients."""
    return float(pieces[0, 1]), float(pieces[0, 9]), float(pieces[0, 17]), float(pieces[0, 25])


def fly(uri: str, parts: Sequence[np.ndarray], takeoff_s: float = 3.0, approach_s: float = 4.0) -> None:
    """Take off, fly to the start, run the parts back to back, land."""
    # The radio drivers are loaded only to fly, so that the packing above imports anywhere.
    import cflib.crtp
    from cflib.crazyflie import Crazyflie
    from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

    cflib.crtp.init_drivers()
    with SyncCrazyflie(uri, cf=Crazyflie(rw_cache="./cache")) as scf:
        cf = scf.cf
        trajectory_mem = cf.mem.get_mems(MemoryElement.TYPE_TRAJ)[0]
        commander = cf.high_level_commander
        # Two halves of the memory when the flight comes in parts: one flies, one loads.
        half = PIECE_BYTES * max(len(p) for p in parts) if len(parts) > 1 else 0

        def load(k: int) -> int:
            offset = (k % 2) * half
            upload(trajectory_mem, parts[k], offset)
            commander.define_trajectory(1 + k % 2, offset, len(parts[k]))
            return 1 + k % 2

        trajectory_id = load(0)
        x, y, z, yaw = start_state(parts[0])
        commander.takeoff(z, takeoff_s, yaw=None)
        time.sleep(takeoff_s + 0.5)
        commander.go_to(x, y, z, yaw, approach_s)
        time.sleep(approach_s + 0.5)
        for k, part in enumerate(parts):
            commander.start_trajectory(trajectory_id, time_scale=1.0, relative_position=False)
            started = time.monotonic()
            if k + 1 < len(parts):
                trajectory_id = load(k + 1)
            time.sleep(max(0.0, float(np.sum(part[:, 0])) - (time.monotonic() - started)))
        commander.land(0.0, takeoff_s)
        time.sleep(takeoff_s + 0.5)
        commander.stop()


def part_files(first: Path) -> list[Path]:
    """``F.csv`` and the ``F_part2.csv``, ``F_part3.csv`` ... that follow it, in order."""
    files = [first]
    for k in range(2, 1000):
        following = first.with_name(f"{first.stem}_part{k}{first.suffix}")
        if not following.exists():
            break
        files.append(following)
    return files


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", type=Path, help="the first (or only) part written by visplan export")
    parser.add_argument("--uri", default="radio://0/80/2M/E7E7E7E7E7", help="the Crazyflie's radio URI")
    args = parser.parse_args()
    parts = [read_pieces(path) for path in part_files(args.csv)]
    total_s = sum(float(np.sum(p[:, 0])) for p in parts)
    x, y, z, yaw = start_state(parts[0])
    print(f"{len(parts)} part(s), {sum(len(p) for p in parts)} pieces, {total_s:.1f} s; "
          f"starts at ({x:.3f}, {y:.3f}, {z:.3f}) m, yaw {math.degrees(yaw):.1f} deg")
    fly(args.uri, parts)


if __name__ == "__main__":
    main()
