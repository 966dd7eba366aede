"""A torch Dataset of EMP inputs over a normalized scenario store, its collate and DataLoader.

`EMPDataset.__getitems__` (what torch's DataLoader calls for a whole batch) reads the batch's scenes
with one `store.scenes(indices)` call and builds their features in one vectorised pass
(`features.batch_features`). The store is opened lazily in each process that reads it, so the dataset
pickles into DataLoader workers (fork or spawn) as a path, never as open file handles.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from emp_data.errors import ConfigError
from emp_data.scene import MapData, Scene
from emp_model.features import FeatureConfig, batch_features

# per-agent keys: (trailing shape from the sample, pad value); lanes likewise
_AGENT_PAD = {
    "x": 0.0,
    "x_velocity_diff": 0.0,
    "x_padding_mask": True,
    "x_attr": 0,
    "x_centers": 0.0,
    "x_angles": 0.0,
    "x_velocity": 0.0,
    "y": 0.0,
}
_LANE_PAD = {"lane_positions": 0.0, "lane_centers": 0.0, "lane_angles": 0.0, "lane_padding_mask": True}


def _reopen_spec(store: Any) -> Any:
    """What a worker needs to open the same store again: a path, a registered name or shard paths."""
    if isinstance(store, (str, os.PathLike)):
        return str(store)
    shards = getattr(store, "shards", None)
    if shards is not None:
        return [s.path for s in shards]
    return store.path


def _open(spec: Any):
    from emp_data.store import ScenarioStore, open_store

    if isinstance(spec, list):
        from emp_data.multistore import MultiStore

        return MultiStore([ScenarioStore(p) for p in spec])
    return open_store(spec)


# The only columns the features read: a scene is 21 contiguous range reads instead of the ~50 of a
# full `store.scenes` (timestamps, agent summaries, lane ids and links and polygons are not needed).
FEATURE_COLUMNS = {
    "agents": ("track_id", "object_type", "category", "first_step", "step_count", "state_start"),
    "states": ("x", "y", "heading", "vx", "vy", "valid"),
    "lanes": ("centerline_start", "centerline_count", "left_start", "left_count", "right_start", "right_count"),
    "lane_points": ("x", "y", "z"),
}


def _locate(store: Any, i: int) -> tuple[Any, int]:
    """(shard store, row in it) of scene i, for a ScenarioStore or a multi-shard view."""
    shards = getattr(store, "shards", None)
    if shards is None:
        return store, i
    offsets = np.cumsum([0] + [len(s) for s in shards])
    k = int(np.searchsorted(offsets, i, side="right") - 1)
    return shards[k], i - int(offsets[k])


def read_feature_scenes(store: Any, indices: Sequence[int]) -> list[Scene]:
    """Scenes holding just the columns `batch_features` uses, read by range with `store.column`."""
    out: list[Scene] = []
    for i in indices:
        st, j = _locate(store, int(i))
        sc = st.scene_table
        a0, na = int(sc["agent_start"][j]), int(sc["agent_count"][j])
        agents = {c: st.column("agents", c, a0, a0 + na) for c in FEATURE_COLUMNS["agents"]}
        starts, counts = agents["state_start"].astype(np.int64), agents["step_count"].astype(np.int64)
        s0, s1 = (int(starts[0]), int(starts[-1] + counts[-1])) if na else (0, 0)
        agents["state_start"] = starts - s0
        states = {c: st.column("states", c, s0, s1) for c in FEATURE_COLUMNS["states"]}
        l0, nl = int(sc["lane_start"][j]), int(sc["lane_count"][j])
        lanes = {c: st.column("lanes", c, l0, l0 + nl) for c in FEATURE_COLUMNS["lanes"]}
        # the lane point block the lanes cover (a scene's map points are contiguous)
        p_lo = [lanes[f"{k}_start"].astype(np.int64) for k in ("centerline", "left", "right")]
        p_hi = [lo + lanes[f"{k}_count"] for lo, k in zip(p_lo, ("centerline", "left", "right"), strict=True)]
        p0 = min((int(a.min()) for a in p_lo if len(a)), default=0)
        p1 = max((int(b.max()) for b in p_hi if len(b)), default=p0)
        for k in ("centerline", "left", "right"):
            lanes[f"{k}_start"] = lanes[f"{k}_start"].astype(np.int64) - p0
        points = {c: st.column("lane_points", c, p0, p1) for c in FEATURE_COLUMNS["lane_points"]}
        out.append(
            Scene(
                scene_id=str(sc["scene_id"][j]),
                num_steps=int(sc["num_steps"][j]),
                hz=float(sc["hz"][j]),
                agents=agents,
                states=states,
                timestamps_ns=np.empty(0, dtype=np.int64),
                map=MapData(lanes=lanes, lane_points=points),
                city=str(sc["city"][j]),
                current_step=int(sc["current_step"][j]),
                focal_agent=int(sc["focal_agent"][j]),
                has_future=bool(sc["has_future"][j]),
                origin=(float(sc["origin_x"][j]), float(sc["origin_y"][j]), float(sc["origin_heading"][j])),
            )
        )
    return out


class EMPDataset(Dataset):
    """EMP input samples (numpy dicts, see `features.batch_features`) of a frame="focal" store.

    >>> ds = EMPDataset("data/av2-val-norm")          # a path, a registered name or an open store
    >>> batch = collate(ds.__getitems__([0, 1, 2]))
    """

    def __init__(
        self,
        store_or_path: Any,
        config: FeatureConfig | None = None,
        indices: Sequence[int] | None = None,
    ) -> None:
        self._spec = _reopen_spec(store_or_path)
        store = store_or_path if not isinstance(store_or_path, (str, os.PathLike)) else _open(self._spec)
        attrs = store.attrs
        if attrs.get("frame") != "focal":
            raise ConfigError(
                f"{store.path}: the store's frame is {attrs.get('frame')!r}; EMP features need a normalized "
                "store (frame 'focal'): run `emp normalize` on it first"
            )
        future = attrs.get("future_steps")
        self.history_steps = attrs.get("history_steps")
        self.config = config or FeatureConfig(future_steps=future if future is not None else None)
        self.future_steps = self.config.future_steps
        self.indices = np.arange(len(store)) if indices is None else np.asarray(indices, dtype=np.int64)
        self._store = store
        self._pid = os.getpid()

    @property
    def store(self):
        # one store per process: a forked worker must not share the parent's file handles and cache
        if self._store is None or self._pid != os.getpid():
            self._store = _open(self._spec)
            self._pid = os.getpid()
        return self._store

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_store"] = None  # reopened lazily from _spec in the worker
        return state

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        return self.__getitems__([i])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict]:
        rows = self.indices[np.asarray(indices, dtype=np.int64)]
        return batch_features(read_feature_scenes(self.store, rows.tolist()), self.config)


def _pad(samples: Sequence[dict], key: str, size: int, fill: Any) -> np.ndarray:
    first = samples[0][key]
    out = np.full((len(samples), size, *first.shape[1:]), fill, dtype=first.dtype)
    for b, s in enumerate(samples):
        v = s[key]
        out[b, : len(v)] = v
    return out


def collate(samples: Sequence[dict]) -> dict[str, Any]:
    """Pad a list of samples into the batch dict of the model contract (docs/features.md).

    Masks are padded with True, everything else with 0. Derived: x_key_padding_mask [B,N],
    lane_key_padding_mask [B,M], num_actors / num_lanes [B]. M is at least 1 (a fully padded lane)
    so that a batch of map-less scenes still has lane tensors of a usable shape. ``y`` is present only
    when every sample has it.
    """
    if not samples:
        raise ValueError("collate needs at least one sample")
    num_actors = np.array([len(s["x"]) for s in samples], dtype=np.int64)
    num_lanes = np.array([len(s["lane_positions"]) for s in samples], dtype=np.int64)
    n, m = int(num_actors.max()), max(int(num_lanes.max()), 1)
    batch: dict[str, Any] = {}
    arrays: dict[str, np.ndarray] = {}
    for key, fill in _AGENT_PAD.items():
        if key == "y" and not all("y" in s for s in samples):
            continue
        arrays[key] = _pad(samples, key, n, fill)
    for key, fill in _LANE_PAD.items():
        arrays[key] = _pad(samples, key, m, fill)
    # numpy, not torch: torch's bool all() over the last dim is ~100x slower here
    arrays["x_key_padding_mask"] = arrays["x_padding_mask"].all(-1)
    arrays["lane_key_padding_mask"] = arrays["lane_padding_mask"].all(-1)
    for key, v in arrays.items():
        batch[key] = torch.from_numpy(v)
    batch["num_actors"] = torch.from_numpy(num_actors)
    batch["num_lanes"] = torch.from_numpy(num_lanes)
    batch["origin"] = torch.from_numpy(np.stack([s["origin"] for s in samples]))
    batch["theta"] = torch.from_numpy(np.array([s["theta"] for s in samples], dtype=np.float32))
    for key in ("scenario_id", "track_id", "city", "agent_ids"):
        batch[key] = [s[key] for s in samples]
    return batch


def make_dataloader(
    store: Any,
    batch_size: int = 32,
    shuffle: bool = True,
    seed: int = 0,
    num_workers: int = 0,
    *,
    config: FeatureConfig | None = None,
    drop_last: bool = False,
    pin_memory: bool = False,
    persistent_workers: bool | None = None,
) -> DataLoader:
    """A DataLoader of collated EMP batches; the same seed gives the same order (per epoch).

    >>> loader = make_dataloader("data/av2-train-norm", batch_size=32, shuffle=True, seed=2333, num_workers=2)
    """
    dataset = store if isinstance(store, EMPDataset) else EMPDataset(store, config)
    generator = torch.Generator()
    generator.manual_seed(seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        generator=generator,
        num_workers=num_workers,
        collate_fn=collate,
        drop_last=drop_last,
        pin_memory=pin_memory,
        persistent_workers=(num_workers > 0) if persistent_workers is None else persistent_workers,
    )
