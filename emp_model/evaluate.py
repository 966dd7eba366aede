"""Evaluate EMP and the constant-velocity baseline on the same scenarios of a normalized store.

`evaluate(model, dataset)` runs both predictors over every scenario and returns exact scenario means
(sum / count, never a mean of batch means) of minADE_1, minFDE_1, minADE_6, minFDE_6, MR_6 and
brier-minFDE_6 overall and per focal object type (emp_model/metrics.py), the mean displacement error at
every future step (the "error against horizon" curve) and, optionally, the first few scenarios'
predictions for plotting (emp_model/plots.py).

A scenario without a complete ground truth (the focal agent is not observed at every future step, or
has an unsupervised object type, whose future the features mask) is left out of every metric and
counted in ``skipped`` by reason, never dropped silently. `check_compatible` refuses a store whose rate
or window lengths differ from the model's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from emp_data.errors import ConfigError, InputError
from emp_model.baseline import constant_velocity
from emp_model.dataset import EMPDataset, make_dataloader
from emp_model.features import FeatureConfig
from emp_model.metrics import MetricAccumulator
from emp_model.model import EMP

# The metrics reported (per k of (1, K_max)); minADE uses the AV2 rule (ADE of the min-FDE mode).
REPORTED = ("minADE{k1}", "minFDE{k1}", "minADE{k}", "minFDE{k}", "MR{k}", "brier-minFDE{k}")


def reported_names(num_modes: int) -> list[str]:
    """The metric names eval reports for a model with `num_modes` modes: the _6 names for K >= 6."""
    k = min(6, num_modes)
    return [n.format(k1=1, k=k) for n in REPORTED]


def check_compatible(meta: dict, attrs: dict, dataset_name: str, checkpoint: str = "the checkpoint") -> None:
    """Refuse a store the model was not built for: different rate, history or future length."""
    problems = []
    m_hz, d_hz = meta.get("hz"), attrs.get("hz")
    if m_hz is not None and d_hz is not None and not math.isclose(float(m_hz), float(d_hz), rel_tol=1e-6):
        problems.append(f"rate {d_hz} Hz vs the model's {m_hz} Hz")
    if attrs.get("history_steps") is not None and int(attrs["history_steps"]) != int(meta["history_steps"]):
        problems.append(f"{attrs['history_steps']} history steps vs the model's {meta['history_steps']}")
    fut = attrs.get("future_steps")
    if fut not in (None, 0) and int(fut) != int(meta["future_steps"]):
        problems.append(f"{fut} future steps vs the model's {meta['future_steps']}")
    if problems:
        raise ConfigError(
            f"{dataset_name}: does not fit {checkpoint}: {'; '.join(problems)} "
            "(window the data with `emp window` to the model's lengths, or fine-tune with `emp finetune`)"
        )


def model_dataset(store: Any, model: EMP) -> EMPDataset:
    """The store's EMP samples sized for the model: F future columns even where the store has no future
    (test split), so that the model's history/future checks pass and predict needs no ground truth."""
    return EMPDataset(store, FeatureConfig(future_steps=model.cfg.future_steps))


