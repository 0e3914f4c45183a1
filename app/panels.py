"""The GUI of one browser: its room, its timeline and views, and the controls of its room's scenario.

Every browser has its own copy of every control (``client.gui``): browsers in different rooms
edit different scenarios. ``make_client_gui`` builds the folders and returns their handles in
a dataclass; the callbacks it attaches only hand the new value to ``Handlers`` (the app), which
records it for the browser's room. A callback fired by a value set from Python
(``event.client_id is None``) is the app echoing a document into the controls, not an edit,
and is ignored. A follower's edit controls are disabled (:func:`set_read_only`).
"""

from __future__ import annotations

import math
import threading
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from typing import Protocol

import numpy as np
import viser
import viser.uplot

from visplan.metrics import VIOLATION_TOL, step_margins, worst_margins

from .layers import LAYER_DEFAULTS, LAYERS, legend_image
from .plan import MARGIN_KEYS, ObjectRef, Plan, baseline_names
from .state import half_fovs

#: Title and help of each layer's toggle, by name (from :data:`visplan_app.layers.LAYERS`).
LAYER_HELP = {layer.name: (layer.title, layer.help) for layer in LAYERS}


#: Width of the column of controls docked at the right of the 3-D view (px).
PANEL_WIDTH_PX = 360

#: Marks the status markdown, so that the style below finds its box.
STATUS_MARK = '<span class="visplan-status"></span>'

#: Keeps the status at the top of the panel while the folders below it scroll.
STICKY_STATUS_CSS = (
    "<style>.mantine-ScrollArea-content div:has(span.visplan-status) {overflow: visible !important;} "
    "div:has(> p > span.visplan-status) {position: sticky; top: 0; z-index: 5; "
    "background: var(--mantine-color-body, #fff); border-bottom: 1px solid #ddd;}</style>"
)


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

#: The half field of view sliders' range (deg).
FOV_RANGE_DEG = (5.0, 89.0)

NO_BASELINE = "none"


def edit_range(path: tuple) -> tuple[float, float] | None:
    """The range, in the document's units (m, m/s, rad/s), of the slider that edits the field at
    ``path``; ``None`` when no slider edits it."""
    if len(path) != 2:
        return None
    group, key = path
    if group == "planner":
        return next(((lo, hi) for name, _, lo, hi, _ in PLANNER_SLIDERS if name == key), None)
    if group == "input_bounds":
        for index, _, lo, hi, _ in BOUND_SLIDERS:
            if index == key:
                return (math.radians(lo), math.radians(hi)) if index == 3 else (lo, hi)
    return None


def clamped(value, lo: float, hi: float) -> float | None:
    """``value`` held to ``[lo, hi]``; ``None`` when it is not a finite number."""
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    if not math.isfinite(number):
        return None
    return min(max(number, lo), hi)


class Handlers(Protocol):
    """What the GUI asks of the app; each method records (or switches) and returns at once."""

    def preset(self, client: viser.ClientHandle, name: str) -> None: ...
    def load_file(self, client: viser.ClientHandle, name: str) -> None: ...
    def save_file(self, client: viser.ClientHandle, name: str) -> None: ...
    def download(self, client: viser.ClientHandle) -> None: ...
    def add_obstacle(self, client: viser.ClientHandle) -> None: ...
    def add_poi(self, client: viser.ClientHandle) -> None: ...
    def delete(self, client: viser.ClientHandle, option: str) -> None: ...
    def select(self, client: viser.ClientHandle, option: str) -> None: ...
    def place(self, client: viser.ClientHandle, option: str, pose: tuple[float, float, float, float]) -> None: ...
    def set_value(self, client: viser.ClientHandle, path: tuple, value) -> None: ...
    def set_half_fov(self, client: viser.ClientHandle, axis: str, value_rad: float) -> None: ...
    def set_baseline(self, client: viser.ClientHandle, planner: str | None) -> None: ...
    def undo(self, client: viser.ClientHandle) -> None: ...
    def redo(self, client: viser.ClientHandle) -> None: ...
    def join(self, client: viser.ClientHandle, name: str) -> None: ...
    def follow(self, client: viser.ClientHandle, name: str) -> None: ...
    def fork(self, client: viser.ClientHandle) -> None: ...
    def unfollow(self, client: viser.ClientHandle) -> None: ...
    def set_time(self, client: viser.ClientHandle, t_s: float) -> None: ...
    def set_playing(self, client: viser.ClientHandle, playing: bool) -> None: ...
    def set_layer(self, client: viser.ClientHandle, name: str, on: bool) -> None: ...
    def reset_view(self, client: viser.ClientHandle) -> None: ...
    def enter_home(self, client: viser.ClientHandle) -> None: ...
    def fix_pose(self, client: viser.ClientHandle) -> None: ...


