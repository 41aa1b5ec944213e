"""predkin report STUDY: the report's reproductions, one subcommand each.

  pendulum   the pendulum swing-up by direct collocation (section 4.4, Figures 16 to 19)
  hs051      the IPOPT test problem HS051 (Appendix A)
  moco       the pendulum by OpenSim Moco and by ours side by side, with both times (needs opensim)
  static-opt the static-optimization study (Appendix B, Table 1, Figures 21 to 29)
  fd-study   the finite-difference noise of the toss objective (Figures 10, 11)
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from agents.cli.options import HelpFormatter, add_list_argument, add_out_argument, default_out, study_options

ALIASES = ("static-opt", "fd-study", "pendulum", "hs051")
"""Studies that were commands of their own ('predkin static-opt', 'predkin collocate pendulum')."""


def register(subparsers) -> None:
    p = subparsers.add_parser("report", help="the report's reproductions: pendulum, hs051, moco, static-opt, fd-study",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    studies = p.add_subparsers(dest="study", required=True, metavar="STUDY")
    for register_study in (_register_pendulum, _register_hs051, _register_moco, _register_static_opt,
                           _register_fd_study):
        register_study(studies)


def _study_out(args, name: str) -> Path:
    from envs.records import check_output_folder

    return check_output_folder(default_out("report", name) if args.out is None else args.out)


# ---- pendulum ------------------------------------------------------------------------------------
def _register_pendulum(studies) -> None:
    p = studies.add_parser("pendulum", help="the pendulum swing-up by direct collocation (report 4.4)",
                           description="The report's pendulum, from hanging to inverted at rest in T, by direct "
                                       "collocation with IPOPT; result.json and pendulum.png (angle and torque "
                                       "against time, like Figures 18 and 19) into --out.")
    p.add_argument("--duration", type=float, default=1.0, help="movement time T in s (default 1)")
    p.add_argument("--nodes", type=int, default=100, help="collocation nodes N (default 100)")
    p.add_argument("--scheme", choices=("report", "trapezoid", "hermite-simpson"), default="report",
                   help="report: the report's three-point formulation (default); trapezoid or hermite-simpson")
    p.add_argument("--derivatives", choices=("analytic", "numeric", "both"), default="both",
                   help="analytic, numeric (MuJoCo), or both overlaid (default both)")
    add_out_argument(p, "runs/report/pendulum")
    p.set_defaults(func=run_pendulum, command_name="report pendulum")


def run_pendulum(args) -> int:
    from envs.records import run_folder
    from optim.pendulum import DERIVATIVES, REPORT_SECONDS, pendulum_runs
    from optim.result import problem_config

    out = _study_out(args, "pendulum")
    modes = DERIVATIVES if args.derivatives == "both" else (args.derivatives,)
    config = problem_config("pendulum", {"duration": args.duration, "nodes": args.nodes, "scheme": args.scheme,
                                         "derivatives": list(modes)})
    with run_folder(out, config, args.overwrite):
        runs, result = pendulum_runs(out, args.duration, args.nodes, args.scheme, modes)
    for run in runs:
        print(f"{run.method}: {run.wall_s:.4f} s, {run.n_iter} iterations, {run.status_name}, "
              f"cost {run.objective:.6g}")
    print(f"report: analytic {REPORT_SECONDS['analytic']} s, OpenSim-numeric {REPORT_SECONDS['numeric (OpenSim)']} s")
    print(f"wrote {out / 'result.json'}")
    return 0 if result.extra["success"] else 1


# ---- hs051 ---------------------------------------------------------------------------------------
def _register_hs051(studies) -> None:
    p = studies.add_parser("hs051", help="the IPOPT test problem HS051 (report Appendix A)",
                           description="HS051 from the report's start with the report's IPOPT options; "
                                       "result.json into --out.")
    add_out_argument(p, "runs/report/hs051")
    p.set_defaults(func=run_hs051, command_name="report hs051")


def run_hs051(args) -> int:
    from envs.records import run_folder
    from optim.hs051 import REPORT_ITERATIONS, hs051_result, solve_hs051
    from optim.result import problem_config, write_run

    out = _study_out(args, "hs051")
    with run_folder(out, problem_config("hs051", {}), args.overwrite):
        result = hs051_result(solve_hs051())
        write_run(out, result)
    extra = result.extra
    print(f"HS051: {extra['ipopt_status_name']}, {extra['iterations']} iterations (report: {REPORT_ITERATIONS}), "
          f"f = {extra['objective']:.3e}")
    print(f"wrote {out / 'result.json'}")
    return 0 if extra["success"] else 1


# ---- moco ----------------------------------------------------------------------------------------
def _register_moco(studies) -> None:
    p = studies.add_parser("moco", formatter_class=HelpFormatter, help="the pendulum by OpenSim Moco and by ours, side by side (needs opensim)",
                           description="The report's pendulum solved by OpenSim Moco (its Hermite-Simpson "
                                       "transcription) and by ours (the report's formulation and "
                                       "Hermite-Simpson) in one process: times, costs and the largest gaps to "
                                       "Moco's solution, printed and written to summary.json in --out.")
    p.add_argument("--nodes", type=int, default=100, help="nodes N, N - 1 mesh intervals (default 100)")
    add_list_argument(p, "--durations", float, default=[1.0, 3.0],
                      help="movement times T in s, comma-separated (default 1,3)")
    add_out_argument(p, "runs/report/moco")
    p.set_defaults(func=run_moco, command_name="report moco")


def run_moco(args) -> int:
    from envs.records import machine_info, study_folder, write_json
    from optim.moco_pendulum import compare, import_opensim

    try:
        import_opensim()  # before the folder is opened
    except RuntimeError as err:
        raise ValueError(str(err)) from None
    out = _study_out(args, "moco")
    with study_folder(out, "report moco", study_options(args), args.overwrite):
        rows = compare(tuple(args.durations), args.nodes)
        ok = all(row["moco_success"] and row["report"]["success"] and row["hermite-simpson"]["success"] for row in rows)
        write_json(out / "summary.json", {"rows": rows, "success": ok, "machine": machine_info()})
    for row in rows:
        print(f"T = {row['duration']:g} s, N = {row['nodes']}: Moco {row['moco_s']:.3f} s "
              f"({row['moco_status']}, cost {row['moco_cost']:.4f})")
        for scheme in ("report", "hermite-simpson"):
            ours = row[scheme]
            print(f"  ours ({scheme}): {ours['wall_s']:.4f} s, cost {ours['cost']:.4f}; gaps to Moco: "
                  f"angle {ours['max_angle_gap_rad']:.2e} rad, torque {ours['max_torque_gap_Nm']:.2e} N m")
    print(f"wrote {out / 'summary.json'}")
    return 0 if ok else 1


# ---- static-opt ----------------------------------------------------------------------------------
def _register_static_opt(studies) -> None:
    from optim.static import CRITERIA
    from optim.static_study import P_VALUES, STUDY_MODELS

    p = studies.add_parser(
        "static-opt", formatter_class=HelpFormatter, help="the static-optimization study (report Appendix B)",
        description="Static optimization: every criterion at every exponent p with IPOPT's status, the global "
                    "check from random starts, the muscle discretization of Table 1; tables (CSV, Markdown), "
                    "plots like Figures 21 to 29 and index.md into --out.")
    p.add_argument("--model", choices=sorted(STUDY_MODELS), default="leg", help="model (default leg)")
    add_list_argument(p, "--criterion", default=list(CRITERIA),
                      help=f"criteria, comma-separated, of {','.join(CRITERIA)} (default all)")
    add_list_argument(p, "--p", float, default=list(P_VALUES),
                      help="exponents, comma-separated (default 2, 3 and 5 log-spaced from 5 to 50)")
    p.add_argument("--trials", type=int, default=100,
                   help="random initial guesses per converged case; 0 skips the global check (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random initial guesses (default 0)")
    add_out_argument(p, None, "runs/report/static-opt-<model>")
    p.set_defaults(func=run_static_opt, command_name="report static-opt")


def run_static_opt(args) -> int:
    import time

    from envs.records import study_folder
    from optim.static import CRITERIA
    from optim.static_study import TABLE1_TOLERANCE_N, static_study

    unknown = [name for name in args.criterion if name not in CRITERIA]
    if unknown:
        raise ValueError(f"unknown criteria {unknown}; choose from {', '.join(CRITERIA)}")
    out = _study_out(args, f"static-opt-{args.model}")
    if args.trials < 0:
        raise ValueError(f"--trials must be >= 0, got {args.trials}")
    start = time.perf_counter()
    with study_folder(out, "static-opt", study_options(args), args.overwrite):
        model, study, columns = static_study(out, args.model, args.criterion, args.p, args.trials, args.seed)
        print(f"\nstatic optimization of {model.name} ({model.n_muscles} muscles)")
        print(f"{'case':26s} {'IPOPT status':28s} {'iter':>5s} {'|F-F_opt| N':>11s} {'trials ok':>9s} "
              f"{'spread N':>9s}")
        for c in study.cases:
            trials_ok = "" if c.check is None else f"{len(c.check.forces)}/{sum(c.check.statuses.values())}"
            spread = "" if c.check is None else f"{c.check.spread_n:.3g}"
            print(f"{c.label:26s} {c.result.ipopt.status_name:28s} {c.result.ipopt.n_iter:5d} "
                  f"{c.optimum_gap_n:11.3g} {trials_ok:>9s} {spread:>9s}")
        for col in columns:
            verdict = "match" if col.deviation_n <= TABLE1_TOLERANCE_N else "MISMATCH"
            print(f"Table 1 {col.label:22s} max |ours-report| = {col.deviation_n:.2f} N  {verdict}")
        print(f"wrote {out} in {time.perf_counter() - start:.1f} s")
    return 0


# ---- fd-study ------------------------------------------------------------------------------------
def _register_fd_study(studies) -> None:
    from optim.fd_study import INTEGRATORS, TIMESTEPS

    p = studies.add_parser(
        "fd-study", formatter_class=HelpFormatter, help="finite-difference noise of the toss objective (report Figures 10, 11)",
        description="How noisy are finite-difference gradients of the toss? For each integrator and timestep: "
                    "the hand velocity against one perturbed knot (Figures 10 and 11), and the forward-difference "
                    "slope for steps from 1e-10 to 1e-1 against numdifftools' adaptive derivative. Writes "
                    "fd_study.csv, fd_summary.json, fig10_sweep.png, fig11_zoom.png and fd_error.png into --out.")
    p.add_argument("--model", choices=("arm28", "arm26"), default="arm28", help="arm model (default arm28)")
    p.add_argument("--params", default=None, metavar="RESULT_JSON",
                   help="base point: a run's result.json (default: every knot 0.3)")
    p.add_argument("--muscle", default="TRIlong", help="muscle whose knot is perturbed (default TRIlong)")
    p.add_argument("--knot", type=int, default=3,
                   help="free knot k = 1 .. K-1, at t = k T / (K - 1) (default 3: 1.5 s)")
    p.add_argument("--span", type=float, default=0.02, help="largest perturbation of Figure 10 (default 0.02)")
    p.add_argument("--points", type=int, default=41, help="perturbations per curve (default 41)")
    add_list_argument(p, "--integrators", default=list(INTEGRATORS),
                      help=f"integrators, comma-separated (default {','.join(INTEGRATORS)})")
    add_list_argument(p, "--timesteps", float, default=list(TIMESTEPS),
                      help=f"physics timesteps in s, comma-separated (default {','.join(f'{t:g}' for t in TIMESTEPS)})")
    add_out_argument(p, None, "runs/report/fd-study-<model>")
    p.set_defaults(func=run_fd_study, command_name="report fd-study")


def run_fd_study(args) -> int:
    from envs.records import study_folder
    from optim.fd_study import fd_study

    out = _study_out(args, f"fd-study-{args.model}")
    params = None
    if args.params is not None:
        path = Path(args.params)
        if not path.exists():
            raise FileNotFoundError(f"--params {path} does not exist")
        params = json.loads(path.read_text()).get("params")
        if params is None:
            raise ValueError(f"{path} has no 'params'")
    with study_folder(out, "fd-study", study_options(args), args.overwrite):
        fd_study(out, params, args.muscle, args.knot, args.span, args.points, tuple(args.integrators),
                 tuple(args.timesteps), args.model, log=print)
        print(f"wrote {out}/fd_study.csv, fd_summary.json, fig10_sweep.png, fig11_zoom.png, fd_error.png")
    return 0
