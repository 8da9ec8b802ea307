"""Virtual time: the embedded hub as time master of lockstep node clocks."""

from __future__ import annotations

import json
import math
import re
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import numpy as np
import pytest

from bench.harness.run import check_virtual_time
from bench.scenarios import SCENARIOS
from bench.trace import load_frames
from canloop.busspec import BusSpecError, parse_bus_spec
from canloop.clock import VirtualClock
from canloop.com.matrix import Matrix
from canloop.com.node import Node
from canloop.embedded import paths, wire
from canloop.embedded.interface import EmbeddedBus, VirtualTimeStallError
from canloop.embedded.virtual_hub import STALL_NOTICE_ENV
from canloop.frame_bits import classic_frame_bits
from tests import timing
from tests.nodes import run_cli
from tests.traces import assert_same_trace, without_channel


def participant(name: str, node: str, expect: int = 0) -> EmbeddedBus:
    return EmbeddedBus(
        name, clock="virtual", participant=True, expect_participants=expect, client_name=node
    )


def drain(bus: can.BusABC) -> list[can.Message]:
    frames = []
    while (msg := bus.recv(1.0)) is not None:
        frames.append(msg)
    return frames


@contextmanager
def closing(*buses: can.BusABC) -> Iterator[None]:
    try:
        yield
    finally:
        for bus in buses:
            bus.shutdown()


def run_nodes(matrix: Matrix, name: str, nodes: tuple[str, ...], seconds: float) -> None:
    buses = [participant(name, n, expect=len(nodes)) for n in nodes]
    with closing(*buses):
        runtimes = [Node(n, matrix, b, VirtualClock(b)) for n, b in zip(nodes, buses, strict=True)]
        threads = [threading.Thread(target=r.run, args=(seconds,)) for r in runtimes]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)


def test_periodic_messages_land_exactly_on_their_dbc_cycle(matrix: Matrix, bus_name: str) -> None:
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener")
    with closing(listener):
        run_nodes(matrix, bus_name, ("PLANT", "MAB"), 5.0)
        frames = drain(listener)
    assert frames[0].timestamp == 0.0
    stamps: dict[int, list[float]] = defaultdict(list)
    for msg in frames:
        stamps[msg.arbitration_id].append(msg.timestamp)
    checked = 0
    for spec in matrix.sent_by(["PLANT", "MAB"]):
        if not spec.cycle_time or spec.frame_id not in stamps:
            continue
        t = np.asarray(stamps[spec.frame_id])
        periods = np.diff(t)
        # To the microsecond: no jitter at all, whatever the machine was doing.
        assert np.abs(periods - spec.cycle_time).max() < 1e-6, (spec.name, periods.max())
        assert len(t) == pytest.approx(5.0 / spec.cycle_time, abs=1)
        checked += 1
    assert checked >= 6


