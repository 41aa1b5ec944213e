"""CMA-ES with restarts (IPOP and BIPOP) as one ask/tell optimizer of ``optim.population``.

pycma runs its restart regimes only inside ``cma.fmin2``, which owns the loop: no checkpoint
between generations and no stop at a rollout budget. :class:`RestartSchedule` is fmin2's restart
schedule on its own (pycma 4.x, ``fmin2(..., restarts, incpopsize=2, bipop)``), and
:class:`RestartCMAES` runs one :class:`optim.population.CMAES` after another by it, each ended by
pycma's own termination criteria (tolfun, tolx, tolstagnation, ...; the single-run ``cmaes``
switches the stagnation tests off), so the restarts run through ``run_population``: one batch per
generation, a checkpoint after each. ``tests/optim/test_baselines.py`` checks that the schedule driving
pycma reproduces ``cma.fmin2`` exactly on a test function.

- IPOP (Auger and Hansen 2005): every restart from the start point with sigma0 and twice the
  previous population.
- BIPOP (Hansen 2009): after the first run, alternates between that large-population regime and
  runs with a small population ``int(popsize0 * m ** (u1 ** 2))`` (m the current large
  multiplier, u1 uniform), step size ``sigma0 * 0.01 ** u2`` and at most half the evaluations the
  large runs used so far; a small run is chosen while the small runs' evaluations are below the
  large runs'. Small runs do not count as restarts. The draws u1, u2 come from numpy's global
  generator, as in pycma (which reseeds it from each run's seed; the checkpoint keeps its state).

Each run is seeded ``seed + k`` (pycma: ``seed + 1 + k``, as fmin2 increments its seed), starts
from the same start point (fmin2's default), takes pycma's options as the first run evaluated
them (as fmin2 does: e.g. every run's tolstagnation is the first run's), and the population methods' constraint handling
(penalty or pycma's ``ConstrainedFitnessAL``, fresh for each run) applies unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optim.population import CMAES, CMAESOptions
from optim.problem import Evaluation, ShootingProblem, require_integer

REGIMES = ("ipop", "bipop")
INCREASE_POPSIZE = 2
"""Population factor per large restart (pycma's and the papers' ``incpopsize``)."""


@dataclass(frozen=True)
class RunSettings:
    """One CMA-ES run of a restart regime."""

    popsize: float
    """pycma's popsize option (pycma takes its integer part; fmin2 doubles the unrounded first
    value, 4 + 3 ln n)."""
    sigma_factor: float
    """The run's initial step size is ``sigma_factor * sigma0``."""
    maxiter: float
    """pycma's iteration cap of the run."""


class RestartSchedule:
    """pycma fmin2's choice of the next run from the evaluations of the runs so far."""

    def __init__(self, regime: str, max_restarts: int):
        if regime not in REGIMES:
            raise ValueError(f"unknown restart regime {regime!r}; choose one of {REGIMES}")
        self.bipop = regime == "bipop"
        self.max_restarts = max_restarts
        self.runs = 0
        self.small_runs = 0
        self.small_evals: list[int] = []
        self.large_evals: list[int] = []
        self.popsize0: float | None = None
        self.maxiter0: float | None = None
        self.small = True  # the first run is budgeted as a small one (fmin2's accounting)

    def next(self, popsize: float, maxiter: float, evals: int) -> RunSettings | None:
        """The run after one with pycma's options ``popsize`` and ``maxiter`` that took ``evals``
        evaluations; None once ``max_restarts`` (large-regime) restarts are done."""
        if self.runs == 0:
            self.popsize0, self.maxiter0 = float(popsize), float(maxiter)
        if self.bipop:
            (self.small_evals if self.small else self.large_evals).append(int(evals))
        self.runs += 1
        if self.runs - self.small_runs > self.max_restarts:
            return None
        if not self.bipop:
            return RunSettings(self.popsize0 * INCREASE_POPSIZE ** (self.runs - self.small_runs), 1.0, self.maxiter0)
        self.small = sum(self.small_evals) < max(1, sum(self.large_evals))
        if not self.small:
            return RunSettings(self.popsize0 * INCREASE_POPSIZE ** (self.runs - self.small_runs), 1.0, self.maxiter0)
        self.small_runs += 1
        sigma_factor = 0.01 ** np.random.uniform()  # local search
        multiplier = INCREASE_POPSIZE ** (self.runs - self.small_runs)
        popsize = int(self.popsize0 * multiplier ** (np.random.uniform() ** 2))
        return RunSettings(popsize, sigma_factor, min(self.maxiter0, 0.5 * sum(self.large_evals) / popsize))


@dataclass(frozen=True)
class RestartCMAESOptions(CMAESOptions):
    """CMA-ES with restarts: the CMA-ES options (for the first run) and the restart cap."""

    max_restarts: int = 9
    """Large-population restarts at most (pycma's recommendation for BIPOP: <= 9); the rollout
    budget usually ends the run first."""

    def __post_init__(self):
        super().__post_init__()
        require_integer("max_restarts", self.max_restarts, 0)


class RestartCMAES:
    """:class:`CMAES` runs one after another by :class:`RestartSchedule` (the ask/tell protocol of
    ``optim.population``); ``runs`` records each finished run."""

    def __init__(self, x0, lb, ub, seed: int, options: RestartCMAESOptions, regime: str):
        self.x0, self.lb, self.ub = np.asarray(x0, float), lb, ub
        self.seed, self.options = seed, options
        self.schedule = RestartSchedule(regime, options.max_restarts)
        self.cma = CMAES(x0, lb, ub, seed, options, termination={})
        # fmin2 passes the first run's evaluated options (popsize-dependent defaults such as
        # tolstagnation included) on to every later run; the callables are pycma's defaults, and a
        # pickled copy of its 'randn' (numpy's global generator) would no longer be that generator.
        self.first_run_options = {k: v for k, v in self.cma.es.opts.items() if not callable(v)}
        self.pending: RunSettings | None = None
        self.exhausted: dict = {}
        self.runs: list[dict] = []

    @property
    def popsize(self) -> int:
        return int(self.pending.popsize) if self.pending is not None else self.cma.popsize

    def ask(self) -> np.ndarray:
        if self.pending is not None:  # started here, so that the final point is the ended run's until then
            settings, self.pending = self.pending, None
            self.cma = CMAES(self.x0, self.lb, self.ub, self.seed + len(self.runs), self.options,
                             termination={"maxiter": settings.maxiter},
                             sigma0=settings.sigma_factor * self.options.sigma0, popsize=settings.popsize,
                             base=self.first_run_options)
        return self.cma.ask()

    def tell(self, X: np.ndarray, evaluation: Evaluation, problem: ShootingProblem):
        self.cma.tell(X, evaluation, problem)
        stop = self.cma.stop()
        if stop:
            es = self.cma.es
            self.runs.append({"popsize": es.popsize, "sigma0": float(es.sigma0), "evaluations": int(es.countevals),
                              "stop": {k: str(v) for k, v in stop.items()}})
            self.pending = self.schedule.next(es.opts["popsize"], es.opts["maxiter"], es.countevals)
            if self.pending is None:
                self.exhausted = {"restarts": len(self.runs) - 1 - self.schedule.small_runs}

    def stop(self) -> dict:
        return dict(self.exhausted)

    def final_point(self) -> np.ndarray:
        """The distribution mean of the current (or last ended) run."""
        return self.cma.final_point()

    def summary(self) -> dict:
        return {"runs": list(self.runs)}
