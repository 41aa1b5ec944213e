"""The baselines benchmark (``predkin bench --suite baselines``): how close the black-box methods
come to reference (b), and how soon.

:func:`bench_baselines` runs a comparison (``agents.compare``) of reference (b) and the shooting
methods at the full budget (its :data:`agents.compare.BUDGETS` ``full``: 10,000 rollouts a run,
5,000 for ``cmaes+ipopt``) over the seeds, on the prediction task (the worst case over the
model-error set, as ``predkin compare``), and reads each run's history (best feasible objective
against rollouts): per method and seed the fraction of (b) reached by each of :data:`CHECKPOINTS`
rollouts, with the median, minimum and maximum over seeds, and the goals (:data:`GOALS`): the best
pure black-box method (:data:`BLACK_BOX`) at or above 95 % of (b), median over seeds, within
10,000 rollouts; ``cmaes+ipopt`` at or above 99 % within 5,000. A run with no feasible toss by a
count has reached 0 % there. The comparison's folder holds every run, ``table.md`` and the anytime
plot (``anytime.png``: the fraction of runs reaching 50 to 99 % of (b) against rollouts); with
``resume`` its finished runs are kept and the others continued.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

BLACK_BOX = ("cmaes", "cmaes-ipop", "cmaes-bipop", "pso-20", "pso-95", "ngopt")
"""The pure black-box methods: no derivative of the toss is taken."""
DEFAULT_METHODS = BLACK_BOX + ("cmaes+ipopt",)
GOALS = {"black-box": {"fraction": 0.95, "rollouts": 10_000}, "cmaes+ipopt": {"fraction": 0.99, "rollouts": 5_000}}
"""Fraction of reference (b), median over seeds, to reach within the rollouts."""
CHECKPOINTS = (500, 1_000, 2_000, 5_000, 10_000)
"""Rollout counts at which each run's best feasible fraction of (b) is read."""


def fraction_at(history: np.ndarray, rollouts: float, reference_mps: float) -> float:
    """The fraction of ``reference_mps`` that the best feasible toss of ``history`` (rows as
    ``optim.result.write_history`` writes them) had reached by ``rollouts``; 0 with none feasible yet."""
    rows = np.asarray(history, dtype=float).reshape(-1, 3)
    seen = rows[rows[:, 0] <= rollouts, 1]
    seen = seen[np.isfinite(seen)]
    return float(seen.max() / reference_mps) if seen.size else 0.0


def method_fractions(histories: dict, reference_mps: float, checkpoints=CHECKPOINTS) -> dict:
    """seed -> history of one method's runs -> {"per_seed": {count: [fractions in seed order]},
    "median"/"min"/"max": {count: fraction}, "seeds": [...]} at each of ``checkpoints``."""
    seeds = sorted(histories)
    per_count = {c: [fraction_at(histories[s], c, reference_mps) for s in seeds] for c in checkpoints}
    return {"seeds": seeds, "per_seed": per_count,
            **{name: {c: float(fn(v)) for c, v in per_count.items()}
               for name, fn in (("median", np.median), ("min", np.min), ("max", np.max))}}


def goals(fractions: dict) -> dict:
    """The :data:`GOALS` judged on ``fractions`` (method -> :func:`method_fractions`, with the goals'
    rollout counts among its checkpoints): for each goal the method judged, its median fraction at
    the goal's rollouts, the target, whether it is met and the shortfall. The black-box goal takes
    the black-box method with the highest median; a goal whose methods did not run is left out."""
    judged = {}
    for goal, target in GOALS.items():
        candidates = [m for m in (BLACK_BOX if goal == "black-box" else (goal,)) if m in fractions]
        if not candidates:
            continue
        count = target["rollouts"]
        best = max(candidates, key=lambda m: fractions[m]["median"][count])
        median = fractions[best]["median"][count]
        judged[goal] = {"method": best, "rollouts": count, "median_fraction": median,
                        "target_fraction": target["fraction"], "met": median >= target["fraction"],
                        "shortfall": max(0.0, target["fraction"] - median)}
    return judged


def bench_baselines(out, methods=DEFAULT_METHODS, seeds=range(5), resume: bool = False, overwrite: bool = False,
                    log: Callable[[str], None] | None = None, task=None, budget=None) -> dict:
    """Run the comparison of reference (b) and ``methods`` over ``seeds`` in ``out`` and judge the goals.

    ``task``: the toss (None: the prediction task, Arm28 on the model-error set); ``budget``: an
    ``agents.compare.Budget`` other than the full one (tests). Raises ValueError for a method that
    is not a shooting method, or when the comparison leaves reference (b) unusable as a yardstick
    (its warning says why).
    """
    from agents.compare import SHOOTING, CompareOptions, compare
    from envs.task import PREDICTION_MODEL_ERROR, TossTask
    from optim.result import read_history

    unknown = [m for m in methods if m not in SHOOTING]
    if unknown or not methods:
        raise ValueError(f"unknown or no shooting methods {unknown}; choose from {', '.join(SHOOTING)}")
    task = TossTask(model_error=PREDICTION_MODEL_ERROR) if task is None else task
    options = CompareOptions(out=str(out), model=task.model, seeds=tuple(seeds),
                             methods=("reference-spline", *methods), task=task, resume=resume,
                             overwrite=overwrite, render=False, budget_override=budget, log=log)
    summary = compare(options)
    reference_mps = summary["reference_spline_mps"]
    if reference_mps is None:
        raise ValueError(f"reference (b) is no yardstick here: {summary['warning']}")
    histories: dict = {}
    for run in summary["runs"]:
        if run["method"] in methods:
            histories.setdefault(run["method"], {})[run["seed"]] = read_history(Path(run["path"]) / "history.csv")
    budget = options.budget
    checkpoints = sorted({*(c for c in CHECKPOINTS if c <= budget.max_rollouts),
                          *(budget.rollouts_of(m) for m in methods),
                          *(g["rollouts"] for g in GOALS.values())})
    fractions = {m: method_fractions(histories[m], reference_mps, checkpoints) for m in methods}
    return {"suite": "baselines", "task": task.to_dict(), "reference_spline_mps": reference_mps,
            "budget": {"max_rollouts": budget.max_rollouts, "method_rollouts": dict(budget.method_rollouts),
                       "seeds": list(options.seeds)},
            "checkpoints": checkpoints, "fractions": fractions, "goals": goals(fractions),
            "comparison": {"table_md": summary["files"]["table_md"], "anytime": summary["files"].get("anytime"),
                           "wall_s": summary["wall_s"]}}
