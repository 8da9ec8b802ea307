"""Run a set of node processes on one bus with the BENCH node recording everything.

The bench process is itself a node: it sequences the scenario (BENCH_Control), records
every frame to the trace, and supervises heartbeats and processes. Every run gets a new
folder; nothing from an earlier run is touched.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from bench.harness.co_scheduled import (
    EXECUTIONS,
    CoScheduledError,
    CoScheduledSupervisor,
    check_co_scheduled,
)
from bench.harness.cpu_meter import CpuMeter
from bench.harness.recorder import (
    BackgroundRecorder,
    InlineRecorder,
    ListeningRecorder,
    deepen_receive_queue,
)
from bench.harness.sequencer import ScenarioSequencer, Timing
from bench.harness.supervisor import Supervisor
from bench.scenarios.processes import RESTBUS, ProcessSpec
from canloop.busspec import BusSpec, BusSpecError, open_bus, parse_bus_spec
from canloop.clock import Clock, RealTimeClock, VirtualClock
from canloop.com.matrix import Matrix, acceptance_filters
from canloop.com.node import Node, ScenarioState
from canloop.com.rx import Receiver
from canloop.diag import ecu as diag_ecu
from canloop.diag.description import load as load_description
from canloop.diag.readout import FaultMemoryReadout
from canloop.embedded.in_process import CoScheduler
from canloop.embedded.in_process import co_scheduled as co_scheduled_bus
from canloop.embedded.interface import EmbeddedBus, VirtualTimeStallError
from canloop.embedded.wire import ClockMode

log = logging.getLogger(__name__)

TRACES_DIR = Path("traces")


@dataclass
class RunResult:
    run_dir: Path
    trace: Path
    frames_recorded: int
    run_window: tuple[float, float] | None  # bus timestamps of RUN start and STOP
    startup_failed: bool
    aborted: str | None = None
    nodes: dict[str, Any] = field(default_factory=dict)
    never_heard: tuple[str, ...] = ()  # nodes whose heartbeat never arrived
    clock: str = "real"
    run_wall_time: float | None = None  # wall-clock seconds the RUN window took
    run_cpu: dict[str, float] = field(default_factory=dict)  # CPU s per process in RUN
    ended_by: str | None = (
        None  # how RUN ended (bench.harness.sequencer.ENDED_BY_*), None: never ran
    )
    #: each ECU's fault memory as the bench read it over UDS after RUN
    #: (canloop.diag.readout; empty: no ECU to read, or the run never reached READOUT)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    #: "process" (each node its own process) or "co-scheduled" (all in the bench's)
    execution: str = "process"
    #: co-scheduled: the in-process hub's count of releases and of grants among them
    lockstep: dict[str, int] = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float | None:
        """Bench seconds per wall second in RUN (1 in real time; >1 faster in virtual)."""
        if self.run_window is None or not self.run_wall_time:
            return None
        return (self.run_window[1] - self.run_window[0]) / self.run_wall_time

    @property
    def run_cores_busy(self) -> float | None:
        """CPU seconds of all measured processes per wall second of RUN (harness.cpu_meter)."""
        if not self.run_cpu or not self.run_wall_time:
            return None
        return sum(self.run_cpu.values()) / self.run_wall_time

    def summary(self) -> dict[str, Any]:
        return {
            "trace": str(self.trace),
            "frames_recorded": self.frames_recorded,
            "run_window": self.run_window,
            "startup_failed": self.startup_failed,
            "aborted": self.aborted,
            "never_heard": self.never_heard,
            "clock": self.clock,
            "execution": self.execution,
            "lockstep": self.lockstep,
            "run_wall_time_s": self.run_wall_time,
            "realtime_factor": self.realtime_factor,
            "run_cpu_s": self.run_cpu,
            "run_cores_busy": self.run_cores_busy,
            "ended_by": self.ended_by,
            "nodes": self.nodes,
            "diagnostics": self.diagnostics,
        }

    @property
    def ok(self) -> bool:
        return not self.startup_failed and self.aborted is None and self.run_window is not None


def new_run_dir(base: Path, label: str) -> Path:
    """A fresh folder ``base/<time>-<label>``; never an existing one. A ``:`` in the label
    (``catalogue:<case>``) becomes ``-``: not every file system or archive takes it."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    label = label.replace(":", "-")
    for n in range(1000):
        candidate = base / (f"{stamp}-{label}" if n == 0 else f"{stamp}-{label}-{n}")
        try:
            candidate.mkdir(parents=True, exist_ok=False)
        except FileExistsError:
            continue
        return candidate
    raise RuntimeError(f"could not create a new run folder under {base}")


