"""Every use of viser beyond its public API, in one place (viser's version is pinned to the
range these were tested with, in pyproject.toml).

viser 1.1 has no public way to: close a websocket in its handshake (an origin check), know
whether a connection is still live, run a script in the page, reach ``localStorage`` outside
its ``client.local_storage`` namespace, check a page's GUI updates before its handlers cast
them, or wait for the callbacks it runs on its thread pool.
"""

from __future__ import annotations

import copy
import functools
import hashlib
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
from viser import _messages as viser_messages
from viser.infra._messages import is_binary_placeholder

#: viser's client prefixes the keys of ``client.local_storage`` with this.
_VISER_STORAGE_PREFIX = "viser-user:"


def _fits(current: Any, value: Any) -> bool:
    """Whether viser can take ``value`` for a control property holding ``current``: it casts
    a value to the current one's type (a tuple element by element) and lets the error out."""
    try:
        if isinstance(current, tuple):
            if not isinstance(value, list | tuple) or len(value) != len(current):
                return False
            for old, new in zip(current, value, strict=True):
                type(old)(new)
        elif isinstance(current, bool | int | float | str):
            if isinstance(value, dict | list | tuple) or value is None:
                return False
            type(current)(value)
        else:
            return isinstance(value, type(current))
    except (TypeError, ValueError, OverflowError):
        return False
    return True


def guard_gui_updates(interface) -> None:
    """Let through to viser only GUI updates it can take: a page (or any program on the
    websocket) may send a control a value of any type or a property it does not have, and
    viser's handler raises on it, a traceback in the log per message. Idempotent."""
    handlers = interface._incoming_handlers.get(viser_messages.GuiUpdateMessage, [])
    for i, handler in enumerate(handlers):
        gui: Any = getattr(handler, "__self__", None)
        if getattr(handler, "guarded", False) or not hasattr(gui, "_gui_input_handle_from_uuid"):
            continue

        async def checked(client_id, message, handler=handler, gui=gui) -> None:
            control = gui._gui_input_handle_from_uuid.get(message.uuid)
            fits = control is None or all(
                isinstance(name, str) and hasattr(control._impl, name) and _fits(getattr(control._impl, name), value)
                for name, value in message.updates.items())
            if fits:
                await handler(client_id, message)

        checked.guarded = True  # type: ignore[attr-defined]
        handlers[i] = checked


def guard_server(server: viser.ViserServer) -> None:
    """:func:`guard_gui_updates` on the server's websocket, for every page."""
    guard_gui_updates(server._websock_server)


def guard_client(client: viser.ClientHandle) -> None:
    """:func:`guard_gui_updates` on one page's connection."""
    guard_gui_updates(client._websock_connection)


def on_handshake(
    server: viser.ViserServer, opened: Callable[[int], Awaitable[None]], closed: Callable[[int], Awaitable[None]]
) -> None:
    """Call ``opened(client_id)`` when a websocket opens, before its first message is read, and
    ``closed(client_id)`` when it closes (viser has no hook in the handshake itself)."""

    async def on_open(connection) -> None:
        await opened(connection.client_id)

    async def on_close(connection) -> None:
        await closed(connection.client_id)

    server._websock_server.on_client_connect(on_open)
    server._websock_server.on_client_disconnect(on_close)


def handshake_headers(server: viser.ViserServer, client_id: int) -> Any | None:
    """The HTTP headers of a live websocket's handshake (``get_all(name)``), or ``None``."""
    raw = server._websock_server._live_connections.get(client_id)
    return None if raw is None or raw.request is None else raw.request.headers


async def close_connection(server: viser.ViserServer, client_id: int, code: int, reason: str) -> None:
    """Close a live websocket with a close code and reason."""
    raw = server._websock_server._live_connections.get(client_id)
    if raw is not None:
        await raw.close(code, reason)


def is_live(server: viser.ViserServer, client_id: int) -> bool:
    """Whether the websocket of ``client_id`` is still open."""
    return client_id in server._websock_server._live_connections


def run_script(client: viser.ClientHandle, source: str) -> None:
    """Run JavaScript in the page (RunJavascriptMessage is what viser's own GUI code sends to
    load plotly there)."""
    client._websock_connection.queue_message(viser_messages.RunJavascriptMessage(source=source))


