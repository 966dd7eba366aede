"""No command writes into, over or around its own input, however the path is spelled (issue 19 item 1)."""

from __future__ import annotations

import os
import shutil

import pytest

from emp_data.errors import ConfigError
from emp_data.paths import check_output_paths
from tests.test_window import files_bytes, run_emp, write_logs


def test_check_output_paths_sees_through_aliases(tmp_path):
    src = tmp_path / "s"
    (src / "inner").mkdir(parents=True)
    os.symlink(src, tmp_path / "alias")
    os.symlink(tmp_path, tmp_path / "up")
    for out, what in [
        (src, "is the input"),
        (tmp_path / "alias", "is the input"),  # a symlink to the input
        (tmp_path / "x" / ".." / "s", "is the input"),  # .. (x does not even exist)
        (str(src) + "//", "is the input"),
        (src / "inner", "inside"),  # an existing folder inside
        (src / "new" / "deeper", "inside"),  # a new one inside
        (tmp_path / "alias" / "new", "inside"),  # inside, through the symlink
        (tmp_path / "up" / "s" / "new", "inside"),  # inside, through a symlinked parent
        (tmp_path, "contains"),  # the input lies inside the output
        (tmp_path / "up", "contains"),
    ]:
        with pytest.raises(ConfigError, match=what):
            check_output_paths([src], out)
    # the input given through an alias is the same folder too
    with pytest.raises(ConfigError, match="is the input"):
        check_output_paths([tmp_path / "alias"], src)
    # siblings are fine, and a name that merely starts like the input
    check_output_paths([src], tmp_path / "s2")
    check_output_paths([src], tmp_path / "other" / "s")
    check_output_paths(["s3://bucket/store"], tmp_path / "out")


@pytest.fixture
def store(tmp_path):
    from emp_data.transforms.testing import fleet_log

    path = tmp_path / "s"
    write_logs(path, [fleet_log("fleet", 0.4, agents_alive=12, seed=1)])
    return path


@pytest.mark.parametrize("command", ["window", "filter", "normalize", "shape"])
def test_every_shaping_command_refuses_its_own_input(store, tmp_path, capsys, command):
    src = store
    if command in ("filter", "normalize"):  # they need windowed scenes
        assert run_emp(["window", store, "--out", tmp_path / "w"], capsys)[0] == 0
        src = tmp_path / "w"
    shutil.copytree(src, tmp_path / "vict")
    os.symlink(tmp_path / "vict", tmp_path / "alias")
    before = files_bytes(tmp_path / "vict")
    for args in (
        [command, tmp_path / "alias", "--out", tmp_path / "vict", "--overwrite"],  # the example
        [command, tmp_path / "vict", "--out", tmp_path / "vict" / "inner"],
        [command, tmp_path / "vict", "--out", tmp_path, "--overwrite"],
    ):
        code, _, err = run_emp(args, capsys)
        assert code != 0 and "the output" in err and len(err.strip().splitlines()) == 1, err
    assert files_bytes(tmp_path / "vict") == before  # nothing written into, over or beside it
    assert not any(p.name.startswith(".inner") for p in (tmp_path / "vict").iterdir())


@pytest.mark.parametrize("where", ["is the input", "inside", "contains"])
def test_an_import_never_writes_into_over_or_around_its_source(av2_sample_dir, tmp_path, where):
    """`emp import av2 data --out data --overwrite` would delete the very scenarios being imported."""
    from typer.testing import CliRunner

    from emp_cli.app import app

    src = tmp_path / "data" / "val"
    shutil.copytree(av2_sample_dir, src / av2_sample_dir.name)
    os.symlink(src, tmp_path / "alias")
    out = {"is the input": tmp_path / "alias", "inside": src / "store", "contains": tmp_path / "data"}[where]
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    res = CliRunner().invoke(app, ["import", "av2", str(src), "--out", str(out), "--overwrite"])
    assert res.exit_code == 1, res.output
    assert where in res.output
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # nothing written or removed


@pytest.mark.parametrize("src, out, why", [
    ("s3://b/x", "s3://b/x", "is the input store"),
    ("s3://b/x", "s3://b//x/", "is the input store"),
    ("s3://b/x", "s3a://b/y/../x", "is the input store"),
    ("s3://b/x", "s3://b/x/windows", "lies inside the input store"),
    ("s3://b/x/logs.zarr", "s3://b/x", "contains the input store"),
])
def test_an_object_store_output_over_or_around_its_input_is_refused(src, out, why):
    with pytest.raises(ConfigError, match=why):
        check_output_paths([src], out)


def test_object_store_outputs_beside_their_input_or_elsewhere_are_allowed(tmp_path):
    check_output_paths(["s3://b/x"], "s3://b/x2")  # a sibling whose name starts alike
    check_output_paths(["s3://b/x"], "s3://other/x")  # another bucket
    check_output_paths(["s3://b/x"], "gs://b/x")  # another store
    check_output_paths([tmp_path / "x"], "s3://b" + str(tmp_path / "x"))  # a URL is never a local folder
    src = tmp_path / "s"
    src.mkdir()
    with pytest.raises(ConfigError, match="is the input store"):  # file:// is a local path
        check_output_paths([src], f"file://{src}")
