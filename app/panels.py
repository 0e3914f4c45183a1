"""The GUI: shared controls (every browser edits the same scenario) and each browser's own panel.

``make_shared_gui`` and ``make_client_gui`` build the folders and return their handles in a
dataclass; the callbacks they attach only hand the new value to ``Handlers`` (the app), which
records it. A callback fired by a value set from Python (``event.client_id is None``) is the
app echoing a new document into the controls, not an edit, and is ignored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import viser
import viser.uplot

from visplan_app.plan import MARGIN_KEYS, ObjectRef, Plan, baseline_names
from visplan_app.state import LAYER_DEFAULTS, half_fovs

#: What each layer means, shown beside its toggle.
LAYER_HELP = {
    "field": (
        "Vector field",
        "Arrows: the planner's planar velocity on a grid at the drone's height, coloured by yaw "
        "rate (red counter-clockwise, blue clockwise). Each arrow's yaw sits at the same place in "
        "its own FoV window (the yaws that keep every watched PoI in view) as the drone's does now. "
        "Grey dot: no yaw and height there sees every watched PoI.",
    ),
    "regions": (
        "Occlusion-free regions",
        "Coloured outline per PoI: where an obstacle does not hide it (outside lies its occluded "
        "region, the obstacles' shadows). Green fill: the intersection over the watched PoIs.",
    ),
    "virtual": (
        "Virtual obstacles",
        "With several PoIs: where no yaw and height keeps them all in view, although no real "
        "obstacle is there; the planner avoids these like walls. Purple: their bearings span more "
        "than the FoV (no yaw); orange: two PoIs' height bands never meet (no height); pink: "
        "each test passes alone but not together.",
    ),
    "trajectory": (
        "Planned trajectory",
        "Blue: the CVF run from start to goal, re-planned on every edit; pale blue: its shadow on "
        "the floor, to read it against the regions drawn there.",
    ),
    "baseline": (
        "Baseline overlay",
        "The baseline chosen under Compare, grey where it keeps every constraint, red where it "
        "breaks one (FoV, in front, line of sight, collision).",
    ),
}

PLANNER_SLIDERS = (
    # name, label, min, max, step
    ("gain", "Gain k", 0.1, 3.0, 0.05),
    ("mu", "Barrier mu", 0.01, 0.3, 0.005),
    ("chi", "Barrier chi", 0.0, 0.2, 0.005),
    ("delta", "Height delta [m]", 0.01, 0.5, 0.01),
    ("eps_z", "Height eps_z [m]", 0.001, 0.1, 0.001),
)

BOUND_SLIDERS = (
    # index, label, min, max, step; the yaw rate is shown in degrees per second.
    (0, "Max vx [m/s]", 0.05, 2.0, 0.05),
    (1, "Max vy [m/s]", 0.05, 2.0, 0.05),
    (2, "Max vz [m/s]", 0.05, 1.0, 0.05),
    (3, "Max yaw rate [deg/s]", 1.0, 180.0, 1.0),
)

NO_BASELINE = "none"


class Handlers(Protocol):
    """What the GUI asks of the app; each method records and returns at once."""

    def preset(self, name: str) -> None: ...
    def load_file(self, name: str, client: viser.ClientHandle) -> None: ...
    def save_file(self, name: str, client: viser.ClientHandle) -> None: ...
    def download(self, client: viser.ClientHandle) -> None: ...
    def add_obstacle(self) -> None: ...
    def add_poi(self) -> None: ...
    def delete(self, target: ObjectRef) -> None: ...
    def set_value(self, path: tuple, value) -> None: ...
    def set_half_fov(self, axis: str, value_rad: float) -> None: ...
    def set_baseline(self, planner: str | None) -> None: ...
    def set_time(self, client_id: int, t_s: float) -> None: ...
    def set_playing(self, client_id: int, playing: bool) -> None: ...
    def set_layer(self, client_id: int, name: str, on: bool) -> None: ...


@dataclass
class SharedGui:
    status: viser.GuiMarkdownHandle
    preset: viser.GuiDropdownHandle
    file_name: viser.GuiTextHandle
    saved: viser.GuiDropdownHandle
    object_choice: viser.GuiDropdownHandle
    half_fov_h: viser.GuiSliderHandle
    half_fov_v: viser.GuiSliderHandle
    bounds: tuple[viser.GuiSliderHandle, ...]
    planner: dict[str, viser.GuiSliderHandle]
    baseline: viser.GuiDropdownHandle


@dataclass
class ClientGui:
    time: viser.GuiSliderHandle
    play: viser.GuiButtonHandle
    pause: viser.GuiButtonHandle
    layers: dict[str, viser.GuiCheckboxHandle]
    camera: viser.GuiImageHandle
    inputs_chart: viser.GuiUplotHandle
    margins_chart: viser.GuiUplotHandle


def _object_options(doc: dict) -> list[str]:
    options = [f"obstacle: {o.get('id')}" for o in doc.get("obstacles", [])]
    options += [f"poi: {p.get('id')}" for p in doc.get("pois", [])]
    return options or ["(nothing to delete)"]


def _object_of_option(option: str) -> ObjectRef | None:
    kind, _, key = option.partition(": ")
    return ObjectRef(kind, key) if kind in ("obstacle", "poi") and key else None


def make_shared_gui(server: viser.ViserServer, handlers: Handlers, presets: list[str], doc: dict) -> SharedGui:
    """The controls every browser shares, filled from ``doc``."""
    gui = server.gui
    status = gui.add_markdown("Planning ...", order=0)

    def user(event) -> bool:
        return event.client_id is not None

    with gui.add_folder("Scenario", order=50, expand_by_default=False):
        preset = gui.add_dropdown("Preset", presets or ["(none)"], initial_value=(presets or ["(none)"])[0])
        load_preset = gui.add_button("Load preset")
        file_name = gui.add_text("File name", initial_value=str(doc.get("name", "scenario")))
        saved = gui.add_dropdown("Saved", ["(none)"])
        load_saved = gui.add_button("Load saved")
        save = gui.add_button("Save")
        download = gui.add_button("Download JSON")

    @load_preset.on_click
    def _(event) -> None:
        handlers.preset(preset.value)

    @load_saved.on_click
    def _(event) -> None:
        handlers.load_file(saved.value, event.client)

    @save.on_click
    def _(event) -> None:
        handlers.save_file(file_name.value, event.client)

    @download.on_click
    def _(event) -> None:
        handlers.download(event.client)

    with gui.add_folder("Objects", order=60, expand_by_default=False):
        add_obstacle = gui.add_button("Add obstacle")
        add_poi = gui.add_button("Add PoI")
        object_choice = gui.add_dropdown("Object", _object_options(doc))
        delete = gui.add_button("Delete object")

    @add_obstacle.on_click
    def _(event) -> None:
        handlers.add_obstacle()

    @add_poi.on_click
    def _(event) -> None:
        handlers.add_poi()

    @delete.on_click
    def _(event) -> None:
        target = _object_of_option(object_choice.value)
        if target is not None:
            handlers.delete(target)

    with gui.add_folder("Camera and bounds", order=70, expand_by_default=False):
        half_fov_h = gui.add_slider("Half FoV h [deg]", 5.0, 89.0, 0.5, 45.0)
        half_fov_v = gui.add_slider("Half FoV v [deg]", 5.0, 89.0, 0.5, 30.0)
        bounds = tuple(gui.add_slider(label, lo, hi, step, lo) for _, label, lo, hi, step in BOUND_SLIDERS)

    @half_fov_h.on_update
    def _(event) -> None:
        if user(event):
            handlers.set_half_fov("h", math.radians(half_fov_h.value))

    @half_fov_v.on_update
    def _(event) -> None:
        if user(event):
            handlers.set_half_fov("v", math.radians(half_fov_v.value))

    def bound_callback(index: int, slider: viser.GuiSliderHandle) -> None:
        def changed(event) -> None:
            if user(event):
                value = math.radians(slider.value) if index == 3 else float(slider.value)
                handlers.set_value(("input_bounds", index), value)

        slider.on_update(changed)

    for (index, *_), slider in zip(BOUND_SLIDERS, bounds):
        bound_callback(index, slider)

    planner = {}
    with gui.add_folder("Planner", order=80, expand_by_default=False):
        for name, label, lo, hi, step in PLANNER_SLIDERS:
            planner[name] = gui.add_slider(label, lo, hi, step, lo)

    def planner_callback(name: str, slider: viser.GuiSliderHandle) -> None:
        def changed(event) -> None:
            if user(event):
                handlers.set_value(("planner", name), float(slider.value))

        slider.on_update(changed)

    for name, slider in planner.items():
        planner_callback(name, slider)

    with gui.add_folder("Compare", order=90, expand_by_default=False):
        baseline = gui.add_dropdown("Baseline", (NO_BASELINE, *baseline_names()), initial_value=NO_BASELINE)

    @baseline.on_update
    def _(event) -> None:
        if user(event):
            handlers.set_baseline(None if baseline.value == NO_BASELINE else baseline.value)

    shared = SharedGui(status, preset, file_name, saved, object_choice, half_fov_h, half_fov_v, bounds, planner, baseline)
    sync_shared_gui(shared, doc, [])
    return shared


def _set_slider(slider: viser.GuiSliderHandle, value: float) -> None:
    if math.isfinite(value):
        slider.value = float(min(max(value, slider.min), slider.max))


def sync_shared_gui(shared: SharedGui, doc: dict, saved_files: list[str]) -> None:
    """Show a (new) document's values in the shared controls (values set from Python)."""
    try:
        h, v = half_fovs(doc.get("camera", {}))
        _set_slider(shared.half_fov_h, math.degrees(h))
        _set_slider(shared.half_fov_v, math.degrees(v))
        for (index, *_), slider in zip(BOUND_SLIDERS, shared.bounds):
            value = float(doc["input_bounds"][index])
            _set_slider(slider, math.degrees(value) if index == 3 else value)
        for name, slider in shared.planner.items():
            if name in doc.get("planner", {}):
                _set_slider(slider, float(doc["planner"][name]))
    except (KeyError, IndexError, TypeError, ValueError):
        pass
    options = _object_options(doc)
    if tuple(options) != tuple(shared.object_choice.options):
        shared.object_choice.options = options
    saved = saved_files or ["(none)"]
    if tuple(saved) != tuple(shared.saved.options):
        shared.saved.options = saved


