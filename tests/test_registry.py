"""Registry add/list/info/remove, names and paths interchangeable, shards read as one, hostile names."""

from __future__ import annotations

import json

import pytest
from conftest import make_scene, store_attrs
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.datasets import register_dataset
from emp_data.errors import ConfigError
from emp_data.registry import registry_file, resolve_paths
from emp_data.store import StoreWriter, open_store

runner = CliRunner()


def make_store(path, seeds, **attrs):
    with StoreWriter(path, store_attrs(**attrs)) as w:
        w.append([make_scene(s) for s in seeds])
    return path


def run(*args):
    return runner.invoke(app, list(args))


def test_add_list_info_remove(tmp_path):
    path = make_store(tmp_path / "a", [1, 2, 3])
    assert run("datasets", "add", "mine", str(path)).exit_code == 0
    listed = run("datasets", "list")
    assert "mine" in listed.output and str(path) in listed.output
    info = run("datasets", "info", "mine", "--json")
    doc = json.loads(info.output)
    assert doc["counts"]["scenes"] == 3 and doc["frame"] == "global" and doc["size_bytes"] > 0
    assert doc["lineage"]["content_hash"]
    # a name and its path open the same store
    assert len(open_store("mine")) == len(open_store(str(path))) == 3
    assert run("datasets", "remove", "mine").exit_code == 0
    assert path.exists(), "remove must never delete data"
    gone = run("datasets", "info", "mine")
    assert gone.exit_code == 1 and "no dataset named 'mine'" in gone.output


def test_unknown_name_is_a_clear_error():
    res = run("validate", "nosuchdataset")
    assert res.exit_code == 1
    assert "no dataset named 'nosuchdataset'" in res.output
    assert "Traceback" not in res.output


def test_shards_read_as_one(tmp_path):
    a = make_store(tmp_path / "a", [1, 2])
    b = make_store(tmp_path / "b", [3, 4, 5])
    register_dataset("both", [str(a), str(b)])
    ds = open_store("both")
    assert len(ds) == 5
    assert [ds[i].scene_id for i in range(5)] == [f"scene-{s}" for s in (1, 2, 3, 4, 5)]
    agents = ds.polars("agents")
    assert agents.height == sum(make_scene(s).num_agents for s in (1, 2, 3, 4, 5))
    scenes = ds.polars("scenes")
    # starts are shifted so they index the concatenated agents table
    last = scenes.row(4, named=True)
    assert agents["track_id"][last["agent_start"]] == "track-5-0"


def test_incompatible_shards_refused(tmp_path):
    a = make_store(tmp_path / "a", [1])
    b = make_store(tmp_path / "b", [2], hz=20.0)
    with pytest.raises(Exception, match="hz is 20.0"):
        register_dataset("mixed", [str(a), str(b)])


@pytest.mark.parametrize("name", ["../evil", "a/b", "..", ".hidden", "x" * 200, "", "a b"])
def test_names_cannot_escape(tmp_path, name):
    path = make_store(tmp_path / "a", [1])
    with pytest.raises(ConfigError, match="invalid dataset name"):
        register_dataset(name, [str(path)])
    assert json.loads(registry_file().read_text())["datasets"] == {} if registry_file().exists() else True


def test_corrupted_registry_is_a_clear_error_and_paths_still_work(tmp_path):
    path = make_store(tmp_path / "a", [1])
    registry_file().parent.mkdir(parents=True, exist_ok=True)
    registry_file().write_text("{not json")
    res = run("datasets", "list")
    assert res.exit_code == 1
    assert str(registry_file()) in res.output and "corrupted" in res.output
    # commands given a path do not need the registry
    assert run("validate", str(path)).exit_code == 0
    assert resolve_paths(str(path)) == [str(path)]


def test_a_dataset_names_each_store_once_and_its_shards_are_shaped_alike(tmp_path, monkeypatch):
    """The same store twice made a dataset that read every scene twice; a filtered shard next to an
    unfiltered one made one dataset of two kinds of scene. Both are refused, naming the stores."""
    from emp_data.errors import StoreError
    from emp_data.transforms.driver import run_transform

    monkeypatch.setenv("EMP_HOME", str(tmp_path / "home"))
    for k in range(2):
        with StoreWriter(tmp_path / f"s{k}", store_attrs()) as w:
            w.append([make_scene(10 * k + i) for i in range(3)])
    with pytest.raises(ConfigError, match="the same store as"):
        register_dataset("dup", [str(tmp_path / "s0"), str(tmp_path / "s1"), str(tmp_path / "s0")])
    (tmp_path / "link").symlink_to(tmp_path / "s1")
    with pytest.raises(ConfigError, match="the same store as"):
        register_dataset("dup", [str(tmp_path / "s1"), str(tmp_path / "link")])
    run_transform(tmp_path / "s1", tmp_path / "s1-shaped", command="demo-shape", config={"k": 1},
                  transform=lambda scenes: scenes)
    with pytest.raises(StoreError, match="shaped by .*emp demo-shape.* but .* by nothing"):
        register_dataset("mixed", [str(tmp_path / "s0"), str(tmp_path / "s1-shaped")])
    entry = register_dataset("ok", [str(tmp_path / "s0"), str(tmp_path / "s1")])
    assert len(entry["paths"]) == 2
