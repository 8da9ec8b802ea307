"""``send_periodic`` on the embedded bus (canloop/embedded/cyclic.py): the first frame goes
out before the call returns, so a short duration always sends; the rest follow on their
schedule, end with the duration, and ``stop`` ends the thread at once."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import can
import pytest

from canloop.embedded.cyclic import FirstFrameAtOnceCyclicTask


class RecordingBus(can.BusABC):
    """A bus that keeps what is sent and when (perf_counter), and can be made to fail."""

    def __init__(self) -> None:
        super().__init__(channel="recording")
        self.sent: list[tuple[float, can.Message]] = []
        self.fail_with: Exception | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_with is not None:
            raise self.fail_with
        self.sent.append((time.perf_counter(), msg))

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


@pytest.fixture
def bus() -> Iterator[RecordingBus]:
    recording = RecordingBus()
    yield recording
    recording.shutdown()


def _task(
    bus: RecordingBus, period: float, duration: float | None, **kwargs: object
) -> FirstFrameAtOnceCyclicTask:
    return FirstFrameAtOnceCyclicTask(bus, threading.Lock(), can.Message(arbitration_id=0x123),
                                      period, duration, **kwargs)  # type: ignore[arg-type]  # fmt: skip


def _join(task: FirstFrameAtOnceCyclicTask) -> None:
    assert task.thread is not None
    task.thread.join(timeout=10.0)
    assert not task.thread.is_alive()


def test_the_first_frame_is_sent_before_the_call_returns(bus: RecordingBus) -> None:
    before = time.perf_counter()
    task = _task(bus, period=10.0, duration=None)
    assert len(bus.sent) == 1 and bus.sent[0][0] >= before  # sent, not scheduled
    task.stop()
    _join(task)


def test_a_duration_shorter_than_the_thread_s_start_still_sends_once(bus: RecordingBus) -> None:
    """python-can's own task sent nothing when its thread first ran after the duration."""
    task = _task(bus, period=0.003, duration=1e-9)
    _join(task)
    assert len(bus.sent) == 1


def test_frames_follow_the_period_and_end_with_the_duration(bus: RecordingBus) -> None:
    period, duration = 0.02, 0.2
    task = _task(bus, period=period, duration=duration)
    _join(task)
    stamps = [t for t, _ in bus.sent]
    print(f"{len(stamps)} frames in {stamps[-1] - stamps[0]:.4f} s")
    # never more than the schedule holds, never one after the duration (a loaded machine may
    # send fewer, late ones; the count's lower bound is the first frame)
    assert 1 <= len(stamps) <= round(duration / period) + 1
    assert stamps[-1] - stamps[0] < duration + 0.05


def test_stop_ends_the_thread_at_once_not_after_a_period(bus: RecordingBus) -> None:
    task = _task(bus, period=30.0, duration=None)
    started = time.monotonic()
    task.stop()
    _join(task)
    assert time.monotonic() - started < 10.0  # the period is 30 s
    assert len(bus.sent) == 1


def test_a_stopped_task_starts_again_with_its_first_frame_at_once(bus: RecordingBus) -> None:
    task = _task(bus, period=30.0, duration=None)
    task.stop()
    task.start()
    assert len(bus.sent) == 2
    assert task.thread is not None and task.thread.is_alive()
    task.stop()
    _join(task)


def test_the_modifier_sees_every_frame_and_modify_data_takes_effect(bus: RecordingBus) -> None:
    seen: list[int] = []
    task = _task(bus, period=30.0, duration=None,
                 modifier_callback=lambda m: seen.append(m.arbitration_id))  # fmt: skip
    task.modify_data(can.Message(arbitration_id=0x123, data=b"\x07"))
    task.stop()
    task.start()  # its first frame again, now with the new data
    task.stop()
    _join(task)
    assert seen == [0x123, 0x123] and bytes(bus.sent[-1][1].data) == b"\x07"


def test_a_failing_first_send_raises_in_the_caller(bus: RecordingBus) -> None:
    bus.fail_with = can.CanOperationError("no bus")
    with pytest.raises(can.CanOperationError, match="no bus"):
        _task(bus, period=0.01, duration=None)


def test_on_error_decides_whether_the_task_goes_on(bus: RecordingBus) -> None:
    errors: list[Exception] = []
    bus.fail_with = can.CanOperationError("busy")
    task = _task(
        bus, period=0.001, duration=None, on_error=lambda e: errors.append(e) or len(errors) < 3
    )
    _join(task)
    assert len(errors) == 3 and task.stopped


def test_the_embedded_bus_uses_it_and_a_short_duration_reaches_the_other_end(bus_name: str) -> None:
    with can.Bus(interface="canloop", channel=bus_name) as sender, \
         can.Bus(interface="canloop", channel=bus_name) as receiver:  # fmt: skip
        task = sender.send_periodic(can.Message(arbitration_id=0x42), 0.003, 0.01)
        assert isinstance(task, FirstFrameAtOnceCyclicTask)
        assert receiver.recv(5.0) is not None
