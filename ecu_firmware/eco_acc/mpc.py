"""The MAB's eco-ACC MPC (problem (1)/(2) of Kim et al. 2018), solved fast.

Algorithm: sequential quadratic programming in the real-time-iteration style (acados' RTI,
openpilot's long MPC). Each call linearises the OCP of :mod:`.model` around the previous
solution shifted by one call period, solves the structured QP with HPIPM (Riccati-based
interior point, soft constraints native, primal-dual warm start) and repeats only while the
linearisation is still off. In closed loop that is one QP per call.

Per-call cost is kept down by compiling, once per machine, one small C library holding the
casadi-generated linearisation and a thin HPIPM driver with a persistent workspace
(:mod:`.native`); Python only shifts arrays and calls it.
Without a C compiler or HPIPM headers the class falls back to the ipopt formulation
(:mod:`.reference`), which solves the same problem ~30x slower.
"""

from __future__ import annotations

import ctypes
import logging
import subprocess
import time
import weakref
from typing import Protocol

import numpy as np

from ecu_firmware.eco_acc import model as m
from ecu_firmware.eco_acc.model import NU, NX, MpcParams, OcpData, RedLight
from ecu_firmware.eco_acc.native import create_handle, load_library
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
from ecu_firmware.eco_acc.reference import ReferenceMpc

__all__ = ["EcoAccMpc", "MpcInput", "MpcParams", "MpcResult", "RedLight", "SolverStatus"]

log = logging.getLogger(__name__)


class _Solver(Protocol):
    def solve(self, inp: MpcInput) -> MpcResult: ...
    def reset(self) -> None: ...


N_INFO = 10


class EcoAccMpc:
    """Receding-horizon eco-ACC MPC. Build once, call :meth:`solve` every period.

    ``backend``: "auto" (native, else ipopt with a warning), "native" or "ipopt".
    """

    def __init__(self, params: MpcParams | None = None, *, backend: str = "auto") -> None:
        self.params = params or MpcParams()
        if backend not in ("auto", "native", "ipopt"):
            raise ValueError(f"unknown backend {backend!r}")
        self._impl: _Solver
        if backend == "ipopt":
            self._impl = _ipopt_solver(self.params)
            self.backend = "ipopt"
            return
        try:
            self._impl = _NativeSqp(self.params)
            self.backend = "native"
        except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
            if backend == "native":
                raise
            log.warning("eco-ACC native solver unavailable (%s); using ipopt", exc)
            self._impl = _ipopt_solver(self.params)
            self.backend = "ipopt"

    def solve(self, inp: MpcInput) -> MpcResult:
        """One MPC solve, warm-started from the previous call. Never raises on numerical
        trouble: returns status ERROR and a safe plan instead."""
        started = time.perf_counter()
        try:
            return self._impl.solve(inp)
        except Exception:  # an ECU task must keep its period whatever the solver does
            log.exception("eco-ACC solve failed")
            self._impl.reset()
            return safe_result(self.params, inp, started, 0)

    def reset(self) -> None:
        """Drop the warm start (the next call starts cold)."""
        self._impl.reset()

    @property
    def last_stats(self) -> dict[str, float]:
        return dict(getattr(self._impl, "last_stats", {}))


def _ipopt_solver(params: MpcParams) -> _Solver:
    return ReferenceMpc(params)