@dataclass
class ClientGui:
    """Every control of one browser. ``editing`` lists those a follower may not use."""

    status: viser.GuiMarkdownHandle
    layout: viser.GuiMarkdownHandle
    fix_pose: viser.GuiButtonHandle
    room_status: viser.GuiMarkdownHandle
    room_name: viser.GuiTextHandle
    try_again: viser.GuiButtonHandle
    fork: viser.GuiButtonHandle
    unfollow: viser.GuiButtonHandle
    time: viser.GuiSliderHandle
    play: viser.GuiButtonHandle
    pause: viser.GuiButtonHandle
    why: viser.GuiMarkdownHandle
    layers: dict[str, viser.GuiCheckboxHandle]
    camera: viser.GuiImageHandle
    inputs_chart: viser.GuiUplotHandle
    margins_chart: viser.GuiUplotHandle
    preset: viser.GuiDropdownHandle
    file_name: viser.GuiTextHandle
    saved: viser.GuiDropdownHandle
    object_choice: viser.GuiDropdownHandle
    pose: tuple[viser.GuiNumberHandle, ...]
    half_fov_h: viser.GuiSliderHandle
    half_fov_v: viser.GuiSliderHandle
    bounds: tuple[viser.GuiSliderHandle, ...]
    planner: dict[str, viser.GuiSliderHandle]
    baseline: viser.GuiDropdownHandle
    editing: tuple = ()
    edits: EditQueue = field(default_factory=lambda: EditQueue())
    """The queue this browser's control changes are acted on from (closed when it leaves)."""
    # The document's value each scenario slider was last set to (by label).
    synced: dict[str, float] = field(default_factory=dict)


def _user(event) -> bool:
    return event.client_id is not None


#: The longest a browser's first changes wait for it to enter its room (s): longer than the
#: server waits for the page's address (``visplan_app.server.QUERY_TIMEOUT_S``).
OPEN_TIMEOUT_S = 40.0


class EditQueue:
    """One browser's changes of its controls, acted on one at a time in the order its messages
    came, with the values they carried.

    viser awaits a coroutine callback on its event loop, in message order, right after it has set
    the control to the message's value; it runs a plain one on its thread pool, later and in no
    set order, where a control read then may hold a value a redraw has put back (a Load preset
    press undid a gain edit sent after it; a Delete press deleted the object a later drag had
    chosen). So a callback here reads the controls at once, on the event loop, and queues the
    call it makes of them (``read() -> call``) on a thread of this browser's own: a file or a
    room loaded there holds up no other browser."""

    def __init__(self) -> None:
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="visplan-edits")
        self._open = threading.Event()

    def open(self) -> None:
        """Act on the changes: the browser is in its room (or has been told it is in none). A
        page shows its controls while the server still waits for its address, and a change made
        then waits for the room it was made in, instead of finding none and being lost."""
        self._open.set()

    def submit(self, call: Callable[[], None]) -> None:
        def when_open() -> None:
            self._open.wait(OPEN_TIMEOUT_S)
            call()

        try:
            self._thread.submit(when_open).add_done_callback(_report_failure)
        except RuntimeError:  # closed: the browser has gone
            return

    def callback(self, read: Callable[[], Callable[[], None]]):
        """An update callback that reads the controls (``read``) when the page changed one (not
        the app) and queues the call it returns."""

        async def changed(event) -> None:
            if not _user(event):
                return
            try:
                call = read()
            except Exception:  # a bug of the panel's, not of the message: viser's loop goes on
                traceback.print_exc()
                return
            self.submit(call)

        return changed

    def close(self, wait: bool = False) -> None:
        """Take no more changes; those queued are still acted on (``wait``: before returning)."""
        self._open.set()
        self._thread.shutdown(wait=wait)


