"""What every adapter shares: the converter interface of a plug-in and the run's report (status table).

An adapter is a converter: a function that imports a source into a store and returns its
`ImportReport`, taking an optional `on_progress(done, total)` callback. It knows nothing of the command
line; `emp import` (emp_cli.commands.import_) builds the `emp import <name>` command from the
function's signature and docstring, or uses the Typer command a plug-in ships in its own package.
Adapters are found under the entry-point group `emp.adapters`, each naming an `Adapter` object, so a
user's package adds `emp import <name>` by declaring, in its own pyproject.toml:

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
from typing import Any

from emp_data.errors import InputError

ENTRY_POINT_GROUP = "emp.adapters"

ProgressCallback = Callable[[int, int], None]  # on_progress(done, total): inputs (or rows) done so far


@dataclass(frozen=True)
class Adapter:
    """A source format: its name, a one-line help and its converter.

    `run(...)` imports and returns the run's `ImportReport` (or `(store, report)`); its parameters
    become the command's arguments (no default) and options (with a default), its docstring the
    command's help. A parameter named `on_progress` receives a `ProgressCallback`, one named `log` a
    function for one-line notes; neither is shown. `register(import_app)`, when given, adds the
    command instead: a plug-in that wants its own Typer command ships it from its own package.
    """

    name: str
    help: str
    run: Callable[..., Any] | None = None
    register: Callable[[Any], None] | None = None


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
        if adapter.run is None and adapter.register is None:
            problems.append(f"adapter plug-in {ep.name!r} ({ep.value}) has neither run nor register")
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
    """What a run (or one input of it) could not convert, with why, plus counters and notes; nothing is
    dropped silently. The whole import has one; so has each log while a worker converts it.

    With `strict=True` the first problem raises an InputError carrying the same message.
    """

    strict: bool = False
    problems: list[Problem] = field(default_factory=list)
    counters: Counter = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)  # informational, e.g. unmapped labels (counted once each)
    scenes_written: int = 0
    started: float = field(default_factory=time.perf_counter)

    def add_problem(self, scene_id: str, file: str | Path, reason: str) -> None:
        problem = Problem(str(scene_id), str(file), reason)
        if self.strict:
            scene = f"scene {problem.scene_id}: " if problem.scene_id else ""
            raise InputError(f"{problem.file}: {scene}{reason}")
        self.problems.append(problem)

    def problem(self, file: str | Path, reason: str) -> None:
        """A problem of no one scene yet (a file, a row range): the caller knows the file, not the scene."""
        self.add_problem("", file, reason)

    def merge(self, other: ImportReport) -> None:
        self.problems.extend(other.problems)
        self.notes.extend(other.notes)
        self.counters.update(other.counters)

    def count(self, key: str, n: int = 1) -> None:
        if n:
            self.counters[key] += int(n)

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

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.started
