"""Run folders as transactions (``envs.records``): one run per folder, atomic files, a status that
says whether the results are final, and resumes that continue only their own checkpoint."""
import json
import os
import random
import signal
import subprocess
import sys
import time

import pytest

from agents.cli import main as predkin
from envs.records import (atomic_write, check_output_folder, config_digest, finish_run, interrupt_run,
                          require_complete, run_status, start_run, write_json)

CONFIG = {"method": "m", "task": {"model": "arm28"}, "options": {"seed": 0}, "machine": {"cores": 2}}
OTHER = {**CONFIG, "options": {"seed": 7}}
# A 2-s Arm28 toss with MuJoCo's rigid muscle: the cheapest real optimize run.
OPTIMIZE = ["optimize", "--method", "cmaes", "--popsize", "4", "--max-rollouts", "48", "--muscle", "rigid",
            "--no-progress"]


def test_the_digest_ignores_the_machine_and_follows_the_run():
    assert config_digest(CONFIG) == config_digest({**CONFIG, "machine": {"cores": 64}})
    assert config_digest(CONFIG) != config_digest(OTHER)


def test_a_folder_holding_another_run_is_refused_unless_overwritten(tmp_path):
    digest = start_run(tmp_path / "run", CONFIG)
    assert run_status(tmp_path / "run") == {"status": "running", "digest": digest, "pid": os.getpid(), "error": None}
    (tmp_path / "run" / "result.json").write_text("{}")
    with pytest.raises(ValueError, match=r"holds another run \(config digest [0-9a-f]{16}; this run's is "
                                         r"[0-9a-f]{16}\); pass --overwrite"):
        start_run(tmp_path / "run", OTHER)
    assert (tmp_path / "run" / "result.json").exists()  # the refused run touched nothing
    start_run(tmp_path / "run", OTHER, overwrite=True)
    assert not (tmp_path / "run" / "result.json").exists()
    assert json.loads((tmp_path / "run" / "config.json").read_text())["options"] == {"seed": 7}


def test_the_same_run_starts_again_without_its_old_results(tmp_path):
    digest = start_run(tmp_path, CONFIG)
    (tmp_path / "result.json").write_text("{}")
    finish_run(tmp_path, digest)
    assert start_run(tmp_path, CONFIG) == digest
    assert not (tmp_path / "result.json").exists() and run_status(tmp_path)["status"] == "running"


def test_a_folder_that_is_not_a_run_is_never_cleared(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds files but no config.json, so it is not a predkin run folder"):
        start_run(tmp_path, CONFIG, overwrite=True)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_status_says_whether_results_are_final(tmp_path):
    digest = start_run(tmp_path, CONFIG)
    with pytest.raises(ValueError, match=r"status is 'running', so its results are not final; --resume it"):
        require_complete(tmp_path)
    interrupt_run(tmp_path, digest, KeyboardInterrupt("stopped"))
    with pytest.raises(ValueError, match=r"status is 'interrupted' \(KeyboardInterrupt: stopped\)"):
        require_complete(tmp_path)
    finish_run(tmp_path, digest)
    require_complete(tmp_path)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = write_json(tmp_path / "result.json", {"v": 1})

    def half_then_fail(tmp):
        tmp.write_text('{"v": ')
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_fail)
    assert json.loads(path.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]


def test_an_unusable_output_folder_is_named(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="--out is empty"):
        check_output_folder("")
    with pytest.raises(ValueError, match=f"--out {tmp_path / 'file'} is a file, not a folder"):
        check_output_folder(tmp_path / "file")
    with pytest.raises(ValueError, match=f"lies under the file {tmp_path / 'file'}"):
        check_output_folder(tmp_path / "file" / "run")
    with pytest.raises(ValueError, match="--out /proc/predkin-run cannot be written"):
        check_output_folder("/proc/predkin-run")


def test_optimize_refuses_to_mix_two_runs_in_one_folder(tmp_path, capsys):
    out = str(tmp_path / "D")
    assert predkin([*OPTIMIZE, "--max-rollouts", "8", "--seed", "0", "--out", out]) == 0
    first = json.loads((tmp_path / "D" / "result.json").read_text())
    capsys.readouterr()
    again = [*OPTIMIZE, "--max-rollouts", "8", "--seed", "7", "--gravity", "1.62", "--out", out]
    assert predkin(again) == 2
    assert f"--out {out} holds another run" in capsys.readouterr().err
    assert json.loads((tmp_path / "D" / "result.json").read_text()) == first
    assert predkin([*again, "--overwrite"]) == 0
    second = json.loads((tmp_path / "D" / "result.json").read_text())
    config = json.loads((tmp_path / "D" / "config.json").read_text())
    assert second["seed"] == 7 and config["task"]["gravity"] == [0.0, -1.62, 0.0] and second["params"] != first["params"]
    assert run_status(tmp_path / "D")["status"] == "complete"