#: What the bench decodes besides heartbeats (progress lines, stop conditions).
WATCHED = frozenset({"PLANT_VehicleState", "ENV_GroundTruth", "MAB_MpcStatus"})
VIRTUAL_STALL_TIMEOUT = 20.0  # s of wall time without virtual progress: a node hung


def check_virtual_time(spec: BusSpec, wait_for: tuple[str, ...]) -> None:
    """Virtual time needs every participant on the embedded bus, under the bench's clock."""
    if not spec.is_embedded:
        raise BusSpecError(
            f"virtual time needs the embedded bus (canloop:NAME), not {spec}: real hardware "
            "runs in real time"
        )
    if wait_for:
        raise BusSpecError(
            f"virtual time cannot wait for external nodes ({', '.join(wait_for)}): a real ECU "
            "cannot follow the bench's clock; run in real time"
        )


class BusInUseError(BusSpecError):
    """Another run (or a node left over from one) is already on the bus."""


IN_USE_LISTEN_CYCLES = 2.5  # heartbeat cycles to listen for a foreign bench before starting
IN_USE_LISTEN_MAX = 1.0  # s


def check_bus_free(bus: can.BusABC, spec: BusSpec, matrix: Matrix, nodes: tuple[str, ...]) -> None:
    """Refuse a bus that another run is using: two benches on one bus would mix their
    frames silently (each node hearing two PLANTs, the trace holding both runs).

    In virtual time the hub's clock tells: it stands at 0 until a run's cast has joined. In
    real time, listen a few heartbeat cycles for the heartbeat of a node this bench is about
    to start, or another bench's BENCH_Control (a real ECU the run waits for is expected).
    """
    if isinstance(bus, EmbeddedBus) and bus.clock_mode == ClockMode.VIRTUAL:
        if bus.virtual_time > 0.0:
            raise BusInUseError(
                f"{spec}: its virtual time is already at {bus.virtual_time:.1f} s, so another "
                "run is using this bus; give this run its own (--bus canloop:NAME)"
            )
        return
    heard = [s for s in (matrix.heartbeat_of(n) for n in nodes) if s is not None]
    heard.append(matrix.get("BENCH_Control"))
    foreign = {s.frame_id: s.name for s in heard}
    slowest = max((s.cycle_time for s in heard if s.cycle_time), default=0.1)
    listen = min(IN_USE_LISTEN_MAX, IN_USE_LISTEN_CYCLES * slowest)
    end = time.monotonic() + listen
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None:
            break
        name = foreign.get(msg.arbitration_id)
        if name is not None and not msg.is_extended_id and not msg.is_error_frame:
            raise BusInUseError(
                f"{spec}: {name} is already on the bus, so another run (or a node left over "
                "from one) is using it; stop it or give this run its own bus"
            )


def readout_for(
    processes: tuple[ProcessSpec, ...],
    wait_for: tuple[str, ...],
    send: Callable[[can.Message], None],
) -> FaultMemoryReadout | None:
    """The fault-memory readout of every ECU in the run that has a diagnostic description:
    the nodes the bench starts (not their restbus stand-ins, which are not the ECU) and the
    external ones it waits for (a real ECU answers the same requests)."""
    names = [p.name for p in processes if p.supervised and p.module != RESTBUS]
    ecus = [n for n in (*names, *wait_for) if diag_ecu.has_description(n)]
    if not ecus:
        return None
    return FaultMemoryReadout([load_description(n) for n in ecus], send)


def readout_summary(readout: FaultMemoryReadout | None) -> dict[str, Any]:
    if readout is None or not readout.started:
        return {}
    took = (
        None
        if readout.finished_at is None or readout.started_at is None
        else readout.finished_at - readout.started_at
    )
    return {"readout_s": took, "ecus": readout.summary()}