def _report_failure(done: Future) -> None:
    error = done.exception() if not done.cancelled() else None
    if error is not None:
        traceback.print_exception(error)


def _on_edit(handle, order: EditQueue, read: Callable[[], Callable[[], None]]) -> None:
    """When the page changes ``handle`` (not when the app sets it), make the call ``read``
    returns from the controls' values then, in order with the browser's other changes."""
    handle.on_update(order.callback(read))


def _on_press(button: viser.GuiButtonHandle, order: EditQueue, read: Callable[[], Callable[[], None]]) -> None:
    """When the page presses ``button``, make the call ``read`` returns, as :func:`_on_edit` does."""
    button.on_click(order.callback(read))


def _room_folder(client: viser.ClientHandle, handlers: Handlers, order: EditQueue):
    gui = client.gui
    with gui.add_folder("Room", order=5):
        room_status = gui.add_markdown("")
        try_again = gui.add_button("Try again", visible=False, hint="Enter your room, once the server has a room free.")
        room_name = gui.add_text("Room name", initial_value="")
        join = gui.add_button("Join room", hint="Edit the scenario of the room named above (made if new).")
        follow = gui.add_button("Follow room", hint="Watch the room named above read-only, as it is edited.")
        fork = gui.add_button("Fork into my room", visible=False, hint="Copy the followed scenario into your own room and edit it there.")
        unfollow = gui.add_button("Stop following", visible=False)
        undo = gui.add_button("Undo", icon=viser.Icon.ARROW_BACK_UP, hint="Ctrl+Z")
        redo = gui.add_button("Redo", icon=viser.Icon.ARROW_FORWARD_UP, hint="Ctrl+Shift+Z")
    undo_key = gui.add_command("Undo", hotkey="Z", modifier="cmd/ctrl")
    redo_key = gui.add_command("Redo", hotkey="Z", modifier="cmd/ctrl+shift")

    _on_press(try_again, order, lambda: partial(handlers.enter_home, client))

    _on_press(join, order, lambda: partial(handlers.join, client, room_name.value))

    _on_press(follow, order, lambda: partial(handlers.follow, client, room_name.value))

    _on_press(fork, order, lambda: partial(handlers.fork, client))

    _on_press(unfollow, order, lambda: partial(handlers.unfollow, client))

    _on_press(undo, order, lambda: partial(handlers.undo, client))
    _on_press(redo, order, lambda: partial(handlers.redo, client))
    undo_key.on_trigger(lambda event: order.submit(partial(handlers.undo, client)))
    redo_key.on_trigger(lambda event: order.submit(partial(handlers.redo, client)))
    return room_status, try_again, room_name, fork, unfollow, (undo, redo)


