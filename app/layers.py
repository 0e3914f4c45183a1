"""Scene nodes drawn from a room's document and plan, one :class:`BrowserScene` per browser.

Every node lives in the browser's own ``client.scene``: browsers in different rooms see
different scenes, so nothing is drawn in the server's shared scene. A room's planner thread
draws its objects and plan layers into each of its browsers, and the view thread draws each
browser's own drone with its camera frustum, vector field and teaching layer (at its time on
the timeline); the browser's lock keeps the two from interleaving. The plan's layers hang
under ``/layers/<name>`` frames, so hiding a frame hides its layer. Only the object a browser
has chosen has its handles drawn whole; the others, and every object in a follower's scene, a
grab target (a follower's drag is refused, saying so next to the object).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Literal

import cv2
import numpy as np
import viser

from visplan.tags import tag_mounts

from . import layout, meshes
from . import viser_adapter as adapter
from .plan import (
    YAW_CCW_RGB,
    YAW_CW_RGB,
    Field,
    InvalidEdit,
    ObjectRef,
    Plan,
    parse_document,
    vector_field,
)
from .state import ObstacleFrame
from .teaching import WEDGE_RGB, WINDOW_BARRIER_RGB, WINDOW_FREE_RGB, WINDOW_POLE_RGB, Teaching, teaching_view
from .viser_adapter import Node, SceneFeed

#: The drone is drawn this many times life size: a 92 mm quadrotor is a speck in a room.
DRONE_SCALE = 3.0

_OBSTACLE_RGB = (150, 155, 170)
_REGION_RGBS = ((40, 160, 90), (40, 120, 200), (200, 140, 30), (160, 60, 190), (200, 70, 120), (60, 170, 170))
_WATCHED_FILL_RGB = (90, 200, 120)
_TRAJECTORY_RGB = (20, 90, 220)
_TRACK_RGB = (120, 150, 210)
_VIRTUAL_H_RGB = (150, 60, 200)
_VIRTUAL_V_RGB = (230, 130, 20)
_VIRTUAL_J_RGB = (210, 70, 150)
# Near black: on the light grey floor it stands apart from every other layer's colour.
_BASELINE_OK_RGB = (25, 25, 30)
_BASELINE_BAD_RGB = (230, 30, 30)
_BLOCKED_RGB = (150, 150, 150)
_START_RGB = (30, 150, 60)
_GOAL_RGB = (200, 60, 30)

#: ``(target, client, position_world_m, yaw_rad, final)``: a browser moved an object's handle;
#: the pose is the object's own (a pose handle's lift taken off).
MoveCallback = Callable[[ObjectRef, viser.ClientHandle, tuple[float, float, float], float, bool], None]

#: Size of every gizmo on the screen (px; drei's fixed scale): its arrows stay as easy to grab
#: when the camera moves away as when it comes close.
GIZMO_PX = 80.0

#: A pose's yaw ring is drawn wider than its arrows, so that a drag meant to move the pose does
#: not turn it.
YAW_RING_PX = 130.0

#: A pose's handle floats this high above its drone model (m), clear of the model, its heading
#: arrow, its name and the camera frustum, which would otherwise take the mouse.
HANDLE_LIFT_M = 0.4

#: Pose handles nearer than this to one placed before (m) are lifted this much higher again:
#: a start and goal that coincide get two handles.
HANDLE_APART_M = 0.3


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", text) or "_"


def _float3(values, default=(0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in values)
        return (x, y, z)
    except (TypeError, ValueError):
        return default


def _pose4(values) -> tuple[tuple[float, float, float], float] | None:
    try:
        x, y, z, yaw = (float(v) for v in values)
    except (TypeError, ValueError):
        return None
    return (x, y, z), yaw


def _wall_normals(doc: dict) -> dict[str, tuple[float, float]]:
    """PoI id -> floor-plan normal of the wall its tag is fixed to (``visplan.tags.tag_mounts``);
    empty while the document does not load, so that the editor can still draw it."""
    try:
        scn = parse_document(doc)
    except InvalidEdit:
        return {}
    return {
        poi.id: (float(n[0]), float(n[1])) for poi, n in zip(scn.pois, tag_mounts(scn)) if np.all(np.isfinite(n))
    }


#: An error label longer than this would run off the 3-D view beside an object near its edge;
#: the whole message is in the status.
ERROR_LABEL_CHARS = 36


def error_label_text(message: str) -> str:
    """The scene label of an invalid edit: its first words, the whole message being in the status."""
    head = message if len(message) <= ERROR_LABEL_CHARS else message[: ERROR_LABEL_CHARS - 1].rstrip(" :;,") + "…"
    return f"⚠ {head}" if head == message else f"⚠ {head} (see status)"


def handle_lift_m(p_world: np.ndarray, placed: list[np.ndarray]) -> float:
    """How high above ``p_world`` a pose's handle goes (m): :data:`HANDLE_LIFT_M`, and
    :data:`HANDLE_APART_M` more for as long as a handle ``placed`` before is that near."""
    lift_m = HANDLE_LIFT_M
    while any(np.linalg.norm(p_world + (0.0, 0.0, lift_m) - other) < HANDLE_APART_M for other in placed):
        lift_m += HANDLE_APART_M
    return lift_m


def node_of(target: ObjectRef) -> str:
    """Scene name of an editable object's gizmo."""
    if target.kind in ("start", "goal"):
        return f"/objects/{target.kind}"
    return f"/objects/{target.kind}_{_slug(target.key)}"


