"""The report's question, how the predicted toss changes with gravity and the hand's load
(the library of ``predkin sweep``).

Conditions (:class:`Condition`): a downward gravity magnitude (m/s^2; Earth 9.81, Mars 3.71,
Moon 1.62, weightless 0) and a hand load. :func:`conditions` changes one factor at a time by
default (every gravity with no load, then every other load at the first gravity) or, with
``product``, makes every gravity with every load. :func:`parse_gravities` and :func:`parse_loads`
read comma-separated lists (loads as ``KIND`` or ``KIND:MAGNITUDE``); bad input raises
ValueError naming the list.

Loads (``envs.mjcf.HandLoad``; the report names the device profiles free weight, constant,
inertial and resistive but gives no magnitudes, so the defaults are one 1-kg dumbbell seen four
ways, the ball a baseball): see :data:`DEFAULT_LOADS`. ``KIND:MAGNITUDE`` sets the kind's main
field (:data:`MAGNITUDE_FIELDS`: kg, N, N s/m or N/m).

:func:`sweep` solves each condition (:func:`solve_condition`) with :class:`SweepSettings` into
``out/<condition>/``:

- ``reference/``: the spline-constrained toss reference (b) (``optim.reference``: multiple shooting
  on the simulator with IPOPT, from and to the cache ``SweepSettings.cache_dir``), written as a run
  folder (result.json, trajectory CSV/.mot/.sto, plots);
- ``cmaes/``: CMA-ES from the static pose over the same 32 spline knots (``optim.methods``),
  its own run folder (checkpoint, history, convergence plot), of ``SweepSettings.seed``; with
  ``SweepSettings.cmaes_seeds`` > 1 also ``cmaes_seed<k>/``, one run per further seed (the row's
  CMA-ES objective is then the median over the seeds, beside their minimum and maximum);
- ``condition.json``: the condition's row, written last: the condition is finished.

Each condition is one unit of ``envs.fanout`` (:func:`solve_unit`): the executor runs them one
after another in this process (the default) or as Ray tasks, and the tables and plots are
assembled from the condition folders, so they do not depend on where the units ran. With
``resume`` a condition whose ``condition.json`` holds no error is kept; the others are solved
again (a reference already solved comes from the cache). A unit that fails outright (its worker
killed, say) is a row with its ``error`` and no ``condition.json``.

``SweepSettings.model_error`` > 0 solves every condition on its model-error set (worst case over
the nominal model, OpenSim's abrupt activation switch and every muscle weaker and stronger), so
each predicted toss holds in OpenSim too (the command's default is
``envs.task.PREDICTION_MODEL_ERROR``).

Budgets: the reference with ``optim.reference``'s defaults (5 guesses screened, the best polished,
confirming rounds) and CMA-ES :data:`FULL_CMAES_ROLLOUTS`; the quick budget
(:func:`quick_reference_settings`, :data:`QUICK_CMAES_ROLLOUTS`): 2 guesses (the static one and
one CMA-ES search) of up to 500 iterations and CMA-ES 1,500 rollouts (the budgets' evidence:
``docs/decisions.md``, sweep budgets).

``out`` gets ``table.md`` and ``table.csv`` (one row per condition: objectives, feasibility and how
the movement changes: peak and final joint angles, hand rise and drop, the times the hand starts
to rise and peaks in vertical velocity, mean excitation; table.md also the wall times),
``summary.json`` (the settings, the loads, every row with its wall times and whether the reference
came from the cache, and where each condition ran) and plots with one line per condition, the reference solid and
CMA-ES dashed: ``sweep_joints.png``, ``sweep_hand_velocity.png``, ``sweep_excitations.png`` (the
reference only) and ``sweep_objectives.png``. A condition whose solve fails or is infeasible is
still a row (``feasible`` false, ``error``); a reference below CMA-ES gets a ``warning`` (:func:`judge`);
bad settings raise ValueError.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from envs.mjcf import LOAD_KINDS, HandLoad
from envs.models import MODELS
from envs.plotting import pyplot, save_figure
from envs.records import atomic_write, user_cache
from envs.tables import spread, write_csv

EARTH = 9.80665
DEFAULT_GRAVITIES = "9.81,3.71,1.62,0"
PLACES = ((EARTH, "Earth"), (3.71, "Mars"), (1.62, "Moon"), (0.0, "weightless"))
"""Gravity magnitudes (m/s^2) that get a name in labels (within 0.01)."""

DEFAULT_LOADS = {
    "none": HandLoad(),
    "mass": HandLoad("mass", mass=1.0),
    "ball": HandLoad("ball", mass=0.145, radius=0.0366),  # a baseball
    "free_weight": HandLoad("free_weight", mass=1.0),  # a 1-kg dumbbell: its weight and its inertia
    "constant_force": HandLoad("constant_force", force=EARTH),  # the dumbbell's Earth weight, whatever g
    "inertial": HandLoad("inertial", mass=1.0),  # the dumbbell's inertia without its weight
    "damper": HandLoad("damper", damping=2.0),  # resistive: the dumbbell's weight at 4.9 m/s
    "spring": HandLoad("spring", stiffness=20.0),  # elastic: the dumbbell's weight 0.49 m from the start
}
MAGNITUDE_FIELDS = {"mass": ("mass", "kg"), "ball": ("mass", "kg"), "free_weight": ("mass", "kg"),
                    "inertial": ("mass", "kg"), "constant_force": ("force", "N"),
                    "damper": ("damping", "N s/m"), "spring": ("stiffness", "N/m")}

QUICK_CMAES_ROLLOUTS = 1500
FULL_CMAES_ROLLOUTS = 3000
ONSET_FRACTION = 0.1
"""The hand 'starts to rise' when its vertical velocity first exceeds this fraction of its peak."""


def quick_reference_settings():
    """The quick budget's reference (b): 2 guesses (static, one CMA-ES search), no confirming rounds and no last
    round from a free reference, 500 IPOPT iterations (``optim.reference`` is imported lazily: the
    parser is built without it)."""
    from optim.reference.settings import ReferenceSettings

    return ReferenceSettings(spline=True, n_guesses=2, extra_guesses=0, max_iter=500, fit_free_round=False)


# ---- input ------------------------------------------------------------------------------------
def _items(text: str, what: str) -> list[str]:
    items = [item.strip() for item in str(text).split(",")]
    if not text or not text.strip() or any(not item for item in items):
        raise ValueError(f"--{what} needs a comma-separated list without empty entries, got {text!r}")
    if len(set(items)) < len(items):
        raise ValueError(f"--{what} lists an entry twice: {text!r}")
    return items


def _number(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{what} is not a number") from None


def parse_gravities(text: str) -> list[float]:
    """'9.81,3.71,1.62,0' -> magnitudes (m/s^2, downward); each finite and >= 0."""
    gravities = []
    for item in _items(text, "gravity"):
        g = _number(item, f"--gravity: {item!r}")
        if not math.isfinite(g) or g < 0:
            raise ValueError(f"--gravity: magnitudes must be finite and >= 0 (downward), got {item}")
        gravities.append(g)
    if len(set(gravities)) < len(gravities):
        raise ValueError(f"--gravity lists a magnitude twice: {text!r}")
    return gravities


def parse_loads(text: str) -> list[HandLoad]:
    """'none,ball,free_weight:2' -> hand loads: each kind's default, or its main field set."""
    loads = []
    for item in _items(text, "load"):
        kind, sep, magnitude = item.partition(":")
        if kind not in DEFAULT_LOADS:
            raise ValueError(f"--load: unknown load kind {kind!r}; choose from {', '.join(LOAD_KINDS)}")
        load = DEFAULT_LOADS[kind]
        if sep:
            if kind == "none":
                raise ValueError("--load: 'none' takes no magnitude")
            value = _number(magnitude, f"--load: {item!r}: the magnitude {magnitude!r}")
            name, unit = MAGNITUDE_FIELDS[kind]
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"--load: {item!r}: the {name} must be finite and > 0 ({unit})")
            load = replace(load, **{name: value})
        loads.append(load)
    if len(set(loads)) < len(loads):
        raise ValueError(f"--load lists a load twice: {text!r}")
    return loads


