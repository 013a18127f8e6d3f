"""Reported values as masked means of per-sample columns."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from redlight.data.targets import capped_stop_line
from redlight.kinematics import DT

SAMPLED = "sampled_frame"
"""The population column: True on the evenly spread frames, False on the extra decision frames of synthetic
val/test (``decision_frame``). Every columns function provides it (``sampled_frames``)."""


@dataclass(frozen=True)
class Spec:
    """A reported number: mean of column ``value`` over the frames where every mask column is True.

    With ``weight`` (a column name, non-negative) it is the ratio estimator Σ value / Σ weight over those
    frames instead (``n`` stays their count): the sequence bootstrap then resamples numerator and denominator
    together, as it does for a mean (whose weight is 1 per frame).

    ``population`` "sampled" (the default) also requires ``SAMPLED``: the overall metrics keep the evenly
    spread frames as their population. "all" counts the decision frames too (the decision slices, which
    those frames exist for). ``higher_is_better`` orients paired comparisons.
    """

    key: str
    value: str
    masks: tuple[str, ...]
    higher_is_better: bool = False
    population: str = "sampled"
    weight: str | None = None

    def __post_init__(self):
        if self.population not in ("sampled", "all"):
            raise ValueError(f"metric {self.key}: population {self.population!r}, expected 'sampled' or 'all'")

    @property
    def mask_columns(self) -> tuple[str, ...]:
        """Every column the frame must have True: ``masks`` and, for the sampled population, ``SAMPLED``."""
        return self.masks + ((SAMPLED,) if self.population == "sampled" else ())


def sampled_frames(batch: dict, like: Tensor) -> Tensor:
    """(B,) bool: not a decision frame. A batch without ``decision_frame`` (a hand-built one) is all sampled."""
    flag = batch.get("decision_frame")
    if flag is None:
        return torch.ones(like.shape[0], dtype=torch.bool, device=like.device)
    return ~flag.to(like.device).bool()


def spec_mask(columns: dict[str, Tensor], spec: Spec) -> Tensor:
    mask = torch.ones_like(columns[spec.value], dtype=torch.bool)
    for name in spec.mask_columns:
        mask = mask & columns[name].bool()
    return mask


def spec_denominator(columns: dict[str, Tensor], spec: Spec, mask: Tensor) -> Tensor:
    """(B,) float64: each frame's share of the spec's denominator, the mask (a mean) or weight x mask."""
    if spec.weight is None:
        return mask.double()
    weight = torch.nan_to_num(columns[spec.weight].double())
    return torch.where(mask, weight, torch.zeros_like(weight))


def summarize(columns: dict[str, Tensor], specs: list[Spec]) -> dict[str, Tensor]:
    """``{key: mean (or ratio), key + '/n': count}`` for each spec; a key with no eligible frame (or a zero
    denominator) is NaN."""
    out: dict[str, Tensor] = {}
    for spec in specs:
        mask = spec_mask(columns, spec)
        n = mask.sum()
        values = columns[spec.value].double()
        total = torch.where(mask, values, torch.zeros_like(values)).sum()
        den = spec_denominator(columns, spec, mask).sum()
        nan = torch.full_like(total, float("nan"))
        out[spec.key] = torch.where(den > 0, total / den.clamp_min(1e-300), nan).float()
        out[f"{spec.key}/n"] = n.long()
    return out


def horizon_valid(future_mask: Tensor, horizon_s: int) -> Tensor:
    """Frames whose first 10·H steps are all valid: (B,) bool."""
    steps = int(round(horizon_s / DT))
    return future_mask[:, :steps].all(dim=1) & (future_mask.shape[1] >= steps)


def tl_slice(batch: dict, targets) -> Tensor:
    """The TL slice: a resolved light (green or red) or a capped stop line. (B,) bool."""
    capped = capped_stop_line(batch["stop_line_present"], batch["stop_line_rho"], targets)
    return (batch["tl_state"] != 0) | capped
