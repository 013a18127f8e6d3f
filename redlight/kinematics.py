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


def step_curvature(future_delta: Tensor, future_mask: Tensor, min_speed: float = 1.0) -> tuple[Tensor, Tensor]:
    """Path curvature κ_t = Δψ_t / ||Δ_t|| (1/m) for t = 2..T, and where it is defined.

    Defined where both steps are valid and the vehicle moves at least ``min_speed`` m/s on both.

    Returns:
        ``(kappa, valid)``: (B, T-1) 1/m and (B, T-1) bool.
    """
    psi = headings(future_delta)
    dpsi = wrap_angle(psi[:, 1:] - psi[:, :-1])
    length = torch.linalg.vector_norm(future_delta[:, 1:], dim=-1)
    speeds = step_speeds(future_delta)
    moving = (speeds[:, 1:] >= min_speed) & (speeds[:, :-1] >= min_speed)
    valid = future_mask[:, 1:] & future_mask[:, :-1] & moving
    kappa = torch.where(valid, dpsi / length.clamp_min(1e-6), torch.zeros_like(dpsi))
    return kappa, valid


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
