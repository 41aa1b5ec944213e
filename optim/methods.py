"""Shooting optimization of the toss by one method: the library entry of ``predkin optimize``.

:func:`run_method` is the entry point for code (the command, the comparison, the benchmark): one
method on one task with a flat options dict, returning the run's :class:`optim.result.RunResult`,
the best rollout and the history (rollouts, best feasible v so far, best v of any kind). Every
method starts from the static-pose knots (feasible at t = 0) unless ``warm_start`` names a
result.json with ``params`` or an excitation CSV/.sto (fitted to the spline by least squares).

The reported point is the best feasible toss any rollout of the run found (by the task's own
metrics), or, if none was feasible, the best of any kind; the solver's own final point is in
``extra["final"]``.

Run folder (``optim.result``): config.json (before the run), status.json (running, interrupted or
complete; ``envs.records``), result.json, history.csv, convergence.png, the best trajectory and
its plots; the population methods (:data:`POPULATION_METHODS`) also checkpoint.pkl (every
generation, for a resume); IPOPT also
ipopt_calls.csv and ipopt_calls.png (Figure 8). A folder holding another run is refused unless
``overwrite``; a resume continues only a checkpoint written under the folder's own config.json
(both carry the config's digest).
"""
from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

METHODS = ("ipopt", "slsqp", "trust-constr", "cmaes", "cmaes-ipop", "cmaes-bipop", "cmaes+ipopt", "pso", "ngopt")
POPULATION_METHODS = ("cmaes", "cmaes-ipop", "cmaes-bipop", "cmaes+ipopt", "pso", "ngopt")
"""The methods that run through ``optim.population.run_population`` (checkpoint every generation)."""
CHECKPOINT = "checkpoint.pkl"
POLISH_FRACTION = 1 / 3
"""Share of ``max_rollouts`` that ``cmaes+ipopt`` keeps for IPOPT unless ``polish_rollouts`` is
set (docs/decisions.md, "CMA-ES then IPOPT")."""


@dataclass(frozen=True)
class RunOptions:
    """Options every method takes."""

    seed: int = 0
    """Seed of the population methods; the gradient methods are deterministic."""
    max_rollouts: int = 3000
    """Budget of rollouts (each 2 s toss, finite-difference points included)."""
    max_wall_s: float | None = None
    """Optional wall-clock limit (s); the result then depends on the machine's speed."""
    warm_start: str | None = None
    """result.json with 'params', or an excitation CSV/.sto to fit; None: the static-pose knots."""
    progress: bool = False
    """Show a tqdm progress bar (the CLI turns it on)."""
    polish_rollouts: int = 0
    """Population methods only: rollouts of ``max_rollouts`` kept for an IPOPT polish of the best
    feasible point found (the run is then labelled e.g. 'pso-20+ipopt'); 0: no polish;
    ``cmaes+ipopt``: :data:`POLISH_FRACTION` of the budget unless set."""

    def __post_init__(self):
        from optim.problem import require_integer  # lazily: the parser is built without the engine

        require_integer("max_rollouts", self.max_rollouts, 1)
        require_integer("seed", self.seed, 0)
        require_integer("polish_rollouts", self.polish_rollouts, 0)
        if self.polish_rollouts >= self.max_rollouts:
            raise ValueError(f"polish_rollouts ({self.polish_rollouts}) must be below "
                             f"max_rollouts ({self.max_rollouts})")
        if self.max_wall_s is not None and not (np.isfinite(self.max_wall_s) and self.max_wall_s > 0):
            raise ValueError(f"max_wall_s must be positive, got {self.max_wall_s}")


def _method_options_class(method: str):
    from optim.gradient import IpoptOptions, SLSQPOptions, TrustConstrOptions
    from optim.population import CMAESOptions, PSOOptions
    from optim.restarts import RestartCMAESOptions

    classes = {"ipopt": IpoptOptions, "slsqp": SLSQPOptions, "trust-constr": TrustConstrOptions,
               "cmaes": CMAESOptions, "cmaes-ipop": RestartCMAESOptions, "cmaes-bipop": RestartCMAESOptions,
               "cmaes+ipopt": CMAESOptions, "pso": PSOOptions}
    if method == "ngopt":  # lazily: nevergrad is imported only for its method
        from optim.portfolio import NevergradOptions

        return NevergradOptions
    if method not in classes:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    return classes[method]


