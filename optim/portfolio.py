"""An outside baseline: a nevergrad optimizer (default its portfolio ``NGOpt``) as an ask/tell
optimizer of ``optim.population``.

nevergrad's own ask/tell with ``num_workers = popsize``: each generation asks ``popsize``
candidates, the loop evaluates them in one batch, and every candidate is told its fitness, the
penalty of the project's CMA-ES (``optim.population.penalty_fitness``: ``-v + penalty_weight V``)
because NGOpt's pick for this problem (32 knots, a few thousand rollouts, 14 workers: its CMA) takes
no constraint rows. NGOpt chooses its algorithm from the dimension, the bounds, ``num_workers`` and
the budget, so the budget it is told is the run's in parameter vectors (rollouts over the
model-error set's size); the choice is in the record (``nevergrad_choice``). The parametrization is
an array in the knot box started at the start point with mutation scale ``sigma0`` and its own
``numpy.random.RandomState(seed)``, so a seed gives one run; the optimizer pickles whole (no
candidate is outstanding between generations), so the run checkpoints and resumes like CMA-ES.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optim.population import penalty_fitness
from optim.problem import Evaluation, ShootingProblem, require_integer, require_positive


@dataclass(frozen=True)
class NevergradOptions:
    """A nevergrad optimizer over the knots."""

    optimizer: str = "NGOpt"
    """Name in nevergrad's optimizer registry (``nevergrad.optimizers.registry``)."""
    popsize: int | None = None
    """Candidates per generation (nevergrad's ``num_workers``); None: CMA-ES's 4 + 3 ln(n) (14)."""
    sigma0: float = 0.05
    """Mutation scale of the parametrization in knot units (the project's CMA-ES sigma0); NGOpt's
    CMA on the bounded array samples narrower: std 0.011 per knot in its first generation at 0.05
    (docs/decisions.md)."""
    penalty_weight: float = 1000.0
    """Fitness units (m/s) per rad of time-averaged violation, as CMA-ES's penalty."""

    def __post_init__(self):
        from nevergrad.optimization import registry

        if self.optimizer not in registry:
            raise ValueError(f"unknown nevergrad optimizer {self.optimizer!r} (not in nevergrad.optimizers.registry)")
        if self.popsize is not None:
            require_integer("popsize", self.popsize, 1)
        require_positive(self, "sigma0", "penalty_weight")


class NevergradOptimizer:
    """nevergrad's ask/tell behind the protocol of ``optim.population``."""

    def __init__(self, x0, lb, ub, seed: int, options: NevergradOptions, budget: int):
        import nevergrad as ng

        x0 = np.asarray(x0, float)
        self.options = options
        self.popsize = int(options.popsize or 4 + int(3 * np.log(x0.size)))
        parametrization = ng.p.Array(init=x0, lower=np.asarray(lb, float), upper=np.asarray(ub, float))
        parametrization.set_mutation(sigma=options.sigma0)
        parametrization.random_state = np.random.RandomState(seed)
        self.optimizer = ng.optimizers.registry[options.optimizer](parametrization=parametrization, budget=budget,
                                                                    num_workers=self.popsize)
        self._asked: list = []

    def ask(self) -> np.ndarray:
        self._asked = [self.optimizer.ask() for _ in range(self.popsize)]
        return np.array([candidate.value for candidate in self._asked], float)

    def tell(self, X: np.ndarray, evaluation: Evaluation, problem: ShootingProblem):
        fitness = penalty_fitness(problem, evaluation, self.options.penalty_weight)
        for candidate, value in zip(self._asked, fitness):
            self.optimizer.tell(candidate, float(value))
        self._asked = []

    def stop(self) -> dict:
        return {}

    def final_point(self) -> np.ndarray:
        """nevergrad's recommendation."""
        return np.asarray(self.optimizer.provide_recommendation().value, float)

    def summary(self) -> dict:
        choice = getattr(self.optimizer, "optim", None)  # a portfolio's pick; a plain optimizer is its own
        return {"nevergrad_optimizer": self.options.optimizer,
                "nevergrad_choice": getattr(choice, "name", self.options.optimizer)}
