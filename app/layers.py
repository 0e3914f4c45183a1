"""Scene nodes drawn from the document and the plan; only the worker thread calls these.

Shared nodes live in ``server.scene`` (every browser sees them): the workspace, the editable
objects with their gizmos, and the plan's layers under ``/layers/<name>``. Each browser has its
own drone with its camera frustum (following its timeline) and its own vector field (at its
drone's height), in ``client.scene``. A browser hides a layer by shadowing ``/layers/<name>``
with an invisible client-scoped frame, which hides the shared children beneath it for that
browser only.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import viser

from visplan_app import meshes
from visplan.render import tag_mounts
from visplan_app.plan import Field, InvalidEdit, ObjectRef, Plan, parse_document
from visplan_app.state import LAYER_DEFAULTS, ObstacleFrame

#: Layer frames; the field is drawn per browser under its frame, the others are shared.
LAYER_NAMES = tuple(LAYER_DEFAULTS)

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
_BASELINE_OK_RGB = (120, 120, 120)
_BASELINE_BAD_RGB = (230, 30, 30)
_BLOCKED_RGB = (150, 150, 150)
_START_RGB = (30, 150, 60)
_GOAL_RGB = (200, 60, 30)

MoveCallback = Callable[[ObjectRef, viser.TransformControlsEvent], None]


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
    """PoI id -> floor-plan normal of the wall its tag is fixed to (``visplan.render.tag_mounts``);
    empty while the document does not load, so that the editor can still draw it."""
    try:
        scn = parse_document(doc)
    except InvalidEdit:
        return {}
    return {
        poi.id: (float(n[0]), float(n[1])) for poi, n in zip(scn.pois, tag_mounts(scn)) if np.all(np.isfinite(n))
    }


def node_of(target: ObjectRef) -> str:
    """Scene name of an editable object's gizmo."""
    if target.kind in ("start", "goal"):
        return f"/objects/{target.kind}"
    return f"/objects/{target.kind}_{_slug(target.key)}"