def status_text(plan: Plan | None, error: str | None) -> str:
    """The status line: the plan's outcome, or why the last edit was not planned."""
    lines = []
    if error is not None:
        lines.append(f"**⚠ {error}**")
        if plan is not None:
            lines.append("Showing the last valid plan.")
    if plan is not None:
        outcome = (
            f"reaches the goal in {plan.time_to_goal_s:.1f} s" if plan.reached else "does not reach the goal"
        )
        worst = max((float(np.max(m)) for m in plan.margins.values() if len(m)), default=float("nan"))
        lines.append(f"CVF {outcome}; worst margin {worst:+.3f} m; planned in {plan.plan_ms:.0f} ms.")
        if plan.baseline is not None:
            run = plan.baseline
            broken = int(np.sum(run.violated))
            lines.append(
                f"Baseline {run.planner}: {'reaches' if run.reached else 'misses'} the goal, "
                f"{broken} of {len(run.violated)} steps break a constraint."
            )
    elif error is None:
        lines.append("Planning ...")
    return "\n\n".join(lines)


def _downsample(n: int, max_points: int) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(int))


def _with_cursor(t_s: np.ndarray, series: list[np.ndarray], t_now: float, low: float, high: float):
    """Data with a vertical cursor at ``t_now``: two extra samples where the cursor series
    jumps from ``low`` to ``high``; it runs along ``low`` (the chart's bottom) elsewhere."""
    k = int(np.searchsorted(t_s, t_now))
    t_out = np.concatenate([t_s[:k], [t_now, t_now], t_s[k:]])
    out = []
    for values in series:
        at = float(np.interp(t_now, t_s, values)) if len(t_s) else 0.0
        out.append(np.concatenate([values[:k], [at, at], values[k:]]))
    cursor = np.full(len(t_out), low)
    cursor[k + 1] = high
    return (t_out, *out, cursor)


