"""The corrupt-store corpus: a real store written by StoreWriter, damaged one way per case, then opened and
read whole (every scene, every column, and the SQL shard scans). Each case must end in ONE line that names
the store, the array and the file (absolute path) and says what is wrong; never a raw OverflowError,
MemoryError, ZeroDivisionError or IndexError, never wrong numbers, never an allocation the file does not
justify. docs/reliability.md lists these cases.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import google_crc32c
import numpy as np
import pytest
from conftest import make_scene, store_attrs

from emp_data.errors import StoreError
from emp_data.schema import TABLES
from emp_data.sql import ShardScan
from emp_data.store import ScenarioStore, StoreWriter
from emp_data.validate import validate_store

INDEX = 64 * 16 + 4  # a shard's index: 64 (offset, nbytes) pairs and their crc32c


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pristine") / "s"
    with StoreWriter(path, store_attrs()) as w:
        w.append([make_scene(i, n_agents=40, n_steps=60, n_lanes=8) for i in range(30)])
    return path


@pytest.fixture
def store(pristine, tmp_path) -> Path:
    import shutil

    copy = tmp_path / "s"
    shutil.copytree(pristine, copy)
    return copy


def _meta(p: Path, array: str) -> dict:
    return json.loads((p / array / "zarr.json").read_text())


def _edit_meta(p: Path, array: str, fn: Callable[[dict], None]) -> None:
    meta = _meta(p, array)
    fn(meta)
    (p / array / "zarr.json").write_text(json.dumps(meta))


def _crc(b: bytes) -> bytes:
    return struct.pack("<I", google_crc32c.value(b))


def _rewrite_index(shard: Path, fn: Callable[[np.ndarray], None]) -> None:
    """Change a shard's index and give it a valid checksum: damage the index checksum cannot see."""
    buf = shard.read_bytes()
    index = np.frombuffer(buf[-INDEX:-4], "<u8").reshape(-1, 2).copy()
    fn(index)
    shard.write_bytes(buf[:-INDEX] + index.tobytes() + _crc(index.tobytes()))


def _first_chunk(shard: Path) -> tuple[int, int]:
    index = np.frombuffer(shard.read_bytes()[-INDEX:-4], "<u8").reshape(-1, 2)
    return int(index[0, 0]), int(index[0, 1])


