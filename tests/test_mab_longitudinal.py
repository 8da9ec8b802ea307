"""The MAB's longitudinal decision logic with a scripted solver: solve, hold, fall back."""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import pytest

from bench.catalogue.limits import MAX_TRACTION_SWITCHES_PER_MIN, traction_switches_per_minute
from canloop.com.matrix import Matrix
from ecu_firmware.eco_acc.mpc import MpcInput, MpcResult, SolverStatus
from ecu_firmware.mab import app
from ecu_firmware.mab.longitudinal import (
    NOT_RUN,
    OVERRUN,
    LongConfig,
    LongInputs,
    LongState,
    longitudinal_step,
    mpc_input,
    standstill_hold,
)
from tests.urban_sim import Lead, World, simulate

CONFIG = LongConfig()
INPUTS = LongInputs(
    speed=20.0,
    wheel_force=300.0,
    lead_message_fresh=True,
    lead_present=True,
    lead_distance=60.0,
    lead_speed=18.0,
    forecast=np.linspace(18, 12, 24),
    forecast_spacing=0.5,
    desired_speed=25.0,
)
N = CONFIG.horizon


def result(status: SolverStatus = SolverStatus.OK, solve_time: float = 0.001) -> MpcResult:
    return MpcResult(
        traction_force=1000.0,
        brake_force=0.0,
        status=status,
        iterations=2,
        solve_time=solve_time,
        predicted_speed=np.zeros(N + 1),
        predicted_gap=np.zeros(N + 1),
        traction_plan=np.arange(N, dtype=float) * 10.0,
        brake_plan=-np.arange(N, dtype=float),
        slack_max=0.0,
    )


def solver(res: MpcResult):  # type: ignore[no-untyped-def]
    seen: list[MpcInput] = []

    def solve(inp: MpcInput) -> MpcResult:
        seen.append(inp)
        return res

    solve.seen = seen  # type: ignore[attr-defined]
    return solve


def test_solution_is_applied_and_becomes_the_plan() -> None:
    state, cmd = longitudinal_step(LongState(), INPUTS, 1.0, solver(result()), CONFIG)
    assert (cmd.traction, cmd.brake, cmd.fallback, cmd.status) == (1000.0, 0.0, False, 0)
    assert state.plan is not None and state.plan.time == 1.0


@pytest.mark.parametrize(
    "stale", [{"speed": None}, {"lead_message_fresh": False}, {"desired_speed": None}]
)
def test_stale_inputs_mean_bounded_deceleration_without_solving(stale: dict) -> None:  # type: ignore[type-arg]
    solve = solver(result())
    _state, cmd = longitudinal_step(LongState(), replace(INPUTS, **stale), 1.0, solve, CONFIG)
    assert cmd.fallback and cmd.status == NOT_RUN and solve.seen == []  # type: ignore[attr-defined]
    assert cmd.traction == 0.0
    assert cmd.brake == pytest.approx(-CONFIG.fallback_decel * CONFIG.mass)


@pytest.mark.parametrize(
    ("bad", "status"),
    [
        (result(SolverStatus.ERROR), SolverStatus.ERROR),
        (result(SolverStatus.MAX_ITER), SolverStatus.MAX_ITER),
        (result(solve_time=CONFIG.solve_budget * 2), OVERRUN),
    ],
)
def test_solver_trouble_follows_the_shifted_plan_then_decelerates(
    bad: MpcResult, status: int
) -> None:
    state, _ = longitudinal_step(LongState(), INPUTS, 1.0, solver(result()), CONFIG)
    # 0.45 s later: plan step floor(0.45 / 0.2) = 2
    state, cmd = longitudinal_step(state, INPUTS, 1.45, solver(bad), CONFIG)
    assert cmd.fallback and cmd.status == status
    assert (cmd.traction, cmd.brake) == (20.0, -2.0)
    _, cmd = longitudinal_step(state, INPUTS, 1.0 + CONFIG.plan_hold + 0.01, solver(bad), CONFIG)
    assert cmd.fallback and cmd.traction == 0.0 and cmd.brake < 0


def test_soft_constraint_violation_is_applied_not_a_fallback() -> None:
    _, cmd = longitudinal_step(
        LongState(), INPUTS, 1.0, solver(result(SolverStatus.INFEASIBLE)), CONFIG
    )
    assert not cmd.fallback and cmd.traction == 1000.0 and cmd.status == SolverStatus.INFEASIBLE


def test_forecast_is_resampled_onto_the_mpc_grid() -> None:
    inp = mpc_input(INPUTS, CONFIG)
    grid = CONFIG.dt * np.arange(N + 1)
    assert inp.lead_speed_forecast.shape == (N + 1,)
    assert np.allclose(
        inp.lead_speed_forecast, np.interp(grid, 0.5 * np.arange(24), INPUTS.forecast)
    )  # type: ignore[arg-type]
    constant = mpc_input(replace(INPUTS, forecast=None), CONFIG)
    assert np.all(constant.lead_speed_forecast == INPUTS.lead_speed)


