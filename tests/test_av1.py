"""emp import av1 on spec-conformant generated files: the vector-map reader (with the format's quirks),
the per-city spatial index, CSV parsing with exact timestamps, derived motion, bad input, workers."""

from __future__ import annotations

import numpy as np
import pytest
from av1_fixtures import (
    EGO_UUID,
    REFERENCE_THREE_LANES,
    LaneSpec,
    grid_city,
    map_file_name,
    random_sequence,
    step_times,
    straight_track,
    write_sequence_csv,
    write_vector_map,
)

from emp_adapters.argoverse.av1 import import_av1, load_city_maps
from emp_adapters.argoverse.av1_kinematics import derive_motion
from emp_adapters.argoverse.av1_map import read_vector_map
from emp_adapters.argoverse.av1_scenario import read_av1_csv
from emp_data.errors import InputError
from emp_data.schema import LinkKind, ObjectType, TrackCategory


def files_of(path):
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# --- vector map ----------------------------------------------------------------------------------
def test_reference_three_lane_example(tmp_path):
    path = tmp_path / "pruned_argoverse_MIA_10316_vector_map.xml"
    path.write_text(REFERENCE_THREE_LANES)
    m = read_vector_map(path)
    assert m.city == "MIA"
    assert m.lane_ids.tolist() == [1001, 1002, 1003]
    np.testing.assert_array_equal(m.centerline(0)[:, :2], [[100, 0], [100, 10], [100, 20]])
    np.testing.assert_array_equal(m.centerline(1)[:, :2], [[100, 20], [100, 30], [100, 40]])
    np.testing.assert_array_equal(m.centerline(2)[:, :2], [[103.8, 0], [103.8, 20]])
    assert m.links_of(0, LinkKind.SUCCESSOR) == [1002] and m.links_of(0, LinkKind.PREDECESSOR) == []
    assert m.links_of(0, LinkKind.RIGHT_NEIGHBOUR) == [1003] and m.links_of(0, LinkKind.LEFT_NEIGHBOUR) == []
    assert m.links_of(1, LinkKind.PREDECESSOR) == [1001, 1003] and m.links_of(1, LinkKind.SUCCESSOR) == []
    assert m.links_of(2, LinkKind.LEFT_NEIGHBOUR) == [1001]
    assert m.is_intersection.tolist() == [False, True, False]
    assert m.has_traffic_control.tolist() == [False, True, False]
    assert m.turn_direction.tolist() == [0, 1, 0]  # NONE, LEFT, NONE


QUIRKY = [
    LaneSpec(7, np.array([[0.0, 0.0], [5.0, 0.5], [10.0, 0.0]]), successors=[8], predecessors=None,
             l_neighbor_id=None, r_neighbor_id=9),
    LaneSpec(8, np.array([[10.0, 0.0], [20.0, 0.0]]), is_intersection=True, turn_direction="RIGHT",
             predecessors=[7, 424242], successors=None),  # 424242: a lane outside this map
    LaneSpec(9, np.array([[0.0, -3.8], [10.0, -3.8]]), has_traffic_control=True, l_neighbor_id=7),
]


@pytest.mark.parametrize("order", ["before", "interleaved", "after"])
def test_node_placement_quirks_read_the_same(tmp_path, order):
    ref = read_vector_map(write_vector_map(tmp_path / "ref.xml", QUIRKY, node_order="before"))
    m = read_vector_map(write_vector_map(tmp_path / f"{order}.xml", QUIRKY, node_order=order))
    for name in ("lane_ids", "point_count", "xyz", "is_intersection", "link_kind", "link_target_id", "link_target"):
        np.testing.assert_array_equal(getattr(m, name), getattr(ref, name))
    assert m.links_of(0, LinkKind.PREDECESSOR) == []  # missing predecessor list: no links, not an error
    assert m.links_of(1, LinkKind.SUCCESSOR) == []
    assert m.links_of(1, LinkKind.PREDECESSOR) == [7, 424242]
    assert m.link_target[m.link_target_id == 424242].tolist() == [-1]  # dangling, id kept
    assert m.turn_direction.tolist() == [0, 2, 0]