class _NativeSqp:
    """SQP/RTI loop around the compiled library (see the module docstring)."""

    def __init__(self, params: MpcParams) -> None:
        self.params = params
        n = params.horizon
        self._lib = load_library(n)
        self._handle = ctypes.c_void_p(create_handle(self._lib, params))
        weakref.finalize(self, self._lib.eco_free, self._handle)
        # Iterates ping-pong between two buffers; the ctypes pointers are made once.
        self._xs = (np.zeros((n + 1, NX)), np.zeros((n + 1, NX)))
        self._us = (np.zeros((n, NU)), np.zeros((n, NU)))
        self._cur = 0
        self._p = np.zeros(n + 4)
        self._sl = np.zeros(3 * n + 5)
        self._su = np.zeros(3 * n + 5)
        self._info = np.zeros(N_INFO)
        self._lmask_base, self._umask = _base_masks(params)
        self._lmask = self._lmask_base.copy()
        self._mask_key: tuple[bytes, bool, bytes] | None = None

        def ptr(a: np.ndarray) -> ctypes.c_void_p:
            return ctypes.c_void_p(a.ctypes.data)

        self._px = (ptr(self._xs[0]), ptr(self._xs[1]))
        self._pu = (ptr(self._us[0]), ptr(self._us[1]))
        self._fixed = [ptr(self._p), ptr(self._lmask), ptr(self._umask)]
        self._outs = [ptr(self._sl), ptr(self._su), ptr(self._info)]
        self._warm = False
        self._native_time = 0.0
        self.last_stats: dict[str, float] = {}

    def reset(self) -> None:
        self._warm = False

    def _iterate(self, mode: int) -> tuple[int, int]:
        """One SQP iteration from buffer ``_cur`` into the other; returns (rc, next)."""
        cur, nxt = self._cur, 1 - self._cur
        alpha = self.params.call_period / self.params.dt
        started = time.perf_counter()
        rc = self._lib.eco_solve(
            self._handle,
            self._px[cur],
            self._pu[cur],
            *self._fixed,
            self._px[nxt],
            self._pu[nxt],
            *self._outs,
            mode,
            alpha,
        )
        self._native_time += time.perf_counter() - started
        return int(rc), nxt

    def solve(self, inp: MpcInput) -> MpcResult:
        started = time.perf_counter()
        params = self.params
        try:
            data = ocp_data(params, inp)
        except ValueError:
            self._warm = False
            return safe_result(params, inp, started, 0)
        n = params.horizon
        x, u = self._xs[self._cur], self._us[self._cur]
        if self._warm:
            shift(x, u, params.call_period / params.dt)
            anchor(x, data, params.dt)
        else:
            x[:], u[:] = cold_guess(params, data)
        p = self._p
        p[: n + 1] = data.lead_forecast
        p[n + 1 :] = (data.grade, data.desired_speed, data.red_rest)
        key = (data.gap_rows.tobytes(), data.red_rest > 0.0, data.stop_line_rows.tobytes())
        same_rows = key == self._mask_key
        if not same_rows:
            _set_masks(self._lmask, self._lmask_base, data)
            self._mask_key = key
        # Hot-start the IPM from the previous duals only if the same rows are switched on.
        mode = 1 if self._warm and same_rows else 0
        info = self._info
        self._native_time = 0.0
        qp_iterations, iterations = 0, 0
        converged = failed = inexact = False
        while iterations < params.sqp_max_iter:
            iterations += 1
            rc, nxt = self._iterate(mode)
            qp_iterations += int(info[1])
            solved = rc == 0 and bool(np.isfinite(info).all()) and info[0] == 0
            if not solved and mode != 0:
                mode = 0  # a hot start gone wrong: redo this iteration from a cold IPM start
                continue
            # HPIPM status 1 (iteration limit) still leaves a usable iterate; 2+ does not
            inexact = not solved
            if inexact and not (rc == 0 and np.isfinite(info).all() and info[0] == 1):
                failed = True
                break
            self._cur = nxt
            mode = 2
            small_step = info[7] <= params.sqp_tol_input and info[8] <= params.sqp_tol_state
            if small_step or (solved and info[6] <= params.sqp_tol_linearisation):
                converged = True
                break
        x, u = self._xs[self._cur], self._us[self._cur]
        self.last_stats = {
            "qp_iterations": float(qp_iterations),
            "qp_status": float(info[0]),
            "linearisation_error": float(info[6]),
            "native_time": self._native_time,  # s inside the C library (rest: Python)
        }
        if failed or not (np.isfinite(x).all() and np.isfinite(u).all()):
            self._warm = False
            return safe_result(params, inp, started, iterations)
        self._warm = True
        slack = float(max(self._sl.max(), self._su.max(), 0.0))
        if not converged or inexact:
            status = SolverStatus.MAX_ITER
        elif slack > SLACK_REPORT_TOL:
            status = SolverStatus.INFEASIBLE
        else:
            status = SolverStatus.OK
        return plan_result(
            params,
            x,
            u,
            lead_present=data.lead_present,
            status=status,
            iterations=iterations,
            started=started,
            slack=slack,
        )


# --- masks: which constraint rows are active -------------------------------------------


def _base_masks(params: MpcParams) -> tuple[np.ndarray, np.ndarray]:
    """Row masks with the infinite bounds off and nothing on x(0) (it is measured)."""
    n = params.horizon
    lo_p, hi_p = m.path_bounds(params)
    lo_t, hi_t = m.terminal_bounds(params)
    lmask = np.concatenate([np.tile(np.isfinite(lo_p), n), np.isfinite(lo_t)]).astype(float)
    umask = np.concatenate([np.tile(np.isfinite(hi_p), n), np.isfinite(hi_t)]).astype(float)
    lmask[1:4] = umask[1:4] = 0.0  # state rows at stage 0
    return lmask, umask


def _set_masks(lmask: np.ndarray, base: np.ndarray, data: OcpData) -> None:
    """Lower-bound masks of this call: the gap rows where ``data.gap_rows`` says (with a
    lead, from ``gap_rows_from`` ahead) and the coasting set with a lead, the stop-line rows
    inside the red window, its terminal set if red outlasts the horizon."""
    n = len(data.stop_line_rows) - 1
    lmask[:] = base
    lmask[5 : 4 * n : 4] = data.gap_rows[1:n]  # gap rows of stages 1..N-1
    lmask[4 * n] = float(data.gap_rows[n])  # terminal gap
    lmask[4 * n + 3] = float(data.gap_rows[n])  # coasting set (with a lead)
    lmask[3 : 4 * n : 4] = data.stop_line_rows[:n]
    lmask[4 * n + 2] = float(data.stop_line_rows[n])
    lmask[4 * n + 4] = 1.0 if data.red_rest > 0.0 else 0.0
