"""A viser client with no browser: a websocket speaking viser's wire format, for load tests.

It reports a camera (which is when viser counts a client as connected), answers the
playground's request for the page's query with ``query`` (what ``/?room=NAME`` would give),
keeps the names of the gizmos and the ids of the GUI controls it is sent, and can drag a gizmo
or set a control the way the page does. Messages from the server are decoded on a reader
thread (zstd-compressed msgpack, binary arrays left undecoded).

    python -m tests.browser.rawclient --port P --rooms 6 --per-room 4 --hz 10 --seconds 60

runs that many clients dragging an obstacle back and forth each (see :func:`drag_load`), and
``--followers 30`` one teacher dragging while 30 clients follow its room (:func:`follow_load`),
and prints a JSON summary; the load test and the benchmark run it in a process of its own, so that
decoding the server's messages does not compete with the server for the same interpreter.
"""

from __future__ import annotations

import argparse
import json
import math
import threading
import time
from collections import Counter

import msgspec.msgpack
import viser
import websockets.sync.client
import zstandard

#: The planned flight's node: a message naming it is a new plan drawn.
PATH_NODE = "/layers/trajectory/path"


def decode_frame(frame: bytes, decompressor: zstandard.ZstdDecompressor) -> list[dict]:
    """The messages of one server frame. ``decompressor``: the reading thread's own (zstandard's
    are not thread-safe: one shared by the reader threads of several clients can crash the process)."""
    inner_len = int.from_bytes(frame[:8], "little")
    compressed_len = int.from_bytes(frame[8:16], "little")
    inner = decompressor.decompress(frame[16 : 16 + compressed_len], max_output_size=inner_len)
    return list(msgspec.msgpack.decode(inner)["messages"])


class RawClient:
    """One websocket client of a viser server on 127.0.0.1 (see the module docstring)."""

    def __init__(self, port: int, query: str = "", watch: str | None = None, hold_query: bool = False):
        """``watch``: a scene node whose position updates (and the plan's path updates) are
        recorded with their arrival times, for :func:`follow_load`. ``hold_query``: the request
        for the page's query waits for :meth:`answer_query` (a page slow to answer)."""
        self.query = query
        self.watch = watch
        self.hold_query = hold_query
        self.held: list[str] = []
        self.socket = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=30
        )
        self.lock = threading.Lock()
        self.gizmos: dict[str, str] = {}
        self.controls: dict[str, str] = {}
        self.received = 0
        self.bytes = 0
        self.kinds: Counter[str] = Counter()
        self.log: list[tuple[str, str | None]] = []
        """Every message's type and the scene node it names, in order."""
        self.positions: list[tuple[float, tuple[float, float]]] = []
        self.paths: list[float] = []
        self.notes: list[tuple[str, str]] = []
        self.errors: list[str] = []
        self.closed = threading.Event()
        self._send_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.send(
            "ViewerCameraMessage",
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.0, -6.0, 4.0),
            fov=1.0,
            near=0.01,
            far=100.0,
            image_height=600,
            image_width=800,
            look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0),
        )

    def send(self, message_type: str, **fields) -> None:
        with self._send_lock:
            self.socket.send(msgspec.msgpack.encode({"type": message_type, **fields}))

    def _read(self) -> None:
        decompressor = zstandard.ZstdDecompressor()
        try:
            for frame in self.socket:
                with self.lock:
                    self.bytes += len(frame)
                for message in decode_frame(frame, decompressor):
                    self._handle(message)
        except websockets.exceptions.ConnectionClosedOK:
            pass
        except Exception as error:  # noqa: BLE001 - a test reads it from ``errors``
            self.errors.append(f"{type(error).__name__}: {error}")
        finally:
            self.closed.set()

    def _handle(self, message: dict) -> None:
        kind = message.get("type")
        with self.lock:
            self.received += 1
            self.kinds[str(kind)] += 1
            self.log.append((str(kind), message.get("name")))
            if self.watch is not None and message.get("name") == self.watch and kind == "SetPositionMessage":
                self.positions.append((time.monotonic(), (float(message["position"][0]), float(message["position"][1]))))
            elif message.get("name") == PATH_NODE:
                self.paths.append(time.monotonic())
            if kind == "TransformControlsMessage":
                self.gizmos[message["name"]] = message.get("owner", "")
            elif kind == "NotificationShowMessage":
                props = message.get("props") or {}
                self.notes.append((props.get("title", ""), props.get("body", "")))
            elif kind == "RemoveSceneNodeMessage":
                self.gizmos.pop(message.get("name"), None)
            elif kind == "GuiComponentMessage" or (isinstance(kind, str) and kind.startswith("Gui") and "props" in message):
                label = (message.get("props") or {}).get("label")
                if label:
                    self.controls[label] = message["uuid"]
        if kind == "LocalStorageGetItemRequestMessage":
            if self.hold_query:
                with self.lock:
                    self.held.append(message["request_uuid"])
            else:
                self.send("LocalStorageGetItemResponseMessage", value=self.query, error=None, request_uuid=message["request_uuid"])

    def answer_query(self) -> None:
        """Answer the requests for the page's query held so far."""
        with self.lock:
            held, self.held = self.held, []
        for request in held:
            self.send("LocalStorageGetItemResponseMessage", value=self.query, error=None, request_uuid=request)

    def has_gizmo(self, name: str) -> bool:
        with self.lock:
            return name in self.gizmos

    def drag(self, name: str, position, yaw_rad: float = 0.0, phase: str = "update") -> None:
        """Move gizmo ``name`` as a mouse drag does (``phase``: start, update or end)."""
        with self.lock:
            owner = self.gizmos.get(name, "")
        if phase == "start":
            self.send("TransformControlsDragStartMessage", name=name, owner=owner)
        half = 0.5 * yaw_rad
        self.send(
            "TransformControlsUpdateMessage",
            name=name,
            wxyz=(math.cos(half), 0.0, 0.0, math.sin(half)),
            position=tuple(float(v) for v in position),
            owner=owner,
        )
        if phase == "end":
            self.send("TransformControlsDragEndMessage", name=name, owner=owner)

    def set_control(self, label: str, value) -> None:
        """Set a GUI control's value (a slider moved, a box typed into, a button pressed)."""
        with self.lock:
            uuid = self.controls[label]
        self.send("GuiUpdateMessage", uuid=uuid, updates={"value": value})

    def close(self) -> None:
        self.socket.close()
        self._reader.join(10.0)


