"""What every `emp import` command shows: a progress bar while it runs, then the summary (scenes written
and skipped, the first problems, the counters)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from emp_adapters.base import ImportReport, ProgressCallback
from emp_cli.console import progress, rate_text

JSON_HELP = "Print the summary as one JSON object on stdout (progress and notes stay on stderr)."


def import_summary(report: ImportReport, store_path: str | Path | None = None, size_bytes: int | None = None) -> dict:
    """The summary as data: what `--json` prints, every problem included (not only the first 10)."""
    return {
        "store": None if store_path is None else str(store_path),
        "scenes_written": report.scenes_written,
        "skipped": report.skipped,
        "seconds": round(report.seconds, 3),
        "bytes_on_disk": size_bytes,
        "problems": [{"scene": p.scene_id, "file": str(p.file), "reason": p.reason} for p in report.problems],
        "status_table": str(report.status_path(store_path)) if report.problems and store_path is not None else None,
        "counters": dict(sorted(report.counters.items())),
        "notes": list(report.notes),
    }


def print_import_summary(
    report: ImportReport,
    console: Console,
    store_path: str | Path | None = None,
    size_bytes: int | None = None,
    as_json: bool = False,
) -> None:
    if as_json:
        # plain print: rich would wrap long lines and colour the JSON
        print(json.dumps(import_summary(report, store_path, size_bytes), indent=2), flush=True)
        return
    seconds = report.seconds
    rate = report.scenes_written / seconds if seconds > 0 else 0.0
    line = f"[bold]{report.scenes_written}[/] scenes written, [bold]{report.skipped}[/] skipped in {seconds:.1f} s"
    line += f" ({rate:,.1f} scenes/s)"
    if size_bytes is not None and size_bytes >= 0:
        line += f", {size_bytes / 1e6:,.1f} MB on disk"
    if store_path is not None:
        line += f" -> {store_path}"
    console.print(line, highlight=False)
    if report.problems:
        t = Table(title="skipped scenes (first 10; all in the status table)", show_lines=False)
        for col in ("scene", "file", "reason"):
            t.add_column(col, overflow="fold")
        for p in report.problems[:10]:
            t.add_row(p.scene_id, p.file, p.reason)
        console.print(t)
        if store_path is not None:
            console.print(f"status table: {report.status_path(store_path)}", highlight=False)
    if report.counters:
        console.print(
            "counted: " + ", ".join(f"{k} {v:,}" for k, v in sorted(report.counters.items())), highlight=False
        )


def store_size(path: str | Path) -> int | None:
    p = Path(path)
    if not p.is_dir():
        return None
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


@contextmanager
def import_progress(description: str = "importing", unit: str = "scenes") -> Iterator[ProgressCallback]:
    """A rich progress bar, given to an adapter as its `on_progress(done, total)` callback. The bar
    appears at the first call (once the import has its store and inputs), so a run refused before it
    starts (the store is locked, SRC is empty) prints its one-line error and nothing else."""
    t0 = time.perf_counter()
    bar: Progress | None = None
    task = None

    def on_progress(done: int, total: int) -> None:
        nonlocal bar, task
        if bar is None:
            bar = progress(unit)
            bar.start()
            task = bar.add_task(description, total=None, rate="")
        bar.update(task, completed=done, total=total, rate=rate_text(done, time.perf_counter() - t0, unit))

    try:
        yield on_progress
    finally:
        if bar is not None:
            bar.stop()
