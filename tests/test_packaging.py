"""How predkin meets its ecosystem: Gymnasium ids in any process, the command's version and
``python -m predkin``, and a core that runs without the ``rl`` extra."""
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs.task import TossTask

WITHOUT_RL = """
import sys

class Hidden:  # every finder, blind to the rl extra's packages: as if they were not installed
    def __init__(self, finder):
        self.finder = finder

    def __getattr__(self, name):  # find_distributions and the rest, unchanged
        return getattr(self.finder, name)

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in ("torch", "stable_baselines3", "tensorboard"):
            return None
        return self.finder.find_spec(name, path, target)

sys.meta_path[:] = [Hidden(f) for f in sys.meta_path]
from agents.cli import main
code = main(sys.argv[1:])
assert "torch" not in sys.modules
sys.exit(code)
"""


ROOT = Path(__file__).resolve().parent.parent


def _python(*args, cwd=None):
    """A fresh interpreter in ``cwd`` that imports this checkout's code (not another installed copy)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd, timeout=600, env=env)


@pytest.mark.parametrize("env_id", ["predkin/Arm28Toss-v0", "predkin/Arm26Toss-v0", "Arm28Toss-v0", "Arm26Toss-v0"])
def test_the_registered_time_limit_is_the_default_tosses_decisions(env_id):
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == envs.EPISODE_STEPS == TossTask().compile().n_controls
    assert env.unwrapped.dt == TossTask().control_dt
    env.close()


def test_a_fresh_process_makes_the_env_by_its_module_qualified_id(tmp_path):
    code = ("import sys, gymnasium as gym\n"
            "env = gym.make('envs:predkin/Arm28Toss-v0')\n"
            "obs, _ = env.reset(seed=0)\n"
            "assert 'envs' in sys.modules and obs.shape == env.observation_space.shape\n"
            "print(env.spec.id)\n")
    done = _python("-c", code, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "predkin/Arm28Toss-v0"


def test_sb3_subprocess_workers_find_the_env_without_an_import():
    """Spawned workers start from a fresh interpreter: only the module in the id registers it."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = make_vec_env("envs:predkin/Arm28Toss-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv,
                        vec_env_kwargs={"start_method": "spawn"})
    try:
        obs = venv.reset()
        assert obs.shape == (2, *venv.observation_space.shape) and np.all(np.isfinite(obs))
        for _ in range(envs.EPISODE_STEPS):
            obs, reward, done, info = venv.step(np.full((2, 8), 0.05))
        assert done.all() and all(not i["TimeLimit.truncated"] for i in info)  # terminated at T, not cut
        assert all(np.isfinite(i["objective_mps"]) for i in info)
    finally:
        venv.close()


def test_version_and_python_m_predkin(tmp_path):
    from agents.cli import version

    for command in (["-m", "predkin", "--version"], ["-m", "agents.cli", "--version"]):
        done = _python(*command, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == f"predkin {version()}"
    assert version().count(".") >= 2


def test_the_core_runs_without_the_rl_extra(tmp_path):
    out = tmp_path / "cmaes"
    done = _python("-c", WITHOUT_RL, "optimize", "--method", "cmaes", "--max-rollouts", "16", "--popsize", "8",
                   "--out", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (out / "result.json").is_file()
    done = _python("-c", WITHOUT_RL, "train", "--algo", "ppo", "--out", str(tmp_path / "ppo"), cwd=tmp_path)
    assert done.returncode == 2
    assert "predkin train needs the rl extra (torch, stable_baselines3, tensorboard not installed)" in done.stderr
    assert not (tmp_path / "ppo").exists()


def test_compare_leaves_out_the_learned_methods_only_when_the_rl_extra_is_missing(tmp_path, monkeypatch, capsys):
    import argparse

    import agents.cli.compare as command
    import agents.compare as compare

    table = tmp_path / "table.md"
    table.write_text("| method |\n")
    seen = []
    monkeypatch.setattr(compare, "compare", lambda options: seen.append(options.methods)
                        or {"files": {"table_md": str(table)}, "failed": {}})
    parser = argparse.ArgumentParser()
    command.register(parser.add_subparsers())
    args = parser.parse_args(["compare", "--quick", "--out", str(tmp_path / "run")])
    for missing, methods in (([], compare.METHODS), (["torch"], compare.REFERENCES + compare.SHOOTING)):
        monkeypatch.setattr("agents.policies.missing_rl_packages", lambda missing=missing: missing)
        assert command.run(args) == 0
        assert seen[-1] == methods
        assert ("ppo, sac left out: the rl extra is not installed" in capsys.readouterr().out) == bool(missing)
    monkeypatch.setattr("agents.policies.missing_rl_packages", lambda: ["torch"])
    with pytest.raises(ValueError, match="the learned methods \\(ppo\\) needs the rl extra"):
        compare.CompareOptions(out=tmp_path / "x", methods=("cmaes", "ppo"))


def test_caches_go_to_predkin_cache_or_the_user_cache_directory(monkeypatch, tmp_path):
    import platformdirs

    from envs.records import CACHE_VARIABLE, user_cache

    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path / "shared"))
    assert user_cache("reference") == tmp_path / "shared" / "reference"
    monkeypatch.delenv(CACHE_VARIABLE)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert user_cache("reference") == Path(platformdirs.user_cache_dir("predkin")) / "reference"
    assert user_cache("reference") == tmp_path / "xdg" / "predkin" / "reference"  # Linux


