"""Virtual time vs real time: the same scenario, the same nodes, in the same run.

The figure is the real-time factor of the RUN window — scenario seconds per wall-clock
second between the bench's RUN and STOP frames (``RunResult.realtime_factor``) — for the
catch-up scenario (90 s) and the urban scenario (seed 1, eco, to the end of the route) in
virtual time, against the same scenario in real time (whose factor is 1 by construction;
measuring it checks the bench keeps up). Urban's real-time baseline runs the first 60 s of
the route only: the full route takes four minutes of wall time. Process start-up (imports,
DBC parsing, MPC build, SUMO network: the same in both modes) is reported separately as the
whole command's wall time.

Both scenarios also run co-scheduled (``--exec co-scheduled``: every node in the bench's
process, pinned to one core), against the process-mode factor of the same run: issue 17's
targets are 60x for the catch-up and 30x for urban there.

Each scenario also gets the CPU its processes spend in RUN (``RunResult.run_cpu``): the
budget the factor has to fit in, since ``CORES`` cores give ``CORES`` core-seconds per wall
second to the nodes, the hub and the bench together (see :mod:`bench.harness.cpu_meter`).
"""

from __future__ import annotations

import os
import tempfile
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bench.harness.cpu_meter import CORES
from bench.harness.run import RunResult, run_bench
from bench.harness.sequencer import Timing
from bench.perf.report import Row
from bench.scenarios import SCENARIOS
from canloop.com.matrix import Matrix
from canloop.stats import median

TARGET_FACTOR = 30.0  # issue 6: catch-up >= 30x real time in virtual time
URBAN_TARGET_FACTOR = 20.0  # issue 6: urban >= 20x
URBAN_REAL_TIME_WINDOW = 60.0  # s of RUN for urban's real-time baseline
CO_SCHEDULED_TARGET = 60.0  # issue 17: catch-up co-scheduled >= 60x on one core
URBAN_CO_SCHEDULED_TARGET = 30.0  # issue 17: urban co-scheduled >= 30x, SUMO included


def _run(
    clock: str,
    run_time: float,
    bitrate: int = 0,
    name: str = "catchup",
    execution: str = "process",
) -> tuple[RunResult, float]:
    scenario = SCENARIOS[name]
    spec = f"canloop:perf{uuid.uuid4().hex[:8]}"
    if bitrate:
        spec += f",bitrate={bitrate}"
    with tempfile.TemporaryDirectory(prefix="canloop-perf-") as tmp, _one_core(execution):
        started = time.monotonic()
        result = run_bench(
            scenario.processes,
            bus_spec=spec,
            matrix=Matrix.load(),
            timing=Timing(run_time=run_time, startup_timeout=60.0),
            run_dir=Path(tmp),
            clock=clock,
            finish_when=scenario.finish_when,
            execution=execution,
        )
        total = time.monotonic() - started
    if not result.ok:
        raise RuntimeError(f"{name} in {clock} time failed: {result.aborted}")
    return result, total


@contextmanager
def _one_core(execution: str) -> Iterator[None]:
    """A co-scheduled run on one core (issue 17's targets are per core): the bench process,
    and what it starts, pinned to the first core it may use; a process run as it is."""
    if execution != "co-scheduled":
        yield
        return
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(allowed)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, allowed)


def _co_scheduled_rows(
    label: str, co: list[RunResult], process: list[RunResult], target: float
) -> tuple[list[Row], dict[str, Any]]:
    """The co-scheduled RUN factor (one core) against process mode's (every core), measured
    in the same run, and the CPU each spent."""
    factors = [r.realtime_factor or 0.0 for r in co]
    base = median(r.realtime_factor or 0.0 for r in process)
    cpu = [sum(r.run_cpu.values()) for r in co]
    rows = [
        Row(
            "vtime",
            f"{label} co-scheduled on one core, RUN factor",
            "x real time",
            median(factors),
            base,
            f"process mode on {CORES} cores",
            True,
            f">= {target:.0f}x",
            median(factors) >= target,
        ),
        Row(
            "vtime",
            f"  {label} co-scheduled CPU in RUN",
            "core-s",
            median(cpu),
            median(sum(r.run_cpu.values()) for r in process),
            "process mode, all processes",
            False,
            "-",
            None,
        ),
    ]
    key = label.replace("-", "").replace(" ", "_")
    return rows, {f"{key}_co_scheduled_factors": factors, f"{key}_co_scheduled_cpu_s": cpu}