def _scenario_folders(client: viser.ClientHandle, handlers: Handlers, presets: list[str], order: EditQueue):
    gui = client.gui
    with gui.add_folder("Scenario", order=50, expand_by_default=False):
        preset = gui.add_dropdown("Preset", presets or ["(none)"], initial_value=(presets or ["(none)"])[0])
        load_preset = gui.add_button("Load preset")
        file_name = gui.add_text("File name", initial_value="scenario")
        saved = gui.add_dropdown("Saved", ["(none)"])
        load_saved = gui.add_button("Load saved")
        save = gui.add_button("Save")
        download = gui.add_button("Download JSON")

    _on_press(load_preset, order, lambda: partial(handlers.preset, client, preset.value))

    _on_press(load_saved, order, lambda: partial(handlers.load_file, client, saved.value))

    _on_press(save, order, lambda: partial(handlers.save_file, client, file_name.value))

    _on_press(download, order, lambda: partial(handlers.download, client))

    with gui.add_folder("Objects", order=60, expand_by_default=False):
        add_obstacle = gui.add_button("Add obstacle")
        add_poi = gui.add_button("Add PoI")
        object_choice = gui.add_dropdown(
            "Object", [NO_OBJECT], hint="The chosen object's handles are drawn whole; a press on another one's square takes it."
        )
        pose = tuple(gui.add_number(label, 0.0, step=step) for label, step in POSE_FIELDS)
        place = gui.add_button("Apply pose", hint="Put the object at the pose typed above.")
        delete = gui.add_button("Delete object", hint="Obstacles and PoIs; the start and goals stay.")

    _on_press(add_obstacle, order, lambda: partial(handlers.add_obstacle, client))

    _on_press(add_poi, order, lambda: partial(handlers.add_poi, client))

    _on_press(delete, order, lambda: partial(handlers.delete, client, object_choice.value))

    _on_edit(object_choice, order, lambda: partial(handlers.select, client, object_choice.value))

    def place_now() -> Callable[[], None]:
        x, y, z, yaw_deg = (float(field.value) for field in pose)
        return partial(handlers.place, client, object_choice.value, (x, y, z, yaw_deg))

    _on_press(place, order, place_now)

    with gui.add_folder("Camera and bounds", order=70, expand_by_default=False):
        half_fov_h = gui.add_slider("Half FoV h [deg]", *FOV_RANGE_DEG, 0.5, 45.0)
        half_fov_v = gui.add_slider("Half FoV v [deg]", *FOV_RANGE_DEG, 0.5, 30.0)
        bounds = tuple(gui.add_slider(label, lo, hi, step, lo) for _, label, lo, hi, step in BOUND_SLIDERS)

    _on_edit(half_fov_h, order, lambda: partial(handlers.set_half_fov, client, "h", math.radians(half_fov_h.value)))
    _on_edit(half_fov_v, order, lambda: partial(handlers.set_half_fov, client, "v", math.radians(half_fov_v.value)))
    for (index, *_limits), slider in zip(BOUND_SLIDERS, bounds):
        _on_edit(
            slider,
            order,
            lambda i=index, s=slider: partial(handlers.set_value, 
                client, ("input_bounds", i), math.radians(s.value) if i == 3 else float(s.value)
            ),
        )

    planner = {}
    with gui.add_folder("Planner", order=80, expand_by_default=False):
        for name, label, lo, hi, step in PLANNER_SLIDERS:
            planner[name] = gui.add_slider(label, lo, hi, step, lo)
    for name, slider in planner.items():
        _on_edit(slider, order, lambda n=name, s=slider: partial(handlers.set_value, client, ("planner", n), float(s.value)))

    with gui.add_folder("Compare", order=90, expand_by_default=False):
        baseline = gui.add_dropdown("Baseline", (NO_BASELINE, *baseline_names()), initial_value=NO_BASELINE)
    _on_edit(
        baseline, order, lambda: partial(handlers.set_baseline, client, None if baseline.value == NO_BASELINE else baseline.value)
    )

    editing = (load_preset, load_saved, save, add_obstacle, add_poi, place, delete, half_fov_h, half_fov_v, *bounds, *planner.values(), baseline)
    return preset, file_name, saved, object_choice, pose, half_fov_h, half_fov_v, bounds, planner, baseline, editing


NO_OBJECT = "(no object)"

#: The exact pose of the chosen object: label and step of each number field (x, y, z in m, yaw
#: in degrees).
POSE_FIELDS = (("x [m]", 0.01), ("y [m]", 0.01), ("z [m]", 0.01), ("yaw [deg]", 1.0))


def object_options(doc: dict) -> dict[ObjectRef, str]:
    """Every object of a document a handle moves and how the Object dropdown names it."""
    options = {ObjectRef("start"): "start"}
    mission = doc.get("mission") or []
    for index in range(len(mission) - 1):
        options[ObjectRef("mission", str(index))] = f"waypoint {index + 1}"
    options[ObjectRef("goal")] = "goal"
    for kind, group in (("obstacle", "obstacles"), ("poi", "pois")):
        for item in doc.get(group, []):
            if isinstance(item, dict) and "id" in item:
                options[ObjectRef(kind, str(item["id"]))] = f"{kind}: {item['id']}"
    return options




