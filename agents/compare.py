"""Every method on one toss, against the two references; one table, one set of plots (the
library of ``predkin compare``: :func:`compare` of :class:`CompareOptions`).

Methods (``CompareOptions.methods``, default :data:`METHODS`): the multiple-shooting references
(b) ``reference-spline`` (the 32-knot spline space; the fractions in the table are of (b)) and (a)
``reference-free`` (excitations free every 10 ms, also started from (b)), the shooting methods
``ipopt``, ``slsqp``, ``cmaes``, ``cmaes-ipop``, ``cmaes-bipop``, ``cmaes+ipopt``, ``pso-20``,
``pso-95`` and ``ngopt`` (``optim.methods.run_method``, cold from the static-pose knots) and the
learned controllers ``ppo`` and ``sac`` (``agents.train``; or a finished ``predkin train`` folder
given in ``CompareOptions.learned_runs``). Every result is replayed through the same engine and
judged by the same task metrics, on ``CompareOptions.task``: with a ``model_error`` every method,
the references and the learned controllers included, is judged by its worst case over the
model-error set, so that the table's tosses hold in OpenSim too (the command's default is
``envs.task.PREDICTION_MODEL_ERROR``).

Budgets (:data:`BUDGETS`): ``quick`` (about half an hour on 2 cores, with OpenSim replays, one
seed, 2,000 rollouts a shooting run) and ``full`` (five seeds, three for PPO and SAC, whose full
training is long; 10,000 rollouts a shooting run, 5,000 for ``cmaes+ipopt``: the budgets of the
baselines' goals, ``agents.bench_baselines``); the
stochastic methods (:data:`STOCHASTIC`) run the budget's seeds or every one of
``CompareOptions.seeds``, the deterministic ones once (:meth:`CompareOptions.seeds_of`). The
references come from the cache ``CompareOptions.cache`` (default
``envs.records.user_cache('reference')``) and are computed there if missing; a cached reference's
``wall_s`` is the time it took when it was computed.

``out`` gets one run folder per method and seed (``out/<method>/seed<k>/``: result.json,
trajectory, plots), ``table.md`` and ``table.csv`` (objective median, min, max and quartiles over
seeds; fraction of reference (b); feasible fraction; rollouts; wall time), ``summary.json`` (every
run, the budgets, the machine), ``convergence.png`` (best feasible objective against rollouts, every
method on one axis; learned controllers against training episodes), ``anytime.png`` and
``anytime.csv`` (``agents.anytime``: the fraction of each method's runs whose best feasible toss has
reached 50, 80, 90, 95 and 99 % of reference (b), against rollouts), ``joints.png`` (joint
angles and hand velocity of each method's best run), ``excitations.png`` and, with
``CompareOptions.render``, ``toss.gif`` (each method's best toss beside reference (b), rendered
offscreen). With ``CompareOptions.resume`` the finished runs in ``out`` are kept and the others
continued (the population methods from their last generation, training from its last checkpoint).

Each method and seed is one unit of ``envs.fanout`` (:func:`run_unit` of a :class:`RunSpec`), run
by ``CompareOptions.executor`` (one after another in this process by default, or as Ray tasks);
reference (a) runs after the others, as it starts from (b) in the cache. Every unit writes its
run folder, and the table and plots are read back from the folders, so table.csv (which leaves
wall times to table.md and summary.json) is the same wherever the units ran. A unit that fails
is left out of the table, listed below it and in ``summary.json`` (``failed``); the others go on.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from agents.anytime import TARGETS, write_anytime
from agents.policies import require_rl
from agents.shipped import is_shipped, shipped_policy
from envs import ENV_IDS
from envs.plotting import pyplot, save_figure
from envs.records import atomic_write, user_cache
from envs.tables import check_seeds, fmt, spread, write_csv

REFERENCES = ("reference-spline", "reference-free")  # (b) first: (a) starts from it too
SHOOTING = ("ipopt", "slsqp", "cmaes", "cmaes-ipop", "cmaes-bipop", "cmaes+ipopt", "pso-20", "pso-95", "ngopt")
LEARNED = ("ppo", "sac")
METHODS = REFERENCES + SHOOTING + LEARNED
STOCHASTIC = ("cmaes", "cmaes-ipop", "cmaes-bipop", "cmaes+ipopt", "pso-20", "pso-95", "ngopt", "ppo", "sac")


@dataclass(frozen=True)
class Budget:
    """What each method may spend."""

    seeds: int
    """Seeds of the stochastic methods (0 .. seeds - 1)."""
    max_rollouts: int
    """Rollouts per shooting run (finite-difference points included)."""
    timesteps: dict
    """Decision steps of training per learned method."""
    reference: dict = field(default_factory=dict)
    """ReferenceSettings fields that differ from the defaults."""
    learned_seeds: int | None = None
    """Seeds of the learned methods, fewer where their training is long (None: ``seeds``)."""
    method_rollouts: dict = field(default_factory=dict)
    """Shooting method -> its rollouts per run where they differ from ``max_rollouts``."""

    def rollouts_of(self, method: str) -> int:
        """Rollouts per run of the shooting ``method``."""
        return self.method_rollouts.get(method, self.max_rollouts)


BUDGETS = {
    "quick": Budget(seeds=1, max_rollouts=2000, timesteps={"ppo": 20_000, "sac": 2_000},
                    reference={"n_guesses": 2, "extra_guesses": 0, "fit_free_round": False}),
    # The baselines' goals (agents.bench_baselines): 10,000 rollouts for a pure black-box method, 5,000 for cmaes+ipopt.
    "full": Budget(seeds=5, max_rollouts=10_000, timesteps={"ppo": 1_000_000, "sac": 200_000}, learned_seeds=3,
                   method_rollouts={"cmaes+ipopt": 5_000}),
}


@dataclass
class MethodRun:
    """One run of one method: its record, its replayed best toss, its convergence history."""

    method: str
    seed: int | None
    result: "RunResult"
    rollouts: "Rollouts"
    history: np.ndarray | None
    """Rows (rollouts or training episodes, best feasible m/s so far, best m/s of any kind)."""
    path: Path | None
    reused: bool = False
    """Taken from an earlier run (the cache, a finished folder, ``CompareOptions.learned_runs``)
    instead of run now."""


def reference_settings(budget: Budget, spline: bool):
    from optim.reference.settings import ReferenceSettings

    # (a) also starts from the (b) of the same budget, one more guess; its own guesses can be fewer.
    settings = replace(ReferenceSettings(spline=spline), **budget.reference)
    if not spline and budget.reference.get("n_guesses"):
        settings = replace(settings, n_guesses=max(1, settings.n_guesses - 1), warm_guesses=settings.n_guesses)
    return settings


# ---- running the methods ---------------------------------------------------------------------
def run_reference(compiled, budget: Budget, spline: bool, cache: Path | None, folder: Path) -> None:
    """Reference (b) (``spline``) or (a) from ``cache`` (computed there if missing) into the run folder ``folder``."""
    from optim.reference.cache import write_reference_run
    from optim.reference.multistart import reference

    from tqdm import tqdm

    method = "reference-spline" if spline else "reference-free"
    with tqdm(desc=method, unit="stage", leave=False) as bar:  # the bar the shooting runs show too
        ref = reference(compiled.task, reference_settings(budget, spline), cache, compiled=compiled,
                        progress=lambda stage: bar.update(1))
    write_reference_run(folder, ref)


def run_shooting(method: str, compiled, budget: Budget, seed: int, folder: Path, resume: bool,
                 overwrite: bool = False) -> None:
    from optim.methods import CHECKPOINT, run_method

    name, _, popsize = method.partition("-") if method.startswith("pso-") else (method, "", "")
    options = {"seed": seed, "max_rollouts": budget.rollouts_of(method), "progress": True}
    if popsize:
        options["popsize"] = int(popsize)
    continuing = resume and (folder / CHECKPOINT).exists()
    run_method(name, compiled, options, folder, resume=continuing, overwrite=overwrite)


def run_learned(method: str, task, budget: Budget, seed: int, folder: Path, resume: bool) -> None:
    from agents.train import TrainOptions, load_config, train

    env_id = ENV_IDS[task.model]
    timesteps = budget.timesteps[method]
    # Short budgets still evaluate (and keep the best snapshot) a few times.
    eval_freq = min(load_config(method, env_id).eval_freq, max(1, timesteps // 4))
    continuing = resume and any((folder / "checkpoints").glob("*.zip"))
    train(TrainOptions(algo=method, env=env_id, timesteps=timesteps, seed=seed, out=str(folder), resume=continuing,
                       eval_freq=eval_freq, progress_bar=True, model_error=task.model_error))


@dataclass(frozen=True)
class RunSpec:
    """One run of a comparison, a unit of ``envs.fanout`` (:func:`run_unit`): the method and seed,
    its run folder, and what it runs with."""

    method: str
    seed: int
    folder: Path
    task: "TossTask"
    budget: Budget
    cache: Path | None
    resume: bool = False
    """Continue a population method from its checkpoint, training from its last one."""
    overwrite: bool = False

    @property
    def label(self) -> str:
        return run_label(self.method, self.seed)


def run_label(method: str, seed: int) -> str:
    """A run's name in logs, the progress line and summary.json: the method, and its seed if it has seeds."""
    return method + (f" seed {seed}" if method in STOCHASTIC else "")


