"""A controller rolled out through the rollout engine, in the one result record (``predkin evaluate``).

    predkin evaluate runs/ppo --episodes 3 --out runs/ppo/evaluate
    predkin evaluate runs/cmaes --simulator opensim       # OpenSim as a second judge

A controller is anything that yields 10-ms excitation series for a task. A *loader* turns a path
into a :class:`Controller`; loaders sit in a registry (:data:`LOADERS`) and :func:`find_loader`
takes the first whose ``matches(path)`` holds, or the one named by ``--kind``. The metrics never
come from a controller's own simulation: its excitations are replayed through
:class:`envs.rollout.RolloutEngine`, so a policy, a spline parameter vector or a collocation
solution are measured by the same engine as every optimizer. With ``--episodes`` > 1 the record
holds the worst episode (they differ only if the controller is not deterministic under its seed).

Kinds: ``sb3``, a ``predkin train`` run folder (its ``best_model``, else ``model``) or an SB3
snapshot ``<stem>.zip`` beside ``<stem>.json`` and ``<stem>.vecnormalize.pkl``; a shipped policy's
name (``ppo-arm28``, :mod:`agents.shipped`) stands for its folder. Another module adds a
kind with :func:`register_loader` and is listed in :data:`LOADER_MODULES` so the command imports it.
"""
from __future__ import annotations

import importlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from envs.records import require_complete
from envs.task import TossTask

if TYPE_CHECKING:
    from envs.rollout import Rollouts
    from envs.task import CompiledTask
    from optim.result import RunResult


@dataclass
class Controller:
    """A loaded controller: what it is, where it came from, and its excitations."""

    kind: str
    """The loader that made it ('sb3', ...)."""
    method: str
    """Method name of the result record ('ppo', 'sac', 'cmaes', ...)."""
    task: TossTask
    """The task it controls; the engine is compiled from it."""
    excitations: Callable[[int, int], np.ndarray]
    """(episodes, seed) -> (episodes, n_controls, n_muscles) excitations, deterministic under the seed."""
    source: str
    """The path it was loaded from."""
    seed: int | None = None
    """Seed of the run that made it."""
    n_rollouts: int = 0
    """Rollouts or environment episodes spent making it (training episodes for a learned policy)."""
    wall_s: float = 0.0
    """Wall time spent making it (s)."""
    extra: dict = field(default_factory=dict)
    """Loader-specific facts, copied into the result's ``extra``."""


@dataclass
class ControllerEvaluation:
    """What :func:`evaluate_controller` returns."""

    result: "RunResult"
    """The record of the reported (worst) episode."""
    rollouts: "Rollouts"
    """Every episode, as simulated by the engine."""
    task: "CompiledTask"
    """The compiled task they were simulated on."""
    index: int
    """Which rollout the record reports."""


@dataclass(frozen=True)
class Loader:
    """One kind of controller file."""

    kind: str
    """Name, as given to ``--kind``."""
    description: str
    """One line for ``--help`` and error messages."""
    matches: Callable[[Path], bool]
    """Whether a path holds this kind."""
    load: Callable[[Path], Controller]
    """Path -> controller; raises ValueError or FileNotFoundError."""


LOADERS: dict[str, Loader] = {}
"""Registered kinds, in the order :func:`find_loader` tries them."""
LOADER_MODULES: tuple[str, ...] = ("agents.controllers",)
"""Modules imported before a lookup, each registering its kinds (the comparison adds its loaders here)."""


def register_loader(loader: Loader) -> Loader:
    if loader.kind in LOADERS:
        raise ValueError(f"a controller loader of kind {loader.kind!r} is already registered")
    LOADERS[loader.kind] = loader
    return loader


def find_loader(path: str | Path, kind: str | None = None) -> Loader:
    for module in LOADER_MODULES:
        importlib.import_module(module)
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"controller {path} does not exist")
    known = "; ".join(f"{k}: {v.description}" for k, v in LOADERS.items())
    if kind is not None:
        if kind not in LOADERS:
            raise ValueError(f"unknown controller kind {kind!r}; known kinds: {known}")
        return LOADERS[kind]
    for loader in LOADERS.values():
        if loader.matches(path):
            return loader
    if path.is_dir():
        require_complete(path)  # a killed run's folder: say so rather than that it is no controller
    raise ValueError(f"{path} is not a controller of any known kind ({known})")


