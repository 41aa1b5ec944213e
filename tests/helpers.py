"""Helpers shared by the test modules (a helper module, not a test file): dense derivative
references for the derivative checks, the check of a run folder's one result record, small
training runs for the learned controllers, and the bit-for-bit comparison of environment outputs."""
import json

import numpy as np

from optim.result import RunResult

TRAIN_ENV = "Arm28Toss-v0"
SHORT_REFERENCE = {"n_guesses": 4, "extra_guesses": 0}
"""Reference settings of the short (0.2-s) compliant toss that test_compare and test_bench_baselines
share through the suite's cache. Four guesses: of the first three (static, two CMA-ES searches)
every one ends near 4.01 m/s, where a muscle whose activation state has fallen below the minimum
gets no gradient; the fourth, a random one, reaches 9.16."""
SMALL_CONFIGS = {
    "ppo": {"n_envs": 2, "eval_freq": 512, "checkpoint_freq": 512, "n_steps": 128, "batch_size": 64, "n_epochs": 2,
            "gamma": 1.0, "env_kwargs": {"dense_reward": True}, "policy_kwargs": {"net_arch": [32, 32]}},
    "sac": {"n_envs": 1, "eval_freq": 500, "checkpoint_freq": 500, "learning_starts": 200, "batch_size": 64,
            "buffer_size": 5000, "gamma": 1.0, "policy_kwargs": {"net_arch": [32, 32]}},
}


def dense_jacobian(fun, z, step=1e-6):
    """Central differences, column by column."""
    columns = []
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = step
        columns.append((np.asarray(fun(z + e)) - np.asarray(fun(z - e))) / (2 * step))
    return np.stack(columns, axis=-1)


def sparse_to_dense(structure, values, shape):
    """The dense matrix of (rows, cols) ``structure`` and ``values``, repeated entries summed."""
    dense = np.zeros(shape)
    np.add.at(dense, structure, values)
    return dense


def read_run_result(folder) -> RunResult:
    """``folder``'s result.json as the one run record; a key that is not one of its fields, or a
    field it lacks, fails the test."""
    record = json.loads((folder / "result.json").read_text())
    fields = set(RunResult.__dataclass_fields__)
    assert set(record) == fields, sorted(set(record) ^ fields)
    return RunResult.from_dict(record)


def write_config(path, section: dict, env_id: str = TRAIN_ENV):
    """A one-section training config file (``predkin train --config``) -> its path as a string."""
    import yaml

    path.write_text(yaml.safe_dump({env_id: section}))
    return str(path)


def small_run(tmp_path, algo: str, timesteps: int, **options):
    """A seconds-long ``predkin train`` run of ``algo`` in ``tmp_path/algo`` -> (folder, RunResult)."""
    from agents.train import TrainOptions, train

    config = write_config(tmp_path / f"{algo}.yaml", SMALL_CONFIGS[algo])
    out = tmp_path / algo
    result = train(TrainOptions(algo=algo, timesteps=timesteps, seed=1, out=str(out), config=config,
                                progress_bar=False, **options))
    return out, result


def assert_same(a, b, where=""):
    """Equal to the last bit, of the same types, down through dicts and object arrays."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, set(a) ^ set(b))
        for key in a:
            assert_same(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, (where, a, b)
        if a.dtype == object:
            for x, y in zip(a, b):
                assert_same(x, y, where)
        else:
            np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, (tuple, list)):
        assert type(a) is type(b) and len(a) == len(b), where
        for x, y in zip(a, b):
            assert_same(x, y, where)
    else:
        assert type(a) is type(b) and (a == b or (a != a and b != b)), (where, a, b)
