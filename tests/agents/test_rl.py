"""Learned controllers: training smoke runs of PPO and SAC, evaluation through the engine, resume, strict configs."""
import json
import re
from pathlib import Path

import numpy as np
import pytest

from agents import evaluate as ev
from agents.train import TrainOptions, load_config, read_curve, train
from envs.wrappers import HoldAction
from envs.records import run_status
from helpers import SMALL_CONFIGS, TRAIN_ENV, small_run, write_config  # tests/helpers.py

ENV = TRAIN_ENV
SMALL = SMALL_CONFIGS


@pytest.fixture(scope="module", params=["ppo", "sac"])
def run(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(request.param)
    out, result = small_run(tmp, request.param, 1024 if request.param == "ppo" else 1000)
    return request.param, out, result


def test_training_writes_the_run_folder(run):
    algo, out, result = run
    assert result.method == algo and result.model == "arm28"
    for name in ("config.json", "result.json", "history.csv", "learning_curve.csv", "learning_curve.png",
                 "best_model.zip", "best_model.vecnormalize.pkl", "model.zip", "trajectory.csv", "tb"):
        assert (out / name).exists(), name
    curve = read_curve(out / "learning_curve.csv")
    assert curve[0]["timesteps"] == 0 and curve[-1]["timesteps"] == result.extra["timesteps"]
    # Whole episodes are counted: 40 decisions each at action_repeat 5, in every env.
    n_envs = SMALL[algo]["n_envs"]
    assert result.n_rollouts == curve[-1]["episodes"] == n_envs * (result.extra["timesteps"] // n_envs // 40)
    assert json.loads((out / "result.json").read_text())["method"] == algo


def test_saved_model_evaluates_to_the_training_metrics(run):
    """The engine's replay of the reloaded best snapshot equals what the env reported at training time."""
    _, out, result = run
    at_training = json.loads((out / "best_model.json").read_text())["evaluation"]
    again = ev.evaluate(out, episodes=2, seed=5, out=out / "evaluate")
    assert again.objective_mps == result.objective_mps == at_training["objective_mps"]
    assert again.violation == pytest.approx(at_training["violation"], abs=1e-12)
    assert again.feasible == at_training["feasible"]
    assert again.constraints == result.constraints
    assert again.n_rollouts == result.n_rollouts  # a run folder reports its whole training
    assert (out / "evaluate" / "result.json").exists()


def test_evaluation_is_deterministic_under_a_seed(run):
    _, out, _ = run
    controller = ev.load_controller(out)
    first, second = controller.excitations(2, 7), controller.excitations(1, 7)
    assert first.shape == (2, 200, 8)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[0], first[1])
    # Held for 5 control intervals: the series changes at most every 50 ms.
    assert np.all(first[0].reshape(40, 5, 8) == first[0].reshape(40, 5, 8)[:, :1])


def test_resume_continues_from_the_last_checkpoint(tmp_path):
    out, first = small_run(tmp_path, "ppo", 1024)
    with pytest.raises(ValueError, match="--resume"):
        small_run(tmp_path, "ppo", 2048)
    _, resumed = small_run(tmp_path, "ppo", 2048, resume=True)
    curve = read_curve(out / "learning_curve.csv")
    steps = [r["timesteps"] for r in curve]
    assert steps == sorted(steps) and steps[-1] == 2048 and resumed.extra["timesteps"] == 2048
    # The episodes in progress at the checkpoint are lost: fresh environments start at reset.
    assert first.n_rollouts < resumed.n_rollouts <= 2 * (2048 // 2 // 40)
    assert json.loads((out / "model.json").read_text())["num_timesteps"] == 2048


def test_a_training_folder_is_one_run(tmp_path):
    """train opens its folder as a run folder (envs.records): a finished run says so; a resume with
    other options is refused, naming both digests; --overwrite starts again from nothing."""
    out, _ = small_run(tmp_path, "ppo", 1024)
    assert run_status(out)["status"] == "complete"
    first_checkpoints = {p.name for p in (out / "checkpoints").glob("step_*.json")}
    with pytest.raises(ValueError, match=r"--resume: .* holds a run of other options \(config digest [0-9a-f]{16}; "
                                         r"this run's is [0-9a-f]{16}\)"):
        small_run(tmp_path, "ppo", 1024, resume=True, model_error=0.01)
    with pytest.raises(ValueError, match="give one of them"):
        TrainOptions(algo="ppo", resume=True, overwrite=True)
    _, again = small_run(tmp_path, "ppo", 512, overwrite=True, model_error=0.01)
    assert run_status(out)["status"] == "complete" and again.extra["timesteps"] == 512
    assert json.loads((out / "config.json").read_text())["options"]["model_error"] == 0.01
    # nothing of the first run is left: its later checkpoints are gone
    assert first_checkpoints - {p.name for p in (out / "checkpoints").glob("step_*.json")}


@pytest.mark.parametrize("damaged", ["zip", "vecnormalize.pkl"])
def test_resume_from_a_damaged_checkpoint_names_the_file(tmp_path, damaged):
    out, _ = small_run(tmp_path, "ppo", 512)
    latest = sorted((out / "checkpoints").glob("step_*.json"))[-1].with_suffix("")
    target = Path(f"{latest}.{damaged}")
    target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    with pytest.raises(ValueError, match=f"the checkpoint file {re.escape(str(target))} is damaged .*--overwrite"):
        small_run(tmp_path, "ppo", 1024, resume=True)


def test_resume_needs_a_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        small_run(tmp_path, "ppo", 1024, resume=True)


@pytest.mark.parametrize("change, message", [
    ({"n_stepz": 64}, "unknown keys \\['n_stepz'\\]"),
    ({"gamma": "high"}, "gamma must be float"),
    ({"learning_rate": "3e-4"}, "write 3.0e-4"),
    ({"gamma": 1.5}, "gamma must be in \\[0, 1\\]"),
    ({"n_envs": 0}, "n_envs must be >= 1"),
    ({"seed": 3}, "set by predkin train"),
    ({"env_kwargs": {"dense": True}}, "env_kwargs: unknown keys \\['dense'\\]"),
    ({"normalize": {"norm_obz": True}}, "normalize: unknown keys"),
    ({"policy_kwargs": {"net_arch": [8], "activation_fn": "swish"}}, "activation_fn must be one of"),
    ({"policy_kwargs": {"netarch": [8]}}, "policy_kwargs: unknown keys"),
    ({"policy": "CnnPolicyX"}, "policy must be one of"),
])
def test_invalid_configs_are_clear_errors(tmp_path, change, message):
    path = write_config(tmp_path / "bad.yaml", {**SMALL["ppo"], **change})
    with pytest.raises(ValueError, match=message):
        load_config("ppo", ENV, path)


def test_invalid_values_are_caught_before_training(tmp_path):
    for change, message in (({"action_repeat": 3}, "action_repeat must divide"),
                            ({"batch_size": 1}, "invalid ppo hyperparameters")):
        path = write_config(tmp_path / "bad.yaml", {**SMALL["ppo"], "n_envs": 1, **change})
        with pytest.raises(ValueError, match=message):
            train(TrainOptions(algo="ppo", timesteps=256, out=str(tmp_path / "bad"), config=path, progress_bar=False))


def test_missing_section_and_unknown_algorithm(tmp_path, capsys):
    path = write_config(tmp_path / "other.yaml", SMALL["ppo"], env_id="Arm26Toss-v0")
    with pytest.raises(ValueError, match="no section for 'Arm28Toss-v0'"):
        load_config("ppo", ENV, path)
    with pytest.raises(ValueError, match="unknown algorithm 'dqn'"):
        TrainOptions(algo="dqn")
    with pytest.raises(ValueError, match="unknown algorithm 'dqn'"):
        load_config("dqn", ENV)
    from agents.cli import main

    with pytest.raises(SystemExit) as err:
        main(["train", "--algo", "dqn"])
    assert err.value.code == 2
    assert "predkin train: error: argument --algo: invalid choice: 'dqn' (choose from 'ppo', 'sac')" in capsys.readouterr().err


def test_packaged_configs_are_valid():
    for algo in ("ppo", "sac"):
        for env_id in ("Arm28Toss-v0", "Arm26Toss-v0"):
            assert load_config(algo, env_id).hyperparams["gamma"] == 1.0


def test_hold_action_wrapper_records_the_excitations():
    import gymnasium as gym

    import envs  # noqa: F401

    env = HoldAction(gym.make(ENV), 10, "mid")
    env.reset(seed=0)
    action = np.linspace(-1.0, 1.0, 8, dtype=np.float32)
    for _ in range(20):
        _, _, terminated, _, info = env.step(action)
    assert terminated and info["excitations"].shape == (200, 8)
    np.testing.assert_allclose(info["excitations"], np.tile((action + 1) / 2, (200, 1)))
    # Centred on the static activations: action 0 holds the start pose; -1 and 1 are still 0 and 1.
    static = HoldAction(gym.make(ENV), 10, "static")
    rest = static.unwrapped.task.initial_activation
    np.testing.assert_allclose(static.excitation(np.zeros(8)), rest)
    np.testing.assert_allclose(static.excitation(np.full(8, -1.0)), 0.0)
    np.testing.assert_allclose(static.excitation(np.full(8, 1.0)), 1.0)
    np.testing.assert_allclose(static.excitation(np.full(8, 0.5)), rest + 0.5 * (1 - rest))
    with pytest.raises(ValueError, match="must divide"):
        HoldAction(gym.make(ENV), 7)


def test_make_learnable_rebuilds_the_env_ppo_trains_on():
    """README, The environment: another RL library gets exactly the env of the packaged config."""
    from agents.policies import make_env
    from envs.wrappers import make_learnable

    config = load_config("ppo", ENV)
    ours = make_env(ENV, config.env_kwargs, config.action_repeat, config.action_centre)
    theirs = make_learnable("predkin/Arm28Toss-v0", config.action_repeat, config.action_centre, **config.env_kwargs)
    actions = np.random.default_rng(3).uniform(-1, 1, (40, 8)).astype(np.float32)
    for env in (ours, theirs):
        env.reset(seed=0)
    for a in actions:
        step_ours, step_theirs = ours.step(a), theirs.step(a)
        np.testing.assert_array_equal(step_ours[0], step_theirs[0])
        assert step_ours[1:4] == step_theirs[1:4]
    assert step_ours[2] and step_ours[1] != 0.0  # the dense reward paid something on the way
    np.testing.assert_array_equal(step_ours[4]["excitations"], step_theirs[4]["excitations"])
    with pytest.raises(ValueError, match="env_kwargs for predkin/Arm28Toss-v0"):
        make_learnable(penalty_weight="heavy")


def test_controller_registry_takes_new_kinds(tmp_path, arm28):
    """A new kind is a Loader; evaluate runs it through the same engine and record."""
    path = tmp_path / "half.txt"
    path.write_text("0.5")
    def load(p):
        level = float(p.read_text())
        return ev.Controller(kind="constant", method="constant", task=arm28.task, source=str(p),
                             excitations=lambda n, seed: np.full((n, 200, 8), level))

    kind = ev.Loader("constant", "a text file with one excitation for every muscle",
                     matches=lambda p: p.suffix == ".txt", load=load)
    ev.register_loader(kind)
    try:
        with pytest.raises(ValueError, match="already registered"):
            ev.register_loader(kind)
        result = ev.evaluate(path, out=tmp_path / "out")
        assert result.method == "constant" and result.objective_mps is not None
        assert (tmp_path / "out" / "trajectory.csv").exists()
    finally:
        del ev.LOADERS["constant"]
    with pytest.raises(ValueError, match="not a controller of any known kind"):
        ev.evaluate(path)
    with pytest.raises(ValueError, match="unknown controller kind"):
        ev.evaluate(path, kind="nope")
    with pytest.raises(FileNotFoundError, match="missing does not exist"):
        ev.evaluate(tmp_path / "missing")


def test_bench_rl_reports_a_finished_run(run, tmp_path):
    from agents.bench_rl import bench_rl

    algo, out, result = run
    figures = bench_rl(run=out, reference=8.0)
    assert figures["algo"] == algo and figures["steps_per_s"] > 0 and figures["reference_mps"] == 8.0
    assert figures["episodes"] == result.n_rollouts and figures["curve"][0][0] == 0
    expected = None if not result.feasible else result.objective_mps / 8.0
    assert figures["fraction_of_reference"] == expected
    infeasible = tmp_path / "reference.json"
    infeasible.write_text(json.dumps({"objective_mps": 9.0, "feasible": False}))
    with pytest.raises(ValueError, match="not a feasible result"):
        bench_rl(run=out, reference=infeasible)


def test_training_on_the_model_error_set_is_judged_by_its_worst_case(tmp_path):
    out, result = small_run(tmp_path, "ppo", 512, model_error=0.02)
    meta = json.loads((out / "model.json").read_text())
    assert meta["env_kwargs"]["model_error"] == 0.02 and meta["task"]["model_error"] == 0.02
    assert set(result.variants) == {"nominal", "abrupt_switch", "weaker", "stronger"}
    assert result.objective_mps == min(v["objective_mps"] for v in result.variants.values())
    # Training ranked its snapshots by the same worst case: the best one's evaluation is the record's.
    evaluation = json.loads((out / "best_model.json").read_text())["evaluation"]
    assert evaluation["objective_mps"] == result.objective_mps and evaluation["feasible"] == result.feasible