def test_collocate_refuses_to_mix_two_runs_in_one_folder(tmp_path, capsys):
    """``report`` opens its folder like every run command: the same problem again replaces its
    own run, another problem is refused until --overwrite, and the folder's config digest is the
    one its status holds (an arm reference's config is the one evaluate reads)."""
    out = str(tmp_path / "D")
    assert predkin(["report", "hs051", "--out", out]) == 0
    assert predkin(["report", "hs051", "--out", out]) == 0
    first = json.loads((tmp_path / "D" / "result.json").read_text())
    capsys.readouterr()
    pendulum = ["report", "pendulum", "--nodes", "20", "--derivatives", "analytic", "--out", out]
    assert predkin(pendulum) == 2
    assert f"--out {out} holds another run" in capsys.readouterr().err
    assert json.loads((tmp_path / "D" / "result.json").read_text()) == first
    assert predkin([*pendulum, "--overwrite"]) == 0
    assert json.loads((tmp_path / "D" / "result.json").read_text())["model"] == "pendulum"
    assert (tmp_path / "D" / "pendulum.png").exists()
    status, config = run_status(tmp_path / "D"), json.loads((tmp_path / "D" / "config.json").read_text())
    assert status["status"] == "complete" and status["digest"] == config["digest"] == config_digest(config)


def test_resume_refuses_a_checkpoint_of_another_run(tmp_path, capsys):
    from optim.population import read_checkpoint, write_checkpoint

    out = tmp_path / "B"
    assert predkin([*OPTIMIZE, "--max-rollouts", "8", "--out", str(out)]) == 0
    state = read_checkpoint(out / "checkpoint.pkl")
    write_checkpoint(out / "checkpoint.pkl", {**state, "config_digest": "0123456789abcdef"})
    capsys.readouterr()
    assert predkin(["optimize", "--resume", str(out)]) == 2
    digest = json.loads((out / "config.json").read_text())["digest"]
    assert capsys.readouterr().err == (
        f"predkin optimize: error: --resume: {out / 'checkpoint.pkl'} belongs to the run with config digest "
        f"0123456789abcdef, not to {out / 'config.json'} (digest {digest}); pass --overwrite to start again\n")
    assert (out / "result.json").exists() and run_status(out)["status"] == "complete"  # the refusal touched nothing


def test_kill_minus_9_leaves_a_running_folder_that_resumes_to_the_uninterrupted_result(tmp_path, capsys):
    """The real thing: SIGKILL as soon as the first generation is checkpointed (11 of 12 still to
    run), then --resume through the command line."""
    from envs.task import TossTask
    from optim.methods import run_method

    whole, _, _ = run_method("cmaes", TossTask(muscle="rigid"), {"popsize": 4, "max_rollouts": 48, "seed": 2})
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "agents.cli", *OPTIMIZE, "--seed", "2", "--out", str(killed)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not (killed / "checkpoint.pkl").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert run_status(killed)["status"] == "running" and not (killed / "result.json").exists()
    capsys.readouterr()
    assert predkin(["evaluate", str(killed)]) == 2
    assert "status is 'running', so its results are not final" in capsys.readouterr().err
    assert predkin(["optimize", "--resume", str(killed)]) == 0
    resumed = json.loads((killed / "result.json").read_text())
    for key in ("objective_mps", "params", "n_rollouts", "n_unique", "feasible", "constraints"):
        assert getattr(whole, key) == resumed[key], key
    assert run_status(killed)["status"] == "complete"


