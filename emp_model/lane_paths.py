"""The lane ahead of the focal agent: a path that follows the map from where the agent is.

Constant velocity runs straight off a curve and through a junction's turn; the agents it misses by more
than AV2's 2 m mostly kept to their lane at a different speed. `EMPConfig.lane_anchors` therefore puts
the modes' anchors on this path instead of on the straight extrapolation: mode k travels
`cv_anchor_scales[k]` times the extrapolation's distance, but along the lane.

The path is integrated in `PATH_STEPS` equal steps of `MAX_PATH_SCALE` x the extrapolation's travel /
`PATH_STEPS` from the agent's current position, in the direction of its last displacement. At each step
the nearest lane segment within `SNAP_RADIUS_M` that points within 60 degrees of the current direction
gives the new direction (its own), and the position is pulled `PULL` of the way onto that segment, so
the path keeps to the centre line without jumping sideways. Where no lane qualifies (off the map,
in a car park, past the map's edge), the path goes on straight: it is then the extrapolation. The
nearest segment keeps to the agent's lane; at a fork it is the branch the agent is nearer to.

Everything is computed from the batch the model already gets (lane points, the agent's history), in
tensors, so it trains, evaluates and exports with the model. Agents that the extrapolation moves less
than `MIN_TRAVEL_M` keep the extrapolation: they have no direction to follow a lane in.

Measured on the quality benchmark's data (docs/training.md, *Anchors*): six speeds along this path
alone reach 0.44x constant velocity's minFDE6 and 0.42x its MR6 on the test city, against 0.59x and
0.72x for six speeds and turns of the straight extrapolation.
"""

from __future__ import annotations

import torch

PATH_STEPS = 60  # on the quality test city 30 steps lose 0.03x CV in MR6, 100 gain about 0.02x
MAX_PATH_SCALE = 2.0  # the path reaches twice the extrapolation's travel: the anchors' speeds lie in [0, 2]
SNAP_RADIUS_M = 2.5  # a lane's half width plus a tracker's error: the next lane over is ~3.2 m away
MIN_ALIGNMENT = 0.5  # cos 60 degrees: no oncoming lanes, no cross streets
PULL = 0.3  # of the way onto the lane per step: back on the centre line within a few metres
# an agent the extrapolation barely moves has no meaningful direction or ratio (the anchor fit's too)
MIN_TRAVEL_M = 1.0


def lane_path(batch: dict, prior_end: torch.Tensor) -> torch.Tensor:
    """[B, PATH_STEPS + 1, 2]: the focal agent's path along the lanes (module doc), from its current
    position; point i is i x MAX_PATH_SCALE / PATH_STEPS of the extrapolation's travel along it.
    `prior_end` [B, 2] is the extrapolation's final position (emp_model.baseline.constant_velocity)."""
    pos = batch["lane_positions"]  # [B, M, P, 2]
    b = pos.shape[0]
    valid = ~batch["lane_padding_mask"]
    start, end = pos[:, :, :-1].reshape(b, -1, 2), pos[:, :, 1:].reshape(b, -1, 2)  # [B, Q, 2] segments
    usable = (valid[:, :, :-1] & valid[:, :, 1:]).reshape(b, -1)
    seg = end - start
    length = torch.linalg.vector_norm(seg, dim=-1).clamp_min(1e-6)
    tangent = seg / length[..., None]
    usable = usable & (length > 1e-3)  # repeated points have no direction

    here = batch["x_centers"][:, 0]
    travel = prior_end - here
    dist = torch.linalg.vector_norm(travel, dim=-1)
    heading = travel / dist.clamp_min(1e-6)[:, None]
    step = (MAX_PATH_SCALE * dist / PATH_STEPS)[:, None]
    moving = (dist >= MIN_TRAVEL_M)[:, None]
    if start.shape[1] == 0:  # no lanes in the batch: straight on for everyone
        ahead = torch.arange(PATH_STEPS + 1, dtype=here.dtype, device=here.device)[None, :, None]
        return here[:, None] + ahead * step[..., None] * heading[:, None]

    points = [here]
    for _ in range(PATH_STEPS):
        rel = here[:, None] - start  # [B, Q, 2]
        along = ((rel * tangent).sum(-1) / length).clamp(0.0, 1.0)
        foot = start + (along * length)[..., None] * tangent
        off = torch.linalg.vector_norm(here[:, None] - foot, dim=-1)
        ok = usable & (off < SNAP_RADIUS_M) & ((tangent * heading[:, None]).sum(-1) > MIN_ALIGNMENT)
        pick = torch.where(ok, off, torch.full_like(off, float("inf"))).argmin(-1)  # [B]
        snapped = (ok.any(-1) & moving[:, 0])[:, None]
        idx = pick[:, None, None].expand(b, 1, 2)
        lane_dir = torch.gather(tangent, 1, idx)[:, 0]
        lane_foot = torch.gather(foot, 1, idx)[:, 0]
        heading = torch.where(snapped, lane_dir, heading)
        pull = torch.where(snapped, PULL * (lane_foot - here), torch.zeros_like(here))
        here = here + step * heading + pull
        points.append(here)
    return torch.stack(points, 1)


def along_path(path: torch.Tensor, fraction: torch.Tensor) -> torch.Tensor:
    """Positions on `path` [B, S+1, 2] at `fraction` [..., T] of the extrapolation's travel (linear
    between the path's points): [B, ..., T, 2]. A fraction of 1 is the extrapolation's final distance."""
    last = path.shape[1] - 1
    idx = (fraction / MAX_PATH_SCALE * last).clamp(0.0, float(last))
    lo = idx.floor().long().clamp(max=last - 1)
    w = (idx - lo.to(idx.dtype))[..., None]
    flat_lo = lo.reshape(-1)
    a = path[:, flat_lo].reshape(path.shape[0], *lo.shape, 2)
    c = path[:, flat_lo + 1].reshape(path.shape[0], *lo.shape, 2)
    return a + w.unsqueeze(0) * (c - a)
