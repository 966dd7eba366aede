"""Random but valid EMP batches (the batch contract of docs/model.md), for tests and benchmarks.

The batch is built directly as tensors: smooth random trajectories and lane polylines, turned into the
published features the same way the loader does (per-step displacements, change of speed, relative
headings, masks). It needs no store and no loader, so model code can be tested on its own.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

# Published ignore_type: static, background, construction, riderless_bicycle, unknown (not supervised).
IGNORE_TYPES = (5, 6, 7, 8, 9)
# AV2 object type -> combined 4-class type (vehicle+bus+truck 0, pedestrian 1, two-wheelers 2, other 3).
_COMBINED = torch.tensor([0, 1, 2, 2, 0, 3, 3, 3, 3, 3, 0])
# How often each of the 10 AV2 object types is drawn (vehicles dominate, as in AV2).
_TYPE_WEIGHTS = torch.tensor([0.6, 0.12, 0.02, 0.03, 0.03, 0.08, 0.04, 0.02, 0.02, 0.04])


def combined_type(object_type: Tensor) -> Tensor:
    """Map AV2 object-type codes (0..9, 10 = truck in other sources) to the 4 combined classes."""
    return _COMBINED.to(object_type.device)[object_type.clamp(0, 10)]


def random_batch(
    B: int,
    N: int,
    M: int,
    H: int,
    F: int,
    seed: int = 0,
    *,
    P: int = 20,
    full: bool = False,
    min_lanes: int = 0,
    with_y: bool = True,
) -> dict:
    """A collated batch of B scenes with up to N agents, M lanes, H history and F future steps.

    `full=True` makes every scene use all N agents and M lanes (no batch padding, like the benchmark's
    32 copies of one scene); otherwise each scene draws its own counts (at least 1 agent, possibly
    `min_lanes`) and the rest is batch padding. Agent 0 is the focal agent, observed at every step.
    """
    if min(B, N, H, F) < 1 or M < 0 or P < 11:
        raise ValueError(f"random_batch needs B, N, H, F >= 1, M >= 0 and P >= 11 (got {B}, {N}, {M}, {H}, {F}, P={P})")
    g = torch.Generator().manual_seed(seed)
    T = H + F
    dt = 0.1

    def uniform(*shape: int, lo: float = 0.0, hi: float = 1.0) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    if full:
        num_actors = torch.full((B,), N, dtype=torch.int64)
        num_lanes = torch.full((B,), M, dtype=torch.int64)
    else:
        num_actors = torch.randint(1, N + 1, (B,), generator=g)
        num_lanes = torch.randint(min(min_lanes, M), M + 1, (B,), generator=g)
    real = torch.arange(N)[None] < num_actors[:, None]  # [B,N]

    # Constant turn-rate, constant-acceleration tracks with some noise: smooth like real traffic.
    speed0 = uniform(B, N, lo=0.0, hi=15.0)
    accel = uniform(B, N, lo=-1.0, hi=1.0)
    yaw0 = uniform(B, N, lo=-math.pi, hi=math.pi)
    yaw_rate = uniform(B, N, lo=-0.15, hi=0.15)
    steps = torch.arange(T, dtype=torch.float32) * dt
    speed = (speed0[..., None] + accel[..., None] * steps).clamp(min=0.0)  # [B,N,T]
    heading = yaw0[..., None] + yaw_rate[..., None] * steps
    vel = torch.stack([speed * heading.cos(), speed * heading.sin()], -1)  # [B,N,T,2]
    start = uniform(B, N, 2, lo=-60.0, hi=60.0)
    pos = start[:, :, None] + torch.cumsum(vel * dt, dim=2) + 0.02 * torch.randn(B, N, T, 2, generator=g)
    # Focal frame: the focal agent sits at the origin at the current step, heading +x.
    origin = pos[:, 0, H - 1].clone()
    theta = heading[:, 0, H - 1].clone()
    c, s = theta.cos(), theta.sin()
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # [B,2,2]
    pos = (pos - origin[:, None, None]) @ rot[:, None]
    vel = vel @ rot[:, None]
    heading = torch.remainder(heading - theta[:, None, None] + math.pi, 2 * math.pi) - math.pi

    # Observed span per agent: every real agent is seen at the current step (as the extractor keeps).
    first = torch.randint(0, H, (B, N), generator=g)
    first = torch.where(torch.rand(B, N, generator=g) < 0.6, torch.zeros_like(first), first)
    last = torch.randint(H - 1, T, (B, N), generator=g)
    last = torch.where(torch.rand(B, N, generator=g) < 0.6, torch.full_like(last, T - 1), last)
    first[:, 0], last[:, 0] = 0, T - 1
    t_idx = torch.arange(T)
    valid = (t_idx >= first[..., None]) & (t_idx <= last[..., None]) & real[..., None]  # [B,N,T]

    object_type = torch.multinomial(_TYPE_WEIGHTS, B * N, replacement=True, generator=g).view(B, N)
    object_type[:, 0] = 0
    category = torch.randint(0, 3, (B, N), generator=g)
    category[:, 0] = 3
    object_type = torch.where(real, object_type, 0)
    category = torch.where(real, category, 0)
    x_attr = torch.stack([object_type, category, combined_type(object_type)], -1)

    padding = ~valid
    ignored = torch.isin(object_type, torch.tensor(IGNORE_TYPES)) | padding[:, :, H - 1]
    padding[:, :, H:] |= ignored[..., None]

    vf = valid.float()
    pos = pos * vf[..., None]
    both = valid[:, :, 1:H] & valid[:, :, : H - 1]
    x = torch.zeros(B, N, H, 2)
    x[:, :, 1:] = (pos[:, :, 1:H] - pos[:, :, : H - 1]) * both[..., None]
    speed_abs = vel.norm(dim=-1) * vf
    x_velocity_diff = torch.zeros(B, N, H)
    x_velocity_diff[:, :, 1:] = (speed_abs[:, :, 1:H] - speed_abs[:, :, : H - 1]) * both
    x_centers = pos[:, :, H - 1].clone()
    y = (pos[:, :, H:] - x_centers[:, :, None]) * (~padding[:, :, H:])[..., None]

    # Lanes: gently curved polylines of P points, 1-3 m apart, starting inside the +-150 m box.
    lane_real = torch.arange(M)[None] < num_lanes[:, None]  # [B,M]
    lane_start = uniform(B, M, 2, lo=-145.0, hi=145.0)
    lane_yaw = uniform(B, M, 1, lo=-math.pi, hi=math.pi) + uniform(B, M, 1, lo=-0.02, hi=0.02) * torch.arange(P)
    spacing = uniform(B, M, 1, lo=1.0, hi=3.0)
    seg = torch.stack([lane_yaw.cos(), lane_yaw.sin()], -1) * spacing[..., None]
    lane_positions = lane_start[:, :, None] + torch.cumsum(seg, dim=2) - seg[:, :, :1]
    lane_centers = 0.5 * (lane_positions[:, :, 9] + lane_positions[:, :, 10])  # before masking (quirk)
    d = lane_positions[:, :, 10] - lane_positions[:, :, 9]
    lane_angles = torch.atan2(d[..., 1], d[..., 0])
    lane_padding_mask = (lane_positions.abs() > 150.0).any(-1) | ~lane_real[..., None]
    lane_positions = lane_positions * (~lane_padding_mask)[..., None]
    lane_centers = lane_centers * lane_real[..., None]
    lane_angles = lane_angles * lane_real

    batch = {
        "x": x,
        "x_velocity_diff": x_velocity_diff,
        "x_padding_mask": padding,
        "x_key_padding_mask": padding.all(-1),
        "x_attr": x_attr,
        "x_centers": x_centers,
        "x_angles": heading * vf,
        "x_velocity": speed_abs,
        "lane_positions": lane_positions,
        "lane_centers": lane_centers,
        "lane_angles": lane_angles,
        "lane_padding_mask": lane_padding_mask,
        "lane_key_padding_mask": lane_padding_mask.all(-1),
        "origin": origin,
        "theta": theta,
        "scenario_id": [f"random-{seed}-{i}" for i in range(B)],
        "track_id": ["focal"] * B,
        "num_actors": num_actors,
        "num_lanes": num_lanes,
    }
    if with_y:
        batch["y"] = y
    return batch
