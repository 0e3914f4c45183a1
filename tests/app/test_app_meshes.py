"""Geometry the playground draws: rotations agree with the core's camera, tags decode, sizes."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st

from visplan.camera import R_world_cam
from visplan_app import meshes
from visplan_app.layers import field_arrow_segments, thinned_path


def _matrix(wxyz) -> np.ndarray:
    w, x, y, z = wxyz
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@given(st.floats(-math.pi + 1e-6, math.pi))
def test_yaw_survives_a_quaternion_round_trip(yaw):
    assert math.remainder(meshes.yaw_of_quat(meshes.quat_z(yaw)) - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


@given(st.floats(-math.pi, math.pi), st.floats(-0.5, 0.5))
def test_heading_ignores_a_small_tilt(yaw, tilt):
    q = meshes.quat_from_matrix(_matrix(meshes.quat_z(yaw)) @ _matrix((math.cos(tilt / 2), math.sin(tilt / 2), 0, 0)))
    assert math.remainder(meshes.yaw_of_quat(q) - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


@given(st.floats(-math.pi, math.pi))
def test_frustum_orientation_matches_the_core_camera(yaw):
    """Drone pose times the fixed body-to-camera rotation is the core's camera frame."""
    R_world_body = _matrix(meshes.quat_z(yaw))
    R_body_cam = _matrix(meshes.quat_from_matrix(meshes.R_body_cam()))
    assert np.allclose(R_world_body @ R_body_cam, R_world_cam(yaw), atol=1e-12)


@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_quat_from_matrix_inverts_matrix(q):
    q = np.asarray(q) / np.linalg.norm(q)
    back = np.asarray(meshes.quat_from_matrix(_matrix(q)))
    assert np.allclose(back, q, atol=1e-9) or np.allclose(back, -q, atol=1e-9)


@pytest.mark.parametrize("tag_id", [0, 7, 586])
def test_tag_texture_decodes_as_its_apriltag(tag_id):
    image = meshes.apriltag_image(tag_id, 200)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    detector = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(image[:, :, 0])
    assert ids is not None and ids.ravel().tolist() == [tag_id]
    side_px = np.linalg.norm(corners[0][0][0] - corners[0][0][1])
    # The marker is 8 of the texture's 10 cells, the size that tag_size names.
    assert side_px / image.shape[0] == pytest.approx(0.8, abs=0.02)
    assert meshes.tag_render_size(0.16) == pytest.approx(0.2)


def test_image_facing_a_direction_points_its_front_there():
    R = _matrix(meshes.facing_quat((0.0, -2.0)))
    assert np.allclose(R[:, 2], [0.0, -1.0, 0.0], atol=1e-12)
    assert np.allclose(R[:, 1], [0.0, 0.0, 1.0], atol=1e-12)


def test_crazyflie_model_has_the_real_size():
    mesh = meshes.crazyflie_mesh(1.0)
    extent = mesh.bounds[1] - mesh.bounds[0]
    # 92 mm motor to motor on the diagonal plus a 45 mm propeller: about 11 cm across.
    assert 0.09 < extent[0] < 0.13 and 0.09 < extent[1] < 0.13 and extent[2] < 0.03
    assert np.allclose(meshes.crazyflie_mesh(3.0).bounds, 3.0 * mesh.bounds)


def test_prism_and_polygon_helpers():
    square = [(0, 0), (1, 0), (1, 1), (0, 1)]
    prism = meshes.prism_mesh(square, 2.0)
    assert prism.is_watertight and prism.volume == pytest.approx(2.0)
    ring = shapely.Polygon([(0, 0), (4, 0), (4, 4), (0, 4)], [[(1, 1), (2, 1), (2, 2), (1, 2)]])
    vertices, faces = meshes.polygon_fill(ring, 0.1)
    u = vertices[faces[:, 1], :2] - vertices[faces[:, 0], :2]
    v = vertices[faces[:, 2], :2] - vertices[faces[:, 0], :2]
    area = float(np.sum(0.5 * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])))
    assert area == pytest.approx(15.0) and np.allclose(vertices[:, 2], 0.1)
    assert meshes.polygon_outline(ring, 0.0).shape == (8, 2, 3)
    assert meshes.box_edges((0, 0, 0), (1, 2, 3)).shape == (12, 2, 3)


def test_a_thinned_path_keeps_its_ends_and_a_point_per_spacing():
    s = np.linspace(0.0, 2.0, 1001)
    path = np.column_stack([np.cos(s), np.sin(s), 0.5 + 0.1 * s])
    thinned = thinned_path(path, spacing_m=0.05)
    np.testing.assert_array_equal(thinned[0], path[0])
    np.testing.assert_array_equal(thinned[-1], path[-1])
    steps_m = np.linalg.norm(np.diff(thinned, axis=0), axis=1)
    assert len(thinned) < 60 and np.all(steps_m <= 0.05 + 0.01)


def test_a_field_arrow_is_its_shaft_and_two_barbs_meeting_at_its_tip():
    arrows = np.array([[[0.0, 0.0, 1.0], [0.3, 0.0, 1.0]], [[1.0, 1.0, 1.0], [1.0, 1.02, 1.0]]])
    segments = field_arrow_segments(arrows)
    assert segments.shape == (6, 2, 3)
    for i, (start, tip) in enumerate(arrows):
        shaft, left, right = segments[3 * i : 3 * i + 3]
        np.testing.assert_allclose(shaft, [start, tip])
        np.testing.assert_allclose(left[1], tip)
        np.testing.assert_allclose(right[1], tip)
        # The barbs point back along the arrow, no longer than the arrow itself, and stay level.
        for barb in (left, right):
            assert np.dot(barb[0] - tip, tip - start) < 0.0
            assert np.linalg.norm(barb[0] - tip) <= max(np.linalg.norm(tip - start), 1e-9) * 1.5
            assert barb[0][2] == pytest.approx(1.0)
