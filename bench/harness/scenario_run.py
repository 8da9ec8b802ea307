"""Run a configured scenario once and judge it from its trace: what ``canloop run`` and
``canloop compare`` both do.

The run folder gets the trace, ``summary.json`` (the bench's record, the scenario and its
options, metrics, criteria, per-node stats) and ``report.png`` (the scenario's figure).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from bench.harness.run import RunResult, run_bench
from bench.harness.sequencer import ENDED_BY_TIME, Timing
from bench.scenarios.base import RunContext, Scenario, ServiceContext, Verdicts
from bench.trace.mcap_io import add_json_channel
from canloop.busspec import parse_bus_spec
from canloop.com.matrix import Matrix
from canloop.com.rx import Receiver
from canloop.faults import FaultPlan

FINISHED_IN_TIME = "finished before the max run time"


@dataclass
class JudgedRun:
    scenario: Scenario
    result: RunResult
    metrics: dict[str, Any] = field(default_factory=dict)
    verdicts: Verdicts = field(default_factory=dict)

    @property
    def run_dir(self) -> Path:
        return self.result.run_dir

    @property
    def passed(self) -> bool:
        return self.result.ok and bool(self.verdicts) and all(v[0] for v in self.verdicts.values())

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "options": dict(self.scenario.values),
            **self.result.summary(),
        }
        if self.result.ok:
            out["metrics"] = self.metrics
            out["criteria"] = {
                k: {"passed": ok, "measured": v, "limit": lim}
                for k, (ok, v, lim) in self.verdicts.items()
            }
        return out


def judge(
    scenario: Scenario, result: RunResult, matrix: Matrix, *, virtual: bool, run_time: float
) -> tuple[dict[str, Any], Verdicts, RunContext]:
    """The scenario's metrics and verdicts of a finished run (``result.ok``)."""
    assert result.run_window is not None
    context = RunContext(
        trace_path=result.trace,
        matrix=matrix,
        window=result.run_window,
        nodes=result.nodes,
        virtual=virtual,
        options=scenario.values,
    )
    found = scenario.metrics(context)
    verdicts = scenario.criteria(found)
    if scenario.finish_when is not None:
        # The run time is a safety net there: reaching it means the scenario never finished.
        timed_out = result.ended_by == ENDED_BY_TIME
        verdicts[FINISHED_IN_TIME] = (not timed_out, float(timed_out), f"RUN < {run_time:.0f} s")
    return found, verdicts, context


def run_scenario(
    scenario: Scenario,
    *,
    bus_spec: str,
    matrix: Matrix,
    out: Path,
    clock: str = "real",
    startup_timeout: float = 30.0,
    duration: float | None = None,
    without: tuple[str, ...] = (),
    trace_name: str = "trace.log",
    progress: Callable[[float, Receiver], None] | None = None,
    execution: str = "process",
    faults: FaultPlan | None = None,
) -> JudgedRun:
    """Run ``scenario`` (already configured) into the existing folder ``out`` and judge it;
    its services (if it has any) run around the bench run, and what they recorded beside the
    bus joins an MCAP trace as channels (``Scenario.recordings``). ``faults``: the run's fault plan,
    already given to the nodes it concerns; the services take its link faults."""
    run_time = scenario.run_time if duration is None else duration
    virtual = clock == "virtual" or parse_bus_spec(bus_spec).is_virtual_time
    with contextlib.ExitStack() as stack:
        processes = scenario.without(set(without))
        if scenario.services is not None:
            extra = stack.enter_context(
                scenario.services(ServiceContext(out, scenario.values, virtual, faults))
            )
            processes = tuple(replace(p, args=(*p.args, *extra.get(p.name, ()))) for p in processes)
        result = run_bench(
            processes,
            bus_spec=bus_spec,
            matrix=matrix,
            timing=Timing(run_time=run_time, startup_timeout=startup_timeout),
            run_dir=out,
            trace_name=trace_name,
            wait_for=without,
            progress=progress,
            clock=clock,
            finish_when=scenario.finish_when,
            execution=execution,
        )
    if result.ok and scenario.recordings is not None and result.trace.suffix == ".mcap":
        assert result.run_window is not None
        run_start = result.run_window[0]
        for topic, entries in scenario.recordings(out).items():
            timed = [(run_start + t, value) for t, value in entries]
            add_json_channel(result.trace, topic, {"type": "object"}, timed)
    judged = JudgedRun(scenario, result)
    if result.ok:
        judged.metrics, judged.verdicts, context = judge(
            scenario, result, matrix, virtual=virtual, run_time=run_time
        )
        scenario.report(context, judged.metrics, out / "report.png")
    (out / "summary.json").write_text(json.dumps(judged.summary(), indent=2, default=str))
    return judged