INPUT_SERIES = ("vx", "vy", "vz", "yaw rate")
_INPUT_STROKES = ("#d62728", "#2ca02c", "#1f77b4", "#9467bd")
_MARGIN_STROKES = ("#d62728", "#ff7f0e", "#8c564b", "#1f77b4", "#7f7f7f")


def input_chart_data(plan: Plan, t_now: float, max_points: int = 400) -> tuple[np.ndarray, ...]:
    """Each input over its bound (|w_i| / wbar_i <= 1 keeps the bound), with +-1 and the cursor."""
    n = len(plan.input)
    if n == 0:
        return (np.array([0.0, 1.0]), *[np.zeros(2)] * 7)
    idx = _downsample(n, max_points)
    t_s = plan.t_s[:n][idx]
    bounds = np.asarray(plan.scenario.input_bounds, dtype=float)
    ratios = [plan.input[idx, i] / bounds[i] for i in range(4)]
    ones = np.ones(len(t_s))
    return _with_cursor(t_s, [*ratios, ones, -ones], t_now, -1.2, 1.2)


def margin_chart_range(plan: Plan) -> tuple[float, float]:
    values = np.concatenate([plan.margins[name] for name in MARGIN_KEYS if name in plan.margins] or [np.zeros(1)])
    values = values[np.isfinite(values)]
    low = float(np.min(values)) if len(values) else -1.0
    high = max(float(np.max(values)) if len(values) else 0.0, 0.0)
    pad = 0.05 * max(high - low, 1e-3)
    return low - pad, high + pad


