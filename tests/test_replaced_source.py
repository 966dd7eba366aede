"""A shaping job whose source is replaced after the client planned it stops, in one line naming the
source, instead of shaping a mix of two sources: each task compares the content hash of the source it
opens with the one the plan recorded. Both kinds of source: one store, and a dataset of shard stores
(whose content hash is its manifest's, `emp_data.manifest.dataset_hash`)."""

from __future__ import annotations

import pytest
from conftest import make_scene, store_attrs

from emp_data.errors import StoreError
from emp_data.store import StoreWriter, open_store
from emp_data.transforms.units import run_shaping_units, scene_planner


def _store(path, first_seed: int, overwrite: bool = False) -> None:
    with StoreWriter(path, store_attrs(), overwrite=overwrite) as w:
        w.append([make_scene(s) for s in range(first_seed, first_seed + 6)])
        w.commit()


def _dataset(path, first_seed: int, overwrite: bool = False) -> None:
    """Two shard stores committed as one dataset, as `emp ... --shards` writes them."""
    from emp_data.shard_jobs import commit_dataset, start_dataset, write_shard

    groups = [range(first_seed, first_seed + 3), range(first_seed + 3, first_seed + 6)]
    start_dataset(str(path), f"plan-{first_seed}", 2, overwrite=overwrite, resume=False)
    entries = {k: write_shard(str(path), k, [make_scene(s) for s in g], store_attrs()) for k, g in enumerate(groups)}
    commit_dataset(str(path), entries, 2)


@pytest.mark.parametrize("kind", ["store", "dataset"])
def test_a_shaping_job_whose_source_is_replaced_after_planning_stops_with_one_line(tmp_path, kind):
    src = tmp_path / "src"
    write = _store if kind == "store" else _dataset
    write(src, 0)
    store = open_store(src)
    planned = store.attrs["lineage"]["content_hash"]
    assert planned  # (a dataset has one too: without it no task could tell)
    job, units, _ = scene_planner()(store)  # what `emp normalize` plans on the client
    write(src, 50, overwrite=True)
    with pytest.raises(StoreError) as err:
        run_shaping_units(store, tmp_path / "out.zarr", store_attrs(), job=job, units=units, workers=2)
    message = str(err.value)
    assert "\n" not in message and message.startswith(str(src)), message
    assert "replaced while this job ran" in message and planned in message
    assert not (tmp_path / "out.zarr" / "zarr.json").exists()  # nothing committed
