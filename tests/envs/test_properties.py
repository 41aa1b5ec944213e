"""Property-based checks (hypothesis) of the input rules and the run folders: the excitation-file
reader, the env's action validation and the run-folder lifecycle, over generated files, arrays and
action sequences rather than a few hand-picked ones."""
from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import envs  # noqa: F401 - registers the environments
from envs.task import TossTask
from envs.trajectory import read_excitations

TASK = TossTask(duration=0.2).compile()
MUSCLES = list(TASK.muscles)
T_LAST = TASK.control_times[-2]  # the last control time an excitation file must reach
FILES = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def excitation_tables(draw):
    """(times, values): strictly increasing times from <= 0 to >= the last control time, values in [0, 1]."""
    inner = draw(st.lists(st.floats(0.001, float(T_LAST) - 0.001), max_size=6, unique=True))
    start = draw(st.floats(-0.5, 0.0))
    end = draw(st.floats(float(T_LAST), float(T_LAST) + 0.5))
    times = np.array(sorted({start, *inner, end}))
    values = draw(st.lists(st.lists(st.floats(0.0, 1.0), min_size=len(MUSCLES), max_size=len(MUSCLES)),
                           min_size=times.size, max_size=times.size))
    return times, np.array(values)


def _write(path, times, values, header=None):
    header = header or ["time", *MUSCLES]
    rows = [",".join(header)] + [",".join(repr(float(x)) for x in (t, *v)) for t, v in zip(times, values)]
    path.write_text("\n".join(rows) + "\n")
    return path


@FILES
@given(table=excitation_tables())
def test_a_valid_file_reads_as_its_interpolation(tmp_path, table):
    times, values = table
    path = _write(tmp_path / "exc.csv", times, values)
    read = read_excitations(path, TASK)
    t = TASK.control_times[:-1]
    expected = np.column_stack([np.interp(t, times, values[:, k]) for k in range(len(MUSCLES))])
    np.testing.assert_array_equal(read, expected)
    assert np.all((read >= 0.0) & (read <= 1.0))


@FILES
@given(table=excitation_tables(), data=st.data())
def test_one_broken_rule_is_an_error_naming_the_file(tmp_path, table, data):
    times, values = table
    values = values.copy()
    header = ["time", *MUSCLES]
    rule = data.draw(st.sampled_from(["outside", "nan", "repeat_time", "missing", "repeat_column", "short"]))
    row = data.draw(st.integers(0, times.size - 1))
    col = data.draw(st.integers(0, len(MUSCLES) - 1))
    if rule == "outside":
        values[row, col] = data.draw(st.one_of(st.floats(1.0001, 10.0), st.floats(-10.0, -0.0001)))
        message = "must lie in \\[0, 1\\]"
    elif rule == "nan":
        values[row, col] = data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        message = "NaN or inf"
    elif rule == "repeat_time":
        times = np.insert(times, row, times[row])
        values = np.insert(values, row, values[row], axis=0)
        message = "increase strictly"
    elif rule == "missing":
        header = header[: col + 1] + header[col + 2:]
        values = np.delete(values, col, axis=1)
        message = "missing"
    elif rule == "repeat_column":
        header = header + [MUSCLES[col]]
        values = np.hstack([values, values[:, col: col + 1]])
        message = "repeated"
    else:  # the file ends before the last control time
        keep = times < T_LAST
        times, values = times[keep], values[keep]
        message = "do not cover" if times.size else "no data rows"
    path = _write(tmp_path / "exc.csv", times, values, header)
    with pytest.raises(ValueError, match=message) as err:
        read_excitations(path, TASK)
    assert str(path) in str(err.value)


@pytest.fixture(scope="module")
def env():
    e = gym.make("Arm28Toss-v0")
    yield e
    e.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(action=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=0, max_size=10))
def test_an_action_is_stepped_or_rejected_by_its_own_rule(env, action):
    """A finite 8-vector steps (values clipped to [0, 1]); any other shape or a NaN or inf raises."""
    env.reset(seed=0)
    a = np.array(action, dtype=float)
    if a.shape != (8,):
        with pytest.raises(ValueError, match="shape"):
            env.step(a)
    elif not np.all(np.isfinite(a)):
        with pytest.raises(ValueError, match="NaN"):
            env.step(a)
    else:
        env.step(a)
        np.testing.assert_array_equal(env.unwrapped.data.ctrl[: a.size], np.clip(a, 0.0, 1.0))


# ---- run folders: any sequence of starts, writes and ends ------------------------------------
RUN_ACTIONS = st.lists(st.one_of(
    st.tuples(st.just("start"), st.sampled_from(["a", "b"]), st.booleans()),
    st.tuples(st.just("write"), st.sampled_from(["result.json", "history.csv", "plot.png"])),
    st.tuples(st.just("resume")),
    st.sampled_from([("finish",), ("interrupt",)])), min_size=1, max_size=12)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(actions=RUN_ACTIONS)
def test_a_run_folder_never_mixes_two_runs(tmp_path, actions):
    """Whatever the order of starts (of two configs, with or without --overwrite), result writes,
    resumes, completions and interruptions: a folder holds the files of one run only, a start of
    another run without --overwrite changes nothing, and the status is the last one set."""
    import tempfile

    from envs.records import (config_digest, finish_run, interrupt_run, reopen_run, require_complete, run_digest,
                              run_status, start_run)

    out = Path(tempfile.mkdtemp(dir=tmp_path))
    configs = {name: {"method": name, "options": {"seed": i}} for i, name in enumerate("ab")}
    digests = {name: config_digest(c) for name, c in configs.items()}
    run, written, status = None, set(), None  # the model of the folder
    for action in actions:
        before = sorted(p.name for p in out.iterdir())
        if action[0] == "start":
            _, name, overwrite = action
            if run is not None and run != name and not overwrite:
                with pytest.raises(ValueError, match="holds another run"):
                    start_run(out, configs[name], overwrite=overwrite)
                assert sorted(p.name for p in out.iterdir()) == before  # nothing lost
                continue
            assert start_run(out, configs[name], overwrite=overwrite) == digests[name]
            run, written, status = name, set(), "running"
        elif run is None:
            continue  # no run to write to or end
        elif action[0] == "write":
            (out / action[1]).write_text(run)
            written.add(action[1])
        elif action[0] == "resume":
            reopen_run(out, run_digest(out))
            written.discard("result.json")
            status = "running"
        elif action[0] == "finish":
            finish_run(out, digests[run])
            status = "complete"
        else:
            interrupt_run(out, digests[run], RuntimeError("killed"))
            status = "interrupted"
        assert sorted(p.name for p in out.iterdir()) == sorted({"config.json", "status.json"} | written)
        assert all((out / f).read_text() == run for f in written)  # every result is this run's
        assert run_digest(out) == digests[run] and run_status(out)["status"] == status
        if status == "complete":
            require_complete(out)
        else:
            with pytest.raises(ValueError, match=f"status is '{status}'"):
                require_complete(out)
