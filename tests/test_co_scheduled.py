"""Co-scheduled virtual time (issue 17): the hub's lockstep and every node in one process.

Unit part: the in-process hub (canloop.embedded.in_process) with participants as greenlets
and a listener on its own thread; a deadlock said at once; a node that never stops, ended.
Scenario part: the same scenario co-scheduled and in processes gives the same trace byte
for byte (catch-up with a fault plan, a stretch of urban seed 1; the plain catch-up is in
tests/test_virtual_time.py), and what co-scheduling cannot do is refused in one line.
"""

from __future__ import annotations

import json
import math
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from bench.harness.run import run_bench
from bench.harness.sequencer import Timing
from bench.scenarios.processes import RESTBUS, ProcessSpec
from canloop.clock import VirtualClock
from canloop.com.matrix import Matrix
from canloop.embedded.in_process import co_scheduled
from canloop.embedded.interface import EmbeddedBus, VirtualTimeStallError
from tests.nodes import run_cli
from tests.traces import assert_same_trace

FILES = Path(__file__).parent / "files"
NODE_FAULTS = FILES / "faults" / "catchup_inputs.toml"  # it restarts a node


def _name() -> str:
    return f"co{uuid.uuid4().hex[:10]}"


def _bus(name: str, **kwargs: object) -> EmbeddedBus:
    bus = can.Bus(interface="canloop", channel=name, clock="virtual", **kwargs)
    assert isinstance(bus, EmbeddedBus)
    return bus


def _sender(name: str, ids: list[int], period: float) -> None:
    """A participant that sends ``ids[k]`` at (k + 1) * period, then leaves."""
    bus = _bus(name, participant=True, client_name="SENDER")
    clock = VirtualClock(bus)
    try:
        for k, frame_id in enumerate(ids):
            deadline = (k + 1) * period
            while clock.now() < deadline:
                clock.wait_for_frame(bus, deadline)
            bus.send(can.Message(arbitration_id=frame_id, data=[k], is_extended_id=False))
        clock.leave()
    finally:
        bus.shutdown()


def test_participants_in_greenlets_and_a_listener_thread_share_one_lockstep() -> None:
    name = _name()
    with co_scheduled(name) as scheduler:
        driver = _bus(name, participant=True, expect_participants=3, client_name="DRIVER")
        listener = _bus(name, client_name="LISTENER")
        heard: list[can.Message] = []

        def listen() -> None:
            while (msg := listener.recv(5.0)) is not None:
                heard.append(msg)
                if len(heard) == 6:
                    return

        thread = threading.Thread(target=listen)
        thread.start()
        scheduler.spawn(lambda: _sender(name, [0x300, 0x301, 0x302], 0.01))
        scheduler.spawn(lambda: _sender(name, [0x200, 0x201, 0x202], 0.01))
        clock = VirtualClock(driver)
        got: list[tuple[float, int]] = []
        try:
            while clock.now() < 0.05:
                msg = clock.wait_for_frame(driver, 0.05)
                while msg is not None:
                    got.append((round(msg.timestamp, 9), msg.arbitration_id))
                    msg = driver.recv(0.0)
        finally:
            driver.shutdown()
        thread.join(10)
        listener.shutdown()
    # Each instant in bus order (lowest identifier first), whichever greenlet ran first.
    assert got == [(0.01, 0x200), (0.01, 0x300), (0.02, 0x201), (0.02, 0x301),
                   (0.03, 0x202), (0.03, 0x302)]  # fmt: skip
    assert [(round(m.timestamp, 9), m.arbitration_id) for m in heard] == got
    assert clock.now() == pytest.approx(0.05)


def test_a_deadlock_is_said_at_once_with_who_waits() -> None:
    name = _name()
    with co_scheduled(name) as scheduler:
        driver = _bus(name, participant=True, expect_participants=2, client_name="DRIVER")

        def waits_for_ever() -> None:
            bus = _bus(name, participant=True, client_name="IDLER")
            try:
                VirtualClock(bus).wait_for_frame(bus, math.inf)
            finally:
                bus.shutdown()

        idler = scheduler.spawn(waits_for_ever)
        try:
            with pytest.raises(VirtualTimeStallError, match=r"virtual time stuck at 0\.000000 s"
                               r" \(every participant waits: .*IDLER until ever"):  # fmt: skip
                VirtualClock(driver).wait_for_frame(driver, math.inf)
        finally:
            scheduler.kill(idler)
            driver.shutdown()
    assert idler.dead


def test_a_node_that_never_stops_is_ended_after_the_grace() -> None:
    name = _name()
    ended: list[str] = []
    with co_scheduled(name) as scheduler:
        bench = _bus(name, participant=True, expect_participants=2, client_name="BENCH")

        def runs_on() -> None:
            bus = _bus(name, participant=True, client_name="FOREVER")
            clock = VirtualClock(bus)
            try:
                while True:
                    clock.wait_for_frame(bus, clock.now() + 0.01)
            finally:
                ended.append(f"left at {clock.now():.2f} s")
                bus.shutdown()

        forever = scheduler.spawn(runs_on)
        clock = VirtualClock(bench)
        clock.wait_for_frame(bench, 1.0)  # one virtual second together
        assert clock.now() == pytest.approx(1.0)
        clock.leave()
        scheduler.run_others(0.2)  # it runs on alone, as fast as it can, for 0.2 s
        assert not forever.dead
        scheduler.kill(forever)
        bench.shutdown()
    assert forever.dead
    assert len(ended) == 1 and float(ended[0].split()[2]) > 1.0, ended