def run_bench(
    processes: tuple[ProcessSpec, ...],
    *,
    bus_spec: str | BusSpec,
    matrix: Matrix,
    timing: Timing,
    run_dir: Path,
    trace_name: str = "trace.log",
    wait_for: tuple[str, ...] = (),
    progress: Callable[[float, Receiver], None] | None = None,
    progress_every: float = 5.0,
    clock: str = "real",
    finish_when: Callable[[Receiver], bool] | None = None,
    execution: str = "process",
) -> RunResult:
    """Run ``processes`` plus the bench node until the scenario ends.

    ``wait_for``: nodes that are not started here but must be on the bus (a real ECU in
    their place); the bench waits for their heartbeats like for its own processes.
    ``progress(run_time, rx)`` is called every ``progress_every`` seconds in RUN.
    ``clock="virtual"``: every node runs in lockstep on the embedded bus's virtual time
    (deterministic, as fast as the nodes compute); the bench holds time at 0 until all of
    them have joined.
    ``finish_when(rx)``: checked every sequencer period in RUN with everything the bench has
    received; RUN ends when it holds (``timing.run_time`` is then the safety net, and
    ``RunResult.ended_by`` says which one ended the run).
    ``execution="co-scheduled"`` (virtual time only): every node runs in this process, on
    the same lockstep, with the same trace (:mod:`bench.harness.co_scheduled`).
    """
    spec = parse_bus_spec(bus_spec) if isinstance(bus_spec, str) else bus_spec
    virtual = clock == "virtual" or spec.is_virtual_time
    if execution not in EXECUTIONS:
        raise CoScheduledError(f"execution {execution!r}: choose from {', '.join(EXECUTIONS)}")
    co_scheduled = execution == "co-scheduled"
    if co_scheduled and not virtual:
        raise CoScheduledError(
            "co-scheduled execution runs in virtual time only (--clock virtual): in real time "
            "each node needs its own process"
        )
    if virtual:
        check_virtual_time(spec, wait_for)
        spec = spec.with_options(clock="virtual")
    with contextlib.ExitStack() as stack:
        scheduler: CoScheduler | None = None
        if co_scheduled:
            check_co_scheduled(processes, str(matrix.path))
            bitrate = int(spec.options.get("bitrate", 0))
            scheduler = stack.enter_context(co_scheduled_bus(spec.channel, bitrate))
        return _run_bench(
            processes=processes,
            spec=spec,
            matrix=matrix,
            timing=timing,
            run_dir=run_dir,
            trace_name=trace_name,
            wait_for=wait_for,
            progress=progress,
            progress_every=progress_every,
            virtual=virtual,
            finish_when=finish_when,
            scheduler=scheduler,
        )


