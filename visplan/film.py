"""The onboard camera along a run: films, and the frames where a baseline loses its tag.

``film`` renders the synthetic AI-deck view (:mod:`visplan.render`) at each frame of a
trajectory, beside a top view with the path flown so far, and writes an MP4 (OpenCV's
``mp4v``) or a GIF. ``baseline_views`` finds, on the bundled Fig. 6 / Fig. 11 and hardware
scenario analogs, the moments where a baseline planner loses a watched tag while the CVF
keeps it in sight, and writes each as a PNG: the two onboard views and both paths.

Tags are outlined where ``cv2.aruco`` finds them (green), so a lost tag is a lost
detection, not only a geometric claim.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from visplan.atomic import WriteError, atomic_path
from visplan.crosscheck import detect_tags, expected_tag_views, sample_times, tag_detector
from visplan.errors import VisplanError, echo
from visplan.render import Renderer
from visplan.scenario import ScenarioError, check_flight_time

VIEW_PX = 324
"""Side of each panel of a film frame [px] (the AI-deck's image size)."""

BASELINE_CASES = (
    ("fig6_fov45", "naive"),
    ("fig11_one_obstacle", "naive"),
    ("fig11_one_obstacle", "straight"),
    ("hw1_waypoints", "straight"),
    ("hw1_waypoints", "naive"),
    ("hw2_heights", "straight"),
)
"""Scenario analogs (``assets/scenarios``) and the baselines filmed against the CVF on them."""

_GREEN = (60, 200, 60)
_RED = (40, 40, 220)
_ORANGE = (0, 150, 255)
_BLUE = (200, 110, 30)
_GREY = (150, 150, 150)


@dataclass(frozen=True)
class TopView:
    """Pixel frame of a floor-plan drawing: world ``(x, y)`` [m] to image ``(col, row)``."""

    lo_xy: np.ndarray
    scale_px_per_m: float
    size_px: int

    @classmethod
    def of(cls, scn, size_px: int = VIEW_PX, border_px: int = 12) -> TopView:
        lo = np.asarray(scn.workspace.min_xy, dtype=float)
        hi = np.asarray(scn.workspace.max_xy, dtype=float)
        scale = (size_px - 2 * border_px) / float(max(hi - lo))
        centre_offset = 0.5 * (size_px - scale * (hi - lo))
        return cls(lo - centre_offset / scale, scale, size_px)

    def px(self, xy) -> np.ndarray:
        """Image coordinates ``(..., 2)`` of floor-plan points, y up."""
        xy = np.asarray(xy, dtype=float)
        col = (xy[..., 0] - self.lo_xy[0]) * self.scale_px_per_m
        row = self.size_px - (xy[..., 1] - self.lo_xy[1]) * self.scale_px_per_m
        return np.stack([col, row], axis=-1)

    def background(self, scn) -> np.ndarray:
        """Workspace, obstacles (darker when taller) and PoIs, BGR ``(size, size, 3)``."""
        img = np.full((self.size_px, self.size_px, 3), 255, dtype=np.uint8)
        corners = self.px(np.array([scn.workspace.min_xy, [scn.workspace.max_xy[0], scn.workspace.min_xy[1]],
                                    scn.workspace.max_xy, [scn.workspace.min_xy[0], scn.workspace.max_xy[1]]]))
        cv2.fillPoly(img, [np.rint(corners).astype(np.int32)], (235, 235, 235))
        cv2.polylines(img, [np.rint(corners).astype(np.int32)], True, (120, 120, 120), 1, cv2.LINE_AA)
        floor, ceiling = scn.workspace.floor, scn.workspace.ceiling
        for obstacle in scn.obstacles:
            height = min(max((obstacle.top(scn.workspace) - floor) / (ceiling - floor), 0.0), 1.0)
            shade = int(200 - 110 * height)
            pts = np.rint(self.px(np.array(obstacle.polygon))).astype(np.int32)
            cv2.fillPoly(img, [pts], (shade, shade, shade), cv2.LINE_AA)
        for poi in scn.pois:
            cv2.circle(img, tuple(np.rint(self.px(poi.position[:2])).astype(int)), 4, (0, 0, 0), -1, cv2.LINE_AA)
        return img

    def path(self, img: np.ndarray, states: np.ndarray, colour, thickness: int = 2) -> None:
        if len(states) >= 2:
            pts = np.rint(self.px(states[:, :2]) * 16).astype(np.int32)
            cv2.polylines(img, [pts], False, colour, thickness, cv2.LINE_AA, 4)

    def pose(self, img: np.ndarray, scn, y: np.ndarray, watched, colour) -> None:
        """The vehicle, its horizontal field of view and lines of sight to watched PoIs."""
        centre = self.px(y[:2])
        reach = 0.6 * self.size_px / self.scale_px_per_m / 4.0
        ah = scn.camera.half_fov_h
        for side in (-ah, ah):
            tip = self.px(y[:2] + reach * np.array([math.cos(y[3] + side), math.sin(y[3] + side)]))
            cv2.line(img, _ipt(centre), _ipt(tip), colour, 1, cv2.LINE_AA)
        for poi_id in watched:
            cv2.line(img, _ipt(centre), _ipt(self.px(scn.poi(poi_id).position[:2])), _ORANGE, 1, cv2.LINE_AA)
        cv2.circle(img, _ipt(centre), 5, colour, -1, cv2.LINE_AA)


def _ipt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def annotated_view(renderer: Renderer, detector, scn, y, watched, label: str) -> tuple[np.ndarray, dict]:
    """The onboard view as BGR with found tags outlined and a caption; also, per watched
    PoI, whether it was found."""
    grey = renderer.render(y)
    detected = detect_tags(detector, grey)
    img = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    for tag_id, quad in detected.items():
        pts = np.rint(quad).astype(np.int32)
        cv2.polylines(img, [pts], True, _GREEN, 2, cv2.LINE_AA)
        cv2.putText(img, str(tag_id), _ipt(pts[0] + [0, -4]), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _GREEN, 1, cv2.LINE_AA)
    found = {poi_id: scn.poi(poi_id).tag_id in detected for poi_id in watched}
    _caption(img, label)
    return img, found


def _caption(img: np.ndarray, text: str, row: int = 16) -> None:
    # OpenCV's Hershey fonts draw ASCII only (and a lone surrogate crashes the call): other
    # characters of an id are shown as escapes.
    text = text.encode("ascii", "backslashreplace").decode("ascii")
    cv2.putText(img, text, (6, row), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, row), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def _progress(done: int, total: int, stream) -> None:
    """A one-line progress bar, redrawn in place at each whole percent (a log that is not
    a terminal gets a hundred lines at most)."""
    if done != total and 100 * done // max(total, 1) == 100 * (done - 1) // max(total, 1):
        return
    width = 30
    filled = int(round(width * done / max(total, 1)))
    stream.write(f"\rfilm [{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames")
    if done == total:
        stream.write("\n")
    stream.flush()


def film_frames(traj, fps: float):
    """Yield ``(index, count, frame)``: BGR ``(324, 648, 3)``, onboard view left, top view right,
    at ``fps`` frames per second of simulated time."""
    scn = traj.scenario
    renderer = Renderer(scn)
    detector = tag_detector()
    top = TopView.of(scn, VIEW_PX)
    background = top.background(scn)
    top.path(background, traj.state, (215, 215, 215), 1)
    index = sample_times(traj.t, fps)
    frame = np.zeros((0,))
    for n, k in enumerate(index):
        # Frames between two states of a run with a long step show the same state: drawn once.
        if n == 0 or k != index[n - 1]:
            frame = _state_frame(traj, k, renderer, detector, top, background)
        yield n, len(index), frame


def _state_frame(traj, k: int, renderer: Renderer, detector, top: TopView, background: np.ndarray) -> np.ndarray:
    scn = traj.scenario
    y = traj.state[k]
    watched = traj.active_pois[min(k, len(traj.active_pois) - 1)]
    view, found = annotated_view(renderer, detector, scn, y, watched, f"{traj.planner}  t = {traj.t[k]:5.1f} s")
    lost = [poi_id for poi_id, ok in found.items() if not ok]
    if lost:
        _caption(view, "not found: " + ", ".join(lost), row=VIEW_PX - 10)
    plan = background.copy()
    top.path(plan, traj.state[: k + 1], _BLUE)
    top.pose(plan, scn, y, watched, _RED if lost else _GREEN)
    return np.hstack([view, plan])


MAX_FPS = 60.0
"""Highest frame rate of a film [frames per second of flight]."""
MAX_GIF_FRAMES = 1200
"""Longest GIF film [frames] (150 s of flight at 8 fps): a GIF is held whole in memory until it
is written, about 0.2 MB a frame; longer runs are filmed as MP4, which is streamed."""


def film(traj_path, out_path, *, fps: float | None = None, progress=None) -> None:
    """Write the film of the trajectory file ``traj_path`` to ``out_path`` (``.mp4``/``.gif``).

    ``fps``: frames per second of simulated time (and of the film: it plays in real time), at
    most :data:`MAX_FPS`; default 15 for MP4 and 8 for GIF (the AI-deck's own rate), which keeps
    GIFs small. A run may last :data:`visplan.scenario.MAX_FLIGHT_S` (an MP4 of 60,000 frames at
    15 fps); each state is drawn once however many frames show it.
    A progress bar goes to the stream ``progress`` (none by default).

    The film is written next to ``out_path`` and renamed over it once complete and read back
    (:func:`visplan.atomic.atomic_path`): a full disk or a failed encoder raises
    ``WriteError`` and leaves an earlier film as it was. A bad trajectory raises
    ``ScenarioError`` naming the file and the field.
    """
    from visplan.simulate import load_trajectory

    out_path = Path(out_path)
    gif = out_path.suffix.lower() == ".gif"
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, int | float) or not 0.0 < fps <= MAX_FPS):
        raise VisplanError(f"expected a number of frames per second in (0, {MAX_FPS:g}], got {echo(fps)}", "fps")
    traj = load_trajectory(traj_path)
    try:
        check_flight_time(traj.dt, len(traj.t) - 1)
    except ScenarioError as err:
        raise err.with_path(traj_path) from None
    fps = float(fps if fps is not None else (8.0 if gif else 15.0))
    if gif and len(sample_times(traj.t, fps)) > MAX_GIF_FRAMES:
        n_frames = len(sample_times(traj.t, fps))
        raise WriteError(out_path, f"a GIF of {n_frames} frames at {fps:g} fps; at most {MAX_GIF_FRAMES} "
                         "(docs/limits.md): film it as .mp4")
    with atomic_path(out_path) as tmp:
        if gif:
            _write_gif(traj, tmp, fps, progress)
        else:
            _write_mp4(traj, tmp, out_path, fps, progress)


