"""pytest plugin for canloop benches (entry point ``pytest11: canloop``).

Options:
  --canloop-bus SPEC    the bus the fixtures use (default: a fresh embedded bus per test,
                        ``canloop:<unique>``), so the same tests run on vcan or a real interface
  --canloop-dbc FILE    the communication matrix (default: the project's DBC)
  --canloop-keep DIR    where a failing test's scenario runs are kept (default
                        traces/failed-tests under the rootdir)

Fixtures:
  canloop_bus_spec      the bus spec string of this test
  canloop_matrix        the loaded :class:`~canloop.com.matrix.Matrix` (session)
  canloop_scenario      factory: ``canloop_scenario("catchup", duration=20)`` runs a scenario
                        of :data:`bench.scenarios.SCENARIOS` (or a ``Scenario`` object) with
                        :func:`bench.harness.run.run_bench` and returns a :class:`ScenarioRun`
                        (run folder, trace path, ``RunResult``, loaded :class:`Trace`)
  canloop_dut           factory: ``tester = canloop_dut("MAB")`` starts the node's process as
                        the device under test and a started :class:`BusTester` playing the rest
                        of the bus; both are stopped after the test
  canloop_uds           factory: ``client = canloop_uds("MAB")`` a connected udsoncan ``Client``
                        for that ECU (a name of ``dbc/diag/``, a description file's ``Path``, or
                        a ``DiagDescription``; keyword arguments override the client config)
                        on this test's bus, configured from its diagnostic description
                        (:func:`canloop.diag.client.uds_client`); the test's clients share one
                        bus and one ``can.Notifier``, and all are closed after the test

Marker ``scenario``: a whole-bench scenario test (real time, several processes); deselect with
``-m "not scenario"``.

A test that fails after ``canloop_scenario`` ran keeps each run folder — trace, summary.json,
report.txt (rates and bus load) and failure.txt — under ``--canloop-keep`` and names it in the
failure report. Passing runs stay in pytest's temporary folders.

A run lives for one test: to share one run between tests, call :func:`run_scenario` from a
module-scoped fixture of your own (its folder then is yours to keep).
"""

from __future__ import annotations

import shutil
import subprocess
import time
import uuid
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import IO, Any

import can
import pytest
from udsoncan.client import Client

from bench.harness.co_scheduled import EXECUTIONS
from bench.harness.run import RunResult, new_run_dir, run_bench
from bench.harness.sequencer import Timing
from bench.scenarios import SCENARIOS
from bench.scenarios.base import Scenario
from bench.scenarios.catalogue import PREFIX
from bench.scenarios.catchup import CATCHUP
from bench.scenarios.processes import ProcessSpec
from bench.trace import Trace, TraceReadError
from bench.trace.checks import WARMUP
from bench.trace.rates import format_rate_table, rate_rows
from canloop import DEFAULT_DBC
from canloop.busspec import BusSpecError, open_bus, parse_bus_spec
from canloop.com.matrix import Matrix, MatrixError
from canloop.com.node import CONTROL_MESSAGE, NodeState, Outputs, ScenarioState
from canloop.com.tester import BusTester, ExpectationError
from canloop.diag.client import uds_client
from canloop.diag.description import DiagDescription, load, read
from canloop.diag.readout import format_readout
from canloop.lifeline import end_process

DEFAULT_KEEP = Path("traces") / "failed-tests"
#: Where the DUT factory finds a node's process when none is given: the demo scenario's.
DEFAULT_NODE_PROCESSES: Mapping[str, ProcessSpec] = {p.name: p for p in CATCHUP.processes}
DUT_STOP_TIMEOUT = 10.0  # s for a DUT process to exit after SIGTERM before it is killed

_RUNS = pytest.StashKey[list["ScenarioRun"]]()
_DUT_LOGS = pytest.StashKey[list[Path]]()


