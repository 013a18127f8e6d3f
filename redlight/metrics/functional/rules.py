"""Open-loop rule compliance on the TL slice: red-light overshoot, green-light false stop, stop-line
velocity error. Each has its own eligibility; crossing is the contract's definition."""

from __future__ import annotations

import torch
from torch import Tensor

from redlight.data.schema import TL_GREEN, TL_RED
from redlight.data.targets import capped_stop_line, signed_distance_past_line
from redlight.kinematics import DT, positions, step_speeds
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.summary import Spec, horizon_valid, summarize

RULE_SPECS = [
    Spec("rule/red_overshoot", "red_overshoot", ("red_overshoot_eligible",)),
    Spec("rule/green_false_stop", "green_false_stop", ("green_false_stop_eligible",)),
    Spec("rule/stopline_vel_err", "stopline_vel_err", ("stopline_vel_eligible",)),
]


def rule_columns(pred_delta: Tensor, batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Per-sample eligibility and outcome of each rule. All (B,).

    Frames count only if their first ``rule_horizon_s`` seconds are valid, so "the ground truth never
    crosses" and "the ground truth proceeds" are decided on the whole horizon.

    - Red-light overshoot: eligible if ``tl_state`` is red, the capped stop line is present with rho > 0 and
      the ground truth never crosses it; event if the prediction crosses at any step within the horizon.
    - Green-light false stop: eligible if ``tl_state`` is green and the ground-truth speed stays >=
      ``stop_speed``; event if the predicted speed drops below ``stop_speed`` at any step.
    - Stop-line velocity error: eligible if the capped stop line is present with rho > 0. t* is the ground
      truth's first crossing step, else its step of closest approach; value |ŝ_t* - s_t*| (m/s).
    """
    steps = int(round(cfg.rule_horizon_s / DT))
    gt_delta = batch["future_delta"].float()[:, :steps]
    pr_delta = pred_delta.float()[:, :steps]
    valid = horizon_valid(batch["future_mask"].bool(), cfg.rule_horizon_s)
    rho = batch["stop_line_rho"].float()
    sincos = batch["stop_line_sincos"].float()
    line_ahead = capped_stop_line(batch["stop_line_present"], rho, cfg.targets) & (rho > 0)

    gt_past = signed_distance_past_line(positions(gt_delta), rho, sincos)
    pr_past = signed_distance_past_line(positions(pr_delta), rho, sincos)
    gt_crosses = (gt_past > 0).any(dim=1)
    red = batch["tl_state"] == TL_RED
    green = batch["tl_state"] == TL_GREEN

    gt_speed, pr_speed = step_speeds(gt_delta), step_speeds(pr_delta)
    first_cross = torch.argmax((gt_past > 0).int(), dim=1)
    closest = torch.argmin(gt_past.abs(), dim=1)
    t_star = torch.where(gt_crosses, first_cross, closest)
    vel_err = (pr_speed.gather(1, t_star[:, None]) - gt_speed.gather(1, t_star[:, None])).abs()[:, 0]
    return {
        "red_overshoot_eligible": valid & red & line_ahead & ~gt_crosses,
        "red_overshoot": (pr_past > 0).any(dim=1).float(),
        "green_false_stop_eligible": valid & green & (gt_speed.amin(dim=1) >= cfg.stop_speed),
        "green_false_stop": (pr_speed < cfg.stop_speed).any(dim=1).float(),
        "stopline_vel_eligible": valid & line_ahead,
        "stopline_vel_err": vel_err,
    }


def rule_compliance(pred_delta: Tensor, batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Functional twin of ``RuleComplianceMetrics``: rates and the mean error, each with ``/n``."""
    return summarize(rule_columns(pred_delta, batch, cfg), RULE_SPECS)
