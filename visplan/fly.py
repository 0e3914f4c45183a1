"""Closed-loop flight of an exported plan on an identified Crazyflie model: ``visplan fly``.

The plan is fitted exactly as ``visplan export`` fits it (:func:`visplan.export.fit_trajectory`,
re-checked, within the acceleration and jerk limits) and its polynomials are flown as
full-state setpoints (position, velocity, acceleration, the attitude and body rates that the
acceleration and jerk ask for, :mod:`visplan.export.flatness`) on crazyflow's identified
Crazyflie 2.x model (``cf2x_L250``: 250 mAh battery, the stock propellers; its first-principles
dynamics, motor lag included) under its port of the firmware's Mellinger controller, at
``control_hz`` of a ``sim_hz`` simulation. Install it with ``pip install 'visplan[sim]'``.

As on the real Crazyflie (``examples/fly_with_cflib.py``) the drone starts at rest on the floor
under the flight's first point, takes off to it, hovers there for ``settle_s`` and then flies;
after the flight it hovers ``hold_s`` more at the end. Every constraint is re-checked on the
*flown* states of the flight and that last hover: the margins of :mod:`visplan.metrics` on the
flown position and yaw, and the field of view again with the camera tilted as the body flies
(``camera_margins``, the camera being fixed to the body); the tracking error against the
setpoints; the time to the goal.

Disturbances, seeded: white noise on the position estimate (the controller sees ``p + n``;
the position controller is linear in ``p_setpoint - p``, so this is flown as the setpoint
``p_setpoint - n``), and one gust, a horizontal force rising and falling as ``sin^2`` over
``gust_duration_s``, in a random direction at a random time of the flight.

Sim frame: crazyflow's floor is at z = 0; the flight is flown shifted down by the workspace's
floor height and reported back in the scenario's frame.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import os
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TextIO

import numpy as np

from visplan.errors import VisplanError
from visplan.export import FitOptions, fit_trajectory, format_report, load_flight
from visplan.export.flatness import R_world_body, body_rates, quat_xyzw
from visplan.export.flight import FlightFit
from visplan.export.poly import PiecewisePoly, PlanSamples
from visplan.export.tracking import CRAZYFLIE_TRACKING, TrackingModel
from visplan.fields.horizontal import wrap_angle_batch
from visplan.metrics import VIOLATION_TOL, trajectory_margins
from visplan.scenario import Scenario
from visplan.simulate import Trajectory

CAMERA_MARGINS = ("fov_h", "fov_v", "front")


@dataclass(frozen=True)
class Disturbance:
    """What the flight meets beyond the model: estimate noise and one gust, drawn from ``seed``."""

    position_noise_m: float = 0.0
    """Standard deviation of the position estimate's white noise, per control step (m)."""
    gust_force_n: float = 0.0
    """Peak horizontal force of the gust (N; 0.01 N accelerates a 33 g Crazyflie by 0.3 m/s^2)."""
    gust_duration_s: float = 1.0
    """Duration of the gust (s)."""
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("position_noise_m", "gust_force_n"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise VisplanError(f"must be a number >= 0, got {value}", name)
        if not (math.isfinite(self.gust_duration_s) and self.gust_duration_s > 0.0):
            raise VisplanError(f"must be a positive number, got {self.gust_duration_s}", "gust_duration_s")


@dataclass(frozen=True)
class FlightModel:
    """The simulated Crazyflie and the flight's phases around the trajectory."""

    drone: str = "cf2x_L250"
    """crazyflow's drone model (``crazyflow.drones.Drone``)."""
    sim_hz: int = 500
    """Dynamics step rate (Hz); the firmware's attitude loop runs at this rate too."""
    control_hz: int = 100
    """Rate of the position controller and of the setpoints (Hz)."""
    takeoff_s: float = 2.0
    """Duration of the vertical take-off from the floor to the flight's first point (s)."""
    settle_s: float = 2.0
    """Hover at the first point before the flight starts (s)."""
    hold_s: float = 2.0
    """Hover at the last point after the flight, still re-checked (s)."""
    chunk_s: float = 5.0
    """Flight time simulated per compiled call (s): one compilation serves every flight."""

    def __post_init__(self) -> None:
        if self.sim_hz % self.control_hz:
            raise VisplanError(f"{self.sim_hz} must be a multiple of control_hz ({self.control_hz})", "sim_hz")


@dataclass(frozen=True)
class FlownFlight:
    """A flight flown in simulation, on the control steps from the trajectory's start.

    ``t_s`` ``(N,)`` s from the start of the trajectory; ``setpoint`` ``(N, 4)`` the commanded
    ``[x, y, z, yaw]``; ``state`` ``(N, 4)`` the flown ``[x, y, z, yaw]`` (m, rad, scenario
    frame, yaw unwrapped); ``quat_xyzw`` ``(N, 4)`` the flown attitude; ``active_pois`` the PoIs
    watched at each step; ``margins`` every constraint's margin (positive = violated) on the
    flown position and yaw, ``camera_margins`` the field of view with the camera tilted with
    the body; ``bearing_error_deg`` ``(N, 2)`` the largest difference, over the watched PoIs,
    of the PoI's horizontal and vertical angle in the camera between the flown pose and the
    setpoint's (level) pose.
    """

    t_s: np.ndarray
    setpoint: np.ndarray
    state: np.ndarray
    quat_xyzw: np.ndarray
    active_pois: tuple[tuple[str, ...], ...]
    margins: dict[str, np.ndarray]
    camera_margins: dict[str, np.ndarray]
    bearing_error_deg: np.ndarray
    flight_s: float
    """Duration of the trajectory proper; the hover after it follows."""
    time_to_goal_s: float | None
    """First time from which the flown position stays within the planner's goal tolerance of
    the plan's last position, or None."""
    plan_time_to_goal_s: float | None
    wall_s: float
    """Wall-clock time of the simulation (s), without building the simulator."""
    fit: FlightFit = field(repr=False)

    @property
    def tracking_error_m(self) -> np.ndarray:
        return np.linalg.norm(self.state[:, :3] - self.setpoint[:, :3], axis=1)

    @property
    def yaw_error_rad(self) -> np.ndarray:
        return np.abs(wrap_angle_batch(self.state[:, 3] - self.setpoint[:, 3]))

    @property
    def tracking(self) -> dict[str, float]:
        """Position (m), yaw and bearing (deg) errors: max and 95th percentile."""
        e, yaw = self.tracking_error_m, np.degrees(self.yaw_error_rad)
        out = {"max_m": float(e.max()), "p95_m": float(np.percentile(e, 95)),
               "yaw_max_deg": float(yaw.max()), "yaw_p95_deg": float(np.percentile(yaw, 95))}
        out["bearing_h_max_deg"], out["bearing_v_max_deg"] = (float(v) for v in self.bearing_error_deg.max(axis=0))
        return out

    @property
    def max_margins(self) -> dict[str, float]:
        """Worst margin of each constraint on the flown states (the tilted camera's FoV)."""
        worst = {name: float(np.max(values)) for name, values in self.margins.items()}
        worst.update({name: float(np.max(values)) for name, values in self.camera_margins.items()})
        return worst

    def violations(self, tolerance: float = VIOLATION_TOL) -> dict[str, float]:
        return {name: value for name, value in self.max_margins.items() if value > tolerance}

    @property
    def flown_s_per_wall_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0] + self.t_s[1] - self.t_s[0]) / self.wall_s if self.wall_s else math.inf


