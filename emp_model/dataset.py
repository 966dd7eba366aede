"""A torch Dataset of EMP inputs over a normalized scenario store, its collate and DataLoader.

`EMPDataset.__getitems__` (what torch's DataLoader calls for a whole batch) reads just the columns the
features use, one ranged read per column for the whole batch (`read_feature_columns`), and builds the
features in one vectorised pass (`features.batch_features`). The store is opened lazily in each
process that reads it, so the dataset pickles into DataLoader workers (fork or spawn) as a path, never
as open file handles.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, RandomSampler

from emp_data.errors import ConfigError
from emp_data.scene import MapData, Scene
from emp_model.features import (
    AGENT_COLUMNS,
    LANE_COLUMNS,
    POINT_COLUMNS,
    STATE_COLUMNS,
    FeatureConfig,
    SceneColumns,
    batch_features,
)
from emp_model.packing import PackedLoader, packing_collate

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
    if getattr(store, "manifest", None) is not None:  # a manifest dataset: reopened lazily from its folder
        return store.path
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


# The only columns the features read (timestamps, agent summaries, lane ids, links and polygons are not
# needed): a batch is 21 ranged column reads instead of the ~50 of a full `store.scenes`.
FEATURE_COLUMNS = {
    "agents": AGENT_COLUMNS,
    "states": STATE_COLUMNS,
    "lanes": LANE_COLUMNS,
    "lane_points": POINT_COLUMNS,
}


def _shard_of(store: Any, indices: np.ndarray) -> tuple[list[Any], np.ndarray, np.ndarray]:
    """(shard stores, shard of each index, row within its shard), for a store or a multi-shard view."""
    shards = getattr(store, "shards", None)
    if shards is None:
        return [store], np.zeros(len(indices), dtype=np.int64), indices
    offsets = np.cumsum([0] + [len(s) for s in shards])
    k = np.searchsorted(offsets, indices, side="right") - 1
    return list(shards), k, indices - offsets[k]


def _offsets(counts: np.ndarray) -> np.ndarray:
    out = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def read_feature_columns(store: Any, indices: Sequence[int], batched: bool = True) -> SceneColumns:
    """The feature columns (FEATURE_COLUMNS) of the scenes at `indices` of one store (not a multi-shard
    view: see `_shard_of`), in that order, as one batch.

    ``batched=False`` reads every range with the public `store.column` (the fallback path)."""
    return _read_batch(store, np.asarray(indices, dtype=np.int64), batched)


def _per_shard(store: Any, indices: Sequence[int], fn) -> list:
    """fn(shard store, rows in it) -> list, per shard, reassembled in the order of `indices`."""
    idx = np.asarray(indices, dtype=np.int64)
    shards, shard, local = _shard_of(store, idx)
    if len(shards) == 1:
        return fn(shards[0], local)
    out: list = [None] * len(idx)
    for k, st in enumerate(shards):
        pos = np.flatnonzero(shard == k)
        if len(pos):
            for p, item in zip(pos.tolist(), fn(st, local[pos]), strict=True):
                out[p] = item
    return out


def read_feature_scenes(store: Any, indices: Sequence[int], batched: bool = True) -> list[Scene]:
    """The same reads as `read_feature_columns`, as one lean Scene per index (for inspection)."""
    return _per_shard(store, indices, lambda st, rows: _as_scenes(read_feature_columns(st, rows, batched)))


def _as_scenes(cols: SceneColumns) -> list[Scene]:
    a_off, l_off = _offsets(cols.agent_count), _offsets(cols.lane_count)
    out = []
    for k in range(len(cols)):
        ag = {c: v[a_off[k] : a_off[k + 1]] for c, v in cols.agents.items()}
        s0 = int(ag["state_start"][0]) if len(ag["state_start"]) else 0
        s1 = int(ag["state_start"][-1] + ag["step_count"][-1]) if len(ag["state_start"]) else 0
        ag["state_start"] = ag["state_start"] - s0
        ln = {c: v[l_off[k] : l_off[k + 1]] for c, v in cols.lanes.items()}
        starts = [ln[f"{p}_start"][ln[f"{p}_count"] > 0] for p in ("centerline", "left", "right")]
        ends = [ln[f"{p}_start"] + ln[f"{p}_count"] for p in ("centerline", "left", "right")]
        p0 = min((int(a.min()) for a in starts if len(a)), default=0)
        p1 = max((int(e.max()) for e in ends if len(e)), default=p0)
        for p in ("centerline", "left", "right"):
            ln[f"{p}_start"] = ln[f"{p}_start"] - p0
        out.append(
            Scene(
                scene_id=cols.scene_id[k],
                num_steps=int(cols.num_steps[k]),
                hz=0.0,
                agents=ag,
                states={c: v[s0:s1] for c, v in cols.states.items()},
                timestamps_ns=np.empty(0, dtype=np.int64),
                map=MapData(lanes=ln, lane_points={c: v[p0:p1] for c, v in cols.lane_points.items()}),
                city=cols.city[k],
                current_step=int(cols.current_step[k]),
                focal_agent=int(cols.focal_agent[k]),
                has_future=bool(cols.has_future[k]),
                origin=tuple(float(v) for v in cols.origin[k]),
            )
        )
    return out


def _read_batch(st: Any, idx: np.ndarray, batched: bool) -> SceneColumns:
    # the store's batched range reader: each scene's agents, their states, its lanes and their points,
    # with the start columns pointing into the batch's concatenated rows
    rows = st.scene_rows(idx, FEATURE_COLUMNS, batched=batched)
    sc = st.scene_table
    agents, states, lanes, points = (rows[t].columns for t in ("agents", "states", "lanes", "lane_points"))
    na, nl = np.diff(rows["agents"].offsets), np.diff(rows["lanes"].offsets)
    return SceneColumns(
        scene_id=[str(v) for v in sc["scene_id"][idx]],
        city=[str(v) for v in sc["city"][idx]],
        num_steps=sc["num_steps"][idx].astype(np.int64),
        current_step=sc["current_step"][idx].astype(np.int64),
        focal_agent=sc["focal_agent"][idx].astype(np.int64),
        has_future=sc["has_future"][idx].astype(bool),
        origin=np.stack([sc["origin_x"][idx], sc["origin_y"][idx], sc["origin_heading"][idx]], axis=1).astype(
            np.float64
        ),
        agent_count=na,
        lane_count=nl,
        agents=agents,
        states=states,
        lanes=lanes,
        lane_points=points,
    )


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
        self.history_steps = attrs.get("history_steps")
        # F from the store's window, so a test split stored without its future still gets F steps
        self.config = config or FeatureConfig(future_steps=attrs.get("future_steps"))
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

    def scene_sizes(self) -> np.ndarray:
        """Agents + lanes of each sample's scene, from the store's scenes table (the tokens its scene
        encoder pads to); for size-bucketed batching."""
        scenes = self.store.scene_table  # held in memory by every store (and shards concatenated)
        sizes = scenes["agent_count"].astype(np.int64) + scenes["lane_count"]
        return sizes[self.indices]

    def __getitems__(self, indices: Sequence[int]) -> list[dict]:
        rows = self.indices[np.asarray(indices, dtype=np.int64)]
        return _per_shard(
            self.store, rows, lambda st, local: batch_features(read_feature_columns(st, local), self.config)
        )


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
    """A DataLoader of collated EMP batches; the same seed gives the same order, epoch by epoch, with any
    number of workers.

    >>> loader = make_dataloader("data/av2-train-norm", batch_size=32, shuffle=True, seed=2333, num_workers=2)
    """
    dataset = store if isinstance(store, EMPDataset) else EMPDataset(store, config)
    # The order has a generator of its own: torch also draws worker seeds from the loader's generator,
    # a different number of times with and without workers, which would make epoch 2's order depend on
    # num_workers if the two shared one.
    order = torch.Generator()
    order.manual_seed(seed)
    generator = torch.Generator()
    generator.manual_seed(seed)
    # workers send one buffer per batch (emp_model/packing.py); iteration yields dicts
    return PackedLoader(
        dataset,
        batch_size=batch_size,
        sampler=RandomSampler(dataset, generator=order) if shuffle else None,
        generator=generator,
        num_workers=num_workers,
        collate_fn=packing_collate(collate),
        drop_last=drop_last,
        pin_memory=pin_memory,
        persistent_workers=(num_workers > 0) if persistent_workers is None else persistent_workers,
    )
