"""Behavioral reweighting (BR): triggers read off the expert future, the DCCL/ACCL weighters, the composite
per-sample weight, and the scale-preserving masked mean ``weighted_masked_mean`` that applies it.

Weighters are pure, stateless functions of (future_delta, future_mask, v0, config). They are looked up in
``WEIGHTERS`` by the names listed in ``ReweightingConfig.weighters``; a new one plugs in with
``register_weighter`` and never touches the loss.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
from torch import Tensor

from redlight.kinematics import DT, has_run, masked_max, masked_min, speeds_with_v0, step_accelerations


@dataclass
class DCCLConfig:
    """Deceleration weighter (DCCL): thresholds in m/s, m/s² and seconds, and the weight of each trigger.

    Attributes:
        sustained_accel: (i) sustained deceleration fires below this acceleration (m/s²).
        sustained_duration: (i) ...for at least this long (s); 0.5 s is 5 consecutive valid steps.
        hard_brake_accel: (ii) hard brake fires on any valid acceleration below this (m/s²).
        v_stop: (iii) general slowing needs a current speed of at least this (m/s).
        slowing_gamma: (iii) ...and min_t s_t / max(s_0, slowing_eps) < 1 - slowing_gamma.
        slowing_eps: (iii) floor of the denominator (m/s).
        w_sustained: weight when (i) fires.
        w_hard_brake: weight when (ii) fires.
        w_slowing: weight when (iii) fires.
    """

    sustained_accel: float = -1.5
    sustained_duration: float = 0.5
    hard_brake_accel: float = -3.0
    v_stop: float = 1.0
    slowing_gamma: float = 0.30
    slowing_eps: float = 1.0
    w_sustained: float = 3.0
    w_hard_brake: float = 8.0
    w_slowing: float = 2.0


@dataclass
class ACCLConfig:
    """Acceleration weighter (ACCL): thresholds in m/s, m/s² and seconds, and the weight of each trigger.

    Attributes:
        v_stop: (i) launch from rest needs a current speed below this (m/s).
        launch_accel: (i) θ_launch: the acceleration that counts as launching (m/s²). Our choice, 0.5 m/s²:
            above the creep of a vehicle holding at rest, below any deliberate pull-away.
        launch_duration: (i) τ_launch: for at least this long, consecutively (s). Our choice, 1.0 s: long
            enough to exclude a single jolt, short enough to catch a launch inside a 5 s horizon.
        hard_accel: (ii) hard acceleration fires on any valid acceleration above this (m/s²).
        speedup_delta: (iii) speed-up fires when max_t s_t - s_0 exceeds this (m/s).
        w_launch: weight when (i) fires.
        w_hard_accel: weight when (ii) fires.
        w_speedup: weight when (iii) fires.
    """

    v_stop: float = 1.0
    launch_accel: float = 0.5
    launch_duration: float = 1.0
    hard_accel: float = 2.5
    speedup_delta: float = 2.0
    w_launch: float = 5.0
    w_hard_accel: float = 4.0
    w_speedup: float = 2.0


@dataclass
class ReweightingConfig:
    """Behavioral reweighting.

    Attributes:
        weighters: names of the registered weighters to apply; empty turns BR off (all weights 1).
        w_max: the product of the weighters' factors is clipped to [1, w_max] (paper: 15).
        dccl: the deceleration weighter's thresholds and weights.
        accl: the acceleration weighter's thresholds and weights.
        extra: keyword arguments for weighters registered outside this module, by weighter name.
    """

    weighters: list[str] = field(default_factory=lambda: ["dccl", "accl"])
    w_max: float = 15.0
    dccl: DCCLConfig = field(default_factory=DCCLConfig)
    accl: ACCLConfig = field(default_factory=ACCLConfig)
    extra: dict[str, dict[str, float]] = field(default_factory=dict)


# A weighter maps the batch to {trigger name: (fired (B,) bool, weight when fired)}.
Weighter = Callable[[Tensor, Tensor, Tensor, ReweightingConfig], dict[str, tuple[Tensor, float]]]
WEIGHTERS: dict[str, Weighter] = {}


def register_weighter(name: str) -> Callable[[Weighter], Weighter]:
    """Decorator that makes a weighter available under ``name`` in ``ReweightingConfig.weighters``."""

    def wrap(fn: Weighter) -> Weighter:
        WEIGHTERS[name] = fn
        return fn

    return wrap


def _steps(seconds: float) -> int:
    return int(round(seconds / DT))


@register_weighter("dccl")
def dccl_triggers(future_delta: Tensor, future_mask: Tensor, v0: Tensor, config: ReweightingConfig):
    """The three deceleration triggers. Shapes: (B, T, 2) metres, (B, T) bool, (B,) m/s."""
    c = config.dccl
    accel, valid = step_accelerations(future_delta, future_mask)
    speeds = speeds_with_v0(future_delta, v0)
    s0 = speeds[:, 0]
    min_future = masked_min(speeds[:, 1:], future_mask)
    sustained = has_run(valid & (accel < c.sustained_accel), _steps(c.sustained_duration))
    hard_brake = (valid & (accel < c.hard_brake_accel)).any(dim=1)
    has_future = future_mask.any(dim=1)
    slowing = has_future & (s0 >= c.v_stop) & (min_future / s0.clamp_min(c.slowing_eps) < 1.0 - c.slowing_gamma)
    return {
        "sustained_decel": (sustained, c.w_sustained),
        "hard_brake": (hard_brake, c.w_hard_brake),
        "general_slowing": (slowing, c.w_slowing),
    }


@register_weighter("accl")
def accl_triggers(future_delta: Tensor, future_mask: Tensor, v0: Tensor, config: ReweightingConfig):
    """The three acceleration triggers. Shapes: (B, T, 2) metres, (B, T) bool, (B,) m/s."""
    c = config.accl
    accel, valid = step_accelerations(future_delta, future_mask)
    speeds = speeds_with_v0(future_delta, v0)
    s0 = speeds[:, 0]
    launch = (s0 < c.v_stop) & has_run(valid & (accel > c.launch_accel), _steps(c.launch_duration))
    hard_accel = (valid & (accel > c.hard_accel)).any(dim=1)
    speedup = masked_max(speeds[:, 1:], future_mask) - s0 > c.speedup_delta
    return {
        "launch_from_rest": (launch, c.w_launch),
        "hard_accel": (hard_accel, c.w_hard_accel),
        "speed_up": (speedup, c.w_speedup),
    }


def _evaluate(future_delta, future_mask, v0, config, names):
    out = {}
    for name in names:
        if name not in WEIGHTERS:
            raise KeyError(
                f"reweighting.weighters: unknown weighter {name!r}; registered: {sorted(WEIGHTERS)}"
            )
        out[name] = WEIGHTERS[name](future_delta, future_mask.bool(), v0, config)
    return out


def trigger_masks(
    future_delta: Tensor,
    future_mask: Tensor,
    v0: Tensor,
    config: ReweightingConfig | None = None,
    weighters: list[str] | None = None,
) -> dict[str, Tensor]:
    """Which triggers fire on each sample.

    Args:
        future_delta: (B, T, 2) expert displacements in metres.
        future_mask: (B, T) bool valid steps.
        v0: (B,) current speed in m/s.
        config: thresholds; defaults to the paper's.
        weighters: which weighters to evaluate; defaults to every registered one, so that coverage
            statistics do not depend on whether training uses BR.

    Returns:
        ``{"dccl/sustained_decel": BoolTensor[B], ..., "dccl": any DCCL trigger, "accl": ...}``.
    """
    config = config or ReweightingConfig()
    names = list(WEIGHTERS) if weighters is None else weighters
    out: dict[str, Tensor] = {}
    for wname, triggers in _evaluate(future_delta, future_mask, v0, config, names).items():
        any_fired = torch.zeros(future_delta.shape[0], dtype=torch.bool, device=future_delta.device)
        for tname, (fired, _) in triggers.items():
            out[f"{wname}/{tname}"] = fired
            any_fired = any_fired | fired
        out[wname] = any_fired
    return out


def behavior_weights(
    future_delta: Tensor, future_mask: Tensor, v0: Tensor, config: ReweightingConfig | None = None
) -> Tensor:
    """Per-sample weights w in [1, w_max]: (B,) float32.

    Within a weighter a sample takes the max of its fired triggers' weights (1 if none fires); the weighters'
    factors multiply, and the product is clipped to [1, w_max]. An empty ``config.weighters`` gives ones.
    """
    config = config or ReweightingConfig()
    weights = torch.ones(future_delta.shape[0], dtype=torch.float32, device=future_delta.device)
    for triggers in _evaluate(future_delta, future_mask, v0, config, config.weighters).values():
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