def _damaged(data: bytes) -> dict[str, bytes]:
    return {"empty": b"", "truncated": data[: len(data) // 2], "random bytes": random.Random(0).randbytes(2000)}


@pytest.mark.parametrize("method", ["cmaes", "pso"])
def test_a_damaged_checkpoint_is_one_clear_error(method, tmp_path):
    from envs.task import TossTask
    from optim.population import CMAES, PSO, CMAESOptions, PSOOptions, read_checkpoint, run_population
    from optim.problem import ShootingProblem

    p = ShootingProblem(TossTask(duration=0.1, muscle="rigid").compile())
    x0 = p.spline.static_params()
    opt = (CMAES(x0, p.lb, p.ub, 0, CMAESOptions(popsize=4)) if method == "cmaes"
           else PSO(x0, p.lb, p.ub, 0, PSOOptions(popsize=4)))
    checkpoint = tmp_path / "checkpoint.pkl"
    run_population(opt, p, 8, checkpoint=checkpoint, progress=False, config_digest="0123456789abcdef")
    p.close()
    assert read_checkpoint(checkpoint)["config_digest"] == "0123456789abcdef"
    for kind, data in _damaged(checkpoint.read_bytes()).items():
        damaged = tmp_path / f"{kind}.pkl"
        damaged.write_bytes(data)
        with pytest.raises(ValueError, match=rf"^{damaged} is not a readable checkpoint \(.*\); pass --overwrite "
                                             "to start the run again$"):
            read_checkpoint(damaged)


def test_resume_from_a_damaged_checkpoint_names_the_file_and_the_way_out(tmp_path, capsys):
    out = tmp_path / "run"
    assert predkin(["optimize", "--method", "pso", "--popsize", "4", "--max-rollouts", "8", "--muscle", "rigid",
                    "--no-progress", "--out", str(out)]) == 0
    for kind, data in _damaged((out / "checkpoint.pkl").read_bytes()).items():
        (out / "checkpoint.pkl").write_bytes(data)
        capsys.readouterr()
        assert predkin(["optimize", "--resume", str(out)]) == 2, kind
        err = capsys.readouterr().err
        assert err.startswith(f"predkin optimize: error: {out / 'checkpoint.pkl'} is not a readable checkpoint (")
        assert err.endswith("; pass --overwrite to start the run again\n") and err.count("\n") == 1, kind


COMMANDS = [["optimize", "--method", "pso"], ["simulate"], ["report", "hs051"], ["report", "pendulum"],
            ["reference", "arm28"], ["collocate", "arm28"], ["compare", "--quick"], ["sweep", "--quick"], ["bench"],
            ["report", "fd-study"], ["report", "static-opt"], ["train", "--algo", "ppo"], ["evaluate", "file"],
            ["validate-opensim"], ["attribute-forces"]]


def _name(command: list[str]) -> str:
    """The command's name as its errors give it: 'optimize', 'report hs051'."""
    return " ".join(command[:2]) if command[0] == "report" else command[0]


@pytest.mark.parametrize("command", COMMANDS, ids=_name)
def test_every_command_rejects_an_unusable_out_before_any_work(command, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "file").write_text("x")
    cases = {"": "--out is empty; name the output folder", "file": "--out file is a file, not a folder",
             "file/run": "--out file/run lies under the file file",
             "/proc/predkin-run": "--out /proc/predkin-run cannot be written"}
    for out, message in cases.items():
        assert predkin([*command, "--out", out]) == 2, out
        err = capsys.readouterr().err
        assert err.startswith(f"predkin {_name(command)}: error: {message}") and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_evaluate_of_a_missing_controller_writes_nothing(tmp_path, capsys, monkeypatch):
    from agents.shipped import available

    monkeypatch.chdir(tmp_path)
    assert predkin(["evaluate", "no-such-run"]) == 2
    assert capsys.readouterr().err == ("predkin evaluate: error: controller no-such-run does not exist "
                                       f"(nor is it a shipped policy: {', '.join(available())})\n")
    assert list(tmp_path.iterdir()) == []


def test_a_command_that_fails_on_bad_input_leaves_no_empty_folder(tmp_path, capsys, monkeypatch):
    """The output folder is made before the input is read; a bad input takes it away again."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "empty.csv").write_text("")
    assert predkin(["simulate", "--excitations", "empty.csv", "--out", "new/run"]) == 2
    assert "empty.csv" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.csv"]
    # A folder that held something before is kept, whatever happens.
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "notes.txt").write_text("mine")
    assert predkin(["simulate", "--excitations", "empty.csv", "--out", "kept"]) == 2
    assert "empty.csv: no column header (the file is empty)" in capsys.readouterr().err
    assert (tmp_path / "kept" / "notes.txt").read_text() == "mine"


def test_a_failed_figure_write_leaves_the_old_png(tmp_path):
    from envs.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    path = save_figure(fig, tmp_path / "plot.png", dpi=50)
    before = path.read_bytes()
    fig, ax = plt.subplots()
    ax.text(0.5, 0.5, r"$\unknowncommand$")  # mathtext fails while the figure is drawn
    with pytest.raises(ValueError):
        save_figure(fig, path, dpi=50)
    assert path.read_bytes() == before and before[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["plot.png"]
    assert not plt.get_fignums()  # closed even when the write fails


def test_a_study_folder_holds_one_study(tmp_path, capsys):
    """static-opt, like every study command: another study's folder is refused, --overwrite
    replaces it whole, so no file of the first (its global check) stays beside the second."""
    out = tmp_path / "study"
    first = ["report", "static-opt", "--criterion", "activation", "--p", "2", "--out", str(out)]
    assert predkin([*first, "--trials", "2"]) == 0
    checks = sorted(p.name for p in out.iterdir() if p.name.startswith("global_check"))
    assert checks and json.loads((out / "status.json").read_text())["status"] == "complete"
    capsys.readouterr()
    assert predkin([*first, "--trials", "0"]) == 2
    assert "holds another run" in capsys.readouterr().err and sorted(
        p.name for p in out.iterdir() if p.name.startswith("global_check")) == checks
    assert predkin([*first, "--trials", "0", "--overwrite"]) == 0
    assert not [p for p in out.iterdir() if p.name.startswith("global_check")]
    config = json.loads((out / "config.json").read_text())
    assert config["command"] == "static-opt" and config["options"]["trials"] == 0
