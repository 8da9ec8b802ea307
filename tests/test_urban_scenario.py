"""The paper's second HIL experiment end to end: ``canloop run urban`` in virtual time.

Slow part: three seeds with the eco-ACC and one with the IDM baseline, all over the embedded
bus in lockstep (deterministic), co-scheduled: every node of a run in one process, the same
trace as one process per node (tests/test_co_scheduled.py) for about two thirds of the CPU.
Every pass criterion of the issue is asserted from the trace-derived metrics in
summary.json; a failure names the seed and what was measured. Fast part: the
stop-at-route-end logic, the scenario options, the metrics on a small synthetic trace, and
the comparison table.
"""

from __future__ import annotations

import json
import math
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from bench.analysis.comparison import compare, markdown, row_from_summary
from bench.analysis.metrics import d_min
from bench.analysis.urban_metrics import (
    EMERGENCY_HOLD,
    count_stops,
    crossing_time,
    cut_ins,
    urban_metrics,
)
from bench.harness.sequencer import ENDED_BY_CONDITION, ENDED_BY_TIME, ScenarioSequencer, Timing
from bench.scenarios import SCENARIOS
from bench.scenarios.base import ScenarioOptionError
from bench.scenarios.urban import route, route_end_reached
from bench.trace import Trace
from canloop.com.matrix import Matrix
from canloop.com.node import NodeState, ScenarioState
from canloop.com.rx import Receiver
from canloop.com.tx import TxState
from ecu_firmware.eco_acc.model import MpcParams
from tests.nodes import run_cli

ECO_SEEDS = (1, 2, 3)
BASELINE_SEED = 1
PARALLEL_RUNS = 2  # a co-scheduled run keeps one core busy: one run per core
STARTUP_WAIT = 120  # s: ENVs warming SUMO up on shared cores

# -- the runs (slow) ----------------------------------------------------------------------


def _run(out: Path, seed: int, controller: str) -> dict[str, Any]:
    bus = f"canloop:u{uuid.uuid4().hex[:10]}"
    result = run_cli(
        "run", "urban", "--out", str(out), "--seed", str(seed), "--controller", controller,
        "--clock", "virtual", "--exec", "co-scheduled", "--bus", bus,
        "--wait", str(STARTUP_WAIT),
        # the eco-ACC with the cloud plan (urban's default); the IDM takes no plan
        "--cloud", "on" if controller == "eco" else "off",
        timeout=900,
    )  # fmt: skip
    summary_path = out / "summary.json"
    assert summary_path.is_file(), f"seed {seed} {controller}: no summary\n{result.stderr[-3000:]}"
    summary: dict[str, Any] = json.loads(summary_path.read_text())
    summary["_returncode"] = result.returncode
    summary["_stdout"] = result.stdout[-3000:]
    summary["_stderr"] = result.stderr[-3000:]
    return summary


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[int, str], dict[str, Any]]:
    base = tmp_path_factory.mktemp("urban")
    plan = [(seed, "eco") for seed in ECO_SEEDS] + [(BASELINE_SEED, "baseline")]
    with ThreadPoolExecutor(max_workers=PARALLEL_RUNS) as pool:
        found = pool.map(lambda key: _run(base / f"seed-{key[0]}-{key[1]}", *key), plan)
        return dict(zip(plan, found, strict=True))


def _failures(summary: dict[str, Any]) -> list[str]:
    return [
        f"{name}: measured {c['measured']:.4g} (limit {c['limit']})"
        for name, c in summary.get("criteria", {}).items()
        if not c["passed"]
    ]


