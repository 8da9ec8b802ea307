"""Real kernel CAN against the embedded bus: frames/s to 4 receiver processes and round trip.

SocketCAN (vcan0) and the embedded bus are measured by the same code
(:mod:`bench.perf.bus_bench`) in the same kernel: natively where the host has CAN, otherwise
in one User-mode Linux guest (:mod:`bench.kernel_can.guest`), whose results come back as
JSON. The embedded bus on the host is measured beside them, in the same run, and so is what
one system call and one clock read cost in each kernel: in the guest every system call is a
round trip through the host's ptrace, which sets what any bus there can do.

    python -m bench.perf.kernel_can_suite --inside OUT.json   # what the guest runs
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import socket
import sys
import tempfile
import time
import timeit
import uuid
from pathlib import Path
from typing import Any

import can
from can.interfaces.socketcan import SocketcanBus

from bench.harness.recorder import deepen_receive_queue
from bench.kernel_can import guest
from bench.perf.bus_bench import EmbeddedFactory, measure_rtt, measure_throughput
from bench.perf.report import Row

INTERFACE = "vcan0"
GUEST_TIMEOUT_S = 900.0


class SocketcanFactory:
    """Picklable bus factory for SocketCAN (spawned processes rebuild it), with a deep
    receive queue (SO_RCVBUFFORCE as root, else the capped SO_RCVBUF) and a sender that waits
    on a full transmit queue (ENOBUFS) instead of failing, as ``cangen -p`` does."""

    def __init__(self, channel: str) -> None:
        self.channel = channel

    def __call__(self) -> can.BusABC:
        bus = _PatientSocketcan(channel=self.channel)
        # Not getattr(socket, "SO_RCVBUFFORCE", None): Python's socket module has no such
        # name, so that skipped the forced size and the kernel capped the queue at rmem_max
        # (~400 frames): two of four flood receivers lost ~200 frames each in the guest when
        # the host took its CPU away.
        deepen_receive_queue(bus)  # the recorder's 8 MiB: a flood must not overrun it
        return bus


class _PatientSocketcan(SocketcanBus):
    """python-can's SocketCAN bus, whose ``send`` retries while the kernel's queue is full."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        while True:
            try:
                super().send(msg, timeout)
                return
            except can.CanOperationError as error:
                if error.error_code != errno.ENOBUFS:  # it drains as the receivers read
                    raise
                os.sched_yield()


def syscall_costs() -> dict[str, float]:
    """Microseconds per system call (getppid) and per monotonic clock read, in this kernel."""
    calls, reads = 2000, 2000
    return {
        "syscall_us": timeit.timeit(os.getppid, number=calls) / calls * 1e6,
        "clock_read_us": timeit.timeit(time.monotonic, number=reads) / reads * 1e6,
    }


def measure_here(n_frames: int, n_round_trips: int) -> dict[str, Any]:
    """Both buses in this kernel (it has vcan0 up), one after the other."""
    embedded = EmbeddedFactory(f"kcan{uuid.uuid4().hex[:8]}")
    kernel = SocketcanFactory(INTERFACE)
    warmup = max(10, n_round_trips // 10)
    return {
        "costs": syscall_costs(),
        "socketcan": measure_throughput(kernel, n_frames, 4),
        "socketcan_rtt": measure_rtt(kernel, n_round_trips, warmup),
        "embedded": measure_throughput(embedded, n_frames, 4),
        "embedded_rtt": measure_rtt(embedded, n_round_trips, warmup),
    }


def _native() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError):
        return False
    return Path(f"/sys/class/net/{INTERFACE}").exists()


def _in_guest(n_frames: int, n_round_trips: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="cl-kcan-", dir="/tmp") as folder:
        out = Path(folder) / "figures.json"
        argv = [sys.executable, "-m", "bench.perf.kernel_can_suite", "--inside", str(out)]
        argv += ["--frames", str(n_frames), "--round-trips", str(n_round_trips)]
        root = Path(__file__).resolve().parents[2]
        result = guest.Guest().run(argv, cwd=root, timeout=GUEST_TIMEOUT_S)
        if result.returncode != 0 or not out.exists():
            raise RuntimeError(f"the guest's measurement failed:\n{result.output[-3000:]}")
        figures: dict[str, Any] = json.loads(out.read_text())
        return figures


def run(quick: bool = False) -> tuple[list[Row], dict[str, Any]]:
    # The guest's system calls cost ~300x the host's: its sizes are a few seconds' worth.
    n_frames = 2_000 if quick else 6_000
    n_round_trips = 200 if quick else 600
    if _native():
        where, kernel = "native", measure_here(n_frames, n_round_trips)
    elif (reason := guest.available()) is None:
        where, kernel = "User-mode Linux guest", _in_guest(n_frames, n_round_trips)
    else:
        print(f"  kernel CAN: skipped ({reason})")
        return [], {"skipped": reason}
    host = EmbeddedFactory(f"khost{uuid.uuid4().hex[:8]}")
    details: dict[str, Any] = {
        "where": where,
        "kernel": kernel,
        "host_costs": syscall_costs(),
        "host_embedded": measure_throughput(host, n_frames * 10, 4),
        "host_embedded_rtt": measure_rtt(host, n_round_trips * 5),
    }
    return _rows(where, details), details


def _rows(where: str, d: dict[str, Any]) -> list[Row]:
    kernel = d["kernel"]
    same = f"embedded bus, same {'guest' if where != 'native' else 'kernel'}"
    fps, fps_base = kernel["socketcan"]["min_fps"], kernel["embedded"]["min_fps"]
    rtt, rtt_base = kernel["socketcan_rtt"], kernel["embedded_rtt"]
    host_fps = d["host_embedded"]["min_fps"]
    lost = kernel["socketcan"]["total_lost"]
    costs, host_costs = kernel["costs"], d["host_costs"]
    suite = "kcan"
    return [
        Row(suite, "vcan frames/s to each of 4 receivers", "1/s", fps, fps_base, same, True,
            "0 lost", lost == 0),
        Row(suite, "vcan frames lost", "frames", lost, kernel["embedded"]["total_lost"], same,
            False, "0", lost == 0),
        Row(suite, "vcan round trip median", "ms", rtt["median_ms"], rtt_base["median_ms"], same,
            False, "-", None),
        Row(suite, "vcan round trip p99", "ms", rtt["p99_ms"], rtt_base["p99_ms"], same, False,
            "-", None),
        Row(suite, "embedded frames/s, kernel vs host", "1/s", fps_base, host_fps,
            "embedded bus on the host", True, "-", None),
        Row(suite, "system call, kernel vs host", "us", costs["syscall_us"],
            host_costs["syscall_us"], "host kernel", False, "-", None),
        Row(suite, "clock read, kernel vs host", "us", costs["clock_read_us"],
            host_costs["clock_read_us"], "host kernel", False, "-", None),
    ]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="kernel CAN figures, inside the kernel")
    parser.add_argument("--inside", type=Path, required=True, help="write the figures here")
    parser.add_argument("--frames", type=int, default=6_000)
    parser.add_argument("--round-trips", type=int, default=600)
    args = parser.parse_args(argv)
    figures = measure_here(args.frames, args.round_trips)
    args.inside.write_text(json.dumps(figures, indent=1))
    print(json.dumps({k: v for k, v in figures.items() if k == "costs"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
