"""The view thread's drawing: each browser's own view at its timeline's time (its drone and
camera picture, the browser-scope layers, the charts), from the last plan of its room."""

from __future__ import annotations

import time
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from visplan.render import Renderer

from .layers import LAYERS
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
        drawn = {
            layer.name: (layer, plan.drawing.get((layer.name, k), partial(layer.compute, plan, k)))
            for layer in LAYERS
            if detailed and layer.scope == "browser" and layer.compute is not None and view.layers.get(layer.name, True)
        }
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
                if detailed:
                    gui.time.value = float(t_s)
                    gui.inputs_chart.data = input_chart_data(plan, t_s)
                    gui.margins_chart.data = margin_chart_data(plan, t_s)
                # Sent only when it shows another step: the page swaps a GUI image's address as it
                # applies it, and one applied right after another can cut the first one's load short.
                if panel.drawn_image is None or panel.drawn_image[0] is not plan or panel.drawn_image[1] != k:
                    gui.camera.image = image
                    panel.drawn_image = (plan, k)
                if "teaching" in drawn:
                    gui.why.content = drawn["teaching"][1].why
            if detailed:
                with panel.client.atomic():
                    scene.set_layers(view.layers)
                    scene.show_segment(plan.segment_at(k))
                    scene.draw_drone(plan, y, image)
                    for layer, data in drawn.values():
                        layer.draw(scene, data)
                panel.detail_drawn_s = now_s
            panel.view_plan = plan
            panel.drawn_t_s = t_s
