"""The run configuration of `emp train` / `emp finetune`: every option, its checks, and its TOML form.

A run is described by one `TrainConfig`, a pydantic model: the types and bounds of each option are
declared on its field, and values from TOML files or the command line (strings) are coerced and checked
by pydantic. A bad value is one `ConfigError` line naming the option, its value and where it came from.
The config is resolved from the defaults, then a TOML file (``--config``), then command-line options,
and written to RUN_DIR/config.toml (with tomli-w), so a run can be repeated or resumed from its directory.

>>> cfg = resolve_config({"dataset": "fleet-train", "out": "runs/emp-m", "epochs": "5"})
>>> (Path("runs/emp-m") / CONFIG_TOML).write_text(to_toml(cfg))
"""

from __future__ import annotations

import math
import os
import re
import sys
from pathlib import Path
from typing import Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from emp_data.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

CONFIG_TOML = "config.toml"
PRECISIONS = ("32-true", "32", "16-mixed", "bf16-mixed", "bf16-true", "16-true", "64-true")
ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps")
DECODERS = ("mlp", "detr")  # emp_model.model.DECODERS (not imported: the config must not build torch)
# learning-rate schedules (emp_model/schedules.py): "epoch" = the published per-epoch warm-up + cosine,
# "step" = warm-up over a fraction of the steps, then cosine to min_lr at the run's last step
SCHEDULES = ("epoch", "step")
# validation metrics best.ckpt may follow (lower is better); AV2 ranks by brier-minFDE6
BEST_BY = ("minFDE6", "brier-minFDE6", "minFDE1", "minADE6", "MR6")
# mode-classification targets (emp_model/loss.py): "best-mode" = published one-hot of the winner mode,
# "soft-fde" = softmax(-FDE_k / cls_temperature) over the modes' final displacements
CLS_TARGETS = ("best-mode", "soft-fde")
# the published run: 60 epochs x 199,908 AV2 scenarios / batch 96 (what drop_path 0.2 was sized for)
PUBLISHED_STEPS = 60 * math.ceil(199_908 / 96)
# What a resumed run may change: how and where it runs, and how long; never what it computes.
RESUME_CHANGEABLE = frozenset(
    {"epochs", "max_steps", "num_workers", "threads", "accelerator", "devices", "num_nodes", "strategy", "progress",
     "log_samples", "limit_val_batches", "log_every_n_steps", "dataset", "val", "init_from", "keep_freed_memory"}
)
# the architecture: a fine-tuning run takes these from its checkpoint
ARCH_FIELDS = (
    "decoder", "dim", "encoder_depth", "num_heads", "mlp_ratio", "decoder_depth", "num_modes",
    "decoder_residual_from_input", "lane_bn_real_only", "normalized_time", "autocast_bf16", "residual_to_cv",
    "scores_see_modes", "cv_anchor_scales", "cv_anchor_lateral", "lane_anchors",
)
# what EMPConfig is built from: the architecture and what only shapes the start (regularisation, init)
MODEL_FIELDS = (*ARCH_FIELDS, "drop_path", "start_at_anchors")
# the architecture fields that hold no weights: the modes' priors, which a fine-tune may refit on its data
ANCHOR_FIELDS = ("cv_anchor_scales", "cv_anchor_lateral")
# Fine-tuning starts from trained weights: a shorter, gentler schedule than training from scratch, per
# step so that the warm-up is a warm-up (docs/training.md)
FINETUNE_DEFAULTS = {"lr": 1e-4, "epochs": 10, "warmup_epochs": 1, "schedule": "step", "warmup_fraction": 0.1}
Limit = int | float  # int = a number of batches, float = a fraction (as Lightning)


