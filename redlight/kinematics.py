"""Speeds, accelerations and curvature from per-step displacements.

One implementation serves the reweighting triggers, the scenario buckets and the metrics. All functions are
vectorised over a batch and respect the validity mask. Conventions (the sample contract): the ego frame sits
at t0, x forward, y left, metres and seconds, steps of ``DT`` seconds.
"""

from __future__ import annotations

import torch
from torch import Tensor

DT: float = 0.1
"""Seconds per trajectory step (10 Hz)."""


def step_speeds(future_delta: Tensor) -> Tensor:
    """Per-step speeds s_t = ||Δ_t|| / DT for t = 1..T.

    Args:
        future_delta: (B, T, 2) displacements in metres.

    Returns:
        (B, T) speeds in m/s. Using the vector length keeps the speed rotation-invariant.
    """
    return torch.linalg.vector_norm(future_delta, dim=-1) / DT


def history_backward_accelerations(ego_history: Tensor) -> Tensor:
    """Longitudinal accelerations of the past from the history's velocities alone: (||v_k|| - ||v_{k-1}||) / DT
    for the rows k = 1..15 of a (B, 16, 4) ``ego_history`` [vx, vy, ax, ay] (m/s -> (B, 15) m/s²). Unlike the
    rows' own ax, these never carry a command applied at or after t0."""
    speed = torch.linalg.vector_norm(ego_history[..., :2].float(), dim=-1)
    return (speed[:, 1:] - speed[:, :-1]) / DT


def speeds_with_v0(future_delta: Tensor, v0: Tensor) -> Tensor:
    """Speeds with the current speed prepended: (B, T+1) in m/s, column 0 is v0."""
    return torch.cat([v0.reshape(-1, 1).to(future_delta.dtype), step_speeds(future_delta)], dim=1)


