"""Toss references by direct multiple shooting on the simulator itself, computed once and cached.

A reference is the best open-loop excitation series found for a :class:`envs.task.TossTask`:
(a) ``free``: excitations free at every control interval (the upper reference); (b) ``spline``:
excitations confined to the shooting methods' spline space (``optim.spline``: 32 knots for
Arm28). Replayed open loop through :class:`envs.rollout.RolloutEngine`, each must reproduce its
own objective, so the transition is the simulator's own (a collocation solution of the
continuous dynamics does not survive an open-loop replay of this unstable arm).

The layers, after OpenSim Moco's problem / solver settings / strategy / result:

- :mod:`optim.reference.nlp`: the multiple-shooting NLP over the simulator's own segments
  (``optim.segments``);
- :mod:`optim.reference.settings`: :class:`ReferenceSettings` and the constants the layers share;
- :mod:`optim.reference.multistart`: guesses, screens, polishes and confirmations
  (:func:`compute_reference`), and :func:`reference`, the cached reference or computed;
- :mod:`optim.reference.cache`: the :class:`Reference` record and its cache entries;
- :mod:`optim.reference.bench`: the benchmark.
"""
from optim.reference.bench import bench_reference, machine_speed
from optim.reference.cache import (Reference, cache_key, load_reference, model_digest, reference_doubt,
                                   write_reference_run)
from optim.reference.multistart import (FIT_FREE_STARTS, FIT_FREE_TOL, Guess, compute_reference, initial_guesses,
                                        polish_guess, reference, screen_guess, solve_guess)
from optim.reference.nlp import START_WINDOW_S, MultipleShooting, ShootingScales, angle_bounds, replay_summary
from optim.reference.settings import ITERATE_TOL, PATH_SHARPNESS, REPLAY_TOL, SCREEN_RANK_VIOLATION, ReferenceSettings
from optim.segments import Endpoint, Segments, muscle_step_derivatives, node_state_index, without_sensors

__all__ = ["FIT_FREE_STARTS", "FIT_FREE_TOL", "ITERATE_TOL", "PATH_SHARPNESS", "REPLAY_TOL", "SCREEN_RANK_VIOLATION",
           "START_WINDOW_S", "Endpoint", "Guess", "MultipleShooting", "Reference", "ReferenceSettings", "Segments",
           "ShootingScales", "angle_bounds", "bench_reference", "cache_key", "compute_reference", "initial_guesses",
           "load_reference", "machine_speed", "model_digest", "muscle_step_derivatives", "node_state_index",
           "polish_guess", "reference", "reference_doubt", "replay_summary", "screen_guess", "solve_guess",
           "without_sensors", "write_reference_run"]
