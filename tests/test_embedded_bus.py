"""The embedded software bus behaves like vcan, across processes, and looks after itself."""

from __future__ import annotations

import importlib.metadata
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from canloop.embedded import paths
from canloop.embedded.interface import EmbeddedBus


def _bus(name: str, **kwargs: object) -> can.BusABC:
    return can.Bus(interface="canloop", channel=name, **kwargs)


def _wait_gone(path: Path, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not path.exists():
            return True
        time.sleep(0.02)
    return False


def _hub_pid(bus: can.BusABC) -> int:
    assert isinstance(bus, EmbeddedBus)
    return bus.hub_pid


def test_entry_point_makes_it_a_python_can_interface(bus_name: str) -> None:
    (entry,) = importlib.metadata.entry_points(group="can.interface", name="canloop")
    assert entry.value == "canloop.embedded.interface:EmbeddedBus"
    assert entry.load() is EmbeddedBus
    sent = can.Message(
        arbitration_id=0x1ABCDE,
        data=bytes(range(12)),
        is_fd=True,
        bitrate_switch=True,
        error_state_indicator=True,
    )
    with _bus(bus_name) as a, _bus(bus_name) as b:
        assert isinstance(a, EmbeddedBus) and isinstance(b, EmbeddedBus)
        assert a.protocol is can.CanProtocol.CAN_FD
        # python-can's own discovery finds it through the same entry point.
        found = can.detect_available_configs(interfaces=["canloop"])
        assert {"interface": "canloop", "channel": bus_name} in found
        a.send(sent)
        got = b.recv(2.0)
    assert got is not None
    assert got.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
    assert got.is_rx and got.channel == bus_name


def test_broadcast_to_every_other_bus_but_not_back(bus_name: str) -> None:
    with _bus(bus_name) as a, _bus(bus_name) as b, _bus(bus_name) as c:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False))
        for receiver in (b, c):
            msg = receiver.recv(2.0)
            assert msg is not None and msg.arbitration_id == 0x123
            assert bytes(msg.data) == b"\x01\x02\x03" and msg.is_rx
            assert msg.channel == bus_name
        assert a.recv(0.2) is None  # no self-reception by default


def test_receive_own_messages(bus_name: str) -> None:
    with _bus(bus_name, receive_own_messages=True) as a, _bus(bus_name) as b:
        a.send(can.Message(arbitration_id=0x10, data=b"x", is_extended_id=False))
        own = a.recv(2.0)
        other = b.recv(2.0)
        assert own is not None and other is not None
        assert not own.is_rx and other.is_rx
        assert own.timestamp == other.timestamp  # one frame, one bus time


def test_fd_extended_remote_and_error_frames_round_trip(bus_name: str) -> None:
    frames = [
        can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=bytes(range(8))),
        can.Message(
            arbitration_id=0x7FF,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            error_state_indicator=True,
            data=bytes(range(64)),
        ),
        can.Message(arbitration_id=0x55, is_extended_id=False, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0, is_error_frame=True, data=b"\x04" * 8),
        can.Message(arbitration_id=0x1, is_extended_id=False, data=b""),
    ]
    with _bus(bus_name) as a, _bus(bus_name) as b:
        for frame in frames:
            a.send(frame)
        for frame in frames:
            got = b.recv(2.0)
            assert got is not None
            assert got.equals(
                frame, timestamp_delta=None, check_channel=False, check_direction=False
            )


def test_python_can_filters_apply(bus_name: str) -> None:
    with (
        _bus(bus_name) as a,
        _bus(bus_name, can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}]) as b,
    ):
        for arbitration_id in (0x200, 0x105, 0x300, 0x10F):
            a.send(can.Message(arbitration_id=arbitration_id, is_extended_id=False))
        got = [b.recv(1.0), b.recv(1.0), b.recv(0.2)]
        assert [m.arbitration_id for m in got if m] == [0x105, 0x10F]


