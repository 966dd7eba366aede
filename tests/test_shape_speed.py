"""What makes `emp shape` fast and small, each checked against the plain computation it replaces: the
filter's segment grid and inner-disc shortcut (same answers, same floats), compressed writer parts (small,
and parts of the older raw layout still resume), zstd for integer and string arrays (zarr reads them),
and the reader's one-map call."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from emp_data.scene import MapData
from emp_data.store import open_store
from emp_data.transforms import filter as F
from emp_data.transforms.testing import fleet_log, straight_lanes
from emp_data.transforms.window import WindowConfig, window_scenes
from tests.test_window import files_bytes, write_logs


@pytest.fixture
def av2_store(av2_sample_dir, tmp_path):
    out = tmp_path / "av2"
    from typer.testing import CliRunner

    from cli.app import app

    res = CliRunner().invoke(app, ["import", "av2", str(av2_sample_dir.parent), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


def _long_segment_map(rng) -> MapData:
    """SUMO-like: a few long straight lanes (segments across hundreds of grid cells) among short ones."""
    long = straight_lanes(n_lanes=6, length=3000.0, points=2)  # 3 km single segments
    short = straight_lanes(n_lanes=40, length=60.0, points=5)
    n0 = len(long.lane_points["x"])
    shift = {"x": rng.uniform(-200, 200), "y": rng.uniform(-200, 200), "z": 0.0}
    pts = {k: np.concatenate([long.lane_points[k], short.lane_points[k] + shift[k]]) for k in long.lane_points}
    lanes = {}
    for k in long.lanes:
        add = n0 if k in ("centerline_start", "left_start", "right_start") else 0
        tail = short.lanes[k] + add if k != "lane_id" else np.array([f"s{v}" for v in short.lanes[k]], dtype=object)
        lanes[k] = np.concatenate([long.lanes[k], tail])
    lanes["link_count"] = np.zeros(len(lanes["lane_id"]), dtype=np.int32)
    lanes["link_start"] = np.zeros(len(lanes["lane_id"]), dtype=np.int64)
    return MapData(lanes=lanes, lane_points=pts, lane_links={k: v[:0] for k, v in long.lane_links.items()},
                   polygons=long.polygons, polygon_points=long.polygon_points)


def _check_distances(scene, px, py, lanes) -> None:
    full = F.distance_to_centerlines(scene, lanes, px, py)
    assert np.isfinite(full).any()
    for within in (0.0, 0.5, 5.0, 40.0):
        fast = F.distance_to_centerlines(scene, lanes, px, py, within)
        close = full <= within
        assert np.array_equal(fast[close], full[close]), within  # the same floats, not just close
        assert (fast[~close] > within).all()


def test_segment_grid_gives_the_exhaustive_distances_on_av2_and_long_segments(av2_store):
    rng = np.random.default_rng(0)
    [scene] = list(open_store(av2_store).iter_scenes())
    m = scene.map
    lanes = np.flatnonzero(rng.random(m.num_lanes) < 0.7)
    # points on, near and between the lanes: the lane points themselves, jittered, and uniform ones
    x, y = m.lane_points["x"], m.lane_points["y"]
    pick = rng.integers(0, len(x), 400)
    px = np.concatenate([x[pick], x[pick] + rng.normal(0, 3, 400), rng.uniform(x.min(), x.max(), 200)])
    py = np.concatenate([y[pick], y[pick] + rng.normal(0, 3, 400), rng.uniform(y.min(), y.max(), 200)])
    _check_distances(scene, px, py, lanes)

    scene.map = _long_segment_map(rng)
    px, py = rng.uniform(-1600, 1600, 2000), rng.uniform(-250, 250, 2000)
    _check_distances(scene, px, py, np.arange(scene.map.num_lanes))


def test_inner_disc_shortcut_changes_no_region_answer(av2_store, monkeypatch):
    rng = np.random.default_rng(1)
    [scene] = list(open_store(av2_store).iter_scenes())
    x, y = scene.map.lane_points["x"], scene.map.lane_points["y"]
    idx = F.map_index(scene.map)
    cases = [(float(x[i]), float(y[i]), float(rng.uniform(-np.pi, np.pi)), r, shape)
             for i in rng.integers(0, len(x), 30) for r in (10.0, 50.0, 150.0) for shape in F.LANE_SHAPES]
    fast = [F._segments_in_region(scene.map.lane_points, idx.lane_segments, idx.lane_box, *c) for c in cases]
    monkeypatch.setattr(F, "_box_in_disc", lambda box, *a: np.zeros(len(box), dtype=bool))
    plain = [F._segments_in_region(scene.map.lane_points, idx.lane_segments, idx.lane_box, *c) for c in cases]
    assert sum(int(p.sum()) for p in plain) > 0
    for a, b, c in zip(fast, plain, cases, strict=True):
        assert np.array_equal(a, b), c


@pytest.fixture
def busy_logs(tmp_path):
    write_logs(tmp_path / "logs", [fleet_log("fleet", 1.4, agents_alive=40, seed=5)])  # ~1,000 scenarios
    return tmp_path / "logs"


def _shape(logs, out, *, fail_after=None, resume=False):
    from emp_data.errors import InputError
    from emp_data.transforms.driver import run_transform
    from emp_data.transforms.normalize import normalize_scene

    def scenes(src):
        for k, s in enumerate(window_scenes(src, WindowConfig(radius=40.0))):
            if fail_after is not None and k == fail_after:
                raise InputError(f"scene {s.scene_id}: broken on purpose")
            yield normalize_scene(s)

    return run_transform(logs, out, command="t", config={}, transform=scenes, resume=resume)


def test_parts_are_compressed_and_parts_of_the_raw_layout_still_resume(busy_logs, tmp_path):
    from emp_data.errors import InputError
    from emp_data.storage.codec import expected_dtypes
    from emp_data.storage.writer import read_part_array

    ref = _shape(busy_logs, tmp_path / "ref")
    with pytest.raises(InputError):
        _shape(busy_logs, tmp_path / "out", fail_after=600)
    [part] = list((tmp_path / ".out.partial" / "parts").glob("part-*.npz"))
    with np.load(part) as z:
        assert any(k.endswith(".blosc") for k in z.files)
        raw = {p: np.array(read_part_array(z, p, d, part)) for p, d in expected_dtypes().items()}
    # one part of 512 scenes against the whole store of ~1,000: compressed, it is about half of it
    assert part.stat().st_size < 0.8 * ref.size_on_disk()
    # the layout of parts written before compression: every array raw under its own path
    raw_size_before = part.stat().st_size
    np.savez(part, **raw)
    assert part.stat().st_size > 2 * raw_size_before
    out = _shape(busy_logs, tmp_path / "out", resume=True)
    assert files_bytes(Path(out.path)) == files_bytes(Path(ref.path))


def test_integer_and_string_arrays_are_zstd_and_read_back_through_zarr(busy_logs, tmp_path):
    import json

    import zarr

    store = _shape(busy_logs, tmp_path / "s")
    meta = json.loads((Path(store.path) / "lanes" / "lane_id" / "data" / "zarr.json").read_text())
    inner = meta["codecs"][0]["configuration"]["codecs"]
    assert [c["configuration"]["cname"] for c in inner if c["name"] == "blosc"] == ["zstd"]
    meta = json.loads((Path(store.path) / "states" / "x" / "zarr.json").read_text())
    assert [c["configuration"]["cname"] for c in meta["codecs"][0]["configuration"]["codecs"]
            if c["name"] == "blosc"] == ["lz4"]
    g = zarr.open_group(str(store.path), mode="r")
    for table, col in (("lanes", "link_start"), ("agents", "state_start"), ("states", "x")):
        assert np.array_equal(g[f"{table}/{col}"][:], store.column(table, col))


def test_scene_map_is_the_map_of_a_whole_scene_read(busy_logs, tmp_path):
    store = _shape(busy_logs, tmp_path / "s")
    for i in (0, len(store) - 1, -1):
        whole = store[i].map
        alone = store.scene_map(i)
        for t in ("lanes", "lane_points", "lane_links", "polygons", "polygon_points"):
            a, b = getattr(whole, t), getattr(alone, t)
            assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), t
    with pytest.raises(IndexError, match="out of range"):
        store.scene_map(len(store))


def _same_bits(x: np.ndarray, y: np.ndarray) -> bool:
    """Equal values, bit for bit (NaNs included: the AV2 sample has agents of unknown length)."""
    if x.dtype == object:
        return x.dtype == y.dtype and x.tolist() == y.tolist()
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def _same_scene(a, b) -> None:
    assert a.focal_agent == b.focal_agent
    for table in ("agents", "states"):
        x, y = getattr(a, table), getattr(b, table)
        assert x.keys() == y.keys() and all(_same_bits(x[k], y[k]) for k in x), table
    for t in ("lanes", "lane_points", "lane_links", "polygons", "polygon_points"):
        x, y = getattr(a.map, t), getattr(b.map, t)
        assert x.keys() == y.keys() and all(_same_bits(x[k], y[k]) for k in x), t


@pytest.mark.parametrize("shape", F.LANE_SHAPES)
def test_filter_block_gives_each_scenes_filter_on_av2_and_long_segments(av2_store, shape, monkeypatch):
    """The block-wise region test (all windows of a block at once) keeps exactly the lanes, polygons and
    agents that the filter keeps scene by scene: on the real AV2 sample (its map, focal poses anywhere on
    its lanes) and on a SUMO-like map of 3 km single segments; in small batches of pairs too."""
    from dataclasses import replace

    rng = np.random.default_rng(2)
    [scene] = list(open_store(av2_store).iter_scenes())
    long = replace(scene, map=_long_segment_map(rng))
    for base, radius in ((scene, 150.0), (scene, 30.0), (long, 150.0)):
        x, y = base.map.lane_points["x"], base.map.lane_points["y"]
        ok, rows = F.state_rows_at(base, base.current_step)
        scenes = []
        for i in rng.integers(0, len(x), 24):  # the focal agent moved onto a lane point, any heading
            st = {k: v.copy() for k, v in base.states.items()}
            r = rows[base.focal_agent]
            st["x"][r], st["y"][r] = x[i] + rng.normal(0, 2), y[i] + rng.normal(0, 2)
            st["heading"][r] = rng.uniform(-np.pi, np.pi)
            scenes.append(replace(base, states=st))
        config = F.FilterConfig(radius=radius, lane_radius=radius, lane_shape=shape)
        one, many = F.FilterReport(), F.FilterReport()
        alone = [F.filter_scene(s, config, one) for s in scenes]
        kept = {s.map.num_lanes for s in alone}
        assert len(kept) > 1 and 0 < min(kept) < base.map.num_lanes  # the test cuts maps, and differently
        monkeypatch.setattr(F, "BLOCK_PAIRS", 64)  # many batches of pairs
        together = F.filter_block(scenes, config, many)
        monkeypatch.undo()
        assert one.as_dict() == many.as_dict()
        for a, b in zip(alone, together, strict=True):
            _same_scene(a, b)