@contextlib.contextmanager
def _quiet_stderr_fd():
    """Silence file descriptor 2 (what C libraries print to), restoring it on exit."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class CrazyflieSim:
    """One crazyflow simulator, built and compiled once, that flies any number of flights.

    Building takes a few seconds (the JAX compilation of :attr:`FlightModel.chunk_s` of flight);
    each flight then runs far faster than real time.
    """

    def __init__(self, model: FlightModel = FlightModel()) -> None:
        # crazyflow runs scipy's rotations on JAX arrays, which needs scipy's array API mode,
        # chosen once per process before scipy is first imported.
        os.environ.setdefault("SCIPY_ARRAY_API", "1")
        if "scipy" in sys.modules and os.environ["SCIPY_ARRAY_API"] != "1":
            raise RuntimeError("crazyflow needs SCIPY_ARRAY_API=1 set before scipy is imported")
        # crazyflow's MuJoCo import prints a notice about a missing optional GPU backend, and
        # its scene builder warns (in Python and from MuJoCo's C library) about a naming
        # detail: none of it concerns this use.
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings(), _quiet_stderr_fd():
            warnings.simplefilter("ignore")
            import crazyflow.sim.functional as F
            import jax
            import jax.numpy as jnp
            from crazyflow.control import Control
            from crazyflow.drones import Drone
            from crazyflow.sim import Sim

            self.sim = Sim(n_worlds=1, n_drones=1, drone=Drone(model.drone), control=Control.state,
                           freq=model.sim_hz, state_freq=model.control_hz)
        self.model = model
        self.mass_kg = float(self.sim.mj_model.body("drone:0").mass[0])
        self._jnp = jnp
        self.chunk_steps = int(round(model.chunk_s * model.control_hz))
        substeps = model.sim_hz // model.control_hz
        step = self.sim._step

        def chunk(data, commands, forces):
            def one(d, inputs):
                command, force = inputs
                d = F.state_control(d, command[None, None, :])
                d = d.replace(states=d.states.replace(force=force[None, None, :]))  # pyright: ignore[reportAttributeAccessIssue] (flax struct dataclasses)
                d = step(d, n_steps=substeps)
                return d, (d.states.pos[0, 0], d.states.quat[0, 0])

            return jax.lax.scan(one, data, (commands, forces))

        self._chunk = jax.jit(chunk)
        self.sim.reset()
        self._initial = self.sim.data
        # Two chunks compile both calls: the first starts from the reset data, whose array
        # types differ slightly from those that a chunk returns.
        hover = np.zeros((self.chunk_steps + 1, 16))
        hover[:, 2], hover[:, 12] = 0.5, 1.0
        self.run(hover, np.zeros((len(hover), 3)), np.zeros(3))

    def run(self, commands: np.ndarray, forces_n: np.ndarray, start_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fly ``commands`` ``(N, 16)`` (crazyflow's state command, one per control step) with
        the world-frame forces ``forces_n`` ``(N, 3)``, from rest at ``start_xyz`` (sim frame).

        Returns the position ``(N, 3)`` and attitude quaternion xyzw ``(N, 4)`` after each step.
        """
        jnp = self._jnp
        n = len(commands)
        n_chunks = max(1, math.ceil(n / self.chunk_steps))
        pad = n_chunks * self.chunk_steps - n
        # Past the end the last command holds: a hover, never a jump.
        commands = np.concatenate([commands, np.repeat(commands[-1:], pad, axis=0)])
        forces_n = np.concatenate([forces_n, np.zeros((pad, 3))])
        data = self._initial
        data = data.replace(  # pyright: ignore[reportAttributeAccessIssue] (flax struct dataclasses)
            states=data.states.replace(pos=jnp.asarray(start_xyz, dtype=jnp.float32)[None, None, :])  # pyright: ignore[reportAttributeAccessIssue]
        )
        positions, quats = [], []
        for k in range(n_chunks):
            rows = slice(k * self.chunk_steps, (k + 1) * self.chunk_steps)
            data, (position, quat) = self._chunk(data, jnp.asarray(commands[rows], dtype=jnp.float32),
                                                 jnp.asarray(forces_n[rows], dtype=jnp.float32))
            positions.append(np.asarray(position))
            quats.append(np.asarray(quat))
        return np.concatenate(positions)[:n].astype(float), np.concatenate(quats)[:n].astype(float)


