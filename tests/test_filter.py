"""emp filter on hand-built scenes: exactly the agents, lanes and polygons each rule says are kept."""

from __future__ import annotations

import numpy as np
import pytest

from emp_data.errors import InputError
from emp_data.scene import MapData, Scene
from emp_data.schema import LaneType, LinkKind, ObjectType, PolygonKind
from emp_data.transforms.filter import FilterConfig, FilterReport, filter_scene

VEH, PED = int(ObjectType.VEHICLE), int(ObjectType.PEDESTRIAN)
CENTER = np.array([1000.0, -500.0])
HEADING = np.pi / 4  # the focal frame is rotated: the lane box must follow it
N_STEPS, CURRENT = 10, 4


def g(x: float, y: float) -> np.ndarray:
    """Focal-frame offset -> global position."""
    c, s = np.cos(HEADING), np.sin(HEADING)
    return CENTER + np.array([c * x - s * y, s * x + c * y])


def _lane(p0, p1, n=2) -> np.ndarray:
    return np.stack([np.linspace(g(*p0)[i], g(*p1)[i], n) for i in range(2)], axis=1)


# name -> (object type, focal-frame position, valid steps)
AGENTS = {
    "focal": (VEH, (0.0, 20.0), range(N_STEPS)),  # 20 m off every lane: kept anyway
    "near": (VEH, (25.0, 0.5), range(N_STEPS)),
    "far": (VEH, (150.5, 0.0), range(N_STEPS)),  # radius (L2) 150.5 > 150
    "edge": (VEH, (-106.0, 106.0), range(N_STEPS)),  # L2 149.9: inside the radius, near lane L3
    "walker": (PED, (5.0, 0.0), range(N_STEPS)),  # --types vehicle
    "gone": (VEH, (3.0, 0.0), range(0, 3)),  # not observed at the current step
    "newcomer": (VEH, (8.0, 0.0), range(3, N_STEPS)),  # 2 valid history steps (3, 4)
    "offlane": (VEH, (30.0, 6.0), range(N_STEPS)),  # 6 m from L0's centre line
    "between": (VEH, (60.0, -4.0), range(N_STEPS)),  # 4 m from L0's segment, 40 m from its points
}

LANES = {
    # L0: along the focal heading; points only at x' = 20 and 100 (a segment, not points)
    "L0": _lane((20.0, 0.0), (100.0, 0.0)),
    "L1": _lane((160.0, 0.0), (300.0, 0.0), n=5),  # all points beyond the box: removed
    "L2": _lane((140.0, 140.0), (145.0, 140.0)),  # in the box, outside the 150 m circle
    "L3": _lane((-106.0, 108.0), (-100.0, 108.0)),
    "L4": _lane((160.0, 0.0), (400.0, 10.0)),  # centre line out, right boundary dips inside
}


def _scene() -> Scene:
    names = list(AGENTS)
    n = len(names)
    pos = np.zeros((n, N_STEPS, 2))
    valid = np.zeros((n, N_STEPS), dtype=bool)
    for i, name in enumerate(names):
        _, p, steps = AGENTS[name]
        pos[i] = g(*p)
        valid[i, list(steps)] = True
    heading = np.full((n, N_STEPS), HEADING)
    lane_ids = list(LANES)
    centers = [LANES[k] for k in lane_ids]
    lefts = [c + 1.0 for c in centers]
    rights = [c - 1.0 for c in centers]
    rights[4] = np.stack([g(140.0, 0.0), g(160.0, 0.0)])  # L4's right boundary: one point inside
    links = {
        LinkKind.SUCCESSOR: [["L1"], ["L4"], [], ["L0"], []],
        LinkKind.LEFT_NEIGHBOUR: [["L3"], [], ["L1"], [], ["nowhere"]],
    }
    polygons = [
        ("inside", int(PolygonKind.DRIVABLE_AREA), np.stack([g(0, 0), g(10, 0), g(0, 10)])),
        ("outside", int(PolygonKind.PEDESTRIAN_CROSSING), np.stack([g(500, 0), g(510, 0), g(500, 10)])),
    ]
    m = MapData.from_lanes(
        lane_ids, centers, [int(LaneType.VEHICLE)] * 5, [False] * 5, lefts, rights, links, polygons
    )
    return Scene.from_dense(
        "hand", names, np.array([AGENTS[k][0] for k in names]), np.r_[3, np.ones(n - 1, dtype=int)],
        pos, heading, np.zeros((n, N_STEPS, 2)), valid,
        1_000 + np.arange(N_STEPS) * 100_000_000, 10.0,
        map=m, current_step=CURRENT, focal_agent=0, log_id="hand",
    )