def _sync_slider(gui: ClientGui, slider: viser.GuiSliderHandle, value: float) -> None:
    """Show the document's ``value`` on ``slider`` where the document changed it. A slider whose
    value the document has not changed since it was last set is left alone: the browser may
    have moved it, and the edit that records that waits on viser's thread pool, which reads the
    slider then (setting it here meanwhile would lose the edit)."""
    if not math.isfinite(value):
        return
    if gui.synced.get(slider.label) == value and slider.min <= slider.value <= slider.max:
        return
    gui.synced[slider.label] = value
    slider.value = float(min(max(value, slider.min), slider.max))




def missed_text(plan: Plan) -> str:
    """Where a flight that misses its goal ends: when, in which leg, how far from that leg's goal."""
    last = len(plan.t_s) - 1
    segments = plan.scenario.segments()
    leg = plan.segment_at(last)
    gap_m = float(np.linalg.norm(plan.state[last, :3] - np.asarray(segments[leg].goal[:3], dtype=float)))
    place = f"in leg {leg + 1} of {len(segments)}, {gap_m:.2f} m from that leg's goal" if len(segments) > 1 else (
        f"{gap_m:.2f} m from its goal"
    )
    return f"does not reach the goal: the flight ends at t_max = {plan.duration_s:.1f} s, {place}"


def _margin_text(name: str, value: float) -> str:
    # Inputs mix m/s and rad/s (docs/formats.md); every other margin is a length.
    unit = "" if name == "input" else " m"
    if abs(value) < 5e-4:
        # Shown to three decimals, a margin this small would read as "+0.000" or "-0.000".
        return f"{name} at its limit"
    return f"{name} {value:+.3f}{unit}"


def broken_text(worst: dict[str, float | None]) -> str:
    """Every broken constraint with its largest margin, worst first; or, with none broken, the
    one closest to breaking."""
    known = {name: value for name, value in worst.items() if value is not None}
    broken = sorted(((v, n) for n, v in known.items() if v > VIOLATION_TOL), reverse=True)
    if broken:
        return "breaks " + ", ".join(_margin_text(name, value) for value, name in broken)
    if not known:
        return "no constraint applies"
    name = max(known, key=lambda n: known[n])
    return f"no constraint broken (closest: {_margin_text(name, known[name])})"


def _given_up_at(limit_s: float | None) -> str:
    return f" (given up at {limit_s:g} s)" if limit_s is not None else ""


def status_text(
    plan: Plan | None,
    error: str | None,
    planning_s: float | None = None,
    time_limit_s: float | None = None,
    autosave_error: str | None = None,
    baseline_s: tuple[str, float] | None = None,
    baseline_limit_s: float | None = None,
) -> str:
    """The status line: a failed autosave (until one succeeds), the time a plan in progress has
    taken (``planning_s``, against ``time_limit_s``) and a baseline run in progress
    (``baseline_s``: its planner and seconds, against ``baseline_limit_s``), then the plan's
    outcome or why the last edit was not planned."""
    lines = []
    if autosave_error is not None:
        lines.append(f"**⚠ {autosave_error}** (the edits since are not on disc)")
    if planning_s is not None:
        lines.append(f"**planning... {planning_s:.1f} s**{_given_up_at(time_limit_s)}")
    if baseline_s is not None:
        lines.append(f"**computing baseline {baseline_s[0]}... {baseline_s[1]:.1f} s**{_given_up_at(baseline_limit_s)}")
    if error is not None:
        lines.append(f"**⚠ {error}**")
        if plan is not None:
            lines.append("Showing the last valid plan.")
    if plan is not None and not plan.final:
        lines.append(
            f"Preview while dragging: the first {plan.duration_s:.1f} s of the flight, planned in "
            f"{plan.plan_ms:.0f} ms; the whole flight follows when the mouse rests."
        )
    elif plan is not None:
        outcome = f"reaches the goal in {plan.time_to_goal_s:.1f} s" if plan.reached else missed_text(plan)
        margins = step_margins(plan.scenario, plan.state, plan.input, plan.active, plan.margins)
        lines.append(f"CVF {outcome}; {broken_text(worst_margins(margins))}; planned in {plan.plan_ms:.0f} ms.")
        if plan.baseline is not None:
            run = plan.baseline
            broken = int(np.sum(run.violated))
            lines.append(
                f"Baseline {run.planner}: {'reaches' if run.reached else 'misses'} the goal, "
                f"{broken} of {len(run.violated)} steps break a constraint; {broken_text(run.worst)}."
            )
    elif error is None and planning_s is None:
        lines.append("Planning ...")
    return STATUS_MARK + "\n\n".join(lines)




