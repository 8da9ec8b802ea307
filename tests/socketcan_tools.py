"""What the SocketCAN tests share: candump as an independent recorder, the kernel's receive
lists, and an emulated ECU as its own process on an interface."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from bench.harness.recorder import RECEIVE_QUEUE_BYTES
from bench.kernel_can.gateway import gateway_rules
from canloop.com.matrix import Matrix
from canloop.lifeline import end_process

CAN_PROC = Path("/proc/net/can")
# How long a Python process (a node, canloop record) may take to come up. In a quiet guest
# `canloop --help` took 11.6 s before its imports were made lazy (2.5 s on the host); with
# the host busy the guest is several times slower again.
STARTUP_S = 120.0
# Candump's end marker: an extended ID and payload no DBC of ours and no test uses.
MARKER_ID = 0x1FFFFFFE
MARKER_DATA = b"cl-drain"
MARKER_LINE = f" {MARKER_ID:08X}#{MARKER_DATA.hex().upper()}"
# The kernel's receive lists: every raw socket's filters, and how many frames each passed.
LISTS = ("rcvlist_all", "rcvlist_fil", "rcvlist_inv", "rcvlist_sff", "rcvlist_eff")


@dataclass(frozen=True)
class Receiver:
    """One line of a /proc/net/can receive list."""

    table: str
    device: str
    can_id: int
    can_mask: int
    function: str
    userdata: str  # the socket
    matches: int  # frames this filter has passed to the socket so far
    ident: str  # "raw", "bcm", "gw"

    @property
    def key(self) -> tuple[str, ...]:
        return (self.table, self.device, f"{self.can_id:x}", f"{self.can_mask:x}", self.userdata)


def receive_lists(interface: str) -> list[Receiver]:
    """Every receive-list entry on ``interface`` (empty where the kernel has no CAN)."""
    found = []
    for table in LISTS:
        path = CAN_PROC / table
        if not path.exists():
            continue
        for line in path.read_text().splitlines():
            parts = line.split()
            if len(parts) == 7 and parts[0] == interface:
                device, can_id, mask, function, userdata, matches, ident = parts
                found.append(
                    Receiver(
                        table,
                        device,
                        int(can_id, 16),
                        int(mask, 16),
                        function,
                        userdata,
                        int(matches),
                        ident,
                    )
                )
    return found


def receivers_on(interface: str) -> int:
    """How many raw sockets without a filter listen on ``interface``."""
    return sum(1 for e in receive_lists(interface) if e.table == "rcvlist_all")


def need(tool: str) -> str:
    found = shutil.which(tool)
    if found is None:
        raise RuntimeError(f"no {tool}: install Debian's can-utils")
    return found


class KernelGateway:
    """The kernel's CAN gateway between ``bench`` and ``ecu`` for ``node``, with the rules
    from the DBC (bench/kernel_can/gateway.py) and no others, for a with block."""

    def __init__(self, matrix: Matrix, node: str, *, bench: str, ecu: str) -> None:
        self.rules = gateway_rules(matrix, node, bench=bench, ecu=ecu)

    def __enter__(self) -> KernelGateway:
        cangw = need("cangw")
        subprocess.run([cangw, "-F"], check=True, timeout=30)  # no rules but ours
        for rule in self.rules:
            subprocess.run([cangw, *rule], check=True, timeout=30)
        return self

    def __exit__(self, *exception: object) -> None:
        subprocess.run([need("cangw"), "-F"], check=True, timeout=30)


class Candump:
    """``candump -L INTERFACE > path`` for the duration of a with block.

    Entering returns once the kernel lists candump's socket as a receiver, so no frame sent
    after that is missed. Leaving sends a marker frame and waits until candump has written
    it: every frame queued for candump before it is then in the file too (a socket's queue
    is in order), however far behind a starved guest left candump. Then candump is stopped
    with SIGINT, as a user would, and the marker line taken out of the file. No
    sleep-and-hope: on SIGINT candump drops what it has not yet read.
    """

    def __init__(self, interface: str, path: Path, *options: str) -> None:
        self.interface = interface
        self.path = path
        self.options = options
        self._proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Candump:
        before = receivers_on(self.interface)
        self._stream = self.path.open("wb")
        self._proc = subprocess.Popen(
            # -r: a deep receive queue (SO_RCVBUFFORCE as root). With the default one, candump
            # in a starved guest lost 51 of 1200 frames of a cangen flood that the PLANT got.
            # stdbuf -oL: each line reaches the file when candump writes it, so the marker
            # can be seen there (stdout to a file is otherwise block-buffered).
            [
                need("stdbuf"), "-oL", need("candump"), "-L", "-r", str(RECEIVE_QUEUE_BYTES),
                *self.options, self.interface,
            ],
            stdout=self._stream,
        )  # fmt: skip
        deadline = time.monotonic() + 10.0
        while receivers_on(self.interface) <= before:
            if self._proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"candump on {self.interface} did not start")
            time.sleep(0.01)
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        assert self._proc is not None
        try:
            drained = self._drain()
            self._proc.send_signal(signal.SIGINT)
            self._proc.wait(10)
        finally:
            if self._proc.poll() is None:
                self._proc.kill()
            self._stream.close()
        lines = self.path.read_text().splitlines(keepends=True)
        self.path.write_text("".join(line for line in lines if MARKER_LINE not in line))
        if not drained and kind is None:
            raise RuntimeError(f"candump on {self.interface} did not write its marker frame")

    def _drain(self) -> bool:
        """Send the marker and wait until candump has written it (False: it did not)."""
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sender:
            sender.bind((self.interface,))
            sender.send(struct.pack("=IB3x8s", MARKER_ID | socket.CAN_EFF_FLAG, 8, MARKER_DATA))
        deadline = time.monotonic() + STARTUP_S
        while MARKER_LINE not in self.path.read_text(errors="replace"):
            if self._proc is None or self._proc.poll() is not None:
                return False
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)  # polling a file candump writes; its content decides, not time
        return True


class EcuProcess:
    """An emulated ECU, ``python -m MODULE --bus socketcan:INTERFACE``, as its own process.

    Its output goes to ``log``, not a pipe: a node that logs a lot (deadline misses in a
    starved guest) would block on a full pipe nobody reads and fall silent on the bus. It
    runs at normal priority (``CANLOOP_REALTIME=0``), as in the guest SCHED_FIFO stalls it.
    :meth:`stop` ends it as ``canloop`` does (SIGTERM, then SIGKILL after ``grace``) and
    returns the tail of its output; leaving the with block stops it too.
    """

    def __init__(self, module: str, interface: str, *args: str, log: Path) -> None:
        self.log = log
        with log.open("wb") as output:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", module, *args, "--bus", f"socketcan:{interface}"],
                stdin=subprocess.DEVNULL,
                stdout=output,
                stderr=subprocess.STDOUT,
                env={**os.environ, "CANLOOP_REALTIME": "0"},
            )

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, grace: float = 20.0) -> str:
        end_process(self.proc, grace)
        return self.log.read_text(errors="replace")[-3000:]

    def __enter__(self) -> EcuProcess:
        return self

    def __exit__(self, *exception: object) -> None:
        print(self.stop())