def test_every_frame_reaches_a_node_before_its_clock_passes_the_frame(
    matrix: Matrix, bus_name: str
) -> None:
    """Conservative synchronisation: a node reads each frame at its first wake after the
    frame's timestamp — never later, never from the future — and loses none."""
    seen: list[tuple[float, float]] = []
    wakes: list[float] = []
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener")
    buses = [participant(bus_name, n, expect=2) for n in ("PLANT", "MAB")]
    with closing(listener, *buses):
        plant = Node("PLANT", matrix, buses[0], VirtualClock(buses[0]))
        mab_clock = VirtualClock(buses[1])
        mab = Node("MAB", matrix, buses[1], mab_clock)
        mab.taps.append(lambda msg: seen.append((msg.timestamp, mab_clock.now())))
        mab.listeners.append(lambda _spec, _snap: wakes.append(mab_clock.now()))
        threads = [threading.Thread(target=n.run, args=(3.0,)) for n in (plant, mab)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        sent_by_plant = [
            m.timestamp
            for m in drain(listener)
            if m.arbitration_id in {s.frame_id for s in matrix.sent_by("PLANT")}
        ]
    assert len(seen) > 500
    stamps = np.array([s for s, _ in seen])
    nows = np.array([n for _, n in seen])
    assert (stamps <= nows).all()
    # Read at the MAB's next run: its deadlines are at most one 10 ms slot apart.
    assert (nows - stamps).max() <= 0.02 + 1e-9
    # Nothing lost: every PLANT frame before the MAB stopped reached it, in order.
    assert list(stamps) == sent_by_plant[: len(stamps)]
    assert len(stamps) >= len(sent_by_plant) - 10


def test_frames_of_one_instant_are_delivered_in_arbitration_order(bus_name: str) -> None:
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener")
    a, b = participant(bus_name, "A", 2), participant(bus_name, "B", 2)
    with closing(listener, a, b):
        # B sends the lower ID last; both at t = 0. The bus delivers by priority.
        a.send(can.Message(arbitration_id=0x300, data=b"\x01", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x310, data=b"\x02", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x100, data=b"\x03", is_extended_id=False))
        wake_a = threading.Thread(target=lambda: a.wait_virtual(1.0, 10.0))
        wake_a.start()
        got = b.wait_virtual(1.0, 10.0)  # woken by A's frame at t = 0
        assert got is not None
        assert (got.arbitration_id, got.timestamp) == (0x300, 0.0)
        a.leave_virtual_time()
        b.leave_virtual_time()
        wake_a.join(10)
        ids = [m.arbitration_id for m in drain(listener)]
    assert ids == [0x100, 0x300, 0x310]


def _lockstep(bus: EmbeddedBus, period: float, steps: int, frame_id: int) -> list[can.Message]:
    """A periodic participant: sends one frame per step, reads what came; what it read."""
    got: list[can.Message] = []
    for k in range(steps):
        bus.send(can.Message(arbitration_id=frame_id, data=k.to_bytes(2, "little")))
        msg = bus.wait_virtual(round((k + 1) * period, 9), 10.0)
        while msg is not None:
            got.append(msg)
            msg = bus.recv(0.0)
    bus.leave_virtual_time()
    return got


def _fast_and_slow(bus_name: str) -> tuple[list[can.Message], list[can.Message], EmbeddedBus]:
    """A at 10 ms, B at 20 ms, 0.2 s of virtual time: what B read, the listener's trace, A."""
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener")
    a, b = participant(bus_name, "A", 2), participant(bus_name, "B", 2)
    with closing(listener, a, b):
        fast = threading.Thread(target=_lockstep, args=(a, 0.01, 20, 0x100))
        fast.start()
        seen_by_b = _lockstep(b, 0.02, 10, 0x200)
        fast.join(10)
        return seen_by_b, drain(listener), a


def test_a_participant_released_alone_runs_on_to_the_next_deadline_of_the_others(
    bus_name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen_by_b, trace, a = _fast_and_slow(bus_name)
    # A is alone at every odd 10 ms: it goes on to B's next deadline without a round trip.
    assert a.advances >= 9
    assert a.releases + a.advances >= 20
    # Nothing changes on the bus: each frame stamped with the step that sent it, and B reads
    # at its wake at t exactly A's frames sent before t.
    assert [(m.arbitration_id, m.timestamp) for m in trace if m.arbitration_id == 0x100] == [
        (0x100, pytest.approx(k * 0.01)) for k in range(20)
    ]
    read_at = [int.from_bytes(m.data, "little") for m in seen_by_b]
    assert read_at == list(range(20))  # the last, sent at 190 ms, at its wake at 200 ms
    # The same exchange released through the hub at every deadline gives the same trace.
    monkeypatch.setenv("CANLOOP_VIRTUAL_GRANTS", "0")
    _seen, plain, a_plain = _fast_and_slow(bus_name + "p")
    assert a_plain.advances == 0
    assert [(m.arbitration_id, m.timestamp, bytes(m.data)) for m in plain] == [
        (m.arbitration_id, m.timestamp, bytes(m.data)) for m in trace
    ]


def test_no_grant_while_a_participant_waits_for_frames_without_a_deadline(bus_name: str) -> None:
    """A deadline-free participant answers a frame at the time it is delivered: a node
    running ahead on a grant would miss the answer."""
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener")
    a, b = participant(bus_name, "A", 3), participant(bus_name, "B", 3)
    c = participant(bus_name, "C", 3)
    answers: list[float] = []

    def answer() -> None:
        while (msg := c.wait_virtual(math.inf, 10.0)) is not None:
            if msg.arbitration_id == 0x100:
                answers.append(c.virtual_time)
                c.send(can.Message(arbitration_id=0x300, data=msg.data))
            if len(answers) == 20:
                break
        c.leave_virtual_time()

    with closing(listener, a, b, c):
        threads = [
            threading.Thread(target=answer),
            threading.Thread(target=_lockstep, args=(a, 0.01, 20, 0x100)),
        ]
        for thread in threads:
            thread.start()
        _lockstep(b, 0.02, 10, 0x200)
        for thread in threads:
            thread.join(10)
        trace = drain(listener)
    assert a.advances == 0
    # Each answer is stamped with the instant of the frame it answers, as without grants.
    assert [m.timestamp for m in trace if m.arbitration_id == 0x300] == pytest.approx(
        [k * 0.01 for k in range(20)]
    )


def _hub_log_says(bus_name: str, *words: str, within: float = 10.0) -> str:
    """The first line of the hub's log holding every one of ``words`` (waits for it)."""
    deadline = time.monotonic() + within
    while True:
        for line in paths.log_path(bus_name).read_text().splitlines():
            if all(word in line for word in words):
                return line
        assert time.monotonic() < deadline, f"the hub never logged {words}"
        time.sleep(0.01)


def test_a_frame_sent_by_a_listener_during_a_grant_counts_as_sent_when_it_ends(
    bus_name: str,
) -> None:
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener")
    a, b = participant(bus_name, "A", 2), participant(bus_name, "B", 2)
    granted = threading.Event()
    sent = threading.Event()
    held: list[str] = []
    got_a: list[tuple[float, can.Message]] = []

    def run_a() -> None:
        for k in range(6):
            msg = a.wait_virtual(round((k + 1) * 0.01, 9), 10.0)
            if a.virtual_time == pytest.approx(0.01) and not granted.is_set():
                granted.set()  # released alone at 10 ms with a horizon of 20 ms
                sent.wait(10)
                # Hold the grant until the hub says it has the listener's frame in hand.
                held.append(_hub_log_says(bus_name, "held during the grant of", "listener"))
            while msg is not None:
                got_a.append((a.virtual_time, msg))
                msg = a.recv(0.0)
        a.leave_virtual_time()

    seen_by_b: list[can.Message] = []
    with closing(listener, a, b):
        threads = [
            threading.Thread(target=run_a),
            threading.Thread(target=lambda: seen_by_b.extend(_lockstep(b, 0.02, 3, 0x200))),
        ]
        for thread in threads:
            thread.start()
        assert granted.wait(10)
        listener.send(can.Message(arbitration_id=0x7AB, data=b"\x01"))
        sent.set()
        for thread in threads:
            thread.join(10)
        trace = drain(listener)
    # The hub received it during A's grant (its log says so; the test held the grant open).
    assert held and "#" in held[0] and " A (pid" in held[0], held
    # Not stamped where the hub's clock stood when it arrived (10 ms): A ran its 20 ms step
    # before the frame could reach it, so nobody may see it stamped before 20 ms.
    (injected,) = [m for m in seen_by_b if m.arbitration_id == 0x7AB]
    assert injected.timestamp >= 0.02 - 1e-9
    # And A reads it at its first wake after that stamp, like any frame.
    first_wake = (math.floor(injected.timestamp / 0.01 + 1e-6) + 1) * 0.01
    assert [(t, m.arbitration_id) for t, m in got_a if m.arbitration_id == 0x7AB] == [
        (pytest.approx(first_wake), 0x7AB)
    ]
    assert 0x7AB not in {m.arbitration_id for m in trace}  # a listener hears no own frames


def test_going_on_without_a_grant_is_a_protocol_error(bus_name: str) -> None:
    a, b = participant(bus_name, "A", 2), participant(bus_name, "B", 2)
    with closing(a, b):
        a._send_record(wire.control_record(wire.Kind.ADVANCE, 5.0))  # no release gave that
        with pytest.raises(can.CanOperationError, match="hub"):
            for _ in range(3):
                a.wait_virtual(1.0, 10.0)
    deadline = time.monotonic() + 10.0
    while "outside its grant" not in paths.log_path(bus_name).read_text():
        assert time.monotonic() < deadline, "the hub did not say why it dropped the client"
        time.sleep(0.05)
    assert "ADVANCE to 5.000000 s outside its grant" in paths.log_path(bus_name).read_text()


class _SlowSender:
    """A socket whose sends take a while: widens the window in which a second thread of
    the same bus sends too (the race CI hit under load)."""

    def __init__(self, sock: object) -> None:
        self._sock = sock

    def sendall(self, data: bytes) -> None:
        self._sock.sendall(data)  # type: ignore[attr-defined]
        time.sleep(0.2)

    def __getattr__(self, name: str) -> object:
        return getattr(self._sock, name)


def test_batched_frames_go_out_once_when_one_thread_waits_and_another_leaves(
    bus_name: str,
) -> None:
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener")
    a, b = participant(bus_name, "A", 2), participant(bus_name, "B", 2)
    with closing(listener, a, b):
        a.send(can.Message(arbitration_id=0x300, data=b"\x01", is_extended_id=False))
        a._sock = _SlowSender(a._sock)  # type: ignore[assignment]
        wake_a = threading.Thread(target=lambda: a.wait_virtual(1.0, 10.0))
        wake_a.start()
        got = b.wait_virtual(1.0, 10.0)  # A's WAIT is in: its frame was delivered
        assert got is not None and got.arbitration_id == 0x300
        a.leave_virtual_time()  # while A's thread is still inside its send
        b.leave_virtual_time()
        wake_a.join(10)
        ids = [m.arbitration_id for m in drain(listener)]
    assert ids == [0x300]


def test_time_holds_until_every_expected_participant_has_joined(bus_name: str) -> None:
    alone = participant(bus_name, "BENCH", expect=2)
    with closing(alone), pytest.raises(VirtualTimeStallError, match="1 of 2 joined"):
        alone.wait_virtual(1.0, stall_timeout=3.0)
    assert alone.virtual_time == 0.0


def test_a_hung_participant_is_named(bus_name: str) -> None:
    waiting, hung = participant(bus_name, "BENCH"), participant(bus_name, "MAB")
    with closing(waiting, hung), pytest.raises(VirtualTimeStallError, match="running: MAB"):
        waiting.wait_virtual(1.0, stall_timeout=3.0)  # MAB never waits: time cannot move


def test_real_and_virtual_clients_cannot_share_a_bus(bus_name: str) -> None:
    real = EmbeddedBus(bus_name)
    with closing(real), pytest.raises(can.CanInitializationError, match="runs in real time"):
        EmbeddedBus(bus_name, clock="virtual")


def test_virtual_time_is_refused_with_real_hardware() -> None:
    with pytest.raises(BusSpecError, match="real interface"):
        parse_bus_spec("socketcan:vcan0,clock=virtual")
    with pytest.raises(BusSpecError, match="embedded bus"):
        check_virtual_time(parse_bus_spec("virtual:x"), ())
    with pytest.raises(BusSpecError, match="external nodes"):
        check_virtual_time(parse_bus_spec("canloop:x"), ("MAB",))
    result = run_cli("run", "catchup", "--clock", "virtual", "--without", "MAB")
    assert result.returncode == 2
    assert "real ECU cannot follow the bench's clock" in result.stderr


@pytest.mark.slow
def test_catchup_in_virtual_time_passes_and_is_byte_identical_in_both_executions(
    tmp_path: Path, bus_name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each node its own process, then all co-scheduled in one (issue 17), then co-scheduled
    with every deadline released through the hub, then in processes again with the hub's
    STALL notice (who holds time back) every half millisecond of wall time instead of every
    2 s: the same trace, byte for byte.

    The last run is what a busy host does to the lockstep: a node that takes seconds (the
    cloud planner's compute, a starved core) has the hub tell everyone waiting why. Once a
    notice that came just before a release with a grant ended the grant, so the trace
    depended on the host's speed (CI, issue 13: the lossy cloud run differed)."""
    traces, lockstep = [], []
    for run in ("process", "co-scheduled", "no-grants", "stall-notices"):
        if run == "no-grants":
            monkeypatch.setenv("CANLOOP_VIRTUAL_GRANTS", "0")
        if run == "stall-notices":
            monkeypatch.delenv("CANLOOP_VIRTUAL_GRANTS")
            monkeypatch.setenv(STALL_NOTICE_ENV, "0.0005")
        out = tmp_path / run
        execution = "co-scheduled" if run in ("co-scheduled", "no-grants") else "process"
        bus = bus_name if run != "stall-notices" else bus_name + "s"
        result = run_cli(
            "run", "catchup", "--clock", "virtual", "--bus", f"canloop:{bus}",
            "--exec", execution, "--out", str(out), timeout=300,
        )  # fmt: skip
        assert result.returncode == 0, result.stdout + result.stderr
        traces.append((out / "trace.log").read_bytes())
        lockstep.append(json.loads((out / "summary.json").read_text())["lockstep"])
    assert len(traces[0]) > 1_000_000
    assert_same_trace(traces[0], traces[1], "co-scheduled")
    assert_same_trace(traces[0], traces[2], "co-scheduled without grants")
    assert_same_trace(*map(without_channel, (traces[0], traces[3])), "STALL notices every 0.5 ms")
    notices = paths.log_path(bus_name + "s").read_text().count("virtual time stuck at")
    assert notices > 100, notices  # the notices the run was meant to have
    grants = re.findall(
        r"(\d+) releases, (\d+) of them with a grant", paths.log_path(bus_name).read_text()
    )
    assert len(grants) == 1  # the process run's hub; the co-scheduled ones were in-process
    assert int(grants[0][1]) > 1000  # the PLANT, alone at every other 10 ms instant
    assert lockstep[1]["grants"] == int(grants[0][1])  # the same lockstep, step for step
    assert lockstep[1]["releases"] == int(grants[0][0])
    assert lockstep[2]["grants"] == 0
    assert SCENARIOS["catchup"].run_time == 90.0
    # Timing assertions become exact: every periodic message on its DBC cycle to the µs.
    frames = load_frames(tmp_path / "process" / "trace.log")
    matrix = Matrix.load()
    for spec in matrix.messages:
        if not spec.cycle_time or "BENCH" in spec.senders:
            continue
        stamps = frames.timestamp[frames.arbitration_id == spec.frame_id]
        periods = np.diff(np.unique(stamps))  # mux instances share their cycle's instant
        steady = periods[2:-2]  # start-up and the stop phase aside
        assert len(steady) > 50, spec.name
        assert np.abs(steady - spec.cycle_time).max() < 1e-6, (spec.name, steady.max())


class BusyApp:
    """An application whose every 10th step burns more CPU than its period."""

    period = 0.01

    def __init__(self) -> None:
        self.steps = 0

    def step(self, now: float, rx: object) -> dict[str, dict[str, float]]:
        self.steps += 1
        if self.steps % 10 == 0:
            started = time.thread_time()
            while time.thread_time() - started < 0.015:
                pass
        return {}


@pytest.mark.parametrize("on_bus", [True, False])
def test_slow_code_is_a_deadline_miss_in_virtual_time(
    matrix: Matrix, bus_name: str, on_bus: bool
) -> None:
    """Virtual time does not hide slow code: a step over its period in CPU time counts. A
    node process in virtual time keeps the count off the bus (``cpu_figures_on_bus=False``,
    canloop.runner): a CPU-time figure changes with the machine's load, and the trace
    must not."""
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener")
    bus = participant(bus_name, "PLANT")
    with closing(listener, bus):
        node = Node(
            "PLANT", matrix, bus, VirtualClock(bus), app=BusyApp(), cpu_figures_on_bus=on_bus
        )
        node.run(1.0)
        beats = [m for m in drain(listener) if m.arbitration_id == 0x703]
    assert node.cpu_overruns == 10
    assert node.stats()["cpu_overruns"] == 10
    heartbeat = matrix.get("PLANT_Heartbeat")
    last = heartbeat.decode(beats[-1].data)
    if on_bus:
        assert last["DeadlineMisses"] >= 9  # the last heartbeat went out before the last miss
    else:
        assert {heartbeat.decode(b.data)["DeadlineMisses"] for b in beats} == {0}
    # ... while virtual time itself did not move: the schedule stayed exact.
    assert [b.timestamp for b in beats[:10]] == pytest.approx([0.1 * k for k in range(10)])


# -- the bus timing model ----------------------------------------------------------------
BITRATE = 500_000


def timed_participant(name: str, node: str, expect: int) -> EmbeddedBus:
    return EmbeddedBus(
        name,
        clock="virtual",
        participant=True,
        expect_participants=expect,
        client_name=node,
        bitrate=BITRATE,
    )


def sender(bus: EmbeddedBus, frame_id: int, period: float, count: int) -> None:
    """Offer one 8-byte frame every ``period`` s of virtual time, ``count`` times."""
    for k in range(count):
        bus.send(can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=False))
        bus.wait_virtual((k + 1) * period, 10.0)
    bus.leave_virtual_time()


def run_senders(bus_name: str, plans: list[tuple[int, float, int]]) -> list[can.Message]:
    listener = EmbeddedBus(bus_name, clock="virtual", client_name="listener", bitrate=BITRATE)
    buses = [timed_participant(bus_name, f"N{i}", len(plans)) for i in range(len(plans))]
    with closing(listener, *buses):
        threads = [
            threading.Thread(target=sender, args=(bus, *plan))
            for bus, plan in zip(buses, plans, strict=True)
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        return drain(listener)


def test_a_frame_takes_its_exact_length_on_the_wire(bus_name: str) -> None:
    frames = run_senders(bus_name, [(0x123, 0.01, 3)])
    bits = classic_frame_bits(0x123, bytes(8))
    assert bits > 111  # 8 zero bytes: plenty of stuff bits
    assert [m.timestamp for m in frames] == pytest.approx(
        [k * 0.01 + bits / BITRATE for k in range(3)], abs=1e-12
    )


def test_the_higher_priority_wins_when_frames_contend(bus_name: str) -> None:
    # Both flood the bus from t = 0 at twice what it can carry, each alone.
    period = classic_frame_bits(0x100, bytes(8)) / BITRATE / 2
    frames = run_senders(bus_name, [(0x200, period, 200), (0x100, period, 200)])
    ids = [m.arbitration_id for m in frames]
    assert sorted(ids) == [0x100] * 200 + [0x200] * 200  # nothing lost
    # While 0x100 has a frame waiting it wins every arbitration: all of it goes first.
    assert ids[:200] == [0x100] * 200
    stamps = np.array([m.timestamp for m in frames])
    gaps = np.diff(stamps)
    assert gaps.min() > 0  # one frame at a time, back to back
    assert (gaps <= 2 * period * 1.01 + 1e-12).all()


def test_above_full_load_frames_queue_and_the_trace_shows_it(bus_name: str) -> None:
    duration = classic_frame_bits(0x321, bytes(8)) / BITRATE
    offered = 1.35  # 135 % of what the bus can carry
    period = duration / offered
    frames = run_senders(bus_name, [(0x321, period, 300)])
    stamps = np.array([m.timestamp for m in frames])
    assert len(stamps) == 300
    # Back to back: the bus is 100 % busy, each frame right after the previous one ...
    assert np.diff(stamps) == pytest.approx(duration, rel=1e-9)
    # ... so queueing delay grows linearly with the excess load.
    offered_at = period * np.arange(300)
    latency = stamps - offered_at
    assert latency[-1] == pytest.approx(duration + 299 * (duration - period), rel=1e-6)
    assert latency[-1] > 20 * duration


@pytest.mark.realtime
def test_in_real_time_too_frames_take_their_wire_time_and_contend(bus_name: str) -> None:
    # A slow bus (50 kbit/s: 2.5 ms a frame) so a loaded test machine still queues the
    # whole burst while the first frames are on the wire.
    slow = 50_000
    listener = EmbeddedBus(bus_name, bitrate=slow, client_name="listener")
    talker = EmbeddedBus(bus_name, bitrate=slow, client_name="talker")
    duration = classic_frame_bits(0x100, bytes(8)) / slow
    with closing(listener, talker):
        # A burst faster than the bus: low priority first, then high priority.
        started = time.perf_counter()
        high_sent = 0.0
        for frame_id in (0x200, 0x100):
            if frame_id == 0x100:
                high_sent = time.perf_counter() - started  # the first 0x100 is queued now
            for _ in range(100):
                message = can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=False)
                talker.send(message)
        high_done = time.perf_counter() - started  # the last 0x100 is queued now
        frames = [listener.recv(5.0) for _ in range(200)]
    assert all(m is not None for m in frames)
    received = [m for m in frames if m is not None]
    ids = [m.arbitration_id for m in received]
    # Only the 0x200 frames that went before the first 0x100 was waiting precede it; then
    # every 0x100 wins arbitration over the 0x200 frames still queued. How many went first
    # is bounded by how long this process took to queue 100 frames (a busy machine takes
    # longer) and how late the hub may read them (the OS slack measured here), one frame
    # per wire time, plus the one on the wire and one in the hub's hand. The same bound
    # holds inside the 0x100 block: a 0x200 can win a slot only while the next 0x100 is not
    # queued yet (this thread, preempted beside a CPU hog, once left a 2.5 ms slot so).
    first_high = ids.index(0x100)
    allowed = math.floor((high_sent + timing.os_slack()) / duration) + 2
    last_high = len(ids) - 1 - ids[::-1].index(0x100)
    interleaved = ids[first_high:last_high].count(0x200)
    allowed_inside = math.floor((high_done - high_sent + timing.os_slack()) / duration) + 2
    print(
        f"{first_high} low-priority frames first; {high_sent * 1e3:.2f} ms to queue "
        f"them allows {allowed}; {interleaved} among the high-priority ones, "
        f"{(high_done - high_sent) * 1e3:.2f} ms to queue those allows {allowed_inside}"
    )
    assert first_high <= allowed, ids[:10]
    assert first_high < 100  # the high-priority frames did overtake the queued ones
    assert interleaved <= allowed_inside, ids[first_high : last_high + 1]
    assert ids.count(0x100) == 100 and last_high - first_high + 1 - interleaved == 100
    stamps = np.array([m.timestamp for m in received])
    # Back to back on a saturated bus: stamps one exact frame length apart.
    # (to a µs: epoch-second floats resolve ~0.2 µs)
    assert np.diff(stamps)[first_high + 1 :] == pytest.approx(duration, abs=1e-6)
    assert stamps[-1] - stamps[0] >= 199 * duration * 0.999


def test_buses_of_one_name_must_agree_on_the_timing_model(bus_name: str) -> None:
    timed = EmbeddedBus(bus_name, bitrate=BITRATE)
    with closing(timed), pytest.raises(can.CanInitializationError, match="timing model"):
        EmbeddedBus(bus_name)


def test_a_participant_gets_only_what_its_filter_accepts(bus_name: str) -> None:
    """In virtual time the hub filters the mailbox: a node wakes with its frames only."""
    a, b = participant(bus_name, "A", 2), participant(bus_name, "B", 2)
    with closing(a, b):
        b.set_filters([{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
        for arbitration_id in (0x300, 0x100, 0x310, 0x100):
            a.send(can.Message(arbitration_id=arbitration_id, data=b"\x01", is_extended_id=False))
        wake_a = threading.Thread(target=lambda: a.wait_virtual(0.5, 10.0))
        wake_a.start()
        before = b.records_read
        first = b.wait_virtual(0.5, 10.0)  # released at 0.5 with its mail
        rest = drain_now(b)
        wake_a.join(10)
        ids = [m.arbitration_id for m in [first, *rest] if m is not None]
        assert ids == [0x100, 0x100]
        assert b.records_read - before == 3  # two frames and the release, nothing else
        a.leave_virtual_time()
        b.leave_virtual_time()


def drain_now(bus: can.BusABC) -> list[can.Message]:
    frames = []
    while (msg := bus.recv(0.0)) is not None:
        frames.append(msg)
    return frames


def test_a_node_waits_out_a_slow_start_that_the_bench_would_not(bus_name: str) -> None:
    """At t = 0 a node's clock is patient (the bench judges the start-up): the node keeps
    waiting past its 0.5 s stall timeout until the late participant joins, then time runs.
    (Without ``patient_at_start`` the same wait raises VirtualTimeStallError: checked.)"""
    node = participant(bus_name, "MAB", expect=2)
    clock = VirtualClock(node, stall_timeout=0.5, patient_at_start=True)
    late: list[EmbeddedBus] = []

    def join_late() -> None:
        time.sleep(1.5)  # the slow start being simulated, not a wait for a result
        late.append(participant(bus_name, "ENV", expect=2))
        late[0].leave_virtual_time()

    joiner = threading.Thread(target=join_late)
    started = time.monotonic()
    joiner.start()
    with closing(node):
        assert clock.wait_for_frame(node, 1.0) is None
        waited = time.monotonic() - started
        assert clock.now() == 1.0 and waited >= 1.5, waited
        joiner.join(10)
    for bus in late:
        bus.shutdown()
