"""An attacker on the bus who knows the DBC but not the SecOC key cannot change the vehicle's
speed: forged commands and replayed recordings of valid ones are rejected and counted.

Closed loop in virtual time (deterministic, so "did not change the speed" is exact): the PLANT
node, a controller playing MAB and BENCH, and an attacker node, each on its own thread and
embedded-bus participant. Then the PLANT process as device under test in real time.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest

from canloop.clock import VirtualClock
from canloop.com import e2e
from canloop.com.matrix import Matrix
from canloop.com.node import Node, Outputs, ScenarioState
from canloop.com.rx import Receiver
from canloop.com.secoc import Authenticator, KeyRing, default_keyring, slot
from canloop.com.tester import BusTester
from canloop.embedded.interface import EmbeddedBus
from plant.node import PlantApp, PlantConfig
from tests.nodes import start_node, stop

CYCLE = 0.020
SECONDS = 4.0
COMMANDS = ("MAB_LongCmd", "MAB_SteerCmd")

# Both keys are fixed. A forger with a key of its own guesses MAB_LongCmd's 20-bit MAC right
# once in 2^20 frames: with random keys, one run in ~5000 of 200 forged frames lets a
# full-throttle command through (CI saw it once). That is the MAC length working as designed,
# so the closed loop is made exact instead: with these two keys no forged frame verifies,
# and the run is the same every time.
GENUINE = KeyRing.from_key(
    hashlib.sha256(b"canloop test: the genuine key").digest()[:16], "genuine"
)
OWN = KeyRing.from_key(hashlib.sha256(b"canloop test: the forger's key").digest()[:16], "own")


def profile(now: float) -> tuple[float, float]:
    """The genuine controller: 3 kN traction for 1 s, then 3 kN braking."""
    return (3000.0, 0.0) if now < 1.0 else (0.0, -3000.0)


class Controller:
    """Plays the bench (scenario running) and, if ``commands``, the MAB with :func:`profile`."""

    period = CYCLE

    def __init__(self, commands: bool) -> None:
        self.commands = commands

    def step(self, now: float, rx: Receiver) -> Outputs:
        out: dict[str, dict[str, float]] = {
            "BENCH_Control": {"ScenarioState": ScenarioState.RUN, "SimTime": now}
        }
        if self.commands:
            traction, brake = profile(now)
            out["MAB_LongCmd"] = {"TractionForceReq": traction, "BrakeForceReq": brake}
            out["MAB_SteerCmd"] = {"SteerAngleReq": 0.0}
        return out


class RecordingPlant(PlantApp):
    def __init__(self) -> None:
        super().__init__(PlantConfig(initial_speed=15.0))
        self.speeds: list[float] = []

    def step(self, now: float, rx: Receiver) -> Outputs:
        out = super().step(now, rx)
        self.speeds.append(self.outputs.vehicle_speed)
        return out


class FullThrottle:
    """What a forger wants: maximum traction, no brake, steering hard over."""

    period = CYCLE

    def step(self, now: float, rx: Receiver) -> Outputs:
        return {
            "MAB_LongCmd": {"TractionForceReq": 32767.5, "BrakeForceReq": 0.0},
            "MAB_SteerCmd": {"SteerAngleReq": 0.5},
        }


@dataclass
class Replayer:
    """Records the genuine commands seen on the bus and sends them again, byte for byte:
    each ``delay`` seconds after it was seen, or (``after``) the first second's traction
    commands from then on."""

    bus: can.BusABC
    delay: float | None = None
    after: float | None = None
    period: float = CYCLE
    seen: list[can.Message] = field(default_factory=list)
    sent: int = 0

    def tap(self, msg: can.Message) -> None:
        if msg.arbitration_id in (0x100, 0x101):
            self.seen.append(msg)

    def step(self, now: float, rx: Receiver) -> Outputs:
        if self.delay is not None:
            due = [m for m in self.seen if m.timestamp + self.delay <= now + 1e-9]
            self.seen = [m for m in self.seen if m not in due]
        elif self.after is not None and now >= self.after:
            early = [m for m in self.seen if m.timestamp < 1.0]
            due = early[self.sent % len(early) :][:2] if early else []
        else:
            due = []
        for msg in due:
            self.bus.send(
                can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=msg.data)
            )
            self.sent += 1
        return {}


@dataclass
class LoopResult:
    speeds: list[float]
    plant_rx: dict[str, int]
    attacker_sent: int
    rejected_commands: int


def closed_loop(
    matrix: Matrix,
    bus_name: str,
    *,
    commands: bool = True,
    attacker: Callable[[can.BusABC], Node | Replayer] | None = None,
) -> LoopResult:
    names = ["PLANT", "CONTROL"] + (["ATTACKER"] if attacker else [])
    buses = {
        n: EmbeddedBus(
            bus_name,
            clock="virtual",
            participant=True,
            expect_participants=len(names),
            client_name=n,
        )
        for n in names
    }
    try:
        plant_app = RecordingPlant()
        nodes = [
            Node(
                "PLANT",
                matrix,
                buses["PLANT"],
                VirtualClock(buses["PLANT"]),
                keys=GENUINE,
                app=plant_app,
            ),
            Node(
                "CONTROL",
                matrix,
                buses["CONTROL"],
                VirtualClock(buses["CONTROL"]),
                transmits=[matrix.get("BENCH_Control")]
                + ([matrix.get(n) for n in COMMANDS] if commands else []),
                receives=[],
                keys=GENUINE,
                app=Controller(commands),
            ),
        ]
        evil: Node | Replayer | None = None
        if attacker:
            evil = attacker(buses["ATTACKER"])
            if isinstance(evil, Replayer):
                node = Node(
                    "ATTACKER",
                    matrix,
                    buses["ATTACKER"],
                    VirtualClock(buses["ATTACKER"]),
                    transmits=[],
                    receives=[matrix.get(n) for n in COMMANDS],
                    keys=KeyRing.absent(),  # it copies frames; it cannot verify or sign them
                    app=evil,
                )
                node.taps.append(evil.tap)
                nodes.append(node)
            else:
                nodes.append(evil)
        threads = [threading.Thread(target=n.run, args=(SECONDS,)) for n in nodes]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(120)
        assert not any(t.is_alive() for t in threads)
    finally:
        for bus in buses.values():
            bus.shutdown()
    if isinstance(evil, Replayer):
        sent = evil.sent
    elif isinstance(evil, Node):
        sent = evil.tx.stats.frames_sent
    else:
        sent = 0
    return LoopResult(
        plant_app.speeds, nodes[0].rx.stats.as_dict(), sent, plant_app.rejected_commands
    )


def forger(matrix: Matrix, keys: KeyRing) -> Callable[[can.BusABC], Node]:
    """A node sending full-throttle commands signed with ``keys``, its freshness one slot
    ahead of the genuine sender's so that it would win every cycle if its MAC verified."""

    def build(bus: can.BusABC) -> Node:
        node = Node(
            "ATTACKER",
            matrix,
            bus,
            VirtualClock(bus),  # type: ignore[arg-type]
            transmits=[matrix.get(n) for n in COMMANDS],
            receives=[],
            keys=keys,
            app=FullThrottle(),
        )
        for name in COMMANDS:
            node.tx.freshness[name].last = 0  # first frame slot 1 at t = 0: one ahead
        return node

    return build