@pytest.mark.slow
@pytest.mark.parametrize("seed", ECO_SEEDS)
def test_eco_acc_meets_every_criterion(runs, seed: int) -> None:  # type: ignore[no-untyped-def]
    summary = runs[(seed, "eco")]
    assert "criteria" in summary, f"seed {seed}: not judged: {summary['_stderr']}"
    m = summary["metrics"]
    print(
        f"seed {seed} eco: {m['travel_time_s']:.1f} s, {m['energy_wh_per_km']:.1f} Wh/km, "
        f"{m['stops']} stops, gap margin {m['moving_gap_margin']:.2f} m, friction "
        f"{100 * m['routine_brake_energy_share']:.2f} % (+{m['emergency_brake_energy_kj']:.1f} kJ "
        f"in {m['cut_ins']} cut-ins), worst rate error {m['worst_rate_error']:.4f}"
    )
    cloud = summary["nodes"]["EPC"]["stats"]["app"]["cloud"]
    print(
        f"  cloud plan tracked {m['cloud_plan_share']:.0%} of the route: {cloud['plans']} "
        f"plans, requests {cloud['requests']}, link {cloud['link']}"
    )
    assert m["cloud_plan_share"] > 0.9 and cloud["rejected"] == 0  # urban's default: on
    # Every criterion of the issue, the gap margin behind moving traffic (>= -0.5 m) included.
    failed = _failures(summary)
    assert not failed, f"seed {seed}, eco-ACC: " + "; ".join(failed)
    assert summary["_returncode"] == 0, summary["_stderr"]  # every criterion met: exit 0


@pytest.mark.slow
@pytest.mark.parametrize("seed", ECO_SEEDS)
def test_run_ends_at_the_route_end_and_leaves_its_files(runs, seed: int) -> None:  # type: ignore[no-untyped-def]
    summary = runs[(seed, "eco")]
    out = Path(summary["trace"]).parent
    assert summary["ended_by"] == ENDED_BY_CONDITION, summary["_stdout"]
    assert (out / "report.png").stat().st_size > 20_000
    assert summary["metrics"]["final_station"] >= route().length
    # It stopped promptly: the bench checks every 0.1 s, the ego covers < 2 m per check.
    assert summary["metrics"]["final_station"] < route().length + 5.0
    for name, record in summary["nodes"].items():
        assert record["exit_code"] == 0, (seed, name, record["events"])
    assert summary["metrics"]["solve_time_p99_ms"] > 0  # virtual time: from the MAB's stats


@pytest.mark.slow
def test_baseline_runs_through_the_same_machinery(runs) -> None:  # type: ignore[no-untyped-def]
    eco, base = runs[(BASELINE_SEED, "eco")], runs[(BASELINE_SEED, "baseline")]
    assert "metrics" in base, base["_stderr"]
    assert base["options"]["controller"] == "baseline" and eco["options"]["controller"] == "eco"
    rows = [
        row_from_summary(s, seed=BASELINE_SEED, controller=c, run_dir=Path(s["trace"]).parent)
        for s, c in ((eco, "eco"), (base, "baseline"))
    ]
    table = compare(rows)
    pair = table.pairs[0]
    for row in (pair.eco, pair.baseline):
        assert row.judged and math.isfinite(row.energy_wh_per_km) and row.energy_wh_per_km > 0
        assert math.isfinite(row.travel_time_s) and row.travel_time_s > 0
        assert not row.red_light_violation and not row.collision, row
    assert pair.eco.energy_wh_per_km != pair.baseline.energy_wh_per_km
    assert pair.eco.travel_time_s != pair.baseline.travel_time_s
    print(markdown(table, title="seed 1"))
    assert math.isfinite(table.energy_saving) and math.isfinite(table.travel_time_increase)


@pytest.mark.slow
def test_on_the_bus_the_eco_acc_saves_energy_against_the_baseline(runs) -> None:  # type: ignore[no-untyped-def]
    # The paper's claim, judged on the multi-process bus runs (not the bus-less closed
    # loop): the same plant, traffic, signals and seed; the target is >= 20 % less
    # energy at <= 10 % more travel time.
    eco, base = (
        runs[(BASELINE_SEED, "eco")]["metrics"],
        runs[(BASELINE_SEED, "baseline")]["metrics"],
    )
    saving = 1.0 - eco["energy_wh_per_km"] / base["energy_wh_per_km"]
    slower = eco["travel_time_s"] / base["travel_time_s"] - 1.0
    print(
        f"seed {BASELINE_SEED}: eco {eco['energy_wh_per_km']:.1f} Wh/km in "
        f"{eco['travel_time_s']:.1f} s, baseline {base['energy_wh_per_km']:.1f} Wh/km in "
        f"{base['travel_time_s']:.1f} s: "
        f"{100 * saving:.1f} % less energy, {100 * slower:+.1f} % travel time"
    )
    assert saving >= 0.20, saving
    assert slower <= 0.10, slower