def step_accelerations(future_delta: Tensor, future_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Accelerations a_t = (s_{t+1} - s_t) / DT for t = 1..T-1, and their validity.

    An acceleration is valid only where both of its speed steps are valid.

    Args:
        future_delta: (B, T, 2) displacements in metres.
        future_mask: (B, T) bool, valid steps.

    Returns:
        ``(accel, valid)``: (B, T-1) m/s² and (B, T-1) bool.
    """
    speeds = step_speeds(future_delta)
    accel = (speeds[:, 1:] - speeds[:, :-1]) / DT
    valid = future_mask[:, 1:] & future_mask[:, :-1]
    return accel, valid


def masked_min(values: Tensor, mask: Tensor) -> Tensor:
    """Row-wise min over valid entries; +inf where a row has none. (B, T) -> (B,)."""
    return torch.where(mask, values, torch.full_like(values, float("inf"))).amin(dim=1)


def masked_max(values: Tensor, mask: Tensor) -> Tensor:
    """Row-wise max over valid entries; -inf where a row has none. (B, T) -> (B,)."""
    return torch.where(mask, values, torch.full_like(values, float("-inf"))).amax(dim=1)


def has_run(condition: Tensor, length: int) -> Tensor:
    """Whether each row holds at least ``length`` consecutive True entries. (B, T) bool -> (B,) bool."""
    if length <= 0:
        return torch.ones(condition.shape[0], dtype=torch.bool, device=condition.device)
    if condition.shape[1] < length:
        return torch.zeros(condition.shape[0], dtype=torch.bool, device=condition.device)
    return condition.unfold(1, length, 1).all(dim=-1).any(dim=-1)


def positions(future_delta: Tensor) -> Tensor:
    """Positions P_t = Σ_{k<=t} Δ_k with the origin at t0: (B, T, 2) metres."""
    return torch.cumsum(future_delta, dim=1)


def headings(future_delta: Tensor, min_step: float = 1e-3) -> Tensor:
    """Heading of each displacement (rad), carrying the last defined heading through near-zero steps.

    A step shorter than ``min_step`` metres has no defined direction; it inherits the previous heading
    (0 = the ego x-axis at t0). Returns (B, T) radians.
    """
    raw = torch.atan2(future_delta[..., 1], future_delta[..., 0])
    moving = torch.linalg.vector_norm(future_delta, dim=-1) > min_step
    idx = torch.arange(raw.shape[1], device=raw.device).expand_as(raw)
    last = torch.where(moving, idx, torch.full_like(idx, -1)).cummax(dim=1).values
    gathered = torch.gather(raw, 1, last.clamp_min(0))
    return torch.where(last >= 0, gathered, torch.zeros_like(raw))


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap radians to (-pi, pi]."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def heading_changes(future_delta: Tensor, future_mask: Tensor, min_speed: float = 1.0) -> tuple[Tensor, Tensor, Tensor]:
    """Per-step heading change Δψ_t = wrap(ψ_t - ψ_{t-1}) (rad, left positive) for t = 2..T, where it is
    defined, and the step lengths.

    Defined where both steps are valid and the vehicle moves at least ``min_speed`` m/s on both.

    Returns:
        ``(dpsi, valid, length)``: (B, T-1) rad, (B, T-1) bool, (B, T-1) metres (||Δ_t||).
    """
    psi = headings(future_delta)
    dpsi = wrap_angle(psi[:, 1:] - psi[:, :-1])
    norms = torch.linalg.vector_norm(future_delta, dim=-1)
    moving = norms / DT >= min_speed
    valid = future_mask[:, 1:] & future_mask[:, :-1] & moving[:, 1:] & moving[:, :-1]
    return dpsi, valid, norms[:, 1:]


def curvature_from_changes(dpsi: Tensor, valid: Tensor, length: Tensor) -> Tensor:
    """κ_t = Δψ_t / ||Δ_t|| (1/m) where defined, else 0; inputs as ``heading_changes`` returns them."""
    return torch.where(valid, dpsi / length.clamp_min(1e-6), torch.zeros_like(dpsi))


def step_curvature(future_delta: Tensor, future_mask: Tensor, min_speed: float = 1.0) -> tuple[Tensor, Tensor]:
    """Path curvature κ_t = Δψ_t / ||Δ_t|| (1/m) for t = 2..T, and where it is defined.

    Defined where both steps are valid and the vehicle moves at least ``min_speed`` m/s on both.

    Returns:
        ``(kappa, valid)``: (B, T-1) 1/m and (B, T-1) bool.
    """
    dpsi, valid, length = heading_changes(future_delta, future_mask, min_speed)
    return curvature_from_changes(dpsi, valid, length), valid


def turning_from_changes(dpsi: Tensor, valid: Tensor) -> Tensor:
    """Accumulated heading change (rad) at each of the T steps from ``heading_changes``' outputs: (B, T)."""
    turned = torch.cumsum(torch.where(valid, dpsi, torch.zeros_like(dpsi)), dim=1)
    return torch.cat([torch.zeros_like(turned[:, :1]), turned], dim=1)


def turning_angle(future_delta: Tensor, future_mask: Tensor, min_speed: float = 1.0) -> Tensor:
    """Accumulated heading change of the path (rad, left positive) at each step: Σ Δψ over the steps where
    ``heading_changes`` defines it (valid and moving at >= ``min_speed`` m/s), so a start from rest or a
    stop adds no turn and the result is rotation-invariant.

    Args:
        future_delta: (B, T, 2) displacements in metres.
        future_mask: (B, T) bool valid steps.

    Returns:
        (B, T) radians; 0 where nothing has turned yet.
    """
    dpsi, valid, _ = heading_changes(future_delta, future_mask, min_speed)
    return turning_from_changes(dpsi, valid)


def history_curvature(ego_history: Tensor, min_speed: float = 1.0) -> Tensor:
    """Current curvature κ = (v_x a_y - v_y a_x) / |v|³ from the last history row, 1/m.

    A frame slower than ``min_speed`` m/s has curvature 0 (it counts as low curvature).

    Args:
        ego_history: (B, 16, 4) rows [vx, vy, ax, ay]; the last row is t0.

    Returns:
        (B,) curvature in 1/m.
    """
    vx, vy, ax, ay = ego_history[:, -1].unbind(-1)
    speed = torch.sqrt(vx * vx + vy * vy)
    kappa = (vx * ay - vy * ax) / speed.clamp_min(1e-6) ** 3
    return torch.where(speed >= min_speed, kappa, torch.zeros_like(kappa))


def polyline_signed_offset(points: Tensor, polyline: Tensor) -> Tensor:
    """Signed lateral offset of points from a polyline (m; left of its direction positive).

    The offset is taken to the nearest segment; the first segment extends backwards and the last one
    forwards, so points before the start or past the end get their offset from the extended line.

    Args:
        points: (B, N, 2) metres.
        polyline: (B, P, 2) metres, P >= 2, in the same frame.

    Returns:
        (B, N) metres.
    """
    # Component-wise on (B, N, S) grids: reductions over a size-2 axis cost more than the arithmetic here.
    sx, sy = (polyline[:, 1:, 0] - polyline[:, :-1, 0])[:, None], (polyline[:, 1:, 1] - polyline[:, :-1, 1])[:, None]
    rx = points[..., 0:1] - polyline[:, None, :-1, 0]
    ry = points[..., 1:2] - polyline[:, None, :-1, 1]
    along = (rx * sx + ry * sy) / (sx * sx + sy * sy).clamp_min(1e-12)
    # Clamp to the segment, except before the first segment's start and past the last one's end.
    if along.shape[-1] > 1:
        along = torch.cat([along[..., :1].clamp_max(1.0), along[..., 1:-1].clamp(0.0, 1.0),
                           along[..., -1:].clamp_min(0.0)], dim=-1)
    gx, gy = rx - along * sx, ry - along * sy
    dist2, nearest = (gx * gx + gy * gy).min(dim=-1)
    side = torch.gather(sx * ry - sy * rx, 2, nearest[..., None]).squeeze(-1)
    dist = dist2.sqrt()
    return torch.where(side < 0, -dist, dist)
