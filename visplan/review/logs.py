"""Flight logs read back: rosbag2 (sqlite3 or MCAP) through ``rosbags``, a plain CSV of time and
pose, and an optional folder of onboard camera frames.

Every reader returns a :class:`FlightLog` on the log's own clock and in the log's own world
frame; :mod:`visplan.review.frames` maps it into the scenario's. Positions in m, angles in rad,
quaternions x, y, z, w (ROS order).
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from visplan.errors import VisplanError

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".bmp")
"""Image files read from a folder of camera frames."""

MAX_CSV_BYTES = 200_000_000
"""Largest CSV log read [bytes]: an hour of poses at 500 Hz takes about 100 MB."""


class LogError(VisplanError):
    """A log (or its folder of frames) that cannot be reviewed; the message names the topic,
    the row or the column."""


@dataclass(frozen=True)
class CameraFrame:
    """One onboard image: its time on the log's clock [s] and its file."""

    t_s: float
    path: Path


@dataclass(frozen=True)
class FlightLog:
    """Poses of one flight as logged.

    ``t_s`` ``(N,)`` strictly increasing seconds on the log's clock, less ``origin_s`` (a bag's
    header stamps, less the first: seconds since 1970 would keep only 0.2 us in a float);
    ``p_log`` ``(N, 3)`` positions [m] and ``yaw_rad`` ``(N,)`` yaw about z (unwrapped) in the
    log's world frame; ``quat_xyzw`` ``(N, 4)`` the attitude where the log holds one (``None``
    for a log of yaw alone: only the level camera can be checked).
    """

    t_s: np.ndarray
    p_log: np.ndarray
    yaw_rad: np.ndarray
    quat_xyzw: np.ndarray | None
    source: str
    """What was read: ``"/cf231/pose (geometry_msgs/msg/PoseStamped)"``, ``"CSV columns t, x, ..."``."""
    frame_id: str | None
    """The world frame the poses are stated in (a bag's ``header.frame_id``); ``None`` when the
    log does not say (a CSV)."""
    camera_frames: tuple[CameraFrame, ...] = ()
    origin_s: float = 0.0
    """The log's clock at ``t_s = 0`` [s]."""

    @property
    def sample_s(self) -> float:
        """Median time between two samples [s]."""
        return float(np.median(np.diff(self.t_s)))


