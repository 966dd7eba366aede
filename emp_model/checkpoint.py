"""The EMP checkpoint contract: what a checkpoint holds and how any tool loads a model from it.

A checkpoint is a Lightning checkpoint (`emp train` / `emp finetune` write them) or a bare one written by
`save_model`; both hold

- ``state_dict``: the EMP weights under the prefix ``model.`` (the Lightning module's attribute), and
- ``emp``: ``{"format": 1, "model_config": EMPConfig as a dict, "meta": {...}}`` where meta holds at least
  hz, history_steps, future_steps, decoder, lineage (the datasets' content hashes), epoch, global_step.

Everything in a checkpoint is plain data (tensors, dicts, lists, tuples, str, int, float, bool, None), so
it loads with ``torch.load(weights_only=True)``, which executes no code from the file. `check_plain` is
run before every save and refuses anything else with a one-line error naming the key.

>>> model, config, meta = load_model("runs/emp-m/checkpoints/best.ckpt")
>>> meta["hz"], meta["history_steps"], meta["future_steps"], meta["decoder"]
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch

from emp_data.errors import InputError
from emp_model.model import EMP, EMPConfig

FORMAT_VERSION = 1
STATE_PREFIX = "model."
REQUIRED_META = ("hz", "history_steps", "future_steps", "decoder", "lineage", "epoch")
_PLAIN = (str, int, float, bool, type(None))


def check_plain(obj: Any, where: str = "checkpoint") -> None:
    """Raise InputError (one line, naming the key) if `obj` holds anything weights_only cannot load."""
    # exact scalar types: numpy scalars subclass float / int but are not plain data to the unpickler
    if isinstance(obj, torch.Tensor) or type(obj) in _PLAIN:
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if type(k) not in (str, int):
                raise InputError(f"{where}: key {k!r} is a {type(k).__name__}; checkpoint keys must be str or int")
            check_plain(v, f"{where}[{k!r}]")
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            check_plain(v, f"{where}[{i}]")
        return
    raise InputError(
        f"{where} is a {type(obj).__module__}.{type(obj).__qualname__}; a checkpoint may only hold tensors, "
        "dicts, lists, tuples, str, int, float, bool and None (it must load with torch.load(weights_only=True))"
    )


def emp_section(model: EMP, meta: dict[str, Any]) -> dict[str, Any]:
    """The ``emp`` entry of a checkpoint for `model` with `meta` (checked to be plain and complete)."""
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"checkpoint meta lacks {', '.join(missing)}")
    section = {"format": FORMAT_VERSION, "model_config": model.cfg.to_dict(), "meta": dict(meta)}
    check_plain(section, "checkpoint['emp']")
    return section


def save_model(path: str | os.PathLike, model: EMP, meta: dict[str, Any]) -> Path:
    """Write a bare checkpoint (weights + ``emp`` section) that `load_model` reads, atomically."""
    payload = {
        "state_dict": {STATE_PREFIX + k: v.detach().cpu() for k, v in model.state_dict().items()},
        "emp": emp_section(model, meta),
    }
    check_plain(payload)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # a reader never sees half a file
    return path


def read_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict, loaded with weights_only=True; clear one-line errors otherwise."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such checkpoint file")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises UnpicklingError / RuntimeError / EOFError with long texts
        text = str(err)
        # torch names the refused global in one of several wordings ("Unsupported global: GLOBAL
        # pathlib.PosixPath", "Trying to load unsupported GLOBAL posix.system whose module posix is blocked")
        foreign = re.search(r"GLOBAL ([\w.]+)", text)
        if foreign:
            raise InputError(
                f"{p}: refusing to load: the file holds a Python object (global {foreign.group(1)}) that is not plain "
                "data; EMP checkpoints hold only tensors, dicts, lists, str, int, float and bool"
            ) from err
        detail = _unpickler_detail(text)[:160]
        raise InputError(f"{p}: not a readable checkpoint ({type(err).__name__}: {detail})") from err
    if not isinstance(ckpt, dict):
        raise InputError(f"{p}: not an EMP checkpoint (the file holds a {type(ckpt).__name__}, not a dict)")
    return ckpt


def _unpickler_detail(text: str) -> str:
    """The line of torch's load error that says what went wrong (not its boilerplate about weights_only)."""
    detail = re.search(r"WeightsUnpickler error: ([^\n]+)", text)
    if detail:
        return detail.group(1)
    boilerplate = ("Weights only load failed", "Check the documentation", "Please file an issue", "Re-running")
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    specific = [line for line in lines if not line.startswith(boilerplate)]
    return (specific or lines or ["(no message)"])[0]


def checkpoint_info(ckpt: dict[str, Any], path: str | os.PathLike = "checkpoint") -> tuple[EMPConfig, dict]:
    """(EMPConfig, meta) of a loaded checkpoint dict, validated."""
    section = ckpt.get("emp")
    if not isinstance(section, dict) or "model_config" not in section or "meta" not in section:
        raise InputError(f"{path}: not an EMP checkpoint (no 'emp' section with model_config and meta)")
    if int(section.get("format", 0)) > FORMAT_VERSION:
        raise InputError(
            f"{path}: checkpoint format {section.get('format')} is newer than this toolkit reads ({FORMAT_VERSION}); "
            "upgrade emp-toolkit"
        )
    try:
        config = EMPConfig.from_dict(dict(section["model_config"]))
    except (TypeError, ValueError) as err:
        raise InputError(f"{path}: bad model_config in the checkpoint ({err})") from err
    meta = dict(section["meta"])
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise InputError(f"{path}: the checkpoint's meta lacks {', '.join(missing)}")
    return config, meta


def model_state(ckpt: dict[str, Any], path: str | os.PathLike = "checkpoint") -> dict[str, torch.Tensor]:
    """The EMP weights of a checkpoint (the ``model.`` prefix removed)."""
    state = ckpt.get("state_dict")
    if not isinstance(state, dict):
        raise InputError(f"{path}: not an EMP checkpoint (no state_dict)")
    out = {k[len(STATE_PREFIX) :]: v for k, v in state.items() if k.startswith(STATE_PREFIX)}
    if not out:
        raise InputError(f"{path}: the state_dict has no '{STATE_PREFIX}*' weights")
    return out


def load_model(path: str | os.PathLike, map_location: Any = "cpu") -> tuple[EMP, EMPConfig, dict[str, Any]]:
    """(model in eval mode, its EMPConfig, meta) from an `emp train` / `emp finetune` / `save_model` file.

    meta: hz, history_steps, future_steps, decoder, lineage ({"train": {...}, "val": {...}} with the
    datasets' content hashes), epoch (0-based, the last completed one), global_step, and what the run
    recorded besides (features, monitor, train_config, ...).
    """
    ckpt = read_checkpoint(path, map_location)
    config, meta = checkpoint_info(ckpt, path)
    model = EMP(config)
    try:
        model.load_state_dict(model_state(ckpt, path))
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        raise InputError(f"{path}: the weights do not fit the model config ({' '.join(first[:2])[:200]})") from err
    model.to(map_location if isinstance(map_location, (str, torch.device)) else "cpu")
    model.eval()
    return model, config, meta


__all__ = [
    "check_plain",
    "emp_section",
    "save_model",
    "read_checkpoint",
    "checkpoint_info",
    "model_state",
    "load_model",
]