DEFAULT_CONSTRAINTS = {method: "sampled" for method in METHODS}
"""Constraint form per method unless set. Sampled rows: the gradient methods went further on them
than on the few log-sum-exp rows, and the black-box methods need them for the time-averaged
violation (``optim.population``)."""


DEFAULT_STEPS = {"slsqp": 1e-4, "trust-constr": 1e-4}
"""Finite-difference step per method unless set (else ProblemOptions' 1e-6). At the static pose
the activation dynamics has a kink (forward and backward slopes differ by about 2x); from there
SLSQP and trust-constr made progress on a 0.5-s toss with h = 1e-4 (0.40 and 0.11 m/s in 300
rollouts) but not with 1e-6 (7e-6 and 0.08 m/s); IPOPT did better with 1e-6 (see optim.problem)."""


def split_options(method: str, options: dict | None, robust: bool = False):
    """(RunOptions, ProblemOptions, method options) from one flat dict; an unknown key raises.
    ``robust``: the task has a model-error set (``cmaes+ipopt`` then takes forward differences,
    as the transition derivatives take one model)."""
    from optim.problem import ProblemOptions

    method_class = _method_options_class(method)
    options = dict(options or {})
    groups = (RunOptions, ProblemOptions, method_class)
    names = [{f.name for f in fields(cls)} for cls in groups]
    unknown = sorted(set(options) - set().union(*names))
    if unknown:
        known = sorted(set().union(*names))
        raise ValueError(f"unknown option(s) {unknown} for method {method!r}; known: {known}")
    options.setdefault("constraints", DEFAULT_CONSTRAINTS[method])
    if method in DEFAULT_STEPS:
        options.setdefault("step", DEFAULT_STEPS[method])
    if method == "cmaes+ipopt":
        options.setdefault("difference", "forward" if robust else "transition")
        options.setdefault("polish_rollouts", int(options.get("max_rollouts", RunOptions.max_rollouts) * POLISH_FRACTION))
        if not options["polish_rollouts"]:
            raise ValueError("cmaes+ipopt needs polish_rollouts >= 1 (its IPOPT phase); for CMA-ES alone use cmaes")
    if options.get("polish_rollouts") and method not in POPULATION_METHODS:
        raise ValueError(f"polish_rollouts is for the population methods {POPULATION_METHODS}, not {method}")
    return tuple(cls(**{k: v for k, v in options.items() if k in group}) for cls, group in zip(groups, names))


def warm_start_params(path, problem) -> np.ndarray:
    """Knots from a result.json ('params') or an excitation file (least-squares fit), clipped into the box."""
    from envs.records import read_json
    from envs.trajectory import read_excitations

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"warm start {path} does not exist")
    if path.suffix == ".json":
        params = read_json(path).get("params")
        if params is None:
            raise ValueError(f"warm start {path} has no 'params'")
        x = problem.spline.check(params)[0]
    else:
        x = problem.spline.fit(read_excitations(path, problem.task))
    return np.clip(x, problem.lb, problem.ub)


