"""The playground's server: one shared scene, one panel per browser, one re-planning worker.

``serve`` is the entry of ``visplan serve``; ``Playground`` is the running app (tests and the
benchmark start one with ``start_playground`` and stop it when done).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser

from visplan.render import Renderer
from visplan.scenario import Scenario, ScenarioError, bundled_scenarios, load_bundled_scenario, load_scenario, scenario_to_dict
from visplan_app import meshes
from visplan_app.layers import ClientScene, SharedScene
from visplan_app.panels import (
    ClientGui,
    SharedGui,
    input_chart_data,
    make_client_gui,
    make_shared_gui,
    margin_chart_data,
    status_text,
    sync_shared_gui,
)
from visplan_app.plan import InvalidEdit, ObjectRef, Plan, compute_plan, parse_document, vector_field
from visplan_app.state import (
    AddObstacle,
    AddPoi,
    ClientView,
    DeleteObject,
    MoveObject,
    PlaygroundState,
    ReplaceDocument,
    SetBaseline,
    SetHalfFov,
    SetValue,
    WorkdirError,
    saved_scenarios,
    scenario_file,
    write_json_atomic,
)
from visplan_app.worker import Update, Worker

DEFAULT_PRESET = "default"


def initial_document(scenario: str | os.PathLike | Scenario | None, workdir: Path) -> tuple[dict, str]:
    """The document to start with and where it came from.

    ``scenario``: a loaded scenario, or a path that must load (``ScenarioError`` otherwise, for
    the command line to report); without one, the autosave of ``workdir`` if it still loads,
    else the bundled default.
    """
    if isinstance(scenario, Scenario):
        return scenario_to_dict(scenario), f"scenario {scenario.name}"
    if scenario is not None:
        return scenario_to_dict(load_scenario(scenario)), str(scenario)
    autosave = workdir / "autosave.json"
    if autosave.is_file():
        try:
            doc = json.loads(autosave.read_text(encoding="utf-8"))
            parse_document(doc)
            return doc, str(autosave)
        except (OSError, ValueError, InvalidEdit) as error:
            print(f"visplan serve: ignoring {autosave}: {error}", file=sys.stderr)
    return scenario_to_dict(load_bundled_scenario(DEFAULT_PRESET)), f"bundled {DEFAULT_PRESET}"


@dataclass
class ClientPanel:
    """One browser's GUI and scene nodes, and what was last drawn for it."""

    client: viser.ClientHandle
    gui: ClientGui
    scene: ClientScene
    drawn_plan: int | None = None
    drawn_t_s: float | None = None


