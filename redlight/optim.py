"""AdamW parameter groups and the warmup-hold-cosine schedule."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

DECAYED_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)
"""Only the weight matrices of these layers (LoRA's A and B are Linear too) get weight decay; embedding
tables, norms, biases and learned tokens or positions get none."""


@dataclass
class OptimConfig:
    """Optimizer and schedule.

    Attributes:
        lr: base learning rate at ``reference_batch_size``.
        reference_batch_size: global batch size at which ``lr`` applies.
        lr_scaling: how the LR follows the global batch B (= per-device batch x devices x nodes x
            accumulation): ``linear`` lr·B/ref, ``sqrt`` lr·sqrt(B/ref), or ``none``.
        weight_decay: AdamW decay of the weights of Linear and convolution layers; embedding tables, norms,
            biases and learned tokens get none.
        betas: AdamW betas.
        lr_multipliers: per-module LR factors by parameter-name prefix on module boundaries (``vla.vision``
            covers ``vla.vision.tower...``); the longest matching prefix wins. Empty by default: the tiny
            towers are random and train at the full rate; ``model/paper.yaml`` slows its pretrained vision
            tower to 0.1.
        warmup_steps: linear warmup from 0.
        hold_steps: then constant.
        min_lr_ratio: cosine decay over the remaining steps down to this fraction of the peak.
    """

    lr: float = 1e-3
    reference_batch_size: int = 32
    lr_scaling: Literal["linear", "sqrt", "none"] = "linear"
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.95)
    lr_multipliers: dict[str, float] = field(default_factory=dict)
    warmup_steps: int = 20
    hold_steps: int = 0
    min_lr_ratio: float = 0.1


def scaled_lr(cfg: OptimConfig, global_batch_size: int) -> float:
    """The peak LR for a global batch size, by ``cfg.lr_scaling``."""
    ratio = global_batch_size / cfg.reference_batch_size
    if cfg.lr_scaling == "linear":
        return cfg.lr * ratio
    if cfg.lr_scaling == "sqrt":
        return cfg.lr * math.sqrt(ratio)
    return cfg.lr


def decayed_parameter_ids(module: nn.Module) -> set[int]:
    """ids of the parameters that get weight decay: the ``weight`` of every ``DECAYED_MODULES`` layer."""
    return {id(m.weight) for m in module.modules()
            if isinstance(m, DECAYED_MODULES) and isinstance(getattr(m, "weight", None), nn.Parameter)}


def lr_multiplier(name: str, multipliers: dict[str, float]) -> float:
    """The factor of the longest prefix (on a module boundary) of ``name`` in ``multipliers``; 1 if none."""
    matches = [p for p in multipliers if name == p or name.startswith(p.rstrip(".") + ".")]
    return float(multipliers[max(matches, key=len)]) if matches else 1.0


def parameter_groups(module: nn.Module, cfg: OptimConfig, peak_lr: float) -> list[dict]:
    """AdamW groups keyed by (LR multiplier, decay). Frozen parameters are left out."""
    decayed = decayed_parameter_ids(module)
    groups: dict[tuple[float, bool], list] = {}
    for name, param in module.named_parameters():
        if not param.requires_grad:
            continue
        mult = lr_multiplier(name, cfg.lr_multipliers)
        groups.setdefault((mult, id(param) not in decayed), []).append(param)
    return [
        {"params": params, "lr": peak_lr * mult, "weight_decay": 0.0 if no_decay else cfg.weight_decay,
         "lr_multiplier": mult}
        for (mult, no_decay), params in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1]))
    ]


def warmup_hold_cosine(step: int, total_steps: int, cfg: OptimConfig) -> float:
    """LR factor at ``step``: linear warmup, hold, cosine decay to ``min_lr_ratio`` at ``total_steps``."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    step -= cfg.warmup_steps
    if step < cfg.hold_steps:
        return 1.0
    step -= cfg.hold_steps
    decay = max(1, total_steps - cfg.warmup_steps - cfg.hold_steps)
    progress = min(1.0, step / decay)
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_optimizer(module: nn.Module, cfg: OptimConfig, global_batch_size: int, total_steps: int):
    """AdamW plus a per-step LambdaLR, in Lightning's ``configure_optimizers`` format."""
    peak = scaled_lr(cfg, global_batch_size)
    optimizer = torch.optim.AdamW(parameter_groups(module, cfg, peak), lr=peak, betas=cfg.betas)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: warmup_hold_cosine(step, total_steps, cfg)
    )
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
