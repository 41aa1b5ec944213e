"""``predkin``: one console command, one subcommand per job.

Each entry of COMMANDS names a module with ``register(subparsers)``; that function adds its
subparser and sets ``func`` to the callable that runs it (``func(args) -> int``). The modules are
imported to build the parser, so they keep heavy imports (torch, opensim) inside ``func``.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import sys

COMMANDS = (
    "envs.simulate_cli",
    "agents.bench_cli",
    "optim.collocate_cli",
    "optim.static_study",
    "agents.train",
    "agents.evaluate",
    "envs.validate_opensim",
    "optim.optimize_cli",
    "optim.fd_study",
    "agents.render_cli",
    "agents.compare",
    "optim.sweep",
    "agents.attribution_cli",
    "agents.osim_cli",
)


def version() -> str:
    """The installed distribution's version."""
    return importlib.metadata.version("predkin")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="predkin",
        description="Predictive kinematics of the Arm28 ball toss: simulate, optimize, learn, compare.",
    )
    parser.add_argument("--version", action="version", version=f"predkin {version()}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module_name in COMMANDS:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        # Bad input: one clear line, no traceback, non-zero exit, no empty output folder left.
        from envs.records import remove_empty_created

        remove_empty_created()
        print(f"predkin {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
