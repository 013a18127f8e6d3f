"""Behavioral reweighting (BR): the configuration, which triggers fire, the composite per-sample weight,
and the scale-preserving masked mean ``weighted_masked_mean`` that applies it.

The weighters themselves (DCCL, ACCL, rule, lateral) and their registry live in ``redlight.weighters``.
They are looked up by the names listed in ``ReweightingConfig.weighters``; a new one plugs in with
``register_weighter`` (declaring any batch fields it reads) and never touches the loss.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
from torch import Tensor

from redlight.errors import ConfigKeyError
from redlight.weighters import (  # noqa: F401 (re-exported: the public names of BR live here too)
    WEIGHTERS,
    ACCLConfig,
    DCCLConfig,
    LateralConfig,
    RuleConfig,
    Weighter,
    register_weighter,
)


@dataclass
class ReweightingConfig:
    """Behavioral reweighting.

    Attributes:
        weighters: names of the registered weighters to apply; empty turns BR off (all weights 1).
        w_max: the product of the weighters' factors is clipped to [1, w_max] (paper: 15).
        dccl: the deceleration weighter's thresholds and weights.
        accl: the acceleration weighter's thresholds and weights.
        rule: the rule-conditioned weighter's (reads ``tl_state`` and the stop line from the batch).
        lateral: the lateral weighter's (reads ``route`` from the batch).
        extra: keyword arguments for weighters registered outside this module, by weighter name.
    """

    weighters: list[str] = field(default_factory=lambda: ["dccl", "accl"])
    w_max: float = 15.0
    dccl: DCCLConfig = field(default_factory=DCCLConfig)
    accl: ACCLConfig = field(default_factory=ACCLConfig)
    rule: RuleConfig = field(default_factory=RuleConfig)
    lateral: LateralConfig = field(default_factory=LateralConfig)
    extra: dict[str, dict[str, float]] = field(default_factory=dict)


def _evaluate(future_delta, future_mask, v0, config, names, fields):
    out = {}
    for name in names:
        if name not in WEIGHTERS:
            raise ConfigKeyError(
                f"reweighting.weighters: unknown weighter {name!r}; registered: {sorted(WEIGHTERS)}"
            )
        entry = WEIGHTERS[name]
        kwargs = {}
        for key in entry.reads:
            if fields is None or key not in fields:
                raise ConfigKeyError(f"reweighting.weighters: weighter {name!r} reads the batch field {key!r}, "
                               "which this batch does not have")
            kwargs[key] = fields[key]
        out[name] = entry.fn(future_delta, future_mask.bool(), v0, config, **kwargs)
    return out


def trigger_masks(
    future_delta: Tensor,
    future_mask: Tensor,
    v0: Tensor,
    config: ReweightingConfig | None = None,
    weighters: list[str] | None = None,
    fields: Mapping[str, Tensor] | None = None,
) -> dict[str, Tensor]:
    """Which triggers fire on each sample.

    Args:
        future_delta: (B, T, 2) expert displacements in metres.
        future_mask: (B, T) bool valid steps.
        v0: (B,) current speed in m/s.
        config: thresholds; defaults to the paper's.
        weighters: which weighters to evaluate; a named weighter whose declared fields are missing from
            ``fields`` raises. None evaluates every registered weighter that ``fields`` can feed (so coverage
            statistics do not depend on whether training uses BR; a weighter that reads ``tl_state`` is
            left out of a trajectory-only call).
        fields: the batch (or any mapping) that weighters with declared reads take their fields from.

    Returns:
        ``{"dccl/sustained_decel": BoolTensor[B], ..., "dccl": any DCCL trigger, "accl": ...}``.
    """
    config = config or ReweightingConfig()
    if weighters is None:
        available = set(fields or ())
        names = [name for name, entry in WEIGHTERS.items() if set(entry.reads) <= available]
    else:
        names = weighters
    out: dict[str, Tensor] = {}
    for wname, triggers in _evaluate(future_delta, future_mask, v0, config, names, fields).items():
        any_fired = torch.zeros(future_delta.shape[0], dtype=torch.bool, device=future_delta.device)
        for tname, (fired, _) in triggers.items():
            out[f"{wname}/{tname}"] = fired
            any_fired = any_fired | fired
        out[wname] = any_fired
    return out


def behavior_weights(
    future_delta: Tensor, future_mask: Tensor, v0: Tensor, config: ReweightingConfig | None = None,
    fields: Mapping[str, Tensor] | None = None,
) -> Tensor:
    """Per-sample weights w in [1, w_max]: (B,) float32.

    Within a weighter a sample takes the max of its fired triggers' weights (1 if none fires); the weighters'
    factors multiply, and the product is clipped to [1, w_max]. An empty ``config.weighters`` gives ones.
    ``fields`` supplies the batch fields that weighters such as ``rule`` and ``lateral`` read; a weighter
    whose field is missing raises a KeyError naming the weighter and the field.
    """
    config = config or ReweightingConfig()
    weights = torch.ones(future_delta.shape[0], dtype=torch.float32, device=future_delta.device)
    for triggers in _evaluate(future_delta, future_mask, v0, config, config.weighters, fields).values():
        factor = torch.ones_like(weights)
        for fired, w in triggers.values():
            factor = torch.where(fired, torch.maximum(factor, torch.full_like(factor, float(w))), factor)
        weights = weights * factor
    return weights.clamp(1.0, config.w_max)


def _world_size() -> int:
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return 1


def weighted_masked_mean(loss: Tensor, mask: Tensor, weights: Tensor | None = None) -> Tensor:
    """The scale-preserving weighted masked mean R_w, exact under DDP.

    With w̄_i = w_i Σm / Σ(m·w), R = Σ(m·w̄·ℓ) / Σm = Σ(m·w·ℓ) / Σ(m·w). Both sums are global over the DDP
    world (all-reduced; the weights carry no gradient). Each rank returns world_size · Σ_local(m·w·ℓ) / Σ(m·w),
    so that DDP's gradient averaging yields exactly ∇R on the concatenated global batch, and the mean of the
    per-rank values (what ``sync_dist`` logs) is R. In one process this is a plain computation, and with
    ``weights`` all ones it is bit-for-bit ``(loss * mask).sum() / mask.sum()``.

    Args:
        loss: (B, ...) per-element loss.
        mask: same shape as ``loss`` (bool or float), 1 where the element counts.
        weights: (B,) per-sample weights, or None for ones.

    Returns:
        A scalar tensor. Zero (still in the graph) when no element is valid anywhere.
    """
    mask = mask.to(loss.dtype)
    weighted_mask = mask
    if weights is not None:
        weighted_mask = mask * weights.to(loss.dtype).reshape(-1, *([1] * (loss.dim() - 1)))
    numerator = (loss * weighted_mask).sum()
    denominator = weighted_mask.sum().detach()
    world = _world_size()
    if world > 1:
        denominator = denominator.clone()
        dist.all_reduce(denominator)
        numerator = numerator * world
    return numerator / denominator.clamp_min(torch.finfo(loss.dtype).tiny)
