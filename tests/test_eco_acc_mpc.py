"""The eco-ACC MPC as pure code: bounds, closed-loop behaviour on its own model, soft
constraints, warm start, the urban red-light extension, and agreement with the ipopt
baseline. Solve time is not asserted here (that is ``make bench``)."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable
from pathlib import Path

import cantools
import casadi as ca
import numpy as np
import pytest
from hypothesis import event, example, given, settings
from hypothesis import strategies as st

from canloop import DEFAULT_DBC
from ecu_firmware.eco_acc import model as m
from ecu_firmware.eco_acc import mpc as mpc_module
from ecu_firmware.eco_acc.model import MpcParams, RedLight
from ecu_firmware.eco_acc.mpc import EcoAccMpc, MpcInput, MpcResult, SolverStatus
from ecu_firmware.eco_acc.problem import SLACK_REPORT_TOL
from ecu_firmware.eco_acc.reference import ReferenceMpc

PARAMS = MpcParams()
N = PARAMS.horizon
PERIOD = PARAMS.call_period
FIRST_INPUT_TOL = 50.0  # N (0.8 % of F_max): warm vs cold start; one ipopt-backend case


def d_min(speed: float | np.ndarray) -> float | np.ndarray:
    return PARAMS.d_min_standstill + PARAMS.time_headway * speed


def make_input(
    *,
    speed: float,
    gap: float = 0.0,
    lead: float | np.ndarray | None = None,
    force: float = 0.0,
    v_des: float = 25.0,
    red: RedLight | None = None,
) -> MpcInput:
    forecast = np.zeros(N + 1) if lead is None else np.broadcast_to(lead, (N + 1,)).astype(float)
    return MpcInput(
        gap=gap,
        speed=speed,
        wheel_force=force,
        lead_present=lead is not None,
        lead_speed_forecast=forecast,
        desired_speed=v_des,
        red_light=red,
    )


@pytest.fixture(scope="module")
def mpc() -> EcoAccMpc:
    return EcoAccMpc(PARAMS)


@pytest.fixture(scope="module")
def reference() -> ReferenceMpc:
    return ReferenceMpc(PARAMS)


@pytest.fixture(scope="module")
def plant_step() -> Callable[[np.ndarray, np.ndarray, float], np.ndarray]:
    """The MPC's own model, stepped at the call period (no model mismatch)."""
    sim = m.Theta(m.theta_vector(dataclasses.replace(PARAMS, dt=PERIOD)))
    x, u, vp = ca.SX.sym("x", m.NX), ca.SX.sym("u", m.NU), ca.SX.sym("vp")
    f = ca.Function("f", [x, u, vp], [m.discrete_dynamics(x, u, (vp, vp), 0.0, sim)])

    def step(state: np.ndarray, result: np.ndarray, lead_speed: float) -> np.ndarray:
        return np.asarray(f(state, result / m.KN, lead_speed)).ravel()

    return step


@dataclasses.dataclass
class Trace:
    t: np.ndarray
    gap: np.ndarray
    speed: np.ndarray
    traction: np.ndarray
    brake: np.ndarray
    stop_line: np.ndarray
    inputs: list[MpcInput]
    results: list[MpcResult]


def closed_loop(
    mpc: EcoAccMpc,
    step: Callable[[np.ndarray, np.ndarray, float], np.ndarray],
    *,
    speed: float,
    duration: float,
    gap: float = 0.0,
    lead: float | None = None,
    v_des: float = 25.0,
    stop_line: float | None = None,
    red: tuple[float, float] | None = None,
) -> Trace:
    """Runs the MPC every call period on its own model. ``red`` is an absolute window."""
    mpc.reset()
    state = np.array([gap, speed, 0.0, stop_line or 0.0])
    rows: list[tuple[float, ...]] = []
    inputs, results = [], []
    for k in range(round(duration / PERIOD)):
        t = k * PERIOD
        light = None
        if stop_line is not None and red is not None and red[1] > t:
            light = RedLight(state[3], red[0] - t, red[1] - t)
        inp = make_input(
            speed=state[1], gap=state[0], lead=lead, force=state[2] * m.KN, v_des=v_des, red=light
        )
        r = mpc.solve(inp)
        inputs.append(inp)
        results.append(r)
        rows.append((t, state[0], state[1], r.traction_force, r.brake_force, state[3]))
        state = step(state, np.array([r.traction_force, r.brake_force]), lead or 0.0)
    a = np.array(rows)
    return Trace(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], inputs, results)