def storage_key(key: str) -> str:
    """The ``localStorage`` key under which ``client.local_storage`` finds ``key``."""
    return _VISER_STORAGE_PREFIX + key


def wait_for_callbacks(server: viser.ViserServer) -> None:
    """Wait for the callbacks viser runs on its thread pool (``stop()`` does not)."""
    server._thread_executor.shutdown(wait=True)


# ------------------------------------------------------------------ shared scene nodes
# A room's layers are the same in every browser of the room: their messages are built once
# (``Node``) and each browser's ``SceneFeed`` sends them, stamped with that browser's scope,
# updating a node it has in place and skipping one it has as it is. viser's SceneApi builds,
# validates and copies a node's arrays per browser and per add; its handles hold per-browser
# state the feed does not need.


def _placed(value: Any, offset: int) -> Any:
    """``value`` (a serializable dict) with its binary placeholders' indices moved by ``offset``."""
    if is_binary_placeholder(value):
        return {**value, "__binary_index": value["__binary_index"] + offset}
    if isinstance(value, dict):
        return {key: _placed(item, offset) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_placed(item, offset) for item in value]
    return value


def _encode_once(message: Any) -> Any:
    """``message`` turned into a template whose wire form is computed here, once: each browser's
    copy (``copy.copy``, its own ``owner``) hands viser's sender that form, placed in the batch
    it goes out in, instead of walking the message's properties again per browser."""
    buffers: list[memoryview] = []
    fields = message.as_serializable_dict(buffers)
    message.__class__ = _encoded_class(type(message))
    message.__dict__["_wire"] = (fields, tuple(buffers))
    return message


@functools.cache
def _encoded_class(base: type) -> type:
    def as_serializable_dict(self, binary_buffers: list[memoryview] | None = None) -> dict[str, Any]:
        if binary_buffers is None:
            return base.as_serializable_dict(self, binary_buffers)
        fields, buffers = self.__dict__["_wire"]
        out = _placed(fields, len(binary_buffers)) if buffers and binary_buffers else dict(fields)
        binary_buffers.extend(buffers)
        out["owner"] = self.owner
        return out

    # A name starting with "_" keeps it out of viser's registry of message types by name; the
    # wire form names the base type.
    return type(f"_Encoded{base.__name__}", (base,), {"as_serializable_dict": as_serializable_dict, "__module__": __name__})


def _frozen(array: np.ndarray) -> np.ndarray:
    # A node's arrays go to many browsers' queues by reference: nothing may change them later.
    array.flags.writeable = False
    return array


def _token(value: Any) -> Any:
    # What a property is compared by: an array by its content's digest (two plans of one
    # geometry build equal arrays anew; hashing them once per room beats sending them to every
    # browser), anything else by value.
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, hashlib.blake2b(value.tobytes(), digest_size=16).digest())
    return value


@dataclass(frozen=True, eq=False)
class Node:
    """A scene node's content, built once for every browser that shows it: the message that
    creates it (a template, never queued itself: each browser's copy carries its own scope),
    whether it is shown, and a token per property to tell a changed one."""

    message: Any
    visible: bool = True
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where it sits in its parent's frame (m)."""
    tokens: dict[str, Any] = field(init=False)

    _updates: dict[frozenset[str], Any] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tokens", {key: _token(value) for key, value in vars(self.message.props).items()})
        _encode_once(self.message)

    def update(self, keys: frozenset[str]) -> Any:
        """The message that sets the properties ``keys`` to this node's (encoded once, shared by
        every browser that lacks just those)."""
        message = self._updates.get(keys)
        if message is None:
            message = _encode_once(viser_messages.SceneNodeUpdateMessage(self.name, {key: self.props[key] for key in keys}))
            self._updates[keys] = message
        return message

    @property
    def name(self) -> str:
        return self.message.name

    @property
    def props(self) -> dict[str, Any]:
        return vars(self.message.props)


