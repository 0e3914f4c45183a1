"""Flight review on logs written here with rosbags' own writer and as CSV: the readers, the frames,
the time alignment and the losses found, against the tests' independent checker.

The flight of these tests is the plan's own fitted flight (perfect tracking) with a yaw kick
injected over a known second, so the truth is known exactly; tests/test_review_flight.py
reviews flights flown by crazyflow.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

pytest.importorskip("rosbags")

from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from tests.checker import TOL, check_states  # noqa: E402
from visplan.cli import main  # noqa: E402
from visplan.export import FitOptions, fit_trajectory  # noqa: E402
from visplan.review import (  # noqa: E402
    VISIBILITY,
    ColumnMap,
    FlightLog,
    LogError,
    LogFrame,
    ReviewOptions,
    breaches,
    load_log,
    parse_column_map,
    read_camera_frames,
    review,
    to_scenario,
)
from visplan.scenario import load_bundled_scenario  # noqa: E402
from visplan.simulate import save_trajectory, simulate  # noqa: E402
from visplan.tags import tag_image  # noqa: E402

STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
EPOCH_S = 1_718_000_000.0
"""Log clock of the first sample (a ROS stamp)."""
RATE_HZ = 50.0
PLAN_START_S = 2.5
"""Seconds of hover at the plan's start before its flight, in the synthetic log."""
KICK_S = (6.0, 7.0)
"""Plan-flight seconds over which the synthetic flight's yaw is kicked by ``KICK_RAD``."""
KICK_RAD = math.radians(80.0)


def typestore():
    return get_typestore(Stores.ROS2_HUMBLE)


def _stamp(ts, t_s: float):
    sec = math.floor(t_s)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t_s - sec) * 1e9)) % 1_000_000_000)


def _pose(ts, p, q):
    T = ts.types
    return T["geometry_msgs/msg/Pose"](T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                       T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                                         w=float(q[3])))


def write_bag(path: Path, t_s: np.ndarray, p: np.ndarray, quat: np.ndarray, storage: str = "sqlite3",
              kind: str = "pose", frame_id: str = "world", topic: str = "/cf231/pose") -> Path:
    """A rosbag2 of poses as Crazyswarm2 records them: ``kind`` ``pose`` (PoseStamped on
    ``topic``), ``tf`` (TFMessage on /tf, world -> cf231 and a fixed cf231 -> cf231/camera),
    ``odometry`` (Odometry) or ``custom`` (a type defined here, stored in the bag)."""
    ts = typestore()
    T = ts.types
    if kind == "custom":
        ts.register(get_types_from_msg("std_msgs/Header header\ngeometry_msgs/Pose pose\nfloat32 battery_v",
                                       "lab_msgs/msg/BodyPose"))
        T = ts.types
    msgtype = {"pose": "geometry_msgs/msg/PoseStamped", "tf": "tf2_msgs/msg/TFMessage",
               "odometry": "nav_msgs/msg/Odometry", "custom": "lab_msgs/msg/BodyPose"}[kind]
    with Writer(path, version=8, storage_plugin=STORAGES[storage]) as writer:
        connection = writer.add_connection("/tf" if kind == "tf" else topic, msgtype, typestore=ts)
        for t, pk, qk in zip(t_s, p, quat):
            header = T["std_msgs/msg/Header"](_stamp(ts, t), frame_id)
            if kind == "pose":
                msg = T[msgtype](header, _pose(ts, pk, qk))
            elif kind == "custom":
                msg = T[msgtype](header, _pose(ts, pk, qk), 3.9)
            elif kind == "odometry":
                cov = np.zeros(36)
                twist = T["geometry_msgs/msg/TwistWithCovariance"](
                    T["geometry_msgs/msg/Twist"](T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                                 T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)), cov)
                msg = T[msgtype](header, "cf231", T["geometry_msgs/msg/PoseWithCovariance"](_pose(ts, pk, qk), cov),
                                 twist)
            else:
                def transform(parent, child, xyz, q, t=t):
                    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
                    return T["geometry_msgs/msg/TransformStamped"](
                        T["std_msgs/msg/Header"](_stamp(ts, t), parent), child,
                        T["geometry_msgs/msg/Transform"](V(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                                                         Q(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))

                msg = T[msgtype]([transform(frame_id, "cf231", pk, qk),
                                  transform("cf231", "cf231/camera", (0.01, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))])
            writer.write(connection, int(round(t * 1e9)), ts.serialize_cdr(msg, msgtype))
    return path


def write_csv(path: Path, t_s: np.ndarray, p: np.ndarray, quat: np.ndarray | None = None,
              yaw: np.ndarray | None = None, columns: ColumnMap | None = None, t_scale: float = 1.0,
              yaw_scale: float = 1.0) -> Path:
    keys = ["t", "x", "y", "z", *(("qx", "qy", "qz", "qw") if quat is not None else ("yaw",))]
    columns = columns or ColumnMap()
    with path.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow([getattr(columns, k) for k in keys])
        for k in range(len(t_s)):
            tail = list(quat[k]) if quat is not None else [float(yaw[k]) * yaw_scale] if yaw is not None else []
            out.writerow([repr(float(t_s[k] * t_scale)), *(repr(float(v)) for v in p[k]), *(repr(float(v)) for v in tail)])
    return path


def level_quat(yaw: np.ndarray) -> np.ndarray:
    return np.column_stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(0.5 * yaw), np.cos(0.5 * yaw)])


