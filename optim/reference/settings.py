"""How a toss reference is computed (:class:`ReferenceSettings`, all of it part of the cache key)
and the constants that the transcription, the multi-start strategy and the cache share."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from envs.task import TossTask
from optim.segments import TRANSITION_EPS

VERSION = 12
"""Bumped when the method changes what it returns; part of the cache key."""
HESSIANS = ("block-bfgs", "finite-difference", "limited-memory")
ITERATE_TOL = 1e-6
"""Constraint violation (scaled defects, rad, m) up to which an iterate is a candidate trajectory."""
HOLD_STEPS = 5
"""Physics steps per transition derivative of the joint rows (``Segments.linearize``: linear in
time in between, the muscles' rows closed form at every step). Evidence: ``docs/decisions.md``, reference constants."""
SCREEN_RANK_VIOLATION = 0.1
"""A screen's objective ranks its guess if its violation is at most this (scaled defects, rad, m):
a screen cut at ``screen_iterations`` is still infeasible (Arm28 (b), iteration 100: 2e-3 to 3e-2).
Evidence: ``docs/decisions.md``, reference constants."""
START_WINDOW_S = 0.05
"""A coordinate that starts on its bound keeps the bound itself, not bound + margin, this long."""
PATH_SHARPNESS = 1e4
"""rho (per rad or m) of the smooth max and min that bound the angles over a segment's inner steps
(``MultipleShooting._path``); None: one constraint row per step. Evidence: ``docs/decisions.md``, reference constants."""
REPLAY_TOL = 0.01
"""The replayed objective must be within this relative error of the method's own."""


def check_sharpness(value) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                              or not (np.isfinite(value) and value > 0)):
        raise ValueError(f"path_sharpness must be None or a positive number, got {value!r}")


