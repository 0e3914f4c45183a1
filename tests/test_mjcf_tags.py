"""Tags and cameras of the MJCF scene, checked in MuJoCo itself.

Cards are checked against the obstacles with MuJoCo's own ``mj_geomDistance`` (negative:
penetration), mounted plates against the face they are mounted on, and the cameras' fields of
view against the planner's camera in both axes.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import shapely
from shapely.affinity import rotate, translate

from tests.test_export import _scenario
from visplan.export.mjcf import GEOMETRY_TOL_M, MOUNT_DISTANCE_M, scene_mjcf, tag_mounts
from visplan.scenario import load_bundled_scenario
from visplan.simulate import simulate
from visplan.tags import printed_side_m


def _model(scn, states=None, active=None):
    mounts = tag_mounts(scn, states, active)
    model = mujoco.MjModel.from_xml_string(scene_mjcf(scn, mounts))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return mounts, model, data


def _obstacle_geoms(model, obstacle_id):
    return [k for k in range(model.ngeom) if model.geom(k).name.startswith(f"obstacle:{obstacle_id}:")]


def _distance(model, data, g1, g2) -> float:
    fromto = np.zeros(6)
    return float(mujoco.mj_geomDistance(model, data, g1, g2, 1.0, fromto))


def _card_corners(model, data, poi_id, side):
    """The card's 4 corners on its back (``side`` -1) or the printed face's front (+1)."""
    geom = model.geom(f"tag:{poi_id}:back" if side < 0 else f"tag:{poi_id}").id
    centre, R, half = data.geom_xpos[geom], data.geom_xmat[geom].reshape(3, 3), model.geom_size[geom]
    return np.array([centre + R @ (half * np.array([sx, sy, side])) for sx in (-1, 1) for sy in (-1, 1)])


def _check_cards(scn, mounts, model, data):
    """No card or printed face reaches into an obstacle; every mounted plate lies flush on its
    face (its back on the face's plane, within the face, facing out)."""
    for poi in scn.pois:
        card = [model.geom(f"tag:{poi.id}:back").id, model.geom(f"tag:{poi.id}").id]
        for obstacle in scn.obstacles:
            for g in _obstacle_geoms(model, obstacle.id):
                for c in card:
                    assert _distance(model, data, c, g) >= -1e-6, (poi.id, obstacle.id)
        corners = np.vstack([_card_corners(model, data, poi.id, -1), _card_corners(model, data, poi.id, 1)])
        lo, hi = np.asarray(scn.workspace.min), np.asarray(scn.workspace.max)
        assert np.all(corners[:, :2] >= lo[:2] - 1e-6) and np.all(corners[:, :2] <= hi[:2] + 1e-6), poi.id
        support = mounts[poi.id].support
        if not support:
            continue
        back = _card_corners(model, data, poi.id, -1)
        normal = data.geom_xmat[card[0]].reshape(3, 3)[:, 2]
        kind, _, name = support.partition(":")
        if kind == "obstacle":
            polygon = shapely.Polygon(next(o for o in scn.obstacles if o.id == name).polygon)
            # Flush: MuJoCo finds the card touching the obstacle, its back on the boundary.
            assert min(_distance(model, data, card[0], g) for g in _obstacle_geoms(model, name)) <= 1e-6
            centre = shapely.Point(*back[:, :2].mean(axis=0))
            assert polygon.exterior.distance(centre) <= 1e-6, poi.id
            ring = np.asarray(polygon.exterior.coords)
            face = min(zip(ring[:-1], ring[1:]), key=lambda f: shapely.LineString(f).distance(centre))
            along = (face[1] - face[0]) / np.linalg.norm(face[1] - face[0])
            # On the face's plane, and within the face wherever it is as wide as the card.
            offsets = back[:, :2] - face[0]
            np.testing.assert_allclose(offsets[:, 0] * along[1] - offsets[:, 1] * along[0], 0.0, atol=1e-6)
            if np.linalg.norm(face[1] - face[0]) >= np.ptp(offsets @ along):
                assert all(polygon.exterior.distance(shapely.Point(c[:2])) <= 1e-6 for c in back), poi.id
            assert not polygon.contains(shapely.Point(*(back[:, :2].mean(axis=0) + 0.01 * normal[:2])))
        else:
            axis = 0 if name.startswith("x") else 1
            wall = (lo if name.endswith("min") else hi)[axis]
            np.testing.assert_allclose(back[:, axis], wall, atol=1e-6)
            assert normal[axis] == pytest.approx(1.0 if name.endswith("min") else -1.0, abs=1e-9)


def _random_scene(rng):
    """Up to three rotated boxes and an L, and five tags near their faces (0.1 mm to 15 cm out,
    at any height of the face), each watched from a random position in front of it."""
    polygons = []
    for _ in range(30):
        w, d = rng.uniform(0.3, 1.2, 2)
        shape = shapely.box(-w / 2, -d / 2, w / 2, d / 2)
        if rng.random() < 0.3:
            shape = shapely.Polygon([(0, 0), (1.0, 0), (1.0, 0.3), (0.3, 0.3), (0.3, 1.0), (0, 1.0)])
        shape = translate(rotate(shape, rng.uniform(0, 180)), *rng.uniform(-2.5, 2.5, 2))
        if all(shape.distance(p) > 0.8 for p in polygons) and shapely.box(-3.5, -3.5, 3.5, 3.5).contains(shape):
            polygons.append(shape)
        if len(polygons) == 3:
            break
    obstacles = [{"id": f"o{k}", "polygon": np.asarray(p.exterior.coords)[:-1].tolist(), "height": 2.0}
                 for k, p in enumerate(polygons)]
    pois, viewpoints = [], []
    for k in range(5):
        polygon = polygons[k % len(polygons)]
        ring = polygon.exterior
        foot = ring.interpolate(rng.uniform(0.0, ring.length))
        probe = shapely.Point(foot.x + 1e-3, foot.y)
        # The outward direction at the foot: away from the polygon's nearest interior point.
        ahead = np.asarray(probe.coords[0]) - np.asarray(foot.coords[0])
        out = [np.array([math.cos(a), math.sin(a)]) for a in np.linspace(0, 2 * math.pi, 64, endpoint=False)]
        out = [u for u in out if not polygon.buffer(1e-9).contains(shapely.Point(*(np.asarray(foot.coords[0]) + 0.02 * u)))]
        u = out[int(rng.integers(len(out)))] if out else ahead / np.linalg.norm(ahead)
        position = np.asarray(foot.coords[0]) + rng.uniform(1e-4, 0.15) * u
        if any(shapely.Polygon(o["polygon"]).distance(shapely.Point(position)) < 1e-4 for o in obstacles) or \
                np.any(np.abs(position) > 3.9):
            continue
        z = rng.uniform(0.3, 1.9)
        pois.append({"id": f"t{k}", "position": [*position, z], "tag_id": k, "tag_size": float(rng.uniform(0.1, 0.2))})
        # Watched at any angle, grazing ones included.
        heading = math.atan2(u[1], u[0]) + rng.uniform(-1.5, 1.5)
        viewpoints.append([position[0] + 1.5 * math.cos(heading), position[1] + 1.5 * math.sin(heading), z, 0.0])
    scn = _scenario(obstacles=obstacles, pois=pois, start=[-3.9, -3.9, 1.0, 0.0], goal=[-3.8, -3.9, 1.0, 0.0])
    return scn, np.asarray(viewpoints), [[p["id"]] for p in pois]


@pytest.mark.parametrize("seed", range(12))
def test_no_card_enters_an_obstacle_and_mounted_plates_are_flush_over_random_placements(seed):
    rng = np.random.default_rng(seed)
    scn, states, active = _random_scene(rng)
    mounts, model, data = _model(scn, states, active)
    _check_cards(scn, mounts, model, data)


def test_a_grazing_free_tag_is_turned_out_of_the_obstacle():
    """7 cm in front of a face, watched almost along it: the card facing the viewer would reach
    into the box; turned to face out of the face, it stands clear, the printed face at the PoI."""
    box = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    poi = [0.5, -0.07, 1.0]
    scn = _scenario(obstacles=[{"id": "box", "polygon": box, "height": 2.0}],
                    pois=[{"id": "t", "position": poi, "tag_id": 0, "tag_size": 0.16}])
    grazing = np.array([[3.0, -0.07 - 0.2, 1.0, 0.0]])
    mounts, model, data = _model(scn, grazing, [["t"]])
    assert mounts["t"].support == ""
    np.testing.assert_allclose(mounts["t"].normal_xy, [0.0, -1.0], atol=1e-12)
    _check_cards(scn, mounts, model, data)
    face = _card_corners(model, data, "t", 1)
    np.testing.assert_allclose(face.mean(axis=0), poi, atol=1e-3)
    # Facing the viewer, as before, the card would have entered the box.
    toward = grazing[0, :2] - np.asarray(poi[:2])
    half = 0.5 * printed_side_m(0.16)
    edge = np.asarray(poi[:2]) + half * np.array([-toward[1], toward[0]]) / np.linalg.norm(toward)
    assert shapely.Polygon(box).contains(shapely.Point(*edge))


@pytest.mark.parametrize("name", ["fig10_switch", "hw1_waypoints"])
def test_tags_exactly_at_the_mount_distance_from_a_wall_are_mounted_flush(name):
    scn = load_bundled_scenario(name)
    traj = simulate(scn)
    mounts, model, data = _model(scn, np.asarray(traj.state), traj.active_pois)
    lo, hi = np.asarray(scn.workspace.min), np.asarray(scn.workspace.max)
    at_the_distance = [p for p in scn.pois
                       if abs(min(np.min(p.position[:2] - lo[:2]), np.min(hi[:2] - p.position[:2])) - MOUNT_DISTANCE_M)
                       <= GEOMETRY_TOL_M]
    assert at_the_distance, "the scenario holds a tag 5.0 cm from a wall"
    for poi in at_the_distance:
        assert mounts[poi.id].support.startswith("wall:"), poi.id
    _check_cards(scn, mounts, model, data)


@pytest.mark.parametrize("half_fov_h, half_fov_v, resolution", [(0.7854, 0.5236, (324, 324)), (0.6, 0.45, (320, 240)),
                                                                (0.5, 0.6, (160, 240))])
def test_the_mjcf_cameras_see_the_planners_field_of_view_in_both_axes(half_fov_h, half_fov_v, resolution):
    scn = _scenario(camera={"half_fov_h": half_fov_h, "half_fov_v": half_fov_v, "resolution": list(resolution)})
    _, model, _ = _model(scn)
    for camera in ("onboard", "start_view"):
        cam = model.camera(camera).id
        np.testing.assert_array_equal(model.cam_resolution[cam], resolution)
        # MuJoCo keeps the sensor in float32.
        assert model.cam_fovy[cam] == pytest.approx(math.degrees(2.0 * half_fov_v), abs=1e-4)
        # MuJoCo's pinhole: the sensor's half-width over the focal length.
        fx, fy = model.cam_intrinsic[cam][:2]
        sx, sy = model.cam_sensorsize[cam]
        assert math.atan(0.5 * sx / fx) == pytest.approx(half_fov_h, abs=1e-6)
        assert math.atan(0.5 * sy / fy) == pytest.approx(half_fov_v, abs=1e-6)


def test_a_tag_above_a_low_obstacle_is_not_mounted_on_its_face():
    box = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    scn = _scenario(obstacles=[{"id": "low", "polygon": box, "height": 1.0}],
                    pois=[{"id": "high", "position": [0.5, -0.02, 1.5], "tag_id": 0, "tag_size": 0.16},
                          {"id": "side", "position": [0.5, -0.02, 0.5], "tag_id": 1, "tag_size": 0.16}])
    mounts, model, data = _model(scn)
    assert mounts["high"].support == "" and mounts["side"].support == "obstacle:low"
    _check_cards(scn, mounts, model, data)