def drone_pose(y: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Position and orientation (body x along the heading) of a state ``[x, y, z, yaw]``."""
    return (float(y[0]), float(y[1]), float(y[2])), meshes.quat_z(float(y[3]))


#: The drawn flight keeps a point every this far along it (m): the plan's steps lie a couple of
#: centimetres apart, and each segment of a line costs a software-rendered page as much to draw
#: as a long one.
PATH_SPACING_M = 0.05


def thinned_path(p_world: np.ndarray, spacing_m: float = PATH_SPACING_M) -> np.ndarray:
    """The points of a path ``(N, 3)``, one per ``spacing_m`` of its length, and both ends."""
    if len(p_world) < 3:
        return p_world
    length_m = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p_world, axis=0), axis=1))])
    _, first = np.unique(np.floor(length_m / spacing_m), return_index=True)
    keep = np.union1d(first, [len(p_world) - 1])
    return p_world[keep]


#: A field arrow's line width (px), its barbs' length along it and half spread across it (m).
_FIELD_LINE_PX = 3.0
_FIELD_BARB_LENGTH_M = 0.08
_FIELD_BARB_SPREAD_M = 0.045


def _virtual_parts(virtual) -> list[tuple[str, tuple[float, float, float], tuple[np.ndarray, np.ndarray], np.ndarray]]:
    """A segment's virtual obstacles as drawn: (name, colour, filled mesh, outline segments) each,
    stacked a little apart in height so that overlapping ones stay visible."""
    parts = []
    for index, (name, geometry, rgb) in enumerate(
        (("horizontal", virtual.horizontal, _VIRTUAL_H_RGB), ("vertical", virtual.vertical, _VIRTUAL_V_RGB),
         ("joint", virtual.joint, _VIRTUAL_J_RGB))
    ):
        z_m = 0.006 + 0.002 * index
        parts.append((name, rgb, meshes.polygon_fill(geometry, z_m), meshes.polygon_outline(geometry, z_m + 0.006)))
    return parts


def field_arrow_segments(arrows: np.ndarray) -> np.ndarray:
    """Level arrows ``(N, 2, 3)`` as line segments ``(3N, 2, 3)``: each one's shaft and two barbs
    (shorter on an arrow shorter than a barb)."""
    start, end = arrows[:, 0], arrows[:, 1]
    delta = end - start
    length_m = np.linalg.norm(delta, axis=1, keepdims=True)
    along = delta / np.maximum(length_m, 1e-12)
    across = np.column_stack([-along[:, 1], along[:, 0], np.zeros(len(arrows))])
    shrink = np.minimum(1.0, length_m / _FIELD_BARB_LENGTH_M)
    back = end - shrink * _FIELD_BARB_LENGTH_M * along
    spread = shrink * _FIELD_BARB_SPREAD_M * across
    return np.stack([np.stack([start, end], axis=1), np.stack([back + spread, end], axis=1),
                     np.stack([back - spread, end], axis=1)], axis=1).reshape(-1, 2, 3)


@dataclass
class BrowserScene:
    """One browser's scene: workspace, the room's objects (with gizmos where it may edit them),
    the plan's layers, and its own drone, field and teaching layer."""

    client: viser.ClientHandle
    on_move: MoveCallback
    gizmos: dict[ObjectRef, viser.TransformControlsHandle] = field(default_factory=dict)
    yaw_rings: dict[ObjectRef, viser.TransformControlsHandle | viser.FrameHandle] = field(default_factory=dict)
    lifts: dict[ObjectRef, float] = field(default_factory=dict)
    dragging: set[ObjectRef] = field(default_factory=set)
    error_label: viser.LabelHandle | None = None
    notice_label: viser.LabelHandle | None = None
    layer_frames: dict[str, viser.FrameHandle] = field(default_factory=dict)
    segment_shown: int = 0
    drone: viser.FrameHandle | None = None
    frustum: viser.CameraFrustumHandle | None = None
    frustum_key: tuple | None = None
    drone_pose: tuple | None = None
    editable: bool = True
    chosen: ObjectRef | None = None
    """The object whose handles are drawn whole; every other one has a grab target only."""

    feed: SceneFeed = field(init=False)
    """The layers' nodes this browser has (:class:`visplan_app.viser_adapter.SceneFeed`)."""

    def __post_init__(self) -> None:
        self.feed = SceneFeed(self.client)
        # The default light's shadows would lie on the floor beside the occluded regions the
        # layers draw, and they are most of the cost of a frame in a software-rendered page
        # (three cascades of shadow maps rendered anew each frame).
        self.client.scene.configure_default_lights(cast_shadow=False)
        for layer in LAYERS:
            self.layer_frames[layer.name] = self.client.scene.add_frame(
                f"/layers/{layer.name}", show_axes=False, visible=layer.default
            )

    def draw_workspace(self, doc: dict) -> None:
        ws = doc.get("workspace", {})
        p_min = _float3(ws.get("min"), (-4.0, -4.0, 0.0))
        p_max = _float3(ws.get("max"), (4.0, 4.0, 2.5))
        self.client.scene.add_line_segments(
            "/workspace/bounds", meshes.box_edges(p_min, p_max), (110, 110, 120), thickness=0.015
        )
        self.client.scene.add_grid(
            "/workspace/floor",
            width=p_max[0] - p_min[0],
            height=p_max[1] - p_min[1],
            position=(0.5 * (p_min[0] + p_max[0]), 0.5 * (p_min[1] + p_max[1]), p_min[2]),
            cell_size=0.5,
            section_size=1.0,
        )

    def rebuild_objects(self, doc: dict, frames: dict[str, ObstacleFrame], editable: bool = True) -> None:
        """Draw every object anew, with its gizmo when ``editable`` (after a load, an add or a
        delete, a change of room)."""
        scene = self.client.scene
        self.editable = editable
        for handle in self.gizmos.values():
            handle.remove()
        self.gizmos.clear()
        self.yaw_rings.clear()
        self.lifts.clear()
        self.dragging.clear()
        self.error_label = None
        self.notice_label = None
        self.draw_workspace(doc)
        ceiling = _float3(doc.get("workspace", {}).get("max"), (4.0, 4.0, 2.5))[2]
        for obstacle in doc.get("obstacles", []):
            key = str(obstacle.get("id"))
            frame = frames.get(key)
            if frame is None:
                continue
            height = obstacle.get("height")
            top = float(height) if isinstance(height, (int, float)) else ceiling
            target = ObjectRef("obstacle", key)
            gizmo = self._gizmo(target, (*frame.origin_xy, top), 0.0, active_axes=(True, True, False))
            mesh = meshes.prism_mesh(frame.local_xy, top)
            scene.add_mesh_simple(
                f"{gizmo.name}/prism",
                mesh.vertices,
                mesh.faces,
                color=_OBSTACLE_RGB,
                opacity=0.85,
                position=(0.0, 0.0, -top),
            )
            # Beside the handle, not on it: left of it and a little below the top (the gizmo's
            # arrows and square point along +x and +y, and up).
            scene.add_label(f"{gizmo.name}/name", key, position=(0.0, 0.0, -0.25), anchor="center-right")
        p_start = _float3(doc.get("start", [0, 0, 0, 0])[:3])
        wall_normals = _wall_normals(doc)
        for poi in doc.get("pois", []):
            key = str(poi.get("id"))
            p_world = _float3(poi.get("position"))
            target = ObjectRef("poi", key)
            gizmo = self._gizmo(target, p_world, 0.0, disable_rotations=True)
            size = float(poi.get("tag_size", 0.16)) if isinstance(poi.get("tag_size", 0.16), (int, float)) else 0.16
            side = meshes.tag_render_size(size)
            # A tag on a wall lies flat on it, as the camera view draws it; a free one faces the
            # start pose.
            facing = wall_normals.get(key) or (p_start[0] - p_world[0], p_start[1] - p_world[1])
            scene.add_image(
                f"{gizmo.name}/tag",
                meshes.apriltag_image(int(poi.get("tag_id", 0)) if isinstance(poi.get("tag_id"), int) else 0),
                side,
                side,
                wxyz=meshes.facing_quat(facing),
            )
            scene.add_label(f"{gizmo.name}/name", key, position=(0.0, 0.0, -0.5 * side), anchor="top-right")
        drone = meshes.crazyflie_mesh(DRONE_SCALE)
        poses: list[tuple[ObjectRef, Any, str, tuple[int, int, int]]] = [
            (ObjectRef("start"), doc.get("start"), "start", _START_RGB)
        ]
        mission = doc.get("mission") or []
        for index, segment in enumerate(mission[:-1]):
            poses.append((ObjectRef("mission", str(index)), segment.get("goal"), f"waypoint {index + 1}", _GOAL_RGB))
        poses.append((ObjectRef("goal"), doc.get("goal"), "goal", _GOAL_RGB))
        handles: list[np.ndarray] = []
        for target, values, title, rgb in poses:
            pose = _pose4(values)
            if pose is None:
                continue
            lift_m = handle_lift_m(np.asarray(pose[0]), handles)
            handles.append(np.asarray(pose[0]) + (0.0, 0.0, lift_m))
            self.lifts[target] = lift_m
            gizmo = self._gizmo(target, tuple(handles[-1]), 0.0, disable_rotations=True)
            ring = self._yaw_ring(target, gizmo, pose[1])
            scene.add_mesh_simple(f"{ring.name}/drone", drone.vertices, drone.faces, color=rgb, position=(0.0, 0.0, -lift_m))
            scene.add_line_segments(
                f"{ring.name}/heading", meshes.heading_arrow(0.35), rgb, thickness=0.02, position=(0.0, 0.0, -lift_m)
            )
            # A stem from the handle down to its drone says whose handle it is.
            scene.add_line_segments(f"{gizmo.name}/stem", np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, -lift_m]]]), rgb, thickness=0.01)
            # At the drone model, left of it: the handle floats above, its arrows to the right.
            scene.add_label(f"{gizmo.name}/name", title, position=(0.0, 0.0, -lift_m), anchor="center-right")

    def take(self, target: ObjectRef | None, doc: dict, frames: dict[str, ObstacleFrame]) -> bool:
        """Choose ``target`` (or no object): draw the objects of ``doc`` anew, its handles whole,
        each object where its handles stand now (this browser's last drag may not be in ``doc``
        yet); whether the choice changed."""
        if target == self.chosen:
            return False
        standing = {t: (node.position, self.yaw_rings.get(t, node).wxyz) for t, node in self.gizmos.items()}
        self.chosen = target
        self.rebuild_objects(doc, frames, self.editable)
        for t, (position, wxyz) in standing.items():
            node = self.gizmos.get(t)
            if node is not None:
                node.position = position
                self.yaw_rings.get(t, node).wxyz = wxyz
        return True

    def _gizmo(self, target: ObjectRef, position, yaw: float, **options):
        """The object's node: a transform gizmo to drag, its arrows and rings for the chosen
        object, a grab target for the others (and for every object of a follower, whose drag
        the server refuses and undoes, so that it does not orbit the camera unexplained)."""
        if not self.editable or target != self.chosen:
            # Nine objects' arrows and rings hid the scene: an object not chosen keeps only the
            # gizmo's square in the floor's plane, of the same fixed screen size, which a press
            # takes (and a drag moves over the floor).
            options = {"active_axes": (True, True, False), "disable_axes": True, "disable_rotations": True}
        gizmo = self.client.scene.add_transform_controls(
            node_of(target), position=position, wxyz=meshes.quat_z(yaw), depth_test=False, fixed=True, scale=GIZMO_PX,
            **options,
        )

        def moved(event: viser.TransformControlsEvent) -> None:
            self._report_move(target, event, turned=False)

        gizmo.on_update(moved)
        self.gizmos[target] = gizmo
        return gizmo

    def _yaw_ring(self, target: ObjectRef, gizmo, yaw_rad: float):
        """A pose's heading: a ring about the vertical alone, under its handle, turning the drone
        model hung below it (a plain frame for a follower and for a pose not chosen)."""
        name, wxyz = f"{gizmo.name}/yaw", meshes.quat_z(yaw_rad)
        if not self.editable or target != self.chosen:
            ring = self.client.scene.add_frame(name, show_axes=False, wxyz=wxyz)
        else:
            ring = self.client.scene.add_transform_controls(
                name, wxyz=wxyz, depth_test=False, fixed=True, scale=YAW_RING_PX,
                active_axes=(True, True, False), disable_axes=True, disable_sliders=True,
            )

            def turned(event: viser.TransformControlsEvent) -> None:
                self._report_move(target, event, turned=True)

            ring.on_update(turned)
        self.yaw_rings[target] = ring
        return ring

    def object_pose(self, target: ObjectRef) -> tuple[tuple[float, float, float], float] | None:
        """Where an object's handles put it: its position (m; an obstacle's at its top) and yaw."""
        node = self.gizmos.get(target)
        if node is None:
            return None
        return self._pose_from(target, node, self.yaw_rings.get(target, node))

    def _pose_from(self, target: ObjectRef, moved, turned) -> tuple[tuple[float, float, float], float]:
        x, y, z = (float(v) for v in moved.position)
        return (x, y, z - self.lifts.get(target, 0.0)), meshes.yaw_of_quat(tuple(float(v) for v in turned.wxyz))

    def _report_move(self, target: ObjectRef, event: viser.TransformControlsEvent, turned: bool) -> None:
        """A page moved a handle of ``target``: its position gizmo, or its yaw ring if ``turned``."""
        # The pose is read from the handle the page moved (the event's), which a redraw of the
        # room's objects may since have replaced by a new one at the old pose.
        if event.client is None:
            return
        handle = event.target
        if turned:
            pose = self._pose_from(target, self.gizmos.get(target, handle), handle)
        else:
            pose = self._pose_from(target, handle, self.yaw_rings.get(target, handle))
        # While this browser drags a handle, moves the room makes (another browser's drag of the
        # same object) leave it alone: written between the page's pose and this callback, they
        # would be taken for where the page put it.
        if event.phase == "end":
            self.dragging.discard(target)
        else:
            self.dragging.add(target)
        self.on_move(target, event.client, pose[0], pose[1], event.phase == "end")

    def move_objects(self, poses: dict) -> None:
        """Put the objects another browser of the room moved where it left them.

        ``poses``: target -> ``(position, yaw_rad, source)``; this browser's own moves are
        skipped (its gizmo is under its mouse already). Obstacles keep their gizmo's height.
        """
        for target, (position, yaw_rad, source) in poses.items():
            node = self.gizmos.get(target)
            if node is None or source == self.client.client_id or target in self.dragging:
                continue
            z = float(node.position[2]) if target.kind == "obstacle" else float(position[2]) + self.lifts.get(target, 0.0)
            node.position = (float(position[0]), float(position[1]), z)
            if target.kind != "poi":
                self.yaw_rings.get(target, node).wxyz = meshes.quat_z(yaw_rad)

    def show_notice(self, target: ObjectRef, text: str) -> None:
        """A note next to an object, above its handle (a refused drag says why), until the
        objects are drawn anew."""
        name = f"{self.gizmos[target].name}/notice" if target in self.gizmos else None
        if self.notice_label is not None and self.notice_label.name == name:
            return
        if self.notice_label is not None:
            self.notice_label.remove()
            self.notice_label = None
        if name is not None:
            self.notice_label = self.client.scene.add_label(name, f"🔒 {text}", position=(0.0, 0.0, 0.15), anchor="bottom-right")

    def show_error(self, target: ObjectRef | None, message: str | None) -> None:
        """Put the message of an invalid edit next to its object (or remove the old one)."""
        if self.error_label is not None:
            self.error_label.remove()
            self.error_label = None
        self.notice_label = None
        if message is None or target is None or target not in self.gizmos:
            return
        # Under the object (a pose's: under its drone model), clear of its handle and its name.
        below_m = self.lifts.get(target, 0.3) + 0.15
        self.error_label = self.client.scene.add_label(
            f"{self.gizmos[target].name}/error", error_label_text(message), position=(0.0, 0.0, -below_m), anchor="top-center"
        )

    def show_layer(self, name: str, nodes: list[Node]) -> None:
        """Show a layer's nodes (built once for every browser, :attr:`Layer.nodes`) in place of
        what this browser had of it: a node it has is updated in place, one it has as it is
        is not sent, one no longer there is removed. A segment's frame (``/layers/<name>/seg<k>``)
        is shown only while this browser's timeline is in that segment."""
        for node in nodes:
            segment = _segment_of(node.name)
            self.feed.put(node, None if segment is None else segment == self.segment_shown)
        self.feed.keep_only(f"/layers/{name}/", {node.name for node in nodes})

    def set_layers(self, layers: dict[str, bool]) -> None:
        for name, handle in self.layer_frames.items():
            visible = bool(layers.get(name, True))
            if handle.visible != visible:
                handle.visible = visible

    def show_segment(self, segment: int) -> None:
        """Show the watched region and virtual obstacles of the segment the timeline is in."""
        self.segment_shown = segment
        for name in self.feed.names("/layers/"):
            shown = _segment_of(name)
            if shown is not None:
                self.feed.set_visible(name, shown == segment)

    def draw_drone(self, plan: Plan, y: np.ndarray, image: np.ndarray, encoded: tuple[str, bytes]) -> None:
        """The drone at state ``y``, its camera's frustum showing ``image`` (``encoded`` once
        for every browser, :func:`visplan_app.viser_adapter.encode_image`)."""
        scene = self.client.scene
        position, wxyz = drone_pose(y)
        if self.drone is None:
            self.drone = scene.add_frame("/drone", show_axes=False, position=position, wxyz=wxyz)
            body = meshes.crazyflie_mesh(DRONE_SCALE)
            scene.add_mesh_simple("/drone/body", body.vertices, body.faces, color=(30, 30, 40))
        elif self.drone_pose != (position, wxyz):
            # viser's setters compare with tolerances (a numpy call each): a class of followers
            # watching one step would pay them per browser for nothing.
            self.drone.position = position
            self.drone.wxyz = wxyz
        self.drone_pose = (position, wxyz)
        camera = plan.scenario.camera
        key = (camera.half_fov_v, camera.width, camera.height)
        fov_v = 2.0 * math.atan(0.5 * camera.height / camera.fy)
        if self.frustum is None or self.frustum_key != key:
            self.frustum = scene.add_camera_frustum(
                "/drone/camera",
                fov=fov_v,
                aspect=camera.width / camera.height,
                scale=0.35,
                color=(230, 120, 20),
                image=image,
                wxyz=meshes.quat_from_matrix(meshes.R_body_cam()),
            )
            self.frustum_key = key
        else:
            adapter.set_encoded_image(self.frustum, image, encoded, "_image_data")


