"""The node runtime every process runs: decode → compute → encode, on the node's clock.

One loop, no threads: wait for a frame or the next deadline (through the clock), feed
frames to the :class:`~canloop.com.rx.Receiver`, call the application at its period,
transmit due messages from :class:`~canloop.com.tx.TxState`, and send a heartbeat. A node
that receives ``BENCH_Control.ScenarioState == stop`` (or is asked to stop) sends a last
heartbeat saying ``stopping`` and returns.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Protocol

import can

from canloop.clock import Clock
from canloop.com.matrix import Matrix, MessageSpec
from canloop.com.rx import DEFAULT_TIMEOUT_CYCLES, Receiver, Snapshot
from canloop.com.secoc import KeyRing
from canloop.com.tx import PeriodicSchedule, TxState
from canloop.stats import median, percentile

log = logging.getLogger(__name__)

CONTROL_MESSAGE = "BENCH_Control"


class NodeState(enum.IntEnum):
    """Values of ``<NODE>_Heartbeat.NodeState`` (see the DBC value table)."""

    INIT = 0
    RUNNING = 1
    DEGRADED = 2
    STOPPING = 3
    FAULT = 4


class ScenarioState(enum.IntEnum):
    """Values of ``BENCH_Control.ScenarioState``. READOUT (after RUN, before STOP: the bench
    reads the ECUs' fault memory while every node keeps running) has the next free value, so
    that STOP keeps its value on a bench with real ECUs."""

    INIT = 0
    RUN = 1
    STOP = 2
    READOUT = 3


# What an application returns from a step: message name -> signals, or for a multiplexed
# message, message name -> {multiplexor value -> signals}.
Outputs = Mapping[str, Mapping[str, float] | Mapping[int, Mapping[str, float]]]


class Application(Protocol):
    """A node's compute step. ``period`` in seconds; ``step`` should stay a thin shell
    around a pure function of the decoded inputs and the time."""

    period: float

    def step(self, now: float, rx: Receiver) -> Outputs: ...

    # Optional: ``close()``, called once when the node's loop ends (Node._finish).


FrameListener = Callable[[MessageSpec, Snapshot], None]


class DiagnosticPort(Protocol):
    """What a node runs beside COM for its diagnostics (canloop.diag.port.DiagPort)."""

    ids: frozenset[int]

    def on_frame(self, msg: can.Message) -> None: ...

    def process(self, now: float) -> None: ...

    def next_deadline(self, now: float) -> float: ...


class Node:
    def __init__(
        self,
        name: str,
        matrix: Matrix,
        bus: can.BusABC,
        clock: Clock,
        *,
        transmits: Iterable[MessageSpec] | None = None,
        receives: Iterable[MessageSpec] | None = None,
        app: Application | None = None,
        timeout_cycles: float = DEFAULT_TIMEOUT_CYCLES,
        timeouts: Mapping[str, float] | None = None,
        stop_on_bench_stop: bool = True,
        cpu_figures_on_bus: bool = True,
        keys: KeyRing | None = None,
    ) -> None:
        """``keys``: for authenticated messages (default: the key file's, see
        :mod:`canloop.com.secoc`). ``cpu_figures_on_bus``: False in virtual time, where the
        heartbeat's DeadlineMisses (a CPU-time figure, which the machine's load changes)
        stays 0 so that a trace is byte-identical every time; the count is in stats()."""
        self.name = name
        self.cpu_figures_on_bus = cpu_figures_on_bus
        self.matrix = matrix
        self.bus = bus
        self.clock = clock
        self.app = app
        tx_specs = list(transmits if transmits is not None else matrix.sent_by(name))
        rx_specs = list(receives if receives is not None else matrix.received_by(name))
        self.heartbeat = matrix.heartbeat_of(name)
        if self.heartbeat is not None and self.heartbeat not in tx_specs:
            tx_specs.append(self.heartbeat)
        self.tx = TxState(tx_specs, keys=keys)

        def new_receiver() -> Receiver:
            return Receiver(
                matrix, rx_specs, timeout_cycles=timeout_cycles, timeouts=timeouts, keys=keys
            )

        self._new_receiver = new_receiver
        self.rx = self._new_receiver()
        self.state = NodeState.INIT
        self.listeners: list[FrameListener] = []  # called with every accepted snapshot
        self.taps: list[Callable[[can.Message], None]] = []  # called with every raw frame
        self.paused: set[str] = set()  # messages kept on schedule but not sent
        self.diagnostics: DiagnosticPort | None = None
        self._diagnostic_ids: frozenset[int] = frozenset()
        self.rx_enabled = True  # CommunicationControl may stop normal reception
        self.stop_on_bench_stop = stop_on_bench_stop and any(
            s.name == CONTROL_MESSAGE for s in rx_specs
        )
        self.started_at = math.nan
        self.app_steps = 0
        self.step_cpu: list[float] = []  # s of thread CPU time per application step
        self.cpu_overruns = 0  # steps whose CPU time exceeded the application period
        self.send_errors = 0  # frames the bus refused (bus-off, hub gone): counted, not fatal
        self._send_failing = False
        self._stop_requested = False
        self._schedule: PeriodicSchedule | None = None
        # Startup grace: inputs may be missing until every timeout has elapsed once.
        self._grace = max(self.rx.timeouts.values(), default=0.0)

    # -- control -------------------------------------------------------------------------
    def request_stop(self, *_args: object) -> None:
        """Ask the loop to finish (safe from a signal handler)."""
        self._stop_requested = True

    def attach_diagnostics(self, port: DiagnosticPort) -> None:
        """Hand the frames of ``port.ids`` to ``port`` and run it from the loop."""
        self.diagnostics = port
        self._diagnostic_ids = frozenset(port.ids)

    def transmit(self, frame: can.Message) -> None:
        """Send one frame now, outside COM (the diagnostic port's ISO-TP frames)."""
        self._send(frame, self.clock.now())

    def in_startup_grace(self, now: float) -> bool:
        """Whether inputs may still be missing because the node has only just started."""
        return not now - self.started_at >= self._grace  # NaN (not started): in grace

    def restart(self) -> None:
        """An ECU reset: reception and supervision start afresh, with the start-up grace
        again; the transmit schedule keeps its phase."""
        self.rx = self._new_receiver()
        self.started_at = self.clock.now()
        self.state = NodeState.INIT
        self.rx_enabled = True
        self.paused = set()

    def set(self, message: str, signals: Mapping[str, float], mux: int | None = None) -> None:
        self.tx.update(message, signals, mux)

    def send_now(self, message: str) -> None:
        """Transmit ``message`` immediately (event-triggered), outside its cycle."""
        for frame in self.tx.frames(message, self.clock.now()):
            self.bus.send(frame)

    # -- the loop ------------------------------------------------------------------------
    def run(self, duration: float | None = None) -> None:
        clock = self.clock
        start = clock.now()
        self.started_at = start
        end = math.inf if duration is None else start + duration
        schedule = self._schedule = PeriodicSchedule(self.tx.specs.values(), start)
        next_app = start if self.app else math.inf
        app_slot = 0
        period = self.app.period if self.app else math.inf
        log.info(
            "%s: running (%d tx, %d rx messages)",
            self.name,
            len(self.tx.specs),
            len(self.rx.subscribed),
        )
        while not self._stop_requested:
            now = clock.now()
            if now >= end:
                break
            if now >= next_app:
                self._step_app(now)
                app_slot += 1
                next_app = start + app_slot * period  # no drift from repeated addition
                if next_app <= now:  # overran a whole period: skip, keep phase
                    missed = math.floor((now - next_app) / period) + 1
                    self.tx.stats.deadlines_missed += missed
                    app_slot += missed
                    next_app = start + app_slot * period
            for name in schedule.due(now):
                if name in self.paused:
                    continue
                if name == (self.heartbeat.name if self.heartbeat else None):
                    self._update_heartbeat(now)
                for frame in self.tx.frames(name, now):
                    self._send(frame, now)
            deadline = min(schedule.next_deadline(), next_app, end)
            if self.diagnostics is not None:
                self.diagnostics.process(now)
                deadline = min(deadline, self.diagnostics.next_deadline(now))
            msg = clock.wait_for_frame(self.bus, deadline)
            while msg is not None:
                self._on_frame(msg, clock.now())
                msg = self.bus.recv(0.0)  # drain what has already arrived
        self._finish()

    def _send(self, frame: can.Message, now: float) -> None:
        """Send one scheduled frame. A refused send (controller bus-off, a hub that went
        away) loses that frame only: the node keeps its schedule, its application and its
        reception running, logs the first failure and the recovery, and counts the frames
        — as an ECU's COM stack does while its CAN controller is bus-off."""
        try:
            self.bus.send(frame)
        except can.CanError as exc:
            self.send_errors += 1
            if not self._send_failing:
                self._send_failing = True
                log.warning("%s: send failing at %.3f s: %s", self.name, now, exc)
            return
        if self._send_failing:
            self._send_failing = False
            log.warning(
                "%s: sending again at %.3f s (%d frames lost so far)",
                self.name,
                now,
                self.send_errors,
            )

    def _step_app(self, now: float) -> None:
        assert self.app is not None
        started = time.thread_time()
        outputs = self.app.step(now, self.rx)
        # CPU time, not wall time: what the step costs whatever else shares the core. In
        # virtual time a step takes no bus time at all, so this is how slow code still shows.
        cpu = time.thread_time() - started
        self.step_cpu.append(cpu)
        if cpu > self.app.period:
            self.cpu_overruns += 1
            log.warning(
                "%s: step at %.3f s took %.1f ms CPU, period %.1f ms (deadline miss)",
                self.name,
                now,
                cpu * 1e3,
                self.app.period * 1e3,
            )
        self.app_steps += 1
        for message, signals in outputs.items():
            spec = self.tx.specs.get(message)
            if spec is None:
                raise KeyError(f"{self.name}: application output {message!r} is not sent by it")
            if spec.mux_signal is None:
                self.tx.update(message, signals)  # type: ignore[arg-type]
            else:
                for mux, instance in signals.items():
                    self.tx.update(message, instance, int(mux))  # type: ignore[arg-type]

    def _on_frame(self, msg: can.Message, now: float) -> None:
        for tap in self.taps:
            tap(msg)
        if msg.arbitration_id in self._diagnostic_ids and not msg.is_extended_id:
            assert self.diagnostics is not None
            self.diagnostics.on_frame(msg)
            return
        if not self.rx_enabled:
            return
        accepted = self.rx.feed(msg, now)
        if accepted is None:
            return
        spec, snap = accepted
        if (
            self.stop_on_bench_stop
            and spec.name == CONTROL_MESSAGE
            and int(snap.signals["ScenarioState"]) == ScenarioState.STOP
        ):
            log.info("%s: bench says stop", self.name)
            self._stop_requested = True
        for listener in self.listeners:
            listener(spec, snap)

    def _update_heartbeat(self, now: float) -> None:
        if now - self.started_at < self._grace:
            self.state = NodeState.INIT
        elif self.rx.invalid_messages(now):
            self.state = NodeState.DEGRADED
        else:
            self.state = NodeState.RUNNING
        assert self.heartbeat is not None
        self.tx.update(
            self.heartbeat.name,
            {
                "NodeState": int(self.state),
                "RxFaults": min(255, self.rx.stats.rejected),
                "DeadlineMisses": min(255, self.cpu_overruns) if self.cpu_figures_on_bus else 0,
            },
        )

    def stats(self) -> dict[str, object]:
        """What the node did, for the bench's summary (written by ``--stats-out``)."""
        cpu_ms = [cpu * 1e3 for cpu in self.step_cpu]
        app_stats = getattr(self.app, "stats", None)
        return {
            "node": self.name,
            "process_cpu_s": time.process_time(),
            "app_steps": self.app_steps,
            "step_cpu_ms": {
                "median": median(cpu_ms),
                "p99": percentile(cpu_ms, 99),
                "max": max(cpu_ms, default=math.nan),
            },
            "cpu_overruns": self.cpu_overruns,
            # Whose a missed deadline is: a step that took longer than its period in CPU
            # time is the application's; slots skipped on the wall clock beyond those are
            # the OS's (a stall of the process, e.g. a busy machine without SCHED_FIFO).
            "deadline_misses": {
                "application": self.cpu_overruns,
                "os": max(0, self.tx.stats.deadlines_missed - self.cpu_overruns),
            },
            "send_errors": self.send_errors,
            "tx": vars(self.tx.stats),
            # Cycle slots not sent because the node was more than a period late, per message:
            # how a starved node's lower rate on the wire is told apart from lost frames.
            "tx_slots_skipped": dict(self._schedule.skipped) if self._schedule else {},
            "rx": self.rx.stats.as_dict(),
            "app": app_stats() if callable(app_stats) else {},
            # The diagnostic port's counts (requests, replies, transport errors), if any.
            "diagnostics": vars(port_stats) if (port_stats := self._port_stats()) else {},
        }

    def _port_stats(self) -> object | None:
        return getattr(self.diagnostics, "stats", None) if self.diagnostics else None

    def _finish(self) -> None:
        # An application with work of its own (the MAB's MPC thread) ends it here, once:
        # after the last step, before anyone asks for its stats.
        close = getattr(self.app, "close", None)
        if callable(close):
            close()
        self.state = NodeState.STOPPING
        if self.heartbeat is not None:
            self.tx.update(self.heartbeat.name, {"NodeState": int(NodeState.STOPPING)})
            try:
                self.send_now(self.heartbeat.name)
            except can.CanError as exc:
                log.warning("%s: last heartbeat not sent: %s", self.name, exc)
        self.clock.leave()
        log.info(
            "%s: stopped; tx %s; rx %s",
            self.name,
            self.tx.stats,
            {k: v for k, v in self.rx.stats.as_dict().items() if v},
        )
