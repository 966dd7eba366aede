"""Helpers for the eval / predict / export tests: tiny normalized stores and small checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from conftest import make_scene, store_attrs

from emp_data.scene import Scene
from emp_data.schema import ObjectType
from emp_data.store import StoreWriter
from emp_data.transforms.normalize import normalize_scene
from emp_model.checkpoint import save_model
from emp_model.model import EMP, EMPConfig

SMALL = dict(dim=16, encoder_depth=1, num_heads=2, decoder_depth=1, drop_path=0.0)
# focal types cycled over the scenes: vehicles, pedestrians, cyclists and buses, as in real data
FOCAL_TYPES = (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.VEHICLE, ObjectType.CYCLIST, ObjectType.BUS)


def global_scene(seed: int, n_steps: int, current_step: int, **fields) -> Scene:
    """A make_scene scene (global frame, ~3 km from the origin) with a supervised focal type."""
    scene = make_scene(seed, n_steps=n_steps, current_step=current_step, **fields)
    scene.agents["object_type"][0] = FOCAL_TYPES[seed % len(FOCAL_TYPES)]
    return scene


def drop_focal_step(scene: Scene, step: int) -> Scene:
    """The focal agent unobserved at `step` (inside its run): an incomplete ground-truth future."""
    a = scene.focal_agent
    row = int(scene.agents["state_start"][a]) + step - int(scene.agents["first_step"][a])
    for c in ("x", "y", "heading", "vx", "vy"):
        scene.states[c][row] = 0
    scene.states["valid"][row] = False
    return scene


def write_store(path: Path, scenes: list[Scene], history: int, future: int | None) -> Path:
    """Normalize `scenes` and write them as a frame="focal" store."""
    with StoreWriter(path, store_attrs(frame="focal", history_steps=history, future_steps=future)) as w:
        w.append([normalize_scene(s) for s in scenes])
    return path


def small_model(history: int, future: int, decoder: str = "mlp", seed: int = 0, **kw) -> EMP:
    """A small EMP with non-trivial mode logits (the published init gives near-uniform ones)."""
    torch.manual_seed(seed)
    model = EMP(EMPConfig(decoder=decoder, history_steps=history, future_steps=future, **{**SMALL, **kw}))
    with torch.no_grad():  # spread the probabilities so that mode ranking and softmax are exercised
        model.decoder.pi[-1].weight.mul_(20.0)
    return model.eval()


def save_checkpoint(path: Path, model: EMP, hz: float = 10.0) -> Path:
    meta = {
        "hz": hz,
        "history_steps": model.cfg.history_steps,
        "future_steps": model.cfg.future_steps,
        "decoder": model.cfg.decoder,
        "lineage": {"train": {"content_hash": "test"}},
        "epoch": 0,
    }
    return save_model(path, model, meta)


def png_is_a_real_image(path: Path, min_side: int = 300) -> None:
    """A PNG of a reasonable size whose pixels are not all one colour (something was drawn)."""
    import matplotlib.image as mpimg

    assert path.is_file() and path.stat().st_size > 10_000, f"{path}: missing or tiny"
    img = mpimg.imread(path)
    assert min(img.shape[:2]) >= min_side, f"{path}: {img.shape}"
    rgb = img[..., :3]
    non_white = (rgb < 0.95).any(-1).mean()
    assert 0.01 < non_white < 0.9, f"{path}: {non_white:.3f} of the pixels are not white"
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 20, f"{path}: almost no colours"
