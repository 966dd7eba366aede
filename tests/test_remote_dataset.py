"""A dataset of 4 shards on a real S3-protocol server (moto on 127.0.0.1) reads as one: the same stats as
the same shards on local disk, the same training batches with loader workers, and a tiny training run."""

from __future__ import annotations

import numpy as np
import pytest
from s3_fixtures import s3_server  # noqa: F401 - the fixture
from train_fixtures import normalized_store, tiny_options

from emp_data.manifest import dataset_hash, shard_entry, write_manifest
from emp_data.multistore import MultiStore
from emp_data.objstore import upload_store
from emp_data.stats import store_stats
from emp_data.store import ScenarioStore, open_store


@pytest.fixture
def four_shards(tmp_path, s3_server):  # noqa: F811
    """4 normalized shard stores on local disk, and the same 4 uploaded with a manifest to S3."""
    local = [ScenarioStore(normalized_store(tmp_path / f"shard-{k}.zarr", 5, seed0=10 * k)) for k in range(4)]
    url = s3_server.url("datasets/fleet")
    for k in range(len(local)):
        upload_store(tmp_path / f"shard-{k}.zarr", f"{url}/shards/shard-{k:05d}.zarr")
    write_manifest(url, [shard_entry(s, f"shards/shard-{k:05d}.zarr") for k, s in enumerate(local)], local[0].attrs)
    return local, url


def _without_paths(stats: dict) -> dict:
    # (and the content hash: a dataset's is its manifest's, of its shards' hashes; a MultiStore of the
    # same shards shows its first shard's)
    return {k: v for k, v in stats.items()
            if k not in ("store", "path", "label", "size_bytes", "bytes", "content_hash")}


def test_four_shards_on_s3_read_as_one_with_the_stats_of_the_same_data_on_disk(four_shards):
    local, url = four_shards
    remote = open_store(url)
    assert len(remote) == 20 and remote.shards.opened == 0
    assert _without_paths(store_stats(remote)) == _without_paths(store_stats(MultiStore(local)))
    assert store_stats(remote)["content_hash"] == dataset_hash(
        [shard_entry(s, f"shards/shard-{k:05d}.zarr") for k, s in enumerate(local)])
    for i in (0, 7, 19):
        np.testing.assert_array_equal(remote[i].states["x"], MultiStore(local)[i].states["x"])


def test_the_loader_reads_the_remote_dataset_with_two_workers_as_the_local_one(four_shards):
    from emp_model.dataset import make_dataloader

    local, url = four_shards
    remote_batches = list(make_dataloader(url, batch_size=4, seed=3, num_workers=2))
    local_batches = list(make_dataloader(MultiStore(local), batch_size=4, seed=3, num_workers=0))
    assert len(remote_batches) == len(local_batches) == 5
    for a, b in zip(remote_batches, local_batches, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if hasattr(a[k], "shape"):
                assert np.array_equal(np.asarray(a[k]), np.asarray(b[k])), k


def test_a_tiny_training_run_on_the_s3_dataset(four_shards, tmp_path):
    from emp_model.training import TrainConfig, train

    _, url = four_shards
    cfg = TrainConfig.from_dict({**tiny_options(epochs=1, num_workers=1), "dataset": url, "out": str(tmp_path / "run")})
    train(cfg)
    assert (tmp_path / "run" / "last.ckpt").exists() or list((tmp_path / "run").rglob("*.ckpt"))


@pytest.mark.parametrize("command, expect", [
    (["stats"], "20"),  # the dataset's 20 scenes
    (["validate"], "shard-00003.zarr: 5 scenes"),  # each shard checked
    (["query", "SELECT count(*) AS n FROM scenes"], "20"),
])
def test_store_commands_read_the_s3_dataset(four_shards, command, expect):
    from typer.testing import CliRunner

    from emp_cli.app import app

    _, url = four_shards
    res = CliRunner().invoke(app, [command[0], url, *command[1:]])
    assert res.exit_code == 0, res.output
    assert expect in res.output
