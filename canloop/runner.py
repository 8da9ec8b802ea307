"""Process entry point shared by every node: arguments, bus, clock, signals, run, close."""

from __future__ import annotations

import argparse
import gc
import json
import logging
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import can

from canloop import DEFAULT_DBC, realtime
from canloop.argtypes import positive_float
from canloop.busspec import DEFAULT_BUS_SPEC, BusSpecError, open_bus, parse_bus_spec
from canloop.clock import Clock, RealTimeClock, VirtualClock
from canloop.com.matrix import Matrix, MatrixError, acceptance_filters
from canloop.com.node import Application, Node
from canloop.com.secoc import KeyFileError, default_keyring
from canloop.diag import ecu as diagnostics
from canloop.embedded.in_process import scheduler_for
from canloop.embedded.interface import EmbeddedBus
from canloop.faults import FaultEngine, FaultPlan, FaultPlanError, bus_arbitrates, install
from canloop.lifeline import die_with_parent
from canloop.profiling import run_profiled

AppFactory = Callable[[Matrix, argparse.Namespace], Application | None]


def node_argument_parser(prog: str, description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--bus", default=DEFAULT_BUS_SPEC, help="bus spec (default %(default)s)")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC), help="communication matrix")
    parser.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="stop after this many seconds (default: until told to stop)",
    )
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument(
        "--stats-out",
        type=Path,
        default=None,
        help="write the node's statistics (JSON) here when it stops",
    )
    parser.add_argument(
        "--faults",
        type=Path,
        default=None,
        help="fault plan (JSON or TOML) applied to this node's frames (see canloop.faults)",
    )
    return parser


def run_node_process(
    node_name: str,
    app_factory: AppFactory,
    argv: Sequence[str] | None = None,
    parser: argparse.ArgumentParser | None = None,
) -> int:
    """Parse a node's command line and run it (the ``main`` of every node process)."""
    parser = parser or node_argument_parser(f"canloop node {node_name}", f"{node_name} node")
    return run_node(node_name, app_factory, parser.parse_args(argv))


def run_node(node_name: str, app_factory: AppFactory, args: argparse.Namespace) -> int:
    """Run one node until it is stopped (SIGINT/SIGTERM, bench stop, or ``--duration``).

    Co-scheduled (its bus's hub in this process, :mod:`canloop.embedded.in_process`), the
    node is one greenlet of the bench's process: the process, its logging and its signals
    are the bench's, so none of them is set up here.
    """
    co_scheduled = _co_scheduled(args.bus)
    if not co_scheduled:
        die_with_parent()
        logging.basicConfig(
            level=args.log_level.upper(),
            stream=sys.stderr,
            format=f"%(asctime)s {node_name} %(levelname)s %(message)s",
        )
    if args.stats_out is not None and not args.stats_out.parent.is_dir():
        print(f"{node_name}: --stats-out {args.stats_out}: no such folder", file=sys.stderr)
        return 2
    try:
        matrix = Matrix.load(args.dbc)
        if node_name not in matrix.nodes:
            raise MatrixError(f"{args.dbc}: no node {node_name!r} (nodes: {matrix.nodes})")
        plan = FaultPlan.load(args.faults, matrix) if args.faults is not None else None
        spec = parse_bus_spec(args.bus)
        if any(s.secoc for s in (*matrix.sent_by(node_name), *matrix.received_by(node_name))):
            default_keyring()  # a missing or open key file: say so now, not mid-run
    except (MatrixError, BusSpecError, KeyFileError, FaultPlanError) as exc:
        print(f"{node_name}: {exc}", file=sys.stderr)
        return 2
    args.virtual_time = spec.is_virtual_time  # e.g. CPU-time figures stay off the bus
    # The application first (an ENV may build its world for seconds), then the bus: a node
    # joins when it is ready, so in virtual time nobody waits on its start-up mid-schedule.
    app = app_factory(matrix, args)
    extra: dict[str, object] = {"client_name": node_name} if spec.is_embedded else {}
    if spec.is_virtual_time:
        extra["participant"] = True
    try:
        bus = open_bus(spec, **extra)
    except BusSpecError as exc:
        print(f"{node_name}: {exc}", file=sys.stderr)
        return 2
    # UDS on the node's own loop (canloop.diag.ecu). A restbus stand-in (no application)
    # only sends the node's messages: it is not the ECU, no UDS.
    description = diagnostics.description_of(node_name) if app is not None else None
    try:
        # Like an ECU's CAN controller: only what the node receives per the DBC reaches it.
        # ... and its diagnostic request IDs (physical and functional), when it has them.
        bus.set_filters(
            acceptance_filters(matrix.received_by(node_name))
            + [
                {"can_id": frame_id, "can_mask": 0x7FF, "extended": False}
                for frame_id in sorted(diagnostics.receive_ids(description))
            ]
        )
        clock: Clock = (
            VirtualClock(bus, patient_at_start=True)
            if isinstance(bus, EmbeddedBus) and spec.is_virtual_time
            else RealTimeClock()
        )
        node_bus: can.BusABC = bus
        engine: FaultEngine | None = None
        if plan is not None:
            node_bus, clock, engine = install(
                plan, node_name, matrix, bus, clock, arbitrating=bus_arbitrates(spec)
            )
        # Virtual time: CPU-time figures stay off the bus, so the trace is reproducible.
        node = Node(
            node_name, matrix, node_bus, clock, app=app, cpu_figures_on_bus=not spec.is_virtual_time
        )
        if description is not None:
            diagnostics.attach(node, app, description)
        # Real time: SCHED_FIFO and locked memory where the user may (canloop.realtime).
        scheduling = None if spec.is_virtual_time else realtime.configure(realtime.NODE_PRIORITY)
        if scheduling is not None:
            logging.getLogger(node_name).info("scheduling: %s", scheduling)
        if not co_scheduled:
            signal.signal(signal.SIGTERM, node.request_stop)
            signal.signal(signal.SIGINT, node.request_stop)
        _freeze_what_lives_for_the_run()
        run_profiled(node_name, lambda: node.run(args.duration))
        if args.stats_out is not None:
            stats = node.stats()
            stats["scheduling"] = scheduling or {
                "policy": "co-scheduled (virtual time)"
                if co_scheduled
                else "lockstep (virtual time)"
            }
            if engine is not None:
                stats["faults"] = engine.summary()
            args.stats_out.write_text(json.dumps(stats, indent=2, default=str))
    finally:
        bus.shutdown()
    return 0


def _co_scheduled(bus_spec: str) -> bool:
    try:
        spec = parse_bus_spec(bus_spec)
    except BusSpecError:
        return False  # said below, where every spec error is
    return spec.is_embedded and scheduler_for(spec.channel) is not None


def _freeze_what_lives_for_the_run() -> None:
    """Keep the collector off what the node built before its loop."""
    # Everything built so far (the DBC, the codecs, casadi's solver, SUMO's network)
    # lives for the whole run: frozen out of the collector, a full collection then
    # scans only what the loop allocates. Unfrozen, one such pass cost the MAB 40 ms
    # of CPU in one 20 ms step (a deadline miss that was neither the controller's nor
    # the OS's); openpilot keeps the collector off its control loops for the same reason.
    # Co-scheduled too: there the collector would scan every node's objects at once. (What
    # is frozen is never collected: a process that runs many co-scheduled runs keeps their
    # cyclic garbage. A campaign's run is a process of its own.)
    gc.collect()
    gc.freeze()
