"""Anchors for the modes: the training set's spread of motion around constant velocity.

With `EMPConfig.residual_to_cv` every mode decodes an offset from the same constant-velocity (CV)
extrapolation, so a short run has to break the modes' symmetry by winner-takes-all before they cover
braking, speeding up or drifting to one side. `EMPConfig.cv_anchor_scales` and `cv_anchor_lateral` give mode
k its own prior instead: the extrapolation's displacement d scaled by s_k, plus l_k times d turned 90
degrees left. This module picks the (s_k, l_k) from the training data, the way anchor-based predictors pick
anchors from their training trajectories. Each focal agent whose extrapolation moves at least
`MIN_TRAVEL_M` gives its true final position in the extrapolation's frame, in units of the extrapolation's
travel: (along, across), so (1, 0) is an agent that kept its speed and direction.

With `EMPConfig.lane_anchors` the anchors lie on the lane ahead instead (emp_model/lane_paths.py): mode k
is s_k times the extrapolation's travel along that path, with no turn, and the coverage fit measures each
end against the path at every speed of the grid (`FocalEnds.lane_errors`).

Two fits (`ANCHOR_FITS`, `TrainConfig.cv_anchor_fit`):

- **coverage** (the default): the K anchors on a grid of (s, l) that minimise the training set's mean
  distance from each end to its nearest anchor, each distance capped at `COVERAGE_RADIUS_M`. The cap is what
  makes this a coverage fit: an end that no anchor comes near costs the same however far it is, so the
  anchors go where they can bring ends within reach of AV2's 2 m miss threshold instead of chasing the
  far tails (which only minFDE6 rewards). Chosen greedily, one anchor at a time, then each anchor
  re-chosen given the others until none moves.
- **quantiles**: s_k the (k + 1/2)/K quantile of `along`, l_k = 0: six speeds, no turn.

On the quality benchmark's validation network, coverage's anchors alone reach 0.81x CV in minFDE6 and
0.81x in MR6, quantiles' 0.85x and 0.90x, coverage along the lane 0.28x and 0.28x (docs/training.md,
*Anchors*).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from emp_data.errors import ConfigError
from emp_model.lane_paths import MIN_TRAVEL_M  # one threshold: the lane path and the fit skip the same agents

ANCHOR_FITS = ("coverage", "quantiles")
MAX_SCENES = 4096  # enough for six anchors to two decimals; the rest of a large store adds nothing
# twice AV2's miss threshold: ends within it count by how near they are, ends beyond it the same
COVERAGE_RADIUS_M = 4.0
# the coverage fit's grid, in units of the extrapolation's travel: speeds 0..2x, turns up to 0.3 to a side
ALONG_GRID = np.round(np.arange(0.0, 2.0001, 0.02), 2)
ACROSS_GRID = np.round(np.arange(-0.3, 0.3001, 0.01), 2)
MAX_SWEEPS = 10


@dataclass(frozen=True)
class AnchorFit:
    """The fitted anchors and what they were fitted on."""

    scales: tuple[float, ...]
    lateral: tuple[float, ...]  # zeros for the quantile fit
    method: str
    used: int  # focal agents whose end entered the fit
    read: int  # scenes read
    skipped_slow: int  # focal agents the extrapolation moves less than MIN_TRAVEL_M
    skipped_unobserved: int  # focal agents without an observed final future step


@dataclass(frozen=True)
class FocalEnds:
    """Each usable focal agent's true end in its extrapolation's frame (module doc), and the counts."""

    along: np.ndarray  # metres along the extrapolation's direction
    across: np.ndarray  # metres to its left
    travel: np.ndarray  # the extrapolation's travel in metres (>= MIN_TRAVEL_M)
    source: str  # the store's path, for messages
    read: int
    skipped_slow: int
    skipped_unobserved: int
    # [agents, len(ALONG_GRID)]: metres from each end to the lane path at each speed of the grid
    # (emp_model/lane_paths.py), when read for lane anchors; None otherwise
    lane_errors: np.ndarray | None = None


def focal_ends(store: Any, *, max_scenes: int = MAX_SCENES, seed: int = 0, batch_size: int = 256,
               lane: bool = False) -> FocalEnds:
    """The focal agents' ends of at most `max_scenes` scenes of a normalized store with futures, drawn
    without replacement with `seed`; with `lane`, also their distances to the lane path at each speed
    (`FocalEnds.lane_errors`). ConfigError naming the store when it holds no futures."""
    import torch

    from emp_model.baseline import constant_velocity
    from emp_model.dataset import EMPDataset, collate
    from emp_model.lane_paths import along_path, lane_path

    ds = EMPDataset(store)
    n = len(ds)
    rows = np.arange(n)
    if n > max_scenes:
        rows = np.sort(np.random.default_rng(seed).choice(n, max_scenes, replace=False))
    parts, lane_parts, slow, unobserved = [], [], 0, 0
    speeds = torch.tensor(ALONG_GRID)
    for start in range(0, len(rows), batch_size):
        batch = collate(ds.__getitems__(rows[start:start + batch_size].tolist()))
        if "y" not in batch:
            raise ConfigError(f"{ds.store.path}: the store holds no futures; anchors are fitted on training data")
        prior = constant_velocity(batch, num_modes=1, speed_fallback=False)["y_hat"][:, 0, -1]  # [B,2]
        travel = prior - batch["x_centers"][:, 0]
        dist = torch.linalg.vector_norm(travel, dim=-1)
        observed = ~batch["x_padding_mask"][:, 0, -1]
        moving = dist >= MIN_TRAVEL_M
        keep = observed & moving
        unobserved += int((~observed).sum())
        slow += int((observed & ~moving).sum())
        unit = travel / dist.clamp_min(MIN_TRAVEL_M)[:, None]
        truth = batch["y"][:, 0, -1]  # relative to the focal agent's current position, like the travel
        along = (truth * unit).sum(-1)
        across = unit[:, 0] * truth[:, 1] - unit[:, 1] * truth[:, 0]  # left of the direction is positive
        parts.append(torch.stack([along, across, dist], -1)[keep].double().numpy())
        if lane:
            with torch.no_grad():
                on_lane = along_path(lane_path(batch, prior), speeds.to(prior.dtype))  # [B, S, 2]
            miss = torch.linalg.vector_norm(on_lane - (truth + batch["x_centers"][:, 0])[:, None], dim=-1)
            lane_parts.append(miss[keep].double().numpy())
    ends = np.concatenate(parts) if parts else np.zeros((0, 3))
    lane_errors = None
    if lane:
        lane_errors = np.concatenate(lane_parts) if lane_parts else np.zeros((0, len(ALONG_GRID)))
    return FocalEnds(ends[:, 0], ends[:, 1], ends[:, 2], str(ds.store.path), len(rows), slow, unobserved,
                     lane_errors)


def end_errors(ends: FocalEnds, scales: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """[agents, anchors]: metres from each agent's true end to each anchor's end."""
    d_along = ends.along[:, None] - scales[None, :] * ends.travel[:, None]
    d_across = ends.across[:, None] - lateral[None, :] * ends.travel[:, None]
    return np.hypot(d_along, d_across)


def coverage_anchors(ends: FocalEnds, num_modes: int, radius: float = COVERAGE_RADIUS_M) -> np.ndarray:
    """[K, 2] (scale, lateral): the grid's K anchors of least mean capped end distance (module doc). With
    the ends' `lane_errors` the grid is the lane path's speeds, without turns."""
    if ends.lane_errors is not None:
        grid = np.stack([ALONG_GRID, np.zeros_like(ALONG_GRID)], 1)
        errors = ends.lane_errors
    else:
        grid = np.array([(a, c) for a in ALONG_GRID for c in ACROSS_GRID])
        errors = end_errors(ends, grid[:, 0], grid[:, 1])
    capped = np.minimum(errors, radius).astype(np.float32)  # [S, G]

    def best_addition(nearest: np.ndarray) -> int:  # the grid point that lowers the capped mean the most
        return int(np.minimum(nearest[:, None], capped).sum(0).argmin())

    chosen: list[int] = []
    nearest = np.full(len(capped), radius, np.float32)
    for _ in range(num_modes):
        chosen.append(best_addition(nearest))
        nearest = np.minimum(nearest, capped[:, chosen[-1]])
    for _ in range(MAX_SWEEPS):  # re-choose each anchor given the others until none moves
        moved = False
        for k in range(num_modes):
            others = [j for i, j in enumerate(chosen) if i != k]
            pick = best_addition(capped[:, others].min(1))
            moved |= pick != chosen[k]
            chosen[k] = pick
        if not moved:
            break
    anchors = grid[chosen]
    return anchors[np.lexsort((anchors[:, 1], anchors[:, 0]))]


def anchors_from_ends(ends: FocalEnds, num_modes: int, method: str = "coverage") -> AnchorFit:
    """The K = `num_modes` anchors of focal ends by `method` (module doc), sorted by speed. ConfigError,
    naming the store, when fewer usable focal agents than modes remain."""
    from emp_model.model import MAX_ANCHOR_SCALE

    if method not in ANCHOR_FITS:
        raise ConfigError(f"anchor fit {method!r}: choose one of {', '.join(ANCHOR_FITS)}")
    used = len(ends.travel)
    if used < num_modes:
        raise ConfigError(f"{ends.source}: {used} focal agents with an observed end that constant velocity moves at "
                          f"least {MIN_TRAVEL_M:g} m; anchors for {num_modes} modes need at least {num_modes}")
    if method == "quantiles":
        scales = np.quantile(ends.along / ends.travel, (np.arange(num_modes) + 0.5) / num_modes)
        anchors = np.stack([np.clip(scales, 0.0, MAX_ANCHOR_SCALE), np.zeros(num_modes)], 1)
    else:
        anchors = coverage_anchors(ends, num_modes)
    scales_out = tuple(round(float(s), 3) for s in anchors[:, 0])
    lateral_out = tuple(round(float(c), 3) + 0.0 for c in anchors[:, 1])  # + 0.0: no -0.0 in config.toml
    return AnchorFit(scales_out, lateral_out, method, used, ends.read, ends.skipped_slow, ends.skipped_unobserved)


def fit_cv_anchors(store: Any, num_modes: int, method: str = "coverage", *, max_scenes: int = MAX_SCENES,
                   seed: int = 0, lane: bool = False) -> AnchorFit:
    """The anchors of a normalized training store (`focal_ends`, then `anchors_from_ends`); with `lane`,
    speeds along the lane path (`EMPConfig.lane_anchors`)."""
    ends = focal_ends(store, max_scenes=max_scenes, seed=seed, lane=lane and method == "coverage")
    return anchors_from_ends(ends, num_modes, method)


def format_anchors(scales: Any, lateral: Any) -> str:
    """'0.8, 0.98-0.01i, ...': each anchor as speed + i turn, the turn left out where it is zero."""
    return ", ".join(f"{s:g}{c:+g}i" if c else f"{s:g}" for s, c in zip(scales, lateral, strict=True))


def describe_anchors(scales: Any, lateral: Any, lane: bool) -> str:
    """The anchors in words, for a run's note and a benchmark's report: on the lane ahead (speeds) or on
    the straight extrapolation (speed + i turn)."""
    if lane:
        return f"along the lane ahead, constant velocity's travel x {format_anchors(scales, lateral)} (speeds)"
    return f"constant velocity x {format_anchors(scales, lateral)} (speed + i turn)"


def anchors_alone(model: Any) -> Any:
    """A copy of an anchored EMP that predicts its anchors and nothing it learned: the trajectory head's
    offsets and the mode scores are zero, so mode k is its anchor (cv_anchor_scales[k], cv_anchor_lateral[k])
    and the modes are equally likely. What the anchors give without training, the figure a trained model's gain
    is measured against (benchmarks/quality.py)."""
    import copy

    from emp_model.model import zero_output_layer

    if not model.cfg.cv_anchor_scales:
        raise ConfigError("the model has no anchors (cv_anchor_scales): nothing to predict alone")
    plain = copy.deepcopy(model).eval()
    plain.zero_trajectory_outputs()
    zero_output_layer(plain.decoder.pi)
    return plain
