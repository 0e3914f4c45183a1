"""A MuJoCo (MJCF) scene of a scenario: floor, workspace, obstacle prisms, tags, start and goal.

For simulators that read MJCF (crazyflow, CrazySim); they bring their own Crazyflie model, so
the scene holds only the environment, all of it static. MuJoCo collides a mesh as its convex
hull, so each obstacle's floor plan is cut into convex pieces (a constrained triangulation
whose triangles are merged while they stay convex) and each piece becomes one prism mesh.

Names, for a simulator or a test to find things by: body ``obstacle:<id>`` with geoms
``obstacle:<id>:<k>``; body ``tag:<id>`` with geom ``tag:<id>`` (a thin plate whose front
carries the AprilTag 36h11 marker drawn by :func:`visplan.render.tag_image`, ``tag_size`` its
black square, with the one-cell white quiet zone around it; it faces the mean position the plan
watches it from, where the synthetic camera view turns each tag to its viewer); sites
``workspace`` (the flight box, visual only), ``start`` and ``goal``; camera ``start_view``, the
onboard camera at the start state. Quaternions in MJCF are w-first.

:func:`write_scene` writes the XML and, beside it in ``<name>_tags/``, the marker images it
references (MuJoCo reads textures from files, relative to the model's folder).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from visplan.geometry import convex_partition
from visplan.render import QUIET_CELLS, TAG_CELLS, tag_image
from visplan.scenario import Scenario

TAG_THICKNESS_M = 0.004
"""Thickness of a tag's plate (m): printed on card, standing just off its support."""


def _fmt(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def tag_facing(scn: Scenario, states: np.ndarray | None, active_pois: Sequence[Sequence[str]] | None) -> dict[str, np.ndarray]:
    """Horizontal unit vectors ``(2,)`` from each tag toward where the plan watches it from.

    The mean position of the states that watch the PoI; without a plan (or never watched), the
    start. A tag seen from its front is what the camera of the plan expects.
    """
    facing = {}
    for poi in scn.pois:
        p_xy = np.asarray(poi.position[:2])
        viewpoints = np.asarray(scn.start[:2])[None, :]
        if states is not None and active_pois is not None:
            watching = np.array([poi.id in active for active in active_pois], dtype=bool)
            if watching.any():
                viewpoints = np.asarray(states)[watching, :2]
        direction = viewpoints.mean(axis=0) - p_xy
        norm = float(np.hypot(*direction))
        facing[poi.id] = direction / norm if norm > 1e-9 else np.array([-1.0, 0.0])
    return facing


def scene_mjcf(
    scn: Scenario, facing_xy: Mapping[str, np.ndarray], texture_files: Mapping[str, str] | None = None
) -> str:
    """MJCF text of the scene.

    ``facing_xy[poi id]``: the tag's horizontal front (:func:`tag_facing`); ``texture_files[poi
    id]``: its marker image, relative to the model's folder (plain white plates without).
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

    plate_side = (TAG_CELLS + 2 * QUIET_CELLS) / TAG_CELLS
    for poi in scn.pois:
        n_xy = np.asarray(facing_xy[poi.id], dtype=float)
        right = np.array([-n_xy[1], n_xy[0], 0.0])  # up x normal: the tag's image x axis
        # The plate stands just behind the PoI, so its printed face is the visible point.
        centre_tag = np.asarray(poi.position) - 0.5 * TAG_THICKNESS_M * np.array([n_xy[0], n_xy[1], 0.0])
        body = ET.SubElement(world, "body", name=f"tag:{poi.id}", pos=_fmt(centre_tag),
                             xyaxes=_fmt(np.concatenate([right, [0.0, 0.0, 1.0]])))
        half_side = 0.5 * plate_side * poi.tag_size
        material = f"tag:{poi.id}" if texture_files and poi.id in texture_files else "tag"
        ET.SubElement(body, "geom", name=f"tag:{poi.id}", type="box", material=material,
                      size=_fmt([half_side, half_side, 0.5 * TAG_THICKNESS_M]))

    for name, state, rgba in (("start", scn.start, "0.1 0.7 0.2 0.6"), ("goal", scn.goal, "0.8 0.2 0.1 0.6")):
        yaw = state[3]
        ET.SubElement(world, "site", name=name, type="sphere", size="0.05", pos=_fmt(state[:3]),
                      quat=_fmt([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]), rgba=rgba)

    x, y, z, yaw = scn.start
    # MuJoCo cameras look along their -z with +y up: x right = (sin, -cos, 0) gives -z forward.
    ET.SubElement(world, "camera", name="start_view", pos=_fmt([x, y, z]),
                  xyaxes=_fmt([math.sin(yaw), -math.cos(yaw), 0.0, 0.0, 0.0, 1.0]),
                  fovy=f"{math.degrees(2.0 * scn.camera.half_fov_v):.6g}")

    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def write_scene(scn: Scenario, facing_xy: Mapping[str, np.ndarray], out_path: str | os.PathLike[str]) -> list[Path]:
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
    out_path.write_text(scene_mjcf(scn, facing_xy, texture_files))
    return [out_path, *dict.fromkeys(written)]