def test_heights_become_z(tmp_path):
    lanes = [LaneSpec(1, np.array([[0.0, 0.0, 1.5], [3.0, 4.0, 2.5]]))]
    m = read_vector_map(write_vector_map(tmp_path / "h.xml", lanes, with_height=True))
    np.testing.assert_array_equal(m.xyz, [[0, 0, 1.5], [3, 4, 2.5]])


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda t: t.replace('<nd ref="2" />', '<nd ref="99" />', 1), "way 7 references node 99"),
        (lambda t: t.replace('v="False"', 'v="false"', 1), "must be True or False, got 'false'"),
        (lambda t: t.replace('k="r_neighbor_id" v="9"', 'k="r_neighbor_id" v="nine"'), "r_neighbor_id must be"),
        (lambda t: t.replace("</ArgoverseVectorMap>", "<relation/></ArgoverseVectorMap>"), "unexpected <relation>"),
        (lambda t: t[: len(t) // 2], "not well-formed XML"),
    ],
)
def test_bad_map_files_name_the_problem(tmp_path, mutate, message):
    path = write_vector_map(tmp_path / "m.xml", QUIRKY)
    path.write_text(mutate(path.read_text()))
    with pytest.raises(InputError, match=message) as err:
        read_vector_map(path)
    assert str(path) in str(err.value)


def test_spatial_index_equals_brute_force(tmp_path):
    rng = np.random.default_rng(3)
    lanes = grid_city(8, spacing=30.0)
    for k in range(60):  # plus long, oblique lanes crossing many cells, and one-point lanes
        a = rng.uniform(-50, 260, 2)
        n = int(rng.integers(1, 6))
        pts = a + np.cumsum(rng.uniform(-40, 40, (n, 2)), axis=0)
        lanes.append(LaneSpec(100000 + k, pts))
    m = read_vector_map(write_vector_map(tmp_path / "city.xml", lanes))
    segs = _segments(m)
    for _ in range(150):
        p = rng.uniform(-80, 300, 2)
        r = float(rng.choice([5.0, 20.0, 65.0, 150.0]))
        got = m.lanes_within(p, r)
        assert got.tolist() == np.flatnonzero(_lane_distances(p, *segs) <= r).tolist()


def _segments(m):
    """Every centerline segment (a, b) of the city with its lane, without any index."""
    a, b, lane = [], [], []
    for i in range(m.num_lanes):
        c = m.centerline(i)[:, :2]
        c = c if len(c) > 1 else np.vstack([c, c])
        a.append(c[:-1])
        b.append(c[1:])
        lane.append(np.full(len(c) - 1, i))
    return np.vstack(a), np.vstack(b), np.concatenate(lane), m.num_lanes


def _lane_distances(p, a, b, lane, n):
    ab = b - a
    den = (ab**2).sum(1)
    t = np.clip(np.where(den > 0, ((p - a) * ab).sum(1) / np.where(den > 0, den, 1), 0), 0, 1)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    out = np.full(n, np.inf)
    np.minimum.at(out, lane, d)
    return out


def _distance(p, poly):
    if len(poly) == 1:
        return float(np.hypot(*(poly[0] - p)))
    best = np.inf
    for a, b in zip(poly[:-1], poly[1:], strict=True):
        ab = b - a
        t = 0.0 if not ab.any() else np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0, 1)
        best = min(best, float(np.hypot(*(a + t * ab - p))))
    return best


def test_subset_keeps_links_and_marks_dangling(tmp_path):
    m = read_vector_map(write_vector_map(tmp_path / "m.xml", QUIRKY))
    md = m.subset(np.array([1, 0]))  # lanes 8 and 7, in that order
    assert list(md.lanes["lane_id"]) == ["8", "7"]
    assert md.lanes["is_intersection"].tolist() == [True, False]
    np.testing.assert_array_equal(md.polyline(0), [[10, 0], [20, 0]])
    assert md.links_of(0, LinkKind.PREDECESSOR) == ["7", "424242"]
    assert md.links_of(1, LinkKind.RIGHT_NEIGHBOUR) == ["9"]  # 9 is outside the subset
    by_id = dict(zip(md.lane_links["target_id"], md.lane_links["target"], strict=True))
    assert by_id["7"] == 1 and by_id["8"] == 0 and by_id["424242"] == -1 and by_id["9"] == -1


# --- CSV and motion ------------------------------------------------------------------------------
def make_tracks(n_steps=50):
    present = np.zeros(n_steps, bool)
    present[12:31] = True  # an OTHERS track that appears and vanishes mid-sequence
    return [
        straight_track(EGO_UUID, "AV", (10.0, 20.0), (5.0, 0.0), n_steps),
        straight_track("aaaa-agent", "AGENT", (30.0, 21.0), (8.0, 1.0), n_steps),
        straight_track("cccc-other", "OTHERS", (0.0, 0.0), (0.0, -2.0), n_steps, present),
        straight_track("bbbb-parked", "OTHERS", (50.0, 50.0), (0.0, 0.0), n_steps),
    ]


