"""Geometry the playground draws: prisms, the Crazyflie model, AprilTag textures, quaternions.

Everything here is built from the scenario's numbers or from trimesh primitives; nothing is
loaded from disc. Lengths in metres, angles in radians. The frames and the body-to-camera
rotation are the core's (``visplan.camera``), the tag is the core's (``visplan.tags``), and the
quaternions are viser's own ``viser.transforms.SO3``, in the ``(w, x, y, z)`` order viser takes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np
import shapely
import trimesh
from viser.transforms import SO3

# Re-exported: the layers turn the camera frustum with it, beside the quaternions made here.
from visplan.camera import R_body_cam as R_body_cam
from visplan.tags import QUIET_CELLS, TAG_CELLS, printed_side_m, tag_image

# Crazyflie 2.1 dimensions (m): 92 mm motor to motor, so each motor sits 46 mm from the centre
# on a diagonal; 45 mm propellers; a 32 x 32 mm body with the AI-deck camera at the front.
_MOTOR_RADIUS_M = 0.046
_PROP_RADIUS_M = 0.0225
_BODY_SIDE_M = 0.032
_BODY_HEIGHT_M = 0.012

_BODY_RGB = (40, 40, 48)
_ARM_RGB = (90, 90, 100)
_ROTOR_RGB = (200, 200, 210)
_CAMERA_RGB = (230, 120, 20)


def quat_z(yaw_rad: float) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of a rotation by ``yaw_rad`` about world z: the body's
    orientation at heading ``yaw_rad``."""
    return _wxyz(SO3.from_z_radians(yaw_rad))


def yaw_of_quat(wxyz: Sequence[float]) -> float:
    """Heading (rad) of the body x axis of a rotation, projected onto the floor plane.

    Gizmos can be tilted by a stray drag on a ring; only the heading is a state variable.
    """
    x_axis = SO3(np.asarray(wxyz, dtype=float)).as_matrix()[:, 0]
    return math.atan2(float(x_axis[1]), float(x_axis[0]))


def quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of a proper rotation matrix (3, 3)."""
    return _wxyz(SO3.from_matrix(np.asarray(R, dtype=float)).normalize())


def _wxyz(rotation: SO3) -> tuple[float, float, float, float]:
    w, x, y, z = (float(v) for v in rotation.wxyz)
    return w, x, y, z


def prism_mesh(polygon_xy: Sequence[Sequence[float]], height_m: float) -> trimesh.Trimesh:
    """Vertical prism over a simple polygon, base on the floor (z = 0), top at ``height_m``."""
    return trimesh.creation.extrude_polygon(shapely.Polygon(polygon_xy), height_m)


def polygon_fill(polygon: shapely.Geometry, z_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated fill of a (multi)polygon at height ``z_m``: vertices (V, 3), faces (F, 3)."""
    vertices: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    offset = 0
    for part in getattr(polygon, "geoms", [polygon]):
        if part.is_empty or part.area <= 0.0:
            continue
        v2, f = trimesh.creation.triangulate_polygon(part)
        vertices.append(np.column_stack([v2, np.full(len(v2), z_m)]))
        faces.append(np.asarray(f) + offset)
        offset += len(v2)
    if not vertices:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(vertices), np.concatenate(faces)


def polygon_outline(polygon: shapely.Geometry, z_m: float) -> np.ndarray:
    """Boundary edges of a (multi)polygon, holes included, as segments (N, 2, 3) at ``z_m``."""
    segments: list[np.ndarray] = []
    for part in getattr(polygon, "geoms", [polygon]):
        if part.is_empty:
            continue
        for ring in (part.exterior, *part.interiors):
            xy = np.asarray(ring.coords)
            if len(xy) < 2:
                continue
            start = np.column_stack([xy[:-1], np.full(len(xy) - 1, z_m)])
            end = np.column_stack([xy[1:], np.full(len(xy) - 1, z_m)])
            segments.append(np.stack([start, end], axis=1))
    if not segments:
        return np.zeros((0, 2, 3))
    return np.concatenate(segments)


def box_edges(p_min: Sequence[float], p_max: Sequence[float]) -> np.ndarray:
    """The 12 edges of an axis-aligned box as segments (12, 2, 3)."""
    x0, y0, z0 = p_min
    x1, y1, z1 = p_max
    corners = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
    )
    pairs = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    return np.stack([corners[[a for a, _ in pairs]], corners[[b for _, b in pairs]]], axis=1)