def test_timestamps_from_one_clock_monotonic_and_shared(bus_name: str) -> None:
    with _bus(bus_name) as a, _bus(bus_name) as b, _bus(bus_name) as c:
        before = time.time()
        for i in range(500):
            a.send(can.Message(arbitration_id=i & 0x7FF, is_extended_id=False))
        after = time.time()
        stamps_b = [b.recv(2.0).timestamp for _ in range(500)]  # type: ignore[union-attr]
        stamps_c = [c.recv(2.0).timestamp for _ in range(500)]  # type: ignore[union-attr]
        assert stamps_b == stamps_c
        assert stamps_b == sorted(stamps_b)
        assert before - 0.01 <= stamps_b[0] and stamps_b[-1] <= after + 1.0


def test_order_is_preserved_across_processes_with_no_loss(bus_name: str) -> None:
    n = 20_000
    sender = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import can, sys\n"
                f"bus = can.Bus(interface='canloop', channel='{bus_name}')\n"
                "sys.stdin.readline()\n"
                f"for i in range({n}):\n"
                "    bus.send(can.Message(arbitration_id=0x321, is_extended_id=False,"
                " data=i.to_bytes(4, 'little')))\n"
                "bus.shutdown()\n"
            ),
        ],
        stdin=subprocess.PIPE,
        env=os.environ.copy(),
    )
    with _bus(bus_name) as rx:
        assert sender.stdin is not None
        sender.stdin.write(b"go\n")
        sender.stdin.flush()
        got = []
        while len(got) < n:
            msg = rx.recv(10.0)
            assert msg is not None, f"only {len(got)} of {n} frames arrived"
            got.append(int.from_bytes(msg.data, "little"))
    assert sender.wait(30) == 0
    assert got == list(range(n))


def test_hub_starts_on_demand_and_exits_after_last_bus(bus_name: str) -> None:
    sock = paths.socket_path(bus_name)
    assert not sock.exists()
    with _bus(bus_name) as a:
        pid = _hub_pid(a)
        assert sock.exists()
        with _bus(bus_name) as b:
            assert _hub_pid(b) == pid  # second bus joins the same hub
    assert _wait_gone(sock), "hub did not exit after the last bus closed"
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.02)
    else:
        pytest.fail(f"hub process {pid} still alive")


@pytest.mark.parametrize("bitrate", [0, 500_000], ids=["untimed", "timed"])
def test_a_node_s_last_frame_before_it_closes_is_delivered(bus_name: str, bitrate: int) -> None:
    """A node sends its last frame (its STOPPING heartbeat) and closes at once. If another
    node's frame reaches the hub first, the hub forwards it to the closed socket and gets
    EPIPE. That must not lose what the closed node sent: CI once lost a heartbeat this way.
    The hub is stopped so that both frames are waiting when it wakes, the other one first."""
    with _bus(bus_name, bitrate=bitrate) as rx, _bus(bus_name, bitrate=bitrate) as other:
        hub = _hub_pid(rx)
        for round_ in range(5):
            leaving = _bus(bus_name, bitrate=bitrate)
            other.send(can.Message(arbitration_id=0x300, is_extended_id=False))
            assert rx.recv(5.0) is not None  # all three are connected and forwarding
            os.kill(hub, signal.SIGSTOP)
            try:
                other.send(can.Message(arbitration_id=0x300, is_extended_id=False))
                last = can.Message(arbitration_id=0x400, data=[round_], is_extended_id=False)
                leaving.send(last)
                leaving.shutdown()
            finally:
                os.kill(hub, signal.SIGCONT)
            got = [rx.recv(5.0), rx.recv(5.0)]
            assert sorted((m.arbitration_id, bytes(m.data)) for m in got if m) == [
                (0x300, b""),
                (0x400, bytes([round_])),
            ], f"round {round_}"
        other.send(can.Message(arbitration_id=0x301, is_extended_id=False))
        msg = rx.recv(5.0)  # the hub goes on serving the ones still there
        assert msg is not None and msg.arbitration_id == 0x301


