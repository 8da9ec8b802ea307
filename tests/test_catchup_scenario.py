"""The paper's first HIL experiment end to end: every node its own process, all over CAN.

Asserted from the trace (summary.json is computed from it): no collision, the gap never
below d_min - 0.5 m, the ego follows the front car's speed within 0.5 m/s over the last
20 s, friction brake energy below 5 % of traction energy, MPC solve p99 within a tenth of
its period, no fallback, every periodic message within 5 % of its DBC rate.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.nodes import run_cli, start_node, stop


def canloop_run(*args: str, timeout: float = 400) -> subprocess.CompletedProcess[str]:
    return run_cli("run", "catchup", *args, timeout=timeout)


@pytest.fixture(scope="module")
def catchup(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[subprocess.CompletedProcess[str], dict[str, Any], Path]:
    import uuid

    out = tmp_path_factory.mktemp("catchup") / "run"
    result = canloop_run("--out", str(out), "--bus", f"canloop:c{uuid.uuid4().hex[:10]}")
    print(result.stdout[-4000:], result.stderr[-4000:])
    summary = json.loads((out / "summary.json").read_text())
    return result, summary, out


@pytest.mark.slow
def test_run_produces_trace_summary_and_report(catchup) -> None:  # type: ignore[no-untyped-def]
    result, summary, out = catchup
    assert (out / "trace.log").stat().st_size > 1_000_000
    assert (out / "report.png").stat().st_size > 10_000
    assert "criteria" in summary, result.stderr
    assert "t=" in result.stdout  # progress while running
    for name, record in summary["nodes"].items():
        assert record["exit_code"] == 0, (name, record["events"])
    # CPU in RUN for every process of the run: the bench, the hub and each node.
    assert set(summary["run_cpu_s"]) == {"BENCH", "HUB", *summary["nodes"]}, summary["run_cpu_s"]
    assert all(seconds > 0.0 for seconds in summary["run_cpu_s"].values()), summary["run_cpu_s"]
    assert 0.0 < summary["run_cores_busy"] <= os.cpu_count(), summary["run_cores_busy"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "criterion",
    [
        "no collision",
        "min gap above d_min - 0.5 m",
        "follows lead speed in last 20 s",
        "friction brake energy share",
        "MPC solve p99 inside period/10",
        "no fallback",
        "message rates within 5 %",
    ],
)
def test_catchup_criterion(catchup, criterion: str) -> None:  # type: ignore[no-untyped-def]
    _result, summary, _out = catchup
    verdict = summary["criteria"][criterion]
    print(f"{criterion}: measured {verdict['measured']:.4g} (limit {verdict['limit']})")
    assert verdict["passed"], verdict


@pytest.mark.slow
def test_the_ego_first_accelerates_then_catches_up(catchup) -> None:  # type: ignore[no-untyped-def]
    _result, summary, _out = catchup
    m = summary["metrics"]
    assert m["max_speed"] > 21.0  # went above the lead's 20 m/s towards v_des = 25 m/s
    assert m["final_gap"] < 60.0  # closed from 220 m to near d_min


@pytest.mark.slow
def test_hil_mode_waits_for_an_external_mab(tmp_path: Path, bus_name: str) -> None:
    # The "real ECU": a MAB process started on its own, as hardware would be.
    mab = start_node("ecu_firmware.mab", bus_name)
    try:
        result = canloop_run(
            "--out",
            str(tmp_path / "hil"),
            "--bus",
            f"canloop:{bus_name}",
            "--without",
            "MAB",
            "--duration",
            "8",
        )
    finally:
        print(stop(mab))
    summary = json.loads((tmp_path / "hil" / "summary.json").read_text())
    assert summary["run_window"] is not None, result.stderr
    assert "MAB" not in summary["nodes"]  # not started by the bench
    assert summary["metrics"]["fallback_frames"] == 0  # the external MAB drove the car
    assert summary["metrics"]["max_speed"] > 15.0


def test_missing_external_node_fails_clearly(tmp_path: Path, bus_name: str) -> None:
    result = canloop_run(
        "--out",
        str(tmp_path / "x"),
        "--bus",
        f"canloop:{bus_name}",
        "--without",
        "MAB",
        "--wait",
        "3",
        timeout=120,
    )
    assert result.returncode == 1
    assert "no heartbeat within 3 s from MAB" in result.stderr


def test_unknown_node_in_without_is_refused(tmp_path: Path) -> None:
    result = canloop_run("--out", str(tmp_path / "y"), "--without", "NOPE", timeout=60)
    assert result.returncode == 2 and "no node ['NOPE']" in result.stderr