def test_csv_to_scene(tmp_path):
    tracks = make_tracks()
    text, ns = step_times(50, jitter=0.004, seed=1)
    path = write_sequence_csv(tmp_path / "3861.csv", tracks, "MIA", times=text)
    seq = read_av1_csv(path, split="val")
    s = seq.scene
    assert s.scene_id == "3861" and s.city == "MIA" and s.split == "val"
    assert s.num_steps == 50 and s.current_step == 19 and s.has_future and s.hz == 10.0
    np.testing.assert_array_equal(s.timestamps_ns, ns)  # exact, from the decimal text
    # tracks in order of first appearance: the OTHERS that appears at step 12 comes last
    assert list(s.agents["track_id"]) == ["AV", "aaaa-agent", "bbbb-parked", "cccc-other"]
    tracks = [tracks[0], tracks[1], tracks[3], tracks[2]]
    assert s.focal_agent == 1
    assert s.agents["category"].tolist() == [TrackCategory.UNSCORED, TrackCategory.FOCAL,
                                             TrackCategory.UNSCORED, TrackCategory.UNSCORED]
    assert s.agents["object_type"].tolist() == [ObjectType.VEHICLE, ObjectType.VEHICLE,
                                                ObjectType.UNKNOWN, ObjectType.UNKNOWN]
    d = s.dense()
    for i, tr in enumerate(tracks):
        present = ~np.isnan(tr.xy[:, 0])
        np.testing.assert_array_equal(d["valid"][i], present)
        np.testing.assert_array_equal(d["x"][i][present], tr.xy[present, 0])
        np.testing.assert_array_equal(d["y"][i][present], tr.xy[present, 1])
    assert s.agents["first_step"][3] == 12 and s.agents["step_count"][3] == 19
    # motion: constant velocity comes back (time jitter is in the true step times, positions are on 0.1 s)
    dt = np.diff(ns) * 1e-9
    assert np.all(np.abs(dt - 0.1) < 0.01)
    assert seq.underivable_steps == 50  # the parked car never moves: its heading cannot be derived
    np.testing.assert_allclose(d["heading"][1], np.arctan2(1.0, 8.0), atol=0.05)
    np.testing.assert_array_equal(d["heading"][2], 0.0)
    np.testing.assert_allclose(seq.anchor, tracks[1].xy[19])


def test_derived_motion_is_exact_for_constant_acceleration():
    t = np.cumsum(np.r_[0.0, np.random.default_rng(0).uniform(0.08, 0.12, 29)])  # non-uniform steps
    a, v0 = np.array([1.5, -0.5]), np.array([4.0, 2.0])
    pos = v0 * t[:, None] + 0.5 * a * t[:, None] ** 2
    valid = np.ones((1, 30), bool)
    valid[0, 10] = False  # a gap: its neighbours fall back to one-sided differences
    valid[0, 20:22] = False
    valid[0, 25] = True
    vel, heading, ok = derive_motion(pos[None], valid, t)
    truth = v0 + a * t[:, None]
    central = [k for k in range(1, 29) if valid[0, k - 1] and valid[0, k + 1] and valid[0, k]]
    np.testing.assert_allclose(vel[0, central], truth[central], atol=1e-9)
    one_sided = [k for k in range(30) if valid[0, k] and k not in central]
    np.testing.assert_allclose(vel[0, one_sided], truth[one_sided], atol=0.2)  # O(h) error
    np.testing.assert_allclose(heading[0, central], np.arctan2(truth[central, 1], truth[central, 0]), atol=1e-9)
    assert ok[0, valid[0]].all() and not ok[0, ~valid[0]].any()
    # an isolated step has no neighbour: underivable
    lone = np.zeros((1, 5), bool)
    lone[0, 2] = True
    _, _, ok = derive_motion(np.zeros((1, 5, 2)), lone, np.arange(5) * 0.1)
    assert not ok.any()


def test_test_obs_has_no_future(tmp_path):
    maps = tmp_path / "maps"
    write_vector_map(maps / map_file_name("PIT"), grid_city(6))
    write_sequence_csv(tmp_path / "test_obs" / "data" / "1.csv", [t for t in random_sequence(1, n_steps=20, blocks=6)])
    store, report = import_av1(tmp_path / "test_obs", maps, tmp_path / "t.zarr", log=lambda m: None)
    s = store[0]
    assert report.skipped == 0
    assert s.split == "test" and not s.has_future and s.num_steps == 20 and s.current_step == 19
    assert store.attrs["future_steps"] == 0 and store.attrs["history_steps"] == 20