@dataclass(frozen=True)
class Condition:
    """One environment of the sweep: a gravity magnitude (m/s^2, downward) and a hand load."""

    gravity: float
    load: HandLoad = field(default_factory=HandLoad)

    @property
    def magnitude(self) -> str:
        """The load's main field with its unit, e.g. '1 kg'; '' for no load."""
        if self.load.kind == "none":
            return ""
        name, unit = MAGNITUDE_FIELDS[self.load.kind]
        return f"{getattr(self.load, name):g} {unit}"

    @property
    def name(self) -> str:
        """Folder-safe and unique within a sweep, e.g. 'g9.81_free_weight_1'."""
        load = self.load.kind if self.load.kind == "none" else f"{self.load.kind}_{self.magnitude.split()[0]}"
        return f"g{self.gravity:g}_{load}"

    @property
    def label(self) -> str:
        place = next((name for g, name in PLACES if abs(self.gravity - g) < 0.01), None)
        gravity = f"{place} ({self.gravity:g})" if place else f"g = {self.gravity:g}"
        return gravity if self.load.kind == "none" else f"{gravity}, {self.load.kind} {self.magnitude}"

    def task(self, model: str = "arm28", duration: float = 2.0, **options):
        """The condition's TossTask; ``options``: other TossTask fields (muscle, model_error)."""
        from envs.task import TossTask

        return TossTask(model=model, duration=duration, gravity=(0.0, -self.gravity if self.gravity else 0.0, 0.0),
                        hand_load=self.load, **options)


