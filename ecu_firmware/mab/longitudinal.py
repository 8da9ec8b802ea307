"""The MAB's longitudinal function: eco-ACC MPC with a documented safe fallback.

Every ``mpc_period`` the MPC is solved from decoded CAN inputs; its first input is held
(and sent every 20 ms) until the next solve. One period is two pure halves, :func:`prepare`
(the fallback, or the problem to solve) and :func:`take_up` (the command from the solve), so
that the solve itself can run as the MAB's own 100 ms task (:mod:`ecu_firmware.mab.mpc_task`).

Fallback (FallbackActive = 1), by cause:
- *stale or invalid inputs* (PLANT_VehicleState, EPC_Lead or EPC_RoutePlan timed out): the
  MPC is not run (SolverStatus not_run) and the command is the **bounded deceleration**
  — no traction, braking at ``fallback_decel`` (2 m/s² by default) — until inputs return.
- *solver trouble* (error or iteration limit, or a solve longer than ``solve_budget``): the
  **shifted previous plan** is followed while it is younger than ``plan_hold`` (the plan
  was feasible when made, so its inputs remain the best guess); after that the bounded
  deceleration.
- *lost traffic light* with a red coming: see :mod:`ecu_firmware.mab.traffic_light`.
A solution that had to violate soft constraints (status infeasible: e.g. a lead too close to
stop behind in the worst case) is applied as it is — it is the least-violating plan,
typically full braking. The function never raises on a solver error; the node keeps sending
on schedule.

Cut-ins: a vehicle that changes into the ego's lane inside d_min is not braked for as an
emergency when the ego could still stop behind it in the worst case (the lead braking fully
now, see :func:`worst_case_stopping_gap`). As a production ACC does, the gap is opened
gently instead: the MPC is given the gap plus a *relief* equal to the deficit under d_min at
the cut-in, and the relief shrinks by ``cut_in_recovery`` (m/s) every period, so the plan
opens the real gap at that relative speed — by coasting or regeneration, not the friction
brakes. A cut-in is the gap shrinking by more than ``cut_in_jump`` in one period (a 30 m/s
closing speed: no followed lead does that). The relief is dropped at once whenever the
worst case is no longer survivable. Measured with SUMO traffic (urban seed 1, virtual time,
5 cut-ins): friction braking 129.5 → 0.8 kJ, energy 153.4 → 136.6 Wh/km, the smallest
margin to d_min behind moving traffic −0.36 → −0.26 m.

Standstill hold (ISO 22179 FSRA: stop behind a stopped target and stay stopped): once the ego
is slower than ``hold_speed`` behind a lead slower than that, within ``hold_gap`` of d0, the
command is traction 0 and a braking force of ``hold_decel`` until the lead drives off faster
than ``hold_release_speed`` or is gone. The MPC keeps solving (its status, plan and warm start
stay current) but its command is not applied. Without it the MPC crept towards d0 at ~0.1 m/s
(its speed cost pulls towards v_des, d0 is a soft row): "stops behind the lead" failed in
the catalogue's fsra_stop_and_go (0.11 m/s against 0.1).

Worst-case lead (no V2V, the paper's urban assumption "the front vehicle can fully
decelerate at any moment until it reaches a full stop"): when EPC_Lead comes from radar
alone, the gap given to the MPC is shortened by :func:`worst_case_gap_margin`, the amount by
which the MPC's d_min rule falls short of what a full stop of the lead at
``lead_worst_decel`` needs (the ego braking at ``worst_case_ego_decel`` after
``worst_case_reaction``). It is zero while following at the lead's speed (d_min's 1.2 s
headway covers a lead stopping at 6 m/s² with margin) and grows with the closing speed,
so the ego closes in on slower traffic earlier, by coasting. Why not the worst-case
*forecast* (EPC ``--worst-case-decel``, the lead braking now): the MPC then plans a full
stop behind every lead in every horizon, prices that hypothetical braking, and its coasting
set (lead at its last forecast speed, 0) asks for a gap of v²/(2·0.1 m/s²); in closed loop
behind a lead at a steady 15 m/s, 30 m ahead, the ego braked at up to F_min down to 6.7 m/s
and fell back until the radar lost the lead at 150 m (friction brake energy 20 % of the
traction energy), where the worst-case gap simply follows. Both are run in
``tests/test_urban_closed_loop.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from ecu_firmware.eco_acc.model import MpcParams
from ecu_firmware.eco_acc.mpc import MpcInput, MpcResult, SolverStatus
from ecu_firmware.mab.eco_speed import (
    EcoSpeedConfig,
    GlideMode,
    GreenWaveRange,
    coast_limited,
    eco_cruise,
    green_wave_reference,
    pulse_and_glide,
)
from ecu_firmware.mab.jerk_limit import JerkLimit, emergency, limit_onset
from ecu_firmware.mab.traffic_light import (
    LightMemory,
    LightMessage,
    lost_light_decel,
    red_light_input,
    remember,
)

NOT_RUN = 5  # MAB_MpcStatus.SolverStatus value table
OVERRUN = 4
# "infeasible" means the soft constraints had to be violated: the solution is still the
# least-violating plan (e.g. full braking for a cut-in inside d_min) and must be applied.
USABLE = (SolverStatus.OK, SolverStatus.INFEASIBLE)


@dataclass(frozen=True)
class LongConfig:
    mpc_period: float = 0.1  # s between solves
    dt: float = 0.2  # s, MPC sampling time
    horizon: int = 50
    solve_budget: float = 0.05  # s; a slower solve is an overrun
    plan_hold: float = 1.0  # s a previous plan may be followed after a solver failure
    fallback_decel: float = 2.0  # m/s²
    mass: float = 1900.0  # kg, the MPC model's mass, to turn decel into force
    stop_line_margin: float = 1.0  # m short of the real stop line (traffic_light.py)
    lead_worst_decel: float = 6.0  # m/s², radar-only lead's assumed full braking (0: off)
    worst_case_ego_decel: float = 5.0  # m/s², the ego's braking in that case (< F_min / m)
    worst_case_reaction: float = 0.5  # s: sensing, EPC, MAB, actuator dead time and lag
    cut_in_jump: float = 3.0  # m the gap shrinks in one period when a vehicle cuts in
    cut_in_recovery: float = 0.5  # m/s at which the ego opens the gap after a cut-in
    cut_in_floor: float = 2.0  # m kept beyond the worst-case stop for the relief to apply
    hold_speed: float = 0.3  # m/s: slower than this behind a lead this slow, the hold begins
    hold_gap: float = 3.0  # m beyond d0 within which the hold begins
    hold_release_speed: float = 0.5  # m/s of the lead that ends the hold
    hold_decel: float = 1.5  # m/s² of braking force while held (a 10 % grade needs ~1 m/s²)
    model: MpcParams = field(default_factory=MpcParams)  # d_min rule, stopping distance
    jerk: JerkLimit = field(default_factory=JerkLimit)  # negative-jerk limit (jerk_limit.py)
    eco: EcoSpeedConfig = field(default_factory=EcoSpeedConfig)  # green wave, pulse and glide


@dataclass(frozen=True)
class LongInputs:
    speed: float | None  # None: PLANT_VehicleState stale
    wheel_force: float
    lead_message_fresh: bool
    lead_present: bool
    lead_distance: float
    lead_speed: float
    forecast: np.ndarray | None  # lead speeds at k * forecast_spacing
    forecast_spacing: float
    desired_speed: float | None  # None: EPC_RoutePlan stale
    light: LightMessage | None = None  # None: EPC_TrafficLight stale or never received
    lead_radar_only: bool = False  # EPC_Lead.Source radar: no V2V, assume the worst case
    green_wave: GreenWaveRange | None = None  # EPC_RoutePlan.GreenWaveMin / Max (eco only)
    cloud_speed: float | None = None  # EPC_CloudPlan.PlanSpeed when valid (eco only)


@dataclass(frozen=True)
class Plan:
    time: float
    traction: np.ndarray
    brake: np.ndarray


@dataclass(frozen=True)
class LongCommand:
    traction: float
    brake: float
    fallback: bool
    status: int
    iterations: int
    solve_time: float  # s
    onset_limited: bool = False  # the negative-jerk limit raised this command's force


@dataclass(frozen=True)
class LongState:
    plan: Plan | None = None
    light: LightMemory | None = None
    glide: GlideMode = GlideMode.OFF
    relief: float = 0.0  # m added to the gap after a cut-in (see the module docstring)
    last_gap: float | None = None  # measured lead distance at the previous period
    holding: bool = False  # standstill hold behind a stopped lead (see the module docstring)
    # The negative-jerk limit (ecu_firmware.mab.jerk_limit): the last command's total force
    # and time, and whether this period's braking may build up freely (collision avoidance).
    last_force: float | None = None
    last_command_at: float = -math.inf
    onset_free: bool = False
    speed: float = 0.0  # m/s, at this period's prepare


Solver = Callable[[MpcInput], MpcResult]


def worst_case_stopping_gap(speed: float, lead_speed: float, config: LongConfig) -> float:
    """Metres the ego needs to stop behind a lead that brakes fully now (``lead_worst_decel``),
    braking itself at ``worst_case_ego_decel`` after ``worst_case_reaction``."""
    v, v_lead = max(speed, 0.0), max(lead_speed, 0.0)
    lead_stop = v_lead * v_lead / (2.0 * config.lead_worst_decel)
    return config.worst_case_reaction * v + v * v / (2.0 * config.worst_case_ego_decel) - lead_stop


def worst_case_gap_margin(speed: float, lead_speed: float, config: LongConfig) -> float:
    """Metres by which d_min = d0 + t_h v falls short of surviving a full stop of the lead
    (see the module docstring); 0 when it does not."""
    if config.lead_worst_decel <= 0.0:
        return 0.0
    needed = worst_case_stopping_gap(speed, lead_speed, config)
    return max(0.0, needed - config.model.time_headway * max(speed, 0.0))


def cut_in_relief(
    state: LongState, inp: MpcInput, inputs: LongInputs, config: LongConfig
) -> tuple[LongState, MpcInput]:
    """The MPC input with a cut-in's relief added to the gap (see the module docstring)."""
    if not inputs.lead_present:
        return replace(state, relief=0.0, last_gap=None), inp
    d_min = config.model.d_min_standstill + config.model.time_headway * inp.speed
    deficit = d_min - inp.gap
    cut_in = (
        state.last_gap is not None and state.last_gap - inputs.lead_distance > config.cut_in_jump
    )
    relief = deficit if cut_in else state.relief - config.cut_in_recovery * config.mpc_period
    survivable = config.lead_worst_decel > 0.0 and inputs.lead_distance >= (
        worst_case_stopping_gap(inp.speed, inputs.lead_speed, config) + config.cut_in_floor
    )
    relief = max(0.0, min(relief, deficit)) if survivable else 0.0
    state = replace(state, relief=relief, last_gap=inputs.lead_distance)
    return state, replace(inp, gap=inp.gap + relief) if relief > 0.0 else inp


