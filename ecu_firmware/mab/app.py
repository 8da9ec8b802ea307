"""The MAB node: decode → (longitudinal every 0.1 s, lane keeping every 20 ms) → encode.

``--controller eco`` (default): the eco-ACC MPC (:mod:`.longitudinal`), with the next stop
line from EPC_TrafficLight (:mod:`.traffic_light`). ``--controller baseline``: the
conventional IDM ACC the eco-ACC is compared with (:mod:`.baseline`); no MPC is built.
Both send the same messages from the same CAN inputs.
"""

from __future__ import annotations

import argparse
import math
import resource
import time
from dataclasses import replace

import numpy as np

from canloop.argtypes import positive_float
from canloop.com.forecast import decode_forecast
from canloop.com.matrix import Matrix
from canloop.com.node import Outputs
from canloop.com.rx import Receiver
from canloop.stats import median, percentile
from ecu_firmware.eco_acc.mpc import EcoAccMpc, MpcInput, MpcResult
from ecu_firmware.eco_acc.problem import SolverStatus
from ecu_firmware.mab.baseline import IdmParams, baseline_step
from ecu_firmware.mab.eco_speed import GreenWaveRange
from ecu_firmware.mab.lane_keeping import LaneGains, LaneMeasurement, LaneState, lane_keeping_step
from ecu_firmware.mab.longitudinal import (
    OVERRUN,
    LongCommand,
    LongConfig,
    LongInputs,
    LongState,
    bounded_deceleration,
    plan_hold_command,
    prepare,
    take_up,
)
from ecu_firmware.mab.mpc_task import MpcTask
from ecu_firmware.mab.plausibility import InputSupervisor
from ecu_firmware.mab.traffic_light import LightMessage

CONTROLLERS = ("eco", "baseline")
LEAD_SOURCE_RADAR = 1  # EPC_Lead.Source value table: radar alone, no V2V


def decode_light(rx: Receiver, now: float) -> LightMessage | None:
    """A fresh EPC_TrafficLight, or None (timed out or never received)."""
    snap = rx.latest("EPC_TrafficLight")
    if snap is None or not rx.valid("EPC_TrafficLight", now):
        return None
    s = snap.signals
    return LightMessage(bool(s["Valid"]), s["Distance"], s["RedStart"], s["RedEnd"])


def decode_cloud_speed(rx: Receiver, now: float) -> float | None:
    """EPC_CloudPlan's PlanSpeed when the message is fresh and says Valid, else None (the
    on-board eco cruise then)."""
    snap = rx.latest("EPC_CloudPlan")
    if snap is None or not rx.valid("EPC_CloudPlan", now) or not snap.signals["Valid"]:
        return None
    return float(snap.signals["PlanSpeed"])


def decode_speed(rx: Receiver) -> float:
    """The last reported speed for the lane keeper's gain schedule (0 before the first:
    the unscheduled gains, as at standstill). Stale is still the best estimate of speed."""
    state = rx.latest("PLANT_VehicleState")
    return float(state.signals["VehicleSpeed"]) if state is not None else 0.0


def decode_long_inputs(rx: Receiver, now: float, forecast_frames: int) -> LongInputs:
    state = rx.latest("PLANT_VehicleState")
    state_ok = state is not None and rx.valid("PLANT_VehicleState", now)
    lead = rx.latest("EPC_Lead")
    lead_ok = lead is not None and rx.valid("EPC_Lead", now)
    plan = rx.latest("EPC_RoutePlan")
    plan_ok = plan is not None and rx.valid("EPC_RoutePlan", now)
    forecast = decode_forecast(rx, "EPC_LeadForecast", forecast_frames, now)
    lead_signals = lead.signals if lead is not None else {}
    return LongInputs(
        speed=state.signals["VehicleSpeed"] if state is not None and state_ok else None,
        wheel_force=state.signals["WheelForce"] if state is not None and state_ok else 0.0,
        lead_message_fresh=lead_ok,
        lead_present=bool(lead_ok and lead_signals.get("Valid", 0)),
        lead_distance=float(lead_signals.get("Distance", 150.0)),
        lead_speed=float(lead_signals.get("Speed", 0.0)),
        forecast=forecast[0] if forecast else None,
        forecast_spacing=forecast[1] if forecast else 0.0,
        desired_speed=plan.signals["DesiredSpeed"] if plan is not None and plan_ok else None,
        light=decode_light(rx, now),
        lead_radar_only=int(lead_signals.get("Source", 0)) == LEAD_SOURCE_RADAR,
        green_wave=(
            GreenWaveRange(plan.signals["GreenWaveMin"], plan.signals["GreenWaveMax"])
            if plan is not None and plan_ok
            else None
        ),
        cloud_speed=decode_cloud_speed(rx, now),
    )


