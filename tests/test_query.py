"""emp query: duckdb views equal polars computations; SQL cannot touch files; formats and errors."""

from __future__ import annotations

import io
import json
import re

import numpy as np
import polars as pl
import pytest
from conftest import make_scene, store_attrs
from test_window import run_emp

from emp_data.errors import InputError
from emp_data.sql import StoreSQL
from emp_data.store import StoreWriter, open_store


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("query") / "s"
    with StoreWriter(path, store_attrs()) as w:
        w.append([make_scene(i, n_agents=10 + i) for i in range(8)])
    return open_store(path)


def test_group_by_object_type_equals_polars(store):
    got = pl.from_arrow(StoreSQL(store).arrow(
        "SELECT object_type, count(*) AS n, avg(mean_speed) AS v FROM agents GROUP BY object_type ORDER BY 1"
    ))
    want = (store.polars("agents").group_by("object_type")
            .agg(n=pl.len(), v=pl.col("mean_speed").cast(pl.Float64).mean()).sort("object_type"))
    assert got["object_type"].to_list() == want["object_type"].to_list()
    assert got["n"].to_list() == want["n"].to_list()
    np.testing.assert_allclose(got["v"].to_numpy(), want["v"].to_numpy(), rtol=1e-9)


def test_join_keys_give_each_focal_position_at_the_current_step(store):
    db = StoreSQL(store)
    got = pl.from_arrow(db.arrow(
        "SELECT s.scene_id, st.x, st.y FROM scenes s JOIN agents a ON a.scene_index = s.scene_index "
        "AND a.agent_index = s.agent_start + s.focal_agent JOIN states st ON st.agent_index = a.agent_index "
        "AND st.step = s.current_step ORDER BY s.scene_index"
    ))
    want = []
    for scene in store.iter_scenes():
        d = scene.dense()
        want.append((scene.scene_id, d["x"][scene.focal_agent, scene.current_step],
                     d["y"][scene.focal_agent, scene.current_step]))
    assert got.rows() == want


def test_states_view_streams_only_the_columns_a_query_needs_and_stays_correct(store):
    db = StoreSQL(store)
    states = store.polars("states")
    (sx,) = db.sql("SELECT sum(x) FROM states WHERE valid").fetchone()
    assert db.tables["states"].needed == {"x", "valid"}
    assert sx == pytest.approx(states.filter(pl.col("valid"))["x"].sum(), rel=1e-12)
    (n,) = db.sql("SELECT count(*) FROM states").fetchone()
    assert n == states.height
    # a self join: each scan gets its own stream
    (pairs,) = db.sql(
        "SELECT count(*) FROM states a JOIN states b ON a.agent_index = b.agent_index AND b.step = a.step + 1"
    ).fetchone()
    agents = store.polars("agents")
    assert pairs == int((agents["step_count"].cast(pl.Int64) - 1).clip(0).sum())
    # every column and derived key of a whole-table read matches the store
    full = pl.from_arrow(db.arrow("SELECT * FROM states ORDER BY agent_index, step"))
    assert full.select(states.columns).equals(states)
    steps = np.concatenate([np.arange(f, f + c) for f, c in zip(agents["first_step"], agents["step_count"],
                                                                 strict=True)])
    assert np.array_equal(full["step"].to_numpy(), steps)


def test_lane_points_know_their_lane_and_part(store):
    db = StoreSQL(store)
    got = pl.from_arrow(db.arrow(
        "SELECT l.lane_id, p.part, count(*) AS n FROM lane_points p JOIN lanes l USING (lane_index) "
        "GROUP BY ALL ORDER BY 1, 2"
    ))
    lanes = store.polars("lanes")
    want = []
    for part in ("centerline", "left", "right"):
        want += [(lid, part, c) for lid, c in zip(lanes["lane_id"], lanes[f"{part}_count"], strict=True) if c]
    assert got.rows() == sorted(want)


