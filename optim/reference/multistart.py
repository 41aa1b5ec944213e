"""The multi-start strategy of a toss reference (:func:`compute_reference`) and the cached
reference (:func:`reference`).

Several initial guesses (``n_guesses``): the static excitations, the best tosses of short CMA-ES
searches over the knots (``cmaes_guesses``) and random spline perturbations of the static knots,
shrunk until the arm stays within its ranges; for (a) also the best (b). Every guess is screened
(:func:`screen_guess`: its first ``screen_iterations``) and the best ``polish_guesses`` by their
screens are polished (:func:`polish_guess`: on from there); more are polished while the best is
unconfirmed. Every accepted iterate with a small violation is replayed open loop (one rollout); a
polish ends when neither that best replay nor the iterates' objective has moved for
``stall_iterations`` (or at ``max_iter``, or by IPOPT's own tests). The best replayed feasible
solve is kept; until a second solve confirms it (``confirm_tol``), rounds of further guesses run
(at most ``extra_guesses``, each screened and polished): new CMA-ES seeds, for (b) alternating with
hops from the best solve; a (b) still unconfirmed then solves (a) from its best and starts once
more from the spline fits of that (a)'s best solves (``fit_free_round``). A confirmation counts
starts, not solves: two solves whose guesses share an origin count once. result.json records the
spread of all of them and whether the best was confirmed. Why each constant has its value:
docs/decisions.md (the toss references).
"""
from __future__ import annotations

import importlib
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from envs.fanout import cores
from envs.rollout import RolloutEngine
from envs.task import CompiledTask, TossTask
from envs.ipopt import IpoptResult, solve_ipopt
from optim.population import CMAES, CMAESOptions, run_population
from optim.problem import ProblemOptions, ShootingProblem
from optim.result import RunResult
from optim.reference.cache import DEFAULT_CACHE, Reference, cache_key, load_reference, store_reference
from optim.reference.nlp import MultipleShooting, Replay, replay_summary
from optim.reference.settings import (ITERATE_TOL, SCREEN_RANK_VIOLATION, VERSION, ReferenceSettings,
                                      checked_settings)
from optim.segments import check_count
from optim.spline import SplineParameterization

FIT_FREE_TOL, FIT_FREE_STARTS = 0.01, 2
"""(b)'s last round (``fit_free_round``) starts from the spline fits of at most FIT_FREE_STARTS solves of
its free reference (a), the best, within FIT_FREE_TOL (relative) of that (a)."""
WARM_START = {"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9, "warm_start_bound_frac": 1e-9,
              "warm_start_slack_bound_push": 1e-9, "warm_start_slack_bound_frac": 1e-9,
              "warm_start_mult_bound_push": 1e-9}
"""IPOPT options of a solve continued from an earlier one's point, multipliers and barrier parameter
(docs/decisions.md#polishes)."""


@dataclass
class Guess:
    """An initial guess: excitations (n_controls x n_muscles) and, for the spline, its knots; or
    the seed of a CMA-ES search that makes them (:func:`cmaes_guess`, run by the solving worker)."""

    name: str
    excitations: np.ndarray | None = None
    params: np.ndarray | None = None
    cmaes_seed: int | None = None
    independent: bool = True
    """False for a hop from another solve: it can refine that solve's optimum but not confirm it."""
    origin: str | None = None
    """A hop's independent ancestor (the guess whose solve it, or the hop it hops from, refined)."""


def initial_guesses(task: CompiledTask, settings: ReferenceSettings, engine: RolloutEngine) -> list[Guess]:
    """Static excitations, CMA-ES searches (run by the solving worker), then random spline
    perturbations kept within the joint ranges (docs/decisions.md#guesses)."""
    spline = SplineParameterization(task, settings.n_knots)
    static = spline.static_params()
    guesses = [Guess("static", spline.excitations(static)[0], static)]
    n_cmaes = min(settings.cmaes_guesses, settings.n_guesses - 1)
    guesses += [Guess(f"cmaes-{settings.seed + i}", cmaes_seed=settings.seed + i) for i in range(n_cmaes)]
    rng = np.random.default_rng(settings.seed)
    for i in range(1, settings.n_guesses - n_cmaes):
        delta = rng.uniform(-settings.guess_amplitude, settings.guess_amplitude, static.size)
        guesses.append(_perturbed(f"random-{i}", spline, engine, delta, static, independent=True))
    return guesses