# -- stop at the route end (fast) -----------------------------------------------------------

NODES = ("ENV",)


def _receiver(matrix: Matrix) -> tuple[Receiver, TxState]:
    names = ("ENV_GroundTruth", "ENV_Heartbeat")
    specs = [matrix.get(n) for n in names]
    return Receiver(matrix, specs), TxState(specs)


def _feed(rx: Receiver, tx: TxState, name: str, signals: dict[str, float], now: float) -> None:
    tx.update(name, signals)
    for frame in tx.frames(name):
        frame.timestamp = now
        rx.feed(frame, now)


def _sequence(matrix: Matrix, stations: list[float], run_time: float) -> ScenarioSequencer:
    rx, tx = _receiver(matrix)
    sequencer = ScenarioSequencer(
        NODES, Timing(run_time=run_time), 0.0, finish_when=route_end_reached
    )
    now = 0.0
    for station in stations:
        now += 0.1
        _feed(rx, tx, "ENV_Heartbeat", {"NodeState": float(NodeState.RUNNING)}, now)
        _feed(rx, tx, "ENV_GroundTruth", {"EgoStation": station}, now)
        sequencer.step(now, rx)
    return sequencer


def test_run_stops_when_the_ego_passes_the_route_end(matrix: Matrix) -> None:
    end = route().length
    before = _sequence(matrix, [10.0, 500.0, end - 0.5], run_time=100.0)
    assert before.phase.state is ScenarioState.RUN
    after = _sequence(matrix, [10.0, 500.0, end - 0.5, end + 0.3], run_time=100.0)
    assert after.phase.state is ScenarioState.STOP
    assert after.phase.ended_by == ENDED_BY_CONDITION and after.phase.aborted is None


def test_the_max_run_time_ends_a_run_that_never_finishes(matrix: Matrix) -> None:
    stuck = _sequence(matrix, [10.0] * 30, run_time=2.0)
    assert stuck.phase.state is ScenarioState.STOP and stuck.phase.ended_by == ENDED_BY_TIME


def test_no_ground_truth_is_not_the_end(matrix: Matrix) -> None:
    rx, _tx = _receiver(matrix)
    assert not route_end_reached(rx)


# -- scenario options (fast) ----------------------------------------------------------------


def test_options_become_process_arguments() -> None:
    urban = SCENARIOS["urban"].configure({"seed": "7", "controller": "baseline", "signals": None})
    args = {p.name: p.args for p in urban.processes}
    assert args["ENV"] == ("--seed", "7", "--signals", "plan", "--traffic-scale", "1")
    assert args["MAB"] == ("--controller", "baseline")
    assert args["PLANT"] == ("--initial-speed", "0", "--initial-station", "10.0")
    assert "--worst-case-decel" not in args["EPC"]
    assert args["EPC"][-2:] == ("--cloud", "on")  # the link's option is the services', no node's
    assert urban.values == {
        "seed": "7",
        "controller": "baseline",
        "signals": "plan",
        "traffic": "1",
        "cloud": "on",
        "published": "same",
        "link": "latency=0.05",
    }
    off = SCENARIOS["urban"].configure({"cloud": "off", "link": "latency=0.3,loss=0.05"})
    assert {p.name: p.args for p in off.processes}["EPC"][-2:] == ("--cloud", "off")
    assert off.values["link"] == "latency=0.3,loss=0.05"


def test_a_bad_link_or_traffic_option_is_refused() -> None:
    with pytest.raises(ScenarioOptionError, match=r"--link 'loss=2'.*want >= 0 and <= 1"):
        SCENARIOS["urban"].configure({"link": "loss=2"})
    with pytest.raises(ScenarioOptionError, match="--traffic 'lots'"):
        SCENARIOS["urban"].configure({"traffic": "lots"})
    with pytest.raises(ScenarioOptionError, match=r"--published 'events:/nowhere\.csv'"):
        SCENARIOS["urban"].configure({"published": "events:/nowhere.csv"})