def _segment_of(name: str) -> int | None:
    """``k`` when ``name`` is the frame of segment ``k`` of a layer (``/layers/<name>/seg<k>``)."""
    parts = name.split("/")
    if len(parts) == 4 and parts[3].startswith("seg") and parts[3][3:].isdigit():
        return int(parts[3][3:])
    return None


def _fill(name: str, fill: tuple[np.ndarray, np.ndarray], rgb, opacity: float) -> Node:
    vertices, faces = fill
    if not len(faces):
        # An empty region: a node to update in place once it is not, hidden meanwhile.
        return adapter.mesh(name, np.zeros((3, 3)), np.zeros((1, 3), dtype=np.int64), rgb, opacity, visible=False)
    return adapter.mesh(name, vertices, faces, rgb, opacity)


def regions_nodes(plan: Plan) -> list[Node]:
    """Each PoI's occlusion-free region outlined, and each segment's watched region filled."""
    lines = [meshes.polygon_outline(region, 0.01 + 0.004 * index) for index, (_, region) in enumerate(plan.regions)]
    nodes = [
        adapter.line_segments(f"/layers/regions/poi_{index}", segments, _REGION_RGBS[index % len(_REGION_RGBS)], 0.025)
        for index, segments in enumerate(lines)
    ]
    for k, region in enumerate(plan.region_watched):
        nodes.append(adapter.frame(f"/layers/regions/seg{k}"))
        nodes.append(_fill(f"/layers/regions/seg{k}/watched", meshes.polygon_fill(region, 0.004), _WATCHED_FILL_RGB, 0.3))
    return nodes


