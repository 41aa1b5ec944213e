"""Black-box shooting: CMA-ES (pycma's ask/tell) and particle swarm, through one ask/tell loop.

Both optimizers expose ``ask() -> X (popsize, n)``, ``tell(X, evaluation)`` and ``stop() -> dict``
(pycma's protocol); :func:`run_population` owns the loop: one ``problem.evaluate(X)`` (ONE engine
call) per generation, the history, a tqdm progress bar, and a checkpoint after every generation
(a pickle of the optimizer, numpy's global RNG, which pycma samples from, and the problem's
counters, written atomically), so a run killed even by ``kill -9`` resumes from its last completed
generation and ends exactly as an uninterrupted run with the same seed.

Constraint measure. Fitness needs a violation that says how far from feasible a toss is. The task's
own (min over time of the elbow angle) saturates near the joint stop, 5 deg beyond the range: a
toss leaning on the stop for 1.5 s and one touching it for 10 ms look alike, so the search gets no
direction back to feasibility. :func:`violation_measure` instead uses the problem's ``sampled``
rows: the hand row's violation plus, per path constraint, the mean over the control intervals of
its violation (rad; the time average). It is zero exactly when the task's constraints hold.

CMA-ES constraint handling (``constraint_handling``):

- ``penalty`` (default): fitness ``-v + penalty_weight * V`` (V the measure above, v in m/s).
- ``al``: pycma's ``ConstrainedFitnessAL`` on one row per path constraint, ``g <= 0`` feasible:
  ``-min_t c`` (rad) where it holds, so the multipliers see the margin, and
  ``al_violation_scale * V_j`` where it is violated, so g keeps growing with the violation's
  duration instead of saturating at the stop.

Measured on the Arm28 toss, 3000 rollouts from the static pose, sigma0 0.1, population 14 (best
feasible m/s): penalty 1000 x V: 5.34, 5.63, 5.62 (seeds 0-2); 300 x V: 5.75, 5.79, 1.63; 100 x V:
2.20 (seed 0); population 28: 2.00 (seed 0); ``al``: 4.54, 2.62, 1.21; a
penalty on the task's own min-over-time violation (``--constraints minmax``): 50 x: 2.00,
5000 x: 2.93 (seed 0). pycma's AL on the task's min-over-time rows kept its multipliers too small
(the stop-leaning tosses were ~0.09 rad infeasible at 7.2 m/s while the best feasible stayed 3.7).

PSO: MATLAB ``particleswarm``'s algorithm, the report's PSO (:class:`PSO` lists the points of
correspondence): adaptive random neighbourhoods, adaptive inertia, the stall counter. Constraints
by Deb's feasibility rules (no weight to tune): feasible beats infeasible; two feasible compare by
v; two infeasible by V. A short vectorised implementation rather than a library's: pyswarms and
pymoo's PSO are other algorithms (global-best or ring topologies; pymoo's adapts its weights by
Zhan et al.'s evolutionary states), and pyswarms owns its loop (no ask/tell, so no
per-generation checkpoint); here the swarm carries its own ``numpy.random.Generator``, which
pickles with it.
"""
from __future__ import annotations

import os
import pickle
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from optim.problem import Evaluation, ShootingProblem, key_of, require_integer, require_positive

CONSTRAINT_HANDLING = ("al", "penalty")
FAILED_FITNESS = 1e3
"""Fitness (m/s scale) of a diverged rollout: worse than any toss, but finite."""


def violation_measure(problem: ShootingProblem, evaluation: Evaluation) -> np.ndarray:
    """Per row of the batch, (B, 1 + 2 nq): the hand row's violation and per path constraint the time
    average of its violation over the control intervals ('sampled' rows; other forms: the rows' own),
    each the worst over a robust task's variants."""
    rows = np.where(evaluation.failed[:, None], 0.0, np.nan_to_num(problem.worst_rows(evaluation.constraints)))
    violation = np.maximum(0.0, -rows)
    if problem.options.constraints != "sampled":
        return violation
    n = problem.task.n_controls
    return np.hstack([violation[:, :1], violation[:, 1:].reshape(len(rows), -1, n).mean(axis=2)])