def load_controller(path: str | Path, kind: str | None = None) -> Controller:
    return find_loader(path, kind).load(Path(path))


def evaluate_controller(controller: Controller, episodes: int = 1, seed: int = 0) -> ControllerEvaluation:
    """Replay ``episodes`` excitation series of ``controller`` through the engine.

    The record holds the worst episode; ``n_rollouts`` and ``wall_s`` are what making the
    controller cost (for a learned policy: its training episodes and time).
    """
    from envs.rollout import RolloutEngine
    from optim.result import RunResult, rank

    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    task = controller.task.compile()
    start = time.perf_counter()
    excitations = controller.excitations(episodes, seed)
    engine = RolloutEngine(task)
    try:
        rollouts = engine.simulate(excitations)
    finally:
        engine.close()
    records = [rollouts.metrics.record(i) for i in range(len(rollouts))]
    worst = min(range(len(records)), key=lambda i: rank(records[i]))
    extra = {"kind": controller.kind, "source": controller.source, "eval_episodes": episodes, "eval_seed": seed,
             "eval_wall_s": time.perf_counter() - start,
             "episode_objectives_mps": [r["objective_mps"] for r in records],
             "episode_feasible": [r["feasible"] for r in records], **controller.extra}
    result = RunResult.from_rollout(controller.method, task, rollouts, i=worst, seed=controller.seed,
                                    n_rollouts=controller.n_rollouts, wall_s=controller.wall_s,
                                    status="evaluated", extra=extra)
    return ControllerEvaluation(result, rollouts, task, worst)


SIMULATORS = ("mujoco", "opensim")
"""Who replays the excitations: predkin's engine, or OpenSim 4.6 on the OpenSim model generated
from the same definition (``envs.opensim_model``: compliant Thelen tendons, the original wrap
ellipsoids, the task's stops as CoordinateLimitForces)."""


def require_opensim():
    """The opensim module, or ValueError saying how to install it."""
    try:
        import opensim
    except ImportError:
        raise ValueError("--simulator opensim needs the optional opensim package (pip install predkin[opensim])") from None
    return opensim


def evaluate_in_opensim(controller: Controller, seed: int = 0) -> ControllerEvaluation:
    """Replay one excitation series of ``controller`` open loop in OpenSim: the same result record
    (objective, every constraint, feasible), with predkin's own replay and the joint-angle
    difference against it in ``extra``."""
    from envs.opensim_model import opensim_rollouts
    from envs.rollout import RolloutEngine
    from optim.result import RunResult

    opensim = require_opensim()
    task = controller.task.compile()
    excitations = controller.excitations(1, seed)
    engine = RolloutEngine(task)
    try:
        ours = engine.simulate(excitations)
    finally:
        engine.close()
    replay, wall = opensim_rollouts(task, excitations[0])
    dq = np.degrees(replay.q[0] - ours.q[0])
    mine = ours.metrics.record(0)
    extra = {"kind": controller.kind, "source": controller.source, "simulator": "opensim",
             "opensim": opensim.__version__, "opensim_wall_s": wall, "eval_seed": seed,
             "predkin_objective_mps": mine["objective_mps"], "predkin_feasible": mine["feasible"],
             "predkin_muscle": task.task.muscle,
             "joint_angle_rms_deg_vs_predkin": dict(zip(task.coordinates, map(float, np.sqrt(np.mean(dq ** 2, axis=0))))),
             "joint_angle_max_deg_vs_predkin": dict(zip(task.coordinates, map(float, np.abs(dq).max(axis=0)))),
             **controller.extra}
    result = RunResult.from_rollout(controller.method, task, replay, seed=controller.seed,
                                    n_rollouts=controller.n_rollouts, wall_s=controller.wall_s,
                                    status="evaluated in opensim", extra=extra)
    return ControllerEvaluation(result, replay, task, 0)