# --- structure and interface ----------------------------------------------------------


def test_native_backend_is_built_where_a_compiler_exists(mpc: EcoAccMpc) -> None:
    casadi_dir = Path(ca.__file__).parent
    if not (shutil.which("gcc") or shutil.which("cc")) or not list(casadi_dir.glob("libhpipm*")):
        pytest.skip("no C compiler or no HPIPM in this casadi build: ipopt fallback expected")
    assert mpc.backend == "native"


def test_solver_status_values_match_the_dbc_table() -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    assert isinstance(db, cantools.database.can.Database)
    choices = db.get_message_by_name("MAB_MpcStatus").get_signal_by_name("SolverStatus").choices
    assert choices is not None
    table = {int(value): str(name) for value, name in choices.items()}
    assert table == {s.value: s.name.lower() for s in SolverStatus}


def test_red_light_window_selects_the_stages_inside_it() -> None:
    def data(red: RedLight | None) -> m.OcpData:
        return m.make_ocp_data(
            PARAMS,
            gap=0.0,
            speed=10.0,
            wheel_force=0.0,
            lead_present=False,
            lead_speed_forecast=np.zeros(N + 1),
            desired_speed=10.0,
            grade=0.0,
            red_light=red,
        )

    t = PARAMS.dt * np.arange(N + 1)
    inside = data(RedLight(50.0, 2.0, 6.0))
    assert np.array_equal(inside.stop_line_rows, (t >= 2.0 - 1e-9) & (t <= 6.0 + 1e-9))
    assert inside.red_rest == 0.0 and inside.x0[3] == 50.0
    outlasting = data(RedLight(50.0, 0.0, 14.0))
    assert outlasting.stop_line_rows[1:].all() and not outlasting.stop_line_rows[0]
    assert outlasting.red_rest == pytest.approx(14.0 - N * PARAMS.dt)
    # no light, red beyond the horizon, line behind the car, line too close to stop for
    for ignored in (
        None,
        RedLight(50.0, 11.0, 30.0),
        RedLight(-1.0, 0.0, 30.0),
        RedLight(8.0, 0, 9),
    ):
        d = data(ignored)
        assert not d.stop_line_rows.any() and d.red_rest == 0.0


def test_gap_rows_hold_from_gap_rows_from_ahead_and_at_the_end() -> None:
    def rows(lead: bool, params: MpcParams = PARAMS) -> np.ndarray:
        return m.make_ocp_data(
            params,
            gap=30.0,
            speed=20.0,
            wheel_force=0.0,
            lead_present=lead,
            lead_speed_forecast=np.full(params.horizon + 1, 20.0),
            desired_speed=25.0,
            grade=0.0,
            red_light=None,
        ).gap_rows

    t = PARAMS.dt * np.arange(N + 1)
    assert np.array_equal(rows(True), t >= PARAMS.gap_rows_from - 1e-9)
    assert not rows(True)[:5].any() and rows(True)[5:].all()  # 1 s: stages 5..N
    assert not rows(False).any()
    late = dataclasses.replace(PARAMS, gap_rows_from=100.0)  # past the horizon: the end only
    assert np.flatnonzero(rows(True, late)).tolist() == [N]


@pytest.mark.parametrize(
    "inp",
    [
        make_input(speed=15.0, gap=200.0, lead=20.0),
        make_input(speed=30.0, v_des=35.0, force=5000.0),
        make_input(speed=25.0, gap=40.0, lead=10.0, force=-3000.0),
        make_input(speed=8.0, red=RedLight(30.0, 0.0, 20.0)),
    ],
    ids=["catch-up", "power-limited", "closing-fast", "red-light"],
)
def test_solution_respects_the_bounds(mpc: EcoAccMpc, inp: MpcInput) -> None:
    mpc.reset()
    r = mpc.solve(inp)
    assert r.status in (SolverStatus.OK, SolverStatus.INFEASIBLE)
    first = (np.array([r.traction_force]), np.array([r.brake_force]))
    for traction, brake in (first, (r.traction_plan, r.brake_plan)):
        assert np.all(traction >= 0.0) and np.all(traction <= PARAMS.traction_max + 1e-6)
        assert np.all(brake <= 0.0) and np.all(brake >= PARAMS.brake_min - 1e-6)
    power = r.traction_plan * r.predicted_speed[:-1]
    assert np.all(power <= PARAMS.power_max * (1 + 1e-4) + 1.0)
    assert r.predicted_speed.shape == (N + 1,) and r.traction_plan.shape == (N,)
    assert r.iterations >= 1 and r.solve_time > 0.0