def mpc_input(inputs: LongInputs, config: LongConfig) -> MpcInput:
    """Decoded CAN inputs → the MPC's problem data (lead forecast on the MPC grid, the
    worst-case gap for a radar-only lead, the stop line)."""
    assert inputs.speed is not None and inputs.desired_speed is not None
    grid = config.dt * np.arange(config.horizon + 1)
    if inputs.forecast is not None and inputs.forecast_spacing > 0:
        source = inputs.forecast_spacing * np.arange(len(inputs.forecast))
        forecast = np.interp(grid, source, inputs.forecast)  # holds the last point beyond
    else:
        forecast = np.full(len(grid), inputs.lead_speed)
    gap = inputs.lead_distance
    if inputs.lead_present and inputs.lead_radar_only:
        gap -= worst_case_gap_margin(inputs.speed, inputs.lead_speed, config)
    return MpcInput(
        gap=gap,
        speed=inputs.speed,
        wheel_force=inputs.wheel_force,
        lead_present=inputs.lead_present,
        lead_speed_forecast=forecast,
        desired_speed=inputs.desired_speed,
        red_light=red_light_input(
            inputs.light, inputs.speed, margin=config.stop_line_margin, params=config.model
        ),
    )


def eco_reference(
    state: LongState, inp: MpcInput, inputs: LongInputs, config: LongConfig
) -> tuple[LongState, MpcInput]:
    """The MPC input with the eco reference speed: the cloud plan's speed where there is one,
    else the eco cruise, then the green-wave advisory, then pulse and glide on a free road
    (:mod:`ecu_firmware.mab.eco_speed`)."""
    if inputs.cloud_speed is not None and config.eco.cloud_plan:
        cruise = min(inputs.cloud_speed, inp.desired_speed)
    else:
        cruise = eco_cruise(inputs.green_wave, inp.desired_speed, config.eco)
    reference = green_wave_reference(inputs.green_wave, cruise, config.eco)
    headway = config.model.d_min_standstill + config.eco.free_headway * inp.speed
    free = inp.red_light is None and not (inputs.lead_present and inputs.lead_distance < headway)
    mode, desired = pulse_and_glide(
        state.glide,
        speed=inp.speed,
        reference=reference,
        free=free,
        pace=inputs.green_wave.min_speed if inputs.green_wave is not None else 0.0,
        config=config.eco,
    )
    desired = coast_limited(desired, inp.speed, config.eco)
    return replace(state, glide=mode), replace(inp, desired_speed=desired)


