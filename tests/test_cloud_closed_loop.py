"""The cloud plan in closed loop: ``canloop run urban --cloud on`` in virtual time, with the
planner and the emulated link as real processes, and the link's faults.

- nominal (in tests/test_urban_scenario.py, seeds 1-3): every urban criterion met, the
  plan tracked for most of the route; ``--cloud off``: no planner, EPC_CloudPlan off;
- a 30 s outage mid-route: no criterion broken, the fallback to the on-board eco cruise in
  the trace (EPC_CloudPlan Valid 0, State stale) and in the metrics, plans again after it;
- a man in the middle: every plan refused (State rejected), never tracked;
- a published signal plan that the controller does not keep (events:sample): the live SPaT
  corrects the EPC's map and the plan is asked for again;
- a lossy, jittery link: process mode and co-scheduled give the same trace byte for byte
  (the link follows the virtual clock, not the host's).
"""

from __future__ import annotations

import json
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from bench.trace import Trace
from ecu_firmware.epc.cloud_plan import PlanState
from tests.nodes import run_cli
from tests.traces import assert_same_trace, without_channel

PARALLEL_RUNS = 2
OUTAGE = (100.0, 130.0)
LOSSY = "latency=0.3,jitter=0.1,loss=0.4"
RUNS: dict[str, tuple[str, ...]] = {
    "onboard": ("--cloud", "off", "--duration", "30"),
    # the outage from a fault plan (the link spec's outage= is the same window, unit-tested)
    "outage": ("--faults", "{outage_plan}", "--trace-format", "mcap"),
    "tamper": ("--link", "latency=0.05,tamper=1", "--duration", "30"),
    # the EPC's map has the published plan, the controller plays its event log
    "published": ("--signals", "events:sample", "--published", "plan", "--duration", "120"),
    "lossy-process": ("--link", LOSSY, "--duration", "60", "--exec", "process"),
    "lossy-co": ("--link", LOSSY, "--duration", "60"),
}


def _run(out: Path, extra: tuple[str, ...]) -> dict[str, Any]:
    argv = ["run", "urban", "--out", str(out), "--clock", "virtual",
            "--bus", f"canloop:c{uuid.uuid4().hex[:10]}", "--wait", "120"]  # fmt: skip
    if "--exec" not in extra:
        argv += ["--exec", "co-scheduled"]
    result = run_cli(*argv, *extra, timeout=900)
    summary_path = out / "summary.json"
    assert summary_path.is_file(), f"{out.name}: no summary\n{result.stderr[-3000:]}"
    summary: dict[str, Any] = json.loads(summary_path.read_text())
    summary["_stderr"] = result.stderr[-3000:]
    summary["_dir"] = str(out)
    return summary


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    base = tmp_path_factory.mktemp("cloud")
    plan = base / "outage.toml"
    plan.write_text(f'[[faults]]\nkind = "link_outage"\nstart = {OUTAGE[0]}\nend = {OUTAGE[1]}\n')
    argv = {k: tuple(a.format(outage_plan=plan) for a in v) for k, v in RUNS.items()}
    with ThreadPoolExecutor(max_workers=PARALLEL_RUNS) as pool:
        found = pool.map(lambda name: _run(base / name, argv[name]), RUNS)
        return dict(zip(RUNS, found, strict=True))


def _ok(summary: dict[str, Any]) -> bool:
    """The run reached RUN and ended normally (its metrics exist only then)."""
    return "metrics" in summary and summary.get("aborted") is None


def _failures(summary: dict[str, Any]) -> list[str]:
    return [
        f"{name}: measured {c['measured']:.4g} (limit {c['limit']})"
        for name, c in summary.get("criteria", {}).items()
        if not c["passed"]
    ]


