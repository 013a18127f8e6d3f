"""Comfort (beyond the paper): predicted vs ground-truth jerk RMS and max deceleration, per slice."""

from __future__ import annotations

from torch import Tensor

from redlight.kinematics import DT, speeds_with_v0
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.summary import SAMPLED, Spec, horizon_valid, sampled_frames, summarize, tl_slice

COMFORT_SPECS = [
    Spec(f"comfort/{sl}/{who}_{what}", f"{who}_{what}", ("comfort_valid", sl))
    for sl in ("tl", "nontl") for who in ("pred", "gt") for what in ("jerk_rms", "max_decel")
]


def _profile(delta: Tensor, v0: Tensor) -> tuple[Tensor, Tensor]:
    speeds = speeds_with_v0(delta, v0)[:, 1:]
    accel = (speeds[:, 1:] - speeds[:, :-1]) / DT
    jerk = (accel[:, 1:] - accel[:, :-1]) / DT
    return jerk.pow(2).mean(dim=1).sqrt(), (-accel.amin(dim=1)).clamp_min(0.0)


def comfort_columns(pred_delta: Tensor, batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Per-sample longitudinal jerk RMS (m/s³) and max deceleration (m/s², positive) over the rule horizon."""
    steps = int(round(cfg.rule_horizon_s / DT))
    v0 = batch["v0"].float()
    pj, pd = _profile(pred_delta.float()[:, :steps], v0)
    gj, gd = _profile(batch["future_delta"].float()[:, :steps], v0)
    tl = tl_slice(batch, cfg.targets)
    return {"pred_jerk_rms": pj, "pred_max_decel": pd, "gt_jerk_rms": gj, "gt_max_decel": gd,
            "comfort_valid": horizon_valid(batch["future_mask"].bool(), cfg.rule_horizon_s), "tl": tl,
            "nontl": ~tl, SAMPLED: sampled_frames(batch, v0)}


def comfort(pred_delta: Tensor, batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Functional twin of ``ComfortMetrics``."""
    return summarize(comfort_columns(pred_delta, batch, cfg), COMFORT_SPECS)
