"""Where independent tasks run: in this process, a local process pool, or a Ray cluster.

Conversion (one task per scene or log) and NAVSIM scoring (one task per chunk of scenes)
hand their work to an executor as ``fn(shared, item)`` calls: ``shared`` is what every task
needs (the adapter, the trajectories), sent once per worker process or put once into Ray's
object store; ``item`` is the task's own argument (a scene id, a chunk of tokens).

* :class:`LocalExecutor` -- ``workers=1`` runs the tasks here, in order; more workers run
  them in a ``spawn`` process pool (not ``fork``: polars and torch start thread pools, and
  a forked child can deadlock on their locks). The workers are the parallelism: each one's
  math libraries start with one thread (:data:`WORKER_THREAD_VARIABLES`, unless the
  environment sets them), as BLAS threads on top of the workers only contend for the same
  cores (OpenBLAS threads spin while they wait).
* :class:`RayExecutor` -- one Ray task per item, on the cluster at ``address`` (``None``:
  the cluster ``RAY_ADDRESS`` names, else a local instance started for the call and shut
  down after it). An instance this process has already started (``ray.init``) is reused and
  left running. Every node must have ``cmmi-bench`` installed and see the input and output
  paths (a shared file system). A ``HOST:PORT`` address with nothing listening is a
  :class:`RayClusterUnreachable` at once (Ray itself would retry for minutes).

Both keep a bounded number of tasks in flight (two per worker, or per CPU of the Ray
cluster), so memory stays bounded by a few results. ``fn`` must be importable by the
workers (a module-level function of the package), and its result picklable.

Examples
--------
>>> from operator import add
>>> sorted(LocalExecutor().imap_unordered(add, 10, [1, 2, 3]))
[11, 12, 13]
>>> LocalExecutor().map(add, 10, [3, 1, 2])
[13, 11, 12]
>>> executor_for(ExecutorKind.local, workers=2)
LocalExecutor(workers=2)
"""

from __future__ import annotations

import contextlib
import enum
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, cast

from cmmi_bench.core.errors import CmmiBenchError, MissingExtra

if TYPE_CHECKING:
    from concurrent.futures import Future

S = TypeVar("S")
T = TypeVar("T")
R = TypeVar("R")

#: Tasks kept in flight per worker (per Ray CPU): enough to hide scheduling gaps, few enough for memory.
IN_FLIGHT_PER_WORKER = 2
#: Thread-count variables of the math libraries, set to 1 for local worker processes unless already set.
WORKER_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: Seconds a Ray cluster's address may take to accept a TCP connection before it counts as unreachable.
CONNECT_TIMEOUT_S = 5.0
_END = object()  # the end of a queue of items (an item may be None)


class ExecutorKind(str, enum.Enum):
    """Which executor runs the tasks (``--executor``)."""

    local = "local"
    ray = "ray"


class Executor(Protocol):
    """Runs ``fn(shared, item)`` for every item."""

    def imap_unordered(self, fn: Callable[[S, T], R], shared: S, items: Sequence[T]) -> Iterator[R]:
        """Results as the tasks finish (completion order)."""
        ...

    def map(self, fn: Callable[[S, T], R], shared: S, items: Sequence[T]) -> list[R]:
        """Results in the order of ``items``."""
        ...


def _in_order(executor: Executor, fn: Callable[[S, T], R], shared: S, items: Sequence[T]) -> list[R]:
    results: dict[int, R] = dict(executor.imap_unordered(_Indexed(fn), shared, list(enumerate(items))))
    return [results[i] for i in range(len(items))]


@dataclass(frozen=True, slots=True)
class _Indexed:
    """``fn`` applied to the item of an ``(index, item)`` pair, the index passed through (picklable)."""

    fn: Callable[[Any, Any], Any]

    def __call__(self, shared: Any, index_item: tuple[int, Any]) -> tuple[int, Any]:
        index, item = index_item
        return index, self.fn(shared, item)


@dataclass(frozen=True, slots=True)
class LocalExecutor:
    """This process (``workers=1``) or a pool of ``workers`` spawned processes on this machine."""

    workers: int = 1

    def imap_unordered(self, fn: Callable[[S, T], R], shared: S, items: Sequence[T]) -> Iterator[R]:
        if self.workers <= 1:
            for item in items:
                yield fn(shared, item)
            return
        # here, not at module level: every command declares --executor, few start a pool
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        with ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            pending: set[Future[R]] = set()
            queue = iter(items)
            with _single_threaded_children():  # the pool spawns its workers as the first tasks go in
                for item in queue:
                    pending.add(pool.submit(fn, shared, item))
                    if len(pending) >= IN_FLIGHT_PER_WORKER * self.workers:
                        break
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    yield future.result()
                    following = next(queue, _END)
                    if following is not _END:
                        pending.add(pool.submit(fn, shared, cast(T, following)))

    def map(self, fn: Callable[[S, T], R], shared: S, items: Sequence[T]) -> list[R]:
        if self.workers <= 1:
            return [fn(shared, item) for item in items]
        return _in_order(self, fn, shared, items)


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """:data:`WORKER_THREAD_VARIABLES` not set in the environment are 1 for the processes started inside."""
    unset = [name for name in WORKER_THREAD_VARIABLES if name not in os.environ]
    os.environ.update(dict.fromkeys(unset, "1"))
    try:
        yield
    finally:
        for name in unset:
            os.environ.pop(name, None)


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise MissingExtra("ray", "ray", "--executor ray") from None
    return ray


