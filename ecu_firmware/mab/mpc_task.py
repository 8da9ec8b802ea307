"""The MPC as the MAB's own 100 ms task, beside the node's 20 ms task.

A MicroAutoBox runs a multi-rate model as one task per rate, the faster one at the higher
priority (rate monotonic): a slow MPC solve delays the MPC's own output, never the 20 ms
task's lane keeping and command frames. Solved inside the 20 ms step, one solve over 20 ms
of wall time was a deadline miss of the whole node, and a solver stuck for a second (a
loaded one-CPU guest) silenced every MAB message for that second.

Here the 20 ms task is the node's loop and the 100 ms task is one worker thread:

- **Release.** Every ``mpc_period`` the 20 ms step poses the problem (the pure
  :func:`~ecu_firmware.mab.longitudinal.prepare`) and hands it to the task.
- **Take-up.** The step waits for the result up to ``take_up_wait`` (half its period): a
  solve that quick is applied in the same step, as a sequential node did, so on a machine
  that keeps up nothing changes on the bus. A slower result is taken up by the first 20 ms
  step after it is ready (Simulink's slow-to-fast rate transition does the same), and
  meanwhile the 20 ms task keeps sending the command it holds.
- **Overrun.** A release while the previous solve still runs is skipped and counted (the
  task missed its period, and the next problem is posed from fresh inputs). The CPU-time
  budget of each solve is judged where it always was, in
  :func:`~ecu_firmware.mab.longitudinal.take_up`; a solve that has not finished after
  ``plan_hold`` is a hung solver, and the MAB falls back (see ``MabApp``).
- **Priority.** Where the node runs ``SCHED_FIFO`` (:mod:`canloop.realtime`) the worker
  takes one step below it at its first solve; and the interpreter hands its lock over every
  millisecond instead of every 5, so the 20 ms task's Python waits little for the
  solver's. The native solve itself (ctypes) runs without the interpreter lock.

In virtual time computing takes no bus time: there is no thread, the solve runs inside the
release and its result is taken up in the same step, so the trace is byte for byte what
the sequential node gave.

Why a thread of our own and not ``concurrent.futures``: the worker must set its own
scheduling priority before its first solve, and there is only ever one solve in flight.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from collections.abc import Callable

from ecu_firmware.eco_acc.mpc import MpcInput, MpcResult

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 0.001  # how often the interpreter lock changes hands (CPython: 5 ms)

Solve = Callable[[MpcInput], MpcResult]


class MpcTask:
    """One solve at a time, on a worker thread (``threaded``) or in the caller."""

    def __init__(self, solve: Solve, *, threaded: bool, take_up_wait: float) -> None:
        self._solve = solve
        self.threaded = threaded
        self.take_up_wait = take_up_wait
        self.releases = 0
        self.releases_skipped = 0  # released while the previous solve still ran
        self.late_take_ups = 0  # results taken up by a later 20 ms step than their release's
        self.discarded = 0  # results dropped because the MAB fell back meanwhile
        self._lock = threading.Lock()
        self._work = threading.Condition(self._lock)
        self._done = threading.Condition(self._lock)
        self._problem: MpcInput | None = None
        self._result: MpcResult | None = None
        self._running = False  # a problem has been handed over and its result not taken
        self._discard = False
        self._error: BaseException | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        if threaded:
            # Made now, not at the first release: under the node's mlockall a new thread's
            # stack is faulted in at once, 6-22 ms of the 20 ms task's CPU (measured).
            sys.setswitchinterval(SWITCH_INTERVAL_S)
            node_thread = threading.get_native_id()
            self._thread = threading.Thread(
                target=self._serve, args=(node_thread,), name="mpc-100ms", daemon=True
            )
            self._thread.start()

    @property
    def pending(self) -> bool:
        """A solve has been released and its result not yet taken up."""
        with self._lock:
            return self._running

    def release(self, problem: MpcInput) -> MpcResult | None:
        """Start a solve; its result if ready within ``take_up_wait``, else None (then
        :meth:`poll` gives it later). Raises if a solve is still pending."""
        self.releases += 1
        if not self.threaded:
            return self._solve(problem)
        with self._lock:
            if self._running:
                raise RuntimeError("MpcTask.release while a solve is pending")
            self._problem, self._result, self._running, self._discard = problem, None, True, False
            self._work.notify()
            self._done.wait_for(self._finished, timeout=self.take_up_wait)
        result = self.poll()
        if result is None:
            self.late_take_ups += 1
        return result

    def skip(self) -> None:
        """A release that found the previous solve still running."""
        self.releases_skipped += 1

    def poll(self) -> MpcResult | None:
        """The finished solve's result, once (None while it runs, or if discarded)."""
        with self._lock:
            if self._error is not None:
                error, self._error = self._error, None
                self._running = False
                raise error
            if self._result is None:
                return None
            result, self._result, self._running = self._result, None, False
        return result

    def discard(self) -> None:
        """The running solve's result will not be applied (the MAB fell back meanwhile)."""
        with self._lock:
            if self._result is not None:  # finished, not yet taken up: dropped now
                self._result, self._running = None, False
                self.discarded += 1
            elif self._running:
                self._discard = True

    def wait(self, timeout: float | None = None) -> bool:
        """Block until no solve runs (its result discarded); False on timeout. For a reset
        and at the end of a run: the solver must not be touched while it solves."""
        with self._lock:
            if self._running and self._result is None:
                self._discard = True
            finished = self._done.wait_for(self._finished, timeout=timeout)
            if finished:
                self._result, self._error, self._running = None, None, False
            return finished

    def _finished(self) -> bool:  # called with the lock held
        return not self._running or self._result is not None or self._error is not None

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._work.notify()

    def stats(self) -> dict[str, object]:
        return {
            "threaded": self.threaded,
            "releases": self.releases,
            "releases_skipped": self.releases_skipped,
            "late_take_ups": self.late_take_ups,
            "discarded": self.discarded,
        }

    # -- the worker -------------------------------------------------------------------
    def _serve(self, node_thread: int) -> None:
        first = True
        while True:
            with self._lock:
                self._work.wait_for(lambda: self._problem is not None or self._closed)
                if self._closed:
                    return
                problem, self._problem = self._problem, None
            assert problem is not None
            if first:  # by now the node has the scheduling it will keep (canloop.runner)
                _one_priority_below(node_thread)
                first = False
            try:
                result: MpcResult | None = self._solve(problem)
                error: BaseException | None = None
            except Exception as exc:  # the 20 ms task raises it at its next poll
                result, error = None, exc
            with self._lock:
                if self._discard:
                    self.discarded += 1
                    self._running, self._discard = False, False
                elif error is not None:
                    self._error = error
                else:
                    self._result = result
                self._done.notify_all()


def _one_priority_below(node_thread: int) -> None:
    """Rate monotonic: the 100 ms task one step below the 20 ms task, where that runs
    SCHED_FIFO. Linux schedules threads: ``sched_*`` take a thread ID, 0 the caller."""
    try:
        if os.sched_getscheduler(node_thread) != os.SCHED_FIFO:
            return
        priority = os.sched_getparam(node_thread).sched_priority
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, priority - 1)))
    except (OSError, AttributeError) as exc:  # not Linux, or not allowed: stay as created
        log.info("MPC task keeps the node's scheduling: %s", exc)
