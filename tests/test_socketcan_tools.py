"""canloop with the real can-utils on a real kernel CAN stack (vcan, natively or in a guest).

Each test runs what a user with a vcan or a PEAK adapter runs: the kernel's acceptance
filters on a node's socket, ``canloop record`` / ``stats`` / ``convert`` / ``replay`` on
CAN FD and 29-bit frames sent by ``cansend`` and checked by ``candump``, and attacks made with
``cansend`` and ``cangen``.
"""

from __future__ import annotations

import itertools
import json
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from bench.perf.bus_bench import measure_throughput
from bench.perf.kernel_can_suite import SocketcanFactory
from bench.trace.reading import read_trace
from canloop.busspec import open_bus
from canloop.com.matrix import Matrix
from canloop.com.node import NodeState
from canloop.com.rx import Receiver
from canloop.diag import ecu as diagnostics
from tests.socketcan_tools import STARTUP_S, Candump, EcuProcess, need, receive_lists

pytestmark = pytest.mark.socketcan

VCAN = "vcan0"
BUS = f"socketcan:{VCAN}"
FLOOD_FRAMES = 1000  # ~3 s in the guest (~360 frames/s to each receiver there)


def canloop(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(
        [sys.executable, "-m", "bench.cli", *args],
        capture_output=True, text=True, timeout=timeout, check=False,
    )  # fmt: skip
    assert done.returncode == 0, f"canloop {' '.join(args)}:\n{done.stdout}\n{done.stderr}"
    return done


def wait_for_heartbeat(
    bus: can.BusABC,
    matrix: Matrix,
    name: str,
    state: NodeState | None = None,
    *,
    within: float = 30,
    faults_at_least: int = 0,
) -> dict[str, float]:
    """The first heartbeat of ``name`` from now on in ``state`` with that many RxFaults."""
    while bus.recv(0.0) is not None:  # what queued up before now does not count
        pass
    spec = matrix.get(f"{name}_Heartbeat")
    rx = Receiver(matrix, [spec])
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        msg = bus.recv(0.5)
        if msg is None:
            continue
        accepted = rx.feed(msg, time.monotonic())
        if not accepted:
            continue
        signals = accepted[1].signals
        if (state is None or signals["NodeState"] == state) and (
            signals["RxFaults"] >= faults_at_least
        ):
            return dict(signals)
    raise AssertionError(f"no {spec.name} {state!r} within {within} s")


@pytest.fixture
def plant(matrix: Matrix, tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], Path]]:
    """The PLANT alone on vcan0, its receive lists taken before it opened its socket."""
    stats = tmp_path / "PLANT.stats.json"
    with EcuProcess("plant", VCAN, "--stats-out", str(stats), log=tmp_path / "PLANT.log") as proc:
        yield proc, stats


def test_a_nodes_dbc_receive_filter_is_set_in_the_kernel(matrix: Matrix, tmp_path: Path) -> None:
    """The PLANT's socket is registered for exactly its DBC receive IDs and its diagnostic
    request IDs (dbc/diag/plant.toml: physical and functional), and the kernel
    delivers to it only those: the ``matches`` counters of /proc/net/can count what reached
    each filter, whatever else is on the wire."""
    with open_bus(BUS) as bus:
        before = receive_lists(VCAN)  # the test's own socket among them
        with EcuProcess("plant", VCAN, log=tmp_path / "PLANT.log"):
            wait_for_heartbeat(bus, matrix, "PLANT", within=STARTUP_S)
            mine = [e for e in receive_lists(VCAN) if e.key not in {b.key for b in before}]
            ids = sorted(e.can_id for e in mine)
            dbc_ids = [s.frame_id for s in matrix.received_by("PLANT")]
            wanted = sorted([*dbc_ids, *diagnostics.request_ids("PLANT")])
            assert ids == wanted, (ids, wanted, mine)
            assert all(e.can_mask & 0x7FF == 0x7FF for e in mine)  # exact IDs, no wildcard
            # Every DBC ID and some unknown ones, five times each.
            others = [s.frame_id for s in matrix.messages if s.frame_id not in wanted]
            start = {e.can_id: e.matches for e in mine}
            for _ in range(5):
                for frame_id in [*others, 0x7FF, 0x001]:
                    bus.send(can.Message(arbitration_id=frame_id, is_extended_id=False))
            # Then one it does receive: vcan delivers in order, so once this one has passed
            # its filter, so has every frame before it.
            last = dbc_ids[0]
            bus.send(can.Message(arbitration_id=last, is_extended_id=False))
            deadline = time.monotonic() + STARTUP_S
            while True:
                after = {
                    e.can_id: e.matches
                    for e in receive_lists(VCAN)
                    if e.key in {m.key for m in mine}
                }
                if after[last] > start[last] or time.monotonic() > deadline:
                    break
                time.sleep(0.01)  # polling the kernel's counters; they decide, not time
            assert after[last] == start[last] + 1, "the PLANT's own frame did not reach it"
            del after[last], start[last]
            assert after == start, "a frame the PLANT does not receive reached its socket"


