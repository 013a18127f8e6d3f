"""The world's expert planning from any state: the 5 s plan the logged driver would drive from a pose off the
lane centre, with a heading error, at any speed, at any moment of any light's cycle (world v4).

Longitudinal: the sequence's own ``LongitudinalController`` (its driver, its light decisions so far, its
reaction times), integrated from the given speed among the logged vehicles ahead, exactly as the log was made;
so from a logged state the plan is the log. Lateral: a cubic in arc length from the start's offset and
heading error back to the lane centre with zero slope, over the shortest distance that keeps the return's
lateral acceleration within ``ExpertConfig.lateral_accel_max`` at the start speed (never below
``return_min_m``), then along the centre. Deterministic: no randomness anywhere.

Recovery frames (``recovery.py``) are labelled with it: the target of a perturbed frame is this plan.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from redlight.data.schema import FUTURE_STEPS
from redlight.data.synthetic.world import (
    VEHICLE_LENGTH_M,
    LongitudinalController,
    Sequence,
    _to_ego,
    integrate_controller,
)
from redlight.kinematics import DT


@dataclass(frozen=True)
class ExpertConfig:
    """The expert's lateral return to the lane centre.

    Attributes:
        lateral_accel_max: the return's lateral acceleration limit (m/s²) at the start speed: 2 m/s² is a
            comfortable lane change (the world's drivers take curves at 1.5-2.5).
        return_min_m: the shortest return (m), so a stopped or crawling car does not swerve.
    """

    lateral_accel_max: float = 2.0
    return_min_m: float = 8.0


def fork(controller: LongitudinalController) -> LongitudinalController:
    """A copy whose light decisions evolve apart from the original's (the road and lights are shared: read
    only), at the cost of two small sets, not the road's arrays."""
    twin = copy.copy(controller)
    twin.going, twin.stopping = set(controller.going), set(controller.stopping)
    return twin


def controller_states(seq: Sequence, upto: int | None = None) -> list[LongitudinalController]:
    """The logged expert's controller before each step t (its light decisions so far), one fork per step:
    replaying the log's own calls makes the same decisions the log was made with. (steps,) list, or the
    steps 0..upto with ``upto``."""
    steps = len(seq.ego_s)
    controller = LongitudinalController(seq.road, seq.intersections, seq.ego_driver)
    leaders = list(zip(seq.others_s, seq.others_valid))
    states = []
    for t in range(steps if upto is None else upto + 1):
        states.append(fork(controller))
        ahead = []
        for lead_s, lead_valid in leaders:
            if lead_valid[t]:
                nxt = min(t + 1, steps - 1)
                ahead.append((lead_s[t] - seq.ego_s[t] - VEHICLE_LENGTH_M,
                              (lead_s[nxt] - lead_s[t]) / DT if nxt > t else None))
        controller.accel(t, float(seq.ego_s[t]), float(seq.ego_v[t]), ahead)
    return states


class HoldAtRest:
    """A controller that stops where it is whenever it is below ``below`` m/s while a light's stop applies
    (the light red or amber, or green and not yet reacted to; a vehicle ahead may be nearer), instead of
    moving up to the stop line as the IDM's gap to the line would have it. From rest it stays there; at the
    end of an approach it stops at the speed's last centimetres instead of the IDM's crawl to the line. It
    makes the same decisions as ``controller`` (whose state it advances; ``fork`` the controller, not the
    wrapper) and differs only in that acceleration.

    Why: the logged expert is never at rest short of a red line, so what it would do there is undefined;
    DAgger's riding expert is asked exactly there whenever a policy stops short (``DaggerConfig.rest_at_red``).
    """

    def __init__(self, controller: LongitudinalController, below: float):
        self.controller, self.below = controller, below

    def accel(self, t: int, s: float, v: float, leaders: list[tuple[float, float]]) -> float:
        a = self.controller.accel(t, s, v, leaders)
        return -v / DT if v < self.below and self.controller.stopping_for_light else a


def logged_controller(seq: Sequence, t: int) -> LongitudinalController:
    """The logged expert's controller before step t (``controller_states(seq)[t]`` without the other steps)."""
    return controller_states(seq, upto=t)[-1]


def return_distance(offset: float, heading_error: float, speed: float, cfg: ExpertConfig = ExpertConfig()) -> float:
    """Arc length (m) over which the plan returns from ``offset`` (m, left of the centre) and ``heading_error``
    (rad) to the centre: the shortest L >= ``return_min_m`` whose cubic keeps speed² x |y''| within
    ``lateral_accel_max``. For a pure offset d that is L = v sqrt(6 |d| / a_max)."""
    if offset == 0.0 and heading_error == 0.0:
        return cfg.return_min_m
    slope = math.tan(heading_error)
    length = cfg.return_min_m
    while length < 500.0:
        curvature = max(abs(2.0 * _c2(offset, slope, length)), abs(2.0 * _c2(offset, slope, length)
                                                                   + 6.0 * _c3(offset, slope, length) * length))
        if speed * speed * curvature <= cfg.lateral_accel_max:
            return length
        length *= 1.05
    return length


def _c2(d: float, m: float, length: float) -> float:
    return (-3.0 * d - 2.0 * m * length) / length**2


def _c3(d: float, m: float, length: float) -> float:
    return (2.0 * d + m * length) / length**3


def lateral_offsets(along: np.ndarray, offset: float, heading_error: float, length: float) -> np.ndarray:
    """Offset (m, left) at arc lengths ``along`` (m from the start) of the return: the cubic from (offset,
    tan(heading_error)) to (0, 0) at ``length``, zero beyond it."""
    m = math.tan(heading_error)
    x = np.minimum(along, length)
    y = offset + m * x + _c2(offset, m, length) * x**2 + _c3(offset, m, length) * x**3
    return np.where(along >= length, 0.0, y)


def expert_plan(seq: Sequence, t0: int, s0: float, offset: float, heading_error: float, speed: float,
                controller: LongitudinalController, cfg: ExpertConfig = ExpertConfig(),
                hold_below: float | None = None):
    """The expert's plan from a pose at step ``t0``: arc length ``s0`` (m, where it projects onto the lane),
    ``offset`` (m, left of the centre), ``heading_error`` (rad, against the lane), ``speed`` (m/s).

    ``controller`` is the logged expert's state before t0 (``controller_states(seq)[t0]``); it is copied, not
    changed. ``hold_below`` (m/s): below this speed a stop for a light holds where the car stands
    (``HoldAtRest``); None moves up to the line. Returns (future_delta (50, 2) m in the ego frame of that
    pose, future_mask (50,) bool: steps past the log's end are invalid, as in ``cut_frames``).
    """
    steps = len(seq.ego_s)
    leaders = list(zip(seq.others_s, seq.others_valid))
    driver = fork(controller) if hold_below is None else HoldAtRest(fork(controller), hold_below)
    s, _, _ = integrate_controller(driver, s0, speed, t0, FUTURE_STEPS + 1, leaders, steps)
    centre, heading, _ = seq.road.at(s)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    length = return_distance(offset, heading_error, speed, cfg)
    points = centre + normal * lateral_offsets(s - s0, offset, heading_error, length)[:, None]
    local = _to_ego(points, points[0], float(heading[0]) + heading_error)
    delta = np.diff(local, axis=0)
    mask = np.arange(FUTURE_STEPS) < min(FUTURE_STEPS, steps - 1 - t0)
    delta[~mask] = 0.0
    return delta, mask
