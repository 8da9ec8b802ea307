"""Trace replay: timing and speed, loops, ID filter, channel mapping, E2E refill."""

from __future__ import annotations

import time
from pathlib import Path

import can
import numpy as np
import pytest

from bench.replay.player import E2ERefresher, IdFilter, play, schedule
from canloop.clock import ManualClock
from canloop.com.matrix import Matrix
from canloop.com.node import NodeState
from canloop.com.rx import Receiver
from canloop.com.secoc import KeyRing, default_keyring
from canloop.com.tx import TxState
from tests.nodes import run_cli, start_restbus, stop, write_stimulus


def _frames(n: int, period: float, arbitration_id: int = 0x123) -> list[can.Message]:
    return [
        can.Message(
            timestamp=50.0 + k * period,
            arbitration_id=arbitration_id,
            is_extended_id=False,
            data=k.to_bytes(2, "little"),
            channel="can0",
        )
        for k in range(n)
    ]


def test_id_filter_ranges() -> None:
    keep = IdFilter.parse("0x100,0x110-0x11F", "0x115")
    assert [i for i in (0x100, 0x101, 0x110, 0x115, 0x11F, 0x120) if keep.keeps(i)] == [
        0x100,
        0x110,
        0x11F,
    ]
    assert IdFilter.parse(None, None).keeps(0x7FF)
    with pytest.raises(ValueError, match="not an ID"):
        IdFilter.parse("0x1G", None)
    with pytest.raises(ValueError, match="empty"):
        IdFilter.parse("0x20-0x10", None)


def test_schedule_scales_time_and_loops_back_to_back() -> None:
    frames = _frames(5, 0.01)
    offsets = [t for t, _ in schedule(frames, speed=2.0, loops=2)]
    assert offsets == pytest.approx([0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03, 0.035, 0.04, 0.045])
    assert all(t == 0 for t, _ in schedule(frames, speed=0.0, loops=1))


@pytest.mark.parametrize("name", ["PLANT_VehicleState", "MAB_LongCmd"])  # E2E; E2E + SecOC
def test_refill_gives_continuous_counters_and_valid_crcs_across_loops(
    matrix: Matrix, name: str
) -> None:
    spec = matrix.get(name)
    tx = TxState([spec])
    recorded = [tx.frames(name)[0] for _ in range(10)]  # counters 0..9
    clock = ManualClock()
    refresh = E2ERefresher(matrix, keys=default_keyring(), clock=clock.now)
    rx = Receiver(matrix, [spec])
    plain = Receiver(matrix, [spec])
    for loop in range(3):
        for k, frame in enumerate(recorded):
            clock.time = (loop * 10 + k) * spec.cycle_time  # type: ignore[operator]
            assert rx.feed(refresh(frame), clock.time) is not None
            plain.feed(frame, clock.time)
    assert rx.stats.rejected == 0 and refresh.refreshed == 30
    assert plain.stats.rejected > 0  # as recorded: counter jumps (and, signed, stale)
    other = can.Message(arbitration_id=0x7AB, is_extended_id=False, data=b"\x01")
    assert refresh(other) is other  # not in the DBC: untouched


def test_refill_without_the_key_leaves_authenticated_frames_rejected(matrix: Matrix) -> None:
    spec = matrix.get("MAB_LongCmd")
    # Fixed keys: with random ones, a key of one's own would forge the 20-bit MAC once in 2^20.
    genuine = KeyRing.from_key(bytes(range(16)), "genuine")
    own = KeyRing.from_key(bytes(range(16, 32)), "own")
    recorded = TxState([spec], keys=genuine).frames(spec.name, 0.0)[0]
    clock = ManualClock(5.0)
    for keys in (KeyRing.absent(), own):  # no key; a key of one's own
        refresh = E2ERefresher(matrix, keys=keys, clock=clock.now)
        rx = Receiver(matrix, [spec], keys=genuine)
        assert rx.feed(refresh(recorded), clock.time) is None
        assert rx.stats.bad_mac == 1


