"""Mapping of OpenSim's Thelen 2003 muscle onto MuJoCo's muscle actuator (rigid tendon).

MuJoCo's muscle (``dyntype/gaintype/biastype = muscle``) has force
``F = -F0 * (FL(L) * FV(V) * act + FP(L))`` with normalised fibre length ``L`` and velocity ``V``.
The mapping, per muscle:

- ``F0 = max_isometric_force * cos(pennation_at_optimal)``: the fibre force projected on the
  tendon at optimal length (pitfall e: the pennation angle is otherwise ignored).
- Normalised length ``L = (l_MT - l_slack) / l_opt``: the tendon is rigid, all of the path's length
  beyond the tendon slack length is fibre. MuJoCo computes ``L = range0 + (l - lr0) / L0`` with
  ``L0 = (lr1 - lr0) / (range1 - range0)``, so we set the actuator's ``lengthrange`` to
  ``l_slack + l_opt * range`` (then ``L0 = l_opt``); ``range`` itself is then only a convention.
- Active force-length: Thelen's Gaussian ``exp(-(L - 1)^2 / KshapeActive)``; MuJoCo's piecewise
  quadratic bump on ``[lmin, lmax]`` is least-squares fitted to it over ``L`` in [0, 2]
  (MuJoCo's defaults 0.5/1.6 are far narrower, pitfall a).
- Passive force-length: Thelen's fibre curve ``(exp(KshapePassive (L_f - 1) / FmaxMuscleStrain) -
  1) / (exp(KshapePassive) - 1)`` acts in series with Thelen's compliant tendon, which stretches
  under the passive force; as a function of the rigid-tendon length ``L`` the series element is
  far softer than the fibre curve alone beyond ``L = 1.5`` (e.g. DeltPost at ``L = 2``: 8.3 Fmax,
  not 14.6). :func:`series_passive_force_length` solves that equilibrium, and per muscle it is
  least-squares fitted (relative error, ``L`` in [1, 2]) by MuJoCo's quadratic-then-linear passive
  curve (the bias parameters of a ``general`` actuator, separate from the gain's, ``lmax = 3``, its
  own ``fpmax``) plus a linear spring on the tendon beyond a fitted length (MuJoCo's tendon
  ``stiffness`` with a ``springlength`` dead band): three numbers per muscle, 10 to 15 % RMS
  relative error where one MuJoCo curve alone is off by a factor of 2 at ``L = 1.25`` and 5 at 2.
- Force-velocity: at zero velocity Thelen's slope is ``(1 + 1/Af) / vmax`` (per optimal length per
  second) and MuJoCo's ``2 / vmax``; we match the slope (pitfall b), ``vmax_mj = 2 vmax / (1 +
  1/Af)`` (4.6 for vmax = 10, Af = 0.3), and the eccentric plateau ``fvmax = Flen``.
- Activation dynamics: both use ``tau = tau_act (0.5 + 1.5 a)`` when excitation exceeds
  activation and ``tau_deact / (0.5 + 1.5 a)`` otherwise. ``tausmooth`` blends the two over a band
  of excitation-minus-activation, so the dynamics are smooth for finite differences and
  collocation (pitfall h). MuJoCo clamps the activation state to [0.01, 1]; OpenSim clamps only
  the activation its rate and force use, so below 0.01 excitation its state keeps falling and a
  later rise is delayed (the compliant model, ``envs.thelen``, follows OpenSim; this one does not).

Not captured: tendon compliance (Thelen's tendon strains 3.3 % at Fmax; with long tendons such as
BIClong's this shifts the fibre operating point), the pennation angle's change with fibre length,
the exact curve shapes above, and Thelen's linear extrapolation of the force-velocity curve.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from envs.models import Muscle

# Least-squares fits of MuJoCo's curves to Thelen's (KshapeActive = 0.5, KshapePassive = 4,
# FmaxMuscleStrain = 0.6, the values of every muscle of both models); see module docstring.
ACTIVE_LMIN, ACTIVE_LMAX = -0.2246, 2.2246
PASSIVE_LMAX = 3.0  # MuJoCo's passive curve: quadratic on [1, 2], then linear
LENGTH_RANGE = (0.5, 1.5)  # MuJoCo's `range`: a convention once lengthrange is explicit
MIN_ACTIVATION = 0.01


@dataclass(frozen=True)
class MujocoMuscle:
    """The parameters of one MuJoCo ``general`` muscle actuator and of its tendon's passive spring."""

    force: float
    lengthrange: tuple[float, float]
    gainprm: tuple[float, ...]
    biasprm: tuple[float, ...]
    dynprm: tuple[float, float, float]
    tendon_stiffness: float
    """N/m, acting beyond ``tendon_springlength``."""
    tendon_springlength: float


