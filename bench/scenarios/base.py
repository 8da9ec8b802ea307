"""What a scenario is: a process table, a run time, its options, and how it is judged.

A scenario declares its node processes with their default arguments; its
:class:`ScenarioOption` s (``canloop run SCENARIO --seed 3``) rewrite one argument of one
process (:meth:`Scenario.configure`). After the run, the scenario's ``metrics`` function
turns the trace (and the nodes' stats files) into numbers, ``criteria`` judges them, and
``report`` draws report.png. ``finish_when`` ends RUN early (e.g. at the end of the route);
``run_time`` is then a safety net whose expiry counts as a failure.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from bench.analysis.run_context import RunContext, Verdicts
from bench.scenarios.processes import ProcessSpec
from canloop.com.rx import Receiver
from canloop.faults import FaultPlan

__all__ = ["RunContext", "Scenario", "ScenarioOption", "ScenarioOptionError", "Verdicts"]


class ScenarioOptionError(ValueError):
    """A run option the scenario does not have, or a bad value; the message names it."""


@dataclass(frozen=True)
class ScenarioOption:
    """``canloop run SCENARIO --NAME VALUE``, passed to ``node`` as ``flag VALUE``."""

    name: str  # the option's name on the command line (without --), e.g. "seed"
    node: str  # the process it configures; SERVICES: the scenario's services read it
    flag: str  # the process's own option, e.g. "--seed"
    default: str
    help: str
    choices: tuple[str, ...] = ()
    check: Callable[[str], object] = str  # raises ValueError on a bad value (e.g. int)

    def validated(self, value: str) -> str:
        if self.choices and value not in self.choices:
            raise ScenarioOptionError(
                f"--{self.name} {value!r}: choose from {', '.join(self.choices)}"
            )
        try:
            self.check(value)
        except (ValueError, argparse.ArgumentTypeError) as exc:  # canloop.argtypes' checks
            message = str(exc)
            if not message.startswith(f"--{self.name}"):
                message = f"--{self.name} {value!r}: {message}"
            raise ScenarioOptionError(message) from None
        return value


SERVICES = ""  # ScenarioOption.node of an option that no node takes: the services read it


@dataclass(frozen=True)
class ServiceContext:
    """What a scenario's services are started with."""

    run_dir: Path
    values: Mapping[str, str]  # the scenario's option values
    virtual: bool
    faults: FaultPlan | None = None  # the run's fault plan (its link faults are services')


#: Starts what a run needs beside its nodes (the cloud planner and its link), and yields
#: arguments to add to nodes' command lines (node name -> arguments); stops them at the end.
ServicesFunction = Callable[[ServiceContext], AbstractContextManager[Mapping[str, tuple[str, ...]]]]
#: Records a run's services kept beside the bus, by MCAP topic: (run time in s, a JSON
#: value) each; an MCAP trace gets them as channels after the run (run_scenario).
RecordingsFunction = Callable[[Path], Mapping[str, list[tuple[float, Any]]]]
MetricsFunction = Callable[[RunContext], dict[str, Any]]
CriteriaFunction = Callable[[dict[str, Any]], Verdicts]
ReportFunction = Callable[[RunContext, dict[str, Any], Path], None]


def _no_report(_context: RunContext, _metrics: dict[str, Any], _path: Path) -> None:
    return None


def _no_metrics(_context: RunContext) -> dict[str, Any]:
    return {}


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    run_time: float  # s in RUN; with finish_when, the most RUN may take
    processes: tuple[ProcessSpec, ...]
    criteria: CriteriaFunction
    metrics: MetricsFunction = _no_metrics
    report: ReportFunction = _no_report
    finish_when: Callable[[Receiver], bool] | None = None
    options: tuple[ScenarioOption, ...] = ()
    services: ServicesFunction | None = None
    recordings: RecordingsFunction | None = None
    #: the option values :attr:`processes` are configured with
    values: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        nodes = {p.name for p in self.processes}
        for option in self.options:
            if option.node != SERVICES and option.node not in nodes:
                raise ValueError(f"scenario {self.name!r}: option {option.name} for no node")
        defaults = {o.name: o.default for o in self.options}
        object.__setattr__(self, "values", {**defaults, **self.values})

    def configure(self, values: Mapping[str, str | None]) -> Scenario:
        """The scenario with its processes' arguments set from ``values`` (None: default)."""
        known = {o.name: o for o in self.options}
        given = {k: v for k, v in values.items() if v is not None}
        unknown = sorted(set(given) - set(known))
        if unknown:
            have = ", ".join(f"--{n}" for n in known) or "none"
            raise ScenarioOptionError(
                f"scenario {self.name!r} has no option {', '.join('--' + n for n in unknown)} "
                f"(options: {have})"
            )
        chosen = {**self.values, **{k: known[k].validated(v) for k, v in given.items()}}
        processes = []
        for spec in self.processes:
            args = spec.args
            for option in self.options:
                if option.node == spec.name:
                    args = with_argument(args, option.flag, chosen[option.name])
            processes.append(replace(spec, args=args))
        return replace(self, processes=tuple(processes), values=chosen)

    def without(self, names: set[str]) -> tuple[ProcessSpec, ...]:
        unknown = names - {p.name for p in self.processes}
        if unknown:
            raise ValueError(
                f"scenario {self.name!r} has no node {sorted(unknown)} "
                f"(nodes: {[p.name for p in self.processes]})"
            )
        return tuple(p for p in self.processes if p.name not in names)

    @property
    def nodes(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.processes)


def with_argument(args: tuple[str, ...], flag: str, value: str) -> tuple[str, ...]:
    """``args`` with ``flag value`` set: the value after an existing ``flag`` replaced, or
    the pair appended."""
    if flag in args:
        at = args.index(flag)
        if at + 1 >= len(args):
            raise ValueError(f"{flag} is the last argument in {args}: it has no value")
        return (*args[: at + 1], value, *args[at + 2 :])
    return (*args, flag, value)