def wait_until(predicate, timeout_s: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def drag_load(port: int, rooms: int, per_room: int, hz: float, seconds: float, gizmo: str, origin, amplitude_m: float) -> dict:
    """``rooms x per_room`` clients, each dragging ``gizmo`` of its room at ``hz`` for ``seconds``:
    back and forth along y by ``amplitude_m`` around ``origin``, a release at the end. Returns
    what was sent (the last pose per room), what each received, and any error."""
    clients = [(f"load{r}", RawClient(port, f"?room=load{r}")) for r in range(rooms) for _ in range(per_room)]
    ready = all(wait_until(lambda c=c: c.has_gizmo(gizmo), 120.0) for _, c in clients)
    sent = {name: 0 for name, _ in clients}
    last = {}
    errors = [] if ready else [f"not every client received gizmo {gizmo}"]
    start = time.monotonic()
    period_s = 1.0 / hz
    tick = 0
    if ready:
        for _, client in clients:
            client.drag(gizmo, origin, phase="start")
        while time.monotonic() - start < seconds:
            for index, (room, client) in enumerate(clients):
                phase_rad = 2.0 * math.pi * (tick * period_s / 4.0 + index / len(clients))
                position = (origin[0], origin[1] + amplitude_m * math.sin(phase_rad), origin[2])
                try:
                    client.drag(gizmo, position)
                except websockets.exceptions.ConnectionClosed as error:
                    errors.append(f"{room}: {error}")
                    continue
                sent[room] += 1
                last[room] = position
            tick += 1
            time.sleep(max(0.0, start + tick * period_s - time.monotonic()))
        for room, client in clients:
            client.drag(gizmo, last[room], phase="end")
    time.sleep(1.0)
    for room, client in clients:
        errors.extend(f"{room}: {e}" for e in client.errors)
        client.close()
    return {
        "clients": len(clients),
        "sent": sent,
        "last": {room: list(pose) for room, pose in last.items()},
        "received": [client.received for _, client in clients],
        "bytes": [client.bytes for _, client in clients],
        "kinds": dict(sum((client.kinds for _, client in clients), Counter())),
        "errors": errors,
        "seconds": time.monotonic() - start,
    }


def follow_load(port: int, followers: int, hz: float, seconds: float, gizmo: str, origin, amplitude_m: float) -> dict:
    """One teacher in room ``class`` dragging ``gizmo`` at ``hz`` for ``seconds`` while
    ``followers`` clients follow that room. For each drag, the time until every follower had
    the object there (or at a later drag's pose: the server sends the newest pose, not every
    one), and until every follower had a plan drawn after that (a message naming the path);
    besides what each received."""
    teacher = RawClient(port, "?room=class")
    students = [RawClient(port, f"?room=s{i}&follow=class", watch=gizmo) for i in range(followers)]
    errors = []
    if not (wait_until(lambda: teacher.has_gizmo(gizmo), 120.0) and all(wait_until(lambda c=c: c.has_gizmo(gizmo), 120.0) for c in students)):
        errors.append(f"not every client received gizmo {gizmo}")
    sent: list[tuple[float, tuple[float, float]]] = []
    start = time.monotonic()
    period_s = 1.0 / hz
    tick = 0
    if not errors:
        teacher.drag(gizmo, origin, phase="start")
        while time.monotonic() - start < seconds:
            phase_rad = 2.0 * math.pi * tick * period_s / 4.0
            position = (origin[0], origin[1] + amplitude_m * math.sin(phase_rad) + 1e-6 * tick, origin[2])
            sent.append((time.monotonic(), (float(position[0]), float(position[1]))))
            teacher.drag(gizmo, position)
            tick += 1
            time.sleep(max(0.0, start + tick * period_s - time.monotonic()))
        teacher.drag(gizmo, sent[-1][1] + (origin[2],), phase="end")
    time.sleep(2.0)
    pose_s, plan_s, missing = [], [], 0
    order = {xy: k for k, (_, xy) in enumerate(sent)}
    for k, (t_sent, _) in enumerate(sent[:-5]):
        worst_pose, worst_plan = 0.0, 0.0
        for client in students:
            with client.lock:
                arrived = next((t for t, xy in client.positions if order.get(xy, -1) >= k), None)
                planned = None if arrived is None else next((t for t in client.paths if t >= arrived), None)
            if arrived is None or planned is None:
                missing += 1
                continue
            worst_pose = max(worst_pose, arrived - t_sent)
            worst_plan = max(worst_plan, planned - t_sent)
        pose_s.append(worst_pose)
        plan_s.append(worst_plan)
    for client in (teacher, *students):
        errors.extend(client.errors)
        client.close()
    return {
        "clients": 1 + len(students),
        "drags": len(sent),
        "every_follower_pose_s": pose_s,
        "every_follower_plan_s": plan_s,
        "missing": missing,
        "bytes": [client.bytes for client in students],
        "received": [client.received for client in students],
        "teacher_bytes": teacher.bytes,
        "kinds": dict(sum((client.kinds for client in students), Counter())),
        "errors": errors,
        "seconds": time.monotonic() - start,
    }


def watch_load(port: int, followers: int, room: str, seconds: float) -> dict:
    """``followers`` clients following ``room`` for ``seconds``, doing nothing but receive (a
    class watching a page that drags); what each received."""
    students = [RawClient(port, f"?room=w{i}&follow={room}") for i in range(followers)]
    time.sleep(seconds)
    errors = [e for client in students for e in client.errors]
    for client in students:
        client.close()
    return {"clients": len(students), "bytes": [c.bytes for c in students], "received": [c.received for c in students], "errors": errors}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--rooms", type=int, default=6)
    parser.add_argument("--per-room", type=int, default=4)
    parser.add_argument("--hz", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--gizmo", default="/objects/obstacle_crate", help="scene name of the gizmo every client drags")
    parser.add_argument("--origin", type=float, nargs=3, default=(0.0, 0.0, 0.0), help="the gizmo's pose to drag around")
    parser.add_argument("--amplitude", type=float, default=0.05, help="drag amplitude along y (m)")
    parser.add_argument("--followers", type=int, default=0, help="instead: one teacher and this many followers")
    parser.add_argument("--watch", default=None, help="with --followers: only follow this room, no teacher")
    args = parser.parse_args(argv)
    if args.followers and args.watch:
        result = watch_load(args.port, args.followers, args.watch, args.seconds)
    elif args.followers:
        result = follow_load(args.port, args.followers, args.hz, args.seconds, args.gizmo, args.origin, args.amplitude)
    else:
        result = drag_load(args.port, args.rooms, args.per_room, args.hz, args.seconds, args.gizmo, args.origin, args.amplitude)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
