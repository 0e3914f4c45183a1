"""The floor picture of why a pose is excluded (:func:`visplan_app.layout.exclusion_picture`) as
scene nodes under ``/layers/layout/``, built once per room document for every browser of the room.

Each browser's feed (``BrowserScene.show_layer``) sends a node it has only the properties that
changed (a drag redraws the picture at each document: the page neither loses a node for a frame
nor builds it again) and removes only the nodes of what is gone.
"""

from __future__ import annotations

from . import viser_adapter as adapter
from .layout import FIX_RGB, Exclusion
from .plan import ObjectRef

#: The layer the picture is drawn in (``visplan_app.layers.LAYERS``): hiding it hides the picture.
LAYOUT_LAYER = "layout"

#: The region's opacity: the floor grid and the regions' outlines show through it.
FILL_OPACITY = 0.45

#: Widths (m) of the picture's lines and of the faint line to the nearest admissible pose.
LINE_M = 0.03
FIX_LINE_M = 0.02


def node_key(target: ObjectRef) -> str:
    """The scene name of a pose's part of the picture, under ``/layers/layout/``."""
    return f"{target.kind}_{target.key}" if target.key else target.kind


def exclusion_nodes(picture: tuple[Exclusion, ...]) -> list[adapter.Node]:
    """The picture's nodes: per pose a frame holding the region that excludes it, the lines that
    explain it, the line to the nearest admissible pose and the label."""
    nodes = []
    for exclusion in picture:
        base = f"/layers/{LAYOUT_LAYER}/{node_key(exclusion.target)}"
        nodes.append(adapter.frame(base))
        if len(exclusion.fill_faces):
            nodes.append(adapter.mesh(f"{base}/region", exclusion.fill_world, exclusion.fill_faces, exclusion.fill_rgb, FILL_OPACITY))
        nodes.append(adapter.line_segments(f"{base}/why", exclusion.lines_world, exclusion.line_rgbs, LINE_M))
        if len(exclusion.fix_world):
            nodes.append(adapter.line_segments(f"{base}/fix", exclusion.fix_world, FIX_RGB, FIX_LINE_M))
        # Below the pose's floor point: the pose's own name and any error label sit at and under
        # its drone model, above.
        nodes.append(adapter.label(f"{base}/label", exclusion.label, exclusion.label_world))
    return nodes
