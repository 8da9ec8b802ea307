"""The canloop pytest plugin, run in inner pytest sessions (pytester): options, fixtures,
the scenario and DUT factories, and what a failing scenario test leaves behind."""

from __future__ import annotations

import tomllib
from pathlib import Path

import can
import pytest

# The plugin is imported here, before pytester snapshots sys.modules: an inner session that
# imported it first would drop its extension modules afterwards, and they cannot be imported
# twice.
from bench.testing.pytest_plugin import _dut_process, _set_inputs
from canloop.com.matrix import Matrix
from canloop.com.node import ScenarioState
from canloop.com.tester import BusTester

ROOT = Path(__file__).resolve().parent.parent


def _plugin(pytestconfig: pytest.Config) -> list[str]:
    """Load the plugin explicitly only where the entry point is not installed yet."""
    return (
        []
        if pytestconfig.pluginmanager.has_plugin("canloop")
        else ["-p", "bench.testing.pytest_plugin"]
    )


def _processes_on(bus_spec: str) -> list[str]:
    """Command lines of live processes started with ``bus_spec`` (none must outlive a test)."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            text = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if bus_spec in text:
            found.append(text)
    return found


def test_the_plugin_is_registered_as_a_pytest11_entry_point() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["entry-points"]["pytest11"] == {
        "canloop": "bench.testing.pytest_plugin"
    }


def test_bus_spec_option_and_default(
    pytester: pytest.Pytester, pytestconfig: pytest.Config
) -> None:
    pytester.makepyfile(
        """
        from pathlib import Path

        def note(spec):
            with Path("specs.txt").open("a") as out:
                out.write(spec + "\\n")

        def test_a(canloop_bus_spec):
            note(canloop_bus_spec)

        def test_b(canloop_bus_spec, canloop_matrix):
            note(canloop_bus_spec)
            assert canloop_matrix.get("MAB_LongCmd").frame_id == 0x100
        """
    )
    specs = pytester.path / "specs.txt"
    default = pytester.runpytest(*_plugin(pytestconfig))
    default.assert_outcomes(passed=2)
    first, second = specs.read_text().split()
    assert first != second and first.startswith("canloop:") and second.startswith("canloop:")
    specs.unlink()
    given = pytester.runpytest(*_plugin(pytestconfig), "--canloop-bus", "virtual:bench7")
    given.assert_outcomes(passed=2)
    assert specs.read_text().split() == ["virtual:bench7"] * 2
    bad = pytester.runpytest(*_plugin(pytestconfig), "--canloop-bus", "nosuch:0")
    assert bad.ret == pytest.ExitCode.USAGE_ERROR
    assert "--canloop-bus: bus spec 'nosuch:0': unknown interface 'nosuch'" in bad.stderr.str()
    markers = pytester.runpytest(*_plugin(pytestconfig), "--markers")
    assert any(line.startswith("@pytest.mark.scenario:") for line in markers.outlines)


FAKE_RUN = """
import can
import pytest

import bench.testing.pytest_plugin as plugin
from bench.harness.run import RunResult
from canloop.com.tx import TxState


def fake_run_bench(
    processes, *, bus_spec, matrix, timing, run_dir, wait_for=(), clock="real", finish_when=None,
    execution="process",
):
    # 1 s of PLANT_VehicleState at 10 ms instead of processes: the plugin's logic only.
    trace = run_dir / "trace.log"
    tx = TxState([matrix.get("PLANT_VehicleState")])
    writer = can.Logger(str(trace))
    for k in range(100):
        (frame,) = tx.frames("PLANT_VehicleState")
        frame.timestamp = 50.0 + 0.01 * k
        writer.on_message_received(frame)
    writer.stop()
    (run_dir / "summary.json").write_text("{}")
    return RunResult(run_dir, trace, 100, (50.0, 51.0), False)


@pytest.fixture(autouse=True)
def _no_processes(monkeypatch):
    monkeypatch.setattr(plugin, "run_bench", fake_run_bench)
