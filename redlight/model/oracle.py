"""The privileged oracle's input tokens (the ceiling bound, ``experiments/oracle.yaml``).

The one documented reader of rule fields as model inputs: perception's resolved ego-relevant light
(``tl_state``) and the capped stop line (presence, rho and orientation) enter the token bus as two tokens.
Training targets stay the same, so the oracle shows how well a policy that *knows* the rule state does.
Everything else in the package reads only ``MODEL_INPUT_FIELDS``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from redlight.data.schema import ORACLE_INPUT_FIELDS
from redlight.errors import ConfigKeyError


@dataclass
class OracleConfig:
    """The privileged ceiling.

    Attributes:
        enabled: put the rule state on the bus as input tokens (reads ``ORACLE_INPUT_FIELDS``: ``tl_state``,
            ``stop_line_present``, ``stop_line_rho``, ``stop_line_sincos``).
        cap_distance: a stop line enters as present only when 0 <= rho <= this (m): the capped-presence rule
            of the targets (paper: 40 m), so the oracle knows what the targets know and nothing more.
    """

    enabled: bool = False
    cap_distance: float = 40.0


class OracleEncoder(nn.Module):
    """Batch rule fields -> (B, 2, d_model): a light token (an embedding of none/green/red) and a stop-line
    token (an MLP of [capped, capped·rho/cap, capped·sin φ, capped·cos φ])."""

    tokens = 2

    def __init__(self, cfg: OracleConfig, d_model: int):
        super().__init__()
        self.cfg = cfg
        self.light = nn.Embedding(3, d_model)
        self.line = nn.Sequential(nn.Linear(4, d_model), nn.GELU(), nn.Linear(d_model, d_model))
        self.position = nn.Parameter(torch.zeros(self.tokens, d_model))
        nn.init.normal_(self.position, std=0.02)

    def forward(self, batch: dict) -> Tensor:
        for name in ORACLE_INPUT_FIELDS:
            if name not in batch:
                raise ConfigKeyError(f"model.vla.oracle.enabled: the oracle reads the batch field {name!r}, which this "
                               "data does not have")
        rho = batch["stop_line_rho"].float()
        capped = (batch["stop_line_present"].bool() & (rho >= 0) & (rho <= self.cfg.cap_distance)).float()
        sincos = batch["stop_line_sincos"].float()
        features = torch.stack([capped, capped * rho / self.cfg.cap_distance, capped * sincos[:, 0],
                                capped * sincos[:, 1]], dim=-1)
        light = self.light(batch["tl_state"].long().clamp(0, 2))
        return torch.stack([light, self.line(features)], dim=1) + self.position