def _cpu_rows(
    label: str, virtual: list[RunResult], real: RunResult, run_time: float, target: float
) -> tuple[list[Row], dict[str, Any]]:
    """CPU of every process in RUN against the budget a factor of ``target`` leaves; the
    baseline is the real-time run's CPU, scaled to ``run_time`` s of RUN (urban's real-time
    run covers only the first minute)."""
    budget = run_time / target * CORES
    real_run = real.run_window[1] - real.run_window[0] if real.run_window else 0.0
    real_cpu = sum(real.run_cpu.values()) * run_time / real_run if real_run else 0.0
    totals = [sum(r.run_cpu.values()) for r in virtual]
    busy = [r.run_cores_busy or 0.0 for r in virtual]
    rows = [
        Row(
            "vtime",
            f"  {label} CPU of all processes in RUN",
            "core-s",
            median(totals),
            real_cpu or None,
            "real time, same RUN length",
            False,
            f"<= {budget:.1f} ({target:.0f}x)",
            median(totals) <= budget,
        ),
        Row(
            "vtime",
            f"  {label} cores busy in RUN",
            "cores",
            median(busy),
            None,
            "-",
            True,
            f"of {CORES}",
            None,
        ),
    ]
    names = sorted({name for r in virtual for name in r.run_cpu})
    per_process = {name: median(r.run_cpu.get(name, 0.0) for r in virtual) for name in names}
    return rows, {f"{label}_run_cpu_s": per_process, f"{label}_cpu_budget_s": budget}


def run(quick: bool = False) -> tuple[list[Row], dict[str, Any]]:
    run_time = 20.0 if quick else 90.0
    repeats = 1 if quick else 3
    real, real_total = _run("real", run_time)
    virtual = [_run("virtual", run_time) for _ in range(repeats)]
    timed, _ = _run("virtual", run_time, bitrate=500_000)
    factors = [r.realtime_factor or 0.0 for r, _ in virtual]
    factor = median(factors)
    real_factor = real.realtime_factor or 0.0
    rows = [
        Row(
            "vtime",
            f"catch-up {run_time:.0f} s, RUN factor",
            "x real time",
            factor,
            real_factor,
            "same scenario in real time",
            True,
            f">= {TARGET_FACTOR:.0f}x",
            factor >= TARGET_FACTOR,
        ),
        Row(
            "vtime",
            "  with 500 kbit/s timing model",
            "x real time",
            timed.realtime_factor or 0.0,
            real_factor,
            "same scenario in real time",
            True,
            "-",
            None,
        ),
        Row(
            "vtime",
            "  whole command incl. start-up",
            "s",
            median(t for _, t in virtual),
            real_total,
            "same scenario in real time",
            False,
            "-",
            None,
        ),
    ]
    cpu_rows, cpu_details = _cpu_rows(
        "catch-up", [r for r, _ in virtual], real, run_time, TARGET_FACTOR
    )
    rows += cpu_rows
    co = [_run("virtual", run_time, execution="co-scheduled")[0] for _ in range(repeats)]
    co_rows, co_details = _co_scheduled_rows(
        "catch-up", co, [r for r, _ in virtual], CO_SCHEDULED_TARGET
    )
    rows += co_rows
    cpu_details.update(co_details)
    urban_rows, urban_details = _urban(quick)
    rows += urban_rows
    details = {
        "run_time_s": run_time,
        "virtual_factors": factors,
        "virtual_run_wall_s": [r.run_wall_time for r, _ in virtual],
        "virtual_total_wall_s": [t for _, t in virtual],
        "timing_model_factor": timed.realtime_factor,
        "real_factor": real_factor,
        "real_total_wall_s": real_total,
        **cpu_details,
        **urban_details,
    }
    return rows, details


def _urban(quick: bool) -> tuple[list[Row], dict[str, Any]]:
    """Urban to the end of its route in virtual time, against its first minute in real time."""
    window = 20.0 if quick else URBAN_REAL_TIME_WINDOW
    real, _ = _run("real", window, name="urban")
    virtual = [
        _run("virtual", SCENARIOS["urban"].run_time, name="urban") for _ in range(1 if quick else 2)
    ]
    factors = [r.realtime_factor or 0.0 for r, _ in virtual]
    factor = median(factors)
    rows = [
        Row(
            "vtime",
            "urban seed 1 to the route end, RUN factor",
            "x real time",
            factor,
            real.realtime_factor or 0.0,
            f"first {window:.0f} s in real time",
            True,
            f">= {URBAN_TARGET_FACTOR:.0f}x",
            factor >= URBAN_TARGET_FACTOR,
        )
    ]
    run_lengths = [r.run_window[1] - r.run_window[0] for r, _ in virtual if r.run_window]
    cpu_rows, cpu_details = _cpu_rows(
        "urban", [r for r, _ in virtual], real, median(run_lengths), URBAN_TARGET_FACTOR
    )
    rows += cpu_rows
    co = [
        _run("virtual", SCENARIOS["urban"].run_time, name="urban", execution="co-scheduled")[0]
        for _ in range(1 if quick else 2)
    ]
    co_rows, co_details = _co_scheduled_rows(
        "urban", co, [r for r, _ in virtual], URBAN_CO_SCHEDULED_TARGET
    )
    rows += co_rows
    details = {
        **cpu_details,
        **co_details,
        "urban_virtual_factors": factors,
        "urban_virtual_run_s": run_lengths,
        "urban_real_factor": real.realtime_factor,
    }
    return rows, details