def _perturbed(name: str, spline: SplineParameterization, engine: RolloutEngine, delta: np.ndarray,
               params: np.ndarray, independent: bool, origin: str | None = None) -> Guess:
    """Knots ``params`` + s delta with s = 1, 1/2, ... 1/32, the first whose toss is feasible (else the smallest)."""
    shrink = 0.5 ** np.arange(6)
    knots = np.clip(params + shrink[:, None] * delta, *spline.bounds)
    candidates = spline.excitations(knots)
    feasible = engine.simulate(candidates).metrics.feasible
    k = int(np.argmax(feasible)) if feasible.any() else shrink.size - 1
    return Guess(f"{name} (x{shrink[k]:g})", candidates[k], knots[k], independent=independent, origin=origin)


def cmaes_guess(task: CompiledTask, settings: ReferenceSettings, seed: int, nthread: int | None = None) -> tuple[Guess, dict]:
    """The best toss of a ``cmaes_rollouts`` CMA-ES search over the spline knots (the shooting
    methods' own, ``optim.population``): the best feasible one, else the search's final mean; and
    the search's ``search_rollouts`` and ``search_wall_s`` (the :class:`ScreenRecord` fields)."""
    problem = ShootingProblem(task, ProblemOptions(n_knots=settings.n_knots), RolloutEngine(task, nthread=nthread))
    try:
        optimizer = CMAES(problem.spline.static_params(), problem.lb, problem.ub, seed, CMAESOptions())
        run = run_population(optimizer, problem, settings.cmaes_rollouts, progress=False)
        best = problem.best_feasible
        params = np.asarray(best[1] if best is not None else optimizer.final_point(), float)
        guess = Guess(f"cmaes-{seed}", problem.spline.excitations(params)[0], params)
    finally:
        problem.engine.close()
    return guess, {"search_rollouts": problem.n_rollouts, "search_wall_s": run.wall_s}


def _node_states(problem: MultipleShooting, excitations: np.ndarray) -> np.ndarray:
    """(NT, nx) states at the shooting nodes of the guess's simulation, on every variant."""
    _, state, _ = problem.engine.raw(excitations[None], variants=True)
    rows = np.arange(1, problem.N + 1) * problem.seg.n_steps - 1
    return state[:, rows][:, :, problem.seg.state_index].reshape(problem.NT, -1)


def _shooting_problem(task: CompiledTask, settings: ReferenceSettings, nthread: int | None) -> MultipleShooting:
    spline = SplineParameterization(task, settings.n_knots) if settings.spline else None
    return MultipleShooting(task, settings.block, spline, settings.hessian, settings.margin, nthread=nthread,
                            differences=settings.differences, stall_iterations=settings.stall_iterations,
                            stall_tol=settings.stall_tol, path_sharpness=settings.path_sharpness,
                            hold_steps=settings.hold_steps)


def _steps(problem: MultipleShooting, task: CompiledTask) -> int:
    """Physics steps ``problem`` has simulated, its whole-toss replays included."""
    return problem.seg.steps_run + problem.n_replays * task.n_controls * task.n_substeps


