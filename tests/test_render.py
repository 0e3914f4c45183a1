"""The synthetic camera against a brute-force ray caster, and the tag's placement.

The reference casts one ray per pixel against every wall, top, tag and the workspace box
and keeps the nearest hit: slow, obviously right, and sharing nothing with the renderer's
back-to-front ordering. Pixels on a silhouette (a change of surface within one pixel) are
left out, since there the fill's rasterisation rule and the pixel centre may differ.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

import visplan
from visplan.bench import bench_fps, bench_scene
from visplan.camera import AI_DECK_DISTORTION, Pinhole, R_world_cam, poi_in_camera
from visplan.crosscheck import sample_times
from visplan.film import baseline_views, film
from visplan.render import Renderer, camera_view
from visplan.scenario import Camera, Obstacle, Poi, Scenario, Workspace
from visplan.simulate import save_trajectory
from visplan.tags import QUIET_CELLS, TAG_CELLS, tag_corners, tag_mounts

SCENARIOS = Path(__file__).resolve().parent.parent / "assets" / "scenarios"

SMALL_CAMERA = Camera.from_intrinsics((70.0, 70.0, 80.3, 60.6), (160, 120))
"""A coarse camera (about 97 x 81 degrees) so that the reference stays quick."""


def make_scenario(obstacles, pois=(), camera=SMALL_CAMERA, ceiling=2.5):
    return Scenario(
        workspace=Workspace((-4.0, -4.0, 0.0), (4.0, 4.0, ceiling)),
        camera=camera,
        input_bounds=(0.5, 0.5, 0.2, 0.3),
        standoff=0.3,
        obstacles=tuple(obstacles),
        pois=tuple(pois),
        start=(-3.0, 0.0, 1.0, 0.0),
        goal=(3.0, 0.0, 1.0, 0.0),
    )


def reference_view(scn, y):
    """Label, depth ``zc`` and plane key of the nearest surface on each pixel's ray.

    Ideal pinhole (no distortion). Where surfaces of several obstacles coincide the label
    follows the renderer's documented rule: the taller obstacle, then the lower index.
    """
    ph = Pinhole.from_camera(scn.camera)
    v, u = np.mgrid[0 : ph.height, 0 : ph.width].astype(float)
    d_cam = np.stack([(u - ph.cx) / ph.fx, (v - ph.cy) / ph.fy, np.ones_like(u)], axis=-1)
    d_world = d_cam @ R_world_cam(y[3]).T
    cam = np.asarray(y[:3], dtype=float)
    lo = np.asarray(scn.workspace.min)
    hi = np.asarray(scn.workspace.max)
    # The box: the ray leaves it at the nearest of its exit parameters.
    with np.errstate(divide="ignore", invalid="ignore"):
        exits = np.where(d_world > 0, (hi - cam) / d_world, (lo - cam) / d_world)
    exits = np.where(np.isfinite(exits) & (exits > 0), exits, np.inf)
    depth = exits.min(axis=-1)
    plane = exits.argmin(axis=-1) * 2 + np.take_along_axis(d_world > 0, exits.argmin(axis=-1)[..., None], -1)[..., 0]
    label = np.full(depth.shape, -1, dtype=int)
    tops = [o.top(scn.workspace) for o in scn.obstacles]

    def rank(which):
        """Sort key of the tie rule; tags never tie with a prism face in these layouts."""
        which = np.asarray(which)
        safe = np.clip(which, 0, max(len(tops) - 1, 0))
        top = np.where(which >= 0, np.asarray(tops + [0.0])[safe], -np.inf)
        return top, -which

    def offer(t, hit, which, key):
        nonlocal depth, label, plane
        tie = 1e-9 * np.maximum(depth, 1.0)
        top_new, idx_new = rank(np.full(depth.shape, which))
        top_old, idx_old = rank(label)
        preferred = (top_new > top_old) | ((top_new == top_old) & (idx_new > idx_old))
        better = hit & (t > 0) & ((t < depth - tie) | ((np.abs(t - depth) <= tie) & preferred))
        depth = np.where(better, t, depth)
        label = np.where(better, which, label)
        plane = np.where(better, key, plane)

    dx, dy, dz = d_world[..., 0], d_world[..., 1], d_world[..., 2]
    key = 10
    for index, obstacle in enumerate(scn.obstacles):
        top = tops[index]
        ring = np.asarray(obstacle.polygon)
        for a, b in zip(ring, np.roll(ring, -1, axis=0)):
            e = b - a
            den = dx * e[1] - dy * e[0]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((a[0] - cam[0]) * e[1] - (a[1] - cam[1]) * e[0]) / den
                s = ((a[0] - cam[0]) * dy - (a[1] - cam[1]) * dx) / den
            z = cam[2] + t * dz
            offer(t, (s >= 0) & (s <= 1) & (z >= lo[2]) & (z <= top), index, key)
            key += 1
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (top - cam[2]) / dz
        x, yy = cam[0] + t * dx, cam[1] + t * dy
        inside = shapely.contains_xy(shapely.Polygon(ring), np.nan_to_num(x), np.nan_to_num(yy))
        offer(t, inside, index, key)
        key += 1
    for k, (poi, mount) in enumerate(zip(scn.pois, tag_mounts(scn))):
        # Wall tags stand a millimetre proud of their wall, as documented.
        p = np.asarray(poi.position) + (1e-3 * np.array([*mount, 0.0]) if np.isfinite(mount).all() else 0.0)
        sight = -mount if np.isfinite(mount).all() else (p - cam)[:2]
        if np.linalg.norm(sight) < 1e-9 or (np.isfinite(mount).all() and (p - cam)[:2] @ sight <= 0):
            continue
        n = np.array([*sight / np.linalg.norm(sight), 0.0])
        right = np.array([n[1], -n[0], 0.0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((p - cam) @ n) / (d_world @ n)
        hit = cam + t[..., None] * d_world - p
        half = 0.5 * poi.tag_size * (TAG_CELLS + 2 * QUIET_CELLS) / TAG_CELLS
        offer(t, (np.abs(hit @ right) <= half) & (np.abs(hit[..., 2]) <= half), -2 - k, key)
        key += 1
    return label, depth, plane


def changes(values):
    """Pixels where ``values`` differ from an 8-neighbour."""
    values = values.astype(np.float32)
    return cv2.dilate(values, np.ones((3, 3))) != cv2.erode(values, np.ones((3, 3)))


def assert_matches_reference(scn, y, min_comparable=0.5):
    """Same surface and the same depth on every pixel more than a pixel away from an edge
    (a silhouette, or a crease between two planes) in either image."""
    frame = Renderer(scn).render_frame(y)
    label, depth, plane = reference_view(scn, np.asarray(y, dtype=float))
    edges = changes(frame.surface) | changes(label) | changes(plane)
    # A crease just outside the image is an edge too: the fill may round across it.
    edges[[0, -1], :] = True
    edges[:, [0, -1]] = True
    ok = cv2.dilate(edges.astype(np.uint8), np.ones((3, 3))) == 0
    assert ok.mean() >= min_comparable, "too few pixels away from edges to compare"
    wrong = ok & (frame.surface != label)
    assert not wrong.any(), f"{wrong.sum()} pixels show the wrong surface, first at {np.argwhere(wrong)[0]}"
    finite = ok & np.isfinite(depth)
    # Vertices sit on a micrometre grid (the overlay's), so depths agree to about 1e-6.
    np.testing.assert_allclose(frame.depth[finite], depth[finite], rtol=1e-4)


def rectangle(cx, cy, length, width, angle):
    c, s = math.cos(angle), math.sin(angle)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [0.5 * length, 0.5 * width]
    return [tuple(p) for p in corners @ np.array([[c, s], [-s, c]]) + [cx, cy]]


def star(cx, cy, radii, phase):
    """A simple star-shaped (generally non-convex) polygon around ``(cx, cy)``."""
    angles = phase + np.linspace(0, 2 * math.pi, len(radii), endpoint=False)
    return [(cx + r * math.cos(a), cy + r * math.sin(a)) for r, a in zip(radii, angles)]


coord = st.floats(-3.0, 3.0)
heights = st.one_of(st.none(), st.floats(0.3, 2.4))
rect_shapes = st.builds(
    rectangle, coord, coord, st.floats(0.2, 5.0), st.floats(0.05, 1.0), st.floats(0, math.pi)
)
star_shapes = st.builds(
    star, coord, coord, st.lists(st.floats(0.15, 1.2), min_size=5, max_size=9), st.floats(0, math.pi)
)


@st.composite
def layouts(draw):
    """Long, thin, touching, overlapping and non-convex prisms, a few tags, and a pose."""
    shapes = draw(st.lists(st.one_of(rect_shapes, star_shapes), min_size=1, max_size=6))
    if draw(st.booleans()):
        # Two boxes sharing a whole side, with different heights.
        x, yy = draw(coord), draw(coord)
        shapes += [
            rectangle(x, yy, 1.0, 0.6, 0.3),
            rectangle(x + 0.8 * math.cos(0.3), yy + 0.8 * math.sin(0.3), 0.6, 0.6, 0.3),
        ]
    obstacles = [
        Obstacle(f"o{i}", tuple(p), draw(heights)) for i, p in enumerate(shapes)
    ]
    union = shapely.union_all([shapely.Polygon(o.polygon) for o in obstacles])
    pois = []
    for k in range(draw(st.integers(0, 3))):
        p = (draw(coord), draw(coord), draw(st.floats(0.2, 2.2)))
        if not union.buffer(0.05).contains(shapely.Point(p[:2])):
            pois.append(Poi(f"t{k}", p, k, draw(st.floats(0.1, 0.6))))
    cam = (draw(coord), draw(coord), draw(st.floats(0.1, 2.4)), draw(st.floats(-math.pi, math.pi)))
    return make_scenario(obstacles, pois), cam


@pytest.mark.slow
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts())
def test_matches_ray_casting_for_any_layout(case):
    scn, y = case
    union = shapely.union_all([shapely.Polygon(o.polygon) for o in scn.obstacles])
    if union.buffer(0.05).contains(shapely.Point(y[:2])):
        # Next to or inside a prism the near plane cuts it; admissible states never are.
        return
    if any(np.linalg.norm(np.subtract(poi.position, y[:3])) < 0.05 for poi in scn.pois):
        # A tag closer than that is cut by the near plane too; the stand-off keeps a flight away.
        return
    assert_matches_reference(scn, y, min_comparable=0.3)


def test_long_obstacle_behind_short_one_by_mean_depth():
    """A long wall whose middle is nearer than a box in front of its end: a mean-depth
    sort draws the wall last and hides the box; the right order shows the box."""
    wall = Obstacle("wall", tuple(rectangle(1.0, 0.0, 7.0, 0.1, 0.0)), 2.0)
    box = Obstacle("box", tuple(rectangle(3.0, 1.0, 0.4, 0.4, 0.0)), 1.5)
    scn = make_scenario([wall, box])
    y = (2.0, 3.5, 1.0, -math.pi / 2)
    assert_matches_reference(scn, y)
    frame = Renderer(scn).render_frame(y)
    assert (frame.surface == 1).sum() > 100


def test_camera_above_low_prism_sees_its_top():
    scn = make_scenario([Obstacle("slab", tuple(rectangle(0.0, 0.0, 2.0, 2.0, 0.0)), 0.5)])
    y = (0.0, 0.0, 1.2, 0.3)
    assert_matches_reference(scn, y, min_comparable=0.3)
    frame = Renderer(scn).render_frame(y)
    assert (frame.surface[-3:, 70:90] == 0).all(), "the slab under the camera fills the bottom middle"


def test_tag_facing_camera_is_detected_and_placed():
    scn = make_scenario([], [Poi("t", (2.0, 0.5, 1.1), 7, 0.2)], camera=Camera.ai_deck())
    y = np.array([0.0, 0.0, 1.0, 0.3])
    image = camera_view(scn, y)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters()).detectMarkers(image)
    assert ids is not None and ids.ravel().tolist() == [7]
    expected = Pinhole.from_camera(scn.camera).project(
        poi_in_camera(tag_corners(scn.pois[0].position, y[:3], 0.2), y)
    )
    # The detector reports corners on the outline of the black square.
    assert np.abs(corners[0][0] - expected).max() < 1.0


def test_tag_corners_face_the_camera():
    p = np.array([1.0, 2.0, 1.5])
    cam = np.array([-1.0, 0.5, 0.7])
    c = tag_corners(p, cam, 0.3)
    sight = np.array([*(p - cam)[:2], 0.0])
    np.testing.assert_allclose((c - p) @ sight, 0.0, atol=1e-12)
    np.testing.assert_allclose(c.mean(axis=0), p)
    np.testing.assert_allclose(np.linalg.norm(c[1] - c[0]), 0.3)
    np.testing.assert_allclose(c[0, 2] - c[3, 2], 0.3)


def test_a_tag_on_a_wall_lies_flat_on_it_and_is_seen_from_the_front_only():
    column = Obstacle("column", tuple(rectangle(0.0, 0.0, 0.5, 0.5, 0.0)))
    scn = make_scenario([column], [Poi("south", (0.0, -0.25, 1.0), 4, 0.16), Poi("free", (2.0, 2.0, 1.0), 5, 0.16)],
                        camera=Camera.ai_deck())
    mounts = tag_mounts(scn)
    np.testing.assert_allclose(mounts[0], [0.0, -1.0], atol=1e-9)
    assert np.isnan(mounts[1]).all()
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    detector = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
    # From the south-west, 38 degrees off the wall's normal: foreshortened, not buried.
    y = np.array([-0.5, -0.9, 1.0, math.atan2(0.65, 0.5)])
    frame = Renderer(scn).render_frame(y)
    _, ids, _ = detector.detectMarkers(frame.image)
    assert ids is not None and 4 in ids.ravel()
    assert_matches_reference(scn, y, min_comparable=0.5)
    # From behind the column the wall tag is gone, and nothing of it shows elsewhere.
    behind = np.array([0.0, 1.5, 1.0, -math.pi / 2])
    assert not (Renderer(scn).render_frame(behind).surface == -2).any()
    assert_matches_reference(scn, behind, min_comparable=0.5)


def test_distorted_view_puts_points_where_the_lens_model_says():
    """A tag seen off-centre through the AI-deck lens lands where ``Pinhole.project``
    with the same coefficients puts its corners."""
    scn = make_scenario([], [Poi("t", (2.0, 1.3, 1.5), 3, 0.3)], camera=Camera.ai_deck())
    y = np.array([0.0, 0.0, 1.0, 0.0])
    image = camera_view(scn, y, distortion=AI_DECK_DISTORTION)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters()).detectMarkers(image)
    assert ids is not None and ids.ravel().tolist() == [3]
    lens = Pinhole.from_camera(scn.camera, AI_DECK_DISTORTION)
    expected = lens.project(poi_in_camera(tag_corners(scn.pois[0].position, y[:3], 0.3), y))
    ideal = Pinhole.from_camera(scn.camera).project(poi_in_camera(tag_corners(scn.pois[0].position, y[:3], 0.3), y))
    assert np.abs(corners[0][0] - expected).max() < 1.0
    assert np.abs(expected - ideal).max() > 3.0, "the lens should move an off-centre tag visibly"


def test_image_has_the_scenarios_resolution_and_options_change_it():
    scn = make_scenario([Obstacle("b", tuple(rectangle(1.5, 0.0, 1.0, 1.0, 0.0)))])
    y = (-2.0, 0.0, 1.0, 0.0)
    plain = camera_view(scn, y)
    assert plain.shape == (120, 160) and plain.dtype == np.uint8
    noisy = camera_view(scn, y, noise=4.0, rng=np.random.default_rng(1))
    again = camera_view(scn, y, noise=4.0, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(noisy, again)
    assert 2.0 < np.std(noisy.astype(float) - plain) < 6.0
    blurred = camera_view(scn, y, blur=1.5)
    assert np.abs(np.diff(blurred.astype(float), axis=1)).max() < np.abs(np.diff(plain.astype(float), axis=1)).max()


def test_camera_inside_an_obstacle_sees_only_it():
    scn = make_scenario([Obstacle("b", tuple(rectangle(0.0, 0.0, 2.0, 2.0, 0.0)))])
    frame = Renderer(scn).render_frame((0.2, 0.1, 1.0, 1.0))
    assert (frame.surface == 0).all()


@pytest.mark.parametrize("yaw", [0.0, 1.0, 2.5, -2.0])
def test_workspace_box_alone_matches_reference(yaw):
    assert_matches_reference(make_scenario([]), (0.5, -1.0, 1.3, yaw), min_comparable=0.8)


def test_bench_reports_rates_without_judging_them():
    result = bench_fps(n_frames=5)
    assert (result["width"], result["height"], result["obstacles"], result["tags"]) == (324, 324, 20, 3)
    for key in ("fps", "distorted_fps", "detect_ms_median", "detect_ms_p95"):
        assert result[key] > 0.0


def test_bench_scene_shows_its_tags():
    scn, states = bench_scene()
    frame = Renderer(scn).render_frame(states[0])
    assert {-2, -3, -4} & set(np.unique(frame.surface).tolist())


@pytest.mark.slow
def test_film_writes_an_mp4_and_a_gif_with_a_progress_bar(tmp_path):
    scn = visplan.load_scenario(SCENARIOS / "fig6_fov45.json")
    traj = visplan.simulate(scn, planner="cvf")
    traj_path = save_trajectory(traj, tmp_path / "run.json")
    log = io.StringIO()
    film(traj_path, tmp_path / "run.mp4", progress=log)
    n_frames = len(sample_times(traj.t, 15.0))
    assert log.getvalue().rstrip().endswith(f"{n_frames}/{n_frames} frames")
    video = cv2.VideoCapture(str(tmp_path / "run.mp4"))
    frames = []
    while True:
        ok, frame = video.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == n_frames and frames[0].shape == (324, 648, 3)
    film(traj_path, tmp_path / "run.gif", progress=None)
    with Image.open(tmp_path / "run.gif") as gif:
        assert gif.n_frames == len(sample_times(traj.t, 8.0)) and gif.size == (648, 324)


@pytest.mark.slow
def test_baseline_view_shows_a_tag_the_baseline_loses(tmp_path):
    (path,) = baseline_views(tmp_path, cases=(("fig11_one_obstacle", "naive"),))
    image = cv2.imread(str(path))
    assert image.shape == (324, 3 * 324, 3)
    # Found tags are outlined in green: in the CVF's panel, not in the baseline's.
    green = (image[..., 1] > 150) & (image[..., 0] < 100) & (image[..., 2] < 100)
    assert green[:, :324].sum() > 20 and green[:, 324:648].sum() == 0