def prepare_evaluation(path: str | Path, episodes: int = 1, out: str | Path | None = None, kind: str | None = None,
                       simulator: str = "mujoco", model_error: float | None = None) -> tuple[Controller, Path, Path]:
    """What :func:`evaluate` checks before it runs: the options, the output folder and the
    controller -> (controller, its path, the output folder); bad input raises ValueError (or
    FileNotFoundError) naming it."""
    if simulator not in SIMULATORS:
        raise ValueError(f"unknown simulator {simulator!r}; choose one of {SIMULATORS}")
    if simulator == "opensim" and episodes != 1:
        raise ValueError("--simulator opensim replays one episode; drop --episodes")
    if simulator == "opensim":
        require_opensim()
    from envs.records import check_output_folder

    path = controller_path(path)
    out = check_output_folder(default_out(path, simulator) if out is None else out)
    source = Path(path).resolve()
    if source == out.resolve() or out.resolve() in source.parents:
        raise ValueError(f"--out {out} holds the controller {path} itself; choose a folder outside it")
    controller = load_controller(path, kind)
    if model_error is not None:
        controller = replace(controller, task=replace(controller.task, model_error=model_error))
        controller.task.compile()  # the task's own check of the value, before the run folder starts
    return controller, path, out


def evaluate(path: str | Path, episodes: int = 1, seed: int = 0, out: str | Path | None = None,
             kind: str | None = None, simulator: str = "mujoco", overwrite: bool = False,
             model_error: float | None = None) -> "RunResult":
    """Load, evaluate (in ``simulator``) and write ``result.json``, the trajectory and plots into
    the run folder ``out`` (``envs.records.start_run``: one holding another evaluation is refused
    unless ``overwrite``) -> RunResult. ``model_error``: judge the controller's excitations on its
    task with this ``TossTask.model_error`` instead of its own (None: its own)."""
    from envs.records import running, start_run
    from optim.result import run_config, write_run

    controller, path, out = prepare_evaluation(path, episodes, out, kind, simulator, model_error)
    options = {"source": str(path), "kind": controller.kind, "episodes": episodes, "seed": seed, "simulator": simulator}
    digest = start_run(out, run_config("evaluate", controller.task, options), overwrite)
    with running(out, digest):
        evaluation = evaluate_in_opensim(controller, seed) if simulator == "opensim" else \
            evaluate_controller(controller, episodes, seed)
        write_run(out, evaluation.result, evaluation.task, evaluation.rollouts, best_index=evaluation.index)
    return evaluation.result


def evaluate_all(paths: list, episodes: int = 1, seed: int = 0, out: str | Path | None = None,
                 kind: str | None = None, simulator: str = "mujoco", overwrite: bool = False,
                 model_error: float | None = None, executor=None) -> list:
    """:func:`evaluate` of each controller of ``paths`` (each into its default folder; ``out``
    only for one), each a unit of ``executor`` -> one ``envs.fanout.Outcome`` per path, in order,
    whose value is the RunResult. Every controller and folder is checked first (bad input raises
    before anything runs). ``executor`` (None: ``SerialExecutor``) runs the engine's evaluations;
    several OpenSim replays, one core each (OpenSim is single-threaded), run on
    ``executor.sized(1)``: on Ray tasks of one CPU, serially a pool of processes over the cores."""
    from envs.fanout import SerialExecutor, Unit

    paths = [str(p) for p in paths]
    if not paths:
        raise ValueError("no controller to evaluate")
    if len(set(paths)) < len(paths):
        raise ValueError(f"controllers repeat: {sorted({p for p in paths if paths.count(p) > 1})}")
    if out is not None and len(paths) > 1:
        raise ValueError("--out names the folder of one evaluation; several controllers go each to its default "
                         "folder (RUN/evaluate[_opensim])")
    for path in paths:
        prepare_evaluation(path, episodes, out, kind, simulator, model_error)
    units = [Unit(path, evaluate, (path, episodes, seed, out, kind, simulator, overwrite, model_error))
             for path in paths]
    executor = executor or SerialExecutor()
    if simulator == "opensim" and len(units) > 1:
        executor = executor.sized(1)
    return executor.run(units)


