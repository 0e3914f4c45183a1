"""The *Flight* folder (app/flight.py): uploads unpacked and refused, the review against the
room's plan, the flown path painted red over each loss, the onboard views, and the folder in a
real viser server driven by a browser-less client (uploads sent as the page sends them).

The flight is the room's plan flown perfectly with a yaw kick over a known second, as in
tests/test_review.py, whose bag and CSV writers these tests use.
"""

from __future__ import annotations

import io
import math
import threading
import uuid
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag2 import Writer  # noqa: E402

from tests.browser.rawclient import RawClient  # noqa: E402
from tests.browser.support import free_port  # noqa: E402
from tests.test_review import (  # noqa: E402
    EPOCH_S,
    KICK_RAD,
    KICK_S,
    PLAN_START_S,
    RATE_HZ,
    STORAGES,
    _pose,
    _stamp,
    level_quat,
    typestore,
    write_bag,
    write_csv,
)
from visplan.export import fit_trajectory  # noqa: E402
from visplan.review import LogError  # noqa: E402
from visplan.scenario import load_bundled_scenario, scenario_to_dict  # noqa: E402
from visplan.tags import tag_image  # noqa: E402
from visplan_app import flight  # noqa: E402
from visplan_app.flight import (  # noqa: E402
    FLOWN_RGB,
    LOST_RGB,
    UNCHECKED_RGB,
    FlightOptions,
    add_flight_folder,
    onboard_image,
    panel_message,
    read_log,
    review_upload,
    unpack_upload,
)
from visplan_app.plan import compute_plan  # noqa: E402
from visplan_app.server import wait_for  # noqa: E402


@pytest.fixture(scope="module")
def plan():
    return compute_plan(scenario_to_dict(load_bundled_scenario("fig6_fov45")), 0)


@pytest.fixture(scope="module")
def flown(plan):
    """The room's plan as exported and flown: ``(t_log (N,), state (N, 4))``, hovering before and
    after, the yaw kicked by ``KICK_RAD`` over ``KICK_S`` of the plan's flight."""
    fit = fit_trajectory(flight.plan_trajectory(plan))
    t_flight = np.arange(-PLAN_START_S, fit.poly.duration_s + 2.0, 1.0 / RATE_HZ)
    state = fit.poly.evaluate(np.clip(t_flight, 0.0, fit.poly.duration_s))
    state[(t_flight >= KICK_S[0]) & (t_flight < KICK_S[1]), 3] += KICK_RAD
    return EPOCH_S + PLAN_START_S + t_flight, state


@pytest.fixture(scope="module")
def bags(flown, tmp_path_factory):
    """The flight as a bag of each storage: ``{storage: bag folder}``."""
    t_log, state = flown
    root = tmp_path_factory.mktemp("bags")
    return {storage: write_bag(root / storage, t_log, state[:, :3], level_quat(state[:, 3]), storage=storage)
            for storage in STORAGES}