def _smootherstep(x: np.ndarray, order: int) -> np.ndarray:
    """``6x^5 - 15x^4 + 10x^3`` on [0, 1] and its first two derivatives (held at the ends)."""
    x = np.clip(x, 0.0, 1.0)
    if order == 0:
        return x**3 * (10.0 - 15.0 * x + 6.0 * x**2)
    if order == 1:
        return 30.0 * x**2 * (1.0 - x) ** 2
    return 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)


def setpoint_arrays(poly: PiecewisePoly, t_s: np.ndarray) -> np.ndarray:
    """Crazyflow's ``(N, 16)`` full-state commands of the flight ``poly`` at times ``t_s``:
    position, velocity, acceleration, the flat attitude (xyzw) and body rates."""
    state, velocity = poly.evaluate(t_s), poly.evaluate(t_s, 1)
    acceleration, jerk = poly.evaluate(t_s, 2), poly.evaluate(t_s, 3)
    quat = quat_xyzw(R_world_body(acceleration[:, :3], state[:, 3]))
    rates = body_rates(acceleration[:, :3], jerk[:, :3], state[:, 3], velocity[:, 3])
    return np.column_stack([state[:, :3], velocity[:, :3], acceleration[:, :3], quat, rates])


def _takeoff(start: np.ndarray, floor_z: float, model: FlightModel) -> np.ndarray:
    """Commands of the vertical take-off to ``start`` ``(4,)`` and the hover there."""
    dt = 1.0 / model.control_hz
    t = np.arange(round((model.takeoff_s + model.settle_s) * model.control_hz)) * dt
    x = t / model.takeoff_s
    height = start[2] - floor_z
    commands = np.zeros((t.size, 16))
    commands[:, 0:2] = start[:2]
    commands[:, 2] = floor_z + height * _smootherstep(x, 0)
    commands[:, 5] = height / model.takeoff_s * _smootherstep(x, 1)
    commands[:, 8] = height / model.takeoff_s**2 * _smootherstep(x, 2)
    commands[:, 9:13] = [0.0, 0.0, math.sin(0.5 * start[3]), math.cos(0.5 * start[3])]
    return commands


def _gust(n_steps: int, dt: float, disturbance: Disturbance, rng: np.random.Generator) -> np.ndarray:
    """``(n_steps, 3)`` world-frame force (N) of one gust at a random time and direction."""
    force = np.zeros((n_steps, 3))
    if disturbance.gust_force_n == 0.0:
        return force
    t = np.arange(n_steps) * dt
    start = rng.uniform(0.0, max(0.0, t[-1] - disturbance.gust_duration_s))
    heading = rng.uniform(0.0, 2.0 * math.pi)
    phase = np.clip((t - start) / disturbance.gust_duration_s, 0.0, 1.0)
    profile = disturbance.gust_force_n * np.sin(math.pi * phase) ** 2
    force[:, 0], force[:, 1] = profile * math.cos(heading), profile * math.sin(heading)
    return force


def camera_margins(
    scn: Scenario, position: np.ndarray, quat: np.ndarray, active_pois: Sequence[Sequence[str]]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """FoV margins (m, docs/formats.md's definitions) with the camera fixed to a tilted body, and
    the PoIs' camera bearings ``(N, P, 2)`` (rad; NaN where not watched).

    ``position`` ``(N, 3)``; ``quat`` ``(N, 4)`` xyzw, body x forward. The camera looks along
    the body's x axis, image x to the body's -y, image y to its -z (``visplan.camera``'s frame
    when the body is level).
    """
    q = np.asarray(quat, dtype=float)
    R = R_world_body_from_quat(q)
    margins = {name: np.full(len(q), -np.inf) for name in CAMERA_MARGINS}
    bearings = np.full((len(q), len(scn.pois), 2), np.nan)
    tan_h, tan_v = math.tan(scn.camera.half_fov_h), math.tan(scn.camera.half_fov_v)
    for j, poi in enumerate(scn.pois):
        watched = np.array([poi.id in ids for ids in active_pois], dtype=bool)
        if not watched.any():
            continue
        d_body = np.einsum("nji,nj->ni", R, np.asarray(poi.position) - position)
        z_c, x_c, y_c = d_body[:, 0], -d_body[:, 1], -d_body[:, 2]
        for name, value in (("fov_h", np.abs(x_c) - tan_h * z_c), ("fov_v", np.abs(y_c) - tan_v * z_c),
                            ("front", -z_c)):
            margins[name] = np.where(watched, np.maximum(margins[name], value), margins[name])
        bearings[watched, j] = np.column_stack([np.arctan2(x_c, z_c), np.arctan2(y_c, z_c)])[watched]
    return margins, bearings


def _level_quat(yaw: np.ndarray) -> np.ndarray:
    return np.column_stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(0.5 * yaw), np.cos(0.5 * yaw)])


