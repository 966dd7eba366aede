"""The execution layer on a real Dask cluster (a scheduler and 2 worker processes on 127.0.0.1)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from dask_fixtures import dask_cluster, shared_dask_cluster  # noqa: F401 - the fixtures

from emp_data.errors import InputError
from emp_data.execution import map_ordered

_marks: Path | None = None


def _set_marks(folder: str) -> None:
    global _marks
    _marks = Path(folder)


def _square_marked(x: int) -> tuple[int, int]:
    """x*x and the pid that computed it; a file per (unit, pid) says which processes started the unit.

    Early units are slower, so later ones finish first: the order of results must still hold."""
    if _marks is not None:
        (_marks / f"{x}-{os.getpid()}").touch()
    time.sleep(0.05 * (3 - x % 3))
    return x * x, os.getpid()


def _started(marks: Path) -> dict[int, set[int]]:
    out: dict[int, set[int]] = {}
    for f in marks.iterdir():
        unit, pid = map(int, f.name.split("-"))
        out.setdefault(unit, set()).add(pid)
    return out


def test_a_cluster_gives_the_local_results_in_unit_order(shared_dask_cluster, tmp_path):  # noqa: F811
    cluster = shared_dask_cluster
    marks = tmp_path / "marks"
    marks.mkdir()
    local = [r for r, _ in map_ordered(_square_marked, range(20), workers=1)]
    progress: list[tuple[int, int | None]] = []
    remote = list(
        map_ordered(_square_marked, range(20), scheduler=cluster.address, initializer=_set_marks,
                    initargs=(str(marks),), on_done=lambda d, t: progress.append((d, t)))
    )
    assert [r for r, _ in remote] == local == [x * x for x in range(20)]
    pids = {pid for _, pid in remote}
    assert pids == set(cluster.worker_pids())  # both workers ran units, the client none
    assert os.getpid() not in pids
    # the initializer ran on each worker before its units: every unit left its mark
    assert set(_started(marks)) == set(range(20))
    # progress: counts rise to the total, whatever order the futures finished in
    assert progress[-1] == (20, 20)
    assert [d for d, _ in progress] == sorted({d for d, _ in progress})


def test_emp_scheduler_sends_the_same_call_to_the_cluster(shared_dask_cluster, monkeypatch):  # noqa: F811
    cluster = shared_dask_cluster
    monkeypatch.setenv("EMP_SCHEDULER", cluster.address)
    remote = list(map_ordered(_square_marked, range(6), workers=2))
    assert [r for r, _ in remote] == [x * x for x in range(6)]
    assert {pid for _, pid in remote} <= set(cluster.worker_pids())
    # an empty --scheduler runs locally even with EMP_SCHEDULER set
    local = list(map_ordered(_square_marked, range(3), scheduler=""))
    assert {pid for _, pid in local} == {os.getpid()}


def _refuse_seven(x: int) -> int:
    if x == 7:
        raise InputError(f"unit {x}: no scenes in this file")
    return x


def test_a_unit_that_fails_on_the_cluster_raises_its_own_error_here(shared_dask_cluster):  # noqa: F811
    got = []
    with pytest.raises(InputError, match="unit 7: no scenes in this file"):
        for r in map_ordered(_refuse_seven, range(20), scheduler=shared_dask_cluster.address):
            got.append(r)
    assert got == list(range(7))  # everything before the failing unit, in order


def test_a_worker_killed_mid_job_loses_nothing(dask_cluster, tmp_path):  # noqa: F811
    marks = tmp_path / "marks"
    marks.mkdir()
    n = 30
    expected = [x * x for x in range(n)]
    victim = None
    results = []
    for i, (value, pid) in enumerate(
        map_ordered(_square_marked, range(n), scheduler=dask_cluster.address, initializer=_set_marks,
                    initargs=(str(marks),))
    ):
        results.append((value, pid))
        if victim is None and i >= 4:
            # kill a worker while it is running a unit whose result has not come back yet
            deadline = time.monotonic() + 30
            while victim is None and time.monotonic() < deadline:
                for unit, pids in _started(marks).items():
                    if unit > i + 1 and len(pids) == 1:
                        (pid_started,) = pids
                        if pid_started in dask_cluster.worker_pids():
                            victim, lost_unit = pid_started, unit
                            break
                time.sleep(0.01)
            assert victim is not None, "no unit was running on a worker"
            dask_cluster.kill_worker(victim)
    assert [v for v, _ in results] == expected
    survivor = ({pid for _, pid in results} - {victim}).pop()
    # the unit lost with the killed worker was started again on the survivor, which finished it
    assert _started(marks)[lost_unit] == {victim, survivor}
    assert results[lost_unit][1] == survivor
    assert all(pid == survivor for _, pid in results[lost_unit:])


def _cube_with_pid(x: int) -> tuple[int, int]:
    time.sleep(0.002 * (x % 3))  # uneven units: tasks finish out of order
    return x**3, os.getpid()


def test_many_small_units_ride_in_few_tasks_and_come_back_per_unit_in_order(shared_dask_cluster):  # noqa: F811
    from emp_data.execution import units_per_task

    n = 400
    per_task = units_per_task(n, 2)
    assert per_task > 1  # the case under test: several units per cluster task
    progress: list[int] = []
    remote = list(map_ordered(_cube_with_pid, range(n), scheduler=shared_dask_cluster.address,
                              on_done=lambda d, t: progress.append(d)))
    assert [v for v, _ in remote] == [x**3 for x in range(n)]
    # the units of one task ran in one process, one after the other
    for first in range(0, n, per_task):
        assert len({pid for _, pid in remote[first : first + per_task]}) == 1
    assert progress[-1] == n and progress == sorted(progress)


def test_a_unit_that_fails_inside_a_task_keeps_the_units_before_it(shared_dask_cluster):  # noqa: F811
    got = []
    with pytest.raises(InputError, match="unit 7: no scenes in this file"):
        for r in map_ordered(_refuse_seven, range(400), scheduler=shared_dask_cluster.address):
            got.append(r)
    assert got == list(range(7))  # unit 7 sits inside the first task; 0..6 are not lost with it