def virtual_nodes(plan: Plan) -> list[Node]:
    """Each segment's virtual obstacles: no yaw, no height, or not both together."""
    nodes = []
    for k, virtual in enumerate(plan.virtual):
        nodes.append(adapter.frame(f"/layers/virtual/seg{k}"))
        for name, rgb, fill, outline in _virtual_parts(virtual):
            nodes.append(_fill(f"/layers/virtual/seg{k}/{name}", fill, rgb, 0.35))
            nodes.append(adapter.line_segments(f"/layers/virtual/seg{k}/{name}_outline", outline, rgb, 0.02))
    return nodes


def trajectory_nodes(plan: Plan) -> list[Node]:
    """The planned flight, and its shadow on the floor."""
    p_world = thinned_path(plan.state[:, :3])
    if len(p_world) < 2:
        return []
    # Its shadow on the floor, where the regions and virtual obstacles are drawn: in
    # perspective the path in the air seems to cross areas it only passes over.
    track = p_world.copy()
    track[:, 2] = plan.scenario.workspace.min[2] + 0.015
    return [
        adapter.line_segments("/layers/trajectory/path", np.stack([p_world[:-1], p_world[1:]], axis=1), _TRAJECTORY_RGB, 0.02),
        adapter.line_segments("/layers/trajectory/ground_track", np.stack([track[:-1], track[1:]], axis=1), _TRACK_RGB, 0.012),
    ]


