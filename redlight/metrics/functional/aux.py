"""Agreement of the aux heads with the perception targets."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from redlight.data.schema import TL_RED
from redlight.data.targets import capped_stop_line, tl_presence
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.summary import SAMPLED, Spec, sampled_frames, summarize

AUX_SPECS = [
    Spec("aux/tl_presence_acc", "tl_presence_correct", ("has_tl_head",), higher_is_better=True),
    Spec("aux/tl_color_acc", "tl_color_correct", ("has_tl_head", "tl_present"), higher_is_better=True),
    Spec("aux/sl_presence_acc", "sl_presence_correct", ("has_sl_head",), higher_is_better=True),
    Spec("aux/sl_rho_mae", "sl_rho_abs_err", ("has_sl_head", "sl_capped")),
    Spec("aux/sl_orient_mae_deg", "sl_orient_abs_err_deg", ("has_sl_head", "sl_capped")),
]


def aux_columns(outputs: dict[str, Tensor], batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Per-sample correctness and errors of whichever heads exist in ``outputs``. All (B,).

    ``outputs`` holds the rule heads' raw outputs (``tl_presence_logit``, ``tl_color_logit``,
    ``sl_presence_logit``, ``sl_rho_hat`` = rho/40, ``sl_orient_hat`` (B, 2) as (sin, cos)).
    """
    b = batch["tl_state"].shape[0]
    device = batch["tl_state"].device
    zeros = torch.zeros(b, device=device)
    present = tl_presence(batch["tl_state"])
    rho = batch["stop_line_rho"].float()
    capped = capped_stop_line(batch["stop_line_present"], rho, cfg.targets)
    cols = {"tl_present": present, "sl_capped": capped, SAMPLED: sampled_frames(batch, present)}
    has_tl = "tl_presence_logit" in outputs
    has_sl = "sl_presence_logit" in outputs
    # A frame whose targets are unknown (a real log converted without a map, ``rules_known``) scores no head.
    known = batch.get("rules_known")
    known = torch.ones(b, dtype=torch.bool, device=device) if known is None else known.to(device).bool()
    cols["has_tl_head"] = torch.full((b,), has_tl, dtype=torch.bool, device=device) & known
    cols["has_sl_head"] = torch.full((b,), has_sl, dtype=torch.bool, device=device) & known
    if has_tl:
        cols["tl_presence_correct"] = ((outputs["tl_presence_logit"] > 0) == present).float()
        cols["tl_color_correct"] = ((outputs["tl_color_logit"] > 0) == (batch["tl_state"] == TL_RED)).float()
    else:
        cols["tl_presence_correct"] = cols["tl_color_correct"] = zeros
    if has_sl:
        cols["sl_presence_correct"] = ((outputs["sl_presence_logit"] > 0) == capped).float()
        cols["sl_rho_abs_err"] = (outputs["sl_rho_hat"].float() * cfg.targets.cap_distance - rho).abs()
        s_hat, c_hat = outputs["sl_orient_hat"].float().unbind(-1)
        s, c = batch["stop_line_sincos"].float().unbind(-1)
        diff = torch.atan2(s_hat, c_hat) - torch.atan2(s, c)
        cols["sl_orient_abs_err_deg"] = torch.atan2(torch.sin(diff), torch.cos(diff)).abs() * (180.0 / math.pi)
    else:
        cols["sl_presence_correct"] = cols["sl_rho_abs_err"] = cols["sl_orient_abs_err_deg"] = zeros
    return cols


def aux_agreement(outputs: dict[str, Tensor], batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Functional twin of ``AuxAgreementMetrics``. Keys of absent heads are NaN with n = 0."""
    return summarize(aux_columns(outputs, batch, cfg), AUX_SPECS)
