"""Occlusion-aware MPC baseline: FoV and line of sight as soft constraints (the paper's Fig. 11).

A receding-horizon optimal control problem over the single integrator ``y' = w``, solved
with CasADi and IPOPT, re-solved at ``1 / step_s`` Hz (10 Hz by default) from the measured
state, the first input held until the next solve, each solve warm-started from the previous
one shifted by a step. The prediction ``y_{k+1} = y_k + step_s w_k`` is exact for the held
input.

Cost (weights in :class:`OccMpcParams`)::

    sum_k  w_position |p_k - r_k|^2 + w_yaw (1 - cos(psi_k - psi_g)) + w_input |w_k / wbar|^2
         + w_slack_l1 * sum(s_k) + w_slack_l2 * |s_k|^2          (last stage x w_terminal)

with ``r_k`` the reference: the straight line from the current position to the goal,
travelled at the fastest speed the bounds allow along it and held at the goal. The yaw
reference is the goal yaw; nothing else steers the camera but the penalties.

Soft constraints, each ``g_k <= s_k`` with a slack ``s_k >= 0`` per stage (and per watched
PoI): the FoV margins of docs/formats.md (``|xc| - tan(ah) zc``, ``|yc| - tan(av) zc``, ``-zc``,
in metres, the camera model of :mod:`visplan.camera`); the line of sight's clearance from
every obstacle at least ``occlusion_clearance_m``; the vehicle's clearance from every
obstacle at least ``vehicle_radius``; the stand-off disc around each PoI. The clearances are
smooth: a convex obstacle piece is separated from the segment robot-PoI along the best of
its edge normals and the segment's normal (the separating-axis test), and the maxima and
minima of that test are log-sum-exp with a temperature of ``smoothing_m``. Non-convex
obstacles are split into triangles. Hard constraints: the input bounds and the workspace box.

The slack weights follow the exact-penalty rule: an L1 weight larger than the constraint
multipliers of the hard-constrained problem (bounded by the tracking cost's gradient, a few
tens here) makes the soft problem return the hard solution whenever one exists, while it
stays solvable when none does. The weights are fixed a priori, not fitted to any scenario.

Source: the second baseline of Fig. 11 in the paper visplan implements, "Real-time Visibility-aware Planning for Micro Aerial Vehicles under Limited Field of View
and Occlusion Constraints"
("Occlusion MPC", FoV and occlusion as soft constraints of an MPC, its reference the straight
way to the goal). The formulation above is this module's reading of that description, in the
family of perception-aware MPC such as D. Falanga, P. Foehn, P. Lu and D. Scaramuzza, "PAMPC:
Perception-Aware Model Predictive Control for Quadrotors", IEEE/RSJ IROS 2018.

Demo (CasADi: ``pip install '.[mpc]'``; some seconds):
``visplan run assets/scenarios/fig11_one_obstacle.json --planner occmpc`` (it keeps the point in
sight and stalls short of the goal, exit code 1: docs/evaluation.md), or
``python examples/03_compare.py --planners cvf occmpc``.

Units: metres, seconds, radians.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
import shapely
from shapely.geometry import Point, Polygon

from visplan.fields.horizontal import wrap_angle
from visplan.geometry import convex_partition

if TYPE_CHECKING:
    from visplan.scenario import MissionSegment, Scenario


@dataclass(frozen=True)
class OccMpcParams:
    """Horizon, weights and solver settings of the OccMPC baseline."""

    horizon: int = 20
    """Prediction steps N."""
    step_s: float = 0.1
    """Prediction step and re-solve period [s]; the input is held in between."""
    w_position: float = 1.0
    """Tracking weight on the distance to the reference [1/m^2 per stage]."""
    w_yaw: float = 1.0
    """Tracking weight on ``1 - cos(psi - psi_goal)`` [per stage]."""
    w_input: float = 0.05
    """Effort weight on the squared input relative to its bound [per stage]."""
    w_terminal: float = 10.0
    """Multiplier on the last stage's tracking terms."""
    w_slack_l1: float = 1000.0
    """Penalty per metre of soft-constraint violation per stage (the exact-penalty part)."""
    w_slack_l2: float = 1000.0
    """Penalty per square metre of violation per stage (keeps the problem strongly convex)."""
    occlusion_clearance_m: float = 0.05
    """Clearance asked of the line of sight [m] (less where the PoI itself is nearer)."""
    smoothing_m: float = 0.01
    """Log-sum-exp temperature of the smooth clearances [m]."""
    max_iter: int = 100
    """IPOPT iteration cap per solve."""


