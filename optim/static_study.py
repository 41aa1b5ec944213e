"""The static-optimization study of the report's Appendix B (``predkin report static-opt``).

Every criterion of :data:`optim.static.CRITERIA` at every exponent p (minmax once, it has no p)
from IPOPT's default start (zero activation), with IPOPT's status for each case; the global check
(``trials`` random initial activations for every converged case, and the spread of the solutions
found); the muscle discretization of Table 1 (one muscle split in two, Fmax / 2 or Holmberg's
factor, polynomial p = 2 and minmax) against the report's printed forces.

Outputs in the study's folder, each table as CSV and Markdown: ``forces``, ``activations`` (with IPOPT's
status per criterion and p), ``status`` (grid criterion x p), ``global_check``, ``table1``; PNG
plots (:data:`FIGURES` names the report's figure each one mirrors) and ``index.md``.
"""
from __future__ import annotations

import csv
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from envs.plotting import pyplot, save_figure
from envs.static_pose import StaticModel
from optim.static import CRITERIA, LEG, StaticResult, holmberg_factor, solve_static

P_VALUES = (2.0, 3.0, *np.geomspace(5.0, 50.0, 5).tolist())
"""The report's exponents: 2, 3 and 5 log-spaced values from 5 to 50."""


@dataclass(frozen=True)
class StudyModel:
    """A model the study can run: how to build it and which muscle Table 1 splits (None: no Table 1)."""

    build: Callable[[], StaticModel]
    split_muscle: str | None


def _arm_at_start_pose(model: str) -> StaticModel:
    """The arm's muscles against gravity at the toss's start pose (moment arms and force capacity
    from the MuJoCo model, ``CompiledTask.static_pose_problem``)."""
    from envs.task import TossTask

    return TossTask(model=model).compile().static_pose_problem()


STUDY_MODELS: dict[str, StudyModel] = {
    "leg": StudyModel(build=lambda: LEG, split_muscle="Vast"),
    "arm28": StudyModel(build=lambda: _arm_at_start_pose("arm28"), split_muscle=None),
    "arm26": StudyModel(build=lambda: _arm_at_start_pose("arm26"), split_muscle=None),
}
"""``--model`` choices."""

TABLE1_P = 2.0
REPORT_TABLE1 = {
    # column label: (criterion, Fmax factor of each half or None for the unsplit baseline,
    #                the report's printed forces in N by muscle; "Vast 1" is the unsplit Vast)
    "poly baseline": ("poly", None, {"Ilio": 0, "Glut": 184, "Hams": 539, "Rect": 7, "Vast 1": 1740,
                                     "Gast": 256, "Sol": 688, "Tib": 0}),
    "poly 2 Vast x0.5": ("poly", 0.5, {"Ilio": 0, "Glut": 236, "Hams": 519, "Rect": 59, "Vast 1": 820,
                                       "Vast 2": 820, "Gast": 210, "Sol": 733, "Tib": 0}),
    "poly 2 Vast Holmberg": ("poly", holmberg_factor(TABLE1_P),
                             {"Ilio": 0, "Glut": 184, "Hams": 539, "Rect": 7, "Vast 1": 870, "Vast 2": 870,
                              "Gast": 256, "Sol": 688, "Tib": 0}),
    "minmax baseline": ("minmax", None, {"Ilio": 0, "Glut": 331, "Hams": 546, "Rect": 289, "Vast 1": 1437,
                                         "Gast": 314, "Sol": 629, "Tib": 0}),
    "minmax 2 Vast x0.5": ("minmax", 0.5, {"Ilio": 0, "Glut": 331, "Hams": 546, "Rect": 289, "Vast 1": 719,
                                           "Vast 2": 719, "Gast": 314, "Sol": 629, "Tib": 0}),
}
"""Table 1 of the report (p = 2). Its printed split Fmax are 4,266 and 6,031 N; 6,031 is
0.707 x 8531 (the factor rounded), 2^(-1/2) x 8531 = 6,032.3."""
TABLE1_TOLERANCE_N = 1.0

FIGURES = {
    "poly_force.png": "Figure 21", "poly_moments.png": "Figure 22", "poly-scaled_force.png": "Figure 23",
    "poly-scaled_activation.png": "Figure 24", "maxnorm_force.png": "Figure 25",
    "minmax_force.png": "Figure 26", "minmax_activation.png": "Figure 27",
    "activation_activation.png": "Figure 28", "activation-scaled_activation.png": "Figure 29",
}
"""Plot file -> the report's figure it mirrors (the study writes force, activation and moment plots
for every criterion run)."""


