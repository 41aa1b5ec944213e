"""Static optimization: share joint moments among redundant muscles (report DA-ANA-001, Appendix B).

A model is data (:class:`envs.static_pose.StaticModel`): moment arms ``D`` (ndof x nmus, m),
maximal forces ``Fmax`` (N) and target moments ``M`` (N m). :func:`solve_static` finds muscle forces ``F`` with ``D F = M``
and ``lower <= F / Fmax <= upper`` that minimize one criterion of :data:`CRITERIA`, with IPOPT
(limited-memory Hessian, tol 1e-7, as in the report). With activation ``a = F / Fmax`` and prescale
``c``:

- ``poly``: ``sum (c a_i)^p`` over force variables (Eq. 10 with c = 1); ``poly-scaled`` has c = 10
  (Eq. 14).
- ``maxnorm``: ``(sum (c a_i)^p)^(1/p)`` over force variables (Eq. 15, gradient Eq. 16).
- ``minmax``: minimize ``c s`` over ``(F, s)`` with ``a_i - s <= 0`` (bound formulation with a slack
  variable, Eq. 17 to 24); ``p`` is unused.
- ``activation``: OpenSim's ``sum (c a_i)^p`` over activation variables (Eq. 26, c = 1);
  ``activation-scaled`` has c = 10.

The force criteria solve for ``F`` in N, as the report's MATLAB code did; the activation criteria
solve for ``a``, as OpenSim does. The variables' units change IPOPT's gradient-based scaling, which
is what the report's study is about.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.ipopt import IpoptResult, solve_ipopt
from envs.static_pose import IPOPT_OPTIONS, SmoothCriterion, StaticModel, activation_bounds, per_muscle

REPORT_PRESCALE = 10.0
"""The report's manual objective prescale (Eq. 14 and Figure 29)."""

CRITERIA = {
    "poly": "sum (c F/Fmax)^p over forces, c = scale (Eq. 10)",
    "poly-scaled": "poly with c = 10 (Eq. 14)",
    "maxnorm": "(sum (c F/Fmax)^p)^(1/p) over forces (Eq. 15, 16)",
    "minmax": "min c s subject to F/Fmax <= s, slack s (Eq. 17-24); p unused",
    "activation": "OpenSim's sum (c a)^p over activations, c = scale (Eq. 26)",
    "activation-scaled": "activation with c = 10 (Figure 29)",
}
"""Criterion name -> formula; ``c`` multiplies every activation in the criterion."""


@dataclass(frozen=True)
class _Criterion:
    kind: str  # "poly", "maxnorm" or "minmax"
    force_variables: bool  # True: IPOPT solves for F in N; False: for a = F / Fmax
    prescale: float | None  # fixed by the name, or None to take the caller's scale


_CRITERIA = {
    "poly": _Criterion("poly", True, None),
    "poly-scaled": _Criterion("poly", True, REPORT_PRESCALE),
    "maxnorm": _Criterion("maxnorm", True, None),
    "minmax": _Criterion("minmax", True, None),
    "activation": _Criterion("poly", False, None),
    "activation-scaled": _Criterion("poly", False, REPORT_PRESCALE),
}


def holmberg_factor(p: float) -> float:
    """Fmax factor of each half of a muscle split in two that leaves the polynomial criterion of
    order p unchanged: ``2^((1 - p) / p)`` (Eq. 25; Holmberg and Klarbring 2012)."""
    return 2.0 ** ((1.0 - p) / p)


LEG = StaticModel(
    name="leg",
    muscle_names=("Ilio", "Glut", "Hams", "Rect", "Vast", "Gast", "Sol", "Tib"),
    dof_names=("hip", "knee", "ankle"),
    moment_arms=[[0.050, -0.062, -0.072, 0.034, 0.000, 0.000, 0.000, 0.000],
                 [0.000, 0.000, -0.034, 0.050, 0.042, -0.020, 0.000, 0.000],
                 [0.000, 0.000, 0.000, 0.000, 0.000, -0.053, -0.053, 0.037]],
    max_forces=[1917, 1967, 3878, 1718, 8531, 2596, 3734, 1233],
    targets=[-50.0, 50.0, -50.0],
)
"""The report's 3-joint, 8-muscle leg (Figure 20, Eq. 5); PCSA = Fmax / 25e4 N/m^2, and
sigma_max cancels from the criterion (Eq. 8 to 9)."""