def _write_mp4(traj, tmp: Path, out_path: Path, fps: float, progress) -> None:
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter.fourcc(*"mp4v"), fps, (2 * VIEW_PX, VIEW_PX))
    if not writer.isOpened():
        raise WriteError(out_path, "OpenCV cannot write an mp4v video here")
    try:
        for n, total, frame in film_frames(traj, fps):
            writer.write(frame)
            if progress is not None:
                _progress(n + 1, total, progress)
    finally:
        writer.release()
    # OpenCV's writer reports no error: a full disk gives a file cut short, found by its boxes.
    if not _mp4_complete(tmp):
        raise WriteError(out_path, f"the video came out incomplete ({tmp.stat().st_size} bytes; is the disk full?)")


def _mp4_complete(path: Path) -> bool:
    """Whether an MP4 file is whole: its top-level boxes fill it exactly and include the
    index (``moov``), which the writer appends last (ISO/IEC 14496-12 box headers)."""
    size = path.stat().st_size
    kinds = set()
    with open(path, "rb") as f:
        at = 0
        while at < size:
            f.seek(at)
            header = f.read(16)
            if len(header) < 8:
                return False
            length = int.from_bytes(header[:4], "big")
            if length == 1 and len(header) == 16:
                length = int.from_bytes(header[8:16], "big")
            elif length == 0:
                length = size - at
            if length < 8:
                return False
            kinds.add(header[4:8])
            at += length
    return at == size and b"moov" in kinds


