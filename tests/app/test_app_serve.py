"""``visplan serve`` start-up: a port in use is refused (not silently replaced), an IPv6 host
gets a URL a browser opens, and a host beyond this machine is warned about."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from visplan.cli import main as cli_main
from visplan_app.network import is_loopback, served_url

ROOT = Path(__file__).resolve().parents[2]


def test_a_port_in_use_is_refused_with_one_line_and_exit_2(tmp_path, capsys):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        code = cli_main(["serve", "--workdir", str(tmp_path), "--port", str(port)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "--port" in err and f"{port} is in use" in err
    assert not (tmp_path / "autosave.json").exists(), "nothing started, nothing saved"


def test_a_host_that_is_not_here_is_refused_with_exit_2(tmp_path, capsys):
    # 192.0.2.0/24 is reserved for documentation (RFC 5737): never an address of this machine.
    code = cli_main(["serve", "--workdir", str(tmp_path), "--host", "192.0.2.7", "--port", "8080"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--host" in err


@pytest.mark.parametrize(
    ("host", "url"),
    [("127.0.0.1", "http://127.0.0.1:8080"), ("::1", "http://[::1]:8080"), ("fe80::1%eth0", "http://[fe80::1%eth0]:8080"),
     ("localhost", "http://localhost:8080")],
)
def test_served_url_puts_an_ipv6_host_in_brackets(host, url):
    assert served_url(host, 8080) == url


@pytest.mark.parametrize(
    ("host", "loopback"),
    [("127.0.0.1", True), ("127.3.2.1", True), ("::1", True), ("localhost", True), ("LOCALHOST", True),
     ("0.0.0.0", False), ("::", False), ("192.168.1.4", False), ("example.org", False)],
)
def test_loopback_hosts_are_told_apart(host, loopback):
    assert is_loopback(host) is loopback


def _free_port(family: socket.AddressFamily, host: str) -> int:
    with socket.socket(family) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def _serve_until_announced(tmp_path: Path, host: str) -> tuple[str, str]:
    """Start the real command, read its announcement, stop it with SIGTERM: (stdout line, stderr)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    port = _free_port(family, host)
    command = [sys.executable, "-m", "visplan", "serve", "--workdir", str(tmp_path), "--host", host, "--port", str(port)]
    server = subprocess.Popen(
        command, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert server.stdout is not None
        # viser prints its own banner first; the announcement is the playground's line.
        line = ""
        while not line.startswith("visplan playground on") and server.poll() is None:
            line = server.stdout.readline()
    finally:
        server.send_signal(signal.SIGTERM)
        _, err = server.communicate(timeout=60)
    assert server.returncode == 0, err
    assert f":{port}" in line
    return line, err


@pytest.mark.slow
def test_ipv6_loopback_is_announced_with_a_bracketed_url_and_no_warning(tmp_path):
    line, err = _serve_until_announced(tmp_path, "::1")
    assert "http://[::1]:" in line
    assert "warning" not in err


@pytest.mark.slow
def test_a_host_beyond_this_machine_is_warned_about_on_stderr(tmp_path):
    line, err = _serve_until_announced(tmp_path, "0.0.0.0")
    assert "http://0.0.0.0:" in line
    warnings = [w for w in err.splitlines() if "warning" in w]
    assert len(warnings) == 1 and "--host 0.0.0.0" in warnings[0] and "beyond this machine" in warnings[0]