class Playground:
    """The running app. Callbacks only record edits; the worker plans and calls :meth:`publish`."""

    def __init__(self, doc: dict, workdir: Path, host: str = "127.0.0.1", port: int = 8080, compute=compute_plan):
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "scenarios").mkdir(exist_ok=True)
        self.state = PlaygroundState(doc, workdir)
        self.server = viser.ViserServer(host=host, port=port, label="visplan playground", verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        self._framed_workspace: dict | None = None
        self._frame_camera(doc)
        self.presets = list(bundled_scenarios())
        self.scene = SharedScene(self.server, self._moved)
        self.scene.draw_frames()
        self.shared_gui: SharedGui = make_shared_gui(self.server, self, self.presets, doc)
        self.panels: dict[int, ClientPanel] = {}
        self._renderer: tuple[int, Renderer] | None = None
        self._shown_error: tuple | None = None
        self.worker = Worker(self.state, self, compute)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self.worker.start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    def stop(self) -> None:
        self.worker.stop()
        self.server.stop()

    def _frame_camera(self, doc: dict, clients=()) -> None:
        """Look at the whole workspace from above one corner: new browsers, and ``clients``."""
        ws = doc.get("workspace", {})
        try:
            lo, hi = np.asarray(ws["min"], dtype=float), np.asarray(ws["max"], dtype=float)
        except (KeyError, TypeError, ValueError):
            return
        centre = 0.5 * (lo + hi)
        span = float(np.max(hi - lo))
        position = tuple(float(v) for v in centre + np.array([-0.35, -0.95, 0.9]) * span)
        look_at = (float(centre[0]), float(centre[1]), float(lo[2]))
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = look_at
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        for client in clients:
            client.camera.position = position
            client.camera.look_at = look_at
        self._framed_workspace = ws

    # ---------------------------------------------------------------- browsers
    def _connect(self, client: viser.ClientHandle) -> None:
        doc = self.state.document()
        resolution = doc.get("camera", {}).get("resolution", [324, 324])
        gui = make_client_gui(client, self, (int(resolution[1]), int(resolution[0])))
        panel = ClientPanel(client, gui, ClientScene(client))
        with self.state.lock:
            self.panels[client.client_id] = panel
        self.state.connect(client.client_id)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        self.state.disconnect(client.client_id)
        with self.state.lock:
            self.panels.pop(client.client_id, None)

    # ------------------------------------------------------- handlers (record)
    def _moved(self, target: ObjectRef, event: viser.TransformControlsEvent) -> None:
        position = tuple(float(v) for v in event.target.position)
        yaw = meshes.yaw_of_quat(event.target.wxyz)
        self.state.record(MoveObject(target, position, yaw, event.phase == "end"))

    def preset(self, name: str) -> None:
        try:
            doc = scenario_to_dict(load_bundled_scenario(name))
        except ScenarioError as error:
            self._notify_all("Preset", str(error))
            return
        self.state.record(ReplaceDocument(doc, f"preset {name}"))

    def load_file(self, name: str, client: viser.ClientHandle) -> None:
        try:
            path = scenario_file(self.workdir, name)
            doc = scenario_to_dict(load_scenario(path))
        except (WorkdirError, ScenarioError) as error:
            self._notify(client, "Load failed", str(error))
            return
        self.state.record(ReplaceDocument(doc, str(path)))

    def save_file(self, name: str, client: viser.ClientHandle) -> None:
        doc = self.state.document()
        try:
            path = scenario_file(self.workdir, name)
            parse_document(doc)
            write_json_atomic(path, doc)
        except (WorkdirError, OSError) as error:
            self._notify(client, "Save failed", str(error))
            return
        except InvalidEdit as error:
            self._notify(client, "Save failed", f"the scenario is not valid: {error.message}")
            return
        self.shared_gui.saved.options = saved_scenarios(self.workdir)
        self._notify(client, "Saved", f"scenarios/{path.name}", color="green")

    def download(self, client: viser.ClientHandle) -> None:
        doc = self.state.document()
        name = "".join(c if c.isalnum() or c in "-_" else "_" for c in str(doc.get("name", "scenario"))) or "scenario"
        client.send_file_download(f"{name}.json", json.dumps(doc, indent=2).encode("utf-8"), save_immediately=True)

    def add_obstacle(self) -> None:
        self.state.record(AddObstacle())

    def add_poi(self) -> None:
        self.state.record(AddPoi())

    def delete(self, target: ObjectRef) -> None:
        self.state.record(DeleteObject(target))

    def set_value(self, path: tuple, value) -> None:
        self.state.record(SetValue(path, value))

    def set_half_fov(self, axis: str, value_rad: float) -> None:
        self.state.record(SetHalfFov(axis, value_rad))

    def set_baseline(self, planner: str | None) -> None:
        self.state.record(SetBaseline(planner))

    def set_time(self, client_id: int, t_s: float) -> None:
        self.state.update_view(client_id, t_s=t_s, playing=False)

    def set_playing(self, client_id: int, playing: bool) -> None:
        with self.state.lock:
            view = self.state.clients.get(client_id)
            plan = self.state.published.plan
            restart = view is not None and plan is not None and view.t_s >= plan.duration_s - 1e-9
        if restart and playing:
            self.state.update_view(client_id, t_s=0.0, playing=True)
        else:
            self.state.update_view(client_id, playing=playing)

    def set_layer(self, client_id: int, name: str, on: bool) -> None:
        self.state.update_view(client_id, layers={name: on})

    def _notify(self, client: viser.ClientHandle | None, title: str, body: str, color: str = "red") -> None:
        if client is not None:
            client.add_notification(title, body, auto_close_seconds=8.0, color=color)

    def _notify_all(self, title: str, body: str) -> None:
        for client in self.server.get_clients().values():
            self._notify(client, title, body)

    # ------------------------------------------------------ publish (worker)
    def publish(self, update: Update) -> None:
        """Draw one update: shared layers together in ``server.atomic()``, then each browser."""
        with self.server.atomic():
            if update.rebuild:
                if update.doc.get("workspace") != self._framed_workspace:
                    self._frame_camera(update.doc, self.server.get_clients().values())
                self.scene.rebuild_objects(update.doc, update.frames)
                sync_shared_gui(self.shared_gui, update.doc, saved_scenarios(self.workdir))
                self._shown_error = None
            if update.new_plan and update.plan is not None:
                self.scene.draw_plan(update.plan)
            plan = update.plan
            shown = (
                update.error,
                update.error_target,
                plan.version if plan else None,
                plan.baseline.planner if plan and plan.baseline else None,
            )
            if shown != self._shown_error:
                self.scene.show_error(update.error_target, update.error)
                self.shared_gui.status.content = status_text(update.plan, update.error)
                self._shown_error = shown
            if update.plan is not None:
                with self.state.lock:
                    panels = {cid: self.panels.get(cid) for cid in update.views}
                for client_id, view in update.views.items():
                    panel = panels.get(client_id)
                    if panel is None:
                        continue
                    try:
                        self._refresh_client(panel, update.plan, view, update.new_plan)
                    except Exception:  # noqa: BLE001 - one browser (e.g. one leaving) must not stall the rest
                        traceback.print_exc(file=sys.stderr)

    def _camera_image(self, plan: Plan, y: np.ndarray) -> np.ndarray:
        if self._renderer is None or self._renderer[0] != plan.version:
            self._renderer = (plan.version, Renderer(plan.scenario))
        grey = self._renderer[1].render(y)
        return np.repeat(grey[:, :, None], 3, axis=2)

    def _refresh_client(self, panel: ClientPanel, plan: Plan, view: ClientView, new_plan: bool) -> None:
        t_s = min(max(view.t_s, 0.0), plan.duration_s)
        k = plan.step_at(t_s)
        y = plan.state[k]
        replanned = new_plan or panel.drawn_plan != plan.version
        moved = panel.drawn_t_s != t_s
        with panel.client.atomic():
            panel.scene.set_layers(view.layers)
            panel.scene.show_segment(plan.segment_at(k), len(plan.planners))
            gui = panel.gui
            if replanned:
                gui.time.max = max(plan.duration_s, plan.scenario.planner.dt)
                gui.time.step = plan.scenario.planner.dt
            gui.time.value = float(t_s)
            if replanned or moved:
                image = self._camera_image(plan, y)
                gui.camera.image = image
                panel.scene.draw_drone(plan, y, image)
                panel.scene.draw_field(vector_field(plan, y, plan.segment_at(k)))
                gui.inputs_chart.data = input_chart_data(plan, t_s)
                gui.margins_chart.data = margin_chart_data(plan, t_s)
        panel.drawn_plan = plan.version
        panel.drawn_t_s = t_s


def start_playground(
    scenario: str | os.PathLike | Scenario | None, host: str, port: int, workdir: Path, compute=compute_plan
) -> Playground:
    """Start the playground without blocking (tests, the benchmark); ``stop()`` it when done."""
    doc, _ = initial_document(scenario, workdir)
    return Playground(doc, workdir, host=host, port=port, compute=compute)


def serve(scenario: str | os.PathLike | Scenario | None, host: str, port: int, workdir: Path) -> None:
    """``visplan serve``: run the playground until interrupted (see :func:`initial_document`).

    Raises ``ScenarioError`` when a ``scenario`` path does not load.
    """
    workdir = Path(workdir).expanduser()
    doc, source = initial_document(scenario, workdir)
    app = Playground(doc, workdir, host=host, port=port)
    print(f"visplan playground on http://{host}:{app.port} ({source}; workdir {workdir})", flush=True)
    stopped = threading.Event()
    try:
        while not stopped.wait(3600.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()


def wait_for(predicate, timeout_s: float = 30.0, poll_s: float = 0.02) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passes (tests and the benchmark)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())
