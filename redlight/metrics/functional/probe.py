"""The counterfactual rule probe (beyond the paper, which could show agreement but not causal use).

For frames that carry ``images_swapped`` (synthetic val/test frames with a resolved ego-relevant light,
re-rendered with that light's colour swapped, every other input identical), the policy is run on both
versions. A policy that uses the light drives further when the light it sees is green, overshoots a red
light only when it sees green, and changes its stop/go decision; an aux head that reads the pixels
changes its colour. A policy blind to the light gives zeros.

Predictions: ``future_delta`` and ``swapped_future_delta`` (B, 50, 2) m; with a TL head also
``tl_color_logit`` and ``swapped_tl_color_logit`` (B,). Rows without a counterfactual (``has_swapped``
False, or a batch without the key: real logs) are never eligible, so such data reports n = 0.
"""

from __future__ import annotations

import torch
from torch import Tensor

from redlight.data.schema import TL_GREEN, TL_RED
from redlight.kinematics import DT, step_speeds
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.rules import rule_columns
from redlight.metrics.functional.summary import SAMPLED, Spec, horizon_valid, summarize

H = "@5s"
PROBE_SPECS = [
    Spec(f"probe/travel_delta{H}", "travel_green_minus_red", ("probe_valid",), higher_is_better=True),
    Spec("probe/red_overshoot/original", "overshoot_original", ("probe_overshoot_eligible",)),
    Spec("probe/red_overshoot/swapped", "overshoot_swapped", ("probe_overshoot_eligible",), higher_is_better=True),
    Spec("probe/decision_flip", "decision_flip", ("probe_valid",), higher_is_better=True),
    Spec("probe/aux_color_flip", "aux_color_flip", ("probe_valid", "has_tl_head"), higher_is_better=True),
    Spec("probe/aux_p_red/red", "p_red_original", ("probe_red", "has_tl_head"), higher_is_better=True),
    Spec("probe/aux_p_red/red_swapped", "p_red_swapped", ("probe_red", "has_tl_head")),
    Spec("probe/aux_p_red/green", "p_red_original", ("probe_green", "has_tl_head")),
    Spec("probe/aux_p_red/green_swapped", "p_red_swapped", ("probe_green", "has_tl_head"), higher_is_better=True),
    # The decision slice (moving, not yet braking: rules.EGO_STATES): where only the light tells stop from go.
    # They count the extra decision frames of synthetic val/test too (population "all").
    Spec(f"probe/decision/travel_delta{H}", "travel_green_minus_red", ("probe_valid", "probe_decision"),
         higher_is_better=True, population="all"),
    Spec("probe/decision/red_overshoot/original", "overshoot_original", ("probe_overshoot_eligible", "probe_decision"),
         population="all"),
    Spec("probe/decision/red_overshoot/swapped", "overshoot_swapped", ("probe_overshoot_eligible", "probe_decision"),
         higher_is_better=True, population="all"),
    Spec("probe/decision/keep_speed_crosses", "keep_speed_crosses", ("probe_overshoot_eligible", "probe_decision"),
         population="all"),
]
"""``travel_delta@5s``: predicted 5 s path length with the light green minus with it red (m).
``red_overshoot/original`` vs ``/swapped``: red-overshoot rate on the eligible red frames as rendered, and
with the light shown green. ``decision_flip``: the share of frames whose stop/go decision (stop = the
plan ends the 5 s horizon at rest: ``plan_ends_at_rest``) differs between the two.
``decision/keep_speed_crosses``: the share of the decision slice's eligible frames that driving on at v0 would
cross (what ``decision/red_overshoot/swapped`` of a policy that goes on green should approach).
``aux_color_flip``: the share whose predicted colour (red if the colour logit > 0) differs.
``aux_p_red/*``: mean predicted red probability on red (resp. green) frames as rendered and swapped."""


END_WINDOW_STEPS = 5
"""The stop/go decision reads the plan's mean speed over its last 0.5 s."""


def plan_ends_at_rest(delta: Tensor, cfg: MetricConfig) -> Tensor:
    """(B,) bool: the plan (B, T, 2) m ends the horizon at rest (mean speed over its last ``END_WINDOW_STEPS``
    below ``stop_speed``). A plan that starts at rest and launches is a "go"; before, "stop" meant "drops
    below stop_speed at any step", which every plan from rest does at its first step, so a red wait that
    launches only when shown green never counted as a flip."""
    return step_speeds(delta)[:, -END_WINDOW_STEPS:].mean(dim=1) < cfg.stop_speed


def probe_columns(preds: dict[str, Tensor], batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Per-sample probe columns. All (B,); see ``PROBE_SPECS``."""
    tl = batch["tl_state"]
    b, device = tl.shape[0], tl.device
    steps = int(round(cfg.rule_horizon_s / DT))
    has = batch.get("has_swapped")
    has = torch.zeros(b, dtype=torch.bool, device=device) if has is None else has.bool()
    if "swapped_future_delta" not in preds:
        has = torch.zeros_like(has)
    original = preds["future_delta"].float()
    swapped = preds.get("swapped_future_delta", original).float()
    red, green = tl == TL_RED, tl == TL_GREEN
    valid = has & horizon_valid(batch["future_mask"].bool(), cfg.rule_horizon_s) & (red | green)
    travel_o = step_speeds(original[:, :steps]).sum(1) * DT
    travel_s = step_speeds(swapped[:, :steps]).sum(1) * DT
    stop_o, stop_s = plan_ends_at_rest(original[:, :steps], cfg), plan_ends_at_rest(swapped[:, :steps], cfg)
    rules_o, rules_s = rule_columns(original, batch, cfg), rule_columns(swapped, batch, cfg)
    cols = {
        "probe_valid": valid,
        "probe_decision": valid & rules_o["state_decision"],
        "probe_red": valid & red,
        "probe_green": valid & green,
        "travel_green_minus_red": torch.where(red, travel_s - travel_o, travel_o - travel_s),
        "probe_overshoot_eligible": valid & rules_o["red_overshoot_eligible"],
        "overshoot_original": rules_o["red_overshoot"],
        "overshoot_swapped": rules_s["red_overshoot"],
        "decision_flip": (stop_o != stop_s).float(),
        "keep_speed_crosses": rules_o["keep_speed_crosses"],
        SAMPLED: rules_o[SAMPLED],
    }
    has_head = "tl_color_logit" in preds and "swapped_tl_color_logit" in preds
    cols["has_tl_head"] = torch.full((b,), has_head, dtype=torch.bool, device=device)
    if has_head:
        p_o = torch.sigmoid(preds["tl_color_logit"].float())
        p_s = torch.sigmoid(preds["swapped_tl_color_logit"].float())
        cols.update(p_red_original=p_o, p_red_swapped=p_s, aux_color_flip=((p_o > 0.5) != (p_s > 0.5)).float())
    else:
        zeros = torch.zeros(b, device=device)
        cols.update(p_red_original=zeros, p_red_swapped=zeros, aux_color_flip=zeros)
    return cols


def counterfactual_probe(preds: dict[str, Tensor], batch: dict,
                         cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Functional twin of ``CounterfactualProbe``: each key with ``/n``; n = 0 without swapped frames."""
    return summarize(probe_columns(preds, batch, cfg), PROBE_SPECS)
