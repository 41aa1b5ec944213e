"""``envs.fanout``: the cores a process uses, the serial, process-pool and Ray executors' outcomes
(values, errors, a killed worker, the CPUs a task is given), units landing on both nodes of a two-node
local cluster, and bad options.

The units are builtins and the module's own ``cores``, which Ray's workers import by name."""
from __future__ import annotations

import os
import sys
import time

import pytest

from envs.fanout import (THREADS_VARIABLE, Outcome, ProcessExecutor, RayExecutor, SerialExecutor, Unit,
                         check_address, cores, executor, failures, units_record)


def test_cores_are_the_machines_unless_the_variable_says(monkeypatch):
    monkeypatch.delenv(THREADS_VARIABLE, raising=False)
    assert cores() == os.cpu_count()
    monkeypatch.setenv(THREADS_VARIABLE, "3")
    assert cores() == 3
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv(THREADS_VARIABLE, bad)
        with pytest.raises(ValueError, match=f"PREDKIN_THREADS must be a positive integer, got '{bad}'"):
            cores()


def test_the_serial_executor_reports_a_failed_unit_and_goes_on(tmp_path):
    heard = []
    units = [Unit("bad", int, ("x",)), Unit("good", int, ("7",)), Unit("sum", sum, ([1, 2],))]
    outcomes = SerialExecutor().run(units, on_done=lambda outcome, finished: heard.append((outcome.key, finished)))
    assert [o.key for o in outcomes] == ["bad", "good", "sum"] and heard == [("bad", 1), ("good", 2), ("sum", 3)]
    assert not outcomes[0].ok and outcomes[0].error == "ValueError: invalid literal for int() with base 10: 'x'"
    assert (outcomes[1].value, outcomes[2].value) == (7, 3) and outcomes[1].ok
    missing = SerialExecutor().run([Unit("one", int, ("1",))], shared=tmp_path / "absent.json")[0]
    assert "absent.json is not visible on node" in missing.error and "every node reaches" in missing.error
    with pytest.raises(ValueError, match="unit keys repeat: \\['a'\\]"):
        SerialExecutor().run([Unit("a", int), Unit("a", int)])


def test_the_process_pool_shares_the_cores_and_reports_failures_and_a_dead_process(monkeypatch):
    """Units in two processes of one thread each; an error is its unit's outcome; a unit that ends
    its process breaks the pool, and it and the units still waiting are reported failed."""
    monkeypatch.setenv(THREADS_VARIABLE, "2")
    heard = []
    units = [Unit("threads", cores), Unit("bad", int, ("x",)), Unit("good", int, ("7",))]
    outcomes = ProcessExecutor().run(units, on_done=lambda outcome, finished: heard.append(finished))
    assert [o.key for o in outcomes] == ["threads", "bad", "good"] and sorted(heard) == [1, 2, 3]
    assert outcomes[0].value == 1 and outcomes[2].value == 7
    assert outcomes[1].error == "ValueError: invalid literal for int() with base 10: 'x'"
    dead = ProcessExecutor(workers=1).run([Unit("exit", os._exit, (1,)), Unit("after", int, ("7",))])
    assert not dead[0].ok and "BrokenProcessPool" in dead[0].error and not dead[1].ok
    assert ProcessExecutor().run([]) == []
    with pytest.raises(ValueError, match="workers must be a positive integer, got 0"):
        ProcessExecutor(workers=0)


def test_each_executor_sizes_itself_to_units_of_some_cores(monkeypatch):
    """``sized(cpus)``: serially, a pool of the units that fit this machine's cores (none: itself);
    a pool, as many processes as fit; bad sizes are refused."""
    monkeypatch.setenv(THREADS_VARIABLE, "4")
    serial = SerialExecutor()
    assert serial.sized(1).workers == 4 and serial.sized(2).workers == 2 and serial.sized(3) is serial
    assert ProcessExecutor(workers=1).sized(2).workers == 2 and ProcessExecutor().sized(8).workers == 1
    for cpus in (0, 1.5, True):
        with pytest.raises(ValueError, match="--unit-cpus must be a positive integer"):
            serial.sized(cpus)


