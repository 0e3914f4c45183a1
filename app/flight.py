"""The *Flight* folder: a flown flight loaded into one browser, reviewed against its room and
drawn beside the room's plan.

*Load a flight* (viser's upload button) takes one file from the page: a rosbag2's ``.mcap`` or
``.db3`` file alone, a ``.zip`` of the bag's folder (``metadata.yaml`` and its storage files; a
folder of camera frames named by their time may ride along in it), or a ``.csv`` of time and
pose. The review (:mod:`visplan.review`) re-checks the flown states against the room's scenario
and compares them with its plan; the browser then shows the flown path (its own colour, red where
a watched PoI was lost), a timeline of its own over the log (*Flight log time*, apart from the
plan's *Timeline*), the margins chart on the flown states, and the synthetic onboard view from
the flown pose beside the real frame nearest that time, the tags the detector finds outlined in
both. Scene nodes live under ``/flight`` in the browser's own scene.

The work runs on threads of the browser's own (:class:`LatestOnly`), never on viser's event
loop: an upload is unpacked, read and reviewed there, and an upload (or *Review*) sent while
another is under way supersedes it; the one running finishes unseen. A refusal (not a log, no
pose topic, another frame, too large) is one line in the folder and a notification, and what was
shown stays. docs/review.md describes the folder, docs/limits.md its limits.
"""

from __future__ import annotations

import dataclasses
import io
import math
import shutil
import sys
import tempfile
import threading
import traceback
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path, PurePosixPath
from typing import Any

import cv2
import numpy as np
import viser
import viser.uplot

from visplan.crosscheck import detect_tags, tag_detector
from visplan.errors import echo
from visplan.metrics import VIOLATION_TOL
from visplan.render import Renderer
from visplan.review import (
    FlightLog,
    FlightReview,
    LogError,
    LogFrame,
    ReviewOptions,
    format_summary,
    logs,
    parse_column_map,
    read_camera_frames,
    read_csv,
    review,
)
from visplan.review.logs import FRAME_SUFFIXES
from visplan.review.report import nearest_frame, worst_visibility
from visplan.simulate import Trajectory

from . import meshes
from . import viser_adapter as adapter
from .layers import DRONE_SCALE, PATH_SPACING_M
from .panels import add_margin_chart, downsample, with_cursor
from .plan import Plan

MAX_UPLOAD_BYTES = 100_000_000
"""Largest file *Load a flight* takes [bytes]: refused from its declared size before any of it is
buffered. An hour of PoseStamped at 100 Hz is about 60 MB in sqlite3; a minute of the AI-deck's
frames at 10 Hz about 30 MB."""
MAX_UNPACKED_BYTES = 400_000_000
"""Largest total a ``.zip`` upload may unpack to [bytes] (what its members declare, and what they
really inflate to)."""
MAX_ZIP_MEMBERS = 20_000
"""Most files a ``.zip`` upload may hold."""
MAX_FRAME_PX = 4096
"""Largest side of a camera frame shown [px]; a larger one is named, not decoded."""
FRAME_MATCH_S = 0.5
"""A real frame is shown beside the synthetic view when it is this close to the log time [s]."""
UPLOAD_SUFFIXES = (".mcap", ".db3", ".zip", ".csv")
AUTOMATIC_TOPIC = "(the log's one pose topic)"
"""The *Pose topic* choice that lets the reader find the topic (:func:`visplan.review.read_bag`)."""
MAX_LOSS_LINES = 6
"""Losses listed in the folder's status; the rest are counted."""

FLOWN_RGB = (0, 190, 230)
"""The flown path where every watched PoI stayed in view."""
LOST_RGB = (230, 30, 30)
"""The flown path where a watched PoI was out of view (any camera model) or hidden."""
UNCHECKED_RGB = (150, 215, 235)
"""The flown path outside the states checked (the take-off and landing)."""
FLOWN_DRONE_RGB = (0, 120, 160)
_TAG_RGB = (40, 220, 60)
_CHART_LABELS = ("FoV h", "FoV v", "in front", "occlusion", "collision", "stand-off")
TILTED_MARGINS = ("fov_h", "fov_v", "front", "occlusion", "collision", "standoff")
"""The margins charted (``margins`` of :class:`visplan.review.FlightReview`), the camera tilted
with the body; a log without attitude charts the level camera's (``fov_h_level``, ...)."""

OPTION_LABELS = {
    "--topic": "Pose topic", "--child-frame": "Pose topic", "--log-frame": "World frame",
    "--offset": "Offset [m]", "--yaw": "Yaw [deg]", "--time-zero": "Time zero [s]",
    "--plan-start": "Plan start [s]", "--hold": "Hold [s]", "--plan": "the room's plan",
    "--columns": "CSV columns", "--window": "the states checked",
}
"""The review's command-line options, as the folder names its controls (longest first below, so
that ``--plan-start`` is not read as ``--plan``)."""


