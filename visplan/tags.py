"""The AprilTag on each point of interest: its image, where it is fixed and its corners.

Each PoI is an AprilTag 36h11 marker (``cv2.aruco``) with a one-cell white quiet zone,
``tag_size`` the side of its black square, centred on the PoI in a vertical plane: the one
perpendicular to the horizontal line of sight, or, for a PoI on a wall, the wall's
(:func:`tag_mounts`). The renderer, the detection cross-check, the MuJoCo export and the
playground's meshes all take the tag from here.
"""

from __future__ import annotations

import cv2
import numpy as np
import shapely

from visplan.scenario import Scenario

TAG_CELLS = 8
"""Cells across a 36h11 marker's black square (6 data cells and a one-cell border)."""
QUIET_CELLS = 1
"""White cells drawn around the black square, so the border has contrast on any background."""


def printed_side_m(tag_size_m: float) -> float:
    """Side of the whole printed card [m], quiet zone included, of a tag whose black square is
    ``tag_size_m`` across."""
    return tag_size_m * (TAG_CELLS + 2 * QUIET_CELLS) / TAG_CELLS


def tag_image(tag_id: int, cell_px: int) -> np.ndarray:
    """AprilTag 36h11 marker ``tag_id`` with its white quiet zone, ``cell_px`` pixels a cell."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    marker = cv2.aruco.generateImageMarker(dictionary, int(tag_id), TAG_CELLS * cell_px, borderBits=1)
    pad = QUIET_CELLS * cell_px
    return cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)


def tag_mounts(scn: Scenario) -> np.ndarray:
    """Per PoI, the unit floor-plan normal ``(n, 2)`` of the wall its tag is fixed to, or
    ``nan`` for a tag that stands free and turns to face the camera.

    A PoI closer to an obstacle's outline or to a workspace wall than half its printed
    square (quiet zone included) is on that wall: a turning square would cut into it, so
    its tag lies flat on the wall, facing away from it, as a printed tag does.
    """
    ws = scn.workspace
    walls = [shapely.box(*ws.min_xy, *ws.max_xy).exterior]
    walls += [shapely.Polygon(o.polygon).exterior for o in scn.obstacles]
    mounts = np.full((len(scn.pois), 2), np.nan)
    for k, poi in enumerate(scn.pois):
        point = shapely.Point(poi.position[:2])
        reach = 0.5 * printed_side_m(poi.tag_size)
        distance = [w.distance(point) for w in walls]
        nearest = int(np.argmin(distance))
        if distance[nearest] >= reach:
            continue
        wall = walls[nearest]
        s = wall.project(point)
        foot = np.asarray(wall.interpolate(s).coords[0])
        # Which side is out: the one away from the obstacle's inside (into the room for
        # the workspace walls), judged a little off the foot along the wall's normal.
        ahead = np.asarray(wall.interpolate(min(s + 1e-6, wall.length)).coords[0])
        behind = np.asarray(wall.interpolate(max(s - 1e-6, 0.0)).coords[0])
        tangent = ahead - behind
        normal = np.array([tangent[1], -tangent[0]]) / np.linalg.norm(tangent)
        probe = shapely.Point(*(foot + 1e-4 * normal))
        inside = shapely.Polygon(wall).contains(probe)
        outward = -normal if inside != (nearest == 0) else normal
        mounts[k] = outward
    return mounts


def tag_corners(
    p_world_poi: np.ndarray, p_world_cam: np.ndarray, side_m: float, mount_xy: np.ndarray | None = None
) -> np.ndarray:
    """World corners ``(..., 4, 3)`` of a PoI's square of side ``side_m``, centred on it.

    A free tag (``mount_xy`` ``None`` or ``nan``) stands in the vertical plane perpendicular
    to the horizontal line of sight from ``p_world_cam`` to ``p_world_poi`` (both
    ``(..., 3)``); a wall tag in the vertical plane with floor-plan normal ``mount_xy``.
    Corners in ArUco's order as seen from the front: top-left, top-right, bottom-right,
    bottom-left.
    """
    p_world_poi = np.asarray(p_world_poi, dtype=float)
    p_world_cam = np.asarray(p_world_cam, dtype=float)
    if mount_xy is not None and np.all(np.isfinite(mount_xy)):
        sight = np.broadcast_to(-np.asarray(mount_xy, dtype=float), p_world_poi[..., :2].shape)
    else:
        sight = p_world_poi[..., :2] - p_world_cam[..., :2]
    sight = sight / np.maximum(np.linalg.norm(sight, axis=-1, keepdims=True), 1e-12)
    zeros = np.zeros(sight.shape[:-1] + (1,))
    right = np.concatenate([sight[..., 1:2], -sight[..., 0:1], zeros], axis=-1)
    up = np.concatenate([zeros, zeros, zeros + 1.0], axis=-1)
    half = 0.5 * side_m
    signs = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
    return (
        p_world_poi[..., None, :]
        + half * signs[:, 0, None] * right[..., None, :]
        + half * signs[:, 1, None] * up[..., None, :]
    )
