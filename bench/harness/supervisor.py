"""Start, watch and stop node processes — and inject node faults into them.

Two independent signs of life per node: the OS process (exit code) and its heartbeat on
the bus (through the bench node's supervised reception: lost after 3 missed 100 ms cycles).
Each change is logged with the time and kept in the run summary.

Node faults (``kill``, ``hang``, ``restart`` in a process's fault plan, see
:mod:`canloop.faults.plan`) are injected at their scenario time, on the bench's tick
(every 0.1 s of bench time), and each is followed up in the summary
(``nodes.NODE.node_faults``): when the supervisor noticed (heartbeat lost), how long after
the injection that was, when the node came back.

- ``kill``: SIGKILL. An expected exit: the run goes on (an unexpected exit aborts it).
- ``hang``: SIGSTOP, and SIGCONT ``end - start`` seconds of *wall* time later. In real time
  that is the scenario window. In virtual time a stopped participant freezes the clock of
  the whole bench (lockstep), so no scenario time passes while it hangs: the others simply
  wait, and a hang longer than ``bench.harness.run.VIRTUAL_STALL_TIMEOUT`` aborts the run with the
  hub's word on who holds the clock back (:meth:`Supervisor.record_stall`).
- ``restart``: SIGKILL at ``start``, the same command again at ``end`` (its log continues in
  the same file). In virtual time the bench holds the clock until the new process has
  joined the bus and logged ``NODE: running`` (the node runtime's start line), so the
  restart happens at the same virtual time in every run.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from bench.scenarios.processes import ProcessSpec
from canloop.busspec import BusSpecError, parse_bus_spec
from canloop.com.matrix import Matrix
from canloop.faults.plan import Fault, FaultPlan
from canloop.lifeline import child_environment

log = logging.getLogger(__name__)

RESTART_JOIN_TIMEOUT = 60.0  # s of wall time for a restarted node to come up (virtual time)
_STALL_RUNNING = re.compile(r"still running: ([\w,]+)")


@dataclass
class NodeFaultRecord:
    fault: str  # the plan entry's label
    kind: str
    injected_at: float  # scenario time the plan gives, s
    applied_at: float | None = None  # scenario time the bench's tick actually sent it
    detected_at: float | None = None  # scenario time the heartbeat was seen lost
    detection_s: float | None = None  # detected_at - injected_at
    resumed_at: float | None = None  # SIGCONT sent / process started again
    recovered_at: float | None = None  # heartbeat valid again
    hung_bench: bool = False  # virtual time stopped on it (see record_stall)


@dataclass
class NodeRecord:
    name: str
    argv: list[str]
    pid: int = 0
    started: float = 0.0
    exit_code: int | None = None
    exited_at: float | None = None
    heartbeat_ok: bool = False
    expected_exit: bool = False  # killed by its fault plan: not a crash
    events: list[dict[str, Any]] = field(default_factory=list)
    node_faults: list[NodeFaultRecord] = field(default_factory=list)
    restarts: list[dict[str, Any]] = field(default_factory=list)  # earlier processes

    def event(self, t: float, what: str, sim_t: float | None = None) -> None:
        entry: dict[str, Any] = {"t": round(t, 3), "event": what}
        if sim_t is not None:
            entry["sim_t"] = round(sim_t, 3)
        self.events.append(entry)


@dataclass
class _Pending:
    at: float  # scenario time
    action: str  # "kill", "stop", "start"
    fault: Fault
    record: NodeFaultRecord


class Supervisor:
    def __init__(
        self, specs: Iterable[ProcessSpec], bus_spec: str, dbc: str, log_dir: Path
    ) -> None:
        self.specs = list(specs)
        self.bus_spec = bus_spec
        self.dbc = dbc
        self.log_dir = log_dir
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self.records: dict[str, NodeRecord] = {}
        self._logs: list[IO[bytes]] = []
        self.t0 = time.monotonic()
        try:
            self.virtual = parse_bus_spec(bus_spec).is_virtual_time
        except BusSpecError:
            self.virtual = False
        self.sim_time: float | None = None  # scenario time of the last poll
        self.stalled_by: list[str] = []
        self._pending: list[_Pending] = []
        self._timers: list[threading.Timer] = []
        self._hung: set[str] = set()

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    # -- processes -----------------------------------------------------------------------
    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for spec in self.specs:
            self._spawn(spec)
            self._plan_node_faults(spec)

    def _argv(self, spec: ProcessSpec) -> list[str]:
        return [*spec.argv(self.bus_spec, self.dbc), "--stats-out", str(self.stats_path(spec.name))]

    def _spawn(self, spec: ProcessSpec) -> Any:  # a Popen, or what _launch gives instead
        argv = self._argv(spec)
        again = spec.name in self.records
        log_path = self.log_dir / f"{spec.name}.log"
        log_offset = log_path.stat().st_size if again and log_path.exists() else 0
        log_file = log_path.open("ab" if again else "wb")
        self._logs.append(log_file)
        proc = self._launch(spec, argv, log_file)
        self.processes[spec.name] = proc
        if again:
            record = self.records[spec.name]
            record.restarts.append(
                {
                    "pid": record.pid,
                    "exit_code": record.exit_code,
                    "exited_at": record.exited_at,
                    "log_offset": log_offset,  # where the new process's log begins
                }
            )
            record.pid, record.exit_code, record.exited_at = proc.pid, None, None
            record.expected_exit = False
            record.event(self.elapsed(), f"restarted pid {proc.pid}", self.sim_time)
        else:
            record = NodeRecord(spec.name, argv, proc.pid, self.elapsed())
            record.event(record.started, f"started pid {proc.pid}")
            self.records[spec.name] = record
        return proc

    def _launch(self, spec: ProcessSpec, argv: list[str], log_file: IO[bytes]) -> Any:
        """Start one node (a ``subprocess.Popen``, or what behaves like one)."""
        return subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=child_environment(),  # a SIGKILLed bench takes its nodes with it
        )

    def _plan_node_faults(self, spec: ProcessSpec) -> None:
        if not spec.faults:
            return
        plan = FaultPlan.load(spec.faults, Matrix.load(self.dbc))
        for fault in plan.node_faults(spec.name):
            record = NodeFaultRecord(fault.label, fault.kind, fault.start)
            self.records[spec.name].node_faults.append(record)
            first = "stop" if fault.kind == "hang" else "kill"
            self._pending.append(_Pending(fault.start, first, fault, record))
            if fault.kind == "restart":
                at = fault.end if math.isfinite(fault.end) else fault.start
                self._pending.append(_Pending(at, "start", fault, record))
        self._pending.sort(key=lambda p: p.at)

    # -- the bench's tick ----------------------------------------------------------------
    def poll(
        self,
        heartbeats_valid: dict[str, bool],
        *,
        now: float | None = None,
        run_started: float | None = None,
    ) -> None:
        """Notice exits and heartbeat changes since the last call; inject due node faults.

        ``now`` and ``run_started`` are bench clock times (virtual in virtual time): the
        scenario time is their difference.
        """
        wall = self.elapsed()
        sim = now - run_started if now is not None and run_started is not None else None
        self.sim_time = sim
        self.notice_exits(wall, sim)
        for name in self.processes:
            record = self.records[name]
            ok = heartbeats_valid.get(name, False)
            if ok != record.heartbeat_ok:
                record.heartbeat_ok = ok
                record.event(wall, "heartbeat ok" if ok else "heartbeat lost", sim)
                self._follow_up(record, ok, sim)
                if not ok and record.exit_code is None:
                    when = f"t={wall:.3f} s" + (
                        f" (scenario {sim:.3f} s)" if sim is not None else ""
                    )
                    log.error("node %s: heartbeat lost at %s", name, when)
        if sim is not None:
            self._inject_due(sim)

    def notice_exits(self, wall: float, sim: float | None) -> None:
        """Record the exit of every node that has exited since the last look."""
        for name, proc in self.processes.items():
            record = self.records[name]
            code = proc.poll()
            if code is not None and record.exit_code is None:
                record.exit_code, record.exited_at = code, wall
                record.event(wall, f"exited with code {code}", sim)
                log.log(
                    logging.INFO if code == 0 or record.expected_exit else logging.ERROR,
                    "node %s exited with code %s at t=%.3f s",
                    name,
                    code,
                    wall,
                )

    def _follow_up(self, record: NodeRecord, ok: bool, sim: float | None) -> None:
        if sim is None:
            return
        for fault in record.node_faults:
            if sim < fault.injected_at:
                continue
            if not ok and fault.detected_at is None:
                fault.detected_at = sim
                fault.detection_s = round(sim - fault.injected_at, 6)
                log.warning(
                    "node %s: %s noticed at scenario %.3f s, %.3f s after it was injected",
                    record.name,
                    fault.kind,
                    sim,
                    fault.detection_s,
                )
            elif ok and fault.detected_at is not None and fault.recovered_at is None:
                fault.recovered_at = sim

    def _inject_due(self, sim: float) -> None:
        while self._pending and self._pending[0].at <= sim:
            pending = self._pending.pop(0)
            name = pending.fault.node
            assert name is not None
            record = self.records[name]
            proc = self.processes[name]
            what = f"fault {pending.fault.label}: {pending.action}"
            if pending.record.applied_at is None:
                pending.record.applied_at = sim  # a tick late at most: judge detection from it
            record.event(self.elapsed(), what, sim)
            log.warning("node %s: %s at scenario %.3f s", name, what, sim)
            if pending.action == "kill":
                record.expected_exit = True
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGKILL)
                proc.wait()
            elif pending.action == "stop":
                self._hang(name, proc, pending)
            else:
                spec = next(s for s in self.specs if s.name == name)
                pending.record.resumed_at = sim
                new = self._spawn(spec)
                if self.virtual:
                    self._wait_until_running(name, new)

    def _hang(self, name: str, proc: subprocess.Popen[bytes], pending: _Pending) -> None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGSTOP)
        self._hung.add(name)
        seconds = pending.fault.end - pending.fault.start
        if not math.isfinite(seconds):
            return  # hung until the bench stops it

        def resume() -> None:
            if name in self._hung:
                self._hung.discard(name)
                pending.record.resumed_at = pending.fault.end
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGCONT)

        timer = threading.Timer(seconds, resume)
        timer.daemon = True
        timer.start()
        self._timers.append(timer)

    def _wait_until_running(self, name: str, proc: subprocess.Popen[bytes]) -> None:
        """Hold the bench (and so virtual time) until the restarted node runs."""
        path = self.log_dir / f"{name}.log"
        offset = int(self.records[name].restarts[-1]["log_offset"])
        marker = f"{name}: running".encode()
        deadline = time.monotonic() + RESTART_JOIN_TIMEOUT
        while time.monotonic() < deadline and proc.poll() is None:
            with path.open("rb") as handle:
                handle.seek(offset)
                if marker in handle.read():
                    return
            time.sleep(0.05)
        log.error(
            "node %s: restarted process did not come up within %.0f s", name, RESTART_JOIN_TIMEOUT
        )

    def record_stall(self, text: str) -> None:
        """The hub said virtual time stopped: name the nodes that held it back."""
        found = _STALL_RUNNING.search(text)
        names = found.group(1).split(",") if found else []
        self.stalled_by = [n for n in names if n]
        for name in self.stalled_by:
            record = self.records.get(name)
            if record is None:
                continue
            hung = " (hung by its fault plan)" if name in self._hung else ""
            record.event(self.elapsed(), f"held virtual time back{hung}", self.sim_time)
            for fault in record.node_faults:
                if fault.kind == "hang" and fault.resumed_at is None:
                    fault.hung_bench = True

    def crashed(self) -> str | None:
        """A description of the first node that exited on its own, if any."""
        for name, record in self.records.items():
            if record.exit_code is not None and not record.expected_exit:
                return (
                    f"node {name} exited with code {record.exit_code} at t={record.exited_at:.1f} s"
                )
        return None

    def alive(self) -> list[str]:
        return [n for n, p in self.processes.items() if p.poll() is None]

    def stop(self, grace: float = 5.0) -> None:
        """Wait ``grace`` for nodes to exit on their own, then SIGTERM, then SIGKILL."""
        for timer in self._timers:
            timer.cancel()
        for name in sorted(self._hung):  # a stopped process cannot even die of SIGTERM
            self.records[name].event(self.elapsed(), "sent SIGCONT", self.sim_time)
            with contextlib.suppress(ProcessLookupError):
                self.processes[name].send_signal(signal.SIGCONT)
        self._hung.clear()
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            deadline = time.monotonic() + grace
            for name in self.alive():
                if sig is not None:
                    self.records[name].event(self.elapsed(), f"sent {sig.name}")
                    with contextlib.suppress(ProcessLookupError):
                        self.processes[name].send_signal(sig)
            for proc in self.processes.values():
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(max(0.0, deadline - time.monotonic()))
            self.poll({n: False for n in self.processes})
            if not self.alive():
                break
        for handle in self._logs:
            handle.close()

    def stats_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.stats.json"

    def node_stats(self, name: str) -> dict[str, Any] | None:
        """What the node reported about itself when it stopped (None if it never did)."""
        try:
            loaded: dict[str, Any] = json.loads(self.stats_path(name).read_text())
        except (OSError, ValueError):
            return None
        return loaded

    def summary(self) -> dict[str, Any]:
        return {
            name: {
                **vars(record),
                "node_faults": [vars(f) for f in record.node_faults],
                "stats": self.node_stats(name),
            }
            for name, record in self.records.items()
        }
