"""The flags several commands share, in one vocabulary.

- ``--model``: the arm (or study) model, everywhere a model is chosen.
- Lists are comma-separated (``--seeds 0,1,2``, ``--cases static,const:0.2``); the space-separated
  spelling of earlier releases still parses, with a deprecation note.
- ``--out``: the output folder; where a command used to require it, it defaults to
  ``runs/<command>/<name>`` under the working directory (:func:`default_out`).
- ``--no-progress``: no progress bar on commands that run longer than a few seconds.
- ``--ray``, ``--ray-address ADDRESS``, ``--unit-cpus N``: a study's independent units as Ray
  tasks (:func:`add_fanout_arguments`, ``envs.fanout``).
- The task options (:func:`add_task_arguments`; gravity and the hand's load alone:
  :func:`add_gravity_load_arguments`) and their :class:`envs.task.TossTask`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from envs.mjcf import LOAD_KINDS, MUSCLE_MODELS, HandLoad
from envs.models import MODELS

RUNS = Path("runs")
"""Where the default output folders go, under the working directory."""


def deprecated(old: str, new: str) -> None:
    """The one-line note an old spelling prints to stderr before it runs as ``new``."""
    print(f"predkin: '{old}' is deprecated; use '{new}'", file=sys.stderr)


def comma_list(kind=str):
    """An argparse type: 'a,b,c' -> [kind(a), kind(b), kind(c)] (blank items dropped)."""
    def parse(text: str) -> list:
        items = [item.strip() for item in text.split(",") if item.strip()]
        try:
            return [kind(item) for item in items]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {kind.__name__} values, got {text!r}") from None
    return parse


class CommaList(argparse.Action):
    """A comma-separated list option that still takes the space-separated spelling of earlier
    releases (``--p 2 3``), with a deprecation note."""

    def __init__(self, option_strings, dest, kind=str, **kwargs):
        self.parse = comma_list(kind)
        super().__init__(option_strings, dest, nargs="+", **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        if len(values) > 1:
            deprecated(f"{option_string} {' '.join(values)}", f"{option_string} {','.join(values)}")
        try:
            setattr(namespace, self.dest, [item for value in values for item in self.parse(value)])
        except argparse.ArgumentTypeError as err:
            raise argparse.ArgumentError(self, str(err)) from None


def add_list_argument(parser, flag: str, kind=str, **kwargs) -> None:
    """``flag`` as a comma-separated list of ``kind`` (:class:`CommaList`); show it with a parser
    whose formatter is :class:`HelpFormatter` or :class:`RawDescriptionHelpFormatter`."""
    parser.add_argument(flag, action=CommaList, kind=kind, metavar=kwargs.pop("metavar", "LIST"), **kwargs)


class _ListMetavar:
    """Shows a :class:`CommaList` option as one LIST, its documented spelling, not LIST [LIST ...]."""

    def _format_args(self, action, default_metavar):
        if isinstance(action, CommaList):
            return self._metavar_formatter(action, default_metavar)(1)[0]
        return super()._format_args(action, default_metavar)


class HelpFormatter(_ListMetavar, argparse.HelpFormatter):
    pass


class RawDescriptionHelpFormatter(_ListMetavar, argparse.RawDescriptionHelpFormatter):
    pass


def add_out_argument(parser, default: str | None, shown: str | None = None) -> None:
    """``--out`` and ``--overwrite``; ``default`` None: the command resolves it (:func:`default_out`)
    and the help shows ``shown``."""
    parser.add_argument("--out", default=default, help=f"output folder (default {default or shown})")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the run that --out holds (a folder holding another run is refused without it)")


def default_out(command: str, name: str) -> Path:
    """``runs/<command>/<name>``: the output folder of a run that names none."""
    return RUNS / command / name


def add_progress_argument(parser) -> None:
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def progress_bar(enabled: bool, description: str, total: int | None = None, unit: str = "it"):
    """The tqdm bar the commands show on stderr (the one ``optimize`` and ``train`` show)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit=unit, disable=not enabled, leave=False)


