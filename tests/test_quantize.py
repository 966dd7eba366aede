"""`emp normalize --precision mm`: values on the grid within half a step of the exact store, validated,
read back by zarr's own API (zstd), inherited by later stages, and smaller on disk."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import zarr
from av2_fixtures import SAMPLE_DIR, make_copies
from conftest import make_scene
from test_window import run_emp

from emp_data.store import open_store
from emp_data.transforms.quantize import PRECISIONS, quantize_scene, round_to_grid
from emp_data.validate import validate_store

MM = PRECISIONS["mm"]


@pytest.fixture(scope="module")
def real_stores(tmp_path_factory):
    """8 copies of the real AV2 sample: imported, filtered, then normalized exact, mm and float32."""
    from emp_cli.app import app
    from emp_cli.console import run_guarded

    if not SAMPLE_DIR.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{SAMPLE_DIR} is missing in CI: ../shared must be beside the project")
        pytest.skip(f"real AV2 sample not available at {SAMPLE_DIR}")
    root = tmp_path_factory.mktemp("quantize")
    make_copies(root / "src", 8)
    for args in (
        ["import", "av2", root / "src", "--out", root / "imported"],
        ["filter", root / "imported", "--out", root / "filtered"],
        ["normalize", root / "filtered", "--out", root / "exact"],
        ["normalize", root / "filtered", "--out", root / "mm", "--precision", "mm"],
        ["normalize", root / "filtered", "--out", root / "f32", "--precision", "float32"],
    ):
        code = run_guarded(lambda args=args: app([str(a) for a in args], standalone_mode=False))
        assert code == 0, args
    return root


def test_mm_values_are_on_the_grid_and_within_half_a_step(real_stores):
    exact, mm = open_store(real_stores / "exact"), open_store(real_stores / "mm")
    assert len(mm) == len(exact) == 8
    assert mm.attrs["precision"] == "mm" and mm.attrs["compression"] == "zstd"
    assert mm.attrs["lineage"]["config"] == {"frame": "focal", "precision": "mm"}
    for table, steps in MM.items():
        for column, step in steps.items():
            a, b = exact.column(table, column).astype(np.float64), mm.column(table, column).astype(np.float64)
            assert a.shape == b.shape and len(a) > 0
            err = np.abs(a - b)
            # half a step, plus the float32 rounding of the exact value where the column is float32; headings
            # within a step of +-pi are kept inside [-pi, pi] by the last grid value: one step there
            bound = np.where(np.abs(a) > math.floor(math.pi / step) * step, step, step / 2) if column == "heading" \
                else step / 2
            assert (err <= bound + 4 * np.spacing(np.float32(np.abs(a).max()))).all(), (table, column)
            assert err.max() > 0, (table, column)  # the rounding did happen
            np.testing.assert_array_equal(np.round(b / step) * step, b)
    h = mm.column("states", "heading").astype(np.float64)
    assert np.abs(h).max() <= math.pi
    # everything not rounded is identical: validity, origins, agents
    for table, column in (("states", "valid"), ("scenes", "origin_x"), ("scenes", "origin_heading"),
                          ("agents", "track_id"), ("lanes", "lane_id")):
        np.testing.assert_array_equal(mm.column(table, column), exact.column(table, column))


def test_mm_store_validates_and_zarr_reads_it(real_stores):
    report = validate_store(str(real_stores / "mm"))
    assert report.ok, str(report)
    group = zarr.open_group(str(real_stores / "mm"), mode="r")
    codecs = group["states/x"].metadata.to_dict()["codecs"][0]["configuration"]["codecs"]
    assert any(c.get("configuration", {}).get("cname") == "zstd" for c in codecs)
    ours = open_store(real_stores / "mm").column("states", "x")
    np.testing.assert_array_equal(np.asarray(group["states/x"][:]), ours)


def nudged_copy(store, out, array: str, row: int, delta: float):
    """A copy of `store` whose `array` value at `row` is moved by `delta` (off the store's grid)."""
    import shutil

    shutil.copytree(store, out)
    group = zarr.open_group(str(out), mode="r+")
    values = np.asarray(group[array][:])
    values[row] += delta
    group[array][:] = values
    return out


def test_validate_catches_a_value_off_the_grid(real_stores, tmp_path):

    report = validate_store(str(nudged_copy(real_stores / "mm", tmp_path / "bad", "lane_points/y", 3, 1e-4)))
    assert not report.ok
    assert any("lane_points.y on the mm grid" in v.check and "row 3" in v.example for v in report.violations)


def test_mm_is_smaller_on_disk_and_derived_stores_keep_the_grid(real_stores, capsys):
    sizes = {}
    for name in ("exact", "mm"):
        sizes[name] = sum(f.stat().st_size for f in (real_stores / name / "states").rglob("*") if f.is_file())
    assert sizes["mm"] < 0.7 * sizes["exact"], sizes
    code, _, err = run_emp(["filter", real_stores / "mm", "--out", real_stores / "mm-again", "--radius", 50], capsys)
    assert code == 0, err
    again = open_store(real_stores / "mm-again")
    assert again.attrs["precision"] == "mm" and again.attrs["compression"] == "zstd"
    assert validate_store(str(real_stores / "mm-again")).ok


def test_heading_grid_stays_inside_pi_and_rounding_is_idempotent():
    step = MM["states"]["heading"]
    h = np.array([math.pi, -math.pi, np.nextafter(np.float32(math.pi), 0), 0.1], dtype=np.float32)
    r = round_to_grid(h, step, "heading")
    assert r.dtype == np.float32 and np.abs(r.astype(np.float64)).max() <= math.pi
    np.testing.assert_array_equal(round_to_grid(r, step, "heading"), r)
    scene = make_scene(4)
    q = quantize_scene(scene, "mm")
    assert quantize_scene(q, "mm").states["x"].tobytes() == q.states["x"].tobytes()
    assert quantize_scene(scene, "exact") is scene


def test_unknown_precision_is_one_clear_error(real_stores, capsys):
    code, out, err = run_emp(["normalize", real_stores / "filtered", "--out", real_stores / "x", "--precision", "cm"],
                             capsys)
    assert code != 0
    assert "--precision" in out + err and "exact, mm" in out + err
    assert not (real_stores / "x").exists()


def test_model_features_from_the_mm_store_are_within_a_millimetre(real_stores):
    from emp_model.dataset import read_feature_columns
    from emp_model.features import batch_features

    exact, mm = open_store(real_stores / "exact"), open_store(real_stores / "mm")
    fe = batch_features(read_feature_columns(exact, [0, 5]))
    fm = batch_features(read_feature_columns(mm, [0, 5]))
    for a, b in zip(fe, fm, strict=True):
        for key in ("x_centers", "y", "lane_positions", "lane_centers"):
            assert a[key].shape == b[key].shape
            assert 0 < np.abs(a[key] - b[key]).max() <= 1e-3, key
        np.testing.assert_array_equal(a["x_padding_mask"], b["x_padding_mask"])


def test_an_exact_normalized_store_can_be_made_compact(real_stores, capsys):
    code, _, err = run_emp(["normalize", real_stores / "exact", "--out", real_stores / "exact-to-mm",
                            "--precision", "mm"], capsys)
    assert code == 0, err
    got, want = open_store(real_stores / "exact-to-mm"), open_store(real_stores / "mm")
    assert got.attrs["precision"] == "mm"
    for table, steps in MM.items():
        for column in steps:
            np.testing.assert_array_equal(got.column(table, column), want.column(table, column))
    # asking again (or asking for exact) is a no-op that writes nothing
    code, out, _ = run_emp(["normalize", real_stores / "exact-to-mm", "--out", real_stores / "again",
                            "--precision", "mm"], capsys)
    assert code == 0 and "nothing to do" in out and not (real_stores / "again").exists()


def test_datasets_info_shows_the_precision(real_stores, capsys):
    import json

    for name, want in (("mm", "mm"), ("exact", "exact")):
        code, out, err = run_emp(["datasets", "info", real_stores / name, "--json"], capsys)
        assert code == 0, err
        assert json.loads(out)["precision"] == want


def test_float32_positions_are_the_nearest_float32_and_the_rest_is_exact(real_stores):
    exact, f32 = open_store(real_stores / "exact"), open_store(real_stores / "f32")
    assert f32.attrs["precision"] == "float32" and f32.attrs["compression"] == "lz4"
    assert f32.attrs["lineage"]["config"] == {"frame": "focal", "precision": "float32"}
    for table, columns in PRECISIONS["float32"].items():
        for column in columns:
            a, b = exact.column(table, column), f32.column(table, column)
            assert b.dtype == np.float64 and len(b) > 0  # the schema's dtype: readers change nothing
            np.testing.assert_array_equal(b, a.astype(np.float32).astype(np.float64))
            assert 0 < np.abs(a - b).max() <= np.abs(a).max() * 2.0**-24, (table, column)
    for table, column in (("states", "vx"), ("states", "heading"), ("states", "valid"), ("lane_points", "z"),
                          ("scenes", "origin_x"), ("scenes", "origin_heading"), ("agents", "track_id")):
        np.testing.assert_array_equal(f32.column(table, column), exact.column(table, column))
    # the round trip to the global frame goes through the exact origins: float32's error, no more
    from emp_data.transforms import to_global

    g_exact, g_f32 = to_global(exact.scenes([3])[0]), to_global(f32.scenes([3])[0])
    d = np.abs(g_exact.states["x"] - g_f32.states["x"]) + np.abs(g_exact.states["y"] - g_f32.states["y"])
    assert d.max() <= 1e-4


def test_float32_store_validates_catches_a_float64_value_and_is_smaller(real_stores, tmp_path):

    assert validate_store(str(real_stores / "f32")).ok
    per_scenario, xy = {}, {}
    for name in ("exact", "f32"):
        store = open_store(real_stores / name)
        per_scenario[name] = store.size_on_disk() / len(store)
        xy[name] = sum(f.stat().st_size for t in ("states", "lane_points") for c in ("x", "y")
                       for f in (real_stores / name / t / c).rglob("*") if f.is_file())
    # the positions' low four bytes are zero planes after the shuffle: lz4 drops them
    assert xy["f32"] < 0.65 * xy["exact"], xy
    assert per_scenario["f32"] < 0.9 * per_scenario["exact"], per_scenario
    report = validate_store(str(nudged_copy(real_stores / "f32", tmp_path / "bad", "states/y", 5, 1e-9)))
    assert any("states.y on the float32 grid" in v.check and "row 5" in v.example and "float32 value" in v.example
               for v in report.violations), str(report)


def test_model_features_from_the_float32_store_are_those_of_float32_positions(real_stores):
    from emp_model.dataset import read_feature_columns
    from emp_model.features import batch_features

    fe = batch_features(read_feature_columns(open_store(real_stores / "exact"), [0, 5]))
    ff = batch_features(read_feature_columns(open_store(real_stores / "f32"), [0, 5]))
    for a, b in zip(fe, ff, strict=True):
        for key in ("x_centers", "y", "lane_positions", "lane_centers"):
            assert a[key].shape == b[key].shape and a[key].dtype == b[key].dtype
            assert np.abs(a[key] - b[key]).max() <= 1e-4, key
        np.testing.assert_array_equal(a["x_padding_mask"], b["x_padding_mask"])
