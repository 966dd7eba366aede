"""The metrics against av2's official functions, on thousands of random predictions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2m

from emp_model.metrics import MetricAccumulator, brier_min_fde, metric_names, miss, scenario_metrics

F = 60


def random_predictions(rng: np.random.Generator, b: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth random walks and noisy predictions around them, scaled so ~half of them miss."""
    steps = rng.normal(size=(b, F, 2)) * rng.uniform(0.05, 1.5, size=(b, 1, 1))
    gt = np.cumsum(steps, axis=1)
    noise = np.cumsum(rng.normal(size=(b, k, F, 2)), axis=2) * rng.uniform(0.05, 2.0, size=(b, 1, 1, 1))
    pred = gt[:, None] + noise
    logits = rng.normal(size=(b, k)) * rng.uniform(0.1, 4.0, size=(b, 1))
    return pred, logits, gt


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max())
    return e / e.sum()


def av2_reference(pred: np.ndarray, logits: np.ndarray, gt: np.ndarray, k: int) -> dict[str, float]:
    """The standard per-scenario recipe on top of av2's per-trajectory functions."""
    order = np.argsort(-logits, kind="stable")[:k]
    traj, probs = pred[order], softmax(logits)[order]
    ade = av2m.compute_ade(traj, gt)
    fde = av2m.compute_fde(traj, gt)
    best = int(np.argmin(fde))
    # probabilities of the kept modes renormalised (softmax over the top-k logits, as EMP does)
    brier = av2m.compute_brier_fde(traj, gt, probs, normalize=True)
    return {
        f"minADE{k}": ade[best],
        f"minADE{k}_emp": ade.min(),
        f"minFDE{k}": fde[best],
        f"MR{k}": float(av2m.compute_is_missed_prediction(traj, gt).all()),
        f"brier-minFDE{k}": brier[best],
    }


@pytest.mark.parametrize("num_modes", [6, 8])
def test_every_metric_matches_av2_on_random_predictions(num_modes: int) -> None:
    rng = np.random.default_rng(num_modes)
    b = 3000
    pred, logits, gt = random_predictions(rng, b, num_modes)
    ours = scenario_metrics(
        torch.from_numpy(pred).float(), torch.from_numpy(logits).float(), torch.from_numpy(gt).float()
    )
    # compare against av2 on the same float32-rounded inputs the model would produce
    pred32, logits32, gt32 = (a.astype(np.float32).astype(np.float64) for a in (pred, logits, gt))
    ref = {name: np.empty(b) for name in metric_names()}
    for i in range(b):
        for k in (1, 6):
            for name, v in av2_reference(pred32[i], logits32[i], gt32[i], k).items():
                ref[name][i] = v
    for name in metric_names():
        np.testing.assert_allclose(ours[name].numpy(), ref[name], rtol=0, atol=1e-6, err_msg=name)
    # the sample is informative: both hits and misses, and the two minADE rules really differ
    assert 0.2 < ref["MR6"].mean() < 0.8
    assert (ref["minADE6"] > ref["minADE6_emp"] + 1e-3).mean() > 0.1
    assert (ref["minADE1"] == ref["minADE1_emp"]).all()


def test_miss_threshold_is_strict_and_brier_uses_best_mode() -> None:
    gt = torch.zeros(3, F, 2)
    y_hat = torch.zeros(3, 6, F, 2)
    y_hat[:, :, -1, 0] = torch.arange(1, 7, dtype=torch.float32)[None] + 2.0  # endpoints 3..8 m: all miss
    y_hat[0, 4, -1, 0] = 2.0  # exactly 2.0 m: a hit (av2 uses fde > 2.0)
    y_hat[1, 4, -1, 0] = 2.0 + 1e-5  # just over: still all miss
    pi = torch.log(torch.tensor([[0.05, 0.05, 0.1, 0.1, 0.5, 0.2]])).repeat(3, 1)
    assert miss(y_hat, pi, gt).tolist() == [0.0, 1.0, 1.0]
    brier = brier_min_fde(y_hat, pi, gt)
    assert brier[0].item() == pytest.approx(2.0 + 0.5**2, abs=1e-6)
    # scenario 2: best mode is the 3 m one (mode 0, p = 0.05)
    assert brier[2].item() == pytest.approx(3.0 + 0.95**2, abs=1e-6)
    # av2 agrees on the exact-threshold case
    assert not av2m.compute_is_missed_prediction(y_hat[0].double().numpy(), gt[0].double().numpy()).all()