def run_unit(spec: RunSpec) -> dict:
    """Run ``spec`` into its folder -> its record's headline (objective, feasible, rollouts, wall time)."""
    compiled = spec.task.compile()
    if spec.method in REFERENCES:
        run_reference(compiled, spec.budget, spec.method == "reference-spline", spec.cache, spec.folder)
    elif spec.method in SHOOTING:
        run_shooting(spec.method, compiled, spec.budget, spec.seed, spec.folder, spec.resume, spec.overwrite)
    else:
        run_learned(spec.method, spec.task, spec.budget, spec.seed, spec.folder, spec.resume)
    record = json.loads((spec.folder / "result.json").read_text())
    return {k: record.get(k) for k in ("objective_mps", "feasible", "n_rollouts", "wall_s")}


def load_run(method: str, folder: Path, reused: bool = False, task=None) -> MethodRun:
    """A finished run folder (shooting or training), its controller replayed through the engine;
    ``task``: the TossTask the run must have solved (another raises ValueError)."""
    from agents.evaluate import evaluate_controller, load_controller
    from optim.result import RunResult, read_history, replays_to

    result = RunResult.from_dict(json.loads((folder / "result.json").read_text()))
    controller = load_controller(folder)
    if task is not None and controller.task != task:
        differ = sorted(k for k, v in task.to_dict().items() if controller.task.to_dict().get(k) != v)
        raise ValueError(f"{folder}: a run of another task (its {', '.join(differ)} differ from this comparison's)")
    evaluation = evaluate_controller(controller, episodes=1, seed=result.seed or 0)
    replayed = evaluation.result.objective_mps
    if not replays_to(result.objective_mps, replayed):
        raise ValueError(f"{folder}: its controller replays to {replayed} m/s, not the recorded "
                         f"{result.objective_mps} m/s (another model or task?)")
    history = read_history(folder / "history.csv")
    reused = reused or (method in REFERENCES and bool(result.extra.get("from_cache")))
    return MethodRun(method, result.seed if method in STOCHASTIC else None, result, evaluation.rollouts, history,
                     folder, reused)


