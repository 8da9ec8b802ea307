"""The MPC as the MAB's own 100 ms task: take-up in the step when quick, later when slow,
skipped releases, a hung solver's fallback, and the same commands as the sequential node."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from canloop.com.matrix import Matrix
from ecu_firmware.eco_acc.mpc import MpcInput, MpcResult, SolverStatus
from ecu_firmware.mab.app import MabApp
from ecu_firmware.mab.longitudinal import (
    NOT_RUN,
    OVERRUN,
    LongConfig,
    LongState,
    longitudinal_step,
    prepare,
    take_up,
)
from ecu_firmware.mab.mpc_task import MpcTask
from tests.test_mab_longitudinal import CONFIG, INPUTS, result, solver

# Generous: how long a test waits for a worker it has released (never the figure judged).
PATIENCE_S = 10.0


class GatedSolve:
    """A solve that returns only when the test opens the gate, on whichever thread."""

    def __init__(self, res: MpcResult | None = None) -> None:
        self.gate = threading.Event()
        self.started = threading.Event()
        self.threads: list[int] = []
        self.res = res or result()

    def __call__(self, inp: MpcInput) -> MpcResult:
        self.threads.append(threading.get_ident())
        self.started.set()
        assert self.gate.wait(PATIENCE_S), "the test never opened the gate"
        return self.res


def poll_until_ready(task: MpcTask) -> MpcResult:
    deadline = time.monotonic() + PATIENCE_S
    while (got := task.poll()) is None:
        assert time.monotonic() < deadline, "the worker never finished"
        time.sleep(0.001)
    return got


def problem() -> MpcInput:
    _, todo = prepare(LongState(), INPUTS, 1.0, CONFIG)
    assert isinstance(todo, MpcInput)
    return todo


def test_prepare_then_take_up_is_the_sequential_step() -> None:
    """The split halves compose to what longitudinal_step always did, stale inputs too."""
    for inputs in (INPUTS, replace(INPUTS, speed=None)):
        solve = solver(result())
        whole = longitudinal_step(LongState(), inputs, 1.0, solve, CONFIG)
        state, todo = prepare(LongState(), inputs, 1.0, CONFIG)
        halves = (
            (state, todo)
            if not isinstance(todo, MpcInput)
            else take_up(state, solver(result())(todo), 1.0, 1.0, CONFIG)
        )
        assert halves[1] == whole[1]
        assert (halves[0].plan is None) == (whole[0].plan is None)


def test_a_late_result_gives_the_plans_input_for_the_take_up_time() -> None:
    """Taken up 0.25 s after its release, the plan's second interval (dt 0.2 s) applies,
    and the plan keeps its release time (the plan hold counts from the inputs' time)."""
    state, todo = prepare(LongState(), INPUTS, 1.0, CONFIG)
    assert isinstance(todo, MpcInput)
    state, cmd = take_up(state, result(), 1.0, 1.25, CONFIG)
    res = result()
    assert (cmd.traction, cmd.brake) == (res.traction_plan[1], res.brake_plan[1])
    assert not cmd.fallback and state.plan is not None and state.plan.time == 1.0


def test_a_quick_solve_is_taken_up_in_its_release_step_on_the_worker_thread() -> None:
    solve = GatedSolve()
    solve.gate.set()
    task = MpcTask(solve, threaded=True, take_up_wait=PATIENCE_S)
    try:
        got = task.release(problem())
        assert got is solve.res and not task.pending
        assert solve.threads[0] != threading.get_ident()
        assert task.stats()["late_take_ups"] == 0
    finally:
        task.close()


def test_a_slow_solve_returns_the_step_after_the_take_up_wait_and_arrives_later() -> None:
    solve = GatedSolve()
    task = MpcTask(solve, threaded=True, take_up_wait=0.005)
    try:
        started = time.monotonic()
        assert task.release(problem()) is None
        waited = time.monotonic() - started
        print(f"release returned after {waited * 1e3:.1f} ms (take-up wait 5 ms)")
        assert waited < 1.0  # bounded by the wait, not by the solve (which has not ended)
        assert task.pending and task.poll() is None
        with pytest.raises(RuntimeError, match="pending"):
            task.release(problem())
        solve.gate.set()
        assert poll_until_ready(task) is solve.res
        assert not task.pending and task.stats()["late_take_ups"] == 1
    finally:
        task.close()


def test_a_discarded_result_is_never_returned() -> None:
    for finish_first in (False, True):
        solve = GatedSolve()
        task = MpcTask(solve, threaded=True, take_up_wait=0.0)
        try:
            assert task.release(problem()) is None
            if finish_first:
                solve.gate.set()
                assert task.wait(PATIENCE_S)  # finished, then waited on: dropped
            else:
                task.discard()
                solve.gate.set()
                assert task.wait(PATIENCE_S)
            assert task.poll() is None and not task.pending
        finally:
            task.close()


def test_an_error_in_the_solve_reaches_the_20_ms_task() -> None:
    def broken(inp: MpcInput) -> MpcResult:
        raise ValueError("solver broke")

    task = MpcTask(broken, threaded=True, take_up_wait=PATIENCE_S)
    try:
        with pytest.raises(ValueError, match="solver broke"):
            task.release(problem())
        assert not task.pending
    finally:
        task.close()


class FakeMpc:
    def __init__(self, solve: GatedSolve) -> None:
        self.solve = solve

    def reset(self) -> None:
        pass


@pytest.fixture(scope="module")
def matrix() -> Matrix:
    return Matrix.load()


def threaded_app(matrix: Matrix, solve: GatedSolve) -> MabApp:
    app = MabApp(matrix, LongConfig(), threaded_mpc=True)
    app.mpc = FakeMpc(solve)  # type: ignore[assignment]
    app.mpc_task.take_up_wait = 0.001
    return app


def test_the_20_ms_task_holds_its_command_while_a_slow_solve_runs_then_takes_it_up(
    matrix: Matrix,
) -> None:
    solve = GatedSolve()
    app = threaded_app(matrix, solve)
    try:
        initial = app.command
        app._release(INPUTS, 1.0)
        assert app.mpc_task.pending and app.command == initial  # held, nothing waits
        app._release(INPUTS, 1.1)  # the next release finds it running: skipped
        assert app.mpc_task.stats()["releases_skipped"] == 1
        solve.gate.set()
        assert solve.started.wait(PATIENCE_S)
        deadline = time.monotonic() + PATIENCE_S
        while app.command == initial:
            assert time.monotonic() < deadline
            app._follow_the_running_solve(1.12)
        assert (app.command.status, app.command.fallback) == (SolverStatus.OK, False)
        assert app.long_state.plan is not None and app.long_state.plan.time == 1.0
    finally:
        app.mpc_task.close()


def test_a_solve_that_never_ends_falls_back_after_the_plan_hold(matrix: Matrix) -> None:
    solve = GatedSolve()
    app = threaded_app(matrix, solve)
    try:
        app.command = replace(app.command, fallback=False)  # as if a plan were running
        app._release(INPUTS, 1.0)
        app._follow_the_running_solve(1.0 + CONFIG.plan_hold - 0.02)
        assert not app.command.fallback  # still waiting
        app._follow_the_running_solve(1.0 + CONFIG.plan_hold)
        cmd = app.command
        assert cmd.fallback and cmd.status == OVERRUN
        assert (cmd.traction, cmd.brake) == (0.0, -CONFIG.fallback_decel * CONFIG.mass)
        assert app.hung_fallbacks == 1
    finally:
        solve.gate.set()
        app.mpc_task.close()


def test_stale_inputs_fall_back_at_once_and_drop_the_running_solve(matrix: Matrix) -> None:
    solve = GatedSolve()
    app = threaded_app(matrix, solve)
    try:
        app._release(INPUTS, 1.0)
        app._release(replace(INPUTS, speed=None), 1.1)
        assert app.command.fallback and app.command.status == NOT_RUN
        solve.gate.set()
        assert app.mpc_task.wait(PATIENCE_S)
        app._follow_the_running_solve(1.12)
        assert app.command.status == NOT_RUN  # the older inputs' plan is not applied
        assert app.mpc_task.stats()["discarded"] == 1
    finally:
        app.mpc_task.close()


def test_virtual_time_solves_inside_the_step_on_the_nodes_thread(matrix: Matrix) -> None:
    solve = GatedSolve()
    solve.gate.set()
    app = MabApp(matrix, LongConfig())
    app.mpc = FakeMpc(solve)  # type: ignore[assignment]
    app._release(INPUTS, 1.0)
    assert solve.threads == [threading.get_ident()]
    assert app.command.status == SolverStatus.OK and not app.mpc_task.pending
    assert np.isfinite(app.command.traction)


RATE_MONOTONIC_PROBE = """
import os, threading
from tests.test_mab_longitudinal import result
from tests.test_mab_mpc_task import problem
from ecu_firmware.mab.mpc_task import MpcTask
seen = []
def solve(inp):
    seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
    return result()
task = MpcTask(solve, threaded=True, take_up_wait=10.0)  # made before the node's policy
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
assert task.release(problem()) is not None
print(seen[0][0] == os.SCHED_FIFO, seen[0][1])
"""


def test_the_mpc_task_runs_one_fifo_priority_below_the_20_ms_task() -> None:
    try:
        if os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_RTPRIO)[0] < 10:
            pytest.skip("no permission for SCHED_FIFO here")
    except (OSError, AttributeError):
        pytest.skip("no sched_setscheduler here")
    out = subprocess.run(
        [sys.executable, "-c", RATE_MONOTONIC_PROBE], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "9"]