def penalty_fitness(problem: ShootingProblem, evaluation: Evaluation, weight: float) -> np.ndarray:
    """Fitness to minimise, (B,): ``-v + weight * V`` (V: :func:`violation_measure` summed; a
    diverged rollout's v is ``-FAILED_FITNESS``)."""
    v = np.where(evaluation.failed, -FAILED_FITNESS, np.nan_to_num(evaluation.objective))
    return -v + weight * violation_measure(problem, evaluation).sum(axis=1)


def _minimum_rows(problem: ShootingProblem, evaluation: Evaluation) -> np.ndarray:
    """The min-over-time form of the rows, (B, 1 + 2 nq)."""
    rows = np.nan_to_num(problem.worst_rows(evaluation.constraints))
    if problem.options.constraints != "sampled":
        return rows
    n = problem.task.n_controls
    return np.hstack([rows[:, :1], rows[:, 1:].reshape(len(rows), -1, n).min(axis=2)])


class AskTell(Protocol):
    popsize: int

    def ask(self) -> np.ndarray: ...

    def tell(self, X: np.ndarray, evaluation: Evaluation, problem: ShootingProblem) -> None: ...

    def stop(self) -> dict: ...

    def final_point(self) -> np.ndarray: ...


# -- CMA-ES ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CMAESOptions:
    """CMA-ES (pycma) over the knots."""

    popsize: int | None = None
    """Population size; None: pycma's 4 + 3 ln(n) (14 for Arm28)."""
    sigma0: float = 0.05
    """Initial step size in knot units (the box is [0, 1]). Arm28, 3000 rollouts, seeds 0-2, best
    feasible m/s: 0.05: 6.27, 5.76, 6.20; 0.1: 5.34, 5.63, 5.62; 0.03: 5.98 (seed 0); 0.2: 0.14
    (seed 0: wide first generations drop the elbow onto its stop and the search never returns)."""
    constraint_handling: str = "penalty"
    """'al' (pycma's ConstrainedFitnessAL) or 'penalty' (see the module docstring)."""
    penalty_weight: float = 1000.0
    """Fitness units (m/s) per rad of time-averaged violation ('penalty')."""
    al_violation_scale: float = 100.0
    """g per rad of time-averaged violation, for violated rows ('al')."""

    def __post_init__(self):
        if self.constraint_handling not in CONSTRAINT_HANDLING:
            raise ValueError(f"unknown constraint_handling {self.constraint_handling!r}; "
                             f"choose one of {CONSTRAINT_HANDLING}")
        if self.popsize is not None:
            require_integer("popsize", self.popsize, 2)
        require_positive(self, "sigma0", "penalty_weight", "al_violation_scale")


class _Lookup:
    """f(x) and g(x) of the current generation, filled from its one batch evaluation, for
    ConstrainedFitnessAL (which asks per x); picklable, unlike the problem."""

    def __init__(self):
        self.values: dict[bytes, tuple[float, np.ndarray]] = {}

    def objective(self, x) -> float:
        return self.values[key_of(np.asarray(x, float))][0]

    def constraints(self, x) -> np.ndarray:
        return self.values[key_of(np.asarray(x, float))][1]


RUN_UNTIL_BUDGET = {"maxiter": np.inf, "tolstagnation": np.inf}
"""pycma termination settings of the single-run ``cmaes``: the budget ends it, not stagnation."""