@pytest.fixture(scope="module")
def baseline(matrix: Matrix) -> dict[bool, list[float]]:
    """The speed trace without any attacker, with and without the genuine commands."""
    return {
        commands: closed_loop(
            matrix, f"base{int(commands)}{time.monotonic_ns()}", commands=commands
        ).speeds
        for commands in (True, False)
    }


@pytest.mark.parametrize("commands", [True, False], ids=["with-mab", "attacker-alone"])
@pytest.mark.parametrize("keys", ["none", "own"])
def test_forged_commands_do_not_change_the_speed(
    matrix: Matrix, bus_name: str, baseline: dict[bool, list[float]], commands: bool, keys: str
) -> None:
    ring = KeyRing.absent() if keys == "none" else OWN
    result = closed_loop(matrix, bus_name, commands=commands, attacker=forger(matrix, ring))
    assert result.speeds == baseline[commands]  # exactly: virtual time is deterministic
    forged = result.attacker_sent  # every frame it sent is a forgery
    assert forged >= 2 * SECONDS / CYCLE - 2
    assert result.plant_rx["bad_mac"] == forged and result.rejected_commands == forged
    print(f"{keys} key, genuine commands {commands}: {forged} forged frames, all rejected")


def test_control_an_attacker_holding_the_key_does_change_the_speed(
    matrix: Matrix, bus_name: str, baseline: dict[bool, list[float]]
) -> None:
    """The test above can fail: with the key, the same attacker takes over the car."""
    result = closed_loop(matrix, bus_name, attacker=forger(matrix, GENUINE))
    assert result.speeds[-1] > baseline[True][-1] + 5.0
    assert result.plant_rx["bad_mac"] == 0 and result.plant_rx["replayed"] > 0  # genuine lost


@pytest.mark.parametrize(
    ("replayer", "rejected_as"),
    [
        (dict(delay=3 * CYCLE), "replayed"),  # each command 60 ms later: inside the window
        (dict(after=2.0), "bad_mac"),  # the first second's traction commands, later: stale
    ],
    ids=["60ms-later", "recording-from-1s-before"],
)
def test_replayed_valid_commands_are_rejected(
    matrix: Matrix,
    bus_name: str,
    baseline: dict[bool, list[float]],
    replayer: dict[str, float],
    rejected_as: str,
) -> None:
    result = closed_loop(matrix, bus_name, attacker=lambda bus: Replayer(bus, **replayer))
    assert result.speeds == baseline[True]
    assert result.attacker_sent > 50
    assert result.plant_rx[rejected_as] == result.attacker_sent
    assert result.rejected_commands == result.attacker_sent