@pytest.fixture(scope="module")
def plan():
    return simulate(load_bundled_scenario("fig6_fov45"))


@pytest.fixture(scope="module")
def synthetic(plan):
    """The plan's fitted flight as a log (``t_log (N,)``, ``state (N, 4)`` in the scenario's
    frame), hovering ``PLAN_START_S`` before it and 2 s after, yaw kicked over ``KICK_S``."""
    fit = fit_trajectory(plan)
    t_flight = np.arange(-PLAN_START_S, fit.poly.duration_s + 2.0, 1.0 / RATE_HZ)
    state = fit.poly.evaluate(np.clip(t_flight, 0.0, fit.poly.duration_s))
    kicked = (t_flight >= KICK_S[0]) & (t_flight < KICK_S[1])
    state[kicked, 3] += KICK_RAD
    return EPOCH_S + PLAN_START_S + t_flight, state, fit


def truth_losses(scn, t_s, state, active):
    """``{(poi, constraint): [start times]}`` of the level camera's losses, from the checker."""
    result = check_states(scn, state, active)
    found: dict[tuple[str, str], list[float]] = {}
    for name in ("fov_h", "fov_v", "front", "occlusion"):
        for j, poi in enumerate(result.poi_ids):
            bad = result.per_poi[name][:, j] > TOL
            starts = np.flatnonzero(bad & ~np.concatenate([[False], bad[:-1]]))
            if starts.size:
                found[(poi, f"{name}_level" if name != "occlusion" else name)] = [float(t_s[k]) for k in starts]
    return found


def test_the_plans_own_flight_with_a_yaw_kick_is_aligned_and_its_loss_found(plan, synthetic, tmp_path):
    t_log, state, fit = synthetic
    bag = write_bag(tmp_path / "bag", t_log, state[:, :3], level_quat(state[:, 3]))
    result = review(load_log(bag), plan.scenario, plan)
    assert result.alignment is not None and result.flown.time_zero_how.startswith("the log's first sample")
    assert abs(result.alignment.plan_start_s - PLAN_START_S) < 2e-3
    assert result.tracking["max_m"] < 0.01
    truth = truth_losses(plan.scenario, result.t_s, result.state, result.active_pois)
    assert truth, "the kick must take the PoI out of view"
    level = {(b.poi, b.constraint): b for b in result.losses if b.constraint.endswith("_level") or
             b.constraint == "occlusion"}
    assert set(level) == set(truth)
    for key, starts in truth.items():
        assert [level[key].start_s] == starts
        assert abs(level[key].start_s - (PLAN_START_S + KICK_S[0])) <= 1.0 / RATE_HZ + 1e-6
        assert abs(level[key].end_s - (PLAN_START_S + KICK_S[1])) <= 1.0 / RATE_HZ + 1e-6
    # The attitude is level: the tilted camera sees what the level one sees.
    level_losses = {(b.poi, b.constraint.removesuffix("_level"), b.start_s) for b in result.losses
                    if b.constraint.endswith("_level")}
    assert level_losses == {(b.poi, b.constraint, b.start_s) for b in result.losses
                            if b.constraint in ("fov_h", "fov_v", "front")}
    assert {b.constraint for b in result.losses} >= {"fov_h", "fov_h_level"}