# Uploads ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Upload:
    """A file a browser loaded, unpacked in a folder of its own (removed when no longer shown)."""

    name: str
    """The file's name on the user's machine (what messages name)."""
    folder: Path
    log_path: Path
    """A bag's folder, its ``.mcap`` or ``.db3`` file alone, or a CSV."""
    kind: str
    """``"bag"`` or ``"csv"``."""
    frames_dir: Path | None = None


def _shown_name(name: str) -> str:
    """A file name as the folder shows it: its last part, printable, not too long."""
    base = PurePosixPath(str(name).replace("\\", "/")).name or "upload"
    return base if base.isprintable() and len(base) <= 80 else echo(base)


def unpack_upload(name: str, content: bytes, folder: Path) -> Upload:
    """Write an uploaded file into ``folder`` (a ``.zip`` unpacked) and find the log in it;
    ``LogError`` for a file that holds no log, or one past the limits."""
    shown = _shown_name(name)
    suffix = PurePosixPath(shown).suffix.lower()
    if suffix not in UPLOAD_SUFFIXES:
        raise LogError("not a flight log: load a bag's .mcap or .db3 file, a .zip of the bag's folder "
                       "(its camera frames in a folder of it), or a .csv of time and pose")
    if len(content) > MAX_UPLOAD_BYTES:
        raise LogError(f"{len(content) / 1e6:.0f} MB, larger than the {MAX_UPLOAD_BYTES // 1_000_000} MB a flight "
                       "upload may be (docs/limits.md)")
    if suffix != ".zip":
        path = folder / f"log{suffix}"
        path.write_bytes(content)
        return Upload(shown, folder, path, "csv" if suffix == ".csv" else "bag")
    root = folder / "zip"
    _unzip(content, root)
    return _find_log(shown, folder, root)


def _unzip(content: bytes, root: Path) -> None:
    """Unpack a zip into ``root``: every member under it (no absolute path, no ``..``), within
    :data:`MAX_ZIP_MEMBERS` and :data:`MAX_UNPACKED_BYTES` whatever the members declare."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(content))
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError):
        raise LogError("not a zip archive") from None
    with archive:
        members = [m for m in archive.infolist() if not m.is_dir()]
        if len(members) > MAX_ZIP_MEMBERS:
            raise LogError(f"the zip holds {len(members)} files; at most {MAX_ZIP_MEMBERS} (docs/limits.md)")
        if sum(m.file_size for m in members) > MAX_UNPACKED_BYTES:
            raise LogError(f"the zip unpacks to more than {MAX_UNPACKED_BYTES // 1_000_000} MB (docs/limits.md)")
        left = MAX_UNPACKED_BYTES
        for member in members:
            parts = PurePosixPath(member.filename.replace("\\", "/")).parts
            if not parts or member.filename.startswith(("/", "\\")) or ".." in parts or ":" in parts[0]:
                raise LogError(f"the zip names a file outside its folder: {echo(member.filename)}")
            # A Mac's archiver adds resource forks that are no files of the bag.
            if parts[0] == "__MACOSX" or parts[-1].startswith("._"):
                continue
            target = root.joinpath(*parts)
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                with archive.open(member) as source, target.open("wb") as sink:
                    while chunk := source.read(1 << 20):
                        left -= len(chunk)
                        if left < 0:
                            raise LogError(f"the zip unpacks to more than {MAX_UNPACKED_BYTES // 1_000_000} MB "
                                           "(docs/limits.md)")
                        sink.write(chunk)
            except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as err:
                raise LogError(f"{echo(member.filename)} in the zip cannot be unpacked: {err}") from None
            except RuntimeError:  # zipfile's word for an encrypted member
                raise LogError(f"{echo(member.filename)} in the zip is encrypted") from None


def _relative(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix() or "."


def _find_log(name: str, folder: Path, root: Path) -> Upload:
    """The log in an unpacked zip: one bag folder (``metadata.yaml``), else one ``.mcap``, ``.db3``
    or ``.csv`` file; the camera frames, when it holds images, in one folder."""
    files = sorted(p for p in root.rglob("*") if p.is_file())
    bags = [p.parent for p in files if p.name == "metadata.yaml"]
    if len(bags) > 1:
        raise LogError(f"the zip holds {len(bags)} bags ({', '.join(_relative(b, root) for b in bags[:4])}): "
                       "zip one bag's folder")
    if bags:
        log_path, kind = bags[0], "bag"
    else:
        logs_found = [p for p in files if p.suffix.lower() in (".mcap", ".db3", ".csv")]
        if len(logs_found) != 1:
            what = ", ".join(_relative(p, root) for p in logs_found[:4]) if logs_found else "none"
            raise LogError(f"the zip must hold one bag folder (with metadata.yaml) or one .mcap, .db3 or .csv file; "
                           f"it holds {what}")
        log_path = logs_found[0]
        kind = "csv" if log_path.suffix.lower() == ".csv" else "bag"
    image_dirs = sorted({p.parent for p in files if p.suffix.lower() in FRAME_SUFFIXES})
    if len(image_dirs) > 1:
        raise LogError(f"camera frames in {len(image_dirs)} folders of the zip "
                       f"({', '.join(_relative(d, root) for d in image_dirs[:4])}): put them in one folder")
    return Upload(name, folder, log_path, kind, image_dirs[0] if image_dirs else None)


# Reading and reviewing -------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightOptions:
    """The review's options, as the folder's controls give them (docs/review.md, *Frames* and *Time*)."""

    topic: str | None = None
    """A pose topic as :func:`read_log` lists it (``"/cf231/pose (geometry_msgs/msg/PoseStamped)"``);
    ``None``: the log's one pose topic."""
    world_frame: str = "world"
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    time_zero_s: float | None = None
    compare_plan: bool = True
    """Review against the room's plan as well as its scenario."""
    plan_start_s: float | None = None
    hold_s: float = 2.0
    columns: str = "plain"
    """A CSV's column map (``--columns``: a preset, ``key=column`` pairs)."""

    def frame(self) -> LogFrame:
        return LogFrame(tuple(float(v) for v in self.offset_m), math.radians(self.yaw_deg),  # type: ignore[arg-type]
                        self.world_frame.strip() or "world", self.time_zero_s)

    def review_options(self) -> ReviewOptions:
        return ReviewOptions(plan_start_s=self.plan_start_s, hold_s=self.hold_s)


