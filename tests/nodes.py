"""Helpers for tests that run node processes."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can

from canloop.com.matrix import Matrix
from canloop.com.node import NodeState, ScenarioState
from canloop.com.tester import BusTester
from canloop.com.tx import TxState


def start_node(module: str, bus_name: str, *args: str) -> subprocess.Popen[str]:
    """``python -m module *args --bus canloop:bus_name`` with its output captured."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *args, "--bus", f"canloop:{bus_name}"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=os.environ.copy(),
    )


def start_recorder(bus_name: str, out: Path) -> subprocess.Popen[str]:
    """``canloop record --bus canloop:NAME -o OUT`` as a child, stdout and stderr piped."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.cli",
            "record",
            "--bus",
            f"canloop:{bus_name}",
            "-o",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )


def start_restbus(node: str, bus_name: str, *extra: str) -> subprocess.Popen[str]:
    return start_node("bench.harness.restbus", bus_name, node, *extra)


def stop(proc: subprocess.Popen[str], timeout: float = 10.0) -> str:
    """Terminate if still running; the process output."""
    if proc.poll() is None:
        proc.terminate()
    out, _ = proc.communicate(timeout=timeout)
    return out


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """``canloop ARGS`` as a user runs it, output captured."""
    return subprocess.run(
        [sys.executable, "-m", "bench.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=os.environ.copy(),
        check=False,
    )


def write_stimulus(path: Path, matrix: Matrix, seconds: float) -> int:
    """A candump trace of everything PLANT receives, at DBC rates with valid E2E."""
    specs = [s for s in matrix.messages if "PLANT" in s.receivers]
    tx = TxState(specs)
    events = []
    for spec in specs:
        assert spec.cycle_time
        for k in range(int(seconds / spec.cycle_time)):
            events.append((k * spec.cycle_time, spec.name))
    events.sort()
    writer = can.Logger(str(path))
    for t, name in events:
        for frame in tx.frames(name):
            frame.timestamp = 1000.0 + t
            frame.channel = "vcan0"
            writer.on_message_received(frame)
    writer.stop()
    return len(events)


MAB_CRUISE = {"VehicleSpeed": 20.0, "LongAccel": 0.0, "WheelForce": 400.0}
MAB_NO_LEAD = {"Distance": 150.0, "Speed": 0.0, "Valid": 0, "Source": 0}


def play_mab_inputs(tester: BusTester) -> None:
    """What the MAB needs to run: the bench says RUN, the vehicle cruises at 20 m/s with no
    lead, the route plan asks for 20 m/s and the lane camera sees the lane (not started)."""
    tester.set("BENCH_Control", {"ScenarioState": ScenarioState.RUN})
    tester.set("PLANT_VehicleState", MAB_CRUISE)
    tester.set("EPC_Lead", MAB_NO_LEAD)
    tester.set("EPC_RoutePlan", {"DesiredSpeed": 20.0, "SpeedLimit": 27.0})
    for index in range(8):
        tester.set("EPC_LeadForecast", {"Valid": 0, "PointSpacing": 0.5}, mux=index)
    tester.set("ENV_LaneDetection", {"Quality": 3})


@contextmanager
def mab_on_the_bus(bus_name: str) -> Iterator[BusTester]:
    """The MAB's own process on the embedded bus ``bus_name``, RUNNING on what
    :func:`play_mab_inputs` sends: yields the started tester (the rest of the bus). After:
    tester, process (its output printed) and bus stopped."""
    bus = can.Bus(interface="canloop", channel=bus_name)
    tester = BusTester("MAB", Matrix.load(), bus)
    play_mab_inputs(tester)
    tester.start()
    proc = start_node("ecu_firmware.mab", bus_name)
    try:
        tester.expect("MAB_Heartbeat", {"NodeState": NodeState.RUNNING}, within=30.0)
        yield tester
    finally:
        tester.stop()
        print(stop(proc))
        bus.shutdown()
