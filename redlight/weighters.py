"""The weighter registry and the four shipped weighters: DCCL and ACCL (the paper's longitudinal triggers),
``rule`` (the paper's proposed next step: triggers conditioned on the light and the stop line) and
``lateral`` (its limitation i: curvature, lane changes and heading changes).

A weighter is a pure, stateless function ``fn(future_delta, future_mask, v0, config, **fields)`` that maps
a batch to ``{trigger name: (fired (B,) bool, weight when fired)}``. ``fields`` are the batch fields it
declared with ``register_weighter(name, reads=(...))``, passed by keyword; a weighter that reads nothing
beyond the trajectory declares nothing. Composition (max within a weighter, product across, clip) lives in
``redlight.reweighting``.

Every trigger is a function of rotation-invariant quantities (speeds, accelerations, curvature, heading
*changes*, offsets from a route that rotates with the trajectory), so rotating a sample never changes its
weight.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from redlight.data.schema import TL_GREEN, TL_RED
from redlight.kinematics import (
    DT,
    curvature_from_changes,
    has_run,
    heading_changes,
    masked_max,
    masked_min,
    polyline_signed_offset,
    positions,
    speeds_with_v0,
    step_accelerations,
    turning_from_changes,
)

if TYPE_CHECKING:
    from redlight.reweighting import ReweightingConfig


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
class RuleConfig:
    """Rule-conditioned weighter (``rule``): the paper's proposed next step against the conservative bias
    ("emphasize launches under green"). Its triggers reuse the DCCL/ACCL trigger definitions (and their
    thresholds) and condition them on the ego-relevant light and the stop line.

    Attributes:
        stop_line_range: a stop line counts as ahead when present with 0 < rho <= this (m). Our choice, 40 m:
            the capped-presence distance of the stop-line target.
        go_speed: (iii) green-go needs the expert's speed at t0 and at every valid future step to stay at or
            above this (m/s); the metrics' stop speed, so it is the complement of a false stop.
        w_green_launch: (i) weight of a launch from rest or a speed-up (ACCL's definitions) under green.
        w_red_stop: (ii) weight of any deceleration trigger (DCCL's definitions) under red with a stop line
            ahead.
        w_green_go: (iii) weight of a green frame whose expert keeps moving (counters false stops at green);
            1 turns this trigger off.
    """

    stop_line_range: float = 40.0
    go_speed: float = 1.0
    w_green_launch: float = 5.0
    w_red_stop: float = 3.0
    w_green_go: float = 1.5


@dataclass
class LateralConfig:
    """Lateral weighter (``lateral``): the paper's limitation (i), lateral rarity. Thresholds in 1/m, m,
    degrees and seconds.

    Attributes:
        curvature: (i) sustained curvature fires when |κ| exceeds this (1/m) ... Our choice, 0.02 1/m: the
            metrics' high-curvature bucket edge (a 50 m radius, 2 m/s² of lateral acceleration at 10 m/s).
        curvature_duration: (i) ...on consecutive valid moving steps for at least this long (s).
        min_speed: curvature is defined only where the expert moves at least this fast (m/s).
        lane_change_offset: (ii) a lane change fires when the signed offset from the route polyline moves by
            more than this (m) from its value at t0 (a lane is about 3.5 m wide).
        horizon: (ii, iii) seconds of the future that the lane-change and heading-change triggers read.
        offset_period: (ii) the route offset is evaluated every this many seconds (the motion-token period):
            a lane change holds its new offset, so 2 Hz finds it, at a fifth of the cost of every step.
        heading_change_deg: (iii) fires when the path's accumulated heading change exceeds this (deg) within
            ``horizon``. Our choice, 60 deg: below an intersection turn (90 deg), above most road bends.
        w_curvature: weight when (i) fires.
        w_lane_change: weight when (ii) fires.
        w_heading_change: weight when (iii) fires.
    """

    curvature: float = 0.02
    curvature_duration: float = 0.5
    min_speed: float = 1.0
    lane_change_offset: float = 2.5
    horizon: float = 5.0
    offset_period: float = 0.5
    heading_change_deg: float = 60.0
    w_curvature: float = 2.0
    w_lane_change: float = 4.0
    w_heading_change: float = 3.0


Triggers = dict[str, tuple[Tensor, float]]
Weighter = Callable[..., Triggers]
"""``fn(future_delta (B, T, 2) m, future_mask (B, T) bool, v0 (B,) m/s, config, **fields) -> Triggers``."""


@dataclass(frozen=True)
class RegisteredWeighter:
    """A weighter and the batch fields it reads besides the trajectory (passed to it by keyword)."""

    fn: Weighter
    reads: tuple[str, ...] = ()


WEIGHTERS: dict[str, RegisteredWeighter] = {}


def register_weighter(name: str, reads: tuple[str, ...] = ()) -> Callable[[Weighter], Weighter]:
    """Decorator that makes a weighter available under ``name`` in ``ReweightingConfig.weighters``.

    Args:
        name: the name used in configs.
        reads: batch fields the weighter needs besides ``future_delta``, ``future_mask`` and ``v0`` (for
            example ``("tl_state",)``); each is passed to it as a keyword argument.
    """

    def wrap(fn: Weighter) -> Weighter:
        WEIGHTERS[name] = RegisteredWeighter(fn, tuple(reads))
        return fn

    return wrap


def _steps(seconds: float) -> int:
    return int(round(seconds / DT))


class _LastCall:
    """A one-entry memo for the event functions, which ``rule`` shares with ``dccl`` and ``accl`` on the same
    batch. It holds the input tensors themselves and checks identity and version counters (so neither a
    reused address nor an in-place edit can return a stale answer) and compares configs by value."""

    def __init__(self, fn):
        self.fn, self.key, self.value = fn, None, None

    def __call__(self, future_delta: Tensor, future_mask: Tensor, v0: Tensor, c):
        tensors = (future_delta, future_mask, v0)
        if any(t.is_inference() for t in tensors):  # no version counter to trust: compute afresh
            self.key = self.value = None
            return self.fn(future_delta, future_mask, v0, c)
        key = (tensors, tuple(t._version for t in tensors), c)
        if self.key is not None and all(a is b for a, b in zip(self.key[0], tensors)) and self.key[1:] == key[1:]:
            return self.value
        self.value = self.fn(future_delta, future_mask, v0, c)
        self.key = (tensors, key[1], c.__class__(**vars(c)))
        return self.value


@_LastCall
def deceleration_events(future_delta: Tensor, future_mask: Tensor, v0: Tensor, c: DCCLConfig) -> dict[str, Tensor]:
    """DCCL's three trigger definitions, each (B,) bool. Shapes: (B, T, 2) m, (B, T) bool, (B,) m/s."""
    accel, valid = step_accelerations(future_delta, future_mask)
    speeds = speeds_with_v0(future_delta, v0)
    s0 = speeds[:, 0]
    min_future = masked_min(speeds[:, 1:], future_mask)
    has_future = future_mask.any(dim=1)
    return {
        "sustained_decel": has_run(valid & (accel < c.sustained_accel), _steps(c.sustained_duration)),
        "hard_brake": (valid & (accel < c.hard_brake_accel)).any(dim=1),
        "general_slowing": has_future & (s0 >= c.v_stop)
        & (min_future / s0.clamp_min(c.slowing_eps) < 1.0 - c.slowing_gamma),
    }


@_LastCall
def acceleration_events(future_delta: Tensor, future_mask: Tensor, v0: Tensor, c: ACCLConfig) -> dict[str, Tensor]:
    """ACCL's three trigger definitions, each (B,) bool. Shapes: (B, T, 2) m, (B, T) bool, (B,) m/s."""
    accel, valid = step_accelerations(future_delta, future_mask)
    speeds = speeds_with_v0(future_delta, v0)
    s0 = speeds[:, 0]
    return {
        "launch_from_rest": (s0 < c.v_stop) & has_run(valid & (accel > c.launch_accel), _steps(c.launch_duration)),
        "hard_accel": (valid & (accel > c.hard_accel)).any(dim=1),
        "speed_up": masked_max(speeds[:, 1:], future_mask) - s0 > c.speedup_delta,
    }


@register_weighter("dccl")
def dccl_triggers(future_delta: Tensor, future_mask: Tensor, v0: Tensor, config: ReweightingConfig) -> Triggers:
    """The three deceleration triggers. Shapes: (B, T, 2) metres, (B, T) bool, (B,) m/s."""
    c = config.dccl
    fired = deceleration_events(future_delta, future_mask, v0, c)
    return {
        "sustained_decel": (fired["sustained_decel"], c.w_sustained),
        "hard_brake": (fired["hard_brake"], c.w_hard_brake),
        "general_slowing": (fired["general_slowing"], c.w_slowing),
    }


@register_weighter("accl")
def accl_triggers(future_delta: Tensor, future_mask: Tensor, v0: Tensor, config: ReweightingConfig) -> Triggers:
    """The three acceleration triggers. Shapes: (B, T, 2) metres, (B, T) bool, (B,) m/s."""
    c = config.accl
    fired = acceleration_events(future_delta, future_mask, v0, c)
    return {
        "launch_from_rest": (fired["launch_from_rest"], c.w_launch),
        "hard_accel": (fired["hard_accel"], c.w_hard_accel),
        "speed_up": (fired["speed_up"], c.w_speedup),
    }


RULE_FIELDS = ("tl_state", "stop_line_present", "stop_line_rho")


@register_weighter("rule", reads=RULE_FIELDS)
def rule_triggers(future_delta: Tensor, future_mask: Tensor, v0: Tensor, config: ReweightingConfig, *,
                  tl_state: Tensor, stop_line_present: Tensor, stop_line_rho: Tensor) -> Triggers:
    """Rule-conditioned triggers.

    (i) green launch: ACCL's launch-from-rest or speed-up fires and the ego-relevant light is green.
    (ii) red stop: any DCCL trigger fires, the light is red and a stop line is ahead
    (present, 0 < rho <= ``stop_line_range``).
    (iii) green go: the light is green and the expert's speed stays >= ``go_speed`` at t0 and on every valid
    step (and it has a valid future).

    Shapes: (B, T, 2) m, (B, T) bool, (B,) m/s; ``tl_state`` (B,) int (0 none, 1 green, 2 red),
    ``stop_line_present`` (B,) bool, ``stop_line_rho`` (B,) m.
    """
    c = config.rule
    green, red = tl_state == TL_GREEN, tl_state == TL_RED
    rho = stop_line_rho.to(future_delta.dtype)
    line_ahead = stop_line_present.bool() & (rho > 0.0) & (rho <= c.stop_line_range)
    accel = acceleration_events(future_delta, future_mask, v0, config.accl)
    decel = deceleration_events(future_delta, future_mask, v0, config.dccl)
    any_decel = decel["sustained_decel"] | decel["hard_brake"] | decel["general_slowing"]
    speeds = speeds_with_v0(future_delta, v0)
    keeps_moving = future_mask.any(dim=1) & (speeds[:, 0] >= c.go_speed) & (
        masked_min(speeds[:, 1:], future_mask) >= c.go_speed)
    return {
        "green_launch": (green & (accel["launch_from_rest"] | accel["speed_up"]), c.w_green_launch),
        "red_stop": (red & line_ahead & any_decel, c.w_red_stop),
        "green_go": (green & keeps_moving, c.w_green_go),
    }


@register_weighter("lateral", reads=("route",))
def lateral_triggers(future_delta: Tensor, future_mask: Tensor, v0: Tensor, config: ReweightingConfig, *,
                     route: Tensor) -> Triggers:
    """Lateral triggers.

    (i) sustained curvature: |κ| > ``curvature`` on consecutive valid moving steps for ``curvature_duration``
    (κ from ``kinematics.step_curvature``).
    (ii) lane change: within ``horizon``, the signed offset of the expert's positions (every
    ``offset_period``) from the route polyline moves by more than ``lane_change_offset`` from the offset of
    the t0 position.
    (iii) heading change: within ``horizon``, the path's heading change accumulated over its moving steps
    (``kinematics.turning_angle``) exceeds ``heading_change_deg``.

    Shapes: (B, T, 2) m, (B, T) bool, (B,) m/s; ``route`` (B, P, 2) m, in the same frame as the trajectory.
    """
    c = config.lateral
    # One pass over the headings serves curvature (i) and the heading change (iii).
    dpsi, k_valid, length = heading_changes(future_delta, future_mask, min_speed=c.min_speed)
    kappa = curvature_from_changes(dpsi, k_valid, length)
    sustained = has_run(k_valid & (kappa.abs() > c.curvature), _steps(c.curvature_duration))
    horizon = torch.arange(future_mask.shape[1], device=future_mask.device) < _steps(c.horizon)
    within = future_mask & horizon
    stride = max(1, _steps(c.offset_period))
    sampled = slice(stride - 1, None, stride)  # steps at 0.5 s, 1.0 s, ...
    pts = positions(future_delta)[:, sampled]
    origin = torch.zeros_like(pts[:, :1])
    offsets = polyline_signed_offset(torch.cat([origin, pts], dim=1), route.to(pts.dtype))
    moved = (offsets[:, 1:] - offsets[:, :1]).abs()
    lane_change = masked_max(moved, within[:, sampled]) > c.lane_change_offset
    turned = turning_from_changes(dpsi, k_valid & within[:, 1:] & within[:, :-1]).abs()
    heading_change = masked_max(turned, within) > math.radians(c.heading_change_deg)
    return {
        "sustained_curvature": (sustained, c.w_curvature),
        "lane_change": (lane_change, c.w_lane_change),
        "heading_change": (heading_change, c.w_heading_change),
    }
