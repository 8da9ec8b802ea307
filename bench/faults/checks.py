"""Trace checks for fault tests: safe state entered in time, held, left after the fault.

Each returns :class:`~bench.trace.checks.CheckResult` s (several for the composite ones)
with a message naming the fault window, the measured time and the limit, like the other
trace checks; combine them with :func:`bench.trace.checks.assert_all`.

The MAB's safe state (``docs/safe_states.md``): ``MAB_MpcStatus.FallbackActive = 1``, no
traction (``MAB_LongCmd.TractionForceReq = 0``) and braking no harder than the bounded
deceleration (``BrakeForceReq >= -FALLBACK_BRAKE``) — harder only for a red light it must
stop for, ``max_brake`` then.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bench.trace.checks import (
    CheckResult,
    CheckResults,
    Condition,
    assert_all,
    equal_to,
    signal_bounds,
)
from bench.trace.trace import Trace
from canloop.com.node import CONTROL_MESSAGE, ScenarioState
from canloop.diag import description as diag_description
from ecu_firmware.mab.longitudinal import LongConfig, bounded_deceleration

STATUS = ("MAB_MpcStatus", "FallbackActive")
FALLBACK_BRAKE = -bounded_deceleration(LongConfig())[1]  # N: 2 m/s² of the MPC's mass
_EPS = 1e-6

__all__ = [
    "FALLBACK_BRAKE",
    "assert_all",
    "dtc_recorded",
    "first_time",
    "no_collision",
    "no_fallback",
    "no_other_dtcs",
    "no_red_light_violation",
    "recovers_within",
    "run_start",
    "safe_state_within",
]


def run_start(trace: Trace) -> float:
    """Bus time of the first BENCH_Control that says RUN (scenario time 0)."""
    t, state = trace.signal(CONTROL_MESSAGE, "ScenarioState")
    running = np.flatnonzero(state == ScenarioState.RUN)
    if not len(running):
        raise AssertionError(f"{CONTROL_MESSAGE}: the trace never says RUN")
    return float(t[running[0]])


def first_time(
    trace: Trace, message: str, signal: str, condition: Condition, after: float
) -> float | None:
    """Bus time of the first frame at or after ``after`` whose ``signal`` meets ``condition``."""
    t, values = trace.signal(message, signal)
    hits = np.flatnonzero((t >= after - _EPS) & condition(values))
    return float(t[hits[0]]) if len(hits) else None


def _latency(
    trace: Trace, what: str, start: float, found: float | None, within: float
) -> CheckResult:
    label = f"{STATUS[0]}.{STATUS[1]}"
    expected = f"<= {within:g} s"
    if found is None:
        text = f"{label}: {what} never came after t={start:.3f} s (allowed {within:g} s)"
        return CheckResult(what, label, False, float("inf"), expected, text, trace.span, start)
    latency = found - start
    passed = latency <= within + _EPS
    text = (
        f"{label}: {what} {latency:.3f} s after t={start:.3f} s (at t={found:.3f} s), "
        f"allowed {within:g} s"
    )
    return CheckResult(what, label, passed, latency, expected, text, trace.span, found)


def safe_state_within(
    trace: Trace,
    *,
    start: float,
    within: float,
    end: float | None = None,
    max_brake: float = FALLBACK_BRAKE,
) -> CheckResults:
    """The MAB is in its safe state at most ``within`` s after the fault at ``start`` (bus
    time) and, if ``end`` is given, holds it from then (``start + within``) until ``end``:
    FallbackActive 1, no traction, braking no harder than ``max_brake`` N.

    (It may have been in it already, from an earlier fault; a fallback that is left and
    entered again inside the detection time — inputs back for a moment — is fine.)"""
    entered = first_time(trace, *STATUS, equal_to(1.0), start)
    results = [_latency(trace, "safe state entered", start, entered, within)]
    hold_from = start + within
    if entered is not None and end is not None and end > hold_from:
        held = trace.window(hold_from, end)
        results += [
            signal_bounds(held, *STATUS, low=1.0),
            signal_bounds(held, "MAB_LongCmd", "TractionForceReq", high=0.0),
            signal_bounds(held, "MAB_LongCmd", "BrakeForceReq", low=-max_brake - _EPS, high=0.0),
        ]
    return CheckResults(results)


def recovers_within(
    trace: Trace, *, end: float, within: float, until: float | None = None
) -> CheckResults:
    """FallbackActive back to 0 at most ``within`` s after the fault ended at ``end``, and
    (with ``until``) no relapse up to then."""
    left = first_time(trace, *STATUS, equal_to(0.0), end)
    results = [_latency(trace, "recovery", end, left, within)]
    if left is not None and until is not None and until > left:
        results.append(signal_bounds(trace.window(left, until), *STATUS, high=0.0))
    return CheckResults(results)


def no_fallback(trace: Trace, *, start: float, end: float) -> CheckResult:
    """The MAB stays out of its safe state in [start, end) (a fault it only degrades for)."""
    return signal_bounds(trace.window(start, end), *STATUS, high=0.0)


def no_collision(trace: Trace) -> CheckResults:
    """ENV_GroundTruth: never a collision, the true gap never 0."""
    return CheckResults(
        [
            signal_bounds(trace, "ENV_GroundTruth", "Collision", high=0.0),
            signal_bounds(trace, "ENV_GroundTruth", "TrueGap", low=0.01),
        ]
    )


def no_red_light_violation(trace: Trace) -> CheckResult:
    return signal_bounds(trace, "ENV_GroundTruth", "RedLightViolation", high=0.0)


# -- the fault memory, as the bench read it over UDS after RUN (RunResult.diagnostics) --------


def _dtcs(diagnostics: dict[str, Any], ecu: str) -> list[dict[str, Any]]:
    memory = diagnostics.get("ecus", {}).get(ecu)
    if memory is None:
        raise AssertionError(f"{ecu}: its fault memory was not read after the run")
    if memory["error"]:
        raise AssertionError(f"{ecu}: fault memory readout incomplete: {memory['error']}")
    return list(memory["dtcs"])


def dtc_recorded(
    diagnostics: dict[str, Any],
    ecu: str,
    check: str,
    *,
    start: float,
    within: float | None,
    occurrences: int | None = None,
) -> CheckResults:
    """``ecu``'s fault memory holds the DTC behind ``check`` (e.g. ``timeout:EPC_Lead``): it
    first failed at most ``within`` s after the fault at ``start`` (bus time; the DTC's
    snapshot records when; ``None``: it first failed earlier, in another fault), it healed
    by the end of the run (testFailed clear, confirmed kept) and, if given, it failed
    ``occurrences`` times."""
    dtc = diag_description.load(ecu).dtc_for(check)
    if dtc is None:
        raise AssertionError(f"{ecu}: no DTC for {check!r} in its diagnostic description")
    subject = f"{ecu} {dtc.display} ({check})"
    window = (start, start + (within or 0.0))
    entry = next((d for d in _dtcs(diagnostics, ecu) if d["code"] == dtc.display), None)
    if entry is None:
        text = f"{subject}: not in the fault memory after a fault at t={start:.3f} s"
        return CheckResults([CheckResult("DTC set", subject, False, math.inf, "set", text, window)])
    results = []
    if within is not None:
        first = entry["snapshot"].get("bench_time", math.nan)
        latency = first - start
        results.append(
            CheckResult(
                "DTC set",
                subject,
                -_EPS <= latency <= within + _EPS,
                latency,
                f"<= {within:g} s",
                f"{subject}: first failed {latency:.3f} s after the fault at t={start:.3f} s "
                f"(allowed {within:g} s)",
                window,
                first,
            )
        )
    healed = "testFailed" not in entry["flags"] and "confirmedDTC" in entry["flags"]
    results.append(
        CheckResult(
            "DTC healed",
            subject,
            healed,
            float(int(entry["status"], 16)),
            "testFailed clear, confirmedDTC set",
            f"{subject}: status {entry['status']} ({', '.join(entry['flags'])}) at the end",
            window,
        )
    )
    if occurrences is not None:
        results.append(
            CheckResult(
                "DTC occurrences",
                subject,
                entry["occurrences"] == occurrences,
                float(entry["occurrences"]),
                f"== {occurrences}",
                f"{subject}: failed {entry['occurrences']} times, expected {occurrences}",
                window,
            )
        )
    return CheckResults(results)


def no_other_dtcs(diagnostics: dict[str, Any], expected: set[tuple[str, str]]) -> CheckResult:
    """No ECU's fault memory holds a DTC beyond ``expected`` ((ecu, check) pairs)."""
    codes = set()
    for ecu, check in expected:
        dtc = diag_description.load(ecu).dtc_for(check)
        codes.add((ecu, dtc.display if dtc else check))
    extra = [
        f"{ecu} {d['code']} {d['meaning']}"
        for ecu in diagnostics.get("ecus", {})
        for d in _dtcs(diagnostics, ecu)
        if (ecu, d["code"]) not in codes
    ]
    text = "no DTC but the expected ones" if not extra else "unexpected DTCs: " + "; ".join(extra)
    return CheckResult("DTCs", "fault memory", not extra, float(len(extra)), "0", text, (0.0, 0.0))
