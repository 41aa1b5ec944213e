"""Stable-Baselines3 PPO or SAC on the toss, one script read top to bottom (``predkin train``).

    predkin train --algo ppo --env Arm28Toss-v0 --timesteps 1000000 --seed 0 --out runs/ppo

Hyperparameters come per algorithm and environment from ``agents/configs/<algo>.yaml``
(rl-baselines3-zoo style; ``--config FILE`` replaces the file; an unknown key or a wrong type is an
error). Timesteps are *decision* steps of the wrapper below, each of which holds its excitation for
``action_repeat`` 10-ms control intervals; ``n_rollouts`` of the result counts whole 2-s episodes.

## The learnable setup
``envs.wrappers.make_learnable``: each decision held for ``action_repeat`` control intervals,
actions in [-1, 1] centred on the static activations, the environment's dense reward with
gamma = 1. VecNormalize on top: observations normalised; rewards only scaled by a running return
std (never shifted). Its statistics are saved beside every model and loaded at evaluation with
``training=False, norm_reward=False``. The deterministic score can drop sharply between
evaluations, so the best evaluated snapshot (feasible first, then objective) is kept and is what
the run reports. Why the packaged config has its values: ``docs/decisions.md``, The learnable
setup.

## Run folder (``optim.result``)
``config.json`` (task and options, before training), ``result.json`` (the best snapshot replayed
through ``RolloutEngine``; method ``ppo``/``sac``), ``history.csv``/``convergence.png`` (best
feasible objective against training episodes), the best trajectory and plots,
``learning_curve.csv``/``.png`` (deterministic evaluation against decision steps), ``best_model.*``
and ``model.*`` snapshots (``.zip`` policy, ``.vecnormalize.pkl``, ``.json`` metadata),
``checkpoints/step_<N>.*`` for ``--resume`` and ``tb/`` TensorBoard logs.
"""
from __future__ import annotations

import csv
import functools
import inspect
import time
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from agents.policies import (algorithm_class, check_algo, make_env, make_eval_env, read_snapshot_meta,
                             require_rl, run_policy, save_snapshot)
from envs import ENV_IDS
from envs.plotting import pyplot, save_figure
from envs.wrappers import ACTION_CENTRES
from optim.result import rank

if typing.TYPE_CHECKING:
    from optim.result import RunResult