def test_the_commands_default_to_the_user_cache(tmp_path):
    import argparse

    import agents.cli.compare
    import agents.cli.reference
    import agents.cli.sweep
    import agents.compare
    import optim.sweep

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    for module in (agents.cli.compare, agents.cli.reference, agents.cli.sweep):
        module.register(sub)
    for command in (["compare"], ["reference", "arm28"], ["sweep"]):
        assert parser.parse_args([*command, "--out", "x"]).cache is None  # resolved to user_cache at run
    assert Path(agents.compare.CompareOptions(out=tmp_path).cache) == user_cache_reference()
    assert optim.sweep.SweepSettings().cache_dir == user_cache_reference()


def user_cache_reference():
    from envs.records import user_cache

    return user_cache("reference")


def _imported_names(path: Path) -> set[str]:
    """Every dotted name a module imports anywhere (top level or in functions): ``import a.b`` gives
    ``a.b``; ``from a import b`` gives ``a`` and ``a.b``."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found |= {node.module} | {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def _project_imports(package: str) -> dict[str, set[str]]:
    """Module -> the top-level project packages it imports anywhere (top level or in functions)."""
    root = Path(__file__).resolve().parent.parent
    return {str(path.relative_to(root)): {name.split(".")[0] for name in _imported_names(path)}
            & {"envs", "optim", "agents"} for path in sorted((root / package).rglob("*.py"))}


@pytest.mark.parametrize("package, may_import", [("envs", {"envs"}), ("optim", {"envs", "optim"})])
def test_the_layers_import_only_downward(package, may_import):
    """envs imports nothing from optim or agents; optim imports envs only; agents may import both."""
    upward = {module: names - may_import for module, names in _project_imports(package).items()
              if names - may_import}
    assert upward == {}


def test_no_module_imports_itself_through_others():
    """The project's module import graph (top level and in functions) has no cycle."""
    root = Path(__file__).resolve().parent.parent
    modules = {}
    for package in ("envs", "optim", "agents"):
        for path in (root / package).rglob("*.py"):
            name = ".".join(path.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
            modules[name] = path
    graph = {}
    for name, path in modules.items():
        graph[name] = (_imported_names(path) & modules.keys()) - {name}
    done, cycles = set(), []

    def visit(name, trail):
        if name in trail:
            cycles.append(trail[trail.index(name):] + [name])
            return
        if name in done:
            return
        for other in sorted(graph[name]):
            visit(other, trail + [name])
        done.add(name)

    for name in sorted(graph):
        visit(name, [])
    assert cycles == []


def test_making_the_env_loads_neither_the_optimizers_nor_the_agents():
    code = ("import sys, gymnasium as gym\n"
            "gym.make('envs:predkin/Arm28Toss-v0').reset(seed=0)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('optim', 'agents')))\n")
    done = _python("-c", code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_only_the_command_layer_parses_arguments():
    """argparse belongs to agents/cli/: the library modules take values, not parsed arguments."""
    root = Path(__file__).resolve().parent.parent
    parsing = sorted(str(path.relative_to(root)) for package in ("envs", "optim", "agents")
                     for path in (root / package).rglob("*.py") if "argparse" in _imported_names(path))
    assert parsing and all(path.startswith("agents/cli/") for path in parsing), parsing


def test_the_readmes_python_example_runs(tmp_path):
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    section = readme[readme.index("## Python API"):]
    start = section.index("```python\n") + len("```python\n")
    code = section[start:section.index("\n```", start)]
    done = _python("-c", code + "\nprint('objective', info['objective_mps'])\n", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "objective" in done.stdout


def test_the_tests_mirror_the_packages():
    """A package's tests live in tests/<package>/; only the whole-project checks stay on top. Test
    modules import no other test module: what they share is in tests/helpers.py."""
    tests = ROOT / "tests"
    assert {p.name for p in tests.glob("test_*.py")} == {"test_packaging.py"}
    assert {p.parent.name for p in tests.rglob("test_*.py")} == {"tests", "envs", "optim", "agents"}
    test_modules = {p.stem for p in tests.rglob("test_*.py")}
    for path in tests.rglob("*.py"):
        imported = {name.split(".")[0] for name in _imported_names(path)}
        assert not imported & (test_modules | {"tests"}), f"{path.relative_to(ROOT)} imports a test module"
