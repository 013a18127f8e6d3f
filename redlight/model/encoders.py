"""Input encoders: the vision tower over the 5-frame history, ego-history tokens, route and goal tokens.

Each encoder maps contract fields to tokens of the LLM width. Input scales (documented constants) bring
metres and m/s to O(1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor, nn

from redlight.data.schema import HISTORY_STEPS, IMAGE_FRAMES, ROUTE_POINTS
from redlight.errors import ConfigError
from redlight.model.backbone import TowerConfig, build_tower, hidden_size

SPEED_SCALE = 10.0
"""m/s and m/s² are divided by this before the ego encoder."""
DISTANCE_SCALE = 50.0
"""Route and goal metres are divided by this before their encoders."""

_POOLS = {"avg": (nn.functional.adaptive_avg_pool2d, nn.functional.adaptive_avg_pool1d),
          "max": (nn.functional.adaptive_max_pool2d, nn.functional.adaptive_max_pool1d)}
"""``VisionConfig.pool`` -> its (patch grid, sequence) pooling."""


def _tiny_siglip() -> dict:
    return {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
            "image_size": 64, "patch_size": 16}


@dataclass
class VisionConfig:
    """The vision tower and its token reduction.

    Attributes:
        enabled: False is the camera-less mode: no vision tokens on the bus, ``images`` never read.
        tower: the transformers vision model (SigLIP family by default; any AutoConfig vision model).
        pool_grid: per-frame token reduction: the patch grid is pooled to (rows, cols) tokens, so a
            480x960 frame (30x60 patches at patch 16) costs the LLM rows*cols tokens, not 1,800.
        pool: ``avg`` averages the patches of each token region; ``max`` keeps each feature's largest value
            over the region, so a feature that fires on one patch (a 2x2 px lamp) is not diluted by the rest
            (``model/tiny.yaml`` uses max at patch 8: README, "Seeing the lamp").
        reuse_frames: at inference (no gradient), each distinct camera frame of a batch goes through the
            tower once and its tokens are shared by every sample whose history holds it. Frames repeat: where
            nothing in view changes (an empty straight road, an ego at rest) a history's frames are the same
            picture, and nearby samples' histories overlap. Measured on the synthetic test split: 35% of the
            frames repeat one already seen (two thirds of them within one sample's history); the test stage
            took 50.8 s instead of 65.0 s with every metric identical. Frames are matched by their bytes, so
            only identical frames share; in general the tokens are the same up to the float rounding of a
            smaller batch. Training always runs every frame (bit for bit as without it), and so does a model
            on a GPU (comparing frames there would copy them back to the host; not measured).
    """

    enabled: bool = True
    tower: TowerConfig = field(
        default_factory=lambda: TowerConfig(
            model_type="siglip_vision_model", config=_tiny_siglip(), train_mode="lora",
            lora_targets=["q_proj", "k_proj", "v_proj", "out_proj"],
        )
    )
    pool_grid: tuple[int, int] = (2, 4)
    pool: Literal["avg", "max"] = "avg"
    reuse_frames: bool = True

    def __post_init__(self):
        if self.pool not in _POOLS:
            raise ConfigError(f"model.vla.vision.pool={self.pool!r}: expected avg or max")

    @property
    def tokens_per_frame(self) -> int:
        return self.pool_grid[0] * self.pool_grid[1]


class VisionEncoder(nn.Module):
    """(B, 5, 3, H, W) uint8 frames -> (B, 5 * rows * cols, d_model) tokens, oldest frame first."""

    def __init__(self, cfg: VisionConfig, d_model: int):
        super().__init__()
        self.cfg = cfg
        self.tower = build_tower(cfg.tower, vision=True)
        width = hidden_size(self.tower)
        self.patch_size = int(getattr(self.tower.config, "patch_size", 16))
        self.proj = nn.Linear(width, d_model)
        self.frame_embedding = nn.Parameter(torch.zeros(IMAGE_FRAMES, 1, d_model))
        nn.init.normal_(self.frame_embedding, std=0.02)

    def forward(self, images: Tensor) -> Tensor:
        b, f, c, h, w = images.shape
        frames = images.reshape(b * f, c, h, w)
        # On the CPU only: elsewhere the frames would have to come back to the host to be compared (not measured).
        if self.cfg.reuse_frames and not torch.is_grad_enabled() and images.device.type == "cpu":
            first, inverse = distinct_frames(frames)
            repeats = len(first) < len(frames)
            tokens = self.frame_tokens(frames[first])[inverse] if repeats else self.frame_tokens(frames)
        else:
            tokens = self.frame_tokens(frames)
        d = self.proj.out_features
        return (tokens.reshape(b, f, -1, d) + self.frame_embedding).reshape(b, -1, d)

    def frame_tokens(self, frames: Tensor) -> Tensor:
        """(N, 3, H, W) uint8 frames -> (N, rows * cols, d_model) tokens, each frame on its own."""
        n, c, h, w = frames.shape
        pixels = frames.float() / 127.5 - 1.0
        pixels = pixels.to(next(self.tower.parameters()).dtype)
        hidden = self.tower(pixel_values=pixels, interpolate_pos_encoding=True).last_hidden_state
        gh, gw = h // self.patch_size, w // self.patch_size
        if hidden.shape[1] == gh * gw + 1:  # towers with a CLS token
            hidden = hidden[:, 1:]
        if hidden.shape[1] == gh * gw:
            grid = hidden.transpose(1, 2).reshape(n, -1, gh, gw)
            pooled = _POOLS[self.cfg.pool][0](grid, self.cfg.pool_grid).flatten(2).transpose(1, 2)
        else:  # unknown layout: pool the sequence
            pooled = _POOLS[self.cfg.pool][1](hidden.transpose(1, 2), self.cfg.tokens_per_frame)
            pooled = pooled.transpose(1, 2)
        return self.proj(pooled.float())


def distinct_frames(frames: Tensor) -> tuple[Tensor, Tensor]:
    """For (N, ...) frames: ``first`` (U,) the index of each distinct frame's first occurrence, in order, and
    ``inverse`` (N,) the position in ``first`` of each frame's copy, so ``frames[first][inverse]`` equals
    ``frames``. Frames are compared by their bytes (a dict of them), so distinct frames never merge."""
    data = frames.detach().reshape(len(frames), -1).cpu().numpy()
    position: dict[bytes, int] = {}
    first, inverse = [], []
    for i, row in enumerate(data):
        j = position.setdefault(row.tobytes(), len(first))
        if j == len(first):
            first.append(i)
        inverse.append(j)
    device = frames.device
    return torch.tensor(first, dtype=torch.long, device=device), torch.tensor(inverse, dtype=torch.long, device=device)


class ChunkTokens(nn.Module):
    """Split a (B, N, C) sequence into ``tokens`` equal chunks and embed each: (B, tokens, d_model)."""

    def __init__(self, length: int, channels: int, tokens: int, d_model: int, scale: float):
        super().__init__()
        if length % tokens:
            raise ConfigError(f"{length} steps do not split into {tokens} tokens")
        self.tokens, self.scale = tokens, scale
        chunk = length // tokens * channels
        self.mlp = nn.Sequential(nn.Linear(chunk, d_model), nn.GELU(), nn.Linear(d_model, d_model))
        self.position = nn.Parameter(torch.zeros(tokens, d_model))
        nn.init.normal_(self.position, std=0.02)

    def forward(self, x: Tensor) -> Tensor:
        b = x.shape[0]
        return self.mlp(x.reshape(b, self.tokens, -1).float() / self.scale) + self.position


@dataclass
class ContextConfig:
    """Non-image context tokens.

    Attributes:
        ego_tokens: tokens for the (16, 4) ego history (16 must split evenly).
        route_tokens: tokens for the (20, 2) route polyline (20 must split evenly).
        history_dropout: training only: the probability that a sample's ego-history tokens are replaced by
            learned "no history" tokens (ChauffeurNet's past-motion dropout, 0.5 there): on those samples the
            plan cannot read a stop's onset off the braking already in the history and has to take it from
            the scene. The plan's measured start state (v0 and the last row's acceleration and curvature,
            which still seed its first chunk) is kept. 0 (the default): off, and the model has no such tokens
            (checkpoints without them load unchanged). The tokens are the parameter ``vla.ego_dropped``: an
            LR multiplier set for the prefix ``vla.ego`` does not reach them.
    """

    ego_tokens: int = 4
    route_tokens: int = 4
    history_dropout: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.history_dropout <= 1.0:
            raise ConfigError(f"model.vla.context.history_dropout={self.history_dropout}: must be in [0, 1]")


class EgoEncoder(ChunkTokens):
    """(B, 16, 4) history [vx, vy, ax, ay] -> (B, ego_tokens, d_model)."""

    def __init__(self, tokens: int, d_model: int):
        super().__init__(HISTORY_STEPS, 4, tokens, d_model, SPEED_SCALE)


def drop_history(tokens: Tensor, dropped: Tensor, p: float) -> Tensor:
    """Past-motion dropout: each sample's ego tokens (B, ego_tokens, d) become ``dropped`` (ego_tokens, d)
    with probability ``p``, drawn from torch's default generator of the tokens' device (seeded, and
    checkpointed for exact resume; the draw moves later draws of that stream, e.g. noisy-teacher noise)."""
    drop = torch.rand(tokens.shape[0], device=tokens.device) < p
    return torch.where(drop[:, None, None], dropped.to(tokens.dtype).expand_as(tokens), tokens)


class RouteEncoder(nn.Module):
    """(B, 20, 2) route and (B, 2) goal -> (B, route_tokens + 1, d_model); the goal is the last token."""

    def __init__(self, tokens: int, d_model: int):
        super().__init__()
        self.route = ChunkTokens(ROUTE_POINTS, 2, tokens, d_model, DISTANCE_SCALE)
        self.goal = nn.Sequential(nn.Linear(2, d_model), nn.GELU(), nn.Linear(d_model, d_model))

    def forward(self, route: Tensor, goal: Tensor) -> Tensor:
        return torch.cat([self.route(route), self.goal(goal.float() / DISTANCE_SCALE)[:, None]], dim=1)