def downsample(n: int, max_points: int) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(int))


def with_cursor(t_s: np.ndarray, series: list[np.ndarray], t_now: float, low: float, high: float):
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
_MARGIN_STROKES = ("#d62728", "#ff7f0e", "#8c564b", "#1f77b4", "#7f7f7f", "#17becf")


def input_chart_data(plan: Plan, t_now: float, max_points: int = 400) -> tuple[np.ndarray, ...]:
    """Each input over its bound (|w_i| / wbar_i <= 1 keeps the bound), with +-1 and the cursor."""
    n = len(plan.input)
    if n == 0:
        return (np.array([0.0, 1.0]), *[np.zeros(2)] * 7)
    idx = downsample(n, max_points)
    t_s = plan.t_s[:n][idx]
    bounds = np.asarray(plan.scenario.input_bounds, dtype=float)
    ratios = [plan.input[idx, i] / bounds[i] for i in range(4)]
    ones = np.ones(len(t_s))
    return with_cursor(t_s, [*ratios, ones, -ones], t_now, -1.2, 1.2)


def margin_chart_range(plan: Plan) -> tuple[float, float]:
    """The chart's y range: the run's closest margin at each step (the largest over the
    constraints), from its lowest to zero or above. Margins far from their limit (a PoI metres
    in front of the camera) run off the bottom, so that the ones that bind stay readable."""
    rows = [np.asarray(plan.margins[name], dtype=float) for name in MARGIN_KEYS if name in plan.margins]
    closest = np.max(np.where(np.isfinite(rows), rows, -np.inf), axis=0) if rows else np.zeros(1)
    closest = closest[np.isfinite(closest)]
    low = float(np.min(closest)) if len(closest) else -1.0
    high = max(float(np.max(closest)) if len(closest) else 0.0, 0.0)
    pad = 0.05 * max(high - low, 1e-3)
    return low - pad, high + pad


def margin_chart_scales(plan: Plan | None) -> dict[str, viser.uplot.Scale]:
    """The margin chart's axes: time as it comes, margins over :func:`margin_chart_range`."""
    y = viser.uplot.Scale(auto=True) if plan is None else viser.uplot.Scale(range=margin_chart_range(plan))
    return {"x": viser.uplot.Scale(time=False, auto=True), "y": y}


def margin_chart_data(plan: Plan, t_now: float, max_points: int = 400) -> tuple[np.ndarray, ...]:
    """The constraint margins (m, positive = violated) over time, a zero line and the cursor."""
    idx = downsample(len(plan.t_s), max_points)
    t_s = plan.t_s[idx]
    series = [np.asarray(plan.margins.get(name, np.zeros(len(plan.t_s))), dtype=float)[idx] for name in MARGIN_KEYS]
    series = [np.nan_to_num(s, nan=0.0, posinf=0.0, neginf=0.0) for s in series]
    low, high = margin_chart_range(plan)
    return with_cursor(t_s, [*series, np.zeros(len(t_s))], t_now, low, high)


def _cursor_series() -> viser.uplot.Series:
    return viser.uplot.Series(label="now", stroke="#000000", width=1.5)


