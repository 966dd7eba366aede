"""Lane splitting (emp_data.transforms.lanes, `emp split-lanes`): lengths kept, a valid re-chained lane
graph, short maps untouched, and the filter's segment test keeping only the pieces near the focal agent."""

from __future__ import annotations

import numpy as np
import pytest

from emp_data.errors import ConfigError
from emp_data.scene import MapData, Scene
from emp_data.schema import LaneType, LinkKind, PolygonKind
from emp_data.transforms.filter import FilterConfig, filter_scene
from emp_data.transforms.lanes import (
    LaneSplitReport,
    lane_lengths,
    parse_max_lane_length,
    split_map,
    split_scenes,
)

SUCC, PRED, LEFT, RIGHT = LinkKind.SUCCESSOR, LinkKind.PREDECESSOR, LinkKind.LEFT_NEIGHBOUR, LinkKind.RIGHT_NEIGHBOUR


def _road_map() -> MapData:
    """Two parallel 200 m lanes of one road (a, b; b to a's left), then a 95 m curved lane c after a and a
    5 m junction lane j after b, a feeder f into a, one dangling successor, boundaries on a, a polygon."""
    xs = np.linspace(0.0, 200.0, 3)  # long straight segments, as SUMO writes them
    a = np.stack([xs, np.zeros(3), np.linspace(0.0, 4.0, 3)], axis=1)
    b = np.stack([xs[::-1] * 0 + xs, np.full(3, 3.5), np.zeros(3)], axis=1)
    angle = np.linspace(0.0, np.pi / 2, 40)
    c = np.stack([200.0 + 60.5 * np.sin(angle), 60.5 * (1 - np.cos(angle)), np.zeros(40)], axis=1)
    j = np.array([[200.0, 3.5, 0.0], [205.0, 3.5, 0.0]])
    f = np.array([[-30.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    ids = ["a", "b", "c", "j", "f"]
    lefts = [a + [0, 1.75, 0], b + [0, 1.75, 0], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))]
    rights = [a - [0, 1.75, 0], b - [0, 1.75, 0], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))]
    links = {
        SUCC: [["c"], ["j", "gone"], [], [], ["a"]],
        PRED: [["f"], [], ["a"], ["b"], []],
        LEFT: [["b"], [], [], [], []],
        RIGHT: [[], ["a"], [], [], []],
    }
    return MapData.from_lanes(
        ids, [a, b, c, j, f], [int(LaneType.VEHICLE)] * 4 + [int(LaneType.BUS)], [False, False, False, True, False],
        lefts, rights, links, polygons=[("area", int(PolygonKind.DRIVABLE_AREA), np.array([[0, 0], [1, 0], [0, 1]]))],
    )


def _links(m: MapData, i: int, kind: LinkKind) -> list[str]:
    return m.links_of(i, kind)


def _assert_valid_graph(m: MapData, allowed_dangling: set[str]) -> None:
    ids = [str(v) for v in m.lanes["lane_id"]]
    assert len(set(ids)) == len(ids)
    index = {lid: i for i, lid in enumerate(ids)}
    known = set(ids)
    for i in range(m.num_lanes):
        for kind in LinkKind:
            for t in _links(m, i, kind):
                assert t in known or t in allowed_dangling, (ids[i], kind, t)
    # the resolved targets point at the named lanes
    named = m.lane_links["target_id"]
    target = m.lane_links["target"]
    for t_id, t in zip(named, target, strict=True):
        assert (t == index[t_id]) if t_id in index else (t == -1)
    # successors and predecessors are each other's inverse where both ends are in the map
    for i in range(m.num_lanes):
        for t in _links(m, i, SUCC):
            if t in index and _links(m, index[t], PRED):
                assert ids[i] in _links(m, index[t], PRED), (ids[i], t)
        for t in _links(m, i, PRED):
            if t in index and _links(m, index[t], SUCC):
                assert ids[i] in _links(m, index[t], SUCC), (ids[i], t)