CONFIG_DIR = Path(__file__).parent / "configs"
# ------------------------------------------------------------------------------------------------
# Options: the command line, and one section of a YAML config, both strict
# ------------------------------------------------------------------------------------------------
@dataclass
class TrainOptions:
    """One training run (the command line of ``predkin train``)."""

    algo: str
    """'ppo' or 'sac'."""
    env: str = ENV_IDS["arm28"]
    """Gymnasium id (``import envs`` registers Arm28Toss-v0 and Arm26Toss-v0)."""
    timesteps: int | None = None
    """Total decision steps to train for (None: the config's ``n_timesteps``); with ``resume``, the
    total including the steps already done."""
    seed: int = 0
    """Seed of the algorithm, the networks and the environments."""
    out: str | None = None
    """Run folder (None: ``runs/<algo>``)."""
    config: str | None = None
    """YAML file replacing ``agents/configs/<algo>.yaml``."""
    resume: bool = False
    """Continue from the last checkpoint in ``out/checkpoints``."""
    n_envs: int | None = None
    """Parallel environments (None: the config's); more than one runs them in subprocesses."""
    eval_freq: int | None = None
    """Decision steps between deterministic evaluations (None: the config's)."""
    progress_bar: bool = True
    """Show a tqdm progress bar."""
    overwrite: bool = False
    """Replace the run in ``out`` (of any config) instead of refusing it."""
    model_error: float = 0.0
    """The env's ``model_error`` (``TossTask.model_error``): > 0 trains on the model-error set, one
    variant per episode; overrides the config's."""

    def __post_init__(self):
        check_algo(self.algo)
        if self.resume and self.overwrite:
            raise ValueError("--resume continues the run in --out and --overwrite replaces it: give one of them")
        for name in ("timesteps", "n_envs", "eval_freq"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.out is None:
            self.out = f"runs/{self.algo}"


@dataclass
class RLConfig:
    """One algorithm's settings for one environment: a section of ``agents/configs/<algo>.yaml``.

    Keys that are not fields here are keyword arguments of the SB3 algorithm (``hyperparams``).
    """

    hyperparams: dict = field(default_factory=dict)
    """Keyword arguments of the SB3 algorithm (learning_rate, n_steps, gamma, ...)."""
    n_timesteps: int = 1_000_000
    """Default training budget in decision steps."""
    action_repeat: int = 5
    """Control intervals each decision is held for (a divisor of the episode's 200)."""
    action_centre: str = "static"
    """Excitation at action 0: 'static' (the activations that hold the start pose) or 'mid' (0.5)."""
    env_kwargs: dict = field(default_factory=dict)
    """Options of ``gymnasium.make`` (dense_reward, penalty_weight, ...)."""
    n_envs: int = 4
    """Parallel training environments."""
    normalize: dict = field(default_factory=lambda: {"norm_obs": True, "norm_reward": True})
    """VecNormalize options (norm_obs, norm_reward, clip_obs, clip_reward, epsilon); its gamma is the algorithm's."""
    eval_freq: int = 10_000
    """Decision steps between deterministic evaluations."""
    n_eval_episodes: int = 1
    """Episodes per evaluation (the start is deterministic, so one suffices)."""
    checkpoint_freq: int = 50_000
    """Decision steps between checkpoints."""
    policy: str = "MlpPolicy"
    """SB3 policy name."""
    policy_kwargs: dict = field(default_factory=dict)
    """Policy options (net_arch, log_std_init, activation_fn as 'tanh'/'relu'/'elu', ...)."""


_YAML_TYPES = (bool, int, float, str, list, tuple, dict, type(None))
ACTIVATIONS = {"tanh": "Tanh", "relu": "ReLU", "elu": "ELU", "leaky_relu": "LeakyReLU"}
RESERVED = {"policy", "env", "seed", "tensorboard_log", "verbose", "device", "policy_kwargs", "_init_setup_model"}
NORMALIZE_KEYS = {"norm_obs", "norm_reward", "clip_obs", "clip_reward", "epsilon"}


def _check_type(where: str, key: str, value, annotation):
    """``value`` must be one of the plain types in ``annotation`` (an int is a float; a list may be a tuple)."""
    if annotation is inspect.Parameter.empty:  # untyped (the env's gravity, hand_load): the receiver checks it
        return value
    options = typing.get_args(annotation) or (annotation,)
    allowed = [typing.get_origin(a) or a for a in options]
    allowed = [a for a in allowed if a in _YAML_TYPES]
    if not allowed:
        raise ValueError(f"{where}: {key} cannot be set from a config file")
    if isinstance(value, list) and tuple in allowed and list not in allowed:
        value = tuple(value)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not any((t is float and number) or (isinstance(value, t) and not (t is int and isinstance(value, bool)))
               for t in allowed):
        names = " or ".join("null" if t is type(None) else t.__name__ for t in allowed)
        hint = " (YAML reads 3e-4 as a string: write 3.0e-4)" if isinstance(value, str) and float in allowed else ""
        raise ValueError(f"{where}: {key} must be {names}, got {type(value).__name__} {value!r}{hint}")
    return value


def _check_keys(where: str, given: dict, signature_of, skip=()) -> dict:
    """Keys of ``given`` against the parameters of ``signature_of``, with their annotated types."""
    params = {k: p for k, p in inspect.signature(signature_of, eval_str=True).parameters.items() if k not in skip}
    unknown = sorted(set(given) - set(params))
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; known: {sorted(params)}")
    return {k: _check_type(where, k, v, params[k].annotation) for k, v in given.items()}


def parse_config(algo: str, section: dict, where: str) -> RLConfig:
    """Validate one env section of a config file; every problem raises ValueError naming the key."""
    from envs.toss_env import ArmTossEnv

    if not isinstance(section, dict):
        raise ValueError(f"{where}: expected a mapping of options, got {type(section).__name__}")
    cls = algorithm_class(algo)
    hints = typing.get_type_hints(RLConfig)
    own = {k: _check_type(where, k, v, hints[k]) for k, v in section.items() if k in hints and k != "hyperparams"}
    rest = {k: v for k, v in section.items() if k not in own}
    reserved = sorted(set(rest) & RESERVED)
    if reserved or "hyperparams" in rest:
        raise ValueError(f"{where}: {reserved or ['hyperparams']} are set by predkin train, not by the config")
    config = RLConfig(hyperparams=_check_keys(where, rest, cls.__init__, skip={"self"} | RESERVED), **own)
    for name in ("n_timesteps", "action_repeat", "n_envs", "eval_freq", "n_eval_episodes", "checkpoint_freq"):
        if getattr(config, name) < 1:
            raise ValueError(f"{where}: {name} must be >= 1, got {getattr(config, name)}")
    if config.action_centre not in ACTION_CENTRES:
        raise ValueError(f"{where}: action_centre must be one of {ACTION_CENTRES}, got {config.action_centre!r}")
    gamma = config.hyperparams.get("gamma", 0.99)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"{where}: gamma must be in [0, 1], got {gamma}")
    _check_keys(f"{where} env_kwargs", config.env_kwargs, ArmTossEnv.__init__, skip={"self", "task"})
    unknown = sorted(set(config.normalize) - NORMALIZE_KEYS)
    if unknown:
        raise ValueError(f"{where} normalize: unknown keys {unknown}; known: {sorted(NORMALIZE_KEYS)}")
    if config.policy not in cls.policy_aliases:
        raise ValueError(f"{where}: policy must be one of {sorted(cls.policy_aliases)}, got {config.policy!r}")
    kwargs = dict(config.policy_kwargs)
    activation = kwargs.pop("activation_fn", None)
    if activation is not None and activation not in ACTIVATIONS:
        raise ValueError(f"{where} policy_kwargs: activation_fn must be one of {sorted(ACTIVATIONS)}, "
                         f"got {activation!r}")
    _check_keys(f"{where} policy_kwargs", kwargs, cls.policy_aliases[config.policy].__init__,
                skip={"self", "observation_space", "action_space", "lr_schedule", "activation_fn"})
    return config


