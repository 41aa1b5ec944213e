"""How a toss reference is computed (:class:`ReferenceSettings`, all of it part of the cache key)
and the constants that the transcription, the multi-start strategy and the cache share."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from envs.task import TossTask
from optim.segments import TRANSITION_EPS

VERSION = 14
"""Bumped when the method, or the native muscle it simulates (``envs/native/thelen.c``), changes
what it returns; part of the cache key."""
REFERENCE_HESSIANS = ("block-bfgs", "finite-difference", "limited-memory")
ITERATE_TOL = 1e-6
"""Constraint violation (scaled defects, rad, m) up to which an iterate is a candidate trajectory."""
HOLD_STEPS = 5
"""Physics steps per transition derivative of the joint rows (``Segments.linearize``: linear in
time in between, the muscles' rows closed form at every step; docs/decisions.md#transition-derivatives)."""
SCREEN_RANK_VIOLATION = 0.1
"""A screen's objective ranks its guess if its violation is at most this (scaled defects, rad, m);
a screen is cut before it is feasible (docs/decisions.md#screens)."""
PATH_SHARPNESS = 1e4
"""rho (per rad or m) of the smooth max and min that bound the angles over a segment's inner steps
(``MultipleShooting._path``; docs/decisions.md#transcription)."""
REPLAY_TOL = 0.01
"""The replayed objective must be within this relative error of the method's own."""


def check_sharpness(value) -> None:
    """ValueError unless ``value`` is None or a positive finite number (a path sharpness)."""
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
    change every 10 ms and the joint ranges hold at every physics step). Which optimum a solve finds
    depends on it (docs/decisions.md#transcription)."""
    path_sharpness: float | None = PATH_SHARPNESS
    """Joint ranges inside a segment: smooth max and min per coordinate (rho, per rad), or None: a row
    per physics step. Either way every step stays within range."""
    hessian: str = "block-bfgs"
    """One of ``REFERENCE_HESSIANS`` (the NLP's blocks: ``optim.reference.nlp``)."""
    hold_steps: int = HOLD_STEPS
    """Physics steps per transition derivative of the joint rows (``HOLD_STEPS``; 1: every step)."""
    differences: str = "forward"
    """MuJoCo's transition differences, ``forward`` or ``central`` (docs/decisions.md#transition-derivatives)."""
    stall_iterations: int = 20
    stall_tol: float = 1e-4
    """A polish stops when its best replay and its iterates stayed this close (relative) for
    ``stall_iterations`` (``MultipleShooting.on_iterate``; docs/decisions.md#polishes)."""
    n_guesses: int = 5
    cmaes_guesses: int = 2
    """Of the guesses after the static one, this many start from a short CMA-ES search over the
    spline knots (seeds ``seed``, ``seed + 1``, ...), the rest are random perturbations."""
    cmaes_rollouts: int = 300
    """Rollouts of each CMA-ES search: a short search starts IPOPT from a rougher, more diverse toss
    (docs/decisions.md#guesses)."""
    screen_iterations: int = 70
    """IPOPT iterations of a screen (``screen_guess``); its objective ranks the guesses (docs/decisions.md#screens)."""
    polish_guesses: int = 2
    """Of the screened guesses, this many, the best by their screen, are solved on (``polish_guess``);
    then one more per worker at a time while the best is unconfirmed. Two can confirm each other."""
    extra_guesses: int = 5
    """At most this many more guesses (see ``hop_amplitude``), a round of one per worker at a time,
    while the best replay is unconfirmed: no second independent guess (a hop is not one) within
    ``confirm_tol`` (relative) of it."""
    confirm_tol: float = 1e-3
    hop_amplitude: float = 0.1
    """(b): confirming rounds alternate a hop from the best solve (its knots + U(-a, a), shrunk by
    halves until the toss is feasible), which tells a solve stopped short from a local optimum, with
    a new CMA-ES seed, which looks for other optima; (a) takes seeds only (docs/decisions.md#confirmations)."""
    fit_free_round: bool = True
    """(b): if still unconfirmed after its rounds, one more round: the spline fits of the best solves of
    a free reference (a) solved from this (b)'s best and its own guesses (it costs that (a);
    ``FIT_FREE_*``). A fit is as independent as its (a) solve's start (docs/decisions.md#confirmations)."""
    seed: int = 0
    guess_amplitude: float = 0.3
    """Random guesses: static knots + U(-a, a), shrunk by halves until the arm stays in range
    (docs/decisions.md#guesses)."""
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
        if self.hessian not in REFERENCE_HESSIANS:
            raise ValueError(f"unknown hessian {self.hessian!r}; choose from {', '.join(REFERENCE_HESSIANS)}")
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
        """IPOPT's options of a solve from a guess (docs/decisions.md#ipopt-options): IPOPT's monotone
        barrier from ``mu_init``, tight defects (the unstable arm amplifies them in the replay), and
        'acceptable' once the objective has stalled (relative 1e-6) for 10 iterations with the defects
        below 1e-8 and the complementarity below 1e-4, whatever the dual infeasibility."""
        mu_init = self.mu_init if self.mu_init is not None else (1e-5 if self.spline else 1e-3)
        options = {"tol": self.tol, "max_iter": int(self.max_iter), "mu_init": mu_init,
                   "constr_viol_tol": 1e-8, "acceptable_constr_viol_tol": 1e-8, "acceptable_tol": 1e10,
                   "acceptable_compl_inf_tol": 1e-4, "acceptable_obj_change_tol": 1e-6, "acceptable_iter": 10}
        if self.hessian == "limited-memory":
            options["hessian_approximation"] = "limited-memory"
        return options


def checked_settings(task, settings) -> ReferenceSettings:
    """``settings`` (None: the defaults), validated; ValueError unless ``task`` is a TossTask and
    ``settings`` a ReferenceSettings."""
    if not isinstance(task, TossTask):
        raise ValueError(f"task must be an envs.task.TossTask, got {type(task).__name__}")
    settings = ReferenceSettings() if settings is None else settings
    if not isinstance(settings, ReferenceSettings):
        raise ValueError(f"settings must be a ReferenceSettings, got {type(settings).__name__}")
    settings.validate()
    return settings
