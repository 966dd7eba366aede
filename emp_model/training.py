"""`emp train` / `emp finetune`: the run configuration and the functions that run Lightning.

A run is described by one `TrainConfig` (every option, published defaults). It is resolved from the
defaults, then a TOML file (``--config``), then command-line options, and written to RUN_DIR/config.toml,
so a run can always be repeated or resumed from its directory alone. RUN_DIR holds:

    config.toml              the resolved configuration
    lineage.json             the datasets (paths, content hashes, counts) and, for fine-tuning, the base
    checkpoints/last.ckpt    written at every epoch end (what --resume continues from)
    checkpoints/best.ckpt    best val_minFDE6 (train_loss when there is no validation set)
    metrics.csv              one row per epoch: lr, exact train loss means, val metrics, throughput
    steps.csv                one row per optimiser step: losses (mean over ranks), lr
    tensorboard/             when the tensorboard package is installed
    samples/rank<R>.csv      with log_samples: the dataset rows each rank trained on, per step

>>> from emp_model.training import TrainConfig, train
>>> train(TrainConfig(dataset="fleet-train-norm", val="fleet-val-norm", out="runs/emp-m", epochs=2))
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import sys
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from rich.console import Console

from emp_data.errors import ConfigError, InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

CONFIG_TOML = "config.toml"
LINEAGE_JSON = "lineage.json"
CHECKPOINT_DIR = "checkpoints"
PRECISIONS = ("32-true", "32", "16-mixed", "bf16-mixed", "bf16-true", "16-true", "64-true")
ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps")
FREEZE_CHOICES = ("", "encoders")
# What a resumed run may change: how and where it runs, and how long; never what it computes.
RESUME_CHANGEABLE = frozenset(
    {"epochs", "num_workers", "threads", "accelerator", "devices", "num_nodes", "strategy", "progress",
     "log_samples", "limit_val_batches", "log_every_n_steps", "dataset", "val", "init_from", "keep_freed_memory"}
)
MODEL_FIELDS = (
    "decoder", "dim", "encoder_depth", "num_heads", "mlp_ratio", "drop_path", "decoder_depth", "num_modes",
    "decoder_residual_from_input", "lane_bn_real_only", "normalized_time", "autocast_bf16",
)
# Fine-tuning starts from trained weights: a shorter, gentler schedule than training from scratch.
FINETUNE_DEFAULTS = {"lr": 1e-4, "epochs": 10, "warmup_epochs": 1}


@dataclass
class TrainConfig:
    """Every option of a run. Defaults: the published EMP recipe (README command: batch 96, one GPU)."""

    # --- data ------------------------------------------------------------------------------------------
    dataset: str = ""  # normalized store: path or registered name
    val: str = ""  # validation store ("" = none; best.ckpt then follows the train loss)
    out: str = ""  # the run directory
    # --- model (EMPConfig; history/future steps come from the store) ------------------------------------
    decoder: str = "mlp"  # mlp = EMP-M, detr = EMP-D
    dim: int = 128
    encoder_depth: int = 4
    num_heads: int = 8
    mlp_ratio: float = 4.0
    drop_path: float = 0.2
    decoder_depth: int = 3
    num_modes: int = 6
    decoder_residual_from_input: bool = False
    lane_bn_real_only: bool = False
    normalized_time: bool = False
    autocast_bf16: bool = False
    # --- optimisation ----------------------------------------------------------------------------------
    epochs: int = 60
    batch_size: int = 96  # per process: the global batch is batch_size x devices x num_nodes
    val_batch_size: int = 0  # 0 = batch_size
    # batches of similar agent + lane counts (emp_model/samplers.py): less padding, same data per epoch;
    # off = the published uniformly random batches
    bucket_by_size: bool = False
    lr: float = 1e-3
    min_lr: float = 1e-6  # the published code decays to 1e-6 (the paper says 1e-4)
    weight_decay: float = 1e-4  # none on biases, norms, embeddings
    warmup_epochs: int = 10
    grad_clip: float = 3.0  # 0 = off
    grad_clip_algorithm: str = "norm"
    seed: int = 2333
    # exponential moving average of the weights, its decay growing to this (emp_model/weight_averaging.py);
    # 0 = off (published).
    # With it, validation, best.ckpt and the final weights are the average; short runs at the published
    # lr 1e-3 then stop depending on where the last steps happened to land (docs/training.md)
    ema_decay: float = 0.0
    mask_missing_focal: bool = False  # loss deviation for gappy user logs (off = published)
    # --- fine-tuning -----------------------------------------------------------------------------------
    init_from: str = ""  # checkpoint to start from (emp finetune --from)
    freeze: str = ""  # "" or "encoders"
    # --- hardware --------------------------------------------------------------------------------------
    accelerator: str = "auto"  # auto | cpu | gpu
    devices: str = "auto"  # auto, a count ("2") or device ids ("0,1")
    num_nodes: int = 1
    strategy: str = "auto"  # auto = ddp for more than one process
    precision: str = "32-true"  # 32-true | bf16-mixed | 16-mixed | ...
    sync_batchnorm: bool = True  # published; CUDA only (torch's SyncBatchNorm has no CPU kernel)
    num_workers: int = -1  # DataLoader workers; -1 = 0 on CPU, min(6, cores per process - 1) on GPU
    threads: int = 0  # torch CPU threads per process; 0 = torch's default
    deterministic: bool = True  # torch deterministic algorithms (warn-only on GPU)
    # CPU: glibc keeps freed large blocks for reuse instead of unmapping them; without it every step
    # page-faults its activations back in (20-30 % of a CPU step, benchmarks/bench_train.py)
    keep_freed_memory: bool = True
    # --- run control -----------------------------------------------------------------------------------
    limit_train_batches: float = 1.0  # a fraction (float) or a number of batches (int) per epoch
    limit_val_batches: float = 1.0
    val_every_n_epochs: int = 1
    log_every_n_steps: int = 10
    progress: bool = True  # rich progress bar
    log_samples: bool = False  # write samples/rank<R>.csv (which rows each rank trained on)

    # --- construction and checks -------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        return replace(cls(), **coerce_options(data, source))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def validate(self) -> TrainConfig:
        """Raise ConfigError naming the option for any bad value; returns self."""
        from emp_model.model import DECODERS

        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"{name} = {getattr(self, name)!r}: {why}")

        if self.decoder not in DECODERS:
            raise bad("decoder", f"unknown decoder; choose {' or '.join(DECODERS)} (mlp = EMP-M, detr = EMP-D)")
        for name in ("dim", "encoder_depth", "num_heads", "decoder_depth", "num_modes", "epochs", "batch_size",
                     "num_nodes", "val_every_n_epochs", "log_every_n_steps"):
            if getattr(self, name) < 1:
                raise bad(name, "must be at least 1")
        if self.dim % self.num_heads:
            raise bad("dim", f"must be divisible by num_heads ({self.num_heads})")
        if self.num_modes < 6:
            raise bad("num_modes", "must be at least 6 (the k = 6 metrics need 6 modes)")
        for name in ("val_batch_size", "warmup_epochs", "threads"):
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
        if self.num_workers < -1:
            raise bad("num_workers", "must be >= 0 (or -1 for automatic)")
        for name in ("lr", "min_lr", "weight_decay", "grad_clip", "drop_path"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise bad(name, "must be a finite number >= 0")
        if self.lr <= 0:
            raise bad("lr", "must be > 0")
        if not 0 <= self.drop_path < 1:
            raise bad("drop_path", "must be in [0, 1)")
        if not 0 <= self.ema_decay < 1:
            raise bad("ema_decay", "must be in [0, 1) (0 = no weight averaging)")
        if self.grad_clip_algorithm not in ("norm", "value"):
            raise bad("grad_clip_algorithm", "choose norm or value")
        if self.precision not in PRECISIONS:
            raise bad("precision", f"choose one of {', '.join(PRECISIONS)}")
        if self.accelerator not in ACCELERATORS:
            raise bad("accelerator", f"choose one of {', '.join(ACCELERATORS)}")
        if self.freeze not in FREEZE_CHOICES:
            raise bad("freeze", "the only part that can be frozen is 'encoders'")
        if self.freeze and not self.init_from:
            raise bad("freeze", "freezing needs trained weights: use emp finetune --from CHECKPOINT")
        for name in ("limit_train_batches", "limit_val_batches"):
            v = getattr(self, name)
            if (isinstance(v, float) and not 0 < v <= 1) or (isinstance(v, int) and v < 1):
                raise bad(name, "a fraction in (0, 1] or a number of batches >= 1")
        parse_devices(self.devices)
        return self

    def model_config(self, history_steps: int, future_steps: int):
        from emp_model.model import EMPConfig

        return EMPConfig(**{k: getattr(self, k) for k in MODEL_FIELDS}, history_steps=history_steps,
                         future_steps=future_steps)


_FIELD_TYPES = {f.name: f.type for f in fields(TrainConfig)}


def coerce_options(data: dict[str, Any], source: str) -> dict[str, Any]:
    """Typed option values from TOML or command-line strings; unknown keys are a clear error."""
    unknown = sorted(set(data) - set(_FIELD_TYPES))
    if unknown:
        raise ConfigError(
            f"{source}: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(_FIELD_TYPES))}"
        )
    out: dict[str, Any] = {}
    for key, value in data.items():
        kind = _FIELD_TYPES[key]
        try:
            out[key] = _coerce(kind, key, value)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{source}: {key} = {value!r}: expected {kind} ({err})") from err
    return out


def _coerce(kind: str, key: str, value: Any) -> Any:
    if key.startswith("limit_"):  # int = number of batches, float = fraction (as Lightning)
        if isinstance(value, bool):
            raise TypeError("not a number")
        if isinstance(value, (int, float)):
            return value
        text = str(value).strip()
        return int(text) if text.isdigit() else float(text)
    if kind == "bool":
        if isinstance(value, bool):
            return value
        text = str(value).strip().lower()
        if text in ("true", "1", "yes", "on"):
            return True
        if text in ("false", "0", "no", "off"):
            return False
        raise ValueError("not a boolean")
    if kind == "int":
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise TypeError("not an integer")
        return int(value)
    if kind == "float":
        if isinstance(value, bool):
            raise TypeError("not a number")
        return float(value)
    if key == "devices" and isinstance(value, list):
        return ",".join(str(v) for v in value)
    return str(value)


def parse_devices(devices: str) -> int | str | list[int]:
    text = str(devices).strip()
    if text == "auto" or text == "-1":
        return text if text == "auto" else -1
    try:
        if "," in text:
            return [int(t) for t in text.split(",") if t.strip()]
        n = int(text)
    except ValueError as err:
        raise ConfigError(f"devices = {devices!r}: use auto, a count (2) or device ids (0,1)") from err
    if n < 1:
        raise ConfigError(f"devices = {devices!r}: must be at least 1")
    return n


# --- TOML -----------------------------------------------------------------------------------------------
def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Options from a TOML file: flat ``key = value`` lines (tables are merged in, so ``[model]`` headers
    for readability are fine)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such config file")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: not valid TOML ({err})") from err
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            for k, v in value.items():
                if isinstance(v, dict):
                    raise ConfigError(f"{p}: [{key}.{k}] nested tables are not options")
                flat[k] = v
        else:
            flat[key] = value
    return flat


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    return json.dumps(str(v), ensure_ascii=False)  # a TOML basic string


_SECTIONS = {
    "data": ("dataset", "val", "out"),
    "model": MODEL_FIELDS,
    "optimisation": ("epochs", "batch_size", "val_batch_size", "bucket_by_size", "lr", "min_lr", "weight_decay",
                     "warmup_epochs", "grad_clip", "grad_clip_algorithm", "seed", "mask_missing_focal", "ema_decay"),
    "finetune": ("init_from", "freeze"),
    "hardware": ("accelerator", "devices", "num_nodes", "strategy", "precision", "sync_batchnorm", "num_workers",
                 "threads", "deterministic", "keep_freed_memory"),
    "run": ("limit_train_batches", "limit_val_batches", "val_every_n_epochs", "log_every_n_steps", "progress",
            "log_samples"),
}


def to_toml(config: TrainConfig) -> str:
    """The config as TOML, in sections (`load_toml` reads it back to the same TrainConfig)."""
    d = config.to_dict()
    lines = ["# emp train / emp finetune run configuration (resolved: defaults < --config file < options)"]
    for section, keys in _SECTIONS.items():
        lines.append(f"\n[{section}]")
        lines += [f"{k} = {_toml_value(d[k])}" for k in keys]
    return "\n".join(lines) + "\n"


def resolve_config(
    options: dict[str, Any],
    config_file: str | os.PathLike | None = None,
    *,
    resume: bool = False,
    defaults: dict[str, Any] | None = None,
) -> TrainConfig:
    """defaults < `defaults` < config file < `options` (None values ignored). With `resume`, the base is
    RUN_DIR/config.toml of options["out"] and only RESUME_CHANGEABLE options may differ from it."""
    given = {k: v for k, v in options.items() if v is not None}
    from_file = load_toml(config_file) if config_file else {}
    explicit = {**coerce_options(from_file, str(config_file)), **coerce_options(given, "option")}
    if resume:
        out = explicit.get("out")
        if not out:
            raise ConfigError("--resume needs --out RUN_DIR (the run to continue)")
        saved_path = Path(out) / CONFIG_TOML
        if not saved_path.is_file():
            raise ConfigError(f"{out}: nothing to resume (no {CONFIG_TOML}); start the run without --resume")
        saved = TrainConfig.from_dict(load_toml(saved_path), str(saved_path))
        for key, value in explicit.items():
            old = getattr(saved, key)
            if key not in RESUME_CHANGEABLE and value != old and key != "out":
                raise ConfigError(
                    f"{key} = {value!r} differs from the run's {saved_path} ({old!r}); a resumed run keeps what it "
                    f"computes (only {', '.join(sorted(RESUME_CHANGEABLE))} may change): start a new --out instead"
                )
        return replace(saved, **{k: v for k, v in explicit.items() if k != "out"}).validate()
    base = TrainConfig.from_dict(defaults or {}, "defaults")
    return replace(base, **explicit).validate()


# --- datasets --------------------------------------------------------------------------------------------
@dataclass
class DatasetInfo:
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
    from emp_data.store import open_store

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


def _check_same_window(a: DatasetInfo, b: DatasetInfo) -> None:
    if (a.hz, a.history_steps, a.future_steps) != (b.hz, b.history_steps, b.future_steps):
        raise ConfigError(
            f"validation dataset {b.spec} has {b.history_steps}+{b.future_steps} steps at {b.hz:g} Hz but the "
            f"training dataset {a.spec} has {a.history_steps}+{a.future_steps} at {a.hz:g} Hz: window both alike"
        )


# --- ranks ----------------------------------------------------------------------------------------------
def launch_rank() -> int:
    """This process's global rank as set by torchrun or Lightning's launcher (0 when not launched)."""
    if "RANK" in os.environ:
        return int(os.environ["RANK"])
    node = int(os.environ.get("NODE_RANK", os.environ.get("GROUP_RANK", "0")) or 0)
    local = int(os.environ.get("LOCAL_RANK", "0") or 0)
    return 0 if node == 0 and local == 0 else 1 + local + node  # any non-zero value means "not rank 0"


# --- the run --------------------------------------------------------------------------------------------
RUN_FILES = (CONFIG_TOML, LINEAGE_JSON, CHECKPOINT_DIR, "metrics.csv", "steps.csv", "samples", "tensorboard")


@dataclass
class RunResult:
    run_dir: Path
    last: Path
    best: Path | None
    epochs: int  # epochs completed (0-based epoch of last.ckpt + 1)
    train: dict[str, float]
    val: dict[str, float]


def _prepare_run_dir(config: TrainConfig, *, resume: bool, overwrite: bool, rank: int) -> Path | None:
    """Make RUN_DIR ready; returns last.ckpt to resume from (or None)."""
    run = Path(config.out)
    if not config.out:
        raise ConfigError("no run directory given (--out RUN_DIR)")
    last = run / CHECKPOINT_DIR / "last.ckpt"
    if resume:
        return last if last.is_file() else None
    if rank == 0:
        busy = [name for name in RUN_FILES if (run / name).exists()]
        if busy and not overwrite:
            raise ConfigError(
                f"{run} already holds a run ({', '.join(busy)}): --resume to continue it, --overwrite to start "
                "over, or choose another --out"
            )
        for name in busy:
            p = run / name
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        run.mkdir(parents=True, exist_ok=True)
    return None


def _resolve_workers(config: TrainConfig, on_gpu: bool, procs: int) -> int:
    if config.num_workers >= 0:
        return config.num_workers
    if not on_gpu:
        return 0  # on CPU, workers compete with the model for the same cores
    return max(0, min(6, (os.cpu_count() or 1) // max(procs, 1) - 1))


def _world(config: TrainConfig, accelerator: str) -> int:
    devices = parse_devices(config.devices)
    if isinstance(devices, list):
        n = len(devices)
    elif devices == "auto" or devices == -1:
        if accelerator == "cpu":
            n = 1
        else:
            import torch

            n = max(torch.cuda.device_count(), 1)
    else:
        n = int(devices)
    return n * config.num_nodes


def _accelerator(config: TrainConfig) -> str:
    if config.accelerator != "auto":
        return config.accelerator
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


def fit(config: TrainConfig, *, resume: bool = False, overwrite: bool = False,
        console: Console | None = None) -> RunResult:
    """Train (or fine-tune, when config.init_from is set) as `config` says; see the module doc."""
    import lightning.pytorch as pl
    import torch
    from lightning.pytorch.callbacks import ModelCheckpoint

    from emp_model.datamodule import EMPDataModule
    from emp_model.features import FeatureConfig
    from emp_model.lightning_module import EMPModule
    from emp_model.run_log import (
        METRICS_CSV,
        SAMPLES_DIR,
        STEPS_CSV,
        EpochProgressBar,
        LastCheckpoint,
        RunLog,
        truncate_from_epoch,
    )

    config.validate()
    console = console or Console()
    rank = launch_rank()
    def say(*args: Any, **kwargs: Any) -> None:
        if rank == 0:
            console.print(*args, soft_wrap=True, **kwargs)

    run = Path(config.out)
    train_info = inspect_dataset(config.dataset, "training")
    val_info = inspect_dataset(config.val, "validation") if config.val else None
    if val_info is not None:
        _check_same_window(train_info, val_info)
    ckpt_path = _prepare_run_dir(config, resume=resume, overwrite=overwrite, rank=rank)

    lineage: dict[str, Any] = {"train": train_info.lineage(), "val": val_info.lineage() if val_info else {}}
    if resume and (run / LINEAGE_JSON).is_file():
        _check_lineage(run / LINEAGE_JSON, lineage)
        lineage = json.loads((run / LINEAGE_JSON).read_text())

    if config.threads > 0:
        torch.set_num_threads(config.threads)
    pl.seed_everything(config.seed, workers=True, verbose=False)

    future = train_info.future_steps
    model = None
    notes: list[str] = []
    if config.init_from and ckpt_path is None:  # fine-tuning: start from the base weights
        model, base, notes = initial_weights(config, train_info)
        lineage["init_from"] = base
    elif config.init_from and "init_from" not in lineage:
        lineage["init_from"] = {"checkpoint": config.init_from}
    model_cfg = config.model_config(train_info.history_steps, future)
    features = FeatureConfig()
    meta = {
        "hz": train_info.hz,
        "history_steps": train_info.history_steps,
        "future_steps": future,
        "decoder": config.decoder,
        "lineage": lineage,
        "features": {"lane_points": features.lane_points, "lane_box_m": features.lane_box_m,
                     "unsupervised_types": [int(t) for t in features.unsupervised_types]},
        "monitor": "val_minFDE6" if val_info else "train_loss",
        "train_config": config.to_dict(),
    }
    module = EMPModule(
        model_cfg, meta=meta, lr=config.lr, min_lr=config.min_lr, weight_decay=config.weight_decay,
        warmup_epochs=config.warmup_epochs, epochs=config.epochs, seed=config.seed,
        mask_missing_focal=config.mask_missing_focal, freeze=(config.freeze,) if config.freeze else (), model=model,
    )

    accelerator = _accelerator(config)
    on_gpu = accelerator in ("gpu", "cuda")
    if config.keep_freed_memory and not on_gpu:
        from emp_model.cpu import keep_freed_memory

        keep_freed_memory()  # process-wide, before the first step; on GPU CUDA's own allocator does this
    world = _world(config, accelerator)
    strategy = config.strategy
    if strategy == "auto" and world > 1:
        strategy = "ddp"
    data = EMPDataModule(
        train_info.store, val_info.store if val_info else None,
        batch_size=config.batch_size, val_batch_size=config.val_batch_size or None,
        num_workers=_resolve_workers(config, on_gpu, world // config.num_nodes), seed=config.seed,
        bucket_by_size=config.bucket_by_size,
    )

    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        (run / CONFIG_TOML).write_text(to_toml(config), encoding="utf-8")
        (run / LINEAGE_JSON).write_text(json.dumps(lineage, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        start_epoch = _checkpoint_epoch(ckpt_path) + 1 if ckpt_path else 0
        # drop the rows of the epochs this run redoes (written before a kill, after the last checkpoint)
        for path in [run / METRICS_CSV, run / STEPS_CSV, *sorted((run / SAMPLES_DIR).glob("rank*.csv"))]:
            truncate_from_epoch(path, start_epoch)
        for note in notes:
            say(note, highlight=False)
        kind = "EMP-M" if config.decoder == "mlp" else "EMP-D"
        action = f"resuming from {ckpt_path} (epoch {start_epoch + 1})" if ckpt_path else (
            "fine-tuning" if config.init_from else "training")
        say(
            f"{action} {kind} ({module.model.num_parameters() / 1e6:.2f} M parameters) on {config.dataset}: "
            f"{train_info.scenes:,} scenarios, {train_info.history_steps}+{future} steps at {train_info.hz:g} Hz"
            + (f"; val {config.val}: {val_info.scenes:,}" if val_info else "; no validation set")
            + f"; batch {config.batch_size} x {world} process(es), {config.epochs} epochs, {accelerator}"
            + f"; run dir {run}",
            highlight=False,
        )
    if resume and ckpt_path is None:
        say(f"{run}: no checkpoints/last.ckpt yet: starting from epoch 1 with the saved config", highlight=False)

    ckpt_dir = run / CHECKPOINT_DIR
    best_cb = ModelCheckpoint(
        dirpath=ckpt_dir, filename="best", monitor=meta["monitor"], mode="min", save_top_k=1,
        save_last=False, enable_version_counter=False, save_on_train_epoch_end=True, auto_insert_metric_name=False,
        every_n_epochs=config.val_every_n_epochs if val_info else 1,
    )
    callbacks: list[Any] = [RunLog(run, log_samples=config.log_samples, epochs=config.epochs, console=console),
                            best_cb, LastCheckpoint(ckpt_dir / "last.ckpt")]
    if config.ema_decay > 0:
        from emp_model.weight_averaging import GrowingDecayEMA

        # updated after every optimiser step; validation and every checkpoint's state_dict hold the
        # average, the trained weights ride along for --resume (emp_model/weight_averaging.py)
        callbacks.append(GrowingDecayEMA(config.ema_decay))
    if config.progress:
        callbacks.append(EpochProgressBar(leave=False))
    logger: Any = False
    if importlib.util.find_spec("tensorboard") is not None:
        from lightning.pytorch.loggers import TensorBoardLogger

        logger = TensorBoardLogger(save_dir=str(run), name="tensorboard", version="")
    deterministic: bool | str = ("warn" if on_gpu else True) if config.deterministic else False
    trainer = pl.Trainer(
        default_root_dir=str(run), max_epochs=config.epochs, accelerator=accelerator,
        devices=parse_devices(config.devices), num_nodes=config.num_nodes, strategy=strategy,
        precision=config.precision, gradient_clip_val=config.grad_clip or None,
        gradient_clip_algorithm=config.grad_clip_algorithm, deterministic=deterministic, callbacks=callbacks,
        logger=logger, enable_progress_bar=config.progress, enable_model_summary=False, num_sanity_val_steps=0,
        limit_train_batches=config.limit_train_batches,
        limit_val_batches=config.limit_val_batches if val_info else 0,
        check_val_every_n_epoch=config.val_every_n_epochs, log_every_n_steps=config.log_every_n_steps,
        use_distributed_sampler=False, sync_batchnorm=bool(config.sync_batchnorm and world > 1 and on_gpu),
    )
    with warnings.catch_warnings():
        if config.freeze:  # frozen encoders are in eval mode on purpose
            warnings.filterwarnings("ignore", message=r".*module\(s\) in eval mode.*")
        trainer.fit(module, datamodule=data, ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)

    last = ckpt_dir / "last.ckpt"
    best = Path(best_cb.best_model_path) if best_cb.best_model_path else None
    if rank == 0 and trainer.is_global_zero:
        score = best_cb.best_model_score
        if best is not None and score is not None:
            say(f"best {meta['monitor']} {float(score):.4f}: {best}; last: {last}", highlight=False)
    return RunResult(run, last, best, int(trainer.current_epoch), dict(module.train_epoch), dict(module.val_epoch))


def _checkpoint_epoch(path: Path) -> int:
    from emp_model.checkpoint import checkpoint_info, read_checkpoint

    _, meta = checkpoint_info(read_checkpoint(path), path)
    return int(meta["epoch"])


def _check_lineage(path: Path, now: dict[str, Any]) -> None:
    before = json.loads(path.read_text())
    for role in ("train", "val"):
        old = before.get(role, {}).get("content_hashes", [])
        new = now.get(role, {}).get("content_hashes", [])
        if old != new:
            raise ConfigError(
                f"the {role} dataset changed since the run started ({path}: content hashes {old} -> {new}); "
                "resuming would not continue the same run: start a new --out"
            )


# --- fine-tuning ------------------------------------------------------------------------------------------
def initial_weights(config: TrainConfig, data: DatasetInfo) -> tuple[Any, dict[str, Any], list[str]]:
    """The model to fine-tune: the checkpoint's weights, checked against the dataset. A different future
    horizon re-initialises the layers whose shape depends on it (the trajectory heads' output layers)."""
    from emp_model.checkpoint import checkpoint_info, model_state, read_checkpoint
    from emp_model.model import EMP

    path = config.init_from
    ckpt = read_checkpoint(path)
    base_cfg, meta = checkpoint_info(ckpt, path)
    check_finetune_compatible(path, base_cfg, meta, data)
    for k in MODEL_FIELDS:  # finetune_config copied these from the checkpoint; a hand-made config may not have
        if getattr(config, k) != getattr(base_cfg, k):
            raise ConfigError(
                f"{k} = {getattr(config, k)!r} differs from the checkpoint {path} ({getattr(base_cfg, k)!r}): the "
                "architecture comes from the checkpoint"
            )
    model = EMP(config.model_config(data.history_steps, data.future_steps))
    state = model_state(ckpt, path)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise InputError(f"{path}: weights do not match the EMP architecture (missing {missing[:3]}, unexpected "
                         f"{unexpected[:3]})")
    reinit = sorted(k for k in own if own[k].shape != state[k].shape)
    keep = {k: v for k, v in state.items() if k not in reinit}
    model.load_state_dict({**own, **keep})
    notes = []
    if reinit:
        layers = sorted({k.rsplit(".", 1)[0] for k in reinit})
        notes.append(
            f"future horizon differs: {path} predicts {base_cfg.future_steps} steps, {data.spec} has "
            f"{data.future_steps}: re-initialising the output heads ({', '.join(layers)}); everything else is "
            "loaded from the checkpoint"
        )
    base = {"checkpoint": str(path), "epoch": int(meta.get("epoch", -1)), "lineage": meta.get("lineage", {}),
            "reinitialised": reinit, "future_steps": int(base_cfg.future_steps)}
    return model, base, notes


def check_finetune_compatible(path: str, cfg: Any, meta: dict[str, Any], data: DatasetInfo) -> None:
    """Rate and history must match the checkpoint's (clear errors); the future horizon may differ."""
    hz = float(meta["hz"])
    if abs(hz - data.hz) > 1e-9:
        raise ConfigError(
            f"{path} was trained at {hz:g} Hz but {data.spec} is at {data.hz:g} Hz: re-window the dataset at the "
            f"checkpoint's rate (emp window ... --hz {hz:g}) and normalize it again"
        )
    if int(cfg.history_steps) != data.history_steps:
        raise ConfigError(
            f"{path} was trained on {cfg.history_steps} history steps ({cfg.history_steps / hz:g} s at {hz:g} Hz) but "
            f"{data.spec} has {data.history_steps}: re-window the dataset with `emp window --history "
            f"{cfg.history_steps / hz:g}` and normalize it again"
        )
    from emp_model.features import FeatureConfig

    feats = meta.get("features")
    ours = FeatureConfig()
    if feats and (int(feats.get("lane_points", ours.lane_points)) != ours.lane_points
                  or float(feats.get("lane_box_m", ours.lane_box_m)) != ours.lane_box_m):
        raise ConfigError(f"{path} was trained with lane features {feats}; this toolkit builds "
                          f"lane_points={ours.lane_points}, lane_box_m={ours.lane_box_m}")


def finetune_config(options: dict[str, Any], config_file: str | os.PathLike | None = None, *,
                    resume: bool = False) -> TrainConfig:
    """The fine-tuning config: FINETUNE_DEFAULTS, then the file and options; the architecture is the
    checkpoint's (setting it is an error)."""
    if resume:
        return resolve_config(options, config_file, resume=True)
    from emp_model.checkpoint import checkpoint_info, read_checkpoint

    from_file = load_toml(config_file) if config_file else {}
    given = {**from_file, **{k: v for k, v in options.items() if v is not None}}
    arch = sorted(k for k in MODEL_FIELDS if k in given)
    if arch:
        raise ConfigError(f"fine-tuning keeps the checkpoint's architecture: do not set {', '.join(arch)}")
    src = given.get("init_from")
    if not src:
        raise ConfigError("emp finetune needs --from CHECKPOINT")
    cfg, _ = checkpoint_info(read_checkpoint(src), src)
    arch_values = {k: getattr(cfg, k) for k in MODEL_FIELDS}
    return resolve_config(options, config_file, defaults={**FINETUNE_DEFAULTS, **arch_values})


def train(config: TrainConfig, *, resume: bool = False, overwrite: bool = False,
          console: Console | None = None) -> RunResult:
    """Train EMP from scratch (`emp train`)."""
    if config.init_from:
        raise ConfigError("init_from is set: use finetune() / emp finetune to start from a checkpoint")
    return fit(config, resume=resume, overwrite=overwrite, console=console)


def finetune(config: TrainConfig, *, resume: bool = False, overwrite: bool = False,
             console: Console | None = None) -> RunResult:
    """Fine-tune EMP from config.init_from (`emp finetune`)."""
    if not config.init_from:
        raise ConfigError("finetune needs init_from (emp finetune --from CHECKPOINT)")
    return fit(config, resume=resume, overwrite=overwrite, console=console)