def load_config(algo: str, env_id: str, path: str | Path | None = None) -> RLConfig:
    """The section ``env_id`` of ``path`` (default ``agents/configs/<algo>.yaml``)."""
    import yaml

    path = Path(path) if path is not None else CONFIG_DIR / f"{check_algo(algo)}.yaml"
    if not path.exists():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: not valid YAML ({err})") from None
    if not isinstance(data, dict) or env_id not in data:
        have = sorted(data) if isinstance(data, dict) else []
        raise ValueError(f"{path}: no section for {env_id!r} (sections: {have})")
    return parse_config(algo, data[env_id], f"{path} [{env_id}]")


# ------------------------------------------------------------------------------------------------
# Environment: the learnable setup of envs.wrappers, with SB3's episode statistics
# ------------------------------------------------------------------------------------------------
def make_vec_env(env_id: str, config: RLConfig, n_envs: int):
    """``n_envs`` environments; in subprocesses (one per env) when there is more than one."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    thunk = functools.partial(make_env, env_id, config.env_kwargs, config.action_repeat, config.action_centre)
    return SubprocVecEnv([thunk] * n_envs) if n_envs > 1 else DummyVecEnv([thunk])


# ------------------------------------------------------------------------------------------------
# Learning curve: deterministic evaluations against decision steps
# ------------------------------------------------------------------------------------------------
CURVE_COLUMNS = ("timesteps", "control_steps", "episodes", "wall_s", "objective_mps", "violation", "feasible",
                 "best_feasible_mps")


def write_curve(path: Path, rows: list[dict]) -> Path:
    extra = sorted({k for r in rows for k in r} - set(CURVE_COLUMNS))
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=[*CURVE_COLUMNS, *extra])
        writer.writeheader()
        writer.writerows(rows)
    return path


def read_curve(path: Path) -> list[dict]:
    """Rows of a learning_curve.csv with numbers, booleans and None restored."""
    def value(key, text):
        if key == "feasible":
            return text == "True"
        return None if text in ("", "None") else float(text)

    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return [{k: value(k, v) for k, v in row.items()} for row in csv.DictReader(fh)]


def plot_curve(path: Path, rows: list[dict], title: str, reference_mps: float | None = None) -> Path:
    plt = pyplot()

    steps = np.array([r["timesteps"] for r in rows], dtype=float)
    objective = np.array([np.nan if r["objective_mps"] is None else r["objective_mps"] for r in rows])
    feasible = np.array([bool(r["feasible"]) for r in rows])
    best = np.array([np.nan if r["best_feasible_mps"] is None else r["best_feasible_mps"] for r in rows])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps[feasible], objective[feasible], "o", ms=3, color="C0", label="evaluation, feasible")
    ax.plot(steps[~feasible], objective[~feasible], "x", ms=3, color="C3", label="evaluation, infeasible")
    ax.step(steps, best, where="post", color="k", lw=1.5, label="best feasible so far")
    if reference_mps is not None:
        ax.axhline(reference_mps, color="C2", ls="--", lw=1, label=f"reference {reference_mps:.3f} m/s")
        ax.axhline(0.9 * reference_mps, color="C2", ls=":", lw=1, label="90% of reference")
        ax.set_ylim(top=max(ax.get_ylim()[1], 1.03 * reference_mps))  # axhline does not rescale
    ax.set_xlabel("decision steps (environment steps of the hold wrapper)")
    ax.set_ylabel("hand vertical velocity at T (m/s)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return path


# ------------------------------------------------------------------------------------------------
# The one callback: episode count, evaluation and best snapshot, checkpoints, progress bar
# ------------------------------------------------------------------------------------------------
class TrainingMonitor:
    """Counts training episodes; every ``eval_freq`` steps evaluates deterministically, logs the task
    metrics to TensorBoard and the learning curve and keeps the best snapshot; every
    ``checkpoint_freq`` steps writes a checkpoint for ``--resume``. SB3 drives it through
    :func:`sb3_callback`, whose ``cb`` gives the model, step count, training env and logger.

    An evaluation's episodes are judged as the result record judges the run: their excitations
    replayed through ``engine`` (a RolloutEngine of the training task), the worst episode counting;
    on a model-error set that is each episode's worst case over the set, where the episode itself
    ran on one model of it. Every evaluation reseeds its env with the run's seed, so that it runs the
    episodes that :func:`agents.evaluate.evaluate_controller` replays for the record."""

    def __init__(self, out: Path, config: RLConfig, meta: dict, eval_env, engine, curve: list[dict],
                 best: dict | None, episodes: int, wall_before: float, progress_bar: bool):
        self.out, self.config, self.meta, self.eval_env, self.engine = out, config, meta, eval_env, engine
        self.curve, self.best = curve, best
        self.episodes, self.wall_before = episodes, wall_before
        self.progress_bar, self.pbar = progress_bar, None
        self.start, self.start_steps = time.perf_counter(), 0

    def progress(self, cb) -> dict:
        """What a snapshot records about the run so far."""
        return {**self.meta, "num_timesteps": int(cb.num_timesteps), "episodes": int(self.episodes),
                "wall_s": self.wall_s()}

    def wall_s(self) -> float:
        return self.wall_before + time.perf_counter() - self.start

    def steps_per_s(self, cb) -> float:
        return (cb.num_timesteps - self.start_steps) / max(time.perf_counter() - self.start, 1e-9)

    @staticmethod
    def _due(cb, every: int) -> bool:
        """True on the first step at or past each multiple of ``every`` (the VecEnv steps n_envs at a time)."""
        return cb.num_timesteps // every > (cb.num_timesteps - cb.training_env.num_envs) // every

    def on_start(self, cb) -> None:
        self.start, self.start_steps = time.perf_counter(), cb.num_timesteps
        if self.progress_bar:
            from tqdm import tqdm

            self.pbar = tqdm(total=cb.locals["total_timesteps"], initial=cb.num_timesteps, unit="step",
                             desc=self.meta["algo"], smoothing=0.05, mininterval=2.0)
        if not self.curve:
            self.evaluate(cb)

    def on_step(self, cb) -> bool:
        self.episodes += int(np.sum(cb.locals["dones"]))
        if self.pbar is not None:
            self.pbar.update(cb.training_env.num_envs)
        if self._due(cb, self.config.eval_freq):
            self.evaluate(cb)
        if self._due(cb, self.config.checkpoint_freq):
            save_snapshot(cb.model, self.out / "checkpoints" / f"step_{cb.num_timesteps:09d}", self.progress(cb),
                          replay_buffer=True)
        return True

    def on_end(self, cb) -> None:
        if self.curve[-1]["timesteps"] != cb.num_timesteps:
            self.evaluate(cb)
        if self.pbar is not None:
            self.pbar.close()

    def evaluate(self, cb) -> dict:
        from stable_baselines3.common.vec_env import sync_envs_normalization

        sync_envs_normalization(cb.training_env, self.eval_env)
        self.eval_env.seed(self.meta["seed"])  # the episodes (and models drawn) that the final record replays
        series, _ = run_policy(cb.model, self.eval_env, self.config.n_eval_episodes)
        metrics = self.engine.simulate(series).metrics
        info = min((metrics.record(i) for i in range(len(series))), key=rank)  # the worst episode counts
        steps = int(cb.num_timesteps)
        row = {"timesteps": steps, "control_steps": steps * self.config.action_repeat, "episodes": self.episodes,
               "wall_s": round(self.wall_s(), 3), "objective_mps": info["objective_mps"],
               "violation": info.get("violation"), "feasible": bool(info["feasible"])}
        row.update({f"g_{k}": v for k, v in info.get("constraints", {}).items()})
        if self.best is None or rank(row) > rank(self.best):
            self.best = row
            save_snapshot(cb.model, self.out / "best_model", {**self.progress(cb), "evaluation": row})
        row["best_feasible_mps"] = self.best["objective_mps"] if self.best["feasible"] else None
        self.curve.append(row)
        for key in ("objective_mps", "violation", "feasible", "best_feasible_mps"):
            if row[key] is not None:
                cb.logger.record(f"eval/{key}", float(row[key]))
        for key, value in info.get("constraints", {}).items():
            cb.logger.record(f"eval/constraint/{key}", value)
        cb.logger.record("time/steps_per_s", self.steps_per_s(cb))
        cb.logger.record("rollout/episodes", self.episodes)
        write_curve(self.out / "learning_curve.csv", self.curve)
        plot_curve(self.out / "learning_curve.png", self.curve, f"{self.meta['algo']} on {self.meta['env_id']}")
        if self.pbar is not None:
            best = row["best_feasible_mps"]
            self.pbar.set_postfix_str(f"eval {row['objective_mps'] or float('nan'):.3f} m/s, best feasible "
                                      f"{float('nan') if best is None else best:.3f}")
        return row


def sb3_callback(monitor: TrainingMonitor):
    """SB3's callback interface around ``monitor`` (built here, so importing this module needs no torch)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Callback(BaseCallback):
        def _on_training_start(self) -> None:
            monitor.on_start(self)

        def _on_step(self) -> bool:
            return monitor.on_step(self)

        def _on_training_end(self) -> None:
            monitor.on_end(self)

    return Callback()


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------
def _latest_checkpoint(folder: Path) -> Path | None:
    stems = sorted(p.with_suffix("") for p in folder.glob("step_*.json"))
    return stems[-1] if stems else None


