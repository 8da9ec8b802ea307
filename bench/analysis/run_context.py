"""A finished run as a scenario's metrics, criteria and report see it, and what its
criteria say (:data:`Verdicts`). Below the scenarios (bench/scenarios) and the catalogue's
judging (bench/catalogue/judge.py), which both work on it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import can

from bench.trace import Trace, read_trace
from canloop.com.matrix import Matrix

#: criterion name -> (passed, measured, limit as text)
Verdicts = dict[str, tuple[bool, float, str]]


@dataclass(frozen=True)
class RunContext:
    """A finished run as a scenario's metrics and report see it (read back from its files)."""

    trace_path: Path
    matrix: Matrix
    window: tuple[float, float]  # bus time of RUN start and STOP
    nodes: Mapping[str, Any]  # the supervisor's records, with each node's stats
    virtual: bool  # virtual time: no CPU times on the bus, they are in the stats
    options: Mapping[str, str]  # the scenario options of this run

    @cached_property
    def messages(self) -> list[can.Message]:
        """The whole recorded trace as python-can messages (read once)."""
        return read_trace(self.trace_path)

    @cached_property
    def trace(self) -> Trace:
        """The whole recorded trace, decoded."""
        return Trace.from_messages(self.messages, self.matrix)

    @cached_property
    def run_trace(self) -> Trace:
        """The trace cut to RUN (start to STOP)."""
        return self.trace.window(*self.window)