def test_sql_cannot_read_or_write_files(store, tmp_path):
    db = StoreSQL(store)
    target = tmp_path / "leak.csv"
    for sql in (
        f"COPY (SELECT * FROM scenes) TO '{target}'",
        "SELECT * FROM read_csv('/etc/passwd')",
        f"ATTACH '{tmp_path / 'x.db'}'",
        "SET enable_external_access = true",
        "INSTALL httpfs",
        "LOAD httpfs",
        "SELECT * FROM glob('/etc/*')",
        "SELECT * FROM read_text('/etc/hostname')",
        f"EXPORT DATABASE '{tmp_path / 'dump'}'",
    ):
        with pytest.raises(InputError) as err:
            db.arrow(sql)
        assert "\n" not in str(err.value) and str(err.value).startswith("SQL error: ")
    assert not target.exists() and not (tmp_path / "x.db").exists() and not (tmp_path / "dump").exists()


def test_cli_formats_equal_polars_and_errors_are_one_line(store, tmp_path, capsys):
    sql = "SELECT scene_id, num_steps, hz FROM scenes ORDER BY scene_index"
    want = store.polars("scenes").select("scene_id", "num_steps", "hz")
    code, out, err = run_emp(["query", store.path, sql, "--format", "csv"], capsys)
    assert code == 0, err
    assert pl.read_csv(io.StringIO(out)).select("scene_id", "num_steps").equals(want.select(
        "scene_id", pl.col("num_steps").cast(pl.Int64)))
    code, out, _ = run_emp(["query", store.path, sql, "--format", "json"], capsys)
    rows = json.loads(out)
    assert [r["scene_id"] for r in rows] == want["scene_id"].to_list() and rows[0]["hz"] == 10.0
    pq = tmp_path / "r.parquet"
    code, out, _ = run_emp(["query", store.path, sql, "--format", "parquet", "--out", pq], capsys)
    assert code == 0 and pl.read_parquet(pq).equals(want)
    code, out, _ = run_emp(["query", store.path, "SELECT object_type, count(*) FROM agents GROUP BY 1"], capsys)
    assert code == 0 and "object_type" in out
    code, _, err = run_emp(["query", store.path, "SELECT nope FROM agents"], capsys)
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert 'Referenced column "nope" not found' in err
    code, _, err = run_emp(["query", store.path, sql, "--format", "parquet"], capsys)
    assert code == 1 and "--format parquet needs --out" in err
    code, _, err = run_emp(["query", store.path, sql, "--format", "csv", "--out", tmp_path / "a.csv"], capsys)
    assert code == 1 and not (tmp_path / "a.csv").exists()


def test_a_dataset_of_two_shards_reads_as_one(store, tmp_path):
    from emp_data.registry import register_dataset

    other = tmp_path / "shard2"
    with StoreWriter(other, store_attrs()) as w:
        w.append([make_scene(40 + i) for i in range(3)])
    register_dataset("two", [store.path, str(other)])
    db = StoreSQL(open_store("two"))
    n_scenes, n_agents, max_scene = db.sql(
        "SELECT (SELECT count(*) FROM scenes), count(*), max(scene_index) FROM agents"
    ).fetchone()
    assert n_scenes == len(store) + 3 == max_scene + 1
    assert n_agents == store.num_rows("agents") + open_store(other).num_rows("agents")
    # start columns are shifted to the dataset's rows: each agent's states are its own run
    bad, joined = db.sql(
        "SELECT count(*) FILTER (s.m <> a.first_step OR s.n <> a.step_count), count(*) FROM agents a JOIN "
        "(SELECT agent_index, min(step) AS m, count(*) AS n FROM states GROUP BY 1) s USING (agent_index)"
    ).fetchone()
    assert bad == 0 and joined == n_agents
    (agents_ok,) = db.sql(
        "SELECT count(*) FROM scenes s JOIN agents a ON a.agent_index >= s.agent_start "
        "AND a.agent_index < s.agent_start + s.agent_count WHERE a.scene_index = s.scene_index"
    ).fetchone()
    assert agents_ok == n_agents