def margin_chart_data(plan: Plan, t_now: float, max_points: int = 400) -> tuple[np.ndarray, ...]:
    """The constraint margins (m, positive = violated) over time, a zero line and the cursor."""
    idx = _downsample(len(plan.t_s), max_points)
    t_s = plan.t_s[idx]
    series = [np.asarray(plan.margins.get(name, np.zeros(len(plan.t_s))), dtype=float)[idx] for name in MARGIN_KEYS]
    series = [np.nan_to_num(s, nan=0.0, posinf=0.0, neginf=0.0) for s in series]
    low, high = margin_chart_range(plan)
    return _with_cursor(t_s, [*series, np.zeros(len(t_s))], t_now, low, high)


def _cursor_series() -> viser.uplot.Series:
    return viser.uplot.Series(label="now", stroke="#000000", width=1.5)


def make_client_gui(client: viser.ClientHandle, handlers: Handlers, camera_shape: tuple[int, int]) -> ClientGui:
    """One browser's own panel: timeline, camera view, charts, layer toggles."""
    gui = client.gui
    client_id = client.client_id
    with gui.add_folder("Timeline", order=10):
        time_slider = gui.add_slider("Time [s]", 0.0, 1.0, 0.02, 0.0)
        play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
        pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
    with gui.add_folder("Camera view", order=20):
        camera = gui.add_image(np.zeros((*camera_shape, 3), dtype=np.uint8), label="Onboard camera", format="jpeg")
    with gui.add_folder("Charts", order=30, expand_by_default=False):
        empty = (np.array([0.0, 1.0]),) + tuple(np.zeros(2) for _ in range(7))
        inputs_chart = gui.add_uplot(
            empty,
            (
                viser.uplot.Series(label="t [s]"),
                *[viser.uplot.Series(label=name, stroke=stroke, width=1.5) for name, stroke in zip(INPUT_SERIES, _INPUT_STROKES)],
                viser.uplot.Series(label="bound", stroke="#999999", dash=(4.0, 4.0), width=1.0),
                viser.uplot.Series(label="-bound", stroke="#999999", dash=(4.0, 4.0), width=1.0),
                _cursor_series(),
            ),
            title="Inputs / bounds",
            scales={"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(range=(-1.2, 1.2))},
            aspect=1.6,
        )
        empty = (np.array([0.0, 1.0]),) + tuple(np.zeros(2) for _ in range(len(MARGIN_KEYS) + 2))
        margins_chart = gui.add_uplot(
            empty,
            (
                viser.uplot.Series(label="t [s]"),
                *[viser.uplot.Series(label=name, stroke=stroke, width=1.5) for name, stroke in zip(MARGIN_KEYS, _MARGIN_STROKES)],
                viser.uplot.Series(label="violated above", stroke="#999999", dash=(4.0, 4.0), width=1.0),
                _cursor_series(),
            ),
            title="Constraint margins [m] (> 0 violated)",
            scales={"x": viser.uplot.Scale(time=False, auto=True)},
            aspect=1.6,
        )
    layers = {}
    with gui.add_folder("Layers", order=40):
        for name, (label, text) in LAYER_HELP.items():
            layers[name] = gui.add_checkbox(label, LAYER_DEFAULTS[name], hint=text)
            gui.add_markdown(f"<small>{text}</small>")

    @time_slider.on_update
    def _(event) -> None:
        if event.client_id is not None:
            handlers.set_time(client_id, float(time_slider.value))

    @play.on_click
    def _(event) -> None:
        handlers.set_playing(client_id, True)

    @pause.on_click
    def _(event) -> None:
        handlers.set_playing(client_id, False)

    def layer_callback(name: str, checkbox: viser.GuiCheckboxHandle) -> None:
        def changed(event) -> None:
            if event.client_id is not None:
                handlers.set_layer(client_id, name, bool(checkbox.value))

        checkbox.on_update(changed)

    for name, checkbox in layers.items():
        layer_callback(name, checkbox)
    return ClientGui(time_slider, play, pause, layers, camera, inputs_chart, margins_chart)