def _kept(scene: Scene) -> list[str]:
    return [str(t) for t in scene.agents["track_id"]]


def test_every_rule_removes_exactly_its_agents_and_counts_them():
    scene = _scene()
    report = FilterReport()
    cfg = FilterConfig(types=(VEH,), min_history_steps=3)
    out = filter_scene(scene, cfg, report)
    assert _kept(out) == ["focal", "near", "edge", "between"]
    assert report.agents_removed == {
        "types": 1, "not_observed_at_current": 1, "radius": 1, "min_history": 1, "off_lane": 1,
    }
    assert report.agents_in == 9 and report.agents_out == 4
    assert out.focal_agent == 0 and out.agents["category"][0] == 3
    # lanes: any point in the focal-frame box; L4 is kept through its boundary point
    assert list(out.map.lanes["lane_id"]) == ["L0", "L2", "L3", "L4"]
    assert report.lanes_removed == 1 and report.polygons_removed == 1
    assert list(out.map.polygons["polygon_id"]) == ["inside"]
    # kept agents keep all their states, bit for bit
    src = scene.dense()
    d = out.dense()
    for j, name in enumerate(_kept(out)):
        i = list(AGENTS).index(name)
        assert np.array_equal(d["x"][j], src["x"][i]) and np.array_equal(d["valid"][j], src["valid"][i])


def test_lane_links_re_resolved_to_the_subset_and_dangling_keep_target_id():
    out = filter_scene(_scene(), FilterConfig())
    m = out.map
    ids = list(m.lanes["lane_id"])
    targets = {}
    for lane in range(m.num_lanes):
        s, c = int(m.lanes["link_start"][lane]), int(m.lanes["link_count"][lane])
        targets[ids[lane]] = [
            (str(t), int(k)) for t, k in zip(m.lane_links["target_id"][s:s + c], m.lane_links["target"][s:s + c],
                                             strict=True)
        ]
    assert targets["L0"] == [("L1", -1), ("L3", ids.index("L3"))]  # L1 removed: dangling, id kept
    assert targets["L3"] == [("L0", 0)]
    assert targets["L2"] == [("L1", -1)]
    assert targets["L4"] == [("nowhere", -1)]  # dangling in the source stays dangling
    # the subset's polylines are the source's points
    assert np.array_equal(m.polyline(ids.index("L4"), "right"), np.stack([g(140.0, 0.0), g(160.0, 0.0)]))


def test_circle_lane_shape_and_focal_frame_box():
    out = filter_scene(_scene(), FilterConfig(lane_shape="circle", max_lane_distance=None))
    assert list(out.map.lanes["lane_id"]) == ["L0", "L3", "L4"]  # L2 is 198 m away
    # Off-lane rule off: only the radius and current-step rules act
    assert _kept(out) == ["focal", "near", "edge", "walker", "newcomer", "offlane", "between"]
    # A box aligned with the global axes would keep a lane at global offset (145, 145); the focal
    # frame (heading 45 deg) puts it at x' = 205 m: outside the box, so it is removed.
    diag = MapData.from_lanes(
        ["diag", "side"], [np.stack([CENTER + 145.0, CENTER + 146.0]), np.stack([CENTER + [0, 149.0]] * 2)],
        [0, 0], [False, False],
    )
    scene = _scene()
    out = filter_scene(Scene(**{**scene.__dict__, "map": diag}), FilterConfig(max_lane_distance=None))
    assert list(out.map.lanes["lane_id"]) == ["side"]


def test_everything_kept_when_rules_are_off_and_map_object_is_shared():
    scene = _scene()
    cfg = FilterConfig(radius=None, lane_radius=None, max_lane_distance=None, require_current=False)
    out = filter_scene(scene, cfg)
    assert _kept(out) == list(AGENTS)
    assert out.map is scene.map


def test_scene_without_lanes_skips_off_lane_rule_and_says_so():
    scene = _scene()
    bare = Scene(**{**scene.__dict__, "map": MapData()})
    report = FilterReport()
    out = filter_scene(bare, FilterConfig(), report)
    assert report.off_lane_skipped_no_lanes == 1 and report.agents_removed["off_lane"] == 0
    assert "offlane" in _kept(out)


def test_unwindowed_scene_is_a_clear_error():
    scene = _scene()
    log = Scene(**{**scene.__dict__, "focal_agent": -1, "current_step": -1})
    with pytest.raises(InputError, match="scene hand: no focal agent.*emp window"):
        filter_scene(log, FilterConfig())