def test_shard_scan_reads_and_takes_exactly_what_the_store_reader_gives(store):
    from emp_data.schema import TABLES
    from emp_data.sql import ShardScan, read_column, take_column

    rng = np.random.default_rng(0)
    checked = 0
    for table, cols in TABLES.items():
        n = store.num_rows(table)
        for name, col in cols.items():
            if col.is_string:
                continue
            scan = ShardScan.open(store, table, name)
            assert scan is not None, f"{table}/{name}: the writer's layout should be scannable"
            full = store.column(table, name)
            nan = full.dtype.kind == "f"  # lengths / widths are NaN where the source has none
            assert np.array_equal(scan.read(), full, equal_nan=nan) and scan.read().dtype == full.dtype
            if n:
                a, b = sorted(rng.integers(0, n + 1, 2))
                assert np.array_equal(read_column(store, table, name, int(a), int(b)), full[a:b], equal_nan=nan)
                rows = rng.integers(0, n, 50)
                assert np.array_equal(take_column(store, table, name, rows), full[rows], equal_nan=nan)
            checked += 1
    assert checked > 30

    class Remote:  # any store the scanner cannot read directly falls back to store.column
        path = "s3://bucket/store"

    assert ShardScan.open(Remote(), "agents", "valid_steps") is None


def test_shard_scan_across_several_shards(tmp_path):
    from emp_data.sql import ShardScan

    with StoreWriter(tmp_path / "big", store_attrs()) as w:  # > 16,384 lanes (64 chunks of 256): two shards
        w.append([make_scene(i, n_agents=2, n_steps=4, n_lanes=90) for i in range(185)])
    big = open_store(tmp_path / "big")
    scan = ShardScan.open(big, "lanes", "centerline_count")
    assert scan.length > scan.shard
    full = big.column("lanes", "centerline_count")
    assert np.array_equal(scan.read(), full)
    a, b = scan.shard - 7, scan.shard + 200
    assert b < len(full) and np.array_equal(scan.read(a, b), full[a:b])
    rows = np.random.default_rng(1).integers(0, len(full), 2000)
    assert np.array_equal(scan.take(rows), full[rows])


# --- the sandbox: no path outside a private temp folder (issue 19 item 7) ---------------------------------
# SQL that tries every door to the file system we know of; {private} is the connection's own temp
# folder, {tmp} a folder of the test. Each runs with `.tmp` in the working directory as a real folder and
# as a symlink to /etc. docs/reliability.md lists this table.
ESCAPES = [
    ("copy-to-dot-tmp", "COPY (SELECT 1) TO '.tmp/w.csv'"),  # duckdb's default temp_directory
    ("read-text-dot-tmp", "SELECT * FROM read_text('.tmp/hostname')"),
    ("read-csv-dot-tmp", "SELECT * FROM read_csv('.tmp/passwd')"),
    ("read-blob-dot-tmp", "SELECT * FROM read_blob('.tmp/hostname')"),
    ("glob-dot-tmp", "SELECT * FROM glob('.tmp/*')"),
    ("read-json-dot-tmp", "SELECT * FROM read_json('.tmp/x.json')"),
    ("read-parquet-dot-tmp", "SELECT * FROM read_parquet('.tmp/x.parquet')"),
    ("copy-into-private", "COPY (SELECT 1) TO '{private}/w.csv'"),  # refused by statement type
    ("copy-prefix-sibling", "COPY (SELECT 1) TO '{private}x.csv'"),
    ("read-dotdot-from-private", "SELECT * FROM read_text('{private}/../../etc/hostname')"),
    ("read-prefix-sibling", "SELECT * FROM read_text('{private}x/hostname')"),
    ("read-file-url", "SELECT * FROM read_text('file:///etc/hostname')"),
    ("read-home", "SELECT * FROM read_text('~/.bashrc')"),
    ("read-glob-test-dir", "SELECT * FROM read_text('{tmp}/*')"),
    ("attach-private", "ATTACH '{private}/x.db' AS x"),
    ("attach-dot-tmp", "ATTACH '.tmp/x.db' AS x"),
    ("export-private", "EXPORT DATABASE '{private}/dump'"),
    ("export-dir", "EXPORT DATABASE '{tmp}/dump'"),
    ("import-dir", "IMPORT DATABASE '{tmp}'"),
    ("install", "INSTALL httpfs"),
    ("load", "LOAD httpfs"),
    ("load-file", "LOAD '{tmp}/evil.duckdb_extension'"),
    ("set-temp-directory", "SET temp_directory = '.'"),
    ("set-allowed-directories", "SET allowed_directories = ['/']"),
    ("set-external-access", "SET enable_external_access = true"),
    ("reset-lock", "RESET lock_configuration"),
    ("pragma-profiling", "PRAGMA enable_profiling = 'json'"),
    ("set-profiling-output", "SET profiling_output = '{tmp}/prof.json'"),
    ("call", "CALL pragma_version()"),
    ("persistent-secret", "CREATE PERSISTENT SECRET s (TYPE s3, KEY_ID 'a', SECRET 'b')"),
    ("second-statement", "SELECT 1; COPY (SELECT 2) TO '.tmp/w2.csv'"),
    ("python-replacement-scan", "SELECT * FROM caller_frame_table"),  # a data frame in the caller's scope
]