# --- closed loop on the MPC's own model ------------------------------------------------


def test_no_lead_accelerates_to_the_desired_speed_then_tracks_it(
    mpc: EcoAccMpc, plant_step: Callable[..., np.ndarray]
) -> None:
    tr = closed_loop(mpc, plant_step, speed=15.0, v_des=25.0, duration=30.0)
    assert tr.traction[0] > 0.5 * PARAMS.traction_max
    assert np.all(np.diff(tr.speed) > -0.02)  # never slows down on the way up
    assert tr.speed.max() < 25.3
    settled = tr.t > 15.0
    assert np.all(np.abs(tr.speed[settled] - 25.0) < 0.1)
    assert np.all(tr.brake > -1.0)
    assert all(r.status == SolverStatus.OK for r in tr.results)


def test_slow_lead_settles_at_its_speed_without_violating_d_min(
    mpc: EcoAccMpc, plant_step: Callable[..., np.ndarray]
) -> None:
    tr = closed_loop(mpc, plant_step, speed=25.0, gap=100.0, lead=15.0, duration=60.0)
    assert np.all(tr.gap >= d_min(tr.speed) - 0.05)
    settled = tr.t > 45.0
    assert np.all(np.abs(tr.speed[settled] - 15.0) < 0.1)
    assert np.all(tr.gap[settled] < d_min(15.0) + 2.0)  # follows, does not hang back
    assert all(r.status == SolverStatus.OK for r in tr.results)


def test_braking_penalty_makes_it_coast_towards_a_slower_lead(
    plant_step: Callable[..., np.ndarray],
) -> None:
    def brake_impulse(params: MpcParams) -> tuple[float, float]:
        tr = closed_loop(
            EcoAccMpc(params), plant_step, speed=25.0, gap=300.0, lead=18.0, duration=60.0
        )
        assert np.all(tr.gap >= d_min(tr.speed) - 0.05)
        coasting = np.mean((tr.traction < 1.0) & (tr.brake > -1.0))
        return float(-tr.brake.sum() * PERIOD), float(coasting)

    eco, eco_coasting = brake_impulse(PARAMS)
    greedy, greedy_coasting = brake_impulse(dataclasses.replace(PARAMS, weight_brake=0.0))
    assert greedy > 2000.0  # N s: without the penalty it holds v_des and brakes late
    assert eco < 0.05 * greedy
    assert eco_coasting > greedy_coasting + 0.1


def test_cut_in_inside_d_min_brakes_at_once(mpc: EcoAccMpc) -> None:
    mpc.reset()
    r = mpc.solve(make_input(speed=20.0, gap=20.0, lead=20.0))
    assert r.brake_force < -500.0 and r.traction_force == 0.0
    assert r.status == SolverStatus.INFEASIBLE  # d_min cannot hold at once: soft, reported
    assert r.slack_max > 1.0
    assert np.all(np.isfinite(r.brake_plan))


def test_warm_start_reduces_iterations(
    mpc: EcoAccMpc, plant_step: Callable[..., np.ndarray]
) -> None:
    tr = closed_loop(mpc, plant_step, speed=15.0, gap=200.0, lead=20.0, duration=8.0)
    cold = EcoAccMpc(PARAMS)
    warm_iters, cold_iters = [], []
    for inp, warm in zip(tr.inputs[1:], tr.results[1:], strict=True):
        cold.reset()
        r = cold.solve(inp)
        assert abs(r.traction_force - warm.traction_force) < FIRST_INPUT_TOL
        warm_iters.append(warm.iterations)
        cold_iters.append(r.iterations)
    assert np.mean(warm_iters) < 0.7 * np.mean(cold_iters)
    assert np.median(warm_iters) == 1  # real-time iteration: one QP per call