def _write_gif(traj, tmp: Path, fps: float, progress) -> None:
    from PIL import Image

    images = []
    for n, total, frame in film_frames(traj, fps):
        # A 64-colour palette per frame: the views are grey with a few coloured marks,
        # and a palette image is an eighth of the RGB one to hold until the file is written.
        images.append(Image.fromarray(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)).quantize(64))
        if progress is not None:
            _progress(n + 1, total, progress)
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(round(1000.0 / fps)), loop=0)


def _loss_frame(scn, cvf, other, rate_hz: float):
    """A frame where ``other`` has lost a watched tag that the CVF, at the same moment,
    keeps in view and detected: the middle of the longest run of such frames, preferring
    runs where geometry calls the tag hidden (occluded or outside the view) over mere
    missed detections. Returns ``(cvf index, other index, poi id, reason)`` or ``None``."""
    renderer = Renderer(scn)
    detector = tag_detector()
    losses = []
    for k_other in sample_times(other.t, rate_hz):
        k_cvf = int(np.argmin(np.abs(cvf.t - other.t[k_other])))
        watched = other.active_pois[min(k_other, len(other.active_pois) - 1)]
        cvf_watched = cvf.active_pois[min(k_cvf, len(cvf.active_pois) - 1)]
        loss = None
        for entry in expected_tag_views(scn, other.state[k_other], watched, renderer.pinhole):
            if entry["expect"] == "visible" or entry["poi"] not in cvf_watched:
                continue
            _, found = annotated_view(renderer, detector, scn, other.state[k_other], [entry["poi"]], "")
            _, cvf_found = annotated_view(renderer, detector, scn, cvf.state[k_cvf], [entry["poi"]], "")
            if not found[entry["poi"]] and cvf_found[entry["poi"]]:
                score = 2 if entry["expect"] == "hidden" else 1
                if loss is None or score > loss[0]:
                    loss = (score, k_cvf, int(k_other), entry["poi"], entry["reason"])
        losses.append(loss)
    best = None
    start = 0
    for end in range(1, len(losses) + 1):
        run_ends = end == len(losses) or losses[end] is None or losses[start] is None or (
            losses[end][0] != losses[start][0]
        )
        if not run_ends:
            continue
        if losses[start] is not None:
            key = (losses[start][0], end - start)
            if best is None or key > best[0]:
                best = (key, losses[(start + end - 1) // 2])
        start = end
    return None if best is None else best[1][1:]


def baseline_views(out_dir, *, cases=BASELINE_CASES, rate_hz: float = 8.0) -> list[Path]:
    """Write a PNG per case where the baseline loses a tag the CVF keeps; return their paths.

    Each image: the CVF's onboard view, the baseline's at the same moment, and a top view
    with both paths and poses (CVF blue, baseline red).
    """
    from visplan.scenario import load_bundled_scenario
    from visplan.simulate import simulate

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    runs = {}
    for name, baseline in cases:
        scn = load_bundled_scenario(name)
        if name not in runs:
            runs[name] = simulate(scn, planner="cvf")
        cvf = runs[name]
        other = simulate(scn, planner=baseline)
        loss = _loss_frame(scn, cvf, other, rate_hz)
        if loss is None:
            continue
        k_cvf, k_other, poi_id, reason = loss
        renderer = Renderer(scn)
        detector = tag_detector()
        t = other.t[k_other]
        left, _ = annotated_view(renderer, detector, scn, cvf.state[k_cvf], [poi_id], f"cvf  t = {t:.1f} s")
        middle, _ = annotated_view(
            renderer, detector, scn, other.state[k_other], [poi_id], f"{baseline}  t = {t:.1f} s"
        )
        _caption(middle, f"{poi_id} lost ({reason})", row=VIEW_PX - 10)
        top = TopView.of(scn, VIEW_PX)
        plan = top.background(scn)
        top.path(plan, cvf.state, _BLUE)
        top.path(plan, other.state, _RED)
        top.pose(plan, scn, cvf.state[k_cvf], [poi_id], _BLUE)
        top.pose(plan, scn, other.state[k_other], [poi_id], _RED)
        _caption(plan, f"{name}: cvf (blue), {baseline} (red)")
        path = out_dir / f"{name}_{baseline}.png"
        cv2.imwrite(str(path), np.hstack([left, middle, plan]))
        written.append(path)
    return written
