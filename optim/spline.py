"""The report's excitation parameterization: a cubic spline per muscle through K knots.

Per muscle, K equally spaced knots over [0, T] (Arm28: K = 5); the first knot is fixed at the
static-pose activation, the other K - 1 are free, so Arm28 has 8 x 4 = 32 parameters. The spline is
SciPy's ``CubicSpline`` (not-a-knot ends; K = 3 gives the parabola through the knots), evaluated at
the start of each control interval and held over it, then clipped to [0, 1].

Interpolation is linear in the knot values, so the spline is a fixed matrix ``W`` (n_controls x K):
``excitation[:, m] = clip(W @ knots[:, m], 0, 1)``. Everything is one matrix product for a whole
batch, and collocation can impose the spline as linear constraints through ``W``.

Parameter layout (muscle-major): ``params[m * (K - 1) + k]`` is knot ``k + 1`` of muscle ``m``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from envs.task import CompiledTask


@dataclass(frozen=True)
class SplineParameterization:
    task: CompiledTask
    n_knots: int = 5
    lower: float = 0.0
    """Lower bound of the free knots (the report's own runs used 0.05)."""
    upper: float = 1.0

    def __post_init__(self):
        if int(self.n_knots) != self.n_knots or self.n_knots < 2:
            raise ValueError(f"n_knots must be an integer >= 2, got {self.n_knots}")
        if not (np.isfinite(self.lower) and np.isfinite(self.upper) and 0.0 <= self.lower < self.upper <= 1.0):
            raise ValueError(f"knot bounds must satisfy 0 <= lower < upper <= 1, got ({self.lower}, {self.upper})")
        knot_times = np.linspace(0.0, self.task.task.duration, self.n_knots)
        unit = np.eye(self.n_knots)
        basis = CubicSpline(knot_times, unit, axis=0)(self.task.control_times[:-1])
        object.__setattr__(self, "basis", np.asarray(basis))
        object.__setattr__(self, "knot_times", knot_times)

    @property
    def n_params(self) -> int:
        return self.task.n_muscles * (self.n_knots - 1)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.full(self.n_params, self.lower), np.full(self.n_params, self.upper)

    def check(self, params) -> np.ndarray:
        """(B, n_params) float array; a wrong length or NaN/inf raises ValueError."""
        x = np.asarray(params, dtype=float)
        if x.ndim == 1:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.n_params:
            raise ValueError(f"parameter vector must have length {self.n_params} "
                             f"({self.task.n_muscles} muscles x {self.n_knots - 1} free knots), got shape {np.shape(params)}")
        if not np.all(np.isfinite(x)):
            raise ValueError("parameter vector contains NaN or inf")
        return x

    def knots(self, params) -> np.ndarray:
        """(B, K, n_muscles) knot values, the first row the static activations."""
        x = self.check(params)
        free = x.reshape(x.shape[0], self.task.n_muscles, self.n_knots - 1).transpose(0, 2, 1)
        first = np.broadcast_to(self.task.initial_activation, (x.shape[0], 1, self.task.n_muscles))
        return np.concatenate([first, free], axis=1)

    def excitations(self, params) -> np.ndarray:
        """(B, n_controls, n_muscles) excitations, clipped to [0, 1]."""
        return np.clip(np.einsum("tk,bkm->btm", self.basis, self.knots(params)), 0.0, 1.0)

    def static_params(self) -> np.ndarray:
        """Every knot at the static activation: the excitations that hold the start pose."""
        return np.repeat(self.task.initial_activation, self.n_knots - 1)

    def fit(self, excitations) -> np.ndarray:
        """Knots (within the bounds) whose CLIPPED spline best fits an excitation series (n_controls x
        n_muscles) in least squares. Per muscle: the linear least-squares knots of the unclipped spline,
        then a bounded nonlinear least squares of ``clip(W k, 0, 1)`` from there, so that a series resting
        on 0 or 1 lets the spline pass beyond it instead of bending the spline towards it."""
        from scipy.optimize import least_squares, lsq_linear

        exc = np.asarray(excitations, dtype=float)
        if exc.shape != (self.task.n_controls, self.task.n_muscles):
            raise ValueError(f"excitations must have shape ({self.task.n_controls}, {self.task.n_muscles}), "
                             f"got {exc.shape}")
        fixed = self.basis[:, :1] * self.task.initial_activation[None, :]
        free_basis = self.basis[:, 1:]
        free = np.empty((self.task.n_muscles, self.n_knots - 1))
        for m in range(self.task.n_muscles):
            target = exc[:, m] - fixed[:, m]
            linear = lsq_linear(free_basis, target, bounds=(self.lower, self.upper)).x

            def residual(k, m=m):
                return np.clip(free_basis @ k + fixed[:, m], 0.0, 1.0) - exc[:, m]

            def jacobian(k, m=m):  # the clip's slope is 0 outside [0, 1]
                inside = np.abs(free_basis @ k + fixed[:, m] - 0.5) <= 0.5
                return free_basis * inside[:, None]

            # dogbox: an active-set method, it lands on knots at their bounds (trf creeps up to them)
            clipped = least_squares(residual, linear, jac=jacobian, bounds=(self.lower, self.upper),
                                    method="dogbox", xtol=1e-12, ftol=1e-12, gtol=1e-12)
            # the nonlinear fit starts from the linear one, so keep whichever fits the clipped series better
            free[m] = min((clipped.x, linear), key=lambda k: np.sum(residual(k) ** 2))
        return free.ravel()