def inputs_stale(inputs: LongInputs) -> bool:
    """PLANT_VehicleState, EPC_Lead or EPC_RoutePlan timed out."""
    return inputs.speed is None or not inputs.lead_message_fresh or inputs.desired_speed is None


def bounded_deceleration(config: LongConfig) -> tuple[float, float]:
    return 0.0, -config.fallback_decel * config.mass


def standstill_command(config: LongConfig) -> tuple[float, float]:
    """The standstill hold's command: no traction, ``hold_decel`` of braking force."""
    return 0.0, -config.hold_decel * config.mass


def track_light(
    state: LongState, inputs: LongInputs, now: float, config: LongConfig
) -> tuple[LongState, LongCommand | None]:
    """Remembers a fresh EPC_TrafficLight; the lost-light fallback command when a red was
    coming and the message is gone (see :mod:`ecu_firmware.mab.traffic_light`)."""
    assert inputs.speed is not None
    light = remember(state.light, inputs.light, now, inputs.speed, config.model)
    state = replace(state, light=light)
    if inputs.light is not None or light is None or not light.constrained:
        return state, None
    decel = lost_light_decel(
        light,
        now,
        inputs.speed,
        margin=config.stop_line_margin,
        floor=config.fallback_decel,
        cap=-config.model.brake_min / config.mass,
    )
    return replace(state, plan=None), LongCommand(0.0, -decel * config.mass, True, NOT_RUN, 0, 0.0)