def optional_seconds(text: str, option: str) -> float | None:
    """A text box of seconds left blank for the default: ``None``, or the finite number typed."""
    if not str(text).strip():
        return None
    try:
        value = float(text)
    except ValueError:
        raise LogError(f"expected a number of seconds, or nothing, got {echo(text)}", option) from None
    if not math.isfinite(value):
        raise LogError(f"expected a finite number of seconds, got {echo(text)}", option)
    return value


def read_log(upload: Upload, options: FlightOptions,
             on_topics: Callable[[tuple[str, ...]], None] = lambda topics: None) -> FlightLog:
    """The upload's poses and camera frames; ``on_topics`` is told a bag's pose topics (the
    *Pose topic* choices) before they are read, also when the reading then fails."""
    if upload.kind == "csv":
        on_topics(())
        log = read_csv(upload.log_path, parse_column_map(options.columns))
    else:
        with logs.open_bag(upload.log_path) as reader:
            found, _ = logs.pose_topics(reader, options.world_frame)
            on_topics(tuple(c.name for c in found))
            topic = child_frame = None
            if options.topic is not None:
                chosen = next((c for c in found if c.name == options.topic), None)
                if chosen is None:
                    raise LogError(f"{echo(options.topic)} is not a pose topic of this log", "--topic")
                topic, child_frame = chosen.topic, chosen.child_frame
            log = logs.read_pose_topic(reader, topic, child_frame, options.world_frame)
    if upload.frames_dir is not None:
        log = dataclasses.replace(log, camera_frames=read_camera_frames(upload.frames_dir))
    return log


def plan_trajectory(plan: Plan) -> Trajectory:
    """The room's plan as the trajectory ``visplan run`` writes (what was exported and flown)."""
    return Trajectory(plan.scenario, "cvf", plan.scenario.planner.dt, plan.t_s, plan.state, plan.input,
                      [list(ids) for ids in plan.active], plan.reached, plan.time_to_goal_s)


@dataclass(frozen=True)
class Reviewed:
    """One flight reviewed, and what its browser draws of it."""

    upload: Upload
    review: FlightReview
    against: str
    """What it was reviewed against: the scenario's name, with its plan or alone."""
    segments: np.ndarray
    """The flown path ``(S, 2, 3)`` [m, scenario frame], thinned."""
    colors: np.ndarray
    """``(S, 2, 3)`` uint8: :data:`FLOWN_RGB`, :data:`LOST_RGB` or :data:`UNCHECKED_RGB`."""
    renderer: Renderer
    chart_range: tuple[float, float]


def review_upload(upload: Upload, options: FlightOptions, plan: Plan | None,
                  on_topics: Callable[[tuple[str, ...]], None] = lambda topics: None) -> Reviewed:
    """Read and review an upload against the room's last plan (its scenario, and the plan itself
    with ``options.compare_plan``)."""
    if plan is None:
        raise LogError("the room has no valid plan yet: load the flight once its scenario is planned")
    log = read_log(upload, options, on_topics)
    if options.compare_plan and not plan.final:
        raise LogError("the room's plan is a preview while an object is dragged: review once it is planned whole")
    trajectory = plan_trajectory(plan) if options.compare_plan else None
    result = review(log, plan.scenario, trajectory, options.frame(), options.review_options())
    against = f"scenario {plan.scenario.name!r} " + ("and the room's plan" if trajectory is not None else "alone")
    segments, colors = flown_path(result)
    return Reviewed(upload, result, against, segments, colors, Renderer(plan.scenario), chart_range(result))


