"""DDP: `emp train --devices 2 --accelerator cpu` (Lightning's launcher, gloo) against one process.

Two processes with batch 4 each must see disjoint data that together are exactly the single process's
batches of 8, step by step, and follow its loss trajectory within a tolerance. The tolerance exists
because DDP averages per-rank losses: the 'others' term is a mean over each rank's valid agent-steps
(not the global batch's), and BatchNorm statistics are per rank (torch has no CPU SyncBatchNorm).
Validation on 2 ranks is exact: the 7 scenarios are split without padding and the metrics merged.

Under SLURM the ranks come from SLURM's variables through Lightning's SLURMEnvironment: two tasks
started with them (as srun starts them, one per node) must take ranks 0 and 1, and only rank 0 may
prepare the run directory.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from train_fixtures import normalized_store, tiny_options

from emp_model.checkpoint import load_model
from emp_model.config import TrainConfig
from emp_model.dataset import make_dataloader
from emp_model.metrics import MetricAccumulator
from emp_model.run_log import read_csv
from emp_model.training import train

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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Task:
    """One SLURM task, started as srun would: its rank only in the SLURM_* variables (two nodes of one
    task each, so SLURM_LOCALID is 0 on both and only SLURM_PROCID tells them apart)."""

    def __init__(self, rank: int, args: list[str], port: int, job: str) -> None:
        env = {k: v for k, v in os.environ.items()
               if k not in ("RANK", "LOCAL_RANK", "WORLD_SIZE", "NODE_RANK", "GROUP_RANK", "LOCAL_WORLD_SIZE")
               and not k.startswith(("SLURM_", "TORCHELASTIC_"))}
        env.update(PYTHONPATH=str(REPO), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), SLURM_JOB_ID=job,
                   SLURM_JOB_NAME="emp-ddp-test", SLURM_NTASKS="2", SLURM_NTASKS_PER_NODE="1", SLURM_NNODES="2",
                   SLURM_NODEID=str(rank), SLURM_PROCID=str(rank), SLURM_LOCALID="0", SLURM_NODELIST="127.0.0.1")
        self.proc = subprocess.Popen([sys.executable, "-m", "emp_cli.app", *args], cwd=REPO, env=env, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self._reader.start()

    def wait_for(self, text: str, timeout: float = 300) -> None:
        deadline = time.monotonic() + timeout
        while not any(text in line for line in self.lines) and self.proc.poll() is None:
            assert time.monotonic() < deadline, f"no {text!r} in time: {''.join(self.lines)}"
            time.sleep(0.05)
        assert any(text in line for line in self.lines), "".join(self.lines)

    def finish(self, timeout: float = 600) -> str:
        try:
            self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        self._reader.join(10)
        out = "".join(self.lines)
        assert self.proc.returncode == 0, out
        return out


@pytest.mark.slow
def test_slurm_tasks_take_their_ranks_from_slurm_and_only_rank_0_prepares_the_run_dir(tmp_path) -> None:
    """Two CPU processes (gloo) started with SLURM's variables and --num-nodes 2, then a resumed run."""
    train_path = normalized_store(tmp_path / "train", 8)
    run = tmp_path / "run"
    opts = tiny_options(epochs=2, warmup_epochs=1, log_samples=True)
    sets = [a for k, v in opts.items() if k not in ("progress", "batch_size", "devices") for a in ("--set", f"{k}={v}")]
    args = ["train", "--dataset", str(train_path), "--out", str(run), "--devices", "1", "--num-nodes", "2",
            "--batch-size", "2", "--no-progress", *sets]

    def launch(extra: list[str]) -> tuple[str, str, list[str]]:
        """(rank 0's output, rank 1's output, what RUN_DIR held while rank 1 ran alone)."""
        port = _free_port()
        # rank 1 first: it must get as far as the rendezvous without touching RUN_DIR
        second = Task(1, args + extra, port, "4242")
        try:
            second.wait_for("Initializing distributed: GLOBAL_RANK: 1, MEMBER: 2/2")
            written = sorted(p.name for p in run.iterdir()) if run.exists() else []
            first = Task(0, args + extra, port, "4242")
            return first.finish(), second.finish(), written
        finally:
            if second.proc.poll() is None:
                second.proc.kill()

    out0, out1, written = launch([])
    assert written == []  # rank 1 alone created nothing: no run dir, no config.toml
    assert "batch 2 x 2 process(es)" in out0 and "epoch 2/2" in out0
    assert "training EMP-M" not in out1 and "epoch 1/2" not in out1  # rank 1 does not act as rank 0
    for rank in (0, 1):  # both ranks trained: disjoint halves of every global batch, all scenes per epoch
        assert (run / "samples" / f"rank{rank}.csv").is_file()
    r0, r1 = samples(run, 0), samples(run, 1)
    assert sorted(r0) == sorted(r1) == [1, 2, 3, 4]
    for step in r0:
        assert not set(r0[step]) & set(r1[step]) and len(r0[step]) == len(r1[step]) == 2
    for epoch_steps in ((1, 2), (3, 4)):
        assert sorted(i for s in epoch_steps for i in r0[s] + r1[s]) == list(range(8))
    assert [int(r["scenarios"]) for r in read_csv(run / "steps.csv")] == [4] * 4

    before = sorted(p.name for p in run.iterdir())
    out0, out1, written = launch(["--resume", "--epochs", "3"])
    assert written == before  # rank 1 alone changed nothing in the run dir
    assert "resuming from" in out0 and "epoch 3/3" in out0 and "resuming" not in out1
    assert [int(r["epoch"]) for r in read_csv(run / "metrics.csv")] == [0, 1, 2]
    r0, r1 = samples(run, 0), samples(run, 1)
    assert sorted(r0) == sorted(r1) == [1, 2, 3, 4, 5, 6]
    assert sorted(r0[5] + r0[6] + r1[5] + r1[6]) == list(range(8))
    assert load_model(run / "checkpoints" / "last.ckpt")[2]["epoch"] == 2


@pytest.mark.parametrize(("env", "devices", "nodes", "expected"), [
    # torchrun on node 1 of 2, 2 processes per node: TorchElasticEnvironment reads RANK
    ({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "GROUP_RANK": "1", "LOCAL_WORLD_SIZE": "2"}, 2, 2, 3),
    # Lightning's own launcher with --num-nodes: NODE_RANK x devices + LOCAL_RANK
    ({"NODE_RANK": "1", "LOCAL_RANK": "1"}, 2, 2, 3),
    # SLURM, node 1 of 2, one task per node
    ({"SLURM_NTASKS": "2", "SLURM_NTASKS_PER_NODE": "1", "SLURM_NNODES": "2", "SLURM_PROCID": "1",
      "SLURM_LOCALID": "0", "SLURM_NODEID": "1", "SLURM_JOB_NAME": "emp"}, 1, 2, 1),
])
def test_the_global_rank_comes_from_lightnings_cluster_environment(monkeypatch, env, devices, nodes, expected) -> None:
    import lightning.pytorch as pl

    from emp_model.training import global_rank

    for key in list(os.environ):
        if key.startswith(("SLURM_", "TORCHELASTIC_")) or key in ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK"):
            monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    trainer = pl.Trainer(accelerator="cpu", devices=devices, num_nodes=nodes, strategy="ddp", logger=False,
                         enable_checkpointing=False, enable_progress_bar=False)
    assert global_rank(trainer) == expected and trainer.world_size == devices * nodes
