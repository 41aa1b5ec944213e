"""Independent units of work, run one after another in this process or as Ray tasks.

A study (a sweep's conditions, say) is a list of :class:`Unit`: a key, a module-level function
and its arguments. An executor runs them and returns one :class:`Outcome` per unit, in the
units' order: the function's value, or the error it raised, while the other units go on.

- :class:`SerialExecutor`, the default: the units in order, in this process; Ray is not imported.
- :class:`ProcessExecutor`: the units in a pool of processes of this machine, for units that use
  one core each (an OpenSim replay: OpenSim is single-threaded).
- :class:`RayExecutor`: each unit a Ray task of ``cpus`` CPUs, on a local Ray instance or on the
  cluster at ``address``. A unit that kills its worker (a crash in native code, the memory
  killer) is reported failed and not retried within the run: rerunning the study retries it,
  as it does a unit that failed serially.

Units are seeded and deterministic and write their own run folders, so an executor changes
where and when a unit runs, not what it computes. The driver opens the study's folder; every
node must reach it (a shared file system on a cluster), and ``run(..., shared=FILE)`` makes each
unit check that it sees ``FILE``, written there by the driver, and fail naming its node if not.

Threads: :func:`cores` is how many cores one predkin process uses (the rollout engine's and the
vector env's thread pools, a reference's parallel guesses): ``$PREDKIN_THREADS`` if set, else
every core of the machine. A Ray task sets it to the CPUs Ray assigned it, so MuJoCo's thread
pools inside workers do not oversubscribe a node. ``executor.sized(cpus)`` is the executor for
units of ``cpus`` cores each (an OpenSim replay: one): on Ray, tasks of that many CPUs; on this
machine, a pool of processes sharing its cores.

Progress: one tqdm line for the whole study (units done of all, elapsed and time left, and how
many run, wait and failed; on Ray, running is the units that fit the cluster's CPUs).
"""
from __future__ import annotations

import copy
import os
import platform
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

THREADS_VARIABLE = "PREDKIN_THREADS"
"""An environment variable: the cores one predkin process may use (a Ray task's CPUs)."""

ADDRESS = re.compile(r"^(auto|(ray://)?[A-Za-z0-9_.-]+:\d{1,5})$")


def cores() -> int:
    """The cores this process uses: ``$PREDKIN_THREADS`` (a positive integer) or the machine's."""
    value = os.environ.get(THREADS_VARIABLE, "").strip()
    if not value:
        return os.cpu_count() or 1
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"${THREADS_VARIABLE} must be a positive integer, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Unit:
    """One independent piece of a study: ``function(*args)``, named ``key`` (unique in the study).
    ``function`` is importable by its module and name (Ray's workers import it)."""

    key: str
    function: Callable
    args: tuple = ()


@dataclass(frozen=True)
class Outcome:
    """What became of a unit: its ``value``, or ``error`` ('Type: message'); where it ran (``node``:
    the host serially, Ray's node id on Ray) and for how long."""

    key: str
    value: object = None
    error: str | None = None
    node: str = ""
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


def _message(err: BaseException) -> str:
    lines = [line for line in str(err).splitlines() if line.strip()]
    return f"{type(err).__name__}: {lines[0] if lines else ''}".rstrip(": ")


def _call(unit: Unit, shared: str | None, node: str) -> Outcome:
    start = time.perf_counter()
    try:
        if shared is not None and not Path(shared).exists():
            raise FileNotFoundError(f"{shared} is not visible on node {node}: put the study's folder (--out) and "
                                    "the reference cache on a file system every node reaches")
        value = unit.function(*unit.args)
    except Exception as err:  # noqa: BLE001 - one unit's failure is reported, the others go on
        return Outcome(unit.key, error=_message(err), node=node, wall_s=time.perf_counter() - start)
    return Outcome(unit.key, value, node=node, wall_s=time.perf_counter() - start)