def run_method(method: str, task, options: dict | None = None, out: str | Path | None = None,
               resume: bool = False, overwrite: bool = False):
    """Run one method on ``task`` (TossTask or CompiledTask); returns (RunResult, best Rollouts, history).

    ``options``: flat dict of RunOptions, ProblemOptions and the method's options (an unknown key
    raises). ``out``: the run folder (``envs.records.start_run``: a folder holding another run is
    refused unless ``overwrite``). ``resume``: continue from ``out``'s checkpoint, which must belong
    to ``out``'s config.json. The folder's status is ``complete`` only once every output is written.
    """
    from envs.records import check_output_folder, reopen_run, run_digest, running, start_run
    from envs.task import CompiledTask
    from optim.problem import ShootingProblem
    from optim.result import run_config, write_run

    compiled = task if isinstance(task, CompiledTask) else task.compile()
    run_options, problem_options, method_options = split_options(method, options, robust=len(compiled.variants) > 1)
    if resume and method not in POPULATION_METHODS:
        raise ValueError(f"--resume: only the population methods {POPULATION_METHODS} checkpoint; "
                         f"{method} reruns from the start")
    if resume and out is None:
        raise ValueError("resume needs the run folder")
    out = None if out is None else (Path(out) if resume else check_output_folder(out))
    problem = ShootingProblem(compiled, problem_options)
    try:
        x0 = (problem.spline.static_params() if run_options.warm_start is None
              else warm_start_params(run_options.warm_start, problem))
        resolved = {**asdict(run_options), **asdict(problem_options), **asdict(method_options)}
        del resolved["progress"]  # how the run is shown, not what it computes
        digest, state = None, None
        if resume:
            digest = run_digest(out)
            state = _resume_state(out, digest)
            reopen_run(out, digest)
        elif out is not None:
            digest = start_run(out, run_config(method, compiled, resolved), overwrite)
        with nullcontext() if out is None else running(out, digest):
            result, best_rollouts, history = _solve(method, compiled, problem, x0, run_options, problem_options,
                                                    method_options, out, state, digest)
            if out is not None:
                write_run(out, result, compiled, best_rollouts, history)
                if problem.call_log:  # IPOPT, or a polish
                    _write_call_order(out, problem.call_log)
        return result, best_rollouts, history
    finally:
        problem.close()


def _solve(method, compiled, problem, x0, run_options: RunOptions, problem_options, method_options,
           out: Path | None, state: dict | None, digest: str | None):
    """(RunResult, best Rollouts, history) of one method's run on ``problem``; ``state``: the
    checkpoint a population method resumes from."""
    from optim.gradient import IpoptOptions
    from optim.result import RunResult

    start = time.perf_counter()
    label = f"pso-{method_options.popsize}" if method == "pso" else method
    if method in POPULATION_METHODS:  # with polish_rollouts (always for cmaes+ipopt), then IPOPT
        status, extra, final, wall = _run_population(method, problem, x0, run_options, method_options, out, state,
                                                     digest)
        if run_options.polish_rollouts and problem.best_feasible is not None:
            start = time.perf_counter()
            extra["polish"] = {"population_status": status, "from_mps": problem.best_feasible[0]}
            remaining = None if run_options.max_wall_s is None else max(run_options.max_wall_s - wall, 1e-3)
            status, polish, final = _run_gradient("ipopt", problem, problem.best_feasible[1],
                                                  replace(run_options, max_wall_s=remaining), IpoptOptions())
            extra["polish"].update(polish)
            wall += time.perf_counter() - start
            label += "" if label.endswith("+ipopt") else "+ipopt"
    else:
        status, extra, final = _run_gradient(method, problem, x0, run_options, method_options)
        wall = time.perf_counter() - start
    best = problem.best_feasible or problem.best_any
    x_best = best[1] if best is not None else final
    best_rollouts = problem.rollout(x_best)
    final_metrics = problem.rollout(final).metrics.record(0)
    extra.update(problem.counters(), constraint_form=problem_options.constraints, n_constraints=problem.m,
                 final={"objective_mps": final_metrics["objective_mps"], "feasible": final_metrics["feasible"],
                        "violation": final_metrics["violation"], "params": final.tolist()})
    result = RunResult.from_rollout(
        label, compiled, best_rollouts, 0, seed=run_options.seed if method in POPULATION_METHODS else None,
        n_rollouts=problem.n_rollouts, wall_s=wall, status=status, n_unique=problem.n_unique,
        params=x_best.tolist(), extra=extra)
    return result, best_rollouts, np.asarray(problem.history, dtype=float).reshape(-1, 3)


def _run_gradient(method, problem, x0, run_options: RunOptions, method_options):
    from optim.gradient import call_order_summary, solve_ipopt_shooting, solve_scipy_shooting

    if method == "ipopt":
        run = solve_ipopt_shooting(problem, x0, method_options, run_options.max_rollouts, run_options.max_wall_s,
                                   progress=run_options.progress)
        run.extra["call_order"] = call_order_summary(problem.call_log)
    else:
        run = solve_scipy_shooting(problem, method, x0, method_options, run_options.max_rollouts,
                                   run_options.max_wall_s, progress=run_options.progress)
    return run.status, {"n_iter": run.n_iter, "success": run.success, **run.extra}, run.x


