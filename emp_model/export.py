"""ONNX export of EMP with dynamic batch, agent and lane counts.

The graph takes the model's tensors of the batch contract by name (``INPUT_NAMES``) and returns
``y_hat`` [B,K,F,2], ``pi`` [B,K] (logits) and ``y_hat_others`` [B,N-1,F,2]. The key padding masks are
computed inside the graph from the point masks (``x_key_padding_mask = x_padding_mask.all(-1)``, the
same for lanes), so they can never disagree with them. H, F, the lane point count and K are fixed;
the lane count must be at least 1 (`collate` gives a lane-less batch one all-masked lane).

The training model encodes only observed agents and real lanes through data-dependent indexing; for the
exported graph the model runs in its export mode (`EMP.export_mode`, emp_model/model.py): every row is
encoded, padded rows are zeroed and every attention mask is materialised with all-masked rows emptied,
so padded agents never produce NaN. Tracing uses the TorchScript exporter (``dynamo=False``, opset 17).
The file's metadata records hz, history/future steps, modes, decoder and the input names.
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from emp_data.errors import ConfigError
from emp_model.model import EMP

INPUT_NAMES = (
    "x",
    "x_velocity_diff",
    "x_padding_mask",
    "x_attr",
    "x_centers",
    "x_angles",
    "lane_positions",
    "lane_centers",
    "lane_angles",
    "lane_padding_mask",
)
OUTPUT_NAMES = ("y_hat", "pi", "y_hat_others")
AGENT_INPUTS = INPUT_NAMES[:6]
DEFAULT_OPSET = 17


def dynamic_axes() -> dict[str, dict[int, str]]:
    """Batch, agent and lane dimensions of every input and output."""
    axes = {name: {0: "batch", 1: "agents"} for name in AGENT_INPUTS}
    axes.update({name: {0: "batch", 1: "lanes"} for name in INPUT_NAMES[6:]})
    axes.update({"y_hat": {0: "batch"}, "pi": {0: "batch"}, "y_hat_others": {0: "batch", 1: "other_agents"}})
    return axes


class ExportGraph(nn.Module):
    """EMP as a function of positional tensors (what ONNX needs), in export mode."""

    def __init__(self, model: EMP) -> None:
        super().__init__()
        self.model = model

    def forward(self, *inputs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        batch = dict(zip(INPUT_NAMES, inputs, strict=True))
        batch["x_key_padding_mask"] = batch["x_padding_mask"].all(-1)
        batch["lane_key_padding_mask"] = batch["lane_padding_mask"].all(-1)
        out = self.model._forward(batch)  # fp32: the bf16 autocast option is for training throughput only
        return out["y_hat"], out["pi"], out["y_hat_others"]


@contextlib.contextmanager
def export_mode(model: EMP) -> Iterator[EMP]:
    """The model in eval and export mode for the duration of the block (restored afterwards)."""
    was_training, was_export = model.training, model.export_mode
    model.eval()
    model.export_mode = True
    try:
        yield model
    finally:
        model.export_mode = was_export
        model.train(was_training)


def graph_inputs(batch: dict) -> tuple[Tensor, ...]:
    """The ONNX inputs of a collated batch, in INPUT_NAMES order (x_attr as int64, masks as bool)."""
    missing = [n for n in INPUT_NAMES if n not in batch]
    if missing:
        raise ConfigError(f"the batch lacks the model inputs {', '.join(missing)}")
    out = []
    for name in INPUT_NAMES:
        t = batch[name]
        if name == "x_attr":
            t = t.long()
        elif name.endswith("padding_mask"):
            t = t.bool()
        else:
            t = t.float()
        out.append(t.cpu().contiguous())
    return tuple(out)


def numpy_inputs(batch: dict) -> dict[str, np.ndarray]:
    """{input name: array} for onnxruntime."""
    return {n: t.numpy() for n, t in zip(INPUT_NAMES, graph_inputs(batch), strict=True)}


def export_onnx(
    model: EMP,
    path: str | os.PathLike,
    sample: dict,
    *,
    opset: int = DEFAULT_OPSET,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write `model` as ONNX to `path` (atomically), traced on the collated batch `sample`.

    Any sample works (its sizes are not baked in); one with batch padding exercises the masks.
    """
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    cpu_model = model.cpu()
    try:
        # grad mode on: layers.py uses oneDNN fused kernels (not ONNX ops) only under no_grad. The tracer
        # warns about Python branches on the lane count (`if m`, `if lanes.shape[1]`); they only
        # distinguish M = 0, which never reaches the graph (collate pads a lane-less batch to M = 1).
        with export_mode(cpu_model), torch.enable_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.onnx")
            warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
            torch.onnx.export(
                ExportGraph(cpu_model),
                graph_inputs(sample),
                str(tmp),
                dynamo=False,
                opset_version=opset,
                input_names=list(INPUT_NAMES),
                output_names=list(OUTPUT_NAMES),
                dynamic_axes=dynamic_axes(),
                do_constant_folding=True,
            )
        proto = onnx.load(str(tmp))
        onnx.checker.check_model(proto)
        info = {
            "hz": None,
            **(meta or {}),
            "history_steps": model.cfg.history_steps,
            "future_steps": model.cfg.future_steps,
            "num_modes": model.cfg.num_modes,
            "decoder": model.cfg.decoder,
            "inputs": list(INPUT_NAMES),
            "outputs": list(OUTPUT_NAMES),
        }
        for key, value in info.items():
            entry = proto.metadata_props.add()
            entry.key = f"emp.{key}"
            entry.value = json.dumps(value)
        proto.producer_name = "emp-toolkit"
        onnx.save(proto, str(tmp))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def onnx_session(path: str | os.PathLike):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # no warnings about unused initialisers on every load
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def run_onnx(session_or_path: Any, batch: dict) -> dict[str, np.ndarray]:
    """Run the exported graph on a collated batch: {y_hat, pi, y_hat_others} as numpy."""
    session = onnx_session(session_or_path) if isinstance(session_or_path, (str, os.PathLike)) else session_or_path
    return dict(zip(OUTPUT_NAMES, session.run(list(OUTPUT_NAMES), numpy_inputs(batch)), strict=True))


def max_differences(model: EMP, session_or_path: Any, batches: Sequence[dict]) -> dict[str, float]:
    """Largest |ONNX - PyTorch| per output over `batches` (the PyTorch training path, eval mode)."""
    model = model.cpu().eval()
    worst = dict.fromkeys(OUTPUT_NAMES, 0.0)
    session = onnx_session(session_or_path) if isinstance(session_or_path, (str, os.PathLike)) else session_or_path
    for batch in batches:
        got = run_onnx(session, batch)
        with torch.no_grad():
            want = model(batch)
        for name in OUTPUT_NAMES:
            if got[name].shape != tuple(want[name].shape):
                raise ConfigError(f"ONNX output {name} has shape {got[name].shape}, PyTorch {tuple(want[name].shape)}")
            if not np.isfinite(got[name]).all():
                worst[name] = float("inf")
            elif got[name].size:
                worst[name] = max(worst[name], float(np.abs(got[name] - want[name].numpy()).max()))
    return worst


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The emp.* metadata of an exported file."""
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    return {p.key[4:]: json.loads(p.value) for p in proto.metadata_props if p.key.startswith("emp.")}