def add_margin_chart(
    gui: viser.GuiApi, labels: tuple[str, ...], title: str, scales: dict[str, viser.uplot.Scale]
) -> viser.GuiUplotHandle:
    """A chart of constraint margins over time: one series per label (one colour each, the same
    in every margin chart), the line above which a constraint is violated, and the cursor at
    the time shown (data as :func:`margin_chart_data` gives it)."""
    empty = (np.array([0.0, 1.0]),) + tuple(np.zeros(2) for _ in range(len(labels) + 2))
    return gui.add_uplot(
        empty,
        (
            viser.uplot.Series(label="t [s]"),
            *[viser.uplot.Series(label=label, stroke=stroke, width=1.5) for label, stroke in zip(labels, _MARGIN_STROKES, strict=False)],
            viser.uplot.Series(label="violated above", stroke="#999999", dash=(4.0, 4.0), width=1.0),
            _cursor_series(),
        ),
        title=title,
        scales=scales,
        aspect=1.6,
    )



def make_client_gui(
    client: viser.ClientHandle, handlers: Handlers, presets: list[str], camera_shape: tuple[int, int]
) -> ClientGui:
    """Every folder of one browser: status, room, timeline, camera view, charts, layers, and the
    scenario's controls (filled in later by :func:`sync_room_gui`)."""
    gui = client.gui
    # The controls sit in a column beside the 3-D view, not over it, and the status in a panel of
    # its own above them, so that no folder opened below can scroll it out of sight.
    main = gui.main_panel
    main.dock_right()
    main.set_width(PANEL_WIDTH_PX)
    gui.add_html(STICKY_STATUS_CSS, order=-1)
    status = gui.add_markdown(STATUS_MARK + "Planning ...", order=0)
    # Under the status: how near each pose is to breaking a constraint, and for one that breaks
    # one, the move to the nearest admissible pose.
    layout = gui.add_markdown("", order=0.5)
    fix_pose = gui.add_button("Move to the nearest admissible pose", visible=False, order=0.6, color="orange")
    order = EditQueue()
    room_status, try_again, room_name, fork, unfollow, history_buttons = _room_folder(client, handlers, order)
    # The onboard camera's picture, what a lesson is about, and the timeline that plays it come
    # first, right under the status: in sight of a 1024 x 768 window whatever is opened below.
    with gui.add_folder("Camera view", order=1):
        camera = gui.add_image(np.zeros((*camera_shape, 3), dtype=np.uint8), label="Onboard camera", format="jpeg")
    with gui.add_folder("Timeline", order=2):
        time_slider = gui.add_slider("Time [s]", 0.0, 1.0, 0.02, 0.0)
        play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
        pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
        why = gui.add_markdown("")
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
        margins_chart = add_margin_chart(gui, MARGIN_KEYS, "Constraint margins [m] (> 0 violated)", margin_chart_scales(None))
    layers = {}
    with gui.add_folder("Layers", order=40):
        reset_view = gui.add_button("Reset view", icon=viser.Icon.FOCUS_CENTERED, hint="Look at the whole workspace again.")
        for name, (label, text) in LAYER_HELP.items():
            layers[name] = gui.add_checkbox(label, LAYER_DEFAULTS[name], hint=text)
            gui.add_markdown(f"<small>{text}</small>")
        gui.add_image(legend_image(), label="Legend", format="png")

    _on_edit(time_slider, order, lambda: partial(handlers.set_time, client, float(time_slider.value)))

    _on_press(reset_view, order, lambda: partial(handlers.reset_view, client))

    _on_press(fix_pose, order, lambda: partial(handlers.fix_pose, client))

    _on_press(play, order, lambda: partial(handlers.set_playing, client, True))

    _on_press(pause, order, lambda: partial(handlers.set_playing, client, False))

    for name, checkbox in layers.items():
        _on_edit(checkbox, order, lambda n=name, c=checkbox: partial(handlers.set_layer, client, n, bool(c.value)))
    preset, file_name, saved, object_choice, pose, half_fov_h, half_fov_v, bounds, planner, baseline, editing = (
        _scenario_folders(client, handlers, presets, order)
    )
    return ClientGui(
        status=status,
        layout=layout,
        fix_pose=fix_pose,
        room_status=room_status,
        room_name=room_name,
        try_again=try_again,
        fork=fork,
        unfollow=unfollow,
        time=time_slider,
        play=play,
        pause=pause,
        why=why,
        layers=layers,
        camera=camera,
        inputs_chart=inputs_chart,
        margins_chart=margins_chart,
        preset=preset,
        file_name=file_name,
        saved=saved,
        object_choice=object_choice,
        pose=pose,
        half_fov_h=half_fov_h,
        half_fov_v=half_fov_v,
        bounds=bounds,
        planner=planner,
        baseline=baseline,
        editing=(*editing, *history_buttons, fix_pose),
        edits=order,
    )