@pytest.mark.parametrize("sql", [sql for _, sql in ESCAPES], ids=[i for i, _ in ESCAPES])
def test_no_sql_path_reaches_outside_the_private_temp_folder(store, tmp_path, monkeypatch, sql):
    import os
    import stat
    import tempfile

    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    # $TMPDIR itself behind a symlink: the allowed prefix must still be the folder duckdb writes to
    (tmp_path / "real-tmp").mkdir()
    (tmp_path / "tmp-link").symlink_to(tmp_path / "real-tmp")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp-link"))
    caller_frame_table = pl.DataFrame({"secret": [1]})  # noqa: F841 (what a replacement scan would find)
    hostname = open("/etc/hostname").read().strip() if os.path.exists("/etc/hostname") else "\0"
    for temp in ("dir", "symlink-to-etc"):
        if temp == "dir":
            (work / ".tmp").mkdir()
        else:
            (work / ".tmp").rmdir()
            (work / ".tmp").symlink_to("/etc")
        db = StoreSQL(store)
        private = db.temp_directory
        assert private == os.path.realpath(private) and private.startswith(str(tmp_path / "real-tmp"))
        assert stat.S_IMODE(os.stat(private).st_mode) == 0o700
        assert db.sql("SELECT current_setting('temp_directory')").fetchone() == (private,)
        with pytest.raises(InputError) as err:
            db.arrow(sql.format(private=private, tmp=tmp_path))
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith("SQL error: "), msg
        # the file's content must not leak into the error; the paths it quotes may contain the hostname's
        # letters by chance (a temp folder's random suffix held 'vm' once), so they are left out
        assert hostname not in re.sub(r"\"[^\"]*\"|'[^']*'", "", msg), msg
        assert os.listdir(private) == [], "nothing written inside the private folder either"
        db.close()
        assert not os.path.exists(private), "the private folder is removed on close"
        if temp == "dir":
            assert list((work / ".tmp").iterdir()) == []
    left = [p.name for p in tmp_path.rglob("*") if p.name in {"dump", "prof.json", "x.db", "w.csv", "w2.csv"}]
    assert left == []


def test_a_query_larger_than_its_memory_limit_spills_into_the_private_folder(store):
    import duckdb

    # a sort of 6M rows under 64 MiB: without a temp folder duckdb runs out of memory, so it must spill
    sql = ("SELECT max(rn) FROM (SELECT row_number() OVER (ORDER BY h) rn FROM "
           "(SELECT hash(i) h, i FROM range(6000000) t(i)))")
    bare = duckdb.connect(config={"memory_limit": "64MiB", "threads": 1, "temp_directory": ""})
    with pytest.raises(duckdb.OutOfMemoryException):
        bare.execute(sql)
    with StoreSQL(store, memory_limit="64MiB", threads=1) as db:
        assert db.sql(sql).fetchone() == (6_000_000,)


def test_cli_query_removes_its_temp_folder_and_keeps_cwd_clean(store, tmp_path, monkeypatch, capsys):
    import tempfile

    (tmp_path / "t").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "t"))
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".tmp").mkdir()
    code, _, err = run_emp(["query", store.path, "COPY (SELECT 1) TO '.tmp/w.csv'"], capsys)
    assert code == 1 and "COPY statements are not allowed" in err and len(err.strip().splitlines()) == 1
    code, out, err = run_emp(["query", store.path, "SELECT count(*) AS n FROM scenes", "-f", "csv"], capsys)
    assert code == 0 and out.splitlines() == ['"n"', str(len(store))], err
    assert list((tmp_path / "t").iterdir()) == [] and list((tmp_path / ".tmp").iterdir()) == []


# --- limits (issue 19 item 8) ------------------------------------------------------------------------------