@dataclass(frozen=True)
class ScreenRecord:
    """A guess and its screen, as the record of its solve keeps them."""

    guess: str
    """The guess's name (a CMA-ES guess: its search's)."""
    independent: bool
    """False for a hop: it can refine its origin's optimum but not confirm it."""
    origin: str
    """The independent start it descends from (its own name for an independent guess)."""
    guess_mps: float | None
    """The guess's own toss, replayed open loop: its objective (m/s) and whether it is feasible."""
    guess_feasible: bool
    objective_mps: float
    """The multiple-shooting objective (m/s) and violation where the screen stopped."""
    violation: float
    iterations: int
    rank_mps: float
    """What orders the guesses for polishing: the larger of the screen's objective (if its violation
    is within SCREEN_RANK_VIOLATION) and the guess's own (if feasible); -inf if neither counts."""
    search_rollouts: int
    """The CMA-ES search that made the guess (:func:`cmaes_guess`), its rollouts and wall time; 0 for the others."""
    search_wall_s: float


@dataclass
class Screen:
    """A screened guess (:func:`screen_guess`): its record and what its polish goes on from."""

    record: ScreenRecord
    start: Replay
    """The guess itself replayed open loop (iteration 0), one of the polish's candidates."""
    ipopt: IpoptResult
    """The screen's IPOPT result: the point, multipliers and barrier parameter the polish continues from."""
    snapshot: dict
    """:meth:`MultipleShooting.snapshot` at the screen's end."""
    steps: int
    """Physics steps simulated, the CMA-ES search's included."""


@dataclass
class Solve:
    """The record of one guess's solve, polished or only screened; result.json lists its :meth:`summary`."""

    screen: ScreenRecord
    ipopt: IpoptResult
    """IPOPT's numbers of the whole solve (of the screen alone if it was not polished)."""
    steps: int
    """Physics steps simulated, the CMA-ES search's included."""
    stalled: bool
    """Whether the polish ended by the stall rule (:meth:`MultipleShooting.on_iterate`)."""
    final_iterate_mps: float
    """The last iterate's multiple-shooting objective (m/s) and violation (the screen's if not polished)."""
    final_iterate_violation: float
    chosen: Replay | None = None
    """The polish's best candidate by :meth:`Replay.rank` (the guess, the best replayed iterate, the
    last iterate); None: not polished."""
    params: np.ndarray | None = None
    """The chosen knots of a spline reference (b)."""
    max_defect: float | None = None
    """The chosen candidate's largest scaled defect."""

    @property
    def polished(self) -> bool:
        return self.chosen is not None

    @property
    def counts(self) -> bool:
        """Whether the chosen candidate is a solution (:attr:`Replay.counts`); an unpolished solve is not."""
        return self.chosen is not None and self.chosen.counts

    def rank(self) -> tuple:
        """:meth:`Replay.rank` of the chosen candidate; an unpolished solve ranks last."""
        return (0, -np.inf) if self.chosen is None else self.chosen.rank()

    def summary(self) -> dict:
        """This solve's entry in result.json's ``guesses``."""
        screen, chosen = self.screen, self.chosen
        record = None if chosen is None else chosen.record
        return {"guess": screen.guess, "independent": screen.independent, "origin": screen.origin,
                "guess_mps": screen.guess_mps, "guess_feasible": screen.guess_feasible,
                "search_rollouts": screen.search_rollouts, "screen_mps": screen.objective_mps,
                "screen_violation": screen.violation, "screen_iterations": screen.iterations,
                "polished": self.polished,
                "method_objective_mps": None if chosen is None else chosen.method_objective_mps,
                "iterations": self.ipopt.n_iter, "ipopt_status_name": self.ipopt.status_name,
                "wall_s": self.ipopt.wall_s + screen.search_wall_s, "search_wall_s": screen.search_wall_s,
                "max_defect": self.max_defect, "best_iteration": None if chosen is None else chosen.iteration,
                "stalled": self.stalled, "final_iterate_mps": self.final_iterate_mps,
                "final_iterate_violation": self.final_iterate_violation,
                "objective_mps": None if record is None else record["objective_mps"],
                "violation": None if record is None else record["violation"],
                "feasible": record is not None and bool(record["feasible"]),
                "screen_rank": float(screen.rank_mps) if np.isfinite(screen.rank_mps) else None}


