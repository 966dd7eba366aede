"""Predictions in the global frame: a parquet table, or the Argoverse 2 challenge submission.

A normalized store keeps, per scene, the focal frame's pose in the global frame (origin_x, origin_y,
origin_heading; emp_data/transforms/normalize.py), so a focal-frame prediction p' maps back exactly as
    p_global = R(origin_heading) @ p' + (origin_x, origin_y)
computed here in float64 from the store's float64 origins (the batch's float32 ``origin`` would cost
~1e-3 m at city-scale coordinates).

The table has one row per (scenario, mode), modes ranked by probability (mode 0 = most probable):

| column | type | meaning |
|---|---|---|
| scenario_id | string | the scene id |
| track_id | string | the focal agent's track id |
| mode | int32 | rank of the mode by probability, 0 = most probable |
| probability | float64 | softmax of the model's mode logits (sums to 1 per scenario) |
| trajectory_x, trajectory_y | list<float64> | F future positions in the global frame (m) |

`--format av2` writes the same predictions with av2's ``ChallengeSubmission.to_parquet`` (60 steps at
10 Hz, as the challenge requires). No ground truth is needed: test splits work.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from emp_data.errors import ConfigError, StoreError
from emp_data.transforms.normalize import points_to_frame, points_to_global
from emp_model.dataset import EMPDataset
from emp_model.evaluate import iter_predictions
from emp_model.model import EMP

FORMATS = ("parquet", "av2")
AV2_FUTURE_STEPS = 60
AV2_HZ = 10.0
SCHEMA = pa.schema(
    [
        ("scenario_id", pa.string()),
        ("track_id", pa.string()),
        ("mode", pa.int32()),
        ("probability", pa.float64()),
        ("trajectory_x", pa.list_(pa.float64())),
        ("trajectory_y", pa.list_(pa.float64())),
    ]
)


def scene_origins(store: Any) -> tuple[np.ndarray, np.ndarray]:
    """(scene ids [S] object, origins [S, 3] float64 x, y, heading) of every scene in the store."""
    t = store.table("scenes", ["scene_id", "origin_x", "origin_y", "origin_heading"])
    origins = np.stack([t[c].to_numpy().astype(np.float64) for c in ("origin_x", "origin_y", "origin_heading")], 1)
    return np.asarray(t["scene_id"].to_pylist(), dtype=object), origins


def to_global(traj: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """[B, ..., 2] focal-frame points with per-scene origins [B, 3] -> the global frame (float64)."""
    o = origins.reshape(origins.shape[0], *([1] * (traj.ndim - 2)), 3)
    return points_to_global(traj, (o[..., 0], o[..., 1], o[..., 2]))


def to_focal(traj: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """The inverse of `to_global`."""
    o = origins.reshape(origins.shape[0], *([1] * (traj.ndim - 2)), 3)
    return points_to_frame(traj, (o[..., 0], o[..., 1], o[..., 2]))


def ranked(y_hat: torch.Tensor, pi: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Modes sorted by probability, descending (stable): trajectories [B,K,F,2] f64, probabilities [B,K]."""
    order = torch.sort(pi, dim=1, descending=True, stable=True).indices
    traj = torch.gather(y_hat, 1, order[:, :, None, None].expand(-1, -1, *y_hat.shape[2:]))
    prob = torch.softmax(pi.double(), dim=1).gather(1, order)
    return traj.double().numpy(), prob.numpy()


