"""The import loop shared by the AV1 and AV2 adapters: shards, worker processes, resume, status table.

Inputs are `Item`s sorted by scene id; `--shard K/N` keeps the K-th of N contiguous blocks of that
order, so the N shard stores concatenated equal the full import. Workers convert fixed batches of items
and the parent appends the results to one `StoreWriter` in input order, batch by batch, so the store
is the same bytes for any worker count. At most `2 * workers` batches are in flight: a slow writer
throttles the workers instead of piling converted scenes up in memory.

Resume. The writer keeps whole parts after a crash and says how many scenes are durable; inputs that
were reported as problems wrote no scene, so they are journalled (index, id, file, reason) in the
writer's partial folder before any later scene is appended. On resume the durable count and the
journal give the exact input to restart from; the journal's problems go back into the report. The
lineage config holds a hash of the input list, so a changed SRC (or option) does not resume: the
writer starts over and the run says why.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from emp_adapters.base import ImportReport, Problem, ProgressCallback
from emp_data.errors import ConfigError, EmpError, InputError
from emp_data.scene import Scene
from emp_data.store import ScenarioStore, StoreWriter, _partial_dir

JOURNAL = "import-problems.jsonl"
BATCH = 16  # items per worker task: amortises inter-process overhead, keeps latency low


@dataclass(frozen=True)
class Item:
    """One input: the scene id it should give, the file the status table names, converter arguments."""

    scene_id: str
    file: str
    args: tuple = ()


Converter = Callable[[Item], tuple[Scene, dict[str, int]]]


def parse_shard(spec: str | None) -> tuple[int, int] | None:
    """'K/N' (1 <= K <= N) -> (K, N)."""
    if not spec:
        return None
    try:
        k, n = (int(p) for p in spec.split("/"))
    except ValueError as err:
        raise ConfigError(f"--shard {spec!r}: expected K/N with integers, e.g. 2/8") from err
    if n < 1 or not 1 <= k <= n:
        raise ConfigError(f"--shard {spec!r}: K must be between 1 and N (shards are numbered 1..N)")
    return k, n


def select_shard(items: Sequence[Item], shard: tuple[int, int] | None) -> list[Item]:
    """The K-th of N contiguous, disjoint blocks of `items` (already in their canonical order)."""
    if shard is None:
        return list(items)
    k, n = shard
    lo = (k - 1) * len(items) // n
    hi = k * len(items) // n
    return list(items[lo:hi])


def dedupe(items: Sequence[Item], report: ImportReport) -> list[Item]:
    """Sort by (scene id, file); later items repeating a scene id are reported, not imported."""
    out: list[Item] = []
    seen: dict[str, str] = {}
    for item in sorted(items, key=lambda it: (it.scene_id, it.file)):
        if item.scene_id in seen:
            report.add_problem(item.scene_id, item.file, f"duplicate scene id (also in {seen[item.scene_id]})")
            continue
        seen[item.scene_id] = item.file
        out.append(item)
    return out


def inputs_digest(items: Sequence[Item]) -> str:
    """A hash of the input list (ids and files), recorded in the lineage so a changed SRC never resumes."""
    h = hashlib.blake2b(digest_size=16)
    for it in items:
        h.update(f"{it.scene_id}\0{it.file}\n".encode())
    return h.hexdigest()


# --- worker side --------------------------------------------------------------------------------
_convert: Converter | None = None


def _init_worker(
    convert: Converter, init: Callable[..., None] | None, initargs: tuple, in_pool: bool = False
) -> None:
    global _convert
    _convert = convert
    if init is not None:
        init(*initargs)
    if in_pool:  # worker processes must not oversubscribe the cores with arrow threads
        import pyarrow as pa

        pa.set_cpu_count(1)


def _convert_batch(batch: list[tuple[int, Item]]) -> list[tuple[int, Scene | None, str | None, dict]]:
    out = []
    for index, item in batch:
        try:
            scene, counters = _convert(item)  # type: ignore[misc]
            out.append((index, scene, None, counters))
        except InputError as err:
            out.append((index, None, _strip_file(str(err), item.file), {}))
        except EmpError as err:
            out.append((index, None, str(err), {}))
        except Exception as err:  # an input our checks did not anticipate: report it, never crash the run
            out.append((index, None, f"unexpected error ({type(err).__name__}: {err}); please report", {}))
    return out


def _strip_file(message: str, file: str) -> str:
    """The status table has a file column: drop a leading 'FILE: ' from the message."""
    prefix = f"{file}: "
    return message[len(prefix) :] if message.startswith(prefix) else message


# --- parent side --------------------------------------------------------------------------------
def _load_journal(path: Path) -> dict[int, Problem]:
    out: dict[int, Problem] = {}
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
            out[int(rec["index"])] = Problem(rec["scene_id"], rec["file"], rec["reason"])
        except (ValueError, KeyError):
            break  # a torn last line after a crash: everything before it is whole
    return out


def _resume_point(n_items: int, problems: dict[int, Problem], durable: int) -> int | None:
    """Index of the first input not yet accounted for, given `durable` scenes and the problem inputs."""
    is_problem = np.zeros(n_items, dtype=bool)
    is_problem[[i for i in problems if i < n_items]] = True
    start = 0
    if durable > 0:
        written_after = np.cumsum(~is_problem)  # scenes written once input i is done
        hit = int(np.searchsorted(written_after, durable))
        if hit >= n_items or written_after[hit] != durable:
            return None  # the partial store holds more scenes than these inputs can give: not ours
        start = hit + 1
    while start < n_items and is_problem[start]:  # journalled problems right after: already reported
        start += 1
    return start


def run_import(
    items: Sequence[Item],
    convert: Converter,
    *,
    out: Path,
    attrs: dict[str, Any],
    report: ImportReport,
    workers: int = 1,
    resume: bool = True,
    overwrite: bool = False,
    init: Callable[..., None] | None = None,
    initargs: tuple = (),
    on_progress: ProgressCallback | None = None,
    log: Callable[[str], None] = print,
    batch: int = BATCH,
) -> ScenarioStore:
    """Convert `items` (canonical order) into the store at `out`; problems go to `report`."""
    if workers < 1:
        raise ConfigError(f"--workers {workers}: must be at least 1")
    out = Path(out)
    partial_existed = _partial_dir(out.absolute()).exists()
    writer = StoreWriter(out, attrs, overwrite=overwrite, resume=resume)
    journal_path = writer.partial / JOURNAL
    start = 0
    journalled: dict[int, Problem] = {}
    if resume and partial_existed:
        journalled = _load_journal(journal_path)
        point = _resume_point(len(items), journalled, writer.scenes_written)
        if point is None:
            log(f"restarting: the interrupted import at {out} does not match these inputs")
            writer.abort()
            writer = StoreWriter(out, attrs, overwrite=overwrite, resume=False)
            journal_path = writer.partial / JOURNAL
            journalled = {}
        elif writer.scenes_written == 0 and not journalled:
            log("starting from the first input: the interrupted import had no finished part "
                "or was made with other inputs or options")
        else:
            start = point
            for i in sorted(j for j in journalled if j < start):
                report.problems.append(journalled[i])
            log(f"resuming: {writer.scenes_written} scenes already written, {start} of {len(items)} inputs done")
    _write_journal(journal_path, {i: p for i, p in journalled.items() if i < start})

    todo = [(i, items[i]) for i in range(start, len(items))]
    batches = [todo[k : k + batch] for k in range(0, len(todo), batch)]
    done = start
    if on_progress is not None:
        on_progress(done, len(items))
    try:
        with open(journal_path, "a", encoding="utf-8") as journal:

            def consume(results: list[tuple[int, Scene | None, str | None, dict]]) -> None:
                nonlocal done
                scenes = []
                for index, scene, reason, counters in results:
                    if scene is None:
                        item = items[index]
                        report.add_problem(item.scene_id, item.file, reason or "unknown problem")
                        journal.write(
                            json.dumps({"index": index, "scene_id": item.scene_id, "file": item.file, "reason": reason})
                            + "\n"
                        )
                        journal.flush()
                        os.fsync(journal.fileno())
                    else:
                        scenes.append(scene)
                        for key, n in counters.items():
                            report.count(key, n)
                writer.append(scenes)
                report.scenes_written += len(scenes)
                done += len(results)
                if on_progress is not None:
                    on_progress(done, len(items))

            if workers == 1 or len(batches) <= 1:
                _init_worker(convert, init, initargs)
                for b in batches:
                    consume(_convert_batch(b))
            else:
                _run_pool(batches, consume, convert, init, initargs, workers)
        store = writer.commit()
        report.scenes_written = len(store)
        return store
    except BaseException as err:
        writer.__exit__(type(err), err, err.__traceback__)  # keeps whole parts for a resume, unlocks
        raise


def _run_pool(batches, consume, convert, init, initargs, workers: int) -> None:
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    with ctx.Pool(workers, initializer=_init_worker, initargs=(convert, init, initargs, True)) as pool:
        pending: deque = deque()
        it = iter(batches)
        for b in it:
            pending.append(pool.apply_async(_convert_batch, (b,)))
            if len(pending) >= 2 * workers:
                break
        while pending:
            results = pending.popleft().get()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.apply_async(_convert_batch, (nxt,)))
            consume(results)


def _write_journal(path: Path, problems: dict[int, Problem]) -> None:
    """Rewrite the journal with the problems already accounted for (later ones will be found again)."""
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        for i in sorted(problems):
            f.write(_journal_line(i, problems[i]))
    tmp.replace(path)


def _journal_line(index: int, p: Problem) -> str:
    return json.dumps({"index": index, "scene_id": p.scene_id, "file": p.file, "reason": p.reason}) + "\n"


def sum_counters(dicts: Sequence[dict[str, int]]) -> dict[str, int]:
    total: Counter = Counter()
    for d in dicts:
        total.update(d)
    return dict(total)