def fly_plan(
    scn: Scenario,
    t_s: np.ndarray,
    states: np.ndarray,
    active_pois: Sequence[Sequence[str]],
    sim: CrazyflieSim,
    options: FitOptions = FitOptions(),
    disturbance: Disturbance = Disturbance(),
    plan_time_to_goal_s: float | None = None,
    tracking: TrackingModel | None = CRAZYFLIE_TRACKING,
) -> FlownFlight:
    """Fit the plan ``t_s (M,)``, ``states (M, 4)`` (``active_pois[k]`` watched at step ``k``),
    fly the fit on ``sim`` and re-check it on the flown states.

    Raises ``ValueError`` when the fit is refused (its reason): what the export would not write
    is not flown. ``tracking`` is the export's view check (:func:`visplan.export.fit_trajectory`);
    None leaves it out, to measure what a flight the export would refuse does.
    """
    traj = Trajectory(scenario=scn, planner="", dt=float(np.mean(np.diff(t_s))), t=np.asarray(t_s, dtype=float),
                      state=np.asarray(states, dtype=float), input=np.zeros((0, 4)),
                      active_pois=[list(a) for a in active_pois], reached=True, time_to_goal=plan_time_to_goal_s)
    fit = fit_trajectory(traj, options, tracking)
    if not fit.ok:
        raise VisplanError(f"refused: {fit.reason}", "trajectory")
    model = sim.model
    dt = 1.0 / model.control_hz
    floor_z = float(scn.workspace.min[2])
    shift = np.array([0.0, 0.0, floor_z])
    start = fit.poly.evaluate(np.zeros(1))[0]
    pre = _takeoff(start, floor_z, model)
    t_flight = np.arange(math.floor((fit.poly.duration_s + model.hold_s) / dt) + 1) * dt
    flight = setpoint_arrays(fit.poly, np.minimum(t_flight, fit.poly.duration_s))
    commands = np.concatenate([pre, flight])
    rng = np.random.default_rng(disturbance.seed)
    noise = rng.normal(0.0, disturbance.position_noise_m, (len(commands), 3)) if disturbance.position_noise_m else 0.0
    flown_commands = commands.copy()
    flown_commands[:, 0:3] += -shift - noise
    forces = np.zeros((len(commands), 3))
    forces[len(pre):] = _gust(len(flight), dt, disturbance, rng)

    tic = time.perf_counter()
    position, quat = sim.run(flown_commands, forces, np.array([start[0], start[1], 0.0]))
    wall_s = time.perf_counter() - tic
    # The state after step k is the state at the next command's time.
    position, quat = position[len(pre) - 1 : -1] + shift, quat[len(pre) - 1 : -1]
    flown_yaw = np.arctan2(2 * (quat[:, 3] * quat[:, 2] + quat[:, 0] * quat[:, 1]),
                           1 - 2 * (quat[:, 1] ** 2 + quat[:, 2] ** 2))
    setpoint = np.column_stack([flight[:, 0:3], fit.poly.evaluate(np.minimum(t_flight, fit.poly.duration_s))[:, 3]])
    flown_yaw = setpoint[:, 3] + wrap_angle_batch(flown_yaw - setpoint[:, 3])
    state = np.column_stack([position, flown_yaw])

    plan = PlanSamples.from_arrays(t_s, states)
    sigma = fit.retiming.plan_time(np.minimum(t_flight, fit.poly.duration_s))
    active = tuple(tuple(active_pois[int(k)]) for k in plan.step_index(sigma))
    # The planner's model (a level camera at the flown position and yaw), its FoV margins
    # renamed ``*_level``, beside the camera tilted with the body.
    margins = {f"{name}_level" if name in CAMERA_MARGINS else name: values
               for name, values in trajectory_margins(scn, state, [list(a) for a in active]).items()}
    tilted, bearings = camera_margins(scn, position, quat, active)
    _, reference = camera_margins(scn, setpoint[:, :3], _level_quat(setpoint[:, 3]), active)
    # Unwatched PoIs have no bearing (NaN) and no error.
    bearing_error = np.degrees(np.max(np.nan_to_num(np.abs(bearings - reference), nan=0.0), axis=1, initial=0.0))

    # The goal of the flight is where the plan ended (within the planner's goal tolerance of
    # the scenario's goal), so that the tolerance measures the tracking, not the plan again.
    goal = np.asarray(states[-1][:3], dtype=float)
    outside = np.flatnonzero(np.linalg.norm(position - goal, axis=1) > scn.planner.goal_tolerance[0])
    if outside.size == 0:
        time_to_goal = 0.0
    elif outside[-1] + 1 < len(t_flight):
        time_to_goal = float(t_flight[outside[-1] + 1])
    else:
        time_to_goal = None
    return FlownFlight(t_flight, setpoint, state, quat, active, margins, tilted, bearing_error,
                       fit.poly.duration_s, time_to_goal, plan_time_to_goal_s, wall_s, fit)


def fly_trajectory(traj: Trajectory, sim: CrazyflieSim, options: FitOptions = FitOptions(),
                   disturbance: Disturbance = Disturbance(),
                   tracking: TrackingModel | None = CRAZYFLIE_TRACKING) -> FlownFlight:
    """:func:`fly_plan` of a trajectory (``visplan run``'s file)."""
    return fly_plan(traj.scenario, traj.t, traj.state, traj.active_pois, sim, options, disturbance,
                    traj.time_to_goal, tracking)


