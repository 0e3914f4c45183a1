"""A MuJoCo (MJCF) scene of a scenario and its flight: floor, obstacles, tags, the drone.

For simulators that read MJCF (crazyflow, CrazySim) and for replaying a flight in MuJoCo.
MuJoCo collides a mesh as its convex hull, so each obstacle's floor plan is cut into convex
pieces (a constrained triangulation whose triangles are merged while they stay convex) and
each piece becomes one prism mesh.

Names, for a simulator or a test to find things by: body ``obstacle:<id>`` with geoms
``obstacle:<id>:<k>``; body ``tag:<id>`` (its z axis the tag's outward normal, x the marker's
image x) with geom ``tag:<id>``, the printed face carrying the AprilTag 36h11 marker drawn by
:func:`visplan.tags.tag_image` (``tag_size`` its black square, with the one-cell white quiet
zone around it), a fraction of a millimetre proud of the white card ``tag:<id>:back`` behind
it, so that from behind a tag shows blank card, never a mirrored marker. A tag within
:data:`MOUNT_DISTANCE_M` of an obstacle's face or a workspace wall is mounted on it: the card
lies flush on that face, facing out of it; a free-standing tag faces the mean position the plan
watches it from, unless that card would reach into an obstacle or through a wall
(:func:`tag_mounts`). Sites ``workspace`` (the flight box, visual only), ``start`` and ``goal``;
camera ``start_view``, the onboard camera at the start state.

The drone: mocap body ``drone`` (a Crazyflie-sized box, visual only, so that it never
collides in a replay) with the onboard camera ``onboard`` looking along the body's x axis, with
the scenario's field of view in both axes at its resolution (:func:`camera_intrinsics`). With a flight, one keyframe per ``1 / replay_hz`` s of
it (``time`` in s of flight, ``mpos`` the position, ``mquat`` the attitude that its
acceleration asks for, :mod:`visplan.export.flatness`) replays it: ``mj_resetDataKeyframe(model,
data, k)`` then ``mj_forward`` puts the drone, and its camera, where the flight is at key
``k``'s time. Quaternions in MJCF are w-first.

:func:`write_scene` writes the XML and, beside it in ``<name>_tags/``, the marker images it
references (MuJoCo reads textures from files, relative to the model's folder).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely

from visplan.atomic import write_atomic
from visplan.export.flatness import R_world_body, quat_xyzw
from visplan.export.poly import PiecewisePoly
from visplan.geometry import convex_partition
from visplan.scenario import Scenario
from visplan.tags import printed_side_m, tag_image

TAG_THICKNESS_M = 0.004
"""Thickness of a tag's card (m)."""

MARKER_THICKNESS_M = 0.0002
"""Thickness of the printed face (m): half of it stands proud of the card."""

MOUNT_DISTANCE_M = 0.05
"""A PoI this close to a face (m) is a tag mounted on that face."""

GEOMETRY_TOL_M = 1e-6
"""Lengths that differ by less (m) are the same: a micrometre, far above the rounding of a
scenario's coordinates and far below anything a card's placement shows."""

DRONE_HALF_SIZE_M = (0.046, 0.046, 0.015)
"""Half extents of the drone's box (m): a Crazyflie 2.1 is about 92 mm motor to motor."""


def _fmt(values: Sequence[float] | np.ndarray) -> str:
    # 10 significant digits: a flush card stays flush (6 would move a vertex 4 m out by up to 5 um).
    return " ".join(f"{float(v):.10g}" for v in np.ravel(values))


@dataclass(frozen=True)
class TagMount:
    """Where a tag's card sits: ``normal_xy`` ``(2,)`` its horizontal outward normal,
    ``back_xyz`` ``(3,)`` the centre of its back face (m), ``support`` what it is mounted on
    (``obstacle:<id>``, ``wall:x_min`` ...) or ``""`` when it stands free."""

    normal_xy: np.ndarray
    back_xyz: np.ndarray
    support: str


