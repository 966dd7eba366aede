"""EMP features: hand-built scenes with known motion, and the real AV2 sample against av2 itself."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from emp_data.errors import InputError
from emp_data.scene import MapData, Scene
from emp_data.schema import ObjectType
from emp_model.baseline import constant_velocity
from emp_model.dataset import collate
from emp_model.features import batch_features, combined_type, resample_polylines, scene_features
from emp_model.metrics import scenario_metrics

H, F = 50, 60
T = H + F
DT = 0.1


def line(x0: float, x1: float, n: int, y: float = 0.0) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=1)


def known_scene() -> Scene:
    """Focal (store index 2) drives +x at 10 m/s through the origin at step 49; see the asserts."""
    n = 6
    t = (np.arange(T) - (H - 1)) * DT  # 0 at the current step
    pos = np.zeros((n, T, 2))
    vel = np.zeros((n, T, 2))
    heading = np.zeros((n, T))
    valid = np.ones((n, T), dtype=bool)
    # 0: pedestrian walking +y at 1.5 m/s from (5, -3), seen only until step 59
    pos[0, :, 0], pos[0, :, 1], vel[0, :, 1], heading[0] = 5.0, -3.0 + 1.5 * t, 1.5, np.pi / 2
    valid[0, 60:] = False
    # 1: a static object (unsupervised type), first seen at step 30
    pos[1] = (20.0, 4.0)
    valid[1, :30] = False
    # 2: the focal vehicle
    pos[2, :, 0], vel[2, :, 0] = 10.0 * t, 10.0
    # 3: a cyclist accelerating along -x with a gap at steps 20..22; heading pi (wraps to -pi)
    speed3 = 3.0 + 0.5 * np.arange(T) * DT
    pos[3, :, 0] = 40.0 - np.cumsum(speed3) * DT
    pos[3, :, 1] = 3.5
    vel[3, :, 0], heading[3] = -speed3, np.pi
    valid[3, 20:23] = False
    # 4: a vehicle gone before the current step: dropped
    pos[4] = (-30.0, 0.0)
    valid[4, 45:] = False
    # 5: a truck parked on the focal's lane, supervised
    pos[5] = (60.0, 0.0)
    types = [
        ObjectType.PEDESTRIAN,
        ObjectType.STATIC,
        ObjectType.VEHICLE,
        ObjectType.CYCLIST,
        ObjectType.VEHICLE,
        ObjectType.TRUCK,
    ]
    scene = Scene.from_dense(
        "known",
        ["ped", "static", "focal", "bike", "gone", "truck"],
        np.array(types),
        np.array([1, 0, 3, 2, 0, 1]),
        pos,
        heading,
        vel,
        valid,
        np.arange(T, dtype=np.int64) * 100_000_000,
        10.0,
        current_step=H - 1,
        focal_agent=2,
        origin=(1000.0, 2000.0, 0.25),
        city="testville",
    )
    # lanes: 0 two boundaries (3 and 5 points), 1 centerline only, 2 outside the box, 3 half outside
    c0 = line(-50, 50, 7)
    left0, right0 = line(-50, 50, 3, 1.75), line(-50, 50, 5, -1.75)
    empty = np.zeros((0, 2))
    scene.map = MapData.from_lanes(
        ["two-sided", "centre-only", "far", "edge"],
        [c0, line(0, 38, 3, 3.5), line(200, 300, 5), line(100, 200, 11, 10.0)],
        [0, 1, 0, 0],
        [False, False, True, False],
        left_boundaries=[left0, empty, empty, empty],
        right_boundaries=[right0, empty, empty, empty],
    )
    return scene


def test_agents_of_a_known_scene() -> None:
    f = scene_features(known_scene())
    # present at the current step, focal first, then store order; "gone" is dropped
    assert f["agent_ids"].tolist() == ["focal", "ped", "static", "bike", "truck"]
    assert f["track_id"] == "focal" and f["scenario_id"] == "known" and f["city"] == "testville"
    n = 5
    assert f["x"].shape == (n, H, 2) and f["x"].dtype == np.float32
    assert f["x_velocity_diff"].shape == (n, H) and f["x_padding_mask"].shape == (n, T)
    assert f["x_angles"].shape == f["x_velocity"].shape == (n, T) and f["y"].shape == (n, F, 2)
    assert f["x_attr"].dtype == np.int64
    assert f["x_attr"].tolist() == [[0, 3, 0], [1, 1, 1], [5, 0, 3], [3, 2, 2], [10, 1, 0]]
    # focal: 1 m per step along +x, future relative to itself = (k+1) m, constant speed
    np.testing.assert_allclose(f["x"][0, 1:], np.tile([1.0, 0.0], (H - 1, 1)), atol=1e-5)
    assert (f["x"][:, 0] == 0).all()
    np.testing.assert_allclose(f["y"][0, :, 0], np.arange(1, F + 1), atol=1e-4)
    np.testing.assert_allclose(f["x_velocity"][0], 10.0)
    assert (f["x_velocity_diff"][0] == 0).all()
    np.testing.assert_allclose(
        f["x_centers"], [[0, 0], [5, -3], [20, 4], [f["x_centers"][3, 0], 3.5], [60, 0]], atol=1e-5
    )
    np.testing.assert_allclose(f["origin"], [1000.0, 2000.0])
    np.testing.assert_allclose(f["theta"], 0.25)
    # pedestrian: future known until step 59 only
    ped_pad = f["x_padding_mask"][1]
    assert not ped_pad[:60].any() and ped_pad[60:].all()
    np.testing.assert_allclose(f["y"][1, :10, 1], 0.15 * np.arange(1, 11), atol=1e-5)
    assert (f["y"][1, 10:] == 0).all()
    np.testing.assert_allclose(f["x_angles"][1, :60], np.pi / 2, atol=1e-6)
    # static object: history from step 30, future masked (unsupervised type) and y zero
    st_pad = f["x_padding_mask"][2]
    assert st_pad[:30].all() and not st_pad[30:H].any() and st_pad[H:].all()
    assert (f["y"][2] == 0).all() and (f["x"][2] == 0).all()
    # cyclist: displacement and speed change zeroed at t and t+1 around the gap 20..22
    gap_zero = [20, 21, 22, 23]
    assert (f["x"][3, gap_zero] == 0).all() and (f["x_velocity_diff"][3, gap_zero] == 0).all()
    others = [t for t in range(1, H) if t not in gap_zero]
    speed3 = 3.0 + 0.5 * np.arange(T) * DT
    np.testing.assert_allclose(f["x"][3, others, 0], -speed3[others] * DT, atol=1e-5)
    np.testing.assert_allclose(f["x_velocity_diff"][3, others], 0.05, atol=1e-5)
    np.testing.assert_allclose(np.abs(f["x_angles"][3][~f["x_padding_mask"][3]]), np.pi, atol=1e-6)
    assert (f["x_angles"][3][~f["x_padding_mask"][3]] < np.pi).all()  # wrapped into [-pi, pi)
    assert (f["x_angles"][3, 20:23] == 0).all() and (f["x_velocity"][3, 20:23] == 0).all()
    # truck: supervised, parked: y all zero but not masked
    assert not f["x_padding_mask"][4].any()


def test_lanes_of_a_known_scene() -> None:
    from av2.geometry.interpolate import compute_midpoint_line, interp_arc

    scene = known_scene()
    f = scene_features(scene)
    # the "far" lane lies wholly outside the +-150 m box and is dropped
    assert f["lane_positions"].shape == (3, 20, 2) and f["lane_padding_mask"].shape == (3, 20)
    z = np.zeros((3, 1))
    mid, _ = compute_midpoint_line(
        np.hstack([line(-50, 50, 3, 1.75), z]), np.hstack([line(-50, 50, 5, -1.75), np.zeros((5, 1))]), 20
    )
    np.testing.assert_allclose(f["lane_positions"][0], mid[:, :2], atol=1e-5)
    np.testing.assert_allclose(f["lane_positions"][1], interp_arc(20, line(0, 38, 3, 3.5)), atol=1e-5)
    # centre = mean of points 9 and 10; angle from 9 to 10
    np.testing.assert_allclose(f["lane_centers"][:2], [[0.0, 0.0], [19.0, 3.5]], atol=1e-5)
    np.testing.assert_allclose(f["lane_angles"], 0.0, atol=1e-6)
    # the edge lane x = 100..200: points beyond x = 150 masked and zeroed, centre from unmasked points
    xs = np.linspace(100, 200, 20)
    assert f["lane_padding_mask"][2].tolist() == (xs > 150).tolist()
    assert (f["lane_positions"][2][xs > 150] == 0).all()
    np.testing.assert_allclose(f["lane_positions"][2][xs <= 150, 0], xs[xs <= 150], atol=1e-4)
    np.testing.assert_allclose(f["lane_centers"][2], [150.0, 10.0], atol=1e-4)  # before masking
    assert not f["lane_padding_mask"][:2].any()


def test_batch_features_equal_per_scene_features_and_collate_pads() -> None:
    a = known_scene()
    b = known_scene()
    b.scene_id = "lonely"
    keep = np.array([2])  # single agent, no map
    from emp_data.transforms.select import take_agents

    b = take_agents(b, keep, focal_agent=0)
    b.map = MapData()
    together = batch_features([a, b])
    for sample, scene in zip(together, [a, b], strict=True):
        alone = scene_features(scene)
        assert sample.keys() == alone.keys()
        for key, v in alone.items():
            np.testing.assert_array_equal(sample[key], v, err_msg=key)
    assert together[1]["x"].shape == (1, H, 2) and together[1]["lane_positions"].shape == (0, 20, 2)

    batch = collate(together)
    assert batch["x"].shape == (2, 5, H, 2) and batch["lane_positions"].shape == (2, 3, 20, 2)
    assert batch["num_actors"].tolist() == [5, 1] and batch["num_lanes"].tolist() == [3, 0]
    assert batch["x_key_padding_mask"].tolist() == [[False] * 5, [False, True, True, True, True]]
    assert batch["lane_key_padding_mask"].tolist() == [[False] * 3, [True] * 3]
    assert batch["x_padding_mask"][1, 1:].all() and (batch["x"][1, 1:] == 0).all()
    assert batch["x_attr"].dtype == torch.int64 and batch["y"].shape == (2, 5, F, 2)
    assert batch["origin"].shape == (2, 2) and batch["theta"].shape == (2,)
    assert batch["scenario_id"] == ["known", "lonely"] and batch["track_id"] == ["focal", "focal"]
    # a batch of map-less scenes still has one (fully padded) lane slot
    lone = collate([together[1]])
    assert lone["lane_positions"].shape == (1, 1, 20, 2) and lone["lane_key_padding_mask"].all()


def test_scenes_without_future_have_no_targets_and_masked_future() -> None:
    s = known_scene()
    s.has_future = False
    f = scene_features(s)
    assert "y" not in f and f["x_padding_mask"][:, H:].all()
    assert "y" not in collate([f])


def test_bad_scenes_are_refused_with_the_scene_named() -> None:
    s = known_scene()
    s.focal_agent = 4  # "gone": not observed at the current step
    with pytest.raises(InputError, match="known: the focal agent is not observed"):
        scene_features(s)
    s = known_scene()
    s.current_step = -1
    with pytest.raises(InputError, match="known: no current step"):
        scene_features(s)
    other = known_scene()
    other.scene_id, other.current_step = "short", 19
    with pytest.raises(InputError, match="short: window 20"):
        batch_features([known_scene(), other])


def test_combined_type_covers_every_code() -> None:
    codes = np.array([int(t) for t in ObjectType])
    assert dict(zip(codes.tolist(), combined_type(codes).tolist(), strict=True)) == {
        0: 0,
        1: 1,
        2: 2,
        3: 2,
        4: 0,
        5: 3,
        6: 3,
        7: 3,
        8: 3,
        9: 3,
        10: 0,
    }


def test_constant_velocity_baseline_is_exact_on_constant_motion() -> None:
    batch = collate(batch_features([known_scene()]))
    out = constant_velocity(batch, num_modes=6)
    assert out["y_hat"].shape == (1, 6, F, 2) and out["pi"].shape == (1, 6)
    assert out["y_hat_others"].shape == (1, 4, F, 2)
    m = scenario_metrics(out["y_hat"], out["pi"], batch["y"][:, 0])
    assert m["minFDE6"].item() < 1e-3 and m["minADE1"].item() < 1e-3
    assert m["brier-minFDE6"].item() == pytest.approx((5 / 6) ** 2, abs=1e-3)  # uniform p = 1/6
    # the pedestrian walks on at 1.5 m/s in +y; the accelerating cyclist is extrapolated at its last speed
    np.testing.assert_allclose(out["y_hat_others"][0, 0, :10, 1].numpy(), 0.15 * np.arange(1, 11), atol=1e-4)
    one = constant_velocity(batch, num_modes=1)
    assert one["y_hat"].shape == (1, 1, F, 2)


def test_resampling_handles_degenerate_polylines_without_nan() -> None:
    from av2.geometry.interpolate import interp_arc

    pts = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 0, 0], [5, 5, 0], [5, 5, 0], [7, 7, 7]], float)
    # [dup first point, 2 segments, dup last] ; a single point ; two identical points
    out = resample_polylines(pts, np.array([0, 5, 5]), np.array([5, 1, 2]), 20)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[0], interp_arc(20, pts[1:4]), atol=1e-12)  # as if deduplicated
    np.testing.assert_allclose(out[1], np.tile(pts[5], (20, 1)))
    np.testing.assert_allclose(out[2], np.tile(pts[5], (20, 1)))


# --- the real AV2 sample ------------------------------------------------------------------------


def test_lane_resampling_matches_av2_compute_midpoint_line_on_the_real_map(av2_sample_dir: Path) -> None:
    from av2.geometry.interpolate import compute_midpoint_line
    from av2.map.map_api import ArgoverseStaticMap

    am = ArgoverseStaticMap.from_json(next(av2_sample_dir.glob("log_map_archive_*.json")))
    segs = list(am.vector_lane_segments.values())
    lefts = [s.left_lane_boundary.xyz for s in segs]
    rights = [s.right_lane_boundary.xyz for s in segs]
    polylines = lefts + rights
    counts = np.array([len(p) for p in polylines])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    res = resample_polylines(np.concatenate(polylines), starts, counts, 20)
    ours = (res[: len(segs)] + res[len(segs) :]) / 2.0
    ref = np.stack([compute_midpoint_line(lb, rb, 20)[0] for lb, rb in zip(lefts, rights, strict=True)])
    assert len(segs) == 71
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-6)


def published_reference(scenario_dir: Path) -> dict:
    """The published extractor's features computed with av2's own API, one agent / lane at a time.

    Agents: observed at step 49, within 150 m (L2) of the focal agent, within 5 m of a lane sample
    (focal always kept). Lanes: av2's get_nearby_lane_segments(origin, 150) and compute_midpoint_line.
    Everything in float64; keyed by track id.
    """
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from av2.geometry.interpolate import compute_midpoint_line
    from av2.map.map_api import ArgoverseStaticMap

    scn = load_argoverse_scenario_parquet(next(scenario_dir.glob("scenario_*.parquet")))
    am = ArgoverseStaticMap.from_json(next(scenario_dir.glob("log_map_archive_*.json")))
    cur = 49
    focal = next(t for t in scn.tracks if t.track_id == scn.focal_track_id)
    now = next(s for s in focal.object_states if s.timestep == cur)
    origin, theta = np.array(now.position), now.heading
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])

    lanes = []
    for seg in am.get_nearby_lane_segments(origin, 150.0):
        mid, _ = compute_midpoint_line(seg.left_lane_boundary.xyz, seg.right_lane_boundary.xyz, 20)
        lanes.append((mid[:, :2] - origin) @ rot)
    lanes = np.stack(lanes)
    centers = lanes[:, 9:11].mean(axis=1)
    angles = np.arctan2(lanes[:, 10, 1] - lanes[:, 9, 1], lanes[:, 10, 0] - lanes[:, 9, 0])
    mask = (np.abs(lanes[..., 0]) > 150) | (np.abs(lanes[..., 1]) > 150)
    keep = ~mask.all(axis=1)
    lanes = np.where(mask[..., None], 0.0, lanes)[keep]
    samples = lanes.reshape(-1, 2)

    agents = {}
    for track in scn.tracks:
        states = {s.timestep: s for s in track.object_states}
        if cur not in states:
            continue
        pos = np.zeros((110, 2))
        head = np.zeros(110)
        speed = np.zeros(110)
        pad = np.ones(110, dtype=bool)
        for t, s in states.items():
            pos[t] = (np.array(s.position) - origin) @ rot
            head[t] = (s.heading - theta + np.pi) % (2 * np.pi) - np.pi
            speed[t] = np.hypot(*s.velocity)
            pad[t] = False
        is_focal = track.track_id == scn.focal_track_id
        if not is_focal and (np.linalg.norm(pos[cur]) > 150 or np.min(np.linalg.norm(samples - pos[cur], axis=1)) >= 5):
            continue
        code = int(ObjectType.parse(track.object_type.value))
        if code in (5, 6, 7, 8, 9):
            pad[50:] = True
        x = np.zeros((50, 2))
        dv = np.zeros(50)
        for t in range(1, 50):
            if not (pad[t] or pad[t - 1]):
                x[t] = pos[t] - pos[t - 1]
                dv[t] = speed[t] - speed[t - 1]
        y = np.zeros((60, 2))
        for k in range(60):
            if not pad[50 + k]:
                y[k] = pos[50 + k] - pos[cur]
        agents[track.track_id] = {
            "x": x,
            "x_velocity_diff": dv,
            "x_padding_mask": pad,
            "x_centers": pos[cur],
            "x_angles": head,
            "x_velocity": speed,
            "y": y,
            "type": code,
            "category": int(track.category.value),
        }
    return {
        "agents": agents,
        "lane_positions": lanes,
        "lane_centers": centers[keep],
        "lane_angles": angles[keep],
        "lane_padding_mask": mask[keep],
        "origin": origin,
        "theta": theta,
        "focal": scn.focal_track_id,
    }


def test_real_sample_features_match_the_published_extractor_computed_with_av2(av2_sample_dir: Path) -> None:
    from emp_adapters.argoverse.av2_map import read_av2_map
    from emp_adapters.argoverse.av2_scenario import read_av2_scenario
    from emp_data.transforms.filter import FilterConfig, filter_scene
    from emp_data.transforms.normalize import normalize_scene

    map_data, _ = read_av2_map(next(av2_sample_dir.glob("log_map_archive_*.json")))
    scene = read_av2_scenario(next(av2_sample_dir.glob("scenario_*.parquet")), map_data)
    f = scene_features(normalize_scene(filter_scene(scene, FilterConfig())))
    ref = published_reference(av2_sample_dir)

    assert f["track_id"] == ref["focal"] == f["agent_ids"][0]
    assert set(f["agent_ids"]) == set(ref["agents"])
    assert len(f["agent_ids"]) == 20
    for i, tid in enumerate(f["agent_ids"]):
        r = ref["agents"][tid]
        assert f["x_attr"][i].tolist() == [r["type"], r["category"], int(combined_type(np.array([r["type"]]))[0])]
        np.testing.assert_array_equal(f["x_padding_mask"][i], r["x_padding_mask"], err_msg=tid)
        for key in ("x", "x_velocity_diff", "x_centers", "x_angles", "x_velocity", "y"):
            np.testing.assert_allclose(f[key][i], r[key], rtol=1e-6, atol=2e-5, err_msg=f"{tid} {key}")
    assert f["lane_positions"].shape == ref["lane_positions"].shape == (71, 20, 2)
    np.testing.assert_array_equal(f["lane_padding_mask"], ref["lane_padding_mask"])
    for key in ("lane_positions", "lane_centers", "lane_angles"):
        np.testing.assert_allclose(f[key], ref[key], rtol=1e-6, atol=2e-5, err_msg=key)
    np.testing.assert_allclose(f["origin"], ref["origin"], rtol=1e-7)
    np.testing.assert_allclose(f["theta"], ref["theta"], atol=1e-6)