@pytest.mark.realtime
def test_play_keeps_timing_at_speed_and_filters(bus_name: str) -> None:
    frames = _frames(100, 0.01) + _frames(100, 0.01, arbitration_id=0x200)
    frames.sort(key=lambda m: m.timestamp)
    with (
        can.Bus(interface="canloop", channel=bus_name) as tx,
        can.Bus(interface="canloop", channel=bus_name) as rx,
    ):
        stats = play(frames, {None: tx}, speed=2.0, id_filter=IdFilter.parse("0x123", None))
        got = []
        while (msg := rx.recv(0.5)) is not None:
            got.append(msg)
    assert stats.sent == 100 and stats.filtered == 100
    assert {m.arbitration_id for m in got} == {0x123} and len(got) == 100
    periods = np.diff([m.timestamp for m in got])
    print(
        f"replayed period mean {periods.mean() * 1e3:.3f} ms, max {periods.max() * 1e3:.2f} ms,"
        f" worst lateness {stats.max_lateness * 1e3:.2f} ms"
    )
    assert periods.mean() == pytest.approx(0.005, rel=0.03)


def test_channel_mapping_sends_each_channel_to_its_bus(bus_name: str) -> None:
    frames = _frames(3, 0.001)
    for frame in frames[1:]:
        frame.channel = "can1"
    with (
        can.Bus(interface="canloop", channel=bus_name) as bus_a,
        can.Bus(interface="canloop", channel=bus_name + "b") as bus_b,
        can.Bus(interface="canloop", channel=bus_name) as watch_a,
        can.Bus(interface="canloop", channel=bus_name + "b") as watch_b,
    ):
        stats = play(frames, {"can0": bus_a, "can1": bus_b}, speed=0.0)
        assert watch_a.recv(1.0) is not None and watch_a.recv(0.2) is None
        assert watch_b.recv(1.0) is not None and watch_b.recv(1.0) is not None
    assert stats.sent == 3 and stats.unmapped == 0


@pytest.mark.parametrize("refill", [True, False])
def test_replayed_inputs_are_accepted_by_a_live_node_only_when_refilled(
    tmp_path: Path, bus_name: str, matrix: Matrix, refill: bool
) -> None:
    stimulus = tmp_path / "plant_inputs.log"
    write_stimulus(stimulus, matrix, seconds=1.5)
    plant = start_restbus("PLANT", bus_name)
    heartbeat = matrix.get("PLANT_Heartbeat")
    rx = Receiver(matrix, [heartbeat])
    try:
        with can.Bus(interface="canloop", channel=bus_name) as observer:
            while rx.stats.accepted < 3:  # the node is up
                msg = observer.recv(10.0)
                assert msg is not None, "PLANT never came up"
                rx.feed(msg, msg.timestamp)
            args = ["replay", str(stimulus), "--bus", f"canloop:{bus_name}", "--loop", "3"]
            out = run_cli(*args, *(["--refill-e2e"] if refill else []), timeout=60)
            assert out.returncode == 0, out.stderr
            faults = []
            states = []
            deadline = time.monotonic() + 1.0  # what queued up during the replay, then 1 s
            while time.monotonic() < deadline and (msg := observer.recv(0.3)) is not None:
                accepted = rx.feed(msg, msg.timestamp)
                if accepted:
                    faults.append(accepted[1].signals["RxFaults"])
                    states.append(accepted[1].signals["NodeState"])
    finally:
        print(stop(plant))
    print(out.stdout)
    if refill:
        assert "E2E frames refilled" in out.stdout
        assert max(faults, default=0) == 0  # every replayed frame accepted, across loops
    else:
        assert max(faults, default=0) > 0  # the loop boundaries break the counters
    assert NodeState.RUNNING in states or not refill


def test_bad_arguments_are_one_line(tmp_path: Path) -> None:
    trace = tmp_path / "t.log"
    writer = can.Logger(str(trace))
    writer.on_message_received(_frames(1, 0.01)[0])
    writer.stop()
    assert "give --bus" in run_cli("replay", str(trace)).stderr
    assert "CHANNEL=SPEC" in run_cli("replay", str(trace), "--map", "can0").stderr
    assert "unknown interface" in run_cli("replay", str(trace), "--bus", "nope:1").stderr
    missing = run_cli("replay", str(tmp_path / "none.log"), "--bus", "canloop:x")
    assert missing.returncode == 2 and "none.log" in missing.stderr