class CMAES:
    """pycma's CMAEvolutionStrategy with the fitness of the module docstring.

    ``termination``: pycma options that end the run (default: only the budget does);
    ``sigma0``, ``popsize``: this run's, if not the options'; ``base``: further pycma options
    (a restart's, ``optim.restarts``)."""

    def __init__(self, x0, lb, ub, seed: int, options: CMAESOptions, termination: dict = RUN_UNTIL_BUDGET,
                 sigma0: float | None = None, popsize: int | None = None, base: dict | None = None):
        import cma

        self.options = options
        opts = {**(base or {}), "bounds": [list(lb), list(ub)], "seed": seed + 1,  # pycma takes seed 0 as 'time'
                "verbose": -9, "verb_log": 0, **termination}
        popsize = options.popsize if popsize is None else popsize
        if popsize is not None:
            opts["popsize"] = int(popsize)
        self.es = cma.CMAEvolutionStrategy(np.asarray(x0, float), options.sigma0 if sigma0 is None else sigma0,
                                           opts)
        self.popsize = self.es.popsize
        self._lookup = _Lookup()
        self.al = None
        if options.constraint_handling == "al":
            # logging=0: no log files (pycma still makes an empty outcmaes/ folder in the working directory)
            self.al = cma.ConstrainedFitnessAL(self._lookup.objective, self._lookup.constraints, archives=False,
                                               logging=0)

    def ask(self) -> np.ndarray:
        return np.array(self.es.ask())

    def tell(self, X: np.ndarray, evaluation: Evaluation, problem: ShootingProblem):
        if self.al is None:
            fitness = penalty_fitness(problem, evaluation, self.options.penalty_weight)
        else:
            v = np.where(evaluation.failed, -FAILED_FITNESS, np.nan_to_num(evaluation.objective))
            measure = violation_measure(problem, evaluation)
            low = _minimum_rows(problem, evaluation)
            g = np.where(low >= 0, -low, self.options.al_violation_scale * measure)
            g[evaluation.failed] = self.options.al_violation_scale  # as if violated by 1 rad
            self._lookup.values = {key_of(x): (-vi, gi) for x, vi, gi in zip(X, v, g)}
            with warnings.catch_warnings():  # pycma notes a small spread of f or g while it sets its coefficients
                warnings.filterwarnings("ignore", message=r"iqr\(f\)", category=UserWarning)
                fitness = [self.al(x) for x in X]
        self.es.tell(list(X), list(fitness))
        if self.al is not None:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=r"iqr\(f\)", category=UserWarning)
                self.al.update(self.es)
            self._lookup.values = {}

    def stop(self) -> dict:
        return dict(self.es.stop())

    def final_point(self) -> np.ndarray:
        """pycma's favourite: the distribution mean."""
        return np.asarray(self.es.result.xfavorite, float)

    def summary(self) -> dict:
        return {}


# -- PSO --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PSOOptions:
    """MATLAB ``particleswarm``'s particle swarm over the knots (its option names in brackets)."""

    popsize: int = 20
    """Particles [SwarmSize] (the report: 20 and 95; MATLAB's default min(100, 10 n))."""
    min_neighbors_fraction: float = 0.25
    """Smallest neighbourhood as a fraction of the swarm [MinNeighborsFraction]."""
    inertia_range: tuple[float, float] = (0.1, 1.1)
    """Bounds of the adaptive inertia W [InertiaRange]."""
    self_adjustment: float = 1.49
    """Pull y1 towards each particle's best [SelfAdjustmentWeight]."""
    social_adjustment: float = 1.49
    """Pull y2 towards the best of its neighbourhood [SocialAdjustmentWeight]."""

    def __post_init__(self):
        require_integer("popsize", self.popsize, 3)
        require_positive(self, "self_adjustment", "social_adjustment")
        if not 0 < self.min_neighbors_fraction <= 1:
            raise ValueError(f"min_neighbors_fraction must be in (0, 1], got {self.min_neighbors_fraction}")
        inertia = tuple(np.asarray(self.inertia_range, float).ravel())
        if len(inertia) != 2 or not (np.all(np.isfinite(inertia)) and 0 < inertia[0] <= inertia[1]):
            raise ValueError(f"inertia_range must be two numbers 0 < low <= high, got {self.inertia_range!r}")
        object.__setattr__(self, "inertia_range", inertia)  # a JSON list (config.json, --set) as a tuple


def deb_better(v_a, V_a, v_b, V_b) -> np.ndarray:
    """Deb's rules, elementwise: is a (objective v, violation V) better than b? (maximising v)."""
    return np.where((V_a == 0) & (V_b == 0), v_a > v_b, V_a < V_b)


