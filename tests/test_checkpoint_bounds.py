"""A checkpoint's config is data from a file: its sizes are checked before the model is built, and a
refused pickle says which global it refused (issue 19, item 12)."""

from __future__ import annotations

import os

import pytest
import torch

from emp_data.errors import ConfigError, InputError
from emp_model.checkpoint import load_model, read_checkpoint, save_model
from emp_model.config import resolve_config
from emp_model.model import EMP, EMPConfig

META = {"hz": 10.0, "history_steps": 16, "future_steps": 14, "decoder": "mlp", "lineage": {}, "epoch": 0}


@pytest.fixture(scope="module")
def bare(tmp_path_factory):
    model = EMP(EMPConfig(dim=32, encoder_depth=1, num_heads=2, history_steps=16, future_steps=14))
    return save_model(tmp_path_factory.mktemp("bounds") / "bare.ckpt", model, META)


@pytest.mark.parametrize(("edit", "expected"), [
    ({"dim": 4_000_000, "num_heads": 2}, "dim = 4000000 is outside the sane range"),  # the 480 GB case
    ({"encoder_depth": 10**7}, "encoder_depth = 10000000 is outside"),
    ({"future_steps": 10**9}, "future_steps = 1000000000 is outside"),
    ({"num_modes": 10**6}, "num_modes = 1000000 is outside"),
    ({"dim": 4096, "num_heads": 8, "encoder_depth": 64, "mlp_ratio": 32.0}, "M parameters"),
    ({"dim": 32.5}, "dim must be an integer"),
    ({"mlp_ratio": float("inf")}, "mlp_ratio = inf is outside"),
    ({"drop_path": True}, "drop_path = True is outside"),
])
def test_absurd_sizes_in_a_checkpoint_are_refused_before_anything_is_built(bare, tmp_path, edit, expected) -> None:
    ckpt = read_checkpoint(bare)
    ckpt["emp"]["model_config"].update(edit)
    path = tmp_path / "edited.ckpt"
    torch.save(ckpt, path)
    with pytest.raises(InputError) as err:
        load_model(path)
    message = str(err.value)
    assert str(path) in message and "bad model_config" in message and expected in message, message
    assert "\n" not in message


def test_a_training_config_gets_the_same_bounds() -> None:
    with pytest.raises(ConfigError, match=r"option: dim = 100000 is outside the sane range \[1, 4096\]"):
        resolve_config({"dim": 100_000})
    with pytest.raises(ConfigError, match="would build about"):
        resolve_config({"dim": 2048, "encoder_depth": 64, "mlp_ratio": 16})
    assert resolve_config({"dim": 256, "num_heads": 8}).dim == 256  # sane sizes stay fine


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo this must never run",))


@pytest.mark.parametrize(("payload", "global_name"), [
    (_RunsCode(), "posix.system" if os.name == "posix" else "nt.system"),  # blocked module: code execution
    (range(3), "range"),  # an unsupported global (torch names builtins without their module)
])
def test_a_refused_pickle_names_the_global(bare, tmp_path, payload, global_name) -> None:
    ckpt = read_checkpoint(bare)
    ckpt["extra"] = payload
    path = tmp_path / "foreign.ckpt"
    torch.save(ckpt, path)
    with pytest.raises(InputError) as err:
        load_model(path)
    message = str(err.value)
    assert message.startswith(f"{path}: refusing to load") and f"global {global_name}" in message, message
