"""Open-loop rule compliance on the TL slice: red-light overshoot, green-light false stop, stop-line
velocity error. Each has its own eligibility; crossing is the contract's definition."""

from __future__ import annotations

import torch
from torch import Tensor

from redlight.data.schema import TL_GREEN, TL_RED
from redlight.data.targets import capped_stop_line, signed_distance_past_line
from redlight.kinematics import DT, history_backward_accelerations, positions, step_speeds
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.summary import SAMPLED, Spec, horizon_valid, sampled_frames, summarize

LIGHT_PHASES = ("amber", "red")
"""A red ``tl_state``'s two phases (``tl_amber``), the slices of the red decision frames."""
EGO_STATES = ("at_rest", "braking", "decision")
"""The ego's state at t0, from its inputs only: at rest (v0 below ``stop_speed``), moving and already braking
in its history, or moving without braking (a decision frame: only the light can tell what comes next)."""
RULE_SPECS = [
    Spec("rule/red_overshoot", "red_overshoot", ("red_overshoot_eligible",)),
    Spec("rule/green_false_stop", "green_false_stop", ("green_false_stop_eligible",)),
    Spec("rule/stopline_vel_err", "stopline_vel_err", ("stopline_vel_eligible",)),
    # Decision slices: where the ego's own history does not already hold the outcome. They count the extra
    # decision frames of synthetic val/test too (population "all"), which exist to fill them.
    Spec("rule/decision/red_overshoot", "red_overshoot", ("red_overshoot_eligible", "state_decision"),
         population="all"),
    Spec("rule/decision/green_false_stop", "green_no_launch", ("green_launch_eligible",), population="all"),
    Spec("rule/red_wait_creep", "red_wait_creep", ("red_wait_eligible",), population="all"),
    Spec("rule/decision/keep_speed_crosses", "keep_speed_crosses", ("red_overshoot_eligible", "state_decision"),
         population="all"),
    # The red decision frames split by the phase the light shows: amber, where the expert stops only when it
    # can do so comfortably, and red, where it always stops. Empty for data without ``tl_amber``.
    *[Spec(f"rule/decision/{phase}/red_overshoot", "red_overshoot",
           ("red_overshoot_eligible", "state_decision", f"phase_{phase}"), population="all")
      for phase in LIGHT_PHASES],
    # The breakdown by state behind them (the report's explanations).
    *[Spec(f"rule/state/{state}/red_overshoot", "red_overshoot", ("red_overshoot_eligible", f"state_{state}"))
      for state in EGO_STATES],
    *[Spec(f"rule/state/{state}/green_false_stop", "green_false_stop", ("green_false_stop_eligible", f"state_{state}"))
      for state in EGO_STATES[1:]],  # a frame at rest never has a ground truth that keeps moving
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
    - The ego's state at t0 (``state_*``): ``at_rest`` if v0 < ``stop_speed``; else ``braking`` if a history
      step within the last ``decision_history_s`` decelerates below ``decision_brake_accel`` (from the
      history's velocities), else ``decision``.
    - Green launch (decision green false stop): eligible if green, at rest at t0 and the ground truth reaches
      ``stop_speed`` within the horizon; event if the prediction never does.
    - The light's phase (``phase_amber``, ``phase_red``): a red ``tl_state`` that ``tl_amber`` says is amber,
      or is not; both False where the batch has no ``tl_amber``.
    - Red-wait creep: eligible if red, at rest at t0 and the ground truth holds: it stays below
      ``stop_speed`` for the whole horizon and travels at most ``creep_travel_m`` (below ``stop_speed`` alone
      the expert still rolls up to its line on 21% of world v4's test frames: it would "creep" itself); event
      if the predicted travel over the horizon exceeds ``creep_travel_m``.
    - ``keep_speed_crosses``: whether driving on at v0 straight ahead for the horizon would cross the line
      (the share a policy that ignores the light would overshoot; the bar for a swapped-light probe).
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
    at_rest = batch["v0"].float() < cfg.stop_speed
    recent = max(1, int(round(cfg.decision_history_s / DT)))
    braking = ~at_rest & (history_backward_accelerations(batch["ego_history"])[:, -recent:]
                          < cfg.decision_brake_accel).any(dim=1)
    gt_launches = (gt_speed >= cfg.stop_speed).any(dim=1)
    # The baseline a decision is judged against: carry on at v0 straight ahead for the horizon.
    ahead = batch["v0"].float()[:, None] * DT * torch.arange(1, steps + 1, device=rho.device, dtype=rho.dtype)
    keep_speed = torch.stack([ahead, torch.zeros_like(ahead)], dim=-1)
    keep_speed_crosses = (signed_distance_past_line(keep_speed, rho, sincos) > 0).any(dim=1)
    if "tl_amber" in batch:
        amber = batch["tl_amber"].bool()
        phase_amber, phase_red = red & amber, red & ~amber
    else:  # the phase is unknown: neither slice has a frame
        phase_amber = phase_red = torch.zeros_like(red)
    return {
        "phase_amber": phase_amber,
        "phase_red": phase_red,
        "state_at_rest": at_rest,
        "state_braking": braking,
        "state_decision": ~at_rest & ~braking,
        "green_launch_eligible": valid & green & at_rest & gt_launches,
        "green_no_launch": (pr_speed < cfg.stop_speed).all(dim=1).float(),
        "red_wait_eligible": valid & red & at_rest & ~gt_launches & (gt_speed.sum(dim=1) * DT <= cfg.creep_travel_m),
        "red_wait_creep": (pr_speed.sum(dim=1) * DT > cfg.creep_travel_m).float(),
        "red_overshoot_eligible": valid & red & line_ahead & ~gt_crosses,
        "red_overshoot": (pr_past > 0).any(dim=1).float(),
        "keep_speed_crosses": keep_speed_crosses.float(),
        "green_false_stop_eligible": valid & green & (gt_speed.amin(dim=1) >= cfg.stop_speed),
        "green_false_stop": (pr_speed < cfg.stop_speed).any(dim=1).float(),
        "stopline_vel_eligible": valid & line_ahead,
        "stopline_vel_err": vel_err,
        SAMPLED: sampled_frames(batch, at_rest),
    }


def rule_compliance(pred_delta: Tensor, batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Functional twin of ``RuleComplianceMetrics``: rates and the mean error, each with ``/n``."""
    return summarize(rule_columns(pred_delta, batch, cfg), RULE_SPECS)
