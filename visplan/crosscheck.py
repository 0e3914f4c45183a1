"""The detection cross-check: what OpenCV's tag detector finds in the rendered views, against
what the geometry says it must see.

:func:`expected_tag_views` is the geometry's answer for one state, :func:`detect_tags` the
detector's for one image; :func:`crosscheck_states` and :func:`crosscheck` compare the two over
many states, and ``visplan film`` outlines what :func:`detect_tags` finds.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from visplan.camera import Pinhole, lens_fold_radius, poi_in_camera
from visplan.geometry import sight_blocked
from visplan.render import Renderer
from visplan.scenario import Scenario
from visplan.tags import tag_corners, tag_mounts

TAG_MARGIN_PX = 5.0
"""How far inside the image every corner of a tag must be for the detector to be expected
to find it [px]."""
TAG_MIN_WIDTH_PX = 20.0
"""Smallest tag width the detector is expected to find [px] (docs/method.md, the camera view)."""


def tag_detector() -> cv2.aruco.ArucoDetector:
    """OpenCV's AprilTag 36h11 detector, no corner refinement, two parameters changed.

    * ``minDistanceToBorder = 0``: adaptive thresholding draws a dark halo around a tag's
      white quiet zone and OpenCV groups that halo's contour with the marker's; when the
      halo reaches the image border the whole group is dropped, though the marker itself
      is well inside. Which tags are in view is decided by the corners' margin instead
      (:func:`expected_tag_views`).
    * ``perspectiveRemoveIgnoredMarginPerCell = 0.3``: the default 0.13 of a 4-pixel cell
      rounds down to no margin, so each bit is read over its whole cell, and the unrefined
      corners (on the centres of the outermost black pixels, half a pixel inside the true
      edge) shift cell boundaries enough at 3 pixels a cell to flip bits of a 20-25 px tag.
    """
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    params = cv2.aruco.DetectorParameters()
    params.minDistanceToBorder = 0
    params.perspectiveRemoveIgnoredMarginPerCell = 0.3
    return cv2.aruco.ArucoDetector(dictionary, params)


def detect_tags(detector: cv2.aruco.ArucoDetector, image: np.ndarray) -> dict[int, np.ndarray]:
    """Tag id -> its corners ``(4, 2)`` [px] in ArUco's order, of every tag found in ``image``."""
    corners, ids, _ = detector.detectMarkers(image)
    return {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


def expected_tag_views(
    scn: Scenario, y: np.ndarray, poi_ids, pinhole: Pinhole, mounts: np.ndarray | None = None
) -> list[dict]:
    """What geometry says the detector must see of each watched tag from state ``y``.

    Per PoI a dict with ``expect`` and its ``reason``:

    * ``"visible"``: the lines of sight to a 5 x 5 grid over the black square, its corners
      included, are clear; every corner is :data:`TAG_MARGIN_PX` inside the image; the tag
      is at least :data:`TAG_MIN_WIDTH_PX` across both ways (between opposite sides);
    * ``"hidden"``: the PoI itself, the tag's centre, is occluded (``"occluded"``), a
      corner is behind the camera (``"behind"``), or the centre is outside the image
      (``"outside"``);
    * ``"marginal"`` otherwise: partly outside the image (``"cut"``; OpenCV may still
      decode it, with the image border for an edge), within the margin (``"border"``),
      too small (``"small"``) or occluded in part (``"partly occluded"``): OpenCV
      still finds a tag with a sliver of one column missing, and not one with a corner
      cell covered, so between the two the answer is the detector's tolerance, not a fact
      of geometry.

    Also ``corners_px``, the projected corners ``(4, 2)`` in ArUco's order (``None`` when
    behind), and ``width_px``. ``mounts``: :func:`tag_mounts` of ``scn``, if already known.
    """
    y = np.asarray(y, dtype=float)
    out = []
    grid = np.linspace(0.0, 1.0, 5)
    a, b = (g.ravel()[:, None] for g in np.meshgrid(grid, grid))
    size = np.array([pinhole.width - 1, pinhole.height - 1])
    mount_of = dict(zip(scn.poi_ids, tag_mounts(scn) if mounts is None else mounts))
    for poi_id in poi_ids:
        poi = scn.poi(poi_id)
        mount = mount_of[poi_id]
        corners = tag_corners(np.asarray(poi.position), y[:3], poi.tag_size, mount)
        samples = corners[0] + a * (corners[1] - corners[0]) + b * (corners[3] - corners[0])
        blocked = sight_blocked(scn, y[:3], np.concatenate([[poi.position], samples]))
        p_cam = poi_in_camera(corners, y)
        entry: dict[str, Any] = {"poi": poi_id, "corners_px": None, "width_px": 0.0}
        out.append(entry)
        if np.all(np.isfinite(mount)) and (y[:2] - poi.position[:2]) @ mount <= 0.0:
            entry.update(expect="hidden", reason="back of a wall tag")
            continue
        if (p_cam[:, 2] <= 1e-6).any():
            entry.update(expect="hidden", reason="behind")
            continue
        px = pinhole.project(p_cam)
        # Past the radius where the lens polynomial turns back, project() folds points
        # from far outside the view into the image; such a corner is simply out of view.
        radius = np.hypot(p_cam[:, 0], p_cam[:, 1]) / p_cam[:, 2]
        px[radius > lens_fold_radius(pinhole.distortion)] = np.inf
        with np.errstate(invalid="ignore"):
            # The distance across the tag between opposite sides, the smaller way: foreshortening
            # shrinks the cells one way only, and the shorter side's cells decide the decode.
            side = np.linalg.norm(np.roll(px, -1, axis=0) - px, axis=1)
            area = 0.5 * abs(float(np.dot(px[:, 0], np.roll(px[:, 1], -1)) - np.dot(px[:, 1], np.roll(px[:, 0], -1))))
            width = min(2.0 * area / (side[0] + side[2]), 2.0 * area / (side[1] + side[3]))
        entry.update(corners_px=px, width_px=float(width))
        centre = px.mean(axis=0)
        if blocked[0]:
            entry.update(expect="hidden", reason="occluded")
        elif ((centre < -0.5) | (centre > size + 0.5)).any():
            entry.update(expect="hidden", reason="outside")
        elif ((px < -0.5) | (px > size + 0.5)).any():
            entry.update(expect="marginal", reason="cut")
        elif not ((px >= TAG_MARGIN_PX) & (px <= size - TAG_MARGIN_PX)).all():
            entry.update(expect="marginal", reason="border")
        elif width < TAG_MIN_WIDTH_PX:
            entry.update(expect="marginal", reason="small")
        elif blocked.any():
            entry.update(expect="marginal", reason="partly occluded")
        else:
            entry.update(expect="visible", reason="visible")
    return out


def crosscheck_states(
    scn: Scenario, states: np.ndarray, watched, *, distortion=None, blur: float = 0.0, noise: float = 0.0, rng=None,
    detector: cv2.aruco.ArucoDetector | None = None,
) -> dict:
    """Detect the tags in the rendered view of each state and compare with geometry.

    ``states``: ``(N, 4)``; ``watched``: per state, the PoI ids to check. Returns counts
    per expectation (``visible``, ``hidden``, ``marginal``) and how often the detector
    found the tag there, the agreement rates ``visible_rate`` (found when visible) and
    ``hidden_rate`` (not found when hidden), the largest corner error of a found visible
    tag [px],
    and the disagreements ``(index, poi, expected, found)``.
    """
    renderer = Renderer(scn, distortion=distortion)
    pinhole = renderer.pinhole
    detector = tag_detector() if detector is None else detector
    mounts = tag_mounts(scn)
    counts = {kind: 0 for kind in ("visible", "hidden", "marginal")}
    found = dict(counts)
    reasons: dict[str, list[int]] = {}
    corner_error = 0.0
    disagreements = []
    for index, (y, poi_ids) in enumerate(zip(np.asarray(states, dtype=float), watched)):
        if not poi_ids:
            continue
        image = renderer.render(y, blur=blur, noise=noise, rng=rng)
        detected = detect_tags(detector, image)
        for entry in expected_tag_views(scn, y, poi_ids, pinhole, mounts):
            tag_id = scn.poi(entry["poi"]).tag_id
            kind = entry["expect"]
            hit = tag_id in detected
            counts[kind] += 1
            found[kind] += hit
            tally = reasons.setdefault(entry["reason"], [0, 0])
            tally[0] += 1
            tally[1] += hit
            if hit and kind == "visible":
                corner_error = max(corner_error, float(np.abs(detected[tag_id] - entry["corners_px"]).max()))
            if (kind == "visible" and not hit) or (kind == "hidden" and hit):
                disagreements.append((index, entry["poi"], kind, hit))
    return {
        "frames": len(states),
        **{f"{kind}": counts[kind] for kind in counts},
        **{f"found_when_{kind}": found[kind] for kind in found},
        "visible_rate": found["visible"] / counts["visible"] if counts["visible"] else 1.0,
        "hidden_rate": 1.0 - found["hidden"] / counts["hidden"] if counts["hidden"] else 1.0,
        "max_corner_error_px": corner_error,
        "by_reason": {reason: {"frames": n, "found": k} for reason, (n, k) in sorted(reasons.items())},
        "disagreements": disagreements,
    }


def sample_times(t: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices of the states nearest the frame times ``0, 1/rate_hz, ...`` of a run."""
    t = np.asarray(t, dtype=float)
    frames = np.arange(t[0], t[-1] + 1e-9, 1.0 / rate_hz)
    index = np.clip(np.searchsorted(t, frames), 0, len(t) - 1)
    before = np.clip(index - 1, 0, len(t) - 1)
    return np.where(np.abs(t[before] - frames) < np.abs(t[index] - frames), before, index)


def crosscheck(scn: Scenario, traj, rate_hz: float = 8.0, **options) -> dict:
    """:func:`crosscheck_states` along a trajectory, sampled at the camera's frame rate."""
    index = sample_times(traj.t, rate_hz)
    return crosscheck_states(scn, traj.state[index], [traj.active_pois[i] for i in index], **options)
