"""Fine-tuning: a run that starts from a checkpoint's weights (`emp finetune --from CHECKPOINT`).

The architecture comes from the checkpoint (setting it is an error); rate and history must match the
dataset's; a different future horizon re-initialises the layers whose shape depends on it (the
trajectory heads' output layers) and says so. Drop path is regularisation, not architecture: it defaults
to the checkpoint's and may be set.

>>> cfg = finetune_config({"init_from": "base.ckpt", "dataset": "fleet-train", "out": "runs/ft"})
"""

from __future__ import annotations

import os
from typing import Any

from emp_data.errors import ConfigError, InputError
from emp_model.config import (
    ANCHOR_FIELDS,
    ARCH_FIELDS,
    FINETUNE_DEFAULTS,
    MODEL_FIELDS,
    TrainConfig,
    load_toml,
    resolve_config,
)
from emp_model.training_data import DatasetInfo


def initial_weights(config: TrainConfig, data: DatasetInfo) -> tuple[Any, dict[str, Any], list[str]]:
    """(the model to fine-tune, the base checkpoint's lineage entry, notes to print): the checkpoint's
    weights, checked against the dataset."""
    from emp_model.checkpoint import checkpoint_info, model_state, read_checkpoint
    from emp_model.model import EMP, EMPConfig

    path = config.init_from
    ckpt = read_checkpoint(path)
    base_cfg, meta = checkpoint_info(ckpt, path)
    check_finetune_compatible(path, base_cfg, meta, data)
    for k in ARCH_FIELDS:  # finetune_config copied these from the checkpoint; a hand-made config may not have
        if k in ANCHOR_FIELDS and config.fit_cv_anchors and base_cfg.cv_anchor_scales:
            continue  # anchors hold no weights: a fine-tune with fit_cv_anchors refits them on its own data
        if getattr(config, k) != getattr(base_cfg, k):
            raise ConfigError(
                f"{k} = {getattr(config, k)!r} differs from the checkpoint {path} ({getattr(base_cfg, k)!r}): the "
                "architecture comes from the checkpoint"
            )
    model = EMP(EMPConfig(**config.model_kwargs(), history_steps=data.history_steps, future_steps=data.future_steps))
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
    restarted = False
    if config.start_at_anchors and any(getattr(config, k) != getattr(base_cfg, k) for k in ANCHOR_FIELDS):
        # the checkpoint's offsets were learnt against its own anchors: on the refitted ones they would move
        # every mode by what other roads needed. Starting the trajectories at the new anchors keeps the
        # encoders and the scores, which is what the checkpoint knows that a run from scratch does not
        model.zero_trajectory_outputs()
        restarted = True
        notes.append("start_at_anchors: the anchors were refitted, so the trajectory heads' output layers start at "
                     "zero again (the fine-tune starts at its new anchors; encoders and scores are loaded)")
    base = {"checkpoint": str(path), "epoch": int(meta.get("epoch", -1)), "lineage": meta.get("lineage", {}),
            "reinitialised": reinit, "future_steps": int(base_cfg.future_steps),
            "trajectory_outputs_zeroed": restarted}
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
    """The fine-tuning config: FINETUNE_DEFAULTS and the checkpoint's model options, then the file and
    options; setting the architecture is an error."""
    if resume:
        return resolve_config(options, config_file, resume=True)
    from emp_model.checkpoint import checkpoint_info, read_checkpoint

    from_file = load_toml(config_file) if config_file else {}
    given = {**from_file, **{k: v for k, v in options.items() if v is not None}}
    src = given.get("init_from")
    if not src:
        raise ConfigError("emp finetune needs --from CHECKPOINT")
    cfg, meta = checkpoint_info(read_checkpoint(src), src)
    model_values = {k: getattr(cfg, k) for k in MODEL_FIELDS}
    # a training recipe may be passed on as it is: only a change of the architecture is an error. Each
    # given field is read beside the checkpoint's others, since some only hold together (lane_anchors
    # needs residual_to_cv)
    arch = sorted(k for k in ARCH_FIELDS if k in given and TrainConfig.from_dict(
        {**model_values, k: given[k]}, "option").to_dict()[k] != model_values[k])
    if arch:
        raise ConfigError(f"fine-tuning keeps the checkpoint's architecture: do not change {', '.join(arch)} "
                          f"(the checkpoint has {', '.join(f'{k} = {model_values[k]!r}' for k in arch)})")
    config = resolve_config(options, config_file, defaults={**FINETUNE_DEFAULTS, **model_values})
    configured = meta.get("train_config", {}).get("drop_path")
    if config.scale_drop_path and "drop_path" not in given and configured is not None:
        # the checkpoint's drop path is already scaled to its own run: scale the configured one, once
        config = config.updated(drop_path=float(configured))
    return config