# --- import end to end ---------------------------------------------------------------------------
@pytest.fixture
def av1_src(tmp_path):
    maps = tmp_path / "maps" / "map_files"
    write_vector_map(maps / map_file_name("PIT"), grid_city(14), node_order="interleaved")
    write_vector_map(maps / map_file_name("MIA"), grid_city(6, origin=(5000.0, 0.0)), node_order="after")
    src = tmp_path / "train" / "data"
    for k in range(12):
        write_sequence_csv(src / f"{k}.csv", random_sequence(k, blocks=14), "PIT")
    return tmp_path / "train", tmp_path / "maps"


def test_import_lanes_within_radius_and_workers_identical(av1_src, tmp_path):
    src, maps = av1_src
    s1, r1 = import_av1(src, maps, tmp_path / "w1.zarr", workers=1, log=lambda m: None)
    s2, _ = import_av1(src, maps, tmp_path / "w2.zarr", workers=2, log=lambda m: None)
    assert len(s1) == 12 and r1.skipped == 0
    assert files_of(tmp_path / "w1.zarr") == files_of(tmp_path / "w2.zarr")
    city = load_city_maps(maps, log=lambda m: None)["PIT"]
    for i in (0, 5, 11):
        scene = s1[i]
        d = scene.dense()
        f = scene.focal_agent
        anchor = np.array([d["x"][f, 19], d["y"][f, 19]])
        expected = [str(city.lane_ids[k]) for k in range(city.num_lanes)
                    if _distance(anchor, city.centerline(k)[:, :2]) <= 65.0]
        assert sorted(scene.map.lanes["lane_id"]) == sorted(expected)
        assert scene.map.lanes["left_count"].sum() == 0  # AV1 has centerlines only
    assert r1.counters["dangling lane links"] > 0  # links leaving the 65 m disc are kept as ids


def test_bad_av1_inputs_are_reported(av1_src, tmp_path):
    src, maps = av1_src
    data = src / "data"
    tracks = make_tracks()
    write_sequence_csv(data / "b1.csv", tracks, columns=("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "CITY_NAME"))
    write_sequence_csv(data / "b2.csv", [t for t in tracks if t.role != "AGENT"])
    text, _ = step_times(50)
    write_sequence_csv(data / "b3.csv", tracks, times=text[:5] + [text[3]] + text[6:])
    bad = [straight_track(t.track_id, t.role, t.xy[0], (1.0, 0.0)) for t in tracks]
    bad[1].xy[4, 1] = np.nan
    bad[1].xy[4, 0] = 1.0
    write_sequence_csv(data / "b4.csv", bad)
    write_sequence_csv(data / "b5.csv", tracks, city="ATL")
    store, report = import_av1(src, maps, tmp_path / "o.zarr", log=lambda m: None)
    assert len(store) == 12
    reasons = {p.scene_id: p.reason for p in report.problems}
    assert reasons["b1"].startswith("missing column 'Y'")
    assert "no focal agent" in reasons["b2"]
    assert "non-monotonic timestamps" in reasons["b3"]
    assert "NaN" in reasons["b4"] and "aaaa-agent" in reasons["b4"]
    assert "missing map file for city 'ATL'" in reasons["b5"]
    assert len((tmp_path / "o.zarr.status.csv").read_text().splitlines()) == 6
    with pytest.raises(InputError, match="b1.csv: scene b1: missing column 'Y'"):
        import_av1(src, maps, tmp_path / "s.zarr", strict=True, log=lambda m: None)


def test_cli_av1(av1_src, tmp_path):
    from typer.testing import CliRunner

    from emp_cli.app import app

    src, maps = av1_src
    runner = CliRunner()
    res = runner.invoke(app, ["import", "av1", str(src), "--map-dir", str(maps), "--out", str(tmp_path / "c.zarr"),
                              "--radius", "30", "--shard", "2/2"])
    assert res.exit_code == 0, res.output
    assert "6 scenes written, 0 skipped" in res.output
    assert "Example: emp import av1" in runner.invoke(app, ["import", "av1", "--help"]).output
    res = runner.invoke(app, ["import", "av1", str(src), "--map-dir", str(tmp_path), "--out", str(tmp_path / "x")])
    assert res.exit_code == 1 and "no AV1 vector maps" in res.output