def test_catchup_is_unchanged_by_default() -> None:
    catchup = SCENARIOS["catchup"].configure({"seed": None, "controller": None, "signals": None})
    assert catchup.processes == SCENARIOS["catchup"].processes
    env = {p.name: p.args for p in catchup.processes}["ENV"]
    assert env == ("--lead-speed", "20.0", "--initial-gap", "220.0", "--seed", "1")
    assert catchup.finish_when is None


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"controller": "baseline"}, "scenario 'catchup' has no option --controller"),
        ({"seed": "x"}, "--seed 'x'"),
    ],
)
def test_bad_options_are_refused(values: dict[str, str], message: str) -> None:
    with pytest.raises(ScenarioOptionError, match=message):
        SCENARIOS["catchup"].configure(values)


def test_bad_urban_options_are_refused() -> None:
    with pytest.raises(ScenarioOptionError, match="choose from eco, baseline"):
        SCENARIOS["urban"].configure({"controller": "pid"})
    with pytest.raises(ScenarioOptionError, match="no such event log"):
        SCENARIOS["urban"].configure({"signals": "events:/nonexistent.csv"})


def test_cli_refuses_an_option_the_scenario_lacks(tmp_path: Path) -> None:
    result = run_cli("run", "catchup", "--out", str(tmp_path / "x"), "--controller", "eco")
    assert result.returncode == 2 and "has no option --controller" in result.stderr


# -- metrics on a synthetic trace (fast) ----------------------------------------------------

ROUTE = 200.0  # m
START = 10.0  # m
DT = 0.01  # s, PLANT rate
T0 = 1000.0  # bus time of RUN start
JOULES_PER_M = 500.0  # battery energy per metre in the synthetic drive
CUT_IN_AT = 20.0  # s
SELF_CLOSED_AT = 14.0  # s: the ego itself 0.3 m inside d_min, moving lead
QUEUE_AT = 8.0  # s: 2 m inside d_min behind a lead creeping at 0.5 m/s (not moving traffic)


def _speed_profile(t: np.ndarray) -> np.ndarray:
    """0 → 10 m/s, one stop at 8 s, then 10 m/s to the end."""
    v = np.minimum(2.0 * t, 10.0)
    v = np.where((t > 6.0) & (t <= 8.0), 10.0 - 5.0 * (t - 6.0), v)
    v = np.where((t > 8.0) & (t <= 10.0), 0.0, v)
    return np.where(t > 10.0, np.minimum(2.0 * (t - 10.0), 10.0), v)


def _margin(t: float) -> float:
    """Gap minus d_min of the synthetic drive: 5 m, closed gradually (no jump) by the ego to
    -0.3 m at SELF_CLOSED_AT and to -2 m in the creeping queue at QUEUE_AT."""
    for at, low in ((SELF_CLOSED_AT, -0.3), (QUEUE_AT, -2.0)):
        closeness = max(0.0, 1.0 - abs(t - at))  # 1 at ``at``, 0 a second away
        if closeness > 0:
            return 5.0 - (5.0 - low) * closeness
    return 5.0