def thelen_to_mujoco(muscle: Muscle, tausmooth: float) -> MujocoMuscle:
    for name, want in (("kshape_active", 0.5), ("kshape_passive", 4.0), ("fmax_muscle_strain", 0.6)):
        if not np.isclose(getattr(muscle, name), want):
            raise ValueError(f"{muscle.name}: {name}={getattr(muscle, name)} differs from the fitted curves' {want}")
    force = muscle.max_isometric_force * np.cos(muscle.pennation_angle)
    lopt, lslack = muscle.optimal_fiber_length, muscle.tendon_slack_length
    lengthrange = (lslack + lopt * LENGTH_RANGE[0], lslack + lopt * LENGTH_RANGE[1])
    vmax = 2.0 * muscle.max_contraction_velocity / (1.0 + 1.0 / muscle.af)
    fpmax, spring_start, spring_slope = fit_passive(lslack / lopt, muscle.fmax_tendon_strain)
    # fpmax is unused by the gain but must be positive to compile.
    gainprm = (*LENGTH_RANGE, force, 1.0, ACTIVE_LMIN, ACTIVE_LMAX, vmax, fpmax, muscle.flen)
    biasprm = (*LENGTH_RANGE, force, 1.0, ACTIVE_LMIN, PASSIVE_LMAX, vmax, fpmax, muscle.flen)
    dynprm = (muscle.activation_time_constant, muscle.deactivation_time_constant, tausmooth)
    return MujocoMuscle(force, lengthrange, gainprm, biasprm, dynprm,
                        tendon_stiffness=spring_slope * force / lopt, tendon_springlength=lslack + lopt * spring_start)


def mujoco_passive_force_length(L, fpmax: float, spring_start: float, spring_slope: float):
    """MuJoCo's passive curve (lmax = PASSIVE_LMAX) plus the tendon spring, in units of F0."""
    L = np.asarray(L, dtype=float)
    b = 0.5 * (1.0 + PASSIVE_LMAX)
    x = (L - 1.0) / (b - 1.0)
    curve = np.where(L <= 1.0, 0.0, np.where(L <= b, 0.5 * fpmax * x * x, fpmax * (0.5 + (L - b) / (b - 1.0))))
    return curve + np.where(L > spring_start, spring_slope * (L - spring_start), 0.0)


def thelen_tendon_force(strain, fmax_tendon_strain: float = 0.033):
    """Thelen 2003's tendon force-strain curve (exponential toe, then linear), in units of Fmax."""
    strain = np.asarray(strain, dtype=float)
    toe_strain, k_toe, f_toe = 0.609 * fmax_tendon_strain, 3.0, 0.33
    k_lin = 1.712 / fmax_tendon_strain
    toe = f_toe / (np.exp(k_toe) - 1.0) * (np.exp(k_toe * strain / toe_strain) - 1.0)
    return np.where(strain <= 0.0, 0.0, np.where(strain < toe_strain, toe, k_lin * (strain - toe_strain) + f_toe))


def series_passive_force_length(L, slack_ratio: float, fmax_tendon_strain: float = 0.033):
    """Passive force (units of Fmax) of Thelen's fibre in series with its tendon, against the
    rigid-tendon normalised length ``L = (l_MT - l_slack) / l_opt`` (pennation neglected).

    Equilibrium: tendon strain ``e`` with ``F_tendon(e) = F_passive(L - slack_ratio * e)``, where
    ``slack_ratio = l_slack / l_opt``; solved by bisection (the difference rises with ``e``).
    """
    L = np.asarray(L, dtype=float)
    lo, hi = np.zeros_like(L), np.maximum(L - 1.0, 0.0) / slack_ratio + 1e-12
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        above = thelen_tendon_force(mid, fmax_tendon_strain) > thelen_passive_force_length(L - slack_ratio * mid)
        hi, lo = np.where(above, mid, hi), np.where(above, lo, mid)
    return thelen_passive_force_length(L - slack_ratio * 0.5 * (lo + hi))


@lru_cache(maxsize=None)
def fit_passive(slack_ratio: float, fmax_tendon_strain: float) -> tuple[float, float, float]:
    """(fpmax, spring start L, spring slope per unit L) fitted to the series passive curve."""
    from scipy.optimize import least_squares

    L = np.linspace(1.0, 2.0, 101)
    target = series_passive_force_length(L, slack_ratio, fmax_tendon_strain)

    def residual(p):
        return (mujoco_passive_force_length(L, *p) - target) / (target + 0.05)

    fit = least_squares(residual, x0=(2.8, 1.57, 8.0), bounds=([0.01, 1.0, 0.0], [20.0, 2.0, 100.0]))
    return tuple(float(v) for v in fit.x)


def thelen_active_force_length(L):
    return np.exp(-((np.asarray(L) - 1.0) ** 2) / 0.5)


def thelen_passive_force_length(L):
    L = np.asarray(L, dtype=float)
    return np.where(L > 1.0, (np.exp(4.0 * (L - 1.0) / 0.6) - 1.0) / (np.exp(4.0) - 1.0), 0.0)