def test_filter_cli_writes_what_filter_scene_gives_and_prints_rule_counts(tmp_path, capsys):
    from conftest import make_scene, store_attrs
    from test_window import files_bytes, run_emp

    from emp_data.store import StoreWriter, open_store
    from emp_data.validate import validate_store

    scenes = [make_scene(i, n_agents=20, n_steps=30) for i in range(5)] + [_scene()]
    with StoreWriter(tmp_path / "src", store_attrs()) as w:
        w.append(scenes)
    args = ["filter", tmp_path / "src", "--radius", 60, "--types", "vehicle,bus,pedestrian", "--min-history-steps", 5]
    code, out, err = run_emp([*args, "--out", tmp_path / "f1"], capsys)
    assert code == 0, err
    cfg = FilterConfig(radius=60.0, types=(0, 4, 1), min_history_steps=5)
    report = FilterReport()
    src = open_store(tmp_path / "src")
    expected = [filter_scene(s, cfg, report) for s in src.iter_scenes()]
    got = open_store(tmp_path / "f1")
    assert validate_store(str(got.path)).ok
    assert len(got) == len(expected)
    for e, g_ in zip(expected, got.iter_scenes(), strict=True):
        assert list(g_.agents["track_id"]) == list(e.agents["track_id"])
        assert list(g_.map.lanes["lane_id"]) == list(e.map.lanes["lane_id"])
        assert np.array_equal(g_.map.lane_links["target"], e.map.lane_links["target"])
        assert g_.focal_agent == e.focal_agent
    # the printed table carries each rule's count
    for label, key in (("--types", "types"), ("not observed at the current step", "not_observed_at_current"),
                       ("--radius", "radius"), ("--min-history-steps", "min_history"),
                       ("--max-lane-distance", "off_lane")):
        line = next(ln for ln in out.splitlines() if f"removed by {label} " in ln)
        assert f"{report.agents_removed[key]:,}" in line
    assert sum(report.agents_removed.values()) > 0 and report.lanes_removed > 0
    assert got.attrs["lineage"]["config"]["radius"] == 60.0 and got.attrs["shaping"]["filter"]["types"]
    assert run_emp([*args, "--out", tmp_path / "f2"], capsys)[0] == 0
    assert files_bytes(tmp_path / "f1") == files_bytes(tmp_path / "f2")
    code, _, err = run_emp(["filter", tmp_path / "src", "--out", tmp_path / "f3", "--radius", "far"], capsys)
    assert code == 1 and "--radius: expected metres or 'off'" in err


def test_a_long_straight_lane_through_the_region_is_kept_by_its_segments():
    """Maps with long straight segments (SUMO, OpenStreetMap, many fleet maps) have lanes whose only
    points lie far outside the region while the lane runs right under the focal agent. The vertex test
    ("points", the published waypoint test) dropped them; the default segment test keeps them."""
    sparse = MapData.from_lanes(
        ["through", "beside", "beyond"],
        # (the focal agent is at y' = 20: "beside" passes 140 m from it, "beyond" 160 m)
        [_lane((-300.0, 0.0), (300.0, 0.0)), _lane((-300.0, 160.0), (300.0, 160.0)),
         _lane((-300.0, 180.0), (300.0, 180.0))],
        [0, 0, 0], [False] * 3,
    )
    scene = _scene()
    scene = Scene(**{**scene.__dict__, "map": sparse})
    for shape, kept in (("box", ["through", "beside"]), ("circle", ["through", "beside"])):
        out = filter_scene(scene, FilterConfig(lane_shape=shape, max_lane_distance=None))
        assert list(out.map.lanes["lane_id"]) == kept, shape
        assert filter_scene(scene, FilterConfig(lane_shape=shape, lane_test="points", max_lane_distance=None)
                            ).map.num_lanes == 0
    # the off-lane rule then measures to the kept lane: "near" (0.5 m from "through") stays
    out = filter_scene(scene, FilterConfig())
    assert "near" in _kept(out) and "offlane" not in _kept(out)