def test_a_real_time_bus_cannot_join_a_co_scheduled_channel() -> None:
    name = _name()
    with (
        co_scheduled(name),
        pytest.raises(can.CanInitializationError, match="runs in virtual time"),
    ):
        can.Bus(interface="canloop", channel=name)


def test_a_channel_is_co_scheduled_once() -> None:
    name = _name()
    with co_scheduled(name), pytest.raises(ValueError, match="already co-scheduled"):  # noqa: SIM117
        with co_scheduled(name):
            pass


# -- scenarios: the same bytes either way -------------------------------------------------


def _run(out: Path, bus: str, *args: str) -> tuple[bytes, dict[str, object]]:
    result = run_cli("run", *args, "--clock", "virtual", "--bus", f"canloop:{bus}",
                     "--out", str(out), timeout=600)  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert "trace" in summary, result.stdout[-2000:] + result.stderr[-3000:]
    return (out / "trace.log").read_bytes(), summary


@pytest.mark.slow
def test_a_fault_plan_run_gives_the_same_trace_co_scheduled(tmp_path: Path) -> None:
    plan = tmp_path / "frames.toml"  # frame faults only: E2E corruption, a stopped message
    plan.write_text(
        "seed = 7\n"
        '[[faults]]\nkind = "corrupt"\nmessage = "PLANT_VehicleState"\nstart = 5.0\n'
        "end = 7.0\nparams = { bits = [3] }\n"
        '[[faults]]\nkind = "stop"\nmessage = "EPC_Lead"\nstart = 10.0\nend = 10.6\n'
    )
    bus = _name()
    traces = []
    for execution in ("process", "co-scheduled"):
        trace, summary = _run(tmp_path / execution, bus, "catchup", "--faults", str(plan),
                              "--exec", execution, "--duration", "20")  # fmt: skip
        assert summary["execution"] == execution
        traces.append(trace)
    assert len(traces[0]) > 200_000
    assert_same_trace(traces[0], traces[1], "process against co-scheduled")


@pytest.mark.slow
def test_urban_seed_1_gives_the_same_trace_co_scheduled(tmp_path: Path) -> None:
    bus = _name()
    found = {}
    for execution in ("process", "co-scheduled"):
        found[execution] = _run(
            tmp_path / execution, bus, "urban", "--seed", "1", "--exec", execution,
            "--duration", "30", "--wait", "120",
        )  # fmt: skip
    (process, _), (co, summary) = found["process"], found["co-scheduled"]
    assert len(process) > 300_000
    assert_same_trace(process, co, "process against co-scheduled")
    # One process did it all: the bench's, whose CPU is every node's.
    assert set(summary["run_cpu_s"]) == {"BENCH"}  # type: ignore[arg-type]
    assert summary["lockstep"]["releases"] > 1000  # type: ignore[index]


def test_node_faults_are_refused_in_one_line_and_nothing_runs(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = run_cli("run", "catchup", "--clock", "virtual", "--exec", "co-scheduled",
                     "--faults", str(NODE_FAULTS), "--bus", f"canloop:{_name()}",
                     "--out", str(out))  # fmt: skip
    assert result.returncode == 2, result.stdout + result.stderr
    message = result.stderr.strip().splitlines()
    assert len(message) == 1, result.stderr
    assert "node faults (restart)" in message[0] and "--exec process" in message[0]
    assert not out.exists() or not any(out.iterdir())


def test_co_scheduled_wants_virtual_time(tmp_path: Path) -> None:
    result = run_cli("run", "catchup", "--exec", "co-scheduled", "--out", str(tmp_path / "r"))
    assert result.returncode == 2
    assert "virtual time only" in result.stderr


def test_a_node_that_dies_before_joining_is_named_at_once(tmp_path: Path) -> None:
    """Co-scheduled, virtual time would stand at 0 for ever (the cast never complete): the
    bench says so at once, and which node ended, instead of waiting out a stall timeout."""
    processes = (
        ProcessSpec("PLANT", RESTBUS, ("PLANT",)),
        ProcessSpec("MAB", RESTBUS, ("NO_SUCH_NODE",)),  # exits with 2: not in the DBC
    )
    started = time.monotonic()
    result = run_bench(
        processes,
        bus_spec=f"canloop:{_name()}",
        matrix=Matrix.load(),
        timing=Timing(run_time=5.0, startup_timeout=60.0),
        run_dir=tmp_path,
        clock="virtual",
        execution="co-scheduled",
    )
    assert time.monotonic() - started < 30.0
    assert not result.ok
    assert result.aborted is not None
    assert "waiting for participants: 2 of 3 joined" in result.aborted, result.aborted
    assert "crashed: node MAB exited with code 2" in result.aborted, result.aborted
    assert result.nodes["MAB"]["exit_code"] == 2
    assert result.nodes["PLANT"]["exit_code"] == -9  # ended by the bench: it waited for ever
