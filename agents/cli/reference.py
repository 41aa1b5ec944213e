"""predkin reference MODEL: the toss reference by multiple shooting on the simulator.

Reference (a) has free excitations (changing every 10 ms), reference (b), with --spline, the
32-knot spline's. The solution is a trajectory of the simulator itself, so it replays open loop.
It comes from (and goes to) the reference cache under --cache; --recompute solves again. --out
gets config.json, result.json (the run record every method writes; the solve's numbers, the cache
entry and whether it came from there in its extra), the trajectory (CSV, .mot, .sto) and plots of
joint angles, excitations and muscle lengths.
"""
from __future__ import annotations

from pathlib import Path

from agents.cli.arm import add_arm_arguments, arm_model, arm_task
from agents.cli.options import add_out_argument, add_progress_argument, default_out, progress_bar


def register(subparsers) -> None:
    p = subparsers.add_parser("reference", help="the toss references (a) and (b) by multiple shooting (cached)",
                              description=__doc__)
    add_arm_arguments(p, "shooting nodes (default 51, one per 40 ms; the excitations change every 10 ms "
                         "whatever the nodes)")
    p.add_argument("--spline", action="store_true",
                   help="reference (b), excitations in the 32-knot spline space (default: (a), free)")
    p.add_argument("--guesses", type=int, default=None, help="initial guesses (default 5)")
    p.add_argument("--extra-guesses", type=int, default=None,
                   help="most CMA-ES-seeded guesses added while the best is unconfirmed (default 5)")
    p.add_argument("--recompute", action="store_true", help="solve again instead of using the cache")
    p.add_argument("--model-error", type=float, default=None, metavar="E",
                   help="a robust reference, the worst case over the model-error set (nominal, OpenSim's "
                        "abrupt activation switch, every muscle weaker and stronger by the fraction E) "
                        "(default 0: the nominal model)")
    p.add_argument("--cache", type=Path, default=None,
                   help="reference cache folder (default: $PREDKIN_CACHE/reference, else the user cache, "
                        "~/.cache/predkin/reference)")
    add_progress_argument(p)
    add_out_argument(p, None, "runs/reference/<model>-<free|spline>")
    p.set_defaults(func=run)


def reference_settings(args, compiled):
    """ReferenceSettings of the options; ValueError for --nodes that do not split the control intervals."""
    from dataclasses import replace

    from optim.reference.settings import ReferenceSettings

    settings = ReferenceSettings(spline=args.spline)
    if args.nodes is not None:
        segments = args.nodes - 1
        if segments < 1 or compiled.n_controls % segments:
            raise ValueError(f"--nodes must be 1 + a divisor of the {compiled.n_controls} control intervals, "
                             f"got {args.nodes}")
        settings = replace(settings, block=compiled.n_controls // segments)
    if args.guesses is not None:
        settings = replace(settings, n_guesses=args.guesses)
    if args.extra_guesses is not None:
        settings = replace(settings, extra_guesses=args.extra_guesses)
    settings.validate()
    return settings


def run(args) -> int:
    from dataclasses import asdict

    from envs.records import check_output_folder, run_folder, user_cache
    from optim.result import run_config
    from optim.reference.cache import succeeded, write_reference_run
    from optim.reference.multistart import reference

    model = arm_model(args)
    kind = "spline" if args.spline else "free"
    out = check_output_folder(default_out("reference", f"{model}-{kind}") if args.out is None else args.out)
    task = arm_task(args, model, args.model_error)
    compiled = task.compile()
    settings = reference_settings(args, compiled)
    # the config write_reference_run writes too, so that the folder's digest stays the run's
    with run_folder(out, run_config(f"multiple-shooting/{kind}", compiled, asdict(settings)), args.overwrite):
        with progress_bar(not args.no_progress, f"reference ({'b' if args.spline else 'a'}) of {model}",
                          unit="stage") as bar:
            ref = reference(task, settings, args.cache or user_cache("reference"), recompute=args.recompute,
                            compiled=compiled, progress=lambda stage: bar.update(1))
        write_reference_run(out, ref)
    result, extra = ref.result, ref.result.extra
    spread, screens = extra["spread"], extra["screen_spread"]
    print(f"{result.method} on {model}: {result.objective_mps:.4f} m/s replayed "
          f"({extra['replay']['objective_method_mps']:.4f} by the method, relative error "
          f"{extra['replay']['relative_error']:.1e}), feasible {result.feasible}, {result.status}, "
          f"{extra['iterations']} iterations, {result.wall_s:.1f} s" + (" (cached)" if ref.from_cache else ""))
    print(f"guesses: {spread['n']}, screened {screens.get('worst_mps', float('nan')):.4f} to "
          f"{screens.get('best_mps', float('nan')):.4f} m/s; polished {extra['polished']}, feasible "
          f"{spread['n_feasible']}, best {spread.get('best_mps', float('nan')):.4f}, "
          f"worst {spread.get('worst_mps', float('nan')):.4f} m/s, best reached by {extra['confirmations']} "
          f"({'confirmed' if extra['confirmed'] else 'unconfirmed'}); cache {ref.path}")
    print(f"wrote {out / 'result.json'}")
    return 0 if succeeded(result) else 1
