"""The BENCH node's scenario state machine: init → run → readout → stop, broadcast in
BENCH_Control.

``next_phase`` is the pure decision; :class:`ScenarioSequencer` is the node application
around it. RUN ends after ``Timing.run_time``, or earlier when the scenario's finish condition
(``finish_when(rx)``, e.g. "the ego passed the end of its route") holds; a scenario with a
finish condition treats the run time as a safety net, and reaching it as a failure
(``Phase.ended_by``).

READOUT follows RUN when the bench has ECUs to read (canloop.diag.readout): every node keeps
running, as a vehicle stays powered on the bench while the tester reads its fault memory,
and STOP follows once the readout is done (or after ``Timing.readout_timeout``). RUN's window
ends where READOUT begins, so no metric sees the readout. An aborted run skips it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

from canloop.com.node import NodeState, Outputs, ScenarioState
from canloop.com.rx import Receiver


@dataclass(frozen=True)
class Timing:
    run_time: float  # seconds in RUN
    startup_timeout: float = 20.0  # seconds to wait for every heartbeat in INIT
    stop_time: float = 0.5  # seconds of STOP broadcast before the bench leaves
    readout_timeout: float = 10.0  # seconds READOUT may take at most (the readout's own
    # per-request timeouts end it sooner: 1 s per silent ECU, P2* after ResponsePending)


@dataclass(frozen=True)
class Phase:
    state: ScenarioState
    since: float  # clock time the state was entered
    run_started: float | None = None
    startup_failed: bool = False
    finished: bool = False
    aborted: str | None = None  # why the run was cut short (a node died, ...)
    ended_by: str | None = None  # how RUN ended: ENDED_BY_CONDITION or ENDED_BY_TIME


ENDED_BY_CONDITION = "finish condition"
ENDED_BY_TIME = "run time"


def next_phase(
    phase: Phase,
    now: float,
    all_nodes_up: bool,
    timing: Timing,
    *,
    done: bool = False,
    readout: bool = False,
    read: bool = False,
) -> Phase:
    """The phase after ``phase`` at ``now``; ``done``: the scenario's finish condition holds;
    ``readout``: READOUT follows RUN; ``read``: the readout has finished."""
    elapsed = now - phase.since
    if phase.state is ScenarioState.INIT:
        if all_nodes_up:
            return Phase(ScenarioState.RUN, now, run_started=now)
        if elapsed >= timing.startup_timeout:
            return Phase(ScenarioState.STOP, now, startup_failed=True)
    elif phase.state is ScenarioState.RUN:
        if done or elapsed >= timing.run_time:
            ended_by = ENDED_BY_CONDITION if done else ENDED_BY_TIME
            after = ScenarioState.READOUT if readout else ScenarioState.STOP
            return Phase(after, now, run_started=phase.run_started, ended_by=ended_by)
    elif phase.state is ScenarioState.READOUT:
        if read or elapsed >= timing.readout_timeout:
            return replace(phase, state=ScenarioState.STOP, since=now)
    elif elapsed >= timing.stop_time and not phase.finished:
        return replace(phase, finished=True)
    return phase


def abort(phase: Phase, now: float, reason: str) -> Phase:
    """Go to STOP at once (unless already stopping), remembering why."""
    if phase.state is ScenarioState.STOP:
        return phase
    return Phase(
        ScenarioState.STOP,
        now,
        phase.run_started,
        phase.state is ScenarioState.INIT,
        aborted=reason,
    )


class Readout(Protocol):
    """What runs in READOUT (canloop.diag.readout.FaultMemoryReadout)."""

    @property
    def done(self) -> bool: ...

    def start(self, now: float) -> None: ...


class ScenarioSequencer:
    period = 0.1

    def __init__(
        self,
        nodes: tuple[str, ...],
        timing: Timing,
        start: float,
        *,
        on_tick: Callable[[float, dict[str, bool]], str | None] | None = None,
        on_finished: Callable[[], None] | None = None,
        finish_when: Callable[[Receiver], bool] | None = None,
        readout: Readout | None = None,
    ) -> None:
        self.heartbeats = {node: f"{node}_Heartbeat" for node in nodes}
        self.timing = timing
        self.phase = Phase(ScenarioState.INIT, start)
        self.on_tick = on_tick
        self.on_finished = on_finished
        self.finish_when = finish_when
        self.readout = readout
        self.stop_time: float | None = None  # clock time STOP was entered

    def step(self, now: float, rx: Receiver) -> Outputs:
        # A node whose last heartbeat said "stopping" has signed off, not gone silent (in
        # virtual time the stop phase passes before its process has even exited).
        alive = {
            node: rx.valid(hb, now) or _node_state(rx, hb) == NodeState.STOPPING
            for node, hb in self.heartbeats.items()
        }
        # RUN starts only when every node says it is RUNNING: alive *and* all its inputs
        # valid (a node still starting up, or waiting for inputs, holds the start back).
        running = all(
            alive[node] and _node_state(rx, hb) == NodeState.RUNNING
            for node, hb in self.heartbeats.items()
        )
        before = self.phase.state
        if self.on_tick:
            reason = self.on_tick(now, alive)
            if reason:
                self.phase = abort(self.phase, now, reason)
        done = (
            self.phase.state is ScenarioState.RUN
            and self.finish_when is not None
            and self.finish_when(rx)
        )
        readout = self.readout
        self.phase = next_phase(
            self.phase,
            now,
            running,
            self.timing,
            done=done,
            readout=readout is not None,
            read=readout is not None and readout.done,
        )
        if readout is not None and self.phase.state is ScenarioState.READOUT:
            readout.start(now)  # once; it then runs on the node's loop
        if self.phase.state is ScenarioState.STOP and before is not ScenarioState.STOP:
            self.stop_time = now
        if self.phase.finished and self.on_finished:
            self.on_finished()
        started = self.phase.run_started
        sim_time = 0.0 if started is None else now - started
        return {"BENCH_Control": {"ScenarioState": int(self.phase.state), "SimTime": sim_time}}


def _node_state(rx: Receiver, heartbeat: str) -> int:
    snap = rx.latest(heartbeat)
    return int(snap.signals["NodeState"]) if snap is not None else int(NodeState.INIT)