def screen_guess(task: CompiledTask, settings: ReferenceSettings, guess: Guess, nthread: int | None = None) -> Screen:
    """The first ``screen_iterations`` of a solve from ``guess`` (fewer if IPOPT or the stall rule ends it
    sooner). Its multiple-shooting objective there, not its replay, ranks the guesses
    (``SCREEN_RANK_VIOLATION``; docs/decisions.md#screens); :func:`polish_guess` goes on from its
    point, multipliers and curvature."""
    search = {"search_rollouts": 0, "search_wall_s": 0.0}
    independent, origin = guess.independent, guess.origin or guess.name
    if guess.cmaes_seed is not None:
        guess, search = cmaes_guess(task, settings, guess.cmaes_seed, nthread)
    problem = _shooting_problem(task, settings, nthread)
    try:
        lb, ub, cl, cu = problem.bounds()
        spline = problem.spline
        params = guess.params if spline is not None else None
        if spline is not None and params is None:
            params = spline.fit(guess.excitations)
        excitations = spline.excitations(params)[0] if spline is not None else guess.excitations
        S = _node_states(problem, excitations)
        problem.n_replays += 1
        z0 = np.clip(problem.pack(S, excitations, params), lb, ub)
        # The guess itself is a candidate: a solve may wander off a good start (docs/decisions.md#guesses).
        initial = problem.replay(z0, -problem.objective(z0) / problem.objective_scale, 0)
        problem.screen_limit = settings.screen_iterations
        result = solve_ipopt(problem, z0, lb, ub, cl, cu, settings.ipopt_options())
        screen_mps, screen_violation = -result.objective / problem.objective_scale, problem.violation(result.x)
        snapshot = problem.snapshot()
        steps = _steps(problem, task)
    finally:
        problem.close()
    start = initial.record
    known = [screen_mps if screen_violation <= SCREEN_RANK_VIOLATION else -np.inf,
             start["objective_mps"] if start["feasible"] and start["objective_mps"] is not None else -np.inf]
    record = ScreenRecord(guess.name, independent, origin, start["objective_mps"], start["feasible"], screen_mps,
                          screen_violation, result.n_iter, max(known), **search)
    return Screen(record, initial, result, snapshot,
                  steps + search["search_rollouts"] * task.n_controls * task.n_substeps)


def polish_guess(task: CompiledTask, settings: ReferenceSettings, screened: Screen,
                 nthread: int | None = None) -> Solve:
    """The rest of a solve screened by :func:`screen_guess`: on from its point, warm-started, until its
    replays stall, IPOPT's own tests pass or ``max_iter``; after a failure of IPOPT's (a restoration
    that failed, a search direction too small) it goes on again from there. Its record holds the best
    candidate (the guess, the best replayed iterate, the last iterate) and the numbers."""
    problem = _shooting_problem(task, settings, nthread)
    result = screened.ipopt
    try:
        problem.restore(screened.snapshot)
        lb, ub, cl, cu = problem.bounds()
        while not (problem.stalled or result.success or result.n_iter >= settings.max_iter):
            problem.iteration_offset = result.n_iter
            options = settings.ipopt_options() | WARM_START | {"max_iter": settings.max_iter - result.n_iter}
            if np.isfinite(result.mu):  # where the barrier had got to (docs/decisions.md#polishes)
                options["mu_init"] = result.mu
            more = solve_ipopt(problem, result.x, lb, ub, cl, cu, options, multipliers=result)
            result = replace(more, n_iter=result.n_iter + more.n_iter, wall_s=result.wall_s + more.wall_s,
                             calls={k: result.calls.get(k, 0) + more.calls.get(k, 0) for k in more.calls})
            if more.n_iter == 0:
                break
        final_violation = problem.violation(result.x)
        final_mps = -result.objective / problem.objective_scale
        candidates = [screened.start] if problem.best is None else [screened.start, problem.best]
        if final_violation <= ITERATE_TOL:
            candidates.append(problem.replay(result.x, final_mps, result.n_iter))
        chosen = max(candidates, key=Replay.rank)  # judged by their replays, like the guesses
        max_defect = float(np.max(np.abs(problem.constraints(chosen.z)[: problem.n_def])))
        steps = screened.steps + _steps(problem, task)
    finally:
        problem.close()
    return Solve(screened.record, result, steps, problem.stalled, final_mps, final_violation, chosen,
                 None if problem.spline is None else chosen.controls, max_defect)


