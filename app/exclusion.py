"""The floor picture of why a pose is excluded (:func:`visplan_app.layout.exclusion_picture`) in
one browser's scene, under ``/layers/layout/``.

The picture is computed once per room document; each browser keeps its own nodes. A node that
stays from one picture to the next (a drag redraws the picture at each document) has its
properties set in place, so the page neither loses it for a frame nor builds it again; only the
nodes of what is gone are removed. Call inside the browser's ``client.atomic()``, so that a
mesh's new vertices and faces arrive together.
"""

from __future__ import annotations

import numpy as np
import viser

from .layout import FIX_RGB, Exclusion
from .plan import ObjectRef

#: The picture's frame: under ``/layers``, so that hiding ``/layers/layout`` hides it.
LAYOUT_FRAME = "/layers/layout"

#: The region's opacity: the floor grid and the regions' outlines show through it.
FILL_OPACITY = 0.45

#: Widths (m) of the picture's lines and of the faint line to the nearest admissible pose.
LINE_M = 0.03
FIX_LINE_M = 0.02


def node_key(target: ObjectRef) -> str:
    """The scene name of a pose's part of the picture, under :data:`LAYOUT_FRAME`."""
    return f"{target.kind}_{target.key}" if target.key else target.kind


class ExclusionNodes:
    """One browser's nodes of the picture, by scene name."""

    def __init__(self) -> None:
        self.nodes: dict[str, viser.SceneNodeHandle] = {}

    def draw(self, scene: viser.SceneApi, picture: tuple[Exclusion, ...]) -> None:
        """Show ``picture`` in ``scene``: every part of it in place of the last one."""
        drawn: set[str] = set()
        for exclusion in picture:
            base = f"{LAYOUT_FRAME}/{node_key(exclusion.target)}"
            if len(exclusion.fill_faces):
                drawn.add(self._mesh(scene, f"{base}/region", exclusion.fill_world, exclusion.fill_faces, exclusion.fill_rgb))
            drawn.add(self._lines(scene, f"{base}/why", exclusion.lines_world, exclusion.line_rgbs, LINE_M))
            if len(exclusion.fix_world):
                colours = np.tile(np.asarray(FIX_RGB, dtype=np.uint8), (len(exclusion.fix_world), 2, 1))
                drawn.add(self._lines(scene, f"{base}/fix", exclusion.fix_world, colours, FIX_LINE_M))
            drawn.add(self._label(scene, f"{base}/label", exclusion.label, exclusion.label_world))
        for name in [name for name in self.nodes if name not in drawn]:
            self.nodes.pop(name).remove()

    def _mesh(self, scene: viser.SceneApi, name: str, vertices: np.ndarray, faces: np.ndarray, rgb) -> str:
        handle = self.nodes.get(name)
        if isinstance(handle, viser.MeshHandle):
            handle.vertices = vertices.astype(np.float32)
            handle.faces = faces.astype(np.uint32)
            handle.color = rgb
        else:
            self.nodes[name] = scene.add_mesh_simple(
                name, vertices, faces, color=rgb, opacity=FILL_OPACITY, side="double"
            )
        return name

    def _lines(self, scene: viser.SceneApi, name: str, segments: np.ndarray, colours: np.ndarray, width_m: float) -> str:
        handle = self.nodes.get(name)
        if isinstance(handle, viser.LineSegmentsHandle):
            handle.points = segments.astype(np.float32)
            handle.colors = colours
        else:
            self.nodes[name] = scene.add_line_segments(name, segments, colours, thickness=width_m)
        return name

    def _label(self, scene: viser.SceneApi, name: str, text: str, p_world: tuple[float, float, float]) -> str:
        handle = self.nodes.get(name)
        if isinstance(handle, viser.LabelHandle):
            handle.text = text
            handle.position = p_world
        else:
            # Below the pose's floor point: the pose's own name and any error label sit at and
            # under its drone model, above.
            self.nodes[name] = scene.add_label(name, text, position=p_world, anchor="top-center")
        return name
