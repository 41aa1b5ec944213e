"""The arm toss options that predkin reference and predkin collocate share: the model (as MODEL
or --model), the movement time, gravity and the hand's load (the task options' own,
``agents.cli.options.add_gravity_load_arguments``) and the task's muscle, start and margins."""
from __future__ import annotations

import numpy as np

from agents.cli.options import add_gravity_load_arguments, gravity_and_load
from envs.mjcf import MUSCLE_MODELS

ARMS = ("arm28", "arm26")


def add_arm_arguments(parser, nodes_help: str) -> None:
    parser.add_argument("model", nargs="?", default=None, metavar="{" + ",".join(ARMS) + "}",
                        help="arm model (default arm28; also --model)")
    parser.add_argument("--model", dest="model_option", default=None, metavar="MODEL", help="the same as MODEL")
    parser.add_argument("--duration", type=float, default=None, help="movement time T in s (default 2)")
    parser.add_argument("--nodes", type=int, default=None, help=nodes_help)
    add_gravity_load_arguments(parser)
    parser.add_argument("--muscle", choices=MUSCLE_MODELS, default=None,
                        help="muscle model, thelen (compliant, OpenSim's) or rigid (default: the task's)")
    parser.add_argument("--start-activation", type=float, default=None, metavar="A",
                        help="every muscle's start activation (default: the static-pose activations)")
    parser.add_argument("--angle-margin", type=float, default=None, metavar="DEG",
                        help="safety margin of every angle constraint, deg (default 0)")
    parser.add_argument("--position-margin", type=float, default=None, metavar="M",
                        help="safety margin of the hand-anterior constraint, m (default 0)")


def arm_model(args) -> str:
    """The model named by MODEL or --model (the same if both); ValueError for another."""
    if args.model is not None and args.model_option is not None and args.model != args.model_option:
        raise ValueError(f"MODEL {args.model} and --model {args.model_option} disagree")
    model = args.model or args.model_option or "arm28"
    if model not in ARMS:
        raise ValueError(f"unknown model {model!r}; choose from {', '.join(ARMS)}")
    return model


def arm_task(args, model: str, model_error: float | None = None):
    """The TossTask of the arm options (unset ones: the task's defaults)."""
    from envs.task import TossTask

    angle_margin = None if args.angle_margin is None else float(np.radians(args.angle_margin))
    given = {"muscle": args.muscle, "start_activation": args.start_activation, "angle_margin": angle_margin,
             "position_margin": args.position_margin, "model_error": model_error}
    return TossTask(model=model, duration=2.0 if args.duration is None else args.duration, **gravity_and_load(args),
                    **{k: v for k, v in given.items() if v is not None})