def controller_path(path: str | Path) -> Path:
    """``path`` itself if it exists, else the folder of the shipped policy it names (``ppo-arm28``);
    neither raises FileNotFoundError naming the shipped policies."""
    from agents import shipped

    if Path(path).exists():
        return Path(path)
    if str(path) in shipped.available():
        return shipped.resolve(str(path))
    raise FileNotFoundError(f"controller {path} does not exist (nor is it a shipped policy: "
                            f"{', '.join(shipped.available()) or 'none ship'})")


def default_out(path: Path, simulator: str = "mujoco") -> Path:
    """Where an evaluation of the controller at ``path`` goes by default: beside or inside it, or
    ``runs/<name>_evaluate`` for a shipped policy (whose package folder stays as shipped)."""
    from agents.shipped import is_shipped

    name = "evaluate" if simulator == "mujoco" else f"evaluate_{simulator}"
    if is_shipped(path):
        return Path("runs") / f"{Path(path).name}_{name}"
    return path / name if path.is_dir() else path.parent / f"{path.stem}_{name}"


# ------------------------------------------------------------------------------------------------
# Kind 'sb3': a predkin train run folder or snapshot
# ------------------------------------------------------------------------------------------------
def _sb3_stem(path: Path) -> Path | None:
    """The snapshot stem a path names: a run folder's best_model (else model), or <stem>.zip itself."""
    if path.is_dir():
        return next((path / name for name in ("best_model", "model")
                     if (path / f"{name}.zip").exists() and (path / f"{name}.json").exists()), None)
    if path.suffix == ".zip" and path.with_suffix(".json").exists():
        return path.with_suffix("")
    return None


def _load_sb3(path: Path) -> Controller:
    from agents.policies import algorithm_class, make_eval_env, read_snapshot_meta, run_policy

    stem = _sb3_stem(path)
    if stem is None:
        raise FileNotFoundError(f"{path}: no SB3 snapshot (a run folder with best_model.zip and best_model.json, "
                                "or <stem>.zip beside <stem>.json)")
    meta = read_snapshot_meta(stem)
    vecnormalize = Path(f"{stem}.vecnormalize.pkl")
    if not vecnormalize.exists():
        raise FileNotFoundError(f"{vecnormalize} is missing: the policy's observation statistics are saved there")
    cls = algorithm_class(meta["algo"])

    def excitations(episodes: int, seed: int) -> np.ndarray:
        from stable_baselines3.common.utils import set_random_seed

        set_random_seed(seed)
        venv = make_eval_env(meta, vecnormalize)
        venv.seed(seed)
        try:
            model = cls.load(f"{stem}.zip", device="cpu")
            series, _ = run_policy(model, venv, episodes)
        finally:
            venv.close()
        return series

    # A run folder's cost is its whole training (model.json, written at the end), not the steps to its best snapshot.
    final = stem.parent / "model.json"
    run = json.loads(final.read_text()) if path.is_dir() and final.exists() else meta
    return Controller(kind="sb3", method=meta["algo"], task=TossTask.from_dict(meta["task"]), excitations=excitations,
                      source=str(stem), seed=meta["seed"], n_rollouts=run["episodes"], wall_s=run["wall_s"],
                      extra={"env_id": meta["env_id"], "action_repeat": meta["action_repeat"],
                             "snapshot_timesteps": meta["num_timesteps"], "snapshot_episodes": meta["episodes"],
                             "training_timesteps": run["num_timesteps"],
                             "training_evaluation": meta.get("evaluation")})


register_loader(Loader("sb3", "a predkin train run folder, or an SB3 snapshot <stem>.zip beside <stem>.json",
                       matches=lambda p: _sb3_stem(p) is not None, load=_load_sb3))
