"""Named defaults of every metric definition (the README's metric section documents them)."""

from __future__ import annotations

from dataclasses import dataclass, field

from redlight.data.targets import TargetConfig
from redlight.reweighting import ReweightingConfig


@dataclass(frozen=True)
class MetricConfig:
    """Metric definitions.

    Attributes:
        ade_horizons_s: horizons H (s) of the TL/non-TL ADE/FDE table; H covers steps 1..10·H.
        bucket_horizon_s: horizon of the scenario-bucketed ADE.
        curve_horizons_s: horizons H (s) of ``path/curve_gain@Hs`` and ``path/curve_lateral_error@Hs``.
        curve_min_lateral_m: a frame is a curve frame at H when the expert's lateral position at H (ego frame)
            is at least this (m): a 20 m radius reaches it after 4.5 m of travel, a 150 m radius after 12 m.
        curve_entry_max_history_curvature: a curve frame is a curve entry when the history's current |κ| is at
            most this (1/m): 0.005 is a 200 m radius, straighter than every arc of the synthetic world (20-150 m).
        rule_horizon_s: horizon of the rule-compliance and comfort metrics (frames need it fully valid).
        speed_low: v0 below this (m/s) is stationary.
        speed_medium: ...below this is low speed.
        speed_high: ...below this is medium speed, at or above it high.
        curvature_threshold: |κ| (1/m) separating low from high curvature.
        stop_speed: speed (m/s) below which a vehicle counts as stopped (green false stop, GT proceeds); the
            ego is "at rest" at t0 below it, and "moving" at or above it (the decision slices).
        decision_brake_accel: a history step below this acceleration (m/s², from the history's velocities:
            ``kinematics.history_backward_accelerations``) within the last ``decision_history_s`` means the ego
            is already braking at t0: the outcome is in its own past, not only in the light.
        decision_history_s: how far back (s) the braking test looks.
        creep_travel_m: a predicted 5 s travel above this (m) at a red wait the expert holds is a creep.
        triggers: the DCCL/ACCL thresholds used by the future-deceleration/acceleration buckets.
        targets: target rules (capped stop line).
    """

    ade_horizons_s: tuple[int, ...] = (3,)
    bucket_horizon_s: int = 5
    curve_horizons_s: tuple[int, ...] = (1, 2, 3)
    curve_min_lateral_m: float = 0.5
    curve_entry_max_history_curvature: float = 0.005
    rule_horizon_s: int = 5
    speed_low: float = 1.0
    speed_medium: float = 5.0
    speed_high: float = 10.0
    curvature_threshold: float = 0.02
    stop_speed: float = 1.0
    decision_brake_accel: float = -0.5
    decision_history_s: float = 1.0
    creep_travel_m: float = 0.5
    triggers: ReweightingConfig = field(default_factory=ReweightingConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)