def conditions(gravities: list[float], loads: list[HandLoad], product: bool = False) -> list[Condition]:
    """One factor at a time (every gravity bare-handed, every other load at the first gravity) or the product."""
    if not gravities or not loads:
        raise ValueError("a sweep needs at least one gravity and one load")
    if product:
        return [Condition(g, load) for g in gravities for load in loads]
    return ([Condition(g) for g in gravities]
            + [Condition(gravities[0], load) for load in loads if load.kind != "none"])


# ---- solving ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepSettings:
    """What every condition is solved with."""

    model: str = "arm28"
    duration: float = 2.0
    muscle: str | None = None
    """The task's muscle model (``envs.mjcf.MUSCLE_MODELS``); None: the task's default."""
    model_error: float = 0.0
    """The task's ``model_error``: > 0 solves every condition on its model-error set (worst case)."""
    reference: object = None
    """``optim.reference.settings.ReferenceSettings`` (spline=True); None: its defaults with the spline."""
    cmaes_rollouts: int = FULL_CMAES_ROLLOUTS
    seed: int = 0
    cmaes_seeds: int = 1
    """CMA-ES runs per condition, of seeds ``seed`` .. ``seed + cmaes_seeds - 1``."""
    cache_dir: Path | None = field(default_factory=lambda: user_cache("reference"))
    workers: int | None = None
    """Parallel reference guesses (None: one per core, up to the guesses)."""

    def cmaes_seed_list(self) -> list[int]:
        return [self.seed + k for k in range(self.cmaes_seeds)]

    def task_options(self) -> dict:
        """The TossTask fields these settings set beside the condition's own."""
        return {"model_error": self.model_error, **({} if self.muscle is None else {"muscle": self.muscle})}

    def resolved_reference(self):
        from optim.reference.settings import ReferenceSettings

        settings = ReferenceSettings(spline=True) if self.reference is None else self.reference
        if not isinstance(settings, ReferenceSettings) or not settings.spline:
            raise ValueError("the sweep's reference must be a ReferenceSettings with spline=True (reference (b))")
        settings.validate()
        return settings

    def validate(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"unknown model {self.model!r}; choose from {', '.join(sorted(MODELS))}")
        if isinstance(self.cmaes_rollouts, bool) or int(self.cmaes_rollouts) != self.cmaes_rollouts \
                or self.cmaes_rollouts < 1:
            raise ValueError(f"cmaes_rollouts must be a positive integer, got {self.cmaes_rollouts!r}")
        if isinstance(self.cmaes_seeds, bool) or not isinstance(self.cmaes_seeds, int) or self.cmaes_seeds < 1:
            raise ValueError(f"cmaes_seeds must be a positive integer, got {self.cmaes_seeds!r}")
        self.resolved_reference()
        from envs.task import TossTask

        # The task's own checks of the duration, the muscle and the model error.
        TossTask(model=self.model, duration=self.duration, **self.task_options()).compile()


