"""Where the chunks of a study run: this process, local processes, or a Dask cluster.

Every executor maps :func:`~trackloop.montecarlo.trials.run_chunk` over chunk ids and yields
each :class:`~trackloop.montecarlo.trials.ChunkOutput` as it finishes (in any order); the
caller writes it. Work is submitted in chunk order with a bounded number in flight (twice the
workers), so memory is bounded by the chunk size and the workers, not by the trial count, and
closing the generator (an early stop, Ctrl-C) cancels what has not started. A chunk's rows do
not depend on the executor (:mod:`trackloop.montecarlo.trials`).

- :class:`InProcess` -- one chunk after the other, here;
- :class:`LocalProcesses` -- :class:`concurrent.futures.ProcessPoolExecutor` (``forkserver``
  where the system has it, else ``spawn``; never ``fork`` from a threaded parent);
- :class:`DaskExecutor` -- a ``distributed`` scheduler at an address (an existing cluster:
  dask-jobqueue, dask-kubernetes, ``dask scheduler``), or a ``LocalCluster`` of worker
  processes bound to 127.0.0.1 with no dashboard.

Local worker processes are capped at :data:`MAX_WORKERS_PER_CORE` per core
(:func:`max_local_workers`), and none outlives the study's process: closing the generator with
chunks still running (an early stop, an error, Ctrl-C, SIGTERM) ends the workers at once instead
of waiting for their chunks, and each worker of :class:`LocalProcesses` ends itself as soon as
the process that started the study is gone, even by ``kill -9`` (a thread of the worker waits on
a pidfd of that process; its parent is the forkserver, which lives as long as its workers, so
``PR_SET_PDEATHSIG`` would not do). The forkserver and multiprocessing's resource tracker then
end by themselves. Dask's worker processes end with their nanny's process by ``distributed``'s
own means.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import select
import signal
import threading
import time
import uuid
from collections.abc import Generator, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from itertools import islice
from typing import Any

from trackloop.errors import InputError
from trackloop.montecarlo.trials import ChunkOutput, Plan, run_chunk

#: Seconds to wait for a Dask scheduler, and for a cluster to close.
DASK_CONNECT_TIMEOUT_S = 30.0
DASK_CLOSE_TIMEOUT_S = 20.0
#: Seconds to wait for a cluster to close after an error or an interruption (its worker
#: processes end with this process anyway).
DASK_ABORT_TIMEOUT_S = 3.0
#: Largest number of local worker processes per core (a documented cap).
MAX_WORKERS_PER_CORE = 4
#: Seconds a terminated worker process gets before it is killed.
WORKER_TERMINATE_S = 2.0


def cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def max_local_workers() -> int:
    """The cap on local worker processes: :data:`MAX_WORKERS_PER_CORE` per core."""
    return MAX_WORKERS_PER_CORE * cores()


def check_local_workers(value: object, option: str) -> int:
    """``value`` as a worker count in ``1..max_local_workers()``, or :class:`InputError`
    naming ``option``, the cores and the cap."""
    from trackloop.validate import whole

    n = whole(value, option, minimum=1)
    cap = max_local_workers()
    if n > cap:
        raise InputError(
            f"{option} {n}: {n:,} worker processes for {cores()} cores (the cap is "
            f"{MAX_WORKERS_PER_CORE} per core); at most {cap:,}"
        )
    return n


class Executor:
    """Base: a context manager with :meth:`run`."""

    name = "executor"
    workers = 1

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def run(self, plan: Plan, chunks: Iterable[int]) -> Generator[ChunkOutput, None, None]:
        raise NotImplementedError

    def describe(self) -> str:
        return f"{self.name} ({self.workers} worker{'s' if self.workers != 1 else ''})"


class InProcess(Executor):
    name = "in-process"

    def run(self, plan: Plan, chunks: Iterable[int]) -> Generator[ChunkOutput, None, None]:
        for c in chunks:
            yield run_chunk(plan, c)


#: The plan of a worker process (set once by its initializer).
_WORKER: dict[str, Plan] = {}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - another user's process: the pid was reused
        return False
    return True


def follow_parent(pid: int) -> None:
    """End this process (``os._exit``) as soon as process ``pid`` (the study's) is gone, from a
    daemon thread: it waits on a pidfd of ``pid`` where the system has them (Linux 5.3), else
    polls every 0.2 s."""
    try:
        fd: int | None = os.pidfd_open(pid)
    except ProcessLookupError:
        os._exit(1)
    except (AttributeError, OSError):  # pragma: no cover - no pidfd here
        fd = None

    def watch() -> None:
        if fd is not None:
            with contextlib.suppress(OSError, ValueError):
                select.select([fd], [], [])  # readable once the process has ended
        else:  # pragma: no cover - no pidfd here
            while _alive(pid):
                time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watch, name="trackloop-follow-parent", daemon=True).start()


def _set_plan(plan: Plan, parent: int | None = None) -> None:
    """Worker initializer: end with the study's process ``parent``, leave Ctrl-C to it (a
    terminal sends SIGINT to every process of the group: the study ends its workers itself),
    keep the plan, and run the compiled kernels on one thread (the workers already use every
    core)."""
    if parent is not None:
        follow_parent(parent)
    with contextlib.suppress(ValueError):  # not the main thread: nothing to change
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER["plan"] = plan
    try:
        import numba

        numba.set_num_threads(1)
    except ImportError:  # pragma: no cover - numba is a dependency
        pass


def _run_here(chunk: int) -> ChunkOutput:
    return run_chunk(_WORKER["plan"], chunk)


def _context() -> Any:
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" in methods:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["trackloop.montecarlo.trials"])
        return ctx
    return multiprocessing.get_context("spawn")


def _end_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate the worker processes of ``pool`` (killed if they do not end within
    :data:`WORKER_TERMINATE_S`); ``pool.shutdown`` then finds them gone."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    deadline = time.monotonic() + WORKER_TERMINATE_S
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join(1.0)


class LocalProcesses(Executor):
    """``workers`` processes of this machine (default: every core; at most
    :func:`max_local_workers`)."""

    name = "local processes"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = check_local_workers(workers if workers is not None else cores(), "workers")

    def run(self, plan: Plan, chunks: Iterable[int]) -> Generator[ChunkOutput, None, None]:
        todo = iter(chunks)
        pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=_context(),
            initializer=_set_plan,
            initargs=(plan, os.getpid()),
        )
        pending: set[Future[ChunkOutput]] = set()
        try:
            for c in islice(todo, 2 * self.workers):
                pending.add(pool.submit(_run_here, c))
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
                    nxt = next(todo, None)
                    if nxt is not None:
                        pending.add(pool.submit(_run_here, nxt))
        finally:
            for f in pending:
                f.cancel()
            if any(f.running() for f in pending):  # their rows would not be used: no waiting
                _end_workers(pool)
            pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor(Executor):
    """Chunks as tasks of a ``distributed`` cluster: at ``address`` (``tcp://host:port``),
    or on a new ``LocalCluster`` of ``local_workers`` processes (one thread each) bound to
    127.0.0.1 without dashboards. The workers need this trackloop installed."""

    name = "dask"

    def __init__(self, address: str | None = None, local_workers: int | None = None) -> None:
        if (address is None) == (local_workers is None):
            raise InputError("dask: expected a scheduler address or a local worker count")
        if address is not None:
            check_scheduler_address(address, "address")
        if local_workers is not None:
            local_workers = check_local_workers(local_workers, "local_workers")
        self.address = address
        self.local_workers = local_workers
        self.client: Any = None
        self.cluster: Any = None
        self.workers = local_workers or 0

    def __enter__(self) -> DaskExecutor:
        from distributed import Client, LocalCluster

        if self.local_workers is not None:
            self.cluster = LocalCluster(
                n_workers=self.local_workers,
                processes=True,
                threads_per_worker=1,
                host="127.0.0.1",
                dashboard_address=None,
                protocol="tcp",
                silence_logs=logging.ERROR,
                env={"NUMBA_NUM_THREADS": "1"},  # one process per core already
            )
            target: Any = self.cluster
        else:
            target = self.address
        try:
            self.client = Client(target, timeout=DASK_CONNECT_TIMEOUT_S)
        except OSError as exc:
            self._close_cluster()
            raise InputError(
                f"--scheduler: cannot reach a Dask scheduler at {self.address} within "
                f"{DASK_CONNECT_TIMEOUT_S:g} s ({exc})"
            ) from None
        self.workers = self._threads()
        return self

    def _threads(self) -> int:
        try:
            return int(sum(self.client.nthreads().values()))
        except Exception:  # a scheduler that answers late: no count yet
            return 0

    def describe(self) -> str:
        where = self.address or f"LocalCluster on 127.0.0.1, {self.local_workers} processes"
        threads = f", {self.workers} threads" if self.workers else ""
        return f"dask ({where}{threads})"

    def run(self, plan: Plan, chunks: Iterable[int]) -> Generator[ChunkOutput, None, None]:
        from distributed import as_completed

        client = self.client
        tag = uuid.uuid4().hex[:8]
        plan_f = client.scatter(plan, broadcast=True, hash=False)
        todo = iter(chunks)

        def submit(c: int) -> Any:
            return client.submit(run_chunk, plan_f, c, key=f"trackloop-chunk-{tag}-{c}", pure=False)

        limit = max(4, 2 * self.workers)
        live = {submit(c) for c in islice(todo, limit)}
        queue = as_completed(list(live))
        try:
            for fut in queue:
                live.discard(fut)
                result = fut.result()
                fut.release()
                yield result
                limit = max(4, 2 * self._threads())  # an adaptive cluster grows and shrinks
                for c in islice(todo, max(0, limit - len(live))):
                    f = submit(c)
                    live.add(f)
                    queue.add(f)
        finally:
            if live:
                client.cancel(list(live))

    def _close_cluster(self, timeout: float = DASK_CLOSE_TIMEOUT_S) -> None:
        if self.cluster is not None:
            cluster, self.cluster = self.cluster, None
            cluster.close(timeout=timeout)

    def __exit__(self, *exc: object) -> None:
        failed = exc[0] is not None  # an error or an interruption: close quickly
        timeout = DASK_ABORT_TIMEOUT_S if failed else DASK_CLOSE_TIMEOUT_S
        try:
            if self.client is not None:
                client, self.client = self.client, None
                if failed:
                    with contextlib.suppress(Exception):
                        client.close(timeout=timeout)
                else:
                    client.close(timeout=timeout)
        finally:
            if failed:
                with contextlib.suppress(Exception):
                    self._close_cluster(timeout)
            else:
                self._close_cluster(timeout)


def check_scheduler_address(address: object, option: str) -> str:
    """A Dask scheduler address, ``tcp://host:port`` or ``host:port``, or :class:`InputError`
    naming ``option`` (checked before Dask sees it: Dask answers ``http://...`` or a bare word
    with a ``ValueError``)."""
    from trackloop.hardware.hosts import split_address

    if not isinstance(address, str):
        raise InputError(f"{option}: expected tcp://host:port or host:port, got {address!r}")
    split_address(address, option, schemes=("tcp",))
    return address