def flown_states(review: FlightReview) -> np.ndarray:
    """``(N,)`` per flown sample: 0 outside the states checked, 1 in view, 2 a watched PoI lost."""
    flown = review.flown
    rank = np.zeros(len(flown.t_s), dtype=np.int8)
    rows = np.searchsorted(flown.t_s, review.t_s)
    rank[rows] = np.where(worst_visibility(review) > VIOLATION_TOL, 2, 1)
    return rank


def flown_path(review: FlightReview, spacing_m: float = PATH_SPACING_M) -> tuple[np.ndarray, np.ndarray]:
    """The flown path as line segments and their colours: a point kept every ``spacing_m`` of its
    length and on both sides of every change of colour, so that a loss is red from its first
    sample to its last whatever the thinning; a segment takes the worse colour of its ends."""
    p = review.flown.state[:, :3]
    rank = flown_states(review)
    length_m = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    _, spaced = np.unique(np.floor(length_m / spacing_m), return_index=True)
    change = np.flatnonzero(np.diff(rank) != 0)
    keep = np.unique(np.concatenate([spaced, change, change + 1, [len(p) - 1]]))
    segments = np.stack([p[keep[:-1]], p[keep[1:]]], axis=1)
    worst = np.maximum(rank[keep[:-1]], rank[keep[1:]])
    palette = np.array([UNCHECKED_RGB, FLOWN_RGB, LOST_RGB], dtype=np.uint8)
    colors = np.repeat(palette[worst][:, None, :], 2, axis=1)
    return segments, colors


def charted(review: FlightReview) -> tuple[str, ...]:
    """The margins the chart draws: the camera tilted with the body, or level for a log of yaw alone."""
    if review.attitude:
        return TILTED_MARGINS
    return tuple(f"{name}_level" if name in ("fov_h", "fov_v", "front") else name for name in TILTED_MARGINS)


def chart_range(review: FlightReview) -> tuple[float, float]:
    """The chart's y range: the closest margin at each state, from its lowest to zero or above."""
    rows = np.stack([review.margins[name] for name in charted(review)])
    closest = np.max(np.where(np.isfinite(rows), rows, -np.inf), axis=0)
    closest = closest[np.isfinite(closest)]
    low = float(closest.min()) if closest.size else -1.0
    high = max(float(closest.max()) if closest.size else 0.0, 0.0)
    pad = 0.05 * max(high - low, 1e-3)
    return low - pad, high + pad


def flight_chart_data(reviewed: Reviewed, t_now: float, max_points: int = 400) -> tuple[np.ndarray, ...]:
    """The charted margins over the states checked (m, positive = violated), a zero line and the
    cursor at ``t_now``; a margin that does not apply (no PoI watched) runs along the bottom."""
    result = reviewed.review
    idx = downsample(len(result.t_s), max_points)
    low, high = reviewed.chart_range
    series = [np.nan_to_num(np.asarray(result.margins[name], dtype=float)[idx], nan=low, posinf=high, neginf=low)
              for name in charted(result)]
    return with_cursor(result.t_s[idx], [*series, np.zeros(len(idx))], t_now, low, high)


def summary_text(reviewed: Reviewed) -> str:
    """What the folder says of a review: what was read, against what, the verdict and the losses."""
    result, log = reviewed.review, reviewed.review.flown.log
    frames = f", {len(log.camera_frames)} camera frames" if log.camera_frames else ""
    attitude = "with attitude" if result.attitude else "yaw alone (the level camera is checked)"
    alignment = result.alignment
    start = "" if alignment is None else (f"; the plan starts at {alignment.plan_start_s:.2f} s "
                                          f"({'given' if alignment.how == 'given' else 'fitted'}), "
                                          f"{100 * alignment.rms_m:.1f} cm rms from the flight")
    verdict = ("**every watched PoI stayed in view**" if result.in_view else
               f"**{len(result.losses)} visibility loss{'es' if len(result.losses) != 1 else ''}**")
    lines = format_summary(result).splitlines()
    breaches = [line for line in lines if line.startswith(("lost ", "broke "))]
    tracking = [line for line in lines if line.startswith("tracking ")]
    listed = breaches[:MAX_LOSS_LINES] + (
        [f"and {len(breaches) - MAX_LOSS_LINES} more"] if len(breaches) > MAX_LOSS_LINES else [])
    return "\n\n".join([
        f"**Flight {reviewed.upload.name}**: {log.source}, {len(log.t_s)} samples at {1.0 / log.sample_s:.0f} Hz, "
        f"{attitude}{frames}; reviewed against {reviewed.against}{start}.",
        f"{verdict} on {len(result.t_s)} states checked, {result.t_s[0]:.2f} s to {result.t_s[-1]:.2f} s"
        + (f"; {tracking[0]}." if tracking else "."),
        *(["\n".join(f"- {line}" for line in listed)] if listed else []),
        "*Flight log time* below scrubs the log (the *Timeline* above replays the plan).",
    ])


