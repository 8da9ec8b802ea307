"""Catalogue cases end to end: every node its own process, the case's ENV, virtual time
(deterministic), judged by the case's criteria. A case the controller fails today is an
expected failure with the reason measured (strict: a fix makes the test say so).

Seven cases run here, chosen to cover the vocabulary: a swept SpeedAction (the lead brakes
at 3 m/s²), a curve (ISO 15622 class II), a LaneChangeAction on a distance trigger (R157
cut-in), steady following at 25 m/s, stop and go (the standstill hold), a stationary target
and the driver's set-speed script (ENV_DriverInput; a known failure).
``canloop catalogue --run --sweep`` runs the whole catalogue (README).
"""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest

from bench.catalogue.judge import TRACTION_CHATTER
from bench.harness.scenario_run import run_scenario
from bench.scenarios import SCENARIOS
from bench.scenarios.catalogue import PREFIX
from canloop.com.matrix import Matrix

SET_SPEED_COAST = (
    "lowered from 30 to 20 m/s, the eco-ACC coasts (its braking penalty) at about 0.2 m/s²: "
    "47.8 s to reach 20.5 m/s, then past it to 18.7 m/s (1.3 m/s under) at the end of RUN"
)

# Issue 15's fix (the gap rows from 1 s ahead, force-rate weight 0.2) took the traction
# chatter of steady following from 22 (acc_steady_follow), 50 (acc_approach_slower) and ~8
# (fsra_lead_brake) switches a minute to 0. The curve keeps 2.2 against the bound of 2: the
# radar's lead speed dips by 0.1 m/s in the arc and the request with it (253 N to 19 N, once),
# and at the approach's end it falls from 150 N to 24 N (a dip from 82 to 48 N just before
# is dither, not a switch: bench.catalogue.limits counts with 100 N of hysteresis).
KNOWN_FAILURES = {"acc_curve": {TRACTION_CHATTER}}

CASES = [
    pytest.param("fsra_lead_brake", "decel=3", id="fsra_lead_brake[decel=3]"),
    pytest.param("acc_curve", "radius=250", id="acc_curve[radius=250]"),
    pytest.param("r157_cut_in", "lateral_speed=2", id="r157_cut_in[lateral_speed=2]"),
    # At 25 m/s: failed (lateral oscillation, a roadside post taken for the lead, fallback
    # braking) until the lane keeper's gains were scheduled with speed.
    pytest.param("acc_steady_follow", None, id="acc_steady_follow"),
    # Stop and go: crept towards the stopped lead at 0.11 m/s until the MAB's standstill hold.
    pytest.param("fsra_stop_and_go", None, id="fsra_stop_and_go"),
    # A stopped car that comes into radar range (150 m) at 20 m/s: the MPC stepped its brake
    # request to -7.2 kN (1 s mean negative jerk 1.26x the ISO limit) until the MAB's jerk
    # limit (ecu_firmware/mab/jerk_limit.py): 0.74x.
    pytest.param("acc_approach_stopped", None, id="acc_approach_stopped"),
    pytest.param(
        "acc_set_speed_step",
        None,
        id="acc_set_speed_step",
        marks=pytest.mark.xfail(strict=True, reason=SET_SPEED_COAST),
    ),
]


@pytest.mark.slow
@pytest.mark.parametrize(("case", "params"), CASES)
def test_the_case_passes_its_criteria(
    case: str, params: str | None, tmp_path: Path, matrix: Matrix
) -> None:
    scenario = SCENARIOS[f"{PREFIX}{case}"].configure({"param": params})
    judged = run_scenario(
        scenario,
        bus_spec=f"canloop:cat{uuid.uuid4().hex[:10]}",
        matrix=matrix,
        out=tmp_path / "run",
        clock="virtual",
    )
    assert judged.result.ok, judged.summary()
    table = "\n".join(
        f"{'pass' if ok else 'FAIL'}  {name}: {measured:.3f} ({limit})"
        for name, (ok, measured, limit) in judged.verdicts.items()
    )
    print(table)
    assert (tmp_path / "run" / "report.png").stat().st_size > 10_000
    failing = {name for name, (ok, _measured, _limit) in judged.verdicts.items() if not ok}
    # Known, measured failures fail (strict: a fix makes this say so), nothing else does.
    assert failing == KNOWN_FAILURES.get(case, set()), table