class PSO:
    """MATLAB's ``particleswarm`` (Global Optimization Toolbox, "Particle Swarm Optimization
    Algorithm"), step for step, vectorised over the swarm, with its own seeded generator:

    - start: particle 0 at the start point (MATLAB's InitialSwarmMatrix), the others uniform in
      the box; velocities uniform in [-r, r], r = ub - lb; neighbourhood size N = minN =
      max(2, floor(popsize * min_neighbors_fraction)); inertia W = max(inertia_range); stall
      counter c = 0;
    - each iteration, per particle i: a random subset S of N other particles (at most all
      others); g the best personal-best position in S; v = W v + y1 u1 (p - x) + y2 u2 (g - x)
      with u1, u2 uniform vectors; x = x + v; a component outside the box is set onto its bound
      and its velocity zeroed (it pointed outward); then p = x where x is better;
    - after the iteration: if the swarm's best improved, c = max(0, c - 1), N = minN, W = 2 W if
      c < 2, W = W / 2 if c > 5, W clipped into inertia_range; else c = c + 1,
      N = min(N + minN, popsize).

    Two departures, both because the toss is constrained and budgeted: "better" is Deb's
    feasibility order (MATLAB's particleswarm takes bounds only), and the rollout budget ends the
    run instead of MATLAB's stall and iteration limits.
    """

    def __init__(self, x0, lb, ub, seed: int, options: PSOOptions):
        self.options = options
        self.popsize = int(options.popsize)
        self.lb, self.ub = np.asarray(lb, float), np.asarray(ub, float)
        self.rng = np.random.default_rng(seed)
        span = self.ub - self.lb
        n = self.lb.size
        self.x = self.lb + self.rng.random((self.popsize, n)) * span
        self.x[0] = x0
        self.v = self.rng.uniform(-1, 1, (self.popsize, n)) * span
        self.pbest_x = self.x.copy()
        self.pbest_v = np.full(self.popsize, -np.inf)
        self.pbest_V = np.full(self.popsize, np.inf)
        self.min_neighbors = max(2, int(np.floor(self.popsize * options.min_neighbors_fraction)))
        self.neighbors = self.min_neighbors
        self.inertia = max(options.inertia_range)
        self.stall = 0
        self.generation = 0

    def ask(self) -> np.ndarray:
        return self.x.copy()

    def tell(self, X: np.ndarray, evaluation: Evaluation, problem: ShootingProblem):
        v = np.where(evaluation.failed, -FAILED_FITNESS, np.nan_to_num(evaluation.objective))
        V = np.where(evaluation.failed, np.inf, violation_measure(problem, evaluation).sum(axis=1))
        previous = self._best()
        before = (self.pbest_v[previous], self.pbest_V[previous])
        better = deb_better(v, V, self.pbest_v, self.pbest_V)
        self.pbest_x[better], self.pbest_v[better], self.pbest_V[better] = X[better], v[better], V[better]
        if self.generation > 0:  # the initial swarm sets the bests; adaptation starts with the iterations
            best = self._best()
            self._adapt(bool(deb_better(self.pbest_v[best], self.pbest_V[best], *before)))
        self._move()
        self.generation += 1

    def _adapt(self, improved: bool):
        low, high = self.options.inertia_range
        if improved:
            self.stall = max(0, self.stall - 1)
            self.neighbors = self.min_neighbors
            if self.stall < 2:
                self.inertia *= 2
            elif self.stall > 5:
                self.inertia /= 2
            self.inertia = float(np.clip(self.inertia, low, high))
        else:
            self.stall += 1
            self.neighbors = min(self.neighbors + self.min_neighbors, self.popsize)

    def _move(self):
        o, size = self.options, self.popsize
        # N others per particle, without repeats: rank random keys with the particle's own last
        others = np.argsort(self.rng.random((size, size)) + 2.0 * np.eye(size), axis=1)[:, :min(self.neighbors,
                                                                                              size - 1)]
        order = np.lexsort((-self.pbest_v, self.pbest_V))  # Deb's order: by V, then by v
        rank = np.empty(size, int)
        rank[order] = np.arange(size)
        leader = others[np.arange(size), rank[others].argmin(axis=1)]
        u1, u2 = self.rng.random((2, *self.x.shape))
        self.v = (self.inertia * self.v + o.self_adjustment * u1 * (self.pbest_x - self.x)
                  + o.social_adjustment * u2 * (self.pbest_x[leader] - self.x))
        moved = self.x + self.v
        self.x = np.clip(moved, self.lb, self.ub)
        self.v[moved != self.x] = 0.0  # set onto the bound with an outward velocity

    def _best(self) -> int:
        return int(np.lexsort((-self.pbest_v, self.pbest_V))[0])  # Deb's order: by V, then by v

    def stop(self) -> dict:
        return {}

    def final_point(self) -> np.ndarray:
        """The swarm's best particle memory."""
        return self.pbest_x[self._best()].copy()

    def summary(self) -> dict:
        return {"inertia": self.inertia, "neighbors": self.neighbors, "stall_counter": self.stall}