"""


def test_only_failing_tests_keep_their_runs(
    pytester: pytest.Pytester, pytestconfig: pytest.Config
) -> None:
    pytester.makeconftest(FAKE_RUN)
    pytester.makepyfile(
        """
        import pytest
        from bench.trace import checks

        def test_passes(canloop_scenario):
            run = canloop_scenario("catchup", duration=1.0)
            assert run.trace.times("PLANT_VehicleState").size == 100
            checks.counter_continuity(run.trace, "PLANT_VehicleState").assert_ok()

        def test_fails_after_two_runs(canloop_scenario):
            first = canloop_scenario("catchup")
            second = canloop_scenario("catchup")
            assert first.run_dir != second.run_dir
            trace = first.run_trace
            checks.period_checks(trace, "PLANT_VehicleState", cycle=0.02, warmup=0).assert_ok()

        def test_unknown_scenario(canloop_scenario):
            with pytest.raises(KeyError, match="no scenario 'nope' .scenarios: .'catchup'"):
                canloop_scenario("nope")
        """
    )
    keep = pytester.path / "kept"
    result = pytester.runpytest(*_plugin(pytestconfig), "--canloop-keep", str(keep))
    result.assert_outcomes(passed=2, failed=1)
    out = result.stdout.str()
    assert "canloop evidence" in out
    assert out.count("scenario catchup: run folder kept at") == 2
    assert "mean period 10.000 ms is -50.00 % off the DBC's 20 ms" in out
    (test_dir,) = keep.iterdir()
    assert test_dir.name.endswith("-test_fails_after_two_runs")
    runs = sorted(test_dir.iterdir())
    assert len(runs) == 2
    for run in runs:
        assert {"trace.log", "summary.json", "failure.txt", "report.txt"} <= {
            p.name for p in run.iterdir()
        }
        assert str(run) in out
    failure = (runs[0] / "failure.txt").read_text()
    assert "test_fails_after_two_runs" in failure and "mean period 10.000 ms" in failure
    assert "PLANT_VehicleState" in (runs[0] / "report.txt").read_text()


def test_a_real_failing_scenario_keeps_trace_summary_and_report(
    pytester: pytest.Pytester, pytestconfig: pytest.Config
) -> None:
    pytester.makepyfile(
        """
        import pytest
        from bench.scenarios.processes import DEMO_PROCESSES
        from bench.scenarios.base import Scenario
        from bench.trace import checks

        RESTBUS = Scenario(
            name="restbus",
            description="every node as a restbus simulation",
            run_time=2.0,
            processes=DEMO_PROCESSES,
            criteria=lambda metrics: {},
        )

        @pytest.mark.scenario
        def test_bus_load_of_a_restbus_run(canloop_scenario):
            run = canloop_scenario(RESTBUS)
            assert run.result.ok, run.result.summary()
            assert run.run_trace.duration == pytest.approx(2.0, abs=0.3)
            checks.counter_continuity(run.run_trace, "PLANT_VehicleState").assert_ok()
            checks.bus_load_below(run.run_trace, 0.5).assert_ok()  # cannot hold: it fails
        """
    )
    result = pytester.runpytest(*_plugin(pytestconfig))
    result.assert_outcomes(failed=1)
    out = result.stdout.str()
    assert "AssertionError: bus: load" in out and "allowed 0.5 %" in out
    kept = [line.split(" at ", 1)[1] for line in result.outlines if "run folder kept at" in line]
    assert len(kept) == 1
    run = Path(kept[0])
    assert run.is_relative_to(pytester.path / "traces" / "failed-tests")
    assert (run / "trace.log").stat().st_size > 10_000
    assert {"summary.json", "failure.txt", "report.txt", "logs"} <= {p.name for p in run.iterdir()}
    report = (run / "report.txt").read_text()
    assert "MAB_LongCmd" in report and "bus load" in report


@pytest.mark.parametrize("execution", ["process", "co-scheduled"])
def test_scenarios_run_in_virtual_time_with_the_clock_option(
    pytester: pytest.Pytester, pytestconfig: pytest.Config, execution: str
) -> None:
    pytester.makepyfile(
        """
        import pytest
        from bench.scenarios.processes import DEMO_PROCESSES
        from bench.scenarios.base import Scenario
        from bench.trace import checks

        EXECUTION = "EXECUTION"
        RESTBUS = Scenario(
            name="restbus",
            description="every node as a restbus simulation",
            run_time=20.0,
            processes=DEMO_PROCESSES,
            criteria=lambda metrics: {},
        )

        def test_restbus_in_virtual_time(canloop_scenario):
            run = canloop_scenario(RESTBUS)
            assert run.result.ok, run.result.summary()
            assert run.result.clock == "virtual"
            assert run.result.execution == EXECUTION
            assert run.run_trace.duration == pytest.approx(20.0, abs=0.2)
            # Exact in virtual time: the DBC's 10 ms to well inside a microsecond.
            check = checks.period_checks(run.run_trace, "PLANT_VehicleState", cycle=0.01)
            check.assert_ok()
            mean = next(r for r in check if r.check == "mean period")
            assert abs(mean.measured - 10.0) < 1e-3, mean.message  # ms
        """.replace('"EXECUTION"', repr(execution))
    )
    result = pytester.runpytest(
        *_plugin(pytestconfig), "--canloop-clock", "virtual", "--canloop-exec", execution
    )
    result.assert_outcomes(passed=1)


def test_dut_factory_runs_a_node_against_the_tester_and_cleans_up(
    pytester: pytest.Pytester, pytestconfig: pytest.Config
) -> None:
    pytester.makepyfile(
        """
        from canloop.com.node import NodeState

        from pathlib import Path

        def note(spec):
            with Path("specs.txt").open("a") as out:
                out.write(spec + "\\n")

        def test_plant_degrades_without_commands(canloop_dut, canloop_bus_spec):
            note(canloop_bus_spec)
            plant = canloop_dut("PLANT", "bench.harness.restbus", ["PLANT"])
            plant.pause("MAB_LongCmd")
            plant.expect("PLANT_Heartbeat", {"NodeState": NodeState.DEGRADED}, within=2.0)

        def test_failing_dut_test_names_its_log(canloop_dut, canloop_bus_spec):
            note(canloop_bus_spec)
            plant = canloop_dut("PLANT", "bench.harness.restbus", ["PLANT"])
            plant.expect("PLANT_Heartbeat", {"NodeState": NodeState.FAULT}, within=0.5)
        """
    )
    result = pytester.runpytest(*_plugin(pytestconfig))
    result.assert_outcomes(passed=1, failed=1)
    assert "device under test log:" in result.stdout.str()
    assert (
        "expected PLANT_Heartbeat with {'NodeState': <NodeState.FAULT: 4>}" in result.stdout.str()
    )
    specs = (pytester.path / "specs.txt").read_text().split()
    assert len(specs) == 2
    for spec in specs:
        assert _processes_on(spec) == [], "a DUT process outlived its test"


def test_dut_inputs_become_what_the_tester_sends(matrix: Matrix) -> None:
    bus = can.Bus(interface="virtual", channel=f"inputs-{id(matrix)}")
    try:
        tester = BusTester("MAB", matrix, bus)
        _set_inputs(
            tester,
            {"EPC_Lead": {"Distance": 20.0, "Valid": 1}, "EPC_LeadForecast": {3: {"Valid": 1}}},
        )
        values = tester.node.tx.values
        assert values[("BENCH_Control", None)]["ScenarioState"] == ScenarioState.RUN
        assert values[("EPC_Lead", None)]["Distance"] == 20.0
        assert values[("EPC_LeadForecast", 3)]["Valid"] == 1
        assert values[("EPC_LeadForecast", 2)]["Valid"] == 0
        with pytest.raises(KeyError, match="no default process for node 'GATEWAY'"):
            _dut_process("GATEWAY", None, ())
    finally:
        bus.shutdown()


def test_uds_factory_gives_connected_clients_sharing_one_notifier(
    pytester: pytest.Pytester, pytestconfig: pytest.Config
) -> None:
    pytester.makepyfile(
        """
        import pytest
        from udsoncan.exceptions import TimeoutException
        from canloop.diag.description import load
        from canloop.embedded.interface import OPEN_BUSES

        CLIENTS = []

        def test_plant_answers_and_the_mab_is_not_there(canloop_dut, canloop_uds):
            canloop_dut("PLANT")
            plant = canloop_uds("PLANT")
            vin = plant.read_data_by_identifier_first(0xF190)
            assert vin == load("PLANT").dids[0xF190].value
            mab = canloop_uds(load("MAB").path, p2_timeout=0.1)
            assert mab.config["p2_timeout"] == 0.1
            with pytest.raises(TimeoutException):
                mab.tester_present()
            stacks = [c.conn.subconn.isotp_layer for c in (plant, mab)]
            assert stacks[0].notifier is stacks[1].notifier and stacks[0].bus is stacks[1].bus
            CLIENTS.extend([plant, mab, stacks[0].bus])

        def test_they_were_closed_after_it():
            *clients, bus = CLIENTS
            assert not any(c.conn.is_open() for c in clients)
            assert bus not in OPEN_BUSES
        """
    )
    result = pytester.runpytest(*_plugin(pytestconfig))
    result.assert_outcomes(passed=2)