def trained_task(folder: Path) -> "TossTask":
    """The task a finished train run folder's best snapshot was trained on."""
    from agents.policies import read_snapshot_meta
    from envs.task import TossTask

    return TossTask.from_dict(read_snapshot_meta(Path(folder) / "best_model")["task"])


def _check_learned_run(method: str, folder: Path, model: str) -> Path:
    folder = Path(folder)
    meta = folder / "model.json"
    if not meta.exists() or not (folder / "result.json").exists():
        raise ValueError(f"--{method} {folder}: not a finished `predkin train` folder (no model.json/result.json)")
    info = json.loads(meta.read_text())
    algo, env = info.get("algo"), info.get("env_id")
    if algo != method or env != ENV_IDS[model]:
        raise ValueError(f"--{method} {folder}: a {algo} run on {env}, not {method} on {ENV_IDS[model]}")
    return folder


# ---- the comparison ----------------------------------------------------------------------------
@dataclass
class CompareOptions:
    """One comparison: where it is written, the toss, the methods, their seeds and budget."""

    out: str
    model: str = "arm28"
    quick: bool = False
    """The quick budget (:data:`BUDGETS`) instead of the full one."""
    seeds: tuple[int, ...] | None = None
    """Seeds of every stochastic method (None: the budget's, 0 .. its count - 1)."""
    methods: tuple = METHODS
    learned_runs: dict = field(default_factory=dict)
    """method -> finished ``predkin train`` folder to evaluate instead of training. On the quick
    budget a learned method not given here takes its shipped policy (:mod:`agents.shipped`) when one
    ships for the model and was trained on this task, unless ``retrain``."""
    retrain: bool = False
    """Train the learned methods at the quick budget instead of evaluating the shipped policies."""
    cache: str | None = field(default_factory=lambda: str(user_cache("reference")))
    """The reference cache folder; None: the references are computed and not stored."""
    resume: bool = False
    """Continue the comparison in ``out`` (:func:`compare`): its finished runs are kept."""
    overwrite: bool = False
    """Replace a shooting method's run folder that holds a run of other options (else it is refused)."""
    render: bool = True
    """Render ``toss.gif``."""
    task: "TossTask | None" = None
    """None: the model's default toss. Another task (tests use a short one) excludes the learned
    methods, whose environments are registered on the default toss (a ``model_error`` is theirs too)."""
    budget_override: Budget | None = None
    """A budget other than the quick and full ones (tests)."""
    log: Callable[[str], None] | None = None
    """Hears a line as each method and seed starts and ends, and the comparison's warnings and notes."""
    opensim: bool = False
    """Replay each method's best toss open loop in OpenSim too (``envs.opensim_model.opensim_rollouts``):
    the table's OpenSim objective and feasibility columns."""
    executor: object = None
    """The ``envs.fanout`` executor of the runs, each method and seed a unit, and of the OpenSim
    replays (None: ``SerialExecutor``, the runs one after another in this process, the replays in a
    pool of processes, one per core)."""
    progress: bool = False
    """Show the executor's one progress line for the runs."""

    def __post_init__(self):
        from envs.task import TossTask

        if self.model not in ENV_IDS:
            raise ValueError(f"unknown model {self.model!r}; choose from {', '.join(ENV_IDS)}")
        if self.task is None:
            self.task = TossTask(model=self.model)
        elif self.task.model != self.model:
            raise ValueError(f"task is a {self.task.model} toss, not {self.model}")
        if (self.task != TossTask(model=self.model, model_error=self.task.model_error)
                and any(m in LEARNED for m in self.methods)):
            raise ValueError("the learned methods train on the default toss; drop them for another task")
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise ValueError(f"unknown or no methods {unknown}; choose from {', '.join(METHODS)}")
        learned = [m for m in self.methods if m in LEARNED]
        if learned:
            require_rl(f"the learned methods ({', '.join(learned)})")
        if self.seeds is not None:
            self.seeds = check_seeds(self.seeds)
        for method, folder in self.learned_runs.items():
            if method not in LEARNED:
                raise ValueError(f"learned_runs: {method!r} is not one of {', '.join(LEARNED)}")
            self.learned_runs[method] = _check_learned_run(method, folder, self.model)
        if self.quick and not self.retrain:
            for method in (m for m in learned if m not in self.learned_runs):
                folder = shipped_policy(method, self.model)
                if folder is not None and trained_task(folder) == self.task:
                    self.learned_runs[method] = _check_learned_run(method, folder, self.model)

    @property
    def budget(self) -> Budget:
        budget = self.budget_override or BUDGETS["quick" if self.quick else "full"]
        return budget if self.seeds is None else replace(budget, seeds=len(self.seeds), learned_seeds=None)

    def seeds_of(self, method: str) -> tuple[int, ...]:
        """The seeds ``method`` runs: every one of ``seeds`` if given, else the budget's 0 .. count - 1
        (a learned method's count its ``learned_seeds`` if set); a deterministic method, or a learned
        one given as a finished run, runs once (seed 0)."""
        if method not in STOCHASTIC or method in self.learned_runs:
            return (0,)
        if self.seeds is not None:
            return self.seeds
        learned_seeds = self.budget.learned_seeds
        count = learned_seeds if method in LEARNED and learned_seeds is not None else self.budget.seeds
        return tuple(range(count))


