"""Node faults: kill, hang (SIGSTOP), restart — noticed by the supervisor, in the summary.

In real time the heartbeat is lost 3 cycles (0.3 s) after the node stops, seen on the
bench's next 0.1 s tick. In virtual time a killed node leaves the lockstep and the others go
on; a hung one freezes the clock of everyone, and the bench says which node after
``VIRTUAL_STALL_TIMEOUT``; a restarted one joins mid-run at the same virtual time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import bench.harness.run
from bench.faults import checks as fault_checks
from bench.scenarios.processes import DEMO_PROCESSES
from bench.trace import checks
from canloop.com.matrix import Matrix
from tests import timing
from tests.fault_runs import run_following

HEARTBEAT_TIMEOUT = 0.3  # 3 cycles of a 100 ms heartbeat
BENCH_TICK = 0.1  # the supervisor looks at heartbeats (and injects faults) every tick
HEARTBEAT_DETECTION = HEARTBEAT_TIMEOUT + BENCH_TICK + 0.05  # virtual time: no OS in it


def node_fault(run_nodes: dict[str, Any], node: str) -> dict[str, Any]:
    faults: list[dict[str, Any]] = run_nodes[node]["node_faults"]
    assert len(faults) == 1, faults
    return faults[0]


@pytest.mark.realtime
def test_real_time_kill_hang_and_restart_are_noticed_and_recorded(
    tmp_path: Path, matrix: Matrix
) -> None:
    plan = {
        "faults": [
            {"kind": "hang", "node": "EPC", "start": 1.0, "end": 2.5},
            {"kind": "kill", "node": "ENV", "start": 1.5},
            {"kind": "restart", "node": "PLANT", "start": 2.0, "end": 3.0},
        ]
    }
    run = run_following(
        # 9 s: the PLANT restarted at 3 s is a new process (1.4-1.5 s to start on an idle
        # machine here, three times that at load average 6) and must be back before RUN ends.
        plan,
        tmp_path,
        matrix,
        run_time=9.0,
        processes=DEMO_PROCESSES,
        clock="real",
    )
    assert run.result.ok, run.result.aborted  # expected exits do not abort the run
    summary = json.loads((run.result.run_dir / "summary.json").read_text())
    nodes = summary["nodes"]
    # Counted from when the tick actually sent the signal (a busy machine may run that tick
    # late): the last heartbeat went out at most one cycle before, so the loss shows 0.2 s
    # to timeout + one tick after it, plus the OS's slack measured on this machine.
    upper = HEARTBEAT_TIMEOUT + BENCH_TICK + timing.os_slack()
    for name, fault in (("EPC", 1.0), ("ENV", 1.5), ("PLANT", 2.0)):
        record = node_fault(nodes, name)
        assert record["injected_at"] == fault
        assert record["applied_at"] is not None and record["applied_at"] >= fault
        assert record["detected_at"] is not None, (name, nodes[name]["events"])
        detection = record["detected_at"] - record["applied_at"]
        print(
            f"{name}: applied {record['applied_at'] - fault:+.3f} s late, detected after "
            f"{detection:.3f} s (bound {upper:.3f} s; {timing.describe()})"
        )
        assert HEARTBEAT_TIMEOUT - 0.1 <= detection <= upper, (name, record)
    epc, plant = node_fault(nodes, "EPC"), node_fault(nodes, "PLANT")
    assert epc["resumed_at"] == 2.5 and epc["recovered_at"] is not None
    assert plant["resumed_at"] >= 3.0 and plant["recovered_at"] > plant["resumed_at"]
    assert nodes["ENV"]["exit_code"] == -9 and nodes["ENV"]["expected_exit"]
    assert nodes["EPC"]["exit_code"] == 0  # resumed, then stopped normally
    assert len(nodes["PLANT"]["restarts"]) == 1 and nodes["PLANT"]["exit_code"] == 0


@pytest.mark.slow
def test_virtual_time_restart_joins_mid_run_and_the_mab_recovers(
    tmp_path: Path, matrix: Matrix
) -> None:
    plan = {"faults": [{"kind": "restart", "node": "EPC", "start": 5.0, "end": 7.0}]}
    run = run_following(plan, tmp_path, matrix, run_time=14.0)
    assert run.result.ok, run.result.aborted
    record = node_fault(run.result.nodes, "EPC")
    assert record["detection_s"] <= HEARTBEAT_DETECTION
    assert record["resumed_at"] == pytest.approx(7.0, abs=0.11)
    # The bench held virtual time while the new process started: its first frame comes
    # within a few cycles of the restart, not seconds of virtual time later.
    back = fault_checks.first_time(
        run.trace, "EPC_Heartbeat", "Counter", checks.at_least(0.0), run.at(7.0)
    )
    assert back is not None and back - run.at(7.0) <= 0.2
    checks.assert_all(
        fault_checks.safe_state_within(run.trace, start=run.at(5.0), within=0.35, end=run.at(7.0)),
        fault_checks.recovers_within(run.trace, end=run.at(7.0), within=1.0, until=run.at(13.0)),
        fault_checks.no_collision(run.trace),
    )


@pytest.mark.slow
def test_a_hung_node_in_virtual_time_is_named_and_recorded(
    tmp_path: Path, matrix: Matrix, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(bench.harness.run, "VIRTUAL_STALL_TIMEOUT", 4.0)
    plan = {"faults": [{"kind": "hang", "node": "MAB", "start": 1.0}]}  # never resumed
    run = run_following(plan, tmp_path, matrix, run_time=30.0, processes=DEMO_PROCESSES)
    aborted = run.result.aborted or ""
    assert "virtual time has not advanced" in aborted and "still running: MAB" in aborted
    record = node_fault(run.result.nodes, "MAB")
    assert record["hung_bench"] and record["injected_at"] == pytest.approx(1.0, abs=0.11)
    assert any("held virtual time back" in e["event"] for e in run.result.nodes["MAB"]["events"])
    assert run.result.nodes["MAB"]["exit_code"] is not None  # continued, then stopped
    # Time stood still where the node hung: the trace ends right there.
    assert run.trace.end - run.at(1.0) < 0.5
