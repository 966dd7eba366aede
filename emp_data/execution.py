"""The execution layer: run independent units of work (a source file, a log, a block of scenes) in worker
processes, local or on a Dask cluster, and hand their results back in the units' own order.

Imports and shaping both go through `map_ordered`, so the bytes of a result never depend on how many
workers ran it, on which machines, or in what order they finished: a unit's result is placed by its
index, not by when it arrived. The function and its units must be picklable (a top-level function, plain
data; on a cluster the workers must be able to import the function's module).

- `workers <= 1` runs every unit in this process, with no pool (the reference the parallel runs must
  equal); `workers = N` runs them in N local processes.
- `scheduler="tcp://host:8786"` (or the `EMP_SCHEDULER` environment variable) submits the same units as
  Dask futures to that cluster. A worker that dies mid-task loses nothing: the scheduler hands its units
  to another worker (Dask reschedules the tasks of a lost worker), and a task that raises is retried
  `retries` times before its error reaches the caller.

On a cluster, consecutive units ride in one task (`units_per_task`: about TASKS_PER_THREAD tasks per
worker thread, at most MAX_UNITS_PER_TASK units each), so a job of many small units does not pay a
scheduler round trip per unit. Results still come back per unit and in order, progress counts units,
and a unit that raises ends its task: the units before it keep their results, the task is retried.

At most `prefetch` units per worker (tasks per worker thread on a cluster) are in flight, so memory is
bounded by a few units' results, not by the whole job. `on_done(done, total)` is called in the caller's thread
as units finish, in the order they finish (`total` is None for an iterable of unknown length): the CLI's
progress bar hangs on it.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, TypeVar

from emp_data.errors import ConfigError

U = TypeVar("U")
R = TypeVar("R")

SCHEDULER_ENV = "EMP_SCHEDULER"
_POLL_S = 0.2  # how often a wait for the next result in order looks at what else has finished
_RESIZE_S = 2.0  # how often a cluster job asks the scheduler how many worker threads there are
_CONNECT_TIMEOUT_S = 30.0

Progress = Callable[[int, int | None], None]


def scheduler_address(option: str | None = None) -> str | None:
    """The cluster to run on: `option` (a --scheduler value) if given, else $EMP_SCHEDULER, else None.

    An empty string means "run locally" even where EMP_SCHEDULER is set.
    """
    if option is None:
        option = os.environ.get(SCHEDULER_ENV)
    return option or None


def _pool_context(start_method: str | None = None) -> mp.context.BaseContext:
    # fork: workers inherit what the parent already imported (torch, polars), which makes a pool start in
    # milliseconds instead of seconds; spawn where fork does not exist, or where the caller asks for it
    # (a parent that already ran polars' thread pool should not fork it).
    if start_method is not None:
        return mp.get_context(start_method)
    return mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context("spawn")


def map_ordered(
    fn: Callable[[U], R],
    units: Sequence[U] | Iterable[U],
    *,
    workers: int = 1,
    prefetch: int = 2,
    initializer: Callable[..., None] | None = None,
    initargs: tuple[Any, ...] = (),
    scheduler: str | None = None,
    on_done: Progress | None = None,
    retries: int = 1,
    start_method: str | None = None,
) -> Iterator[R]:
    """Yield `fn(unit)` for every unit, in the units' order, computed locally or on a Dask cluster.

    `scheduler` None reads $EMP_SCHEDULER; "" forces a local run. `workers` is ignored on a cluster (the
    cluster's worker threads are the pool). `initializer(*initargs)` runs once per worker process before
    its first unit (once per job on a cluster worker, which outlives jobs). `start_method`: the local
    pool's ("fork", "spawn"); cluster workers are processes of their own.
    """
    if workers < 1:
        raise ConfigError(f"--workers {workers}: must be at least 1")
    total = len(units) if isinstance(units, Sequence) else None
    address = scheduler_address(scheduler)
    if address is not None:
        yield from _map_on_cluster(fn, units, address, prefetch, initializer, initargs, on_done, total, retries)
    elif workers == 1:
        if initializer is not None:
            initializer(*initargs)
        for done, unit in enumerate(units, start=1):
            result = fn(unit)
            if on_done is not None:
                on_done(done, total)
            yield result
    else:
        yield from _map_in_pool(fn, units, workers, prefetch, initializer, initargs, on_done, total, start_method)


class _Counter:
    """Units finished so far, counted where they finish (a pool's result thread), read by the caller."""

    def __init__(self) -> None:
        self.finished = 0
        self.reported = 0

    def add(self, _result: object = None) -> None:
        self.finished += 1  # only the pool's one result-handler thread writes

    def report(self, on_done: Progress | None, total: int | None) -> None:
        if on_done is not None and self.finished != self.reported:
            self.reported = self.finished
            on_done(self.finished, total)


def _map_in_pool(fn, units, workers, prefetch, initializer, initargs, on_done, total, start_method) -> Iterator:
    ctx = _pool_context(start_method)
    counter = _Counter()
    with ctx.Pool(workers, initializer=initializer, initargs=initargs) as pool:
        pending: deque = deque()  # AsyncResults in unit order; the head is always the next to yield
        it = iter(units)
        limit = max(1, prefetch) * workers
        exhausted = False
        while True:
            while not exhausted and len(pending) < limit:
                unit = next(it, _END)
                if unit is _END:
                    exhausted = True
                    break
                pending.append(pool.apply_async(fn, (unit,), callback=counter.add, error_callback=counter.add))
            if not pending:
                counter.report(on_done, total)
                return
            head = pending[0]
            while not head.ready():
                head.wait(_POLL_S)
                counter.report(on_done, total)
            counter.report(on_done, total)
            pending.popleft()
            yield head.get()


# --- the Dask backend -----------------------------------------------------------------------------
_initialised: set[str] = set()  # jobs whose initializer already ran in this (cluster worker) process
_init_lock = threading.Lock()


class _OnWorker:
    """`fn` with its job's initializer run once per worker process before the first unit.

    Cluster workers are long-lived and run many jobs, so "once" is keyed by a token of this job, not by
    the process as in a local pool.
    """

    def __init__(self, fn: Callable, initializer: Callable | None, initargs: tuple, token: str) -> None:
        self.fn, self.initializer, self.initargs, self.token = fn, initializer, initargs, token

    def __call__(self, unit):
        if self.initializer is not None and self.token not in _initialised:
            with _init_lock:
                if self.token not in _initialised:
                    self.initializer(*self.initargs)
                    _initialised.add(self.token)
        return self.fn(unit)


def connect(address: str, timeout: float = _CONNECT_TIMEOUT_S):
    """A Dask client of the scheduler at `address`, with at least one worker; a clear error otherwise."""
    try:
        from distributed import Client
    except ImportError as err:  # pragma: no cover - distributed is a dependency
        raise ConfigError("--scheduler needs the 'distributed' package (pip install distributed)") from err
    try:
        client = Client(address, timeout=timeout, set_as_default=False)
    except OSError as err:
        raise ConfigError(f"--scheduler {address}: cannot reach the Dask scheduler ({err})") from err
    try:
        client.wait_for_workers(1, timeout=timeout)
    except Exception as err:  # distributed raises TimeoutError or its own
        client.close()
        raise ConfigError(f"--scheduler {address}: the scheduler has no workers after {timeout:.0f} s") from err
    return client


def units_per_task(total: int | None, threads: int) -> int:
    """How many consecutive units one cluster task runs: enough that a job of many small units is not
    dominated by each task's round trips (scheduler, worker, result message), few enough that every
    worker thread gets about TASKS_PER_THREAD tasks, so an uneven last task costs little."""
    if total is None or total <= 0:
        return 1
    return max(1, min(MAX_UNITS_PER_TASK, total // (max(1, threads) * TASKS_PER_THREAD)))


TASKS_PER_THREAD = 8
MAX_UNITS_PER_TASK = 64
HELD_FACTOR = 4  # finished tasks whose results wait for the head of the order, as a multiple of the in-flight limit


class _BatchFailed(Exception):
    """A unit of a batch raised: carries the results of the units before it, and the unit's error."""

    def __init__(self, done: list, error: BaseException) -> None:
        super().__init__(str(error))
        self.done, self.error = done, error

    def __reduce__(self):
        return _BatchFailed, (self.done, self.error)


def _map_on_cluster(fn, units, address, prefetch, initializer, initargs, on_done, total, retries) -> Iterator:
    from distributed import as_completed

    client = connect(address)
    token = uuid.uuid4().hex[:12]
    task = _OnWorker(fn, initializer, initargs, token)
    name = getattr(fn, "__name__", "unit")
    shared = None
    pending: deque = deque()  # (first unit index, its units' count, future) in unit order; the head is next
    finishing = as_completed([], loop=client.loop)  # futures as they finish, pushed by the client's loop
    done = 0  # units reported finished (never decreases, even when a lost result is computed again)
    yielded = 0
    limit_at = -1.0
    limit = 1
    try:
        # The function and its initializer's arguments (a fleet job's shared map: megabytes) go to each
        # worker once, as the result of one task that every unit's task depends on, instead of inside every
        # task's message: workers fetch it from a peer that holds it. Not client.scatter: scattered data has
        # no recipe, so when the worker holding it dies the scheduler cancels every task that needs it
        # ("already forgotten"); a task's result is computed again.
        if _SCATTER_JOB:
            shared = client.submit(_hold, task, key=f"emp-job-{name}-{token}", pure=False, retries=retries)
        per_task = units_per_task(total, sum(client.nthreads().values()))
        it = iter(units)
        exhausted = False
        index = 0

        def fill() -> None:
            """Keep `limit` tasks running or queued: a task that finished before the head of the order
            (whose result waits to be yielded) no longer counts, so no worker idles behind a slow head.
            At most HELD_FACTOR x `limit` results wait in all (they are small: tasks write their parts)."""
            nonlocal exhausted, index, limit, limit_at
            now = time.monotonic()
            if now - limit_at > _RESIZE_S:  # the cluster may grow or shrink while the job runs
                limit = max(1, prefetch) * max(1, sum(client.nthreads().values()))
                limit_at = now
            running = sum(1 for _, _, f in pending if not f.done())
            while not exhausted and running < limit and len(pending) < HELD_FACTOR * limit:
                batch = list(itertools.islice(it, per_task))
                if len(batch) < per_task:
                    exhausted = True
                if not batch:
                    break
                key = f"emp-{name}-{token}-{index}"
                if _SCATTER_JOB:
                    future = client.submit(_run_job, shared, batch, key=key, pure=False, retries=retries)
                else:
                    future = client.submit(_run_batch, task, batch, key=key, pure=False, retries=retries)
                pending.append((index, len(batch), future))
                finishing.add(future)
                index += len(batch)
                running += 1

        while True:
            fill()
            if not pending:
                return
            head_index, count, head = pending[0]
            while not head.done():
                if finishing.is_empty():
                    # a result held by a worker that died is computed again: its future, already seen
                    # finished once, runs again and must be waited for again
                    for _, _, f in pending:
                        if not f.done():
                            finishing.add(f)
                next(finishing)  # blocks until some future finishes (the head among them, sooner or later)
                done = _report_finished(done, yielded, pending, total, on_done)
                fill()
            pending.popleft()
            results, error = _results(head, head_index, count, address)
            head.release()  # let the cluster forget the results now, not when the job ends
            for result in results:
                yielded += 1
                # futures that finished while we waited on others were never waited for: count them too
                done = _report_finished(done, yielded, pending, total, on_done)
                yield result
            if error is not None:
                raise error
    finally:
        if pending:
            client.cancel([f for _, _, f in pending])
        if shared is not None:
            shared.release()
        client.close()


def _report_finished(done: int, yielded: int, pending: deque, total: int | None, on_done: Progress | None) -> int:
    """The finished count (units yielded plus the units of pending futures done), reported when it grew."""
    now = yielded + sum(n for _, n, f in pending if f.done())
    if total is not None:
        now = min(now, total)
    if now > done and on_done is not None:
        on_done(now, total)
    return max(done, now)


_SCATTER_JOB = True  # False sends the job inside every task, as before (benchmarks/bench_scaleout.py --no-scatter)


def _hold(job: _OnWorker) -> _OnWorker:
    """The task whose result is the job itself: the dependency every unit's task names."""
    return job


def _run_job(job: _OnWorker, batch: list):
    """A cluster task: the job (one task's result, fetched once by every worker) applied to consecutive units."""
    return _run_batch(job, batch)


def _run_batch(job: _OnWorker, batch: list) -> list:
    done = []
    for unit in batch:
        try:
            done.append(job(unit))
        except Exception as err:
            # the units before it keep their results (the caller yields them before the error); the task
            # still fails, so the scheduler retries it as it would a single unit
            raise _BatchFailed(done, err) from err
    return done


def _results(future, first: int, count: int, address: str) -> tuple[list, BaseException | None]:
    """The results of a task's units, and the error that stopped it (raised after yielding those)."""
    try:
        return _result(future, first, count, address), None
    except _BatchFailed as failed:
        return failed.done, failed.error


def _result(future, first: int, count: int, address: str) -> list:
    from distributed import KilledWorker

    try:
        return future.result()
    except KilledWorker as err:
        which = f"unit {first}" if count == 1 else f"units {first}-{first + count - 1} (one task)"
        raise ConfigError(
            f"--scheduler {address}: {which} killed every worker that ran it ({err}); it is probably too "
            "large for a worker's memory"
        ) from err


_END = object()