def yaw_of(quat_xyzw: np.ndarray) -> np.ndarray:
    """Yaw about z [rad] of quaternions ``(N, 4)`` x, y, z, w (the z-y-x Euler angle)."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float).T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _from_samples(t_s: np.ndarray, p_log: np.ndarray, quat: np.ndarray | None, yaw: np.ndarray | None,
                  source: str, frame_id: str | None, origin_s: float = 0.0) -> FlightLog:
    """A log of raw samples: sorted by time, repeated stamps dropped, unit quaternions, yaw
    unwrapped; refuses fewer than two samples and non-finite values."""
    if len(t_s) < 2:
        raise LogError(f"{source}: {len(t_s)} pose sample(s), a review needs at least 2")
    order = np.argsort(t_s, kind="stable")
    t_s, p_log = t_s[order], p_log[order]
    keep = np.concatenate([[True], np.diff(t_s) > 0.0])
    t_s, p_log = t_s[keep], p_log[keep]
    if quat is not None:
        raw = quat[order][keep]
        norm = np.linalg.norm(raw, axis=1)
        if not np.all(np.isfinite(norm)) or np.any(norm < 1e-6):
            bad = int(np.flatnonzero(~(norm >= 1e-6))[0])
            raise LogError(f"{source}: sample {bad}: the orientation is not a rotation quaternion")
        unit = raw / norm[:, None]
        quat, yaw = unit, yaw_of(unit)
    else:
        assert yaw is not None
        yaw = yaw[order][keep]
    values = np.column_stack([t_s, p_log, yaw])
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(values), axis=1))[0])
        raise LogError(f"{source}: sample {bad}: time and pose must be finite numbers")
    if len(t_s) < 2:
        raise LogError(f"{source}: every sample has the same time stamp")
    return FlightLog(t_s, p_log, np.unwrap(yaw), quat, source, frame_id, origin_s=origin_s)


# rosbag2 ---------------------------------------------------------------------------------------


def _pose_fields(msg: Any) -> tuple[Any, Any] | None:
    """The position and orientation held by a message: a ``Pose`` reached through ``pose``
    fields (PoseStamped, Odometry's PoseWithCovariance, a type the bag defines) or a
    ``Transform`` through ``transform``; ``None`` when it holds neither."""
    for _ in range(4):
        if hasattr(msg, "position") and hasattr(msg, "orientation"):
            return msg.position, msg.orientation
        if hasattr(msg, "translation") and hasattr(msg, "rotation"):
            return msg.translation, msg.rotation
        inner = getattr(msg, "pose", None)
        msg = inner if inner is not None else getattr(msg, "transform", None)
        if msg is None:
            return None
    return None


def _stamp_ns(msg: Any, received_ns: int) -> int:
    """The header's stamp [ns], or the time the bag received the message when it has none."""
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is None or (stamp.sec == 0 and stamp.nanosec == 0):
        return int(received_ns)
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _bag_samples(stamps_ns: list[int], p: list, q: list, source: str, frame_id: str | None) -> FlightLog:
    origin_ns = min(stamps_ns, default=0)
    t_s = (np.array(stamps_ns, dtype=np.int64) - origin_ns) * 1e-9
    return _from_samples(t_s, np.array(p, dtype=float).reshape(-1, 3), np.array(q, dtype=float).reshape(-1, 4), None,
                         source, frame_id, origin_ns * 1e-9)


@dataclass(frozen=True)
class PoseTopic:
    """A topic of a bag that holds poses (``child_frame``: the body's frame for ``/tf``); lower
    ``rank`` first (``PoseStamped``, ``Odometry``, other types with a pose, ``/tf``)."""

    topic: str
    msgtype: str
    child_frame: str | None
    rank: int

    @property
    def name(self) -> str:
        return f"{self.topic} ({self.msgtype})" if self.child_frame is None else \
            f"{self.topic} child frame {self.child_frame!r} ({self.msgtype})"


def _bag_path(path: Path) -> Path | None:
    """What ``rosbags`` opens for ``path``: a bag's folder (the one of a ``.db3`` or ``.mcap``
    file inside it), or an ``.mcap`` or ``.db3`` file alone (rosbags reads either storage
    without its ``metadata.yaml``); ``None`` when ``path`` is no bag."""
    if path.is_dir():
        return path if (path / "metadata.yaml").is_file() else None
    if path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path if path.suffix in (".db3", ".mcap") else None


@contextmanager
def open_bag(path: Path) -> Iterator[Any]:
    """``rosbags``' reader on what :func:`_bag_path` found for a path (ROS 2 Humble's types
    where the bag stores none); its refusals as ``LogError``."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag2 import ReaderError
        from rosbags.serde import SerdeError
        from rosbags.typesys import Stores, TypesysError, get_typestore
    except ImportError:
        raise LogError("reading a rosbag2 needs rosbags: pip install 'visplan[review]'") from None
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            yield reader
    except (AnyReaderError, ReaderError, SerdeError, TypesysError) as err:
        raise LogError(f"not a readable rosbag2: {err}") from None


def read_bag(path: str | os.PathLike[str], topic: str | None = None, child_frame: str | None = None,
             world_frame: str = "world") -> FlightLog:
    """Poses of one topic of a rosbag2 (a folder with ``metadata.yaml``, sqlite3 or MCAP, or an
    MCAP file alone).

    ``topic``: a topic whose messages hold a pose (``PoseStamped``, ``Odometry``,
    ``PoseWithCovarianceStamped``, a type the bag defines with a ``pose``), or ``/tf`` with
    ``child_frame`` the body's frame. By default the one ``PoseStamped`` topic, else the one
    ``Odometry`` topic, else the one other topic holding a pose, else the one frame ``/tf`` moves
    relative to ``world_frame``; several at the first level found are refused, naming them.
    Types the bag stores its definitions of are read with those; ROS 2 Humble's otherwise.
    """
    bag = _bag_path(Path(path))
    if bag is None:
        raise LogError("not a rosbag2 (a folder with metadata.yaml, or an .mcap or .db3 file)")
    with open_bag(bag) as reader:
        return read_pose_topic(reader, topic, child_frame, world_frame)


def _messages(reader: Any, connections: Sequence[Any]) -> Iterator[tuple[Any, int, Any]]:
    for connection, received_ns, raw in reader.messages(connections=connections):
        yield connection, received_ns, reader.deserialize(raw, connection.msgtype)


def pose_topics(reader: Any, world_frame: str) -> tuple[list[PoseTopic], set[str]]:
    """The topics (and ``/tf`` frames moved relative to ``world_frame``) that hold poses, best
    first, and the parent frames of the ``/tf`` frames that are not."""
    found, other_parents = [], set()
    for connection in reader.connections:
        if connection.msgcount == 0:
            continue
        if connection.msgtype == TF_MESSAGE:
            links = {(t.child_frame_id, t.header.frame_id) for _, _, msg in _messages(reader, [connection])
                     for t in msg.transforms}
            found += [PoseTopic(connection.topic, TF_MESSAGE, child, 3) for child, parent in links
                      if parent.lstrip("/") == world_frame.lstrip("/")]
            other_parents |= {parent for _, parent in links if parent.lstrip("/") != world_frame.lstrip("/")}
            continue
        _, _, first = next(_messages(reader, [connection]))
        if _pose_fields(first) is not None:
            rank = {POSE_STAMPED: 0, ODOMETRY: 1}.get(connection.msgtype, 2)
            found.append(PoseTopic(connection.topic, connection.msgtype, None, rank))
    return sorted(set(found), key=lambda c: (c.rank, c.topic, c.child_frame or "")), other_parents


def read_pose_topic(reader: Any, topic: str | None, child_frame: str | None, world_frame: str) -> FlightLog:
    """The poses of ``topic`` (and ``child_frame`` for ``/tf``) in an open bag
    (:func:`open_bag`), or by default the one :func:`pose_topics` ranks first (see
    :func:`read_bag`)."""
    if topic is None:
        found, other_parents = pose_topics(reader, world_frame)
        if not found and other_parents:
            raise LogError(f"no pose topic, and /tf moves no frame relative to the world frame {world_frame!r} "
                           f"(only relative to {', '.join(map(repr, sorted(other_parents)))}; --log-frame names "
                           "the log's world frame)", "--topic")
        if not found:
            raise LogError(f"no pose topic in the bag (none of its topics, {_topics(reader)}, holds a pose "
                           "or a transform)", "--topic")
        if child_frame is not None:
            found = [c for c in found if c.child_frame == child_frame]
            if not found:
                raise LogError(f"/tf moves no frame {child_frame!r} relative to {world_frame!r}", "--child-frame")
        best = [c for c in found if c.rank == found[0].rank]
        if len(best) != 1:
            raise LogError(f"several pose topics: {', '.join(c.name for c in best)}; pick one with --topic "
                           "(and --child-frame for /tf)", "--topic")
        topic, child_frame = best[0].topic, best[0].child_frame
    connections = [c for c in reader.connections if c.topic == topic]
    if not connections:
        raise LogError(f"no topic {topic!r} in the bag (its topics: {_topics(reader)})", "--topic")
    if connections[0].msgtype == TF_MESSAGE:
        return _read_tf(reader, connections, topic, child_frame, world_frame)
    t, p, q, frame_ids = [], [], [], set()
    for connection, received_ns, msg in _messages(reader, connections):
        pose = _pose_fields(msg)
        if pose is None:
            raise LogError(f"{topic} ({connection.msgtype}) holds no pose", "--topic")
        position, orientation = pose
        t.append(_stamp_ns(msg, received_ns))
        p.append((position.x, position.y, position.z))
        q.append((orientation.x, orientation.y, orientation.z, orientation.w))
        frame_ids.add(getattr(getattr(msg, "header", None), "frame_id", ""))
    source = f"{topic} ({connections[0].msgtype})"
    frame_id = _one_frame(frame_ids, source)
    return _bag_samples(t, p, q, source, frame_id)


def _read_tf(reader: Any, connections: Sequence[Any], topic: str, child_frame: str | None,
             world_frame: str) -> FlightLog:
    if child_frame is None:
        raise LogError(f"{topic} holds transforms: name the body's frame with --child-frame", "--child-frame")
    t, p, q, parents = [], [], [], set()
    for _, received_ns, msg in _messages(reader, connections):
        for transform in msg.transforms:
            if transform.child_frame_id.lstrip("/") != child_frame.lstrip("/"):
                continue
            parents.add(transform.header.frame_id)
            t.append(_stamp_ns(transform, received_ns))
            tr, rot = transform.transform.translation, transform.transform.rotation
            p.append((tr.x, tr.y, tr.z))
            q.append((rot.x, rot.y, rot.z, rot.w))
    source = f"{topic} child frame {child_frame!r} ({TF_MESSAGE})"
    if not t:
        raise LogError(f"{topic} never moves the frame {child_frame!r}", "--child-frame")
    frame_id = _one_frame(parents, source)
    return _bag_samples(t, p, q, source, frame_id)


def _one_frame(frame_ids: set[str], source: str) -> str | None:
    stated = {f for f in frame_ids if f}
    if len(stated) > 1:
        raise LogError(f"{source}: poses in several frames ({', '.join(sorted(stated))}); a review needs one")
    return stated.pop() if stated else None


def _topics(reader: Any) -> str:
    return ", ".join(sorted({c.topic for c in reader.connections})) or "none"


# CSV -------------------------------------------------------------------------------------------

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}


@dataclass(frozen=True)
class ColumnMap:
    """Which CSV column holds what (header names). The orientation is the quaternion where all
    four of ``qx, qy, qz, qw`` are columns of the file, else ``yaw``."""

    t: str = "t"
    """Time, in ``time_unit``."""
    x: str = "x"
    y: str = "y"
    z: str = "z"
    """Position [m]."""
    yaw: str = "yaw"
    """Yaw about z, in ``yaw_unit``."""
    qx: str = "qx"
    qy: str = "qy"
    qz: str = "qz"
    qw: str = "qw"
    time_unit: str = "s"
    """One of s, ms, us, ns."""
    yaw_unit: str = "rad"
    """rad or deg."""

    def __post_init__(self) -> None:
        if self.time_unit not in TIME_UNITS:
            raise LogError(f"time_unit must be one of {', '.join(TIME_UNITS)}, got {self.time_unit!r}", "--columns")
        if self.yaw_unit not in ANGLE_UNITS:
            raise LogError(f"yaw_unit must be rad or deg, got {self.yaw_unit!r}", "--columns")


COLUMN_PRESETS: Mapping[str, ColumnMap] = {
    "plain": ColumnMap(),
    # cflib's LogConfig of the state estimate, written with the log's timestamp (ms since the
    # Crazyflie booted) and the estimator's yaw, which cflib reports in degrees.
    "cflib": ColumnMap(t="timestamp", x="stateEstimate.x", y="stateEstimate.y", z="stateEstimate.z",
                       yaw="stateEstimate.yaw", qx="stateEstimate.qx", qy="stateEstimate.qy",
                       qz="stateEstimate.qz", qw="stateEstimate.qw", time_unit="ms", yaw_unit="deg"),
}


def parse_column_map(text: str) -> ColumnMap:
    """``--columns``: a preset name (``plain``, ``cflib``), or ``key=column`` pairs separated by
    commas, on top of a preset given first (``cflib,t=time``) or of ``plain``."""
    known = {f.name for f in fields(ColumnMap)}
    parts = [p.strip() for p in text.split(",") if p.strip()]
    base = COLUMN_PRESETS["plain"]
    if parts and "=" not in parts[0]:
        if parts[0] not in COLUMN_PRESETS:
            raise LogError(f"unknown preset {parts[0]!r} (presets: {', '.join(COLUMN_PRESETS)})", "--columns")
        base, parts = COLUMN_PRESETS[parts[0]], parts[1:]
    changes = {}
    for part in parts:
        key, sep, value = (s.strip() for s in part.partition("="))
        if not sep or key not in known or not value:
            raise LogError(f"expected key=column with a key among {', '.join(sorted(known))}, got {part!r}",
                           "--columns")
        changes[key] = value
    return replace(base, **changes)


def read_csv(path: str | os.PathLike[str], columns: ColumnMap = ColumnMap()) -> FlightLog:
    """Poses from a CSV with one header row (comma separated), named by ``columns``."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_CSV_BYTES:
            raise LogError(f"larger than {MAX_CSV_BYTES // 1_000_000} MB")
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except OSError as err:
        raise LogError(f"cannot be read: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise LogError("not a text file") from None
    if not rows:
        raise LogError("empty: expected a header row naming the columns")
    header = [h.strip() for h in rows[0]]
    quaternion = all(getattr(columns, k) in header for k in ("qx", "qy", "qz", "qw"))
    wanted = ["t", "x", "y", "z", *(("qx", "qy", "qz", "qw") if quaternion else ("yaw",))]
    missing = [f"{k}={getattr(columns, k)!r}" for k in wanted if getattr(columns, k) not in header]
    if missing:
        raise LogError(f"no column {', '.join(missing)} (the header holds {', '.join(header)}); "
                       "map them with --columns", "--columns")
    index = [header.index(getattr(columns, k)) for k in wanted]
    # Blank lines (a file's trailing newlines) hold no sample.
    numbered = [(r + 2, row) for r, row in enumerate(rows[1:]) if any(cell.strip() for cell in row)]
    data = np.empty((len(numbered), len(wanted)))
    for r, (line, row) in enumerate(numbered):
        for c, (key, i) in enumerate(zip(wanted, index)):
            cell = row[i].strip() if i < len(row) else ""
            try:
                data[r, c] = float(cell)
            except ValueError:
                raise LogError(f"row {line}, column {getattr(columns, key)!r}: not a number: {cell!r}") from None
    t_s = data[:, 0] * TIME_UNITS[columns.time_unit]
    source = "CSV columns " + ", ".join(getattr(columns, k) for k in wanted)
    if quaternion:
        return _from_samples(t_s, data[:, 1:4], data[:, 4:8], None, source, None)
    return _from_samples(t_s, data[:, 1:4], None, data[:, 4] * ANGLE_UNITS[columns.yaw_unit], source, None)


# Camera frames ---------------------------------------------------------------------------------

_NUMBER = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)")


def read_camera_frames(folder: str | os.PathLike[str]) -> tuple[CameraFrame, ...]:
    """Images in ``folder`` named by their time on the log's clock: ``1718031234.125.png`` in
    seconds, or a whole number of 16 digits or more in nanoseconds (a ROS stamp), as
    ``1718031234125000000.jpg``. Files of other names are refused, naming the first."""
    folder = Path(folder)
    if not folder.is_dir():
        raise LogError(f"{folder}: not a folder", "--frames")
    found = []
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in FRAME_SUFFIXES:
            continue
        stem = path.name[: -len(path.suffix)]
        if not _NUMBER.fullmatch(stem):
            raise LogError(f"{path.name}: a frame's name must be its time (seconds, or nanoseconds)", "--frames")
        t_s = int(stem) * 1e-9 if stem.isdigit() and len(stem) >= 16 else float(stem)
        found.append(CameraFrame(t_s, path))
    if not found:
        raise LogError(f"{folder}: no image ({', '.join(FRAME_SUFFIXES)})", "--frames")
    return tuple(sorted(found, key=lambda f: f.t_s))


def load_log(path: str | os.PathLike[str], topic: str | None = None, child_frame: str | None = None,
             world_frame: str = "world", columns: ColumnMap = ColumnMap(),
             frames_dir: str | os.PathLike[str] | None = None) -> FlightLog:
    """A flight log by its kind: a CSV file (``.csv``), else a rosbag2 (its folder, the ``.db3`` /
    ``.mcap`` file inside it, or an ``.mcap`` file alone); ``frames_dir`` a folder of camera frames."""
    path = Path(path)
    try:
        if not path.exists():
            raise LogError("no such file or folder")
        if path.is_file() and path.suffix.lower() == ".csv":
            log = read_csv(path, columns)
        elif _bag_path(path) is not None:
            log = read_bag(path, topic, child_frame, world_frame)
        else:
            raise LogError("neither a CSV file (.csv) nor a rosbag2 (a folder with metadata.yaml, or an .mcap file)")
    except LogError as err:
        raise err.with_path(path) from None
    if frames_dir is not None:
        log = replace(log, camera_frames=read_camera_frames(frames_dir))
    return log
