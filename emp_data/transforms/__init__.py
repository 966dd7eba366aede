"""Shaping datasets: pure Scene -> Scene(s) functions and the driver that streams a store through them.

- window: long scenes (fleet logs) -> fixed-length scenarios with a focal agent (`window_scenes`).
- filter: agents / lanes around the focal agent (`filter_scene`).
- normalize: the focal agent's frame, with the inverse transform kept (`normalize_scene`, `to_global`).
- lanes: long lanes cut into chained pieces (`emp split-lanes`, the import default).
- quantize: the `--precision mm` grids of `emp normalize`.
- shape: window -> filter -> normalize in one pass (`emp shape`), in blocks (blocks.py).
- resample, select: the track runs and subsets the stages above share.
- driver: `run_transform` writes the result as a new store with lineage.
"""

from emp_data.transforms.filter import FilterConfig, FilterReport, filter_scene
from emp_data.transforms.normalize import normalize_scene, points_to_frame, points_to_global, to_global
from emp_data.transforms.window import WindowConfig, WindowReport, window_scene, window_scenes

__all__ = [
    "FilterConfig",
    "FilterReport",
    "WindowConfig",
    "WindowReport",
    "filter_scene",
    "normalize_scene",
    "points_to_frame",
    "points_to_global",
    "run_transform",
    "to_global",
    "window_scene",
    "window_scenes",
]


def __getattr__(name: str):
    # the driver imports the store; keep `import emp_data.transforms` light for pure-function users
    if name == "run_transform":
        from emp_data.transforms.driver import run_transform

        return run_transform
    raise AttributeError(name)