def prepare(
    state: LongState, inputs: LongInputs, now: float, config: LongConfig
) -> tuple[LongState, LongCommand | MpcInput]:
    """The first half of one MPC period: the fallback command when no solve is needed (stale
    inputs, a lost traffic light), else the problem to solve (see the module docstring)."""
    if inputs_stale(inputs):
        traction, brake = bounded_deceleration(config)
        return LongState(None, state.light), LongCommand(traction, brake, True, NOT_RUN, 0, 0.0)
    state, lost_light = track_light(state, inputs, now, config)
    if lost_light is not None:
        return replace(state, glide=GlideMode.OFF), lost_light
    state, inp = cut_in_relief(state, mpc_input(inputs, config), inputs, config)
    state = replace(
        state,
        holding=standstill_hold(state.holding, inputs, config),
        onset_free=onset_free(inputs, inp, config),
        speed=inp.speed,
    )
    return eco_reference(state, inp, inputs, config)


def onset_free(inputs: LongInputs, inp: MpcInput, config: LongConfig) -> bool:
    """Whether braking may build up faster than the negative-jerk limit this period: when a
    limited onset could not stop the ego short of the lead's d0 or of a red light's stop
    line (see :mod:`ecu_firmware.mab.jerk_limit`)."""
    assert inputs.speed is not None
    decel = max(0.0, -inputs.wheel_force / config.mass)
    checks = []
    if inputs.lead_present:
        room = inputs.lead_distance - config.model.d_min_standstill
        checks.append((inputs.speed - inputs.lead_speed, room))
    if inp.red_light is not None:
        checks.append((inputs.speed, inp.red_light.distance_to_stop_line))
    return any(
        emergency(speed=inputs.speed, closing=closing, decel=decel, room=room, limit=config.jerk)
        for closing, room in checks
    )