class TrainConfig(BaseModel):
    """Every option of a run. Defaults: the published EMP recipe (README command: batch 96, one GPU)."""

    model_config = ConfigDict(extra="forbid", coerce_numbers_to_str=True, frozen=False)

    # --- data ------------------------------------------------------------------------------------------
    dataset: str = ""  # normalized store: path or registered name
    val: str = ""  # validation store ("" = none; best.ckpt then follows the train loss)
    out: str = ""  # the run directory
    # --- model (EMPConfig; history/future steps come from the store) ------------------------------------
    decoder: str = "mlp"  # mlp = EMP-M, detr = EMP-D
    dim: int = Field(128, ge=1)
    encoder_depth: int = Field(4, ge=1)
    num_heads: int = Field(8, ge=1)
    mlp_ratio: float = Field(4.0, gt=0, allow_inf_nan=False)
    drop_path: float = Field(0.2, ge=0, lt=1)
    # scale drop_path by the run's steps / PUBLISHED_STEPS (at most 1): regularisation sized for the run
    scale_drop_path: bool = False
    decoder_depth: int = Field(3, ge=1)
    num_modes: int = Field(6, ge=6)  # the k = 6 metrics need 6 modes
    decoder_residual_from_input: bool = False
    lane_bn_real_only: bool = False
    normalized_time: bool = False
    autocast_bf16: bool = False
    residual_to_cv: bool = False  # decode offsets from constant velocity (docs/model.md, deviation options)
    scores_see_modes: bool = False  # mode scores see each mode's trajectory (docs/model.md, deviation options)
    # mode k decodes from constant velocity scaled by cv_anchor_scales[k] (needs residual_to_cv); () = none
    cv_anchor_scales: tuple[float, ...] = ()
    # mode k's anchor also turns by cv_anchor_lateral[k] x the extrapolation turned left (needs the scales)
    cv_anchor_lateral: tuple[float, ...] = ()
    # the anchors follow the lane ahead instead of the straight extrapolation (emp_model/lane_paths.py)
    lane_anchors: bool = False
    # the trajectory heads' output layers start at zero: an untrained model predicts its anchors (needs
    # residual_to_cv; initialisation only, so a fine-tune may set it)
    start_at_anchors: bool = False
    # fill cv_anchor_scales (and cv_anchor_lateral) from the training set at the start of the run, by
    # cv_anchor_fit (emp_model/anchors.py)
    fit_cv_anchors: bool = False
    # coverage: the six anchors (speed and turn) that bring the most training ends within reach (the
    # default); quantiles: six speeds at the mid-quantiles of the training set's speed change, no turn
    cv_anchor_fit: str = "coverage"
    # --- optimisation ----------------------------------------------------------------------------------
    epochs: int = Field(60, ge=1)
    max_steps: int = Field(-1, ge=-1)  # -1 = no limit; otherwise the run stops after this many steps
    batch_size: int = Field(96, ge=1)  # per process: the global batch is batch_size x devices x num_nodes
    val_batch_size: int = Field(0, ge=0)  # 0 = batch_size
    # batches of similar agent + lane counts (emp_model/samplers.py): less padding, same data per epoch;
    # off = the published uniformly random batches
    bucket_by_size: bool = False
    lr: float = Field(1e-3, gt=0, allow_inf_nan=False)
    # the trajectory heads (emp_model/optim.py) learn at lr x this; 1 = the published single rate
    trajectory_lr_scale: float = Field(1.0, gt=0, le=10, allow_inf_nan=False)
    min_lr: float = Field(1e-6, ge=0, allow_inf_nan=False)  # the published code decays to 1e-6 (paper: 1e-4)
    weight_decay: float = Field(1e-4, ge=0, allow_inf_nan=False)  # none on biases, norms, embeddings
    schedule: str = "epoch"
    warmup_epochs: int = Field(10, ge=0)  # schedule "epoch"
    warmup_fraction: float = Field(0.1, ge=0, lt=1)  # schedule "step": the warm-up's share of the steps
    grad_clip: float = Field(3.0, ge=0, allow_inf_nan=False)  # 0 = off
    grad_clip_algorithm: Literal["norm", "value"] = "norm"
    seed: int = 2333
    # exponential moving average of the weights, its decay growing to this (emp_model/weight_averaging.py);
    # 0 = off (published). With it, validation, best.ckpt and the final weights are the average
    ema_decay: float = Field(0.0, ge=0, lt=1)
    mask_missing_focal: bool = False  # loss deviation for gappy user logs (off = published)
    cls_target: str = "best-mode"
    cls_temperature: float = Field(1.0, gt=0, allow_inf_nan=False)  # metres, for cls_target "soft-fde"
    best_by: str = "minFDE6"  # the validation metric best.ckpt follows
    # --- fine-tuning -----------------------------------------------------------------------------------
    init_from: str = ""  # checkpoint to start from (emp finetune --from)
    freeze: str = ""  # "" or "encoders"
    # --- hardware --------------------------------------------------------------------------------------
    accelerator: str = "auto"  # auto | cpu | gpu
    devices: str = "auto"  # auto, a count ("2") or device ids ("0,1")
    num_nodes: int = Field(1, ge=1)
    strategy: str = "auto"  # auto = ddp for more than one process
    precision: str = "32-true"  # 32-true | bf16-mixed | 16-mixed | ...
    sync_batchnorm: bool = True  # published; CUDA only (torch's SyncBatchNorm has no CPU kernel)
    num_workers: int = Field(-1, ge=-1)  # DataLoader workers; -1 = 0 on CPU, min(6, cores per process - 1) on GPU
    threads: int = Field(0, ge=0)  # torch CPU threads per process; 0 = torch's default
    deterministic: bool = True  # torch deterministic algorithms (warn-only on GPU)
    # CPU: glibc keeps freed large blocks for reuse instead of unmapping them; without it every step
    # page-faults its activations back in (20-30 % of a CPU step, benchmarks/bench_train.py)
    keep_freed_memory: bool = True
    # --- run control -----------------------------------------------------------------------------------
    limit_train_batches: Limit = 1.0  # a fraction (float) or a number of batches (int) per epoch
    limit_val_batches: Limit = 1.0
    val_every_n_epochs: int = Field(1, ge=1)
    log_every_n_steps: int = Field(10, ge=1)
    progress: bool = True  # rich progress bar
    log_samples: bool = False  # write samples/rank<R>.csv (which rows each rank trained on)

    # --- field checks ----------------------------------------------------------------------------------
    @field_validator("decoder")
    @classmethod
    def _decoder(cls, v: str) -> str:
        return _choice(v, DECODERS, "unknown decoder; choose mlp or detr (mlp = EMP-M, detr = EMP-D)")

    @field_validator("schedule")
    @classmethod
    def _schedule(cls, v: str) -> str:
        return _choice(v, SCHEDULES, "choose epoch (published, per epoch) or step (per optimiser step)")

    @field_validator("cls_target")
    @classmethod
    def _cls_target(cls, v: str) -> str:
        return _choice(v, CLS_TARGETS, f"choose one of {', '.join(CLS_TARGETS)}")

    @field_validator("best_by")
    @classmethod
    def _best_by(cls, v: str) -> str:
        return _choice(v, BEST_BY, f"choose one of {', '.join(BEST_BY)}")

    @field_validator("precision")
    @classmethod
    def _precision(cls, v: str) -> str:
        return _choice(v, PRECISIONS, f"choose one of {', '.join(PRECISIONS)}")

    @field_validator("accelerator")
    @classmethod
    def _accelerator(cls, v: str) -> str:
        return _choice(v, ACCELERATORS, f"choose one of {', '.join(ACCELERATORS)}")

    @field_validator("freeze")
    @classmethod
    def _freeze(cls, v: str) -> str:
        return _choice(v, ("", "encoders"), "the only part that can be frozen is 'encoders'")

    @field_validator("cv_anchor_fit")
    @classmethod
    def _anchor_fit(cls, v: str) -> str:
        from emp_model.anchors import ANCHOR_FITS

        return _choice(v, ANCHOR_FITS, f"choose one of {', '.join(ANCHOR_FITS)}")

    @field_validator("cv_anchor_scales", "cv_anchor_lateral", mode="before")
    @classmethod
    def _scales(cls, v: Any) -> Any:
        if isinstance(v, str):  # --set cv_anchor_scales=0.7,0.9,1,1,1.1,1.3
            try:
                return tuple(float(t) for t in v.split(",") if t.strip())
            except ValueError as err:
                raise ValueError("give one number per mode, separated by commas, e.g. 0.7,0.9,1,1,1.1,1.3") from err
        return v

    @field_validator("devices", mode="before")
    @classmethod
    def _devices(cls, v: Any) -> Any:
        if isinstance(v, list):
            v = ",".join(str(d) for d in v)
        parse_devices(str(v))
        return v

    @field_validator("limit_train_batches", "limit_val_batches", mode="before")
    @classmethod
    def _limit(cls, v: Any) -> Any:
        if isinstance(v, bool):
            raise ValueError("not a number")
        if isinstance(v, str):
            text = v.strip()
            v = int(text) if text.isdigit() else float(text)
        if (isinstance(v, float) and not 0 < v <= 1) or (isinstance(v, int) and v < 1):
            raise ValueError("a fraction in (0, 1] or a number of batches >= 1")
        return v

    @model_validator(mode="after")
    def _together(self) -> TrainConfig:
        if self.dim % self.num_heads:
            raise ValueError(f"dim = {self.dim}: must be divisible by num_heads ({self.num_heads})")
        from emp_model.model import EMPConfig  # the model's own size bounds, before anything is built

        try:
            EMPConfig(**self.model_kwargs())
        except ValueError as err:
            raise ValueError(str(err).replace("EMPConfig.", "")) from None
        if self.fit_cv_anchors and not self.residual_to_cv:
            raise ValueError("fit_cv_anchors = True: anchors scale and turn the constant-velocity prior; set "
                             "residual_to_cv = true too")
        if self.freeze and not self.init_from:
            raise ValueError(f"freeze = {self.freeze!r}: freezing needs trained weights: use emp finetune --from "
                             "CHECKPOINT")
        return self

    # --- construction ----------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        """A checked config from option values (TOML values or strings); ConfigError naming the option."""
        return build_config({}, data, sources={k: source for k in data})

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump()

    def updated(self, **changes: Any) -> TrainConfig:
        """A copy with `changes`, checked again."""
        return TrainConfig.from_dict({**self.to_dict(), **changes}, "update")

    def validate(self) -> TrainConfig:  # type: ignore[override]
        """Every field was checked on construction; kept so that callers can say so. Returns self."""
        return self

    def model_kwargs(self) -> dict[str, Any]:
        """The EMPConfig options of this run (history/future steps come from the store)."""
        return {k: getattr(self, k) for k in MODEL_FIELDS}