def test_stale_socket_from_killed_hub_does_not_break_the_next_run(bus_name: str) -> None:
    with _bus(bus_name) as a:
        pid = _hub_pid(a)
        os.kill(pid, signal.SIGKILL)  # the socket file stays behind
        with pytest.raises(can.CanOperationError):
            for _ in range(1000):  # the loss is noticed, not hidden
                a.send(can.Message(arbitration_id=1, is_extended_id=False))
                a.recv(0.01)
    assert paths.socket_path(bus_name).exists()
    with _bus(bus_name) as b, _bus(bus_name) as c:
        assert _hub_pid(b) != pid
        b.send(can.Message(arbitration_id=2, is_extended_id=False))
        assert c.recv(2.0) is not None


def test_owner_only_permissions(bus_name: str) -> None:
    with _bus(bus_name):
        directory = paths.runtime_dir()
        assert stat.S_IMODE(directory.stat().st_mode) == 0o700
        assert stat.S_IMODE(paths.socket_path(bus_name).stat().st_mode) == 0o600


def test_explicit_hub_refuses_a_second_instance(bus_name: str) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "canloop.embedded.hub", bus_name], stderr=subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + 15
        while not paths.socket_path(bus_name).exists():
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.02)
        second = subprocess.run(
            [sys.executable, "-m", "canloop.embedded.hub", bus_name],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert second.returncode == 1
        assert "already running" in second.stderr
        with _bus(bus_name, start_hub=False) as a, _bus(bus_name, start_hub=False) as b:
            a.send(can.Message(arbitration_id=3, is_extended_id=False))
            assert b.recv(2.0) is not None
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    assert not paths.socket_path(bus_name).exists()


def test_no_hub_and_no_autostart_is_a_clear_error(bus_name: str) -> None:
    with pytest.raises(can.CanInitializationError, match=f"canloop hub {bus_name}"):
        _bus(bus_name, start_hub=False)


@pytest.mark.parametrize("bad", ["", "a/b", "../x", "x" * 65, "with space"])
def test_bad_bus_names_are_refused(bad: str) -> None:
    with pytest.raises(paths.BusNameError, match="invalid"):
        _bus(bad)


def test_a_stranger_on_the_socket_is_dropped_by_the_hub(bus_name: str) -> None:
    with _bus(bus_name) as a, _bus(bus_name) as b:
        stranger = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        stranger.connect(str(paths.socket_path(bus_name)))
        stranger.sendall(b"GET / HTTP/1.1\r\n" * 10)
        stranger.settimeout(5)
        assert stranger.recv(100) == b""  # hub hung up on it
        stranger.close()
        a.send(can.Message(arbitration_id=9, is_extended_id=False))
        assert b.recv(2.0) is not None  # the bus carried on


def test_slow_receiver_frames_are_dropped_for_it_alone(bus_name: str) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "canloop.embedded.hub", bus_name, "--max-queue-mib", "0.05"],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 15
        while not paths.socket_path(bus_name).exists():
            assert time.monotonic() < deadline
            time.sleep(0.02)
        with (
            _bus(bus_name, start_hub=False) as tx,
            _bus(bus_name, start_hub=False) as stalled,
            _bus(bus_name, start_hub=False) as live,
        ):
            n = 40_000  # 3.2 MB: more than socket buffers plus the 50 kB hub queue
            received = 0
            for i in range(n):
                tx.send(
                    can.Message(
                        arbitration_id=1, is_extended_id=False, data=i.to_bytes(4, "little")
                    )
                )
                while (live.recv(0) if i % 50 else live.recv(0.001)) is not None:
                    received += 1
            while received < n and live.recv(2.0) is not None:
                received += 1
            assert received == n  # the live receiver lost nothing
            # the stalled one got what fitted in its queue and socket buffer, then drops
            stalled_got = 0
            while stalled.recv(0.2) is not None:
                stalled_got += 1
            assert 0 < stalled_got < n
    finally:
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=10)
    assert "dropped" in err