def _drive(matrix: Matrix, *, collision_at: float | None = None) -> Trace:
    names = (
        "ENV_GroundTruth", "PLANT_VehicleState", "PLANT_Pose", "PLANT_Energy", "MAB_MpcStatus",
    )  # fmt: skip
    tx = TxState([matrix.get(n) for n in names])
    t = np.arange(0.0, 40.0, DT)
    v = _speed_profile(t)
    station = START + np.concatenate(([0.0], np.cumsum(v[1:] * DT)))
    frames: list[can.Message] = []
    brake_kj = 0.0

    def send(name: str, k: int, signals: dict[str, float]) -> None:
        tx.update(name, signals)
        for frame in tx.frames(name):
            frame.timestamp = T0 + t[k]
            frames.append(frame)

    for k in range(len(t)):
        send("PLANT_VehicleState", k, {"VehicleSpeed": v[k]})
        send("PLANT_Pose", k, {"Station": station[k]})
        if k % 10:
            continue
        gap, lead_speed = float(d_min(np.array(v[k]), MpcParams())) + _margin(t[k]), v[k]
        if abs(t[k] - QUEUE_AT) <= 1.0:
            lead_speed = 0.5
        if CUT_IN_AT <= t[k] < CUT_IN_AT + 1.0:
            gap, lead_speed = 3.0 + 5.0 * (t[k] - CUT_IN_AT), 12.0  # recovers within 1 s
            brake_kj += 0.5  # 5 kJ braking in the cut-in
        if abs(t[k] - 24.0) < 1e-6:  # before the route end (26 s)
            brake_kj += 0.2  # 0.2 kJ routine braking
        send(
            "ENV_GroundTruth",
            k,
            {
                "TrueGap": gap,
                "EgoStation": station[k],
                "LeadPresent": 1.0,
                "LeadSpeed": lead_speed,
                "Collision": float(collision_at is not None and t[k] >= collision_at),
            },
        )
        send(
            "PLANT_Energy",
            k,
            {
                "TractionEnergy": 2.0 * JOULES_PER_M * (station[k] - START) / 1e3,
                "BrakeEnergy": brake_kj,
                "BatteryEnergy": JOULES_PER_M * (station[k] - START) / 1e3,
            },
        )
        send("MAB_MpcStatus", k, {"SolveTime": 1.0, "SolverStatus": 0.0})
    end_of_route = float(np.interp(ROUTE, station, t))
    return Trace.from_messages(frames, matrix).window(T0, T0 + end_of_route + 0.5)


def test_metrics_of_a_synthetic_drive(matrix: Matrix) -> None:
    trace = _drive(matrix)
    m = urban_metrics(trace, route_length=ROUTE)
    v = _speed_profile(np.arange(0.0, 40.0, DT))
    station = START + np.concatenate(([0.0], np.cumsum(v[1:] * DT)))
    expected_end = float(np.interp(ROUTE, station, np.arange(0.0, 40.0, DT)))
    assert m["route_completed"] and m["final_station"] >= ROUTE
    assert m["travel_time_s"] == pytest.approx(expected_end, abs=DT)
    assert m["distance_km"] == pytest.approx((ROUTE - START) / 1e3)
    # Battery energy grows 500 J/m: 500 kJ/km whatever the speed profile.
    assert m["energy_kj_per_km"] == pytest.approx(JOULES_PER_M, rel=0.01)
    assert m["energy_wh_per_km"] == pytest.approx(JOULES_PER_M / 3.6, rel=0.01)
    assert m["stops"] == 1
    # The cut-in is an emergency; the ego's own -0.3 m is what the criterion sees; the
    # creeping queue (lead at 0.5 m/s) is not moving traffic.
    assert m["cut_ins"] == 1 and m["emergencies"][0]["start_s"] == pytest.approx(CUT_IN_AT)
    assert m["moving_gap_margin"] == pytest.approx(-0.3, abs=0.02)
    assert m["moving_gap_margin_time_s"] == pytest.approx(SELF_CLOSED_AT)
    assert m["min_gap_any"] == pytest.approx(3.0, abs=0.01)
    assert m["emergency_brake_energy_kj"] == pytest.approx(5.0, abs=0.05)
    traction = m["traction_energy_kj"]
    assert m["brake_energy_share"] == pytest.approx(5.2 / traction, rel=0.02)
    assert m["routine_brake_energy_share"] == pytest.approx(0.2 / traction, rel=0.05)
    assert not m["collision"] and not m["red_light_violation"]
    assert m["worst_rate_error"] < 0.01


def test_a_second_cut_in_during_the_first_ones_recovery_extends_the_emergency() -> None:
    # The gap under a faster lead: 35 m, a cut-in to 6 m at 1 s that recovers by 3 s, a
    # second to 3 m at 3.5 s (inside the first one's hold) that recovers by 6 s: one
    # emergency, until the second has recovered too (urban seed 1 with the cloud plan had
    # the second one judged, -15.6 m, against a car that had just cut in).
    t = np.round(np.arange(0.0, 10.0, 0.1), 1)
    gap = np.full(t.size, 35.0)
    gap[(t >= 1.0) & (t < 3.0)] = 6.0
    gap[(t >= 3.5) & (t < 6.0)] = 3.0
    margin = gap - 17.0
    spans = cut_ins(t, gap, np.ones(t.size, dtype=bool), margin)
    assert spans == [(1.0, pytest.approx(6.0 + EMERGENCY_HOLD))]


