"""Small normalized stores for the training tests, built with the real pipeline (scenes from
conftest.make_scene -> emp_data.transforms.normalize_scene -> StoreWriter)."""

from __future__ import annotations

from pathlib import Path

from conftest import make_scene, store_attrs

from emp_data.store import StoreWriter
from emp_data.transforms.normalize import normalize_scene

STEPS = 30  # make_scene's current step is 15: H = 16 history steps, F = 14 future steps
H, F = 16, 14
# a model small enough that a Lightning epoch over a dozen scenes takes well under a second
TINY = {"dim": 32, "encoder_depth": 1, "num_heads": 2, "decoder_depth": 1, "drop_path": 0.0}


def normalized_store(path: Path, n: int, *, seed0: int = 0, steps: int = STEPS, current: int | None = None,
                     hz: float = 10.0, n_agents: int = 6, n_lanes: int = 4, frame: str = "focal") -> Path:
    """A store of n scenes (make_scene seeds seed0..) put in the focal frame by normalize_scene; with
    frame="global" the scenes are written as they are (an un-normalized store)."""
    cur = steps // 2 if current is None else current
    scenes = [make_scene(seed0 + i, n_agents=n_agents, n_steps=steps, n_lanes=n_lanes, current_step=cur)
              for i in range(n)]
    if frame == "focal":
        scenes = [normalize_scene(s) for s in scenes]
    attrs = store_attrs(frame=frame, hz=hz, history_steps=cur + 1, future_steps=steps - cur - 1)
    with StoreWriter(path, attrs) as w:
        w.append(scenes)
    return path


def tiny_options(**extra) -> dict:
    """TrainConfig options of a tiny CPU run (few seconds)."""
    opts = {**TINY, "epochs": 2, "batch_size": 4, "warmup_epochs": 1, "accelerator": "cpu", "devices": "1",
            "threads": 1, "progress": False, "num_workers": 0}
    opts.update(extra)
    return opts