def compare(options: CompareOptions) -> dict:
    """Run every method of ``options``; write the table, the plots and ``summary.json``; -> summary.
    ``options.out`` is opened as a run folder (``envs.records``): a folder of another comparison
    (another task or per-run budget) is refused unless ``overwrite`` (which clears it); ``resume``
    continues only a comparison of the same config, with any methods and seeds, its old summary
    removed first."""
    from envs.records import machine_info, resume_run, running, start_run

    out, task = Path(options.out), options.task
    # What a comparison's runs depend on; a resume may add methods and seeds.
    per_run = {k: v for k, v in asdict(options.budget).items() if k not in ("seeds", "learned_seeds")}
    config = {"command": "compare", "model": options.model, "task": task.to_dict(), "budget": per_run,
              "machine": machine_info()}
    if options.resume and (out / "config.json").exists():
        digest = resume_run(out, config)
    else:
        digest = start_run(out, config, options.overwrite)
    with running(out, digest):
        return _compare(options, out)


def run_folder_of(out: Path, method: str, seed: int) -> Path:
    """Where a comparison in ``out`` writes ``method``'s run of ``seed``."""
    return out / method if method in REFERENCES else out / method / f"seed{seed}"


def _compare(options: CompareOptions, out: Path) -> dict:
    from envs.fanout import SerialExecutor, Unit, failures, logger, units_record
    from envs.records import CONFIG, machine_info, write_json

    budget, task = options.budget, options.task
    compiled = task.compile()  # once, for every plot
    cache = None if options.cache is None else Path(options.cache)
    executor = options.executor or SerialExecutor()
    start = time.perf_counter()
    log = options.log or (lambda line: None)
    order = [(method, seed) for method in options.methods for seed in options.seeds_of(method)]
    runs: dict[tuple, MethodRun] = {}
    specs: dict[tuple, RunSpec] = {}
    for method, seed in order:
        folder = run_folder_of(out, method, seed)
        if method in options.learned_runs:
            runs[method, seed] = load_run(method, options.learned_runs[method], reused=True, task=task)
        elif options.resume and method not in REFERENCES and (folder / "result.json").exists():
            # A reference is read from the cache again (cheap), its folder rewritten.
            runs[method, seed] = load_run(method, folder, reused=True, task=task)
            log(f"{run_label(method, seed)}: kept from the earlier run")
        else:
            specs[method, seed] = RunSpec(method, seed, folder, task, budget, cache, options.resume, options.overwrite)

    done = logger(log, lambda r: f"{fmt(r['objective_mps'])} m/s, feasible {r['feasible']}, "
                                 f"{r['n_rollouts']} rollouts, {r['wall_s']:.1f} s of its own")

    # (a) starts from (b) (from the cache): it runs after everything else.
    waves = [[k for k in specs if k[0] != "reference-free"], [k for k in specs if k[0] == "reference-free"]]
    outcomes = {}
    for wave in filter(None, waves):
        units = [Unit(specs[k].label, run_unit, (specs[k],)) for k in wave]
        for key, outcome in zip(wave, executor.run(units, shared=out / CONFIG, on_done=done,
                                                   progress=options.progress)):
            outcomes[key] = outcome
    failed = failures(outcomes.values())
    for key, outcome in outcomes.items():
        if outcome.ok:  # the table is assembled from the run folders
            runs[key] = load_run(key[0], specs[key].folder, task=task)
    runs = [runs[k] for k in order if k in runs]
    if not runs:
        raise RuntimeError("every run of the comparison failed: "
                           + "; ".join(f"{label}: {error}" for label, error in failed.items()))
    wall = time.perf_counter() - start

    reference_mps = next((r.result.objective_mps for r in runs if r.method == "reference-spline"), None)
    warning = reference_warning(runs, reference_mps)
    if warning:
        log(f"warning: {warning}")
        reference_mps = None  # no fractions of a reference that is not the optimum of its space
    note = unconfirmed_note(runs) if reference_mps is not None else None
    if note:
        log(f"note: {note}")
    rows = table_rows(runs, reference_mps)
    if options.opensim:
        judged = opensim_judgements(best_runs(runs), compiled, executor)
        for row in rows:
            row.update(judged.get(row["method"], {}))
        log(f"OpenSim replays of {len(judged)} best tosses: "
            f"{max((j.get('opensim_wall_s', 0) for j in judged.values()), default=0):.0f} s the longest")
    paths = {"table_md": write_table_md(out / "table.md", rows, options, reference_mps, wall, warning or note,
                                             failed),
             "table_csv": write_table_csv(out / "table.csv", rows),
             "convergence": plot_convergence_all(out / "convergence.png", runs, task.model),
             "joints": plot_joints(out / "joints.png", best_runs(runs), compiled),
             "excitations": plot_excitations(out / "excitations.png", best_runs(runs), compiled),
             **write_anytime(out, runs, reference_mps, method_colours({r.method for r in runs}),
                             f"Anytime on {task.model}", LEARNED,
                             warning or "reference (b) is not among this comparison's methods")}
    if options.render:
        paths["video"] = render_comparison(out / "toss.gif", best_runs(runs), compiled)
    summary = {"model": options.model, "task": task.to_dict(), "budget": budget_name(options),
               "budgets": asdict(budget), "failed": failed, "executor": executor.name, "units": units_record(outcomes.values()),
               "wall_s": wall, "reference_spline_mps": reference_mps, "warning": warning, "table": rows,
               "runs": [{**r.result.to_dict(), "label": r.result.method, "method": r.method, "seed": r.seed,
                         "path": str(r.path), "reused": r.reused} for r in runs],
               "files": {k: str(v) for k, v in paths.items()}, "machine": machine_info(),
               "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    write_json(out / "summary.json", summary)
    return summary


def reference_warning(runs: list[MethodRun], reference_mps: float | None) -> str | None:
    """Why reference (b) cannot be the yardstick, if it cannot: it is infeasible, or a shooting
    method found a better feasible toss in the same spline space (the reference solve failed)."""
    from optim.reference.cache import reference_doubt

    spline_ref = next((r for r in runs if r.method == "reference-spline"), None)
    if spline_ref is None:
        return None
    rivals = {r.method: r.result.objective_mps for r in best_runs(runs) if r.method in SHOOTING and r.result.feasible}
    doubt = reference_doubt(reference_mps, spline_ref.result.feasible, rivals)
    return doubt if doubt is None or not spline_ref.result.feasible else f"{doubt} (see {spline_ref.path}/result.json)"



def unconfirmed_note(runs: list[MethodRun]) -> str | None:
    """A caveat when no second guess of reference (b)'s solve reached its best (``confirmed`` in its
    record): a better optimum may exist, so the fractions are upper bounds."""
    spline_ref = next((r for r in runs if r.method == "reference-spline"), None)
    if spline_ref is None or spline_ref.result.extra.get("confirmed", True):
        return None
    guesses = spline_ref.result.extra.get("spread", {})
    return (f"reference (b) was reached by one of its {guesses.get('n', '?')} guesses only (they ended at "
            f"{fmt(guesses.get('worst_mps'))} to {fmt(guesses.get('best_mps'))} m/s): a better optimum may exist, "
            f"so the fractions are upper bounds")


def budget_name(options: CompareOptions) -> str:
    return "custom" if options.budget_override else "quick" if options.quick else "full"


def judge_in_opensim(task, excitation: np.ndarray) -> dict:
    """OpenSim's objective and feasibility of ``excitation`` (steps x muscles) on ``task``, replayed open loop."""
    from envs.opensim_model import opensim_rollouts

    replay, wall = opensim_rollouts(task.compile(), excitation)
    record = replay.metrics.record(0)
    return {"opensim_objective_mps": record["objective_mps"], "opensim_feasible": record["feasible"],
            "opensim_wall_s": wall}


def opensim_judgements(runs: list[MethodRun], compiled, executor=None) -> dict:
    """method -> OpenSim's objective and feasibility of its best toss, each replay a unit of one
    core (OpenSim is single-threaded) of ``executor.sized(1)`` (None: ``SerialExecutor``'s, a pool
    of processes over this machine's cores); a failed replay gives its ``opensim_error``."""
    from envs.fanout import SerialExecutor, Unit

    units = [Unit(r.method, judge_in_opensim, (compiled.task, r.rollouts.excitation[0])) for r in runs]
    outcomes = (executor or SerialExecutor()).sized(1).run(units)
    return {o.key: o.value if o.ok else {"opensim_error": o.error} for o in outcomes}


def best_runs(runs: list[MethodRun]) -> list[MethodRun]:
    """The best run of each method, in the order the methods ran."""
    best: dict[str, MethodRun] = {}
    for run in runs:
        if run.method not in best or run.result.rank() > best[run.method].result.rank():
            best[run.method] = run
    return list(best.values())


def table_rows(runs: list[MethodRun], reference_mps: float | None) -> list[dict]:
    rows = []
    for method in dict.fromkeys(r.method for r in runs):
        group = [r for r in runs if r.method == method]
        values = spread(r.result.objective_mps for r in group)
        median = values["median"]
        rows.append({
            "method": method, "runs": len(group),
            **{f"objective_{k}_mps": values[k] for k in ("median", "min", "max", "q1", "q3")},
            "fraction_of_spline_reference": (median / reference_mps if median is not None and reference_mps
                                             else None),
            "feasible_fraction": float(np.mean([r.result.feasible for r in group])),
            "rollouts_median": float(np.median([r.result.n_rollouts for r in group])),
            "wall_s_median": float(np.median([r.result.wall_s for r in group])),
            "reused": all(r.reused for r in group),
        })
    return rows


CSV_LEFT_OUT = ("wall_s_median", "reused", "opensim_wall_s")
"""Row keys table.csv leaves to table.md and summary.json: they depend on where and when the runs
ran, and the same comparison gives the same table.csv serially and on Ray."""


def write_table_csv(path: Path, rows: list[dict]) -> Path:
    return write_csv(path, rows, [k for k in rows[0] if k not in CSV_LEFT_OUT])


def learned_budgets(options: CompareOptions) -> list[str]:
    """What each learned method in the table was trained with: the budget, or the given run."""
    parts = []
    for method in (m for m in LEARNED if m in options.methods):
        folder = options.learned_runs.get(method)
        if folder is None:
            parts.append(f"{method} {options.budget.timesteps[method]:,} decision steps")
        else:
            steps = json.loads((Path(folder) / "model.json").read_text()).get("num_timesteps")
            source = f"the shipped agents/trained/{Path(folder).name}" if is_shipped(folder) else str(folder)
            parts.append(f"{method} from {source} ({steps:,} decision steps)" if steps else f"{method} from {source}")
    return parts


def shooting_budget_clause(budget: Budget) -> str:
    """The shooting runs' rollouts, the methods with their own apart."""
    own = "".join(f", {method} {rollouts}" for method, rollouts in budget.method_rollouts.items())
    return f"{budget.max_rollouts} rollouts per run{own}"


def seeds_clause(options: CompareOptions) -> str:
    """How many seeds the stochastic methods ran, the learned ones' apart where the budget gives them fewer."""
    budget = options.budget
    learned = [m for m in LEARNED if m in options.methods and m not in options.learned_runs]
    if not learned or budget.learned_seeds in (None, budget.seeds):
        return f"stochastic methods over {budget.seeds} seed(s)"
    return (f"stochastic methods over {budget.seeds} seed(s), {' and '.join(learned)} over {budget.learned_seeds} "
            f"(their training is long)")


def write_table_md(path: Path, rows: list[dict], options: CompareOptions, reference_mps, wall_s: float,
                   warning: str | None = None, failed: dict | None = None) -> Path:
    """table.md; ``warning``: a caveat about reference (b) printed above the table; ``failed``: run
    label -> the error of each run that failed (listed below the table)."""
    budget, learned = options.budget, learned_budgets(options)
    lines = [f"# predkin compare: {options.model}, {budget_name(options)} budget", "",
             *([f"**Warning: {warning}.**", ""] if warning else []),
             f"Hand vertical velocity at T = {options.task.duration:g} s (m/s), every result replayed open loop "
             f"through the same engine. "
             f"Fraction: median over seeds / reference (b) = {fmt(reference_mps, 4)} m/s. "
             f"Shooting: {shooting_budget_clause(budget)}, cold from the static pose; "
             + (f"learned: {', '.join(learned)} (rollouts = training episodes); " if learned else "")
             + f"{seeds_clause(options)}. "
             f"Reused: taken from the reference cache or an earlier run, with the wall time it took then. "
             f"Whole comparison: {wall_s:.0f} s.", "",
             *(["OpenSim: each method's best toss replayed open loop in OpenSim 4.6 (the OpenSim model of the "
                "same definition, compliant Thelen tendons, ellipsoid wraps).", ""] if options.opensim else []),
             f"Anytime: anytime.png and anytime.csv, when each run's best feasible toss first reached "
             f"{', '.join(f'{100 * t:g}' for t in TARGETS)} % of reference (b).", "",
             "| method | runs | objective median (min - max) [quartiles] | fraction of (b) | feasible | rollouts | wall s |"
             + (" OpenSim m/s | OpenSim feasible |" if options.opensim else ""),
             "|---|---:|---|---:|---:|---:|---:|" + ("---:|---:|" if options.opensim else "")]
    for r in rows:
        objective = (f"{fmt(r['objective_median_mps'])} ({fmt(r['objective_min_mps'])} - "
                     f"{fmt(r['objective_max_mps'])}) [{fmt(r['objective_q1_mps'])} - {fmt(r['objective_q3_mps'])}]"
                     if r["runs"] > 1 else fmt(r["objective_median_mps"]))
        share = r["fraction_of_spline_reference"]
        fraction = "-" if share is None else f"{100 * share:.1f}%"
        note = " (reused)" if r["reused"] else ""
        judged = (f" {fmt(r.get('opensim_objective_mps'))} | {r.get('opensim_feasible', '-')} |"
                  if options.opensim else "")
        lines.append(f"| {r['method']} | {r['runs']} | {objective} | {fraction} | {r['feasible_fraction']:.2f} | "
                     f"{r['rollouts_median']:.0f} | {r['wall_s_median']:.1f}{note} |" + judged)
    if failed:
        lines += ["", "Failed, not in the table (rerun with --resume to retry them):", "",
                  *(f"- {label}: {error}" for label, error in failed.items())]
    text = "\n".join(lines) + "\n"
    atomic_write(path, lambda tmp: tmp.write_text(text))
    return path


# ---- plots -------------------------------------------------------------------------------------
def _save(fig, path: Path, dpi: int) -> Path:
    fig.tight_layout()
    return save_figure(fig, path, dpi=dpi)


def method_colours(methods) -> dict:
    """One colour per method of ``methods``, the same in every plot."""
    return {m: f"C{i % 10}" for i, m in enumerate(METHODS) if m in methods}


def plot_convergence_all(path: Path, runs: list[MethodRun], model: str) -> Path:
    plt = pyplot()
    colours = method_colours({r.method for r in runs})
    fig, ax = plt.subplots(figsize=(8, 4.8))
    labelled = set()
    for run in runs:
        label = None if run.method in labelled else run.method
        labelled.add(run.method)
        if run.method in REFERENCES:
            ax.axhline(run.result.objective_mps, color=colours[run.method], ls="--", lw=1.2, label=label)
        elif run.history is not None and len(run.history):
            x = np.maximum(run.history[:, 0], 1)
            ax.step(x, run.history[:, 1], where="post", color=colours[run.method], lw=1.4,
                    ls=":" if run.method in LEARNED else "-", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("rollouts (learned controllers: training episodes)")
    ax.set_ylabel("best feasible hand velocity at T (m/s)")
    ax.set_title(f"Convergence on {model}")
    ax.legend(fontsize=8, ncol=2)
    return _save(fig, path, 110)


def plot_joints(path: Path, runs: list[MethodRun], task) -> Path:
    plt = pyplot()
    colours = method_colours({r.method for r in runs})
    fig, axes = plt.subplots(1, len(task.coordinates) + 1, figsize=(5 * (len(task.coordinates) + 1), 4))
    for run in runs:
        t, style = run.rollouts.times, {"color": colours[run.method], "lw": 1.3,
                                        "ls": "--" if run.method in REFERENCES else "-"}
        for j, name in enumerate(task.coordinates):
            axes[j].plot(t, np.degrees(run.rollouts.q[0, :, task.model.joint(name).qposadr[0]]), **style)
        axes[-1].plot(t, run.rollouts.hand_vel[0, :, 1], label=f"{run.method} ({fmt(run.result.objective_mps, 2)})",
                      **style)
    for j, name in enumerate(task.coordinates):
        axes[j].set_title(name)
        axes[j].set_ylabel("angle (deg)")
    axes[-1].set_title("hand vertical velocity")
    axes[-1].set_ylabel("m/s")
    axes[-1].legend(fontsize=7)
    for ax in axes:
        ax.set_xlabel("time (s)")
    return _save(fig, path, 100)


def plot_excitations(path: Path, runs: list[MethodRun], task) -> Path:
    plt = pyplot()
    colours = method_colours({r.method for r in runs})
    n = task.n_muscles
    cols = 4
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(16, 3.2 * ((n + cols - 1) // cols)),
                             sharex=True, sharey=True, squeeze=False)
    for run in runs:
        t = run.rollouts.times[:-1]
        for k in range(n):
            axes.flat[k].step(t, run.rollouts.excitation[0, :, k], where="post", color=colours[run.method], lw=1,
                              ls="--" if run.method in REFERENCES else "-", label=run.method if k == 0 else None)
    for k, name in enumerate(task.muscles):
        axes.flat[k].set_title(name)
    for ax in axes.flat[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.supxlabel("time (s)")
    fig.supylabel("excitation")
    return _save(fig, path, 90)


def render_comparison(path: Path, runs: list[MethodRun], task, size: int = 240, every: int = 5) -> Path:
    """One video: a tile per method's best toss, reference (b) first, labelled with its objective."""
    from envs.render import render_frames, write_video

    ordered = sorted(runs, key=lambda r: r.method != "reference-spline")
    tiles = []
    for run in ordered:
        m = run.rollouts.metrics.record(0)
        label = f"{run.method} {fmt(m['objective_mps'], 2)}" + ("" if m["feasible"] else " (inf.)")
        tiles.append(render_frames(task, run.rollouts, width=size, height=size, every=every, label=label))
    cols = min(len(tiles), 3)
    blank = np.zeros_like(tiles[0][0])
    frames = []
    for k in range(len(tiles[0])):
        cells = [t[k] for t in tiles] + [blank] * (-len(tiles) % cols)
        frames.append(np.vstack([np.hstack(cells[i: i + cols]) for i in range(0, len(cells), cols)]))
    return write_video(frames, path, fps=1.0 / (task.task.control_dt * every))
