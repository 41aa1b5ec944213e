"""The command layer: simulate and bench end to end through ``agents.cli.main``, the old spellings,
the shared flag vocabulary and the help text."""
import json
import re

import numpy as np
import pytest

from agents.cli import build_parser, main, resolve_aliases
from helpers import read_run_result  # tests/helpers.py


def test_simulate_writes_every_output(tmp_path):
    out = tmp_path / "sim"
    assert main(["simulate", "--constant", "0.2", "--out", str(out)]) == 0
    for name in ("config.json", "result.json", "trajectory.csv", "trajectory.mot", "trajectory_controls.sto",
                 "trajectory_states.sto", "trajectory_joints.png", "trajectory_excitations.png",
                 "trajectory_lengths.png"):
        assert (out / name).stat().st_size > 0, name
    result = read_run_result(out)
    assert result.method == "simulate" and result.model == "arm28" and result.n_rollouts == 1
    assert set(result.constraints) >= {"hand_anterior", "elbow_hyperextension"}
    assert result.extra == {"excitations": "constant 0.2", "failure": None} and result.status == "simulated"
    mot = (out / "trajectory.mot").read_text().splitlines()
    assert "inDegrees=yes" in mot and mot[mot.index("endheader") + 1].split("\t") == [
        "time", "r_shoulder_elev", "r_elbow_flex"]
    table = np.loadtxt(out / "trajectory.mot", skiprows=mot.index("endheader") + 2)
    assert table.shape == (201, 3) and table[0, 2] == pytest.approx(20.0)


