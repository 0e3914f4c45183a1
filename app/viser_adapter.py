"""Every use of viser beyond its public API, in one place (viser's version is pinned to the
range these were tested with, in pyproject.toml).

viser 1.1 has no public way to: close a websocket in its handshake (an origin check), know
whether a connection is still live, run a script in the page, reach ``localStorage`` outside
its ``client.local_storage`` namespace, check a page's GUI updates before its handlers cast
them, or wait for the callbacks it runs on its thread pool.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

import viser
from viser import _messages as viser_messages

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
