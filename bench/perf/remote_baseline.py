"""The baseline bus: ``python-can-remote`` (package :mod:`can_remote`).

python-can-remote is the off-the-shelf way of sharing one python-can bus between
processes: a server process opens a python-can bus and exposes it over a WebSocket; every
client opens ``can.Bus("ws://host:port/", interface="remote")``. On the server each client
connection gets its own bus instance from the server's configuration, so with
``--interface virtual --channel X`` all clients share the virtual channel ``X`` and see
each other's frames (not their own, by default).

:func:`remote_server` runs a private server on a free loopback port, waits (bounded) until
it accepts connections and always stops it; :class:`RemoteFactory` opens client buses, so
:mod:`bench.perf.bus_bench` measures this bridge with exactly the code that measures the
embedded bus.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from typing import IO

import can

from canloop.lifeline import end_process

#: Bound on the time the server needs to start accepting connections.
SERVER_START_TIMEOUT_S = 15.0
#: Grace period for the server to exit before it is killed.
JOIN_TIMEOUT_S = 5.0
#: Poll interval while waiting for the server port.
POLL_INTERVAL_S = 0.02


# --------------------------------------------------------------------------
# can_remote server management
# --------------------------------------------------------------------------


def _free_loopback_port() -> int:
    """Return a TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _read_log(log: IO[bytes]) -> str:
    log.flush()
    log.seek(0)
    return log.read().decode(errors="replace")[-4000:]


def _wait_until_accepting(
    proc: subprocess.Popen[bytes], port: int, timeout: float, log: IO[bytes]
) -> bool:
    """Poll ``port`` until it accepts a connection; False if ``proc`` died first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return True
        except OSError:
            time.sleep(POLL_INTERVAL_S)
    raise TimeoutError(
        f"can_remote server did not accept connections on port {port} within {timeout} s:\n"
        f"{_read_log(log)}"
    )


@contextlib.contextmanager
def remote_server(attempts: int = 3) -> Iterator[str]:
    """Run ``python -m can_remote`` on a virtual channel; yield the client URL.

    The port is chosen by binding port 0; should another process grab it
    before the server binds it, the server exits and a new port is tried.
    """
    channel = f"canloop-baseline-{uuid.uuid4().hex[:8]}"
    with tempfile.TemporaryFile() as log:
        for _ in range(attempts):
            port = _free_loopback_port()
            cmd = [
                sys.executable, "-m", "can_remote",
                "--interface", "virtual",
                "--channel", channel,
                "--host", "127.0.0.1",
                "--port", str(port),
            ]  # fmt: skip
            proc = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT
            )
            try:
                if _wait_until_accepting(proc, port, SERVER_START_TIMEOUT_S, log):
                    yield f"ws://127.0.0.1:{port}/"
                    return
            finally:
                end_process(proc, JOIN_TIMEOUT_S)
        raise RuntimeError(f"can_remote server failed to start:\n{_read_log(log)}")


class RemoteFactory:
    """Picklable factory of client buses for one running server."""

    def __init__(self, url: str) -> None:
        self.url = url

    def __call__(self) -> can.BusABC:
        return can.Bus(self.url, interface="remote")
