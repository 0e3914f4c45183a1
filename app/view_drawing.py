"""The view thread's drawing: each browser's own view at its timeline's time (its drone and
camera picture, the browser-scope layers, the charts), from the last plan of its room."""

from __future__ import annotations

import time
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from visplan.render import Renderer

from . import viser_adapter as adapter
from .layers import BROWSER_LAYERS, browser_nodes
from .panels import input_chart_data, margin_chart_data, margin_chart_scales
from .rooms import Room
from .views import ClientView

if TYPE_CHECKING:
    from .server import Playground


#: While a timeline plays, the 3-D scene (the drone, the field, the teaching layer, the frustum's
#: image), the time slider and the charts are redrawn this often (s); the camera view at every tick.
PLAYBACK_DETAIL_S = 0.5


class ViewDrawer:
    """Draws one browser's view for the view thread (:class:`visplan_app.views.Views`)."""

    def __init__(self, app: Playground):
        self.app = app
        self.renderers: dict[str, tuple[object, Renderer]] = {}

    # ------------------------------------------------------------ the view thread
    def duration_of(self, client_id: int) -> float:
        panel = self.app.panels.get(client_id)
        if panel is None or panel.room is None:
            return 0.0
        plan = panel.room.state.published.plan
        return plan.duration_s if plan is not None else 0.0

    def camera_image(self, room: Room, plan, y: np.ndarray) -> np.ndarray:
        cached = self.renderers.get(room.name)
        if cached is None or cached[0] is not plan.scenario:
            cached = (plan.scenario, Renderer(plan.scenario))
            self.renderers[room.name] = cached
        grey = cached[1].render(y)
        return np.repeat(grey[:, :, None], 3, axis=2)

    def draw(self, client_id: int, view: ClientView) -> None:
        """One browser's own view at its time, from the last plan of its room."""
        panel = self.app.panels.get(client_id)
        if panel is None or panel.room is None:
            return
        room = panel.room
        plan = room.state.published.plan
        if plan is None:
            return
        t_s = min(max(view.t_s, 0.0), plan.duration_s)
        k = plan.step_at(t_s)
        y = plan.state[k]
        image = plan.drawing.get(("camera", k), partial(self.camera_image, room, plan, y))
        now_s = time.monotonic()
        replanned = panel.view_plan is not plan
        # While playing, a software-rendered page cannot draw the 3-D scene ten times a second and
        # still answer clicks: each change to it costs the page a quarter of a second of frames
        # (viser draws on for that long after every change). The scene, the charts and the slider
        # follow at PLAYBACK_DETAIL_S, the camera view, a GUI image, at every tick.
        detailed = not view.playing or replanned or now_s - panel.detail_drawn_s >= PLAYBACK_DETAIL_S
        drawn = [(layer, browser_nodes(plan, k, layer)) for layer in BROWSER_LAYERS if detailed and view.layers.get(layer.name, True)]
        new_image = panel.drawn_image is None or panel.drawn_image[0] is not plan or panel.drawn_image[1] != k
        # Encoded once per plan and step, for every browser there (the GUI image and the
        # frustum encode alike: viser's defaults).
        encoded = plan.drawing.get(("encoded camera", k), partial(adapter.encode_image, image, panel.gui.camera))
        charts = (
            plan.drawing.get(("charts", t_s), lambda: (input_chart_data(plan, t_s), margin_chart_data(plan, t_s)))
            if detailed else None
        )
        with panel.lock:
            if panel.room is not room:
                return
            scene, gui = panel.scene, panel.gui
            # The panel's updates go out as a batch of their own, ahead of the scene's: the page
            # applies a batch of GUI updates alone as it arrives, but one that touches the 3-D
            # scene at its next frame, which a software-rendered page draws a few times a second.
            with panel.client.atomic():
                if replanned:
                    gui.time.max = max(plan.duration_s, plan.scenario.planner.dt)
                    gui.time.step = plan.scenario.planner.dt
                    gui.margins_chart.scales = margin_chart_scales(plan)
                if charts is not None:
                    gui.time.value = float(t_s)
                    # The same data as last time is not looked at again (viser compares it array
                    # by array before it decides not to send it).
                    if panel.drawn_charts is not charts:
                        gui.inputs_chart.data, gui.margins_chart.data = charts
                        panel.drawn_charts = charts
                # Sent only when it shows another step: the page swaps a GUI image's address as it
                # applies it, and one applied right after another can cut the first one's load short.
                if new_image:
                    adapter.set_encoded_image(gui.camera, image, encoded, "_data")
                    panel.drawn_image = (plan, k)
                for layer, (data, _) in drawn:
                    if layer.panel is not None:
                        layer.panel(gui, data)
            if detailed:
                with panel.client.atomic():
                    scene.set_layers(view.layers)
                    scene.show_segment(plan.segment_at(k))
                    scene.draw_drone(plan, y, image, encoded)
                    for layer, (_, nodes) in drawn:
                        scene.show_layer(layer.name, nodes)
                panel.detail_drawn_s = now_s
            panel.view_plan = plan
            panel.drawn_t_s = t_s
