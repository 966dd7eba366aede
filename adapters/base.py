"""What every adapter shares: the per-run status table and the plug-in mechanism.

Adapters are registered under the entry-point group `emp.adapters`; each entry point names an
`Adapter` object. `emp import` loads them all at start-up and asks each to add its own subcommand, so
a user's package adds `emp import <name>` by declaring, in its own pyproject.toml:

    [project.entry-points."emp.adapters"]
    mysource = "my_package.adapter:ADAPTER"
"""

from __future__ import annotations

import csv
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path

import typer

from emp_data.errors import InputError

ENTRY_POINT_GROUP = "emp.adapters"


@dataclass(frozen=True)
class Adapter:
    """A source format. `register(import_app)` adds the `emp import <name>` subcommand."""

    name: str
    help: str
    register: Callable[[typer.Typer], None]


def discover_adapters() -> tuple[dict[str, Adapter], list[str]]:
    """Adapters from the entry-point group, and one-line messages for plug-ins that failed to load."""
    found: dict[str, Adapter] = {}
    problems: list[str] = []
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        try:
            adapter = ep.load()
        except Exception as err:  # a broken plug-in must not break the CLI
            problems.append(f"adapter plug-in {ep.name!r} ({ep.value}) failed to load: {type(err).__name__}: {err}")
            continue
        if not isinstance(adapter, Adapter):
            problems.append(f"adapter plug-in {ep.name!r} ({ep.value}) is not an emp_adapters.base.Adapter")
            continue
        if adapter.name in found:
            problems.append(f"adapter name {adapter.name!r} is declared twice; keeping the first ({ep.value} ignored)")
            continue
        found[adapter.name] = adapter
    return found, problems


@dataclass
class Problem:
    scene_id: str
    file: str
    reason: str


@dataclass
class ImportReport:
    """Every scene that could not be converted (with why), plus counters; nothing is dropped silently.

    With `strict=True` the first problem raises an InputError carrying the same message.
    """

    strict: bool = False
    problems: list[Problem] = field(default_factory=list)
    counters: Counter = field(default_factory=Counter)
    scenes_written: int = 0
    started: float = field(default_factory=time.perf_counter)

    def add_problem(self, scene_id: str, file: str | Path, reason: str) -> None:
        problem = Problem(str(scene_id), str(file), reason)
        if self.strict:
            raise InputError(f"{problem.file}: scene {problem.scene_id}: {reason}")
        self.problems.append(problem)

    def count(self, key: str, n: int = 1) -> None:
        if n:
            self.counters[key] += n

    @property
    def skipped(self) -> int:
        return len(self.problems)

    def status_path(self, store_path: str | Path) -> Path:
        p = Path(store_path)
        return p.parent / f"{p.name}.status.csv"

    def write(self, store_path: str | Path) -> Path:
        """Write the status table (scene_id, file, reason) next to the store; returns its path."""
        path = self.status_path(store_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["scene_id", "file", "reason"])
            for p in self.problems:
                w.writerow([p.scene_id, p.file, p.reason])
        tmp.replace(path)
        return path

    def reasons(self) -> Counter:
        return Counter(p.reason.split(":")[0] for p in self.problems)

    def print_summary(self, console, store_path: str | Path | None = None, size_bytes: int | None = None) -> None:
        from rich.table import Table

        seconds = time.perf_counter() - self.started
        rate = self.scenes_written / seconds if seconds > 0 else 0.0
        line = f"[bold]{self.scenes_written}[/] scenes written, [bold]{self.skipped}[/] skipped in {seconds:.1f} s"
        line += f" ({rate:,.1f} scenes/s)"
        if size_bytes is not None and size_bytes >= 0:
            line += f", {size_bytes / 1e6:,.1f} MB on disk"
        if store_path is not None:
            line += f" -> {store_path}"
        console.print(line, highlight=False)
        if self.problems:
            t = Table(title="skipped scenes (first 10; all in the status table)", show_lines=False)
            for col in ("scene", "file", "reason"):
                t.add_column(col, overflow="fold")
            for p in self.problems[:10]:
                t.add_row(p.scene_id, p.file, p.reason)
            console.print(t)
            if store_path is not None:
                console.print(f"status table: {self.status_path(store_path)}", highlight=False)
        if self.counters:
            console.print(
                "counted: " + ", ".join(f"{k} {v:,}" for k, v in sorted(self.counters.items())), highlight=False
            )
