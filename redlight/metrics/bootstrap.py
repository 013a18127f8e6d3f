"""95% confidence intervals by a sequence-level bootstrap, and paired comparisons of two models.

Frames of one sequence are correlated, so the resampling unit is the sequence: each resample draws G
sequences with replacement out of the G present, and every masked mean is recomputed as
Σ_g count_g · S_g / Σ_g count_g · C_g, with S_g and C_g the per-sequence sums of value·mask and of mask
(of weight·mask for a ratio, ``Spec.weight``). All
specs share the same resamples (one (R, G) count matrix, one matmul), which also makes paired differences
between two models scored on the same frames exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from redlight.errors import ConfigError
from redlight.metrics.functional.summary import Spec, spec_denominator, spec_mask


@dataclass(frozen=True)
class BootstrapConfig:
    """Attributes:
    resamples: bootstrap resamples R.
    seed: generator seed (results are deterministic).
    level: two-sided confidence level.
    """

    resamples: int = 1000
    seed: int = 0
    level: float = 0.95


def _group_sums(columns: dict[str, Tensor], specs: list[Spec], inverse: Tensor, n_groups: int):
    sums = torch.zeros(n_groups, len(specs), dtype=torch.float64)
    counts = torch.zeros(n_groups, len(specs), dtype=torch.float64)
    for k, spec in enumerate(specs):
        mask = spec_mask(columns, spec)
        value = torch.nan_to_num(columns[spec.value].double()) * mask.double()
        sums[:, k].index_add_(0, inverse, value)
        counts[:, k].index_add_(0, inverse, spec_denominator(columns, spec, mask))
    return sums, counts


def sequence_sums(columns: dict[str, Tensor], specs: list[Spec]) -> dict[str, Tensor]:
    """Per-sequence sums of every spec: ``groups`` (G,) int64 sequence ids in ascending order, ``sums`` and
    ``counts`` (G, M) float64 over each sequence's frames (Σ value·mask, and Σ mask or for a ratio spec
    Σ weight·mask; M = len(specs)). Every
    masked mean, its bootstrap and any comparison across runs scored on the same sequences follow from these
    (``report/stats.py`` pairs runs and seeds on them)."""
    groups = columns["groups"].cpu()
    if groups.numel() == 0:
        empty = torch.zeros(0, len(specs), dtype=torch.float64)
        return {"groups": torch.zeros(0, dtype=torch.int64), "sums": empty, "counts": empty.clone()}
    unique, inverse = torch.unique(groups, return_inverse=True)
    sums, counts = _group_sums({k: v.cpu() for k, v in columns.items()}, specs, inverse, len(unique))
    return {"groups": unique, "sums": sums, "counts": counts}


def _resample_counts(n_groups: int, cfg: BootstrapConfig) -> Tensor:
    gen = torch.Generator().manual_seed(cfg.seed)
    draws = torch.randint(n_groups, (cfg.resamples, n_groups), generator=gen)
    counts = torch.zeros(cfg.resamples, n_groups, dtype=torch.float64)
    counts.scatter_add_(1, draws, torch.ones_like(draws, dtype=torch.float64))
    return counts


def _estimates(weights: Tensor, sums: Tensor, counts: Tensor) -> Tensor:
    num, den = weights @ sums, weights @ counts
    return torch.where(den > 0, num / den.clamp_min(1e-300), torch.full_like(num, float("nan")))


def _quantiles(values: Tensor, level: float) -> tuple[Tensor, Tensor]:
    alpha = (1.0 - level) / 2.0
    q = torch.tensor([alpha, 1.0 - alpha], dtype=values.dtype)
    out = torch.nanquantile(values, q, dim=0)
    return out[0], out[1]


def bootstrap_intervals(columns: dict[str, Tensor], specs: list[Spec], cfg: BootstrapConfig = BootstrapConfig()):
    """``{key: (low, high)}`` for each spec, resampling sequences (``columns['groups']``).

    A key with no eligible frame gets (nan, nan).
    """
    groups = columns["groups"].cpu()
    if groups.numel() == 0:
        return {s.key: (float("nan"), float("nan")) for s in specs}
    cpu = {k: v.cpu() for k, v in columns.items()}
    _, inverse = torch.unique(groups, return_inverse=True)
    n_groups = int(inverse.max()) + 1
    sums, counts = _group_sums(cpu, specs, inverse, n_groups)
    low, high = _quantiles(_estimates(_resample_counts(n_groups, cfg), sums, counts), cfg.level)
    return {s.key: (float(low[k]), float(high[k])) for k, s in enumerate(specs)}


def paired_bootstrap(
    columns_a: dict[str, Tensor],
    columns_b: dict[str, Tensor],
    specs: list[Spec],
    cfg: BootstrapConfig = BootstrapConfig(),
) -> dict[str, dict[str, float]]:
    """Paired bootstrap of B - A on the same frames (same order, same ``groups``).

    Returns per key: ``delta`` (point estimate of B - A), ``low``/``high`` (CI of the difference) and
    ``p_b_better`` (share of resamples in which B is better, by the spec's direction). A tie in every
    resample (e.g. a column that reads only the ground truth) has no better side: ``p_b_better`` is NaN.
    """
    if not torch.equal(columns_a["groups"].cpu(), columns_b["groups"].cpu()):
        raise ConfigError("paired bootstrap: the two column sets are not aligned on the same frames")
    groups = columns_a["groups"].cpu()
    _, inverse = torch.unique(groups, return_inverse=True)
    n_groups = int(inverse.max()) + 1
    weights = _resample_counts(n_groups, cfg)
    sa, ca = _group_sums({k: v.cpu() for k, v in columns_a.items()}, specs, inverse, n_groups)
    sb, cb = _group_sums({k: v.cpu() for k, v in columns_b.items()}, specs, inverse, n_groups)
    ones = torch.ones(1, n_groups, dtype=torch.float64)
    point = (_estimates(ones, sb, cb) - _estimates(ones, sa, ca))[0]
    diffs = _estimates(weights, sb, cb) - _estimates(weights, sa, ca)
    low, high = _quantiles(diffs, cfg.level)
    out = {}
    for k, spec in enumerate(specs):
        col = diffs[:, k]
        finite = ~torch.isnan(col)
        better = (col > 0) if spec.higher_is_better else (col < 0)
        tied = not finite.any() or bool((col[finite] == 0).all())
        share = float("nan") if tied else float(better[finite].double().mean())
        out[spec.key] = {"delta": float(point[k]), "low": float(low[k]), "high": float(high[k]),
                         "p_b_better": share}
    return out


def ratio_intervals(sums: Tensor, counts: Tensor, cfg: BootstrapConfig = BootstrapConfig()):
    """Ratios of sums Σ_g S_g / Σ_g C_g with sequence-bootstrap CIs, from per-group sums ``sums`` (G, M) and
    denominators ``counts`` (G, M) (one row per sequence). Returns (point, low, high), each (M,) float64;
    NaN where the denominator is 0."""
    sums, counts = sums.double().cpu(), counts.double().cpu()
    if sums.shape[0] == 0:
        nan = torch.full((sums.shape[1],), float("nan"), dtype=torch.float64)
        return nan, nan.clone(), nan.clone()
    point = _estimates(torch.ones(1, sums.shape[0], dtype=torch.float64), sums, counts)[0]
    low, high = _quantiles(_estimates(_resample_counts(sums.shape[0], cfg), sums, counts), cfg.level)
    return point, low, high
