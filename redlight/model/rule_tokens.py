"""Auxiliary rule tokens: reserved, learned placeholders on the token bus, and the MLP heads that read the
fused hidden states at exactly their slots.

The placeholders are identical for every sample: whatever a head knows about the light or the stop line it
must have gathered, through the LLM's attention, from the context tokens before it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from redlight.errors import ConfigError


@dataclass
class AuxTaskConfig:
    """Which rule tasks exist and how many tokens each reserves.

    Attributes:
        tl: traffic-light task (presence and colour).
        sl: stop-line task (capped presence, distance, orientation).
        n_tl: placeholder tokens of the TL task (paper: 1).
        n_sl: placeholder tokens of the SL task (paper: 2).
        head_hidden: hidden width of each head's MLP.
        slot: where the rule tokens sit on the causal bus. ``after_context`` (the paper's reading: after
            vision, ego and route, so a head sees the whole context) or ``after_vision`` (right after the
            camera tokens, before ego and route: a head can then only gather what the frames show, so the
            context prior, stopped or slowing means red, is out of its reach; the action queries still
            attend to the rule tokens).
    """

    tl: bool = True
    sl: bool = True
    n_tl: int = 1
    n_sl: int = 2
    head_hidden: int = 128
    slot: Literal["after_context", "after_vision"] = "after_context"

    def __post_init__(self):
        if self.slot not in ("after_context", "after_vision"):
            raise ConfigError(f"model.vla.aux.slot={self.slot!r}: expected after_context or after_vision")


class RuleHead(nn.Module):
    """flatten -> Linear -> GELU -> LayerNorm -> Linear over the hidden states at a task's slots."""

    def __init__(self, n_tokens: int, d_model: int, hidden: int, outputs: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Flatten(1), nn.Linear(n_tokens * d_model, hidden), nn.GELU(), nn.LayerNorm(hidden),
            nn.Linear(hidden, outputs),
        )

    def forward(self, states: Tensor) -> Tensor:
        return self.net(states.float())


class RuleTokens(nn.Module):
    """The placeholders of the enabled tasks and their heads.

    ``tokens(batch_size)`` gives the (B, n_tl + n_sl, d) placeholders in bus order (TL first);
    ``forward(states)`` maps the (B, n_tl + n_sl, d) fused states at those slots to the outputs:
    ``tl_presence_logit``, ``tl_color_logit`` (red vs green) (B,); ``sl_presence_logit``, ``sl_rho_hat``
    (rho / 40) (B,), ``sl_orient_hat`` (B, 2) as (sin, cos).
    """

    def __init__(self, cfg: AuxTaskConfig, d_model: int):
        super().__init__()
        self.cfg = cfg
        self.n_tl = cfg.n_tl if cfg.tl else 0
        self.n_sl = cfg.n_sl if cfg.sl else 0
        self.count = self.n_tl + self.n_sl
        # No zero-size parameter when both tasks are off: DDP would see it as unused.
        self.placeholders = nn.Parameter(torch.randn(self.count, d_model) * 0.02) if self.count else None
        self.tl_head = RuleHead(self.n_tl, d_model, cfg.head_hidden, 2) if self.n_tl else None
        self.sl_head = RuleHead(self.n_sl, d_model, cfg.head_hidden, 4) if self.n_sl else None


    def tokens(self, batch_size: int) -> Tensor:
        return self.placeholders.unsqueeze(0).expand(batch_size, -1, -1)

    def forward(self, states: Tensor) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        if self.tl_head is not None:
            tl = self.tl_head(states[:, : self.n_tl])
            out["tl_presence_logit"], out["tl_color_logit"] = tl[:, 0], tl[:, 1]
        if self.sl_head is not None:
            sl = self.sl_head(states[:, self.n_tl :])
            out["sl_presence_logit"], out["sl_rho_hat"], out["sl_orient_hat"] = sl[:, 0], sl[:, 1], sl[:, 2:4]
        return out