def test_infeasible_looking_situations_still_return_a_solution(mpc: EcoAccMpc) -> None:
    crash = [
        make_input(speed=30.0, gap=1.0, lead=0.0),  # unavoidable
        make_input(speed=45.0, v_des=45.0),  # above v_max
        make_input(speed=15.0, gap=12.0, lead=0.0),  # stopped lead inside stopping distance
    ]
    for inp in crash:
        mpc.reset()
        r = mpc.solve(inp)
        assert r.status == SolverStatus.INFEASIBLE
        assert r.slack_max > 0.05
        assert np.isfinite(r.brake_force) and r.brake_force < -1000.0
        assert np.all(np.isfinite(r.predicted_speed))


def test_bad_inputs_give_error_and_a_safe_plan_without_raising(mpc: EcoAccMpc) -> None:
    for inp in (
        make_input(speed=float("nan"), gap=50.0, lead=20.0),
        dataclasses.replace(make_input(speed=20.0), lead_speed_forecast=np.zeros(3)),
    ):
        r = mpc.solve(inp)
        assert r.status == SolverStatus.ERROR
        assert r.traction_force == 0.0 and r.brake_force <= 0.0
    r = mpc.solve(make_input(speed=20.0, gap=50.0, lead=20.0))  # and it recovers
    assert r.status == SolverStatus.OK


# --- urban extension -------------------------------------------------------------------


def test_red_light_in_the_horizon_stops_it_before_the_stop_line(
    mpc: EcoAccMpc, plant_step: Callable[..., np.ndarray]
) -> None:
    tr = closed_loop(
        mpc, plant_step, speed=15.0, v_des=15.0, duration=40.0, stop_line=80.0, red=(0.0, 25.0)
    )
    red = tr.t < 25.0
    assert np.all(tr.stop_line[red] >= -0.01)  # never past the line while red
    # 80 m in 25 s: it all but stops, close to the line, and glides into the green
    assert tr.speed[red].min() < 1.0
    assert tr.stop_line[red][-1] < 5.0
    assert tr.stop_line[-1] < -50.0  # and drives on after green
    assert all(r.status == SolverStatus.OK for r in tr.results)


def test_red_light_beyond_the_horizon_changes_nothing(mpc: EcoAccMpc) -> None:
    mpc.reset()
    free = mpc.solve(make_input(speed=15.0, v_des=15.0))
    mpc.reset()
    later = mpc.solve(make_input(speed=15.0, v_des=15.0, red=RedLight(300.0, 12.0, 40.0)))
    assert later.traction_force == pytest.approx(free.traction_force, abs=1e-6)


# --- the coasting set ------------------------------------------------------------------


@pytest.mark.parametrize(("v", "v_lead"), [(25.0, 20.0), (20.0, 20.0), (30.0, 10.0)])
def test_coasting_set_margin_is_the_smallest_coasting_margin(v: float, v_lead: float) -> None:
    th = m.Theta(m.theta_vector(PARAMS))
    a_c = float(m.coasting_decel(v_lead, 0.0, th))
    for d in (40.0, 80.0, 150.0):
        x = np.array([d, v, 0.0, 0.0])
        margin = float(m.coasting_set_margin(x, v_lead, 0.0, th))
        # simulate: ego coasts at a_c down to the lead speed, lead holds v_lead
        t = np.linspace(0.0, 200.0, 200_001)
        ego = np.maximum(v - a_c * t, v_lead)
        gap = d + np.concatenate(([0.0], np.cumsum((v_lead - ego[:-1]) * np.diff(t))))
        true_margin = float(np.min(gap - d_min(ego)))
        assert margin <= true_margin + 1e-3  # the set is inside the safe states
        # ... and only the smoothing of max(0, .) away from its boundary
        assert margin > true_margin - 0.25 - 1e-3 * abs(true_margin)


# --- agreement with the ipopt baseline ------------------------------------------------