FD_AND_EXTENDED = [
    "123#DEADBEEF",  # classic, 11 bit
    "1ABCDEF0#0102030405060708",  # classic, 29 bit
    "321##1" + "11" * 12,  # CAN FD, 12 bytes, bit rate switch
    "18FF0001##3" + "AB" * 64,  # CAN FD, 29 bit, 64 bytes, BRS + ESI
    "7FF##0",  # CAN FD, no data
]


def test_fd_and_29_bit_frames_through_record_stats_convert_and_replay(tmp_path: Path) -> None:
    recorded = tmp_path / "recorded.log"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "bench.cli", "record", "--bus", BUS, "-o", str(recorded)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _wait_until_listening(recorder)
        for frame in FD_AND_EXTENDED:
            subprocess.run([need("cansend"), VCAN, frame], check=True, timeout=30)
    finally:
        recorder.send_signal(2)
        recorder.communicate(timeout=20)
    frames = read_trace(recorded)
    assert [_cansend_form(m) for m in frames] == FD_AND_EXTENDED
    stats = canloop("stats", str(recorded)).stdout
    assert "5 frames" in stats or " 5 " in stats, stats
    for suffix in (".blf", ".asc", ".mcap"):
        converted = tmp_path / f"converted{suffix}"
        canloop("convert", str(recorded), str(converted))
        assert [_cansend_form(m) for m in read_trace(converted)] == FD_AND_EXTENDED, suffix
    dumped = tmp_path / "candump.log"
    with Candump(VCAN, dumped):
        canloop("replay", str(recorded), "--bus", BUS, "--speed", "0")
    assert [_cansend_form(m) for m in read_trace(dumped)] == FD_AND_EXTENDED


def test_replay_onto_vcan_keeps_ids_data_order_and_timing(tmp_path: Path, matrix: Matrix) -> None:
    """``canloop replay`` of a bench trace onto vcan0, recorded by the real candump."""
    source = Path(__file__).parent.parent / "traces" / "reference" / "input.blf"
    frames = read_trace(source)
    original = [m for m in frames if m.timestamp < frames[0].timestamp + 5]
    excerpt = tmp_path / "excerpt.log"
    with can.Logger(str(excerpt)) as log:
        for msg in original:
            log.on_message_received(msg)
    dumped = tmp_path / "candump.log"
    with Candump(VCAN, dumped):
        report = canloop("replay", str(excerpt), "--bus", BUS, timeout=60).stdout
    # The player's own worst lateness: how late the OS let it wake for a frame. A starved
    # guest (the host busy) makes it large; that part of the error is the OS's, not replay's.
    found = re.search(r"worst lateness ([0-9.]+) ms", report)
    assert found, report
    player_late_ms = float(found.group(1))
    played = read_trace(dumped)
    assert [(m.arbitration_id, bytes(m.data)) for m in played] == [
        (m.arbitration_id, bytes(m.data)) for m in original
    ]
    t_played = np.array([m.timestamp for m in played])
    t_original = np.array([m.timestamp for m in original])
    error_ms = ((t_played - t_played[0]) - (t_original - t_original[0])) * 1e3
    print(
        f"{len(played)} frames; replay timing error median {np.median(np.abs(error_ms)):.2f} ms, "
        f"p99 {np.percentile(np.abs(error_ms), 99):.2f} ms, max {np.abs(error_ms).max():.2f} ms; "
        f"the player's own worst lateness {player_late_ms:.2f} ms"
    )
    assert np.percentile(np.abs(error_ms), 99) < REPLAY_P99_MS + player_late_ms
    assert np.abs(error_ms).max() < REPLAY_MAX_MS + player_late_ms


FORGED = 200
FLOOD_FRAMES = 1000
FLOOD = ("-g", "1", "-D", "r", "-n", str(FLOOD_FRAMES))  # 1 ms apart, random data
# Beyond the player's own lateness. Measured in the guest (one CPU, syscalls ~100x dearer
# than on the host), host quiet: p99 8.3 ms, max 11.5 ms, see the note.
RX_DROP_SHARE = 0.05  # of a flood, what a busy receiver's socket may drop (see the test)
REPLAY_P99_MS = 20.0
REPLAY_MAX_MS = 100.0