@dataclass
class Solved:
    """One condition's row and the trajectories it plots (:class:`Curves` of its run folders; None
    where a solve failed)."""

    row: dict
    reference: object = None
    cmaes: object = None
    muscles: tuple = ()
    coordinates: tuple = ()


def _kinematics(rollouts) -> dict:
    """How the reference moves: peak and final angles, hand rise and drop, timing, effort."""
    t, q, hand = rollouts.times, np.degrees(rollouts.q[0]), rollouts.hand_pos[0]
    vy = rollouts.hand_vel[0, :, 1]
    rising = np.flatnonzero(vy > ONSET_FRACTION * vy.max()) if vy.max() > 0 else np.array([], int)
    return {"shoulder_peak_deg": float(q[:, 0].max()), "shoulder_T_deg": float(q[-1, 0]),
            "elbow_min_deg": float(q[:, 1].min()), "elbow_peak_deg": float(q[:, 1].max()),
            "elbow_T_deg": float(q[-1, 1]), "hand_rise_m": float(hand[-1, 1] - hand[0, 1]),
            "hand_drop_m": float(hand[0, 1] - hand[:, 1].min()),
            "onset_s": float(t[rising[0]]) if rising.size else None,
            "peak_velocity_s": float(t[int(np.argmax(vy))]), "mean_excitation": float(rollouts.excitation[0].mean())}


def _error(err: Exception) -> str:
    return f"{type(err).__name__}: {err}"


def condition_row(condition: Condition, task) -> dict:
    """The row's identity columns, before anything is solved (``task``: the condition's TossTask)."""
    return {"condition": condition.name, "label": condition.label, "muscle": task.muscle,
            "model_error": task.model_error, "gravity_mps2": condition.gravity, "load": condition.load.kind,
            "load_magnitude": condition.magnitude, "feasible": False}


def solve_condition(condition: Condition, settings: SweepSettings, folder: Path) -> dict:
    """Reference (b) and CMA-ES for one condition, into ``folder`` -> its row; a failure becomes the
    row's ``error``."""
    from optim.methods import run_method
    from optim.reference.cache import write_reference_run
    from optim.reference.multistart import reference

    folder.mkdir(parents=True, exist_ok=True)
    task = condition.task(settings.model, settings.duration, **settings.task_options())
    row, errors = condition_row(condition, task), []
    try:
        compiled = task.compile()  # e.g. a load too heavy for the muscles to hold the start pose
    except ValueError as err:
        row["error"] = _error(err)
        return row
    # Any failure of one solver is a finding about this condition, not the end of the sweep.
    try:
        ref = reference(task, settings.resolved_reference(), settings.cache_dir, workers=settings.workers,
                        compiled=compiled)
        write_reference_run(folder / "reference", ref)
        row.update(reference_mps=ref.result.objective_mps, reference_feasible=ref.result.feasible,
                   reference_confirmed=bool(ref.result.extra.get("confirmed")), reference_status=ref.result.status,
                   reference_wall_s=ref.result.wall_s, reference_from_cache=ref.from_cache, **_kinematics(ref.rollouts))
    except Exception as err:  # noqa: BLE001
        errors.append(f"reference: {_error(err)}")
    try:
        start, results = time.perf_counter(), []
        for seed in settings.cmaes_seed_list():
            budget = {"max_rollouts": settings.cmaes_rollouts, "seed": seed}
            results.append(run_method("cmaes", compiled, budget, folder / cmaes_folder(settings, seed))[0])
        row.update(cmaes_summary(results), cmaes_wall_s=time.perf_counter() - start)
    except Exception as err:  # noqa: BLE001
        errors.append(f"cmaes: {_error(err)}")
    if errors:
        row["error"] = "; ".join(errors)
    judge(row)
    return row


def cmaes_folder(settings: SweepSettings, seed: int) -> str:
    """The condition's folder of the CMA-ES run of ``seed``: ``cmaes`` for ``settings.seed``, else ``cmaes_seed<k>``."""
    return "cmaes" if seed == settings.seed else f"cmaes_seed{seed}"


