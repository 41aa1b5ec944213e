"""Finite-difference derivatives whose perturbed points all go to the engine as one batch.

For ``f: R^n -> R^k`` at ``x`` inside the box ``[lb, ub]``, a :class:`Stencil` lists the base
point and every perturbed point (rows of ``points``) and a weight matrix ``W`` (n x P) so that the
Jacobian is ``J = (W @ F).T`` with ``F`` (P x k) the function values at the points. So one
``evaluate(points)`` call serves the whole gradient and constraint Jacobian.

Schemes, per coordinate i with step h (parameter units), e_i the unit vector:

- ``forward``: ``(f(x + h e_i) - f(x)) / h``; where ``x_i + h > ub_i`` the step is taken
  backwards, ``(f(x) - f(x - h e_i)) / h``. 1 + n points (33 for Arm28); error O(h).
- ``central``: ``(f(x + h e_i) - f(x - h e_i)) / 2h``; where a step would leave the box, the
  one-sided second-order formula towards the interior, ``(-3 f(x) + 4 f(x + s e_i) - f(x + 2 s e_i))
  / 2s`` with ``s = +-h``, so the batch keeps 1 + 2n points (65 for Arm28); error O(h^2).

For ``x`` in the box no point leaves it: the spline's knot bounds are hard (excitations are clipped
to [0, 1] after interpolation, so a step across a bound would see a kink, not the derivative).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from optim.segments import Endpoint, Segments

DIFFERENCES = ("forward", "central")


@dataclass(frozen=True)
class Stencil:
    """Points (P, n), base point first, and weights (n, P): ``J = (weights @ values).T``."""

    points: np.ndarray
    weights: np.ndarray

    def jacobian(self, values: np.ndarray) -> np.ndarray:
        """(k, n) Jacobian from ``values`` (P, k) at :attr:`points` (or (P,) for a scalar f -> (n,))."""
        values = np.asarray(values, dtype=float)
        if values.shape[0] != self.points.shape[0]:
            raise ValueError(f"need {self.points.shape[0]} values, one per stencil point, got {values.shape[0]}")
        return (self.weights @ values).T


def stencil(x, lb, ub, scheme: str = "forward", step: float = 1e-4) -> Stencil:
    """The finite-difference points and weights at ``x`` in ``[lb, ub]`` (see the module docstring)."""
    if scheme not in DIFFERENCES:
        raise ValueError(f"unknown difference scheme {scheme!r}; choose one of {DIFFERENCES}")
    x = np.asarray(x, dtype=float)
    n = x.size
    lb, ub = np.broadcast_to(np.asarray(lb, float), (n,)), np.broadcast_to(np.asarray(ub, float), (n,))
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"finite-difference step must be positive and finite, got {step}")
    # Box widths of 2h (forward) and 3h (central) guarantee that one side always fits.
    if np.any(ub - lb < (2 if scheme == "forward" else 3) * step):
        raise ValueError(f"finite-difference step {step} does not fit between the bounds ({scheme})")
    eye = np.eye(n)
    up = x + (1 if scheme == "forward" else 2) * step <= ub  # the +h (central: +2h) point stays inside
    if scheme == "forward":
        signed = np.where(up, step, -step)
        points = np.vstack([x, x + eye * signed[:, None]])
        weights = np.hstack([-1.0 / signed[:, None], eye / signed[:, None]])
        return Stencil(points, weights)
    interior = (x - step >= lb) & (x + step <= ub)
    # Central where both sides fit; else one-sided second order towards the interior (sign s).
    s = np.where(interior, step, np.where(up, step, -step))
    second = np.where(interior, -1.0, 2.0)  # the other point: x - h e_i, or x + 2 s e_i
    points = np.vstack([x, x + eye * s[:, None], x + eye * (second * s)[:, None]])
    w_base = np.where(interior, 0.0, -3.0 / (2 * s))
    w_near = np.where(interior, 1.0 / (2 * s), 4.0 / (2 * s))
    w_far = np.where(interior, -1.0 / (2 * s), -1.0 / (2 * s))
    weights = np.hstack([w_base[:, None], eye * w_near[:, None], eye * w_far[:, None]])
    return Stencil(points, weights)


def finite_difference(fun: Callable[[np.ndarray], np.ndarray], x, lb=-np.inf, ub=np.inf,
                      scheme: str = "forward", step: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """``(f(x), J)`` from one call ``fun(points (P, n)) -> (P, k)``; ``J`` is (k, n)."""
    st = stencil(x, lb, ub, scheme, step)
    values = np.asarray(fun(st.points), dtype=float)
    return values[0], st.jacobian(values)


@dataclass(frozen=True)
class PathLinearization:
    """One rollout of the whole horizon and its derivatives with respect to the spline's knots."""

    q_path: np.ndarray
    """(steps + 1, nq) joint angles at every physics step, t = 0 .. T."""
    q_path_jacobian: np.ndarray
    """(steps + 1, nq, n_params); the row at t = 0 is zero (the start is fixed)."""
    endpoint: np.ndarray
    """(2,) objective point's x position (m) and vertical velocity (m/s) at T."""
    endpoint_jacobian: np.ndarray
    """(2, n_params)."""