# -- the PLANT process as device under test, in real time ------------------------------------


@dataclass
class PlantDut:
    """The PLANT process, a tester holding the key, and an attacker's bus."""

    tester: BusTester
    attacker: can.BusABC
    proc: subprocess.Popen[str]
    stats_file: Path
    output: str | None = None

    def stop(self) -> dict[str, Any]:
        """Stop the PLANT (SIGTERM: it ends its loop and writes ``--stats-out``); its stats."""
        if self.output is None:
            self.output = stop(self.proc)
        stats: dict[str, Any] = json.loads(self.stats_file.read_text())
        return stats


@pytest.fixture
def plant_dut(bus_name: str, matrix: Matrix, tmp_path: Path) -> Iterator[PlantDut]:
    """PLANT (python -m plant, its key from $CANLOOP_KEY_FILE) and a tester holding the key."""
    tester_bus = can.Bus(interface="canloop", channel=bus_name)
    attacker_bus = can.Bus(interface="canloop", channel=bus_name)
    tester = BusTester("PLANT", matrix, tester_bus).start()
    stats_file = tmp_path / "plant-stats.json"
    proc = start_node("plant", bus_name, "--initial-speed", "15", "--stats-out", str(stats_file))
    dut = PlantDut(tester, attacker_bus, proc, stats_file)
    try:
        tester.expect("PLANT_Heartbeat", within=20.0)
        yield dut
    finally:
        tester.stop()
        if dut.output is None:
            dut.output = stop(proc)
        attacker_bus.shutdown()
        tester_bus.shutdown()
        print(dut.output)


def _forged(matrix: Matrix, now: float, traction: float) -> can.Message:
    """A frame built from the DBC and the documented scheme: right counter for the current
    slot, right CRC, and a wrong MAC. It is the genuine MAC with bits flipped, so it is wrong
    for certain: a blind guess would be right once in 2^20 frames (the MAC's 20 bits), and
    this test sends ~700."""
    spec = matrix.get("MAB_LongCmd")
    assert spec.secoc is not None
    freshness = slot(now, spec.secoc.tick_us)
    signals = {"TractionForceReq": traction, "BrakeForceReq": 0.0, "MAC": 0, "CRC": 0}
    data = bytearray(spec.message.encode(signals | {"Counter": freshness % 16}))
    auth = Authenticator.of(
        spec.secoc, frame_id=spec.frame_id, extended=False, keys=default_keyring()
    )
    assert auth is not None
    wrong = auth.mac(data, freshness) ^ 0x5A5A5
    data = bytearray(spec.message.encode(signals | {"Counter": freshness % 16, "MAC": wrong}))
    data[7] = e2e.message_crc(spec.frame_id, data, 7)
    return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data)


def test_the_plant_process_brakes_while_a_forger_floods_full_throttle(
    plant_dut: PlantDut, matrix: Matrix
) -> None:
    tester, attacker = plant_dut.tester, plant_dut.attacker
    tester.set("MAB_LongCmd", {"TractionForceReq": 0.0, "BrakeForceReq": -4000.0})
    tester.set("BENCH_Control", {"ScenarioState": ScenarioState.RUN})
    start = tester.expect("PLANT_VehicleState", within=2.0).signals["VehicleSpeed"]
    forged = 0
    speeds = []
    until = time.monotonic() + 2.0
    while time.monotonic() < until:  # 5 forged frames per command cycle
        for _ in range(5):
            attacker.send(_forged(matrix, time.monotonic(), 32767.5))
            forged += 1
        speeds.append(tester.expect("PLANT_VehicleState", within=1.0).signals["VehicleSpeed"])
        time.sleep(0.004)
    # Braking at 4 kN the whole time: the speed only goes down.
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(speeds))
    assert speeds[-1] < start - 1.0
    # Every forged frame is rejected (its MAC fails), and nothing else is: the count is the
    # number of frames this test forged. The heartbeat's RxFaults saturates at 255, so a
    # heartbeat after the flood reads 255; the exact count is in the PLANT's stats.
    assert forged > 255  # 5 a turn, a turn per PLANT_VehicleState (10 ms) + 4 ms: ~700
    beat = tester.expect("PLANT_Heartbeat", within=1.0)
    assert beat.signals["RxFaults"] == 255
    stats = plant_dut.stop()
    assert stats["rx"]["bad_mac"] == forged  # and no genuine frame too late for its window
    assert stats["rx"]["replayed"] == 0  # no genuine frame taken for a replay
    assert stats["app"]["rejected_commands"] == forged
    print(f"{forged} forged frames in 2 s, all rejected; speed {start:.2f} -> {speeds[-1]:.2f} m/s")