def _limited(
    state: LongState, traction: float, brake: float, now: float, config: LongConfig
) -> tuple[float, float, bool]:
    """The command after the negative-jerk limit, and whether the limit changed it."""
    if state.last_force is None or state.onset_free or not config.jerk.enabled:
        return traction, brake, False
    force = traction + brake
    limited = limit_onset(
        force,
        state.last_force,
        now - state.last_command_at,
        speed=state.speed,
        mass=config.mass,
        limit=config.jerk,
    )
    if limited == force:
        return traction, brake, False
    return max(limited, 0.0), min(limited, 0.0), True


def standstill_hold(holding: bool, inputs: LongInputs, config: LongConfig) -> bool:
    """Whether the standstill hold is on this period (see the module docstring)."""
    assert inputs.speed is not None
    if not inputs.lead_present or inputs.lead_speed > config.hold_release_speed:
        return False
    if holding:
        return True
    return (
        inputs.speed < config.hold_speed
        and inputs.lead_speed < config.hold_speed
        and inputs.lead_distance < config.model.d_min_standstill + config.hold_gap
    )


def take_up(
    state: LongState, result: MpcResult, released: float, now: float, config: LongConfig
) -> tuple[LongState, LongCommand]:
    """The second half: the command from a solve of the problem posed at ``released``,
    taken up at ``now`` (later when the MPC task's result came after its release's step,
    see :mod:`ecu_firmware.mab.mpc_task`): the plan's input for ``now``, or the fallback
    on solver trouble (see the module docstring)."""
    overrun = result.solve_time > config.solve_budget
    if result.status in USABLE and not overrun:
        plan = Plan(released, result.traction_plan, result.brake_plan)
        traction, brake = result.traction_force, result.brake_force
        if now > released:
            traction, brake = _planned_input(plan, now, config)
        limited = False
        if state.holding:
            traction, brake = standstill_command(config)
        else:
            traction, brake, limited = _limited(state, traction, brake, now, config)
        command = LongCommand(
            traction, brake, False, int(result.status), result.iterations, result.solve_time,
            onset_limited=limited,
        )  # fmt: skip
        return _commanded(replace(state, plan=plan), command, now), command
    status = OVERRUN if overrun else int(result.status)
    traction, brake = plan_hold_command(state, now, config)
    if state.holding:  # standing behind a stopped lead: stay stopped whatever the plan said
        traction, brake = standstill_command(config)
    command = LongCommand(traction, brake, True, status, result.iterations, result.solve_time)
    return _commanded(state, command, now), command


def _commanded(state: LongState, command: LongCommand, now: float) -> LongState:
    """Remembers the command for the next period's negative-jerk limit."""
    return replace(state, last_force=command.traction + command.brake, last_command_at=now)


def _planned_input(plan: Plan, now: float, config: LongConfig) -> tuple[float, float]:
    k = min(math.floor((now - plan.time) / config.dt), len(plan.traction) - 1)
    return float(plan.traction[k]), float(plan.brake[k])


def plan_hold_command(state: LongState, now: float, config: LongConfig) -> tuple[float, float]:
    """The fallback on solver trouble: the shifted previous plan while it is younger than
    ``plan_hold``, after that the bounded deceleration."""
    if state.plan is not None and now - state.plan.time < config.plan_hold:
        return _planned_input(state.plan, now, config)
    return bounded_deceleration(config)


def longitudinal_step(
    state: LongState, inputs: LongInputs, now: float, solve: Solver, config: LongConfig
) -> tuple[LongState, LongCommand]:
    """One MPC period with the solve inside it: prepare, solve, take up at once."""
    state, todo = prepare(state, inputs, now, config)
    if isinstance(todo, LongCommand):
        return state, todo
    return take_up(state, solve(todo), now, now, config)