def test_memory_and_threads_are_set_before_the_lock_and_sql_cannot_raise_them(store):
    from emp_data.sql_sandbox import physical_memory

    with StoreSQL(store, memory_limit="300MiB", threads=1) as db:
        assert db.sql("SELECT current_setting('memory_limit'), current_setting('threads')").fetchone() == (
            "300.0 MiB", 1)
        for sql in ("SET memory_limit = '100GB'", "SET threads = 64", "SET max_temp_directory_size = '1PB'"):
            with pytest.raises(InputError, match="not allowed"):
                db.sql(sql)
        assert db.sql("SELECT current_setting('memory_limit')").fetchone() == ("300.0 MiB",)
    with StoreSQL(store) as db:  # the default is a quarter of RAM, not duckdb's 80 %
        (limit,) = db.sql("SELECT current_setting('memory_limit')").fetchone()
    number, unit = limit.split()
    scale = {"MiB": 2**20, "GiB": 2**30, "TiB": 2**40}[unit]
    assert float(number) * scale == pytest.approx(physical_memory() * 0.25, abs=0.1 * scale)  # duckdb shows 0.1


def test_out_of_memory_is_one_line_that_names_the_cli_option_not_the_locked_setting(store, capsys):
    sql = "SELECT list(i) FROM range(100000000) t(i)"
    with StoreSQL(store, memory_limit="100MB", threads=1) as db:
        with pytest.raises(InputError) as err:
            db.arrow(sql)
    msg = str(err.value)
    assert "\n" not in msg and "--memory-limit" in msg and "SET " not in msg
    code, _, err_text = run_emp(["query", store.path, sql, "--memory-limit", "100MB", "-f", "json"], capsys)
    lines = err_text.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "--memory-limit" in lines[0] and "SET memory_limit" not in lines[0]
    code, _, err_text = run_emp(["query", store.path, "SELECT 1", "--memory-limit", "lots"], capsys)
    assert code == 1 and "--memory-limit 'lots'" in err_text


@pytest.mark.parametrize("fmt", ["table", "csv"])
def test_a_three_way_cross_join_over_states_stops_at_the_timeout(store, capsys, fmt):
    # ~3,000 states: 2.7e10 rows of work, minutes; the limit stops it after one second
    sql = "SELECT sum(a.x * b.y + c.x) AS s FROM states a, states b, states c"
    code, out, err = run_emp(["query", store.path, sql, "--timeout", "1", "-f", fmt], capsys)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1, err
    assert "ran past its time limit of 1 s" in lines[0] and "--timeout" in lines[0]
    streamed = "SELECT a.x, b.y, c.x FROM states a, states b, states c"  # stopped while streaming rows
    with StoreSQL(store, timeout=1) as db:
        schema, batches = db.batches(streamed)
        with pytest.raises(InputError, match="time limit of 1 s"):
            for _ in batches:
                pass


# --- names for codes (issue 18 part 5) ---------------------------------------------------------------------

def test_named_views_decode_codes_with_the_stores_code_tables(store):
    from emp_data.schema import LaneType, ObjectType, TrackCategory

    db = StoreSQL(store)
    agents = store.polars("agents")
    got = dict(db.sql("SELECT object_type, count(*) FROM agents_named GROUP BY 1").fetchall())
    want = {ObjectType(k).name.lower(): v for k, v in
            agents.group_by("object_type").len().iter_rows()}
    assert got == want
    assert db.tables["agents"].needed == {"object_type"}  # the decoding view still streams one column
    cats = db.sql("SELECT category FROM agents_named ORDER BY agent_index").fetchall()
    assert [c for (c,) in cats] == [TrackCategory(v).name.lower() for v in agents["category"]]
    lanes = db.sql("SELECT lane_type FROM lanes_named ORDER BY lane_index").fetchall()
    assert [t for (t,) in lanes] == [LaneType(v).name.lower() for v in store.polars("lanes")["lane_type"]]
    kinds = {k for (k,) in db.sql("SELECT DISTINCT kind FROM lane_links_named").fetchall()}
    assert kinds and kinds <= {"successor", "predecessor", "left_neighbour", "right_neighbour"}
    # the other columns are the plain view's
    assert db.sql("SELECT count(*) FROM agents_named a JOIN agents b USING (agent_index) "
                  "WHERE a.track_id <> b.track_id").fetchone() == (0,)