def unpolished(screened: Screen) -> Solve:
    """The record of a screened guess that was not polished: its screen's numbers, no trajectory."""
    record = screened.record
    return Solve(record, screened.ipopt, screened.steps, False, record.objective_mps, record.violation)


def solve_guess(task: CompiledTask, settings: ReferenceSettings, guess: Guess, nthread: int | None = None) -> Solve:
    """One whole multiple-shooting solve from ``guess``: its screen, then its polish."""
    return polish_guess(task, settings, screen_guess(task, settings, guess, nthread), nthread)


def _worker(stage, task_dict: dict, settings: ReferenceSettings, item):
    """Process-pool entry: ``stage`` (:func:`screen_guess`, :func:`polish_guess` or :func:`solve_guess`)
    on one core, the task rebuilt from its dict."""
    return stage(TossTask.from_dict(task_dict).compile(), settings, item, nthread=1)


Stages = Callable[[Callable, list], list]
"""``run(stage, items)``: :func:`screen_guess`, :func:`polish_guess` or :func:`solve_guess` of every item, in order."""

Progress = Callable[[str], None]
"""Called in the calling process once a stage of one guess has finished, with the stage's name
('screen', 'polish' or 'solve'): a progress display's tick."""


def _stages(stack: ExitStack, task: TossTask, compiled: CompiledTask, settings: ReferenceSettings,
            workers: int, progress: Progress | None = None) -> Stages:
    """The stages run in this process (one worker) or on a pool of ``workers`` processes that ``stack``
    closes; ``progress`` hears of every finished stage."""
    def ticked(stage, results):
        for result in results:
            if progress is not None:
                progress(stage.__name__.removesuffix("_guess"))
            yield result

    if workers == 1:
        def run(stage, items: list) -> list:
            return list(ticked(stage, (stage(compiled, settings, item) for item in items)))
        return run
    # fork: the children build their own MuJoCo objects and never touch the parent's idle
    # thread pools; spawn would re-run an unguarded calling script in every child.
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    if settings.cmaes_guesses or settings.extra_guesses:
        importlib.import_module("cma")  # its imports take 1.3 s: once here, not in every forked worker
    pool = stack.enter_context(ProcessPoolExecutor(max_workers=workers, mp_context=context))

    def run(stage, items: list) -> list:
        n = len(items)
        return list(ticked(stage, pool.map(_worker, [stage] * n, [task.to_dict()] * n, [settings] * n, items)))
    return run


def _spread(objectives: list[float | None]) -> dict:
    """result.json's spread of ``objectives`` (m/s; None: not counted as feasible)."""
    values = np.array([np.nan if v is None else v for v in objectives], float)
    ok = values[np.isfinite(values)]
    if not ok.size:
        return {"n": int(values.size), "n_feasible": 0}
    return {"n": int(values.size), "n_feasible": int(ok.size), "best_mps": float(ok.max()),
            "worst_mps": float(ok.min()), "median_mps": float(np.median(ok)), "std_mps": float(ok.std()),
            "range_mps": float(ok.max() - ok.min())}


