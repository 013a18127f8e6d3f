"""The plan follower of the closed loop, vectorised over scenarios: pure pursuit plus speed tracking.

A plan is the policy's 5 s future as world-frame points ``points`` (B, K+1, 2) m, ``points[:, 0]`` the pose it
was planned from, 0.1 s apart. Between replans the tracker is called every 0.1 s with the time ``tau`` (steps)
since the plan was made and returns the commanded acceleration (m/s²) and path curvature (1/m):

- longitudinal: the acceleration that reaches, ``speed_preview_s`` from now, the speed the plan has then
  (central differences of its travel), plus ``distance_gain`` times the travel the vehicle lags the plan,
  limited in jerk first and then in acceleration and braking. Previewing the speed (rather than
  differentiating the plan's first steps) keeps a plan's start, which also absorbs the ego's offset from
  where the plan thinks it is, from kicking the throttle at every replan;
- lateral: pure pursuit towards the plan point ``lookahead`` metres (``lookahead_min_m`` +
  ``lookahead_time_s`` x speed) of plan arc length beyond the plan point nearest the vehicle (extended along
  the plan's last direction past its end): curvature 2 sin(alpha) / distance, limited to ``curvature_max``
  and to ``lateral_accel_max`` / v². A plan shorter than ``min_plan_length_m`` (a stop) holds the wheel straight.
  With ``ClosedLoopConfig.lateral = "lane"`` the same pursuit follows the lane centre instead of the plan's
  path, and only the plan's speed profile is the policy's.
"""

from __future__ import annotations

import numpy as np

from redlight.closed_loop.config import TrackerConfig
from redlight.kinematics import DT


def plan_profile(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative travel ``arc`` (B, K+1) m along a plan and its speed at each plan time ``speed`` (B, K+1) m/s
    (the mean of the neighbouring steps' speeds; the first is the first step's)."""
    step = np.linalg.norm(np.diff(points, axis=1), axis=-1)  # (B, K)
    arc = np.concatenate([np.zeros((len(points), 1)), np.cumsum(step, axis=1)], axis=1)
    seg_speed = step / DT
    speed = np.empty_like(arc)
    speed[:, 0] = seg_speed[:, 0]
    speed[:, 1:-1] = 0.5 * (seg_speed[:, :-1] + seg_speed[:, 1:])
    speed[:, -1] = seg_speed[:, -1]
    return arc, speed


def longitudinal_command(cfg: TrackerConfig, v: np.ndarray, a_prev: np.ndarray, travelled: np.ndarray,
                         arc: np.ndarray, speed: np.ndarray, tau: int) -> np.ndarray:
    """Acceleration (B,) m/s² at ``tau`` steps into the plan, for speed ``v`` (B,) m/s, the previous command
    ``a_prev`` (B,) and the travel since the plan was made ``travelled`` (B,) m."""
    k = min(tau, arc.shape[1] - 1)
    ahead = min(tau + max(1, int(round(cfg.speed_preview_s / DT))), arc.shape[1] - 1)
    a = (speed[:, ahead] - v) / ((ahead - tau) * DT if ahead > tau else DT) \
        + cfg.distance_gain * (arc[:, k] - travelled)
    a = np.clip(a, a_prev - cfg.jerk_max * DT, a_prev + cfg.jerk_max * DT)
    a = np.clip(a, -cfg.decel_max, cfg.accel_max)
    return np.where(v + a * DT < 0.0, -v / DT, a)


def _point_at(points: np.ndarray, arc: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The plan point at arc length ``target`` (B,), extended past the plan's end along its last metre."""
    b = np.arange(len(points))
    end = arc[:, -1]
    inside = np.minimum(target, end)
    j = np.clip((arc <= inside[:, None]).sum(axis=1) - 1, 0, arc.shape[1] - 2)
    seg = arc[b, j + 1] - arc[b, j]
    w = np.where(seg > 1e-9, (inside - arc[b, j]) / np.maximum(seg, 1e-9), 0.0)
    point = points[b, j] + w[:, None] * (points[b, j + 1] - points[b, j])
    # Direction of the plan's end: from the point 1 m of arc before it (or its start) to the end.
    back = np.maximum(end - 1.0, 0.0)
    jb = np.clip((arc <= back[:, None]).sum(axis=1) - 1, 0, arc.shape[1] - 2)
    segb = arc[b, jb + 1] - arc[b, jb]
    wb = np.where(segb > 1e-9, (back - arc[b, jb]) / np.maximum(segb, 1e-9), 0.0)
    before = points[b, jb] + wb[:, None] * (points[b, jb + 1] - points[b, jb])
    direction = points[:, -1] - before
    direction = direction / np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-9)
    return point + np.maximum(target - end, 0.0)[:, None] * direction


def lateral_command(cfg: TrackerConfig, xy: np.ndarray, heading: np.ndarray, v: np.ndarray,
                    points: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """Curvature (B,) 1/m steering the vehicle at ``xy`` (B, 2) m, ``heading`` (B,) rad onto the plan."""
    nearest = np.argmin(((points - xy[:, None]) ** 2).sum(-1), axis=1)
    target = _point_at(points, arc, arc[np.arange(len(points)), nearest] + lookahead(cfg, v))
    kappa = pursuit(cfg, xy, heading, v, target)
    return np.where(arc[:, -1] < cfg.min_plan_length_m, 0.0, kappa)


def lookahead(cfg: TrackerConfig, v: np.ndarray) -> np.ndarray:
    """Pure-pursuit lookahead distance (B,) m at speed v (B,) m/s."""
    return cfg.lookahead_min_m + cfg.lookahead_time_s * v


def pursuit(cfg: TrackerConfig, xy: np.ndarray, heading: np.ndarray, v: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Curvature (B,) 1/m of the arc from the vehicle through ``target`` (B, 2) m, within the steering and
    lateral-acceleration limits."""
    d = target - xy
    c, s = np.cos(heading), np.sin(heading)
    forward, left = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    dist = np.maximum(np.hypot(forward, left), 1e-6)
    kappa = 2.0 * (left / dist) / dist
    limit = np.minimum(cfg.curvature_max, cfg.lateral_accel_max / np.maximum(v * v, 1e-6))
    return np.clip(kappa, -limit, limit)


def integrate(xy: np.ndarray, heading: np.ndarray, v: np.ndarray, a: np.ndarray, kappa: np.ndarray):
    """One 0.1 s step of a kinematic vehicle at constant acceleration and curvature (midpoint rule).
    Returns the next (xy, heading, v)."""
    v_next = np.maximum(v + a * DT, 0.0)
    travel = 0.5 * (v + v_next) * DT
    turn = kappa * travel
    mid = heading + 0.5 * turn
    xy_next = xy + travel[:, None] * np.stack([np.cos(mid), np.sin(mid)], axis=-1)
    return xy_next, heading + turn, v_next