def _plan_frames(summary: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    trace = Trace.load(Path(summary["trace"]))
    t, valid = trace.signal("EPC_CloudPlan", "Valid")
    _, state = trace.signal("EPC_CloudPlan", "State")
    return t - trace.start, valid, state


def _exchanges(summary: dict[str, Any]) -> list[dict[str, Any]]:
    text = (Path(summary["_dir"]) / "cloud" / "exchanges.jsonl").read_text()
    return [json.loads(line) for line in text.splitlines()]


def test_cloud_off_is_the_on_board_eco_alone(runs):
    summary = runs["onboard"]
    assert _ok(summary), summary["_stderr"]
    _t, valid, state = _plan_frames(summary)
    assert valid.size > 250 and not np.any(valid == 1) and np.all(state == PlanState.OFF)
    assert not (Path(summary["_dir"]) / "cloud").exists()
    assert "cloud" not in summary["nodes"]["EPC"]["stats"]["app"]


def test_an_outage_falls_back_and_the_plan_comes_back(runs):
    summary = runs["outage"]
    assert _ok(summary), summary["_stderr"]
    assert not _failures(summary), _failures(summary)
    t, valid, state = _plan_frames(summary)
    inside = (t >= OUTAGE[0]) & (t < OUTAGE[1])
    assert np.any(inside & (valid == 0) & (state == PlanState.STALE)), "no fallback in the trace"
    assert np.all(valid[t < OUTAGE[0]][-10:] == 1) or np.any(valid[t < OUTAGE[0]] == 1)
    after = t >= OUTAGE[1] + 10.0
    assert np.any(after & (valid == 1)), "no plan after the outage"
    fallbacks = summary["metrics"]["cloud_fallbacks"]
    assert any(OUTAGE[0] <= f["start_s"] < OUTAGE[1] for f in fallbacks), fallbacks
    lost = [e for e in _exchanges(summary) if "lost" in e]
    assert lost and all(OUTAGE[0] <= e["sent"] < OUTAGE[1] for e in lost)
    # the MCAP twin holds every exchange too, at the bus time it was sent
    with Path(summary["trace"]).open("rb") as file:
        recorded = [
            json.loads(m.data)
            for _s, _c, m in make_reader(file).iter_messages(topics=["/cloud/exchanges"])
        ]
    assert recorded == _exchanges(summary)
    print(f"30 s outage: fallback {summary['metrics']['cloud_fallback_s']:.1f} s, {len(lost)} "
          f"requests lost, {summary['metrics']['energy_wh_per_km']:.1f} Wh/km")  # fmt: skip


def test_plans_altered_on_the_way_are_never_tracked(runs):
    summary = runs["tamper"]
    assert _ok(summary), summary["_stderr"]
    _t, valid, state = _plan_frames(summary)
    assert not np.any(valid == 1)
    assert np.any(state == PlanState.REJECTED)
    cloud = summary["nodes"]["EPC"]["stats"]["app"]["cloud"]
    assert cloud["plans"] == 0 and cloud["rejected"] >= 1
    assert all(e.get("tampered") for e in _exchanges(summary) if e.get("status") == 200)


def test_a_spat_that_disagrees_with_the_map_corrects_it_and_replans(runs):
    summary = runs["published"]
    assert _ok(summary), summary["_stderr"]
    cloud = summary["nodes"]["EPC"]["stats"]["app"]["cloud"]
    print(f"published plan against the replayed controller: {cloud}")
    assert cloud["spat_corrections"] >= 1 and cloud["requests"].get("spat", 0) >= 1
    assert cloud["rejected"] == 0
    for name in ("no red-light violation", "no collision",
                 "gap above d_min - 0.5 m behind moving traffic"):  # fmt: skip
        assert summary["criteria"][name]["passed"], (name, summary["criteria"][name])
    assert summary["metrics"]["cloud_plan_share"] > 0.9


def test_a_lossy_link_gives_the_same_bytes_in_both_executions(runs):
    process, co = runs["lossy-process"], runs["lossy-co"]
    assert _ok(process) and _ok(co), process["_stderr"] + co["_stderr"]
    a, b = (without_channel((Path(s["_dir"]) / "trace.log").read_bytes()) for s in (process, co))
    assert_same_trace(a, b, "process against co-scheduled")
    fates = [{k: v for k, v in e.items() if k != "compute_wall_s"} for e in _exchanges(co)]
    assert any("lost" in f for f in fates), "the lossy link lost nothing: not the test meant"
    assert fates == [
        {k: v for k, v in e.items() if k != "compute_wall_s"} for e in _exchanges(process)
    ]
    _t, valid, _state = _plan_frames(co)
    assert np.any(valid == 1)
