"""The vector environment's benchmark (``predkin bench``, suite engine, with the rl extra):
environment steps per second of N arms in one ``envs.vector`` vector, through SB3's ``VecEnv``
API (``agents.vec_env``), against SB3's ``SubprocVecEnv`` with one worker process per core (each
holding one single environment: what process parallelism can use of the machine,
docs/decisions.md, The vector environment); for the toss (one control interval a step) and for
the learnable setup (``make_learnable``'s 5-interval decisions). Both sides do the same work in
a repetition: the same ``batch`` whole episodes at the bench's smooth random excitations, the
vector's arms at once, the workers' environments ``workers`` at a time, one episode after another.
Sides are interleaved (``envs.bench.interleaved``); throughputs are of each side's minimum time,
ratios of the minima and of the medians, and ``vector_times_s`` holds both per side.
"""
from __future__ import annotations

import functools
import os

import numpy as np


def bench_vector(model: str = "arm28", batch: int = 64, repeats: int = 3, threads: int | None = None,
                 workers: int | None = None) -> dict:
    """``batch`` arms (on ``threads``, default all cores) against ``workers`` SubprocVecEnv
    processes (default one per core)."""
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from agents.vec_env import TossVecEnv, learnable_vec_env
    from envs import ENV_IDS
    from envs.bench import interleaved, smooth_random_excitations
    from envs.wrappers import make_learnable

    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if batch < 1 or repeats < 1 or workers < 1:
        raise ValueError("--batch, --repeats and --workers must be >= 1")
    env_id = f"envs:predkin/{ENV_IDS[model]}"
    vector = TossVecEnv(gym.make_vec(env_id, batch, autoreset_mode=AutoresetMode.SAME_STEP, nthread=threads))
    task = vector.vector.task
    learnable = learnable_vec_env(batch, env_id, nthread=threads)
    k = learnable.vector.hold.k
    subproc = SubprocVecEnv([functools.partial(_single, env_id)] * workers)
    subproc_learnable = SubprocVecEnv([functools.partial(make_learnable, env_id)] * workers)
    # Step-major: (steps, environments, muscles); the learnable setup's actions are the same series
    # at each decision, scaled to [-1, 1]. The workers take the batch's episodes in turn.
    exc = smooth_random_excitations(task, batch).astype(np.float32).transpose(1, 0, 2)
    decisions = 2.0 * exc[::k] - 1.0
    turns = -(-batch // workers)
    in_turns = {name: np.concatenate([a[:, np.arange(t * workers, (t + 1) * workers) % batch] for t in range(turns)])
                for name, a in (("exc", exc), ("decisions", decisions))}
    for venv in (vector, learnable, subproc, subproc_learnable):
        venv.seed(0)
        venv.reset()

    def episodes(venv, actions):
        def run():
            for a in actions:
                venv.step(a)
        return run

    sides = {"vector": episodes(vector, exc), "subproc": episodes(subproc, in_turns["exc"]),
             "learnable_vector": episodes(learnable, decisions),
             "learnable_subproc": episodes(subproc_learnable, in_turns["decisions"])}
    try:
        timed = interleaved(sides, max(repeats, 3))
    finally:
        for venv in (vector, learnable, subproc, subproc_learnable):
            venv.close()
    steps = {"vector": batch * len(exc), "subproc": workers * len(in_turns["exc"]),
             "learnable_vector": batch * len(decisions), "learnable_subproc": workers * len(in_turns["decisions"])}
    result = {"vector_envs": batch, "vector_threads": vector.vector.nthread, "subproc_workers": workers,
              "subproc_start_method": "SB3 default (forkserver on Linux)"}
    for prefix, unit in (("", "steps"), ("learnable_", "decisions")):
        for side in ("vector", "subproc"):
            result[f"{prefix}{side}_{unit}_per_s"] = steps[prefix + side] / timed[prefix + side]["min"]
        for stat, suffix in (("min", ""), ("median", "_median")):
            rate = {side: steps[prefix + side] / timed[prefix + side][stat] for side in ("vector", "subproc")}
            result[f"{prefix}vector_vs_subproc_ratio{suffix}"] = rate["vector"] / rate["subproc"]
    result["vector_times_s"] = timed
    return result


def _single(env_id: str):
    """One single environment in a SubprocVecEnv worker (a module-level function: it pickles)."""
    import gymnasium as gym

    return gym.make(env_id)