def iter_global_predictions(
    model: EMP,
    dataset: EMPDataset,
    *,
    batch_size: int = 32,
    device: torch.device | str = "cpu",
    num_workers: int = 0,
) -> Iterator[dict[str, Any]]:
    """Per batch: scenario_id, track_id (lists), probability [B,K], trajectory [B,K,F,2] global, float64."""
    ids, origins = scene_origins(dataset.store)
    for rows, batch, out in iter_predictions(
        model, dataset, batch_size=batch_size, device=device, num_workers=num_workers
    ):
        got = list(batch["scenario_id"])
        if got != list(ids[rows]):  # the loader and the scenes table must agree row by row
            raise StoreError(
                f"{dataset.store.path}: loader scenes {got[:3]} differ from the scenes table at rows {rows[:3]}"
            )
        o = origins[rows]
        drift = np.abs(batch["origin"].double().numpy() - o[:, :2]).max()
        if drift > 1.0:  # the float32 copy must be the same pose
            raise StoreError(
                f"{dataset.store.path}: scene {got[0]}: feature origin differs from the stored origin by {drift:.3g} m"
            )
        traj, prob = ranked(out["y_hat"], out["pi"])
        yield {
            "scenario_id": got,
            "track_id": list(batch["track_id"]),
            "probability": prob,
            "trajectory": to_global(traj, o),
        }


def _table(part: dict[str, Any]) -> pa.Table:
    traj, prob = part["trajectory"], part["probability"]
    b, k, f, _ = traj.shape
    offsets = pa.array(np.arange(b * k + 1, dtype=np.int32) * f)

    def lists(values: np.ndarray) -> pa.ListArray:
        return pa.ListArray.from_arrays(offsets, pa.array(values.reshape(-1)))

    return pa.table(
        {
            "scenario_id": pa.array(np.repeat(np.asarray(part["scenario_id"], dtype=object), k), pa.string()),
            "track_id": pa.array(np.repeat(np.asarray(part["track_id"], dtype=object), k), pa.string()),
            "mode": pa.array(np.tile(np.arange(k, dtype=np.int32), b)),
            "probability": pa.array(prob.reshape(-1)),
            "trajectory_x": lists(traj[..., 0]),
            "trajectory_y": lists(traj[..., 1]),
        },
        schema=SCHEMA,
    )


def _atomic_target(out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent)
    os.close(fd)
    return Path(tmp)


def check_av2(model: EMP, hz: float | None) -> None:
    """The AV2 challenge takes 60 future steps at 10 Hz."""
    f = model.cfg.future_steps
    if f != AV2_FUTURE_STEPS or (hz is not None and not math.isclose(float(hz), AV2_HZ)):
        raise ConfigError(
            f"--format av2: the Argoverse 2 submission needs {AV2_FUTURE_STEPS} future steps at {AV2_HZ:g} Hz; "
            f"this model predicts {f} steps at {hz} Hz (use --format parquet)"
        )


def write_predictions(
    model: EMP,
    dataset: EMPDataset,
    out: str | os.PathLike,
    *,
    fmt: str = "parquet",
    hz: float | None = None,
    batch_size: int = 32,
    device: torch.device | str = "cpu",
    num_workers: int = 0,
    on_batch: Callable[[int], None] | None = None,
) -> int:
    """Predict every scenario of `dataset` and write `out` (atomically); returns the scenario count."""
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if fmt == "av2":
        check_av2(model, hz)
    out = Path(out)
    tmp = _atomic_target(out)
    n = 0
    try:
        parts = iter_global_predictions(model, dataset, batch_size=batch_size, device=device, num_workers=num_workers)
        if fmt == "parquet":
            with pq.ParquetWriter(tmp, SCHEMA) as writer:
                for part in parts:
                    writer.write_table(_table(part))
                    n += len(part["scenario_id"])
                    if on_batch is not None:
                        on_batch(len(part["scenario_id"]))
        else:
            from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

            predictions: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
            for part in parts:
                for sid, tid, p, traj in zip(
                    part["scenario_id"], part["track_id"], part["probability"], part["trajectory"], strict=True
                ):
                    if sid in predictions:
                        raise StoreError(
                            f"{dataset.store.path}: scenario id {sid} appears twice; AV2 ids must be unique"
                        )
                    predictions[sid] = (p, {tid: traj})
                n += len(part["scenario_id"])
                if on_batch is not None:
                    on_batch(len(part["scenario_id"]))
            ChallengeSubmission(predictions=predictions).to_parquet(tmp)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return n