class RayClusterUnreachable(CmmiBenchError, ConnectionError):
    """No Ray cluster answers at the address asked for (``--address``, ``RAY_ADDRESS``): a usage error."""

    exit_code = 2

    def __init__(self, address: str, reason: str) -> None:
        super().__init__(
            f"no Ray cluster answers at {address!r} ({reason}): start one there (ray start --head) or fix --address / "
            "RAY_ADDRESS"
        )
        self.address = address
        self.reason = reason

    def __reduce__(self) -> tuple[Any, ...]:
        return type(self), (self.address, self.reason)  # by its fields: the default pickles the message alone


def check_reachable(address: str | None) -> None:
    """Raise :class:`RayClusterUnreachable` when the Ray address asked for has nothing listening.

    ``address`` (``None``: ``RAY_ADDRESS``) of the form ``HOST:PORT`` or ``ray://HOST:PORT`` is
    probed with one TCP connection (:data:`CONNECT_TIMEOUT_S`); ``auto``, ``local`` and no
    address are left to Ray. Only the port is checked, not that a Ray GCS serves it.

    Examples
    --------
    >>> check_reachable("auto")  # Ray resolves it
    >>> check_reachable("127.0.0.1:1")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    cmmi_bench.core.executors.RayClusterUnreachable: no Ray cluster answers at '127.0.0.1:1' (...
    """
    address = os.environ.get("RAY_ADDRESS") if address is None else address
    host, sep, port = (address or "").removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return
    import socket

    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise RayClusterUnreachable(str(address), exc.strerror or type(exc).__name__) from None


def _call(fn: Callable[[S, T], R], shared: S, item: T) -> R:
    """The body of every Ray task (a module-level function, so workers import it by name)."""
    return fn(shared, item)


@dataclass(frozen=True, slots=True)
class RayExecutor:
    """One Ray task per item on the cluster at ``address`` (``None``: ``RAY_ADDRESS`` or a local instance)."""

    address: str | None = None

    def imap_unordered(self, fn: Callable[[S, T], R], shared: S, items: Sequence[T]) -> Iterator[R]:
        if not items:
            return  # nothing to do (a resumed conversion with every scene done): no cluster started
        import logging

        ray = _ray()
        started = not ray.is_initialized()
        if started:
            check_reachable(self.address)
            try:
                ray.init(address=self.address, include_dashboard=False, logging_level=logging.WARNING)
            except ConnectionError as exc:  # "auto" with no cluster running
                raise RayClusterUnreachable(str(self.address or os.environ.get("RAY_ADDRESS")), str(exc)) from None
        pending: list[Any] = []
        try:
            task = ray.remote(_call)
            shared_ref = ray.put(shared)  # one copy in the object store, not one per task
            limit = IN_FLIGHT_PER_WORKER * max(1, int(ray.cluster_resources().get("CPU", 1)))
            queue = iter(items)
            for item in queue:
                pending.append(task.remote(fn, shared_ref, item))
                if len(pending) >= limit:
                    break
            while pending:
                finished, pending = ray.wait(pending, num_returns=1)
                for ref in finished:
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:  # the task's own error (an InputError, say), as raised
                        raise (exc.cause if isinstance(exc.cause, BaseException) else exc) from None
                    yield result
                    following = next(queue, _END)
                    if following is not _END:
                        pending.append(task.remote(fn, shared_ref, following))
        finally:
            for ref in pending:  # left by an error or a consumer that stopped early
                ray.cancel(ref)
            if started:
                ray.shutdown()

    def map(self, fn: Callable[[S, T], R], shared: S, items: Sequence[T]) -> list[R]:
        return _in_order(self, fn, shared, items)


def executor_for(
    kind: ExecutorKind | str, *, workers: int = 1, address: str | None = None
) -> LocalExecutor | RayExecutor:
    """The executor of ``--executor KIND`` (``workers``: local processes; ``address``: the Ray cluster)."""
    kind = ExecutorKind(kind)
    if kind is ExecutorKind.local:
        if address is not None:
            raise ValueError("--address names a Ray cluster: pass it with --executor ray")
        return LocalExecutor(workers)
    if workers != 1:
        raise ValueError("--workers sizes the local process pool; Ray runs as many tasks as the cluster has CPUs")
    _ray()  # a missing extra or an unreachable cluster fails here, before any output is written
    check_reachable(address)
    return RayExecutor(address)