def _coloured(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    # A primitive's visual is trimesh's ColorVisuals; its type is the union of every kind of visual.
    colours = np.tile(np.array([*rgb, 255], dtype=np.uint8), (len(mesh.vertices), 1))
    mesh.visual.vertex_colors = colours  # pyright: ignore[reportAttributeAccessIssue, reportOptionalMemberAccess]
    return mesh


def crazyflie_mesh(scale: float = 1.0) -> trimesh.Trimesh:
    """A Crazyflie 2.1 built from primitives, body frame (x forward, z up), origin at the centre.

    Body, four arms on the diagonals, four rotor discs and the forward camera. ``scale`` > 1
    enlarges it for a room-sized view, where a 92 mm quadrotor is a speck.
    """
    parts = [_coloured(trimesh.creation.box(extents=(_BODY_SIDE_M, _BODY_SIDE_M, _BODY_HEIGHT_M)), _BODY_RGB)]
    for k in range(4):
        angle = math.pi / 4.0 + k * math.pi / 2.0
        arm = trimesh.creation.box(extents=(_MOTOR_RADIUS_M, 0.006, 0.004))
        arm.apply_transform(trimesh.transformations.rotation_matrix(angle, (0.0, 0.0, 1.0)))
        arm.apply_translation((0.5 * _MOTOR_RADIUS_M * math.cos(angle), 0.5 * _MOTOR_RADIUS_M * math.sin(angle), 0.0))
        parts.append(_coloured(arm, _ARM_RGB))
        rotor = trimesh.creation.cylinder(radius=_PROP_RADIUS_M, height=0.003, sections=24)
        rotor.apply_translation((_MOTOR_RADIUS_M * math.cos(angle), _MOTOR_RADIUS_M * math.sin(angle), 0.008))
        parts.append(_coloured(rotor, _ROTOR_RGB))
    camera = trimesh.creation.box(extents=(0.008, 0.012, 0.010))
    camera.apply_translation((0.5 * _BODY_SIDE_M + 0.004, 0.0, 0.0))
    parts.append(_coloured(camera, _CAMERA_RGB))
    mesh = cast(trimesh.Trimesh, trimesh.util.concatenate(parts))
    mesh.apply_scale(scale)
    return mesh


def heading_arrow(length_m: float) -> np.ndarray:
    """An arrow along body +x as three segments (3, 2, 3), drawn with a drone pose."""
    tip = np.array([length_m, 0.0, 0.0])
    barb = 0.25 * length_m
    return np.array(
        [
            [[0.0, 0.0, 0.0], tip],
            [tip, tip + np.array([-barb, 0.6 * barb, 0.0])],
            [tip, tip + np.array([-barb, -0.6 * barb, 0.0])],
        ]
    )


def apriltag_image(tag_id: int, side_px: int = 200) -> np.ndarray:
    """RGB texture (about side_px square, 3) of the tag the camera sees (:func:`visplan.tags.tag_image`).

    The marker proper (``TAG_CELLS`` of the cells across) is the tag's ``tag_size``; the quiet
    zone is what a printed tag carries so that it reads against a dark background.
    """
    cell_px = max(1, side_px // (TAG_CELLS + 2 * QUIET_CELLS))
    return np.repeat(tag_image(tag_id, cell_px)[:, :, None], 3, axis=2)


def tag_render_size(tag_size_m: float) -> float:
    """Side (m) of the textured square of :func:`apriltag_image` for a tag of ``tag_size_m``."""
    return printed_side_m(tag_size_m)


def facing_quat(direction_xy: Sequence[float]) -> tuple[float, float, float, float]:
    """Orientation of an upright image plane whose front faces the horizontal ``direction_xy``.

    Scene images lie in their local x-y plane with +z out of the front and image rows along -y.
    """
    dx, dy = float(direction_xy[0]), float(direction_xy[1])
    norm = math.hypot(dx, dy)
    if norm < 1e-12:
        dx, dy, norm = -1.0, 0.0, 1.0
    normal = np.array([dx / norm, dy / norm, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(up, normal)
    return quat_from_matrix(np.column_stack([right, up, normal]))
