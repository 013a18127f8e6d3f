"""Losses: the primary trajectory terms, the auxiliary rule-token terms, and their total.

Pure functions of (model outputs, batch, config). Every reduction goes through ``weighted_masked_mean`` so
that each term is exact under DDP. Behavior weights apply to the trajectory terms only. With BR off and both
aux tasks off, the total is exactly the primary masked-mean loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from redlight.data.targets import TargetConfig, capped_stop_line, tl_is_red, tl_presence
from redlight.errors import ConfigError
from redlight.model.action_decoder import DecoderConfig, motion_targets
from redlight.reweighting import ReweightingConfig, behavior_weights, weighted_masked_mean


@dataclass
class PrimaryLossConfig:
    """Coefficients of the trajectory terms.

    Attributes:
        displacement: per-step displacement regression (SmoothL1 summed over x, y; metres).
        accel_ce: cross-entropy over the acceleration bins.
        heading_ce: cross-entropy over the heading-change bins.
        smooth_l1_beta: SmoothL1 transition point (m).
        recovery_weight: factor on the trajectory terms' sample weight of a recovery frame
            (``recovery_frame``; WorldConfig.recovery). 1 treats it as any logged frame; ChauffeurNet
            down-weights its perturbed examples' imitation loss (1/10) so they teach the way back without
            outweighing the log.
    """

    displacement: float = 1.0
    accel_ce: float = 0.1
    heading_ce: float = 0.1
    smooth_l1_beta: float = 0.1
    recovery_weight: float = 1.0

    def __post_init__(self):
        if self.recovery_weight < 0:
            raise ConfigError(f"loss.primary.recovery_weight={self.recovery_weight}: must be >= 0")


@dataclass
class AuxLossConfig:
    """Coefficients of the aux terms (all >= 0). Paper names: λ_p, λ_c, λ_d, λ_o, λ_circ.

    Attributes:
        tl_presence: λ_p of the TL task: BCE on light presence.
        tl_color: λ_c: BCE red vs green, only where a light is present.
        sl_presence: λ_p of the SL task: BCE on capped stop-line presence.
        sl_distance: λ_d: SmoothL1(rho_hat, rho / 40) on capped-present frames.
        sl_orientation: λ_o: SmoothL1((sin, cos)_hat, (sin, cos)) on capped-present frames.
        sl_circle: λ_circ: (||û||² - 1)² on every frame.
    """

    tl_presence: float = 1.0
    tl_color: float = 1.0
    sl_presence: float = 1.0
    sl_distance: float = 1.0
    sl_orientation: float = 0.5
    sl_circle: float = 0.1

    def __post_init__(self):
        for name, value in vars(self).items():
            if value < 0:
                raise ConfigError(f"aux_loss.{name}={value}: coefficients must be >= 0")


@dataclass
class LossConfig:
    """Everything the total loss needs.

    Attributes:
        primary: trajectory-term coefficients.
        aux: aux-term coefficients.
        reweighting: behavioral reweighting (``weighters: []`` = BR off).
        targets: target rules (corridor, angle, cap).
    """

    primary: PrimaryLossConfig = field(default_factory=PrimaryLossConfig)
    aux: AuxLossConfig = field(default_factory=AuxLossConfig)
    reweighting: ReweightingConfig = field(default_factory=ReweightingConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)


def primary_losses(out: dict, batch: dict, weights: Tensor, cfg: PrimaryLossConfig,
                   decoder: DecoderConfig) -> dict[str, Tensor]:
    """Per-step trajectory terms, each reduced with ``weighted_masked_mean`` over valid steps.

    Args:
        out: decoder outputs: ``delta`` (B, T, 2) m, ``accel_logits`` (B, T, A), ``heading_logits`` (B, T, H).
        batch: ``future_delta`` (B, T, 2), ``future_mask`` (B, T), ``v0`` (B,).
        weights: (B,) behavior weights (ones when BR is off).
    """
    target = batch["future_delta"].float()
    mask = batch["future_mask"]
    acc_t, head_t = motion_targets(target, batch["v0"].float(), decoder)
    reg = F.smooth_l1_loss(out["delta"].float(), target, reduction="none", beta=cfg.smooth_l1_beta).sum(-1)
    acc = F.cross_entropy(out["accel_logits"].float().transpose(1, 2), acc_t, reduction="none")
    head = F.cross_entropy(out["heading_logits"].float().transpose(1, 2), head_t, reduction="none")
    return {
        "displacement": weighted_masked_mean(reg, mask, weights),
        "accel_ce": weighted_masked_mean(acc, mask, weights),
        "heading_ce": weighted_masked_mean(head, mask, weights),
    }


def _all(batch_size: int, device) -> Tensor:
    return torch.ones(batch_size, dtype=torch.bool, device=device)


def aux_losses(out: dict, batch: dict, cfg: AuxLossConfig, targets: TargetConfig) -> dict[str, Tensor]:
    """Aux terms for whichever heads produced outputs. Gated terms reduce over their positives with a global
    (DDP) denominator; with no positives anywhere they are a zero that still depends on the head output, so
    every rank runs the same collectives and every head parameter receives a (zero) gradient."""
    losses: dict[str, Tensor] = {}
    # A frame converted without a map has unknown light and stop-line targets: no aux term reads it.
    known = batch.get("rules_known")
    if "tl_presence_logit" in out:
        present = tl_presence(batch["tl_state"])
        everyone = _all(present.shape[0], present.device) if known is None else known.to(present.device).bool()
        present = present & everyone
        bce_p = F.binary_cross_entropy_with_logits(out["tl_presence_logit"], present.float(), reduction="none")
        bce_c = F.binary_cross_entropy_with_logits(out["tl_color_logit"], tl_is_red(batch["tl_state"]),
                                                   reduction="none")
        losses["tl_presence"] = weighted_masked_mean(bce_p, everyone)
        losses["tl_color"] = weighted_masked_mean(bce_c, present)
    if "sl_presence_logit" in out:
        rho = batch["stop_line_rho"].float()
        capped = capped_stop_line(batch["stop_line_present"], rho, targets)
        everyone = _all(capped.shape[0], capped.device) if known is None else known.to(capped.device).bool()
        capped = capped & everyone
        bce = F.binary_cross_entropy_with_logits(out["sl_presence_logit"], capped.float(), reduction="none")
        dist = F.smooth_l1_loss(out["sl_rho_hat"], rho / targets.cap_distance, reduction="none")
        orient_hat = out["sl_orient_hat"]
        orient = F.smooth_l1_loss(orient_hat, batch["stop_line_sincos"].float(), reduction="none").sum(-1)
        circle = (orient_hat.pow(2).sum(-1) - 1.0).pow(2)
        losses["sl_presence"] = weighted_masked_mean(bce, everyone)
        losses["sl_distance"] = weighted_masked_mean(dist, capped)
        losses["sl_orientation"] = weighted_masked_mean(orient, capped)
        losses["sl_circle"] = weighted_masked_mean(circle, everyone)
    return losses


def total_loss(out: dict, batch: dict, cfg: LossConfig, decoder: DecoderConfig) -> dict[str, Tensor]:
    """L = Σ λ·primary + Σ λ·aux. Returns ``loss``, each unscaled component, and ``weights`` (B,)."""
    weights = behavior_weights(batch["future_delta"].float(), batch["future_mask"], batch["v0"].float(),
                               cfg.reweighting, fields=batch)
    if cfg.primary.recovery_weight != 1.0 and "recovery_frame" in batch:
        recovery = batch["recovery_frame"].to(weights.device).bool()
        weights = torch.where(recovery, weights * cfg.primary.recovery_weight, weights)
    parts = primary_losses(out, batch, weights, cfg.primary, decoder)
    loss = (cfg.primary.displacement * parts["displacement"] + cfg.primary.accel_ce * parts["accel_ce"]
            + cfg.primary.heading_ce * parts["heading_ce"])
    aux = aux_losses(out, batch, cfg.aux, cfg.targets)
    for name, value in aux.items():
        loss = loss + getattr(cfg.aux, name) * value
    return {"loss": loss, **parts, **{f"aux_{k}": v for k, v in aux.items()}, "weights": weights}
