"""emp normalize: the focal frame, its exact inverse, idempotence, and the real AV2 sample."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_scene

from emp_data.scene import Scene
from emp_data.transforms.normalize import normalize_scene, points_to_global, to_global


def _angle_diff(a, b):
    return np.abs(np.angle(np.exp(1j * (np.asarray(a, np.float64) - np.asarray(b, np.float64)))))


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_normalize_then_to_global_is_the_identity(seed):
    scene = make_scene(seed, n_agents=15, n_steps=40)
    norm = normalize_scene(scene)
    back = to_global(norm)
    v = scene.states["valid"]
    assert np.array_equal(back.states["valid"], v)
    for c in ("x", "y"):
        assert np.max(np.abs(back.states[c] - scene.states[c])) < 1e-6
        assert np.max(np.abs(back.map.lane_points[c] - scene.map.lane_points[c])) < 1e-6
        assert np.max(np.abs(back.map.polygon_points[c] - scene.map.polygon_points[c]), initial=0) < 1e-6
    assert _angle_diff(back.states["heading"][v], scene.states["heading"][v]).max() < 1e-6
    for c in ("vx", "vy"):
        assert np.max(np.abs(back.states[c] - scene.states[c])) < 1e-4  # float32 velocities
    assert back.origin == (0.0, 0.0, 0.0)


def test_focal_at_origin_facing_x_and_everything_rotated_consistently():
    scene = make_scene(3, n_agents=10, n_steps=30)
    norm = normalize_scene(scene)
    d0, d = scene.dense(), norm.dense()
    f, c = scene.focal_agent, scene.current_step
    assert d["x"][f, c] == 0.0 and d["y"][f, c] == 0.0 and d["heading"][f, c] == 0.0
    # make_scene's velocity points along its heading: in the focal frame it points along +x
    assert abs(d["vy"][f, c]) < 1e-4 and d["vx"][f, c] >= 0
    ox, oy, oh = norm.origin
    assert (ox, oy) == (d0["x"][f, c], d0["y"][f, c]) and abs(oh - d0["heading"][f, c]) < 1e-7
    # a rigid motion: pairwise distances and speeds are unchanged
    v = d0["valid"][:, c]
    p0 = np.stack([d0["x"][v, c], d0["y"][v, c]], 1)
    p1 = np.stack([d["x"][v, c], d["y"][v, c]], 1)
    dist = lambda p: np.linalg.norm(p[:, None] - p[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(dist(p1), dist(p0), atol=1e-8)
    np.testing.assert_allclose(np.hypot(d["vx"], d["vy"]), np.hypot(d0["vx"], d0["vy"]), atol=1e-4)
    # points_to_global maps every normalised lane point back onto the source's
    pts = np.stack([norm.map.lane_points["x"], norm.map.lane_points["y"]], 1)
    src = np.stack([scene.map.lane_points["x"], scene.map.lane_points["y"]], 1)
    assert np.abs(points_to_global(pts, norm.origin) - src).max() < 1e-6
    # invalid states stay all-zero, headings stay inside [-pi, pi]
    inv = ~norm.states["valid"]
    assert inv.any() and all((norm.states[k][inv] == 0).all() for k in ("x", "y", "heading", "vx", "vy"))
    assert np.abs(norm.states["heading"].astype(np.float64)).max() <= np.pi
    # the summaries are frame-independent and kept
    assert np.array_equal(norm.agents["path_length"], scene.agents["path_length"])


def test_normalising_twice_changes_nothing_and_origins_compose():
    scene = make_scene(5)
    once = normalize_scene(scene)
    twice = normalize_scene(once)
    for c in ("x", "y", "heading", "vx", "vy"):
        assert np.array_equal(twice.states[c], once.states[c])
    assert twice.origin == once.origin
    # a scene already in some other frame: the recorded origin is still the pose in the global frame
    shifted = Scene(**{**once.__dict__, "origin": (12.0, -3.0, 0.7)})
    renorm = normalize_scene(shifted)
    f, c = scene.focal_agent, scene.current_step
    d = shifted.dense()
    focal_global = points_to_global(np.array([d["x"][f, c], d["y"][f, c]]), shifted.origin)
    assert np.allclose(renorm.origin[:2], focal_global, atol=1e-9)


def test_real_av2_sample_focal_at_origin_heading_x_at_step_49(av2_sample_dir):
    import emp_adapters.argoverse.av2 as av2  # plainly: a broken adapter must fail this test, not skip it
    [item] = av2.find_av2_inputs(av2_sample_dir)
    scene, _ = av2.convert_av2(item)
    assert scene.current_step == 49
    norm = normalize_scene(scene)
    d = norm.dense()
    f = norm.focal_agent
    assert abs(d["x"][f, 49]) < 1e-9 and abs(d["y"][f, 49]) < 1e-9 and d["heading"][f, 49] == 0.0
    back = to_global(norm)
    assert np.abs(back.states["x"] - scene.states["x"]).max() < 1e-6
    assert np.abs(back.map.lane_points["y"] - scene.map.lane_points["y"]).max() < 1e-6


def test_normalize_cli_frame_origins_round_trip_and_second_run_is_a_no_op(tmp_path, capsys):
    from conftest import make_scene, store_attrs
    from test_window import run_emp

    from emp_data.store import StoreWriter, open_store
    from emp_data.validate import validate_store

    with StoreWriter(tmp_path / "src", store_attrs()) as w:
        w.append([make_scene(i) for i in range(4)])
    code, _, err = run_emp(["normalize", tmp_path / "src", "--out", tmp_path / "n", "--name", "normed"], capsys)
    assert code == 0, err
    src, norm = open_store(tmp_path / "src"), open_store("normed")
    assert norm.attrs["frame"] == "focal" and validate_store(str(norm.path)).ok
    for a, b in zip(src.iter_scenes(), norm.iter_scenes(), strict=True):
        d = a.dense()
        f, c = a.focal_agent, a.current_step
        assert b.origin[:2] == (d["x"][f, c], d["y"][f, c])  # the inverse transform, per scene
        back = to_global(b)
        assert np.abs(back.states["x"] - a.states["x"]).max() < 1e-6
        assert np.abs(back.map.lane_points["y"] - a.map.lane_points["y"]).max() < 1e-6
    code, out, _ = run_emp(["normalize", "normed", "--out", tmp_path / "n2"], capsys)
    assert code == 0 and "already in the focal frame" in out and "nothing written" in out
    assert not (tmp_path / "n2").exists()


def test_normalize_keeps_the_map_of_a_scene_after_a_scene_without_one(tmp_path, capsys):
    """A scene without lanes or polygons (a radius filter can leave one) followed by a scene with its own
    map: the transforms read their input with iter_scenes, which used to hand the second scene the first
    one's empty map, so `emp normalize` wrote it without its lanes."""
    from conftest import make_scene, store_attrs
    from test_window import run_emp

    from emp_data.store import StoreWriter, open_store

    scenes = [make_scene(0, n_lanes=0), make_scene(1, n_lanes=4), make_scene(2, n_lanes=0), make_scene(3, n_lanes=2)]
    with StoreWriter(tmp_path / "src", store_attrs()) as w:
        w.append(scenes)
    code, _, err = run_emp(["normalize", tmp_path / "src", "--out", tmp_path / "n"], capsys)
    assert code == 0, err
    norm = open_store(tmp_path / "n")
    assert [s.map.num_lanes for s in norm.iter_scenes()] == [0, 4, 0, 2]
    assert norm.attrs["counts"]["lanes"] == 6
