"""python-can's own logger and player work on the embedded bus unchanged."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from canloop.com.matrix import Matrix
from canloop.com.node import NodeState
from canloop.com.rx import Receiver
from tests.nodes import start_restbus, stop, write_stimulus


def _wait_for(predicate, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_can_logger_records_what_nodes_send(bus_name: str, tmp_path: Path, matrix: Matrix) -> None:
    trace = tmp_path / "logger.log"
    plant = start_restbus("PLANT", bus_name)
    # As a user runs it, Ctrl-C included: a test run started as a background job inherits
    # an ignored SIGINT, and python-can's logger relies on Python's KeyboardInterrupt.
    start_logger = (
        "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "sys.argv[0] = 'can.logger'; runpy.run_module('can.logger', run_name='__main__')"
    )
    logger = subprocess.Popen(
        [sys.executable, "-c", start_logger, "-i", "canloop", "-c", bus_name, "-f", str(trace)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        state_id = f"{matrix.get('PLANT_VehicleState').frame_id:03X}#"
        _wait_for(
            lambda: trace.exists() and trace.read_text().count(state_id) >= 100,
            30,
            "100 PLANT_VehicleState frames in the logger's file",
        )
    finally:
        try:
            logger.send_signal(signal.SIGINT)
            _, errors = logger.communicate(timeout=30)  # returns as soon as it has exited
        except subprocess.TimeoutExpired:
            logger.kill()
            _, errors = logger.communicate()
            raise AssertionError(
                f"can.logger did not stop on SIGINT within 30 s: {errors}"
            ) from None
        finally:
            stop(plant)  # never left running, whatever the logger did
    frames = list(can.LogReader(str(trace)))
    rx = Receiver(matrix, matrix.sent_by("PLANT"))
    for frame in frames:
        rx.feed(frame, frame.timestamp)
    assert rx.stats.accepted == len(frames) >= 100  # every frame decodes with valid E2E
    assert rx.stats.frames_lost == 0


def test_can_player_replays_a_trace_into_a_running_node(
    bus_name: str, tmp_path: Path, matrix: Matrix
) -> None:
    stimulus = tmp_path / "stimulus.log"
    write_stimulus(stimulus, matrix, seconds=3.0)
    observer = can.Bus(interface="canloop", channel=bus_name)
    plant = start_restbus("PLANT", bus_name)
    heartbeat = matrix.get("PLANT_Heartbeat")
    rx = Receiver(matrix, [heartbeat])
    states: list[int] = []
    try:
        # Without its inputs the node reports DEGRADED ...
        while len(states) < 8:
            msg = observer.recv(5.0)
            assert msg is not None
            accepted = rx.feed(msg, msg.timestamp)
            if accepted:
                states.append(int(accepted[1].signals["NodeState"]))
        assert states[-1] == NodeState.DEGRADED
        player = subprocess.Popen(
            [sys.executable, "-m", "can.player", "-i", "canloop", "-c", bus_name, str(stimulus)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=os.environ.copy(),
        )
        # ... and python-can's player delivers every recorded frame to it: the actuator
        # commands in the recording are authenticated (SecOC) and, replayed, stale, so the
        # node rejects each one (its heartbeat counts them) and never reports RUNNING.
        faults = 0
        seen = set()
        deadline = time.monotonic() + 20
        while faults < 255 and time.monotonic() < deadline:
            msg = observer.recv(1.0)
            if msg is None:
                continue
            accepted = rx.feed(msg, msg.timestamp)
            if accepted:
                faults = int(accepted[1].signals["RxFaults"])
                seen.add(int(accepted[1].signals["NodeState"]))
        _out, err = player.communicate(timeout=30)
        assert player.returncode == 0, err
        assert faults == 255, "the replayed commands did not all arrive and get rejected"
        assert NodeState.RUNNING not in seen
    finally:
        observer.shutdown()
        print(stop(plant))