@dataclass
class GlobalCheck:
    """Solutions from random initial activations ~ U(0, 1) for one converged case."""

    statuses: Counter
    forces: np.ndarray
    """(n_converged, nmus) forces of the converged trials, N."""
    reference: np.ndarray
    """Forces of the case from the default start, N."""

    @property
    def spread_n(self) -> float:
        """Largest range (max - min) of one muscle's force over the converged trials, N."""
        return float(np.ptp(self.forces, axis=0).max()) if len(self.forces) else float("nan")

    @property
    def max_deviation_n(self) -> float:
        """Largest |F_trial - F_default_start| over converged trials and muscles, N."""
        return float(np.abs(self.forces - self.reference).max()) if len(self.forces) else float("nan")


@dataclass
class Case:
    result: StaticResult
    optimum_gap_n: float = float("nan")
    """max |F - F_opt| (N), F_opt the converged solution of lowest p-norm of activation at this p."""
    minmax_gap: float = float("nan")
    """max |a - a_minmax| over muscles."""
    check: GlobalCheck | None = None

    @property
    def label(self) -> str:
        return self.result.criterion if self.result.p is None else f"{self.result.criterion} p={self.result.p:.4g}"


@dataclass
class Study:
    cases: list[Case]
    optimum: dict[float, StaticResult]
    """p -> the converged solution of lowest p-norm of activation at that p (poly, maxnorm and
    activation share one minimizer per p)."""
    minmax: StaticResult | None


def p_norm(activations: np.ndarray, p: float) -> float:
    """(sum a_i^p)^(1/p), computed without underflow."""
    top = np.max(np.abs(activations))
    return float(top * np.sum((np.abs(activations) / top) ** p) ** (1.0 / p))


def solve_case(model: StaticModel, criterion: str, p: float | None, x0=None) -> StaticResult:
    """:func:`solve_static` with ``p = None`` for minmax, which has no exponent."""
    return solve_static(model, criterion, x0=x0) if p is None else solve_static(model, criterion, p, x0=x0)


def run_cases(model: StaticModel, criteria: list[str], p_values: list[float]) -> Study:
    """One solve per criterion and p from the default start; minmax once."""
    cases = [Case(solve_case(model, criterion, p))
             for criterion in criteria for p in ([None] if criterion == "minmax" else p_values)]
    minmax = next((c.result for c in cases if c.result.criterion == "minmax"), None)
    optimum = {}
    for p in p_values:
        at_p = [c for c in cases if c.result.p == p]
        converged = [c.result for c in at_p if c.result.ipopt.success]
        if converged:
            optimum[p] = min(converged, key=lambda r: p_norm(r.activations, p))
        for case in at_p:
            if converged:
                case.optimum_gap_n = float(np.abs(case.result.forces - optimum[p].forces).max())
            if minmax is not None and minmax.ipopt.success:
                case.minmax_gap = float(np.abs(case.result.activations - minmax.activations).max())
    return Study(cases, optimum, minmax)


def global_check(model: StaticModel, cases: list[Case], trials: int, rng: np.random.Generator) -> None:
    """Attach a :class:`GlobalCheck` of ``trials`` random starts to every converged case."""
    from tqdm import tqdm

    converged = [case for case in cases if case.result.ipopt.success]
    with tqdm(total=len(converged) * trials, desc="global check", unit="solve") as bar:
        for case in converged:
            results = []
            for _ in range(trials):
                results.append(solve_case(model, case.result.criterion, case.result.p,
                                          x0=rng.uniform(0.0, 1.0, model.n_muscles)))
                bar.update()
            forces = np.array([r.forces for r in results if r.ipopt.success]).reshape(-1, model.n_muscles)
            case.check = GlobalCheck(Counter(r.ipopt.status_name for r in results), forces, case.result.forces)


@dataclass
class Table1Column:
    label: str
    factor: float
    """Fmax factor of each half of the split muscle; 1 for the unsplit baseline."""
    split_fmax: float
    """Fmax of (each half of) the split muscle, N."""
    forces: dict[str, float]
    """Force by muscle, N; the unsplit muscle is named "<muscle> 1" as in the report's table."""
    result: StaticResult
    report: dict[str, float]

    @property
    def deviation_n(self) -> float:
        """max |ours - report| over the muscles the report prints, N."""
        return max(abs(self.forces[name] - value) for name, value in self.report.items())