def test_the_units_record_and_failures_of_outcomes():
    outcomes = [Outcome("a", 1, node="n1", wall_s=2.0), Outcome("b", error="ValueError: x", node="n2")]
    assert units_record(outcomes, kept=["c"]) == {
        "c": {"reused": True}, "a": {"reused": False, "node": "n1", "wall_s": 2.0, "error": None},
        "b": {"reused": False, "node": "n2", "wall_s": 0.0, "error": "ValueError: x"}}
    assert failures(outcomes) == {"b": "ValueError: x"}


def test_ray_tasks_get_their_cpus_and_report_failures_and_killed_workers(two_nodes):
    """A unit's threads are the CPUs of its task; an error, and a worker that dies, are that unit's
    outcome, and the other units finish."""
    units = [Unit("threads", cores), Unit("bad", int, ("x",)), Unit("killed", os._exit, (1,)),
             Unit("good", int, ("7",))]
    with RayExecutor() as ray_executor:
        outcomes = ray_executor.run(units)
        one_cpu = ray_executor.sized(1)  # on the same connection, which it leaves open
        assert isinstance(one_cpu, RayExecutor) and one_cpu.run(units[:1])[0].value == 1
        one_cpu.close()
        assert ray_executor.run(units[-1:])[0].value == 7
    assert [o.key for o in outcomes] == [u.key for u in units]
    assert outcomes[0].value == 1 and outcomes[0].node in two_nodes
    assert outcomes[1].error == "ValueError: invalid literal for int() with base 10: 'x'"
    assert not outcomes[2].ok and "died" in outcomes[2].error.lower()
    assert outcomes[3] == Outcome("good", 7, node=outcomes[3].node, wall_s=outcomes[3].wall_s)
    with pytest.raises(ValueError, match="--unit-cpus 2: no node of the Ray cluster has that many CPUs"):
        RayExecutor(cpus=2).run(units[:1])


def test_units_land_on_both_nodes(two_nodes):
    """Two units of one CPU that overlap in time on two one-CPU nodes run one on each."""
    start = time.perf_counter()
    outcomes = RayExecutor().run([Unit(f"wait{k}", time.sleep, (3.0,)) for k in range(2)])
    assert all(o.ok for o in outcomes)
    assert {o.node for o in outcomes} == two_nodes and len(two_nodes) == 2
    assert time.perf_counter() - start < 2 * 3.0 + 5  # side by side, not one after the other


@pytest.mark.parametrize("address", ["auto", "10.0.0.5:6379", "ray://head.cluster:10001", " localhost:6379 "])
def test_ray_addresses_in_ray_init_forms_pass(address):
    assert check_address(address) == address.strip()


@pytest.mark.parametrize("address", ["", "head", "http://head:6379", "head:0", "head:70000", "head:port"])
def test_other_addresses_are_refused(address):
    with pytest.raises(ValueError, match="is not a Ray address: auto, HOST:PORT or ray://HOST:PORT"):
        check_address(address)


def test_bad_executor_options_are_refused(monkeypatch):
    assert isinstance(executor(), SerialExecutor)
    with pytest.raises(ValueError, match="--unit-cpus needs --ray or --ray-address"):
        executor(cpus=2)
    for cpus in (0, 1.5, True):
        with pytest.raises(ValueError, match="--unit-cpus must be a positive integer"):
            RayExecutor(cpus=cpus)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    with pytest.raises(ValueError, match=r"Ray is not installed: pip install 'predkin\[ray\]'"):
        executor(ray=True)
    with pytest.raises(ValueError, match="is not a Ray address"):  # the options are checked first
        executor(address="head")
