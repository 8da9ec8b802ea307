"""The eco-ACC MPC's control-oriented model and optimal control problem (OCP), shared by the
fast solver (:mod:`.mpc`) and the ipopt baseline (:mod:`.reference`) so both solve exactly
the same problem.

Units inside the OCP are scaled so every number is O(1..100): distances in m, speeds in
m/s, **forces in kN**. The public API (:mod:`.mpc`) speaks N.

State ``x = [d, v, F, d_tl]`` (gap to the front car, ego speed, wheel force, distance to the
stop line), input ``u = [F_t, F_b]`` (traction >= 0, braking <= 0). Continuous dynamics
(Turri et al. 2017, plus the urban stop-line state of Kim et al. 2018, eq. (2))::

    d'    = v_p(t) - v
    m v'  = F - F_res(v, grade)
    F'    = (F_t + F_b - F) / tau
    d_tl' = -v

    F_res = 1/2 rho CdA v|v| + m g c_rr tanh(v / v_eps) cos(grade) + m g sin(grade)

The ``tanh`` smooths rolling resistance through standstill, so a stopped car with no force
stays stopped instead of being predicted to roll backwards. The lead speed ``v_p`` is
linear between forecast samples, and one RK4 step per ``dt`` discretises everything.

Every number that enters the symbolic expressions is a *runtime* parameter (the vector
``theta``, see :data:`THETA_FIELDS`), so a compiled solver never has to be rebuilt when
a weight or a vehicle parameter changes; only the horizon length is structural.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np

NX = 4  # [d, v, F, d_tl]
NU = 2  # [F_t, F_b]
KN = 1000.0  # N per OCP force unit
TERMINAL_FORCE_SMOOTHING = 0.05  # kN, width of the smoothed max(0, F_N)

#: Rows of the path constraints at stages 1..N-1, in this order (stage 0 only has power).
PATH_ROWS = ("power", "gap", "speed", "stop_line")
#: Rows of the terminal constraints at stage N, in this order.
TERMINAL_ROWS = ("gap", "speed", "stop_line", "coasting", "stop_line_terminal")
#: Soft rows (all but power, which is a hard input-state limit that u = 0 always meets).
SOFT_PATH_ROWS = ("gap", "speed", "stop_line")


@dataclass(frozen=True)
class MpcParams:
    """Parameters the MPC *assumes* (nominal mid-size BEV); the plant is a separate,
    richer model. Forces in N here; the OCP converts them to kN."""

    # Horizon. The ECU calls the MPC every ``call_period``; the warm start is shifted by it.
    dt: float = 0.2  # s, sampling time of the prediction model
    horizon: int = 50  # steps (10 s)
    call_period: float = 0.1  # s

    # Vehicle.
    mass: float = 1900.0  # kg
    cda: float = 0.6  # m^2, drag coefficient times frontal area
    air_density: float = 1.2  # kg/m^3
    rolling_coeff: float = 0.01
    gravity: float = 9.81  # m/s^2
    force_lag: float = 0.3  # s, tau of the wheel-force response
    traction_max: float = 6000.0  # N, F_max at low speed
    power_max: float = 150e3  # W, caps F_t * v
    brake_min: float = -12000.0  # N, F_min
    rolling_smoothing_speed: float = 0.5  # m/s, v_eps of tanh(v / v_eps)

    # Constraints. d_min(v) = d_min_standstill + time_headway * v.
    d_min_standstill: float = 5.0  # m
    time_headway: float = 1.2  # s
    speed_min: float = 0.0  # m/s
    speed_max: float = 36.0  # m/s
    coasting_decel_floor: float = 0.05  # m/s^2, see coasting_decel()
    coasting_smoothing_speed: float = 0.3  # m/s, width of the smoothed max in the coasting set
    stop_line_decel: float = 2.0  # m/s^2, b of the terminal stop-line set (red past horizon)
    # The gap rows hold from this far ahead (and at the terminal stage), not from 0.2 s. d_min
    # is a time-headway margin; enforced in the first second, where the wheel force lags
    # (force_lag) and a call lasts 0.1 s, it made the first input chase the radar's
    # centimetres of noise whenever the car rode the gap: traction-to-coast switches 20-50
    # times a minute in steady following (issue 15). The later rows still bound the plan.
    gap_rows_from: float = 1.0  # s

    # Cost (per prediction step; forces in kN).
    weight_speed: float = 1.0  # Q on (v - v_des)^2, 1/(m/s)^2
    weight_brake: float = 40.0  # B on |F_b|, per kN (linear: an exact preference for coasting)
    weight_brake_quad: float = 0.5  # on F_b^2, per kN^2 (spreads braking; strict convexity)
    # On (F_t + F_b - F)^2 = (tau F')^2, per kN^2: jerk. 0.2, not 0.05 (issue 15): the
    # constant-speed forecast turns 0.05 m/s of lead-speed noise into 0.5 m at 10 s, and
    # with less the first input dipped for one call and came back (traction chatter).
    weight_force_rate: float = 0.2
    slack_linear: float = 1000.0  # per unit (m or m/s) of soft-constraint violation
    slack_quadratic: float = 1000.0  # per unit^2

    # Fast solver (SQP / real-time iteration).
    sqp_max_iter: int = 8
    sqp_tol_input: float = 1e-3  # kN (1 N): largest input step that counts as converged
    sqp_tol_state: float = 1e-2  # m, m/s, kN: largest state step that counts as converged
    # ... or: the QP's linear model is this close (m, m/s, kN) to the nonlinear one at the
    # QP's solution, so one more iteration would not move it (one QP per call in steady state).
    sqp_tol_linearisation: float = 1e-2
    qp_iter_max: int = 50
    qp_tol: float = 1e-6  # HPIPM tolerance on equality, inequality and complementarity
    qp_tol_stat: float = 1e-5  # HPIPM tolerance on stationarity


_SOLVER_ONLY = frozenset(
    {
        "call_period",
        "gap_rows_from",  # which rows are on (masks), not a number in the OCP
        "sqp_tol_input",
        "sqp_tol_state",
        "sqp_tol_linearisation",
        "qp_tol",
        "qp_tol_stat",
    }
)
#: The float fields of MpcParams that enter the symbolic OCP, in the order of ``theta``.
THETA_FIELDS: tuple[str, ...] = tuple(
    f.name for f in fields(MpcParams) if f.type in ("float", float) and f.name not in _SOLVER_ONLY
)


def theta_vector(params: MpcParams) -> np.ndarray:
    """The runtime parameter vector for :class:`Theta`."""
    return np.array([float(getattr(params, name)) for name in THETA_FIELDS])


class Theta:
    """Attribute access to a symbolic (or numeric) parameter vector by MpcParams name."""

    def __init__(self, vector: Any) -> None:
        self.vector = vector
        self._index = {name: i for i, name in enumerate(THETA_FIELDS)}

    def __getattr__(self, name: str) -> Any:
        index = self.__dict__["_index"]
        if name not in index:
            raise AttributeError(name)
        return self.vector[index[name]]


def symbolic_theta() -> Theta:
    return Theta(ca.SX.sym("theta", len(THETA_FIELDS)))


# --- dynamics -------------------------------------------------------------------------


def resistance_force(v: Any, grade: Any, th: Theta) -> Any:
    """Road load in kN: aerodynamic drag, smoothed rolling resistance and grade."""
    aero = 0.5 * th.air_density * th.cda * v * ca.fabs(v)
    rolling = th.mass * th.gravity * th.rolling_coeff * ca.tanh(v / th.rolling_smoothing_speed)
    climb = th.mass * th.gravity * ca.sin(grade)
    return (aero + rolling * ca.cos(grade) + climb) / KN


def continuous_dynamics(x: Any, u: Any, v_lead: Any, grade: Any, th: Theta) -> Any:
    v, force = x[1], x[2]
    return ca.vertcat(
        v_lead - v,
        KN * (force - resistance_force(v, grade, th)) / th.mass,
        (u[0] + u[1] - force) / th.force_lag,
        -v,
    )


def discrete_dynamics(x: Any, u: Any, v_lead: tuple[Any, Any], grade: Any, th: Theta) -> Any:
    """x(k+1) = f(x(k), u(k), v_p(k), v_p(k+1)): one RK4 step, input held, lead speed
    ``v_lead = (v_p(k), v_p(k+1))`` linear over the step (exact for the gap when the forecast
    is piecewise linear)."""
    h = th.dt
    v_lead0, v_lead1 = v_lead
    v_mid = 0.5 * (v_lead0 + v_lead1)
    k1 = continuous_dynamics(x, u, v_lead0, grade, th)
    k2 = continuous_dynamics(x + 0.5 * h * k1, u, v_mid, grade, th)
    k3 = continuous_dynamics(x + 0.5 * h * k2, u, v_mid, grade, th)
    k4 = continuous_dynamics(x + h * k3, u, v_lead1, grade, th)
    return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# --- terminal sets --------------------------------------------------------------------


def coasting_decel(v_lead: Any, grade: Any, th: Theta) -> Any:
    """A lower bound a_c > 0 on the deceleration of the ego car coasting (F = 0) while its
    speed stays above ``v_lead``: road load is increasing in v, so its value at v_lead
    bounds it from below (rolling resistance is taken unsmoothed, as a real car does coast
    to a stop). Floored at ``coasting_decel_floor`` for downhill grades where coasting
    alone would not slow the car (the terminal set is soft, so this stays well posed)."""
    load = 0.5 * th.air_density * th.cda * v_lead * v_lead + th.mass * th.gravity * (
        th.rolling_coeff * ca.cos(grade) + ca.sin(grade)
    )
    return ca.fmax(load / th.mass, th.coasting_decel_floor)


def effective_terminal_speed(x: Any, th: Theta) -> Any:
    """Speed the car reaches once a residual *traction* force F_N > 0 has decayed with the
    lag: v_N + tau F_N / m (F(t) = F_N exp(-t/tau) adds tau F_N / m of speed). A residual
    braking force is not credited: the sets below are about coasting, without braking (and
    crediting it invites plans that brake hard in the last step to look safe)."""
    residual = smooth_positive(x[2], TERMINAL_FORCE_SMOOTHING)
    return x[1] + th.force_lag * KN * residual / th.mass


def coasting_set_margin(x: Any, v_lead: Any, grade: Any, th: Theta) -> Any:
    """g_C(x_N) >= 0  <=>  x_N is in the coasting set C.

    After the horizon the lead keeps its last forecast speed v_L and the ego coasts with
    the constant deceleration a_c (a lower bound, so the real car slows at least as fast).
    With D = v - v_L the gap evolves as e(t) = d + (v_L - v) t + a_c t^2 / 2 until the
    speeds match, and d_min(v(t)) = d0 + t_h (v - a_c t). The margin e(t) - d_min(v(t)) is
    smallest at t* = D / a_c - t_h, so the car stays safe for all t >= 0 iff

        d >= d0 + t_h v + max(0, D - t_h a_c)^2 / (2 a_c)

    (for t past the speed match the gap is constant and d_min no longer grows). The right
    side is convex in v, so C is convex. v is the effective terminal speed above, and the
    max is smoothed (:func:`smooth_positive`), which only shrinks C.
    """
    a_c = coasting_decel(v_lead, grade, th)
    v = effective_terminal_speed(x, th)
    excess = smooth_positive(v - v_lead - th.time_headway * a_c, th.coasting_smoothing_speed)
    return x[0] - th.d_min_standstill - th.time_headway * v - excess * excess / (2.0 * a_c)


def smooth_positive(e: Any, width: Any) -> Any:
    """(e + sqrt(e^2 + width^2)) / 2 >= max(0, e): a smooth, slightly conservative max(0, e)
    so the SQP does not zig-zag across the kink where the lead and the ego speed match."""
    return 0.5 * (e + ca.sqrt(e * e + width * width))


def stop_line_margin(x: Any, red_rest: Any, th: Theta) -> Any:
    """g(x_N) >= 0: from x_N the car can still keep off the stop line until the light turns
    green, ``red_rest`` seconds after the end of the horizon, braking at no more than the
    comfortable ``stop_line_decel`` b (a red light, unlike a lead, cannot be coasted to
    from every speed, and pure coasting would demand a stop inside every horizon).

    Distance covered in t_r decelerating at b: s = v t_r - b t_r^2 / 2 while v > b t_r (still
    moving at green), else v^2 / (2 b) (stopped before). The branches meet with equal
    slope, so s(v) is C1 and convex: the set is convex.
    """
    b = th.stop_line_decel
    v = smooth_positive(effective_terminal_speed(x, th), th.coasting_smoothing_speed)
    moving = v * red_rest - 0.5 * b * red_rest * red_rest
    stopped = v * v / (2.0 * b)
    travel = ca.if_else(v > b * red_rest, moving, stopped)
    return x[3] - travel


# --- constraint rows (value, lower, upper) --------------------------------------------


def path_rows(x: Any, u: Any, th: Theta) -> Any:
    """Rows of PATH_ROWS at stages 1..N-1 (bounds in :func:`path_bounds`)."""
    return ca.vertcat(
        u[0] * x[1],  # traction power in kW (F_t * v <= P_max)
        x[0] - th.time_headway * x[1],  # d - t_h v >= d0
        x[1],
        x[3],
    )


def power_row(x: Any, u: Any) -> Any:
    return u[0] * x[1]


def terminal_rows(x: Any, v_lead: Any, red_rest: Any, grade: Any, th: Theta) -> Any:
    return ca.vertcat(
        x[0] - th.time_headway * x[1],
        x[1],
        x[3],
        coasting_set_margin(x, v_lead, grade, th),
        stop_line_margin(x, red_rest, th),
    )


def path_bounds(params: MpcParams) -> tuple[np.ndarray, np.ndarray]:
    lower = np.array([-np.inf, params.d_min_standstill, params.speed_min, 0.0])
    upper = np.array([params.power_max / KN, np.inf, params.speed_max, np.inf])
    return lower, upper


def terminal_bounds(params: MpcParams) -> tuple[np.ndarray, np.ndarray]:
    lower = np.array([params.d_min_standstill, params.speed_min, 0.0, 0.0, 0.0])
    upper = np.array([np.inf, params.speed_max, np.inf, np.inf, np.inf])
    return lower, upper


def input_bounds(params: MpcParams) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.array([0.0, params.brake_min / KN]),
        np.array([params.traction_max / KN, 0.0]),
    )


# --- cost ------------------------------------------------------------------------------


def stage_cost(x: Any, u: Any, v_des: Any, th: Theta) -> Any:
    """||v - v_des||_Q + ||F_b||_B of problem (1), plus two small regularisers the paper is
    silent on: a quadratic brake term (strict convexity) and the force rate
    (F_t + F_b - F)^2 = (tau F')^2, a jerk penalty that keeps the first input unique."""
    rate = u[0] + u[1] - x[2]
    return (
        th.weight_speed * (x[1] - v_des) ** 2
        - th.weight_brake * u[1]
        + th.weight_brake_quad * u[1] ** 2
        + th.weight_force_rate * rate**2
    )


def terminal_cost(x: Any, v_des: Any, th: Theta) -> Any:
    return th.weight_speed * (x[1] - v_des) ** 2


def slack_cost(slack: Any, th: Theta) -> Any:
    """Exact (linear) plus quadratic penalty: the linear part makes a soft constraint hold
    exactly whenever it can; the quadratic part keeps large violations well conditioned."""
    return th.slack_linear * slack + 0.5 * th.slack_quadratic * slack**2


# --- problem data from the inputs ----------------------------------------------------


@dataclass(frozen=True)
class RedLight:
    """Urban extension: the next stop line and the red window, seconds from now."""

    distance_to_stop_line: float  # m
    red_start: float  # s from now
    red_end: float  # s from now


@dataclass(frozen=True)
class OcpData:
    """Numbers of one OCP instance in OCP units (kN), independent of the solver."""

    x0: np.ndarray  # (NX,)
    lead_forecast: np.ndarray  # (N+1,) m/s
    desired_speed: float
    grade: float
    lead_present: bool
    gap_rows: np.ndarray  # (N+1,) bool: d(k) >= d_min(v(k)) enforced at stage k (and coasting)
    stop_line_rows: np.ndarray  # (N+1,) bool: d_tl(k) >= 0 enforced at stage k
    red_rest: float  # s of red left after the horizon (> 0: terminal stop-line set active)


def min_stopping_distance(params: MpcParams, speed: float) -> float:
    """Distance to a stop at full braking: one force lag at speed, then F_min / m."""
    v = max(speed, 0.0)
    decel = -params.brake_min / params.mass
    return v * params.force_lag + v * v / (2.0 * decel)


def make_ocp_data(
    params: MpcParams,
    *,
    gap: float,
    speed: float,
    wheel_force: float,
    lead_present: bool,
    lead_speed_forecast: np.ndarray,
    desired_speed: float,
    grade: float,
    red_light: RedLight | None,
) -> OcpData:
    """Checks and converts one call's inputs. Raises ValueError on non-finite numbers."""
    n = params.horizon
    forecast = np.asarray(lead_speed_forecast, dtype=float).reshape(-1)
    if forecast.shape != (n + 1,):
        raise ValueError(f"lead_speed_forecast must have shape ({n + 1},), got {forecast.shape}")
    if not lead_present:
        gap, forecast = 0.0, np.zeros(n + 1)  # the gap rows are inactive; keep numbers tame
    scalars = [gap, speed, wheel_force, desired_speed, grade]
    if red_light is not None:
        scalars += [red_light.distance_to_stop_line, red_light.red_start, red_light.red_end]
    if not (all(math.isfinite(v) for v in scalars) and np.isfinite(forecast).all()):
        raise ValueError("non-finite MPC input")
    t = params.dt * np.arange(n + 1)
    gap_rows = np.zeros(n + 1, dtype=bool)
    if lead_present:
        gap_rows[t >= params.gap_rows_from - 1e-9] = True
        gap_rows[n] = True  # the terminal row and the coasting set, whatever the horizon
        gap_rows[0] = False  # x(0) is measured, not decided
    rows = np.zeros(n + 1, dtype=bool)
    red_rest, distance = 0.0, 0.0
    if red_light is not None and red_light.distance_to_stop_line >= min_stopping_distance(
        params, speed
    ):
        # A stop line behind the car, or one it cannot stop for even braking at F_min
        # (dilemma zone), is not ours to stop at: braking would only park it past the line.
        distance = red_light.distance_to_stop_line
        eps = 1e-9
        rows = (t >= red_light.red_start - eps) & (t <= red_light.red_end + eps)
        rows[0] = False  # x(0) is measured, not decided
        if red_light.red_start <= n * params.dt < red_light.red_end:
            red_rest = red_light.red_end - n * params.dt
    return OcpData(
        x0=np.array([gap, speed, wheel_force / KN, distance]),
        lead_forecast=forecast,
        desired_speed=min(max(float(desired_speed), params.speed_min), params.speed_max),
        grade=float(grade),
        lead_present=bool(lead_present),
        gap_rows=gap_rows,
        stop_line_rows=rows,
        red_rest=float(red_rest),
    )
