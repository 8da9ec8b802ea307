"""Supervision into the fault memory: every check behind a DTC reports once per cycle.

A DTC's ``check`` (dbc/diag/<ecu>.toml) names what reports it:

- ``timeout:MSG`` — COM's receive timeout: failed while MSG (any instance of a multiplexed
  one) is missing or timed out, as the node's own state judges it
  (``Receiver.invalid_messages``); not tested where COM does not supervise MSG (a message
  this node's configuration does not expect, e.g. SPaT in a scenario without signals); and
  for a message not yet received since the node's (re)start, not tested until the bench
  says RUN (AUTOSAR COM's first timeout, in the bench's terms: a partner that boots later
  is not missing; after RUN, every node is up and a message never seen is);
- ``crc:MSG``, ``counter:MSG``, ``length:MSG``, ``range:MSG``, ``secoc:MSG`` — COM's receive
  checks: failed in a cycle in which a frame of MSG was rejected for that reason, passed in
  one in which MSG was accepted and none was rejected, not tested otherwise;
- anything else — the application's own checks (``app.diagnostic_checks(now)``, a mapping
  from check to True = failed, False = passed; a check it does not report is not tested).

Nothing is reported during the node's start-up grace (its inputs may not have arrived yet),
as an ECU's DEM waits for its monitors' enable conditions.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from canloop.com.node import CONTROL_MESSAGE, ScenarioState
from canloop.com.rx import Receiver
from canloop.diag.description import DiagDescription
from canloop.diag.fault_memory import FaultMemory

SUPERVISION_PERIOD_S = 0.1  # one report per check per cycle
RECEIVE_CHECKS = ("crc", "counter", "length", "range", "secoc")


@dataclass
class Supervision:
    description: DiagDescription
    memory: FaultMemory
    receiver: Callable[[], Receiver]  # the node's current one (an ECUReset makes a new one)
    in_grace: Callable[[float], bool]
    snapshot: Callable[[], Mapping[int, float]]
    app_checks: Callable[[float], Mapping[str, bool]] = lambda now: {}
    next_cycle: float = float("-inf")
    cycles: int = 0
    _seen: dict[tuple[str, str], int] = field(default_factory=dict)
    _accepted: dict[str, int] = field(default_factory=dict)

    def due(self, now: float) -> bool:
        return now >= self.next_cycle

    def cycle(self, now: float) -> None:
        """One supervision cycle: every DTC's check reports (or is not tested)."""
        self.next_cycle = max(self.next_cycle + SUPERVISION_PERIOD_S, now)
        if self.in_grace(now):
            return
        self.cycles += 1
        rx = self.receiver()
        app = self.app_checks(now)
        invalid = set(rx.invalid_messages(now))
        control = rx.latest(CONTROL_MESSAGE)
        running = control is not None and control.signals["ScenarioState"] != ScenarioState.INIT
        seen = {name for name, _ in rx.snapshots}
        accepted: dict[str, int] = {}  # frames accepted so far, per message (all instances)
        for (name, _), snap in rx.snapshots.items():
            accepted[name] = accepted.get(name, 0) + snap.count
        for dtc in self.description.dtcs.values():
            kind, _, message = dtc.check.partition(":")
            result: bool | None
            if kind == "timeout":
                if message not in rx.timeouts or (message not in seen and not running):
                    result = None  # not supervised here / its sender may still be booting
                else:
                    result = message in invalid
            elif kind in RECEIVE_CHECKS:
                failures = rx.failures.get((message, kind), 0)
                before = self._seen.get((message, kind), 0)
                failed = failures > (before if failures >= before else 0)  # 0: a new receiver
                self._seen[(message, kind)] = failures
                now_accepted, was = accepted.get(message, 0), self._accepted.get(message, 0)
                fresh = now_accepted > (was if now_accepted >= was else 0)
                result = True if failed else (False if fresh else None)
            else:
                result = app.get(dtc.check)
            if result is not None:
                self.memory.report(dtc.code, result, self.snapshot)
        self._accepted = accepted