def test_a_clean_flight_stays_in_view_and_the_cli_says_so(plan, synthetic, tmp_path, capsys):
    t_log, state, fit = synthetic
    clean = state.copy()
    clean[:, 3] = fit.poly.evaluate(np.clip(t_log - EPOCH_S - PLAN_START_S, 0.0, fit.poly.duration_s))[:, 3]
    bag = write_bag(tmp_path / "bag", t_log, clean[:, :3], level_quat(clean[:, 3]), storage="mcap")
    plan_path = save_trajectory(plan, tmp_path / "plan.json")
    scn_path = tmp_path / "scn.json"
    scn_path.write_text(json.dumps(plan.to_json()["scenario"]))
    code = main(["review", str(bag), "--scenario", str(scn_path), "--plan", str(plan_path), "--out",
                 str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "every watched PoI stayed in view" in out
    text = (tmp_path / "out" / "review.md").read_text()
    assert "Every watched PoI stayed in view" in text
    for figure in ("top_view.png", "margins.png", "tracking.png"):
        assert cv2.imread(str(tmp_path / "out" / figure)) is not None
        assert f"]({figure})" in text


@pytest.mark.parametrize("kind", ["pose", "tf", "odometry", "custom"])
@pytest.mark.parametrize("storage", list(STORAGES))
def test_every_message_kind_and_storage_reads_the_same_poses(synthetic, tmp_path, kind, storage):
    t_log, state, _ = synthetic
    quat = level_quat(state[:, 3])
    child = "cf231" if kind == "tf" else None
    log = load_log(write_bag(tmp_path / "bag", t_log, state[:, :3], quat, storage=storage, kind=kind),
                   child_frame=child)
    # Times from the first stamp, kept to the nanosecond.
    assert log.t_s[0] == 0.0 and log.origin_s == pytest.approx(t_log[0], abs=1e-6)
    np.testing.assert_allclose(log.t_s, t_log - t_log[0], atol=1e-6)
    np.testing.assert_allclose(log.p_log, state[:, :3], atol=1e-12)
    np.testing.assert_allclose(np.cos(log.yaw_rad - state[:, 3]), 1.0, atol=1e-12)
    assert log.frame_id == "world" and log.quat_xyzw is not None
    # The storage file alone (an upload, a file copied off the vehicle's computer) reads as its bag.
    suffix = ".mcap" if storage == "mcap" else ".db3"
    alone = tmp_path / f"alone{suffix}"
    alone.write_bytes(next((tmp_path / "bag").glob(f"*{suffix}")).read_bytes())
    np.testing.assert_array_equal(load_log(alone, child_frame=child).p_log, log.p_log)


def test_the_default_topic_is_found_and_ambiguity_refused(synthetic, tmp_path):
    t_log, state, _ = synthetic
    quat = level_quat(state[:, 3])
    tf = load_log(write_bag(tmp_path / "tf", t_log, state[:, :3], quat, kind="tf"))
    assert tf.source.startswith("/tf child frame 'cf231'")
    with pytest.raises(LogError, match="/tf moves no frame 'cf7'"):
        load_log(tmp_path / "tf", child_frame="cf7")
    two = tmp_path / "two"
    ts = typestore()
    T = ts.types
    with Writer(two, version=8) as writer:
        for topic in ("/cf1/pose", "/cf2/pose"):
            c = writer.add_connection(topic, "geometry_msgs/msg/PoseStamped", typestore=ts)
            for k in range(3):
                msg = T["geometry_msgs/msg/PoseStamped"](T["std_msgs/msg/Header"](_stamp(ts, k), "world"),
                                                         _pose(ts, state[k, :3], quat[k]))
                writer.write(c, k * 10**9, ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
    with pytest.raises(LogError, match=r"several pose topics: /cf1/pose .*, /cf2/pose"):
        load_log(two)
    assert load_log(two, topic="/cf2/pose").source.startswith("/cf2/pose")
    with pytest.raises(LogError, match="no topic '/cf3/pose'"):
        load_log(two, topic="/cf3/pose")


def _run_cli(capsys, *argv) -> tuple[int, str]:
    code = main(["review", *map(str, argv)])
    return code, capsys.readouterr().err


def test_a_bag_in_the_wrong_frame_or_without_a_pose_is_refused_in_one_line(plan, synthetic, tmp_path, capsys):
    t_log, state, _ = synthetic
    scn = tmp_path / "scn.json"
    scn.write_text(json.dumps(plan.to_json()["scenario"]))
    quat = level_quat(state[:, 3])
    odom = write_bag(tmp_path / "odom", t_log, state[:, :3], quat, frame_id="odom")
    code, err = _run_cli(capsys, odom, "--scenario", scn, "--out", tmp_path / "o1")
    assert code == 2 and err.count("\n") == 1 and "'odom'" in err and "--log-frame" in err
    # The log's frame named, it is accepted.
    assert _run_cli(capsys, odom, "--scenario", scn, "--out", tmp_path / "o1", "--log-frame", "odom")[0] == 1
    code, err = _run_cli(capsys, write_bag(tmp_path / "tf", t_log, state[:, :3], quat, kind="tf", frame_id="map"),
                         "--scenario", scn, "--out", tmp_path / "o2")
    assert code == 2 and err.count("\n") == 1 and "'map'" in err
    shifted = write_bag(tmp_path / "far", t_log, state[:, :3] + [6.0, 0.0, 0.0], quat)
    code, err = _run_cli(capsys, shifted, "--scenario", scn, "--out", tmp_path / "o3")
    assert code == 2 and err.count("\n") == 1 and "outside the scenario's workspace" in err
    # Stated by --offset, the same log is reviewed.
    assert _run_cli(capsys, shifted, "--scenario", scn, "--out", tmp_path / "o3", "--offset", "-6", "0", "0")[0] == 1
    ts = typestore()
    none = tmp_path / "none"
    with Writer(none, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        c = writer.add_connection("/rosout_text", "std_msgs/msg/String", typestore=ts)
        writer.write(c, 1, ts.serialize_cdr(ts.types["std_msgs/msg/String"]("taking off"), "std_msgs/msg/String"))
    code, err = _run_cli(capsys, none, "--scenario", scn, "--out", tmp_path / "o4")
    assert code == 2 and err.count("\n") == 1 and "no pose topic" in err
    code, err = _run_cli(capsys, tmp_path / "missing", "--scenario", scn, "--out", tmp_path / "o5")
    assert code == 2 and err.count("\n") == 1 and "no such file" in err


def test_a_yaw_rotated_frame_stated_with_offset_and_yaw_gives_the_same_review(plan, synthetic, tmp_path):
    t_log, state, _ = synthetic
    yaw_rad, offset = math.radians(30.0), np.array([0.4, -0.3, 0.0])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p_log = (state[:, :3] - offset) @ R  # p_scn = R p_log + offset
    bag = write_bag(tmp_path / "bag", t_log, p_log, level_quat(state[:, 3] - yaw_rad))
    rotated = review(load_log(bag), plan.scenario, plan, LogFrame(tuple(offset), yaw_rad))
    straight = review(load_log(write_bag(tmp_path / "ref", t_log, state[:, :3], level_quat(state[:, 3]))),
                      plan.scenario, plan)
    assert [(b.poi, b.constraint, b.start_s) for b in rotated.losses] == \
        [(b.poi, b.constraint, b.start_s) for b in straight.losses]
    np.testing.assert_allclose(rotated.state[:, :3], straight.state[:, :3], atol=1e-9)


def test_csv_logs_with_a_column_map_read_as_the_bag(plan, synthetic, tmp_path):
    t_log, state, _ = synthetic
    quat = level_quat(state[:, 3])
    bag = review(load_log(write_bag(tmp_path / "bag", t_log, state[:, :3], quat)), plan.scenario, plan)
    plain = review(load_log(write_csv(tmp_path / "q.csv", t_log, state[:, :3], quat=quat)), plan.scenario, plan)
    cflib = parse_column_map("cflib")
    # cflib's logging: ms since boot, the estimator's yaw in degrees, no quaternion.
    yaw_only = load_log(write_csv(tmp_path / "cf.csv", t_log - EPOCH_S, state[:, :3], yaw=state[:, 3], columns=cflib,
                                  t_scale=1000.0, yaw_scale=180.0 / math.pi), columns=cflib)
    assert yaw_only.quat_xyzw is None
    level = review(yaw_only, plan.scenario, plan)
    assert [(b.poi, b.constraint, b.start_s) for b in plain.losses] == \
        [(b.poi, b.constraint, b.start_s) for b in bag.losses]
    # Without the attitude only the level camera is checked, and it loses the PoI as before.
    assert {b.constraint for b in level.losses} <= {"fov_h_level", "fov_v_level", "front_level", "occlusion"}
    assert [(b.poi, b.constraint, round(b.start_s, 6)) for b in level.losses] == \
        [(b.poi, b.constraint, round(b.start_s, 6)) for b in bag.losses if b.constraint in level.margins]


def test_csv_mistakes_are_named(tmp_path):
    path = tmp_path / "f.csv"
    path.write_text("time,x,y,z,yaw\n0,0,0,1,0\n")
    with pytest.raises(LogError, match=r"no column t='t' .*map them with --columns"):
        load_log(path)
    path.write_text("t,x,y,z,yaw\n0,0,0,1,0\n\n0.1,0,zero,1,0\n")
    with pytest.raises(LogError, match=r"row 4, column 'y': not a number: 'zero'"):
        load_log(path)
    path.write_text("t,x,y,z,yaw\n0,0,0,1,0\n0.1,0,0.1,1,0\n\n")
    assert len(load_log(path).t_s) == 2
    with pytest.raises(LogError, match="unknown preset 'px4'"):
        parse_column_map("px4")
    with pytest.raises(LogError, match="expected key=column"):
        parse_column_map("t=time,speed=v")
    with pytest.raises(LogError, match="time_unit must be one of"):
        parse_column_map("time_unit=min")
    assert parse_column_map("cflib,t=time") == ColumnMap(**{**parse_column_map("cflib").__dict__, "t": "time"})


def test_time_zero_is_the_take_off_or_given(plan, synthetic):
    t_log, state, _ = synthetic
    ground = np.arange(30) / RATE_HZ
    floor = plan.scenario.workspace.floor
    on_floor = np.column_stack([np.full((30, 2), state[0, :2]), np.full(30, floor + 0.02)])
    t_all = np.concatenate([t_log[0] - 1.0 + ground, t_log])
    p = np.concatenate([on_floor, state[:, :3]])
    log = FlightLog(t_all, p, np.concatenate([np.full(30, state[0, 3]), state[:, 3]]), None, "test", None)
    flown = to_scenario(log, plan.scenario)
    assert flown.time_zero_log_s == t_log[0] and flown.time_zero_how.startswith("the take-off")
    given = to_scenario(log, plan.scenario, LogFrame(time_zero_s=0.5))
    assert given.t_s[0] == -0.5
    with pytest.raises(LogError, match="beyond the log's end"):
        to_scenario(log, plan.scenario, LogFrame(time_zero_s=1e4))
    # The review's times follow time zero: 0.5 s after the log's start is 0.5 s before the take-off.
    a = review(log, plan.scenario, plan)
    b = review(log, plan.scenario, plan, LogFrame(time_zero_s=0.5))
    assert a.losses and [x.start_s + 0.5 for x in a.losses] == pytest.approx([x.start_s for x in b.losses])


def test_the_plan_start_given_and_a_wrong_plan_refused(plan, synthetic):
    t_log, state, _ = synthetic
    log = FlightLog(t_log, state[:, :3], state[:, 3], None, "test", None)
    given = review(log, plan.scenario, plan, options=ReviewOptions(plan_start_s=PLAN_START_S))
    assert given.alignment is not None and given.alignment.how == "given" and given.alignment.rms_m < 1e-6
    reversed_log = FlightLog(t_log, state[::-1, :3].copy(), state[::-1, 3].copy(), None, "test", None)
    with pytest.raises(LogError, match="from the plan at the best time shift"):
        review(reversed_log, plan.scenario, plan)


def test_without_a_plan_the_scenario_gives_the_window(plan, synthetic):
    t_log, state, _ = synthetic
    log = FlightLog(t_log, state[:, :3], state[:, 3], None, "test", None)
    alone = review(log, plan.scenario)
    assert alone.reference is None and alone.tracking == {}
    assert alone.window_how == "from the first sample at the scenario's start to the last at its goal"
    with_plan = review(log, plan.scenario, plan)
    assert [(b.poi, b.constraint, b.start_s) for b in alone.losses] == \
        [(b.poi, b.constraint, b.start_s) for b in with_plan.losses]


def test_without_a_plan_a_missions_legs_are_watched_in_turn():
    plan = simulate(load_bundled_scenario("hw1_waypoints"))
    fit = fit_trajectory(plan)
    t_s = np.arange(0.0, fit.poly.duration_s + 2.0, 1.0 / RATE_HZ)
    state = fit.poly.evaluate(np.clip(t_s, 0.0, fit.poly.duration_s))
    log = FlightLog(t_s, state[:, :3], state[:, 3], None, "test", None)
    alone, planned = review(log, plan.scenario), review(log, plan.scenario, plan)
    legs = [tuple(seg.pois) for seg in plan.scenario.mission]

    def switches(active) -> list[tuple[str, ...]]:
        return [a for k, a in enumerate(active) if k == 0 or a != active[k - 1]]

    assert switches(alone.active_pois) == legs
    assert switches(planned.active_pois) == legs
    # Each leg ends when the flight comes within the goal tolerance of its goal: during the fit's
    # last ramp to rest before the plan's own switch, so within one ramp of it.
    changed_alone = [alone.t_s[k] for k in range(1, len(alone.t_s)) if alone.active_pois[k] != alone.active_pois[k - 1]]
    changed_plan = [planned.t_s[k] for k in range(1, len(planned.t_s))
                    if planned.active_pois[k] != planned.active_pois[k - 1]]
    assert np.all(np.abs(np.array(changed_alone) - changed_plan) <= FitOptions().ramp_s)


def test_camera_frames_are_matched_to_each_loss_with_the_tags_found(plan, synthetic, tmp_path):
    t_log, state, _ = synthetic
    frames = tmp_path / "frames"
    frames.mkdir()
    tag = plan.scenario.pois[0].tag_id
    seen = cv2.copyMakeBorder(tag_image(tag, 8), 60, 60, 60, 60, cv2.BORDER_CONSTANT, value=255)
    blank = np.full_like(seen, 128)
    kick = EPOCH_S + PLAN_START_S + KICK_S[0]
    cv2.imwrite(str(frames / f"{int(round((kick - 1.0) * 1e9))}.png"), seen)
    cv2.imwrite(str(frames / f"{kick + 0.01:.3f}.png"), blank)
    assert [f.path.suffix for f in read_camera_frames(frames)] == [".png", ".png"]
    log = load_log(write_bag(tmp_path / "bag", t_log, state[:, :3], level_quat(state[:, 3])), frames_dir=frames)
    from visplan.review import write_review

    out = tmp_path / "out"
    out.mkdir()
    text = write_review(review(log, plan.scenario, plan), out).read_text()
    assert f"{kick + 0.01:.3f}.png" in text and "no tag (its tag not seen)" in text
    (frames / "notes.png").write_bytes(b"")
    with pytest.raises(LogError, match="a frame's name must be its time"):
        read_camera_frames(frames)


@given(st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=60))
def test_breaches_cover_exactly_the_samples_that_break(values):
    margin = np.array(values)
    t_s = np.arange(len(margin)) * 0.1
    found = breaches(t_s, margin, "fov_h", "tag0")
    covered = np.zeros(len(margin), dtype=bool)
    for b in found:
        rows = (t_s >= b.start_s - 1e-12) & (t_s < b.end_s - 1e-12) | (b.ongoing & (t_s >= b.start_s - 1e-12))
        assert np.all(margin[rows] > TOL)
        assert b.worst_margin_m == margin[rows].max()
        covered |= rows
    np.testing.assert_array_equal(covered, margin > TOL)


@given(st.floats(-math.pi, math.pi), st.tuples(*(st.floats(-3.0, 3.0),) * 3), st.floats(-math.pi, math.pi),
       st.floats(-0.6, 0.6), st.floats(-0.6, 0.6))
def test_the_frame_map_moves_positions_yaw_and_attitude_alike(yaw_rad, offset, body_yaw, roll, pitch):
    scn = load_bundled_scenario("fig6_fov45")
    # A body attitude (z-y-x Euler angles), as a quaternion x, y, z, w.
    cr, sr, cp, sp, cy, sy = (f(0.5 * a) for a in (roll, pitch, body_yaw) for f in (math.cos, math.sin))
    q = np.array([[sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                   cr * cp * cy + sr * sp * sy]] * 2)
    p_scn = np.array([[0.1, 0.2, 1.0], [0.3, -0.2, 1.1]])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R_scn_log = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p_log = (p_scn - np.asarray(offset)) @ R_scn_log
    log = FlightLog(np.array([0.0, 0.1]), p_log, np.full(2, body_yaw), q, "test", None)
    flown = to_scenario(log, scn, LogFrame(tuple(offset), yaw_rad, time_zero_s=0.0))
    np.testing.assert_allclose(flown.state[:, :3], p_scn, atol=1e-12)
    assert flown.quat_xyzw is not None
    from visplan.review.logs import yaw_of

    np.testing.assert_allclose(np.cos(yaw_of(flown.quat_xyzw) - flown.state[:, 3]), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.cos(flown.state[:, 3] - body_yaw - yaw_rad), 1.0, atol=1e-9)


def test_every_visibility_margin_is_named_in_the_report():
    from visplan.review.report import CONSTRAINT_WORDS

    assert set(VISIBILITY) <= set(CONSTRAINT_WORDS)