def _faces(scn: Scenario) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Vertical faces a tag can be mounted on: ``(name, a_xy, b_xy)`` with the outside (the
    free side) on the right of ``a -> b``."""
    faces = []
    for obstacle in scn.obstacles:
        ring = shapely.Polygon(obstacle.polygon).exterior
        if not ring.is_ccw:
            ring = shapely.LinearRing(list(ring.coords)[::-1])
        coords = np.asarray(ring.coords)
        # Along a counter-clockwise ring the interior is on the left, the outside on the right.
        faces.extend((f"obstacle:{obstacle.id}", a, b) for a, b in zip(coords[:-1], coords[1:]))
    (x0, y0, _), (x1, y1, _) = scn.workspace.min, scn.workspace.max
    corners = {"x_min": ((x0, y1), (x0, y0)), "y_min": ((x0, y0), (x1, y0)),
               "x_max": ((x1, y0), (x1, y1)), "y_max": ((x1, y1), (x0, y1))}
    # The workspace's counter-clockwise ring has the free side on its left: listed reversed.
    faces.extend((f"wall:{name}", np.asarray(b), np.asarray(a)) for name, (a, b) in corners.items())
    return faces


def tag_mounts(
    scn: Scenario, states: np.ndarray | None, active_pois: Sequence[Sequence[str]] | None
) -> dict[str, TagMount]:
    """Each tag's card, placed from the scene's geometry.

    A tag within :data:`MOUNT_DISTANCE_M` of a face that reaches up to it (an obstacle's or a
    workspace wall; the distance compared to :data:`GEOMETRY_TOL_M`, so a tag placed exactly
    that far is mounted whatever the rounding of its coordinates) is mounted on the nearest
    one: the card's back flush on that face, facing out of it, slid along it where it would
    overhang the face's end. Any other stands free just behind the PoI, facing the mean position
    of the plan's states that watch it (the start without a plan, or if it is never watched). A
    free card that would reach into an obstacle or through a wall is turned to face out of the
    nearest face it enters, and where even that card would not be clear (at a corner), mounted
    on that face.
    """
    faces = _faces(scn)
    mounts = {}
    for poi in scn.pois:
        p = np.asarray(poi.position, dtype=float)
        half_side = 0.5 * printed_side_m(poi.tag_size)
        placed = sorted(((_face_distance(p[:2], a, b), name, a, b) for name, a, b in faces), key=lambda f: f[0])
        # A face to mount on reaches the PoI's height (a PoI above a low obstacle is not on it).
        reach = [f for f in placed if _face_top(scn, f[1]) >= p[2]]
        if reach and reach[0][0] <= MOUNT_DISTANCE_M + GEOMETRY_TOL_M:
            _, name, a, b = reach[0]
            mounts[poi.id] = _mounted(p, name, a, b, half_side)
            continue
        facing = _free_card(p, _viewpoint_direction(scn, poi.id, p, states, active_pois))
        entered = [(name, a, b) for _, name, a, b in placed if _card_enters(scn, name, facing, half_side)]
        if entered:
            name, a, b = entered[0]
            turned = _free_card(p, _outward_normal(a, b))
            clear = not any(_card_enters(scn, other, turned, half_side) for _, other, _, _ in placed)
            facing = turned if clear else _mounted(p, name, a, b, half_side)
        mounts[poi.id] = facing
    return mounts


def _face_top(scn: Scenario, support: str) -> float:
    """Height (m) of the face's top: its obstacle's, or the ceiling for a wall."""
    kind, _, name = support.partition(":")
    if kind == "wall":
        return scn.workspace.ceiling
    return next(o for o in scn.obstacles if o.id == name).top(scn.workspace)


def _face_distance(p_xy: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance (m) in the floor plan from ``p_xy`` to the face ``a -> b``."""
    edge = b - a
    u = float(np.clip(np.dot(p_xy - a, edge) / np.dot(edge, edge), 0.0, 1.0))
    return float(np.linalg.norm(p_xy - (a + u * edge)))