class _Progress:
    """The study's one progress line."""

    def __init__(self, total: int, enabled: bool, slots: int):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc="units", unit="unit", disable=not enabled, dynamic_ncols=True)
        self.total, self.slots, self.failed = total, max(1, slots), 0

    def show(self, finished: int, refresh: bool = True) -> None:
        pending = self.total - finished
        running = min(pending, self.slots)
        self.bar.set_postfix_str(f"running {running}, waiting {pending - running}, failed {self.failed}",
                                 refresh=refresh)

    def done(self, outcome: Outcome, finished: int, on_done: Callable[[Outcome, int], None] | None) -> None:
        from tqdm import tqdm

        self.failed += not outcome.ok
        if on_done is not None:
            with tqdm.external_write_mode():
                on_done(outcome, finished)
        self.show(finished, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def _check_keys(units: list[Unit]) -> None:
    keys = [unit.key for unit in units]
    if len(set(keys)) < len(keys):
        raise ValueError(f"unit keys repeat: {sorted({k for k in keys if keys.count(k) > 1})}")


def units_record(outcomes: Iterable[Outcome], kept: Iterable[str] = ()) -> dict:
    """A study's ``units`` record (summary.json): per unit, where and how long it ran and its error;
    ``kept``: the keys of units kept from an earlier run of the study, ``{"reused": True}``."""
    record = {key: {"reused": True} for key in kept}
    record.update({o.key: {"reused": False, "node": o.node, "wall_s": o.wall_s, "error": o.error} for o in outcomes})
    return record


def failures(outcomes: Iterable[Outcome]) -> dict:
    """Unit key -> error, for the units that failed."""
    return {o.key: o.error for o in outcomes if not o.ok}


def logger(log: Callable[[str], None], headline: Callable[[object], str]) -> Callable[[Outcome, int], None]:
    """An ``on_done`` that logs 'KEY: headline(value) (N s)' for a unit that ended, 'KEY: unit
    failed: ERROR' for one that did not."""
    def on_done(outcome: Outcome, finished: int) -> None:
        if outcome.ok:
            log(f"{outcome.key}: {headline(outcome.value)} ({outcome.wall_s:.0f} s)")
        else:
            log(f"{outcome.key}: unit failed: {outcome.error}")

    return on_done


class _LocalExecutor:
    """An executor of this machine: nothing to start or stop."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


class SerialExecutor(_LocalExecutor):
    """The units one after another in this process, in order (every core for each)."""

    name = "serial"
    in_process = True
    """Units run in this process, so their own progress bars reach this terminal."""

    def sized(self, cpus: int) -> "SerialExecutor | ProcessExecutor":
        """The executor for units of ``cpus`` cores each: a pool of processes sharing this
        machine's cores (:func:`cores`) if more than one such unit fits, else this one."""
        workers = cores() // _check_cpus(cpus)
        return ProcessExecutor(workers) if workers > 1 else self

    def run(self, units: list[Unit], shared=None, on_done: Callable[[Outcome, int], None] | None = None,
            progress: bool = False) -> list[Outcome]:
        """Every unit's outcome, in order; ``on_done(outcome, finished)`` hears each as it ends."""
        _check_keys(units)
        bar, outcomes = _Progress(len(units), progress, 1), []
        try:
            bar.show(0)
            for unit in units:
                outcomes.append(_call(unit, None if shared is None else str(shared), platform.node()))
                bar.done(outcomes[-1], len(outcomes), on_done)
        finally:
            bar.close()
        return outcomes


def _check_cpus(cpus) -> int:
    if isinstance(cpus, bool) or not isinstance(cpus, int) or cpus < 1:
        raise ValueError(f"--unit-cpus must be a positive integer, got {cpus!r}")
    return cpus


def _set_threads(threads: int) -> None:
    os.environ[THREADS_VARIABLE] = str(threads)


class ProcessExecutor(_LocalExecutor):
    """The units in a pool of ``workers`` fresh processes of this machine (None: one per core of
    :func:`cores`), each with that many cores' share of threads; ``on_done`` hears the units in the
    order they end. A unit that kills its process is reported failed, as are the units that were
    still to run in the broken pool."""

    name = "processes"
    in_process = False

    def __init__(self, workers: int | None = None):
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        self.workers = workers

    def sized(self, cpus: int) -> "ProcessExecutor":
        """The pool for units of ``cpus`` cores each: as many processes as such units fit in :func:`cores`."""
        return ProcessExecutor(max(1, cores() // _check_cpus(cpus)))

    def run(self, units: list[Unit], shared=None, on_done: Callable[[Outcome, int], None] | None = None,
            progress: bool = False) -> list[Outcome]:
        """Every unit's outcome, in the units' order."""
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        _check_keys(units)
        if not units:
            return []
        workers = min(len(units), self.workers or cores())
        outcomes: list[Outcome | None] = [None] * len(units)
        bar, node = _Progress(len(units), progress, workers), platform.node()
        # Fresh interpreters (spawn): no copy of the driver's MuJoCo thread pools.
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_set_threads,
                                 initargs=(max(1, cores() // workers),)) as pool:
            futures = {pool.submit(_call, unit, None if shared is None else str(shared), node): k
                       for k, unit in enumerate(units)}
            try:
                bar.show(0)
                for finished, future in enumerate(as_completed(futures), 1):
                    k = futures[future]
                    try:
                        outcomes[k] = future.result()
                    except Exception as err:  # noqa: BLE001 - the process died (BrokenProcessPool)
                        outcomes[k] = Outcome(units[k].key, error=_message(err), node=node)
                    bar.done(outcomes[k], finished, on_done)
            finally:
                bar.close()
        return outcomes


def _ray_call(unit: Unit, shared: str | None) -> Outcome:
    """A unit inside a Ray task: its threads are the CPUs Ray gave the task."""
    import ray

    context = ray.get_runtime_context()
    os.environ[THREADS_VARIABLE] = str(max(1, int(context.get_assigned_resources().get("CPU", 1))))
    return _call(unit, shared, context.get_node_id())


def check_address(address: str) -> str:
    """``address`` if it names a Ray cluster as ``ray.init`` takes it (auto, HOST:PORT,
    ray://HOST:PORT), else ValueError."""
    text = address.strip() if isinstance(address, str) else ""
    if not ADDRESS.match(text) or (text != "auto" and not 0 < int(text.rsplit(":", 1)[1]) < 65536):
        raise ValueError(f"--ray-address {address!r} is not a Ray address: auto, HOST:PORT or ray://HOST:PORT")
    return text


def require_ray():
    """The ray module, or ValueError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ValueError("Ray is not installed: pip install 'predkin[ray]'") from None
    return ray


class RayExecutor:
    """Each unit a Ray task of ``cpus`` CPUs: on the cluster at ``address`` (see
    :func:`check_address`), or on a local instance of ``num_cpus`` CPUs (None: every core) that
    the executor starts and stops. Inside ``with``, or :meth:`start` and :meth:`close`; a Ray
    connection made by the caller is used and left open."""

    name = "ray"
    in_process = False

    def __init__(self, address: str | None = None, cpus: int = 1, num_cpus: int | None = None):
        self.address = None if address is None else check_address(address)
        _check_cpus(cpus)
        self.ray = require_ray()
        self.cpus, self.num_cpus, self._started = cpus, num_cpus, False

    def start(self) -> None:
        """Connect (or start the local instance) and check that a node has ``cpus`` CPUs, else ValueError."""
        ray = self.ray
        if not ray.is_initialized():
            try:
                ray.init(address=self.address, num_cpus=None if self.address else self.num_cpus,
                         include_dashboard=False, log_to_driver=False, configure_logging=False)
            except ConnectionError as err:
                raise ValueError(f"--ray-address {self.address}: no Ray cluster answers there "
                                 f"({_message(err)})") from None
            self._started = True
        nodes = self.node_cpus()
        if not nodes or self.cpus > max(nodes):
            self.close()
            raise ValueError(f"--unit-cpus {self.cpus}: no node of the Ray cluster has that many CPUs "
                             f"(its nodes have {nodes})")

    def close(self) -> None:
        if self._started:
            self.ray.shutdown()
            self._started = False

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def sized(self, cpus: int) -> "RayExecutor":
        """This executor with tasks of ``cpus`` CPUs each, on the same connection (use it while this
        one is started; this one closes it)."""
        view = copy.copy(self)
        view.cpus, view._started = _check_cpus(cpus), False
        return view

    def node_cpus(self) -> list[int]:
        """The CPUs of every live node of the cluster."""
        return [int(node["Resources"].get("CPU", 0)) for node in self.ray.nodes() if node.get("Alive")]

    def run(self, units: list[Unit], shared=None, on_done: Callable[[Outcome, int], None] | None = None,
            progress: bool = False) -> list[Outcome]:
        """Every unit's outcome, in the units' order; ``on_done(outcome, finished)`` hears each as it
        ends, in the order they end."""
        _check_keys(units)
        self.start()
        ray, nodes, cpus = self.ray, self.node_cpus(), self.cpus
        task = ray.remote(_ray_call)
        refs = {task.options(num_cpus=cpus, max_retries=0, name=unit.key).remote(
            unit, None if shared is None else str(shared)): k for k, unit in enumerate(units)}
        outcomes: list[Outcome | None] = [None] * len(units)
        bar = _Progress(len(units), progress, sum(n // cpus for n in nodes))
        try:
            bar.show(0)
            pending, finished = list(refs), 0
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    k = refs[ref]
                    try:
                        outcomes[k] = ray.get(ref)
                    except ray.exceptions.RayError as err:  # the worker or its node died
                        outcomes[k] = Outcome(units[k].key, error=_message(err))
                    finished += 1
                    bar.done(outcomes[k], finished, on_done)
        finally:
            bar.close()
        return outcomes


def executor(ray: bool = False, address: str | None = None, cpus: int | None = None):
    """The executor a command's options ask for: Ray on the cluster at ``address``, a local Ray
    instance with ``ray``, else :class:`SerialExecutor`; ``cpus``: each Ray task's CPUs (default 1)."""
    if address is not None or ray:
        return RayExecutor(address, 1 if cpus is None else cpus)
    if cpus is not None:
        raise ValueError("--unit-cpus needs --ray or --ray-address")
    return SerialExecutor()