# -- the shared loop ----------------------------------------------------------------------------------
@dataclass
class PopulationRun:
    """What the loop returned; the best point is the problem's ``best_feasible``."""

    status: str
    generations: int
    wall_s: float
    extra: dict = field(default_factory=dict)


def write_checkpoint(path: Path, state: dict):
    """Pickle ``state`` to ``path`` atomically: a temporary file, fsync, then rename."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(state, fh, protocol=pickle.HIGHEST_PROTOCOL)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


CHECKPOINT_KEYS = ("optimizer", "np_random", "generation", "problem", "wall_s", "config_digest")


def read_checkpoint(path: Path) -> dict:
    """The state :func:`run_population` pickled to ``path``; ValueError naming the file if it is
    empty, truncated, not a pickle or not a checkpoint."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            state = pickle.load(fh)
    except Exception as err:  # a damaged pickle raises any of a dozen kinds
        raise ValueError(f"{path} is not a readable checkpoint ({type(err).__name__}: {err or 'no data'}); "
                         "pass --overwrite to start the run again") from None
    missing = [key for key in CHECKPOINT_KEYS if not isinstance(state, dict) or key not in state]
    if missing:
        raise ValueError(f"{path} is not a checkpoint of this version of predkin (no {', '.join(missing)}); "
                         "pass --overwrite to start the run again")
    return state


def run_population(optimizer: AskTell, problem: ShootingProblem, max_rollouts: int, *,
                   max_wall_s: float | None = None, checkpoint: Path | None = None, resume: dict | None = None,
                   progress: bool = True, max_generations: int | None = None,
                   config_digest: str | None = None) -> PopulationRun:
    """Ask, evaluate in one batch, tell, checkpoint; until the optimizer stops or a generation would
    exceed ``max_rollouts``. ``resume``: a checkpoint dict (its optimizer replaces ``optimizer``).
    ``max_generations`` ends the run early (a stand-in for a kill, in tests). ``config_digest``:
    the run folder's config digest, stored in every checkpoint so a resume can check it belongs."""
    from tqdm import tqdm

    generation, wall_before = 0, 0.0
    if resume is not None:
        optimizer = resume["optimizer"]
        np.random.set_state(resume["np_random"])
        problem.load_state_dict(resume["problem"])
        generation, wall_before = resume["generation"], resume["wall_s"]
    start = time.perf_counter()
    status = "running"
    bar = tqdm(total=max_rollouts, initial=problem.n_rollouts, unit="rollout", disable=not progress,
               desc=type(optimizer).__name__, leave=False)
    try:
        while True:
            stop = optimizer.stop()
            if stop:
                status = "stopped: " + ", ".join(f"{k}={v}" for k, v in stop.items())
                break
            if problem.n_rollouts + optimizer.popsize > max_rollouts:
                status = f"rollout budget {max_rollouts} reached"
                break
            if max_wall_s is not None and wall_before + time.perf_counter() - start >= max_wall_s:
                status = "wall-clock limit reached"
                break
            if max_generations is not None and generation >= max_generations:
                status = f"stopped after {generation} generations"
                break
            X = optimizer.ask()
            before = problem.n_rollouts
            optimizer.tell(X, problem.evaluate(X), problem)
            generation += 1
            if checkpoint is not None:
                write_checkpoint(checkpoint, {
                    "optimizer": optimizer, "np_random": np.random.get_state(), "generation": generation,
                    "problem": problem.state_dict(cache_entries=optimizer.popsize),
                    "wall_s": wall_before + time.perf_counter() - start, "config_digest": config_digest})
            bar.update(problem.n_rollouts - before)
            if problem.best_feasible is not None:
                bar.set_postfix(best=f"{problem.best_feasible[0]:.3f} m/s")
    finally:
        bar.close()
    return PopulationRun(status=status, generations=generation, wall_s=wall_before + time.perf_counter() - start,
                         extra={"optimizer": optimizer})