def format_flight(flown: FlownFlight, model: FlightModel, scn: Scenario | None = None) -> str:
    """What ``visplan fly`` prints after the fit's report: the simulation, the tracking (with
    ``scn``, against the tracking model's allowance too), the time to the goal and the worst
    margins on the flown states."""
    tr = flown.tracking
    flown_s = flown.t_s[-1] + flown.t_s[1]
    ttg = "not reached" if flown.time_to_goal_s is None else f"{flown.time_to_goal_s:.2f} s"
    plan_ttg = "" if flown.plan_time_to_goal_s is None else f", the plan {flown.plan_time_to_goal_s:.2f} s"
    lines = [
        f"flown on crazyflow's {model.drone} (Mellinger, setpoints at {model.control_hz} Hz, dynamics at "
        f"{model.sim_hz} Hz): {flown.flight_s:.2f} s of flight and {model.hold_s:g} s of hover in "
        f"{flown.wall_s:.2f} s ({flown_s / flown.wall_s:.0f} flown s per wall s)",
        f"tracking error: max {tr['max_m'] * 100:.2f} cm, p95 {tr['p95_m'] * 100:.2f} cm; yaw max "
        f"{tr['yaw_max_deg']:.2f} deg, p95 {tr['yaw_p95_deg']:.2f} deg; PoI bearing in the camera off by up to "
        f"{tr['bearing_h_max_deg']:.2f} deg across, {tr['bearing_v_max_deg']:.2f} deg up or down",
        *_allowance_lines(scn, flown),
        f"time to goal: {ttg} from the start of the flight (the flight lasts {flown.flight_s:.2f} s{plan_ttg})",
        "margins on the flown states (max; positive = violated; fov_* with the camera tilted with the body, "
        "*_level with it level):",
    ]
    for name, value in flown.max_margins.items():
        if math.isfinite(value):
            lines.append(f"  {name:<12}{value:+10.4f} m")
    violated = flown.violations()
    lines.append("VIOLATED " + ", ".join(f"{k} by {v:.4f} m" for k, v in violated.items()) if violated
                 else "no violation on the flown states")
    return "\n".join(lines)


def _allowance_lines(scn: Scenario | None, flown: FlownFlight) -> list[str]:
    """The flown bearing off the commanded camera against what the export allowed for."""
    if scn is None:
        return []
    rows = demand_samples(scn, flown)
    if not rows["distance_m"].size:
        return []
    allowed = np.degrees(CRAZYFLIE_TRACKING.bearing_allowance_rad(rows["demand"], rows["distance_m"][:, None])[:, 0])
    beyond = int(np.sum(rows["tracking_bearing_deg"] > allowed))
    worst = int(np.argmax(rows["tracking_bearing_deg"] - allowed))
    return [f"PoI bearing off the commanded (tilted) camera: max {rows['tracking_bearing_deg'].max():.2f} deg; "
            f"closest to the export's allowance {rows['tracking_bearing_deg'][worst]:.2f} of {allowed[worst]:.2f} deg"
            + (f"; beyond it at {beyond} of {len(allowed)} steps" if beyond else "")]


def fly_file(
    traj_path: str | os.PathLike[str],
    disturbance: Disturbance = Disturbance(),
    options: FitOptions = FitOptions(),
    model: FlightModel = FlightModel(),
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
    sim: CrazyflieSim | None = None,
) -> int:
    """``visplan fly``: fit, fly and re-check the trajectory file ``traj_path``; the exit code.

    ``sim``: a simulator of ``model`` already built (one is built otherwise).

    0 flown with every constraint kept; 1 refused by the fit, or a constraint broken on the
    flown states, or the goal not reached; 2 bad input (one line on ``stderr``).
    """
    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    try:
        traj = load_flight(traj_path)
        fit = fit_trajectory(traj, options)
    except VisplanError as exc:
        print(exc.with_path(str(traj_path)).located(), file=stderr)
        return 2
    print(format_report(fit, traj.scenario.planner.tracking_margin), file=stdout)
    if not fit.ok:
        print(f"{traj_path}: refused: {fit.reason}", file=stderr)
        return 1
    flown = fly_trajectory(traj, sim or CrazyflieSim(model), options, disturbance)
    print(format_flight(flown, model, traj.scenario), file=stdout)
    return 0 if flown.time_to_goal_s is not None and not flown.violations() else 1


BENCH_DISTURBANCE = Disturbance(position_noise_m=0.005, gust_force_n=0.02, gust_duration_s=1.0, seed=0)
"""The disturbed flights of the benchmark: 5 mm estimate noise and a 0.02 N gust (0.6 m/s^2)."""

RECOMMENDED_TRACKING_MARGIN = (0.06, math.radians(8.0))
"""``planner.tracking_margin`` ``(m, rad)`` to plan with for this model: with it every bundled
plan plans, reaches its goal and is written by the export, whose view check then holds each
flight to the margin its own demand needs (:mod:`visplan.export.tracking`, docs/export.md: the
flights track within 6 cm calm and 11 cm under ``BENCH_DISTURBANCE``)."""


def with_tracking_margin(scn: Scenario, margin: tuple[float, float]) -> Scenario:
    """``scn`` with its planner keeping ``margin`` ``(m, rad)``."""
    return replace(scn, planner=replace(scn.planner, tracking_margin=tuple(float(v) for v in margin)))