def test_total_length_and_attributes_are_kept_and_pieces_are_short():
    m = _road_map()
    report = LaneSplitReport()
    s = split_map(m, 30.0, report)
    before, after = lane_lengths(m), lane_lengths(s)
    assert after.sum() == pytest.approx(before.sum(), rel=1e-12)
    assert after.max() <= 30.0 * (1 + 1e-3)
    ids = [str(v) for v in s.lanes["lane_id"]]
    # 200 m -> 7 equal pieces of 28.6 m; the 95 m curve -> 4; 5 m and 30 m lanes stay whole
    assert ids[:7] == [f"a#{k}" for k in range(7)] and ids[14:18] == [f"c#{k}" for k in range(4)]
    assert ids[18:] == ["j", "f"]
    assert report.lanes_in == 5 and report.pieces_out == 20 and report.lanes_split == 3
    np.testing.assert_allclose(after[:7], 200.0 / 7)
    for lane in ("a", "b", "c", "j", "f"):
        src = ids.index(lane) if lane in ids else None
        rows = [i for i, x in enumerate(ids) if x == lane or x.startswith(lane + "#")]
        orig = [str(v) for v in m.lanes["lane_id"]].index(lane)
        assert set(s.lanes["lane_type"][rows]) == {m.lanes["lane_type"][orig]}
        assert set(s.lanes["is_intersection"][rows]) == {m.lanes["is_intersection"][orig]}
        assert src is None or len(rows) == 1
    # pieces join end to end on the source's centre line; z interpolated
    a = [s.polyline(i) for i in range(7)]
    for p, q in zip(a[:-1], a[1:], strict=True):
        np.testing.assert_array_equal(p[-1], q[0])
    np.testing.assert_allclose(a[0][[0, -1]], [[0.0, 0.0], [200.0 / 7, 0.0]])
    z = s.lane_points["z"][s.lanes["centerline_start"][1]]
    assert z == pytest.approx(4.0 / 7, rel=1e-6)
    # boundaries are cut too, at the same fractions
    left = s.polyline(3, "left")
    np.testing.assert_allclose(left[[0, -1], 0], [3 * 200 / 7, 4 * 200 / 7])
    assert s.lanes["left_count"][14] == 0  # c had none
    assert list(s.polygons["polygon_id"]) == ["area"]


def test_links_are_re_chained_through_the_pieces_into_a_valid_graph():
    s = split_map(_road_map(), 30.0)
    ids = [str(v) for v in s.lanes["lane_id"]]
    at = ids.index
    _assert_valid_graph(s, allowed_dangling={"gone"})
    # inside a lane: a chain
    for k in range(6):
        assert _links(s, at(f"a#{k}"), SUCC) == [f"a#{k + 1}"]
        assert _links(s, at(f"a#{k + 1}"), PRED) == [f"a#{k}"]
    # the first piece takes the predecessors (as their last piece), the last the successors (first piece)
    assert _links(s, at("a#0"), PRED) == ["f"] and _links(s, at("f"), SUCC) == ["a#0"]
    assert _links(s, at("a#6"), SUCC) == ["c#0"] and _links(s, at("c#0"), PRED) == ["a#6"]
    assert _links(s, at("b#6"), SUCC) == ["j", "gone"]  # a dangling link keeps its id
    assert _links(s, at("j"), PRED) == ["b#6"]
    # neighbours: the same 200 m road, so piece k of a lies beside piece k of b, and vice versa
    for k in range(7):
        assert _links(s, at(f"a#{k}"), LEFT) == [f"b#{k}"]
        assert _links(s, at(f"b#{k}"), RIGHT) == [f"a#{k}"]


def test_neighbours_map_onto_every_overlapping_piece():
    """A 90 m lane beside the middle of a 120 m one: the short lane's pieces (3 x 30 m, from x=15 to 105)
    each overlap two of the long lane's 4 x 30 m pieces."""
    long_ = np.array([[0.0, 0.0], [120.0, 0.0]])
    short = np.array([[15.0, 3.5], [105.0, 3.5]])
    m = MapData.from_lanes(["long", "short"], [long_, short], [0, 0], [False, False],
                           links={LEFT: [["short"], []], RIGHT: [[], ["long"]]})
    s = split_map(m, 30.0)
    ids = [str(v) for v in s.lanes["lane_id"]]
    assert [_links(s, ids.index(f"short#{k}"), RIGHT) for k in range(3)] == [
        ["long#0", "long#1"], ["long#1", "long#2"], ["long#2", "long#3"]]
    assert _links(s, ids.index("long#0"), LEFT) == ["short#0"]
    assert _links(s, ids.index("long#1"), LEFT) == ["short#0", "short#1"]
    _assert_valid_graph(s, set())


def test_a_single_short_lane_is_unchanged():
    m = MapData.from_lanes(["only"], [np.array([[0.0, 0.0], [12.0, 5.0]])], [0], [False])
    report = LaneSplitReport()
    assert split_map(m, 30.0, report) is m
    assert report.lanes_in == report.pieces_out == 1 and report.lanes_split == 0
    # splitting again at the same length is a no-op (what `emp import logs` does to emp simulate's pieces)
    once = split_map(_road_map(), 30.0)
    assert split_map(once, 30.0) is once