def _std(arbitration_id: int) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=b"\x01")


def _round_trip(filtered: can.BusABC, other: can.BusABC) -> None:
    """Once ``other`` sees a frame ``filtered`` sent after its filter, the hub has the filter
    (it handles one client's records in order)."""
    filtered.send(_std(0x7FF))
    msg = other.recv(2.0)
    assert msg is not None and msg.arbitration_id == 0x7FF


EXACT = [
    {"can_id": 0x123, "can_mask": 0x7FF, "extended": False},
    {"can_id": 0x123, "can_mask": 0x1FFFFFFF, "extended": True},
]


def test_exact_identifier_filters_run_in_the_hub(bus_name: str) -> None:
    """An ECU's acceptance filter: frames it does not want are never sent to it; the same
    number as an 11- and a 29-bit identifier are told apart; error frames always pass."""
    with _bus(bus_name) as tx, _bus(bus_name, can_filters=EXACT) as rx:
        assert isinstance(rx, EmbeddedBus)
        _round_trip(rx, tx)
        before = rx.records_read
        for k in range(2000):
            tx.send(_std(0x200 + k % 16))
        tx.send(_std(0x123))
        tx.send(can.Message(arbitration_id=0x123, is_extended_id=True, data=b"\x02"))
        tx.send(can.Message(arbitration_id=0x124, is_extended_id=True, data=b"\x03"))
        tx.send(can.Message(is_error_frame=True))
        got = [rx.recv(2.0) for _ in range(3)]
        assert rx.recv(0.3) is None
        assert all(got)
        assert [(m.arbitration_id, m.is_extended_id) for m in got[:2] if m] == [
            (0x123, False),
            (0x123, True),
        ]
        assert got[2] is not None and got[2].is_error_frame
        assert rx.records_read - before == 3  # the hub sent nothing else
        rx.set_filters(None)  # open again
        _round_trip(rx, tx)
        tx.send(_std(0x555))
        msg = rx.recv(2.0)
        assert msg is not None and msg.arbitration_id == 0x555


def test_filters_with_masks_still_apply_in_python_can(bus_name: str) -> None:
    from canloop.embedded.interface import exact_keys

    masked = [{"can_id": 0x100, "can_mask": 0x700, "extended": False}]
    no_width = [{"can_id": 0x100, "can_mask": 0x7FF}]
    assert exact_keys(masked) is None and exact_keys(no_width) is None and exact_keys(None) is None
    assert exact_keys(EXACT) == {0x123, 0x123 | 1 << 31}
    with _bus(bus_name) as tx, _bus(bus_name, can_filters=[*EXACT, *masked]) as rx:
        for arbitration_id in (0x1AB, 0x200, 0x123):
            tx.send(_std(arbitration_id))
        got = [rx.recv(1.0), rx.recv(1.0), rx.recv(0.2)]
        assert [m.arbitration_id for m in got if m] == [0x1AB, 0x123]


def test_a_hub_with_clients_stops_on_sigterm(bus_name: str) -> None:
    """SIGTERM only sets the hub's stop flag: its wait must be bounded to see it, even while
    buses are connected and its idle exit is far away."""
    hub = subprocess.Popen(
        [sys.executable, "-m", "canloop.embedded.hub", bus_name, "--idle-exit", "60"],
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 20
        while not paths.socket_path(bus_name).exists():
            assert hub.poll() is None and time.monotonic() < deadline, "hub did not start"
            time.sleep(0.05)
        bus = EmbeddedBus(bus_name, start_hub=False)
        try:
            hub.send_signal(signal.SIGTERM)
            assert hub.wait(5) == 0
        finally:
            bus.shutdown()
    finally:
        if hub.poll() is None:
            hub.kill()
            hub.wait()
