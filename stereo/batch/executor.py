"""Where the jobs of ``stereo batch`` and ``stereo tune`` run: local worker
processes, or a Dask distributed cluster.

Owns :func:`open_executor` and the two executors it gives, which share one
method, ``map_unordered(fn, items)``: apply a picklable module-level
function to every item and yield ``(index, result, error)`` as each ends,
``error`` being a one-line reason when the task could not complete (its
worker died, the cluster lost it). A worker runs one job at a time:

* :class:`LocalExecutor`: a ``concurrent.futures`` pool of ``workers``
  processes, spawned (fresh interpreters: the parent's threads and state are
  never forked). The workers die with the batch (Linux
  ``PR_SET_PDEATHSIG``), so a killed batch leaves no process writing behind
  it; a fork server would not do, as it outlives its clients' parent. A
  worker that dies (out of memory, a crash) breaks the pool; the jobs it
  took down are then re-run one at a time, each in a fresh process, so that
  only the job that kills its worker fails.
* :class:`DaskExecutor`: ``dask.distributed`` (the optional extra ``dist``),
  on a ``LocalCluster`` of ``workers`` single-threaded worker processes
  (``scheduler="local"``) or on a running scheduler at an address. There a
  worker runs as many jobs at once as it has threads (start workers with
  ``dask worker ADDRESS --nthreads 1`` to keep one per worker), and the
  workers must see the same paths as the client (a shared file system).
  Dask's nannies set ``MALLOC_TRIM_THRESHOLD_`` in their workers'
  environment, which slows a run about fourfold; the LocalCluster is
  started without it, and workers of a cluster of your own should be too
  (``DASK_DISTRIBUTED__NANNY__PRE_SPAWN_ENVIRON__MALLOC_TRIM_THRESHOLD_=None``
  in the environment of ``dask worker``).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from stereo.errors import InputError, first_line
from stereo.memory import keep_freed_memory

# How long a scheduler address may take to answer, and to show a worker.
CONNECT_TIMEOUT_S = 10.0
_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
# Dask starts its worker processes with this glibc setting, which makes every
# large array an mmap of fresh pages, and a run of sample_pairs/hills takes
# several times longer with it (stereo.memory says why). The LocalCluster is
# started without it.
_SLOW_MALLOC = "MALLOC_TRIM_THRESHOLD_"
_WORKER_DIED = "its worker process died while running it (killed, or out of memory)"
# Tasks submitted ahead per worker: enough to keep each busy, few enough that
# their results (yielded as they end, then let go) stay few.
IN_FLIGHT = 2

Outcome = tuple[int, Any, str | None]


def _start_worker() -> None:
    """Worker initialiser: the allocator setting of the command line
    (:mod:`stereo.memory`), and death with the parent."""
    keep_freed_memory()
    _die_with_parent()


def _die_with_parent() -> None:
    """Have the kernel kill this process when its parent (the batch) dies."""
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the request was in place
        os._exit(1)


def _outcome(i: int, future) -> Outcome:
    exc = future.exception()
    return (i, future.result(), None) if exc is None else (i, None, first_line(exc))


class LocalExecutor:
    """A pool of ``workers`` local processes, one job each at a time."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.description = f"{workers} local process{'es' if workers != 1 else ''}"
        self._context = multiprocessing.get_context("spawn")

    def _pool(self, workers: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=workers, mp_context=self._context, initializer=_start_worker)

    def map_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        """Yield ``(index, result, error)`` for every item, in the order they end.

        At most :data:`IN_FLIGHT` tasks per worker are submitted at a time,
        and a result is let go once yielded: the results of a large pair's
        tiles (a DEM tile is tens of MB) never pile up in the parent."""
        items = list(items)
        if not items:
            return
        queue = list(enumerate(items))[::-1]  # popped from the end: in order
        broken: list[int] = []
        with self._running(self._pool(self.workers)) as pool:
            pending: dict = {}
            while queue or pending:
                while queue and not broken and len(pending) < IN_FLIGHT * self.workers:
                    i, item = queue.pop()
                    try:
                        pending[pool.submit(fn, item)] = i
                    except BrokenProcessPool:
                        broken.append(i)
                if not pending:
                    break
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    i = pending.pop(future)
                    if isinstance(future.exception(), BrokenProcessPool):
                        broken.append(i)
                    else:
                        yield _outcome(i, future)
                    del future
        for i in sorted(broken):
            with self._running(self._pool(1)) as solo:
                future = solo.submit(fn, items[i])
                yield (i, None, _WORKER_DIED) if isinstance(future.exception(), BrokenProcessPool) else \
                    _outcome(i, future)
        if queue:  # the pool broke before these were submitted: a fresh pool for them
            rest = [i for i, _ in reversed(queue)]
            for k, result, error in self.map_unordered(fn, [items[i] for i in rest]):
                yield rest[k], result, error

    @staticmethod
    @contextlib.contextmanager
    def _running(pool: ProcessPoolExecutor) -> Iterator[ProcessPoolExecutor]:
        """``pool``, shut down at the end: waiting for it after a normal end,
        cancelling what has not started when the caller stops early."""
        try:
            yield pool
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)

    def close(self) -> None:
        """Nothing to release: each ``map_unordered`` owns its pool."""