def tracking_rows(sim: CrazyflieSim | None = None, disturbances: Sequence[Disturbance] = (Disturbance(), BENCH_DISTURBANCE),
                  margins: Sequence[tuple[float, float]] = ((0.0, 0.0), RECOMMENDED_TRACKING_MARGIN)) -> list[dict]:
    """Every bundled scenario's CVF plan, planned with each tracking margin and flown under each
    disturbance: tracking, worst margins on the flown states, and the speed of the simulation.

    A plan that the export refuses (``exported`` False: its PoIs too close to the camera's edge
    for the flight's tracking) is flown without the export's view check, to show what it would
    have done."""
    from visplan.scenario import bundled_scenarios, load_bundled_scenario
    from visplan.simulate import simulate

    sim = sim or CrazyflieSim()
    rows = []
    for name, margin in itertools.product(bundled_scenarios(), margins):
        traj = simulate(with_tracking_margin(load_bundled_scenario(name), margin))
        exported = fit_trajectory(traj).ok
        for disturbance in disturbances:
            flown = fly_trajectory(traj, sim, disturbance=disturbance, tracking=CRAZYFLIE_TRACKING if exported else None)
            worst = flown.max_margins
            level = {k: v for k, v in worst.items() if k not in CAMERA_MARGINS and math.isfinite(v)}
            tilted = {k: worst[k] for k in CAMERA_MARGINS if math.isfinite(worst[k])}
            rows.append({
                "scenario": name, "tracking_margin": tuple(margin), "disturbed": disturbance != Disturbance(),
                "exported": exported, "flight_s": flown.flight_s,
                **flown.tracking, "worst_level": max(level.items(), key=lambda kv: kv[1]),
                "worst_tilted": max(tilted.items(), key=lambda kv: kv[1]) if tilted else ("-", -math.inf),
                "violations": flown.violations(), "time_to_goal_s": flown.time_to_goal_s,
                "flown_s_per_wall_s": flown.flown_s_per_wall_s,
            })
    return rows


def _worst(pair: tuple[str, float]) -> str:
    return f"{pair[0]} {pair[1]:+.3f}"


def _margin_text(margin: tuple[float, float]) -> str:
    return f"{100 * margin[0]:g} cm, {math.degrees(margin[1]):g} deg" if any(margin) else "none"


def tracking_markdown(rows: Sequence[dict]) -> str:
    """The flown-tracking table of ``docs/evaluation.md``."""
    lines = ["## Flown on a simulated Crazyflie", "",
             "Each bundled scenario's CVF plan, fitted as `visplan export` fits it and flown by `visplan fly` "
             "(crazyflow's identified `cf2x_L250` under its Mellinger port, setpoints at 100 Hz; docs/export.md), "
             f"undisturbed and with {BENCH_DISTURBANCE.position_noise_m * 1000:g} mm of position-estimate noise and "
             f"a {BENCH_DISTURBANCE.gust_force_n:g} N gust, each planned without a tracking margin and with "
             f"`planner.tracking_margin` = {_margin_text(RECOMMENDED_TRACKING_MARGIN)} (the recommendation from "
             "the tracking error measured here: docs/export.md). Margins on the flown states in m (positive = "
             "violated): the worst of the planner's level-camera model at the flown position and yaw, and the worst "
             "FoV margin with the camera tilted with the body; the more negative, the more tracking error the "
             "flight could still absorb. `visplan export` writes a flight only where its PoIs stay in the tilted "
             "camera through the tracking it needs (docs/export.md); a plan it refuses is flown here without that "
             "check, to show what it would have done.", "",
             "| scenario | tracking margin | exported | disturbed | flight [s] | tracking max / p95 [cm] | "
             "yaw max [deg] | PoI bearing max across / up-down [deg] | worst margin, level camera | "
             "worst FoV, tilted camera | time to goal [s] | flown s per wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ttg = "-" if r["time_to_goal_s"] is None else f"{r['time_to_goal_s']:.1f}"
        lines.append(
            f"| `{r['scenario']}` | {_margin_text(r['tracking_margin'])} | {'yes' if r['exported'] else 'refused'} | "
            f"{'yes' if r['disturbed'] else 'no'} | "
            f"{r['flight_s']:.1f} | "
            f"{100 * r['max_m']:.1f} / {100 * r['p95_m']:.1f} | {r['yaw_max_deg']:.2f} | "
            f"{r['bearing_h_max_deg']:.1f} / {r['bearing_v_max_deg']:.1f} | {_worst(r['worst_level'])} | "
            f"{_worst(r['worst_tilted'])} | {ttg} | {r['flown_s_per_wall_s']:.0f} |")
    lines.append("")
    for margin in dict.fromkeys(r["tracking_margin"] for r in rows):
        same = [r for r in rows if r["tracking_margin"] == margin]
        clean = sum(not r["violations"] for r in same)
        written = [r for r in same if r["exported"]]
        lines.append(f"Tracking margin {_margin_text(margin)}: {clean} of {len(same)} flights keep every PoI in view "
                     f"and every constraint on the flown states; {len(written)} of them exported, of which "
                     f"{sum(not r['violations'] for r in written)} keep them.")
    lines.append("")
    return "\n".join(lines)


def bench_lines() -> list[str]:
    """``visplan bench``'s lines for the simulated flights."""
    tic = time.perf_counter()
    sim = CrazyflieSim()
    build_s = time.perf_counter() - tic
    rows = tracking_rows(sim)
    lines = [f"crazyflow simulator built and compiled in {build_s:.1f} s"]
    for r in rows:
        label = "disturbed" if r["disturbed"] else "calm"
        lines.append(
            f"Flown {r['scenario']} ({label}, tracking margin {_margin_text(r['tracking_margin'])}): tracking max {100 * r['max_m']:.1f} cm, p95 {100 * r['p95_m']:.1f} cm, "
            f"yaw max {r['yaw_max_deg']:.2f} deg, bearing {r['bearing_h_max_deg']:.1f}/{r['bearing_v_max_deg']:.1f} deg; "
            f"worst {_worst(r['worst_level'])} m (level), {_worst(r['worst_tilted'])} m (tilted camera); "
            f"{r['flown_s_per_wall_s']:.0f} flown s per wall s")
    return lines


def demand_samples(scn: Scenario, flown: FlownFlight, model: TrackingModel = CRAZYFLIE_TRACKING) -> dict[str, np.ndarray]:
    """What the tracking model is identified from: one row per control step and watched PoI.

    ``demand`` ``(R, 3)``: the windowed speed, acceleration and jerk the flight commanded
    (:meth:`TrackingModel.demand`); ``position_error_m`` ``(R,)``; ``distance_m`` ``(R,)`` from
    the setpoint to the PoI; ``tracking_bearing_deg`` ``(R,)``: the angle between the PoI's
    direction in the flown camera and in the commanded (tilted) camera at the setpoint, what
    the view check allows for; ``level_bearing_deg`` ``(R, 2)``: how far its bearing across and
    up or down moves from the level camera at the setpoint's (the commanded tilt included).
    """
    poly = flown.fit.poly
    t = np.minimum(flown.t_s, poly.duration_s)
    velocity, acceleration, jerk = (poly.evaluate(t, order)[:, :3] for order in (1, 2, 3))
    demand = model.demand(flown.t_s, *(np.linalg.norm(v, axis=1) for v in (velocity, acceleration, jerk)))
    commanded = quat_xyzw(R_world_body(acceleration, flown.setpoint[:, 3]))
    _, flown_bearing = camera_margins(scn, flown.state[:, :3], flown.quat_xyzw, flown.active_pois)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("demand", "position_error_m", "distance_m",
                                                         "tracking_bearing_deg", "level_bearing_deg")}
    _, level = camera_margins(scn, flown.setpoint[:, :3], _level_quat(flown.setpoint[:, 3]), flown.active_pois)
    for j, poi in enumerate(scn.pois):
        watched = np.array([poi.id in ids for ids in flown.active_pois], dtype=bool)
        if not watched.any():
            continue
        directions = []
        for position, quat in ((flown.state[:, :3], flown.quat_xyzw), (flown.setpoint[:, :3], commanded)):
            d_world = np.asarray(poi.position) - position
            R = R_world_body_from_quat(quat)
            d_body = np.einsum("nji,nj->ni", R, d_world)
            directions.append(d_body / np.linalg.norm(d_body, axis=1, keepdims=True))
        angle = np.degrees(np.arccos(np.clip(np.sum(directions[0] * directions[1], axis=1), -1.0, 1.0)))
        rows["demand"].append(demand[watched])
        rows["position_error_m"].append(flown.tracking_error_m[watched])
        rows["distance_m"].append(np.linalg.norm(np.asarray(poi.position) - flown.setpoint[:, :3], axis=1)[watched])
        rows["tracking_bearing_deg"].append(angle[watched])
        rows["level_bearing_deg"].append(np.degrees(np.abs(flown_bearing[watched, j] - level[watched, j])))
    if not rows["demand"]:
        return {"demand": np.zeros((0, 3)), "position_error_m": np.zeros(0), "distance_m": np.zeros(0),
                "tracking_bearing_deg": np.zeros(0), "level_bearing_deg": np.zeros((0, 2))}
    return {k: np.concatenate(v) for k, v in rows.items()}


