"""The execution layer: run independent units of work (a source file, a log, a block of scenes) in worker
processes, and hand their results back in the units' own order.

Imports and shaping both go through `map_ordered`, so the bytes of a result never depend on how many
workers ran it or in what order they finished: a unit's result is placed by its index, not by when it
arrived. The function and its units must be picklable (a top-level function, plain data).

`workers <= 1` runs every unit in this process, with no pool (the reference the parallel runs must
equal). At most `prefetch` units per worker are in flight, so memory is bounded by a few units' results,
not by the whole job.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, TypeVar

from emp_data.errors import ConfigError

U = TypeVar("U")
R = TypeVar("R")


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
    start_method: str | None = None,
) -> Iterator[R]:
    """Yield `fn(unit)` for every unit, in the units' order, computed by `workers` processes."""
    if workers < 1:
        raise ConfigError(f"--workers {workers}: must be at least 1")
    if workers == 1:
        if initializer is not None:
            initializer(*initargs)
        for unit in units:
            yield fn(unit)
        return
    ctx = _pool_context(start_method)
    with ctx.Pool(workers, initializer=initializer, initargs=initargs) as pool:
        pending: list = []  # AsyncResults in unit order; the head is always the next to yield
        it = iter(units)
        limit = max(1, prefetch) * workers
        exhausted = False
        while True:
            while not exhausted and len(pending) < limit:
                unit = next(it, _END)
                if unit is _END:
                    exhausted = True
                    break
                pending.append(pool.apply_async(fn, (unit,)))
            if not pending:
                return
            yield pending.pop(0).get()


_END = object()
