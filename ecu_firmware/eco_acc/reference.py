"""Naive baseline: the OCP of :mod:`.model` written directly as a casadi ``Opti`` problem and
solved by ipopt (exact Hessian, MUMPS), warm-started with the previous solution.

It shares every expression (dynamics, rows, cost, bounds) with the fast solver, so the two
must agree on the solution; it is the yardstick for both correctness (first input) and speed
(``make bench``), and the fallback of :class:`~.mpc.EcoAccMpc` where no C compiler exists.

Soft constraints use explicit slacks s >= 0 with the same penalty (linear + quadratic);
a row that is switched off (no lead, no red light) is multiplied by an on/off parameter, so
its slack is free to be zero and the problem keeps one structure.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from ecu_firmware.eco_acc import model as m
from ecu_firmware.eco_acc.model import NU, NX, MpcParams
from ecu_firmware.eco_acc.problem import (
    SLACK_REPORT_TOL,
    MpcInput,
    MpcResult,
    SolverStatus,
    anchor,
    cold_guess,
    ocp_data,
    plan_result,
    safe_result,
    shift,
)


class ReferenceMpc:
    """Same API as :class:`~.mpc.EcoAccMpc` (solve / reset)."""

    def __init__(self, params: MpcParams | None = None, *, tol: float = 1e-8) -> None:
        self.params = params or MpcParams()
        p = self.params
        n = p.horizon
        th = m.Theta(m.theta_vector(p))
        opti = ca.Opti()
        x, u = opti.variable(NX, n + 1), opti.variable(NU, n)
        s_gap, s_vlo, s_vhi, s_tl = (opti.variable(n) for _ in range(4))
        s_coast, s_stop = opti.variable(), opti.variable()
        x0, vp = opti.parameter(NX), opti.parameter(n + 1)
        v_des, grade, red_rest = opti.parameter(), opti.parameter(), opti.parameter()
        gap_on, stop_on, tl_on = opti.parameter(n), opti.parameter(), opti.parameter(n)

        lbu, ubu = m.input_bounds(p)
        lo, hi = m.path_bounds(p)
        lo_n, hi_n = m.terminal_bounds(p)
        opti.subject_to(x[:, 0] == x0)
        cost = 0
        for k in range(n):
            xk, uk = x[:, k], u[:, k]
            opti.subject_to(
                x[:, k + 1] == m.discrete_dynamics(xk, uk, (vp[k], vp[k + 1]), grade, th)
            )
            opti.subject_to(opti.bounded(lbu, uk, ubu))
            opti.subject_to(m.power_row(xk, uk) <= hi[0])
            cost += m.stage_cost(xk, uk, v_des, th)
        # The state rows of stages 1..N-1 (path) and N (terminal), as in the QP of .mpc.
        for k in range(1, n):
            rows = m.path_rows(x[:, k], u[:, k], th)
            opti.subject_to(s_gap[k - 1] >= gap_on[k - 1] * (lo[1] - rows[1]))
            opti.subject_to(s_vlo[k - 1] >= lo[2] - rows[2])
            opti.subject_to(s_vhi[k - 1] >= rows[2] - hi[2])
            opti.subject_to(s_tl[k - 1] >= tl_on[k - 1] * (lo[3] - rows[3]))
        rows_n = m.terminal_rows(x[:, n], vp[n], red_rest, grade, th)
        opti.subject_to(s_gap[n - 1] >= gap_on[n - 1] * (lo_n[0] - rows_n[0]))
        opti.subject_to(s_vlo[n - 1] >= lo_n[1] - rows_n[1])
        opti.subject_to(s_vhi[n - 1] >= rows_n[1] - hi_n[1])
        opti.subject_to(s_tl[n - 1] >= tl_on[n - 1] * (lo_n[2] - rows_n[2]))
        opti.subject_to(s_coast >= gap_on[n - 1] * (lo_n[3] - rows_n[3]))
        opti.subject_to(s_stop >= stop_on * (lo_n[4] - rows_n[4]))
        cost += m.terminal_cost(x[:, n], v_des, th)
        slacks = ca.vertcat(s_gap, s_vlo, s_vhi, s_tl, s_coast, s_stop)
        opti.subject_to(slacks >= 0)
        cost += ca.sum1(m.slack_cost(slacks, th))
        opti.minimize(cost)
        opti.solver(
            "ipopt",
            # expand: evaluate as SX (3x faster than the MX graph); that is as far as
            # "naive" goes here.
            {"print_time": False, "error_on_fail": False, "expand": True},
            {"print_level": 0, "sb": "yes", "tol": tol, "max_iter": 500},
        )
        self._opti = opti
        self._vars: dict[str, Any] = {"x": x, "u": u, "slacks": slacks}
        self._pars: dict[str, Any] = {
            "x0": x0,
            "vp": vp,
            "v_des": v_des,
            "grade": grade,
            "red_rest": red_rest,
            "gap_on": gap_on,
            "stop_on": stop_on,
            "tl_on": tl_on,
        }
        self._x = np.zeros((n + 1, NX))
        self._u = np.zeros((n, NU))
        self._warm = False
        self.last_stats: dict[str, float] = {}

    def reset(self) -> None:
        self._warm = False

    def solve(self, inp: MpcInput) -> MpcResult:
        started = time.perf_counter()
        p = self.params
        n = p.horizon
        try:
            data = ocp_data(p, inp)
        except ValueError:
            self._warm = False
            return safe_result(p, inp, started, 0)
        if self._warm:
            shift(self._x, self._u, p.call_period / p.dt)
            anchor(self._x, data, p.dt)
        else:
            self._x[:], self._u[:] = cold_guess(p, data)
        opti, pars, var = self._opti, self._pars, self._vars
        opti.set_value(pars["x0"], data.x0)
        opti.set_value(pars["vp"], data.lead_forecast)
        opti.set_value(pars["v_des"], data.desired_speed)
        opti.set_value(pars["grade"], data.grade)
        opti.set_value(pars["red_rest"], data.red_rest)
        opti.set_value(pars["gap_on"], data.gap_rows[1:].astype(float))
        opti.set_value(pars["stop_on"], 1.0 if data.red_rest > 0 else 0.0)
        opti.set_value(pars["tl_on"], data.stop_line_rows[1:].astype(float))
        opti.set_initial(var["x"], self._x.T)
        opti.set_initial(var["u"], self._u.T)
        opti.set_initial(var["slacks"], 0.0)
        try:
            sol = opti.solve()
            stats = opti.stats()
            x = np.asarray(sol.value(var["x"])).T
            u = np.asarray(sol.value(var["u"])).reshape(NU, n).T
            slack = float(np.max(sol.value(var["slacks"])))
        except RuntimeError:
            self._warm = False
            return safe_result(p, inp, started, 0)
        if not (np.isfinite(x).all() and np.isfinite(u).all()):
            self._warm = False
            return safe_result(p, inp, started, 0)
        iterations = int(stats.get("iter_count", 0))
        self.last_stats = {"ipopt_iterations": float(iterations)}
        ret = str(stats.get("return_status", ""))
        self._x[:], self._u[:] = x, u
        self._warm = True
        if ret in ("Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded"):
            status = SolverStatus.MAX_ITER
        elif not stats.get("success", False):
            status = SolverStatus.ERROR if "Infeasible" not in ret else SolverStatus.INFEASIBLE
        elif slack > SLACK_REPORT_TOL:
            status = SolverStatus.INFEASIBLE
        else:
            status = SolverStatus.OK
        return plan_result(
            p,
            x,
            u,
            lead_present=data.lead_present,
            status=status,
            iterations=iterations,
            started=started,
            slack=slack,
        )