def test_options_and_id_clash_are_clear_errors():
    assert parse_max_lane_length("off") is None and parse_max_lane_length("25") == 25.0
    with pytest.raises(ConfigError, match="--max-lane-length: expected metres or 'off'"):
        parse_max_lane_length("long")
    with pytest.raises(ConfigError, match="positive"):
        parse_max_lane_length("-3")
    clash = MapData.from_lanes(["x", "x#1"], [np.array([[0.0, 0], [100.0, 0]]), np.array([[0.0, 5], [1.0, 5]])],
                               [0, 0], [False, False])
    with pytest.raises(Exception, match="piece id 'x#1' is already a lane id"):
        split_map(clash, 30.0)


def _scene_on(m: MapData, focal_x: float, sid: str = "s") -> Scene:
    n_steps = 10
    pos = np.zeros((2, n_steps, 2))
    pos[0, :, 0] = focal_x + np.linspace(-5, 0, n_steps)
    pos[1, :, 0] = focal_x + 20.0
    return Scene.from_dense(
        sid, ["focal", "ahead"], np.array([0, 0]), np.array([3, 1]), pos, np.zeros((2, n_steps)),
        np.zeros((2, n_steps, 2)), np.ones((2, n_steps), dtype=bool), np.arange(n_steps) * 100_000_000, 10.0,
        map=m, current_step=n_steps - 1, focal_agent=0,
    )


def test_filter_keeps_the_lane_under_the_focal_agent_with_the_segment_test_on_split_maps():
    """The demo's case: a 600 m straight lane under the focal agent, its two vertices 300 m away. Unsplit,
    the vertex test dropped it and the segment test kept one token centred 300 m away. Split, both tests
    keep the pieces around the agent, and the segment test keeps no piece outside the region."""
    long_lane = MapData.from_lanes(["road"], [np.array([[-300.0, 0.0], [300.0, 0.0]])], [0], [False])
    split = split_map(long_lane, 30.0)
    cfg = FilterConfig(radius=60.0, lane_radius=60.0)
    unsplit_points = filter_scene(_scene_on(long_lane, 10.0), FilterConfig(radius=60.0, lane_radius=60.0,
                                                                            lane_test="points"))
    assert unsplit_points.map.num_lanes == 0  # the old failure
    out = filter_scene(_scene_on(split, 10.0), cfg)
    kept = [str(v) for v in out.map.lanes["lane_id"]]
    # x in [-50, 70] around the agent at x=10: the pieces [-60,-30] ... [60, 90]
    assert kept == [f"road#{k}" for k in range(8, 13)]
    centres = np.array([out.map.polyline(i).mean(axis=0)[0] for i in range(out.map.num_lanes)])
    assert np.abs(centres - 10.0).max() <= 60.0 + 15.0  # every token centre within the region + half a piece
    assert "ahead" in [str(t) for t in out.agents["track_id"]]  # the off-lane rule finds the lane under it
    points = filter_scene(_scene_on(split, 10.0), FilterConfig(radius=60.0, lane_radius=60.0, lane_test="points"))
    assert [str(v) for v in points.map.lanes["lane_id"]] == [f"road#{k}" for k in range(8, 13)]


def test_split_scenes_keeps_shared_maps_shared():
    m = _road_map()
    scenes = [_scene_on(m, 10.0), _scene_on(m, 50.0)]
    report = LaneSplitReport()
    out = list(split_scenes(scenes, 30.0, report))
    assert out[0].map is out[1].map and out[0].map.num_lanes == 20
    assert report.maps == 1 and report.lanes_split == 3
    assert out[0].agents is scenes[0].agents


def test_split_lanes_cli_writes_a_valid_store_with_lineage_and_counts(tmp_path, capsys):
    from conftest import store_attrs
    from test_window import run_emp

    from emp_data.store import StoreWriter, open_store
    from emp_data.validate import validate_store

    m = _road_map()
    with StoreWriter(tmp_path / "src", store_attrs()) as w:
        w.append([_scene_on(m, 10.0, "s0"), _scene_on(m, 50.0, "s1")])
    code, out, err = run_emp(["split-lanes", tmp_path / "src", "--out", tmp_path / "split", "--max-length", 30],
                             capsys)
    assert code == 0, err
    store = open_store(tmp_path / "split")
    assert validate_store(str(store.path)).ok
    assert len(store.column("lanes", "lane_id")) == 20  # the shared map written once
    assert store.attrs["lineage"]["config"] == {"max_lane_length": 30.0}
    got = store[0].map
    want = split_map(m, 30.0)
    assert list(got.lanes["lane_id"]) == list(want.lanes["lane_id"])
    np.testing.assert_array_equal(got.lane_links["target"], want.lane_links["target"])
    assert "pieces out" in out and "20" in out
    code, _, err = run_emp(["split-lanes", tmp_path / "src", "--out", tmp_path / "x", "--max-length", "off"], capsys)
    assert code == 1 and "--max-length" in err
