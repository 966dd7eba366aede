"""The datasets of a training run: open a store, check it can be trained on, and record its lineage.

>>> info = inspect_dataset("fleet-train-norm", "training")
>>> info.scenes, info.hz, info.history_steps, info.future_steps
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from emp_data.errors import ConfigError, InputError


@dataclass
class DatasetInfo:
    """An opened dataset of a run with its window (rate, history and future steps)."""

    spec: str
    store: Any
    scenes: int
    hz: float
    history_steps: int
    future_steps: int

    def lineage(self) -> dict[str, Any]:
        shards = getattr(self.store, "shards", None) or [self.store]
        return {
            "dataset": self.spec,
            "paths": [str(s.path) for s in shards],
            "content_hashes": [str(s.attrs.get("lineage", {}).get("content_hash", "")) for s in shards],
            "scenes": self.scenes,
            "source": str(self.store.attrs.get("source", "")),
        }


def inspect_dataset(spec: str, role: str) -> DatasetInfo:
    """Open a store for training and check it can be trained on (one-line errors otherwise)."""
    from emp_data.datasets import open_store

    if not spec:
        raise ConfigError(f"no {role} dataset given (--dataset NAME_OR_PATH)")
    store = open_store(spec)
    attrs = store.attrs
    if attrs.get("frame") != "focal":
        raise ConfigError(
            f"{role} dataset {spec} ({store.path}) is in frame {attrs.get('frame')!r}, not 'focal': EMP trains on "
            f"normalized scenarios; run `emp normalize {spec} --out {spec}-norm` first"
        )
    n = len(store)
    if n == 0:
        raise InputError(f"{role} dataset {spec} ({store.path}) has no scenarios: nothing to train on")
    h, f = attrs.get("history_steps"), attrs.get("future_steps")
    if h is None or f is None:  # a store windowed without fixed lengths: read them off the first scene
        first = store[0]
        h, f = first.current_step + 1, first.num_steps - first.current_step - 1
    if int(f) < 1:
        raise InputError(f"{role} dataset {spec} has no future steps (future_steps = {f}): nothing to supervise")
    hz = attrs.get("hz")
    if not hz:
        raise InputError(f"{role} dataset {spec} has no single rate (attrs hz); window it with `emp window --hz`")
    return DatasetInfo(spec, store, n, float(hz), int(h), int(f))


def check_same_window(a: DatasetInfo, b: DatasetInfo) -> None:
    if (a.hz, a.history_steps, a.future_steps) != (b.hz, b.history_steps, b.future_steps):
        raise ConfigError(
            f"validation dataset {b.spec} has {b.history_steps}+{b.future_steps} steps at {b.hz:g} Hz but the "
            f"training dataset {a.spec} has {a.history_steps}+{a.future_steps} at {a.hz:g} Hz: window both alike"
        )