def baseline_nodes(plan: Plan) -> list[Node]:
    """The baseline chosen under Compare, red where it breaks a constraint."""
    run = plan.baseline
    if run is None or len(run.p_world) < 2:
        return []
    segments = np.stack([run.p_world[:-1], run.p_world[1:]], axis=1)
    bad = run.violated[:-1] | run.violated[1:]
    colors = np.where(bad[:, None, None], np.array(_BASELINE_BAD_RGB), np.array(_BASELINE_OK_RGB))
    return [adapter.line_segments("/layers/baseline/path", segments, np.broadcast_to(colors, segments.shape), 0.04)]


def field_nodes(vector_field: Field) -> list[Node]:
    """The field's arrows at the drone's height, and the grid points where no yaw and height sees
    every watched PoI."""
    # Each arrow a shaft and two barbs of one line node: a few hundred arrows as round shafts
    # and cones would give a software-rendered page some 25 000 triangles to draw each frame.
    if len(vector_field.arrows):
        colors = np.repeat(vector_field.colors, 3, axis=0)[:, None, :].repeat(2, axis=1)
        arrows = adapter.line_segments(
            "/layers/field/arrows", field_arrow_segments(vector_field.arrows), colors, _FIELD_LINE_PX, "screen"
        )
    else:
        arrows = adapter.line_segments("/layers/field/arrows", np.zeros((1, 2, 3)), (0, 0, 0), _FIELD_LINE_PX, "screen", visible=False)
    blocked = vector_field.blocked if len(vector_field.blocked) else np.zeros((0, 3))
    return [arrows, adapter.point_cloud("/layers/field/blocked", blocked, _BLOCKED_RGB, 0.05)]