def test_a_collision_anywhere_on_the_route_is_seen(matrix: Matrix) -> None:
    assert urban_metrics(_drive(matrix, collision_at=25.0), route_length=ROUTE)["collision"]


def test_a_run_short_of_the_route_end_is_not_complete(matrix: Matrix) -> None:
    trace = _drive(matrix)
    m = urban_metrics(trace.window(T0, T0 + 15.0), route_length=ROUTE)
    assert not m["route_completed"] and math.isnan(m["travel_time_s"])


def test_stops_need_moving_first_and_creeping_is_one_stop() -> None:
    assert count_stops(np.array([0.0, 0.0, 3.0, 0.2, 1.0, 0.3, 1.5, 0.1, 5.0, 0.0])) == 2
    assert count_stops(np.array([0.0, 1.0, 0.0])) == 0  # never really moving
    assert count_stops(np.array([])) == 0


def test_crossing_time_interpolates() -> None:
    t, s = np.array([0.0, 1.0, 2.0]), np.array([0.0, 10.0, 20.0])
    assert crossing_time(t, s, 15.0) == pytest.approx(1.5)
    assert math.isnan(crossing_time(t, s, 25.0))


# -- the comparison table (fast) ------------------------------------------------------------


def _summary(energy: float, travel: float, failed: tuple[str, ...] = ()) -> dict[str, Any]:
    criteria = {"route completed": {"passed": True, "measured": 2500.0, "limit": ">= 2500 m"}}
    for name in failed:
        criteria[name] = {"passed": False, "measured": 1.0, "limit": "0"}
    return {
        "metrics": {"energy_wh_per_km": energy, "travel_time_s": travel, "stops": 2},
        "criteria": criteria,
    }


def test_comparison_from_summaries(tmp_path: Path) -> None:
    rows = [
        row_from_summary(_summary(e, t, f), seed=s, controller=c, run_dir=tmp_path)
        for s, c, e, t, f in (
            (1, "eco", 100.0, 210.0, ()),
            (1, "baseline", 140.0, 200.0, ()),
            (2, "eco", 110.0, 220.0, ("no collision",)),
            (2, "baseline", 160.0, 200.0, ()),
        )
    ]
    table = compare(rows)
    assert table.energy_saving == pytest.approx(1 - 105.0 / 150.0)
    assert table.travel_time_increase == pytest.approx(215.0 / 200.0 - 1)
    assert table.target_met and table.all_judged
    assert table.pairs[0].energy_saving == pytest.approx(1 - 100 / 140)
    text = markdown(table, title="t")
    assert "FAIL: no collision" in text and "+30.0 %" in text and "Target met" in text
    json.dumps(table.as_dict())


def test_comparison_needs_both_controllers(tmp_path: Path) -> None:
    row = row_from_summary(_summary(1.0, 1.0), seed=1, controller="eco", run_dir=tmp_path)
    with pytest.raises(ValueError, match=r"\(1, 'baseline'\)"):
        compare([row])


def test_an_unjudged_run_is_reported_not_averaged(tmp_path: Path) -> None:
    rows = [
        row_from_summary(_summary(100.0, 200.0), seed=1, controller="eco", run_dir=tmp_path),
        row_from_summary(
            {"aborted": "node ENV exited with code 2"},
            seed=1,
            controller="baseline",
            run_dir=tmp_path,
        ),
    ]
    table = compare(rows)
    assert not table.all_judged and not table.target_met
    assert "not judged: node ENV exited with code 2" in markdown(table, title="t")


def test_compare_refuses_parallel_runs_on_a_real_bus(tmp_path: Path) -> None:
    result = run_cli(
        "compare", "urban", "--out", str(tmp_path / "c"), "--jobs", "2", "--bus", "socketcan:vcan0"
    )
    assert result.returncode == 2 and "need the embedded bus" in result.stderr


def test_compare_checks_the_signal_source_before_any_run(tmp_path: Path) -> None:
    result = run_cli("compare", "urban", "--out", str(tmp_path / "c"), "--signals", "events:/no")
    assert result.returncode == 2 and "no such event log /no" in result.stderr
    assert not (tmp_path / "c").exists()
