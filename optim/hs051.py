"""Hock-Schittkowski problem 51 through the project's IPOPT wrapper (the report's Appendix A).

    min (x1 - x2)^2 + (x2 + x3 - 2)^2 + (x4 - 1)^2 + (x5 - 1)^2
    s.t. x1 + 3 x2 = 4,  x3 + x4 - 2 x5 = 0,  x2 - x5 = 0;

start (2.5, 0.5, 2, -1, 0.5) (feasible, f = 8.5), solution (1, 1, 1, 1, 1), f = 0. The report's
run (Ipopt 3.11, ma57) took 6 iterations with the options of :data:`REPORT_OPTIONS`.
"""
from __future__ import annotations

import numpy as np

from envs.ipopt import IpoptResult, solve_ipopt
from optim.result import RunResult

START = np.array([2.5, 0.5, 2.0, -1.0, 0.5])
SOLUTION = np.ones(5)
CONSTRAINT_VALUES = np.array([4.0, 0.0, 0.0])
REPORT_ITERATIONS = 6
REPORT_OPTIONS = {"jac_c_constant": "yes", "hessian_approximation": "limited-memory",
                  "mu_strategy": "adaptive", "tol": 1e-7}


class HS051:
    """HS051 with cyipopt's callback names; no Hessian (limited-memory, as in the report)."""

    _jac = np.array([[1.0, 3, 0, 0, 0], [0, 0, 1, 1, -2], [0, 1, 0, 0, -1]])

    def objective(self, x):
        return (x[0] - x[1]) ** 2 + (x[1] + x[2] - 2) ** 2 + (x[3] - 1) ** 2 + (x[4] - 1) ** 2

    def gradient(self, x):
        a, b = x[0] - x[1], x[1] + x[2] - 2
        return 2 * np.array([a, b - a, b, x[3] - 1, x[4] - 1])

    def constraints(self, x):
        return self._jac @ x

    def jacobianstructure(self):
        return np.nonzero(self._jac)

    def jacobian(self, x):
        return self._jac[np.nonzero(self._jac)]


def solve_hs051(options: dict | None = None) -> IpoptResult:
    """Solve HS051 from the report's start with the report's options (``options`` override them)."""
    merged = dict(REPORT_OPTIONS)
    merged.update(options or {})
    return solve_ipopt(HS051(), START, np.full(5, -np.inf), np.full(5, np.inf), CONSTRAINT_VALUES,
                       CONSTRAINT_VALUES, merged)


def hs051_result(result: IpoptResult) -> RunResult:
    """The run record of a solve of :func:`solve_hs051` (``RunResult.of_problem``)."""
    violation = float(np.max(np.abs(result.constraints - CONSTRAINT_VALUES)))
    extra = {"objective": result.objective, "cost": result.objective, "x": result.x.tolist(),
             "iterations": result.n_iter, "ipopt_status": result.status, "ipopt_status_name": result.status_name,
             "success": bool(result.success)}
    return RunResult.of_problem("ipopt", "hs051", violation, bool(result.success), result.wall_s, result.status_name,
                                extra)