def teaching_nodes(teaching: Teaching) -> list[Node]:
    """The FoV wedge and yaw-window arc on the floor, and the vertical band at the drone."""
    n = len(teaching.wedge)
    faces = np.column_stack([np.zeros(n - 2, dtype=np.int64), np.arange(1, n - 1), np.arange(2, n)])
    shown = bool(len(teaching.band))
    return [
        adapter.mesh("/layers/teaching/wedge", teaching.wedge, faces, WEDGE_RGB, 0.35),
        adapter.line_segments("/layers/teaching/window", teaching.arc, teaching.arc_colors, 0.05),
        adapter.line_segments(
            "/layers/teaching/band", teaching.band if shown else np.zeros((1, 2, 3)),
            teaching.band_colors if shown else (0, 0, 0), 0.05, visible=shown,
        ),
    ]


@dataclass(frozen=True)
class Layer:
    """One layer of the playground: its toggle, and how it is drawn.

    ``scope`` ``"room"``: its nodes are built from the room's plan, ``nodes(plan)``, once for all
    the browsers of the room, when the first of them that shows the layer needs them (a layer no
    browser shows costs nothing); ``"browser"``: for one browser at its timeline's step ``k`` by
    the view thread, ``nodes(compute(plan, k))`` (once per plan and step, whichever browsers are
    there; ``compute`` runs outside the browser's lock), and ``panel(gui, data)`` shows what it
    says in the panel. ``nodes`` ``None``: the room's sync draws it from the document, not from
    a plan. Every node is named under ``/layers/<name>/``. A new layer is one record in
    :data:`LAYERS`.
    """

    name: str
    """Its scene frame ``/layers/<name>`` and its key in a browser's layer switches."""
    title: str
    help: str
    """Shown beside its toggle."""
    default: bool
    """Whether it is on for a new browser."""
    scope: Literal["room", "browser"]
    nodes: Callable[[Any], list[Node]] | None
    compute: Callable[[Plan, int], Any] | None = None
    panel: Callable[[Any, Any], None] | None = None
    legend: tuple[tuple[tuple[int, int, int], str], ...] = ()
    """Its colours and what each means, for the legend."""


