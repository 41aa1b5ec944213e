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