def panel_message(name: str, error: LogError) -> str:
    """A refusal as the folder words it: the file, then the message with the command line's
    options named as the folder's controls."""
    text = str(error)
    for option in sorted(OPTION_LABELS, key=len, reverse=True):
        text = text.replace(option, f"*{OPTION_LABELS[option]}*")
    return f"{name}: {text}" if name else text


# The onboard view ------------------------------------------------------------------------------


def outline_tags(grey: np.ndarray, detector: Any, caption: str) -> np.ndarray:
    """``grey`` as RGB with every tag the detector finds outlined and numbered, and a caption."""
    image = cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)
    for tag_id, quad in sorted(detect_tags(detector, grey).items()):
        corners = np.rint(quad).astype(np.int32)
        cv2.polylines(image, [corners], True, _TAG_RGB, 2, cv2.LINE_AA)
        cv2.putText(image, str(tag_id), (int(corners[0, 0]), int(corners[0, 1]) - 4), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, _TAG_RGB, 1, cv2.LINE_AA)
    _caption(image, caption)
    return image


def _caption(image: np.ndarray, text: str) -> None:
    # OpenCV's fonts draw ASCII only: other characters of a file name are shown as escapes.
    text = text.encode("ascii", "backslashreplace").decode("ascii")
    cv2.putText(image, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def _read_frame(path: Path) -> np.ndarray | str:
    """A camera frame in grey, or why it is not shown (a side above :data:`MAX_FRAME_PX`, an
    image OpenCV cannot read): its size is read from its header before anything is decoded."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as header:
            width, height = header.size
    except (OSError, UnidentifiedImageError, Image.DecompressionBombError):
        return "not an image"
    if max(width, height) > MAX_FRAME_PX:
        return f"{width} x {height} px: too large"
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return "not readable" if grey is None else grey


def onboard_image(reviewed: Reviewed, k: int, detector: Any) -> np.ndarray:
    """At flown sample ``k``: the synthetic view from the flown pose (level camera at the flown
    position and yaw) and, where the log came with frames, the real frame nearest in time beside
    it, the tags the detector finds outlined in both. RGB."""
    flown = reviewed.review.flown
    synthetic = outline_tags(reviewed.renderer.render(flown.state[k]), detector, "synthetic")
    frames = flown.log.camera_frames
    if not frames:
        return synthetic
    t_log_s = flown.time_zero_log_s + float(flown.t_s[k])
    frame = nearest_frame(frames, t_log_s)
    height = synthetic.shape[0]
    grey: np.ndarray | str = f"no frame within {FRAME_MATCH_S:g} s"
    if frame is not None and abs(frame.t_s - t_log_s) <= FRAME_MATCH_S:
        grey = _read_frame(frame.path)
        if isinstance(grey, str):
            grey = f"{frame.path.name}: {grey}"
    if isinstance(grey, str):
        real = np.full_like(synthetic, 90)
        _caption(real, grey)
    else:
        assert frame is not None
        fitted = cv2.resize(grey, (max(1, round(grey.shape[1] * height / grey.shape[0])), height),
                            interpolation=cv2.INTER_AREA)
        real = outline_tags(fitted, detector, f"{frame.path.name} ({frame.t_s - t_log_s:+.2f} s)")
    gap = np.full((height, 4, 3), 255, dtype=np.uint8)
    return np.concatenate([synthetic, gap, real], axis=1)


# Threads ---------------------------------------------------------------------------------------


class LatestOnly:
    """Runs what is submitted on a thread of its own, one call at a time; a call submitted while
    another runs replaces any still waiting (only the newest matters), and the thread ends when
    nothing waits."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._lock = threading.Lock()
        self._waiting: Callable[[], None] | None = None
        self._thread: threading.Thread | None = None
        self._closed = False

    def submit(self, call: Callable[[], None]) -> None:
        with self._lock:
            if self._closed:
                return
            self._waiting = call
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()

    def _run(self) -> None:
        while True:
            with self._lock:
                call, self._waiting = self._waiting, None
                if call is None:
                    self._thread = None
                    return
            try:
                call()
            except Exception:  # noqa: BLE001 - a bug in one call must not end the browser's thread
                traceback.print_exc(file=sys.stderr)

    def idle(self) -> bool:
        with self._lock:
            return self._thread is None

    def close(self) -> None:
        """Take no more calls and drop the one waiting (one running finishes)."""
        with self._lock:
            self._closed = True
            self._waiting = None


# The folder ------------------------------------------------------------------------------------


@dataclass
class FlightGui:
    """The *Flight* folder's controls."""

    status: viser.GuiMarkdownHandle
    upload: viser.GuiUploadButtonHandle
    topic: viser.GuiDropdownHandle
    world_frame: viser.GuiTextHandle
    offset: viser.GuiVector3Handle
    yaw: viser.GuiNumberHandle
    time_zero: viser.GuiTextHandle
    compare_plan: viser.GuiCheckboxHandle
    plan_start: viser.GuiTextHandle
    hold: viser.GuiNumberHandle
    columns: viser.GuiTextHandle
    again: viser.GuiButtonHandle
    clear: viser.GuiButtonHandle
    time: viser.GuiSliderHandle
    onboard: viser.GuiImageHandle
    chart: viser.GuiUplotHandle


LOAD_HINT = ("A bag's .mcap or .db3 file, a .zip of the bag's folder (camera frames named by their time may "
             f"ride along in a folder of it), or a .csv of time and pose; at most {MAX_UPLOAD_BYTES // 1_000_000} MB.")
LEGEND = (f"<small>Flown path: <b style='color:rgb{FLOWN_RGB}'>every watched PoI in view</b>, "
          f"<b style='color:rgb{LOST_RGB}'>a watched PoI lost</b>, "
          f"<b style='color:rgb{UNCHECKED_RGB}'>not checked</b> (take-off, landing).</small>")


def _make_gui(client: viser.ClientHandle, order: float, camera_shape: tuple[int, int]) -> FlightGui:
    gui = client.gui
    with gui.add_folder("Flight", order=order, expand_by_default=False):
        status = gui.add_markdown(f"<small>{LOAD_HINT}</small>")
        upload = gui.add_upload_button("Load a flight", icon=viser.Icon.UPLOAD, mime_type=",".join(UPLOAD_SUFFIXES),
                                       hint=LOAD_HINT)
        time_slider = gui.add_slider("Flight log time [s]", 0.0, 1.0, 0.01, 0.0, disabled=True,
                                     hint="Seconds from the log's time zero (the take-off); not the plan's Timeline.")
        onboard = gui.add_image(np.zeros((*camera_shape, 3), dtype=np.uint8), label="Onboard: synthetic | real frame",
                                format="jpeg")
        chart = add_margin_chart(gui, _CHART_LABELS, "Flown margins [m] (> 0 violated)",
                                 {"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(auto=True)})
        gui.add_markdown(LEGEND)
        with gui.add_folder("Log options", expand_by_default=False):
            topic = gui.add_dropdown("Pose topic", [AUTOMATIC_TOPIC], initial_value=AUTOMATIC_TOPIC,
                                     hint="The topic (or /tf frame) the poses are read from, when the log has several.")
            world_frame = gui.add_text("World frame", "world", hint="The frame the bag's poses must be stated in.")
            offset = gui.add_vector3("Offset [m]", (0.0, 0.0, 0.0), step=0.01,
                                     hint="The log's origin in the scenario's frame.")
            yaw = gui.add_number("Yaw [deg]", 0.0, step=1.0, hint="The log's x axis in the scenario's frame.")
            time_zero = gui.add_text("Time zero [s]", "", hint="Seconds after the log's first sample; blank: the take-off.")
            compare_plan = gui.add_checkbox("Compare with the room's plan", True,
                                            hint="Align the flight with the room's plan and check the PoIs it watched.")
            plan_start = gui.add_text("Plan start [s]", "", hint="When the plan's flight started; blank: fitted.")
            hold = gui.add_number("Hold [s]", 2.0, min=0.0, step=0.5, hint="Seconds after the plan's end still checked.")
            columns = gui.add_text("CSV columns", "plain", hint="A preset (plain, cflib) or key=column pairs.")
            again = gui.add_button("Review", hint="Review the last flight loaded again, with these options, against "
                                                  "the room as it is now.")
        clear = gui.add_button("Clear flight")
    return FlightGui(status, upload, topic, world_frame, offset, yaw, time_zero, compare_plan, plan_start, hold,
                     columns, again, clear, time_slider, onboard, chart)


class Flight:
    """One browser's flight: its folder, the upload it shows (and one waiting for a *Review*), its
    scene nodes under ``/flight``, and the threads that review and draw it.

    ``room_plan()`` is the browser's room's last plan (``None`` while it has none), read when a
    review starts. ``reviewer`` is :func:`review_upload` (a test slows it down).
    """

    def __init__(self, client: viser.ClientHandle, room_plan: Callable[[], Plan | None], order: float = 35.0,
                 camera_shape: tuple[int, int] = (324, 324), reviewer: Callable[..., Reviewed] = review_upload):
        self.client = client
        self.room_plan = room_plan
        self.reviewer = reviewer
        self.gui = _make_gui(client, order, camera_shape)
        self.lock = threading.Lock()
        self.generation = 0
        """Counts the uploads, *Review* presses and clears: a review finished under an older count is dropped."""
        self.shown: Reviewed | None = None
        self.waiting: Upload | None = None
        """An upload read but not reviewed (its topic to choose, an option to fix), for *Review*."""
        self.topics: tuple[str, ...] = ()
        self.reviews = LatestOnly(f"visplan-flight-{client.client_id}")
        self.views = LatestOnly(f"visplan-flight-view-{client.client_id}")
        self.detector = tag_detector()
        self.path_node: viser.LineSegmentsHandle | None = None
        self.drone_node: viser.FrameHandle | None = None
        self.closed = False
        adapter.limit_uploads(client, self.gui.upload, MAX_UPLOAD_BYTES, self._refuse_size)
        self.gui.upload.on_upload(self._uploaded)
        self.gui.again.on_click(self._again)
        self.gui.clear.on_click(self._clear)
        self.gui.time.on_update(self._scrubbed)

    # Callbacks run on viser's event loop: they read the controls, in message order, and hand the
    # work to the browser's flight threads.
    async def _uploaded(self, event) -> None:
        if event.client_id is None:
            return
        file = self.gui.upload.value
        # viser keeps the last upload's bytes in the button's state; the job holds them now.
        adapter.forget_upload(self.gui.upload)
        self._start(file.name, file.content, fresh=True)

    async def _again(self, event) -> None:
        if event.client_id is not None:
            self._start(None, None, fresh=False)

    async def _clear(self, event) -> None:
        if event.client_id is not None:
            self.clear()

    async def _scrubbed(self, event) -> None:
        if event.client_id is None:
            return
        with self.lock:
            shown, generation = self.shown, self.generation
        if shown is not None:
            self.views.submit(partial(self._show_time, shown, generation, float(self.gui.time.value)))

    def options(self, fresh: bool) -> FlightOptions:
        """The review's options from the controls; ``fresh``: a new upload, whose topic the log's
        own choice is (the one chosen belonged to the last log)."""
        g = self.gui
        topic = None if fresh or g.topic.value == AUTOMATIC_TOPIC else str(g.topic.value)
        offset = tuple(float(v) for v in g.offset.value)
        return FlightOptions(topic, str(g.world_frame.value), offset, float(g.yaw.value),  # type: ignore[arg-type]
                             optional_seconds(g.time_zero.value, "--time-zero"), bool(g.compare_plan.value),
                             optional_seconds(g.plan_start.value, "--plan-start"), float(g.hold.value),
                             str(g.columns.value))

    def _start(self, name: str | None, content: bytes | None, fresh: bool) -> None:
        try:
            options = self.options(fresh)
        except LogError as error:
            self._say(panel_message("", error), error=True)
            return
        with self.lock:
            self.generation += 1
            generation = self.generation
            known = self.waiting or (self.shown.upload if self.shown is not None else None)
        if content is None and known is None:
            self._say("Load a flight first.", error=True)
            return
        shown_name = _shown_name(name) if name is not None else known.name if known is not None else ""
        self._say(f"Reviewing {shown_name} ...")
        self.reviews.submit(partial(self._review, generation, name, content, known, options))

    # The browser's review thread.
    def _review(self, generation: int, name: str | None, content: bytes | None, known: Upload | None,
                options: FlightOptions) -> None:
        fresh = None
        try:
            if name is not None and content is not None:
                fresh = _unpacked(name, content)
            upload = fresh or known
            assert upload is not None
            reviewed = self.reviewer(upload, options, self.room_plan(), partial(self._list_topics, generation))
        except LogError as error:
            self._refused(generation, fresh, _named(name, known), error)
            return
        except Exception as error:  # noqa: BLE001 - a log no reader expected must not end the server
            traceback.print_exc(file=sys.stderr)
            self._refused(generation, fresh, _named(name, known),
                          LogError(f"cannot be read ({type(error).__name__}: {error})"))
            return
        self._publish(generation, reviewed)

    def _list_topics(self, generation: int, topics: tuple[str, ...]) -> None:
        with self.lock:
            if generation != self.generation:
                return
            self.topics = topics
        options = [AUTOMATIC_TOPIC, *topics]
        if tuple(self.gui.topic.options) != tuple(options):
            self.gui.topic.options = options
        if self.gui.topic.value not in options:
            self.gui.topic.value = AUTOMATIC_TOPIC

    def _refused(self, generation: int, upload: Upload | None, name: str, error: LogError) -> None:
        """A refusal: said in the folder, what was shown stays; a file that was read is kept for
        *Review* (a topic to choose, an option to fix)."""
        with self.lock:
            current = generation == self.generation and not self.closed
            if current and upload is not None:
                upload, self.waiting = self.waiting, upload
        if upload is not None:
            _remove(upload, self._kept())
        if not current:
            return
        several = len(self.topics) > 1 and "several pose topics" in error.message
        text = panel_message(name, error)
        if several:
            text += " Choose one under *Log options*, *Pose topic*, and press *Review*."
        kept = self.shown
        self._say(text + (f" (Still showing {kept.upload.name}.)" if kept is not None else ""), error=True)

    def _publish(self, generation: int, reviewed: Reviewed) -> None:
        with self.lock:
            current = generation == self.generation and not self.closed
            if current:
                old, self.shown = self.shown, reviewed
                self.waiting = None
        if not current:
            _remove(reviewed.upload, self._kept())
            return
        if old is not None and old.upload is not reviewed.upload:
            _remove(old.upload, self._kept())
        result = reviewed.review
        first_loss_s = result.losses[0].start_s if result.losses else float(result.t_s[0])
        t_s = result.flown.t_s
        with self.client.atomic():
            self.path_node = self.client.scene.add_line_segments(
                "/flight/path", reviewed.segments, reviewed.colors, thickness=0.03)
            self.gui.status.content = summary_text(reviewed)
            slider = self.gui.time
            slider.min, slider.max = float(t_s[0]), float(max(t_s[-1], t_s[0] + 0.01))
            slider.disabled = False
            slider.value = first_loss_s
            self.gui.chart.title = "Flown margins [m] (> 0 violated; " + (
                "camera tilted with the body)" if result.attitude else "level camera: the log holds no attitude)")
            self.gui.chart.scales = {"x": viser.uplot.Scale(time=False, auto=True),
                                     "y": viser.uplot.Scale(range=reviewed.chart_range)}
        self._show_time(reviewed, generation, first_loss_s)

    # The browser's view thread.
    def _show_time(self, reviewed: Reviewed, generation: int, t_s: float) -> None:
        """The flown drone, the onboard views and the chart's cursor at log time ``t_s``."""
        flown = reviewed.review.flown
        k = min(max(int(np.searchsorted(flown.t_s, t_s, side="right")) - 1, 0), len(flown.t_s) - 1)
        image = onboard_image(reviewed, k, self.detector)
        chart = flight_chart_data(reviewed, t_s)
        y = flown.state[k]
        if flown.quat_xyzw is not None:
            x, qy, z, w = (float(v) for v in flown.quat_xyzw[k])
            wxyz = (w, x, qy, z)
        else:
            wxyz = meshes.quat_z(float(y[3]))
        with self.lock:
            if generation != self.generation or self.closed:
                return
            with self.client.atomic():
                position = (float(y[0]), float(y[1]), float(y[2]))
                if self.drone_node is None:
                    self.drone_node = self.client.scene.add_frame("/flight/drone", show_axes=False,
                                                                  position=position, wxyz=wxyz)
                    body = meshes.crazyflie_mesh(DRONE_SCALE)
                    self.client.scene.add_mesh_simple("/flight/drone/body", body.vertices, body.faces,
                                                      color=FLOWN_DRONE_RGB)
                else:
                    self.drone_node.position, self.drone_node.wxyz = position, wxyz
                self.gui.onboard.image = image
                self.gui.chart.data = chart

    # State.
    def _kept(self) -> set[Path]:
        with self.lock:
            return {u.folder for u in (self.waiting, self.shown.upload if self.shown else None) if u is not None}

    def _say(self, text: str, error: bool = False) -> None:
        self.gui.status.content = f"**⚠ {text}**" if error else text
        if error:
            self.client.add_notification("Flight", text.replace("*", ""), auto_close_seconds=8.0, color="red")

    def _refuse_size(self, name: str, size_bytes: int) -> None:
        error = LogError(f"{size_bytes / 1e6:.0f} MB, larger than the {MAX_UPLOAD_BYTES // 1_000_000} MB a flight "
                         "upload may be (docs/limits.md)")
        kept = self.shown
        self._say(panel_message(_shown_name(name), error)
                  + (f" (Still showing {kept.upload.name}.)" if kept is not None else ""), error=True)

    def clear(self) -> None:
        """Forget the flight: its drawing, its timeline, its files."""
        with self.lock:
            self.generation += 1
            uploads = [u for u in (self.waiting, self.shown.upload if self.shown else None) if u is not None]
            self.shown = self.waiting = None
            path, drone = self.path_node, self.drone_node
            self.path_node = self.drone_node = None
        for upload in uploads:
            _remove(upload, set())
        if self.closed:
            return
        with self.client.atomic():
            for node in (path, drone):
                if node is not None:
                    node.remove()
            self.gui.time.disabled = True
            self.gui.status.content = f"<small>{LOAD_HINT}</small>"

    def close(self) -> None:
        """The browser left: stop its threads (a review running finishes unseen) and remove its files."""
        self.reviews.close()
        self.views.close()
        with self.lock:
            self.closed = True
        self.clear()


def _remove(upload: Upload, kept: set[Path]) -> None:
    if upload.folder not in kept:
        shutil.rmtree(upload.folder, ignore_errors=True)


def _named(name: str | None, known: Upload | None) -> str:
    """The file a review's message names: the one just loaded, else the one reviewed again."""
    if name is not None:
        return _shown_name(name)
    return known.name if known is not None else ""


def _unpacked(name: str, content: bytes) -> Upload:
    """:func:`unpack_upload` into a temporary folder of its own, removed again if it is refused."""
    folder = Path(tempfile.mkdtemp(prefix="visplan-flight-"))
    try:
        return unpack_upload(name, content, folder)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def add_flight_folder(client: viser.ClientHandle, room_plan: Callable[[], Plan | None], order: float = 35.0,
                      camera_shape: tuple[int, int] = (324, 324)) -> Flight:
    """The *Flight* folder of one browser (call when it connects; :meth:`Flight.close` when it leaves)."""
    return Flight(client, room_plan, order, camera_shape)