def _load_checkpoint(checkpoint: Path, cls, venv, out: Path):
    """(VecNormalize, model) of the checkpoint at ``checkpoint``; a damaged file is one clear error
    naming it."""
    import pickle
    import zipfile

    from stable_baselines3.common.vec_env import VecNormalize

    path = Path(f"{checkpoint}.vecnormalize.pkl")
    try:
        venv = VecNormalize.load(str(path), venv)
        path = Path(f"{checkpoint}.zip")
        model = cls.load(str(path), env=venv, device="cpu", tensorboard_log=str(out / "tb"))
        path = Path(f"{checkpoint}.replay.pkl")
        if path.exists():
            model.load_replay_buffer(str(path))
    except (zipfile.BadZipFile, pickle.UnpicklingError, EOFError, KeyError, ValueError, OSError,
            AssertionError) as err:  # SB3 asserts on a zip without its data
        venv.close()
        raise ValueError(f"--resume: the checkpoint file {path} is damaged ({type(err).__name__}: {err}); "
                         "pass --overwrite to start again") from None
    return venv, model


def train(options: TrainOptions) -> "RunResult":
    """Train, keep the best evaluated snapshot, replay it through the engine; writes the run folder."""
    require_rl("predkin train")
    import torch
    from stable_baselines3.common.utils import set_random_seed

    from envs.records import resume_run, running, start_run
    from optim.result import run_config

    out = Path(options.out)
    cls = algorithm_class(options.algo)
    config = load_config(options.algo, options.env, options.config)
    config.n_envs = options.n_envs or config.n_envs
    config.eval_freq = options.eval_freq or config.eval_freq
    if options.model_error:
        config.env_kwargs = {**config.env_kwargs, "model_error": options.model_error}
    total = options.timesteps or config.n_timesteps
    checkpoint = _latest_checkpoint(out / "checkpoints")
    if options.resume and checkpoint is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {out / 'checkpoints'}")
    torch.set_num_threads(1)  # small networks: the cores are better spent on the environments
    set_random_seed(options.seed)
    meta = {"algo": options.algo, "env_id": options.env, "env_kwargs": config.env_kwargs,
            "action_repeat": config.action_repeat, "action_centre": config.action_centre, "seed": options.seed}

    # Environments: evaluation (in this process, so a bad env option fails here, clearly; it gets a
    # frozen copy of the training statistics) and training (normalising, in subprocesses).
    gamma = config.hyperparams.get("gamma", 0.99)
    eval_env = make_eval_env(meta, None, {**config.normalize, "gamma": gamma})
    task = eval_env.venv.envs[0].unwrapped.task
    meta["task"] = task.task.to_dict()
    # The run's identity: what it trains, not how long or how it is shown (a resume may train longer).
    identity = {k: v for k, v in asdict(options).items() if k not in ("timesteps", "resume", "progress_bar", "out",
                                                                        "overwrite")}
    run = run_config(options.algo, task, {**identity, "config": asdict(config)})
    if options.resume:
        digest = resume_run(out, run)
    else:
        if not options.overwrite and (checkpoint is not None or (out / "best_model.zip").exists()):
            raise ValueError(f"{out} already holds a run; pass --resume to continue it, --overwrite to start "
                             "again, or choose another --out")
        try:
            digest = start_run(out, run, options.overwrite)
        except ValueError:
            eval_env.close()
            raise
    with running(out, digest):
        return _learn(options, cls, config, out, checkpoint, meta, eval_env, total, gamma)