# -- cut-ins: opened gently when the worst case is survivable ------------------------------

FOLLOWING = replace(INPUTS, speed=15.0, lead_speed=15.0, lead_distance=24.0)  # d_min 23 m
D_MIN_15 = CONFIG.model.d_min_standstill + CONFIG.model.time_headway * 15.0


def _gaps_seen(steps: list[LongInputs]) -> tuple[list[float], LongState]:
    solve = solver(result())
    state, now = LongState(), 0.0
    for inputs in steps:
        state, _ = longitudinal_step(state, inputs, now, solve, CONFIG)
        now += CONFIG.mpc_period
    return [inp.gap for inp in solve.seen], state  # type: ignore[attr-defined]


def test_a_cut_in_inside_d_min_is_opened_at_the_recovery_rate() -> None:
    cut_in = replace(FOLLOWING, lead_distance=15.0)  # 8 m short; the worst case needs ~13 m
    gaps, state = _gaps_seen([FOLLOWING, *[cut_in] * 11])
    assert gaps[0] == pytest.approx(24.0)  # nothing to relieve before
    assert gaps[1] == pytest.approx(D_MIN_15)  # the MPC sees no violation: no emergency
    # ... and the relief shrinks by cut_in_recovery per second: the real gap must open.
    assert gaps[11] == pytest.approx(D_MIN_15 - 10 * CONFIG.cut_in_recovery * CONFIG.mpc_period)
    assert state.relief == pytest.approx(D_MIN_15 - 15.0 - 1.0 * CONFIG.cut_in_recovery)


def test_no_relief_when_the_worst_case_is_not_survivable() -> None:
    close = replace(FOLLOWING, lead_distance=10.0)  # a full stop of the lead needs ~13 m
    gaps, state = _gaps_seen([FOLLOWING, close])
    assert gaps[1] == pytest.approx(10.0) and state.relief == 0.0
    slower = replace(FOLLOWING, lead_distance=18.0, lead_speed=8.0)  # closing at 7 m/s
    gaps, state = _gaps_seen([FOLLOWING, slower])
    assert gaps[1] == pytest.approx(18.0) and state.relief == 0.0


def test_a_gap_the_ego_closed_itself_gets_no_relief() -> None:
    steps = [replace(FOLLOWING, lead_distance=24.0 - 1.0 * k) for k in range(8)]  # 1 m a step
    gaps, state = _gaps_seen(steps)
    assert gaps == pytest.approx([s.lead_distance for s in steps]) and state.relief == 0.0


def test_the_relief_never_exceeds_the_deficit_and_ends_with_the_lead() -> None:
    cut_in = replace(FOLLOWING, lead_distance=15.0)
    pulls_away = replace(FOLLOWING, lead_distance=22.0)  # 1 m short only
    gaps, state = _gaps_seen([FOLLOWING, cut_in, pulls_away])
    assert gaps[2] == pytest.approx(D_MIN_15)  # relief cut to the 1 m deficit
    gaps, state = _gaps_seen([FOLLOWING, cut_in, replace(cut_in, lead_present=False)])
    assert state.relief == 0.0 and state.last_gap is None


@pytest.mark.parametrize(
    ("argv", "virtual", "budget"),
    [
        ([], False, LongConfig.solve_budget),
        ([], True, float("inf")),  # no CPU-time deadline where computing takes no time
        (["--solve-budget", "0.02"], True, 0.02),  # unless one is asked for
        (["--solve-budget", "0.02"], False, 0.02),
    ],
)
def test_the_solve_budget_applies_in_real_time_only_unless_given(
    argv: list[str], virtual: bool, budget: float
) -> None:
    parser = argparse.ArgumentParser()
    app.add_arguments(parser)
    args = parser.parse_args([*argv, "--controller", "baseline"])
    args.virtual_time = virtual
    assert app.from_arguments(Matrix.load(), args).config.solve_budget == budget


STOPPED = replace(INPUTS, speed=0.2, lead_distance=6.5, lead_speed=0.0, forecast=np.zeros(24))


@pytest.mark.parametrize(
    ("change", "holding", "held"),
    [
        ({}, False, True),  # slow, close behind a stopped lead: the hold begins
        ({"speed": 0.4}, False, False),  # still rolling
        ({"lead_distance": 8.5}, False, False),  # more than hold_gap beyond d0: close up first
        ({"lead_speed": 0.4}, False, False),  # the lead is still rolling
        ({"lead_speed": 0.4}, True, True),  # ... but a held ego waits for it to drive off
        ({"lead_speed": 0.6}, True, False),  # it drives off
        ({"lead_present": False}, True, False),  # it is gone
        ({"speed": 3.0, "lead_distance": 30.0}, True, True),  # held: released only by the lead
    ],
)
def test_standstill_hold_begins_behind_a_stopped_lead_and_ends_when_it_drives_off(
    change: dict[str, float], holding: bool, held: bool
) -> None:
    assert standstill_hold(holding, replace(STOPPED, **change), CONFIG) is held


