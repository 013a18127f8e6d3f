"""Closed-loop settings: the loop, the tracker, the metric definitions and the driving-score penalties.

Every number here is a named default with its reason; none was tuned to order the conditions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from redlight.data.synthetic.render import ROAD_HALF_WIDTH_M
from redlight.data.synthetic.world import VEHICLE_WIDTH_M
from redlight.errors import ConfigError
from redlight.metrics.bootstrap import BootstrapConfig


@dataclass(frozen=True)
class TrackerConfig:
    """The controller that follows a plan between replans: pure pursuit for steering, a speed loop with
    feed-forward for the longitudinal axis, under vehicle limits.

    Attributes:
        speed_preview_s: the speed loop aims at the plan's speed this far ahead (s).
        distance_gain: extra acceleration per metre the vehicle lags the plan's travel (1/s²), so speed
            errors do not accumulate into a position error.
        accel_max: maximum acceleration (m/s²), a passenger car's.
        decel_max: maximum braking (m/s²); the world's vehicles brake at most 8 m/s² too.
        jerk_max: |da/dt| limit (m/s³): brakes and throttle reach full force in about 0.4 s.
        lookahead_min_m: pure-pursuit lookahead at standstill (m).
        lookahead_time_s: the lookahead grows with speed by this many seconds of travel.
        curvature_max: steering limit (1/m): a 5 m turning radius.
        lateral_accel_max: curvature is also limited to this lateral acceleration (m/s²).
        min_plan_length_m: a plan shorter than this is a stop: the wheel is held straight.
    """

    speed_preview_s: float = 0.5
    distance_gain: float = 0.5
    accel_max: float = 4.0
    decel_max: float = 8.0
    jerk_max: float = 30.0
    lookahead_min_m: float = 3.0
    lookahead_time_s: float = 0.8
    curvature_max: float = 0.2
    lateral_accel_max: float = 6.0
    min_plan_length_m: float = 0.3


@dataclass(frozen=True)
class ClosedLoopMetricConfig:
    """Definitions of the closed-loop events (``metrics.py`` documents each metric).

    Attributes:
        approach_m: a light is "approached" while the ego is at most this far before its stop line (m).
        stop_speed: the ego is at rest below this speed (m/s).
        launch_speed: green-launch delay runs until this speed (m/s).
        clear_ahead_m: the ego is first in line when no vehicle's rear is within this far ahead (m), and a
            stop is "for nothing" only with no vehicle that close.
        false_stop_grace_s: a stop at a green light counts as false once the light has been green this long
            (s): longer than the expert's reaction delay (0.5-1.5 s) plus its launch.
        false_stop_min_s: and the stop lasts at least this long (s).
        ttc_cap_s: times-to-collision above this (or with no closing lead) count as this value (s).
        off_road_m: the scenario ends when the ego's centre is this far from the lane centre (m): its side
            leaves the paved road.
        collision_lateral_m: vehicles overlap sideways when their centres are closer than this (m).
        red_light_penalty: driving-score factor per red-light violation (CARLA leaderboard: 0.70).
        collision_penalty: driving-score factor per collision with a vehicle (CARLA leaderboard: 0.60).
    """

    approach_m: float = 50.0
    stop_speed: float = 0.3
    launch_speed: float = 1.0
    clear_ahead_m: float = 15.0
    false_stop_grace_s: float = 3.0
    false_stop_min_s: float = 1.0
    ttc_cap_s: float = 10.0
    off_road_m: float = ROAD_HALF_WIDTH_M - VEHICLE_WIDTH_M / 2.0
    collision_lateral_m: float = VEHICLE_WIDTH_M
    red_light_penalty: float = 0.70
    collision_penalty: float = 0.60


@dataclass(frozen=True)
class ClosedLoopConfig:
    """The loop.

    Attributes:
        replan_s: the policy is called every this many seconds (s); the tracker follows its last plan between.
        start_step: the ego starts in the logged state of this step (>= 16: the camera history needs 1.6 s).
        end_step: the last simulated step (None: the sequence's last step).
        batch_size: scenarios simulated together (rendering and policy calls are batched over them).
        perception_noise: give the observation perception's noise (the oracle bound reads it); off = exact.
        noise_seed: seeds that noise (with the scenario index and the step).
        lateral: ``policy``: the tracker follows the plan's path (full closed loop). ``lane``: it follows the
            lane centre and only the plan's speed profile is the policy's, which isolates stop/go behaviour
            (lights, leads) from lateral skill: the world's expert never leaves the lane centre, so no
            training frame shows a policy how to recover from an offset.
        tracker: the plan follower.
        metrics: the event definitions and score penalties.
        bootstrap: the sequence-bootstrap CIs (the resampling unit is the scenario, i.e. the sequence).
    """

    replan_s: float = 0.5
    start_step: int = 16
    end_step: int | None = None
    batch_size: int = 64
    perception_noise: bool = False
    noise_seed: int = 0
    lateral: Literal["policy", "lane"] = "policy"
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    metrics: ClosedLoopMetricConfig = field(default_factory=ClosedLoopMetricConfig)
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)

    def __post_init__(self):
        if self.lateral not in ("policy", "lane"):
            raise ConfigError(f"closed loop: lateral={self.lateral!r}, expected 'policy' or 'lane'")
        if self.replan_s <= 0:
            raise ConfigError(f"closed loop: replan_s={self.replan_s} must be positive")