#: The native SQP iterated to convergence: its real-time stopping rules (an input step under
#: 1 N, or the QP's linear model within 1e-2 of the nonlinear one, which stops it short of
#: the optimum) replaced by a step under 0.1 N and 1e-4 (smaller steps are lost in the QP's
#: own accuracy: 1e-6 ended 8 of 600 cases at sqp_max_iter). Then it and ipopt solve the
#: same OCP to its optimum, and must agree.
CONVERGED = dataclasses.replace(
    PARAMS, sqp_max_iter=30, sqp_tol_input=1e-4, sqp_tol_state=1e-4, sqp_tol_linearisation=0.0
)
#: Measured from cold starts against ipopt, 1000 hypothesis draws of each strategy below
#: (car following, red light, soft constraints active): CONVERGED's status always ipopt's,
#: its first input within 0.018 N, its predicted speeds within 2.1e-4 m/s, its largest
#: slack within 9e-8. The tolerances are 5x to 30x that.
CONVERGED_INPUT_TOL = 0.5  # N
CONVERGED_SPEED_TOL = 1e-3  # m/s
CONVERGED_SLACK_TOL = 1e-6  # m or m/s
#: The shipped settings stop earlier (3 SQP iterations instead of 5 on average at a cold
#: start; in closed loop the warm start carries the iterations on). With ipopt's status, the
#: shipped first input was up to 268 N (car following), 144 N (red light), 0.01 N (soft
#: constraints, nearly always at F_min) from ipopt's over 4500 cold starts, p99 < 80 N; in
#: 5 of them it stopped at sqp_max_iter (MAX_ITER, up to 723 N off) where ipopt converged.
#: The tolerance: above every measured difference, for a status that says converged.
SHIPPED_INPUT_TOL = 400.0  # N
AGREEMENT_EXAMPLES = 20  # per strategy: ~0.1 s each


@pytest.fixture(scope="module")
def converged() -> EcoAccMpc:
    return EcoAccMpc(CONVERGED)


def agree_with_ipopt(
    inp: MpcInput, shipped: EcoAccMpc, converged: EcoAccMpc, reference: ReferenceMpc
) -> MpcResult:
    """Both native settings against ipopt on one cold start; ipopt's result."""
    for solver in (shipped, converged, reference):
        solver.reset()
    fast, exact, slow = shipped.solve(inp), converged.solve(inp), reference.solve(inp)
    assert exact.status == slow.status
    assert abs(exact.traction_force - slow.traction_force) <= CONVERGED_INPUT_TOL
    assert abs(exact.brake_force - slow.brake_force) <= CONVERGED_INPUT_TOL
    np.testing.assert_allclose(
        exact.predicted_speed, slow.predicted_speed, atol=CONVERGED_SPEED_TOL
    )
    assert abs(exact.slack_max - slow.slack_max) <= CONVERGED_SLACK_TOL
    if fast.status != SolverStatus.MAX_ITER:  # it says so when it stopped short
        assert fast.status == slow.status
        assert abs(fast.traction_force - slow.traction_force) <= SHIPPED_INPUT_TOL
        assert abs(fast.brake_force - slow.brake_force) <= SHIPPED_INPUT_TOL
    return slow


@st.composite
def situations(draw: st.DrawFn) -> MpcInput:
    """Car following (or free driving) outside d_min."""
    v = draw(st.floats(5.0, 30.0))
    lead = draw(st.booleans())
    v_lead = draw(st.floats(max(0.0, v - 8.0), v + 5.0))
    accel = draw(st.floats(-1.0, 0.5))
    forecast = np.maximum(v_lead + accel * PARAMS.dt * np.arange(N + 1), 0.0)
    return make_input(
        speed=v,
        gap=draw(st.floats(float(d_min(v)) + 1.0, 150.0)),
        lead=forecast if lead else None,
        force=draw(st.floats(-2000.0, 2000.0)),
        v_des=draw(st.floats(10.0, 30.0)),
    )


@st.composite
def red_lights(draw: st.DrawFn) -> MpcInput:
    """A stop line the car can still stop for, red from 0-9 s on for 1-30 s; half of them
    behind a lead."""
    v = draw(st.floats(3.0, 25.0))
    stop = m.min_stopping_distance(PARAMS, v)
    red_start = draw(st.floats(0.0, 9.0))
    light = RedLight(
        draw(st.floats(stop + 1.0, 150.0)), red_start, red_start + draw(st.floats(1.0, 30.0))
    )
    lead = draw(st.booleans())
    return make_input(
        speed=v,
        gap=draw(st.floats(float(d_min(v)) + 1.0, 120.0)) if lead else 0.0,
        lead=draw(st.floats(max(0.0, v - 8.0), v + 5.0)) if lead else None,
        force=draw(st.floats(-3000.0, 3000.0)),
        v_des=draw(st.floats(8.0, 30.0)),
        red=light,
    )


