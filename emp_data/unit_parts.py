"""Durable parts written by the units of a job, wherever they ran, committed in unit order.

A job (an import, a shaping pass) is planned as numbered units. Each unit's task converts its unit and
writes the result straight into the destination's partial folder as one part file named by the unit's
index (`unit-00000042.npz`), written to a temporary name and renamed, so it is there whole or not at all.
A task that dies leaves nothing; a task retried on another worker writes the same part again, under the
same name. What the client receives is only a `UnitResult` (counts, problems): the scenes never travel
through it.

The part also records the unit's problems and counters (`_meta`), so after the client itself is killed,
`--resume` reads what each durable unit found and runs only the units without a part.

A job whose scenes all use one map (fleet logs with one lanes file) writes that map once, as the map part
(`write_map_part`, committed first), and its units' parts refer to it instead of holding a copy.

The commit streams the parts in unit order into the store (`StoreWriter`'s one pass); their row
references start at 0 in each part and are placed there, so the bytes of the store depend only on the
units' contents: not on which process, machine or attempt wrote each part, nor on how many ran at once.
"""

from __future__ import annotations

import json
import os
import re
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emp_data.errors import StoreError
from emp_data.scene import MapData, Scene
from emp_data.store import StoreWriter, map_part_arrays, part_arrays

_NAME = re.compile(r"^unit-(\d{8})\.npz$")
MAP_PART = "shared-map.npz"


def unit_part_name(index: int) -> str:
    return f"unit-{index:08d}.npz"


@dataclass(frozen=True)
class UnitResult:
    """What a unit's task hands back: its index, scenes written, problems and counters."""

    index: int
    scenes: int
    problems: list[tuple[str, str, str]] = field(default_factory=list)  # (scene id, file, reason)
    counters: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps({"index": self.index, "scenes": self.scenes, "problems": self.problems,
                           "counters": self.counters}, sort_keys=True)

    @staticmethod
    def from_json(text: str) -> UnitResult:
        d = json.loads(text)
        return UnitResult(int(d["index"]), int(d["scenes"]), [tuple(p) for p in d["problems"]], dict(d["counters"]))


def write_unit_part(
    parts_dir: str | os.PathLike,
    index: int,
    scenes: list[Scene],
    problems: list[tuple[str, str, str]] | None = None,
    counters: dict[str, int] | None = None,
    shared_map: MapData | None = None,
) -> UnitResult:
    """Write unit `index`'s scenes (and what it found) as one durable part; run by the unit's task.

    `shared_map`: the job's one map (see `write_map_part`), which every scene of the unit uses."""
    result = UnitResult(index, len(scenes), list(problems or []), dict(counters or {}))
    arrays = part_arrays(scenes, shared_map=shared_map)
    arrays["_meta"] = np.frombuffer(result.to_json().encode(), dtype=np.uint8)
    _write_atomically(Path(parts_dir) / unit_part_name(index), arrays, f"unit {index}'s part")
    return result


def write_map_part(parts_dir: str | os.PathLike, shared_map: MapData) -> None:
    """The job's shared map, once, as the part the commit puts first."""
    _write_atomically(Path(parts_dir) / MAP_PART, map_part_arrays(shared_map), "the shared map's part")


def _write_atomically(target: Path, arrays: dict[str, np.ndarray], what: str) -> None:
    # unique per attempt: two attempts of one unit (a worker thought dead that was only slow) never share
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"{target}: cannot write {what}: {err.strerror or err}") from err


def read_unit_result(part: Path) -> UnitResult:
    with np.load(part, allow_pickle=False) as z:
        return UnitResult.from_json(z["_meta"].tobytes().decode())


class UnitStoreWriter(StoreWriter):
    """A store written by the units of a job: tasks write the parts, this client lists and commits them.

    `plan` (e.g. the hash of the input list and the unit size) joins the resume fingerprint: a partial
    folder made for another plan is not resumed. `shared_map`: the job writes a map part (`write_map_part`)
    that its units refer to. Units may be written by any process that sees
    `parts_dir` (local workers, or cluster workers on a shared file system).
    """

    def __init__(
        self, path: str | os.PathLike, attrs: dict[str, Any], *, plan: dict[str, Any], n_units: int,
        shared_map: bool = False, overwrite: bool = False, resume: bool = False,
    ) -> None:
        self.plan = {**plan, "units": n_units, "shared_map": shared_map}
        self.n_units = n_units
        self.shared_map = shared_map
        super().__init__(path, attrs, overwrite=overwrite, resume=resume)

    def _fingerprint(self) -> dict[str, Any]:
        return {**super()._fingerprint(), "plan": self.plan}

    def append(self, scenes) -> None:  # the units write the parts; scenes never pass through here
        raise StoreError(f"{self.final}: a unit store is written by its units (write_unit_part), not append")

    def durable(self) -> dict[int, UnitResult]:
        """The units whose part is already written (after a crash or a kill: what --resume skips)."""
        out: dict[int, UnitResult] = {}
        for p in self.parts_dir.iterdir():
            m = _NAME.match(p.name)
            if p.name == MAP_PART:
                continue
            if m is None:
                if p.name.startswith(".unit-"):
                    p.unlink(missing_ok=True)  # a dead attempt's temporary file
                continue
            index = int(m.group(1))
            if index >= self.n_units:
                raise StoreError(f"{p}: unit {index} is beyond this job's {self.n_units} units")
            try:
                out[index] = read_unit_result(p)
            except (OSError, ValueError, KeyError):
                # parts are renamed into place only when whole, so this is damage: redo the unit
                p.unlink(missing_ok=True)
        return out

    def _parts_to_commit(self) -> tuple[list[Path], bool]:
        parts = [self.parts_dir / unit_part_name(i) for i in range(self.n_units)]
        missing = [i for i, p in enumerate(parts) if not p.exists()]
        if missing:
            raise StoreError(f"{self.final}: cannot commit, {len(missing)} of {self.n_units} units have no part "
                             f"(first: unit {missing[0]}); re-run with --resume to finish them")
        if self.shared_map:
            if not (self.parts_dir / MAP_PART).exists():
                raise StoreError(f"{self.final}: cannot commit, the shared map's part was never written")
            parts.insert(0, self.parts_dir / MAP_PART)
        return parts, True