def compute_reference(task: TossTask, settings: ReferenceSettings | None = None, workers: int | None = None,
                      cache_dir: Path | str | None = None, compiled: CompiledTask | None = None,
                      start_from: Guess | None = None, progress: Progress | None = None) -> Reference:
    """Screen every guess, polish the best, keep the best feasible replay (no caching of this result).

    ``workers``: parallel solves (one core each; default min(``envs.fanout.cores()``, guesses)); a batch of polishes
    or a round of further guesses takes one per worker, so how many solves run can depend on it.
    ``cache_dir``: where (a) looks up (b) for its warm start (None: (b) is computed).
    ``compiled``: the caller's compilation of ``task``, if it has one. ``start_from``: one more
    guess (the best (b) solve, when (b)'s ``fit_free_round`` solves (a) from it). ``progress``:
    told of every finished stage, those of a warm start and of the last round included.
    """
    settings = checked_settings(task, settings)
    if workers is not None:
        check_count("workers", workers)
    start = time.perf_counter()
    compiled = task.compile() if compiled is None else compiled
    if compiled.n_controls % settings.block:
        raise ValueError(f"block {settings.block} does not divide the {compiled.n_controls} control intervals")
    with RolloutEngine(compiled) as engine:
        guesses = initial_guesses(compiled, settings, engine)
    if start_from is not None:
        guesses.append(start_from)
    warm = None
    if not settings.spline and settings.warm_from_spline:
        spline_settings = settings.warm_settings()
        warm_start = time.perf_counter()
        warm = (reference(task, spline_settings, cache_dir, compiled=compiled, progress=progress)
                if cache_dir is not None
                else compute_reference(task, spline_settings, workers, compiled=compiled, progress=progress))
        start += time.perf_counter() - warm_start  # (a)'s own time excludes (b)'s
        guesses.append(Guess("best spline reference (b)", warm.excitations))
    workers = min(cores(), len(guesses)) if workers is None else int(workers)
    with ExitStack() as stack:
        run = _stages(stack, task, compiled, settings, workers, progress)
        runs = _screen_and_polish(run, guesses, settings, workers)
        runs = _confirming_rounds(run, runs, len(guesses), compiled, settings, workers)
        n_rounds = len(runs) - len(guesses)
        fit_free = None
        if settings.spline and settings.fit_free_round and _confirmations(runs, settings.confirm_tol) < 2:
            fits, fit_free = _fit_free_round(run, runs, task, compiled, settings, workers, progress)
            runs += fits
    wall = time.perf_counter() - start
    return _best_reference(compiled, settings, runs, wall, workers, n_rounds, fit_free, warm)


def _screen_and_polish(run: Stages, guesses: list[Guess], settings: ReferenceSettings, workers: int) -> list[Solve]:
    """Screen every guess, polish the best ``polish_guesses`` by their screens, then a batch of one
    per worker at a time while the best is unconfirmed; the solves in the order of the guesses."""
    screens = run(screen_guess, guesses)
    order = sorted(range(len(screens)), key=lambda i: screens[i].record.rank_mps, reverse=True)
    n_polish = min(settings.polish_guesses, len(screens))
    polished = dict(zip(order[:n_polish], run(polish_guess, [screens[i] for i in order[:n_polish]])))
    pending = order[n_polish:]
    while _confirmations(list(polished.values()), settings.confirm_tol) < 2 and pending:
        batch, pending = pending[:workers], pending[workers:]
        polished.update(zip(batch, run(polish_guess, [screens[i] for i in batch])))
    return [polished[i] if i in polished else unpolished(screens[i]) for i in range(len(screens))]