def _resume_state(out: Path, digest: str) -> dict | None:
    """The checkpoint in ``out`` if it belongs to the run of config digest ``digest``; None if the run
    was killed before its first generation (it then starts afresh)."""
    from optim.population import read_checkpoint

    checkpoint = out / CHECKPOINT
    if not checkpoint.exists():
        return None
    state = read_checkpoint(checkpoint)
    if state["config_digest"] != digest:
        raise ValueError(f"--resume: {checkpoint} belongs to the run with config digest {state['config_digest']}, "
                         f"not to {out / 'config.json'} (digest {digest}); pass --overwrite to start again")
    return state


def population_optimizer(method, problem, x0, seed: int, method_options, budget: int):
    """The ask/tell optimizer of a population method (``optim.population``)."""
    from optim.population import CMAES, PSO

    if method in ("cmaes", "cmaes+ipopt"):
        return CMAES(x0, problem.lb, problem.ub, seed, method_options)
    if method in ("cmaes-ipop", "cmaes-bipop"):
        from optim.restarts import RestartCMAES

        return RestartCMAES(x0, problem.lb, problem.ub, seed, method_options, regime=method.partition("-")[2])
    if method == "pso":
        return PSO(x0, problem.lb, problem.ub, seed, method_options)
    from optim.portfolio import NevergradOptimizer

    # nevergrad picks its algorithm by the budget in parameter vectors, each a rollout per model
    return NevergradOptimizer(x0, problem.lb, problem.ub, seed, method_options, budget // len(problem.variants))


def _run_population(method, problem, x0, run_options: RunOptions, method_options, out: Path | None,
                    state: dict | None, digest: str | None):
    from optim.population import run_population

    checkpoint = None if out is None else out / CHECKPOINT
    budget = run_options.max_rollouts - run_options.polish_rollouts
    optimizer = (None if state is not None
                 else population_optimizer(method, problem, x0, run_options.seed, method_options, budget))
    run = run_population(optimizer, problem, budget, max_wall_s=run_options.max_wall_s,
                         checkpoint=checkpoint, resume=state, progress=run_options.progress, config_digest=digest)
    optimizer = run.extra.pop("optimizer")
    final = optimizer.final_point()
    extra = {"generations": run.generations, "popsize": optimizer.popsize, **optimizer.summary()}
    return run.status, extra, final, run.wall_s


def resume_method(out: str | Path, progress: bool = False):
    """Continue the population method's run in ``out`` (its config.json and checkpoint.pkl); a
    run with an IPOPT phase (``cmaes+ipopt``, ``polish_rollouts``) killed in that phase reruns the
    phase from its start, which IPOPT cannot checkpoint (the same rollouts: IPOPT is deterministic)."""
    from envs.records import read_json
    from envs.task import TossTask

    out = Path(out)
    config_path = out / "config.json"
    if not config_path.exists():
        raise FileNotFoundError(f"--resume: {config_path} does not exist")
    config = read_json(config_path)
    missing = [key for key in ("method", "task", "options") if key not in config]
    if missing:
        raise ValueError(f"--resume: {config_path} has no {', '.join(missing)}; not a predkin optimize run")
    return run_method(config["method"], TossTask.from_dict(config["task"]), {**config["options"], "progress": progress},
                      out, resume=True)


def _write_call_order(out: Path, call_log):
    from envs.records import atomic_write
    from optim.gradient import plot_call_order

    rows = [f"{i},{name},{vector}" for i, (name, vector) in enumerate(call_log)]
    text = "call,callback,vector\n" + "\n".join(rows) + "\n"
    atomic_write(out / "ipopt_calls.csv", lambda tmp: tmp.write_text(text))
    plot_call_order(out / "ipopt_calls.png", call_log, "IPOPT callback order (cf. report Figure 8)")