def line_segments(
    name: str, points: np.ndarray, colors, thickness: float, thickness_units: str = "world", visible: bool = True
) -> Node:
    """Segments ``points`` ``(N, 2, 3)`` (m) in one colour ``(3,)`` or one per point ``(N, 2, 3)``
    (0-255), as ``scene.add_line_segments`` draws them."""
    points32 = np.asarray(points, dtype=np.float32)
    if points32.ndim != 3 or points32.shape[1:] != (2, 3):
        raise ValueError(f"{name}: points of shape {points32.shape}, not (N, 2, 3)")
    colors8 = np.asarray(colors, dtype=np.uint8)
    if colors8.shape not in ((3,), points32.shape):
        raise ValueError(f"{name}: colours of shape {colors8.shape}, not (3,) or {points32.shape}")
    props = viser_messages.LineSegmentsProps(
        points=_frozen(points32), thickness=float(thickness), colors=_frozen(colors8), scale=1.0,
        thickness_units=thickness_units,  # type: ignore[arg-type]
    )
    return Node(viser_messages.LineSegmentsMessage(name=name, props=props), visible)


def mesh(
    name: str, vertices: np.ndarray, faces: np.ndarray, rgb, opacity: float | None = None, side: str = "double",
    visible: bool = True,
) -> Node:
    """A mesh of one colour, as ``scene.add_mesh_simple`` draws it (no shadows: the scene's light
    casts none)."""
    props = viser_messages.MeshProps(
        vertices=_frozen(np.asarray(vertices, dtype=np.float32)), faces=_frozen(np.asarray(faces, dtype=np.uint32)),
        color=(int(rgb[0]), int(rgb[1]), int(rgb[2])), wireframe=False, opacity=opacity, flat_shading=False,
        side=side, material="standard", scale=1.0, cast_shadow=False, receive_shadow=False,  # type: ignore[arg-type]
    )
    return Node(viser_messages.MeshMessage(name=name, props=props), visible)


def point_cloud(name: str, points: np.ndarray, rgb, point_size: float, point_shape: str = "circle") -> Node:
    """Points ``(N, 3)`` (m) of one colour, as ``scene.add_point_cloud`` draws them."""
    props = viser_messages.PointCloudProps(
        points=_frozen(np.asarray(points, dtype=np.float32).reshape(-1, 3)), colors=_frozen(np.asarray(rgb, dtype=np.uint8)),
        point_size=float(point_size), point_shape=point_shape, precision="float32", scale=1.0,  # type: ignore[arg-type]
        point_shading="flat",
    )
    return Node(viser_messages.PointCloudMessage(name=name, props=props))


def label(name: str, text: str, position: tuple[float, float, float], anchor: str = "top-center") -> Node:
    """Text at ``position`` (m), a fixed size on screen, as ``scene.add_label`` draws it."""
    props = viser_messages.LabelProps(
        text=text, font_size_mode="screen", font_screen_scale=1.0, font_scene_height=0.075, depth_test=False,
        anchor=anchor,  # type: ignore[arg-type]
    )
    p = (float(position[0]), float(position[1]), float(position[2]))
    return Node(viser_messages.LabelMessage(name=name, props=props), position=p)


def frame(name: str, visible: bool = True) -> Node:
    """A frame with no axes drawn, to hang nodes under (hiding it hides them)."""
    props = viser_messages.FrameProps(
        show_axes=False, axes_length=0.5, axes_radius=0.025, origin_radius=0.05, origin_color=(236, 236, 0), scale=1.0
    )
    return Node(viser_messages.FrameMessage(name=name, props=props), visible)