def _confirming_rounds(run: Stages, runs: list[Solve], n_guesses: int, compiled: CompiledTask,
                       settings: ReferenceSettings, workers: int) -> list[Solve]:
    """``runs`` and the solves of further guesses, a round of one per worker at a time, until the
    best is confirmed or ``extra_guesses`` are spent: new CMA-ES seeds, for (b) alternating with hops
    from the best solve."""
    seed = settings.seed + min(settings.cmaes_guesses, settings.n_guesses - 1)
    limit = n_guesses + settings.extra_guesses
    hop_rng, hops = np.random.default_rng([settings.seed, 1]), 0
    spline = SplineParameterization(compiled, settings.n_knots)
    with RolloutEngine(compiled) as engine:
        while _confirmations(runs, settings.confirm_tol) < 2 and len(runs) < limit:
            batch, best = [], _best(runs)
            for _ in range(min(workers, limit - len(runs))):
                if settings.spline and (len(runs) + len(batch) - n_guesses) % 2 == 0 and best.counts:
                    hops += 1
                    delta = hop_rng.uniform(-settings.hop_amplitude, settings.hop_amplitude, spline.n_params)
                    origin = best.screen.origin
                    batch.append(_perturbed(f"hop-{hops} of {origin}", spline, engine, delta, best.params,
                                            independent=False, origin=origin))
                else:
                    batch.append(Guess(f"cmaes-{seed}", cmaes_seed=seed))
                    seed += 1
            runs = runs + run(solve_guess, batch)
    return runs


def _fit_free_round(run: Stages, runs: list[Solve], task: TossTask, compiled: CompiledTask,
                    settings: ReferenceSettings, workers: int, progress: Progress | None) -> tuple[list[Solve], dict]:
    """(b)'s last round: the free reference (a) solved from (b)'s best, then solves from the spline fits
    of that (a)'s best solves; their solves and result.json's ``fit_free_round``."""
    free_start = time.perf_counter()
    warm_name = "best spline solve (b)"
    free = compute_reference(task, replace(settings, spline=False, warm_from_spline=False), workers,
                             compiled=compiled, start_from=Guess(warm_name, _best(runs).chosen.excitations),
                             progress=progress)
    top = free.result.objective_mps
    near = sorted((r for r in free.runs
                   if r.counts and r.chosen.record["objective_mps"] >= top - FIT_FREE_TOL * abs(top)),
                  key=Solve.rank, reverse=True)[:FIT_FREE_STARTS]
    # A fit inherits its (a) solve's start: independent if that was (the same origin cannot confirm twice).
    fits = [Guess(f"spline fit of (a) from {r.screen.guess}", r.chosen.excitations,
                  independent=r.screen.independent and r.screen.origin != warm_name, origin=r.screen.origin)
            for r in near]
    fit_runs = run(solve_guess, fits)
    return fit_runs, {"free_objective_mps": top, "free_wall_s": time.perf_counter() - free_start,
                      "fits": [{"from": r.screen.guess, "free_mps": r.chosen.record["objective_mps"],
                                "objective_mps": fit.chosen.record["objective_mps"], "feasible": fit.counts,
                                "independent": fit.screen.independent} for r, fit in zip(near, fit_runs)]}