def cmaes_summary(results: list) -> dict:
    """The row's CMA-ES columns from its runs' records: the median, minimum and maximum objective,
    whether every run is feasible, the best feasible objective, the median rollouts."""
    values = spread(r.objective_mps for r in results)
    feasible = [r.objective_mps for r in results if r.feasible and r.objective_mps is not None]
    return {"cmaes_runs": len(results), "cmaes_mps": values["median"],
            "cmaes_min_mps": values["min"], "cmaes_max_mps": values["max"],
            "cmaes_feasible": all(r.feasible for r in results), "cmaes_best_feasible_mps": max(feasible, default=None),
            "cmaes_rollouts": int(np.median([r.n_rollouts for r in results]))}


UNIT_RECORD = "condition.json"


def solve_unit(condition: Condition, settings: SweepSettings, folder: Path) -> dict:
    """One condition as a unit of work (``envs.fanout``): :func:`solve_condition` into ``folder``,
    then its row (with the condition's ``wall_s``) into ``folder/condition.json`` -> the row."""
    from envs.records import write_json

    (Path(folder) / UNIT_RECORD).unlink(missing_ok=True)
    begin = time.perf_counter()
    row = solve_condition(condition, settings, Path(folder))
    row["wall_s"] = time.perf_counter() - begin
    write_json(Path(folder) / UNIT_RECORD, row)
    return row


def finished_row(folder: Path) -> dict | None:
    """The row of a condition solved into ``folder`` without error, else None."""
    from envs.records import read_json

    path = Path(folder) / UNIT_RECORD
    if not path.exists():
        return None
    try:
        row = read_json(path)
    except ValueError:
        return None
    return None if row.get("error") else row


@dataclass
class Curves:
    """A run folder's best toss as the sweep's plots draw it (read from ``trajectory.csv``),
    arrays shaped as ``Rollouts``' (one rollout)."""

    times: np.ndarray
    q: np.ndarray
    hand_vel: np.ndarray
    excitation: np.ndarray


def read_curves(folder: Path) -> tuple[Curves, tuple, tuple] | None:
    """(curves, coordinates, muscles) of ``folder/trajectory.csv``; None if it has none."""
    path = Path(folder) / "trajectory.csv"
    if not path.exists():
        return None
    from envs.trajectory import read_trajectory_table

    header, table = read_trajectory_table(path)
    column = {name: k for k, name in enumerate(header)}
    coordinates = tuple(name.removesuffix("_speed") for name in header if name.endswith("_speed"))
    muscles = tuple(name.removesuffix("_excitation") for name in header if name.endswith("_excitation"))
    q = table[:, [column[c] for c in coordinates]]
    hand_vel = table[:, [column[f"hand_v{axis}"] for axis in "xyz"]]
    excitation = table[:-1, [column[f"{m}_excitation"] for m in muscles]]
    return Curves(table[:, 0], q[None], hand_vel[None], excitation[None]), coordinates, muscles


def load_solved(row: dict, folder: Path) -> Solved:
    """A condition's row and the curves of its run folders (``reference/``, ``cmaes/``)."""
    solved = Solved(row)
    for run in ("reference", "cmaes"):
        read = read_curves(Path(folder) / run) if row.get(f"{run}_mps") is not None else None
        if read is not None:
            setattr(solved, run, read[0])
            solved.coordinates, solved.muscles = read[1], read[2]
    return solved


def judge(row: dict) -> dict:
    """The row's verdict: ``feasible`` (the reference's), CMA-ES's fraction of it, or instead a ``warning``
    when CMA-ES beats the reference in their common spline space (``optim.reference.cache.reference_doubt``)."""
    from optim.reference.cache import reference_doubt

    row["feasible"] = bool(row.get("reference_feasible"))
    best = row.get("cmaes_best_feasible_mps")
    warning = reference_doubt(row["reference_mps"], True, {"CMA-ES": best}) if row["feasible"] and best is not None \
        else None
    if warning:
        row["warning"] = warning
    elif row["feasible"] and row.get("cmaes_feasible") and row["reference_mps"] > 0:
        row["cmaes_fraction"] = row["cmaes_mps"] / row["reference_mps"]
    return row