def _learn(options: TrainOptions, cls, config, out: Path, checkpoint, meta: dict, eval_env, total: int,
           gamma: float) -> "RunResult":
    """:func:`train`'s training and writing, in its opened run folder."""
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.evaluate import evaluate_controller, load_controller
    from envs.rollout import RolloutEngine
    from optim.result import write_run

    venv = make_vec_env(options.env, config, config.n_envs)
    if options.resume:
        venv, model = _load_checkpoint(checkpoint, cls, venv, out)
    else:
        venv = VecNormalize(venv, gamma=gamma, **config.normalize)

    # The model: new, or the last checkpoint with its replay buffer.
    if options.resume:
        progress = read_snapshot_meta(checkpoint)
        curve = [r for r in read_curve(out / "learning_curve.csv") if r["timesteps"] <= model.num_timesteps]
        has_best = (out / "best_model.json").exists()
        best = read_snapshot_meta(out / "best_model").get("evaluation") if has_best else None
        episodes, wall_before = progress["episodes"], progress["wall_s"]
    else:
        policy_kwargs = dict(config.policy_kwargs)
        if "activation_fn" in policy_kwargs:
            policy_kwargs["activation_fn"] = getattr(torch.nn, ACTIVATIONS[policy_kwargs["activation_fn"]])
        try:
            model = cls(config.policy, venv, seed=options.seed, device="cpu", tensorboard_log=str(out / "tb"),
                        policy_kwargs=policy_kwargs, **config.hyperparams)
        except (AssertionError, TypeError) as err:  # SB3 checks its hyperparameters with asserts
            raise ValueError(f"invalid {options.algo} hyperparameters: {err}") from None
        curve, best, episodes, wall_before = [], None, 0, 0.0

    # Learn.
    engine = RolloutEngine(eval_env.venv.envs[0].unwrapped.task)
    monitor = TrainingMonitor(out, config, meta, eval_env, engine, curve, best, episodes, wall_before,
                              options.progress_bar)
    callback = sb3_callback(monitor)
    try:
        model.learn(max(total - model.num_timesteps, 0), callback=callback, reset_num_timesteps=not options.resume,
                    tb_log_name="run")
    finally:
        venv.close()
        engine.close()
    steps_per_s = monitor.steps_per_s(callback)  # wall clock, evaluations included
    save_snapshot(model, out / "model", monitor.progress(callback))

    # The best snapshot, replayed through the rollout engine like every optimizer's result.
    evaluation = evaluate_controller(load_controller(out), episodes=1, seed=options.seed)
    result = evaluation.result
    result.status = f"trained {model.num_timesteps} steps"
    result.extra.update({"timesteps": int(model.num_timesteps), "steps_per_s": steps_per_s,
                         "control_steps": int(model.num_timesteps) * config.action_repeat,
                         "best_at_timesteps": monitor.best["timesteps"], "final_evaluation": monitor.curve[-1]})
    history = [(r["episodes"], np.nan if r["best_feasible_mps"] is None else r["best_feasible_mps"],
                max(-np.inf if x["objective_mps"] is None else x["objective_mps"] for x in monitor.curve[: i + 1]))
               for i, r in enumerate(monitor.curve)]
    write_run(out, result, evaluation.task, evaluation.rollouts, history, best_index=evaluation.index)
    return result