@st.composite
def soft_constraints(draw: st.DrawFn) -> MpcInput:
    """Hard constraints that cannot hold: a cut-in well inside d_min (the lead at most as
    fast: the gap rows hold from 1 s ahead, by when a small deficit can be braked away), or
    a speed 1 m/s or more above v_max."""
    force = draw(st.floats(-2000.0, 2000.0))
    if draw(st.booleans()):
        v = draw(st.floats(8.0, 30.0))
        return make_input(
            speed=v,
            gap=draw(st.floats(0.4, 0.75)) * float(d_min(v)),
            lead=draw(st.floats(max(0.0, v - 6.0), v)),
            force=force,
            v_des=draw(st.floats(10.0, 30.0)),
        )
    v = draw(st.floats(PARAMS.speed_max + 1.0, PARAMS.speed_max + 4.0))  # 0.5: not always
    return make_input(speed=v, force=force, v_des=draw(st.floats(10.0, PARAMS.speed_max)))


@settings(max_examples=AGREEMENT_EXAMPLES, deadline=None, derandomize=True)
@given(inp=situations())
@example(inp=make_input(speed=22.0, gap=45.0, lead=18.0, force=300.0))
def test_first_input_matches_the_ipopt_reference(
    mpc: EcoAccMpc, converged: EcoAccMpc, reference: ReferenceMpc, inp: MpcInput
) -> None:
    # OK, or INFEASIBLE behind a lead braking at 1 m/s² from 8 m/s slower just outside d_min
    event(agree_with_ipopt(inp, mpc, converged, reference).status.name)


@settings(max_examples=AGREEMENT_EXAMPLES, deadline=None, derandomize=True)
@given(inp=red_lights())
@example(inp=make_input(speed=8.0, red=RedLight(30.0, 0.0, 20.0)))  # shipped: 87 N off
def test_first_input_matches_the_ipopt_reference_at_a_red_light(
    mpc: EcoAccMpc, converged: EcoAccMpc, reference: ReferenceMpc, inp: MpcInput
) -> None:
    # OK, or INFEASIBLE where the line (or a lead) comes too close for the force at hand
    event(agree_with_ipopt(inp, mpc, converged, reference).status.name)


@settings(max_examples=AGREEMENT_EXAMPLES, deadline=None, derandomize=True)
@given(inp=soft_constraints())
@example(inp=make_input(speed=20.0, gap=0.75 * float(d_min(20.0)), lead=20.0))
@example(inp=make_input(speed=20.0, gap=20.0, lead=20.0))  # the cut-in above: at F_min
def test_first_input_matches_the_ipopt_reference_with_soft_constraints_active(
    mpc: EcoAccMpc, converged: EcoAccMpc, reference: ReferenceMpc, inp: MpcInput
) -> None:
    slow = agree_with_ipopt(inp, mpc, converged, reference)
    assert slow.status == SolverStatus.INFEASIBLE and slow.slack_max > SLACK_REPORT_TOL


def test_ipopt_backend_has_the_same_api_and_answer(mpc: EcoAccMpc) -> None:
    inp = make_input(speed=18.0, gap=60.0, lead=16.0)
    slow = EcoAccMpc(PARAMS, backend="ipopt")
    assert slow.backend == "ipopt"
    mpc.reset()
    a, b = mpc.solve(inp), slow.solve(inp)
    assert b.status == SolverStatus.OK
    assert abs(a.traction_force - b.traction_force) <= FIRST_INPUT_TOL
    assert abs(a.brake_force - b.brake_force) <= FIRST_INPUT_TOL


def test_without_a_native_build_auto_falls_back_to_ipopt(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def no_compiler(n: int) -> None:
        raise RuntimeError("no C compiler found")

    monkeypatch.setattr(mpc_module, "load_library", no_compiler)
    with pytest.raises(RuntimeError):
        EcoAccMpc(PARAMS, backend="native")
    fallback = EcoAccMpc(PARAMS)
    assert fallback.backend == "ipopt"
    assert "using ipopt" in caplog.text
    assert fallback.solve(make_input(speed=20.0, gap=50.0, lead=20.0)).status == SolverStatus.OK