def R_world_body_from_quat(quat_xyzw_: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations (columns: the body axes in the world) of quaternions xyzw."""
    x, y, z, w = np.asarray(quat_xyzw_, dtype=float).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def identify_tracking(samples: Sequence[dict[str, np.ndarray]], headroom: float = 1.1,
                      window_s: float = CRAZYFLIE_TRACKING.window_s, source: str = "") -> TrackingModel:
    """The tightest linear envelopes of :func:`demand_samples` rows (a linear programme: the
    least mean bound above every row, coefficients >= 0), times ``headroom``."""
    from scipy.optimize import linprog

    rows = {k: np.concatenate([s[k] for s in samples]) for k in samples[0]}
    features = np.column_stack([np.ones(len(rows["distance_m"])), rows["demand"]])

    def envelope(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        result = linprog(x.mean(axis=0), A_ub=-x, b_ub=-y, bounds=[(0.0, None)] * x.shape[1])
        if not result.success:
            raise RuntimeError(f"no envelope: {result.message}")
        return headroom * result.x

    position = envelope(features, rows["position_error_m"])
    bearing = envelope(np.column_stack([features, 1.0 / rows["distance_m"]]), rows["tracking_bearing_deg"])
    return TrackingModel(position_m=tuple(float(v) for v in position),  # pyright: ignore[reportArgumentType]
                         bearing_deg=tuple(float(v) for v in bearing[:4]),  # pyright: ignore[reportArgumentType]
                         bearing_deg_m=float(bearing[4]), window_s=window_s,
                         source=source or CRAZYFLIE_TRACKING.source)


def study_scenarios() -> list[Scenario]:
    """The plans the tracking model is identified on: every bundled scenario, and 12 random ones
    at their 0.5 m/s bounds, at 1 m/s and at 1.5 m/s, planned with the recommended margin."""
    from visplan.random_scenarios import KINDS, random_scenario
    from visplan.scenario import PlannerParams, bundled_scenarios, load_bundled_scenario

    params = PlannerParams(tracking_margin=RECOMMENDED_TRACKING_MARGIN)
    scenarios = [load_bundled_scenario(name) for name in bundled_scenarios()]
    for seed in range(12):
        base = random_scenario(seed, KINDS[seed % len(KINDS)], planner=params)
        scenarios += [base, replace(base, input_bounds=(1.0, 1.0, 0.4, 0.6), name=f"{base.name}-1.0"),
                      replace(base, input_bounds=(1.5, 1.5, 0.5, 1.0), name=f"{base.name}-1.5")]
    return scenarios


STUDY_DISTURBANCES = (Disturbance(), BENCH_DISTURBANCE, replace(BENCH_DISTURBANCE, seed=1),
                      replace(BENCH_DISTURBANCE, seed=2))
"""The flights of the study: calm, and the benchmark's disturbance drawn from three seeds."""


def tracking_study(sim: CrazyflieSim | None = None) -> tuple[list[dict[str, np.ndarray]], list[bool], TrackingModel]:
    """Fly :func:`study_scenarios` under :data:`STUDY_DISTURBANCES` (without the export's view
    check: the model is what it is identified from) and identify the model: the samples of
    each flight, whether it was disturbed, and the model."""
    from visplan.simulate import simulate

    sim = sim or CrazyflieSim()
    samples, disturbed = [], []
    for scn in study_scenarios():
        traj = simulate(scn)
        for disturbance in STUDY_DISTURBANCES:
            flown = fly_trajectory(traj, sim, disturbance=disturbance, tracking=None)
            samples.append(demand_samples(scn, flown))
            disturbed.append(disturbance != Disturbance())
    return samples, disturbed, identify_tracking(samples)


def tracking_figure(samples: Sequence[dict[str, np.ndarray]], disturbed: Sequence[bool], model: TrackingModel,
                    path: str | os.PathLike[str]) -> None:
    """Tracking error and PoI bearing excursion against the demanded speed and acceleration,
    with the model's envelopes at the study's median distance: ``docs/figures/tracking.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), constrained_layout=True)
    calm = [s for s, d in zip(samples, disturbed) if not d]
    rough = [s for s, d in zip(samples, disturbed) if d]
    distance = float(np.median(np.concatenate([s["distance_m"] for s in samples])))
    for col, (k, label) in enumerate(((0, "demanded speed [m/s]"), (1, "demanded acceleration [m/s^2]"))):
        for row, key in enumerate(("position_error_m", "bearing")):
            ax = axes[row, col]
            # Calm flights drawn over the disturbed ones, which outnumber them three to one.
            for group, colour, name in ((rough, "tab:red", "5 mm noise, 0.02 N gust"), (calm, "tab:blue", "calm")):
                x = np.concatenate([s["demand"][::7, k] for s in group])
                if key == "position_error_m":
                    y = 100 * np.concatenate([s["position_error_m"][::7] for s in group])
                else:
                    y = np.concatenate([s["level_bearing_deg"][::7].max(axis=1) for s in group])
                ax.scatter(x, y, s=2, alpha=0.25, color=colour, label=name, rasterized=True)
            xs = np.linspace(0.0, max(float(s["demand"][:, k].max()) for s in samples), 50)
            demand = np.zeros((50, 3))
            demand[:, k] = xs
            if key == "position_error_m":
                ax.plot(xs, 100 * model.position_error_m(demand), "k-", label="model, the rest of the demand 0")
                ax.set_ylabel("tracking error [cm]")
            else:
                allowance = np.degrees(model.bearing_allowance_rad(demand, np.full((50, 1), distance))[:, 0])
                ax.plot(xs, allowance, "k-", label=f"model allowance beyond the tilt (at {distance:.1f} m)")
                if k == 1:
                    ax.plot(xs, np.degrees(np.arctan(xs / 9.81)) + allowance, "k--", label="+ the tilt it needs")
                ax.set_ylabel("PoI bearing off the level camera [deg]")
            ax.set_xlabel(label)
            ax.legend(loc="upper left", fontsize=8, markerscale=4)
    fig.suptitle("crazyflow cf2x_L250 under Mellinger: every 7th control step of each of the 180 flights")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=80)
    plt.close(fig)
    from PIL import Image

    # Tens of thousands of dots: a 64-colour palette keeps the file a fraction of the size.
    Image.open(buffer).convert("RGB").quantize(colors=64).save(path, format="PNG", optimize=True)


def margin_rows(margins: Sequence[tuple[float, float]] = ((0.0, 0.0), RECOMMENDED_TRACKING_MARGIN)) -> list[dict]:
    """Per bundled scenario and planner tracking margin: the margin its flight needs and whether
    the export writes it (:class:`visplan.export.tracking.ViewReport`)."""
    from visplan.scenario import bundled_scenarios, load_bundled_scenario
    from visplan.simulate import simulate

    rows = []
    for name, margin in itertools.product(bundled_scenarios(), margins):
        fit = fit_trajectory(simulate(with_tracking_margin(load_bundled_scenario(name), margin)))
        view = fit.check.view
        assert view is not None  # fit_trajectory checks the view with its default model
        rows.append({"scenario": name, "tracking_margin": tuple(margin), "exported": fit.ok,
                     "flight_s": fit.poly.duration_s, "position_error_m": view.position_error_m,
                     "tilt_deg": view.tilt_deg, "tracking_deg": view.tracking_deg,
                     "needed_deg": view.needed_deg, "spare_deg": view.spare_deg})
    return rows


def margin_markdown(rows: Sequence[dict]) -> str:
    """The per-plan margin table of ``docs/export.md``."""
    lines = ["| scenario | planned with | exported | flight [s] | position [cm] | tilt [deg] | tracking [deg] | "
             "needed inside the level camera [deg] | spare in the tilted camera [deg] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['scenario']}` | {_margin_text(r['tracking_margin'])} | "
                     f"{'yes' if r['exported'] else 'refused'} | {r['flight_s']:.1f} | "
                     f"{100 * r['position_error_m']:.1f} | {r['tilt_deg']:.1f} | {r['tracking_deg']:.1f} | "
                     f"{r['needed_deg']:.1f} | {r['spare_deg']:+.1f} |")
    return "\n".join(lines) + "\n"