# ---- outputs ------------------------------------------------------------------------------------
COLUMNS = ("condition", "label", "muscle", "model_error", "gravity_mps2", "load", "load_magnitude", "feasible",
           "reference_mps", "reference_feasible", "reference_confirmed", "reference_status", "cmaes_runs", "cmaes_mps",
           "cmaes_min_mps", "cmaes_max_mps", "cmaes_feasible", "cmaes_fraction", "cmaes_rollouts", "shoulder_peak_deg", "shoulder_T_deg",
           "elbow_min_deg", "elbow_peak_deg", "elbow_T_deg", "hand_rise_m", "hand_drop_m", "onset_s",
           "peak_velocity_s", "mean_excitation", "warning", "error")
"""table.csv's columns: what was solved, so that the same sweep writes the same table.csv wherever and
however fast its conditions ran."""
RUN_COLUMNS = ("reference_wall_s", "reference_from_cache", "cmaes_wall_s", "wall_s")
"""How a row's solves ran, in summary.json's rows (and the times in table.md) but not in table.csv:
``reference_wall_s`` is the solve's own time (also when it came from the cache), ``wall_s`` the
condition's time in this sweep."""
MARKDOWN_COLUMNS = (("condition", "label", "{}"), ("reference (m/s)", "reference_mps", "{:.3f}"),
                    ("feasible", "reference_feasible", "{}"), ("confirmed", "reference_confirmed", "{}"),
                    ("CMA-ES (m/s)", "cmaes_mps", "{:.3f}"), ("CMA-ES min / max", ("cmaes_min_mps", "cmaes_max_mps"), "{:.3f}"),
                    ("CMA-ES feasible", "cmaes_feasible", "{}"), ("CMA-ES / ref", "cmaes_fraction", "{:.2f}"),
                    ("shoulder peak (deg)", "shoulder_peak_deg", "{:.1f}"),
                    ("elbow min / max / T (deg)", ("elbow_min_deg", "elbow_peak_deg", "elbow_T_deg"), "{:.1f}"),
                    ("hand rise / drop (m)", ("hand_rise_m", "hand_drop_m"), "{:.3f}"),
                    ("hand rises at (s)", "onset_s", "{:.2f}"), ("mean excitation", "mean_excitation", "{:.3f}"),
                    ("ref wall (s)", "reference_wall_s", "{:.0f}"), ("CMA-ES wall (s)", "cmaes_wall_s", "{:.0f}"),
                    ("condition wall (s)", "wall_s", "{:.0f}"))


def _cell(row: dict, key, fmt: str) -> str:
    if isinstance(key, tuple):
        return " / ".join(_cell(row, k, fmt) for k in key)
    value = row.get(key)
    if value is None:
        return "-"
    return fmt.format(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)


def write_tables(out: Path, rows: list[dict]) -> None:
    """table.csv and table.md, each written to a temporary name and renamed."""
    write_csv(out / "table.csv", rows, COLUMNS)
    lines = ["| " + " | ".join(h for h, _, _ in MARKDOWN_COLUMNS) + " |",
             "|" + "---|" * len(MARKDOWN_COLUMNS)]
    lines += ["| " + " | ".join(_cell(row, key, fmt) for _, key, fmt in MARKDOWN_COLUMNS) + " |" for row in rows]
    notes = [f"- {row['condition']}: {row[key]}" for row in rows for key in ("warning", "error") if row.get(key)]
    text = "\n".join(lines) + "\n" + ("\nNotes:\n\n" + "\n".join(notes) + "\n" if notes else "")
    atomic_write(out / "table.md", lambda tmp: tmp.write_text(text))