def flip_bit(p: Path) -> None:
    shard = p / "states/x/c/0"
    off, n = _first_chunk(shard)
    buf = bytearray(shard.read_bytes())
    buf[off + n // 2] ^= 0x10
    shard.write_bytes(bytes(buf))


def blosc_claims_huge(p: Path) -> None:
    """A chunk whose blosc header claims 4 GB, with a valid chunk checksum: decoding must not allocate it."""
    shard = p / "states/x/c/0"
    off, n = _first_chunk(shard)
    buf = bytearray(shard.read_bytes())
    chunk = bytearray(buf[off : off + n - 4])
    chunk[4:8] = struct.pack("<I", 0xFFFFFFF0)
    buf[off : off + n] = bytes(chunk) + _crc(bytes(chunk))
    shard.write_bytes(bytes(buf))


def index_past_end(p: Path) -> None:
    def far(index):
        index[0] = (1 << 62, 1 << 40)

    _rewrite_index(p / "states/x/c/0", far)


def index_overflow(p: Path) -> None:
    def overflow(index):
        index[0] = (2**64 - 2, 2**63)  # offset + nbytes overflows 64 bits

    _rewrite_index(p / "states/y/c/0", overflow)


def truncate(p: Path) -> None:
    shard = p / "states/x/c/0"
    shard.write_bytes(shard.read_bytes()[:100])


def cut_tail(p: Path) -> None:
    """Half the file lost from the end: the bytes where the index should be are data."""
    shard = p / "states/vx/c/0"
    buf = shard.read_bytes()
    shard.write_bytes(buf[: len(buf) // 2])


def empty_shard(p: Path) -> None:
    (p / "states/x/c/0").write_bytes(b"")


def missing_shard(p: Path) -> None:
    (p / "states/heading/c/0").unlink()


def dtype_edited(p: Path) -> None:
    _edit_meta(p, "states/x", lambda m: m.update(data_type="int8"))


def shape_grown(p: Path) -> None:
    _edit_meta(p, "states/x", lambda m: m.update(shape=[m["shape"][0] * 1000]))


def shape_shrunk(p: Path) -> None:
    _edit_meta(p, "states/y", lambda m: m.update(shape=[m["shape"][0] - 7]))


def chunk_zero(p: Path) -> None:
    _edit_meta(p, "states/x", lambda m: m["codecs"][0]["configuration"].update(chunk_shape=[0]))


def shape_not_a_length(p: Path) -> None:
    _edit_meta(p, "agents/step_count", lambda m: m.update(shape=[-5]))


def column_linked_to_another_store(p: Path) -> None:
    import shutil

    other = p.parent / "other"
    with StoreWriter(other, store_attrs()) as w:
        w.append([make_scene(100 + i, n_agents=40, n_steps=60, n_lanes=8) for i in range(30)])
    shutil.rmtree(p / "states/x")
    os.symlink(other / "states/x", p / "states/x")


def focal_out_of_range(p: Path) -> None:
    _patch_array(p, "scenes/focal_agent", lambda a: a.__setitem__(3, 10_000))


def counts_do_not_add_up(p: Path) -> None:
    # scene 0 claims fewer agents (its range stays inside the table): the agents table holds more
    _patch_array(p, "scenes/agent_count", lambda a: a.__setitem__(0, a[0] - 1))


def attrs_counts_edited(p: Path) -> None:
    meta = json.loads((p / "zarr.json").read_text())
    meta["attributes"]["counts"]["states"] += 1
    (p / "zarr.json").write_text(json.dumps(meta))


def _patch_array(p: Path, array: str, fn) -> None:
    import zarr

    a = zarr.open_array(str(p / array), mode="r+")
    values = a[:]
    fn(values)
    a[:] = values


@dataclass
class Case:
    id: str
    damage: Callable[[Path], None]
    array: str  # the array the message must name
    message: str  # what it must say
    file: str | None = None  # the file it must name (relative to the store), where there is one


CASES = [
    Case("bit-flip-in-chunk", flip_bit, "states/x", "fails its checksum", "states/x/c/0"),
    Case("blosc-header-claims-4gb", blosc_claims_huge, "states/x", "claims", "states/x/c/0"),
    Case("index-points-past-end", index_past_end, "states/x", "past the data of this", "states/x/c/0"),
    Case("index-offset-overflows", index_overflow, "states/y", "past the data of this", "states/y/c/0"),
    Case("shard-truncated", truncate, "states/x", "truncated", "states/x/c/0"),
    Case("shard-tail-cut", cut_tail, "states/vx", "shard index fails its checksum", "states/vx/c/0"),
    Case("shard-zero-length", empty_shard, "states/x", "empty (0 bytes)", "states/x/c/0"),
    Case("shard-missing", missing_shard, "states/heading", "missing", "states/heading/c/0"),
    Case("dtype-edited", dtype_edited, "states/x", "data_type is int8", "states/x/zarr.json"),
    Case("shape-grown", shape_grown, "states/x", "metadata claims", "states/x/c/1"),
    Case("shape-shrunk", shape_shrunk, "states/y", "must have equal lengths", "states/y/zarr.json"),
    Case("chunk-shape-zero", chunk_zero, "states/x", "must be positive", "states/x/zarr.json"),
    Case("shape-negative", shape_not_a_length, "agents/step_count", "not one non-negative length",
         "agents/step_count/zarr.json"),
    Case("column-symlinked-to-other-store", column_linked_to_another_store, "states/x", "symbolic link", "states/x"),
    Case("focal-agent-out-of-range", focal_out_of_range, "scenes/focal_agent", "names focal agent 10000",
         "scenes/focal_agent/zarr.json"),
    Case("scene-counts-do-not-add-up", counts_do_not_add_up, "scenes/agent_count", "the scenes hold",
         "scenes/agent_count/zarr.json"),
    Case("attrs-counts-edited", attrs_counts_edited, "states/", "attributes count", None),
]


def _read_everything(path: Path) -> None:
    store = ScenarioStore(path)
    list(store.iter_scenes(batch_size=7))
    for table, cols in TABLES.items():
        for name, col in cols.items():
            store.column(table, name)
            if not col.is_string and not store._absent_summary(table, name):
                scan = ShardScan.open(store, table, name)
                assert scan is not None
                scan.read()


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_corrupt_store_is_refused_with_one_line(case: Case, store: Path) -> None:
    case.damage(store)
    with pytest.raises(StoreError) as err:
        _read_everything(store)
    text = str(err.value)
    assert "\n" not in text, text
    assert case.message in text, text
    assert str(store) in text and case.array in text, text
    if case.file is not None:
        assert str(store / case.file) in text, text  # the absolute path of the file
    if case.message != "truncated":
        assert "truncated" not in text, text  # "truncated" only where the file really is
    report = validate_store(str(store))
    assert not report.ok


def test_pristine_store_reads_and_validates(pristine) -> None:
    """The corpus's baseline: the undamaged store passes every read above and validate."""
    _read_everything(pristine)
    assert validate_store(str(pristine)).ok


def test_bit_flip_changes_no_value_silently(store) -> None:
    """Before chunk checksums a flipped bit in a compressed chunk moved positions and validate said ok."""
    before = ScenarioStore(store).column("states", "x")
    flip_bit(store)
    with pytest.raises(StoreError, match="fails its checksum"):
        np.testing.assert_array_equal(ScenarioStore(store).column("states", "x"), before)
    assert "fails its checksum" in str(validate_store(str(store)).violations)


@pytest.mark.parametrize("case", [c for c in CASES if c.file and c.file.endswith("/c/0") and "states/x" in c.array],
                         ids=lambda c: c.id)
def test_emp_query_on_a_corrupt_store_prints_the_stores_one_line(case: Case, store: Path) -> None:
    """Damage found while duckdb pulls a table's stream used to come back as duckdb's error with a whole
    Python traceback flattened into its 'one line'; it is now the store's own line."""
    from typer.testing import CliRunner

    from emp_cli.app import app

    case.damage(store)
    res = CliRunner().invoke(app, ["query", str(store), "SELECT sum(x) FROM states"])
    assert res.exit_code == 1, res.output
    line = res.output.strip()
    assert "Traceback" not in line and "\n" not in line, line
    assert case.message in line and str(store / case.file) in line, line