@dataclass
class SharedScene:
    """The shared scene: workspace, editable objects with gizmos, the plan's layers."""

    server: viser.ViserServer
    on_move: MoveCallback
    gizmos: dict[ObjectRef, viser.TransformControlsHandle] = field(default_factory=dict)
    error_label: viser.LabelHandle | None = None
    region_outlines: list[viser.LineSegmentsHandle] = field(default_factory=list)
    baseline_path: viser.LineSegmentsHandle | None = None
    segments_drawn: int = 0

    def draw_frames(self) -> None:
        for name in LAYER_NAMES:
            self.server.scene.add_frame(f"/layers/{name}", show_axes=False)

    def draw_workspace(self, doc: dict) -> None:
        ws = doc.get("workspace", {})
        p_min = _float3(ws.get("min"), (-4.0, -4.0, 0.0))
        p_max = _float3(ws.get("max"), (4.0, 4.0, 2.5))
        self.server.scene.add_line_segments(
            "/workspace/bounds", meshes.box_edges(p_min, p_max), (110, 110, 120), thickness=0.015
        )
        self.server.scene.add_grid(
            "/workspace/floor",
            width=p_max[0] - p_min[0],
            height=p_max[1] - p_min[1],
            position=(0.5 * (p_min[0] + p_max[0]), 0.5 * (p_min[1] + p_max[1]), p_min[2]),
            cell_size=0.5,
            section_size=1.0,
        )

    def rebuild_objects(self, doc: dict, frames: dict[str, ObstacleFrame]) -> None:
        """Draw every editable object anew with its gizmo (after a load, an add or a delete)."""
        scene = self.server.scene
        for handle in self.gizmos.values():
            handle.remove()
        self.gizmos.clear()
        self.error_label = None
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
            gizmo = self._gizmo(
                target, (*frame.origin_xy, top), 0.0, scale=0.6, active_axes=(True, True, False)
            )
            mesh = meshes.prism_mesh(frame.local_xy, top)
            scene.add_mesh_simple(
                f"{gizmo.name}/prism",
                mesh.vertices,
                mesh.faces,
                color=_OBSTACLE_RGB,
                opacity=0.85,
                position=(0.0, 0.0, -top),
            )
            # Below the top, so that the name does not sit on the gizmo's handles.
            scene.add_label(f"{gizmo.name}/name", key, position=(0.0, 0.0, -0.25))
        p_start = _float3(doc.get("start", [0, 0, 0, 0])[:3])
        wall_normals = _wall_normals(doc)
        for poi in doc.get("pois", []):
            key = str(poi.get("id"))
            p_world = _float3(poi.get("position"))
            target = ObjectRef("poi", key)
            gizmo = self._gizmo(target, p_world, 0.0, scale=0.4, disable_rotations=True)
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
            scene.add_label(f"{gizmo.name}/name", key, position=(0.0, 0.0, 0.5 * side + 0.08))
        drone = meshes.crazyflie_mesh(DRONE_SCALE)
        poses = [(ObjectRef("start"), doc.get("start"), "start", _START_RGB)]
        mission = doc.get("mission") or []
        for index, segment in enumerate(mission[:-1]):
            poses.append((ObjectRef("mission", str(index)), segment.get("goal"), f"waypoint {index + 1}", _GOAL_RGB))
        poses.append((ObjectRef("goal"), doc.get("goal"), "goal", _GOAL_RGB))
        for target, values, title, rgb in poses:
            pose = _pose4(values)
            if pose is None:
                continue
            gizmo = self._gizmo(
                target, pose[0], pose[1], scale=0.45, rotation_limits=((0.0, 0.0), (0.0, 0.0), (-1000.0, 1000.0))
            )
            scene.add_mesh_simple(f"{gizmo.name}/drone", drone.vertices, drone.faces, color=rgb)
            scene.add_line_segments(f"{gizmo.name}/heading", meshes.heading_arrow(0.35), rgb, thickness=0.02)
            scene.add_label(f"{gizmo.name}/name", title, position=(0.0, 0.0, 0.12))

    def _gizmo(self, target: ObjectRef, position, yaw: float, **options) -> viser.TransformControlsHandle:
        gizmo = self.server.scene.add_transform_controls(
            node_of(target), position=position, wxyz=meshes.quat_z(yaw), depth_test=False, **options
        )

        def moved(event: viser.TransformControlsEvent) -> None:
            self.on_move(target, event)

        gizmo.on_update(moved)
        self.gizmos[target] = gizmo
        return gizmo

    def show_error(self, target: ObjectRef | None, message: str | None) -> None:
        """Put the message of an invalid edit next to its object (or remove the old one)."""
        if self.error_label is not None:
            self.error_label.remove()
            self.error_label = None
        if message is None or target is None or target not in self.gizmos:
            return
        self.error_label = self.server.scene.add_label(
            f"{self.gizmos[target].name}/error", f"⚠ {message}", position=(0.0, 0.0, 0.3), anchor="bottom-center"
        )

    def draw_plan(self, plan: Plan) -> None:
        """Every shared layer of a plan; call inside ``server.atomic()``."""
        scene = self.server.scene
        outlines = [
            scene.add_line_segments(
                f"/layers/regions/poi_{index}",
                meshes.polygon_outline(region, 0.01 + 0.004 * index),
                _REGION_RGBS[index % len(_REGION_RGBS)],
                thickness=0.025,
            )
            for index, (_, region) in enumerate(plan.regions)
        ]
        for stale in self.region_outlines[len(outlines):]:
            stale.remove()
        self.region_outlines = outlines
        for k, (region, virtual) in enumerate(zip(plan.region_watched, plan.virtual)):
            self._draw_segment_areas(k, region, virtual)
        for k in range(len(plan.region_watched), self.segments_drawn):
            scene.remove_by_name(f"/layers/regions/seg{k}")
            scene.remove_by_name(f"/layers/virtual/seg{k}")
        self.segments_drawn = len(plan.region_watched)
        p_world = plan.state[:, :3]
        if len(p_world) >= 2:
            scene.add_line_segments(
                "/layers/trajectory/path", np.stack([p_world[:-1], p_world[1:]], axis=1), _TRAJECTORY_RGB, thickness=0.02
            )
            # Its shadow on the floor, where the regions and virtual obstacles are drawn: in
            # perspective the path in the air seems to cross areas it only passes over.
            track = p_world.copy()
            track[:, 2] = plan.scenario.workspace.min[2] + 0.015
            scene.add_line_segments(
                "/layers/trajectory/ground_track", np.stack([track[:-1], track[1:]], axis=1), _TRACK_RGB, thickness=0.012
            )
        self.draw_baseline(plan)

    def _fill(self, name: str, geometry, z_m: float, rgb, opacity: float) -> None:
        vertices, faces = meshes.polygon_fill(geometry, z_m)
        self.server.scene.add_mesh_simple(
            name,
            vertices if len(faces) else np.zeros((3, 3)),
            faces if len(faces) else np.zeros((1, 3), dtype=np.int64),
            color=rgb,
            opacity=opacity,
            side="double",
            visible=bool(len(faces)),
        )

    def _draw_segment_areas(self, k: int, region, virtual) -> None:
        """Segment ``k``'s watched region and virtual obstacles, each under a per-segment frame
        that every browser shows only while its timeline is in that segment."""
        scene = self.server.scene
        for layer in ("regions", "virtual"):
            scene.add_frame(f"/layers/{layer}/seg{k}", show_axes=False)
        self._fill(f"/layers/regions/seg{k}/watched", region, 0.004, _WATCHED_FILL_RGB, 0.3)
        for index, (name, geometry, rgb) in enumerate(
            (
                ("horizontal", virtual.horizontal, _VIRTUAL_H_RGB),
                ("vertical", virtual.vertical, _VIRTUAL_V_RGB),
                ("joint", virtual.joint, _VIRTUAL_J_RGB),
            )
        ):
            z_m = 0.006 + 0.002 * index
            self._fill(f"/layers/virtual/seg{k}/{name}", geometry, z_m, rgb, 0.35)
            scene.add_line_segments(
                f"/layers/virtual/seg{k}/{name}_outline", meshes.polygon_outline(geometry, z_m + 0.006), rgb, thickness=0.02
            )

    def draw_baseline(self, plan: Plan) -> None:
        # Drawn afresh each time (never recoloured in place), removed when there is none.
        if self.baseline_path is not None:
            self.baseline_path.remove()
            self.baseline_path = None
        run = plan.baseline
        if run is None or len(run.p_world) < 2:
            return
        segments = np.stack([run.p_world[:-1], run.p_world[1:]], axis=1)
        bad = run.violated[:-1] | run.violated[1:]
        colors = np.where(bad[:, None, None], np.array(_BASELINE_BAD_RGB), np.array(_BASELINE_OK_RGB))
        self.baseline_path = self.server.scene.add_line_segments(
            "/layers/baseline/path", segments, np.broadcast_to(colors, segments.shape).astype(np.uint8), thickness=0.04
        )