def zipped(files: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, content in files.items():
            archive.writestr(name, content)
    return out.getvalue()


def bag_files(folder: Path, under: str) -> dict[str, bytes]:
    return {f"{under}/{p.name}": p.read_bytes() for p in folder.iterdir()}


def test_every_kind_of_upload_reads_the_same_flight(bags, flown, tmp_path):
    t_log, state = flown
    csv_path = write_csv(tmp_path / "log.csv", t_log - EPOCH_S, state[:, :3], level_quat(state[:, 3]))
    uploads = {
        "flight.mcap": next(bags["mcap"].glob("*.mcap")).read_bytes(),
        "flight.db3": next(bags["sqlite3"].glob("*.db3")).read_bytes(),
        "bag.zip": zipped(bag_files(bags["sqlite3"], "rosbag2_2026_06_10")),
        "csv.zip": zipped({"logs/flight.csv": csv_path.read_bytes(), "__MACOSX/logs/._flight.csv": b"\0"}),
        "FLIGHT.CSV": csv_path.read_bytes(),
    }
    for name, content in uploads.items():
        folder = tmp_path / name
        folder.mkdir()
        log = read_log(unpack_upload(name, content, folder), FlightOptions())
        assert len(log.t_s) == len(t_log), name
        assert np.allclose(log.p_log, state[:, :3], atol=1e-9), name
        assert np.allclose(log.t_s, t_log - t_log[0], atol=1e-6), name


def test_the_review_paints_the_flown_path_red_exactly_over_the_loss(plan, bags, tmp_path):
    upload = unpack_upload("flight.mcap", next(bags["mcap"].glob("*.mcap")).read_bytes(), tmp_path)
    reviewed = review_upload(upload, FlightOptions(), plan)
    result = reviewed.review
    assert result.alignment is not None and abs(result.alignment.plan_start_s - PLAN_START_S) < 2e-3
    assert result.losses and all(b.start_s == pytest.approx(PLAN_START_S + KICK_S[0]) for b in result.losses)
    step_s = 1.0 / RATE_HZ
    # Each segment's time span along the flight, from where its ends lie on the flown path.
    flown_p = result.flown.state[:, :3]
    ends = [[int(np.argmin(np.linalg.norm(flown_p - p, axis=1))) for p in seg] for seg in reviewed.segments]
    t_ends = result.flown.t_s[np.array(ends)]
    red = np.all(reviewed.colors == np.array(LOST_RGB), axis=(1, 2))
    lost_from, lost_to = PLAN_START_S + KICK_S[0], PLAN_START_S + KICK_S[1]
    # Red from the sample before the loss's first to its first sample back in view, whatever the thinning.
    assert red.any()
    assert np.all(t_ends[red, 0] >= lost_from - step_s - 1e-6) and np.all(t_ends[red, 1] <= lost_to + 1e-6)
    assert t_ends[red, 0].min() <= lost_from + 1e-6 and t_ends[red, 1].max() >= lost_to - 1e-6
    # Elsewhere the checked flight is in view, and the hover before the plan's start is not checked.
    in_view = np.all(reviewed.colors == np.array(FLOWN_RGB), axis=(1, 2))
    unchecked = np.all(reviewed.colors == np.array(UNCHECKED_RGB), axis=(1, 2))
    assert int(red.sum() + in_view.sum() + unchecked.sum()) == len(reviewed.colors) and in_view.any() and unchecked.any()
    assert np.all((t_ends[unchecked, 0] < result.t_s[0] + 1e-6) | (t_ends[unchecked, 1] > result.t_s[-1] - 1e-6))
    text = flight.summary_text(reviewed)
    assert "visibility loss" in text and "the room's plan" in text and "fov_h" in text


def test_without_the_plan_the_scenario_alone_is_checked(plan, bags, tmp_path):
    upload = unpack_upload("flight.mcap", next(bags["mcap"].glob("*.mcap")).read_bytes(), tmp_path)
    reviewed = review_upload(upload, FlightOptions(compare_plan=False), plan)
    assert reviewed.review.alignment is None and "alone" in reviewed.against
    assert reviewed.review.losses


def _two_topic_bag(path: Path, t_log, state) -> Path:
    ts = typestore()
    msgtype = "geometry_msgs/msg/PoseStamped"
    with Writer(path, version=8) as writer:
        connections = [writer.add_connection(topic, msgtype, typestore=ts) for topic in ("/cf1/pose", "/cf2/pose")]
        for t, p, q in zip(t_log, state[:, :3], level_quat(state[:, 3])):
            for shift, connection in zip((0.0, 0.5), connections):
                header = ts.types["std_msgs/msg/Header"](_stamp(ts, t), "world")
                moved = np.asarray(p) + (shift, 0.0, 0.0)
                writer.write(connection, int(round(t * 1e9)), ts.serialize_cdr(ts.types[msgtype](header, _pose(ts, moved, q)),
                                                                                msgtype))
    return path


def test_a_log_of_several_pose_topics_offers_them_and_reads_the_one_chosen(flown, tmp_path):
    t_log, state = flown
    bag = _two_topic_bag(tmp_path / "two", t_log, state)
    upload = unpack_upload("two.zip", zipped(bag_files(bag, "two")), tmp_path / "up")
    offered: list[tuple[str, ...]] = []
    with pytest.raises(LogError, match="several pose topics"):
        read_log(upload, FlightOptions(), offered.append)
    assert offered == [("/cf1/pose (geometry_msgs/msg/PoseStamped)", "/cf2/pose (geometry_msgs/msg/PoseStamped)")]
    log = read_log(upload, FlightOptions(topic=offered[0][1]))
    assert np.allclose(log.p_log[:, 0], state[:, 0] + 0.5)
    with pytest.raises(LogError, match="not a pose topic") as refused:
        read_log(upload, FlightOptions(topic="/cf3/pose"))
    assert panel_message("two.zip", refused.value).startswith("two.zip: *Pose topic*: ")


def test_refusals_say_what_is_wrong_in_one_line(plan, flown, tmp_path, monkeypatch):
    t_log, state = flown

    def refused(name: str, content: bytes, options: FlightOptions | None = None) -> str:
        folder = tmp_path / uuid.uuid4().hex
        folder.mkdir()
        with pytest.raises(LogError) as error:
            review_upload(unpack_upload(name, content, folder), options or FlightOptions(), plan)
        return panel_message(name, error.value)

    assert "not a flight log" in refused("notes.txt", b"hello")
    assert "not a zip archive" in refused("flight.zip", b"PK no zip")
    assert "outside its folder" in refused("evil.zip", zipped({"../evil.csv": b"t,x\n"}))
    odom = write_bag(tmp_path / "odom", t_log, state[:, :3], level_quat(state[:, 3]), frame_id="odom")
    assert "*World frame*" in refused("odom.zip", zipped(bag_files(odom, "odom")))
    twice = {**bag_files(odom, "a"), **bag_files(odom, "b")}
    assert "holds 2 bags" in refused("two.zip", zipped(twice))
    assert "one bag folder" in refused("empty.zip", zipped({"readme.txt": b"no log"}))
    frames = {"bag/frames/1.png": b"", "bag/other/2.png": b""}
    assert "camera frames in 2 folders" in refused("frames.zip", zipped({**bag_files(odom, "bag"), **frames}))
    assert "*Time zero [s]*" in refused("odom.zip", zipped(bag_files(odom, "odom")),
                                        FlightOptions(world_frame="odom", time_zero_s=1e6))
    monkeypatch.setattr(flight, "MAX_UPLOAD_BYTES", 1000)
    assert "larger than the 0 MB" in refused("big.csv", b"t" * 2000)
    monkeypatch.setattr(flight, "MAX_UPLOAD_BYTES", 100_000_000)
    # A zip that inflates past the limit is refused whatever its members declare.
    monkeypatch.setattr(flight, "MAX_UNPACKED_BYTES", 50_000)
    assert "unpacks to more than" in refused("bomb.zip", zipped({"log.csv": b"0" * 100_000}))


def test_the_onboard_view_shows_the_real_frame_beside_with_its_tags_outlined(plan, bags, tmp_path):
    frames = {}
    tag = plan.scenario.pois[0].tag_id
    seen = cv2.copyMakeBorder(tag_image(tag, 8), 60, 60, 60, 60, cv2.BORDER_CONSTANT, value=255)
    ok, png = cv2.imencode(".png", seen)
    assert ok
    t_frame = EPOCH_S + PLAN_START_S + 1.0
    frames[f"bag/frames/{int(round(t_frame * 1e9))}.png"] = png.tobytes()
    upload = unpack_upload("flight.zip", zipped({**bag_files(bags["mcap"], "bag"), **frames}), tmp_path)
    assert upload.frames_dir is not None and upload.frames_dir.name == "frames"
    reviewed = review_upload(upload, FlightOptions(), plan)
    flown_t = reviewed.review.flown.t_s
    log_zero = reviewed.review.flown.time_zero_log_s
    k_near = int(np.argmin(np.abs(flown_t + log_zero - t_frame)))
    k_far = int(np.argmin(np.abs(flown_t + log_zero - (t_frame + 5.0))))
    detector = flight.tag_detector()
    near, far = onboard_image(reviewed, k_near, detector), onboard_image(reviewed, k_far, detector)
    width = plan.scenario.camera.width
    assert near.shape[1] > width + 100 and far.shape[1] == near.shape[1]

    def green(image: np.ndarray) -> int:
        return int(np.sum((image[..., 1] > 180) & (image[..., 0] < 100) & (image[..., 2] < 120)))

    # The frame's tag is found and outlined on the right; 5 s away no frame is shown there.
    assert green(near[:, width + 4:]) > 100
    assert green(far[:, width + 4:]) == 0


@pytest.fixture(scope="module")
def served():
    """A viser server and a browser-less client on it: ``(server, raw client, its ClientHandle)``."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    raw = RawClient(server.get_port())
    assert wait_for(lambda: len(server.get_clients()) == 1, 30.0)
    client = next(iter(server.get_clients().values()))
    yield server, raw, client
    raw.close()
    server.stop()


def send_upload(raw: RawClient, name: str, content: bytes, declared: int | None = None) -> None:
    """Upload a file to the *Load a flight* button as the page does: a start, then 512 KB parts."""
    with raw.lock:
        button = raw.controls["Load a flight"]
    transfer = str(uuid.uuid4())
    chunk = 512 * 1024
    parts = [content[i:i + chunk] for i in range(0, len(content), chunk)]
    raw.send("FileTransferStartUpload", source_component_uuid=button, transfer_uuid=transfer, filename=name,
             mime_type="", size_bytes=len(content) if declared is None else declared, part_count=len(parts))
    for index, part in enumerate(parts):
        raw.send("FileTransferPart", source_component_uuid=button, transfer_uuid=transfer, part_index=index,
                 content=part)


class Gate:
    """:func:`review_upload`, held back while ``closed`` for the uploads whose name starts with ``held``."""

    def __init__(self) -> None:
        self.open = threading.Event()
        self.started = threading.Event()

    def __call__(self, upload, options, plan, on_topics):
        if upload.name.startswith("held"):
            self.started.set()
            assert self.open.wait(30.0)
        return review_upload(upload, options, plan, on_topics)


def test_the_folder_reviews_an_upload_refuses_a_bad_one_and_keeps_what_it_showed(served, plan, bags, flown, tmp_path):
    server, raw, client = served
    gate = Gate()
    folder = flight.Flight(client, lambda: plan, reviewer=gate)
    try:
        assert wait_for(lambda: raw.controls.get("Load a flight") == folder.gui.upload._impl.uuid, 10.0)
        send_upload(raw, "flight.mcap", next(bags["mcap"].glob("*.mcap")).read_bytes())
        assert wait_for(lambda: folder.shown is not None, 30.0), folder.gui.status.content
        shown = folder.shown
        assert shown is not None and folder.path_node is not None and folder.path_node.name == "/flight/path"
        assert "visibility loss" in folder.gui.status.content
        assert folder.gui.time.disabled is False and folder.gui.time.min <= PLAN_START_S + KICK_S[0] <= folder.gui.time.max
        assert wait_for(lambda: folder.drone_node is not None, 10.0)

        # Scrubbing the log's own timeline moves the flown drone to the flown pose then.
        t_s = PLAN_START_S + 5.0
        raw.set_control("Flight log time [s]", t_s)
        k = int(np.searchsorted(shown.review.flown.t_s, t_s, side="right")) - 1
        target = shown.review.flown.state[k, :3]
        assert wait_for(lambda: np.allclose(folder.drone_node.position, target, atol=1e-6), 10.0)  # type: ignore[union-attr]

        # Not a log: said in the folder, the flight shown stays.
        send_upload(raw, "notes.txt", b"hello")
        assert wait_for(lambda: "⚠ notes.txt" in folder.gui.status.content, 10.0)
        assert "not a flight log" in folder.gui.status.content and "Still showing flight.mcap" in folder.gui.status.content
        assert folder.shown is shown and shown.upload.folder.is_dir()

        # Too large: refused from its declared size, before viser buffers a byte of it.
        send_upload(raw, "huge.mcap", b"x" * 10, declared=flight.MAX_UPLOAD_BYTES + 1)
        assert wait_for(lambda: "huge.mcap" in folder.gui.status.content, 10.0)
        assert "larger than" in folder.gui.status.content and not client.gui._current_file_upload_states
        assert folder.shown is shown

        # A newer upload supersedes one still under review: the older one is never shown.
        t_log, state = flown
        csv_path = write_csv(tmp_path / "log.csv", t_log - EPOCH_S, state[:, :3], level_quat(state[:, 3]))
        send_upload(raw, "held.csv", csv_path.read_bytes())
        assert gate.started.wait(30.0)
        send_upload(raw, "newer.db3", next(bags["sqlite3"].glob("*.db3")).read_bytes())
        assert wait_for(lambda: "Reviewing newer.db3" in folder.gui.status.content, 10.0)
        gate.open.set()
        assert wait_for(lambda: folder.shown is not shown and folder.reviews.idle(), 30.0)
        assert folder.shown is not None and folder.shown.upload.name == "newer.db3"
        assert not shown.upload.folder.exists()
        kept = folder.shown.upload.folder
    finally:
        folder.close()
    assert not kept.exists() and folder.shown is None


def test_a_choice_of_topic_waits_for_review(served, plan, flown, tmp_path):
    server, raw, client = served
    t_log, state = flown
    bag = _two_topic_bag(tmp_path / "two", t_log, state)
    folder = add_flight_folder(client, lambda: plan)
    try:
        assert wait_for(lambda: raw.controls.get("Load a flight") == folder.gui.upload._impl.uuid, 10.0)
        send_upload(raw, "two.zip", zipped(bag_files(bag, "two")))
        assert wait_for(lambda: "several pose topics" in folder.gui.status.content, 30.0)
        assert "press *Review*" in folder.gui.status.content and folder.shown is None
        assert len(folder.gui.topic.options) == 3 and folder.waiting is not None
        raw.set_control("Pose topic", folder.gui.topic.options[1])
        assert wait_for(lambda: folder.gui.topic.value == folder.gui.topic.options[1], 10.0)
        raw.set_control("Review", True)
        assert wait_for(lambda: folder.shown is not None, 30.0), folder.gui.status.content
        assert folder.shown is not None and folder.shown.review.flown.log.source.startswith("/cf1/pose")
        assert math.isclose(folder.shown.review.flown.state[0, 0], state[0, 0], abs_tol=1e-9)
    finally:
        folder.close()