@dataclass(frozen=True)
class MpcModel:
    """The geometry an OccMPC problem is built from (plain arrays, world frame)."""

    input_bounds: np.ndarray
    """(4,) ``wbar`` [m/s, m/s, m/s, rad/s]."""
    ws_min: np.ndarray
    """(3,) workspace corner [m]."""
    ws_max: np.ndarray
    """(3,) workspace corner [m]."""
    half_fov_h: float
    half_fov_v: float
    p_world_poi: np.ndarray
    """(P, 3) watched PoIs [m]."""
    pieces_xy: tuple[np.ndarray, ...]
    """Convex obstacle pieces, each ``(V, 2)`` counter-clockwise [m]."""
    vehicle_radius: float
    standoff: float

    @classmethod
    def from_scenario(cls, scn: Scenario, poi_ids: Sequence[str]) -> MpcModel:
        """The model of ``scn`` watching the PoIs ``poi_ids``."""
        pieces = tuple(p for o in scn.obstacles for p in convex_pieces(o.polygon))
        p_poi = np.array([scn.poi(i).position for i in poi_ids], dtype=float).reshape(-1, 3)
        return cls(np.asarray(scn.input_bounds, dtype=float), np.asarray(scn.workspace.min, float),
                   np.asarray(scn.workspace.max, float), scn.camera.half_fov_h,
                   scn.camera.half_fov_v, p_poi, pieces, scn.vehicle_radius, scn.standoff)


def convex_pieces(polygon_xy: Sequence[Sequence[float]]) -> list[np.ndarray]:
    """Vertices ``(k, 2)``, counter-clockwise, of a convex partition of the polygon."""
    return [
        np.asarray(shapely.geometry.polygon.orient(piece, 1.0).exterior.coords)[:-1, :2]
        for piece in convex_partition(polygon_xy)
    ]


def _smax(terms: Sequence[ca.SX | float], tau: float) -> ca.SX:
    """Log-sum-exp maximum; exceeds the true maximum by at most ``tau * log(len(terms))``."""
    v = ca.vertcat(*terms)
    m = ca.mmax(v)
    # Subtracting the maximum keeps exp() finite; the result does not depend on it.
    return m + tau * ca.log(ca.sum1(ca.exp((v - m) / tau)))


def _smin(terms: Sequence[ca.SX | float], tau: float) -> ca.SX:
    return -_smax([-t for t in terms], tau)


