"""ADE/FDE on the TL and non-TL slices, scenario-bucketed ADE, and how much of a curve the plan turns.

``path/curve_gain@Hs``: on frames whose expert future moves at least ``MetricConfig.curve_min_lateral_m``
sideways by H seconds (ego frame: the road curves), Σ (the plan's lateral position at H, signed towards the
expert's side) / Σ |the expert's lateral position at H|. 1: the plan turns as far as the road; below 1 it
under-steers, above 1 it over-steers (its direction flag orients under-steer, the failure measured). ADE
hides the direction of an error; the gain keeps it, because an under-steering plan is what compounds in
closed loop (measured on the 2x2: the conditions with the lower gain leave the road more, docs/results.md).
``path/curve_lateral_error@Hs`` on the same frames: Σ |plan's lateral - expert's lateral| at H /
Σ |expert's lateral| (lower is better).

``path/curve_entry_gain@Hs`` and ``path/curve_entry_lateral_error@Hs``: the same on the curve frames whose
history drives straight (|κ| of the last history rows at most ``MetricConfig.curve_entry_max_history_curvature``,
below every arc of the world). The world's curves are arcs of constant curvature, so on the other curve frames
a plan that only continues the vehicle's current curvature scores a gain of about 1 (measured: 1.05 at 2 s on
the test split) without reading the road; on curve entries it scores 0, so only the route or the camera helps.
"""

from __future__ import annotations

import torch
from torch import Tensor

from redlight.kinematics import DT, history_curvature, positions, step_curvature
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.summary import SAMPLED, Spec, horizon_valid, sampled_frames, summarize, tl_slice
from redlight.reweighting import trigger_masks

BUCKETS = ("stationary", "low_speed", "medium_speed", "high_speed", "low_curvature", "high_curvature",
           "future_decel", "future_accel", "future_high_curvature")
SLICES = ("tl", "nontl")


def displacement_specs(cfg: MetricConfig) -> list[Spec]:
    """The displacement table's specs for the horizons in ``cfg``."""
    specs = []
    for h in cfg.ade_horizons_s:
        for sl in SLICES:
            specs.append(Spec(f"{sl}/ade@{h}s", f"ade@{h}s", (f"valid@{h}s", sl)))
            specs.append(Spec(f"{sl}/fde@{h}s", f"fde@{h}s", (f"valid@{h}s", sl)))
    for h in cfg.curve_horizons_s:
        for name, masks in (("curve", (f"curve@{h}s",)), ("curve_entry", (f"curve@{h}s", "straight_history"))):
            specs.append(Spec(f"path/{name}_gain@{h}s", f"curve_turn@{h}s", masks, higher_is_better=True,
                              weight=f"curve_expert@{h}s"))
            specs.append(Spec(f"path/{name}_lateral_error@{h}s", f"curve_error@{h}s", masks,
                              weight=f"curve_expert@{h}s"))
    h = cfg.bucket_horizon_s
    for sl in SLICES:
        for bucket in (*BUCKETS, "overall"):
            masks = (f"valid@{h}s", sl) + (() if bucket == "overall" else (f"bucket/{bucket}",))
            specs.append(Spec(f"bucket/{sl}/{bucket}/ade@{h}s", f"ade@{h}s", masks))
    return specs


DISPLACEMENT_SPECS = displacement_specs(MetricConfig())


def current_curvature(batch: dict, cfg: MetricConfig) -> Tensor:
    """|κ| (1/m) of the ego history's last rows (``kinematics.history_curvature``; 0 below ``speed_low``). (B,)"""
    return history_curvature(batch["ego_history"].float(), min_speed=cfg.speed_low).abs()


def scenario_buckets(batch: dict, cfg: MetricConfig, kappa_now: Tensor | None = None) -> dict[str, Tensor]:
    """One kinematic mining pass over the ground truth. Buckets overlap. Each (B,) bool. ``kappa_now``:
    ``current_curvature`` when the caller has it."""
    v0 = batch["v0"].float()
    delta, mask = batch["future_delta"].float(), batch["future_mask"].bool()
    kappa_now = current_curvature(batch, cfg) if kappa_now is None else kappa_now
    kappa, k_valid = step_curvature(delta, mask, min_speed=cfg.speed_low)
    future_kappa = torch.where(k_valid, kappa.abs(), torch.zeros_like(kappa)).amax(dim=1)
    triggers = trigger_masks(delta, mask, v0, cfg.triggers, weighters=["dccl", "accl"])
    return {
        "stationary": v0 < cfg.speed_low,
        "low_speed": (v0 >= cfg.speed_low) & (v0 < cfg.speed_medium),
        "medium_speed": (v0 >= cfg.speed_medium) & (v0 < cfg.speed_high),
        "high_speed": v0 >= cfg.speed_high,
        "low_curvature": kappa_now <= cfg.curvature_threshold,
        "high_curvature": kappa_now > cfg.curvature_threshold,
        "future_decel": triggers["dccl"],
        "future_accel": triggers["accl"],
        "future_high_curvature": future_kappa > cfg.curvature_threshold,
    }


def displacement_columns(pred_delta: Tensor, batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Per-sample ADE/FDE at each horizon, validity, slice and bucket membership, and for each curve horizon
    the curve-frame mask, the plan's signed lateral position, the expert's |lateral position| and their
    difference (m), with whether the history drives straight. All (B,).

    Args:
        pred_delta: (B, 50, 2) predicted displacements (m).
        batch: ground truth and slice fields of the contract.
    """
    gt = positions(batch["future_delta"].float())
    pred = positions(pred_delta.float())
    err = torch.linalg.vector_norm(pred - gt, dim=-1)
    cols: dict[str, Tensor] = {}
    for h in sorted({*cfg.ade_horizons_s, cfg.bucket_horizon_s}):
        steps = int(round(h / DT))
        cols[f"ade@{h}s"] = err[:, :steps].mean(dim=1)
        cols[f"fde@{h}s"] = err[:, steps - 1]
        cols[f"valid@{h}s"] = horizon_valid(batch["future_mask"].bool(), h)
    kappa_now = current_curvature(batch, cfg)
    cols["straight_history"] = kappa_now <= cfg.curve_entry_max_history_curvature
    for h in cfg.curve_horizons_s:
        step = int(round(h / DT)) - 1
        expert_lateral, plan_lateral = gt[:, step, 1], pred[:, step, 1]
        cols[f"curve@{h}s"] = (horizon_valid(batch["future_mask"].bool(), h)
                               & (expert_lateral.abs() >= cfg.curve_min_lateral_m))
        cols[f"curve_turn@{h}s"] = plan_lateral * torch.sign(expert_lateral)
        cols[f"curve_expert@{h}s"] = expert_lateral.abs()
        cols[f"curve_error@{h}s"] = (plan_lateral - expert_lateral).abs()
    tl = tl_slice(batch, cfg.targets)
    cols["tl"], cols["nontl"] = tl, ~tl
    for name, member in scenario_buckets(batch, cfg, kappa_now).items():
        cols[f"bucket/{name}"] = member
    cols[SAMPLED] = sampled_frames(batch, tl)
    return cols


def displacement(pred_delta: Tensor, batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Functional twin of ``DisplacementMetrics``: ``{'tl/ade@3s': ..., 'tl/ade@3s/n': ..., ...}``."""
    return summarize(displacement_columns(pred_delta, batch, cfg), displacement_specs(cfg))