# -- options and markers ----------------------------------------------------------------------


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("canloop", "canloop bench")
    group.addoption(
        "--canloop-bus",
        default=None,
        metavar="SPEC",
        help="bus for canloop fixtures, e.g. socketcan:vcan0 "
        "(default: a fresh embedded bus per test)",
    )
    group.addoption(
        "--canloop-clock",
        default="real",
        choices=("real", "virtual"),
        help="clock of canloop_scenario runs: virtual = lockstep on the embedded bus, "
        "deterministic and faster than real time (default real)",
    )
    group.addoption(
        "--canloop-exec",
        default="process",
        choices=EXECUTIONS,
        help="how canloop_scenario runs its nodes: co-scheduled (virtual time only) runs them "
        "all in the test's process, the same trace; default process",
    )
    group.addoption(
        "--canloop-dbc", default=None, metavar="FILE", help="communication matrix for fixtures"
    )
    group.addoption(
        "--canloop-keep",
        default=None,
        metavar="DIR",
        help=f"where failing tests keep their scenario runs (default <rootdir>/{DEFAULT_KEEP})",
    )


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "scenario: a whole-bench scenario run (real time, several processes)"
    )
    spec = config.getoption("canloop_bus", None)
    if spec:
        try:
            parse_bus_spec(spec)
        except BusSpecError as exc:
            raise pytest.UsageError(f"--canloop-bus: {exc}") from None


# -- bus and matrix ---------------------------------------------------------------------------


@pytest.fixture
def canloop_bus_spec(request: pytest.FixtureRequest) -> str:
    """``--canloop-bus``, or an embedded bus no other test shares."""
    spec: str | None = request.config.getoption("canloop_bus")
    return spec or f"canloop:p{uuid.uuid4().hex[:12]}"


@pytest.fixture(scope="session")
def canloop_matrix(request: pytest.FixtureRequest) -> Matrix:
    path = request.config.getoption("canloop_dbc") or DEFAULT_DBC
    try:
        return Matrix.load(path)
    except MatrixError as exc:
        raise pytest.UsageError(f"--canloop-dbc: {exc}") from None


# -- scenarios --------------------------------------------------------------------------------


@dataclass
class ScenarioRun:
    """One finished scenario run and what it left."""

    scenario: Scenario
    result: RunResult
    bus_spec: str
    matrix: Matrix
    kept: Path | None = field(default=None, init=False)  # set when a failing test kept it

    @property
    def run_dir(self) -> Path:
        return self.kept or self.result.run_dir

    @property
    def trace_path(self) -> Path:
        return self.run_dir / self.result.trace.name

    @cached_property
    def trace(self) -> Trace:
        """The whole trace, loaded and decoded (once)."""
        return Trace.load(self.trace_path, self.matrix)

    @property
    def run_trace(self) -> Trace:
        """The trace cut to the RUN phase (BENCH_Control RUN to STOP), else the whole trace."""
        if self.result.run_window is None:
            return self.trace
        return self.trace.window(*self.result.run_window)


def run_scenario(
    scenario: str | Scenario,
    *,
    bus_spec: str,
    matrix: Matrix,
    base: Path,
    duration: float | None = None,
    without: Sequence[str] = (),
    wait: float = 30.0,
    clock: str = "real",
    execution: str = "process",
) -> ScenarioRun:
    """Run ``scenario`` into a new folder under ``base`` (what ``canloop_scenario`` calls).

    ``without``: nodes not started, that must be on the bus already (real ECUs);
    ``duration``: seconds in RUN (default the scenario's); ``wait``: seconds for heartbeats;
    ``execution="co-scheduled"`` (virtual time): every node in the test's own process.
    """
    if isinstance(scenario, str):
        try:
            scenario = SCENARIOS[scenario]
        except KeyError:
            raise KeyError(f"no scenario {scenario!r} ({scenario_names()})") from None
    processes = scenario.without(set(without))
    result = run_bench(
        processes,
        bus_spec=bus_spec,
        matrix=matrix,
        timing=Timing(
            run_time=scenario.run_time if duration is None else duration, startup_timeout=wait
        ),
        run_dir=new_run_dir(base, scenario.name),
        wait_for=tuple(without),
        clock=clock,
        finish_when=scenario.finish_when,  # e.g. urban: RUN ends at the end of the route
        execution=execution,
    )
    return ScenarioRun(scenario, result, bus_spec, matrix)


def scenario_names() -> str:
    """The scenarios, the catalogue's cases after the bench's own (there are many)."""
    own = sorted(n for n in SCENARIOS if not n.startswith(PREFIX))
    cases = sorted(n.removeprefix(PREFIX) for n in SCENARIOS if n.startswith(PREFIX))
    return f"scenarios: {own}; {PREFIX}<case> for the cases {cases}"


