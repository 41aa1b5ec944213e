"""predkin collocate MODEL: direct collocation of the arm's MuJoCo dynamics, replayed open loop.

Trapezoid (default) or Hermite-Simpson collocation of MuJoCo's continuous dynamics with free
excitations, then the open-loop replay of its excitations in the simulator. Not a reference: it
shows why the references are made by multiple shooting (predkin reference). --out gets
config.json, result.json (the run record every method writes, of the replay; the collocation's own
numbers in its extra), the replay's trajectory and plots, and collocation_vs_replay.png. Success:
IPOPT ended at a point that meets its own constraints, whatever the replay gives.
"""
from __future__ import annotations

from agents.cli.arm import add_arm_arguments, arm_model, arm_task
from agents.cli.options import add_out_argument, add_progress_argument, default_out, progress_bar

SCHEMES = ("trapezoid", "hermite-simpson")
REFERENCE_SCHEME = "multiple-shooting"
"""The scheme of earlier releases that made the references: now predkin reference."""
REFERENCE_FLAGS = ("--spline", "--guesses", "--extra-guesses", "--recompute", "--cache", "--model-error")
"""Options of an old 'collocate arm28' call that only a reference takes."""


def register(subparsers) -> None:
    p = subparsers.add_parser("collocate", help="direct collocation of the arm's MuJoCo dynamics, replayed open loop",
                              description=__doc__)
    add_arm_arguments(p, "collocation nodes (default 201)")
    p.add_argument("--scheme", choices=(*SCHEMES, "report"), default=SCHEMES[0],
                   help="trapezoid (default) or hermite-simpson")
    add_progress_argument(p)
    add_out_argument(p, None, "runs/collocate/<model>-<scheme>")
    p.set_defaults(func=run)


def reference_alias(rest: list[str]) -> list[str] | None:
    """The 'reference' call an old 'collocate arm28 ...' (``rest``: what follows 'collocate') was:
    one with --scheme multiple-shooting, or with no scheme and an option only a reference takes;
    else None."""
    scheme, kept, tokens = None, [], iter(rest)
    for token in tokens:
        if token == "--scheme":
            scheme = next(tokens, None)
            kept += ["--scheme", scheme] if scheme != REFERENCE_SCHEME else []
        elif token.startswith("--scheme="):
            scheme = token.partition("=")[2]
            kept += [token] if scheme != REFERENCE_SCHEME else []
        else:
            kept.append(token)
    flagged = any(token.partition("=")[0] in REFERENCE_FLAGS for token in rest)
    if scheme == REFERENCE_SCHEME or (scheme is None and flagged):
        return ["reference", *kept]
    return None


def run(args) -> int:
    from envs.records import check_output_folder, run_folder
    from optim.arm_collocation import DEFAULT_NODES, MAX_ITER, collocate_toss, collocation_config

    model = arm_model(args)
    if args.scheme == "report":
        raise ValueError(f"{model}: --scheme report is the pendulum's formulation (predkin report pendulum); "
                         "choose trapezoid or hermite-simpson")
    out = check_output_folder(default_out("collocate", f"{model}-{args.scheme}") if args.out is None else args.out)
    compiled = arm_task(args, model).compile()
    nodes = DEFAULT_NODES if args.nodes is None else args.nodes
    with run_folder(out, collocation_config(compiled, nodes, args.scheme), args.overwrite):
        with progress_bar(not args.no_progress, f"collocation of {model}", MAX_ITER, "iteration") as bar:
            result = collocate_toss(compiled, out, nodes, args.scheme, progress=lambda k: bar.update(k - bar.n))
    extra, replay = result.extra, result.extra["replay"]
    print(f"{result.method} on {model}, {nodes} nodes: {extra['objective_collocation_mps']:.4f} m/s by its own "
          f"defects ({extra['ipopt_status_name']}, {extra['iterations']} iterations, {result.wall_s:.1f} s); "
          f"replayed open loop {replay['objective_replayed_mps']:.4f} m/s (relative error {replay['relative_error']:.1e}, "
          f"feasible {replay['feasible']}, joint angles off by up to {replay['max_angle_drift_rad']:.2f} rad)")
    print(f"wrote {out / 'result.json'}")
    return 0 if extra["success"] else 1
