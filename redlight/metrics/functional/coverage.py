"""The kinematic coverage diagnostic: how often each trigger fires, and the red-light and near-stop-line
fractions, overall and by TL relevance. Needs no model."""

from __future__ import annotations

from torch import Tensor

from redlight.data.schema import TL_RED
from redlight.data.targets import capped_stop_line
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.summary import SAMPLED, Spec, sampled_frames, summarize
from redlight.reweighting import trigger_masks

COVERAGE_WEIGHTERS = ("dccl", "accl", "rule", "lateral")
TRIGGERS = ("dccl/sustained_decel", "dccl/hard_brake", "dccl/general_slowing", "dccl",
            "accl/launch_from_rest", "accl/hard_accel", "accl/speed_up", "accl",
            "rule/green_launch", "rule/red_stop", "rule/green_go", "rule",
            "lateral/sustained_curvature", "lateral/lane_change", "lateral/heading_change", "lateral")
FRACTIONS = (*TRIGGERS, "red_light", "near_stop_line")
GROUPS = ("all", "tl_relevant", "tl_not_relevant")
COVERAGE_SPECS = [
    Spec(f"coverage/{g}/{f}", f"fires/{f}", () if g == "all" else (g,), higher_is_better=True)
    for g in GROUPS for f in FRACTIONS
]


def coverage_columns(batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Per-sample 0/1 columns of every trigger and fraction, plus the TL-relevance groups."""
    fired = trigger_masks(batch["future_delta"].float(), batch["future_mask"].bool(), batch["v0"].float(),
                          cfg.triggers, weighters=list(COVERAGE_WEIGHTERS), fields=batch)
    relevant = batch["tl_ego_relevant_raw"].bool()
    cols = {f"fires/{name}": fired[name].float() for name in TRIGGERS}
    cols["fires/red_light"] = (batch["tl_state"] == TL_RED).float()
    cols["fires/near_stop_line"] = capped_stop_line(batch["stop_line_present"], batch["stop_line_rho"].float(),
                                                    cfg.targets).float()
    cols["tl_relevant"], cols["tl_not_relevant"] = relevant, ~relevant
    cols[SAMPLED] = sampled_frames(batch, relevant)
    return cols


def coverage(batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Functional twin of ``CoverageMetrics``: fractions in [0, 1] with counts."""
    return summarize(coverage_columns(batch, cfg), COVERAGE_SPECS)

