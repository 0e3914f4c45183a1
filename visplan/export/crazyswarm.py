"""Crazyswarm2's trajectory CSV: one header row, then one row of 33 numbers per piece.

Columns: ``duration`` (s), then the 8 coefficients of x, y, z (m) and yaw (rad), each in
ascending powers of the piece's local time (s), the layout Crazyswarm2's ``loadcsv`` reads
and cflib's ``Poly4D`` takes unchanged.

A flight that fits in one upload is written to the given path ``F.csv``. A longer one is
written as consecutive parts ``F.csv``, ``F_part2.csv``, ``F_part3.csv`` ... in flight order;
each part starts where the previous one ends, with the same velocity and acceleration.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from visplan.export.poly import N_COEFFS, PiecewisePoly

AXES = ("x", "y", "z", "yaw")


def csv_header() -> str:
    """``duration,x^0,...,x^7,y^0,...,yaw^7``."""
    return ",".join(["duration"] + [f"{axis}^{k}" for axis in AXES for k in range(N_COEFFS)])


def format_csv(poly: PiecewisePoly) -> str:
    """The CSV text of ``poly``, numbers with 17 significant digits (exact doubles)."""
    rows = np.column_stack([poly.durations_s, poly.coeffs.reshape(poly.n_pieces, -1)])
    lines = [csv_header()] + [",".join(f"{v:.17g}" for v in row) for row in rows]
    return "\n".join(lines) + "\n"


def part_paths(out_path: str | os.PathLike[str], n_parts: int) -> list[Path]:
    """File names of ``n_parts`` consecutive uploads: ``F.csv``, ``F_part2.csv``, ..."""
    out_path = Path(out_path)
    return [out_path] + [out_path.with_name(f"{out_path.stem}_part{k}{out_path.suffix}") for k in range(2, n_parts + 1)]


def write_csv_parts(parts: tuple[PiecewisePoly, ...], out_path: str | os.PathLike[str]) -> list[Path]:
    """Write each part to its file (see :func:`part_paths`); returns the paths written."""
    paths = part_paths(out_path, len(parts))
    for path, part in zip(paths, parts, strict=True):
        path.write_text(format_csv(part))
    return paths