def _show_why(gui: Any, teaching: Teaching) -> None:
    gui.why.content = teaching.why


def _field_at(plan: Plan, k: int) -> Field:
    return vector_field(plan, plan.state[k], plan.segment_at(k))


LAYERS: tuple[Layer, ...] = (
    Layer(
        "field", "Vector field",
        "Arrows: the planner's planar velocity on a grid at the drone's height, coloured by yaw "
        "rate (red counter-clockwise, blue clockwise). Each arrow's yaw sits at the same place in "
        "its own FoV window (the yaws that keep every watched PoI in view) as the drone's does now. "
        "Grey dot: no yaw and height there sees every watched PoI.",
        default=True, scope="browser", nodes=field_nodes, compute=_field_at,
        legend=((YAW_CCW_RGB, "arrow turning left (yaw rate at its bound)"), (YAW_CW_RGB, "arrow turning right"),
                (_BLOCKED_RGB, "dot: no yaw and height sees every PoI")),
    ),
    Layer(
        "regions", "Occlusion-free regions",
        "Coloured outline per PoI: where an obstacle does not hide it (outside lies its occluded "
        "region, the obstacles' shadows). Green fill: the intersection over the watched PoIs.",
        default=True, scope="room", nodes=regions_nodes,
        legend=((_REGION_RGBS[0], "occlusion-free region of a PoI (one colour each)"),
                (_WATCHED_FILL_RGB, "fill: seen by every watched PoI")),
    ),
    Layer(
        "virtual", "Virtual obstacles",
        "With several PoIs: where no yaw and height keeps them all in view, although no real "
        "obstacle is there; the planner avoids these like walls. Purple: their bearings span more "
        "than the FoV (no yaw); orange: two PoIs' height bands never meet (no height); pink: "
        "each test passes alone but not together.",
        default=True, scope="room", nodes=virtual_nodes,
        legend=((_VIRTUAL_H_RGB, "virtual: bearings wider than the FoV"), (_VIRTUAL_V_RGB, "virtual: height bands apart"),
                (_VIRTUAL_J_RGB, "virtual: both together")),
    ),
    Layer(
        "trajectory", "Planned trajectory",
        "Blue: the CVF run from start to goal, re-planned on every edit; pale blue: its shadow on "
        "the floor, to read it against the regions drawn there.",
        default=True, scope="room", nodes=trajectory_nodes,
        legend=((_TRAJECTORY_RGB, "CVF flight"), (_TRACK_RGB, "its shadow on the floor")),
    ),
    Layer(
        "baseline", "Baseline overlay",
        "The baseline chosen under Compare, black where it keeps every constraint, red where it "
        "breaks one (any the trajectory metrics count: FoV, in front, line of sight, collision, "
        "stand-off, workspace, input bounds).",
        default=True, scope="room", nodes=baseline_nodes,
        legend=((_BASELINE_OK_RGB, "baseline keeping every constraint"), (_BASELINE_BAD_RGB, "baseline breaking one")),
    ),
    Layer(
        "teaching", "Teaching views",
        "At the timeline's time: the camera's field of view as a yellow wedge on the floor; the yaw "
        "window (the headings that keep every watched PoI in view) as an arc around the drone, "
        "green where the barrier leaves the yaw alone, orange where it pushes back (xi below mu), "
        "red beyond its pole (xi below chi), black the heading now; the green vertical band at the "
        "drone: the heights that keep every watched PoI in the vertical field of view. The "
        "Timeline folder says which constraint is closest to active.",
        default=True, scope="browser", nodes=teaching_nodes, compute=teaching_view, panel=_show_why,
        legend=((WEDGE_RGB, "camera's FoV on the floor"), (WINDOW_FREE_RGB, "yaw window, barrier idle; height band"),
                (WINDOW_BARRIER_RGB, "yaw window, barrier pushing back"), (WINDOW_POLE_RGB, "yaw window beyond the pole")),
    ),
    Layer(
        "layout", "Why a pose is excluded",
        "For a start, waypoint or goal that breaks a constraint (red), or has less than 5 cm to spare "
        "on it (orange), what excludes it, on the floor: the shadow of the obstacle that hides the "
        "PoI, the camera's FoV wedge (yellow) with the bearing to the PoI outside it and the yaws that "
        "would see it (green arc), the height band at the pose (green), the stand-off disc, the "
        "obstacle grown by the vehicle's radius, or the wall; a faint green line runs to the nearest "
        "admissible pose, where Move ... to the nearest admissible pose puts it.",
        default=True, scope="room", nodes=None,
        legend=((layout.BROKEN_RGB, "what excludes a pose"), (layout.NEAR_RGB, "what nearly excludes one"),
                (WEDGE_RGB, "the pose's FoV; green: the yaws that see"), (layout.FIX_RGB, "to the nearest admissible pose")),
    ),
)
"""The playground's layers, in the order of their toggles."""