def sync_room_gui(gui: ClientGui, doc: dict, saved_files: list[str], baseline: str | None) -> None:
    """Show a room's document in the browser's scenario controls (values set from Python)."""
    try:
        h, v = half_fovs(doc.get("camera", {}))
        _sync_slider(gui, gui.half_fov_h, math.degrees(h))
        _sync_slider(gui, gui.half_fov_v, math.degrees(v))
        for (index, *_), slider in zip(BOUND_SLIDERS, gui.bounds):
            value = float(doc["input_bounds"][index])
            _sync_slider(gui, slider, math.degrees(value) if index == 3 else value)
        for name, slider in gui.planner.items():
            if name in doc.get("planner", {}):
                _sync_slider(gui, slider, float(doc["planner"][name]))
    except (KeyError, IndexError, TypeError, ValueError):
        pass
    # Led by no object, so that choosing the first object is a change the page reports.
    options = [NO_OBJECT, *object_options(doc).values()]
    if tuple(options) != tuple(gui.object_choice.options):
        gui.object_choice.options = options
    saved = saved_files or ["(none)"]
    if tuple(saved) != tuple(gui.saved.options):
        gui.saved.options = saved
    shown = baseline or NO_BASELINE
    if gui.baseline.value != shown:
        gui.baseline.value = shown


def show_pose(gui: ClientGui, option: str, target: ObjectRef, pose: tuple[tuple[float, float, float], float]) -> None:
    """Show an object's pose in the pose fields (values set from Python): an obstacle's height
    is not moved by its handle, a PoI has no yaw, so those fields are greyed."""
    if gui.object_choice.value != option and option in gui.object_choice.options:
        gui.object_choice.value = option
    (x, y, z), yaw_rad = pose
    for number, value in zip(gui.pose, (x, y, z, math.degrees(yaw_rad))):
        shown = round(value, 3)
        if number.value != shown:
            number.value = shown
    gui.pose[2].disabled = target.kind == "obstacle"
    gui.pose[3].disabled = target.kind == "poi"


def show_outside(gui: ClientGui, message: str | None) -> None:
    """Say in the status and the Room folder why the page is in no room, with *Try again*
    (``None``: it is in one again)."""
    gui.try_again.visible = message is not None
    if message is not None:
        gui.status.content = f"{STATUS_MARK}**⚠ {message}**"
        gui.room_status.content = f"**⚠ {message}**"


def set_read_only(gui: ClientGui, read_only: bool) -> None:
    """Disable (or enable again) every control that would edit the room's scenario."""
    for handle in gui.editing:
        if handle.disabled != read_only:
            handle.disabled = read_only
    gui.fork.visible = read_only
    gui.unfollow.visible = read_only


def room_text(name: str, browsers: int, following: bool, home: str) -> str:
    """The Room folder's line: where this browser is and whether it may edit."""
    others = browsers - 1
    company = f"{others} other browser{'s' if others != 1 else ''} here" if others > 0 else "no other browser here"
    if following:
        return f"Following room **{name}** (read-only; {company}). *Fork into my room* copies it into **{home}**."
    return f"Room **{name}**: {company}. Edits, undo and autosave belong to this room."
