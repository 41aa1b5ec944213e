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
- Passive force-length: Thelen's ``(exp(KshapePassive (L - 1) / FmaxMuscleStrain) - 1) /
  (exp(KshapePassive) - 1)``; MuJoCo's quadratic-then-linear curve with its own ``lmax`` and
  ``fpmax`` (the bias parameters are separate from the gain parameters in a ``general``
  actuator) fitted over ``L`` in [1, 1.6], where Thelen's curve reaches Fmax. Beyond 1.6 Thelen's
  curve grows exponentially and MuJoCo's linearly: the deltoids reach such lengths only near the
  ends of the shoulder range.
- Force-velocity: at zero velocity Thelen's slope is ``(1 + 1/Af) / vmax`` (per optimal length per
  second) and MuJoCo's ``2 / vmax``; we match the slope (pitfall b), ``vmax_mj = 2 vmax / (1 +
  1/Af)`` (4.6 for vmax = 10, Af = 0.3), and the eccentric plateau ``fvmax = Flen``.
- Activation dynamics: both use ``tau = tau_act (0.5 + 1.5 a)`` when excitation exceeds
  activation and ``tau_deact / (0.5 + 1.5 a)`` otherwise. ``tausmooth`` blends the two over a band
  of excitation-minus-activation, so the dynamics are smooth for finite differences and
  collocation (pitfall h). Activation is clamped to [0.01, 1], as OpenSim clamps it (pitfall f).

Not captured: tendon compliance (Thelen's tendon strains 3.3 % at Fmax; with long tendons such as
BIClong's this shifts the fibre operating point), the pennation angle's change with fibre length,
the exact curve shapes above, and Thelen's linear extrapolation of the force-velocity curve.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.models import Muscle

# Least-squares fits of MuJoCo's curves to Thelen's (KshapeActive = 0.5, KshapePassive = 4,
# FmaxMuscleStrain = 0.6, the values of every muscle of both models); see module docstring.
ACTIVE_LMIN, ACTIVE_LMAX = -0.2246, 2.2246
PASSIVE_LMAX, PASSIVE_FPMAX = 2.2272, 1.6059
LENGTH_RANGE = (0.5, 1.5)  # MuJoCo's `range`: a convention once lengthrange is explicit
MIN_ACTIVATION = 0.01


@dataclass(frozen=True)
class MujocoMuscle:
    """The parameters of one MuJoCo ``general`` muscle actuator."""

    force: float
    lengthrange: tuple[float, float]
    gainprm: tuple[float, ...]
    biasprm: tuple[float, ...]
    dynprm: tuple[float, float, float]


def thelen_to_mujoco(muscle: Muscle, tausmooth: float) -> MujocoMuscle:
    for name, want in (("kshape_active", 0.5), ("kshape_passive", 4.0), ("fmax_muscle_strain", 0.6)):
        if not np.isclose(getattr(muscle, name), want):
            raise ValueError(f"{muscle.name}: {name}={getattr(muscle, name)} differs from the fitted curves' {want}")
    force = muscle.max_isometric_force * np.cos(muscle.pennation_angle)
    lopt, lslack = muscle.optimal_fiber_length, muscle.tendon_slack_length
    lengthrange = (lslack + lopt * LENGTH_RANGE[0], lslack + lopt * LENGTH_RANGE[1])
    vmax = 2.0 * muscle.max_contraction_velocity / (1.0 + 1.0 / muscle.af)
    # fpmax is unused by the gain but must be positive to compile.
    gainprm = (*LENGTH_RANGE, force, 1.0, ACTIVE_LMIN, ACTIVE_LMAX, vmax, PASSIVE_FPMAX, muscle.flen)
    biasprm = (*LENGTH_RANGE, force, 1.0, ACTIVE_LMIN, PASSIVE_LMAX, vmax, PASSIVE_FPMAX, muscle.flen)
    dynprm = (muscle.activation_time_constant, muscle.deactivation_time_constant, tausmooth)
    return MujocoMuscle(force, lengthrange, gainprm, biasprm, dynprm)


def thelen_active_force_length(L):
    return np.exp(-((np.asarray(L) - 1.0) ** 2) / 0.5)


def thelen_passive_force_length(L):
    L = np.asarray(L, dtype=float)
    return np.where(L > 1.0, (np.exp(4.0 * (L - 1.0) / 0.6) - 1.0) / (np.exp(4.0) - 1.0), 0.0)