def _outward_normal(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The free side of ``a -> b`` is on its right: normal ``(e_y, -e_x)``."""
    edge = b - a
    return np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)


def _mounted(p: np.ndarray, name: str, a: np.ndarray, b: np.ndarray, half_side_m: float) -> TagMount:
    """The card flush on the face ``a -> b``, its centre level with the PoI at the PoI's foot on
    the face, slid along the face as far as it takes to lie within it (centred on a face
    narrower than the card)."""
    normal = _outward_normal(a, b)
    length = float(np.linalg.norm(b - a))
    along = (b - a) / length
    u = float(np.dot(p[:2] - a, along))
    u = float(np.clip(u, half_side_m, length - half_side_m)) if length >= 2.0 * half_side_m else 0.5 * length
    foot = a + u * along
    return TagMount(normal, np.array([foot[0], foot[1], p[2]]), name)


def _free_card(p: np.ndarray, normal_xy: np.ndarray) -> TagMount:
    """A free card facing ``normal_xy``, standing just behind the PoI, so that its printed face
    is the visible point."""
    return TagMount(normal_xy, p - TAG_THICKNESS_M * np.array([normal_xy[0], normal_xy[1], 0.0]), "")


def _viewpoint_direction(scn: Scenario, poi_id: str, p: np.ndarray, states: np.ndarray | None,
                         active_pois: Sequence[Sequence[str]] | None) -> np.ndarray:
    """Unit floor-plan direction from the PoI to the mean position it is watched from."""
    viewpoints = np.asarray(scn.start[:2])[None, :]
    if states is not None and active_pois is not None:
        watching = np.array([poi_id in active for active in active_pois], dtype=bool)
        if watching.any():
            viewpoints = np.asarray(states)[watching, :2]
    direction = viewpoints.mean(axis=0) - p[:2]
    norm = float(np.hypot(*direction))
    return direction / norm if norm > 1e-9 else np.array([-1.0, 0.0])


def card_footprint(mount: TagMount, half_side_m: float) -> shapely.Polygon:
    """The floor plan of a tag's card and its printed face: ``2 half_side_m`` wide, from the
    card's back to the face's front."""
    n = np.asarray(mount.normal_xy, dtype=float)
    right = np.array([-n[1], n[0]])
    back = np.asarray(mount.back_xyz, dtype=float)[:2]
    depth = TAG_THICKNESS_M + 0.5 * MARKER_THICKNESS_M
    return shapely.Polygon([back - half_side_m * right, back + half_side_m * right,
                            back + half_side_m * right + depth * n, back - half_side_m * right + depth * n])


def _card_enters(scn: Scenario, support: str, mount: TagMount, half_side_m: float) -> bool:
    """Whether the card reaches into the obstacle ``obstacle:<id>`` (within its height) or
    through the wall ``wall:<side>`` by more than :data:`GEOMETRY_TOL_M`."""
    card = card_footprint(mount, half_side_m)
    kind, _, name = support.partition(":")
    if kind == "wall":
        inside = shapely.box(*scn.workspace.min_xy, *scn.workspace.max_xy).buffer(GEOMETRY_TOL_M, join_style="mitre")
        return not inside.covers(card)
    obstacle = next(o for o in scn.obstacles if o.id == name)
    z = float(mount.back_xyz[2])
    if z - half_side_m >= obstacle.top(scn.workspace) or z + half_side_m <= scn.workspace.floor:
        return False
    return shapely.Polygon(obstacle.polygon).buffer(-GEOMETRY_TOL_M, join_style="mitre").intersects(card)


def scene_mjcf(
    scn: Scenario,
    mounts: Mapping[str, TagMount],
    texture_files: Mapping[str, str] | None = None,
    flight: PiecewisePoly | None = None,
    replay_hz: float = 10.0,
) -> str:
    """MJCF text of the scene.

    ``mounts[poi id]``: where the tag's card sits (:func:`tag_mounts`); ``texture_files[poi
    id]``: its marker image, relative to the model's folder (plain white faces without);
    ``flight``: the flight to replay (the drone at the start without one).
    """
    ws = scn.workspace
    lo, hi = np.asarray(ws.min), np.asarray(ws.max)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)

    root = ET.Element("mujoco", model=f"visplan {scn.name}")
    ET.SubElement(root, "compiler", angle="radian")
    ET.SubElement(root, "option", timestep="0.002", gravity="0 0 -9.81")
    # Offscreen room for the onboard view at 4x the camera's resolution: a distant tag only
    # spans a few of the AI-deck's pixels.
    width, height = scn.camera.resolution
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth=str(4 * width), offheight=str(4 * height))
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.5 0.5 0.5")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", name="grid", type="2d", builtin="checker", width="512", height="512",
                  rgb1="0.75 0.75 0.75", rgb2="0.65 0.65 0.65")
    ET.SubElement(asset, "material", name="floor", texture="grid", texrepeat="8 8", texuniform="true")
    ET.SubElement(asset, "material", name="obstacle", rgba="0.55 0.45 0.35 1")
    ET.SubElement(asset, "material", name="tag", rgba="0.95 0.95 0.95 1")
    for poi_id, file in (texture_files or {}).items():
        ET.SubElement(asset, "texture", name=f"tag:{poi_id}", type="2d", file=file)
        ET.SubElement(asset, "material", name=f"tag:{poi_id}", texture=f"tag:{poi_id}")

    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", name="sun", pos=_fmt([centre[0], centre[1], hi[2] + 3.0]), dir="0 0 -1",
                  directional="true")
    # The floor is a plane (a half-space for contacts) at the workspace's floor height.
    ET.SubElement(world, "geom", name="floor", type="plane", material="floor",
                  pos=_fmt([centre[0], centre[1], lo[2]]), size=_fmt([half[0], half[1], 0.1]))
    ET.SubElement(world, "site", name="workspace", type="box", pos=_fmt(centre), size=_fmt(half),
                  rgba="0.3 0.5 0.9 0.05")

    for obstacle in scn.obstacles:
        body = ET.SubElement(world, "body", name=f"obstacle:{obstacle.id}")
        top = obstacle.top(ws)
        for k, piece in enumerate(convex_partition(obstacle.polygon)):
            ring = np.asarray(piece.exterior.coords)[:-1]
            bottom = np.column_stack([ring, np.full(len(ring), lo[2])])
            upper = np.column_stack([ring, np.full(len(ring), top)])
            mesh_name = f"obstacle:{obstacle.id}:{k}"
            ET.SubElement(asset, "mesh", name=mesh_name, vertex=_fmt(np.vstack([bottom, upper])))
            ET.SubElement(body, "geom", name=mesh_name, type="mesh", mesh=mesh_name, material="obstacle")

    for poi in scn.pois:
        mount = mounts[poi.id]
        n_xy = np.asarray(mount.normal_xy, dtype=float)
        right = np.array([-n_xy[1], n_xy[0], 0.0])  # up x normal: the tag's image x axis
        body = ET.SubElement(world, "body", name=f"tag:{poi.id}", pos=_fmt(mount.back_xyz),
                             xyaxes=_fmt(np.concatenate([right, [0.0, 0.0, 1.0]])))
        half_side = 0.5 * printed_side_m(poi.tag_size)
        material = f"tag:{poi.id}" if texture_files and poi.id in texture_files else "tag"
        ET.SubElement(body, "geom", name=f"tag:{poi.id}:back", type="box", material="tag",
                      pos=_fmt([0.0, 0.0, 0.5 * TAG_THICKNESS_M]),
                      size=_fmt([half_side, half_side, 0.5 * TAG_THICKNESS_M]))
        ET.SubElement(body, "geom", name=f"tag:{poi.id}", type="box", material=material,
                      pos=_fmt([0.0, 0.0, TAG_THICKNESS_M]),
                      size=_fmt([half_side, half_side, 0.5 * MARKER_THICKNESS_M]))

    for name, state, rgba in (("start", scn.start, "0.1 0.7 0.2 0.6"), ("goal", scn.goal, "0.8 0.2 0.1 0.6")):
        yaw = state[3]
        ET.SubElement(world, "site", name=name, type="sphere", size="0.05", pos=_fmt(state[:3]),
                      quat=_fmt([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]), rgba=rgba)

    x, y, z, yaw = scn.start
    lens = camera_intrinsics(scn)
    # MuJoCo cameras look along their -z with +y up: x right = (sin, -cos, 0) gives -z forward.
    ET.SubElement(world, "camera", lens, name="start_view", pos=_fmt([x, y, z]),
                  xyaxes=_fmt([math.sin(yaw), -math.cos(yaw), 0.0, 0.0, 0.0, 1.0]))

    drone = ET.SubElement(world, "body", name="drone", mocap="true", pos=_fmt([x, y, z]),
                          quat=_fmt([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]))
    ET.SubElement(drone, "geom", name="drone", type="box", size=_fmt(DRONE_HALF_SIZE_M), rgba="0.15 0.15 0.15 1",
                  contype="0", conaffinity="0")
    # Body x forward: camera x right = body -y, camera y up = body z.
    ET.SubElement(drone, "camera", lens, name="onboard", pos="0 0 0", xyaxes="0 -1 0 0 0 1")
    if flight is not None:
        keyframe = ET.SubElement(root, "keyframe")
        for t, position, quat in zip(*replay_poses(flight, replay_hz)):
            ET.SubElement(keyframe, "key", time=f"{t:.6g}", mpos=_fmt(position),
                          mquat=_fmt([quat[3], quat[0], quat[1], quat[2]]))

    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def camera_intrinsics(scn: Scenario) -> dict[str, str]:
    """MJCF attributes of a pinhole camera with the planner's field of view in both axes.

    A sensor ``2 tan(half_fov_h)`` by ``2 tan(half_fov_v)`` at a focal length of 1 sees
    exactly ``2 half_fov_h`` across and ``2 half_fov_v`` up and down; ``resolution`` is the
    scenario camera's, so that a render at that resolution (or any multiple of it) has the
    planner's image, pixel for pixel. (``fovy`` alone would give the horizontal FoV that the
    render's aspect makes of it.)
    """
    cam = scn.camera
    return {"resolution": _fmt(cam.resolution), "focal": "1 1",
            "sensorsize": _fmt([2.0 * math.tan(cam.half_fov_h), 2.0 * math.tan(cam.half_fov_v)])}


def replay_poses(flight: PiecewisePoly, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t (N,), position (N, 3), quaternion xyzw (N, 4))`` every ``1 / rate_hz`` s of the
    flight and at its end: the keyframes of the replay."""
    t = np.append(np.arange(0.0, flight.duration_s, 1.0 / rate_hz), flight.duration_s)
    state = flight.evaluate(t)
    acceleration = flight.evaluate(t, order=2)[:, :3]
    return t, state[:, :3], quat_xyzw(R_world_body(acceleration, state[:, 3]))


def write_scene(
    scn: Scenario,
    mounts: Mapping[str, TagMount],
    out_path: str | os.PathLike[str],
    flight: PiecewisePoly | None = None,
) -> list[Path]:
    """Write the MJCF to ``out_path`` and its marker images to ``<stem>_tags/``; the paths written."""
    out_path = Path(out_path)
    tag_dir = out_path.with_name(f"{out_path.stem}_tags")
    tag_dir.mkdir(exist_ok=True)
    written, texture_files = [], {}
    for poi in scn.pois:
        image_path = tag_dir / f"tag36h11_{poi.tag_id}.png"
        if not cv2.imwrite(str(image_path), tag_image(poi.tag_id, cell_px=32)):
            raise OSError(f"could not write {image_path}")
        written.append(image_path)
        texture_files[poi.id] = f"{tag_dir.name}/{image_path.name}"
    write_atomic(out_path, scene_mjcf(scn, mounts, texture_files, flight))
    return [out_path, *dict.fromkeys(written)]
