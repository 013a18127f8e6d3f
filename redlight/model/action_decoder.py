"""A SMART-style autoregressive action decoder over motion tokens.

The 50-step future is cut into chunks of ``chunk_len`` steps (default 5 steps = 0.5 s, so 10 motion
tokens). Token k is the embedding of chunk k-1's displacements (a start token built from v0 for k = 0).
A causal transformer decoder runs over the motion tokens and cross-attends to the fused LLM states at the
action-query slots. Each token predicts, for every step of its chunk, logits over discretised longitudinal
acceleration bins and heading-change bins, and a continuous displacement. Training uses teacher forcing
(inputs are the expert's chunks); ``rollout`` feeds back its own predicted displacements.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from redlight.data.schema import FUTURE_STEPS
from redlight.kinematics import DT, headings, speeds_with_v0, wrap_angle
from redlight.model.encoders import SPEED_SCALE


@dataclass
class DecoderConfig:
    """The motion-token decoder.

    Attributes:
        chunk_len: steps per motion token (50 must split evenly).
        d_model: decoder width.
        layers: decoder layers.
        heads: attention heads.
        accel_bins: number of longitudinal-acceleration bins.
        accel_range: bin range (m/s²); values outside fall in the end bins.
        heading_bins: number of heading-change bins.
        heading_range: per-step heading-change range (rad).
        dropout: dropout inside the decoder.
    """

    chunk_len: int = 5
    d_model: int = 64
    layers: int = 2
    heads: int = 4
    accel_bins: int = 24
    accel_range: tuple[float, float] = (-8.0, 4.0)
    heading_bins: int = 17
    heading_range: tuple[float, float] = (-0.08, 0.08)
    dropout: float = 0.0


def _bin(values: Tensor, low: float, high: float, bins: int) -> Tensor:
    scaled = (values - low) / (high - low) * bins
    return scaled.floor().clamp(0, bins - 1).long()


def motion_targets(future_delta: Tensor, v0: Tensor, cfg: DecoderConfig) -> tuple[Tensor, Tensor]:
    """Per-step class targets: (accel bin, heading-change bin), each (B, T) int64.

    Step t's acceleration is (s_t - s_{t-1}) / DT with s_0 = v0; its heading change is ψ_t - ψ_{t-1} with
    ψ_0 = 0 (the ego x-axis at t0).
    """
    speeds = speeds_with_v0(future_delta, v0)
    accel = (speeds[:, 1:] - speeds[:, :-1]) / DT
    psi = headings(future_delta)
    dpsi = wrap_angle(psi - torch.cat([torch.zeros_like(psi[:, :1]), psi[:, :-1]], dim=1))
    return (_bin(accel, *cfg.accel_range, cfg.accel_bins), _bin(dpsi, *cfg.heading_range, cfg.heading_bins))


class ActionDecoder(nn.Module):
    """Motion-token decoder. ``forward`` is teacher-forced; ``rollout`` is autoregressive."""

    def __init__(self, cfg: DecoderConfig, memory_dim: int):
        super().__init__()
        if FUTURE_STEPS % cfg.chunk_len:
            raise ValueError(f"decoder.chunk_len={cfg.chunk_len} must divide {FUTURE_STEPS}")
        self.cfg = cfg
        self.n_chunks = FUTURE_STEPS // cfg.chunk_len
        d = cfg.d_model
        self.memory_proj = nn.Linear(memory_dim, d)
        self.motion_embed = nn.Linear(cfg.chunk_len * 2, d)
        self.start_embed = nn.Linear(1, d)
        self.position = nn.Parameter(torch.zeros(self.n_chunks, d))
        nn.init.normal_(self.position, std=0.02)
        layer = nn.TransformerDecoderLayer(d, cfg.heads, 4 * d, cfg.dropout, batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.layers)
        self.norm = nn.LayerNorm(d)
        self.per_step = cfg.accel_bins + cfg.heading_bins + 2
        self.out = nn.Linear(d, cfg.chunk_len * self.per_step)
        mask = torch.triu(torch.full((self.n_chunks, self.n_chunks), float("-inf")), diagonal=1)
        self.register_buffer("causal_mask", mask, persistent=False)

    def _embed(self, prev_chunks: Tensor, v0: Tensor) -> Tensor:
        """(B, K, chunk_len, 2) previous chunks (K <= n_chunks, first is ignored) -> (B, K, d)."""
        b, k = prev_chunks.shape[:2]
        start = self.start_embed(v0.reshape(b, 1, 1).float() / SPEED_SCALE)
        motion = self.motion_embed(prev_chunks[:, 1:].reshape(b, k - 1, self.cfg.chunk_len * 2) / (DT * SPEED_SCALE))
        return torch.cat([start, motion], dim=1) + self.position[:k]

    def _decode(self, tokens: Tensor, memory: Tensor) -> dict[str, Tensor]:
        k = tokens.shape[1]
        hidden = self.decoder(tokens, memory, tgt_mask=self.causal_mask[:k, :k], tgt_is_causal=True)
        out = self.out(self.norm(hidden)).reshape(tokens.shape[0], k * self.cfg.chunk_len, self.per_step)
        na, nh = self.cfg.accel_bins, self.cfg.heading_bins
        return {"accel_logits": out[..., :na], "heading_logits": out[..., na : na + nh],
                "delta": out[..., na + nh :]}

    def forward(self, memory: Tensor, future_delta: Tensor, v0: Tensor) -> dict[str, Tensor]:
        """Teacher forcing. memory (B, Q, memory_dim), future_delta (B, 50, 2) m, v0 (B,) m/s.

        Returns ``accel_logits`` (B, 50, accel_bins), ``heading_logits`` (B, 50, heading_bins) and ``delta``
        (B, 50, 2) metres.
        """
        b = future_delta.shape[0]
        chunks = future_delta.reshape(b, self.n_chunks, self.cfg.chunk_len, 2)
        shifted = torch.cat([torch.zeros_like(chunks[:, :1]), chunks[:, :-1]], dim=1)
        return self._decode(self._embed(shifted, v0), self.memory_proj(memory))

    @torch.no_grad()
    def rollout(self, memory: Tensor, v0: Tensor) -> Tensor:
        """Autoregressive: each chunk's input is the previous chunk's predicted displacements. (B, 50, 2) m."""
        b = memory.shape[0]
        mem = self.memory_proj(memory)
        chunks = torch.zeros(b, 1, self.cfg.chunk_len, 2, device=memory.device, dtype=mem.dtype)
        for _ in range(self.n_chunks):
            step = self._decode(self._embed(chunks, v0), mem)["delta"][:, -self.cfg.chunk_len :]
            chunks = torch.cat([chunks, step.reshape(b, 1, self.cfg.chunk_len, 2).to(chunks.dtype)], dim=1)
        return chunks[:, 1:].reshape(b, FUTURE_STEPS, 2).float()