def add_fanout_arguments(parser, units: str) -> None:
    """``--ray``, ``--ray-address`` and ``--unit-cpus``: run the study's ``units`` (e.g. 'conditions')
    as Ray tasks; without them, one after another in this process (:func:`fanout_executor`)."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--ray", action="store_true",
                       help=f"run the {units} as tasks on a local Ray instance over this machine's cores "
                            "(needs predkin[ray])")
    group.add_argument("--ray-address", default=None, metavar="ADDRESS",
                       help=f"run the {units} on the Ray cluster at ADDRESS (auto, HOST:PORT or ray://HOST:PORT); "
                            "--out and the cache must be on a file system every node reaches")
    parser.add_argument("--unit-cpus", type=int, default=None, metavar="N",
                        help="CPUs of each Ray task, its MuJoCo threads and parallel reference guesses (default 1)")


def fanout_executor(args):
    """The ``envs.fanout`` executor of :func:`add_fanout_arguments`'s options (a context manager)."""
    from envs.fanout import executor

    return executor(ray=args.ray, address=args.ray_address, cpus=args.unit_cpus)


def study_options(args: argparse.Namespace) -> dict:
    """What of a study command's parsed options is its identity (its run folder's config):
    every option but where it is written and how the command is dispatched."""
    left_out = ("func", "out", "overwrite", "command", "command_name", "study", "no_progress", "ray", "ray_address",
                "unit_cpus")
    return {k: str(v) if isinstance(v, Path) else v for k, v in sorted(vars(args).items()) if k not in left_out}


def add_task_arguments(parser) -> None:
    """Options that define the task (shared by every command that builds one)."""
    parser.add_argument("--model", choices=sorted(MODELS), default="arm28", help="arm model (default arm28)")
    add_gravity_load_arguments(parser)
    add_muscle_argument(parser)
    add_start_arguments(parser)


def add_gravity_load_arguments(parser) -> None:
    """Gravity and the hand's load (TossTask's gravity and hand_load; :func:`gravity_and_load`)."""
    parser.add_argument("--gravity", type=float, default=None,
                        help="gravity magnitude in m/s^2, downward (default Earth's 9.80665)")
    parser.add_argument("--load", choices=LOAD_KINDS, default="none", help="load at the hand (default none)")
    parser.add_argument("--load-mass", type=float, default=0.0, help="load mass in kg (mass, ball, free_weight, inertial)")
    parser.add_argument("--load-radius", type=float, default=0.0, help="ball radius in m")
    parser.add_argument("--load-force", type=float, default=0.0, help="constant_force in N (downward)")
    parser.add_argument("--load-stiffness", type=float, default=0.0, help="spring stiffness in N/m (vertical)")
    parser.add_argument("--load-damping", type=float, default=0.0, help="damper coefficient in N s/m (vertical)")


def gravity_and_load(args) -> dict:
    """TossTask keyword arguments (gravity, hand_load) from :func:`add_gravity_load_arguments`'s options."""
    load = HandLoad(kind=args.load, mass=args.load_mass, radius=args.load_radius, force=args.load_force,
                    stiffness=args.load_stiffness, damping=args.load_damping)
    return {"gravity": None if args.gravity is None else (0.0, -args.gravity, 0.0), "hand_load": load}


def add_start_arguments(parser) -> None:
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


def add_muscle_argument(parser) -> None:
    """``--muscle`` (default: the task's own muscle model)."""
    from envs.task import TossTask

    default = TossTask.muscle
    parser.add_argument("--muscle", choices=MUSCLE_MODELS, default=default,
                        help=f"muscle model: thelen (OpenSim's Thelen 2003, compliant tendon) or rigid "
                             f"(MuJoCo's muscle, rigid tendon) (default {default})")


def task_from_args(args):
    """The TossTask of :func:`add_task_arguments`'s options."""
    from envs.task import TossTask

    return TossTask(model=args.model, muscle=args.muscle, **gravity_and_load(args), **start_options(args))