def _choice(value: str, choices: tuple[str, ...], why: str) -> str:
    if value not in choices:
        raise ValueError(why)
    return value


def build_config(base: dict[str, Any], given: dict[str, Any], *, sources: dict[str, str]) -> TrainConfig:
    """TrainConfig from `base` updated with `given`; an error names the option, its value and its source."""
    unknown = sorted(set(given) - set(TrainConfig.model_fields))
    if unknown:
        where = sources.get(unknown[0], "config")
        raise ConfigError(f"{where}: unknown option(s) {', '.join(unknown)}; known: "
                          f"{', '.join(sorted(TrainConfig.model_fields))}")
    data = {**base, **given}
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        msg = str(first.get("msg", "")).removeprefix("Value error, ")
        if first.get("loc"):
            key = str(first["loc"][0])
            raise ConfigError(f"{sources.get(key, 'config')}: {key} = {data.get(key)!r}: {msg}") from None
        named = re.match(r"(\w+) = ", msg)  # a check of several options names the one it blames first
        where = sources.get(named.group(1)) if named else None
        raise ConfigError(f"{where}: {msg}" if where else msg) from None


def parse_devices(devices: str) -> int | str | list[int]:
    """Lightning's devices argument from the option: "auto", -1, a count or a list of ids."""
    text = str(devices).strip()
    if text == "auto" or text == "-1":
        return text if text == "auto" else -1
    try:
        if "," in text:
            return [int(t) for t in text.split(",") if t.strip()]
        n = int(text)
    except ValueError as err:
        raise ValueError("use auto, a count (2) or device ids (0,1)") from err
    if n < 1:
        raise ValueError("must be at least 1")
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