def _best_reference(compiled: CompiledTask, settings: ReferenceSettings, runs: list[Solve], wall: float,
                    workers: int, n_rounds: int, fit_free: dict | None, warm: Reference | None) -> Reference:
    """The best solve's replay and its record: result.json's method-specific numbers (``extra``)."""
    best = _best(runs)
    chosen = best.chosen
    confirmations = _confirmations(runs, settings.confirm_tol)
    with RolloutEngine(compiled) as engine:
        rollouts = engine.simulate(chosen.excitations[None])
    steps_per_rollout = compiled.n_controls * compiled.n_substeps
    extra = {
        "reference": "b: spline knots" if settings.spline else "a: free excitations",
        "transcription": f"multiple shooting: {compiled.n_controls // settings.block} segments of "
                         f"{settings.block} control interval(s) of MuJoCo steps; joint ranges inside a segment: "
                         + ("every step" if settings.path_sharpness is None
                            else f"smooth max and min (rho {settings.path_sharpness:g})"),
        "settings": asdict(settings), "version": VERSION,
        "cost": -chosen.method_objective_mps,
        "iterations": best.ipopt.n_iter, "ipopt_status": best.ipopt.status,
        "ipopt_status_name": best.ipopt.status_name, "best_guess": best.screen.guess,
        "best_iteration": chosen.iteration, "stalled": best.stalled,
        "replay": replay_summary(chosen.method_objective_mps, rollouts.metrics.record(0)),
        "max_defect": best.max_defect,
        "spread": _spread([r.chosen.record["objective_mps"] if r.counts else None for r in runs]),
        "screen_spread": _spread([r.screen.objective_mps if r.screen.violation <= SCREEN_RANK_VIOLATION else None
                                  for r in runs]),
        "polished": sum(r.polished for r in runs),
        "confirmations": confirmations, "confirmed": confirmations >= 2, "extra_guesses_run": n_rounds,
        "fit_free_round": fit_free,
        "guesses": [r.summary() for r in runs],
        "workers": workers, "peak_control": float(np.max(chosen.excitations)),
    }
    if settings.spline:
        unclipped = chosen.unclipped
        lo, hi = float(unclipped.min()), float(unclipped.max())
        extra["spline_clip"] = {"unclipped_min": lo, "unclipped_max": hi, "active": bool(lo < 0.0 or hi > 1.0),
                                "clipped_fraction": float(np.mean((unclipped < 0.0) | (unclipped > 1.0)))}
    if warm is not None:
        extra["warm_start"] = {"objective_mps": warm.result.objective_mps, "path": str(warm.path) if warm.path else None,
                               "wall_s": warm.result.wall_s, "from_cache": warm.from_cache}
    result = RunResult.from_rollout(
        "multiple-shooting/" + ("spline" if settings.spline else "free"), compiled, rollouts,
        seed=settings.seed, n_rollouts=int(round(sum(r.steps for r in runs) / steps_per_rollout)),
        wall_s=wall, status=best.ipopt.status_name,
        params=None if best.params is None else best.params.tolist(), extra=extra)
    return Reference(result, rollouts, chosen.excitations, compiled, runs=runs)


def _best(runs: list[Solve]) -> Solve:
    return max((r for r in runs if r.polished), key=Solve.rank)


def _confirmations(runs: list[Solve], tol: float) -> int:
    """How many independent starts (guesses, not hops; distinct origins) have a solve that reached the
    best feasible replay, to ``tol`` relative: two mean that the best is not one start's accident."""
    ok = [(r.chosen.record["objective_mps"], r.screen.independent, r.screen.origin) for r in runs if r.counts]
    if not ok:
        return 0
    best = max(v for v, _, _ in ok)
    return len({origin for v, independent, origin in ok if independent and v >= best - tol * max(abs(best), 1e-12)})


def reference(task: TossTask | None = None, settings: ReferenceSettings | None = None,
              cache_dir: Path | str | None = DEFAULT_CACHE, recompute: bool = False,
              workers: int | None = None, compiled: CompiledTask | None = None,
              progress: Progress | None = None) -> Reference:
    """The cached reference of ``task`` (default: Arm28's toss) with ``settings`` (default: (a)).

    Looks in ``cache_dir/<cache_key>``; computes and stores it if missing, damaged (its files do not
    match their digests), stale (its replay no longer gives the stored objective, e.g. after a model
    change) or ``recompute``.
    ``cache_dir=None`` computes without caching. ``compiled``: the caller's compilation of ``task``.
    ``progress``: told of every finished stage of a computation (:data:`Progress`).
    """
    task = TossTask() if task is None else task
    settings = checked_settings(task, settings)
    compiled = task.compile() if compiled is None else compiled  # once: key, replay, solve and store share it
    if cache_dir is None:
        return compute_reference(task, settings, workers, compiled=compiled, progress=progress)
    folder = Path(cache_dir) / cache_key(task, settings, compiled)
    if not recompute:
        cached = load_reference(folder, task, compiled)
        if cached is not None:
            return cached
    ref = compute_reference(task, settings, workers, cache_dir, compiled=compiled, progress=progress)
    ref.path = store_reference(folder, ref)
    return ref