class SceneFeed:
    """The shared nodes one browser has been sent, and what each held: :meth:`put` sends a new
    node whole, only the changed properties of a node it has, and nothing for a node it has as
    it is. Call under the browser's lock (one thread at a time). ``counts``: messages by kind
    (``create``, ``update``, ``visibility``, ``remove``) and nodes left as they were
    (``unchanged``), for tests and benchmarks."""

    def __init__(self, client: viser.ClientHandle):
        self._owner = client.scene._owner_id
        self._connection = client._websock_connection
        self._sent: dict[str, tuple[type, dict[str, Any]]] = {}
        """Name -> the node's message type and the tokens of the properties it was sent."""
        self._position: dict[str, tuple[float, float, float]] = {}
        self._visible: dict[str, bool] = {}
        self.counts: Counter[str] = Counter()

    def _queue(self, message: Any, kind: str) -> None:
        message.owner = self._owner
        self._connection.queue_message(message)
        self.counts[kind] += 1

    def put(self, node: Node, visible: bool | None = None) -> None:
        """Send ``node`` (shown as it says, or as ``visible`` says for this browser)."""
        name = node.name
        sent = self._sent.get(name)
        if sent is None or sent[0] is not type(node.message):
            self._queue(copy.copy(node.message), "create")
            self._visible[name] = True
            self._position.pop(name, None)
        else:
            changed = frozenset(key for key, token in node.tokens.items() if sent[1].get(key) != token)
            if changed:
                self._queue(copy.copy(node.update(changed)), "update")
            else:
                self.counts["unchanged"] += 1
        self._sent[name] = (type(node.message), node.tokens)
        if self._position.get(name, (0.0, 0.0, 0.0)) != node.position:
            self._queue(viser_messages.SetPositionMessage(name, node.position), "update")
            self._position[name] = node.position
        self.set_visible(name, node.visible if visible is None else visible)

    def set_visible(self, name: str, visible: bool) -> None:
        """Show or hide a node this feed has sent (nothing is sent when it already is so)."""
        if name in self._sent and self._visible.get(name) != visible:
            self._queue(viser_messages.SetSceneNodeVisibilityMessage(name, visible), "visibility")
            self._visible[name] = visible

    def names(self, prefix: str) -> list[str]:
        """The names sent under ``prefix`` (a folder: ``/layers/regions/``)."""
        return [name for name in self._sent if name.startswith(prefix)]

    def keep_only(self, prefix: str, names: set[str]) -> None:
        """Remove the nodes sent under ``prefix`` that are not in ``names``, children first (the
        page does not remove a node's children with it)."""
        gone = sorted((n for n in self.names(prefix) if n not in names), key=lambda n: n.count("/"), reverse=True)
        for name in gone:
            self._queue(viser_messages.RemoveSceneNodeMessage(name), "remove")
            del self._sent[name]
            self._visible.pop(name, None)
            self._position.pop(name, None)


def encode_image(image: np.ndarray, handle: Any) -> tuple[str, bytes]:
    """``image`` encoded as ``handle`` (a GUI image or a camera frustum) would encode it, to be
    given to several handles by :func:`set_encoded_image`."""
    from viser._scene_api import _encode_image_binary

    return _encode_image_binary(image, handle._user_format, jpeg_quality=handle._jpeg_quality)


def set_encoded_image(handle: Any, image: np.ndarray, encoded: tuple[str, bytes], data_prop: str) -> None:
    """Show an image encoded once (:func:`encode_image`) in a GUI image (``data_prop``
    ``"_data"``) or a camera frustum (``"_image_data"``): what its ``image`` setter does, but
    the encoding."""
    handle._image = image
    handle._format = encoded[0]
    setattr(handle, data_prop, encoded[1])


def limit_uploads(client: viser.ClientHandle, button: viser.GuiUploadButtonHandle, limit_bytes: int,
                          refused: Callable[[str, int], None]) -> None:
    """Refuse an upload to ``button`` that declares more than ``limit_bytes`` before viser buffers
    any of it: viser keeps a whole upload in memory, and has no limit of its own. The page is
    told the transfer is over (so its button is free again) and ``refused(name, size)`` says why."""
    connection = client._websock_connection
    handlers = connection._incoming_handlers.get(viser_messages.FileTransferStartUpload, [])
    uuid = button._impl.uuid
    for i, handler in enumerate(handlers):
        if getattr(handler, "__self__", None) is not client.gui:
            continue

        def checked(client_id, message, handler=handler) -> None:
            size = message.size_bytes
            if message.source_component_uuid == uuid and not (isinstance(size, int) and 0 <= size <= limit_bytes):
                connection.queue_message(viser_messages.FileTransferPartAck(uuid, message.transfer_uuid, 0, 0))
                refused(str(message.filename), size if isinstance(size, int) else -1)
                return
            handler(client_id, message)

        handlers[i] = checked


def forget_upload(button: viser.GuiUploadButtonHandle) -> None:
    """Drop the last upload's bytes, which viser keeps in the button's state."""
    button._impl.value = viser.UploadedFile("", b"")