SECTIONS = {
    "data": ("dataset", "val", "out"),
    "model": MODEL_FIELDS + ("scale_drop_path", "fit_cv_anchors", "cv_anchor_fit"),
    "optimisation": ("epochs", "max_steps", "batch_size", "val_batch_size", "bucket_by_size", "lr",
                     "trajectory_lr_scale", "min_lr", "weight_decay", "schedule", "warmup_epochs",
                     "warmup_fraction", "grad_clip", "grad_clip_algorithm", "seed", "mask_missing_focal",
                     "ema_decay", "cls_target", "cls_temperature", "best_by"),
    "finetune": ("init_from", "freeze"),
    "hardware": ("accelerator", "devices", "num_nodes", "strategy", "precision", "sync_batchnorm", "num_workers",
                 "threads", "deterministic", "keep_freed_memory"),
    "run": ("limit_train_batches", "limit_val_batches", "val_every_n_epochs", "log_every_n_steps", "progress",
            "log_samples"),
}
assert sorted(k for keys in SECTIONS.values() for k in keys) == sorted(TrainConfig.model_fields), "SECTIONS"


def to_toml(config: TrainConfig) -> str:
    """The config as TOML, in sections (`load_toml` reads it back to the same TrainConfig)."""
    d = config.to_dict()
    body = tomli_w.dumps({section: {k: d[k] for k in keys} for section, keys in SECTIONS.items()})
    return "# emp train / emp finetune run configuration (resolved: defaults < --config file < options)\n\n" + body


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
    sources = {**{k: "defaults" for k in defaults or {}}, **{k: str(config_file) for k in from_file},
               **{k: "option" for k in given}}
    explicit = {**from_file, **given}
    if resume:
        out = explicit.get("out")
        if not out:
            raise ConfigError("--resume needs --out RUN_DIR (the run to continue)")
        saved_path = Path(out) / CONFIG_TOML
        if not saved_path.is_file():
            raise ConfigError(f"{out}: nothing to resume (no {CONFIG_TOML}); start the run without --resume")
        saved = TrainConfig.from_dict(load_toml(saved_path), str(saved_path))
        typed = build_config(saved.to_dict(), explicit, sources=sources)
        for key in explicit:
            old, new = getattr(saved, key), getattr(typed, key)
            if key not in RESUME_CHANGEABLE and new != old and key != "out":
                raise ConfigError(
                    f"{key} = {new!r} differs from the run's {saved_path} ({old!r}); a resumed run keeps what it "
                    f"computes (only {', '.join(sorted(RESUME_CHANGEABLE))} may change): start a new --out instead"
                )
        return typed.updated(out=saved.out)
    return build_config(dict(defaults or {}), explicit, sources=sources)
