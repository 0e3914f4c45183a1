"""Crazyswarm2's trajectory CSV: one header row, then one row of 33 numbers per piece.

Columns: ``duration`` (s), then the 8 coefficients of x, y, z (m) and yaw (rad), each in
ascending powers of the piece's local time (s), the layout Crazyswarm2's ``loadcsv`` reads
and cflib's ``Poly4D`` takes unchanged.

A flight that fits in one upload is written to the given path ``F.csv``. A longer one is
written as consecutive parts ``F.csv``, ``F_part2.csv``, ``F_part3.csv`` ... in flight order;
each part ends at rest where the next one starts. Every file holds at least two pieces:
Crazyswarm2's reader (``np.loadtxt`` without ``ndmin``) turns a one-row file into a flat array.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from visplan.atomic import write_atomic
from visplan.errors import VisplanError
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


def stale_parts(out_path: str | os.PathLike[str], n_parts: int) -> list[Path]:
    """Existing ``F_partN`` files with ``N > n_parts``: left by an earlier, longer export."""
    out_path = Path(out_path)
    pattern = re.compile(re.escape(out_path.stem) + r"_part(\d+)" + re.escape(out_path.suffix))
    if not out_path.parent.is_dir():
        return []
    numbers = {}
    for path in out_path.parent.iterdir():
        match = pattern.fullmatch(path.name)
        if match and int(match.group(1)) > n_parts:
            numbers[path] = int(match.group(1))
    return sorted(numbers, key=numbers.__getitem__)


def write_csv_parts(
    parts: tuple[PiecewisePoly, ...], out_path: str | os.PathLike[str]
) -> tuple[list[Path], list[Path]]:
    """Write each part to its file (see :func:`part_paths`) and remove the stale ones; returns
    the paths written and the paths removed."""
    if any(part.n_pieces < 2 for part in parts):
        raise VisplanError("every part needs at least two pieces (PiecewisePoly.part makes them)")
    paths = part_paths(out_path, len(parts))
    for path, part in zip(paths, parts, strict=True):
        write_atomic(path, format_csv(part))
    stale = stale_parts(out_path, len(parts))
    for path in stale:
        path.unlink()
    return paths, stale
