"""``canloop run SCENARIO``: run a scenario, then judge it from its trace.

Writes DIR/trace.log (candump -L, every frame; ``--trace-format`` asc, blf or mcap instead),
DIR/summary.json (metrics, criteria, node events), DIR/report.png, and DIR/logs/<NODE>.log.
Exit code 0 only when every node came up, none crashed, and every pass criterion of the
scenario holds.

Scenario options (``--seed``, ``--controller``, ``--signals``) set the arguments of the
scenario's processes; a scenario refuses the ones it does not have. ``canloop run urban``
ends when the ego passes the end of its route (``--duration`` is then the safety net).

``--without MAB`` leaves nodes out so that real ECUs on ``--bus`` take their place; the
bench waits ``--wait`` seconds for their heartbeats before the scenario starts.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from bench.cli.commands import add_command
from bench.cloud_link.services import CloudServiceError
from bench.faults import check_nodes, with_faults
from bench.harness.co_scheduled import EXECUTIONS, CoScheduledError, check_plan
from bench.harness.run import TRACES_DIR, check_virtual_time, new_run_dir
from bench.harness.scenario_run import JudgedRun, run_scenario
from bench.scenarios import SCENARIOS
from bench.scenarios.base import Verdicts
from canloop import DEFAULT_DBC
from canloop.argtypes import positive_float
from canloop.busspec import DEFAULT_BUS_SPEC, BusSpecError, parse_bus_spec
from canloop.com.matrix import Matrix, MatrixError
from canloop.com.rx import Receiver
from canloop.diag.readout import format_readout
from canloop.faults import FaultPlan
from canloop.lifeline import die_with_parent

DEMO_SCENARIO = "catchup"
TRACE_FORMATS = ("log", "asc", "blf", "mcap")  # python-can's writers, and canloop's MCAP


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "run")
    parser.add_argument("scenario", choices=sorted(SCENARIOS))
    _add_options(parser)
    demo = add_command(sub, "demo")
    demo.set_defaults(scenario=DEMO_SCENARIO)
    _add_options(demo)


def _add_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="run folder (must not exist yet; default traces/<time>-<name>)",
    )
    parser.add_argument("--bus", default=DEFAULT_BUS_SPEC, help="bus spec (default %(default)s)")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.add_argument(
        "--without",
        action="append",
        default=[],
        metavar="NODE",
        help="do not start NODE: a real ECU on the bus takes its place",
    )
    parser.add_argument(
        "--wait",
        type=positive_float,
        default=60.0,
        help="seconds to wait for every heartbeat before the start (default %(default)s: "
        "the urban ENV warms SUMO traffic up first, slow on a loaded machine)",
    )
    parser.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="seconds in RUN (a scenario that ends by itself: the most it may take)",
    )
    parser.add_argument(
        "--clock",
        choices=("real", "virtual"),
        default="real",
        help="virtual: lockstep on the embedded bus, deterministic and faster than real time",
    )
    parser.add_argument(
        "--exec",
        dest="execution",
        choices=EXECUTIONS,
        default="process",
        help="co-scheduled (virtual time only): every node in this one process, the same "
        "trace byte for byte, less CPU; process (default): each node its own process",
    )
    parser.add_argument(
        "--trace-format",
        choices=TRACE_FORMATS,
        default="log",
        help="trace.<format> in the run folder (mcap adds DBC-decoded channels; "
        "default %(default)s)",
    )
    parser.add_argument(
        "--faults",
        type=Path,
        default=None,
        metavar="PLAN",
        help="fault plan (JSON/TOML, see canloop.faults.plan) injected into this run",
    )
    add_scenario_options(parser)
    parser.set_defaults(func=run)


#: Every scenario option any scenario has (each scenario refuses the ones it lacks).
SCENARIO_OPTIONS = {
    "seed": "traffic and sensor seed (catchup, urban; default 1)",
    "controller": "urban: eco (the eco-ACC MPC, default) or baseline (the IDM ACC)",
    "signals": "urban: plan (default) | events:FILE (ATSPM hi-res log) | events:sample",
    "traffic": "urban: SUMO traffic volume multiplier (default 1; 0: an empty corridor)",
    "cloud": "urban: on (default) = the EPC tracks the cloud planner's long-term plan; off = "
    "the on-board eco cruise alone",
    "link": "urban, with --cloud on: the emulated cellular link, "
    "latency=S,jitter=S,loss=P,outage=START+DURATION (run time; default latency=0.05)",
    "published": "urban, with --cloud on: the signal timing on the EPC's map: same (default, "
    "the ENV's --signals) | plan | events:FILE",
    "param": "catalogue cases: NAME=VALUE, a parameter the case declares (repeatable)",
    "lead-speed": "catchup: the front vehicle's speed, m/s (default 20)",
    "gap": "catchup: the initial gap, m (default 220)",
    "desired-speed": "catchup: the set speed, m/s (default 25)",
}
REPEATABLE = {"param"}  # given as ";"-joined NAME=VALUE to the scenario


def add_scenario_options(parser: argparse.ArgumentParser) -> None:
    for name, text in SCENARIO_OPTIONS.items():
        action = "append" if name in REPEATABLE else "store"
        parser.add_argument(f"--{name}", default=None, action=action, help=text)


def scenario_values(args: argparse.Namespace) -> dict[str, str | None]:
    values = {name: getattr(args, name.replace("-", "_"), None) for name in SCENARIO_OPTIONS}
    for name in REPEATABLE:
        if values[name] is not None:
            values[name] = ";".join(values[name])  # type: ignore[arg-type]
    return values


def _progress(run_time: float, rx: Receiver) -> None:
    state = rx.latest("PLANT_VehicleState")
    truth = rx.latest("ENV_GroundTruth")
    status = rx.latest("MAB_MpcStatus")
    station = f"{truth.signals['EgoStation']:7.1f}" if truth else "      -"
    speed = f"{state.signals['VehicleSpeed']:5.1f}" if state else "    -"
    gap = f"{truth.signals['TrueGap']:6.1f}" if truth else "     -"
    solve = f"{status.signals['SolveTime']:5.2f}" if status else "    -"
    fallback = int(status.signals["FallbackActive"]) if status else "-"
    print(
        f"  t={run_time:6.1f} s  station {station} m  ego {speed} m/s  gap {gap} m  "
        f"MPC {solve} ms  fallback {fallback}",
        flush=True,
    )


def prepare_out(out: Path | None, name: str) -> Path:
    if out is None:
        return new_run_dir(TRACES_DIR, name)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(
            f"--out {out} exists and is not empty; a run never writes into an old run's folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    return out


def run(args: argparse.Namespace) -> int:
    die_with_parent()  # started by a campaign's worker: not a moment longer than it
    try:
        scenario = SCENARIOS[args.scenario].configure(scenario_values(args))
        matrix = Matrix.load(args.dbc)
        spec = parse_bus_spec(args.bus)
        processes = scenario.without(set(args.without))
        plan = FaultPlan.load(args.faults, matrix) if args.faults is not None else None
        if plan is not None:
            check_nodes(plan, processes)
            if args.execution == "co-scheduled":
                check_plan(plan, args.faults)
            if plan.link_faults and scenario.services is None:
                raise ValueError(
                    f"--faults {args.faults}: link faults, but scenario {scenario.name!r} has "
                    "no cloud link"
                )
        if args.clock == "virtual" or spec.is_virtual_time:
            check_virtual_time(spec, tuple(args.without))
        elif args.execution == "co-scheduled":
            raise CoScheduledError(
                "--exec co-scheduled runs in virtual time only: add --clock virtual"
            )
        out = prepare_out(args.out, scenario.name)
    except (MatrixError, BusSpecError, ValueError, FileExistsError) as exc:
        print(f"canloop run: {exc}", file=sys.stderr)
        return 2
    if plan is not None:  # faults.json in the run folder, --faults to the nodes concerned
        scenario = replace(scenario, processes=with_faults(scenario.processes, plan, out, matrix))
        processes = scenario.without(set(args.without))
    duration = args.duration if args.duration is not None else scenario.run_time
    external = tuple(args.without)
    print(f"canloop run {scenario.name}: {scenario.description}")
    if scenario.values:
        print("  " + ", ".join(f"--{k} {v}" for k, v in scenario.values.items()))
    print(
        f"  bus {args.bus}; nodes started: {', '.join(p.name for p in processes)}"
        + (f"; waiting for external: {', '.join(external)}" if external else "")
    )
    ends = "until it finishes, at most " if scenario.finish_when else ""
    how = ", co-scheduled" if args.execution == "co-scheduled" else ""
    print(f"  {ends}{duration:.0f} s in RUN ({args.clock} time{how}); output {out}", flush=True)
    try:
        judged = run_scenario(
            scenario,
            bus_spec=args.bus,
            matrix=matrix,
            out=out,
            clock=args.clock,
            startup_timeout=args.wait,
            duration=duration,
            without=external,
            trace_name=f"trace.{args.trace_format}",
            progress=_progress,
            execution=args.execution,
            faults=plan,
        )
    except (BusSpecError, CoScheduledError, CloudServiceError) as exc:
        # the bus cannot be opened or is in use, the run needs what co-scheduling cannot do
        # (node faults), the cloud services did not come up, or link faults without a link
        with contextlib.suppress(OSError):
            out.rmdir()  # nothing ran: leave no empty run folder behind (kept if not empty)
        print(f"canloop run: {exc}", file=sys.stderr)
        return 2
    if not judged.result.ok:
        report_failure(judged, args.bus, args.wait)
        return 1
    print_summary(judged.metrics, judged.verdicts)
    result = judged.result
    print(f"\n{format_readout(result.diagnostics)}")
    if result.realtime_factor is not None:
        print(
            f"\nRUN took {result.run_wall_time:.1f} s of wall time: "
            f"{result.realtime_factor:.1f}x real time ({result.clock} clock)"
        )
    print(f"trace {result.trace}\nsummary {out / 'summary.json'}\nreport {out / 'report.png'}")
    return 0 if judged.passed else 1


def report_failure(judged: JudgedRun, bus: str, wait: float) -> None:
    """Why a run did not get to be judged, on stderr, with where the node logs are."""
    result = judged.result
    if result.startup_failed:
        missing = ", ".join(result.never_heard) or "some nodes (heartbeats not all valid)"
        print(
            f"canloop run: FAILED — no heartbeat within {wait:.0f} s from {missing} on {bus}",
            file=sys.stderr,
        )
    else:
        print(f"canloop run: FAILED — {result.aborted}", file=sys.stderr)
    if result.diagnostics:
        print(format_readout(result.diagnostics), file=sys.stderr)
    for name, record in result.nodes.items():
        print(
            f"  node {name}: exit code {record['exit_code']}; log {result.run_dir / 'logs'}/"
            f"{name}.log",
            file=sys.stderr,
        )


def print_summary(found: dict[str, Any], verdicts: Verdicts) -> None:
    print("\nmetrics")
    for key, value in found.items():
        if isinstance(value, bool | int | float | str):
            print(
                f"  {key:<30} {value:12.3f}"
                if isinstance(value, float)
                else f"  {key:<30} {value!s:>12}"
            )
    print("\ncriteria")
    for name, (ok, value, limit) in verdicts.items():
        print(f"  {'pass' if ok else 'FAIL'}  {name:<46} {value:10.3f}  ({limit})")