class DaskExecutor:
    """Jobs on a Dask distributed cluster: a new ``LocalCluster`` of
    ``workers`` single-threaded processes (``scheduler="local"``), or the
    running scheduler at ``scheduler`` (``tcp://host:8786``)."""

    def __init__(self, scheduler: str, workers: int, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
        try:
            import distributed
        except ImportError:
            raise InputError("--scheduler needs dask.distributed, the optional extra `dist`: "
                             "pip install 'stereo[dist]' (or run without --scheduler: local processes)") from None
        self._distributed = distributed
        self._cluster = None
        if scheduler == "local":
            import dask

            with dask.config.set({f"distributed.nanny.pre-spawn-environ.{_SLOW_MALLOC}": None}):  # None unsets it
                self._cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                         dashboard_address=None, silence_logs=logging.ERROR)
            self._client = distributed.Client(self._cluster)
            where = f"a Dask LocalCluster of {workers} worker process{'es' if workers != 1 else ''}"
        else:
            try:
                self._client = distributed.Client(scheduler, timeout=timeout_s)
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"--scheduler {scheduler}: no Dask scheduler answers there ({first_line(exc)}); "
                                 "expected the address of a running `dask scheduler`, e.g. tcp://host:8786, "
                                 "or `local` to start a LocalCluster") from None
            try:
                self._client.wait_for_workers(1, timeout=timeout_s)
            except (OSError, TimeoutError) as exc:
                self.close()
                reason = first_line(exc)
                raise InputError(f"--scheduler {scheduler}: the scheduler answers but has no worker ({reason}); "
                                 f"start one with `dask worker {scheduler} --nthreads 1`") from None
            where = f"the Dask scheduler at {scheduler}"
        self._client.run(keep_freed_memory)  # on every worker; Dask's own setting is the opposite
        self.workers = max(1, sum(self._client.nthreads().values()))
        self.description = f"{where} ({self.workers} thread{'s' if self.workers != 1 else ''})"

    def map_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        """Yield ``(index, result, error)`` for every item, in the order they
        end; as :meth:`LocalExecutor.map_unordered`, at most
        :data:`IN_FLIGHT` tasks per worker at a time."""
        items = list(items)
        if not items:
            return
        queue = list(enumerate(items))[::-1]  # popped from the end: in order
        index: dict = {}
        running = self._distributed.as_completed()

        def submit() -> None:
            i, item = queue.pop()
            future = self._client.submit(fn, item, pure=False)
            index[future.key] = i
            running.add(future)

        for _ in range(min(len(queue), IN_FLIGHT * self.workers)):
            submit()
        try:
            for future in running:
                i = index.pop(future.key)
                if future.status == "error":
                    yield i, None, first_line(future.exception())
                elif future.status == "cancelled":
                    yield i, None, "the cluster cancelled it"
                else:
                    yield i, future.result(), None
                future.release()  # the cluster lets the result go
                if queue:
                    submit()
        except BaseException:
            self._client.cancel(list(running.futures))
            raise

    def close(self) -> None:
        """Disconnect, and stop the LocalCluster if this executor started it."""
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


def check_workers(workers: int | None) -> int:
    """``workers`` (None: the cores), after checking it is an integer >= 1;
    called before anything is made, so a bad value leaves nothing behind."""
    if workers is None:
        return os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"--workers: expected an integer >= 1, got {workers!r}")
    return workers


@contextlib.contextmanager
def open_executor(workers: int | None = None, scheduler: str | None = None,
                  timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[LocalExecutor | DaskExecutor]:
    """The executor for ``--workers`` and ``--scheduler``, closed at the end.

    Parameters
    ----------
    workers : int or None
        Local processes (or LocalCluster workers); None: the number of cores.
        Ignored for a scheduler address, whose cluster has its own workers.
    scheduler : str or None
        None: local processes; ``"local"``: a Dask LocalCluster; otherwise
        the address of a running Dask scheduler.
    timeout_s : float
        How long a scheduler address may take to answer.
    """
    workers = check_workers(workers)
    executor = LocalExecutor(workers) if scheduler is None else DaskExecutor(scheduler, workers, timeout_s)
    try:
        yield executor
    finally:
        executor.close()