def decode_lane(rx: Receiver, now: float) -> LaneMeasurement | None:
    lane = rx.latest("ENV_LaneDetection")
    if lane is None or not rx.valid("ENV_LaneDetection", now):
        return None
    s = lane.signals
    return LaneMeasurement(s["LateralOffset"], s["HeadingError"], s["Curvature"], int(s["Quality"]))


def encode(command: LongCommand, steer: float, *, publish_solve_time: bool = True) -> Outputs:
    return {
        "MAB_LongCmd": {"TractionForceReq": command.traction, "BrakeForceReq": command.brake},
        "MAB_SteerCmd": {"SteerAngleReq": steer},
        "MAB_MpcStatus": {
            "SolveTime": command.solve_time * 1e3 if publish_solve_time else 0.0,
            "SolverStatus": float(command.status),
            "Iterations": float(min(command.iterations, 255)),
            "FallbackActive": float(command.fallback),
        },
    }


def _involuntary_switches() -> int:
    """How often the OS has taken the core from this thread so far (Linux; 0 elsewhere)."""
    if not hasattr(resource, "RUSAGE_THREAD"):
        return 0
    return resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw


class MabApp:
    period = 0.02  # lane keeping and command refresh; the MPC runs every LongConfig.mpc_period

    def __init__(
        self,
        matrix: Matrix,
        config: LongConfig | None = None,
        gains: LaneGains | None = None,
        *,
        controller: str = "eco",
        publish_solve_time: bool = True,
        threaded_mpc: bool = False,
    ) -> None:
        """``threaded_mpc``: the MPC as its own task on a worker thread (real time); else
        solved inside the 20 ms step (virtual time, unit tests): see
        :mod:`ecu_firmware.mab.mpc_task`."""
        if controller not in CONTROLLERS:
            raise ValueError(f"--controller must be one of {CONTROLLERS}, got {controller!r}")
        # In virtual time the trace must be reproducible byte for byte, so the measured
        # CPU time stays off the bus (SolveTime 0) and goes to stats() instead.
        self.publish_solve_time = publish_solve_time
        self.solve_times: list[float] = []
        self.solve_preempted: list[bool] = []  # an involuntary context switch during the solve
        self.config = config or LongConfig()
        self.gains = gains or LaneGains()
        self.controller = controller
        self.idm = IdmParams(model=self.config.model)
        # The MPC is built once (warm-started from call to call), and only if it is used.
        self.mpc = EcoAccMpc(self.config.model) if controller == "eco" else None
        self.mpc_task = MpcTask(
            self._timed_solve, threaded=threaded_mpc, take_up_wait=self.period / 2
        )
        self._released: tuple[LongState, float] | None = None  # the pending solve's
        self.hung_fallbacks = 0  # MPC periods that fell back because a solve never ended
        self.onset_limited = 0  # MPC commands the negative-jerk limit raised (jerk_limit.py)
        self.forecast_frames = len(matrix.get("EPC_LeadForecast").mux_values)
        self.long_state = LongState()
        self.supervisor = InputSupervisor()  # plausibility of the inputs (docs/safe_states.md)
        self.lane_state = LaneState()
        traction, brake = bounded_deceleration(self.config)
        self.command = LongCommand(traction, brake, True, 5, 0, 0.0)  # until the first solve
        self.next_mpc = -np.inf
        # Calibratable over UDS (WriteDataByIdentifier, dbc/diag/mab.toml): read each step.
        self.calibration = {"time_headway": self.config.model.time_headway}
        self._lead_events_seen = 0

    def _apply_calibration(self) -> None:
        """A new time gap from the tester: the d_min rule, the fallback and the MPC's
        constraint all take it from the model parameters, so the solver is rebuilt with
        them (its handle is made from the parameters; the compiled library stays)."""
        gap = self.calibration["time_headway"]
        if gap == self.config.model.time_headway or self.mpc_task.pending:
            return  # while a solve runs on the old solver, the new one waits a step
        model = replace(self.config.model, time_headway=gap)
        self.config = replace(self.config, model=model)
        self.idm = IdmParams(model=model)
        if self.mpc is not None:
            self.mpc = EcoAccMpc(model)

    def diagnostic_checks(self, now: float) -> dict[str, bool]:
        """This cycle's results of the MAB's own monitors, for its fault memory
        (dbc/diag/mab.toml): True = failed. The solver's only where the MPC runs."""
        lead_events = sum(n for reason, n in self.supervisor.events.items() if "lead" in reason)
        checks = {
            "fallback": bool(self.command.fallback),
            "plausibility:lead": lead_events > self._lead_events_seen,
        }
        self._lead_events_seen = lead_events
        if self.mpc is not None:
            checks["solver_overrun"] = self.command.status == SolverStatus.OVERRUN
            checks["solver_failure"] = self.command.status == SolverStatus.ERROR
        return checks

    def reset(self) -> None:
        """ECUReset: the application starts again (the calibration, like NVRAM, stays)."""
        self.mpc_task.wait()  # the solver is not reset under a running solve
        self._released = None
        if self.mpc is not None:
            self.mpc.reset()
        self.long_state = LongState()
        self.supervisor = InputSupervisor()
        self.lane_state = LaneState()
        traction, brake = bounded_deceleration(self.config)
        self.command = LongCommand(traction, brake, True, 5, 0, 0.0)
        self.next_mpc = -np.inf

    def _timed_solve(self, inp: MpcInput) -> MpcResult:
        """The solve with its *CPU* time as ``solve_time`` (what SolveTime reports and the
        overrun budget checks): on a shared bench PC the wall time also counts the moments
        other processes held the core, which says nothing about the ECU's algorithm."""
        assert self.mpc is not None
        switches = _involuntary_switches()
        started = time.thread_time()
        result = self.mpc.solve(inp)
        elapsed = time.thread_time() - started
        self.solve_times.append(elapsed)
        # Another process took the core mid-solve: its CPU time then also holds the cache
        # refills that process caused. Kept apart, so the figure judged is the algorithm's.
        self.solve_preempted.append(_involuntary_switches() != switches)
        return replace(result, solve_time=elapsed)

    def close(self) -> None:
        """The node's loop has ended (Node._finish): a solve still running ends first, then
        the MPC's thread."""
        self.mpc_task.wait(timeout=1.0)
        self.mpc_task.close()

    def stats(self) -> dict[str, object]:
        """MPC solve CPU time over the run (ms), for the bench summary."""
        implausible = {
            "implausible": self.supervisor.stats(),
            "mpc_task": {**self.mpc_task.stats(), "hung_fallbacks": self.hung_fallbacks},
            "onset_limited_commands": self.onset_limited,
        }
        if not self.solve_times:
            return {"solves": 0, **implausible}
        every = np.asarray(self.solve_times) * 1e3
        preempted = np.asarray(self.solve_preempted, dtype=bool)
        # The figures judged: the solves nothing preempted, while there are enough of them
        # (on a machine so busy that most were, every solve counts rather than a few).
        own = every[~preempted] if (~preempted).sum() >= max(100, every.size // 2) else every
        return {
            **implausible,
            "solves": len(every),
            "solves_preempted": int(preempted.sum()),
            "solve_time_median_ms": median(own),
            "solve_time_p99_ms": percentile(own, 99),
            "solve_time_max_ms": float(own.max()),
            "solve_time_p99_all_ms": percentile(every, 99),
            "solve_time_max_all_ms": float(every.max()),
        }

    def _longitudinal(self, now: float, rx: Receiver) -> None:
        inputs = self.supervisor.supervise(
            rx, decode_long_inputs(rx, now, self.forecast_frames), now
        )
        if self.controller == "eco":
            self._release(inputs, now)
            return
        started = time.thread_time()
        self.long_state, command = baseline_step(
            self.long_state, inputs, now, self.config, self.idm
        )
        self.command = replace(command, solve_time=time.thread_time() - started)

    def _release(self, inputs: LongInputs, now: float) -> None:
        """The 100 ms task's release (see :mod:`ecu_firmware.mab.mpc_task`)."""
        state, todo = prepare(self.long_state, inputs, now, self.config)
        if isinstance(todo, LongCommand):  # a fallback needs no solve, and does not wait
            self.mpc_task.discard()  # nor is a solve of older inputs applied after it
            self._released = None
            self.long_state, self.command = state, todo
            return
        if self.mpc_task.pending:
            self.mpc_task.skip()
            return
        self._released = (state, now)
        result = self.mpc_task.release(todo)
        if result is not None:
            self._take_up(result, now)

    def _take_up(self, result: MpcResult, now: float) -> None:
        assert self._released is not None
        state, released = self._released
        self._released = None
        self.long_state, self.command = take_up(state, result, released, now, self.config)
        self.onset_limited += self.command.onset_limited

    def _follow_the_running_solve(self, now: float) -> None:
        """Between a release and its late result: take the result up once it is there; a
        solve older than ``plan_hold`` is hung, and the command falls back (the shifted
        plan has expired by then: the bounded deceleration)."""
        if self._released is None:
            return
        result = self.mpc_task.poll()
        if result is not None:
            self._take_up(result, now)
            return
        released = self._released[1]
        if now - released >= self.config.plan_hold and not self.command.fallback:
            self.hung_fallbacks += 1
            traction, brake = plan_hold_command(self.long_state, now, self.config)
            self.command = LongCommand(traction, brake, True, OVERRUN, 0, now - released)

    def step(self, now: float, rx: Receiver) -> Outputs:
        self._follow_the_running_solve(now)
        self._apply_calibration()
        if now >= self.next_mpc:
            self.next_mpc = now + self.config.mpc_period
            self._longitudinal(now, rx)
        self.lane_state, steer = lane_keeping_step(
            self.lane_state, decode_lane(rx, now), self.period, self.gains, decode_speed(rx)
        )
        return encode(self.command, steer, publish_solve_time=self.publish_solve_time)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--solve-budget",
        type=positive_float,
        default=None,
        help=f"seconds of CPU time; a slower MPC solve is an overrun (fallback); default "
        f"{LongConfig.solve_budget} s in real time, none in virtual time",
    )
    parser.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="eco",
        help="eco: the eco-ACC MPC (default); baseline: the conventional IDM ACC",
    )


def from_arguments(matrix: Matrix, args: argparse.Namespace) -> MabApp:
    virtual = getattr(args, "virtual_time", False)
    budget = args.solve_budget
    if budget is None:
        # In virtual time computing takes no bus time: a CPU-time deadline is not part of
        # that world, and enforcing it would make the closed loop depend on how busy the
        # host is (one overrun, one fallback, another trace). The solve times are still
        # measured and reported; --solve-budget enforces one anyway.
        budget = math.inf if virtual else LongConfig.solve_budget
    return MabApp(
        matrix,
        LongConfig(solve_budget=budget),
        controller=args.controller,
        publish_solve_time=not virtual,
        threaded_mpc=not virtual,
    )