@pytest.mark.parametrize("shape", ["box", "circle"])
def test_segment_region_test_agrees_with_dense_sampling(shape):
    """Random segments around a rotated focal frame: the exact segment test against 4,001 samples per
    segment (segments whose samples pass within 0.2 m of the region's edge are ambiguous and skipped)."""
    from emp_data.transforms.filter import _segments_in_region

    rng = np.random.default_rng(7)
    n, radius, heading = 4000, 60.0, 0.6
    p0 = CENTER + rng.uniform(-200, 200, (n, 2))
    p1 = p0 + rng.uniform(-250, 250, (n, 2)) * (rng.random((n, 1)) < 0.95)  # some zero-length segments
    points = {"x": np.r_[p0[:, 0], p1[:, 0]], "y": np.r_[p0[:, 1], p1[:, 1]]}
    segments = (np.arange(n), np.arange(n) + n, np.arange(n))
    box = np.c_[np.minimum(p0, p1), np.maximum(p0, p1)][:, [0, 1, 2, 3]]
    got = _segments_in_region(points, segments, box, *CENTER, heading, radius, shape)
    t = np.linspace(0.0, 1.0, 4001)
    c, s = np.cos(heading), np.sin(heading)
    xs = p0[:, :1] + t * (p1[:, :1] - p0[:, :1]) - CENTER[0]
    ys = p0[:, 1:] + t * (p1[:, 1:] - p0[:, 1:]) - CENTER[1]
    if shape == "box":
        level = np.maximum(np.abs(c * xs + s * ys), np.abs(-s * xs + c * ys))
    else:
        level = np.hypot(xs, ys)
    inside = (level <= radius).any(axis=1)
    clear = inside | (level.min(axis=1) > radius + 0.2)
    assert clear.mean() > 0.99 and 0.1 < inside.mean() < 0.9
    np.testing.assert_array_equal(got[clear], inside[clear])


def _with_sidewalk(scene: Scene) -> Scene:
    """The hand-built scene with L3 (the lane beside "edge") a sidewalk, as SUMO's networks have them."""
    m = scene.map
    lanes = dict(m.lanes)
    lanes["lane_type"] = lanes["lane_type"].copy()
    lanes["lane_type"][list(m.lanes["lane_id"]).index("L3")] = int(LaneType.PEDESTRIAN)
    return Scene(**{**scene.__dict__, "map": MapData(**{**m.__dict__, "lanes": lanes})})


def test_lane_types_keep_only_those_lanes_of_the_region_and_measure_off_lane_agents_to_them():
    """A sidewalk in the region goes with --lane-types vehicle, counted apart from the region's removals;
    the agent that was on lanes only through it ("edge", 2 m from it) is then off every kept lane; the
    links that pointed at it dangle; and the block path (every scene of a map at once) agrees."""
    from emp_data.transforms.filter import filter_block

    scene = _with_sidewalk(_scene())
    cfg = FilterConfig(lane_types=(int(LaneType.VEHICLE),))
    report = FilterReport()
    out = filter_scene(scene, cfg, report)
    assert list(out.map.lanes["lane_id"]) == ["L0", "L2", "L4"]
    assert report.lanes_removed == 1 and report.lanes_removed_by_type == 1 and report.lanes_out == 3
    without = FilterReport()
    assert "edge" in _kept(filter_scene(scene, FilterConfig(), without))  # without the rule: kept, through L3
    assert "edge" not in _kept(out)
    assert report.agents_removed["off_lane"] == without.agents_removed["off_lane"] + 1
    links = out.map.lane_links
    to_l3 = links["target_id"] == "L3"
    assert to_l3.any() and (links["target"][to_l3] == -1).all()
    block_report = FilterReport()
    block = filter_block([scene, scene], cfg, block_report)
    for b in block:
        assert _kept(b) == _kept(out) and list(b.map.lanes["lane_id"]) == list(out.map.lanes["lane_id"])
    assert block_report.lanes_removed_by_type == 2 and block_report.agents_removed == {
        k: 2 * v for k, v in report.agents_removed.items()}
    assert cfg.as_dict()["lane_types"] == ["vehicle"] and "lane_types" not in FilterConfig().as_dict()


def test_filter_cli_lane_types_drops_the_sidewalks_and_names_a_wrong_type(tmp_path, capsys):
    from conftest import store_attrs
    from test_window import run_emp

    from emp_data.store import StoreWriter, open_store

    with StoreWriter(tmp_path / "src", store_attrs()) as w:
        w.append([_with_sidewalk(_scene())])
    code, out, err = run_emp(["filter", tmp_path / "src", "--out", tmp_path / "f", "--lane-types", "vehicle,bike,bus"],
                             capsys)
    assert code == 0, err
    got = open_store(tmp_path / "f")
    assert list(got[0].map.lanes["lane_id"]) == ["L0", "L2", "L4"]
    assert got.attrs["shaping"]["filter"]["lane_types"] == ["vehicle", "bike", "bus"]
    line = next(ln for ln in out.splitlines() if "removed by --lane-types" in ln)
    assert line.split("│")[2].strip() == "1"
    code, _, err = run_emp(["filter", tmp_path / "src", "--out", tmp_path / "g", "--lane-types", "sidewalk"], capsys)
    assert code == 1 and "--lane-types:" in err and "vehicle" in err and not (tmp_path / "g").exists()
