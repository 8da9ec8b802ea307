"""``send_periodic`` on the embedded bus: the first frame at once, the rest on a schedule.

python-can's generic :class:`~can.broadcastmanager.ThreadBasedCyclicSendTask` sends every
frame from a thread it starts, and checks the task's duration before each one. On a busy
machine that thread can first run after a short duration has already ended, and then the
task sends nothing at all. python-can's own CI hit this in its ``test_send_periodic_duration``
(PR #1713's thread). Our copy of that test failed the same way once, in a ``make test``
beside a CPU hog: a 10 ms duration, no frame within 1 s.

This task is that class with two changes. Its first frame goes out in :meth:`start`, in the
caller's thread, as a cyclic message starts at once. The rest come from its thread on the
same drift-free schedule, until the duration ends or :meth:`stop`. Its thread waits on an
event, not a sleep, so ``stop`` ends it at once rather than after a period. Everything else
is python-can's class: its checks of the messages, ``modify_data``, ``on_error`` and the
modifier callback.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from can.broadcastmanager import ThreadBasedCyclicSendTask


class FirstFrameAtOnceCyclicTask(ThreadBasedCyclicSendTask):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        # Before python-can's __init__, which starts the task: stop() may come at any time.
        self._wake = threading.Event()
        super().__init__(*args, **kwargs)

    def start(self) -> None:
        if self.thread is not None and self.thread.is_alive():
            if not self.stopped:
                return  # running
            self.thread.join()  # stopped: its wait was woken, it is ending
        self.stopped = False
        self._wake = threading.Event()
        self.end_time = time.perf_counter() + self.duration if self.duration else None
        started_ns = time.perf_counter_ns()
        if not self._send(0):  # in the caller's thread: a failure raises here
            return
        name = f"Cyclic send task for 0x{self.messages[0].arbitration_id:X}"
        self.thread = threading.Thread(target=self._send_the_rest, args=(started_ns,),
                                       name=name, daemon=True)  # fmt: skip
        self.thread.start()

    def stop(self) -> None:
        super().stop()
        self._wake.set()

    def _send_the_rest(self, started_ns: int) -> None:
        index, due_ns = 1 % len(self.messages), started_ns + self.period_ns
        while not self.stopped:
            delay_ns = due_ns - time.perf_counter_ns()
            if delay_ns > 0 and self._wake.wait(delay_ns / 1e9):
                break  # stopped
            if self.end_time is not None and time.perf_counter() >= self.end_time:
                self.stop()
                break
            if not self._send(index):
                break
            index, due_ns = (index + 1) % len(self.messages), due_ns + self.period_ns

    def _send(self, index: int) -> bool:
        """Send message ``index``; False when the task stops for an error (python-can's
        rule: without ``on_error`` the error stops the task and is raised)."""
        try:
            if self.modifier_callback is not None:
                self.modifier_callback(self.messages[index])
            with self.send_lock:
                self.bus.send(self.messages[index])
        except Exception as exc:
            if self.stopped:
                return False  # stopped while sending (its bus shutting down): not an error
            if self.on_error is None:
                self.stop()
                raise
            if not self.on_error(exc):
                self.stop()
                return False
        return True