def test_while_held_the_mpc_solves_but_its_command_is_the_hold() -> None:
    solve = solver(result())
    state, command = longitudinal_step(LongState(), STOPPED, 1.0, solve, CONFIG)
    assert state.holding and len(solve.seen) == 1  # type: ignore[attr-defined]  # solved all the same
    assert command.traction == 0.0 and command.brake == -CONFIG.hold_decel * CONFIG.mass
    assert not command.fallback and command.status == SolverStatus.OK
    trouble = solver(result(SolverStatus.MAX_ITER))  # solver trouble: still held
    _, command = longitudinal_step(state, STOPPED, 1.1, trouble, CONFIG)
    assert command.traction == 0.0 and command.brake == -CONFIG.hold_decel * CONFIG.mass
    moving = replace(STOPPED, lead_speed=2.0, forecast=np.full(24, 2.0))
    state, command = longitudinal_step(state, moving, 1.2, solver(result()), CONFIG)
    assert not state.holding and command.traction == 1000.0  # the MPC's own command again


# --- steady following behind a noisy radar track (tests/urban_sim.py, the real plant) ------


@pytest.mark.parametrize(
    ("tuning", "smooth"),
    [
        ({}, True),
        ({"gap_rows_from": 0.2}, False),
        ({"weight_force_rate": 0.05}, False),
    ],
    ids=["default", "gap-rows-from-0.2s", "force-rate-0.05"],
)
def test_steady_following_holds_traction_despite_radar_noise(
    tuning: dict[str, float], smooth: bool
) -> None:
    """At 25 m/s behind a steady lead, the lead's distance and speed as the EPC sends them
    (7 mm and 0.05 m/s of noise; EPC_Lead's speed steps by 0.02 m/s rms in the catalogue's
    curve, with dips of 0.1 m/s): the traction request stays on with the default tuning.
    Either half of issue 15's fix undone (the gap rows from 0.2 s ahead, the force-rate
    weight at 0.05) and the first input chases the noise: 9-33 switches a minute."""
    config = LongConfig()
    config = replace(config, model=replace(config.model, **tuning))
    world = World(
        speed=25.0,
        desired_speed=30.0,
        duration=90.0,
        lead=Lead(gap=40.0, speed=25.0),
        lead_noise=(0.007, 0.05),
        noise_seed=1,
    )
    run = simulate(world, config=config)
    t, traction = run.array("t"), run.array("traction")
    switches = traction_switches_per_minute(t, traction, since=30.0)
    margin = run.array("gap") - (5.0 + 1.2 * run.array("speed"))
    print(f"{tuning or 'default'}: {switches:.1f} switches/min, "
          f"worst d_min margin {margin[t > 30].min():+.3f} m")  # fmt: skip
    if smooth:
        assert switches <= MAX_TRACTION_SWITCHES_PER_MIN
        assert margin[t > 30].min() > -0.1  # d_min kept to within the noise
    else:
        assert switches > 2 * MAX_TRACTION_SWITCHES_PER_MIN


def _braking(force: float) -> MpcResult:
    return replace(result(), traction_force=0.0, brake_force=force)


def test_braking_builds_up_at_the_jerk_limit_unless_that_would_not_stop_in_time() -> None:
    """A stopped car comes into range 145 m ahead at 20 m/s and the plan brakes at -7.2 kN at
    once: the command builds up at the MAB's jerk limit instead (ISO 15622's negative jerk),
    period by period. The same plan 40 m behind it goes through: a limited onset could not
    stop in time there."""
    stopped = replace(INPUTS, wheel_force=0.0, lead_distance=145.0, lead_speed=0.0,
                      forecast=np.zeros(24))  # fmt: skip
    state, first = longitudinal_step(LongState(), stopped, 1.0, solver(_braking(0.0)), CONFIG)
    assert not first.onset_limited and first.brake == 0.0
    step = CONFIG.mass * 2.0 * CONFIG.mpc_period  # 2 m/s³ at 20 m/s, over one period
    brakes = []
    for k in range(1, 4):
        state, cmd = longitudinal_step(
            state, stopped, 1.0 + k * CONFIG.mpc_period, solver(_braking(-7200.0)), CONFIG
        )
        assert cmd.onset_limited and not cmd.fallback
        brakes.append(cmd.brake)
    assert brakes == pytest.approx([-step, -2 * step, -3 * step])
    close = replace(stopped, lead_distance=40.0)
    _state, cmd = longitudinal_step(
        replace(state, last_force=0.0), close, 1.5, solver(_braking(-7200.0)), CONFIG
    )
    assert cmd.brake == -7200.0 and not cmd.onset_limited