def table1(model: StaticModel, muscle: str) -> list[Table1Column]:
    """Table 1: the baseline and ``muscle`` split in two, polynomial (p = 2) and minmax."""
    columns = []
    fmax = float(model.max_forces[model.muscle_names.index(muscle)])
    for label, (criterion, factor, report) in REPORT_TABLE1.items():
        variant = model if factor is None else model.split_muscle(muscle, factor)
        result = solve_static(variant, criterion, TABLE1_P)
        names = [f"{muscle} 1" if name == muscle else name for name in variant.muscle_names]
        columns.append(Table1Column(label, 1.0 if factor is None else factor, fmax * (factor or 1.0),
                                    dict(zip(names, result.forces.tolist())), result, report))
    return columns


def _write_table(out: Path, stem: str, header: list[str], rows: list[list], title: str) -> None:
    """``stem.csv`` (full precision) and ``stem.md`` (cells as formatted by ``_cell``)."""
    with open(out / f"{stem}.csv", "w", newline="") as handle:
        csv.writer(handle).writerows([header, *rows])
    lines = [f"# {title}", "", _markdown_row(header), "|" + "---|" * len(header)]
    lines += [_markdown_row([_cell(value) for value in row]) for row in rows]
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(str(cell).replace("|", "\\|") for cell in cells) + " |"


def _cell(value) -> str:
    if isinstance(value, float):
        return "" if np.isnan(value) else f"{value:.4g}" if abs(value) < 10 else f"{value:.1f}"
    return str(value)


def write_cases(out: Path, model: StaticModel, cases: list[Case]) -> None:
    """``forces``, ``activations`` and ``status`` tables, one row per case."""
    names = list(model.muscle_names)
    head = ["criterion", "p", "status"]

    def first(c: Case) -> list:
        return [c.result.criterion, "" if c.result.p is None else c.result.p, c.result.ipopt.status_name]

    header = [*head, "success", "iterations", "wall_s", "max |DF-M| N m", "max |F-F_opt| N",
              *(f"{n} N" for n in names)]
    rows = [[*first(c), c.result.ipopt.success, c.result.ipopt.n_iter, c.result.ipopt.wall_s,
             c.result.moment_error, c.optimum_gap_n, *c.result.forces.tolist()] for c in cases]
    _write_table(out, "forces", header, rows, f"Static optimization of {model.name}: muscle forces (N) and "
                 "IPOPT status; F_opt is the converged solution of lowest p-norm of activation at that p")
    rows = [[*first(c), c.minmax_gap, *c.result.activations.tolist()] for c in cases]
    _write_table(out, "activations", [*head, "max |a-a_minmax|", *names], rows,
                 f"Static optimization of {model.name}: activations F/Fmax and IPOPT status")
    p_values = sorted({c.result.p for c in cases if c.result.p is not None})
    status = {(c.result.criterion, c.result.p): c.result.ipopt.status_name for c in cases}
    rows = [[criterion, *(status.get((criterion, p), status.get((criterion, None), "")) for p in p_values)]
            for criterion in dict.fromkeys(c.result.criterion for c in cases)]
    _write_table(out, "status", ["criterion", *(f"p={p:.4g}" for p in p_values)], rows,
                 f"IPOPT status of {model.name} from the default start (minmax, which has no p, solved once)")


def write_global_check(out: Path, cases: list[Case], trials: int) -> None:
    header = ["case", "trials", "converged", "statuses", "spread N", "max |F-F_default| N"]
    rows = [[c.label, trials, len(c.check.forces), "; ".join(f"{k}: {v}" for k, v in sorted(c.check.statuses.items())),
             c.check.spread_n, c.check.max_deviation_n] for c in cases if c.check is not None]
    _write_table(out, "global_check", header, rows,
                 f"Global check: {trials} random initial activations per converged case")


def write_table1(out: Path, columns: list[Table1Column], muscle: str) -> None:
    header = ["row"] + [f"{col.label} {kind}" for col in columns for kind in ("ours", "report")]

    def row(name: str, ours, report) -> list:
        return [name, *(value for col in columns for value in (ours(col), report(col)))]

    names = list(dict.fromkeys(name for col in columns for name in col.forces))
    rows = [row("status", lambda col: col.result.ipopt.status_name, lambda col: ""),
            row("Cscale", lambda col: col.factor, lambda col: ""),
            row(f"{muscle} Fmax N", lambda col: col.split_fmax, lambda col: "")]
    rows += [row(name, lambda col: col.forces.get(name, ""), lambda col: col.report.get(name, "")) for name in names]
    rows.append(row("max |ours-report| N", lambda col: col.deviation_n, lambda col: ""))
    _write_table(out, "table1", header, rows,
                 f"Table 1, muscle discretization: forces in N (p = {TABLE1_P:g}); tolerance +-{TABLE1_TOLERANCE_N:g} N")


