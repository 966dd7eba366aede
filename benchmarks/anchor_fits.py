"""How far the anchors of each fit reach, with nothing learned: the figures the default fit was chosen by.

Usage: python benchmarks/anchor_fits.py --train demo-train --eval demo-val,demo-test [--radius 2,3,4,6]
                                        [--max-scenes 4096]

Fits six anchors on the training store by each of `emp_model.anchors.ANCHOR_FITS` (`coverage` also at every
cap in `--radius`, and along the lane ahead: `--set lane_anchors=true`, emp_model/lane_paths.py), then
scores them on each evaluation store as the anchors alone would predict
(`anchors_alone`: mode k's end is its anchor's, equal scores): minFDE6 and MR6 (a miss: no anchor's end
within 2 m), next to constant velocity's, and their ratios. Only the focal agents' final positions are
needed, so this takes seconds, not a training run. The training set is where the anchors come from; pick
a fit on a validation store and report it on the test store. Run with the EMP_HOME of the data (e.g. the
quality benchmark's `bench-out/quality/emp_home`).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from emp_model.anchors import (  # noqa: E402
    ALONG_GRID,
    ANCHOR_FITS,
    COVERAGE_RADIUS_M,
    anchors_from_ends,
    coverage_anchors,
    end_errors,
    focal_ends,
    format_anchors,
)
from emp_model.metrics import MISS_THRESHOLD_M  # noqa: E402

K = 6
LANE = "coverage along the lane"


def score(ends, anchors: np.ndarray, lane: bool = False) -> tuple[float, float]:
    """(minFDE6, MR6) of the anchors alone over the agents of `ends`; with `lane`, the anchors' speeds
    along the lane path."""
    if lane:
        columns = np.abs(ALONG_GRID[None, :] - anchors[:, :1]).argmin(1)
        nearest = ends.lane_errors[:, columns].min(1)
    else:
        nearest = end_errors(ends, anchors[:, 0], anchors[:, 1]).min(1)
    return float(nearest.mean()), float((nearest > MISS_THRESHOLD_M).mean())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", required=True, help="the training store: path or registered name")
    ap.add_argument("--eval", required=True, help="comma-separated stores to score the anchors on")
    ap.add_argument("--radius", default="2,3,4,6", help=f"caps of the coverage fit in metres (default fit: "
                                                        f"{COVERAGE_RADIUS_M:g})")
    ap.add_argument("--max-scenes", type=int, default=4096, help="scenes read per store")
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    from emp_data.datasets import open_store

    print(describe())
    train = focal_ends(open_store(args.train), max_scenes=args.max_scenes, lane=True)
    straight = dataclasses.replace(train, lane_errors=None)  # the same ends, fitted on the extrapolation
    fits: dict[str, np.ndarray] = {}
    for method in ANCHOR_FITS:  # from the ends read once
        fit = anchors_from_ends(straight, K, method)
        fits[f"{method} (default)" if method == ANCHOR_FITS[0] else method] = np.stack([fit.scales, fit.lateral], 1)
    for radius in (float(r) for r in args.radius.split(",") if r.strip()):
        if radius != COVERAGE_RADIUS_M:
            fits[f"coverage, cap {radius:g} m"] = coverage_anchors(straight, K, radius)
    lane_fit = anchors_from_ends(train, K, "coverage")
    fits[LANE] = np.stack([lane_fit.scales, lane_fit.lateral], 1)
    print(f"{len(train.travel):,} training focal agents of {train.read:,} scenes ({args.train})")
    for name, anchors in fits.items():
        print(f"  {name}: {format_anchors(anchors[:, 0], anchors[:, 1])}")
    stores = [s for s in args.eval.split(",") if s.strip()]
    print(f"{'fit':26s}" + "".join(f" {s + ' minFDE6':>24s} {'MR6':>13s}" for s in stores))
    ends = {s: focal_ends(open_store(s), max_scenes=args.max_scenes, lane=True) for s in stores}
    rows = {"constant velocity": np.array([[1.0, 0.0]]), **fits}
    base = {s: score(ends[s], rows["constant velocity"]) for s in stores}
    for name, anchors in rows.items():
        cells = ""
        for s in stores:
            fde, mr = score(ends[s], anchors, lane=name == LANE)
            cells += f" {fde:16.3f} ({fde / base[s][0]:.2f}x) {mr:6.3f} ({mr / base[s][1]:.2f}x)"
        print(f"{name:26s}{cells}")


if __name__ == "__main__":
    main()
