"""DDP: `emp train --devices 2 --accelerator cpu` (Lightning's launcher, gloo) against one process.

Two processes with batch 4 each must see disjoint data that together are exactly the single process's
batches of 8, step by step, and follow its loss trajectory within a tolerance. The tolerance exists
because DDP averages per-rank losses: the 'others' term is a mean over each rank's valid agent-steps
(not the global batch's), and BatchNorm statistics are per rank (torch has no CPU SyncBatchNorm).
Validation on 2 ranks is exact: the 7 scenarios are split without padding and the metrics merged.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from train_fixtures import normalized_store, tiny_options

from emp_model.checkpoint import load_model
from emp_model.dataset import make_dataloader
from emp_model.metrics import MetricAccumulator
from emp_model.run_log import read_csv
from emp_model.training import TrainConfig, train

REPO = Path(__file__).resolve().parents[1]
N_TRAIN, N_VAL, GLOBAL_BATCH = 16, 7, 8


def samples(run: Path, rank: int) -> dict[int, list[int]]:
    """global step -> dataset rows that rank trained on."""
    return {int(r["global_step"]): [int(i) for i in r["indices"].split()]
            for r in read_csv(run / "samples" / f"rank{rank}.csv")}


@pytest.mark.slow
def test_two_cpu_processes_split_the_data_and_match_one_process(tmp_path) -> None:
    train_path = normalized_store(tmp_path / "train", N_TRAIN)
    val_path = normalized_store(tmp_path / "val", N_VAL, seed0=100)
    opts = tiny_options(epochs=2, warmup_epochs=1, log_samples=True)
    ddp = tmp_path / "ddp"
    sets = [a for k, v in opts.items() if k not in ("progress", "batch_size", "devices") for a in ("--set", f"{k}={v}")]
    res = subprocess.run(
        [sys.executable, "-m", "emp_cli.app", "train", "--dataset", str(train_path), "--val", str(val_path),
         "--out", str(ddp), "--devices", "2", "--batch-size", str(GLOBAL_BATCH // 2), "--no-progress", *sets],
        cwd=REPO, capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "batch 4 x 2 process(es)" in res.stdout and "epoch 2/2" in res.stdout

    single = train(TrainConfig.from_dict({**opts, "batch_size": GLOBAL_BATCH, "dataset": str(train_path),
                                          "val": str(val_path), "out": str(tmp_path / "single")}))

    # data: per step the two ranks are disjoint and together are the single process's batch
    r0, r1, one = samples(ddp, 0), samples(ddp, 1), samples(single.run_dir, 0)
    assert sorted(r0) == sorted(r1) == sorted(one) == [1, 2, 3, 4]
    for step in one:
        assert not set(r0[step]) & set(r1[step]), step
        assert sorted(r0[step] + r1[step]) == sorted(one[step]), step
    for epoch_steps in ((1, 2), (3, 4)):  # each epoch covers every scene exactly once
        rows = [i for s in epoch_steps for i in r0[s] + r1[s]]
        assert sorted(rows) == list(range(N_TRAIN))

    # loss trajectory: the same start, then within the tolerance explained in the module doc
    ddp_steps, one_steps = read_csv(ddp / "steps.csv"), read_csv(single.run_dir / "steps.csv")
    assert [int(r["scenarios"]) for r in ddp_steps] == [GLOBAL_BATCH] * 4
    # measured: reg and cls agree to 0.2 %, the total (via 'others') to 1 %
    for key, rel_first, rel_all in (("reg_loss", 0.005, 0.02), ("cls_loss", 0.005, 0.02), ("loss", 0.01, 0.05)):
        a = torch.tensor([float(r[key]) for r in ddp_steps])
        b = torch.tensor([float(r[key]) for r in one_steps])
        assert abs(a[0] - b[0]) <= rel_first * abs(b[0]), (key, a, b)
        assert ((a - b).abs() <= rel_all * b.abs()).all(), (key, a, b)
    assert [r["lr"] for r in ddp_steps] == [r["lr"] for r in one_steps]

    # validation on 2 ranks: every scenario once, exact mean (recomputed here in one process)
    last = read_csv(ddp / "metrics.csv")[-1]
    assert float(last["val_scenarios"]) == N_VAL and float(last["train_scenarios"]) == N_TRAIN
    model = load_model(ddp / "checkpoints" / "last.ckpt")[0]
    acc = MetricAccumulator()
    with torch.no_grad():
        for batch in make_dataloader(val_path, batch_size=3, shuffle=False):
            out = model(batch)
            acc.update(out["y_hat"], out["pi"], batch["y"][:, 0])
    for key in ("minFDE6", "minADE6", "MR6", "brier-minFDE6"):
        assert acc.compute()[key] == pytest.approx(float(last[f"val_{key}"]), rel=1e-6, abs=1e-7), key