class TransitionDerivatives:
    """Derivatives of a whole toss with respect to the knots from MuJoCo's one-step transition
    derivatives (``optim.segments.Segments.linearize``: ``mjd_transitionFD`` at every physics step,
    central, chained over ONE segment of the whole horizon from the static start), times the
    spline's basis. Accurate to ~1e-9 where finite differences of whole rollouts reach ~1e-5.

    The excitations are ``clip(W K, 0, 1)``: where the spline is clipped, its derivative is 0.
    Cost: the nominal rollout plus 2 nx perturbed steps per physics step (the excitation columns are
    closed form, ``optim.segments.muscle_step_derivatives``; else 2 (nx + nu)), i.e. 25 rollouts of
    Arm28 (:attr:`rollouts_per_call`), on one thread.
    """

    def __init__(self, spline):
        task = spline.task
        self.spline = spline
        self.segments = Segments(task, block=task.n_controls, nthread=1, centered=True)
        self.endpoint = Endpoint(task)
        nm, n_free = task.n_muscles, spline.n_knots - 1
        # dU[t, m] / dK[m' n_free + i] = W[t, 1 + i] if m == m' (the unclipped spline), rows (t, m) row-major
        basis = np.zeros((task.n_controls, nm, nm, n_free))
        basis[:, np.arange(nm), np.arange(nm), :] = spline.basis[:, None, 1:]
        self._knot_basis = basis.reshape(task.n_controls * nm, nm * n_free)
        self._x0 = task.initial_state[self.segments.state_index]
        differenced = self.segments.nx + (0 if self.segments.closed_form_muscles else task.model.nu)
        self.rollouts_per_call = 1 + 2 * differenced

    def linearize(self, params) -> PathLinearization:
        spline, seg = self.spline, self.segments
        unclipped = spline.basis @ spline.knots(params)[0]  # (n_controls, nm)
        passes = ((unclipped >= 0.0) & (unclipped <= 1.0)).ravel()
        end, inner, d_end, d_inner = seg.linearize(self._x0[None], np.clip(unclipped, 0.0, 1.0)[None])
        du_dk = self._knot_basis * passes[:, None]
        d_state = d_end[0, :, seg.nx:] @ du_dk  # (nx, n_params); state order qpos, qvel, act
        nq, n = seg.nq, du_dk.shape[1]
        q_jac = np.concatenate([np.zeros((1, nq, n)), d_inner[0, :, :, seg.nx:] @ du_dk, d_state[None, :nq]])
        q_path = np.concatenate([self._x0[None, :nq], inner[0], end[:, :nq]])
        y = end[0, : seg.nq + seg.nv]
        endpoint_jacobian = self.endpoint.jacobian(y) @ d_state[: seg.nq + seg.nv]
        return PathLinearization(q_path, q_jac, self.endpoint.value(y), endpoint_jacobian)

    def close(self):
        self.segments.close()
