"""A torchmetrics base for metrics that keep per-sample columns (with sequence ids) for bootstrap CIs."""

from __future__ import annotations

import hashlib

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.summary import Spec, summarize


def sequence_groups(sequence_ids: list[str], device=None) -> Tensor:
    """Stable 63-bit integer ids for sequence-id strings (the bootstrap's resampling unit). (B,) int64."""
    values = [int.from_bytes(hashlib.blake2b(s.encode(), digest_size=8).digest(), "little") >> 1
              for s in sequence_ids]
    return torch.tensor(values, dtype=torch.int64, device=device)


class ColumnMetric(Metric):
    """Keeps the per-sample columns its specs read, concatenated across batches and (via ``cat``) ranks.

    ``update`` only appends columns; ``compute`` is the pure ``summarize`` of them. Subclasses define
    ``specs(cfg)`` and ``columns(preds, batch, cfg)`` (the functional twin's column function).
    """

    full_state_update = False
    is_differentiable = False

    def __init__(self, cfg: MetricConfig | None = None, **kwargs):
        super().__init__(**kwargs)
        self.cfg = cfg or MetricConfig()
        self.spec_list: list[Spec] = self.specs(self.cfg)
        names = sorted({s.value for s in self.spec_list} | {m for s in self.spec_list for m in s.mask_columns}
                       | {s.weight for s in self.spec_list if s.weight is not None})
        self.column_states = {name: f"col_{i}" for i, name in enumerate(names)}
        for state in self.column_states.values():
            self.add_state(state, default=[], dist_reduce_fx="cat")
        self.add_state("groups", default=[], dist_reduce_fx="cat")

    def specs(self, cfg: MetricConfig) -> list[Spec]:
        raise NotImplementedError

    def columns(self, preds: dict, batch: dict, cfg: MetricConfig) -> dict[str, Tensor]:
        raise NotImplementedError

    def update(self, preds: dict, batch: dict) -> None:
        cols = self.columns(preds, batch, self.cfg)
        for name, state in self.column_states.items():
            getattr(self, state).append(cols[name].detach().float())
        self.groups.append(sequence_groups(batch["sequence_id"], device=self.device))

    def gathered(self) -> dict[str, Tensor]:
        """The accumulated columns, plus ``groups``; empty tensors before any update."""
        out = {}
        for name, state in self.column_states.items():
            value = getattr(self, state)
            out[name] = dim_zero_cat(value) if len(value) else torch.zeros(0, device=self.device)
        out["groups"] = dim_zero_cat(self.groups) if len(self.groups) else torch.zeros(0, dtype=torch.int64)
        return out

    def compute(self) -> dict[str, Tensor]:
        return summarize(self.gathered(), self.spec_list)