def _run_bench(
    *,
    processes: tuple[ProcessSpec, ...],
    spec: BusSpec,
    matrix: Matrix,
    timing: Timing,
    run_dir: Path,
    trace_name: str,
    wait_for: tuple[str, ...],
    progress: Callable[[float, Receiver], None] | None,
    progress_every: float,
    virtual: bool,
    finish_when: Callable[[Receiver], bool] | None,
    scheduler: CoScheduler | None,
) -> RunResult:
    extra: dict[str, object] = {"client_name": "BENCH"} if spec.is_embedded else {}
    if virtual:
        extra.update(participant=True, expect_participants=len(processes) + 1)
    bus = open_bus(spec, receive_own_messages=True, **extra)
    try:
        check_bus_free(bus, spec, matrix, tuple(p.name for p in processes))
    except BusInUseError:
        bus.shutdown()
        raise
    recorder: BackgroundRecorder | ListeningRecorder | InlineRecorder
    if scheduler is not None:  # the hub is in this process: it hands the recorder each frame
        listener = open_bus(spec, client_name="RECORDER")
        assert isinstance(listener, EmbeddedBus)
        recorder = InlineRecorder(run_dir / trace_name, listener)
    elif spec.is_embedded:  # see bench.harness.recorder: a tap of its own, off the bench's path
        recorder = ListeningRecorder(run_dir / trace_name, open_bus(spec, client_name="RECORDER"))
    else:
        # The bench's own socket takes every frame: a deep queue for a busy moment.
        log.info("bench: receive queue %s bytes", deepen_receive_queue(bus))
        recorder = BackgroundRecorder(run_dir / trace_name)
    supervisor = (
        Supervisor(processes, str(spec), str(matrix.path), run_dir / "logs")
        if scheduler is None
        else CoScheduledSupervisor(
            processes, str(spec), str(matrix.path), run_dir / "logs", scheduler
        )
    )
    node_clock: Clock = RealTimeClock()
    virtual_clock: VirtualClock | None = None
    if virtual:
        assert isinstance(bus, EmbeddedBus)
        # Virtual time stands still until every process has joined, and a node joins after
        # its start-up (the urban ENV builds its routes and warms SUMO up first): until RUN
        # the patience is the start-up timeout, then a stall means a hung node.
        virtual_clock = VirtualClock(
            bus, stall_timeout=max(VIRTUAL_STALL_TIMEOUT, timing.startup_timeout)
        )
        node_clock = virtual_clock
    names = tuple(p.name for p in processes if p.supervised) + wait_for
    last_progress = [-math.inf]

    def tick(now: float, alive: dict[str, bool]) -> str | None:
        started = sequencer.phase.run_started
        supervisor.poll(alive, now=now, run_started=started)
        if virtual_clock is not None and started is not None:
            virtual_clock.stall_timeout = VIRTUAL_STALL_TIMEOUT
        if progress and started is not None and now - last_progress[0] >= progress_every:
            last_progress[0] = now
            progress(now - started, node.rx)
        return supervisor.crashed()

    sequencer = ScenarioSequencer(
        names, timing, node_clock.now(), on_tick=tick, finish_when=finish_when
    )
    # The recorder (a tap) takes every frame; the bench itself decodes only what it acts on:
    # heartbeats and what progress reports show. Decoding all of it would cost ~20 µs a
    # frame on the bench's critical path, which in virtual time holds every node back.
    watched = [
        s
        for s in matrix.messages
        if "BENCH" not in s.senders and (s.name.endswith("_Heartbeat") or s.name in WATCHED)
    ]
    node = Node("BENCH", matrix, bus, node_clock, app=sequencer, receives=watched)
    sequencer.on_finished = node.request_stop
    readout = sequencer.readout = readout_for(processes, wait_for, node.transmit)
    if readout is not None:
        node.attach_diagnostics(readout)
    control = matrix.get("BENCH_Control")
    if isinstance(recorder, ListeningRecorder | InlineRecorder):
        # What the bench acts on, its own BENCH_Control back (the run window, below) and the
        # ECUs' diagnostic replies.
        filters = acceptance_filters([*watched, control]) or []
        if readout is not None:
            filters += [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in readout.ids]
        bus.set_filters(filters)
    else:
        node.taps.append(recorder)
    window: dict[str, float] = {}
    wall: dict[str, float] = {}
    cpu = CpuMeter()

    def pids() -> dict[str, int]:
        found = {"BENCH": os.getpid()}
        if scheduler is not None:
            return found  # every node and the hub are this process
        if isinstance(bus, EmbeddedBus) and bus.hub_pid:
            found["HUB"] = bus.hub_pid
        found.update((name, proc.pid) for name, proc in supervisor.processes.items())
        return found

    def watch_control(msg: can.Message) -> None:
        # The run window in bus time, from the bench's own BENCH_Control frames.
        if msg.arbitration_id != control.frame_id or msg.is_rx:
            return
        state = int(control.decode(msg.data)["ScenarioState"])
        if state == ScenarioState.RUN and "start" not in window:
            window["start"] = msg.timestamp
            wall["start"] = time.monotonic()  # measurement only: how fast the clock ran
            cpu.start(pids())
        # RUN ends where READOUT (or, without one, STOP) begins.
        if state != ScenarioState.RUN and "start" in window and "end" not in window:
            window["end"] = msg.timestamp
            wall["end"] = time.monotonic()
            cpu.stop()

    node.taps.append(watch_control)
    stalled: str | None = None
    # The bench process keeps normal scheduling. At SCHED_FIFO 45 (tried) it held the
    # second core in real time, so the hub (51) took the MAB's: 423 of 814 MPC solves were
    # preempted (27 of 812 without), and the solve p99 rose from ~5 to 12 ms.
    try:
        supervisor.start()
        node.run()
    except VirtualTimeStallError as exc:
        stalled = f"{exc}; crashed: {supervisor.crashed() or 'none'}"
        supervisor.record_stall(str(exc))
        log.error("bench: %s", stalled)
    finally:
        supervisor.stop()
        if isinstance(recorder, BackgroundRecorder):
            # Frames still arriving while nodes shut down are recorded too (a listening
            # recorder drains its own connection in close()).
            while (msg := bus.recv(0.2)) is not None:
                recorder(msg)
        recorder.close()
        bus.shutdown()
    run_window = (window["start"], window["end"]) if "end" in window else None
    result = RunResult(
        run_dir,
        recorder.path,
        recorder.frames,
        run_window,
        sequencer.phase.startup_failed,
        stalled or sequencer.phase.aborted,
        supervisor.summary(),
        tuple(n for n in names if node.rx.latest(f"{n}_Heartbeat") is None),
        clock="virtual" if virtual else "real",
        run_wall_time=wall["end"] - wall["start"] if "end" in wall else None,
        run_cpu=cpu.seconds,
        ended_by=sequencer.phase.ended_by,
        diagnostics=readout_summary(readout),
        execution="process" if scheduler is None else "co-scheduled",
        lockstep={}
        if scheduler is None
        else {"releases": scheduler.hub.releases, "grants": scheduler.hub.grants_given},
    )
    (run_dir / "summary.json").write_text(json.dumps(result.summary(), indent=2, default=str))
    return result