@dataclass
class StaticResult:
    """One static optimization: forces (N), activations F / Fmax, achieved moments D F (N m) and
    the IPOPT solve they come from."""

    model: str
    criterion: str
    p: float | None
    """Exponent; None for minmax."""
    prescale: float
    forces: np.ndarray
    activations: np.ndarray
    moments: np.ndarray
    targets: np.ndarray
    ipopt: IpoptResult
    """The solve: its objective (the criterion in IPOPT's variables), status, iterations, wall time."""

    @property
    def moment_error(self) -> float:
        """max |D F - M| in N m."""
        return float(np.max(np.abs(self.moments - self.targets)))


class _MinmaxProblem:
    """``min c s`` over ``(x, s)`` subject to ``A x = M`` and ``x_i / u_i - s <= 0``."""

    def __init__(self, matrix: np.ndarray, unit: np.ndarray, prescale: float):
        n_dof, n_mus = matrix.shape
        self._matrix, self._unit, self._c = matrix, unit, prescale
        jac = np.block([[matrix, np.zeros((n_dof, 1))], [np.diag(1.0 / unit), -np.ones((n_mus, 1))]])
        self._rows, self._cols = np.nonzero(jac)
        self._values = jac[self._rows, self._cols]

    def objective(self, x):
        return self._c * x[-1]

    def gradient(self, x):
        grad = np.zeros_like(x)
        grad[-1] = self._c
        return grad

    def constraints(self, x):
        return np.concatenate([self._matrix @ x[:-1], x[:-1] / self._unit - x[-1]])

    def jacobianstructure(self):
        return self._rows, self._cols

    def jacobian(self, x):
        return self._values


def solve_static(model: StaticModel, criterion: str = "activation", p: float = 2.0, scale: float = 1.0,
                 lower=None, upper=None, x0=None) -> StaticResult:
    """Minimize ``criterion`` (one of :data:`CRITERIA`) subject to ``D F = M`` and
    ``lower <= F / Fmax <= upper``, with IPOPT.

    ``p`` is the exponent (>= 1; unused by minmax), ``scale`` the prescale c of ``poly``,
    ``maxnorm``, ``minmax`` and ``activation`` (the ``-scaled`` names fix c = 10). ``lower`` and
    ``upper`` are activation bounds per muscle or scalars (default 0 and 1, within [0, 1]); ``x0``
    is the initial activation per muscle (default ``lower``, as OpenSim starts from zero
    activation). Bad arguments and unreachable targets raise ValueError; an IPOPT failure does not
    (see ``ipopt.success`` and ``ipopt.status_name``).
    """
    if criterion not in _CRITERIA:
        raise ValueError(f"unknown criterion {criterion!r}; valid: {', '.join(CRITERIA)}")
    spec = _CRITERIA[criterion]
    if not (np.isfinite(p) and p >= 1.0):
        raise ValueError(f"exponent p must be finite and >= 1, got {p}")
    if not (np.isfinite(scale) and scale > 0.0):
        raise ValueError(f"scale must be finite and > 0, got {scale}")
    if spec.prescale is not None and scale != 1.0:
        raise ValueError(f"criterion {criterion!r} fixes the prescale at {spec.prescale:g}; "
                         f"use {criterion.removesuffix('-scaled')!r} with scale={scale:g} instead")
    prescale = scale if spec.prescale is None else spec.prescale

    n = model.n_muscles
    a_min, a_max = activation_bounds(model, lower, upper)
    a0 = a_min if x0 is None else per_muscle(x0, 0.0, "x0", n)

    unit = model.max_forces if spec.force_variables else np.ones(n)
    matrix = model.moment_arms * (model.max_forces / unit)
    options = dict(IPOPT_OPTIONS, jac_c_constant="yes")
    if spec.kind == "minmax":
        problem = _MinmaxProblem(matrix, unit, prescale)
        start = np.append(a0 * unit, a0.max())
        x_lb, x_ub = np.append(a_min * unit, 0.0), np.append(a_max * unit, np.inf)
        c_lb, c_ub = np.concatenate([model.targets, np.full(n, -np.inf)]), np.concatenate([model.targets, np.zeros(n)])
        options.update(jac_d_constant="yes", grad_f_constant="yes")
    else:
        problem = SmoothCriterion(matrix, unit, p, prescale, root=spec.kind == "maxnorm")
        start = a0 * unit
        x_lb, x_ub = a_min * unit, a_max * unit
        c_lb = c_ub = model.targets
    result = solve_ipopt(problem, start, x_lb, x_ub, c_lb, c_ub, options)

    activations = result.x[:n] / unit
    forces = activations * model.max_forces
    return StaticResult(
        model=model.name, criterion=criterion, p=None if spec.kind == "minmax" else float(p),
        prescale=prescale, forces=forces, activations=activations, moments=model.moment_arms @ forces,
        targets=model.targets.copy(), ipopt=result,
    )
