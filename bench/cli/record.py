"""``canloop record --bus SPEC -o FILE``: record any bus, embedded or real, to a trace.

Every frame the bus delivers is written (format by suffix: .log, .asc, .blf, .mcap, ...),
flushed at least once a second; SIGINT/SIGTERM or ``--duration`` end it cleanly. An
existing file is never overwritten.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from bench.cli.commands import add_command
from bench.harness.recorder import TraceRecorder
from canloop.argtypes import positive_float
from canloop.busspec import BusSpecError, open_bus, parse_bus_spec

MAX_DRAIN_SECONDS = 10.0  # after the stop, at most this long for frames queued before it


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "record")
    parser.add_argument("--bus", required=True, help="bus spec, e.g. canloop:demo, socketcan:can0")
    parser.add_argument("-o", "--output", type=Path, required=True)
    parser.add_argument("--duration", type=positive_float, default=None, help="seconds, then stop")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    stop = False

    def request_stop(*_args: object) -> None:
        nonlocal stop
        stop = True

    try:
        spec = parse_bus_spec(args.bus)
        recorder = TraceRecorder(args.output)
    except (BusSpecError, OSError, ValueError) as exc:  # exists, no folder, unknown suffix
        print(f"canloop record: {exc}", file=sys.stderr)
        return 2
    try:
        bus = open_bus(spec, **({"client_name": "recorder"} if spec.is_embedded else {}))
    except BusSpecError as exc:
        recorder.close()
        args.output.unlink(missing_ok=True)  # nothing recorded: leave nothing behind
        print(f"canloop record: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    end = time.monotonic() + args.duration if args.duration is not None else float("inf")
    print(f"recording {spec} -> {args.output}", flush=True)
    try:
        while not stop and time.monotonic() < end:
            msg = bus.recv(0.2)
            if msg is None:
                recorder.flush()
                continue
            recorder(msg)
        # Frames already on their way when the stop came are part of the recording — but
        # only those: on a busy bus "until nothing comes" would never end. The first frame
        # stamped after the stop ends it (bus timestamps are wall-clock time), or the cap.
        stopped_at = time.time()
        drain_until = time.monotonic() + MAX_DRAIN_SECONDS
        while time.monotonic() < drain_until and (msg := bus.recv(0.1)) is not None:
            if msg.timestamp > stopped_at:
                break
            recorder(msg)
    finally:
        bus.shutdown()
        recorder.close()
    print(f"{recorder.frames} frames recorded to {args.output}", flush=True)
    return 0
