"""The shooting benchmark: every method on the default Arm28 toss, cold from the static pose.

:func:`bench_shooting` runs each method through :func:`optim.methods.run_method` with the
same budget and records the best feasible objective, feasibility, rollouts, distinct vectors,
wall time and status; with ``reference_mps`` (the spline-constrained collocation reference) also
each method's fraction of it and whether it meets the issue's goal (IPOPT and CMA-ES within 2 % in
<= 60 s, PSO-95 within 5 %; the goal is checked on the plain labels, a polished run is reported
beside them). Figures, not timed tests; ``predkin bench --suite shooting`` runs it.
"""
from __future__ import annotations

import os
from typing import Callable

from optim.methods import METHODS, POLISH_FRACTION, POPULATION_METHODS

GOALS = {"ipopt": 0.02, "cmaes": 0.02, "pso-95": 0.05}
"""Allowed shortfall from the spline-constrained reference, per method label."""
GOAL_WALL_S = 60.0
DEFAULT_METHODS = ("ipopt", "slsqp", "trust-constr", "cmaes", "cmaes+ipopt", "pso-20", "pso-95")


def _parse_label(label: str, max_rollouts: int) -> tuple[str, dict]:
    """A method as it is ('cmaes+ipopt' too); 'pso-95' -> ('pso', {'popsize': 95});
    '<label>+ipopt' -> its method with a third of the budget for an IPOPT polish
    ({'polish_rollouts': ...}, ``optim.methods.POLISH_FRACTION``)."""
    if label in METHODS:
        return label, {}
    base, plus, polish = label.partition("+")
    method, _, size = base.partition("-") if base.startswith("pso") else (base, "", "")
    options = {"popsize": int(size)} if size else {}
    if plus:
        if polish != "ipopt":
            raise ValueError(f"unknown polish {polish!r} in {label!r}; only '+ipopt'")
        options["polish_rollouts"] = int(max_rollouts * POLISH_FRACTION)
    return method, options


def bench_shooting(methods=DEFAULT_METHODS, max_rollouts: int = 3000, seeds=(0,), reference_mps: float | None = None,
                   out=None, options: dict | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Run each method label on the default Arm28 toss: a method of ``predkin optimize``,
    ``pso-N`` for N particles, ``<label>+ipopt`` for a polish with a third of the budget.

    ``options``: extra run_method options for every method; ``out``: keep each run's folder there;
    ``log`` hears one line per finished run.
    """
    from envs.task import TossTask
    from optim.methods import run_method

    task = TossTask().compile()
    runs = []
    for label in methods:
        method, label_options = _parse_label(label, max_rollouts)
        stochastic = method in POPULATION_METHODS
        for seed in (seeds if stochastic else seeds[:1]):
            run_options = {"max_rollouts": max_rollouts, **label_options, **(options or {})}
            if stochastic:
                run_options["seed"] = seed
            folder = None if out is None else os.path.join(out, f"{label}-seed{seed}" if stochastic else label)
            result, _, _ = run_method(method, task, run_options, folder)
            record = {"method": result.method, "seed": result.seed, "objective_mps": result.objective_mps,
                      "feasible": result.feasible, "n_rollouts": result.n_rollouts, "n_unique": result.n_unique,
                      "wall_s": result.wall_s, "status": result.status}
            if reference_mps is not None and result.feasible:
                record["fraction_of_reference"] = result.objective_mps / reference_mps
            if reference_mps is not None and result.method in GOALS:
                record["meets_goal"] = bool(result.feasible and result.wall_s <= GOAL_WALL_S
                                            and result.objective_mps >= (1 - GOALS[result.method]) * reference_mps)
            runs.append(record)
            if log is not None:
                log(f"{result.method:>12} seed {result.seed}: {result.objective_mps} m/s, feasible {result.feasible}, "
                    f"{result.n_rollouts} rollouts, {result.wall_s:.1f} s, {result.status}")
    return {"suite": "shooting", "model": "arm28", "max_rollouts": max_rollouts, "reference_mps": reference_mps,
            "goals": {"within": GOALS, "wall_s": GOAL_WALL_S}, "cores": os.cpu_count(), "runs": runs}