def resolve_device(device: str) -> torch.device:
    """'auto' picks CUDA when available; 'cpu' / 'cuda' / 'cuda:1' as given."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise ConfigError(f"--device {device!r}: {err}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device!r}: CUDA is not available on this machine")
    return dev


def _to(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def iter_predictions(
    model: EMP,
    dataset: EMPDataset,
    *,
    batch_size: int = 32,
    device: torch.device | str = "cpu",
    num_workers: int = 0,
) -> Iterator[tuple[np.ndarray, dict, dict]]:
    """(store rows, batch, model output on CPU) for every batch of `dataset`, in store order."""
    if batch_size < 1:
        raise ConfigError(f"--batch-size must be >= 1, got {batch_size}")
    dev = torch.device(device)
    model = model.to(dev).eval()
    loader = make_dataloader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    done = 0
    with torch.inference_mode():
        for batch in loader:
            b = len(batch["scenario_id"])
            rows = dataset.indices[done : done + b]
            done += b
            out = model(_to(batch, dev))
            yield rows, batch, {k: v.float().cpu() for k, v in out.items()}


@dataclass
class EvalResult:
    """Everything `emp eval` reports; `to_json()` is the stable --json document (docs/training.md)."""

    ks: tuple[int, int]
    scenarios: int
    skipped: dict[str, int]  # scenarios left out, by reason: incomplete_future, unsupervised_type
    model: dict[str, Any]  # {"overall": {metric: value}, "by_type": {type: {metric: value, "count": n}}}
    baseline: dict[str, Any]
    horizon_s: list[float]  # seconds ahead of every future step
    horizon_error: dict[str, list[float]]  # mean L2 error per step: model_top1, model_best, constant_velocity
    examples: list[dict] = field(default_factory=list)  # first scenarios' predictions, for plots

    def metrics_json(self, part: dict[str, Any], names: list[str]) -> dict[str, Any]:
        def clean(v: float) -> float | None:
            return None if v is None or not math.isfinite(v) else float(v)

        return {
            "overall": {n: clean(part["overall"].get(n)) for n in names},
            "by_type": {
                t: {"count": int(row["count"]), **{n: clean(row.get(n)) for n in names}}
                for t, row in sorted(part["by_type"].items())
            },
        }


def _horizon_errors(y_hat: torch.Tensor, pi: torch.Tensor, y: torch.Tensor, k: int) -> dict[str, torch.Tensor]:
    """Per-step L2 errors [B, F] of the most probable mode and of the min-FDE mode among the top k."""
    order = torch.sort(pi, dim=1, descending=True, stable=True).indices[:, :k]
    top = torch.gather(y_hat, 1, order[:, :, None, None].expand(-1, -1, *y_hat.shape[2:])).double()
    dist = torch.linalg.vector_norm(top - y.double()[:, None], dim=-1)  # [B, k, F]
    best = dist[..., -1].argmin(dim=1)
    return {"top1": dist[:, 0], "best": dist[torch.arange(len(dist)), best]}


def evaluate(
    model: EMP,
    dataset: EMPDataset,
    *,
    hz: float,
    batch_size: int = 32,
    device: torch.device | str = "cpu",
    num_workers: int = 0,
    keep_examples: int = 0,
    on_batch: Callable[[int], None] | None = None,
) -> EvalResult:
    """Model and constant-velocity metrics on every scenario with a complete focal future (module doc).

    `hz` is the store's rate (the baseline's fallback step for agents seen at the current step only);
    `on_batch(n_scenarios)` is called after each batch (progress bars).
    """
    k_max = min(6, model.cfg.num_modes)
    ks = (1, k_max)
    acc_model, acc_base = MetricAccumulator(ks=ks), MetricAccumulator(ks=ks)
    f = model.cfg.future_steps
    h = model.cfg.history_steps
    horizon_sum = {
        name: torch.zeros(f, dtype=torch.float64) for name in ("model_top1", "model_best", "constant_velocity")
    }
    seen = 0
    skipped = {"incomplete_future": 0, "unsupervised_type": 0}
    unsupervised = torch.tensor(dataset.config.unsupervised_types, dtype=torch.int64)
    examples: list[dict] = []
    for rows, batch, out in iter_predictions(
        model, dataset, batch_size=batch_size, device=device, num_workers=num_workers
    ):
        if "y" not in batch:
            raise InputError(
                f"{dataset.store.path}: scenario {batch['scenario_id'][0]} has no ground-truth future "
                "(a test split?): `emp eval` needs futures; use `emp predict` for predictions only"
            )
        complete = ~batch["x_padding_mask"][:, 0, h:].any(-1)
        base = constant_velocity(batch, num_modes=model.cfg.num_modes, future_steps=f, hz=hz)
        y = batch["y"][:, 0] + batch["x_centers"][:, 0, None]  # focal future relative to the origin
        types = batch["x_attr"][:, 0, 0]
        sel = complete.nonzero().squeeze(1)
        if len(sel):
            acc_model.update(out["y_hat"][sel], out["pi"][sel], y[sel], types=types[sel])
            acc_base.update(base["y_hat"][sel], base["pi"][sel], y[sel], types=types[sel])
            errs = _horizon_errors(out["y_hat"][sel], out["pi"][sel], y[sel], k_max)
            horizon_sum["model_top1"] += errs["top1"].sum(0)
            horizon_sum["model_best"] += errs["best"].sum(0)
            # the baseline's modes are identical: its top-1 and best curves are the same
            horizon_sum["constant_velocity"] += _horizon_errors(base["y_hat"][sel], base["pi"][sel], y[sel], 1)[
                "top1"
            ].sum(0)
        for i in sel.tolist():
            if len(examples) >= keep_examples:
                break
            examples.append(_example(int(rows[i]), i, batch, out, base, y))
        seen += int(complete.sum())
        masked_type = torch.isin(types, unsupervised)
        skipped["unsupervised_type"] += int((~complete & masked_type).sum())
        skipped["incomplete_future"] += int((~complete & ~masked_type).sum())
        if on_batch is not None:
            on_batch(len(rows))
    return EvalResult(
        ks=ks,
        scenarios=seen,
        skipped=skipped,
        model={"overall": acc_model.compute(), "by_type": acc_model.compute_by_type()},
        baseline={"overall": acc_base.compute(), "by_type": acc_base.compute_by_type()},
        horizon_s=[(t + 1) / hz for t in range(f)],
        horizon_error={k: (v / seen).tolist() if seen else [math.nan] * f for k, v in horizon_sum.items()},
        examples=examples,
    )


def _example(row: int, i: int, batch: dict, out: dict, base: dict, y: torch.Tensor) -> dict:
    """What a scenario plot needs, all in the focal frame (numpy)."""
    lane_mask = batch["lane_padding_mask"][i].numpy()
    n_lanes = int(batch["num_lanes"][i])
    return {
        "row": row,
        "scenario_id": batch["scenario_id"][i],
        "track_id": batch["track_id"][i],
        "lane_positions": batch["lane_positions"][i, :n_lanes].numpy(),
        "lane_padding_mask": lane_mask[:n_lanes],
        "y_hat": out["y_hat"][i].numpy(),
        "probability": torch.softmax(out["pi"][i].double(), -1).numpy(),
        "ground_truth": y[i].numpy(),
        "constant_velocity": base["y_hat"][i, 0].numpy(),
    }
