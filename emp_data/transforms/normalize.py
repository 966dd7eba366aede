"""Put every scene in its focal agent's frame: `emp normalize`.

The focal frame has its origin at the focal agent's position at the current step and +x along its
heading there. Positions (agents, lane and polygon points) are translated then rotated by -heading,
velocities rotated, headings shifted and wrapped; invalid states stay all-zero. The scene's `origin`
(x, y, heading) is the focal frame's pose in the global frame, so for any point p' of the scene
    p_global = R(origin_heading) @ p' + (origin_x, origin_y)
(`to_global` / `points_to_global` apply it; predictions go back exactly, to float64 rounding).

Scene origins compose: normalising a scene whose frame is not global still records the pose in the
global frame. A store whose attrs say frame = "focal" is not normalised again (the CLI says so).
"""

from __future__ import annotations

import numpy as np

from emp_data.errors import InputError
from emp_data.scene import Columns, MapData, Scene
from emp_data.transforms.resample import heading32, wrap_angle
from emp_data.transforms.select import state_rows_at


def _rotate(x: np.ndarray, y: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(angle), np.sin(angle)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    return c * x - s * y, s * x + c * y


def points_to_global(xy: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """(..., 2) points in a scene's frame -> the global frame."""
    xy = np.asarray(xy, dtype=np.float64)
    gx, gy = _rotate(xy[..., 0], xy[..., 1], origin[2])
    return np.stack([gx + origin[0], gy + origin[1]], axis=-1)


def points_to_frame(xy: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """(..., 2) global points -> the frame whose pose in the global frame is `origin`."""
    xy = np.asarray(xy, dtype=np.float64)
    lx, ly = _rotate(xy[..., 0] - origin[0], xy[..., 1] - origin[1], -origin[2])
    return np.stack([lx, ly], axis=-1)


def focal_pose(scene: Scene) -> tuple[float, float, float]:
    """The focal agent's (x, y, heading) at the current step, in the scene's frame."""
    if scene.focal_agent < 0 or scene.current_step < 0:
        raise InputError(
            f"scene {scene.scene_id}: no focal agent / current step to normalise around; run 'emp window' first"
        )
    ok, rows = state_rows_at(scene, scene.current_step)
    if not ok[scene.focal_agent]:
        raise InputError(f"scene {scene.scene_id}: the focal agent has no valid state at the current step")
    r = rows[scene.focal_agent]
    return float(scene.states["x"][r]), float(scene.states["y"][r]), float(scene.states["heading"][r])


def _transform(scene: Scene, tx: float, ty: float, angle: float, new_origin: tuple[float, float, float]) -> Scene:
    """p' = R(angle) @ (p - t): the scene's states and map in the new frame."""
    st = scene.states
    valid = st["valid"]
    x, y = _rotate(st["x"] - tx, st["y"] - ty, angle)
    vx, vy = _rotate(st["vx"], st["vy"], angle)
    states: Columns = {
        "x": np.where(valid, x, 0.0),
        "y": np.where(valid, y, 0.0),
        "heading": np.where(valid, heading32(st["heading"].astype(np.float64) + angle), np.float32(0)),
        "vx": np.where(valid, vx, 0.0).astype(np.float32),
        "vy": np.where(valid, vy, 0.0).astype(np.float32),
        "valid": valid,
    }
    m = scene.map
    lx, ly = _rotate(m.lane_points["x"] - tx, m.lane_points["y"] - ty, angle)
    qx, qy = _rotate(m.polygon_points["x"] - tx, m.polygon_points["y"] - ty, angle)
    new_map = MapData(
        lanes=m.lanes,
        lane_points={"x": lx, "y": ly, "z": m.lane_points["z"]},
        lane_links=m.lane_links,
        polygons=m.polygons,
        polygon_points={"x": qx, "y": qy, "z": m.polygon_points["z"]},
    )
    return Scene(
        scene_id=scene.scene_id,
        num_steps=scene.num_steps,
        hz=scene.hz,
        agents=scene.agents,  # summaries (speeds, path length) do not change under a rigid motion
        states=states,
        timestamps_ns=scene.timestamps_ns,
        map=new_map,
        log_id=scene.log_id,
        city=scene.city,
        split=scene.split,
        current_step=scene.current_step,
        focal_agent=scene.focal_agent,
        has_future=scene.has_future,
        origin=new_origin,
    )


def normalize_scene(scene: Scene) -> Scene:
    """The scene in its focal agent's frame at the current step, with the frame's global pose as origin."""
    fx, fy, fh = focal_pose(scene)
    ox, oy, oh = scene.origin
    gx, gy = points_to_global(np.array([fx, fy]), scene.origin)
    new_origin = (float(gx), float(gy), float(wrap_angle(oh + fh)))
    return _transform(scene, fx, fy, -fh, new_origin)


def to_global(scene: Scene) -> Scene:
    """The inverse of normalize_scene: the scene back in the global frame (origin (0, 0, 0))."""
    ox, oy, oh = scene.origin
    # p_global = R(oh) p' + o, i.e. p' - t rotated with t = -R(-oh) o
    tx, ty = _rotate(np.array(-ox), np.array(-oy), -oh)
    return _transform(scene, float(tx), float(ty), oh, (0.0, 0.0, 0.0))
