"""``predkin simulate``: one toss rollout from given excitations, written and plotted."""
from __future__ import annotations

import time

import numpy as np

from envs.mjcf import LOAD_KINDS, MUSCLE_MODELS, HandLoad
from envs.models import MODELS


def add_task_arguments(parser):
    """Options that define the task (shared by every command that builds one)."""
    parser.add_argument("--model", choices=sorted(MODELS), default="arm28", help="arm model (default arm28)")
    parser.add_argument("--gravity", type=float, default=None,
                        help="gravity magnitude in m/s^2, downward (default Earth's 9.80665)")
    parser.add_argument("--load", choices=LOAD_KINDS, default="none", help="load at the hand (default none)")
    parser.add_argument("--load-mass", type=float, default=0.0, help="load mass in kg (mass, ball, free_weight, inertial)")
    parser.add_argument("--load-radius", type=float, default=0.0, help="ball radius in m")
    parser.add_argument("--load-force", type=float, default=0.0, help="constant_force in N (downward)")
    parser.add_argument("--load-stiffness", type=float, default=0.0, help="spring stiffness in N/m (vertical)")
    parser.add_argument("--load-damping", type=float, default=0.0, help="damper coefficient in N s/m (vertical)")
    add_muscle_argument(parser)
    add_start_arguments(parser)


def add_start_arguments(parser):
    """The start state, the constraints' margins and the model-error set (TossTask's
    start_activation, stop_margin, angle_margin, position_margin, model_error), in the units a user
    thinks in."""
    parser.add_argument("--start-activation", type=float, default=None, metavar="A",
                        help="every muscle's start activation, in [0.01, 1] (default: the static-pose activations)")
    parser.add_argument("--stop-margin", type=float, default=None, metavar="DEG",
                        help="how far outside each joint range its passive stop sits, deg (default 5)")
    parser.add_argument("--angle-margin", type=float, default=0.0, metavar="DEG",
                        help="safety margin of every angle constraint, deg (default 0)")
    parser.add_argument("--position-margin", type=float, default=0.0, metavar="M",
                        help="safety margin of the hand-anterior constraint, m (default 0)")
    parser.add_argument("--model-error", type=float, default=0.0, metavar="E",
                        help="judge every toss by its worst case over a model-error set: the nominal "
                             "model, OpenSim's abrupt activation switch, and every muscle weaker and "
                             "stronger by the fraction E (default 0: the nominal model only)")


def start_options(args) -> dict:
    """TossTask keyword arguments from :func:`add_start_arguments`'s options."""
    options = {"start_activation": args.start_activation, "angle_margin": float(np.radians(args.angle_margin)),
               "position_margin": args.position_margin, "model_error": args.model_error}
    if args.stop_margin is not None:
        options["stop_margin"] = float(np.radians(args.stop_margin))
    return options


def add_muscle_argument(parser):
    from envs.task import TossTask

    default = TossTask.muscle
    parser.add_argument("--muscle", choices=MUSCLE_MODELS, default=default,
                        help=f"muscle model: thelen (OpenSim's Thelen 2003, compliant tendon) or rigid "
                             f"(MuJoCo's muscle, rigid tendon) (default {default})")


def task_from_args(args):
    from envs.task import TossTask

    load = HandLoad(kind=args.load, mass=args.load_mass, radius=args.load_radius, force=args.load_force,
                    stiffness=args.load_stiffness, damping=args.load_damping)
    gravity = None if args.gravity is None else (0.0, -args.gravity, 0.0)
    return TossTask(model=args.model, gravity=gravity, hand_load=load, muscle=args.muscle, **start_options(args))


def register(subparsers):
    p = subparsers.add_parser("simulate", help="simulate one toss from given excitations; write CSV, .mot, .sto, plots",
                              description=__doc__)
    source = p.add_mutually_exclusive_group()
    source.add_argument("--constant", type=float, default=None, metavar="A",
                        help="the same excitation A in [0, 1] for every muscle throughout")
    source.add_argument("--excitations", default=None, metavar="FILE",
                        help="CSV (time + one column per muscle, OpenSim names) or OpenSim controls .sto")
    add_task_arguments(p)
    p.add_argument("--out", default="runs/simulate", help="output folder (default runs/simulate)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run that --out holds (a folder holding another run is refused without it)")
    p.set_defaults(func=run)


def run(args) -> int:
    from envs.records import check_output_folder, running, start_run, write_json
    from envs.rollout import RolloutEngine
    from envs.trajectory import read_excitations, write_trajectory

    out = check_output_folder(args.out)
    task = task_from_args(args).compile()
    if args.constant is not None:
        if not (np.isfinite(args.constant) and 0.0 <= args.constant <= 1.0):
            raise ValueError(f"--constant must be in [0, 1], got {args.constant}")
        excitations, source = np.full((task.n_controls, task.n_muscles), args.constant), f"constant {args.constant}"
    elif args.excitations is not None:
        excitations, source = read_excitations(args.excitations, task), str(args.excitations)
    else:
        excitations, source = task.static_excitations(), "static-pose activations (holds the start pose)"
    digest = start_run(out, {"command": "simulate", "excitations": source, "task": task.task.to_dict()},
                       args.overwrite)
    with running(out, digest):
        with RolloutEngine(task) as engine:
            start = time.perf_counter()
            rollouts = engine.simulate(excitations)
            wall = time.perf_counter() - start
        paths = write_trajectory(task, rollouts, out)
        record = {"method": "simulate", "model": task.task.model, "excitations": source,
                  **rollouts.metrics.record(0), "n_rollouts": 1, "wall_s": wall}
        write_json(out / "result.json", record)
    m = rollouts.metrics.record(0)
    print(f"{task.task.model}: {source}")
    print(f"  hand vertical velocity at T: {m['objective_mps']} m/s, feasible: {m['feasible']}"
          + (f", failure: {m['failure']}" if m["failure"] else ""))
    print(f"  wrote {args.out}/result.json, {paths['csv'].name}, {paths['mot'].name}, {paths['states'].name}, plots")
    return 0