@dataclass(frozen=True)
class ReferenceSettings:
    """How a reference is computed; all of it is part of the cache key."""

    spline: bool = False
    """False: reference (a), free excitations; True: reference (b), the spline's knots."""
    n_knots: int = 5
    block: int = 4
    """Control intervals per shooting segment (nodes every ``block`` x 10 ms; the excitations still
    change every 10 ms and the joint ranges hold at every physics step). Which optimum a solve
    finds depends on it. Fewer nodes cost the same transition derivatives (one call per physics step)
    and a smaller KKT system. Evidence: ``docs/decisions.md``, reference constants."""
    path_sharpness: float | None = PATH_SHARPNESS
    """Joint ranges inside a segment: smooth max and min per coordinate (rho, per rad), or None: a row
    per physics step (see ``PATH_SHARPNESS``). Either way every step stays within range."""
    hessian: str = "block-bfgs"
    hold_steps: int = HOLD_STEPS
    """Physics steps per transition derivative of the joint rows (``HOLD_STEPS``; 1: every step)."""
    differences: str = "forward"
    """Transition derivatives: ``forward`` (half the cost of ``central``; measured on Arm28 (b), block 1, from
    the static guess and four random ones, step 1e-6, 500 iterations without the stall stop: forward
    4 of 5 at 7.350-7.354 m/s, central 2 of 5, the others at 7.244)."""
    stall_iterations: int = 20
    stall_tol: float = 1e-4
    """A solve stops when its best replay and its iterates stayed this close this long (``on_iterate``). Evidence: ``docs/decisions.md``, reference constants."""
    n_guesses: int = 5
    cmaes_guesses: int = 2
    """Of the guesses after the static one, this many start from a short CMA-ES search over the
    spline knots (seeds ``seed``, ``seed + 1``, ...), the rest are random perturbations."""
    cmaes_rollouts: int = 300
    """Rollouts of each CMA-ES search. A short search starts IPOPT from a rougher toss, which is as
    good a start, and more diverse. Evidence: ``docs/decisions.md``, reference constants."""
    screen_iterations: int = 70
    """A screen (:func:`screen_guess`) stops here; a polish goes on from there. Evidence: ``docs/decisions.md``, reference constants."""
    polish_guesses: int = 2
    """Of the screened guesses (:func:`screen_guess`), this many, the best by their screen, are solved on
    (:func:`polish_guess`); then one more per worker at a time while the best is
    unconfirmed. Two can confirm each other."""
    extra_guesses: int = 5
    """At most this many more guesses (see ``hop_amplitude``), a round of one per worker at a time,
    while the best replay is unconfirmed: no second independent guess (a hop is not one) within
    ``confirm_tol`` (relative) of it."""
    confirm_tol: float = 1e-3
    hop_amplitude: float = 0.1
    """(b): confirming rounds alternate a hop from the best solve (its knots + U(-a, a), shrunk by
    halves until the toss is feasible) with a new CMA-ES seed: the hop tells a solve stopped short
    from a local optimum (Arm26, block 1: four hops from a 2.258 m/s best gave 2.255 to 2.279), the seed
    looks for other optima. (a) takes seeds only: the free optimum sits on a knife edge, and on
    Arm28 hops of its excitations started infeasible and ended at 5.1 and 7.3 m/s after 500 iterations."""
    fit_free_round: bool = True
    """(b): if still unconfirmed after its rounds, one more round: the spline fits of the best solves of
    a free reference (a) solved from this (b)'s best and its own guesses (it costs that (a);
    ``FIT_FREE_*``). A fit is as independent as its (a) solve's start. Evidence: ``docs/decisions.md``, reference constants."""
    seed: int = 0
    guess_amplitude: float = 0.3
    """Random guesses: static knots + U(-a, a), shrunk by halves until the arm stays in range. Starts
    that leave the ranges do not converge: Arm28 (b), five unshrunk a = 0.3 starts (violations 0.09 to
    0.3 rad), none reached a feasible iterate (four hit 500 iterations, one failed restoration)."""
    warm_from_spline: bool = True
    """(a): the best (b) is one more guess, so that (a) >= (b)."""
    warm_guesses: int | None = None
    """(a): the guesses of that (b) (None: ``n_guesses``), so that (a) can use fewer of its own."""
    max_iter: int = 500
    tol: float = 1e-6
    margin: float = 1e-6
    mu_init: float | None = None
    """IPOPT's initial barrier parameter; None: 1e-5 for (b), 1e-3 for (a) (see :meth:`ipopt_options`)."""

    def validate(self) -> None:
        if self.hessian not in HESSIANS:
            raise ValueError(f"unknown hessian {self.hessian!r}; choose from {', '.join(HESSIANS)}")
        if self.differences not in TRANSITION_EPS:
            raise ValueError(f"unknown differences {self.differences!r}; choose from {', '.join(TRANSITION_EPS)}")
        check_sharpness(self.path_sharpness)
        if self.warm_guesses is not None and (isinstance(self.warm_guesses, bool)
                                              or int(self.warm_guesses) != self.warm_guesses or self.warm_guesses < 1):
            raise ValueError(f"warm_guesses must be None or a positive integer, got {self.warm_guesses!r}")
        for name in ("n_knots", "block", "n_guesses", "max_iter", "seed", "stall_iterations", "cmaes_guesses",
                     "cmaes_rollouts", "extra_guesses", "hold_steps", "polish_guesses", "screen_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value:
                raise ValueError(f"{name} must be an integer, got {value!r}")
        if min(self.n_knots - 1, self.block, self.n_guesses, self.max_iter, self.stall_iterations, self.hold_steps,
               self.polish_guesses, self.screen_iterations) < 1:
            raise ValueError("need n_knots >= 2, block >= 1, n_guesses >= 1, max_iter >= 1, stall_iterations >= 1, "
                             "hold_steps >= 1, polish_guesses >= 1 and screen_iterations >= 1")
        if self.cmaes_guesses < 0 or self.cmaes_rollouts < 1 or self.extra_guesses < 0:
            raise ValueError("need cmaes_guesses >= 0, cmaes_rollouts >= 1 and extra_guesses >= 0")
        for name in ("guess_amplitude", "tol", "margin", "mu_init", "stall_tol", "confirm_tol", "hop_amplitude"):
            value = getattr(self, name)
            if name == "mu_init" and value is None:
                continue
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.tol <= 0 or self.mu_init == 0:
            raise ValueError("tol and mu_init must be positive")

    def warm_settings(self) -> "ReferenceSettings":
        """The settings of the (b) that warm-starts this (a)."""
        return replace(self, spline=True, n_guesses=self.warm_guesses or self.n_guesses, warm_guesses=None)

    def ipopt_options(self) -> dict:
        """IPOPT options; measured on Arm28 from the static guess (2-s toss, one run each, block 1, central
        transition differences):

        - monotone barrier (the adaptive rule wandered, mu fell to 1e-11 with tiny steps);
        - mu_init: (b) 1e-5: 7.183 m/s in 264 iterations (1e-3: 7.176 in 371; 1e-4 stopped at a
          barrier plateau); (a) 1e-3: 8.109 m/s (1e-5: stuck at 6.04); again with block 4 and forward
          differences ((b) static guess, a row per inner step): 1e-5: 7.372, 1e-4: 7.074,
          1e-3: 7.233; with the smooth path bounds 1e-6 and 1e-7 found no feasible iterate in 500;
        - mu stays at mu_init: the solves stall before the barrier problem is solved to
          ``barrier_tol_factor`` (10) x mu. barrier_tol_factor 1e3 lets mu fall: Arm28 (b) 7.419 m/s
          in 107 s against 7.406 in 79 s, but (a) then left the 8.10 optimum (best 8.080, 1 of 11
          guesses, 437 s), so it stays at IPOPT's default;
        - tight defects (the unstable arm amplifies them in the replay);
        - 'acceptable' once the objective has stalled (relative 1e-6) for 10 iterations with the
          defects below 1e-8 and the complementarity below 1e-4: the dual infeasibility stalls
          near 1e-3 to 1e-1 (difference noise times the large multipliers of the unstable
          dynamics; the kinks of the clipped spline and of the activation clamp), which keeps
          the barrier parameter near 1e-5 to 3e-5 and IPOPT's own test from passing.
        """
        mu_init = self.mu_init if self.mu_init is not None else (1e-5 if self.spline else 1e-3)
        options = {"tol": self.tol, "max_iter": int(self.max_iter), "mu_init": mu_init,
                   "constr_viol_tol": 1e-8, "acceptable_constr_viol_tol": 1e-8, "acceptable_tol": 1e10,
                   "acceptable_compl_inf_tol": 1e-4, "acceptable_obj_change_tol": 1e-6, "acceptable_iter": 10}
        if self.hessian == "limited-memory":
            options["hessian_approximation"] = "limited-memory"
        return options


def checked_settings(task, settings) -> ReferenceSettings:
    if not isinstance(task, TossTask):
        raise ValueError(f"task must be an envs.task.TossTask, got {type(task).__name__}")
    settings = ReferenceSettings() if settings is None else settings
    if not isinstance(settings, ReferenceSettings):
        raise ValueError(f"settings must be a ReferenceSettings, got {type(settings).__name__}")
    settings.validate()
    return settings