def plot_sweep(out: Path, solved: list[Solved]) -> list[str]:
    """The per-condition trajectories overlaid (reference solid, CMA-ES dashed); returns the file names."""
    plt = pyplot()

    def lines(ax, series):
        """series(curves) -> (t, y) drawn for every condition's reference and CMA-ES."""
        for k, s in enumerate(solved):
            runs = ((s.reference, "-", "", "reference"), (s.cmaes, "--", "CMA-ES", "cmaes"))
            for curves, style, method, run in runs:
                if curves is not None:
                    notes = [method] if method else []
                    if not s.row.get(f"{run}_feasible"):
                        notes.append("infeasible")
                    ax.plot(*series(curves), style, color=f"C{k}", lw=1.6 if style == "-" else 1.0,
                            label=s.row["label"] + (f" ({', '.join(notes)})" if notes else ""))

    coordinates = next((s.coordinates for s in solved if s.coordinates), ("r_shoulder_elev", "r_elbow_flex"))
    fig, axes = plt.subplots(1, len(coordinates), figsize=(6 * len(coordinates), 4.5), sharex=True)
    for j, (ax, name) in enumerate(zip(np.atleast_1d(axes), coordinates)):
        lines(ax, lambda r, j=j: (r.times, np.degrees(r.q[0, :, j])))
        ax.set(title=name, xlabel="time (s)", ylabel="joint angle (deg)")
        ax.grid(True, alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.suptitle("predicted joint angles per condition (reference (b) solid, CMA-ES dashed)")
    fig.tight_layout()
    save_figure(fig, out / "sweep_joints.png", dpi=110)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    lines(ax, lambda r: (r.times, r.hand_vel[0, :, 1]))
    ax.set(title="hand (forearm-hand mass centre) vertical velocity", xlabel="time (s)", ylabel="m/s")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "sweep_hand_velocity.png", dpi=110)

    muscles = next((s.muscles for s in solved if s.muscles), ())
    rows = max(1, (len(muscles) + 1) // 2)
    fig, axes = plt.subplots(rows, 2, figsize=(11, 1.9 * rows + 1), sharex=True, sharey=True, squeeze=False)
    for m, (ax, name) in enumerate(zip(axes.flat, muscles)):
        for k, s in enumerate(solved):
            if s.reference is not None:
                exc = s.reference.excitation[0, :, m]
                ax.step(s.reference.times, np.append(exc, exc[-1]), where="post", color=f"C{k}", lw=1.2,
                        label=s.row["label"])
        ax.set_title(name, fontsize=9)
        ax.set_ylim(-0.02, 1.02)
    axes.flat[0].legend(fontsize=6)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle("excitations of reference (b) per condition")
    fig.tight_layout()
    save_figure(fig, out / "sweep_excitations.png", dpi=110)

    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(solved)), 4.5))
    x = np.arange(len(solved))
    for offset, key, name in ((-0.2, "reference_mps", "reference (b)"), (0.2, "cmaes_mps", "CMA-ES")):
        values = [s.row.get(key) if s.row.get(key.replace("_mps", "_feasible")) else np.nan for s in solved]
        ax.bar(x + offset, np.array(values, dtype=float), width=0.4, label=name)
    ax.set_xticks(x, [s.row["label"] for s in solved], rotation=30, ha="right", fontsize=8)
    ax.set(ylabel="hand vertical velocity at T (m/s)", title="feasible objective per condition")
    ax.margins(y=0.25)  # room for the legend above the bars
    ax.legend(loc="upper right")
    fig.tight_layout()
    save_figure(fig, out / "sweep_objectives.png", dpi=110)
    return ["sweep_joints.png", "sweep_hand_velocity.png", "sweep_excitations.png", "sweep_objectives.png"]


def sweep(condition_list: list[Condition], out: str | Path, settings: SweepSettings = SweepSettings(),
          log: Callable[..., None] | None = None, overwrite: bool = False, resume: bool = False,
          executor=None, progress: bool = False) -> list[dict]:
    """Solve every condition into ``out/<condition>/``; write the tables, plots and summary.json; return the rows.
    ``out`` is opened as a run folder (``envs.records.start_run``): one holding another sweep is
    refused unless ``overwrite``; ``resume`` continues the sweep of the same settings in ``out``
    (``envs.records.resume_run``), keeping its finished conditions. ``executor``: an
    ``envs.fanout`` executor, each condition a unit (None: ``SerialExecutor``, this process);
    ``progress``: its progress line. ``log`` (print's signature) hears a line as each condition ends."""
    if not condition_list:
        raise ValueError("a sweep needs at least one condition")
    names = [c.name for c in condition_list]
    if len(set(names)) < len(names):
        raise ValueError(f"conditions repeat: {names}")
    settings.validate()
    from envs.fanout import SerialExecutor
    from envs.records import CONFIG, machine_info, resume_run, running, start_run

    out = Path(out)
    config = {"command": "sweep", "model": settings.model, "duration_s": settings.duration,
              "task_options": settings.task_options(), "reference_settings": asdict(settings.resolved_reference()),
              "cmaes": {"max_rollouts": settings.cmaes_rollouts, "seed": settings.seed, "seeds": settings.cmaes_seeds},
              "loads": {c.name: asdict(c.load) for c in condition_list}, "machine": machine_info()}
    if resume and (out / CONFIG).exists():
        digest = resume_run(out, config)
    else:
        digest = start_run(out, config, overwrite)
    with running(out, digest):
        return _sweep(condition_list, out, settings, log or (lambda *lines, **options: None),
                      executor or SerialExecutor(), resume, progress)


