"""A uniform grid over a map's polyline segments: which segments can lie within `reach` of a point.

The filter's off-lane rule measures each agent's distance to the centre lines of the kept lanes. A
city log's map has ~10^4 lanes and every window of the log shares it, so the grid is built once per map
(`filter._MapIndex`) and each query looks only at the segments registered in the cells around the
agent, instead of every segment of every kept lane. It is an exact prefilter: a segment whose distance
to the point is at most `reach` has its closest point inside its own bounding box and inside the square
of half-size `reach` around the point, so it is registered in one of the cells that square overlaps
(the square is widened by `MARGIN` so that rounding cannot move a boundary case out). The distances
themselves are computed by the caller's own expression on the candidates, so they are bit for bit what
the exhaustive test computes.
"""

from __future__ import annotations

import numpy as np

from emp_data.scene import gather_ranges

CELL = 16.0  # metres: a few split lanes' segments (<= 30 m) per cell
LONG_CELLS = 64  # a segment whose box covers more cells is kept aside and tested against every point
MARGIN = 1e-3  # metres added to every query's reach


class SegmentGrid:
    """Cells (a sorted key per occupied cell, CSR lists of segment indices) over segments a -> b."""

    def __init__(self, ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> None:
        n = len(ax)
        with np.errstate(invalid="ignore"):
            x0 = np.floor(np.minimum(ax, bx) / CELL)
            x1 = np.floor(np.maximum(ax, bx) / CELL)
            y0 = np.floor(np.minimum(ay, by) / CELL)
            y1 = np.floor(np.maximum(ay, by) / CELL)
        finite = np.isfinite(x0) & np.isfinite(x1) & np.isfinite(y0) & np.isfinite(y1)
        nx = np.where(finite, x1 - x0 + 1, 0).astype(np.int64)
        ny = np.where(finite, y1 - y0 + 1, 0).astype(np.int64)
        cells = nx * ny
        long = finite & (cells > LONG_CELLS)
        # non-finite points (none in a valid store) can never be near anything: tested always, to be safe
        self.always = np.flatnonzero(long | ~finite)
        gridded = np.flatnonzero(finite & ~long)
        c = cells[gridded]
        seg = np.repeat(gridded, c)
        k = np.arange(int(c.sum()), dtype=np.int64) - np.repeat(np.cumsum(c) - c, c)
        nyg = np.repeat(ny[gridded], c)
        ix = np.repeat(x0[gridded].astype(np.int64), c) + k // np.maximum(nyg, 1)
        iy = np.repeat(y0[gridded].astype(np.int64), c) + k % np.maximum(nyg, 1)
        key = _key(ix, iy)
        order = np.argsort(key, kind="stable")
        key, self.segments = key[order], seg[order]
        self.keys, self.starts, self.counts = np.unique(key, return_index=True, return_counts=True)
        self.size = n

    def candidates(self, px: np.ndarray, py: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """(point index, segment index) pairs: every segment that can lie within `reach` of each point
        (some pairs more than once, some farther: the caller measures them)."""
        r = reach + MARGIN
        x0, x1 = np.floor((px - r) / CELL).astype(np.int64), np.floor((px + r) / CELL).astype(np.int64)
        y0, y1 = np.floor((py - r) / CELL).astype(np.int64), np.floor((py + r) / CELL).astype(np.int64)
        nx, ny = x1 - x0 + 1, y1 - y0 + 1
        c = nx * ny
        point = np.repeat(np.arange(len(px)), c)
        k = np.arange(int(c.sum()), dtype=np.int64) - np.repeat(np.cumsum(c) - c, c)
        nyp = np.repeat(ny, c)
        key = _key(np.repeat(x0, c) + k // nyp, np.repeat(y0, c) + k % nyp)
        at = np.clip(np.searchsorted(self.keys, key), 0, max(len(self.keys) - 1, 0))
        hit = (self.keys[at] == key) if len(self.keys) else np.zeros(len(key), dtype=bool)
        at, point = at[hit], point[hit]
        counts = self.counts[at]
        segs = self.segments[gather_ranges(self.starts[at], counts)]
        pts = np.repeat(point, counts)
        if len(self.always):
            pts = np.concatenate([pts, np.repeat(np.arange(len(px)), len(self.always))])
            segs = np.concatenate([segs, np.tile(self.always, len(px))])
        return pts, segs


def _key(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    # cells within +-2^31 of the origin (3.4e10 m at 16 m a cell): one int64 per cell
    return (ix << 32) + (iy & 0xFFFFFFFF)