def test_simulate_reads_its_own_controls_back(tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", "--constant", "0.3", "--model", "arm26", "--out", str(first)]) == 0
    # The .sto of excitations it wrote is a valid input, and so is a CSV.
    assert main(["simulate", "--model", "arm26", "--excitations", str(first / "trajectory_controls.sto"),
                 "--out", str(second)]) == 0
    a = json.loads((first / "result.json").read_text())
    b = json.loads((second / "result.json").read_text())
    assert a["objective_mps"] == pytest.approx(b["objective_mps"], abs=1e-9)
    csv = tmp_path / "exc.csv"
    muscles = ["TRIlong", "TRIlat", "TRImed", "BIClong", "BICshort", "BRA"]
    csv.write_text("time," + ",".join(muscles) + "\n0," + ",".join(["0.3"] * 6) + "\n2," + ",".join(["0.3"] * 6) + "\n")
    assert main(["simulate", "--model", "arm26", "--excitations", str(csv), "--out", str(tmp_path / "c")]) == 0
    c = json.loads((tmp_path / "c" / "result.json").read_text())
    assert c["objective_mps"] == pytest.approx(a["objective_mps"], abs=1e-9)


ARM26 = "time,TRIlong,TRIlat,TRImed,BIClong,BICshort,BRA"


def _rows(*rows: str) -> str:
    return ARM26 + "\n" + "".join(row + "\n" for row in rows)


@pytest.mark.parametrize("name, text, message", [
    ("bad.csv", "time,TRIlong\n0,0.1\n", r"missing \['TRIlat', 'TRImed', 'BIClong', 'BICshort', 'BRA'\]"),
    ("bad.csv", ARM26 + ",Foo\n", r"unknown \['Foo'\]"),
    ("bad.csv", ARM26 + ",BRA\n0,0,0,0,0,0,0,0\n", r"each once; missing \[\], unknown \[\], repeated \['BRA'\]"),
    ("bad.csv", "", r"bad.csv: no column header \(the file is empty\)"),
    ("bad.csv", ARM26 + "\n", "bad.csv: no data rows below the header"),
    ("bad.sto", "controls\nversion=1\nendheader\n", "bad.sto: no column header after 'endheader'"),
    ("bad.sto", "controls\nversion=1\n" + ARM26.replace(",", "\t") + "\n", "bad.sto: no 'endheader' line"),
    ("bad.csv", _rows("0,0,0,0,0,0,x", "2,0,0,0,0,0,0"), r"bad.csv, line 2: non-numeric value"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "2,0,0,nan,0,0,0"), "bad.csv, line 3: NaN or inf in column TRImed"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "2,0,0,0,0"), "bad.csv, line 3: 5 cells, the header has 7 columns"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "1,0,0,0,0,0,0", "1,0,0,0,0,0,0", "2,0,0,0,0,0,0"),
     r"time must increase strictly; 1.0 s follows 1.0 s \(data rows 2 and 3\)"),
    ("bad.csv", _rows("2,0,0,0,0,0,0", "0,0,0,0,0,0,0"), "time must increase strictly"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "1,0,0,0,0,0,0"),
     r"its times 0.0 to 1.0 s do not cover the control times 0.0 to 1.99 s of the 2.0-s task"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "2,0,0,0,0,1.5,0"),
     r"column BICshort has 1.5 at data row 2; excitations must lie in \[0, 1\]"),
])
def test_simulate_rejects_bad_excitation_files(tmp_path, capsys, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    assert main(["simulate", "--model", "arm26", "--excitations", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err) and err.startswith(f"predkin simulate: error: {path}") and err.count("\n") == 1, err
    assert not (tmp_path / "o" / "result.json").exists()


def test_evaluate_rejects_an_empty_excitation_file(tmp_path, capsys):
    (tmp_path / "empty.csv").write_text("")
    assert main(["evaluate", str(tmp_path / "empty.csv"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == f"predkin evaluate: error: {tmp_path / 'empty.csv'}: no column header (the file is empty)\n"


def test_simulate_rejects_a_missing_file_and_bad_constant(tmp_path, capsys):
    assert main(["simulate", "--excitations", str(tmp_path / "nope.csv"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["simulate", "--constant", "1.5", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == "predkin simulate: error: --constant must be in [0, 1], got 1.5\n"


def test_bench_writes_its_figures(tmp_path):
    assert main(["bench", "--batch", "4", "--repeats", "1", "--no-opensim", "--no-vector", "--out", str(tmp_path)]) == 0
    bench = json.loads((tmp_path / "bench.json").read_text())
    for key in ("engine_rollouts_per_s", "bare_rollouts_per_s", "engine_vs_bare_ratio", "env_steps_per_s",
                "opensim_rollout_s", "speedup_vs_opensim", "cores", "mujoco", "muscle", "thelen_rollouts_per_s", "rigid_rollouts_per_s",
                "compliant_vs_rigid_time_ratio", "engine_vs_bare_ratio_median", "compliant_vs_rigid_time_ratio_median"):
        assert key in bench, key
    assert np.isfinite(bench["compliant_vs_rigid_time_ratio"]) and bench["compliant_vs_rigid_time_ratio"] > 0
    # Wall-time ratios belong to the benchmark, not to a test on a shared machine: only their form.
    assert bench["engine_rollouts_per_s"] > 0 and np.isfinite(bench["engine_vs_bare_ratio"]) \
        and bench["engine_vs_bare_ratio"] > 0
    # Every ratio's sides ran interleaved, at least 3 times each, with both statistics kept.
    assert set(bench["times_s"]) == {"engine", "bare", "rigid"}
    for side in bench["times_s"].values():
        assert side["repeats"] == 3 and 0 < side["min"] <= side["median"]
    assert bench["engine_vs_bare_ratio"] == pytest.approx(bench["times_s"]["bare"]["min"] / bench["times_s"]["engine"]["min"])


@pytest.mark.slow
def test_bench_compares_the_vector_with_subproc_vec_env(tmp_path):
    """Starts SB3's SubprocVecEnv workers (each imports torch): a benchmark, run with -m slow."""
    from agents.bench_vector import bench_vector

    bench = bench_vector(batch=4, repeats=1, workers=2)
    for key in ("vector_steps_per_s", "subproc_steps_per_s", "vector_vs_subproc_ratio", "vector_vs_subproc_ratio_median",
                "learnable_vector_decisions_per_s", "learnable_subproc_decisions_per_s",
                "learnable_vector_vs_subproc_ratio", "learnable_vector_vs_subproc_ratio_median"):
        assert np.isfinite(bench[key]) and bench[key] > 0, key
    times = bench["vector_times_s"]
    assert set(times) == {"vector", "subproc", "learnable_vector", "learnable_subproc"}
    assert all(side["repeats"] == 3 and 0 < side["min"] <= side["median"] for side in times.values())
    rate = {side: bench[f"{side}_steps_per_s"] for side in ("vector", "subproc")}
    assert bench["vector_vs_subproc_ratio"] == pytest.approx(rate["vector"] / rate["subproc"])


# ---- the old spellings ---------------------------------------------------------------------------
@pytest.mark.parametrize("old, new", [
    (["static-opt", "--trials", "0"], ["report", "static-opt", "--trials", "0"]),
    (["fd-study", "--points", "3"], ["report", "fd-study", "--points", "3"]),
    (["collocate", "pendulum", "--nodes", "20"], ["report", "pendulum", "--nodes", "20"]),
    (["collocate", "hs051", "--out", "x"], ["report", "hs051", "--out", "x"]),
    (["collocate", "arm28", "--scheme", "multiple-shooting", "--out", "x"], ["reference", "arm28", "--out", "x"]),
    (["collocate", "arm28", "--scheme=multiple-shooting"], ["reference", "arm28"]),
    (["collocate", "arm26", "--spline", "--guesses", "2"], ["reference", "arm26", "--spline", "--guesses", "2"]),
])
def test_old_spellings_run_as_the_new_commands_with_a_note(old, new, capsys):
    assert resolve_aliases(old) == new
    err = capsys.readouterr().err
    assert err.startswith("predkin: '") and "is deprecated; use '" in err and err.count("\n") == 1, err


@pytest.mark.parametrize("argv", [["collocate", "arm28"], ["collocate", "arm28", "--scheme", "hermite-simpson"],
                                  ["report", "static-opt"], ["optimize", "--method", "pso"]])
def test_current_spellings_are_left_alone(argv, capsys):
    assert resolve_aliases(argv) == argv and capsys.readouterr().err == ""


def test_an_old_spelling_runs_end_to_end(tmp_path, capsys):
    old, new = tmp_path / "old", tmp_path / "new"
    assert main(["static-opt", "--criterion", "activation", "--p", "2", "--trials", "0", "--out", str(old)]) == 0
    assert "'static-opt' is deprecated; use 'report static-opt'" in capsys.readouterr().err
    assert main(["report", "static-opt", "--criterion", "activation", "--p", "2", "--trials", "0",
                 "--out", str(new)]) == 0
    config = [json.loads((folder / "config.json").read_text()) for folder in (old, new)]
    assert config[0]["command"] == config[1]["command"] == "static-opt" and config[0]["digest"] == config[1]["digest"]
    assert (old / "index.md").read_text() == (new / "index.md").read_text()
    assert main(["collocate", "hs051", "--out", str(tmp_path / "hs051")]) == 0
    assert json.loads((tmp_path / "hs051" / "result.json").read_text())["model"] == "hs051"


# ---- one flag vocabulary -------------------------------------------------------------------------
def test_lists_are_comma_separated_and_the_space_separated_spelling_still_parses(capsys):
    args = build_parser().parse_args(["report", "static-opt", "--criterion", "activation,poly", "--p", "2,3.5"])
    assert args.criterion == ["activation", "poly"] and args.p == [2.0, 3.5] and capsys.readouterr().err == ""
    args = build_parser().parse_args(["report", "static-opt", "--p", "2", "3"])
    assert args.p == [2.0, 3.0]
    assert capsys.readouterr().err == "predkin: '--p 2 3' is deprecated; use '--p 2,3'\n"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "--seeds", "0,x"])
    assert "expected comma-separated int values, got '0,x'" in capsys.readouterr().err


def test_compare_seeds_are_a_list_and_a_lone_number_is_one_seed(tmp_path, monkeypatch, capsys):
    seen = []

    def compare(options):
        seen.append(options)
        table = tmp_path / "table.md"
        table.write_text("table\n")
        return {"files": {"table_md": str(table)}, "failed": {}}

    monkeypatch.setattr("agents.compare.compare", compare)
    for seeds, expected in (("5", (5,)), ("0,2,5", (0, 2, 5)), ("4,", (4,))):
        assert main(["compare", "--seeds", seeds, "--methods", "cmaes,slsqp", "--no-opensim",
                     "--out", str(tmp_path / "out")]) == 0
        assert seen[-1].seeds_of("cmaes") == expected and seen[-1].seeds_of("slsqp") == (0,)
    assert "deprecated" not in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["compare", "--seeds", "0,x", "--out", str(tmp_path / "out")])
    assert "argument --seeds: expected comma-separated int values, got '0,x'" in capsys.readouterr().err
    assert main(["compare", "--methods", "cmaes", "--out", str(tmp_path / "out")]) == 0
    assert seen[-1].seeds is None and seen[-1].seeds_of("cmaes") == (0, 1, 2, 3, 4)  # the full budget's


@pytest.mark.parametrize("command", ["reference", "collocate"])
def test_reference_and_collocate_take_gravity_and_the_hand_load(command):
    from agents.cli.arm import arm_task
    from envs.mjcf import HandLoad
    from envs.task import TossTask

    args = build_parser().parse_args([command, "arm26", "--gravity", "1.62", "--load", "mass", "--load-mass", "0.5"])
    task = arm_task(args, "arm26")
    assert task.gravity == (0.0, -1.62, 0.0) and task.hand_load == HandLoad("mass", mass=0.5)
    assert arm_task(build_parser().parse_args([command]), "arm28") == TossTask()  # the cache keys of earlier runs


def test_train_takes_the_model_or_a_gymnasium_id(monkeypatch, capsys):
    from types import SimpleNamespace

    seen = []
    result = SimpleNamespace(method="ppo", model="arm26", objective_mps=1.0, feasible=True, n_rollouts=1, wall_s=1.0)
    monkeypatch.setattr("agents.train.train", lambda options: seen.append(options.env) or result)
    for flags, env in (([], "Arm28Toss-v0"), (["--model", "arm26"], "Arm26Toss-v0"), (["--env", "Custom-v1"], "Custom-v1")):
        assert main(["train", "--algo", "ppo", *flags]) == 0
        assert seen[-1] == env
    with pytest.raises(SystemExit):
        main(["train", "--algo", "ppo", "--model", "arm26", "--env", "Arm26Toss-v0"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_a_required_out_defaults_to_the_run_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["optimize", "--method", "pso", "--popsize", "4", "--max-rollouts", "8", "--muscle", "rigid",
                 "--no-progress"]) == 0
    assert json.loads((tmp_path / "runs" / "optimize" / "pso" / "result.json").read_text())["n_rollouts"] == 8
    assert main(["report", "hs051"]) == 0
    assert (tmp_path / "runs" / "report" / "hs051" / "result.json").is_file()


# ---- help ----------------------------------------------------------------------------------------
def _subcommands(parser, names=()):
    """(names, parser) of every subcommand below ``parser``, nested ones (report's) included."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*names, name), sub
                yield from _subcommands(sub, (*names, name))


def test_every_help_is_written_for_the_terminal():
    """No Sphinx or reStructuredText markup in any --help, and every command says what it does."""
    markup = re.compile(r"``|:(func|data|class|mod|meth|attr):")
    commands = dict(_subcommands(build_parser()))
    assert {("reference",), ("collocate",), ("report", "pendulum"), ("report", "hs051"), ("report", "moco"),
            ("report", "static-opt"), ("report", "fd-study")} <= set(commands)
    for names, parser in commands.items():
        text = parser.format_help()
        assert not markup.search(text), (names, markup.search(text).group())
        assert "LIST [LIST" not in text, names  # a list is one comma-separated value
        assert parser.description and len(parser.description) > 20, names