def _outward_normals(piece_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit outward normals ``(V, 2)`` of a CCW piece's edges and each edge's offset ``(V,)``."""
    edge = np.roll(piece_xy, -1, axis=0) - piece_xy
    n = np.column_stack([edge[:, 1], -edge[:, 0]]) / np.linalg.norm(edge, axis=1)[:, None]
    return n, np.einsum("ij,ij->i", n, piece_xy)


def los_separation(p_xy: ca.SX, q_xy: np.ndarray, piece_xy: np.ndarray, tau: float) -> ca.SX:
    """Smooth signed separation [m] of the segment ``p``-``q`` from a convex piece.

    Positive: the best separating axis leaves that gap (a lower bound on the distance, up to
    the smoothing's ``tau log(2 V + 2)``);
    negative: the segment cuts in, by the least overlap over the axes.
    """
    n, hi = _outward_normals(piece_xy)
    lo = np.min(piece_xy @ n.T, axis=0)
    terms = []
    for n_e, hi_e, lo_e in zip(n, hi, lo):
        a = n_e[0] * p_xy[0] + n_e[1] * p_xy[1]
        b = float(n_e @ q_xy)
        terms.append(_smin([a, b], tau) - hi_e)
        terms.append(lo_e - _smax([a, b], tau))
    d = p_xy - q_xy
    inv_len = 1.0 / ca.sqrt(d[0] ** 2 + d[1] ** 2 + 1e-9)
    n_s = ca.vertcat(-d[1], d[0]) * inv_len
    c = n_s[0] * q_xy[0] + n_s[1] * q_xy[1]
    proj = [n_s[0] * v[0] + n_s[1] * v[1] for v in piece_xy]
    terms.append(_smin(proj, tau) - c)
    terms.append(c - _smax(proj, tau))
    return _smax(terms, tau)


def point_separation(p_xy: ca.SX, piece_xy: np.ndarray, tau: float) -> ca.SX:
    """Smooth signed distance-like clearance [m] of a point from a convex piece.

    The largest signed distance to an edge's supporting line: exact on the edges' faces,
    below the distance near a corner, minus the depth inside.
    """
    n, hi = _outward_normals(piece_xy)
    return _smax([n_e[0] * p_xy[0] + n_e[1] * p_xy[1] - hi_e for n_e, hi_e in zip(n, hi)], tau)


def camera_coordinates(p_world: ca.SX, yaw: ca.SX, p_world_poi: np.ndarray) -> tuple:
    """``(xc, yc, zc)`` of the PoI in the camera frame (OpenCV axes, as :mod:`visplan.camera`)."""
    d = p_world_poi - p_world
    c, s = ca.cos(yaw), ca.sin(yaw)
    return s * d[0] - c * d[1], -d[2], c * d[0] + s * d[1]


class OccMpcProblem:
    """The OccMPC's nonlinear program, built once, solved from a state and a goal.

    Multiple shooting: the decision variables are stage-major blocks ``[w_k (4), y_{k+1}
    (4), s_{k+1} (n_slack)]`` tied by ``y_{k+1} = y_k + step_s w_k``, and the constraints are
    stage-major too, so that the Hessian is block-diagonal and a warm start shifts by one
    block. The workspace box is a bound on the position variables.
    """

    def __init__(self, model: MpcModel, params: OccMpcParams = OccMpcParams()):
        self.model = model
        self.params = params
        n = params.horizon
        h = params.step_s
        tau = params.smoothing_m
        n_slack = 3 * len(model.p_world_poi) + 1
        block = 8 + n_slack
        x = ca.SX.sym("x", block * n)
        p = ca.SX.sym("p", 4 + 3 * n + 1)
        y_prev, ref, yaw_goal = p[:4], ca.reshape(p[4 : 4 + 3 * n], 3, n), p[4 + 3 * n]
        wbar = model.input_bounds
        th, tv = np.tan(model.half_fov_h), np.tan(model.half_fov_v)
        occ_target = self._occlusion_targets()
        # The log-sum-exp exceeds the true clearance by up to tau log(edges): ask that much more.
        col_target = [model.vehicle_radius + tau * np.log(len(pc)) for pc in model.pieces_xy]
        cost = 0
        g, lbg, ubg = [], [], []
        for k in range(n):
            w = x[k * block : k * block + 4]
            y = x[k * block + 4 : k * block + 8]
            s = x[k * block + 8 : (k + 1) * block]
            g.append(y - y_prev - h * w)
            lbg.extend([0.0] * 4)
            ubg.extend([0.0] * 4)
            y_prev = y
            pos, yaw = y[:3], y[3]
            weight = params.w_terminal if k == n - 1 else 1.0
            cost += weight * (params.w_position * ca.sumsqr(pos - ref[:, k])
                              + params.w_yaw * (1 - ca.cos(yaw - yaw_goal)))
            cost += params.w_input * ca.sumsqr(w / wbar)
            cost += params.w_slack_l1 * ca.sum1(s) + params.w_slack_l2 * ca.sumsqr(s)
            for i, q in enumerate(model.p_world_poi):
                s_fov, s_occ, s_std = s[3 * i], s[3 * i + 1], s[3 * i + 2]
                xc, yc, zc = camera_coordinates(pos, yaw, q)
                for margin in (xc - th * zc, -xc - th * zc, yc - tv * zc, -yc - tv * zc, -zc):
                    g.append(margin - s_fov)
                    lbg.append(-np.inf)
                    ubg.append(0.0)
                for piece, target in zip(model.pieces_xy, occ_target[i]):
                    g.append(los_separation(pos[:2], q[:2], piece, tau) + s_occ)
                    lbg.append(target)
                    ubg.append(np.inf)
                g.append(ca.sqrt(ca.sumsqr(pos[:2] - q[:2]) + 1e-9) + s_std)
                lbg.append(model.standoff)
                ubg.append(np.inf)
            for piece, target in zip(model.pieces_xy, col_target):
                g.append(point_separation(pos[:2], piece, tau) + s[-1])
                lbg.append(target)
                ubg.append(np.inf)
        g = ca.vertcat(*g)
        self._lbg = np.array(lbg, dtype=float)
        self._ubg = np.array(ubg, dtype=float)
        self._n_g_block = self._lbg.size // n
        lbx_block = np.concatenate([-wbar, model.ws_min, [-np.inf], np.zeros(n_slack)])
        ubx_block = np.concatenate([wbar, model.ws_max, [np.inf], np.full(n_slack, np.inf)])
        self._lbx = np.tile(lbx_block, n)
        self._ubx = np.tile(ubx_block, n)
        self._pos_cols = (np.arange(n)[:, None] * block + 4 + np.arange(3)).ravel()
        self._block = block
        opts = {
            "expand": True,
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": params.max_iter,
            "ipopt.tol": 1e-6,
            "ipopt.acceptable_tol": 1e-4,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.warm_start_slack_bound_push": 1e-6,
            "ipopt.mu_init": 1e-3,
        }
        self._solver = ca.nlpsol("occmpc", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, opts)
        self._x: np.ndarray | None = None
        self._lam_x = np.zeros(block * n)
        self._lam_g = np.zeros(self._lbg.size)
        self.last_status = ""

    def _occlusion_targets(self) -> list[list[float]]:
        """Per PoI and piece: the clearance asked of the line of sight [m].

        A PoI closer to a piece than twice the requested clearance (a tag on a wall) cannot
        have its line of sight that far from it; half its own distance is asked instead.
        """
        m = self.model
        targets = []
        for q in m.p_world_poi:
            row = []
            for piece in m.pieces_xy:
                gap = Point(q[:2]).distance(Polygon(piece))
                row.append(min(self.params.occlusion_clearance_m, 0.5 * gap))
            targets.append(row)
        return targets

    def reference(self, y0: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(N, 3) positions along the straight line to the goal at the bounds' speed."""
        params = self.params
        delta = goal[:3] - y0[:3]
        dist = float(np.linalg.norm(delta))
        if dist == 0.0:
            return np.tile(goal[:3], (params.horizon, 1))
        unit = delta / dist
        speed = float(np.min(self.model.input_bounds[:3] / np.maximum(np.abs(unit), 1e-12)))
        s = np.minimum(dist, speed * params.step_s * np.arange(1, params.horizon + 1))
        return y0[:3] + s[:, None] * unit

    def solve(self, y0: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The optimal first input ``(4,)`` from state ``y0`` towards ``goal``, within bounds.

        Starts from the previous solution shifted by one stage (its multipliers too), or
        from hovering at ``y0`` the first time. Where IPOPT stops without converging its last
        iterate is used, as a real-time MPC would.
        """
        y0 = np.asarray(y0, dtype=float)
        goal = np.asarray(goal, dtype=float)
        n, block = self.params.horizon, self._block
        param = np.concatenate([y0, self.reference(y0, goal).ravel(), [goal[3]]])
        if self._x is None:
            self._x = np.tile(np.concatenate([np.zeros(4), y0, np.zeros(block - 8)]), n)
        else:
            # The measured yaw is wrapped; keep the guess on the same turn as the state.
            yaw_cols = np.arange(n) * block + 7
            turn = 2.0 * np.pi * np.round((self._x[yaw_cols[0]] - y0[3]) / (2.0 * np.pi))
            self._x[yaw_cols] -= turn
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        # The workspace box is hard, but never harder than where the robot already is.
        lbx[self._pos_cols] = np.tile(np.minimum(self.model.ws_min, y0[:3]), n)
        ubx[self._pos_cols] = np.tile(np.maximum(self.model.ws_max, y0[:3]), n)
        sol = self._solver(x0=self._x, lam_x0=self._lam_x, lam_g0=self._lam_g, p=param,
                           lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        stats = self._solver.stats()
        self.last_status = stats["return_status"]
        x = np.asarray(sol["x"]).ravel()
        self._x = _shift(x, block)
        self._lam_x = _shift(np.asarray(sol["lam_x"]).ravel(), block)
        self._lam_g = _shift(np.asarray(sol["lam_g"]).ravel(), self._n_g_block)
        return np.clip(x[:4], -self.model.input_bounds, self.model.input_bounds)


def _shift(v: np.ndarray, block: int) -> np.ndarray:
    """Drop the first stage's block and repeat the last one."""
    return np.concatenate([v[block:], v[-block:]])


class OccMpcController:
    """OccMPC for one mission segment: re-solves every ``step_s``, holds the input between.

    ``solve_times_s`` keeps the wall time of every solve, ``solve_cpu_times_s`` the process's
    CPU time (which a busy machine does not inflate), ``statuses`` IPOPT's verdicts.
    """

    def __init__(self, scn: Scenario, segment: MissionSegment,
                 params: OccMpcParams = OccMpcParams()):
        self._goal = np.asarray(segment.goal, dtype=float)
        self.problem = OccMpcProblem(MpcModel.from_scenario(scn, segment.pois), params)
        self._t0_s: float | None = None
        self._w = np.zeros(4)
        self.solve_times_s: list[float] = []
        self.solve_cpu_times_s: list[float] = []
        self.statuses: list[str] = []

    def velocity(self, t_s: float, y: np.ndarray) -> np.ndarray:
        """Input ``(4,)`` [m/s, rad/s] applied over ``[t_s, t_s + dt)``."""
        if self._t0_s is None:
            self._t0_s = t_s
        # Solve on the 10 Hz grid counted from the segment's start, so that rounding in t_s
        # never skips or repeats a solve.
        due = self._t0_s + len(self.solve_times_s) * self.problem.params.step_s
        if t_s >= due - 1e-9:
            tic, cpu_tic = time.perf_counter(), time.process_time()
            self._w = self.problem.solve(np.asarray(y, dtype=float), self._goal)
            self.solve_times_s.append(time.perf_counter() - tic)
            self.solve_cpu_times_s.append(time.process_time() - cpu_tic)
            self.statuses.append(self.problem.last_status)
        return self._w.copy()


def closed_loop(scn: Scenario, params: OccMpcParams = OccMpcParams(),
                t_max_s: float | None = None) -> tuple[np.ndarray, np.ndarray, OccMpcController]:
    """Fly the first mission segment of ``scn`` with OccMPC: ``(states (K+1, 4), inputs (K, 4),
    controller)``.

    The same single integrator as :func:`visplan.simulate` (``dt`` of the scenario, yaw
    wrapped), for runs with non-default ``params``; stops at the goal tolerance or at
    ``t_max_s`` (default the scenario's ``t_max``).
    """
    segment = scn.segments()[0]
    controller = OccMpcController(scn, segment, params)
    dt = scn.planner.dt
    n_steps = int(np.ceil((scn.planner.t_max if t_max_s is None else t_max_s) / dt - 1e-9))
    tol_m, tol_yaw = scn.planner.goal_tolerance
    goal = np.asarray(segment.goal, dtype=float)
    y = np.asarray(scn.start, dtype=float)
    states, inputs = [y], []
    for k in range(n_steps):
        if (np.linalg.norm(y[:3] - goal[:3]) <= tol_m
                and abs(float(wrap_angle(y[3] - goal[3]))) <= tol_yaw):
            break
        w = controller.velocity(k * dt, y)
        y = y + w * dt
        y[3] = float(wrap_angle(y[3]))
        states.append(y)
        inputs.append(w)
    return np.array(states), np.array(inputs).reshape(-1, 4), controller


def bench_solve_times(scn: Scenario, params: OccMpcParams = OccMpcParams(),
                      t_max_s: float = 30.0) -> dict:
    """OccMPC time per control step (one solve) over a closed-loop run of ``scn``.

    Returns ``{"median_ms", "p95_ms", "cpu_median_ms", "cpu_p95_ms", "n_solves", "horizon",
    "converged_share"}``: wall and process CPU time; the controller's construction (building
    the NLP) is not counted.
    """
    _, _, controller = closed_loop(scn, params, t_max_s)
    times_ms = np.asarray(controller.solve_times_s) * 1e3
    cpu_ms = np.asarray(controller.solve_cpu_times_s) * 1e3
    converged = [s in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
                 for s in controller.statuses]
    return {
        "median_ms": float(np.median(times_ms)),
        "p95_ms": float(np.percentile(times_ms, 95)),
        "cpu_median_ms": float(np.median(cpu_ms)),
        "cpu_p95_ms": float(np.percentile(cpu_ms, 95)),
        "n_solves": int(times_ms.size),
        "horizon": params.horizon,
        "converged_share": float(np.mean(converged)),
    }
