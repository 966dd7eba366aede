"""Walking a source folder: symlinked folders are followed (datasets are often assembled from links), each
real folder once, so a link back up the tree cannot loop and a folder linked twice is not read twice."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

from emp_adapters.base import ImportReport

LINK_SKIPPED = "symlinked folders skipped (already walked: a loop or a second link)"


def walk_files(src: Path, report: ImportReport | None = None) -> Iterator[tuple[str, list[str]]]:
    """(folder, sorted file names) for `src` (a folder, or one file) and every folder below it."""
    src = Path(src)
    if src.is_file():
        yield str(src.parent), [src.name]
        return
    seen = {os.path.realpath(src)}
    for root, dirs, files in os.walk(src, followlinks=True):
        keep = []
        for d in sorted(dirs):
            real = os.path.realpath(os.path.join(root, d))
            if real in seen:
                if report is not None:
                    report.count(LINK_SKIPPED)
                continue
            seen.add(real)
            keep.append(d)
        dirs[:] = keep
        yield root, sorted(files)