def drone_pose(y: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Position and orientation (body x along the heading) of a state ``[x, y, z, yaw]``."""
    return (float(y[0]), float(y[1]), float(y[2])), meshes.quat_z(float(y[3]))


@dataclass
class ClientScene:
    """One browser's own nodes: its layer toggle frames, its drone with frustum, its field."""

    client: viser.ClientHandle
    toggles: dict[str, viser.FrameHandle] = field(default_factory=dict)
    drone: viser.FrameHandle | None = None
    frustum: viser.CameraFrustumHandle | None = None
    frustum_key: tuple | None = None
    segment_frames: dict[str, viser.FrameHandle] = field(default_factory=dict)

    def set_layers(self, layers: dict[str, bool]) -> None:
        for name in LAYER_NAMES:
            visible = bool(layers.get(name, True))
            handle = self.toggles.get(name)
            if handle is None:
                self.toggles[name] = self.client.scene.add_frame(f"/layers/{name}", show_axes=False, visible=visible)
            elif handle.visible != visible:
                handle.visible = visible

    def show_segment(self, segment: int, count: int) -> None:
        """Show the watched region and virtual obstacles of the segment the timeline is in."""
        for k in range(max(count, len(self.segment_frames))):
            for layer in ("regions", "virtual"):
                name = f"/layers/{layer}/seg{k}"
                handle = self.segment_frames.get(name)
                if k >= count:
                    if handle is not None:
                        handle.remove()
                        del self.segment_frames[name]
                    continue
                visible = k == segment
                if handle is None:
                    self.segment_frames[name] = self.client.scene.add_frame(name, show_axes=False, visible=visible)
                elif handle.visible != visible:
                    handle.visible = visible

    def draw_drone(self, plan: Plan, y: np.ndarray, image: np.ndarray | None) -> None:
        scene = self.client.scene
        position, wxyz = drone_pose(y)
        if self.drone is None:
            self.drone = scene.add_frame("/drone", show_axes=False, position=position, wxyz=wxyz)
            body = meshes.crazyflie_mesh(DRONE_SCALE)
            scene.add_mesh_simple("/drone/body", body.vertices, body.faces, color=(30, 30, 40))
        else:
            self.drone.position = position
            self.drone.wxyz = wxyz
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
        elif image is not None:
            self.frustum.image = image

    def draw_field(self, vector_field: Field) -> None:
        scene = self.client.scene
        if len(vector_field.arrows):
            scene.add_arrows(
                "/layers/field/arrows",
                vector_field.arrows,
                vector_field.colors,
                shaft_radius=0.018,
                head_radius=0.045,
                head_length=0.08,
            )
        else:
            scene.add_arrows("/layers/field/arrows", np.zeros((0, 2, 3)), (0, 0, 0))
        scene.add_point_cloud(
            "/layers/field/blocked",
            vector_field.blocked if len(vector_field.blocked) else np.zeros((0, 3)),
            _BLOCKED_RGB,
            point_size=0.05,
            point_shape="circle",
        )
