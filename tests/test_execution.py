"""The execution layer hands results back in unit order, whatever the worker count."""

import os

import pytest

from emp_data.errors import ConfigError
from emp_data.execution import map_ordered


def _slow_square(x: int) -> tuple[int, int]:
    # Early units take longest, so with two workers later units finish first: the order must still hold.
    import time

    time.sleep(0.02 * (5 - x % 5))
    return x * x, os.getpid()


def test_results_come_back_in_unit_order_with_any_worker_count():
    one = [r for r, _ in map_ordered(_slow_square, range(12), workers=1)]
    two = list(map_ordered(_slow_square, range(12), workers=2))
    assert one == [x * x for x in range(12)]
    assert [r for r, _ in two] == one
    assert len({pid for _, pid in two}) == 2  # really ran in two processes
    assert all(pid != os.getpid() for _, pid in two)


def test_zero_workers_is_refused():
    with pytest.raises(ConfigError, match="--workers 0"):
        list(map_ordered(_slow_square, range(3), workers=0))


def test_spawned_workers_give_the_same_results_in_the_same_order():
    # spawn: for parents that must not fork (polars' thread pool already running); nothing is inherited
    forked = list(map_ordered(_slow_square, range(6), workers=2))
    spawned = list(map_ordered(_slow_square, range(6), workers=2, start_method="spawn"))
    assert [r for r, _ in spawned] == [r for r, _ in forked] == [x * x for x in range(6)]
    assert all(pid != os.getpid() for _, pid in spawned)