def test_forged_commands_from_cansend_and_a_cangen_flood_leave_the_plant_coasting(
    plant: tuple[EcuProcess, Path], matrix: Matrix, tmp_path: Path
) -> None:
    """Nobody sends genuine commands; an attacker sends MAB_LongCmd frames with cansend
    (full throttle, a made-up MAC) while cangen floods the bus with random frames. The
    PLANT rejects every frame of its inputs that reached it (candump, beside it, says how
    many), counts each, and coasts: its documented safe state (docs/safe_states.md)."""
    proc, stats_file = plant
    command = matrix.get("MAB_LongCmd")
    forged = f"{command.frame_id:03X}#" + "FF" * command.length
    dumped = tmp_path / "attack.log"
    with open_bus(BUS) as bus:
        wait_for_heartbeat(bus, matrix, "PLANT", NodeState.DEGRADED, within=STARTUP_S)
        with Candump(VCAN, dumped):
            floods = [  # random 29-bit traffic, and random data under the command's ID
                subprocess.Popen([need("cangen"), VCAN, "-e", *FLOOD, "-L", "r"]),
                subprocess.Popen(
                    [need("cangen"), VCAN, "-I", f"{command.frame_id:X}", *FLOOD, "-L", "8"]
                ),
            ]
            for _ in range(FORGED):
                subprocess.run([need("cansend"), VCAN, forged], check=True, timeout=30)
            for flood in floods:
                flood.wait(120)
            # The heartbeat says it too (RxFaults saturates at 255).
            wait_for_heartbeat(bus, matrix, "PLANT", NodeState.DEGRADED, faults_at_least=200)
    proc.stop()  # it writes its stats as it stops
    stats = json.loads(stats_file.read_text())
    inputs = {s.frame_id for s in matrix.received_by("PLANT")}
    attack = [m for m in read_trace(dumped) if m.arbitration_id in inputs and not m.is_extended_id]
    rejected = sum(v for k, v in stats["rx"].items() if k != "accepted")
    print(f"PLANT rx {stats['rx']}; {len(attack)} frames of its inputs on the bus")
    # Every frame of its inputs that reached it is a forged command, counted and rejected.
    # (Random IDs stay 29-bit: a random frame that is a well-formed BENCH_Control, which
    # has no CRC or MAC, would be obeyed — the bench's own control is not protected.)
    sent = FORGED + FLOOD_FRAMES  # cansend's, and cangen's on the command's ID
    assert {m.arbitration_id for m in attack} == {command.frame_id}
    assert stats["rx"]["accepted"] == 0
    # What the PLANT's socket could not queue the kernel drops before the PLANT sees it (a
    # CAN controller's RX overrun): on the guest's one CPU the two floods and cansend outrun
    # it at times (a fresh-clone run counted 1182 of 1200). None may be accepted; at most
    # RX_DROP_SHARE of them may be lost on the way.
    assert sent * (1.0 - RX_DROP_SHARE) <= rejected <= sent, (rejected, sent)
    speeds = [
        m
        for m in read_trace(dumped)
        if m.arbitration_id == matrix.get("PLANT_VehicleState").frame_id
    ]
    state = matrix.get("PLANT_VehicleState")
    v = [state.decode(bytes(m.data))["VehicleSpeed"] for m in speeds]
    assert len(v) > 10 and all(b <= a + 1e-6 for a, b in itertools.pairwise(v)), "not coasting"


def _wait_until_listening(recorder: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + STARTUP_S
    while recorder.poll() is None and time.monotonic() < deadline:
        if any(e.ident == "raw" for e in receive_lists(VCAN) if e.can_mask == 0):
            return
        time.sleep(0.05)
    recorder.kill()  # still starting (or gone): its output says which
    raise AssertionError(f"canloop record did not listen within {STARTUP_S:.0f} s: "
                         f"{recorder.communicate(timeout=20)}")  # fmt: skip


def _cansend_form(msg: can.Message) -> str:
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_fd:
        flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
        return f"{ident}##{flags:X}{bytes(msg.data).hex().upper()}"
    return f"{ident}#{bytes(msg.data).hex().upper()}"


def test_a_flood_reaches_four_receiver_processes_whole_and_in_order() -> None:
    """``make bench``'s kernel-CAN figures (bench/perf/kernel_can_suite.py) count on it: one
    sender floods vcan0 as fast as the kernel takes frames, and each of four receiver
    processes gets every frame, in order (the measurement checks each sequence number)."""
    figures = measure_throughput(SocketcanFactory(VCAN), FLOOD_FRAMES, 4)
    print(f"vcan flood: {figures['min_fps']:.0f} frames/s to each of 4 receivers, "
          f"sent at {figures['send_fps']:.0f}/s")  # fmt: skip
    assert [r["received"] for r in figures["per_receiver"]] == [FLOOD_FRAMES] * 4
    assert figures["total_lost"] == 0