@pytest.fixture
def canloop_scenario(
    request: pytest.FixtureRequest,
    canloop_bus_spec: str,
    canloop_matrix: Matrix,
    tmp_path: Path,
) -> Callable[..., ScenarioRun]:
    """Factory running a scenario on this test's bus; see :func:`run_scenario`."""
    runs = request.node.stash.setdefault(_RUNS, [])

    def run(
        scenario: str | Scenario,
        *,
        duration: float | None = None,
        without: Sequence[str] = (),
        wait: float = 30.0,
        clock: str | None = None,
        execution: str | None = None,
    ) -> ScenarioRun:
        found = run_scenario(
            scenario,
            bus_spec=canloop_bus_spec,
            matrix=canloop_matrix,
            base=tmp_path / "canloop-runs",
            duration=duration,
            without=without,
            wait=wait,
            clock=clock or request.config.getoption("canloop_clock"),
            execution=execution or request.config.getoption("canloop_exec"),
        )
        runs.append(found)
        return found

    return run


# -- device under test ------------------------------------------------------------------------


@dataclass
class _Dut:
    tester: BusTester
    process: subprocess.Popen[bytes]
    bus: can.BusABC
    log: IO[bytes]
    log_path: Path


@pytest.fixture
def canloop_dut(
    request: pytest.FixtureRequest,
    canloop_bus_spec: str,
    canloop_matrix: Matrix,
    tmp_path: Path,
) -> Iterator[Callable[..., BusTester]]:
    """Factory: one node process as the device under test, the test playing the rest.

    ``canloop_dut(node, module=None, args=(), inputs=None, wait=30.0)``: starts
    ``python -m module *args --bus SPEC --dbc DBC`` (default: the node's process in the demo
    scenario), and a :class:`BusTester` sending everything the node receives — at DBC start
    values, ``BENCH_Control`` in RUN, changed by ``inputs`` (message -> signals, or for a
    multiplexed message -> {mux value -> signals}) — then waits ``wait`` seconds for the
    node's heartbeat to say RUNNING (``wait=None``: don't). Returns the started tester.
    """
    started: list[_Dut] = []
    logs = request.node.stash.setdefault(_DUT_LOGS, [])

    def start(
        node: str,
        module: str | None = None,
        args: Sequence[str] = (),
        *,
        inputs: Outputs | None = None,
        wait: float | None = 30.0,
    ) -> BusTester:
        process_spec = _dut_process(node, module, args)
        spec = parse_bus_spec(canloop_bus_spec)
        bus = open_bus(spec, **({"client_name": "TESTER"} if spec.is_embedded else {}))
        try:
            tester = BusTester(node, canloop_matrix, bus)
            _set_inputs(tester, inputs or {})
        except Exception:
            bus.shutdown()
            raise
        tester.start()
        log_path = tmp_path / f"dut-{node}-{len(started)}.log"
        log = log_path.open("wb")
        dbc = str(canloop_matrix.path or DEFAULT_DBC)
        process = subprocess.Popen(
            process_spec.argv(canloop_bus_spec, dbc),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        started.append(_Dut(tester, process, bus, log, log_path))
        logs.append(log_path)
        if wait is not None and canloop_matrix.heartbeat_of(node) is not None:
            try:
                tester.expect(f"{node}_Heartbeat", {"NodeState": NodeState.RUNNING}, within=wait)
            except ExpectationError as exc:
                tail = log_path.read_text(errors="replace")[-2000:]
                raise ExpectationError(
                    f"{node} never reported RUNNING on {canloop_bus_spec} (log {log_path}):"
                    f" {exc}\n--- {node} log tail ---\n{tail}"
                ) from exc
        return tester

    yield start
    for dut in reversed(started):
        _stop_dut(dut)


def _dut_process(node: str, module: str | None, args: Sequence[str]) -> ProcessSpec:
    if module is not None:
        return ProcessSpec(node, module, tuple(args))
    if node not in DEFAULT_NODE_PROCESSES:
        known = sorted(DEFAULT_NODE_PROCESSES)
        raise KeyError(f"no default process for node {node!r} (known: {known}); give module=")
    return DEFAULT_NODE_PROCESSES[node]


def _set_inputs(tester: BusTester, inputs: Outputs) -> None:
    sends = tester.node.tx.specs
    if CONTROL_MESSAGE in sends:
        tester.set(CONTROL_MESSAGE, {"ScenarioState": ScenarioState.RUN})
    for message, signals in inputs.items():
        if message in sends and sends[message].mux_signal is not None:
            for mux, instance in signals.items():
                tester.set(message, instance, int(mux))  # type: ignore[arg-type]
        else:
            tester.set(message, signals)  # type: ignore[arg-type]


def _stop_dut(dut: _Dut) -> None:
    try:
        dut.tester.stop()
    finally:
        end_process(dut.process, DUT_STOP_TIMEOUT)
        dut.log.close()
        dut.bus.shutdown()


# -- diagnostics ------------------------------------------------------------------------------


@pytest.fixture
def canloop_uds(canloop_bus_spec: str) -> Iterator[Callable[..., Client]]:
    """Factory: ``canloop_uds(ecu, **config)`` a connected udsoncan Client for ``ecu`` (a
    name under dbc/diag/, a description file's Path, or a DiagDescription) on this test's
    bus. The bus is opened at the first call; its one Notifier feeds every client's ISO-TP
    stack (a bus has one reader). Clients, Notifier and bus are closed after the test."""
    with ExitStack() as stack:
        shared: list[tuple[can.BusABC, can.Notifier]] = []

        def connect(ecu: str | Path | DiagDescription, **config: Any) -> Client:
            if isinstance(ecu, Path):
                ecu = read(ecu)
            description = ecu if isinstance(ecu, DiagDescription) else load(ecu)
            if not shared:
                spec = parse_bus_spec(canloop_bus_spec)
                bus = open_bus(spec, **({"client_name": "UDS"} if spec.is_embedded else {}))
                stack.callback(bus.shutdown)
                notifier = can.Notifier(bus, [], timeout=0.01)
                stack.callback(notifier.stop)
                shared.append((bus, notifier))
            bus, notifier = shared[0]
            return stack.enter_context(uds_client(bus, description, notifier, **config))

        yield connect


# -- keeping the evidence of a failure --------------------------------------------------------


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    report = yield
    runs = item.stash.get(_RUNS, [])
    logs = item.stash.get(_DUT_LOGS, [])
    if report.failed and report.when == "call" and (runs or logs):
        lines = [_keep(run, item, report) for run in runs]
        lines += [f"device under test log: {path}" for path in logs]
        _add_section(report, "canloop evidence", "\n".join(lines))
    return report


def _keep(run: ScenarioRun, item: pytest.Item, report: pytest.TestReport) -> str:
    """Move a run folder out of pytest's temporary folders, with a report and the failure."""
    if run.kept is not None:
        return f"scenario {run.scenario.name}: run folder {run.kept}"
    option = item.config.getoption("canloop_keep")
    base = Path(option) if option else item.config.rootpath / DEFAULT_KEEP
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in item.name)[:80]
    target = base / f"{time.strftime('%Y%m%d-%H%M%S')}-{safe}" / run.result.run_dir.name
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(run.result.run_dir), str(target))
    run.kept = target
    (target / "failure.txt").write_text(f"{item.nodeid}\n\n{report.longreprtext}\n")
    (target / "report.txt").write_text(_text_report(run))
    return (
        f"scenario {run.scenario.name}: run folder kept at {target}\n"
        f"  trace {run.trace_path}\n  summary {target / 'summary.json'}\n"
        f"  report {target / 'report.txt'}"
    )


def _text_report(run: ScenarioRun) -> str:
    """Rates after the warm-up and bus load of a run, for a person opening the folder."""
    try:
        trace = run.run_trace
    except TraceReadError as exc:
        return f"trace unreadable: {exc}\n"
    start = trace.start + (WARMUP if trace.duration > 2 * WARMUP else 0.0)
    rows = rate_rows(trace.decoded, trace.matrix, start, trace.end)
    load = trace.bus_load()
    return (
        f"scenario {run.scenario.name} on {run.bus_spec}; run window {run.result.run_window}; "
        f"ok {run.result.ok}; aborted {run.result.aborted}\n\nrates from t={start:.3f} s\n"
        f"{format_rate_table(rows)}\n\nbus load {load.mean_percent:.1f} % mean, "
        f"{load.peak_percent:.1f} % in the busiest second (exact stuffing)\n\n"
        f"{format_readout(run.result.diagnostics)}\n"
    )


def _add_section(report: pytest.TestReport, title: str, text: str) -> None:
    add = getattr(report.longrepr, "addsection", None)
    if callable(add):  # part of the traceback, shown whatever --show-capture says
        add(title, text)
    else:
        report.sections.append((title, text))