def _log_row(log, k: int, n: int, label: str, r: dict) -> None:
    seeds = (f" (median of {r['cmaes_runs']}, {_cell(r, 'cmaes_min_mps', '{:.3f}')} to "
             f"{_cell(r, 'cmaes_max_mps', '{:.3f}')})" if (r.get("cmaes_runs") or 1) > 1 else "")
    log(f"[{k}/{n}] {label}: reference {_cell(r, 'reference_mps', '{:.3f}')} m/s "
        f"(feasible {r.get('reference_feasible')}, {_cell(r, 'reference_wall_s', '{:.0f}')} s"
        f"{', cached' if r.get('reference_from_cache') else ''}), CMA-ES {_cell(r, 'cmaes_mps', '{:.3f}')} m/s{seeds} "
        f"(feasible {r.get('cmaes_feasible')}, {_cell(r, 'cmaes_wall_s', '{:.0f}')} s)"
        + "".join(f"; {key}: {r[key]}" for key in ("warning", "error") if r.get(key)), flush=True)


def _sweep(condition_list: list[Condition], out: Path, settings: SweepSettings, log, executor, resume: bool,
           progress: bool) -> list[dict]:
    from envs.fanout import Unit, units_record
    from envs.records import CONFIG, machine_info, read_json, write_json

    start, n = time.perf_counter(), len(condition_list)
    by_name = {c.name: c for c in condition_list}
    kept = {c.name: finished_row(out / c.name) for c in condition_list} if resume else {}
    kept = {name: row for name, row in kept.items() if row is not None}
    for k, name in enumerate(kept, 1):
        log(f"[{k}/{n}] {by_name[name].label}: kept from the earlier run", flush=True)
    units = [Unit(c.name, solve_unit, (c, settings, out / c.name)) for c in condition_list if c.name not in kept]

    def done(outcome, finished):
        row = outcome.value if outcome.ok else {"error": f"unit failed: {outcome.error}"}
        _log_row(log, len(kept) + finished, n, by_name[outcome.key].label, row)

    outcomes = {o.key: o for o in executor.run(units, shared=out / CONFIG, on_done=done, progress=progress)}
    solved = []
    for condition in condition_list:
        folder, outcome = out / condition.name, outcomes.get(condition.name)
        if outcome is None or outcome.ok:
            row = read_json(folder / UNIT_RECORD)  # the table is assembled from the folders
        else:
            task = condition.task(settings.model, settings.duration, **settings.task_options())
            row = {**condition_row(condition, task), "error": f"unit failed: {outcome.error}", "wall_s": outcome.wall_s}
        solved.append(load_solved(row, folder))
    rows = [s.row for s in solved]
    write_tables(out, rows)
    plots = plot_sweep(out, solved)
    write_json(out / "summary.json", {
        "command": "sweep", "model": settings.model, "duration_s": settings.duration,
        "reference_settings": asdict(settings.resolved_reference()), "cmaes": {
            "max_rollouts": settings.cmaes_rollouts, "seed": settings.seed, "seeds": settings.cmaes_seeds,
            "start": "static-pose knots"},
        "cache": None if settings.cache_dir is None else str(settings.cache_dir),
        "loads": {c.name: asdict(c.load) for c in condition_list}, "conditions": rows,
        "executor": executor.name, "units": units_record(outcomes.values(), kept),
        "tables": ["table.md", "table.csv"], "plots": plots, "wall_s": time.perf_counter() - start,
        "machine": machine_info()})
    log(f"wrote {out}/table.md, table.csv, summary.json, {', '.join(plots)}", flush=True)
    return rows