def test_top1_is_the_highest_score_and_ties_keep_mode_order() -> None:
    gt = torch.zeros(2, F, 2)
    y_hat = torch.arange(6, dtype=torch.float32)[None, :, None, None].expand(2, 6, F, 2).clone()
    pi = torch.tensor([[0.0, 3.0, 1.0, 3.0, 2.0, 0.0], [1.0] * 6])
    m = scenario_metrics(y_hat, pi, gt)
    # first scenario: modes 1 and 3 tie on top; the stable sort keeps mode 1 (offset 1 in x and y)
    assert m["minFDE1"][0].item() == pytest.approx(np.sqrt(2.0))
    assert m["minFDE1"][1].item() == pytest.approx(0.0)  # uniform scores: mode 0
    assert m["minFDE6"].tolist() == pytest.approx([0.0, 0.0])


def test_accumulator_gives_exact_scenario_means_overall_and_per_type() -> None:
    rng = np.random.default_rng(7)
    pred, logits, gt = random_predictions(rng, 1001, 6)
    types = rng.choice([0, 1, 3, 4, 10], size=1001)
    per_scenario = scenario_metrics(torch.from_numpy(pred), torch.from_numpy(logits), torch.from_numpy(gt))

    acc, left, right = MetricAccumulator(), MetricAccumulator(), MetricAccumulator()
    bounds = [0, 500, 990, 1001]  # uneven batches: a mean of batch means would be wrong
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        args = (torch.from_numpy(pred[lo:hi]), torch.from_numpy(logits[lo:hi]), torch.from_numpy(gt[lo:hi]))
        acc.update(*args, types=torch.from_numpy(types[lo:hi]))
        (left if lo < 500 else right).update(*args, types=torch.from_numpy(types[lo:hi]))
    merged = left.merge(right)

    overall = acc.compute()
    batch_means = np.mean(
        [per_scenario["minFDE6"][lo:hi].mean().item() for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
    )
    assert abs(batch_means - overall["minFDE6"]) > 1e-3  # the two averaging rules differ here
    by_type = acc.compute_by_type()
    assert set(by_type) == {"vehicle", "pedestrian", "cyclist", "bus", "truck"}
    for name in metric_names():
        exact = per_scenario[name].numpy()
        assert overall[name] == pytest.approx(exact.mean(), abs=1e-12)
        assert merged.compute()[name] == pytest.approx(exact.mean(), abs=1e-12)
        for code, tname in [(0, "vehicle"), (1, "pedestrian"), (3, "cyclist"), (4, "bus"), (10, "truck")]:
            assert by_type[tname][name] == pytest.approx(exact[types == code].mean(), abs=1e-12)
            assert by_type[tname]["count"] == int((types == code).sum())
    assert acc.count == 1001


def test_bad_shapes_are_refused_with_a_clear_message() -> None:
    with pytest.raises(ValueError, match=r"pi must be \[B, K\]"):
        scenario_metrics(torch.zeros(2, 6, F, 2), torch.zeros(2, 5), torch.zeros(2, F, 2))
    with pytest.raises(ValueError, match="y must be"):
        scenario_metrics(torch.zeros(2, 6, F, 2), torch.zeros(2, 6), torch.zeros(2, F - 1, 2))
    with pytest.raises(ValueError, match="k=6"):
        scenario_metrics(torch.zeros(2, 3, F, 2), torch.zeros(2, 3), torch.zeros(2, F, 2))