def plot_cases(out: Path, model: StaticModel, study: Study) -> list[str]:
    """Force, activation and moment against p for each criterion with p (failures as crosses, the
    minmax levels dashed), and the lowest-norm polynomial solution per p against minmax.
    Returns the file names written."""
    from matplotlib.ticker import NullFormatter

    plt = pyplot()

    written = []

    def figure(name: str, title: str, ylabel: str, labels: list[str], p_values: np.ndarray, values: np.ndarray,
               success: np.ndarray, levels: np.ndarray | None, level_name: str) -> None:
        """One line per column of ``values`` (len(p_values) x len(labels)); ``levels`` dashed."""
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for i, label in enumerate(labels):
            color = f"C{i % 10}"
            ax.plot(p_values, values[:, i], "-", color=color, label=label)
            ax.plot(p_values[success], values[success, i], "o", color=color)
            ax.plot(p_values[~success], values[~success, i], "x", color=color, markersize=9)
            if levels is not None:
                ax.axhline(levels[i], color=color, linestyle="--", linewidth=0.8)
        ax.set(xscale="log", xlabel="exponent p", ylabel=ylabel, title=title)
        ax.set_xticks(p_values, [f"{p:.3g}" for p in p_values])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.legend(fontsize=7, ncol=2)
        note = "o: IPOPT success, x: failure" + (f", dashed: {level_name}" if levels is not None else "")
        ax.text(0.01, 0.01, note, transform=ax.transAxes, fontsize=7)
        fig.tight_layout()
        save_figure(fig, out / name, dpi=120)
        written.append(name)

    minmax = study.minmax if study.minmax is not None and study.minmax.ipopt.success else None
    muscles = list(model.muscle_names)
    for criterion in dict.fromkeys(c.result.criterion for c in study.cases if c.result.p is not None):
        results = [c.result for c in study.cases if c.result.criterion == criterion]
        p_values = np.array([r.p for r in results])
        success = np.array([r.ipopt.success for r in results])
        title = f"{model.name}: {criterion}, {CRITERIA[criterion]}"
        for quantity, ylabel in (("forces", "muscle force, N"), ("activations", "activation F/Fmax")):
            figure(f"{criterion}_{quantity.removesuffix('s')}.png", title, ylabel, muscles, p_values,
                   np.array([getattr(r, quantity) for r in results]), success,
                   None if minmax is None else getattr(minmax, quantity), "minmax")
        figure(f"{criterion}_moments.png", title, "joint moment D F, N m", list(model.dof_names), p_values,
               np.array([r.moments for r in results]), success, model.targets, "target")
    if minmax is not None and study.optimum:
        p_values = np.array(sorted(study.optimum))
        for quantity, ylabel in (("forces", "muscle force, N"), ("activations", "activation F/Fmax")):
            figure(f"minmax_{quantity.removesuffix('s')}.png",
                   f"{model.name}: polynomial optimum (lowest p-norm of converged cases) vs minmax", ylabel,
                   muscles, p_values, np.array([getattr(study.optimum[p], quantity) for p in p_values]),
                   np.ones(p_values.size, bool), getattr(minmax, quantity), "minmax")
    return written


def static_study(out, model_name: str = "leg", criteria=tuple(CRITERIA), p_values=P_VALUES, trials: int = 100,
                 seed: int = 0) -> tuple[StaticModel, Study, list[Table1Column]]:
    """The study of :data:`MODELS`'s ``model_name`` written into the folder ``out``: every criterion
    at every exponent, the global check of ``trials`` random starts per converged case (seeded by
    ``seed``; 0 skips it), Table 1 where the model splits a muscle, the plots and ``index.md``
    -> (the model, the solved cases, Table 1's columns)."""
    out = Path(out)
    entry = STUDY_MODELS[model_name]
    model = entry.build()
    study = run_cases(model, list(criteria), list(p_values))
    write_cases(out, model, study.cases)
    if trials:
        global_check(model, study.cases, trials, np.random.default_rng(seed))
        write_global_check(out, study.cases, trials)
    columns = table1(model, entry.split_muscle) if entry.split_muscle else []
    if columns:
        write_table1(out, columns, entry.split_muscle)
    plots = plot_cases(out, model, study)
    index = [f"# static-opt {model.name}", "", f"criteria: {', '.join(criteria)}; "
             f"p: {', '.join(f'{p:.4g}' for p in p_values)}; trials: {trials}; seed: {seed}", ""]
    index += [f"- {name}" + (f" (report {FIGURES[name]})" if name in FIGURES else "") for name in plots]
    (out / "index.md").write_text("\n".join(index) + "\n")
    return model, study, columns