#: The scene's objects, for the legend beside the layers.
OBJECT_LEGEND = ((_OBSTACLE_RGB, "obstacle"), (_START_RGB, "start"), (_GOAL_RGB, "goal and waypoints"))


def legend_image(layers: tuple[Layer, ...] = LAYERS, width_px: int = 320) -> np.ndarray:
    """The legend as an RGB image ``(H, width_px, 3)``: a swatch and a line per colour, the
    objects' first and then each layer's under its title."""
    rows: list[tuple[tuple[int, int, int] | None, str]] = [(None, "Objects"), *OBJECT_LEGEND]
    for layer in layers:
        if layer.legend:
            rows += [(None, layer.title), *layer.legend]
    row_px = 18
    image = np.full((row_px * len(rows) + 6, width_px, 3), 255, dtype=np.uint8)
    for i, (rgb, text) in enumerate(rows):
        top = 3 + i * row_px
        if rgb is None:
            cv2.putText(image, text, (4, top + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
            continue
        cv2.rectangle(image, (10, top + 3), (30, top + 14), tuple(int(c) for c in rgb), thickness=-1)
        cv2.rectangle(image, (10, top + 3), (30, top + 14), (90, 90, 90), thickness=1)
        cv2.putText(image, text, (38, top + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (40, 40, 40), 1, cv2.LINE_AA)
    return image


#: The layers drawn from a room's plan (the layout layer follows the document instead).
ROOM_LAYERS = tuple(layer for layer in LAYERS if layer.scope == "room" and layer.nodes is not None)


#: The layers drawn for each browser at its timeline's step.
BROWSER_LAYERS = tuple(layer for layer in LAYERS if layer.scope == "browser" and layer.nodes is not None)


def room_nodes(plan: Plan, layer: Layer) -> list[Node]:
    """A room layer's nodes of ``plan``, built by the first browser that needs them."""
    assert layer.nodes is not None
    return plan.drawing.get(("nodes", layer.name), partial(layer.nodes, plan))


def browser_nodes(plan: Plan, k: int, layer: Layer) -> tuple[Any, list[Node]]:
    """A browser layer's data and nodes at step ``k`` of ``plan``, built once for the browsers there."""
    nodes, compute = layer.nodes, layer.compute
    assert nodes is not None and compute is not None

    def build() -> tuple[Any, list[Node]]:
        data = compute(plan, k)
        return data, nodes(data)

    return plan.drawing.get((layer.name, k), build)


LAYER_NAMES = tuple(layer.name for layer in LAYERS)
LAYER_DEFAULTS = {layer.name: layer.default for layer in LAYERS}
"""Layer name -> whether it is on for a new browser."""
