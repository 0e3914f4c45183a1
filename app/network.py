"""Who may reach the playground, and where it is served: the websocket's origin policy, the
address checks of ``visplan serve``, and the room a page's address asks for."""

from __future__ import annotations

import errno
import ipaddress
import socket
import urllib.parse

from visplan.errors import VisplanError

#: Host names that always mean this machine (a page there is served by this machine).
_LOOPBACK_NAMES = ("localhost",)


#: The websocket close code for a refused origin (RFC 6455: policy violation).
POLICY_VIOLATION = 1008


class OriginPolicy:
    """Which pages may open the playground's websocket (a page on another site must not drive a
    local playground through the visitor's browser).

    A browser names the page's origin in the handshake's ``Origin`` header. Accepted: an origin
    listed in ``allowed`` (``--allow-origin``, exact ``scheme://host[:port]``), and the
    playground's own origin: ``Origin`` equal to ``http(s)://`` + the ``Host`` the browser
    connected to, where that host is an IP address, ``localhost`` or the ``--host`` served on
    (a name that merely resolves here, as DNS rebinding makes one, is not enough). A handshake
    without ``Origin`` comes from a program, not a page, and is accepted.
    """

    def __init__(self, host: str, allowed: tuple[str, ...] = ()):
        self.host = host.lower()
        self.allowed = frozenset(origin.rstrip("/").lower() for origin in allowed)

    def allows(self, origin: str | None, host_header: str | None) -> bool:
        if origin is None:
            return True
        origin = origin.strip().rstrip("/").lower()
        if origin in self.allowed:
            return True
        parts = urllib.parse.urlsplit(origin)
        if parts.scheme not in ("http", "https") or host_header is None:
            return False
        if parts.netloc != host_header.strip().lower() or parts.hostname is None:
            return False
        return parts.hostname in (*_LOOPBACK_NAMES, self.host) or _is_ip_address(parts.hostname)


def _is_ip_address(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def served_url(host: str, port: int) -> str:
    """The address a browser opens: an IPv6 host in brackets (RFC 3986), as in ``http://[::1]:8080``."""
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def is_loopback(host: str) -> bool:
    """Whether ``host`` reaches this machine only (``localhost``, ``127.0.0.0/8``, ``::1``)."""
    if host.lower() in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_address(host: str, port: int) -> None:
    """Refuse an address the playground cannot serve on, before anything starts: viser would
    silently serve on the next free port, and the user would open the program that holds this
    one. Raises ``VisplanError`` naming ``--port`` or ``--host``."""
    try:
        addresses = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as error:
        raise VisplanError(f"{host!r} is not an address of this machine ({error.strerror})", field="--host") from None
    family, kind, proto, _, address = addresses[0]
    with socket.socket(family, kind, proto) as probe:
        # As a server sets it, so that connections of a program just stopped (TIME_WAIT) do not count.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                raise VisplanError(
                    f"{port} is in use on {host} (another program, or a playground already running); "
                    "stop it or choose another port",
                    field="--port",
                ) from None
            raise VisplanError(f"cannot serve on {host} port {port}: {error.strerror or error}", field="--host") from None


def page_query(search: str | None) -> tuple[str | None, str | None]:
    """``(room, follow)`` from a page's ``location.search`` (``?room=a&follow=b``)."""
    fields = urllib.parse.parse_qs((search or "").lstrip("?"))
    room = fields.get("room", [None])[0]
    follow = fields.get("follow", [None])[0]
    return room or None, follow or None
